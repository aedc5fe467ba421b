//! `hil-bridge`: LCM joint commands -> CiA 402 drives on SocketCAN -> LCM joint status, 1 kHz.
//!
//! One thread does the 1 kHz work, and it is built to make few syscalls: in the UML guest that
//! runs the vcan tests each syscall is a ptrace round trip (~8 µs) and a wake-up of another
//! thread costs ~40 µs, so CPU time there is syscalls. The cycle thread owns the [`Bridge`]
//! core, the CAN sockets, a UDP socket on the LCM group and a publish-only liblcm handle. Each
//! cycle it:
//! 1. sleeps to the absolute CLOCK_MONOTONIC time the [`SyncPacer`] gives for the next SYNC
//!    (`clock_nanosleep(TIMER_ABSTIME)`: the deadline, never sooner than the load ceiling
//!    allows after the last SYNC) and reads the clock once;
//! 2. asks with one `ppoll(0)` which sockets have input, takes all pending LCM datagrams in
//!    one `recvmmsg` (joint commands and operator requests; see [`lcm::udpm_rx`] for why
//!    not liblcm) and the CAN frames that came while it slept;
//! 3. runs [`Bridge::cycle`] and sends each bus's frames (RPDOs, then SYNC) in one `sendmmsg`;
//! 4. waits with `ppoll` for the TPDOs (one clock read and one `recvmmsg` per readable bus per
//!    wake) and publishes the joint status on the liblcm handle as soon as it is complete
//!    (that handle never subscribes, so liblcm runs no receive thread: one `sendmsg`), then
//!    sleeps again. The bridge status goes out every `status_period_ms` (10 Hz by default).
//!
//! With `--candump FILE` (or the `candump` config key) every frame sent and received is also
//! written as a `candump -L` line, into preallocated 256 KiB chunks that a writer thread of
//! normal priority writes to the file. The main thread only logs the core's events (it polls
//! a channel every 20 ms, so the cycle thread never wakes it). Nothing in the cycle thread
//! allocates after start-up; it tries SCHED_FIFO + mlockall and logs when that is refused.
//!
//! SIGINT/SIGTERM: the cycle thread disarms (zero torque, "disable voltage"), keeps cycling
//! for `--shutdown-cycles` so the drives receive it, then exits. At exit a table of cycle
//! statistics is printed (missed cycles, SYNC jitter, SYNC-to-feedback round trip,
//! fresh-feedback fraction, bus loads, LCM and candump counters, the safety and arming counts).

use anyhow::{Context, bail};
use can_linux::{CanLinux, Poller, clock};
use canopen::bus::{BusError, CanBus};
use canopen::master::MasterEvent;
use canopen::{Frame, Instant};
use clap::Parser;
use crossbeam_channel::{Receiver, Sender, bounded};
use hil_bridge::{Bridge, Config, Event, Operator, SyncPacer, candump, edge};
use lcm::udpm_rx::{RxCounters, UdpmRx, UdpmUrl};
use lcmtypes::{DecodeError, Message, channels, hil};
use std::io::Write;
use std::os::fd::{AsRawFd, RawFd};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;
use tracing::{error, info, warn};

/// Largest joint count accepted (the UDP receive buffers are sized for it).
const MAX_JOINTS: usize = 16;

#[derive(Parser, Debug)]
#[command(about = "LCM <-> SocketCAN bridge to CiA 402 drives at 1 kHz")]
struct Args {
    /// Bridge configuration (TOML), see hil-bridge/bridge.toml.
    config: PathBuf,
    /// liblcm URL (udpm:// only: the bridge receives on the group itself).
    #[arg(long, default_value = lcm::DEFAULT_URL)]
    lcm_url: String,
    /// SCHED_FIFO priority of the cycle thread (0: do not try).
    #[arg(long, default_value_t = 80)]
    rt_priority: i32,
    /// Stop after this many seconds (default: until SIGINT/SIGTERM).
    #[arg(long)]
    duration_s: Option<f64>,
    /// Send ARM by itself once every drive is operational (tests and benches only). The
    /// session still needs its first command within `timeouts.arming_timeout_ms`.
    #[arg(long)]
    auto_arm: bool,
    /// Cycles run after a stop request so the drives receive zero torque and disable.
    #[arg(long, default_value_t = 20)]
    shutdown_cycles: u32,
    /// Only validate the configuration and print the worst-case bus loads.
    #[arg(long)]
    check: bool,
    /// While a session runs, send each SYNC as soon as the controller's command for it
    /// arrives (from as early as keeps every bus under its load ceiling, at most 300 us, to
    /// 300 us after the period's deadline; the deadline grid follows the controller), instead
    /// of on the bridge's own grid where a command waits up to a period for the next SYNC.
    /// Without a command in the window the SYNC goes out at its end. Either way no SYNC goes
    /// sooner than worst-case load / ceiling of a period after the last (`SyncPacer`).
    #[arg(long)]
    sync_on_command: bool,
    /// Record every CAN frame sent and received to FILE in `candump -L` format (overrides
    /// the config's `candump` key).
    #[arg(long, value_name = "FILE")]
    candump: Option<PathBuf>,
}

static STOP: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    STOP.store(true, Ordering::SeqCst);
}

fn main() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    if let Err(e) = run(Args::parse()) {
        error!("{e:#}");
        eprintln!("hil-bridge: {e:#}");
        std::process::exit(1);
    }
}

/// What the cycle thread hands the main thread to log.
#[derive(Debug)]
enum Log {
    Core(Event),
    /// A datagram on one of our channels that did not decode (counted too).
    BadMessage {
        channel: &'static str,
        error: DecodeError,
    },
    UnknownOperator(i8),
    OperatorRefused(Operator, hil_bridge::bridge::OperatorRefused),
    PublishFailed(&'static str),
    Session(i64),
    AutoArmed(i64),
}

fn run(args: Args) -> anyhow::Result<()> {
    let text = std::fs::read_to_string(&args.config)
        .with_context(|| format!("reading config {}", args.config.display()))?;
    let cfg =
        Config::from_toml(&text).with_context(|| format!("config {}", args.config.display()))?;
    if cfg.joints.len() > MAX_JOINTS {
        bail!(
            "config {}: `joint`: at most {MAX_JOINTS} joints",
            args.config.display()
        );
    }
    // Session ids rise across restarts: a controller cannot reuse one from an earlier run.
    let first_session = (clock::now_ns() / 1_000_000) as i64 % (1 << 40) + 1;
    let bridge = Bridge::new(cfg.clone(), first_session)
        .with_context(|| format!("config {}", args.config.display()))?;
    for (name, load) in bridge.worst_case_loads() {
        info!(bus = name, "worst-case bus load {:.1} %", load * 100.0);
        if args.check {
            println!("bus {name}: worst-case load {:.1} %", load * 100.0);
        }
    }
    let endpoint = UdpmUrl::parse(&args.lcm_url).context("--lcm-url")?;
    if args.check {
        return Ok(());
    }
    let mut buses = Vec::new();
    for b in &cfg.buses {
        buses.push(
            CanLinux::open(&b.interface, b.fd.is_some())
                .with_context(|| format!("bus `{}`", b.name))?,
        );
    }
    let rx = UdpmRx::open(&endpoint, RX_BATCH)
        .with_context(|| format!("LCM receive socket on {}", args.lcm_url))?;
    // Never subscribed (and never asked for its fileno): liblcm then opens no receive socket.
    let publisher =
        lcm::Lcm::open(&args.lcm_url).with_context(|| format!("LCM {}", args.lcm_url))?;
    let dump = match args.candump.as_ref().or(cfg.candump.as_ref()) {
        Some(p) => Some(CanDump::create(
            p,
            cfg.buses.iter().map(|b| b.interface.clone()).collect(),
        )?),
        None => None,
    };

    // SAFETY: the handler only stores to an atomic.
    unsafe {
        libc::signal(libc::SIGINT, on_signal as *const () as libc::sighandler_t);
        libc::signal(libc::SIGTERM, on_signal as *const () as libc::sighandler_t);
    }

    let (log_tx, log_rx) = bounded::<Log>(1024);
    let opts = CycleOpts {
        rt_priority: args.rt_priority,
        duration_us: args.duration_s.map(|s| (s * 1e6) as u64),
        auto_arm: args.auto_arm,
        shutdown_cycles: args.shutdown_cycles,
        sync_on_command: args.sync_on_command,
    };
    let cycle = std::thread::Builder::new()
        .name("cycle".into())
        .spawn(move || {
            cycle_thread(
                bridge,
                buses,
                CycleIo {
                    rx,
                    publisher,
                    dump,
                    log: log_tx,
                },
                opts,
            )
        })?;
    // Poll, do not block: a blocked receiver would make every send of the cycle thread a
    // futex wake-up.
    while !cycle.is_finished() {
        drain_log(&log_rx);
        std::thread::sleep(Duration::from_millis(20));
    }
    drain_log(&log_rx);
    let stats = cycle
        .join()
        .map_err(|_| anyhow::anyhow!("cycle thread panicked"))??;
    println!("{stats}");
    Ok(())
}

fn drain_log(rx: &Receiver<Log>) {
    while let Ok(l) = rx.try_recv() {
        match l {
            Log::Core(e) => log_event(&e),
            Log::BadMessage { channel, error } => {
                warn!(channel, ?error, "undecodable message ignored (counted)")
            }
            Log::UnknownOperator(code) => warn!(code, "unknown operator command ignored"),
            Log::OperatorRefused(op, e) => warn!(?op, "operator command refused: {e}"),
            Log::PublishFailed(channel) => warn!(channel, "publish failed (counted)"),
            Log::Session(s) => info!(session = s, "session"),
            Log::AutoArmed(s) => info!(session = s, "auto-armed"),
        }
    }
}

fn log_event(e: &Event) {
    match e {
        Event::SafetyStop(t) => error!(?t, "SAFETY STOP: every drive quick-stopped"),
        Event::CommandRefused(r) => warn!("command refused: {r}"),
        Event::CommandClamped {
            joint,
            requested_nm,
        } => {
            warn!(joint, requested_nm, "command clamped to max_torque_nm")
        }
        Event::CommandStale { age_us } => warn!(age_us, "command stream stale: zero torque"),
        Event::Armed { session_id } => {
            info!(
                session_id,
                "armed: drives to Switched On, waiting for the first command"
            )
        }
        Event::FirstCommand {
            session_id,
            waited_us,
        } => info!(
            session_id,
            waited_us, "first command: drives to Operation Enabled, watchdog on"
        ),
        Event::ArmTimedOut {
            session_id,
            waited_us,
        } => warn!(
            session_id,
            waited_us,
            "ARM TIMED OUT: no command within timeouts.arming_timeout_ms, drives disabled \
             (refused arm, nothing latched)"
        ),
        Event::Drive {
            bus,
            event: event @ MasterEvent::ConfigFailed { .. },
        } => error!(bus, ?event, "drive configuration failed"),
        Event::Drive { bus, event } => info!(bus, ?event, "drive"),
        other => info!(?other, "bridge"),
    }
}

// ------------------------------------------------------------------ LCM receive socket

/// Datagrams taken per `recvmmsg` of the own socket on the LCM group ([`lcm::udpm_rx`]).
const RX_BATCH: usize = 16;

// ------------------------------------------------------------------ candump recorder

/// Size of one candump chunk; at 6 drives on 2 buses the log grows ~0.6 MB/s.
const CHUNK: usize = 256 * 1024;
/// Chunks in flight (one being filled, the others queued or being written).
const CHUNKS: usize = 4;

/// Formats frames into preallocated chunks and hands full chunks to a writer thread.
struct CanDump {
    path: PathBuf,
    ifaces: Vec<String>,
    buf: Vec<u8>,
    full: Option<Sender<Vec<u8>>>,
    empty: Receiver<Vec<u8>>,
    writer: Option<std::thread::JoinHandle<std::io::Result<u64>>>,
    lines: u64,
    /// Frames not recorded because the writer fell behind (every chunk was full).
    lost: u64,
}

impl CanDump {
    fn create(path: &Path, ifaces: Vec<String>) -> anyhow::Result<Self> {
        let file = std::fs::File::create(path)
            .with_context(|| format!("--candump: creating {}", path.display()))?;
        let (full_tx, full_rx) = bounded::<Vec<u8>>(CHUNKS);
        let (empty_tx, empty_rx) = bounded::<Vec<u8>>(CHUNKS);
        for _ in 1..CHUNKS {
            empty_tx
                .send(Vec::with_capacity(CHUNK))
                .expect("the pool has room for every chunk");
        }
        let writer = std::thread::Builder::new().name("candump".into()).spawn(
            move || -> std::io::Result<u64> {
                let mut file = file;
                let mut bytes = 0u64;
                for mut chunk in full_rx {
                    file.write_all(&chunk)?;
                    bytes += chunk.len() as u64;
                    chunk.clear();
                    let _ = empty_tx.try_send(chunk);
                }
                file.flush()?;
                Ok(bytes)
            },
        )?;
        Ok(CanDump {
            path: path.to_path_buf(),
            ifaces,
            buf: Vec::with_capacity(CHUNK),
            full: Some(full_tx),
            empty: empty_rx,
            writer: Some(writer),
            lines: 0,
            lost: 0,
        })
    }

    fn record(&mut self, t_us: u64, bus: usize, f: &Frame) {
        if self.buf.capacity() - self.buf.len() < candump::MAX_LINE {
            if let Ok(next) = self.empty.try_recv() {
                let full = std::mem::replace(&mut self.buf, next);
                if let Some(tx) = &self.full {
                    // The channel holds every chunk there is, so this never finds it full;
                    // a dead writer (write error) is reported by `finish`.
                    let _ = tx.try_send(full);
                }
            } else {
                self.lost += 1;
                return;
            }
        }
        candump::write_line(&mut self.buf, t_us, &self.ifaces[bus], f);
        self.lines += 1;
    }

    /// Writes what is left and closes the file; returns (lines, lost, bytes written).
    fn finish(mut self) -> anyhow::Result<(u64, u64, u64)> {
        if let Some(tx) = self.full.take() {
            let _ = tx.send(std::mem::take(&mut self.buf));
        }
        let bytes = self
            .writer
            .take()
            .map(|w| w.join())
            .transpose()
            .map_err(|_| anyhow::anyhow!("candump writer panicked"))?
            .transpose()
            .with_context(|| format!("--candump: writing {}", self.path.display()))?
            .unwrap_or(0);
        Ok((self.lines, self.lost, bytes))
    }
}

// ------------------------------------------------------------------ the cycle thread

struct CycleIo {
    rx: UdpmRx,
    publisher: lcm::Lcm,
    dump: Option<CanDump>,
    log: Sender<Log>,
}

struct CycleOpts {
    rt_priority: i32,
    duration_us: Option<u64>,
    auto_arm: bool,
    shutdown_cycles: u32,
    sync_on_command: bool,
}

/// Microsecond histogram up to 20 ms, preallocated.
struct Hist {
    bins: Vec<u32>,
    n: u64,
    max: u64,
}

impl Hist {
    fn new() -> Self {
        Hist {
            bins: vec![0; 20_001],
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
    fn pct(&self, p: f64) -> u64 {
        let want = (self.n as f64 * p).ceil() as u64;
        let mut acc = 0u64;
        for (i, &c) in self.bins.iter().enumerate() {
            acc += c as u64;
            if acc >= want.max(1) {
                return i as u64;
            }
        }
        self.max
    }
}

/// Cycle statistics printed at exit.
struct Stats {
    cycles: u64,
    missed: u64,
    jitter: Hist,
    rtt: Hist,
    statuses: u64,
    fresh: u64,
    /// The same two counts over the statuses of an armed session only (the controlled run,
    /// without boot and arming).
    statuses_armed: u64,
    fresh_armed: u64,
    /// Cycles run and slots missed while a session was armed (the controlled run, without
    /// start-up and boot).
    cycles_armed: u64,
    missed_armed: u64,
    reports: u64,
    /// Sum of each bus's measured load over the status windows.
    load_sum: Vec<f64>,
    /// Each bus's highest window load and longest backlog [us] (`BusReport::max_backlog_us`).
    load_max: Vec<f64>,
    backlog_max: Vec<u64>,
    /// (bus, worst case, mean measured).
    loads: Vec<(String, f64, f64)>,
    /// The LCM receive socket's counters (datagrams, fragments, bad, kernel overflow).
    lcm_rx: RxCounters,
    lcm_commands: u64,
    lcm_bad: u64,
    publish_errors: u64,
    /// (lines, lost, bytes) of the candump log.
    candump: Option<(u64, u64, u64)>,
    /// The core's counters at exit (refused and clamped commands, watchdog, safety stops).
    core: hil_bridge::bridge::Counters,
    /// Command to feedback [us]: from reading a joint command off the socket to publishing
    /// the first fresh joint status whose SYNC carried it (one sample per command that a
    /// SYNC carried).
    cmd_rtt: Hist,
    /// SYNCs sent on a command's arrival (`--sync-on-command`).
    synced_on_command: u64,
    /// Shortest SYNC spacing allowed [us] and SYNCs it held back ([`SyncPacer`]).
    sync_min_spacing_us: u64,
    sync_held: u64,
}

impl std::fmt::Display for Stats {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(f, "hil-bridge stats")?;
        writeln!(f, "cycles            {}", self.cycles)?;
        writeln!(
            f,
            "missed_cycles     {} ({:.3} %)",
            self.missed,
            100.0 * self.missed as f64 / (self.cycles + self.missed).max(1) as f64
        )?;
        writeln!(
            f,
            "missed_armed      {} of {} cycles ({:.3} %)",
            self.missed_armed,
            self.cycles_armed,
            100.0 * self.missed_armed as f64
                / (self.cycles_armed + self.missed_armed).max(1) as f64
        )?;
        writeln!(
            f,
            "sync_jitter_us    p50 {} p99 {} max {}",
            self.jitter.pct(0.5),
            self.jitter.pct(0.99),
            self.jitter.max
        )?;
        writeln!(
            f,
            "sync_spacing      min_us {} held {}",
            self.sync_min_spacing_us, self.sync_held
        )?;
        writeln!(
            f,
            "sync_to_feedback_us p50 {} p99 {} max {} (n {})",
            self.rtt.pct(0.5),
            self.rtt.pct(0.99),
            self.rtt.max,
            self.rtt.n
        )?;
        writeln!(
            f,
            "fresh_feedback    {} of {} statuses ({:.4})",
            self.fresh,
            self.statuses,
            self.fresh as f64 / self.statuses.max(1) as f64
        )?;
        writeln!(
            f,
            "fresh_armed       {} of {} statuses ({:.4})",
            self.fresh_armed,
            self.statuses_armed,
            self.fresh_armed as f64 / self.statuses_armed.max(1) as f64
        )?;
        for (i, (name, worst, measured)) in self.loads.iter().enumerate() {
            writeln!(
                f,
                "bus {name:<12} worst-case load {:.1} %  measured {:.1} %  window max {:.1} %  \
                 backlog max {} us",
                worst * 100.0,
                measured * 100.0,
                self.load_max.get(i).unwrap_or(&0.0) * 100.0,
                self.backlog_max.get(i).unwrap_or(&0)
            )?;
        }
        writeln!(
            f,
            "lcm_rx            datagrams {} commands {} undecodable {} not_lcm {} fragments {} \
             overflow {} publish_errors {}",
            self.lcm_rx.datagrams,
            self.lcm_commands,
            self.lcm_bad,
            self.lcm_rx.bad_magic + self.lcm_rx.truncated + self.lcm_rx.bad_channel,
            self.lcm_rx.fragments,
            self.lcm_rx.overflow,
            self.publish_errors
        )?;
        writeln!(
            f,
            "command_to_feedback_us p50 {} p99 {} max {} (n {}; SYNCs on command {})",
            self.cmd_rtt.pct(0.5),
            self.cmd_rtt.pct(0.99),
            self.cmd_rtt.max,
            self.cmd_rtt.n,
            self.synced_on_command
        )?;
        writeln!(
            f,
            "safety_counts     watchdog_zero_torque_cycles {} safety_stops {} feedback_losses {}",
            self.core.watchdog_cycles, self.core.safety_stops, self.core.feedback_losses
        )?;
        let c = &self.core;
        writeln!(
            f,
            "arming            arm_timeouts {} arms_refused {}",
            c.arm_timeouts, c.arms_refused
        )?;
        writeln!(
            f,
            "commands          accepted={} clamped={} refused: wrong_session={} stale_seq={} \
             wrong_length={} non_finite={}",
            c.commands_accepted,
            c.clamped,
            c.wrong_session,
            c.stale_seq,
            c.wrong_length,
            c.non_finite
        )?;
        if let Some((lines, lost, bytes)) = self.candump {
            writeln!(
                f,
                "candump           lines={lines} lost={lost} bytes={bytes}"
            )?;
        }
        Ok(())
    }
}

/// Everything the cycle thread works on besides the core and the sockets.
struct Cycle {
    stats: Stats,
    /// Frames of one flush, per bus (capacity [`can_linux::BATCH`], never grown).
    tx: Vec<Vec<Frame>>,
    js: hil::JointStatus,
    bs: hil::BridgeStatus,
    cmd: hil::JointCommand,
    op: hil::OperatorCommand,
    overruns: u64,
    /// Seq and receive time of the newest accepted command.
    last_cmd: Option<(i64, Instant)>,
    /// The command the last SYNC carried, until its feedback is published.
    in_flight: Option<(i64, Instant)>,
}

impl Cycle {
    /// Reads the buses set in `ready` (one `recvmmsg` each) and runs due timeouts.
    fn service(
        &mut self,
        bridge: &mut Bridge,
        buses: &mut [CanLinux],
        io: &mut CycleIo,
        ready: u64,
        now: Instant,
    ) {
        for (i, b) in buses.iter_mut().enumerate() {
            if ready & (1 << i) == 0 {
                continue;
            }
            loop {
                match b.try_recv() {
                    Ok(Some(f)) => {
                        if let Some(d) = &mut io.dump {
                            d.record(now.as_micros(), i, &f);
                        }
                        bridge.handle_frame(now, i, &f);
                    }
                    Ok(None) => break,
                    Err(BusError::BusOff) => {
                        bridge.handle_bus_fault(now, i);
                        break;
                    }
                    Err(_) => break,
                }
            }
        }
        if bridge.poll_timeout().is_some_and(|t| t <= now) {
            bridge.handle_timeout(now);
        }
    }

    /// Sends what the core queued: one `sendmmsg` per bus (in queue order: RPDOs, then SYNC).
    fn flush(
        &mut self,
        bridge: &mut Bridge,
        buses: &mut [CanLinux],
        io: &mut CycleIo,
        now: Instant,
    ) {
        // A bus fault found while sending queues quick stops on the other buses: send those too.
        for _round in 0..4 {
            let mut any = false;
            while let Some((b, f)) = bridge.poll_transmit() {
                if self.tx[b].len() == self.tx[b].capacity() {
                    self.send_bus(bridge, buses, io, b, now);
                }
                self.tx[b].push(f);
                any = true;
            }
            if !any {
                return;
            }
            for b in 0..buses.len() {
                self.send_bus(bridge, buses, io, b, now);
            }
        }
    }

    fn send_bus(
        &mut self,
        bridge: &mut Bridge,
        buses: &mut [CanLinux],
        io: &mut CycleIo,
        b: usize,
        now: Instant,
    ) {
        if self.tx[b].is_empty() {
            return;
        }
        let sent = match buses[b].send_batch(&self.tx[b]) {
            Ok(n) => n,
            Err(BusError::BusOff) => {
                bridge.handle_bus_fault(now, b);
                0
            }
            // Counted by the adapter too (tx_would_block / tx_errors).
            Err(_) => 0,
        };
        if let Some(d) = &mut io.dump {
            for f in &self.tx[b][..sent] {
                d.record(now.as_micros(), b, f);
            }
        }
        // Not resent (the next cycle has its own RPDOs and SYNC); the core takes back their
        // bus time, so the measured load counts only frames that went out.
        for f in &self.tx[b][sent..] {
            bridge.handle_unsent(b, f);
        }
        self.tx[b].clear();
    }

    /// Publishes a finished joint status and a due bridge status, forwards the core's events.
    /// Returns whether the joint status of the SYNC sent at `sync_at` went out.
    fn publish(
        &mut self,
        bridge: &mut Bridge,
        io: &mut CycleIo,
        now: Instant,
        sync_at: Instant,
    ) -> bool {
        let mut done = false;
        if let Some(s) = bridge.poll_joint_status() {
            self.stats.statuses += 1;
            let fresh = s.fresh.iter().all(|&f| f);
            if s.session_id != 0 {
                self.stats.statuses_armed += 1;
                self.stats.fresh_armed += fresh as u64;
            }
            if fresh {
                self.stats.fresh += 1;
                self.stats.rtt.add(s.at.micros_since(s.sync_at));
                if let Some((seq, at)) = self.in_flight
                    && s.command_seq == seq
                {
                    self.stats.cmd_rtt.add(now.micros_since(at));
                    self.in_flight = None;
                }
            }
            done = s.sync_at == sync_at;
            edge::joint_status(s, &mut self.js);
            if io
                .publisher
                .publish(channels::HIL_JOINT_STATUS, &self.js)
                .is_err()
            {
                self.publish_failed(io, channels::HIL_JOINT_STATUS);
            }
        }
        if let Some(r) = bridge.poll_bridge_status(now) {
            self.stats.reports += 1;
            for (i, b) in r.buses.iter().enumerate() {
                self.stats.load_sum[i] += b.measured_load;
                self.stats.load_max[i] = self.stats.load_max[i].max(b.measured_load);
                self.stats.backlog_max[i] = self.stats.backlog_max[i].max(b.max_backlog_us);
            }
            if self.stats.loads.is_empty() {
                // Once, at the first report (names are needed only for the exit table).
                self.stats.loads = r
                    .buses
                    .iter()
                    .map(|b| (b.name.clone(), b.worst_case_load, 0.0))
                    .collect();
            }
            edge::bridge_status(r, self.overruns as i64, &mut self.bs);
            if io
                .publisher
                .publish(channels::HIL_BRIDGE_STATUS, &self.bs)
                .is_err()
            {
                self.publish_failed(io, channels::HIL_BRIDGE_STATUS);
            }
        }
        while let Some(e) = bridge.poll_event() {
            let _ = io.log.try_send(Log::Core(e));
        }
        done
    }

    fn publish_failed(&mut self, io: &mut CycleIo, channel: &'static str) {
        self.stats.publish_errors += 1;
        if self.stats.publish_errors == 1 {
            let _ = io.log.try_send(Log::PublishFailed(channel));
        }
    }

    /// Hands every LCM datagram that came in to the core (commands and operator requests, in
    /// arrival order); `accept` false drops them (shutting down).
    /// Returns the number of joint commands the core accepted.
    fn receive_lcm(
        &mut self,
        bridge: &mut Bridge,
        io: &mut CycleIo,
        now: Instant,
        accept: bool,
    ) -> u32 {
        let Cycle {
            stats,
            cmd,
            op,
            last_cmd,
            ..
        } = self;
        let mut accepted = 0;
        let log = &io.log;
        let r = io.rx.recv_all(|channel, payload| {
            if !accept {
                return;
            }
            if channel == channels::HIL_JOINT_COMMAND {
                stats.lcm_commands += 1;
                match cmd.decode_into(payload) {
                    Ok(()) => {
                        if bridge.handle_command(now, &edge::command(cmd)).is_ok() {
                            accepted += 1;
                            *last_cmd = Some((cmd.seq, now));
                        }
                    }
                    Err(error) => {
                        stats.lcm_bad += 1;
                        let _ = log.try_send(Log::BadMessage {
                            channel: channels::HIL_JOINT_COMMAND,
                            error,
                        });
                    }
                }
            } else if channel == channels::HIL_OPERATOR {
                match op.decode_into(payload) {
                    Ok(()) => match edge::operator(op) {
                        Some(o) => {
                            if let Err(e) = bridge.handle_operator(now, o) {
                                let _ = log.try_send(Log::OperatorRefused(o, e));
                            }
                        }
                        None => {
                            let _ = log.try_send(Log::UnknownOperator(op.command));
                        }
                    },
                    Err(error) => {
                        stats.lcm_bad += 1;
                        let _ = log.try_send(Log::BadMessage {
                            channel: channels::HIL_OPERATOR,
                            error,
                        });
                    }
                }
            }
        });
        if r.is_err() {
            self.stats.lcm_bad += 1;
        }
        self.stats.lcm_rx = io.rx.counters();
        accepted
    }
}

/// From when to when the next SYNC may go [ns]: the `--sync-on-command` window, or the
/// grid's due time (both ends the same).
fn sync_window(pacer: &SyncPacer, on_command: bool) -> (u64, u64) {
    if on_command {
        pacer.command_window()
    } else {
        (pacer.due(), pacer.due())
    }
}

fn cycle_thread(
    mut bridge: Bridge,
    mut buses: Vec<CanLinux>,
    mut io: CycleIo,
    opts: CycleOpts,
) -> anyhow::Result<Stats> {
    if opts.rt_priority > 0 {
        match clock::set_realtime(opts.rt_priority) {
            Ok(()) => info!(
                priority = opts.rt_priority,
                "cycle thread SCHED_FIFO, memory locked"
            ),
            Err(e) => warn!("SCHED_FIFO/mlockall not permitted ({e}); running best effort"),
        }
    }
    let nb = buses.len();
    let period_ns = bridge.config().cycle_us as u64 * 1000;
    let worst_load = bridge
        .worst_case_loads()
        .map(|(_, l)| l)
        .fold(0.0, f64::max);
    let margin_ns = 50_000u64.min(period_ns / 4);
    let can_fds: Vec<RawFd> = buses.iter().map(|b| b.raw_fd()).collect();
    let mut can_poll = Poller::from_fds(&can_fds);
    let mut all_fds = can_fds.clone();
    all_fds.push(io.rx.as_raw_fd());
    let mut all_poll = Poller::from_fds(&all_fds);
    let mut udp_poll = Poller::from_fds(&[io.rx.as_raw_fd()]);
    let can_mask = (1u64 << nb) - 1;
    let udp_bit = 1u64 << nb;
    let n = bridge.num_joints();
    let mut c = Cycle {
        stats: Stats {
            cycles: 0,
            missed: 0,
            jitter: Hist::new(),
            rtt: Hist::new(),
            statuses: 0,
            fresh: 0,
            statuses_armed: 0,
            fresh_armed: 0,
            cycles_armed: 0,
            missed_armed: 0,
            reports: 0,
            load_sum: vec![0.0; nb],
            load_max: vec![0.0; nb],
            backlog_max: vec![0; nb],
            loads: Vec::with_capacity(nb),
            lcm_rx: RxCounters::default(),
            lcm_commands: 0,
            lcm_bad: 0,
            publish_errors: 0,
            candump: None,
            core: Default::default(),
            cmd_rtt: Hist::new(),
            synced_on_command: 0,
            sync_min_spacing_us: 0,
            sync_held: 0,
        },
        tx: (0..nb)
            .map(|_| Vec::with_capacity(can_linux::BATCH))
            .collect(),
        js: hil::JointStatus {
            num_joints: n as i32,
            q_motor: vec![0.0; n],
            qd_motor: vec![0.0; n],
            tau_measured: vec![0.0; n],
            tau_commanded: vec![0.0; n],
            drive_state: vec![0; n],
            fault_code: vec![0; n],
            ..Default::default()
        },
        bs: hil::BridgeStatus::default(),
        cmd: hil::JointCommand {
            tau_motor: Vec::with_capacity(MAX_JOINTS),
            ..Default::default()
        },
        op: hil::OperatorCommand {
            source: String::with_capacity(64),
            ..Default::default()
        },
        overruns: 0,
        last_cmd: None,
        in_flight: None,
    };
    let t0 = clock::now_ns();
    let start = Instant::from_micros(t0 / 1000);
    bridge.start(start);
    c.flush(&mut bridge, &mut buses, &mut io, start);
    let mut pacer = SyncPacer::new(
        t0 + period_ns,
        period_ns,
        worst_load,
        bridge.config().busload_ceiling,
    );
    c.stats.sync_min_spacing_us = pacer.min_spacing_ns() / 1000;
    let mut stopping: Option<u32> = None;
    let mut armed_once = false;
    let mut last_session = 0i64;
    // Instant of the last SYNC sent (its status ends the serving phase of the cycle).
    let mut sync_at = Instant::ZERO;
    let mut status_done = false;
    let mut t = t0;
    loop {
        let on_command_mode = |b: &Bridge, stopping: Option<u32>| {
            opts.sync_on_command && b.session_id() != 0 && stopping.is_none()
        };
        // The next SYNC no sooner than the pacer allows: on the grid, or in the window.
        let (open, _) = sync_window(&pacer, on_command_mode(&bridge, stopping));
        // Serve the CAN sockets until this cycle's joint status is out, or until just before
        // the next SYNC may go (boot, SDO configuration, a drive that does not answer).
        let mut wakes = 0;
        while !status_done && t + margin_ns < open && wakes < 32 {
            let ready = can_poll.wait((open - margin_ns - t) / 1000).unwrap_or(0);
            if ready == 0 {
                break;
            }
            wakes += 1;
            t = clock::now_ns();
            let now = Instant::from_micros(t / 1000);
            c.service(&mut bridge, &mut buses, &mut io, ready, now);
            c.flush(&mut bridge, &mut buses, &mut io, now);
            status_done = c.publish(&mut bridge, &mut io, now, sync_at);
        }
        // A command already taken in this period (`--sync-on-command`): SYNC at once.
        let mut on_command = false;
        // Again: serving may have ended the session (a trip).
        let command_mode = on_command_mode(&bridge, stopping);
        let (open, close) = sync_window(&pacer, command_mode);
        if command_mode {
            // Wait for this period's command from the window's open to its close; each
            // datagram costs a ppoll, a clock read and a recvmmsg.
            clock::sleep_until_ns(open);
            t = clock::now_ns();
            while t < close {
                let ready = udp_poll.wait((close - t) / 1000).unwrap_or(0);
                t = clock::now_ns();
                if ready == 0 {
                    break;
                }
                let now = Instant::from_micros(t / 1000);
                if c.receive_lcm(&mut bridge, &mut io, now, true) > 0 {
                    on_command = true;
                    break;
                }
            }
        } else {
            clock::sleep_until_ns(open);
            t = clock::now_ns();
        }
        let now = Instant::from_micros(t / 1000);
        // SYNC jitter: lateness against the deadline; a SYNC on command is off its deadline
        // by as much before or after, and the grid then follows the controller from it.
        c.stats.synced_on_command += on_command as u64;
        let timing = pacer.on_sync(t, on_command);
        c.stats.jitter.add(timing.off_ns / 1000);
        // Lost slots are skipped, not caught up in a burst of SYNCs.
        c.stats.missed += timing.missed;
        if bridge.session_id() != 0 {
            c.stats.missed_armed += timing.missed;
            c.stats.cycles_armed += 1;
        }
        c.overruns += timing.missed;
        c.stats.sync_held = pacer.held();
        // What came in while asleep: late TPDOs of the cycle that ends now, heartbeats,
        // commands. One ppoll says which sockets to read.
        let ready = all_poll.wait(0).unwrap_or(u64::MAX);
        c.service(&mut bridge, &mut buses, &mut io, ready & can_mask, now);
        c.publish(&mut bridge, &mut io, now, sync_at);
        let elapsed_us = (t - t0) / 1000;
        if stopping.is_none()
            && (STOP.load(Ordering::SeqCst) || opts.duration_us.is_some_and(|d| elapsed_us >= d))
        {
            info!("stopping: disarming (zero torque, disable voltage)");
            let _ = bridge.handle_operator(now, Operator::Disarm);
            stopping = Some(opts.shutdown_cycles);
        }
        match stopping {
            Some(0) => break,
            Some(ref mut k) => *k -= 1,
            None => {}
        }
        if ready & udp_bit != 0 {
            c.receive_lcm(&mut bridge, &mut io, now, stopping.is_none());
        }
        if stopping.is_none() && opts.auto_arm && !armed_once && bridge.all_operational() {
            match bridge.handle_operator(now, Operator::Arm) {
                Ok(s) => {
                    armed_once = true;
                    let _ = io.log.try_send(Log::AutoArmed(s));
                }
                Err(e) => {
                    let _ = io.log.try_send(Log::OperatorRefused(Operator::Arm, e));
                }
            }
        }
        if bridge.session_id() != last_session {
            last_session = bridge.session_id();
            let _ = io.log.try_send(Log::Session(last_session));
        }
        bridge.cycle(now);
        sync_at = now;
        // The newest accepted command rides on this SYNC (once: a command is measured once).
        if let Some(cmd) = c.last_cmd.take() {
            c.in_flight = Some(cmd);
        }
        c.stats.cycles += 1;
        c.flush(&mut bridge, &mut buses, &mut io, now);
        // A status the cycle closed with missing TPDOs (fresh = false) goes out now.
        c.publish(&mut bridge, &mut io, now, sync_at);
        status_done = false;
    }
    // Let the last RPDOs out and report where the drives ended.
    let now = clock::now();
    c.service(&mut bridge, &mut buses, &mut io, can_mask, now);
    while let Some(e) = bridge.poll_event() {
        let _ = io.log.try_send(Log::Core(e));
    }
    let states: Vec<_> = (0..bridge.num_joints())
        .map(|j| bridge.drive_state(j))
        .collect();
    info!(?states, "drive states at exit");
    let reports = c.stats.reports.max(1) as f64;
    for (l, sum) in c.stats.loads.iter_mut().zip(&c.stats.load_sum) {
        l.2 = sum / reports;
    }
    if let Some(d) = io.dump.take() {
        c.stats.candump = Some(d.finish()?);
    }
    c.stats.core = bridge.counters();
    Ok(c.stats)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn candump_chunks_rotate_and_every_line_reaches_the_file() {
        let dir = std::env::temp_dir().join(format!("hil-bridge-candump-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("can.log");
        let mut d = CanDump::create(&path, vec!["vcan0".into(), "vcan1".into()]).unwrap();
        let f = Frame::new(0x181, &[1, 2, 3, 4, 5, 6, 7, 8]).unwrap();
        // ~3 chunks' worth of lines, written faster than... any writer: some rotation happens.
        let n = 3 * CHUNK / 45;
        for k in 0..n {
            d.record(k as u64, k % 2, &f);
            if k % 1000 == 0 {
                // Give the writer thread a chance, as the 1 ms cycle does.
                std::thread::sleep(Duration::from_millis(1));
            }
        }
        let (lines, lost, bytes) = d.finish().unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        assert_eq!(lines + lost, n as u64);
        assert_eq!(text.lines().count() as u64, lines);
        assert_eq!(text.len() as u64, bytes);
        assert!(lines > 0);
        assert!(text.starts_with("(0000000000.000000) vcan0 181#0102030405060708\n"));
        assert!(text.contains(") vcan1 181#"));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn candump_create_names_the_file() {
        let e = CanDump::create(Path::new("/nonexistent-dir/x.log"), vec![])
            .err()
            .expect("cannot create");
        assert!(format!("{e:#}").contains("/nonexistent-dir/x.log"), "{e:#}");
    }
}
