//! Decoding a run's LCM log into per-channel time series.
//!
//! Time base: every sample is stamped with the log's receive time (the lcm-logger event
//! timestamp), in seconds from the first event. It is the one clock all processes share
//! whatever each of them uses for `utime`, so series from different channels line up.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};

use lcm::log::{LogEvent, LogReader};
use lcmtypes::Message;
use lcmtypes::channels;
use lcmtypes::hil::{
    BridgeStatus, CameraMeasurement, ControllerStatus, JointCommand, JointStatus, KvsReference,
    OperatorCommand, TargetEstimate, TargetTruth,
};
use serde::{Deserialize, Serialize};

use super::ReportError;

/// Message counts of one channel.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ChannelCounts {
    /// Events in the log.
    pub events: u64,
    /// Events whose payload did not decode as the channel's type.
    pub undecodable: u64,
    /// Messages missing from the `seq` sequence (sum of the gaps between consecutive seqs).
    pub dropped: u64,
    /// Messages whose `seq` did not increase (duplicates, reordering, a restarted publisher).
    pub out_of_order: u64,
    /// Mean rate over the channel's first to last event [Hz].
    pub rate_hz: f64,
    /// Events decoded from an older layout of the channel's type (see [`upgrade_legacy`]).
    #[serde(default)]
    pub legacy: u64,
}

/// What counting a channel needs to remember between events.
#[derive(Debug, Clone, Copy, Default)]
struct SeqState {
    first_t: f64,
    last_t: f64,
    last_seq: Option<i64>,
}

fn note(c: &mut ChannelCounts, s: &mut SeqState, t: f64, seq: Option<i64>) {
    if c.events == 0 {
        s.first_t = t;
    }
    c.events += 1;
    s.last_t = t;
    if let Some(seq) = seq {
        if let Some(prev) = s.last_seq {
            if seq > prev {
                c.dropped += seq.abs_diff(prev) - 1;
            } else {
                c.out_of_order += 1;
            }
        }
        s.last_seq = Some(seq);
    }
}

/// Fingerprint of `hil.kvs_reference` before `tau_demand[num_joints]` was added after `qdd_d`.
const KVS_REFERENCE_V1: u64 = 0x328e9dc8_9630589a;
/// Fingerprint of `hil.controller_status` before `compute_time_p50_us` and `_p99_us` were added
/// after `compute_time_max_us`.
const CONTROLLER_STATUS_V1: u64 = 0xff341065_7da0a702;

/// Re-encodes a payload of an older layout of `M` (logs recorded before a field was added) in
/// the current layout, the added fields filled in: an empty `tau_demand` is impossible on the
/// wire (it is sized by `num_joints`), so it is NaN, which the torque metric reads as "absent";
/// the added controller-status percentiles are NaN too. `None` when `data` is not such a payload.
pub fn upgrade_legacy<M: Message>(data: &[u8]) -> Option<Vec<u8>> {
    let hash = u64::from_be_bytes(data.get(..8)?.try_into().ok()?);
    // Byte offset where the added fields go, and how many bytes they take.
    let (at, len) = match (M::NAME, hash) {
        ("hil.kvs_reference", KVS_REFERENCE_V1) => {
            // hash, utime, seq, num_joints, then q_d, qd_d, qdd_d [num_joints].
            let n = i32::from_be_bytes(data.get(24..28)?.try_into().ok()?);
            let n = usize::try_from(n).ok().filter(|n| *n <= 4096)?;
            (28 + 3 * 8 * n, 8 * n)
        }
        // hash, utime, seq, mode (i8), session_id, 3 x i64, 5 x f64.
        ("hil.controller_status", CONTROLLER_STATUS_V1) => (8 + 8 + 8 + 1 + 8 + 24 + 40, 16),
        _ => return None,
    };
    if data.len() < at {
        return None;
    }
    let mut v = Vec::with_capacity(data.len() + len);
    v.extend_from_slice(&M::FINGERPRINT.to_be_bytes());
    v.extend_from_slice(&data[8..at]);
    for _ in 0..len / 8 {
        v.extend_from_slice(&f64::NAN.to_be_bytes());
    }
    v.extend_from_slice(&data[at..]);
    Some(v)
}

/// Every message of a run, decoded, each with its receive time [s from the first event].
#[derive(Debug, Clone, Default)]
pub struct RunLog {
    /// The log file, when read from one.
    pub path: Option<PathBuf>,
    /// Receive time of the first event [µs since the Unix epoch].
    pub t0_us: i64,
    /// Receive time of the last event [s].
    pub t_end: f64,
    /// Counts per known channel (every channel of `lcmtypes::channels::ALL` that appeared).
    pub channels: BTreeMap<String, ChannelCounts>,
    /// Events on channels the project does not define, by channel.
    pub unknown_channels: BTreeMap<String, u64>,
    pub commands: Vec<(f64, JointCommand)>,
    pub status: Vec<(f64, JointStatus)>,
    pub camera: Vec<(f64, CameraMeasurement)>,
    pub estimate: Vec<(f64, TargetEstimate)>,
    pub reference: Vec<(f64, KvsReference)>,
    pub controller: Vec<(f64, ControllerStatus)>,
    pub bridge: Vec<(f64, BridgeStatus)>,
    pub truth: Vec<(f64, TargetTruth)>,
    pub operator: Vec<(f64, OperatorCommand)>,
    seq_state: BTreeMap<String, SeqState>,
}

impl RunLog {
    /// Reads and decodes a whole log file; errors name the file and byte offset.
    pub fn open(path: &Path) -> Result<Self, ReportError> {
        let reader = LogReader::open(path)?;
        let mut log = Self::read(reader)?;
        log.path = Some(path.to_owned());
        Ok(log)
    }

    /// Reads and decodes every event of `reader`. A payload that does not decode is counted
    /// against its channel, not an error: a report of a damaged run is still a report.
    pub fn read<R: Read>(mut reader: LogReader<R>) -> Result<Self, ReportError> {
        let mut log = RunLog::default();
        let mut ev = LogEvent::default();
        let mut first = true;
        while reader.read_event_into(&mut ev)? {
            if first {
                log.t0_us = ev.timestamp;
                first = false;
            }
            let t = (ev.timestamp - log.t0_us) as f64 * 1e-6;
            log.t_end = log.t_end.max(t);
            log.add(t, &ev);
        }
        for (name, c) in log.channels.iter_mut() {
            let st = log.seq_state.get(name).copied().unwrap_or_default();
            let span = st.last_t - st.first_t;
            c.rate_hz = if c.events > 1 && span > 0.0 {
                (c.events - 1) as f64 / span
            } else {
                0.0
            };
        }
        Ok(log)
    }

    fn add(&mut self, t: f64, ev: &LogEvent) {
        fn push<M: Message>(
            (counts, state): (&mut ChannelCounts, &mut SeqState),
            out: &mut Vec<(f64, M)>,
            t: f64,
            data: &[u8],
            seq: fn(&M) -> i64,
        ) {
            let legacy = || upgrade_legacy::<M>(data).and_then(|d| M::decode(&d).ok());
            match M::decode(data)
                .map(|m| (m, false))
                .or_else(|e| legacy().map(|m| (m, true)).ok_or(e))
            {
                Ok((m, old)) => {
                    note(counts, state, t, Some(seq(&m)));
                    counts.legacy += u64::from(old);
                    out.push((t, m));
                }
                Err(_) => {
                    note(counts, state, t, None);
                    counts.undecodable += 1;
                }
            }
        }
        let name = ev.channel.as_str();
        if !channels::ALL.iter().any(|(c, _)| *c == name) {
            *self.unknown_channels.entry(ev.channel.clone()).or_default() += 1;
            return;
        }
        let counts = (
            self.channels.entry(ev.channel.clone()).or_default(),
            self.seq_state.entry(ev.channel.clone()).or_default(),
        );
        let d = &ev.data;
        match name {
            channels::HIL_JOINT_COMMAND => push(counts, &mut self.commands, t, d, |m| m.seq),
            channels::HIL_JOINT_STATUS => push(counts, &mut self.status, t, d, |m| m.seq),
            channels::HIL_CAMERA => push(counts, &mut self.camera, t, d, |m| m.seq),
            channels::HIL_TARGET_ESTIMATE => push(counts, &mut self.estimate, t, d, |m| m.seq),
            channels::HIL_KVS_REFERENCE => push(counts, &mut self.reference, t, d, |m| m.seq),
            channels::HIL_CONTROLLER_STATUS => push(counts, &mut self.controller, t, d, |m| m.seq),
            channels::HIL_BRIDGE_STATUS => push(counts, &mut self.bridge, t, d, |m| m.seq),
            channels::HIL_TARGET_TRUTH => push(counts, &mut self.truth, t, d, |m| m.seq),
            channels::HIL_OPERATOR => push(counts, &mut self.operator, t, d, |m| m.seq),
            // Every channel of `channels::ALL` has an arm above.
            _ => {}
        }
    }

    /// Time of the first ARM operator command, if any [s].
    pub fn armed_at(&self) -> Option<f64> {
        self.operator
            .iter()
            .find(|(_, m)| m.command == OperatorCommand::ARM)
            .map(|(t, _)| *t)
    }

    /// Time of the first DISARM at or after the first ARM (or anywhere without an ARM) [s].
    /// After it the plant is braked or falls, which is not tracking.
    pub fn disarmed_at(&self) -> Option<f64> {
        let armed = self.armed_at();
        self.operator
            .iter()
            .find(|(t, m)| m.command == OperatorCommand::DISARM && armed.is_none_or(|a| *t >= a))
            .map(|(t, _)| *t)
    }
}
