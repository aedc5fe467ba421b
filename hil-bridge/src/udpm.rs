//! LCM `udpm` datagrams without liblcm: the URL's group and port, and the short-message header.
//!
//! Why the bridge reads LCM itself: a liblcm instance that subscribes runs a receive thread
//! that takes every datagram on the group (its own joint statuses included) and wakes the
//! dispatching thread through a pipe, about five syscalls per message. In the UML guest each
//! syscall is a ptrace round trip (~8 µs), so the cycle thread instead takes all datagrams of a
//! cycle in one `recvmmsg` and picks out the two channels it serves. Publishing stays with
//! liblcm, on a handle that never subscribes (it costs one `sendmsg` per message).
//!
//! Wire format (LCM's UDP multicast protocol): a short message is the big-endian magic
//! [`SHORT_MAGIC`] ("LC02"), a big-endian sequence number, the NUL-terminated channel name and
//! the payload. Larger messages are split in fragments ([`FRAGMENT_MAGIC`], "LC03"); the
//! bridge's inputs are a few hundred bytes, so fragments are reported, not reassembled.

use std::net::Ipv4Addr;
use thiserror::Error;

/// "LC02": a whole message in one datagram.
pub const SHORT_MAGIC: u32 = 0x4c43_3032;
/// "LC03": one fragment of a large message.
pub const FRAGMENT_MAGIC: u32 = 0x4c43_3033;
/// liblcm's default group and port (`udpm://239.255.76.67:7667`).
pub const DEFAULT_GROUP: Ipv4Addr = Ipv4Addr::new(239, 255, 76, 67);
pub const DEFAULT_PORT: u16 = 7667;
/// LCM's longest channel name, bytes.
pub const MAX_CHANNEL: usize = 63;

/// The multicast group and port of a `udpm://` URL.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Endpoint {
    pub group: Ipv4Addr,
    pub port: u16,
}

/// A URL the bridge cannot receive on.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum UrlError {
    #[error("LCM URL {0:?}: hil-bridge receives over udpm:// only")]
    NotUdpm(String),
    #[error("LCM URL {url:?}: {why}")]
    Bad { url: String, why: &'static str },
}

/// Parses `udpm://GROUP:PORT?options` (group and port default to liblcm's).
pub fn parse_url(url: &str) -> Result<Endpoint, UrlError> {
    let rest = url
        .strip_prefix("udpm://")
        .ok_or_else(|| UrlError::NotUdpm(url.to_string()))?;
    let addr = rest.split('?').next().unwrap_or("");
    let bad = |why| UrlError::Bad {
        url: url.to_string(),
        why,
    };
    let (host, port) = match addr.rsplit_once(':') {
        Some((h, p)) => (
            h,
            p.parse::<u16>().map_err(|_| bad("port is not 0..=65535"))?,
        ),
        None => (addr, DEFAULT_PORT),
    };
    let group = if host.is_empty() {
        DEFAULT_GROUP
    } else {
        host.parse::<Ipv4Addr>()
            .map_err(|_| bad("group is not an IPv4 address"))?
    };
    if !group.is_multicast() {
        return Err(bad("group is not a multicast address (224.0.0.0/4)"));
    }
    Ok(Endpoint { group, port })
}

/// One received datagram.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Datagram<'a> {
    Message {
        seq: u32,
        channel: &'a str,
        payload: &'a [u8],
    },
    /// A fragment of a large message (not reassembled).
    Fragment,
}

/// Why a datagram is not LCM.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Error)]
pub enum DatagramError {
    #[error("{0} bytes: shorter than the LCM header")]
    Short(usize),
    #[error("magic {0:#010x} is not LCM's")]
    Magic(u32),
    #[error("channel name not NUL-terminated within {MAX_CHANNEL} bytes")]
    Channel,
}

/// Splits a datagram into channel and payload; never panics, never trusts a length.
pub fn parse(buf: &[u8]) -> Result<Datagram<'_>, DatagramError> {
    if buf.len() < 8 {
        return Err(DatagramError::Short(buf.len()));
    }
    let magic = u32::from_be_bytes([buf[0], buf[1], buf[2], buf[3]]);
    match magic {
        SHORT_MAGIC => {}
        FRAGMENT_MAGIC => return Ok(Datagram::Fragment),
        m => return Err(DatagramError::Magic(m)),
    }
    let seq = u32::from_be_bytes([buf[4], buf[5], buf[6], buf[7]]);
    let body = &buf[8..];
    let end = body
        .iter()
        .take(MAX_CHANNEL + 1)
        .position(|&b| b == 0)
        .ok_or(DatagramError::Channel)?;
    let channel = std::str::from_utf8(&body[..end]).map_err(|_| DatagramError::Channel)?;
    Ok(Datagram::Message {
        seq,
        channel,
        payload: &body[end + 1..],
    })
}

/// Writes a short message into `out` (tests and tools); returns its length, `None` if it does
/// not fit or the channel is too long.
pub fn encode_short(seq: u32, channel: &str, payload: &[u8], out: &mut [u8]) -> Option<usize> {
    let n = 8 + channel.len() + 1 + payload.len();
    if channel.len() > MAX_CHANNEL || channel.as_bytes().contains(&0) || out.len() < n {
        return None;
    }
    out[..4].copy_from_slice(&SHORT_MAGIC.to_be_bytes());
    out[4..8].copy_from_slice(&seq.to_be_bytes());
    out[8..8 + channel.len()].copy_from_slice(channel.as_bytes());
    out[8 + channel.len()] = 0;
    out[9 + channel.len()..n].copy_from_slice(payload);
    Some(n)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn urls() {
        let d = Endpoint {
            group: DEFAULT_GROUP,
            port: DEFAULT_PORT,
        };
        assert_eq!(parse_url("udpm://239.255.76.67:7667?ttl=0"), Ok(d));
        assert_eq!(parse_url("udpm://"), Ok(d));
        assert_eq!(
            parse_url("udpm://239.1.2.3:7000").unwrap(),
            Endpoint {
                group: Ipv4Addr::new(239, 1, 2, 3),
                port: 7000
            }
        );
        assert!(matches!(parse_url("memq://"), Err(UrlError::NotUdpm(_))));
        assert!(matches!(
            parse_url("udpm://10.0.0.1:7667"),
            Err(UrlError::Bad { .. })
        ));
        assert!(matches!(
            parse_url("udpm://239.1.2.3:99999"),
            Err(UrlError::Bad { .. })
        ));
    }

    #[test]
    fn short_message_round_trip_and_known_bytes() {
        let mut buf = [0u8; 64];
        let n = encode_short(0x0102_0304, "AB", &[9, 8], &mut buf).unwrap();
        // "LC02", seq, "AB\0", payload: the layout liblcm's lcm_udpm.c writes.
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
    }

    #[test]
    fn bad_datagrams_are_errors() {
        assert_eq!(parse(&[0x4c, 0x43]), Err(DatagramError::Short(2)));
        assert_eq!(
            parse(&[0, 0, 0, 0, 0, 0, 0, 0, 0]),
            Err(DatagramError::Magic(0))
        );
        // No NUL within the channel limit.
        let mut long = vec![0x4c, 0x43, 0x30, 0x32, 0, 0, 0, 0];
        long.extend(std::iter::repeat_n(b'x', 80));
        assert_eq!(parse(&long), Err(DatagramError::Channel));
        let frag = [0x4c, 0x43, 0x30, 0x33, 0, 0, 0, 1, 0, 0];
        assert_eq!(parse(&frag), Ok(Datagram::Fragment));
        // Arbitrary bytes never panic.
        let mut x = 0x1234_5678u32;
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
