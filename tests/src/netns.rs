//! A fresh network namespace for host-side LCM tests.
//!
//! [`run`] starts a command under `unshare --net` (plus `--map-root-user` when not root) after
//! bringing `lo` up and adding the route `224.0.0.0/4 dev lo`, so LCM's UDP multicast
//! (`udpm://239.255.76.67:7667?ttl=0`) works and stays on loopback: the namespace has no other
//! interface, so nothing can leave the machine, and tests running in parallel in different
//! namespaces cannot hear each other.
//!
//! The namespace set-up is `netns_reexec`'s, the one the udpm tests that re-run themselves use.
//!
//! [`command`] gives the same thing as a [`std::process::Command`] for callers that want to
//! drive the child themselves (stream its output, send it signals).
//!
//! Logs: each [`run`] uses a temporary directory (`hil-netns-*` under `$TMPDIR`) holding the
//! script (`run.sh`), the command's `stdout`, `stderr` and `status`, and `harness.log` (what
//! `unshare` and `ip` printed). It is deleted afterwards unless the run failed in the harness
//! or `HIL_KEEP_RUNS=1` is set; errors name it.

use std::ffi::OsStr;
use std::os::unix::ffi::OsStrExt;
use std::process::{Command, Stdio};
use std::time::Duration;

use crate::proc::{Ended, run_with_timeout};
use crate::rundir::RunDir;
use crate::shell::{BASE_ENV, run_lines};
use crate::{Cmd, Error, Output, Result};

/// Shell lines that give a fresh namespace working loopback multicast.
pub(crate) use netns_reexec::LO_MULTICAST_SETUP;
use netns_reexec::unshare;

/// Runs `cmd` in a fresh network namespace; the namespace and every process are gone when it
/// returns. A `cmd` still running at `timeout` is killed and gives [`Error::Timeout`].
pub fn run(cmd: &Cmd, timeout: Duration) -> Result<Output> {
    let dir = RunDir::new("hil-netns-")?;
    let cwd = match &cmd.cwd {
        Some(c) => c.clone(),
        None => std::env::current_dir().map_err(|e| Error::io("reading current dir", e))?,
    };
    let mut script = format!("set -e\n{LO_MULTICAST_SETUP}\nset +e\n").into_bytes();
    script.extend(run_lines(cmd, &cwd, dir.path(), &[]));
    let script_path = dir.write("run.sh", &script)?;
    let log = dir.create("harness.log")?;
    let mut c = unshare();
    c.arg("/bin/sh")
        .arg(&script_path)
        .stdin(Stdio::null())
        .stdout(log.try_clone().map_err(|e| Error::io("harness.log", e))?)
        .stderr(log);
    match run_with_timeout(c, "unshare --net", timeout)? {
        Ended::TimedOut => Err(dir.keep_timeout("network namespace", timeout)),
        Ended::Exited(_) => dir.collect("network namespace", "harness.log"),
    }
}

/// A [`Command`] that runs `cmd` in a fresh network namespace with loopback multicast, with the
/// same clean environment as [`run`]. The caller spawns and reaps it.
pub fn command(cmd: &Cmd) -> Command {
    let mut c = unshare();
    let mut line = format!("{LO_MULTICAST_SETUP} && exec ").into_bytes();
    line.extend(crate::shell::quote(&cmd.program));
    line.extend_from_slice(b" \"$@\"");
    c.arg("/bin/sh")
        .arg("-c")
        .arg(OsStr::from_bytes(&line))
        .arg("sh")
        .args(&cmd.args)
        .env_clear()
        .envs(BASE_ENV.iter().copied())
        .envs(cmd.env.iter().map(|(k, v)| (k, v)));
    if let Some(cwd) = &cmd.cwd {
        c.current_dir(cwd);
    }
    c
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn namespace_has_only_lo_with_the_multicast_route() {
        let out = run(
            &Cmd::shell("ip -o link show | wc -l; ip route show"),
            Duration::from_secs(20),
        )
        .unwrap();
        assert!(out.success(), "{out:?}");
        let text = out.stdout_str();
        let mut lines = text.lines();
        assert_eq!(lines.next(), Some("1"), "only lo expected: {text}");
        assert!(text.contains("224.0.0.0/4 dev lo"), "{text}");
    }

    #[test]
    fn command_form_runs_with_args_and_env() {
        let cmd = Cmd::new("/bin/sh")
            .args(["-c", "echo \"$1 $X\"; ip route show", "sh", "hello"])
            .env("X", "there");
        let out = command(&cmd).output().unwrap();
        assert!(out.status.success(), "{out:?}");
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(text.starts_with("hello there\n"), "{text}");
        assert!(text.contains("224.0.0.0/4 dev lo"), "{text}");
    }
}
