//! Deliberate plant-vs-model errors. robot-model's `Model` is immutable, so the truth model is
//! built from an edited copy of the URDF and drive TOML text rather than by patching a model.

use crate::scenario::PlantErrors;

/// Name of the fixed link that carries the extra payload in the edited URDF.
pub const PAYLOAD_LINK: &str = "sim_plant_payload";

fn scale(percent: f64) -> f64 {
    1.0 + percent / 100.0
}

/// URDF text with every link mass and inertia scaled by `inertia_percent` and, when
/// `payload_kg > 0`, a point mass fixed to `last_link` at `payload_offset`.
pub fn edit_urdf(xml: &str, errors: &PlantErrors, last_link: &str) -> Result<String, String> {
    if errors.inertia_percent == 0.0 && errors.payload_kg == 0.0 {
        return Ok(xml.to_owned());
    }
    let mut robot = urdf_rs::read_from_string(xml).map_err(|e| e.to_string())?;
    let s = scale(errors.inertia_percent);
    for link in &mut robot.links {
        let i = &mut link.inertial;
        i.mass.value *= s;
        let t = &mut i.inertia;
        for v in [
            &mut t.ixx, &mut t.ixy, &mut t.ixz, &mut t.iyy, &mut t.iyz, &mut t.izz,
        ] {
            *v *= s;
        }
    }
    if errors.payload_kg > 0.0 {
        let mut link = urdf_rs::Link {
            name: PAYLOAD_LINK.to_owned(),
            inertial: urdf_rs::Inertial::default(),
            visual: Vec::new(),
            collision: Vec::new(),
        };
        link.inertial.mass.value = errors.payload_kg;
        robot.links.push(link);
        robot.joints.push(urdf_rs::Joint {
            name: format!("{PAYLOAD_LINK}_joint"),
            joint_type: urdf_rs::JointType::Fixed,
            origin: urdf_rs::Pose {
                xyz: urdf_rs::Vec3(errors.payload_offset),
                rpy: urdf_rs::Vec3([0.0; 3]),
            },
            parent: urdf_rs::LinkName {
                link: last_link.to_owned(),
            },
            child: urdf_rs::LinkName {
                link: PAYLOAD_LINK.to_owned(),
            },
            axis: urdf_rs::Axis::default(),
            limit: urdf_rs::JointLimit::default(),
            calibration: None,
            dynamics: None,
            mimic: None,
            safety_controller: None,
        });
    }
    urdf_rs::write_to_string(&robot).map_err(|e| e.to_string())
}

/// Drive TOML text with the rotor inertia of every joint scaled (friction is scaled by the
/// plant itself, which also covers URDF `<dynamics>` friction when there is no drive file).
pub fn edit_drives(text: &str, errors: &PlantErrors) -> Result<String, String> {
    if errors.rotor_inertia_percent == 0.0 {
        return Ok(text.to_owned());
    }
    let mut doc: toml::Table = toml::from_str(text).map_err(|e| e.to_string())?;
    if let Some(toml::Value::Table(joints)) = doc.get_mut("joints") {
        for (_, j) in joints.iter_mut() {
            let toml::Value::Table(j) = j else { continue };
            for (key, percent) in [("rotor_inertia", errors.rotor_inertia_percent)] {
                if let Some(v) = j.get_mut(key) {
                    let x = match v {
                        toml::Value::Float(f) => *f,
                        toml::Value::Integer(i) => *i as f64,
                        _ => continue,
                    };
                    *v = toml::Value::Float(x * scale(percent));
                }
            }
        }
    }
    toml::to_string(&doc).map_err(|e| e.to_string())
}
