//! Safe binding to Debian's liblcm (1.3), plus a pure-Rust LCM log reader/writer.
//!
//! # Threading rules (enforced by the types)
//!
//! liblcm must not be entered from two threads at once: concurrent publishing has been
//! reported to corrupt its state. Here:
//!
//! - [`Lcm`] owns one `lcm_t`. It is `Send` (create it, then move it to the loop thread) but
//!   not `Sync`, and every operation takes `&mut self`, so only one thread can publish or
//!   handle at a time. There is no way to share it.
//! - Other threads publish through a [`Publisher`] (from [`Lcm::publisher`]): it queues the
//!   encoded bytes on a bounded crossbeam channel, and the owner thread publishes them at the
//!   start of every `handle*` call or in [`Lcm::flush_outbox`].
//! - Handlers run inside `handle*` on the owner thread. A panicking handler is caught before
//!   it can unwind into C; `handle*` then returns [`Error::HandlerPanicked`] and the
//!   subscription stays active (its panic count is in [`SubscriptionStats`]).
//!
//! # Receiving
//!
//! [`Lcm::subscribe`] decodes every message into a fresh value; [`Lcm::subscribe_into`]
//! decodes with `decode_into` into one value kept in the subscription, so a 1 kHz subscriber
//! does not allocate. Messages that fail to decode are counted per channel
//! ([`Lcm::decode_failures`]) instead of reaching the handler. The udpm provider's
//! `LCM_SELF_TEST` channel is never delivered, even to a `.*` subscription.
//!
//! # Publishing
//!
//! [`Lcm::publish`] encodes into a buffer kept in the handle and reuses a NUL-terminated
//! channel buffer, so after the first message of the largest size nothing is allocated.
//!
//! # liblcm 1.3.1 behaviour the tests pin down
//!
//! - Queue capacity ([`Lcm::set_queue_capacity`]) is enforced by udpm only, which keeps
//!   capacity + 1 messages; memq queues without limit.
//! - The file:// reader reports playback time as `recv_utime`, not the logged timestamp.
//! - lcm-logger keeps the default queue of 30 and drops bursts beyond it, and flushes its file
//!   only when a message arrives after the flush interval.
//!
//! # URLs
//!
//! [`DEFAULT_URL`] is udpm with ttl=0 (never leaves the host); [`MEMQ_URL`] is an in-process
//! queue for tests; [`Lcm::log_writer`] / [`Lcm::log_reader`] use liblcm's `file://` provider.
//! The [`log`] module reads and writes the same files without liblcm.
//!
//! # Direct udpm input for 1 kHz loops
//!
//! [`udpm_rx::UdpmRx`] reads the udpm group from the process's own socket (one `recvmmsg`
//! per cycle, no receive thread), byte-compatible with liblcm, which stays the publisher.

mod error;
mod handle;
pub mod log;
mod sys;
pub mod udpm_rx;

pub use error::{DecodeFailure, Error, Result};
pub use handle::{
    DEFAULT_QUEUE_CAPACITY, DEFAULT_URL, Lcm, MAX_CHANNEL_LEN, MAX_MESSAGE_SIZE, MEMQ_URL,
    Publisher, Received, SELF_TEST_CHANNEL, SubscriptionId, SubscriptionStats,
};
