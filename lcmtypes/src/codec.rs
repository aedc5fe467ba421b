//! The encoding contract every generated type implements.
//!
//! An encoded message is the 8-byte big-endian fingerprint followed by the fields in
//! declaration order, as lcm-gen's `_encode` writes it.

use std::fmt;

/// A type that LCM can carry. Implemented by the generated code only.
pub trait Message: Sized {
    /// Fully qualified LCM name, e.g. `hil.joint_command`.
    const NAME: &'static str;
    /// The fingerprint written at the head of an encoded message (lcm-gen's `_get_hash()`,
    /// Java's `LCM_FINGERPRINT`).
    const FINGERPRINT: u64;

    /// Encoded size in bytes including the fingerprint.
    fn encoded_len(&self) -> usize;

    /// Encodes into `buf` (no allocation) and returns the number of bytes written.
    /// Fails when `buf` is too small or a length field disagrees with its array.
    fn encode(&self, buf: &mut [u8]) -> Result<usize, EncodeError>;

    /// Decodes a whole buffer; trailing bytes are an error.
    fn decode(buf: &[u8]) -> Result<Self, DecodeError>;

    /// Decodes into `self`, reusing the capacity of its arrays, so that a steady stream of
    /// same-sized messages decodes without allocating. On error `self` is unspecified but valid.
    fn decode_into(&mut self, buf: &[u8]) -> Result<(), DecodeError>;

    /// Convenience: encodes into a fresh `Vec` (not for 1 kHz paths).
    fn encode_to_vec(&self) -> Result<Vec<u8>, EncodeError> {
        let mut v = vec![0u8; self.encoded_len()];
        let n = self.encode(&mut v)?;
        v.truncate(n);
        Ok(v)
    }
}

/// Why encoding failed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum EncodeError {
    /// The caller's buffer holds fewer bytes than the message needs.
    BufferTooSmall { needed: usize, available: usize },
    /// A length field does not match the length of an array it sizes.
    LengthMismatch {
        field: &'static str,
        declared: i64,
        actual: usize,
    },
    /// A string is not ASCII or contains a NUL byte.
    InvalidString { field: &'static str },
}

/// Why decoding failed. Decoding never panics.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum DecodeError {
    /// The fingerprint at the head is not this type's.
    WrongFingerprint { expected: u64, found: u64 },
    /// The buffer ended inside a field.
    Truncated { field: &'static str },
    /// Bytes remained after the last field.
    TrailingBytes { count: usize },
    /// A length field is negative or larger than the buffer could hold.
    InvalidLength { field: &'static str, value: i64 },
    /// A string is unterminated, not ASCII, or its length prefix is wrong.
    InvalidString { field: &'static str },
    /// A boolean byte other than 0 or 1.
    InvalidBool { field: &'static str, value: u8 },
}

impl fmt::Display for EncodeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::BufferTooSmall { needed, available } => {
                write!(f, "buffer too small: need {needed} bytes, have {available}")
            }
            Self::LengthMismatch {
                field,
                declared,
                actual,
            } => {
                write!(
                    f,
                    "length field for `{field}` says {declared} but the array has {actual}"
                )
            }
            Self::InvalidString { field } => write!(f, "string `{field}` is not NUL-free ASCII"),
        }
    }
}

impl fmt::Display for DecodeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::WrongFingerprint { expected, found } => {
                write!(
                    f,
                    "wrong fingerprint: expected {expected:#018x}, found {found:#018x}"
                )
            }
            Self::Truncated { field } => write!(f, "buffer ends inside `{field}`"),
            Self::TrailingBytes { count } => write!(f, "{count} bytes after the last field"),
            Self::InvalidLength { field, value } => {
                write!(f, "invalid length {value} for `{field}`")
            }
            Self::InvalidString { field } => write!(f, "invalid string in `{field}`"),
            Self::InvalidBool { field, value } => write!(f, "invalid boolean {value} in `{field}`"),
        }
    }
}

impl std::error::Error for EncodeError {}
impl std::error::Error for DecodeError {}
