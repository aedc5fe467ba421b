//! LCM message contract of the testbench (package `hil`).
//!
//! The `.lcm` files in `lcmtypes/lcm/` are the single source of truth; the Rust types are
//! generated from them at build time by `lcm-codegen` and are byte-compatible with lcm-gen's
//! C, Java and Python output (same fingerprints, same big-endian layout).

mod codec;

pub use codec::{DecodeError, EncodeError, Message};
