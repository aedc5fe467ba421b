//! The bench end to end in the sim topology: the real `sim-plant` (2-DOF planar arm) in a
//! fresh network namespace under the bench supervisor, with a stand-in controller script
//! (the `controller` binary may not exist yet; when it does, the shipped scenarios run it).
//! Checks the recorded log decodes, arming reached the plant, the report is written, the run
//! leaves no process behind, and a dying process is named with a non-zero exit.

use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use hil_tests::report::RunLog;
use lcmtypes::channels as ch;
use lcmtypes::hil::OperatorCommand;

const WORKSPACE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/..");
const BENCH: &str = env!("CARGO_BIN_EXE_bench");

/// Builds `sim-plant` and `controller` in release (a debug build runs the 1 kHz plant ~15x
/// slower than real time here) next to this test's profile directory; returns the directory.
fn release_bins() -> PathBuf {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(build_release).clone()
}

fn sim_plant_bin() -> PathBuf {
    release_bins().join("sim-plant")
}

fn build_release() -> PathBuf {
    let target = Path::new(BENCH).parent().unwrap().parent().unwrap();
    let mut c = Command::new(option_env!("CARGO").unwrap_or("cargo"));
    c.current_dir(WORKSPACE)
        .args([
            "build",
            "--release",
            "-p",
            "sim-plant",
            "--bin",
            "sim-plant",
        ])
        .args(["-p", "controller", "--bin", "controller"])
        .env("CARGO_TARGET_DIR", target);
    let out = c
        .output()
        .expect("running cargo build for sim-plant and controller");
    assert!(
        out.status.success(),
        "cargo build --release -p sim-plant -p controller failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    target.join("release")
}

/// A bin dir with the real sim-plant and `controller` as the given shell script.
fn bin_dir(root: &Path, controller_script: &str) -> PathBuf {
    let d = root.join("bin");
    std::fs::create_dir_all(&d).unwrap();
    std::os::unix::fs::symlink(sim_plant_bin(), d.join("sim-plant")).unwrap();
    let c = d.join("controller");
    std::fs::write(&c, format!("#!/bin/sh\n{controller_script}\n")).unwrap();
    std::fs::set_permissions(&c, std::fs::Permissions::from_mode(0o755)).unwrap();
    d
}

fn scenario(root: &Path, duration_s: f64) -> PathBuf {
    let p = root.join("planar_standin.toml");
    let plant = Path::new(WORKSPACE).join("sim-plant/scenarios/planar2dof_beacon.toml");
    std::fs::write(
        &p,
        format!(
            "description = \"planar arm, stand-in controller\"\ntopology = \"sim\"\n\
             duration_s = {duration_s}\nplant = {plant:?}\ncontroller = {p:?}\n\
             [bounds]\nmax_undecodable_messages = 0\n",
        ),
    )
    .unwrap();
    p
}

fn bench(root: &Path, bins: &Path, scenario: &Path, out: &Path) -> std::process::Output {
    Command::new(BENCH)
        .current_dir(root)
        .arg("--scenario")
        .arg(scenario)
        .arg("--bins")
        .arg(bins)
        .arg("--out")
        .arg(out)
        .arg("--no-build")
        .output()
        .unwrap()
}

/// One bench at a time: the runs are real time on a 2-core machine, and two at once (libtest
/// runs tests in parallel) would make each other late.
fn serial() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    LOCK.lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// Processes whose command line mentions `needle` (the run's unique temp dir).
fn processes_mentioning(needle: &str) -> Vec<String> {
    let mut v = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        if let Ok(cmd) = std::fs::read(e.path().join("cmdline")) {
            let cmd = String::from_utf8_lossy(&cmd).replace('\0', " ");
            if cmd.contains(needle) {
                v.push(format!("{}: {cmd}", e.file_name().to_string_lossy()));
            }
        }
    }
    v
}

#[test]
fn sim_bench_records_arms_reports_and_leaves_nothing_behind() {
    let _serial = serial();
    let root = tempfile::tempdir().unwrap();
    let bins = bin_dir(root.path(), "exec sleep 600");
    let sc = scenario(root.path(), 2.0);
    let run = root.path().join("run");
    let out = bench(root.path(), &bins, &sc, &run);
    let text = format!(
        "{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "{text}");
    // Not a terminal: progress degrades to plain lines.
    assert!(text.contains("bench: [") && !text.contains('\r'), "{text}");

    let log = RunLog::open(&run.join("run.lcm")).unwrap();
    let js = &log.channels[ch::HIL_JOINT_STATUS];
    // 2 s armed plus start-up at 1 kHz; half of it is plenty to show the loop ran.
    assert!(js.events >= 1000, "{js:?}");
    assert_eq!(js.undecodable, 0);
    assert!(log.channels.contains_key(ch::HIL_TARGET_TRUTH));
    let ops: Vec<i8> = log.operator.iter().map(|(_, o)| o.command).collect();
    assert_eq!(
        ops,
        [OperatorCommand::ARM, OperatorCommand::DISARM],
        "{ops:?}"
    );
    let armed = log.armed_at().unwrap();
    assert!(
        log.status
            .iter()
            .any(|(t, s)| *t > armed && s.session_id != 0),
        "the plant never reported a session after ARM"
    );
    for f in [
        "summary.md",
        "summary.json",
        "torque.png",
        "sim-plant.log",
        "outcome.json",
    ] {
        assert!(run.join(f).is_file(), "{f} missing: {text}");
    }
    let needle = root.path().to_string_lossy().into_owned();
    assert_eq!(processes_mentioning(&needle), Vec::<String>::new());
}

#[test]
fn a_dying_process_is_named_and_fails_the_bench() {
    let _serial = serial();
    let root = tempfile::tempdir().unwrap();
    let bins = bin_dir(root.path(), "sleep 0.3; exit 3");
    let sc = scenario(root.path(), 5.0);
    let run = root.path().join("run");
    let out = bench(root.path(), &bins, &sc, &run);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains("controller exited early with status 3"),
        "{err}"
    );
    // The plant was stopped by the supervisor (SIGINT), and the partial run still has a report.
    assert!(run.join("summary.md").is_file());
    let needle = root.path().to_string_lossy().into_owned();
    assert_eq!(processes_mentioning(&needle), Vec::<String>::new());
}

/// How a test interrupts a running bench.
#[derive(Clone, Copy)]
enum Interrupt {
    /// Ctrl-C: SIGINT to the bench process.
    Sigint,
    /// What the outer bench does on Ctrl-C in the hil topology, where the supervisor runs in
    /// the UML guest: create the run directory's stop file.
    StopFile,
}

fn interrupted_run_stops_in_order_and_still_reports(how: Interrupt) {
    let _serial = serial();
    let root = tempfile::tempdir().unwrap();
    let bins = bin_dir(root.path(), "exec sleep 600");
    let sc = scenario(root.path(), 60.0);
    let run = root.path().join("run");
    let mut child = Command::new(BENCH)
        .current_dir(root.path())
        .arg("--scenario")
        .arg(&sc)
        .arg("--bins")
        .arg(&bins)
        .arg("--out")
        .arg(&run)
        .arg("--no-build")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // Wait for the run to be armed and recording (the log grows past a few kB), at most 60 s.
    let log = run.join("run.lcm");
    let t0 = std::time::Instant::now();
    while std::fs::metadata(&log).map_or(0, |m| m.len()) < 50_000 {
        assert!(
            t0.elapsed().as_secs() < 60,
            "the run never started recording"
        );
        assert!(child.try_wait().unwrap().is_none(), "bench ended early");
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    match how {
        // SAFETY: plain syscall to the child we spawned.
        Interrupt::Sigint => unsafe {
            libc::kill(child.id() as libc::pid_t, libc::SIGINT);
        },
        Interrupt::StopFile => {
            std::fs::write(run.join(hil_tests::bench::supervise::STOP_FILE), b"test\n").unwrap()
        }
    }
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(130), "{err}");
    assert!(err.contains("interrupted"), "{err}");
    let rec = RunLog::open(&log).unwrap();
    let ops: Vec<i8> = rec.operator.iter().map(|(_, o)| o.command).collect();
    assert_eq!(ops, [OperatorCommand::ARM, OperatorCommand::DISARM]);
    // Every message decodes, and the 60 s run ended long before its time: the log spans
    // less than half of it (a run that ignored the stop would log 60 s).
    assert!(rec.channels.values().all(|c| c.undecodable == 0));
    assert!(rec.t_end < 30.0, "log spans {} s", rec.t_end);
    let outcome: hil_tests::bench::supervise::Outcome =
        serde_json::from_str(&std::fs::read_to_string(run.join("outcome.json")).unwrap()).unwrap();
    assert!(outcome.interrupted && !outcome.ok, "{outcome:?}");
    // The plant was stopped with SIGINT (exit 130), not killed after the grace period.
    assert!(
        outcome
            .exits
            .iter()
            .any(|(n, c)| n == "sim-plant" && *c == 130),
        "{outcome:?}"
    );
    assert!(run.join("summary.md").is_file());
    let needle = root.path().to_string_lossy().into_owned();
    assert_eq!(processes_mentioning(&needle), Vec::<String>::new());
}

#[test]
fn sigint_stops_the_run_in_order_and_still_reports() {
    interrupted_run_stops_in_order_and_still_reports(Interrupt::Sigint);
}

#[test]
fn the_guest_stop_file_stops_the_run_as_ctrl_c_does() {
    interrupted_run_stops_in_order_and_still_reports(Interrupt::StopFile);
}

/// Convergence time and steady RMS of a run, computed here straight from the log's raw events
/// (not through `report::metrics`): position error norms of the references whose estimate of
/// the same seq is valid, from the ARM to the DISARM command; converged right after the last
/// sample at or above `threshold`; RMS from then to the DISARM.
fn independent_tracking(log: &Path, threshold: f64) -> (f64, f64, usize) {
    use lcmtypes::Message;
    use lcmtypes::hil::{KvsReference, TargetEstimate};
    let mut r = lcm::log::LogReader::open(log).unwrap();
    let (mut t0, mut arm, mut disarm) = (None, None, None);
    let mut valid = std::collections::HashSet::new();
    let mut refs = Vec::new();
    while let Some(ev) = r.read_event().unwrap() {
        let t = (ev.timestamp - *t0.get_or_insert(ev.timestamp)) as f64 * 1e-6;
        match ev.channel.as_str() {
            ch::HIL_OPERATOR => {
                let o = OperatorCommand::decode(&ev.data).unwrap();
                if o.command == OperatorCommand::ARM && arm.is_none() {
                    arm = Some(t);
                }
                if o.command == OperatorCommand::DISARM && arm.is_some() && disarm.is_none() {
                    disarm = Some(t);
                }
            }
            ch::HIL_TARGET_ESTIMATE => {
                let e = TargetEstimate::decode(&ev.data).unwrap();
                if e.valid {
                    valid.insert(e.seq);
                }
            }
            ch::HIL_KVS_REFERENCE => {
                let k = KvsReference::decode(&ev.data).unwrap();
                let p = &k.pose_error;
                refs.push((t, k.seq, (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt()));
            }
            _ => {}
        }
    }
    let arm = arm.expect("no ARM in the log");
    let e: Vec<(f64, f64)> = refs
        .into_iter()
        .filter(|(t, seq, _)| *t >= arm && disarm.is_none_or(|d| *t < d) && valid.contains(seq))
        .map(|(t, _, n)| (t, n))
        .collect();
    let last_out = e
        .iter()
        .rposition(|(_, n)| *n >= threshold)
        .expect("never above");
    let (tc, _) = e[last_out + 1];
    let tail: Vec<f64> = e[last_out + 1..].iter().map(|(_, n)| *n).collect();
    let rms = (tail.iter().map(|n| n * n).sum::<f64>() / tail.len() as f64).sqrt();
    (tc - arm, rms, tail.len())
}

/// The default scenario (Fig 12, constrained optimal KVS) for 4 s with the real controller
/// and plant: the summary's convergence time and steady RMS equal the ones computed
/// independently from the log, and meet the Fig 12 scenario test's bounds (converged within
/// 3 s, RMS under 25 mm; measured in lockstep there at eight arming phases: 0.62-0.99 s,
/// 8.3-8.8 mm; 8 s real-time benches: 0.72-1.00 s, 10.4-12.6 mm). The torque excess comes from
/// the RDC demand before the clamp, so the summary shows what the clamped command hides.
#[test]
fn default_scenario_summary_agrees_with_the_log_and_the_paper_scenario_bounds() {
    let _serial = serial();
    let root = tempfile::tempdir().unwrap();
    let run = root.path().join("run");
    let out = Command::new(BENCH)
        .current_dir(root.path())
        .args(["--topology", "sim", "--duration", "4", "--no-build"])
        .arg("--bins")
        .arg(release_bins())
        .arg("--out")
        .arg(&run)
        .output()
        .unwrap();
    let text = format!(
        "{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "{text}");
    assert!(text.contains("m16ib_constrained"), "{text}");
    let m = hil_tests::report::load_metrics(&run, &Default::default()).unwrap();
    let t = m.tracking.as_ref().unwrap();
    let (tc, rms, n) = independent_tracking(&run.join("run.lcm"), m.params.convergence_threshold_m);
    let conv = t.convergence_time_s.expect("did not converge");
    assert!((conv - tc).abs() < 1e-9, "summary {conv} s vs log {tc} s");
    let srms = t.steady_rms_position_m.unwrap();
    assert!((srms - rms).abs() < 1e-9, "summary {srms} m vs log {rms} m");
    // 4 s at 1 kHz less the convergence time (under 3 s): at least a second of references.
    assert!(n > 1000, "{n} samples in the steady window");
    assert!(conv < 3.0, "convergence {conv} s");
    assert!(rms < 0.025, "steady RMS {rms} m");
    // The real initial error (the target starts ~0.56 m from the wrist point), not the zero
    // published before the first camera frame.
    assert!(t.initial_position_error_m > 0.3, "{t:?}");
    let tq = m.torque.as_ref().unwrap();
    assert_eq!(
        tq.source,
        hil_tests::report::metrics::TorqueSource::KvsDemand
    );
    assert_eq!(tq.over_fraction_per_joint.len(), 6);
    // Fig 12: the demand stays near the limits, with small excursions in the approach (the
    // scenario test: 0.4-0.7 % of steps, worst 7-15 %; real-time benches 0.6-0.7 %, worst
    // 17-23 %; with stalls up to 57 %), where the Jacobian law at the same gain demands 834 %;
    // and the measured torque never exceeds a limit (the clamp).
    assert!(
        tq.worst_excess_percent < 100.0 && tq.over_fraction_per_joint.iter().all(|f| *f < 0.05),
        "{tq:?}"
    );
    assert_eq!(tq.measured_worst_excess_percent, Some(0.0));
}

/// Replays `$1` with Debian's lcm-logplayer while lcm-logger records it into `$2`, in the
/// caller's network namespace. The logger runs SCHED_FIFO 90 where allowed, with a 4 MiB
/// socket buffer: on this loaded 2-core machine (other engineers' 1 kHz tests run SCHED_FIFO
/// too) a normal-priority logger misses ~1-5 % of a 1 kHz replay, and one at FIFO 20 still
/// lost ~2 % in about one run of five; at FIFO 90 none of the runs tried lost a message.
/// Readiness is a handshake, not a sleep: the one-event log `$3` is played until the logger's
/// file shows it. With `$4` (scripts/lcm-spy.sh) lcm-spy runs under xvfb-run during
/// the replay, output in `$5`; the script fails when it does not find our types or dies.
const REPLAY_SH: &str = r#"
set -u
in="$1"; out="$2"; probe="$3"; spy="${4:-}"; spy_out="${5:-/dev/null}"
rt=""; if chrt -f 90 true 2>/dev/null; then rt="chrt -f 90"; fi
# The largest receive buffer the host allows (net.core.rmem_max, 4 MiB here; liblcm's default
# is the kernel's 208 KiB): bursts of a player that the loaded machine delayed must fit.
url='udpm://239.255.76.67:7667?ttl=0&recv_buf_size=4194304'
$rt lcm-logger -q --lcm-url="$url" -f "$out" & logger=$!
spy_pid=""
# Whatever happens, nothing outlives the script.
trap 'kill $logger 2>/dev/null; [ -z "$spy_pid" ] || kill -TERM -$spy_pid 2>/dev/null' EXIT
i=0
while [ ! -s "$out" ]; do
  i=$((i + 1)); [ $i -le 300 ] || { echo "lcm-logger never recorded the probe" >&2; exit 1; }
  lcm-logplayer "$probe" >/dev/null 2>&1; sleep 0.2
done
if [ -n "$spy" ]; then
  setsid xvfb-run -a "$spy" >"$spy_out" 2>&1 & spy_pid=$!
  i=0
  until grep -q "Found [0-9]* LCM types" "$spy_out"; do
    i=$((i + 1)); [ $i -le 600 ] || { echo "lcm-spy did not start" >&2; exit 1; }
    sleep 0.1
  done
fi
lcm-logplayer "$in" >/dev/null || { echo "lcm-logplayer failed" >&2; exit 1; }
# Loopback delivery is immediate; give the logger a moment to write the tail.
sleep 1
kill -INT $logger; wait $logger
if [ -n "$spy" ]; then
  kill -0 $spy_pid 2>/dev/null || { echo "lcm-spy died during the replay" >&2; exit 1; }
  kill -TERM -$spy_pid; wait $spy_pid
fi
exit 0
"#;

/// A recorded bench run replays with lcm-logplayer into lcm-logger with the same message
/// count on every channel (so `run.lcm` is a standard lcm-logger file, not just one our reader
/// accepts), and lcm-spy with the project's types starts on the replay headless and finds
/// every `.lcm` type (that it shows the fields decoded is the manual check in the README).
#[test]
fn a_recorded_run_replays_with_lcm_logplayer_into_lcm_logger() {
    let _serial = serial();
    let root = tempfile::tempdir().unwrap();
    let bins = bin_dir(root.path(), "exec sleep 600");
    let sc = scenario(root.path(), 1.5);
    let run = root.path().join("run");
    let out = bench(root.path(), &bins, &sc, &run);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let original = run.join("run.lcm");
    let probe = root.path().join("probe.lcm");
    let mut w = lcm::log::LogWriter::create(&probe).unwrap();
    w.write_event(0, "REPLAY_PROBE", &[0]).unwrap();
    w.flush().unwrap();
    drop(w);
    let again = root.path().join("again.lcm");
    let spy_out = root.path().join("spy.out");
    let spy = Path::new(WORKSPACE).join("scripts/lcm-spy.sh");
    let have_xvfb = Command::new("sh")
        .args(["-c", "command -v xvfb-run"])
        .output()
        .is_ok_and(|o| o.status.success());
    let mut cmd = hil_tests::Cmd::shell(REPLAY_SH)
        .arg("replay")
        .arg(&original)
        .arg(&again)
        .arg(&probe);
    if have_xvfb {
        cmd = cmd.arg(&spy).arg(&spy_out);
    } else {
        eprintln!("xvfb-run not installed (apt-get install xvfb): lcm-spy part not run");
    }
    let o = hil_tests::netns::run(&cmd, std::time::Duration::from_secs(180)).unwrap();
    let spy_text = std::fs::read_to_string(&spy_out).unwrap_or_default();
    assert!(
        o.success(),
        "{}\n{}\nlcm-spy:\n{spy_text}",
        o.stdout_str(),
        o.stderr_str()
    );

    let a = RunLog::open(&original).unwrap();
    let b = RunLog::open(&again).unwrap();
    let counts = |l: &RunLog| -> Vec<(String, u64, u64)> {
        l.channels
            .iter()
            .map(|(c, n)| (c.clone(), n.events, n.undecodable))
            .collect()
    };
    assert!(a.channels[ch::HIL_JOINT_STATUS].events > 1000);
    assert_eq!(counts(&a), counts(&b));
    // The probe handshake is the only extra channel.
    assert!(
        b.unknown_channels.keys().all(|c| c == "REPLAY_PROBE"),
        "{:?}",
        b.unknown_channels
    );
    if have_xvfb {
        let types = std::fs::read_dir(Path::new(WORKSPACE).join("lcmtypes/lcm"))
            .unwrap()
            .filter(|e| {
                e.as_ref()
                    .unwrap()
                    .path()
                    .extension()
                    .is_some_and(|x| x == "lcm")
            })
            .count();
        assert!(
            spy_text.contains(&format!("Found {types} LCM types")),
            "lcm-spy did not find the {types} types of lcmtypes/lcm:\n{spy_text}"
        );
        assert!(!spy_text.contains("Exception"), "{spy_text}");
    }
}
