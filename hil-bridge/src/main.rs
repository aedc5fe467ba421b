//! `hil-bridge`: LCM joint commands -> CiA 402 drives on SocketCAN -> LCM joint status, 1 kHz.
//!
//! Two threads. The cycle thread owns the [`Bridge`] core and the CAN sockets: it sleeps to
//! absolute CLOCK_MONOTONIC deadlines (`clock_nanosleep(TIMER_ABSTIME)`), runs one cycle
//! (RPDOs + SYNC on every bus), then serves the sockets with `ppoll` until shortly before
//! the next deadline, handing finished joint statuses over a bounded channel. It tries
//! SCHED_FIFO + mlockall and logs when that is not permitted. The main thread owns the LCM
//! handle (liblcm is used from one thread only): it decodes commands and operator requests
//! into fixed-size messages for the cycle thread and publishes what comes back. Nothing in
//! the cycle thread allocates after start-up (messages are `Copy`, buffers preallocated).
//!
//! SIGINT/SIGTERM: the cycle thread disarms (zero torque, "disable voltage"), keeps cycling
//! for `--shutdown-cycles` so the drives receive it, then both threads exit. At exit a table
//! of cycle statistics is printed (missed cycles, SYNC jitter, SYNC-to-feedback round trip,
//! fresh-feedback fraction, bus loads).

use anyhow::{Context, bail};
use can_linux::{CanLinux, Poller, clock};
use canopen::Instant;
use canopen::bus::{BusError, CanBus};
use canopen::master::MasterEvent;
use clap::Parser;
use crossbeam_channel::{Receiver, Sender, TrySendError, bounded};
use hil_bridge::bridge::{BridgeStatus, DriveSummary, JointStatus};
use hil_bridge::{Bridge, Command, Config, Event, Mode, Operator, edge};
use lcmtypes::channels;
use lcmtypes::hil;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tracing::{error, info, warn};

/// Largest joint count the fixed-size thread messages carry.
const MAX_JOINTS: usize = 16;

#[derive(Parser, Debug)]
#[command(about = "LCM <-> SocketCAN bridge to CiA 402 drives at 1 kHz")]
struct Args {
    /// Bridge configuration (TOML), see hil-bridge/bridge.toml.
    config: PathBuf,
    /// liblcm URL.
    #[arg(long, default_value = lcm::DEFAULT_URL)]
    lcm_url: String,
    /// SCHED_FIFO priority of the cycle thread (0: do not try).
    #[arg(long, default_value_t = 80)]
    rt_priority: i32,
    /// Stop after this many seconds (default: until SIGINT/SIGTERM).
    #[arg(long)]
    duration_s: Option<f64>,
    /// Send ARM by itself once every drive is operational (tests and benches only).
    #[arg(long)]
    auto_arm: bool,
    /// Cycles run after a stop request so the drives receive zero torque and disable.
    #[arg(long, default_value_t = 20)]
    shutdown_cycles: u32,
    /// Only validate the configuration and print the worst-case bus loads.
    #[arg(long)]
    check: bool,
}

static STOP: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    STOP.store(true, Ordering::SeqCst);
}

/// A joint command as the cycle thread receives it (fixed size, no heap).
#[derive(Clone, Copy)]
struct CmdMsg {
    seq: i64,
    session_id: i64,
    mode: Mode,
    n: usize,
    tau: [f64; MAX_JOINTS],
}

/// A joint status as the main thread receives it.
#[derive(Clone, Copy, Default)]
struct StatusMsg {
    at: u64,
    seq: i64,
    command_seq: i64,
    session_id: i64,
    n: usize,
    q: [f64; MAX_JOINTS],
    qd: [f64; MAX_JOINTS],
    tau_meas: [f64; MAX_JOINTS],
    tau_cmd: [f64; MAX_JOINTS],
    state: [DriveSummary; MAX_JOINTS],
    fault: [u16; MAX_JOINTS],
}

impl StatusMsg {
    fn from(s: &JointStatus) -> Self {
        let n = s.q_motor.len().min(MAX_JOINTS);
        let mut m = StatusMsg {
            at: s.at.as_micros(),
            seq: s.seq,
            command_seq: s.command_seq,
            session_id: s.session_id,
            n,
            ..Default::default()
        };
        m.q[..n].copy_from_slice(&s.q_motor[..n]);
        m.qd[..n].copy_from_slice(&s.qd_motor[..n]);
        m.tau_meas[..n].copy_from_slice(&s.tau_measured[..n]);
        m.tau_cmd[..n].copy_from_slice(&s.tau_commanded[..n]);
        m.state[..n].copy_from_slice(&s.drive_state[..n]);
        m.fault[..n].copy_from_slice(&s.fault_code[..n]);
        m
    }

    fn to_core(self, out: &mut JointStatus) {
        let n = self.n;
        out.at = Instant::from_micros(self.at);
        out.seq = self.seq;
        out.command_seq = self.command_seq;
        out.session_id = self.session_id;
        out.q_motor.clear();
        out.q_motor.extend_from_slice(&self.q[..n]);
        out.qd_motor.clear();
        out.qd_motor.extend_from_slice(&self.qd[..n]);
        out.tau_measured.clear();
        out.tau_measured.extend_from_slice(&self.tau_meas[..n]);
        out.tau_commanded.clear();
        out.tau_commanded.extend_from_slice(&self.tau_cmd[..n]);
        out.drive_state.clear();
        out.drive_state.extend_from_slice(&self.state[..n]);
        out.fault_code.clear();
        out.fault_code.extend_from_slice(&self.fault[..n]);
    }
}

/// Copies a bridge status field by field (derived `clone_from` would reallocate the names).
fn copy_report(src: &BridgeStatus, dst: &mut BridgeStatus) {
    dst.at = src.at;
    dst.seq = src.seq;
    dst.session_id = src.session_id;
    dst.latched = src.latched;
    dst.counters = src.counters;
    dst.drives.copy_from_slice(&src.drives);
    for (d, s) in dst.buses.iter_mut().zip(&src.buses) {
        d.worst_case_load = s.worst_case_load;
        d.measured_load = s.measured_load;
        d.rx_frames = s.rx_frames;
        d.tx_frames = s.tx_frames;
        d.error_frames = s.error_frames;
        d.tx_dropped = s.tx_dropped;
        d.faulted = s.faulted;
    }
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

/// What the cycle thread shares with the main thread.
struct Shared {
    report: Mutex<(bool, BridgeStatus)>,
    overruns: AtomicU64,
    done: AtomicBool,
    /// eventfd the cycle thread writes after queuing a status, to wake the main thread.
    wake: i32,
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
    let mut lcm = lcm::Lcm::open(&args.lcm_url).with_context(|| format!("LCM {}", args.lcm_url))?;

    // SAFETY: the handler only stores to an atomic.
    unsafe {
        libc::signal(libc::SIGINT, on_signal as *const () as libc::sighandler_t);
        libc::signal(libc::SIGTERM, on_signal as *const () as libc::sighandler_t);
    }

    let (cmd_tx, cmd_rx) = bounded::<CmdMsg>(64);
    let (op_tx, op_rx) = bounded::<Operator>(16);
    let (status_tx, status_rx) = bounded::<StatusMsg>(256);
    let (event_tx, event_rx) = bounded::<Event>(1024);
    let n_joints = cfg.joints.len();
    lcm.subscribe_into(
        channels::HIL_JOINT_COMMAND,
        hil::JointCommand {
            num_joints: n_joints as i32,
            tau_motor: vec![0.0; n_joints],
            ..Default::default()
        },
        move |_, m: &hil::JointCommand| {
            let c = edge::command(m);
            let n = c.tau_motor.len().min(MAX_JOINTS);
            let mut msg = CmdMsg {
                seq: c.seq,
                session_id: c.session_id,
                mode: c.mode,
                // Longer than MAX_JOINTS: keep the true length so the core refuses it.
                n: c.tau_motor.len(),
                tau: [0.0; MAX_JOINTS],
            };
            msg.tau[..n].copy_from_slice(&c.tau_motor[..n]);
            if let Err(TrySendError::Full(_)) = cmd_tx.try_send(msg) {
                warn!("command queue full; command dropped");
            }
        },
    )?;
    lcm.subscribe(
        channels::HIL_OPERATOR,
        move |_, m: hil::OperatorCommand| match edge::operator(&m) {
            Some(op) => {
                info!(?op, source = m.source, "operator command");
                let _ = op_tx.try_send(op);
            }
            None => warn!(code = m.command, "unknown operator command ignored"),
        },
    )?;

    // SAFETY: plain syscall; the fd is closed at exit.
    let wake = unsafe { libc::eventfd(0, libc::EFD_NONBLOCK) };
    if wake < 0 {
        bail!("eventfd: {}", std::io::Error::last_os_error());
    }
    let mut report0 = BridgeStatus::default();
    {
        // Shape the shared report like the core's (same drive and bus counts, names).
        let mut probe = Bridge::new(cfg.clone(), 1)?;
        probe.start(Instant::ZERO);
        if let Some(r) = probe.poll_bridge_status(Instant::from_micros(u64::MAX / 2)) {
            report0 = r.clone();
        }
    }
    let shared = Arc::new(Shared {
        report: Mutex::new((false, report0.clone())),
        overruns: AtomicU64::new(0),
        done: AtomicBool::new(false),
        wake,
    });
    let sh = Arc::clone(&shared);
    let rt = args.rt_priority;
    let duration_us = args.duration_s.map(|s| (s * 1e6) as u64);
    let auto_arm = args.auto_arm;
    let shutdown_cycles = args.shutdown_cycles;
    let cycle = std::thread::Builder::new()
        .name("cycle".into())
        .spawn(move || {
            let r = cycle_thread(
                bridge,
                buses,
                CycleIo {
                    cmd_rx,
                    op_rx,
                    status_tx,
                    event_tx,
                    shared: Arc::clone(&sh),
                    spare: report0,
                },
                CycleOpts {
                    rt_priority: rt,
                    duration_us,
                    auto_arm,
                    shutdown_cycles,
                },
            );
            sh.done.store(true, Ordering::SeqCst);
            r
        })?;

    // The LCM thread is on the 1 kHz path too (commands in, statuses out): below the cycle
    // thread, above best-effort work, so a busy machine cannot starve it.
    if args.rt_priority > 1 {
        if let Err(e) = clock::set_realtime(args.rt_priority - 1) {
            warn!("LCM thread: SCHED_FIFO not permitted ({e})");
        }
    }
    let mut out = hil::JointStatus::default();
    let mut core = JointStatus::default();
    let mut poller = Poller::from_fds(&[lcm.fileno(), wake]);
    while !shared.done.load(Ordering::SeqCst) {
        poller.wait(2_000).ok();
        let mut buf = [0u8; 8];
        // SAFETY: reads at most 8 bytes into buf; non-blocking.
        unsafe { libc::read(wake, buf.as_mut_ptr().cast(), 8) };
        while lcm.handle_timeout(Duration::ZERO).unwrap_or(false) {}
        while let Ok(m) = status_rx.try_recv() {
            m.to_core(&mut core);
            edge::joint_status(&core, &mut out);
            if let Err(e) = lcm.publish(channels::HIL_JOINT_STATUS, &out) {
                warn!("publish joint status: {e}");
            }
        }
        let report = {
            let mut g = shared.report.lock().unwrap_or_else(|p| p.into_inner());
            if g.0 {
                g.0 = false;
                Some(edge::bridge_status(
                    &g.1,
                    shared.overruns.load(Ordering::Relaxed) as i64,
                ))
            } else {
                None
            }
        };
        if let Some(r) = report
            && let Err(e) = lcm.publish(channels::HIL_BRIDGE_STATUS, &r)
        {
            warn!("publish bridge status: {e}");
        }
        while let Ok(e) = event_rx.try_recv() {
            log_event(&e);
        }
    }
    while let Ok(e) = event_rx.try_recv() {
        log_event(&e);
    }
    let stats = cycle
        .join()
        .map_err(|_| anyhow::anyhow!("cycle thread panicked"))??;
    // SAFETY: our eventfd.
    unsafe { libc::close(wake) };
    println!("{stats}");
    Ok(())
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
        Event::Drive {
            bus,
            event: event @ MasterEvent::ConfigFailed { .. },
        } => error!(bus, ?event, "drive configuration failed"),
        Event::Drive { bus, event } => info!(bus, ?event, "drive"),
        other => info!(?other, "bridge"),
    }
}

struct CycleIo {
    cmd_rx: Receiver<CmdMsg>,
    op_rx: Receiver<Operator>,
    status_tx: Sender<StatusMsg>,
    event_tx: Sender<Event>,
    shared: Arc<Shared>,
    spare: BridgeStatus,
}

struct CycleOpts {
    rt_priority: i32,
    duration_us: Option<u64>,
    auto_arm: bool,
    shutdown_cycles: u32,
}

/// Reads the buses whose bit is set in `ready` (the poller's mask), runs due timeouts, sends.
fn service(bridge: &mut Bridge, buses: &mut [CanLinux], ready: u64, now: Instant) {
    for (i, b) in buses.iter_mut().enumerate() {
        if ready & (1 << i) == 0 {
            continue;
        }
        loop {
            match b.try_recv() {
                Ok(Some(f)) => bridge.handle_frame(now, i, &f),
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
    flush(bridge, buses, now);
}

fn flush(bridge: &mut Bridge, buses: &mut [CanLinux], now: Instant) {
    while let Some((b, f)) = bridge.poll_transmit() {
        match buses[b].send(&f) {
            Ok(()) => {}
            Err(BusError::BusOff) => bridge.handle_bus_fault(now, b),
            // Counted by the adapter (tx_would_block / tx_errors); the next cycle resends.
            Err(_) => {}
        }
    }
}

/// Wakes the LCM thread (eventfd counter +1; non-blocking).
fn wake(fd: i32) {
    let one: u64 = 1;
    // SAFETY: writes 8 bytes from a valid u64 to our eventfd.
    unsafe { libc::write(fd, (&one as *const u64).cast(), 8) };
}

/// Cycle statistics printed at exit.
struct Stats {
    cycles: u64,
    missed: u64,
    jitter: Hist,
    rtt: Hist,
    statuses: u64,
    fresh: u64,
    reports: u64,
    /// Sum of each bus's measured load over the status windows.
    load_sum: Vec<f64>,
    /// (bus, worst case, mean measured).
    loads: Vec<(String, f64, f64)>,
}

impl std::fmt::Display for Stats {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(f, "hil-bridge stats")?;
        writeln!(f, "cycles            {}", self.cycles)?;
        writeln!(
            f,
            "missed_cycles     {} ({:.3} %)",
            self.missed,
            100.0 * self.missed as f64 / self.cycles.max(1) as f64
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
        for (name, worst, measured) in &self.loads {
            writeln!(
                f,
                "bus {name:<12} worst-case load {:.1} %  measured {:.1} %",
                worst * 100.0,
                measured * 100.0
            )?;
        }
        Ok(())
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
    let period_ns = bridge.config().cycle_us as u64 * 1000;
    let margin_ns = 50_000u64.min(period_ns / 4);
    let fds: Vec<i32> = buses.iter().map(|b| b.raw_fd()).collect();
    let mut poller = Poller::from_fds(&fds);
    let mut stats = Stats {
        cycles: 0,
        missed: 0,
        jitter: Hist::new(),
        rtt: Hist::new(),
        statuses: 0,
        fresh: 0,
        reports: 0,
        load_sum: vec![0.0; bridge.num_buses()],
        loads: Vec::new(),
    };
    let t0 = clock::now_ns();
    bridge.start(clock::now());
    flush(&mut bridge, &mut buses, clock::now());
    let mut deadline = t0 + period_ns;
    let mut stopping: Option<u32> = None;
    let mut armed_once = false;
    let mut last_session = 0i64;
    loop {
        // Serve the sockets until just before the deadline (every bus once after the cycle).
        let mut ready = u64::MAX;
        loop {
            let now = clock::now();
            service(&mut bridge, &mut buses, ready, now);
            if let Some(s) = bridge.poll_joint_status() {
                let m = StatusMsg::from(s);
                stats.statuses += 1;
                if s.fresh.iter().all(|&f| f) {
                    stats.fresh += 1;
                    stats.rtt.add(s.at.micros_since(s.sync_at));
                }
                if io.status_tx.try_send(m).is_ok() {
                    wake(io.shared.wake);
                }
            }
            if let Some(r) = bridge.poll_bridge_status(now) {
                copy_report(r, &mut io.spare);
                stats.reports += 1;
                for (sum, b) in stats.load_sum.iter_mut().zip(&io.spare.buses) {
                    *sum += b.measured_load;
                }
                if let Ok(mut g) = io.shared.report.try_lock() {
                    copy_report(&io.spare, &mut g.1);
                    g.0 = true;
                }
            }
            while let Some(e) = bridge.poll_event() {
                let _ = io.event_tx.try_send(e);
            }
            let t = now.as_micros() * 1000;
            if t + margin_ns >= deadline {
                break;
            }
            ready = poller
                .wait((deadline - margin_ns - t) / 1000)
                .unwrap_or(u64::MAX);
        }
        clock::sleep_until_ns(deadline);
        // TPDOs that came in during the last margin still belong to the cycle that ends now.
        service(&mut bridge, &mut buses, u64::MAX, clock::now());
        if let Some(s) = bridge.poll_joint_status() {
            stats.statuses += 1;
            if s.fresh.iter().all(|&f| f) {
                stats.fresh += 1;
                stats.rtt.add(s.at.micros_since(s.sync_at));
            }
            if io.status_tx.try_send(StatusMsg::from(s)).is_ok() {
                wake(io.shared.wake);
            }
        }
        let t = clock::now_ns();
        let late = t.saturating_sub(deadline);
        stats.jitter.add(late / 1000);
        if late >= period_ns {
            // Skip the lost slots instead of bursting SYNCs to catch up.
            let lost = late / period_ns;
            stats.missed += lost;
            io.shared.overruns.fetch_add(lost, Ordering::Relaxed);
            deadline += lost * period_ns;
        }
        deadline += period_ns;
        let now = Instant::from_micros(t / 1000);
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
            None => {
                while let Ok(op) = io.op_rx.try_recv() {
                    if let Err(e) = bridge.handle_operator(now, op) {
                        warn!(?op, "operator command refused: {e}");
                    }
                }
                if opts.auto_arm && !armed_once && bridge.all_operational() {
                    match bridge.handle_operator(now, Operator::Arm) {
                        Ok(s) => {
                            armed_once = true;
                            info!(session = s, "auto-armed");
                        }
                        Err(e) => warn!("auto-arm refused: {e}"),
                    }
                }
                while let Ok(c) = io.cmd_rx.try_recv() {
                    let n = c.n.min(MAX_JOINTS);
                    // Longer than any configuration: an empty slice is refused as wrong length.
                    let tau: &[f64] = if c.n > MAX_JOINTS { &[] } else { &c.tau[..n] };
                    let _ = bridge.handle_command(
                        now,
                        &Command {
                            seq: c.seq,
                            session_id: c.session_id,
                            mode: c.mode,
                            tau_motor: tau,
                        },
                    );
                }
            }
        }
        if bridge.session_id() != last_session {
            last_session = bridge.session_id();
            info!(session = last_session, "session");
        }
        bridge.cycle(now);
        stats.cycles += 1;
        flush(&mut bridge, &mut buses, now);
    }
    // Let the last RPDOs out and report where the drives ended.
    service(&mut bridge, &mut buses, u64::MAX, clock::now());
    while let Some(e) = bridge.poll_event() {
        let _ = io.event_tx.try_send(e);
    }
    let states: Vec<_> = (0..bridge.num_joints())
        .map(|j| bridge.drive_state(j))
        .collect();
    info!(?states, "drive states at exit");
    let reports = stats.reports.max(1) as f64;
    stats.loads = io
        .spare
        .buses
        .iter()
        .zip(&stats.load_sum)
        .map(|(b, sum)| (b.name.clone(), b.worst_case_load, sum / reports))
        .collect();
    Ok(stats)
}
