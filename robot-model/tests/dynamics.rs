//! Dynamics algorithms checked against each other and against closed forms.

mod common;

use common::*;
use nalgebra::{DMatrix, DVector};
use robot_model::*;

#[test]
fn aba_inverts_rnea_over_random_states() {
    for model in [m16(), planar()] {
        let n = model.nv();
        let mut data = Data::new(&model);
        let mut r = rng(1);
        let mut worst: f64 = 0.0;
        for _ in 0..200 {
            let q = rand_vec(&mut r, n, 3.0);
            let qd = rand_vec(&mut r, n, 2.0);
            let qdd = rand_vec(&mut r, n, 5.0);
            for coords in [Coordinates::Motor, Coordinates::Link] {
                let tau: Vec<f64> = rnea(&model, &mut data, &q, &qd, &qdd, coords)
                    .unwrap()
                    .iter()
                    .copied()
                    .collect();
                let back = aba(&model, &mut data, &q, &qd, &tau, coords).unwrap();
                for k in 0..n {
                    worst = worst.max((back[k] - qdd[k]).abs() / (1.0 + qdd[k].abs()));
                }
            }
        }
        assert!(worst < 1e-9, "{}: ABA(RNEA) error {worst:e}", model.name());
    }
}

#[test]
fn crba_matches_rnea_columns_and_is_spd() {
    let model = m16();
    let n = model.nv();
    let mut data = Data::new(&model);
    let mut r = rng(2);
    for _ in 0..50 {
        let q = rand_vec(&mut r, n, 3.0);
        let qd = rand_vec(&mut r, n, 1.0);
        for coords in [Coordinates::Motor, Coordinates::Link] {
            let m: DMatrix<f64> = crba(&model, &mut data, &q, coords).unwrap().clone();
            let h: DVector<f64> = nonlinear_effects(&model, &mut data, &q, &qd, coords)
                .unwrap()
                .clone();
            for j in 0..n {
                let mut e = vec![0.0; n];
                e[j] = 1.0;
                let t = rnea(&model, &mut data, &q, &qd, &e, coords).unwrap();
                let col = t - &h;
                let err = (col - m.column(j)).norm() / m.norm();
                assert!(err < 1e-12, "column {j} differs by {err:e}");
            }
            assert!((&m - m.transpose()).norm() <= 1e-14 * m.norm());
            let eig = m.clone().symmetric_eigenvalues();
            assert!(eig.min() > 0.0, "M not positive definite: {eig}");
        }
    }
}

#[test]
fn planar_m_c_g_equal_textbook_closed_form() {
    // Spong, Hutchinson, Vidyasagar, "Robot Modeling and Control", two-link planar arm. Gravity
    // is turned into the arm plane (-y) so that G is not trivially zero.
    let g0 = 9.81;
    let model = planar().with_gravity(nalgebra::Vector3::new(0.0, -g0, 0.0));
    let mut data = Data::new(&model);
    let (m1, m2, l1, lc1, lc2, i1, i2) = (2.0, 1.2, 0.3, 0.15, 0.15, 0.015, 0.009);
    let (jr1, jr2) = (0.002, 0.0005);
    let mut r = rng(3);
    for _ in 0..100 {
        let q = rand_vec(&mut r, 2, 3.0);
        let qd = rand_vec(&mut r, 2, 4.0);
        let (c2, s2) = (q[1].cos(), q[1].sin());
        let m11 = m1 * lc1 * lc1 + i1 + m2 * (l1 * l1 + lc2 * lc2 + 2.0 * l1 * lc2 * c2) + i2;
        let m12 = m2 * (lc2 * lc2 + l1 * lc2 * c2) + i2;
        let m22 = m2 * lc2 * lc2 + i2;
        let h = -m2 * l1 * lc2 * s2;
        let c_ref = nalgebra::Matrix2::new(h * qd[1], h * (qd[0] + qd[1]), -h * qd[0], 0.0);
        let g1 = (m1 * lc1 + m2 * l1) * g0 * q[0].cos() + m2 * lc2 * g0 * (q[0] + q[1]).cos();
        let g2 = m2 * lc2 * g0 * (q[0] + q[1]).cos();

        let m = crba(&model, &mut data, &q, Coordinates::Link)
            .unwrap()
            .clone();
        let m_ref = nalgebra::Matrix2::new(m11, m12, m12, m22);
        assert!((&m - m_ref).abs().max() < 1e-12, "M {m} vs {m_ref}");
        let mm = crba(&model, &mut data, &q, Coordinates::Motor)
            .unwrap()
            .clone();
        let mm_ref = m_ref + nalgebra::Matrix2::new(jr1, 0.0, 0.0, jr2);
        assert!((&mm - mm_ref).abs().max() < 1e-12);
        let c = coriolis_matrix(&model, &mut data, &q, &qd, Coordinates::Link).unwrap();
        assert!((c - c_ref).abs().max() < 1e-12, "C {c} vs {c_ref}");
        let g = gravity(&model, &mut data, &q, Coordinates::Link).unwrap();
        assert!((g[0] - g1).abs() < 1e-12 && (g[1] - g2).abs() < 1e-12);
    }
}

#[test]
fn mdot_minus_2c_is_skew_and_c_reproduces_rnea() {
    for model in [m16(), ur5()] {
        let n = model.nv();
        let mut data = Data::new(&model);
        let mut r = rng(4);
        let mut worst: f64 = 0.0;
        for _ in 0..20 {
            let q = rand_vec(&mut r, n, 3.0);
            let qd = rand_vec(&mut r, n, 2.0);
            for coords in [Coordinates::Link, Coordinates::Motor] {
                // Fourth-order central difference of M along qd; a large step because in motor
                // coordinates M is dominated by the constant rotor inertia (rounding).
                let h = 1e-3;
                let mut at = |s: f64| {
                    let qs: Vec<f64> = q.iter().zip(&qd).map(|(a, b)| a + s * h * b).collect();
                    crba(&model, &mut data, &qs, coords).unwrap().clone()
                };
                let mdot = ((at(1.0) - at(-1.0)) * 8.0 - (at(2.0) - at(-2.0))) / (12.0 * h);
                let c = coriolis_matrix(&model, &mut data, &q, &qd, coords)
                    .unwrap()
                    .clone();
                let nmat = &mdot - &c * 2.0;
                let skew_err = (&nmat + nmat.transpose()).norm() / (mdot.norm() + 2.0 * c.norm());
                worst = worst.max(skew_err);
                assert!(
                    skew_err < 1e-8,
                    "{}: Mdot - 2C not skew: {skew_err:e}",
                    model.name()
                );
                // C qd = nle - G
                let g = gravity(&model, &mut data, &q, coords).unwrap().clone();
                let nle = nonlinear_effects(&model, &mut data, &q, &qd, coords)
                    .unwrap()
                    .clone();
                let cqd = &c * DVector::from_column_slice(&qd);
                let err = (&cqd - (&nle - &g)).norm() / (cqd.norm() + g.norm()).max(1e-12);
                assert!(err < 1e-10, "C qd mismatch {err:e}");
            }
        }
        println!(
            "{}: worst |N + N^T| / (|Mdot| + 2|C|) = {worst:e}",
            model.name()
        );
    }
}

/// Classical RK4 on (q, qd) with ABA, tau = 0.
fn rk4_step(
    model: &Model,
    data: &mut Data,
    q: &mut [f64],
    qd: &mut [f64],
    dt: f64,
    coords: Coordinates,
) {
    let n = q.len();
    let zero = vec![0.0; n];
    let mut acc = |q: &[f64], qd: &[f64]| -> Vec<f64> {
        aba(model, data, q, qd, &zero, coords)
            .unwrap()
            .iter()
            .copied()
            .collect()
    };
    let k1v = qd.to_vec();
    let k1a = acc(q, qd);
    let q2: Vec<f64> = (0..n).map(|i| q[i] + 0.5 * dt * k1v[i]).collect();
    let v2: Vec<f64> = (0..n).map(|i| qd[i] + 0.5 * dt * k1a[i]).collect();
    let k2a = acc(&q2, &v2);
    let q3: Vec<f64> = (0..n).map(|i| q[i] + 0.5 * dt * v2[i]).collect();
    let v3: Vec<f64> = (0..n).map(|i| qd[i] + 0.5 * dt * k2a[i]).collect();
    let k3a = acc(&q3, &v3);
    let q4: Vec<f64> = (0..n).map(|i| q[i] + dt * v3[i]).collect();
    let v4: Vec<f64> = (0..n).map(|i| qd[i] + dt * k3a[i]).collect();
    let k4a = acc(&q4, &v4);
    for i in 0..n {
        q[i] += dt / 6.0 * (k1v[i] + 2.0 * v2[i] + 2.0 * v3[i] + v4[i]);
        qd[i] += dt / 6.0 * (k1a[i] + 2.0 * k2a[i] + 2.0 * k3a[i] + k4a[i]);
    }
}

#[test]
fn free_motion_conserves_energy_over_10_s() {
    // m16ib20 swinging under gravity from rest plus a push (link side, no rotors) and with
    // rotors (motor side); the planar arm spinning freely.
    let cases = [
        (
            m16(),
            vec![0.3, 0.4, 0.2, 0.5, 0.8, 0.1],
            vec![0.5, -0.3, 0.4, 1.0, -1.0, 2.0],
            Coordinates::Link,
        ),
        (
            m16(),
            [0.3, 0.4, 0.2, 0.5, 0.8, 0.1]
                .iter()
                .zip([200.0, 320.0, 160.0, 60.0, 60.0, 50.0])
                .map(|(a, n)| a * n)
                .collect(),
            vec![50.0, -40.0, 30.0, 40.0, -40.0, 60.0],
            Coordinates::Motor,
        ),
        (
            planar(),
            vec![0.3, -1.0],
            vec![3.0, -5.0],
            Coordinates::Link,
        ),
    ];
    for (model, mut q, mut qd, coords) in cases {
        let mut data = Data::new(&model);
        let energy = |data: &mut Data, q: &[f64], qd: &[f64]| {
            kinetic_energy(&model, data, q, qd, coords).unwrap()
                + potential_energy(&model, data, q, coords).unwrap()
        };
        let e0 = energy(&mut data, &q, &qd);
        let ke0 = kinetic_energy(&model, &mut data, &q, &qd, coords).unwrap();
        // Kinetic energy agrees with qd^T M qd / 2.
        let m = crba(&model, &mut data, &q, coords).unwrap().clone();
        let v = DVector::from_column_slice(&qd);
        assert!((0.5 * v.dot(&(&m * &v)) - ke0).abs() < 1e-12 * ke0.max(1.0));
        let dt: f64 = 1e-3;
        let mut worst: f64 = 0.0;
        let scale = ke0.max(e0.abs());
        let steps = (10.0 / dt).round() as usize;
        for step in 1..=steps {
            rk4_step(&model, &mut data, &mut q, &mut qd, dt, coords);
            if step % 10 == 0 {
                worst = worst.max((energy(&mut data, &q, &qd) - e0).abs() / scale);
            }
        }
        println!(
            "{} {coords:?}: relative energy drift {worst:e}",
            model.name()
        );
        assert!(
            worst < 1e-6,
            "{} {coords:?}: energy drift {worst:e}",
            model.name()
        );
    }
}

#[test]
fn locked_model_matches_full_model_when_locked_joints_rest() {
    let model = m16();
    let mut full = Data::new(&model);
    let mut r = rng(5);
    for _ in 0..20 {
        let q = rand_vec(&mut r, 6, 2.0);
        let mut qd = rand_vec(&mut r, 6, 1.0);
        let mut qdd = rand_vec(&mut r, 6, 3.0);
        for k in 3..6 {
            qd[k] = 0.0;
            qdd[k] = 0.0;
        }
        let tau = rnea(&model, &mut full, &q, &qd, &qdd, Coordinates::Motor)
            .unwrap()
            .clone();
        // Built once elsewhere and refrozen here must equal built here.
        let mut arm = SimplifiedArm::new(&model, &[0.1, -0.2, 0.3], Coordinates::Motor).unwrap();
        arm.refreeze(&model, &q[3..], Coordinates::Motor).unwrap();
        let t3 = arm
            .torque(
                &[q[0], q[1], q[2]],
                &[qd[0], qd[1], qd[2]],
                &[qdd[0], qdd[1], qdd[2]],
                Coordinates::Motor,
            )
            .unwrap();
        for k in 0..3 {
            assert!(
                (t3[k] - tau[k]).abs() < 1e-9 * (1.0 + tau[k].abs()),
                "joint {k}: {} vs {}",
                t3[k],
                tau[k]
            );
        }
        let d = arm
            .compute(
                &[q[0], q[1], q[2]],
                &[qd[0], qd[1], qd[2]],
                Coordinates::Motor,
            )
            .unwrap();
        assert!(d.m.symmetric_eigenvalues().min() > 0.0);
    }
}
