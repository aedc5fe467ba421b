//! A Bridge and its VirtualDrives on in-memory buses under simulated time, each drive on a
//! toy plant (inertia + damping), stepped in lockstep at 1 kHz. No sockets, no sleeping.
#![allow(dead_code)]

use canopen::bus::{CanBus, MemBus, MemPort};
use canopen::cia301::NodeId;
use canopen::drive::{DriveConfig, PlantFeedback, VirtualDrive};
use canopen::{Frame, Instant};
use hil_bridge::bridge::JointStatus;
use hil_bridge::{Bridge, Command, Config, Event, Mode, Operator};

/// Two buses, two joints each; joint 1 and 3 have direction -1; joint 2 encodes link side
/// with gear 10.
pub const CONFIG: &str = r#"
[[bus]]
name = "a"
interface = "vcan0"
[[bus]]
name = "b"
interface = "vcan1"

[[joint]]
name = "j0"
bus = "a"
node = 1
rated_torque_nm = 2.0
counts_per_rev = 4096
max_torque_nm = 3.0
[[joint]]
name = "j1"
bus = "a"
node = 2
rated_torque_nm = 2.0
counts_per_rev = 4096
max_torque_nm = 3.0
direction = -1
[[joint]]
name = "j2"
bus = "b"
node = 1
rated_torque_nm = 4.0
counts_per_rev = 4096
max_torque_nm = 4.0
encoder_side = "link"
gear_ratio = 10.0
[[joint]]
name = "j3"
bus = "b"
node = 2
rated_torque_nm = 2.0
counts_per_rev = 4096
max_torque_nm = 3.0
direction = -1
"#;

const INERTIA: f64 = 0.01;
const DAMPING: f64 = 0.05;

pub struct Joint {
    pub drive: VirtualDrive,
    pub port: MemPort,
    pub bus: usize,
    pub q: f64,
    pub qd: f64,
    /// Overrides the plant: position in counts reported by the drive.
    pub counts: Option<i32>,
}

pub struct Sim {
    pub now: Instant,
    pub bridge: Bridge,
    pub buses: Vec<MemBus>,
    pub ports: Vec<MemPort>,
    pub joints: Vec<Joint>,
    pub events: Vec<Event>,
    pub statuses: Vec<JointStatus>,
    /// Every frame the bridge sent: (time, bus, frame).
    pub sent: Vec<(Instant, usize, Frame)>,
    /// Every frame the drives sent: (time, bus, frame).
    pub from_drives: Vec<(Instant, usize, Frame)>,
    /// (bus, CAN id) whose frames the adapter refuses (reported with `handle_unsent`).
    pub unsendable: Option<(usize, u16)>,
    pub seq: i64,
    /// The torque `run_ms` commands each cycle (None: no command, the watchdog runs).
    pub tau: Option<Vec<f64>>,
}

impl Sim {
    pub fn new() -> Self {
        Self::from_config(CONFIG)
    }

    pub fn from_config(text: &str) -> Self {
        let cfg = Config::from_toml(text).unwrap();
        let bridge = Bridge::new(cfg.clone(), 1).unwrap();
        let buses: Vec<MemBus> = cfg
            .buses
            .iter()
            .map(|b| MemBus::new(256, b.fd.is_some()))
            .collect();
        let ports = buses.iter().map(|b| b.attach()).collect();
        let joints = cfg
            .joints
            .iter()
            .map(|j| {
                let bus = cfg.bus_index(&j.bus).unwrap();
                let mut dc = DriveConfig::new(
                    NodeId::new(j.node).unwrap(),
                    (j.rated_torque_nm * 1000.0).round() as u32,
                );
                dc.fd = cfg.buses[bus].fd.map(|f| f.brs);
                Joint {
                    drive: VirtualDrive::new(dc).unwrap(),
                    port: buses[bus].attach(),
                    bus,
                    q: 0.0,
                    qd: 0.0,
                    counts: None,
                }
            })
            .collect();
        Sim {
            now: Instant::ZERO,
            bridge,
            buses,
            ports,
            joints,
            events: Vec::new(),
            statuses: Vec::new(),
            sent: Vec::new(),
            from_drives: Vec::new(),
            unsendable: None,
            seq: 0,
            tau: None,
        }
    }

    pub fn pump(&mut self) {
        loop {
            let mut moved = false;
            while let Some((b, f)) = self.bridge.poll_transmit() {
                if self.unsendable == Some((b, f.id())) {
                    self.bridge.handle_unsent(b, &f);
                    continue;
                }
                self.sent.push((self.now, b, f));
                let _ = self.ports[b].send(&f);
                moved = true;
            }
            for j in &mut self.joints {
                while let Some(f) = j.drive.poll_transmit() {
                    self.from_drives.push((self.now, j.bus, f));
                    let _ = j.port.send(&f);
                    moved = true;
                }
            }
            for b in 0..self.ports.len() {
                while let Ok(Some(f)) = self.ports[b].try_recv() {
                    self.bridge.handle_frame(self.now, b, &f);
                    moved = true;
                }
            }
            for j in &mut self.joints {
                while let Ok(Some(f)) = j.port.try_recv() {
                    j.drive.handle_frame(self.now, &f);
                    moved = true;
                }
            }
            if let Some(s) = self.bridge.poll_joint_status() {
                self.statuses.push(s.clone());
            }
            if !moved {
                break;
            }
        }
        while let Some(e) = self.bridge.poll_event() {
            self.events.push(e);
        }
    }

    fn next_deadline(&self) -> Option<Instant> {
        let mut t = self.bridge.poll_timeout();
        for j in &self.joints {
            t = match (t, j.drive.poll_timeout()) {
                (Some(a), Some(b)) => Some(a.min(b)),
                (a, b) => a.or(b),
            };
        }
        t
    }

    /// Runs the bridge's and the drives' timers due up to `until`, then sets `now` to it.
    pub fn run_timers_until(&mut self, until: Instant) {
        while let Some(t) = self.next_deadline() {
            if t > until {
                break;
            }
            self.now = self.now.max(t);
            self.bridge.handle_timeout(self.now);
            for j in &mut self.joints {
                j.drive.handle_timeout(self.now);
            }
            self.pump();
        }
        self.now = until;
    }

    pub fn boot(&mut self) {
        for j in &mut self.joints {
            j.drive.power_on(self.now);
        }
        self.pump();
        self.bridge.start(self.now);
        self.pump();
        self.run_ms(5);
        assert!(self.bridge.all_operational(), "{:?}", self.events);
    }

    /// ARM with no command yet: the session waits for its first command (`tau` None).
    pub fn arm_only(&mut self) -> i64 {
        let s = self
            .bridge
            .handle_operator(self.now, Operator::Arm)
            .unwrap();
        self.seq = 0;
        self.tau = None;
        s
    }

    /// ARM, then zero-torque commands in the session (as the controller sends them) until
    /// every drive is in Operation Enabled.
    pub fn arm(&mut self) -> i64 {
        let s = self.arm_only();
        self.tau = Some(vec![0.0; self.joints.len()]);
        self.run_ms(6);
        assert!(self.bridge.all_enabled(), "{:?}", self.events);
        s
    }

    pub fn boot_and_arm(&mut self) -> i64 {
        self.boot();
        self.arm()
    }

    /// Sends a command now in the current session with the next seq.
    pub fn command(&mut self, tau: &[f64]) -> Result<(), hil_bridge::bridge::CommandRefused> {
        self.seq += 1;
        let c = Command {
            seq: self.seq,
            session_id: self.bridge.session_id(),
            mode: Mode::Torque,
            tau_motor: tau,
        };
        self.bridge.handle_command(self.now, &c)
    }

    /// `ms` cycles: plant step, feedback, command (if `tau` is set), bridge cycle.
    pub fn run_ms(&mut self, ms: u32) {
        for _ in 0..ms {
            let next = self.now.add_micros(1000);
            self.run_timers_until(next);
            for j in &mut self.joints {
                let tau = j.drive.applied_torque_nm();
                j.qd += (tau - DAMPING * j.qd) / INERTIA * 1e-3;
                j.q += j.qd * 1e-3;
                let per_rad = 4096.0 / std::f64::consts::TAU;
                j.drive.set_feedback(PlantFeedback {
                    position_counts: j.counts.unwrap_or((j.q * per_rad).round() as i32),
                    velocity_counts_per_s: (j.qd * per_rad).round() as i32,
                    torque_actual_permille: None,
                });
            }
            if let Some(t) = self.tau.clone()
                && self.bridge.session_id() != 0
            {
                let _ = self.command(&t);
            }
            self.bridge.cycle(self.now);
            self.pump();
        }
    }

    /// Target torque (per mille) of the last RPDO1 the bridge sent to (bus, node).
    pub fn last_rpdo(&self, bus: usize, node: u16) -> Option<(u16, i16)> {
        self.sent.iter().rev().find_map(|(_, b, f)| {
            (*b == bus && f.id() == 0x200 + node).then(|| {
                let d = f.data();
                (
                    u16::from_le_bytes([d[0], d[1]]),
                    i16::from_le_bytes([d[2], d[3]]),
                )
            })
        })
    }

    /// Every RPDO1 target torque sent after `t`.
    pub fn torques_since(&self, t: Instant) -> Vec<i16> {
        self.sent
            .iter()
            .filter(|(at, _, f)| *at >= t && (0x201..=0x27F).contains(&f.id()))
            .map(|(_, _, f)| i16::from_le_bytes([f.data()[2], f.data()[3]]))
            .collect()
    }

    pub fn safety_stops(&self) -> Vec<hil_bridge::Trip> {
        self.events
            .iter()
            .filter_map(|e| match e {
                Event::SafetyStop(t) => Some(*t),
                _ => None,
            })
            .collect()
    }
}
