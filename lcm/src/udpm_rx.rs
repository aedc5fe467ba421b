//! A direct receiver for liblcm's `udpm` provider: the process's own non-blocking socket on the
//! LCM multicast group, read with one `recvmmsg` per cycle, for 1 kHz loops.
//!
//! # Why not liblcm's receive path
//!
//! A liblcm handle that subscribes over udpm runs a receive thread that takes every datagram
//! on the group (the process's own publishes included, since multicast loops back) and wakes
//! the dispatching thread through a pipe: about five syscalls per message per process. In the
//! UML guest of the vcan tests each syscall is a ~8 µs ptrace round trip, so a 1 kHz loop
//! instead takes all datagrams of a cycle with one `recvmmsg` here and picks out the channels
//! it reads. liblcm stays the only publisher, on a handle that never subscribes (it then
//! opens no receive socket and costs one `sendmsg` per message).
//!
//! # Compatibility with liblcm 1.3.1 (`lcm_udpm.c`)
//!
//! - [`UdpmUrl::parse`] reads `udpm://GROUP:PORT?ttl=T&recv_buf_size=B` as liblcm does: the
//!   empty network means `239.255.76.67:7667`, the port is read like `strtol(.., 0)` (so
//!   `07667` is octal, as liblcm reads it), a missing `ttl` is 0, unknown options are ignored.
//!   Where liblcm would guess it is an error here: a group without a port (liblcm would use
//!   port 0), trailing text after the port, a ttl above 255.
//! - The socket is set up like liblcm's receive socket on Linux: `SO_REUSEADDR` (liblcm sets
//!   `SO_REUSEPORT` only on macOS and FreeBSD), bound to `INADDR_ANY:PORT`, the group joined
//!   on the default interface, `SO_RCVBUF` from `recv_buf_size`. So this receiver and any
//!   number of liblcm instances on the host each get a copy of every datagram.
//! - Datagrams are parsed by [`parse`]: a short message is the magic "LC02", a sequence
//!   number, the NUL-terminated channel (at most [`crate::MAX_CHANNEL_LEN`] bytes) and the
//!   payload; a large message comes in "LC03" fragments. The udpm provider's
//!   [`crate::SELF_TEST_CHANNEL`] is counted and never yielded, as the [`crate::Lcm`] handle
//!   never delivers it.
//!
//! # Fragments are counted, not reassembled
//!
//! liblcm fragments only messages above 65,499 bytes. Reassembly would need a buffer of up to
//! [`crate::MAX_MESSAGE_SIZE`] per sender, kept across cycles, and its completion would depend
//! on datagrams a later cycle may or may not get; the loops that use this receiver read
//! messages of a few hundred bytes. So a fragment means some sender on the group publishes
//! large messages on a channel these loops do not read; it is counted
//! ([`RxCounters::fragments`]) and visible in [`Batch::datagrams`] (with its channel, for the
//! first fragment), never delivered. Read such channels with a subscribing [`crate::Lcm`].
//!
//! # No allocation per cycle
//!
//! [`UdpmRx::open`] allocates the batch once: `n` buffers of [`MAX_DATAGRAM`] bytes (the
//! largest IPv4 UDP payload, so no datagram is cut), their headers and control buffers.
//! [`UdpmRx::recv`] and the iterators only borrow them.

use std::io;
use std::net::Ipv4Addr;
use std::os::fd::{AsFd, AsRawFd, BorrowedFd, FromRawFd, OwnedFd, RawFd};
use std::time::Duration;

use crate::{MAX_CHANNEL_LEN, SELF_TEST_CHANNEL};

/// "LC02": a whole message in one datagram.
pub const SHORT_MAGIC: u32 = 0x4c43_3032;
/// "LC03": one fragment of a large message.
pub const FRAGMENT_MAGIC: u32 = 0x4c43_3033;
/// Magic and sequence number of a short message.
pub const SHORT_HEADER_LEN: usize = 8;
/// Magic, sequence number, message size, fragment offset, fragment number and count.
pub const FRAGMENT_HEADER_LEN: usize = 20;
/// Largest datagram a batch slot holds: the largest UDP payload over IPv4 (65,535 - 20 - 8),
/// which is also liblcm's largest short datagram on Linux (8 + `LCM_SHORT_MESSAGE_MAX_SIZE`).
pub const MAX_DATAGRAM: usize = 65_507;
/// liblcm's default group, used when the URL's network part is empty (`udpm://`).
pub const DEFAULT_GROUP: Ipv4Addr = Ipv4Addr::new(239, 255, 76, 67);
/// liblcm's default port, used with [`DEFAULT_GROUP`].
pub const DEFAULT_PORT: u16 = 7667;

/// Group, port and the options liblcm's udpm provider reads from a `udpm://` URL.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct UdpmUrl {
    pub group: Ipv4Addr,
    pub port: u16,
    /// Multicast TTL of liblcm's publishes; 0 (the default) keeps them on the host. The
    /// receiver sends nothing, so this is only reported.
    pub ttl: u8,
    /// Requested kernel receive buffer (`SO_RCVBUF`) in bytes; `None`: the kernel default.
    pub recv_buf_size: Option<i32>,
}

/// A URL this receiver cannot use; names the URL.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum UrlError {
    /// Another provider (memq://, file://): read it with a subscribing [`crate::Lcm`].
    #[error("LCM URL {0:?} is not udpm://")]
    NotUdpm(String),
    #[error("LCM URL {url:?}: {why}")]
    Bad { url: String, why: String },
}

/// `strtol(s, .., 0)` on the whole of `s`: `0x` hex, leading-`0` octal, else decimal.
fn c_integer(s: &str) -> Option<u64> {
    let (digits, radix) = if let Some(h) = s.strip_prefix("0x").or(s.strip_prefix("0X")) {
        (h, 16)
    } else if s.len() > 1 && s.starts_with('0') {
        (&s[1..], 8)
    } else {
        (s, 10)
    };
    if digits.is_empty() || !digits.chars().all(|c| c.is_digit(radix)) {
        return None;
    }
    u64::from_str_radix(digits, radix).ok()
}

impl UdpmUrl {
    /// Parses `udpm://GROUP:PORT?options` the way liblcm 1.3.1 does (see the module docs).
    pub fn parse(url: &str) -> Result<Self, UrlError> {
        let rest = url
            .strip_prefix("udpm://")
            .ok_or_else(|| UrlError::NotUdpm(url.to_owned()))?;
        let bad = |why: String| UrlError::Bad {
            url: url.to_owned(),
            why,
        };
        // lcm_parse_url: network up to the first '?', options in every later '?' part.
        let mut parts = rest.split('?');
        let network = parts.next().unwrap_or("");
        let (group, port) = if network.is_empty() {
            (DEFAULT_GROUP, DEFAULT_PORT)
        } else {
            let (host, port) = network.split_once(':').ok_or_else(|| {
                bad("no port after the group (liblcm would use port 0): write GROUP:PORT".into())
            })?;
            let group = host
                .parse::<Ipv4Addr>()
                .map_err(|_| bad(format!("group {host:?} is not an IPv4 address")))?;
            let port = c_integer(port)
                .and_then(|p| u16::try_from(p).ok())
                .ok_or_else(|| bad(format!("port {port:?} is not 0..=65535")))?;
            (group, port)
        };
        if !group.is_multicast() {
            return Err(bad(format!(
                "group {group} is not a multicast address (224.0.0.0/4)"
            )));
        }
        let mut out = UdpmUrl {
            group,
            port,
            ttl: 0,
            recv_buf_size: None,
        };
        for (key, value) in parts
            .flat_map(|p| p.split('&'))
            .filter(|kv| !kv.is_empty())
            .map(|kv| kv.split_once('=').unwrap_or((kv, "")))
        {
            match key {
                "ttl" => {
                    out.ttl = c_integer(value)
                        .and_then(|t| u8::try_from(t).ok())
                        .ok_or_else(|| bad(format!("ttl {value:?} is not 0..=255")))?;
                }
                "recv_buf_size" => {
                    out.recv_buf_size = Some(
                        c_integer(value)
                            .and_then(|b| i32::try_from(b).ok())
                            .ok_or_else(|| {
                                bad(format!("recv_buf_size {value:?} is not a byte count"))
                            })?,
                    );
                }
                // liblcm warns about unknown options (and the obsolete transmit_only) and
                // goes on; so does this parser, silently.
                _ => {}
            }
        }
        Ok(out)
    }
}

/// One LCM datagram.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Datagram<'a> {
    /// A whole message.
    Message {
        seq: u32,
        channel: &'a str,
        payload: &'a [u8],
    },
    /// A fragment of a large message (counted, not reassembled: see the module docs).
    Fragment {
        seq: u32,
        /// Size of the whole message's payload.
        msg_size: u32,
        fragment_no: u16,
        fragments_in_msg: u16,
        /// The channel, carried by fragment 0 only.
        channel: Option<&'a str>,
    },
}

/// Why a datagram is not a usable LCM datagram.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum DatagramError {
    #[error("{0} bytes: shorter than the LCM header")]
    Short(usize),
    #[error("magic {0:#010x} is neither LC02 nor LC03")]
    Magic(u32),
    #[error("channel name not NUL-terminated within {MAX_CHANNEL_LEN} bytes, or not UTF-8")]
    Channel,
    /// Larger than the slot: the kernel cut it (`MSG_TRUNC`).
    #[error("datagram larger than {MAX_DATAGRAM} bytes, cut by the kernel")]
    Truncated,
}

fn be32(b: &[u8], at: usize) -> u32 {
    u32::from_be_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}

/// The NUL-terminated channel at the start of `body` and what follows it.
fn channel(body: &[u8]) -> Result<(&str, &[u8]), DatagramError> {
    let end = body
        .iter()
        .take(MAX_CHANNEL_LEN + 1)
        .position(|&b| b == 0)
        .ok_or(DatagramError::Channel)?;
    let name = std::str::from_utf8(&body[..end]).map_err(|_| DatagramError::Channel)?;
    Ok((name, &body[end + 1..]))
}

/// Splits a datagram into its header fields, channel and payload. Never panics, never
/// trusts a length field.
pub fn parse(buf: &[u8]) -> Result<Datagram<'_>, DatagramError> {
    if buf.len() < SHORT_HEADER_LEN {
        return Err(DatagramError::Short(buf.len()));
    }
    let seq = be32(buf, 4);
    match be32(buf, 0) {
        SHORT_MAGIC => {
            let (channel, payload) = channel(&buf[SHORT_HEADER_LEN..])?;
            Ok(Datagram::Message {
                seq,
                channel,
                payload,
            })
        }
        FRAGMENT_MAGIC => {
            if buf.len() < FRAGMENT_HEADER_LEN {
                return Err(DatagramError::Short(buf.len()));
            }
            let fragment_no = u16::from_be_bytes([buf[16], buf[17]]);
            let channel = match fragment_no {
                0 => Some(channel(&buf[FRAGMENT_HEADER_LEN..])?.0),
                _ => None,
            };
            Ok(Datagram::Fragment {
                seq,
                msg_size: be32(buf, 8),
                fragment_no,
                fragments_in_msg: u16::from_be_bytes([buf[18], buf[19]]),
                channel,
            })
        }
        m => Err(DatagramError::Magic(m)),
    }
}

/// Writes a short message as liblcm's `lcm_udpm_publish` does; returns its length, `None` if
/// it does not fit in `out` or the channel is too long or holds a NUL. For tests and tools.
pub fn encode_short(seq: u32, channel: &str, payload: &[u8], out: &mut [u8]) -> Option<usize> {
    let c = channel.len();
    let n = SHORT_HEADER_LEN + c + 1 + payload.len();
    if c > MAX_CHANNEL_LEN || channel.as_bytes().contains(&0) || out.len() < n {
        return None;
    }
    out[..4].copy_from_slice(&SHORT_MAGIC.to_be_bytes());
    out[4..8].copy_from_slice(&seq.to_be_bytes());
    out[8..8 + c].copy_from_slice(channel.as_bytes());
    out[8 + c] = 0;
    out[9 + c..n].copy_from_slice(payload);
    Some(n)
}

/// What the receiver has taken from its socket since it was opened.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RxCounters {
    /// Every datagram read.
    pub datagrams: u64,
    /// Whole messages (yielded by [`Batch::messages`]).
    pub messages: u64,
    /// udpm self-test messages (never yielded).
    pub self_test: u64,
    /// LC03 fragments of large messages (not reassembled).
    pub fragments: u64,
    /// Datagrams whose magic is not LCM's.
    pub bad_magic: u64,
    /// Datagrams shorter than their header, or cut by the kernel.
    pub truncated: u64,
    /// Datagrams whose channel is unterminated within the limit or not UTF-8.
    pub bad_channel: u64,
    /// Datagrams the kernel dropped because the socket's receive buffer was full
    /// (`SO_RXQ_OVFL`): the loop did not read often enough. Learnt from the next datagram
    /// that does get in, so drops after the last one are not counted yet.
    pub overflow: u64,
    /// [`UdpmRx::recv`] calls that filled the whole batch (more may be waiting).
    pub full_batches: u64,
}

/// Control buffer of one slot: room for the `SO_RXQ_OVFL` cmsg (a `u32`), 8-byte aligned.
type Control = [u64; 4];

/// A non-blocking UDP socket on the LCM group with a preallocated `recvmmsg` batch.
pub struct UdpmRx {
    sock: OwnedFd,
    url: UdpmUrl,
    /// `slots` buffers of [`MAX_DATAGRAM`] bytes, back to back.
    bufs: Box<[u8]>,
    iov: Box<[libc::iovec]>,
    hdrs: Box<[libc::mmsghdr]>,
    control: Box<[Control]>,
    /// Datagrams in the current batch.
    filled: usize,
    /// Last `SO_RXQ_OVFL` value (the kernel's cumulative drop count, wrapping).
    last_drops: u32,
    counters: RxCounters,
}

// SAFETY: the raw pointers in `iov` and `hdrs` point only into this struct's own boxed
// buffers (`bufs`, `iov`, `control`), which do not move when the struct does; they are
// re-pointed before every `recvmmsg`. Nothing is shared with another owner.
unsafe impl Send for UdpmRx {}

impl std::fmt::Debug for UdpmRx {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("UdpmRx")
            .field("fd", &self.sock.as_raw_fd())
            .field("url", &self.url)
            .field("slots", &self.hdrs.len())
            .field("counters", &self.counters)
            .finish()
    }
}

fn os_err(what: &str) -> io::Error {
    let e = io::Error::last_os_error();
    io::Error::new(e.kind(), format!("{what}: {e}"))
}

fn set_int(fd: RawFd, level: libc::c_int, opt: libc::c_int, v: libc::c_int) -> libc::c_int {
    // SAFETY: valid fd; the value is a c_int of the size passed.
    unsafe {
        libc::setsockopt(
            fd,
            level,
            opt,
            (&v as *const libc::c_int).cast(),
            size_of::<libc::c_int>() as libc::socklen_t,
        )
    }
}

impl UdpmRx {
    /// Opens the socket on `url`'s group and port with a batch of `slots` datagrams (at least
    /// one). Errors name the step and the group or port.
    pub fn open(url: &UdpmUrl, slots: usize) -> io::Result<Self> {
        let slots = slots.max(1);
        // SAFETY: plain socket(2); the fd is owned by the OwnedFd below.
        let fd = unsafe {
            libc::socket(
                libc::AF_INET,
                libc::SOCK_DGRAM | libc::SOCK_NONBLOCK | libc::SOCK_CLOEXEC,
                0,
            )
        };
        if fd < 0 {
            return Err(os_err("socket"));
        }
        // SAFETY: fd is a fresh socket nobody else owns.
        let sock = unsafe { OwnedFd::from_raw_fd(fd) };
        if set_int(fd, libc::SOL_SOCKET, libc::SO_REUSEADDR, 1) != 0 {
            return Err(os_err("SO_REUSEADDR"));
        }
        if set_int(fd, libc::SOL_SOCKET, libc::SO_RXQ_OVFL, 1) != 0 {
            return Err(os_err("SO_RXQ_OVFL"));
        }
        if let Some(b) = url.recv_buf_size
            && set_int(fd, libc::SOL_SOCKET, libc::SO_RCVBUF, b) != 0
        {
            return Err(os_err(&format!("SO_RCVBUF {b} (recv_buf_size)")));
        }
        let addr = libc::sockaddr_in {
            sin_family: libc::AF_INET as libc::sa_family_t,
            sin_port: url.port.to_be(),
            sin_addr: libc::in_addr {
                s_addr: libc::INADDR_ANY,
            },
            sin_zero: [0; 8],
        };
        // SAFETY: valid fd and a sockaddr_in of the size passed.
        let r = unsafe {
            libc::bind(
                fd,
                (&addr as *const libc::sockaddr_in).cast(),
                size_of::<libc::sockaddr_in>() as libc::socklen_t,
            )
        };
        if r != 0 {
            return Err(os_err(&format!("bind to port {}", url.port)));
        }
        let mreq = libc::ip_mreq {
            imr_multiaddr: libc::in_addr {
                s_addr: u32::from(url.group).to_be(),
            },
            imr_interface: libc::in_addr {
                s_addr: libc::INADDR_ANY,
            },
        };
        // SAFETY: valid fd and an ip_mreq of the size passed.
        let r = unsafe {
            libc::setsockopt(
                fd,
                libc::IPPROTO_IP,
                libc::IP_ADD_MEMBERSHIP,
                (&mreq as *const libc::ip_mreq).cast(),
                size_of::<libc::ip_mreq>() as libc::socklen_t,
            )
        };
        if r != 0 {
            return Err(os_err(&format!(
                "joining {} (is there a multicast route? `ip route add 224.0.0.0/4 dev lo`)",
                url.group
            )));
        }
        let iov = libc::iovec {
            iov_base: std::ptr::null_mut(),
            iov_len: 0,
        };
        Ok(Self {
            sock,
            url: *url,
            bufs: vec![0; slots * MAX_DATAGRAM].into_boxed_slice(),
            iov: vec![iov; slots].into_boxed_slice(),
            // SAFETY: mmsghdr is plain data; all-zero is a valid empty header.
            hdrs: (0..slots).map(|_| unsafe { std::mem::zeroed() }).collect(),
            control: vec![[0; 4]; slots].into_boxed_slice(),
            filled: 0,
            last_drops: 0,
            counters: RxCounters::default(),
        })
    }

    /// The URL the socket was opened on.
    pub fn url(&self) -> &UdpmUrl {
        &self.url
    }

    /// Datagrams one [`recv`](Self::recv) can take.
    pub fn slots(&self) -> usize {
        self.hdrs.len()
    }

    pub fn counters(&self) -> RxCounters {
        self.counters
    }

    /// Takes the pending datagrams, up to [`slots`](Self::slots), with one non-blocking
    /// `recvmmsg` (retried on EINTR); an empty batch when nothing is pending. Counts every
    /// datagram in [`RxCounters`]. No allocation.
    pub fn recv(&mut self) -> io::Result<Batch<'_>> {
        let slots = self.hdrs.len();
        for i in 0..slots {
            let buf = &mut self.bufs[i * MAX_DATAGRAM..(i + 1) * MAX_DATAGRAM];
            self.iov[i] = libc::iovec {
                iov_base: buf.as_mut_ptr().cast(),
                iov_len: MAX_DATAGRAM,
            };
            let h = &mut self.hdrs[i];
            h.msg_len = 0;
            h.msg_hdr.msg_name = std::ptr::null_mut();
            h.msg_hdr.msg_namelen = 0;
            h.msg_hdr.msg_iov = &mut self.iov[i];
            h.msg_hdr.msg_iovlen = 1;
            h.msg_hdr.msg_control = self.control[i].as_mut_ptr().cast();
            h.msg_hdr.msg_controllen = size_of::<Control>() as _;
            h.msg_hdr.msg_flags = 0;
        }
        let n = loop {
            // SAFETY: `slots` headers, each pointing at one live MAX_DATAGRAM-byte buffer and
            // one live control buffer of the length given.
            let r = unsafe {
                libc::recvmmsg(
                    self.sock.as_raw_fd(),
                    self.hdrs.as_mut_ptr(),
                    slots as libc::c_uint,
                    libc::MSG_DONTWAIT,
                    std::ptr::null_mut(),
                )
            };
            if r >= 0 {
                break r as usize;
            }
            let e = io::Error::last_os_error();
            match e.kind() {
                io::ErrorKind::WouldBlock => break 0,
                io::ErrorKind::Interrupted => continue,
                _ => return Err(io::Error::new(e.kind(), format!("recvmmsg: {e}"))),
            }
        };
        self.filled = n.min(slots);
        for i in 0..self.filled {
            if let Some(drops) = self.drop_count(i) {
                let d = drops.wrapping_sub(self.last_drops);
                // The kernel's count only grows; an older (smaller) stamp adds nothing.
                if d < 1 << 31 {
                    self.counters.overflow += u64::from(d);
                    self.last_drops = drops;
                }
            }
            let c = &mut self.counters;
            c.datagrams += 1;
            match slot(&self.bufs, &self.hdrs, i) {
                Ok(Datagram::Message { channel, .. }) if channel == SELF_TEST_CHANNEL => {
                    c.self_test += 1
                }
                Ok(Datagram::Message { .. }) => c.messages += 1,
                Ok(Datagram::Fragment { .. }) => c.fragments += 1,
                Err(DatagramError::Magic(_)) => c.bad_magic += 1,
                Err(DatagramError::Short(_) | DatagramError::Truncated) => c.truncated += 1,
                Err(DatagramError::Channel) => c.bad_channel += 1,
            }
        }
        if self.filled == slots {
            self.counters.full_batches += 1;
        }
        Ok(Batch { rx: self })
    }

    /// The `SO_RXQ_OVFL` value the kernel attached to datagram `i`, if any.
    fn drop_count(&self, i: usize) -> Option<u32> {
        let h = &self.hdrs[i].msg_hdr;
        // SAFETY: `h` describes the control buffer the kernel filled, of `msg_controllen`
        // bytes; the CMSG macros stay inside it.
        unsafe {
            let mut c = libc::CMSG_FIRSTHDR(h);
            while !c.is_null() {
                if (*c).cmsg_level == libc::SOL_SOCKET && (*c).cmsg_type == libc::SO_RXQ_OVFL {
                    return Some(std::ptr::read_unaligned(libc::CMSG_DATA(c).cast::<u32>()));
                }
                c = libc::CMSG_NXTHDR(h, c);
            }
        }
        None
    }

    /// Hands every pending message to `f(channel, payload)`: one `recvmmsg`, more only while
    /// batches come back full. Returns the number of messages. No allocation.
    pub fn recv_all(&mut self, mut f: impl FnMut(&str, &[u8])) -> io::Result<usize> {
        let mut total = 0;
        loop {
            let batch = self.recv()?;
            for (channel, payload) in batch.messages() {
                total += 1;
                f(channel, payload);
            }
            if !batch.is_full() {
                return Ok(total);
            }
        }
    }

    /// Waits until a datagram is pending or `timeout` passes (µs resolution, `ppoll`); true if
    /// one is. EINTR returns false.
    pub fn wait(&self, timeout: Duration) -> io::Result<bool> {
        let mut p = libc::pollfd {
            fd: self.sock.as_raw_fd(),
            events: libc::POLLIN,
            revents: 0,
        };
        let ts = libc::timespec {
            tv_sec: timeout.as_secs().min(i32::MAX as u64) as libc::time_t,
            tv_nsec: timeout.subsec_nanos() as _,
        };
        // SAFETY: one valid pollfd, a valid timespec, no signal mask.
        let r = unsafe { libc::ppoll(&mut p, 1, &ts, std::ptr::null()) };
        if r < 0 {
            let e = io::Error::last_os_error();
            if e.kind() == io::ErrorKind::Interrupted {
                return Ok(false);
            }
            return Err(io::Error::new(e.kind(), format!("ppoll: {e}")));
        }
        Ok(r > 0)
    }
}

/// Datagram `i` of the batch in `bufs` / `hdrs`.
fn slot<'a>(
    bufs: &'a [u8],
    hdrs: &[libc::mmsghdr],
    i: usize,
) -> Result<Datagram<'a>, DatagramError> {
    let h = &hdrs[i];
    if h.msg_hdr.msg_flags & libc::MSG_TRUNC != 0 {
        return Err(DatagramError::Truncated);
    }
    let len = (h.msg_len as usize).min(MAX_DATAGRAM);
    parse(&bufs[i * MAX_DATAGRAM..i * MAX_DATAGRAM + len])
}

impl AsRawFd for UdpmRx {
    /// For polling together with other fds; never read it elsewhere.
    fn as_raw_fd(&self) -> RawFd {
        self.sock.as_raw_fd()
    }
}

impl AsFd for UdpmRx {
    fn as_fd(&self) -> BorrowedFd<'_> {
        self.sock.as_fd()
    }
}

/// The datagrams of one [`UdpmRx::recv`], borrowed from the receiver's buffers.
pub struct Batch<'a> {
    rx: &'a UdpmRx,
}

impl<'a> Batch<'a> {
    /// Datagrams in the batch, LCM or not.
    pub fn len(&self) -> usize {
        self.rx.filled
    }

    pub fn is_empty(&self) -> bool {
        self.rx.filled == 0
    }

    /// The batch took every slot: more datagrams may be pending.
    pub fn is_full(&self) -> bool {
        self.rx.filled == self.rx.slots()
    }

    /// Every datagram in arrival order, parsed.
    pub fn datagrams(&self) -> impl Iterator<Item = Result<Datagram<'a>, DatagramError>> + 'a {
        let rx = self.rx;
        (0..rx.filled).map(move |i| slot(&rx.bufs, &rx.hdrs, i))
    }

    /// `(channel, payload)` of every whole message in arrival order, without the udpm
    /// self-test; filter by channel to pick what the loop reads (own publishes come back
    /// too, by multicast loop).
    pub fn messages(&self) -> impl Iterator<Item = (&'a str, &'a [u8])> + 'a {
        self.datagrams().filter_map(|d| match d {
            Ok(Datagram::Message {
                channel, payload, ..
            }) if channel != SELF_TEST_CHANNEL => Some((channel, payload)),
            _ => None,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn url(s: &str) -> Result<UdpmUrl, UrlError> {
        UdpmUrl::parse(s)
    }

    #[test]
    fn urls_parse_like_liblcm() {
        let d = url("udpm://").unwrap();
        assert_eq!(
            (d.group, d.port, d.ttl, d.recv_buf_size),
            (DEFAULT_GROUP, 7667, 0, None)
        );
        let u = url("udpm://239.255.76.98:7698?ttl=0").unwrap();
        assert_eq!((u.group, u.port), (Ipv4Addr::new(239, 255, 76, 98), 7698));
        // strtol(.., 0): octal and hex ports, as liblcm reads them.
        assert_eq!(url("udpm://239.1.2.3:07667").unwrap().port, 0o7667);
        assert_eq!(url("udpm://239.1.2.3:0x1df3").unwrap().port, 0x1df3);
        let o = url("udpm://239.1.2.3:7000?ttl=1&recv_buf_size=4096&transmit_only=true").unwrap();
        assert_eq!((o.ttl, o.recv_buf_size), (1, Some(4096)));
        // Options in a second '?' part count too (lcm_parse_url splits on every '?').
        assert_eq!(url("udpm://239.1.2.3:7000?x=1?ttl=2").unwrap().ttl, 2);
        assert!(matches!(url("memq://"), Err(UrlError::NotUdpm(u)) if u == "memq://"));
        for bad in [
            "udpm://10.0.0.1:7667",
            "udpm://239.1.1.1:99999",
            "udpm://239.1.1.1:",
            "udpm://239.1.1.1:7667x",
            "udpm://239.1.1.1",
            "udpm://x:1",
            "udpm://239.1.1.1:7667?ttl=256",
            "udpm://239.1.1.1:7667?ttl=",
            "udpm://239.1.1.1:7667?recv_buf_size=-1",
        ] {
            let e = url(bad).unwrap_err().to_string();
            assert!(e.contains(bad), "{bad}: {e}");
        }
    }

    #[test]
    fn short_message_known_bytes_round_trip() {
        let mut buf = [0u8; 64];
        let n = encode_short(0x0102_0304, "AB", &[9, 8], &mut buf).unwrap();
        // "LC02", seq, "AB\0", payload: the layout lcm_udpm_publish writes.
        assert_eq!(
            &buf[..n],
            &[0x4c, 0x43, 0x30, 0x32, 1, 2, 3, 4, b'A', b'B', 0, 9, 8]
        );
        assert_eq!(
            parse(&buf[..n]),
            Ok(Datagram::Message {
                seq: 0x0102_0304,
                channel: "AB",
                payload: &[9, 8]
            })
        );
        assert_eq!(encode_short(0, "AB", &[0; 60], &mut buf), None);
        assert_eq!(encode_short(0, &"c".repeat(64), &[], &mut [0; 128]), None);
    }

    #[test]
    fn fragments_and_bad_datagrams() {
        // LC03 header: magic, seq 5, msg_size 70000, offset 0, fragment 0 of 2, then "BIG\0".
        let mut f = vec![0x4c, 0x43, 0x30, 0x33, 0, 0, 0, 5];
        f.extend(70_000u32.to_be_bytes());
        f.extend([0, 0, 0, 0, 0, 0, 0, 2]);
        f.extend(b"BIG\0data");
        let first = Datagram::Fragment {
            seq: 5,
            msg_size: 70_000,
            fragment_no: 0,
            fragments_in_msg: 2,
            channel: Some("BIG"),
        };
        assert_eq!(parse(&f), Ok(first));
        f[17] = 1;
        assert!(matches!(
            parse(&f),
            Ok(Datagram::Fragment {
                fragment_no: 1,
                channel: None,
                ..
            })
        ));
        assert_eq!(parse(&f[..12]), Err(DatagramError::Short(12)));
        assert_eq!(parse(&[0x4c, 0x43]), Err(DatagramError::Short(2)));
        assert_eq!(parse(&[0; 9]), Err(DatagramError::Magic(0)));
        let mut long = vec![0x4c, 0x43, 0x30, 0x32, 0, 0, 0, 0];
        long.extend([b'x'; 64]);
        long.push(0);
        assert_eq!(parse(&long), Err(DatagramError::Channel), "64-byte channel");
        long.remove(8);
        assert!(parse(&long).is_ok(), "63-byte channel is LCM's limit");
        let not_utf8 = [0x4c, 0x43, 0x30, 0x32, 0, 0, 0, 0, 0xff, 0];
        assert_eq!(parse(&not_utf8), Err(DatagramError::Channel));
    }

    proptest::proptest! {
        #[test]
        fn parsing_arbitrary_bytes_never_panics(
            bytes in proptest::collection::vec(proptest::num::u8::ANY, 0..200),
            magic in proptest::sample::select(vec![SHORT_MAGIC, FRAGMENT_MAGIC, 0]),
        ) {
            let _ = parse(&bytes);
            // With a valid magic, the rest of the parser is reached too.
            let mut b = magic.to_be_bytes().to_vec();
            b.extend(&bytes);
            if let Ok(Datagram::Message { channel, payload, .. }) = parse(&b) {
                proptest::prop_assert!(channel.len() <= MAX_CHANNEL_LEN);
                proptest::prop_assert_eq!(
                    SHORT_HEADER_LEN + channel.len() + 1 + payload.len(),
                    b.len()
                );
            }
        }
    }
}
