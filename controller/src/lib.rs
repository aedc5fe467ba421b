//! The vision-guided manipulator controller of the paper, as sans-IO laws:
//!
//! - [`vsdc`]: visual sensing dynamics compensation (multi-rate Kalman filter with latency
//!   compensation, world-frame target estimate, N-step prediction);
//! - [`kvs`]: kinematic visual servoing, the online trajectory generator (constrained optimal
//!   QP of eq 10-13 with its worker thread and fallbacks);
//! - [`rdc`]: robot dynamics compensation (computed torque by RNEA plus boundary-layer robust
//!   term, or PID), clamped to the motor limits;
//! - [`core`]: the [`core::Controller`] that wires them at 1 kHz;
//! - [`filters`]: the boundary layer that replaces `sign()` and the dynamic-surface filter.
//!
//! Architecture invariant: nothing in this library does IO, reads a clock, or depends on
//! `lcmtypes`; every law takes `now` and writes into caller-owned outputs.

// Per-joint index loops mirror the per-joint equations of the paper across several arrays.
#![allow(clippy::needless_range_loop)]

pub mod core;
pub mod filters;
pub mod kvs;
pub mod rdc;
pub mod vsdc;

/// A configuration value is out of range; `field` is the dotted TOML path.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("invalid config field `{field}`: {reason}")]
pub struct ConfigError {
    pub field: &'static str,
    pub reason: String,
}

impl ConfigError {
    pub fn new(field: &'static str, reason: String) -> Self {
        Self { field, reason }
    }
}
