//! LCM edge of the plant process (feature `lcm`): converts between `lcmtypes::hil` messages and
//! the [`Simulation`]'s structs and decides when to step. Pacing (real-time clock or lockstep
//! waiting) is the binary's job; the closed-loop tests drive [`PlantNode`] over `memq://`.
//!
//! Real-time: [`PlantNode::realtime_tick`] once per 1 ms deadline applies the newest command
//! (older than the timeout: zero torque). Lockstep: [`PlantNode::lockstep_poll`] steps exactly
//! once per command whose seq is the next expected one, so runs are repeatable bit for bit.

use crossbeam_channel::{Receiver, Sender, TrySendError};
use lcm::Lcm;
use lcmtypes::channels;
use lcmtypes::hil::{
    CameraMeasurement as CameraMsg, JointCommand, JointStatus, OperatorCommand, TargetTruth,
};

use crate::camera::{CameraMeasurement, MeasurementKind};
use crate::sim::{CommandIn, CommandOutcome, Operator, Simulation};

/// Most joints a command may carry through the fixed-size inbox.
pub const MAX_JOINTS: usize = 16;

/// Queue depth between the LCM handlers and the loop (a few cycles of slack).
const INBOX: usize = 64;

#[derive(Clone, Copy)]
struct RawCommand {
    seq: i64,
    session_id: i64,
    mode: i8,
    /// Torques in the message (may exceed MAX_JOINTS: then only the count matters).
    count: usize,
    tau: [f64; MAX_JOINTS],
}

#[derive(Clone, Copy)]
enum Incoming {
    Command(RawCommand),
    Operator(i8),
}

/// Counters of the edge itself (the simulation counts the rest).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct EdgeCounters {
    /// Lockstep commands whose seq was not the next expected one.
    pub out_of_sequence: u64,
    /// Messages lost because the inbox was full.
    pub inbox_overflow: u64,
    /// Operator commands with an unknown code.
    pub unknown_operator: u64,
}

/// The plant process's LCM side.
pub struct PlantNode {
    sim: Simulation,
    rx: Receiver<Incoming>,
    status: JointStatus,
    camera: CameraMsg,
    truth: TargetTruth,
    truth_seq: i64,
    expected_seq: Option<i64>,
    counters: EdgeCounters,
    overflow_rx: Receiver<()>,
}

impl PlantNode {
    /// Subscribes to commands and operator messages on `lcm`.
    pub fn new(lcm: &mut Lcm, sim: Simulation) -> lcm::Result<Self> {
        let n = sim.plant().nv();
        let (tx, rx) = crossbeam_channel::bounded::<Incoming>(INBOX);
        let (otx, orx) = crossbeam_channel::bounded::<()>(INBOX);
        let push = move |tx: &Sender<Incoming>, otx: &Sender<()>, m: Incoming| {
            if let Err(TrySendError::Full(_)) = tx.try_send(m) {
                let _ = otx.try_send(());
            }
        };
        let (tx2, otx2) = (tx.clone(), otx.clone());
        lcm.subscribe_into(
            channels::HIL_JOINT_COMMAND,
            JointCommand {
                num_joints: n as i32,
                tau_motor: vec![0.0; n],
                ..Default::default()
            },
            move |_, m: &JointCommand| {
                let mut raw = RawCommand {
                    seq: m.seq,
                    session_id: m.session_id,
                    mode: m.mode,
                    count: m.tau_motor.len(),
                    tau: [0.0; MAX_JOINTS],
                };
                let k = raw.count.min(MAX_JOINTS);
                raw.tau[..k].copy_from_slice(&m.tau_motor[..k]);
                push(&tx, &otx, Incoming::Command(raw));
            },
        )?;
        lcm.subscribe(channels::HIL_OPERATOR, move |_, m: OperatorCommand| {
            push(&tx2, &otx2, Incoming::Operator(m.command));
        })?;
        let status = JointStatus {
            num_joints: n as i32,
            q_motor: vec![0.0; n],
            qd_motor: vec![0.0; n],
            tau_measured: vec![0.0; n],
            tau_commanded: vec![0.0; n],
            drive_state: vec![0; n],
            fault_code: vec![0; n],
            ..Default::default()
        };
        Ok(Self {
            sim,
            rx,
            status,
            camera: CameraMsg::default(),
            truth: TargetTruth::default(),
            truth_seq: 0,
            expected_seq: None,
            counters: EdgeCounters::default(),
            overflow_rx: orx,
        })
    }

    /// The simulation.
    pub fn sim(&self) -> &Simulation {
        &self.sim
    }

    /// Mutable simulation access (arming from the command line, tests).
    pub fn sim_mut(&mut self) -> &mut Simulation {
        &mut self.sim
    }

    /// Edge counters.
    pub fn counters(&self) -> EdgeCounters {
        let mut c = self.counters;
        c.inbox_overflow += self.overflow_rx.try_iter().count() as u64;
        c
    }

    fn apply(&mut self, raw: &RawCommand) -> CommandOutcome {
        let tau = if raw.count > MAX_JOINTS {
            // Too many to carry: an empty slice cannot match, so it is rejected by size.
            &raw.tau[..0]
        } else {
            &raw.tau[..raw.count]
        };
        self.sim.handle_command(&CommandIn {
            seq: raw.seq,
            session_id: raw.session_id,
            torque_mode: raw.mode == JointCommand::TORQUE,
            tau_motor: tau,
        })
    }

    fn operator(&mut self, code: i8) {
        let op = match code {
            OperatorCommand::ARM => Operator::Arm,
            OperatorCommand::DISARM => Operator::Disarm,
            OperatorCommand::QUICK_STOP => Operator::QuickStop,
            OperatorCommand::FAULT_RESET => Operator::FaultReset,
            _ => {
                self.counters.unknown_operator += 1;
                return;
            }
        };
        self.sim.operator(op);
        // A new session restarts the lockstep sequence.
        self.expected_seq = None;
    }

    /// Dispatches what liblcm has queued without waiting.
    fn pump(lcm: &mut Lcm) -> lcm::Result<()> {
        while lcm.handle_timeout(std::time::Duration::ZERO)? {}
        Ok(())
    }

    /// Real-time mode, one 1 ms deadline: take every queued message (newest command wins), step,
    /// publish.
    pub fn realtime_tick(&mut self, lcm: &mut Lcm) -> lcm::Result<()> {
        Self::pump(lcm)?;
        while let Ok(m) = self.rx.try_recv() {
            match m {
                Incoming::Command(raw) => {
                    self.apply(&raw);
                }
                Incoming::Operator(code) => self.operator(code),
            }
        }
        self.sim.step();
        self.publish(lcm)
    }

    /// Lockstep mode: handles queued messages; steps once (and publishes) for a command whose
    /// seq is the next expected one (the first command of a session sets the start). Bad
    /// commands with the right seq still advance time with the last good torque, so a broken
    /// controller cannot stall the plant. Returns whether a step was taken.
    pub fn lockstep_poll(&mut self, lcm: &mut Lcm) -> lcm::Result<bool> {
        Self::pump(lcm)?;
        while let Ok(m) = self.rx.try_recv() {
            match m {
                Incoming::Operator(code) => self.operator(code),
                Incoming::Command(raw) => {
                    if self.expected_seq.is_some_and(|e| raw.seq != e) {
                        self.counters.out_of_sequence += 1;
                        continue;
                    }
                    if self.apply(&raw) == CommandOutcome::Ignored {
                        continue;
                    }
                    self.expected_seq = Some(raw.seq + 1);
                    self.sim.step();
                    self.publish(lcm)?;
                    return Ok(true);
                }
            }
        }
        Ok(false)
    }

    /// Publishes joint status, due camera measurements and target truth for the state now.
    pub fn publish(&mut self, lcm: &mut Lcm) -> lcm::Result<()> {
        self.publish_status(lcm)?;
        self.publish_camera_and_truth(lcm)
    }

    /// Publishes the joint status of the state now (again, if a lockstep peer missed it).
    pub fn publish_status(&mut self, lcm: &mut Lcm) -> lcm::Result<()> {
        let s = &mut self.status;
        let sim = &mut self.sim;
        let out = sim.plant().outputs();
        s.utime = sim.now_us();
        s.seq = sim.status_seq();
        s.command_seq = sim.command_seq();
        s.session_id = sim.session_id();
        s.q_motor.copy_from_slice(&out.q_motor);
        s.qd_motor.copy_from_slice(&out.qd_motor);
        s.tau_measured.copy_from_slice(&out.tau_measured);
        s.tau_commanded.copy_from_slice(&out.tau_measured);
        let state = sim.drive_state() as i8;
        s.drive_state.iter_mut().for_each(|d| *d = state);
        s.fault_code.copy_from_slice(sim.fault_codes());
        lcm.publish(channels::HIL_JOINT_STATUS, &self.status)
    }

    fn publish_camera_and_truth(&mut self, lcm: &mut Lcm) -> lcm::Result<()> {
        while let Some(m) = self.sim.poll_camera() {
            fill_camera(&mut self.camera, &m);
            lcm.publish(channels::HIL_CAMERA, &self.camera)?;
        }

        fill_truth(&mut self.truth, &self.sim, self.truth_seq);
        self.truth_seq += 1;
        lcm.publish(channels::HIL_TARGET_TRUTH, &self.truth)
    }
}

/// Fills every field of the reused `HIL_CAMERA` message from a simulated measurement (shared
/// by this edge and the virtual drives, so both topologies publish the same camera stream).
pub fn fill_camera(c: &mut CameraMsg, m: &CameraMeasurement) {
    c.capture_utime = m.capture_utime;
    c.publish_utime = m.publish_utime;
    c.seq = m.seq;
    c.valid = m.valid;
    c.kind = match m.kind {
        MeasurementKind::StereoPose => CameraMsg::STEREO_POSE,
        MeasurementKind::PsdPoint => CameraMsg::PSD_POINT,
    };
    c.position = m.position.into();
    let q = m.orientation.quaternion();
    c.orientation = [q.w, q.i, q.j, q.k];
    c.image_point = m.image_point;
    c.position_sigma = m.position_sigma;
    c.orientation_sigma = m.orientation_sigma;
}

/// Fills the reused `HIL_TARGET_TRUTH` message with the target of `sim` now, numbered `seq`.
pub fn fill_truth(t: &mut TargetTruth, sim: &Simulation, seq: i64) {
    let tr = sim.truth();
    t.utime = sim.now_us();
    t.seq = seq;
    t.position = tr.pose.translation.vector.into();
    t.velocity = tr.linear_velocity.into();
    t.acceleration = tr.linear_acceleration.into();
    let q = tr.pose.rotation.quaternion();
    t.orientation = [q.w, q.i, q.j, q.k];
    t.angular_velocity = tr.angular_velocity.into();
}
