//! The run report on a synthetic log with known numbers: every metric comes out as constructed.

use std::path::Path;

use hil_tests::bench::scenario::{BenchScenario, Bounds};
use hil_tests::report::metrics::TorqueSource;
use hil_tests::report::{self, MetricParams, RunLog};
use lcm::log::LogWriter;
use lcmtypes::Message;
use lcmtypes::channels as ch;
use lcmtypes::hil::{
    BridgeStatus, BusStatus, ControllerStatus, JointCommand, KvsReference, OperatorCommand,
    TargetEstimate, TargetTruth,
};

const T0: i64 = 1_700_000_000_000_000;
const ARM_US: i64 = 500_000;
const END_US: i64 = 4_000_000;

/// Position error norm of the synthetic run at `t_us`: 0.2 m before arming, then a straight
/// line down to 0.02 m at 1.5 s, then 3 mm of alternating sign. Direction (0.6, 0.8, 0) until
/// 1.5 s, then x.
fn pose_error(t_us: i64, k: i64) -> [f64; 6] {
    let t = t_us as f64 * 1e-6;
    if t_us < 1_500_000 {
        let n = if t_us < ARM_US {
            0.2
        } else {
            0.2 - 0.18 * (t - 0.5)
        };
        [0.6 * n, 0.8 * n, 0.0, 0.0, 0.0, 0.05]
    } else {
        let s = if k % 2 == 0 { 1.0 } else { -1.0 };
        [0.003 * s, 0.0, 0.0, 0.0, 0.01 * s, 0.0]
    }
}

/// The target estimate becomes valid at 0.6 s (after arming): before, the controller has no
/// target and publishes a zero pose error, which the tracking metrics must skip.
const ESTIMATE_VALID_US: i64 = 600_000;

/// `hil.kvs_reference` as recorded before `tau_demand` was added: the current encoding with
/// the old fingerprint and without the `tau_demand` bytes.
fn legacy_kvs_reference(r: &KvsReference) -> Vec<u8> {
    let new = r.encode_to_vec().unwrap();
    let n = r.num_joints as usize;
    let mut old = 0x328e_9dc8_9630_589a_u64.to_be_bytes().to_vec();
    old.extend_from_slice(&new[8..28 + 24 * n]);
    old.extend_from_slice(&new[28 + 32 * n..]);
    old
}

/// RDC demand of joint 2 (limit 2 Nm) at step `k`: 5 % over on 9 steps, 10 % over on one.
fn tau_demand(k: i64) -> f64 {
    match k {
        2000 => 2.2,
        2001..=2009 => 2.1,
        _ => 1.0,
    }
}

fn write_synthetic(path: &Path) {
    write_synthetic_as(path, false)
}

/// The synthetic run; `legacy`: its references in the layout before `tau_demand`.
fn write_synthetic_as(path: &Path, legacy: bool) {
    let mut w = LogWriter::create(path).unwrap();
    for k in 0..(END_US / 1000) {
        let t = k * 1000;
        if t == ARM_US {
            let arm = OperatorCommand {
                utime: t,
                seq: 0,
                command: OperatorCommand::ARM,
                source: "test".into(),
            };
            w.write_message(T0 + t, ch::HIL_OPERATOR, &arm).unwrap();
        }
        // Three commands never arrive (seq 100..=102): 3 dropped, one 4 ms period.
        if !(100..=102).contains(&k) {
            // The command is clamped to the limits, as the controller does.
            let cmd = JointCommand {
                utime: t,
                seq: k,
                session_id: 1,
                mode: JointCommand::TORQUE,
                num_joints: 2,
                tau_motor: vec![-1.0, tau_demand(k).min(2.0)],
            };
            w.write_message(T0 + t, ch::HIL_JOINT_COMMAND, &cmd)
                .unwrap();
        }
        let r = KvsReference {
            utime: t,
            seq: k,
            num_joints: 2,
            q_d: vec![0.0; 2],
            qd_d: vec![0.0; 2],
            qdd_d: vec![0.0; 2],
            tau_demand: vec![-1.0, tau_demand(k)],
            pose_error: if t < ESTIMATE_VALID_US {
                [0.0; 6]
            } else {
                pose_error(t, k)
            },
        };
        if legacy {
            w.write_event(T0 + t, ch::HIL_KVS_REFERENCE, &legacy_kvs_reference(&r))
                .unwrap();
        } else {
            w.write_message(T0 + t, ch::HIL_KVS_REFERENCE, &r).unwrap();
        }
        let truth = TargetTruth {
            utime: t,
            seq: k,
            position: [1.0, 0.0, 1.0],
            orientation: [1.0, 0.0, 0.0, 0.0],
            ..Default::default()
        };
        w.write_message(T0 + t, ch::HIL_TARGET_TRUTH, &truth)
            .unwrap();
        let est = TargetEstimate {
            utime: t,
            seq: k,
            valid: t >= ESTIMATE_VALID_US,
            position: [1.001, 0.0, 1.0],
            orientation: [1.0, 0.0, 0.0, 0.0],
            ..Default::default()
        };
        w.write_message(T0 + t, ch::HIL_TARGET_ESTIMATE, &est)
            .unwrap();
        if k % 100 == 99 {
            let i = k / 100;
            let st = ControllerStatus {
                utime: t,
                seq: i,
                mode: ControllerStatus::MODE_RUNNING,
                window_cycles: 100,
                window_overruns: i64::from(i == 20) * 7,
                total_overruns: if i >= 20 { 7 } else { 0 },
                compute_time_max_us: if i == 5 { 42.0 } else { 10.0 },
                num_joints: 2,
                saturation: vec![0; 2],
                qp_status: ControllerStatus::QP_SOLVED,
                qp_solve_time_us: 100.0 + i as f64,
                qp_solve_time_max_us: if i == 30 { 500.0 } else { 150.0 },
                qp_fallbacks: if i >= 30 { 2 } else { 0 },
                ..Default::default()
            };
            w.write_message(T0 + t, ch::HIL_CONTROLLER_STATUS, &st)
                .unwrap();
            let b = BridgeStatus {
                utime: t,
                seq: i,
                num_buses: 1,
                buses: vec![BusStatus {
                    name: "can0".into(),
                    load: if i % 2 == 0 { 0.3 } else { 0.5 },
                    error_frames: i,
                    ..Default::default()
                }],
                overruns: 1,
                ..Default::default()
            };
            w.write_message(T0 + t, ch::HIL_BRIDGE_STATUS, &b).unwrap();
        }
    }
    // One payload that is not a joint status, and one channel the project does not define.
    w.write_event(T0 + END_US, ch::HIL_JOINT_STATUS, &[1, 2, 3])
        .unwrap();
    w.write_event(T0 + END_US, "SOMETHING_ELSE", &[0]).unwrap();
    w.flush().unwrap();
}

fn params() -> MetricParams {
    MetricParams {
        torque_limits: vec![4.0, 2.0],
        convergence_threshold_m: 0.01,
        approach_radius_m: 0.1,
    }
}

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol
}

#[test]
fn synthetic_log_gives_the_constructed_metrics() {
    let dir = tempfile::tempdir().unwrap();
    let log_path = dir.path().join("run.lcm");
    write_synthetic(&log_path);
    let r = report::write_report(&log_path, dir.path(), &params()).unwrap();
    let m = &r.metrics;

    assert!(close(m.duration_s, 4.0, 1e-9), "{}", m.duration_s);
    let t = m.tracking.as_ref().unwrap();
    assert!(close(t.start_s, 0.5, 1e-9));
    // The first valid estimate is at 0.6 s: 0.2 - 0.18 * 0.1 m (not the zero published before).
    assert!(close(t.initial_position_error_m, 0.182, 1e-12), "{t:?}");
    // The last sample >= 10 mm is at 1.499 s; 1.5 s - 0.5 s (arming) = 1.0 s.
    assert!(close(t.convergence_time_s.unwrap(), 1.0, 1e-9), "{t:?}");
    assert!(
        close(t.steady_rms_position_m.unwrap(), 0.003, 1e-12),
        "{t:?}"
    );
    assert!(close(t.steady_max_position_m.unwrap(), 0.003, 1e-12));
    assert!(close(t.steady_rms_orientation_rad.unwrap(), 0.01, 1e-12));
    // Direction (0.6, 0.8, 0): acos(0.6) = 53.130 deg from x.
    assert!(
        close(t.approach_angle_deg.unwrap(), 53.130_102, 1e-4),
        "{t:?}"
    );
    assert!(close(t.vsdc_residual_rms_m.unwrap(), 0.001, 1e-9));

    // From the demand before the clamp (the commands never exceed 2 Nm), while armed: the
    // 3500 references from 0.5 s on.
    let tq = m.torque.as_ref().unwrap();
    assert_eq!(tq.source, TorqueSource::KvsDemand);
    assert!(close(tq.worst_excess_percent, 10.0, 1e-9), "{tq:?}");
    assert_eq!(tq.worst_joint, Some(1));
    assert!(close(tq.worst_time_s.unwrap(), 2.0, 1e-9));
    assert_eq!(tq.commands_over_limit, 10);
    assert_eq!(tq.commands, 3500);
    assert!(close(tq.peak_ratio[0], 0.25, 1e-12) && close(tq.peak_ratio[1], 1.1, 1e-12));
    assert_eq!(tq.worst_excess_percent_per_joint[0], 0.0);
    assert!(close(tq.worst_excess_percent_per_joint[1], 10.0, 1e-9));
    assert_eq!(tq.over_fraction_per_joint[0], 0.0);
    assert!(close(tq.over_fraction_per_joint[1], 10.0 / 3500.0, 1e-15));

    let c = m.controller.as_ref().unwrap();
    assert_eq!(
        (c.period_p50_us, c.period_p99_us, c.period_max_us),
        (Some(1000.0), Some(1000.0), Some(4000.0))
    );
    assert_eq!(
        (c.total_overruns, c.window_overruns, c.window_cycles),
        (7, 7, 4000)
    );
    assert_eq!(c.compute_time_max_us, Some(42.0));
    assert_eq!(c.qp_fallbacks, 2);
    // Solve times 100..=139 us over 40 statuses: nearest-rank p50 is the 20th, 119 us.
    assert_eq!(c.qp_solve_p50_us, Some(119.0));
    assert_eq!(c.qp_solve_p99_us, Some(139.0));
    assert_eq!(c.qp_solve_max_us, Some(500.0));
    assert_eq!(c.qp_status_counts.get("solved"), Some(&40));

    assert_eq!(m.dropped_messages, 3);
    assert_eq!(m.undecodable_messages, 1);
    assert_eq!(m.unknown_channel_events, 1);
    assert_eq!(m.channels[ch::HIL_JOINT_COMMAND].dropped, 3);
    assert!(close(
        m.channels[ch::HIL_KVS_REFERENCE].rate_hz,
        1000.0,
        1e-6
    ));
    assert_eq!(m.bridge_overruns, Some(1));
    assert_eq!(m.buses.len(), 1);
    let b = &m.buses[0];
    assert!(close(b.load_mean, 0.4, 1e-12) && close(b.load_max, 0.5, 1e-12));
    assert_eq!(b.error_frames, 39);

    // Every plot is a PNG of real content; the JSON summary reads back.
    for name in [
        "target_wrist.png",
        "error_norm.png",
        "torque.png",
        "approach.png",
        "cycle_qp.png",
    ] {
        let bytes = std::fs::read(dir.path().join(name)).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{name}");
        assert!(bytes.len() > 10_000, "{name}: {} bytes", bytes.len());
    }
    let back = report::load_metrics(dir.path(), &MetricParams::default()).unwrap();
    // (serde_json's default float parsing may differ in the last bit, so compare loosely.)
    assert_eq!(back.torque.as_ref().unwrap().commands_over_limit, 10);
    assert_eq!(back.controller.as_ref().unwrap().qp_fallbacks, 2);
    let bt = back.tracking.as_ref().unwrap();
    assert!(close(bt.convergence_time_s.unwrap(), 1.0, 1e-12));
    assert!(close(bt.steady_rms_position_m.unwrap(), 0.003, 1e-12));
    assert_eq!(back.channels.len(), m.channels.len());
    let md = std::fs::read_to_string(dir.path().join(report::SUMMARY_MD)).unwrap();
    assert!(md.contains("| convergence time [s] | 1 |"), "{md}");
    assert!(
        md.contains("| worst torque excess over limit [%] | 10 |"),
        "{md}"
    );
    assert!(md.contains("| HIL_JOINT_COMMAND | 3997 |"), "{md}");
    assert!(md.contains("`HIL_KVS_REFERENCE.tau_demand`"), "{md}");
    // Per joint: limit, peak ratio, worst excess, steps over [%] (10 of 3500).
    assert!(md.contains("| 2 | 2 | 1.100 | 10 | 0.286 |"), "{md}");
    // HIL_KEEP_RUNS=1 keeps the report to look at, as the harness does with its run dirs.
    if std::env::var_os("HIL_KEEP_RUNS").is_some() {
        eprintln!("report kept in {}", dir.keep().display());
    }
}

#[test]
fn report_binary_writes_a_report_and_compares_two_runs() {
    let dir = tempfile::tempdir().unwrap();
    let log_path = dir.path().join("run.lcm");
    write_synthetic(&log_path);
    let exe = env!("CARGO_BIN_EXE_report");
    let a = dir.path().join("a");
    let out = std::process::Command::new(exe)
        .arg(&log_path)
        .args(["--out", a.to_str().unwrap(), "--torque-limits", "4,2"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{out:?}");
    assert!(a.join("summary.json").is_file() && a.join("torque.png").is_file());
    // B: the same log given as a log and without torque limits: same tracking, no excess.
    let cmp = dir.path().join("cmp.md");
    let out = std::process::Command::new(exe)
        .arg("compare")
        .arg(&a)
        .arg(&log_path)
        .args(["--out", cmp.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(out.status.success(), "{out:?}");
    let text = std::fs::read_to_string(&cmp).unwrap();
    assert!(
        text.contains("| worst torque excess over limit [%] | 10 | - | - |"),
        "{text}"
    );
    assert!(
        text.contains("| convergence time [s] | 1 | 1 | 0 |"),
        "{text}"
    );
    assert_eq!(String::from_utf8_lossy(&out.stdout), text);

    // A missing log is an error that names the file.
    let out = std::process::Command::new(exe)
        .arg(dir.path().join("nope.lcm"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("nope.lcm"),
        "{out:?}"
    );
}

#[test]
fn truncated_log_is_an_error_naming_file_and_offset() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("run.lcm");
    write_synthetic(&p);
    let bytes = std::fs::read(&p).unwrap();
    std::fs::write(&p, &bytes[..bytes.len() - 2]).unwrap();
    let e = RunLog::open(&p).unwrap_err().to_string();
    assert!(e.contains("run.lcm") && e.contains("event at byte"), "{e}");
}

#[test]
fn bounds_flag_exactly_the_violated_metrics() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("run.lcm");
    write_synthetic(&p);
    let m = report::compute(&RunLog::open(&p).unwrap(), &params());
    let pass = Bounds {
        max_convergence_time_s: Some(1.5),
        max_steady_rms_position_m: Some(0.004),
        max_torque_excess_percent: Some(12.0),
        min_peak_torque_ratio: Some(1.05),
        max_approach_angle_deg: Some(60.0),
        max_dropped_messages: Some(3),
        ..Default::default()
    };
    assert_eq!(pass.check(&m), Vec::<String>::new());
    let fail = Bounds {
        max_convergence_time_s: Some(0.9),
        max_steady_rms_position_m: Some(0.002),
        max_torque_excess_percent: Some(5.0),
        min_approach_angle_deg: Some(60.0),
        max_dropped_messages: Some(2),
        max_qp_fallbacks: Some(1),
        ..Default::default()
    };
    let v = fail.check(&m);
    assert_eq!(v.len(), 6, "{v:#?}");
    assert!(v[0].starts_with("convergence time 1.000 s"), "{v:#?}");
    assert!(
        v.iter()
            .any(|l| l == "worst torque excess 10.00 % (joint 2) > 5 %"),
        "{v:#?}"
    );
}

#[test]
fn scenario_errors_name_file_and_field() {
    let p = Path::new("/nowhere/s.toml");
    let bad = "description = \"x\"\ntopology = \"sim\"\nduration_s = -1.0\nplant = \"p.toml\"\n";
    let e = BenchScenario::parse(bad, p).unwrap_err().to_string();
    assert!(e.contains("s.toml") && e.contains("duration_s"), "{e}");
    let unknown = "description = \"x\"\ntopology = \"lab\"\nduration_s = 1.0\nplant = \"p.toml\"\n";
    let e = BenchScenario::parse(unknown, p).unwrap_err().to_string();
    assert!(e.contains("s.toml") && e.contains("topology"), "{e}");
    let ok = "description = \"x\"\ntopology = \"hil\"\nduration_s = 2.0\nplant = \"../p.toml\"\n";
    let s = BenchScenario::parse(ok, p).unwrap();
    assert_eq!(s.plant, Path::new("/nowhere/../p.toml"));
    assert_eq!(s.name, "s");
}

#[test]
fn empty_and_garbage_logs_still_give_a_report() {
    let dir = tempfile::tempdir().unwrap();
    let empty = dir.path().join("empty.lcm");
    std::fs::write(&empty, b"").unwrap();
    let r = report::write_report(&empty, &dir.path().join("e"), &params()).unwrap();
    assert_eq!(r.metrics.duration_s, 0.0);
    assert!(r.metrics.tracking.is_none() && r.metrics.torque.is_none());
    assert!(
        r.markdown.contains("| convergence time [s] | - |"),
        "{}",
        r.markdown
    );

    // Every known channel with a payload that decodes as nothing, plus NaN pose errors.
    let g = dir.path().join("garbage.lcm");
    let mut w = LogWriter::create(&g).unwrap();
    for (i, (c, _)) in ch::ALL.iter().enumerate() {
        w.write_event(T0 + i as i64, c, &[0xff; 7]).unwrap();
    }
    let nan = KvsReference {
        pose_error: [f64::NAN; 6],
        ..Default::default()
    };
    w.write_message(T0 + 100, ch::HIL_KVS_REFERENCE, &nan)
        .unwrap();
    w.flush().unwrap();
    let r = report::write_report(&g, &dir.path().join("g"), &params()).unwrap();
    assert_eq!(r.metrics.undecodable_messages, ch::ALL.len() as u64);
    assert!(r.metrics.tracking.is_none(), "{:?}", r.metrics.tracking);
    assert!(dir.path().join("g/error_norm.png").is_file());
}

#[test]
fn a_log_without_tau_demand_falls_back_to_the_clamped_command_and_says_so() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("old.lcm");
    write_synthetic_as(&p, true);
    let r = report::write_report(&p, dir.path(), &params()).unwrap();
    let m = &r.metrics;
    let refs = &m.channels[ch::HIL_KVS_REFERENCE];
    assert_eq!((refs.legacy, refs.undecodable), (4000, 0), "{refs:?}");
    // Tracking reads the old layout exactly as the new one.
    let t = m.tracking.as_ref().unwrap();
    assert!(close(t.convergence_time_s.unwrap(), 1.0, 1e-9), "{t:?}");
    assert!(close(t.initial_position_error_m, 0.182, 1e-12), "{t:?}");
    // The clamped command never exceeds the limit: the excess is invisible, and the summary
    // says which torque it used.
    let tq = m.torque.as_ref().unwrap();
    assert_eq!(tq.source, TorqueSource::JointCommand);
    assert_eq!((tq.worst_excess_percent, tq.commands_over_limit), (0.0, 0));
    assert_eq!(tq.commands, 4000 - 3);
    assert!(close(tq.peak_ratio[1], 1.0, 1e-12));
    assert!(r.markdown.contains("FALLBACK"), "{}", r.markdown);
    assert!(r.markdown.contains("older layout"), "{}", r.markdown);
}

/// After DISARM the plant is braked or falls: the error it then shows is not tracking, and
/// neither convergence nor the steady figures may count it.
#[test]
fn tracking_ends_at_disarm() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("run.lcm");
    let mut w = LogWriter::create(&p).unwrap();
    let op = |command, seq| OperatorCommand {
        utime: 0,
        seq,
        command,
        source: "test".into(),
    };
    w.write_message(T0, ch::HIL_OPERATOR, &op(OperatorCommand::ARM, 1))
        .unwrap();
    for k in 0..2000i64 {
        let t = k * 1000;
        if t == 1_500_000 {
            w.write_message(T0 + t, ch::HIL_OPERATOR, &op(OperatorCommand::DISARM, 2))
                .unwrap();
        }
        // 0.1 m until 0.5 s, then 2 mm; after DISARM (1.5 s) the arm falls away: 0.3 m.
        let e = match t {
            0..500_000 => 0.1,
            500_000..1_500_000 => 0.002,
            _ => 0.3,
        };
        let r = KvsReference {
            utime: t,
            seq: k,
            pose_error: [e, 0.0, 0.0, 0.0, 0.0, 0.0],
            ..Default::default()
        };
        w.write_message(T0 + t, ch::HIL_KVS_REFERENCE, &r).unwrap();
    }
    w.flush().unwrap();
    let m = report::compute(&RunLog::open(&p).unwrap(), &params());
    let t = m.tracking.unwrap();
    assert!(close(t.convergence_time_s.unwrap(), 0.5, 1e-9), "{t:?}");
    assert!(close(t.steady_window_s[1], 1.5, 1e-9), "{t:?}");
    assert!(
        close(t.steady_max_position_m.unwrap(), 0.002, 1e-12),
        "{t:?}"
    );
}

/// A `summary.json` written before the torque source and per-joint figures existed still loads
/// (`report compare` against an earlier run), read as the clamped-command source it used.
#[test]
fn an_older_summary_json_still_loads() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("run.lcm");
    write_synthetic(&p);
    let r = report::write_report(&p, dir.path(), &params()).unwrap();
    let js = dir.path().join(report::SUMMARY_JSON);
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&js).unwrap()).unwrap();
    let t = v["torque"].as_object_mut().unwrap();
    for k in [
        "source",
        "worst_excess_percent_per_joint",
        "over_fraction_per_joint",
    ] {
        assert!(t.remove(k).is_some(), "{k}");
    }
    for c in v["channels"].as_object_mut().unwrap().values_mut() {
        c.as_object_mut().unwrap().remove("legacy");
    }
    std::fs::write(&js, v.to_string()).unwrap();
    let old = report::load_metrics(dir.path(), &MetricParams::default()).unwrap();
    let md = report::summary::compare_markdown("old", &old, "new", &r.metrics);
    assert!(md.contains("not comparable"), "{md}");
    let tq = old.torque.unwrap();
    assert_eq!(tq.source, TorqueSource::JointCommand);
    assert!(tq.over_fraction_per_joint.is_empty());
    assert_eq!(
        tq.commands_over_limit,
        r.metrics.torque.unwrap().commands_over_limit
    );
}
