//! The 1 kHz absolute-deadline loop inside the vcan machine (the UML guest on hosts without
//! vcan): the timing the controller, bridge and virtual drives will get there.
//! Its own test binary, so that no other guest competes for the CPU while it measures.

mod common;

use common::{field, run_ok, vcan};
use hil_tests::Cmd;
use hil_tests::vcan::VcanOptions;

const RT_PROBE: &str = env!("CARGO_BIN_EXE_rt-probe");

/// Host CPU time counters (user+nice+system, idle+iowait, steal) in clock ticks.
fn host_cpu() -> Option<[u64; 3]> {
    let stat = std::fs::read_to_string("/proc/stat").ok()?;
    let v: Vec<u64> = stat
        .lines()
        .next()?
        .split_whitespace()
        .skip(1)
        .filter_map(|x| x.parse().ok())
        .collect();
    let get = |i: usize| v.get(i).copied().unwrap_or(0);
    Some([get(0) + get(1) + get(2), get(3) + get(4), get(7)])
}

/// "busy 93 %, steal 5 %" between two samples.
fn host_load(a: Option<[u64; 3]>, b: Option<[u64; 3]>) -> String {
    let (Some(a), Some(b)) = (a, b) else {
        return "host load unknown".into();
    };
    let d: Vec<f64> = (0..3).map(|i| b[i].saturating_sub(a[i]) as f64).collect();
    let total = (d[0] + d[1] + d[2]).max(1.0);
    format!(
        "host busy {:.0} %, steal {:.0} %",
        100.0 * d[0] / total,
        100.0 * d[2] / total
    )
}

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
        "--fifo",
        "--seconds",
        "5",
        "--period-us",
        "1000",
        "--limit-us",
        "1000",
    ]);
    // Up to three 5 s runs, passing on the first that is on time in >= 99 % of cycles: on a
    // saturated 2-vCPU VM the hypervisor steals whole 10-20 ms slices (measured up to 5 %
    // steal), which no guest or host priority can prevent. Every run is reported.
    let mut runs = Vec::new();
    for attempt in 1..=3 {
        let before = host_cpu();
        let out = run_ok(&env, &cmd, "rt-probe");
        let load = host_load(before, host_cpu());
        let line = out.trim().to_string();
        eprintln!(
            "attempt {attempt}, {} backend, {load}: {line}",
            env.backend_name()
        );
        let num = |k: &str| -> f64 {
            field(&line, k)
                .and_then(|v| v.parse().ok())
                .unwrap_or_else(|| panic!("no numeric {k}= in {line:?}"))
        };
        assert_eq!(num("cycles"), 5000.0, "{line}");
        // The statistics must be ordered, or the probe is broken.
        assert!(
            num("p50_us") <= num("p99_us") && num("p99_us") <= num("max_us"),
            "{line}"
        );
        let on_time = num("on_time");
        runs.push(format!("{line} ({load})"));
        if on_time >= 0.99 {
            return;
        }
    }
    panic!(
        "no run woke within 1 ms of its deadline in >= 99 % of cycles:\n{}",
        runs.join("\n")
    );
}
