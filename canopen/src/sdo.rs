//! Expedited SDO server and client.
//!
//! The server half checks a request against an [`ObjectDictionary`] and either answers it or
//! hands a checked write back to the device, which may still refuse it for device-specific
//! reasons (device state, PDO mapping rules) before storing it. The client half keeps one
//! outstanding request per server with a timeout (abort 0x05040000 on expiry).

use crate::Frame;
use crate::Instant;
use crate::cia301::{AbortCode, Address, Expedited, NodeId, SdoRequest, SdoResponse};
use crate::od::{ObjectDictionary, Slot};

/// What the server does with a request.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ServerAction {
    /// Send this response.
    Reply(SdoResponse),
    /// A write that passed access, length and range checks; the device stores `value` at
    /// `slot` (or refuses with its own abort) and then acknowledges.
    Write {
        addr: Address,
        slot: Slot,
        value: i64,
    },
    /// Nothing to send (the client aborted).
    Ignore,
}

/// Server side of one request.
pub fn serve(od: &ObjectDictionary, req: &SdoRequest) -> ServerAction {
    let abort = |addr, code| ServerAction::Reply(SdoResponse::Abort { addr, code });
    match *req {
        SdoRequest::Upload { addr } => match od.sdo_read(addr) {
            Ok(data) => ServerAction::Reply(SdoResponse::Upload { addr, data }),
            Err(code) => abort(addr, code),
        },
        SdoRequest::Download { addr, data } => match od.sdo_check_write(addr, &data) {
            Ok((slot, value)) => ServerAction::Write { addr, slot, value },
            Err(code) => abort(addr, code),
        },
        SdoRequest::Abort { .. } => ServerAction::Ignore,
        // A segment without an initiated segmented transfer has nothing to toggle against.
        SdoRequest::Unsupported { ccs: 0 | 3, addr } => abort(addr, AbortCode::TOGGLE),
        SdoRequest::Unsupported { addr, .. } => abort(addr, AbortCode::UNSUPPORTED),
        SdoRequest::Invalid { addr, .. } => abort(addr, AbortCode::COMMAND),
    }
}

/// The result of a client request.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SdoOutcome {
    Written { addr: Address },
    Read { addr: Address, data: Expedited },
    Aborted { addr: Address, code: AbortCode },
    TimedOut { addr: Address },
}

/// The client already waits for an answer.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
#[error("SDO client busy with 0x{:04X}:{}", .0.index, .0.sub)]
pub struct Busy(pub Address);

#[derive(Clone, Copy, Debug)]
struct Pending {
    addr: Address,
    upload: bool,
    deadline: Instant,
}

/// Expedited SDO client for one server.
#[derive(Clone, Debug)]
pub struct SdoClient {
    server: NodeId,
    timeout_us: u64,
    pending: Option<Pending>,
}

impl SdoClient {
    pub fn new(server: NodeId, timeout_us: u64) -> Self {
        SdoClient {
            server,
            timeout_us,
            pending: None,
        }
    }

    /// True while a request is outstanding.
    pub fn is_busy(&self) -> bool {
        self.pending.is_some()
    }

    /// Starts an expedited download; returns the request frame.
    pub fn write(&mut self, now: Instant, addr: Address, data: Expedited) -> Result<Frame, Busy> {
        self.start(now, addr, false)?;
        Ok(SdoRequest::Download { addr, data }.encode(self.server))
    }

    /// Starts an upload; returns the request frame.
    pub fn read(&mut self, now: Instant, addr: Address) -> Result<Frame, Busy> {
        self.start(now, addr, true)?;
        Ok(SdoRequest::Upload { addr }.encode(self.server))
    }

    fn start(&mut self, now: Instant, addr: Address, upload: bool) -> Result<(), Busy> {
        if let Some(p) = self.pending {
            return Err(Busy(p.addr));
        }
        self.pending = Some(Pending {
            addr,
            upload,
            deadline: now.add_micros(self.timeout_us),
        });
        Ok(())
    }

    /// Feeds a response from this client's server. Responses for another object or of the
    /// wrong kind are ignored (stale answers), leaving the request to time out.
    pub fn handle_response(&mut self, resp: &SdoResponse) -> Option<SdoOutcome> {
        let p = self.pending?;
        let outcome = match *resp {
            SdoResponse::DownloadAck { addr } if addr == p.addr && !p.upload => {
                SdoOutcome::Written { addr }
            }
            SdoResponse::Upload { addr, data } if addr == p.addr && p.upload => {
                SdoOutcome::Read { addr, data }
            }
            SdoResponse::Abort { addr, code } if addr == p.addr => {
                SdoOutcome::Aborted { addr, code }
            }
            _ => return None,
        };
        self.pending = None;
        Some(outcome)
    }

    /// When the outstanding request times out.
    pub fn deadline(&self) -> Option<Instant> {
        self.pending.map(|p| p.deadline)
    }

    /// On expiry: the abort frame to send (0x05040000) and the outcome.
    pub fn handle_timeout(&mut self, now: Instant) -> Option<(Frame, SdoOutcome)> {
        let p = self.pending?;
        if now < p.deadline {
            return None;
        }
        self.pending = None;
        let abort = SdoRequest::Abort {
            addr: p.addr,
            code: AbortCode::TIMEOUT,
        }
        .encode(self.server);
        Some((abort, SdoOutcome::TimedOut { addr: p.addr }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn client_matches_and_times_out() {
        let node = NodeId::new(4).unwrap();
        let mut c = SdoClient::new(node, 1000);
        let addr = Address {
            index: 0x6072,
            sub: 0,
        };
        let t0 = Instant::from_micros(50);
        let f = c.write(t0, addr, Expedited::from_value(500, 2)).unwrap();
        assert_eq!(f.id(), 0x604);
        assert_eq!(c.read(t0, addr), Err(Busy(addr)));
        let other = Address { index: 1, sub: 0 };
        assert_eq!(
            c.handle_response(&SdoResponse::DownloadAck { addr: other }),
            None
        );
        assert!(c.handle_timeout(Instant::from_micros(1049)).is_none());
        let (abort, out) = c.handle_timeout(Instant::from_micros(1050)).unwrap();
        assert_eq!(out, SdoOutcome::TimedOut { addr });
        assert_eq!(abort.data(), &[0x80, 0x72, 0x60, 0, 0x00, 0x00, 0x04, 0x05]);
        assert!(!c.is_busy());
        c.read(t0, addr).unwrap();
        assert_eq!(
            c.handle_response(&SdoResponse::Abort {
                addr,
                code: AbortCode::NO_OBJECT
            }),
            Some(SdoOutcome::Aborted {
                addr,
                code: AbortCode::NO_OBJECT
            })
        );
    }
}
