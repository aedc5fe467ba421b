//! The kernel's `can_frame` / `canfd_frame` byte layout, without libc structs.
//!
//! Both start with a native-endian 32-bit `can_id` (flags in the top three bits), a length
//! byte, a flags byte (FD only) and two reserved bytes, then the payload at offset 8:
//! 8 bytes for classic (`CAN_MTU` = 16), 64 for FD (`CANFD_MTU` = 72). A read of 16 bytes on an
//! FD socket is a classic frame.

use canopen::Frame;
use thiserror::Error;

/// Size of a classic `can_frame`.
pub const CAN_MTU: usize = 16;
/// Size of a `canfd_frame`.
pub const CANFD_MTU: usize = 72;

/// Extended (29-bit) frame format flag of `can_id`.
pub const CAN_EFF_FLAG: u32 = 0x8000_0000;
/// Remote transmission request flag of `can_id`.
pub const CAN_RTR_FLAG: u32 = 0x4000_0000;
/// Error frame flag of `can_id`.
pub const CAN_ERR_FLAG: u32 = 0x2000_0000;
/// Bit-rate switch flag of `canfd_frame.flags`.
pub const CANFD_BRS: u8 = 0x01;
/// "This is an FD frame" flag of `canfd_frame.flags` (Linux 5.14+, set on every FD frame).
pub const CANFD_FDF: u8 = 0x04;

/// A raw frame buffer, aligned like the kernel structs.
#[repr(C, align(8))]
#[derive(Clone, Copy)]
pub struct RawBuf(pub [u8; CANFD_MTU]);

impl Default for RawBuf {
    fn default() -> Self {
        RawBuf([0; CANFD_MTU])
    }
}

/// A raw read that is not a frame this adapter passes on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Error)]
pub enum DecodeError {
    #[error("read of {0} bytes is neither a CAN (16) nor a CAN FD (72) frame")]
    BadSize(usize),
    #[error("extended (29-bit) id 0x{0:08X}: CANopen uses 11-bit ids only")]
    Extended(u32),
    #[error("length byte {len} exceeds the {max}-byte frame")]
    BadLength { len: u8, max: usize },
}

/// What a raw read held.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Decoded {
    /// A data or remote frame.
    Frame(Frame),
    /// An error frame: the `can_id` error class bits and the 8 data bytes.
    Error { class: u32, data: [u8; 8] },
}

/// Encodes `f` into `buf`, returning the number of bytes to write (16 classic, 72 FD).
pub fn encode(f: &Frame, buf: &mut RawBuf) -> usize {
    buf.0 = [0; CANFD_MTU];
    let mut id = f.id() as u32;
    if f.is_remote() {
        id |= CAN_RTR_FLAG;
    }
    buf.0[0..4].copy_from_slice(&id.to_ne_bytes());
    buf.0[4] = f.len() as u8;
    let d = f.data();
    buf.0[8..8 + d.len()].copy_from_slice(d);
    if f.is_fd() {
        buf.0[5] = CANFD_FDF | if f.brs() { CANFD_BRS } else { 0 };
        CANFD_MTU
    } else {
        CAN_MTU
    }
}

/// Decodes the first `n` bytes of `buf` as a kernel read returned them.
pub fn decode(buf: &RawBuf, n: usize) -> Result<Decoded, DecodeError> {
    let (fd, max) = match n {
        CAN_MTU => (false, 8),
        CANFD_MTU => (true, 64),
        _ => return Err(DecodeError::BadSize(n)),
    };
    let b = &buf.0;
    let id = u32::from_ne_bytes([b[0], b[1], b[2], b[3]]);
    let len = b[4];
    if len as usize > max {
        return Err(DecodeError::BadLength { len, max });
    }
    if id & CAN_ERR_FLAG != 0 {
        let mut data = [0u8; 8];
        data.copy_from_slice(&b[8..16]);
        return Ok(Decoded::Error {
            class: id & 0x1FFF_FFFF,
            data,
        });
    }
    if id & CAN_EFF_FLAG != 0 {
        return Err(DecodeError::Extended(id & 0x1FFF_FFFF));
    }
    let sid = (id & 0x7FF) as u16;
    let payload = &b[8..8 + len as usize];
    let frame = if id & CAN_RTR_FLAG != 0 && !fd {
        Frame::remote(sid, len)
    } else if fd {
        Frame::new_fd(sid, payload, b[5] & CANFD_BRS != 0)
    } else {
        Frame::new(sid, payload)
    };
    // The id is masked to 11 bits and the length checked, so only a non-FD length (9..=63 not
    // in the FD table) can fail here; the kernel never produces one.
    frame
        .map(Decoded::Frame)
        .map_err(|_| DecodeError::BadLength { len, max })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn round_trip(f: Frame) -> (usize, Decoded) {
        let mut buf = RawBuf::default();
        let n = encode(&f, &mut buf);
        (n, decode(&buf, n).unwrap())
    }

    #[test]
    fn classic_fd_and_remote_round_trip() {
        let f = Frame::new(0x181, &[1, 2, 3, 4, 5, 6, 7, 8]).unwrap();
        assert_eq!(round_trip(f), (16, Decoded::Frame(f)));
        let f = Frame::new(0x080, &[]).unwrap();
        assert_eq!(round_trip(f), (16, Decoded::Frame(f)));
        let f = Frame::new_fd(0x205, &[0xA5; 12], true).unwrap();
        assert_eq!(round_trip(f), (72, Decoded::Frame(f)));
        let f = Frame::new_fd(0x205, &[0x5A; 64], false).unwrap();
        assert_eq!(round_trip(f), (72, Decoded::Frame(f)));
        let f = Frame::remote(0x701, 1).unwrap();
        assert_eq!(round_trip(f), (16, Decoded::Frame(f)));
    }

    #[test]
    fn kernel_layout() {
        let mut buf = RawBuf::default();
        let f = Frame::new_fd(0x7FF, &[9; 8], true).unwrap();
        assert_eq!(encode(&f, &mut buf), 72);
        assert_eq!(&buf.0[0..4], &0x7FFu32.to_ne_bytes());
        assert_eq!((buf.0[4], buf.0[5], buf.0[8], buf.0[16]), (8, 0x05, 9, 0));
    }

    #[test]
    fn bad_reads_are_errors_not_panics() {
        let mut buf = RawBuf::default();
        assert_eq!(decode(&buf, 15), Err(DecodeError::BadSize(15)));
        buf.0[4] = 9;
        assert_eq!(
            decode(&buf, 16),
            Err(DecodeError::BadLength { len: 9, max: 8 })
        );
        buf.0[4] = 10; // not an FD length
        assert!(matches!(
            decode(&buf, 72),
            Err(DecodeError::BadLength { len: 10, .. })
        ));
        buf.0[4] = 0;
        buf.0[0..4].copy_from_slice(&(CAN_EFF_FLAG | 0x1234_5678).to_ne_bytes());
        assert_eq!(decode(&buf, 16), Err(DecodeError::Extended(0x1234_5678)));
        // Every length byte and flag combination decodes or errors.
        for len in 0..=255u8 {
            for flags in [0, CAN_RTR_FLAG, CAN_ERR_FLAG, CAN_EFF_FLAG] {
                buf.0[0..4].copy_from_slice(&(flags | 0x123).to_ne_bytes());
                buf.0[4] = len;
                let _ = decode(&buf, 16);
                let _ = decode(&buf, 72);
            }
        }
    }

    #[test]
    fn error_frames_keep_class_and_data() {
        let mut buf = RawBuf::default();
        buf.0[0..4].copy_from_slice(&(CAN_ERR_FLAG | 0x44).to_ne_bytes());
        buf.0[4] = 8;
        buf.0[9] = 0x20;
        assert_eq!(
            decode(&buf, 16),
            Ok(Decoded::Error {
                class: 0x44,
                data: [0, 0x20, 0, 0, 0, 0, 0, 0]
            })
        );
    }
}
