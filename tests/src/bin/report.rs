//! `report`: the run report from an LCM log, or two runs side by side.
//!
//! ```text
//! report runs/<run>/run.lcm --scenario scenarios/m16ib_constrained.toml   # plots + summary
//! report compare runs/<jacobian> runs/<constrained>                       # side by side
//! ```

use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, Parser, Subcommand};
use hil_tests::bench::scenario::BenchScenario;
use hil_tests::report::{self, MetricParams};

#[derive(Parser, Debug)]
#[command(about = "Run report (plots, Markdown and JSON summary) from an LCM log")]
#[command(args_conflicts_with_subcommands = true)]
struct Cli {
    #[command(subcommand)]
    cmd: Option<Cmd>,
    #[command(flatten)]
    make: MakeArgs,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Two runs side by side: report directories, summary.json files or LCM logs.
    Compare {
        a: PathBuf,
        b: PathBuf,
        /// Also write the comparison to this Markdown file.
        #[arg(long)]
        out: Option<PathBuf>,
        #[command(flatten)]
        params: ParamArgs,
    },
}

#[derive(Args, Debug)]
struct MakeArgs {
    /// LCM log (lcm-logger format).
    log: Option<PathBuf>,
    /// Report directory (default: the log's directory).
    #[arg(long)]
    out: Option<PathBuf>,
    #[command(flatten)]
    params: ParamArgs,
}

#[derive(Args, Debug)]
struct ParamArgs {
    /// Bench scenario (scenarios/*.toml): torque limits and metric parameters from it.
    #[arg(long)]
    scenario: Option<PathBuf>,
    /// Motor torque limits [Nm], comma separated, in joint order (overrides the scenario's).
    #[arg(long, value_delimiter = ',')]
    torque_limits: Option<Vec<f64>>,
    /// Convergence threshold on the position error [m].
    #[arg(long)]
    threshold: Option<f64>,
}

impl ParamArgs {
    fn params(&self) -> anyhow::Result<MetricParams> {
        let mut p = match &self.scenario {
            Some(s) => BenchScenario::load(s)?.metric_params()?,
            None => MetricParams::default(),
        };
        if let Some(l) = &self.torque_limits {
            anyhow::ensure!(
                l.iter().all(|x| x.is_finite() && *x > 0.0),
                "--torque-limits: every limit must be a positive number, got {l:?}"
            );
            p.torque_limits = l.clone();
        }
        if let Some(t) = self.threshold {
            anyhow::ensure!(t > 0.0, "--threshold must be positive, got {t}");
            p.convergence_threshold_m = t;
        }
        Ok(p)
    }
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.cmd {
        Some(Cmd::Compare { a, b, out, params }) => {
            let p = params.params()?;
            let ma =
                report::load_metrics(&a, &p).with_context(|| format!("run A {}", a.display()))?;
            let mb =
                report::load_metrics(&b, &p).with_context(|| format!("run B {}", b.display()))?;
            let md = report::summary::compare_markdown(
                &a.display().to_string(),
                &ma,
                &b.display().to_string(),
                &mb,
            );
            print!("{md}");
            if let Some(out) = out {
                std::fs::write(&out, &md).with_context(|| format!("writing {}", out.display()))?;
            }
        }
        None => {
            let Some(log) = cli.make.log else {
                anyhow::bail!("no log given: report <LOG> [--out DIR] or report compare <A> <B>");
            };
            let dir = match cli.make.out {
                Some(d) => d,
                None => log
                    .parent()
                    .map(|p| p.to_path_buf())
                    .unwrap_or_else(|| PathBuf::from(".")),
            };
            let r = report::write_report(&log, &dir, &cli.make.params.params()?)?;
            print!("{}", r.markdown);
            eprintln!(
                "report: wrote {} files into {}",
                r.files.len(),
                dir.display()
            );
        }
    }
    Ok(())
}
