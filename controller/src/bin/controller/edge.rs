//! LCM edge of the controller process: converts `lcmtypes::hil` messages to and from the
//! library's structs, decides armed / stale / running, and publishes. The library never sees
//! LCM; pacing (clock or lockstep) is `main`'s job, which passes the monotonic time in.
//!
//! No allocation per cycle: statuses and camera frames decode in place (from the own udpm
//! socket, [`lcm::udpm_rx`], or liblcm's `subscribe_into` for memq://) and are copied into
//! fixed-size structs on a bounded channel; outgoing messages are built once with
//! `num_joints`-element vectors and overwritten.
//!
//! The robot comes from `runtime.robot_dir`: a 6-joint model runs the library's 6-DOF
//! `Controller`, a 2-joint planar arm runs [`PlanarController`] (Fig 10). For the planar arm
//! `kvs_reference.pose_error` is the tip-to-beacon error in the arm's plane (z and rotation 0):
//! the beacon moves in a plane above the arm, which the tip can follow but never reach.

use anyhow::Context;
use crossbeam_channel::{Receiver, Sender};
use lcm::Lcm;
use lcm::udpm_rx::UdpmRx;
use lcmtypes::Message;
use lcmtypes::channels;
use lcmtypes::hil::{
    CameraMeasurement as CameraMsg, ControllerStatus, JointCommand, JointStatus,
    KvsReference as KvsMsg, TargetEstimate as EstimateMsg,
};
use nalgebra::{Quaternion, Rotation3, UnitQuaternion, Vector3};
use robot_model::{Coordinates, Data, FrameId, Model, forward_kinematics};

use controller::core::{Controller, ControllerInputs, ControllerOutputs};
use controller::kvs::optimal::OptimalKvsCounters;
use controller::vsdc::CameraMeasurement;

use crate::config::{BinConfig, CameraTime, GraspOrientation};
use crate::planar::{PlanarController, PlanarMeasurement};

/// Most joints of a supported robot (the 6-DOF arm); the planar arm uses the first two.
const N: usize = 6;
const INBOX: usize = 64;
/// Datagrams per `recvmmsg` of the own udpm socket: a cycle normally brings one status, the
/// node's own five publishes (multicast loop) and now and then a camera frame.
pub const RX_SLOTS: usize = 32;

/// One joint status, copied out of the LCM message.
#[derive(Clone, Copy, Debug, Default)]
pub struct RawStatus {
    pub utime: i64,
    pub seq: i64,
    pub session_id: i64,
    /// Every drive reports ENABLED.
    pub enabled: bool,
    /// The message had the model's joint count and finite values.
    pub well_formed: bool,
    pub q: [f64; N],
    pub qd: [f64; N],
}

#[derive(Clone, Copy, Debug)]
struct RawCamera {
    capture_utime: i64,
    /// The sensor's own publish minus capture time [us] (a difference: clock-independent).
    latency_us: i64,
    /// Monotonic time the frame was taken off the socket [us].
    arrived_mono_us: i64,
    valid: bool,
    position: [f64; 3],
    orientation: [f64; 4],
    position_sigma: f64,
    stereo: bool,
    psd: bool,
    image_point: [f64; 2],
}

/// The law the session runs, by the model's joint count.
enum Law {
    Arm(Box<Controller>),
    Planar(Box<PlanarController>),
}

/// Why the command of a cycle was zero torque.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Gate {
    Running,
    NoStatus,
    NotArmed,
    Stale,
    Malformed,
    Fault,
}

/// Counters printed at exit.
#[derive(Clone, Copy, Debug, Default)]
pub struct NodeCounters {
    pub cycles: u64,
    pub running: u64,
    pub not_armed: u64,
    pub stale: u64,
    pub malformed: u64,
    pub faults: u64,
    pub saturated_cycles: u64,
    pub camera_used: u64,
    pub inbox_overflow: u64,
    pub resent: u64,
    /// Camera frames the law cannot use (a PSD point for the 6-DOF law; a PSD point the
    /// planar law could not place).
    pub camera_dropped: u64,
    /// Own-socket input only: status or camera payloads that did not decode, and datagrams
    /// that were not whole LCM messages (bad magic, truncated, bad channel, fragments).
    pub undecodable: u64,
    pub not_lcm: u64,
    /// Own-socket input only: datagrams the kernel dropped while the socket buffer was full.
    pub rx_overflow: u64,
    /// Sessions whose law had to be built in their first armed cycle (no spare was ready:
    /// re-armed without an unarmed cycle in between).
    pub laws_built_armed: u64,
}

/// Runs `f` with this thread one SCHED_FIFO priority lower, when it runs SCHED_FIFO above 1;
/// threads `f` spawns inherit that priority. Restores the priority after.
fn below_own_priority<T>(f: impl FnOnce() -> T) -> T {
    let mut p = libc::sched_param { sched_priority: 0 };
    // SAFETY: queries and sets the calling thread's own scheduling with a valid param.
    let fifo = unsafe {
        libc::sched_getscheduler(0) == libc::SCHED_FIFO && libc::sched_getparam(0, &mut p) == 0
    };
    if !fifo || p.sched_priority <= 1 {
        return f();
    }
    let lower = libc::sched_param {
        sched_priority: p.sched_priority - 1,
    };
    // SAFETY: as above; lowering one's own priority is always permitted.
    unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &lower) };
    let r = f();
    // SAFETY: back to the priority this thread had a moment ago.
    if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &p) } != 0 {
        eprintln!(
            "controller: cannot restore SCHED_FIFO {} ({})",
            p.sched_priority,
            std::io::Error::last_os_error()
        );
    }
    r
}

/// Compute-time histogram, 1 us bins up to 5 ms (fixed size: no allocation).
pub struct Histogram {
    bins: Box<[u64; 5001]>,
    count: u64,
    max_us: f64,
}

impl Histogram {
    fn new() -> Self {
        Self {
            bins: Box::new([0; 5001]),
            count: 0,
            max_us: 0.0,
        }
    }
    fn add(&mut self, us: f64) {
        let b = (us.max(0.0) as usize).min(5000);
        self.bins[b] += 1;
        self.count += 1;
        self.max_us = self.max_us.max(us);
    }
    /// Upper edge of the bin holding quantile `p` [us].
    pub fn quantile(&self, p: f64) -> f64 {
        let target = ((self.count as f64) * p).ceil().max(1.0) as u64;
        let mut acc = 0;
        for (i, c) in self.bins.iter().enumerate() {
            acc += c;
            if acc >= target {
                return (i + 1) as f64;
            }
        }
        self.max_us
    }
    pub fn count(&self) -> u64 {
        self.count
    }
    pub fn max_us(&self) -> f64 {
        self.max_us
    }
    /// Empties it in place (5001 stores, once per status window; no allocation).
    fn clear(&mut self) {
        self.bins.fill(0);
        self.count = 0;
        self.max_us = 0.0;
    }
}

#[derive(Default)]
struct Window {
    cycles: i64,
    overruns: i64,
    period_sum: f64,
    period_min: f64,
    period_max: f64,
    compute_sum: f64,
    compute_max: f64,
    saturation: [i8; N],
}

/// Input through the own udpm socket: the decode targets and the inbox senders.
struct Direct {
    rx: UdpmRx,
    status: JointStatus,
    camera: CameraMsg,
    tx: Sender<RawStatus>,
    ctx: Sender<RawCamera>,
    otx: Sender<()>,
    undecodable: u64,
}

/// A joint status as the node keeps it (n joints of the model).
fn raw_status(m: &JointStatus, n: usize) -> RawStatus {
    let mut s = RawStatus {
        utime: m.utime,
        seq: m.seq,
        session_id: m.session_id,
        enabled: m.drive_state.iter().all(|&d| d == JointStatus::ENABLED),
        well_formed: m.q_motor.len() == n && m.qd_motor.len() == n,
        ..Default::default()
    };
    if s.well_formed {
        s.q[..n].copy_from_slice(&m.q_motor);
        s.qd[..n].copy_from_slice(&m.qd_motor);
        s.well_formed = s.q.iter().chain(s.qd.iter()).all(|v| v.is_finite());
    }
    s
}

fn raw_camera(m: &CameraMsg) -> RawCamera {
    RawCamera {
        capture_utime: m.capture_utime,
        latency_us: m.publish_utime - m.capture_utime,
        arrived_mono_us: 0,
        valid: m.valid,
        position: m.position,
        orientation: m.orientation,
        position_sigma: m.position_sigma,
        stereo: m.kind == CameraMsg::STEREO_POSE,
        psd: m.kind == CameraMsg::PSD_POINT,
        image_point: m.image_point,
    }
}

/// The controller process's LCM side.
pub struct ControllerNode {
    /// Own-socket input (udpm); `None`: liblcm subscriptions.
    direct: Option<Box<Direct>>,
    cfg: BinConfig,
    model: Model,
    /// Joints of the model (6 or 2), the length of every joint array on the wire.
    n: usize,
    ctl: Option<Law>,
    /// The law the next session starts with, built while no session runs: building one
    /// (model copy, QP set-up, worker thread) took 1.7-2.2 ms in the UML guest, longer than a
    /// cycle, and it used to happen in the first armed cycle.
    spare: Option<Law>,
    /// The previous session's law, dropped (its worker joined) in an unarmed cycle.
    retired: Option<Law>,
    session: i64,
    rx_status: Receiver<RawStatus>,
    rx_camera: Receiver<RawCamera>,
    overflow: Receiver<()>,
    /// Newest status and the monotonic time it arrived [us].
    latest: Option<(RawStatus, i64)>,
    /// How late this process woke beyond one period since the newest status arrived [us]:
    /// not counted in that status's age. When the whole machine freezes (the UML guest under
    /// host load, 20-55 ms) the plant froze too; the status is then not stale, and calling
    /// it so gave several cycles of zero torque after every freeze.
    own_late_us: i64,
    /// Lockstep: status seq answered last.
    answered: Option<i64>,
    pending_camera: Option<RawCamera>,
    r_grasp: Option<UnitQuaternion<f64>>,
    fk: Data,
    camera_frame: FrameId,
    tool_frame: FrameId,
    out: ControllerOutputs,
    cmd: JointCommand,
    reference: KvsMsg,
    estimate: EstimateMsg,
    status: ControllerStatus,
    seq: i64,
    /// HIL_KVS_REFERENCE / HIL_TARGET_ESTIMATE pairs published (their `seq`).
    references_sent: i64,
    status_seq: i64,
    counters: NodeCounters,
    window: Window,
    total_overruns: i64,
    last_cycle_start: Option<i64>,
    last_qp: OptimalKvsCounters,
    pub compute: Histogram,
    /// Compute times of the current status window, for its p50/p99.
    window_compute: Histogram,
    gate: Gate,
    pub transitions: Transitions,
}

/// Gate changes, kept for the exit summary instead of printed when they happen: the first
/// armed cycle is one of them, and in the UML guest a write to the log on the host
/// filesystem can block the whole guest for milliseconds.
pub struct Transitions {
    kept: [(u64, Gate, Gate); 64],
    pub count: usize,
}

impl Transitions {
    fn record(&mut self, cycle: u64, from: Gate, to: Gate) {
        if let Some(slot) = self.kept.get_mut(self.count) {
            *slot = (cycle, from, to);
        }
        self.count += 1;
    }

    /// The kept changes as (cycle, from, to), oldest first.
    pub fn kept(&self) -> &[(u64, Gate, Gate)] {
        &self.kept[..self.count.min(self.kept.len())]
    }
}

fn push<T>(tx: &Sender<T>, otx: &Sender<()>, m: T) {
    if tx.try_send(m).is_err() {
        let _ = otx.try_send(());
    }
}

impl ControllerNode {
    /// Loads the model and subscribes: through `udpm` (this process's own socket on the LCM
    /// group, see [`lcm::udpm_rx`]) when given, then `lcm` must never subscribe or be handled and
    /// only publishes; otherwise through liblcm (memq:// in tests). The `Controller` itself is
    /// built when a session starts.
    pub fn new(lcm: &mut Lcm, cfg: BinConfig, udpm: Option<UdpmRx>) -> anyhow::Result<Self> {
        let model = Model::from_robot_dir(&cfg.robot_dir)
            .with_context(|| format!("runtime.robot_dir: loading {}", cfg.robot_dir.display()))?;
        let n = model.nv();
        // Built now, so a bad config fails at start and the first session starts at once.
        let spare = Some(Self::build_law(&model, &cfg)?);
        let camera_frame = model
            .frame_id(&cfg.controller.camera_frame)
            .context("camera_frame")?;
        // The planar arm's tool is its camera frame (the PSD sits on the tip).
        let tool_frame = if n == 2 {
            camera_frame
        } else {
            model
                .frame_id(&cfg.controller.jacobian.tool_frame)
                .context("jacobian.tool_frame")?
        };
        let (tx, rx_status) = crossbeam_channel::bounded(INBOX);
        let (ctx, rx_camera) = crossbeam_channel::bounded(INBOX);
        let (otx, overflow) = crossbeam_channel::bounded(INBOX);
        let status_template = JointStatus {
            num_joints: n as i32,
            q_motor: vec![0.0; n],
            qd_motor: vec![0.0; n],
            tau_measured: vec![0.0; n],
            tau_commanded: vec![0.0; n],
            drive_state: vec![0; n],
            fault_code: vec![0; n],
            ..Default::default()
        };
        let direct = match udpm {
            Some(rx) => Some(Box::new(Direct {
                rx,
                status: status_template,
                camera: CameraMsg::default(),
                tx,
                ctx,
                otx,
                undecodable: 0,
            })),
            None => {
                let otx2 = otx.clone();
                lcm.subscribe_into(
                    channels::HIL_JOINT_STATUS,
                    status_template,
                    move |_, m: &JointStatus| push(&tx, &otx, raw_status(m, n)),
                )?;
                lcm.subscribe_into(
                    channels::HIL_CAMERA,
                    CameraMsg::default(),
                    move |_, m: &CameraMsg| push(&ctx, &otx2, raw_camera(m)),
                )?;
                None
            }
        };
        let v = || vec![0.0; n];
        Ok(Self {
            direct,
            fk: Data::new(&model),
            model,
            n,
            ctl: None,
            spare,
            retired: None,
            session: 0,
            rx_status,
            rx_camera,
            overflow,
            latest: None,
            own_late_us: 0,
            answered: None,
            pending_camera: None,
            r_grasp: None,
            camera_frame,
            tool_frame,
            out: ControllerOutputs::default(),
            cmd: JointCommand {
                num_joints: n as i32,
                tau_motor: v(),
                ..Default::default()
            },
            reference: KvsMsg {
                num_joints: n as i32,
                q_d: v(),
                qd_d: v(),
                qdd_d: v(),
                tau_demand: v(),
                ..Default::default()
            },
            estimate: EstimateMsg::default(),
            status: ControllerStatus {
                num_joints: n as i32,
                saturation: vec![0; n],
                ..Default::default()
            },
            seq: 0,
            references_sent: 0,
            status_seq: 0,
            counters: NodeCounters::default(),
            window: Window::default(),
            total_overruns: 0,
            last_cycle_start: None,
            last_qp: OptimalKvsCounters::default(),
            compute: Histogram::new(),
            window_compute: Histogram::new(),
            gate: Gate::NoStatus,
            transitions: Transitions {
                kept: [(0, Gate::NoStatus, Gate::NoStatus); 64],
                count: 0,
            },
            cfg,
        })
    }

    pub fn counters(&self) -> NodeCounters {
        let mut c = self.counters;
        c.inbox_overflow += self.overflow.try_iter().count() as u64;
        if let Some(d) = &self.direct {
            c.undecodable = d.undecodable;
            let r = d.rx.counters();
            c.not_lcm = r.bad_magic + r.truncated + r.bad_channel + r.fragments;
            c.rx_overflow = r.overflow;
        }
        c
    }

    /// QP counters of the optimal law in the current session.
    pub fn qp_counters(&self) -> Option<OptimalKvsCounters> {
        match self.ctl.as_ref()? {
            Law::Arm(c) => c.optimal_counters(),
            Law::Planar(p) => Some(p.optimal_counters()),
        }
    }

    /// Target estimator counters of the current session: frames fused, invalid, gated and
    /// the track's restarts (`camera_used` counts every frame handed over, valid or not).
    pub fn vsdc_counters(&self) -> Option<controller::vsdc::VsdcCounters> {
        match self.ctl.as_ref()? {
            Law::Arm(c) => Some(c.vsdc_counters()),
            Law::Planar(p) => Some(p.vsdc_counters()),
        }
    }

    /// Solve time [s] and interior-point iterations of the newest QP plan of the session, for
    /// the optimal law.
    fn qp_last_solve(&self) -> Option<(f64, u32)> {
        match self.ctl.as_ref()? {
            Law::Arm(c) => c.optimal_last_solve_time().zip(c.optimal_last_iterations()),
            Law::Planar(p) => Some((p.last_solve_time(), p.last_iterations())),
        }
    }

    /// The law for the model's joint count (allocates, spawns the QP worker of the optimal
    /// law: never in an armed cycle). The worker is spawned while this thread runs one
    /// SCHED_FIFO step below its own priority (threads inherit it), so a QP solve never
    /// delays the 1 kHz thread but still preempts time-shared work such as the bench's log
    /// recorder.
    fn build_law(model: &Model, cfg: &BinConfig) -> anyhow::Result<Law> {
        below_own_priority(|| Self::build_law_here(model, cfg))
    }

    fn build_law_here(model: &Model, cfg: &BinConfig) -> anyhow::Result<Law> {
        match model.nv() {
            6 => Ok(Law::Arm(Box::new(Controller::new(
                model.clone(),
                cfg.controller.clone(),
            )?))),
            2 => Ok(Law::Planar(Box::new(PlanarController::new(
                model.clone(),
                &cfg.controller,
                cfg.runtime.psd_plane_z_m,
            )?))),
            n => anyhow::bail!(
                "runtime.robot_dir: {}: {n} joints; the controller runs the 6-DOF arm or the \
                 planar 2-DOF arm",
                cfg.robot_dir.display()
            ),
        }
    }

    /// Takes what has arrived without waiting: one `recvmmsg` on the own socket, or liblcm's
    /// queue.
    pub fn pump(&mut self, lcm: &mut Lcm) -> anyhow::Result<()> {
        let n = self.n;
        let Some(d) = self.direct.as_deref_mut() else {
            while lcm.handle_timeout(std::time::Duration::ZERO)? {}
            return Ok(());
        };
        let Direct {
            rx,
            status,
            camera,
            tx,
            ctx,
            otx,
            undecodable,
        } = d;
        rx.recv_all(|channel, payload| match channel {
            channels::HIL_JOINT_STATUS => match status.decode_into(payload) {
                Ok(()) => push(tx, otx, raw_status(status, n)),
                Err(_) => *undecodable += 1,
            },
            channels::HIL_CAMERA => match camera.decode_into(payload) {
                Ok(()) => push(ctx, otx, raw_camera(camera)),
                Err(_) => *undecodable += 1,
            },
            _ => {}
        })?;
        Ok(())
    }

    /// Waits up to `timeout` for input (lockstep); true if something arrived.
    pub fn wait_input(
        &mut self,
        lcm: &mut Lcm,
        timeout: std::time::Duration,
    ) -> anyhow::Result<bool> {
        match self.direct.as_deref() {
            Some(d) => Ok(d.rx.wait(timeout)?),
            None => Ok(lcm.handle_timeout(timeout)?),
        }
    }

    /// Moves queued statuses and camera frames into the node; returns whether a status
    /// with a seq not yet answered (lockstep) arrived.
    fn drain(&mut self, now_mono_us: i64) -> bool {
        let mut fresh = false;
        while let Ok(s) = self.rx_status.try_recv() {
            fresh |= self.answered != Some(s.seq);
            self.latest = Some((s, now_mono_us));
            self.own_late_us = 0;
        }
        while let Ok(c) = self.rx_camera.try_recv() {
            self.pending_camera = Some(RawCamera {
                arrived_mono_us: now_mono_us,
                ..c
            });
        }
        fresh
    }

    /// With `CameraTime::Arrival`, the frame's capture time in the joint status clock: its
    /// arrival there minus its own latency (publish - capture). `status` arrived at `at`.
    fn restamp(&self, mut c: RawCamera, status: &RawStatus, at: i64) -> RawCamera {
        if self.cfg.runtime.camera_time == CameraTime::Arrival {
            let arrival = status.utime + (c.arrived_mono_us - at);
            c.capture_utime = arrival - c.latency_us.max(0);
        }
        c
    }

    fn convert_camera(&self, c: &RawCamera) -> CameraMeasurement {
        let off = Vector3::from(self.cfg.runtime.sensor_offset_m);
        let [w, x, y, z] = c.orientation;
        let orientation = (c.stereo && c.valid)
            .then(|| UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z)));
        CameraMeasurement {
            capture_us: c.capture_utime,
            valid: c.valid && c.position.iter().all(|v| v.is_finite()),
            position: Vector3::from(c.position) + off,
            orientation,
            position_sigma: c.position_sigma,
        }
    }

    /// The frame as the planar law takes it: a PSD image point, or a stereo position.
    fn planar_camera(&self, c: &RawCamera) -> PlanarMeasurement {
        if c.psd {
            PlanarMeasurement::Point {
                capture_us: c.capture_utime,
                valid: c.valid && c.image_point.iter().all(|v| v.is_finite()),
                image_point: c.image_point,
                sigma: c.position_sigma,
            }
        } else {
            PlanarMeasurement::Position(self.convert_camera(c))
        }
    }

    /// World rotation of `frame` for motor angles `q` (the first `n` are used).
    fn frame_rotation(&mut self, q: &[f64; N], frame: FrameId) -> Option<UnitQuaternion<f64>> {
        let q = &q[..self.n];
        forward_kinematics(&self.model, &mut self.fk, q, Coordinates::Motor).ok()?;
        let p = self.fk.frame_placement(frame);
        Some(UnitQuaternion::from_rotation_matrix(
            &Rotation3::from_matrix_unchecked(p.rot),
        ))
    }

    /// This cycle's wake-up came `late_us` after its deadline (real time): lateness beyond
    /// one period is this process's own stall, not the plant's silence (see `own_late_us`).
    pub fn woke_late(&mut self, late_us: i64, period_us: i64) {
        self.own_late_us += (late_us - period_us).max(0);
    }

    /// Real-time cycle at monotonic time `now_mono_us`: take what arrived, command.
    pub fn realtime_cycle(&mut self, lcm: &mut Lcm, now_mono_us: i64) -> anyhow::Result<()> {
        self.pump(lcm)?;
        self.drain(now_mono_us);
        self.cycle(lcm, now_mono_us, false)
    }

    /// Lockstep: one command per joint status with a new seq; a repeated status (the plant
    /// says its state again because our answer was lost) gets the same command again.
    /// Returns whether a command went out.
    pub fn lockstep_poll(&mut self, lcm: &mut Lcm, now_mono_us: i64) -> anyhow::Result<bool> {
        self.pump(lcm)?;
        let fresh = self.drain(now_mono_us);
        match self.latest {
            Some(_) if fresh => {
                self.cycle(lcm, now_mono_us, true)?;
                Ok(true)
            }
            Some((s, _)) if self.answered == Some(s.seq) && self.rx_status.is_empty() => Ok(false),
            _ => Ok(false),
        }
    }

    /// Re-sends the last command (lockstep, when the plant repeats its status).
    pub fn resend(&mut self, lcm: &mut Lcm) -> anyhow::Result<()> {
        if self.answered.is_some() {
            self.counters.resent += 1;
            lcm.publish(channels::HIL_JOINT_COMMAND, &self.cmd)?;
        }
        Ok(())
    }

    fn gate(&self, now_mono_us: i64, lockstep: bool) -> Gate {
        let Some((s, at)) = self.latest else {
            return Gate::NoStatus;
        };
        if !s.well_formed {
            return Gate::Malformed;
        }
        if s.session_id == 0 || !s.enabled {
            return Gate::NotArmed;
        }
        let age_ms = (now_mono_us - at - self.own_late_us).max(0) as f64 * 1e-3;
        if !lockstep && age_ms > self.cfg.runtime.stale_status_ms {
            return Gate::Stale;
        }
        Gate::Running
    }

    fn cycle(&mut self, lcm: &mut Lcm, now_mono_us: i64, lockstep: bool) -> anyhow::Result<()> {
        self.counters.cycles += 1;
        if let Some(prev) = self.last_cycle_start {
            let p = (now_mono_us - prev) as f64;
            let w = &mut self.window;
            if w.cycles == 0 || p < w.period_min {
                w.period_min = p;
            }
            w.period_max = w.period_max.max(p);
            w.period_sum += p;
            if !lockstep && p > 2000.0 {
                w.overruns += 1;
                self.total_overruns += 1;
            }
        }
        self.last_cycle_start = Some(now_mono_us);
        let mut gate = self.gate(now_mono_us, lockstep);
        let (status, at) = self.latest.unwrap_or_default();
        if gate == Gate::Running && status.session_id != self.session {
            // New session: a fresh controller, built beforehand (see `spare`).
            let law = match self.spare.take() {
                Some(law) => law,
                None => {
                    self.counters.laws_built_armed += 1;
                    Self::build_law(&self.model, &self.cfg)?
                }
            };
            if let Some(old) = self.ctl.replace(law) {
                self.retired = Some(old);
            }
            self.session = status.session_id;
            self.r_grasp = None;
            self.pending_camera = None;
        } else if matches!(gate, Gate::NotArmed | Gate::NoStatus)
            && (self.spare.is_none() || self.retired.is_some())
        {
            // No session runs: the bridge sends zero torque and watches no command stream, so
            // this cycle may be slow. Join the old worker and build the next session's law.
            self.retired = None;
            if self.spare.is_none() {
                self.spare = Some(Self::build_law(&self.model, &self.cfg)?);
            }
        }
        let mut torque = false;
        if gate == Gate::Running {
            // Plant time now: the status time plus how long ago it arrived.
            let now_us = status.utime + (now_mono_us - at).max(0);
            let raw = self
                .pending_camera
                .take()
                .map(|c| self.restamp(c, &status, at));
            match self.ctl.take() {
                Some(Law::Arm(mut ctl)) => {
                    let mut measurement = None;
                    if let Some(c) = raw {
                        if c.psd {
                            // A point sensor gives no range: the 6-DOF law cannot place it.
                            self.counters.camera_dropped += 1;
                        } else {
                            let mut m = self.convert_camera(&c);
                            self.counters.camera_used += 1;
                            self.regrasp(&status.q, &mut m);
                            measurement = Some(m);
                        }
                    }
                    ctl.step(
                        now_us,
                        &ControllerInputs {
                            q: status.q,
                            qd: status.qd,
                            measurement,
                        },
                        &mut self.out,
                    );
                    self.ctl = Some(Law::Arm(ctl));
                }
                Some(Law::Planar(mut ctl)) => {
                    let measurement = raw.map(|c| self.planar_camera(&c));
                    let before = ctl.unplaced_points;
                    let q = [status.q[0], status.q[1]];
                    let qd = [status.qd[0], status.qd[1]];
                    ctl.step(now_us, &q, &qd, measurement, &mut self.out);
                    let dropped = ctl.unplaced_points - before;
                    self.counters.camera_dropped += dropped;
                    self.counters.camera_used += u64::from(measurement.is_some()) - dropped;
                    self.ctl = Some(Law::Planar(ctl));
                }
                None => {}
            }
            if self.out.fault {
                gate = Gate::Fault;
            } else {
                torque = true;
            }
        }
        match gate {
            Gate::Running => self.counters.running += 1,
            Gate::NotArmed | Gate::NoStatus => self.counters.not_armed += 1,
            Gate::Stale => self.counters.stale += 1,
            Gate::Malformed => self.counters.malformed += 1,
            Gate::Fault => self.counters.faults += 1,
        }
        if gate != self.gate {
            self.transitions
                .record(self.counters.cycles, self.gate, gate);
            self.gate = gate;
        }
        self.seq += 1;
        self.cmd.utime = status.utime;
        self.cmd.seq = self.seq;
        self.cmd.session_id = status.session_id;
        self.cmd.mode = if torque {
            JointCommand::TORQUE
        } else {
            JointCommand::ZERO_TORQUE
        };
        let n = self.n;
        if torque {
            self.cmd.tau_motor.copy_from_slice(&self.out.rdc.tau[..n]);
            let sat = &self.out.rdc.saturated[..n];
            if sat.iter().any(|&s| s) {
                self.counters.saturated_cycles += 1;
            }
            for (w, &s) in self.window.saturation.iter_mut().zip(sat) {
                if s {
                    *w |= ControllerStatus::SAT_TORQUE;
                }
            }
        } else {
            self.cmd.tau_motor.iter_mut().for_each(|t| *t = 0.0);
        }
        lcm.publish(channels::HIL_JOINT_COMMAND, &self.cmd)?;
        self.answered = Some(status.seq);
        if torque && self.counters.running % self.cfg.runtime.publish_decimation as u64 == 0 {
            self.publish_reference(lcm, &status)?;
        }
        Ok(())
    }

    /// Closes the cycle that just ran: records its compute time `us` (from the wake-up clock
    /// read that `main` passed in to after the last publish; main reads the clock, so a cycle
    /// costs two clock reads, which are syscalls in the UML guest) and publishes the
    /// controller status when the window is full.
    pub fn finish_cycle(&mut self, lcm: &mut Lcm, us: f64) -> anyhow::Result<()> {
        self.compute.add(us);
        self.window_compute.add(us);
        let w = &mut self.window;
        w.cycles += 1;
        w.compute_sum += us;
        w.compute_max = w.compute_max.max(us);
        if w.cycles >= self.cfg.runtime.status_cycles as i64 {
            let status = self.latest.unwrap_or_default().0;
            self.publish_status(lcm, &status, self.gate)?;
        }
        Ok(())
    }

    /// Composes the measured orientation with r_grasp (see `GraspOrientation`).
    fn regrasp(&mut self, q: &[f64; N], m: &mut CameraMeasurement) {
        if self.cfg.runtime.grasp_orientation != GraspOrientation::FromFirstMeasurement {
            return;
        }
        let Some(o) = m.orientation else { return };
        if self.r_grasp.is_none() && m.valid {
            let cam = self.frame_rotation(q, self.camera_frame);
            let tool = self.frame_rotation(q, self.tool_frame);
            if let (Some(cam), Some(tool)) = (cam, tool) {
                self.r_grasp = Some((cam * o).inverse() * tool);
            }
        }
        if let Some(r) = self.r_grasp {
            m.orientation = Some(o * r);
        }
    }

    fn publish_reference(&mut self, lcm: &mut Lcm, s: &RawStatus) -> anyhow::Result<()> {
        // Tool orientation for the rotation error (6-DOF only: a PSD measures no orientation).
        let tool = if self.n == N {
            self.frame_rotation(&s.q, self.tool_frame)
        } else {
            None
        };
        let r = &self.out.reference;
        let e = &self.out.estimate;
        // The pair's own count (not the cycle's seq): a decimated stream has no seq gaps, so
        // a recorder's gaps are messages lost.
        self.references_sent += 1;
        let k = &mut self.reference;
        k.utime = s.utime;
        k.seq = self.references_sent;
        let n = self.n;
        k.q_d.copy_from_slice(&r.q_d[..n]);
        k.qd_d.copy_from_slice(&r.qd_d[..n]);
        k.qdd_d.copy_from_slice(&r.qdd_d[..n]);
        k.tau_demand
            .copy_from_slice(&self.out.rdc.tau_unclamped[..n]);
        // Target minus wrist point, then the rotation from the tool to the target estimate.
        let dp = -r.wrist_error;
        let rv = tool.map_or(Vector3::zeros(), |t| {
            (e.orientation * t.inverse()).scaled_axis()
        });
        let k = &mut self.reference;
        k.pose_error = [dp.x, dp.y, dp.z, rv.x, rv.y, rv.z];
        lcm.publish(channels::HIL_KVS_REFERENCE, &self.reference)?;
        let t = &mut self.estimate;
        t.utime = e.utime;
        t.measurement_utime = e.utime - (e.time_since_measurement * 1e6).round() as i64;
        t.seq = self.references_sent;
        t.valid = e.initialised;
        t.position = e.position.into();
        t.velocity = e.velocity.into();
        t.acceleration = e.acceleration.into();
        let q = e.orientation.quaternion();
        t.orientation = [q.w, q.i, q.j, q.k];
        t.angular_velocity = e.angular_velocity.into();
        t.position_sigma = (e.position_variance.sum() / 3.0).max(0.0).sqrt();
        lcm.publish(channels::HIL_TARGET_ESTIMATE, &self.estimate)?;
        Ok(())
    }

    fn publish_status(&mut self, lcm: &mut Lcm, s: &RawStatus, gate: Gate) -> anyhow::Result<()> {
        let w = std::mem::take(&mut self.window);
        let qp = self.qp_counters().zip(self.qp_last_solve());
        let st = &mut self.status;
        st.utime = s.utime;
        st.seq = self.status_seq;
        self.status_seq += 1;
        st.mode = match gate {
            Gate::Running => ControllerStatus::MODE_RUNNING,
            Gate::Fault | Gate::Malformed => ControllerStatus::MODE_FAULT,
            Gate::Stale => ControllerStatus::MODE_ZERO_TORQUE,
            Gate::NotArmed | Gate::NoStatus => ControllerStatus::MODE_IDLE,
        };
        st.session_id = if gate == Gate::Running {
            self.session
        } else {
            0
        };
        st.window_cycles = w.cycles;
        st.window_overruns = w.overruns;
        st.total_overruns = self.total_overruns;
        let n = w.cycles.max(1) as f64;
        st.cycle_period_mean_us = w.period_sum / n;
        st.cycle_period_min_us = w.period_min;
        st.cycle_period_max_us = w.period_max;
        st.compute_time_mean_us = w.compute_sum / n;
        st.compute_time_max_us = w.compute_max;
        st.compute_time_p50_us = self.window_compute.quantile(0.5);
        st.compute_time_p99_us = self.window_compute.quantile(0.99);
        self.window_compute.clear();
        st.saturation.copy_from_slice(&w.saturation[..self.n]);
        if let Some((c, (solve_s, iterations))) = qp {
            let p = self.last_qp;
            st.qp_status = if c.infeasible > p.infeasible {
                ControllerStatus::QP_INFEASIBLE
            } else if c.failed > p.failed {
                ControllerStatus::QP_NUMERICAL_ERROR
            } else if c.plans_applied > p.plans_applied {
                ControllerStatus::QP_SOLVED
            } else {
                st.qp_status
            };
            let t = solve_s * 1e6;
            st.qp_solve_time_us = t;
            st.qp_solve_time_max_us = st.qp_solve_time_max_us.max(t);
            st.qp_iterations = iterations.min(i32::MAX as u32) as i32;
            st.qp_fallbacks = c.fallback_steps as i64;
            self.last_qp = c;
        }
        lcm.publish(channels::HIL_CONTROLLER_STATUS, &self.status)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Over hil the bridge stamps host time and the camera simulated time: with `arrival` a
    /// frame is placed at its arrival in the status clock minus its own latency.
    #[test]
    fn arrival_camera_time_restamps_into_the_status_clock() {
        let path = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("configs/m16ib_constrained.toml");
        let mut cfg = crate::config::load(&path).unwrap();
        let mut lcm = Lcm::memq().unwrap();
        let msg = CameraMsg {
            capture_utime: 1_000,
            publish_utime: 34_000,
            ..Default::default()
        };
        let frame = RawCamera {
            arrived_mono_us: 9_000_400,
            ..raw_camera(&msg)
        };
        // The status: host time 5 s, taken off the socket at monotonic 9 s.
        let status = RawStatus {
            utime: 5_000_000,
            ..Default::default()
        };
        let node = ControllerNode::new(&mut lcm, cfg.clone(), None).unwrap();
        assert_eq!(node.restamp(frame, &status, 9_000_000).capture_utime, 1_000);
        cfg.runtime.camera_time = CameraTime::Arrival;
        let node = ControllerNode::new(&mut lcm, cfg, None).unwrap();
        // 5 s + 400 us after the status, minus 33 ms of latency.
        assert_eq!(
            node.restamp(frame, &status, 9_000_000).capture_utime,
            5_000_400 - 33_000
        );
    }

    #[test]
    fn histogram_quantiles_are_bin_upper_edges() {
        let mut h = Histogram::new();
        for i in 0..100 {
            h.add(i as f64 + 0.5);
        }
        h.add(9000.0);
        assert_eq!(h.count(), 101);
        assert_eq!(h.quantile(0.5), 51.0);
        assert_eq!(h.quantile(0.99), 100.0);
        assert_eq!(h.quantile(1.0), 5001.0);
        assert_eq!(h.max_us(), 9000.0);
        h.clear();
        assert_eq!((h.count(), h.max_us()), (0, 0.0));
        h.add(3.2);
        assert_eq!(h.quantile(0.99), 4.0);
    }
}
