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
