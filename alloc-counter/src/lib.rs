//! A counting global allocator for the tests that prove a 1 kHz path never allocates
//! (ARCHITECTURE.md: "no allocation after start-up in 1 kHz loops").
//!
//! Dev-only: add it under `[dev-dependencies]` and call [`count`] from a test. Using the crate
//! installs [`Counting`] as the binary's `#[global_allocator]`, so a test cannot forget to
//! install it (a counter that was never installed would count zero and pass every test).
//! A test binary that declares another global allocator fails to link, which is the point.
//!
//! Counting is per thread: only allocations made by the thread that calls [`count`], while
//! its closure runs, are counted. libtest runs tests and its own bookkeeping on other threads,
//! and some paths hand work to helper threads that may allocate (the threaded QP worker).
//!
//! ```
//! let n = alloc_counter::count(|| drop(std::hint::black_box(vec![1u8; 4])));
//! assert_eq!(n, 1);
//! let mut x = 1.0_f64;
//! assert_eq!(alloc_counter::count(|| x = std::hint::black_box(x * 2.0 + 1.0)), 0);
//! ```

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

thread_local! {
    /// How many [`count`] scopes are open on this thread (they nest).
    static DEPTH: Cell<u32> = const { Cell::new(0) };
    /// Allocations made by this thread while `DEPTH > 0`.
    static ALLOCS: Cell<u64> = const { Cell::new(0) };
}

/// Runs `f` and returns how many heap allocations this thread made meanwhile: every `alloc`,
/// `alloc_zeroed` and `realloc` (growing or shrinking) counts one; `dealloc` counts nothing.
/// Nested calls each return their own count, and the outer count includes the inner one's.
pub fn count(f: impl FnOnce()) -> u64 {
    let before = ALLOCS.get();
    DEPTH.set(DEPTH.get() + 1);
    f();
    DEPTH.set(DEPTH.get() - 1);
    ALLOCS.get() - before
}

/// Adds one to this thread's count if a [`count`] scope is open. The thread-locals have
/// `const` initialisers and no destructor, so touching them never allocates or recurses;
/// `try_with` only guards the case of a thread being torn down.
fn note_allocation() {
    if DEPTH.try_with(Cell::get).unwrap_or(0) > 0 {
        let _ = ALLOCS.try_with(|a| a.set(a.get() + 1));
    }
}

/// [`System`] with a per-thread allocation counter; installed by this crate.
pub struct Counting;

// SAFETY: every call is forwarded unchanged to `System`, which upholds the `GlobalAlloc`
// contract; the counting touches only const-initialised thread-locals and never allocates.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note_allocation();
        // SAFETY: the caller's contract is passed on unchanged.
        unsafe { System.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note_allocation();
        // SAFETY: the caller's contract is passed on unchanged.
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` came from `System` (every allocation here does) with `layout`.
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note_allocation();
        // SAFETY: `ptr` came from `System` with `layout`; the rest of the contract is the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;
