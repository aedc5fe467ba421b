//! Forward kinematics against the reference numbers, Jacobians against finite differences.

mod common;

use common::*;
use robot_model::*;

fn frame_pos(model: &Model, data: &mut Data, q: &[f64], name: &str) -> nalgebra::Vector3<f64> {
    forward_kinematics(model, data, q, Coordinates::Link).unwrap();
    data.frame_placement(model.frame_id(name).unwrap()).trans
}

#[test]
fn m16ib20_flange_matches_reference_file() {
    // /work/shared/reference/m16ib20-kinematics.md, "Check" line.
    let model = m16();
    let mut data = Data::new(&model);
    let h = std::f64::consts::FRAC_PI_2;
    let cases = [
        ([0.0; 6], [0.990, 0.0, 1.395]),
        ([0.0, h, 0.0, 0.0, 0.0, 0.0], [1.020, 0.0, -0.315]),
        ([0.0, 0.0, h, 0.0, 0.0, 0.0], [0.050, 0.0, 2.135]),
    ];
    for (q, want) in cases {
        let p = frame_pos(&model, &mut data, &q, "flange");
        let err = (p - nalgebra::Vector3::from(want)).norm();
        assert!(err < 1e-4, "q {q:?}: flange {p:?}, want {want:?}");
    }
    // The FANUC World frame `base` sits 0.525 m above base_link.
    let p = frame_pos(&model, &mut data, &[0.0; 6], "base");
    assert!((p.z - 0.525).abs() < 1e-15);
}

use nalgebra::{Matrix3, Matrix6xX, Vector3};

/// Rotation vector of a small rotation from its skew part (acos of the trace loses digits).
fn rot_log(r: &Matrix3<f64>) -> Vector3<f64> {
    let s = (r - r.transpose()) * 0.5;
    let v = Vector3::new(s[(2, 1)], s[(0, 2)], s[(1, 0)]);
    let sin = v.norm();
    if sin < 1e-300 {
        v
    } else {
        v * (sin.asin() / sin)
    }
}

#[test]
fn frame_jacobians_match_central_differences() {
    for (model, frames) in [
        (m16(), vec!["wrist", "flange", "tool0", "camera", "link_3"]),
        (ur5(), vec!["tool0", "ee_link"]),
        (planar(), vec!["tip"]),
    ] {
        let n = model.nv();
        let mut data = Data::new(&model);
        let mut r = rng(10);
        let mut worst: f64 = 0.0;
        for _ in 0..20 {
            let q = rand_vec(&mut r, n, 2.5);
            for name in &frames {
                let f = model.frame_id(name).unwrap();
                let mut jw = Matrix6xX::zeros(n);
                let mut jl = Matrix6xX::zeros(n);
                frame_jacobian(
                    &model,
                    &mut data,
                    &q,
                    f,
                    ReferenceFrame::World,
                    Coordinates::Link,
                    &mut jw,
                )
                .unwrap();
                frame_jacobian(
                    &model,
                    &mut data,
                    &q,
                    f,
                    ReferenceFrame::Local,
                    Coordinates::Link,
                    &mut jl,
                )
                .unwrap();
                forward_kinematics(&model, &mut data, &q, Coordinates::Link).unwrap();
                let rot = data.frame_placement(f).rot;
                let h = 1e-6;
                for k in 0..n {
                    let mut qp = q.clone();
                    let mut qm = q.clone();
                    qp[k] += h;
                    qm[k] -= h;
                    forward_kinematics(&model, &mut data, &qp, Coordinates::Link).unwrap();
                    let pp = *data.frame_placement(f);
                    forward_kinematics(&model, &mut data, &qm, Coordinates::Link).unwrap();
                    let pm = *data.frame_placement(f);
                    let v = (pp.trans - pm.trans) / (2.0 * h);
                    let w = rot_log(&(pp.rot * pm.rot.transpose())) / (2.0 * h);
                    let col = jw.column(k);
                    worst = worst.max((col.fixed_rows::<3>(0) - v).norm());
                    worst = worst.max((col.fixed_rows::<3>(3) - w).norm());
                    // Local = world rotated into the frame's axes.
                    let cl = jl.column(k);
                    worst = worst.max((cl.fixed_rows::<3>(0) - rot.transpose() * v).norm());
                    worst = worst.max((cl.fixed_rows::<3>(3) - rot.transpose() * w).norm());
                }
            }
        }
        assert!(
            worst < 1e-8,
            "{}: Jacobian vs FD error {worst:e}",
            model.name()
        );
    }
}

#[test]
fn motor_jacobian_is_link_jacobian_over_gear_ratio() {
    let model = m16();
    let mut data = Data::new(&model);
    let q_link = [0.2, 0.3, -0.4, 0.5, 0.6, -0.7];
    let mut q_motor = [0.0; 6];
    model.link_to_motor(&q_link, &mut q_motor).unwrap();
    let f = model.frame_id("camera").unwrap();
    let (mut jl, mut jm) = (Matrix6xX::zeros(6), Matrix6xX::zeros(6));
    frame_jacobian(
        &model,
        &mut data,
        &q_link,
        f,
        ReferenceFrame::World,
        Coordinates::Link,
        &mut jl,
    )
    .unwrap();
    frame_jacobian(
        &model,
        &mut data,
        &q_motor,
        f,
        ReferenceFrame::World,
        Coordinates::Motor,
        &mut jm,
    )
    .unwrap();
    for k in 0..6 {
        let err = (jm.column(k) * model.gear_ratio(k) - jl.column(k)).norm();
        assert!(err < 1e-12, "column {k}: {err:e}");
    }
}

#[test]
fn jdot_qd_matches_central_difference_of_j_qd() {
    for model in [m16(), ur5()] {
        let n = model.nv();
        let mut data = Data::new(&model);
        let mut r = rng(11);
        let mut worst: f64 = 0.0;
        for _ in 0..20 {
            let q = rand_vec(&mut r, n, 2.5);
            let qd = rand_vec(&mut r, n, 1.5);
            for f in 0..model.frames().len() {
                let f = model.frame_id(&model.frames()[f].name.clone()).unwrap();
                let drift = frame_jdot_qd(
                    &model,
                    &mut data,
                    &q,
                    &qd,
                    f,
                    ReferenceFrame::World,
                    Coordinates::Link,
                )
                .unwrap();
                let h = 1e-6;
                let qp: Vec<f64> = q.iter().zip(&qd).map(|(a, b)| a + h * b).collect();
                let qm: Vec<f64> = q.iter().zip(&qd).map(|(a, b)| a - h * b).collect();
                let mut j = Matrix6xX::zeros(n);
                frame_jacobian(
                    &model,
                    &mut data,
                    &qp,
                    f,
                    ReferenceFrame::World,
                    Coordinates::Link,
                    &mut j,
                )
                .unwrap();
                let vp = &j * nalgebra::DVector::from_column_slice(&qd);
                frame_jacobian(
                    &model,
                    &mut data,
                    &qm,
                    f,
                    ReferenceFrame::World,
                    Coordinates::Link,
                    &mut j,
                )
                .unwrap();
                let vm = &j * nalgebra::DVector::from_column_slice(&qd);
                let fd = (vp - vm) / (2.0 * h);
                for k in 0..6 {
                    worst = worst.max((fd[k] - drift[k]).abs());
                }
                // Local drift is the world drift in the frame's axes.
                let local = frame_jdot_qd(
                    &model,
                    &mut data,
                    &q,
                    &qd,
                    f,
                    ReferenceFrame::Local,
                    Coordinates::Link,
                )
                .unwrap();
                forward_kinematics(&model, &mut data, &q, Coordinates::Link).unwrap();
                let rt = data.frame_placement(f).rot.transpose();
                worst =
                    worst.max((local.fixed_rows::<3>(0) - rt * drift.fixed_rows::<3>(0)).norm());
                worst =
                    worst.max((local.fixed_rows::<3>(3) - rt * drift.fixed_rows::<3>(3)).norm());
            }
        }
        assert!(
            worst < 1e-7,
            "{}: Jdot qd vs FD error {worst:e}",
            model.name()
        );
    }
}
