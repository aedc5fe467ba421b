//! A DriveMaster and several VirtualDrives on one in-memory bus under simulated time,
//! with a toy plant per joint (inertia + viscous damping), stepped in lockstep.
#![allow(dead_code)]

use canopen::bus::{CanBus, MemBus, MemPort};
use canopen::cia301::NodeId;
use canopen::drive::{DriveConfig, DriveEvent, PlantFeedback, VirtualDrive};
use canopen::master::{DriveMaster, DriveSetup, MasterConfig, MasterEvent};
use canopen::{Frame, Instant};

pub const RATED_MNM: u32 = 2000;
pub const MAX_PERMILLE: u16 = 1500;
pub const COUNTS_PER_REV: u32 = 4096;
/// Plant inertia kg m^2 and damping N m s/rad.
const INERTIA: f64 = 0.01;
const DAMPING: f64 = 0.05;

pub fn node(n: u8) -> NodeId {
    NodeId::new(n).unwrap()
}

pub struct Plant {
    pub q: f64,
    pub qd: f64,
}

pub struct Sim {
    pub now: Instant,
    pub bus: MemBus,
    pub master: DriveMaster,
    pub mport: MemPort,
    pub drives: Vec<VirtualDrive>,
    pub dports: Vec<MemPort>,
    pub plants: Vec<Plant>,
    pub events: Vec<MasterEvent>,
    pub drive_events: Vec<(usize, DriveEvent)>,
    /// Every frame that went over the bus, with its time.
    pub log: Vec<(Instant, Frame)>,
    /// When false, `run_ms` lets time pass without master cycles (SYNC loss).
    pub cycling: bool,
}

impl Sim {
    pub fn new(n: usize) -> Self {
        Self::with(n, |_| {}, |_| {})
    }

    /// `n` drives, nodes 1..=n; `tweak_master`/`tweak_drive` edit the default configs.
    pub fn with(
        n: usize,
        tweak_master: impl FnOnce(&mut MasterConfig),
        mut tweak_drive: impl FnMut(&mut DriveConfig),
    ) -> Self {
        let setups = (1..=n as u8)
            .map(|i| DriveSetup {
                node: node(i),
                rated_torque_mnm: RATED_MNM,
                max_torque_permille: MAX_PERMILLE,
                counts_per_rev: COUNTS_PER_REV,
            })
            .collect();
        let mut mc = MasterConfig::new(setups);
        tweak_master(&mut mc);
        let bus = MemBus::new(256, mc.fd.is_some());
        let master = DriveMaster::new(mc).unwrap();
        let mport = bus.attach();
        let mut drives = Vec::new();
        let mut dports = Vec::new();
        for i in 1..=n as u8 {
            let mut dc = DriveConfig::new(node(i), RATED_MNM);
            tweak_drive(&mut dc);
            drives.push(VirtualDrive::new(dc).unwrap());
            dports.push(bus.attach());
        }
        let plants = (0..n).map(|_| Plant { q: 0.0, qd: 0.0 }).collect();
        Sim {
            now: Instant::ZERO,
            bus,
            master,
            mport,
            drives,
            dports,
            plants,
            events: Vec::new(),
            drive_events: Vec::new(),
            log: Vec::new(),
            cycling: true,
        }
    }

    /// Moves frames between the nodes until the bus is quiet.
    pub fn pump(&mut self) {
        loop {
            let mut moved = false;
            while let Some(f) = self.master.poll_transmit() {
                self.log.push((self.now, f));
                let _ = self.mport.send(&f);
                moved = true;
            }
            for (d, p) in self.drives.iter_mut().zip(&mut self.dports) {
                while let Some(f) = d.poll_transmit() {
                    self.log.push((self.now, f));
                    let _ = p.send(&f);
                    moved = true;
                }
            }
            while let Ok(Some(f)) = self.mport.try_recv() {
                self.master.handle_frame(self.now, &f);
                moved = true;
            }
            for (d, p) in self.drives.iter_mut().zip(&mut self.dports) {
                while let Ok(Some(f)) = p.try_recv() {
                    d.handle_frame(self.now, &f);
                    moved = true;
                }
            }
            if !moved {
                break;
            }
        }
        while let Some(e) = self.master.poll_event() {
            self.events.push(e);
        }
        for (i, d) in self.drives.iter_mut().enumerate() {
            while let Some(e) = d.poll_event() {
                self.drive_events.push((i, e));
            }
        }
    }

    fn next_deadline(&self) -> Option<Instant> {
        let mut t = self.master.poll_timeout();
        for d in &self.drives {
            t = match (t, d.poll_timeout()) {
                (Some(a), Some(b)) => Some(a.min(b)),
                (a, b) => a.or(b),
            };
        }
        t
    }

    /// Runs every timer due up to `until`, in time order.
    fn run_timers_until(&mut self, until: Instant) {
        while let Some(t) = self.next_deadline() {
            if t > until {
                break;
            }
            self.now = self.now.max(t);
            self.master.handle_timeout(self.now);
            for d in &mut self.drives {
                d.handle_timeout(self.now);
            }
            self.pump();
        }
        self.now = until;
    }

    /// Powers the drives on and starts the master's boot sequence.
    pub fn boot(&mut self) {
        for d in &mut self.drives {
            d.power_on(self.now);
        }
        self.pump();
        self.master.start(self.now);
        self.pump();
    }

    /// Advances `ms` milliseconds of 1 kHz cycles: plant step, feedback, master cycle.
    pub fn run_ms(&mut self, ms: u32) {
        for _ in 0..ms {
            let next = self.now.add_micros(1000);
            self.run_timers_until(next);
            for (i, d) in self.drives.iter_mut().enumerate() {
                let p = &mut self.plants[i];
                let tau = d.applied_torque_nm();
                p.qd += (tau - DAMPING * p.qd) / INERTIA * 1e-3;
                p.q += p.qd * 1e-3;
                let per_rad = COUNTS_PER_REV as f64 / std::f64::consts::TAU;
                d.set_feedback(PlantFeedback {
                    position_counts: (p.q * per_rad).round() as i32,
                    velocity_counts_per_s: (p.qd * per_rad).round() as i32,
                    torque_actual_permille: None,
                });
            }
            if self.cycling {
                self.master.cycle(self.now);
            }
            self.pump();
        }
    }

    /// Boots, configures and arms; asserts Operation Enabled everywhere.
    pub fn boot_and_arm(&mut self) {
        self.boot();
        self.run_ms(5);
        assert!(self.master.all_operational(), "{:?}", self.events);
        self.master.arm().unwrap();
        self.run_ms(6);
        assert!(self.master.all_enabled(), "{:?}", self.events);
    }

    pub fn take_events(&mut self) -> Vec<MasterEvent> {
        std::mem::take(&mut self.events)
    }
}
