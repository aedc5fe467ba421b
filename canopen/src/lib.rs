//! Sans-IO CANopen (CiA 301) and CiA 402 protocol core.
//!
//! Nothing here opens a socket, spawns a thread or reads a clock: every input arrives through
//! `handle_frame(now, &frame)` / `handle_timeout(now)`, every output leaves through
//! `poll_transmit()` / `poll_event()`, and `now` is an [`Instant`] the caller supplies. The same
//! cores therefore run in unit tests over the in-memory bus ([`bus::MemBus`]), in the virtual
//! drives of `sim-plant` and in `hil-bridge` over SocketCAN (adapters live in those binaries).
//!
//! Map:
//! - [`frame`]: the CAN / CAN FD frame value type.
//! - [`bus`]: a tiny non-blocking [`bus::CanBus`] trait and an in-memory bus for tests.
//! - [`cia301`]: NMT, heartbeat, SYNC, EMCY, SDO and PDO codecs, COB-ID arithmetic.
//! - [`od`]: a minimal object dictionary with SDO access checks.
//! - [`sdo`]: SDO server (over an [`od::ObjectDictionary`]) and SDO client.
//! - [`cia402`]: the CiA 402 power state machine, controlword and statusword.
//! - [`drive`]: [`drive::VirtualDrive`], a CiA 402 slave emulator core (one per joint).
//! - [`master`]: [`master::DriveMaster`], the host-side core the bridge drives.
//! - [`protocol`]: the [`protocol::DriveProtocol`] trait, CiA 402 CST and MIT mode.
//! - [`busload`]: worst-case bus load of a frame layout (classic CAN and CAN FD).

pub mod bus;
pub mod busload;
pub mod cia301;
pub mod cia402;
pub mod drive;
pub mod frame;
pub mod master;
pub mod od;
pub mod protocol;
pub mod sdo;
mod time;

pub use frame::{Frame, FrameError};
pub use time::Instant;
