//! Composite-rigid-body algorithm for the joint-space mass matrix M(q).

use nalgebra::DMatrix;

use crate::data::{Data, body_placements, joint_force, joint_motion, to_link};
use crate::error::{Result, check_len};
use crate::model::{Coordinates, Model};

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
    check_len("q", n, q.len())?;
    to_link(model, coords, q, &mut data.ql);
    let w = &mut data.w;
    body_placements(model, w, &data.ql);
    for i in 0..n {
        w.ia[i] = model.inertias[i].to_articulated();
    }
    let m = &mut data.mass_matrix;
    for i in (0..n).rev() {
        // Composite inertia of the subtree of i is complete here (children have larger index).
        let mut f = w.ia[i].mul_motion(&joint_motion(model, i, 1.0));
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
            let up = w.ia[i].to_parent(&w.li_m_i[i]);
            w.ia[p].add_assign(&up);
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
