//! Articulated-body algorithm: forward dynamics qdd = M^-1 (tau - C qd - G) in O(n).

use nalgebra::{DVector, Vector3};

use crate::data::{Data, joint_force, joint_motion, joint_placements, to_link};
use crate::error::{Result, check_len};
use crate::model::{Coordinates, Model};
use crate::spatial::{Force, Motion};

/// Forward dynamics for joint torques `tau` (no friction: subtract [`Model::friction`] from tau
/// first if wanted). In motor coordinates the rotor inertia is included, in link coordinates it
/// is not. Writes and returns `data.qdd`.
pub fn aba<'d>(
    model: &Model,
    data: &'d mut Data,
    q: &[f64],
    qd: &[f64],
    tau: &[f64],
    coords: Coordinates,
) -> Result<&'d DVector<f64>> {
    let n = model.nv();
    data.check(model)?;
    check_len("q", n, q.len())?;
    check_len("qd", n, qd.len())?;
    check_len("tau", n, tau.len())?;
    to_link(model, coords, q, &mut data.ql);
    to_link(model, coords, qd, &mut data.qdl);
    // tau_link = N tau_motor
    for (i, (d, t)) in data.taul.iter_mut().zip(tau).enumerate() {
        *d = match coords {
            Coordinates::Link => *t,
            Coordinates::Motor => t * model.joints[i].drive.gear_ratio,
        };
    }
    let w = &mut data.w;
    joint_placements(model, w, &data.ql);
    for i in 0..n {
        let vj = joint_motion(model, i, data.qdl[i]);
        let v = match model.joints[i].parent {
            Some(p) => w.li_m_i[i].act_inv_motion(&w.v[p]).add(&vj),
            None => vj,
        };
        w.bias[i] = v.cross_motion(&vj);
        let inertia = &model.inertias[i];
        w.ia[i] = inertia.to_articulated();
        w.pa[i] = v.cross_force(&inertia.mul_motion(&v));
        w.v[i] = v;
    }
    for i in (0..n).rev() {
        let s = joint_motion(model, i, 1.0);
        let u = w.ia[i].mul_motion(&s);
        let mut d = joint_force(model, i, &u);
        if coords == Coordinates::Motor {
            d += model.armature_link[i];
        }
        let d_inv = 1.0 / d;
        let uu = data.taul[i] - joint_force(model, i, &w.pa[i]);
        w.u[i] = u;
        w.d_inv[i] = d_inv;
        w.uu[i] = uu;
        if let Some(p) = model.joints[i].parent {
            let mut ia = w.ia[i];
            ia.sub_rank1(&u, d_inv);
            let ic = ia.mul_motion(&w.bias[i]);
            let k = uu * d_inv;
            let pa = Force {
                n: w.pa[i].n + ic.n + u.n * k,
                f: w.pa[i].f + ic.f + u.f * k,
            };
            let x = w.li_m_i[i];
            let up = ia.to_parent(&x);
            w.ia[p].add_assign(&up);
            let pp = x.act_force(&pa);
            w.pa[p].n += pp.n;
            w.pa[p].f += pp.f;
        }
    }
    let a0 = Motion {
        w: Vector3::zeros(),
        v: -model.gravity,
    };
    for i in 0..n {
        let x = &w.li_m_i[i];
        let a = match model.joints[i].parent {
            Some(p) => x.act_inv_motion(&w.a[p]),
            None => x.act_inv_motion(&a0),
        }
        .add(&w.bias[i]);
        let qdd = (w.uu[i] - w.u[i].dot(&a)) * w.d_inv[i];
        w.a[i] = a.add(&joint_motion(model, i, qdd));
        data.qdd[i] = match coords {
            Coordinates::Link => qdd,
            Coordinates::Motor => qdd * model.joints[i].drive.gear_ratio,
        };
    }
    Ok(&data.qdd)
}
