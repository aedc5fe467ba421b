//! Preallocated workspace for all algorithms: build once with [`Data::new`], reuse every cycle.

use nalgebra::{DMatrix, DVector, Matrix3};

use crate::model::{AxisKind, Coordinates, JointKind, Model};
use crate::spatial::{ArtInertia, Force, Motion, RigidSum, Se3};

/// Per-body scratch of the recursive algorithms.
#[derive(Clone, Debug)]
pub(crate) struct Work {
    /// Placement of body i in its parent body (or root).
    pub li_m_i: Vec<Se3>,
    /// Placement of body i in the root frame.
    pub o_m_i: Vec<Se3>,
    pub v: Vec<Motion>,
    pub a: Vec<Motion>,
    pub f: Vec<Force>,
    pub bias: Vec<Motion>,
    pub ia: Vec<ArtInertia>,
    pub yc: Vec<RigidSum>,
    pub pa: Vec<Force>,
    pub u: Vec<Force>,
    pub d_inv: Vec<f64>,
    pub uu: Vec<f64>,
}

/// Mutable workspace and outputs. All vectors are sized at construction; algorithm calls never
/// allocate.
#[derive(Clone, Debug)]
pub struct Data {
    pub(crate) w: Work,
    /// Link-side copies of the inputs.
    pub(crate) ql: Vec<f64>,
    pub(crate) qdl: Vec<f64>,
    pub(crate) qddl: Vec<f64>,
    pub(crate) taul: Vec<f64>,
    pub(crate) tmp_a: Vec<f64>,
    pub(crate) tmp_b: Vec<f64>,
    pub(crate) tmp_c: Vec<f64>,
    pub(crate) zeros: Vec<f64>,
    /// Frame placements in the root frame, valid after [`crate::forward_kinematics`].
    pub(crate) o_m_f: Vec<Se3>,
    /// Output of [`crate::rnea`] and [`crate::nonlinear_effects`].
    pub tau: DVector<f64>,
    /// Output of [`crate::gravity`]: G(q).
    pub g: DVector<f64>,
    /// Output of [`crate::crba`]: M(q), full symmetric.
    pub mass_matrix: DMatrix<f64>,
    /// Output of [`crate::coriolis_matrix`]: C(q, qd) with Mdot - 2C skew-symmetric.
    pub coriolis: DMatrix<f64>,
    /// Output of [`crate::aba`]: qdd.
    pub qdd: DVector<f64>,
}

impl Data {
    /// Allocates everything the algorithms need for `model`.
    pub fn new(model: &Model) -> Self {
        let n = model.nv();
        let nf = model.frames.len();
        Self {
            w: Work {
                li_m_i: vec![Se3::identity(); n],
                o_m_i: vec![Se3::identity(); n],
                v: vec![Motion::zero(); n],
                a: vec![Motion::zero(); n],
                f: vec![Force::zero(); n],
                bias: vec![Motion::zero(); n],
                ia: vec![ArtInertia::default(); n],
                yc: vec![RigidSum::default(); n],
                pa: vec![Force::zero(); n],
                u: vec![Force::zero(); n],
                d_inv: vec![0.0; n],
                uu: vec![0.0; n],
            },
            ql: vec![0.0; n],
            qdl: vec![0.0; n],
            qddl: vec![0.0; n],
            taul: vec![0.0; n],
            tmp_a: vec![0.0; n],
            tmp_b: vec![0.0; n],
            tmp_c: vec![0.0; n],
            zeros: vec![0.0; n],
            o_m_f: vec![Se3::identity(); nf],
            tau: DVector::zeros(n),
            g: DVector::zeros(n),
            mass_matrix: DMatrix::zeros(n, n),
            coriolis: DMatrix::zeros(n, n),
            qdd: DVector::zeros(n),
        }
    }

    /// Refuses a workspace built for another model (which would index out of bounds).
    #[inline]
    pub(crate) fn check(&self, model: &Model) -> crate::Result<()> {
        crate::error::check_len(
            "Data (built for another model?) joints",
            model.nv(),
            self.ql.len(),
        )?;
        crate::error::check_len(
            "Data (built for another model?) frames",
            model.frames.len(),
            self.o_m_f.len(),
        )
    }

    /// Placement of frame `f` in the root frame, as of the last [`crate::forward_kinematics`].
    /// `f` must come from the model this workspace was built for.
    pub fn frame_placement(&self, f: crate::FrameId) -> &Se3 {
        &self.o_m_f[f.0]
    }

    /// Placement of body `i` (the child link of joint i) in the root frame, as of the last
    /// [`crate::forward_kinematics`], [`crate::frame_jacobian`], [`crate::frame_jdot_qd`] or
    /// [`crate::potential_energy`] call (the dynamics calls skip it).
    pub fn body_placement(&self, i: usize) -> &Se3 {
        &self.w.o_m_i[i]
    }
}

/// Copies `src` into `dst` converting to link side when `coords` is motor.
#[inline]
pub(crate) fn to_link(model: &Model, coords: Coordinates, src: &[f64], dst: &mut [f64]) {
    match coords {
        Coordinates::Link => dst.copy_from_slice(src),
        Coordinates::Motor => {
            for ((d, s), j) in dst.iter_mut().zip(src).zip(&model.joints) {
                *d = s / j.drive.gear_ratio;
            }
        }
    }
}

/// Motion subspace S of joint `i` (in its body frame), times `x`.
#[inline]
pub(crate) fn joint_motion(model: &Model, i: usize, x: f64) -> Motion {
    let j = &model.joints[i];
    match j.kind {
        JointKind::Revolute => Motion {
            w: j.axis * x,
            v: nalgebra::Vector3::zeros(),
        },
        JointKind::Prismatic => Motion {
            w: nalgebra::Vector3::zeros(),
            v: j.axis * x,
        },
    }
}

/// `S^T f` for joint `i`.
#[inline]
pub(crate) fn joint_force(model: &Model, i: usize, f: &Force) -> f64 {
    let j = &model.joints[i];
    match j.kind {
        JointKind::Revolute => j.axis.dot(&f.n),
        JointKind::Prismatic => j.axis.dot(&f.f),
    }
}

/// Rotation of joint `i` by `q` about its axis (no origin rotation).
#[inline]
fn joint_rotation(model: &Model, i: usize, q: f64) -> Matrix3<f64> {
    let fast = &model.fast[i];
    let t = match fast.axis {
        AxisKind::X(s) | AxisKind::Y(s) | AxisKind::Z(s) => s * q,
        AxisKind::General => q,
    };
    let (s, c) = t.sin_cos();
    match fast.axis {
        AxisKind::X(_) => Matrix3::new(1.0, 0.0, 0.0, 0.0, c, -s, 0.0, s, c),
        AxisKind::Y(_) => Matrix3::new(c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c),
        AxisKind::Z(_) => Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0),
        AxisKind::General => Se3::rotation(&model.joints[i].axis, q),
    }
}

/// Placement of body `i` in its parent for link-side `q`.
#[inline]
pub(crate) fn joint_placement(model: &Model, i: usize, q: f64) -> Se3 {
    let j = &model.joints[i];
    match j.kind {
        JointKind::Revolute => {
            let r = joint_rotation(model, i, q);
            Se3 {
                rot: if model.fast[i].origin_rot_identity {
                    r
                } else {
                    j.origin.rot * r
                },
                trans: j.origin.trans,
            }
        }
        JointKind::Prismatic => Se3 {
            rot: j.origin.rot,
            trans: j.origin.trans + j.origin.rot * (j.axis * q),
        },
    }
}

/// Joint placements `li_m_i` only (what the dynamics recursions need).
pub(crate) fn joint_placements(model: &Model, w: &mut Work, q: &[f64]) {
    for (i, (m, &qi)) in w.li_m_i.iter_mut().zip(q).enumerate() {
        *m = joint_placement(model, i, qi);
    }
}

/// Joint placements `li_m_i` and root placements `o_m_i` for link-side `q`.
pub(crate) fn body_placements(model: &Model, w: &mut Work, q: &[f64]) {
    for (i, j) in model.joints.iter().enumerate() {
        let local = joint_placement(model, i, q[i]);
        w.li_m_i[i] = local;
        w.o_m_i[i] = match j.parent {
            Some(p) => w.o_m_i[p].compose(&local),
            None => local,
        };
    }
}
