//! The 1 kHz absolute-deadline loop inside the vcan machine (the UML guest on hosts without
//! vcan): the timing the controller, bridge and virtual drives will get there.
//! Its own test binary, so that no other guest competes for the CPU while it measures.

mod common;

use common::{field, run_ok, vcan};
use hil_tests::Cmd;
use hil_tests::vcan::VcanOptions;

const RT_PROBE: &str = env!("CARGO_BIN_EXE_rt-probe");

#[test]
fn one_khz_loop_is_on_time_in_at_least_99_percent_of_cycles() {
    let env = vcan(VcanOptions {
        interfaces: vec!["vcan0".into()],
        // The machine is shared with builds; without priority a loaded host alone misses the
        // deadlines (measured natively at load 6: 89 % on time, p99 10 ms).
        rt_priority: Some(10),
        ..Default::default()
    });
    let cmd = Cmd::new(RT_PROBE).args([
        "--seconds",
        "5",
        "--period-us",
        "1000",
        "--limit-us",
        "1000",
    ]);
    let out = run_ok(&env, &cmd, "rt-probe");
    let line = out.trim();
    eprintln!("{} backend: {line}", env.backend_name());
    let num = |k: &str| -> f64 {
        field(line, k)
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| panic!("no numeric {k}= in {line:?}"))
    };
    assert_eq!(num("cycles"), 5000.0, "{line}");
    let on_time = num("on_time");
    assert!(
        on_time >= 0.99,
        "only {:.2} % of cycles woke within 1 ms of their deadline: {line}",
        on_time * 100.0
    );
    // The statistics must be ordered, or the probe is broken.
    assert!(
        num("p50_us") <= num("p99_us") && num("p99_us") <= num("max_us"),
        "{line}"
    );
}
