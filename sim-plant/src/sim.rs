//! One simulated testbench cell without IO: plant, drives' command handling, arming, target and
//! camera, advanced in fixed 1 ms steps. The `sim-plant` binary wraps it with LCM and a clock;
//! tests drive it directly.

use nalgebra::Isometry3;
use robot_model::FrameId;

use crate::ConfigError;
use crate::camera::{Camera, CameraMeasurement};
use crate::command::{CommandGate, CommandReject, CommandState};
use crate::plant::{Plant, PlantError};
use crate::scenario::{Scenario, ScenarioError, TargetConfig};
use crate::target::{Beacon, SwingingTarget, TargetTruth};

/// Step of the plant loop [us] (1 kHz).
pub const STEP_US: i64 = 1000;

/// Fault code reported per joint while the command stream is stale (CiA 301 "life guard error
/// or heartbeat error"); the drives apply zero torque but stay enabled.
pub const COMMAND_TIMEOUT_CODE: i32 = 0x8130;

/// Summary of the drives' CiA 402 state, with the values of `hil.joint_status`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(i8)]
pub enum DriveState {
    /// Power stage off.
    Disabled = 0,
    /// Ready to switch on.
    Ready = 1,
    /// Operation enabled: torque follows the command.
    Enabled = 2,
    /// Quick stop active: zero torque until fault reset.
    QuickStop = 3,
    /// Fault.
    Fault = 4,
}

/// Operator commands, with the values of `hil.operator_command`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Operator {
    /// Enable the drives and open a new session.
    Arm,
    /// Disable the drives; session 0.
    Disarm,
    /// Zero torque until fault reset.
    QuickStop,
    /// Leave quick stop or fault, back to ready.
    FaultReset,
}

/// A torque command as received, before any check.
#[derive(Debug, Clone, Copy)]
pub struct CommandIn<'a> {
    /// Controller's sequence number.
    pub seq: i64,
    /// Session the controller believes is active.
    pub session_id: i64,
    /// False for ZERO_TORQUE.
    pub torque_mode: bool,
    /// Motor torques [Nm].
    pub tau_motor: &'a [f64],
}

/// What became of a command.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CommandOutcome {
    /// Taken as the latest good command.
    Accepted,
    /// Bad size or non-finite: counted, last good torque kept (until it times out).
    Rejected(CommandReject),
    /// Wrong session or drives not enabled: ignored and counted.
    Ignored,
}

/// Counters for the status log.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Counters {
    /// Commands accepted.
    pub accepted: u64,
    /// Commands rejected as malformed.
    pub rejected: u64,
    /// Commands ignored (session or state).
    pub ignored: u64,
    /// Fresh-to-stale transitions of the command stream.
    pub timeouts: u64,
    /// Steps run with zero torque because the stream was stale.
    pub stale_steps: u64,
    /// Camera frames lost to the drop model.
    pub camera_dropped: u64,
}

#[derive(Clone)]
enum TargetSim {
    Swinging(SwingingTarget),
    Beacon(Beacon),
}

/// The cell.
#[derive(Clone)]
pub struct Simulation {
    plant: Plant,
    gate: CommandGate,
    target: TargetSim,
    camera: Camera,
    camera_frame: FrameId,
    camera_mount: Isometry3<f64>,
    now_us: i64,
    status_seq: i64,
    command_seq: i64,
    session_id: i64,
    next_session: i64,
    state: DriveState,
    torque_mode: bool,
    stale: bool,
    fault_code: Vec<i32>,
    tau_apply: Vec<f64>,
    counters: Counters,
    truth: TargetTruth,
}

impl Simulation {
    /// Loads the robot files named by the scenario and builds the cell.
    pub fn from_scenario(s: &Scenario) -> Result<Self, SimError> {
        let read = |p: &std::path::Path| {
            std::fs::read_to_string(p).map_err(|source| ScenarioError::Read {
                path: p.to_owned(),
                source,
            })
        };
        let urdf = read(&s.robot.urdf)?;
        let drives = match &s.robot.drives {
            Some(p) => Some(read(p)?),
            None => {
                let p = s.robot.urdf.with_file_name("drives.toml");
                if p.exists() { Some(read(&p)?) } else { None }
            }
        };
        let name = s.robot.urdf.display().to_string();
        let plant = Plant::new(&urdf, drives.as_deref(), &name, &s.plant, &s.initial)?;
        Self::new(plant, s)
    }

    /// Builds the cell around a ready plant; target, camera and timeouts from the scenario.
    pub fn new(plant: Plant, s: &Scenario) -> Result<Self, SimError> {
        let n = plant.nv();
        let model = plant.model();
        let link = match &s.camera.link {
            Some(l) => l.clone(),
            None => model
                .joints()
                .last()
                .map(|j| j.child_link.clone())
                .unwrap_or_default(),
        };
        let camera_frame = model.frame_id(&link).map_err(|_| {
            ConfigError::new("camera.link", format!("no link `{link}` in the URDF"))
        })?;
        let target = match &s.target {
            TargetConfig::Swinging(c) => TargetSim::Swinging(SwingingTarget::new(c.clone())?),
            TargetConfig::Beacon(c) => TargetSim::Beacon(Beacon::new(c.clone())?),
        };
        let timeout_us = (s.plant.command_timeout_ms * 1e3).round() as i64;
        let mut sim = Self {
            gate: CommandGate::new(n, timeout_us),
            camera: Camera::new(s.camera.clone(), s.seed)?,
            camera_mount: s.camera.mount(),
            camera_frame,
            target,
            plant,
            now_us: 0,
            status_seq: 0,
            command_seq: -1,
            session_id: 0,
            next_session: 1,
            state: DriveState::Ready,
            torque_mode: false,
            stale: false,
            fault_code: vec![0; n],
            tau_apply: vec![0.0; n],
            counters: Counters::default(),
            truth: TargetTruth {
                pose: Isometry3::identity(),
                linear_velocity: nalgebra::Vector3::zeros(),
                linear_acceleration: nalgebra::Vector3::zeros(),
                angular_velocity: nalgebra::Vector3::zeros(),
            },
        };
        sim.refresh_truth();
        sim.capture();
        Ok(sim)
    }

    /// The plant.
    pub fn plant(&self) -> &Plant {
        &self.plant
    }

    /// Mutable plant access (tests, fault injection).
    pub fn plant_mut(&mut self) -> &mut Plant {
        &mut self.plant
    }

    /// Simulation time [us].
    pub fn now_us(&self) -> i64 {
        self.now_us
    }

    /// Status sequence number of the state now.
    pub fn status_seq(&self) -> i64 {
        self.status_seq
    }

    /// Seq of the last command applied (-1 before the first).
    pub fn command_seq(&self) -> i64 {
        self.command_seq
    }

    /// Active session (0 when not armed).
    pub fn session_id(&self) -> i64 {
        self.session_id
    }

    /// Drive state (same for all joints).
    pub fn drive_state(&self) -> DriveState {
        self.state
    }

    /// Per-joint fault codes.
    pub fn fault_codes(&self) -> &[i32] {
        &self.fault_code
    }

    /// Counters.
    pub fn counters(&self) -> Counters {
        Counters {
            camera_dropped: self.camera.dropped(),
            ..self.counters
        }
    }

    /// True when the last step ran with zero torque because the command stream was stale.
    pub fn is_stale(&self) -> bool {
        self.stale
    }

    /// Target ground truth now.
    pub fn truth(&self) -> &TargetTruth {
        &self.truth
    }

    /// Applies an operator command. Session ids count up from 1, so runs are repeatable.
    pub fn operator(&mut self, op: Operator) {
        match (op, self.state) {
            (Operator::Arm, DriveState::Ready | DriveState::Disabled) => {
                self.state = DriveState::Enabled;
                self.session_id = self.next_session;
                self.next_session += 1;
                self.torque_mode = false;
            }
            (Operator::Arm, _) => {}
            (Operator::Disarm, _) => {
                if self.state != DriveState::Fault {
                    self.state = DriveState::Ready;
                }
                self.session_id = 0;
            }
            (Operator::QuickStop, _) => {
                self.state = DriveState::QuickStop;
                self.session_id = 0;
            }
            (Operator::FaultReset, DriveState::QuickStop | DriveState::Fault) => {
                self.state = DriveState::Ready;
            }
            (Operator::FaultReset, _) => {}
        }
    }

    /// Offers a received command (stamped with the current simulation time).
    pub fn handle_command(&mut self, cmd: &CommandIn<'_>) -> CommandOutcome {
        if self.state != DriveState::Enabled || cmd.session_id != self.session_id {
            self.counters.ignored += 1;
            return CommandOutcome::Ignored;
        }
        match self.gate.offer(self.now_us, cmd.tau_motor) {
            Ok(()) => {
                self.counters.accepted += 1;
                self.command_seq = cmd.seq;
                self.torque_mode = cmd.torque_mode;
                CommandOutcome::Accepted
            }
            Err(e) => {
                self.counters.rejected += 1;
                CommandOutcome::Rejected(e)
            }
        }
    }

    /// Advances one 1 ms step with the torque the drives hold now.
    pub fn step(&mut self) {
        let (tau, state) = self.gate.torque(self.now_us);
        let enabled = self.state == DriveState::Enabled;
        self.stale = enabled && state == CommandState::TimedOut;
        let apply = enabled && self.torque_mode && state == CommandState::Fresh;
        for (a, t) in self.tau_apply.iter_mut().zip(tau) {
            *a = if apply { *t } else { 0.0 };
        }
        if self.stale {
            self.counters.stale_steps += 1;
        }
        let code = if self.stale { COMMAND_TIMEOUT_CODE } else { 0 };
        self.fault_code.iter_mut().for_each(|c| *c = code);
        self.counters.timeouts = self.gate.timeouts();
        // Length fixed at construction and dt constant: neither call can fail. Before arming and
        // after disarming the holding brakes keep the arm where it is (it would otherwise fall
        // under gravity in the moments before the operator's ARM).
        let dt = STEP_US as f64 * 1e-6;
        let _ = if matches!(self.state, DriveState::Disabled | DriveState::Ready) {
            self.plant.hold(dt)
        } else {
            self.plant.step(&self.tau_apply, dt)
        };
        self.advance_world();
    }

    /// Advances one 1 ms step with torques decided elsewhere (the `virtual-drives` power
    /// stages), bypassing the command gate, arming and brakes of [`step`](Self::step); target,
    /// truth and camera advance exactly as there. Fails only if `tau_motor` has the wrong length.
    pub fn step_with_torque(&mut self, tau_motor: &[f64]) -> Result<(), ConfigError> {
        self.plant.step(tau_motor, STEP_US as f64 * 1e-6)?;
        self.advance_world();
        Ok(())
    }

    /// Advances one 1 ms step with every holding brake engaged: what a drive's brake output
    /// does while its power stage is off (before enabling, after a stop or a fault), so the arm
    /// stands instead of falling under gravity. Target, truth and camera advance as in
    /// [`step_with_torque`](Self::step_with_torque).
    pub fn step_braked(&mut self) {
        // dt is the constant step, finite and > 0: hold cannot fail.
        let _ = self.plant.hold(STEP_US as f64 * 1e-6);
        self.advance_world();
    }

    /// The clock, target, truth and camera part of a step driven from outside.
    fn advance_world(&mut self) {
        self.now_us += STEP_US;
        self.status_seq += 1;
        if let TargetSim::Swinging(t) = &mut self.target {
            t.step(STEP_US as f64 * 1e-6);
        }
        self.refresh_truth();
        self.capture();
    }

    fn refresh_truth(&mut self) {
        self.truth = match &self.target {
            TargetSim::Swinging(t) => t.truth(),
            TargetSim::Beacon(b) => b.truth(self.now_us as f64 * 1e-6),
        };
    }

    fn capture(&mut self) {
        if self.camera.capture_due(self.now_us) {
            let cam = self.plant.frame_pose(self.camera_frame) * self.camera_mount;
            self.camera.handle_tick(self.now_us, &cam, &self.truth.pose);
        }
    }

    /// Camera pose in the world now (true link angles).
    pub fn camera_pose(&mut self) -> Isometry3<f64> {
        self.plant.frame_pose(self.camera_frame) * self.camera_mount
    }

    /// Next camera measurement due by now.
    pub fn poll_camera(&mut self) -> Option<CameraMeasurement> {
        self.camera.poll_measurement(self.now_us)
    }
}

/// Why a simulation could not be built.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// Scenario or robot file problem.
    #[error(transparent)]
    Scenario(#[from] ScenarioError),
    /// Plant construction failed.
    #[error(transparent)]
    Plant(#[from] PlantError),
    /// A value does not fit.
    #[error(transparent)]
    Config(#[from] ConfigError),
}
