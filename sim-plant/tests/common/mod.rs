//! Small robots written out in full so the physics tests do not depend on shipped files.
#![allow(dead_code)]

/// Double pendulum swinging in the x-z plane under gravity (axes along y), 0.6 m + 0.5 m links.
pub const DOUBLE_PENDULUM: &str = r#"<?xml version="1.0"?>
<robot name="double_pendulum">
  <link name="base"/>
  <link name="l1">
    <inertial><origin xyz="0.3 0 0"/><mass value="3.0"/>
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.09" iyz="0" izz="0.09"/></inertial>
  </link>
  <link name="l2">
    <inertial><origin xyz="0.25 0 0"/><mass value="2.0"/>
      <inertia ixx="0.005" ixy="0" ixz="0" iyy="0.04" iyz="0" izz="0.04"/></inertial>
  </link>
  <joint name="j1" type="revolute">
    <parent link="base"/><child link="l1"/><origin xyz="0 0 1.0"/><axis xyz="0 1 0"/>
    <limit lower="-3" upper="3" effort="200" velocity="5"/>
  </joint>
  <joint name="j2" type="revolute">
    <parent link="l1"/><child link="l2"/><origin xyz="0.6 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-3" upper="3" effort="100" velocity="5"/>
  </joint>
</robot>
"#;

/// Geared drives for the double pendulum, with friction.
pub const DOUBLE_PENDULUM_DRIVES: &str = r#"
[joints.j1]
gear_ratio = 50.0
rotor_inertia = 2.0e-4
torque_limit = 4.0
velocity_limit = 400.0
viscous_friction = 2.0e-4
coulomb_friction = 0.02
encoder_counts_per_rev = 65536

[joints.j2]
gear_ratio = 40.0
rotor_inertia = 1.5e-4
torque_limit = 2.0
velocity_limit = 400.0
viscous_friction = 1.0e-4
coulomb_friction = 0.01
encoder_counts_per_rev = 65536
"#;

/// The same drives without friction.
pub fn frictionless_drives() -> String {
    DOUBLE_PENDULUM_DRIVES
        .lines()
        .filter(|l| !l.contains("friction"))
        .collect::<Vec<_>>()
        .join("\n")
}

/// One link turning about the vertical axis (gravity does no work): J_link about the axis is
/// izz + m r^2 = 0.01 + 2 * 0.5^2 = 0.51 kg m^2.
pub const TURNTABLE: &str = r#"<?xml version="1.0"?>
<robot name="turntable">
  <link name="base"/>
  <link name="arm">
    <inertial><origin xyz="0.5 0 0"/><mass value="2.0"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>
  </link>
  <joint name="j1" type="continuous">
    <parent link="base"/><child link="arm"/><origin xyz="0 0 0"/><axis xyz="0 0 1"/>
  </joint>
</robot>
"#;

/// Link inertia of [`TURNTABLE`] about its axis [kg m^2].
pub const TURNTABLE_J_LINK: f64 = 0.51;

/// Drive of the turntable: N = 50, J_r = 2e-4 (reflected N^2 J_r = 0.5 kg m^2).
pub const TURNTABLE_DRIVES: &str = r#"
[joints.j1]
gear_ratio = 50.0
rotor_inertia = 2.0e-4
torque_limit = 10.0
velocity_limit = 1000.0
encoder_counts_per_rev = 1048576
"#;
