//! The inner supervisor: runs inside the bench's network namespace (sim) or vcan machine (hil),
//! starts the processes of a [`Plan`], records all LCM traffic, arms, runs, and stops
//! everything in reverse start order.
//!
//! No orphans: each process leads its own process group, so it and whatever it forks get the
//! stop signal together and SIGKILL after the grace period; the sim topology also runs in a
//! fresh PID namespace whose processes the kernel kills when the supervisor (its PID 1) exits.
//! The processes do not see the terminal's Ctrl-C (other process group): the supervisor gets
//! it and shuts down in order (DISARM first, so the drives are commanded to zero torque).

use std::fs::File;
use std::io::{IsTerminal, Write};
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd, RawFd};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicBool, AtomicI32, Ordering};
use std::time::{Duration, Instant};

pub use crate::report::metrics::RecorderCounts;
use lcm::log::LogWriter;
use lcm::udpm_rx::{UdpmRx, UdpmUrl};
use lcmtypes::Message;
use lcmtypes::channels as ch;
use lcmtypes::hil::{
    BridgeStatus, ControllerStatus, DriveStatus, JointStatus, KvsReference, OperatorCommand,
};
use serde::{Deserialize, Serialize};

/// When the supervisor sends ARM.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum ArmWhen {
    /// As soon as joint status flows (sim-plant).
    JointStatus,
    /// When a bridge status shows every drive booted and fault free (hil-bridge).
    DrivesReady,
}

/// One process of a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProcSpec {
    /// Name used in messages and for its output file `<run_dir>/<name>.log`.
    pub name: String,
    pub program: PathBuf,
    pub args: Vec<String>,
    /// Start it only once the plant side publishes joint status (the controller).
    pub after_joint_status: bool,
    /// Runs in the vcan machine of [`Plan::guest`] (hil: the bridge and the drives).
    #[serde(default)]
    pub in_guest: bool,
}

/// The vcan machine of a hil run: a UML guest (or, where the host has vcan, the bench's own
/// namespace) holding what must sit behind SocketCAN.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GuestPlan {
    /// A UML guest; else the host has vcan and the bench's namespace holds the interfaces.
    pub uml: bool,
    /// The tap device of the bench's namespace that carries LCM to a UML guest
    /// ([`crate::vcan::LcmNet::Shared`]).
    pub tap: String,
    /// The floor probe run in the machine before its processes start.
    pub floor: Option<FloorRun>,
    /// Hard limit of the machine's run, boot included [s].
    pub timeout_s: f64,
    /// Files the guest's processes wrote to its own tmpfs, copied out (from, to) after they
    /// stopped.
    #[serde(default)]
    pub copy_out: Vec<(PathBuf, PathBuf)>,
}

/// The guest's own 1 kHz floor: `can-floor` (a bare loop plus a CAN echo) for `seconds`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FloorRun {
    pub program: PathBuf,
    pub seconds: f64,
}

/// Everything the inner supervisor needs; written as JSON by the outer bench.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Plan {
    pub scenario: String,
    pub run_dir: PathBuf,
    pub log: PathBuf,
    pub lcm_url: String,
    pub duration_s: f64,
    pub startup_timeout_s: f64,
    pub stop_grace_s: f64,
    pub arm_when: ArmWhen,
    /// In start order; stopped in reverse.
    pub procs: Vec<ProcSpec>,
    /// Write the progress lines here instead of stdout (hil: the guest's stdout reaches the
    /// terminal only when the guest ends; the outer bench prints this file as it grows).
    #[serde(default)]
    pub progress_file: Option<PathBuf>,
    /// Start the processes marked [`ProcSpec::in_guest`] in this vcan machine.
    #[serde(default)]
    pub guest: Option<GuestPlan>,
    /// Arm only after the controller's first HIL_CONTROLLER_STATUS (its law is built and its
    /// loop runs); stand-ins that publish none are armed after [`ARM_AFTER_QUIET`].
    #[serde(default)]
    pub await_controller_status: bool,
}

/// How the run ended, written to `<run_dir>/outcome.json` for the outer bench.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Outcome {
    pub ok: bool,
    pub interrupted: bool,
    /// What went wrong, naming the process when one died.
    pub error: Option<String>,
    pub failed_process: Option<String>,
    /// Seconds run after arming.
    pub armed_s: f64,
    pub events_logged: u64,
    /// Exit status of each process as it stopped: code, or 128 + signal.
    pub exits: Vec<(String, i32)>,
    /// What the recorder lost at its socket.
    #[serde(default)]
    pub recorder: RecorderCounts,
    /// CPU time the hypervisor stole from the guest's host CPU during its run (boot and
    /// floor included) [s]; `None` without a guest or a steal count.
    #[serde(default)]
    pub guest_steal_s: Option<f64>,
}

pub const OUTCOME_JSON: &str = "outcome.json";

static STOP: AtomicBool = AtomicBool::new(false);
/// The self-pipe of the stop signals: the handler writes a byte to `WAKE_WR`, so a `poll(2)`
/// on `WAKE_RD` wakes at once whichever thread the signal interrupted (liblcm's receive
/// thread may take it, and then no wait of ours sees EINTR).
static WAKE_RD: AtomicI32 = AtomicI32::new(-1);
static WAKE_WR: AtomicI32 = AtomicI32::new(-1);

extern "C" fn on_signal(_: libc::c_int) {
    STOP.store(true, Ordering::SeqCst);
    let fd = WAKE_WR.load(Ordering::SeqCst);
    if fd >= 0 {
        // SAFETY: write(2) is async-signal-safe; a full pipe (EAGAIN) already wakes the poll.
        unsafe { libc::write(fd, [1u8].as_ptr().cast(), 1) };
    }
}

/// Makes SIGINT and SIGTERM set a flag (and wake [`wait_child_or_stop`] and the supervisor's
/// waits) instead of killing the process.
pub fn catch_stop_signals() {
    let mut fds = [-1; 2];
    // SAFETY: pipe2 writes two fds into the array.
    if WAKE_RD.load(Ordering::SeqCst) < 0
        && unsafe { libc::pipe2(fds.as_mut_ptr(), libc::O_NONBLOCK | libc::O_CLOEXEC) } == 0
    {
        WAKE_WR.store(fds[1], Ordering::SeqCst);
        WAKE_RD.store(fds[0], Ordering::SeqCst);
    }
    // SAFETY: the handler stores to an atomic and write(2)s, both async-signal-safe.
    unsafe {
        libc::signal(libc::SIGINT, on_signal as *const () as libc::sighandler_t);
        libc::signal(libc::SIGTERM, on_signal as *const () as libc::sighandler_t);
    }
}

/// Whether SIGINT or SIGTERM arrived since [`catch_stop_signals`].
pub fn stop_requested() -> bool {
    STOP.load(Ordering::SeqCst)
}

/// Empties the signal self-pipe (its bytes only wake; the flag is the state).
fn drain_wake_pipe() {
    let fd = WAKE_RD.load(Ordering::SeqCst);
    let mut buf = [0u8; 64];
    // SAFETY: non-blocking read into a local buffer of that length.
    while fd >= 0 && unsafe { libc::read(fd, buf.as_mut_ptr().cast(), buf.len()) } > 0 {}
}

/// A pidfd of `child`: readable once it has exited, so its exit wakes a `poll(2)`. `None`
/// where the kernel lacks pidfd_open (before 5.3); callers then look with `try_wait`.
fn pidfd(child: &Child) -> Option<OwnedFd> {
    let pid = libc::pid_t::try_from(child.id()).ok()?;
    // SAFETY: pidfd_open(pid, 0) takes no pointers; a fd it returns is ours to own.
    let fd = unsafe { libc::syscall(libc::SYS_pidfd_open, pid, 0) };
    // SAFETY: a non-negative return is a fresh fd.
    (fd >= 0).then(|| unsafe { OwnedFd::from_raw_fd(fd as RawFd) })
}

/// What woke a [`poll_fds`] call.
#[derive(Debug, Default, Clone, Copy)]
struct Woke {
    /// Bit `i`: fd `i` of the call is readable (or hung up).
    ready: u64,
    /// A stop signal arrived (the self-pipe had a byte; it is emptied).
    signal: bool,
}

/// `poll(2)` on up to 63 fds plus the signal self-pipe, at most `timeout` (rounded up to 1 ms).
/// EINTR counts as a wake-up with nothing ready.
fn poll_fds(fds: &[RawFd], timeout: Duration) -> Woke {
    let mut p = [libc::pollfd {
        fd: -1,
        events: libc::POLLIN,
        revents: 0,
    }; 64];
    let n = fds.len().min(63);
    for (slot, fd) in p.iter_mut().zip(&fds[..n]) {
        slot.fd = *fd;
    }
    p[n].fd = WAKE_RD.load(Ordering::SeqCst);
    let ms = timeout.as_micros().div_ceil(1000).min(i32::MAX as u128) as libc::c_int;
    // SAFETY: `p[..=n]` are valid pollfds; negative fds are ignored by poll.
    let r = unsafe { libc::poll(p.as_mut_ptr(), (n + 1) as libc::nfds_t, ms) };
    let mut woke = Woke::default();
    if r <= 0 {
        return woke;
    }
    for (i, slot) in p[..n].iter().enumerate() {
        if slot.revents != 0 {
            woke.ready |= 1 << i;
        }
    }
    if p[n].revents != 0 {
        woke.signal = true;
        drain_wake_pipe();
    }
    woke
}

/// Waits for `child` to exit, at most `timeout`; a stop signal (see [`catch_stop_signals`])
/// that arrives during the wait, or before it and not yet seen by another wait, ends it early.
/// `Ok(None)` when the child still runs, so a caller can forward the stop and wait again.
/// Event driven with a pidfd; where the kernel has none, looks every 10 ms.
pub fn wait_child_or_stop(
    child: &mut Child,
    timeout: Duration,
) -> std::io::Result<Option<ExitStatus>> {
    let fd = pidfd(child);
    wait_exit(child, fd.as_ref(), timeout, true)
}

/// Waits at most `timeout` for `child` (whose pidfd is `fd`) to exit; with `stop_early` a
/// stop signal ends the wait too.
fn wait_exit(
    child: &mut Child,
    fd: Option<&OwnedFd>,
    timeout: Duration,
    stop_early: bool,
) -> std::io::Result<Option<ExitStatus>> {
    let deadline = Instant::now() + timeout;
    loop {
        if let Some(st) = child.try_wait()? {
            return Ok(Some(st));
        }
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return Ok(None);
        }
        let woke = match fd {
            Some(fd) => poll_fds(&[fd.as_raw_fd()], left),
            None => poll_fds(&[], left.min(Duration::from_millis(10))),
        };
        if stop_early && woke.signal {
            return Ok(None);
        }
    }
}

/// A file in the run directory whose appearance stops the run as SIGINT does. The outer bench
/// creates it on Ctrl-C in the hil topology, where the supervisor runs in the UML guest and no
/// host signal reaches it (the guest sees the run directory through hostfs).
pub const STOP_FILE: &str = "stop";

/// Stop requests: the signal flag, and [`STOP_FILE`] looked at every 100 ms of the caller's
/// clock (in the guest each look is a hostfs round trip; the clock is already read per loop).
struct StopCheck {
    file: PathBuf,
    last_look_s: Option<f64>,
    seen: bool,
}

impl StopCheck {
    fn new(run_dir: &Path) -> Self {
        Self {
            file: run_dir.join(STOP_FILE),
            last_look_s: None,
            seen: false,
        }
    }

    /// `now_s`: seconds on whatever clock the caller reads anyway; a clock that restarts (a
    /// new phase of the run) only makes the next look come early.
    fn stop(&mut self, now_s: f64) -> bool {
        if stop_requested() || self.seen {
            return true;
        }
        if self
            .last_look_s
            .is_none_or(|t| now_s < t || now_s >= t + 0.1)
        {
            self.last_look_s = Some(now_s);
            self.seen = self.file.exists();
        }
        self.seen
    }
}

/// What the recorder takes off its own socket, writes to the log, and the supervisor and the
/// progress line read.
struct Recorder {
    /// The recorder's own udpm socket: every datagram on the group, with the kernel's drop
    /// count (`SO_RXQ_OVFL`), so drops are counted where they happen, not guessed from seq gaps.
    rx: UdpmRx,
    seen: Seen,
}

/// What has been recorded so far.
struct Seen {
    log: LogWriter<std::io::BufWriter<File>>,
    write_error: Option<String>,
    events: u64,
    joint_status: u64,
    /// When the latest HIL_JOINT_STATUS was recorded.
    status_at: Option<Instant>,
    joint_commands: u64,
    controller_status: u64,
    session_id: i64,
    error_norm_m: Option<f64>,
    overruns: i64,
    qp_fallbacks: i64,
    /// The latest bridge status (its latched safety stop names why a run failed).
    bridge: Option<BridgeStatus>,
    /// A DISARM came back on the bus (ours): everything published before it is recorded.
    disarm_seen: bool,
}

/// Datagrams a recorder `recv` takes at once; the socket buffer holds the rest.
const RECORDER_SLOTS: usize = 64;
/// Kernel receive buffer the recorder asks for [bytes] (capped by `net.core.rmem_max`).
const RECORDER_RCVBUF: i32 = 4 << 20;

impl Recorder {
    fn open(url: &str, log: &Path) -> Result<Self, String> {
        let mut u = UdpmUrl::parse(url).map_err(|e| e.to_string())?;
        u.recv_buf_size = Some(RECORDER_RCVBUF);
        let rx = UdpmRx::open(&u, RECORDER_SLOTS)
            .map_err(|e| format!("recorder socket on {url}: {e}"))?;
        let log = LogWriter::create(log).map_err(|e| e.to_string())?;
        Ok(Self {
            rx,
            seen: Seen {
                log,
                write_error: None,
                events: 0,
                joint_status: 0,
                status_at: None,
                joint_commands: 0,
                controller_status: 0,
                session_id: 0,
                error_norm_m: None,
                overruns: 0,
                qp_fallbacks: 0,
                bridge: None,
                disarm_seen: false,
            },
        })
    }

    /// Records everything pending on the socket.
    fn take(&mut self) -> Result<(), String> {
        let seen = &mut self.seen;
        self.rx
            .recv_all(|channel, data| seen.record(channel, data))
            .map(|_| ())
            .map_err(|e| format!("recorder socket: {e}"))
    }

    /// The recorder's own losses so far.
    fn counts(&self) -> RecorderCounts {
        let c = self.rx.counters();
        RecorderCounts {
            messages: self.seen.events,
            overflow: c.overflow,
            fragments: c.fragments,
            not_lcm: c.bad_magic + c.truncated + c.bad_channel,
        }
    }
}

impl Seen {
    /// The drives of the latest bridge status.
    fn drives(&self) -> &[DriveStatus] {
        self.bridge.as_ref().map_or(&[], |b| &b.drives)
    }

    fn record(&mut self, channel: &str, data: &[u8]) {
        if let Err(e) = self.log.write_event(now_us(), channel, data)
            && self.write_error.is_none()
        {
            self.write_error = Some(e.to_string());
        }
        self.events += 1;
        match channel {
            ch::HIL_JOINT_COMMAND => self.joint_commands += 1,
            ch::HIL_JOINT_STATUS => {
                self.joint_status += 1;
                self.status_at = Some(Instant::now());
                if let Ok(s) = JointStatus::decode(data) {
                    self.session_id = s.session_id;
                }
            }
            ch::HIL_KVS_REFERENCE => {
                if let Ok(k) = KvsReference::decode(data) {
                    let e = &k.pose_error;
                    self.error_norm_m = Some((e[0] * e[0] + e[1] * e[1] + e[2] * e[2]).sqrt());
                }
            }
            ch::HIL_CONTROLLER_STATUS => {
                if let Ok(s) = ControllerStatus::decode(data) {
                    self.controller_status += 1;
                    self.overruns = s.total_overruns;
                    self.qp_fallbacks = s.qp_fallbacks;
                }
            }
            ch::HIL_BRIDGE_STATUS => {
                if let Ok(b) = BridgeStatus::decode(data) {
                    self.bridge = Some(b);
                }
            }
            ch::HIL_OPERATOR
                if OperatorCommand::decode(data)
                    .is_ok_and(|o| o.command == OperatorCommand::DISARM) =>
            {
                self.disarm_seen = true;
            }
            _ => {}
        }
    }
}

fn status_code(s: ExitStatus) -> i32 {
    use std::os::unix::process::ExitStatusExt;
    s.code().unwrap_or_else(|| 128 + s.signal().unwrap_or(0))
}

struct Running {
    spec: ProcSpec,
    child: Child,
    /// Readable once the child has exited; `None` on kernels without pidfd_open.
    exit_fd: Option<OwnedFd>,
}

fn signal_group(child: &Child, sig: libc::c_int) {
    if let Ok(pid) = libc::pid_t::try_from(child.id()) {
        // SAFETY: plain syscall; the child leads its own process group (process_group(0)).
        unsafe {
            libc::kill(-pid, sig);
        }
    }
}

fn spawn(spec: &ProcSpec, run_dir: &Path) -> Result<Running, String> {
    let out_path = run_dir.join(format!("{}.log", spec.name));
    let out = File::create(&out_path).map_err(|e| format!("{}: {e}", out_path.display()))?;
    let err = out
        .try_clone()
        .map_err(|e| format!("{}: {e}", out_path.display()))?;
    let child = Command::new(&spec.program)
        .args(&spec.args)
        .stdin(Stdio::null())
        .stdout(out)
        .stderr(err)
        .process_group(0)
        .spawn()
        .map_err(|e| format!("starting {} ({}): {e}", spec.name, spec.program.display()))?;
    let exit_fd = pidfd(&child);
    Ok(Running {
        spec: spec.clone(),
        child,
        exit_fd,
    })
}

/// Stops processes in reverse start order: SIGINT to the group, SIGKILL after `grace`. A
/// process still running at the end of its grace leaves `<name>.stuck.txt` in `run_dir`:
/// where each of its threads was (see [`thread_report`]).
fn stop_all(
    procs: &mut Vec<Running>,
    grace: Duration,
    run_dir: &Path,
    exits: &mut Vec<(String, i32)>,
) {
    while let Some(mut p) = procs.pop() {
        let code = match p.child.try_wait() {
            Ok(Some(s)) => status_code(s),
            _ => {
                signal_group(&p.child, libc::SIGINT);
                // A second Ctrl-C does not cut the grace short.
                match wait_exit(&mut p.child, p.exit_fd.as_ref(), grace, false) {
                    Ok(Some(s)) => status_code(s),
                    _ => {
                        let stuck = run_dir.join(format!("{}.stuck.txt", p.spec.name));
                        let _ = std::fs::write(&stuck, thread_report(p.child.id()));
                        signal_group(&p.child, libc::SIGKILL);
                        p.child.wait().map(status_code).unwrap_or(-1)
                    }
                }
            }
        };
        // Anything the process left in its group goes too.
        signal_group(&p.child, libc::SIGKILL);
        exits.push((p.spec.name.clone(), code));
    }
}

/// Each thread of process `pid`: name, state, scheduling policy and priority, CPU, CPU time
/// (user, system, in clock ticks), the kernel function it waits in, and its kernel stack
/// where readable (root).
fn thread_report(pid: u32) -> String {
    let mut s = String::new();
    let tasks = std::fs::read_dir(format!("/proc/{pid}/task"))
        .into_iter()
        .flatten();
    for t in tasks.flatten() {
        let dir = t.path();
        let read = |f: &str| std::fs::read_to_string(dir.join(f)).unwrap_or_default();
        let stat = read("stat");
        // After the parenthesised name: state(0) ... utime(11) stime(12) ... processor(36)
        // rt_priority(37) policy(38).
        let (head, rest) = stat.rsplit_once(')').unwrap_or(("", ""));
        let name = head.split_once('(').map_or(head, |(_, n)| n);
        let f: Vec<&str> = rest.split_whitespace().collect();
        let at = |i: usize| f.get(i).copied().unwrap_or("?");
        s.push_str(&format!(
            "thread {} ({}): state {} policy {} prio {} cpu {} utime {} stime {} wchan {}\n{}\n",
            t.file_name().to_string_lossy(),
            name,
            at(0),
            at(38),
            at(37),
            at(36),
            at(11),
            at(12),
            read("wchan"),
            read("stack")
        ));
    }
    s
}

fn drives_ready(drives: &[DriveStatus]) -> bool {
    !drives.is_empty()
        && drives.iter().all(|d| {
            matches!(
                d.cia402_state,
                DriveStatus::SWITCH_ON_DISABLED
                    | DriveStatus::READY_TO_SWITCH_ON
                    | DriveStatus::SWITCHED_ON
                    | DriveStatus::OPERATION_ENABLED
            )
        })
}

/// A drive the bridge has quick-stopped or that reports a fault: the run cannot go on.
fn drive_faulted(d: &DriveStatus) -> bool {
    matches!(
        d.cia402_state,
        DriveStatus::QUICK_STOP_ACTIVE | DriveStatus::FAULT_REACTION_ACTIVE | DriveStatus::FAULT
    )
}

struct Progress {
    tty: bool,
    last: Option<Instant>,
    file: Option<File>,
}

impl Progress {
    fn show(&mut self, elapsed: f64, total: f64, r: &Seen) {
        let every = if self.tty { 0.2 } else { 1.0 };
        if self.last.is_some_and(|t| t.elapsed().as_secs_f64() < every) {
            return;
        }
        self.last = Some(Instant::now());
        let err = r
            .error_norm_m
            .map_or("-".into(), |e| format!("{:.1} mm", e * 1e3));
        let line = format!(
            "[{elapsed:6.1} / {total:.1} s] |e_p| {err:>9}  overruns {}  QP fallbacks {}  events {}",
            r.overruns, r.qp_fallbacks, r.events
        );
        if let Some(f) = &mut self.file {
            let _ = writeln!(f, "bench: {line}");
            return;
        }
        let mut out = std::io::stdout().lock();
        let _ = if self.tty {
            write!(out, "\r{line}\x1b[K")
        } else {
            writeln!(out, "bench: {line}")
        };
        let _ = out.flush();
    }

    fn done(&self) {
        if self.tty {
            println!();
        }
    }
}

/// Runs `plan`; never panics on a failing process, returns how it went.
pub fn run(plan: &Plan) -> Outcome {
    let mut outcome = Outcome::default();
    let mut procs: Vec<Running> = Vec::new();
    let mut guest = None;
    let result = run_inner(plan, &mut procs, &mut guest, &mut outcome);
    stop_all(
        &mut procs,
        Duration::from_secs_f64(plan.stop_grace_s),
        &plan.run_dir,
        &mut outcome.exits,
    );
    // The guest's processes stop after the host's: the drives are disarmed by then.
    let guest_error = guest
        .map(|g| g.finish(plan, &mut outcome))
        .and_then(Result::err);
    match result {
        Ok(()) => match guest_error {
            Some(e) if !outcome.interrupted => outcome.error = Some(e),
            _ => outcome.ok = !outcome.interrupted,
        },
        Err(e) => outcome.error = Some(e),
    }
    if outcome.interrupted && outcome.error.is_none() {
        outcome.error = Some("interrupted (SIGINT/SIGTERM)".into());
    }
    outcome
}

/// The vcan machine of a hil run, running `bench supervise-guest` on a thread of its own.
struct Guest {
    thread: std::thread::JoinHandle<crate::Result<(crate::Output, crate::vcan::RunTimes)>>,
}

/// Written by the guest supervisor; the host supervisor's verdict on the guest's processes.
pub const GUEST_OUTCOME_JSON: &str = "guest-outcome.json";
/// Created by the host supervisor when the guest's processes are to stop (the guest sees the
/// run directory through hostfs; no host signal reaches it).
pub const GUEST_STOP_FILE: &str = "guest-stop";
/// The floor probe's figures, written in the guest before its processes start.
pub const FLOOR_JSON: &str = "floor.json";
/// What the guest supervisor printed.
pub const GUEST_LOG: &str = "guest-supervisor.log";

impl Guest {
    /// Boots the machine. The guest takes the last CPU this thread may use (see
    /// `proc::pin_to_one_cpu`); this thread and what it spawns afterwards keep off that CPU.
    fn start(plan: &Plan, g: &GuestPlan) -> Result<Self, String> {
        let opts = crate::vcan::VcanOptions {
            timeout: Duration::from_secs_f64(g.timeout_s),
            rt_priority: Some(10),
            lcm: crate::vcan::LcmNet::Shared { tap: g.tap.clone() },
            ..Default::default()
        };
        let env = crate::vcan::VcanEnv::new(opts).map_err(|e| e.to_string())?;
        let me = std::env::current_exe().map_err(|e| e.to_string())?;
        let cmd = crate::Cmd::new(me)
            .arg("supervise-guest")
            .arg(plan.run_dir.join(super::PLAN_JSON))
            .current_dir(&plan.run_dir);
        let _ = std::fs::remove_file(plan.run_dir.join(GUEST_STOP_FILE));
        let _ = std::fs::remove_file(plan.run_dir.join(GUEST_OUTCOME_JSON));
        let guest_cpu = crate::proc::last_allowed_cpu();
        let thread = std::thread::Builder::new()
            .name("vcan-guest".into())
            .spawn(move || env.run_timed(&cmd))
            .map_err(|e| format!("starting the guest thread: {e}"))?;
        if let Some(cpu) = guest_cpu {
            crate::proc::avoid_cpu(cpu);
        }
        Ok(Self { thread })
    }

    fn ended(&self) -> bool {
        self.thread.is_finished()
    }

    /// Tells the guest to stop, waits for it and adds its processes' exits to `outcome`; the
    /// error is the guest's, when its processes failed.
    fn finish(self, plan: &Plan, outcome: &mut Outcome) -> Result<(), String> {
        let stop = plan.run_dir.join(GUEST_STOP_FILE);
        std::fs::write(&stop, b"stop\n").map_err(|e| format!("{}: {e}", stop.display()))?;
        let (out, times) = self
            .thread
            .join()
            .map_err(|_| "the guest thread panicked".to_string())?
            .map_err(|e| format!("vcan guest: {e}"))?;
        outcome.guest_steal_s = times.steal.map(|d| d.as_secs_f64());
        let log = plan.run_dir.join(GUEST_LOG);
        let _ = std::fs::write(&log, [out.stdout.as_slice(), &out.stderr].concat());
        let p = plan.run_dir.join(GUEST_OUTCOME_JSON);
        let g: Outcome = std::fs::read_to_string(&p)
            .ok()
            .and_then(|t| serde_json::from_str(&t).ok())
            .ok_or_else(|| {
                format!(
                    "the vcan guest ended without {GUEST_OUTCOME_JSON} (status {:?}; see {})",
                    out.status,
                    log.display()
                )
            })?;
        outcome.exits.extend(g.exits);
        if outcome.failed_process.is_none() {
            outcome.failed_process = g.failed_process;
        }
        match g.error {
            Some(e) => Err(format!("in the vcan guest: {e}")),
            None => Ok(()),
        }
    }
}

fn run_inner(
    plan: &Plan,
    procs: &mut Vec<Running>,
    guest: &mut Option<Guest>,
    outcome: &mut Outcome,
) -> Result<(), String> {
    let mut rec = Recorder::open(&plan.lcm_url, &plan.log)?;
    // Operator commands go out on a liblcm handle that never subscribes.
    let mut lcm =
        lcm::Lcm::open(&plan.lcm_url).map_err(|e| format!("opening {}: {e}", plan.lcm_url))?;
    let mut stop = StopCheck::new(&plan.run_dir);
    if let Some(g) = &plan.guest {
        *guest = Some(Guest::start(plan, g)?);
    }
    let guest = guest.as_ref();
    for spec in plan
        .procs
        .iter()
        .filter(|p| !p.after_joint_status && !p.in_guest)
    {
        procs.push(spawn(spec, &plan.run_dir)?);
    }
    let startup = Duration::from_secs_f64(plan.startup_timeout_s);
    let t_start = Instant::now();
    let startup_s = plan.startup_timeout_s;
    let deadline = t_start + startup;
    let mut w = Waiter {
        rec: &mut rec,
        procs,
        guest,
        outcome,
        stop: &mut stop,
        t_start,
    };
    let status_flows = Phase {
        done: &|r| r.joint_status > 0,
        timed_out: &|_, procs| {
            let what = if guest.is_some() {
                "booting the vcan guest".to_string()
            } else {
                format!("starting {}", names(procs))
            };
            (
                None,
                format!("no HIL_JOINT_STATUS within {startup_s:.0} s of {what}"),
            )
        },
        deadline,
    };
    if !w.phase(status_flows)? {
        return Ok(());
    }
    for spec in plan.procs.iter().filter(|p| p.after_joint_status) {
        w.procs.push(spawn(spec, &plan.run_dir)?);
    }
    let drives_wait = plan.arm_when == ArmWhen::DrivesReady;
    let ready = Phase {
        done: &|r| !drives_wait || drives_ready(r.drives()),
        timed_out: &|r, _| {
            let states: Vec<i8> = r.drives().iter().map(|d| d.cia402_state).collect();
            let e = format!(
                "hil-bridge reports drives not ready to arm within {startup_s:.0} s (CiA 402 \
                 states in the last HIL_BRIDGE_STATUS: {states:?}; see hil-bridge.log)"
            );
            (Some("hil-bridge".into()), e)
        },
        deadline,
    };
    if !w.phase(ready)? {
        return Ok(());
    }
    // Arm once the controller is ready: its loop runs (its first HIL_JOINT_COMMAND is out, so
    // the plant or the bridge does not sit armed without commands) and, when the plan says so,
    // its first HIL_CONTROLLER_STATUS says its law is built. A process that never commands (a
    // recording stand-in) is armed after `ARM_AFTER_QUIET`. A stop request here is seen right
    // after arming (ARM, then DISARM).
    let Waiter {
        rec,
        procs,
        outcome,
        stop,
        ..
    } = w;
    let settle = Instant::now();
    let mut maybe_exited = true;
    loop {
        let r = &rec.seen;
        let commanding = r.joint_commands > 0;
        if commanding && (!plan.await_controller_status || r.controller_status > 0) {
            break;
        }
        if !commanding && settle.elapsed() >= ARM_AFTER_QUIET {
            break;
        }
        if Instant::now() > deadline {
            outcome.failed_process = Some("controller".into());
            return Err(format!(
                "the controller commands but sent no HIL_CONTROLLER_STATUS within \
                 {startup_s:.0} s (see controller.log)"
            ));
        }
        if maybe_exited {
            check_children(procs, outcome)?;
        }
        if guest.is_some_and(Guest::ended) {
            return Err("the vcan guest ended during start-up".into());
        }
        maybe_exited = wait_events(rec, procs)?;
    }
    let mut op_seq = 0;
    let mut operator = |lcm: &mut lcm::Lcm, command: i8| -> Result<(), String> {
        op_seq += 1;
        let msg = OperatorCommand {
            utime: now_us(),
            seq: op_seq,
            command,
            source: "bench".into(),
        };
        lcm.publish(ch::HIL_OPERATOR, &msg)
            .map_err(|e| format!("publishing {}: {e}", ch::HIL_OPERATOR))
    };
    operator(&mut lcm, OperatorCommand::ARM)?;
    let armed = Instant::now();
    let file = plan
        .progress_file
        .as_ref()
        .and_then(|p| File::create(p).ok());
    let mut progress = Progress {
        tty: file.is_none() && std::io::stdout().is_terminal(),
        last: None,
        file,
    };
    let result = (|| {
        let mut maybe_exited = true;
        let mut was_armed = false;
        loop {
            let elapsed = armed.elapsed().as_secs_f64();
            if elapsed >= plan.duration_s {
                return Ok(());
            }
            if stop.stop(elapsed) {
                outcome.interrupted = true;
                return Ok(());
            }
            if maybe_exited {
                check_children(procs, outcome)?;
            }
            if guest.is_some_and(Guest::ended) {
                return Err("the vcan guest ended before the run did".into());
            }
            let r = &rec.seen;
            if plan.arm_when == ArmWhen::DrivesReady
                && let Some(e) = r.bridge.as_ref().and_then(bridge_failure)
            {
                outcome.failed_process = Some("hil-bridge".into());
                return Err(e);
            }
            if let Some(t) = r.status_at
                && t.elapsed() > STATUS_SILENCE
            {
                outcome.failed_process = Some(
                    if guest.is_some() {
                        "vcan guest"
                    } else {
                        "plant"
                    }
                    .into(),
                );
                return Err(format!(
                    "no HIL_JOINT_STATUS for {:.1} s at {elapsed:.1} s after ARM{}",
                    t.elapsed().as_secs_f64(),
                    if guest.is_some() {
                        " (the vcan guest stopped answering; see hil-bridge.log)"
                    } else {
                        ""
                    }
                ));
            }
            was_armed |= r.session_id != 0;
            if was_armed && r.session_id == 0 {
                outcome.failed_process = Some("hil-bridge".into());
                return Err(
                    "hil-bridge ended the session without a safety stop (an arming \
                            timeout: no command of the session reached it; see hil-bridge.log)"
                        .into(),
                );
            }
            if !was_armed && elapsed > 3.0 {
                return Err("not armed: HIL_JOINT_STATUS session_id still 0 3 s after ARM".into());
            }
            if let Some(e) = r.write_error.clone() {
                return Err(format!("writing the log: {e}"));
            }
            maybe_exited = wait_events(rec, procs)?;
            progress.show(elapsed, plan.duration_s, &rec.seen);
        }
    })();
    progress.done();
    outcome.armed_s = armed.elapsed().as_secs_f64();
    // Zero torque first, then stop; keep recording while the processes wind down: until our
    // own DISARM is back (a loaded machine delays the recorder by more than the wind-down; the
    // report ends the run at the logged DISARM), at most 2 s, then 100 ms more.
    let disarm = operator(&mut lcm, OperatorCommand::DISARM);
    let wind_down = Instant::now();
    let mut seen_at: Option<Instant> = None;
    loop {
        let _ = wait_events(rec, procs);
        if seen_at.is_none() && rec.seen.disarm_seen {
            seen_at = Some(Instant::now());
        }
        let waited = wind_down.elapsed();
        let done = match seen_at {
            Some(t) => t.elapsed() >= Duration::from_millis(100),
            None => disarm.is_err() || waited >= Duration::from_secs(2),
        };
        if done {
            break;
        }
    }
    outcome.events_logged = rec.seen.events;
    outcome.recorder = rec.counts();
    rec.seen.log.flush().map_err(|e| e.to_string())?;
    result
}

/// Why the bridge stopped the drives, from its latest status: the latched safety stop with its
/// bus, node and code, else a drive it reports quick-stopped or faulted.
fn bridge_failure(b: &BridgeStatus) -> Option<String> {
    if b.safety_stop != BridgeStatus::STOP_NONE {
        let bus = usize::try_from(b.safety_stop_bus)
            .ok()
            .and_then(|i| b.buses.get(i))
            .map_or("-".to_string(), |s| format!("{:?}", s.name));
        return Some(format!(
            "hil-bridge safety stop: {} (bus {bus}, node {}, code {:#06x}; see hil-bridge.log)",
            stop_name(b.safety_stop),
            b.safety_stop_node,
            b.safety_stop_code
        ));
    }
    b.drives.iter().find(|d| drive_faulted(d)).map(|d| {
        format!(
            "hil-bridge reports drive node {} (joint {}) in CiA 402 state {} with error code \
             {:#06x} (see hil-bridge.log)",
            d.node_id, d.joint, d.cia402_state, d.error_code
        )
    })
}

/// `hil.bridge_status.safety_stop` by name.
fn stop_name(code: i8) -> &'static str {
    match code {
        BridgeStatus::STOP_OPERATOR => "operator quick stop",
        BridgeStatus::STOP_WATCHDOG => "command watchdog",
        BridgeStatus::STOP_DRIVE_FAULT => "drive fault",
        BridgeStatus::STOP_EMERGENCY => "EMCY",
        BridgeStatus::STOP_HEARTBEAT_LOST => "heartbeat lost",
        BridgeStatus::STOP_FEEDBACK_LOST => "feedback lost",
        BridgeStatus::STOP_NMT_STATE => "NMT state",
        BridgeStatus::STOP_BUS_ERROR => "error frame",
        BridgeStatus::STOP_BUS_FAULT => "bus fault",
        _ => "unknown cause",
    }
}

/// The guest half of a hil run (`bench supervise-guest`, inside the vcan machine): the floor
/// probe, then the guest's processes, until the host supervisor creates [`GUEST_STOP_FILE`]
/// or one of them exits; then stops them in reverse order.
pub fn run_guest(plan: &Plan) -> Outcome {
    let mut outcome = Outcome::default();
    let mut procs = Vec::new();
    let mut result = run_guest_inner(plan, &mut procs, &mut outcome);
    stop_all(
        &mut procs,
        Duration::from_secs_f64(plan.stop_grace_s),
        &plan.run_dir,
        &mut outcome.exits,
    );
    for (from, to) in plan.guest.iter().flat_map(|g| &g.copy_out) {
        if let Err(e) = std::fs::copy(from, to)
            && result.is_ok()
        {
            result = Err(format!(
                "copying {} to {}: {e}",
                from.display(),
                to.display()
            ));
        }
    }
    match result {
        Ok(()) => outcome.ok = true,
        Err(e) => outcome.error = Some(e),
    }
    outcome
}

fn run_guest_inner(
    plan: &Plan,
    procs: &mut Vec<Running>,
    outcome: &mut Outcome,
) -> Result<(), String> {
    let stop_file = plan.run_dir.join(GUEST_STOP_FILE);
    if let Some(f) = plan.guest.as_ref().and_then(|g| g.floor.as_ref()) {
        let out = Command::new(&f.program)
            .args(["--seconds", &f.seconds.to_string(), "--iface", "vcan0"])
            .stdin(Stdio::null())
            .output()
            .map_err(|e| format!("starting the floor probe {}: {e}", f.program.display()))?;
        let p = plan.run_dir.join(FLOOR_JSON);
        std::fs::write(&p, &out.stdout).map_err(|e| format!("{}: {e}", p.display()))?;
        if !out.status.success() {
            outcome.failed_process = Some("can-floor".into());
            return Err(format!(
                "the floor probe failed ({}): {}",
                out.status,
                String::from_utf8_lossy(&out.stderr).trim()
            ));
        }
    }
    for spec in plan.procs.iter().filter(|p| p.in_guest) {
        procs.push(spawn(spec, &plan.run_dir)?);
    }
    let t0 = Instant::now();
    let mut maybe_exited = true;
    loop {
        // hostfs sends no inotify: look at the stop file every STOP_LOOK.
        if stop_file.exists() || stop_requested() {
            return Ok(());
        }
        if maybe_exited {
            check_children(procs, outcome)?;
        }
        if t0.elapsed().as_secs_f64() > plan.duration_s + plan.startup_timeout_s + 30.0 {
            return Err("the host supervisor never said stop".into());
        }
        let fds: Vec<RawFd> = procs
            .iter()
            .filter_map(|p| p.exit_fd.as_ref().map(AsRawFd::as_raw_fd))
            .collect();
        let woke = poll_fds(&fds, STOP_LOOK);
        maybe_exited = fds.len() < procs.len() || woke.ready != 0;
    }
}

/// Arming waits at most this long for a first HIL_JOINT_COMMAND (after the drives are ready):
/// bench_sim's stand-in that never commands must be armed by the time its log has grown to
/// 50 kB.
const ARM_AFTER_QUIET: Duration = Duration::from_millis(300);

/// An armed run whose joint status stops this long has failed (the plant, or the whole
/// guest, stopped): well above any stall a run survives.
const STATUS_SILENCE: Duration = Duration::from_secs(1);

/// How long a wait may last without an event: the stop file is looked at this often, since
/// nothing announces it (hostfs shows the host's writes to the guest but sends no inotify).
const STOP_LOOK: Duration = Duration::from_millis(100);

/// Sleeps until the next event: LCM traffic (then everything pending is recorded), a child's
/// exit (its pidfd), a stop signal, or [`STOP_LOOK`]. Returns whether a child may have exited
/// (a pidfd woke, or a child has none), so the callers `try_wait` only then.
fn wait_events(rec: &mut Recorder, procs: &[Running]) -> Result<bool, String> {
    let mut fds = [-1; 16];
    fds[0] = rec.rx.as_raw_fd();
    let mut n = 1;
    let mut blind = false;
    for p in procs {
        match &p.exit_fd {
            Some(fd) if n < fds.len() => {
                fds[n] = fd.as_raw_fd();
                n += 1;
            }
            _ => blind = true,
        }
    }
    let woke = poll_fds(&fds[..n], STOP_LOOK);
    if woke.ready & 1 != 0 {
        rec.take()?;
    }
    Ok(blind || woke.ready & !1 != 0)
}

/// An error naming the first process that has exited (a run's processes never should).
fn check_children(procs: &mut [Running], outcome: &mut Outcome) -> Result<(), String> {
    for p in procs.iter_mut() {
        if let Ok(Some(s)) = p.child.try_wait() {
            outcome.failed_process = Some(p.spec.name.clone());
            return Err(format!(
                "{} exited early with status {} (see {}.log in the run directory)",
                p.spec.name,
                status_code(s),
                p.spec.name
            ));
        }
    }
    Ok(())
}

/// Why a start-up phase failed: the process to blame (if known) and the error.
type PhaseFailure = (Option<String>, String);

/// What a start-up phase waits for, and what it says when that does not come in time.
struct Phase<'a> {
    /// The phase is over.
    done: &'a dyn Fn(&Seen) -> bool,
    /// Past `deadline` and not done: the failed process (if known) and the error.
    timed_out: &'a dyn Fn(&Seen, &[Running]) -> PhaseFailure,
    deadline: Instant,
}

/// The start-up phases' shared state.
struct Waiter<'a> {
    rec: &'a mut Recorder,
    procs: &'a mut Vec<Running>,
    guest: Option<&'a Guest>,
    outcome: &'a mut Outcome,
    stop: &'a mut StopCheck,
    t_start: Instant,
}

impl Waiter<'_> {
    /// Runs a start-up phase: until `phase.done`, sleeping on events between checks;
    /// `Ok(false)` when a stop request came first, an error when a process (or the guest)
    /// ends or the deadline passes.
    fn phase(&mut self, phase: Phase) -> Result<bool, String> {
        let mut maybe_exited = true;
        while !(phase.done)(&self.rec.seen) {
            if maybe_exited {
                check_children(self.procs, self.outcome)?;
            }
            if self.guest.is_some_and(Guest::ended) {
                return Err("the vcan guest ended during start-up".into());
            }
            if self.stop.stop(self.t_start.elapsed().as_secs_f64()) {
                self.outcome.interrupted = true;
                return Ok(false);
            }
            if Instant::now() > phase.deadline {
                let (failed, e) = (phase.timed_out)(&self.rec.seen, self.procs);
                self.outcome.failed_process = failed;
                return Err(e);
            }
            maybe_exited = wait_events(self.rec, self.procs)?;
        }
        Ok(true)
    }
}

fn names(procs: &[Running]) -> String {
    procs
        .iter()
        .map(|p| p.spec.name.as_str())
        .collect::<Vec<_>>()
        .join(", ")
}

fn now_us() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_micros() as i64)
}

/// Reads a plan written by the outer bench.
pub fn read_plan(path: &Path) -> Result<Plan, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    serde_json::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))
}

/// Writes an outcome to `p` (`OUTCOME_JSON` or `GUEST_OUTCOME_JSON` in the run directory).
pub fn write_outcome(p: &Path, o: &Outcome) -> Result<PathBuf, String> {
    let p = p.to_owned();
    let text = serde_json::to_string_pretty(o).map_err(|e| e.to_string())?;
    std::fs::write(&p, text).map_err(|e| format!("{}: {e}", p.display()))?;
    Ok(p)
}

#[cfg(test)]
mod tests {
    use super::*;
    use lcmtypes::hil::BusStatus;

    #[test]
    fn a_process_deaf_to_sigint_is_killed_after_its_grace_and_leaves_where_it_was() {
        let dir = tempfile::tempdir().unwrap();
        let spec = ProcSpec {
            name: "deaf".into(),
            program: "/bin/sh".into(),
            args: vec!["-c".into(), "trap '' INT; echo up; exec sleep 30".into()],
            after_joint_status: false,
            in_guest: false,
        };
        let mut procs = vec![spawn(&spec, dir.path()).unwrap()];
        // Until the trap is set (the shell printed "up").
        let log = dir.path().join("deaf.log");
        let t = Instant::now();
        while !std::fs::read_to_string(&log).is_ok_and(|l| l.contains("up")) {
            assert!(
                t.elapsed() < Duration::from_secs(10),
                "the shell never started"
            );
            std::thread::sleep(Duration::from_millis(5));
        }
        let mut exits = Vec::new();
        let t0 = Instant::now();
        stop_all(
            &mut procs,
            Duration::from_millis(200),
            dir.path(),
            &mut exits,
        );
        assert!(t0.elapsed() >= Duration::from_millis(200));
        // SIGKILL: 128 + 9.
        assert_eq!(exits, [("deaf".to_string(), 137)]);
        let stuck = std::fs::read_to_string(dir.path().join("deaf.stuck.txt")).unwrap();
        assert!(
            stuck.starts_with("thread ") && stuck.contains("(sleep): state S"),
            "{stuck}"
        );
        assert!(stuck.contains("wchan "), "{stuck}");
    }

    #[test]
    fn a_failed_run_names_the_bridge_latched_stop_or_the_faulted_drive() {
        let mut b = BridgeStatus {
            buses: vec![
                BusStatus {
                    name: "vcan0".into(),
                    ..Default::default()
                },
                BusStatus {
                    name: "vcan1".into(),
                    ..Default::default()
                },
            ],
            ..Default::default()
        };
        assert_eq!(bridge_failure(&b), None);
        b.safety_stop = BridgeStatus::STOP_EMERGENCY;
        b.safety_stop_bus = 1;
        b.safety_stop_node = 2;
        b.safety_stop_code = 0x2310;
        let e = bridge_failure(&b).unwrap();
        assert!(
            e.contains("EMCY") && e.contains("\"vcan1\"") && e.contains("node 2"),
            "{e}"
        );
        assert!(e.contains("0x2310"), "{e}");
        b.safety_stop = BridgeStatus::STOP_WATCHDOG;
        b.safety_stop_bus = -1;
        b.safety_stop_node = 0;
        let e = bridge_failure(&b).unwrap();
        assert!(e.contains("command watchdog") && e.contains("bus -"), "{e}");
        // No latch, but a drive in Fault: named by node and joint.
        let d = DriveStatus {
            node_id: 5,
            joint: 4,
            cia402_state: DriveStatus::FAULT,
            ..Default::default()
        };
        let b = BridgeStatus {
            drives: vec![d],
            ..Default::default()
        };
        let e = bridge_failure(&b).unwrap();
        assert!(e.contains("node 5 (joint 4)"), "{e}");
    }

    /// One test, so that nothing else polls the signal self-pipe (and takes its byte) while it
    /// raises a stop signal.
    #[test]
    fn waits_end_on_a_readable_fd_exit_timeout_or_one_stop_signal() {
        // poll names the readable fd.
        let mut fds = [-1; 2];
        // SAFETY: pipe writes two fds into the array.
        assert_eq!(unsafe { libc::pipe(fds.as_mut_ptr()) }, 0);
        // SAFETY: both fds are ours from here on.
        let (rd, wr) = unsafe { (OwnedFd::from_raw_fd(fds[0]), OwnedFd::from_raw_fd(fds[1])) };
        let idle = poll_fds(&[-1, rd.as_raw_fd()], Duration::ZERO);
        assert_eq!(idle.ready, 0);
        // SAFETY: one byte from a local buffer into our pipe.
        assert_eq!(
            unsafe { libc::write(wr.as_raw_fd(), [7u8].as_ptr().cast(), 1) },
            1
        );
        let woke = poll_fds(&[-1, rd.as_raw_fd()], Duration::from_secs(30));
        assert_eq!(woke.ready, 0b10);

        // A child's exit ends the wait with its status.
        let mut c = Command::new("sh").args(["-c", "exit 3"]).spawn().unwrap();
        let st = wait_child_or_stop(&mut c, Duration::from_secs(30)).unwrap();
        assert_eq!(st.map(status_code), Some(3));
        // A running child is still running at the timeout.
        let mut c = Command::new("sleep").arg("30").spawn().unwrap();
        let st = wait_child_or_stop(&mut c, Duration::from_millis(20)).unwrap();
        assert!(st.is_none(), "{st:?}");
        // A stop signal ends the wait at once.
        catch_stop_signals();
        // SAFETY: raise(3) to this process; the handler only sets a flag and writes the pipe.
        assert_eq!(unsafe { libc::raise(libc::SIGTERM) }, 0);
        assert!(stop_requested());
        let st = wait_child_or_stop(&mut c, Duration::from_secs(30)).unwrap();
        assert!(st.is_none(), "{st:?}");
        // That signal was seen: the next wait lasts until the child ends, not just the flag.
        c.kill().unwrap();
        let st = wait_child_or_stop(&mut c, Duration::from_secs(30)).unwrap();
        // SIGKILL: 128 + 9.
        assert_eq!(st.map(status_code), Some(137));
    }
}
