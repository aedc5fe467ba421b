//! Shared helpers of the harness tests.

#![allow(dead_code)]

use hil_tests::vcan::{VcanEnv, VcanOptions};
use hil_tests::{Cmd, Output};

/// A vcan machine, or a test failure saying why there is none (never a silent pass).
pub fn vcan(opts: VcanOptions) -> VcanEnv {
    VcanEnv::new(opts).unwrap_or_else(|e| panic!("vcan harness unavailable: {e}"))
}

/// Runs `cmd`, fails the test with the captured output unless it exits 0, returns stdout.
pub fn run_ok(env: &VcanEnv, cmd: &Cmd, what: &str) -> String {
    let (out, times) = env
        .run_timed(cmd)
        .unwrap_or_else(|e| panic!("{what}: harness error: {e}"));
    eprintln!(
        "{what}: backend={} setup={:?} total={:.2?} host steal={:.2?}",
        env.backend_name(),
        times.setup,
        times.total,
        times.steal
    );
    assert_success(&out, what);
    out.stdout_str()
}

pub fn assert_success(out: &Output, what: &str) {
    assert!(
        out.success(),
        "{what}: exit {}\n--- stdout\n{}\n--- stderr\n{}",
        out.status,
        out.stdout_str(),
        out.stderr_str()
    );
}

/// The value of `key=` in a `key=value ...` line.
pub fn field<'a>(line: &'a str, key: &str) -> Option<&'a str> {
    line.split_whitespace()
        .find_map(|kv| kv.strip_prefix(key)?.strip_prefix('='))
}

/// Quotes a path for a `sh -c` script.
pub fn q(s: &str) -> String {
    format!("'{}'", s.replace('\'', "'\\''"))
}
