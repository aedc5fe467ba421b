//! Publish-to-handler latency of a 6-joint `hil.joint_status`, over memq and over udpm on
//! loopback. The binary re-executes itself under `unshare -n` (private network namespace,
//! `lo` up, multicast routed on `lo`), so udpm never touches a real interface; needs root.
//!
//! Criterion reports the mean per round trip; a separate measured sample of single round
//! trips gives p50/p99/max, printed as `latency <transport>: ...`. Without `--bench` (cargo
//! test) everything runs once, briefly.

use criterion::Criterion;
use lcm::Lcm;
use lcmtypes::channels::HIL_JOINT_STATUS;
use lcmtypes::hil::JointStatus;
use std::process::{Command, ExitCode};
use std::sync::Arc;
use std::sync::atomic::{AtomicI64, Ordering};
use std::time::{Duration, Instant};

const NETNS_ENV: &str = "LCM_BENCH_IN_NETNS";
/// Non-default group/port, ttl=0: nothing could reach a real LCM network.
const UDPM_URL: &str = "udpm://239.255.76.98:7698?ttl=0";

/// A publishing handle, a receiving handle (the same one for memq) and the last seq handled.
struct Pair {
    publisher: Option<Lcm>,
    subscriber: Lcm,
    last_seq: Arc<AtomicI64>,
    msg: JointStatus,
}

impl Pair {
    fn new(url: &str, two_handles: bool) -> Pair {
        let mut subscriber = Lcm::open(url).expect("open subscriber");
        let last_seq = Arc::new(AtomicI64::new(-1));
        let l = last_seq.clone();
        subscriber
            .subscribe_into(
                HIL_JOINT_STATUS,
                JointStatus::default(),
                move |_, m: &JointStatus| l.store(m.seq, Ordering::Relaxed),
            )
            .expect("subscribe");
        let publisher = two_handles.then(|| Lcm::open(url).expect("open publisher"));
        Pair {
            publisher,
            subscriber,
            last_seq,
            msg: JointStatus::with_joints(6),
        }
    }

    /// One publish, then handle until this message reached the handler.
    fn round_trip(&mut self) {
        self.msg.seq += 1;
        let p = self.publisher.as_mut().unwrap_or(&mut self.subscriber);
        p.publish(HIL_JOINT_STATUS, &self.msg).expect("publish");
        while self.last_seq.load(Ordering::Relaxed) != self.msg.seq {
            assert!(
                self.subscriber
                    .handle_timeout(Duration::from_secs(2))
                    .expect("handle"),
                "message lost"
            );
        }
    }
}

fn percentiles(name: &str, pair: &mut Pair, n: usize) {
    for _ in 0..n / 10 {
        pair.round_trip();
    }
    let mut us: Vec<f64> = (0..n)
        .map(|_| {
            let t = Instant::now();
            pair.round_trip();
            t.elapsed().as_secs_f64() * 1e6
        })
        .collect();
    us.sort_by(f64::total_cmp);
    let q = |p: f64| us[((us.len() - 1) as f64 * p).round() as usize];
    println!(
        "latency {name}: n={n} p50={:.1} us p99={:.1} us max={:.1} us",
        q(0.5),
        q(0.99),
        us[us.len() - 1]
    );
}

fn run(bench_mode: bool) {
    let mut c = Criterion::default().configure_from_args();
    let mut memq = Pair::new(lcm::MEMQ_URL, false);
    let mut udpm = Pair::new(UDPM_URL, true);
    let mut g = c.benchmark_group("publish_to_handler");
    g.bench_function("memq", |b| b.iter(|| memq.round_trip()));
    g.bench_function("udpm_loopback", |b| b.iter(|| udpm.round_trip()));
    g.finish();
    let (n_memq, n_udpm) = if bench_mode {
        (100_000, 20_000)
    } else {
        (100, 100)
    };
    percentiles("memq", &mut memq, n_memq);
    percentiles("udpm_loopback", &mut udpm, n_udpm);
    c.final_summary();
}

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().collect();
    let bench_mode = args.iter().any(|a| a == "--bench");
    if std::env::var_os(NETNS_ENV).is_some() {
        run(bench_mode);
        return ExitCode::SUCCESS;
    }
    let script = "ip link set lo up && ip route add 224.0.0.0/4 dev lo && exec \"$@\"";
    let status = Command::new("unshare")
        .args(["-n", "--", "sh", "-c", script, "sh"])
        .args(&args)
        .env(NETNS_ENV, "1")
        .status();
    match status {
        Ok(s) if s.success() => ExitCode::SUCCESS,
        Ok(s) => {
            eprintln!(
                "latency bench inside `unshare -n` failed ({s}); it needs root, unshare and ip (run scripts/setup.sh)"
            );
            ExitCode::FAILURE
        }
        Err(e) => {
            eprintln!("cannot run `unshare` ({e}): run scripts/setup.sh");
            ExitCode::FAILURE
        }
    }
}
