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

/// Frames moved per `recvmmsg(2)` / `sendmmsg(2)` call.
pub const BATCH: usize = 32;

/// A non-blocking CAN_RAW socket bound to one interface, with error frames enabled.
///
/// Receiving is batched: [`CanBus::try_recv`] takes up to [`BATCH`] frames from the kernel in
/// one `recvmmsg(2)` and hands them out one by one. After a batch that came back short (the
/// socket was drained) the next call returns `Ok(None)` without a syscall, so a
/// `while let Some(f) = bus.try_recv()?` loop costs one syscall per wake-up, not one per frame
/// plus one for `EAGAIN`. [`CanLinux::send_batch`] is the sending counterpart.
pub struct CanLinux {
    _sock: Sock,
    fd: RawFd,
    iface: String,
    fd_mode: bool,
    state: ControllerState,
    last_error: Option<ErrorReport>,
    stats: CanStats,
    rx: Box<[RawBuf; BATCH]>,
    rx_lens: [usize; BATCH],
    rx_pos: usize,
    rx_len: usize,
    rx_drained: bool,
    tx: Box<[RawBuf; BATCH]>,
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
            rx: Box::new([RawBuf::default(); BATCH]),
            rx_lens: [0; BATCH],
            rx_pos: 0,
            rx_len: 0,
            rx_drained: false,
            tx: Box::new([RawBuf::default(); BATCH]),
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

    /// Sends `frames` with as few `sendmmsg(2)` calls as possible (one per [`BATCH`]).
    /// Returns how many were queued; on an error after some were sent, those count.
    pub fn send_batch(&mut self, frames: &[Frame]) -> Result<usize, BusError> {
        let mut done = 0;
        for chunk in frames.chunks(BATCH) {
            let mut iov: [libc::iovec; BATCH] = [libc::iovec {
                iov_base: std::ptr::null_mut(),
                iov_len: 0,
            }; BATCH];
            for (i, f) in chunk.iter().enumerate() {
                if f.is_fd() && !self.fd_mode {
                    return if done + i > 0 {
                        Ok(done + i)
                    } else {
                        Err(BusError::FdNotSupported)
                    };
                }
                if f.is_error() {
                    // Error frames come from controllers; a node cannot send one.
                    self.stats.tx_errors += 1;
                    return Err(BusError::Io(libc::EINVAL));
                }
                let n = raw::encode(f, &mut self.tx[i]);
                iov[i] = libc::iovec {
                    iov_base: self.tx[i].0.as_mut_ptr().cast(),
                    iov_len: n,
                };
            }
            if self.state == ControllerState::BusOff {
                return Err(BusError::BusOff);
            }
            // SAFETY: a zeroed mmsghdr is valid (null name and control, no flags).
            let mut hdr: [libc::mmsghdr; BATCH] = unsafe { std::mem::zeroed() };
            for (h, v) in hdr.iter_mut().zip(iov.iter_mut()).take(chunk.len()) {
                h.msg_hdr.msg_iov = v;
                h.msg_hdr.msg_iovlen = 1;
            }
            let mut sent = 0;
            while sent < chunk.len() {
                // SAFETY: hdr[sent..len] point at iovecs into self.tx, all alive for the call.
                let r = unsafe {
                    libc::sendmmsg(
                        self.fd,
                        hdr[sent..].as_mut_ptr(),
                        (chunk.len() - sent) as libc::c_uint,
                        libc::MSG_DONTWAIT,
                    )
                };
                if r > 0 {
                    sent += r as usize;
                    self.stats.tx_frames += r as u64;
                    continue;
                }
                let e = if r < 0 { errno() } else { libc::EIO };
                let err = match e {
                    libc::EAGAIN | libc::ENOBUFS => {
                        self.stats.tx_would_block += 1;
                        BusError::WouldBlock
                    }
                    libc::ENETDOWN => {
                        self.stats.tx_errors += 1;
                        BusError::BusOff
                    }
                    e => {
                        self.stats.tx_errors += 1;
                        BusError::Io(e)
                    }
                };
                return if done + sent > 0 {
                    Ok(done + sent)
                } else {
                    Err(err)
                };
            }
            done += sent;
        }
        Ok(done)
    }

    /// One `recvmmsg(2)`: fills the receive batch, returns how many frames came (0: none).
    fn recv_batch(&mut self) -> Result<usize, BusError> {
        let mut iov: [libc::iovec; BATCH] = [libc::iovec {
            iov_base: std::ptr::null_mut(),
            iov_len: 0,
        }; BATCH];
        for (v, b) in iov.iter_mut().zip(self.rx.iter_mut()) {
            v.iov_base = b.0.as_mut_ptr().cast();
            v.iov_len = raw::CANFD_MTU;
        }
        // SAFETY: a zeroed mmsghdr is valid (null name and control, no flags).
        let mut hdr: [libc::mmsghdr; BATCH] = unsafe { std::mem::zeroed() };
        for (h, v) in hdr.iter_mut().zip(iov.iter_mut()) {
            h.msg_hdr.msg_iov = v;
            h.msg_hdr.msg_iovlen = 1;
        }
        // SAFETY: every header points at one iovec into self.rx, alive for the call.
        let r = unsafe {
            libc::recvmmsg(
                self.fd,
                hdr.as_mut_ptr(),
                BATCH as libc::c_uint,
                libc::MSG_DONTWAIT,
                std::ptr::null_mut(),
            )
        };
        if r < 0 {
            return match errno() {
                libc::EAGAIN | libc::EINTR => Ok(0),
                libc::ENETDOWN => Err(BusError::BusOff),
                e => Err(BusError::Io(e)),
            };
        }
        let k = r as usize;
        for (len, h) in self.rx_lens.iter_mut().zip(hdr.iter()).take(k) {
            *len = h.msg_len as usize;
        }
        self.rx_pos = 0;
        self.rx_len = k;
        Ok(k)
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
        self.send_batch(std::slice::from_ref(frame)).map(|_| ())
    }

    /// The next data, remote or error frame; bad reads are counted and skipped.
    fn try_recv(&mut self) -> Result<Option<Frame>, BusError> {
        loop {
            while self.rx_pos < self.rx_len {
                let i = self.rx_pos;
                self.rx_pos += 1;
                match raw::decode(&self.rx[i], self.rx_lens[i]) {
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
            if self.rx_drained {
                self.rx_drained = false;
                return Ok(None);
            }
            let k = self.recv_batch()?;
            if k == 0 {
                return Ok(None);
            }
            self.rx_drained = k < BATCH;
        }
    }
}
