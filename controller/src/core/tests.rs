use super::*;
use robot_model::aba;
use std::collections::VecDeque;

pub(crate) fn m16() -> Model {
    Model::from_robot_dir(robot_model::robot_dir("m16ib20")).unwrap()
}

fn home(model: &Model) -> [f64; 6] {
    let mut q = [0.0; 6];
    model
        .link_to_motor(&[0.0, 0.2, -0.1, 0.0, -0.6, 0.0], &mut q)
        .unwrap();
    q
}

/// Closed loop on a rigid, frictionless plant identical to the nominal model (ABA, 2
/// semi-implicit Euler substeps per 1 ms), eye-in-hand camera at 30 Hz with 33 ms latency and no noise, target
/// swinging in y. Returns the RMS wrist-to-target distance over the last second [m] and the
/// share of steps with a clamped torque.
fn closed_loop(cfg: ControllerConfig, seconds: f64) -> (f64, f64, Controller) {
    let model = m16();
    let mut ctl = Controller::new(model.clone(), cfg).unwrap();
    let mut plant = Data::new(&model);
    let mut q = home(&model);
    let mut qd = [0.0; 6];
    let arm = AnthropomorphicArm::new(&model, "tool0").unwrap();
    let p0 = arm.wrist_point(&q, Coordinates::Motor).unwrap() + Vector3::new(0.1, -0.08, 0.06);
    let target = |t: f64| {
        let w = std::f64::consts::TAU * 0.4;
        p0 + Vector3::new(0.0, 0.08 * (-0.1 * t).exp() * (w * t).sin(), 0.0)
    };
    let mut pending: VecDeque<(i64, CameraMeasurement)> = VecDeque::new();
    let mut out = ControllerOutputs::default();
    let steps = (seconds * 1000.0) as i64;
    let (mut sq, mut n, mut sat) = (0.0, 0usize, 0usize);
    for k in 0..steps {
        let now = k * 1000;
        let t = k as f64 * 1e-3;
        if (k * 30) % 1000 < 30 {
            let cam = ctl.camera_pose(&q).unwrap();
            let p = cam.inverse() * nalgebra::Point3::from(target(t));
            pending.push_back((
                now + 33_000,
                CameraMeasurement {
                    capture_us: now,
                    valid: true,
                    position: p.coords,
                    orientation: Some(cam.rotation.inverse()),
                    position_sigma: 0.001,
                },
            ));
        }
        let measurement = match pending.front() {
            Some((a, _)) if *a <= now => pending.pop_front().map(|(_, m)| m),
            _ => None,
        };
        ctl.step(now, &ControllerInputs { q, qd, measurement }, &mut out);
        assert!(!out.fault, "step {k}");
        if out.rdc.saturated.iter().any(|s| *s) {
            sat += 1;
        }
        for _ in 0..2 {
            let qdd = aba(
                &model,
                &mut plant,
                &q,
                &qd,
                &out.rdc.tau,
                Coordinates::Motor,
            )
            .unwrap()
            .clone();
            for j in 0..6 {
                qd[j] += qdd[j] * 5e-4;
                q[j] += qd[j] * 5e-4;
            }
        }
        if t >= seconds - 1.0 {
            let e = (arm.wrist_point(&q, Coordinates::Motor).unwrap() - target(t)).norm();
            sq += e * e;
            n += 1;
        }
    }
    ((sq / n as f64).sqrt(), sat as f64 / steps as f64, ctl)
}

fn rdc_cfg() -> RdcConfig {
    let mut r = RdcConfig::robust(6, 200.0, 1.0, 20.0);
    r.friction_compensation = false;
    r
}

#[test]
fn jacobian_law_closed_loop_tracks_the_swinging_target() {
    let (rms, sat, _) = closed_loop(ControllerConfig::with_rdc(rdc_cfg()), 3.0);
    println!(
        "closed loop, Jacobian KVS: RMS wrist error last 1 s {:.2} mm, saturated {:.1} %",
        rms * 1e3,
        sat * 100.0
    );
    assert!(rms < 5e-3, "RMS {rms} m");
}

#[test]
fn optimal_law_closed_loop_tracks_the_swinging_target() {
    let mut cfg = ControllerConfig::with_rdc(rdc_cfg());
    cfg.kvs_law = KvsLaw::Optimal;
    let (rms, sat, ctl) = closed_loop(cfg, 3.0);
    let c = ctl.optimal_counters().unwrap();
    println!(
        "closed loop, optimal KVS: RMS wrist error last 1 s {:.2} mm, saturated {:.1} %, {c:?}",
        rms * 1e3,
        sat * 100.0
    );
    assert!(rms < 5e-3, "RMS {rms} m");
    assert!(c.plans_applied > 80, "{c:?}");
}

#[test]
fn config_from_toml_names_bad_fields() {
    let text = "kvs_law = \"optimal\"\n[rdc.law]\nkind = \"robust\"\nk_rdc = [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]\nphi = [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]\nlambda = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]\n";
    let cfg = ControllerConfig::from_toml(text, "test.toml").unwrap();
    assert_eq!(cfg.kvs_law, KvsLaw::Optimal);
    assert!(Controller::new(m16(), cfg.clone()).is_ok());
    let err = ControllerConfig::from_toml("kvs_lav = 1\n", "bad.toml").unwrap_err();
    assert!(
        err.reason.contains("bad.toml") && err.reason.contains("kvs_lav"),
        "{err}"
    );
    let mut c2 = cfg;
    c2.vsdc.dt = 0.002;
    assert_eq!(c2.validate().unwrap_err().field, "vsdc.dt");
}
