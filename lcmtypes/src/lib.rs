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

impl hil::JointStatus {
    /// A status of `n` joints: `num_joints = n`, every array it sizes holds `n` zeros
    /// (`drive_state` is `DISABLED`), the other fields are zero. The shape a 1 kHz loop
    /// fills in place or `decode_into`s without allocating, and the usual test message.
    ///
    /// ```
    /// use lcmtypes::{Message, hil::JointStatus};
    /// let s = JointStatus::with_joints(6);
    /// assert_eq!((s.num_joints, s.q_motor.len(), s.fault_code.len()), (6, 6, 6));
    /// assert_eq!(s.drive_state, [JointStatus::DISABLED; 6]);
    /// // 8 fingerprint + 4 * 8 header + 4 num_joints + 6 * (4 * 8 + 1 + 4) arrays.
    /// assert_eq!(s.encoded_len(), 266);
    /// ```
    pub fn with_joints(n: usize) -> Self {
        let zeros = || vec![0.0; n];
        Self {
            // An n past i32::MAX cannot be real; encode reports the mismatch it leaves.
            num_joints: i32::try_from(n).unwrap_or(i32::MAX),
            q_motor: zeros(),
            qd_motor: zeros(),
            tau_measured: zeros(),
            tau_commanded: zeros(),
            drive_state: vec![Self::DISABLED; n],
            fault_code: vec![0; n],
            ..Self::default()
        }
    }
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
    /// `hil::DriveInject`, test tools -> virtual drives: a fault to inject. Not in [`ALL`]:
    /// test tooling, not part of a run that the bench records and reports.
    pub const HIL_DRIVE_INJECT: &str = "HIL_DRIVE_INJECT";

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
