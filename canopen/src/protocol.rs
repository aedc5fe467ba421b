//! The [`DriveProtocol`] trait: encode a torque command and decode feedback for one joint,
//! whatever the bus protocol. Implemented by CiA 402 cyclic synchronous torque ([`Cia402Cst`])
//! and by the "MIT mode" packing of many low-cost actuators ([`MitProtocol`]).

use crate::Frame;
use crate::cia301::NodeId;
use crate::frame::fd_padded_len;
use thiserror::Error;

/// A joint-level command in SI units at the motor. CiA 402 CST uses only `torque_nm`;
/// MIT mode sends all five (the actuator computes kp (p - p_d) + kd (v - v_d) + t_ff).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct JointCommand {
    pub position_rad: f64,
    pub velocity_rad_s: f64,
    pub kp: f64,
    pub kd: f64,
    pub torque_nm: f64,
}

/// Feedback of one joint in SI units at the motor.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct JointFeedback {
    pub position_rad: f64,
    /// Absent when the layout does not carry velocity (classic CiA 402 TPDO1: host estimates).
    pub velocity_rad_s: Option<f64>,
    pub torque_nm: f64,
    /// Protocol status (CiA 402 statusword), if any.
    pub status: Option<u16>,
}

/// An encoded command; `clamped` says some field was limited to its range.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Encoded {
    pub frame: Frame,
    pub clamped: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Error)]
pub enum ProtocolError {
    #[error("command field `{0}` is not finite")]
    NonFinite(&'static str),
    #[error("frame id 0x{got:03X} is not the feedback id 0x{expected:03X}")]
    WrongId { expected: u16, got: u16 },
    #[error("feedback frame has {got} bytes, expected at least {expected}")]
    WrongLength { expected: usize, got: usize },
    #[error("remote or error frame where feedback was expected")]
    NotData,
    #[error("reply is for motor {got}, expected {expected}")]
    WrongMotor { expected: u8, got: u8 },
    #[error("invalid protocol parameter `{0}`")]
    InvalidParameter(&'static str),
}

/// Encode commands / decode feedback for one joint.
pub trait DriveProtocol {
    /// The frame carrying `cmd`. Non-finite fields are rejected; out-of-range ones clamped.
    fn encode_command(&self, cmd: &JointCommand) -> Result<Encoded, ProtocolError>;
    /// Decodes a feedback frame of this joint.
    fn decode_feedback(&self, frame: &Frame) -> Result<JointFeedback, ProtocolError>;
    /// The id feedback arrives on (for routing received frames).
    fn feedback_id(&self) -> u16;
}

// ---------------------------------------------------------------- CiA 402 CST

/// Motor torque in Nm to CiA 402 per mille of rated torque (0x6071 units), clamped to
/// `+-max_permille` (0x6072). Returns the value and whether it was clamped.
pub fn torque_to_permille(
    nm: f64,
    rated_nm: f64,
    max_permille: u16,
) -> Result<(i16, bool), ProtocolError> {
    if !nm.is_finite() {
        return Err(ProtocolError::NonFinite("torque_nm"));
    }
    let max = max_permille.min(i16::MAX as u16) as f64;
    let raw = (nm / rated_nm * 1000.0).round();
    let v = raw.clamp(-max, max);
    Ok((v as i16, v != raw))
}

/// Per mille of rated torque to Nm.
pub fn permille_to_torque(permille: i16, rated_nm: f64) -> f64 {
    permille as f64 * rated_nm / 1000.0
}

/// RPDO1 of the default layout: controlword (0x6040) + target torque (0x6071), 4 bytes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Rpdo1 {
    pub controlword: u16,
    pub target_torque: i16,
}

impl Rpdo1 {
    pub const LEN: usize = 4;

    /// `fd`: `Some(brs)` sends a CAN FD frame.
    pub fn encode(&self, node: NodeId, fd: Option<bool>) -> Frame {
        let c = self.controlword.to_le_bytes();
        let t = self.target_torque.to_le_bytes();
        let d = [c[0], c[1], t[0], t[1]];
        let f = match fd {
            Some(brs) => Frame::new_fd(node.rpdo1_id(), &d, brs),
            None => Frame::new(node.rpdo1_id(), &d),
        };
        f.unwrap_or_else(|_| Frame::error(0, &[]))
    }

    pub fn decode(d: &[u8]) -> Option<Self> {
        (d.len() >= Self::LEN).then(|| Rpdo1 {
            controlword: u16::from_le_bytes([d[0], d[1]]),
            target_torque: i16::from_le_bytes([d[2], d[3]]),
        })
    }
}

/// TPDO1: statusword (0x6041) + torque actual (0x6077) + position actual (0x6064), 8 bytes;
/// in the CAN FD layout also velocity actual (0x606C), 12 bytes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Tpdo1 {
    pub statusword: u16,
    pub torque_actual: i16,
    pub position: i32,
    pub velocity: Option<i32>,
}

impl Tpdo1 {
    pub const LEN: usize = 8;
    pub const LEN_WITH_VELOCITY: usize = 12;

    pub fn decode(d: &[u8], with_velocity: bool) -> Option<Self> {
        let need = if with_velocity {
            Self::LEN_WITH_VELOCITY
        } else {
            Self::LEN
        };
        if d.len() < need {
            return None;
        }
        Some(Tpdo1 {
            statusword: u16::from_le_bytes([d[0], d[1]]),
            torque_actual: i16::from_le_bytes([d[2], d[3]]),
            position: i32::from_le_bytes([d[4], d[5], d[6], d[7]]),
            velocity: with_velocity.then(|| i32::from_le_bytes([d[8], d[9], d[10], d[11]])),
        })
    }

    pub fn encode(&self, node: NodeId, fd: Option<bool>) -> Frame {
        let mut d = [0u8; 12];
        d[0..2].copy_from_slice(&self.statusword.to_le_bytes());
        d[2..4].copy_from_slice(&self.torque_actual.to_le_bytes());
        d[4..8].copy_from_slice(&self.position.to_le_bytes());
        let n = match self.velocity {
            Some(v) => {
                d[8..12].copy_from_slice(&v.to_le_bytes());
                12
            }
            None => 8,
        };
        let f = match fd {
            Some(brs) => Frame::new_fd(node.tpdo1_id(), &d[..fd_padded_len(n).unwrap_or(n)], brs),
            None => Frame::new(node.tpdo1_id(), &d[..n]),
        };
        f.unwrap_or_else(|_| Frame::error(0, &[]))
    }
}

/// CiA 402 cyclic synchronous torque over the default PDO layout.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Cia402Cst {
    pub node: NodeId,
    /// Rated torque 0x6076 in Nm (the drive stores mNm).
    pub rated_torque_nm: f64,
    /// Max torque 0x6072 in per mille.
    pub max_torque_permille: u16,
    /// Encoder counts per motor revolution (position actual 0x6064 units).
    pub counts_per_rev: u32,
    /// `Some(brs)` for CAN FD frames; FD TPDO1 carries velocity too.
    pub fd: Option<bool>,
    /// Controlword sent with the torque. Starts at "disable voltage", so a bare trait user can
    /// never enable a drive by accident; the master sets it while walking the state machine.
    pub controlword: u16,
}

impl Cia402Cst {
    pub fn new(
        node: NodeId,
        rated_torque_nm: f64,
        max_torque_permille: u16,
        counts_per_rev: u32,
        fd: Option<bool>,
    ) -> Result<Self, ProtocolError> {
        if !(rated_torque_nm.is_finite() && rated_torque_nm > 0.0) {
            return Err(ProtocolError::InvalidParameter("rated_torque_nm"));
        }
        if counts_per_rev == 0 {
            return Err(ProtocolError::InvalidParameter("counts_per_rev"));
        }
        Ok(Cia402Cst {
            node,
            rated_torque_nm,
            max_torque_permille,
            counts_per_rev,
            fd,
            controlword: crate::cia402::cw::DISABLE_VOLTAGE,
        })
    }

    fn rad_per_count(&self) -> f64 {
        core::f64::consts::TAU / self.counts_per_rev as f64
    }

    /// Decodes the raw TPDO1 of this drive.
    pub fn decode_tpdo(&self, frame: &Frame) -> Result<Tpdo1, ProtocolError> {
        if !frame.is_data() {
            return Err(ProtocolError::NotData);
        }
        if frame.id() != self.feedback_id() {
            return Err(ProtocolError::WrongId {
                expected: self.feedback_id(),
                got: frame.id(),
            });
        }
        let with_v = self.fd.is_some();
        let need = if with_v {
            Tpdo1::LEN_WITH_VELOCITY
        } else {
            Tpdo1::LEN
        };
        Tpdo1::decode(frame.data(), with_v).ok_or(ProtocolError::WrongLength {
            expected: need,
            got: frame.len(),
        })
    }
}

impl DriveProtocol for Cia402Cst {
    fn encode_command(&self, cmd: &JointCommand) -> Result<Encoded, ProtocolError> {
        let (permille, clamped) = torque_to_permille(
            cmd.torque_nm,
            self.rated_torque_nm,
            self.max_torque_permille,
        )?;
        let frame = Rpdo1 {
            controlword: self.controlword,
            target_torque: permille,
        }
        .encode(self.node, self.fd);
        Ok(Encoded { frame, clamped })
    }

    fn decode_feedback(&self, frame: &Frame) -> Result<JointFeedback, ProtocolError> {
        let t = self.decode_tpdo(frame)?;
        Ok(JointFeedback {
            position_rad: t.position as f64 * self.rad_per_count(),
            velocity_rad_s: t.velocity.map(|v| v as f64 * self.rad_per_count()),
            torque_nm: permille_to_torque(t.torque_actual, self.rated_torque_nm),
            status: Some(t.statusword),
        })
    }

    fn feedback_id(&self) -> u16 {
        self.node.tpdo1_id()
    }
}

// ---------------------------------------------------------------- MIT mode

/// Value ranges of the MIT packing (they differ per actuator model).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MitRanges {
    pub p_min: f64,
    pub p_max: f64,
    pub v_min: f64,
    pub v_max: f64,
    pub kp_max: f64,
    pub kd_max: f64,
    pub t_min: f64,
    pub t_max: f64,
}

impl Default for MitRanges {
    /// The mini-cheetah actuator's ranges.
    fn default() -> Self {
        MitRanges {
            p_min: -12.5,
            p_max: 12.5,
            v_min: -65.0,
            v_max: 65.0,
            kp_max: 500.0,
            kd_max: 5.0,
            t_min: -18.0,
            t_max: 18.0,
        }
    }
}

/// MIT-mode protocol: command `p 16 | v 12 | kp 12 | kd 12 | t 12` bits big-endian in 8 bytes,
/// reply `id 8 | p 16 | v 12 | t 12` in 6 bytes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MitProtocol {
    pub motor_id: u8,
    /// Id commands go to (usually the motor id).
    pub command_id: u16,
    /// Id replies arrive on (often the host id, 0); byte 0 names the motor.
    pub reply_id: u16,
    pub ranges: MitRanges,
}

/// Scales `x` in `min..=max` to an unsigned `bits`-bit integer (rounded, clamped).
/// Written without `f64::clamp`, which panics on inverted bounds (the fields are public).
fn float_to_uint(x: f64, min: f64, max: f64, bits: u32) -> (u32, bool) {
    let top = ((1u32 << bits) - 1) as f64;
    let c = if x < min {
        min
    } else if x > max {
        max
    } else {
        x
    };
    (((c - min) * top / (max - min)).round() as u32, c != x)
}

fn uint_to_float(u: u32, min: f64, max: f64, bits: u32) -> f64 {
    let top = ((1u32 << bits) - 1) as f64;
    u as f64 * (max - min) / top + min
}

impl MitProtocol {
    pub fn new(
        motor_id: u8,
        command_id: u16,
        reply_id: u16,
        ranges: MitRanges,
    ) -> Result<Self, ProtocolError> {
        let r = &ranges;
        let ok = |lo: f64, hi: f64| lo.is_finite() && hi.is_finite() && lo < hi;
        if !ok(r.p_min, r.p_max) {
            return Err(ProtocolError::InvalidParameter("p range"));
        }
        if !ok(r.v_min, r.v_max) {
            return Err(ProtocolError::InvalidParameter("v range"));
        }
        if !ok(0.0, r.kp_max) {
            return Err(ProtocolError::InvalidParameter("kp_max"));
        }
        if !ok(0.0, r.kd_max) {
            return Err(ProtocolError::InvalidParameter("kd_max"));
        }
        if !ok(r.t_min, r.t_max) {
            return Err(ProtocolError::InvalidParameter("t range"));
        }
        if command_id > crate::frame::MAX_STANDARD_ID || reply_id > crate::frame::MAX_STANDARD_ID {
            return Err(ProtocolError::InvalidParameter("can id"));
        }
        Ok(MitProtocol {
            motor_id,
            command_id,
            reply_id,
            ranges,
        })
    }

    /// The special frame that enters motor mode (`FF FF FF FF FF FF FF FC`).
    pub fn enter_motor_mode(&self) -> Frame {
        self.special(0xFC)
    }
    /// Leaves motor mode (`... FD`).
    pub fn exit_motor_mode(&self) -> Frame {
        self.special(0xFD)
    }
    /// Sets the current position as zero (`... FE`).
    pub fn set_zero(&self) -> Frame {
        self.special(0xFE)
    }

    fn special(&self, last: u8) -> Frame {
        let mut d = [0xFF; 8];
        d[7] = last;
        Frame::new(self.command_id, &d).unwrap_or_else(|_| Frame::error(0, &[]))
    }

    /// Encodes a reply as the actuator would (for emulators and tests).
    pub fn encode_reply(&self, fb: &JointFeedback) -> Frame {
        let r = &self.ranges;
        let (p, _) = float_to_uint(fb.position_rad, r.p_min, r.p_max, 16);
        let (v, _) = float_to_uint(fb.velocity_rad_s.unwrap_or(0.0), r.v_min, r.v_max, 12);
        let (t, _) = float_to_uint(fb.torque_nm, r.t_min, r.t_max, 12);
        let d = [
            self.motor_id,
            (p >> 8) as u8,
            p as u8,
            (v >> 4) as u8,
            ((v & 0xF) << 4 | t >> 8) as u8,
            t as u8,
        ];
        Frame::new(self.reply_id, &d).unwrap_or_else(|_| Frame::error(0, &[]))
    }
}

impl DriveProtocol for MitProtocol {
    fn encode_command(&self, c: &JointCommand) -> Result<Encoded, ProtocolError> {
        let fields = [
            ("position_rad", c.position_rad),
            ("velocity_rad_s", c.velocity_rad_s),
            ("kp", c.kp),
            ("kd", c.kd),
            ("torque_nm", c.torque_nm),
        ];
        for (name, v) in fields {
            if !v.is_finite() {
                return Err(ProtocolError::NonFinite(name));
            }
        }
        let r = &self.ranges;
        let (p, c1) = float_to_uint(c.position_rad, r.p_min, r.p_max, 16);
        let (v, c2) = float_to_uint(c.velocity_rad_s, r.v_min, r.v_max, 12);
        let (kp, c3) = float_to_uint(c.kp, 0.0, r.kp_max, 12);
        let (kd, c4) = float_to_uint(c.kd, 0.0, r.kd_max, 12);
        let (t, c5) = float_to_uint(c.torque_nm, r.t_min, r.t_max, 12);
        let d = [
            (p >> 8) as u8,
            p as u8,
            (v >> 4) as u8,
            ((v & 0xF) << 4 | kp >> 8) as u8,
            kp as u8,
            (kd >> 4) as u8,
            ((kd & 0xF) << 4 | t >> 8) as u8,
            t as u8,
        ];
        let frame = Frame::new(self.command_id, &d)
            .map_err(|_| ProtocolError::InvalidParameter("command_id"))?;
        Ok(Encoded {
            frame,
            clamped: c1 || c2 || c3 || c4 || c5,
        })
    }

    fn decode_feedback(&self, f: &Frame) -> Result<JointFeedback, ProtocolError> {
        if !f.is_data() {
            return Err(ProtocolError::NotData);
        }
        if f.id() != self.reply_id {
            return Err(ProtocolError::WrongId {
                expected: self.reply_id,
                got: f.id(),
            });
        }
        let d = f.data();
        if d.len() < 6 {
            return Err(ProtocolError::WrongLength {
                expected: 6,
                got: d.len(),
            });
        }
        if d[0] != self.motor_id {
            return Err(ProtocolError::WrongMotor {
                expected: self.motor_id,
                got: d[0],
            });
        }
        let p = (d[1] as u32) << 8 | d[2] as u32;
        let v = (d[3] as u32) << 4 | (d[4] as u32) >> 4;
        let t = ((d[4] as u32) & 0xF) << 8 | d[5] as u32;
        let r = &self.ranges;
        Ok(JointFeedback {
            position_rad: uint_to_float(p, r.p_min, r.p_max, 16),
            velocity_rad_s: Some(uint_to_float(v, r.v_min, r.v_max, 12)),
            torque_nm: uint_to_float(t, r.t_min, r.t_max, 12),
            status: None,
        })
    }

    fn feedback_id(&self) -> u16 {
        self.reply_id
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn permille_scaling_sign_clamp() {
        // Rated 2.5 Nm: 1 Nm is 400 per mille; -1 Nm is -400; 10 Nm clamps at 1500.
        assert_eq!(torque_to_permille(1.0, 2.5, 1500), Ok((400, false)));
        assert_eq!(torque_to_permille(-1.0, 2.5, 1500), Ok((-400, false)));
        assert_eq!(torque_to_permille(10.0, 2.5, 1500), Ok((1500, true)));
        assert_eq!(torque_to_permille(-10.0, 2.5, 1500), Ok((-1500, true)));
        assert_eq!(
            torque_to_permille(f64::NAN, 2.5, 1500),
            Err(ProtocolError::NonFinite("torque_nm"))
        );
        assert!(torque_to_permille(f64::INFINITY, 2.5, 1500).is_err());
    }

    #[test]
    fn cst_bytes_and_feedback_units() {
        let node = NodeId::new(2).unwrap();
        let mut p = Cia402Cst::new(node, 2.0, 1000, 4096, None).unwrap();
        p.controlword = 0x0F;
        let e = p
            .encode_command(&JointCommand {
                torque_nm: -0.5,
                ..Default::default()
            })
            .unwrap();
        // -250 per mille = 0xFF06 little-endian.
        assert_eq!(e.frame.id(), 0x202);
        assert_eq!(e.frame.data(), &[0x0F, 0x00, 0x06, 0xFF]);
        let t = Tpdo1 {
            statusword: 0x0237,
            torque_actual: 500,
            position: 1024,
            velocity: None,
        };
        let fb = p.decode_feedback(&t.encode(node, None)).unwrap();
        assert!((fb.position_rad - core::f64::consts::FRAC_PI_2).abs() < 1e-12);
        assert_eq!(fb.torque_nm, 1.0);
        assert_eq!(fb.status, Some(0x0237));
        assert_eq!(fb.velocity_rad_s, None);
        let short = Frame::new(0x182, &[0; 7]).unwrap();
        assert_eq!(
            p.decode_feedback(&short),
            Err(ProtocolError::WrongLength {
                expected: 8,
                got: 7
            })
        );
    }

    #[test]
    fn cst_fd_layout_carries_velocity() {
        let node = NodeId::new(1).unwrap();
        let p = Cia402Cst::new(node, 1.0, 1000, 1000, Some(true)).unwrap();
        let t = Tpdo1 {
            statusword: 0x27,
            torque_actual: -1,
            position: -5,
            velocity: Some(250),
        };
        let f = t.encode(node, Some(true));
        assert!(f.is_fd() && f.brs());
        assert_eq!(f.len(), 12);
        let fb = p.decode_feedback(&f).unwrap();
        assert!(
            (fb.velocity_rad_s.unwrap() - 250.0 * core::f64::consts::TAU / 1000.0).abs() < 1e-12
        );
    }

    #[test]
    fn mit_packing_matches_hand_computed_bytes() {
        let m = MitProtocol::new(1, 1, 0, MitRanges::default()).unwrap();
        // Mid-range everything: p = 0 -> 32768 (0x8000 after rounding 32767.5), v = 0 -> 2048,
        // kp = 250 -> 2048, kd = 2.5 -> 2048, t = 0 -> 2048.
        let e = m
            .encode_command(&JointCommand {
                position_rad: 0.0,
                velocity_rad_s: 0.0,
                kp: 250.0,
                kd: 2.5,
                torque_nm: 0.0,
            })
            .unwrap();
        assert_eq!(
            e.frame.data(),
            &[0x80, 0x00, 0x80, 0x08, 0x00, 0x80, 0x08, 0x00]
        );
        assert!(!e.clamped);
        // Full scale: all ones; beyond full scale: clamped flag.
        let e = m
            .encode_command(&JointCommand {
                position_rad: 12.5,
                velocity_rad_s: 65.0,
                kp: 500.0,
                kd: 5.0,
                torque_nm: 99.0,
            })
            .unwrap();
        assert_eq!(e.frame.data(), &[0xFF; 8]);
        assert!(e.clamped);
        assert_eq!(
            m.encode_command(&JointCommand {
                kd: f64::NAN,
                ..Default::default()
            }),
            Err(ProtocolError::NonFinite("kd"))
        );
    }

    #[test]
    fn mit_reply_round_trip_within_one_lsb() {
        let m = MitProtocol::new(3, 3, 0, MitRanges::default()).unwrap();
        let fb = JointFeedback {
            position_rad: 1.234,
            velocity_rad_s: Some(-7.5),
            torque_nm: 3.3,
            status: None,
        };
        let f = m.encode_reply(&fb);
        assert_eq!(f.data()[0], 3);
        let back = m.decode_feedback(&f).unwrap();
        assert!((back.position_rad - 1.234).abs() <= 25.0 / 65535.0 / 2.0 + 1e-12);
        assert!((back.velocity_rad_s.unwrap() + 7.5).abs() <= 130.0 / 4095.0 / 2.0 + 1e-12);
        assert!((back.torque_nm - 3.3).abs() <= 36.0 / 4095.0 / 2.0 + 1e-12);
        let other = MitProtocol::new(4, 4, 0, MitRanges::default()).unwrap();
        assert_eq!(
            other.decode_feedback(&f),
            Err(ProtocolError::WrongMotor {
                expected: 4,
                got: 3
            })
        );
        let bad = MitRanges {
            p_min: 1.0,
            p_max: 1.0,
            ..Default::default()
        };
        assert!(MitProtocol::new(1, 1, 0, bad).is_err());
        // Built by hand, bypassing the check: still no panic.
        let by_hand = MitProtocol {
            ranges: MitRanges {
                t_min: 5.0,
                t_max: -5.0,
                ..Default::default()
            },
            ..m
        };
        assert!(by_hand.encode_command(&JointCommand::default()).is_ok());
    }
}
