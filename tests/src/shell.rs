//! POSIX `sh` script generation: quoting, and the part of a run script that starts a [`Cmd`]
//! with its output captured to files.

use std::ffi::OsStr;
use std::os::unix::ffi::OsStrExt;
use std::path::Path;

use crate::Cmd;

/// Environment every harness command starts from (see [`Cmd`]).
pub(crate) const BASE_ENV: &[(&str, &str)] = &[
    (
        "PATH",
        "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin",
    ),
    ("HOME", "/root"),
    ("RUST_BACKTRACE", "1"),
];

/// Appends `s` single-quoted, so `sh` reads it back byte for byte.
pub(crate) fn quote_into(out: &mut Vec<u8>, s: &OsStr) {
    out.push(b'\'');
    for &b in s.as_bytes() {
        if b == b'\'' {
            out.extend_from_slice(b"'\\''");
        } else {
            out.push(b);
        }
    }
    out.push(b'\'');
}

pub(crate) fn quote(s: impl AsRef<OsStr>) -> Vec<u8> {
    let mut out = Vec::new();
    quote_into(&mut out, s.as_ref());
    out
}

/// Script lines that run `cmd` in `cwd` with a clean environment (plus `extra_env`), its
/// stdout/stderr/exit status written to `stdout`, `stderr`, `status` in `dir`.
///
/// The status is written through a temporary file and renamed, so a reader that sees `status`
/// sees all of it.
pub(crate) fn run_lines(cmd: &Cmd, cwd: &Path, dir: &Path, extra_env: &[(&str, &str)]) -> Vec<u8> {
    let mut s = Vec::new();
    let file = |name: &str| quote(dir.join(name));
    s.extend_from_slice(b"cd ");
    s.extend(quote(cwd));
    s.extend_from_slice(b" && env -i");
    let vars = BASE_ENV
        .iter()
        .chain(extra_env)
        .map(|(k, v)| (OsStr::new(k), OsStr::new(v)))
        .chain(cmd.env.iter().map(|(k, v)| (k.as_os_str(), v.as_os_str())));
    for (k, v) in vars {
        let mut kv = k.to_os_string();
        kv.push("=");
        kv.push(v);
        s.push(b' ');
        quote_into(&mut s, &kv);
    }
    s.push(b' ');
    quote_into(&mut s, cmd.program.as_os_str());
    for a in &cmd.args {
        s.push(b' ');
        quote_into(&mut s, a);
    }
    s.extend_from_slice(b" </dev/null >");
    s.extend(file("stdout"));
    s.extend_from_slice(b" 2>");
    s.extend(file("stderr"));
    s.extend_from_slice(b"\necho $? >");
    s.extend(file("status.tmp"));
    s.extend_from_slice(b"\nmv ");
    s.extend(file("status.tmp"));
    s.push(b' ');
    s.extend(file("status"));
    s.push(b'\n');
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::process::Command;

    #[test]
    fn quoting_survives_sh() {
        let tricky = "a b'c\"d$e`f\\g\nh";
        let mut script = b"printf %s ".to_vec();
        script.extend(quote(tricky));
        let out = Command::new("/bin/sh")
            .arg("-c")
            .arg(OsStr::from_bytes(&script))
            .output()
            .unwrap();
        assert_eq!(out.stdout, tricky.as_bytes());
    }

    #[test]
    fn run_lines_capture_output_status_and_env() {
        let dir = tempfile::tempdir().unwrap();
        let cmd = Cmd::shell("echo out; echo err >&2; echo \"$FOO|$HOME|$(pwd)\"; exit 7")
            .env("FOO", "it's");
        let script = run_lines(&cmd, Path::new("/"), dir.path(), &[("BAR", "1")]);
        let st = Command::new("/bin/sh")
            .arg("-c")
            .arg(OsStr::from_bytes(&script))
            .status()
            .unwrap();
        assert!(st.success());
        let read = |n: &str| std::fs::read_to_string(dir.path().join(n)).unwrap();
        assert_eq!(read("stdout"), "out\nit's|/root|/\n");
        assert_eq!(read("stderr"), "err\n");
        assert_eq!(read("status"), "7\n");
    }
}
