//! The owned liblcm handle: open, publish, subscribe, handle.

use std::collections::HashMap;
use std::ffi::{CStr, CString, c_char, c_int, c_void};
use std::os::fd::{AsRawFd, RawFd};
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::Path;
use std::ptr::NonNull;
use std::time::Duration;

use crossbeam_channel::{Receiver, Sender, TrySendError};
use lcmtypes::{DecodeError, Message};

use crate::error::{DecodeFailure, Error, Result};
use crate::sys;

/// The default URL: udpm on LCM's standard group and port with ttl=0, so nothing leaves the host.
pub const DEFAULT_URL: &str = "udpm://239.255.76.67:7667?ttl=0";
/// The in-process memory-queue provider (tests: deterministic, no network).
pub const MEMQ_URL: &str = "memq://";
/// Channel liblcm's udpm provider uses to test its own multicast loop; never delivered.
pub const SELF_TEST_CHANNEL: &str = "LCM_SELF_TEST";
/// Longest channel name liblcm accepts for publishing.
pub const MAX_CHANNEL_LEN: usize = sys::LCM_MAX_CHANNEL_NAME_LENGTH as usize;
/// Largest message liblcm transports.
pub const MAX_MESSAGE_SIZE: usize = sys::LCM_MAX_MESSAGE_SIZE as usize;
/// liblcm's default per-subscription queue capacity, in messages.
pub const DEFAULT_QUEUE_CAPACITY: usize = 30;

/// What a handler learns about a received message besides its payload.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Received<'a> {
    /// The channel it arrived on (differs per message for a regex subscription).
    pub channel: &'a str,
    /// liblcm's receive timestamp [µs since the Unix epoch]. liblcm 1.3.1's file:// reader
    /// stamps playback time here, not the logged time: use [`crate::log`] for that.
    pub recv_utime: i64,
}

/// Identifies one subscription of one [`Lcm`] handle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct SubscriptionId(u64);

/// Counters of one subscription, as returned by [`Lcm::stats`].
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct SubscriptionStats {
    /// Messages liblcm delivered to this subscription (excluding `LCM_SELF_TEST`).
    pub received: u64,
    /// Messages that decoded and whose handler returned normally.
    pub handled: u64,
    /// Messages that did not decode as the subscribed type.
    pub decode_failures: u64,
    /// Handler calls that panicked (caught at the C boundary).
    pub handler_panics: u64,
    /// The most recent decode failure, for diagnostics.
    pub last_decode_failure: Option<DecodeFailure>,
}

/// Decodes the payload and calls the user's handler.
type Dispatch = Box<dyn FnMut(&Received<'_>, &[u8]) -> Result<(), DecodeError> + Send>;

/// State liblcm's callback reaches through its `userdata` pointer.
struct SubState {
    pattern: String,
    dispatch: Dispatch,
    stats: SubscriptionStats,
    /// Decode failures per concrete channel (a regex subscription spans several).
    failures_by_channel: HashMap<String, u64>,
    /// A caught panic (channel, message), reported by the next `handle*` return.
    pending_panic: Option<(String, String)>,
}

impl SubState {
    fn record_failure(&mut self, channel: &str, error: DecodeError) {
        self.stats.decode_failures += 1;
        match self.failures_by_channel.get_mut(channel) {
            Some(n) => *n += 1,
            None => {
                self.failures_by_channel.insert(channel.to_owned(), 1);
            }
        }
        self.stats.last_decode_failure = Some(DecodeFailure {
            channel: channel.to_owned(),
            error,
        });
    }
}

struct SubEntry {
    id: SubscriptionId,
    /// From `Box::into_raw`; freed after `lcm_unsubscribe` or `lcm_destroy`.
    state: *mut SubState,
    c_sub: NonNull<sys::lcm_subscription_t>,
}

struct Outgoing {
    channel: String,
    data: Vec<u8>,
}

struct Outbox {
    tx: Sender<Outgoing>,
    rx: Receiver<Outgoing>,
    capacity: usize,
}

/// An open liblcm instance. `Send` (move it to the thread that runs the loop) but not `Sync`:
/// every operation takes `&mut self`, so liblcm is only ever entered from one thread at a time.
///
/// ```compile_fail
/// fn needs_sync<T: Sync>() {}
/// needs_sync::<lcm::Lcm>();
/// ```
pub struct Lcm {
    ptr: NonNull<sys::lcm_t>,
    url: String,
    subs: Vec<SubEntry>,
    next_id: u64,
    /// Reused encode buffer: typed publishing allocates only when a message outgrows it.
    enc_buf: Vec<u8>,
    /// Reused NUL-terminated channel name for `lcm_publish`.
    chan_buf: Vec<u8>,
    outbox: Option<Outbox>,
}

// SAFETY: liblcm keeps no thread-local state and has no thread affinity; it only forbids
// concurrent use, which `&mut self` on every method (and `!Sync`) rules out. The subscription
// states are owned by this value and their closures are `Send`.
unsafe impl Send for Lcm {}

impl std::fmt::Debug for Lcm {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Lcm")
            .field("url", &self.url)
            .field("subscriptions", &self.subs.len())
            .finish()
    }
}

impl Lcm {
    /// Opens a liblcm URL, e.g. [`DEFAULT_URL`], [`MEMQ_URL`] or `file:///tmp/x.log?mode=w`.
    pub fn open(url: &str) -> Result<Self> {
        let c_url = CString::new(url).map_err(|_| Error::UrlNul {
            url: url.to_owned(),
        })?;
        // SAFETY: `c_url` is a valid NUL-terminated string that outlives the call.
        let raw = unsafe { sys::lcm_create(c_url.as_ptr()) };
        let ptr = NonNull::new(raw).ok_or_else(|| Error::Open {
            url: url.to_owned(),
        })?;
        Ok(Lcm {
            ptr,
            url: url.to_owned(),
            subs: Vec::new(),
            next_id: 1,
            enc_buf: Vec::with_capacity(1024),
            chan_buf: Vec::with_capacity(MAX_CHANNEL_LEN + 1),
            outbox: None,
        })
    }

    /// Opens [`DEFAULT_URL`] (udpm, ttl=0). Ignores `LCM_DEFAULT_URL`: callers pass URLs explicitly.
    pub fn open_default() -> Result<Self> {
        Self::open(DEFAULT_URL)
    }

    /// Opens a private in-process memory queue (publishes loop back to this handle only).
    pub fn memq() -> Result<Self> {
        Self::open(MEMQ_URL)
    }

    /// Opens liblcm's log provider in write mode: every publish becomes a log event in `path`.
    pub fn log_writer(path: &Path) -> Result<Self> {
        Self::open(&format!("file://{}?mode=w", file_url_path(path)?))
    }

    /// Opens liblcm's log provider in read mode; `handle*` then delivers the log's events.
    /// `speed` scales playback; `speed <= 0` plays as fast as possible.
    pub fn log_reader(path: &Path, speed: f64) -> Result<Self> {
        Self::open(&format!("file://{}?speed={speed}", file_url_path(path)?))
    }

    /// The URL this handle was opened with.
    pub fn url(&self) -> &str {
        &self.url
    }

    /// liblcm's file descriptor: readable when `handle*` has a message to dispatch.
    pub fn fileno(&self) -> RawFd {
        // SAFETY: `ptr` is a live lcm_t owned by self.
        unsafe { sys::lcm_get_fileno(self.ptr.as_ptr()) }
    }

    /// Encodes `msg` into the reused buffer and publishes it on `channel`.
    pub fn publish<M: Message>(&mut self, channel: &str, msg: &M) -> Result<()> {
        let len = msg.encoded_len();
        if self.enc_buf.len() < len {
            self.enc_buf.resize(len, 0);
        }
        let n = msg
            .encode(&mut self.enc_buf[..len])
            .map_err(|e| Error::encode::<M>(channel, e))?;
        publish_c(self.ptr, &mut self.chan_buf, channel, &self.enc_buf[..n])
    }

    /// Publishes already-encoded bytes on `channel`.
    pub fn publish_raw(&mut self, channel: &str, data: &[u8]) -> Result<()> {
        publish_c(self.ptr, &mut self.chan_buf, channel, data)
    }

    /// Subscribes `handler` to `channel` (a GLib regex, implicitly `^...$`); each message is
    /// decoded into a fresh `M`. Messages that do not decode are counted, not delivered.
    pub fn subscribe<M, F>(&mut self, channel: &str, mut handler: F) -> Result<SubscriptionId>
    where
        M: Message + 'static,
        F: FnMut(&Received<'_>, M) + Send + 'static,
    {
        self.subscribe_dispatch(
            channel,
            Box::new(move |recv, data| {
                let msg = M::decode(data)?;
                handler(recv, msg);
                Ok(())
            }),
        )
    }

    /// Like [`subscribe`](Self::subscribe), but decodes with `decode_into` into one `M` kept in
    /// the subscription (seeded with `initial`), so same-sized messages decode without
    /// allocating; the handler borrows it. Use this at 1 kHz.
    pub fn subscribe_into<M, F>(
        &mut self,
        channel: &str,
        initial: M,
        mut handler: F,
    ) -> Result<SubscriptionId>
    where
        M: Message + Send + 'static,
        F: FnMut(&Received<'_>, &M) + Send + 'static,
    {
        let mut slot = initial;
        self.subscribe_dispatch(
            channel,
            Box::new(move |recv, data| {
                slot.decode_into(data)?;
                handler(recv, &slot);
                Ok(())
            }),
        )
    }

    /// Subscribes to raw payloads (no decoding, so no decode failures).
    pub fn subscribe_raw<F>(&mut self, channel: &str, mut handler: F) -> Result<SubscriptionId>
    where
        F: FnMut(&Received<'_>, &[u8]) + Send + 'static,
    {
        self.subscribe_dispatch(
            channel,
            Box::new(move |recv, data| {
                handler(recv, data);
                Ok(())
            }),
        )
    }

    fn subscribe_dispatch(&mut self, channel: &str, dispatch: Dispatch) -> Result<SubscriptionId> {
        if channel.is_empty() {
            return Err(Error::InvalidChannel {
                channel: String::new(),
                reason: "empty",
            });
        }
        let c_chan = CString::new(channel).map_err(|_| Error::InvalidChannel {
            channel: channel.to_owned(),
            reason: "contains a NUL byte",
        })?;
        let state = Box::into_raw(Box::new(SubState {
            pattern: channel.to_owned(),
            dispatch,
            stats: SubscriptionStats::default(),
            failures_by_channel: HashMap::new(),
            pending_panic: None,
        }));
        // SAFETY: `ptr` is live; liblcm copies the channel string; `state` stays valid until
        // after the subscription is removed (unsubscribe or destroy), when we free it.
        let raw = unsafe {
            sys::lcm_subscribe(
                self.ptr.as_ptr(),
                c_chan.as_ptr(),
                Some(trampoline),
                state.cast(),
            )
        };
        let Some(c_sub) = NonNull::new(raw) else {
            // SAFETY: liblcm did not keep `state`; we still own it.
            drop(unsafe { Box::from_raw(state) });
            return Err(Error::Subscribe {
                channel: channel.to_owned(),
            });
        };
        let id = SubscriptionId(self.next_id);
        self.next_id += 1;
        self.subs.push(SubEntry { id, state, c_sub });
        Ok(id)
    }

    /// Removes a subscription; its handler (and any message it holds) is dropped.
    pub fn unsubscribe(&mut self, id: SubscriptionId) -> Result<()> {
        let pos = self.position(id)?;
        let entry = self.subs.remove(pos);
        // SAFETY: `c_sub` belongs to this live lcm_t; we are not inside lcm_handle (we hold &mut).
        unsafe { sys::lcm_unsubscribe(self.ptr.as_ptr(), entry.c_sub.as_ptr()) };
        // SAFETY: liblcm no longer references `state`.
        drop(unsafe { Box::from_raw(entry.state) });
        Ok(())
    }

    /// Sets how many received messages liblcm queues for this subscription (liblcm's default is
    /// [`DEFAULT_QUEUE_CAPACITY`]; 0 means unlimited). While the queue is full liblcm drops
    /// the *new* messages, so a 1 kHz consumer must drain every cycle. liblcm 1.3.1 enforces
    /// the capacity for udpm only; memq queues without limit.
    pub fn set_queue_capacity(&mut self, id: SubscriptionId, capacity: usize) -> Result<()> {
        let pos = self.position(id)?;
        let n = c_int::try_from(capacity).unwrap_or(c_int::MAX);
        // SAFETY: `c_sub` is a live subscription of this handle.
        unsafe { sys::lcm_subscription_set_queue_capacity(self.subs[pos].c_sub.as_ptr(), n) };
        Ok(())
    }

    /// Counters of one subscription.
    pub fn stats(&self, id: SubscriptionId) -> Result<SubscriptionStats> {
        let pos = self.position(id)?;
        Ok(self.state(pos).stats.clone())
    }

    /// The pattern a subscription was made with.
    pub fn pattern(&self, id: SubscriptionId) -> Result<&str> {
        let pos = self.position(id)?;
        Ok(&self.state(pos).pattern)
    }

    /// Decode failures on `channel` (a concrete channel name), summed over all subscriptions.
    pub fn decode_failures(&self, channel: &str) -> u64 {
        (0..self.subs.len())
            .map(|i| {
                self.state(i)
                    .failures_by_channel
                    .get(channel)
                    .copied()
                    .unwrap_or(0)
            })
            .sum()
    }

    /// Waits up to `timeout` (whole milliseconds, rounded down; zero polls) for one message and
    /// dispatches it to every matching handler. Drains the cross-thread outbox first.
    /// Returns whether a message was handled. For sub-millisecond waits poll [`fileno`](Self::fileno).
    pub fn handle_timeout(&mut self, timeout: Duration) -> Result<bool> {
        self.flush_outbox()?;
        let ms = c_int::try_from(timeout.as_millis()).unwrap_or(c_int::MAX);
        // SAFETY: `ptr` is live; handlers only touch their own SubState.
        let r = unsafe { sys::lcm_handle_timeout(self.ptr.as_ptr(), ms) };
        self.take_panic()?;
        match r {
            r if r > 0 => Ok(true),
            0 => Ok(false),
            _ => Err(Error::Handle),
        }
    }

    /// Blocks until one message has been dispatched. Drains the outbox first.
    pub fn handle(&mut self) -> Result<()> {
        self.flush_outbox()?;
        // SAFETY: as in handle_timeout.
        let r = unsafe { sys::lcm_handle(self.ptr.as_ptr()) };
        self.take_panic()?;
        if r == 0 { Ok(()) } else { Err(Error::Handle) }
    }

    /// A cloneable, `Send + Sync` publisher for other threads. Their messages are queued (at most
    /// `capacity`) and published by this handle's thread in `handle*` or [`flush_outbox`](Self::flush_outbox),
    /// so liblcm never sees two publishing threads. All publishers share one queue; the first
    /// call fixes its capacity.
    pub fn publisher(&mut self, capacity: usize) -> Publisher {
        let outbox = self.outbox.get_or_insert_with(|| {
            let (tx, rx) = crossbeam_channel::bounded(capacity.max(1));
            Outbox {
                tx,
                rx,
                capacity: capacity.max(1),
            }
        });
        Publisher {
            tx: outbox.tx.clone(),
            capacity: outbox.capacity,
        }
    }

    /// Publishes everything other threads queued through a [`Publisher`]; returns how many.
    pub fn flush_outbox(&mut self) -> Result<usize> {
        let mut count = 0;
        while let Some(out) = self.outbox.as_ref().and_then(|o| o.rx.try_recv().ok()) {
            publish_c(self.ptr, &mut self.chan_buf, &out.channel, &out.data)?;
            count += 1;
        }
        Ok(count)
    }

    fn position(&self, id: SubscriptionId) -> Result<usize> {
        self.subs
            .iter()
            .position(|s| s.id == id)
            .ok_or(Error::UnknownSubscription(id.0))
    }

    fn state(&self, pos: usize) -> &SubState {
        // SAFETY: the pointer is live while the entry exists, and no handler runs during &self.
        unsafe { &*self.subs[pos].state }
    }

    fn take_panic(&mut self) -> Result<()> {
        for entry in &self.subs {
            // SAFETY: see `state`; lcm_handle has returned, so no handler holds the pointer.
            let state = unsafe { &mut *entry.state };
            if let Some((channel, message)) = state.pending_panic.take() {
                return Err(Error::HandlerPanicked { channel, message });
            }
        }
        Ok(())
    }
}

impl AsRawFd for Lcm {
    fn as_raw_fd(&self) -> RawFd {
        self.fileno()
    }
}

impl Drop for Lcm {
    fn drop(&mut self) {
        // SAFETY: `ptr` is live and destroyed exactly once; liblcm frees its subscriptions.
        unsafe { sys::lcm_destroy(self.ptr.as_ptr()) };
        for entry in self.subs.drain(..) {
            // SAFETY: liblcm is gone, nothing references the states any more.
            drop(unsafe { Box::from_raw(entry.state) });
        }
    }
}

/// Publishes from any thread by queueing to the owning [`Lcm`]'s thread (see [`Lcm::publisher`]).
/// Encodes into a fresh `Vec` per message: for slow-rate traffic, not the 1 kHz path.
#[derive(Clone)]
pub struct Publisher {
    tx: Sender<Outgoing>,
    capacity: usize,
}

impl std::fmt::Debug for Publisher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Publisher")
            .field("capacity", &self.capacity)
            .finish()
    }
}

impl Publisher {
    /// Encodes `msg` and queues it for `channel`.
    pub fn publish<M: Message>(&self, channel: &str, msg: &M) -> Result<()> {
        let data = msg
            .encode_to_vec()
            .map_err(|e| Error::encode::<M>(channel, e))?;
        self.send(channel, data)
    }

    /// Queues raw bytes for `channel`.
    pub fn publish_raw(&self, channel: &str, data: &[u8]) -> Result<()> {
        self.send(channel, data.to_vec())
    }

    fn send(&self, channel: &str, data: Vec<u8>) -> Result<()> {
        check_publish(channel, data.len())?;
        self.tx
            .try_send(Outgoing {
                channel: channel.to_owned(),
                data,
            })
            .map_err(|e| match e {
                TrySendError::Full(_) => Error::OutboxFull {
                    capacity: self.capacity,
                },
                TrySendError::Disconnected(_) => Error::OwnerGone,
            })
    }
}

fn check_publish(channel: &str, len: usize) -> Result<()> {
    let reason = if channel.is_empty() {
        Some("empty")
    } else if channel.len() > MAX_CHANNEL_LEN {
        Some("longer than 63 bytes")
    } else if channel.as_bytes().contains(&0) {
        Some("contains a NUL byte")
    } else {
        None
    };
    if let Some(reason) = reason {
        return Err(Error::InvalidChannel {
            channel: channel.to_owned(),
            reason,
        });
    }
    if len > MAX_MESSAGE_SIZE {
        return Err(Error::TooLarge {
            channel: channel.to_owned(),
            len,
            max: MAX_MESSAGE_SIZE,
        });
    }
    Ok(())
}

/// `lcm_publish` with a reused NUL-terminated channel buffer (no allocation after warm-up).
fn publish_c(
    ptr: NonNull<sys::lcm_t>,
    chan_buf: &mut Vec<u8>,
    channel: &str,
    data: &[u8],
) -> Result<()> {
    check_publish(channel, data.len())?;
    chan_buf.clear();
    chan_buf.extend_from_slice(channel.as_bytes());
    chan_buf.push(0);
    // SAFETY: `ptr` is live; `chan_buf` is NUL-terminated with no interior NUL; `data` is valid
    // for `data.len()` bytes, which fits `c_uint` because it is at most MAX_MESSAGE_SIZE.
    let r = unsafe {
        sys::lcm_publish(
            ptr.as_ptr(),
            chan_buf.as_ptr().cast::<c_char>(),
            data.as_ptr().cast(),
            data.len() as u32,
        )
    };
    if r == 0 {
        Ok(())
    } else {
        Err(Error::Publish {
            channel: channel.to_owned(),
        })
    }
}

fn file_url_path(path: &Path) -> Result<&str> {
    let s = path.to_str().ok_or_else(|| Error::Open {
        url: format!("file://{}", path.display()),
    })?;
    if s.contains('?') {
        return Err(Error::Open {
            url: format!("file://{s} (a '?' in the path would start URL options)"),
        });
    }
    Ok(s)
}

/// liblcm's message callback. Never unwinds: everything runs inside `catch_unwind`.
unsafe extern "C" fn trampoline(
    rbuf: *const sys::lcm_recv_buf_t,
    channel: *const c_char,
    user: *mut c_void,
) {
    // SAFETY: forwarded from liblcm, which passes valid pointers and our own `userdata`.
    let _ = catch_unwind(AssertUnwindSafe(|| unsafe { deliver(rbuf, channel, user) }));
}

/// # Safety
/// `rbuf` and `channel` as liblcm passes them; `user` is a live `*mut SubState` not aliased.
unsafe fn deliver(rbuf: *const sys::lcm_recv_buf_t, channel: *const c_char, user: *mut c_void) {
    if rbuf.is_null() || channel.is_null() || user.is_null() {
        return;
    }
    // SAFETY: liblcm passes a NUL-terminated channel name.
    let chan_bytes = unsafe { CStr::from_ptr(channel) }.to_bytes();
    if chan_bytes == SELF_TEST_CHANNEL.as_bytes() {
        return;
    }
    // SAFETY: `user` is the Box::into_raw pointer given at subscribe and is live.
    let state = unsafe { &mut *user.cast::<SubState>() };
    // SAFETY: liblcm's receive buffer is valid for the call.
    let rbuf = unsafe { &*rbuf };
    let data: &[u8] = if rbuf.data.is_null() || rbuf.data_size == 0 {
        &[]
    } else {
        // SAFETY: liblcm guarantees `data` holds `data_size` bytes during the callback.
        unsafe { std::slice::from_raw_parts(rbuf.data.cast::<u8>(), rbuf.data_size as usize) }
    };
    state.stats.received += 1;
    let Ok(chan) = std::str::from_utf8(chan_bytes) else {
        let lossy = String::from_utf8_lossy(chan_bytes).into_owned();
        state.record_failure(&lossy, DecodeError::InvalidString { field: "channel" });
        return;
    };
    let recv = Received {
        channel: chan,
        recv_utime: rbuf.recv_utime,
    };
    let dispatch = &mut state.dispatch;
    match catch_unwind(AssertUnwindSafe(|| dispatch(&recv, data))) {
        Ok(Ok(())) => state.stats.handled += 1,
        Ok(Err(e)) => state.record_failure(chan, e),
        Err(payload) => {
            state.stats.handler_panics += 1;
            if state.pending_panic.is_none() {
                let message = payload
                    .downcast_ref::<&str>()
                    .map(|s| (*s).to_owned())
                    .or_else(|| payload.downcast_ref::<String>().cloned())
                    .unwrap_or_else(|| "non-string panic payload".to_owned());
                state.pending_panic = Some((chan.to_owned(), message));
            }
        }
    }
}
