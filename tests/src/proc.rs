//! Running a host process tree with a hard timeout and no orphans.
//!
//! The child is made leader of a new process group; everything it forks (UML's helper and
//! guest processes, `unshare`'s child) stays in that group unless it moves itself, so one
//! `kill(-pgid, SIGKILL)` ends the whole tree, on timeout and again after a normal exit to
//! catch stragglers.

use std::os::unix::process::CommandExt;
use std::process::{Child, Command, ExitStatus};
use std::thread::sleep;
use std::time::{Duration, Instant};

use crate::{Error, Result};

pub(crate) enum Ended {
    Exited(ExitStatus),
    TimedOut,
}

/// Kills the child's process group when dropped (also on panic in the caller).
struct Group(Child);

impl Drop for Group {
    fn drop(&mut self) {
        let pgid = self.0.id();
        kill_group(pgid);
        let _ = self.0.kill();
        let _ = self.0.wait();
        // SIGKILL is delivered asynchronously; give the members a moment to die so that the
        // caller can rely on a dead tree when this returns.
        let deadline = Instant::now() + Duration::from_secs(2);
        while !live_group_members(pgid).is_empty() && Instant::now() < deadline {
            kill_group(pgid);
            sleep(Duration::from_millis(5));
        }
    }
}

fn kill_group(pgid: u32) {
    if let Ok(pgid) = libc::pid_t::try_from(pgid) {
        // SAFETY: plain syscall; a negative pid names the process group we created.
        unsafe {
            libc::kill(-pgid, libc::SIGKILL);
        }
    }
}

/// Makes `cmd` start under SCHED_FIFO at `priority` (children inherit it); spawning fails with
/// the OS error when the caller may not do that (needs root or CAP_SYS_NICE / RLIMIT_RTPRIO).
pub(crate) fn set_fifo(cmd: &mut Command, priority: u8) {
    let param = libc::sched_param {
        sched_priority: i32::from(priority),
    };
    // SAFETY: the closure only makes one async-signal-safe syscall between fork and exec.
    unsafe {
        cmd.pre_exec(move || {
            if libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) == 0 {
                Ok(())
            } else {
                Err(std::io::Error::last_os_error())
            }
        });
    }
}

/// The host's RT throttling: SCHED_FIFO tasks may use this many us of every
/// `sched_rt_period_us` (950 000 of 1 000 000 by default), -1 = unlimited.
const RT_RUNTIME: &str = "/proc/sys/kernel/sched_rt_runtime_us";
/// The value found before the first [`RtThrottleOff`]; kept on disk so that a run killed
/// before restoring it lets the next one restore the original, not its own -1.
const RT_RUNTIME_SAVED: &str = "/run/hil-vcan-sched_rt_runtime_us";

/// Turns the host's RT throttling off while it lives (for a SCHED_FIFO UML guest), and back
/// to its old value when the last guard of this process drops.
///
/// Why: a FIFO task that keeps its CPU busy is stopped for the last 50 ms of every second
/// (RT throttling's 950 ms / 1 s). A busy guest then froze for 40-50 ms once a second: in
/// bench_hil the bridge missed 3.9-5.2 % of its slots with 52-53 ms SYNC gaps; with the
/// throttling off, 0.27 % and 1.6 ms (2026-12-13, same host). The guest is pinned to one
/// CPU, so the host keeps the others; the kernel's fair server still gives ordinary tasks
/// queued on that CPU their share.
pub(crate) struct RtThrottleOff(());

/// (guards alive in this process, value to restore)
static THROTTLE: std::sync::Mutex<(usize, Option<String>)> = std::sync::Mutex::new((0, None));

impl RtThrottleOff {
    /// `None` when the setting cannot be changed (not root, no such file): the guest then
    /// runs throttled, as before.
    pub(crate) fn acquire() -> Option<Self> {
        let mut g = THROTTLE.lock().unwrap_or_else(|e| e.into_inner());
        if g.0 == 0 {
            let now = std::fs::read_to_string(RT_RUNTIME).ok()?.trim().to_owned();
            let orig = std::fs::read_to_string(RT_RUNTIME_SAVED)
                .map(|s| s.trim().to_owned())
                .unwrap_or(now);
            std::fs::write(RT_RUNTIME_SAVED, &orig).ok()?;
            if std::fs::write(RT_RUNTIME, "-1").is_err() {
                let _ = std::fs::remove_file(RT_RUNTIME_SAVED);
                return None;
            }
            g.1 = Some(orig);
        }
        g.0 += 1;
        Some(RtThrottleOff(()))
    }
}

impl Drop for RtThrottleOff {
    fn drop(&mut self) {
        let mut g = THROTTLE.lock().unwrap_or_else(|e| e.into_inner());
        g.0 -= 1;
        if g.0 == 0
            && let Some(orig) = g.1.take()
            && std::fs::write(RT_RUNTIME, &orig).is_ok()
        {
            let _ = std::fs::remove_file(RT_RUNTIME_SAVED);
        }
    }
}

/// Pins `cmd` (and everything it forks) to one host CPU.
///
/// For UML: each guest syscall is a ptrace stop of the guest process and a wake-up of the UML
/// kernel process. When the two sit on different vCPUs of this VM, every wake-up is a
/// cross-CPU IPI, a hypervisor exit; on one CPU a guest syscall costs ~8 us instead of ~22 us
/// (measured with a getppid loop in the guest). Concurrent guests take CPUs from the last
/// allowed one downwards, so two guests do not share one CPU when the host has two.
/// Returns the CPU chosen, `None` when the affinity could not be read (then `cmd` is unchanged).
pub(crate) fn pin_to_one_cpu(cmd: &mut Command) -> Option<usize> {
    static NEXT: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let cpus = allowed_cpus()?;
    let n = std::num::NonZeroUsize::new(cpus.len())?;
    let k = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed) % n.get();
    let cpu = cpus[cpus.len() - 1 - k];
    // SAFETY: as above.
    let mut one: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    // SAFETY: `cpu` is below CPU_SETSIZE.
    unsafe { libc::CPU_SET(cpu, &mut one) };
    // SAFETY: the closure only makes one async-signal-safe syscall between fork and exec.
    unsafe {
        cmd.pre_exec(move || {
            if libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &one) == 0 {
                Ok(())
            } else {
                Err(std::io::Error::last_os_error())
            }
        });
    }
    Some(cpu)
}

/// CPUs the calling thread may run on.
fn allowed_cpus() -> Option<Vec<usize>> {
    // SAFETY: a zeroed cpu_set_t is a valid empty set; sched_getaffinity only writes into it.
    let mut allowed: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    // SAFETY: the pointer and size describe `allowed`.
    let ok =
        unsafe { libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut allowed) }
            == 0;
    ok.then(|| {
        (0..libc::CPU_SETSIZE as usize)
            // SAFETY: `c` is below CPU_SETSIZE.
            .filter(|&c| unsafe { libc::CPU_ISSET(c, &allowed) })
            .collect()
    })
}

/// The CPU the first [`pin_to_one_cpu`] of this process picks: the last one allowed.
pub(crate) fn last_allowed_cpu() -> Option<usize> {
    allowed_cpus()?.last().copied()
}

/// Keeps the calling thread, and the threads and processes it starts from now on, off `cpu`
/// (the guest's), when another CPU is allowed. Returns whether it did.
pub(crate) fn avoid_cpu(cpu: usize) -> bool {
    let Some(cpus) = allowed_cpus() else {
        return false;
    };
    // SAFETY: as in allowed_cpus.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    let mut any = false;
    for c in cpus.into_iter().filter(|&c| c != cpu) {
        // SAFETY: `c` is below CPU_SETSIZE.
        unsafe { libc::CPU_SET(c, &mut set) };
        any = true;
    }
    // SAFETY: the pointer and size describe `set`.
    any && unsafe { libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) } == 0
}

/// Steal time of `cpu` (all CPUs for `None`) from /proc/stat: time the hypervisor ran
/// something else while this VM's vCPU wanted to run. `None` where /proc/stat lacks it.
pub(crate) fn steal_time(cpu: Option<usize>) -> Option<Duration> {
    let stat = std::fs::read_to_string("/proc/stat").ok()?;
    let name = cpu.map_or_else(|| "cpu".to_string(), |c| format!("cpu{c}"));
    let line = stat
        .lines()
        .find(|l| l.split_whitespace().next() == Some(name.as_str()))?;
    let ticks: u64 = line.split_whitespace().nth(8)?.parse().ok()?;
    // SAFETY: sysconf has no failure mode for a known name but -1, handled below.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
    (hz > 0).then(|| Duration::from_secs_f64(ticks as f64 / hz as f64))
}

/// Spawns `cmd` in a new process group and waits at most `timeout` for it.
pub(crate) fn run_with_timeout(mut cmd: Command, what: &str, timeout: Duration) -> Result<Ended> {
    cmd.process_group(0);
    let child = cmd
        .spawn()
        .map_err(|e| Error::io(format!("starting {what}"), e))?;
    let mut group = Group(child);
    let deadline = Instant::now() + timeout;
    loop {
        match group.0.try_wait() {
            Ok(Some(st)) => return Ok(Ended::Exited(st)),
            Ok(None) if Instant::now() >= deadline => return Ok(Ended::TimedOut),
            Ok(None) => sleep(Duration::from_millis(5)),
            Err(e) => return Err(Error::io(format!("waiting for {what}"), e)),
        }
    }
    // `group` drops here on every path: the whole tree is killed and reaped.
}

/// Live (not zombie) processes of process group `pgid`, from `/proc/<pid>/stat`.
pub(crate) fn live_group_members(pgid: u32) -> Vec<u32> {
    let mut live = Vec::new();
    for e in std::fs::read_dir("/proc").into_iter().flatten().flatten() {
        let Some(pid) = e.file_name().to_str().and_then(|s| s.parse::<u32>().ok()) else {
            continue;
        };
        let Ok(stat) = std::fs::read_to_string(e.path().join("stat")) else {
            continue;
        };
        // After the parenthesised command name: state ppid pgrp ...
        let Some((_, rest)) = stat.rsplit_once(')') else {
            continue;
        };
        let mut f = rest.split_whitespace();
        let state = f.next().unwrap_or("Z");
        let pgrp = f.nth(1).and_then(|s| s.parse::<u32>().ok());
        if pgrp == Some(pgid) && state != "Z" && state != "X" {
            live.push(pid);
        }
    }
    live
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn timeout_kills_the_whole_group() {
        let dir = tempfile::tempdir().unwrap();
        let pidfile = dir.path().join("pid");
        let mut cmd = Command::new("/bin/sh");
        // A background grandchild that would outlive a plain kill of the shell.
        cmd.arg("-c")
            .arg(format!("sleep 30 & echo $$ > {}; wait", pidfile.display()));
        let ended = run_with_timeout(cmd, "sleeper", Duration::from_millis(300)).unwrap();
        assert!(matches!(ended, Ended::TimedOut));
        let pgid: u32 = std::fs::read_to_string(&pidfile)
            .unwrap()
            .trim()
            .parse()
            .unwrap();
        let live = live_group_members(pgid);
        assert!(
            live.is_empty(),
            "group {pgid} survived the timeout: {live:?}"
        );
    }
}
