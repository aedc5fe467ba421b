//! The OS clock for binaries: CLOCK_MONOTONIC, absolute sleeps, real-time scheduling.

use std::io;

use canopen::Instant;

/// CLOCK_MONOTONIC in nanoseconds.
pub fn now_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: valid pointer; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// CLOCK_MONOTONIC as a protocol-core [`Instant`] (µs since boot).
pub fn now() -> Instant {
    Instant::from_micros(now_ns() / 1000)
}

/// Sleeps until CLOCK_MONOTONIC reaches `t_ns` (absolute, so lateness does not accumulate).
pub fn sleep_until_ns(t_ns: u64) {
    let ts = libc::timespec {
        tv_sec: (t_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (t_ns % 1_000_000_000) as libc::c_long,
    };
    // SAFETY: valid timespec; retried on EINTR.
    while unsafe {
        libc::clock_nanosleep(
            libc::CLOCK_MONOTONIC,
            libc::TIMER_ABSTIME,
            &ts,
            std::ptr::null_mut(),
        )
    } == libc::EINTR
    {}
}

/// Puts the calling thread under SCHED_FIFO at `priority` (1..=99) and locks memory.
/// Needs root or CAP_SYS_NICE; the caller decides whether a failure is fatal.
pub fn set_realtime(priority: i32) -> io::Result<()> {
    let p = libc::sched_param {
        sched_priority: priority,
    };
    // SAFETY: valid sched_param; 0 = the calling thread.
    if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &p) } != 0 {
        return Err(io::Error::last_os_error());
    }
    // SAFETY: no pointers; failure only means pages may fault later.
    unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn monotonic_and_sleep_reaches_deadline() {
        let t0 = now_ns();
        sleep_until_ns(t0 + 200_000);
        let t1 = now_ns();
        assert!(t1 >= t0 + 200_000, "woke {} ns early", t0 + 200_000 - t1);
        assert!(now().as_micros() >= t1 / 1000);
    }
}
