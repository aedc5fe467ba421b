//! A tiny non-blocking CAN bus trait and an in-memory bus for tests.
//!
//! The SocketCAN adapter implementing [`CanBus`] lives in the binaries; the protocol cores never
//! see a bus at all (they only exchange [`Frame`] values), so this trait is what the binaries
//! and tests use to carry frames between cores.

use crate::Frame;
use std::cell::RefCell;
use std::collections::VecDeque;
use std::rc::Rc;
use thiserror::Error;

/// Portable bus error kinds (like embedded-can's `ErrorKind`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Error)]
pub enum BusError {
    /// The transmit queue is full; try again later.
    #[error("transmit queue full")]
    WouldBlock,
    /// The controller is bus-off and does not take part in traffic.
    #[error("controller is bus-off")]
    BusOff,
    /// The frame needs CAN FD but the bus is classic.
    #[error("CAN FD frame on a classic-only bus")]
    FdNotSupported,
    /// Any other OS-level error (errno).
    #[error("bus I/O error (errno {0})")]
    Io(i32),
}

/// Non-blocking send and receive of frames.
pub trait CanBus {
    /// Queues `frame` for transmission without blocking.
    fn send(&mut self, frame: &Frame) -> Result<(), BusError>;
    /// Returns the next received frame, `Ok(None)` when nothing is waiting.
    fn try_recv(&mut self) -> Result<Option<Frame>, BusError>;
}

struct Port {
    rx: VecDeque<Frame>,
    bus_off: bool,
}

struct Inner {
    ports: Vec<Port>,
    capacity: usize,
    fd: bool,
    delivered: u64,
    overflowed: u64,
}

/// An in-memory bus: every frame one port sends is delivered, in order, to every other port
/// (no loopback to the sender), immediately. Single-threaded by design: tests step the nodes.
#[derive(Clone)]
pub struct MemBus {
    inner: Rc<RefCell<Inner>>,
}

/// One node's attachment to a [`MemBus`].
pub struct MemPort {
    inner: Rc<RefCell<Inner>>,
    index: usize,
}

impl MemBus {
    /// A bus whose ports each buffer at most `capacity` received frames; `fd` allows CAN FD.
    pub fn new(capacity: usize, fd: bool) -> Self {
        MemBus {
            inner: Rc::new(RefCell::new(Inner {
                ports: Vec::new(),
                capacity,
                fd,
                delivered: 0,
                overflowed: 0,
            })),
        }
    }

    /// Attaches a new node.
    pub fn attach(&self) -> MemPort {
        let mut inner = self.inner.borrow_mut();
        let cap = inner.capacity;
        inner.ports.push(Port {
            rx: VecDeque::with_capacity(cap),
            bus_off: false,
        });
        MemPort {
            inner: Rc::clone(&self.inner),
            index: inner.ports.len() - 1,
        }
    }

    /// Frames sent on the bus so far (each counted once, whatever the number of receivers).
    pub fn delivered(&self) -> u64 {
        self.inner.borrow().delivered
    }

    /// Frames lost because a receiver's buffer was full.
    pub fn overflowed(&self) -> u64 {
        self.inner.borrow().overflowed
    }
}

impl MemPort {
    /// Simulates bus-off: the port neither sends nor receives until cleared.
    pub fn set_bus_off(&mut self, off: bool) {
        self.inner.borrow_mut().ports[self.index].bus_off = off;
    }
}

impl CanBus for MemPort {
    fn send(&mut self, frame: &Frame) -> Result<(), BusError> {
        let mut inner = self.inner.borrow_mut();
        if inner.ports[self.index].bus_off {
            return Err(BusError::BusOff);
        }
        if frame.is_fd() && !inner.fd {
            return Err(BusError::FdNotSupported);
        }
        let cap = inner.capacity;
        let mut lost = 0;
        for (i, port) in inner.ports.iter_mut().enumerate() {
            if i == self.index || port.bus_off {
                continue;
            }
            if port.rx.len() < cap {
                port.rx.push_back(*frame);
            } else {
                lost += 1;
            }
        }
        inner.overflowed += lost;
        inner.delivered += 1;
        Ok(())
    }

    fn try_recv(&mut self) -> Result<Option<Frame>, BusError> {
        let mut inner = self.inner.borrow_mut();
        let port = &mut inner.ports[self.index];
        if port.bus_off {
            return Err(BusError::BusOff);
        }
        Ok(port.rx.pop_front())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn broadcast_without_loopback_and_bus_off() {
        let bus = MemBus::new(2, false);
        let mut a = bus.attach();
        let mut b = bus.attach();
        let mut c = bus.attach();
        let f = Frame::new(0x80, &[]).unwrap();
        a.send(&f).unwrap();
        assert_eq!(a.try_recv(), Ok(None));
        assert_eq!(b.try_recv(), Ok(Some(f)));
        assert_eq!(c.try_recv(), Ok(Some(f)));
        let fd = Frame::new_fd(0x181, &[0; 12], true).unwrap();
        assert_eq!(a.send(&fd), Err(BusError::FdNotSupported));
        c.set_bus_off(true);
        assert_eq!(c.send(&f), Err(BusError::BusOff));
        for _ in 0..3 {
            a.send(&f).unwrap();
        }
        assert_eq!(bus.overflowed(), 1, "b holds 2, the third is lost");
        assert_eq!(bus.delivered(), 4);
    }
}
