//! URDF loading (urdf-rs) into a [`Model`]: builds the tree, merges fixed joints, lumps inertias,
//! and checks every number so that a bad file is an error naming the element, never a panic.

use std::collections::HashMap;
use std::path::Path;

use nalgebra::{Matrix3, SymmetricEigen, Vector3};

use crate::error::{Error, Result};
use crate::model::{Drive, Frame, Joint, JointKind, Model};
use crate::spatial::{Inertia, Se3};

fn invalid(src: &str, element: impl Into<String>, msg: impl Into<String>) -> Error {
    Error::Invalid {
        source_name: src.to_string(),
        element: element.into(),
        msg: msg.into(),
    }
}

fn finite3(src: &str, element: &str, field: &str, v: &[f64; 3]) -> Result<()> {
    if v.iter().all(|x| x.is_finite()) {
        Ok(())
    } else {
        Err(invalid(
            src,
            element,
            format!("{field} has a non-finite number {v:?}"),
        ))
    }
}

impl Model {
    /// Loads a URDF file; drives default to direct drive (gear ratio 1, no rotor inertia, limits
    /// from the URDF `<limit>` and friction from `<dynamics>`). Use [`Model::from_files`] or
    /// [`Model::with_drives_file`] to add a drive TOML.
    pub fn from_urdf_file(path: impl AsRef<Path>) -> Result<Model> {
        let path = path.as_ref();
        let name = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|err| Error::Io {
            source_name: name.clone(),
            err,
        })?;
        Self::from_urdf_str(&text, &name)
    }

    /// Loads a URDF and its drive TOML.
    pub fn from_files(urdf: impl AsRef<Path>, drives_toml: impl AsRef<Path>) -> Result<Model> {
        Self::from_urdf_file(urdf)?.with_drives_file(drives_toml)
    }

    /// Loads a robot directory holding exactly one `*.urdf` and a `drives.toml`
    /// (the layout of `robot-model/robots/<name>/`).
    pub fn from_robot_dir(dir: impl AsRef<Path>) -> Result<Model> {
        let dir = dir.as_ref();
        let name = dir.display().to_string();
        let entries = std::fs::read_dir(dir).map_err(|err| Error::Io {
            source_name: name.clone(),
            err,
        })?;
        let mut urdfs: Vec<_> = entries
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "urdf"))
            .collect();
        if urdfs.len() != 1 {
            return Err(invalid(
                &name,
                "robot directory",
                format!("expected exactly one .urdf file, found {}", urdfs.len()),
            ));
        }
        Self::from_files(urdfs.remove(0), dir.join("drives.toml"))
    }

    /// Parses URDF text. `source_name` labels errors (a path or e.g. `"<inline>"`).
    pub fn from_urdf_str(xml: &str, source_name: &str) -> Result<Model> {
        let robot = urdf_rs::read_from_string(xml).map_err(|e| Error::UrdfParse {
            source_name: source_name.to_string(),
            msg: e.to_string(),
        })?;
        build(&robot, source_name)
    }
}

fn link_inertia(src: &str, link: &urdf_rs::Link) -> Result<Inertia> {
    let el = format!("link \"{}\" <inertial>", link.name);
    let inl = &link.inertial;
    finite3(src, &el, "<origin xyz>", &inl.origin.xyz.0)?;
    finite3(src, &el, "<origin rpy>", &inl.origin.rpy.0)?;
    let m = inl.mass.value;
    if !m.is_finite() || m < 0.0 {
        return Err(invalid(
            src,
            &el,
            format!("<mass value> must be finite and >= 0, got {m}"),
        ));
    }
    let t = &inl.inertia;
    let vals = [t.ixx, t.ixy, t.ixz, t.iyy, t.iyz, t.izz];
    if !vals.iter().all(|x| x.is_finite()) {
        return Err(invalid(
            src,
            &el,
            format!("<inertia> has a non-finite number {vals:?}"),
        ));
    }
    let i = Matrix3::new(
        t.ixx, t.ixy, t.ixz, t.ixy, t.iyy, t.iyz, t.ixz, t.iyz, t.izz,
    );
    let eig = SymmetricEigen::new(i).eigenvalues;
    let scale = i.norm().max(1e-300);
    if eig.iter().any(|&e| e < -1e-9 * scale) {
        return Err(invalid(
            src,
            &el,
            format!("<inertia> is not positive semidefinite (eigenvalues {eig:?})"),
        ));
    }
    let origin = Se3::from_xyz_rpy(inl.origin.xyz.0, inl.origin.rpy.0);
    Ok(origin.act_inertia(&Inertia {
        mass: m,
        com: Vector3::zeros(),
        i_com: i,
    }))
}

fn build(robot: &urdf_rs::Robot, src: &str) -> Result<Model> {
    if robot.links.is_empty() {
        return Err(invalid(src, "robot", "has no <link>"));
    }
    let mut link_idx: HashMap<&str, usize> = HashMap::new();
    for (i, l) in robot.links.iter().enumerate() {
        if link_idx.insert(l.name.as_str(), i).is_some() {
            return Err(invalid(
                src,
                format!("link \"{}\"", l.name),
                "duplicate link name",
            ));
        }
    }
    // parent joint of each link; children joints of each link
    let mut parent_joint: Vec<Option<usize>> = vec![None; robot.links.len()];
    let mut child_joints: Vec<Vec<usize>> = vec![Vec::new(); robot.links.len()];
    let mut joint_names: HashMap<&str, ()> = HashMap::new();
    for (ji, j) in robot.joints.iter().enumerate() {
        let el = format!("joint \"{}\"", j.name);
        if joint_names.insert(j.name.as_str(), ()).is_some() {
            return Err(invalid(src, &el, "duplicate joint name"));
        }
        let p = *link_idx.get(j.parent.link.as_str()).ok_or_else(|| {
            invalid(
                src,
                format!("{el} <parent>"),
                format!("unknown link \"{}\"", j.parent.link),
            )
        })?;
        let c = *link_idx.get(j.child.link.as_str()).ok_or_else(|| {
            invalid(
                src,
                format!("{el} <child>"),
                format!("unknown link \"{}\"", j.child.link),
            )
        })?;
        if p == c {
            return Err(invalid(
                src,
                &el,
                "parent and child are the same link (loop)",
            ));
        }
        if let Some(other) = parent_joint[c] {
            return Err(invalid(
                src,
                &el,
                format!(
                    "link \"{}\" already has parent joint \"{}\": kinematic loops are not supported",
                    j.child.link, robot.joints[other].name
                ),
            ));
        }
        parent_joint[c] = Some(ji);
        child_joints[p].push(ji);
    }
    let roots: Vec<usize> = (0..robot.links.len())
        .filter(|&i| parent_joint[i].is_none())
        .collect();
    if roots.len() != 1 {
        let names: Vec<&str> = roots
            .iter()
            .map(|&i| robot.links[i].name.as_str())
            .collect();
        return Err(invalid(
            src,
            "robot",
            if roots.is_empty() {
                "no root link: the joints form a loop".to_string()
            } else {
                format!("expected one root link, found {}: {names:?}", roots.len())
            },
        ));
    }
    let root = roots[0];

    // Breadth-first from the root: parents come before children.
    // placement[l] = (body, link frame in body frame)
    let mut placement: Vec<Option<(Option<usize>, Se3)>> = vec![None; robot.links.len()];
    placement[root] = Some((None, Se3::identity()));
    let mut order = vec![root];
    let mut joints: Vec<Joint> = Vec::new();
    let mut head = 0;
    while head < order.len() {
        let l = order[head];
        head += 1;
        let (body, p_l) = placement[l].expect("set before push");
        for &ji in &child_joints[l] {
            let j = &robot.joints[ji];
            let el = format!("joint \"{}\"", j.name);
            finite3(src, &el, "<origin xyz>", &j.origin.xyz.0)?;
            finite3(src, &el, "<origin rpy>", &j.origin.rpy.0)?;
            let origin = p_l.compose(&Se3::from_xyz_rpy(j.origin.xyz.0, j.origin.rpy.0));
            let c = link_idx[j.child.link.as_str()];
            let kind = match j.joint_type {
                urdf_rs::JointType::Fixed => None,
                urdf_rs::JointType::Revolute | urdf_rs::JointType::Continuous => {
                    Some(JointKind::Revolute)
                }
                urdf_rs::JointType::Prismatic => Some(JointKind::Prismatic),
                ref other => {
                    return Err(invalid(
                        src,
                        &el,
                        format!(
                            "joint type {other:?} is not supported (use revolute, continuous, prismatic or fixed)"
                        ),
                    ));
                }
            };
            match kind {
                None => placement[c] = Some((body, origin)),
                Some(kind) => {
                    if j.mimic.is_some() {
                        return Err(invalid(
                            src,
                            format!("{el} <mimic>"),
                            "mimic joints are not supported",
                        ));
                    }
                    finite3(src, &el, "<axis xyz>", &j.axis.xyz.0)?;
                    let axis = Vector3::from(j.axis.xyz.0);
                    let norm = axis.norm();
                    if norm < 1e-9 {
                        return Err(invalid(src, format!("{el} <axis>"), "axis has zero length"));
                    }
                    let lim = &j.limit;
                    for (field, v) in [
                        ("lower", lim.lower),
                        ("upper", lim.upper),
                        ("effort", lim.effort),
                        ("velocity", lim.velocity),
                    ] {
                        if v.is_nan() {
                            return Err(invalid(
                                src,
                                format!("{el} <limit>"),
                                format!("{field} is NaN"),
                            ));
                        }
                    }
                    let (lower, upper) = if j.joint_type == urdf_rs::JointType::Continuous {
                        (f64::NEG_INFINITY, f64::INFINITY)
                    } else {
                        if lim.lower > lim.upper {
                            return Err(invalid(
                                src,
                                format!("{el} <limit>"),
                                format!("lower {} > upper {}", lim.lower, lim.upper),
                            ));
                        }
                        (lim.lower, lim.upper)
                    };
                    let effort = if lim.effort > 0.0 {
                        lim.effort
                    } else {
                        f64::INFINITY
                    };
                    let velocity = if lim.velocity > 0.0 {
                        lim.velocity
                    } else {
                        f64::INFINITY
                    };
                    let (damping, friction) = j
                        .dynamics
                        .as_ref()
                        .map(|d| (d.damping, d.friction))
                        .unwrap_or((0.0, 0.0));
                    if !(damping.is_finite() && friction.is_finite()) {
                        return Err(invalid(
                            src,
                            format!("{el} <dynamics>"),
                            "non-finite damping or friction",
                        ));
                    }
                    let k = joints.len();
                    joints.push(Joint {
                        name: j.name.clone(),
                        child_link: j.child.link.clone(),
                        kind,
                        axis: axis / norm,
                        parent: body,
                        origin,
                        lower,
                        upper,
                        urdf_velocity: velocity,
                        urdf_effort: effort,
                        drive: Drive {
                            torque_limit: effort,
                            velocity_limit: velocity,
                            viscous_friction: damping,
                            coulomb_friction: friction,
                            ..Drive::default()
                        },
                    });
                    placement[c] = Some((Some(k), Se3::identity()));
                }
            }
            order.push(c);
        }
    }
    if order.len() != robot.links.len() {
        let lost: Vec<&str> = (0..robot.links.len())
            .filter(|&i| placement[i].is_none())
            .map(|i| robot.links[i].name.as_str())
            .collect();
        return Err(invalid(
            src,
            "robot",
            format!(
                "links not reachable from root \"{}\" (loop?): {lost:?}",
                robot.links[root].name
            ),
        ));
    }

    let mut inertias = vec![Inertia::zero(); joints.len()];
    let mut frames = Vec::with_capacity(robot.links.len());
    for &l in &order {
        let link = &robot.links[l];
        let (body, p) = placement[l].expect("all reachable");
        let inertia = link_inertia(src, link)?;
        if let Some(b) = body {
            inertias[b] = inertias[b].add(&p.act_inertia(&inertia));
        }
        frames.push(Frame {
            name: link.name.clone(),
            body,
            placement: p,
        });
    }
    // A body with no mass and no inertia at the end of a chain makes M singular.
    let mut has_child = vec![false; joints.len()];
    for j in &joints {
        if let Some(p) = j.parent {
            has_child[p] = true;
        }
    }
    for (k, j) in joints.iter().enumerate() {
        let i = &inertias[k];
        if !has_child[k] && i.mass == 0.0 && i.i_com.norm() == 0.0 {
            return Err(invalid(
                src,
                format!("link \"{}\"", j.child_link),
                format!(
                    "no <inertial> (zero mass and inertia) on the last body moved by joint \"{}\": dynamics needs one",
                    j.name
                ),
            ));
        }
    }
    let armature_link = vec![0.0; joints.len()];
    let fast = crate::model::fast_joints(&joints);
    Ok(Model {
        name: robot.name.clone(),
        root_link: robot.links[root].name.clone(),
        joints,
        inertias,
        frames,
        gravity: Vector3::new(0.0, 0.0, -9.81),
        fast,
        armature_link,
        source_name: src.to_string(),
    })
}
