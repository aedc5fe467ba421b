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
//! is held constant over the step (zero-order hold, as a drive does). After `new` nothing
//! allocates.

use std::f64::consts::TAU;

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion};
use robot_model::{Coordinates, Data, FrameId, Model, aba, forward_kinematics, kinetic_energy};

use crate::ConfigError;
use crate::scenario::{InitialState, PlantConfig};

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
    // Per-joint parameters.
    gear: Vec<f64>,
    rotor: Vec<f64>,
    k: Vec<f64>,
    d: Vec<f64>,
    viscous: Vec<f64>,
    coulomb: Vec<f64>,
    coulomb_velocity: f64,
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
                if let Some(i) = rotor.iter().position(|&j| !(j > 0.0)) {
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
            coulomb_velocity: cfg.coulomb_velocity,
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
        let h = dt / f64::from(self.substeps);
        for _ in 0..self.substeps {
            self.rk4(h);
        }
        self.time += dt;
        self.refresh_link_q();
        self.sense(dt);
        Ok(())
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
        xs[..m].copy_from_slice(&self.x[..m]);
        self.deriv(&xs, &mut k1);
        for i in 0..m {
            xs[i] = self.x[i] + 0.5 * h * k1[i];
        }
        self.deriv(&xs, &mut k2);
        for i in 0..m {
            xs[i] = self.x[i] + 0.5 * h * k2[i];
        }
        self.deriv(&xs, &mut k3);
        for i in 0..m {
            xs[i] = self.x[i] + h * k3[i];
        }
        self.deriv(&xs, &mut k4);
        for i in 0..m {
            self.x[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
        }
        (self.k1, self.k2, self.k3, self.k4, self.xs) = (k1, k2, k3, k4, xs);
    }

    /// Smooth friction at the motor: viscous plus tanh-regularised Coulomb, so the integrator
    /// sees no discontinuity at zero speed and `F(v) v >= 0` (friction never adds energy).
    fn friction(&self, i: usize, v_motor: f64) -> f64 {
        let c = if self.coulomb_velocity > 0.0 {
            (v_motor / self.coulomb_velocity).tanh()
        } else {
            v_motor.signum()
        };
        self.viscous[i] * v_motor + self.coulomb[i] * c
    }

    /// State derivative at `x` with the held motor torque.
    fn deriv(&mut self, x: &[f64], dx: &mut [f64]) {
        let n = self.n;
        if self.flexible {
            let (q, rest) = x.split_at(n);
            let (qd, rest) = rest.split_at(n);
            let (th, thd) = rest.split_at(n);
            for i in 0..n {
                let g = self.gear[i];
                let tau_s = self.k[i] * (th[i] / g - q[i]) + self.d[i] * (thd[i] / g - qd[i]);
                self.tau_buf[i] = tau_s;
                dx[2 * n + i] = thd[i];
                dx[3 * n + i] =
                    (self.tau_m[i] - self.friction(i, thd[i]) - tau_s / g) / self.rotor[i];
            }
            dx[..n].copy_from_slice(qd);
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

/// Converts robot-model's rotation-matrix placement to an nalgebra isometry.
pub fn se3_to_isometry(p: &robot_model::Se3) -> Isometry3<f64> {
    let rot: Matrix3<f64> = p.rot;
    Isometry3::from_parts(
        Translation3::from(p.trans),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(rot)),
    )
}
