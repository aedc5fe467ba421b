//! [`Bridge`]: the sans-IO core of hil-bridge, one [`DriveMaster`] per bus plus what spans buses.
//!
//! Inputs: [`Bridge::start`], [`Bridge::handle_operator`], [`Bridge::handle_command`],
//! [`Bridge::handle_frame`], [`Bridge::handle_bus_fault`], [`Bridge::handle_timeout`] and
//! [`Bridge::cycle`] (every `cycle_us`). Outputs: [`Bridge::poll_transmit`] (frames tagged with
//! their bus), [`Bridge::poll_event`], [`Bridge::poll_joint_status`] (once per cycle, as soon as
//! every joint's TPDO for that cycle's SYNC is in) and [`Bridge::poll_bridge_status`] (every
//! `status_period_ms`). `now` is always an argument; nothing here reads a clock or a socket.
//!
//! Arming: ARM opens a session and walks the drives only to Switched On (power stage ready,
//! holding brake engaged, zero torque). The first accepted command of the session (any mode)
//! completes the walk to Operation Enabled and starts the command watchdog; without one within
//! `timeouts.arming_timeout_ms` the bridge disables the drives and ends the session
//! ([`Event::ArmTimedOut`]): a refused arm, not a latched stop.
//!
//! Safety, on top of each bus master's own latch (drive fault, EMCY, heartbeat loss, feedback
//! loss after `feedback_loss_cycles` cycles in a row without a drive's TPDO, error frames
//! quick-stop that bus): a stop on any bus quick-stops every bus, in the same cycle; once the
//! first command is in, a command older than `watchdog_us` gives zero torque and one older
//! than `watchdog_quick_stop_us` a quick stop; commands must carry the session id issued at
//! ARM and a rising seq. Every stop latches: only FAULT_RESET then ARM (a new session) gives
//! torque again.
//!
//! Architecture invariant: after [`Bridge::new`] nothing allocates (queues and status buffers
//! are sized up front, events are `Copy`).

use crate::config::{Config, ConfigError, EncoderSide};
use canopen::busload::{Bitrate, frame_time_s};
use canopen::cia301::{CobKind, NodeId, classify};
use canopen::cia402::State;
use canopen::master::{ArmError, DriveMaster, DriveSetup, MasterConfig, MasterEvent, StopCause};
use canopen::protocol::{Rpdo1, permille_to_torque};
use canopen::{Frame, Instant};
use std::collections::VecDeque;
use std::f64::consts::TAU;
use thiserror::Error;

/// Operator commands (LCM `operator_command`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Operator {
    Arm,
    Disarm,
    QuickStop,
    FaultReset,
}

/// Command mode (LCM `joint_command.mode`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    ZeroTorque,
    Torque,
}

/// One joint command, borrowed from the decoded message (no copy, no allocation).
#[derive(Clone, Copy, Debug)]
pub struct Command<'a> {
    pub seq: i64,
    pub session_id: i64,
    pub mode: Mode,
    /// Motor torque per joint, Nm, in the controller's sign convention.
    pub tau_motor: &'a [f64],
}

/// Why a command was refused (the drives keep the last accepted torque, watchdog running).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Error)]
pub enum CommandRefused {
    #[error("not armed")]
    NotArmed,
    #[error("session {got} is not the current session {current}")]
    WrongSession { got: i64, current: i64 },
    #[error("seq {got} does not rise above {last}")]
    StaleSeq { got: i64, last: i64 },
    #[error("{got} torques for {want} joints")]
    WrongLength { got: usize, want: usize },
    /// Non-finite torque: the whole command is refused and every joint gets zero torque.
    #[error("torque of joint {0} is not finite")]
    NonFinite(usize),
}

/// A refused operator command.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Error)]
pub enum OperatorRefused {
    #[error("a safety stop is latched ({0:?}); FAULT_RESET first")]
    Latched(Trip),
    #[error("bus {bus}: {err}")]
    Drive { bus: usize, err: ArmError },
    /// ARM while session `session_id` is open; that session goes on unchanged.
    #[error("session {session_id} is open; DISARM first")]
    AlreadyArmed { session_id: i64 },
}

/// Why every drive was quick-stopped.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Trip {
    Operator,
    /// No accepted command for `timeouts.watchdog_quick_stop_us`.
    Watchdog,
    /// A bus master's latch (fault, EMCY, heartbeat, feedback loss, error frame) on `bus`.
    Drive {
        bus: usize,
        node: Option<NodeId>,
        cause: StopCause,
    },
    /// The adapter reported the bus unusable (bus-off, write error).
    BusFault {
        bus: usize,
    },
}

/// Reported by [`Bridge::poll_event`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Event {
    /// A bus master event (boot, configuration, state changes, EMCY, heartbeat), minus the
    /// per-cycle feedback.
    Drive {
        bus: usize,
        event: MasterEvent,
    },
    /// ARM accepted: the drives walk to Switched On and wait for the session's first command.
    Armed {
        session_id: i64,
    },
    /// The session's first command came `waited_us` after ARM: the drives walk on to
    /// Operation Enabled and the command watchdog runs from now on.
    FirstCommand {
        session_id: i64,
        waited_us: u64,
    },
    /// No command of the session within `timeouts.arming_timeout_ms` of ARM: the drives were
    /// disabled and the session ended. Not a safety stop: nothing is latched.
    ArmTimedOut {
        session_id: i64,
        waited_us: u64,
    },
    Disarmed,
    /// Every drive on every bus was quick-stopped; latched until FAULT_RESET.
    SafetyStop(Trip),
    FaultReset,
    /// The command stream went stale: zero torque from this cycle on.
    CommandStale {
        age_us: u64,
    },
    /// The first refused command of a run of refusals (all are counted).
    CommandRefused(CommandRefused),
    /// The first clamped command of a run (all are counted).
    CommandClamped {
        joint: usize,
        requested_nm: f64,
    },
}

/// CiA 402 state summary of one joint (LCM `joint_status.drive_state`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum DriveSummary {
    #[default]
    Disabled,
    Ready,
    Enabled,
    QuickStop,
    Fault,
}

impl JointStatus {
    /// Copies into `dst` of the same joint count without allocating.
    fn copy_to(&self, dst: &mut JointStatus) {
        dst.sync_at = self.sync_at;
        dst.at = self.at;
        dst.seq = self.seq;
        dst.command_seq = self.command_seq;
        dst.session_id = self.session_id;
        dst.q_motor.copy_from_slice(&self.q_motor);
        dst.qd_motor.copy_from_slice(&self.qd_motor);
        dst.tau_measured.copy_from_slice(&self.tau_measured);
        dst.tau_commanded.copy_from_slice(&self.tau_commanded);
        dst.drive_state.copy_from_slice(&self.drive_state);
        dst.fault_code.copy_from_slice(&self.fault_code);
        dst.fresh.copy_from_slice(&self.fresh);
    }
}

impl DriveSummary {
    fn of(s: Option<State>) -> Self {
        match s {
            Some(State::OperationEnabled) => DriveSummary::Enabled,
            Some(State::QuickStopActive) => DriveSummary::QuickStop,
            Some(State::Fault | State::FaultReactionActive) => DriveSummary::Fault,
            Some(State::ReadyToSwitchOn | State::SwitchedOn) => DriveSummary::Ready,
            _ => DriveSummary::Disabled,
        }
    }
}

/// Joint status of one cycle, motor side, controller sign convention.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct JointStatus {
    /// Host time of the cycle whose SYNC this answers.
    pub sync_at: Instant,
    /// Host time the last TPDO of this cycle arrived (or the cycle ended).
    pub at: Instant,
    pub seq: i64,
    /// seq of the last accepted command.
    pub command_seq: i64,
    /// 0 while not armed.
    pub session_id: i64,
    pub q_motor: Vec<f64>,
    pub qd_motor: Vec<f64>,
    pub tau_measured: Vec<f64>,
    /// Torque sent to the drive with this SYNC, Nm.
    pub tau_commanded: Vec<f64>,
    pub drive_state: Vec<DriveSummary>,
    /// Last EMCY error code, 0 when healthy.
    pub fault_code: Vec<u16>,
    /// Whether the joint's TPDO for this SYNC arrived.
    pub fresh: Vec<bool>,
}

/// Counters of the whole bridge.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Counters {
    pub cycles: u64,
    /// Cycles whose status had every joint's fresh TPDO.
    pub fresh_cycles: u64,
    pub commands_accepted: u64,
    pub wrong_session: u64,
    pub stale_seq: u64,
    pub wrong_length: u64,
    pub non_finite: u64,
    pub clamped: u64,
    /// Cycles run with zero torque because the command stream was stale.
    pub watchdog_cycles: u64,
    pub safety_stops: u64,
    /// ARMs that ended at `timeouts.arming_timeout_ms` without a command ([`Event::ArmTimedOut`]).
    pub arm_timeouts: u64,
    /// ARMs refused, for any reason ([`OperatorRefused`]).
    pub arms_refused: u64,
    /// Feedback losses of any drive (`timeouts.feedback_loss_cycles` misses in a row), also
    /// those while a stop was already latched.
    pub feedback_losses: u64,
    pub events_dropped: u64,
}

/// One drive in the bridge status.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct DriveReport {
    pub node: u8,
    pub joint: usize,
    pub state: Option<State>,
    pub statusword: u16,
    pub controlword: u16,
    pub error_code: u16,
    /// `None` before the first heartbeat.
    pub heartbeat_age_us: Option<u64>,
    pub emcy_count: u64,
    pub missed_feedback: u64,
    pub sdo_errors: u64,
}

/// One bus in the bridge status.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct BusReport {
    pub name: String,
    pub interface: String,
    /// Worst-case load of the configured cyclic traffic (what the ceiling was checked on).
    pub worst_case_load: f64,
    /// Bus time of the frames sent and received in the last status window, fraction, as a
    /// bus of this bit rate carries them: one frame after another, so never above 1.0. (vcan
    /// has no bit rate: frames there can come faster than a real bus carries them, e.g. a
    /// virtual drive answering a backlog of SYNCs at once; what does not fit in the window
    /// counts in the next one, and [`max_backlog_us`](Self::max_backlog_us) says how long
    /// frames would have queued.)
    pub measured_load: f64,
    /// Longest a frame of the last status window waited for the modelled bus, µs: a few
    /// hundred while a cycle's frames, sent in one batch, wait for each other; above a cycle,
    /// the traffic offered exceeded the bit rate.
    pub max_backlog_us: u64,
    pub rx_frames: u64,
    pub tx_frames: u64,
    pub error_frames: u64,
    /// Frames the master's queue dropped plus frames the adapter could not send
    /// ([`Bridge::handle_unsent`]).
    pub tx_dropped: u64,
    pub faulted: bool,
}

/// Bridge status, every `status_period_ms`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct BridgeStatus {
    pub at: Instant,
    pub seq: i64,
    pub session_id: i64,
    pub latched: Option<Trip>,
    pub counters: Counters,
    pub drives: Vec<DriveReport>,
    pub buses: Vec<BusReport>,
}

struct BusCtx {
    master: DriveMaster,
    rate: Bitrate,
    /// Joint index of each drive of this bus's master.
    joint_of: Vec<usize>,
    /// Bus time of the frames of this status window, plus what the last window carried over, s.
    busy_s: f64,
    /// When the modelled bus is done with the frames so far, µs (frames queue behind it).
    free_at_us: f64,
    /// Longest wait for the modelled bus in this window, µs.
    backlog_us: f64,
    /// Frames given to the adapter that it could not send.
    unsent: u64,
    report: BusReport,
}

impl BusCtx {
    /// A frame at `now` on the modelled bus: it starts when the bus is free (a real bus
    /// queues it in the controller), then holds the bus for its worst-case time.
    fn occupy(&mut self, now: Instant, f: &Frame) {
        let t = frame_time_s(self.rate, f.len(), f.is_fd());
        let at = now.as_micros() as f64;
        let start = self.free_at_us.max(at);
        self.backlog_us = self.backlog_us.max(start - at);
        self.free_at_us = start + t * 1e6;
        self.busy_s += t;
    }
}

struct JointCtx {
    bus: usize,
    drive: usize,
    node: NodeId,
    sign: f64,
    rated_nm: f64,
    max_nm: f64,
    rad_per_count: f64,
    last: Option<(i32, Instant)>,
    qd: f64,
    controlword: u16,
    statusword: u16,
    error_code: u16,
    emcy: u64,
}

const EVENTS: usize = 256;

/// The bridge core.
pub struct Bridge {
    cfg: Config,
    buses: Vec<BusCtx>,
    joints: Vec<JointCtx>,
    /// Bus and joint of each (bus, node): `node_joint[bus][node]`.
    node_joint: Vec<[u8; 128]>,
    session_id: i64,
    next_session: i64,
    /// When the open session was armed, while it waits for its first command.
    arming_since: Option<Instant>,
    last_seq: Option<i64>,
    last_cmd_at: Instant,
    stale: bool,
    refusing: bool,
    clamping: bool,
    latched: Option<Trip>,
    /// Torque the controller asked for, Nm (after validation and clamping).
    tau: Vec<f64>,
    /// Being filled by this cycle's TPDOs.
    status: JointStatus,
    /// The last finished cycle, handed out by `poll_joint_status`.
    published: JointStatus,
    status_pending: bool,
    status_ready: bool,
    report: BridgeStatus,
    next_report: Option<Instant>,
    /// `now` of the latest input: frames polled after it leave then.
    input_at: Instant,
    window_start: Instant,
    tx_rr: usize,
    counters: Counters,
    events: VecDeque<Event>,
}

impl Bridge {
    /// Validates `cfg` (fields, then each bus's worst-case load against `busload_ceiling`) and
    /// builds one master per bus. Session ids start at `first_session` (give a different one
    /// per process start, e.g. from the clock, so old controllers cannot reuse a session).
    pub fn new(cfg: Config, first_session: i64) -> Result<Self, ConfigError> {
        cfg.validate()?;
        let t = cfg.timeouts;
        let mut buses = Vec::with_capacity(cfg.buses.len());
        let mut joints = Vec::with_capacity(cfg.joints.len());
        let mut node_joint = vec![[u8::MAX; 128]; cfg.buses.len()];
        let mut setups: Vec<Vec<DriveSetup>> = vec![Vec::new(); cfg.buses.len()];
        let mut joint_of: Vec<Vec<usize>> = vec![Vec::new(); cfg.buses.len()];
        for (i, j) in cfg.joints.iter().enumerate() {
            let bus = cfg.bus_index(&j.bus).unwrap_or(0);
            let node = NodeId::new(j.node).map_err(|_| ConfigError::Field {
                field: format!("joint[{i}].node"),
                why: "must be 1..=127".into(),
            })?;
            let max_permille =
                crate::config::max_torque_permille(j.max_torque_nm, j.rated_torque_nm) as u16;
            node_joint[bus][j.node as usize] = i as u8;
            joints.push(JointCtx {
                bus,
                drive: setups[bus].len(),
                node,
                sign: j.direction as f64,
                rated_nm: j.rated_torque_nm,
                max_nm: j.max_torque_nm,
                rad_per_count: TAU / j.counts_per_rev as f64
                    * match j.encoder_side {
                        EncoderSide::Motor => 1.0,
                        EncoderSide::Link => j.gear_ratio,
                    },
                last: None,
                qd: 0.0,
                controlword: 0,
                statusword: 0,
                error_code: 0,
                emcy: 0,
            });
            setups[bus].push(DriveSetup {
                node,
                rated_torque_mnm: (j.rated_torque_nm * 1000.0).round() as u32,
                max_torque_permille: max_permille,
                counts_per_rev: j.counts_per_rev,
            });
            joint_of[bus].push(i);
        }
        for (b, bc) in cfg.buses.iter().enumerate() {
            let drives = std::mem::take(&mut setups[b]);
            if drives.is_empty() {
                return Err(ConfigError::Field {
                    field: format!("bus[{b}]"),
                    why: format!("no [[joint]] uses bus `{}`", bc.name),
                });
            }
            let mut mc = MasterConfig::new(drives);
            mc.cycle_us = cfg.cycle_us;
            mc.heartbeat_producer_ms = t.heartbeat_producer_ms;
            mc.heartbeat_timeout_us = t.heartbeat_timeout_ms as u64 * 1000;
            mc.boot_timeout_us = t.boot_timeout_ms as u64 * 1000;
            mc.sdo_timeout_us = t.sdo_timeout_ms as u64 * 1000;
            mc.fd = bc.fd.map(|f| f.brs);
            mc.feedback_loss_cycles = t.feedback_loss_cycles;
            let master = DriveMaster::new(mc).map_err(|e| ConfigError::BusLoad {
                bus: bc.name.clone(),
                why: e.to_string(),
            })?;
            let rate = match bc.fd {
                None => Bitrate::Classic {
                    nominal: bc.bitrate,
                },
                Some(f) => Bitrate::Fd {
                    nominal: bc.bitrate,
                    data: f.data_bitrate,
                    brs: f.brs,
                },
            };
            let worst = master
                .bus_layout(rate)
                .check(cfg.busload_ceiling)
                .map_err(|e| ConfigError::BusLoad {
                    bus: bc.name.clone(),
                    why: e.to_string(),
                })?;
            buses.push(BusCtx {
                master,
                rate,
                joint_of: std::mem::take(&mut joint_of[b]),
                busy_s: 0.0,
                free_at_us: 0.0,
                backlog_us: 0.0,
                unsent: 0,
                report: BusReport {
                    name: bc.name.clone(),
                    interface: bc.interface.clone(),
                    worst_case_load: worst,
                    ..Default::default()
                },
            });
        }
        let n = joints.len();
        let status = JointStatus {
            q_motor: vec![0.0; n],
            qd_motor: vec![0.0; n],
            tau_measured: vec![0.0; n],
            tau_commanded: vec![0.0; n],
            drive_state: vec![DriveSummary::Disabled; n],
            fault_code: vec![0; n],
            fresh: vec![false; n],
            ..Default::default()
        };
        let report = BridgeStatus {
            drives: vec![DriveReport::default(); n],
            buses: buses.iter().map(|b| b.report.clone()).collect(),
            ..Default::default()
        };
        Ok(Bridge {
            cfg,
            buses,
            joints,
            node_joint,
            session_id: 0,
            next_session: first_session.max(1),
            arming_since: None,
            last_seq: None,
            last_cmd_at: Instant::ZERO,
            stale: false,
            refusing: false,
            clamping: false,
            latched: None,
            tau: vec![0.0; n],
            published: status.clone(),
            status,
            status_pending: false,
            status_ready: false,
            report,
            next_report: None,
            window_start: Instant::ZERO,
            input_at: Instant::ZERO,
            tx_rr: 0,
            counters: Counters::default(),
            events: VecDeque::with_capacity(EVENTS),
        })
    }

    // ------------------------------------------------------------ inputs

    /// Resets every node on every bus and starts the boot and SDO configuration; an open
    /// session ends.
    pub fn start(&mut self, now: Instant) {
        self.input_at = now;
        for b in &mut self.buses {
            b.master.start(now);
        }
        self.end_session();
        self.window_start = now;
        self.next_report = Some(now.add_micros(self.cfg.status_period_ms as u64 * 1000));
        self.drain_masters(now);
    }

    /// ARM opens a new session and walks the drives to Switched On with zero torque (the
    /// session's first command completes the walk, see the module doc); refused while a stop
    /// is latched, while a drive is not ready, and while a session is open
    /// ([`OperatorRefused::AlreadyArmed`]: the open session and its watchdog go on unchanged,
    /// so repeated ARMs cannot hold torque on the bus). A refused ARM leaves no session.
    /// Returns the session id (0 for the other commands).
    pub fn handle_operator(&mut self, now: Instant, op: Operator) -> Result<i64, OperatorRefused> {
        self.input_at = now;
        match op {
            Operator::Arm => {
                let r = self.arm(now);
                if r.is_err() {
                    self.counters.arms_refused += 1;
                }
                r
            }
            Operator::Disarm => {
                for b in &mut self.buses {
                    b.master.disarm();
                }
                self.end_session();
                self.push(Event::Disarmed);
                Ok(0)
            }
            Operator::QuickStop => {
                self.trip(now, Trip::Operator);
                Ok(0)
            }
            Operator::FaultReset => {
                // Drives leave Quick Stop Active through "disable voltage" and Fault through
                // the reset edge; both end in Switch On Disabled, waiting for ARM.
                for b in &mut self.buses {
                    b.master.disarm();
                    b.master.fault_reset();
                }
                self.latched = None;
                for j in &mut self.joints {
                    j.error_code = 0;
                }
                self.status.fault_code.iter_mut().for_each(|c| *c = 0);
                self.end_session();
                self.push(Event::FaultReset);
                Ok(0)
            }
        }
    }

    /// A joint command. Accepted only in the current session with a rising seq; a non-finite
    /// torque refuses the whole command and zeroes every joint; |torque| above a joint's
    /// `max_torque_nm` is clamped. Applied from the next [`cycle`](Self::cycle).
    pub fn handle_command(&mut self, now: Instant, c: &Command<'_>) -> Result<(), CommandRefused> {
        self.input_at = now;
        let r = self.check_command(c);
        if let Err(e) = r {
            match e {
                CommandRefused::NotArmed | CommandRefused::WrongSession { .. } => {
                    self.counters.wrong_session += 1
                }
                CommandRefused::StaleSeq { .. } => self.counters.stale_seq += 1,
                CommandRefused::WrongLength { .. } => self.counters.wrong_length += 1,
                CommandRefused::NonFinite(_) => {
                    self.counters.non_finite += 1;
                    self.tau.iter_mut().for_each(|t| *t = 0.0);
                    self.apply_tau();
                }
            }
            if !self.refusing {
                self.refusing = true;
                self.push(Event::CommandRefused(e));
            }
            return r;
        }
        self.refusing = false;
        self.last_seq = Some(c.seq);
        self.last_cmd_at = now;
        self.stale = false;
        if let Some(t0) = self.arming_since.take() {
            for b in &mut self.buses {
                b.master.enable_operation();
            }
            self.push(Event::FirstCommand {
                session_id: self.session_id,
                waited_us: now.micros_since(t0),
            });
        }
        self.counters.commands_accepted += 1;
        let mut clamped = None;
        for (i, (&req, j)) in c.tau_motor.iter().zip(&self.joints).enumerate() {
            let want = if c.mode == Mode::Torque { req } else { 0.0 };
            let v = want.clamp(-j.max_nm, j.max_nm);
            if v != want {
                self.counters.clamped += 1;
                clamped.get_or_insert((i, want));
            }
            self.tau[i] = v;
        }
        match clamped {
            Some((joint, requested_nm)) if !self.clamping => {
                self.clamping = true;
                self.push(Event::CommandClamped {
                    joint,
                    requested_nm,
                });
            }
            Some(_) => {}
            None => self.clamping = false,
        }
        self.apply_tau();
        Ok(())
    }

    /// A frame received on bus `bus`.
    pub fn handle_frame(&mut self, now: Instant, bus: usize, f: &Frame) {
        self.input_at = now;
        let Some(b) = self.buses.get_mut(bus) else {
            return;
        };
        if f.is_error() {
            b.report.error_frames += 1;
        } else {
            b.report.rx_frames += 1;
            b.occupy(now, f);
        }
        b.master.handle_frame(now, f);
        self.drain_masters(now);
    }

    /// A frame [`poll_transmit`](Self::poll_transmit) gave for bus `bus` that the adapter
    /// could not send (a full queue, a write error, bus-off): it never used the bus, so its bus
    /// time and its count are taken back, and it counts as dropped. Call it before the next
    /// [`poll_bridge_status`](Self::poll_bridge_status), as the send that failed is.
    pub fn handle_unsent(&mut self, bus: usize, f: &Frame) {
        if let Some(b) = self.buses.get_mut(bus) {
            b.report.tx_frames = b.report.tx_frames.saturating_sub(1);
            let t = frame_time_s(b.rate, f.len(), f.is_fd());
            b.busy_s = (b.busy_s - t).max(0.0);
            b.free_at_us -= t * 1e6;
            b.unsent += 1;
        }
    }

    /// The adapter found bus `bus` unusable (bus-off, persistent write errors): stop all.
    pub fn handle_bus_fault(&mut self, now: Instant, bus: usize) {
        self.input_at = now;
        if let Some(b) = self.buses.get_mut(bus) {
            b.report.faulted = true;
            self.trip(now, Trip::BusFault { bus });
        }
    }

    /// Boot, SDO and heartbeat timeouts of the masters.
    pub fn handle_timeout(&mut self, now: Instant) {
        self.input_at = now;
        for b in &mut self.buses {
            b.master.handle_timeout(now);
        }
        self.drain_masters(now);
    }

    /// The earliest instant [`handle_timeout`](Self::handle_timeout) has work (cycles aside).
    pub fn poll_timeout(&self) -> Option<Instant> {
        self.buses
            .iter()
            .filter_map(|b| b.master.poll_timeout())
            .min()
    }

    /// One control cycle: the last cycle closed on every bus (feedback loss), the arming
    /// timeout or the command watchdog, then RPDOs and SYNC on every bus.
    pub fn cycle(&mut self, now: Instant) {
        self.input_at = now;
        if self.status_pending {
            // Some TPDO of the last cycle never came: publish what we have.
            self.finish_status();
        }
        // Every bus first: a feedback loss on one bus must reach this cycle's RPDOs of all.
        for b in &mut self.buses {
            b.master.close_cycle();
        }
        self.drain_masters(now);
        if let Some(t0) = self.arming_since {
            let waited_us = now.micros_since(t0);
            if waited_us > self.cfg.timeouts.arming_timeout_ms as u64 * 1000 {
                let session_id = self.session_id;
                for b in &mut self.buses {
                    b.master.disarm();
                }
                self.end_session();
                self.counters.arm_timeouts += 1;
                self.push(Event::ArmTimedOut {
                    session_id,
                    waited_us,
                });
            }
        } else if self.session_id != 0 {
            let age = now.micros_since(self.last_cmd_at);
            let t = self.cfg.timeouts;
            if age > t.watchdog_quick_stop_us {
                self.trip(now, Trip::Watchdog);
            } else if age > t.watchdog_us {
                self.counters.watchdog_cycles += 1;
                if !self.stale {
                    self.stale = true;
                    self.tau.iter_mut().for_each(|t| *t = 0.0);
                    self.apply_tau();
                    self.push(Event::CommandStale { age_us: age });
                }
            }
        }
        let mut any = false;
        for b in &mut self.buses {
            if b.master.all_operational() {
                any = true;
            }
            b.master.cycle(now);
        }
        if any {
            self.counters.cycles += 1;
            self.status.sync_at = now;
            self.status.at = now;
            self.status.session_id = self.session_id;
            self.status.command_seq = self.last_seq.unwrap_or(-1);
            self.status.fresh.iter_mut().for_each(|f| *f = false);
            self.status_pending = true;
        }
        self.drain_masters(now);
    }

    // ------------------------------------------------------------ outputs

    /// The next frame to send and its bus index.
    pub fn poll_transmit(&mut self) -> Option<(usize, Frame)> {
        let n = self.buses.len();
        for k in 0..n {
            let bus = (self.tx_rr + k) % n;
            if let Some(f) = self.buses[bus].master.poll_transmit() {
                self.tx_rr = (bus + 1) % n;
                self.on_transmit(bus, &f);
                return Some((bus, f));
            }
        }
        None
    }

    pub fn poll_event(&mut self) -> Option<Event> {
        self.events.pop_front()
    }

    /// The joint status of the last cycle, once: as soon as every joint's TPDO is in, or at the
    /// next cycle with `fresh` false for the missing joints.
    pub fn poll_joint_status(&mut self) -> Option<&JointStatus> {
        if self.status_ready {
            self.status_ready = false;
            Some(&self.published)
        } else {
            None
        }
    }

    /// The bridge status, once every `status_period_ms`.
    pub fn poll_bridge_status(&mut self, now: Instant) -> Option<&BridgeStatus> {
        let due = self.next_report.filter(|&t| now >= t)?;
        let period = self.cfg.status_period_ms as u64 * 1000;
        let next = due.add_micros(period);
        // Late by more than a period (a stall): restart the grid at now instead of bursting.
        self.next_report = Some(if next <= now {
            now.add_micros(period)
        } else {
            next
        });
        let window = now.micros_since(self.window_start).max(1) as f64 * 1e-6;
        self.window_start = now;
        let r = &mut self.report;
        r.at = now;
        r.seq += 1;
        r.session_id = self.session_id;
        r.latched = self.latched;
        r.counters = self.counters;
        for (i, j) in self.joints.iter().enumerate() {
            let m = &self.buses[j.bus].master;
            let e = m.errors(j.drive).unwrap_or_default();
            r.drives[i] = DriveReport {
                node: j.node.get(),
                joint: i,
                state: m.drive_state(j.drive),
                statusword: j.statusword,
                controlword: j.controlword,
                error_code: j.error_code,
                heartbeat_age_us: m.heartbeat_age_us(j.drive, now),
                emcy_count: j.emcy,
                missed_feedback: e.missed_feedback,
                sdo_errors: (e.sdo_aborts + e.sdo_timeouts) as u64,
            };
        }
        for (b, out) in self.buses.iter_mut().zip(r.buses.iter_mut()) {
            // Frames the modelled bus has not finished by now belong to the next window.
            let carry = ((b.free_at_us - now.as_micros() as f64) * 1e-6).clamp(0.0, b.busy_s);
            b.report.measured_load = (b.busy_s - carry) / window;
            b.report.max_backlog_us = b.backlog_us as u64;
            b.report.tx_dropped = b.master.tx_dropped() + b.unsent;
            b.busy_s = carry;
            b.backlog_us = 0.0;
            // Field by field: a derived `clone_from` would reallocate the names.
            let src = &b.report;
            out.worst_case_load = src.worst_case_load;
            out.measured_load = src.measured_load;
            out.max_backlog_us = src.max_backlog_us;
            out.rx_frames = src.rx_frames;
            out.tx_frames = src.tx_frames;
            out.error_frames = src.error_frames;
            out.tx_dropped = src.tx_dropped;
            out.faulted = src.faulted;
        }
        Some(&self.report)
    }

    // ------------------------------------------------------------ queries

    /// Current session id, 0 when not armed.
    pub fn session_id(&self) -> i64 {
        self.session_id
    }
    /// A session is open and waits for its first command (drives held in Switched On).
    pub fn arming(&self) -> bool {
        self.arming_since.is_some()
    }
    /// The latched stop, if any.
    pub fn latched(&self) -> Option<Trip> {
        self.latched
    }
    pub fn counters(&self) -> Counters {
        self.counters
    }
    /// Every drive on every bus configured and started.
    pub fn all_operational(&self) -> bool {
        self.buses.iter().all(|b| b.master.all_operational())
    }
    /// Every drive reports Operation Enabled.
    pub fn all_enabled(&self) -> bool {
        self.buses.iter().all(|b| b.master.all_enabled())
    }
    /// The power state joint `joint`'s drive last reported.
    pub fn drive_state(&self, joint: usize) -> Option<State> {
        let j = self.joints.get(joint)?;
        self.buses[j.bus].master.drive_state(j.drive)
    }
    /// The last controlword sent to joint `joint`'s drive.
    pub fn controlword(&self, joint: usize) -> Option<u16> {
        self.joints.get(joint).map(|j| j.controlword)
    }
    pub fn config(&self) -> &Config {
        &self.cfg
    }
    /// Worst-case load of each bus's configured traffic.
    pub fn worst_case_loads(&self) -> impl Iterator<Item = (&str, f64)> {
        self.buses
            .iter()
            .map(|b| (b.report.name.as_str(), b.report.worst_case_load))
    }
    pub fn num_joints(&self) -> usize {
        self.joints.len()
    }
    pub fn num_buses(&self) -> usize {
        self.buses.len()
    }

    // ------------------------------------------------------------ internals

    fn arm(&mut self, now: Instant) -> Result<i64, OperatorRefused> {
        if let Some(t) = self.latched {
            return Err(OperatorRefused::Latched(t));
        }
        if self.session_id != 0 {
            return Err(OperatorRefused::AlreadyArmed {
                session_id: self.session_id,
            });
        }
        for bus in 0..self.buses.len() {
            if let Err(err) = self.buses[bus].master.arm_to_switched_on() {
                for b in &mut self.buses {
                    b.master.disarm();
                }
                self.end_session();
                return Err(OperatorRefused::Drive { bus, err });
            }
        }
        self.end_session();
        self.session_id = self.next_session;
        self.next_session += 1;
        self.arming_since = Some(now);
        self.last_cmd_at = now;
        self.push(Event::Armed {
            session_id: self.session_id,
        });
        Ok(self.session_id)
    }

    fn check_command(&self, c: &Command<'_>) -> Result<(), CommandRefused> {
        if self.session_id == 0 {
            return Err(CommandRefused::NotArmed);
        }
        if c.session_id != self.session_id {
            return Err(CommandRefused::WrongSession {
                got: c.session_id,
                current: self.session_id,
            });
        }
        if let Some(last) = self.last_seq
            && c.seq <= last
        {
            return Err(CommandRefused::StaleSeq { got: c.seq, last });
        }
        if c.tau_motor.len() != self.joints.len() {
            return Err(CommandRefused::WrongLength {
                got: c.tau_motor.len(),
                want: self.joints.len(),
            });
        }
        if let Some(i) = c.tau_motor.iter().position(|t| !t.is_finite()) {
            return Err(CommandRefused::NonFinite(i));
        }
        Ok(())
    }

    /// Hands the torques to the masters in drive units (sign applied; masters clamp by 0x6072).
    fn apply_tau(&mut self) {
        for (j, &t) in self.joints.iter().zip(&self.tau) {
            // Finite by construction; a refusal here would already have zeroed the drive.
            let _ = self.buses[j.bus].master.set_torque(j.drive, j.sign * t);
        }
    }

    fn end_session(&mut self) {
        self.session_id = 0;
        self.arming_since = None;
        self.last_seq = None;
        self.stale = false;
        self.tau.iter_mut().for_each(|t| *t = 0.0);
        self.apply_tau();
    }

    fn trip(&mut self, _now: Instant, why: Trip) {
        if self.latched.is_none() {
            self.latched = Some(why);
            self.counters.safety_stops += 1;
            self.push(Event::SafetyStop(why));
        }
        for b in &mut self.buses {
            if !b.master.is_quick_stopped() {
                b.master.quick_stop();
            }
        }
        self.end_session();
    }

    fn push(&mut self, e: Event) {
        if self.events.len() < EVENTS {
            self.events.push_back(e);
        } else {
            self.counters.events_dropped += 1;
        }
    }

    fn on_transmit(&mut self, bus: usize, f: &Frame) {
        let b = &mut self.buses[bus];
        b.report.tx_frames += 1;
        b.occupy(self.input_at, f);
        if let CobKind::Rpdo(1, node) = classify(f.id()) {
            let ji = self.node_joint[bus][node as usize & 0x7F];
            if let (Some(j), Some(r)) = (self.joints.get_mut(ji as usize), Rpdo1::decode(f.data()))
            {
                j.controlword = r.controlword;
                self.status.tau_commanded[ji as usize] =
                    j.sign * permille_to_torque(r.target_torque, j.rated_nm);
            }
        }
    }

    fn drain_masters(&mut self, now: Instant) {
        for bus in 0..self.buses.len() {
            while let Some(ev) = self.buses[bus].master.poll_event() {
                match ev {
                    MasterEvent::Feedback(fb) => self.on_feedback(bus, &fb),
                    MasterEvent::SafetyStop { node, cause } => {
                        if cause != StopCause::Commanded {
                            self.trip(now, Trip::Drive { bus, node, cause });
                        }
                    }
                    MasterEvent::FeedbackLost { .. } => {
                        self.counters.feedback_losses += 1;
                        self.push(Event::Drive { bus, event: ev });
                    }
                    MasterEvent::Emergency(e) => {
                        let ji = self.node_joint[bus][e.node.get() as usize];
                        if let Some(j) = self.joints.get_mut(ji as usize) {
                            j.emcy += 1;
                            j.error_code = e.error_code;
                            self.status.fault_code[ji as usize] = e.error_code;
                        }
                        self.push(Event::Drive { bus, event: ev });
                    }
                    _ => self.push(Event::Drive { bus, event: ev }),
                }
            }
        }
    }

    fn on_feedback(&mut self, bus: usize, fb: &canopen::master::Feedback) {
        let Some(&ji) = self.buses[bus].joint_of.get(fb.drive) else {
            return;
        };
        let j = &mut self.joints[ji];
        j.statusword = fb.statusword;
        let q = j.sign * fb.position_counts as f64 * j.rad_per_count;
        // Backward difference over SYNC instants (the drives sample at SYNC), then a
        // first-order low-pass: one encoder count per cycle is ~1.5 rad/s at 4096 counts/rev.
        if let Some((p0, t0)) = j.last {
            let dt = fb.sync_at.micros_since(t0) as f64 * 1e-6;
            if dt > 0.0 {
                let dq = j.sign * fb.position_counts.wrapping_sub(p0) as f64 * j.rad_per_count;
                let raw = dq / dt;
                let fc = self.cfg.velocity_filter_hz;
                let alpha = if fc > 0.0 {
                    dt / (dt + 1.0 / (TAU * fc))
                } else {
                    1.0
                };
                j.qd += alpha * (raw - j.qd);
            }
        }
        j.last = Some((fb.position_counts, fb.sync_at));
        let s = &mut self.status;
        s.q_motor[ji] = q;
        s.qd_motor[ji] = j.qd;
        s.tau_measured[ji] = j.sign * fb.torque_nm;
        s.drive_state[ji] = DriveSummary::of(fb.state);
        if self.status_pending && fb.sync_at == s.sync_at {
            s.fresh[ji] = true;
            s.at = fb.at;
            if s.fresh.iter().all(|&f| f) {
                self.counters.fresh_cycles += 1;
                self.finish_status();
            }
        }
    }

    fn finish_status(&mut self) {
        self.status_pending = false;
        self.status_ready = true;
        self.status.seq += 1;
        self.status.copy_to(&mut self.published);
    }
}
