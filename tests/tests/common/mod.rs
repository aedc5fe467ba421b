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

/// Builds `package`'s binary `bin` in the profile of `beside` (a binary of this test's build,
/// e.g. `env!("CARGO_BIN_EXE_test-master")`), so guest programs and the test match; returns
/// the binary's path next to `beside`.
pub fn build_sibling(beside: &str, package: &str, bin: &str) -> std::path::PathBuf {
    let dir = std::path::Path::new(beside)
        .parent()
        .unwrap_or_else(|| panic!("{beside} has no directory"));
    let profile = dir.file_name().and_then(|p| p.to_str()).unwrap_or("debug");
    let mut c = std::process::Command::new(option_env!("CARGO").unwrap_or("cargo"));
    c.current_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/.."))
        .args(["build", "-p", package, "--bin", bin]);
    match profile {
        "debug" => {}
        "release" => {
            c.arg("--release");
        }
        p => {
            c.args(["--profile", p]);
        }
    }
    let out = c.output().expect("running cargo build");
    assert!(
        out.status.success(),
        "cargo build -p {package} --bin {bin} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let path = dir.join(bin);
    assert!(path.is_file(), "{} missing after the build", path.display());
    path
}
