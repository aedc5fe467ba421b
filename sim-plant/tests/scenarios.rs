//! The shipped scenarios load, build and see their target at the start.

use std::path::Path;

use sim_plant::scenario::Scenario;
use sim_plant::sim::Simulation;

fn shipped(name: &str) -> Simulation {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("scenarios")
        .join(name);
    let s = Scenario::load(&path).unwrap_or_else(|e| panic!("{e}"));
    Simulation::from_scenario(&s).unwrap_or_else(|e| panic!("{name}: {e}"))
}

/// Target position in the camera frame now.
fn target_in_camera(sim: &mut Simulation) -> nalgebra::Vector3<f64> {
    let cam = sim.camera_pose();
    (cam.inverse() * sim.truth().pose).translation.vector
}

#[test]
fn m16ib_swinging_target_is_in_front_and_in_view() {
    let mut sim = shipped("m16ib_swinging.toml");
    assert_eq!(sim.plant().nv(), 6);
    assert!(sim.plant().is_flexible());
    let p = target_in_camera(&mut sim);
    let cam = sim.camera_pose();
    eprintln!(
        "target in camera frame: {:?}; camera at {:?}, z axis {:?}; target {:?}",
        p.as_slice(),
        cam.translation.vector.as_slice(),
        (cam.rotation * nalgebra::Vector3::z()).as_slice(),
        sim.truth().pose.translation.vector.as_slice()
    );
    // In front of the lens, within the 35 deg cone and 3 m range.
    assert!(p.z > 0.2 && p.norm() < 3.0, "{p}");
    assert!((p.x.hypot(p.y) / p.z).atan().to_degrees() < 35.0, "{p}");
    let truth = sim.truth().pose.translation.vector;
    assert!(truth.x > 0.8, "target not in front of the robot: {truth}");
    // The first frame arrives 33 ms later and is valid.
    for _ in 0..33 {
        sim.step();
    }
    let m = sim.poll_camera().expect("first frame due at 33 ms");
    assert!(m.valid);
    assert_eq!((m.capture_utime, m.publish_utime), (0, 33_000));
}

#[test]
fn planar_beacon_is_above_the_psd() {
    let mut sim = shipped("planar2dof_beacon.toml");
    assert_eq!(sim.plant().nv(), 2);
    assert!(!sim.plant().is_flexible());
    let p = target_in_camera(&mut sim);
    eprintln!("beacon in PSD frame: {p}");
    assert!(p.z > 0.3, "{p}");
    for _ in 0..33 {
        sim.step();
    }
    let m = sim.poll_camera().expect("first frame");
    assert!(m.valid);
    assert!(m.image_point[0].abs() < 1.0 && m.image_point[1].abs() < 1.0);
}

#[test]
fn unknown_camera_link_is_named() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/m16ib_swinging.toml");
    let mut s = Scenario::load(&path).unwrap();
    s.camera.link = Some("camera_nowhere".into());
    let e = Simulation::from_scenario(&s)
        .err()
        .expect("must fail")
        .to_string();
    assert!(
        e.contains("camera.link") && e.contains("camera_nowhere"),
        "{e}"
    );
}

/// The 6-DOF flexible M-16iB under a motor-side PD with gravity feed-forward (what a simple
/// controller would do in motor rad and Nm) holds its start pose: the motor angles stay on the
/// setpoint and the links sag only by the gearbox spring deflection G / k.
#[test]
fn m16ib_holds_pose_under_motor_side_pd() {
    use robot_model::{Coordinates, Data, gravity};
    use sim_plant::sim::{CommandIn, Operator};
    let mut sim = shipped("m16ib_swinging.toml");
    sim.operator(Operator::Arm);
    let session = sim.session_id();
    let model = sim.plant().model().clone();
    let mut data = Data::new(&model);
    let n = model.nv();
    let q_set: Vec<f64> = sim.plant().outputs().q_motor.clone();
    let jr: Vec<f64> = model
        .joints()
        .iter()
        .map(|j| j.drive.rotor_inertia)
        .collect();
    let mut tau = vec![0.0; n];
    for k in 0..400 {
        let out = sim.plant().outputs().clone();
        let g = gravity(&model, &mut data, &out.q_motor, Coordinates::Motor).unwrap();
        for i in 0..n {
            // ~10 rad/s closed-loop bandwidth on roughly twice the rotor inertia.
            let (kp, kd) = (100.0 * 2.0 * jr[i], 14.0 * 2.0 * jr[i]);
            tau[i] = g[i] + kp * (q_set[i] - out.q_motor[i]) - kd * out.qd_motor[i];
        }
        sim.handle_command(&CommandIn {
            seq: k,
            session_id: session,
            torque_mode: true,
            tau_motor: &tau,
        });
        sim.step();
    }
    let out = sim.plant().outputs().clone();
    let link = sim.plant().link_q().to_vec();
    // Spring statics: k (theta / N - q) = G_link, so the link sits G_link / k below the motor.
    let k = [2.0e5, 2.0e5, 1.0e5, 2.0e4, 1.0e4, 5.0e3];
    let g = gravity(&model, &mut data, &out.q_motor, Coordinates::Motor).unwrap();
    for i in 0..n {
        let gear = model.gear_ratio(i);
        let motor_err = (out.q_motor[i] - q_set[i]) / gear;
        let link_err = link[i] - q_set[i] / gear;
        let sag = g[i] * gear / k[i];
        eprintln!(
            "J{}: motor {motor_err:.2e} rad, link {link_err:.2e} rad, G/k {sag:.2e} rad",
            i + 1
        );
        assert!(
            motor_err.abs() < 1e-3,
            "J{}: motor off by {motor_err}",
            i + 1
        );
        assert!(
            (link_err - (motor_err - sag)).abs() < 1e-4,
            "J{}: link {link_err} vs motor {motor_err} - G/k {sag}",
            i + 1
        );
        assert!(!out.saturated[i]);
    }
}

/// Holding brakes: before arming the arm stays where it starts (it would sag under gravity with
/// the drives off); once armed with zero torque (QUICK_STOP after ARM keeps the drives powered
/// at zero torque) gravity moves it.
#[test]
fn m16ib_brakes_hold_the_arm_until_armed() {
    use sim_plant::sim::Operator;
    let mut sim = shipped("m16ib_swinging.toml");
    let q0 = sim.plant().outputs().q_motor.clone();
    for _ in 0..300 {
        sim.step();
    }
    let held = &sim.plant().outputs().q_motor;
    let moved = q0
        .iter()
        .zip(held)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(moved < 1e-9, "moved {moved} motor rad while braked");
    assert!(
        sim.plant()
            .outputs()
            .qd_motor
            .iter()
            .all(|v| v.abs() < 1e-9)
    );
    sim.operator(Operator::Arm);
    sim.operator(Operator::QuickStop);
    for _ in 0..300 {
        sim.step();
    }
    let fell = q0
        .iter()
        .zip(&sim.plant().outputs().q_motor)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(
        fell > 0.1,
        "unbraked arm with zero torque moved only {fell} motor rad"
    );
}

/// The `virtual-drives` stepping: `step_braked` (no power stage on) holds the arm where
/// `step_with_torque` with zero torque lets it fall, while the target and the clock go on.
#[test]
fn m16ib_step_braked_holds_where_zero_torque_falls() {
    let max_move = |a: &[f64], b: &[f64]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f64::max)
    };
    let mut sim = shipped("m16ib_swinging.toml");
    let q0 = sim.plant().outputs().q_motor.clone();
    let truth0 = sim.truth().pose.translation.vector;
    let t0 = sim.now_us();
    for _ in 0..300 {
        sim.step_braked();
    }
    let held = max_move(&q0, &sim.plant().outputs().q_motor);
    assert!(held < 1e-9, "moved {held} motor rad with the brakes on");
    assert_eq!(
        sim.now_us() - t0,
        300_000,
        "the clock advances 1 ms per step"
    );
    assert!(
        (sim.truth().pose.translation.vector - truth0).norm() > 1e-3,
        "the target swings on while the arm is braked"
    );
    let zero = vec![0.0; q0.len()];
    for _ in 0..300 {
        sim.step_with_torque(&zero).unwrap();
    }
    let fell = max_move(&q0, &sim.plant().outputs().q_motor);
    assert!(
        fell > 0.1,
        "zero torque without brakes moved only {fell} motor rad"
    );
}
