//! Issue 5 over vcan at 1 kHz: the `virtual-drives` process (sim-plant physics behind one
//! CiA 402 drive per joint) against `test-master` (canopen's `DriveMaster` over can-linux), both
//! inside one vcan machine (a UML guest on this host).
//!
//! One guest boot serves every test here: the first test to run boots it and runs, in order,
//! the `functional` program (6 joints on vcan0 + vcan1, with `candump -L` recording both
//! buses), the `faults` program (2 joints on vcan0; faults injected over LCM once the drives
//! are in the state each step starts from, every step waiting for its events with deadlines
//! of seconds, so guest stalls slow it down but do not fail it) and the 10 s `timing` program;
//! each test then asserts on its section of the output. Only the timing assertion is behind
//! `rt-acceptance`. The guest runs under host
//! SCHED_FIFO like `vcan_rt`, and the two processes under guest SCHED_FIFO.
//!
//! `virtual-drives` is a binary of sim-plant, so cargo gives this crate no
//! `CARGO_BIN_EXE_virtual-drives`: the tests build it with the same cargo and profile and take
//! it from next to `test-master`.

mod common;

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::Command;
use std::sync::OnceLock;
use std::time::Duration;

use common::{build_sibling, field, q, vcan};
use hil_tests::Cmd;
use hil_tests::sections::Sections;
use hil_tests::vcan::VcanOptions;

const TEST_MASTER: &str = env!("CARGO_BIN_EXE_test-master");
const WORKSPACE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/..");

struct Run {
    /// Output of each program, by name, and its exit status.
    sections: Sections,
    candump: String,
    dbc: PathBuf,
    boot: Option<Duration>,
    /// CPU time the hypervisor stole from the guest's host CPU during the run (see
    /// `RunTimes::steal`): a 1 kHz loop cannot be on time while its CPU is stolen.
    steal: Option<Duration>,
    stderr: String,
}

fn run() -> &'static Run {
    static RUN: OnceLock<Run> = OnceLock::new();
    RUN.get_or_init(boot_and_run)
}

fn boot_and_run() -> Run {
    let vd = build_sibling(TEST_MASTER, "sim-plant", "virtual-drives");
    let work = tempfile::Builder::new()
        .prefix("hil-vcan-drives-")
        .tempdir()
        .expect("work dir");
    let w = work.path();
    let scen = |name: &str| q(&format!("{WORKSPACE}/sim-plant/scenarios/{name}"));
    let tm = q(TEST_MASTER);
    let common = format!(
        "--drives-bin {} --work-dir {} --rt-priority 50",
        q(vd.to_str().unwrap()),
        q(w.to_str().unwrap())
    );
    let script = format!(
        "echo '== functional'
        candump -L -r 4194304 vcan0 vcan1 > {dump} &
        cd=$!
        sleep 0.2
        {tm} functional {common} --scenario {m16} --joints 6 --ifaces vcan0,vcan1
        echo \"status=$?\"
        sleep 0.1
        kill $cd
        echo '== functional_fd'
        {tm} functional {common} --scenario {m16} --joints 6 --ifaces vcan0,vcan1 --fd
        echo \"status=$?\"
        echo '== faults'
        {tm} faults {common} --scenario {planar} --joints 2 --ifaces vcan0
        echo \"status=$?\"
        echo '== timing'
        {tm} timing {common} --scenario {m16} --joints 6 --ifaces vcan0,vcan1 --seconds 10
        echo \"status=$?\"",
        dump = q(w.join("candump.log").to_str().unwrap()),
        m16 = scen("m16ib_swinging.toml"),
        planar = scen("planar2dof_beacon.toml"),
    );
    let env = vcan(VcanOptions {
        timeout: Duration::from_secs(180),
        rt_priority: Some(10),
        // mtu 72 for the CAN FD run; classic frames pass unchanged.
        fd: true,
        ..Default::default()
    });
    let (out, times) = env
        .run_timed(&Cmd::shell(&script))
        .unwrap_or_else(|e| panic!("vcan drives run: harness error: {e}"));
    let stdout = out.stdout_str();
    let sections = Sections::parse(&stdout);
    eprintln!(
        "vcan drives: backend={} setup={:?} total={:.2?} steal={:?}\n--- stdout\n{stdout}\n--- stderr\n{}",
        env.backend_name(),
        times.setup,
        times.total,
        times.steal,
        out.stderr_str()
    );
    let candump = std::fs::read_to_string(w.join("candump.log")).unwrap_or_default();
    // HIL_KEEP_RUNS=1 keeps the traces and the candump log for a look by hand.
    if std::env::var_os("HIL_KEEP_RUNS").is_some() {
        eprintln!("vcan drives: work dir kept at {}", work.keep().display());
    }
    Run {
        sections,
        candump,
        dbc: PathBuf::from(format!("{WORKSPACE}/canopen/dbc/cia402_cst.dbc")),
        boot: times.setup,
        steal: times.steal,
        stderr: out.stderr_str(),
    }
}

/// The output of program `name`; fails the test unless it ran to its end.
fn section(name: &str) -> &'static str {
    let r = run();
    let s = r
        .sections
        .get(name)
        .unwrap_or_else(|| panic!("no `{name}` section; stderr:\n{}", r.stderr));
    assert!(
        s.succeeded(),
        "test-master {name} ended with status {:?} (None: never finished):\n{}\n{}",
        s.status,
        s.body,
        r.stderr
    );
    &s.body
}

/// Lines starting with `prefix`.
fn lines<'a>(body: &'a str, prefix: &str) -> Vec<&'a str> {
    body.lines().filter(|l| l.starts_with(prefix)).collect()
}

fn num(line: &str, key: &str) -> f64 {
    field(line, key)
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no numeric {key}= in {line:?}"))
}

/// The line starting with `prefix` that has `key=value`.
fn line_with<'a>(body: &'a str, prefix: &str, key: &str, value: &str) -> &'a str {
    lines(body, prefix)
        .into_iter()
        .find(|l| field(l, key) == Some(value))
        .unwrap_or_else(|| panic!("no `{prefix}` line with {key}={value} in\n{body}"))
}

#[test]
fn boot_sdo_and_state_machine_walk() {
    let b = section("functional");
    if let Some(t) = run().boot {
        eprintln!(
            "guest boot (setup) took {t:.2?}; hypervisor steal over the run {:?}",
            run().steal
        );
    }
    // 0x6076 is the joint's motor torque limit: m16ib20's 4, 4, 2, 2, 1, 1 Nm.
    let rated: Vec<f64> = lines(b, "sdo_read")
        .iter()
        .map(|l| num(l, "value"))
        .collect();
    assert_eq!(
        rated,
        [4000.0, 4000.0, 2000.0, 2000.0, 1000.0, 1000.0],
        "{b}"
    );
    let boot = num(
        lines(b, "boot_to_operational_us")[0],
        "boot_to_operational_us",
    );
    eprintln!("reset to all operational: {boot} us");
    assert!(lines(b, "config_failed").is_empty(), "{b}");
    for n in 1..=6 {
        let l = line_with(b, "transitions phase=arm", "node", &n.to_string());
        assert_eq!(
            field(l, "seq"),
            Some("SwitchOnDisabled>ReadyToSwitchOn>SwitchedOn>OperationEnabled"),
            "{l}"
        );
        let l = line_with(b, "transitions phase=quick_stop", "node", &n.to_string());
        assert_eq!(
            field(l, "seq"),
            Some("QuickStopActive>SwitchOnDisabled"),
            "{l}"
        );
    }
}

#[test]
fn invalid_sdos_get_their_abort_codes() {
    let b = section("functional");
    for (case, code) in [
        ("no_object", "0x06020000"),
        ("read_only", "0x06010002"),
        ("bad_mode", "0x06090030"),
        ("no_subindex", "0x06090011"),
        ("above_peak", "0x06090031"),
    ] {
        let l = line_with(b, "sdo_abort", "case", case);
        assert_eq!(field(l, "code"), Some(code), "{l}");
    }
    let l = lines(b, "sdo_write node=6 obj=0x6072")[0];
    assert!(l.contains("Written"), "{l}");
}

#[test]
fn plant_gets_scaled_signed_clamped_torque() {
    let b = section("functional");
    for n in 1..=6u32 {
        let cmd = line_with(b, "command", "node", &n.to_string());
        let plant = line_with(b, "plant_torque", "node", &n.to_string());
        let rated_nm = num(cmd, "rated_nm");
        let permille = num(cmd, "permille");
        // Host side: Nm -> per mille of 0x6076, clamped at 1000 (node 1 asks for 150 %).
        let nm = num(cmd, "nm");
        let want = (nm / rated_nm * 1000.0).round().clamp(-1000.0, 1000.0);
        assert_eq!(permille, want, "{cmd}");
        assert_eq!(
            field(cmd, "clamped"),
            Some(if n == 1 { "true" } else { "false" })
        );
        // Drive side: the RPDO value arrives, is clamped by 0x6072 (500 on node 6 by SDO).
        assert_eq!(num(plant, "target_permille"), permille, "{plant}");
        let applied = if n == 6 {
            permille.clamp(-500.0, 500.0)
        } else {
            permille
        };
        assert_eq!(num(plant, "applied_permille"), applied, "{plant}");
        // Plant side: Nm at the motor, sign kept.
        let plant_nm = num(plant, "plant_unm") * 1e-6;
        assert!(
            (plant_nm - applied / 1000.0 * rated_nm).abs() < 1e-6,
            "node {n}: plant got {plant_nm} Nm for {applied} per mille of {rated_nm} Nm"
        );
        assert_eq!(plant_nm.signum(), nm.signum(), "{plant}");
        // Held for the whole window of 300 SYNCs (a few go to the edges of the window).
        assert!(num(plant, "rows_at_mode") >= 250.0, "{plant}");
        assert_eq!(num(plant, "applied_while_disabled"), 0.0, "{plant}");
    }
}

#[test]
fn can_fd_pdos_carry_velocity_and_the_same_torque() {
    let b = section("functional_fd");
    // The same SDO configuration, arming walk and commands as classic CAN, with TPDO1 as a
    // 12-byte FD frame that adds velocity actual (0x606C).
    assert!(lines(b, "config_failed").is_empty(), "{b}");
    for n in 1..=6 {
        let plant = line_with(b, "plant_torque", "node", &n.to_string());
        let cmd = line_with(b, "command", "node", &n.to_string());
        let applied = if n == 6 {
            num(cmd, "permille").clamp(-500.0, 500.0)
        } else {
            num(cmd, "permille")
        };
        assert_eq!(num(plant, "applied_permille"), applied, "{plant}");
        assert!(num(plant, "rows_at_mode") >= 250.0, "{plant}");
    }
    let l = lines(b, "position_check")[0];
    assert!(num(l, "compared") >= 6.0 * 280.0, "{l}");
    assert_eq!(num(l, "mismatched"), 0.0, "{l}");
    let v = lines(b, "velocity_feedback")[0];
    assert_eq!(field(v, "fd"), Some("true"), "{v}");
    assert!(num(v, "with_velocity") >= num(l, "compared"), "{v} / {l}");
    // Torque on every joint for 300 ms: the joints move, and the velocity says so.
    assert!(num(v, "nonzero") >= 0.5 * num(v, "with_velocity"), "{v}");
    // Classic CAN carries no velocity.
    let c = lines(section("functional"), "velocity_feedback")[0];
    assert_eq!(num(c, "with_velocity"), 0.0, "{c}");
}

#[test]
fn tpdo_position_matches_plant_encoder() {
    let b = section("functional");
    let l = lines(b, "position_check")[0];
    // 300 ms of six drives, every TPDO joined with the drives' record of the plant encoder
    // (a TPDO that came after the next SYNC, `late`, with the record of a SYNC before).
    assert!(num(l, "compared") >= 6.0 * 280.0, "{l}");
    assert_eq!(num(l, "mismatched"), 0.0, "{l}");
    eprintln!("{l}");
    assert_eq!(num(l, "missing"), 0.0, "{l}");
}

fn event_lines<'a>(b: &'a str, phase: &str) -> Vec<&'a str> {
    lines(b, &format!("event phase={phase} "))
}

#[test]
fn drive_fault_emcy_and_fault_reset() {
    let b = section("faults");
    let ev = event_lines(b, "fault");
    assert!(
        ev.iter().any(|l| l.contains("emcy node=1 code=0x2310")),
        "no EMCY 0x2310 from node 1:\n{b}"
    );
    assert!(
        ev.iter().any(|l| l.contains("safety_stop node=1")),
        "no safety stop:\n{b}"
    );
    assert!(
        ev.iter().any(|l| l.contains("state node=1 to=Fault")),
        "{b}"
    );
    // The healthy drive is quick-stopped with the faulty one (the planar arm stands still, so
    // the quick stop may complete within the SYNC that started it: straight to Switch On
    // Disabled).
    assert!(
        ev.iter()
            .any(|l| l.contains("state node=2 to=QuickStopActive")
                || l.contains("state node=2 to=SwitchOnDisabled")),
        "{b}"
    );
    let l = lines(b, "after_fault")[0];
    assert_eq!(field(l, "armed"), Some("false"), "{l}");
    assert_eq!(field(l, "state1"), Some("Fault"), "{l}");
    // Fault reset clears the fault (EMCY "no error") but does not re-enable.
    let l = lines(b, "after_reset")[0];
    assert_eq!(field(l, "armed"), Some("false"), "{l}");
    assert_eq!(field(l, "state1"), Some("SwitchOnDisabled"), "{l}");
    assert!(
        event_lines(b, "reset")
            .iter()
            .any(|l| l.contains("emcy node=1 code=0x0000")),
        "{b}"
    );
    assert!(lines(b, "rearm_to_enabled_us").len() == 1, "{b}");
    let l = lines(b, "applied_while_faulted")[0];
    assert_eq!(num(l, "applied_while_faulted"), 0.0, "{l}");
}

#[test]
fn corrupted_dropped_and_delayed_frames_are_counted() {
    let b = section("faults");
    let n1 = line_with(b, "frame_errors", "node", "1");
    let n2 = line_with(b, "frame_errors", "node", "2");
    // Counted from the step's start s0 (see test-master): node 2's TPDO at SYNC s0+50 lost
    // its last byte, one undecodable frame.
    assert_eq!(num(n2, "bad_frames"), 1.0, "{n2}");
    // Node 1 dropped three frames from SYNC s0+150 (TPDOs, or a heartbeat among them); cycles
    // missed for timing reasons in these cycles add to the count.
    let m1 = num(n1, "missed_feedback");
    assert!(m1 >= 2.0, "{n1}");
    assert_eq!(num(n1, "bad_frames"), 0.0, "{n1}");
    // Node 2: the truncated TPDO leaves one cycle without feedback. The 1.5 ms delay from
    // SYNC s0+250 to s0+300 is seen through the SYNC counter echo: each of those 50 TPDOs
    // answers the SYNC before the last one, so it is stale and its cycle counts as missed.
    // Guest stalls make some TPDOs of both drives stale too: node 1 (same bus, no delay)
    // gives that background.
    let m2 = num(n2, "missed_feedback");
    let s2 = num(n2, "stale_feedback");
    let s1 = num(n1, "stale_feedback");
    assert!(m2 >= 46.0, "{n2}");
    assert!((40.0..=60.0).contains(&(s2 - s1)), "{n1}\n{n2}");
}

#[test]
fn sync_loss_faults_the_drives() {
    let b = section("faults");
    let ev = event_lines(b, "sync_loss");
    for n in 1..=2 {
        assert!(
            ev.iter()
                .any(|l| l.contains(&format!("emcy node={n} code=0x8700"))),
            "node {n} sent no SYNC-loss EMCY:\n{b}"
        );
    }
    assert!(lines(b, "rearm_after_sync_loss_us").len() == 1, "{b}");
}

#[test]
fn heartbeat_loss_is_detected() {
    let b = section("faults");
    let l = lines(b, "heartbeat_loss_detected_us")[0];
    // Producer 100 ms, consumer timeout 250 ms: lost 250 ms after the last heartbeat, not
    // before (plus the loop's lateness; 100 ms is room for guest stalls) ...
    let age = num(l, "last_heartbeat_age_us");
    assert!((250_000.0..=350_000.0).contains(&age), "{l}");
    // ... and that heartbeat came at most one producer period before the silence.
    let us = num(l, "since_silent_us");
    assert!(us <= 450_000.0, "{l}");
    let ev = event_lines(b, "heartbeat");
    assert!(
        ev.iter().any(|l| l.contains("heartbeat_lost node=2")),
        "{b}"
    );
    assert!(
        ev.iter()
            .any(|l| l.contains("safety_stop node=2 cause=HeartbeatLost")),
        "{b}"
    );
}

/// Asserted: `on_time_of_slots` >= 0.999. `on_time`: cycles in which every drive's TPDO, naming that cycle's SYNC by the SYNC
/// counter echo, arrived before the master sent the next SYNC. After a stall of the guest the
/// master skips the slots that passed instead of sending a burst (`skipped_slots`;
/// `on_time_of_slots` counts them as misses). Measured in the UML guest on this 2-core host
/// while other engineers built and ran guests (session 2, 20 runs): on_time 1.00000 in 12,
/// 0.9990-0.9998 in 4, and 0.9956-0.9989 in 4 under the heaviest load (load average above 4);
/// SYNC->TPDO p50 182-464 µs; 0 to 430 skipped slots from whole-guest stalls of up to 50 ms
/// (once 953 ms), which come from the host (another guest on the same CPU at the same FIFO
/// priority) and which no process in the guest can make up for. So the test stays behind
/// `rt-acceptance`.
#[cfg(feature = "rt-acceptance")]
#[test]
fn every_sync_answered_within_the_cycle() {
    let b = section("timing");
    let l = lines(b, "timing")[0];
    // Stolen over the whole guest run (the 10 s timing program is its last ~12 s).
    let steal = run().steal;
    eprintln!("10 s at 1 kHz, 6 drives on 2 buses: {l}; hypervisor steal over the run {steal:?}");
    // The bus's view: a 1 ms slot whose SYNC was never sent (a stalled master) is a miss too,
    // so the fraction is over the slots, not over the SYNCs that went out.
    let on_time = num(l, "on_time_of_slots");
    assert!(
        on_time >= 0.999,
        "only {:.3} % of the 1 ms slots had every TPDO within the cycle (hypervisor steal over \
         the run {steal:?}): {l}",
        on_time * 100.0
    );
    assert!(num(l, "tpdo_latency_p50_us") <= num(l, "p99_us"), "{l}");
}

#[test]
fn candump_of_a_run_decodes_with_the_dbc() {
    section("functional");
    let r = run();
    let log = &r.candump;
    // DBC messages: id -> dlc.
    let dbc = std::fs::read_to_string(&r.dbc).expect("reading the DBC");
    let mut msgs = BTreeMap::new();
    for l in dbc.lines().filter_map(|l| l.strip_prefix("BO_ ")) {
        let mut it = l.split_whitespace();
        let id: u32 = it.next().and_then(|v| v.parse().ok()).expect("BO_ id");
        let dlc: usize = it.nth(1).and_then(|v| v.parse().ok()).expect("BO_ dlc");
        msgs.insert(id, dlc);
    }
    let (mut frames, mut known) = (0, 0);
    for l in log.lines() {
        // `(time) vcan0 181#0123...`
        let Some(frame) = l.split_whitespace().nth(2) else {
            continue;
        };
        let (id, data) = frame.split_once('#').expect("candump -L frame");
        let id = u32::from_str_radix(id, 16).expect("hex id");
        frames += 1;
        if let Some(&dlc) = msgs.get(&id) {
            assert_eq!(data.len() / 2, dlc, "{l}: DBC length {dlc}");
            known += 1;
        } else {
            panic!("{l}: id 0x{id:03X} is not in the DBC");
        }
    }
    eprintln!("candump: {frames} frames, all {known} in the DBC with matching lengths");
    // candump runs at normal priority beside two SCHED_FIFO processes and may lose frames
    // when its socket buffer overflows; the check is that what it saw decodes.
    assert!(frames > 1000, "candump caught only {frames} frames");
    // With cantools (scripts/setup.sh installs it where pip is allowed): named signals.
    let ok = Command::new("python3")
        .args(["-c", "import cantools"])
        .status()
        .is_ok_and(|s| s.success());
    if !ok {
        eprintln!("cantools not installed: checked ids and lengths only");
        return;
    }
    let mut child = Command::new("python3")
        .args(["-m", "cantools", "decode", "--single-line"])
        .arg(&r.dbc)
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .spawn()
        .expect("python3 -m cantools");
    // Feed stdin from another thread: cantools writes as it reads, and a log larger than the
    // pipe buffers would deadlock a writer that only reads the output afterwards.
    let mut stdin = child.stdin.take().expect("stdin");
    let input = log.to_owned();
    let feeder = std::thread::spawn(move || {
        use std::io::Write;
        stdin.write_all(input.as_bytes())
    });
    let out = child.wait_with_output().expect("cantools output");
    feeder
        .join()
        .expect("feeder thread")
        .expect("feeding cantools");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "cantools failed");
    assert!(
        !text.contains("Unknown frame"),
        "cantools found unknown frames"
    );
    for want in [
        "TPDO1_Drive1(Statusword",
        "TPDO1_Drive6(Statusword",
        "RPDO1_Drive4(Controlword",
        "NMT(Command: ResetNode",
        "Heartbeat_Drive5(NmtState: Operational)",
    ] {
        assert!(text.contains(want), "cantools output has no {want:?}");
    }
    let sample: Vec<&str> = text
        .lines()
        .filter(|l| l.contains("TPDO1_Drive1("))
        .take(2)
        .collect();
    eprintln!(
        "cantools decoded {} lines, e.g. {sample:?}",
        text.lines().count()
    );
}
