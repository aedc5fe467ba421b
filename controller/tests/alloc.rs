//! No heap allocation in the 1 kHz step: alloc_counter over thousands of cycles.
//! Only allocations made by the control thread count (the QP worker thread may allocate; it is
//! not the 1 kHz loop).

use controller::core::{Controller, ControllerConfig, ControllerInputs, ControllerOutputs, KvsLaw};
use controller::rdc::RdcConfig;
use controller::vsdc::CameraMeasurement;
use nalgebra::Vector3;

/// Allocations of the control thread over the counted steps.
struct Counted {
    /// In every step.
    total: u64,
    /// In the steps that asked the optimal law for a plan (inline: solved it in the step).
    plan_steps: u64,
    /// Frames the estimator fused and plans requested during the counted steps.
    fused: u64,
    requests: u64,
}

/// Run `cycles` steps of a controller in front of a fixed target seen at 30 Hz, 33 ms after
/// capture, from the camera pose at capture; counts the allocations made by this thread
/// during the steps (after a warm-up second). Until 2026-12-13 the target was fixed in the
/// camera frame: it fled as the arm approached, the estimator gated all but 4 of its frames
/// (the gate lock-out the hil bench hit) and the QP ran 4 times in 5000 cycles, so these
/// tests proved little about it; they now require >= 100 fused frames.
fn count(cfg: ControllerConfig, cycles: i64) -> Counted {
    let model = robot_model::Model::from_robot_dir(robot_model::robot_dir("m16ib20")).unwrap();
    let mut q = [0.0; 6];
    model
        .link_to_motor(&[0.0, 0.2, -0.1, 0.0, -0.6, 0.0], &mut q)
        .unwrap();
    let mut ctl = Controller::new(model, cfg).unwrap();
    let mut out = ControllerOutputs::default();
    let target = ctl.camera_pose(&q).unwrap() * nalgebra::Point3::new(0.05, -0.02, 0.4);
    // Where the target was in the camera frame at each recent step.
    let mut seen = [Vector3::zeros(); 64];
    let mut c = Counted {
        total: 0,
        plan_steps: 0,
        fused: 0,
        requests: 0,
    };
    // Counts only the steps themselves (alloc_counter counts this thread only).
    let mut run = |from: i64, to: i64, ctl: &mut Controller, c: &mut Counted| {
        for k in from..to {
            seen[k as usize % 64] = (ctl.camera_pose(&q).unwrap().inverse() * target).coords;
            let measurement = (k % 33 == 0 && k >= 33).then(|| CameraMeasurement {
                capture_us: (k - 33) * 1000,
                valid: k % 330 != 0, // some invalid frames too
                position: seen[(k - 33) as usize % 64],
                orientation: None,
                position_sigma: 0.001,
            });
            let inp = ControllerInputs {
                q,
                qd: [0.0; 6],
                measurement,
            };
            let before = ctl.optimal_counters().map_or(0, |o| o.requests);
            let n = alloc_counter::count(|| ctl.step(k * 1000, &inp, &mut out));
            c.total += n;
            if ctl.optimal_counters().map_or(0, |o| o.requests) > before {
                c.plan_steps += n;
            }
            // Pretend perfect tracking so the loop exercises the moving-reference paths.
            q = out.reference.q_d;
            if ctl.config().threaded_qp && measurement.is_some() {
                // Let the worker answer, outside the counted step.
                std::thread::sleep(std::time::Duration::from_millis(2));
            }
        }
    };
    run(0, 1000, &mut ctl, &mut c);
    let (fused0, req0) = (
        ctl.vsdc_counters().fused,
        ctl.optimal_counters().map_or(0, |o| o.requests),
    );
    c = Counted {
        total: 0,
        plan_steps: 0,
        fused: 0,
        requests: 0,
    };
    run(1000, 1000 + cycles, &mut ctl, &mut c);
    c.fused = ctl.vsdc_counters().fused - fused0;
    c.requests = ctl.optimal_counters().map_or(0, |o| o.requests) - req0;
    assert!(
        c.fused >= 100,
        "{} frames fused in {cycles} cycles",
        c.fused
    );
    c
}

fn rdc() -> RdcConfig {
    RdcConfig::robust(6, 200.0, 1.0, 20.0)
}

#[test]
fn jacobian_controller_step_does_not_allocate() {
    let n = count(ControllerConfig::with_rdc(rdc()), 5000).total;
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
        let c = count(cfg, 5000);
        assert!(
            c.requests >= 100,
            "lead {lead}: {} plans requested",
            c.requests
        );
        assert_eq!(
            c.total, 0,
            "lead {lead}: {} allocations in 5000 cycles",
            c.total
        );
    }
}

/// Inline (lockstep): the step itself maps the horizon (arm IK) and solves the QP at each
/// frame, with and without the shipped Fig 12 jerk term. Nothing allocates outside the plan
/// steps. A plan step allocates at most twice (2 measured, 272 in 136 plans): clarabel 0.11's
/// `solve()` allocates once per call (1 measured on a 2-variable problem; its timer tree
/// clears the nested maps on every solve, `timers.rs` `InnerTimer::reset`), and a plan solves
/// the lean form and, when that plan exceeds v_max, the full one. The
/// solver's settings (two `String`s) are built only with a new solver; before, a plan step
/// allocated 4 times. In real time the worker thread solves, not the 1 kHz loop.
#[test]
fn optimal_controller_step_inline_allocates_only_in_clarabel_solves() {
    for jerk_weight in [0.0, 1e-4] {
        let mut cfg = ControllerConfig::with_rdc(rdc());
        cfg.kvs_law = KvsLaw::Optimal;
        cfg.threaded_qp = false;
        cfg.optimal.plan_lead_steps = 4;
        cfg.optimal.jerk_weight = jerk_weight;
        let c = count(cfg, 5000);
        eprintln!(
            "jerk_weight {jerk_weight}: {} plans, {} fused, allocations {} ({} in plan steps)",
            c.requests, c.fused, c.total, c.plan_steps
        );
        assert!(c.requests >= 100, "{} plans", c.requests);
        assert_eq!(
            c.total - c.plan_steps,
            0,
            "jerk_weight {jerk_weight}: {} allocations outside the plan steps",
            c.total - c.plan_steps
        );
        assert!(
            c.plan_steps <= 2 * c.requests,
            "jerk_weight {jerk_weight}: {} allocations in {} plan steps",
            c.plan_steps,
            c.requests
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
