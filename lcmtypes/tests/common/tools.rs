//! Running the real LCM tools from tests. A missing tool fails the test (never a skip).

use std::path::{Path, PathBuf};
use std::process::Command;

pub fn crate_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The `.lcm` files of both packages: the contract and the conformance types.
pub fn lcm_files() -> Vec<PathBuf> {
    let mut v = Vec::new();
    for dir in ["lcm", "tests/lcm"] {
        let mut found: Vec<PathBuf> = std::fs::read_dir(crate_dir().join(dir))
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.extension().is_some_and(|x| x == "lcm"))
            .collect();
        found.sort();
        v.extend(found);
    }
    v
}

/// Fails with the set-up hint when `what` is absent.
pub fn require(what: &str) {
    let present = if what.starts_with('/') {
        Path::new(what).exists()
    } else {
        Command::new("sh")
            .args(["-c", &format!("command -v {what}")])
            .output()
            .is_ok_and(|o| o.status.success())
    };
    assert!(
        present,
        "required tool `{what}` is missing: run scripts/setup.sh (installs liblcm-dev, liblcm-bin, liblcm-java, libjchart2d-java, a JDK)"
    );
}

/// Runs a command to success, returning stdout; panics with its stderr otherwise.
pub fn run(cmd: &mut Command) -> Vec<u8> {
    let out = cmd
        .output()
        .unwrap_or_else(|e| panic!("cannot start {cmd:?}: {e}"));
    assert!(
        out.status.success(),
        "{cmd:?} failed ({}):\n{}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out.stdout
}

/// Records exchanged with the C and Java programs: u32 type index, u32 length, the bytes
/// (little-endian lengths; the payload is LCM's big-endian encoding).
pub fn write_records(recs: &[(u32, Vec<u8>)]) -> Vec<u8> {
    let mut out = Vec::new();
    for (t, b) in recs {
        out.extend(t.to_le_bytes());
        out.extend((b.len() as u32).to_le_bytes());
        out.extend(b);
    }
    out
}

pub fn read_records(mut bytes: &[u8]) -> Vec<(u32, Vec<u8>)> {
    let mut out = Vec::new();
    while !bytes.is_empty() {
        let t = u32::from_le_bytes(bytes[..4].try_into().unwrap());
        let n = u32::from_le_bytes(bytes[4..8].try_into().unwrap()) as usize;
        out.push((t, bytes[8..8 + n].to_vec()));
        bytes = &bytes[8 + n..];
    }
    out
}
