//! Plant physics: the robot from robot-model plus what the controller's model lacks (paper
//! section II.B): joint flexibility of indirect drives, smooth friction, torque saturation,
//! encoder quantization and the drive's filtered velocity estimate.
//!
//! Coordinates. Rigid joints integrate motor-side `(q_m, qd_m)` with robot-model's motor
//! coordinates (rotor inertia on the diagonal of M). Flexible joints (two-mass model, Spong)
//! integrate link-side `(q, qd)` with the rigid links only and the rotor angle `theta` (motor
//! side) separately, coupled by the gearbox spring:
//!
//! ```text
//! tau_s  = k (theta / N - q) + d (theta_dot / N - qd)        [link side]
//! M(q) qdd + C(q, qd) qd + G(q) = tau_s
//! J_r theta_ddot = tau_m - F(theta_dot) - tau_s / N          [motor side]
//! ```
//!
//! Integration: classic RK4 with `substeps` equal substeps per [`Plant::step`]; the motor torque
//! is held constant over the step (zero-order hold, as a drive does). With
//! [`Integrator::FrozenInertia`] the rigid-body terms M^-1 and C qd + G are evaluated once per
//! step at the mid-step pose instead of at every stage. After `new` nothing allocates.

use std::f64::consts::TAU;

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion};
use robot_model::{
    Coordinates, Data, FrameId, Model, aba, crba, forward_kinematics, kinetic_energy,
    nonlinear_effects,
};

use crate::ConfigError;
use crate::scenario::{InitialState, Integrator, PlantConfig};

/// Why a plant could not be built.
#[derive(Debug, thiserror::Error)]
pub enum PlantError {
    /// The robot description (URDF or drive TOML) was rejected.
    #[error(transparent)]
    Model(#[from] robot_model::Error),
    /// The plant errors could not be applied to the URDF or drive text.
    #[error("{what}: {message}")]
    Edit {
        /// Which file.
        what: String,
        /// Why.
        message: String,
    },
    /// A configuration value does not fit the robot.
    #[error(transparent)]
    Config(#[from] ConfigError),
}

/// Per-joint outputs of the drives after a step, motor side, as a drive reports them.
#[derive(Debug, Clone, PartialEq)]
pub struct DriveOutputs {
    /// Encoder angle, quantized [rad].
    pub q_motor: Vec<f64>,
    /// Filtered encoder-difference velocity [rad/s].
    pub qd_motor: Vec<f64>,
    /// Torque actually applied (after saturation) [Nm].
    pub tau_measured: Vec<f64>,
    /// Torque commanded, before saturation [Nm].
    pub tau_commanded: Vec<f64>,
    /// Commanded torque exceeded the motor limit.
    pub saturated: Vec<bool>,
}

impl DriveOutputs {
    fn new(n: usize) -> Self {
        Self {
            q_motor: vec![0.0; n],
            qd_motor: vec![0.0; n],
            tau_measured: vec![0.0; n],
            tau_commanded: vec![0.0; n],
            saturated: vec![false; n],
        }
    }
}

/// The simulated robot.
#[derive(Debug, Clone)]
pub struct Plant {
    model: Model,
    data: Data,
    n: usize,
    flexible: bool,
    substeps: u32,
    integrator: Integrator,
    // Held rigid-body terms of the frozen-inertia integrator: M^-1 (row-major) and C qd + G.
    m_inv: Vec<f64>,
    chol: Vec<f64>,
    bias: Vec<f64>,
    // Mean acceleration of the last step and the velocity at the start of this one, which
    // predict the mid-step state to second order.
    acc_prev: Vec<f64>,
    qd_start: Vec<f64>,
    qd_mid: Vec<f64>,
    // Per-joint parameters.
    gear: Vec<f64>,
    rotor: Vec<f64>,
    k: Vec<f64>,
    d: Vec<f64>,
    viscous: Vec<f64>,
    coulomb: Vec<f64>,
    inv_coulomb_velocity: f64,
    inv_gear: Vec<f64>,
    inv_rotor: Vec<f64>,
    tau_limit: Vec<f64>,
    counts_per_rad: Vec<Option<f64>>,
    velocity_alpha_per_s: f64,
    // State x: rigid [q_m, qd_m]; flexible [q, qd, theta, theta_dot].
    x: Vec<f64>,
    time: f64,
    started: bool,
    // Scratch.
    tau_m: Vec<f64>,
    tau_buf: Vec<f64>,
    xs: Vec<f64>,
    k1: Vec<f64>,
    k2: Vec<f64>,
    k3: Vec<f64>,
    k4: Vec<f64>,
    link_q: Vec<f64>,
    out: DriveOutputs,
}

impl Plant {
    /// Builds the plant from URDF text and optional drive TOML text (`name` labels errors),
    /// applying the configured plant errors to a copy of the description.
    pub fn new(
        urdf: &str,
        drives: Option<&str>,
        name: &str,
        cfg: &PlantConfig,
        initial: &InitialState,
    ) -> Result<Self, PlantError> {
        let nominal = Model::from_urdf_str(urdf, name)?;
        let last_link = nominal
            .joints()
            .last()
            .map(|j| j.child_link.clone())
            .ok_or_else(|| ConfigError::new("robot.urdf", "has no movable joint"))?;
        let edited = crate::errors::edit_urdf(urdf, &cfg.errors, &last_link).map_err(|m| {
            PlantError::Edit {
                what: name.to_owned(),
                message: m,
            }
        })?;
        let mut model = Model::from_urdf_str(&edited, name)?;
        if let Some(text) = drives {
            let text =
                crate::errors::edit_drives(text, &cfg.errors).map_err(|m| PlantError::Edit {
                    what: format!("{name} drives"),
                    message: m,
                })?;
            model = model.with_drives_str(&text, &format!("{name} drives"))?;
        }
        Self::from_model(model, cfg, initial)
    }

    /// Builds the plant around a ready truth model (plant errors other than friction are
    /// assumed to be in it already).
    pub fn from_model(
        model: Model,
        cfg: &PlantConfig,
        initial: &InitialState,
    ) -> Result<Self, PlantError> {
        let n = model.nv();
        let joints = model.joints();
        let fric = 1.0 + cfg.errors.friction_percent / 100.0;
        let gear: Vec<f64> = joints.iter().map(|j| j.drive.gear_ratio).collect();
        let rotor: Vec<f64> = joints.iter().map(|j| j.drive.rotor_inertia).collect();
        let (flexible, k, d) = match &cfg.flex {
            None => (false, vec![0.0; n], vec![0.0; n]),
            Some(f) => {
                if f.stiffness.len() != n {
                    return Err(ConfigError::new(
                        "plant.flex.stiffness",
                        format!("has {} entries, robot has {n} joints", f.stiffness.len()),
                    )
                    .into());
                }
                if f.damping.len() != n {
                    return Err(ConfigError::new(
                        "plant.flex.damping",
                        format!("has {} entries, robot has {n} joints", f.damping.len()),
                    )
                    .into());
                }
                if let Some(i) = rotor.iter().position(|&j| j.is_nan() || j <= 0.0) {
                    return Err(ConfigError::new(
                        "plant.flex",
                        format!(
                            "joint {} ({}) has no rotor inertia in the drive file; a flexible \
                             joint needs one",
                            i, joints[i].name
                        ),
                    )
                    .into());
                }
                (true, f.stiffness.clone(), f.damping.clone())
            }
        };
        for (field, v) in [
            ("initial.q", &initial.q),
            ("initial.qd", &initial.qd),
            ("plant.viscous_friction", &cfg.viscous_friction),
            ("plant.coulomb_friction", &cfg.coulomb_friction),
        ] {
            if !v.is_empty() && v.len() != n {
                return Err(ConfigError::new(
                    field,
                    format!("has {} entries, robot has {n} joints", v.len()),
                )
                .into());
            }
        }
        let mut plant = Self {
            data: Data::new(&model),
            n,
            flexible,
            substeps: cfg.substeps.max(1),
            integrator: cfg.integrator,
            m_inv: vec![0.0; n * n],
            chol: vec![0.0; n * n],
            bias: vec![0.0; n],
            acc_prev: vec![0.0; n],
            qd_start: vec![0.0; n],
            qd_mid: vec![0.0; n],
            viscous: joints
                .iter()
                .enumerate()
                .map(|(i, j)| {
                    (j.drive.viscous_friction + cfg.viscous_friction.get(i).unwrap_or(&0.0)) * fric
                })
                .collect(),
            coulomb: joints
                .iter()
                .enumerate()
                .map(|(i, j)| {
                    (j.drive.coulomb_friction + cfg.coulomb_friction.get(i).unwrap_or(&0.0)) * fric
                })
                .collect(),
            // Scenario validation keeps coulomb_velocity > 0.
            inv_coulomb_velocity: 1.0 / cfg.coulomb_velocity.max(1e-12),
            inv_gear: gear.iter().map(|g| 1.0 / g).collect(),
            inv_rotor: rotor
                .iter()
                .map(|&j| if j > 0.0 { 1.0 / j } else { 0.0 })
                .collect(),
            tau_limit: joints.iter().map(|j| j.drive.torque_limit).collect(),
            counts_per_rad: joints
                .iter()
                .map(|j| j.drive.encoder_counts_per_rev.map(|c| c as f64 / TAU))
                .collect(),
            velocity_alpha_per_s: TAU * cfg.velocity_filter_hz,
            gear,
            rotor,
            k,
            d,
            x: vec![0.0; 4 * n],
            time: 0.0,
            started: false,
            tau_m: vec![0.0; n],
            tau_buf: vec![0.0; n],
            xs: vec![0.0; 4 * n],
            k1: vec![0.0; 4 * n],
            k2: vec![0.0; 4 * n],
            k3: vec![0.0; 4 * n],
            k4: vec![0.0; 4 * n],
            link_q: vec![0.0; n],
            out: DriveOutputs::new(n),
            model,
        };
        let q0 = |v: &Vec<f64>, i: usize| v.get(i).copied().unwrap_or(0.0);
        for i in 0..n {
            let (q, qd) = (q0(&initial.q, i), q0(&initial.qd, i));
            let g = plant.gear[i];
            if flexible {
                // Spring at rest with gravity neglected; the first steps settle it.
                plant.x[i] = q;
                plant.x[n + i] = qd;
                plant.x[2 * n + i] = q * g;
                plant.x[3 * n + i] = qd * g;
            } else {
                plant.x[i] = q * g;
                plant.x[n + i] = qd * g;
            }
        }
        plant.refresh_link_q();
        plant.sense(0.0);
        Ok(plant)
    }

    /// The truth model (with the plant errors applied).
    pub fn model(&self) -> &Model {
        &self.model
    }

    /// Number of joints.
    pub fn nv(&self) -> usize {
        self.n
    }

    /// True when the two-mass joint model is on.
    pub fn is_flexible(&self) -> bool {
        self.flexible
    }

    /// Simulated time [s].
    pub fn time(&self) -> f64 {
        self.time
    }

    /// Drive outputs as of the last step.
    pub fn outputs(&self) -> &DriveOutputs {
        &self.out
    }

    /// True link angles [rad] (not what the drives see).
    pub fn link_q(&self) -> &[f64] {
        &self.link_q
    }

    /// True link rates [rad/s].
    pub fn link_qd(&self, out: &mut [f64]) {
        for (i, o) in out.iter_mut().enumerate().take(self.n) {
            *o = if self.flexible {
                self.x[self.n + i]
            } else {
                self.x[self.n + i] / self.gear[i]
            };
        }
    }

    /// True motor angles [rad] (before quantization).
    pub fn motor_q(&self, out: &mut [f64]) {
        for (i, o) in out.iter_mut().enumerate().take(self.n) {
            *o = if self.flexible {
                self.x[2 * self.n + i]
            } else {
                self.x[i]
            };
        }
    }

    /// True motor rates [rad/s].
    pub fn motor_qd(&self, out: &mut [f64]) {
        for (i, o) in out.iter_mut().enumerate().take(self.n) {
            *o = if self.flexible {
                self.x[3 * self.n + i]
            } else {
                self.x[self.n + i]
            };
        }
    }

    /// Advances by `dt` seconds with motor torques `tau_cmd` [Nm] held constant; torques are
    /// saturated at the drive limits and non-finite entries count as zero (the command gate
    /// upstream rejects them; this keeps the physics finite regardless). A wrong length or a
    /// non-positive `dt` leaves the state unchanged and returns an error.
    #[allow(clippy::needless_range_loop)] // several per-joint arrays indexed together
    pub fn step(&mut self, tau_cmd: &[f64], dt: f64) -> Result<(), ConfigError> {
        if tau_cmd.len() != self.n {
            return Err(ConfigError::new(
                "tau_cmd",
                format!("has {} entries, plant has {}", tau_cmd.len(), self.n),
            ));
        }
        if !(dt.is_finite() && dt > 0.0) {
            return Err(ConfigError::new("dt", "must be finite and > 0"));
        }
        for i in 0..self.n {
            let c = if tau_cmd[i].is_finite() {
                tau_cmd[i]
            } else {
                0.0
            };
            let lim = self.tau_limit[i];
            self.out.tau_commanded[i] = c;
            self.out.saturated[i] = c.abs() > lim;
            self.tau_m[i] = c.clamp(-lim, lim);
            self.out.tau_measured[i] = self.tau_m[i];
        }
        if self.integrator == Integrator::FrozenInertia {
            self.freeze(dt);
        }
        let h = dt / f64::from(self.substeps);
        for _ in 0..self.substeps {
            self.rk4(h);
        }
        if self.integrator == Integrator::FrozenInertia {
            let n = self.n;
            for i in 0..n {
                self.acc_prev[i] = (self.x[n + i] - self.qd_start[i]) / dt;
            }
        }
        self.time += dt;
        self.refresh_link_q();
        self.sense(dt);
        Ok(())
    }

    /// Advances `dt` with the holding brakes engaged, as an industrial arm's are while its drives
    /// are not enabled: every joint (motor and link) stands still where it is, the drives apply
    /// and measure no torque, and the encoders keep reading the held angle.
    pub fn hold(&mut self, dt: f64) -> Result<(), ConfigError> {
        if !(dt.is_finite() && dt > 0.0) {
            return Err(ConfigError::new("dt", "must be finite and > 0"));
        }
        let n = self.n;
        self.x[n..2 * n].iter_mut().for_each(|v| *v = 0.0);
        if self.flexible {
            self.x[3 * n..4 * n].iter_mut().for_each(|v| *v = 0.0);
        }
        self.acc_prev.iter_mut().for_each(|a| *a = 0.0);
        for i in 0..n {
            self.tau_m[i] = 0.0;
            self.out.tau_commanded[i] = 0.0;
            self.out.tau_measured[i] = 0.0;
            self.out.saturated[i] = false;
        }
        self.time += dt;
        self.refresh_link_q();
        self.sense(dt);
        Ok(())
    }

    /// Evaluates and holds M^-1 and C qd + G at the mid-step state, predicted with the last
    /// step's mean acceleration (so the held terms are second-order accurate over the step).
    fn freeze(&mut self, dt: f64) {
        let n = self.n;
        let coords = if self.flexible {
            Coordinates::Link
        } else {
            Coordinates::Motor
        };
        for i in 0..n {
            let (q, qd, a) = (self.x[i], self.x[n + i], self.acc_prev[i]);
            self.qd_start[i] = qd;
            self.tau_buf[i] = q + 0.5 * dt * qd + 0.125 * dt * dt * a;
            self.qd_mid[i] = qd + 0.5 * dt * a;
        }
        let (q_mid, qd) = (&self.tau_buf, &self.qd_mid);
        if let Ok(h) = nonlinear_effects(&self.model, &mut self.data, q_mid, qd, coords) {
            self.bias.copy_from_slice(h.as_slice());
        }
        if let Ok(m) = crba(&self.model, &mut self.data, q_mid, coords) {
            // nalgebra is column-major; M is symmetric so either order reads the same.
            if !invert_spd(m.as_slice(), n, &mut self.chol, &mut self.m_inv) {
                // Not positive definite (cannot happen for a valid model): fall back to exact.
                self.integrator = Integrator::Exact;
            }
        }
    }

    fn rk4(&mut self, h: f64) {
        let m = if self.flexible {
            4 * self.n
        } else {
            2 * self.n
        };
        let mut k1 = std::mem::take(&mut self.k1);
        let mut k2 = std::mem::take(&mut self.k2);
        let mut k3 = std::mem::take(&mut self.k3);
        let mut k4 = std::mem::take(&mut self.k4);
        let mut xs = std::mem::take(&mut self.xs);
        let (x, xs_m) = (&self.x[..m], &mut xs[..m]);
        xs_m.copy_from_slice(x);
        self.deriv(&xs[..m], &mut k1[..m]);
        axpy(&mut xs[..m], &self.x[..m], 0.5 * h, &k1[..m]);
        self.deriv(&xs[..m], &mut k2[..m]);
        axpy(&mut xs[..m], &self.x[..m], 0.5 * h, &k2[..m]);
        self.deriv(&xs[..m], &mut k3[..m]);
        axpy(&mut xs[..m], &self.x[..m], h, &k3[..m]);
        self.deriv(&xs[..m], &mut k4[..m]);
        let w = h / 6.0;
        for ((((x, a), b), c), d) in self.x[..m]
            .iter_mut()
            .zip(&k1[..m])
            .zip(&k2[..m])
            .zip(&k3[..m])
            .zip(&k4[..m])
        {
            *x += w * (a + 2.0 * (b + c) + d);
        }
        (self.k1, self.k2, self.k3, self.k4, self.xs) = (k1, k2, k3, k4, xs);
    }

    /// Smooth friction at the motor: viscous plus regularised Coulomb `Fc s / sqrt(1 + s^2)`
    /// with `s = v / coulomb_velocity` (like tanh, but a third of the cost), so the integrator
    /// sees no discontinuity at zero speed and `F(v) v >= 0` (friction never adds energy).
    #[inline]
    fn friction(&self, i: usize, v_motor: f64) -> f64 {
        let s = v_motor * self.inv_coulomb_velocity;
        self.viscous[i] * v_motor + self.coulomb[i] * s / (1.0 + s * s).sqrt()
    }

    /// State derivative at `x` with the held motor torque.
    #[allow(clippy::needless_range_loop)] // several per-joint arrays indexed together
    fn deriv(&mut self, x: &[f64], dx: &mut [f64]) {
        let n = self.n;
        if self.flexible {
            let (q, rest) = x.split_at(n);
            let (qd, rest) = rest.split_at(n);
            let (th, thd) = rest.split_at(n);
            for i in 0..n {
                let ig = self.inv_gear[i];
                let tau_s = self.k[i] * (th[i] * ig - q[i]) + self.d[i] * (thd[i] * ig - qd[i]);
                self.tau_buf[i] = tau_s;
                dx[2 * n + i] = thd[i];
                dx[3 * n + i] =
                    (self.tau_m[i] - self.friction(i, thd[i]) - tau_s * ig) * self.inv_rotor[i];
            }
            dx[..n].copy_from_slice(qd);
            if self.integrator == Integrator::FrozenInertia {
                self.frozen_qdd(&mut dx[n..2 * n]);
                return;
            }
            // Lengths are fixed at construction, so aba cannot fail here.
            if let Ok(qdd) = aba(
                &self.model,
                &mut self.data,
                q,
                qd,
                &self.tau_buf,
                Coordinates::Link,
            ) {
                dx[n..2 * n].copy_from_slice(qdd.as_slice());
            }
        } else {
            let (q, qd) = x[..2 * n].split_at(n);
            for i in 0..n {
                self.tau_buf[i] = self.tau_m[i] - self.friction(i, qd[i]);
            }
            dx[..n].copy_from_slice(qd);
            if self.integrator == Integrator::FrozenInertia {
                self.frozen_qdd(&mut dx[n..2 * n]);
                return;
            }
            if let Ok(qdd) = aba(
                &self.model,
                &mut self.data,
                q,
                qd,
                &self.tau_buf,
                Coordinates::Motor,
            ) {
                dx[n..2 * n].copy_from_slice(qdd.as_slice());
            }
        }
    }

    /// qdd = M^-1 (tau_buf - bias) with the held terms.
    fn frozen_qdd(&self, qdd: &mut [f64]) {
        let n = self.n;
        for (r, out) in qdd.iter_mut().enumerate() {
            let row = &self.m_inv[r * n..(r + 1) * n];
            *out = row
                .iter()
                .zip(self.tau_buf.iter().zip(&self.bias))
                .map(|(m, (t, b))| m * (t - b))
                .sum();
        }
    }

    fn refresh_link_q(&mut self) {
        for i in 0..self.n {
            self.link_q[i] = if self.flexible {
                self.x[i]
            } else {
                self.x[i] / self.gear[i]
            };
        }
    }

    /// Encoder and velocity estimate after a step of `dt` (0 at start-up: prime the filter).
    fn sense(&mut self, dt: f64) {
        let n = self.n;
        let alpha = if dt > 0.0 {
            1.0 - (-self.velocity_alpha_per_s * dt).exp()
        } else {
            0.0
        };
        for i in 0..n {
            let theta = if self.flexible {
                self.x[2 * n + i]
            } else {
                self.x[i]
            };
            let meas = match self.counts_per_rad[i] {
                Some(c) => (theta * c).floor() / c,
                None => theta,
            };
            if self.started && dt > 0.0 {
                let raw = (meas - self.out.q_motor[i]) / dt;
                self.out.qd_motor[i] += alpha * (raw - self.out.qd_motor[i]);
            }
            self.out.q_motor[i] = meas;
        }
        self.started = true;
    }

    /// Total mechanical energy [J]: links, rotors, gravity and springs.
    pub fn energy(&mut self) -> f64 {
        let n = self.n;
        let (q, coords) = if self.flexible {
            (&self.x[..n], Coordinates::Link)
        } else {
            (&self.x[..n], Coordinates::Motor)
        };
        let qd = &self.x[n..2 * n];
        let mut e = kinetic_energy(&self.model, &mut self.data, q, qd, coords).unwrap_or(f64::NAN)
            + robot_model::potential_energy(&self.model, &mut self.data, q, coords)
                .unwrap_or(f64::NAN);
        if self.flexible {
            for i in 0..n {
                let g = self.gear[i];
                let (th, thd) = (self.x[2 * n + i], self.x[3 * n + i]);
                let defl = th / g - self.x[i];
                e += 0.5 * self.rotor[i] * thd * thd + 0.5 * self.k[i] * defl * defl;
            }
        }
        e
    }

    /// World pose of a frame at the true link angles (e.g. the camera's link).
    pub fn frame_pose(&mut self, frame: FrameId) -> Isometry3<f64> {
        if forward_kinematics(&self.model, &mut self.data, &self.link_q, Coordinates::Link).is_err()
        {
            return Isometry3::identity();
        }
        se3_to_isometry(self.data.frame_placement(frame))
    }
}

/// `out = x + a * k`.
#[inline]
fn axpy(out: &mut [f64], x: &[f64], a: f64, k: &[f64]) {
    for ((o, x), k) in out.iter_mut().zip(x).zip(k) {
        *o = x + a * k;
    }
}

/// Inverse of the symmetric positive definite `m` (n x n) by Cholesky, into `inv` (row-major);
/// `l` is scratch. Returns false if `m` is not positive definite. No allocation.
fn invert_spd(m: &[f64], n: usize, l: &mut [f64], inv: &mut [f64]) -> bool {
    for j in 0..n {
        let mut s = m[j * n + j];
        for k in 0..j {
            s -= l[j * n + k] * l[j * n + k];
        }
        if s.is_nan() || s <= 0.0 {
            return false;
        }
        let d = s.sqrt();
        l[j * n + j] = d;
        for i in j + 1..n {
            let mut s = m[i * n + j];
            for k in 0..j {
                s -= l[i * n + k] * l[j * n + k];
            }
            l[i * n + j] = s / d;
        }
    }
    for c in 0..n {
        // Solve L y = e_c (y stored in column c of inv), then L^T x = y.
        for i in 0..n {
            let mut s = if i == c { 1.0 } else { 0.0 };
            for k in 0..i {
                s -= l[i * n + k] * inv[k * n + c];
            }
            inv[i * n + c] = s / l[i * n + i];
        }
        for i in (0..n).rev() {
            let mut s = inv[i * n + c];
            for k in i + 1..n {
                s -= l[k * n + i] * inv[k * n + c];
            }
            inv[i * n + c] = s / l[i * n + i];
        }
    }
    true
}

/// Converts robot-model's rotation-matrix placement to an nalgebra isometry.
pub fn se3_to_isometry(p: &robot_model::Se3) -> Isometry3<f64> {
    let rot: Matrix3<f64> = p.rot;
    Isometry3::from_parts(
        Translation3::from(p.trans),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(rot)),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn invert_spd_inverts_and_refuses_indefinite() {
        let m = [4.0, 1.0, 0.5, 1.0, 3.0, 0.2, 0.5, 0.2, 2.0];
        let (mut l, mut inv) = ([0.0; 9], [0.0; 9]);
        assert!(invert_spd(&m, 3, &mut l, &mut inv));
        for r in 0..3 {
            for c in 0..3 {
                let p: f64 = (0..3).map(|k| m[r * 3 + k] * inv[k * 3 + c]).sum();
                let e = if r == c { 1.0 } else { 0.0 };
                assert!((p - e).abs() < 1e-14, "({r},{c}) = {p}");
            }
        }
        let bad = [1.0, 2.0, 2.0, 1.0];
        assert!(!invert_spd(&bad, 2, &mut l[..4], &mut inv[..4]));
    }
}
