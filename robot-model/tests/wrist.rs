//! The paper's tailored M-16iB pieces (section II.B): wrist point, its 3x3 Jacobian, arm IK and
//! wrist orientation IK.

mod common;

use common::*;
use nalgebra::{Matrix6xX, Vector3};
use rand::Rng;
use robot_model::*;

#[test]
fn wrist_point_and_jacobian_agree_with_general_algorithms() {
    let model = m16();
    let arm = AnthropomorphicArm::new(&model, "flange").unwrap();
    let mut data = Data::new(&model);
    let w = model.frame_id("wrist").unwrap();
    let mut r = rng(20);
    let mut j6 = Matrix6xX::zeros(6);
    for _ in 0..100 {
        let q = rand_vec(&mut r, 6, 3.0);
        for coords in [Coordinates::Link, Coordinates::Motor] {
            let qc: Vec<f64> = match coords {
                Coordinates::Link => q.clone(),
                Coordinates::Motor => (0..6).map(|k| q[k] * model.gear_ratio(k)).collect(),
            };
            forward_kinematics(&model, &mut data, &qc, coords).unwrap();
            let p = arm.wrist_point(&qc, coords).unwrap();
            assert!((p - data.frame_placement(w).trans).norm() < 1e-12);
            // The cylindrical radius is the distance of W from the J1 axis.
            let cyl = arm.wrist_cylindrical(&qc, coords).unwrap();
            assert!((cyl.x.abs() - p.x.hypot(p.y)).abs() < 1e-12 && (cyl.z - p.z).abs() < 1e-12);
            let jw = arm.wrist_jacobian(&qc, coords).unwrap();
            frame_jacobian(
                &model,
                &mut data,
                &qc,
                w,
                ReferenceFrame::World,
                coords,
                &mut j6,
            )
            .unwrap();
            let err = (j6.fixed_view::<3, 3>(0, 0) - jw).norm();
            assert!(err < 1e-12, "J_rbt,p differs by {err:e}");
            assert!(j6.fixed_view::<3, 3>(0, 3).norm() < 1e-12);
        }
    }
}

/// Joint angles in the reachable, non-singular part of the limits (q5 away from 0).
fn random_pose(r: &mut rand_chacha::ChaCha8Rng) -> [f64; 6] {
    let mut q5: f64 = r.random_range(0.15..2.3);
    if r.random_bool(0.5) {
        q5 = -q5;
    }
    [
        r.random_range(-2.9..2.9),
        r.random_range(-1.0..1.4),
        // The elbow keeps the side it has at q = 0 while q3 < 1.436 rad (see arm_ik).
        r.random_range(-1.2..1.3),
        r.random_range(-3.0..3.0),
        q5,
        r.random_range(-3.0..3.0),
    ]
}

#[test]
fn inverse_kinematics_round_trips_forward_kinematics() {
    let model = m16();
    let mut data = Data::new(&model);
    let mut r = rng(21);
    let mut worst_q: f64 = 0.0;
    let mut worst_pose: f64 = 0.0;
    for tool in ["flange", "tool0", "camera"] {
        let arm = AnthropomorphicArm::new(&model, tool).unwrap();
        let f = model.frame_id(tool).unwrap();
        let w = model.frame_id("wrist").unwrap();
        for _ in 0..300 {
            let q = random_pose(&mut r);
            forward_kinematics(&model, &mut data, &q, Coordinates::Link).unwrap();
            let rot = data.frame_placement(f).rot;
            let pw = data.frame_placement(w).trans;
            if arm.wrist_cylindrical(&q, Coordinates::Link).unwrap().x < 0.1 {
                continue; // W behind the J1 axis: the back solution, not what arm_ik returns
            }
            // Hint: the true wrist angles disturbed by up to 0.3 rad.
            let mut hint = q;
            for h in &mut hint[3..] {
                *h += r.random_range(-0.3..0.3);
            }
            let sol = arm
                .inverse_kinematics(&pw, &rot, &hint, Coordinates::Link)
                .unwrap();
            for k in 0..6 {
                worst_q = worst_q.max((sol[k] - q[k]).abs());
            }
            forward_kinematics(&model, &mut data, &sol, Coordinates::Link).unwrap();
            let e = (data.frame_placement(f).rot - rot).norm()
                + (data.frame_placement(w).trans - pw).norm();
            worst_pose = worst_pose.max(e);
        }
    }
    assert!(worst_q < 1e-9, "IK joint error {worst_q:e}");
    assert!(worst_pose < 1e-12, "FK(IK) pose error {worst_pose:e}");
}

#[test]
fn wrist_ik_in_motor_coordinates_and_at_the_singularity() {
    let model = m16();
    let arm = AnthropomorphicArm::new(&model, "tool0").unwrap();
    let mut data = Data::new(&model);
    let f = model.frame_id("tool0").unwrap();
    // Motor coordinates: same solution times the gear ratio.
    let q = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6];
    let mut qm = [0.0; 6];
    model.link_to_motor(&q, &mut qm).unwrap();
    forward_kinematics(&model, &mut data, &q, Coordinates::Link).unwrap();
    let rot = data.frame_placement(f).rot;
    let sol = arm.wrist_ik(&qm, &rot, Coordinates::Motor).unwrap();
    for k in 0..3 {
        assert!((sol[k] / model.gear_ratio(k + 3) - q[k + 3]).abs() < 1e-9);
    }
    // q5 = 0: J4 and J6 align; J4 keeps its hint and the tool rotation is still met.
    let q = [0.1, 0.2, 0.3, 0.7, 0.0, -0.2];
    forward_kinematics(&model, &mut data, &q, Coordinates::Link).unwrap();
    let rot = data.frame_placement(f).rot;
    let hint = [0.1, 0.2, 0.3, 0.5, 0.0, 0.0];
    let sol = arm.wrist_ik(&hint, &rot, Coordinates::Link).unwrap();
    assert!((sol[0] - 0.5).abs() < 1e-12 && sol[1].abs() < 1e-6);
    assert!(
        (sol[0] + sol[2] - 0.5).abs() < 1e-9,
        "J4 + J6 must stay 0.5, got {sol:?}"
    );
    let full = [0.1, 0.2, 0.3, sol[0], sol[1], sol[2]];
    forward_kinematics(&model, &mut data, &full, Coordinates::Link).unwrap();
    assert!((data.frame_placement(f).rot - rot).norm() < 1e-9);
}

#[test]
fn arm_ik_rejects_unreachable_points_without_panicking() {
    let model = m16();
    let arm = AnthropomorphicArm::new(&model, "flange").unwrap();
    for w in [
        Vector3::new(5.0, 0.0, 1.0),
        Vector3::new(0.0, 0.0, 1.0),
        Vector3::new(f64::NAN, 0.0, 1.0),
    ] {
        assert!(matches!(
            arm.arm_ik(&w, Coordinates::Link),
            Err(Error::Unreachable(_))
        ));
    }
    // A model without a spherical wrist is refused with a structure error.
    assert!(matches!(
        AnthropomorphicArm::new(&ur5(), "tool0"),
        Err(Error::Structure(_))
    ));
    assert!(matches!(
        AnthropomorphicArm::new(&planar(), "tip"),
        Err(Error::Structure(_))
    ));
}
