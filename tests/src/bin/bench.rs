//! `bench`: runs a scenario end to end and writes its report.
//!
//! ```text
//! bench                                   # the default scenario (see --list)
//! bench --scenario m16ib_jacobian --topology sim --duration 5 --out runs/try
//! bench --list
//! ```
//!
//! The run directory (default `runs/<UTC time>-<scenario>/`) ends up with `run.lcm` (all LCM
//! traffic, lcm-logger format), one `<process>.log` per process, `candump.log` (written by
//! hil-bridge), `floor.json` (the guest's floor), `guest-outcome.json` and
//! `guest-supervisor.log` for hil runs, `plan.json`, `outcome.json`, the plots and
//! `summary.md` / `summary.json`. Exit status: 0 on success within the scenario's bounds, 1
//! when a process failed (named), 2 when the run finished outside its bounds, 130 when
//! interrupted (Ctrl-C, or a `stop` file in the run directory).

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use hil_tests::bench::scenario::Topology;
use hil_tests::bench::{self, BenchRequest, supervise};
use hil_tests::report;

#[derive(Parser, Debug)]
#[command(
    about = "Run a bench scenario (controller with sim-plant or over virtual CAN) and report it"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Option<Cmd>,
    /// Scenario name (scenarios/<NAME>.toml) or file.
    #[arg(long, default_value = bench::DEFAULT_SCENARIO)]
    scenario: String,
    /// Override the scenario's topology.
    #[arg(long, value_enum)]
    topology: Option<Topology>,
    /// Seconds to run after arming (default: the scenario's).
    #[arg(long)]
    duration: Option<f64>,
    /// Run directory (default: runs/<UTC time>-<scenario>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Directory of the controller, sim-plant, hil-bridge and virtual-drives binaries
    /// (default: this binary's directory).
    #[arg(long)]
    bins: Option<PathBuf>,
    /// Do not build the binaries first (they are built with cargo when run through cargo).
    #[arg(long)]
    no_build: bool,
    /// List the scenarios and exit.
    #[arg(long)]
    list: bool,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Internal: the process supervisor the bench starts inside the isolated network.
    #[command(hide = true)]
    Supervise { plan: PathBuf },
    /// Internal: the guest half of a hil run (bridge and drives), inside the vcan machine.
    #[command(hide = true)]
    SuperviseGuest { plan: PathBuf },
    /// Test stand-in for the controller: answers every joint status with a zero-torque
    /// command carrying its session and the next seq, so a plant or bridge stays armed.
    #[command(hide = true)]
    StandinController {
        /// Ignored (the bench passes the controller config).
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        rest: Vec<String>,
    },
}

fn standin_controller() -> anyhow::Result<()> {
    use lcmtypes::channels as ch;
    use lcmtypes::hil::{JointCommand, JointStatus};
    use std::sync::{Arc, Mutex, PoisonError};
    supervise::catch_stop_signals();
    let mut lcm = lcm::Lcm::open_default()?;
    let latest: Arc<Mutex<Option<JointStatus>>> = Arc::default();
    let l2 = Arc::clone(&latest);
    lcm.subscribe(ch::HIL_JOINT_STATUS, move |_, s: JointStatus| {
        *l2.lock().unwrap_or_else(PoisonError::into_inner) = Some(s);
    })?;
    let mut cmd = JointCommand::default();
    while !supervise::stop_requested() {
        if lcm
            .handle_timeout(std::time::Duration::from_millis(10))
            .is_err()
        {
            continue;
        }
        let Some(s) = latest.lock().unwrap_or_else(PoisonError::into_inner).take() else {
            continue;
        };
        cmd.utime = s.utime;
        cmd.seq += 1;
        cmd.session_id = s.session_id;
        cmd.mode = JointCommand::TORQUE;
        cmd.num_joints = s.num_joints;
        cmd.tau_motor.clear();
        cmd.tau_motor.resize(s.q_motor.len(), 0.0);
        lcm.publish(ch::HIL_JOINT_COMMAND, &cmd)?;
    }
    Ok(())
}

fn supervise_main(plan: &std::path::Path, guest: bool) -> ExitCode {
    supervise::catch_stop_signals();
    let plan = match supervise::read_plan(plan) {
        Ok(p) => p,
        Err(e) => {
            eprintln!("bench supervise: {e}");
            return ExitCode::FAILURE;
        }
    };
    let (outcome, file) = if guest {
        (supervise::run_guest(&plan), supervise::GUEST_OUTCOME_JSON)
    } else {
        (supervise::run(&plan), supervise::OUTCOME_JSON)
    };
    if let Err(e) = supervise::write_outcome(&plan.run_dir.join(file), &outcome) {
        eprintln!("bench supervise: {e}");
        return ExitCode::FAILURE;
    }
    if outcome.ok {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match &cli.cmd {
        Some(Cmd::Supervise { plan }) => return supervise_main(plan, false),
        Some(Cmd::SuperviseGuest { plan }) => return supervise_main(plan, true),
        Some(Cmd::StandinController { .. }) => {
            return match standin_controller() {
                Ok(()) => ExitCode::SUCCESS,
                Err(e) => {
                    eprintln!("bench standin-controller: {e:#}");
                    ExitCode::FAILURE
                }
            };
        }
        None => {}
    }
    match run(&cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("bench: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: &Cli) -> anyhow::Result<ExitCode> {
    if cli.list {
        for name in bench::list_scenarios() {
            let p = bench::resolve_scenario(&name);
            match bench::scenario::BenchScenario::load(&p) {
                Ok(s) => println!(
                    "{name:28} {:4} {:5.1} s  {}",
                    s.topology.name(),
                    s.duration_s,
                    s.description
                ),
                Err(e) => println!("{name:28} invalid: {e}"),
            }
        }
        return Ok(ExitCode::SUCCESS);
    }
    let bin_dir = match &cli.bins {
        Some(d) => d.clone(),
        None => std::env::current_exe()?
            .parent()
            .map(|p| p.to_path_buf())
            .unwrap_or_default(),
    };
    let req = BenchRequest {
        scenario: bench::resolve_scenario(&cli.scenario),
        topology: cli.topology,
        duration_s: cli.duration,
        out: cli.out.clone(),
        bin_dir,
        build: !cli.no_build && std::env::var_os("CARGO").is_some(),
    };
    let (sc, plan) = bench::prepare(&req)?;
    let topology = cli.topology.unwrap_or(sc.topology);
    println!(
        "bench: {} ({}) on {} for {:.1} s -> {}",
        sc.name,
        sc.description,
        topology.name(),
        plan.duration_s,
        plan.run_dir.display()
    );
    let outcome = bench::execute(&plan, topology)?;
    if let Some(e) = &outcome.error {
        eprintln!("bench: {e}");
    }
    for (name, code) in &outcome.exits {
        println!("bench: {name} exited with status {code}");
    }
    let mut violations = Vec::new();
    if plan.log.is_file() {
        let params = sc.metric_params()?;
        let timing = report::timing::Timing::from_run_dir(&plan.run_dir)
            .unwrap_or_else(|e| {
                eprintln!("bench: timing: {e}");
                None
            })
            .map(|t| report::timing::Timing {
                guest_steal_s: outcome.guest_steal_s,
                ..t
            });
        let facts = report::RunFacts {
            recorder: Some(outcome.recorder),
            timing,
        };
        let r = report::write_run_report(&plan.log, &plan.run_dir, &params, facts)?;
        violations = sc.bounds.check(&r.metrics);
        println!(
            "bench: report {}",
            plan.run_dir.join(report::SUMMARY_MD).display()
        );
        if let Some(t) = &r.metrics.tracking {
            println!(
                "bench: convergence {} s, steady RMS {} mm",
                t.convergence_time_s
                    .map_or("-".into(), |c| format!("{c:.3}")),
                t.steady_rms_position_m
                    .map_or("-".into(), |x| format!("{:.2}", x * 1e3))
            );
        }
        if let Some(t) = &r.metrics.timing {
            let (f, b) = (&t.floor, &t.bridge);
            println!(
                "bench: timing: missed cycles {:.3} % (floor {:.3} %), command -> feedback p50/p99 \
                 {:.0}/{:.0} us (floor round trip {}/{} us), steal {}, {}",
                100.0 * b.miss_rate(),
                100.0 * f.miss_rate,
                b.cmd_to_feedback_p50_us,
                b.cmd_to_feedback_p99_us,
                f.rtt_p50_us,
                f.rtt_p99_us,
                t.guest_steal_s
                    .map_or("-".into(), |s| format!("{:.0} ms", s * 1e3)),
                if t.unmet().is_empty() {
                    "goals met".to_string()
                } else {
                    format!("goals NOT met: {}", t.unmet().join("; "))
                }
            );
        }
        println!(
            "bench: recorder: {} messages, {} lost at its socket",
            outcome.recorder.messages,
            outcome.recorder.dropped()
        );
        for v in &violations {
            eprintln!("bench: out of bounds: {v}");
        }
    }
    Ok(if outcome.interrupted {
        ExitCode::from(130)
    } else if !outcome.ok {
        ExitCode::FAILURE
    } else if !violations.is_empty() {
        ExitCode::from(2)
    } else {
        ExitCode::SUCCESS
    })
}
