//! Tailored kinematics for an anthropomorphic arm with a spherical wrist (paper section II.B):
//! the wrist point W depends on J1-J3 only, so its position and 3x3 Jacobian `J_rbt,p` have a
//! closed cylindrical form (radius r, azimuth phi = J1, height z), the arm inverse kinematics
//! J1-J3 from W is a planar two-link problem, and J4-J6 follow from a rotation: the Euler angles
//! between `Q_1`, the rotation made by J1-J3, and `Q_2`, the desired tool rotation.
//!
//! Everything is read from the [`Model`] (joint origins and axes), not hard-coded, and checked:
//! J1 about the root z axis, J2 and J3 about parallel link y axes, J4-J6 axes through one point.
//!
//! The Euler sequence follows the wrist axes. In the M-16iB/20 URDF frames the wrist axes are
//! -x, -y, -x (a proper x-y-x sequence); a wrist whose third axis is normal to the first two
//! gives the 1-2-3 (x-y-z) sequence the paper names. Both are solved.

use nalgebra::{Matrix3, Vector3};

use crate::error::{Error, Result, check_len};
use crate::model::{Coordinates, JointKind, Model};
use crate::spatial::Se3;

const TOL: f64 = 1e-9;

#[derive(Clone, Copy, Debug, PartialEq)]
enum Sequence {
    /// Rx Ry Rx.
    Xyx,
    /// Rx Ry Rz.
    Xyz,
}

/// Closed-form kinematics of an anthropomorphic arm with spherical wrist, built from a model.
#[derive(Clone, Debug)]
pub struct AnthropomorphicArm {
    gear: [f64; 6],
    /// Height of J1 frame above the root (J1 origin z).
    d1: f64,
    s1: f64,
    s2: f64,
    s3: f64,
    /// Shoulder (J2 origin) in the link_1 x-z plane.
    shoulder: [f64; 2],
    /// Upper arm: J3 origin in link_2 (x, z).
    upper: [f64; 2],
    /// Wrist point W in link_3 (x, z).
    w3: [f64; 2],
    /// `T4 T5 T6`: fixed origin rotations of J4-J6.
    f_rot: Matrix3<f64>,
    /// Columns e1, e2, e3 of the wrist axis basis.
    p_rot: Matrix3<f64>,
    seq: Sequence,
    s6: f64,
    /// Tool frame rotation and position in the J6 body.
    tool: Se3,
    tool_id: crate::FrameId,
}

fn is_axis(v: &Vector3<f64>, e: &Vector3<f64>) -> Option<f64> {
    if (v - e).norm() < TOL {
        Some(1.0)
    } else if (v + e).norm() < TOL {
        Some(-1.0)
    } else {
        None
    }
}

fn rot_y(t: f64, v: [f64; 2]) -> [f64; 2] {
    let (s, c) = t.sin_cos();
    [v[0] * c + v[1] * s, -v[0] * s + v[1] * c]
}

fn drot_y(t: f64, v: [f64; 2]) -> [f64; 2] {
    let (s, c) = t.sin_cos();
    [-v[0] * s + v[1] * c, -v[0] * c - v[1] * s]
}

/// `x + 2 pi k` nearest to `hint`.
fn near(x: f64, hint: f64) -> f64 {
    let tau = std::f64::consts::TAU;
    x + ((hint - x) / tau).round() * tau
}

fn wrap(x: f64) -> f64 {
    near(x, 0.0)
}

impl AnthropomorphicArm {
    /// Extracts the closed-form parameters from a 6-joint serial `model`; `tool_frame` is the
    /// frame on the J6 body whose rotation [`Self::wrist_ik`] solves for (e.g. `"flange"`,
    /// `"tool0"`, `"camera"`).
    pub fn new(model: &Model, tool_frame: &str) -> Result<Self> {
        let bad = |m: &str| Err(Error::Structure(format!("{}: {m}", model.name())));
        if model.nv() != 6 {
            return bad("needs exactly 6 movable joints");
        }
        let j = model.joints();
        for (k, jk) in j.iter().enumerate() {
            if jk.kind != JointKind::Revolute || jk.parent != k.checked_sub(1) {
                return bad("needs a serial chain of 6 revolute joints");
            }
        }
        for jk in &j[..3] {
            if (jk.origin.rot - Matrix3::identity()).norm() > TOL {
                return bad("J1-J3 origins must have no rotation");
            }
        }
        let (ey, ez) = (Vector3::<f64>::y(), Vector3::<f64>::z());
        let Some(s1) = is_axis(&j[0].axis, &ez) else {
            return bad("J1 axis must be the root z axis");
        };
        let (Some(s2), Some(s3)) = (is_axis(&j[1].axis, &ey), is_axis(&j[2].axis, &ey)) else {
            return bad("J2 and J3 axes must be the link y axis");
        };
        let o1 = j[0].origin.trans;
        let o2 = j[1].origin.trans;
        let o3 = j[2].origin.trans;
        if o1.x.abs() > TOL || o1.y.abs() > TOL || o2.y.abs() > TOL || o3.y.abs() > TOL {
            return bad("J1 must sit on the root z axis and J2, J3 in the arm plane (y = 0)");
        }
        // Wrist point: intersection of the J4 and J5 axes, in link_3, at q4 = q5 = 0.
        let m4 = j[3].origin;
        let m5 = m4.compose(&j[4].origin);
        let m6 = m5.compose(&j[5].origin);
        let (p4, a4) = (m4.trans, m4.rot * j[3].axis);
        let (p5, a5) = (m5.trans, m5.rot * j[4].axis);
        let (p6, a6) = (m6.trans, m6.rot * j[5].axis);
        let n = a4.cross(&a5);
        if n.norm() < TOL {
            return bad("J4 and J5 axes are parallel");
        }
        // p4 + t a4 = p5 + s a5 (+ 0 n)
        let t = (p5 - p4).cross(&a5).dot(&n) / n.norm_squared();
        let w = p4 + a4 * t;
        let dist = |p: &Vector3<f64>, a: &Vector3<f64>| (w - p).cross(a).norm();
        if dist(&p5, &a5) > 1e-7 || dist(&p6, &a6) > 1e-7 {
            return bad("J4, J5, J6 axes do not meet in one point (not a spherical wrist)");
        }
        if w.y.abs() > 1e-7 {
            return bad("wrist point must lie in the arm plane (y = 0 in link 3)");
        }
        // Wrist rotation R36 = F R(b4,q4) R(b5,q5) R(b6,q6) with axes moved to the J6 body.
        let (t4, t5, t6) = (j[3].origin.rot, j[4].origin.rot, j[5].origin.rot);
        let f_rot = t4 * t5 * t6;
        let b4 = (t5 * t6).transpose() * j[3].axis;
        let b5 = t6.transpose() * j[4].axis;
        let b6 = j[5].axis;
        if b4.dot(&b5).abs() > TOL {
            return bad("J4 and J5 axes must be perpendicular");
        }
        let e3 = b4.cross(&b5);
        let p_rot = Matrix3::from_columns(&[b4, b5, e3]);
        let (seq, s6) = if let Some(s) = is_axis(&b6, &b4) {
            (Sequence::Xyx, s)
        } else if let Some(s) = is_axis(&b6, &e3) {
            (Sequence::Xyz, s)
        } else {
            return bad("J6 axis must be parallel to J4 or normal to J4 and J5");
        };
        let tool_id = model.frame_id(tool_frame)?;
        let fr = &model.frames()[tool_id.index()];
        if fr.body != Some(5) {
            return Err(Error::Structure(format!(
                "tool frame \"{tool_frame}\" is not on the J6 body"
            )));
        }
        let mut gear = [1.0; 6];
        for (g, jk) in gear.iter_mut().zip(j) {
            *g = jk.drive.gear_ratio;
        }
        Ok(Self {
            gear,
            d1: o1.z,
            s1,
            s2,
            s3,
            shoulder: [o2.x, o2.z],
            upper: [o3.x, o3.z],
            w3: [w.x, w.z],
            f_rot,
            p_rot,
            seq,
            s6,
            tool: fr.placement,
            tool_id,
        })
    }

    /// The tool frame this solver was built for.
    pub fn tool_frame(&self) -> crate::FrameId {
        self.tool_id
    }

    fn link3(&self, q: &[f64], coords: Coordinates) -> [f64; 3] {
        let mut out = [q[0], q[1], q[2]];
        if coords == Coordinates::Motor {
            for (o, g) in out.iter_mut().zip(&self.gear) {
                *o /= g;
            }
        }
        out
    }

    /// (r, dr/dq2, dr/dq3, z, dz/dq2, dz/dq3) of W in the arm plane, link side.
    fn planar(&self, q2: f64, q3: f64) -> [f64; 6] {
        let t2 = self.s2 * q2;
        let t23 = t2 + self.s3 * q3;
        let u = rot_y(t2, self.upper);
        let w = rot_y(t23, self.w3);
        let du = drot_y(t2, self.upper);
        let dw = drot_y(t23, self.w3);
        let r = self.shoulder[0] + u[0] + w[0];
        let z = self.d1 + self.shoulder[1] + u[1] + w[1];
        [
            r,
            self.s2 * (du[0] + dw[0]),
            self.s3 * dw[0],
            z,
            self.s2 * (du[1] + dw[1]),
            self.s3 * dw[1],
        ]
    }

    /// Wrist point W in cylindrical coordinates (r, phi, z) of the root frame; uses q[0..3].
    pub fn wrist_cylindrical(&self, q: &[f64], coords: Coordinates) -> Result<Vector3<f64>> {
        check_len("q", 6, q.len())?;
        let ql = self.link3(q, coords);
        let p = self.planar(ql[1], ql[2]);
        Ok(Vector3::new(p[0], self.s1 * ql[0], p[3]))
    }

    /// Wrist point W in the root frame.
    pub fn wrist_point(&self, q: &[f64], coords: Coordinates) -> Result<Vector3<f64>> {
        let c = self.wrist_cylindrical(q, coords)?;
        let (s, co) = c.y.sin_cos();
        Ok(Vector3::new(c.x * co, c.x * s, c.z))
    }

    /// `J_rbt,p`: the 3x3 Jacobian of W (root axes) with respect to J1-J3 (motor coordinates
    /// divide column k by gear ratio k). Columns 4-6 of the full Jacobian are zero.
    pub fn wrist_jacobian(&self, q: &[f64], coords: Coordinates) -> Result<Matrix3<f64>> {
        check_len("q", 6, q.len())?;
        let ql = self.link3(q, coords);
        let p = self.planar(ql[1], ql[2]);
        let phi = self.s1 * ql[0];
        let (s, c) = phi.sin_cos();
        let r = p[0];
        let mut j = Matrix3::new(
            -r * s * self.s1,
            c * p[1],
            c * p[2],
            r * c * self.s1,
            s * p[1],
            s * p[2],
            0.0,
            p[4],
            p[5],
        );
        if coords == Coordinates::Motor {
            for k in 0..3 {
                let g = self.gear[k];
                j.column_mut(k).unscale_mut(g);
            }
        }
        Ok(j)
    }

    /// Arm inverse kinematics: J1-J3 that put W at `w` (root frame), front-facing (W on the
    /// +r side of J1) with the elbow on the side it has at q = 0. Angles wrapped to (-pi, pi].
    pub fn arm_ik(&self, w: &Vector3<f64>, coords: Coordinates) -> Result<[f64; 3]> {
        if !(w.x.is_finite() && w.y.is_finite() && w.z.is_finite()) {
            return Err(Error::Unreachable("non-finite wrist point"));
        }
        let r = w.x.hypot(w.y);
        if r < 1e-9 {
            return Err(Error::Unreachable("wrist point on the J1 axis"));
        }
        let q1 = w.y.atan2(w.x) * self.s1;
        let dx = r - self.shoulder[0];
        let dz = w.z - self.d1 - self.shoulder[1];
        let l2 = self.upper[0].hypot(self.upper[1]);
        let l3 = self.w3[0].hypot(self.w3[1]);
        let au = self.upper[1].atan2(self.upper[0]);
        let aw = self.w3[1].atan2(self.w3[0]);
        let c = (dx * dx + dz * dz - l2 * l2 - l3 * l3) / (2.0 * l2 * l3);
        if !(-1.0..=1.0).contains(&c) {
            return Err(Error::Unreachable("wrist point outside the arm's reach"));
        }
        let delta0 = wrap(aw - au);
        let delta = c.acos() * if delta0 < 0.0 { -1.0 } else { 1.0 };
        let beta = dz.atan2(dx) - (l3 * delta.sin()).atan2(l2 + l3 * delta.cos());
        let t2 = au - beta;
        let t23 = aw - beta - delta;
        let mut q = [wrap(q1), wrap(t2 * self.s2), wrap((t23 - t2) * self.s3)];
        if coords == Coordinates::Motor {
            for (o, g) in q.iter_mut().zip(&self.gear) {
                *o *= g;
            }
        }
        Ok(q)
    }

    /// Rotation of the link-3 body in the root frame (`Q_1`, made by J1-J3).
    pub fn arm_rotation(&self, q: &[f64], coords: Coordinates) -> Result<Matrix3<f64>> {
        check_len("q", 6, q.len())?;
        let ql = self.link3(q, coords);
        let rz = Se3::rotation(&Vector3::z(), self.s1 * ql[0]);
        let ry = Se3::rotation(&Vector3::y(), self.s2 * ql[1] + self.s3 * ql[2]);
        Ok(rz * ry)
    }

    /// Wrist inverse kinematics: J4-J6 such that the tool frame has root rotation `q2_rot`
    /// given J1-J3 in `q[0..3]`. Of the two wrist solutions the one nearest to `q[3..6]` (the
    /// current wrist angles, used as hint) is returned, each angle moved by 2 pi to the nearest
    /// equivalent of its hint. At the wrist singularity (J4 and J6 aligned) J4 keeps its hint.
    pub fn wrist_ik(
        &self,
        q: &[f64],
        q2_rot: &Matrix3<f64>,
        coords: Coordinates,
    ) -> Result<[f64; 3]> {
        check_len("q", 6, q.len())?;
        if !q2_rot.iter().all(|x| x.is_finite()) {
            return Err(Error::Unreachable("non-finite target rotation"));
        }
        let mut hint = [q[3], q[4], q[5]];
        if coords == Coordinates::Motor {
            for (h, g) in hint.iter_mut().zip(&self.gear[3..]) {
                *h /= g;
            }
        }
        let q1_rot = self.arm_rotation(q, coords)?;
        let r36 = q1_rot.transpose() * q2_rot * self.tool.rot.transpose();
        let b = self.p_rot.transpose() * self.f_rot.transpose() * r36 * self.p_rot;
        let h = [hint[0], hint[1], self.s6 * hint[2]];
        let sols = match self.seq {
            Sequence::Xyx => {
                let sb = b[(0, 1)].hypot(b[(0, 2)]);
                let beta = sb.atan2(b[(0, 0)]);
                if sb < 1e-10 {
                    // Rx(a) Rx(+-c): only a +- c is defined.
                    let total = b[(2, 1)].atan2(b[(1, 1)]);
                    let a = h[0];
                    let c = if b[(0, 0)] > 0.0 {
                        total - a
                    } else {
                        a - total
                    };
                    [[a, beta, c], [a, beta, c]]
                } else {
                    let a = b[(1, 0)].atan2(-b[(2, 0)]);
                    let c = b[(0, 1)].atan2(b[(0, 2)]);
                    let pi = std::f64::consts::PI;
                    [[a, beta, c], [a + pi, -beta, c + pi]]
                }
            }
            Sequence::Xyz => {
                let cb = b[(0, 0)].hypot(b[(0, 1)]);
                let beta = b[(0, 2)].atan2(cb);
                if cb < 1e-10 {
                    let total = b[(1, 0)].atan2(b[(1, 1)]);
                    let a = h[0];
                    let c = if b[(0, 2)] > 0.0 {
                        total - a
                    } else {
                        a + total
                    };
                    [[a, beta, c], [a, beta, c]]
                } else {
                    let a = (-b[(1, 2)]).atan2(b[(2, 2)]);
                    let c = (-b[(0, 1)]).atan2(b[(0, 0)]);
                    let pi = std::f64::consts::PI;
                    [[a, beta, c], [a + pi, pi - beta, c + pi]]
                }
            }
        };
        let mut best = [0.0; 3];
        let mut best_d = f64::INFINITY;
        for s in sols {
            let cand = [near(s[0], h[0]), near(s[1], h[1]), near(s[2], h[2])];
            let d: f64 = cand.iter().zip(&h).map(|(a, b)| (a - b).powi(2)).sum();
            if d < best_d {
                best_d = d;
                best = cand;
            }
        }
        let mut out = [best[0], best[1], self.s6 * best[2]];
        if coords == Coordinates::Motor {
            for (o, g) in out.iter_mut().zip(&self.gear[3..]) {
                *o *= g;
            }
        }
        Ok(out)
    }

    /// Full inverse kinematics q_tgt: W at `w`, tool rotation `rot`, wrist hint `hint[3..6]`.
    pub fn inverse_kinematics(
        &self,
        w: &Vector3<f64>,
        rot: &Matrix3<f64>,
        hint: &[f64],
        coords: Coordinates,
    ) -> Result<[f64; 6]> {
        check_len("hint", 6, hint.len())?;
        let a = self.arm_ik(w, coords)?;
        let q = [a[0], a[1], a[2], hint[3], hint[4], hint[5]];
        let wr = self.wrist_ik(&q, rot, coords)?;
        Ok([a[0], a[1], a[2], wr[0], wr[1], wr[2]])
    }
}
