//! Criterion benchmarks of the 6-DOF M-16iB/20 algorithms (motor coordinates, rotor inertia
//! included), to compare with Pinocchio 4.1 on this machine: RNEA 1.39 us, CRBA 0.88 us,
//! ABA 2.8 us. Run with `cargo bench -p robot-model`.

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use nalgebra::Matrix6xX;
use robot_model::*;

fn benches(c: &mut Criterion) {
    let model = Model::from_robot_dir(robot_dir("m16ib20")).expect("m16ib20 loads");
    let mut data = Data::new(&model);
    let q = [20.0, 100.0, -30.0, 15.0, 40.0, -10.0];
    let qd = [5.0, -8.0, 10.0, -12.0, 15.0, -20.0];
    let qdd = [50.0, -30.0, 40.0, 60.0, -70.0, 80.0];
    let co = Coordinates::Motor;
    let cam = model.frame_id("camera").expect("camera frame");
    let mut jac = Matrix6xX::zeros(6);
    let arm = AnthropomorphicArm::new(&model, "tool0").expect("spherical wrist");
    let mut simple = SimplifiedArm::new(&model, &[15.0, 40.0, -10.0], co).expect("simplified");

    let mut g = c.benchmark_group("m16ib20");
    g.bench_function("rnea", |b| {
        b.iter(|| {
            rnea(
                &model,
                &mut data,
                black_box(&q),
                black_box(&qd),
                black_box(&qdd),
                co,
            )
            .map(|t| t[0])
        })
    });
    g.bench_function("crba", |b| {
        b.iter(|| crba(&model, &mut data, black_box(&q), co).map(|m| m[(0, 0)]))
    });
    g.bench_function("aba", |b| {
        b.iter(|| {
            aba(
                &model,
                &mut data,
                black_box(&q),
                black_box(&qd),
                black_box(&qdd),
                co,
            )
            .map(|a| a[0])
        })
    });
    g.bench_function("forward_kinematics", |b| {
        b.iter(|| forward_kinematics(&model, &mut data, black_box(&q), co))
    });
    g.bench_function("frame_jacobian", |b| {
        b.iter(|| {
            frame_jacobian(
                &model,
                &mut data,
                black_box(&q),
                cam,
                ReferenceFrame::World,
                co,
                &mut jac,
            )
        })
    });
    g.bench_function("frame_jdot_qd", |b| {
        b.iter(|| {
            frame_jdot_qd(
                &model,
                &mut data,
                black_box(&q),
                black_box(&qd),
                cam,
                ReferenceFrame::World,
                co,
            )
        })
    });
    g.bench_function("coriolis_matrix", |b| {
        b.iter(|| {
            coriolis_matrix(&model, &mut data, black_box(&q), black_box(&qd), co).map(|m| m[(0, 1)])
        })
    });
    g.bench_function("wrist_jacobian_3x3", |b| {
        b.iter(|| arm.wrist_jacobian(black_box(&q), co))
    });
    g.bench_function("simplified_j1_j3_m_c_g", |b| {
        b.iter(|| {
            simple.compute(
                black_box(&[20.0, 100.0, -30.0]),
                black_box(&[5.0, -8.0, 10.0]),
                co,
            )
        })
    });
    g.finish();
}

criterion_group!(robot, benches);
criterion_main!(robot);
