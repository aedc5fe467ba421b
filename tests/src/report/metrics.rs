//! The run metrics and where each comes from.
//!
//! - Tracking error: `HIL_KVS_REFERENCE.pose_error`, the controller's end-effector (wrist point)
//!   pose error to its estimated target, position [m] then rotation vector [rad], taken as
//!   target minus wrist point. This is what KVS drives to zero.
//! - VSDC residual: `HIL_TARGET_ESTIMATE.position` minus `HIL_TARGET_TRUTH.position` at the
//!   truth sample nearest in `utime` (simulation only; both stamp the same clock there).
//!   Only samples whose `HIL_TARGET_ESTIMATE` (same `seq`) is valid count: before the first
//!   camera frame the controller has no target and publishes a zero error.
//! - Torque excess: the RDC demand before the clamp to the motor limits,
//!   `HIL_KVS_REFERENCE.tau_demand`, while armed. Logs from before that field have only the
//!   clamped `HIL_JOINT_COMMAND.tau_motor`, which cannot exceed the limits; the summary says
//!   when that fallback was used. `HIL_JOINT_STATUS.tau_measured` is reported beside it.
//! - Controller cycles: the period between consecutive `HIL_JOINT_COMMAND.utime` (one command
//!   per cycle), overruns and QP figures from the last and all `HIL_CONTROLLER_STATUS`.
//! - Bus load and bridge overruns: `HIL_BRIDGE_STATUS` (hil topology only).

use std::collections::{BTreeMap, BTreeSet};

use lcmtypes::hil::{ControllerStatus, JointCommand, KvsReference};
use serde::{Deserialize, Serialize};

use super::log::{ChannelCounts, RunLog};

/// Parameters of the metric definitions.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MetricParams {
    /// Motor torque limit per joint [Nm]; empty means unknown (no torque excess computed).
    pub torque_limits: Vec<f64>,
    /// Converged once the position error stays below this for the rest of the run [m].
    pub convergence_threshold_m: f64,
    /// The approach angle is read where the position error first falls below this [m].
    pub approach_radius_m: f64,
}

impl Default for MetricParams {
    fn default() -> Self {
        Self {
            torque_limits: Vec::new(),
            convergence_threshold_m: 0.01,
            approach_radius_m: 0.1,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrackingMetrics {
    /// Start of the convergence clock: the first ARM command, else the first reference [s].
    pub start_s: f64,
    /// Position error norm of the first tracked reference at or after `start_s` [m].
    pub initial_position_error_m: f64,
    /// Time from `start_s` until the error stays below the threshold; `None`: never did.
    pub convergence_time_s: Option<f64>,
    /// Samples the steady-state figures cover: from convergence to the end, or the last
    /// quarter of the run when it did not converge [s]. The run ends at the first DISARM
    /// (then the log's end): the wind-down after it is not tracking.
    pub steady_window_s: [f64; 2],
    /// `None` when no reference falls in the window.
    pub steady_rms_position_m: Option<f64>,
    pub steady_max_position_m: Option<f64>,
    pub steady_rms_orientation_rad: Option<f64>,
    /// Angle between the position error and the x axis where it first falls below
    /// `approach_radius_m` (0 deg: approaching along x, Fig 7) [deg].
    pub approach_angle_deg: Option<f64>,
    /// RMS of the VSDC estimate minus the truth over the steady window [m].
    pub vsdc_residual_rms_m: Option<f64>,
}

/// Which torque the excess over the limits is computed from.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TorqueSource {
    /// `HIL_KVS_REFERENCE.tau_demand`: the RDC torque before the clamp.
    KvsDemand,
    /// `HIL_JOINT_COMMAND.tau_motor`: the clamped command (logs without `tau_demand`), which
    /// never exceeds limits the controller clamps to. The default: what a `summary.json`
    /// written before the source was recorded used.
    #[default]
    JointCommand,
}

impl TorqueSource {
    /// What the summary says about the source.
    pub fn describe(self) -> &'static str {
        match self {
            TorqueSource::KvsDemand => {
                "`HIL_KVS_REFERENCE.tau_demand` (RDC demand before the clamp, while armed)"
            }
            TorqueSource::JointCommand => {
                "`HIL_JOINT_COMMAND.tau_motor` (FALLBACK: this log has no `tau_demand`, so the \
                 clamped command is used and an excess clamped away does not show)"
            }
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TorqueMetrics {
    /// (`#[serde(default)]` here and below: older `summary.json` files still load.)
    #[serde(default)]
    pub source: TorqueSource,
    pub limits_nm: Vec<f64>,
    /// Worst (|tau| - limit) / limit over all steps and joints, 0 when never over [%].
    pub worst_excess_percent: f64,
    /// Joint (0-based) and time [s] of the worst excess.
    pub worst_joint: Option<usize>,
    pub worst_time_s: Option<f64>,
    /// Steps (samples of the source) where any joint was over its limit, and all steps.
    pub commands_over_limit: u64,
    pub commands: u64,
    /// Peak |tau| / limit per joint.
    pub peak_ratio: Vec<f64>,
    /// Worst excess per joint [%].
    #[serde(default)]
    pub worst_excess_percent_per_joint: Vec<f64>,
    /// Fraction of the steps where the joint was over its limit, per joint [0, 1].
    #[serde(default)]
    pub over_fraction_per_joint: Vec<f64>,
    /// Worst excess of the measured torque (`HIL_JOINT_STATUS.tau_measured`) [%].
    pub measured_worst_excess_percent: Option<f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ControllerMetrics {
    /// Period between consecutive joint commands [µs].
    pub period_p50_us: Option<f64>,
    pub period_p99_us: Option<f64>,
    pub period_max_us: Option<f64>,
    /// Overruns since start, from the last controller status.
    pub total_overruns: i64,
    /// Cycles counted by the status windows, and the overruns among them.
    pub window_cycles: i64,
    pub window_overruns: i64,
    /// Worst compute time of one cycle over all windows [µs].
    pub compute_time_max_us: Option<f64>,
    /// Cycles where the QP failed and the fallback law ran, from the last status.
    pub qp_fallbacks: i64,
    /// Distribution of the last-solve time over the status messages that report a solve [µs].
    pub qp_solve_p50_us: Option<f64>,
    pub qp_solve_p99_us: Option<f64>,
    /// Largest `qp_solve_time_max_us` of any window [µs].
    pub qp_solve_max_us: Option<f64>,
    /// Status messages by QP outcome.
    pub qp_status_counts: BTreeMap<String, u64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BusMetrics {
    pub name: String,
    pub load_mean: f64,
    pub load_max: f64,
    /// From the last bridge status.
    pub error_frames: i64,
    pub tx_dropped: i64,
    /// Worst ISO 11898 state seen (0 error active .. 3 bus off).
    pub worst_state: i8,
}

/// Everything the summary reports about one run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    pub log: Option<String>,
    pub duration_s: f64,
    pub params: MetricParams,
    pub channels: BTreeMap<String, ChannelCounts>,
    pub unknown_channel_events: u64,
    /// Sum over channels of messages missing from the seq sequences.
    pub dropped_messages: u64,
    pub undecodable_messages: u64,
    pub tracking: Option<TrackingMetrics>,
    pub torque: Option<TorqueMetrics>,
    pub controller: Option<ControllerMetrics>,
    pub bridge_overruns: Option<i64>,
    pub buses: Vec<BusMetrics>,
    /// What the recorder lost at its own socket (from the bench's outcome; `None` for a log
    /// reported on its own).
    #[serde(default)]
    pub recorder: Option<RecorderCounts>,
    /// A hil run's timing against its guest's floor.
    #[serde(default)]
    pub timing: Option<super::timing::Timing>,
}

/// What the bench's recorder lost, counted at its socket.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct RecorderCounts {
    /// Messages written to the log.
    pub messages: u64,
    /// Datagrams the kernel dropped because the recorder's socket buffer was full.
    pub overflow: u64,
    /// Fragments of messages too large for one datagram (not reassembled, not recorded).
    pub fragments: u64,
    /// Datagrams on the group that were not LCM messages.
    pub not_lcm: u64,
}

impl RecorderCounts {
    /// Messages that were sent but are not in the log.
    pub fn dropped(&self) -> u64 {
        self.overflow + self.fragments
    }
}

/// Nearest-rank percentile of unsorted samples; `None` when empty.
pub fn percentile(samples: &[f64], p: f64) -> Option<f64> {
    let mut v: Vec<f64> = samples.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let rank = ((p / 100.0) * v.len() as f64).ceil() as usize;
    Some(v[rank.clamp(1, v.len()) - 1])
}

fn norm3(v: &[f64]) -> f64 {
    v.iter().take(3).map(|x| x * x).sum::<f64>().sqrt()
}

fn rms(v: impl Iterator<Item = f64>) -> Option<f64> {
    let (mut s, mut n) = (0.0, 0usize);
    for x in v {
        s += x * x;
        n += 1;
    }
    (n > 0).then(|| (s / n as f64).sqrt())
}

/// The references published with a valid target estimate (same `seq`), all of them when the
/// log has no estimates, and with a finite pose error.
pub fn tracked_references(log: &RunLog) -> Vec<&(f64, KvsReference)> {
    let valid: BTreeSet<i64> = log
        .estimate
        .iter()
        .filter(|(_, e)| e.valid)
        .map(|(_, e)| e.seq)
        .collect();
    let no_estimates = log.estimate.is_empty();
    log.reference
        .iter()
        .filter(|(_, r)| no_estimates || valid.contains(&r.seq))
        .filter(|(_, r)| r.pose_error.iter().all(|x| x.is_finite()))
        .collect()
}

/// Position error norm and rotation-vector norm per tracked reference, (t, |e_p|, |e_r|).
pub fn tracking_error(log: &RunLog) -> Vec<(f64, f64, f64)> {
    tracked_references(log)
        .into_iter()
        .map(|(t, r)| (*t, norm3(&r.pose_error[..3]), norm3(&r.pose_error[3..])))
        .collect()
}

fn tracking(log: &RunLog, p: &MetricParams) -> Option<TrackingMetrics> {
    let err = tracking_error(log);
    let first = err.first()?;
    let start_s = log.armed_at().unwrap_or(first.0);
    // Up to (not including) the DISARM, else to the last event.
    let disarm = log.disarmed_at();
    let end = disarm.unwrap_or(log.t_end);
    let in_run = |t: f64| t >= start_s && disarm.map_or(t <= end, |d| t < d);
    let after: Vec<_> = err.iter().filter(|e| in_run(e.0)).copied().collect();
    let initial = after.first().map_or(first.1, |e| e.1);
    // The last sample at or above the threshold; converged right after it.
    let convergence_time_s = match after.iter().rposition(|e| e.1 >= p.convergence_threshold_m) {
        None => after.first().map(|e| e.0 - start_s),
        Some(i) if i + 1 < after.len() => Some(after[i + 1].0 - start_s),
        Some(_) => None,
    };
    let steady_window_s = match convergence_time_s {
        Some(c) => [start_s + c, end],
        None => [start_s + 0.75 * (end - start_s), end],
    };
    let in_window = |t: f64| t >= steady_window_s[0] && t <= steady_window_s[1];
    let steady: Vec<_> = after.iter().filter(|e| in_window(e.0)).collect();
    let steady_rms_position_m = rms(steady.iter().map(|e| e.1));
    let steady_rms_orientation_rad = rms(steady.iter().map(|e| e.2));
    let steady_max_position_m = steady.iter().map(|e| e.1).reduce(f64::max);
    let approach_angle_deg = tracked_references(log)
        .into_iter()
        .filter(|(t, _)| in_run(*t))
        .find(|(_, r)| norm3(&r.pose_error[..3]) < p.approach_radius_m)
        .and_then(|(_, r)| {
            let n = norm3(&r.pose_error[..3]);
            (n > 0.0).then(|| {
                (r.pose_error[0].abs() / n)
                    .clamp(0.0, 1.0)
                    .acos()
                    .to_degrees()
            })
        });
    Some(TrackingMetrics {
        start_s,
        initial_position_error_m: initial,
        convergence_time_s,
        steady_window_s,
        steady_rms_position_m,
        steady_max_position_m,
        steady_rms_orientation_rad,
        approach_angle_deg,
        vsdc_residual_rms_m: vsdc_residual(log, steady_window_s),
    })
}

/// Estimate minus truth, matched by `utime` to the nearest truth sample within 1 ms.
pub fn vsdc_residual_series(log: &RunLog) -> Vec<(f64, f64)> {
    let truth = &log.truth;
    if truth.is_empty() {
        return Vec::new();
    }
    let mut out = Vec::new();
    for (t, e) in log.estimate.iter().filter(|(_, e)| e.valid) {
        let i = truth.partition_point(|(_, tr)| tr.utime < e.utime);
        let best = [i.checked_sub(1), (i < truth.len()).then_some(i)]
            .into_iter()
            .flatten()
            .min_by_key(|&k| (truth[k].1.utime - e.utime).abs());
        if let Some(k) = best.filter(|&k| (truth[k].1.utime - e.utime).abs() <= 1000) {
            let d: Vec<f64> = (0..3)
                .map(|a| e.position[a] - truth[k].1.position[a])
                .collect();
            out.push((*t, norm3(&d)));
        }
    }
    out
}

fn vsdc_residual(log: &RunLog, window: [f64; 2]) -> Option<f64> {
    rms(vsdc_residual_series(log)
        .into_iter()
        .filter(|(t, _)| *t >= window[0] && *t <= window[1])
        .map(|(_, d)| d))
}

fn excess(tau: f64, limit: f64) -> f64 {
    if limit > 0.0 && limit.is_finite() {
        ((tau.abs() - limit) / limit * 100.0).max(0.0)
    } else {
        0.0
    }
}

/// The torque samples the excess is computed from, (t, tau per joint), and their source.
pub fn torque_samples(log: &RunLog) -> (TorqueSource, Vec<(f64, &[f64])>) {
    let armed = log.armed_at();
    let disarmed = log.disarmed_at();
    let in_armed = |t: f64| armed.is_none_or(|a| t >= a) && disarmed.is_none_or(|d| t < d);
    let demand: Vec<(f64, &[f64])> = log
        .reference
        .iter()
        .filter(|(t, r)| {
            in_armed(*t) && !r.tau_demand.is_empty() && r.tau_demand.iter().all(|x| x.is_finite())
        })
        .map(|(t, r)| (*t, r.tau_demand.as_slice()))
        .collect();
    if !demand.is_empty() {
        return (TorqueSource::KvsDemand, demand);
    }
    let cmd = log
        .commands
        .iter()
        .filter(|(_, c)| c.mode == JointCommand::TORQUE)
        .map(|(t, c)| (*t, c.tau_motor.as_slice()))
        .collect();
    (TorqueSource::JointCommand, cmd)
}

fn torque(log: &RunLog, p: &MetricParams) -> Option<TorqueMetrics> {
    let (source, samples) = torque_samples(log);
    if p.torque_limits.is_empty() || samples.is_empty() {
        return None;
    }
    let lim = &p.torque_limits;
    let n = lim.len();
    let mut m = TorqueMetrics {
        source,
        limits_nm: lim.clone(),
        worst_excess_percent: 0.0,
        worst_joint: None,
        worst_time_s: None,
        commands_over_limit: 0,
        commands: 0,
        peak_ratio: vec![0.0; n],
        worst_excess_percent_per_joint: vec![0.0; n],
        over_fraction_per_joint: vec![0.0; n],
        measured_worst_excess_percent: None,
    };
    let mut over_steps = vec![0u64; n];
    for (t, tau) in &samples {
        m.commands += 1;
        let mut over = false;
        for (j, (&tau, &l)) in tau.iter().zip(lim).enumerate() {
            m.peak_ratio[j] = m.peak_ratio[j].max(tau.abs() / l);
            let x = excess(tau, l);
            if x > 0.0 {
                over = true;
                over_steps[j] += 1;
            }
            m.worst_excess_percent_per_joint[j] = m.worst_excess_percent_per_joint[j].max(x);
            if x > m.worst_excess_percent {
                m.worst_excess_percent = x;
                m.worst_joint = Some(j);
                m.worst_time_s = Some(*t);
            }
        }
        m.commands_over_limit += u64::from(over);
    }
    for (f, k) in m.over_fraction_per_joint.iter_mut().zip(&over_steps) {
        *f = *k as f64 / m.commands as f64;
    }
    if !log.status.is_empty() {
        let worst = log
            .status
            .iter()
            .flat_map(|(_, s)| s.tau_measured.iter().zip(lim).map(|(&t, &l)| excess(t, l)))
            .fold(0.0, f64::max);
        m.measured_worst_excess_percent = Some(worst);
    }
    Some(m)
}

fn qp_status_name(s: i8) -> String {
    match s {
        ControllerStatus::QP_NOT_RUN => "not_run".into(),
        ControllerStatus::QP_SOLVED => "solved".into(),
        ControllerStatus::QP_MAX_ITERATIONS => "max_iterations".into(),
        ControllerStatus::QP_INFEASIBLE => "infeasible".into(),
        ControllerStatus::QP_NUMERICAL_ERROR => "numerical_error".into(),
        other => format!("unknown_{other}"),
    }
}

/// Period between consecutive commands [µs], skipping non-increasing `utime`s.
pub fn command_periods_us(log: &RunLog) -> Vec<f64> {
    log.commands
        .windows(2)
        .map(|w| (w[1].1.utime - w[0].1.utime) as f64)
        .filter(|d| *d > 0.0)
        .collect()
}

fn controller(log: &RunLog) -> Option<ControllerMetrics> {
    if log.controller.is_empty() && log.commands.len() < 2 {
        return None;
    }
    let periods = command_periods_us(log);
    let st = &log.controller;
    let last = st.last().map(|(_, s)| s);
    let solves: Vec<f64> = st
        .iter()
        .filter(|(_, s)| s.qp_status != ControllerStatus::QP_NOT_RUN)
        .map(|(_, s)| s.qp_solve_time_us)
        .collect();
    let mut qp_status_counts = BTreeMap::new();
    for (_, s) in st {
        *qp_status_counts
            .entry(qp_status_name(s.qp_status))
            .or_insert(0) += 1;
    }
    Some(ControllerMetrics {
        period_p50_us: percentile(&periods, 50.0),
        period_p99_us: percentile(&periods, 99.0),
        period_max_us: percentile(&periods, 100.0),
        total_overruns: last.map_or(0, |s| s.total_overruns),
        window_cycles: st.iter().map(|(_, s)| s.window_cycles).sum(),
        window_overruns: st.iter().map(|(_, s)| s.window_overruns).sum(),
        compute_time_max_us: st
            .iter()
            .map(|(_, s)| s.compute_time_max_us)
            .filter(|x| x.is_finite())
            .reduce(f64::max),
        qp_fallbacks: last.map_or(0, |s| s.qp_fallbacks),
        qp_solve_p50_us: percentile(&solves, 50.0),
        qp_solve_p99_us: percentile(&solves, 99.0),
        qp_solve_max_us: (!solves.is_empty())
            .then(|| {
                st.iter()
                    .filter(|(_, s)| s.qp_status != ControllerStatus::QP_NOT_RUN)
                    .map(|(_, s)| s.qp_solve_time_max_us.max(s.qp_solve_time_us))
                    .filter(|x| x.is_finite())
                    .reduce(f64::max)
            })
            .flatten(),
        qp_status_counts,
    })
}

fn buses(log: &RunLog) -> Vec<BusMetrics> {
    let mut out: Vec<BusMetrics> = Vec::new();
    let mut sums: Vec<(f64, u64)> = Vec::new();
    for (_, b) in &log.bridge {
        for bus in &b.buses {
            let i = match out.iter().position(|m| m.name == bus.name) {
                Some(i) => i,
                None => {
                    out.push(BusMetrics {
                        name: bus.name.clone(),
                        load_mean: 0.0,
                        load_max: 0.0,
                        error_frames: 0,
                        tx_dropped: 0,
                        worst_state: 0,
                    });
                    sums.push((0.0, 0));
                    out.len() - 1
                }
            };
            let m = &mut out[i];
            if bus.load.is_finite() {
                sums[i].0 += bus.load;
                sums[i].1 += 1;
                m.load_max = m.load_max.max(bus.load);
            }
            m.error_frames = bus.error_frames;
            m.tx_dropped = bus.tx_dropped;
            m.worst_state = m.worst_state.max(bus.state);
        }
    }
    for (m, (s, n)) in out.iter_mut().zip(sums) {
        m.load_mean = if n > 0 { s / n as f64 } else { 0.0 };
    }
    out
}

/// Computes every metric of a decoded run.
pub fn compute(log: &RunLog, params: &MetricParams) -> Metrics {
    Metrics {
        log: log.path.as_ref().map(|p| p.display().to_string()),
        duration_s: log.t_end,
        params: params.clone(),
        channels: log.channels.clone(),
        unknown_channel_events: log.unknown_channels.values().sum(),
        dropped_messages: log.channels.values().map(|c| c.dropped).sum(),
        recorder: None,
        timing: None,
        undecodable_messages: log.channels.values().map(|c| c.undecodable).sum(),
        tracking: tracking(log, params),
        torque: torque(log, params),
        controller: controller(log),
        bridge_overruns: log.bridge.last().map(|(_, b)| b.overruns),
        buses: buses(log),
    }
}
