//! One control cycle (VSDC predict + KVS + RDC) of the 6-DOF controller. Prints p50/p99 over
//! 20000 cycles (wall and thread CPU time) before the criterion measurement.
//!
//! With the optimal law the cycle at a new frame only predicts the N + d target points and
//! hands them to the QP worker; their arm IK runs there (`core::ArmHorizon`).

use std::hint::black_box;
use std::time::Instant;

use controller::core::{Controller, ControllerConfig, ControllerInputs, ControllerOutputs, KvsLaw};
use controller::rdc::RdcConfig;
use controller::vsdc::CameraMeasurement;
use criterion::{Criterion, criterion_group, criterion_main};
use nalgebra::Vector3;

fn thread_cpu() -> f64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime only writes the timespec we pass.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

fn setup(law: KvsLaw) -> (Controller, [f64; 6]) {
    let model = robot_model::Model::from_robot_dir(robot_model::robot_dir("m16ib20")).unwrap();
    let mut q = [0.0; 6];
    model
        .link_to_motor(&[0.0, 0.2, -0.1, 0.0, -0.6, 0.0], &mut q)
        .unwrap();
    let mut cfg = ControllerConfig::with_rdc(RdcConfig::robust(6, 200.0, 1.0, 20.0));
    cfg.kvs_law = law;
    cfg.threaded_qp = true;
    // The shipped Fig 12 lead: N + 4 predicted points per frame.
    cfg.optimal.plan_lead_steps = 4;
    (Controller::new(model, cfg).unwrap(), q)
}

fn meas(k: i64) -> Option<CameraMeasurement> {
    (k % 33 == 0 && k >= 33).then(|| CameraMeasurement {
        capture_us: (k - 33) * 1000,
        valid: true,
        position: Vector3::new(0.05, -0.02, 0.4),
        orientation: None,
        position_sigma: 0.001,
    })
}

fn distribution(law: KvsLaw) {
    let (mut ctl, q) = setup(law);
    let mut out = ControllerOutputs::default();
    let mut wall = Vec::with_capacity(20_000);
    let mut cpu = Vec::with_capacity(20_000);
    for k in 0..21_000i64 {
        let inp = ControllerInputs {
            q,
            qd: [0.0; 6],
            measurement: meas(k),
        };
        let c0 = thread_cpu();
        let t0 = Instant::now();
        ctl.step(k * 1000, &inp, &mut out);
        let w = t0.elapsed().as_secs_f64() * 1e6;
        let c = (thread_cpu() - c0) * 1e6;
        if k >= 1000 {
            wall.push(w);
            cpu.push(c);
        }
    }
    wall.sort_by(f64::total_cmp);
    cpu.sort_by(f64::total_cmp);
    let p = |v: &[f64], f: f64| v[((v.len() - 1) as f64 * f) as usize];
    println!(
        "cycle {law:?} [us] over 20000: wall p50 {:.1} p99 {:.1} max {:.1}; thread CPU p50 {:.1} p99 {:.1}",
        p(&wall, 0.5),
        p(&wall, 0.99),
        wall[wall.len() - 1],
        p(&cpu, 0.5),
        p(&cpu, 0.99)
    );
}

fn bench(c: &mut Criterion) {
    distribution(KvsLaw::Jacobian);
    distribution(KvsLaw::Optimal);
    let (mut ctl, q) = setup(KvsLaw::Jacobian);
    let mut out = ControllerOutputs::default();
    let mut k = 0i64;
    c.bench_function("controller_cycle_jacobian", |b| {
        b.iter(|| {
            k += 1;
            let inp = ControllerInputs {
                q,
                qd: [0.0; 6],
                measurement: meas(k),
            };
            ctl.step(k * 1000, black_box(&inp), &mut out);
            black_box(out.rdc.tau[0]);
        })
    });
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(30).measurement_time(std::time::Duration::from_secs(3));
    targets = bench
}
criterion_main!(benches);
