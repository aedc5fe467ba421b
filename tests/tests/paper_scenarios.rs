//! The paper's scenarios (Figs 6, 7, 8, 10, 12) as closed-loop runs of the real controller
//! (`controller::core::Controller`: VSDC + KVS + RDC) against the real simulated cell
//! (`sim_plant::sim::Simulation`: flexible joints, friction, saturation, encoders, swinging
//! target, 30 Hz / 33 ms noisy stereo camera), stepped together in lockstep at 1 ms with fixed
//! seeds: no LCM, no clock, so every run is bit-for-bit repeatable.
//!
//! What the harness adds between the two (see `swinging_scenario` and `run`): the arm starts
//! off the J5 = 0 wrist singularity, the sensor is set back along its axis so it can still see
//! the grasp point when W reaches it, and the measured target rotation is composed with the
//! start grasp orientation before the controller's wrist IK sees it. Fig 10 (2-DOF) wires the
//! laws itself because `Controller` takes 6 joints only.
//!
//! Notation: q_d, qd_d, qdd_d are the KVS joint references; K_kvs (`k_kvs`) the per-axis gain
//! of the Jacobian law (eq 3/9); W the wrist point, which the target's grasp point must meet.
//! Run with `cargo test --release -p hil-tests --test paper_scenarios -- --nocapture` to see
//! the measured figures.

use std::path::PathBuf;

use controller::core::{Controller, ControllerConfig, ControllerInputs, ControllerOutputs, KvsLaw};
use controller::vsdc::CameraMeasurement;
use nalgebra::Vector3;
use robot_model::{AnthropomorphicArm, Coordinates, Model};
use sim_plant::scenario::Scenario;
use sim_plant::sim::{CommandIn, Operator, Simulation};

/// A wrist point within 50 mm of the grasp point counts as converged: a fifth of the
/// 0.25 rad * 1 m swing amplitude, three times the ~16 mm steady RMS measured here (the
/// bench's 10 mm is below what this plant reaches, see the report).
const CONVERGED_M: f64 = 0.05;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn swinging_scenario() -> Scenario {
    let p = root().join("sim-plant/scenarios/m16ib_swinging.toml");
    let mut s = Scenario::load(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    // The file starts the wrist at J5 = 0, the wrist singularity, where the controller's wrist IK
    // may choose the flipped J4/J6 branch and spin the camera off the target. Start instead
    // from the controller tests' home (J5 = -0.6 rad): target 17 deg off the camera axis, W
    // 0.53 m short of the grasp point.
    s.initial.q = vec![0.0, -0.2, -0.1, 0.0, -0.6, 0.0];
    // The file's camera frame sits 0.18 m ahead of W along the view axis, so once W reaches the
    // grasp point the camera is past it and every frame is invalid (behind the camera / under
    // min_range). The sensor is moved back along its axis by CAMERA_SETBACK_M (W then stays
    // 0.22 m in front of it); the harness re-expresses each measurement in the controller's
    // `camera` frame with that known offset (a hand-eye calibration the controller lacks).
    s.camera.mount_xyz = [0.0, 0.0, -CAMERA_SETBACK_M];
    s
}

/// How far the simulated sensor sits behind the model's `camera` frame, along its view axis [m].
const CAMERA_SETBACK_M: f64 = 0.4;

fn nominal_model() -> Model {
    Model::from_robot_dir(robot_model::robot_dir("m16ib20")).expect("m16ib20 model")
}

/// Controller configuration from a TOML file in tests/tests/data/paper/.
fn config(name: &str) -> ControllerConfig {
    let p = root().join("tests/tests/data/paper").join(name);
    let text = std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    let cfg = ControllerConfig::from_toml(&text, &p.display().to_string())
        .unwrap_or_else(|e| panic!("{e}"));
    cfg.validate()
        .unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    cfg
}

/// What one run measured.
#[derive(Debug, Clone, PartialEq)]
struct Figures {
    /// First time after which |W - target| stays below `CONVERGED_M` [s]; None if never.
    convergence_s: Option<f64>,
    /// RMS |W - target| over the last second [m].
    rms_pos_m: f64,
    /// RMS tool-vs-target rotation angle over the last second [rad].
    rms_rot_rad: f64,
    /// RMS |VSDC estimate - true target| over the last second [m].
    rms_est_m: f64,
    /// Share of steps with some commanded (pre-clamp) torque beyond its limit.
    sat_share: f64,
    /// Worst pre-clamp excess over the limit, over all joints and steps [% of the limit].
    worst_excess_pct: f64,
    /// Largest |W - target| after W first came within `CONVERGED_M` [m] (overshoot, lost lock).
    overshoot_m: f64,
    /// Same two figures over J1-J3 only (the joints the constrained QP plans).
    sat13_share: f64,
    worst13_pct: f64,
    /// Relative path W - target sampled every 10 ms (approach direction).
    rel_path: Vec<Vector3<f64>>,
    /// Optimal law: (plans applied, failed + infeasible + late + busy, fallback steps).
    qp: Option<(u64, u64, u64)>,
    /// Per joint: share of steps over the limit and worst excess [%].
    joint_share: [f64; 6],
    joint_worst: [f64; 6],
    /// Per joint: share of steps where the reference torque alone, rnea(q, qd, qdd_d) without
    /// the RDC robust/PID term, is over the limit.
    ref_share: [f64; 6],
    ref_worst: [f64; 6],
    /// Share of steps over / worst excess after 2 s (tracking, not approaching).
    late_share: f64,
    late_worst: f64,
    /// Largest J1-J3 joint tracking error |q_d - q| (link side) [rad]: how far the arm fell
    /// behind the KVS reference.
    ref_err_max: f64,
    /// Optimal law: interior-point iterations and solve wall times [s] of the applied plans
    /// (diagnostics: times depend on the machine's load and are never asserted).
    qp_iterations: Vec<u32>,
    qp_times: Vec<f64>,
    /// Optimal law, J1-J3: where the pre-clamp excess comes from (see [`Split`]).
    split: Option<Split>,
}

/// The optimal law's J1-J3 torque split into its terms, averaged over the steps a joint was
/// over its limit: `plan` = rnea(q, qd, plan qdd) + friction (what eq 12 bounds, at the measured
/// state), `fb` = the eq 13 feedback's share M (kp e + kd e_dot), `rbst` = the RDC robust term;
/// each signed along the command, in % of the limit. `when`: the over-limit steps by steps since
/// the active plan started (0-3, 4-10, 11-21, 22-32, extension or no plan).
#[derive(Debug, Clone, PartialEq, Default)]
struct Split {
    over: [usize; 3],
    plan: [f64; 3],
    fb: [f64; 3],
    rbst: [f64; 3],
    /// Steps on which the plan term alone exceeded (1 - tau_reserve) and 1.0 of the limit.
    plan_over_keep: [usize; 3],
    plan_over_lim: [usize; 3],
    when: [usize; 5],
}

/// Runs `cfg` on `scenario` for `seconds` of simulated time, lockstep.
fn run(scenario: &Scenario, cfg: ControllerConfig, seconds: f64) -> Figures {
    run_armed_at(scenario, cfg, seconds, 0, Stalls::NONE)
}

/// Real-time stalls of the controller process, drawn from a fixed-seed generator: after a
/// cycle, with probability `rate` the controller misses the next 2 ..= `max_len` cycles. The
/// plant meanwhile steps on with the last command (zero torque past its 5 ms command timeout),
/// then the controller catches up as the binary's absolute-deadline loop does: the missed
/// cycles back to back on the newest joint status, only the last command reaching the plant.
#[derive(Debug, Clone, Copy)]
struct Stalls {
    rate: f64,
    max_len: u64,
}

impl Stalls {
    const NONE: Stalls = Stalls {
        rate: 0.0,
        max_len: 2,
    };
}

/// Same, with the plant running `arm_ms` before it is armed and the controller starts (the
/// target swings from plant time 0, brakes hold the arm): a different phase of the swing at the
/// start. The real-time bench arms ~0.3 s after the plant starts.
fn run_armed_at(
    scenario: &Scenario,
    cfg: ControllerConfig,
    seconds: f64,
    arm_ms: i64,
    stalls: Stalls,
) -> Figures {
    let model = nominal_model();
    let arm = AnthropomorphicArm::new(&model, "tool0").expect("wrist arm");
    let tool = model.frame_id("tool0").expect("tool0");
    let mut ctl = Controller::new(model.clone(), cfg).unwrap_or_else(|e| panic!("{e}"));
    let limits: Vec<f64> = ctl.rdc().torque_limits().to_vec();
    let mut sim = Simulation::from_scenario(scenario).unwrap_or_else(|e| panic!("{e}"));
    for _ in 0..arm_ms {
        let _ = sim.poll_camera();
        sim.step();
    }
    sim.operator(Operator::Arm);
    // Grasp orientation: the tool's rotation in the target frame at the start. The controller's
    // wrist IK puts tool0 at the rotation it is given, while the camera reports the target
    // frame's, so the harness hands it target * r_grasp (the orientation the tool must take).
    let r_grasp = sim.truth().pose.rotation.inverse() * sim.plant_mut().frame_pose(tool).rotation;
    let steps = (seconds * 1000.0).round() as i64;
    let tail_from = steps - 1000;
    let mut out = ControllerOutputs::default();
    let (mut sq_p, mut sq_r, mut sq_e, mut n_tail) = (0.0, 0.0, 0.0, 0usize);
    let (mut sat_steps, mut worst) = (0usize, 0.0f64);
    let (mut sat13, mut worst13) = (0usize, 0.0f64);
    let mut last_outside: Option<i64> = Some(0);
    let mut rel_path = Vec::new();
    let (mut first_in, mut overshoot) = (false, 0.0f64);
    let mut q = [0.0; 6];
    let mut qd = [0.0; 6];
    let mut jdata = robot_model::Data::new(&model);
    let (mut joint_n, mut joint_worst) = ([0usize; 6], [0.0f64; 6]);
    let (mut ref_n, mut ref_worst) = ([0usize; 6], [0.0f64; 6]);
    let (mut late_n, mut late_worst) = (0usize, 0.0f64);
    let mut ref_err_max = 0.0f64;
    let (mut qp_iterations, mut qp_times) = (Vec::new(), Vec::new());
    let mut applied_before = 0;
    let mut split = ctl.optimal_reference().map(|_| Split::default());
    let keep = 1.0 - ctl.config().optimal.tau_reserve;
    let mut fric = [0.0; 6];
    let mut fdata = robot_model::Data::new(&model);
    let gear: Vec<f64> = (0..3).map(|j| model.gear_ratio(j)).collect();
    let mut rng: u64 = 0x9E37_79B9_7F4A_7C15;
    let (mut stall_left, mut missed, mut held) = (0u64, 0i64, None);
    for k in 0..steps {
        let now = sim.now_us();
        let d = sim.plant().outputs();
        q.copy_from_slice(&d.q_motor);
        qd.copy_from_slice(&d.qd_motor);
        let measurement = sim.poll_camera().map(|m| CameraMeasurement {
            capture_us: m.capture_utime,
            valid: m.valid,
            position: m.position - Vector3::new(0.0, 0.0, CAMERA_SETBACK_M),
            orientation: Some(m.orientation * r_grasp),
            position_sigma: m.position_sigma,
        });
        let stepped = stall_left == 0;
        if stepped {
            for i in 0..missed {
                let m = if i == 0 { held.take() } else { None };
                ctl.step(
                    now - (missed - i) * 1000,
                    &ControllerInputs {
                        q,
                        qd,
                        measurement: m,
                    },
                    &mut out,
                );
            }
            missed = 0;
            let measurement = measurement.or(held.take());
            ctl.step(now, &ControllerInputs { q, qd, measurement }, &mut out);
            // Knuth's MMIX LCG: a stall begins with probability `rate`.
            rng = rng
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            if ((rng >> 11) as f64) / ((1u64 << 53) as f64) < stalls.rate {
                stall_left = 2 + (rng >> 7) % (stalls.max_len - 1);
            }
        } else {
            stall_left -= 1;
            missed += 1;
            if measurement.is_some() {
                held = measurement;
            }
        }
        assert!(!out.fault, "controller fault at step {k}");
        // Per-joint excess of the commanded (pre-clamp) torque over the limit [%].
        let ex = |j: usize| (out.rdc.tau_unclamped[j].abs() / limits[j] - 1.0) * 100.0;
        let excess = (0..6).map(ex).fold(0.0f64, f64::max);
        if excess > 0.0 {
            sat_steps += 1;
        }
        let e13 = (0..3).map(ex).fold(0.0f64, f64::max);
        if e13 > 0.0 {
            sat13 += 1;
        }
        worst13 = worst13.max(e13);
        worst = worst.max(excess);
        if let Some(c) = ctl.optimal_counters()
            && c.plans_applied > applied_before
        {
            applied_before = c.plans_applied;
            qp_iterations.extend(ctl.optimal_last_iterations());
            qp_times.extend(ctl.optimal_last_solve_time());
        }
        for j in 0..3 {
            ref_err_max = ref_err_max.max((out.reference.q_d[j] - q[j]).abs() / gear[j]);
        }
        if k >= 2000 {
            if excess > 0.0 {
                late_n += 1;
            }
            late_worst = late_worst.max(excess);
        }
        let tref = robot_model::rnea(
            &model,
            &mut jdata,
            &q,
            &qd,
            &out.reference.qdd_d,
            Coordinates::Motor,
        )
        .expect("rnea");
        if let (Some(r3), Some(sp)) = (ctl.optimal_reference(), split.as_mut()) {
            let mut acc = out.reference.qdd_d;
            acc[..3].copy_from_slice(r3.qdd_ff.as_slice());
            let tff = robot_model::rnea(&model, &mut fdata, &q, &qd, &acc, Coordinates::Motor)
                .expect("rnea");
            model
                .friction(&qd, Coordinates::Motor, &mut fric)
                .expect("friction");
            let mut any = false;
            for j in 0..3 {
                let lim = limits[j];
                let plan = tff[j] + fric[j];
                if plan.abs() > keep * lim {
                    sp.plan_over_keep[j] += 1;
                }
                if plan.abs() > lim {
                    sp.plan_over_lim[j] += 1;
                }
                let t = out.rdc.tau_unclamped[j];
                if t.abs() <= lim {
                    continue;
                }
                any = true;
                let sg = t.signum() * 100.0 / lim;
                sp.over[j] += 1;
                sp.plan[j] += sg * plan;
                sp.fb[j] += sg * (tref[j] - tff[j]);
                sp.rbst[j] += sg * (t - tref[j] - fric[j]);
            }
            if any {
                let b = match r3.plan_step {
                    0..=3 => 0,
                    4..=10 => 1,
                    11..=21 => 2,
                    22..=32 => 3,
                    _ => 4,
                };
                sp.when[b] += 1;
            }
        }
        for j in 0..6 {
            let e = ex(j);
            if e > 0.0 {
                joint_n[j] += 1;
            }
            joint_worst[j] = joint_worst[j].max(e);
            let er = (tref[j].abs() / limits[j] - 1.0) * 100.0;
            if er > 0.0 {
                ref_n[j] += 1;
            }
            ref_worst[j] = ref_worst[j].max(er);
        }
        if stepped {
            sim.handle_command(&CommandIn {
                seq: k,
                session_id: sim.session_id(),
                torque_mode: true,
                tau_motor: &out.rdc.tau[..6],
            });
        }
        sim.step();
        // Truth after the step: true link angles (flexible joints) against the true target.
        let truth = *sim.truth();
        let w = arm
            .wrist_point(sim.plant().link_q(), Coordinates::Link)
            .expect("wrist point");
        let rel = w - truth.pose.translation.vector;
        let tool_rot = sim.plant_mut().frame_pose(tool).rotation;
        let rot_err = tool_rot.angle_to(&(truth.pose.rotation * r_grasp));
        if first_in {
            overshoot = overshoot.max(rel.norm());
        } else if rel.norm() < CONVERGED_M {
            first_in = true;
        }
        if rel.norm() >= CONVERGED_M {
            last_outside = Some(k + 1);
        }
        if k % 10 == 0 {
            rel_path.push(rel);
        }
        if k >= tail_from {
            sq_p += rel.norm_squared();
            sq_r += rot_err * rot_err;
            sq_e += (out.estimate.position - truth.pose.translation.vector).norm_squared();
            n_tail += 1;
        }
    }
    let n = n_tail as f64;
    let convergence_s = match last_outside {
        Some(k) if k >= steps => None,
        Some(k) => Some(k as f64 * 1e-3),
        None => Some(0.0),
    };
    Figures {
        convergence_s,
        rms_pos_m: (sq_p / n).sqrt(),
        rms_rot_rad: (sq_r / n).sqrt(),
        rms_est_m: (sq_e / n).sqrt(),
        sat_share: sat_steps as f64 / steps as f64,
        worst_excess_pct: worst,
        overshoot_m: overshoot,
        sat13_share: sat13 as f64 / steps as f64,
        worst13_pct: worst13,
        rel_path,
        qp: ctl.optimal_counters().map(|c| {
            (
                c.plans_applied,
                c.failed + c.infeasible + c.late + c.busy,
                c.fallback_steps,
            )
        }),
        joint_share: joint_n.map(|n| n as f64 / steps as f64),
        joint_worst,
        ref_share: ref_n.map(|n| n as f64 / steps as f64),
        ref_worst,
        late_share: late_n as f64 / (steps - 2000).max(1) as f64,
        late_worst,
        ref_err_max,
        qp_iterations,
        qp_times,
        split: split.map(|mut sp| {
            for j in 0..3 {
                let n = sp.over[j].max(1) as f64;
                sp.plan[j] /= n;
                sp.fb[j] /= n;
                sp.rbst[j] /= n;
            }
            sp
        }),
    }
}

fn report(name: &str, f: &Figures) {
    println!(
        "{name}: convergence {} s, steady RMS pos {:.2} mm, rot {:.4} rad, VSDC est {:.2} mm, \
         saturated {:.1} % of steps, worst excess {:.1} %, overshoot {:.1} mm; J1-J3 saturated {:.1} %, worst {:.1} %; qp (applied, failed, fallback steps) {:?}",
        f.convergence_s
            .map_or("never".to_string(), |t| format!("{t:.3}")),
        f.rms_pos_m * 1e3,
        f.rms_rot_rad,
        f.rms_est_m * 1e3,
        f.sat_share * 100.0,
        f.worst_excess_pct,
        f.overshoot_m * 1e3,
        f.sat13_share * 100.0,
        f.worst13_pct,
        f.qp
    );
    let pc = |v: &[f64; 6], scale: f64| v.map(|x| (x * scale * 10.0).round() / 10.0);
    println!(
        "  J1-J3 worst |q_d - q| {:.1} mrad; after 2 s: over {:.1} %, worst {:.1} %; per joint: over {:?} %, worst {:?} %; reference torque alone: over {:?} %, worst {:?} %",
        f.ref_err_max * 1e3,
        f.late_share * 100.0,
        f.late_worst,
        pc(&f.joint_share, 100.0),
        pc(&f.joint_worst, 1.0),
        pc(&f.ref_share, 100.0),
        pc(&f.ref_worst, 1.0)
    );
    if let Some(sp) = &f.split {
        let r = |v: [f64; 3]| v.map(|x| (x * 10.0).round() / 10.0);
        println!(
            "  J1-J3 over-limit steps {:?}: mean plan {:?} + feedback {:?} + robust {:?} % of the limit; plan term alone over (1 - reserve) on {:?}, over the limit on {:?} steps; by steps since plan start (0-3, 4-10, 11-21, 22-32, other) {:?}",
            sp.over,
            r(sp.plan),
            r(sp.fb),
            r(sp.rbst),
            sp.plan_over_keep,
            sp.plan_over_lim,
            sp.when
        );
    }
    if !f.qp_iterations.is_empty() {
        let mut it = f.qp_iterations.clone();
        it.sort();
        let mut t = f.qp_times.clone();
        t.sort_by(f64::total_cmp);
        let pct = |p: f64| ((t.len() - 1) as f64 * p).round() as usize;
        println!(
            "  QP over {} plans: iterations p50 {} max {}; solve wall time p50 {:.3} ms, p99 {:.3} ms, max {:.3} ms",
            it.len(),
            it[it.len() / 2],
            it[it.len() - 1],
            t[pct(0.5)] * 1e3,
            t[pct(0.99)] * 1e3,
            t[t.len() - 1] * 1e3
        );
    }
}

/// The Fig 6 setting: K_kvs = 2 /s on every axis, boundary layer 0.2 m; the robust RDC with
/// k_rdc = 2000 motor rad/s^2 (the file's value; 200 was too weak for the 1:100-200 gears and
/// left the arm tens of motor radians behind q_d).
fn moderate() -> ControllerConfig {
    config("m16ib_jacobian.toml")
}

/// Fig 8: the same law with K_kvs raised fourfold, so the 4/4/2/2/1/1 Nm motors saturate.
fn aggressive() -> ControllerConfig {
    let mut c = moderate();
    c.jacobian.k_kvs = [8.0; 3];
    c
}

/// Mean angle between the relative path W - target and the x axis while W is 50-150 mm away
/// (the final approach; below 50 mm counts as converged and tracking) [deg].
fn approach_angle_deg(f: &Figures) -> f64 {
    let a: Vec<f64> = f
        .rel_path
        .iter()
        .filter(|r| (CONVERGED_M..0.15).contains(&r.norm()))
        .map(|r| (r.x.abs() / r.norm()).acos().to_degrees())
        .collect();
    assert!(!a.is_empty(), "W never came within 30-150 mm of the target");
    a.iter().sum::<f64>() / a.len() as f64
}

const RUN_S: f64 = 8.0;

#[test]
fn fig6_moderate_jacobian_converges_and_tracks() {
    let f = run(&swinging_scenario(), moderate(), RUN_S);
    report("fig6 moderate", &f);
    // Measured 1.67 s from 0.53 m away; 3 s still fails a run that never settles (8 s run).
    let t = f
        .convergence_s
        .expect("W never stayed within 50 mm of the target");
    assert!(t < 3.0, "convergence {t} s");
    // The VSDC estimate is good to a few mm (1 mm camera noise, 33 ms latency compensated):
    // measured 5.5 mm RMS.
    assert!(f.rms_est_m < 0.010, "VSDC RMS {} m", f.rms_est_m);
    // Steady tracking: measured 16 mm RMS, about three VSDC residuals (the rest is lag of the
    // saturating wrist and flexible joints); 25 mm bound.
    assert!(f.rms_pos_m < 0.025, "RMS position {} m", f.rms_pos_m);
    assert!(
        f.rms_pos_m < 5.0 * f.rms_est_m,
        "tracking error not tied to the VSDC residual"
    );
    // Orientation through the wrist IK: measured 0.016 rad against 5 mrad camera noise
    // (0.025 before the wrist feedforward stopped differencing the fused orientation steps).
    assert!(
        f.rms_rot_rad < 0.03,
        "RMS orientation {} rad",
        f.rms_rot_rad
    );
}

#[test]
fn fig8_aggressive_jacobian_saturates() {
    let m = run(&swinging_scenario(), moderate(), RUN_S);
    let a = run(&swinging_scenario(), aggressive(), RUN_S);
    report("fig8 moderate", &m);
    report("fig8 aggressive", &a);
    // The commanded J1-J3 torque hits the limits far more often (measured 12.2 % vs 2.6 % of
    // steps) and further beyond them (834 % vs 407 % worst excess).
    assert!(
        a.sat13_share > 2.0 * m.sat13_share,
        "{} vs {}",
        a.sat13_share,
        m.sat13_share
    );
    assert!(a.worst13_pct > 300.0, "worst excess {} %", a.worst13_pct);
    assert!(a.worst13_pct > m.worst13_pct);
    // Tracking degrades: the clamped torque cannot follow the reference, and the arm falls up
    // to 100 mrad (about 100 mm at the wrist) behind q_d (moderate: 34 mrad). Its steady RMS
    // once settled is not worse (9.3 vs 16.4 mm): the damage is done during the approach.
    assert!(
        a.ref_err_max > 2.0 * m.ref_err_max,
        "|q_d - q| {} vs {} rad",
        a.ref_err_max,
        m.ref_err_max
    );
}

/// Fig 12: the Fig 8 gain with the constrained optimal KVS for J1-J3, as shipped in
/// `controller/configs/m16ib_constrained.toml` (the bench's default scenario), its QP solved
/// inline with the same 4-step plan lead the worker gets in real time.
///
/// What kept the command over the limits before (measured here, 39 % of steps, worst 260 %,
/// J4 680 %): (1) the J4-J6 reference stepped at every fused frame (fixed in the wrist
/// feedforward; the wrist reference acceleration is also bounded to 60 % of each wrist motor's
/// torque over its inertia, since J4-J6 are not in the QP); (2) the QP plans right up to
/// tau_max, and with no effort term in eq 10 it does so whenever there is any error, so
/// everything eq 12 does not see lands on top of a command already at the limit: the RDC robust
/// term (M K_rdc = 1.6-2.1 Nm at K_rdc = 2000, 40-70 % of the J1-J3 limits), the eq 13
/// feedback, the plant's friction, and the flexible joints' response to the plan's torque steps.
/// The answer: the QP's torque rows keep `tau_reserve` of each limit back and the feedback
/// terms are sized to fit in it (K_rdc = 150 on J1-J3, eq 13 kp = 50 /s^2, kd = 20 /s). A 25 %
/// reserve (the session-2 setting) passed at arming phase 0 only: at 150, 300, 450, 600 and
/// 1300 ms the slower arm lost the target from the camera's view and never converged, so the
/// test now runs every phase below; 15 % converges at all of them (18 % and 20 % did not).
fn fig12_optimal() -> ControllerConfig {
    let p = root().join("controller/configs/m16ib_constrained.toml");
    let text = std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    let mut table: toml::Table = text
        .parse()
        .unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    // `[runtime]` is the binary's; the harness does its camera re-expression itself.
    table.remove("runtime");
    let mut c = ControllerConfig::from_toml(&table.to_string(), &p.display().to_string())
        .unwrap_or_else(|e| panic!("{e}"));
    c.validate()
        .unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    assert_eq!(c.kvs_law, KvsLaw::Optimal, "{}", p.display());
    c.threaded_qp = false;
    c
}

/// Arming phases of the Fig 12 test [ms after the plant starts].
const FIG12_ARM_MS: [i64; 8] = [0, 150, 300, 450, 600, 800, 1000, 1300];

#[test]
fn fig12_constrained_optimal_keeps_torque_in_limits() {
    let a = run(&swinging_scenario(), aggressive(), RUN_S);
    report("fig12 jacobian", &a);
    for arm_ms in FIG12_ARM_MS {
        let f = run_armed_at(
            &swinging_scenario(),
            fig12_optimal(),
            RUN_S,
            arm_ms,
            Stalls::NONE,
        );
        report(&format!("fig12 optimal, armed at {arm_ms} ms"), &f);
        let (applied, failed, fallback_steps) = f.qp.expect("optimal law counters");
        // One plan per 30 Hz frame: 8 s gives 240 frames, less the first before the target
        // is seen and any the camera lost.
        assert!(applied >= 200, "{arm_ms} ms: plans applied {applied}");
        assert_eq!(failed, 0, "{arm_ms} ms: QP failures");
        // Measured 0 steps (63 at two phases with jerk_weight 0: two frames with the target out
        // of view during the slower approach).
        assert!(
            fallback_steps < 150,
            "{arm_ms} ms: fallback {fallback_steps}"
        );
        // Tracking converges: measured 0.62-0.99 s, 8.3-8.8 mm RMS (jerk_weight 0, mu 0.003:
        // 1.42-1.70 s, 7.7-12.0 mm; the Jacobian law at phase 0: 0.9 s, 9.3 mm).
        let t = f
            .convergence_s
            .unwrap_or_else(|| panic!("{arm_ms} ms: never within 50 mm of the target"));
        assert!(t < 3.0, "{arm_ms} ms: convergence {t} s");
        assert!(f.rms_pos_m < 0.025, "{arm_ms} ms: RMS {} m", f.rms_pos_m);
        // Torque: measured over the limit on 0.4-0.7 % of steps, worst 7.4-14.8 % (J2/J3, in
        // the approach), none once tracking (after 2 s). With jerk_weight 0: 10.6-12.7 % of
        // steps, worst 46-56 % (J3), after 2 s 9.0-9.7 %, worst 40-46 %; the split showed plans
        // at their 85 % bound plus eq 13 feedback (16-22 % of the limit) and robust term
        // (4-6 %), 55-60 % of those steps within 3 steps of a plan start, where the plan
        // reversed its acceleration in one step. The Jacobian law at the same gain: 12 % of
        // steps, worst 834 %.
        assert!(
            f.sat_share < 0.02,
            "{arm_ms} ms: over the limit on {} of steps",
            f.sat_share
        );
        assert!(
            f.worst_excess_pct < 25.0,
            "{arm_ms} ms: worst excess {} %",
            f.worst_excess_pct
        );
        assert!(
            f.late_share < 0.005,
            "{arm_ms} ms: tracking, over on {} of steps",
            f.late_share
        );
        assert!(
            f.late_worst < 10.0,
            "{arm_ms} ms: tracking, worst excess {} %",
            f.late_worst
        );
        // The plan's own torque at the measured state never exceeds a limit (eq 12's frozen,
        // simplified model errs by less than the 15 % reserve); measured 0 steps (10-11 on J3
        // at two phases with jerk_weight 0).
        let sp = f.split.as_ref().expect("optimal law split");
        assert_eq!(sp.plan_over_lim, [0; 3], "{arm_ms} ms: plan term over");
        assert!(
            f.worst_excess_pct < 0.1 * a.worst_excess_pct,
            "{} vs {}",
            f.worst_excess_pct,
            a.worst_excess_pct
        );
        // And the arm follows its reference (Jacobian law: 100 mrad behind q_d).
        assert!(
            f.ref_err_max < 0.5 * a.ref_err_max,
            "{arm_ms} ms: |q_d - q| {} vs {} rad",
            f.ref_err_max,
            a.ref_err_max
        );
    }
}

/// Fig 12 as shipped, with the controller stalling as it does on this loaded 2-core machine
/// in real time (`Stalls`: 1 % of cycles start a 2-13 ms stall, ~7 % of the time; the
/// longer ones outlast the plant's 5 ms command timeout and drop the arm to zero torque).
/// The law must still converge and track within the scenario bounds. Measured: 0.85-0.90 s,
/// 8.4-8.9 mm RMS, over the limit on 0.8-1.1 % of steps, worst 33-57 % (the zero-torque
/// gaps leave errors the feedback must close); with jerk_weight 0: 1.58-1.81 s, 9.6-13.1 mm,
/// 13.3-14.1 %, worst 81-107 %; with eq 13 kd = 10 instead of 20 (and jerk_weight 0): 19-21 mm.
/// The session-2 setting (25 % reserve, K_rdc 300) is not run here: without stalls it already
/// lost the target at 5 of 8 phases.
#[test]
fn fig12_converges_through_real_time_stalls() {
    let st = Stalls {
        rate: 0.01,
        max_len: 13,
    };
    for arm_ms in [0, 300, 1300] {
        let f = run_armed_at(&swinging_scenario(), fig12_optimal(), RUN_S, arm_ms, st);
        report(&format!("fig12 stalls, armed at {arm_ms} ms"), &f);
        let t = f
            .convergence_s
            .unwrap_or_else(|| panic!("{arm_ms} ms: never within 50 mm of the target"));
        assert!(t < 3.0, "{arm_ms} ms: convergence {t} s");
        assert!(f.rms_pos_m < 0.025, "{arm_ms} ms: RMS {} m", f.rms_pos_m);
        let (applied, failed, fallback_steps) = f.qp.expect("optimal law counters");
        assert!(applied >= 200 && failed == 0, "{arm_ms} ms: {:?}", f.qp);
        assert!(
            fallback_steps < 200,
            "{arm_ms} ms: fallback {fallback_steps}"
        );
        assert!(f.sat_share < 0.03, "{arm_ms} ms: over on {}", f.sat_share);
        assert!(
            f.worst_excess_pct < 80.0,
            "{arm_ms} ms: worst {} %",
            f.worst_excess_pct
        );
    }
}

/// Fig 7. The scenario starts W 0.53 m short of the grasp point almost purely along x
/// (-527, 1, 53 mm); what bends the relative path away from x is the swing in y-z that the arm
/// has not yet synchronised with (0.8 m/s peak), not the start offset. With equal gains of
/// 2 /s it lags the swing by tens of mm in y-z while x closes; a smaller x gain alone
/// (0.5, 2, 2) slows x but leaves that y-z lag (measured 12.0 deg). Synchronising first means
/// the y-z gain dominates: K_kvs = (0.5, 8, 8) tracks the swing in y-z within a few mm, and W
/// then closes in along x. (The controller's unit test shows the pure kinematic effect on a
/// start offset with y-z components: 54 vs 0.2 deg.)
#[test]
fn fig7_reduced_x_gain_approaches_along_x() {
    let eq = run(&swinging_scenario(), moderate(), RUN_S);
    let mut c = moderate();
    c.jacobian.k_kvs = [0.5, 8.0, 8.0];
    let sh = run(&swinging_scenario(), c, RUN_S);
    report("fig7 equal", &eq);
    report("fig7 shaped", &sh);
    let (a_eq, a_sh) = (approach_angle_deg(&eq), approach_angle_deg(&sh));
    println!("approach angle to x: equal gains {a_eq:.1} deg, reduced x gain {a_sh:.1} deg");
    // Measured 20.1 deg vs 6.6 deg.
    assert!(
        a_eq > 15.0,
        "equal gains should approach at an angle: {a_eq} deg"
    );
    assert!(
        a_sh < 10.0,
        "reduced x gain should approach along x: {a_sh} deg"
    );
    assert!(sh.convergence_s.is_some(), "shaped run never converged");
}

#[test]
fn robustness_flexible_plant_with_model_errors_converges() {
    let mut s = swinging_scenario();
    assert!(
        s.plant.flex.is_some(),
        "the swinging scenario has flexible joints"
    );
    s.plant.errors.inertia_percent = 10.0;
    s.plant.errors.friction_percent = 10.0;
    let f = run(&s, moderate(), RUN_S);
    report("robust", &f);
    // Same bounds as the nominal Fig 6 run (measured 1.67 s and 16.4 mm).
    let t = f
        .convergence_s
        .expect("W never stayed within 50 mm of the target");
    assert!(t < 3.0, "convergence {t} s");
    assert!(f.rms_pos_m < 0.025, "RMS position {} m", f.rms_pos_m);
}

#[test]
fn lockstep_runs_are_bit_for_bit_repeatable() {
    let a = run(&swinging_scenario(), moderate(), 2.0);
    let b = run(&swinging_scenario(), moderate(), 2.0);
    assert_eq!(a.rel_path.len(), 200);
    assert_eq!(a, b);
    // The optimal law solves its QP inline in lockstep, so it repeats too.
    let mut c = moderate();
    c.kvs_law = KvsLaw::Optimal;
    let mut a = run(&swinging_scenario(), c.clone(), 2.0);
    let mut b = run(&swinging_scenario(), c, 2.0);
    assert!(
        a.qp.is_some_and(|(applied, _, _)| applied > 50),
        "{:?}",
        a.qp
    );
    assert!(a.qp_iterations.iter().all(|&i| i > 0));
    // Everything but the solve wall times, which are the machine's, not the run's.
    a.qp_times.clear();
    b.qp_times.clear();
    assert_eq!(a, b);
    // And with the shipped Fig 12 setting, whose plans are held for their 4-step lead.
    // And with the shipped Fig 12 setting under stalls: the same stalls, the same run.
    let st = Stalls {
        rate: 0.01,
        max_len: 13,
    };
    let mut a = run_armed_at(&swinging_scenario(), fig12_optimal(), 2.0, 300, st);
    let mut b = run_armed_at(&swinging_scenario(), fig12_optimal(), 2.0, 300, st);
    assert!(
        a.qp.is_some_and(|(applied, _, _)| applied > 50),
        "{:?}",
        a.qp
    );
    a.qp_times.clear();
    b.qp_times.clear();
    assert_eq!(a, b);
}

/// Fig 10: the direct-drive planar 2-DOF arm follows the beacon with the constrained optimal
/// KVS. `Controller` is 6-DOF only, so this wires the same laws the way it does (VSDC, eq 10-13
/// QP, RDC) for two joints: the QP's third joint is a free dummy (unit inertia, no target
/// motion, loose limits) and the arm IK is the two-link closed form.
#[test]
fn fig10_planar_2dof_constrained_kvs_follows_the_beacon() {
    use controller::kvs::optimal::{
        HorizonInput, KvsReference3, OptimalKvs, OptimalKvsConfig, OptimalKvsInputs,
    };
    use controller::rdc::{Rdc, RdcConfig, RdcInputs, RdcOutputs};
    use controller::vsdc::{MeasurementOutcome, PredictedPoint, Vsdc, VsdcConfig, VsdcInputs};
    use nalgebra::{Matrix2, Matrix3, Vector2};
    use robot_model::{Data, coriolis_matrix, crba, forward_kinematics, gravity};
    use sim_plant::scenario::TargetConfig;

    let p = root().join("sim-plant/scenarios/planar2dof_beacon.toml");
    let s = Scenario::load(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    let height = match &s.target {
        TargetConfig::Beacon(b) => b.height,
        _ => panic!("{}: target is not a beacon", p.display()),
    };
    let model = Model::from_robot_dir(robot_model::robot_dir("planar2dof")).expect("planar2dof");
    let tip = model.frame_id("tip").expect("tip frame");
    let mut data = Data::new(&model);
    let mut sim = Simulation::from_scenario(&s).unwrap_or_else(|e| panic!("{e}"));
    sim.operator(Operator::Arm);
    // Link lengths of planar2dof.urdf (joint2 and tip origins) [m].
    let (l1, l2) = (0.30, 0.30);
    let ik = |p: &Vector3<f64>, elbow: f64| -> Option<Vector2<f64>> {
        let c2 = (p.x * p.x + p.y * p.y - l1 * l1 - l2 * l2) / (2.0 * l1 * l2);
        if c2.abs() > 1.0 {
            return None;
        }
        let q2 = elbow.signum() * (1.0 - c2 * c2).sqrt().atan2(c2);
        let q1 = p.y.atan2(p.x) - (l2 * q2.sin()).atan2(l1 + l2 * q2.cos());
        Some(Vector2::new(q1, q2))
    };
    let jac = |q: &Vector2<f64>| {
        let (s1, c1) = q.x.sin_cos();
        let (s12, c12) = (q.x + q.y).sin_cos();
        Matrix2::new(-l1 * s1 - l2 * s12, -l2 * s12, l1 * c1 + l2 * c12, l2 * c12)
    };
    let mut vsdc = Vsdc::new(VsdcConfig::default()).unwrap_or_else(|e| panic!("{e}"));
    // The drives' 12.5 rad/s and 15 / 5 Nm (direct drive); the dummy joint is unconstrained.
    let kcfg = OptimalKvsConfig {
        v_max: [12.5, 12.5, 100.0],
        tau_max: [15.0, 5.0, 1e3],
        ..Default::default()
    };
    let n = kcfg.horizon;
    let mut kvs = OptimalKvs::new(kcfg, false).unwrap_or_else(|e| panic!("{e}"));
    let mut rdc =
        Rdc::new(&model, RdcConfig::robust(2, 200.0, 1.0, 20.0)).unwrap_or_else(|e| panic!("{e}"));
    let limits = rdc.torque_limits().to_vec();
    let mut hz = vec![PredictedPoint::default(); n];
    let mut q_tgt = vec![Vector3::zeros(); n];
    let mut qd_tgt = vec![Vector3::zeros(); n];
    let mut est = Default::default();
    let mut r3 = KvsReference3::default();
    let mut out = RdcOutputs::default();
    let steps = 8000i64;
    let (mut sq, mut n_tail, mut sat, mut worst) = (0.0, 0usize, 0usize, 0.0f64);
    let mut last_outside = 0i64;
    let d0 = sim.plant().outputs().q_motor.clone();
    kvs.reset(Vector3::new(d0[0], d0[1], 0.0), Vector3::zeros());
    for k in 0..steps {
        let now = sim.now_us();
        let d = sim.plant().outputs();
        let (q, qd) = ([d.q_motor[0], d.q_motor[1]], [d.qd_motor[0], d.qd_motor[1]]);
        forward_kinematics(&model, &mut data, &q, Coordinates::Motor).expect("fk");
        let cam = sim_plant::plant::se3_to_isometry(data.frame_placement(tip));
        // PSD: the image point times the depth to the beacon's plane (known height).
        let depth = height - cam.translation.vector.z;
        let measurement = sim.poll_camera().map(|m| CameraMeasurement {
            capture_us: m.capture_utime,
            valid: m.valid,
            position: Vector3::new(m.image_point[0] * depth, m.image_point[1] * depth, depth),
            orientation: None,
            position_sigma: m.position_sigma * depth,
        });
        vsdc.step(
            now,
            &VsdcInputs {
                camera_pose: cam,
                measurement,
            },
            &mut est,
        );
        let mut horizon = None;
        if est.outcome == MeasurementOutcome::Fused && !est.stop_approaching {
            vsdc.predict_horizon(&mut hz);
            let mut ok = true;
            for i in 0..n {
                match ik(&hz[i].position, q[1]) {
                    Some(a) => {
                        let v = jac(&a).lu().solve(&hz[i].velocity.xy()).unwrap_or_default();
                        q_tgt[i] = Vector3::new(a.x, a.y, 0.0);
                        qd_tgt[i] = Vector3::new(v.x, v.y, 0.0);
                    }
                    None => ok = false,
                }
            }
            let m2 = crba(&model, &mut data, &q, Coordinates::Motor)
                .expect("crba")
                .clone();
            let c2 = coriolis_matrix(&model, &mut data, &q, &qd, Coordinates::Motor)
                .expect("coriolis")
                .clone();
            let g2 = gravity(&model, &mut data, &q, Coordinates::Motor)
                .expect("gravity")
                .clone();
            let mut m = Matrix3::identity();
            let mut c = Matrix3::zeros();
            let mut g = Vector3::zeros();
            for i in 0..2 {
                g[i] = g2[i];
                for j in 0..2 {
                    m[(i, j)] = m2[(i, j)];
                    c[(i, j)] = c2[(i, j)];
                }
            }
            if ok {
                horizon = Some((m, c, g));
            }
        }
        let inputs = OptimalKvsInputs {
            q: Vector3::new(q[0], q[1], r3.q_d[2]),
            qd: Vector3::new(qd[0], qd[1], r3.qd_d[2]),
            horizon: horizon.map(|(m, c, g)| HorizonInput {
                q_tgt: &q_tgt,
                qd_tgt: &qd_tgt,
                m,
                c,
                g,
            }),
        };
        kvs.step(k, &inputs, &mut r3);
        rdc.step(
            &model,
            1e-3,
            &RdcInputs {
                q: &q,
                qd: &qd,
                q_d: &r3.q_d.as_slice()[..2],
                qd_d: &r3.qd_d.as_slice()[..2],
                qdd_d: &r3.qdd_d.as_slice()[..2],
            },
            &mut out,
        )
        .expect("rdc step");
        let ex = |j: usize| (out.tau_unclamped[j].abs() / limits[j] - 1.0) * 100.0;
        let e = ex(0).max(ex(1));
        if e > 0.0 {
            sat += 1;
        }
        worst = worst.max(e);
        sim.handle_command(&CommandIn {
            seq: k,
            session_id: sim.session_id(),
            torque_mode: true,
            tau_motor: &out.tau[..2],
        });
        sim.step();
        let b = sim.truth().pose.translation.vector;
        let t = sim.plant_mut().frame_pose(tip).translation.vector;
        let err = (t.xy() - b.xy()).norm();
        if err >= 0.01 {
            last_outside = k + 1;
        }
        if k >= steps - 1000 {
            sq += err * err;
            n_tail += 1;
        }
    }
    let rms = (sq / n_tail as f64).sqrt();
    let c = kvs.counters();
    println!(
        "fig10 planar: converged (10 mm) at {:.3} s, steady RMS {:.2} mm, torque over limit \
         {:.1} % of steps, worst excess {:.1} %, {c:?}",
        last_outside as f64 * 1e-3,
        rms * 1e3,
        sat as f64 / steps as f64 * 100.0,
        worst
    );
    // Measured 0.33 s to stay within 10 mm (the bench's threshold) from the start pose.
    assert!(last_outside < 2000, "converged only at step {last_outside}");
    // PSD noise 0.001 image units at 0.5 m depth is 0.5 mm; measured 1.6 mm RMS.
    assert!(rms < 0.005, "RMS {rms} m");
    // "Torque mostly within limits": measured over on 4.2 % of steps, worst 37 %.
    assert!(
        (sat as f64) < 0.10 * steps as f64,
        "over the limit on {sat} steps"
    );
    assert!(worst < 60.0, "worst excess {worst} %");
    assert!(c.plans_applied >= 200, "{c:?}");
}
