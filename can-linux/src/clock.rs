//! The OS clock for binaries: `rt_clock` (CLOCK_MONOTONIC, absolute sleeps, SCHED_FIFO, memory
//! locking) re-exported under the path hil-bridge and the test programs use, plus the
//! protocol-core [`Instant`] view of the clock.

use std::io;

use canopen::Instant;

pub use rt_clock::{
    MemoryLock, Realtime, lock_memory, make_realtime, now_ns, set_fifo, sleep_until_ns,
};

/// CLOCK_MONOTONIC as a protocol-core [`Instant`] (µs since boot).
pub fn now() -> Instant {
    Instant::from_micros(now_ns() / 1000)
}

/// [`make_realtime`] as one result: the first step that failed (SCHED_FIFO, mlockall or a
/// mallopt tunable), named in the error. For callers that log one line or stop on it; use
/// [`make_realtime`] to see every step.
pub fn set_realtime(priority: i32) -> io::Result<()> {
    make_realtime(priority).into_result()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn instant_view_is_the_same_clock_in_microseconds() {
        let t0 = now_ns();
        sleep_until_ns(t0 + 200_000);
        let t1 = now_ns();
        assert!(t1 >= t0 + 200_000, "woke {} ns early", t0 + 200_000 - t1);
        let i = now();
        assert!(i.as_micros() >= t1 / 1000);
        assert!(i.as_micros() <= now_ns() / 1000);
    }

    #[test]
    fn set_realtime_names_the_failed_step() {
        let e = set_realtime(0).unwrap_err();
        assert!(e.to_string().starts_with("SCHED_FIFO 0: "), "{e}");
        // SAFETY: set_realtime(0) still locked memory; undo it for the rest of the binary.
        unsafe { libc::munlockall() };
    }
}
