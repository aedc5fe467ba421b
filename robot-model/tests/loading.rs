//! Loading: shipped robots, and bad files giving errors that name the file and element.

mod common;

use common::*;
use robot_model::*;

const PLANAR: &str = include_str!("../robots/planar2dof/planar2dof.urdf");
const PLANAR_DRIVES: &str = include_str!("../robots/planar2dof/drives.toml");

fn urdf_err(xml: &str) -> String {
    let e = Model::from_urdf_str(xml, "bad.urdf").expect_err("must be rejected");
    let s = e.to_string();
    assert!(s.starts_with("bad.urdf"), "error must name the source: {s}");
    s
}

fn toml_err(text: &str) -> String {
    let m = Model::from_urdf_str(PLANAR, "planar.urdf").unwrap();
    let s = m
        .with_drives_str(text, "bad.toml")
        .expect_err("must be rejected")
        .to_string();
    assert!(s.starts_with("bad.toml"), "error must name the source: {s}");
    s
}

#[test]
fn shipped_robots_load_with_their_drives() {
    let m = m16();
    assert_eq!(m.nv(), 6);
    assert!((m.moving_mass() - 158.5).abs() < 1e-9);
    let limits: Vec<f64> = m.torque_limits().collect();
    assert_eq!(limits, [4.0, 4.0, 2.0, 2.0, 1.0, 1.0]);
    assert_eq!(m.joints()[2].lower, -1.75);
    for name in ["wrist", "camera", "flange", "tool0", "base"] {
        m.frame_id(name).unwrap();
    }
    // Link speed limit from the motor speed: 418.9 rad/s / 320 for J2.
    assert!((m.joints()[1].link_velocity_limit() - 418.9 / 320.0).abs() < 1e-12);
    let u = ur5();
    assert_eq!(u.nv(), 6);
    assert!((u.moving_mass() - (3.7 + 8.393 + 2.275 + 1.219 + 1.219 + 0.1879)).abs() < 1e-9);
    let p = planar();
    assert_eq!(p.nv(), 2);
    assert_eq!(p.gear_ratio(0), 1.0);
    // Without a drive file: direct drive, limits from the URDF.
    let bare = Model::from_urdf_str(PLANAR, "p.urdf").unwrap();
    assert_eq!(bare.joints()[1].drive.torque_limit, 5.0);
    assert_eq!(bare.joints()[1].drive.encoder_counts_per_rev, None);
}

#[test]
fn bad_urdf_is_an_error_naming_the_element() {
    // Missing inertial on the last moving link.
    let start = PLANAR.find("<link name=\"link2\">").unwrap();
    let end = start + PLANAR[start..].find("</link>").unwrap() + "</link>".len();
    let no_inertial = format!(
        "{}<link name=\"link2\"/>{}",
        &PLANAR[..start],
        &PLANAR[end..]
    );
    let s = urdf_err(&no_inertial);
    assert!(
        s.contains("link \"link2\"") && s.contains("<inertial>"),
        "{s}"
    );

    // Unsupported and unknown joint types.
    let s = urdf_err(&PLANAR.replacen("type=\"revolute\"", "type=\"floating\"", 1));
    assert!(
        s.contains("joint \"joint1\"") && s.contains("not supported"),
        "{s}"
    );
    let s = urdf_err(&PLANAR.replacen("type=\"revolute\"", "type=\"wobbly\"", 1));
    assert!(s.contains("URDF parse error"), "{s}");

    // A loop: link1 gets a second parent.
    let loop_xml = PLANAR.replace(
        "</robot>",
        "<joint name=\"extra\" type=\"fixed\"><parent link=\"link2\"/><child link=\"link1\"/></joint></robot>",
    );
    let s = urdf_err(&loop_xml);
    assert!(s.contains("joint \"extra\"") && s.contains("loop"), "{s}");

    // Non-finite numbers.
    let s = urdf_err(&PLANAR.replacen("<origin xyz=\"0.30 0 0\"", "<origin xyz=\"NaN 0 0\"", 1));
    assert!(
        s.contains("joint \"joint2\"") && s.contains("<origin xyz>"),
        "{s}"
    );
    let s = urdf_err(&PLANAR.replacen("<mass value=\"2.0\"/>", "<mass value=\"inf\"/>", 1));
    assert!(s.contains("link \"link1\"") && s.contains("mass"), "{s}");

    // Unknown link, zero axis, not XML.
    let s = urdf_err(&PLANAR.replacen("<child link=\"link2\"/>", "<child link=\"nope\"/>", 1));
    assert!(s.contains("unknown link \"nope\""), "{s}");
    let s = urdf_err(&PLANAR.replacen("<axis xyz=\"0 0 1\"/>", "<axis xyz=\"0 0 0\"/>", 1));
    assert!(s.contains("joint \"joint1\" <axis>"), "{s}");
    urdf_err("<robot name=");

    // Unknown frame and file errors.
    let m = planar();
    assert!(matches!(m.frame_id("camera"), Err(Error::UnknownFrame(n)) if n == "camera"));
    let e = Model::from_urdf_file("/nonexistent/robot.urdf")
        .unwrap_err()
        .to_string();
    assert!(e.contains("/nonexistent/robot.urdf"), "{e}");
}

#[test]
fn bad_drive_toml_is_an_error_naming_the_field() {
    let s = toml_err(&PLANAR_DRIVES.replacen("gear_ratio = 1.0\n", "", 1));
    assert!(s.contains("gear_ratio"), "{s}");
    let s = toml_err(&PLANAR_DRIVES.replacen("gear_ratio = 1.0", "gear_ratio = -2.0", 1));
    assert!(s.contains("[joints.joint1] gear_ratio"), "{s}");
    let s = toml_err(&PLANAR_DRIVES.replacen("rotor_inertia = 0.002", "rotor_inertia = nan", 1));
    assert!(s.contains("rotor_inertia"), "{s}");
    let s = toml_err(&PLANAR_DRIVES.replacen("[joints.joint2]", "[joints.joint9]", 1));
    assert!(s.contains("joint9"), "{s}");
    let s = toml_err(&PLANAR_DRIVES.replacen(
        "torque_limit = 5.0",
        "torque_limit = 5.0\ntorque_limt = 1.0",
        1,
    ));
    assert!(s.contains("torque_limt"), "{s}");
    let s = toml_err(&format!("{PLANAR_DRIVES}\n[joints.joint2]\n"));
    assert!(s.contains("joint2"), "{s}");
    let s = toml_err(&PLANAR_DRIVES.replacen(
        "[joints.joint2]",
        "[joints.joint2]\nlower = 3.0\nupper = 2.0",
        1,
    ));
    assert!(s.contains("lower"), "{s}");
    let s = toml_err("gravity = [0.0, 0.0]\n[joints]\n");
    assert!(s.contains("gravity"), "{s}");
}

#[test]
fn wrong_lengths_are_errors_not_panics() {
    let m = planar();
    let mut d = Data::new(&m);
    let e = rnea(
        &m,
        &mut d,
        &[0.0; 3],
        &[0.0; 2],
        &[0.0; 2],
        Coordinates::Motor,
    )
    .unwrap_err();
    assert!(matches!(
        e,
        Error::Dimension {
            what: "q",
            expected: 2,
            got: 3
        }
    ));
    assert!(
        aba(
            &m,
            &mut d,
            &[0.0; 2],
            &[0.0; 2],
            &[0.0; 1],
            Coordinates::Link
        )
        .is_err()
    );
    assert!(crba(&m, &mut d, &[], Coordinates::Link).is_err());
    // A workspace built for another model is refused, not indexed out of bounds.
    let big = m16();
    let e = rnea(
        &big,
        &mut d,
        &[0.0; 6],
        &[0.0; 6],
        &[0.0; 6],
        Coordinates::Link,
    )
    .unwrap_err();
    assert!(e.to_string().contains("another model"), "{e}");
    assert!(forward_kinematics(&big, &mut d, &[0.0; 6], Coordinates::Link).is_err());
    let mut j = nalgebra::Matrix6xX::zeros(3);
    let f = m.frame_id("tip").unwrap();
    assert!(
        frame_jacobian(
            &m,
            &mut d,
            &[0.0; 2],
            f,
            ReferenceFrame::World,
            Coordinates::Link,
            &mut j
        )
        .is_err()
    );
}
