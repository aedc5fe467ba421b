//! Composite-rigid-body algorithm for the joint-space mass matrix M(q).

use nalgebra::DMatrix;

use crate::data::{Data, joint_force, joint_placements, to_link};
use crate::error::{Result, check_len};
use crate::model::{Coordinates, JointKind, Model};
use crate::spatial::RigidSum;

/// Mass matrix M(q), full symmetric. In motor coordinates `M_motor = N^-1 M_link N^-1 +
/// diag(J_rotor)`; in link coordinates the rigid links only. Writes and returns
/// `data.mass_matrix`.
pub fn crba<'d>(
    model: &Model,
    data: &'d mut Data,
    q: &[f64],
    coords: Coordinates,
) -> Result<&'d DMatrix<f64>> {
    let n = model.nv();
    data.check(model)?;
    check_len("q", n, q.len())?;
    to_link(model, coords, q, &mut data.ql);
    let w = &mut data.w;
    joint_placements(model, w, &data.ql);
    for i in 0..n {
        w.yc[i] = RigidSum::from(&model.inertias[i]);
    }
    let m = &mut data.mass_matrix;
    for i in (0..n).rev() {
        // Composite inertia of the subtree of i is complete here (children have larger index).
        let joint = &model.joints[i];
        let mut f = match joint.kind {
            JointKind::Revolute => w.yc[i].mul_rotation(&joint.axis),
            JointKind::Prismatic => w.yc[i].mul_translation(&joint.axis),
        };
        let mut mii = joint_force(model, i, &f);
        if coords == Coordinates::Motor {
            mii += model.armature_link[i];
        }
        m[(i, i)] = mii;
        let mut j = i;
        while let Some(p) = model.joints[j].parent {
            f = w.li_m_i[j].act_force(&f);
            j = p;
            let mij = joint_force(model, j, &f);
            m[(i, j)] = mij;
            m[(j, i)] = mij;
        }
        if let Some(p) = model.joints[i].parent {
            let yi = w.yc[i];
            w.yc[p].add_from_child(&yi, &w.li_m_i[i]);
        }
    }
    if coords == Coordinates::Motor {
        for r in 0..n {
            let nr = model.joints[r].drive.gear_ratio;
            for c in 0..n {
                m[(r, c)] /= nr * model.joints[c].drive.gear_ratio;
            }
        }
    }
    Ok(m)
}
