//! The bench end to end in the hil topology: the real `virtual-drives` and `hil-bridge` over
//! vcan0/vcan1 (in the UML guest when the host kernel has no vcan), with the bench's zero-torque
//! stand-in controller (the `controller` binary may not exist yet). Checks that the drives
//! boot, the LCM log and the candump log are recorded and decode, the report is written, and a
//! failure is named (on a loaded host the guest's bus timing can make the drives report SYNC
//! loss, which the bench must attribute to hil-bridge).

use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::process::Command;

use hil_tests::report::RunLog;
use lcmtypes::channels as ch;

const WORKSPACE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/..");
const BENCH: &str = env!("CARGO_BIN_EXE_bench");

/// Builds the hil binaries in release (debug misses the 1 kHz deadlines); returns their dir.
fn release_bins() -> PathBuf {
    let target = Path::new(BENCH).parent().unwrap().parent().unwrap();
    let out = Command::new(option_env!("CARGO").unwrap_or("cargo"))
        .current_dir(WORKSPACE)
        .args([
            "build",
            "--release",
            "-p",
            "sim-plant",
            "--bin",
            "virtual-drives",
        ])
        .args(["-p", "hil-bridge", "--bin", "hil-bridge"])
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

#[test]
fn hil_bench_boots_records_lcm_and_can_and_reports() {
    let root = tempfile::tempdir().unwrap();
    let rel = release_bins();
    let bins = root.path().join("bin");
    std::fs::create_dir_all(&bins).unwrap();
    for b in ["virtual-drives", "hil-bridge"] {
        std::os::unix::fs::symlink(rel.join(b), bins.join(b)).unwrap();
    }
    let c = bins.join("controller");
    std::fs::write(
        &c,
        format!("#!/bin/sh\nexec {BENCH:?} standin-controller\n"),
    )
    .unwrap();
    std::fs::set_permissions(&c, std::fs::Permissions::from_mode(0o755)).unwrap();
    let sc = root.path().join("m16ib_standin.toml");
    let ws = Path::new(WORKSPACE);
    std::fs::write(
        &sc,
        format!(
            "description = \"m16ib over vcan, stand-in controller\"\ntopology = \"hil\"\n\
             duration_s = 2.0\nplant = {:?}\ncontroller = {sc:?}\nbridge = {:?}\n",
            ws.join("sim-plant/scenarios/m16ib_swinging.toml"),
            ws.join("hil-bridge/bridge.toml"),
        ),
    )
    .unwrap();
    // Up to two attempts, as the guest timing tests do: on a loaded 2-core host the guest's
    // first boot can stall long enough that the bridge never gets its drives going.
    let mut attempt = 0;
    let (run, out, text) = loop {
        attempt += 1;
        let run = root.path().join(format!("run{attempt}"));
        let out = Command::new(BENCH)
            .current_dir(root.path())
            .arg("--scenario")
            .arg(&sc)
            .arg("--bins")
            .arg(&bins)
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
        let recorded = RunLog::open(&run.join("run.lcm")).map_or(0, |l| l.status.len());
        if recorded > 100 || attempt == 2 {
            break (run, out, text);
        }
        eprintln!("attempt {attempt} recorded {recorded} joint statuses, retrying:\n{text}");
    };
    match out.status.code() {
        Some(0) => {}
        Some(1) => assert!(
            text.contains("hil-bridge reports drive"),
            "a failure other than a drive fault: {text}"
        ),
        other => panic!("bench exit {other:?}: {text}"),
    }

    let log = RunLog::open(&run.join("run.lcm")).unwrap();
    let js = &log.channels[ch::HIL_JOINT_STATUS];
    assert!(js.events > 100 && js.undecodable == 0, "{js:?}\n{text}");
    let bs = &log.channels[ch::HIL_BRIDGE_STATUS];
    assert!(bs.events >= 1 && bs.undecodable == 0, "{bs:?}");
    // The bridge reported all six drives with their node ids 1..=6.
    let (_, last) = log.bridge.last().unwrap();
    let mut nodes: Vec<i8> = last.drives.iter().map(|d| d.node_id).collect();
    nodes.sort();
    assert_eq!(nodes, [1, 2, 3, 4, 5, 6]);
    assert_eq!(last.buses.len(), 2);

    // candump -L lines: "(sec.usec) vcanN ID#DATA", SYNC (0x080) among them.
    let can = std::fs::read_to_string(run.join("candump.log")).unwrap();
    let lines: Vec<&str> = can.lines().collect();
    assert!(lines.len() > 100, "{} candump lines", lines.len());
    for l in lines.iter().take(50) {
        let f: Vec<&str> = l.split(' ').collect();
        assert!(
            f.len() == 3 && f[0].starts_with('(') && f[1].starts_with("vcan") && f[2].contains('#'),
            "{l}"
        );
    }
    assert!(lines.iter().any(|l| l.ends_with(" 080#")), "no SYNC frame");
    assert!(run.join("summary.md").is_file() && run.join("torque.png").is_file());
}
