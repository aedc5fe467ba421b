//! The 1 kHz path of the Bridge (command, cycle, frames in and out, joint and bridge status,
//! events) does not allocate once booted and armed.

mod common;

use canopen::bus::CanBus;
use canopen::drive::PlantFeedback;
use hil_bridge::{Command, Mode};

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
            for (i, j) in joints.iter_mut().enumerate() {
                j.drive.set_feedback(PlantFeedback {
                    position_counts: (k as i32) * (i as i32 + 1),
                    velocity_counts_per_s: 0,
                    torque_actual_permille: None,
                });
                j.drive.handle_timeout(now);
            }
            let c = Command {
                seq: 1_000_000 + k,
                session_id: session,
                mode: Mode::Torque,
                tau_motor: &tau,
            };
            let _ = bridge.handle_command(now, &c);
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
            if bridge.poll_joint_status().is_some() {
                statuses += 1;
            }
            if bridge.poll_bridge_status(now).is_some() {
                reports += 1;
            }
            while bridge.poll_event().is_some() {}
        }
    });
    assert_eq!(allocs, 0, "allocations in 2000 cycles");
    assert_eq!(statuses, 2000);
    assert!((19..=21).contains(&reports), "{reports}");
    assert!(frames >= 2000 * 6, "{frames}");
    assert_eq!(bridge.counters().clamped, 2000);
    assert!(bridge.all_enabled());
}
