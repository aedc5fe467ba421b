<?xml version="1.0"?>
<!--
  Direct-drive 2-DOF planar arm, after the experimental robot of the paper (Fig 9). Our own
  plausible numbers (not measured): both joints rotate about the vertical z axis, so the arm
  moves in a horizontal plane and gravity does not load it. Links are slender aluminium arms
  with the motor of joint 2 at the elbow.

  link1: l1 = 0.30 m, m1 = 2.0 kg, centre of mass at lc1 = 0.15 m, Izz about com 0.015 kg m^2
  link2: l2 = 0.30 m, m2 = 1.2 kg, centre of mass at lc2 = 0.15 m, Izz about com 0.009 kg m^2
  (Izz = m l^2 / 12; Ixx, Iyy are set to small plausible values and do not enter the planar dynamics.)
-->
<robot name="planar2dof">
  <link name="base_link"/>
  <link name="link1">
    <inertial>
      <origin xyz="0.15 0 0" rpy="0 0 0"/>
      <mass value="2.0"/>
      <inertia ixx="0.0004" ixy="0" ixz="0" iyy="0.015" iyz="0" izz="0.015"/>
    </inertial>
  </link>
  <link name="link2">
    <inertial>
      <origin xyz="0.15 0 0" rpy="0 0 0"/>
      <mass value="1.2"/>
      <inertia ixx="0.0002" ixy="0" ixz="0" iyy="0.009" iyz="0" izz="0.009"/>
    </inertial>
  </link>
  <link name="tip"/>
  <joint name="joint1" type="revolute">
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <parent link="base_link"/>
    <child link="link1"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.618" upper="2.618" effort="15" velocity="12.5"/>
  </joint>
  <joint name="joint2" type="revolute">
    <origin xyz="0.30 0 0" rpy="0 0 0"/>
    <parent link="link1"/>
    <child link="link2"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.618" upper="2.618" effort="5" velocity="12.5"/>
  </joint>
  <joint name="tip_joint" type="fixed">
    <origin xyz="0.30 0 0" rpy="0 0 0"/>
    <parent link="link2"/>
    <child link="tip"/>
  </joint>
</robot>
