//! Guest-side CiA 402 test master for the issue-5 vcan tests (`tests/tests/vcan_drives.rs`).
//!
//! Starts `virtual-drives` as a child process, drives it with one `canopen::DriveMaster` per
//! bus over `can-linux` at 1 kHz (absolute deadlines, SYNC every 1 ms), and prints what it saw
//! as `key=value` lines; the host test asserts on them. It fails (exit 1) only when it cannot
//! run a program to its end (socket, child process, a wait that timed out), never on a
//! protocol finding, so the test shows every measured number.
//!
//! Programs: `functional` (SDO, arming, torque scaling/sign/clamp, position feedback against
//! the drives' trace, quick stop), `faults` (drive fault and EMCY, fault reset, corrupted,
//! dropped and delayed frames, SYNC loss, heartbeat loss) and `timing` (a long run counting
//! cycles in which every drive answered its SYNC within the cycle).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitCode, Stdio};

use can_linux::{BATCH, CanLinux, Poller, clock};
use canopen::bus::CanBus;
use canopen::cia301::{Address, CobKind, Expedited, NodeId, SYNC_ID, SdoResponse, classify};
use canopen::cia402::State;
use canopen::master::{DriveMaster, DriveSetup, MasterConfig, MasterEvent};
use canopen::sdo::{SdoClient, SdoOutcome};
use canopen::{Frame, Instant};
use clap::{Parser, ValueEnum};
use lcmtypes::channels;
use lcmtypes::hil::DriveInject;

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum Program {
    Functional,
    Faults,
    Timing,
}

#[derive(Parser, Debug)]
#[command(about = "CiA 402 test master for virtual-drives over vcan")]
struct Args {
    #[arg(value_enum)]
    program: Program,
    /// The virtual-drives binary.
    #[arg(long)]
    drives_bin: PathBuf,
    /// Scenario for virtual-drives.
    #[arg(long)]
    scenario: PathBuf,
    /// Number of joints of the scenario (nodes 1..=n).
    #[arg(long)]
    joints: usize,
    /// Interfaces, comma separated, as virtual-drives splits the joints.
    #[arg(long, value_delimiter = ',', default_value = "vcan0")]
    ifaces: Vec<String>,
    /// Seconds of cyclic operation in the timing program.
    #[arg(long, default_value_t = 10.0)]
    seconds: f64,
    /// Directory for the drives' trace.
    #[arg(long, default_value = "/tmp")]
    work_dir: PathBuf,
    /// SCHED_FIFO priority of this process and of the drives.
    #[arg(long)]
    rt_priority: Option<i32>,
    /// CAN FD PDOs with bit-rate switch (TPDO1 then carries velocity actual); the interfaces
    /// need mtu 72, and the drives are started with `--fd`.
    #[arg(long)]
    fd: bool,
}

type Res<T> = Result<T, String>;

/// One received feedback, matched to the number of the SYNC it answers.
#[derive(Clone, Copy, Debug, Default)]
struct Fb {
    node: u8,
    sync: u64,
    position: i32,
}

struct Bus {
    can: CanLinux,
    master: DriveMaster,
    /// A second SDO client per drive, for requests the master does not make.
    sdo: Vec<SdoClient>,
    nodes: Vec<u8>,
    syncs_sent: u64,
    /// The `now` given to the master's last `cycle` (its feedback carries it as `sync_at`).
    cycle_at: Option<Instant>,
    /// For the last SYNC: which drives answered (bit per drive index).
    answered: u64,
}

struct Rig {
    buses: Vec<Bus>,
    poller: Poller,
    cycling: bool,
    next_cycle: Instant,
    /// Non-feedback events with bus index and time.
    events: Vec<(Instant, usize, MasterEvent)>,
    sdo_results: Vec<(u8, SdoOutcome)>,
    record_feedback: bool,
    feedback: Vec<Fb>,
    /// SYNC -> TPDO latencies, µs.
    latency_us: Vec<u32>,
    /// Cycles checked for completeness and those in which every drive answered in time.
    cycles_checked: u64,
    cycles_complete: u64,
    /// Wake-up lateness of the cycle, µs (SYNC jitter).
    cycle_late_us: Vec<u32>,
    check_cycles: bool,
    /// SYNC slots skipped after a stall (the grid keeps its phase instead of sending a burst
    /// of SYNCs that no drive could answer in time).
    skipped_slots: u64,
    /// Checked cycles that were incomplete: (cycle number, lateness of its closing wake, µs).
    incomplete: Vec<(u64, u32)>,
    /// Cycles closed only after yielding the CPU once to a drive that had not run yet.
    yielded_cycles: u64,
    /// [`MasterConfig::sync_counter`] for the masters [`Rig::set_rated`] builds.
    sync_counter: Option<u8>,
    /// [`MasterConfig::fd`] of every master.
    fd: Option<bool>,
    /// Recorded feedback that carried velocity actual (CAN FD), and how much of it was
    /// non-zero.
    velocity_feedback: (u64, u64),
    /// Nodes heard on the heartbeat COB (boot-up included), bit `n` for node `n`.
    heard: u128,
}

/// An empty Vec whose `cap` elements have been written once, so that pushing in the 1 kHz loop
/// takes no page faults (each is a ptrace round trip or worse under UML).
fn touched<T: Copy + Default>(cap: usize) -> Vec<T> {
    let mut v = vec![T::default(); cap];
    for x in v.iter_mut() {
        // A volatile write: `vec![0; n]` alone maps zero pages lazily.
        // SAFETY: `x` is a valid, aligned, initialized element.
        unsafe { std::ptr::write_volatile(x, T::default()) };
    }
    v.clear();
    v
}

fn node(n: u8) -> NodeId {
    NodeId::new(n).unwrap_or_else(|_| unreachable!("nodes are 1..=127"))
}

impl Rig {
    fn new(args: &Args) -> Res<Self> {
        let (ifaces, joints) = (&args.ifaces, args.joints);
        let fd = args.fd.then_some(true);
        let per_bus = joints.div_ceil(ifaces.len());
        let mut buses = Vec::new();
        for (b, iface) in ifaces.iter().enumerate() {
            let nodes: Vec<u8> = (b * per_bus..((b + 1) * per_bus).min(joints))
                .map(|i| i as u8 + 1)
                .collect();
            let setups = nodes
                .iter()
                .map(|&n| DriveSetup {
                    node: node(n),
                    // Placeholder until read from 0x6076 (see `read_rated`).
                    rated_torque_mnm: 1,
                    max_torque_permille: 1000,
                    counts_per_rev: 1 << 20,
                })
                .collect();
            let mut cfg = MasterConfig::new(setups);
            cfg.fd = fd;
            let master = DriveMaster::new(cfg).map_err(|e| e.to_string())?;
            buses.push(Bus {
                can: CanLinux::open(iface, args.fd).map_err(|e| e.to_string())?,
                master,
                sdo: nodes
                    .iter()
                    .map(|&n| SdoClient::new(node(n), 50_000))
                    .collect(),
                nodes,
                syncs_sent: 0,
                cycle_at: None,
                answered: 0,
            });
        }
        let refs: Vec<&CanLinux> = buses.iter().map(|b| &b.can).collect();
        let poller = Poller::new(&refs);
        Ok(Rig {
            buses,
            poller,
            cycling: false,
            next_cycle: clock::now(),
            events: Vec::with_capacity(10_000),
            sdo_results: Vec::new(),
            record_feedback: false,
            feedback: touched(200_000),
            latency_us: touched(200_000),
            cycles_checked: 0,
            cycles_complete: 0,
            cycle_late_us: touched(200_000),
            check_cycles: false,
            skipped_slots: 0,
            incomplete: Vec::with_capacity(64),
            yielded_cycles: 0,
            sync_counter: None,
            fd,
            velocity_feedback: (0, 0),
            heard: 0,
        })
    }

    /// Rebuilds each bus's master with the given rated torques (mNm) per node.
    fn set_rated(&mut self, rated: &BTreeMap<u8, u32>, max_permille: u16) -> Res<()> {
        for bus in &mut self.buses {
            let setups = bus
                .nodes
                .iter()
                .map(|&n| DriveSetup {
                    node: node(n),
                    rated_torque_mnm: rated.get(&n).copied().unwrap_or(1),
                    max_torque_permille: max_permille,
                    counts_per_rev: 1 << 20,
                })
                .collect();
            let mut cfg = MasterConfig::new(setups);
            cfg.sync_counter = self.sync_counter;
            cfg.fd = self.fd;
            bus.master = DriveMaster::new(cfg).map_err(|e| e.to_string())?;
        }
        Ok(())
    }

    fn bus_of(&self, n: u8) -> (usize, usize) {
        for (b, bus) in self.buses.iter().enumerate() {
            if let Some(i) = bus.nodes.iter().position(|&x| x == n) {
                return (b, i);
            }
        }
        (0, 0)
    }

    /// Sends what the masters queued, one `sendmmsg` per bus.
    fn flush(&mut self) -> Res<()> {
        for bus in &mut self.buses {
            let mut batch = [Frame::error(0, &[]); BATCH];
            let mut k = 0;
            while let Some(f) = bus.master.poll_transmit() {
                if f.id() == SYNC_ID {
                    bus.syncs_sent += 1;
                    bus.answered = 0;
                }
                batch[k] = f;
                k += 1;
                if k == BATCH {
                    send_all(&mut bus.can, &batch)?;
                    k = 0;
                }
            }
            send_all(&mut bus.can, &batch[..k])?;
        }
        Ok(())
    }

    /// Runs IO (and the 1 kHz cycle while `cycling`) until `until`.
    fn run_until_time(&mut self, until: Instant) -> Res<()> {
        self.run_until_or(until, |_| false).map(|_| ())
    }

    /// Runs IO (and the 1 kHz cycle while `cycling`) until `until` or until `done` holds,
    /// which is checked after each wake-up's frames, timers and sends; returns whether `done`
    /// ended it. One clock read per wake-up: under UML every syscall is a ptrace round trip.
    fn run_until_or(&mut self, until: Instant, done: impl Fn(&Rig) -> bool) -> Res<bool> {
        let mut now = clock::now();
        let mut mask = 0u64;
        let mut yielded = false;
        loop {
            for b in 0..self.buses.len() {
                if mask & (1 << b) == 0 {
                    continue;
                }
                loop {
                    let f = match self.buses[b].can.try_recv() {
                        Ok(Some(f)) => f,
                        Ok(None) => break,
                        Err(e) => return Err(format!("recv on bus {b}: {e}")),
                    };
                    self.on_frame(b, now, &f);
                }
                self.drain_events(b, now);
            }
            if self.cycling && now >= self.next_cycle {
                // The cycle ends when the next SYNC goes out. A drive that is runnable but has
                // not run (the guest was stalled, it woke with this process) gets the CPU once
                // before that: under SCHED_FIFO of equal priority a yield lets it answer.
                if !yielded && !self.all_answered() {
                    yielded = true;
                    std::thread::yield_now();
                    mask = self.poller.wait(0).map_err(|e| format!("ppoll: {e}"))?;
                    now = clock::now();
                    continue;
                }
                if yielded && self.all_answered() {
                    self.yielded_cycles += 1;
                }
                yielded = false;
                self.cycle(now)?;
            }
            for b in 0..self.buses.len() {
                let bus = &mut self.buses[b];
                if bus.master.poll_timeout().is_some_and(|t| t <= now) {
                    bus.master.handle_timeout(now);
                }
                for c in &mut bus.sdo {
                    if c.deadline().is_some_and(|t| t <= now)
                        && let Some((_, out)) = c.handle_timeout(now)
                    {
                        self.sdo_results.push((0, out));
                    }
                }
                self.drain_events(b, now);
            }
            self.flush()?;
            if done(self) {
                return Ok(true);
            }
            if now >= until {
                return Ok(false);
            }
            let mut wake = until;
            if self.cycling {
                wake = wake.min(self.next_cycle);
            }
            for bus in &self.buses {
                if let Some(t) = bus.master.poll_timeout() {
                    wake = wake.min(t);
                }
            }
            mask = self
                .poller
                .wait(wake.micros_since(now))
                .map_err(|e| format!("ppoll: {e}"))?;
            now = clock::now();
        }
    }

    /// Every drive answered the last SYNC of its bus (true before the first SYNC).
    fn all_answered(&self) -> bool {
        self.buses.iter().all(|b| {
            let want = (1u64 << b.nodes.len()) - 1;
            b.syncs_sent == 0 || b.answered & want == want
        })
    }

    fn cycle(&mut self, now: Instant) -> Res<()> {
        let late = now.micros_since(self.next_cycle);
        if self.check_cycles {
            self.cycle_late_us.push(late.min(u32::MAX as u64) as u32);
            self.cycles_checked += 1;
            if self.all_answered() {
                self.cycles_complete += 1;
            } else if self.incomplete.len() < self.incomplete.capacity() {
                let late = late.min(u32::MAX as u64) as u32;
                self.incomplete.push((self.cycles_checked, late));
            }
        }
        for bus in &mut self.buses {
            bus.master.cycle(now);
            bus.cycle_at = Some(now);
        }
        self.flush()?;
        self.next_cycle = self.next_cycle.add_micros(1000);
        if now >= self.next_cycle {
            // Woken a whole period late: skip the slots that passed rather than catch up.
            let behind = now.micros_since(self.next_cycle) / 1000 + 1;
            if self.check_cycles {
                self.skipped_slots += behind;
            }
            self.next_cycle = self.next_cycle.add_micros(behind * 1000);
        }
        Ok(())
    }

    fn on_frame(&mut self, b: usize, now: Instant, f: &Frame) {
        let bus = &mut self.buses[b];
        bus.master.handle_frame(now, f);
        if let CobKind::Heartbeat(n) = classify(f.id()) {
            self.heard |= 1 << n;
        }
        if f.is_data()
            && let CobKind::SdoTx(n) = classify(f.id())
            && let Some(i) = bus.nodes.iter().position(|&x| x == n)
            && let Ok((_, r)) = SdoResponse::decode(f)
            && let Some(out) = bus.sdo[i].handle_response(&r)
        {
            self.sdo_results.push((n, out));
        }
    }

    fn drain_events(&mut self, b: usize, now: Instant) {
        while let Some(e) = self.buses[b].master.poll_event() {
            let bus = &mut self.buses[b];
            if let MasterEvent::Feedback(fb) = e {
                if Some(fb.sync_at) == bus.cycle_at {
                    bus.answered |= 1 << fb.drive;
                    let lat = fb.at.micros_since(fb.sync_at);
                    if self.check_cycles && self.latency_us.len() < self.latency_us.capacity() {
                        self.latency_us.push(lat as u32);
                    }
                    if self.record_feedback
                        && let Some(v) = fb.velocity_counts_per_s
                    {
                        self.velocity_feedback.0 += 1;
                        self.velocity_feedback.1 += (v != 0) as u64;
                    }
                    if self.record_feedback && self.feedback.len() < self.feedback.capacity() {
                        self.feedback.push(Fb {
                            node: fb.node.get(),
                            sync: bus.syncs_sent,
                            position: fb.position_counts,
                        });
                    }
                }
            } else {
                self.events.push((now, b, e));
            }
        }
    }

    fn run_ms(&mut self, ms: u64) -> Res<()> {
        self.run_until_time(clock::now().add_micros(ms * 1000))
    }

    /// Runs until `cond` holds (checked at every wake-up, no polling interval), returning the
    /// µs it took; an error after `timeout_ms`.
    fn run_until(&mut self, what: &str, timeout_ms: u64, cond: impl Fn(&Rig) -> bool) -> Res<u64> {
        let t0 = clock::now();
        if cond(self) {
            return Ok(0);
        }
        if !self.run_until_or(t0.add_micros(timeout_ms * 1000), cond)? {
            return Err(format!(
                "timed out after {timeout_ms} ms waiting for {what}"
            ));
        }
        Ok(clock::now().micros_since(t0))
    }

    fn start_cycling(&mut self) {
        self.cycling = true;
        self.next_cycle = clock::now();
    }

    /// An expedited SDO by the test's own client; waits for the outcome.
    fn sdo(&mut self, n: u8, addr: Address, write: Option<(u32, u8)>) -> Res<SdoOutcome> {
        let (b, i) = self.bus_of(n);
        let now = clock::now();
        let f = match write {
            Some((v, len)) => self.buses[b].sdo[i].write(now, addr, Expedited::from_value(v, len)),
            None => self.buses[b].sdo[i].read(now, addr),
        }
        .map_err(|e| e.to_string())?;
        send(&mut self.buses[b].can, &f)?;
        self.sdo_results.clear();
        self.run_until("an SDO answer", 500, |r| !r.sdo_results.is_empty())?;
        Ok(self.sdo_results[0].1)
    }

    fn all(&self, f: impl Fn(&DriveMaster) -> bool) -> bool {
        self.buses.iter().all(|b| f(&b.master))
    }
}

fn send(can: &mut CanLinux, f: &Frame) -> Res<()> {
    send_all(can, std::slice::from_ref(f))
}

/// Sends every frame; a full queue on vcan means the reader is stalled: retry briefly.
fn send_all(can: &mut CanLinux, mut frames: &[Frame]) -> Res<()> {
    for _ in 0..100 {
        if frames.is_empty() {
            return Ok(());
        }
        match can.send_batch(frames) {
            Ok(n) => frames = &frames[n..],
            Err(canopen::bus::BusError::WouldBlock) => std::thread::yield_now(),
            Err(e) => return Err(format!("send {:?} on {}: {e}", frames[0], can.iface())),
        }
    }
    Err(format!("send on {}: queue stayed full", can.iface()))
}

fn spawn_drives(args: &Args, extra: &[String], trace: &Path) -> Res<Child> {
    let mut c = Command::new(&args.drives_bin);
    c.arg(&args.scenario)
        .arg("--ifaces")
        .arg(args.ifaces.join(","))
        .arg("--trace")
        .arg(trace)
        .args(args.fd.then_some("--fd"))
        .arg("--exit-after-sync-silence-ms")
        .arg("400")
        .args(extra)
        .stdin(Stdio::null())
        .stdout(Stdio::inherit())
        .stderr(Stdio::inherit());
    if let Some(p) = args.rt_priority {
        // The same priority: under SCHED_FIFO a woken peer of equal priority waits until the
        // running process blocks, so each side sends its whole batch before the other reads
        // (measured: one below the master made answers later, 93 % of cycles on time).
        c.arg("--rt-priority").arg(p.to_string());
    }
    c.spawn()
        .map_err(|e| format!("starting {}: {e}", args.drives_bin.display()))
}

fn finish_drives(mut child: Child, trace: &Path) -> Res<Vec<[i64; 8]>> {
    let st = child
        .wait()
        .map_err(|e| format!("waiting for drives: {e}"))?;
    println!("drives_exit={}", st.code().unwrap_or(-1));
    let text = std::fs::read_to_string(trace)
        .map_err(|e| format!("reading trace {}: {e}", trace.display()))?;
    let mut rows = Vec::new();
    for line in text.lines().filter(|l| !l.starts_with('#')) {
        let v: Vec<f64> = line
            .split_whitespace()
            .map(|x| x.parse::<f64>().map_err(|_| format!("trace line {line:?}")))
            .collect::<Res<_>>()?;
        if v.len() != 8 {
            return Err(format!("trace line {line:?}: want 8 columns"));
        }
        // tau_nm is kept in µNm to stay integral.
        rows.push([
            v[0] as i64,
            v[1] as i64,
            v[2] as i64,
            v[3] as i64,
            v[4] as i64,
            (v[5] * 1e6).round() as i64,
            v[6] as i64,
            v[7] as i64,
        ]);
    }
    Ok(rows)
}

/// Waits for the boot-up of every drive (they boot on process start), then reads 0x6076.
fn boot_and_read_rated(rig: &mut Rig, joints: usize) -> Res<BTreeMap<u8, u32>> {
    // The drives send boot-up when their process starts (the rig's sockets are open before
    // it is spawned, so none is missed).
    let all = (1..=joints).fold(0u128, |m, n| m | 1 << n);
    rig.run_until("boot-up of every drive", 5000, |r| r.heard & all == all)?;
    let mut rated = BTreeMap::new();
    for n in 1..=joints as u8 {
        let out = rig.sdo(
            n,
            Address {
                index: 0x6076,
                sub: 0,
            },
            None,
        )?;
        match out {
            SdoOutcome::Read { data, .. } => {
                println!("sdo_read node={n} obj=0x6076 value={}", data.value());
                rated.insert(n, data.value());
            }
            other => return Err(format!("reading 0x6076 of node {n}: {other:?}")),
        }
    }
    Ok(rated)
}

fn start_and_arm(rig: &mut Rig) -> Res<()> {
    let t0 = clock::now();
    for bus in &mut rig.buses {
        bus.master.start(t0);
    }
    rig.start_cycling();
    let boot_us = rig.run_until("every drive operational", 3000, |r| {
        r.all(|m| m.all_operational())
    })?;
    println!("boot_to_operational_us={boot_us}");
    for (t, b, e) in &rig.events {
        if let MasterEvent::ConfigFailed { node, why } = e {
            println!(
                "config_failed bus={b} node={} why={why:?} t={}",
                node.get(),
                t.as_micros()
            );
        }
    }
    for bus in &mut rig.buses {
        bus.master.arm().map_err(|e| format!("arm: {e}"))?;
    }
    let arm_us = rig.run_until("Operation Enabled", 1000, |r| r.all(|m| m.all_enabled()))?;
    println!("arm_to_enabled_us={arm_us}");
    Ok(())
}

fn state_name(s: Option<State>) -> String {
    s.map_or("None".into(), |s| format!("{s:?}"))
}

fn print_transitions(rig: &Rig, from_event: usize, tag: &str) {
    let mut seq: BTreeMap<u8, Vec<String>> = BTreeMap::new();
    for (_, _, e) in &rig.events[from_event..] {
        if let MasterEvent::StateChanged { node, to, .. } = e {
            seq.entry(node.get()).or_default().push(state_name(*to));
        }
    }
    for (n, s) in seq {
        println!("transitions phase={tag} node={n} seq={}", s.join(">"));
    }
}

fn functional(args: &Args) -> Res<()> {
    let trace = args.work_dir.join(if args.fd {
        "functional_fd.trace"
    } else {
        "functional.trace"
    });
    // SYNC loss after 20 cycles, as the bench runs them: this program does not test SYNC loss,
    // and the guest stalls for a few ms at times.
    let loss = ["--sync-loss-cycles".to_string(), "20".to_string()];
    let mut rig = Rig::new(args)?;
    let child = spawn_drives(args, &loss, &trace)?;
    let rated = boot_and_read_rated(&mut rig, args.joints)?;
    // Invalid SDOs: unknown object, read-only object, unsupported mode, missing sub-index.
    let a = |index, sub| Address { index, sub };
    for (what, addr, w) in [
        ("no_object", a(0x2000, 0), Some((1, 2))),
        ("read_only", a(0x6041, 0), Some((0x0F, 2))),
        ("bad_mode", a(0x6060, 0), Some((5, 1))),
        ("no_subindex", a(0x6064, 7), None),
        ("above_peak", a(0x6072, 0), Some((40_000, 2))),
    ] {
        match rig.sdo(1, addr, w)? {
            SdoOutcome::Aborted { code, .. } => println!(
                "sdo_abort case={what} obj=0x{:04X}:{} code=0x{:08X}",
                addr.index, addr.sub, code.0
            ),
            other => println!("sdo_abort case={what} outcome={other:?}"),
        }
    }
    rig.set_rated(&rated, 1000)?;
    let ev0 = rig.events.len();
    start_and_arm(&mut rig)?;
    print_transitions(&rig, ev0, "arm");
    // The last drive gets a lower 0x6072 by SDO: the drive itself must clamp to it.
    let last = args.joints as u8;
    let out = rig.sdo(last, a(0x6072, 0), Some((500, 2)))?;
    println!("sdo_write node={last} obj=0x6072 value=500 outcome={out:?}");
    // Commands: alternating sign, growing size; drive 1 above its rating (host clamp), the last
    // one at 80 % with 0x6072 = 50 % (drive clamp).
    for (b, bus) in rig.buses.iter_mut().enumerate() {
        for (i, &n) in bus.nodes.clone().iter().enumerate() {
            let r = rated[&n] as f64 / 1000.0;
            let frac = if n == 1 {
                1.5
            } else if n == last {
                0.8
            } else {
                0.1 + 0.05 * n as f64
            };
            let sign = if n % 2 == 0 { -1.0 } else { 1.0 };
            let nm = sign * frac * r;
            let o = bus.master.set_torque(i, nm).map_err(|e| e.to_string())?;
            println!(
                "command bus={b} node={n} nm={nm:.4} rated_nm={r} permille={} clamped={}",
                o.permille, o.clamped
            );
        }
    }
    // 300 SYNCs of bus 0 (300 ms unless the guest stalls).
    rig.record_feedback = true;
    let s0 = syncs(&rig);
    rig.run_until("300 SYNCs with torque", 10_000, |r| syncs(r) >= s0 + 300)?;
    rig.record_feedback = false;
    let ev1 = rig.events.len();
    for bus in &mut rig.buses {
        bus.master.quick_stop();
    }
    rig.run_until("quick stop complete", 1000, |r| {
        r.buses.iter().all(|b| {
            (0..b.nodes.len()).all(|i| {
                !matches!(
                    b.master.drive_state(i),
                    Some(State::OperationEnabled | State::QuickStopActive)
                )
            })
        })
    })?;
    print_transitions(&rig, ev1, "quick_stop");
    print_events(&rig, ev1, "quick_stop");
    for bus in &mut rig.buses {
        bus.master.disarm();
    }
    rig.run_ms(50)?;
    rig.cycling = false;
    let rows = finish_drives(child, &trace)?;
    // Join the master's feedback with the drives' trace on (node, SYNC number).
    let by_key: BTreeMap<(i64, i64), &[i64; 8]> = rows.iter().map(|r| ((r[0], r[1]), r)).collect();
    // Without the SYNC counter (this run's SYNCs are the DBC's empty ones) a TPDO that
    // arrived after the next SYNC went out is taken for that SYNC's answer: it must then
    // match the row of one of the 3 SYNCs before (counted as `late`).
    let (mut compared, mut mismatched, mut missing, mut late) = (0, 0, 0, 0);
    for fb in &rig.feedback {
        let (node, sync, pos) = (fb.node as i64, fb.sync as i64, fb.position as i64);
        match by_key.get(&(node, sync)) {
            Some(r) if r[6] == pos => compared += 1,
            Some(_) => {
                compared += 1;
                if (1..=3).any(|k| by_key.get(&(node, sync - k)).is_some_and(|r| r[6] == pos)) {
                    late += 1;
                } else {
                    mismatched += 1;
                }
            }
            None => missing += 1,
        }
    }
    println!(
        "position_check compared={compared} mismatched={mismatched} missing={missing} \
         late={late}"
    );
    println!(
        "velocity_feedback fd={} with_velocity={} nonzero={}",
        args.fd, rig.velocity_feedback.0, rig.velocity_feedback.1
    );
    // Torque the plant got while each drive was Operation Enabled (statusword & 0x6F == 0x27).
    for n in 1..=args.joints as i64 {
        let en: Vec<&[i64; 8]> = rows
            .iter()
            .filter(|r| r[0] == n && r[7] & 0x6F == 0x27 && r[3] != 0)
            .collect();
        let torque_off_when_disabled = rows
            .iter()
            .filter(|r| r[0] == n && r[7] & 0x6F != 0x27 && r[4] != 0)
            .count();
        let mut counts: BTreeMap<(i64, i64, i64), usize> = BTreeMap::new();
        for r in &en {
            *counts.entry((r[3], r[4], r[5])).or_default() += 1;
        }
        let (mode, k) = counts
            .iter()
            .max_by_key(|(_, k)| **k)
            .map(|(m, k)| (*m, *k))
            .unwrap_or(((0, 0, 0), 0));
        println!(
            "plant_torque node={n} rows_enabled={} target_permille={} applied_permille={} \
             plant_unm={} rows_at_mode={k} applied_while_disabled={torque_off_when_disabled}",
            en.len(),
            mode.0,
            mode.1,
            mode.2
        );
    }
    Ok(())
}

fn count_events(rig: &Rig, from: usize, f: impl Fn(&MasterEvent) -> bool) -> usize {
    rig.events[from..].iter().filter(|(_, _, e)| f(e)).count()
}

fn print_events(rig: &Rig, from: usize, tag: &str) {
    for (t, _, e) in &rig.events[from..] {
        let s = match e {
            MasterEvent::Emergency(em) => format!(
                "emcy node={} code=0x{:04X} reg=0x{:02X}",
                em.node.get(),
                em.error_code,
                em.error_register
            ),
            MasterEvent::SafetyStop { node, cause } => format!(
                "safety_stop node={} cause={cause:?}",
                node.map_or(0, |n| n.get())
            ),
            MasterEvent::HeartbeatLost { node } => format!("heartbeat_lost node={}", node.get()),
            MasterEvent::StateChanged { node, to, .. } => {
                format!("state node={} to={}", node.get(), state_name(*to))
            }
            _ => continue,
        };
        println!("event phase={tag} t_us={} {s}", t.as_micros());
    }
}

fn syncs(rig: &Rig) -> u64 {
    rig.buses[0].syncs_sent
}

fn run_to_sync(rig: &mut Rig, s: u64) -> Res<()> {
    rig.run_until(&format!("SYNC {s}"), 10_000, |r| syncs(r) >= s)
        .map(|_| ())
}

/// Any event of `rig.events[from..]` matching `f`.
fn has_event(rig: &Rig, from: usize, f: impl Fn(&MasterEvent) -> bool) -> bool {
    count_events(rig, from, f) > 0
}

fn is_state(e: &MasterEvent, n: u8, s: State) -> bool {
    matches!(e, MasterEvent::StateChanged { node, to: Some(t), .. } if node.get() == n && *t == s)
}

fn is_emcy(e: &MasterEvent, n: u8, code: u16) -> bool {
    matches!(e, MasterEvent::Emergency(em) if em.node.get() == n && em.error_code == code)
}

/// Fault reset on bus 0 until no drive is in Fault (the reset is the rising edge of bit 7 in
/// one RPDO; under a stalled guest that RPDO can be overtaken by the next one, so it is
/// repeated), within `timeout_ms`.
fn reset_faults(rig: &mut Rig, timeout_ms: u64) -> Res<u64> {
    let t0 = clock::now();
    let end = t0.add_micros(timeout_ms * 1000);
    loop {
        rig.buses[0].master.fault_reset();
        let r = rig.run_until("fault reset", 50, |r| {
            let m = &r.buses[0].master;
            (0..r.buses[0].nodes.len()).all(|i| m.drive_state(i) != Some(State::Fault))
        });
        if r.is_ok() {
            return Ok(clock::now().micros_since(t0));
        }
        if clock::now() >= end {
            return Err(format!(
                "drives still in Fault {timeout_ms} ms after fault reset"
            ));
        }
    }
}

/// Where the faults program sends its injections: a port of its own, so that the drives'
/// subscribing handle sees nothing else.
const INJECT_URL: &str = "udpm://239.255.76.67:7669?ttl=0";
/// Sends `hil.drive_inject` messages to the drives over LCM.
struct Injector {
    lcm: lcm::Lcm,
    seq: i64,
}

impl Injector {
    /// Injects `action` (with `param`, see `drive_inject.lcm`) into `node` at `at`, counted in
    /// `when` (`DriveInject::AT_SYNC` or `AT_MS`).
    fn send(&mut self, when: i8, at: u64, node: u8, action: i8, param: i64) -> Res<()> {
        self.seq += 1;
        let m = DriveInject {
            utime: clock::now().as_micros() as i64,
            seq: self.seq,
            when,
            at: at as i64,
            node: node as i8,
            action,
            param,
        };
        println!(
            "inject seq={} when={when} at={at} node={node} action={action} param={param}",
            self.seq
        );
        self.lcm
            .publish(channels::HIL_DRIVE_INJECT, &m)
            .map_err(|e| format!("publishing injection {m:?}: {e}"))
    }
}

/// Brings every drive of bus 0 back to Operation Enabled (fault reset first if one is in
/// Fault): a stall of the guest can have tripped a SYNC or heartbeat loss of its own.
fn ensure_enabled(rig: &mut Rig, what: &str) -> Res<()> {
    if rig.buses[0].master.is_armed() && rig.all(|m| m.all_enabled()) {
        return Ok(());
    }
    println!("recover before={what}");
    reset_faults(rig, 2000)?;
    rig.run_until("heartbeats back", 2000, |r| {
        let m = &r.buses[0].master;
        let now = clock::now();
        (0..r.buses[0].nodes.len()).all(|i| m.heartbeat_age_us(i, now).is_some_and(|a| a < 200_000))
    })?;
    rig.buses[0]
        .master
        .arm()
        .map_err(|e| format!("re-arm before {what}: {e}"))?;
    rig.run_until(&format!("enabled before {what}"), 2000, |r| {
        r.all(|m| m.all_enabled())
    })?;
    Ok(())
}

/// The fault sequence. Each fault is injected over LCM once the drives are in the state the
/// step starts from, and each step waits for the events it provokes with a deadline of
/// seconds (the guest stalls for milliseconds, at times much longer), so only a fault that is
/// not detected at all ends the program; the host test then fails on the missing line.
fn faults(args: &Args) -> Res<()> {
    let trace = args.work_dir.join("faults.trace");
    let mut inj = Injector {
        lcm: lcm::Lcm::open(INJECT_URL).map_err(|e| format!("{INJECT_URL}: {e}"))?,
        seq: 0,
    };
    // SYNC loss after 20 cycles without SYNC (the bench's setting): a stall of a few ms is not
    // a SYNC loss; the SYNC-loss step below pauses 100 ms.
    let extra: Vec<String> = ["--inject-lcm-url", INJECT_URL, "--sync-loss-cycles", "20"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    let mut rig = Rig::new(args)?;
    let child = spawn_drives(args, &extra, &trace)?;
    // SYNC with the CiA 301 counter: a steady TPDO delay shows as stale feedback.
    rig.sync_counter = Some(240);
    let rated = boot_and_read_rated(&mut rig, args.joints)?;
    rig.set_rated(&rated, 1000)?;
    start_and_arm(&mut rig)?;
    for i in 0..args.joints {
        rig.buses[0]
            .master
            .set_torque(i, 0.0)
            .map_err(|e| e.to_string())?;
    }
    rig.run_ms(50)?;
    // 1. Drive fault with EMCY: wait for the master to see Fault and the safety stop, and for
    // node 2 to leave Operation Enabled.
    ensure_enabled(&mut rig, "fault")?;
    let e0 = rig.events.len();
    inj.send(DriveInject::AT_MS, 0, 1, DriveInject::FAULT, 0x2310)?;
    let r = rig.run_until(
        "node 1 in Fault with EMCY 0x2310 and node 2 stopped",
        5000,
        |r| {
            let m = &r.buses[0].master;
            has_event(r, e0, |e| is_state(e, 1, State::Fault))
                && has_event(r, e0, |e| is_emcy(e, 1, 0x2310))
                && has_event(r, e0, |e| matches!(e, MasterEvent::SafetyStop { .. }))
                && !matches!(
                    m.drive_state(1),
                    Some(State::OperationEnabled | State::QuickStopActive)
                )
        },
    );
    rig.run_ms(10)?;
    print_events(&rig, e0, "fault");
    r?;
    let m = &rig.buses[0].master;
    println!(
        "after_fault armed={} quick_stopped={} state1={} state2={}",
        m.is_armed(),
        m.is_quick_stopped(),
        state_name(m.drive_state(0)),
        state_name(m.drive_state(1))
    );
    // 2. Fault reset (no automatic re-enable), then re-arm.
    let e1 = rig.events.len();
    let us = reset_faults(&mut rig, 2000)?;
    let r = rig.run_until("EMCY 0x0000 from node 1", 1000, |r| {
        has_event(r, e1, |e| is_emcy(e, 1, 0))
    });
    let m = &rig.buses[0].master;
    println!(
        "after_reset armed={} state1={} state2={} reset_us={us}",
        m.is_armed(),
        state_name(m.drive_state(0)),
        state_name(m.drive_state(1))
    );
    r?;
    rig.buses[0]
        .master
        .arm()
        .map_err(|e| format!("re-arm: {e}"))?;
    let us = rig.run_until("re-enabled", 2000, |r| r.all(|m| m.all_enabled()))?;
    println!("rearm_to_enabled_us={us}");
    print_events(&rig, e1, "reset");
    // 3. Corrupted, dropped and delayed (50 cycles) TPDOs, at SYNC numbers of the drives'
    // bus counted from now (the margin covers LCM delivery).
    ensure_enabled(&mut rig, "frame errors")?;
    let s0 = syncs(&rig);
    let before = [rig.buses[0].master.errors(0), rig.buses[0].master.errors(1)];
    for (at, node, action, param) in [
        (50, 2, DriveInject::TRUNCATE, 1),
        (150, 1, DriveInject::DROP_TX, 3),
        (250, 2, DriveInject::DELAY_TX, 1500),
        (300, 2, DriveInject::DELAY_TX, 0),
    ] {
        inj.send(DriveInject::AT_SYNC, s0 + at, node, action, param)?;
    }
    run_to_sync(&mut rig, s0 + 400)?;
    for (i, b) in before.iter().enumerate() {
        let (Some(b), Some(a)) = (b, rig.buses[0].master.errors(i)) else {
            continue;
        };
        println!(
            "frame_errors node={} bad_frames={} missed_feedback={} stale_feedback={}",
            i + 1,
            a.bad_frames - b.bad_frames,
            a.missed_feedback - b.missed_feedback,
            a.stale_feedback - b.stale_feedback
        );
    }
    // 4. SYNC loss: no SYNC for 100 ms while enabled (5 times the drives' 20 ms window);
    // then wait for both SYNC-loss EMCYs.
    ensure_enabled(&mut rig, "SYNC loss")?;
    let e2 = rig.events.len();
    rig.cycling = false;
    rig.run_ms(100)?;
    rig.start_cycling();
    let r = rig.run_until("SYNC-loss EMCY 0x8700 from both drives", 3000, |r| {
        (1..=2).all(|n| has_event(r, e2, |e| is_emcy(e, n, 0x8700)))
    });
    rig.run_ms(10)?;
    print_events(&rig, e2, "sync_loss");
    r?;
    reset_faults(&mut rig, 2000)?;
    rig.buses[0]
        .master
        .arm()
        .map_err(|e| format!("re-arm after SYNC loss: {e}"))?;
    let us = rig.run_until("re-enabled after SYNC loss", 2000, |r| {
        r.all(|m| m.all_enabled())
    })?;
    println!("rearm_after_sync_loss_us={us}");
    // 5. Node 2 goes silent: heartbeat loss.
    ensure_enabled(&mut rig, "heartbeat loss")?;
    let e3 = rig.events.len();
    inj.send(DriveInject::AT_MS, 0, 2, DriveInject::SILENT, 0)?;
    let t_silent = clock::now();
    let r = rig.run_until("heartbeat loss", 3000, |r| {
        has_event(r, e3, |e| matches!(e, MasterEvent::HeartbeatLost { .. }))
    });
    if let Err(e) = r {
        print_events(&rig, e3, "heartbeat");
        return Err(e);
    }
    let us = r?;
    // How long after the last heartbeat it was declared lost (the consumer timeout, plus
    // whatever the loop was late).
    let (t_lost, _, _) = rig.events[e3..]
        .iter()
        .find(|(_, _, e)| matches!(e, MasterEvent::HeartbeatLost { .. }))
        .copied()
        .ok_or("heartbeat loss event vanished")?;
    let age = rig.buses[0].master.heartbeat_age_us(1, t_lost).unwrap_or(0);
    println!(
        "heartbeat_loss_detected_us={us} since_silent_us={} last_heartbeat_age_us={age}",
        t_lost.micros_since(t_silent)
    );
    rig.run_ms(10)?;
    print_events(&rig, e3, "heartbeat");
    rig.cycling = false;
    let rows = finish_drives(child, &trace)?;
    let applied_in_fault = rows
        .iter()
        .filter(|r| matches!(r[7] & 0x4F, 0x0F | 0x08) && r[4] != 0)
        .count();
    println!(
        "applied_while_faulted={applied_in_fault} trace_rows={}",
        rows.len()
    );
    Ok(())
}

fn percentile(v: &mut [u32], p: f64) -> u32 {
    if v.is_empty() {
        return 0;
    }
    v.sort_unstable();
    v[((v.len() - 1) as f64 * p).round() as usize]
}

fn timing(args: &Args) -> Res<()> {
    let trace = args.work_dir.join("timing.trace");
    let mut rig = Rig::new(args)?;
    let child = spawn_drives(args, &[], &trace)?;
    // With the SYNC counter an answer counts only for the SYNC it names, not a later one.
    rig.sync_counter = Some(240);
    let rated = boot_and_read_rated(&mut rig, args.joints)?;
    rig.set_rated(&rated, 1000)?;
    start_and_arm(&mut rig)?;
    for bus in &mut rig.buses {
        for i in 0..bus.nodes.len() {
            bus.master.set_torque(i, 0.0).map_err(|e| e.to_string())?;
        }
    }
    rig.run_ms(100)?;
    rig.check_cycles = true;
    rig.run_ms((args.seconds * 1000.0) as u64)?;
    rig.check_cycles = false;
    rig.cycling = false;
    let _ = finish_drives(child, &trace)?;
    let on_time = rig.cycles_complete as f64 / rig.cycles_checked.max(1) as f64;
    let mut lat = rig.latency_us.clone();
    let mut late = rig.cycle_late_us.clone();
    let errors: Vec<_> = rig
        .buses
        .iter()
        .flat_map(|b| (0..b.nodes.len()).filter_map(|i| b.master.errors(i)))
        .collect();
    let missed: u64 = errors.iter().map(|e| e.missed_feedback).sum();
    let stale: u64 = errors.iter().map(|e| e.stale_feedback).sum();
    println!(
        "timing cycles={} complete={} on_time={on_time:.5} tpdo_latency_p50_us={} \
         p99_us={} max_us={} sync_late_p50_us={} p99_us={} max_us={} missed_feedback={missed} \
         stale_feedback={stale} skipped_slots={} on_time_of_slots={:.5} yielded_cycles={}",
        rig.cycles_checked,
        rig.cycles_complete,
        percentile(&mut lat, 0.5),
        percentile(&mut lat, 0.99),
        percentile(&mut lat, 1.0),
        percentile(&mut late, 0.5),
        percentile(&mut late, 0.99),
        percentile(&mut late, 1.0),
        rig.skipped_slots,
        rig.cycles_complete as f64 / (rig.cycles_checked + rig.skipped_slots).max(1) as f64,
        rig.yielded_cycles,
    );
    let list: Vec<String> = rig
        .incomplete
        .iter()
        .map(|(c, l)| format!("{c}@{l}"))
        .collect();
    println!("incomplete_cycles cycle@late_us={}", list.join(","));
    Ok(())
}

fn main() -> ExitCode {
    let args = Args::parse();
    if let Some(p) = args.rt_priority
        && let Err(e) = clock::set_realtime(p)
    {
        eprintln!("test-master: SCHED_FIFO {p}: {e}");
        return ExitCode::FAILURE;
    }
    let r = match args.program {
        Program::Functional => functional(&args),
        Program::Faults => faults(&args),
        Program::Timing => timing(&args),
    };
    match r {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("test-master: {e}");
            ExitCode::FAILURE
        }
    }
}
