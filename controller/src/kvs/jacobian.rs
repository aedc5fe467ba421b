//! Jacobian-based KVS, tailored 6-DOF form (paper eq 3 and eq 9).
//!
//! J1-J3 servo the wrist point W onto the target point with the 3x3 wrist Jacobian `J_rbt,p`:
//!
//! ```text
//! qd_d,123 = J_rbt,p^-1 ( v_tgt - K_kvs phi sat(e / phi) ),   e = p_W(q) - p_tgt   (world axes)
//! ```
//!
//! `J_img`: the eye-in-hand stereo camera measures the target position in the camera frame;
//! VSDC already maps it to the world with the forward kinematics at capture time, so the image
//! feature here is the world-frame relative position and `J_img` is the identity. `v_tgt` is the
//! `ds_tgt/dt` term of eq 9 (target moving, camera still). `sign()` of eq 3 is replaced by the
//! boundary layer: inside |e| < phi the law is exactly eq 9's linear `K_kvs e`; outside it the
//! approach speed per axis is capped at `K_kvs phi`. `K_kvs` is per world axis, so the approach
//! direction can be shaped (Fig 7).
//!
//! J4-J6 track the estimated target orientation directly: the wrist inverse kinematics gives
//! the J4-J6 angles that put the tool at the target rotation given the current J1-J3, and the
//! wrist reference converges to them with gain `k_wrist`.
//!
//! The raw velocity command goes through the dynamic-surface filter to give consistent
//! q_d, qd_d, qdd_d for RDC.

use nalgebra::{Matrix3, Vector3};
use robot_model::{AnthropomorphicArm, Coordinates, Model};
use serde::{Deserialize, Serialize};

use crate::ConfigError;
use crate::filters::{DynamicSurfaceFilter, sat};
use crate::vsdc::{MeasurementOutcome, TargetEstimate};

/// Configuration of the tailored Jacobian KVS.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct JacobianKvsConfig {
    /// K_kvs per world axis x, y, z [1/s].
    pub k_kvs: [f64; 3],
    /// Boundary-layer width per axis [m].
    pub phi: [f64; 3],
    /// Convergence gain of J4-J6 onto the wrist IK solution [1/s].
    pub k_wrist: f64,
    /// Time constant over which the step of the wrist IK solution at a fused measurement is
    /// fed forward instead of in one control step [s]; one vision period by default.
    pub wrist_correction_tau: f64,
    /// J4-J6 are not in the optimal KVS's QP; their reference acceleration is bounded to this
    /// share of each motor's torque limit over its own inertia (the diagonal of M at q = 0,
    /// where the rotor dominates), leaving the rest for gravity, coupling and RDC feedback.
    /// 0 turns the bound off.
    pub wrist_torque_share: f64,
    /// Dynamic-surface filter time constant [s].
    pub filter_tau: f64,
    /// Motor velocity limit per joint applied to the raw command [rad/s]; empty = model limits.
    pub v_max: Vec<f64>,
    /// Name of the tool frame whose rotation tracks the target (wrist IK).
    pub tool_frame: String,
    /// Smallest |det J_rbt,p| accepted (link coordinates) before the law holds [m^3].
    pub min_det: f64,
}

impl Default for JacobianKvsConfig {
    fn default() -> Self {
        Self {
            k_kvs: [2.0; 3],
            phi: [0.2; 3],
            k_wrist: 5.0,
            wrist_correction_tau: 0.033,
            wrist_torque_share: 0.6,
            filter_tau: 0.01,
            v_max: Vec::new(),
            tool_frame: "tool0".into(),
            min_det: 1e-4,
        }
    }
}

impl JacobianKvsConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        let pos = |name: &'static str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(ConfigError::new(
                    name,
                    format!("must be finite and > 0, got {v}"),
                ))
            }
        };
        for k in self.k_kvs {
            pos("kvs.jacobian.k_kvs", k)?;
        }
        for p in self.phi {
            pos("kvs.jacobian.phi", p)?;
        }
        pos("kvs.jacobian.k_wrist", self.k_wrist)?;
        pos(
            "kvs.jacobian.wrist_correction_tau",
            self.wrist_correction_tau,
        )?;
        if !(self.wrist_torque_share.is_finite() && (0.0..=1.0).contains(&self.wrist_torque_share))
        {
            return Err(ConfigError::new(
                "kvs.jacobian.wrist_torque_share",
                format!("must be in [0, 1], got {}", self.wrist_torque_share),
            ));
        }
        pos("kvs.jacobian.filter_tau", self.filter_tau)?;
        pos("kvs.jacobian.min_det", self.min_det)?;
        if !self.v_max.is_empty() && self.v_max.len() != 6 {
            return Err(ConfigError::new(
                "kvs.jacobian.v_max",
                format!("needs 6 values or none, got {}", self.v_max.len()),
            ));
        }
        for v in &self.v_max {
            pos("kvs.jacobian.v_max", *v)?;
        }
        Ok(())
    }
}

/// Why the law is not approaching this step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum KvsHold {
    /// Approaching / tracking normally.
    #[default]
    None,
    /// No target estimate yet.
    NoTarget,
    /// VSDC says stop approaching (blind too long).
    Blind,
    /// Wrist Jacobian near singular or kinematics failed.
    Singular,
}

/// 6-joint KVS reference for RDC (motor side).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct KvsReference {
    pub q_d: [f64; 6],
    pub qd_d: [f64; 6],
    pub qdd_d: [f64; 6],
    /// World-frame relative position p_W - p_tgt at this step [m].
    pub wrist_error: Vector3<f64>,
    pub hold: KvsHold,
}

/// The tailored Jacobian KVS law.
pub struct JacobianKvs {
    cfg: JacobianKvsConfig,
    arm: AnthropomorphicArm,
    v_max: [f64; 6],
    /// Product of the J1-J3 gear ratios.
    gear123: f64,
    /// Wrist IK solution of the previous step, for the velocity feedforward.
    wr_prev: Option<[f64; 3]>,
    /// Last J4-J6 feedforward [motor rad/s], held over steps that fuse a measurement.
    wr_ff: [f64; 3],
    /// Part of the fused orientation corrections not yet fed forward [motor rad].
    wr_pending: [f64; 3],
    /// Bound on the J4-J6 reference acceleration [motor rad/s^2]; infinite when off.
    wrist_qdd_max: [f64; 3],
    filters: [DynamicSurfaceFilter; 6],
    started: bool,
}

impl JacobianKvs {
    pub fn new(model: &Model, cfg: JacobianKvsConfig) -> Result<Self, ConfigError> {
        cfg.validate()?;
        let arm = AnthropomorphicArm::new(model, &cfg.tool_frame)
            .map_err(|e| ConfigError::new("kvs.jacobian.tool_frame", e.to_string()))?;
        let mut v_max = [0.0; 6];
        if cfg.v_max.is_empty() {
            for (v, j) in v_max.iter_mut().zip(model.joints()) {
                *v = j.drive.velocity_limit;
            }
        } else {
            v_max.copy_from_slice(&cfg.v_max);
        }
        let filters = [DynamicSurfaceFilter::new(cfg.filter_tau, 0.0); 6];
        let gear123 = (0..3).map(|j| model.gear_ratio(j)).product();
        let mut wrist_qdd_max = [f64::INFINITY; 3];
        if cfg.wrist_torque_share > 0.0 {
            let mut data = robot_model::Data::new(model);
            let m = robot_model::crba(model, &mut data, &[0.0; 6], Coordinates::Motor)
                .map_err(|e| ConfigError::new("kvs.jacobian", e.to_string()))?;
            let limits: Vec<f64> = model.torque_limits().collect();
            for j in 0..3 {
                let inertia = m[(3 + j, 3 + j)];
                if inertia > 0.0 {
                    wrist_qdd_max[j] = cfg.wrist_torque_share * limits[3 + j] / inertia;
                }
            }
        }
        Ok(Self {
            cfg,
            arm,
            v_max,
            gear123,
            wr_prev: None,
            wr_ff: [0.0; 3],
            wr_pending: [0.0; 3],
            wrist_qdd_max,
            filters,
            started: false,
        })
    }

    pub fn config(&self) -> &JacobianKvsConfig {
        &self.cfg
    }

    /// The kinematics helper (shared with the optimal KVS for the horizon IK).
    pub fn arm(&self) -> &AnthropomorphicArm {
        &self.arm
    }

    /// Restart the reference at the measured state (arming).
    pub fn reset(&mut self, q: &[f64; 6], qd: &[f64; 6]) {
        for j in 0..6 {
            self.filters[j].reset(q[j], qd[j]);
        }
        self.started = true;
        self.wr_prev = None;
        self.wr_ff = [0.0; 3];
        self.wr_pending = [0.0; 3];
    }

    /// Raw joint-velocity command of eq 9 plus the wrist tracking, before filtering.
    fn command(
        &mut self,
        dt: f64,
        q: &[f64; 6],
        tgt: &TargetEstimate,
        out_err: &mut Vector3<f64>,
    ) -> Result<[f64; 6], KvsHold> {
        if !tgt.initialised {
            return Err(KvsHold::NoTarget);
        }
        let w = self
            .arm
            .wrist_point(q, Coordinates::Motor)
            .map_err(|_| KvsHold::Singular)?;
        let e = w - tgt.position;
        // Reported while the law holds too: a blind hold's error grows as the predicted target
        // moves on, which is what a run's tracking figures must show (a zero would read as
        // converged).
        *out_err = e;
        if tgt.stop_approaching {
            return Err(KvsHold::Blind);
        }
        let jm: Matrix3<f64> = self
            .arm
            .wrist_jacobian(q, Coordinates::Motor)
            .map_err(|_| KvsHold::Singular)?;
        // det of the link-side Jacobian: motor columns are divided by the gear ratios.
        if (jm.determinant() * self.gear123).abs() < self.cfg.min_det {
            return Err(KvsHold::Singular);
        }
        let mut v = tgt.velocity;
        for a in 0..3 {
            v[a] -= self.cfg.k_kvs[a] * self.cfg.phi[a] * sat(e[a], self.cfg.phi[a]);
        }
        let qd123 = jm.lu().solve(&v).ok_or(KvsHold::Singular)?;
        let rot = tgt.orientation.to_rotation_matrix().into_inner();
        let wr = self
            .arm
            .wrist_ik(q, &rot, Coordinates::Motor)
            .map_err(|_| KvsHold::Singular)?;
        // A fused measurement steps the orientation estimate by its correction (camera noise
        // and the alpha-beta filter's lag, several mrad). Differencing that step would give a
        // one-step velocity spike of correction / dt and, through the filter, a wrist
        // acceleration of tens of thousands of motor rad/s^2 (6-14x what the wrist motors can
        // deliver). Instead the feedforward of the previous step is held and the step is fed
        // in as a pending correction that decays with time constant `wrist_correction_tau`.
        let fused = tgt.outcome == MeasurementOutcome::Fused;
        let mut cmd = [0.0; 6];
        for j in 0..3 {
            // Feedforward: rate of the IK solution (target rotation and J1-J3 motion).
            let ff = match self.wr_prev {
                Some(p) if fused => {
                    self.wr_pending[j] += wr[j] - p[j] - self.wr_ff[j] * dt;
                    self.wr_ff[j]
                }
                Some(p) => (wr[j] - p[j]) / dt,
                None => 0.0,
            };
            self.wr_ff[j] = ff;
            let release = self.wr_pending[j] * (1.0 - (-dt / self.cfg.wrist_correction_tau).exp());
            self.wr_pending[j] -= release;
            let ff = ff + release / dt;
            cmd[j] = qd123[j];
            cmd[3 + j] = ff + self.cfg.k_wrist * (wr[j] - self.filters[3 + j].q_d);
        }
        self.wr_prev = Some(wr);
        Ok(cmd)
    }

    /// One control step of length `dt` from the measured motor state `q`, `qd`.
    pub fn step(
        &mut self,
        dt: f64,
        q: &[f64; 6],
        qd: &[f64; 6],
        tgt: &TargetEstimate,
        out: &mut KvsReference,
    ) {
        if !self.started {
            self.reset(q, qd);
        }
        let mut err = Vector3::zeros();
        let (cmd, hold) = match self.command(dt, q, tgt, &mut err) {
            Ok(c) => (c, KvsHold::None),
            Err(h) => {
                self.wr_prev = None;
                self.wr_ff = [0.0; 3];
                self.wr_pending = [0.0; 3];
                ([0.0; 6], h)
            }
        };
        for j in 0..6 {
            let mut c = cmd[j].clamp(-self.v_max[j], self.v_max[j]);
            if j >= 3 {
                // The filter's acceleration is exp(-dt / tau) (c - qd_f) / tau, so bounding the
                // command's distance from qd_f bounds qdd_d exactly, and q_d, qd_d, qdd_d stay
                // consistent.
                let f = &self.filters[j];
                let tau = f.tau.max(dt);
                let reach = self.wrist_qdd_max[j - 3] * tau / (-dt / tau).exp();
                c = c.clamp(f.qd_f - reach, f.qd_f + reach);
            }
            self.filters[j].step(dt, c);
            out.q_d[j] = self.filters[j].q_d;
            out.qd_d[j] = self.filters[j].qd_f;
            out.qdd_d[j] = self.filters[j].qdd_d;
        }
        out.wrist_error = err;
        out.hold = hold;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::UnitQuaternion;

    fn m16() -> Model {
        Model::from_robot_dir(robot_model::robot_dir("m16ib20")).unwrap()
    }

    fn home(model: &Model) -> [f64; 6] {
        let mut q = [0.0; 6];
        model
            .link_to_motor(&[0.0, 0.2, -0.1, 0.0, -0.6, 0.0], &mut q)
            .unwrap();
        q
    }

    /// Perfect joint tracking (q = q_d); the target starts at `offset` from the wrist point and
    /// swings in y. Returns the relative path p_W - p_tgt per step and the final orientation error.
    fn run(k: [f64; 3], offset: Vector3<f64>, seconds: f64) -> (Vec<Vector3<f64>>, f64) {
        let model = m16();
        let cfg = JacobianKvsConfig {
            k_kvs: k,
            phi: [1.0; 3],
            ..JacobianKvsConfig::default()
        };
        let mut kvs = JacobianKvs::new(&model, cfg).unwrap();
        let mut q = home(&model);
        let mut qd = [0.0; 6];
        let p0 = kvs.arm().wrist_point(&q, Coordinates::Motor).unwrap() + offset;
        let rot_t = |t: f64| {
            UnitQuaternion::from_euler_angles(0.0, std::f64::consts::FRAC_PI_2 + 0.1, 0.2 * t.sin())
        };
        let mut tgt = TargetEstimate {
            initialised: true,
            blind: false,
            stop_approaching: false,
            ..TargetEstimate::default()
        };
        let mut out = KvsReference::default();
        let mut path = Vec::new();
        let dt = 0.001;
        let steps = (seconds / dt) as usize;
        for k in 0..steps {
            let t = k as f64 * dt;
            let w = std::f64::consts::TAU * 0.4;
            tgt.position = p0 + Vector3::new(0.0, 0.1 * (w * t).sin(), 0.0);
            tgt.velocity = Vector3::new(0.0, 0.1 * w * (w * t).cos(), 0.0);
            tgt.orientation = rot_t(t);
            kvs.step(dt, &q, &qd, &tgt, &mut out);
            assert_eq!(out.hold, KvsHold::None, "step {k}");
            q = out.q_d;
            qd = out.qd_d;
            path.push(kvs.arm().wrist_point(&q, Coordinates::Motor).unwrap() - tgt.position);
        }
        let mut link = [0.0; 6];
        model.motor_to_link(&q, &mut link).unwrap();
        let t_end = (steps - 1) as f64 * dt;
        // Orientation error: the wrist IK of the target rotation versus where J4-J6 are.
        let wr = kvs
            .arm()
            .wrist_ik(
                &q,
                &rot_t(t_end).to_rotation_matrix().into_inner(),
                Coordinates::Motor,
            )
            .unwrap();
        let werr = (0..3).map(|j| (wr[j] - q[3 + j]).abs()).fold(0.0, f64::max);
        (path, werr)
    }

    /// Angle [deg] between the relative path and the x axis when the distance has shrunk to 30 %.
    fn approach_angle(path: &[Vector3<f64>]) -> f64 {
        let d0 = path[0].norm();
        let r = path.iter().find(|r| r.norm() < 0.3 * d0).unwrap();
        (r.x.abs() / r.norm()).acos().to_degrees()
    }

    #[test]
    fn wrist_point_converges_to_a_swinging_target_and_wrist_tracks_orientation() {
        let (path, werr) = run([4.0; 3], Vector3::new(0.15, -0.1, 0.1), 3.0);
        let last = path.last().unwrap().norm();
        assert!(last < 2e-3, "final wrist error {last} m");
        // Motor-side J4-J6 error with the IK-rate feedforward: only the dynamic-surface filter
        // lag (10 ms) remains; measured 0.73 motor rad = 0.012 rad link side at gear 60; bound
        // 1 motor rad (under 1 degree at the link).
        assert!(werr < 1.0, "wrist motor error {werr} rad");
    }

    #[test]
    fn reduced_x_gain_approaches_along_x() {
        let offset = Vector3::new(0.2, 0.2, 0.2);
        let (equal, _) = run([3.0; 3], offset, 3.0);
        let (shaped, _) = run([0.6, 6.0, 6.0], offset, 6.0);
        let a_eq = approach_angle(&equal);
        let a_sh = approach_angle(&shaped);
        println!(
            "approach angle to x at 30 % distance: equal gains {a_eq:.1} deg, reduced x gain {a_sh:.1} deg"
        );
        assert!(a_eq > 45.0, "equal gains approach at an angle: {a_eq}");
        assert!(a_sh < 15.0, "reduced x gain approaches along x: {a_sh}");
    }

    #[test]
    fn fused_orientation_step_is_fed_forward_without_an_acceleration_spike() {
        let model = m16();
        let mut kvs = JacobianKvs::new(&model, JacobianKvsConfig::default()).unwrap();
        let q = home(&model);
        let r0 = UnitQuaternion::from_euler_angles(0.0, std::f64::consts::FRAC_PI_2 + 0.1, 0.0);
        let mut tgt = TargetEstimate {
            initialised: true,
            position: kvs.arm().wrist_point(&q, Coordinates::Motor).unwrap(),
            orientation: r0,
            blind: false,
            stop_approaching: false,
            ..TargetEstimate::default()
        };
        let mut out = KvsReference::default();
        let mut q_ref = q;
        for _ in 0..3000 {
            kvs.step(0.001, &q_ref, &[0.0; 6], &tgt, &mut out);
            assert_eq!(out.hold, KvsHold::None);
            q_ref[3..].copy_from_slice(&out.q_d[3..]);
        }
        // A fused measurement corrects the orientation by 5 mrad (0.3 motor rad at gear 60).
        tgt.orientation = UnitQuaternion::from_euler_angles(0.005, 0.0, 0.0) * r0;
        let mut worst = 0.0f64;
        for k in 0..600 {
            tgt.outcome = if k == 0 {
                MeasurementOutcome::Fused
            } else {
                MeasurementOutcome::None
            };
            kvs.step(0.001, &q_ref, &[0.0; 6], &tgt, &mut out);
            q_ref[3..].copy_from_slice(&out.q_d[3..]);
            worst = out.qdd_d[3..].iter().fold(worst, |w, a| w.max(a.abs()));
        }
        // Differenced in one step it would be 0.3 / (1 ms * 10 ms) = 30000 motor rad/s^2, 10x
        // what J4's 2 Nm gives its 3.4e-4 kg m^2; spread over 33 ms it is ~900.
        assert!(worst < 2000.0, "wrist acceleration {worst} motor rad/s^2");
        let wr = kvs
            .arm()
            .wrist_ik(
                &q_ref,
                &tgt.orientation.to_rotation_matrix().into_inner(),
                Coordinates::Motor,
            )
            .unwrap();
        let err = (0..3)
            .map(|j| (wr[j] - q_ref[3 + j]).abs())
            .fold(0.0, f64::max);
        assert!(err < 0.01, "wrist still {err} motor rad off after 0.6 s");
    }

    #[test]
    fn wrist_reference_acceleration_stays_within_the_torque_share() {
        let model = m16();
        let mut kvs = JacobianKvs::new(&model, JacobianKvsConfig::default()).unwrap();
        let lim = kvs.wrist_qdd_max;
        // 0.6 x 2, 1, 1 Nm over J4-J6's motor-side inertia (3.4e-4, 1.6e-4, 1.1e-4 kg m^2).
        assert!((3000.0..4000.0).contains(&lim[0]), "{lim:?}");
        let q = home(&model);
        // A target orientation far from the wrist's: the k_wrist servo alone would ask for
        // 5 /s x tens of motor rad / 10 ms.
        let tgt = TargetEstimate {
            initialised: true,
            position: kvs.arm().wrist_point(&q, Coordinates::Motor).unwrap(),
            orientation: UnitQuaternion::from_euler_angles(0.4, 1.2, -0.3),
            blind: false,
            stop_approaching: false,
            ..TargetEstimate::default()
        };
        let mut out = KvsReference::default();
        let mut q_ref = q;
        let mut peak = [0.0f64; 3];
        for _ in 0..1000 {
            kvs.step(0.001, &q_ref, &[0.0; 6], &tgt, &mut out);
            q_ref[3..].copy_from_slice(&out.q_d[3..]);
            for j in 0..3 {
                peak[j] = peak[j].max(out.qdd_d[3 + j].abs());
            }
        }
        for j in 0..3 {
            assert!(
                peak[j] <= lim[j] * (1.0 + 1e-9),
                "J{}: {} > {}",
                j + 4,
                peak[j],
                lim[j]
            );
        }
        assert!(
            peak[1] > 0.99 * lim[1],
            "the bound should be reached: {peak:?}"
        );
        let bad = JacobianKvsConfig {
            wrist_torque_share: 1.5,
            ..JacobianKvsConfig::default()
        };
        assert_eq!(
            JacobianKvs::new(&model, bad).err().unwrap().field,
            "kvs.jacobian.wrist_torque_share"
        );
    }

    #[test]
    fn holds_without_target_or_when_blind() {
        let model = m16();
        let mut kvs = JacobianKvs::new(&model, JacobianKvsConfig::default()).unwrap();
        let q = home(&model);
        let mut out = KvsReference::default();
        kvs.step(0.001, &q, &[0.0; 6], &TargetEstimate::default(), &mut out);
        assert_eq!(out.hold, KvsHold::NoTarget);
        assert_eq!(out.qd_d, [0.0; 6]);
        let tgt = TargetEstimate {
            initialised: true,
            stop_approaching: true,
            position: Vector3::new(1.0, 0.0, 1.0),
            ..TargetEstimate::default()
        };
        kvs.step(0.001, &q, &[0.0; 6], &tgt, &mut out);
        assert_eq!(out.hold, KvsHold::Blind);
        assert_eq!(out.q_d, q);
        // The hold still reports how far the wrist point is from the (predicted) target.
        let w = kvs.arm.wrist_point(&q, Coordinates::Motor).unwrap();
        assert!((out.wrist_error - (w - tgt.position)).norm() < 1e-12);
        assert!(out.wrist_error.norm() > 0.1, "{}", out.wrist_error);
        let bad = JacobianKvsConfig {
            tool_frame: "nope".into(),
            ..JacobianKvsConfig::default()
        };
        assert_eq!(
            JacobianKvs::new(&model, bad).err().unwrap().field,
            "kvs.jacobian.tool_frame"
        );
    }
}
