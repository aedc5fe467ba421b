//! A machine with vcan interfaces for SocketCAN tests: the host itself, or a User-Mode Linux
//! guest when the host kernel has no CAN support.
//!
//! # Native or UML
//!
//! [`VcanEnv::new`] decides once, in this order (`HIL_VCAN_BACKEND=native|uml` forces one):
//!
//! 1. **Native**: if `unshare --net ip link add hilprobe0 type vcan` succeeds, the host kernel
//!    has vcan. Each [`VcanEnv::run`] then happens in a fresh network namespace, so the
//!    interfaces vanish with it and parallel tests cannot see each other's frames.
//! 2. **UML**: otherwise, if Debian's `user-mode-linux` kernel (`/usr/bin/linux.uml`, or
//!    `HIL_UML_KERNEL`) and its modules (`/usr/lib/uml/modules/<version>/kernel`) are present,
//!    each run boots a guest with the host filesystem as its root (hostfs), so host-built
//!    binaries run unchanged. A generated init script mounts `/proc`, `/sys`, `/dev`,
//!    `/dev/pts` and `/dev/shm`, inserts `can`, `can-raw`, `can-dev`, `vcan`, creates the
//!    interfaces, runs the command and powers the guest off.
//! 3. Otherwise [`Error::Unavailable`]: a vcan test fails (never passes silently) and the
//!    message says to run `scripts/setup.sh`.
//!
//! Both backends set up the same thing before the command starts: `lo` up with
//! `224.0.0.0/4 dev lo` (LCM multicast), and the interfaces `vcan0`, `vcan1`, ... up with
//! `mtu 16` (classic CAN only) or `mtu 72` (CAN FD). The command gets a clean environment
//! (see [`Cmd`]); several processes in one guest are run with [`Cmd::shell`] or a supervisor
//! binary.
//!
//! # Hosts with a large XSAVE area
//!
//! Debian's UML 6.1 saves guest FPU state through an 832-byte `PTRACE_SETREGSET` buffer, which a
//! host with AVX-512 or AMX rejects (`userspace - ptrace set fp regs failed, errno = 14`, then
//! a kernel panic). On such hosts the harness compiles `scripts/uml/xstate-shim.c` with `cc`
//! and preloads it into UML; it bounces those two ptrace calls through a full-size buffer. UML
//! still context-switches only the x87/SSE/AVX part, so guest commands get
//! `GLIBC_TUNABLES=glibc.cpu.hwcaps=-AVX512F,...` to keep glibc's string functions on AVX2.
//! The shim must not execute CPUID per call: in a VM each CPUID traps to the hypervisor, and
//! doing it per guest syscall made boots take 5-8 s and the 1 kHz loop's median lateness 320 us
//! (now ~2 s and ~110 us).
//!
//! # Timing
//!
//! A guest boot up to the command's start takes 1.5-3 s here (2 vCPUs, shared with builds;
//! [`RunTimes::setup`]). Guest syscalls and page faults go through ptrace, so a 1 kHz
//! `clock_nanosleep` loop sees ~110 us median lateness; under host load, set
//! [`VcanOptions::rt_priority`] so the UML processes preempt the host's ordinary tasks. Such
//! a FIFO guest runs with the host's RT throttling off when the harness may change it (root):
//! otherwise a busy guest freezes for the last 50 ms of every second.
//!
//! # Logs and debugging a failing guest
//!
//! Every run has a directory `hil-vcan-*` under `$TMPDIR` (also UML's `uml_dir`; its memory
//! file goes to a fresh directory in `/dev/shm`, or `$HIL_UML_MEMDIR`, else here) with:
//! - `init.sh` (guest) or `run.sh` (native): the generated script, readable and re-runnable;
//! - `boot.sh` (guest): the `linux.uml` command line and environment of the run;
//! - `console.log`: the UML kernel's console (boot messages, panics, module errors);
//! - `guest.log`: the script's own trace (`set -x`) of mounts, insmod and `ip` commands;
//! - `stdout`, `stderr`, `status`, `started`: the command's output, exit code, and the wall
//!   clock when it started (used for [`RunTimes::setup`]).
//!
//! The directory is deleted after a run unless the harness failed (timeout, no status), in
//! which case the error names it, or `HIL_KEEP_RUNS=1` is set. `boot.sh` there is the exact
//! UML invocation (environment included); to poke at a guest by hand, build the shim if the
//! host needs it (`cc -O2 -shared -fPIC -o /tmp/xs.so scripts/uml/xstate-shim.c -ldl`, then
//! point `LD_PRELOAD` at it) and run that line with `init=/bin/sh` and stdin/stdout on a
//! terminal for an interactive guest shell.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use crate::netns::LO_MULTICAST_SETUP;
use crate::proc::{Ended, RtThrottleOff, pin_to_one_cpu, run_with_timeout, set_fifo, steal_time};
use crate::rundir::RunDir;
use crate::shell::{quote, run_lines};
use crate::{Cmd, Error, Output, Result};

/// Kernel modules for vcan, in load order, relative to the UML modules' `kernel/` directory.
const MODULES: [&str; 4] = [
    "net/can/can.ko",
    "net/can/can-raw.ko",
    "drivers/net/can/dev/can-dev.ko",
    "drivers/net/can/vcan.ko",
];

/// Largest XSAVE area (bytes) Debian's UML 6.1 handles without the shim: legacy + header + AVX.
const UML_XSTATE_BYTES: u32 = 832;

const SHIM_SOURCE: &str = include_str!("../../scripts/uml/xstate-shim.c");

/// Keeps glibc off AVX-512 in the guest (see the module docs).
const NO_AVX512: (&str, &str) = (
    "GLIBC_TUNABLES",
    "glibc.cpu.hwcaps=-AVX512F,-AVX512VL,-AVX512BW,-AVX512DQ,-AVX512CD",
);

/// Which machine runs the commands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Backend {
    /// Native when the host has vcan, else UML; `HIL_VCAN_BACKEND` may force one.
    #[default]
    Auto,
    Native,
    Uml,
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct VcanOptions {
    /// Interface names, created in this order (default `vcan0`, `vcan1`).
    pub interfaces: Vec<String>,
    /// CAN FD: `mtu 72` instead of 16.
    pub fd: bool,
    /// Guest memory in MiB (UML only).
    pub mem_mib: u32,
    /// Hard limit for one run, boot included; the whole process tree is killed at it.
    pub timeout: Duration,
    /// Run the machine (the UML kernel and guest, or natively the command) under host
    /// SCHED_FIFO at this priority, for timing tests on a busy host. `None`: normal scheduling.
    /// Needs root or CAP_SYS_NICE; the kernel's RT throttling (95 % by default) still applies.
    pub rt_priority: Option<u8>,
    pub backend: Backend,
    /// UML kernel binary; `None`: `$HIL_UML_KERNEL`, else `/usr/bin/linux.uml`, `/usr/bin/linux`.
    pub uml_kernel: Option<PathBuf>,
    /// Where the machine's LCM multicast goes (see [`LcmNet`]).
    pub lcm: LcmNet,
}

/// The LCM network of a vcan machine.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub enum LcmNet {
    /// Multicast on the machine's own `lo`: a fresh namespace natively, the guest's `lo` in
    /// UML. Nothing outside the machine hears it.
    #[default]
    Own,
    /// Shared with the caller, which must itself run in a private network namespace (the
    /// bench's): natively the command runs in that namespace, its vcan interfaces made there;
    /// in UML the guest's `vec0` is attached to the caller's tap device `tap` and holds
    /// [`LINK_GUEST_ADDR`], with multicast routed over it. [`link_host_setup`] makes the
    /// caller's side; LCM then uses [`LINK_LCM_URL`] on both sides.
    Shared { tap: String },
}

/// The caller's end of the [`LcmNet::Shared`] link (link-local; it exists only in the
/// caller's namespace).
pub const LINK_HOST_ADDR: &str = "169.254.76.1/24";
/// The guest's end of the [`LcmNet::Shared`] link.
pub const LINK_GUEST_ADDR: &str = "169.254.76.2/24";
/// LCM across the link: TTL 1, since a multicast datagram with TTL 0 never leaves its
/// sender's kernel. The namespace routes nothing but this link, so TTL 1 reaches only the guest.
pub const LINK_LCM_URL: &str = "udpm://239.255.76.67:7667?ttl=1";

/// Shell lines that make the caller's end of an [`LcmNet::Shared`] link to a UML guest in the
/// current (private) network namespace: `lo` up, the tap device `tap` with
/// [`LINK_HOST_ADDR`], and multicast routed over it.
pub fn link_host_setup(tap: &str) -> String {
    format!(
        "ip link set lo up && ip tuntap add {tap} mode tap && \
         ip addr add {LINK_HOST_ADDR} dev {tap} && ip link set {tap} up && \
         ip route add 224.0.0.0/4 dev {tap}"
    )
}

impl Default for VcanOptions {
    fn default() -> Self {
        Self {
            interfaces: vec!["vcan0".into(), "vcan1".into()],
            fd: false,
            mem_mib: 384,
            timeout: Duration::from_secs(60),
            rt_priority: None,
            backend: Backend::Auto,
            uml_kernel: None,
            lcm: LcmNet::Own,
        }
    }
}

/// How long a run took.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RunTimes {
    /// From starting the backend to the command's start: the guest boot and set-up for UML.
    pub setup: Option<Duration>,
    /// From start to the backend's exit.
    pub total: Duration,
    /// CPU time the hypervisor stole during the run: from the guest's one host CPU (UML), from
    /// all CPUs (native). A 1 kHz loop cannot be on time while its CPU is stolen, so timing
    /// tests report this next to their figures. `None` where /proc/stat has no steal field.
    pub steal: Option<Duration>,
}

#[derive(Debug)]
enum Kind {
    Native,
    Uml {
        kernel: PathBuf,
        modules: PathBuf,
        /// Compiled xstate shim when this host needs it; the TempDir keeps it alive.
        shim: Option<(tempfile::TempDir, PathBuf)>,
    },
}

/// A configured vcan machine; each [`run`](VcanEnv::run) is a fresh one (one namespace or one
/// guest boot).
#[derive(Debug)]
pub struct VcanEnv {
    opts: VcanOptions,
    kind: Kind,
}

/// A Linux interface name that needs no shell quoting.
fn ifname_ok(name: &str) -> bool {
    let ok_chars = name
        .bytes()
        .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-');
    !name.is_empty() && name.len() <= 15 && ok_chars
}

fn validate(opts: &VcanOptions) -> Result<()> {
    let bad = |field, detail: String| Err(Error::InvalidOption { field, detail });
    if opts.interfaces.is_empty() {
        return bad("interfaces", "at least one interface is needed".into());
    }
    for (i, name) in opts.interfaces.iter().enumerate() {
        if !ifname_ok(name) {
            return bad(
                "interfaces",
                format!("{name:?}: want 1..=15 of [A-Za-z0-9_-] (Linux IFNAMSIZ)"),
            );
        }
        if opts.interfaces[..i].contains(name) {
            return bad("interfaces", format!("{name:?} listed twice"));
        }
    }
    if !(64..=4096).contains(&opts.mem_mib) {
        return bad("mem_mib", format!("{} not in 64..=4096", opts.mem_mib));
    }
    if let Some(p) = opts.rt_priority
        && !(1..=99).contains(&p)
    {
        return bad("rt_priority", format!("{p} not in 1..=99"));
    }
    if opts.timeout.is_zero() {
        return bad("timeout", "must be positive".into());
    }
    if let LcmNet::Shared { tap } = &opts.lcm
        && !ifname_ok(tap)
    {
        return bad(
            "lcm",
            format!("tap {tap:?}: want 1..=15 of [A-Za-z0-9_-] (Linux IFNAMSIZ)"),
        );
    }
    Ok(())
}

fn backend_from_env(b: Backend) -> Result<Backend> {
    if b != Backend::Auto {
        return Ok(b);
    }
    match std::env::var("HIL_VCAN_BACKEND").as_deref() {
        Err(_) | Ok("") | Ok("auto") => Ok(Backend::Auto),
        Ok("native") => Ok(Backend::Native),
        Ok("uml") => Ok(Backend::Uml),
        Ok(other) => Err(Error::InvalidOption {
            field: "HIL_VCAN_BACKEND",
            detail: format!("{other:?}: want auto, native or uml"),
        }),
    }
}

/// Whether this host can create a vcan interface (checked in a throwaway namespace).
pub fn host_has_vcan() -> bool {
    let mut c = Command::new("unshare");
    c.args(["--net", "ip", "link", "add", "hilprobe0", "type", "vcan"]);
    // SAFETY: getuid has no failure mode.
    if unsafe { libc::getuid() } != 0 {
        c.arg("--map-root-user");
    }
    c.stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null());
    matches!(
        run_with_timeout(c, "vcan probe", Duration::from_secs(10)),
        Ok(Ended::Exited(st)) if st.success()
    )
}

fn find_kernel(given: Option<&Path>) -> Result<PathBuf> {
    let given = given
        .map(|p| (p.to_path_buf(), "uml_kernel"))
        .or_else(|| std::env::var_os("HIL_UML_KERNEL").map(|p| (p.into(), "HIL_UML_KERNEL")));
    if let Some((p, source)) = given {
        return if p.is_file() {
            Ok(p)
        } else {
            Err(Error::Unavailable {
                reason: format!("{source} {} is not a file", p.display()),
            })
        };
    }
    ["/usr/bin/linux.uml", "/usr/bin/linux"]
        .iter()
        .map(PathBuf::from)
        .find(|p| p.is_file())
        .ok_or_else(|| Error::Unavailable {
            reason: "the host kernel has no vcan and no User-Mode Linux kernel \
                     (/usr/bin/linux.uml) is installed"
                .into(),
        })
}

fn kernel_version(kernel: &Path) -> Result<String> {
    let out = Command::new(kernel)
        .arg("--version")
        .stdin(Stdio::null())
        .output()
        .map_err(|e| Error::io(format!("running {} --version", kernel.display()), e))?;
    let v = String::from_utf8_lossy(&out.stdout).trim().to_string();
    if !out.status.success() || v.is_empty() || v.contains(char::is_whitespace) {
        return Err(Error::Unavailable {
            reason: format!(
                "{} --version gave {:?}, not a kernel version",
                kernel.display(),
                v
            ),
        });
    }
    Ok(v)
}

fn find_modules(version: &str) -> Result<PathBuf> {
    let dir = PathBuf::from(format!("/usr/lib/uml/modules/{version}/kernel"));
    for m in MODULES {
        if !dir.join(m).is_file() {
            return Err(Error::Unavailable {
                reason: format!("UML module {} is missing", dir.join(m).display()),
            });
        }
    }
    Ok(dir)
}

/// Where UML keeps its guest memory file: a fresh directory in `/dev/shm` (tmpfs) when
/// possible, so guest memory is never written back to disk (writeback stalls showed up as
/// multi-millisecond lateness); `None` means the run directory. UML unlinks the file at once.
fn memory_dir() -> Option<tempfile::TempDir> {
    let base = std::env::var_os("HIL_UML_MEMDIR").unwrap_or_else(|| "/dev/shm".into());
    tempfile::Builder::new()
        .prefix("hil-uml-mem-")
        .tempdir_in(base)
        .ok()
}

/// Size of the host's largest user XSAVE area (CPUID leaf 0xD, sub-leaf 0, ECX).
#[cfg(target_arch = "x86_64")]
fn host_xstate_bytes() -> u32 {
    let max_leaf = std::arch::x86_64::__cpuid(0).eax;
    if max_leaf < 0xd {
        return 0;
    }
    std::arch::x86_64::__cpuid_count(0xd, 0).ecx
}

#[cfg(not(target_arch = "x86_64"))]
fn host_xstate_bytes() -> u32 {
    0
}

fn build_shim() -> Result<(tempfile::TempDir, PathBuf)> {
    let dir = tempfile::Builder::new()
        .prefix("hil-uml-shim-")
        .tempdir()
        .map_err(|e| Error::io("creating the shim directory", e))?;
    let src = dir.path().join("xstate-shim.c");
    let so = dir.path().join("xstate-shim.so");
    std::fs::write(&src, SHIM_SOURCE).map_err(|e| Error::io("writing xstate-shim.c", e))?;
    let out = Command::new("cc")
        .args(["-O2", "-shared", "-fPIC", "-o"])
        .arg(&so)
        .arg(&src)
        .arg("-ldl")
        .stdin(Stdio::null())
        .output()
        .map_err(|e| Error::Unavailable {
            reason: format!(
                "this host's XSAVE area ({} bytes) needs the UML xstate shim, but cc could \
                 not be run: {e}",
                host_xstate_bytes()
            ),
        })?;
    if !out.status.success() {
        return Err(Error::Unavailable {
            reason: format!(
                "compiling the UML xstate shim failed: {}",
                String::from_utf8_lossy(&out.stderr)
            ),
        });
    }
    Ok((dir, so))
}

fn uml_kind(given: Option<&Path>) -> Result<Kind> {
    let kernel = find_kernel(given)?;
    let modules = find_modules(&kernel_version(&kernel)?)?;
    let shim = if host_xstate_bytes() > UML_XSTATE_BYTES {
        Some(build_shim()?)
    } else {
        None
    };
    Ok(Kind::Uml {
        kernel,
        modules,
        shim,
    })
}

/// `Command` as a re-runnable `sh` line: `env -i K=V ... program args`.
fn boot_line(c: &Command) -> Vec<u8> {
    let mut s = b"#!/bin/sh\n# The UML boot of this run (hil_tests::vcan).\nexec env -i".to_vec();
    for (k, v) in c.get_envs() {
        if let Some(v) = v {
            let mut kv = k.to_os_string();
            kv.push("=");
            kv.push(v);
            s.push(b' ');
            s.extend(quote(kv));
        }
    }
    s.push(b' ');
    s.extend(quote(c.get_program()));
    for a in c.get_args() {
        s.push(b' ');
        s.extend(quote(a));
    }
    s.push(b'\n');
    s
}

impl VcanEnv {
    pub fn new(opts: VcanOptions) -> Result<Self> {
        validate(&opts)?;
        let kind = match backend_from_env(opts.backend)? {
            Backend::Native if host_has_vcan() => Kind::Native,
            Backend::Native => {
                return Err(Error::Unavailable {
                    reason: "native backend requested but the host cannot create a vcan \
                             interface"
                        .into(),
                });
            }
            Backend::Uml => uml_kind(opts.uml_kernel.as_deref())?,
            Backend::Auto if host_has_vcan() => Kind::Native,
            Backend::Auto => uml_kind(opts.uml_kernel.as_deref())?,
        };
        Ok(Self { opts, kind })
    }

    /// `"native"` or `"uml"`.
    pub fn backend_name(&self) -> &'static str {
        match self.kind {
            Kind::Native => "native",
            Kind::Uml { .. } => "uml",
        }
    }

    pub fn options(&self) -> &VcanOptions {
        &self.opts
    }

    /// Runs `cmd` on a fresh vcan machine and returns its output and exit status.
    pub fn run(&self, cmd: &Cmd) -> Result<Output> {
        self.run_timed(cmd).map(|(out, _)| out)
    }

    /// [`run`](Self::run), also reporting how long set-up (the guest boot) and the whole run took.
    pub fn run_timed(&self, cmd: &Cmd) -> Result<(Output, RunTimes)> {
        let dir = RunDir::new("hil-vcan-")?;
        let cwd = match &cmd.cwd {
            Some(c) => c.clone(),
            None => std::env::current_dir().map_err(|e| Error::io("reading current dir", e))?,
        };
        let wall0 = SystemTime::now();
        let t0 = Instant::now();
        // The CPU whose steal counts: the guest's (set when it is pinned), else all of them.
        let mut steal_cpu = None;
        let mut steal0 = steal_time(None);
        let (ended, env, log) = match &self.kind {
            Kind::Native => {
                let script = self.script(&dir, cmd, &cwd, None, &[]);
                let path = dir.write("run.sh", &script)?;
                let log = dir.create("guest.log")?;
                let mut c = match &self.opts.lcm {
                    // The caller's own private namespace (see LcmNet::Shared).
                    LcmNet::Shared { .. } => Command::new("/bin/sh"),
                    LcmNet::Own => {
                        let mut c = Command::new("unshare");
                        c.arg("--net");
                        // SAFETY: getuid has no failure mode.
                        if unsafe { libc::getuid() } != 0 {
                            c.arg("--map-root-user");
                        }
                        c.arg("/bin/sh");
                        c
                    }
                };
                c.arg(&path)
                    .stdin(Stdio::null())
                    .stdout(log.try_clone().map_err(|e| Error::io("guest.log", e))?)
                    .stderr(log);
                if let Some(p) = self.opts.rt_priority {
                    set_fifo(&mut c, p);
                }
                let ended = run_with_timeout(c, "unshare --net", self.opts.timeout)?;
                (ended, "native vcan namespace", "guest.log")
            }
            Kind::Uml {
                kernel,
                modules,
                shim,
            } => {
                let extra: &[(&str, &str)] = if shim.is_some() { &[NO_AVX512] } else { &[] };
                let script = self.script(&dir, cmd, &cwd, Some(modules), extra);
                let init = dir.write("init.sh", &script)?;
                std::fs::set_permissions(
                    &init,
                    std::os::unix::fs::PermissionsExt::from_mode(0o755),
                )
                .map_err(|e| Error::io("chmod init.sh", e))?;
                let console = dir.create("console.log")?;
                let mem_dir = memory_dir();
                let mem_path = mem_dir
                    .as_ref()
                    .map_or_else(|| dir.path().to_path_buf(), |d| d.path().to_path_buf());
                let mut c = Command::new(kernel);
                c.arg("root=/dev/root")
                    .arg("rootfstype=hostfs")
                    .arg("rw")
                    .arg(format!("init={}", init.display()))
                    .arg(format!("mem={}M", self.opts.mem_mib))
                    .arg("con=null")
                    .arg("con0=fd:0,fd:1")
                    .arg(format!("uml_dir={}", dir.path().display()))
                    .arg("umid=hil-vcan");
                if let LcmNet::Shared { tap } = &self.opts.lcm {
                    c.arg(format!("vec0:transport=tap,ifname={tap}"));
                }
                c.env_clear()
                    .env("PATH", "/usr/sbin:/usr/bin:/sbin:/bin")
                    .env("TMPDIR", &mem_path)
                    .stdin(Stdio::null())
                    .stdout(
                        console
                            .try_clone()
                            .map_err(|e| Error::io("console.log", e))?,
                    )
                    .stderr(console);
                if let Some((_, so)) = shim {
                    c.env("LD_PRELOAD", so);
                }
                steal_cpu = pin_to_one_cpu(&mut c);
                if steal_cpu.is_some() {
                    steal0 = steal_time(steal_cpu);
                }
                // A FIFO guest runs with the host's RT throttling off (see RtThrottleOff).
                let _unthrottled = self.opts.rt_priority.and_then(|p| {
                    set_fifo(&mut c, p);
                    RtThrottleOff::acquire()
                });
                dir.write("boot.sh", &boot_line(&c))?;
                let ended = run_with_timeout(c, "linux.uml", self.opts.timeout)?;
                (ended, "UML guest", "console.log")
            }
        };
        let total = t0.elapsed();
        let steal = steal0
            .zip(steal_time(steal_cpu))
            .map(|(a, b)| b.saturating_sub(a));
        if let Ended::TimedOut = ended {
            return Err(dir.keep_timeout(env, self.opts.timeout));
        }
        let setup = std::fs::read_to_string(dir.path().join("started"))
            .ok()
            .and_then(|s| s.trim().parse::<f64>().ok())
            .and_then(|t| {
                let start = wall0.duration_since(UNIX_EPOCH).ok()?.as_secs_f64();
                (t >= start).then(|| Duration::from_secs_f64(t - start))
            });
        // Say what the guest script saw, next to the kernel's view.
        let guest = (log != "guest.log").then(|| dir.tail("guest.log", 2000));
        match dir.collect(env, log) {
            Ok(out) => Ok((
                out,
                RunTimes {
                    setup,
                    total,
                    steal,
                },
            )),
            Err(Error::NoStatus {
                env,
                mut detail,
                dir,
            }) => {
                if let Some(g) = guest {
                    detail.push_str("\nend of guest.log:\n");
                    detail.push_str(&g);
                }
                Err(Error::NoStatus { env, detail, dir })
            }
            Err(e) => Err(e),
        }
    }

    /// The run script: guest set-up when `modules` is given, then interfaces, then the command.
    fn script(
        &self,
        dir: &RunDir,
        cmd: &Cmd,
        cwd: &Path,
        modules: Option<&PathBuf>,
        extra_env: &[(&str, &str)],
    ) -> Vec<u8> {
        let d = dir.path();
        let mut s =
            b"#!/bin/sh\n# Generated by hil_tests::vcan for one run; see its module docs.\n"
                .to_vec();
        s.extend_from_slice(b"fail() { echo \"harness: $*\"; ");
        if modules.is_some() {
            s.extend_from_slice(b"sync; poweroff -f; echo o > /proc/sysrq-trigger; ");
        }
        s.extend_from_slice(b"exit 1; }\n");
        if modules.is_some() {
            // PID 1's output goes to a hostfs file: more reliable than the console.
            s.extend_from_slice(b"exec >>");
            s.extend(quote(d.join("guest.log")));
            s.extend_from_slice(b" 2>&1\n");
        }
        s.extend_from_slice(b"set -x\n");
        if let Some(m) = modules {
            s.extend_from_slice(
                b"export PATH=/usr/sbin:/usr/bin:/sbin:/bin\n\
                  mount -t proc proc /proc || fail mount /proc\n\
                  mount -t sysfs sysfs /sys || fail mount /sys\n\
                  mountpoint -q /dev || mount -t devtmpfs devtmpfs /dev || fail mount /dev\n\
                  mkdir -p /dev/pts /dev/shm\n\
                  mount -t devpts devpts /dev/pts || fail mount /dev/pts\n\
                  mount -t tmpfs tmpfs /dev/shm || fail mount /dev/shm\n\
                  echo -1 > /proc/sys/kernel/sched_rt_runtime_us || fail rt throttling\n",
            );
            for module in MODULES {
                let p = quote(m.join(module));
                s.extend_from_slice(b"insmod ");
                s.extend(p.iter().copied());
                s.extend_from_slice(b" || fail insmod ");
                s.extend(p);
                s.push(b'\n');
            }
        }
        match (&self.opts.lcm, modules) {
            (LcmNet::Own, _) => {
                s.extend_from_slice(LO_MULTICAST_SETUP.as_bytes());
                s.extend_from_slice(b" || fail loopback multicast\n");
            }
            (LcmNet::Shared { .. }, Some(_)) => s.extend_from_slice(
                format!(
                    "ip link set lo up && ip addr add {LINK_GUEST_ADDR} dev vec0 && \
                     ip link set vec0 up && ip route add 224.0.0.0/4 dev vec0 \
                     || fail lcm link vec0\n"
                )
                .as_bytes(),
            ),
            // Natively the caller's namespace already routes its multicast.
            (LcmNet::Shared { .. }, None) => {}
        }
        let mtu = if self.opts.fd { 72 } else { 16 };
        for name in &self.opts.interfaces {
            // Names are validated to [A-Za-z0-9_-], so they need no quoting.
            s.extend_from_slice(
                format!(
                    "ip link add dev {name} type vcan && ip link set {name} mtu {mtu} && \
                     ip link set {name} up || fail vcan {name}\n"
                )
                .as_bytes(),
            );
        }
        s.extend_from_slice(b"set +x\ndate +%s.%N >");
        s.extend(quote(d.join("started")));
        s.push(b'\n');
        s.extend(run_lines(cmd, cwd, d, extra_env));
        if modules.is_some() {
            s.extend_from_slice(b"sync\npoweroff -f\necho o > /proc/sysrq-trigger\n");
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_options_are_named() {
        let cases = [
            (
                VcanOptions {
                    interfaces: vec![],
                    ..Default::default()
                },
                "interfaces",
            ),
            (
                VcanOptions {
                    interfaces: vec!["vcan0; reboot".into()],
                    ..Default::default()
                },
                "interfaces",
            ),
            (
                VcanOptions {
                    interfaces: vec!["vcan0".into(), "vcan0".into()],
                    ..Default::default()
                },
                "interfaces",
            ),
            (
                VcanOptions {
                    mem_mib: 8,
                    ..Default::default()
                },
                "mem_mib",
            ),
            (
                VcanOptions {
                    timeout: Duration::ZERO,
                    ..Default::default()
                },
                "timeout",
            ),
        ];
        for (opts, field) in cases {
            match VcanEnv::new(opts) {
                Err(Error::InvalidOption { field: f, .. }) => assert_eq!(f, field),
                other => panic!("expected InvalidOption({field}), got {other:?}"),
            }
        }
    }

    #[test]
    fn missing_backends_give_an_error_naming_setup_sh() {
        let no_kernel = VcanEnv::new(VcanOptions {
            backend: Backend::Uml,
            uml_kernel: Some("/nonexistent/linux.uml".into()),
            ..Default::default()
        });
        match no_kernel {
            Err(e @ Error::Unavailable { .. }) => {
                let msg = e.to_string();
                assert!(msg.contains("scripts/setup.sh"), "{msg}");
                assert!(msg.contains("/nonexistent/linux.uml"), "{msg}");
            }
            other => panic!("expected Unavailable, got {other:?}"),
        }
        let native = VcanEnv::new(VcanOptions {
            backend: Backend::Native,
            ..Default::default()
        });
        match (host_has_vcan(), native) {
            (true, Ok(env)) => assert_eq!(env.backend_name(), "native"),
            (false, Err(e @ Error::Unavailable { .. })) => {
                assert!(e.to_string().contains("scripts/setup.sh"), "{e}")
            }
            (has, other) => panic!("host_has_vcan={has} but native gave {other:?}"),
        }
    }

    #[test]
    fn native_backend_runs_in_a_namespace_or_reports_the_failed_step() {
        // Forced native even where the host lacks vcan: set-up must then fail cleanly, naming
        // the step, instead of running the command without interfaces.
        let env = VcanEnv {
            opts: VcanOptions {
                interfaces: vec!["vcan0".into()],
                timeout: Duration::from_secs(20),
                ..Default::default()
            },
            kind: Kind::Native,
        };
        let r = env.run(&Cmd::shell("cat /sys/class/net/vcan0/mtu; ip route show"));
        match (host_has_vcan(), r) {
            (true, Ok(out)) => {
                assert!(out.success(), "{out:?}");
                assert!(out.stdout_str().starts_with("16\n"), "{out:?}");
                assert!(out.stdout_str().contains("224.0.0.0/4 dev lo"), "{out:?}");
            }
            (false, Err(Error::NoStatus { detail, dir, .. })) => {
                assert!(detail.contains("harness: vcan vcan0"), "{detail}");
                std::fs::remove_dir_all(dir).ok();
            }
            (has, other) => panic!("host_has_vcan={has}, got {other:?}"),
        }
    }

    #[test]
    fn a_shared_lcm_link_routes_multicast_over_vec0_and_the_host_side_over_its_tap() {
        let env = VcanEnv {
            opts: VcanOptions {
                lcm: LcmNet::Shared {
                    tap: "hiltap0".into(),
                },
                ..Default::default()
            },
            kind: Kind::Native,
        };
        let dir = RunDir::new("hil-vcan-test-").unwrap();
        let m = PathBuf::from("/mods");
        let s = env.script(&dir, &Cmd::new("/bin/true"), Path::new("/"), Some(&m), &[]);
        let s = String::from_utf8(s).unwrap();
        assert!(
            s.contains("ip addr add 169.254.76.2/24 dev vec0")
                && s.contains("ip route add 224.0.0.0/4 dev vec0"),
            "{s}"
        );
        // The guest's multicast goes over the link only, not to its own lo.
        assert!(!s.contains("224.0.0.0/4 dev lo"), "{s}");
        assert!(s.find("dev vec0").unwrap() < s.find("'/bin/true'").unwrap());
        let host = link_host_setup("hiltap0");
        assert!(
            host.contains("ip tuntap add hiltap0 mode tap")
                && host.contains("ip addr add 169.254.76.1/24 dev hiltap0")
                && host.contains("ip route add 224.0.0.0/4 dev hiltap0"),
            "{host}"
        );
        // A tap name that would need quoting is refused, naming the field.
        let bad = VcanEnv::new(VcanOptions {
            lcm: LcmNet::Shared {
                tap: "tap0; reboot".into(),
            },
            ..Default::default()
        });
        assert!(
            matches!(bad, Err(Error::InvalidOption { field: "lcm", .. })),
            "{bad:?}"
        );
    }

    #[test]
    fn guest_script_sets_up_interfaces_in_order() {
        let env = VcanEnv {
            opts: VcanOptions {
                interfaces: vec!["vcan0".into(), "can_b".into()],
                fd: true,
                ..Default::default()
            },
            kind: Kind::Native,
        };
        let dir = RunDir::new("hil-vcan-test-").unwrap();
        let m = PathBuf::from("/mods");
        let s = env.script(&dir, &Cmd::new("/bin/true"), Path::new("/"), Some(&m), &[]);
        let s = String::from_utf8(s).unwrap();
        let pos = |needle: &str| {
            s.find(needle)
                .unwrap_or_else(|| panic!("{needle:?} missing in\n{s}"))
        };
        assert!(pos("net/can/can.ko") < pos("net/can/can-raw.ko"));
        assert!(pos("can-raw.ko") < pos("dev/can-dev.ko"));
        assert!(pos("can-dev.ko") < pos("can/vcan.ko"));
        assert!(pos("vcan.ko") < pos("ip link add dev vcan0"));
        assert!(pos("ip link set vcan0 mtu 72") < pos("ip link add dev can_b"));
        assert!(pos("224.0.0.0/4 dev lo") < pos("'/bin/true'"));
        assert!(pos("'/bin/true'") < pos("poweroff -f\necho o"));
    }
}
