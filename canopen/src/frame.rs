//! The CAN frame value type: 11-bit identifier, classic (<= 8 bytes) or CAN FD (<= 64 bytes).
//!
//! Like embedded-can's `Frame`, a plain value: no allocation, `Copy`, comparable in tests.

use thiserror::Error;

/// Largest 11-bit (base format) identifier.
pub const MAX_STANDARD_ID: u16 = 0x7FF;

/// Payload lengths a CAN FD frame can have (DLC 0..=15).
pub const FD_LENGTHS: [usize; 16] = [0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64];

const FLAG_FD: u8 = 1;
const FLAG_BRS: u8 = 2;
const FLAG_RTR: u8 = 4;
const FLAG_ERR: u8 = 8;

/// Why a frame could not be built.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Error)]
pub enum FrameError {
    #[error("CAN id 0x{0:X} does not fit in 11 bits")]
    IdTooLarge(u32),
    #[error("payload of {len} bytes exceeds the {max}-byte limit of a {kind} frame")]
    TooLong {
        len: usize,
        max: usize,
        kind: &'static str,
    },
    #[error("{0} bytes is not a CAN FD payload length (0..=8, 12, 16, 20, 24, 32, 48, 64)")]
    InvalidFdLength(usize),
}

/// One CAN or CAN FD frame with an 11-bit identifier.
///
/// Bytes past `len` are always zero, so derived equality compares only the payload.
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
pub struct Frame {
    id: u16,
    len: u8,
    flags: u8,
    data: [u8; 64],
}

impl Frame {
    /// A classic data frame (at most 8 bytes).
    pub fn new(id: u16, data: &[u8]) -> Result<Self, FrameError> {
        check_id(id)?;
        if data.len() > 8 {
            return Err(FrameError::TooLong {
                len: data.len(),
                max: 8,
                kind: "classic CAN",
            });
        }
        Ok(Self::raw(id, data, 0))
    }

    /// A CAN FD data frame; `data.len()` must be one of [`FD_LENGTHS`] (see [`fd_padded_len`]).
    /// `brs` switches to the data bit rate after arbitration.
    pub fn new_fd(id: u16, data: &[u8], brs: bool) -> Result<Self, FrameError> {
        check_id(id)?;
        if data.len() > 64 {
            return Err(FrameError::TooLong {
                len: data.len(),
                max: 64,
                kind: "CAN FD",
            });
        }
        if !FD_LENGTHS.contains(&data.len()) {
            return Err(FrameError::InvalidFdLength(data.len()));
        }
        let flags = FLAG_FD | if brs { FLAG_BRS } else { 0 };
        Ok(Self::raw(id, data, flags))
    }

    /// A classic remote (RTR) frame requesting `dlc` bytes.
    pub fn remote(id: u16, dlc: u8) -> Result<Self, FrameError> {
        check_id(id)?;
        if dlc > 8 {
            return Err(FrameError::TooLong {
                len: dlc as usize,
                max: 8,
                kind: "remote",
            });
        }
        let mut f = Self::raw(id, &[], FLAG_RTR);
        f.len = dlc;
        Ok(f)
    }

    /// An error frame as a controller reports it (SocketCAN puts the error class in the id and
    /// details in the data; here the class is kept in `id` masked to 11 bits).
    pub fn error(class: u16, data: &[u8]) -> Self {
        let n = data.len().min(8);
        Self::raw(class & MAX_STANDARD_ID, &data[..n], FLAG_ERR)
    }

    fn raw(id: u16, data: &[u8], flags: u8) -> Self {
        let mut buf = [0u8; 64];
        buf[..data.len()].copy_from_slice(data);
        Frame {
            id,
            len: data.len() as u8,
            flags,
            data: buf,
        }
    }

    /// The 11-bit identifier.
    pub fn id(&self) -> u16 {
        self.id
    }

    /// The payload (empty for remote frames).
    pub fn data(&self) -> &[u8] {
        if self.is_remote() {
            &[]
        } else {
            &self.data[..self.len as usize]
        }
    }

    /// Payload length, or the requested length of a remote frame.
    pub fn len(&self) -> usize {
        self.len as usize
    }

    /// True when the frame carries no payload bytes.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// A CAN FD frame.
    pub fn is_fd(&self) -> bool {
        self.flags & FLAG_FD != 0
    }

    /// A CAN FD frame with bit-rate switch.
    pub fn brs(&self) -> bool {
        self.flags & FLAG_BRS != 0
    }

    /// A remote transmission request.
    pub fn is_remote(&self) -> bool {
        self.flags & FLAG_RTR != 0
    }

    /// An error frame (reported by the controller, not sent by a node).
    pub fn is_error(&self) -> bool {
        self.flags & FLAG_ERR != 0
    }

    /// An ordinary data frame (neither remote nor error).
    pub fn is_data(&self) -> bool {
        self.flags & (FLAG_RTR | FLAG_ERR) == 0
    }

    /// Mutable payload, for fault injection (corrupting a frame in place).
    pub fn data_mut(&mut self) -> &mut [u8] {
        &mut self.data[..self.len as usize]
    }

    /// Shortens the payload to `len` bytes (no-op if already shorter), zeroing the rest.
    pub fn truncate(&mut self, len: usize) {
        if len < self.len as usize {
            self.data[len..].fill(0);
            self.len = len as u8;
        }
    }
}

impl core::fmt::Debug for Frame {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "{:03X}", self.id)?;
        if self.is_fd() {
            f.write_str(if self.brs() { "##1" } else { "##0" })?;
        } else {
            f.write_str("#")?;
        }
        if self.is_remote() {
            return write!(f, "R{}", self.len);
        }
        for b in self.data() {
            write!(f, "{b:02X}")?;
        }
        if self.is_error() {
            f.write_str(" (error)")?;
        }
        Ok(())
    }
}

fn check_id(id: u16) -> Result<(), FrameError> {
    if id > MAX_STANDARD_ID {
        Err(FrameError::IdTooLarge(id as u32))
    } else {
        Ok(())
    }
}

/// The smallest CAN FD payload length that holds `n` bytes, or `None` above 64.
pub fn fd_padded_len(n: usize) -> Option<usize> {
    FD_LENGTHS.iter().copied().find(|&l| l >= n)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn classic_limits_and_padding() {
        assert_eq!(Frame::new(0x800, &[]), Err(FrameError::IdTooLarge(0x800)));
        assert!(matches!(
            Frame::new(1, &[0; 9]),
            Err(FrameError::TooLong { len: 9, max: 8, .. })
        ));
        let f = Frame::new(0x181, &[1, 2, 3]).unwrap();
        assert_eq!(f.data(), &[1, 2, 3]);
        assert!(!f.is_fd() && f.is_data());
        assert_eq!(format!("{f:?}"), "181#010203");
    }

    #[test]
    fn fd_lengths() {
        assert_eq!(fd_padded_len(9), Some(12));
        assert_eq!(fd_padded_len(33), Some(48));
        assert_eq!(fd_padded_len(65), None);
        assert_eq!(
            Frame::new_fd(1, &[0; 9], true),
            Err(FrameError::InvalidFdLength(9))
        );
        let f = Frame::new_fd(0x181, &[0xAA; 12], true).unwrap();
        assert!(f.is_fd() && f.brs());
        assert_eq!(f.len(), 12);
    }

    #[test]
    fn remote_has_no_payload() {
        let f = Frame::remote(0x701, 1).unwrap();
        assert!(f.is_remote());
        assert_eq!(f.len(), 1);
        assert!(f.data().is_empty());
    }
}
