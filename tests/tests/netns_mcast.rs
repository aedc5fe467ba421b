//! The network-namespace helper carries LCM-style UDP multicast (ttl 0) on `lo`, in one
//! process and between two processes, and keeps namespaces apart.

mod common;

use std::time::Duration;

use common::{assert_success, field, q};
use hil_tests::{Cmd, netns};

const MCAST: &str = env!("CARGO_BIN_EXE_mcast-probe");

#[test]
fn multicast_datagrams_loop_back_in_one_process() {
    let out = netns::run(
        &Cmd::new(MCAST).args(["both", "--count", "20"]),
        Duration::from_secs(30),
    )
    .unwrap_or_else(|e| panic!("{e}"));
    assert_success(&out, "mcast-probe both");
    assert_eq!(field(out.stdout_str().trim(), "received"), Some("20"));
}

#[test]
fn multicast_datagrams_reach_another_process() {
    let p = q(MCAST);
    let script = format!(
        "set -e
        d=$(mktemp -d)
        {p} recv --count 5 --ready-file $d/ready &
        pid=$!
        while [ ! -e $d/ready ]; do sleep 0.01; done
        {p} send --count 5
        wait $pid
        rm -r $d"
    );
    let out =
        netns::run(&Cmd::shell(&script), Duration::from_secs(30)).unwrap_or_else(|e| panic!("{e}"));
    assert_success(&out, "mcast-probe recv/send");
    let text = out.stdout_str();
    let recv_line = text
        .lines()
        .find(|l| l.contains("expected="))
        .unwrap_or_else(|| panic!("no receiver line in {text}"));
    assert_eq!(field(recv_line, "received"), Some("5"), "{text}");
}

#[test]
fn the_std_command_form_carries_multicast_too() {
    let out = netns::command(&Cmd::new(MCAST).args(["both", "--count", "3"]))
        .output()
        .unwrap_or_else(|e| panic!("spawning unshare: {e}"));
    assert!(out.status.success(), "{out:?}");
    let text = String::from_utf8_lossy(&out.stdout);
    assert_eq!(field(text.trim(), "received"), Some("3"), "{text}");
}

#[test]
fn a_sender_in_another_namespace_is_not_heard() {
    // Receiver in this namespace, sender in a nested fresh one: the receiver must get nothing.
    let p = q(MCAST);
    let script = format!(
        "d=$(mktemp -d)
        {p} recv --count 1 --timeout-ms 1000 --ready-file $d/ready & pid=$!
        while [ ! -e $d/ready ]; do sleep 0.01; done
        unshare --net sh -c 'ip link set lo up && ip route add 224.0.0.0/4 dev lo && \"$0\" send --count 5' {p}
        wait $pid; echo rc=$?
        rm -r $d"
    );
    let out =
        netns::run(&Cmd::shell(&script), Duration::from_secs(30)).unwrap_or_else(|e| panic!("{e}"));
    let text = out.stdout_str();
    assert!(
        text.contains("mcast-probe send"),
        "the sender must have sent: {text}"
    );
    assert!(
        text.contains("rc=1"),
        "the receiver must have timed out: {text}"
    );
    assert!(
        out.stderr_str().contains("received=0"),
        "{}",
        out.stderr_str()
    );
}
