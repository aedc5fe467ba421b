//! CAN frames as `candump -L` log lines, `(sec.usec) iface id#data`, formatted without
//! allocating (the binary records every frame it sends and receives from the cycle thread).
//!
//! Why here and not `candump`: in the UML guest a separate candump process costs a `recvmsg`
//! per frame; the bridge already holds every frame and writes the log in large chunks.
//! The timestamp is the bridge's CLOCK_MONOTONIC (the same clock as the `utime` of its joint
//! statuses), not wall time. Layout as can-utils' `lib.c` writes it: 3 hex digits of 11-bit id,
//! `#` and the payload in upper-case hex; CAN FD `id##F` + payload (F: flags nibble, 1 = BRS);
//! remote `id#R` + length; error frames 8 hex digits (CAN_ERR_FLAG | class) + 8 data bytes.

use canopen::Frame;

/// Longest line [`write_line`] produces (CAN FD with 64 bytes, a 15-character interface).
pub const MAX_LINE: usize = 20 + 1 + 15 + 1 + 8 + 3 + 128 + 1;

const HEX: &[u8; 16] = b"0123456789ABCDEF";
const CAN_ERR_FLAG: u32 = 0x2000_0000;

fn hex(out: &mut Vec<u8>, v: u64, digits: u32) {
    for k in (0..digits).rev() {
        out.push(HEX[((v >> (4 * k)) & 0xF) as usize]);
    }
}

fn dec(out: &mut Vec<u8>, v: u64, min_digits: u32) {
    let mut d = [0u8; 20];
    let mut n = 0;
    let mut x = v;
    loop {
        d[n] = b'0' + (x % 10) as u8;
        n += 1;
        x /= 10;
        if x == 0 {
            break;
        }
    }
    for _ in n..min_digits as usize {
        out.push(b'0');
    }
    for k in (0..n).rev() {
        out.push(d[k]);
    }
}

/// Appends one log line (with its newline) for `f` seen on `iface` at `t_us`. Allocates only
/// if `out` has less than [`MAX_LINE`] bytes of spare capacity.
pub fn write_line(out: &mut Vec<u8>, t_us: u64, iface: &str, f: &Frame) {
    out.push(b'(');
    dec(out, t_us / 1_000_000, 10);
    out.push(b'.');
    dec(out, t_us % 1_000_000, 6);
    out.extend_from_slice(b") ");
    out.extend_from_slice(&iface.as_bytes()[..iface.len().min(15)]);
    out.push(b' ');
    if f.is_error() {
        hex(out, (CAN_ERR_FLAG | f.id() as u32) as u64, 8);
    } else {
        hex(out, f.id() as u64, 3);
    }
    out.push(b'#');
    if f.is_remote() {
        out.push(b'R');
        if !f.is_empty() {
            dec(out, f.len() as u64, 1);
        }
    } else {
        if f.is_fd() {
            out.push(b'#');
            hex(out, if f.brs() { 1 } else { 0 }, 1);
        }
        for &b in f.data() {
            hex(out, b as u64, 2);
        }
    }
    out.push(b'\n');
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line(t: u64, f: &Frame) -> String {
        let mut v = Vec::with_capacity(MAX_LINE);
        write_line(&mut v, t, "vcan0", f);
        assert!(v.len() <= MAX_LINE);
        String::from_utf8(v).unwrap()
    }

    #[test]
    fn classic_fd_remote_and_error_lines() {
        let f = Frame::new(0x181, &[0x37, 0x06, 0, 0, 0xAB, 0xCD, 0xEF, 0x01]).unwrap();
        assert_eq!(
            line(12_345_678_901, &f),
            "(0000012345.678901) vcan0 181#37060000ABCDEF01\n"
        );
        assert_eq!(
            line(5, &Frame::new(0x80, &[]).unwrap()),
            "(0000000000.000005) vcan0 080#\n"
        );
        let fd = Frame::new_fd(0x201, &[1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12], true).unwrap();
        assert_eq!(
            line(0, &fd),
            "(0000000000.000000) vcan0 201##10102030405060708090A0B0C\n"
        );
        let r = Frame::remote(0x701, 1).unwrap();
        assert_eq!(line(0, &r), "(0000000000.000000) vcan0 701#R1\n");
        let e = Frame::error(0x40, &[0; 8]);
        assert_eq!(
            line(0, &e),
            "(0000000000.000000) vcan0 20000040#0000000000000000\n"
        );
    }

    #[test]
    fn longest_line_fits_max_line() {
        let f = Frame::new_fd(0x7FF, &[0xFF; 64], true).unwrap();
        let mut v = Vec::with_capacity(MAX_LINE);
        write_line(&mut v, u64::MAX, "a_very_long_ifa", &f);
        assert!(v.len() <= MAX_LINE, "{} > {MAX_LINE}", v.len());
        assert_eq!(v.capacity(), MAX_LINE, "no reallocation");
    }
}
