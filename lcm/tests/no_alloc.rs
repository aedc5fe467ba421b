//! The 1 kHz path allocates nothing on the Rust side after warm-up: typed publish into the
//! handle's buffer and `subscribe_into` decoding into the kept value. (liblcm's own C
//! mallocs inside memq are not visible to, nor claimed by, this test.)

mod common;

use lcm::Lcm;
use lcmtypes::channels::HIL_JOINT_STATUS;
use lcmtypes::hil::JointStatus;
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::time::Duration;

struct Counting;

static ALLOCS: AtomicUsize = AtomicUsize::new(0);

thread_local! {
    /// Counting is per thread: libtest's own threads may allocate meanwhile.
    static ENABLED: Cell<bool> = const { Cell::new(false) };
}

fn counting() -> bool {
    ENABLED.try_with(Cell::get).unwrap_or(false)
}

// SAFETY: forwards to the system allocator and only counts.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if counting() {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
        }
        // SAFETY: same contract as ours.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as ours.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if counting() {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
        }
        // SAFETY: same contract as ours.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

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
    ENABLED.set(true);
    for i in 10..1010 {
        cycle(&mut lcm, i);
    }
    ENABLED.set(false);
    assert_eq!(
        ALLOCS.load(Ordering::SeqCst),
        0,
        "Rust allocations in 1000 publish+handle cycles"
    );
    assert_eq!(sum_seq.load(Ordering::SeqCst), (0..1010).sum::<u64>());
}
