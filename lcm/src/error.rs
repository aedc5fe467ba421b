//! Errors of the liblcm binding. Each names the URL, channel or subscription involved.

use lcmtypes::{DecodeError, EncodeError};

/// Why an LCM operation failed.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// `lcm_create` returned NULL: bad URL, unknown provider, or (udpm) no multicast route.
    #[error(
        "liblcm could not open `{url}` (bad URL, missing file, or for udpm no multicast route: \
         `ip route add 224.0.0.0/4 dev lo`)"
    )]
    Open { url: String },
    /// The URL contains a NUL byte and cannot be passed to C.
    #[error("LCM URL `{url}` contains a NUL byte")]
    UrlNul { url: String },
    /// The channel name (or pattern) cannot be used.
    #[error("invalid LCM channel `{channel}`: {reason}")]
    InvalidChannel {
        channel: String,
        reason: &'static str,
    },
    /// The encoded message exceeds liblcm's limit.
    #[error("message on `{channel}` is {len} bytes, above liblcm's limit of {max}")]
    TooLarge {
        channel: String,
        len: usize,
        max: usize,
    },
    /// The typed message could not be encoded.
    #[error("cannot encode {type_name} for `{channel}`: {source}")]
    Encode {
        channel: String,
        type_name: &'static str,
        source: EncodeError,
    },
    /// `lcm_publish` reported failure.
    #[error("liblcm failed to publish on `{channel}`")]
    Publish { channel: String },
    /// `lcm_subscribe` returned NULL (e.g. an invalid regular expression).
    #[error("liblcm could not subscribe to `{channel}`")]
    Subscribe { channel: String },
    /// The subscription id is not (or no longer) known to this handle.
    #[error("unknown subscription id {0}")]
    UnknownSubscription(u64),
    /// `lcm_handle` / `lcm_handle_timeout` returned an error (for a file:// reader: end of log).
    #[error("liblcm handle failed (for a file:// log reader this means end of log)")]
    Handle,
    /// A handler panicked; the panic was caught before it could unwind into C.
    #[error("handler for `{channel}` panicked: {message}")]
    HandlerPanicked { channel: String, message: String },
    /// The cross-thread publishing queue is full (the owner thread is not draining it).
    #[error(
        "publisher outbox is full ({capacity} messages); the owner thread must call handle or flush_outbox"
    )]
    OutboxFull { capacity: usize },
    /// The owning `Lcm` was dropped; cross-thread publishing is no longer possible.
    #[error("the Lcm handle that owned this publisher was dropped")]
    OwnerGone,
}

impl Error {
    pub(crate) fn encode<M: lcmtypes::Message>(channel: &str, source: EncodeError) -> Self {
        Error::Encode {
            channel: channel.to_owned(),
            type_name: M::NAME,
            source,
        }
    }
}

/// A decode failure recorded by a typed subscription.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DecodeFailure {
    /// The channel the undecodable message arrived on.
    pub channel: String,
    /// Why it did not decode.
    pub error: DecodeError,
}

pub type Result<T, E = Error> = std::result::Result<T, E>;
