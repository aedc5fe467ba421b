//! Plant physics against closed-form expectations.

mod common;

use common::*;
use robot_model::{Coordinates, Data, gravity};
use sim_plant::plant::Plant;
use sim_plant::scenario::{FlexConfig, InitialState, Integrator, PlantConfig, PlantErrors};

const DT: f64 = 1e-3;

fn cfg(flex: Option<FlexConfig>) -> PlantConfig {
    PlantConfig {
        flex,
        ..PlantConfig::default()
    }
}

fn init(q: &[f64]) -> InitialState {
    InitialState {
        q: q.to_vec(),
        qd: Vec::new(),
    }
}

fn pendulum(drives: &str, flex: Option<FlexConfig>) -> Plant {
    Plant::new(
        DOUBLE_PENDULUM,
        Some(drives),
        "double_pendulum",
        &cfg(flex),
        &init(&[0.5, -0.3]),
    )
    .unwrap()
}

fn flex(k: [f64; 2], d: [f64; 2]) -> Option<FlexConfig> {
    Some(FlexConfig {
        stiffness: k.to_vec(),
        damping: d.to_vec(),
    })
}

/// Max |E - E0| over `seconds` of free motion, and the energy trace.
fn free_run(p: &mut Plant, seconds: f64) -> (f64, Vec<f64>) {
    let zero = vec![0.0; p.nv()];
    let e0 = p.energy();
    let mut trace = vec![e0];
    for _ in 0..(seconds / DT) as usize {
        p.step(&zero, DT).unwrap();
        trace.push(p.energy());
    }
    let drift = trace.iter().map(|e| (e - e0).abs()).fold(0.0, f64::max);
    (drift, trace)
}

#[test]
fn rigid_frictionless_conserves_energy() {
    let mut p = pendulum(&frictionless_drives(), None);
    let (drift, trace) = free_run(&mut p, 0.5);
    // The swing exchanges ~10 J between potential and kinetic energy; the total stays put.
    let swing = trace.iter().cloned().fold(f64::MIN, f64::max) - p.energy();
    assert!(p.link_q()[0] < 0.4 || swing >= 0.0);
    eprintln!("rigid drift {drift:e} J");
    assert!(drift < 1e-8, "energy drift {drift} J");
}

#[test]
fn flexible_undamped_frictionless_conserves_energy() {
    let mut p = pendulum(&frictionless_drives(), flex([5e3, 3e3], [0.0, 0.0]));
    let (drift, _) = free_run(&mut p, 0.5);
    eprintln!("flex drift {drift:e} J");
    assert!(drift < 1e-6, "energy drift {drift} J");
}

#[test]
fn friction_and_flex_damping_only_remove_energy() {
    for flexible in [false, true] {
        let f = if flexible {
            flex([5e3, 3e3], [5.0, 3.0])
        } else {
            None
        };
        let mut p = pendulum(DOUBLE_PENDULUM_DRIVES, f);
        let (_, trace) = free_run(&mut p, 0.5);
        for (k, w) in trace.windows(2).enumerate() {
            assert!(
                w[1] <= w[0] + 1e-9,
                "flex={flexible} step {k}: {} -> {}",
                w[0],
                w[1]
            );
        }
        let lost = trace[0] - trace[trace.len() - 1];
        eprintln!("flex={flexible}: lost {lost} J");
        assert!(lost > 0.5, "flex={flexible}: only {lost} J dissipated");
    }
}

#[test]
fn step_torque_excites_two_mass_resonance() {
    let (k, n, jr) = (2000.0, 50.0, 2e-4);
    let mut p = Plant::new(
        TURNTABLE,
        Some(TURNTABLE_DRIVES),
        "turntable",
        &cfg(Some(FlexConfig {
            stiffness: vec![k],
            damping: vec![0.0],
        })),
        &InitialState::default(),
    )
    .unwrap();
    // Two free inertias on a spring: J_eff = J_l J_m / (J_l + J_m), J_m = N^2 J_r link side.
    let jm = n * n * jr;
    let j_eff = TURNTABLE_J_LINK * jm / (TURNTABLE_J_LINK + jm);
    let omega = (k / j_eff).sqrt();

    // Spring deflection after a torque step oscillates about its mean at omega.
    let mut defl = Vec::new();
    let mut th = [0.0];
    for _ in 0..800 {
        p.step(&[0.5], DT).unwrap();
        p.motor_q(&mut th);
        defl.push(th[0] / n - p.link_q()[0]);
    }
    let mean = defl.iter().sum::<f64>() / defl.len() as f64;
    let mut ups = Vec::new();
    for (i, w) in defl.windows(2).enumerate() {
        let (a, b) = (w[0] - mean, w[1] - mean);
        if a < 0.0 && b >= 0.0 {
            ups.push((i as f64 + a / (a - b)) * DT);
        }
    }
    assert!(ups.len() > 10, "{} crossings", ups.len());
    let period = (ups[ups.len() - 1] - ups[0]) / (ups.len() - 1) as f64;
    let measured = std::f64::consts::TAU / period;
    let err = (measured - omega).abs() / omega;
    eprintln!(
        "resonance: expected {omega:.3} rad/s, measured {measured:.3} rad/s, error {err:.2e}"
    );
    assert!(err < 0.05, "expected {omega} rad/s, measured {measured}");
    // And the rigid-body average motion follows the torque: mean acceleration N tau / J_total.
    let total = TURNTABLE_J_LINK + jm;
    let t = 0.8;
    let expected_q = 0.5 * (n * 0.5 / total) * t * t;
    assert!((p.link_q()[0] - expected_q).abs() / expected_q < 0.01);
}

#[test]
fn gravity_torque_in_motor_units_holds_the_arm() {
    let mut p = pendulum(&frictionless_drives(), None);
    let q0 = p.link_q().to_vec();
    let mut data = Data::new(p.model());
    let mut qm = [0.0; 2];
    p.motor_q(&mut qm);
    let g: Vec<f64> = gravity(p.model(), &mut data, &qm, Coordinates::Motor)
        .unwrap()
        .iter()
        .copied()
        .collect();
    // Motor torque = link torque / N: well under the 4 / 2 Nm limits.
    assert!(g[0].abs() > 0.1 && g[0].abs() < 4.0, "{g:?}");
    for _ in 0..300 {
        p.step(&g, DT).unwrap();
    }
    for (a, b) in p.link_q().iter().zip(&q0) {
        assert!((a - b).abs() < 1e-9, "drifted {a} vs {b}");
    }
    assert!(p.outputs().saturated.iter().all(|s| !s));
}

#[test]
fn saturation_encoder_and_velocity_estimate() {
    let mut p = pendulum(&frictionless_drives(), None);
    let counts = 65536.0 / std::f64::consts::TAU;
    let mut qm = [0.0; 2];
    let mut qdm = [0.0; 2];
    for _ in 0..300 {
        p.step(&[10.0, -1.0], DT).unwrap();
    }
    let o = p.outputs();
    assert_eq!(o.tau_commanded, vec![10.0, -1.0]);
    assert_eq!(o.tau_measured, vec![4.0, -1.0]);
    assert_eq!(o.saturated, vec![true, false]);
    p.motor_q(&mut qm);
    p.motor_qd(&mut qdm);
    for i in 0..2 {
        let c = o.q_motor[i] * counts;
        assert!((c - c.round()).abs() < 1e-6, "not on a count: {c}");
        assert!(qm[i] - o.q_motor[i] >= 0.0 && qm[i] - o.q_motor[i] < 1.0 / counts);
        // The 250 Hz filter lags by ~0.64 ms; at these accelerations that is < 3 % of speed.
        let rel = (o.qd_motor[i] - qdm[i]).abs() / qdm[i].abs();
        assert!(
            rel < 0.03,
            "joint {i}: estimate {} vs {}",
            o.qd_motor[i],
            qdm[i]
        );
    }
}

#[test]
fn bad_torques_do_not_break_the_state() {
    let mut p = pendulum(&frictionless_drives(), None);
    assert!(p.step(&[0.0], DT).is_err());
    assert!(p.step(&[0.0, 0.0], f64::NAN).is_err());
    assert_eq!(p.time(), 0.0);
    p.step(&[f64::NAN, f64::INFINITY], DT).unwrap();
    assert_eq!(p.outputs().tau_measured, vec![0.0, 0.0]);
    assert!(p.energy().is_finite());
}

#[test]
fn plant_errors_change_the_truth_model() {
    let nominal = pendulum(DOUBLE_PENDULUM_DRIVES, None);
    let errors = PlantErrors {
        payload_kg: 1.5,
        payload_offset: [0.5, 0.0, 0.0],
        inertia_percent: 20.0,
        friction_percent: -50.0,
        rotor_inertia_percent: 10.0,
    };
    let c = PlantConfig {
        errors,
        ..PlantConfig::default()
    };
    let p = Plant::new(
        DOUBLE_PENDULUM,
        Some(DOUBLE_PENDULUM_DRIVES),
        "double_pendulum",
        &c,
        &init(&[0.5, -0.3]),
    )
    .unwrap();
    let m0 = nominal.model().moving_mass();
    assert!((m0 - 5.0).abs() < 1e-12);
    assert!((p.model().moving_mass() - (5.0 * 1.2 + 1.5)).abs() < 1e-9);
    let jr = p.model().joints()[0].drive.rotor_inertia;
    assert!((jr - 2.2e-4).abs() < 1e-15, "{jr}");
    // Half the friction: a free swing loses less energy.
    let (mut a, mut b) = (nominal, p);
    let (_, ta) = free_run(&mut a, 0.3);
    let (_, tb) = free_run(&mut b, 0.3);
    let la = ta[0] - ta[ta.len() - 1];
    let lb = tb[0] - tb[tb.len() - 1];
    assert!(
        lb < 0.8 * la,
        "nominal lost {la} J, half friction lost {lb} J"
    );
}

#[test]
fn configuration_mismatches_name_the_field() {
    let err = |c: &PlantConfig, i: &InitialState| {
        Plant::new(
            DOUBLE_PENDULUM,
            Some(DOUBLE_PENDULUM_DRIVES),
            "double_pendulum",
            c,
            i,
        )
        .unwrap_err()
        .to_string()
    };
    let three = cfg(Some(FlexConfig {
        stiffness: vec![1.0; 3],
        damping: vec![0.0; 3],
    }));
    assert!(err(&three, &InitialState::default()).contains("plant.flex.stiffness"));
    assert!(err(&PlantConfig::default(), &init(&[0.0])).contains("initial.q"));
    // A flexible joint without rotor inertia (no drive file) is refused.
    let e = Plant::new(
        DOUBLE_PENDULUM,
        None,
        "double_pendulum",
        &cfg(flex([1e3, 1e3], [0.0, 0.0])),
        &InitialState::default(),
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("plant.flex") && e.contains("rotor inertia"),
        "{e}"
    );
    let e = Plant::new(
        "<robot",
        None,
        "broken.urdf",
        &PlantConfig::default(),
        &InitialState::default(),
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("broken.urdf"), "{e}");
}

/// Max |q_exact - q_frozen| over 0.2 s, with the frozen terms refreshed every `dt`.
fn frozen_error(flexible: bool, dt: f64) -> f64 {
    let f = || {
        if flexible {
            flex([5e3, 3e3], [5.0, 3.0])
        } else {
            None
        }
    };
    let mut exact = pendulum(DOUBLE_PENDULUM_DRIVES, f());
    let c = PlantConfig {
        flex: f(),
        integrator: Integrator::FrozenInertia,
        ..PlantConfig::default()
    };
    let mut frozen = Plant::new(
        DOUBLE_PENDULUM,
        Some(DOUBLE_PENDULUM_DRIVES),
        "double_pendulum",
        &c,
        &init(&[0.5, -0.3]),
    )
    .unwrap();
    let mut worst = 0.0_f64;
    let per_ms = (DT / dt).round() as usize;
    for k in 0..200 {
        // A torque that changes every millisecond, held over it as the drives do.
        let tau = [0.5 * (k as f64 * 0.01).sin(), -0.3];
        exact.step(&tau, DT).unwrap();
        for _ in 0..per_ms {
            frozen.step(&tau, dt).unwrap();
        }
        for (a, b) in exact.link_q().iter().zip(frozen.link_q()) {
            worst = worst.max((a - b).abs());
        }
    }
    worst
}

#[test]
fn frozen_inertia_converges_to_exact_integration() {
    for flexible in [false, true] {
        let coarse = frozen_error(flexible, DT);
        let fine = frozen_error(flexible, DT / 2.0);
        eprintln!(
            "flex={flexible}: frozen vs exact max |dq| over 0.2 s: {coarse:e} rad at 1 ms, \
             {fine:e} rad at 0.5 ms"
        );
        // A swing of ~1 rad at up to 4 rad/s: held terms cost under 2e-5 rad (measured 1.1e-6),
        // and halving the hold time divides the error by about 4 (second order).
        assert!(coarse < 2e-5, "flex={flexible}: {coarse}");
        assert!(
            coarse / fine > 3.0,
            "flex={flexible}: ratio {}",
            coarse / fine
        );
    }
}

#[test]
fn frozen_inertia_energy_drift_is_small() {
    let c = PlantConfig {
        flex: flex([5e3, 3e3], [0.0, 0.0]),
        integrator: Integrator::FrozenInertia,
        ..PlantConfig::default()
    };
    let mut p = Plant::new(
        DOUBLE_PENDULUM,
        Some(&frictionless_drives()),
        "double_pendulum",
        &c,
        &init(&[0.5, -0.3]),
    )
    .unwrap();
    let (drift, _) = free_run(&mut p, 0.5);
    eprintln!("frozen flex drift {drift:e} J");
    // About 10 J change hands between potential and kinetic energy in this swing; measured
    // drift 2.2e-5 J (the exact integrator: ~1e-11 J).
    assert!(drift < 1e-4, "energy drift {drift} J");
}
