//! The guest's timing floor (issue 14, point 4): a bare SCHED_FIFO 1 kHz loop that sends one
//! classic CAN frame per cycle, and a second process that echoes it back, as a drive answers a
//! master. What this measures is what the machine gives any 1 kHz CAN loop; the hil figures
//! are judged against it (`hil_tests::floor`).
//!
//! `can-floor [--seconds 5] [--iface vcan0] [--rt-priority 70] [--period-us 1000]` is the
//! pinger. It locks memory, takes SCHED_FIFO, opens the interface, starts `can-floor echo` (this
//! binary again, SCHED_FIFO one above, killed at the end), and waits until the echo answers
//! a hello frame. Then each cycle:
//!
//! 1. sleeps to the absolute deadline (`clock::sleep_until_ns`) and reads the clock once;
//!    a wake-up late by whole periods skips them, counted as missed, as the bridge counts
//!    them (`hil-bridge/src/pace.rs`, `SyncPacer::on_sync`);
//! 2. sends frame 0x321 carrying the cycle's sequence number (bytes 0-3, LE) and a run tag
//!    (bytes 4-7, the pinger's pid);
//! 3. waits with `ppoll` until the next deadline or until its echo (0x322, same data) is read,
//!    one clock read per wake-up; the round trip is that read minus the wake-up of step 1.
//!
//! An echo that comes after its cycle is still matched to it (answered, not in the cycle),
//! timed at the wake-up that read it. Everything the loop touches is allocated and written
//! before it starts. At the end one JSON line (a `hil_tests::floor::Floor`) goes to stdout.
//! The exit status is non-zero only when nothing could be measured (bad option, no
//! interface, the echo process did not start or never answered), with the reason on stderr;
//! without the privilege for SCHED_FIFO the loop still runs and reports `"fifo":false`.

use std::process::{Child, Command, ExitCode, Stdio};

use can_linux::{BATCH, CanLinux, Poller, clock};
use canopen::Frame;
use canopen::bus::CanBus;
use clap::{Parser, Subcommand};
use hil_tests::floor::Floor;

/// The pinger's frame; the echo answers with [`ECHO_ID`] and the same data.
const PING_ID: u16 = 0x321;
const ECHO_ID: u16 = 0x322;
/// Sequence number of the hello frames that wait for the echo to be up.
const HELLO: u32 = u32::MAX;
/// How long the echo process has to answer its first hello.
const HELLO_TIMEOUT_NS: u64 = 5_000_000_000;
const HELLO_EVERY_NS: u64 = 20_000_000;
/// After the last cycle, how long late echoes are still collected.
const DRAIN_NS: u64 = 20_000_000;
/// Histogram range, µs (1 µs bins; longer samples go into the last bin, `max` is exact).
const HIST_US: usize = 20_000;
const MAX_SLOTS: u64 = 1_000_000;

#[derive(Parser, Debug)]
#[command(
    about = "1 kHz SCHED_FIFO CAN ping with an echo process: the guest's timing floor (JSON)",
    args_conflicts_with_subcommands = true
)]
struct Args {
    #[command(subcommand)]
    sub: Option<Sub>,
    /// Length of the measurement.
    #[arg(long, default_value_t = 5.0)]
    seconds: f64,
    #[arg(long, default_value = "vcan0")]
    iface: String,
    /// SCHED_FIFO priority of the loop; the echo runs one above (at most 99).
    #[arg(long, default_value_t = 70)]
    rt_priority: i32,
    #[arg(long, default_value_t = 1000)]
    period_us: u64,
}

#[derive(Subcommand, Debug)]
enum Sub {
    /// The echo side (started by the pinger): answers every ping frame on `iface`.
    Echo {
        #[arg(long, default_value = "vcan0")]
        iface: String,
        #[arg(long)]
        rt_priority: Option<i32>,
    },
}

/// Microsecond histogram, preallocated.
struct Hist {
    bins: Vec<u32>,
    n: u64,
    max: u64,
}

impl Hist {
    fn new() -> Self {
        Hist {
            bins: touched(HIST_US + 1),
            n: 0,
            max: 0,
        }
    }

    fn add(&mut self, us: u64) {
        let i = (us as usize).min(self.bins.len() - 1);
        self.bins[i] += 1;
        self.n += 1;
        self.max = self.max.max(us);
    }

    /// Nearest rank, as the bridge's statistics; 0 when empty.
    fn pct(&self, p: f64) -> u64 {
        if self.n == 0 {
            return 0;
        }
        let want = ((self.n as f64 * p).ceil() as u64).max(1);
        let mut acc = 0u64;
        for (i, &c) in self.bins.iter().enumerate() {
            acc += u64::from(c);
            if acc >= want {
                // The last bin holds everything longer; its one exact value is the max.
                return if i + 1 == self.bins.len() {
                    self.max
                } else {
                    i as u64
                };
            }
        }
        self.max
    }
}

/// A vector of `n` defaults, each written once, so the loop takes no page faults (each a
/// ptrace round trip or worse in the UML guest).
fn touched<T: Copy + Default>(n: usize) -> Vec<T> {
    let mut v = vec![T::default(); n];
    for x in v.iter_mut() {
        // SAFETY: `x` is a valid, aligned, initialized element.
        unsafe { std::ptr::write_volatile(x, T::default()) };
    }
    v
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
enum Slot {
    #[default]
    Unsent,
    Outstanding,
    Answered,
}

/// Sequence number and tag of an echo frame.
fn echo_of(f: &Frame) -> Option<(u32, u32)> {
    if !f.is_data() || f.id() != ECHO_ID || f.len() != 8 {
        return None;
    }
    let d = f.data();
    Some((
        u32::from_le_bytes([d[0], d[1], d[2], d[3]]),
        u32::from_le_bytes([d[4], d[5], d[6], d[7]]),
    ))
}

/// The pinger's counters and per-cycle state.
struct Run {
    tag: u32,
    /// Wake-up instant (ns) of each cycle, its send time.
    sent_at: Vec<u64>,
    state: Vec<Slot>,
    rtt: Hist,
    late: Hist,
    cycles: u64,
    missed: u64,
    answered: u64,
    answered_in_cycle: u64,
    stray: u64,
    send_errors: u64,
    bus_errors: u64,
}

impl Run {
    fn new(tag: u32, slots: usize) -> Self {
        Run {
            tag,
            sent_at: touched(slots),
            state: touched(slots),
            rtt: Hist::new(),
            late: Hist::new(),
            cycles: 0,
            missed: 0,
            answered: 0,
            answered_in_cycle: 0,
            stray: 0,
            send_errors: 0,
            bus_errors: 0,
        }
    }

    fn outstanding(&self) -> u64 {
        self.cycles - self.answered - self.send_errors
    }

    /// A frame read at `t` while cycle `current` runs until `next`; true when it is that
    /// cycle's echo, in time.
    fn on_frame(&mut self, f: &Frame, t: u64, current: usize, next: u64) -> bool {
        let Some((seq, _)) = echo_of(f).filter(|&(_, tag)| tag == self.tag) else {
            self.stray += 1;
            return false;
        };
        if seq == HELLO {
            // A late answer to one of the hellos before the loop.
            return false;
        }
        let i = seq as usize;
        if self.state.get(i) != Some(&Slot::Outstanding) {
            self.stray += 1;
            return false;
        }
        self.state[i] = Slot::Answered;
        self.answered += 1;
        self.rtt.add(t.saturating_sub(self.sent_at[i]) / 1000);
        let in_cycle = i == current && t < next;
        self.answered_in_cycle += u64::from(in_cycle);
        in_cycle
    }

    /// Reads echoes until `until` (ns), from `t`, the last clock read; with `stop_on_answer`
    /// returns once cycle `current`'s echo is in, otherwise once nothing is outstanding.
    fn serve(
        &mut self,
        can: &mut CanLinux,
        poller: &mut Poller,
        mut t: u64,
        current: usize,
        until: u64,
        stop_on_answer: bool,
    ) {
        while t < until && (stop_on_answer || self.outstanding() > 0) {
            let ready = match poller.wait((until - t) / 1000) {
                Ok(r) => r,
                Err(_) => {
                    self.bus_errors += 1;
                    return;
                }
            };
            if ready == 0 {
                return;
            }
            t = clock::now_ns();
            let mut got = false;
            loop {
                match can.try_recv() {
                    Ok(Some(f)) => got |= self.on_frame(&f, t, current, until),
                    Ok(None) => break,
                    Err(_) => {
                        self.bus_errors += 1;
                        break;
                    }
                }
            }
            if got && stop_on_answer {
                return;
            }
        }
    }
}

/// The echo process, killed (and reaped) when dropped.
struct Echo(Child);

impl Drop for Echo {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn spawn_echo(iface: &str, priority: i32) -> Result<Echo, String> {
    let me = std::env::current_exe().map_err(|e| format!("finding this binary: {e}"))?;
    Command::new(&me)
        .args(["echo", "--iface", iface, "--rt-priority"])
        .arg(priority.to_string())
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .map(Echo)
        .map_err(|e| format!("starting the echo process {}: {e}", me.display()))
}

/// Sends hellos until the echo answers one.
fn wait_for_echo(
    can: &mut CanLinux,
    poller: &mut Poller,
    echo: &mut Echo,
    iface: &str,
    tag: u32,
) -> Result<(), String> {
    let mut hello = [0u8; 8];
    hello[..4].copy_from_slice(&HELLO.to_le_bytes());
    hello[4..].copy_from_slice(&tag.to_le_bytes());
    let hello = Frame::new(PING_ID, &hello).map_err(|e| e.to_string())?;
    let t0 = clock::now_ns();
    let mut next_hello = t0;
    loop {
        let t = clock::now_ns();
        if t >= t0 + HELLO_TIMEOUT_NS {
            return Err(format!(
                "the echo process did not answer on {iface} within {} s",
                HELLO_TIMEOUT_NS / 1_000_000_000
            ));
        }
        if let Ok(Some(st)) = echo.0.try_wait() {
            return Err(format!("the echo process exited ({st}) before answering"));
        }
        if t >= next_hello {
            // A full queue only delays the hello.
            let _ = can.send(&hello);
            next_hello = t + HELLO_EVERY_NS;
        }
        let ready = poller
            .wait((next_hello - t) / 1000)
            .map_err(|e| format!("ppoll on {iface}: {e}"))?;
        if ready == 0 {
            continue;
        }
        while let Some(f) = can
            .try_recv()
            .map_err(|e| format!("receive on {iface}: {e}"))?
        {
            if echo_of(&f) == Some((HELLO, tag)) {
                return Ok(());
            }
        }
    }
}

fn ping(a: &Args) -> Result<Floor, String> {
    if !(a.seconds > 0.0 && a.seconds <= 600.0) {
        return Err(format!("--seconds {} not in (0, 600]", a.seconds));
    }
    if !(100..=100_000).contains(&a.period_us) {
        return Err(format!("--period-us {} not in 100..=100000", a.period_us));
    }
    let period = a.period_us * 1000;
    let slots = ((a.seconds * 1e9) / period as f64).round().max(1.0) as u64;
    if slots > MAX_SLOTS {
        return Err(format!(
            "{slots} cycles asked for (--seconds / --period-us); at most {MAX_SLOTS}"
        ));
    }
    let rt = clock::make_realtime(a.rt_priority);
    if !rt.is_complete() {
        eprintln!("can-floor: {rt}");
    }
    let fifo = rt.fifo.is_ok();
    let memory_locked = rt.memory.failures().next().is_none();
    let mut can = CanLinux::open(&a.iface, false).map_err(|e| e.to_string())?;
    let mut poller = Poller::new(&[&can]);
    let tag = std::process::id();
    let mut echo = spawn_echo(&a.iface, (a.rt_priority + 1).min(99))?;
    wait_for_echo(&mut can, &mut poller, &mut echo, &a.iface, tag)?;
    // SAFETY: plain syscall on our child's pid.
    let echo_fifo = libc::pid_t::try_from(echo.0.id())
        .is_ok_and(|pid| unsafe { libc::sched_getscheduler(pid) } == libc::SCHED_FIFO);

    let mut run = Run::new(tag, slots as usize);
    let mut frame = Frame::new(PING_ID, &[0; 8]).map_err(|e| e.to_string())?;
    frame.data_mut()[4..].copy_from_slice(&tag.to_le_bytes());
    let mut deadline = clock::now_ns() + period;
    let mut done = 0u64;
    while done < slots {
        clock::sleep_until_ns(deadline);
        let t = clock::now_ns();
        let late = t.saturating_sub(deadline);
        run.late.add(late / 1000);
        // The bridge's lost-slot rule: whole periods late are skipped, not caught up.
        let missed = if late >= period { late / period } else { 0 };
        run.missed += missed;
        done += 1 + missed;
        deadline += (missed + 1) * period;
        let seq = run.cycles as usize;
        run.cycles += 1;
        frame.data_mut()[..4].copy_from_slice(&(seq as u32).to_le_bytes());
        match can.send(&frame) {
            Ok(()) => {
                run.sent_at[seq] = t;
                run.state[seq] = Slot::Outstanding;
            }
            Err(_) => run.send_errors += 1,
        }
        run.serve(&mut can, &mut poller, t, seq, deadline, true);
    }
    let t = clock::now_ns();
    run.serve(&mut can, &mut poller, t, usize::MAX, t + DRAIN_NS, false);
    let echo_alive = matches!(echo.0.try_wait(), Ok(None));
    drop(echo);
    if !echo_alive {
        eprintln!("can-floor: the echo process ended before the run did");
    }
    if run.bus_errors > 0 {
        eprintln!(
            "can-floor: {} receive errors on {}",
            run.bus_errors, a.iface
        );
    }
    Ok(Floor {
        cycles: run.cycles,
        missed: run.missed,
        miss_rate: run.missed as f64 / (run.cycles + run.missed).max(1) as f64,
        answered: run.answered,
        answered_in_cycle: run.answered_in_cycle,
        unanswered: run.cycles - run.answered,
        stray_frames: run.stray,
        send_errors: run.send_errors,
        rtt_p50_us: run.rtt.pct(0.5),
        rtt_p99_us: run.rtt.pct(0.99),
        rtt_max_us: run.rtt.max,
        late_p50_us: run.late.pct(0.5),
        late_p99_us: run.late.pct(0.99),
        late_max_us: run.late.max,
        fifo,
        rt_priority: a.rt_priority,
        echo_fifo,
        echo_alive,
        memory_locked,
        period_us: a.period_us,
        iface: a.iface.clone(),
    })
}

/// Answers every ping frame with the same data under [`ECHO_ID`], until killed.
fn echo(iface: &str, priority: Option<i32>) -> Result<(), String> {
    // SAFETY: plain prctl; the echo must not outlive the pinger, whatever ends it.
    unsafe { libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL) };
    if let Some(p) = priority {
        let rt = clock::make_realtime(p);
        if !rt.is_complete() {
            eprintln!("can-floor echo: {rt}");
        }
    }
    let mut can = CanLinux::open(iface, false).map_err(|e| e.to_string())?;
    let mut poller = Poller::new(&[&can]);
    let mut batch = [Frame::error(0, &[]); BATCH];
    loop {
        if poller
            .wait(1_000_000)
            .map_err(|e| format!("ppoll on {iface}: {e}"))?
            == 0
        {
            continue;
        }
        let mut k = 0;
        while let Some(f) = can
            .try_recv()
            .map_err(|e| format!("receive on {iface}: {e}"))?
        {
            if !(f.is_data() && f.id() == PING_ID) {
                continue;
            }
            if let Ok(e) = Frame::new(ECHO_ID, f.data()) {
                batch[k] = e;
                k += 1;
            }
            if k == BATCH {
                // A full queue loses these echoes; the pinger counts them unanswered.
                let _ = can.send_batch(&batch);
                k = 0;
            }
        }
        if k > 0 {
            let _ = can.send_batch(&batch[..k]);
        }
    }
}

fn main() -> ExitCode {
    let a = Args::parse();
    let r = match &a.sub {
        Some(Sub::Echo { iface, rt_priority }) => echo(iface, *rt_priority).map(|()| None),
        None => ping(&a).map(Some),
    };
    match r {
        Ok(Some(floor)) => match serde_json::to_string(&floor) {
            Ok(line) => {
                println!("{line}");
                ExitCode::SUCCESS
            }
            Err(e) => {
                eprintln!("can-floor: {e}");
                ExitCode::FAILURE
            }
        },
        Ok(None) => ExitCode::SUCCESS,
        Err(e) => {
            let who = if a.sub.is_some() {
                "can-floor echo"
            } else {
                "can-floor"
            };
            eprintln!("{who}: {e}");
            ExitCode::FAILURE
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_are_nearest_rank_and_the_overflow_bin_reads_the_max() {
        let mut h = Hist::new();
        assert_eq!((h.pct(0.5), h.pct(0.99), h.max), (0, 0, 0));
        for us in 1..=100 {
            h.add(us);
        }
        assert_eq!((h.pct(0.5), h.pct(0.99), h.max), (50, 99, 100));
        h.add(50_000);
        assert_eq!(h.pct(1.0), 50_000);
        assert_eq!(h.max, 50_000);
    }

    #[test]
    fn echoes_are_matched_to_their_cycle_once() {
        let mut run = Run::new(7, 4);
        let echo = |seq: u32, tag: u32| {
            let mut d = [0u8; 8];
            d[..4].copy_from_slice(&seq.to_le_bytes());
            d[4..].copy_from_slice(&tag.to_le_bytes());
            Frame::new(ECHO_ID, &d).unwrap()
        };
        for i in 0..3 {
            run.sent_at[i] = 1_000_000 * (i as u64 + 1);
            run.state[i] = Slot::Outstanding;
            run.cycles += 1;
        }
        // Cycle 0's echo 150 µs after its send, in its cycle.
        assert!(run.on_frame(&echo(0, 7), 1_150_000, 0, 2_000_000));
        // Again: a duplicate is stray.
        assert!(!run.on_frame(&echo(0, 7), 1_160_000, 0, 2_000_000));
        // Cycle 1's echo read during cycle 2: answered, not in its cycle.
        assert!(!run.on_frame(&echo(1, 7), 3_100_000, 2, 4_000_000));
        // Another run's tag, a hello, a frame of another id, a cycle never sent.
        assert!(!run.on_frame(&echo(2, 8), 3_200_000, 2, 4_000_000));
        assert!(!run.on_frame(&echo(HELLO, 7), 3_200_000, 2, 4_000_000));
        let other = Frame::new(0x181, &[0; 8]).unwrap();
        assert!(!run.on_frame(&other, 3_200_000, 2, 4_000_000));
        assert!(!run.on_frame(&echo(3, 7), 3_200_000, 2, 4_000_000));
        assert_eq!((run.answered, run.answered_in_cycle, run.stray), (2, 1, 4));
        assert_eq!(run.outstanding(), 1);
        assert_eq!((run.rtt.pct(0.5), run.rtt.max), (150, 1100));
    }
}
