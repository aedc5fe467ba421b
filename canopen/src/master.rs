//! [`DriveMaster`]: the host-side CiA 402 core for one bus, used by the bridge.
//!
//! Boot: NMT reset node, wait for the boot-up messages, configure each drive by SDO (rated
//! torque check, mode 10 and its read-back from 0x6061, max torque, cycle period, heartbeat,
//! PDO mapping and transmission type 1), NMT start once every drive is configured. The power
//! state machine is walked to Operation Enabled only after [`DriveMaster::arm`], one step per
//! cycle through the controlword in RPDO1; [`DriveMaster::arm_to_switched_on`] walks it only
//! to Switched On (power stage ready, brake engaged, zero torque) until
//! [`DriveMaster::enable_operation`].
//!
//! Cycle ([`DriveMaster::cycle`]): one RPDO1 per drive (controlword + target torque in per
//! mille of rated torque), then SYNC; the drives apply the RPDOs at that SYNC and answer with
//! TPDO1, which becomes [`MasterEvent::Feedback`]. Torque is zero unless armed (and not held in
//! Switched On) and the drive reports Operation Enabled. With [`MasterConfig::sync_counter`]
//! the SYNC carries a counter that the drives echo in the statusword, so a late answer to an
//! older SYNC is stale.
//!
//! Safety latch: a drive fault, a non-zero EMCY, a lost heartbeat, lost feedback
//! ([`MasterConfig::feedback_loss_cycles`] cycles in a row without a fresh TPDO), an unexpected
//! NMT state (or an error frame) quick-stops every drive on this bus and disarms. Nothing
//! re-enables itself: the operator calls [`DriveMaster::fault_reset`] (if a drive is in Fault)
//! and [`DriveMaster::arm`] again.

use crate::Frame;
use crate::Instant;
use crate::cia301::{
    AbortCode, Address, COB_ID_INVALID, CobKind, Emcy, Expedited, Heartbeat, MapEntry, Nmt,
    NmtCommand, NmtState, NodeId, SdoResponse, Sync, classify,
};
use crate::cia402::{MODE_CST, State, cw, next_controlword_to_enable, obj};
use crate::protocol::{Cia402Cst, Rpdo1, permille_to_torque, torque_to_permille};
use crate::sdo::{SdoClient, SdoOutcome};
use crate::time::earliest;
use std::collections::VecDeque;
use thiserror::Error;

/// One drive on this bus as the host expects it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DriveSetup {
    pub node: NodeId,
    /// Rated torque 0x6076 the host scales with, mNm; configuration fails if the drive's differs.
    pub rated_torque_mnm: u32,
    /// Written to 0x6072 and applied on the host too, per mille.
    pub max_torque_permille: u16,
    /// Encoder counts per motor revolution, for [`MasterEvent::Feedback`] in radians.
    pub counts_per_rev: u32,
}

/// Configuration of one bus.
#[derive(Clone, Debug, PartialEq)]
pub struct MasterConfig {
    pub drives: Vec<DriveSetup>,
    /// SYNC period, also written to 0x1006, µs.
    pub cycle_us: u32,
    /// Heartbeat producer time written to 0x1017, ms.
    pub heartbeat_producer_ms: u16,
    /// A drive is lost when no heartbeat arrives for this long, µs.
    pub heartbeat_timeout_us: u64,
    /// Boot-up must arrive within this long of the reset, µs.
    pub boot_timeout_us: u64,
    /// SDO answers must arrive within this long, µs.
    pub sdo_timeout_us: u64,
    /// `Some(brs)`: PDOs as CAN FD, and TPDO1 carries velocity actual too (12 bytes).
    pub fd: Option<bool>,
    /// `Some(overflow)`: SYNC carries the CiA 301 counter, 1..=overflow (the producer's 0x1019;
    /// a multiple of 4 in 4..=240), and a TPDO counts as feedback of the last SYNC only if its
    /// statusword bits 14-15 (manufacturer specific) echo that counter modulo 4. This is how
    /// a steady TPDO delay shows: the answer of an older SYNC is stale, not fresh. Needs drives
    /// that echo the counter ([`crate::drive::VirtualDrive`] does); `None` (the default):
    /// an empty SYNC, and any TPDO after a SYNC is its answer.
    pub sync_counter: Option<u8>,
    /// PDO watchdog: a drive is lost when this many cycles in a row end without its fresh
    /// TPDO (a drive that keeps its heartbeat but no longer answers SYNC, or a dead one long
    /// before its heartbeat times out). Counted only while the drive is Operational and after
    /// its first TPDO, so boot does not trip it; a late (or, with `sync_counter`, stale) answer
    /// is a miss, a fresh one restarts the count. 0 = off, the default of [`MasterConfig::new`]
    /// (for test programs that provoke the other causes one by one, e.g. heartbeat loss of a
    /// silent drive); the bridge turns it on by default ([`DEFAULT_FEEDBACK_LOSS_CYCLES`]).
    pub feedback_loss_cycles: u32,
}

/// Consecutive cycles without fresh feedback that the bridge treats as a lost drive by
/// default: 10 ms at 1 kHz, so a drive that answers late once or twice does not trip.
pub const DEFAULT_FEEDBACK_LOSS_CYCLES: u32 = 10;

impl MasterConfig {
    /// 1 kHz, heartbeat 100 ms with a 250 ms timeout, 1 s boot and 50 ms SDO timeouts, no
    /// feedback-loss watchdog.
    pub fn new(drives: Vec<DriveSetup>) -> Self {
        MasterConfig {
            drives,
            cycle_us: 1000,
            heartbeat_producer_ms: 100,
            heartbeat_timeout_us: 250_000,
            boot_timeout_us: 1_000_000,
            sdo_timeout_us: 50_000,
            fd: None,
            sync_counter: None,
            feedback_loss_cycles: 0,
        }
    }
}

/// A configuration the master refuses.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum MasterConfigError {
    #[error("master config `{field}`: {why}")]
    Field { field: &'static str, why: String },
    #[error("drive {index} (node {node}) `{field}`: {why}")]
    Drive {
        index: usize,
        node: u8,
        field: &'static str,
        why: &'static str,
    },
}

/// Where a drive is in the boot sequence.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Phase {
    Idle,
    WaitBoot,
    Configuring,
    Configured,
    Operational,
    Failed,
}

/// Why configuring a drive failed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ConfigFailure {
    BootTimeout,
    SdoAbort {
        addr: Address,
        code: AbortCode,
    },
    SdoTimeout {
        addr: Address,
    },
    RatedTorqueMismatch {
        expected_mnm: u32,
        drive_mnm: u32,
    },
    /// A read-back after a write gave another value (e.g. 0x6061 is not 10).
    ReadBack {
        addr: Address,
        expected: u32,
        got: u32,
    },
}

/// Why the safety latch tripped.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StopCause {
    DriveFault,
    Emergency(u16),
    HeartbeatLost,
    /// [`MasterConfig::feedback_loss_cycles`] cycles in a row without a fresh TPDO.
    FeedbackLost,
    UnexpectedNmtState(NmtState),
    /// The caller asked for it ([`DriveMaster::quick_stop`]).
    Commanded,
    /// The controller reported an error frame (class in the frame id).
    BusError(u16),
}

/// Feedback of one drive from one TPDO1.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Feedback {
    /// Index of the drive in [`MasterConfig::drives`].
    pub drive: usize,
    pub node: NodeId,
    /// When the TPDO arrived (the `now` of `handle_frame`).
    pub at: Instant,
    /// The `now` of the [`DriveMaster::cycle`] whose SYNC this TPDO answers: `at - sync_at`
    /// is the command-to-feedback round trip.
    pub sync_at: Instant,
    pub statusword: u16,
    pub state: Option<State>,
    pub torque_permille: i16,
    pub torque_nm: f64,
    pub position_counts: i32,
    /// Motor position, rad.
    pub position_rad: f64,
    /// Velocity actual in counts/s, CAN FD layout only.
    pub velocity_counts_per_s: Option<i32>,
    /// With [`MasterConfig::sync_counter`]: the echoed counter modulo 4, and whether it names
    /// an older SYNC than the last one sent (then `sync_at` is that older SYNC's time, or the
    /// last one's if it is more than 3 SYNCs old).
    pub sync_echo: Option<u8>,
    pub stale: bool,
}

/// What the master reports.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum MasterEvent {
    BootUp {
        node: NodeId,
    },
    Configured {
        node: NodeId,
    },
    ConfigFailed {
        node: NodeId,
        why: ConfigFailure,
    },
    /// Every drive configured and started (NMT start sent).
    AllOperational,
    StateChanged {
        node: NodeId,
        from: Option<State>,
        to: Option<State>,
    },
    Feedback(Feedback),
    Emergency(Emcy),
    HeartbeatLost {
        node: NodeId,
    },
    HeartbeatRestored {
        node: NodeId,
    },
    /// [`MasterConfig::feedback_loss_cycles`] cycles in a row ended without a fresh TPDO from
    /// this drive (a [`MasterEvent::SafetyStop`] follows).
    FeedbackLost {
        node: NodeId,
    },
    /// A fresh TPDO arrived again after [`MasterEvent::FeedbackLost`] (nothing re-arms).
    FeedbackRestored {
        node: NodeId,
    },
    /// The safety latch tripped: every drive gets quick stop, arming is cleared.
    SafetyStop {
        node: Option<NodeId>,
        cause: StopCause,
    },
}

/// Per-drive error counters.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct DriveErrors {
    pub emergencies: u32,
    pub heartbeat_losses: u32,
    /// Times the feedback-loss watchdog tripped on this drive.
    pub feedback_losses: u32,
    /// Cycles that ended without a TPDO from this drive (answering that cycle's SYNC, when
    /// [`MasterConfig::sync_counter`] is on).
    pub missed_feedback: u64,
    /// TPDOs whose SYNC counter echo named an older SYNC (with [`MasterConfig::sync_counter`]).
    pub stale_feedback: u64,
    /// Frames from this drive that did not decode.
    pub bad_frames: u64,
    pub sdo_aborts: u32,
    pub sdo_timeouts: u32,
    pub commands_clamped: u64,
    pub commands_rejected: u64,
}

/// A refused arm request.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Error)]
pub enum ArmError {
    #[error("node {0} is not operational")]
    NotOperational(u8),
    #[error("node {0} is in fault; fault reset first")]
    Faulted(u8),
    #[error("node {0} has no heartbeat")]
    HeartbeatLost(u8),
    #[error("node {0} sends no feedback (no fresh TPDO since its feedback was lost)")]
    FeedbackLost(u8),
}

/// A refused torque command (the drive then gets zero torque).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Error)]
pub enum CommandError {
    #[error("no drive with index {0}")]
    UnknownDrive(usize),
    #[error("torque command for drive {0} is not finite")]
    NonFinite(usize),
}

/// Result of a torque command.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TorqueOutcome {
    pub permille: i16,
    pub clamped: bool,
}

#[derive(Clone, Copy, Debug)]
enum Step {
    CheckRated,
    Write(Address, u32, u8),
    /// Read back and compare.
    Expect(Address, u32),
}

struct DriveCtx {
    setup: DriveSetup,
    proto: Cia402Cst,
    phase: Phase,
    sdo: SdoClient,
    steps: Vec<Step>,
    step: usize,
    state: Option<State>,
    last_hb: Option<Instant>,
    hb_lost: bool,
    fresh: bool,
    /// A TPDO arrived since the last start (the feedback-loss watchdog runs from then on).
    seen_tpdo: bool,
    /// Cycles in a row that ended without a fresh TPDO.
    missed_run: u32,
    fb_lost: bool,
    permille: i16,
    fault_reset: bool,
    errors: DriveErrors,
}

const EVENTS: usize = 256;

/// Statusword bits 14-15 carry the SYNC counter echo (see [`MasterConfig::sync_counter`]).
pub const SYNC_ECHO_SHIFT: u32 = 14;

/// The host core for one bus of CiA 402 drives.
pub struct DriveMaster {
    cfg: MasterConfig,
    drives: Vec<DriveCtx>,
    by_node: [u8; 128],
    boot_deadline: Option<Instant>,
    armed: bool,
    /// Armed, but walked no further than Switched On.
    hold_switched_on: bool,
    quick_stop: bool,
    cycles: u64,
    last_cycle: Instant,
    /// A SYNC went out whose cycle [`DriveMaster::close_cycle`] has not counted yet.
    cycle_open: bool,
    /// Counter of the last SYNC sent (0: none yet, or no counter).
    sync_counter: u8,
    /// `now` of the last four SYNCs, by counter modulo 4.
    sync_times: [Instant; 4],
    tx: VecDeque<Frame>,
    tx_dropped: u64,
    bus_errors: u64,
    events: VecDeque<MasterEvent>,
    events_dropped: u64,
}

/// The controlword that moves a drive in `state` one step towards Switched On, and keeps it
/// there.
fn next_controlword_to_switched_on(state: State) -> u16 {
    match state {
        State::SwitchOnDisabled => cw::SHUTDOWN,
        State::ReadyToSwitchOn | State::SwitchedOn => cw::SWITCH_ON,
        State::OperationEnabled => cw::DISABLE_OPERATION,
        State::NotReadyToSwitchOn
        | State::QuickStopActive
        | State::FaultReactionActive
        | State::Fault => cw::DISABLE_VOLTAGE,
    }
}

fn a(index: u16, sub: u8) -> Address {
    Address { index, sub }
}

fn steps_for(s: &DriveSetup, cfg: &MasterConfig) -> Vec<Step> {
    let n = s.node.get() as u32;
    let w = |i, sub, v, len| Step::Write(a(i, sub), v, len);
    let mut tpdo = vec![
        MapEntry::new(obj::STATUSWORD, 0, 16),
        MapEntry::new(obj::TORQUE_ACTUAL, 0, 16),
        MapEntry::new(obj::POSITION_ACTUAL, 0, 32),
    ];
    if cfg.fd.is_some() {
        tpdo.push(MapEntry::new(obj::VELOCITY_ACTUAL, 0, 32));
    }
    let mut v = vec![
        Step::CheckRated,
        w(obj::MODES_OF_OPERATION, 0, MODE_CST as u8 as u32, 1),
        Step::Expect(a(obj::MODES_DISPLAY, 0), MODE_CST as u8 as u32),
        w(obj::MAX_TORQUE, 0, s.max_torque_permille as u32, 2),
        w(0x1006, 0, cfg.cycle_us, 4),
        w(0x1017, 0, cfg.heartbeat_producer_ms as u32, 2),
        // RPDO1: invalidate, map controlword + target torque, synchronous, validate.
        w(0x1400, 1, COB_ID_INVALID | (0x200 + n), 4),
        w(0x1600, 0, 0, 1),
        w(
            0x1600,
            1,
            MapEntry::new(obj::CONTROLWORD, 0, 16).to_u32(),
            4,
        ),
        w(
            0x1600,
            2,
            MapEntry::new(obj::TARGET_TORQUE, 0, 16).to_u32(),
            4,
        ),
        w(0x1600, 0, 2, 1),
        w(0x1400, 2, 1, 1),
        w(0x1400, 1, 0x200 + n, 4),
        // TPDO1: invalidate, map, every SYNC, validate.
        w(0x1800, 1, COB_ID_INVALID | (0x180 + n), 4),
        w(0x1A00, 0, 0, 1),
    ];
    for (i, m) in tpdo.iter().enumerate() {
        v.push(w(0x1A00, i as u8 + 1, m.to_u32(), 4));
    }
    v.push(w(0x1A00, 0, tpdo.len() as u32, 1));
    v.push(w(0x1800, 2, 1, 1));
    v.push(w(0x1800, 1, 0x180 + n, 4));
    v
}

impl DriveMaster {
    /// Checks the configuration (unique node ids, positive rates and scales) and builds the
    /// SDO configuration scripts; nothing is sent before [`start`](Self::start).
    pub fn new(cfg: MasterConfig) -> Result<Self, MasterConfigError> {
        let field = |field, why: &str| MasterConfigError::Field {
            field,
            why: why.to_string(),
        };
        if cfg.drives.is_empty() {
            return Err(field("drives", "at least one drive is needed"));
        }
        if cfg.drives.len() > 127 {
            return Err(field("drives", "at most 127 drives on one bus"));
        }
        if cfg.cycle_us == 0 {
            return Err(field("cycle_us", "must be positive"));
        }
        if cfg.heartbeat_producer_ms == 0 {
            return Err(field("heartbeat_producer_ms", "must be positive"));
        }
        if cfg.heartbeat_timeout_us <= cfg.heartbeat_producer_ms as u64 * 1000 {
            return Err(field(
                "heartbeat_timeout_us",
                "must exceed the producer time (heartbeat_producer_ms)",
            ));
        }
        if cfg.sdo_timeout_us == 0 || cfg.boot_timeout_us == 0 {
            return Err(field("sdo_timeout_us/boot_timeout_us", "must be positive"));
        }
        if let Some(o) = cfg.sync_counter
            && (!(4..=240).contains(&o) || o % 4 != 0)
        {
            // A multiple of 4 keeps the echoed counter modulo 4 continuous across the wrap.
            return Err(field("sync_counter", "must be a multiple of 4 in 4..=240"));
        }
        let mut by_node = [u8::MAX; 128];
        let mut drives = Vec::with_capacity(cfg.drives.len());
        for (index, s) in cfg.drives.iter().enumerate() {
            let node = s.node.get();
            let bad = |field, why| MasterConfigError::Drive {
                index,
                node,
                field,
                why,
            };
            if by_node[node as usize] != u8::MAX {
                return Err(bad("node", "node id used twice"));
            }
            by_node[node as usize] = index as u8;
            if s.rated_torque_mnm == 0 {
                return Err(bad("rated_torque_mnm", "must be positive"));
            }
            if s.max_torque_permille > i16::MAX as u16 {
                return Err(bad("max_torque_permille", "exceeds 32767"));
            }
            let proto = Cia402Cst::new(
                s.node,
                s.rated_torque_mnm as f64 / 1000.0,
                s.max_torque_permille,
                s.counts_per_rev,
                cfg.fd,
            )
            .map_err(|_| bad("counts_per_rev", "must be positive"))?;
            drives.push(DriveCtx {
                setup: *s,
                proto,
                phase: Phase::Idle,
                sdo: SdoClient::new(s.node, cfg.sdo_timeout_us),
                steps: steps_for(s, &cfg),
                step: 0,
                state: None,
                last_hb: None,
                hb_lost: false,
                fresh: false,
                seen_tpdo: false,
                missed_run: 0,
                fb_lost: false,
                permille: 0,
                fault_reset: false,
                errors: DriveErrors::default(),
            });
        }
        let n = drives.len();
        Ok(DriveMaster {
            cfg,
            drives,
            by_node,
            boot_deadline: None,
            armed: false,
            hold_switched_on: false,
            quick_stop: false,
            cycles: 0,
            last_cycle: Instant::ZERO,
            cycle_open: false,
            sync_counter: 0,
            sync_times: [Instant::ZERO; 4],
            tx: VecDeque::with_capacity(4 * n + 16),
            tx_dropped: 0,
            bus_errors: 0,
            events: VecDeque::with_capacity(EVENTS),
            events_dropped: 0,
        })
    }

    // ------------------------------------------------------------ operator commands

    /// Resets every drive (NMT reset node) and starts the boot sequence.
    pub fn start(&mut self, now: Instant) {
        self.armed = false;
        self.hold_switched_on = false;
        self.quick_stop = false;
        for i in 0..self.drives.len() {
            let d = &mut self.drives[i];
            d.phase = Phase::WaitBoot;
            d.state = None;
            d.last_hb = None;
            d.hb_lost = false;
            d.fresh = false;
            d.seen_tpdo = false;
            d.missed_run = 0;
            d.fb_lost = false;
            d.step = 0;
            let node = d.setup.node.get();
            self.push_tx(
                Nmt {
                    command: NmtCommand::ResetNode,
                    target: node,
                }
                .encode(),
            );
        }
        self.boot_deadline = Some(now.add_micros(self.cfg.boot_timeout_us));
        self.cycle_open = false;
    }

    /// Walks every drive to Operation Enabled over the next cycles. Refused unless every drive
    /// is operational, has a heartbeat and is not in Fault.
    pub fn arm(&mut self) -> Result<(), ArmError> {
        self.check_armable()?;
        self.armed = true;
        self.hold_switched_on = false;
        self.quick_stop = false;
        Ok(())
    }

    /// As [`arm`](Self::arm), but walks every drive only to Switched On and holds it there
    /// with zero torque (a drive already further is sent "disable operation", one in Quick
    /// Stop Active "disable voltage" first) until [`enable_operation`](Self::enable_operation).
    pub fn arm_to_switched_on(&mut self) -> Result<(), ArmError> {
        self.check_armable()?;
        self.armed = true;
        self.hold_switched_on = true;
        self.quick_stop = false;
        Ok(())
    }

    /// Completes an [`arm_to_switched_on`](Self::arm_to_switched_on): the walk goes on to
    /// Operation Enabled. Does nothing unless armed.
    pub fn enable_operation(&mut self) {
        if self.armed {
            self.hold_switched_on = false;
        }
    }

    fn check_armable(&self) -> Result<(), ArmError> {
        for d in &self.drives {
            let node = d.setup.node.get();
            if d.phase != Phase::Operational {
                return Err(ArmError::NotOperational(node));
            }
            if d.hb_lost {
                return Err(ArmError::HeartbeatLost(node));
            }
            if d.fb_lost {
                return Err(ArmError::FeedbackLost(node));
            }
            if matches!(d.state, Some(State::Fault | State::FaultReactionActive)) {
                return Err(ArmError::Faulted(node));
            }
        }
        Ok(())
    }

    /// Disables every drive ("disable voltage"): zero torque, Switch On Disabled.
    pub fn disarm(&mut self) {
        self.armed = false;
        self.hold_switched_on = false;
        self.quick_stop = false;
    }

    /// Quick stop on every drive; stays latched until the next [`arm`](Self::arm).
    pub fn quick_stop(&mut self) {
        self.trip(None, StopCause::Commanded);
    }

    /// Sends a fault reset (rising edge of controlword bit 7) to every drive in Fault.
    /// Does not arm.
    pub fn fault_reset(&mut self) {
        for d in &mut self.drives {
            if d.state == Some(State::Fault) {
                d.fault_reset = true;
            }
        }
    }

    /// Sets the torque command of drive `drive` in Nm at the motor, used from the next
    /// [`cycle`](Self::cycle). Non-finite commands are refused and zero is sent instead.
    pub fn set_torque(&mut self, drive: usize, nm: f64) -> Result<TorqueOutcome, CommandError> {
        let d = self
            .drives
            .get_mut(drive)
            .ok_or(CommandError::UnknownDrive(drive))?;
        match torque_to_permille(nm, d.proto.rated_torque_nm, d.setup.max_torque_permille) {
            Ok((permille, clamped)) => {
                d.permille = permille;
                if clamped {
                    d.errors.commands_clamped += 1;
                }
                Ok(TorqueOutcome { permille, clamped })
            }
            Err(_) => {
                d.permille = 0;
                d.errors.commands_rejected += 1;
                Err(CommandError::NonFinite(drive))
            }
        }
    }

    /// Ends the cycle of the last SYNC: counts each operational drive that did not answer it
    /// ([`DriveErrors::missed_feedback`]) and runs the feedback-loss watchdog, which may trip
    /// the latch. [`cycle`](Self::cycle) calls it first; a caller with several buses calls it
    /// on every bus before any bus's `cycle`, so a trip on one bus reaches the RPDOs of all
    /// buses in the same cycle. A second call before the next SYNC does nothing.
    pub fn close_cycle(&mut self) {
        if !self.cycle_open {
            return;
        }
        self.cycle_open = false;
        let limit = self.cfg.feedback_loss_cycles;
        for i in 0..self.drives.len() {
            let d = &mut self.drives[i];
            if d.phase != Phase::Operational {
                continue;
            }
            if d.fresh {
                d.fresh = false;
                continue;
            }
            d.errors.missed_feedback += 1;
            if !d.seen_tpdo {
                continue;
            }
            d.missed_run = d.missed_run.saturating_add(1);
            if limit > 0 && d.missed_run >= limit && !d.fb_lost {
                d.fb_lost = true;
                d.errors.feedback_losses += 1;
                let node = d.setup.node;
                self.push_event(MasterEvent::FeedbackLost { node });
                self.trip(Some(node), StopCause::FeedbackLost);
            }
        }
    }

    /// One control cycle: [`close_cycle`](Self::close_cycle), then an RPDO1 per operational
    /// drive, then SYNC.
    pub fn cycle(&mut self, now: Instant) {
        self.close_cycle();
        let mut any = false;
        for i in 0..self.drives.len() {
            let d = &mut self.drives[i];
            if d.phase != Phase::Operational {
                continue;
            }
            any = true;
            d.fresh = false;
            let state = d.state;
            let controlword = if d.fault_reset {
                d.fault_reset = false;
                cw::FAULT_RESET
            } else if self.quick_stop {
                cw::QUICK_STOP
            } else if self.armed && self.hold_switched_on {
                state.map_or(cw::DISABLE_VOLTAGE, next_controlword_to_switched_on)
            } else if self.armed {
                state.map_or(cw::DISABLE_VOLTAGE, next_controlword_to_enable)
            } else {
                cw::DISABLE_VOLTAGE
            };
            let enabled =
                self.armed && !self.hold_switched_on && state == Some(State::OperationEnabled);
            let rpdo = Rpdo1 {
                controlword,
                target_torque: if enabled { d.permille } else { 0 },
            };
            let f = rpdo.encode(d.setup.node, self.cfg.fd);
            self.push_tx(f);
        }
        if any {
            let counter = self.cfg.sync_counter.map(|o| {
                self.sync_counter = if self.sync_counter >= o {
                    1
                } else {
                    self.sync_counter + 1
                };
                self.sync_times[(self.sync_counter & 3) as usize] = now;
                self.sync_counter
            });
            self.push_tx(Sync { counter }.encode());
            self.cycles += 1;
            self.last_cycle = now;
            self.cycle_open = true;
        }
    }

    // ------------------------------------------------------------ queries

    pub fn is_armed(&self) -> bool {
        self.armed
    }
    pub fn is_quick_stopped(&self) -> bool {
        self.quick_stop
    }
    /// Every drive configured and started.
    pub fn all_operational(&self) -> bool {
        self.drives.iter().all(|d| d.phase == Phase::Operational)
    }
    /// Every drive reports Operation Enabled.
    pub fn all_enabled(&self) -> bool {
        self.drives
            .iter()
            .all(|d| d.state == Some(State::OperationEnabled))
    }
    pub fn phase(&self, drive: usize) -> Option<Phase> {
        self.drives.get(drive).map(|d| d.phase)
    }
    /// Last power state the drive reported.
    pub fn drive_state(&self, drive: usize) -> Option<State> {
        self.drives.get(drive).and_then(|d| d.state)
    }
    pub fn errors(&self, drive: usize) -> Option<DriveErrors> {
        self.drives.get(drive).map(|d| d.errors)
    }
    /// Microseconds since the drive's last heartbeat.
    pub fn heartbeat_age_us(&self, drive: usize, now: Instant) -> Option<u64> {
        self.drives
            .get(drive)
            .and_then(|d| d.last_hb)
            .map(|t| now.micros_since(t))
    }
    /// Error frames seen on this bus.
    pub fn bus_errors(&self) -> u64 {
        self.bus_errors
    }
    /// The worst-case load of this bus's cyclic traffic at `bitrate`, for a load ceiling check.
    pub fn bus_layout(&self, bitrate: crate::busload::Bitrate) -> crate::busload::BusLayout {
        let fd = self.cfg.fd.is_some();
        crate::busload::BusLayout {
            bitrate,
            drives: self.drives.len(),
            cycle_hz: 1e6 / self.cfg.cycle_us as f64,
            rpdo_len: Rpdo1::LEN,
            tpdo_len: if fd {
                crate::protocol::Tpdo1::LEN_WITH_VELOCITY
            } else {
                crate::protocol::Tpdo1::LEN
            },
            heartbeat_ms: self.cfg.heartbeat_producer_ms as u32,
        }
    }
    /// Frames lost because the caller did not drain [`poll_transmit`](Self::poll_transmit).
    pub fn tx_dropped(&self) -> u64 {
        self.tx_dropped
    }
    /// Events lost because the caller did not poll (bounded queue).
    pub fn events_dropped(&self) -> u64 {
        self.events_dropped
    }
    pub fn config(&self) -> &MasterConfig {
        &self.cfg
    }

    // ------------------------------------------------------------ sans-IO interface

    pub fn poll_transmit(&mut self) -> Option<Frame> {
        self.tx.pop_front()
    }

    pub fn poll_event(&mut self) -> Option<MasterEvent> {
        self.events.pop_front()
    }

    /// The earliest instant at which [`handle_timeout`](Self::handle_timeout) has work.
    pub fn poll_timeout(&self) -> Option<Instant> {
        let mut t = None;
        if self.drives.iter().any(|d| d.phase == Phase::WaitBoot) {
            t = self.boot_deadline;
        }
        for d in &self.drives {
            t = earliest(t, d.sdo.deadline());
            if d.phase == Phase::Operational && !d.hb_lost {
                let hb = d
                    .last_hb
                    .map(|h| h.add_micros(self.cfg.heartbeat_timeout_us));
                t = earliest(t, hb);
            }
        }
        t
    }

    /// Boot, SDO and heartbeat timeouts.
    pub fn handle_timeout(&mut self, now: Instant) {
        if let Some(b) = self.boot_deadline
            && now >= b
        {
            self.boot_deadline = None;
            for i in 0..self.drives.len() {
                if self.drives[i].phase == Phase::WaitBoot {
                    self.fail(i, ConfigFailure::BootTimeout);
                }
            }
        }
        for i in 0..self.drives.len() {
            if let Some((abort, SdoOutcome::TimedOut { addr })) =
                self.drives[i].sdo.handle_timeout(now)
            {
                self.push_tx(abort);
                self.drives[i].errors.sdo_timeouts += 1;
                self.fail(i, ConfigFailure::SdoTimeout { addr });
            }
            let d = &mut self.drives[i];
            let timeout = self.cfg.heartbeat_timeout_us;
            if d.phase == Phase::Operational
                && !d.hb_lost
                && d.last_hb.is_some_and(|h| now >= h.add_micros(timeout))
            {
                d.hb_lost = true;
                d.errors.heartbeat_losses += 1;
                let node = d.setup.node;
                self.push_event(MasterEvent::HeartbeatLost { node });
                self.trip(Some(node), StopCause::HeartbeatLost);
            }
        }
    }

    /// Feeds a received frame. Frames of nodes not on this bus are ignored.
    pub fn handle_frame(&mut self, now: Instant, f: &Frame) {
        if f.is_error() {
            // Bus errors (error passive, bus-off, ...) may have cost frames of any drive.
            self.bus_errors += 1;
            self.trip(None, StopCause::BusError(f.id()));
            return;
        }
        if !f.is_data() {
            return;
        }
        let (kind, node) = match classify(f.id()) {
            CobKind::Heartbeat(n) => (0, n),
            CobKind::Emcy(n) => (1, n),
            CobKind::SdoTx(n) => (2, n),
            CobKind::Tpdo(1, n) => (3, n),
            _ => return,
        };
        let idx = self.by_node[node as usize & 0x7F];
        if idx == u8::MAX {
            return;
        }
        let i = idx as usize;
        match kind {
            0 => match Heartbeat::decode(f) {
                Ok(hb) => self.on_heartbeat(now, i, hb.state),
                Err(_) => self.drives[i].errors.bad_frames += 1,
            },
            1 => match Emcy::decode(f) {
                Ok(e) => self.on_emcy(i, e),
                Err(_) => self.drives[i].errors.bad_frames += 1,
            },
            2 => match SdoResponse::decode(f) {
                Ok((_, r)) => self.on_sdo(now, i, &r),
                Err(_) => self.drives[i].errors.bad_frames += 1,
            },
            _ => self.on_tpdo(now, i, f),
        }
    }

    // ------------------------------------------------------------ internals

    fn push_tx(&mut self, f: Frame) {
        // Sized for one cycle plus boot traffic; never grows.
        if self.tx.len() < self.tx.capacity() {
            self.tx.push_back(f);
        } else {
            self.tx_dropped += 1;
        }
    }

    fn push_event(&mut self, e: MasterEvent) {
        if self.events.len() < EVENTS {
            self.events.push_back(e);
        } else {
            self.events_dropped += 1;
        }
    }

    fn trip(&mut self, node: Option<NodeId>, cause: StopCause) {
        let was = self.quick_stop && !self.armed;
        self.armed = false;
        self.hold_switched_on = false;
        self.quick_stop = true;
        if !was || cause == StopCause::Commanded {
            self.push_event(MasterEvent::SafetyStop { node, cause });
        }
    }

    fn fail(&mut self, i: usize, why: ConfigFailure) {
        let d = &mut self.drives[i];
        d.phase = Phase::Failed;
        let node = d.setup.node;
        self.push_event(MasterEvent::ConfigFailed { node, why });
    }

    fn on_heartbeat(&mut self, now: Instant, i: usize, state: NmtState) {
        let d = &mut self.drives[i];
        d.last_hb = Some(now);
        let node = d.setup.node;
        if d.hb_lost {
            d.hb_lost = false;
            self.push_event(MasterEvent::HeartbeatRestored { node });
        }
        let d = &mut self.drives[i];
        match (d.phase, state) {
            (Phase::WaitBoot, NmtState::BootUp) => {
                d.phase = Phase::Configuring;
                d.step = 0;
                self.push_event(MasterEvent::BootUp { node });
                self.next_step(now, i);
            }
            (Phase::Operational, NmtState::Operational) => {}
            (Phase::Operational, s) => {
                // Rebooted or stopped behind our back.
                self.trip(Some(node), StopCause::UnexpectedNmtState(s));
            }
            _ => {}
        }
    }

    fn on_emcy(&mut self, i: usize, e: Emcy) {
        self.drives[i].errors.emergencies += 1;
        self.push_event(MasterEvent::Emergency(e));
        if e.error_code != crate::cia301::emcy_code::NO_ERROR {
            self.trip(Some(e.node), StopCause::Emergency(e.error_code));
        }
    }

    fn on_sdo(&mut self, now: Instant, i: usize, r: &SdoResponse) {
        let Some(out) = self.drives[i].sdo.handle_response(r) else {
            return;
        };
        if self.drives[i].phase != Phase::Configuring {
            return;
        }
        let step = self.drives[i].steps.get(self.drives[i].step).copied();
        match (out, step) {
            (SdoOutcome::Aborted { addr, code }, _) => {
                self.drives[i].errors.sdo_aborts += 1;
                self.fail(i, ConfigFailure::SdoAbort { addr, code });
            }
            (SdoOutcome::Read { data, .. }, Some(Step::CheckRated)) => {
                let expected = self.drives[i].setup.rated_torque_mnm;
                if data.value() != expected {
                    let why = ConfigFailure::RatedTorqueMismatch {
                        expected_mnm: expected,
                        drive_mnm: data.value(),
                    };
                    self.fail(i, why);
                } else {
                    self.drives[i].step += 1;
                    self.next_step(now, i);
                }
            }
            (SdoOutcome::Read { addr, data }, Some(Step::Expect(_, expected))) => {
                if data.value() != expected {
                    let got = data.value();
                    self.fail(
                        i,
                        ConfigFailure::ReadBack {
                            addr,
                            expected,
                            got,
                        },
                    );
                } else {
                    self.drives[i].step += 1;
                    self.next_step(now, i);
                }
            }
            (SdoOutcome::Written { .. }, Some(Step::Write(..))) => {
                self.drives[i].step += 1;
                self.next_step(now, i);
            }
            _ => {}
        }
    }

    fn next_step(&mut self, now: Instant, i: usize) {
        let d = &mut self.drives[i];
        let frame = match d.steps.get(d.step).copied() {
            Some(Step::CheckRated) => d.sdo.read(now, a(obj::RATED_TORQUE, 0)),
            Some(Step::Expect(addr, _)) => d.sdo.read(now, addr),
            Some(Step::Write(addr, v, len)) => {
                d.sdo.write(now, addr, Expedited::from_value(v, len))
            }
            None => {
                d.phase = Phase::Configured;
                let node = d.setup.node;
                self.push_event(MasterEvent::Configured { node });
                self.start_if_all_configured(now);
                return;
            }
        };
        if let Ok(f) = frame {
            self.push_tx(f);
        }
    }

    fn start_if_all_configured(&mut self, now: Instant) {
        if !self.drives.iter().all(|d| d.phase == Phase::Configured) {
            return;
        }
        for i in 0..self.drives.len() {
            let d = &mut self.drives[i];
            d.phase = Phase::Operational;
            // Heartbeat supervision starts now; the first one is due a producer time later.
            d.last_hb = Some(now);
            d.fresh = false;
            let target = d.setup.node.get();
            self.push_tx(
                Nmt {
                    command: NmtCommand::Start,
                    target,
                }
                .encode(),
            );
        }
        self.cycles = 0;
        self.cycle_open = false;
        self.push_event(MasterEvent::AllOperational);
    }

    fn on_tpdo(&mut self, now: Instant, i: usize, f: &Frame) {
        let d = &mut self.drives[i];
        let t = match d.proto.decode_tpdo(f) {
            Ok(t) => t,
            Err(_) => {
                d.errors.bad_frames += 1;
                return;
            }
        };
        let (sync_echo, stale, sync_at) = match self.cfg.sync_counter {
            Some(_) => {
                let echo = (t.statusword >> SYNC_ECHO_SHIFT) as u8 & 3;
                let last = self.sync_counter & 3;
                // Up to 3 SYNCs back the time is known; older answers keep the last one's.
                let back = last.wrapping_sub(echo) & 3;
                let at = if back == 0 || self.cycles <= back as u64 {
                    self.last_cycle
                } else {
                    self.sync_times[echo as usize]
                };
                (Some(echo), back != 0, at)
            }
            None => (None, false, self.last_cycle),
        };
        let node = d.setup.node;
        d.seen_tpdo = true;
        let mut restored = false;
        if stale {
            d.errors.stale_feedback += 1;
        } else {
            d.fresh = true;
            d.missed_run = 0;
            restored = std::mem::replace(&mut d.fb_lost, false);
        }
        let state = State::from_statusword(t.statusword);
        let from = d.state;
        d.state = state;
        let fb = Feedback {
            drive: i,
            node,
            at: now,
            sync_at,
            statusword: t.statusword,
            state,
            torque_permille: t.torque_actual,
            torque_nm: permille_to_torque(t.torque_actual, d.proto.rated_torque_nm),
            position_counts: t.position,
            position_rad: t.position as f64 * core::f64::consts::TAU
                / d.setup.counts_per_rev as f64,
            velocity_counts_per_s: t.velocity,
            sync_echo,
            stale,
        };
        if restored {
            self.push_event(MasterEvent::FeedbackRestored { node });
        }
        if from != state {
            self.push_event(MasterEvent::StateChanged {
                node,
                from,
                to: state,
            });
            if matches!(state, Some(State::Fault | State::FaultReactionActive)) {
                self.trip(Some(node), StopCause::DriveFault);
            }
        }
        self.push_event(MasterEvent::Feedback(fb));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cia402::PowerStateMachine;

    /// From every state the drive can be armed in, the hold walk ends in Switched On and stays.
    #[test]
    fn switched_on_walk_ends_in_switched_on_from_any_armable_state() {
        let starts: [&[u16]; 5] = [
            &[],
            &[cw::SHUTDOWN],
            &[cw::SHUTDOWN, cw::SWITCH_ON],
            &[cw::SHUTDOWN, cw::SWITCH_ON, cw::ENABLE_OPERATION],
            &[
                cw::SHUTDOWN,
                cw::SWITCH_ON,
                cw::ENABLE_OPERATION,
                cw::QUICK_STOP,
            ],
        ];
        for path in starts {
            let mut psm = PowerStateMachine::new();
            psm.initialised();
            for &c in path {
                psm.on_controlword(c, 2);
            }
            let from = psm.state();
            for _ in 0..5 {
                psm.on_controlword(next_controlword_to_switched_on(psm.state()), 2);
            }
            assert_eq!(psm.state(), State::SwitchedOn, "from {from:?}");
        }
    }
}
