//! Bench scenario files (`scenarios/*.toml` at the repo root).
//!
//! A bench scenario names the crates' own configuration files (paths relative to the scenario
//! file) and adds what the bench itself needs: duration, default topology, metric parameters and
//! the bounds a run must meet.
//!
//! ```toml
//! description = "6-DOF constrained optimal KVS (Fig 12)"
//! topology = "hil"                # default topology: "sim" or "hil"
//! duration_s = 10.0
//! plant = "../sim-plant/scenarios/m16ib_swinging.toml"
//! controller = "../controller/configs/m16ib_constrained.toml"
//! bridge = "../hil-bridge/configs/m16ib_vcan.toml"   # hil only
//!
//! [metrics]                       # optional, see report::MetricParams
//! convergence_threshold_m = 0.01
//! approach_radius_m = 0.1
//!
//! [bounds]                        # optional; each one checked when present
//! max_convergence_time_s = 3.0
//! max_steady_rms_position_m = 0.005
//! ```

use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::report::{MetricParams, Metrics};

/// Which processes a bench runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Topology {
    /// controller <-LCM-> sim-plant, in a fresh network namespace.
    Sim,
    /// controller <-LCM-> hil-bridge <-vcan-> virtual-drives, where vcan exists (UML guest
    /// when the host kernel lacks it).
    Hil,
}

impl Topology {
    pub fn name(self) -> &'static str {
        match self {
            Topology::Sim => "sim",
            Topology::Hil => "hil",
        }
    }
}

#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MetricsSection {
    pub convergence_threshold_m: Option<f64>,
    pub approach_radius_m: Option<f64>,
}

/// Bounds a run must meet; absent ones are not checked.
#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Bounds {
    pub max_convergence_time_s: Option<f64>,
    pub max_steady_rms_position_m: Option<f64>,
    pub max_steady_rms_orientation_rad: Option<f64>,
    /// Upper bound on the worst torque excess [%] of the RDC demand (constrained KVS, Fig 12).
    pub max_torque_excess_percent: Option<f64>,
    /// Lower bound on the peak |tau| / limit of any joint (the saturating case, Fig 8: >= 1).
    pub min_peak_torque_ratio: Option<f64>,
    /// Approach angle to x [deg] bounds (Fig 7).
    pub max_approach_angle_deg: Option<f64>,
    pub min_approach_angle_deg: Option<f64>,
    /// Seq gaps in the log plus messages the recorder lost at its socket.
    pub max_dropped_messages: Option<u64>,
    pub max_undecodable_messages: Option<u64>,
    /// A hil run must meet the timing goals against its guest's floor (`report::timing`).
    pub timing_goals: Option<bool>,
    pub max_qp_fallbacks: Option<i64>,
    /// Require the run to converge (default true when `max_convergence_time_s` is set).
    pub must_converge: Option<bool>,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
struct File {
    description: String,
    topology: Topology,
    duration_s: f64,
    plant: PathBuf,
    controller: Option<PathBuf>,
    bridge: Option<PathBuf>,
    #[serde(default)]
    metrics: MetricsSection,
    #[serde(default)]
    bounds: Bounds,
}

/// A loaded bench scenario; its paths are resolved against the scenario file's directory.
#[derive(Debug, Clone, PartialEq)]
pub struct BenchScenario {
    pub name: String,
    pub source: PathBuf,
    pub description: String,
    pub topology: Topology,
    pub duration_s: f64,
    pub plant: PathBuf,
    pub controller: Option<PathBuf>,
    pub bridge: Option<PathBuf>,
    pub metrics: MetricsSection,
    pub bounds: Bounds,
}

/// A scenario file that could not be used; names the file and the field.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    #[error("{}: {source}", path.display())]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}: {detail}", path.display())]
    Parse { path: PathBuf, detail: String },
    #[error("{}: field `{field}`: {detail}", path.display())]
    Field {
        path: PathBuf,
        field: &'static str,
        detail: String,
    },
}

impl BenchScenario {
    /// Loads and validates a scenario file.
    pub fn load(path: &Path) -> Result<Self, ScenarioError> {
        let text = std::fs::read_to_string(path).map_err(|source| ScenarioError::Read {
            path: path.to_owned(),
            source,
        })?;
        Self::parse(&text, path)
    }

    /// Parses `text` as if read from `path` (relative paths resolve against its directory).
    pub fn parse(text: &str, path: &Path) -> Result<Self, ScenarioError> {
        let f: File = toml::from_str(text).map_err(|e| ScenarioError::Parse {
            path: path.to_owned(),
            detail: e.to_string(),
        })?;
        let field = |field, detail: String| ScenarioError::Field {
            path: path.to_owned(),
            field,
            detail,
        };
        if !(f.duration_s.is_finite() && f.duration_s > 0.0 && f.duration_s <= 3600.0) {
            return Err(field(
                "duration_s",
                format!("must be in (0, 3600] s, got {}", f.duration_s),
            ));
        }
        for (name, v) in [
            (
                "metrics.convergence_threshold_m",
                f.metrics.convergence_threshold_m,
            ),
            ("metrics.approach_radius_m", f.metrics.approach_radius_m),
        ] {
            if let Some(v) = v.filter(|v| !(v.is_finite() && *v > 0.0)) {
                return Err(field(name, format!("must be positive, got {v}")));
            }
        }
        let dir = path.parent().unwrap_or(Path::new("."));
        let name = path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "scenario".into());
        Ok(Self {
            name,
            source: path.to_owned(),
            description: f.description,
            topology: f.topology,
            duration_s: f.duration_s,
            plant: dir.join(f.plant),
            controller: f.controller.map(|p| dir.join(p)),
            bridge: f.bridge.map(|p| dir.join(p)),
            metrics: f.metrics,
            bounds: f.bounds,
        })
    }

    /// URDF and drives.toml of the plant scenario's `[robot]` section, resolved.
    pub fn robot_files(&self) -> Result<(PathBuf, PathBuf), ScenarioError> {
        let text = std::fs::read_to_string(&self.plant).map_err(|source| ScenarioError::Read {
            path: self.plant.clone(),
            source,
        })?;
        let v: toml::Table = toml::from_str(&text).map_err(|e| ScenarioError::Parse {
            path: self.plant.clone(),
            detail: e.to_string(),
        })?;
        let get = |field: &'static str, key: &str| {
            v.get("robot")
                .and_then(|r| r.get(key))
                .and_then(|x| x.as_str())
                .map(PathBuf::from)
                .ok_or_else(|| ScenarioError::Field {
                    path: self.plant.clone(),
                    field,
                    detail: "missing or not a string".into(),
                })
        };
        let dir = self.plant.parent().unwrap_or(Path::new("."));
        Ok((
            dir.join(get("robot.urdf", "urdf")?),
            dir.join(get("robot.drives", "drives")?),
        ))
    }

    /// Metric parameters: torque limits of the plant's robot, thresholds from `[metrics]`.
    pub fn metric_params(&self) -> Result<MetricParams, ScenarioError> {
        let (urdf, drives) = self.robot_files()?;
        let torque_limits =
            crate::report::torque_limits(&urdf, &drives).map_err(|e| ScenarioError::Field {
                path: self.plant.clone(),
                field: "robot",
                detail: e.to_string(),
            })?;
        let d = MetricParams::default();
        Ok(MetricParams {
            torque_limits,
            convergence_threshold_m: self
                .metrics
                .convergence_threshold_m
                .unwrap_or(d.convergence_threshold_m),
            approach_radius_m: self
                .metrics
                .approach_radius_m
                .unwrap_or(d.approach_radius_m),
        })
    }
}

impl Bounds {
    /// Every bound `m` violates, as readable lines; empty when the run passes.
    pub fn check(&self, m: &Metrics) -> Vec<String> {
        let mut v = Vec::new();
        let tr = m.tracking.as_ref();
        let must_converge = self
            .must_converge
            .unwrap_or(self.max_convergence_time_s.is_some());
        match (tr, tr.and_then(|t| t.convergence_time_s)) {
            (None, _) if must_converge || self.max_steady_rms_position_m.is_some() => {
                v.push("no tracking error in the log (HIL_KVS_REFERENCE missing)".into())
            }
            (Some(_), None) if must_converge => v.push("tracking did not converge".into()),
            (Some(_), Some(c)) => {
                if let Some(b) = self.max_convergence_time_s.filter(|b| c > *b) {
                    v.push(format!("convergence time {c:.3} s > {b} s"));
                }
            }
            _ => {}
        }
        if let Some(t) = tr {
            if let Some(b) = self
                .max_steady_rms_position_m
                .filter(|b| !t.steady_rms_position_m.is_some_and(|x| x <= *b))
            {
                v.push(format!(
                    "steady RMS position error {:?} m not <= {b} m",
                    t.steady_rms_position_m
                ));
            }
            if let Some(b) = self
                .max_steady_rms_orientation_rad
                .filter(|b| !t.steady_rms_orientation_rad.is_some_and(|x| x <= *b))
            {
                v.push(format!(
                    "steady RMS orientation error {:?} rad not <= {b} rad",
                    t.steady_rms_orientation_rad
                ));
            }
            let a = t.approach_angle_deg;
            if let Some(b) = self.max_approach_angle_deg
                && !a.is_some_and(|a| a <= b)
            {
                v.push(format!("approach angle {a:?} deg not <= {b} deg"));
            }
            if let Some(b) = self.min_approach_angle_deg
                && !a.is_some_and(|a| a >= b)
            {
                v.push(format!("approach angle {a:?} deg not >= {b} deg"));
            }
        }
        let tq = m.torque.as_ref();
        if let Some(b) = self.max_torque_excess_percent {
            match tq {
                Some(t) if t.worst_excess_percent > b => v.push(format!(
                    "worst torque excess {:.2} % (joint {}) > {b} %",
                    t.worst_excess_percent,
                    t.worst_joint.map_or(0, |j| j + 1)
                )),
                None => v.push("no torque metrics (torque samples or limits missing)".into()),
                _ => {}
            }
        }
        if let Some(b) = self.min_peak_torque_ratio {
            let peak = tq.and_then(|t| t.peak_ratio.iter().copied().reduce(f64::max));
            if !peak.is_some_and(|p| p >= b) {
                v.push(format!("peak |tau|/limit {peak:?} not >= {b}"));
            }
        }
        // Seq gaps in the log plus what the recorder saw the kernel drop.
        let lost = m.recorder.map_or(0, |r| r.dropped());
        if let Some(b) = self
            .max_dropped_messages
            .filter(|b| m.dropped_messages + lost > *b)
        {
            v.push(format!(
                "{} dropped messages ({} seq gaps, {lost} lost at the recorder) > {b}",
                m.dropped_messages + lost,
                m.dropped_messages
            ));
        }
        if self.timing_goals == Some(true) {
            match &m.timing {
                Some(t) => v.extend(t.unmet().into_iter().map(|g| format!("timing goal: {g}"))),
                None => v.push("timing goals: no floor or bridge stats in the run".into()),
            }
        }
        if let Some(b) = self
            .max_undecodable_messages
            .filter(|b| m.undecodable_messages > *b)
        {
            v.push(format!(
                "{} undecodable messages > {b}",
                m.undecodable_messages
            ));
        }
        if let Some(b) = self.max_qp_fallbacks {
            let f = m.controller.as_ref().map_or(0, |c| c.qp_fallbacks);
            if f > b {
                v.push(format!("{f} QP fallbacks > {b}"));
            }
        }
        v
    }
}
