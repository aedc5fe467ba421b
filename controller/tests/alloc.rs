//! No heap allocation in the 1 kHz step: alloc_counter over thousands of cycles.
//! Only allocations made by the control thread count (the QP worker thread may allocate; it is
//! not the 1 kHz loop).

use controller::core::{Controller, ControllerConfig, ControllerInputs, ControllerOutputs, KvsLaw};
use controller::rdc::RdcConfig;
use controller::vsdc::CameraMeasurement;
use nalgebra::Vector3;

/// Run `cycles` steps of a controller holding still in front of a fixed target seen at 30 Hz;
/// returns the allocations made by this thread during the steps (after a warm-up second).
fn count(cfg: ControllerConfig, cycles: i64) -> u64 {
    let model = robot_model::Model::from_robot_dir(robot_model::robot_dir("m16ib20")).unwrap();
    let mut q = [0.0; 6];
    model
        .link_to_motor(&[0.0, 0.2, -0.1, 0.0, -0.6, 0.0], &mut q)
        .unwrap();
    let mut ctl = Controller::new(model, cfg).unwrap();
    let mut out = ControllerOutputs::default();
    // Counts only the steps themselves (alloc_counter counts this thread only).
    let mut run = |from: i64, to: i64, ctl: &mut Controller| -> u64 {
        let mut allocs = 0;
        for k in from..to {
            let measurement = (k % 33 == 0 && k >= 33).then(|| CameraMeasurement {
                capture_us: (k - 33) * 1000,
                valid: k % 330 != 0, // some invalid frames too
                position: Vector3::new(0.05, -0.02, 0.4),
                orientation: None,
                position_sigma: 0.001,
            });
            let inp = ControllerInputs {
                q,
                qd: [0.0; 6],
                measurement,
            };
            allocs += alloc_counter::count(|| ctl.step(k * 1000, &inp, &mut out));
            // Pretend perfect tracking so the loop exercises the moving-reference paths.
            q = out.reference.q_d;
            if ctl.config().threaded_qp && measurement.is_some() {
                // Let the worker answer, outside the counted step.
                std::thread::sleep(std::time::Duration::from_millis(2));
            }
        }
        allocs
    };
    run(0, 1000, &mut ctl);
    run(1000, 1000 + cycles, &mut ctl)
}

fn rdc() -> RdcConfig {
    RdcConfig::robust(6, 200.0, 1.0, 20.0)
}

#[test]
fn jacobian_controller_step_does_not_allocate() {
    let n = count(ControllerConfig::with_rdc(rdc()), 5000);
    assert_eq!(n, 0, "{n} allocations in 5000 cycles");
}

#[test]
fn optimal_controller_step_with_worker_does_not_allocate() {
    // With and without the shipped Fig 12 plan lead (held plans, the bridge to them).
    for lead in [0, 4] {
        let mut cfg = ControllerConfig::with_rdc(rdc());
        cfg.kvs_law = KvsLaw::Optimal;
        cfg.threaded_qp = true;
        cfg.optimal.plan_lead_steps = lead;
        let n = count(cfg, 5000);
        assert_eq!(n, 0, "lead {lead}: {n} allocations in 5000 cycles");
    }
}

/// Inline (lockstep): the step itself maps the horizon (arm IK) and solves the QP at each
/// frame; after the first solve (the warm-up second) clarabel reuses its workspace, so that
/// allocates nothing either, with and without the shipped Fig 12 jerk term (its P has the
/// off-diagonal entries; each solve only adds to q).
#[test]
fn optimal_controller_step_inline_does_not_allocate() {
    for jerk_weight in [0.0, 1e-4] {
        let mut cfg = ControllerConfig::with_rdc(rdc());
        cfg.kvs_law = KvsLaw::Optimal;
        cfg.threaded_qp = false;
        cfg.optimal.plan_lead_steps = 4;
        cfg.optimal.jerk_weight = jerk_weight;
        let n = count(cfg, 5000);
        assert_eq!(
            n, 0,
            "jerk_weight {jerk_weight}: {n} allocations in 5000 cycles"
        );
    }
}

/// The online omega fit (window regression + matrix-exponential rediscretisation at every
/// fused frame) runs inside the 1 kHz step, so it must not allocate either.
#[test]
fn vsdc_with_online_omega_fit_does_not_allocate() {
    use controller::vsdc::{MotionModel, TargetEstimate, Vsdc, VsdcConfig, VsdcInputs};
    let w = std::f64::consts::PI;
    let mut v = Vsdc::new(VsdcConfig {
        model: MotionModel::DampedOscillator {
            omega: [0.75 * w; 3],
            zeta: [0.03; 3],
            center_psd: 1e-5,
            accel_psd: 1e-3,
            estimate_omega: true,
            fit_window: 60,
            omega_range: [0.5, 30.0],
        },
        ..VsdcConfig::default()
    })
    .unwrap();
    let mut est = TargetEstimate::default();
    let mut run = |from: i64, to: i64, v: &mut Vsdc| {
        for k in from..to {
            let measurement = (k % 33 == 0 && k >= 33).then(|| {
                let t = (k - 33) as f64 * 1e-3;
                CameraMeasurement {
                    capture_us: (k - 33) * 1000,
                    valid: true,
                    position: Vector3::new(0.15 * (w * t).cos(), 0.1 * (w * t).sin(), 1.0),
                    orientation: None,
                    position_sigma: 0.001,
                }
            });
            let inp = VsdcInputs {
                camera_pose: nalgebra::Isometry3::identity(),
                measurement,
            };
            v.step(k * 1000, &inp, &mut est);
        }
    };
    run(0, 3000, &mut v);
    let before = v.counters().omega_fits;
    let n = alloc_counter::count(|| run(3000, 8000, &mut v));
    let fits = v.counters().omega_fits - before;
    assert!(fits > 100, "only {fits} accepted fits");
    assert_eq!(n, 0, "{n} allocations in 5000 steps with {fits} omega fits");
    let o = v.omega().unwrap();
    assert!(
        (o[0] - w).abs() < 0.02 * w && (o[1] - w).abs() < 0.02 * w,
        "{o:?}"
    );
}
