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

/// Builds `sim-plant` in release (a debug build runs the 1 kHz plant ~15x slower than real
/// time here) next to this test's profile directory; returns its path.
fn sim_plant_bin() -> PathBuf {
    static BIN: OnceLock<PathBuf> = OnceLock::new();
    BIN.get_or_init(build_sim_plant).clone()
}

fn build_sim_plant() -> PathBuf {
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
        .env("CARGO_TARGET_DIR", target);
    let out = c.output().expect("running cargo build for sim-plant");
    assert!(
        out.status.success(),
        "cargo build --release -p sim-plant failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    target.join("release/sim-plant")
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

#[test]
fn sigint_stops_the_run_in_order_and_still_reports() {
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
    // SAFETY: plain syscall to the child we spawned.
    unsafe {
        libc::kill(child.id() as libc::pid_t, libc::SIGINT);
    }
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(130), "{err}");
    assert!(err.contains("interrupted"), "{err}");
    let rec = RunLog::open(&log).unwrap();
    let ops: Vec<i8> = rec.operator.iter().map(|(_, o)| o.command).collect();
    assert_eq!(ops, [OperatorCommand::ARM, OperatorCommand::DISARM]);
    assert!(run.join("summary.md").is_file());
    let needle = root.path().to_string_lossy().into_owned();
    assert_eq!(processes_mentioning(&needle), Vec::<String>::new());
}
