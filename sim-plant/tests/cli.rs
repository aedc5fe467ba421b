//! The `sim-plant` binary: starts on the shipped scenarios, and a bad scenario is an error that
//! names the file and the field.

use std::path::Path;
use std::process::Command;

fn run(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_sim-plant"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn scenario(name: &str) -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("scenarios")
        .join(name)
        .display()
        .to_string()
}

#[test]
fn realtime_run_reports_step_lateness() {
    let s = scenario("planar2dof_beacon.toml");
    let (ok, err) = run(&[&s, "--url", "memq://", "--duration-s", "0.05"]);
    assert!(ok, "{err}");
    assert!(err.contains("step lateness over 50 steps"), "{err}");
    assert!(err.contains("done at t = 0.050 s"), "{err}");
}

#[test]
fn bad_scenarios_name_file_and_field() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.toml");
    let text = std::fs::read_to_string(scenario("m16ib_swinging.toml"))
        .unwrap()
        .replace("length = 1.0", "length = -1.0");
    std::fs::write(&path, text).unwrap();
    let p = path.display().to_string();
    let (ok, err) = run(&[&p, "--url", "memq://", "--duration-s", "0"]);
    assert!(!ok);
    assert!(
        err.contains("bad.toml") && err.contains("target.length"),
        "{err}"
    );

    let (ok, err) = run(&["/nonexistent/s.toml", "--url", "memq://"]);
    assert!(!ok);
    assert!(err.contains("/nonexistent/s.toml"), "{err}");

    // Relative robot paths resolve against the scenario, so a moved file names the URDF.
    let moved = dir.path().join("moved.toml");
    std::fs::copy(scenario("planar2dof_beacon.toml"), &moved).unwrap();
    let m = moved.display().to_string();
    let (ok, err) = run(&[&m, "--url", "memq://", "--duration-s", "0"]);
    assert!(!ok);
    assert!(err.contains("planar2dof.urdf"), "{err}");
}
