//! Build+solve time of the constrained optimal KVS QP (eq 10-13) for N = 33.
//!
//! Before the criterion groups it prints the distribution (p50/p90/p99/max) over 2000 solves
//! with varying targets and initial states, since the goal is stated as median and p99: once for
//! the default configuration and once for the Fig 12 setting (M-16iB motor-side numbers).
//! `QP_SOLVES=200 QP_ONLY=1` runs only that many solves per distribution and skips criterion,
//! for instruction counts under `valgrind --tool=callgrind`, which do not swing with the load.
//! `QP_TOL=1e-5` sets the default configuration's solver tolerance (to weigh accuracy against
//! iterations).

use std::hint::black_box;
use std::time::Instant;

use controller::kvs::optimal::{OptimalKvsConfig, OptimalKvsQp, PlanStatus, QpPlan, QpProblem};
use criterion::{Criterion, criterion_group, criterion_main};
use nalgebra::{Matrix3, Vector3};

/// The Fig 12 setting: M-16iB J1-J3 on the motor side (M ~ 1e-3 kg m^2, G up to 0.9 Nm), the
/// drives' 418.9 rad/s, 4/4/2 Nm with 15 % kept for the feedback terms, the shipped jerk term; every third period the
/// plan starts 5 motor rad off the target (torque-limited), the others 0.2 rad off.
fn fig12_config() -> OptimalKvsConfig {
    OptimalKvsConfig {
        v_max: [418.9; 3],
        tau_reserve: 0.15,
        // As controller/configs/m16ib_constrained.toml.
        jerk_weight: 1e-4,
        mu: 0.0015,
        ..OptimalKvsConfig::default()
    }
}

fn fig12_problem(cfg: &OptimalKvsConfig, k: usize) -> QpProblem {
    let ph = k as f64 * 0.21;
    let mut pr = QpProblem {
        id: k as u64,
        n: cfg.horizon,
        q0: Vector3::new(20.0 * ph.sin(), -30.0, 15.0 * ph.cos()),
        qd0: Vector3::new(60.0 * ph.cos(), 10.0 * ph.sin(), -20.0),
        m: Matrix3::new(8.2e-4, 0.0, 0.0, 0.0, 1.02e-3, 1.5e-4, 0.0, 1.5e-4, 6.9e-4),
        c: Matrix3::new(2e-6, 1e-6, 0.0, -1e-6, 2e-6, 1e-6, 0.0, -1e-6, 1e-6),
        g: Vector3::new(0.0, 0.5 + 0.3 * ph.sin(), 0.86),
        ..QpProblem::default()
    };
    let off = if k % 3 == 0 { 5.0 } else { 0.2 };
    for i in 0..cfg.horizon {
        let t = (i + 1) as f64 * cfg.dt;
        let q = pr.q0 + pr.qd0 * t;
        pr.q_tgt[i] = q + Vector3::new(off, -off, 0.5 * off);
        pr.qd_tgt[i] = pr.qd0;
    }
    pr
}

fn problem(cfg: &OptimalKvsConfig, k: usize) -> QpProblem {
    // A target swinging in joint space, the robot somewhere behind it: some periods have active
    // torque limits, some do not.
    let ph = k as f64 * 0.21;
    let mut pr = QpProblem {
        id: k as u64,
        n: cfg.horizon,
        q0: Vector3::new(0.1 * ph.sin(), -0.05, 0.02 * ph.cos()),
        qd0: Vector3::new(1.5 * ph.cos(), 0.3, -0.2),
        m: Matrix3::new(0.02, 0.004, 0.0, 0.004, 0.015, 0.002, 0.0, 0.002, 0.008),
        c: Matrix3::new(0.001, 0.0002, 0.0, 0.0, 0.001, 0.0, 0.0, 0.0001, 0.0005),
        g: Vector3::new(0.0, 1.5 + 0.3 * ph.sin(), 0.6),
        ..QpProblem::default()
    };
    let amp = if k % 3 == 0 { 2.0 } else { 0.2 };
    for i in 0..cfg.horizon {
        let t = (i + 1) as f64 * cfg.dt;
        pr.q_tgt[i] = Vector3::new(amp * (ph + t).sin(), 0.3 * amp, -0.1 * amp);
        pr.qd_tgt[i] = Vector3::new(amp * (ph + t).cos(), 0.0, 0.0);
    }
    pr
}

/// CPU time of this thread [s]: on a shared, loaded machine it shows the solve's own cost.
fn thread_cpu() -> f64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime only writes the timespec we pass.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

fn distribution(
    name: &str,
    cfg: &OptimalKvsConfig,
    problem: impl Fn(&OptimalKvsConfig, usize) -> QpProblem,
) {
    // No wall-time limit: a loaded machine must not turn slow solves into failures here.
    let mut qp = OptimalKvsQp::with_time_limit(cfg.clone(), false).unwrap();
    let mut plan = QpPlan::default();
    let mut times = Vec::with_capacity(2000);
    let mut cpu = Vec::with_capacity(2000);
    let mut iters = Vec::with_capacity(2000);
    let mut not_solved = 0;
    let mut lean = 0;
    let count: usize = std::env::var("QP_SOLVES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(2000);
    for k in 0..count {
        let pr = problem(cfg, k);
        let c0 = thread_cpu();
        let t0 = Instant::now();
        qp.solve(&pr, &mut plan);
        times.push(t0.elapsed().as_secs_f64() * 1e3);
        cpu.push((thread_cpu() - c0) * 1e3);
        iters.push(plan.iterations);
        if plan.status != PlanStatus::Solved {
            not_solved += 1;
        }
        if !plan.velocity_rows {
            lean += 1;
        }
    }
    times.sort_by(f64::total_cmp);
    cpu.sort_by(f64::total_cmp);
    iters.sort();
    println!(
        "QP {name} N={} update+solve over {count} solves [ms]: wall p50 {:.3} p90 {:.3} p99 {:.3} \
         max {:.3}; thread CPU p50 {:.3} p99 {:.3}; iterations p50 {} max {}; not solved {}; \
         velocity rows dropped {lean}",
        cfg.horizon,
        percentile(&times, 0.5),
        percentile(&times, 0.9),
        percentile(&times, 0.99),
        times[times.len() - 1],
        percentile(&cpu, 0.5),
        percentile(&cpu, 0.99),
        iters[iters.len() / 2],
        iters[iters.len() - 1],
        not_solved
    );
}

/// The distributions run under SCHED_FIFO 10 where permitted, as the binary's QP worker does
/// (one step below its FIFO cycle thread): time-shared, a loaded machine's builds preempt the
/// solve and the wall-time tail measures them, not the QP. Returns the policy's name.
fn worker_policy() -> &'static str {
    let p = libc::sched_param { sched_priority: 10 };
    // SAFETY: valid sched_param; 0 = this thread.
    if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &p) } == 0 {
        "SCHED_FIFO 10"
    } else {
        "time-shared (SCHED_FIFO refused)"
    }
}

fn bench(c: &mut Criterion) {
    println!("QP distributions: {}", worker_policy());
    let mut cfg = OptimalKvsConfig::default();
    if let Some(t) = std::env::var("QP_TOL").ok().and_then(|v| v.parse().ok()) {
        cfg.solver_tolerance = t;
    }
    distribution("default config", &cfg, problem);
    let fig12 = fig12_config();
    distribution("fig12 setting", &fig12, fig12_problem);
    if std::env::var("QP_ONLY").is_ok() {
        std::process::exit(0);
    }
    // Criterion's own runs stay time-shared, as before.
    let p = libc::sched_param { sched_priority: 0 };
    // SAFETY: valid sched_param; 0 = this thread; lowering is always permitted.
    unsafe { libc::sched_setscheduler(0, libc::SCHED_OTHER, &p) };
    let mut qp = OptimalKvsQp::new(cfg.clone()).unwrap();
    let mut plan = QpPlan::default();
    let probs: Vec<QpProblem> = (0..64).map(|k| problem(&cfg, k)).collect();
    let mut k = 0;
    c.bench_function("qp_n33_update_and_solve", |b| {
        b.iter(|| {
            k = (k + 1) % probs.len();
            qp.solve(black_box(&probs[k]), &mut plan);
            black_box(plan.qdd[0]);
        })
    });
    let mut qp12 = OptimalKvsQp::new(fig12.clone()).unwrap();
    let probs12: Vec<QpProblem> = (0..64).map(|k| fig12_problem(&fig12, k)).collect();
    c.bench_function("qp_n33_fig12_update_and_solve", |b| {
        b.iter(|| {
            k = (k + 1) % probs12.len();
            qp12.solve(black_box(&probs12[k]), &mut plan);
            black_box(plan.qdd[0]);
        })
    });
    c.bench_function("qp_n33_build_new_solver_and_solve", |b| {
        b.iter(|| {
            k = (k + 1) % probs.len();
            let mut fresh = OptimalKvsQp::new(cfg.clone()).unwrap();
            fresh.solve(black_box(&probs[k]), &mut plan);
            black_box(plan.qdd[0]);
        })
    });
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(30).measurement_time(std::time::Duration::from_secs(3));
    targets = bench
}
criterion_main!(benches);
