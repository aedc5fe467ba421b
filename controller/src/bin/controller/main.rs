//! `controller`: the paper's VSDC + KVS + RDC cascade as an LCM process. Reads
//! HIL_JOINT_STATUS and HIL_CAMERA, publishes HIL_JOINT_COMMAND every cycle (zero torque while
//! not armed or when the status is stale), HIL_KVS_REFERENCE (with the unclamped torque demand)
//! and HIL_TARGET_ESTIMATE (optionally decimated) and HIL_CONTROLLER_STATUS at ~10 Hz. The robot
//! of the config picks the law: the 6-DOF arm (`core::Controller`) or the planar 2-DOF arm
//! ([`planar`]). Real-time mode runs 1 kHz on absolute CLOCK_MONOTONIC deadlines; lockstep mode
//! answers each joint status with one command, for a plant in lockstep.
//!
//! Syscalls per cycle matter (in the UML guest each is a ~8 us ptrace round trip): over udpm the
//! input is one non-blocking `recvmmsg` on the process's own socket ([`lcm::udpm_rx`]), liblcm only
//! publishes (one `sendmsg` per message, no receive thread), and the clock is read twice (wake-up
//! and end of cycle). Everything LCM stays on this thread; the QP worker is the library's.
//!
//! controller_status carries the compute time's mean, max, p50 and p99 per window (1 us bins,
//! from the wake-up to after the last publish) and the QP's status, solve time and iterations;
//! the exit summary prints p50/p99/max over the whole run. Known limits: in lockstep a camera
//! frame the plant publishes right after a status may reach the next cycle instead (it carries
//! its capture time, so VSDC places it correctly, but runs over udpm are not bit-for-bit
//! repeatable). Each arming session gets a fresh law, built (allocating, QP worker spawned)
//! before the session in an unarmed cycle or at start-up, never in an armed cycle.

mod config;
mod edge;
mod planar;

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use anyhow::Context;
use clap::{Parser, ValueEnum};
use edge::ControllerNode;
use lcm::udpm_rx::{UdpmRx, UdpmUrl, UrlError};

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum Mode {
    /// 1 kHz against the wall clock.
    Realtime,
    /// One command per received joint status.
    Lockstep,
}

#[derive(Parser, Debug)]
#[command(about = "Vision-guided manipulator controller (VSDC + KVS + RDC) over LCM")]
struct Args {
    /// Controller TOML (see controller/configs/).
    config: PathBuf,
    /// LCM URL.
    #[arg(long, default_value = lcm::DEFAULT_URL)]
    lcm_url: String,
    #[arg(long, value_enum, default_value_t = Mode::Realtime)]
    mode: Mode,
    /// Stop after this many seconds (real time: wall clock; lockstep: 1 ms per command).
    #[arg(long)]
    duration_s: Option<f64>,
    /// Real-time mode: SCHED_FIFO at this priority (1-99) and mlockall; logged when refused.
    #[arg(long)]
    rt_priority: Option<i32>,
    /// Read the input through liblcm subscriptions (its receive thread) even over udpm://,
    /// instead of the process's own socket on the group; for comparison and as a fallback.
    #[arg(long)]
    liblcm_input: bool,
    /// Publish HIL_KVS_REFERENCE / HIL_TARGET_ESTIMATE every N-th running cycle, overriding
    /// the config's `runtime.publish_decimation` (the hil bench in the UML guest thins them:
    /// each message costs every receiving process syscalls there).
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..))]
    publish_every: Option<u32>,
    /// Clock of the camera's capture times, overriding the config's `runtime.camera_time`.
    #[arg(long, value_enum)]
    camera_time: Option<config::CameraTime>,
}

/// SCHED_FIFO for this thread, then locked memory with glibc's heap kept resident
/// (`rt_clock::make_realtime`); each refusal is reported, not fatal. Called before anything is
/// built: in the UML guest the FIFO bridge and drives left a time-shared start-up starved
/// (3.7 s from exec to the first cycle, measured), and a heap that never trims or maps keeps
/// the QP worker's freed and re-grown buffers from faulting again.
fn make_realtime(priority: i32) {
    let rt = rt_clock::make_realtime(priority.clamp(1, 99));
    eprintln!("controller: {rt}");
    if rt.fifo.is_err() {
        eprintln!("controller: running time-shared");
    }
}

/// Set by SIGINT / SIGTERM: the loop ends at the next cycle and the summary is printed.
static STOP: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    STOP.store(true, Ordering::Relaxed);
}

fn install_signal_handlers() {
    let h = on_signal as extern "C" fn(libc::c_int) as libc::sighandler_t;
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe {
        libc::signal(libc::SIGINT, h);
        libc::signal(libc::SIGTERM, h);
    }
}

fn stopping() -> bool {
    STOP.load(Ordering::Relaxed)
}

/// CLOCK_MONOTONIC in ns, signed for the deadline arithmetic below.
fn monotonic_ns() -> i64 {
    rt_clock::now_ns() as i64
}

fn main() {
    if let Err(e) = run() {
        eprintln!("controller: error: {e:#}");
        std::process::exit(2);
    }
}

fn run() -> anyhow::Result<()> {
    let args = Args::parse();
    install_signal_handlers();
    if let (Mode::Realtime, Some(p)) = (args.mode, args.rt_priority) {
        make_realtime(p);
    }
    let mut cfg = config::load(&args.config)?;
    if let Some(n) = args.publish_every {
        cfg.runtime.publish_decimation = n;
    }
    if let Some(t) = args.camera_time {
        cfg.runtime.camera_time = t;
    }
    // udpm: input on our own socket (one recvmmsg per cycle, no liblcm receive thread); liblcm
    // only publishes. Other providers (memq://): liblcm subscriptions.
    let udpm = match UdpmUrl::parse(&args.lcm_url) {
        _ if args.liblcm_input => None,
        Err(UrlError::NotUdpm(_)) => None,
        Ok(url) => Some(
            UdpmRx::open(&url, edge::RX_SLOTS)
                .with_context(|| format!("own LCM receive socket on {}", args.lcm_url))?,
        ),
        Err(e) => return Err(e.into()),
    };
    let mut lcm = lcm::Lcm::open(&args.lcm_url)
        .map_err(|e| anyhow::anyhow!("opening {}: {e}", args.lcm_url))?;
    let mut node = ControllerNode::new(&mut lcm, cfg, udpm)
        .with_context(|| format!("{}", args.config.display()))?;
    let cycles = args
        .duration_s
        .map(|s| (s * 1e3).round().max(0.0) as u64)
        .unwrap_or(u64::MAX);
    eprintln!(
        "controller: {} with {:?} mode on {}",
        args.config.display(),
        args.mode,
        args.lcm_url
    );
    match args.mode {
        Mode::Realtime => realtime(&mut lcm, &mut node, cycles)?,
        Mode::Lockstep => lockstep(&mut lcm, &mut node, cycles)?,
    }
    for (cycle, from, to) in node.transitions.kept() {
        eprintln!("controller: {from:?} -> {to:?} (cycle {cycle})");
    }
    if node.transitions.count > node.transitions.kept().len() {
        eprintln!(
            "controller: {} more gate changes not kept",
            node.transitions.count - node.transitions.kept().len()
        );
    }
    let h = &node.compute;
    eprintln!(
        "controller: done; compute time over {} cycles: p50 {:.0} us, p99 {:.0} us, max {:.1} us \
         (1 us bins); {:?}",
        h.count(),
        h.quantile(0.5),
        h.quantile(0.99),
        h.max_us(),
        node.counters()
    );
    if let Some(q) = node.qp_counters() {
        eprintln!("controller: QP (last session) {q:?}");
    }
    if let Some(v) = node.vsdc_counters() {
        eprintln!("controller: VSDC (last session) {v:?}");
    }
    Ok(())
}

/// 1 kHz on absolute deadlines for `cycles` periods of wall time. A wake-up a period or more
/// late (a stall of this process or the whole machine) skips the lost slots instead of running
/// them back to back: a burst of catch-up cycles would step the law faster than time passes.
fn realtime(lcm: &mut lcm::Lcm, node: &mut ControllerNode, cycles: u64) -> anyhow::Result<()> {
    const PERIOD_NS: i64 = 1_000_000;
    let mut deadline = monotonic_ns();
    let end = deadline.saturating_add(
        i64::try_from(cycles)
            .unwrap_or(i64::MAX)
            .saturating_mul(PERIOD_NS),
    );
    while deadline < end {
        if stopping() {
            break;
        }
        deadline += PERIOD_NS;
        rt_clock::sleep_until_ns(deadline as u64);
        let start = monotonic_ns();
        let late = start - deadline;
        node.woke_late(late / 1000, PERIOD_NS / 1000);
        if late >= PERIOD_NS {
            deadline += late / PERIOD_NS * PERIOD_NS;
        }
        match node.realtime_cycle(lcm, start / 1000) {
            // A signal may interrupt liblcm's wait: that is the stop request, not an error.
            Err(_) if stopping() => break,
            r => r?,
        }
        node.finish_cycle(lcm, (monotonic_ns() - start) as f64 * 1e-3)?;
    }
    Ok(())
}

fn lockstep(lcm: &mut lcm::Lcm, node: &mut ControllerNode, cycles: u64) -> anyhow::Result<()> {
    let mut k = 0;
    while k < cycles && !stopping() {
        let start = monotonic_ns();
        let polled = match node.lockstep_poll(lcm, start / 1000) {
            Err(_) if stopping() => break,
            r => r?,
        };
        if polled {
            node.finish_cycle(lcm, (monotonic_ns() - start) as f64 * 1e-3)?;
            k += 1;
            continue;
        }
        // Nothing new for 100 ms: our last command may have been lost; say it again.
        match node.wait_input(lcm, Duration::from_millis(100)) {
            Err(_) if stopping() => break,
            Ok(false) => node.resend(lcm)?,
            r => {
                r?;
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use lcmtypes::channels;
    use lcmtypes::hil::{CameraMeasurement, JointStatus};

    use super::*;

    /// The whole cycle (LCM dispatch, decode_into, controller step, four publishes) allocates
    /// nothing once the session's controller is built.
    #[test]
    fn realtime_cycle_does_not_allocate_jacobian() {
        cycles_do_not_allocate("configs/m16ib_jacobian.toml");
    }

    /// The optimal law with the QP on the library's worker thread: that thread allocates, the
    /// loop thread does not.
    #[test]
    fn realtime_cycle_does_not_allocate_optimal_threaded() {
        cycles_do_not_allocate("configs/m16ib_constrained.toml");
        let cfg = config::load(
            &PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("configs/m16ib_constrained.toml"),
        )
        .unwrap();
        assert!(cfg.controller.threaded_qp);
    }

    /// An M-16iB joint status of session 1, every drive enabled, off the wrist singularity.
    fn armed_m16ib_status() -> JointStatus {
        JointStatus {
            session_id: 1,
            num_joints: 6,
            q_motor: vec![0.0, -20.0, -10.0, 0.0, -30.0, 0.0],
            qd_motor: vec![0.0; 6],
            tau_measured: vec![0.0; 6],
            tau_commanded: vec![0.0; 6],
            drive_state: vec![JointStatus::ENABLED; 6],
            fault_code: vec![0; 6],
            ..Default::default()
        }
    }

    /// A node on a memq:// handle with the shipped config `rel` (relative to the crate).
    fn memq_node(rel: &str) -> (lcm::Lcm, ControllerNode) {
        let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(rel);
        let mut lcm = lcm::Lcm::memq().unwrap();
        let node = ControllerNode::new(&mut lcm, config::load(&path).unwrap(), None).unwrap();
        (lcm, node)
    }

    /// Each status window reports its own compute-time percentiles, consistent with its max.
    #[test]
    fn status_carries_window_compute_percentiles() {
        let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("configs/m16ib_jacobian.toml");
        let cfg = config::load(&path).unwrap();
        let mut lcm = lcm::Lcm::memq().unwrap();
        let seen = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
        let s2 = seen.clone();
        lcm.subscribe(
            channels::HIL_CONTROLLER_STATUS,
            move |_, m: lcmtypes::hil::ControllerStatus| s2.lock().unwrap().push(m),
        )
        .unwrap();
        let mut node = ControllerNode::new(&mut lcm, cfg, None).unwrap();
        let st = armed_m16ib_status();
        for k in 0..300 {
            let s = JointStatus {
                seq: k,
                utime: k * 1000,
                ..st.clone()
            };
            lcm.publish(channels::HIL_JOINT_STATUS, &s).unwrap();
            let t0 = std::time::Instant::now();
            node.realtime_cycle(&mut lcm, k * 1000).unwrap();
            let us = t0.elapsed().as_secs_f64() * 1e6;
            node.finish_cycle(&mut lcm, us).unwrap();
        }
        node.pump(&mut lcm).unwrap();
        let seen = seen.lock().unwrap();
        assert_eq!(seen.len(), 3, "one status per 100 cycles");
        for m in seen.iter() {
            assert_eq!(m.window_cycles, 100);
            assert!(m.compute_time_p50_us >= 1.0, "{m:?}");
            assert!(m.compute_time_p50_us <= m.compute_time_p99_us, "{m:?}");
            // Upper bin edges: p99 is at most 1 us above the largest sample.
            assert!(
                m.compute_time_p99_us <= m.compute_time_max_us + 1.0,
                "{m:?}"
            );
            // Markov: at most half the samples reach twice the mean, so p50 <= 2 mean (+1 bin).
            assert!(
                m.compute_time_p50_us <= 2.0 * m.compute_time_mean_us + 1.0,
                "{m:?}"
            );
        }
    }

    /// A session starts on a law built before it: the first armed cycle allocates nothing (no
    /// QP set-up, no worker spawn), also after a disarm; only a re-arm straight from one
    /// session into the next, with no unarmed cycle between, builds in an armed cycle.
    #[test]
    fn sessions_start_on_a_prebuilt_law() {
        let (mut lcm, mut node) = memq_node("configs/m16ib_constrained.toml");
        // The session of each status is set below.
        let mut st = armed_m16ib_status();
        let mut k = 0;
        // Allocations of each cycle, for statuses of these sessions in turn.
        let mut run = |lcm: &mut lcm::Lcm, node: &mut ControllerNode, sessions: &[i64]| {
            let mut allocs = Vec::new();
            for &session in sessions {
                k += 1;
                st.seq = k;
                st.utime = k * 1000;
                st.session_id = session;
                lcm.publish(channels::HIL_JOINT_STATUS, &st).unwrap();
                allocs.push(alloc_counter::count(|| {
                    node.realtime_cycle(lcm, k * 1000).unwrap()
                }));
            }
            allocs
        };
        run(&mut lcm, &mut node, &[0, 0]);
        let first = run(&mut lcm, &mut node, &[7, 7, 7]);
        assert_eq!(
            first,
            [0, 0, 0],
            "allocations per cycle of the first session"
        );
        // Disarmed: the first unarmed cycle joins the old worker and builds the next law.
        let unarmed = run(&mut lcm, &mut node, &[0, 0]);
        assert!(unarmed[0] > 0 && unarmed[1] == 0, "{unarmed:?}");
        let second = run(&mut lcm, &mut node, &[8, 8]);
        assert_eq!(
            second,
            [0, 0],
            "allocations per cycle of the second session"
        );
        assert_eq!(node.counters().laws_built_armed, 0);
        run(&mut lcm, &mut node, &[9]);
        let c = node.counters();
        assert_eq!((c.laws_built_armed, c.running), (1, 6), "{c:?}");
    }

    /// A freeze of the whole machine is not a silent plant: lateness of this process beyond a
    /// period is left out of the status age; a status that stays away is still stale.
    #[test]
    fn own_stall_does_not_make_the_status_stale() {
        let (mut lcm, mut node) = memq_node("configs/m16ib_jacobian.toml");
        let st = armed_m16ib_status();
        lcm.publish(channels::HIL_JOINT_STATUS, &st).unwrap();
        node.realtime_cycle(&mut lcm, 0).unwrap();
        // Woke 34 ms late (stale bound 5 ms): the status is 35 ms old, 1 ms of it awake.
        node.woke_late(34_000, 1000);
        node.realtime_cycle(&mut lcm, 35_000).unwrap();
        assert_eq!(node.counters().running, 2);
        // On time from then on: 4 ms awake is within the bound, 6 ms is not.
        node.realtime_cycle(&mut lcm, 38_000).unwrap();
        assert_eq!(node.counters().running, 3);
        node.realtime_cycle(&mut lcm, 41_000).unwrap();
        let c = node.counters();
        assert_eq!((c.running, c.stale), (3, 1), "{c:?}");
    }

    /// A PSD frame carries no range: the 6-DOF law drops it, counts it, and keeps running.
    #[test]
    fn psd_frames_are_dropped_by_the_6dof_law() {
        let (mut lcm, mut node) = memq_node("configs/m16ib_jacobian.toml");
        let st = armed_m16ib_status();
        for k in 0..100 {
            let s = JointStatus {
                seq: k,
                utime: k * 1000,
                ..st.clone()
            };
            lcm.publish(channels::HIL_JOINT_STATUS, &s).unwrap();
            if k % 33 == 10 {
                let psd = CameraMeasurement {
                    valid: true,
                    kind: CameraMeasurement::PSD_POINT,
                    capture_utime: (k - 10) * 1000,
                    image_point: [0.1, 0.0],
                    ..Default::default()
                };
                lcm.publish(channels::HIL_CAMERA, &psd).unwrap();
            }
            node.realtime_cycle(&mut lcm, k * 1000).unwrap();
        }
        let c = node.counters();
        assert_eq!((c.camera_dropped, c.camera_used), (3, 0), "{c:?}");
        assert_eq!(c.running, 100, "{c:?}");
    }

    /// A status whose joint count is not the model's is malformed: zero torque, counted.
    #[test]
    fn status_with_the_wrong_joint_count_is_malformed() {
        let (mut lcm, mut node) = memq_node("configs/planar2dof_constrained.toml");
        let six = JointStatus {
            q_motor: vec![0.1; 6],
            ..armed_m16ib_status()
        };
        for k in 0..10 {
            lcm.publish(
                channels::HIL_JOINT_STATUS,
                &JointStatus {
                    seq: k,
                    ..six.clone()
                },
            )
            .unwrap();
            node.realtime_cycle(&mut lcm, k * 1000).unwrap();
        }
        let c = node.counters();
        assert_eq!((c.malformed, c.running), (10, 0), "{c:?}");
    }

    /// The udpm path (own socket, one recvmmsg per cycle, decode in place) allocates nothing
    /// either. Runs in a fresh network namespace so multicast stays on its `lo`.
    #[test]
    fn realtime_cycle_over_udpm_does_not_allocate() {
        const T: &str = "tests::realtime_cycle_over_udpm_does_not_allocate";
        if std::env::var("CONTROLLER_UNIT_NETNS").is_ok_and(|v| v == T) {
            return cycles_do_not_allocate_on(
                "configs/m16ib_jacobian.toml",
                Some("udpm://239.255.76.97:7697?ttl=0"),
            );
        }
        let exe = std::env::current_exe().unwrap();
        let script = "ip link set lo up && ip route add 224.0.0.0/4 dev lo && exec \"$@\"";
        let out = std::process::Command::new("unshare")
            .args(["-n", "--", "sh", "-c", script, "sh"])
            .arg(&exe)
            .args([T, "--exact", "--test-threads=1"])
            .env("CONTROLLER_UNIT_NETNS", T)
            .output()
            .expect("spawn unshare (needs util-linux and root)");
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success() && stdout.contains("1 passed"),
            "inner run under `unshare -n` failed ({}): {stdout}{}",
            out.status,
            String::from_utf8_lossy(&out.stderr)
        );
    }

    /// The planar 2-DOF law (PSD frames, QP on the worker thread) allocates nothing either.
    #[test]
    fn realtime_cycle_does_not_allocate_planar() {
        cycles_do_not_allocate("configs/planar2dof_constrained.toml");
    }

    #[test]
    fn the_counter_counts() {
        assert_eq!(
            alloc_counter::count(|| drop(std::hint::black_box(vec![1u8; 10]))),
            1
        );
    }

    fn cycles_do_not_allocate(rel: &str) {
        cycles_do_not_allocate_on(rel, None);
    }

    /// `udpm`: the node reads its own socket on that URL and the statuses come from a second
    /// (publish-only) handle; otherwise everything goes over one memq:// handle.
    fn cycles_do_not_allocate_on(rel: &str, udpm: Option<&str>) {
        let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(rel);
        let cfg = config::load(&path).unwrap();
        let optimal = cfg.controller.kvs_law == controller::core::KvsLaw::Optimal;
        let (mut lcm, mut feeder, direct) = match udpm {
            Some(url) => {
                let ep = UdpmUrl::parse(url).unwrap();
                (
                    lcm::Lcm::open(url).unwrap(),
                    Some(lcm::Lcm::open(url).unwrap()),
                    Some(UdpmRx::open(&ep, edge::RX_SLOTS).unwrap()),
                )
            }
            None => (lcm::Lcm::memq().unwrap(), None, None),
        };
        let planar = cfg.runtime.psd_plane_z_m.is_some();
        let mut node = ControllerNode::new(&mut lcm, cfg, direct).unwrap();
        let n = if planar { 2 } else { 6 };
        let mut st = JointStatus {
            session_id: 1,
            num_joints: n as i32,
            q_motor: if planar {
                vec![0.5, 1.0]
            } else {
                vec![0.0, -20.0, -10.0, 0.0, -30.0, 0.0]
            },
            qd_motor: vec![0.0; n],
            tau_measured: vec![0.0; n],
            tau_commanded: vec![0.0; n],
            drive_state: vec![JointStatus::ENABLED; n],
            fault_code: vec![0; n],
            ..Default::default()
        };
        let mut cam = CameraMeasurement {
            valid: true,
            kind: if planar {
                CameraMeasurement::PSD_POINT
            } else {
                CameraMeasurement::STEREO_POSE
            },
            position: [0.05, 0.0, 0.6],
            orientation: [1.0, 0.0, 0.0, 0.0],
            // PSD: 25 mm from the tip at the 0.5 m plane.
            image_point: [0.05, -0.05],
            position_sigma: 0.001,
            ..Default::default()
        };
        let mut run = |lcm: &mut lcm::Lcm, node: &mut ControllerNode, from: i64, to: i64| {
            for k in from..to {
                st.seq = k;
                st.utime = k * 1000;
                let f = feeder.as_mut().unwrap_or(&mut *lcm);
                f.publish(channels::HIL_JOINT_STATUS, &st).unwrap();
                if k % 33 == 0 {
                    cam.capture_utime = (k - 33).max(0) * 1000;
                    cam.publish_utime = k * 1000;
                    cam.seq = k / 33;
                    f.publish(channels::HIL_CAMERA, &cam).unwrap();
                }
                node.realtime_cycle(lcm, k * 1000).unwrap();
                node.finish_cycle(lcm, 10.0).unwrap();
            }
        };
        run(&mut lcm, &mut node, 0, 500);
        let n = alloc_counter::count(|| run(&mut lcm, &mut node, 500, 5500));
        let c = node.counters();
        // Over udpm a datagram may land a cycle late: then that cycle reuses the last status.
        assert!(c.running >= 5490, "{c:?}");
        assert_eq!((c.undecodable, c.not_lcm, c.malformed), (0, 0, 0), "{c:?}");
        assert!(c.camera_used > 100 && c.camera_dropped == 0, "{c:?}");
        assert_eq!(n, 0, "{n} allocations in 5000 cycles");
        assert_eq!(node.qp_counters().is_some(), optimal);
        if let Some(q) = node.qp_counters() {
            assert!(q.requests > 100, "{q:?}");
        }
    }
}
