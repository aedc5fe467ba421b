//! RDC: robot dynamics compensation, paper eq 5-7, in motor coordinates.
//!
//! Two laws, chosen by configuration:
//! - `robust`: `tau = tau_invdy + tau_rbst` with `tau_invdy = M qdd_d + C qd + F(qd) + G` from
//!   RNEA on the nominal model with the *measured* q, qd (eq 7) and
//!   `tau_rbst = -M K_rdc sat(S2 / phi)` (eq 6 with the boundary layer replacing sign). Since RNEA
//!   is affine in the acceleration, both are one call: `rnea(q, qd, qdd_d - K_rdc sat(S2 / phi))`.
//!   `S2 = (qd - qd_d) + lambda (q - q_d)`; `lambda = 0` is the paper's surface, a small positive
//!   value stops the position drift that a pure velocity surface leaves.
//! - `pid`: `tau = rnea(q, qd, qdd_d) + F + kp e + ki int(e) + kd e_dot` with e = q_d - q (the
//!   end-user variant the paper cites: a conventional tracking controller fed by KVS).
//!
//! Commands are clamped to the motor torque limits; the clamp is reported per joint.

use robot_model::{Coordinates, Data, Model, rnea};
use serde::{Deserialize, Serialize};

use crate::ConfigError;
use crate::filters::sat;

/// Most joints any supported robot has.
pub const MAX_JOINTS: usize = 6;

/// Which RDC law runs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum RdcLaw {
    /// Computed torque plus boundary-layer robust term (eq 5-7).
    Robust {
        /// K_rdc per joint [rad/s^2].
        k_rdc: Vec<f64>,
        /// Boundary-layer width per joint [rad/s].
        phi: Vec<f64>,
        /// Position weight in S2 per joint [1/s].
        lambda: Vec<f64>,
    },
    /// Computed torque plus PID on (q_d - q, qd_d - qd).
    Pid {
        kp: Vec<f64>,
        ki: Vec<f64>,
        kd: Vec<f64>,
        /// Anti-windup bound on each integral term's torque [Nm].
        i_limit: Vec<f64>,
    },
}

/// RDC configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RdcConfig {
    pub law: RdcLaw,
    /// Add the nominal friction F(qd) of the model to the computed torque.
    #[serde(default = "yes")]
    pub friction_compensation: bool,
    /// Torque limits per joint [Nm, motor side]; empty = the model's drive limits.
    #[serde(default)]
    pub torque_limits: Vec<f64>,
}

fn yes() -> bool {
    true
}

impl RdcConfig {
    /// A robust-law configuration with the same gains on all `n` joints.
    pub fn robust(n: usize, k_rdc: f64, phi: f64, lambda: f64) -> Self {
        Self {
            law: RdcLaw::Robust {
                k_rdc: vec![k_rdc; n],
                phi: vec![phi; n],
                lambda: vec![lambda; n],
            },
            friction_compensation: true,
            torque_limits: Vec::new(),
        }
    }

    /// Check the vectors' lengths against the model and their values.
    pub fn validate(&self, nv: usize) -> Result<(), ConfigError> {
        let check = |name: &'static str, v: &[f64], positive: bool| {
            if v.len() != nv {
                return Err(ConfigError::new(
                    name,
                    format!("needs {nv} values (one per joint), got {}", v.len()),
                ));
            }
            for x in v {
                let ok = x.is_finite() && if positive { *x > 0.0 } else { *x >= 0.0 };
                if !ok {
                    let want = if positive { "> 0" } else { ">= 0" };
                    return Err(ConfigError::new(
                        name,
                        format!("values must be finite and {want}, got {x}"),
                    ));
                }
            }
            Ok(())
        };
        if nv > MAX_JOINTS {
            return Err(ConfigError::new(
                "rdc",
                format!("at most {MAX_JOINTS} joints, model has {nv}"),
            ));
        }
        match &self.law {
            RdcLaw::Robust { k_rdc, phi, lambda } => {
                check("rdc.law.k_rdc", k_rdc, false)?;
                check("rdc.law.phi", phi, true)?;
                check("rdc.law.lambda", lambda, false)?;
            }
            RdcLaw::Pid {
                kp,
                ki,
                kd,
                i_limit,
            } => {
                check("rdc.law.kp", kp, false)?;
                check("rdc.law.ki", ki, false)?;
                check("rdc.law.kd", kd, false)?;
                check("rdc.law.i_limit", i_limit, false)?;
            }
        }
        if !self.torque_limits.is_empty() {
            check("rdc.torque_limits", &self.torque_limits, true)?;
        }
        Ok(())
    }
}

/// Inputs of one RDC step (slices of length nv, motor side).
#[derive(Debug, Clone, Copy)]
pub struct RdcInputs<'a> {
    pub q: &'a [f64],
    pub qd: &'a [f64],
    pub q_d: &'a [f64],
    pub qd_d: &'a [f64],
    pub qdd_d: &'a [f64],
}

/// Output of one RDC step.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RdcOutputs {
    /// Clamped torque command [Nm].
    pub tau: [f64; MAX_JOINTS],
    /// Torque before the clamp [Nm].
    pub tau_unclamped: [f64; MAX_JOINTS],
    /// Joint j hit its limit this step.
    pub saturated: [bool; MAX_JOINTS],
}

/// Error of an RDC step: the inputs were unusable; the caller commands zero torque.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RdcError {
    #[error("rdc: input `{0}` has the wrong length or a non-finite value")]
    BadInput(&'static str),
    #[error("rdc: dynamics: {0}")]
    Model(String),
}

/// The RDC law with its preallocated nominal-model workspace.
pub struct Rdc {
    cfg: RdcConfig,
    nv: usize,
    data: Data,
    tau_max: [f64; MAX_JOINTS],
    integral: [f64; MAX_JOINTS],
    acc: [f64; MAX_JOINTS],
    fric: [f64; MAX_JOINTS],
    saturation_steps: u64,
}

impl Rdc {
    pub fn new(model: &Model, cfg: RdcConfig) -> Result<Self, ConfigError> {
        let nv = model.nv();
        cfg.validate(nv)?;
        let mut tau_max = [0.0; MAX_JOINTS];
        if cfg.torque_limits.is_empty() {
            for (t, l) in tau_max.iter_mut().zip(model.torque_limits()) {
                *t = l;
            }
        } else {
            tau_max[..nv].copy_from_slice(&cfg.torque_limits);
        }
        Ok(Self {
            cfg,
            nv,
            data: Data::new(model),
            tau_max,
            integral: [0.0; MAX_JOINTS],
            acc: [0.0; MAX_JOINTS],
            fric: [0.0; MAX_JOINTS],
            saturation_steps: 0,
        })
    }

    pub fn torque_limits(&self) -> &[f64] {
        &self.tau_max[..self.nv]
    }

    /// Steps in which at least one joint was clamped.
    pub fn saturation_steps(&self) -> u64 {
        self.saturation_steps
    }

    /// Clear the PID integral (arming, mode changes).
    pub fn reset(&mut self) {
        self.integral = [0.0; MAX_JOINTS];
    }

    /// One control step of length `dt`.
    pub fn step(
        &mut self,
        model: &Model,
        dt: f64,
        inp: &RdcInputs,
        out: &mut RdcOutputs,
    ) -> Result<(), RdcError> {
        let n = self.nv;
        for (name, v) in [
            ("q", inp.q),
            ("qd", inp.qd),
            ("q_d", inp.q_d),
            ("qd_d", inp.qd_d),
            ("qdd_d", inp.qdd_d),
        ] {
            if v.len() != n || !v.iter().all(|x| x.is_finite()) {
                return Err(RdcError::BadInput(name));
            }
        }
        let mut extra = [0.0; MAX_JOINTS];
        match &self.cfg.law {
            RdcLaw::Robust { k_rdc, phi, lambda } => {
                for j in 0..n {
                    let s2 = (inp.qd[j] - inp.qd_d[j]) + lambda[j] * (inp.q[j] - inp.q_d[j]);
                    self.acc[j] = inp.qdd_d[j] - k_rdc[j] * sat(s2, phi[j]);
                }
            }
            RdcLaw::Pid {
                kp,
                ki,
                kd,
                i_limit,
            } => {
                for j in 0..n {
                    self.acc[j] = inp.qdd_d[j];
                    let e = inp.q_d[j] - inp.q[j];
                    let ed = inp.qd_d[j] - inp.qd[j];
                    if ki[j] > 0.0 {
                        let lim = i_limit[j] / ki[j];
                        self.integral[j] = (self.integral[j] + e * dt).clamp(-lim, lim);
                    }
                    extra[j] = kp[j] * e + ki[j] * self.integral[j] + kd[j] * ed;
                }
            }
        }
        let tau = rnea(
            model,
            &mut self.data,
            inp.q,
            inp.qd,
            &self.acc[..n],
            Coordinates::Motor,
        )
        .map_err(|e| RdcError::Model(e.to_string()))?;
        if self.cfg.friction_compensation {
            model
                .friction(inp.qd, Coordinates::Motor, &mut self.fric[..n])
                .map_err(|e| RdcError::Model(e.to_string()))?;
        }
        let mut any = false;
        for j in 0..n {
            let f = if self.cfg.friction_compensation {
                self.fric[j]
            } else {
                0.0
            };
            let t = tau[j] + f + extra[j];
            let lim = self.tau_max[j];
            out.tau_unclamped[j] = t;
            out.tau[j] = t.clamp(-lim, lim);
            out.saturated[j] = t.abs() > lim;
            any |= out.saturated[j];
        }
        for j in n..MAX_JOINTS {
            out.tau[j] = 0.0;
            out.tau_unclamped[j] = 0.0;
            out.saturated[j] = false;
        }
        if any {
            self.saturation_steps += 1;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use robot_model::aba;

    fn m16() -> Model {
        Model::from_robot_dir(robot_model::robot_dir("m16ib20")).unwrap()
    }

    /// Track a smooth reference on the nominal model itself (ABA as the plant, explicit Euler at
    /// 1 kHz with 10 substeps) and return the worst position error after `settle` seconds.
    fn track(cfg: RdcConfig, seconds: f64, settle: f64) -> (f64, u64) {
        let model = m16();
        let mut rdc = Rdc::new(&model, cfg).unwrap();
        let mut plant = Data::new(&model);
        let n = model.nv();
        let mut q0 = [0.0; 6];
        model
            .link_to_motor(&[0.0, 0.3, -0.2, 0.0, 0.5, 0.0], &mut q0)
            .unwrap();
        let mut q = q0.to_vec();
        q[1] += 0.5; // start off the reference
        let mut qd = vec![0.0; n];
        let mut out = RdcOutputs::default();
        let dt = 0.001;
        let mut worst = 0.0f64;
        let steps = (seconds / dt) as usize;
        for k in 0..steps {
            let t = k as f64 * dt;
            let mut q_d = [0.0; 6];
            let mut qd_d = [0.0; 6];
            let mut qdd_d = [0.0; 6];
            for j in 0..n {
                let w = 2.0 + j as f64 * 0.3;
                let a = 2.0;
                q_d[j] = q0[j] + a * (w * t).sin();
                qd_d[j] = a * w * (w * t).cos();
                qdd_d[j] = -a * w * w * (w * t).sin();
            }
            rdc.step(
                &model,
                dt,
                &RdcInputs {
                    q: &q,
                    qd: &qd,
                    q_d: &q_d[..n],
                    qd_d: &qd_d[..n],
                    qdd_d: &qdd_d[..n],
                },
                &mut out,
            )
            .unwrap();
            for _ in 0..10 {
                let qdd = aba(
                    &model,
                    &mut plant,
                    &q,
                    &qd,
                    &out.tau[..n],
                    Coordinates::Motor,
                )
                .unwrap()
                .clone();
                // Frictionless rigid plant: exactly the nominal model without F.
                for j in 0..n {
                    qd[j] += qdd[j] * dt / 10.0;
                    q[j] += qd[j] * dt / 10.0;
                }
            }
            if t >= settle {
                for j in 0..n {
                    worst = worst.max((q[j] - q_d[j]).abs());
                }
            }
        }
        (worst, rdc.saturation_steps())
    }

    #[test]
    fn robust_law_converges_on_the_nominal_model() {
        let mut cfg = RdcConfig::robust(6, 200.0, 1.0, 20.0);
        // The plant in this test has no friction; compensating it would be a model error.
        cfg.friction_compensation = false;
        let (worst, sat_steps) = track(cfg, 2.0, 1.0);
        assert!(worst < 1e-2, "worst motor-side error {worst} rad");
        assert_eq!(sat_steps, 0);
    }

    #[test]
    fn pid_law_converges_on_the_nominal_model() {
        let cfg = RdcConfig {
            law: RdcLaw::Pid {
                kp: vec![2.0; 6],
                ki: vec![1.0; 6],
                kd: vec![0.05; 6],
                i_limit: vec![0.2; 6],
            },
            friction_compensation: false,
            torque_limits: Vec::new(),
        };
        let (worst, _) = track(cfg, 2.0, 1.0);
        assert!(worst < 2e-2, "worst motor-side error {worst} rad");
    }

    #[test]
    fn robust_term_is_zero_on_the_surface_and_torque_is_rnea() {
        let model = m16();
        let mut rdc = Rdc::new(&model, RdcConfig::robust(6, 100.0, 0.5, 10.0)).unwrap();
        let mut data = Data::new(&model);
        let q = [0.1, 20.0, -10.0, 1.0, 15.0, 0.0];
        let qd = [1.0, -2.0, 0.5, 0.0, 1.0, -1.0];
        let qdd = [10.0, -5.0, 3.0, 0.0, 0.0, 2.0];
        let mut out = RdcOutputs::default();
        rdc.step(
            &model,
            0.001,
            &RdcInputs {
                q: &q,
                qd: &qd,
                q_d: &q,
                qd_d: &qd,
                qdd_d: &qdd,
            },
            &mut out,
        )
        .unwrap();
        let tau = rnea(&model, &mut data, &q, &qd, &qdd, Coordinates::Motor).unwrap();
        let mut fr = [0.0; 6];
        model.friction(&qd, Coordinates::Motor, &mut fr).unwrap();
        for j in 0..6 {
            assert!((out.tau_unclamped[j] - (tau[j] + fr[j])).abs() < 1e-12);
        }
    }

    #[test]
    fn clamp_is_reported_and_limits_hold() {
        let model = m16();
        let mut rdc = Rdc::new(&model, RdcConfig::robust(6, 0.0, 1.0, 0.0)).unwrap();
        let mut q = [0.0; 6];
        model
            .link_to_motor(&[0.0, 0.3, -0.2, 0.0, 0.5, 0.0], &mut q)
            .unwrap();
        let z = [0.0; 6];
        let huge = [1e5, -1e5, 1e5, 0.0, 0.0, 0.0];
        let mut out = RdcOutputs::default();
        rdc.step(
            &model,
            0.001,
            &RdcInputs {
                q: &q,
                qd: &z,
                q_d: &q,
                qd_d: &z,
                qdd_d: &huge,
            },
            &mut out,
        )
        .unwrap();
        let lim = rdc.torque_limits().to_vec();
        for j in 0..3 {
            assert!(out.saturated[j], "joint {j}");
            assert_eq!(out.tau[j].abs(), lim[j]);
            assert!(out.tau_unclamped[j].abs() > lim[j]);
        }
        assert_eq!(rdc.saturation_steps(), 1);
        // Bad input is an error naming the input, not a panic.
        let short = [0.0; 5];
        let err = rdc
            .step(
                &model,
                0.001,
                &RdcInputs {
                    q: &short,
                    qd: &z,
                    q_d: &q,
                    qd_d: &z,
                    qdd_d: &z,
                },
                &mut out,
            )
            .unwrap_err();
        assert_eq!(err, RdcError::BadInput("q"));
    }

    #[test]
    fn config_errors_name_the_field() {
        let cfg = RdcConfig::robust(5, 1.0, 1.0, 1.0);
        assert_eq!(cfg.validate(6).unwrap_err().field, "rdc.law.k_rdc");
        let cfg = RdcConfig::robust(6, 1.0, 0.0, 1.0);
        assert_eq!(cfg.validate(6).unwrap_err().field, "rdc.law.phi");
        let parsed: RdcConfig = toml::from_str(
            "[law]\nkind = \"pid\"\nkp = [1.0]\nki = [0.0]\nkd = [0.1]\ni_limit = [0.0]\n",
        )
        .unwrap();
        assert!(parsed.validate(1).is_ok());
        assert!(parsed.friction_compensation);
    }
}
