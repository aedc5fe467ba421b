//! The `Controller` core: VSDC + KVS (Jacobian or constrained optimal) + RDC, stepped at 1 kHz.
//!
//! One `step(now, &inputs, &mut outputs)` per control period, allocation-free after
//! [`Controller::new`]: forward kinematics of the measured joints gives the camera pose for
//! VSDC; the tailored Jacobian KVS always produces the J4-J6 reference (wrist IK) and, with
//! `kvs_law = "jacobian"`, J1-J3 too; with `kvs_law = "optimal"` J1-J3 come from the eq 10-13 QP,
//! fed at each fused measurement with the VSDC prediction over the next vision period. The
//! conversion of that prediction to joint space (arm IK per point) and M, C, G of the simplified
//! J1-J3 model run with the QP ([`ArmHorizon`], on the worker thread in real time), not in the
//! 1 kHz step.

use nalgebra::{Isometry3, Rotation3, Translation3, UnitQuaternion, Vector3};
use robot_model::{
    AnthropomorphicArm, Coordinates, Data, FrameId, Model, SimplifiedArm, forward_kinematics,
};
use serde::{Deserialize, Serialize};

use crate::ConfigError;
use crate::kvs::jacobian::{JacobianKvs, JacobianKvsConfig, KvsHold, KvsReference};
use crate::kvs::optimal::{
    FrozenModel, HorizonMap, KvsReference3, MAX_HORIZON, OptimalKvs, OptimalKvsConfig,
    OptimalKvsCounters, ReferenceSource,
};
use crate::rdc::{Rdc, RdcConfig, RdcInputs, RdcOutputs};
use crate::vsdc::{
    CameraMeasurement, MeasurementOutcome, PredictedPoint, TargetEstimate, Vsdc, VsdcConfig,
    VsdcCounters, VsdcInputs,
};

/// Which KVS law generates the J1-J3 reference.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum KvsLaw {
    #[default]
    Jacobian,
    Optimal,
}

/// Whole-controller configuration (one TOML table per law).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControllerConfig {
    /// Control period [s].
    #[serde(default = "default_dt")]
    pub dt: f64,
    #[serde(default)]
    pub kvs_law: KvsLaw,
    /// Frame of the eye-in-hand camera in the model.
    #[serde(default = "default_camera")]
    pub camera_frame: String,
    /// Solve the QP on a worker thread (real time) instead of inline (lockstep).
    #[serde(default)]
    pub threaded_qp: bool,
    /// J4-J6 angles [motor rad] at which the simplified J1-J3 model is frozen.
    #[serde(default)]
    pub frozen_wrist: [f64; 3],
    #[serde(default)]
    pub vsdc: VsdcConfig,
    #[serde(default)]
    pub jacobian: JacobianKvsConfig,
    #[serde(default)]
    pub optimal: OptimalKvsConfig,
    pub rdc: RdcConfig,
}

fn default_dt() -> f64 {
    0.001
}

fn default_camera() -> String {
    "camera".into()
}

impl ControllerConfig {
    /// Defaults with the given RDC law.
    pub fn with_rdc(rdc: RdcConfig) -> Self {
        Self {
            dt: default_dt(),
            kvs_law: KvsLaw::Jacobian,
            camera_frame: default_camera(),
            threaded_qp: false,
            frozen_wrist: [0.0; 3],
            vsdc: VsdcConfig::default(),
            jacobian: JacobianKvsConfig::default(),
            optimal: OptimalKvsConfig::default(),
            rdc,
        }
    }

    /// Parse TOML text; errors name the source and the field.
    pub fn from_toml(text: &str, source: &str) -> Result<Self, ConfigError> {
        toml::from_str(text).map_err(|e| ConfigError::new("controller", format!("{source}: {e}")))
    }

    /// Cross-field checks (each law validates its own table when built).
    pub fn validate(&self) -> Result<(), ConfigError> {
        if !(self.dt.is_finite() && self.dt > 0.0) {
            return Err(ConfigError::new(
                "dt",
                format!("must be finite and > 0, got {}", self.dt),
            ));
        }
        for (name, v) in [("vsdc.dt", self.vsdc.dt), ("optimal.dt", self.optimal.dt)] {
            if (v - self.dt).abs() > 1e-12 {
                return Err(ConfigError::new(
                    name,
                    format!("must equal dt = {}, got {v}", self.dt),
                ));
            }
        }
        Ok(())
    }
}

/// Inputs of one control step (motor side).
#[derive(Debug, Clone, Copy, Default)]
pub struct ControllerInputs {
    pub q: [f64; 6],
    pub qd: [f64; 6],
    pub measurement: Option<CameraMeasurement>,
}

/// Outputs of one control step.
#[derive(Debug, Clone, Copy, Default)]
pub struct ControllerOutputs {
    pub rdc: RdcOutputs,
    pub estimate: TargetEstimate,
    pub reference: KvsReference,
    /// Source of the J1-J3 reference when the optimal law runs.
    pub optimal_source: Option<ReferenceSource>,
    /// RDC refused the inputs; `rdc.tau` is zero.
    pub fault: bool,
}

/// The wired controller. See the module docs.
pub struct Controller {
    cfg: ControllerConfig,
    model: Model,
    data: Data,
    camera: FrameId,
    vsdc: Vsdc,
    jac: JacobianKvs,
    optimal: Option<OptimalKvs>,
    rdc: Rdc,
    step_index: i64,
    horizon: [PredictedPoint; MAX_HORIZON],
    ref3: KvsReference3,
}

/// The 6-DOF [`HorizonMap`]: the wrist-point target of each predicted point to J1-J3 by the arm
/// IK, its velocity through the wrist-point Jacobian, and M, C, G of the simplified J1-J3 model
/// (J4-J6 frozen) at the measured state.
pub struct ArmHorizon {
    arm: AnthropomorphicArm,
    simp: SimplifiedArm,
}

impl HorizonMap for ArmHorizon {
    fn map(
        &mut self,
        points: &[PredictedPoint],
        q: &Vector3<f64>,
        qd: &Vector3<f64>,
        q_tgt: &mut [Vector3<f64>],
        qd_tgt: &mut [Vector3<f64>],
    ) -> Option<FrozenModel> {
        for ((p, qt), qdt) in points.iter().zip(q_tgt.iter_mut()).zip(qd_tgt.iter_mut()) {
            let a = self.arm.arm_ik(&p.position, Coordinates::Motor).ok()?;
            let q6 = [a[0], a[1], a[2], 0.0, 0.0, 0.0];
            *qt = Vector3::new(a[0], a[1], a[2]);
            let j = self.arm.wrist_jacobian(&q6, Coordinates::Motor).ok()?;
            *qdt = j.lu().solve(&p.velocity)?;
        }
        let d = self
            .simp
            .compute(
                &[q[0], q[1], q[2]],
                &[qd[0], qd[1], qd[2]],
                Coordinates::Motor,
            )
            .ok()?;
        Some(FrozenModel {
            m: d.m,
            c: d.c,
            g: d.g,
        })
    }
}

impl Controller {
    pub fn new(model: Model, cfg: ControllerConfig) -> Result<Self, ConfigError> {
        cfg.validate()?;
        if model.nv() != 6 {
            return Err(ConfigError::new(
                "model",
                format!(
                    "the 6-DOF controller needs 6 joints, model has {}",
                    model.nv()
                ),
            ));
        }
        let camera = model
            .frame_id(&cfg.camera_frame)
            .map_err(|e| ConfigError::new("camera_frame", e.to_string()))?;
        let vsdc = Vsdc::new(cfg.vsdc.clone())?;
        let jac = JacobianKvs::new(&model, cfg.jacobian.clone())?;
        let rdc = Rdc::new(&model, cfg.rdc.clone())?;
        let optimal = match cfg.kvs_law {
            KvsLaw::Jacobian => None,
            KvsLaw::Optimal => {
                let simp = SimplifiedArm::new(&model, &cfg.frozen_wrist, Coordinates::Motor)
                    .map_err(|e| ConfigError::new("frozen_wrist", e.to_string()))?;
                let map = ArmHorizon {
                    arm: jac.arm().clone(),
                    simp,
                };
                Some(OptimalKvs::with_map(
                    cfg.optimal.clone(),
                    cfg.threaded_qp,
                    Box::new(map),
                )?)
            }
        };
        Ok(Self {
            data: Data::new(&model),
            model,
            camera,
            vsdc,
            jac,
            optimal,
            rdc,
            step_index: 0,
            horizon: [PredictedPoint::default(); MAX_HORIZON],
            ref3: KvsReference3::default(),
            cfg,
        })
    }

    pub fn model(&self) -> &Model {
        &self.model
    }

    pub fn config(&self) -> &ControllerConfig {
        &self.cfg
    }

    pub fn rdc(&self) -> &Rdc {
        &self.rdc
    }

    /// The target estimator's counters (fused, invalid, gated, re-acquired frames, ...): how
    /// many frames the estimate really used, which `camera_used` at the edge does not say.
    pub fn vsdc_counters(&self) -> VsdcCounters {
        self.vsdc.counters()
    }

    pub fn optimal_counters(&self) -> Option<OptimalKvsCounters> {
        self.optimal.as_ref().map(|o| o.counters())
    }

    /// The optimal law's J1-J3 reference of the last step (with its plan feedforward), or None
    /// under the Jacobian law.
    pub fn optimal_reference(&self) -> Option<&KvsReference3> {
        self.optimal.as_ref().map(|_| &self.ref3)
    }

    /// Solve time of the newest QP plan the optimal law received [s]; `None` for the Jacobian
    /// law. For the binary's controller status.
    pub fn optimal_last_solve_time(&self) -> Option<f64> {
        self.optimal.as_ref().map(|_| self.ref3.last_solve_time)
    }

    /// Interior-point iterations of the newest QP plan the optimal law received (0 before the
    /// first); `None` for the Jacobian law. For the binary's controller status.
    pub fn optimal_last_iterations(&self) -> Option<u32> {
        self.optimal.as_ref().map(|o| o.last_iterations())
    }

    /// Pose of the camera in the world for motor angles `q`.
    pub fn camera_pose(&mut self, q: &[f64; 6]) -> Option<Isometry3<f64>> {
        forward_kinematics(&self.model, &mut self.data, q, Coordinates::Motor).ok()?;
        let p = self.data.frame_placement(self.camera);
        let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(p.rot));
        Some(Isometry3::from_parts(Translation3::from(p.trans), rot))
    }

    /// One control step at `now_us`.
    pub fn step(&mut self, now_us: i64, inp: &ControllerInputs, out: &mut ControllerOutputs) {
        let dt = self.cfg.dt;
        let finite = inp.q.iter().chain(inp.qd.iter()).all(|v| v.is_finite());
        let pose = if finite {
            self.camera_pose(&inp.q)
        } else {
            None
        };
        let Some(pose) = pose else {
            out.fault = true;
            out.rdc = RdcOutputs::default();
            return;
        };
        self.vsdc.step(
            now_us,
            &VsdcInputs {
                camera_pose: pose,
                measurement: inp.measurement,
            },
            &mut out.estimate,
        );
        self.jac
            .step(dt, &inp.q, &inp.qd, &out.estimate, &mut out.reference);
        out.optimal_source = None;
        if let Some(kvs) = &mut self.optimal {
            let c = kvs.config();
            let n = c.horizon + c.plan_lead_steps;
            let fused =
                out.estimate.outcome == MeasurementOutcome::Fused && !out.estimate.stop_approaching;
            if fused {
                self.vsdc.predict_horizon(&mut self.horizon[..n]);
            }
            kvs.step_points(
                self.step_index,
                Vector3::new(inp.q[0], inp.q[1], inp.q[2]),
                Vector3::new(inp.qd[0], inp.qd[1], inp.qd[2]),
                fused.then_some(&self.horizon[..n]),
                &mut self.ref3,
            );
            if out.reference.hold == KvsHold::None || out.reference.hold == KvsHold::Singular {
                for j in 0..3 {
                    out.reference.q_d[j] = self.ref3.q_d[j];
                    out.reference.qd_d[j] = self.ref3.qd_d[j];
                    out.reference.qdd_d[j] = self.ref3.qdd_d[j];
                }
            } else {
                // Blind or no target: the Jacobian law's hold, and the plan restarts from here.
                let q3 = Vector3::new(
                    out.reference.q_d[0],
                    out.reference.q_d[1],
                    out.reference.q_d[2],
                );
                let qd3 = Vector3::new(
                    out.reference.qd_d[0],
                    out.reference.qd_d[1],
                    out.reference.qd_d[2],
                );
                kvs.reset(q3, qd3);
            }
            out.optimal_source = Some(self.ref3.source);
        }
        self.step_index += 1;
        let r = &out.reference;
        let res = self.rdc.step(
            &self.model,
            dt,
            &RdcInputs {
                q: &inp.q,
                qd: &inp.qd,
                q_d: &r.q_d,
                qd_d: &r.qd_d,
                qdd_d: &r.qdd_d,
            },
            &mut out.rdc,
        );
        out.fault = res.is_err();
        if out.fault {
            out.rdc = RdcOutputs::default();
        }
    }
}

#[cfg(test)]
mod tests;
