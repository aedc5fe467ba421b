//! Minimum-over-batches timing of the 6-DOF algorithms: robust to other processes sharing the
//! CPU (the criterion bench reports medians, which a loaded machine inflates).
//! `cargo run --release -p robot-model --example timing_min`

use std::hint::black_box;
use std::time::Instant;

use nalgebra::Matrix6xX;
use robot_model::*;

fn min_ns<F: FnMut()>(mut f: F) -> f64 {
    let batch = 2000;
    let mut best = f64::INFINITY;
    for _ in 0..300 {
        let t = Instant::now();
        for _ in 0..batch {
            f();
        }
        best = best.min(t.elapsed().as_nanos() as f64 / batch as f64);
    }
    best
}

fn main() -> Result<()> {
    let model = Model::from_robot_dir(robot_dir("m16ib20"))?;
    let mut d = Data::new(&model);
    let q = [20.0, 100.0, -30.0, 15.0, 40.0, -10.0];
    let qd = [5.0, -8.0, 10.0, -12.0, 15.0, -20.0];
    let qdd = [50.0, -30.0, 40.0, 60.0, -70.0, 80.0];
    let co = Coordinates::Motor;
    let cam = model.frame_id("camera")?;
    let mut jac = Matrix6xX::zeros(6);
    let mut simple = SimplifiedArm::new(&model, &[15.0, 40.0, -10.0], co)?;
    let rows: [(&str, f64); 7] = [
        (
            "rnea",
            min_ns(|| {
                drop(black_box(rnea(
                    &model,
                    &mut d,
                    black_box(&q),
                    &qd,
                    &qdd,
                    co,
                )))
            }),
        ),
        (
            "crba",
            min_ns(|| drop(black_box(crba(&model, &mut d, black_box(&q), co)))),
        ),
        (
            "aba",
            min_ns(|| drop(black_box(aba(&model, &mut d, black_box(&q), &qd, &qdd, co)))),
        ),
        (
            "forward_kinematics",
            min_ns(|| {
                drop(black_box(forward_kinematics(
                    &model,
                    &mut d,
                    black_box(&q),
                    co,
                )))
            }),
        ),
        (
            "frame_jacobian",
            min_ns(|| {
                drop(black_box(frame_jacobian(
                    &model,
                    &mut d,
                    black_box(&q),
                    cam,
                    ReferenceFrame::World,
                    co,
                    &mut jac,
                )))
            }),
        ),
        (
            "coriolis_matrix",
            min_ns(|| {
                drop(black_box(coriolis_matrix(
                    &model,
                    &mut d,
                    black_box(&q),
                    &qd,
                    co,
                )))
            }),
        ),
        (
            "simplified_j1_j3_m_c_g",
            min_ns(|| {
                drop(black_box(simple.compute(
                    black_box(&[20.0, 100.0, -30.0]),
                    &[5.0, -8.0, 10.0],
                    co,
                )))
            }),
        ),
    ];
    for (name, ns) in rows {
        println!("{name:<24} {ns:8.1} ns");
    }
    Ok(())
}
