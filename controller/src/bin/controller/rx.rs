//! LCM input over `udpm://` without liblcm's receive thread.
//!
//! Why: a liblcm handle that subscribes runs a receive thread that takes every datagram on the
//! group (this process's own joint commands, references and estimates included) and wakes the
//! dispatching thread through a pipe, about five syscalls per message. In the UML guest a
//! syscall is a ~8 us ptrace round trip, so at 1 kHz the controller instead takes all datagrams
//! of a cycle with one non-blocking `recvmmsg` and picks out the two channels it reads.
//! Publishing stays with liblcm on a handle that never subscribes (one `sendmsg` per message).
//! hil-bridge does the same on its side (`hil_bridge::udpm`).
//!
//! Wire format of LCM's UDP multicast: a short message is the magic "LC02" (big-endian u32), a
//! big-endian sequence number, the NUL-terminated channel name and the payload; large messages
//! come in "LC03" fragments, which the controller's inputs (a few hundred bytes) never need, so
//! fragments are counted and dropped.

use std::io;
use std::net::{Ipv4Addr, UdpSocket};
use std::os::fd::{AsRawFd, FromRawFd};
use std::time::Duration;

const SHORT_MAGIC: u32 = 0x4c43_3032;
const FRAGMENT_MAGIC: u32 = 0x4c43_3033;
const MAX_CHANNEL: usize = 63;
/// Datagrams per `recvmmsg`.
const BATCH: usize = 32;
/// Largest datagram kept (liblcm fragments above ~64 kB; ours are < 1 kB).
const DGRAM: usize = 2048;

/// The group and port of a `udpm://GROUP:PORT?opts` URL; `None` for other providers.
pub fn endpoint(url: &str) -> Option<Result<(Ipv4Addr, u16), String>> {
    let rest = url.strip_prefix("udpm://")?;
    let addr = rest.split('?').next().unwrap_or("");
    let (host, port) = addr.rsplit_once(':').unwrap_or((addr, "7667"));
    let parsed = (|| {
        let group = if host.is_empty() {
            Ipv4Addr::new(239, 255, 76, 67)
        } else {
            host.parse::<Ipv4Addr>()
                .map_err(|_| format!("LCM URL {url:?}: group is not an IPv4 address"))?
        };
        let port = port
            .parse::<u16>()
            .map_err(|_| format!("LCM URL {url:?}: port is not 0..=65535"))?;
        if !group.is_multicast() {
            return Err(format!("LCM URL {url:?}: group is not multicast"));
        }
        Ok((group, port))
    })();
    Some(parsed)
}

/// What one datagram holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Datagram<'a> {
    Message { channel: &'a str, payload: &'a [u8] },
    Fragment,
}

/// Splits a datagram into channel and payload; `None` if it is not LCM. Never panics.
pub fn parse(buf: &[u8]) -> Option<Datagram<'_>> {
    let magic = u32::from_be_bytes(buf.get(..4)?.try_into().ok()?);
    if magic == FRAGMENT_MAGIC {
        return Some(Datagram::Fragment);
    }
    if magic != SHORT_MAGIC || buf.len() < 8 {
        return None;
    }
    let body = &buf[8..];
    let end = body.iter().take(MAX_CHANNEL + 1).position(|&b| b == 0)?;
    let channel = std::str::from_utf8(&body[..end]).ok()?;
    Some(Datagram::Message {
        channel,
        payload: &body[end + 1..],
    })
}

/// A non-blocking UDP socket on the LCM group, set up like liblcm's receive socket
/// (SO_REUSEADDR + SO_REUSEPORT, so every process on the host gets its copy).
pub struct UdpmRx {
    sock: UdpSocket,
    bufs: Box<[[u8; DGRAM]; BATCH]>,
    /// Datagrams that were not LCM or were fragments.
    pub dropped: u64,
}

fn os_err(what: &str) -> io::Error {
    let e = io::Error::last_os_error();
    io::Error::new(e.kind(), format!("{what}: {e}"))
}

impl UdpmRx {
    pub fn open(group: Ipv4Addr, port: u16) -> io::Result<Self> {
        // SAFETY: plain socket(2); the fd is owned by the UdpSocket below.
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
        let sock = unsafe { UdpSocket::from_raw_fd(fd) };
        let one: libc::c_int = 1;
        for (opt, name) in [
            (libc::SO_REUSEADDR, "SO_REUSEADDR"),
            (libc::SO_REUSEPORT, "SO_REUSEPORT"),
        ] {
            // SAFETY: valid fd, pointer to a c_int of the size passed.
            let r = unsafe {
                libc::setsockopt(
                    fd,
                    libc::SOL_SOCKET,
                    opt,
                    (&one as *const libc::c_int).cast(),
                    size_of::<libc::c_int>() as libc::socklen_t,
                )
            };
            if r != 0 {
                return Err(os_err(name));
            }
        }
        let addr = libc::sockaddr_in {
            sin_family: libc::AF_INET as libc::sa_family_t,
            sin_port: port.to_be(),
            sin_addr: libc::in_addr { s_addr: 0 },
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
            return Err(os_err(&format!("bind to port {port}")));
        }
        sock.join_multicast_v4(&group, &Ipv4Addr::UNSPECIFIED)
            .map_err(|e| io::Error::new(e.kind(), format!("joining {group}: {e}")))?;
        Ok(Self {
            sock,
            bufs: Box::new([[0; DGRAM]; BATCH]),
            dropped: 0,
        })
    }

    /// Hands every pending LCM message to `f(channel, payload)`: one `recvmmsg`, more only
    /// while batches come back full. Returns the number of messages. No allocation.
    pub fn recv_all(&mut self, mut f: impl FnMut(&str, &[u8])) -> io::Result<usize> {
        let mut total = 0;
        loop {
            let mut iov: [libc::iovec; BATCH] = std::array::from_fn(|i| libc::iovec {
                iov_base: self.bufs[i].as_mut_ptr().cast(),
                iov_len: DGRAM,
            });
            // SAFETY: mmsghdr is plain data; all-zero is a valid empty header.
            let mut hdrs: [libc::mmsghdr; BATCH] = unsafe { std::mem::zeroed() };
            for (h, v) in hdrs.iter_mut().zip(iov.iter_mut()) {
                h.msg_hdr.msg_iov = v;
                h.msg_hdr.msg_iovlen = 1;
            }
            // SAFETY: BATCH headers, each pointing at one live DGRAM-byte buffer.
            let n = unsafe {
                libc::recvmmsg(
                    self.sock.as_raw_fd(),
                    hdrs.as_mut_ptr(),
                    BATCH as libc::c_uint,
                    libc::MSG_DONTWAIT,
                    std::ptr::null_mut(),
                )
            };
            if n < 0 {
                let e = io::Error::last_os_error();
                return match e.kind() {
                    io::ErrorKind::WouldBlock => Ok(total),
                    io::ErrorKind::Interrupted => continue,
                    _ => Err(io::Error::new(e.kind(), format!("recvmmsg: {e}"))),
                };
            }
            let n = n as usize;
            for (h, buf) in hdrs.iter().zip(self.bufs.iter()).take(n) {
                let len = (h.msg_len as usize).min(DGRAM);
                match parse(&buf[..len]) {
                    Some(Datagram::Message { channel, payload }) => {
                        total += 1;
                        f(channel, payload);
                    }
                    _ => self.dropped += 1,
                }
            }
            if n < BATCH {
                return Ok(total);
            }
        }
    }

    /// Waits until a datagram is pending or `timeout` passes; true if one is.
    pub fn wait(&self, timeout: Duration) -> io::Result<bool> {
        let mut p = libc::pollfd {
            fd: self.sock.as_raw_fd(),
            events: libc::POLLIN,
            revents: 0,
        };
        let ms = timeout.as_millis().min(i32::MAX as u128) as libc::c_int;
        // SAFETY: one valid pollfd.
        let r = unsafe { libc::poll(&mut p, 1, ms) };
        if r < 0 {
            let e = io::Error::last_os_error();
            if e.kind() == io::ErrorKind::Interrupted {
                return Ok(false);
            }
            return Err(io::Error::new(e.kind(), format!("poll: {e}")));
        }
        Ok(r > 0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn urls() {
        assert_eq!(endpoint("memq://"), None);
        assert_eq!(
            endpoint("udpm://239.255.76.98:7698?ttl=0"),
            Some(Ok((Ipv4Addr::new(239, 255, 76, 98), 7698)))
        );
        assert_eq!(
            endpoint("udpm://"),
            Some(Ok((Ipv4Addr::new(239, 255, 76, 67), 7667)))
        );
        for bad in [
            "udpm://10.0.0.1:7667",
            "udpm://239.1.1.1:99999",
            "udpm://x:1",
        ] {
            let e = endpoint(bad).unwrap().unwrap_err();
            assert!(e.contains(bad), "{e}");
        }
    }

    #[test]
    fn datagrams() {
        // "LC02", seq, "AB\0", payload: the layout liblcm's lcm_udpm.c writes.
        let d = [0x4c, 0x43, 0x30, 0x32, 0, 0, 0, 7, b'A', b'B', 0, 9, 8];
        assert_eq!(
            parse(&d),
            Some(Datagram::Message {
                channel: "AB",
                payload: &[9, 8]
            })
        );
        assert_eq!(
            parse(&[0x4c, 0x43, 0x30, 0x33, 0, 0]),
            Some(Datagram::Fragment)
        );
        assert_eq!(parse(&d[..3]), None);
        assert_eq!(parse(&d[..6]), None);
        assert_eq!(parse(&[0u8; 20]), None);
        let mut long = d[..8].to_vec();
        long.extend([b'x'; 80]);
        assert_eq!(parse(&long), None, "channel without NUL");
        // Arbitrary bytes never panic.
        let mut x = 0x9e37_79b9u32;
        for len in 0..200 {
            let v: Vec<u8> = (0..len)
                .map(|_| {
                    x ^= x << 13;
                    x ^= x >> 17;
                    x ^= x << 5;
                    x as u8
                })
                .collect();
            let _ = parse(&v);
        }
    }
}
