//! The direct-drive planar 2-DOF arm of the paper's experiment (Fig 9-10): VSDC + constrained
//! optimal KVS (eq 10-13) + RDC, wired for two joints. `controller::core::Controller` is the
//! 6-DOF cascade (tailored Jacobian, wrist IK); this is the same laws for the planar arm, kept
//! sans-IO like the library (time is an argument, no allocation after [`PlanarController::new`]).
//!
//! - The QP is the library's 3-joint one with a free dummy third joint: unit inertia, no target
//!   motion, loose limits, its state fed back from its own reference.
//! - q_tgt, qd_tgt: the closed-form two-link IK of each predicted beacon position (the elbow
//!   branch of the current q2) and the inverse of the 2x2 tip Jacobian.
//! - M, C, G for eq 12: the full 2-DOF model at the measured state (the arm is small enough that
//!   the "simplified model" is the model).
//! - A PSD reports only the beacon's image point; its position in the camera frame is the ray
//!   through that point cut with the beacon's known horizontal plane (`runtime.psd_plane_z_m`).
//!   The camera pose used is that of the step the frame arrives in; for this arm the PSD looks
//!   straight up from a tip that stays in one horizontal plane, so the depth does not depend on q.

use anyhow::{Context, bail};
use controller::core::{ControllerConfig, ControllerOutputs, KvsLaw};
use controller::kvs::jacobian::KvsHold;
use controller::kvs::optimal::{
    HorizonInput, KvsReference3, MAX_HORIZON, OptimalKvs, OptimalKvsCounters, OptimalKvsInputs,
};
use controller::rdc::{Rdc, RdcInputs, RdcOutputs};
use controller::vsdc::{CameraMeasurement, MeasurementOutcome, PredictedPoint, Vsdc, VsdcInputs};
use nalgebra::{
    Isometry3, Matrix2, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector2, Vector3,
};
use robot_model::{
    Coordinates, Data, FrameId, JointKind, Model, coriolis_matrix, crba, forward_kinematics,
    gravity,
};

/// The dummy third QP joint's velocity and torque limits: never binding.
const DUMMY_V_MAX: f64 = 100.0;
const DUMMY_TAU_MAX: f64 = 1e3;

/// A camera frame for the planar arm, in the camera frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PlanarMeasurement {
    /// A stereo camera's position of the target.
    Position(CameraMeasurement),
    /// A PSD's normalised image point (x/z, y/z) and its 1-sigma noise [image units].
    Point {
        capture_us: i64,
        valid: bool,
        image_point: [f64; 2],
        sigma: f64,
    },
}

/// Two-link geometry read off the model: l1 from joint 1 to joint 2, l2 from joint 2 to the
/// camera frame [m], both along the body x axes.
#[derive(Debug, Clone, Copy, PartialEq)]
struct TwoLink {
    l1: f64,
    l2: f64,
}

impl TwoLink {
    /// Checks that `model` is a planar 2R arm about z with its links along x.
    fn from_model(model: &Model, tip: FrameId) -> anyhow::Result<Self> {
        let j = model.joints();
        if j.len() != 2 {
            bail!(
                "the planar controller needs 2 joints, model has {}",
                j.len()
            );
        }
        for jt in j {
            let z = jt.axis.z.abs();
            if jt.kind != JointKind::Revolute || (z - 1.0).abs() > 1e-9 {
                bail!(
                    "joint `{}`: the planar controller needs revolute joints about z",
                    jt.name
                );
            }
            if (jt.origin.rot - Matrix3::identity()).abs().max() > 1e-9 {
                bail!("joint `{}`: origin must not be rotated", jt.name);
            }
        }
        let o = j[1].origin.trans;
        let f = &model.frames()[tip.index()];
        let t = f.placement.trans;
        if o.y.abs() > 1e-9 || t.y.abs() > 1e-9 || f.body != Some(1) {
            bail!(
                "frame `{}`: the planar controller needs joint 2 and the camera frame on the x \
                 axes of links 1 and 2",
                f.name
            );
        }
        Ok(Self { l1: o.x, l2: t.x })
    }

    /// Joint angles putting the tip at `p` (x, y), on the elbow branch of sign `elbow`.
    fn ik(&self, p: &Vector3<f64>, elbow: f64) -> Option<Vector2<f64>> {
        let (l1, l2) = (self.l1, self.l2);
        let c2 = (p.x * p.x + p.y * p.y - l1 * l1 - l2 * l2) / (2.0 * l1 * l2);
        // Out of reach, or NaN from a non-finite prediction.
        if c2.is_nan() || c2.abs() > 1.0 {
            return None;
        }
        let sign = if elbow < 0.0 { -1.0 } else { 1.0 };
        let q2 = sign * (1.0 - c2 * c2).sqrt().atan2(c2);
        let q1 = p.y.atan2(p.x) - (l2 * q2.sin()).atan2(l1 + l2 * q2.cos());
        Some(Vector2::new(q1, q2))
    }

    /// d(tip x, y)/dq.
    fn jacobian(&self, q: &Vector2<f64>) -> Matrix2<f64> {
        let (l1, l2) = (self.l1, self.l2);
        let (s1, c1) = q.x.sin_cos();
        let (s12, c12) = (q.x + q.y).sin_cos();
        Matrix2::new(-l1 * s1 - l2 * s12, -l2 * s12, l1 * c1 + l2 * c12, l2 * c12)
    }
}

/// The planar cascade. See the module docs.
pub struct PlanarController {
    dt: f64,
    model: Model,
    data: Data,
    tip: FrameId,
    geometry: TwoLink,
    psd_plane_z: Option<f64>,
    vsdc: Vsdc,
    kvs: OptimalKvs,
    rdc: Rdc,
    step_index: i64,
    horizon: [PredictedPoint; MAX_HORIZON],
    q_tgt: [Vector3<f64>; MAX_HORIZON],
    qd_tgt: [Vector3<f64>; MAX_HORIZON],
    ref3: KvsReference3,
    /// PSD frames that could not be placed (no plane height, or the ray misses the plane).
    pub unplaced_points: u64,
}

impl PlanarController {
    /// `psd_plane_z` is the world height of the beacon's plane, needed for PSD frames.
    pub fn new(
        model: Model,
        cfg: &ControllerConfig,
        psd_plane_z: Option<f64>,
    ) -> anyhow::Result<Self> {
        cfg.validate()?;
        if cfg.kvs_law != KvsLaw::Optimal {
            bail!(
                "field `kvs_law`: the planar 2-DOF arm runs the constrained optimal law \
                 (\"optimal\") only"
            );
        }
        let tip = model
            .frame_id(&cfg.camera_frame)
            .context("field `camera_frame`")?;
        let geometry = TwoLink::from_model(&model, tip)?;
        let mut ocfg = cfg.optimal.clone();
        ocfg.v_max[2] = DUMMY_V_MAX;
        ocfg.tau_max[2] = DUMMY_TAU_MAX;
        let kvs = OptimalKvs::new(ocfg, cfg.threaded_qp)?;
        let rdc = Rdc::new(&model, cfg.rdc.clone())?;
        let vsdc = Vsdc::new(cfg.vsdc.clone())?;
        Ok(Self {
            dt: cfg.dt,
            data: Data::new(&model),
            model,
            tip,
            geometry,
            psd_plane_z,
            vsdc,
            kvs,
            rdc,
            step_index: 0,
            horizon: [PredictedPoint::default(); MAX_HORIZON],
            q_tgt: [Vector3::zeros(); MAX_HORIZON],
            qd_tgt: [Vector3::zeros(); MAX_HORIZON],
            ref3: KvsReference3::default(),
            unplaced_points: 0,
        })
    }

    /// The target estimator's counters.
    pub fn vsdc_counters(&self) -> controller::vsdc::VsdcCounters {
        self.vsdc.counters()
    }

    pub fn optimal_counters(&self) -> OptimalKvsCounters {
        self.kvs.counters()
    }

    /// Solve time of the newest QP plan received [s].
    pub fn last_solve_time(&self) -> f64 {
        self.ref3.last_solve_time
    }

    /// Interior-point iterations of the newest QP plan received.
    pub fn last_iterations(&self) -> u32 {
        self.kvs.last_iterations()
    }

    /// World pose of the camera frame at `q`.
    fn camera_pose(&mut self, q: &[f64; 2]) -> Option<Isometry3<f64>> {
        forward_kinematics(&self.model, &mut self.data, q, Coordinates::Motor).ok()?;
        let p = self.data.frame_placement(self.tip);
        let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(p.rot));
        Some(Isometry3::from_parts(Translation3::from(p.trans), rot))
    }

    /// The beacon in the camera frame: the ray through the image point cut with z = plane.
    fn place(&mut self, m: PlanarMeasurement, cam: &Isometry3<f64>) -> Option<CameraMeasurement> {
        let PlanarMeasurement::Point {
            capture_us,
            valid,
            image_point: [u, v],
            sigma,
        } = m
        else {
            let PlanarMeasurement::Position(p) = m else {
                return None;
            };
            return Some(p);
        };
        let ray = Vector3::new(u, v, 1.0);
        let placed = self.psd_plane_z.and_then(|z| {
            let dz = (cam.rotation * ray).z;
            let depth = (z - cam.translation.vector.z) / dz;
            (valid && depth.is_finite() && depth > 0.0).then_some(depth)
        });
        match placed {
            Some(depth) => Some(CameraMeasurement {
                capture_us,
                valid: true,
                position: ray * depth,
                orientation: None,
                position_sigma: sigma * depth,
            }),
            None if !valid => Some(CameraMeasurement {
                capture_us,
                valid: false,
                position: Vector3::zeros(),
                orientation: None,
                position_sigma: 0.0,
            }),
            None => {
                self.unplaced_points += 1;
                None
            }
        }
    }

    /// One control step at `now_us` with motor-side `q`, `qd`; writes the first two joints of
    /// `out` (the reference's `wrist_error` is tip minus target estimate, in the arm's plane).
    pub fn step(
        &mut self,
        now_us: i64,
        q: &[f64; 2],
        qd: &[f64; 2],
        measurement: Option<PlanarMeasurement>,
        out: &mut ControllerOutputs,
    ) {
        let finite = q.iter().chain(qd).all(|v| v.is_finite());
        let Some(cam) = finite.then(|| self.camera_pose(q)).flatten() else {
            out.fault = true;
            out.rdc = RdcOutputs::default();
            return;
        };
        let measurement = measurement.and_then(|m| self.place(m, &cam));
        self.vsdc.step(
            now_us,
            &VsdcInputs {
                camera_pose: cam,
                measurement,
            },
            &mut out.estimate,
        );
        let est = &out.estimate;
        let mut horizon = None;
        let n = self.kvs.config().horizon;
        if est.outcome == MeasurementOutcome::Fused
            && !est.stop_approaching
            && self.horizon_to_joints(n, q[1])
            && let Some((m, c, g)) = self.dynamics(q, qd)
        {
            horizon = Some((m, c, g));
        }
        let inputs = OptimalKvsInputs {
            q: Vector3::new(q[0], q[1], self.ref3.q_d[2]),
            qd: Vector3::new(qd[0], qd[1], self.ref3.qd_d[2]),
            horizon: horizon.map(|(m, c, g)| HorizonInput {
                q_tgt: &self.q_tgt[..n],
                qd_tgt: &self.qd_tgt[..n],
                m,
                c,
                g,
            }),
        };
        let hold = !est.initialised || est.stop_approaching;
        if hold {
            // No target or blind too long: hold here, and the plan restarts from here.
            self.kvs
                .reset(Vector3::new(q[0], q[1], self.ref3.q_d[2]), Vector3::zeros());
        }
        self.kvs.step(self.step_index, &inputs, &mut self.ref3);
        self.step_index += 1;
        let r = &mut out.reference;
        for j in 0..2 {
            r.q_d[j] = self.ref3.q_d[j];
            r.qd_d[j] = self.ref3.qd_d[j];
            r.qdd_d[j] = self.ref3.qdd_d[j];
        }
        r.hold = if !est.initialised {
            KvsHold::NoTarget
        } else if est.stop_approaching {
            KvsHold::Blind
        } else {
            KvsHold::None
        };
        let e = cam.translation.vector - out.estimate.position;
        r.wrist_error = Vector3::new(e.x, e.y, 0.0);
        out.optimal_source = Some(self.ref3.source);
        let res = self.rdc.step(
            &self.model,
            self.dt,
            &RdcInputs {
                q,
                qd,
                q_d: &r.q_d[..2],
                qd_d: &r.qd_d[..2],
                qdd_d: &r.qdd_d[..2],
            },
            &mut out.rdc,
        );
        out.fault = res.is_err();
        if out.fault {
            out.rdc = RdcOutputs::default();
        }
    }

    /// q_tgt, qd_tgt over the next `n` steps from the VSDC prediction; false if any point is
    /// out of reach or at the stretched-out singularity.
    fn horizon_to_joints(&mut self, n: usize, elbow: f64) -> bool {
        self.vsdc.predict_horizon(&mut self.horizon[..n]);
        for i in 0..n {
            let p = &self.horizon[i];
            let Some(a) = self.geometry.ik(&p.position, elbow) else {
                return false;
            };
            let Some(v) = self.geometry.jacobian(&a).lu().solve(&p.velocity.xy()) else {
                return false;
            };
            self.q_tgt[i] = Vector3::new(a.x, a.y, 0.0);
            self.qd_tgt[i] = Vector3::new(v.x, v.y, 0.0);
        }
        true
    }

    /// M, C, G of eq 12 at the measured state, padded with the dummy joint (unit inertia).
    fn dynamics(
        &mut self,
        q: &[f64; 2],
        qd: &[f64; 2],
    ) -> Option<(Matrix3<f64>, Matrix3<f64>, Vector3<f64>)> {
        let mut m = Matrix3::identity();
        let mut c = Matrix3::zeros();
        let mut g = Vector3::zeros();
        let mm = crba(&self.model, &mut self.data, q, Coordinates::Motor).ok()?;
        for i in 0..2 {
            for j in 0..2 {
                m[(i, j)] = mm[(i, j)];
            }
        }
        let cc = coriolis_matrix(&self.model, &mut self.data, q, qd, Coordinates::Motor).ok()?;
        for i in 0..2 {
            for j in 0..2 {
                c[(i, j)] = cc[(i, j)];
            }
        }
        let gg = gravity(&self.model, &mut self.data, q, Coordinates::Motor).ok()?;
        g[0] = gg[0];
        g[1] = gg[1];
        Some((m, c, g))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model() -> Model {
        Model::from_robot_dir(robot_model::robot_dir("planar2dof")).unwrap()
    }

    #[test]
    fn geometry_from_the_urdf_and_ik_round_trip() {
        let m = model();
        let g = TwoLink::from_model(&m, m.frame_id("tip").unwrap()).unwrap();
        assert_eq!((g.l1, g.l2), (0.30, 0.30));
        let mut data = Data::new(&m);
        for q in [[0.5, 1.0], [-0.3, -1.2], [1.0, 0.2]] {
            forward_kinematics(&m, &mut data, &q, Coordinates::Motor).unwrap();
            let p = data.frame_placement(m.frame_id("tip").unwrap()).trans;
            let a = g.ik(&p, q[1]).unwrap();
            assert!((a - Vector2::from(q)).norm() < 1e-9, "{q:?} -> {a}");
            // The Jacobian against a finite difference of the FK.
            let h = 1e-6;
            let mut q1 = q;
            q1[0] += h;
            forward_kinematics(&m, &mut data, &q1, Coordinates::Motor).unwrap();
            let p1 = data.frame_placement(m.frame_id("tip").unwrap()).trans;
            let col = (p1 - p).xy() / h;
            let j = g.jacobian(&Vector2::from(q));
            assert!((j.column(0) - col).norm() < 1e-5, "{j} vs {col}");
        }
        assert!(
            g.ik(&Vector3::new(0.7, 0.0, 0.0), 1.0).is_none(),
            "out of reach"
        );
    }

    #[test]
    fn a_6dof_model_is_refused_naming_the_joint_count() {
        let m = Model::from_robot_dir(robot_model::robot_dir("m16ib20")).unwrap();
        let f = m.frame_id("tool0").unwrap();
        let e = TwoLink::from_model(&m, f).unwrap_err().to_string();
        assert!(e.contains("2 joints") && e.contains('6'), "{e}");
    }

    #[test]
    fn psd_point_is_cut_with_the_beacon_plane() {
        let text = std::fs::read_to_string(
            std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("configs/planar2dof_constrained.toml"),
        )
        .unwrap();
        let mut t: toml::Table = text.parse().unwrap();
        t.remove("runtime");
        let cfg = ControllerConfig::from_toml(&toml::to_string(&t).unwrap(), "x").unwrap();
        let mut c = PlanarController::new(model(), &cfg, Some(0.5)).unwrap();
        let cam = Isometry3::translation(0.3, 0.2, 0.0);
        let m = c
            .place(
                PlanarMeasurement::Point {
                    capture_us: 7,
                    valid: true,
                    image_point: [0.1, -0.2],
                    sigma: 0.001,
                },
                &cam,
            )
            .unwrap();
        assert_eq!(m.position, Vector3::new(0.05, -0.1, 0.5));
        assert_eq!((m.capture_us, m.position_sigma), (7, 0.0005));
        // Without the plane height a point cannot be placed: dropped and counted.
        c.psd_plane_z = None;
        let p = PlanarMeasurement::Point {
            capture_us: 8,
            valid: true,
            image_point: [0.0; 2],
            sigma: 0.001,
        };
        assert!(c.place(p, &cam).is_none());
        assert_eq!(c.unplaced_points, 1);
        // The Jacobian law is refused with the field named.
        let mut j = cfg.clone();
        j.kvs_law = KvsLaw::Jacobian;
        let e = PlanarController::new(model(), &j, None)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("kvs_law"), "{e}");
    }
}
