//! The 1 kHz path (master cycle, drives answering SYNC, feedback events) never allocates.
//! `alloc_counter` counts only this thread's allocations (libtest's own threads allocate too).

mod common;

use canopen::drive::PlantFeedback;
use canopen::master::MasterEvent;

#[test]
fn cycle_path_does_not_allocate() {
    let mut sim = common::Sim::new(3);
    sim.boot_and_arm();
    let mut now = sim.now;
    let common::Sim { master, drives, .. } = &mut sim;
    let mut feedbacks = 0u32;
    let allocs = alloc_counter::count(|| {
        for k in 0..1000i32 {
            now = now.add_micros(1000);
            for (i, d) in drives.iter_mut().enumerate() {
                d.handle_timeout(now);
                d.set_feedback(PlantFeedback {
                    position_counts: k * (i as i32 + 1),
                    velocity_counts_per_s: 0,
                    torque_actual_permille: None,
                });
            }
            master.handle_timeout(now);
            for i in 0..3 {
                master.set_torque(i, 0.1 * (k % 7) as f64).unwrap();
            }
            master.cycle(now);
            while let Some(f) = master.poll_transmit() {
                for d in drives.iter_mut() {
                    d.handle_frame(now, &f);
                }
            }
            for d in drives.iter_mut() {
                while let Some(f) = d.poll_transmit() {
                    master.handle_frame(now, &f);
                }
                while d.poll_event().is_some() {}
            }
            while let Some(e) = master.poll_event() {
                if matches!(e, MasterEvent::Feedback(_)) {
                    feedbacks += 1;
                }
            }
        }
    });
    assert_eq!(feedbacks, 3000, "every SYNC answered by every drive");
    assert_eq!(allocs, 0, "allocations in 1000 cycles");
    // k = 999: 999 % 7 = 5, 0.5 Nm of 2 Nm rated.
    assert_eq!(drives[2].applied_torque_permille(), 250);
}
