//! [`VirtualDrive`]: the sans-IO core of a CiA 402 servo drive emulator, one per joint.
//!
//! It speaks CiA 301 (boot-up, NMT, heartbeat, SDO server, PDOs, SYNC, EMCY) over its object
//! dictionary and runs the CiA 402 power state machine in cyclic synchronous torque mode. The
//! plant side is two calls: [`VirtualDrive::set_feedback`] (encoder position, velocity, measured
//! torque) and [`VirtualDrive::applied_torque_permille`] (the torque the power stage applies,
//! zero unless Operation Enabled in mode 10, clamped by 0x6072). Fault injection hooks make it
//! drop, delay or corrupt frames, drop only TPDOs or only heartbeats, fall silent like a bus-off
//! node, or raise a fault.
//!
//! A SYNC with the CiA 301 counter byte puts the counter modulo 4 in the manufacturer-specific
//! statusword bits 14-15 of the TPDO it triggers, so the master can tell which SYNC a TPDO
//! answers (see `MasterConfig::sync_counter`); an empty SYNC leaves them 0.
//!
//! Stop ramps (quick stop, fault reaction) are emulated as zero torque until the plant reports
//! standstill or `stop_timeout_us` passes; the plant model decides how the joint coasts.

use crate::Frame;
use crate::Instant;
use crate::cia301::{
    AbortCode, Address, COB_ID_INVALID, Emcy, Heartbeat, MapEntry, NmtCommand, NmtState, NodeId,
    SYNC_ID, SdoRequest, SdoResponse, emcy_code,
};
use crate::cia402::{MODE_CST, PowerStateMachine, State, obj, quick_stop_stays_active, sw};
use crate::frame::{FD_LENGTHS, fd_padded_len};
use crate::od::{Access, DataType, Entry, ObjectDictionary, OdError, Slot};
use crate::sdo::{ServerAction, serve};
use crate::time::earliest;
use std::collections::VecDeque;
use thiserror::Error;

/// Queue bound for transmit, delayed and event queues (no growth after construction).
const QUEUE: usize = 64;

/// Static configuration of one emulated drive.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DriveConfig {
    pub node_id: NodeId,
    /// Rated torque 0x6076 in mNm (the unit of 0x6071/0x6072/0x6077 is per mille of it).
    pub rated_torque_mnm: u32,
    /// Power-on value of max torque 0x6072, per mille.
    pub max_torque_permille: u16,
    /// Largest value an SDO write may give 0x6072 (the drive's peak rating), per mille.
    pub peak_torque_permille: u16,
    /// Power-on heartbeat producer time 0x1017 in ms (0 = off).
    pub heartbeat_ms: u16,
    /// `Some(brs)`: PDOs are sent as CAN FD frames and may map up to 64 bytes.
    pub fd: Option<bool>,
    /// SYNC is lost after this many communication cycle periods (0x1006) without one.
    pub sync_loss_cycles: u32,
    /// |velocity| (counts/s) at or below which a stop ramp counts as complete.
    pub standstill_counts_per_s: i32,
    /// A stop ramp (quick stop, fault reaction) ends after this long at the latest.
    pub stop_timeout_us: u64,
}

impl DriveConfig {
    /// Defaults: 0x6072 = 1000 per mille, peak 3000, heartbeat off until configured, classic
    /// CAN, SYNC loss after 3 cycles, stop ramps end at 10 counts/s or after 200 ms.
    pub fn new(node_id: NodeId, rated_torque_mnm: u32) -> Self {
        DriveConfig {
            node_id,
            rated_torque_mnm,
            max_torque_permille: 1000,
            peak_torque_permille: 3000,
            heartbeat_ms: 0,
            fd: None,
            sync_loss_cycles: 3,
            standstill_counts_per_s: 10,
            stop_timeout_us: 200_000,
        }
    }
}

/// A configuration the drive cannot run with.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum DriveConfigError {
    #[error("drive config field `{field}`: {why}")]
    Field {
        field: &'static str,
        why: &'static str,
    },
    #[error("object dictionary: {0}")]
    Od(#[from] OdError),
}

/// Feedback the plant gives the drive, sampled at each SYNC.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct PlantFeedback {
    /// Encoder position, counts (0x6064).
    pub position_counts: i32,
    /// Velocity, counts/s (0x606C).
    pub velocity_counts_per_s: i32,
    /// Measured torque per mille (0x6077); `None` reports the applied torque.
    pub torque_actual_permille: Option<i16>,
}

/// What happened inside the drive, for the plant and for logs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DriveEvent {
    /// NMT state change (`None` before power-on).
    Nmt {
        from: Option<NmtState>,
        to: NmtState,
    },
    /// Power state machine transition.
    State { from: State, to: State },
    /// A fault with its 0x603F error code.
    Fault { code: u16 },
    /// No SYNC within `sync_loss_cycles` cycle periods.
    SyncLost,
}

/// How an injected corruption changes a frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Corruption {
    /// Inverts every payload byte (id and length kept).
    FlipBits,
    /// Drops the last payload byte.
    Truncate,
}

/// Counters for tests and status reports.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct DriveStats {
    pub rx_frames: u64,
    pub tx_frames: u64,
    /// Frames removed by injection (drop, silent).
    pub tx_injected_drops: u64,
    pub rx_injected_drops: u64,
    /// Frames lost because a queue was full.
    pub queue_overflows: u64,
    pub rpdo_length_errors: u64,
    pub sdo_aborts: u64,
}

#[derive(Clone, Copy, Debug, Default)]
struct Injection {
    drop_tx: u32,
    drop_rx: u32,
    delay_tx_us: u64,
    silent: bool,
    drop_tpdo: u32,
    heartbeat_muted: bool,
    corrupt_tx: u32,
    corruption: Option<Corruption>,
}

/// A resolved PDO mapping: object slots and sizes, no lookups in the cycle.
#[derive(Clone, Copy, Debug)]
struct PdoMap {
    slots: [Option<(Slot, DataType)>; 8],
    bytes: usize,
}

impl PdoMap {
    const EMPTY: PdoMap = PdoMap {
        slots: [None; 8],
        bytes: 0,
    };
}

/// Slots of the objects the cycle touches.
#[derive(Clone, Copy, Debug)]
struct Slots {
    controlword: Slot,
    statusword: Slot,
    target_torque: Slot,
    max_torque: Slot,
    mode: Slot,
    mode_display: Slot,
    position: Slot,
    velocity: Slot,
    torque_actual: Slot,
    torque_demand: Slot,
    error_code: Slot,
    error_register: Slot,
    qs_option: Slot,
    fault_option: Slot,
    cycle_period: Slot,
    heartbeat: Slot,
    rpdo_cob: Slot,
    rpdo_type: Slot,
    rpdo_map: Slot,
    tpdo_cob: Slot,
    tpdo_type: Slot,
    tpdo_map: Slot,
}

const RPDO_COMM: u16 = 0x1400;
const RPDO_MAP: u16 = 0x1600;
const TPDO_COMM: u16 = 0x1800;
const TPDO_MAP: u16 = 0x1A00;

/// The emulated drive.
pub struct VirtualDrive {
    cfg: DriveConfig,
    od: ObjectDictionary,
    s: Slots,
    nmt: Option<NmtState>,
    psm: PowerStateMachine,
    rpdo: PdoMap,
    tpdo: PdoMap,
    rpdo_latch: Option<Frame>,
    tpdo_sync_count: u32,
    last_sync: Option<Instant>,
    /// Counter of the last SYNC modulo 4, echoed in statusword bits 14-15.
    sync_echo: u8,
    next_heartbeat: Option<Instant>,
    stop_since: Option<Instant>,
    feedback: PlantFeedback,
    applied: i16,
    tx: VecDeque<Frame>,
    delayed: VecDeque<(Instant, Frame)>,
    events: VecDeque<DriveEvent>,
    inj: Injection,
    stats: DriveStats,
}

fn build_od(cfg: &DriveConfig) -> Result<ObjectDictionary, OdError> {
    use Access::*;
    use DataType::*;
    let n = cfg.node_id.get() as i64;
    let mut e = vec![
        // 0x0192 = device profile 402, 0x0002 in the upper word = servo drive.
        Entry::new(0x1000, 0, U32, Const, 0x0002_0192),
        Entry::new(0x1001, 0, U8, Ro, 0),
        Entry::new(0x1006, 0, U32, Rw, 0),
        Entry::new(0x1017, 0, U16, Rw, cfg.heartbeat_ms as i64),
        Entry::new(0x1018, 0, U8, Const, 1),
        Entry::new(0x1018, 1, U32, Const, 0x0000_0CA1),
        Entry::new(RPDO_COMM, 0, U8, Const, 2),
        Entry::new(RPDO_COMM, 1, U32, Rw, 0x200 + n),
        Entry::new(RPDO_COMM, 2, U8, Rw, 1),
        Entry::new(RPDO_MAP, 0, U8, Rw, 2).range(0, 8),
        Entry::new(TPDO_COMM, 0, U8, Const, 2),
        Entry::new(TPDO_COMM, 1, U32, Rw, 0x180 + n),
        Entry::new(TPDO_COMM, 2, U8, Rw, 1).range(1, 240),
        Entry::new(TPDO_MAP, 0, U8, Rw, 3).range(0, 8),
        Entry::new(obj::ERROR_CODE, 0, U16, Ro, 0),
        Entry::new(obj::CONTROLWORD, 0, U16, Rw, 0).mappable(),
        Entry::new(obj::STATUSWORD, 0, U16, Ro, 0).mappable(),
        Entry::new(obj::QUICK_STOP_OPTION, 0, I16, Rw, 2).allowed(&[0, 1, 2, 3, 5, 6, 7]),
        Entry::new(obj::FAULT_REACTION_OPTION, 0, I16, Rw, 2).range(0, 2),
        Entry::new(obj::MODES_OF_OPERATION, 0, I8, Rw, 0)
            .allowed(&[0, MODE_CST as i64])
            .mappable(),
        Entry::new(obj::MODES_DISPLAY, 0, I8, Ro, 0).mappable(),
        Entry::new(obj::POSITION_ACTUAL, 0, I32, Ro, 0).mappable(),
        Entry::new(obj::VELOCITY_ACTUAL, 0, I32, Ro, 0).mappable(),
        Entry::new(obj::TARGET_TORQUE, 0, I16, Rw, 0).mappable(),
        // Not mappable: a PDO could otherwise raise it past the peak rating unchecked.
        Entry::new(obj::MAX_TORQUE, 0, U16, Rw, cfg.max_torque_permille as i64)
            .range(0, cfg.peak_torque_permille as i64),
        Entry::new(obj::TORQUE_DEMAND, 0, I16, Ro, 0).mappable(),
        Entry::new(obj::RATED_TORQUE, 0, U32, Ro, cfg.rated_torque_mnm as i64),
        Entry::new(obj::TORQUE_ACTUAL, 0, I16, Ro, 0).mappable(),
        // Bit 9: cyclic synchronous torque is the only supported mode.
        Entry::new(obj::SUPPORTED_MODES, 0, U32, Const, 1 << 9),
    ];
    let rpdo = [
        MapEntry::new(obj::CONTROLWORD, 0, 16),
        MapEntry::new(obj::TARGET_TORQUE, 0, 16),
    ];
    let tpdo = [
        MapEntry::new(obj::STATUSWORD, 0, 16),
        MapEntry::new(obj::TORQUE_ACTUAL, 0, 16),
        MapEntry::new(obj::POSITION_ACTUAL, 0, 32),
    ];
    for sub in 1..=8u8 {
        let r = rpdo.get(sub as usize - 1).map_or(0, |m| m.to_u32() as i64);
        let t = tpdo.get(sub as usize - 1).map_or(0, |m| m.to_u32() as i64);
        e.push(Entry::new(RPDO_MAP, sub, U32, Rw, r));
        e.push(Entry::new(TPDO_MAP, sub, U32, Rw, t));
    }
    ObjectDictionary::new(e)
}

fn slot(od: &ObjectDictionary, index: u16, sub: u8) -> Result<Slot, DriveConfigError> {
    od.slot(index, sub).ok_or(DriveConfigError::Field {
        field: "object dictionary",
        why: "internal object missing",
    })
}

impl VirtualDrive {
    /// A powered-off drive; call [`power_on`](Self::power_on) to boot it.
    pub fn new(cfg: DriveConfig) -> Result<Self, DriveConfigError> {
        if cfg.rated_torque_mnm == 0 {
            return Err(DriveConfigError::Field {
                field: "rated_torque_mnm",
                why: "must be positive",
            });
        }
        if cfg.max_torque_permille > cfg.peak_torque_permille {
            return Err(DriveConfigError::Field {
                field: "max_torque_permille",
                why: "exceeds peak_torque_permille",
            });
        }
        if cfg.peak_torque_permille > i16::MAX as u16 {
            return Err(DriveConfigError::Field {
                field: "peak_torque_permille",
                why: "exceeds 32767",
            });
        }
        if cfg.sync_loss_cycles == 0 {
            return Err(DriveConfigError::Field {
                field: "sync_loss_cycles",
                why: "must be at least 1",
            });
        }
        let od = build_od(&cfg)?;
        let s = Slots {
            controlword: slot(&od, obj::CONTROLWORD, 0)?,
            statusword: slot(&od, obj::STATUSWORD, 0)?,
            target_torque: slot(&od, obj::TARGET_TORQUE, 0)?,
            max_torque: slot(&od, obj::MAX_TORQUE, 0)?,
            mode: slot(&od, obj::MODES_OF_OPERATION, 0)?,
            mode_display: slot(&od, obj::MODES_DISPLAY, 0)?,
            position: slot(&od, obj::POSITION_ACTUAL, 0)?,
            velocity: slot(&od, obj::VELOCITY_ACTUAL, 0)?,
            torque_actual: slot(&od, obj::TORQUE_ACTUAL, 0)?,
            torque_demand: slot(&od, obj::TORQUE_DEMAND, 0)?,
            error_code: slot(&od, obj::ERROR_CODE, 0)?,
            error_register: slot(&od, 0x1001, 0)?,
            qs_option: slot(&od, obj::QUICK_STOP_OPTION, 0)?,
            fault_option: slot(&od, obj::FAULT_REACTION_OPTION, 0)?,
            cycle_period: slot(&od, 0x1006, 0)?,
            heartbeat: slot(&od, 0x1017, 0)?,
            rpdo_cob: slot(&od, RPDO_COMM, 1)?,
            rpdo_type: slot(&od, RPDO_COMM, 2)?,
            rpdo_map: slot(&od, RPDO_MAP, 0)?,
            tpdo_cob: slot(&od, TPDO_COMM, 1)?,
            tpdo_type: slot(&od, TPDO_COMM, 2)?,
            tpdo_map: slot(&od, TPDO_MAP, 0)?,
        };
        let mut d = VirtualDrive {
            cfg,
            od,
            s,
            nmt: None,
            psm: PowerStateMachine::new(),
            rpdo: PdoMap::EMPTY,
            tpdo: PdoMap::EMPTY,
            rpdo_latch: None,
            tpdo_sync_count: 0,
            last_sync: None,
            sync_echo: 0,
            next_heartbeat: None,
            stop_since: None,
            feedback: PlantFeedback::default(),
            applied: 0,
            tx: VecDeque::with_capacity(QUEUE),
            delayed: VecDeque::with_capacity(QUEUE),
            events: VecDeque::with_capacity(QUEUE),
            inj: Injection::default(),
            stats: DriveStats::default(),
        };
        d.rpdo = d
            .resolve(RPDO_MAP, true)
            .map_err(|_| DriveConfigError::Field {
                field: "default RPDO mapping",
                why: "does not resolve",
            })?;
        d.tpdo = d
            .resolve(TPDO_MAP, false)
            .map_err(|_| DriveConfigError::Field {
                field: "default TPDO mapping",
                why: "does not resolve",
            })?;
        Ok(d)
    }

    // ------------------------------------------------------------ accessors

    pub fn config(&self) -> &DriveConfig {
        &self.cfg
    }
    pub fn node_id(&self) -> NodeId {
        self.cfg.node_id
    }
    /// CiA 402 power state.
    pub fn state(&self) -> State {
        self.psm.state()
    }
    /// NMT state (`None` while powered off).
    pub fn nmt_state(&self) -> Option<NmtState> {
        self.nmt
    }
    /// Current statusword 0x6041.
    pub fn statusword(&self) -> u16 {
        self.od.get(self.s.statusword) as u16
    }
    /// Torque the power stage applies, per mille of rated torque.
    pub fn applied_torque_permille(&self) -> i16 {
        self.applied
    }
    /// Torque the power stage applies, Nm.
    pub fn applied_torque_nm(&self) -> f64 {
        self.applied as f64 * self.cfg.rated_torque_mnm as f64 * 1e-6
    }
    /// Read access to the object dictionary (tests, status pages).
    pub fn od(&self) -> &ObjectDictionary {
        &self.od
    }
    pub fn stats(&self) -> DriveStats {
        self.stats
    }

    /// Plant feedback, sampled into 0x6064/0x606C/0x6077 at the next SYNC.
    pub fn set_feedback(&mut self, fb: PlantFeedback) {
        self.feedback = fb;
    }

    // ------------------------------------------------------------ fault injection

    /// Drops the next `n` frames the drive would send.
    pub fn inject_drop_tx(&mut self, n: u32) {
        self.inj.drop_tx = n;
    }
    /// Ignores the next `n` frames the drive receives.
    pub fn inject_drop_rx(&mut self, n: u32) {
        self.inj.drop_rx = n;
    }
    /// Holds every frame the drive sends for `us` microseconds (0 = off).
    pub fn inject_delay_tx(&mut self, us: u64) {
        self.inj.delay_tx_us = us;
    }
    /// Like bus-off: sends nothing and hears nothing while `silent`.
    pub fn set_silent(&mut self, silent: bool) {
        self.inj.silent = silent;
    }
    /// Drops the next `n` TPDOs only (`u32::MAX`: for good), heartbeats and SDO still go out:
    /// a drive whose PDO path is dead while its heartbeat says it is fine.
    pub fn inject_drop_tpdo(&mut self, n: u32) {
        self.inj.drop_tpdo = n;
    }
    /// Stops (or resumes) the heartbeat producer only; PDOs, SDO and EMCY still go out.
    pub fn set_heartbeat_muted(&mut self, muted: bool) {
        self.inj.heartbeat_muted = muted;
    }
    /// Corrupts the next `n` frames the drive sends.
    pub fn inject_corrupt_tx(&mut self, n: u32, how: Corruption) {
        self.inj.corrupt_tx = n;
        self.inj.corruption = Some(how);
    }

    /// Raises a drive fault with error code `code` (0x603F): fault reaction, EMCY, zero torque.
    pub fn raise_fault(&mut self, now: Instant, code: u16) {
        let Some(t) = self.psm.fault() else {
            return;
        };
        self.on_transition(t);
        self.od.set(self.s.error_code, code as i64);
        // Error register bit 0 generic, bit 4 communication.
        let reg = if code & 0xF000 == 0x8000 { 0x11 } else { 0x01 };
        self.od.set(self.s.error_register, reg);
        self.push_event(DriveEvent::Fault { code });
        self.send_emcy(now, code);
        if self.od.get(self.s.fault_option) == 0 {
            self.finish_stop();
        } else {
            self.stop_since = Some(now);
        }
    }

    // ------------------------------------------------------------ sans-IO interface

    /// Power-on: initialisation, boot-up message, Pre-operational.
    pub fn power_on(&mut self, now: Instant) {
        if self.nmt.is_none() {
            self.reset_node(now);
        }
    }

    /// Feeds a received frame.
    pub fn handle_frame(&mut self, now: Instant, f: &Frame) {
        if self.nmt.is_none() || !f.is_data() {
            return;
        }
        if self.inj.silent {
            self.stats.rx_injected_drops += 1;
            return;
        }
        if self.inj.drop_rx > 0 {
            self.inj.drop_rx -= 1;
            self.stats.rx_injected_drops += 1;
            return;
        }
        self.stats.rx_frames += 1;
        let node = self.cfg.node_id;
        let id = f.id();
        if id == crate::cia301::NMT_ID {
            if let Ok(m) = crate::cia301::Nmt::decode(f)
                && m.addresses(node)
            {
                self.on_nmt(now, m.command);
            }
        } else if id == SYNC_ID {
            if let Ok(sync) = crate::cia301::Sync::decode(f) {
                self.on_sync(now, sync.counter);
            }
        } else if id == node.sdo_rx_id() {
            if self.nmt != Some(NmtState::Stopped)
                && let Ok((_, req)) = SdoRequest::decode(f)
            {
                self.on_sdo(now, &req);
            }
        } else if self.nmt == Some(NmtState::Operational) {
            let cob = self.od.get(self.s.rpdo_cob) as u32;
            if cob & COB_ID_INVALID == 0 && id as u32 == cob & 0x7FF {
                self.on_rpdo(now, f);
            }
        }
    }

    /// Runs timers: heartbeat, SYNC-loss monitor, stop ramps, delayed frames.
    pub fn handle_timeout(&mut self, now: Instant) {
        while let Some(&(t, f)) = self.delayed.front() {
            if t > now {
                break;
            }
            self.delayed.pop_front();
            self.enqueue(f);
        }
        if self.nmt.is_none() {
            return;
        }
        if let Some(t) = self.next_heartbeat
            && now >= t
        {
            if self.inj.heartbeat_muted {
                self.stats.tx_injected_drops += 1;
            } else {
                self.send_heartbeat(now);
            }
            let period = self.od.get(self.s.heartbeat) as u64 * 1000;
            // Stay on the period grid; if far behind (a stalled caller), restart from now.
            let next = t.add_micros(period);
            self.next_heartbeat = Some(if next > now {
                next
            } else {
                now.add_micros(period)
            });
        }
        if let Some(deadline) = self.sync_deadline()
            && now >= deadline
        {
            self.last_sync = None;
            self.push_event(DriveEvent::SyncLost);
            self.raise_fault(now, emcy_code::SYNC_LOSS);
        }
        if let Some(t) = self.stop_deadline()
            && now >= t
        {
            self.finish_stop();
        }
    }

    /// The earliest instant at which [`handle_timeout`](Self::handle_timeout) has work.
    pub fn poll_timeout(&self) -> Option<Instant> {
        let d = self.delayed.front().map(|&(t, _)| t);
        let t = earliest(d, self.next_heartbeat);
        earliest(earliest(t, self.sync_deadline()), self.stop_deadline())
    }

    /// Next frame to put on the bus.
    pub fn poll_transmit(&mut self) -> Option<Frame> {
        self.tx.pop_front()
    }

    /// Next event for the plant or a log.
    pub fn poll_event(&mut self) -> Option<DriveEvent> {
        self.events.pop_front()
    }

    // ------------------------------------------------------------ internals

    fn sync_deadline(&self) -> Option<Instant> {
        let period = self.od.get(self.s.cycle_period) as u64;
        if self.nmt != Some(NmtState::Operational) || period == 0 {
            return None;
        }
        self.last_sync
            .map(|t| t.add_micros(period * self.cfg.sync_loss_cycles as u64))
    }

    fn stop_deadline(&self) -> Option<Instant> {
        let stopping = match self.psm.state() {
            State::FaultReactionActive => true,
            State::QuickStopActive => !quick_stop_stays_active(self.od.get(self.s.qs_option)),
            _ => false,
        };
        if stopping {
            self.stop_since
                .map(|t| t.add_micros(self.cfg.stop_timeout_us))
        } else {
            None
        }
    }

    fn finish_stop(&mut self) {
        if let Some(t) = self.psm.stop_complete(self.od.get(self.s.qs_option)) {
            self.on_transition(t);
        }
    }

    fn push_event(&mut self, e: DriveEvent) {
        if self.events.len() < QUEUE {
            self.events.push_back(e);
        } else {
            self.stats.queue_overflows += 1;
        }
    }

    fn enqueue(&mut self, f: Frame) {
        if self.tx.len() < QUEUE {
            self.tx.push_back(f);
            self.stats.tx_frames += 1;
        } else {
            self.stats.queue_overflows += 1;
        }
    }

    fn send(&mut self, now: Instant, mut f: Frame) {
        if self.inj.silent || self.inj.drop_tx > 0 {
            self.inj.drop_tx = self.inj.drop_tx.saturating_sub(1);
            self.stats.tx_injected_drops += 1;
            return;
        }
        if self.inj.corrupt_tx > 0 {
            self.inj.corrupt_tx -= 1;
            match self.inj.corruption {
                Some(Corruption::FlipBits) => f.data_mut().iter_mut().for_each(|b| *b = !*b),
                Some(Corruption::Truncate) => f.truncate(f.len().saturating_sub(1)),
                None => {}
            }
        }
        if self.inj.delay_tx_us > 0 {
            if self.delayed.len() < QUEUE {
                self.delayed
                    .push_back((now.add_micros(self.inj.delay_tx_us), f));
            } else {
                self.stats.queue_overflows += 1;
            }
        } else {
            self.enqueue(f);
        }
    }

    fn send_heartbeat(&mut self, now: Instant) {
        if let Some(state) = self.nmt {
            let hb = Heartbeat {
                node: self.cfg.node_id,
                state,
            };
            self.send(now, hb.encode());
        }
    }

    fn send_emcy(&mut self, now: Instant, code: u16) {
        // EMCY is not sent in Stopped (CiA 301 communication object availability).
        if matches!(self.nmt, None | Some(NmtState::Stopped)) {
            return;
        }
        let e = Emcy {
            node: self.cfg.node_id,
            error_code: code,
            error_register: self.od.get(self.s.error_register) as u8,
            manufacturer: [0; 5],
        };
        self.send(now, e.encode());
    }

    fn set_nmt(&mut self, to: NmtState) {
        if self.nmt != Some(to) {
            let from = self.nmt;
            self.nmt = Some(to);
            self.push_event(DriveEvent::Nmt { from, to });
        }
    }

    fn reset_node(&mut self, now: Instant) {
        self.od.reset_range(0x0000, 0xFFFF);
        let before = self.psm.state();
        self.psm = PowerStateMachine::new();
        if before != State::NotReadyToSwitchOn {
            self.on_transition((before, State::NotReadyToSwitchOn));
        }
        if let Some(t) = self.psm.initialised() {
            self.on_transition(t);
        }
        self.reset_communication(now);
    }

    fn reset_communication(&mut self, now: Instant) {
        self.od.reset_range(0x1000, 0x1FFF);
        self.rpdo = self.resolve(RPDO_MAP, true).unwrap_or(PdoMap::EMPTY);
        self.tpdo = self.resolve(TPDO_MAP, false).unwrap_or(PdoMap::EMPTY);
        self.rpdo_latch = None;
        self.last_sync = None;
        self.tpdo_sync_count = 0;
        self.nmt = None;
        self.set_nmt(NmtState::BootUp);
        self.send_heartbeat(now);
        self.set_nmt(NmtState::PreOperational);
        let hb = self.od.get(self.s.heartbeat) as u64;
        self.next_heartbeat = (hb > 0).then(|| now.add_micros(hb * 1000));
        self.update_statusword();
    }

    fn on_nmt(&mut self, now: Instant, cmd: NmtCommand) {
        let leaving_op = self.nmt == Some(NmtState::Operational)
            && !matches!(cmd, NmtCommand::Start | NmtCommand::ResetNode);
        if leaving_op && self.psm.state().is_powered() {
            // Communication loss with the power stage on: fault (torque off, EMCY).
            self.raise_fault(now, emcy_code::COMMUNICATION);
        }
        match cmd {
            NmtCommand::Start => {
                if self.nmt != Some(NmtState::Operational) {
                    self.last_sync = None;
                    self.tpdo_sync_count = 0;
                    self.rpdo_latch = None;
                }
                self.set_nmt(NmtState::Operational);
            }
            NmtCommand::Stop => self.set_nmt(NmtState::Stopped),
            NmtCommand::EnterPreOperational => self.set_nmt(NmtState::PreOperational),
            NmtCommand::ResetNode => self.reset_node(now),
            NmtCommand::ResetCommunication => self.reset_communication(now),
        }
    }

    fn on_sync(&mut self, now: Instant, counter: Option<u8>) {
        if self.nmt != Some(NmtState::Operational) {
            return;
        }
        self.last_sync = Some(now);
        self.sync_echo = counter.map_or(0, |c| c & 3);
        if let Some(f) = self.rpdo_latch.take() {
            self.apply_rpdo(now, &f);
        }
        // Stop ramps end at standstill.
        if self.feedback.velocity_counts_per_s.unsigned_abs()
            <= self.cfg.standstill_counts_per_s.unsigned_abs()
            && matches!(
                self.psm.state(),
                State::QuickStopActive | State::FaultReactionActive
            )
        {
            self.finish_stop();
        }
        // Cyclic synchronous torque: the latched target becomes the applied torque now.
        let enabled = self.psm.state() == State::OperationEnabled
            && self.od.get(self.s.mode_display) == MODE_CST as i64;
        self.applied = if enabled {
            let max = self.od.get(self.s.max_torque);
            self.od.get(self.s.target_torque).clamp(-max, max) as i16
        } else {
            0
        };
        let fb = self.feedback;
        self.od.set(self.s.torque_demand, self.applied as i64);
        self.od.set(
            self.s.torque_actual,
            fb.torque_actual_permille.unwrap_or(self.applied) as i64,
        );
        self.od.set(self.s.position, fb.position_counts as i64);
        self.od
            .set(self.s.velocity, fb.velocity_counts_per_s as i64);
        self.update_statusword();
        let cob = self.od.get(self.s.tpdo_cob) as u32;
        if cob & COB_ID_INVALID == 0 {
            self.tpdo_sync_count += 1;
            if self.tpdo_sync_count >= self.od.get(self.s.tpdo_type).max(1) as u32 {
                self.tpdo_sync_count = 0;
                let f = self.build_tpdo((cob & 0x7FF) as u16);
                if self.inj.drop_tpdo > 0 {
                    self.inj.drop_tpdo = self.inj.drop_tpdo.saturating_sub(1);
                    self.stats.tx_injected_drops += 1;
                } else {
                    self.send(now, f);
                }
            }
        }
    }

    fn build_tpdo(&self, id: u16) -> Frame {
        let mut buf = [0u8; 64];
        let mut at = 0;
        for (slot, ty) in self.tpdo.slots.iter().flatten() {
            let n = ty.size();
            buf[at..at + n].copy_from_slice(&ty.to_le(self.od.get(*slot))[..n]);
            at += n;
        }
        let f = match self.cfg.fd {
            Some(brs) => Frame::new_fd(id, &buf[..fd_padded_len(at).unwrap_or(64)], brs),
            None => Frame::new(id, &buf[..at.min(8)]),
        };
        f.unwrap_or_else(|_| Frame::error(0, &[]))
    }

    fn on_rpdo(&mut self, now: Instant, f: &Frame) {
        if f.len() < self.rpdo.bytes {
            self.stats.rpdo_length_errors += 1;
            self.send_emcy(now, emcy_code::PDO_LENGTH);
            return;
        }
        if self.od.get(self.s.rpdo_type) <= 240 {
            self.rpdo_latch = Some(*f);
        } else {
            self.apply_rpdo(now, f);
        }
    }

    fn apply_rpdo(&mut self, now: Instant, f: &Frame) {
        let map = self.rpdo;
        let d = f.data();
        let mut at = 0;
        for (slot, ty) in map.slots.iter().flatten() {
            let n = ty.size();
            if at + n > d.len() {
                return;
            }
            self.od.set(*slot, ty.from_le(&d[at..at + n]));
            at += n;
        }
        // A mapped 0x6060 takes effect only with a supported mode (PDOs bypass SDO checks).
        let mode = self.od.get(self.s.mode);
        if mode == 0 || mode == MODE_CST as i64 {
            self.od.set(self.s.mode_display, mode);
        }
        self.process_controlword(now);
    }

    fn process_controlword(&mut self, now: Instant) {
        let cw = self.od.get(self.s.controlword) as u16;
        let qs = self.od.get(self.s.qs_option);
        let before = self.psm.state();
        if let Some(t) = self.psm.on_controlword(cw, qs) {
            if t.1 == State::QuickStopActive {
                self.stop_since = Some(now);
            }
            if before == State::Fault {
                self.clear_fault(now);
            }
            self.on_transition(t);
        }
    }

    fn clear_fault(&mut self, now: Instant) {
        self.od.set(self.s.error_code, 0);
        self.od.set(self.s.error_register, 0);
        // "Error reset / no error" EMCY tells the host the fault is gone.
        self.send_emcy(now, emcy_code::NO_ERROR);
    }

    fn on_transition(&mut self, (from, to): (State, State)) {
        if to != State::OperationEnabled {
            self.applied = 0;
            self.od.set(self.s.torque_demand, 0);
        }
        self.update_statusword();
        self.push_event(DriveEvent::State { from, to });
    }

    fn update_statusword(&mut self) {
        let sw = self.psm.state().statusword_bits()
            | sw::VOLTAGE_ENABLED
            | sw::REMOTE
            | (self.sync_echo as u16) << crate::master::SYNC_ECHO_SHIFT;
        self.od.set(self.s.statusword, sw as i64);
    }

    fn on_sdo(&mut self, now: Instant, req: &SdoRequest) {
        let node = self.cfg.node_id;
        let resp = match serve(&self.od, req) {
            ServerAction::Ignore => return,
            ServerAction::Reply(r) => r,
            ServerAction::Write { addr, slot, value } => {
                match self.sdo_write(now, addr, slot, value) {
                    Ok(()) => SdoResponse::DownloadAck { addr },
                    Err(code) => SdoResponse::Abort { addr, code },
                }
            }
        };
        if matches!(resp, SdoResponse::Abort { .. }) {
            self.stats.sdo_aborts += 1;
        }
        self.send(now, resp.encode(node));
    }

    /// Device rules on top of the dictionary's checks, then the write and its side effects.
    fn sdo_write(
        &mut self,
        now: Instant,
        addr: Address,
        slot: Slot,
        value: i64,
    ) -> Result<(), AbortCode> {
        let idx = addr.index;
        let pdo_param = matches!(idx, RPDO_COMM | RPDO_MAP | TPDO_COMM | TPDO_MAP);
        if pdo_param && self.nmt == Some(NmtState::Operational) {
            return Err(AbortCode::DEVICE_STATE);
        }
        match (idx, addr.sub) {
            (RPDO_COMM | TPDO_COMM, 1) if value as u32 & 0x7FFF_F800 != 0 => {
                return Err(AbortCode::INVALID_VALUE);
            }
            (RPDO_COMM, 2) if (241..=253).contains(&value) => {
                return Err(AbortCode::INVALID_VALUE);
            }
            (RPDO_MAP | TPDO_MAP, 1..) => {
                let sub0 = if idx == RPDO_MAP {
                    self.s.rpdo_map
                } else {
                    self.s.tpdo_map
                };
                if self.od.get(sub0) != 0 {
                    // CiA 301: disable the mapping (sub 0 = 0) before changing entries.
                    return Err(AbortCode::DEVICE_STATE);
                }
            }
            (RPDO_MAP | TPDO_MAP, 0) => {
                let old = self.od.get(slot);
                self.od.set(slot, value);
                match self.resolve(idx, idx == RPDO_MAP) {
                    Ok(m) if idx == RPDO_MAP => self.rpdo = m,
                    Ok(m) => self.tpdo = m,
                    Err(code) => {
                        self.od.set(slot, old);
                        return Err(code);
                    }
                }
                return Ok(());
            }
            _ => {}
        }
        self.od.set(slot, value);
        match idx {
            obj::CONTROLWORD => self.process_controlword(now),
            obj::MODES_OF_OPERATION => {
                self.od.set(self.s.mode_display, value);
                if value != MODE_CST as i64 {
                    self.applied = 0;
                }
            }
            0x1017 => {
                self.next_heartbeat = (value > 0).then(|| now.add_micros(value as u64 * 1000));
            }
            _ => {}
        }
        Ok(())
    }

    /// Resolves mapping object `map` (0x1600 / 0x1A00) into slots, checking mappability,
    /// entry bit lengths and the total length.
    fn resolve(&self, map: u16, receive: bool) -> Result<PdoMap, AbortCode> {
        let count = self
            .od
            .slot(map, 0)
            .map_or(0, |s| self.od.get(s))
            .clamp(0, 8) as usize;
        let mut out = PdoMap::EMPTY;
        let max = if self.cfg.fd.is_some() {
            FD_LENGTHS[15]
        } else {
            8
        };
        for i in 0..count {
            let raw = self.od.slot(map, i as u8 + 1).map_or(0, |s| self.od.get(s)) as u32;
            let m = MapEntry::from_u32(raw);
            let slot = self
                .od
                .slot(m.addr.index, m.addr.sub)
                .ok_or(AbortCode::NOT_MAPPABLE)?;
            let e = self.od.entry(slot);
            let writable = e.access == Access::Rw;
            if !e.mappable || (receive && !writable) || m.bits as usize != e.ty.size() * 8 {
                return Err(AbortCode::NOT_MAPPABLE);
            }
            out.bytes += e.ty.size();
            if out.bytes > max {
                return Err(AbortCode::PDO_TOO_LONG);
            }
            out.slots[i] = Some((slot, e.ty));
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cia301::{Expedited, Nmt, Sync};

    fn drive() -> VirtualDrive {
        let mut d = VirtualDrive::new(DriveConfig::new(NodeId::new(1).unwrap(), 2000)).unwrap();
        d.power_on(Instant::ZERO);
        d
    }

    fn sdo(d: &mut VirtualDrive, req: SdoRequest) -> SdoResponse {
        d.handle_frame(Instant::ZERO, &req.encode(d.node_id()));
        let f = d.poll_transmit().expect("SDO answer");
        SdoResponse::decode(&f).unwrap().1
    }

    #[test]
    fn boot_up_then_pre_operational() {
        let mut d = drive();
        assert_eq!(
            d.poll_transmit().map(|f| (f.id(), f.data()[0])),
            Some((0x701, 0))
        );
        assert_eq!(d.nmt_state(), Some(NmtState::PreOperational));
        assert_eq!(d.state(), State::SwitchOnDisabled);
        assert_eq!(d.statusword() & 0x4F, 0x40);
    }

    #[test]
    fn mapping_rules() {
        let mut d = drive();
        d.poll_transmit();
        let w = |index, sub, v, n| SdoRequest::Download {
            addr: Address { index, sub },
            data: Expedited::from_value(v, n),
        };
        // Entries cannot change while the mapping is enabled.
        assert!(matches!(
            sdo(&mut d, w(TPDO_MAP, 1, 0x6041_0010, 4)),
            SdoResponse::Abort {
                code: AbortCode::DEVICE_STATE,
                ..
            }
        ));
        assert!(matches!(
            sdo(&mut d, w(TPDO_MAP, 0, 0, 1)),
            SdoResponse::DownloadAck { .. }
        ));
        // The rated torque is not mappable; a wrong bit length neither.
        sdo(&mut d, w(TPDO_MAP, 1, 0x6076_0020, 4));
        assert!(matches!(
            sdo(&mut d, w(TPDO_MAP, 0, 1, 1)),
            SdoResponse::Abort {
                code: AbortCode::NOT_MAPPABLE,
                ..
            }
        ));
        // Three 32-bit objects are 12 bytes: too long for a classic PDO.
        for sub in 1..=3 {
            sdo(&mut d, w(TPDO_MAP, sub, 0x6064_0020, 4));
        }
        assert!(matches!(
            sdo(&mut d, w(TPDO_MAP, 0, 3, 1)),
            SdoResponse::Abort {
                code: AbortCode::PDO_TOO_LONG,
                ..
            }
        ));
        assert!(matches!(
            sdo(&mut d, w(TPDO_MAP, 0, 2, 1)),
            SdoResponse::DownloadAck { .. }
        ));
        // In Operational, PDO parameters are locked.
        d.handle_frame(
            Instant::ZERO,
            &Nmt {
                command: NmtCommand::Start,
                target: 0,
            }
            .encode(),
        );
        assert!(matches!(
            sdo(&mut d, w(TPDO_MAP, 0, 0, 1)),
            SdoResponse::Abort {
                code: AbortCode::DEVICE_STATE,
                ..
            }
        ));
        d.handle_frame(Instant::ZERO, &Sync { counter: None }.encode());
        let tpdo = d.poll_transmit().unwrap();
        assert_eq!((tpdo.id(), tpdo.len()), (0x181, 8));
    }

    fn start_with_cycle(d: &mut VirtualDrive) {
        let w = |index, sub, v, n| SdoRequest::Download {
            addr: Address { index, sub },
            data: Expedited::from_value(v, n),
        };
        assert!(matches!(
            sdo(d, w(0x1006, 0, 1000, 4)),
            SdoResponse::DownloadAck { .. }
        ));
        assert!(matches!(
            sdo(d, w(0x6060, 0, 10, 1)),
            SdoResponse::DownloadAck { .. }
        ));
        d.handle_frame(
            Instant::ZERO,
            &Nmt {
                command: NmtCommand::Start,
                target: 1,
            }
            .encode(),
        );
    }

    fn rpdo(cw: u16, t: i16) -> Frame {
        crate::protocol::Rpdo1 {
            controlword: cw,
            target_torque: t,
        }
        .encode(NodeId::new(1).unwrap(), None)
    }

    #[test]
    fn rpdo_latched_until_sync_and_clamped_by_max_torque() {
        let mut d = drive();
        d.poll_transmit();
        start_with_cycle(&mut d);
        let sync = Sync { counter: None }.encode();
        for cw in [0x06, 0x07, 0x0F] {
            d.handle_frame(Instant::ZERO, &rpdo(cw, 0));
            d.handle_frame(Instant::ZERO, &sync);
        }
        assert_eq!(d.state(), State::OperationEnabled);
        d.handle_frame(Instant::ZERO, &rpdo(0x0F, 2500));
        assert_eq!(
            d.applied_torque_permille(),
            0,
            "latched, not applied before SYNC"
        );
        d.handle_frame(Instant::ZERO, &sync);
        assert_eq!(
            d.applied_torque_permille(),
            1000,
            "clamped by 0x6072 = 1000"
        );
        assert_eq!(d.applied_torque_nm(), 2.0);
        d.handle_frame(Instant::ZERO, &rpdo(0x0F, -2500));
        d.handle_frame(Instant::ZERO, &sync);
        assert_eq!(d.applied_torque_permille(), -1000);
    }

    #[test]
    fn short_rpdo_gives_emcy_0x8210_and_is_ignored() {
        let mut d = drive();
        d.poll_transmit();
        start_with_cycle(&mut d);
        while d.poll_transmit().is_some() {}
        d.handle_frame(
            Instant::ZERO,
            &Frame::new(0x201, &[0x06, 0x00, 0x00]).unwrap(),
        );
        let e = Emcy::decode(&d.poll_transmit().unwrap()).unwrap();
        assert_eq!(e.error_code, 0x8210);
        d.handle_frame(Instant::ZERO, &Sync { counter: None }.encode());
        assert_eq!(d.state(), State::SwitchOnDisabled);
        assert_eq!(d.stats().rpdo_length_errors, 1);
    }

    #[test]
    fn tpdo_every_nth_sync_and_asynchronous_rpdo() {
        let mut d = drive();
        d.poll_transmit();
        let w = |index, sub, v, n| SdoRequest::Download {
            addr: Address { index, sub },
            data: Expedited::from_value(v, n),
        };
        assert!(matches!(
            sdo(&mut d, w(0x1800, 2, 3, 1)),
            SdoResponse::DownloadAck { .. }
        ));
        assert!(matches!(
            sdo(&mut d, w(0x1400, 2, 255, 1)),
            SdoResponse::DownloadAck { .. }
        ));
        assert!(matches!(
            sdo(&mut d, w(0x1400, 2, 250, 1)),
            SdoResponse::Abort {
                code: AbortCode::INVALID_VALUE,
                ..
            }
        ));
        assert!(matches!(
            sdo(&mut d, w(0x1800, 2, 0, 1)),
            SdoResponse::Abort {
                code: AbortCode::TOO_LOW,
                ..
            }
        ));
        start_with_cycle(&mut d);
        while d.poll_transmit().is_some() {}
        // Type 255: applied on receipt, no SYNC needed.
        d.handle_frame(Instant::ZERO, &rpdo(0x06, 0));
        assert_eq!(d.state(), State::ReadyToSwitchOn);
        let mut sent = 0;
        for _ in 0..9 {
            d.handle_frame(Instant::ZERO, &Sync { counter: None }.encode());
            while let Some(f) = d.poll_transmit() {
                sent += (f.id() == 0x181) as u32;
            }
        }
        assert_eq!(sent, 3, "TPDO type 3: every third SYNC");
    }

    #[test]
    fn config_errors_name_the_field() {
        let mut c = DriveConfig::new(NodeId::new(1).unwrap(), 0);
        let e = VirtualDrive::new(c).err().unwrap();
        assert!(e.to_string().contains("rated_torque_mnm"), "{e}");
        c.rated_torque_mnm = 1;
        c.max_torque_permille = 4000;
        let e = VirtualDrive::new(c).err().unwrap();
        assert!(e.to_string().contains("max_torque_permille"), "{e}");
    }
}
