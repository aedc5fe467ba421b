//! Drive TOML: per-joint gear ratio, rotor inertia, motor limits, friction and encoder, which URDF
//! does not carry well. Format (all numbers motor side, SI units):
//!
//! ```toml
//! gravity = [0.0, 0.0, -9.81]     # optional, root frame [m/s^2]
//!
//! [joints.joint_1]
//! gear_ratio = 160.0              # q_motor / q_link
//! rotor_inertia = 1.2e-4          # kg m^2 at the motor shaft
//! torque_limit = 4.0              # Nm at the motor
//! velocity_limit = 419.0          # rad/s at the motor
//! viscous_friction = 0.0          # optional, Nm s/rad
//! coulomb_friction = 0.0          # optional, Nm
//! encoder_counts_per_rev = 1048576
//! lower = -2.9671                 # optional link-side override of the URDF limit [rad]
//! upper = 2.9671                  # optional
//! ```
//!
//! Every movable joint of the URDF needs an entry and every entry must name a movable joint.

use std::collections::BTreeMap;
use std::path::Path;

use serde::Deserialize;

use crate::error::{Error, Result};
use crate::model::{Drive, Model};

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct DriveFile {
    gravity: Option<[f64; 3]>,
    joints: BTreeMap<String, DriveEntry>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct DriveEntry {
    gear_ratio: f64,
    rotor_inertia: f64,
    torque_limit: f64,
    velocity_limit: f64,
    #[serde(default)]
    viscous_friction: f64,
    #[serde(default)]
    coulomb_friction: f64,
    encoder_counts_per_rev: u64,
    lower: Option<f64>,
    upper: Option<f64>,
}

impl Model {
    /// Applies a drive TOML file (see the [module docs](crate::drives) for the format).
    pub fn with_drives_file(self, path: impl AsRef<Path>) -> Result<Model> {
        let path = path.as_ref();
        let name = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|err| Error::Io {
            source_name: name.clone(),
            err,
        })?;
        self.with_drives_str(&text, &name)
    }

    /// Applies drive TOML text; `source_name` labels errors.
    pub fn with_drives_str(mut self, text: &str, source_name: &str) -> Result<Model> {
        let file: DriveFile = toml::from_str(text).map_err(|e| Error::TomlParse {
            source_name: source_name.to_string(),
            msg: e.to_string(),
        })?;
        let bad = |element: String, msg: String| Error::Invalid {
            source_name: source_name.to_string(),
            element,
            msg,
        };
        if let Some(g) = file.gravity {
            if !g.iter().all(|x| x.is_finite()) {
                return Err(bad("gravity".into(), format!("non-finite value {g:?}")));
            }
            self.gravity = g.into();
        }
        for name in file.joints.keys() {
            if self.joint_index(name).is_err() {
                return Err(bad(
                    format!("[joints.{name}]"),
                    "no movable joint of that name in the URDF".into(),
                ));
            }
        }
        for (k, joint) in self.joints.iter_mut().enumerate() {
            let el = format!("[joints.{}]", joint.name);
            let e = file
                .joints
                .get(&joint.name)
                .ok_or_else(|| bad(el.clone(), "missing entry for this movable joint".into()))?;
            let positive = [
                ("gear_ratio", e.gear_ratio),
                ("torque_limit", e.torque_limit),
                ("velocity_limit", e.velocity_limit),
            ];
            for (field, v) in positive {
                if !(v.is_finite() && v > 0.0) {
                    return Err(bad(
                        format!("{el} {field}"),
                        format!("must be finite and > 0, got {v}"),
                    ));
                }
            }
            let nonneg = [
                ("rotor_inertia", e.rotor_inertia),
                ("viscous_friction", e.viscous_friction),
                ("coulomb_friction", e.coulomb_friction),
            ];
            for (field, v) in nonneg {
                if !(v.is_finite() && v >= 0.0) {
                    return Err(bad(
                        format!("{el} {field}"),
                        format!("must be finite and >= 0, got {v}"),
                    ));
                }
            }
            if e.encoder_counts_per_rev == 0 {
                return Err(bad(
                    format!("{el} encoder_counts_per_rev"),
                    "must be > 0".into(),
                ));
            }
            for (field, v) in [("lower", e.lower), ("upper", e.upper)] {
                if let Some(v) = v
                    && !v.is_finite()
                {
                    return Err(bad(
                        format!("{el} {field}"),
                        format!("must be finite, got {v}"),
                    ));
                }
            }
            let lower = e.lower.unwrap_or(joint.lower);
            let upper = e.upper.unwrap_or(joint.upper);
            if lower > upper {
                return Err(bad(el, format!("lower {lower} > upper {upper}")));
            }
            joint.lower = lower;
            joint.upper = upper;
            joint.drive = Drive {
                gear_ratio: e.gear_ratio,
                rotor_inertia: e.rotor_inertia,
                torque_limit: e.torque_limit,
                velocity_limit: e.velocity_limit,
                viscous_friction: e.viscous_friction,
                coulomb_friction: e.coulomb_friction,
                encoder_counts_per_rev: Some(e.encoder_counts_per_rev),
            };
            self.armature_link[k] = e.gear_ratio * e.gear_ratio * e.rotor_inertia;
        }
        Ok(self)
    }
}
