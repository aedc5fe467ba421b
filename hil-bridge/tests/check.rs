//! `hil-bridge --check`, the real binary: the shipped `bridge.toml` passes and its worst-case
//! bus loads are printed; a broken copy fails with a message that names the file and the
//! field. `--check` opens no socket, so this runs anywhere.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn shipped() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("bridge.toml")
}

fn check(config: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_hil-bridge"))
        .arg(config)
        .arg("--check")
        .env("RUST_LOG", "warn")
        .output()
        .expect("run hil-bridge")
}

#[test]
fn check_accepts_the_shipped_config_and_prints_each_bus_load() {
    let out = check(&shipped());
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(
        out.status.code(),
        Some(0),
        "stdout:\n{stdout}\nstderr:\n{stderr}"
    );
    for bus in ["arm_a", "arm_b"] {
        let prefix = format!("bus {bus}: worst-case load ");
        let line = stdout
            .lines()
            .find(|l| l.starts_with(&prefix))
            .unwrap_or_else(|| panic!("no load of bus {bus} in\n{stdout}"));
        let pct: f64 = line[prefix.len()..]
            .strip_suffix(" %")
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| panic!("{line:?}"));
        // Three drives at 1 kHz on 1 Mbit/s, under the shipped 80 % ceiling.
        assert!(pct > 10.0 && pct <= 80.0, "{line}");
    }
}

#[test]
fn check_refuses_a_broken_copy_naming_the_file_and_the_field() {
    let text = std::fs::read_to_string(shipped()).unwrap();
    // (replacements, the field named): each breaks only the one field.
    let cases: [(&[(&str, &str)], &str); 3] = [
        (
            &[
                ("watchdog_us = 3000 ", "watchdog_us = 200000 "),
                (
                    "watchdog_quick_stop_us = 5000",
                    "watchdog_quick_stop_us = 500000",
                ),
            ],
            "`timeouts.watchdog_us`",
        ),
        (
            &[("heartbeat_timeout_ms = 250", "heartbeat_timeout_ms = 101")],
            "`timeouts.heartbeat_timeout_ms`",
        ),
        (
            &[("max_torque_nm = 4.0", "max_torque_nm = 0.0001")],
            "`joint[0].max_torque_nm`",
        ),
    ];
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR"));
    for (i, (edits, field)) in cases.into_iter().enumerate() {
        let mut broken = text.clone();
        for (from, to) in edits {
            assert!(broken.contains(from), "{from}");
            broken = broken.replacen(from, to, 1);
        }
        let to = edits[0].1;
        let path = dir.join(format!("check-broken-{}-{i}.toml", std::process::id()));
        std::fs::write(&path, broken).unwrap();
        let out = check(&path);
        std::fs::remove_file(&path).unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(
            out.status.code(),
            Some(1),
            "{to}: stdout:\n{stdout}\nstderr:\n{stderr}"
        );
        let name = path.display().to_string();
        assert!(
            stderr.contains(&name) && stderr.contains(field),
            "{to}: stderr should name {name} and {field}:\n{stderr}"
        );
        assert!(!stdout.contains("worst-case load"), "{to}: {stdout}");
    }
}
