//! Reduced models with some joints locked, as Pinocchio's `buildReducedModel`. This is how the
//! paper's simplified J1-J3 model (section III.B) is made: J4-J6 frozen at fixed angles, their
//! links lumped into link 3, leaving a 3-DOF model whose M, C, G are cheap.

use nalgebra::{Matrix3, Vector3};

use crate::data::Data;
use crate::error::{Error, Result, check_len};
use crate::model::{Coordinates, Frame, Joint, Model};
use crate::spatial::{Inertia, Se3};

impl Model {
    /// A new model with the joints `locked` (indices into q) held at `q_locked` (same length,
    /// in `coords`). Their bodies and frames are merged into the nearest moving ancestor (or the
    /// root); the rotor inertia of a locked joint is dropped since its rotor no longer turns.
    pub fn lock_joints(
        &self,
        locked: &[usize],
        q_locked: &[f64],
        coords: Coordinates,
    ) -> Result<Model> {
        check_len("q_locked", locked.len(), q_locked.len())?;
        let n = self.nv();
        let mut lock_q: Vec<Option<f64>> = vec![None; n];
        for (&i, &q) in locked.iter().zip(q_locked) {
            if i >= n {
                return Err(Error::Structure(format!(
                    "cannot lock joint index {i}: model has {n} joints"
                )));
            }
            if !q.is_finite() {
                return Err(Error::Structure(format!(
                    "lock value for joint {i} is not finite"
                )));
            }
            let ql = match coords {
                Coordinates::Link => q,
                Coordinates::Motor => q / self.joints[i].drive.gear_ratio,
            };
            lock_q[i] = Some(ql);
        }
        // For every old body: (new body, placement of the old body frame in the new body frame).
        let mut eff: Vec<(Option<usize>, Se3)> = Vec::with_capacity(n);
        let mut joints: Vec<Joint> = Vec::new();
        let mut armature = Vec::new();
        for (i, j) in self.joints.iter().enumerate() {
            let (pb, pp) = match j.parent {
                Some(p) => eff[p],
                None => (None, Se3::identity()),
            };
            match lock_q[i] {
                Some(q) => {
                    let local = crate::data::joint_placement(self, i, q);
                    eff.push((pb, pp.compose(&local)));
                }
                None => {
                    let mut nj = j.clone();
                    nj.parent = pb;
                    nj.origin = pp.compose(&j.origin);
                    eff.push((Some(joints.len()), Se3::identity()));
                    joints.push(nj);
                    armature.push(self.armature_link[i]);
                }
            }
        }
        let mut inertias = vec![Inertia::zero(); joints.len()];
        for (i, inertia) in self.inertias.iter().enumerate() {
            if let (Some(b), p) = eff[i] {
                inertias[b] = inertias[b].add(&p.act_inertia(inertia));
            }
        }
        let frames = self
            .frames
            .iter()
            .map(|f| match f.body {
                Some(b) => Frame {
                    name: f.name.clone(),
                    body: eff[b].0,
                    placement: eff[b].1.compose(&f.placement),
                },
                None => f.clone(),
            })
            .collect();
        let fast = crate::model::fast_joints(&joints);
        Ok(Model {
            name: format!("{} (reduced)", self.name),
            root_link: self.root_link.clone(),
            joints,
            inertias,
            frames,
            gravity: self.gravity,
            fast,
            armature_link: armature,
            source_name: self.source_name.clone(),
        })
    }
}

/// The paper's simplified Lagrangian model for J1-J3 (section III.B, Fig 11): the first three
/// joints of a 6-DOF arm with J4-J6 frozen, giving 3x3 M, C and the 3-vector G for the QP
/// constraints of eq 11-12. Holds its own reduced model and workspace; `compute` does not
/// allocate.
#[derive(Clone, Debug)]
pub struct SimplifiedArm {
    model: Model,
    data: Data,
    /// Scratch for [`SimplifiedArm::refreeze`]: per full-model body, its reduced body and placement.
    eff: Vec<(Option<usize>, Se3)>,
}

/// M, C, G of the simplified model, fixed size.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ArmDynamics {
    /// Mass matrix M (3x3).
    pub m: Matrix3<f64>,
    /// Coriolis matrix C(q, qd) (3x3, Christoffel form).
    pub c: Matrix3<f64>,
    /// Gravity G(q).
    pub g: Vector3<f64>,
}

impl SimplifiedArm {
    /// Freezes joints 3.. of `model` (J4-J6 for a 6-DOF arm) at `q_frozen` (in `coords`).
    pub fn new(model: &Model, q_frozen: &[f64], coords: Coordinates) -> Result<Self> {
        let n = model.nv();
        if n < 4 {
            return Err(Error::Structure(format!(
                "simplified arm needs more than 3 joints, model has {n}"
            )));
        }
        let locked: Vec<usize> = (3..n).collect();
        check_len("q_frozen", n - 3, q_frozen.len())?;
        let reduced = model.lock_joints(&locked, q_frozen, coords)?;
        let data = Data::new(&reduced);
        Ok(Self {
            model: reduced,
            data,
            eff: vec![(None, Se3::identity()); n],
        })
    }

    /// Moves the frozen J4.. angles to `q_frozen` without allocating, e.g. once per vision
    /// period at the current wrist angles (which tightens the bound of Fig 11, see the note).
    /// `full` must be the model this arm was built from.
    pub fn refreeze(&mut self, full: &Model, q_frozen: &[f64], coords: Coordinates) -> Result<()> {
        let n = full.nv();
        if n != self.eff.len() || full.frames.len() != self.model.frames.len() {
            return Err(Error::Structure(
                "refreeze: not the model this arm was built from".into(),
            ));
        }
        check_len("q_frozen", n - 3, q_frozen.len())?;
        if let Some(bad) = q_frozen.iter().position(|q| !q.is_finite()) {
            return Err(Error::Structure(format!(
                "lock value for joint {} is not finite",
                bad + 3
            )));
        }
        for (i, j) in full.joints.iter().enumerate() {
            let (pb, pp) = match j.parent {
                Some(p) => self.eff[p],
                None => (None, Se3::identity()),
            };
            if i >= 3 {
                let q = match coords {
                    Coordinates::Link => q_frozen[i - 3],
                    Coordinates::Motor => q_frozen[i - 3] / j.drive.gear_ratio,
                };
                let local = crate::data::joint_placement(full, i, q);
                self.eff[i] = (pb, pp.compose(&local));
            } else {
                self.model.joints[i].origin = pp.compose(&j.origin);
                self.model.joints[i].parent = pb;
                self.eff[i] = (Some(i), Se3::identity());
            }
        }
        for inertia in &mut self.model.inertias {
            *inertia = Inertia::zero();
        }
        for (i, inertia) in full.inertias.iter().enumerate() {
            if let (Some(b), p) = self.eff[i] {
                self.model.inertias[b] = self.model.inertias[b].add(&p.act_inertia(inertia));
            }
        }
        for (dst, src) in self.model.frames.iter_mut().zip(&full.frames) {
            if let Some(b) = src.body {
                dst.body = self.eff[b].0;
                dst.placement = self.eff[b].1.compose(&src.placement);
            }
        }
        for (f, j) in self.model.fast.iter_mut().zip(&self.model.joints) {
            f.origin_rot_identity = j.origin.rot == Matrix3::identity();
        }
        Ok(())
    }

    /// The reduced 3-DOF model.
    pub fn model(&self) -> &Model {
        &self.model
    }

    /// M(q), C(q, qd), G(q) for J1-J3 in `coords`.
    pub fn compute(
        &mut self,
        q: &[f64; 3],
        qd: &[f64; 3],
        coords: Coordinates,
    ) -> Result<ArmDynamics> {
        let m = crate::crba(&self.model, &mut self.data, q, coords)?;
        let m = Matrix3::from_fn(|r, c| m[(r, c)]);
        let c = crate::coriolis_matrix(&self.model, &mut self.data, q, qd, coords)?;
        let c = Matrix3::from_fn(|r, k| c[(r, k)]);
        let g = crate::gravity(&self.model, &mut self.data, q, coords)?;
        let g = Vector3::new(g[0], g[1], g[2]);
        Ok(ArmDynamics { m, c, g })
    }

    /// The torque estimate of eq 12, `M qdd + C qd + G`.
    pub fn torque(
        &mut self,
        q: &[f64; 3],
        qd: &[f64; 3],
        qdd: &[f64; 3],
        coords: Coordinates,
    ) -> Result<Vector3<f64>> {
        let d = self.compute(q, qd, coords)?;
        Ok(d.m * Vector3::from(*qdd) + d.c * Vector3::from(*qd) + d.g)
    }
}
