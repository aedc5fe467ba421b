//! Simulated plant of the testbench: the "truth" a controller drives over LCM.
//!
//! - [`target`]: the swinging workpiece (paper Fig 5) and the planar point beacon (Fig 9).
//! - [`camera`]: the eye-in-hand stereo / PSD sensor with low rate, latency, noise and FOV.
//! - [`plant`]: robot physics with flexible joints, friction, saturation and encoders.
//! - [`command`]: the drives' handling of the torque command stream (reject, hold, time out).
//! - [`errors`]: deliberate plant-vs-model errors applied to the robot description.
//! - [`scenario`]: the TOML file that configures a run.
//! - [`edge`] (feature `lcm`): LCM messages in and out of the cell, used by the binary.
//! - [`sim`]: the whole cell (plant, drives, arming, target, camera) stepped at 1 kHz, no IO.
//!
//! Architecture invariant: this library does no IO apart from reading a scenario file and
//! never reads a clock; time is always an argument. Only [`edge`] (behind the `lcm` feature,
//! for the `sim-plant` binary) talks LCM.

pub mod camera;
pub mod command;
#[cfg(feature = "lcm")]
pub mod edge;
pub mod errors;
pub mod plant;
pub mod scenario;
pub mod sim;
pub mod target;

/// A configuration value that is out of range; `field` is its dotted path (e.g.
/// `camera.rate_hz`), so the message points at the line to fix.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{field}: {reason}")]
pub struct ConfigError {
    /// Dotted path of the offending field.
    pub field: String,
    /// What is wrong with it.
    pub reason: String,
}

impl ConfigError {
    /// Error for `field`.
    pub fn new(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Self {
            field: field.into(),
            reason: reason.into(),
        }
    }
}
