//! Forward kinematics, frame Jacobians and the drift term Jdot*qd.
//!
//! Jacobians and drifts are 6-vectors/6xn with the LINEAR part first, as the paper's eq 8
//! (`[p_dot; r_dot] = J qd`): rows 0-2 the velocity of the frame origin, rows 3-5 the angular
//! velocity.

use nalgebra::{Matrix6xX, Vector3, Vector6};

use crate::data::{Data, body_placements, joint_motion, to_link};
use crate::error::{Result, check_len};
use crate::model::{Coordinates, FrameId, JointKind, Model};
use crate::spatial::Motion;

/// Axes in which a frame Jacobian or drift is expressed. Both are taken at the frame origin.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ReferenceFrame {
    /// Root (world) axes (Pinocchio's LOCAL_WORLD_ALIGNED).
    World,
    /// The frame's own axes (Pinocchio's LOCAL).
    Local,
}

fn check_frame(model: &Model, f: FrameId) -> Result<()> {
    if f.0 < model.frames.len() {
        Ok(())
    } else {
        Err(crate::Error::UnknownFrame(format!("#{}", f.0)))
    }
}

/// Computes the root placement of every body and every frame; read them with
/// [`Data::frame_placement`] and [`Data::body_placement`].
pub fn forward_kinematics(
    model: &Model,
    data: &mut Data,
    q: &[f64],
    coords: Coordinates,
) -> Result<()> {
    data.check(model)?;
    check_len("q", model.nv(), q.len())?;
    to_link(model, coords, q, &mut data.ql);
    body_placements(model, &mut data.w, &data.ql);
    for (k, fr) in model.frames.iter().enumerate() {
        data.o_m_f[k] = match fr.body {
            Some(b) => data.w.o_m_i[b].compose(&fr.placement),
            None => fr.placement,
        };
    }
    Ok(())
}

/// Geometric Jacobian of frame `frame` at `q` into `out` (6 x nv, linear rows first).
/// In motor coordinates each column is divided by the gear ratio (`J_motor = J_link N^-1`).
/// Also refreshes the body placements (not the frame placements) in `data`.
#[allow(clippy::too_many_arguments)]
pub fn frame_jacobian(
    model: &Model,
    data: &mut Data,
    q: &[f64],
    frame: FrameId,
    reference: ReferenceFrame,
    coords: Coordinates,
    out: &mut Matrix6xX<f64>,
) -> Result<()> {
    data.check(model)?;
    check_len("q", model.nv(), q.len())?;
    check_len("jacobian columns", model.nv(), out.ncols())?;
    check_frame(model, frame)?;
    to_link(model, coords, q, &mut data.ql);
    body_placements(model, &mut data.w, &data.ql);
    let fr = &model.frames[frame.0];
    let o_m_f = match fr.body {
        Some(b) => data.w.o_m_i[b].compose(&fr.placement),
        None => fr.placement,
    };
    out.fill(0.0);
    let mut b = fr.body;
    while let Some(j) = b {
        let joint = &model.joints[j];
        let o_m_j = &data.w.o_m_i[j];
        let axis = o_m_j.rot * joint.axis;
        let (mut lin, mut ang) = match joint.kind {
            JointKind::Revolute => (axis.cross(&(o_m_f.trans - o_m_j.trans)), axis),
            JointKind::Prismatic => (axis, Vector3::zeros()),
        };
        if reference == ReferenceFrame::Local {
            lin = o_m_f.rot.tr_mul(&lin);
            ang = o_m_f.rot.tr_mul(&ang);
        }
        let s = match coords {
            Coordinates::Link => 1.0,
            Coordinates::Motor => 1.0 / joint.drive.gear_ratio,
        };
        let mut col = out.column_mut(j);
        col.fixed_rows_mut::<3>(0).copy_from(&(lin * s));
        col.fixed_rows_mut::<3>(3).copy_from(&(ang * s));
        b = joint.parent;
    }
    Ok(())
}

/// Classical acceleration of the frame origin and angular acceleration when qdd = 0
/// (linear first). In world axes this is `Jdot * qd` for the World Jacobian, the term the
/// controller needs to turn a desired task acceleration into qdd; in local axes it is the same
/// vector expressed in the frame's axes. Independent of the coordinates' scaling since
/// `J_motor qd_motor = J_link qd_link`.
pub fn frame_jdot_qd(
    model: &Model,
    data: &mut Data,
    q: &[f64],
    qd: &[f64],
    frame: FrameId,
    reference: ReferenceFrame,
    coords: Coordinates,
) -> Result<Vector6<f64>> {
    data.check(model)?;
    check_len("q", model.nv(), q.len())?;
    check_len("qd", model.nv(), qd.len())?;
    check_frame(model, frame)?;
    to_link(model, coords, q, &mut data.ql);
    to_link(model, coords, qd, &mut data.qdl);
    let w = &mut data.w;
    body_placements(model, w, &data.ql);
    for i in 0..model.nv() {
        let vj = joint_motion(model, i, data.qdl[i]);
        let (v, a) = match model.joints[i].parent {
            Some(p) => (
                w.li_m_i[i].act_inv_motion(&w.v[p]).add(&vj),
                w.li_m_i[i].act_inv_motion(&w.a[p]),
            ),
            None => (vj, Motion::zero()),
        };
        w.a[i] = a.add(&v.cross_motion(&vj));
        w.v[i] = v;
    }
    let fr = &model.frames[frame.0];
    let Some(b) = fr.body else {
        return Ok(Vector6::zeros());
    };
    let v_f = fr.placement.act_inv_motion(&w.v[b]);
    let a_f = fr.placement.act_inv_motion(&w.a[b]);
    let mut lin = a_f.v + v_f.w.cross(&v_f.v);
    let mut ang = a_f.w;
    if reference == ReferenceFrame::World {
        let rot = w.o_m_i[b].rot * fr.placement.rot;
        lin = rot * lin;
        ang = rot * ang;
    }
    Ok(Vector6::new(lin.x, lin.y, lin.z, ang.x, ang.y, ang.z))
}
