use super::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use std::collections::VecDeque;

const DT_US: i64 = 1000;
/// 30 Hz camera: a capture every 33 or 34 ms (integer ms), delivered 33 ms later.
const LATENCY_US: i64 = 33_000;

/// Damped swing in the y-z plane, as in the paper's Fig 5 (pendulum of length 1 m under the
/// conveyor): y = A e^{-zeta w t} cos(w_d t), z follows the pendulum arc, x fixed.
fn swing(t: f64) -> Vector3<f64> {
    let (a, w, zeta): (f64, f64, f64) = (0.15, std::f64::consts::TAU * 0.5, 0.03);
    let wd = w * (1.0 - zeta * zeta).sqrt();
    let y = a * (-zeta * w * t).exp() * (wd * t).cos();
    let len = 1.0;
    let z = -len * (1.0 - (y / len).powi(2)).sqrt();
    Vector3::new(1.2, y, 1.0 + z + len)
}

fn osc_model() -> MotionModel {
    let w = std::f64::consts::TAU * 0.5;
    MotionModel::DampedOscillator {
        // z swings at twice the frequency of y with a small amplitude.
        omega: [w, w, 2.0 * w],
        zeta: [0.03, 0.03, 0.06],
        center_psd: 1e-5,
        accel_psd: 1e-3,
        estimate_omega: false,
        fit_window: 60,
        omega_range: [0.5, 30.0],
    }
}

struct RunResult {
    rms_mm: f64,
    max_mm: f64,
}

/// Run the estimator on the synthetic swing with a camera that moves with `camera_at(t)`;
/// `compensate` = false stamps each measurement with its arrival time (no latency compensation).
fn run(
    model: MotionModel,
    compensate: bool,
    seconds: f64,
    sigma: f64,
    camera_at: impl Fn(f64) -> Isometry3<f64>,
) -> RunResult {
    let cfg = VsdcConfig {
        model,
        ..VsdcConfig::default()
    };
    let mut v = Vsdc::new(cfg).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let noise = Normal::new(0.0, sigma).unwrap();
    let mut pending: VecDeque<(i64, CameraMeasurement)> = VecDeque::new();
    let mut est = TargetEstimate::default();
    let (mut sq, mut n, mut max) = (0.0, 0usize, 0.0f64);
    let steps = (seconds * 1000.0) as i64;
    for k in 0..steps {
        let now = k * DT_US;
        let t = now as f64 * 1e-6;
        // Capture at 30 Hz (k*1000/30 rounded to ms).
        if (k * 30) % 1000 < 30 {
            let cam = camera_at(t);
            let p_cam = cam.inverse() * nalgebra::Point3::from(swing(t))
                + Vector3::new(
                    noise.sample(&mut rng),
                    noise.sample(&mut rng),
                    noise.sample(&mut rng),
                );
            let arrival = now + LATENCY_US;
            pending.push_back((
                arrival,
                CameraMeasurement {
                    capture_us: if compensate { now } else { arrival },
                    valid: true,
                    position: p_cam.coords,
                    orientation: None,
                    position_sigma: sigma,
                },
            ));
        }
        let measurement = match pending.front() {
            Some((a, _)) if *a <= now => pending.pop_front().map(|(_, m)| m),
            _ => None,
        };
        v.step(
            now,
            &VsdcInputs {
                camera_pose: camera_at(t),
                measurement,
            },
            &mut est,
        );
        if t >= 2.0 {
            let e = (est.position - swing(t)).norm() * 1e3;
            sq += e * e;
            n += 1;
            max = max.max(e);
        }
    }
    RunResult {
        rms_mm: (sq / n as f64).sqrt(),
        max_mm: max,
    }
}

fn fixed_camera(_t: f64) -> Isometry3<f64> {
    Isometry3::translation(0.2, -0.1, 0.9)
}

/// One step with the camera at the world origin (measurements are world positions).
fn step_fixed_camera(
    v: &mut Vsdc,
    now: i64,
    measurement: Option<CameraMeasurement>,
    est: &mut TargetEstimate,
) {
    v.step(
        now,
        &VsdcInputs {
            camera_pose: Isometry3::identity(),
            measurement,
        },
        est,
    );
}

#[test]
fn damped_swing_both_models_track_and_oscillator_is_better() {
    let ca = run(MotionModel::default(), true, 8.0, 0.002, fixed_camera);
    let osc = run(osc_model(), true, 8.0, 0.002, fixed_camera);
    println!(
        "VSDC damped swing (A=0.15 m, 0.5 Hz, sigma 2 mm, 33 ms latency, 30 Hz): \
         constant-acceleration RMS {:.2} mm max {:.2} mm; damped-oscillator RMS {:.2} mm max {:.2} mm",
        ca.rms_mm, ca.max_mm, osc.rms_mm, osc.max_mm
    );
    // Bounds: uncompensated, the 33 ms latency alone costs about 7 mm RMS on this swing (see the
    // next test); fixed seed, measured 4.8 mm (CA) and 2.6 mm (oscillator), bounds with margin.
    assert!(ca.rms_mm < 6.0, "CA RMS {} mm", ca.rms_mm);
    assert!(osc.rms_mm < 3.5, "oscillator RMS {} mm", osc.rms_mm);
    assert!(
        osc.rms_mm < ca.rms_mm,
        "oscillator {} vs CA {}",
        osc.rms_mm,
        ca.rms_mm
    );
}

#[test]
fn latency_compensation_beats_fusing_at_arrival_time() {
    let with = run(MotionModel::default(), true, 4.0, 0.0005, fixed_camera);
    let without = run(MotionModel::default(), false, 4.0, 0.0005, fixed_camera);
    println!(
        "latency compensation: RMS {:.2} mm with, {:.2} mm without",
        with.rms_mm, without.rms_mm
    );
    assert!(without.rms_mm > 3.0 * with.rms_mm);
}

#[test]
fn moving_camera_uses_pose_at_capture_time() {
    // Camera slides along x at 1 m/s and yaws: using the pose at arrival would put the target
    // 33 mm off; the history makes the world estimate independent of camera motion.
    let moving = |t: f64| {
        Isometry3::new(
            Vector3::new(0.2 + 1.0 * t.min(3.0), -0.1, 0.9),
            Vector3::new(0.0, 0.0, 0.3 * t.sin()),
        )
    };
    let still = run(MotionModel::default(), true, 4.0, 0.0005, fixed_camera);
    let moved = run(MotionModel::default(), true, 4.0, 0.0005, moving);
    assert!(
        (moved.rms_mm - still.rms_mm).abs() < 0.3,
        "moving camera RMS {} vs fixed {}",
        moved.rms_mm,
        still.rms_mm
    );
}

#[test]
fn blind_flags_and_growing_covariance() {
    let cfg = VsdcConfig {
        blind_after: 0.1,
        stop_after: 0.3,
        ..VsdcConfig::default()
    };
    let mut v = Vsdc::new(cfg).unwrap();
    let mut est = TargetEstimate::default();
    let pose = Isometry3::identity();
    let meas = |cap: i64| CameraMeasurement {
        capture_us: cap,
        valid: true,
        position: Vector3::new(1.0, 0.0, 0.5),
        orientation: None,
        position_sigma: 0.002,
    };
    // One second of good frames.
    for k in 0..1000i64 {
        let m = (k % 33 == 0 && k >= 33).then(|| meas(k * DT_US - LATENCY_US));
        v.step(
            k * DT_US,
            &VsdcInputs {
                camera_pose: pose,
                measurement: m,
            },
            &mut est,
        );
    }
    assert!(!est.blind && !est.stop_approaching);
    let var0 = est.position_variance.x;
    // Then invalid frames only (target left the field of view).
    let mut last_var = var0;
    let mut blind_at = None;
    let mut stop_at = None;
    for k in 1000..1500i64 {
        let m = (k % 33 == 0).then(|| CameraMeasurement {
            valid: false,
            ..meas(k * DT_US - LATENCY_US)
        });
        v.step(
            k * DT_US,
            &VsdcInputs {
                camera_pose: pose,
                measurement: m,
            },
            &mut est,
        );
        assert!(
            est.position_variance.x >= last_var,
            "covariance must grow while blind"
        );
        last_var = est.position_variance.x;
        if est.blind && blind_at.is_none() {
            blind_at = Some(est.time_since_measurement);
        }
        if est.stop_approaching && stop_at.is_none() {
            stop_at = Some(est.time_since_measurement);
        }
    }
    assert!(last_var > 10.0 * var0);
    assert!((blind_at.unwrap() - 0.1).abs() < 0.0015, "{blind_at:?}");
    assert!((stop_at.unwrap() - 0.3).abs() < 0.0015, "{stop_at:?}");
    assert!(v.counters().invalid >= 15);
    // The estimate is still finite and near the last position (target was still).
    assert!((est.position - Vector3::new(1.0, 0.0, 0.5)).norm() < 0.01);
    // A frame from before the ring window is refused, not fused.
    v.step(
        1500 * DT_US,
        &VsdcInputs {
            camera_pose: pose,
            measurement: Some(meas(0)),
        },
        &mut est,
    );
    assert_eq!(est.outcome, MeasurementOutcome::OutOfWindow);
    assert!(est.stop_approaching);
}

#[test]
fn horizon_prediction_extrapolates_constant_velocity() {
    let mut v = Vsdc::new(VsdcConfig::default()).unwrap();
    let mut est = TargetEstimate::default();
    let truth = |t: f64| Vector3::new(0.5 + 0.2 * t, -0.1 * t, 1.0);
    for k in 0..3000i64 {
        let now = k * DT_US;
        let m = (k % 33 == 0 && k >= 33).then(|| {
            let cap = now - LATENCY_US;
            CameraMeasurement {
                capture_us: cap,
                valid: true,
                position: truth(cap as f64 * 1e-6),
                orientation: None,
                position_sigma: 0.001,
            }
        });
        step_fixed_camera(&mut v, now, m, &mut est);
    }
    let mut pred = [PredictedPoint::default(); 33];
    v.predict_horizon(&mut pred);
    let t_end = 2.999 + 0.033;
    assert!(
        (pred[32].position - truth(t_end)).norm() < 1e-3,
        "{:?}",
        pred[32]
    );
    assert!((pred[32].velocity - Vector3::new(0.2, -0.1, 0.0)).norm() < 1e-2);
    // Each step moves by v * dt.
    let step = (pred[1].position - pred[0].position) / 0.001;
    assert!((step - Vector3::new(0.2, -0.1, 0.0)).norm() < 1e-2);
}

#[test]
fn orientation_converges_to_a_rotating_target() {
    let mut v = Vsdc::new(VsdcConfig::default()).unwrap();
    let mut est = TargetEstimate::default();
    let w = Vector3::new(0.0, 0.0, 0.5); // rad/s about world z
    let rot = |t: f64| UnitQuaternion::from_scaled_axis(w * t);
    let cam = Isometry3::new(Vector3::new(0.1, 0.0, 1.0), Vector3::new(0.2, 0.0, 0.0));
    for k in 0..5000i64 {
        let now = k * DT_US;
        let m = (k % 33 == 0 && k >= 33).then(|| {
            let cap = now - LATENCY_US;
            CameraMeasurement {
                capture_us: cap,
                valid: true,
                position: Vector3::new(0.0, 0.0, 0.5),
                orientation: Some(cam.rotation.inverse() * rot(cap as f64 * 1e-6)),
                position_sigma: 0.001,
            }
        });
        v.step(
            now,
            &VsdcInputs {
                camera_pose: cam,
                measurement: m,
            },
            &mut est,
        );
    }
    let err = est.orientation.angle_to(&rot(4.999));
    assert!(err < 2e-3, "orientation error {err} rad");
    assert!(
        (est.angular_velocity - w).norm() < 0.01,
        "{}",
        est.angular_velocity
    );
}

#[test]
fn config_errors_name_the_field() {
    let bad = VsdcConfig {
        stop_after: 0.05,
        ..VsdcConfig::default()
    };
    assert_eq!(Vsdc::new(bad).unwrap_err().field, "vsdc.stop_after");
    let bad = VsdcConfig {
        dt: f64::NAN,
        ..VsdcConfig::default()
    };
    assert_eq!(bad.validate().unwrap_err().field, "vsdc.dt");
    let bad = VsdcConfig {
        model: MotionModel::DampedOscillator {
            omega: [1.0, -1.0, 1.0],
            zeta: [0.0; 3],
            center_psd: 1.0,
            accel_psd: 1.0,
            estimate_omega: true,
            fit_window: 60,
            omega_range: [0.5, 30.0],
        },
        ..VsdcConfig::default()
    };
    assert_eq!(bad.validate().unwrap_err().field, "vsdc.model.omega");
    let osc = |extra: &str| -> VsdcConfig {
        toml::from_str(&format!(
            "[model]\nkind = \"damped_oscillator\"\nomega = [3.0, 3.0, 6.0]\n\
             zeta = [0.03, 0.03, 0.06]\ncenter_psd = 1e-5\naccel_psd = 1e-3\n{extra}"
        ))
        .unwrap()
    };
    // Defaults: omega fixed unless asked; a 60-frame window.
    let c = osc("");
    assert!(matches!(
        c.model,
        MotionModel::DampedOscillator {
            estimate_omega: false,
            fit_window: 60,
            ..
        }
    ));
    assert!(Vsdc::new(osc("estimate_omega = true")).unwrap().omega() == Some([3.0, 3.0, 6.0]));
    for (extra, field) in [
        ("fit_window = 4", "vsdc.model.fit_window"),
        ("fit_window = 1000", "vsdc.model.fit_window"),
        ("omega_range = [2.0, 1.0]", "vsdc.model.omega_range"),
        ("omega_range = [0.0, 10.0]", "vsdc.model.omega_range"),
    ] {
        assert_eq!(osc(extra).validate().unwrap_err().field, field, "{extra}");
    }
    let parsed: Result<VsdcConfig, _> = toml::from_str("dt = 0.001\nbogus = 1\n");
    assert!(parsed.unwrap_err().to_string().contains("bogus"));
}

/// Errors of one model on the synthetic swing: the 1 kHz estimate and the N-step prediction.
struct PredictionResult {
    /// RMS of the 1 kHz estimate against the truth [mm].
    estimate_rms_mm: f64,
    /// RMS over the vision period: at each fused frame (33 ms after its capture), the
    /// predict_horizon points 1..=33 ms ahead against the truth [mm].
    horizon_rms_mm: f64,
    /// Worst horizon point [mm].
    horizon_max_mm: f64,
    omega: Option<[f64; 3]>,
}

/// The swing of `swing()` seen by the 30 Hz camera with 33 ms latency and 2 mm noise; errors
/// are taken from t = 4 s on (after the 2 s fit window has filled and settled).
fn predict_run(model: MotionModel) -> PredictionResult {
    const N: usize = 33;
    let mut v = Vsdc::new(VsdcConfig {
        model,
        ..VsdcConfig::default()
    })
    .unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let noise = Normal::new(0.0, 0.002).unwrap();
    let cam = fixed_camera(0.0);
    let mut pending: VecDeque<(i64, CameraMeasurement)> = VecDeque::new();
    let mut est = TargetEstimate::default();
    let mut horizon = [PredictedPoint::default(); N];
    let (mut est_sq, mut est_n) = (0.0, 0usize);
    let (mut hz_sq, mut hz_n, mut hz_max) = (0.0, 0usize, 0.0f64);
    for k in 0..10_000i64 {
        let now = k * DT_US;
        let t = now as f64 * 1e-6;
        if (k * 30) % 1000 < 30 {
            let n = Vector3::from_fn(|_, _| noise.sample(&mut rng));
            let p = cam.inverse() * nalgebra::Point3::from(swing(t));
            pending.push_back((
                now + LATENCY_US,
                CameraMeasurement {
                    capture_us: now,
                    valid: true,
                    position: p.coords + n,
                    orientation: None,
                    position_sigma: 0.002,
                },
            ));
        }
        let measurement = match pending.front() {
            Some((a, _)) if *a <= now => pending.pop_front().map(|(_, m)| m),
            _ => None,
        };
        v.step(
            now,
            &VsdcInputs {
                camera_pose: cam,
                measurement,
            },
            &mut est,
        );
        if t < 4.0 {
            continue;
        }
        let e = (est.position - swing(t)).norm() * 1e3;
        est_sq += e * e;
        est_n += 1;
        if est.outcome == MeasurementOutcome::Fused {
            v.predict_horizon(&mut horizon);
            for (i, p) in horizon.iter().enumerate() {
                let e = (p.position - swing(t + (i + 1) as f64 * 1e-3)).norm() * 1e3;
                hz_sq += e * e;
                hz_n += 1;
                hz_max = hz_max.max(e);
            }
        }
    }
    PredictionResult {
        estimate_rms_mm: (est_sq / est_n as f64).sqrt(),
        horizon_rms_mm: (hz_sq / hz_n as f64).sqrt(),
        horizon_max_mm: hz_max,
        omega: v.omega(),
    }
}

/// Constant acceleration vs the damped oscillator with the swing frequency known, configured
/// 25 % low, and configured 25 % low but estimated online.
#[test]
fn oscillator_with_online_omega_predicts_the_vision_period_best() {
    let w = std::f64::consts::TAU * 0.5;
    let osc = |scale: f64, estimate: bool| {
        let MotionModel::DampedOscillator {
            omega,
            zeta,
            center_psd,
            accel_psd,
            fit_window,
            omega_range,
            ..
        } = osc_model()
        else {
            unreachable!()
        };
        MotionModel::DampedOscillator {
            omega: omega.map(|o| o * scale),
            zeta,
            center_psd,
            accel_psd,
            estimate_omega: estimate,
            fit_window,
            omega_range,
        }
    };
    let ca = predict_run(MotionModel::default());
    let known = predict_run(osc(1.0, false));
    let wrong = predict_run(osc(0.75, false));
    let fitted = predict_run(osc(0.75, true));
    for (name, r) in [
        ("constant acceleration", &ca),
        ("oscillator, omega known", &known),
        ("oscillator, omega 25 % low", &wrong),
        ("oscillator, omega 25 % low + online fit", &fitted),
    ] {
        println!(
            "VSDC {name}: estimate RMS {:.2} mm; prediction over the vision period RMS {:.2} mm, \
             max {:.1} mm; omega {:?}",
            r.estimate_rms_mm, r.horizon_rms_mm, r.horizon_max_mm, r.omega
        );
    }
    let fw = fitted.omega.unwrap();
    // y swings at w. z (the pendulum arc) swings at 2 w with 5.6 mm amplitude, near the 2 mm
    // noise, and x does not swing: fits there explain too little and are rejected, so both keep
    // their configured start value (harmless: their displacement state stays near zero).
    // Measured: omega_y 3.154 (0.4 % off), x and z unchanged.
    assert!(
        (fw[1] - w).abs() < 0.03 * w,
        "fitted omega_y {} vs {w}",
        fw[1]
    );
    assert_eq!([fw[0], fw[2]], [0.75 * w, 1.5 * w]);
    // Measured RMS over the vision period: CA 4.68, known 2.16, 25 % low 5.39, fitted 2.22 mm.
    // The fit recovers what knowing omega gives, and beats both a wrong omega and CA.
    assert!(
        fitted.horizon_rms_mm < 1.15 * known.horizon_rms_mm + 0.1,
        "fitted {} vs known {}",
        fitted.horizon_rms_mm,
        known.horizon_rms_mm
    );
    assert!(fitted.horizon_rms_mm < 0.8 * wrong.horizon_rms_mm);
    assert!(known.horizon_rms_mm < ca.horizon_rms_mm);
    assert!(fitted.horizon_rms_mm < ca.horizon_rms_mm);
}

/// The bench's target (truth in run 20261213-184733): y swings +-0.22 m at 0.5 Hz around
/// x = 1.25 m, z on a 1 m pendulum's arc; undamped over the minute.
fn bench_swing(t: f64) -> Vector3<f64> {
    let y = 0.22 * (std::f64::consts::PI * t).cos();
    Vector3::new(1.25, y, 2.4 - (1.0 - y * y).sqrt())
}

/// What one run of [`lost_target_run`] saw.
struct LostRun {
    /// Largest distance of the estimate from the last fused frame while the target was out of
    /// view [m].
    max_drift_m: f64,
    /// Largest position sigma while out of view [m].
    max_sigma_m: f64,
    /// Estimate error at 100 ms and at 1 s after the frames came back [mm].
    err_100ms_mm: f64,
    err_1s_mm: f64,
    stop_approaching_after_return: bool,
    counters: VsdcCounters,
}

/// The hil bench run 20261213-184733 (default VSDC: constant acceleration, 30 Hz, 33 ms
/// latency): frames fused until 6.25 s, then the target out of the camera's view (every frame
/// `valid = false`) until 60 s, with the guest's ~45 ms whole-process stall once a second (no
/// control step; the frames that arrived meanwhile come with the next step). Here the frames
/// come back at 60 s.
fn lost_target_run() -> LostRun {
    let mut v = Vsdc::new(VsdcConfig::default()).unwrap();
    let mut est = TargetEstimate::default();
    let mut pending: VecDeque<(i64, CameraMeasurement)> = VecDeque::new();
    let (lost_at, back_at, end) = (6_300_000i64, 60_000_000i64, 61_000_000i64);
    let mut last_fused = Vector3::zeros();
    let mut run = LostRun {
        max_drift_m: 0.0,
        max_sigma_m: 0.0,
        err_100ms_mm: f64::NAN,
        err_1s_mm: f64::NAN,
        stop_approaching_after_return: true,
        counters: VsdcCounters::default(),
    };
    let mut k = 0i64;
    while k * DT_US < end {
        let now = k * DT_US;
        let t = now as f64 * 1e-6;
        if (k * 30) % 1000 < 30 {
            let valid = !(lost_at..back_at).contains(&now);
            pending.push_back((
                now + LATENCY_US,
                CameraMeasurement {
                    capture_us: now,
                    valid,
                    position: if valid {
                        bench_swing(t)
                    } else {
                        Vector3::zeros()
                    },
                    orientation: None,
                    position_sigma: 0.001,
                },
            ));
        }
        k += 1;
        // A 45 ms stall at each whole second: these steps never run.
        if now % 1_000_000 < 45_000 && now > 1_000_000 {
            continue;
        }
        let measurement = match pending.front() {
            Some((a, _)) if *a <= now => pending.pop_front().map(|(_, m)| m),
            _ => None,
        };
        step_fixed_camera(&mut v, now, measurement, &mut est);
        if est.outcome == MeasurementOutcome::Fused {
            last_fused = est.position;
        }
        if (lost_at + LATENCY_US..back_at).contains(&now) {
            run.max_drift_m = run.max_drift_m.max((est.position - last_fused).norm());
            run.max_sigma_m = run.max_sigma_m.max(est.position_variance.max().sqrt());
        }
        let e = (est.position - bench_swing(t)).norm() * 1e3;
        if now == back_at + LATENCY_US + 100_000 {
            run.err_100ms_mm = e;
        }
        if now == back_at + 1_000_000 - DT_US {
            run.err_1s_mm = e;
            run.stop_approaching_after_return = est.stop_approaching;
        }
    }
    run.counters = v.counters();
    run
}

#[test]
fn a_lost_target_is_held_not_extrapolated_and_reacquired() {
    let r = lost_target_run();
    eprintln!(
        "drift {:.3} m, sigma {:.3} m, back: {:.1} mm at 100 ms, {:.1} mm at 1 s, {:?}",
        r.max_drift_m, r.max_sigma_m, r.err_100ms_mm, r.err_1s_mm, r.counters
    );
    // Before the hold the constant-acceleration model extrapolated the last fused acceleration
    // for 54 s: drift 2.77 km, sigma 4.75 km (the bench: 2.3 km RMS). With it: 45 mm, 0.5 m.
    assert!(r.max_drift_m < 0.1, "drift {} m", r.max_drift_m);
    assert!(r.max_sigma_m <= 0.5, "sigma {} m", r.max_sigma_m);
    assert!(
        r.err_100ms_mm < 20.0,
        "error 100 ms after return {} mm",
        r.err_100ms_mm
    );
    assert!(
        r.err_1s_mm < 10.0,
        "error 1 s after return {} mm",
        r.err_1s_mm
    );
    assert!(!r.stop_approaching_after_return);
    assert_eq!(r.counters.reacquired, 1, "{:?}", r.counters);
}

/// Frames the gate refuses for longer than `blind_after` restart the track instead of locking
/// it out: a still target that jumps 0.3 m in y (a wrong fix, a new detection, a frame stamped
/// far off). Without the restart every frame was gated until the covariance had grown to the
/// jump / sqrt(gate_nis), 0.47 s later, while the estimate stayed on the old place.
#[test]
fn a_gated_out_track_restarts_from_the_frames() {
    let mut v = Vsdc::new(VsdcConfig::default()).unwrap();
    let mut est = TargetEstimate::default();
    let (a, b) = (Vector3::new(1.0, 0.0, 0.5), Vector3::new(1.0, 0.3, 0.5));
    let jump = 1_000_000i64;
    let mut err_at = |v: &mut Vsdc, until: i64| {
        let mut last = f64::NAN;
        for k in 0..until / DT_US {
            let now = k * DT_US;
            let cap = now - LATENCY_US;
            let m = (k % 33 == 0 && cap >= 0).then_some(CameraMeasurement {
                capture_us: cap,
                valid: true,
                position: if cap < jump { a } else { b },
                orientation: None,
                position_sigma: 0.001,
            });
            step_fixed_camera(v, now, m, &mut est);
            last = (est.position - b).norm();
        }
        last
    };
    // 200 ms after the jump was captured: the frames at +0, +33 and +66 ms are gated, the one
    // captured 100+ ms after the last fused frame restarts the track.
    let e = err_at(&mut v, jump + LATENCY_US + 200_000);
    let c = v.counters();
    assert!(e < 0.002, "{e} m from the new place, {c:?}");
    assert_eq!((c.reacquired, c.gated), (1, 3), "{c:?}");
}
