//! The 1 kHz path allocates nothing on the Rust side after warm-up: typed publish into the
//! handle's buffer and `subscribe_into` decoding into the kept value. (liblcm's own C
//! mallocs inside memq are not visible to, nor claimed by, this test.)

mod common;

use lcm::Lcm;
use lcmtypes::channels::HIL_JOINT_STATUS;
use lcmtypes::hil::JointStatus;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

#[test]
fn publish_and_subscribe_into_do_not_allocate_after_warm_up() {
    let mut lcm = Lcm::memq().unwrap();
    let sum_seq = Arc::new(AtomicU64::new(0));
    let s = sum_seq.clone();
    lcm.subscribe_into(
        HIL_JOINT_STATUS,
        JointStatus::default(),
        move |_, m: &JointStatus| {
            s.fetch_add(m.seq as u64, Ordering::Relaxed);
        },
    )
    .unwrap();
    let mut msg = common::joint_status(0);
    let mut cycle = |lcm: &mut Lcm, i: i64| {
        msg.seq = i;
        msg.q_motor[0] = i as f64;
        lcm.publish(HIL_JOINT_STATUS, &msg).unwrap();
        assert!(lcm.handle_timeout(Duration::ZERO).unwrap());
    };
    for i in 0..10 {
        cycle(&mut lcm, i);
    }
    let allocs = alloc_counter::count(|| {
        for i in 10..1010 {
            cycle(&mut lcm, i);
        }
    });
    assert_eq!(allocs, 0, "Rust allocations in 1000 publish+handle cycles");
    assert_eq!(sum_seq.load(Ordering::SeqCst), (0..1010).sum::<u64>());
}
