//! Build+solve time of the constrained optimal KVS QP (eq 10-13) for N = 33.
//!
//! Before the criterion groups it prints the distribution (p50/p90/p99/max) over 2000 solves
//! with varying targets and initial states, since the goal is stated as median and p99.

use std::hint::black_box;
use std::time::Instant;

use controller::kvs::optimal::{OptimalKvsConfig, OptimalKvsQp, PlanStatus, QpPlan, QpProblem};
use criterion::{Criterion, criterion_group, criterion_main};
use nalgebra::{Matrix3, Vector3};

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

fn distribution(cfg: &OptimalKvsConfig) {
    let mut qp = OptimalKvsQp::new(cfg.clone()).unwrap();
    let mut plan = QpPlan::default();
    let mut times = Vec::with_capacity(2000);
    let mut cpu = Vec::with_capacity(2000);
    let mut iters = Vec::with_capacity(2000);
    let mut not_solved = 0;
    for k in 0..2000 {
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
    }
    times.sort_by(f64::total_cmp);
    cpu.sort_by(f64::total_cmp);
    iters.sort();
    println!(
        "QP N={} update+solve over 2000 solves [ms]: wall p50 {:.3} p90 {:.3} p99 {:.3} max {:.3}; \
         thread CPU p50 {:.3} p99 {:.3}; iterations p50 {} max {}; not solved {}",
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

fn bench(c: &mut Criterion) {
    let cfg = OptimalKvsConfig::default();
    distribution(&cfg);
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
