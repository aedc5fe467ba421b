//! Guest-side timing probe: a 1 kHz absolute-deadline loop, as the controller and bridge run.
//!
//! Each cycle sleeps with `clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, deadline)` and
//! records lateness = wake-up time - deadline. Deadlines advance by exactly one period, so an
//! overrun shows up as lateness of the next cycles instead of being hidden. All samples go into
//! a vector allocated and touched before the loop, and memory is locked. Prints one parseable line:
//!
//! `rt-probe cycles=5000 period_us=1000 limit_us=1000 fifo=1 on_time=0.99980 p50_us=61.2 p99_us=130.4 max_us=1520.0`
//!
//! (followed by `late_cycles=`, `first_late_s=`, `last_late_s=`: how many cycles were late and
//! when the first and last of them happened, -1 when none), where `on_time` is the fraction
//! of cycles whose lateness is at most `limit_us`.

use std::process::ExitCode;

use clap::Parser;

#[derive(Parser)]
#[command(about = "1 kHz clock_nanosleep(TIMER_ABSTIME) lateness statistics")]
struct Args {
    #[arg(long, default_value_t = 5.0)]
    seconds: f64,
    #[arg(long, default_value_t = 1000)]
    period_us: u32,
    /// Lateness still counted as on time.
    #[arg(long, default_value_t = 1000)]
    limit_us: u32,
    /// Ask for SCHED_FIFO priority 50 (reported as `fifo=1`; without the privilege `fifo=0`).
    #[arg(long)]
    fifo: bool,
}

const NS: i64 = 1_000_000_000;

fn now() -> libc::timespec {
    let mut t = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: valid pointer to a timespec; CLOCK_MONOTONIC always exists.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut t) };
    t
}

fn to_ns(t: &libc::timespec) -> i64 {
    t.tv_sec * NS + t.tv_nsec
}

fn from_ns(ns: i64) -> libc::timespec {
    libc::timespec {
        tv_sec: ns / NS,
        tv_nsec: ns % NS,
    }
}

/// Value at quantile `q` of sorted samples (nearest rank).
fn quantile(sorted: &[i64], q: f64) -> i64 {
    let rank = ((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len());
    sorted[rank - 1]
}

fn run(a: &Args) -> Result<String, String> {
    if !(a.seconds > 0.0 && a.seconds <= 600.0) {
        return Err(format!("--seconds {} not in (0, 600]", a.seconds));
    }
    if a.period_us == 0 {
        return Err("--period-us must be positive".into());
    }
    // Best effort: without the privilege the loop still runs, and `fifo=0` says so.
    let mut fifo = false;
    if a.fifo {
        let p = libc::sched_param { sched_priority: 50 };
        // SAFETY: valid sched_param for the calling thread.
        fifo = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &p) } == 0;
        if !fifo {
            eprintln!(
                "rt-probe: SCHED_FIFO refused ({}), running at normal priority",
                std::io::Error::last_os_error()
            );
        }
    }
    let period = i64::from(a.period_us) * 1000;
    let cycles = ((a.seconds * 1e9) / period as f64).round().max(1.0) as usize;
    // Touched up front: a page fault inside the loop costs a trip through the UML kernel.
    let mut late = vec![0i64; cycles];
    // SAFETY: plain syscall; failure (no privilege) only means pages may be paged out.
    unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
    let mut deadline = to_ns(&now()) + period;
    for slot in late.iter_mut() {
        let ts = from_ns(deadline);
        loop {
            // SAFETY: valid timespec; a null remainder is allowed with TIMER_ABSTIME.
            let r = unsafe {
                libc::clock_nanosleep(
                    libc::CLOCK_MONOTONIC,
                    libc::TIMER_ABSTIME,
                    &ts,
                    std::ptr::null_mut(),
                )
            };
            match r {
                0 => break,
                libc::EINTR => continue,
                e => return Err(format!("clock_nanosleep: errno {e}")),
            }
        }
        *slot = to_ns(&now()) - deadline;
        deadline += period;
    }
    let limit = i64::from(a.limit_us) * 1000;
    // When the late cycles happened (seconds into the run): start-up transient or steady.
    let late_at = |i: usize| i as f64 * period as f64 / 1e9;
    let first_late = late.iter().position(|&l| l > limit).map(late_at);
    let last_late = late.iter().rposition(|&l| l > limit).map(late_at);
    let late_cycles = late.iter().filter(|&&l| l > limit).count();
    late.sort_unstable();
    let on_time = 1.0 - late_cycles as f64 / cycles as f64;
    let us = |ns: i64| ns as f64 / 1000.0;
    Ok(format!(
        "rt-probe cycles={cycles} period_us={} limit_us={} fifo={} on_time={on_time:.5} p50_us={:.1} p99_us={:.1} max_us={:.1} late_cycles={late_cycles} first_late_s={:.3} last_late_s={:.3}",
        a.period_us,
        a.limit_us,
        u8::from(fifo),
        us(quantile(&late, 0.5)),
        us(quantile(&late, 0.99)),
        us(*late.last().unwrap_or(&0)),
        first_late.unwrap_or(-1.0),
        last_late.unwrap_or(-1.0),
    ))
}

fn main() -> ExitCode {
    match run(&Args::parse()) {
        Ok(line) => {
            println!("{line}");
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("rt-probe: {e}");
            ExitCode::FAILURE
        }
    }
}
