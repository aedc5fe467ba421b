//! Shared test helpers: hand-written message types and the checks every written log must
//! pass. (The network-namespace re-exec and the tool check are `netns_reexec`'s.)
#![allow(dead_code)]

use lcmtypes::{DecodeError, EncodeError, Message};
use std::sync::{Arc, Mutex};

/// A small hand-encoded message (`int64 utime; int32 n; double values[n];`), standing in for
/// generated types so the binding is tested independently of the generator.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Sample {
    pub utime: i64,
    pub n: i32,
    pub values: Vec<f64>,
}

impl Message for Sample {
    const NAME: &'static str = "test.sample";
    const FINGERPRINT: u64 = 0x1234_5678_9abc_def0;

    fn encoded_len(&self) -> usize {
        8 + 8 + 4 + 8 * self.values.len()
    }

    fn encode(&self, buf: &mut [u8]) -> Result<usize, EncodeError> {
        if self.n as usize != self.values.len() || self.n < 0 {
            return Err(EncodeError::LengthMismatch {
                field: "values",
                declared: self.n.into(),
                actual: self.values.len(),
            });
        }
        let len = self.encoded_len();
        if buf.len() < len {
            return Err(EncodeError::BufferTooSmall {
                needed: len,
                available: buf.len(),
            });
        }
        buf[0..8].copy_from_slice(&Self::FINGERPRINT.to_be_bytes());
        buf[8..16].copy_from_slice(&self.utime.to_be_bytes());
        buf[16..20].copy_from_slice(&self.n.to_be_bytes());
        for (i, v) in self.values.iter().enumerate() {
            buf[20 + 8 * i..28 + 8 * i].copy_from_slice(&v.to_be_bytes());
        }
        Ok(len)
    }

    fn decode(buf: &[u8]) -> Result<Self, DecodeError> {
        let mut s = Sample::default();
        s.decode_into(buf)?;
        Ok(s)
    }

    fn decode_into(&mut self, buf: &[u8]) -> Result<(), DecodeError> {
        let take = |at: usize, n: usize, field| {
            buf.get(at..at + n).ok_or(DecodeError::Truncated { field })
        };
        let fp = u64::from_be_bytes(take(0, 8, "fingerprint")?.try_into().unwrap());
        if fp != Self::FINGERPRINT {
            return Err(DecodeError::WrongFingerprint {
                expected: Self::FINGERPRINT,
                found: fp,
            });
        }
        self.utime = i64::from_be_bytes(take(8, 8, "utime")?.try_into().unwrap());
        self.n = i32::from_be_bytes(take(16, 4, "n")?.try_into().unwrap());
        if self.n < 0 || 20 + 8 * self.n as usize > buf.len() {
            return Err(DecodeError::InvalidLength {
                field: "n",
                value: self.n.into(),
            });
        }
        self.values.clear();
        for i in 0..self.n as usize {
            self.values.push(f64::from_be_bytes(
                take(20 + 8 * i, 8, "values")?.try_into().unwrap(),
            ));
        }
        let end = 20 + 8 * self.n as usize;
        if buf.len() > end {
            return Err(DecodeError::TrailingBytes {
                count: buf.len() - end,
            });
        }
        Ok(())
    }
}

impl Sample {
    pub fn new(utime: i64, values: &[f64]) -> Self {
        Sample {
            utime,
            n: values.len() as i32,
            values: values.to_vec(),
        }
    }
}

/// Subscribes `pattern` as [`Sample`] and records the `utime` of every delivered message, in
/// order of delivery.
pub fn record_utimes(
    lcm: &mut lcm::Lcm,
    pattern: &str,
) -> (lcm::SubscriptionId, Arc<Mutex<Vec<i64>>>) {
    let got: Arc<Mutex<Vec<i64>>> = Arc::default();
    let g = got.clone();
    let id = lcm
        .subscribe::<Sample, _>(pattern, move |_, m| g.lock().unwrap().push(m.utime))
        .unwrap();
    (id, got)
}

/// A second type with another fingerprint: the "wrong-type publisher".
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Other {
    pub x: i64,
}

impl Message for Other {
    const NAME: &'static str = "test.other";
    const FINGERPRINT: u64 = 0x0bad_cafe_0000_0001;

    fn encoded_len(&self) -> usize {
        16
    }

    fn encode(&self, buf: &mut [u8]) -> Result<usize, EncodeError> {
        if buf.len() < 16 {
            return Err(EncodeError::BufferTooSmall {
                needed: 16,
                available: buf.len(),
            });
        }
        buf[0..8].copy_from_slice(&Self::FINGERPRINT.to_be_bytes());
        buf[8..16].copy_from_slice(&self.x.to_be_bytes());
        Ok(16)
    }

    fn decode(buf: &[u8]) -> Result<Self, DecodeError> {
        let mut o = Other::default();
        o.decode_into(buf)?;
        Ok(o)
    }

    fn decode_into(&mut self, buf: &[u8]) -> Result<(), DecodeError> {
        if buf.len() != 16 {
            return Err(DecodeError::Truncated { field: "x" });
        }
        let fp = u64::from_be_bytes(buf[0..8].try_into().unwrap());
        if fp != Self::FINGERPRINT {
            return Err(DecodeError::WrongFingerprint {
                expected: Self::FINGERPRINT,
                found: fp,
            });
        }
        self.x = i64::from_be_bytes(buf[8..16].try_into().unwrap());
        Ok(())
    }
}

/// A 6-joint `hil.joint_status` whose values all depend on `i` (so mix-ups show).
pub fn joint_status(i: i64) -> lcmtypes::hil::JointStatus {
    let f = i as f64;
    lcmtypes::hil::JointStatus {
        utime: 1_000 * i,
        seq: i,
        command_seq: i - 1,
        session_id: 77,
        num_joints: 6,
        q_motor: (0..6).map(|j| f * 0.01 + j as f64).collect(),
        qd_motor: (0..6).map(|j| -f * 0.5 - j as f64).collect(),
        tau_measured: (0..6).map(|j| f * 1e-3 * j as f64).collect(),
        tau_commanded: (0..6).map(|j| f + 0.125 * j as f64).collect(),
        drive_state: vec![lcmtypes::hil::JointStatus::ENABLED; 6],
        fault_code: (0..6).map(|j| (i as i32) * 10 + j).collect(),
    }
}

/// What lcm-logger and [`lcm::log::LogWriter`] promise of any log: event numbers count up
/// from 0 in steps of 1, and timestamps never go back.
pub fn assert_numbered_in_time_order(events: &[lcm::log::LogEvent]) {
    let numbers: Vec<i64> = events.iter().map(|e| e.event_number).collect();
    assert!(
        numbers.iter().enumerate().all(|(i, n)| *n == i as i64),
        "event numbers {numbers:?}"
    );
    assert!(
        events.windows(2).all(|w| w[0].timestamp <= w[1].timestamp),
        "timestamps go back: {:?}",
        events.iter().map(|e| e.timestamp).collect::<Vec<_>>()
    );
}
