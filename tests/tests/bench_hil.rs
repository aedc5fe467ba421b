//! The bench end to end in the hil topology with the real processes: `controller` (on the
//! host) <-LCM over the tap link-> `hil-bridge` <-vcan0/vcan1-> `virtual-drives` (in the vcan
//! machine: the UML guest when the host kernel has no vcan), running the default scenario
//! (Fig 12, constrained optimal KVS) for a few seconds. Checks that the drives boot and arm,
//! the controller commands torque for the whole run, the bridge never quick-stops, the LCM log
//! (nothing lost at the recorder, no seq gap) and the candump log are recorded and decode, the
//! report with the guest's timing floor is written, and the loop converges.
//!
//! The scenario's convergence and steady-error bounds (those of the sim topology and the
//! lockstep Fig 12 test) are asserted on metrics recomputed from the raw log, and the arm must
//! stand still under the drives' holding brakes until ARM (before virtual-drives had brakes it
//! fell 23-38 motor rad there and half the runs lost the target). Measured on a quiet guest
//! with the bench's `--sync-on-command`: 1.17 s / 15.0 mm, 1.79 s / 13.5 mm, 1.82 s / 13.3 mm.
//!
//! Host load decides the guest's timing (whole-guest freezes of 40-150 ms while anything else
//! runs on the host's CPUs, longer with a second guest on the same CPU): an attempt whose
//! bridge missed more than [`MAX_MISSED`] of its slots, or saw a SYNC gap longer than the
//! drives' SYNC-loss limit, is not evidence either way and is retried (up to [`ATTEMPTS`]
//! runs); each attempt's numbers are printed. The bridge runs with the bench's guest watchdog
//! (`hil_tests::bench::GUEST_WATCHDOG_US`).

use std::path::{Path, PathBuf};
use std::process::Command;

use hil_tests::bench::scenario::BenchScenario;
use hil_tests::report::{self, RunLog};
use lcmtypes::channels as ch;

const WORKSPACE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/..");
const BENCH: &str = env!("CARGO_BIN_EXE_bench");
/// Bench runs tried before the test gives up on getting a quiet enough guest.
const ATTEMPTS: usize = 3;
/// Largest fraction of the bridge's 1 kHz slots an attempt may have missed to be judged.
const MAX_MISSED: f64 = 0.05;
/// Run length [s]: the scenario's convergence bound is 3 s, the steady window the rest.
const DURATION_S: f64 = 5.0;
/// The bench's `--sync-loss-cycles` for virtual-drives, in µs of SYNC gap at 1 kHz.
const SYNC_LOSS_US: f64 = 100_000.0;

/// Builds the hil binaries in release (debug misses the 1 kHz deadlines); returns their dir.
fn release_bins() -> PathBuf {
    let target = Path::new(BENCH).parent().unwrap().parent().unwrap();
    let out = Command::new(option_env!("CARGO").unwrap_or("cargo"))
        .current_dir(WORKSPACE)
        .args(["build", "--release"])
        .args(["-p", "sim-plant", "--bin", "virtual-drives"])
        .args(["-p", "hil-bridge", "--bin", "hil-bridge"])
        .args(["-p", "controller", "--bin", "controller"])
        .args(["-p", "hil-tests", "--bin", "can-floor"])
        .env("CARGO_TARGET_DIR", target)
        .output()
        .expect("running cargo build");
    assert!(
        out.status.success(),
        "cargo build of the hil binaries failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    target.join("release")
}

/// `key value` of the bridge's exit stats, the first number after `key`.
fn stat(bridge_log: &str, key: &str) -> Option<f64> {
    bridge_log
        .lines()
        .find(|l| l.starts_with(key))?
        .split_whitespace()
        .nth(1)?
        .parse()
        .ok()
}

/// The first number after `word` on the bridge stats line starting with `key`.
fn stat_after(bridge_log: &str, key: &str, word: &str) -> Option<f64> {
    let line = bridge_log.lines().find(|l| l.starts_with(key))?;
    let mut it = line.split_whitespace();
    it.find(|w| *w == word)?;
    it.next()?.parse().ok()
}

struct Attempt {
    run: PathBuf,
    code: Option<i32>,
    text: String,
    bridge_log: String,
    missed: f64,
    /// Longest SYNC lateness the bridge saw [us].
    sync_gap_us: f64,
    /// Largest joint motion before ARM [motor rad] (see the module doc: no brakes).
    fall_rad: f64,
}

/// Largest motion of any joint over the statuses before the first session [motor rad];
/// statuses before the first TPDOs (all zero) are skipped.
fn motion_before_arm(log: &RunLog) -> f64 {
    let before: Vec<_> = log
        .status
        .iter()
        .map(|(_, s)| s)
        .take_while(|s| s.session_id == 0)
        .filter(|s| s.q_motor.iter().any(|q| *q != 0.0))
        .collect();
    let Some(first) = before.first() else {
        return 0.0;
    };
    before
        .iter()
        .flat_map(|s| {
            s.q_motor
                .iter()
                .zip(&first.q_motor)
                .map(|(q, q0)| (q - q0).abs())
        })
        .fold(0.0, f64::max)
}

fn attempt(root: &Path, bins: &Path, k: usize) -> Attempt {
    let run = root.join(format!("run{k}"));
    let out = Command::new(BENCH)
        .current_dir(root)
        .args(["--scenario", "m16ib_constrained", "--topology", "hil"])
        .args(["--duration", &DURATION_S.to_string()])
        .arg("--bins")
        .arg(bins)
        .arg("--out")
        .arg(&run)
        .arg("--no-build")
        .output()
        .unwrap();
    let text = format!(
        "{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let bridge_log = std::fs::read_to_string(run.join("hil-bridge.log")).unwrap_or_default();
    let cycles = stat(&bridge_log, "cycles").unwrap_or(0.0);
    let lost = stat(&bridge_log, "missed_cycles").unwrap_or(f64::INFINITY);
    Attempt {
        code: out.status.code(),
        missed: lost / (cycles + lost).max(1.0),
        sync_gap_us: stat_after(&bridge_log, "sync_jitter_us", "max").unwrap_or(f64::INFINITY),
        fall_rad: RunLog::open(&run.join("run.lcm"))
            .map_or(f64::INFINITY, |l| motion_before_arm(&l)),
        run,
        text,
        bridge_log,
    }
}

#[test]
fn hil_bench_with_the_real_controller_converges_within_the_scenario_bounds() {
    let root = tempfile::tempdir().unwrap();
    let bins = release_bins();
    let mut tried = Vec::new();
    let a = loop {
        let a = attempt(root.path(), &bins, tried.len() + 1);
        let line = format!(
            "attempt {}: exit {:?}, bridge missed {:.2} % of its slots, longest SYNC gap {} us, \
             arm fell {:.1} motor rad before ARM, {}",
            tried.len() + 1,
            a.code,
            100.0 * a.missed,
            a.sync_gap_us,
            a.fall_rad,
            a.bridge_log
                .lines()
                .find(|l| l.starts_with("safety_counts"))
                .unwrap_or("-")
        );
        eprintln!("{line}");
        tried.push(line);
        let quiet = a.missed <= MAX_MISSED && a.sync_gap_us < SYNC_LOSS_US;
        if quiet || tried.len() == ATTEMPTS {
            break a;
        }
    };
    assert!(
        a.missed <= MAX_MISSED && a.sync_gap_us < SYNC_LOSS_US,
        "no attempt had a quiet enough guest (at most {:.0} % missed slots, SYNC gaps under \
         {SYNC_LOSS_US} us):\n{}\nlast run:\n{}",
        100.0 * MAX_MISSED,
        tried.join("\n"),
        a.text
    );
    let text = &a.text;
    assert!(
        a.fall_rad < 0.01,
        "the arm moved {} motor rad before ARM (holding brakes)",
        a.fall_rad
    );

    // No safety stop: the bridge's watchdog never found the command stream gone.
    let stops = stat_after(&a.bridge_log, "safety_counts", "safety_stops");
    assert_eq!(stops, Some(0.0), "{}\n{text}", a.bridge_log);

    let log = RunLog::open(&a.run.join("run.lcm")).unwrap();
    for (name, c) in &log.channels {
        assert_eq!(c.undecodable, 0, "{name}: {c:?}");
    }
    let js = &log.channels[ch::HIL_JOINT_STATUS];
    assert!(js.events > 1000, "{js:?}\n{text}");
    let cmds = &log.channels[ch::HIL_JOINT_COMMAND];
    assert!(cmds.events > 1000, "{cmds:?}\n{text}");
    // The bridge reported all six drives with their node ids 1..=6.
    let (_, last) = log.bridge.last().unwrap();
    let mut nodes: Vec<i8> = last.drives.iter().map(|d| d.node_id).collect();
    nodes.sort();
    assert_eq!(nodes, [1, 2, 3, 4, 5, 6]);

    // candump -L lines: "(sec.usec) vcanN ID#DATA", SYNC (0x080) and target torque RPDOs.
    let can = std::fs::read_to_string(a.run.join("candump.log")).unwrap();
    let lines: Vec<&str> = can.lines().collect();
    assert!(lines.len() > 10_000, "{} candump lines", lines.len());
    for l in lines.iter().take(50) {
        let f: Vec<&str> = l.split(' ').collect();
        assert!(
            f.len() == 3 && f[0].starts_with('(') && f[1].starts_with("vcan") && f[2].contains('#'),
            "{l}"
        );
    }
    assert!(lines.iter().any(|l| l.ends_with(" 080#")), "no SYNC frame");
    assert!(a.run.join("summary.md").is_file() && a.run.join("torque.png").is_file());

    // The tracking metrics, recomputed here from the raw log.
    let sc = BenchScenario::load(&Path::new(WORKSPACE).join("scenarios/m16ib_constrained.toml"))
        .unwrap();
    let out = root.path().join("report");
    std::fs::create_dir_all(&out).unwrap();
    let r =
        report::write_report(&a.run.join("run.lcm"), &out, &sc.metric_params().unwrap()).unwrap();
    let tr = r.metrics.tracking.as_ref();
    eprintln!(
        "convergence {:?} s, steady RMS {:?} m ({})",
        tr.and_then(|t| t.convergence_time_s),
        tr.and_then(|t| t.steady_rms_position_m),
        tried.join("; ")
    );
    let violations = sc.bounds.check(&r.metrics);
    assert!(violations.is_empty(), "{violations:?}\n{text}");
    // The bench's own summary has the recorder's losses and the timing beside the floor.
    let m = report::load_metrics(&a.run, &Default::default()).unwrap();
    let rec = m.recorder.expect("recorder counts in summary.json");
    assert_eq!(rec.dropped(), 0, "{rec:?}\n{text}");
    assert_eq!(m.dropped_messages, 0, "seq gaps in the log\n{text}");
    let t = m.timing.expect("timing against the floor in summary.json");
    assert!(t.floor.cycles > 2900, "{:?}", t.floor);
    assert_eq!(t.goals.len(), 2);
    eprintln!(
        "timing: missed {:.3} % (floor {:.3} %), command -> feedback p50/p99 {:.0}/{:.0} us \
         (floor round trip {}/{} us); goals: {:?}",
        100.0 * t.bridge.miss_rate(),
        100.0 * t.floor.miss_rate,
        t.bridge.cmd_to_feedback_p50_us,
        t.bridge.cmd_to_feedback_p99_us,
        t.floor.rtt_p50_us,
        t.floor.rtt_p99_us,
        t.goals
            .iter()
            .map(|g| (&g.name, g.pass))
            .collect::<Vec<_>>()
    );
    let md = std::fs::read_to_string(a.run.join("summary.md")).unwrap();
    assert!(md.contains("## Timing against the guest's floor"), "{md}");
    // The KVS reports a zero error while it holds (no reachable target): the bounds must not
    // pass on a law that stopped tracking.
    let late: Vec<_> = log
        .reference
        .iter()
        .filter(|(t, _)| *t > log.t_end - 2.0)
        .collect();
    let holding = late
        .iter()
        .filter(|(_, k)| k.pose_error[..3].iter().all(|e| *e == 0.0))
        .count();
    assert!(
        !late.is_empty() && holding * 20 < late.len(),
        "the KVS held (zero error) in {holding} of the last {} references",
        late.len()
    );
    // The controller commanded torque (mode TORQUE) for most of the armed run.
    let torque = log
        .commands
        .iter()
        .filter(|(_, c)| c.mode == lcmtypes::hil::JointCommand::TORQUE)
        .count();
    assert!(
        torque as f64 > 0.9 * 1000.0 * DURATION_S,
        "{torque} torque commands recorded in {DURATION_S} s\n{text}"
    );
    assert_eq!(a.code, Some(0), "{text}");
}
