//! hil-bridge: LCM <-> SocketCAN at 1 kHz to CiA 402 drives.
//!
//! - [`config`]: the TOML configuration, validated up front (errors name the field).
//! - [`bridge`]: [`Bridge`], the sans-IO core: one `canopen::master::DriveMaster` per bus,
//!   joint units and signs, sessions, command checks, watchdog and the cross-bus safety latch.
//! - [`edge`]: LCM message <-> core struct adapters (pure functions).
//! - [`candump`]: frames as `candump -L` log lines, formatted without allocating.
//! - [`pace`]: [`SyncPacer`], when each SYNC may go (grid, `--sync-on-command` window,
//!   the minimum spacing that keeps every bus under its load ceiling).
//!
//! The `hil-bridge` binary is the only place that opens sockets or reads the clock.

pub mod bridge;
pub mod candump;
pub mod config;
pub mod edge;
pub mod pace;

pub use bridge::{Bridge, Command, Event, Mode, Operator, Trip};
pub use config::{Config, ConfigError};
pub use pace::SyncPacer;
