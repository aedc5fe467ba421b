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
//!
//! One drive and a master meeting over the in-memory bus under simulated time:
//!
//! ```
//! use canopen::bus::{CanBus, MemBus};
//! use canopen::cia301::NodeId;
//! use canopen::cia402::State;
//! use canopen::drive::{DriveConfig, VirtualDrive};
//! use canopen::master::{DriveMaster, DriveSetup, MasterConfig};
//! use canopen::Instant;
//!
//! let node = NodeId::new(1).unwrap();
//! let mut drive = VirtualDrive::new(DriveConfig::new(node, 2000)).unwrap();
//! let mut master = DriveMaster::new(MasterConfig::new(vec![DriveSetup {
//!     node,
//!     rated_torque_mnm: 2000,
//!     max_torque_permille: 1000,
//!     counts_per_rev: 4096,
//! }]))
//! .unwrap();
//! let bus = MemBus::new(64, false);
//! let (mut pm, mut pd) = (bus.attach(), bus.attach());
//! // Move frames both ways until the bus is quiet.
//! let mut pump = |now, m: &mut DriveMaster, d: &mut VirtualDrive| loop {
//!     let mut moved = false;
//!     while let Some(f) = m.poll_transmit() { pm.send(&f).unwrap(); moved = true; }
//!     while let Some(f) = d.poll_transmit() { pd.send(&f).unwrap(); moved = true; }
//!     while let Ok(Some(f)) = pd.try_recv() { d.handle_frame(now, &f); moved = true; }
//!     while let Ok(Some(f)) = pm.try_recv() { m.handle_frame(now, &f); moved = true; }
//!     if !moved { break; }
//! };
//! let mut now = Instant::ZERO;
//! drive.power_on(now);
//! master.start(now); // NMT reset, boot-up, SDO configuration, NMT start
//! pump(now, &mut master, &mut drive);
//! assert!(master.all_operational());
//! master.arm().unwrap();
//! master.set_torque(0, 0.5).unwrap(); // 0.5 Nm of 2 Nm rated = 250 per mille
//! // The first TPDO reports Switch On Disabled; then 0x06, 0x07, 0x0F walk it to Operation
//! // Enabled, and the cycle after that carries the torque.
//! for _ in 0..5 {
//!     now = now.add_micros(1000);
//!     master.cycle(now); // RPDO1 (controlword + target torque), then SYNC
//!     pump(now, &mut master, &mut drive);
//! }
//! assert_eq!(drive.state(), State::OperationEnabled);
//! assert_eq!(drive.applied_torque_permille(), 250);
//! ```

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
