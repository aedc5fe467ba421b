//! Kinetic and potential energy, for conservation checks and plant bookkeeping.

use crate::data::{Data, body_placements, joint_motion, joint_placements, to_link};
use crate::error::{Result, check_len};
use crate::model::{Coordinates, Model};

/// Kinetic energy `qd^T M qd / 2`; in motor coordinates it includes the rotors.
pub fn kinetic_energy(
    model: &Model,
    data: &mut Data,
    q: &[f64],
    qd: &[f64],
    coords: Coordinates,
) -> Result<f64> {
    data.check(model)?;
    check_len("q", model.nv(), q.len())?;
    check_len("qd", model.nv(), qd.len())?;
    to_link(model, coords, q, &mut data.ql);
    to_link(model, coords, qd, &mut data.qdl);
    let w = &mut data.w;
    joint_placements(model, w, &data.ql);
    let mut e = 0.0;
    for i in 0..model.nv() {
        let vj = joint_motion(model, i, data.qdl[i]);
        let v = match model.joints[i].parent {
            Some(p) => w.li_m_i[i].act_inv_motion(&w.v[p]).add(&vj),
            None => vj,
        };
        w.v[i] = v;
        e += 0.5 * model.inertias[i].mul_motion(&v).dot(&v);
        if coords == Coordinates::Motor {
            e += 0.5 * model.armature_link[i] * data.qdl[i] * data.qdl[i];
        }
    }
    Ok(e)
}

/// Potential energy in the model's gravity field, zero at the root origin.
pub fn potential_energy(
    model: &Model,
    data: &mut Data,
    q: &[f64],
    coords: Coordinates,
) -> Result<f64> {
    data.check(model)?;
    check_len("q", model.nv(), q.len())?;
    to_link(model, coords, q, &mut data.ql);
    body_placements(model, &mut data.w, &data.ql);
    let mut e = 0.0;
    for i in 0..model.nv() {
        let c = data.w.o_m_i[i].transform_point(&model.inertias[i].com);
        e -= model.inertias[i].mass * model.gravity.dot(&c);
    }
    Ok(e)
}
