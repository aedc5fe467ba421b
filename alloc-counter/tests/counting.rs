//! The counter counts what the tests rely on: one per allocation on the measuring thread,
//! zero for arithmetic, nothing from other threads.

use alloc_counter::count;
use std::hint::black_box;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

#[test]
fn counts_one_vec_allocation() {
    assert_eq!(count(|| drop(black_box(vec![1u8; 4]))), 1);
    assert_eq!(count(|| drop(black_box(String::from("q_d")))), 1);
}

#[test]
fn counts_zeroed_allocations_and_growth() {
    // vec![0; n] goes through alloc_zeroed.
    assert_eq!(count(|| drop(black_box(vec![0u64; 16]))), 1);
    let mut v: Vec<u64> = Vec::with_capacity(1);
    // Growing from capacity 1 to at least 64 reallocates more than once.
    let n = count(|| {
        for i in 0..64 {
            v.push(black_box(i));
        }
    });
    assert!((2..=64).contains(&n), "{n} reallocations");
    // Within capacity: nothing.
    v.clear();
    assert_eq!(count(|| v.extend(0..64)), 0);
}

#[test]
fn counts_zero_for_arithmetic_and_stack_buffers() {
    let mut acc = [0.0f64; 6];
    let n = count(|| {
        for k in 0..10_000 {
            let x = black_box(k as f64) * 1e-3;
            acc[k % 6] += x.sin() * x.cos();
        }
    });
    assert_eq!(n, 0);
    assert!(acc.iter().all(|a| a.is_finite() && *a != 0.0), "{acc:?}");
}

#[test]
fn nested_scopes_count_their_own_and_the_outer_sees_all() {
    let mut inner = 0;
    let outer = count(|| {
        drop(black_box(vec![1u8]));
        inner = count(|| {
            drop(black_box(vec![2u8]));
            drop(black_box(vec![3u8]));
        });
    });
    assert_eq!((outer, inner), (3, 2));
    // Closed scopes stop counting.
    drop(black_box(vec![4u8]));
    assert_eq!(count(|| ()), 0);
}

#[test]
fn allocations_of_other_threads_are_not_counted() {
    static GO: AtomicBool = AtomicBool::new(false);
    static DONE: AtomicUsize = AtomicUsize::new(0);
    let worker = std::thread::spawn(|| {
        while !GO.load(Ordering::Acquire) {
            std::thread::yield_now();
        }
        for i in 0..1000 {
            drop(black_box(vec![i as u8; 32]));
        }
        DONE.store(1000, Ordering::Release);
    });
    // The worker allocates 1000 times while this thread is inside the scope.
    let n = count(|| {
        GO.store(true, Ordering::Release);
        while DONE.load(Ordering::Acquire) == 0 {
            std::thread::yield_now();
        }
    });
    worker.join().unwrap();
    assert_eq!(DONE.load(Ordering::Relaxed), 1000);
    assert_eq!(n, 0);
}
