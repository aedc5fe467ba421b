//! A fresh network namespace for tests that use LCM's udpm multicast.
//!
//! A test that publishes on `udpm://239.255.x.y:port?ttl=0` must neither leak onto the
//! machine's real interfaces nor hear another test running at the same time. So it re-runs
//! itself: [`in_netns`] is false in the normal test run, and [`run_in_netns`] starts this same
//! test binary, filtered to that one test, under `unshare --net` after [`LO_MULTICAST_SETUP`]
//! (the namespace has only `lo`, up, with the multicast route on it), then asserts the inner
//! run passed. Inside, [`in_netns`] is true and the test body runs.
//!
//! ```no_run
//! #[test]
//! fn round_trip_over_udpm() {
//!     netns_reexec::reexec!("round_trip_over_udpm");
//!     // ... from here on, in the namespace
//! }
//! ```
//!
//! [`unshare`] and [`LO_MULTICAST_SETUP`] are also the building blocks of `hil_tests::netns`,
//! which runs other programs (not this test binary) in such a namespace.

use std::process::Command;

/// Shell lines that give a fresh namespace working loopback multicast.
pub const LO_MULTICAST_SETUP: &str = "ip link set lo up && ip route add 224.0.0.0/4 dev lo";

/// Set in the inner run to the name of the test it runs.
pub const ENV: &str = "NETNS_REEXEC_TEST";

/// `unshare --net`, plus `--map-root-user` when not root (a user namespace then grants the
/// capabilities `ip` needs inside).
pub fn unshare() -> Command {
    let mut c = Command::new("unshare");
    c.arg("--net");
    // SAFETY: getuid has no failure mode.
    if unsafe { libc::getuid() } != 0 {
        c.arg("--map-root-user");
    }
    c
}

/// True in the inner run of `test`, the one [`run_in_netns`] started.
pub fn in_netns(test: &str) -> bool {
    std::env::var(ENV).is_ok_and(|v| v == test)
}

/// Panics naming `tool` and the set-up script when it is not on PATH (tests never skip);
/// for the other tools a namespaced test runs, too.
pub fn require_tool(tool: &str) {
    let found = std::env::var_os("PATH")
        .map(|p| std::env::split_paths(&p).any(|d| d.join(tool).is_file()))
        .unwrap_or(false);
    assert!(
        found,
        "`{tool}` not found on PATH: run scripts/setup.sh (as root) to install it"
    );
}

/// Runs the test `test` of the current test binary in a fresh network namespace and panics
/// with its stdout and stderr unless exactly that test ran and passed. The inner output is
/// printed, so `--nocapture` shows the numbers a test prints.
pub fn run_in_netns(test: &str) {
    require_tool("unshare");
    require_tool("ip");
    let exe = std::env::current_exe().expect("the test binary's own path");
    let script = format!("{LO_MULTICAST_SETUP} && exec \"$@\"");
    let out = unshare()
        .args(["--", "sh", "-c", &script, "sh"])
        .arg(&exe)
        .args([test, "--exact", "--nocapture", "--test-threads=1"])
        .env(ENV, test)
        .output()
        .unwrap_or_else(|e| panic!("spawning unshare for `{test}`: {e}"));
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "inner run of `{test}` under `unshare --net` failed ({}); it needs root or user \
         namespaces (scripts/setup.sh installs unshare and ip)\n--- stdout\n{stdout}\n--- stderr\n{stderr}",
        out.status
    );
    assert!(
        stdout.contains("1 passed"),
        "inner run of `{test}` did not run that test (is the name exact?):\n{stdout}"
    );
    println!("{stdout}");
}

/// The first line of a namespaced test: outside the namespace, re-runs the test inside it
/// and returns; inside, falls through to the body.
#[macro_export]
macro_rules! reexec {
    ($test:expr) => {
        if !$crate::in_netns($test) {
            return $crate::run_in_netns($test);
        }
    };
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inside_only_lo_is_up_with_the_multicast_route() {
        reexec!("tests::inside_only_lo_is_up_with_the_multicast_route");
        // Over netlink: /sys/class/net still shows the namespace sysfs was mounted in.
        let links = Command::new("ip")
            .args(["-o", "link", "show"])
            .output()
            .unwrap();
        let links = String::from_utf8_lossy(&links.stdout);
        let names: Vec<&str> = links.lines().filter_map(|l| l.split(": ").nth(1)).collect();
        assert_eq!(names, ["lo"], "{links}");
        assert!(
            links.contains(",UP,") || links.contains("<UP,"),
            "lo down: {links}"
        );
        let routes = Command::new("ip").args(["route", "show"]).output().unwrap();
        let routes = String::from_utf8_lossy(&routes.stdout);
        assert!(routes.contains("224.0.0.0/4 dev lo"), "{routes}");
    }

    /// Passes in the ordinary run; fails in the namespace, for the test below.
    #[test]
    fn helper_fails_only_inside() {
        assert!(
            !in_netns("tests::helper_fails_only_inside"),
            "failing on purpose"
        );
    }

    #[test]
    fn a_failing_inner_run_fails_the_outer_test_with_its_output() {
        let e = std::panic::catch_unwind(|| run_in_netns("tests::helper_fails_only_inside"))
            .unwrap_err();
        let msg = e.downcast_ref::<String>().unwrap();
        assert!(
            msg.contains("inner run of `tests::helper_fails_only_inside`"),
            "{msg}"
        );
        assert!(msg.contains("failing on purpose"), "{msg}");
    }

    #[test]
    fn a_name_that_matches_no_test_is_an_error() {
        let e = std::panic::catch_unwind(|| run_in_netns("tests::no_such_test")).unwrap_err();
        let msg = e.downcast_ref::<String>().unwrap();
        assert!(msg.contains("did not run that test"), "{msg}");
    }
}
