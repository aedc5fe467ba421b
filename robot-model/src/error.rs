//! One error type for loading and for calls; loading errors name the source and the element.

use thiserror::Error;

/// Everything that can go wrong in this crate. Nothing here panics on bad input.
#[derive(Debug, Error)]
pub enum Error {
    /// The file could not be read.
    #[error("{source_name}: cannot read file: {err}")]
    Io {
        /// File path or source label.
        source_name: String,
        /// Underlying error.
        err: std::io::Error,
    },
    /// The URDF is not well-formed XML or has a malformed element (urdf-rs reports which).
    #[error("{source_name}: URDF parse error: {msg}")]
    UrdfParse {
        /// File path or source label.
        source_name: String,
        /// Parser message.
        msg: String,
    },
    /// The drive TOML does not parse or has a missing/unknown/mistyped field.
    #[error("{source_name}: drive TOML error: {msg}")]
    TomlParse {
        /// File path or source label.
        source_name: String,
        /// Parser message (names the field and line).
        msg: String,
    },
    /// A semantically invalid element: the message names the element and field.
    #[error("{source_name}: {element}: {msg}")]
    Invalid {
        /// File path or source label.
        source_name: String,
        /// Element, e.g. `joint "joint_3" <axis>`.
        element: String,
        /// What is wrong.
        msg: String,
    },
    /// A frame name that the model does not have.
    #[error("unknown frame \"{0}\"")]
    UnknownFrame(String),
    /// A joint name that the model does not have.
    #[error("unknown joint \"{0}\"")]
    UnknownJoint(String),
    /// An argument of the wrong length.
    #[error("dimension mismatch for {what}: expected {expected}, got {got}")]
    Dimension {
        /// Which argument.
        what: &'static str,
        /// Expected length.
        expected: usize,
        /// Given length.
        got: usize,
    },
    /// The model does not have the structure a tailored algorithm needs.
    #[error("model structure: {0}")]
    Structure(String),
    /// A target that the arm cannot reach.
    #[error("target out of reach: {0}")]
    Unreachable(&'static str),
}

/// Crate result type.
pub type Result<T> = std::result::Result<T, Error>;

pub(crate) fn check_len(what: &'static str, expected: usize, got: usize) -> Result<()> {
    if expected == got {
        Ok(())
    } else {
        Err(Error::Dimension {
            what,
            expected,
            got,
        })
    }
}
