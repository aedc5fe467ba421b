//! The guest's timing floor (issue 14, point 4): `can-floor`'s SCHED_FIFO 1 kHz CAN ping with
//! its echo process, run in the vcan machine through the guest script line the bench uses
//! (`floor::shell_line`), read back as a `Floor`. It checks that the probe measures what it
//! says (every cycle's echo accounted for, the slots of the run, ordered statistics, a round
//! trip of a plausible size), not how good the machine is: that is what the floor is for.
//! Its own test binary, so that no other guest competes for the CPU while it measures.

mod common;

use std::path::Path;

use common::{run_ok, vcan};
use hil_tests::Cmd;
use hil_tests::floor::{Floor, shell_line};
use hil_tests::vcan::VcanOptions;

const CAN_FLOOR: &str = env!("CARGO_BIN_EXE_can-floor");

#[test]
fn floor_probe_matches_every_echo_to_its_cycle() {
    let env = vcan(VcanOptions {
        interfaces: vec!["vcan0".into()],
        // As vcan_rt: the machine is shared with builds.
        rt_priority: Some(10),
        ..Default::default()
    });
    // The JSON goes to the guest's tmpfs and is printed after the run.
    let out = Path::new("/dev/shm/can-floor.json");
    let script = format!(
        "set -e\n{}\ncat {}",
        shell_line(Path::new(CAN_FLOOR), 3.0, "vcan0", out),
        out.display()
    );
    let stdout = run_ok(&env, &Cmd::shell(&script), "can-floor");
    let f = Floor::from_stdout(&stdout).unwrap_or_else(|e| panic!("{e}"));
    eprintln!(
        "floor ({} backend): {} cycles + {} missed ({:.3} %), {} answered ({} in the cycle, \
         {:.2} %), rtt p50/p99/max {}/{}/{} us, wake-up late p50/p99/max {}/{}/{} us, fifo {} \
         echo_fifo {}",
        env.backend_name(),
        f.cycles,
        f.missed,
        100.0 * f.miss_rate,
        f.answered,
        f.answered_in_cycle,
        100.0 * f.in_cycle_fraction(),
        f.rtt_p50_us,
        f.rtt_p99_us,
        f.rtt_max_us,
        f.late_p50_us,
        f.late_p99_us,
        f.late_max_us,
        f.fifo,
        f.echo_fifo
    );
    eprintln!("{}", serde_json::to_string(&f).unwrap());
    if env.backend_name() == "uml" {
        assert!(f.fifo && f.echo_fifo, "the guest runs as root: {f:?}");
    }
    assert!(f.echo_alive, "the echo process died during the run: {f:?}");
    // 3 s at 1 kHz: the slots run or skipped (the last skip may overshoot by a few).
    let slots = f.cycles + f.missed;
    assert!(
        slots.abs_diff(3000) <= 30,
        "{slots} slots for 3 s at 1 kHz: {f:?}"
    );
    // Every cycle's echo is accounted for: matched once, or counted missing.
    assert_eq!(f.answered + f.unanswered, f.cycles, "{f:?}");
    assert!(f.answered_in_cycle <= f.answered, "{f:?}");
    assert!(f.answered > 0, "no echo at all came back over vcan0: {f:?}");
    assert!(
        f.rtt_p50_us <= f.rtt_p99_us && f.rtt_p99_us <= f.rtt_max_us,
        "{f:?}"
    );
    assert!(
        f.late_p50_us <= f.late_p99_us && f.late_p99_us <= f.late_max_us,
        "{f:?}"
    );
    // A round trip is two sends, two wake-ups and two reads: more than 10 us anywhere, and
    // in a working machine typically inside the cycle (the C probe: 140-150 us).
    assert!(
        f.rtt_p50_us > 10 && f.rtt_p50_us < f.period_us,
        "round-trip p50 {} us outside (10, {}) us: {f:?}",
        f.rtt_p50_us,
        f.period_us
    );
}
