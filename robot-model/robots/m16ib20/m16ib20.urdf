<?xml version="1.0"?>
<!--
  FANUC M-16iB/20: kinematics derived from ros-industrial/fanuc fanuc_m16ib_support
  (urdf/m16ib20_macro.xacro @ 8fee5e30e535378758ace26dfdffb8ab0403e23c, xacro-expanded with
  prefix="", meshes removed). Joint origins, axes, position and velocity limits are upstream's.

  Copyright (c) 2012-2015, TU Delft Robotics Institute. All rights reserved.
  Redistribution and use in source and binary forms, with or without modification, are permitted
  provided that the following conditions are met:
   * Redistributions of source code must retain the above copyright notice, this list of
     conditions and the following disclaimer.
   * Redistributions in binary form must reproduce the above copyright notice, this list of
     conditions and the following disclaimer in the documentation and/or other materials provided
     with the distribution.
   * Neither the name of the TU Delft Robotics Institute nor the names of its contributors may be
     used to endorse or promote products derived from this software without specific prior
     written permission.
  THIS SOFTWARE IS PROVIDED BY THE COPYRIGHT HOLDERS AND CONTRIBUTORS "AS IS" AND ANY EXPRESS OR
  IMPLIED WARRANTIES, INCLUDING, BUT NOT LIMITED TO, THE IMPLIED WARRANTIES OF MERCHANTABILITY AND
  FITNESS FOR A PARTICULAR PURPOSE ARE DISCLAIMED. IN NO EVENT SHALL THE COPYRIGHT HOLDER OR
  CONTRIBUTORS BE LIABLE FOR ANY DIRECT, INDIRECT, INCIDENTAL, SPECIAL, EXEMPLARY, OR CONSEQUENTIAL
  DAMAGES (INCLUDING, BUT NOT LIMITED TO, PROCUREMENT OF SUBSTITUTE GOODS OR SERVICES; LOSS OF USE,
  DATA, OR PROFITS; OR BUSINESS INTERRUPTION) HOWEVER CAUSED AND ON ANY THEORY OF LIABILITY,
  WHETHER IN CONTRACT, STRICT LIABILITY, OR TORT (INCLUDING NEGLIGENCE OR OTHERWISE) ARISING IN ANY
  WAY OUT OF THE USE OF THIS SOFTWARE, EVEN IF ADVISED OF THE POSSIBILITY OF SUCH DAMAGE.

  OURS (not upstream, not FANUC data): every <inertial>, the payload, wrist and camera links.
  Upstream has no inertial data. The masses are plausible placeholders for a 220 kg class arm
  (moving links 158.5 kg plus a 60 kg base): link_1 70 kg turret, link_2 35 kg upper arm
  (0.77 m), link_3 30 kg elbow housing with the wrist motors, link_4 14 kg forearm (0.74 m),
  link_5 4 kg wrist, link_6 0.5 kg flange, and a 5 kg tool-plus-camera payload (the rated
  payload is 20 kg; the lighter one keeps gravity holding within half of the paper's motor
  torque limits, see drives.toml). Inertias are box/rod estimates about each centre of mass.
  Frames added: `wrist` = the wrist point W where the J4, J5, J6 axes meet (fixed on link_3,
  so it moves with J1-J3 only), `camera` = an eye-in-hand camera on the flange with its optical
  axis (z) along the flange x axis, `payload` = the tool mass.
-->
<robot name="fanuc_m16ib20">
  <link name="base_link">
    <inertial>
      <origin xyz="0 0 0.15" rpy="0 0 0"/>
      <mass value="60.0"/>
      <inertia ixx="1.5" ixy="0" ixz="0" iyy="1.5" iyz="0" izz="2.0"/>
    </inertial>
  </link>
  <link name="link_1">
    <inertial>
      <origin xyz="0.05 0 -0.10" rpy="0 0 0"/>
      <mass value="70.0"/>
      <inertia ixx="2.0" ixy="0" ixz="0" iyy="2.2" iyz="0" izz="1.8"/>
    </inertial>
  </link>
  <link name="link_2">
    <inertial>
      <origin xyz="0 0 0.385" rpy="0 0 0"/>
      <mass value="35.0"/>
      <inertia ixx="1.9" ixy="0" ixz="0" iyy="1.9" iyz="0" izz="0.3"/>
    </inertial>
  </link>
  <link name="link_3">
    <inertial>
      <origin xyz="0.05 0 0.05" rpy="0 0 0"/>
      <mass value="30.0"/>
      <inertia ixx="0.5" ixy="0" ixz="0" iyy="0.6" iyz="0" izz="0.5"/>
    </inertial>
  </link>
  <link name="link_4">
    <inertial>
      <origin xyz="0.35 0 0" rpy="0 0 0"/>
      <mass value="14.0"/>
      <inertia ixx="0.10" ixy="0" ixz="0" iyy="0.75" iyz="0" izz="0.75"/>
    </inertial>
  </link>
  <link name="link_5">
    <inertial>
      <origin xyz="0.05 0 0" rpy="0 0 0"/>
      <mass value="4.0"/>
      <inertia ixx="0.010" ixy="0" ixz="0" iyy="0.015" iyz="0" izz="0.015"/>
    </inertial>
  </link>
  <link name="link_6">
    <inertial>
      <origin xyz="0.01 0 0" rpy="0 0 0"/>
      <mass value="0.5"/>
      <inertia ixx="0.0005" ixy="0" ixz="0" iyy="0.0003" iyz="0" izz="0.0003"/>
    </inertial>
  </link>
  <link name="base"/>
  <link name="flange"/>
  <link name="tool0"/>
  <link name="wrist"/>
  <link name="camera"/>
  <link name="payload">
    <inertial>
      <origin xyz="0.08 0 0" rpy="0 0 0"/>
      <mass value="5.0"/>
      <inertia ixx="0.02" ixy="0" ixz="0" iyy="0.02" iyz="0" izz="0.02"/>
    </inertial>
  </link>
  <joint name="joint_1" type="revolute"><origin xyz="0 0 0.525" rpy="0 0 0"/><parent link="base_link"/><child link="link_1"/><axis xyz="0 0 1"/><limit effort="0" lower="-2.9671" upper="2.9671" velocity="2.8798"/></joint>
  <joint name="joint_2" type="revolute"><origin xyz="0.150 0 0" rpy="0 0 0"/><parent link="link_1"/><child link="link_2"/><axis xyz="0 1 0"/><limit effort="0" lower="-1.5708" upper="2.7925" velocity="2.8798"/></joint>
  <joint name="joint_3" type="revolute"><origin xyz="0 0 0.770" rpy="0 0 0"/><parent link="link_2"/><child link="link_3"/><axis xyz="0 -1 0"/><limit effort="0" lower="-2.9671" upper="5.0615" velocity="3.0543"/></joint>
  <joint name="joint_4" type="revolute"><origin xyz="0 0 0.100" rpy="0 0 0"/><parent link="link_3"/><child link="link_4"/><axis xyz="-1 0 0"/><limit effort="0" lower="-3.4907" upper="3.4907" velocity="6.1087"/></joint>
  <joint name="joint_5" type="revolute"><origin xyz="0.740 0 0" rpy="0 0 0"/><parent link="link_4"/><child link="link_5"/><axis xyz="0 -1 0"/><limit effort="0" lower="-2.4435" upper="2.4435" velocity="5.9341"/></joint>
  <joint name="joint_6" type="revolute"><origin xyz="0.100 0 0" rpy="0 0 0"/><parent link="link_5"/><child link="link_6"/><axis xyz="-1 0 0"/><limit effort="0" lower="-7.8540" upper="7.8540" velocity="9.0757"/></joint>
  <joint name="base_link-base" type="fixed"><origin xyz="0 0 0.525" rpy="0 0 0"/><parent link="base_link"/><child link="base"/></joint>
  <joint name="joint_6-flange" type="fixed"><origin xyz="0 0 0" rpy="0 0 0"/><parent link="link_6"/><child link="flange"/></joint>
  <joint name="link_6-tool0" type="fixed"><origin xyz="0 0 0" rpy="3.141592653589793 -1.5707963267948966 0"/><parent link="flange"/><child link="tool0"/></joint>
  <joint name="link_3-wrist" type="fixed"><origin xyz="0.740 0 0.100" rpy="0 0 0"/><parent link="link_3"/><child link="wrist"/></joint>
  <joint name="flange-camera" type="fixed"><origin xyz="0.05 0 0.10" rpy="0 1.5707963267948966 0"/><parent link="flange"/><child link="camera"/></joint>
  <joint name="flange-payload" type="fixed"><origin xyz="0 0 0" rpy="0 0 0"/><parent link="flange"/><child link="payload"/></joint>
</robot>
