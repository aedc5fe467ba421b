//! `bridge-probe`: a small LCM controller stand-in for the hil-bridge tests (runs in the guest).
//!
//! Sends commands with session 0 before arming (they must be refused), ARMs, applies a
//! constant motor torque for `--const-ms`, then holds the arm with a motor-side PD for
//! `--hold-s` while measuring the command-to-status round trip, then either stops commanding
//! (`--then watchdog`), keeps holding until the bridge ends the session (`--then trip`), or
//! sends commands the bridge must refuse or clamp (`--then refuse`, see [`refuse`]).
//! Prints `key=value` lines for the test to assert on.

use clap::Parser;
use lcmtypes::channels;
use lcmtypes::hil::{BridgeStatus, JointCommand, JointStatus, OperatorCommand};
use std::sync::mpsc;
use std::time::{Duration, Instant};

#[derive(Parser, Debug)]
struct Args {
    #[arg(long, default_value = lcm::DEFAULT_URL)]
    lcm_url: String,
    #[arg(long, default_value_t = 6)]
    joints: usize,
    #[arg(long, default_value_t = 100)]
    pre_arm_ms: u64,
    /// Constant motor torques (Nm) of the constant phase, comma separated.
    #[arg(long, value_delimiter = ',')]
    const_tau: Vec<f64>,
    #[arg(long, default_value_t = 200)]
    const_ms: u64,
    #[arg(long, default_value_t = 2.0)]
    hold_s: f64,
    /// PD gains, Nm/rad and Nm s/rad (motor side).
    #[arg(long, default_value_t = 0.5)]
    kp: f64,
    #[arg(long, default_value_t = 0.01)]
    kd: f64,
    /// A constant motor torque (Nm, every joint) added to the PD of the hold, so the zero
    /// torque of a trip is not the PD's own zero at rest.
    #[arg(long, default_value_t = 0.0)]
    bias_tau: f64,
    /// `watchdog`, `trip`, `refuse` or `none`.
    #[arg(long, default_value = "none")]
    then: String,
    #[arg(long, default_value_t = 1)]
    rt_priority: i32,
    /// The bridge's watchdog times (timeouts.watchdog_us / watchdog_quick_stop_us), ms.
    #[arg(long, default_value_t = 20)]
    watchdog_ms: i64,
    #[arg(long, default_value_t = 40)]
    watchdog_qs_ms: i64,
    /// With `--then trip`: a trip earlier than this many ms after start, or one without a
    /// drive in FAULT or a bus reported off, is not the scripted fault but the watchdog after
    /// a guest stall; the probe re-arms and goes on.
    #[arg(long, default_value_t = 0)]
    trips_from_ms: u64,
    /// The bridge's timeouts.heartbeat_timeout_ms: a trip while a drive's heartbeat is older
    /// than this (in the bridge status) is a heartbeat loss, not a stall.
    #[arg(long, default_value_t = 250)]
    heartbeat_timeout_ms: i64,
    /// The joints' max_torque_nm in the bridge config (`--then refuse` checks the clamp).
    #[arg(long, value_delimiter = ',')]
    max_tau: Vec<f64>,
    /// With `--then trip`: after the trip, check for 200 ms that nothing re-enables itself,
    /// then FAULT_RESET and ARM again.
    #[arg(long)]
    rearm_after_trip: bool,
}

/// What the latest bridge status (10 Hz) tells: the drives' heartbeats and the latched stop.
#[derive(Clone, Copy, Default)]
struct BridgeView {
    /// The bridge status's seq.
    seq: i64,
    /// `safety_stop`, `safety_stop_node` and `safety_stop_code`.
    stop: (i8, i8, i32),
    /// Bridge time of each drive's last heartbeat (status utime minus heartbeat age), us.
    last_hb_utime: [i64; 16],
    /// The oldest heartbeat age in the latest status, us.
    max_age_us: i64,
    /// The drive index with that age.
    oldest: usize,
}

fn pct(v: &mut [u64], p: f64) -> u64 {
    if v.is_empty() {
        return 0;
    }
    v.sort_unstable();
    v[((v.len() as f64 * p).ceil() as usize).clamp(1, v.len()) - 1]
}

/// One received joint status, as the end-of-run checks read it (fixed size, no heap).
#[derive(Clone, Copy, Default)]
struct Rec {
    seq: i64,
    utime: i64,
    command_seq: i64,
    session_id: i64,
    /// Every joint's commanded torque is zero.
    tau_zero: bool,
    n: usize,
    states: [i8; 16],
    faults: [i32; 16],
}

impl Rec {
    fn of(s: &JointStatus) -> Self {
        let mut r = Rec {
            seq: s.seq,
            utime: s.utime,
            command_seq: s.command_seq,
            session_id: s.session_id,
            tau_zero: s.tau_commanded.iter().all(|&x| x == 0.0),
            n: s.drive_state.len().min(16),
            ..Default::default()
        };
        r.states[..r.n].copy_from_slice(&s.drive_state[..r.n]);
        let nf = s.fault_code.len().min(16);
        r.faults[..nf].copy_from_slice(&s.fault_code[..nf]);
        r
    }
    fn drive_state(&self) -> &[i8] {
        &self.states[..self.n]
    }
}

struct Probe {
    lcm: lcm::Lcm,
    rx: mpsc::Receiver<(Instant, JointStatus)>,
    last: Option<JointStatus>,
    seq: i64,
    n: usize,
}

impl Probe {
    fn drain(&mut self, mut f: impl FnMut(Instant, &JointStatus)) {
        while self.lcm.handle_timeout(Duration::ZERO).unwrap_or(false) {}
        while let Ok((t, s)) = self.rx.try_recv() {
            f(t, &s);
            self.last = Some(s);
        }
    }
    /// Blocks on the LCM socket (no sleep-polling) until a joint status satisfies `done`, at
    /// most `within`; whether one did. Every status in the meantime goes through as in
    /// [`drain`](Self::drain).
    fn wait_for(&mut self, within: Duration, mut done: impl FnMut(&JointStatus) -> bool) -> bool {
        let t = Instant::now();
        let mut hit = false;
        while !hit && t.elapsed() < within {
            // Returns as soon as any message is dispatched (the 1 ms is only the timeout).
            let _ = self.lcm.handle_timeout(Duration::from_millis(1));
            self.drain(|_, s| hit |= done(s));
        }
        hit
    }
    fn send(&mut self, session: i64, tau: &[f64]) {
        self.seq += 1;
        self.send_seq(self.seq, session, tau);
    }
    /// A command with the given seq (an old one is the stale-seq case).
    fn send_seq(&mut self, seq: i64, session: i64, tau: &[f64]) {
        let c = JointCommand {
            utime: 0,
            seq,
            session_id: session,
            mode: JointCommand::TORQUE,
            num_joints: self.n as i32,
            tau_motor: tau.to_vec(),
        };
        self.lcm
            .publish(channels::HIL_JOINT_COMMAND, &c)
            .expect("publish");
    }
    /// ARM, repeated every 200 ms until every drive reports ENABLED in a session (the bridge
    /// refuses an ARM while a session is open). Sends a zero-torque command in the session as
    /// soon as a status shows it: the bridge holds the drives in Switched On until the first
    /// one, and runs its watchdog from then on.
    fn arm(&mut self, within: Duration) -> Option<i64> {
        let period = Duration::from_millis(1);
        let t = Instant::now();
        let mut armed = None;
        while armed.is_none() && t.elapsed() < within {
            if t.elapsed().as_millis() % 200 == 0 {
                self.operator(OperatorCommand::ARM);
            }
            let mut session = 0;
            self.drain(|_, s| {
                session = s.session_id;
                if s.session_id != 0 && s.drive_state.iter().all(|&d| d == JointStatus::ENABLED) {
                    armed = Some(s.session_id);
                }
            });
            if session != 0 {
                self.send(session, &vec![0.0; self.n]);
            }
            std::thread::sleep(period);
        }
        armed
    }
    /// After a trip: FAULT_RESET, wait (at most 1 s) for a status with no drive in FAULT, then
    /// [`arm`](Self::arm) again. The new session, or `None` (printed) when the drives did not
    /// reach Operation Enabled.
    fn rearm(&mut self) -> Option<i64> {
        self.operator(OperatorCommand::FAULT_RESET);
        self.wait_for(Duration::from_secs(1), |s| {
            s.session_id == 0
                && !s.drive_state.contains(&JointStatus::FAULT)
                && s.fault_code.iter().all(|&c| c == 0)
        });
        let s = self.arm(Duration::from_secs(3));
        if s.is_none() {
            println!("rearm failed");
        }
        s
    }
    fn operator(&mut self, command: i8) {
        let m = OperatorCommand {
            utime: 0,
            seq: self.seq,
            command,
            source: "bridge-probe".into(),
        };
        self.lcm
            .publish(channels::HIL_OPERATOR, &m)
            .expect("publish");
    }
}

fn main() {
    let a = Args::parse();
    if a.rt_priority > 0 {
        let _ = can_linux::clock::set_realtime(a.rt_priority);
    }
    let hold_s = a.hold_s;
    // What the end-of-run checks need, per status: preallocated and touched at start-up,
    // before the bridge runs. Growing (or allocating) megabytes under mlockall faults the
    // pages in at once, and in the UML guest that stalled the probe for over 40 ms mid-run.
    let cap = ((hold_s * 5.0 + 2.0) * 1000.0) as usize;
    let mut log: Vec<Rec> = vec![Rec::default(); cap];
    log.clear();
    let mut lcm = lcm::Lcm::open(&a.lcm_url).expect("lcm");
    let (tx, rx) = mpsc::channel();
    lcm.subscribe(channels::HIL_JOINT_STATUS, move |_, s: JointStatus| {
        let _ = tx.send((Instant::now(), s));
    })
    .expect("subscribe");
    // The bridge's latched stop tells a scripted trip from a stall's watchdog, its heartbeat
    // ages time the heartbeat loss. The callback runs inside `handle_timeout` on this thread:
    // the lock is never contended.
    let view = std::sync::Arc::new(std::sync::Mutex::new(BridgeView::default()));
    let hbs = view.clone();
    lcm.subscribe(channels::HIL_BRIDGE_STATUS, move |_, b: BridgeStatus| {
        let mut h = hbs.lock().unwrap_or_else(|e| e.into_inner());
        h.seq = b.seq;
        h.stop = (b.safety_stop, b.safety_stop_node, b.safety_stop_code);
        h.max_age_us = 0;
        for (i, d) in b.drives.iter().enumerate().take(16) {
            h.last_hb_utime[i] = b.utime - d.heartbeat_age_us;
            if d.heartbeat_age_us > h.max_age_us {
                (h.max_age_us, h.oldest) = (d.heartbeat_age_us, i);
            }
        }
    })
    .expect("subscribe");
    let latest = || *view.lock().unwrap_or_else(|e| e.into_inner());
    let n = a.joints;
    let mut p = Probe {
        lcm,
        rx,
        last: None,
        seq: 0,
        n,
    };
    let period = Duration::from_millis(1);
    let start = Instant::now();
    // Wait for statuses (the bridge has booted the drives).
    while p.last.is_none() && start.elapsed() < Duration::from_secs(10) {
        p.drain(|_, _| {});
        std::thread::sleep(period);
    }
    println!("first_status_after_ms={}", start.elapsed().as_millis());
    // Before arming: commands with session 0 must not reach the drives.
    let mut pre_nonzero = 0;
    let mut pre_statuses = 0;
    let mut pre_sent = 0;
    let t = Instant::now();
    while t.elapsed() < Duration::from_millis(a.pre_arm_ms) {
        p.send(0, &vec![0.5; n]);
        pre_sent += 1;
        p.drain(|_, s| {
            pre_statuses += 1;
            if s.tau_commanded.iter().any(|&x| x != 0.0) {
                pre_nonzero += 1;
            }
        });
        std::thread::sleep(period);
    }
    println!("pre_arm sent={pre_sent} statuses={pre_statuses} nonzero_tau={pre_nonzero}");
    let t = Instant::now();
    let armed = p.arm(Duration::from_secs(5));
    let Some(mut session) = armed else {
        println!("armed=false");
        std::process::exit(2);
    };
    println!(
        "armed=true session={session} after_ms={}",
        t.elapsed().as_millis()
    );
    let q0 = p
        .last
        .as_ref()
        .map(|s| s.q_motor.clone())
        .unwrap_or_default();
    println!(
        "q0 {}",
        q0.iter()
            .map(|q| format!("{q:.4}"))
            .collect::<Vec<_>>()
            .join(" ")
    );
    // Constant torque phase.
    let tau_c = if a.const_tau.len() == n {
        a.const_tau.clone()
    } else {
        vec![0.0; n]
    };
    let first_seq = p.seq + 1;
    let (mut err_cmd, mut err_meas, mut matched) = (0.0f64, 0.0f64, 0);
    let t = Instant::now();
    let mut next = Instant::now();
    while t.elapsed() < Duration::from_millis(a.const_ms) {
        p.send(session, &tau_c);
        let fs = first_seq + 5;
        p.drain(|_, s| {
            if s.command_seq >= fs {
                matched += 1;
                for (i, &want) in tau_c.iter().enumerate() {
                    err_cmd = err_cmd.max((s.tau_commanded[i] - want).abs());
                    err_meas = err_meas.max((s.tau_measured[i] - want).abs());
                }
            }
        });
        next += period;
        std::thread::sleep(next.saturating_duration_since(Instant::now()));
    }
    println!(
        "const first_seq={first_seq} last_seq={} statuses={matched} max_err_commanded={err_cmd:.6} max_err_measured={err_meas:.6}",
        p.seq
    );
    // PD hold with round-trip measurement.
    let mut sent_at: std::collections::VecDeque<(i64, Instant)> = Default::default();
    let mut rtt = Vec::new();
    let (mut statuses, mut seq_gaps, mut last_status_seq) = (0u64, 0u64, None::<i64>);
    let mut max_qd = 0.0f64;
    let mut tripped_at: Option<i64> = None;
    let t = Instant::now();
    let hold = Duration::from_secs_f64(a.hold_s);
    let mut next = Instant::now();
    let mut first_fault_seq = None;
    // The scripted trip's (safety_stop, node, code) from the bridge status.
    let mut stop_cause: Option<(i8, i8, i32)> = None;
    let mut early_trips = 0;
    while t.elapsed() < hold || (a.then == "trip" && tripped_at.is_none() && t.elapsed() < hold * 5)
    {
        let tau: Vec<f64> = match &p.last {
            Some(s) => (0..n)
                .map(|i| a.bias_tau - a.kp * (s.q_motor[i] - q0[i]) - a.kd * s.qd_motor[i])
                .collect(),
            None => vec![a.bias_tau; n],
        };
        p.send(session, &tau);
        sent_at.push_back((p.seq, Instant::now()));
        p.drain(|at, s| {
            statuses += 1;
            if let Some(l) = last_status_seq
                && s.seq != l + 1
            {
                seq_gaps += 1;
            }
            last_status_seq = Some(s.seq);
            if log.len() < log.capacity() {
                log.push(Rec::of(s));
            }
            max_qd = s.qd_motor.iter().fold(max_qd, |m, &v| m.max(v.abs()));
            while let Some(&(seq, t0)) = sent_at.front() {
                if seq > s.command_seq {
                    break;
                }
                if seq == s.command_seq {
                    rtt.push(at.duration_since(t0).as_micros() as u64);
                }
                sent_at.pop_front();
            }
            if first_fault_seq.is_none() && s.drive_state.contains(&JointStatus::FAULT) {
                first_fault_seq = Some(s.seq);
            }
            if tripped_at.is_none() && s.session_id == 0 {
                tripped_at = Some(s.seq);
            }
        });
        let mut stall_trip = false;
        if a.then == "trip" && tripped_at.is_some() && stop_cause.is_none() {
            // The first bridge status after the trip names the latched stop (it comes at
            // 10 Hz, so wait up to 150 ms). A watchdog stop, or any stop before
            // `--trips-from-ms`, is a guest stall.
            let early = start.elapsed() < Duration::from_millis(a.trips_from_ms);
            let t_trip = Instant::now();
            let seq0 = latest().seq;
            let stop = || latest().stop;
            while !early
                && t_trip.elapsed() < Duration::from_millis(150)
                && (latest().seq == seq0 || stop().0 == BridgeStatus::STOP_NONE)
            {
                p.drain(|_, s| {
                    if log.len() < log.capacity() {
                        log.push(Rec::of(s));
                    }
                    if first_fault_seq.is_none() && s.drive_state.contains(&JointStatus::FAULT) {
                        first_fault_seq = Some(s.seq);
                    }
                });
                // Until the next message (the bridge status is one), at most 1 ms.
                let _ = p.lcm.handle_timeout(period);
            }
            let s = stop();
            stall_trip =
                early || matches!(s.0, BridgeStatus::STOP_NONE | BridgeStatus::STOP_WATCHDOG);
            if !stall_trip {
                stop_cause = Some(s);
            }
        }
        if stall_trip {
            // Start over in a fresh session so the fault is measured from an armed state.
            early_trips += 1;
            if let Some(s) = p.rearm() {
                session = s;
            }
            log.clear();
            tripped_at = None;
            first_fault_seq = None;
            next = Instant::now();
        }
        next += period;
        std::thread::sleep(next.saturating_duration_since(Instant::now()));
    }
    let secs = t.elapsed().as_secs_f64();
    if early_trips > 0 {
        println!("early_trips={early_trips} (re-armed)");
    }
    println!(
        "hold seconds={secs:.3} statuses={statuses} seq_gaps={seq_gaps} rtt_p50_us={} rtt_p99_us={} rtt_n={} max_abs_qd={max_qd:.3}",
        pct(&mut rtt, 0.5),
        pct(&mut rtt, 0.99),
        rtt.len()
    );
    if a.then == "watchdog" && p.last.as_ref().is_some_and(|s| s.session_id != session) {
        // A guest stall tripped the session during the hold (the bridge's stats show it):
        // measure the watchdog in a fresh one, after FAULT_RESET and ARM.
        if let Some(s) = p.rearm() {
            session = s;
        }
        println!("rearmed session={session}");
    }
    if a.then == "watchdog" {
        // The last commands carry a torque that is not zero (the PD's can be exactly zero at
        // rest), so the watchdog's zero torque cannot be mistaken for the command's.
        let tau_w: Vec<f64> = (0..n)
            .map(|i| if tau_c[i] != 0.0 { tau_c[i] } else { 0.05 })
            .collect();
        let mut next = Instant::now();
        for _ in 0..20 {
            p.send(session, &tau_w);
            p.drain(|_, s| {
                if log.len() < log.capacity() {
                    log.push(Rec::of(s))
                }
            });
            next += period;
            std::thread::sleep(next.saturating_duration_since(Instant::now()));
        }
    }
    if a.then == "refuse" {
        refuse(&mut p, session, &tau_c, &a.max_tau);
    }
    // After the hold: watch the statuses for what the bridge did.
    let last_cmd = p.seq;
    let t = Instant::now();
    while t.elapsed() < Duration::from_millis(80) {
        if a.then == "trip" && tripped_at.is_none() {
            p.send(session, &vec![0.0; n]);
        }
        p.drain(|_, s| {
            if log.len() < log.capacity() {
                log.push(Rec::of(s))
            }
        });
        std::thread::sleep(period);
    }
    let find = |f: &dyn Fn(&Rec) -> bool| log.iter().find(|s| f(s)).map(|s| (s.seq, s.utime));
    // Stopped: out of Operation Enabled, so the drive applies no torque. A drive standing
    // still passes Quick Stop Active within the SYNC that brings the quick-stop controlword
    // (the stop ramp ends at standstill) and reports Switch On Disabled right away.
    let in_stop = |d: i8| {
        d == JointStatus::QUICK_STOP || d == JointStatus::FAULT || d == JointStatus::DISABLED
    };
    if a.then == "watchdog" {
        // Cycles are counted by the bridge's own status seq (one per SYNC): `first` is the
        // first cycle that ran the last command (its age there is 0). The watchdog runs on
        // the bridge's clock, so the cycle where it expires is found by time (a status's utime
        // is its last TPDO, within a cycle of its SYNC): `wd` is the first status 20 ms
        // (`--watchdog-ms`) after `first`, `wd_qs` the first 40 ms after.
        let first = find(&|s| s.command_seq == last_cmd);
        let f_utime = first.map_or(i64::MAX / 2, |f| f.1);
        let wd = find(&|s| s.utime >= f_utime + a.watchdog_ms * 1000);
        let wd_qs = find(&|s| s.utime >= f_utime + a.watchdog_qs_ms * 1000);
        let zero = find(&|s| s.command_seq == last_cmd && s.tau_zero);
        let qs = find(&|s| {
            s.seq > first.map_or(i64::MAX, |f| f.0) && s.drive_state().iter().all(|&d| in_stop(d))
        });
        let seq = |x: Option<(i64, i64)>| x.map_or(-1, |x| x.0);
        println!(
            "watchdog first_seq={} wd_seq={} wd_qs_seq={} zero_seq={} quickstop_seq={} first_utime={} zero_utime={} quickstop_utime={}",
            seq(first),
            seq(wd),
            seq(wd_qs),
            seq(zero),
            seq(qs),
            first.map_or(-1, |f| f.1),
            zero.map_or(-1, |z| z.1),
            qs.map_or(-1, |q| q.1)
        );
    }
    if a.then == "trip" {
        let zero = find(&|s| s.session_id == 0 && s.tau_zero);
        let qs_half = find(&|s| s.drive_state()[..n / 2].iter().all(|&d| in_stop(d)));
        let qs_all = find(&|s| s.drive_state().iter().all(|&d| in_stop(d)));
        let (cause, cause_node, cause_code) = stop_cause.unwrap_or((-1, 0, 0));
        println!(
            "trip cause={cause} cause_node={cause_node} cause_code={cause_code} trip_seq={} \
             fault_seq={} zero_seq={} qs_first_bus_seq={} qs_all_seq={}",
            tripped_at.unwrap_or(-1),
            first_fault_seq.unwrap_or(-1),
            zero.map_or(-1, |z| z.0),
            qs_half.map_or(-1, |z| z.0),
            qs_all.map_or(-1, |z| z.0)
        );
        // The statuses around the trip, for a failure's message: seq:states/commanded zero.
        let t0 = tripped_at.unwrap_or(0);
        let around: Vec<String> = log
            .iter()
            .filter(|s| (t0 - 2..=t0 + 5).contains(&s.seq))
            .map(|s| format!("{}:{:?}/{}", s.seq, s.drive_state(), s.tau_zero as u8))
            .collect();
        println!("trip_window {}", around.join(" "));
        if let Some(s) = log.last() {
            println!(
                "final states={:?} faults={:?} session={}",
                s.drive_state(),
                &s.faults[..s.n],
                s.session_id
            );
        }
        let hb = latest();
        if hb.max_age_us >= a.heartbeat_timeout_ms * 1000 {
            // The bridge's clock: the drive's last heartbeat plus the timeout is the instant
            // the loss is due; the first status at or after it is the cycle of the fault.
            let expiry = hb.last_hb_utime[hb.oldest] + a.heartbeat_timeout_ms * 1000;
            let due = find(&|s| s.utime >= expiry);
            println!(
                "heartbeat lost_joint={} last_hb_utime={} expiry_seq={}",
                hb.oldest,
                hb.last_hb_utime[hb.oldest],
                due.map_or(-1, |d| d.0)
            );
        }
        if a.rearm_after_trip {
            // Nothing re-enables itself: 200 ms more of commands in the old session, then the
            // operator's FAULT_RESET and ARM.
            let (mut statuses, mut in_session) = (0, 0);
            let t = Instant::now();
            while t.elapsed() < Duration::from_millis(200) {
                p.send(session, &vec![0.1; n]);
                p.drain(|_, s| {
                    statuses += 1;
                    if s.session_id != 0 || !s.tau_commanded.iter().all(|&x| x == 0.0) {
                        in_session += 1;
                    }
                });
                std::thread::sleep(period);
            }
            let s = p.rearm();
            println!(
                "after_trip statuses={statuses} reenabled={in_session} rearmed={} new_session={}",
                s.is_some(),
                s.unwrap_or(0)
            );
        }
    }
    println!("probe done");
}

/// `--then refuse`: the commands the bridge must not pass on, each after 30 ms of valid ones
/// (the constant torque `tau_c`), at 1 ms:
/// - 10 commands with NaN, then +inf, then -inf in one joint: refused, every joint to zero;
/// - 10 commands of +-100 Nm: clamped to `max_tau`;
/// - 10 commands in another session, then 10 repeating an old seq: refused, the last valid
///   torque stays.
///
/// `*_after` counts cycles (bridge status seq) from the status right after which the probe
/// sent the first bad command to the first status that shows the bridge's answer: 1 when the
/// bridge answered with its next SYNC. A trip during the
/// phase (a guest stall fires the watchdog) restarts it in a new session, at most 3 times; the
/// `*_sent` totals cover every attempt, as the bridge's counters do.
fn refuse(p: &mut Probe, mut session: i64, tau_c: &[f64], max_tau: &[f64]) {
    let n = p.n;
    let period = Duration::from_millis(1);
    let close = |a: &[f64], b: &[f64]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-9);
    let double: Vec<f64> = tau_c.iter().map(|t| 2.0 * t).collect();
    let big: Vec<f64> = (0..n)
        .map(|i| if tau_c[i] < 0.0 { -100.0 } else { 100.0 })
        .collect();
    let clamped: Vec<f64> = (0..n)
        .map(|i| big[i].signum() * max_tau.get(i).copied().unwrap_or(f64::NAN))
        .collect();
    let (mut nonfinite_sent, mut clamp_sent, mut wrong_session_sent, mut stale_sent) = (0, 0, 0, 0);
    for attempt in 0..3 {
        let mut tripped = false;
        let mut next = Instant::now();
        // One 1 ms step: `send` the command, hand every status to `f`.
        let mut step =
            |p: &mut Probe, send: &dyn Fn(&mut Probe), f: &mut dyn FnMut(&JointStatus)| {
                send(p);
                p.drain(|_, s| {
                    tripped |= s.session_id != session;
                    f(s);
                });
                next += period;
                std::thread::sleep(next.saturating_duration_since(Instant::now()));
            };
        let valid = |p: &mut Probe| p.send(session, tau_c);
        let last_seen = |p: &Probe| p.last.as_ref().map_or(-1, |s| s.seq);
        // `bad_round` lines of this attempt, printed at the end for the one that counts.
        let mut rounds: Vec<String> = Vec::new();
        // Runs 30 valid steps, then 10 bad ones; the first status after the first bad
        // command for which `answer` holds, as cycles after the last one seen before it.
        let mut round = |p: &mut Probe,
                         kind: &str,
                         bad: &dyn Fn(&mut Probe),
                         answer: &dyn Fn(&JointStatus) -> bool,
                         wrong: &dyn Fn(&JointStatus) -> bool|
         -> (i64, u32) {
            let (mut first, mut wrongs) = (None, 0);
            for _ in 0..30 {
                step(p, &valid, &mut |_| {});
            }
            // Sent as soon as a new status is in: the bridge has closed that cycle and reads
            // the command before its next SYNC, so its answer is due in the next status.
            let seen = last_seen(p);
            p.wait_for(Duration::from_millis(5), |s| s.seq != seen);
            let before = last_seen(p);
            // When the first bad command had left (CLOCK_MONOTONIC, the clock of the bridge's
            // candump): read after the send, so a preemption between the two cannot move it
            // before the command and add a cycle to the count.
            let sent_us = std::cell::Cell::new(0u64);
            let bad_stamped = |p: &mut Probe| {
                bad(p);
                if sent_us.get() == 0 {
                    sent_us.set(can_linux::clock::now_ns() / 1000);
                }
            };
            for _ in 0..10 {
                step(p, &bad_stamped, &mut |s| {
                    if first.is_none() && s.seq > before && answer(s) {
                        first = Some(s.seq);
                    }
                    wrongs += wrong(s) as u32;
                });
            }
            // The answer to the last bad commands may come after them.
            for _ in 0..3 {
                step(p, &valid, &mut |s| {
                    if first.is_none() && s.seq > before && answer(s) {
                        first = Some(s.seq);
                    }
                });
            }
            let after = first.map_or(-1, |f| f - before);
            rounds.push(format!(
                "bad_round kind={kind} sent_us={} status_after={after} wrong_statuses={wrongs}",
                sent_us.get()
            ));
            (after, wrongs)
        };
        let mut zero_after = Vec::new();
        let mut raw = 0;
        for (k, (v, kind)) in [
            (f64::NAN, "nan"),
            (f64::INFINITY, "inf"),
            (f64::NEG_INFINITY, "-inf"),
        ]
        .into_iter()
        .enumerate()
        {
            let bad = move |p: &mut Probe| {
                let mut t = tau_c.to_vec();
                t[k % n] = v;
                p.send(session, &t)
            };
            let (after, wrongs) = round(
                p,
                kind,
                &bad,
                &|s| s.tau_commanded.iter().all(|&x| x == 0.0),
                &|s| s.tau_commanded.iter().any(|x| !x.is_finite()),
            );
            nonfinite_sent += 10;
            zero_after.push(after);
            raw += wrongs;
        }
        let (clamp_after, over) = round(
            p,
            "clamp",
            &|p| p.send(session, &big),
            &|s| close(&s.tau_commanded, &clamped),
            &|s| {
                s.tau_commanded
                    .iter()
                    .zip(max_tau)
                    .any(|(x, m)| x.abs() > m + 1e-9)
            },
        );
        clamp_sent += 10;
        let (_, applied_session) = round(
            p,
            "session",
            &|p| p.send(session + 1, &double),
            &|_| false,
            &|s| close(&s.tau_commanded, &double),
        );
        wrong_session_sent += 10;
        let (_, applied_stale) = round(
            p,
            "stale",
            &|p| {
                let old = p.seq - 5;
                p.send_seq(old, session, &double)
            },
            &|_| false,
            &|s| close(&s.tau_commanded, &double),
        );
        stale_sent += 10;
        // Valid commands again: the bridge takes them in the same session.
        let mut resumed = 0;
        for _ in 0..30 {
            step(p, &valid, &mut |s| {
                resumed += close(&s.tau_commanded, tau_c) as u32
            });
        }
        if tripped && attempt < 2 {
            println!("refuse_attempt {attempt} tripped (re-armed)");
            match p.rearm() {
                Some(s) => session = s,
                None => break,
            }
            continue;
        }
        for r in &rounds {
            println!("{r}");
        }
        let list = |v: &[i64]| {
            v.iter()
                .map(|x| x.to_string())
                .collect::<Vec<_>>()
                .join(",")
        };
        println!(
            "nonfinite sent={nonfinite_sent} zero_after={} raw_statuses={raw}",
            list(&zero_after)
        );
        println!(
            "clamp sent={clamp_sent} after={clamp_after} commanded={} over_max_statuses={over}",
            clamped
                .iter()
                .map(|x| format!("{x:.6}"))
                .collect::<Vec<_>>()
                .join(",")
        );
        println!(
            "wrong_cmds wrong_session_sent={wrong_session_sent} stale_seq_sent={stale_sent} \
             applied={}",
            applied_session + applied_stale
        );
        println!("refuse_end tripped={tripped} resumed_statuses={resumed} session={session}");
        return;
    }
}
