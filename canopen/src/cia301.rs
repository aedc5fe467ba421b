//! CiA 301 services: COB-ID arithmetic and the codecs of NMT, heartbeat, SYNC, EMCY, SDO
//! (expedited) and PDO frames. Every decoder takes any frame and returns `Err`, never panics.

use crate::Frame;
use thiserror::Error;

/// NMT command identifier.
pub const NMT_ID: u16 = 0x000;
/// SYNC identifier.
pub const SYNC_ID: u16 = 0x080;

/// A CANopen node id, 1..=127.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct NodeId(u8);

impl NodeId {
    /// Checks the 1..=127 range.
    pub fn new(id: u8) -> Result<Self, DecodeError> {
        if (1..=127).contains(&id) {
            Ok(NodeId(id))
        } else {
            Err(DecodeError::BadNodeId(id))
        }
    }

    /// The raw id.
    pub fn get(self) -> u8 {
        self.0
    }

    /// EMCY producer id 0x080 + n.
    pub fn emcy_id(self) -> u16 {
        0x080 + self.0 as u16
    }
    /// Default TPDO1 id 0x180 + n (drive -> host).
    pub fn tpdo1_id(self) -> u16 {
        0x180 + self.0 as u16
    }
    /// Default RPDO1 id 0x200 + n (host -> drive).
    pub fn rpdo1_id(self) -> u16 {
        0x200 + self.0 as u16
    }
    /// SDO server -> client id 0x580 + n.
    pub fn sdo_tx_id(self) -> u16 {
        0x580 + self.0 as u16
    }
    /// SDO client -> server id 0x600 + n.
    pub fn sdo_rx_id(self) -> u16 {
        0x600 + self.0 as u16
    }
    /// Heartbeat / boot-up id 0x700 + n.
    pub fn heartbeat_id(self) -> u16 {
        0x700 + self.0 as u16
    }
}

/// Why a frame is not the message a decoder expected.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Error)]
pub enum DecodeError {
    #[error("frame id 0x{got:03X} is not a {what} id")]
    WrongId { what: &'static str, got: u16 },
    #[error("{what} frame has {got} data bytes, expected {expected}")]
    WrongLength {
        what: &'static str,
        expected: &'static str,
        got: usize,
    },
    #[error("remote or error frame where a data frame was expected")]
    NotData,
    #[error("node id {0} outside 1..=127")]
    BadNodeId(u8),
    #[error("unknown NMT command specifier 0x{0:02X}")]
    UnknownNmtCommand(u8),
    #[error("unknown NMT state 0x{0:02X} in heartbeat")]
    UnknownNmtState(u8),
}

fn data_frame(f: &Frame) -> Result<&[u8], DecodeError> {
    if f.is_data() {
        Ok(f.data())
    } else {
        Err(DecodeError::NotData)
    }
}

fn frame(id: u16, data: &[u8]) -> Frame {
    // Ids and lengths below are built from checked values, so this cannot fail; fall back to an
    // empty frame rather than panic if that invariant is ever broken.
    Frame::new(id, data).unwrap_or_else(|_| Frame::error(0, &[]))
}

/// What an identifier is in the pre-defined connection set.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CobKind {
    Nmt,
    Sync,
    Emcy(u8),
    /// Transmit PDO `k` (1..=4) of node `n`.
    Tpdo(u8, u8),
    /// Receive PDO `k` (1..=4) of node `n`.
    Rpdo(u8, u8),
    SdoTx(u8),
    SdoRx(u8),
    Heartbeat(u8),
    Other,
}

/// Classifies an id by the pre-defined connection set (function code in bits 7..10).
pub fn classify(id: u16) -> CobKind {
    let node = (id & 0x7F) as u8;
    let fc = id >> 7;
    match (fc, node) {
        (0, 0) => CobKind::Nmt,
        (1, 0) => CobKind::Sync,
        (1, n) => CobKind::Emcy(n),
        (3, n) if n > 0 => CobKind::Tpdo(1, n),
        (4, n) if n > 0 => CobKind::Rpdo(1, n),
        (5, n) if n > 0 => CobKind::Tpdo(2, n),
        (6, n) if n > 0 => CobKind::Rpdo(2, n),
        (7, n) if n > 0 => CobKind::Tpdo(3, n),
        (8, n) if n > 0 => CobKind::Rpdo(3, n),
        (9, n) if n > 0 => CobKind::Tpdo(4, n),
        (10, n) if n > 0 => CobKind::Rpdo(4, n),
        (11, n) if n > 0 => CobKind::SdoTx(n),
        (12, n) if n > 0 => CobKind::SdoRx(n),
        (14, n) if n > 0 => CobKind::Heartbeat(n),
        _ => CobKind::Other,
    }
}

// ---------------------------------------------------------------- NMT

/// NMT command specifiers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum NmtCommand {
    Start = 0x01,
    Stop = 0x02,
    EnterPreOperational = 0x80,
    ResetNode = 0x81,
    ResetCommunication = 0x82,
}

/// An NMT command to one node (`target` 1..=127) or all (`target` 0).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Nmt {
    pub command: NmtCommand,
    pub target: u8,
}

impl Nmt {
    pub fn encode(&self) -> Frame {
        frame(NMT_ID, &[self.command as u8, self.target & 0x7F])
    }

    pub fn decode(f: &Frame) -> Result<Self, DecodeError> {
        if f.id() != NMT_ID {
            return Err(DecodeError::WrongId {
                what: "NMT",
                got: f.id(),
            });
        }
        let d = data_frame(f)?;
        if d.len() != 2 {
            return Err(DecodeError::WrongLength {
                what: "NMT",
                expected: "2",
                got: d.len(),
            });
        }
        let command = match d[0] {
            0x01 => NmtCommand::Start,
            0x02 => NmtCommand::Stop,
            0x80 => NmtCommand::EnterPreOperational,
            0x81 => NmtCommand::ResetNode,
            0x82 => NmtCommand::ResetCommunication,
            c => return Err(DecodeError::UnknownNmtCommand(c)),
        };
        if d[1] > 127 {
            return Err(DecodeError::BadNodeId(d[1]));
        }
        Ok(Nmt {
            command,
            target: d[1],
        })
    }

    /// True when this command addresses `node`.
    pub fn addresses(&self, node: NodeId) -> bool {
        self.target == 0 || self.target == node.get()
    }
}

// ---------------------------------------------------------------- heartbeat

/// NMT states as a heartbeat reports them. `BootUp` is the boot-up message.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum NmtState {
    BootUp = 0x00,
    Stopped = 0x04,
    Operational = 0x05,
    PreOperational = 0x7F,
}

/// A heartbeat (or boot-up) message, id 0x700 + n, one byte of NMT state.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Heartbeat {
    pub node: NodeId,
    pub state: NmtState,
}

impl Heartbeat {
    pub fn encode(&self) -> Frame {
        frame(self.node.heartbeat_id(), &[self.state as u8])
    }

    pub fn decode(f: &Frame) -> Result<Self, DecodeError> {
        let node = match classify(f.id()) {
            CobKind::Heartbeat(n) => NodeId::new(n)?,
            _ => {
                return Err(DecodeError::WrongId {
                    what: "heartbeat",
                    got: f.id(),
                });
            }
        };
        let d = data_frame(f)?;
        if d.len() != 1 {
            return Err(DecodeError::WrongLength {
                what: "heartbeat",
                expected: "1",
                got: d.len(),
            });
        }
        // Bit 7 is the node-guarding toggle; heartbeat leaves it 0 but tolerate it.
        let state = match d[0] & 0x7F {
            0x00 => NmtState::BootUp,
            0x04 => NmtState::Stopped,
            0x05 => NmtState::Operational,
            0x7F => NmtState::PreOperational,
            s => return Err(DecodeError::UnknownNmtState(s)),
        };
        Ok(Heartbeat { node, state })
    }
}

// ---------------------------------------------------------------- SYNC

/// SYNC, id 0x080, empty or with a one-byte counter (1..=240).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Sync {
    pub counter: Option<u8>,
}

impl Sync {
    pub fn encode(&self) -> Frame {
        match self.counter {
            Some(c) => frame(SYNC_ID, &[c]),
            None => frame(SYNC_ID, &[]),
        }
    }

    pub fn decode(f: &Frame) -> Result<Self, DecodeError> {
        if f.id() != SYNC_ID {
            return Err(DecodeError::WrongId {
                what: "SYNC",
                got: f.id(),
            });
        }
        match data_frame(f)? {
            [] => Ok(Sync { counter: None }),
            [c] => Ok(Sync { counter: Some(*c) }),
            d => Err(DecodeError::WrongLength {
                what: "SYNC",
                expected: "0 or 1",
                got: d.len(),
            }),
        }
    }
}

// ---------------------------------------------------------------- EMCY

/// Error codes this crate emits (CiA 301 / CiA 402 tables).
pub mod emcy_code {
    /// Error reset or no error (sent when a fault is cleared).
    pub const NO_ERROR: u16 = 0x0000;
    /// Generic error.
    pub const GENERIC: u16 = 0x1000;
    /// Communication, generic (used when NMT leaves Operational with the power stage on).
    pub const COMMUNICATION: u16 = 0x8100;
    /// Heartbeat / life-guard error.
    pub const HEARTBEAT: u16 = 0x8130;
    /// PDO not processed due to length error.
    pub const PDO_LENGTH: u16 = 0x8210;
    /// CiA 402 "sync controller" error, used for SYNC loss.
    pub const SYNC_LOSS: u16 = 0x8700;
}

/// An emergency message, id 0x080 + n: error code, error register (0x1001), 5 manufacturer bytes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Emcy {
    pub node: NodeId,
    pub error_code: u16,
    pub error_register: u8,
    pub manufacturer: [u8; 5],
}

impl Emcy {
    pub fn encode(&self) -> Frame {
        let c = self.error_code.to_le_bytes();
        let m = self.manufacturer;
        frame(
            self.node.emcy_id(),
            &[
                c[0],
                c[1],
                self.error_register,
                m[0],
                m[1],
                m[2],
                m[3],
                m[4],
            ],
        )
    }

    pub fn decode(f: &Frame) -> Result<Self, DecodeError> {
        let node = match classify(f.id()) {
            CobKind::Emcy(n) => NodeId::new(n)?,
            _ => {
                return Err(DecodeError::WrongId {
                    what: "EMCY",
                    got: f.id(),
                });
            }
        };
        let d = data_frame(f)?;
        if d.len() != 8 {
            return Err(DecodeError::WrongLength {
                what: "EMCY",
                expected: "8",
                got: d.len(),
            });
        }
        Ok(Emcy {
            node,
            error_code: u16::from_le_bytes([d[0], d[1]]),
            error_register: d[2],
            manufacturer: [d[3], d[4], d[5], d[6], d[7]],
        })
    }
}

// ---------------------------------------------------------------- SDO

/// An SDO abort code (CiA 301 table 22).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct AbortCode(pub u32);

impl AbortCode {
    /// Toggle bit not alternated.
    pub const TOGGLE: AbortCode = AbortCode(0x0503_0000);
    /// SDO protocol timed out.
    pub const TIMEOUT: AbortCode = AbortCode(0x0504_0000);
    /// Client/server command specifier not valid or unknown.
    pub const COMMAND: AbortCode = AbortCode(0x0504_0001);
    /// Unsupported access to an object (here: segmented and block transfers).
    pub const UNSUPPORTED: AbortCode = AbortCode(0x0601_0000);
    /// Attempt to read a write-only object.
    pub const WRITE_ONLY: AbortCode = AbortCode(0x0601_0001);
    /// Attempt to write a read-only object.
    pub const READ_ONLY: AbortCode = AbortCode(0x0601_0002);
    /// Object does not exist in the object dictionary.
    pub const NO_OBJECT: AbortCode = AbortCode(0x0602_0000);
    /// Object cannot be mapped to the PDO.
    pub const NOT_MAPPABLE: AbortCode = AbortCode(0x0604_0041);
    /// Number and length of mapped objects exceed the PDO length.
    pub const PDO_TOO_LONG: AbortCode = AbortCode(0x0604_0042);
    /// Data type does not match, length of service parameter does not match.
    pub const LENGTH: AbortCode = AbortCode(0x0607_0010);
    /// Sub-index does not exist.
    pub const NO_SUBINDEX: AbortCode = AbortCode(0x0609_0011);
    /// Invalid value for parameter (download only).
    pub const INVALID_VALUE: AbortCode = AbortCode(0x0609_0030);
    /// Value of parameter written too high.
    pub const TOO_HIGH: AbortCode = AbortCode(0x0609_0031);
    /// Value of parameter written too low.
    pub const TOO_LOW: AbortCode = AbortCode(0x0609_0032);
    /// General error.
    pub const GENERAL: AbortCode = AbortCode(0x0800_0000);
    /// Data cannot be transferred or stored because of the present device state.
    pub const DEVICE_STATE: AbortCode = AbortCode(0x0800_0022);
}

impl core::fmt::Display for AbortCode {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        let what = match *self {
            AbortCode::TOGGLE => "toggle bit not alternated",
            AbortCode::TIMEOUT => "SDO protocol timed out",
            AbortCode::COMMAND => "command specifier not valid",
            AbortCode::UNSUPPORTED => "unsupported access",
            AbortCode::WRITE_ONLY => "object is write-only",
            AbortCode::READ_ONLY => "object is read-only",
            AbortCode::NO_OBJECT => "object does not exist",
            AbortCode::NOT_MAPPABLE => "object cannot be mapped",
            AbortCode::PDO_TOO_LONG => "mapping exceeds PDO length",
            AbortCode::LENGTH => "length does not match",
            AbortCode::NO_SUBINDEX => "sub-index does not exist",
            AbortCode::INVALID_VALUE => "invalid value",
            AbortCode::TOO_HIGH => "value too high",
            AbortCode::TOO_LOW => "value too low",
            AbortCode::DEVICE_STATE => "not possible in present device state",
            _ => "error",
        };
        write!(f, "0x{:08X} ({what})", self.0)
    }
}

/// Object address: index and sub-index.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Address {
    pub index: u16,
    pub sub: u8,
}

/// Up to four bytes of expedited SDO data.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Expedited {
    pub data: [u8; 4],
    /// 1..=4; `None` if the sender did not indicate the size.
    pub len: Option<u8>,
}

impl Expedited {
    /// Little-endian bytes of `value` truncated to `len` (1..=4) bytes.
    pub fn from_value(value: u32, len: u8) -> Self {
        Expedited {
            data: value.to_le_bytes(),
            len: Some(len.clamp(1, 4)),
        }
    }

    /// The indicated bytes (all four if the size was not indicated).
    pub fn bytes(&self) -> &[u8] {
        &self.data[..self.len.unwrap_or(4).clamp(1, 4) as usize]
    }

    /// The value, zero-extended.
    pub fn value(&self) -> u32 {
        let mut b = [0u8; 4];
        let n = self.bytes().len();
        b[..n].copy_from_slice(self.bytes());
        u32::from_le_bytes(b)
    }
}

/// Client -> server SDO messages (id 0x600 + n).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SdoRequest {
    /// Expedited initiate download (write).
    Download { addr: Address, data: Expedited },
    /// Initiate upload (read).
    Upload { addr: Address },
    /// Abort by the client.
    Abort { addr: Address, code: AbortCode },
    /// A valid command this server does not implement (segmented/block transfers).
    Unsupported { ccs: u8, addr: Address },
    /// An unknown command specifier.
    Invalid { ccs: u8, addr: Address },
}

/// Server -> client SDO messages (id 0x580 + n).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SdoResponse {
    /// Download confirmed.
    DownloadAck { addr: Address },
    /// Expedited upload response.
    Upload { addr: Address, data: Expedited },
    /// Abort by the server.
    Abort { addr: Address, code: AbortCode },
    /// A response this client does not implement (segmented upload) or cannot parse.
    Unsupported { scs: u8, addr: Address },
}

fn addr_of(d: &[u8]) -> Address {
    Address {
        index: u16::from_le_bytes([d[1], d[2]]),
        sub: d[3],
    }
}

fn sdo_bytes(cmd: u8, addr: Address, payload: [u8; 4]) -> [u8; 8] {
    let i = addr.index.to_le_bytes();
    [
        cmd, i[0], i[1], addr.sub, payload[0], payload[1], payload[2], payload[3],
    ]
}

fn expedited_cmd(base: u8, data: &Expedited) -> u8 {
    match data.len {
        Some(n) => base | ((4 - n.clamp(1, 4)) << 2) | 0x03,
        None => base | 0x02,
    }
}

fn parse_expedited(cmd: u8, d: &[u8]) -> Expedited {
    let len = if cmd & 0x01 != 0 {
        Some(4 - ((cmd >> 2) & 0x03))
    } else {
        None
    };
    Expedited {
        data: [d[4], d[5], d[6], d[7]],
        len,
    }
}

fn sdo_payload<'a>(f: &'a Frame, what: &'static str) -> Result<&'a [u8], DecodeError> {
    let d = data_frame(f)?;
    if d.len() != 8 {
        return Err(DecodeError::WrongLength {
            what,
            expected: "8",
            got: d.len(),
        });
    }
    Ok(d)
}

impl SdoRequest {
    /// Encodes for the server `node`.
    pub fn encode(&self, node: NodeId) -> Frame {
        let bytes = match *self {
            SdoRequest::Download { addr, data } => {
                let mut p = [0u8; 4];
                p[..data.bytes().len()].copy_from_slice(data.bytes());
                sdo_bytes(expedited_cmd(0x20, &data), addr, p)
            }
            SdoRequest::Upload { addr } => sdo_bytes(0x40, addr, [0; 4]),
            SdoRequest::Abort { addr, code } => sdo_bytes(0x80, addr, code.0.to_le_bytes()),
            SdoRequest::Unsupported { ccs, addr } | SdoRequest::Invalid { ccs, addr } => {
                sdo_bytes((ccs & 0x07) << 5, addr, [0; 4])
            }
        };
        frame(node.sdo_rx_id(), &bytes)
    }

    /// Decodes a request; returns the addressed server node too.
    pub fn decode(f: &Frame) -> Result<(NodeId, Self), DecodeError> {
        let node = match classify(f.id()) {
            CobKind::SdoRx(n) => NodeId::new(n)?,
            _ => {
                return Err(DecodeError::WrongId {
                    what: "SDO request",
                    got: f.id(),
                });
            }
        };
        let d = sdo_payload(f, "SDO request")?;
        let cmd = d[0];
        let addr = addr_of(d);
        let ccs = cmd >> 5;
        let req = match ccs {
            1 if cmd & 0x02 != 0 => SdoRequest::Download {
                addr,
                data: parse_expedited(cmd, d),
            },
            2 => SdoRequest::Upload { addr },
            4 => SdoRequest::Abort {
                addr,
                code: AbortCode(u32::from_le_bytes([d[4], d[5], d[6], d[7]])),
            },
            // Segmented download initiate (1 without e), segments (0, 3), block (5, 6).
            0 | 1 | 3 | 5 | 6 => SdoRequest::Unsupported { ccs, addr },
            _ => SdoRequest::Invalid { ccs, addr },
        };
        Ok((node, req))
    }
}

impl SdoResponse {
    /// Encodes as sent by the server `node`.
    pub fn encode(&self, node: NodeId) -> Frame {
        let bytes = match *self {
            SdoResponse::DownloadAck { addr } => sdo_bytes(0x60, addr, [0; 4]),
            SdoResponse::Upload { addr, data } => {
                let mut p = [0u8; 4];
                p[..data.bytes().len()].copy_from_slice(data.bytes());
                sdo_bytes(expedited_cmd(0x40, &data), addr, p)
            }
            SdoResponse::Abort { addr, code } => sdo_bytes(0x80, addr, code.0.to_le_bytes()),
            SdoResponse::Unsupported { scs, addr } => sdo_bytes((scs & 0x07) << 5, addr, [0; 4]),
        };
        frame(node.sdo_tx_id(), &bytes)
    }

    /// Decodes a response; returns the answering server node too.
    pub fn decode(f: &Frame) -> Result<(NodeId, Self), DecodeError> {
        let node = match classify(f.id()) {
            CobKind::SdoTx(n) => NodeId::new(n)?,
            _ => {
                return Err(DecodeError::WrongId {
                    what: "SDO response",
                    got: f.id(),
                });
            }
        };
        let d = sdo_payload(f, "SDO response")?;
        let cmd = d[0];
        let addr = addr_of(d);
        let scs = cmd >> 5;
        let resp = match scs {
            3 => SdoResponse::DownloadAck { addr },
            2 if cmd & 0x02 != 0 => SdoResponse::Upload {
                addr,
                data: parse_expedited(cmd, d),
            },
            4 => SdoResponse::Abort {
                addr,
                code: AbortCode(u32::from_le_bytes([d[4], d[5], d[6], d[7]])),
            },
            _ => SdoResponse::Unsupported { scs, addr },
        };
        Ok((node, resp))
    }
}

// ---------------------------------------------------------------- PDO mapping entries

/// One PDO mapping entry as stored in 0x1600.. / 0x1A00..: index << 16 | sub << 8 | bit length.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MapEntry {
    pub addr: Address,
    pub bits: u8,
}

impl MapEntry {
    pub const fn new(index: u16, sub: u8, bits: u8) -> Self {
        MapEntry {
            addr: Address { index, sub },
            bits,
        }
    }

    pub fn to_u32(self) -> u32 {
        (self.addr.index as u32) << 16 | (self.addr.sub as u32) << 8 | self.bits as u32
    }

    pub fn from_u32(v: u32) -> Self {
        MapEntry {
            addr: Address {
                index: (v >> 16) as u16,
                sub: (v >> 8) as u8,
            },
            bits: v as u8,
        }
    }
}

/// COB-ID bit 31: the PDO does not exist / is not valid.
pub const COB_ID_INVALID: u32 = 0x8000_0000;

#[cfg(test)]
mod tests {
    use super::*;

    fn n(id: u8) -> NodeId {
        NodeId::new(id).unwrap()
    }

    #[test]
    fn nmt_round_trip_and_bytes() {
        let m = Nmt {
            command: NmtCommand::ResetNode,
            target: 3,
        };
        let f = m.encode();
        assert_eq!((f.id(), f.data()), (0, &[0x81, 3][..]));
        assert_eq!(Nmt::decode(&f), Ok(m));
        let bad = Frame::new(0, &[0x03, 1]).unwrap();
        assert_eq!(Nmt::decode(&bad), Err(DecodeError::UnknownNmtCommand(3)));
    }

    #[test]
    fn heartbeat_and_bootup() {
        let hb = Heartbeat {
            node: n(5),
            state: NmtState::BootUp,
        };
        let f = hb.encode();
        assert_eq!((f.id(), f.data()), (0x705, &[0][..]));
        assert_eq!(Heartbeat::decode(&f), Ok(hb));
        let f = Frame::new(0x705, &[0x7F]).unwrap();
        assert_eq!(
            Heartbeat::decode(&f).unwrap().state,
            NmtState::PreOperational
        );
        assert!(Heartbeat::decode(&Frame::new(0x700, &[5]).unwrap()).is_err());
    }

    #[test]
    fn emcy_layout() {
        let e = Emcy {
            node: n(2),
            error_code: 0x8700,
            error_register: 0x11,
            manufacturer: [1, 2, 3, 4, 5],
        };
        let f = e.encode();
        assert_eq!(f.id(), 0x082);
        assert_eq!(f.data(), &[0x00, 0x87, 0x11, 1, 2, 3, 4, 5]);
        assert_eq!(Emcy::decode(&f), Ok(e));
        assert!(Emcy::decode(&Sync { counter: None }.encode()).is_err());
    }

    #[test]
    fn sdo_expedited_command_bytes() {
        let addr = Address {
            index: 0x6060,
            sub: 0,
        };
        let req = SdoRequest::Download {
            addr,
            data: Expedited::from_value(10, 1),
        };
        let f = req.encode(n(1));
        assert_eq!(f.id(), 0x601);
        assert_eq!(f.data(), &[0x2F, 0x60, 0x60, 0x00, 10, 0, 0, 0]);
        assert_eq!(SdoRequest::decode(&f), Ok((n(1), req)));
        // 2-byte upload response: 0x4B; 4-byte download: 0x23.
        let up = SdoResponse::Upload {
            addr,
            data: Expedited::from_value(0x1234, 2),
        };
        assert_eq!(up.encode(n(1)).data()[0], 0x4B);
        let d4 = SdoRequest::Download {
            addr,
            data: Expedited::from_value(1, 4),
        };
        assert_eq!(d4.encode(n(1)).data()[0], 0x23);
        let ab = SdoResponse::Abort {
            addr,
            code: AbortCode::NO_OBJECT,
        };
        let f = ab.encode(n(1));
        assert_eq!(f.data(), &[0x80, 0x60, 0x60, 0, 0x00, 0x00, 0x02, 0x06]);
        assert_eq!(SdoResponse::decode(&f), Ok((n(1), ab)));
    }

    #[test]
    fn classify_predefined_set() {
        assert_eq!(classify(0x000), CobKind::Nmt);
        assert_eq!(classify(0x080), CobKind::Sync);
        assert_eq!(classify(0x083), CobKind::Emcy(3));
        assert_eq!(classify(0x183), CobKind::Tpdo(1, 3));
        assert_eq!(classify(0x203), CobKind::Rpdo(1, 3));
        assert_eq!(classify(0x583), CobKind::SdoTx(3));
        assert_eq!(classify(0x603), CobKind::SdoRx(3));
        assert_eq!(classify(0x703), CobKind::Heartbeat(3));
        assert_eq!(classify(0x77F), CobKind::Heartbeat(0x7F));
        assert_eq!(classify(0x7E5), CobKind::Other);
        assert_eq!(classify(0x680), CobKind::Other);
    }

    #[test]
    fn map_entry_packing() {
        let e = MapEntry::new(0x6064, 0, 32);
        assert_eq!(e.to_u32(), 0x6064_0020);
        assert_eq!(
            MapEntry::from_u32(0x6071_0010),
            MapEntry::new(0x6071, 0, 16)
        );
    }
}
