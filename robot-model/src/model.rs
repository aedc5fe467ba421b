//! The immutable robot description: kinematic tree, inertias, drives, frames.

use nalgebra::Vector3;

use crate::error::{Error, Result};
use crate::spatial::{Inertia, Se3};

/// Which coordinates an algorithm call works in.
///
/// The convention, used everywhere in this crate:
/// * `Motor`: q is the motor rotation and tau the motor torque, as in the paper (eq 1).
///   `q_motor = gear_ratio * q_link`, `tau_motor = tau_link / gear_ratio`, and the reflected rotor
///   inertia `rotor_inertia` (motor side, kg m^2) is added to the diagonal of M. This is the
///   controller's view of a stiff geared joint. Rotor gyroscopic coupling is neglected.
/// * `Link`: q is the joint angle (URDF convention) and tau the joint torque of the rigid links
///   alone, with NO rotor inertia. This is what a two-mass flexible-joint plant integrates next to
///   its separate rotor states.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Coordinates {
    /// Motor rotation and motor torque, rotor inertia included.
    Motor,
    /// Link angle and link torque, rigid links only.
    Link,
}

/// Kind of a movable joint. Fixed joints are merged into their parent body at load time.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum JointKind {
    /// Rotation about `axis` (URDF `revolute` or `continuous`).
    Revolute,
    /// Translation along `axis` (URDF `prismatic`).
    Prismatic,
}

/// Drive train of one joint, all on the motor side. URDF does not carry these; they come from
/// the drive TOML next to the URDF.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Drive {
    /// `q_motor / q_link` (dimensionless, > 0).
    pub gear_ratio: f64,
    /// Rotor (plus gear input) inertia seen at the motor shaft [kg m^2].
    pub rotor_inertia: f64,
    /// Peak motor torque [Nm].
    pub torque_limit: f64,
    /// Motor speed limit [rad/s].
    pub velocity_limit: f64,
    /// Viscous friction at the motor [Nm s/rad].
    pub viscous_friction: f64,
    /// Coulomb friction at the motor [Nm].
    pub coulomb_friction: f64,
    /// Encoder counts per motor revolution, if known.
    pub encoder_counts_per_rev: Option<u64>,
}

impl Default for Drive {
    fn default() -> Self {
        Self {
            gear_ratio: 1.0,
            rotor_inertia: 0.0,
            torque_limit: f64::INFINITY,
            velocity_limit: f64::INFINITY,
            viscous_friction: 0.0,
            coulomb_friction: 0.0,
            encoder_counts_per_rev: None,
        }
    }
}

/// A movable joint and the body it moves (body index == joint index == position in q).
#[derive(Clone, Debug, PartialEq)]
pub struct Joint {
    /// URDF joint name.
    pub name: String,
    /// URDF name of the child link, whose frame is the body frame.
    pub child_link: String,
    /// Revolute or prismatic.
    pub kind: JointKind,
    /// Unit axis in the body (child link) frame.
    pub axis: Vector3<f64>,
    /// Parent body, `None` for the fixed root.
    pub parent: Option<usize>,
    /// Placement of the joint frame (q = 0) in the parent body frame.
    pub origin: Se3,
    /// Link-side position limits [rad or m]; infinite when unbounded.
    pub lower: f64,
    /// Upper link-side position limit.
    pub upper: f64,
    /// Link-side velocity limit from the URDF [rad/s or m/s].
    pub urdf_velocity: f64,
    /// Link-side effort limit from the URDF [Nm or N].
    pub urdf_effort: f64,
    /// Drive train parameters.
    pub drive: Drive,
}

impl Joint {
    /// Link-side speed limit implied by the motor speed limit.
    pub fn link_velocity_limit(&self) -> f64 {
        self.drive.velocity_limit / self.drive.gear_ratio
    }
}

/// A named frame rigidly attached to a body (or to the fixed root when `body` is `None`).
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    /// URDF link name.
    pub name: String,
    /// Supporting body.
    pub body: Option<usize>,
    /// Placement of the frame in the body frame.
    pub placement: Se3,
}

/// Joint axis along a coordinate axis (with sign) or general, to build rotations cheaply.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) enum AxisKind {
    X(f64),
    Y(f64),
    Z(f64),
    General,
}

/// Precomputed facts about a joint that let the recursions skip work.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct FastJoint {
    pub axis: AxisKind,
    /// The joint origin has no rotation, so `li_M_i.rot` is the joint rotation alone.
    pub origin_rot_identity: bool,
}

pub(crate) fn fast_joints(joints: &[Joint]) -> Vec<FastJoint> {
    joints
        .iter()
        .map(|j| {
            let a = j.axis;
            let axis = if a.y == 0.0 && a.z == 0.0 && a.x.abs() == 1.0 {
                AxisKind::X(a.x)
            } else if a.x == 0.0 && a.z == 0.0 && a.y.abs() == 1.0 {
                AxisKind::Y(a.y)
            } else if a.x == 0.0 && a.y == 0.0 && a.z.abs() == 1.0 {
                AxisKind::Z(a.z)
            } else {
                AxisKind::General
            };
            FastJoint {
                axis,
                origin_rot_identity: j.origin.rot == nalgebra::Matrix3::identity(),
            }
        })
        .collect()
}

/// Index of a frame in [`Model::frames`], looked up once with [`Model::frame_id`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct FrameId(pub(crate) usize);

impl FrameId {
    /// Position in [`Model::frames`].
    pub fn index(self) -> usize {
        self.0
    }
}

/// Immutable robot model. Build it with [`Model::from_urdf_file`] and friends; it never changes
/// afterwards, all mutable state lives in [`crate::Data`].
#[derive(Clone, Debug)]
pub struct Model {
    pub(crate) name: String,
    pub(crate) root_link: String,
    pub(crate) joints: Vec<Joint>,
    pub(crate) inertias: Vec<Inertia>,
    pub(crate) frames: Vec<Frame>,
    pub(crate) gravity: Vector3<f64>,
    /// `gear_ratio^2 * rotor_inertia` per joint: rotor inertia reflected to the link side.
    pub(crate) armature_link: Vec<f64>,
    /// Per-joint shortcuts for the inner loops, derived from `joints` by [`Model::cache`].
    pub(crate) fast: Vec<FastJoint>,
    pub(crate) source_name: String,
}

impl Model {
    /// Robot name from the URDF.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Where the model came from (file path or label), used in error messages.
    pub fn source_name(&self) -> &str {
        &self.source_name
    }

    /// Name of the fixed root link (the world frame).
    pub fn root_link(&self) -> &str {
        &self.root_link
    }

    /// Number of movable joints (length of q, qd, tau).
    pub fn nv(&self) -> usize {
        self.joints.len()
    }

    /// Movable joints in tree order (parents before children).
    pub fn joints(&self) -> &[Joint] {
        &self.joints
    }

    /// Rigid-body inertia of each body (fixed children lumped in), in the body frame.
    pub fn inertias(&self) -> &[Inertia] {
        &self.inertias
    }

    /// All named frames (one per URDF link).
    pub fn frames(&self) -> &[Frame] {
        &self.frames
    }

    /// Gravity acceleration in the root frame [m/s^2].
    pub fn gravity(&self) -> Vector3<f64> {
        self.gravity
    }

    /// Total mass of the moving bodies [kg].
    pub fn moving_mass(&self) -> f64 {
        self.inertias.iter().map(|i| i.mass).sum()
    }

    /// Looks up a frame by name.
    pub fn frame_id(&self, name: &str) -> Result<FrameId> {
        self.frames
            .iter()
            .position(|f| f.name == name)
            .map(FrameId)
            .ok_or_else(|| Error::UnknownFrame(name.to_string()))
    }

    /// Looks up a movable joint by name; returns its index in q.
    pub fn joint_index(&self, name: &str) -> Result<usize> {
        self.joints
            .iter()
            .position(|j| j.name == name)
            .ok_or_else(|| Error::UnknownJoint(name.to_string()))
    }

    /// Gear ratio of joint `i` (1 for direct drive).
    pub fn gear_ratio(&self, i: usize) -> f64 {
        self.joints[i].drive.gear_ratio
    }

    /// The same model with another gravity vector (e.g. zero for energy tests).
    pub fn with_gravity(mut self, gravity: Vector3<f64>) -> Self {
        self.gravity = gravity;
        self
    }

    /// Motor torque limits, one per joint [Nm].
    pub fn torque_limits(&self) -> impl Iterator<Item = f64> + '_ {
        self.joints.iter().map(|j| j.drive.torque_limit)
    }

    /// Converts link-side positions or velocities to motor side (`q_motor = N q_link`).
    pub fn link_to_motor(&self, link: &[f64], motor: &mut [f64]) -> Result<()> {
        crate::error::check_len("link", self.nv(), link.len())?;
        crate::error::check_len("motor", self.nv(), motor.len())?;
        for ((m, l), j) in motor.iter_mut().zip(link).zip(&self.joints) {
            *m = l * j.drive.gear_ratio;
        }
        Ok(())
    }

    /// Converts motor-side positions or velocities to link side (`q_link = q_motor / N`).
    pub fn motor_to_link(&self, motor: &[f64], link: &mut [f64]) -> Result<()> {
        crate::error::check_len("motor", self.nv(), motor.len())?;
        crate::error::check_len("link", self.nv(), link.len())?;
        for ((l, m), j) in link.iter_mut().zip(motor).zip(&self.joints) {
            *l = m / j.drive.gear_ratio;
        }
        Ok(())
    }

    /// Friction torque `F(qd)` of eq 1 (viscous plus Coulomb, drive parameters, motor side),
    /// in the requested coordinates. Not included in [`crate::rnea`]; add it where wanted.
    pub fn friction(&self, qd: &[f64], coords: Coordinates, out: &mut [f64]) -> Result<()> {
        crate::error::check_len("qd", self.nv(), qd.len())?;
        crate::error::check_len("out", self.nv(), out.len())?;
        for ((o, &v), j) in out.iter_mut().zip(qd).zip(&self.joints) {
            let d = &j.drive;
            let n = d.gear_ratio;
            let v_m = match coords {
                Coordinates::Motor => v,
                Coordinates::Link => v * n,
            };
            let sign = if v_m > 0.0 {
                1.0
            } else if v_m < 0.0 {
                -1.0
            } else {
                0.0
            };
            let f_m = d.viscous_friction * v_m + d.coulomb_friction * sign;
            *o = match coords {
                Coordinates::Motor => f_m,
                Coordinates::Link => f_m * n,
            };
        }
        Ok(())
    }
}
