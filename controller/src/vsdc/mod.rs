//! VSDC: visual sensing dynamics compensation.
//!
//! The camera delivers the target pose at 30 Hz, 33 ms after the image was captured, in the
//! frame of the eye-in-hand camera. [`Vsdc`] turns that into a 1 kHz world-frame estimate:
//!
//! - every control step it predicts the target one step ahead and stores the filter state and the
//!   camera pose (world <- camera, from forward kinematics of the joint state at that step) in a
//!   ring buffer;
//! - a measurement is transformed to the world with the camera pose *at its capture time*, fused
//!   into the filter state stored at that time, and the state is re-propagated to now (latency
//!   compensation);
//! - while measurements are missing or invalid it keeps predicting with growing covariance, flags
//!   `blind` and, after a configurable blind time, `stop_approaching`;
//! - [`Vsdc::predict_horizon`] gives the target position/velocity at each of the next N steps,
//!   which the constrained optimal KVS consumes;
//! - with the damped-oscillator model and `estimate_omega`, each fused frame also refits the
//!   swing frequency per axis ([`omega`]) and the axis model is rebuilt with it.
//!
//! Time is an argument (`now_us`, microseconds); nothing here reads a clock or allocates after
//! [`Vsdc::new`].

pub mod model;
pub mod omega;

use nalgebra::{Isometry3, Matrix3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

pub use model::{AxisModel, MotionModel};
use omega::OmegaFit;

use crate::ConfigError;

/// Configuration of the target estimator.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VsdcConfig {
    /// Control period [s].
    pub dt: f64,
    /// Motion model of the target.
    pub model: MotionModel,
    /// Position noise used when a measurement reports `position_sigma <= 0` [m].
    pub position_sigma: f64,
    /// Ring-buffer length [control steps]; must cover the camera latency plus jitter.
    pub history_steps: usize,
    /// Time without a fused measurement after which the estimate is flagged blind [s].
    pub blind_after: f64,
    /// Time without a fused measurement after which the KVS must stop approaching [s].
    pub stop_after: f64,
    /// Innovation gate on each axis (normalised innovation squared); larger is rejected.
    pub gate_nis: f64,
    /// Initial standard deviations of [position, velocity, acceleration-or-displacement].
    pub initial_sigma: [f64; 3],
    /// Orientation correction gain (fraction of the rotation error applied per frame).
    pub orientation_alpha: f64,
    /// Angular-velocity correction gain (per frame, scaled by the vision period).
    pub orientation_beta: f64,
    /// Nominal vision period [s], used by the angular-velocity correction.
    pub vision_period: f64,
}

impl Default for VsdcConfig {
    fn default() -> Self {
        Self {
            dt: 0.001,
            model: MotionModel::default(),
            position_sigma: 0.002,
            history_steps: 200,
            blind_after: 0.1,
            stop_after: 0.5,
            gate_nis: 100.0,
            initial_sigma: [0.5, 1.0, 2.0],
            orientation_alpha: 0.5,
            orientation_beta: 0.2,
            vision_period: 1.0 / 30.0,
        }
    }
}

impl VsdcConfig {
    /// Check every field; the error names the offending one.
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
        pos("vsdc.dt", self.dt)?;
        pos("vsdc.position_sigma", self.position_sigma)?;
        pos("vsdc.blind_after", self.blind_after)?;
        pos("vsdc.stop_after", self.stop_after)?;
        pos("vsdc.gate_nis", self.gate_nis)?;
        pos("vsdc.vision_period", self.vision_period)?;
        for s in self.initial_sigma {
            pos("vsdc.initial_sigma", s)?;
        }
        if self.stop_after < self.blind_after {
            return Err(ConfigError::new(
                "vsdc.stop_after",
                "must be >= vsdc.blind_after".to_string(),
            ));
        }
        if self.history_steps < 2 {
            return Err(ConfigError::new(
                "vsdc.history_steps",
                "must be >= 2".into(),
            ));
        }
        for (name, v) in [
            ("vsdc.orientation_alpha", self.orientation_alpha),
            ("vsdc.orientation_beta", self.orientation_beta),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return Err(ConfigError::new(
                    name,
                    format!("must be in [0, 1], got {v}"),
                ));
            }
        }
        match &self.model {
            MotionModel::ConstantAcceleration { jerk_psd } => {
                pos("vsdc.model.jerk_psd", *jerk_psd)?;
            }
            MotionModel::DampedOscillator {
                omega,
                zeta,
                center_psd,
                accel_psd,
                estimate_omega: _,
                fit_window,
                omega_range,
            } => {
                for w in omega {
                    pos("vsdc.model.omega", *w)?;
                }
                if !(8..=omega::MAX_WINDOW).contains(fit_window) {
                    return Err(ConfigError::new(
                        "vsdc.model.fit_window",
                        format!("must be in 8..={}, got {fit_window}", omega::MAX_WINDOW),
                    ));
                }
                let [lo, hi] = *omega_range;
                if !(lo.is_finite() && hi.is_finite() && lo > 0.0 && hi > lo) {
                    return Err(ConfigError::new(
                        "vsdc.model.omega_range",
                        format!("must be [min, max] with 0 < min < max, got {omega_range:?}"),
                    ));
                }
                for z in zeta {
                    if !(z.is_finite() && *z >= 0.0) {
                        return Err(ConfigError::new(
                            "vsdc.model.zeta",
                            format!("must be finite and >= 0, got {z}"),
                        ));
                    }
                }
                pos("vsdc.model.center_psd", *center_psd)?;
                pos("vsdc.model.accel_psd", *accel_psd)?;
            }
        }
        Ok(())
    }
}

/// One camera measurement as the VSDC sees it (the edge adapter fills it from `hil.camera_measurement`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraMeasurement {
    /// Image capture time [us]; the measurement is fused at this time.
    pub capture_us: i64,
    /// False when the image processing lost the target (FOV, occlusion).
    pub valid: bool,
    /// Target position in the camera frame [m].
    pub position: Vector3<f64>,
    /// Target orientation in the camera frame; `None` for a point sensor (PSD).
    pub orientation: Option<UnitQuaternion<f64>>,
    /// 1-sigma position noise [m]; <= 0 means "use the configured value".
    pub position_sigma: f64,
}

/// Inputs of one VSDC step.
#[derive(Debug, Clone, Copy)]
pub struct VsdcInputs {
    /// Pose of the camera in the world at `now` (forward kinematics of the current joint state).
    pub camera_pose: Isometry3<f64>,
    /// A measurement that arrived since the last step, if any.
    pub measurement: Option<CameraMeasurement>,
}

/// What happened to the measurement of this step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum MeasurementOutcome {
    /// No measurement this step.
    #[default]
    None,
    /// Fused at its capture time and re-propagated.
    Fused,
    /// Marked invalid by the camera.
    Invalid,
    /// Captured before the oldest stored state, or in the future.
    OutOfWindow,
    /// Rejected by the innovation gate on at least one axis.
    Gated,
}

/// World-frame target estimate at `now`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TargetEstimate {
    pub utime: i64,
    pub position: Vector3<f64>,
    pub velocity: Vector3<f64>,
    pub acceleration: Vector3<f64>,
    pub orientation: UnitQuaternion<f64>,
    /// World-frame angular velocity [rad/s].
    pub angular_velocity: Vector3<f64>,
    /// Position variance per axis [m^2].
    pub position_variance: Vector3<f64>,
    /// No measurement fused for longer than `blind_after`.
    pub blind: bool,
    /// No measurement fused for longer than `stop_after`: KVS must hold instead of approaching.
    pub stop_approaching: bool,
    /// True once at least one measurement has been fused.
    pub initialised: bool,
    /// Seconds since the capture time of the last fused measurement.
    pub time_since_measurement: f64,
    pub outcome: MeasurementOutcome,
}

/// Counters for the controller status message.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct VsdcCounters {
    pub fused: u64,
    pub invalid: u64,
    pub out_of_window: u64,
    pub gated: u64,
    /// Online omega fits accepted (summed over the axes).
    pub omega_fits: u64,
    /// Valid frames that restarted the track (none fused for longer than `blind_after`).
    pub reacquired: u64,
}

/// Position and velocity of the target at one future control step.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PredictedPoint {
    pub position: Vector3<f64>,
    pub velocity: Vector3<f64>,
}

#[derive(Debug, Clone, Copy)]
struct Slot {
    utime: i64,
    x: [Vector3<f64>; 3],
    p: [Matrix3<f64>; 3],
    rot: UnitQuaternion<f64>,
    omega: Vector3<f64>,
    camera: Isometry3<f64>,
}

/// The multi-rate Kalman filter with latency compensation. See the module docs.
#[derive(Debug, Clone)]
pub struct Vsdc {
    cfg: VsdcConfig,
    axes: [AxisModel; 3],
    ring: Vec<Slot>,
    /// Index of the newest slot.
    head: usize,
    /// Number of valid slots.
    len: usize,
    initialised: bool,
    last_fused_capture_us: i64,
    counters: VsdcCounters,
    /// The online frequency fit and the omega each axis runs with (oscillator model only).
    omega_fit: Option<OmegaFit>,
    omega: [f64; 3],
}

/// Weight of a new omega fit against the running value: a fit per frame, smoothed over ~3.
const OMEGA_BLEND: f64 = 0.3;

impl Vsdc {
    /// Build the filter; the ring buffer is allocated here and never again.
    pub fn new(cfg: VsdcConfig) -> Result<Self, ConfigError> {
        cfg.validate()?;
        let axes = [
            AxisModel::new(&cfg.model, 0, cfg.dt),
            AxisModel::new(&cfg.model, 1, cfg.dt),
            AxisModel::new(&cfg.model, 2, cfg.dt),
        ];
        let empty = Slot {
            utime: 0,
            x: [Vector3::zeros(); 3],
            p: [Matrix3::identity(); 3],
            rot: UnitQuaternion::identity(),
            omega: Vector3::zeros(),
            camera: Isometry3::identity(),
        };
        let ring = vec![empty; cfg.history_steps];
        let (omega_fit, omega) = match &cfg.model {
            MotionModel::DampedOscillator {
                omega,
                estimate_omega,
                fit_window,
                omega_range,
                ..
            } => (
                estimate_omega.then(|| OmegaFit::new(*fit_window, omega_range[0], omega_range[1])),
                *omega,
            ),
            MotionModel::ConstantAcceleration { .. } => (None, [0.0; 3]),
        };
        Ok(Self {
            omega_fit,
            omega,
            cfg,
            axes,
            ring,
            head: 0,
            len: 0,
            initialised: false,
            last_fused_capture_us: 0,
            counters: VsdcCounters::default(),
        })
    }

    pub fn config(&self) -> &VsdcConfig {
        &self.cfg
    }

    pub fn counters(&self) -> VsdcCounters {
        self.counters
    }

    /// The swing frequency each axis runs with [rad/s] (oscillator model; fitted online with
    /// `estimate_omega`), `None` for the constant-acceleration model.
    pub fn omega(&self) -> Option<[f64; 3]> {
        matches!(self.cfg.model, MotionModel::DampedOscillator { .. }).then_some(self.omega)
    }

    /// Feeds a fused world-frame measurement to the omega fit and rebuilds the axes it moves.
    fn refit_omega(&mut self, capture_us: i64, z: &Vector3<f64>) {
        let Some(fit) = self.omega_fit.as_mut() else {
            return;
        };
        let MotionModel::DampedOscillator {
            zeta,
            center_psd,
            accel_psd,
            ..
        } = self.cfg.model
        else {
            return;
        };
        fit.push(capture_us, *z);
        if !fit.ready() {
            return;
        }
        for k in 0..3 {
            if let Some(w) = fit.fit(k) {
                self.omega[k] += OMEGA_BLEND * (w - self.omega[k]);
                self.axes[k] = AxisModel::oscillator(
                    self.omega[k],
                    zeta[k],
                    center_psd,
                    accel_psd,
                    self.cfg.dt,
                );
                self.counters.omega_fits += 1;
            }
        }
    }

    fn dt_us(&self) -> i64 {
        (self.cfg.dt * 1e6).round() as i64
    }

    fn initial_cov(&self) -> Matrix3<f64> {
        let s = self.cfg.initial_sigma;
        Matrix3::from_diagonal(&Vector3::new(s[0] * s[0], s[1] * s[1], s[2] * s[2]))
    }

    /// One control step of the model from slot `s`. A slot more than `blind_after` past the
    /// last fused capture holds the target where it was instead of extrapolating: the
    /// constant-acceleration mean keeps its position with zero velocity and acceleration (its
    /// prediction grows as a t^2 / 2 without bound: 2.9 km after 54 s of an out-of-view target
    /// in the hil bench of 2026-12-13), and the orientation stops turning; the oscillator's swing is
    /// bounded (zeta >= 0) and goes on. Past `stop_after` (the track is lost) the position
    /// variance is capped at the initial one, so `position_sigma` says "somewhere near", not
    /// kilometres. The covariance still grows meanwhile, so the gate opens for the target's
    /// return.
    fn propagate(&self, s: &Slot) -> Slot {
        let mut n = *s;
        let since = s.utime - self.last_fused_capture_us;
        let blind = self.initialised && since as f64 * 1e-6 > self.cfg.blind_after;
        let lost = self.initialised && since as f64 * 1e-6 > self.cfg.stop_after;
        let hold = blind && matches!(self.cfg.model, MotionModel::ConstantAcceleration { .. });
        let init = self.initial_cov();
        for k in 0..3 {
            let m = &self.axes[k];
            n.x[k] = if hold {
                Vector3::new(s.x[k][0], 0.0, 0.0)
            } else {
                m.f * s.x[k]
            };
            n.p[k] = m.f * s.p[k] * m.f.transpose() + m.q;
            let pos_var = |p: &Matrix3<f64>| (m.h_pos * p * m.h_pos.transpose())[0];
            if lost && pos_var(&n.p[k]) > pos_var(&init) {
                n.p[k] = init;
            }
        }
        if blind {
            n.omega = Vector3::zeros();
        } else {
            n.rot = UnitQuaternion::from_scaled_axis(s.omega * self.cfg.dt) * s.rot;
        }
        n.utime = s.utime + self.dt_us();
        n
    }

    /// Advance to `now_us`, store the camera pose, fuse a measurement if one arrived, and write
    /// the estimate at `now_us` into `out`.
    pub fn step(&mut self, now_us: i64, inputs: &VsdcInputs, out: &mut TargetEstimate) {
        self.advance_to(now_us, &inputs.camera_pose);
        let mut outcome = MeasurementOutcome::None;
        if let Some(m) = inputs.measurement {
            outcome = self.fuse(&m);
            match outcome {
                MeasurementOutcome::Fused => self.counters.fused += 1,
                MeasurementOutcome::Invalid => self.counters.invalid += 1,
                MeasurementOutcome::OutOfWindow => self.counters.out_of_window += 1,
                MeasurementOutcome::Gated => self.counters.gated += 1,
                MeasurementOutcome::None => {}
            }
        }
        self.write_estimate(now_us, outcome, out);
    }

    fn advance_to(&mut self, now_us: i64, camera: &Isometry3<f64>) {
        let cap = self.ring.len();
        if self.len == 0 {
            self.head = 0;
            self.len = 1;
            let cov = self.initial_cov();
            self.ring[0] = Slot {
                utime: now_us,
                x: [Vector3::zeros(); 3],
                p: [cov; 3],
                rot: UnitQuaternion::identity(),
                omega: Vector3::zeros(),
                camera: *camera,
            };
            return;
        }
        let dt_us = self.dt_us();
        let last = self.ring[self.head].utime;
        // Steps to take; a clock jump backwards or beyond the ring restarts the time base only.
        let steps = if now_us <= last {
            0
        } else {
            (((now_us - last) + dt_us / 2) / dt_us).clamp(1, cap as i64) as usize
        };
        for _ in 0..steps {
            let next = self.propagate(&self.ring[self.head]);
            self.head = (self.head + 1) % cap;
            self.ring[self.head] = next;
            self.len = (self.len + 1).min(cap);
        }
        let h = &mut self.ring[self.head];
        h.utime = now_us;
        h.camera = *camera;
    }

    /// Ring index of the slot `back` steps before the head.
    fn idx_back(&self, back: usize) -> usize {
        let cap = self.ring.len();
        (self.head + cap - back % cap) % cap
    }

    fn fuse(&mut self, m: &CameraMeasurement) -> MeasurementOutcome {
        if !m.valid || !m.position.iter().all(|v| v.is_finite()) {
            return MeasurementOutcome::Invalid;
        }
        let now_us = self.ring[self.head].utime;
        let dt_us = self.dt_us();
        let age = now_us - m.capture_us;
        if age < 0 {
            return MeasurementOutcome::OutOfWindow;
        }
        let back = ((age + dt_us / 2) / dt_us) as usize;
        if back >= self.len {
            return MeasurementOutcome::OutOfWindow;
        }
        let i = self.idx_back(back);
        let slot = self.ring[i];
        let z = slot.camera * nalgebra::Point3::from(m.position);
        let sigma = if m.position_sigma > 0.0 {
            m.position_sigma
        } else {
            self.cfg.position_sigma
        };
        let r = sigma * sigma;
        let mut upd = slot;
        // A valid frame after more than `blind_after` without a fused one restarts the track
        // from it, as the first fix does: the held estimate says little, and its covariance
        // (grown from a few mm) would gate the target's return. Frames gated for that long
        // restart it too. In the hil bench of 2026-12-13 a ~45 ms guest freeze stopped the
        // simulated plant while the host clock its stamps use ran on: the frames after it showed
        // the target 43.5 ms (29 mm at 0.66 m/s) behind their stamps, the first one fused took
        // the y velocity from 0.69 to 0.05 m/s, and the next ones, 10 sigma off that, were all
        // refused until the target left the camera's view.
        let lost = self.initialised
            && (m.capture_us - self.last_fused_capture_us) as f64 * 1e-6 > self.cfg.blind_after;
        if lost {
            self.counters.reacquired += 1;
            if let Some(fit) = self.omega_fit.as_mut() {
                // The fit assumes evenly spaced frames: start its window again.
                fit.clear();
            }
        }
        if !self.initialised || lost {
            // First fix: put the position where it was seen, keep the broad prior elsewhere.
            let cov = self.initial_cov();
            for k in 0..3 {
                // First state is position (CA) or swing centre (oscillator, displacement 0).
                upd.x[k] = Vector3::zeros();
                upd.x[k][0] = z[k];
                upd.p[k] = cov;
                upd.p[k][(0, 0)] = r;
            }
            if let Some(q) = m.orientation {
                upd.rot = slot.camera.rotation * q;
            }
            upd.omega = Vector3::zeros();
        } else {
            let mut gated = false;
            for k in 0..3 {
                let h = self.axes[k].h_pos;
                let p = slot.p[k];
                let s = (h * p * h.transpose())[0] + r;
                let innov = z[k] - (h * slot.x[k])[0];
                if innov * innov / s > self.cfg.gate_nis {
                    gated = true;
                    continue;
                }
                let kg = p * h.transpose() / s;
                upd.x[k] = slot.x[k] + kg * innov;
                let ikh = Matrix3::identity() - kg * h;
                // Joseph form keeps P symmetric positive definite.
                upd.p[k] = ikh * p * ikh.transpose() + kg * kg.transpose() * r;
            }
            if gated {
                // Keep the axes that passed but report the rejection.
                self.ring[i] = upd;
                self.repropagate_from(back);
                return MeasurementOutcome::Gated;
            }
            if let Some(q) = m.orientation {
                let meas = slot.camera.rotation * q;
                let err = (meas * slot.rot.inverse()).scaled_axis();
                upd.rot =
                    UnitQuaternion::from_scaled_axis(err * self.cfg.orientation_alpha) * slot.rot;
                upd.omega = slot.omega + err * (self.cfg.orientation_beta / self.cfg.vision_period);
            }
        }
        self.ring[i] = upd;
        // A new omega applies from the capture time on, so it is in place before re-propagating;
        // so is the fused time, which decides whether a re-propagated step holds (`propagate`).
        self.refit_omega(m.capture_us, &z.coords);
        self.initialised = true;
        self.last_fused_capture_us = self.last_fused_capture_us.max(m.capture_us);
        self.repropagate_from(back);
        MeasurementOutcome::Fused
    }

    /// Recompute the `back` newer slots from the (just updated) slot `back` steps ago,
    /// keeping their stored times and camera poses.
    fn repropagate_from(&mut self, back: usize) {
        for b in (0..back).rev() {
            let prev = self.ring[self.idx_back(b + 1)];
            let j = self.idx_back(b);
            let mut next = self.propagate(&prev);
            next.utime = self.ring[j].utime;
            next.camera = self.ring[j].camera;
            self.ring[j] = next;
        }
    }

    fn write_estimate(&self, now_us: i64, outcome: MeasurementOutcome, out: &mut TargetEstimate) {
        let s = &self.ring[self.head];
        for k in 0..3 {
            let m = &self.axes[k];
            out.position[k] = (m.h_pos * s.x[k])[0];
            out.velocity[k] = (m.h_vel * s.x[k])[0];
            out.acceleration[k] = (m.h_acc * s.x[k])[0];
            out.position_variance[k] = (m.h_pos * s.p[k] * m.h_pos.transpose())[0];
        }
        out.utime = now_us;
        out.orientation = s.rot;
        out.angular_velocity = s.omega;
        out.initialised = self.initialised;
        let since = if self.initialised {
            (now_us - self.last_fused_capture_us) as f64 * 1e-6
        } else {
            f64::INFINITY
        };
        out.time_since_measurement = since;
        out.blind = since > self.cfg.blind_after;
        out.stop_approaching = since > self.cfg.stop_after;
        out.outcome = outcome;
    }

    /// Mean prediction for the next `out.len()` control steps (`out[0]` is one step after now).
    pub fn predict_horizon(&self, out: &mut [PredictedPoint]) {
        let mut x = self.ring[self.head].x;
        for p in out.iter_mut() {
            for (k, (m, xk)) in self.axes.iter().zip(x.iter_mut()).enumerate() {
                *xk = m.f * *xk;
                p.position[k] = (m.h_pos * *xk)[0];
                p.velocity[k] = (m.h_vel * *xk)[0];
            }
        }
    }
}

impl Default for TargetEstimate {
    fn default() -> Self {
        Self {
            utime: 0,
            position: Vector3::zeros(),
            velocity: Vector3::zeros(),
            acceleration: Vector3::zeros(),
            orientation: UnitQuaternion::identity(),
            angular_velocity: Vector3::zeros(),
            position_variance: Vector3::repeat(f64::INFINITY),
            blind: true,
            stop_approaching: true,
            initialised: false,
            time_since_measurement: f64::INFINITY,
            outcome: MeasurementOutcome::None,
        }
    }
}

#[cfg(test)]
mod tests;
