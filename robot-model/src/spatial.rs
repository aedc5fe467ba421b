//! Spatial (6-D) algebra in the Featherstone / Pinocchio style, with fixed-size nalgebra types only.
//!
//! Motions and forces are stored angular part first. A placement `a_M_b` maps coordinates of a
//! point in frame b to frame a: `x_a = rot * x_b + trans`.

use nalgebra::{Matrix3, Rotation3, Unit, Vector3};

/// Rigid placement `a_M_b` (rotation matrix and translation), cheaper to compose than a quaternion
/// isometry in the inner loops.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Se3 {
    /// Orientation of frame b in frame a.
    pub rot: Matrix3<f64>,
    /// Origin of frame b in frame a.
    pub trans: Vector3<f64>,
}

impl Default for Se3 {
    fn default() -> Self {
        Self::identity()
    }
}

impl Se3 {
    /// The identity placement.
    pub fn identity() -> Self {
        Self {
            rot: Matrix3::identity(),
            trans: Vector3::zeros(),
        }
    }

    /// Placement from URDF `xyz` and `rpy` (fixed-axis roll, pitch, yaw: R = Rz(y) Ry(p) Rx(r)).
    pub fn from_xyz_rpy(xyz: [f64; 3], rpy: [f64; 3]) -> Self {
        let rot = Rotation3::from_euler_angles(rpy[0], rpy[1], rpy[2]).into_inner();
        Self {
            rot,
            trans: Vector3::from(xyz),
        }
    }

    /// Composition `a_M_c = a_M_b * b_M_c`.
    #[inline]
    pub fn compose(&self, other: &Se3) -> Se3 {
        Se3 {
            rot: self.rot * other.rot,
            trans: self.rot * other.trans + self.trans,
        }
    }

    /// Inverse `b_M_a`.
    #[inline]
    pub fn inverse(&self) -> Se3 {
        let rt = self.rot.transpose();
        Se3 {
            rot: rt,
            trans: -(rt * self.trans),
        }
    }

    /// Maps a point from frame b to frame a.
    #[inline]
    pub fn transform_point(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.rot * p + self.trans
    }

    /// Motion given in frame b, expressed in frame a.
    #[inline]
    pub fn act_motion(&self, m: &Motion) -> Motion {
        let w = self.rot * m.w;
        Motion {
            w,
            v: self.rot * m.v + self.trans.cross(&w),
        }
    }

    /// Motion given in frame a, expressed in frame b.
    #[inline]
    pub fn act_inv_motion(&self, m: &Motion) -> Motion {
        Motion {
            w: self.rot.tr_mul(&m.w),
            v: self.rot.tr_mul(&(m.v - self.trans.cross(&m.w))),
        }
    }

    /// Force given in frame b, expressed in frame a.
    #[inline]
    pub fn act_force(&self, f: &Force) -> Force {
        let lin = self.rot * f.f;
        Force {
            n: self.rot * f.n + self.trans.cross(&lin),
            f: lin,
        }
    }

    /// Rigid inertia given in frame b, expressed in frame a.
    #[inline]
    pub fn act_inertia(&self, i: &Inertia) -> Inertia {
        Inertia {
            mass: i.mass,
            com: self.transform_point(&i.com),
            i_com: self.rot * i.i_com * self.rot.transpose(),
        }
    }

    /// As a nalgebra isometry (quaternion rotation), for code that works with those.
    pub fn to_isometry(&self) -> nalgebra::Isometry3<f64> {
        let rot = nalgebra::UnitQuaternion::from_matrix(&self.rot);
        nalgebra::Isometry3::from_parts(self.trans.into(), rot)
    }

    /// From a nalgebra isometry.
    pub fn from_isometry(iso: &nalgebra::Isometry3<f64>) -> Self {
        Self {
            rot: iso.rotation.to_rotation_matrix().into_inner(),
            trans: iso.translation.vector,
        }
    }

    /// Rotation about a unit `axis` by `angle`.
    pub fn rotation(axis: &Vector3<f64>, angle: f64) -> Matrix3<f64> {
        Rotation3::from_axis_angle(&Unit::new_unchecked(*axis), angle).into_inner()
    }
}

/// Spatial motion (twist or spatial acceleration): angular `w`, linear `v` at the frame origin.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct Motion {
    /// Angular part.
    pub w: Vector3<f64>,
    /// Linear part (velocity of the point at the frame origin).
    pub v: Vector3<f64>,
}

impl Motion {
    /// Zero motion.
    pub fn zero() -> Self {
        Self::default()
    }

    /// Spatial cross product `self x m` (motion on motion).
    #[inline]
    pub fn cross_motion(&self, m: &Motion) -> Motion {
        Motion {
            w: self.w.cross(&m.w),
            v: self.w.cross(&m.v) + self.v.cross(&m.w),
        }
    }

    /// Dual cross product `self x* f` (motion on force).
    #[inline]
    pub fn cross_force(&self, f: &Force) -> Force {
        Force {
            n: self.w.cross(&f.n) + self.v.cross(&f.f),
            f: self.w.cross(&f.f),
        }
    }

    /// Sum of two motions.
    #[inline]
    pub fn add(&self, o: &Motion) -> Motion {
        Motion {
            w: self.w + o.w,
            v: self.v + o.v,
        }
    }

    /// Scaled motion.
    #[inline]
    pub fn scale(&self, s: f64) -> Motion {
        Motion {
            w: self.w * s,
            v: self.v * s,
        }
    }
}

/// Spatial force (wrench): moment `n` about the frame origin, force `f`.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct Force {
    /// Moment about the frame origin.
    pub n: Vector3<f64>,
    /// Linear force.
    pub f: Vector3<f64>,
}

impl Force {
    /// Zero force.
    pub fn zero() -> Self {
        Self::default()
    }

    /// Power pairing `m . f`.
    #[inline]
    pub fn dot(&self, m: &Motion) -> f64 {
        self.n.dot(&m.w) + self.f.dot(&m.v)
    }
}

/// Rigid-body inertia: mass, centre of mass and rotational inertia about the centre of mass,
/// all in the body frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Inertia {
    /// Mass [kg].
    pub mass: f64,
    /// Centre of mass [m].
    pub com: Vector3<f64>,
    /// Rotational inertia about the centre of mass [kg m^2].
    pub i_com: Matrix3<f64>,
}

impl Default for Inertia {
    fn default() -> Self {
        Self::zero()
    }
}

impl Inertia {
    /// No mass, no inertia.
    pub fn zero() -> Self {
        Self {
            mass: 0.0,
            com: Vector3::zeros(),
            i_com: Matrix3::zeros(),
        }
    }

    /// `I * m`: momentum of the body moving with twist `m`.
    #[inline]
    pub fn mul_motion(&self, m: &Motion) -> Force {
        let f = (m.v - self.com.cross(&m.w)) * self.mass;
        Force {
            n: self.i_com * m.w + self.com.cross(&f),
            f,
        }
    }

    /// Rotational inertia about the frame origin (parallel-axis theorem).
    pub fn i_origin(&self) -> Matrix3<f64> {
        let c = self.com;
        self.i_com + (Matrix3::identity() * c.norm_squared() - c * c.transpose()) * self.mass
    }

    /// Sum of two inertias given in the same frame.
    pub fn add(&self, o: &Inertia) -> Inertia {
        let mass = self.mass + o.mass;
        if mass <= 0.0 {
            return Inertia {
                mass: 0.0,
                com: Vector3::zeros(),
                i_com: self.i_com + o.i_com,
            };
        }
        let com = (self.com * self.mass + o.com * o.mass) / mass;
        let io = self.i_origin() + o.i_origin();
        let i_com = io - (Matrix3::identity() * com.norm_squared() - com * com.transpose()) * mass;
        Inertia { mass, com, i_com }
    }

    /// The same inertia as an articulated-body inertia (6x6 in blocks).
    #[inline]
    pub fn to_articulated(&self) -> ArtInertia {
        let cx = self.com.cross_matrix();
        ArtInertia {
            a: self.i_com - cx * cx * self.mass,
            b: cx * self.mass,
            c: Matrix3::identity() * self.mass,
        }
    }
}

/// Rigid inertia as mass, first moment `h = m c` and rotational inertia about the frame origin:
/// the cheapest form to move between frames and to sum, used for CRBA's composite inertias.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RigidSum {
    /// Mass.
    pub mass: f64,
    /// First moment of mass `m c`.
    pub h: Vector3<f64>,
    /// Rotational inertia about the frame origin.
    pub i_o: Matrix3<f64>,
}

impl Default for RigidSum {
    fn default() -> Self {
        Self {
            mass: 0.0,
            h: Vector3::zeros(),
            i_o: Matrix3::zeros(),
        }
    }
}

impl From<&Inertia> for RigidSum {
    fn from(i: &Inertia) -> Self {
        Self {
            mass: i.mass,
            h: i.com * i.mass,
            i_o: i.i_origin(),
        }
    }
}

impl RigidSum {
    /// Momentum of a pure rotation about `axis` through the origin at unit rate.
    #[inline]
    pub fn mul_rotation(&self, axis: &Vector3<f64>) -> Force {
        Force {
            n: self.i_o * axis,
            f: axis.cross(&self.h),
        }
    }

    /// Momentum of a pure translation along `axis` at unit rate.
    #[inline]
    pub fn mul_translation(&self, axis: &Vector3<f64>) -> Force {
        Force {
            n: self.h.cross(axis),
            f: axis * self.mass,
        }
    }

    /// Adds `other`, given in the child frame b, to `self` in the parent frame a (`x = a_M_b`).
    /// Parallel-axis shift: `I_o' = R I_o R^T + 2 (h_r . p) I - p h_r^T - h_r p^T + m (|p|^2 I - p p^T)`.
    #[inline]
    pub fn add_from_child(&mut self, other: &RigidSum, x: &Se3) {
        let r = &x.rot;
        let p = &x.trans;
        let hr = r * other.h;
        let m = other.mass;
        let mut io = r * other.i_o * r.transpose();
        let diag = 2.0 * hr.dot(p) + m * p.norm_squared();
        let cross = p * hr.transpose();
        io += Matrix3::from_diagonal_element(diag)
            - cross
            - cross.transpose()
            - p * p.transpose() * m;
        self.mass += m;
        self.h += hr + p * m;
        self.i_o += io;
    }
}

/// Symmetric 6x6 spatial inertia in blocks `[a b; b^T c]` (angular first), used by ABA.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ArtInertia {
    /// Angular-angular block (symmetric).
    pub a: Matrix3<f64>,
    /// Angular-linear block.
    pub b: Matrix3<f64>,
    /// Linear-linear block (symmetric).
    pub c: Matrix3<f64>,
}

impl Default for ArtInertia {
    fn default() -> Self {
        Self {
            a: Matrix3::zeros(),
            b: Matrix3::zeros(),
            c: Matrix3::zeros(),
        }
    }
}

impl ArtInertia {
    /// `I * m`.
    #[inline]
    pub fn mul_motion(&self, m: &Motion) -> Force {
        Force {
            n: self.a * m.w + self.b * m.v,
            f: self.b.tr_mul(&m.w) + self.c * m.v,
        }
    }

    /// `self - u u^T / d` for a force-like column `u`.
    #[inline]
    pub fn sub_rank1(&mut self, u: &Force, inv_d: f64) {
        self.a -= u.n * u.n.transpose() * inv_d;
        self.b -= u.n * u.f.transpose() * inv_d;
        self.c -= u.f * u.f.transpose() * inv_d;
    }

    /// In place sum.
    #[inline]
    pub fn add_assign(&mut self, o: &ArtInertia) {
        self.a += o.a;
        self.b += o.b;
        self.c += o.c;
    }

    /// Inertia given in the child frame b, expressed in the parent frame a, where `x = a_M_b`.
    /// This is `X^T I X` with X the motion transform from a to b, done in 3x3 blocks.
    #[inline]
    pub fn to_parent(&self, x: &Se3) -> ArtInertia {
        let r = &x.rot;
        let a1 = r * self.a * r.transpose();
        let b1 = r * self.b * r.transpose();
        let c1 = r * self.c * r.transpose();
        let p = x.trans.cross_matrix();
        let pc = p * c1;
        let pbt = p * b1.transpose();
        ArtInertia {
            a: a1 + pbt + pbt.transpose() - pc * p,
            b: b1 + pc,
            c: c1,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample_inertia() -> Inertia {
        Inertia {
            mass: 2.5,
            com: Vector3::new(0.1, -0.2, 0.3),
            i_com: Matrix3::new(0.3, 0.01, 0.02, 0.01, 0.2, -0.03, 0.02, -0.03, 0.25),
        }
    }

    fn sample_se3() -> Se3 {
        Se3::from_xyz_rpy([0.3, -0.1, 0.7], [0.4, -0.9, 1.3])
    }

    #[test]
    fn art_inertia_transform_matches_rigid_transform() {
        let i = sample_inertia();
        let x = sample_se3();
        let direct = x.act_inertia(&i).to_articulated();
        let blocks = i.to_articulated().to_parent(&x);
        assert!((direct.a - blocks.a).norm() < 1e-12);
        assert!((direct.b - blocks.b).norm() < 1e-12);
        assert!((direct.c - blocks.c).norm() < 1e-12);
    }

    #[test]
    fn isometry_round_trip() {
        let x = sample_se3();
        let back = Se3::from_isometry(&x.to_isometry());
        assert!((back.rot - x.rot).norm() < 1e-12 && (back.trans - x.trans).norm() < 1e-15);
        let p = Vector3::new(0.3, 0.2, -0.1);
        assert!(
            (x.to_isometry() * nalgebra::Point3::from(p)
                - nalgebra::Point3::from(x.transform_point(&p)))
            .norm()
                < 1e-12
        );
    }

    #[test]
    fn rigid_sum_transform_matches_inertia_transform() {
        let i = sample_inertia();
        let x = sample_se3();
        let mut acc = RigidSum::default();
        acc.add_from_child(&RigidSum::from(&i), &x);
        let direct = RigidSum::from(&x.act_inertia(&i));
        assert!((acc.mass - direct.mass).abs() < 1e-15);
        assert!((acc.h - direct.h).norm() < 1e-12);
        assert!((acc.i_o - direct.i_o).norm() < 1e-12);
        let a = Vector3::new(0.0, 0.6, 0.8);
        let f1 = direct.mul_rotation(&a);
        let f2 = x.act_inertia(&i).mul_motion(&Motion {
            w: a,
            v: Vector3::zeros(),
        });
        assert!((f1.n - f2.n).norm() < 1e-12 && (f1.f - f2.f).norm() < 1e-12);
        let f3 = direct.mul_translation(&a);
        let f4 = x.act_inertia(&i).mul_motion(&Motion {
            w: Vector3::zeros(),
            v: a,
        });
        assert!((f3.n - f4.n).norm() < 1e-12 && (f3.f - f4.f).norm() < 1e-12);
    }

    #[test]
    fn inertia_products_agree_and_transform_consistently() {
        let i = sample_inertia();
        let m = Motion {
            w: Vector3::new(0.3, -1.0, 2.0),
            v: Vector3::new(-0.5, 0.2, 0.9),
        };
        let f1 = i.mul_motion(&m);
        let f2 = i.to_articulated().mul_motion(&m);
        assert!((f1.n - f2.n).norm() < 1e-12 && (f1.f - f2.f).norm() < 1e-12);
        // Momentum transforms like a force: a_X_b^* (I_b v_b) = I_a (a_X_b v_b).
        let x = sample_se3();
        let lhs = x.act_force(&f1);
        let rhs = x.act_inertia(&i).mul_motion(&x.act_motion(&m));
        assert!((lhs.n - rhs.n).norm() < 1e-12 && (lhs.f - rhs.f).norm() < 1e-12);
        // Power is frame invariant.
        assert!((lhs.dot(&x.act_motion(&m)) - f1.dot(&m)).abs() < 1e-12);
    }

    #[test]
    fn inertia_sum_keeps_mass_and_first_moment() {
        let a = sample_inertia();
        let b = Inertia {
            mass: 1.0,
            com: Vector3::new(-0.4, 0.0, 0.2),
            i_com: Matrix3::identity() * 0.05,
        };
        let s = a.add(&b);
        assert!((s.mass - 3.5).abs() < 1e-15);
        assert!((s.com * 3.5 - (a.com * 2.5 + b.com)).norm() < 1e-12);
        assert!((s.i_origin() - a.i_origin() - b.i_origin()).norm() < 1e-12);
    }
}
