//! [`CanLinux`]: one non-blocking CAN_RAW socket.

use std::io;
use std::os::fd::{AsRawFd, RawFd};

use canopen::Frame;
use canopen::bus::{BusError, CanBus};
use socketcan::{CanFdSocket, CanSocket, Socket, SocketOptions};
use thiserror::Error;

use crate::errframe::{self, ControllerState, ErrorReport};
use crate::raw::{self, Decoded, RawBuf};

/// Why a socket could not be opened; names the interface.
#[derive(Debug, Error)]
pub enum OpenError {
    #[error("opening CAN interface {iface:?}: {source}")]
    Open {
        iface: String,
        #[source]
        source: io::Error,
    },
    #[error("CAN interface {iface:?}: {what}: {source}")]
    Setup {
        iface: String,
        what: &'static str,
        #[source]
        source: io::Error,
    },
}

/// Traffic and error counters of one socket.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CanStats {
    pub rx_frames: u64,
    pub tx_frames: u64,
    /// Error frames received from the controller.
    pub rx_error_frames: u64,
    /// Reads that were not an 11-bit CAN or CAN FD frame (dropped).
    pub rx_dropped: u64,
    /// Writes refused because the queue was full (EAGAIN/ENOBUFS).
    pub tx_would_block: u64,
    /// Other failed writes.
    pub tx_errors: u64,
    /// Times the controller went error passive / bus-off.
    pub error_passive_events: u64,
    pub bus_off_events: u64,
}

enum Sock {
    // Held for the fd's lifetime; reads and writes go through the raw fd.
    Classic(#[allow(dead_code)] CanSocket),
    Fd(#[allow(dead_code)] CanFdSocket),
}

/// A non-blocking CAN_RAW socket bound to one interface, with error frames enabled.
pub struct CanLinux {
    _sock: Sock,
    fd: RawFd,
    iface: String,
    fd_mode: bool,
    state: ControllerState,
    last_error: Option<ErrorReport>,
    stats: CanStats,
    rx: RawBuf,
    tx: RawBuf,
}

fn errno() -> i32 {
    io::Error::last_os_error().raw_os_error().unwrap_or(0)
}

impl CanLinux {
    /// Opens `iface`; `fd` enables CAN FD frames (the interface needs mtu 72 to send them).
    pub fn open(iface: &str, fd: bool) -> Result<Self, OpenError> {
        let open_err = |source| OpenError::Open {
            iface: iface.to_string(),
            source,
        };
        let setup = |what| {
            move |source| OpenError::Setup {
                iface: iface.to_string(),
                what,
                source,
            }
        };
        let sock = if fd {
            let s = CanFdSocket::open(iface).map_err(open_err)?;
            s.set_nonblocking(true).map_err(setup("set_nonblocking"))?;
            s.set_error_filter_accept_all()
                .map_err(setup("error filter"))?;
            Sock::Fd(s)
        } else {
            let s = CanSocket::open(iface).map_err(open_err)?;
            s.set_nonblocking(true).map_err(setup("set_nonblocking"))?;
            s.set_error_filter_accept_all()
                .map_err(setup("error filter"))?;
            Sock::Classic(s)
        };
        let raw_fd = match &sock {
            Sock::Classic(s) => s.as_raw_fd(),
            Sock::Fd(s) => s.as_raw_fd(),
        };
        Ok(CanLinux {
            _sock: sock,
            fd: raw_fd,
            iface: iface.to_string(),
            fd_mode: fd,
            state: ControllerState::ErrorActive,
            last_error: None,
            stats: CanStats::default(),
            rx: RawBuf::default(),
            tx: RawBuf::default(),
        })
    }

    pub fn iface(&self) -> &str {
        &self.iface
    }
    /// CAN FD frames enabled.
    pub fn is_fd(&self) -> bool {
        self.fd_mode
    }
    /// The controller state as the last error frames reported it.
    pub fn state(&self) -> ControllerState {
        self.state
    }
    /// The last error frame received, decoded.
    pub fn last_error(&self) -> Option<ErrorReport> {
        self.last_error
    }
    pub fn stats(&self) -> CanStats {
        self.stats
    }
    /// The socket's fd, for [`crate::Poller`].
    pub fn raw_fd(&self) -> RawFd {
        self.fd
    }

    fn on_error_frame(&mut self, class: u32, data: &[u8; 8]) {
        self.stats.rx_error_frames += 1;
        let r = errframe::decode(class, data);
        if let Some(s) = r.state {
            if s != self.state {
                match s {
                    ControllerState::BusOff => self.stats.bus_off_events += 1,
                    ControllerState::ErrorPassive => self.stats.error_passive_events += 1,
                    _ => {}
                }
            }
            self.state = s;
        }
        self.last_error = Some(r);
    }
}

impl CanBus for CanLinux {
    fn send(&mut self, frame: &Frame) -> Result<(), BusError> {
        if frame.is_fd() && !self.fd_mode {
            return Err(BusError::FdNotSupported);
        }
        if frame.is_error() {
            // Error frames come from controllers; a node cannot send one.
            self.stats.tx_errors += 1;
            return Err(BusError::Io(libc::EINVAL));
        }
        if self.state == ControllerState::BusOff {
            return Err(BusError::BusOff);
        }
        let n = raw::encode(frame, &mut self.tx);
        // SAFETY: `tx` is a valid buffer of at least `n` bytes; fd is an open socket we own.
        let w = unsafe { libc::write(self.fd, self.tx.0.as_ptr().cast(), n) };
        if w == n as isize {
            self.stats.tx_frames += 1;
            return Ok(());
        }
        let e = if w < 0 { errno() } else { libc::EIO };
        match e {
            libc::EAGAIN | libc::ENOBUFS => {
                self.stats.tx_would_block += 1;
                Err(BusError::WouldBlock)
            }
            libc::ENETDOWN => {
                self.stats.tx_errors += 1;
                Err(BusError::BusOff)
            }
            e => {
                self.stats.tx_errors += 1;
                Err(BusError::Io(e))
            }
        }
    }

    /// The next data, remote or error frame; bad reads are counted and skipped.
    fn try_recv(&mut self) -> Result<Option<Frame>, BusError> {
        loop {
            // SAFETY: `rx` is a valid, writable buffer of CANFD_MTU bytes; fd is ours.
            let n = unsafe { libc::read(self.fd, self.rx.0.as_mut_ptr().cast(), raw::CANFD_MTU) };
            if n < 0 {
                return match errno() {
                    libc::EAGAIN | libc::EINTR => Ok(None),
                    libc::ENETDOWN => Err(BusError::BusOff),
                    e => Err(BusError::Io(e)),
                };
            }
            match raw::decode(&self.rx, n as usize) {
                Ok(Decoded::Frame(f)) => {
                    self.stats.rx_frames += 1;
                    return Ok(Some(f));
                }
                Ok(Decoded::Error { class, data }) => {
                    self.on_error_frame(class, &data);
                    return Ok(Some(Frame::error(class as u16, &data)));
                }
                Err(_) => self.stats.rx_dropped += 1,
            }
        }
    }
}
