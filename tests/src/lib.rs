//! Cross-process integration tests and the bench runner.
//!
//! The library half is the test harness the integration tests in `tests/tests/` (and later the
//! bench) use to run host-built binaries where SocketCAN and LCM can work without touching the
//! machine's real network:
//!
//! - [`vcan`]: a machine with vcan interfaces (`vcan0`, `vcan1`, ...), natively inside a fresh
//!   network namespace when the host kernel has vcan, otherwise inside a User-Mode Linux guest
//!   that boots the host filesystem.
//! - [`netns`]: a fresh network namespace with only `lo`, carrying LCM's UDP multicast, for
//!   host-side LCM tests.
//!
//! Both take a [`Cmd`] (program, arguments, environment, working directory) and give back an
//! [`Output`]. The probe binaries in `src/bin/` are what the tests run inside; [`sections`]
//! splits a guest run's stdout back into the programs it ran.

pub mod bench;
pub mod floor;
pub mod netns;
mod proc;
pub mod report;
mod rundir;
pub mod sections;
mod shell;
pub mod vcan;

use std::ffi::{OsStr, OsString};
use std::path::{Path, PathBuf};

/// A command to run inside a harness environment.
///
/// Unlike [`std::process::Command`] it can be turned into a shell script for a guest, so it
/// holds only plain data. The program starts with a clean environment: `PATH`, `HOME`,
/// `RUST_BACKTRACE=1` and the variables given with [`Cmd::env`], nothing inherited, so that a
/// native run and a guest run see the same thing.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Cmd {
    pub program: PathBuf,
    pub args: Vec<OsString>,
    pub env: Vec<(OsString, OsString)>,
    /// Working directory; `None` means the caller's current directory at run time.
    pub cwd: Option<PathBuf>,
}

impl Cmd {
    pub fn new(program: impl AsRef<Path>) -> Self {
        Self {
            program: program.as_ref().to_path_buf(),
            args: Vec::new(),
            env: Vec::new(),
            cwd: None,
        }
    }

    /// `sh -c script`: the way to run several processes in one environment.
    pub fn shell(script: &str) -> Self {
        Self::new("/bin/sh").arg("-c").arg(script)
    }

    pub fn arg(mut self, arg: impl AsRef<OsStr>) -> Self {
        self.args.push(arg.as_ref().to_os_string());
        self
    }

    pub fn args<I, S>(mut self, args: I) -> Self
    where
        I: IntoIterator<Item = S>,
        S: AsRef<OsStr>,
    {
        self.args
            .extend(args.into_iter().map(|a| a.as_ref().to_os_string()));
        self
    }

    pub fn env(mut self, key: impl AsRef<OsStr>, value: impl AsRef<OsStr>) -> Self {
        self.env
            .push((key.as_ref().to_os_string(), value.as_ref().to_os_string()));
        self
    }

    pub fn current_dir(mut self, dir: impl AsRef<Path>) -> Self {
        self.cwd = Some(dir.as_ref().to_path_buf());
        self
    }
}

/// What a finished [`Cmd`] left behind.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Output {
    /// Exit code as a shell reports it: 0..=255, or 128 + n when killed by signal n.
    pub status: i32,
    pub stdout: Vec<u8>,
    pub stderr: Vec<u8>,
}

impl Output {
    pub fn success(&self) -> bool {
        self.status == 0
    }

    pub fn stdout_str(&self) -> String {
        String::from_utf8_lossy(&self.stdout).into_owned()
    }

    pub fn stderr_str(&self) -> String {
        String::from_utf8_lossy(&self.stderr).into_owned()
    }
}

/// Errors of the harness itself (not of the command, whose failure is an [`Output`] status).
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Neither native vcan nor a usable User-Mode Linux kernel was found.
    #[error(
        "no vcan available: {reason}. Run scripts/setup.sh (installs user-mode-linux, kmod, \
         can-utils, iproute2) or load the vcan module on the host"
    )]
    Unavailable { reason: String },
    #[error("{what}: {source}")]
    Io {
        what: String,
        #[source]
        source: std::io::Error,
    },
    /// The environment was killed at its hard timeout; the logs were kept in `dir`.
    #[error("{env} did not finish within {timeout_s:.1} s and was killed; logs kept in {dir}")]
    Timeout {
        env: &'static str,
        timeout_s: f64,
        dir: PathBuf,
    },
    /// The environment ended without recording the command's status.
    #[error("{env} ended without running the command to completion: {detail}; logs kept in {dir}")]
    NoStatus {
        env: &'static str,
        detail: String,
        dir: PathBuf,
    },
    #[error("invalid option {field}: {detail}")]
    InvalidOption { field: &'static str, detail: String },
}

impl Error {
    fn io(what: impl Into<String>, source: std::io::Error) -> Self {
        Error::Io {
            what: what.into(),
            source,
        }
    }
}

pub type Result<T, E = Error> = std::result::Result<T, E>;
