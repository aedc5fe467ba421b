//! Scenario file: everything one simulated run needs, in TOML.
//!
//! Paths inside the file are relative to the file itself, so a scenario and its robot
//! description can move together. Every error names the file and the field.

use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::ConfigError;
use crate::camera::CameraConfig;
use crate::target::{BeaconConfig, SwingConfig, finite_all, positive};

/// A whole run.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    /// Seed of every random source (camera noise, drops); same seed, same run.
    #[serde(default)]
    pub seed: u64,
    /// Robot description.
    pub robot: RobotConfig,
    /// Plant physics beyond the nominal model.
    #[serde(default)]
    pub plant: PlantConfig,
    /// Initial state.
    #[serde(default)]
    pub initial: InitialState,
    /// Moving target.
    #[serde(deserialize_with = "target_by_kind")]
    pub target: TargetConfig,
    /// Vision sensor.
    #[serde(default)]
    pub camera: CameraConfig,
}

/// Robot description files.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotConfig {
    /// URDF file (relative to the scenario file).
    pub urdf: PathBuf,
    /// Drive parameters TOML (gear ratios, rotor inertia, limits, friction, encoders); relative
    /// to the scenario file. Absent: robot-model's default next to the URDF.
    #[serde(default)]
    pub drives: Option<PathBuf>,
}

/// Physics the plant has and the controller's model may lack.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlantConfig {
    /// Integrator substeps inside each step (10 gives 10 kHz at a 1 ms step).
    #[serde(default = "default_substeps")]
    pub substeps: u32,
    /// How the link dynamics are evaluated in the substeps.
    #[serde(default)]
    pub integrator: Integrator,
    /// Joint flexibility of indirect drives; absent for direct drives (rigid joints).
    #[serde(default)]
    pub flex: Option<FlexConfig>,
    /// Deliberate differences from the nominal model.
    #[serde(default)]
    pub errors: PlantErrors,
    /// Viscous friction the plant adds to the drive file's, per joint, motor side [Nm s/rad];
    /// empty means none. The controller's model does not know it.
    #[serde(default)]
    pub viscous_friction: Vec<f64>,
    /// Coulomb friction the plant adds to the drive file's, per joint, motor side [Nm].
    #[serde(default)]
    pub coulomb_friction: Vec<f64>,
    /// Cut-off of the drive's first-order velocity filter on encoder differences [Hz].
    #[serde(default = "default_velocity_filter")]
    pub velocity_filter_hz: f64,
    /// A command older than this gives zero torque [ms].
    #[serde(default = "default_timeout")]
    pub command_timeout_ms: f64,
    /// Motor speed at which Coulomb friction reaches 76 % (tanh(1)) of its level [rad/s];
    /// smooths the sign function so the integrator sees no jump at zero speed.
    #[serde(default = "default_coulomb_velocity")]
    pub coulomb_velocity: f64,
}

fn default_coulomb_velocity() -> f64 {
    0.5
}

fn default_substeps() -> u32 {
    10
}
fn default_velocity_filter() -> f64 {
    250.0
}
fn default_timeout() -> f64 {
    5.0
}

/// Evaluation of the rigid-body dynamics inside the RK4 substeps.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Integrator {
    /// Full articulated-body algorithm at every RK4 stage (4 per substep): exact, slowest.
    #[default]
    Exact,
    /// M(q)^-1 and C(q, qd) qd + G(q) evaluated once per step at the predicted mid-step pose
    /// and held over the substeps, which still resolve the fast spring, rotor and friction
    /// dynamics exactly. Link poses move ~1e-3 rad per 1 ms, so the held terms change by
    /// ~1e-3 relative; about 15x faster for the 6-DOF arm.
    FrozenInertia,
}

impl Default for PlantConfig {
    fn default() -> Self {
        Self {
            substeps: default_substeps(),
            integrator: Integrator::default(),
            flex: None,
            errors: PlantErrors::default(),
            viscous_friction: Vec::new(),
            coulomb_friction: Vec::new(),
            velocity_filter_hz: default_velocity_filter(),
            command_timeout_ms: default_timeout(),
            coulomb_velocity: default_coulomb_velocity(),
        }
    }
}

/// Two-mass motor-link model per joint: the gearbox is a spring-damper between the motor (seen
/// through the gear) and the link.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FlexConfig {
    /// Joint stiffness k, link side [Nm/rad], one per joint.
    pub stiffness: Vec<f64>,
    /// Joint damping, link side [Nm s/rad], one per joint.
    pub damping: Vec<f64>,
}

/// Plant-vs-model errors, so that robustness can be tested. Percent of the nominal value.
#[derive(Debug, Clone, PartialEq, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlantErrors {
    /// Extra point mass at the last link, not in the nominal model [kg].
    #[serde(default)]
    pub payload_kg: f64,
    /// Its position in the last link's frame [m].
    #[serde(default)]
    pub payload_offset: [f64; 3],
    /// Scale of every link mass and inertia [%] (10 means 10 % heavier).
    #[serde(default)]
    pub inertia_percent: f64,
    /// Scale of viscous and Coulomb friction [%].
    #[serde(default)]
    pub friction_percent: f64,
    /// Scale of rotor inertia [%].
    #[serde(default)]
    pub rotor_inertia_percent: f64,
}

/// Link-side initial state; motor side follows through the gear ratios.
#[derive(Debug, Clone, PartialEq, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InitialState {
    /// Joint angles [rad]; empty means all zero.
    #[serde(default)]
    pub q: Vec<f64>,
    /// Joint rates [rad/s]; empty means all zero.
    #[serde(default)]
    pub qd: Vec<f64>,
}

/// The moving target, chosen by `kind` (`swinging` or `beacon`).
#[derive(Debug, Clone, PartialEq)]
pub enum TargetConfig {
    /// Workpiece swinging from the conveyor (6-DOF setup).
    Swinging(SwingConfig),
    /// Point beacon on a planar path (2-DOF setup).
    Beacon(BeaconConfig),
}

/// Serde's internally tagged enums lose the key of a bad value; dispatching on `kind` by hand
/// keeps messages like "target.length: invalid type".
fn target_by_kind<'de, D: serde::Deserializer<'de>>(d: D) -> Result<TargetConfig, D::Error> {
    use serde::de::Error;
    let mut table = toml::Table::deserialize(d)?;
    let kind = match table.remove("kind") {
        Some(toml::Value::String(k)) => k,
        Some(_) => return Err(D::Error::custom("target.kind: must be a string")),
        None => {
            return Err(D::Error::custom(
                "target.kind: missing (swinging or beacon)",
            ));
        }
    };
    // Re-parse the table as text so the parser's span tells which key was bad.
    let text = toml::to_string(&table).map_err(|e| D::Error::custom(format!("target: {e}")))?;
    let named = |e: toml::de::Error| {
        let key = e
            .span()
            .and_then(|sp| text.get(..sp.start))
            .and_then(|before| text[before.rfind('\n').map_or(0, |i| i + 1)..].split_once('='))
            .map(|(k, _)| format!(".{}", k.trim()))
            .filter(|k| k.len() > 1 && !k.contains('\n'))
            .unwrap_or_default();
        D::Error::custom(format!("target{key}: {}", e.message()))
    };
    match kind.as_str() {
        "swinging" => toml::from_str(&text)
            .map(TargetConfig::Swinging)
            .map_err(named),
        "beacon" => toml::from_str(&text)
            .map(TargetConfig::Beacon)
            .map_err(named),
        other => Err(D::Error::custom(format!(
            "target.kind: unknown `{other}` (swinging or beacon)"
        ))),
    }
}

/// Why a scenario could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    /// The file could not be read.
    #[error("{path}: {source}")]
    Read {
        /// File.
        path: PathBuf,
        /// OS error.
        source: std::io::Error,
    },
    /// TOML syntax, a missing or unknown field, or a wrong type; the message names the key.
    #[error("{path}: {message}")]
    Parse {
        /// File.
        path: PathBuf,
        /// The parser's message with line, column and key.
        message: String,
    },
    /// A value out of range.
    #[error("{path}: {source}")]
    Invalid {
        /// File.
        path: PathBuf,
        /// Field and reason.
        source: ConfigError,
    },
}

impl Scenario {
    /// Reads, parses and validates a scenario; relative paths in it are made absolute against
    /// the file's directory.
    pub fn load(path: &Path) -> Result<Self, ScenarioError> {
        let text = std::fs::read_to_string(path).map_err(|source| ScenarioError::Read {
            path: path.to_owned(),
            source,
        })?;
        let mut s = Self::parse(&text).map_err(|e| match e {
            ParseError::Toml(message) => ScenarioError::Parse {
                path: path.to_owned(),
                message,
            },
            ParseError::Invalid(source) => ScenarioError::Invalid {
                path: path.to_owned(),
                source,
            },
        })?;
        let dir = path.parent().unwrap_or(Path::new("."));
        s.robot.urdf = dir.join(&s.robot.urdf);
        if let Some(d) = &mut s.robot.drives {
            *d = dir.join(&*d);
        }
        Ok(s)
    }

    /// Parses and validates scenario text (paths stay as written).
    pub fn parse(text: &str) -> Result<Self, ParseError> {
        let s: Self = toml::from_str(text).map_err(|e| ParseError::Toml(e.to_string()))?;
        s.validate().map_err(ParseError::Invalid)?;
        Ok(s)
    }

    /// Range checks that do not need the robot model (joint counts are checked by the plant).
    pub fn validate(&self) -> Result<(), ConfigError> {
        let p = &self.plant;
        if !(1..=1000).contains(&p.substeps) {
            return Err(ConfigError::new("plant.substeps", "must be in 1..=1000"));
        }
        positive(p.velocity_filter_hz, "plant.velocity_filter_hz")?;
        positive(p.command_timeout_ms, "plant.command_timeout_ms")?;
        positive(p.coulomb_velocity, "plant.coulomb_velocity")?;
        for (name, v) in [
            ("viscous_friction", &p.viscous_friction),
            ("coulomb_friction", &p.coulomb_friction),
        ] {
            for (i, x) in v.iter().enumerate() {
                if !(x.is_finite() && *x >= 0.0) {
                    return Err(ConfigError::new(
                        format!("plant.{name}[{i}]"),
                        "must be finite and >= 0",
                    ));
                }
            }
        }
        if let Some(f) = &p.flex {
            for (i, k) in f.stiffness.iter().enumerate() {
                positive(*k, &format!("plant.flex.stiffness[{i}]"))?;
            }
            for (i, d) in f.damping.iter().enumerate() {
                if !(d.is_finite() && *d >= 0.0) {
                    return Err(ConfigError::new(
                        format!("plant.flex.damping[{i}]"),
                        "must be finite and >= 0",
                    ));
                }
            }
            if f.stiffness.len() != f.damping.len() {
                return Err(ConfigError::new(
                    "plant.flex.damping",
                    "must have as many entries as plant.flex.stiffness",
                ));
            }
        }
        let e = &p.errors;
        if !(e.payload_kg.is_finite() && e.payload_kg >= 0.0) {
            return Err(ConfigError::new(
                "plant.errors.payload_kg",
                "must be finite and >= 0",
            ));
        }
        finite_all(&e.payload_offset, "plant.errors.payload_offset")?;
        for (v, name) in [
            (e.inertia_percent, "inertia_percent"),
            (e.friction_percent, "friction_percent"),
            (e.rotor_inertia_percent, "rotor_inertia_percent"),
        ] {
            if !(v.is_finite() && v > -100.0) {
                return Err(ConfigError::new(
                    format!("plant.errors.{name}"),
                    "must be finite and > -100",
                ));
            }
        }
        finite_all(&self.initial.q, "initial.q")?;
        finite_all(&self.initial.qd, "initial.qd")?;
        match &self.target {
            TargetConfig::Swinging(s) => s.validate("target")?,
            TargetConfig::Beacon(b) => b.validate("target")?,
        }
        self.camera.validate("camera")
    }
}

/// Why scenario text was rejected (no file name yet).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ParseError {
    /// TOML-level problem; the message names the key and position.
    #[error("{0}")]
    Toml(String),
    /// A value out of range.
    #[error(transparent)]
    Invalid(ConfigError),
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::MeasurementKind;
    use crate::target::BeaconPath;

    const MINIMAL: &str = r#"
        seed = 5
        [robot]
        urdf = "robot.urdf"
        [target]
        kind = "swinging"
        pivot = [1.6, 0.0, 2.2]
        length = 1.0
        amplitude = 0.3
        damping_ratio = 0.02
    "#;

    #[test]
    fn minimal_scenario_takes_defaults() {
        let s = Scenario::parse(MINIMAL).unwrap();
        assert_eq!(s.seed, 5);
        assert_eq!(s.plant.substeps, 10);
        assert_eq!(s.plant.command_timeout_ms, 5.0);
        assert_eq!(s.camera.rate_hz, 30.0);
        assert_eq!(s.camera.latency_ms, 33.0);
        assert!(matches!(s.target, TargetConfig::Swinging(ref t) if t.length == 1.0));
    }

    #[test]
    fn beacon_scenario_parses() {
        let s = Scenario::parse(
            r#"
            [robot]
            urdf = "planar.urdf"
            [target]
            kind = "beacon"
            height = 0.6
            [target.path]
            kind = "circle"
            center = [0.4, 0.3]
            radius = 0.1
            period = 4.0
            [camera]
            kind = "psd_point"
            image_sigma = 1e-5
            "#,
        )
        .unwrap();
        assert_eq!(s.camera.kind, MeasurementKind::PsdPoint);
        let TargetConfig::Beacon(b) = &s.target else {
            panic!("not a beacon")
        };
        assert!(matches!(b.path, BeaconPath::Circle { radius, .. } if radius == 0.1));
    }

    fn toml_err(text: &str) -> String {
        match Scenario::parse(text).unwrap_err() {
            ParseError::Toml(m) => m,
            e => panic!("expected a TOML error, got {e}"),
        }
    }

    fn invalid_field(text: &str) -> String {
        match Scenario::parse(text).unwrap_err() {
            ParseError::Invalid(e) => e.field,
            e => panic!("expected a range error, got {e}"),
        }
    }

    #[test]
    fn errors_name_the_field() {
        let missing = MINIMAL.replace("length = 1.0", "");
        assert!(
            toml_err(&missing).contains("length"),
            "{}",
            toml_err(&missing)
        );
        let unknown = MINIMAL.replace("length = 1.0", "length = 1.0\nlenght = 2.0");
        assert!(toml_err(&unknown).contains("lenght"));
        let wrong_type = MINIMAL.replace("length = 1.0", "length = \"long\"");
        assert!(
            toml_err(&wrong_type).contains("target.length: invalid type"),
            "{}",
            toml_err(&wrong_type)
        );
        let bad_kind = MINIMAL.replace("\"swinging\"", "\"spinning\"");
        assert!(toml_err(&bad_kind).contains("spinning"));

        let neg = MINIMAL.replace("length = 1.0", "length = -1.0");
        assert_eq!(invalid_field(&neg), "target.length");
        let cam = format!("{MINIMAL}\n[camera]\nlatency_ms = -3.0\n");
        assert_eq!(invalid_field(&cam), "camera.latency_ms");
        let flex =
            format!("{MINIMAL}\n[plant.flex]\nstiffness = [1e4, 0.0]\ndamping = [1.0, 1.0]\n");
        assert_eq!(invalid_field(&flex), "plant.flex.stiffness[1]");
        let err = format!("{MINIMAL}\n[plant.errors]\ninertia_percent = -150\n");
        assert_eq!(invalid_field(&err), "plant.errors.inertia_percent");
    }

    #[test]
    fn load_resolves_paths_and_names_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("s.toml");
        std::fs::write(&path, MINIMAL).unwrap();
        let s = Scenario::load(&path).unwrap();
        assert_eq!(s.robot.urdf, dir.path().join("robot.urdf"));

        std::fs::write(&path, MINIMAL.replace("length = 1.0", "length = 0.0")).unwrap();
        let msg = Scenario::load(&path).unwrap_err().to_string();
        assert!(
            msg.contains("s.toml") && msg.contains("target.length"),
            "{msg}"
        );

        let msg = Scenario::load(&dir.path().join("nope.toml"))
            .unwrap_err()
            .to_string();
        assert!(msg.contains("nope.toml"), "{msg}");
    }
}
