//! The per-run directory: script, captured output, logs; kept for debugging when a run fails.

use std::fs::File;
use std::path::{Path, PathBuf};
use std::time::Duration;

use crate::{Error, Output, Result};

pub(crate) struct RunDir {
    dir: Option<tempfile::TempDir>,
    path: PathBuf,
}

/// `HIL_KEEP_RUNS=1` keeps every run directory, not only failed ones.
fn keep_all() -> bool {
    std::env::var_os("HIL_KEEP_RUNS").is_some_and(|v| v == "1")
}

impl RunDir {
    pub(crate) fn new(prefix: &str) -> Result<Self> {
        let dir = tempfile::Builder::new()
            .prefix(prefix)
            .tempdir()
            .map_err(|e| Error::io("creating a run directory in $TMPDIR", e))?;
        let path = dir.path().to_path_buf();
        let mut rd = Self {
            dir: Some(dir),
            path,
        };
        if keep_all() {
            rd.keep();
        }
        Ok(rd)
    }

    pub(crate) fn path(&self) -> &Path {
        &self.path
    }

    /// Stops the directory from being deleted; returns its path.
    pub(crate) fn keep(&mut self) -> PathBuf {
        if let Some(d) = self.dir.take() {
            let _ = d.keep();
        }
        self.path.clone()
    }

    pub(crate) fn write(&self, name: &str, bytes: &[u8]) -> Result<PathBuf> {
        let p = self.path.join(name);
        std::fs::write(&p, bytes).map_err(|e| Error::io(format!("writing {}", p.display()), e))?;
        Ok(p)
    }

    pub(crate) fn create(&self, name: &str) -> Result<File> {
        let p = self.path.join(name);
        File::create(&p).map_err(|e| Error::io(format!("creating {}", p.display()), e))
    }

    fn read(&self, name: &str) -> Result<Vec<u8>> {
        let p = self.path.join(name);
        std::fs::read(&p).map_err(|e| Error::io(format!("reading {}", p.display()), e))
    }

    /// Last `max` bytes of a log file, for error messages.
    pub(crate) fn tail(&self, name: &str, max: usize) -> String {
        let bytes = std::fs::read(self.path.join(name)).unwrap_or_default();
        let start = bytes.len().saturating_sub(max);
        String::from_utf8_lossy(&bytes[start..]).into_owned()
    }

    pub(crate) fn keep_timeout(mut self, env: &'static str, timeout: Duration) -> Error {
        Error::Timeout {
            env,
            timeout_s: timeout.as_secs_f64(),
            dir: self.keep(),
        }
    }

    /// Reads the command's `status`, `stdout` and `stderr`; without a status the directory is
    /// kept and the error quotes the end of `log`.
    pub(crate) fn collect(mut self, env: &'static str, log: &str) -> Result<Output> {
        let status = match std::fs::read_to_string(self.path.join("status")) {
            Ok(s) => s.trim().parse::<i32>().ok(),
            Err(_) => None,
        };
        let Some(status) = status else {
            let detail = format!(
                "no valid 'status' file; end of {log}:\n{}",
                self.tail(log, 3000)
            );
            return Err(Error::NoStatus {
                env,
                detail,
                dir: self.keep(),
            });
        };
        Ok(Output {
            status,
            stdout: self.read("stdout")?,
            stderr: self.read("stderr")?,
        })
    }
}
