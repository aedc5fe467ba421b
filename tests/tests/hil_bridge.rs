//! Issue 7 over vcan at 1 kHz: the real `hil-bridge` and `virtual-drives` processes and a small
//! LCM controller stand-in (`bridge-probe`), all inside one vcan machine (a UML guest).
//!
//! One guest boot serves every test here; it runs these programs in order:
//! - `floor`: the guest's own 1 kHz floor (`can-floor`, 3 s), printed beside the `main`
//!   program's timing;
//! - `main`: the planar 2-DOF arm, one drive on vcan0 and one on vcan1 (joint 2 with direction
//!   -1): commands before arming, ARM, 200 ms of constant torque, 10 s of a PD hold, then the
//!   probe stops commanding (watchdog);
//! - `fault`: the same with a drive fault raised on node 2 (bus 2) 3 s after start;
//! - `busdown`: the same with vcan1 taken down 3 s after start;
//! - `refuse`: constant torque, then commands with NaN and +-inf, out of limit, in another
//!   session and with an old seq (see bridge-probe's `refuse`);
//! - `heartbeat`: node 2 stops its heartbeat 3 s after start (its TPDOs go on);
//! - `feedback`: node 2 stops its TPDOs 3 s after start (its heartbeat goes on).
//!
//! Harness adaptations for the UML guest, each measured: the watchdog is 20/40 ms (the 3/5 ms
//! defaults are covered under simulated time in hil-bridge/tests), the drives' SYNC-loss
//! limit is 50 cycles and the bridge's feedback-loss limit 100 (default 10), the bridge's logs and candump go to the guest's tmpfs, and a trip the
//! probe sees before the scripted fault is a guest stall, after which it re-arms (printed as
//! `early_trips` / `rearmed`). The stalls are whole-guest freezes of 20-80 ms that follow host
//! load (the bridge's own SYNC gaps in its candump show them); with the host quiet the guest
//! holds 1 kHz (0.01 % missed cycles, SYNC -> last TPDO p99 ~300 µs, 100 % fresh feedback
//! over a 5 s hold). Cycles in the safety tests are counted by the bridge's status seq.
//!
//! The 10 s fresh-feedback fraction test is behind the `rt-acceptance` feature (see its doc).
//!
//! Each test asserts on its section of the output. `HIL_BRIDGE_HOLD_S` lengthens the hold of
//! `main`; with `HIL_BRIDGE_HOLD_S=60` the 10 s test prints the 60 s benchmark table of issue 7.

mod common;

use std::collections::BTreeMap;
use std::process::Command;
use std::sync::OnceLock;
use std::time::Duration;

use common::{build_sibling, field, q, vcan};
use hil_tests::Cmd;
use hil_tests::bench::GUEST_FEEDBACK_LOSS_CYCLES;
use hil_tests::sections::Sections;
use hil_tests::vcan::VcanOptions;
use lcmtypes::hil::BridgeStatus as Bs;

const PROBE: &str = env!("CARGO_BIN_EXE_bridge-probe");
const WORKSPACE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/..");

struct Run {
    sections: Sections,
    trace: String,
    /// The drives' trace of the `refuse` program.
    trace_refuse: String,
    /// The bridge's own `--candump` log of the `main` program.
    candump: String,
    /// The bridge's `--candump` logs of the other programs, by program name.
    dumps: BTreeMap<String, String>,
    stderr: String,
}

fn run() -> &'static Run {
    static RUN: OnceLock<Run> = OnceLock::new();
    RUN.get_or_init(boot_and_run)
}

fn boot_and_run() -> Run {
    let vd = build_sibling(PROBE, "sim-plant", "virtual-drives");
    let hb = build_sibling(PROBE, "hil-bridge", "hil-bridge");
    let work = tempfile::Builder::new()
        .prefix("hil-bridge-vcan-")
        .tempdir()
        .expect("work dir");
    let w = work.path();
    // The planar 2-DOF arm with one drive per bus (virtual-drives puts node 1 on vcan0 and
    // node 2 on vcan1), joint 2 reversed to check the sign handling end to end. Six joints of
    // the M-16iB saturate the single UML CPU (physics + two 1 kHz LCM streams), see
    // hil-bridge/bridge.toml for that layout.
    // The UML guest's single CPU is near saturation with two 1 kHz LCM streams (each syscall
    // is a ptrace round trip), so command gaps of several ms occur: the watchdog is set to
    // 20/40 ms here (the 3/5 ms defaults are covered by hil-bridge's simulated-time tests).
    let cfg = format!(
        "[timeouts]\nwatchdog_us = 20000\nwatchdog_quick_stop_us = 40000\n\
               feedback_loss_cycles = {GUEST_FEEDBACK_LOSS_CYCLES}\n\
               [[bus]]\nname = \"a\"\ninterface = \"vcan0\"\n\
               [[bus]]\nname = \"b\"\ninterface = \"vcan1\"\n\
               [[joint]]\nname = \"joint1\"\nbus = \"a\"\nnode = 1\nrated_torque_nm = 15.0\n\
               counts_per_rev = 1024000\nmax_torque_nm = 15.0\n\
               [[joint]]\nname = \"joint2\"\nbus = \"b\"\nnode = 2\nrated_torque_nm = 5.0\n\
               counts_per_rev = 1024000\nmax_torque_nm = 5.0\ndirection = -1\n"
    );
    let cfg_path = w.join("bridge.toml");
    std::fs::write(&cfg_path, cfg).unwrap();
    let hold: f64 = std::env::var("HIL_BRIDGE_HOLD_S")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(10.0);
    let scen = q(&format!(
        "{WORKSPACE}/sim-plant/scenarios/planar2dof_beacon.toml"
    ));
    let vd = q(vd.to_str().unwrap());
    let hb = q(hb.to_str().unwrap());
    let cfg = q(cfg_path.to_str().unwrap());
    let probe = q(PROBE);
    let trace = q(w.join("trace.txt").to_str().unwrap());
    let trace_refuse = q(w.join("trace_refuse.txt").to_str().unwrap());
    // The bridge's logs go to the guest's tmpfs and are copied out after the run: a write to
    // the host filesystem (hostfs) blocks the whole UML kernel while the host does it, and on
    // a host busy writing (builds) that froze the guest for 20-50 ms.
    let candump = q(w.join("can.log").to_str().unwrap());
    let dump_of = |name: &str| w.join(format!("can_{name}.log"));
    let one = |name: &str,
               vd_extra: &str,
               side: &str,
               probe_args: &str,
               bridge_s: f64,
               hb_extra: &str| {
        format!(
            "echo '== {name}'
            head -1 /proc/stat
            {vd} {scen} --rt-priority 60 --ifaces vcan0,vcan1 --exit-after-sync-silence-ms 300 --sync-loss-cycles 50 {vd_extra} > /dev/null 2>&1 &
            vdp=$!
            (sleep 0.3; exec {hb} {cfg} --rt-priority 70 --duration-s {bridge_s} {hb_extra} > /dev/shm/bridge.out 2> /dev/shm/bridge.err) &
            hbp=$!
            {side}
            {probe} --rt-priority 50 {probe_args}
            echo \"probe_status=$?\"
            head -1 /proc/stat
            wait $hbp
            echo \"bridge_status=$?\"
            cat /dev/shm/bridge.out
            grep -E 'SAFETY|refused|SCHED|ERROR|ConfigFailed|permitted' /dev/shm/bridge.err | head -20
            sleep 0.4
            kill $vdp 2>/dev/null
            wait $vdp
            if [ -f /dev/shm/can.log ]; then cp /dev/shm/can.log {dest}; rm /dev/shm/can.log; fi
            ip link set vcan1 up 2>/dev/null
            echo \"status=0\"
            ",
            dest = if name == "main" {
                candump.clone()
            } else {
                q(dump_of(name).to_str().unwrap())
            }
        )
    };
    // The trip programs hold with a small torque on top of the PD, so their zero torque after
    // the trip is the bridge's; the bridge's candump shows the stop at the bus.
    let trip = "--joints 2 --hold-s 1.0 --bias-tau 0.05 --then trip --trips-from-ms 2500";
    let dump = "--candump /dev/shm/can.log";
    let consts = "--joints 2 --const-tau 0.75,0.25 --const-ms 200";
    // The guest's own floor first: the bare 1 kHz loop plus CAN echo (hil_tests::floor).
    let floor = format!(
        "echo '== floor'\n{}\ncat /dev/shm/floor.json\necho status=0\n",
        hil_tests::floor::shell_line(
            std::path::Path::new(env!("CARGO_BIN_EXE_can-floor")),
            3.0,
            "vcan0",
            std::path::Path::new("/dev/shm/floor.json"),
        )
    );
    let script = format!(
        "cd {wd}\n{floor}{}{}{}{}{}{}",
        one(
            "main",
            &format!("--trace {trace}"),
            "",
            &format!("{consts} --hold-s {hold} --then watchdog"),
            hold + 3.0,
            "--candump /dev/shm/can.log",
        ),
        one(
            "fault",
            "--inject ms:3000:2:fault=0x2310",
            "",
            &format!("{trip} --rearm-after-trip"),
            6.0,
            dump,
        ),
        one(
            "busdown",
            "",
            // Above the programs' SCHED_FIFO: a time-shared `ip` waited behind them, in a busy
            // guest past the probe's whole trip window.
            "chrt -f 80 sh -c 'sleep 3; ip link set vcan1 down' &",
            trip,
            6.0,
            dump,
        ),
        one(
            "refuse",
            &format!("--trace {trace_refuse}"),
            "",
            &format!("{consts} --hold-s 0.3 --then refuse --max-tau 15,5"),
            4.0,
            dump,
        ),
        one(
            "heartbeat",
            "--inject ms:3000:2:mute-heartbeat",
            "",
            trip,
            6.0,
            dump,
        ),
        one(
            "feedback",
            "--inject ms:3000:2:drop-tpdo=4294967295",
            "",
            trip,
            6.0,
            dump,
        ),
        wd = q(w.to_str().unwrap()),
    );
    let env = vcan(VcanOptions {
        timeout: Duration::from_secs(120 + 2 * hold as u64),
        rt_priority: Some(10),
        ..Default::default()
    });
    // A harness error is kept, not raised here: a panic inside `get_or_init` would make every
    // later test boot the guest again.
    let (out, times) = match env.run_timed(&Cmd::shell(&script)) {
        Ok(r) => r,
        Err(e) => {
            return Run {
                sections: Sections::default(),
                trace: String::new(),
                trace_refuse: String::new(),
                candump: String::new(),
                dumps: BTreeMap::new(),
                stderr: format!("harness error: {e}"),
            };
        }
    };
    let stdout = out.stdout_str();
    let sections = Sections::parse(&stdout);
    eprintln!(
        "hil-bridge vcan: backend={} setup={:?} total={:.2?}\n--- stdout\n{stdout}\n--- stderr\n{}",
        env.backend_name(),
        times.setup,
        times.total,
        out.stderr_str()
    );
    Run {
        sections,
        trace: std::fs::read_to_string(w.join("trace.txt")).unwrap_or_default(),
        trace_refuse: std::fs::read_to_string(w.join("trace_refuse.txt")).unwrap_or_default(),
        candump: std::fs::read_to_string(w.join("can.log")).unwrap_or_default(),
        dumps: ["fault", "heartbeat", "feedback", "refuse", "busdown"]
            .into_iter()
            .map(|n| {
                let text = std::fs::read_to_string(dump_of(n)).unwrap_or_default();
                (n.to_owned(), text)
            })
            .collect(),
        stderr: out.stderr_str(),
    }
}

fn section(name: &str) -> &'static str {
    let r = run();
    let body = &r
        .sections
        .get(name)
        .unwrap_or_else(|| panic!("no `{name}` section; stderr:\n{}", r.stderr))
        .body;
    assert!(
        body.contains("probe_status=0") && body.contains("bridge_status=0"),
        "{name}: a process failed:\n{body}"
    );
    body
}

fn line<'a>(body: &'a str, prefix: &str) -> &'a str {
    body.lines()
        .find(|l| l.starts_with(prefix))
        .unwrap_or_else(|| panic!("no `{prefix}` line in\n{body}"))
}

fn num(l: &str, key: &str) -> f64 {
    field(l, key)
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no numeric {key}= in {l:?}"))
}

/// (node, sync, target, applied, position, statusword) rows of the drives' trace.
fn trace_rows() -> Vec<(u8, u64, i16, i16, i64, u16)> {
    rows_of(&run().trace)
}

fn rows_of(trace: &str) -> Vec<(u8, u64, i16, i16, i64, u16)> {
    trace
        .lines()
        .filter(|l| !l.starts_with('#'))
        .filter_map(|l| {
            let v: Vec<&str> = l.split_whitespace().collect();
            Some((
                v.first()?.parse().ok()?,
                v.get(1)?.parse().ok()?,
                v.get(3)?.parse().ok()?,
                v.get(4)?.parse().ok()?,
                v.get(6)?.parse().ok()?,
                v.get(7)?.parse().ok()?,
            ))
        })
        .collect()
}

/// A frame of a bridge candump: time (s, the bridge's clock), interface, id, data.
struct Logged<'a> {
    t: f64,
    iface: &'a str,
    id: u32,
    data: Vec<u8>,
}

fn frames(log: &str) -> Vec<Logged<'_>> {
    log.lines()
        .filter_map(|l| {
            let mut it = l.split_whitespace();
            let t = it
                .next()?
                .strip_prefix('(')?
                .strip_suffix(')')?
                .parse()
                .ok()?;
            let iface = it.next()?;
            let (id, hex) = it.next()?.split_once('#')?;
            let data = (0..hex.len() / 2)
                .map(|k| u8::from_str_radix(hex.get(2 * k..2 * k + 2)?, 16).ok())
                .collect::<Option<Vec<u8>>>()?;
            Some(Logged {
                t,
                iface,
                id: u32::from_str_radix(id, 16).ok()?,
                data,
            })
        })
        .collect()
}

/// The time of the last frame `pick` accepts.
fn last_time(log: &[Logged], pick: impl Fn(&Logged) -> bool) -> Option<f64> {
    log.iter().filter(|f| pick(f)).map(|f| f.t).reduce(f64::max)
}

fn dump(name: &str) -> &'static str {
    let d = run().dumps.get(name).map_or("", |d| d.as_str());
    assert!(!d.is_empty(), "no candump of `{name}`");
    d
}

/// The (controlword, target torque) of an RPDO1 to `node`.
fn rpdo1(f: &Logged, node: u32) -> Option<(u16, i16)> {
    (f.id == 0x200 + node && f.data.len() >= 4).then(|| {
        (
            u16::from_le_bytes([f.data[0], f.data[1]]),
            i16::from_le_bytes([f.data[2], f.data[3]]),
        )
    })
}

/// The cycle, counted from `t` on `iface`, whose RPDO1 to `node` is the first that `want`
/// accepts: 1 when it rides on the first SYNC after `t` (a cycle's RPDOs go out before its
/// SYNC).
fn cycle_of(
    log: &[Logged],
    iface: &str,
    node: u32,
    t: f64,
    want: impl Fn(u16, i16) -> bool,
) -> Option<usize> {
    let mut syncs = 0;
    for f in log.iter().filter(|f| f.t >= t && f.iface == iface) {
        if f.id == 0x080 {
            syncs += 1;
        } else if let Some((cw, tau)) = rpdo1(f, node)
            && want(cw, tau)
        {
            return Some(syncs + 1);
        }
    }
    None
}

/// The cycle after `t_fault` whose RPDO1 first carries the quick-stop controlword with zero
/// torque.
fn quick_stop_cycle(log: &[Logged], iface: &str, node: u32, t_fault: f64) -> Option<usize> {
    cycle_of(log, iface, node, t_fault, |cw, tau| {
        cw == 0x0002 && tau == 0
    })
}

/// `(kind, sent at [s])` of bridge-probe's `bad_round` lines.
fn bad_rounds(b: &str) -> Vec<(&str, f64)> {
    b.lines()
        .filter(|l| l.starts_with("bad_round "))
        .map(|l| (field(l, "kind").expect("kind="), num(l, "sent_us") * 1e-6))
        .collect()
}

/// Asserts the latched stop the bridge status reported (`cause`, `cause_node` of the probe's
/// trip line).
fn assert_cause(t: &str, causes: &[i8], node: f64) {
    let c = num(t, "cause") as i8;
    assert!(
        causes.contains(&c),
        "safety_stop {c}, want one of {causes:?}: {t}"
    );
    assert_eq!(num(t, "cause_node"), node, "{t}");
}

/// How many cycles a drive's reported state may trail the bridge's quick stop in the joint
/// statuses: the state comes from the drive's TPDO, and the drives' program in the UML guest
/// (below the bridge's priority) answers late in 1-3 % of cycles, in runs of several cycles
/// when the guest is busy (a status then carries the previous state). The 2-cycle bound of
/// issue 7 is asserted at the bus, on the RPDOs the bridge sent.
const STATE_LAG_CYCLES: f64 = 50.0;

/// Both drives' quick-stop cycles after `t_fault` (node 1 on vcan0, node 2 on vcan1).
fn quick_stop_cycles(log: &[Logged], t_fault: f64) -> [Option<usize>; 2] {
    [
        quick_stop_cycle(log, "vcan0", 1, t_fault),
        quick_stop_cycle(log, "vcan1", 2, t_fault),
    ]
}

#[test]
fn boot_and_arming_reach_operation_enabled_and_no_torque_before() {
    let b = section("main");
    let armed = line(b, "armed=");
    assert_eq!(field(armed, "armed"), Some("true"), "{b}");
    assert!(num(armed, "session") > 0.0);
    assert!(num(armed, "after_ms") < 1000.0, "{armed}");
    // Commands with session 0 before ARM: refused, the bridge kept sending zero.
    let pre = line(b, "pre_arm");
    assert!(num(pre, "statuses") >= 50.0, "{pre}");
    assert_eq!(num(pre, "nonzero_tau"), 0.0, "{pre}");
    // At the drives: no applied torque in any SYNC unless the drive is Operation Enabled.
    let rows = trace_rows();
    assert!(rows.len() > 2 * 5000, "trace has {} rows", rows.len());
    let bad = rows
        .iter()
        .filter(|r| r.5 & 0x6F != 0x27 && r.3 != 0)
        .count();
    assert_eq!(bad, 0, "torque applied outside Operation Enabled");
}

#[test]
fn torque_commands_arrive_in_0x6071_with_scaling_and_sign() {
    let b = section("main");
    // 0.75 and 0.25 Nm of rated 15 and 5 Nm = 50 per mille each; joint 2 is configured with
    // direction -1, so its drive gets -50.
    // The constant phase is the longest run of consecutive SYNCs with one target; the PD
    // hold after it may pass through +-50 for a SYNC or two, never for a run.
    let rows = trace_rows();
    let longest_run = |node: u8, v: i16| {
        let (mut best, mut cur) = (0, 0);
        for r in rows.iter().filter(|r| r.0 == node) {
            cur = if r.2 == v { cur + 1 } else { 0 };
            best = best.max(cur);
        }
        best
    };
    for node in 1..=2u8 {
        let want: i16 = if node == 2 { -50 } else { 50 };
        let n = longest_run(node, want);
        let wrong = longest_run(node, -want);
        assert!(
            n >= 150,
            "node {node}: {n} consecutive SYNCs with 0x6071 = {want}"
        );
        assert!(
            wrong < 10,
            "node {node}: {wrong} consecutive SYNCs with the opposite sign"
        );
    }
    // The status echoes what was sent and what the drives measured (the plant's torque).
    let c = line(b, "const ");
    assert!(num(c, "statuses") >= 150.0, "{c}");
    assert!(num(c, "max_err_commanded") < 1e-9, "{c}");
    assert!(num(c, "max_err_measured") < 0.002, "{c}");
}

#[test]
fn feedback_arrives_as_joint_status_in_motor_radians() {
    let b = section("main");
    // The scenario starts at 0.5 and 1.0 rad (direct drives: motor = link); joint 2 is
    // reversed in the bridge config, so the controller sees -1.0.
    let q0: Vec<f64> = line(b, "q0 ")
        .split_whitespace()
        .skip(1)
        .map(|v| v.parse().unwrap())
        .collect();
    assert_eq!(q0.len(), 2);
    assert!((q0[0] - 0.5).abs() < 0.01, "{q0:?}");
    assert!((q0[1] - -1.0).abs() < 0.01, "{q0:?}");
    // Holding still: the host's velocity estimate stays small.
    let h = line(b, "hold ");
    assert!(num(h, "max_abs_qd") < 50.0, "{h}");
}

/// The floor was measured in the same guest before the programs, and the `main` program's
/// timing is printed beside it (the ratio goals of `hil_tests::floor`; asserted only by the
/// bench's 60 s run, since a 3 s floor and a 10 s hold each meet a host stall by chance).
#[test]
fn the_guest_floor_is_measured_and_printed_beside_the_bridge_timing() {
    let r = run();
    let floor = r
        .sections
        .get("floor")
        .expect("a floor section")
        .body
        .as_str();
    let f = hil_tests::floor::Floor::from_stdout(floor).expect("floor JSON");
    assert!(f.slots() >= 2970 && f.slots() <= 3030, "{f:?}");
    assert_eq!(f.answered + f.unanswered, f.cycles, "{f:?}");
    assert!(
        f.rtt_p50_us <= f.rtt_p99_us && f.rtt_p99_us <= f.rtt_max_us,
        "{f:?}"
    );
    let b = section("main");
    let timing = hil_tests::report::timing::BridgeTiming::from_stats(b);
    let t = timing.expect("the main program's bridge exit stats");
    let t = hil_tests::report::timing::Timing::new(f, t);
    eprintln!("{}", t.markdown());
    assert!(t.bridge.cycles > 10_000, "{:?}", t.bridge);
}

#[cfg(feature = "rt-acceptance")]
/// The numbers after `prefix` in the line starting with it; `p50 12 p99 40 max 90` gives
/// [50, 12, 99, 40, 90] (the digits of `p50` count).
fn numbers(body: &str, prefix: &str) -> Vec<f64> {
    line(body, prefix)[prefix.len()..]
        .split(|c: char| !(c.is_ascii_digit() || c == '.'))
        .filter_map(|x| x.parse().ok())
        .collect()
}

/// Behind `rt-acceptance`: the 99.9 % hold depends on host load. Measured with the final code:
/// 99.95 % (0 missed cycles) on a quiet host, 98.8-99.6 % with builds running beside the
/// guest (whole-guest stalls of 20-80 ms, 0.5-0.9 % missed cycles).
#[cfg(feature = "rt-acceptance")]
#[test]
fn ten_second_run_keeps_fresh_feedback_in_999_of_1000_cycles() {
    let b = section("main");
    let h = line(b, "hold ");
    let secs = num(h, "seconds");
    assert!(secs >= 10.0, "{h}");
    assert!(num(h, "statuses") >= 0.99 * secs * 1000.0, "{h}");
    // The bridge's count over the armed session (constant torque, hold, watchdog): every
    // joint's TPDO of the cycle's SYNC in before the next SYNC.
    let v = numbers(b, "fresh_armed");
    let (fresh, total) = (v[0], v[1]);
    assert!(total >= secs * 1000.0, "{v:?}");
    // The benchmark table of issue 7 (`HIL_BRIDGE_HOLD_S=60` for the 60 s figures).
    let missed = numbers(b, "missed_cycles");
    let jitter = numbers(b, "sync_jitter_us");
    let s2f = numbers(b, "sync_to_feedback_us");
    let mut table = format!(
        "| hil-bridge over vcan, {secs:.0} s hold | value |\n|---|---|\n\
         | missed cycles | {} ({:.3} %) |\n\
         | command -> feedback round trip (probe) p50 / p99 | {} / {} us |\n\
         | SYNC -> last TPDO p50 / p99 / max | {} / {} / {} us |\n\
         | SYNC jitter (wake-up lateness) p50 / p99 / max | {} / {} / {} us |\n\
         | fresh feedback, armed | {fresh} of {total} ({:.4}) |\n",
        missed[0],
        missed[1],
        num(h, "rtt_p50_us"),
        num(h, "rtt_p99_us"),
        s2f[1],
        s2f[3],
        s2f[4],
        jitter[1],
        jitter[3],
        jitter[4],
        fresh / total,
    );
    for l in b.lines().filter(|l| l.starts_with("bus ")) {
        let v: Vec<&str> = l.split_whitespace().collect();
        table.push_str(&format!(
            "| bus {} load, worst case / measured | {} / {} % |\n",
            v[1], v[4], v[7]
        ));
    }
    eprintln!("{table}");
    assert!(fresh / total >= 0.999, "{table}");
}

#[test]
fn stale_commands_give_zero_torque_then_quick_stop_within_two_cycles() {
    let b = section("main");
    let wd = line(b, "watchdog ");
    // Counted in the bridge's cycles (status seq, one per SYNC): `wd_seq` is the first cycle
    // in which the last command is older than 20 ms, `wd_qs_seq` older than 40 ms (found by
    // the statuses' time, so skipped slots do not shift them). Zero torque within 2 cycles of
    // the first, the drives out of Operation Enabled within 2 cycles of the second.
    let first = num(wd, "first_seq");
    let expiry = num(wd, "wd_seq");
    let expiry_qs = num(wd, "wd_qs_seq");
    let zero = num(wd, "zero_seq");
    let qs = num(wd, "quickstop_seq");
    assert!(
        first > 0.0 && expiry > first && zero > 0.0 && qs > 0.0,
        "{wd}"
    );
    // Not before the watchdog expired (a status's time is within a cycle of its SYNC).
    assert!(zero >= expiry - 1.0, "{wd}");
    assert!(zero <= expiry + 2.0, "{wd}");
    assert!(qs <= expiry_qs + 2.0, "{wd}");
    assert!(qs > zero, "{wd}");
}

#[test]
fn drive_fault_quick_stops_every_drive_within_two_cycles() {
    let b = section("fault");
    let t = line(b, "trip ");
    let fault = num(t, "fault_seq");
    assert!(fault > 0.0, "{t}");
    // Reported in the bridge status: the EMCY or the Fault statusword, whichever came first.
    assert_cause(t, &[Bs::STOP_EMERGENCY, Bs::STOP_DRIVE_FAULT], 2.0);
    if num(t, "cause") as i8 == Bs::STOP_EMERGENCY {
        assert_eq!(num(t, "cause_code"), 8976.0, "{t}");
    }
    assert!(num(t, "zero_seq") - fault <= 2.0, "{t}");
    assert!(num(t, "qs_all_seq") - fault <= STATE_LAG_CYCLES, "{t}");
    let f = line(b, "final ");
    // 0x2310 = 8976, on joint 5.
    assert!(f.contains("8976"), "{f}");
    assert!(b.contains("SAFETY"), "{b}");
    // At the bus: node 2's EMCY (0x082, code 0x2310) is the fault; both buses carry the
    // quick-stop controlword within 2 cycles of it.
    let log = frames(dump("fault"));
    let emcy = log
        .iter()
        .find(|f| f.id == 0x082 && f.data.get(..2) == Some(&[0x10, 0x23]))
        .expect("node 2's EMCY 0x2310 in the candump");
    let qs = quick_stop_cycles(&log, emcy.t);
    eprintln!("fault: EMCY at {:.6} s, quick stop in cycle {qs:?}", emcy.t);
    assert!(qs.iter().all(|c| c.is_some_and(|c| c <= 2)), "{qs:?}");
    // Nothing re-enables itself: 200 ms of commands in the old session after the trip found
    // every status out of session with zero torque; FAULT_RESET and ARM then armed again.
    let a = line(b, "after_trip ");
    assert!(num(a, "statuses") >= 100.0, "{a}");
    assert_eq!(num(a, "reenabled"), 0.0, "{a}");
    assert_eq!(field(a, "rearmed"), Some("true"), "{a}");
}

#[test]
fn lost_heartbeat_quick_stops_every_drive_within_two_cycles() {
    let b = section("heartbeat");
    let t = line(b, "trip ");
    let h = line(b, "heartbeat ");
    // Node 2 is joint 1 (0-based); its TPDOs went on, so its state is seen too.
    assert_eq!(num(h, "lost_joint"), 1.0, "{h}");
    assert_cause(t, &[Bs::STOP_HEARTBEAT_LOST], 2.0);
    let due = num(h, "expiry_seq");
    assert!(due > 0.0 && num(t, "trip_seq") > 0.0, "{t}\n{h}");
    // The cycle of the loss is found by the bridge's clock (last heartbeat + 250 ms): the zero
    // torque is not early (a status is within a cycle of its SYNC) and within 2 cycles; the
    // drives report their stop within STATE_LAG_CYCLES.
    for (key, within) in [("zero_seq", 2.0), ("qs_all_seq", STATE_LAG_CYCLES)] {
        let v = num(t, key);
        assert!(
            v >= due - 1.0 && v - due <= within,
            "{key}: {t}\n{h}\n{}",
            line(b, "trip_window")
        );
    }
    assert!(b.contains("SAFETY") && b.contains("HeartbeatLost"), "{b}");
    // At the bus: node 2's last heartbeat (0x702) plus the 250 ms timeout is the fault; both
    // buses carry the quick-stop controlword within 2 cycles of it.
    let log = frames(dump("heartbeat"));
    let last_hb = last_time(&log, |f| f.id == 0x702 && f.data == [0x05])
        .expect("a heartbeat of node 2 in the candump");
    let qs = quick_stop_cycles(&log, last_hb + 0.250);
    eprintln!("heartbeat: last at {last_hb:.6} s, quick stop in cycle {qs:?}");
    assert!(qs.iter().all(|c| c.is_some_and(|c| c <= 2)), "{qs:?}");
}

/// The output and `trip` line of program `name`, after the checks every trip of one drive's or bus's
/// cause shares: the cause reported in the bridge status and the log, zero torque in the
/// statuses within 2 cycles of the trip, node 1 (bus a) reporting its stop. Node 2's state is
/// not asserted: in these programs its TPDOs or its bus are what stopped.
fn trip_of(name: &str, cause: i8, node: f64, logged: &str) -> (&'static str, &'static str) {
    let b = section(name);
    let t = line(b, "trip ");
    let trip = num(t, "trip_seq");
    assert!(trip > 0.0, "{t}");
    assert_cause(t, &[cause], node);
    assert!(b.contains("SAFETY") && b.contains(logged), "{b}");
    assert!(num(t, "zero_seq") - trip <= 2.0, "{t}");
    assert!(num(t, "qs_first_bus_seq") - trip <= STATE_LAG_CYCLES, "{t}");
    (b, t)
}

#[test]
fn lost_feedback_quick_stops_every_drive_within_two_cycles() {
    // The trip is the bridge's answer to the 100th cycle in a row without node 2's TPDO
    // (`feedback_loss_cycles` here; the exact count is asserted under simulated time in
    // hil-bridge/tests).
    let (b, _) = trip_of("feedback", Bs::STOP_FEEDBACK_LOST, 2.0, "FeedbackLost");
    // At the bus: after node 2's last TPDO (0x182) on vcan1, the limit-th cycle without one
    // (GUEST_FEEDBACK_LOSS_CYCLES, 100) is the fault; counted in SYNCs from that TPDO, both
    // buses carry the quick-stop controlword by cycle limit + 2 (the exact count, limit + 1
    // with a punctual drive, is asserted under simulated time; a drive late just before its
    // TPDOs stop can only bring it earlier, by up to 10 cycles here).
    let log = frames(dump("feedback"));
    let last_tpdo = last_time(&log, |f| f.id == 0x182).expect("a TPDO of node 2 in the candump");
    let qs = quick_stop_cycles(&log, last_tpdo);
    let limit = GUEST_FEEDBACK_LOSS_CYCLES as usize;
    eprintln!("feedback: last TPDO at {last_tpdo:.6} s, quick stop in cycle {qs:?}");
    assert!(
        qs.iter()
            .all(|c| c.is_some_and(|c| (limit - 10..=limit + 2).contains(&c))),
        "{qs:?}"
    );
    let s = line(b, "safety_counts ");
    assert!(
        s.split_whitespace()
            .skip_while(|w| *w != "feedback_losses")
            .nth(1)
            .and_then(|v| v.parse::<u64>().ok())
            .is_some_and(|n| n >= 1),
        "{s}"
    );
}

/// The counter `key=` of the bridge's `commands` stats line.
fn bridge_count(b: &str, key: &str) -> f64 {
    num(line(b, "commands "), key)
}

#[test]
fn non_finite_commands_zero_every_joint_within_two_cycles_and_are_counted() {
    let b = section("refuse");
    let nf = line(b, "nonfinite ");
    let after: Vec<f64> = field(nf, "zero_after")
        .expect("zero_after=")
        .split(',')
        .map(|v| v.parse().expect("a number"))
        .collect();
    assert_eq!(after.len(), 3, "{nf}");
    // NaN, +inf and -inf: at the bus, each answered by zero torque to both drives on the
    // first or second SYNC after the probe sent it (the second when the command was still on
    // its way at the first); before it, the constant 50 and -50 per mille.
    let log = frames(dump("refuse"));
    let rounds = bad_rounds(b);
    let mut cycles = Vec::new();
    for &(kind, sent) in rounds
        .iter()
        .filter(|r| r.0.contains("inf") || r.0 == "nan")
    {
        let c = [
            cycle_of(&log, "vcan0", 1, sent, |_, tau| tau == 0),
            cycle_of(&log, "vcan1", 2, sent, |_, tau| tau == 0),
        ];
        cycles.push((kind, c));
    }
    eprintln!("non-finite commands, zero torque in cycle: {cycles:?}");
    assert_eq!(cycles.len(), 3, "{b}");
    assert!(
        cycles
            .iter()
            .all(|(_, c)| c.iter().all(|c| c.is_some_and(|c| c <= 2))),
        "{cycles:?}"
    );
    // No status ever showed a non-finite commanded torque.
    assert_eq!(num(nf, "raw_statuses"), 0.0, "{nf}");
    // Counted one by one, and reported.
    assert_eq!(bridge_count(b, "non_finite"), num(nf, "sent"), "{b}");
    assert!(b.contains("not finite"), "{b}");
    // At the drives: the zero reached 0x6071 on both nodes, in runs of SYNCs.
    let rows = rows_of(&run().trace_refuse);
    for node in 1..=2u8 {
        let (mut best, mut cur) = (0, 0);
        for r in rows.iter().filter(|r| r.0 == node && r.5 & 0x6F == 0x27) {
            cur = if r.2 == 0 { cur + 1 } else { 0 };
            best = best.max(cur);
        }
        assert!(best >= 8, "node {node}: longest run of zero target {best}");
    }
}

#[test]
fn out_of_limit_commands_are_clamped_at_max_torque_within_two_cycles() {
    let b = section("refuse");
    let c = line(b, "clamp ");
    assert_eq!(field(c, "commanded"), Some("15.000000,5.000000"), "{c}");
    // At the bus: +-1000 per mille (max_torque_nm = rated; joint 2 reversed) on the first or
    // second SYNC after the probe sent +100 Nm.
    let log = frames(dump("refuse"));
    let (_, sent) = *bad_rounds(b)
        .iter()
        .find(|r| r.0 == "clamp")
        .expect("a clamp round");
    let cycles = [
        cycle_of(&log, "vcan0", 1, sent, |_, tau| tau == 1000),
        cycle_of(&log, "vcan1", 2, sent, |_, tau| tau == -1000),
    ];
    eprintln!("clamped command in cycle {cycles:?}");
    assert!(
        cycles.iter().all(|c| c.is_some_and(|c| c <= 2)),
        "{cycles:?}"
    );
    assert!(
        log.iter()
            .filter_map(|f| rpdo1(f, 1).or_else(|| rpdo1(f, 2)))
            .all(|(_, tau)| tau.abs() <= 1000),
        "an RPDO beyond 1000 per mille"
    );
    assert_eq!(num(c, "over_max_statuses"), 0.0, "{c}");
    // Two joints clamped per command.
    assert_eq!(bridge_count(b, "clamped"), 2.0 * num(c, "sent"), "{b}");
    // At the drives: +-1000 per mille (max_torque_nm = rated), joint 2 reversed, never more.
    let rows = rows_of(&run().trace_refuse);
    assert!(rows.len() > 1000, "trace has {} rows", rows.len());
    assert!(
        rows.iter().all(|r| r.2.abs() <= 1000),
        "a target beyond 1000"
    );
    for (node, want) in [(1u8, 1000i16), (2, -1000)] {
        let n = rows.iter().filter(|r| r.0 == node && r.2 == want).count();
        assert!(n >= 8, "node {node}: {n} SYNCs with 0x6071 = {want}");
    }
}

#[test]
fn commands_of_another_session_or_an_old_seq_are_refused_and_counted() {
    let b = section("refuse");
    let w = line(b, "wrong_cmds ");
    // None of them changed the torque (they asked for twice the constant one), neither in the
    // statuses nor at the bus: no RPDO of 100 / -100 per mille in the 15 ms after each.
    assert_eq!(num(w, "applied"), 0.0, "{w}");
    let log = frames(dump("refuse"));
    for &(kind, sent) in bad_rounds(b)
        .iter()
        .filter(|r| r.0 == "session" || r.0 == "stale")
    {
        let applied = log
            .iter()
            .filter(|f| f.t >= sent && f.t < sent + 0.015)
            .filter(|f| {
                rpdo1(f, 1).is_some_and(|r| r.1 == 100) || rpdo1(f, 2).is_some_and(|r| r.1 == -100)
            })
            .count();
        assert_eq!(
            applied, 0,
            "{kind}: {applied} RPDOs carried the refused torque"
        );
        let kept = log
            .iter()
            .filter(|f| f.t >= sent && f.t < sent + 0.010)
            .filter(|f| rpdo1(f, 1).is_some_and(|r| r.1 == 50))
            .count();
        assert!(kept >= 5, "{kind}: {kept} RPDOs kept the constant torque");
    }
    assert_eq!(
        bridge_count(b, "stale_seq"),
        num(w, "stale_seq_sent"),
        "{b}"
    );
    // Session 0 before arming counts as a wrong session too; a re-arm after a guest stall
    // can add late commands of the old session.
    let expected = num(line(b, "pre_arm"), "sent") + num(w, "wrong_session_sent");
    let got = bridge_count(b, "wrong_session");
    if b.contains("refuse_attempt") {
        assert!(got >= expected, "{b}");
    } else {
        assert_eq!(got, expected, "{b}");
    }
    // The bridge took valid commands again in the same session, without a trip.
    let e = line(b, "refuse_end ");
    assert_eq!(field(e, "tripped"), Some("false"), "{e}");
    assert!(num(e, "resumed_statuses") >= 20.0, "{e}");
}

#[test]
fn bus_down_on_one_bus_quick_stops_the_other_within_two_cycles() {
    trip_of("busdown", Bs::STOP_BUS_FAULT, 0.0, "BusFault { bus: 1 }");
    // At the bus: the last frame the bridge got onto vcan1 marks the interface going down;
    // vcan0 carries the quick-stop controlword within 2 cycles of it.
    let log = frames(dump("busdown"));
    let last_b = last_time(&log, |f| f.iface == "vcan1").expect("a vcan1 frame in the candump");
    let qs = quick_stop_cycle(&log, "vcan0", 1, last_b);
    eprintln!("busdown: last vcan1 frame at {last_b:.6} s, vcan0 quick stop in cycle {qs:?}");
    assert!(qs.is_some_and(|c| c <= 2), "{qs:?}");
}

#[test]
fn bridge_candump_records_every_frame_and_decodes_with_the_dbc() {
    let b = section("main");
    let log = &run().candump;
    // The bridge's own count: every line reached the file, none was dropped.
    let c = line(b, "candump ");
    assert_eq!(num(c, "lost"), 0.0, "{c}");
    assert_eq!(log.lines().count() as f64, num(c, "lines"), "{c}");
    // Every cycle sends a SYNC on each of the two buses (RPDOs and TPDOs come on top once the
    // drives are operational); the log holds what was sent, and a send the socket refused
    // (EAGAIN after a guest stall, counted by the adapter) is not in it.
    let cycles: f64 = line(b, "cycles ")
        .split_whitespace()
        .nth(1)
        .and_then(|v| v.parse().ok())
        .expect("cycles N");
    let syncs = log.lines().filter(|l| l.contains(" 080#")).count() as f64;
    assert!(
        syncs >= 0.99 * 2.0 * cycles,
        "{syncs} SYNCs for {cycles} cycles"
    );
    assert!(
        log.lines().count() as f64 >= 3.0 * cycles,
        "{} lines",
        log.lines().count()
    );
    let dbc_path = format!("{WORKSPACE}/canopen/dbc/cia402_cst.dbc");
    let dbc = std::fs::read_to_string(&dbc_path).expect("reading the DBC");
    let mut msgs = BTreeMap::new();
    for l in dbc.lines().filter_map(|l| l.strip_prefix("BO_ ")) {
        let mut it = l.split_whitespace();
        let id: u32 = it.next().and_then(|v| v.parse().ok()).expect("BO_ id");
        let dlc: usize = it.nth(1).and_then(|v| v.parse().ok()).expect("BO_ dlc");
        msgs.insert(id, dlc);
    }
    // Every line is `(sec.usec) iface id#data`.
    let logged = frames(log);
    assert_eq!(
        logged.len(),
        log.lines().count(),
        "lines that are not candump -L frames"
    );
    let mut last_t = 0.0f64;
    for f in &logged {
        let at = format!("frame at {:.6} s on {}, id 0x{:03X}", f.t, f.iface, f.id);
        assert!(f.t >= last_t - 0.002, "{at}: time runs back from {last_t}");
        last_t = last_t.max(f.t);
        assert!(f.iface == "vcan0" || f.iface == "vcan1", "{at}");
        let dlc = msgs
            .get(&f.id)
            .unwrap_or_else(|| panic!("{at}: not in the DBC"));
        assert_eq!(f.data.len(), *dlc, "{at}: DBC length {dlc}");
    }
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
        .args(["-m", "cantools", "decode", "--single-line", &dbc_path])
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .spawn()
        .expect("python3 -m cantools");
    // Fed from a thread: cantools writes as it reads, a large log would deadlock the pipes.
    let mut stdin = child.stdin.take().expect("stdin");
    let input = log.to_owned();
    let feeder = std::thread::spawn(move || {
        use std::io::Write;
        stdin.write_all(input.as_bytes())
    });
    let out = child.wait_with_output().expect("cantools output");
    feeder.join().expect("feeder").expect("feeding cantools");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "cantools failed");
    assert!(
        !text.contains("Unknown frame"),
        "cantools found unknown frames"
    );
    for want in [
        "TPDO1_Drive1(Statusword",
        "TPDO1_Drive2(Statusword",
        "RPDO1_Drive2(Controlword",
        "NMT(Command: ResetNode",
        "Heartbeat_Drive1(NmtState: Operational)",
    ] {
        assert!(text.contains(want), "cantools output has no {want:?}");
    }
    assert!(
        text.lines().count() >= log.lines().count(),
        "cantools skipped lines"
    );
}
