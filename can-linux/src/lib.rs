//! SocketCAN adapter for the `canopen::CanBus` trait: the only crate that opens CAN sockets.
//!
//! - [`CanLinux`]: one non-blocking CAN_RAW socket on one interface (classic, or CAN FD with
//!   `CAN_RAW_FD_FRAMES`), implementing [`canopen::bus::CanBus`]. Frames are read and written as
//!   raw kernel structs through `recvmmsg(2)`/`sendmmsg(2)` on the fd, up to [`BATCH`] frames
//!   a syscall and no allocation (under User-Mode Linux each syscall costs tens of µs). Error frames are switched on, decoded into a [`ControllerState`] (error
//!   active, error passive, bus-off) and handed to the caller as `Frame::error` values.
//! - [`Poller`]: waits on several sockets with a sub-millisecond timeout (`ppoll(2)` with a
//!   timespec). socketcan's `read_frame_timeout` rounds to whole milliseconds and a zero read
//!   timeout blocks forever, so neither is used anywhere here.
//! - [`clock`]: `CLOCK_MONOTONIC` as a [`canopen::Instant`], absolute-deadline sleep and
//!   SCHED_FIFO, for the binaries' 1 kHz loops (libraries take time as an argument).
//!
//! The wire layout code ([`raw`], [`errframe`]) is pure and tested on any host; the socket code
//! is exercised over vcan by the `hil-tests` crate.

pub mod clock;
pub mod errframe;
mod poll;
pub mod raw;
mod socket;

pub use errframe::{ControllerState, ErrorReport};
pub use poll::Poller;
pub use socket::{BATCH, CanLinux, CanStats, OpenError};
