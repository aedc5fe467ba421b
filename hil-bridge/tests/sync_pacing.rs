//! `--sync-on-command` under simulated time: a controller that stalls and then sends the
//! commands it owes in a burst, and a bridge thread that wakes late, must not make the bridge
//! start cycles sooner than the load ceiling allows. The cycle thread of the binary is
//! modelled here with the same [`SyncPacer`] calls (window, wake-up, `on_sync`).

mod common;

use canopen::Instant;
use canopen::busload::{Bitrate, frame_time_s};
use common::Sim;
use hil_bridge::SyncPacer;
use std::collections::VecDeque;

const MS: u64 = 1_000_000;

/// The shipped two-bus, six-drive layout (74.7 % worst case, 80 % ceiling) with the bench's
/// guest timeouts, so that stalls of tens of ms give zero torque but no quick stop.
fn config() -> String {
    let path = format!("{}/bridge.toml", env!("CARGO_MANIFEST_DIR"));
    let text = std::fs::read_to_string(&path).unwrap();
    let mut out = String::new();
    for line in text.lines() {
        let key = line.split('=').next().unwrap_or("").trim();
        out.push_str(match key {
            "watchdog_us" => "watchdog_us = 20000",
            "watchdog_quick_stop_us" => "watchdog_quick_stop_us = 100000",
            "feedback_loss_cycles" => "feedback_loss_cycles = 100",
            _ => line,
        });
        out.push('\n');
    }
    out
}

/// Command arrival times [ns]: one per controller tick of 1 ms, 20 us before the bridge's
/// grid; a stall of `len` ticks at tick `at` holds those commands back and sends them all at
/// its end, 20 us apart (the burst).
fn commands(start: u64, ticks: u64, stalls: &[(u64, u64)]) -> VecDeque<u64> {
    let mut out = VecDeque::new();
    let mut k = 0;
    while k < ticks {
        if let Some(&(_, len)) = stalls.iter().find(|(at, _)| *at == k) {
            let end = start + (k + len) * MS + 350_000;
            for i in 0..len {
                out.push_back(end + i * 20_000);
            }
            k += len;
        } else {
            out.push_back(start + k * MS - 20_000);
            k += 1;
        }
    }
    out
}

/// The bridge thread's wake-up: late when a stall (start, length) [ns] covers it.
fn wake(at: u64, stalls: &[(u64, u64)]) -> u64 {
    stalls
        .iter()
        .find(|(s, len)| at >= *s && at < s + len)
        .map_or(at, |(s, len)| s + len)
}

#[test]
fn command_bursts_and_late_wake_ups_never_start_a_cycle_before_the_ceiling_allows() {
    let mut sim = Sim::from_config(&config());
    sim.boot_and_arm();
    sim.tau = None;
    let ceiling = sim.bridge.config().busload_ceiling;
    let worst = sim
        .bridge
        .worst_case_loads()
        .map(|(_, l)| l)
        .fold(0.0, f64::max);
    assert!((worst - 0.747).abs() < 0.001, "{worst}");
    let t0 = sim.now.as_micros() * 1000;
    let mut pacer = SyncPacer::new(t0 + MS, MS, worst, ceiling);
    let min_ns = pacer.min_spacing_ns();
    // 0.74695 / 0.8 of 1 ms, rounded up.
    assert_eq!(min_ns, 933_688);
    // Controller stalls (tick, ticks): shorter than the window's 0.3 ms tail is impossible at
    // one tick, so 1, 2, 5 and 15 ticks, each ended by a burst.
    let ctl_stalls = [
        (50, 1),
        (120, 2),
        (200, 5),
        (300, 15),
        (420, 1),
        (430, 1),
        (440, 1),
    ];
    let mut cmds = commands(t0 + MS, 700, &ctl_stalls);
    // Bridge wake-ups late by 0.9 ms (the next grid slot 0.1 ms later) and by 2.5 ms (two
    // slots skipped; the drives' SYNC loss after 3 periods rules out longer ones here).
    let bridge_stalls = [
        (t0 + 500 * MS, 900_000),
        (t0 + 510 * MS, 900_000),
        (t0 + 600 * MS, 2_500_000),
    ];
    let end = t0 + 760 * MS;
    let sent_from = sim.sent.len();
    let drives_from = sim.from_drives.len();
    let mut windows = Vec::new();
    let mut on_command = 0;
    let tau = vec![0.1; sim.joints.len()];
    loop {
        let (open, close) = pacer.command_window();
        let woke = wake(open, &bridge_stalls);
        if woke > end {
            break;
        }
        // A command queued before the wake-up sends the SYNC at once; one in the window when
        // it arrives; none: at the window's end.
        let (t, cmd) = match cmds.front() {
            Some(&c) if c <= woke => (woke, true),
            Some(&c) if c <= close => (c, true),
            _ => (close.max(woke), false),
        };
        let now = Instant::from_micros(t / 1000);
        sim.run_timers_until(now);
        while cmds.front().is_some_and(|&c| c <= t) {
            cmds.pop_front();
            if let Err(e) = sim.command(&tau) {
                panic!("at {} us: {e}: {:?}", t / 1000, sim.safety_stops());
            }
        }
        on_command += cmd as u32;
        pacer.on_sync(t, cmd);
        sim.bridge.cycle(now);
        sim.pump();
        if let Some(r) = sim.bridge.poll_bridge_status(now) {
            let loads: Vec<f64> = r.buses.iter().map(|b| b.measured_load).collect();
            windows.push((r.at, loads));
        }
    }
    assert!(sim.safety_stops().is_empty(), "{:?}", sim.safety_stops());
    // Most SYNCs still go on command.
    assert!(on_command > 600, "{on_command}");

    let rate = Bitrate::CLASSIC_1M;
    let bits = |f: &canopen::Frame| frame_time_s(rate, f.len(), f.is_fd());
    for bus in 0..sim.bridge.num_buses() {
        let syncs: Vec<u64> = sim.sent[sent_from..]
            .iter()
            .filter(|(_, b, f)| *b == bus && f.id() == 0x080)
            .map(|(t, _, _)| t.as_micros())
            .collect();
        assert!(syncs.len() > 650, "bus {bus}: {} SYNCs", syncs.len());
        // No two SYNCs closer than worst / ceiling of a period (the clock is in us).
        let closest = syncs.windows(2).map(|w| w[1] - w[0]).min().unwrap();
        assert!(
            closest >= min_ns / 1000,
            "bus {bus}: SYNCs {closest} us apart"
        );
        // The cyclic traffic (RPDOs, SYNC, TPDOs) of each cycle over that cycle's length stays
        // under the ceiling; heartbeats (3 x 65 us per 100 ms) come on top, as in worst_load.
        let mut busy = vec![0.0; syncs.len()];
        let frames = sim.sent[sent_from..]
            .iter()
            .chain(&sim.from_drives[drives_from..]);
        for (t, _, f) in frames.filter(|(_, b, f)| *b == bus && f.id() & 0x780 != 0x700) {
            let k = syncs.partition_point(|&s| s <= t.as_micros());
            if k > 0 {
                busy[k - 1] += bits(f);
            }
        }
        for k in 0..syncs.len() - 1 {
            let len = (syncs[k + 1] - syncs[k]) as f64 * 1e-6;
            assert!(
                busy[k] / len <= ceiling,
                "bus {bus}: cycle at {} us: {:.1} % of {:.0} us",
                syncs[k],
                busy[k] / len * 100.0,
                len * 1e6
            );
        }
    }
    // The bridge's own reading, every 100 ms window: at most the ceiling plus the one cycle
    // a window may hold beyond its share (0.75 ms of 100 ms).
    // (The first window began before this loop, in boot and ARM.)
    assert!(windows.len() >= 7, "{}", windows.len());
    for (at, loads) in &windows[1..] {
        for (bus, &l) in loads.iter().enumerate() {
            assert!(l <= ceiling + 0.0075, "window to {at:?}, bus {bus}: {l}");
            assert!(l > 0.2, "window to {at:?}, bus {bus}: {l}");
        }
    }
    // The spacing held SYNCs back after the stalls (which alone made cycles too short).
    assert!(pacer.held() >= 10, "{}", pacer.held());
}
