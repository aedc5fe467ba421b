//! LCM message contract of the testbench (package `hil`).
//!
//! The `.lcm` files in `lcmtypes/lcm/` are the single source of truth; the Rust types are
//! generated from them at build time by `lcm-codegen` and are byte-compatible with lcm-gen's
//! C, Java and Python output (same fingerprints, same big-endian layout). To read the
//! generated code: `cargo run -p lcm-codegen -- lcmtypes/lcm`.
//!
//! ```
//! use lcmtypes::{Message, hil::JointCommand};
//! let cmd = JointCommand {
//!     mode: JointCommand::TORQUE,
//!     num_joints: 2,
//!     tau_motor: vec![0.5, -0.25],
//!     ..Default::default()
//! };
//! let mut buf = [0u8; 64];
//! let n = cmd.encode(&mut buf).unwrap();
//! assert_eq!(JointCommand::decode(&buf[..n]).unwrap(), cmd);
//! ```

// Lets the generated code name this crate as `::lcmtypes` from inside it too.
extern crate self as lcmtypes;

mod codec;
pub mod rt;

pub use codec::{DecodeError, EncodeError, Message};

/// Generated from `lcmtypes/lcm/*.lcm`: one struct per LCM type, `.lcm` constants as
/// associated consts (e.g. `JointStatus::ENABLED`), `Message` for encoding and decoding.
pub mod hil {
    include!(concat!(env!("OUT_DIR"), "/hil.rs"));
}

/// LCM channel names. Each channel carries exactly one type.
pub mod channels {
    /// `hil::JointCommand`, controller -> plant/bridge, 1 kHz.
    pub const HIL_JOINT_COMMAND: &str = "HIL_JOINT_COMMAND";
    /// `hil::JointStatus`, plant/bridge -> controller, 1 kHz.
    pub const HIL_JOINT_STATUS: &str = "HIL_JOINT_STATUS";
    /// `hil::CameraMeasurement`, camera (or its simulation) -> estimator, 30 Hz.
    pub const HIL_CAMERA: &str = "HIL_CAMERA";
    /// `hil::TargetEstimate`, VSDC output, world frame.
    pub const HIL_TARGET_ESTIMATE: &str = "HIL_TARGET_ESTIMATE";
    /// `hil::KvsReference`, KVS output (q_d, qd_d, qdd_d).
    pub const HIL_KVS_REFERENCE: &str = "HIL_KVS_REFERENCE";
    /// `hil::ControllerStatus`, low rate.
    pub const HIL_CONTROLLER_STATUS: &str = "HIL_CONTROLLER_STATUS";
    /// `hil::BridgeStatus`, low rate.
    pub const HIL_BRIDGE_STATUS: &str = "HIL_BRIDGE_STATUS";
    /// `hil::TargetTruth`, simulation only.
    pub const HIL_TARGET_TRUTH: &str = "HIL_TARGET_TRUTH";
    /// `hil::OperatorCommand`: arm, disarm, quick stop, fault reset.
    pub const HIL_OPERATOR: &str = "HIL_OPERATOR";

    /// Every channel with the LCM type it carries (for tools and tests).
    pub const ALL: &[(&str, &str)] = &[
        (HIL_JOINT_COMMAND, "hil.joint_command"),
        (HIL_JOINT_STATUS, "hil.joint_status"),
        (HIL_CAMERA, "hil.camera_measurement"),
        (HIL_TARGET_ESTIMATE, "hil.target_estimate"),
        (HIL_KVS_REFERENCE, "hil.kvs_reference"),
        (HIL_CONTROLLER_STATUS, "hil.controller_status"),
        (HIL_BRIDGE_STATUS, "hil.bridge_status"),
        (HIL_TARGET_TRUTH, "hil.target_truth"),
        (HIL_OPERATOR, "hil.operator_command"),
    ];
}
