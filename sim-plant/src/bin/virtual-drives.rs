//! `virtual-drives`: one CiA 402 servo drive ([`canopen::drive::VirtualDrive`]) per joint of a
//! sim-plant scenario, served on SocketCAN, with the plant physics stepped in real time at
//! 1 kHz (CLOCK_MONOTONIC).
//!
//! The plant steps on its own 1 ms grid; the torque a drive applies at a SYNC is held over the
//! following steps. A step is taken in the wake-up of the first SYNC after its slot began,
//! after the TPDOs went out, so a cycle costs one wake-up (ppoll, one clock read, one
//! recvmmsg and one sendmmsg per bus); a timer takes the step only when no SYNC comes.
//!
//! Wiring: joint `i` is node `i + 1`; joints are split evenly over the interfaces (default
//! `vcan0` for up to three joints, `vcan0,vcan1` above: nodes 1-3 and 4-6 for six joints).
//! Each drive's 0x6076 rated torque is the joint's motor torque limit, so 1000 per mille is the
//! plant's saturation. The process waits on all sockets with `ppoll` and hands every frame to
//! the drives at once, so a SYNC is answered within microseconds; the drives apply their
//! latched RPDOs at SYNC and the torque they apply is held by the plant over the following
//! 1 ms steps (zero-order hold). The plant's quantized encoder angle, filtered
//! velocity and saturated torque are the drives' 0x6064/0x606C/0x6077.
//!
//! Fault injection (`--inject`, repeatable) at a SYNC count of the node's bus or at a time:
//! `sync:<n>:<node>:<action>` or `ms:<t>:<node>:<action>`, action one of `drop-tx=<frames>`,
//! `drop-rx=<frames>`, `delay-tx=<us>` (0 ends it), `silent`, `talk`, `fault=<code>`,
//! `corrupt=<frames>` (bits flipped), `truncate=<frames>` (last byte dropped),
//! `mute-heartbeat` (the heartbeat stops, PDOs go on), `drop-tpdo=<n>` (TPDOs only).
//!
//! The same injections arrive over LCM with `--inject-lcm-url URL`: a `hil.drive_inject` on
//! `HIL_DRIVE_INJECT` (the spec's fields typed: `when`, `at`, `node`, `action`, `param`;
//! `AT_MS` with `at` 0 acts at once). A spec and a message are checked by the same code. That
//! handle subscribes, so it belongs on a URL of its own.
//!
//! LCM out (`--lcm`, on by default; `--lcm false` for CAN only): after each physics step the
//! camera measurements that are due and the target truth go out on `HIL_CAMERA` and
//! `HIL_TARGET_TRUTH` of `--lcm-url` (default `lcm::DEFAULT_URL`), converted as in the sim
//! topology, on a handle that never subscribes (one `sendto` per message).
//!
//! `--trace FILE` records, per drive and SYNC, what the plant got and what the drive sent back
//! (written at exit; the buffer is allocated up front, nothing allocates in the loop).
//! `--exit-after-sync-silence-ms` ends the process when the master stops sending SYNC.

use std::f64::consts::TAU;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::PathBuf;

use anyhow::{Context, bail};
use can_linux::{BATCH, CanLinux, Poller, clock};
use canopen::bus::CanBus;
use canopen::cia301::{NodeId, SYNC_ID};
use canopen::drive::{Corruption, DriveConfig, PlantFeedback, VirtualDrive};
use canopen::{Frame, Instant};
use clap::Parser;
use sim_plant::plant::Plant;
use sim_plant::scenario::Scenario;
use sim_plant::sim::Simulation;

#[path = "../drives_lcm.rs"]
mod drives_lcm;
use drives_lcm::{CellPublisher, InjectListener};
use lcmtypes::hil::DriveInject;

#[derive(Parser, Debug)]
#[command(about = "CiA 402 virtual servo drives on SocketCAN, driven by the sim-plant physics")]
struct Args {
    /// Scenario TOML (see sim-plant/scenarios/).
    scenario: PathBuf,
    /// CAN interfaces, comma separated (default: vcan0, or vcan0,vcan1 above three joints).
    #[arg(long, value_delimiter = ',')]
    ifaces: Vec<String>,
    /// CAN FD PDOs (interfaces need mtu 72), with bit-rate switch.
    #[arg(long)]
    fd: bool,
    /// Stop after this many seconds (default: run until killed).
    #[arg(long)]
    duration_s: Option<f64>,
    /// Fault injection, repeatable: `sync:<n>:<node>:<action>` or `ms:<t>:<node>:<action>`.
    #[arg(long)]
    inject: Vec<String>,
    /// Write a per-SYNC trace (node, sync, target, applied, plant torque, position) at exit.
    #[arg(long)]
    trace: Option<PathBuf>,
    /// SYNC loss after this many communication cycle periods (0x1006) without SYNC.
    #[arg(long, default_value_t = 3)]
    sync_loss_cycles: u32,
    /// Exit once SYNC has been seen and then stayed away this long, ms (for test masters).
    #[arg(long)]
    exit_after_sync_silence_ms: Option<u64>,
    /// Run under SCHED_FIFO at this priority (inside the test guest).
    #[arg(long)]
    rt_priority: Option<i32>,
    /// Publish the camera (HIL_CAMERA) and the target truth (HIL_TARGET_TRUTH) over LCM, as
    /// the sim topology's plant does, so a controller closes the loop over the hil topology.
    /// On by default; `--lcm false` turns it off.
    #[arg(long, default_value_t = true, num_args = 0..=1, default_missing_value = "true",
          action = clap::ArgAction::Set)]
    lcm: bool,
    /// LCM URL the camera and truth are published on (a publish-only handle).
    #[arg(long, default_value = lcm::DEFAULT_URL)]
    lcm_url: String,
    /// Publish the target truth every N-th physics step only (default 1: every step, as the
    /// sim topology). Each message costs every subscribing LCM process about 5 syscalls.
    #[arg(long, default_value_t = 1)]
    truth_every: u32,
    /// Take fault injections (hil.drive_inject messages on HIL_DRIVE_INJECT) from this LCM
    /// URL. Off by default; use a URL of its own (another
    /// port), since a subscribing handle receives every message sent to its group.
    #[arg(long)]
    inject_lcm_url: Option<String>,
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum When {
    Sync(u64),
    Ms(u64),
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Action {
    DropTx(u32),
    DropRx(u32),
    DelayTx(u64),
    Silent(bool),
    MuteHeartbeat,
    DropTpdo(u32),
    Fault(u16),
    Corrupt(u32, Corruption),
}

#[derive(Clone, Copy, Debug, PartialEq)]
struct Injection {
    when: When,
    node: u8,
    action: Action,
    done: bool,
}

fn parse_int(s: &str, what: &str, spec: &str) -> anyhow::Result<u64> {
    let r = match s.strip_prefix("0x") {
        Some(h) => u64::from_str_radix(h, 16),
        None => s.parse(),
    };
    r.with_context(|| format!("--inject {spec:?}: {what} {s:?} is not a number"))
}

/// `--inject` action names, the `hil.drive_inject` action each stands for, and whether it
/// takes `=<n>` (the message's `param`).
const ACTIONS: [(&str, i8, bool); 10] = [
    ("drop-tx", DriveInject::DROP_TX, true),
    ("drop-rx", DriveInject::DROP_RX, true),
    ("delay-tx", DriveInject::DELAY_TX, true),
    ("silent", DriveInject::SILENT, false),
    ("talk", DriveInject::TALK, false),
    ("fault", DriveInject::FAULT, true),
    ("corrupt", DriveInject::CORRUPT, true),
    ("truncate", DriveInject::TRUNCATE, true),
    ("mute-heartbeat", DriveInject::MUTE_HEARTBEAT, false),
    ("drop-tpdo", DriveInject::DROP_TPDO, true),
];

/// An `--inject` spec as the `hil.drive_inject` it stands for (the one checked form of both).
fn parse_spec(spec: &str) -> anyhow::Result<DriveInject> {
    let parts: Vec<&str> = spec.split(':').collect();
    let [kind, at, node, action] = parts[..] else {
        bail!("--inject {spec:?}: want sync:<n>:<node>:<action> or ms:<t>:<node>:<action>");
    };
    let when = match kind {
        "sync" => DriveInject::AT_SYNC,
        "ms" => DriveInject::AT_MS,
        k => bail!("--inject {spec:?}: {k:?} is neither `sync` nor `ms`"),
    };
    let at = parse_int(at, "time", spec)?;
    let node = parse_int(node, "node", spec)?;
    let Ok(node) = i8::try_from(node) else {
        bail!("--inject {spec:?}: node {node} not in 1..=127");
    };
    let (name, arg) = action.split_once('=').unwrap_or((action, ""));
    let Some(&(_, action, with_param)) = ACTIONS.iter().find(|a| a.0 == name) else {
        let names: Vec<&str> = ACTIONS.iter().map(|a| a.0).collect();
        bail!(
            "--inject {spec:?}: unknown action {name:?} ({})",
            names.join(", ")
        );
    };
    let param = if with_param {
        parse_int(arg, name, spec)?
    } else {
        0
    };
    let big = |v: u64| i64::try_from(v).unwrap_or(i64::MAX);
    Ok(DriveInject {
        when,
        at: big(at),
        node,
        action,
        param: big(param),
        ..Default::default()
    })
}

fn parse_injection(spec: &str) -> anyhow::Result<Injection> {
    injection(&parse_spec(spec)?).map_err(|e| anyhow::anyhow!("--inject {spec:?}: {e}"))
}

/// Checks a `hil.drive_inject` (from LCM or from a spec) and turns it into an injection; the
/// error names the field.
fn injection(m: &DriveInject) -> Result<Injection, String> {
    let at = u64::try_from(m.at).map_err(|_| format!("at {} is negative", m.at))?;
    let when = match m.when {
        DriveInject::AT_SYNC => When::Sync(at),
        DriveInject::AT_MS => When::Ms(at),
        w => return Err(format!("when {w} is neither AT_SYNC nor AT_MS")),
    };
    if !(1..=127).contains(&m.node) {
        return Err(format!("node {} not in 1..=127", m.node));
    }
    let frames =
        || u32::try_from(m.param).map_err(|_| format!("param {} is not a frame count", m.param));
    let action = match m.action {
        DriveInject::DROP_TX => Action::DropTx(frames()?),
        DriveInject::DROP_RX => Action::DropRx(frames()?),
        DriveInject::DELAY_TX => Action::DelayTx(
            u64::try_from(m.param).map_err(|_| format!("param {} us is negative", m.param))?,
        ),
        DriveInject::SILENT => Action::Silent(true),
        DriveInject::TALK => Action::Silent(false),
        DriveInject::FAULT => Action::Fault(
            u16::try_from(m.param)
                .map_err(|_| format!("param (fault code) {:#x} exceeds 16 bits", m.param))?,
        ),
        DriveInject::CORRUPT => Action::Corrupt(frames()?, Corruption::FlipBits),
        DriveInject::TRUNCATE => Action::Corrupt(frames()?, Corruption::Truncate),
        DriveInject::MUTE_HEARTBEAT => Action::MuteHeartbeat,
        DriveInject::DROP_TPDO => Action::DropTpdo(frames()?),
        a => return Err(format!("action {a} is not one of DROP_TX..DROP_TPDO")),
    };
    Ok(Injection {
        when,
        node: m.node as u8,
        action,
        done: false,
    })
}

/// One row of the trace: the state of one drive right after it handled a SYNC.
#[derive(Clone, Copy, Debug, Default)]
struct TraceRow {
    node: u8,
    /// SYNCs seen on this drive's bus so far, this one included (1 = the first).
    sync: u64,
    t_us: u64,
    /// 0x6071 as latched from the RPDO, per mille.
    target: i16,
    /// Torque the power stage applies from this SYNC on, per mille (clamped by 0x6072).
    applied: i16,
    /// The same in Nm: what the plant gets in its next steps.
    tau_nm: f64,
    /// Encoder position sampled into the TPDO, counts.
    position: i32,
    statusword: u16,
}

/// Physics step, µs.
const STEP_US: u64 = 1000;
/// Steps taken back to back after a stall before the grid restarts.
const MAX_CATCH_UP: u32 = 5;
/// Injections LCM may add over a run.
const MAX_LCM_INJECTIONS: usize = 256;

struct Joint {
    drive: VirtualDrive,
    bus: usize,
    counts_per_rad: f64,
    rated_nm: f64,
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let injections = args
        .inject
        .iter()
        .map(|s| parse_injection(s))
        .collect::<anyhow::Result<Vec<_>>>()?;
    run(args, injections)
}

fn load_sim(path: &std::path::Path) -> anyhow::Result<Simulation> {
    let s = Scenario::load(path)?;
    Simulation::from_scenario(&s)
        .with_context(|| format!("building the cell of {}", path.display()))
}

fn run(args: Args, mut injections: Vec<Injection>) -> anyhow::Result<()> {
    let mut sim = load_sim(&args.scenario)?;
    let n = sim.plant().nv();
    if n == 0 || n > 127 {
        bail!("{}: {n} joints, want 1..=127", args.scenario.display());
    }
    let ifaces = if args.ifaces.is_empty() {
        if n <= 3 {
            vec!["vcan0".to_string()]
        } else {
            vec!["vcan0".to_string(), "vcan1".to_string()]
        }
    } else {
        args.ifaces.clone()
    };
    if ifaces.len() > n {
        bail!("--ifaces: {} interfaces for {n} joints", ifaces.len());
    }
    let per_bus = n.div_ceil(ifaces.len());
    let mut buses = ifaces
        .iter()
        .map(|i| CanLinux::open(i, args.fd))
        .collect::<Result<Vec<_>, _>>()?;
    let mut joints = Vec::with_capacity(n);
    for (i, j) in sim.plant().model().joints().iter().enumerate() {
        let node = NodeId::new(i as u8 + 1).map_err(|e| anyhow::anyhow!("node {}: {e}", i + 1))?;
        let rated_mnm = (j.drive.torque_limit * 1000.0).round();
        if !(rated_mnm >= 1.0 && rated_mnm <= u32::MAX as f64) {
            bail!(
                "joint {i} ({}): torque_limit {} Nm cannot be a rated torque",
                j.name,
                j.drive.torque_limit
            );
        }
        let mut cfg = DriveConfig::new(node, rated_mnm as u32);
        cfg.fd = args.fd.then_some(true);
        cfg.sync_loss_cycles = args.sync_loss_cycles;
        let drive = VirtualDrive::new(cfg).with_context(|| format!("joint {i} ({})", j.name))?;
        let cpr = j.drive.encoder_counts_per_rev.unwrap_or(1 << 20) as f64;
        joints.push(Joint {
            drive,
            bus: i / per_bus,
            counts_per_rad: cpr / TAU,
            rated_nm: rated_mnm / 1000.0,
        });
    }
    for inj in &injections {
        if inj.node as usize > n {
            bail!("--inject: node {} does not exist ({n} joints)", inj.node);
        }
    }
    if let Some(p) = args.rt_priority {
        // A refused SCHED_FIFO stops the run (the timing tests need it); a memory-lock
        // shortfall is reported and the run goes on.
        let rt = clock::make_realtime(p);
        eprintln!("virtual-drives: {rt}");
        if let Err(e) = rt.fifo {
            bail!("SCHED_FIFO priority {p}: {e}");
        }
    }
    let steps = args
        .duration_s
        .map(|s| (s * 1e3).round().max(0.0) as u64)
        .unwrap_or(u64::MAX);
    let mut trace: Vec<TraceRow> = Vec::new();
    if args.trace.is_some() {
        let cap = (steps.min(120_000) as usize + 1000) * n;
        // Written once here so that recording takes no page faults in the loop.
        trace.resize(cap, TraceRow::default());
        trace.clear();
    }
    let mut lcm_out = if args.lcm {
        Some(lcm::Lcm::open(&args.lcm_url).with_context(|| format!("--lcm-url {}", args.lcm_url))?)
    } else {
        None
    };
    let mut publisher = CellPublisher::new(args.truth_every);
    let mut listener = match &args.inject_lcm_url {
        Some(url) => {
            Some(InjectListener::open(url).with_context(|| format!("--inject-lcm-url {url}"))?)
        }
        None => None,
    };
    // LCM injections join the configured ones; room is reserved so none reallocates the list.
    injections.reserve(MAX_LCM_INJECTIONS);
    let mut fds: Vec<std::os::fd::RawFd> = buses.iter().map(|b| b.raw_fd()).collect();
    if let Some(l) = &listener {
        fds.push(l.fileno());
    }
    let lcm_bit = 1u64 << buses.len();
    let mut poller = Poller::from_fds(&fds);
    eprintln!(
        "virtual-drives: {n} joints on {} ({} per bus){}",
        ifaces.join(","),
        per_bus,
        if args.fd { ", CAN FD" } else { "" }
    );

    let t0 = clock::now();
    for j in &mut joints {
        feed(j, sim.plant());
        j.drive.power_on(t0);
    }
    let mut stats = LoopStats::default();
    let mut syncs = vec![0u64; buses.len()];
    let mut tau = vec![0.0; n];
    let mut next_step = t0.add_micros(STEP_US);
    let mut steps_done = 0u64;
    let mut last_sync: Option<Instant> = None;
    // One clock read per wake-up: under UML every syscall is a ptrace round trip.
    let mut now = clock::now();
    let mut mask = 0u64;
    let mut yielded = false;
    loop {
        for (b, bus) in buses.iter_mut().enumerate() {
            if mask & (1 << b) == 0 {
                continue;
            }
            while let Some(f) = bus.try_recv().unwrap_or(None) {
                let is_sync = f.is_data() && f.id() == SYNC_ID;
                if is_sync {
                    syncs[b] += 1;
                    last_sync = Some(now);
                    apply_injections(&mut injections, &mut joints, now, t0, &syncs);
                }
                for (i, j) in joints.iter_mut().enumerate() {
                    if j.bus != b {
                        continue;
                    }
                    j.drive.handle_frame(now, &f);
                    if is_sync && trace.len() < trace.capacity() && args.trace.is_some() {
                        trace.push(row(i, j, syncs[b], now.micros_since(t0)));
                    }
                }
            }
        }
        // Before a drive timer fires (SYNC loss, heartbeat, stop ramp: a few per second), yield
        // once and read the sockets again: after a stall of the guest the master may be
        // runnable with its SYNC not yet sent, and under SCHED_FIFO of equal priority the
        // yield lets it run, so a SYNC that is only late is not taken for a lost one. A master
        // that really stopped is still detected, a yield later.
        let overdue = joints.iter().filter_map(|j| j.drive.poll_timeout()).min();
        if !yielded && overdue.is_some_and(|t| t <= now) {
            yielded = true;
            stats.yields += 1;
            std::thread::yield_now();
            mask = poller.wait(0)?;
            now = clock::now();
            continue;
        }
        yielded = false;
        for j in &mut joints {
            if j.drive.poll_timeout().is_some_and(|t| t <= now) {
                j.drive.handle_timeout(now);
            }
            while j.drive.poll_event().is_some() {
                stats.events += 1;
            }
        }
        // The answers go out first; the physics runs in the same wake-up, after them. At the
        // master's own priority (the bench's), the yield lets it take every bus's answers in
        // one wake-up before the physics: woken by the first bus's answers at a higher
        // priority, it would preempt the second bus's send.
        if flush(&mut joints, &mut buses, &mut stats) > 0 {
            std::thread::yield_now();
        }
        if mask & lcm_bit != 0
            && let Some(l) = &mut listener
        {
            take_lcm_injections(l, &mut injections, n, &mut stats)?;
        }
        if now >= next_step {
            let late = now.micros_since(next_step);
            stats.max_late_us = stats.max_late_us.max(late);
            if late > STEP_US {
                stats.late_steps += 1;
            }
            apply_injections(&mut injections, &mut joints, now, t0, &syncs);
            // Every step whose 1 ms slot has begun; after a stall of more than a few steps
            // the grid restarts rather than rush to catch up.
            let mut k = 0;
            while now >= next_step && steps_done < steps && k < MAX_CATCH_UP {
                if k > 0 {
                    // Catching up after a stall: a master at this priority runs between steps.
                    std::thread::yield_now();
                }
                // The brakes hold the arm while no power stage is on (boot, before ARM, after
                // a stop); once one is, the unpowered drives apply zero torque.
                if joints.iter().any(|j| j.drive.state().is_powered()) {
                    for (t, j) in tau.iter_mut().zip(&joints) {
                        *t = j.drive.applied_torque_nm();
                    }
                    sim.step_with_torque(&tau)?;
                } else {
                    sim.step_braked();
                }
                for j in &mut joints {
                    feed(j, sim.plant());
                }
                // This step's slot on the host clock (the bridge stamps joint status with it).
                publisher.set_host_clock(next_step.add_micros(STEP_US).as_micros(), &sim);
                if let Some(l) = &mut lcm_out
                    && let Err(e) = publisher.publish(&mut sim, l)
                {
                    // UDP send errors (no route, a full buffer) cost a message, not the run.
                    stats.lcm_errors += 1;
                    if stats.lcm_errors == 1 {
                        eprintln!("virtual-drives: LCM publish: {e}");
                    }
                }
                next_step = next_step.add_micros(STEP_US);
                steps_done += 1;
                k += 1;
            }
            if now >= next_step {
                stats.restarts += 1;
                next_step = now.add_micros(STEP_US);
            }
        }
        if steps_done >= steps {
            break;
        }
        if let (Some(ms), Some(t)) = (args.exit_after_sync_silence_ms, last_sync)
            && now.micros_since(t) >= ms * 1000
        {
            break;
        }
        // While SYNCs come every cycle, a SYNC's wake-up takes the step (one wake-up per
        // cycle); the timer only fires when a SYNC is a whole period late or absent.
        let syncing = last_sync.is_some_and(|t| now.micros_since(t) < 2 * STEP_US);
        let mut deadline = if syncing {
            next_step.add_micros(STEP_US)
        } else {
            next_step
        };
        for j in &joints {
            if let Some(t) = j.drive.poll_timeout() {
                deadline = deadline.min(t);
            }
        }
        mask = poller.wait(deadline.micros_since(now))?;
        now = clock::now();
    }
    flush(&mut joints, &mut buses, &mut stats);
    let mut msg = format!(
        "virtual-drives: done after {:.3} s of plant time; syncs {:?}; steps late >1 ms {}, \
         max lateness {} us, grid restarts {}, yields {}; drive events {}; tx dropped {}; LCM published \
         {:?} (camera, truth), errors {}, injections {} taken {} refused",
        sim.plant().time(),
        syncs,
        stats.late_steps,
        stats.max_late_us,
        stats.restarts,
        stats.yields,
        stats.events,
        stats.tx_dropped,
        publisher.published,
        stats.lcm_errors,
        stats.lcm_injections,
        stats.lcm_injections_refused as usize + listener.as_ref().map_or(0, |l| l.dropped()),
    );
    for (b, bus) in buses.iter().enumerate() {
        msg.push_str(&format!("; {} {:?}", ifaces[b], bus.stats()));
    }
    eprintln!("{msg}");
    if let Some(path) = &args.trace {
        write_trace(path, &trace).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

#[derive(Default)]
struct LoopStats {
    late_steps: u64,
    /// Stalls after which the physics grid restarted instead of catching up.
    restarts: u64,
    /// Expired drive timers that made the loop yield to the master before handling them.
    yields: u64,
    lcm_errors: u64,
    /// Injections taken from LCM, and those refused (bad spec, node, or list full).
    lcm_injections: u64,
    lcm_injections_refused: u64,
    max_late_us: u64,
    events: u64,
    tx_dropped: u64,
}

fn row(i: usize, j: &Joint, sync: u64, t_us: u64) -> TraceRow {
    let od = j.drive.od();
    let target = od
        .slot(canopen::cia402::obj::TARGET_TORQUE, 0)
        .map_or(0, |s| od.get(s)) as i16;
    let position = od
        .slot(canopen::cia402::obj::POSITION_ACTUAL, 0)
        .map_or(0, |s| od.get(s)) as i32;
    TraceRow {
        node: i as u8 + 1,
        sync,
        t_us,
        target,
        applied: j.drive.applied_torque_permille(),
        tau_nm: j.drive.applied_torque_nm(),
        position,
        statusword: j.drive.statusword(),
    }
}

/// Plant outputs into the drive's feedback, sampled at its next SYNC.
fn feed(j: &mut Joint, plant: &Plant) {
    let i = j.drive.node_id().get() as usize - 1;
    let out = plant.outputs();
    let counts = (out.q_motor[i] * j.counts_per_rad).round();
    // Encoders wrap like a 32-bit counter.
    let position_counts = (counts as i64) as i32;
    let velocity = (out.qd_motor[i] * j.counts_per_rad).round();
    let velocity_counts_per_s = velocity.clamp(i32::MIN as f64, i32::MAX as f64) as i32;
    let tq = (out.tau_measured[i] / j.rated_nm * 1000.0).round();
    j.drive.set_feedback(PlantFeedback {
        position_counts,
        velocity_counts_per_s,
        torque_actual_permille: Some(tq.clamp(i16::MIN as f64, i16::MAX as f64) as i16),
    });
}

/// Sends what the drives queued, one `sendmmsg` per bus.
/// Sends every drive's pending frames, one batch per bus; returns how many were given to the
/// buses.
fn flush(joints: &mut [Joint], buses: &mut [CanLinux], stats: &mut LoopStats) -> usize {
    let mut total = 0;
    for (b, bus) in buses.iter_mut().enumerate() {
        let mut batch = [Frame::error(0, &[]); BATCH];
        let mut k = 0;
        for j in joints.iter_mut().filter(|j| j.bus == b) {
            while let Some(f) = j.drive.poll_transmit() {
                if k == BATCH {
                    stats.tx_dropped += (k - bus.send_batch(&batch).unwrap_or(0)) as u64;
                    k = 0;
                }
                batch[k] = f;
                k += 1;
            }
        }
        if k > 0 {
            stats.tx_dropped += (k - bus.send_batch(&batch[..k]).unwrap_or(0)) as u64;
        }
        total += k;
    }
    total
}

/// Takes the injections LCM delivered; a bad one is reported and skipped, never fatal.
fn take_lcm_injections(
    l: &mut InjectListener,
    injections: &mut Vec<Injection>,
    n: usize,
    stats: &mut LoopStats,
) -> anyhow::Result<()> {
    while let Some(m) = l.poll().context("LCM injection listener")? {
        let refused = match injection(&m) {
            Ok(i) if i.node as usize > n => Some(format!("node {} does not exist", i.node)),
            Ok(_) if injections.len() == injections.capacity() => Some("list full".into()),
            Ok(i) => {
                injections.push(i);
                None
            }
            Err(e) => Some(e),
        };
        match refused {
            None => stats.lcm_injections += 1,
            Some(why) => {
                stats.lcm_injections_refused += 1;
                eprintln!(
                    "virtual-drives: LCM injection seq {} {m:?} refused: {why}",
                    m.seq
                );
            }
        }
    }
    Ok(())
}

fn apply_injections(
    injections: &mut [Injection],
    joints: &mut [Joint],
    now: Instant,
    t0: Instant,
    syncs: &[u64],
) {
    for inj in injections.iter_mut().filter(|i| !i.done) {
        let j = &mut joints[inj.node as usize - 1];
        let due = match inj.when {
            When::Sync(s) => syncs[j.bus] >= s,
            When::Ms(t) => now.micros_since(t0) >= t * 1000,
        };
        if !due {
            continue;
        }
        inj.done = true;
        let d = &mut j.drive;
        match inj.action {
            Action::DropTx(k) => d.inject_drop_tx(k),
            Action::DropRx(k) => d.inject_drop_rx(k),
            Action::DelayTx(us) => d.inject_delay_tx(us),
            Action::Silent(s) => d.set_silent(s),
            Action::MuteHeartbeat => d.set_heartbeat_muted(true),
            Action::DropTpdo(k) => d.inject_drop_tpdo(k),
            Action::Fault(code) => d.raise_fault(now, code),
            Action::Corrupt(k, how) => d.inject_corrupt_tx(k, how),
        }
    }
}

fn write_trace(path: &std::path::Path, rows: &[TraceRow]) -> std::io::Result<()> {
    let mut w = BufWriter::new(File::create(path)?);
    writeln!(
        w,
        "# node sync t_us target_permille applied_permille tau_nm position_counts statusword"
    )?;
    for r in rows {
        writeln!(
            w,
            "{} {} {} {} {} {:.6} {} {}",
            r.node, r.sync, r.t_us, r.target, r.applied, r.tau_nm, r.position, r.statusword
        )?;
    }
    w.flush()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn injection_specs() {
        let i = parse_injection("sync:300:2:fault=0x2310").unwrap();
        assert_eq!(i.when, When::Sync(300));
        assert_eq!((i.node, i.action), (2, Action::Fault(0x2310)));
        let i = parse_injection("ms:1500:6:truncate=1").unwrap();
        assert_eq!(i.when, When::Ms(1500));
        assert_eq!(i.action, Action::Corrupt(1, Corruption::Truncate));
        assert_eq!(
            parse_injection("sync:1:1:silent").unwrap().action,
            Action::Silent(true)
        );
        assert_eq!(
            parse_injection("ms:3000:2:mute-heartbeat").unwrap().action,
            Action::MuteHeartbeat
        );
        assert_eq!(
            parse_injection("ms:3000:2:drop-tpdo=4294967295")
                .unwrap()
                .action,
            Action::DropTpdo(u32::MAX)
        );
        for bad in [
            "sync:1:1",
            "at:1:1:silent",
            "sync:x:1:silent",
            "sync:1:0:silent",
            "sync:1:1:explode",
            "sync:1:1:fault=0x12345",
            "sync:1:1:drop-tx=",
        ] {
            let e = parse_injection(bad).unwrap_err().to_string();
            assert!(e.contains(bad), "{bad}: {e}");
        }
    }

    #[test]
    fn a_spec_is_the_message_with_the_same_fields() {
        let m = parse_spec("sync:300:2:fault=0x2310").unwrap();
        assert_eq!(
            (m.when, m.at, m.node, m.action, m.param),
            (DriveInject::AT_SYNC, 300, 2, DriveInject::FAULT, 0x2310)
        );
        let m = parse_spec("ms:0:1:talk").unwrap();
        assert_eq!(
            (m.when, m.at, m.node, m.action, m.param),
            (DriveInject::AT_MS, 0, 1, DriveInject::TALK, 0)
        );
        // Every action name maps to its own code, and back to the same injection.
        for (name, code, with_param) in ACTIONS {
            let spec = format!("ms:5:3:{name}{}", if with_param { "=7" } else { "" });
            let m = parse_spec(&spec).unwrap();
            assert_eq!(m.action, code, "{spec}");
            assert_eq!(injection(&m).unwrap(), parse_injection(&spec).unwrap());
        }
    }

    #[test]
    fn a_bad_message_is_refused_naming_the_field() {
        let ok = DriveInject {
            when: DriveInject::AT_SYNC,
            at: 10,
            node: 1,
            action: DriveInject::DROP_TX,
            param: 3,
            ..Default::default()
        };
        assert_eq!(
            injection(&ok).unwrap(),
            Injection {
                when: When::Sync(10),
                node: 1,
                action: Action::DropTx(3),
                done: false
            }
        );
        type Edit = fn(&mut DriveInject);
        let cases: [(Edit, &str); 7] = [
            (|m| m.when = 0, "when 0"),
            (|m| m.at = -1, "at -1"),
            (|m| m.node = 0, "node 0"),
            (|m| m.node = -5, "node -5"),
            (|m| m.action = 11, "action 11"),
            (|m| m.param = -1, "param -1"),
            (
                |m| {
                    m.action = DriveInject::FAULT;
                    m.param = 0x1_0000
                },
                "0x10000 exceeds 16 bits",
            ),
        ];
        for (edit, want) in cases {
            let mut m = ok.clone();
            edit(&mut m);
            let e = injection(&m).unwrap_err();
            assert!(e.contains(want), "{m:?}: {e}");
        }
    }
}
