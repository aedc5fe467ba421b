//! Recursive Newton-Euler inverse dynamics (eq 7's computed torque) and the pieces built on it:
//! gravity G(q), nonlinear effects C(q,qd)qd + G(q), and the Coriolis matrix C(q, qd).

use nalgebra::{DMatrix, DVector, Vector3};

use crate::data::{Data, Work, joint_force, joint_motion, joint_placements, to_link};
use crate::error::{Result, check_len};
use crate::model::{Coordinates, Model};
use crate::spatial::Motion;

/// Link-side RNEA passes on already computed placements. `armature` adds the reflected rotor
/// inertia `N^2 J_rotor qdd`.
pub(crate) fn rnea_passes(
    model: &Model,
    w: &mut Work,
    qd: &[f64],
    qdd: &[f64],
    gravity: Vector3<f64>,
    armature: bool,
    tau: &mut [f64],
) {
    let a0 = Motion {
        w: Vector3::zeros(),
        v: -gravity,
    };
    let n = model.nv();
    for i in 0..n {
        let vj = joint_motion(model, i, qd[i]);
        let aj = joint_motion(model, i, qdd[i]);
        let x = &w.li_m_i[i];
        let (v, a) = match model.joints[i].parent {
            Some(p) => (
                x.act_inv_motion(&w.v[p]).add(&vj),
                x.act_inv_motion(&w.a[p]),
            ),
            None => (vj, x.act_inv_motion(&a0)),
        };
        let a = a.add(&aj).add(&v.cross_motion(&vj));
        let inertia = &model.inertias[i];
        let h = inertia.mul_motion(&v);
        let f = inertia.mul_motion(&a);
        let vxh = v.cross_force(&h);
        w.f[i] = crate::spatial::Force {
            n: f.n + vxh.n,
            f: f.f + vxh.f,
        };
        w.v[i] = v;
        w.a[i] = a;
    }
    for i in (0..n).rev() {
        let mut t = joint_force(model, i, &w.f[i]);
        if armature {
            t += model.armature_link[i] * qdd[i];
        }
        tau[i] = t;
        if let Some(p) = model.joints[i].parent {
            let fp = w.li_m_i[i].act_force(&w.f[i]);
            w.f[p].n += fp.n;
            w.f[p].f += fp.f;
        }
    }
}

fn finish_tau(model: &Model, coords: Coordinates, taul: &[f64], out: &mut DVector<f64>) {
    for (i, (o, t)) in out.iter_mut().zip(taul).enumerate() {
        *o = match coords {
            Coordinates::Link => *t,
            Coordinates::Motor => t / model.joints[i].drive.gear_ratio,
        };
    }
}

/// Inverse dynamics `tau = M(q) qdd + C(q, qd) qd + G(q)` (no friction; see
/// [`Model::friction`]). Writes and returns `data.tau`.
pub fn rnea<'d>(
    model: &Model,
    data: &'d mut Data,
    q: &[f64],
    qd: &[f64],
    qdd: &[f64],
    coords: Coordinates,
) -> Result<&'d DVector<f64>> {
    data.check(model)?;
    check_len("q", model.nv(), q.len())?;
    check_len("qd", model.nv(), qd.len())?;
    check_len("qdd", model.nv(), qdd.len())?;
    to_link(model, coords, q, &mut data.ql);
    to_link(model, coords, qd, &mut data.qdl);
    to_link(model, coords, qdd, &mut data.qddl);
    joint_placements(model, &mut data.w, &data.ql);
    rnea_passes(
        model,
        &mut data.w,
        &data.qdl,
        &data.qddl,
        model.gravity,
        coords == Coordinates::Motor,
        &mut data.taul,
    );
    finish_tau(model, coords, &data.taul, &mut data.tau);
    Ok(&data.tau)
}

/// `C(q, qd) qd + G(q)`: RNEA with qdd = 0. Writes and returns `data.tau`.
pub fn nonlinear_effects<'d>(
    model: &Model,
    data: &'d mut Data,
    q: &[f64],
    qd: &[f64],
    coords: Coordinates,
) -> Result<&'d DVector<f64>> {
    data.check(model)?;
    check_len("q", model.nv(), q.len())?;
    check_len("qd", model.nv(), qd.len())?;
    to_link(model, coords, q, &mut data.ql);
    to_link(model, coords, qd, &mut data.qdl);
    joint_placements(model, &mut data.w, &data.ql);
    rnea_passes(
        model,
        &mut data.w,
        &data.qdl,
        &data.zeros,
        model.gravity,
        false,
        &mut data.taul,
    );
    finish_tau(model, coords, &data.taul, &mut data.tau);
    Ok(&data.tau)
}

/// Gravity torque G(q). Writes and returns `data.g`.
pub fn gravity<'d>(
    model: &Model,
    data: &'d mut Data,
    q: &[f64],
    coords: Coordinates,
) -> Result<&'d DVector<f64>> {
    data.check(model)?;
    check_len("q", model.nv(), q.len())?;
    to_link(model, coords, q, &mut data.ql);
    joint_placements(model, &mut data.w, &data.ql);
    rnea_passes(
        model,
        &mut data.w,
        &data.zeros,
        &data.zeros,
        model.gravity,
        false,
        &mut data.taul,
    );
    finish_tau(model, coords, &data.taul, &mut data.g);
    Ok(&data.g)
}

/// The Coriolis/centrifugal matrix C(q, qd) built from Christoffel symbols of the first kind,
/// so that `Mdot - 2C` is skew-symmetric (needed by eq 11-12, and by passivity arguments).
///
/// How: `Q(x) = C(q, x) x` is the velocity-quadratic part of RNEA, a quadratic form with the
/// symmetric bilinear form `B(x, y)_k = sum_ij Gamma_kij x_i y_j`. Column j of the Christoffel
/// C is `B(qd, e_j)`, and polarisation gives `B(x, y) = (Q(x + y) - Q(x - y)) / 4`. That is
/// 2n velocity-only RNEA passes, exact up to rounding. Writes and returns `data.coriolis`.
pub fn coriolis_matrix<'d>(
    model: &Model,
    data: &'d mut Data,
    q: &[f64],
    qd: &[f64],
    coords: Coordinates,
) -> Result<&'d DMatrix<f64>> {
    let n = model.nv();
    data.check(model)?;
    check_len("q", n, q.len())?;
    check_len("qd", n, qd.len())?;
    to_link(model, coords, q, &mut data.ql);
    to_link(model, coords, qd, &mut data.qdl);
    joint_placements(model, &mut data.w, &data.ql);
    let scale = data.qdl.iter().fold(0.0f64, |m, x| m.max(x.abs())).max(1.0);
    for j in 0..n {
        data.tmp_a.copy_from_slice(&data.qdl);
        data.tmp_a[j] += scale;
        rnea_passes(
            model,
            &mut data.w,
            &data.tmp_a,
            &data.zeros,
            Vector3::zeros(),
            false,
            &mut data.tmp_b,
        );
        data.tmp_a[j] -= 2.0 * scale;
        rnea_passes(
            model,
            &mut data.w,
            &data.tmp_a,
            &data.zeros,
            Vector3::zeros(),
            false,
            &mut data.tmp_c,
        );
        for k in 0..n {
            let mut c = (data.tmp_b[k] - data.tmp_c[k]) / (4.0 * scale);
            if coords == Coordinates::Motor {
                c /= model.joints[k].drive.gear_ratio * model.joints[j].drive.gear_ratio;
            }
            data.coriolis[(k, j)] = c;
        }
    }
    Ok(&data.coriolis)
}
