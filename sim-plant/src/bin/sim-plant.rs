//! `sim-plant`: the simulated plant process. Loads a scenario, then publishes joint status every
//! 1 ms, camera measurements on their schedule and the target truth, and applies the latest
//! joint command. Real-time mode paces on absolute CLOCK_MONOTONIC deadlines; lockstep mode
//! steps once per matching command, so closed-loop runs repeat bit for bit.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use clap::{Parser, ValueEnum};
use sim_plant::edge::PlantNode;
use sim_plant::scenario::Scenario;
use sim_plant::sim::{Operator, Simulation};

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum Mode {
    /// 1 kHz against the wall clock; stale commands give zero torque.
    Realtime,
    /// One step per command with the next seq.
    Lockstep,
}

#[derive(Parser, Debug)]
#[command(about = "Simulated plant: robot, swinging target and eye-in-hand camera over LCM")]
struct Args {
    /// Scenario TOML (see sim-plant/scenarios/).
    scenario: PathBuf,
    /// LCM URL.
    #[arg(long, default_value = lcm::DEFAULT_URL)]
    url: String,
    /// Pacing.
    #[arg(long, value_enum, default_value_t = Mode::Realtime)]
    mode: Mode,
    /// Stop after this many seconds of simulated time (default: run until killed).
    #[arg(long)]
    duration_s: Option<f64>,
    /// Start with the drives enabled (session 1) instead of waiting for an ARM operator command.
    #[arg(long)]
    armed: bool,
    /// Real-time mode: run the loop under SCHED_FIFO at this priority (1-99) with memory locked
    /// (needs root or CAP_SYS_NICE; without it the loop is an ordinary time-shared thread).
    #[arg(long)]
    rt_priority: Option<i32>,
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let scenario = Scenario::load(&args.scenario)?;
    let mut sim = Simulation::from_scenario(&scenario)
        .with_context(|| format!("building the plant of {}", args.scenario.display()))?;
    if args.armed {
        sim.operator(Operator::Arm);
    }
    let mut lcm = lcm::Lcm::open(&args.url).with_context(|| format!("opening {}", args.url))?;
    let mut node = PlantNode::new(&mut lcm, sim)?;
    let steps = args
        .duration_s
        .map(|s| (s * 1e3).round().max(0.0) as u64)
        .unwrap_or(u64::MAX);
    eprintln!(
        "sim-plant: {} joints, {:?} mode on {}",
        node.sim().plant().nv(),
        args.mode,
        args.url
    );
    if let (Mode::Realtime, Some(p)) = (args.mode, args.rt_priority) {
        // SCHED_FIFO was asked for, so its refusal stops the run; a memory-lock shortfall only
        // means pages may fault in the loop, and the line says which step failed.
        let rt = rt_clock::make_realtime(p);
        eprintln!("sim-plant: {rt}");
        if let Err(e) = rt.fifo {
            anyhow::bail!("SCHED_FIFO priority {p}: {e}");
        }
    }
    match args.mode {
        Mode::Realtime => realtime(&mut lcm, &mut node, steps)?,
        Mode::Lockstep => lockstep(&mut lcm, &mut node, steps)?,
    }
    let c = node.sim().counters();
    eprintln!(
        "sim-plant: done at t = {:.3} s; commands accepted {}, rejected {}, ignored {}, \
         timeouts {}, stale steps {}, camera drops {}; edge {:?}",
        node.sim().now_us() as f64 * 1e-6,
        c.accepted,
        c.rejected,
        c.ignored,
        c.timeouts,
        c.stale_steps,
        c.camera_dropped,
        node.counters()
    );
    Ok(())
}

/// Lateness statistics of the wake-ups, in microseconds.
fn report(lateness_ns: &mut [u64], overruns: u64) {
    if lateness_ns.is_empty() {
        return;
    }
    lateness_ns.sort_unstable();
    let q = |p: f64| lateness_ns[((lateness_ns.len() - 1) as f64 * p) as usize] as f64 * 1e-3;
    eprintln!(
        "sim-plant: step lateness over {} steps: p50 {:.1} us, p99 {:.1} us, max {:.1} us; \
         {} steps started more than 1 ms late",
        lateness_ns.len(),
        q(0.5),
        q(0.99),
        q(1.0),
        overruns
    );
}

fn realtime(lcm: &mut lcm::Lcm, node: &mut PlantNode, steps: u64) -> anyhow::Result<()> {
    const PERIOD_NS: u64 = 1_000_000;
    // Keep at most 10 min of samples; longer runs report the first 10 min.
    let mut lateness = Vec::with_capacity(steps.min(600_000) as usize);
    let mut overruns = 0u64;
    let mut deadline = rt_clock::now_ns();
    node.publish(lcm)?;
    let mut k = 0u64;
    while k < steps {
        deadline += PERIOD_NS;
        rt_clock::sleep_until_ns(deadline);
        let late = rt_clock::now_ns().saturating_sub(deadline);
        if late > PERIOD_NS {
            overruns += 1;
        }
        if lateness.len() < lateness.capacity() {
            lateness.push(late);
        }
        node.realtime_tick(lcm)?;
        k += 1;
        if k % 60_000 == 0 && k < steps {
            report(&mut lateness.clone(), overruns);
        }
    }
    report(&mut lateness, overruns);
    Ok(())
}

fn lockstep(lcm: &mut lcm::Lcm, node: &mut PlantNode, steps: u64) -> anyhow::Result<()> {
    node.publish(lcm)?;
    let mut k = 0u64;
    while k < steps {
        if node.lockstep_poll(lcm)? {
            k += 1;
            continue;
        }
        // Nothing matching yet: wait for traffic; if none for 100 ms, say our state again in
        // case the controller started after our last status.
        if !lcm.handle_timeout(Duration::from_millis(100))? {
            node.publish_status(lcm)?;
        }
    }
    Ok(())
}
