//! Worst-case bus load of a frame layout, classic CAN and CAN FD, 11-bit identifiers.
//!
//! Worst-case stuffing: a stuff bit after every 4 bits of the stuffed region (a stuff bit itself
//! starts the next run of 5 equal bits), i.e. `floor((n - 1) / 4)` stuff bits over `n` bits.
//!
//! Classic frame: SOF 1 + id 11 + RTR 1 + IDE 1 + r0 1 + DLC 4 + data 8s + CRC 15 = 34 + 8s
//! stuffed bits, then CRC delimiter 1 + ACK 2 + EOF 7 + intermission 3 = 13 unstuffed bits:
//! `34 + 8s + 13 + floor((33 + 8s) / 4)` bit times, 135 for s = 8, so 1 Mbit/s carries at most
//! 1e6 / 135 = 7407 worst-case 8-byte frames per second.
//!
//! CAN FD frame (ISO 11898-1:2015): arbitration phase SOF + id 11 + RRS + IDE + FDF + res + BRS
//! = 17 bits at the nominal rate; data phase ESI + DLC 4 + data 8s with dynamic stuffing (counted
//! over SOF..data, with the 4 worst-case stuff bits of the first 17 bits charged to arbitration),
//! then the stuff count 4 + CRC 17 (s <= 16) or 21, with one fixed stuff bit per 4 bits plus the
//! leading one (`ceil((4 + crc) / 4)`), and the CRC delimiter, at the data rate; then ACK 1 +
//! ACK delimiter 1 + EOF 7 + intermission 3 = 12 bits at the nominal rate. Without BRS all of it
//! runs at the nominal rate.

use crate::frame::fd_padded_len;
use thiserror::Error;

/// Bit rates of one bus.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Bitrate {
    /// Classic CAN at `nominal` bit/s.
    Classic { nominal: u32 },
    /// CAN FD: arbitration at `nominal`, data phase at `data` when `brs`.
    Fd { nominal: u32, data: u32, brs: bool },
}

impl Bitrate {
    /// The common 1 Mbit/s classic bus.
    pub const CLASSIC_1M: Bitrate = Bitrate::Classic { nominal: 1_000_000 };
    /// CAN FD 1 Mbit/s arbitration, 5 Mbit/s data, with bit-rate switch.
    pub const FD_1M_5M: Bitrate = Bitrate::Fd {
        nominal: 1_000_000,
        data: 5_000_000,
        brs: true,
    };

    fn is_fd(&self) -> bool {
        matches!(self, Bitrate::Fd { .. })
    }
}

/// Worst-case bit count of a classic data frame with `len` (0..=8) bytes, including the
/// 3-bit intermission.
pub fn classic_frame_bits(len: usize) -> u32 {
    let s = len.min(8) as u32;
    let stuffed = 34 + 8 * s;
    stuffed + 13 + (stuffed - 1) / 4
}

/// Worst-case (nominal-rate bits, data-rate bits) of a CAN FD frame with `len` bytes (padded up
/// to a valid FD length), including intermission.
pub fn fd_frame_bits(len: usize) -> (u32, u32) {
    let s = fd_padded_len(len.min(64)).unwrap_or(64) as u32;
    let dynamic = 17 + 5 + 8 * s;
    let dyn_stuff = (dynamic - 1) / 4;
    let arb_stuff = (17 - 1) / 4;
    let crc: u32 = if s <= 16 { 17 } else { 21 };
    let fixed_stuff = (4 + crc).div_ceil(4);
    let nominal = 17 + arb_stuff + 12;
    let data = 5 + 8 * s + (dyn_stuff - arb_stuff) + 4 + crc + fixed_stuff + 1;
    (nominal, data)
}

/// Worst-case duration of one frame in seconds.
pub fn frame_time_s(rate: Bitrate, len: usize, fd_frame: bool) -> f64 {
    match rate {
        Bitrate::Classic { nominal } => classic_frame_bits(len) as f64 / nominal as f64,
        Bitrate::Fd { nominal, .. } if !fd_frame => classic_frame_bits(len) as f64 / nominal as f64,
        Bitrate::Fd { nominal, data, brs } => {
            let (n, d) = fd_frame_bits(len);
            if brs {
                n as f64 / nominal as f64 + d as f64 / data as f64
            } else {
                (n + d) as f64 / nominal as f64
            }
        }
    }
}

/// Frames per second a bus carries back to back when every frame is the worst case.
pub fn max_frames_per_s(rate: Bitrate, len: usize, fd_frame: bool) -> f64 {
    1.0 / frame_time_s(rate, len, fd_frame)
}

/// One periodic message stream on a bus.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Stream {
    pub len: usize,
    pub fd: bool,
    pub per_s: f64,
}

/// The cyclic traffic of one bus of CiA 402 drives.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BusLayout {
    pub bitrate: Bitrate,
    pub drives: usize,
    /// SYNC rate (the control rate), Hz.
    pub cycle_hz: f64,
    /// RPDO payload per drive per cycle (4 = controlword + target torque).
    pub rpdo_len: usize,
    /// TPDO payload per drive per cycle (8 = statusword + torque + position).
    pub tpdo_len: usize,
    /// Heartbeat producer period per drive in ms (0 = none).
    pub heartbeat_ms: u32,
}

/// Load above the ceiling, or a layout that cannot be evaluated.
#[derive(Debug, Clone, Copy, PartialEq, Error)]
pub enum BusLoadError {
    #[error(
        "worst-case bus load {load_percent:.1} % exceeds the ceiling of {ceiling_percent:.1} %"
    )]
    AboveCeiling {
        load_percent: f64,
        ceiling_percent: f64,
    },
    #[error("{0} bytes do not fit in a {1} frame")]
    PayloadTooLong(usize, &'static str),
    #[error("invalid bus layout parameter `{0}`")]
    Invalid(&'static str),
}

/// The default ceiling on worst-case load: 80 %.
pub const DEFAULT_CEILING: f64 = 0.80;

impl BusLayout {
    /// Classic 1 Mbit/s, three drives at 1 kHz, RPDO 4 bytes, TPDO 8 bytes, heartbeat 100 ms.
    pub fn default_classic() -> Self {
        BusLayout {
            bitrate: Bitrate::CLASSIC_1M,
            drives: 3,
            cycle_hz: 1000.0,
            rpdo_len: 4,
            tpdo_len: 8,
            heartbeat_ms: 100,
        }
    }

    /// Worst-case fraction of bus time used (1.0 = saturated).
    pub fn load(&self) -> Result<f64, BusLoadError> {
        if !(self.cycle_hz.is_finite() && self.cycle_hz > 0.0) {
            return Err(BusLoadError::Invalid("cycle_hz"));
        }
        match self.bitrate {
            Bitrate::Classic { nominal: 0 } => {
                return Err(BusLoadError::Invalid("nominal bitrate"));
            }
            Bitrate::Fd { nominal, data, .. } if nominal == 0 || data == 0 => {
                return Err(BusLoadError::Invalid("bitrate"));
            }
            _ => {}
        }
        let fd = self.bitrate.is_fd();
        let max = if fd { 64 } else { 8 };
        for len in [self.rpdo_len, self.tpdo_len] {
            if len > max {
                return Err(BusLoadError::PayloadTooLong(
                    len,
                    if fd { "CAN FD" } else { "classic CAN" },
                ));
            }
        }
        // PDOs go as FD frames on an FD bus; SYNC and heartbeat stay classic.
        let n = self.drives as f64;
        let hb = if self.heartbeat_ms == 0 {
            0.0
        } else {
            1000.0 / self.heartbeat_ms as f64
        };
        let streams = [
            Stream {
                len: 0,
                fd: false,
                per_s: self.cycle_hz,
            },
            Stream {
                len: self.rpdo_len,
                fd,
                per_s: n * self.cycle_hz,
            },
            Stream {
                len: self.tpdo_len,
                fd,
                per_s: n * self.cycle_hz,
            },
            Stream {
                len: 1,
                fd: false,
                per_s: n * hb,
            },
        ];
        Ok(load_of(self.bitrate, &streams))
    }

    /// The load if it is at most `ceiling` (a fraction, e.g. [`DEFAULT_CEILING`]).
    pub fn check(&self, ceiling: f64) -> Result<f64, BusLoadError> {
        let load = self.load()?;
        if load > ceiling {
            Err(BusLoadError::AboveCeiling {
                load_percent: load * 100.0,
                ceiling_percent: ceiling * 100.0,
            })
        } else {
            Ok(load)
        }
    }
}

/// Worst-case load of arbitrary periodic streams.
pub fn load_of(rate: Bitrate, streams: &[Stream]) -> f64 {
    streams
        .iter()
        .map(|s| s.per_s * frame_time_s(rate, s.len, s.fd))
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn classic_hand_calculation() {
        // s = 8: stuffed region 34 + 64 = 98 bits, floor(97 / 4) = 24 stuff bits, + 13 = 135.
        assert_eq!(classic_frame_bits(8), 135);
        // s = 0 (SYNC): 34 + 13 + floor(33 / 4) = 8 -> 55.
        assert_eq!(classic_frame_bits(0), 55);
        // s = 4: 66 + 13 + floor(65 / 4) = 16 -> 95.
        assert_eq!(classic_frame_bits(4), 95);
        let fps = max_frames_per_s(Bitrate::CLASSIC_1M, 8, false);
        assert_eq!(fps.floor(), 7407.0);
    }

    #[test]
    fn fd_hand_calculation() {
        // s = 8: nominal 17 + 4 + 12 = 33; dynamic 17 + 5 + 64 = 86 bits -> floor(85/4) = 21
        // stuff bits, 17 of them in the data phase; data = 5 + 64 + 17 + 4 + 17 + 6 + 1 = 114.
        assert_eq!(fd_frame_bits(8), (33, 114));
        // s = 64: dynamic 534 -> 133 stuff, 129 in data; CRC 21 with 7 fixed stuff bits:
        // data = 5 + 512 + 129 + 4 + 21 + 7 + 1 = 679.
        assert_eq!(fd_frame_bits(64), (33, 679));
        // 9 bytes pad to 12.
        assert_eq!(fd_frame_bits(9), fd_frame_bits(12));
        // 1/5 Mbit/s BRS, 8 bytes: 33 us + 114 / 5 us = 55.8 us.
        let t = frame_time_s(Bitrate::FD_1M_5M, 8, true);
        assert!((t - 55.8e-6).abs() < 1e-12, "{t}");
        let no_brs = Bitrate::Fd {
            nominal: 1_000_000,
            data: 5_000_000,
            brs: false,
        };
        assert!((frame_time_s(no_brs, 8, true) - 147e-6).abs() < 1e-12);
    }

    #[test]
    fn default_layout_fits_and_six_drives_do_not() {
        // Per 1 ms cycle: SYNC 55 + 3 x (95 + 135) = 745 us, plus 3 heartbeats (65 bits)
        // at 10 Hz = 1.95 us/s -> 0.745 + 0.00195 = 0.74695.
        let l = BusLayout::default_classic();
        let load = l.check(DEFAULT_CEILING).unwrap();
        assert!((load - 0.74695).abs() < 1e-9, "{load}");
        let six = BusLayout { drives: 6, ..l };
        // 55 + 6 x 230 = 1435 us per 1 ms cycle.
        assert!((six.load().unwrap() - 1.43890).abs() < 1e-9);
        assert!(matches!(
            six.check(DEFAULT_CEILING),
            Err(BusLoadError::AboveCeiling { .. })
        ));
        // Six drives on CAN FD 1/5 Mbit/s with a 12-byte TPDO (velocity too): SYNC 55 us,
        // RPDO 4 bytes: nominal 33 + data (5+32+ (floor(53/4)=13 - 4 = 9) + 4+17+6+1 = 74)/5,
        // TPDO 12 bytes: 33 + (5+96+ (floor(117/4)=29-4 = 25) +4+17+6+1 = 154)/5.
        let fd = BusLayout {
            bitrate: Bitrate::FD_1M_5M,
            drives: 6,
            tpdo_len: 12,
            ..l
        };
        let per_cycle_us = 55.0 + 6.0 * ((33.0 + 74.0 / 5.0) + (33.0 + 154.0 / 5.0));
        let expect = per_cycle_us * 1e-3 + 6.0 * 10.0 * 65e-6;
        assert!((fd.load().unwrap() - expect).abs() < 1e-9);
        assert!(fd.check(DEFAULT_CEILING).is_ok(), "{}", fd.load().unwrap());
        assert!(matches!(
            BusLayout { tpdo_len: 9, ..l }.load(),
            Err(BusLoadError::PayloadTooLong(9, _))
        ));
    }
}
