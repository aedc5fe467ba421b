//! The bench runner: scenario files ([`scenario`]), the outer bench that prepares a run
//! directory and an isolated network (this module), and the inner process supervisor
//! ([`supervise`]) that runs inside it.
//!
//! A run is two processes of the `bench` binary. The outer one resolves the scenario and the
//! binaries, writes `plan.json` into the run directory and starts the inner one
//! (`bench supervise plan.json`) in a fresh network and PID namespace (sim) or in the vcan
//! machine of [`crate::vcan`] (hil); the inner one starts and stops the processes and records
//! `run.lcm`; the outer one then writes the report next to it. The namespace keeps LCM
//! multicast on an isolated `lo`, so parallel runs and the host network never see each other.

pub mod scenario;
pub mod supervise;

use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use scenario::{BenchScenario, Topology};
use supervise::{ArmWhen, FloorRun, GuestPlan, Outcome, Plan, ProcSpec};

/// The scenario `bench` runs without arguments.
pub const DEFAULT_SCENARIO: &str = "m16ib_constrained";
/// File names inside a run directory.
pub const PLAN_JSON: &str = "plan.json";
pub const RUN_LOG: &str = "run.lcm";
/// The CAN traffic of a hil run, `candump -L` format, written by hil-bridge.
pub const CANDUMP_LOG: &str = "candump.log";
/// The tap device of the bench's namespace that carries LCM to and from the UML guest.
pub const GUEST_TAP: &str = "hiltap0";
/// Where hil-bridge writes its candump inside a UML guest (the guest's own tmpfs).
const GUEST_CANDUMP: &str = "/dev/shm/hil-candump.log";
/// Seconds of the guest's floor probe (`can-floor`) before its processes start: the run's
/// duration within these bounds, so the floor meets the guest's rare stalls about as often
/// as the run does (a 3 s floor's p99 varied 141-267 µs between runs).
pub const FLOOR_SECONDS: (f64, f64) = (3.0, 60.0);

/// The repository's `scenarios/` directory (where scenario names are looked up).
pub fn scenarios_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios")
}

/// A scenario given as a name (`scenarios/<name>.toml`) or a path to a file.
pub fn resolve_scenario(name_or_file: &str) -> PathBuf {
    let p = Path::new(name_or_file);
    if p.extension().is_some_and(|e| e == "toml") || p.components().count() > 1 {
        p.to_owned()
    } else {
        scenarios_dir().join(format!("{name_or_file}.toml"))
    }
}

/// Names of the scenarios in `scenarios/`, sorted.
pub fn list_scenarios() -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(scenarios_dir())
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            let p = e.path();
            if p.extension()? != "toml" {
                return None;
            }
            Some(p.file_stem()?.to_string_lossy().into_owned())
        })
        .collect();
    v.sort();
    v
}

/// `YYYYmmdd-HHMMSS` in UTC of a Unix time, for run directory names.
pub fn utc_stamp(unix_s: u64) -> String {
    let days = (unix_s / 86_400) as i64;
    let secs = unix_s % 86_400;
    // Civil date from days since 1970-01-01 (Howard Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}{m:02}{d:02}-{:02}{:02}{:02}",
        secs / 3600,
        secs / 60 % 60,
        secs % 60
    )
}

/// What the user asked for.
#[derive(Debug, Clone)]
pub struct BenchRequest {
    pub scenario: PathBuf,
    pub topology: Option<Topology>,
    pub duration_s: Option<f64>,
    pub out: Option<PathBuf>,
    /// Directory holding controller, sim-plant, hil-bridge, virtual-drives.
    pub bin_dir: PathBuf,
    /// Build the binaries with `$CARGO` first (when run through cargo).
    pub build: bool,
}

/// The binaries a topology needs: (package, binary).
pub fn binaries(t: Topology) -> &'static [(&'static str, &'static str)] {
    match t {
        Topology::Sim => &[("sim-plant", "sim-plant"), ("controller", "controller")],
        Topology::Hil => &[
            ("sim-plant", "virtual-drives"),
            ("hil-bridge", "hil-bridge"),
            ("controller", "controller"),
            ("hil-tests", "can-floor"),
        ],
    }
}

fn need_file(p: &Path, what: &str) -> anyhow::Result<()> {
    anyhow::ensure!(p.is_file(), "{what} {} does not exist", p.display());
    Ok(())
}

/// Builds the topology's binaries with cargo, in the profile `bin_dir` belongs to.
pub fn build_binaries(t: Topology, bin_dir: &Path) -> anyhow::Result<()> {
    let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
    let mut c = Command::new(cargo);
    c.arg("build");
    if bin_dir.file_name().is_some_and(|n| n == "release") {
        c.arg("--release");
    }
    for (pkg, bin) in binaries(t) {
        c.args(["-p", pkg, "--bin", bin]);
    }
    let st = c
        .status()
        .map_err(|e| anyhow::anyhow!("running {c:?}: {e}"))?;
    anyhow::ensure!(
        st.success(),
        "building the {} binaries failed: {c:?}",
        t.name()
    );
    Ok(())
}

/// Resolves the request into a run directory with `plan.json`.
pub fn prepare(req: &BenchRequest) -> anyhow::Result<(BenchScenario, Plan)> {
    let sc = BenchScenario::load(&req.scenario)?;
    let topology = req.topology.unwrap_or(sc.topology);
    let duration_s = req.duration_s.unwrap_or(sc.duration_s);
    anyhow::ensure!(
        duration_s.is_finite() && duration_s > 0.0,
        "--duration must be a positive number of seconds, got {duration_s}"
    );
    let bin = |name: &str| -> anyhow::Result<PathBuf> {
        let p = std::path::absolute(req.bin_dir.join(name))?;
        anyhow::ensure!(
            p.is_file(),
            "binary {} not found; build it with `cargo build --release -p {} --bin {name}`",
            p.display(),
            binaries(topology)
                .iter()
                .find(|(_, b)| *b == name)
                .map_or(name, |(pkg, _)| *pkg)
        );
        Ok(p)
    };
    need_file(&sc.plant, "plant scenario")?;
    let controller_cfg = sc
        .controller
        .clone()
        .ok_or_else(|| anyhow::anyhow!("{}: field `controller` is missing", sc.source.display()))?;
    need_file(&controller_cfg, "controller config")?;
    if let (Topology::Hil, Some(b)) = (topology, &sc.bridge) {
        need_file(b, "bridge config")?;
    }
    if req.build {
        build_binaries(topology, &req.bin_dir)?;
    }
    let run_dir = match &req.out {
        Some(d) => d.clone(),
        None => {
            let now = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_secs());
            PathBuf::from("runs").join(format!("{}-{}", utc_stamp(now), sc.name))
        }
    };
    std::fs::create_dir_all(&run_dir)
        .map_err(|e| anyhow::anyhow!("creating {}: {e}", run_dir.display()))?;
    let run_dir = std::fs::canonicalize(&run_dir)?;
    let abs = |p: &Path| std::fs::canonicalize(p).unwrap_or_else(|_| p.to_owned());
    let s = |p: &Path| abs(p).to_string_lossy().into_owned();
    // Every process uses its default LCM URL (lcm::DEFAULT_URL, udpm on the isolated lo).
    let mut url = lcm::DEFAULT_URL.to_string();
    let mut guest_plan = None;
    let floor_s = duration_s.clamp(FLOOR_SECONDS.0, FLOOR_SECONDS.1);
    let mut controller = ProcSpec {
        name: "controller".into(),
        program: bin("controller")?,
        args: vec![s(&controller_cfg)],
        after_joint_status: true,
        in_guest: false,
    };
    let (procs, arm_when) = match topology {
        Topology::Sim => (
            vec![
                ProcSpec {
                    name: "sim-plant".into(),
                    program: bin("sim-plant")?,
                    args: vec![s(&sc.plant)],
                    after_joint_status: false,
                    in_guest: false,
                },
                controller,
            ],
            ArmWhen::JointStatus,
        ),
        Topology::Hil => {
            let bridge_cfg = sc.bridge.clone().ok_or_else(|| {
                anyhow::anyhow!(
                    "{}: field `bridge` is needed for the hil topology",
                    sc.source.display()
                )
            })?;
            need_file(&bridge_cfg, "bridge config")?;
            let guest = crate::vcan::VcanEnv::new(Default::default())
                .is_ok_and(|e| e.backend_name() == "uml");
            let bridge_cfg = if guest {
                guest_bridge_config(&bridge_cfg, &run_dir)?
            } else {
                bridge_cfg
            };
            if guest {
                // The link to the guest needs TTL 1 (see vcan::LINK_LCM_URL).
                url = crate::vcan::LINK_LCM_URL.to_string();
            }
            let lcm_url = ["--lcm-url".to_string(), url.clone()];
            // The controller, with its QP worker, runs on the host's other CPU, as on a lab PC;
            // only the bridge and the drives sit in the vcan machine, both SCHED_FIFO 70; on
            // the host the controller above the time-shared recorder. Every LCM message costs each receiving process in the guest ~5
            // syscalls (~40 us): the estimate and reference go out at 250 Hz, the truth at
            // 100 Hz. The bridge stamps joint status in the guest's clock, virtual-drives its
            // camera in the plant's: the controller places frames by arrival minus their own
            // latency.
            controller.args.extend(
                [
                    "--rt-priority",
                    "50",
                    "--publish-every",
                    "4",
                    "--camera-time",
                    "arrival",
                ]
                .map(String::from),
            );
            controller.args.extend(lcm_url.clone());
            let mut drives_args = vec![
                s(&sc.plant),
                "--ifaces".into(),
                "vcan0,vcan1".into(),
                // The guest freezes whole for tens of ms when the host is busy
                // (see GUEST_WATCHDOG_US); the drives' default SYNC-loss limit of 3 cycles
                // trips on that.
                "--sync-loss-cycles".into(),
                "100".into(),
                // The bridge's priority: woken by the first bus's answers from above, it
                // would preempt the second bus's (virtual-drives yields after answering).
                "--rt-priority".into(),
                "70".into(),
                "--truth-every".into(),
                "10".into(),
            ];
            drives_args.extend(lcm_url.clone());
            // In a UML guest the candump goes to the guest's tmpfs and is copied out at the
            // end: writes through hostfs stall the whole guest.
            let candump = if guest {
                PathBuf::from(GUEST_CANDUMP)
            } else {
                run_dir.join(CANDUMP_LOG)
            };
            let mut bridge_args = vec![
                s(&bridge_cfg),
                // The bridge records the bus itself: a candump process would cost a syscall
                // per frame in the UML guest. It sees every frame (it is the only master; the
                // drives only answer it).
                "--candump".into(),
                candump.to_string_lossy().into_owned(),
                "--rt-priority".into(),
                "70".into(),
                // Each SYNC follows the controller's command: 60 s beside a busy host,
                // command -> feedback p50 337 us vs 497 on the bridge's own grid, missed
                // slots 1.5 % vs 4.3 %.
                "--sync-on-command".into(),
            ];
            bridge_args.extend(lcm_url);
            guest_plan = Some(GuestPlan {
                uml: guest,
                tap: GUEST_TAP.into(),
                floor: Some(FloorRun {
                    program: bin("can-floor")?,
                    seconds: floor_s,
                }),
                timeout_s: duration_s + 20.0 + floor_s + 60.0,
                copy_out: if guest {
                    vec![(candump, run_dir.join(CANDUMP_LOG))]
                } else {
                    Vec::new()
                },
            });
            (
                vec![
                    ProcSpec {
                        name: "virtual-drives".into(),
                        program: bin("virtual-drives")?,
                        args: drives_args,
                        after_joint_status: false,
                        in_guest: true,
                    },
                    ProcSpec {
                        name: "hil-bridge".into(),
                        program: bin("hil-bridge")?,
                        args: bridge_args,
                        after_joint_status: false,
                        in_guest: true,
                    },
                    controller,
                ],
                ArmWhen::DrivesReady,
            )
        }
    };
    let plan = Plan {
        scenario: sc.name.clone(),
        run_dir: run_dir.clone(),
        log: run_dir.join(RUN_LOG),
        lcm_url: url,
        duration_s,
        startup_timeout_s: 20.0 + guest_plan.as_ref().map_or(0.0, |_| floor_s),
        stop_grace_s: 2.0,
        arm_when,
        procs,
        progress_file: None,
        guest: guest_plan,
        await_controller_status: true,
    };
    let text = serde_json::to_string_pretty(&plan)?;
    std::fs::write(run_dir.join(PLAN_JSON), text)?;
    std::fs::copy(&sc.source, run_dir.join("scenario.toml"))?;
    Ok((sc, plan))
}

/// Watchdog of hil-bridge in the UML guest [us]: zero torque, quick stop. It runs from the
/// session's first command; the guest freezes whole for milliseconds when the host is busy
/// (hypervisor steal), and after a freeze the bridge runs before the controller's next
/// command has crossed the link. 20 ms gives zero torque for the cycle or two until that
/// command; a quick stop needs a command stream gone for 100 ms. The 3/5 ms of
/// `hil-bridge/bridge.toml` are covered under simulated time in hil-bridge's tests; the
/// bridge's exit stats count the zero-torque cycles.
pub const GUEST_WATCHDOG_US: (u64, u64) = (20_000, 100_000);

/// `timeouts.feedback_loss_cycles` of hil-bridge in the UML guest (shipped: 10).
pub const GUEST_FEEDBACK_LOSS_CYCLES: i64 = 100;

/// Writes `bridge.toml` into the run directory: the scenario's bridge config with the guest
/// watchdog ([`GUEST_WATCHDOG_US`]) and feedback-loss allowance
/// ([`GUEST_FEEDBACK_LOSS_CYCLES`]); returns its path.
fn guest_bridge_config(src: &Path, run_dir: &Path) -> anyhow::Result<PathBuf> {
    let text = std::fs::read_to_string(src)
        .map_err(|e| anyhow::anyhow!("bridge config {}: {e}", src.display()))?;
    let mut t: toml::Table = toml::from_str(&text)
        .map_err(|e| anyhow::anyhow!("bridge config {}: {e}", src.display()))?;
    let timeouts = t
        .entry("timeouts")
        .or_insert_with(|| toml::Value::Table(toml::Table::new()));
    let toml::Value::Table(timeouts) = timeouts else {
        anyhow::bail!("bridge config {}: `timeouts` is not a table", src.display());
    };
    let (zero, stop) = GUEST_WATCHDOG_US;
    timeouts.insert("watchdog_us".into(), toml::Value::Integer(zero as i64));
    timeouts.insert(
        "watchdog_quick_stop_us".into(),
        toml::Value::Integer(stop as i64),
    );
    // The drive program misses slots for several ms at a time under host load: the same
    // allowance as the drives' SYNC-loss limit (`--sync-loss-cycles 100`), not the shipped 10.
    timeouts.insert(
        "feedback_loss_cycles".into(),
        toml::Value::Integer(GUEST_FEEDBACK_LOSS_CYCLES),
    );
    let out = run_dir.join("bridge.toml");
    let header = format!(
        "# {} with the UML guest's watchdog (tests/src/bench/mod.rs, GUEST_WATCHDOG_US)\n",
        src.display()
    );
    std::fs::write(&out, header + &toml::to_string(&t)?)
        .map_err(|e| anyhow::anyhow!("{}: {e}", out.display()))?;
    Ok(out)
}

/// Runs the inner supervisor for `plan` in a fresh network and PID namespace and returns its
/// outcome: LCM on `lo` (sim, or hil where the host has vcan), or on a tap device that links
/// the namespace to the UML guest of a hil run. Ctrl-C reaches the inner supervisor, which
/// shuts down in order; this process only waits for it.
pub fn execute(plan: &Plan, topology: Topology) -> anyhow::Result<Outcome> {
    let me = std::env::current_exe()?;
    let plan_path = plan.run_dir.join(PLAN_JSON);
    supervise::catch_stop_signals();
    let net_setup = match &plan.guest {
        Some(g) if g.uml => crate::vcan::link_host_setup(&g.tap),
        _ => crate::netns::LO_MULTICAST_SETUP.to_string(),
    };
    if let Some(g) = &plan.guest {
        println!(
            "bench: {} topology, vcan in {}",
            topology.name(),
            if g.uml {
                "a UML guest (LCM over a tap link to it)"
            } else {
                "the bench's namespace"
            }
        );
    }
    let mut c = Command::new("unshare");
    // --pid --fork --kill-child: the supervisor is PID 1 of a new PID namespace, so every
    // process of the run (the UML guest too) dies with it whatever happens.
    c.args(["--net", "--pid", "--fork", "--kill-child"]);
    // SAFETY: getuid has no failure mode.
    if unsafe { libc::getuid() } != 0 {
        c.arg("--map-root-user");
    }
    c.arg("/bin/sh")
        .arg("-c")
        .arg(format!("{net_setup} && exec \"$@\""))
        .arg("sh")
        .arg(&me)
        .arg("supervise")
        .arg(&plan_path);
    // Own process group: a Ctrl-C reaches only this process, which forwards one SIGINT to
    // the group (unshare ignores it, the supervisor shuts down in order).
    c.process_group(0);
    let mut child = c
        .spawn()
        .map_err(|e| anyhow::anyhow!("starting unshare (util-linux): {e}"))?;
    let mut forwarded = false;
    let st = loop {
        // Woken by the child's exit or by a stop signal (then forwarded once).
        if let Some(st) = supervise::wait_child_or_stop(&mut child, Duration::from_secs(60))? {
            break st;
        }
        if supervise::stop_requested() && !forwarded {
            forwarded = true;
            if let Ok(pid) = libc::pid_t::try_from(child.id()) {
                // SAFETY: plain syscall to the process group we created.
                unsafe {
                    libc::kill(-pid, libc::SIGINT);
                }
            }
        }
    };
    let p = plan.run_dir.join(supervise::OUTCOME_JSON);
    let text = std::fs::read_to_string(&p).map_err(|e| {
        anyhow::anyhow!(
            "the bench supervisor ended ({st}) without writing {}: {e}",
            p.display()
        )
    })?;
    Ok(serde_json::from_str(&text)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn utc_stamps_match_known_dates() {
        assert_eq!(utc_stamp(0), "19700101-000000");
        // 2026-12-13 10:20:30 UTC.
        assert_eq!(utc_stamp(1_797_157_230), "20261213-102030");
        // Leap day 2024-02-29 23:59:59 UTC.
        assert_eq!(utc_stamp(1_709_251_199), "20240229-235959");
    }

    #[test]
    fn names_resolve_into_scenarios_and_paths_stay() {
        assert_eq!(
            resolve_scenario("m16ib_jacobian"),
            scenarios_dir().join("m16ib_jacobian.toml")
        );
        assert_eq!(resolve_scenario("x/y.toml"), PathBuf::from("x/y.toml"));
    }
}
