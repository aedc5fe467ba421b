//! The `controller` binary as a process. The closed-loop and staleness tests run in a private
//! network namespace (`unshare -n`, multicast routed over `lo`) by re-executing this test
//! binary, so udpm traffic never leaves it; the plant side is sim-plant's own `PlantNode` in
//! this process, in lockstep, the way the `sim-plant --mode lockstep` binary drives it.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use lcm::Lcm;
use lcmtypes::channels;
use lcmtypes::hil::{ControllerStatus, JointCommand, JointStatus, KvsReference};
use robot_model::{AnthropomorphicArm, Coordinates, Model};
use sim_plant::edge::PlantNode;
use sim_plant::scenario::Scenario;
use sim_plant::sim::{Operator, Simulation};

/// A non-default group/port, so even a leaked packet could not reach a real LCM network.
const URL: &str = "udpm://239.255.76.98:7698?ttl=0";

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn spawn_controller(cfg: &Path, mode: &str, seconds: f64) -> Child {
    Command::new(env!("CARGO_BIN_EXE_controller"))
        .arg(cfg)
        .args(["--lcm-url", URL, "--mode", mode, "--duration-s"])
        .arg(seconds.to_string())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn controller")
}

/// The whole number right after `key` in the controller's stderr (its exit summary); fails
/// the test naming `key` when there is none.
fn number_after(err: &str, key: &str) -> u64 {
    err.split(key)
        .nth(1)
        .map(|r| {
            r.chars()
                .take_while(char::is_ascii_digit)
                .collect::<String>()
        })
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no number after {key:?} in: {err}"))
}

fn stderr_of(child: &mut Child) -> String {
    let mut s = String::new();
    if let Some(mut e) = child.stderr.take() {
        let _ = e.read_to_string(&mut s);
    }
    s
}

/// A config file in `dir` built from `controller/configs/<name>` with `edit` applied to the text.
fn config_from(dir: &Path, name: &str, edit: impl Fn(String) -> String) -> PathBuf {
    let src = root().join("controller/configs").join(name);
    let text = std::fs::read_to_string(&src).expect("config");
    // Keep robot_dir valid from the temp dir.
    let robots = root().join("robot-model/robots");
    let text = text.replace(
        "robot_dir = \"../../robot-model/robots/",
        &format!("robot_dir = \"{}/", robots.display()),
    );
    let p = dir.join(name);
    std::fs::write(&p, edit(text)).expect("write config");
    p
}

#[test]
fn bad_config_is_an_error_naming_the_field() {
    let dir = tempfile::tempdir().unwrap();
    type Case = (&'static str, fn(String) -> String, &'static str);
    let cases: [Case; 4] = [
        (
            "stale",
            |t| t.replace("stale_status_ms = 5.0", "stale_status_ms = -1.0"),
            "runtime.stale_status_ms",
        ),
        (
            "gain",
            |t| t.replace("k_kvs = [2.0, 2.0, 2.0]", "k_kvs = \"fast\""),
            "k_kvs",
        ),
        (
            "unknown",
            |t| t.replace("[runtime]", "[runtime]\nstale_ms = 3.0"),
            "stale_ms",
        ),
        (
            "robot",
            |t| {
                let s = t.find("robot_dir").unwrap();
                let e = s + t[s..].find('\n').unwrap();
                format!("{}robot_dir = \"/nonexistent\"{}", &t[..s], &t[e..])
            },
            "runtime.robot_dir",
        ),
    ];
    for (tag, edit, field) in cases {
        let sub = dir.path().join(tag);
        std::fs::create_dir(&sub).unwrap();
        let cfg = config_from(&sub, "m16ib_jacobian.toml", edit);
        let out = Command::new(env!("CARGO_BIN_EXE_controller"))
            .arg(&cfg)
            .args([
                "--lcm-url",
                "memq://",
                "--mode",
                "lockstep",
                "--duration-s",
                "0",
            ])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{tag}: {err}");
        assert!(err.contains(field), "{tag}: `{field}` not in: {err}");
        assert!(
            err.contains("m16ib_jacobian.toml"),
            "{tag}: file not named: {err}"
        );
    }
}

#[test]
fn shipped_configs_load() {
    for name in [
        "m16ib_jacobian",
        "m16ib_saturating",
        "m16ib_constrained",
        "m16ib_approach_equal",
        "m16ib_approach_x",
        "m16ib_jacobian_oscillator",
        "planar2dof_constrained",
    ] {
        let p = root()
            .join("controller/configs")
            .join(format!("{name}.toml"));
        let out = Command::new(env!("CARGO_BIN_EXE_controller"))
            .arg(&p)
            .args([
                "--lcm-url",
                "memq://",
                "--mode",
                "realtime",
                "--duration-s",
                "0.01",
            ])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "{name}: {err}");
        // Nobody publishes a status: every cycle is zero torque, none running.
        assert!(err.contains("running: 0"), "{name}: {err}");
    }
}

/// The paper harness's plant: off the J5 = 0 singularity, sensor 0.4 m behind `camera`.
fn swinging_scenario() -> Scenario {
    let p = root().join("sim-plant/scenarios/m16ib_swinging.toml");
    let mut s = Scenario::load(&p).expect("scenario");
    s.initial.q = vec![0.0, -0.2, -0.1, 0.0, -0.6, 0.0];
    s.camera.mount_xyz = [0.0, 0.0, -0.4];
    s
}

#[test]
fn lockstep_against_sim_plant_converges_within_torque_limits() {
    netns_reexec::reexec!("lockstep_against_sim_plant_converges_within_torque_limits");
    lockstep_converges("m16ib_jacobian.toml", false, 3.0);
}

/// Fig 12's optimal law through the binary; the QP inline (`threaded_qp = false`) so the
/// debug-build solve time cannot make plans late.
#[test]
fn lockstep_constrained_optimal_converges() {
    netns_reexec::reexec!("lockstep_constrained_optimal_converges");
    lockstep_converges("m16ib_constrained.toml", true, 3.0);
}

/// Messages collected by an LCM handler.
type Shared<T> = Arc<Mutex<Vec<T>>>;

/// Subscribes `channel` and collects every message, with a queue deep enough that a test that
/// blocks on the controller process (for its exit) loses none.
fn collect<M: lcmtypes::Message + Send + 'static>(lcm: &mut Lcm, channel: &str) -> Shared<M> {
    let got: Shared<M> = Arc::default();
    let g = got.clone();
    let id = lcm
        .subscribe(channel, move |_, m: M| g.lock().unwrap().push(m))
        .unwrap();
    lcm.set_queue_capacity(id, 100_000).unwrap();
    got
}

/// The controller's output as a lockstep test records it.
struct Recorded {
    commands: Shared<JointCommand>,
    references: Shared<KvsReference>,
    statuses: Shared<ControllerStatus>,
}

/// The plant of `scenario`, armed, on a fresh handle of the test's group, and the recorders of
/// what the controller publishes.
fn armed_plant(scenario: &Scenario) -> (Lcm, PlantNode, Recorded) {
    let mut sim = Simulation::from_scenario(scenario).unwrap();
    sim.operator(Operator::Arm);
    let mut lcm = Lcm::open(URL).unwrap();
    let node = PlantNode::new(&mut lcm, sim).unwrap();
    let rec = Recorded {
        commands: collect(&mut lcm, channels::HIL_JOINT_COMMAND),
        references: collect(&mut lcm, channels::HIL_KVS_REFERENCE),
        statuses: collect(&mut lcm, channels::HIL_CONTROLLER_STATUS),
    };
    (lcm, node, rec)
}

/// Dispatches every message that reached `lcm` before this call: publishes a marker and
/// handles traffic until it comes back (udpm hands a handle its own publishes, in order with
/// the others), within 10 s.
fn drain(lcm: &mut Lcm) {
    const MARK: &str = "BIN_CONTROLLER_TEST_DRAIN";
    let back = collect::<JointStatus>(lcm, MARK);
    lcm.publish(MARK, &JointStatus::default()).unwrap();
    let give_up = Instant::now() + Duration::from_secs(10);
    while back.lock().unwrap().is_empty() {
        assert!(Instant::now() < give_up, "own drain marker never came back");
        lcm.handle_timeout(Duration::from_millis(100)).unwrap();
    }
}

/// Starts the controller on `cfg` in lockstep for `steps` plant steps and steps `node` on each
/// of its commands, re-announcing the plant state after 100 ms without traffic (a controller
/// that started after the first status), as `sim-plant --mode lockstep` does; `on_step` sees
/// the plant after each step. Returns the steps taken (within 120 s), the controller's exit
/// status and its stderr, after every message it sent has been handled.
fn run_lockstep(
    lcm: &mut Lcm,
    node: &mut PlantNode,
    cfg: &Path,
    steps: usize,
    mut on_step: impl FnMut(&mut PlantNode),
) -> (usize, std::process::ExitStatus, String) {
    let mut child = spawn_controller(cfg, "lockstep", steps as f64 * 1e-3);
    node.publish(lcm).unwrap();
    let give_up = Instant::now() + Duration::from_secs(120);
    let mut k = 0;
    while k < steps && Instant::now() < give_up {
        if node.lockstep_poll(lcm).unwrap() {
            k += 1;
            on_step(node);
            continue;
        }
        if !lcm.handle_timeout(Duration::from_millis(100)).unwrap() {
            node.publish_status(lcm).unwrap();
        }
    }
    let status = child.wait().unwrap();
    drain(lcm);
    (k, status, stderr_of(&mut child))
}

/// Tracking after convergence of one lockstep run [m].
#[derive(Debug, Clone, Copy)]
struct Tracking {
    /// RMS of |W - target| over the last second.
    rms_last_1s: f64,
    /// Max over the last 0.5 s.
    max_last_half_s: f64,
}

/// Runs `name` for `seconds` in lockstep against the swinging plant and asserts it converges
/// within the torque limits.
fn lockstep_converges(name: &str, inline_qp: bool, seconds: f64) -> Tracking {
    let steps = (seconds * 1e3) as usize;
    let dir = tempfile::tempdir().unwrap();
    let cfg = config_from(dir.path(), name, |t| {
        let t = t.replace(
            "sensor_offset_m = [0.0, 0.0, 0.0]",
            "sensor_offset_m = [0.0, 0.0, -0.4]",
        );
        if inline_qp {
            t.replace("threaded_qp = true", "threaded_qp = false")
        } else {
            t
        }
    });
    let model = Model::from_robot_dir(root().join("robot-model/robots/m16ib20")).unwrap();
    let limits: Vec<f64> = model.torque_limits().collect();
    let arm = AnthropomorphicArm::new(&model, "tool0").unwrap();

    let (mut lcm, mut node, rec) = armed_plant(&swinging_scenario());
    let mut dist = Vec::with_capacity(steps);
    let (k, status, err) = run_lockstep(&mut lcm, &mut node, &cfg, steps, |node| {
        let truth = node.sim().truth().pose.translation.vector;
        let w = arm
            .wrist_point(node.sim().plant().link_q(), Coordinates::Link)
            .unwrap();
        dist.push((w - truth).norm());
    });
    assert_eq!(k, steps, "plant stepped {k} of {steps}; controller: {err}");
    assert!(status.success(), "controller: {err}");
    let commands = rec.commands.lock().unwrap();
    // Commands as the plant saw them: (mode, max |tau| / limit, all finite).
    let seen: Vec<(i8, f64, bool)> = commands
        .iter()
        .map(|m| {
            let ratio = m
                .tau_motor
                .iter()
                .zip(&limits)
                .map(|(t, l)| t.abs() / l)
                .fold(0.0, f64::max);
            (m.mode, ratio, m.tau_motor.iter().all(|t| t.is_finite()))
        })
        .collect();
    let torque = seen.iter().filter(|c| c.0 == JointCommand::TORQUE).count();
    let worst = seen.iter().map(|c| c.1).fold(0.0, f64::max);
    let tail = &dist[dist.len() - 500..];
    let tail_max = tail.iter().cloned().fold(0.0, f64::max);
    let last_1s = &dist[dist.len() - 1000..];
    let rms_1s = (last_1s.iter().map(|d| d * d).sum::<f64>() / last_1s.len() as f64).sqrt();
    let first_in = dist.iter().position(|d| *d < 0.05);
    println!(
        "lockstep {name}: {} commands, {torque} torque; worst |tau|/limit {worst:.3}; start {:.3} m, \
         first within 50 mm at {first_in:?} ms, max over the last 0.5 s {:.1} mm, RMS over the \
         last 1 s {:.1} mm; controller: {err}",
        seen.len(),
        dist[0],
        tail_max * 1e3,
        rms_1s * 1e3
    );
    assert!(seen.iter().all(|c| c.2), "non-finite torque");
    // kvs_reference.tau_demand is the RDC torque before the clamp: the command is its clamp.
    let by_seq: std::collections::HashMap<i64, &Vec<f64>> = commands
        .iter()
        .filter(|c| c.mode == JointCommand::TORQUE)
        .map(|c| (c.seq, &c.tau_motor))
        .collect();
    let mut matched = 0;
    let mut demand_worst = 0.0f64;
    for (seq, d) in rec
        .references
        .lock()
        .unwrap()
        .iter()
        .map(|r| (r.seq, &r.tau_demand))
    {
        assert_eq!(d.len(), limits.len(), "tau_demand length");
        let Some(c) = by_seq.get(&seq) else { continue };
        matched += 1;
        for ((d, c), l) in d.iter().zip(c.iter()).zip(&limits) {
            assert!(
                (d.clamp(-l, *l) - c).abs() < 1e-9,
                "seq {seq}: demand {d}, command {c}"
            );
            demand_worst = demand_worst.max(d.abs() / l);
        }
    }
    assert!(
        matched as f64 >= 0.9 * steps as f64,
        "{matched} demands matched a command"
    );
    println!("lockstep {name}: worst |tau_demand|/limit {demand_worst:.3} over {matched} cycles");
    // The controller clamps at the motor limits, so the ratio can reach but not pass 1.
    assert!(worst <= 1.0 + 1e-9, "torque over limit: {worst}");
    assert!(
        torque as f64 >= 0.95 * steps as f64,
        "{torque} torque commands"
    );
    // W starts ~0.5 m short; within 3 s it must be and stay within 50 mm (the paper harness's
    // convergence bound, a fifth of the swing amplitude).
    assert!(dist[0] > 0.3, "start distance {}", dist[0]);
    assert!(tail_max < 0.05, "last 0.5 s: max {tail_max} m");
    if inline_qp {
        // One plan per 30 Hz frame (89 in 3 s measured), none failed.
        let applied: u64 = number_after(&err, "plans_applied: ");
        assert!(applied >= 80, "plans applied {applied}");
        assert!(err.contains("failed: 0, infeasible: 0"), "{err}");
        let st = rec.statuses.lock().unwrap();
        let last = st.last().expect("controller_status");
        assert_eq!(last.qp_status, ControllerStatus::QP_SOLVED, "{last:?}");
        assert!(last.qp_iterations > 0, "{last:?}");
    }
    Tracking {
        rms_last_1s: rms_1s,
        max_last_half_s: tail_max,
    }
}

/// The plant's pendulum (1 m: omega = 3.13 rad/s) tracked with the damped-oscillator VSDC
/// started at a 25 % low omega and fitting it online, against constant acceleration.
#[test]
fn lockstep_oscillator_vsdc_with_omega_fit_tracks_the_swing() {
    netns_reexec::reexec!("lockstep_oscillator_vsdc_with_omega_fit_tracks_the_swing");
    let ca = lockstep_converges("m16ib_jacobian.toml", false, 6.0);
    let osc = lockstep_converges("m16ib_jacobian_oscillator.toml", false, 6.0);
    println!("lockstep tracking: constant acceleration {ca:?}, oscillator + omega fit {osc:?}");
    // Measured over 5-6 s: RMS 17.7 mm (CA) vs 6.3 mm; max over 5.5-6 s 25.5 vs 8.5 mm. The fit
    // needs its 2 s window first, so the gain shows late in the run, not in the 3 s tests.
    assert!(
        osc.rms_last_1s < 0.6 * ca.rms_last_1s,
        "oscillator {osc:?} vs CA {ca:?}"
    );
    assert!(osc.rms_last_1s < 0.010, "{osc:?}");
    assert!(
        osc.max_last_half_s < ca.max_last_half_s,
        "{osc:?} vs {ca:?}"
    );
}

/// Fig 10 through the binary: the planar 2-DOF arm with the constrained optimal KVS follows
/// sim-plant's PSD beacon in lockstep (QP inline, as in the 6-DOF optimal test).
#[test]
fn lockstep_planar_2dof_follows_the_beacon_within_torque_limits() {
    netns_reexec::reexec!("lockstep_planar_2dof_follows_the_beacon_within_torque_limits");
    const SECONDS: f64 = 3.0;
    let steps = (SECONDS * 1e3) as usize;
    let dir = tempfile::tempdir().unwrap();
    let cfg = config_from(dir.path(), "planar2dof_constrained.toml", |t| {
        t.replace("threaded_qp = true", "threaded_qp = false")
    });
    let model = Model::from_robot_dir(root().join("robot-model/robots/planar2dof")).unwrap();
    let limits: Vec<f64> = model.torque_limits().collect();
    let tip = model.frame_id("tip").unwrap();
    let scenario = Scenario::load(&root().join("sim-plant/scenarios/planar2dof_beacon.toml"))
        .expect("planar scenario");
    let (mut lcm, mut node, rec) = armed_plant(&scenario);
    // Tip-to-beacon distance in the arm's plane after each plant step [m].
    let mut dist = Vec::with_capacity(steps);
    let (_, status, err) = run_lockstep(&mut lcm, &mut node, &cfg, steps, |node| {
        let b = node.sim().truth().pose.translation.vector;
        let t = node
            .sim_mut()
            .plant_mut()
            .frame_pose(tip)
            .translation
            .vector;
        dist.push((t.xy() - b.xy()).norm());
    });
    assert_eq!(
        dist.len(),
        steps,
        "plant stepped {}; controller: {err}",
        dist.len()
    );
    assert!(status.success(), "controller: {err}");
    let (cmds, refs) = (rec.commands.lock().unwrap(), rec.references.lock().unwrap());
    assert!(
        cmds.iter()
            .all(|c| c.num_joints == 2 && c.tau_motor.len() == 2)
    );
    let torque = cmds.iter().filter(|c| c.mode == JointCommand::TORQUE);
    let worst_cmd = torque
        .flat_map(|c| c.tau_motor.iter().zip(&limits).map(|(t, l)| t.abs() / l))
        .fold(0.0, f64::max);
    // Demand over the limit: fraction of references and worst excess [%].
    let excess: Vec<f64> = refs
        .iter()
        .map(|r| {
            r.tau_demand
                .iter()
                .zip(&limits)
                .map(|(t, l)| (t.abs() / l - 1.0) * 100.0)
                .fold(f64::MIN, f64::max)
        })
        .collect();
    let over = excess.iter().filter(|e| **e > 0.0).count();
    // After the first second (the approach from the start pose is over by then).
    let over_late = excess.iter().skip(1000).filter(|e| **e > 0.0).count();
    let last_over = excess.iter().rposition(|e| *e > 0.0).unwrap_or(0);
    let worst_excess = excess.iter().cloned().fold(0.0, f64::max);
    let last_outside = dist.iter().rposition(|d| *d >= 0.01).map_or(0, |k| k + 1);
    let tail = &dist[steps - 1000..];
    let rms = (tail.iter().map(|d| d * d).sum::<f64>() / tail.len() as f64).sqrt();
    let pe = refs.last().map(|r| r.pose_error).unwrap_or_default();
    println!(
        "planar lockstep: {} commands, {} references; start {:.3} m, within 10 mm from {:.3} s, \
         RMS over the last 1 s {:.2} mm; worst |tau|/limit {worst_cmd:.3}; demand over the \
         limit on {:.1} % of steps ({over_late} steps after 1 s, the last at step {last_over}), \
         worst excess {worst_excess:.1} %; last pose_error {pe:?}; \
         controller: {err}",
        cmds.len(),
        refs.len(),
        dist[0],
        last_outside as f64 * 1e-3,
        rms * 1e3,
        over as f64 / excess.len().max(1) as f64 * 100.0,
    );
    assert!(dist[0] > 0.05, "start distance {}", dist[0]);
    // The library-level Fig 10 test stays within 10 mm from 0.33 s; the binary adds the udpm
    // camera ordering (a frame may land one cycle later), so allow up to 2 s.
    assert!(
        last_outside < 2000,
        "within 10 mm only from step {last_outside}"
    );
    // PSD noise 0.001 at 0.5 m is 0.5 mm; the library test measures 1.6 mm RMS.
    assert!(rms < 0.005, "RMS {rms} m");
    assert!(
        worst_cmd <= 1.0 + 1e-9,
        "command over the limit: {worst_cmd}"
    );
    assert!(
        refs.len() as f64 >= 0.95 * steps as f64,
        "{} references",
        refs.len()
    );
    // Over the limit mostly during the approach from the start pose (11 % of the 3 s measured,
    // nearly all in the first 0.35 s), rarely once tracking (2.6 % of the steps after 1 s).
    assert!(
        (over as f64) < 0.15 * excess.len() as f64,
        "demand over on {over} steps"
    );
    assert!(
        (over_late as f64) < 0.05 * (excess.len() - 1000) as f64,
        "demand over on {over_late} steps after 1 s"
    );
    // "Torque mostly within limits" (Fig 10), the library test's bound; 37-69 % measured.
    assert!(worst_excess < 100.0, "worst excess {worst_excess} %");
    // In-plane error only: z and rotation are not controllable for this arm.
    assert_eq!(pe[2..], [0.0; 4]);
    assert!(
        (pe[0].hypot(pe[1]) - dist[steps - 1]).abs() < 0.02,
        "{pe:?}"
    );
    let applied: u64 = number_after(&err, "plans_applied: ");
    // One plan per 30 Hz frame: 89 in 3 s.
    assert!(applied >= 80, "plans applied {applied}");
    assert!(err.contains("camera_dropped: 0"), "{err}");
    // controller_status at 10 Hz: compute percentiles and the QP's iterations.
    let statuses = rec.statuses.lock().unwrap();
    assert!(statuses.len() >= 25, "{} statuses", statuses.len());
    let last = statuses.last().unwrap();
    println!("planar last controller_status: {last:?}");
    assert_eq!(
        (last.mode, last.num_joints, last.window_cycles),
        (ControllerStatus::MODE_RUNNING, 2, 100)
    );
    assert_eq!(last.qp_status, ControllerStatus::QP_SOLVED);
    assert!(last.qp_iterations > 0, "{last:?}");
    assert!(last.compute_time_p50_us > 0.0, "{last:?}");
    assert!(
        last.compute_time_p50_us <= last.compute_time_p99_us,
        "{last:?}"
    );
}

fn status(seq: i64, session: i64) -> JointStatus {
    // The paper harness's home pose, motor side is not needed: any finite state is valid.
    let q = vec![0.0, -20.0, -10.0, 0.0, -30.0, 0.0];
    JointStatus {
        utime: seq * 1000,
        seq,
        command_seq: seq - 1,
        session_id: session,
        num_joints: 6,
        q_motor: q,
        qd_motor: vec![0.0; 6],
        tau_measured: vec![0.0; 6],
        tau_commanded: vec![0.0; 6],
        drive_state: vec![JointStatus::ENABLED; 6],
        fault_code: vec![0; 6],
    }
}

#[test]
fn stale_status_gives_zero_torque() {
    netns_reexec::reexec!("stale_status_gives_zero_torque");
    let cfg = root().join("controller/configs/m16ib_jacobian.toml");
    let mut lcm = Lcm::open(URL).unwrap();
    let seen = collect::<JointCommand>(&mut lcm, channels::HIL_JOINT_COMMAND);
    let mut child = spawn_controller(&cfg, "realtime", 2.0);
    // One status per command the controller sends (it commands every 1 ms, so statuses flow
    // at 1 kHz; one every 100 ms while it starts), until it has commanded torque for 200
    // cycles (or 20 s pass: a bound for a stuck run, not a timing assertion); then silence.
    let give_up = Instant::now() + Duration::from_secs(20);
    let mut seq = 1;
    while torque_count_of(&seen.lock().unwrap()) < 200 && Instant::now() < give_up {
        lcm.publish(channels::HIL_JOINT_STATUS, &status(seq, 7))
            .unwrap();
        seq += 1;
        lcm.handle_timeout(Duration::from_millis(100)).unwrap();
    }
    let silent_from = seen.lock().unwrap().len();
    // Collect until the controller exits (its --duration-s), then what is still on the way.
    let exit = child.wait().unwrap();
    drain(&mut lcm);
    let err = stderr_of(&mut child);
    assert!(exit.success(), "controller: {err}");
    let seen = seen.lock().unwrap();
    assert!(torque_count_of(&seen) >= 200, "controller never ran: {err}");
    let torque: Vec<_> = seen
        .iter()
        .filter(|c| c.mode == JointCommand::TORQUE)
        .collect();
    assert!(
        torque.iter().all(|c| c.session_id == 7),
        "session not echoed"
    );
    assert!(
        torque.iter().any(|c| c.tau_motor.iter().any(|t| *t != 0.0)),
        "torque mode but all zero"
    );
    // Seq rises with every command (the test's subscriber queue may drop some under load).
    assert!(seen.windows(2).all(|w| w[1].seq > w[0].seq));
    // After the statuses stop, at most a few cycles (5 ms bound) keep torque; then zero torque.
    let after = &seen[silent_from..];
    assert!(
        after.len() > 100,
        "only {} commands after silence",
        after.len()
    );
    let tail = &after[after.len() - 100..];
    assert!(
        tail.iter()
            .all(|c| c.mode == JointCommand::ZERO_TORQUE && c.tau_motor.iter().all(|t| *t == 0.0)),
        "stale status still commanded torque"
    );
    assert!(err.contains("-> Stale"), "staleness not reported: {err}");
    println!(
        "stale: {} commands, {} after silence; {err}",
        seen.len(),
        after.len()
    );
}

fn torque_count_of(s: &[JointCommand]) -> usize {
    s.iter().filter(|c| c.mode == JointCommand::TORQUE).count()
}

/// SIGINT ends the real-time loop at the next cycle with the summary. Sent once the loop runs
/// (its first command is out), so the summary counts cycles.
#[test]
fn sigint_stops_cleanly_with_a_summary() {
    netns_reexec::reexec!("sigint_stops_cleanly_with_a_summary");
    let cfg = root().join("controller/configs/m16ib_constrained.toml");
    let mut lcm = Lcm::open(URL).unwrap();
    let commands = collect::<JointCommand>(&mut lcm, channels::HIL_JOINT_COMMAND);
    let mut child = Command::new(env!("CARGO_BIN_EXE_controller"))
        .arg(&cfg)
        .args(["--lcm-url", URL, "--rt-priority", "10"])
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let give_up = Instant::now() + Duration::from_secs(20);
    while commands.lock().unwrap().is_empty() {
        if Instant::now() >= give_up {
            let _ = child.kill();
            let _ = child.wait();
            panic!("no command within 20 s: {}", stderr_of(&mut child));
        }
        lcm.handle_timeout(Duration::from_millis(100)).unwrap();
    }
    // SAFETY: kill(2) on our own child's pid.
    assert_eq!(unsafe { libc::kill(child.id() as i32, libc::SIGINT) }, 0);
    let status = child.wait().unwrap();
    let err = stderr_of(&mut child);
    assert!(status.success(), "{status}: {err}");
    let cycles: u64 = number_after(&err, "compute time over ");
    assert!(cycles >= 1, "{err}");
    // SCHED_FIFO / mlockall either worked or were reported as refused.
    assert!(
        err.contains("SCHED_FIFO") && (err.contains("memory locked") || err.contains("mlockall")),
        "{err}"
    );
}
