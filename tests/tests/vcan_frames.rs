//! SocketCAN over vcan in the harness (natively or in the UML guest): frames round trip with
//! the Rust socketcan crate on both ends and with can-utils' cansend/candump, CAN FD with
//! mtu 72, two isolated interfaces, output and exit status capture, hard timeout.

mod common;

use std::time::Duration;

use common::{field, q, run_ok, vcan};
use hil_tests::vcan::VcanOptions;
use hil_tests::{Cmd, Error};

const PROBE: &str = env!("CARGO_BIN_EXE_vcan-probe");

fn one_iface(fd: bool) -> VcanOptions {
    VcanOptions {
        interfaces: vec!["vcan0".into()],
        fd,
        ..Default::default()
    }
}

#[test]
fn classic_frames_round_trip_with_socketcan_and_can_utils() {
    let env = vcan(one_iface(false));
    let p = q(PROBE);
    // Rust -> Rust; Rust -> candump (resent until candump has one); cansend -> Rust.
    let script = format!(
        "set -e
        cat /sys/class/net/vcan0/mtu
        {p} roundtrip --iface vcan0 --count 300
        d=$(mktemp -d)
        candump -L -n 1 vcan0 > $d/dump &
        pid=$!
        while kill -0 $pid 2>/dev/null; do {p} send --iface vcan0 123#DEADBEEF >/dev/null; sleep 0.05; done
        wait $pid
        cat $d/dump
        {p} recv --iface vcan0 --count 1 --ready-file $d/ready &
        pid=$!
        while [ ! -e $d/ready ]; do sleep 0.01; done
        cansend vcan0 1ABCDEF0#0102030405060708
        wait $pid
        rm -r $d"
    );
    let out = run_ok(&env, &Cmd::shell(&script), "classic");
    let lines: Vec<&str> = out.lines().collect();
    assert_eq!(lines.len(), 4, "{out}");
    assert_eq!(lines[0], "16", "classic-only vcan0 must have mtu 16");
    assert_eq!(field(lines[1], "sent"), Some("300"), "{out}");
    assert_eq!(field(lines[1], "received"), Some("300"), "{out}");
    assert_eq!(field(lines[1], "mismatches"), Some("0"), "{out}");
    assert!(
        lines[2].ends_with(" vcan0 123#DEADBEEF"),
        "candump saw {:?}",
        lines[2]
    );
    assert_eq!(lines[3], "vcan0 1ABCDEF0#0102030405060708");
}

#[test]
fn fd_frames_round_trip_with_mtu_72() {
    let env = vcan(one_iface(true));
    let p = q(PROBE);
    let fd_frame = format!("181##1{}", "A5".repeat(64));
    let script = format!(
        "set -e
        cat /sys/class/net/vcan0/mtu
        {p} roundtrip --iface vcan0 --count 160 --fd
        d=$(mktemp -d)
        {p} recv --iface vcan0 --count 1 --ready-file $d/ready &
        pid=$!
        while [ ! -e $d/ready ]; do sleep 0.01; done
        cansend vcan0 {fd_frame}
        wait $pid
        rm -r $d"
    );
    let out = run_ok(&env, &Cmd::shell(&script), "fd");
    let lines: Vec<&str> = out.lines().collect();
    assert_eq!(lines.len(), 3, "{out}");
    assert_eq!(lines[0], "72");
    assert_eq!(field(lines[1], "fd"), Some("1"), "{out}");
    assert_eq!(field(lines[1], "received"), Some("160"), "{out}");
    assert_eq!(field(lines[1], "mismatches"), Some("0"), "{out}");
    assert_eq!(lines[2], format!("vcan0 {fd_frame}"));
}

#[test]
fn classic_interface_refuses_fd_frames() {
    // Without `fd` the interfaces have mtu 16, so an FD frame must not go through.
    let env = vcan(one_iface(false));
    let out = env
        .run(&Cmd::new(PROBE).args(["roundtrip", "--iface", "vcan0", "--count", "1", "--fd"]))
        .unwrap_or_else(|e| panic!("{e}"));
    assert!(
        !out.success(),
        "FD frame accepted on mtu 16: {}",
        out.stdout_str()
    );
    assert!(out.stderr_str().contains("write"), "{}", out.stderr_str());
}

#[test]
fn two_interfaces_are_separate_buses() {
    let env = vcan(VcanOptions::default());
    let out = run_ok(
        &env,
        &Cmd::new(PROBE).args(["isolate", "--ifaces", "vcan0,vcan1"]),
        "two interfaces",
    );
    assert_eq!(field(out.trim(), "own"), Some("2"), "{out}");
    assert_eq!(field(out.trim(), "foreign"), Some("0"), "{out}");
}

#[test]
fn output_status_env_and_cwd_come_back() {
    let env = vcan(one_iface(false));
    let cmd = Cmd::shell("echo \"$GREETING from $(pwd)\"; echo oops >&2; exit 3")
        .env("GREETING", "hello 'guest'")
        .current_dir("/usr");
    let (out, times) = env.run_timed(&cmd).unwrap_or_else(|e| panic!("{e}"));
    eprintln!(
        "boot measurement: backend={} setup={:?} total={:.2?}",
        env.backend_name(),
        times.setup,
        times.total
    );
    assert_eq!(out.status, 3);
    assert_eq!(out.stdout_str(), "hello 'guest' from /usr\n");
    assert_eq!(out.stderr_str(), "oops\n");
    let setup = times.setup.expect("the run script records its start");
    assert!(setup <= times.total, "{times:?}");
}

/// Processes whose command line mentions `needle` (the run directory is unique per run).
fn processes_mentioning(needle: &str) -> Vec<u32> {
    let mut found = Vec::new();
    for e in std::fs::read_dir("/proc").into_iter().flatten().flatten() {
        let Some(pid) = e.file_name().to_str().and_then(|s| s.parse::<u32>().ok()) else {
            continue;
        };
        let cmdline = std::fs::read(e.path().join("cmdline")).unwrap_or_default();
        if String::from_utf8_lossy(&cmdline).contains(needle) {
            found.push(pid);
        }
    }
    found
}

#[test]
fn hard_timeout_kills_the_whole_machine() {
    let env = vcan(VcanOptions {
        // Boot takes ~2 s here, so the command is running when the limit hits.
        timeout: Duration::from_secs(5),
        ..one_iface(false)
    });
    match env.run(&Cmd::new("/bin/sleep").arg("600")) {
        Err(Error::Timeout { dir, .. }) => {
            let dir = dir.to_string_lossy().into_owned();
            let left = processes_mentioning(&dir);
            assert!(
                left.is_empty(),
                "processes left after the timeout: {left:?}"
            );
            std::fs::remove_dir_all(&dir).ok();
        }
        other => panic!("expected a timeout, got {other:?}"),
    }
}
