//! M-16iB/20 model properties the paper relies on: gravity holding within the motor limits, and
//! the simplified J1-J3 model (section III.B, Fig 11) staying close to the full model.

mod common;

use std::f64::consts::PI;

use common::*;
use nalgebra::{Matrix3, Rotation3, Vector3};
use robot_model::*;

#[test]
fn gravity_holding_within_half_of_motor_limits() {
    let model = m16();
    let arm = AnthropomorphicArm::new(&model, "flange").unwrap();
    let mut data = Data::new(&model);
    let limits: Vec<f64> = model.torque_limits().collect();
    let mut worst = [0.0f64; 6];
    let mut points = 0;
    // Task workspace in front of the robot: W in the box 0.8 <= x <= 1.3, |y| <= 0.4,
    // 0.6 <= z <= 1.4 m (base_link) and within 95% of the arm's reach from the J2 axis, any
    // wrist pose with |q5| <= pi/2.
    let reach = 0.95 * (0.77 + 0.74f64.hypot(0.1));
    let mut skipped = 0;
    for ix in 0..=5 {
        for iy in 0..=8 {
            for iz in 0..=8 {
                let w = Vector3::new(
                    0.8 + 0.1 * ix as f64,
                    -0.4 + 0.1 * iy as f64,
                    0.6 + 0.1 * iz as f64,
                );
                let r = w.x.hypot(w.y) - 0.15;
                if r.hypot(w.z - 0.525) > reach {
                    skipped += 1;
                    continue;
                }
                let a = arm.arm_ik(&w, Coordinates::Link).unwrap();
                for i4 in 0..8 {
                    for i5 in 0..=8 {
                        let q = [
                            a[0],
                            a[1],
                            a[2],
                            -PI + i4 as f64 * PI / 4.0,
                            -PI / 2.0 + i5 as f64 * PI / 8.0,
                            0.0,
                        ];
                        let mut qm = [0.0; 6];
                        model.link_to_motor(&q, &mut qm).unwrap();
                        let g = gravity(&model, &mut data, &qm, Coordinates::Motor).unwrap();
                        for k in 0..6 {
                            worst[k] = worst[k].max(g[k].abs() / limits[k]);
                        }
                        points += 1;
                    }
                }
            }
        }
    }
    println!(
        "gravity holding / motor limit over {points} poses ({skipped} W points out of reach): {worst:.3?}"
    );
    for (k, w) in worst.iter().enumerate() {
        assert!(
            *w <= 0.5,
            "J{}: holding needs {:.0}% of the limit",
            k + 1,
            w * 100.0
        );
    }
    // J2 and J3 are sized to use most of that half: the ratios are not vacuous.
    assert!(worst[1] > 0.3 && worst[2] > 0.3);
}

/// Damped swinging target in the y-z plane in front of the robot (paper Fig 5), as a pendulum
/// of length 0.8 m hanging from (1.2, 0, 1.8): wrist-point target and its velocity, and the
/// swing angle (the target's rotation about the world x axis).
fn target(t: f64) -> (Vector3<f64>, Vector3<f64>, f64) {
    let (len, w, decay, amp) = (0.8, 2.2, 0.1, 0.35);
    let phi = amp * (-decay * t).exp() * (w * t).sin();
    let dphi = amp * (-decay * t).exp() * (w * (w * t).cos() - decay * (w * t).sin());
    let p = Vector3::new(1.2, len * phi.sin(), 1.8 - len * phi.cos());
    let v = Vector3::new(0.0, len * phi.cos() * dphi, len * phi.sin() * dphi);
    (p, v, phi)
}

/// Runs a KVS-like approach-and-track trajectory (eq 9 on the wrist point with K_kvs = 3/s,
/// first-order filtered as the dynamic surface does, wrist angles tracking the target rotation)
/// and returns, per joint J1-J3, the largest |tau_full - tau_simplified| in motor Nm and the
/// largest |tau_full|. `refreeze` re-freezes J4-J6 at their current angles every 33 ms (one
/// vision period) instead of once at the start.
fn fig11_errors(refreeze: Option<usize>) -> ([f64; 3], [f64; 3]) {
    let model = m16();
    let arm = AnthropomorphicArm::new(&model, "tool0").unwrap();
    let mut data = Data::new(&model);
    let co = Coordinates::Link;
    let dt = 1e-3;
    let a0 = arm.arm_ik(&Vector3::new(1.0, -0.3, 1.3), co).unwrap();
    let mut q = [a0[0], a0[1], a0[2], 0.3, -0.8, 0.2];
    forward_kinematics(&model, &mut data, &q, co).unwrap();
    let tool = model.frame_id("tool0").unwrap();
    let r0: Matrix3<f64> = data.frame_placement(tool).rot;
    let mut qd = [0.0; 6];
    let mut simple = SimplifiedArm::new(&model, &q[3..], co).unwrap();
    let (mut err, mut peak) = ([0.0f64; 3], [0.0f64; 3]);
    let vmax: Vec<f64> = model
        .joints()
        .iter()
        .map(|j| 0.8 * j.link_velocity_limit().min(j.urdf_velocity))
        .collect();
    for step in 0..4000 {
        let t = step as f64 * dt;
        if let Some(n) = refreeze
            && step % n == 0
        {
            simple.refreeze(&model, &q[3..], co).unwrap();
        }
        let (p_tgt, v_tgt, phi) = target(t);
        let p = arm.wrist_point(&q, co).unwrap();
        let j = arm.wrist_jacobian(&q, co).unwrap();
        let v_cmd = v_tgt + (p_tgt - p) * 3.0;
        let qd123 = j.lu().solve(&v_cmd).unwrap();
        let r_tgt = Rotation3::from_axis_angle(&Vector3::x_axis(), phi).into_inner() * r0;
        let w_tgt = arm.wrist_ik(&q, &r_tgt, co).unwrap();
        let mut qd_cmd = [qd123[0], qd123[1], qd123[2], 0.0, 0.0, 0.0];
        for k in 0..3 {
            qd_cmd[k + 3] = 4.0 * (w_tgt[k] - q[k + 3]);
        }
        // Speed limits by uniform scaling, then the first-order (dynamic surface) filter.
        let scale = (0..6)
            .map(|k| qd_cmd[k].abs() / vmax[k])
            .fold(1.0, f64::max);
        let mut qdd = [0.0; 6];
        for k in 0..6 {
            let v = qd_cmd[k] / scale;
            qdd[k] = (v - qd[k]) / 0.05;
        }
        let tau = rnea(&model, &mut data, &q, &qd, &qdd, Coordinates::Link)
            .unwrap()
            .clone();
        let ts = simple
            .torque(
                &[q[0], q[1], q[2]],
                &[qd[0], qd[1], qd[2]],
                &[qdd[0], qdd[1], qdd[2]],
                Coordinates::Link,
            )
            .unwrap();
        for k in 0..3 {
            let n = model.gear_ratio(k);
            err[k] = err[k].max((tau[k] - ts[k]).abs() / n);
            peak[k] = peak[k].max(tau[k].abs() / n);
        }
        for k in 0..6 {
            qd[k] += qdd[k] * dt;
            q[k] += qd[k] * dt;
        }
    }
    // The trajectory does reach and track the target.
    let (p_tgt, _, _) = target(4.0);
    assert!((arm.wrist_point(&q, co).unwrap() - p_tgt).norm() < 0.05);
    (err, peak)
}

#[test]
fn simplified_j1_j3_model_stays_close_to_full_model_along_kvs_trajectory() {
    let limits = [4.0, 4.0, 2.0];
    let (err, peak) = fig11_errors(None);
    println!(
        "frozen once:   max |tau_full - tau_simpl| = {err:.4?} Nm, max |tau_full| = {peak:.3?} Nm"
    );
    let (err33, _) = fig11_errors(Some(33));
    println!("refrozen 33ms: max |tau_full - tau_simpl| = {err33:.4?} Nm");
    for k in 0..3 {
        // Measured bounds (see robot-model/README.md): frozen once <= 1% of the motor limit,
        // re-frozen every vision period <= 0.5%.
        assert!(err[k] <= 0.01 * limits[k], "J{}: {} Nm", k + 1, err[k]);
        assert!(err33[k] <= 0.005 * limits[k], "J{}: {} Nm", k + 1, err33[k]);
        assert!(err33[k] <= err[k]);
    }
}
