//! The OS side of a 1 kHz loop, for binaries only (libraries take `now` as an argument):
//!
//! - [`now_ns`]: `CLOCK_MONOTONIC` in nanoseconds; one `clock_gettime`, a real syscall in the
//!   UML guest (no vDSO there), so a loop reads it once per wake-up.
//! - [`sleep_until_ns`]: absolute-deadline sleep, so lateness does not accumulate.
//! - [`make_realtime`]: SCHED_FIFO for the calling thread plus [`lock_memory`]: `mlockall` and
//!   glibc's `mallopt(M_MMAP_MAX, 0)` / `mallopt(M_TRIM_THRESHOLD, -1)` /
//!   `mallopt(M_ARENA_MAX, 1)`, so that the heap is served from locked `brk` pages of one arena
//!   and never handed back to the kernel (a freed and re-grown page would fault inside the
//!   loop), and the calling thread's stack pre-faulted. Each step's outcome is reported on its own and none is
//!   fatal here: the binary decides, and says so in its log.

use std::fmt;
use std::io;

const NS_PER_S: u64 = 1_000_000_000;

/// `CLOCK_MONOTONIC` in nanoseconds since boot.
pub fn now_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: valid pointer to a timespec; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * NS_PER_S + ts.tv_nsec as u64
}

/// The timespec of `t_ns`; saturates at the largest `time_t` instead of wrapping.
fn timespec_of(t_ns: u64) -> libc::timespec {
    libc::timespec {
        tv_sec: libc::time_t::try_from(t_ns / NS_PER_S).unwrap_or(libc::time_t::MAX),
        tv_nsec: (t_ns % NS_PER_S) as libc::c_long,
    }
}

/// Sleeps until `CLOCK_MONOTONIC` reaches `t_ns`; returns at once for a deadline already
/// past. Retried on EINTR, so a signal never shortens the sleep.
pub fn sleep_until_ns(t_ns: u64) {
    let ts = timespec_of(t_ns);
    // SAFETY: valid timespec; absolute sleep, no remainder pointer needed.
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

/// Puts the calling thread under SCHED_FIFO at `priority` (1..=99). Needs root or
/// CAP_SYS_NICE (or an RLIMIT_RTPRIO that allows it).
pub fn set_fifo(priority: i32) -> io::Result<()> {
    if !(1..=99).contains(&priority) {
        return Err(io::Error::new(
            io::ErrorKind::InvalidInput,
            format!("SCHED_FIFO priority {priority} is outside 1..=99"),
        ));
    }
    let p = libc::sched_param {
        sched_priority: priority,
    };
    // SAFETY: valid sched_param; pid 0 is the calling thread.
    if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &p) } != 0 {
        return Err(io::Error::last_os_error());
    }
    Ok(())
}

/// What [`lock_memory`] achieved, step by step.
#[derive(Debug)]
pub struct MemoryLock {
    /// `mlockall(MCL_CURRENT | MCL_FUTURE)`: every page resident now and later.
    pub mlockall: io::Result<()>,
    /// `mallopt(M_MMAP_MAX, 0)`: large allocations come from the locked heap, not from fresh
    /// `mmap`s that fault on first touch and are unmapped on free.
    pub no_mmap: io::Result<()>,
    /// `mallopt(M_TRIM_THRESHOLD, -1)`: free never trims the heap, so pages stay resident.
    pub no_trim: io::Result<()>,
    /// `mallopt(M_ARENA_MAX, 1)`: one heap for all threads, so a worker thread's first
    /// allocation does not map (and, under MCL_FUTURE, fault in) an arena of its own.
    pub one_arena: io::Result<()>,
}

impl MemoryLock {
    /// The steps that failed, by name.
    pub fn failures(&self) -> impl Iterator<Item = (&'static str, &io::Error)> {
        [
            ("mlockall", &self.mlockall),
            ("mallopt(M_MMAP_MAX, 0)", &self.no_mmap),
            ("mallopt(M_TRIM_THRESHOLD, -1)", &self.no_trim),
            ("mallopt(M_ARENA_MAX, 1)", &self.one_arena),
        ]
        .into_iter()
        .filter_map(|(name, r)| r.as_ref().err().map(|e| (name, e)))
    }
}

/// Locks the process's memory and stops glibc's allocator from returning heap pages. Every
/// step is tried even when an earlier one fails. Once locked, 256 KiB of the calling thread's
/// stack are touched, so the loop's deepest calls do not fault stack pages in mid-cycle.
pub fn lock_memory() -> MemoryLock {
    // SAFETY: no pointers; a failure only means pages may fault later.
    let mlockall = if unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } == 0 {
        prefault_stack();
        Ok(())
    } else {
        Err(io::Error::last_os_error())
    };
    MemoryLock {
        mlockall,
        no_mmap: mallopt(Param::MmapMax, 0),
        no_trim: mallopt(Param::TrimThreshold, -1),
        one_arena: mallopt(Param::ArenaMax, 1),
    }
}

#[inline(never)]
fn prefault_stack() {
    let mut buf = [0u8; 256 * 1024];
    std::hint::black_box(&mut buf);
}

#[derive(Clone, Copy)]
enum Param {
    MmapMax,
    TrimThreshold,
    ArenaMax,
}

#[cfg(target_env = "gnu")]
fn mallopt(param: Param, value: libc::c_int) -> io::Result<()> {
    let (p, name) = match param {
        Param::MmapMax => (libc::M_MMAP_MAX, "M_MMAP_MAX"),
        Param::TrimThreshold => (libc::M_TRIM_THRESHOLD, "M_TRIM_THRESHOLD"),
        Param::ArenaMax => (libc::M_ARENA_MAX, "M_ARENA_MAX"),
    };
    // SAFETY: mallopt takes two ints and only changes allocator tunables.
    if unsafe { libc::mallopt(p, value) } == 1 {
        Ok(())
    } else {
        Err(io::Error::other(format!(
            "mallopt({name}, {value}) refused"
        )))
    }
}

#[cfg(not(target_env = "gnu"))]
fn mallopt(_: Param, _: libc::c_int) -> io::Result<()> {
    Err(io::Error::new(
        io::ErrorKind::Unsupported,
        "mallopt is glibc's; this libc's heap may return pages",
    ))
}

/// What [`make_realtime`] achieved.
#[derive(Debug)]
pub struct Realtime {
    /// The SCHED_FIFO priority asked for.
    pub priority: i32,
    /// [`set_fifo`] on the calling thread.
    pub fifo: io::Result<()>,
    /// [`lock_memory`] for the process.
    pub memory: MemoryLock,
}

impl Realtime {
    /// True when every step worked.
    pub fn is_complete(&self) -> bool {
        self.fifo.is_ok() && self.memory.failures().next().is_none()
    }

    /// The first failure as one error whose message names the step (for callers that treat
    /// any shortfall as fatal, or log a single line).
    pub fn into_result(self) -> io::Result<()> {
        if let Err(e) = self.fifo {
            return Err(io::Error::new(
                e.kind(),
                format!("SCHED_FIFO {}: {e}", self.priority),
            ));
        }
        match self.memory.failures().next() {
            Some((step, e)) => Err(io::Error::new(e.kind(), format!("{step}: {e}"))),
            None => Ok(()),
        }
    }
}

/// One line per run log: `SCHED_FIFO 80: ok; mlockall: ok; ...`, with the error of each step
/// that failed.
impl fmt::Display for Realtime {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let show = |f: &mut fmt::Formatter<'_>, name: &str, r: &io::Result<()>| match r {
            Ok(()) => write!(f, "{name}: ok"),
            Err(e) => write!(f, "{name}: FAILED ({e})"),
        };
        show(f, &format!("SCHED_FIFO {}", self.priority), &self.fifo)?;
        for (name, r) in [
            ("; mlockall", &self.memory.mlockall),
            ("; mallopt(M_MMAP_MAX, 0)", &self.memory.no_mmap),
            ("; mallopt(M_TRIM_THRESHOLD, -1)", &self.memory.no_trim),
            ("; mallopt(M_ARENA_MAX, 1)", &self.memory.one_arena),
        ] {
            show(f, name, r)?;
        }
        Ok(())
    }
}

/// SCHED_FIFO at `priority` for the calling thread, then [`lock_memory`]; the memory is
/// locked even when the scheduler change is refused.
pub fn make_realtime(priority: i32) -> Realtime {
    Realtime {
        priority,
        fifo: set_fifo(priority),
        memory: lock_memory(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn timespec_splits_seconds_and_nanoseconds() {
        let ts = timespec_of(3 * NS_PER_S + 999_999_999);
        assert_eq!((ts.tv_sec, ts.tv_nsec), (3, 999_999_999));
        let ts = timespec_of(0);
        assert_eq!((ts.tv_sec, ts.tv_nsec), (0, 0));
        // u64::MAX ns is ~584 years: fits a 64-bit time_t, so no saturation is needed there.
        let ts = timespec_of(u64::MAX);
        assert_eq!(ts.tv_sec as u64, u64::MAX / NS_PER_S);
        assert_eq!(ts.tv_nsec as u64, u64::MAX % NS_PER_S);
    }

    #[test]
    fn sleep_never_wakes_before_its_deadline() {
        let t0 = now_ns();
        for k in 1..=5 {
            let deadline = t0 + k * 100_000;
            sleep_until_ns(deadline);
            let t = now_ns();
            assert!(t >= deadline, "woke {} ns early", deadline - t);
        }
        // A deadline in the past returns (without sleeping until some wrapped value).
        sleep_until_ns(t0);
        assert!(now_ns() >= t0 + 500_000);
    }

    #[test]
    fn fifo_priority_outside_1_to_99_is_refused_before_any_syscall() {
        for p in [0, -1, 100] {
            let e = set_fifo(p).unwrap_err();
            assert_eq!(e.kind(), io::ErrorKind::InvalidInput, "{p}");
            assert!(e.to_string().contains(&p.to_string()), "{e}");
        }
    }

    #[test]
    fn fifo_when_granted_is_the_threads_policy() {
        // On its own thread, so no other test runs under SCHED_FIFO.
        let (res, policy) = std::thread::spawn(|| {
            let r = set_fifo(1);
            // SAFETY: no arguments beyond pid 0 (this thread).
            (r, unsafe { libc::sched_getscheduler(0) })
        })
        .join()
        .unwrap();
        match res {
            Ok(()) => assert_eq!(policy, libc::SCHED_FIFO),
            Err(e) => {
                assert_eq!(e.raw_os_error(), Some(libc::EPERM), "{e}");
                assert_eq!(policy, libc::SCHED_OTHER);
            }
        }
    }

    #[test]
    fn lock_memory_sets_the_glibc_tunables_and_reports_mlockall() {
        let m = lock_memory();
        #[cfg(target_env = "gnu")]
        {
            assert!(m.no_mmap.is_ok(), "{m:?}");
            assert!(m.no_trim.is_ok(), "{m:?}");
            assert!(m.one_arena.is_ok(), "{m:?}");
        }
        // mlockall needs CAP_IPC_LOCK or a large enough RLIMIT_MEMLOCK.
        if let Err(e) = &m.mlockall {
            assert!(
                matches!(e.raw_os_error(), Some(libc::EPERM | libc::ENOMEM)),
                "{e}"
            );
        }
        let failed: Vec<&str> = m.failures().map(|(n, _)| n).collect();
        assert_eq!(failed.contains(&"mlockall"), m.mlockall.is_err());
        // SAFETY: undoes the lock so the rest of this test binary is not pinned in RAM.
        unsafe { libc::munlockall() };
    }

    #[test]
    fn report_names_each_failed_step_and_the_first_one_wins() {
        let r = Realtime {
            priority: 80,
            fifo: Ok(()),
            memory: MemoryLock {
                mlockall: Err(io::Error::from_raw_os_error(libc::EPERM)),
                no_mmap: Ok(()),
                no_trim: Err(io::Error::other("refused")),
                one_arena: Ok(()),
            },
        };
        assert!(!r.is_complete());
        let line = r.to_string();
        assert!(
            line.starts_with("SCHED_FIFO 80: ok; mlockall: FAILED ("),
            "{line}"
        );
        assert!(line.contains("mallopt(M_MMAP_MAX, 0): ok"), "{line}");
        assert!(
            line.contains("mallopt(M_TRIM_THRESHOLD, -1): FAILED (refused)"),
            "{line}"
        );
        assert!(line.ends_with("mallopt(M_ARENA_MAX, 1): ok"), "{line}");
        let e = r.into_result().unwrap_err();
        assert_eq!(e.kind(), io::ErrorKind::PermissionDenied);
        assert!(e.to_string().starts_with("mlockall: "), "{e}");

        let r = Realtime {
            priority: 5,
            fifo: Err(io::Error::from_raw_os_error(libc::EPERM)),
            memory: MemoryLock {
                mlockall: Ok(()),
                no_mmap: Ok(()),
                no_trim: Ok(()),
                one_arena: Ok(()),
            },
        };
        assert!(
            r.into_result()
                .unwrap_err()
                .to_string()
                .starts_with("SCHED_FIFO 5: ")
        );
    }
}
