//! Proves that the algorithm calls never allocate: `alloc_counter::count` counts the heap
//! allocations this thread makes while the calls run.

mod common;

use common::*;
use nalgebra::{Matrix3, Matrix6xX, Vector3};
use robot_model::*;

#[test]
fn algorithm_calls_do_not_allocate() {
    let model = m16();
    let mut data = Data::new(&model);
    let arm = AnthropomorphicArm::new(&model, "tool0").unwrap();
    let mut simple = SimplifiedArm::new(&model, &[0.0, 0.5, 0.0], Coordinates::Motor).unwrap();
    let mut jac = Matrix6xX::zeros(6);
    let cam = model.frame_id("camera").unwrap();
    let q = [10.0, 50.0, -20.0, 5.0, 30.0, -10.0];
    let qd = [1.0, -2.0, 3.0, -4.0, 5.0, -6.0];
    let qdd = [0.5; 6];
    let mut fr = [0.0; 6];
    let mut sink = 0.0;
    let n = alloc_counter::count(|| {
        for coords in [Coordinates::Motor, Coordinates::Link] {
            sink += rnea(&model, &mut data, &q, &qd, &qdd, coords).unwrap()[0];
            sink += nonlinear_effects(&model, &mut data, &q, &qd, coords).unwrap()[1];
            sink += gravity(&model, &mut data, &q, coords).unwrap()[1];
            sink += crba(&model, &mut data, &q, coords).unwrap()[(1, 1)];
            sink += coriolis_matrix(&model, &mut data, &q, &qd, coords).unwrap()[(0, 1)];
            sink += aba(&model, &mut data, &q, &qd, &qdd, coords).unwrap()[2];
            forward_kinematics(&model, &mut data, &q, coords).unwrap();
            sink += data.frame_placement(cam).trans.x;
            frame_jacobian(
                &model,
                &mut data,
                &q,
                cam,
                ReferenceFrame::World,
                coords,
                &mut jac,
            )
            .unwrap();
            frame_jacobian(
                &model,
                &mut data,
                &q,
                cam,
                ReferenceFrame::Local,
                coords,
                &mut jac,
            )
            .unwrap();
            sink += frame_jdot_qd(
                &model,
                &mut data,
                &q,
                &qd,
                cam,
                ReferenceFrame::World,
                coords,
            )
            .unwrap()[0];
            sink += kinetic_energy(&model, &mut data, &q, &qd, coords).unwrap();
            sink += potential_energy(&model, &mut data, &q, coords).unwrap();
            model.friction(&qd, coords, &mut fr).unwrap();
            sink += arm.wrist_jacobian(&q, coords).unwrap()[(0, 0)];
            sink += arm.wrist_point(&q, coords).unwrap().x;
            let ik = arm
                .inverse_kinematics(
                    &Vector3::new(1.1, 0.2, 1.0),
                    &Matrix3::identity(),
                    &q,
                    coords,
                )
                .unwrap();
            sink += ik[0];
            let d = simple
                .compute(&[q[0], q[1], q[2]], &[qd[0], qd[1], qd[2]], coords)
                .unwrap();
            sink += d.m[(0, 0)] + d.c[(0, 1)] + d.g[1];
            simple.refreeze(&model, &q[3..], coords).unwrap();
        }
    });
    assert!(sink.is_finite());
    assert_eq!(n, 0, "algorithm calls allocated {n} times");
}
