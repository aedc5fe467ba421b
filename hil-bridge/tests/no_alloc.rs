//! The 1 kHz path of the Bridge (command, cycle, frames in and out, joint and bridge status,
//! events) does not allocate once booted and armed, nor when a feedback loss trips the latch,
//! nor through ARM, the arming phase, the first command and the arming timeout.

mod common;

use canopen::Instant;
use canopen::bus::{CanBus, MemPort};
use canopen::drive::PlantFeedback;
use hil_bridge::{Bridge, Command, Event, Mode, Operator};

/// One cycle as the binary runs it (a command first unless `tau` is None); returns (joint
/// status out, bridge status out, frames sent, a safety stop reported).
fn cycle_once(
    bridge: &mut Bridge,
    ports: &mut [MemPort],
    joints: &mut [common::Joint],
    now: Instant,
    k: i64,
    session: i64,
    tau: Option<&[f64]>,
) -> (bool, bool, u64, bool) {
    let mut frames = 0;
    for (i, j) in joints.iter_mut().enumerate() {
        j.drive.set_feedback(PlantFeedback {
            position_counts: (k as i32) * (i as i32 + 1),
            velocity_counts_per_s: 0,
            torque_actual_permille: None,
        });
        j.drive.handle_timeout(now);
    }
    if let Some(tau) = tau {
        let c = Command {
            seq: 1_000_000 + k,
            session_id: session,
            mode: Mode::Torque,
            tau_motor: tau,
        };
        let _ = bridge.handle_command(now, &c);
    }
    bridge.handle_timeout(now);
    bridge.cycle(now);
    loop {
        let mut moved = false;
        while let Some((b, f)) = bridge.poll_transmit() {
            let _ = ports[b].send(&f);
            frames += 1;
            moved = true;
        }
        for j in joints.iter_mut() {
            while let Ok(Some(f)) = j.port.try_recv() {
                j.drive.handle_frame(now, &f);
            }
            while let Some(f) = j.drive.poll_transmit() {
                let _ = j.port.send(&f);
                moved = true;
            }
            while j.drive.poll_event().is_some() {}
        }
        for (b, port) in ports.iter_mut().enumerate() {
            while let Ok(Some(f)) = port.try_recv() {
                bridge.handle_frame(now, b, &f);
            }
        }
        if !moved {
            break;
        }
    }
    let status = bridge.poll_joint_status().is_some();
    let report = bridge.poll_bridge_status(now).is_some();
    let mut stopped = false;
    while let Some(e) = bridge.poll_event() {
        stopped |= matches!(e, Event::SafetyStop(_));
    }
    (status, report, frames, stopped)
}

#[test]
fn cycle_path_does_not_allocate() {
    let mut sim = common::Sim::new();
    sim.boot_and_arm();
    let session = sim.bridge.session_id();
    let common::Sim {
        bridge,
        ports,
        joints,
        now,
        ..
    } = &mut sim;
    let mut now = *now;
    let tau = [0.3, -0.2, 0.5, 10.0]; // the last one is clamped every cycle
    let (mut statuses, mut reports, mut frames) = (0u32, 0u32, 0u64);
    let allocs = alloc_counter::count(|| {
        for k in 0..2000i64 {
            now = now.add_micros(1000);
            let (s, r, f, _) = cycle_once(bridge, ports, joints, now, k, session, Some(&tau));
            statuses += s as u32;
            reports += r as u32;
            frames += f;
        }
    });
    assert_eq!(allocs, 0, "allocations in 2000 cycles");
    assert_eq!(statuses, 2000);
    assert!((19..=21).contains(&reports), "{reports}");
    assert!(frames >= 2000 * 6, "{frames}");
    assert_eq!(bridge.counters().clamped, 2000);
    assert!(bridge.all_enabled());
    // A drive's TPDOs stop: the feedback-loss trip and the cycles after it allocate nothing.
    joints[2].drive.inject_drop_tpdo(u32::MAX);
    let mut stopped_at = None;
    let allocs = alloc_counter::count(|| {
        for k in 2000..2050i64 {
            now = now.add_micros(1000);
            let (.., stopped) = cycle_once(bridge, ports, joints, now, k, session, Some(&tau));
            if stopped && stopped_at.is_none() {
                stopped_at = Some(k - 2000);
            }
        }
    });
    assert_eq!(allocs, 0, "allocations around the feedback-loss trip");
    // Cycle 0 is the first unanswered SYNC; cycle 10 closes the tenth.
    assert_eq!(stopped_at, Some(10));
    assert_eq!(bridge.counters().safety_stops, 1);
}

#[test]
fn arming_path_does_not_allocate() {
    let mut sim = common::Sim::new();
    sim.boot();
    let common::Sim {
        bridge,
        ports,
        joints,
        now,
        ..
    } = &mut sim;
    let mut now = *now;
    let tau = [0.3, -0.2, 0.5, 0.1];
    let mut k = 0i64;
    let mut run = |bridge: &mut Bridge, cycles: i64, session: i64, tau: Option<&[f64]>| {
        for _ in 0..cycles {
            now = now.add_micros(1000);
            k += 1;
            cycle_once(bridge, ports, joints, now, k, session, tau);
        }
        now
    };
    let (mut enabled, mut timeouts) = (false, 0);
    let allocs = alloc_counter::count(|| {
        // ARM, 100 cycles held in Switched On, then the first command and 20 cycles of torque.
        let at = run(bridge, 0, 0, None);
        let session = bridge.handle_operator(at, Operator::Arm).unwrap();
        run(bridge, 100, session, None);
        run(bridge, 20, session, Some(&tau));
        enabled = bridge.all_enabled();
        // DISARM, ARM again and no command: the arming timeout ends the session.
        let at = run(bridge, 0, 0, None);
        bridge.handle_operator(at, Operator::Disarm).unwrap();
        run(bridge, 5, 0, None);
        let at = run(bridge, 0, 0, None);
        let session = bridge.handle_operator(at, Operator::Arm).unwrap();
        run(bridge, 510, session, None);
        timeouts = bridge.counters().arm_timeouts;
    });
    assert_eq!(
        allocs, 0,
        "allocations through ARM, first command and arming timeout"
    );
    assert!(enabled);
    assert_eq!(timeouts, 1);
    assert_eq!(bridge.session_id(), 0);
    assert_eq!(bridge.latched(), None);
}
