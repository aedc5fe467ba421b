//! UDP multicast probe for `hil_tests::netns`: sends datagrams to an LCM-style group with
//! ttl 0 and receives them on `lo`, the way LCM's udpm transport does.
//!
//! `both` (default) does it in one process; `recv` and `send` split it over two processes.
//! Prints one `key=value` line; exits 0 only when every datagram came back unchanged.

use std::net::{Ipv4Addr, SocketAddrV4, UdpSocket};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use clap::{Parser, ValueEnum};

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Mode {
    Both,
    Send,
    Recv,
}

#[derive(Parser)]
#[command(about = "UDP multicast on loopback, LCM style (ttl 0)")]
struct Args {
    #[arg(value_enum, default_value = "both")]
    mode: Mode,
    /// LCM's default group and port.
    #[arg(long, default_value = "239.255.76.67")]
    group: Ipv4Addr,
    #[arg(long, default_value_t = 7667)]
    port: u16,
    #[arg(long, default_value_t = 10)]
    count: u32,
    /// How long a receiver waits for all datagrams.
    #[arg(long, default_value_t = 5000)]
    timeout_ms: u64,
    /// `recv`: file created once joined, so a script knows when to start `send`.
    #[arg(long)]
    ready_file: Option<PathBuf>,
}

fn payload(i: u32) -> Vec<u8> {
    format!("hil-mcast-probe {i}").into_bytes()
}

fn receiver(a: &Args) -> Result<UdpSocket, String> {
    let s = UdpSocket::bind(SocketAddrV4::new(Ipv4Addr::UNSPECIFIED, a.port))
        .map_err(|e| format!("bind :{}: {e}", a.port))?;
    s.join_multicast_v4(&a.group, &Ipv4Addr::LOCALHOST)
        .map_err(|e| format!("join {} on lo: {e}", a.group))?;
    s.set_read_timeout(Some(Duration::from_millis(100)))
        .map_err(|e| format!("read timeout: {e}"))?;
    Ok(s)
}

fn sender() -> Result<UdpSocket, String> {
    let s = UdpSocket::bind((Ipv4Addr::UNSPECIFIED, 0)).map_err(|e| format!("bind: {e}"))?;
    s.set_multicast_ttl_v4(0).map_err(|e| format!("ttl: {e}"))?;
    s.set_multicast_loop_v4(true)
        .map_err(|e| format!("loop: {e}"))?;
    Ok(s)
}

/// Receives until `count` expected payloads arrived or `timeout` passed; returns how many.
fn receive(s: &UdpSocket, count: u32, timeout: Duration) -> u32 {
    let deadline = Instant::now() + timeout;
    let mut seen = vec![false; count as usize];
    let mut buf = [0u8; 1500];
    while Instant::now() < deadline && seen.iter().any(|s| !s) {
        if let Ok(n) = s.recv(&mut buf) {
            if let Some(i) = (0..count).find(|&i| payload(i) == buf[..n]) {
                seen[i as usize] = true;
            }
        }
    }
    seen.iter().filter(|&&s| s).count() as u32
}

fn run(a: &Args) -> Result<String, String> {
    let dest = SocketAddrV4::new(a.group, a.port);
    let rx = match a.mode {
        Mode::Both | Mode::Recv => Some(receiver(a)?),
        Mode::Send => None,
    };
    if let Some(p) = &a.ready_file {
        std::fs::write(p, b"").map_err(|e| format!("{}: {e}", p.display()))?;
    }
    if a.mode != Mode::Recv {
        let tx = sender()?;
        for i in 0..a.count {
            tx.send_to(&payload(i), dest)
                .map_err(|e| format!("send to {dest}: {e}"))?;
        }
    }
    let Some(rx) = rx else {
        return Ok(format!("mcast-probe send group={dest} sent={}", a.count));
    };
    let got = receive(&rx, a.count, Duration::from_millis(a.timeout_ms));
    let line = format!(
        "mcast-probe group={dest} expected={} received={got}",
        a.count
    );
    if got == a.count { Ok(line) } else { Err(line) }
}

fn main() -> ExitCode {
    match run(&Args::parse()) {
        Ok(line) => {
            println!("{line}");
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("mcast-probe: {e}");
            ExitCode::FAILURE
        }
    }
}
