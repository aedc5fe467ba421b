//! The LCM side of the `virtual-drives` binary (included there with `#[path]`; the library
//! does not export it).
//!
//! [`CellPublisher`]: the camera measurements (`HIL_CAMERA`) and the target truth
//! (`HIL_TARGET_TRUTH`) of the [`Simulation`] the drives step, converted exactly as the sim
//! topology's edge (`sim_plant::edge`) does, so a controller closes the loop over the hil
//! topology as it does over the sim one. It only publishes: under liblcm's udpm every
//! subscribing instance receives every message on the group (a receive thread and a notify
//! pipe, about 5 syscalls per message), while a publish-only instance costs one `sendto`.
//!
//! [`InjectListener`]: fault injection over LCM, `hil::drive_inject` messages on
//! `HIL_DRIVE_INJECT`. The listener needs its own subscribing handle; the binary opens it on a separate URL so that
//! its receive thread sees only injection traffic, not the 1 kHz status and command streams.

use crossbeam_channel::{Receiver, Sender, TrySendError};
use lcm::Lcm;
use lcmtypes::channels;
use lcmtypes::hil::{CameraMeasurement as CameraMsg, DriveInject, TargetTruth};
use sim_plant::edge;
use sim_plant::sim::Simulation;

/// Injections waiting for the loop; more are dropped (and counted).
const INJECT_QUEUE: usize = 64;

/// Reused messages for the camera and the truth; publishing allocates nothing once the
/// encode buffer of the handle has grown to the message size.
#[derive(Default)]
pub struct CellPublisher {
    camera: CameraMsg,
    truth: TargetTruth,
    truth_seq: i64,
    /// The truth goes out every `truth_every`-th call (0 and 1: every call, as sim-plant).
    truth_every: u32,
    calls: u64,
    /// Added to every published time [us]: the host clock minus the simulation's clock.
    clock_offset_us: i64,
    /// Messages published so far (camera, truth).
    pub published: (u64, u64),
}

impl CellPublisher {
    /// Publishes the truth on every `truth_every`-th call (0 or 1: every call).
    pub fn new(truth_every: u32) -> Self {
        CellPublisher {
            truth_every,
            ..Default::default()
        }
    }

    /// Stamps what is published from now on in the host clock: `host_now_us` is the host's
    /// CLOCK_MONOTONIC [us] at the simulation's current instant. In the hil topology the bridge
    /// stamps joint status with that clock, so the report can match the target truth against
    /// the controller's estimates, and a camera capture time means the same instant to both.
    /// Without a call the simulation's own time is published (as sim-plant does).
    pub fn set_host_clock(&mut self, host_now_us: u64, sim: &Simulation) {
        self.clock_offset_us = host_now_us as i64 - sim.now_us();
    }

    /// Publishes the camera measurements due by the simulation's time now and the target truth
    /// of the state now (call once per simulation step).
    pub fn publish(&mut self, sim: &mut Simulation, lcm: &mut Lcm) -> lcm::Result<()> {
        let off = self.clock_offset_us;
        while let Some(m) = sim.poll_camera() {
            edge::fill_camera(&mut self.camera, &m);
            self.camera.capture_utime += off;
            self.camera.publish_utime += off;
            lcm.publish(channels::HIL_CAMERA, &self.camera)?;
            self.published.0 += 1;
        }
        self.calls += 1;
        if self.truth_every > 1 && (self.calls - 1) % self.truth_every as u64 != 0 {
            return Ok(());
        }
        edge::fill_truth(&mut self.truth, sim, self.truth_seq);
        self.truth.utime += off;
        self.truth_seq += 1;
        lcm.publish(channels::HIL_TARGET_TRUTH, &self.truth)?;
        self.published.1 += 1;
        Ok(())
    }
}

/// Receives injections from `HIL_DRIVE_INJECT` on its own handle.
pub struct InjectListener {
    lcm: Lcm,
    rx: Receiver<DriveInject>,
    dropped: Receiver<()>,
}

impl InjectListener {
    /// Opens `url` and subscribes to `HIL_DRIVE_INJECT`.
    pub fn open(url: &str) -> lcm::Result<Self> {
        Self::with(Lcm::open(url)?)
    }

    /// Subscribes on an open handle (tests use `memq://`).
    pub fn with(mut lcm: Lcm) -> lcm::Result<Self> {
        let (tx, rx) = crossbeam_channel::bounded::<DriveInject>(INJECT_QUEUE);
        let (dtx, dropped) = crossbeam_channel::bounded::<()>(INJECT_QUEUE);
        let push = move |tx: &Sender<DriveInject>, m: DriveInject| {
            if let Err(TrySendError::Full(_)) = tx.try_send(m) {
                let _ = dtx.try_send(());
            }
        };
        lcm.subscribe(channels::HIL_DRIVE_INJECT, move |_, m: DriveInject| {
            push(&tx, m)
        })?;
        Ok(InjectListener { lcm, rx, dropped })
    }

    /// liblcm's fd: readable when a message waits (for the loop's `ppoll`).
    pub fn fileno(&self) -> std::os::fd::RawFd {
        self.lcm.fileno()
    }

    /// Dispatches what liblcm has queued (no waiting) and returns the next injection, if any.
    pub fn poll(&mut self) -> lcm::Result<Option<DriveInject>> {
        while self.lcm.handle_timeout(std::time::Duration::ZERO)? {}
        Ok(self.rx.try_recv().ok())
    }

    /// Injections lost because the loop did not keep up.
    pub fn dropped(&self) -> usize {
        self.dropped.len()
    }

    /// The handle, for publishing into it in tests.
    #[cfg(test)]
    pub fn lcm_mut(&mut self) -> &mut Lcm {
        &mut self.lcm
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use lcmtypes::hil::CameraMeasurement;
    use sim_plant::scenario::Scenario;
    use std::sync::{Arc, Mutex};

    fn sim() -> Simulation {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/scenarios/planar2dof_beacon.toml"
        );
        let s = Scenario::load(std::path::Path::new(path)).expect("scenario");
        Simulation::from_scenario(&s).expect("simulation")
    }

    type Recorded<T> = Arc<Mutex<Vec<T>>>;

    /// A memq:// handle that records every camera and truth message published on it.
    fn recording_lcm() -> (Lcm, Recorded<CameraMeasurement>, Recorded<TargetTruth>) {
        let mut lcm = Lcm::memq().unwrap();
        let cams: Recorded<CameraMeasurement> = Arc::default();
        let truths: Recorded<TargetTruth> = Arc::default();
        let (c2, t2) = (cams.clone(), truths.clone());
        lcm.subscribe(channels::HIL_CAMERA, move |_, m: CameraMeasurement| {
            c2.lock().unwrap().push(m)
        })
        .unwrap();
        lcm.subscribe(channels::HIL_TARGET_TRUTH, move |_, m: TargetTruth| {
            t2.lock().unwrap().push(m)
        })
        .unwrap();
        (lcm, cams, truths)
    }

    #[test]
    fn host_clock_stamps_truth_and_camera_in_the_bridges_time() {
        let mut sim = sim();
        let (mut lcm, cams, truths) = recording_lcm();
        let mut p = CellPublisher::new(1);
        let n = sim.plant().nv();
        // The host clock runs 5 s ahead of the simulation, and after step 100 a 40 ms stall
        // (a grid restart) moves it 40 ms further.
        let mut host_us = 5_000_000u64;
        for k in 0..200 {
            sim.step_with_torque(&vec![0.0; n]).unwrap();
            host_us += if k == 100 { 41_000 } else { 1_000 };
            p.set_host_clock(host_us, &sim);
            p.publish(&mut sim, &mut lcm).unwrap();
            while lcm.handle_timeout(std::time::Duration::ZERO).unwrap() {}
        }
        let truths = truths.lock().unwrap();
        assert_eq!(truths[0].utime, 5_001_000);
        assert_eq!(truths[199].utime, 5_240_000);
        let cams = cams.lock().unwrap();
        assert!(!cams.is_empty());
        // Each camera message is stamped when it is published; its capture time keeps the
        // latency it had in simulated time.
        for c in cams.iter() {
            assert!(c.publish_utime > 5_000_000, "{c:?}");
            assert!((c.publish_utime - c.capture_utime) < 40_000, "{c:?}");
        }
    }

    #[test]
    fn camera_and_truth_follow_the_drives_steps() {
        let mut sim = sim();
        let (mut lcm, cams, truths) = recording_lcm();
        let mut p = CellPublisher::new(1);
        let n = sim.plant().nv();
        for _ in 0..200 {
            sim.step_with_torque(&vec![0.0; n]).unwrap();
            p.publish(&mut sim, &mut lcm).unwrap();
            while lcm.handle_timeout(std::time::Duration::ZERO).unwrap() {}
        }
        let truths = truths.lock().unwrap();
        assert_eq!(truths.len(), 200);
        // One truth per 1 ms step, stamped with the simulation time.
        assert_eq!(truths[0].utime, 1000);
        assert_eq!(truths[199].utime, 200_000);
        assert_eq!(truths[199].seq, 199);
        assert_eq!(
            truths[199].position,
            <[f64; 3]>::from(sim.truth().pose.translation.vector)
        );
        // The scenario's camera rate over 0.2 s, in capture order.
        let cams = cams.lock().unwrap();
        assert!(!cams.is_empty());
        assert_eq!(p.published, (cams.len() as u64, 200));
        assert!(cams.windows(2).all(|w| w[1].seq > w[0].seq));
        assert!(cams.iter().all(|c| c.publish_utime >= c.capture_utime));
        // Wrong torque length is an error, not a panic.
        assert!(sim.step_with_torque(&[0.0]).is_err() || n == 1);
    }

    #[test]
    fn truth_every_nth_step() {
        let mut sim = sim();
        let mut lcm = Lcm::memq().unwrap();
        let n = sim.plant().nv();
        let mut p = CellPublisher::new(10);
        for _ in 0..25 {
            sim.step_with_torque(&vec![0.0; n]).unwrap();
            p.publish(&mut sim, &mut lcm).unwrap();
        }
        // Steps 1, 11 and 21.
        assert_eq!(p.published.1, 3);
    }

    #[test]
    fn injections_arrive_over_lcm_in_order() {
        let mut l = InjectListener::with(Lcm::memq().unwrap()).unwrap();
        assert_eq!(l.poll().unwrap(), None);
        let sent = [
            DriveInject {
                seq: 1,
                when: DriveInject::AT_MS,
                node: 2,
                action: DriveInject::SILENT,
                ..Default::default()
            },
            DriveInject {
                seq: 2,
                when: DriveInject::AT_SYNC,
                at: 300,
                node: 1,
                action: DriveInject::FAULT,
                param: 0x2310,
                ..Default::default()
            },
        ];
        for m in &sent {
            l.lcm_mut().publish(channels::HIL_DRIVE_INJECT, m).unwrap();
        }
        assert_eq!(l.poll().unwrap().as_ref(), Some(&sent[0]));
        assert_eq!(l.poll().unwrap().as_ref(), Some(&sent[1]));
        assert_eq!(l.poll().unwrap(), None);
        assert_eq!(l.dropped(), 0);
    }

    #[test]
    fn a_full_queue_counts_what_it_drops() {
        let mut l = InjectListener::with(Lcm::memq().unwrap()).unwrap();
        let m = DriveInject::default();
        for _ in 0..INJECT_QUEUE + 3 {
            l.lcm_mut().publish(channels::HIL_DRIVE_INJECT, &m).unwrap();
        }
        let mut got = 0;
        while l.poll().unwrap().is_some() {
            got += 1;
        }
        assert_eq!((got, l.dropped()), (INJECT_QUEUE, 3));
    }
}
