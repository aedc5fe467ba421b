//! The run report: decode an LCM log ([`log`]), compute the metrics ([`metrics`], which says
//! where each one comes from), draw the plots ([`plots`]) and write the summary in Markdown and
//! JSON ([`summary`]). Works on the log of a run just made or any earlier one.
//!
//! ```no_run
//! use hil_tests::report::{self, MetricParams};
//! let params = MetricParams { torque_limits: vec![4.0, 4.0, 2.0, 2.0, 1.0, 1.0], ..Default::default() };
//! let r = report::write_report("runs/x/run.lcm".as_ref(), "runs/x".as_ref(), &params).unwrap();
//! println!("{}", r.markdown);
//! ```

pub mod log;
pub mod metrics;
pub mod plots;
pub mod summary;
pub mod timing;

use std::path::{Path, PathBuf};

pub use log::RunLog;
pub use metrics::{MetricParams, Metrics, compute};

/// File names inside a report directory.
pub const SUMMARY_JSON: &str = "summary.json";
pub const SUMMARY_MD: &str = "summary.md";

#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error(transparent)]
    Log(#[from] lcm::log::LogError),
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("plot {}: {detail}", file.display())]
    Plot { file: PathBuf, detail: String },
    #[error("{}: {detail}", path.display())]
    Json { path: PathBuf, detail: String },
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> ReportError + '_ {
    move |source| ReportError::Io {
        path: path.to_owned(),
        source,
    }
}

/// What [`write_report`] produced.
#[derive(Debug, Clone)]
pub struct Report {
    pub metrics: Metrics,
    pub markdown: String,
    pub files: Vec<PathBuf>,
}

/// Reads `log_path`, writes the plots, `summary.md` and `summary.json` into `dir` (created if
/// missing).
pub fn write_report(
    log_path: &Path,
    dir: &Path,
    params: &MetricParams,
) -> Result<Report, ReportError> {
    write_run_report(log_path, dir, params, RunFacts::default())
}

/// What a run knows beyond its log: the recorder's own losses and, for hil runs, the timing
/// against the guest's floor.
#[derive(Debug, Clone, Default)]
pub struct RunFacts {
    pub recorder: Option<metrics::RecorderCounts>,
    pub timing: Option<timing::Timing>,
}

/// [`write_report`] with the run's [`RunFacts`] in the metrics and the summary.
pub fn write_run_report(
    log_path: &Path,
    dir: &Path,
    params: &MetricParams,
    facts: RunFacts,
) -> Result<Report, ReportError> {
    let log = RunLog::open(log_path)?;
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let mut metrics = compute(&log, params);
    metrics.recorder = facts.recorder;
    metrics.timing = facts.timing;
    let mut files = plots::write_all(&log, params, dir)?;
    let markdown = summary::markdown(&metrics);
    let md = dir.join(SUMMARY_MD);
    std::fs::write(&md, &markdown).map_err(io(&md))?;
    let js = dir.join(SUMMARY_JSON);
    let json = serde_json::to_string_pretty(&metrics).map_err(|e| ReportError::Json {
        path: js.clone(),
        detail: e.to_string(),
    })?;
    std::fs::write(&js, json).map_err(io(&js))?;
    files.extend([md, js]);
    Ok(Report {
        metrics,
        markdown,
        files,
    })
}

/// Metrics of a run given as a report directory (its `summary.json`), a `summary.json` itself,
/// or an LCM log (computed with `params`).
pub fn load_metrics(path: &Path, params: &MetricParams) -> Result<Metrics, ReportError> {
    let json = if path.is_dir() {
        Some(path.join(SUMMARY_JSON))
    } else if path.extension().is_some_and(|e| e == "json") {
        Some(path.to_owned())
    } else {
        None
    };
    match json {
        Some(js) => {
            let text = std::fs::read_to_string(&js).map_err(io(&js))?;
            serde_json::from_str(&text).map_err(|e| ReportError::Json {
                path: js,
                detail: e.to_string(),
            })
        }
        None => Ok(compute(&RunLog::open(path)?, params)),
    }
}

/// Motor torque limits [Nm] of a robot, in joint order, from its URDF and drives.toml.
pub fn torque_limits(urdf: &Path, drives: &Path) -> Result<Vec<f64>, robot_model::Error> {
    Ok(robot_model::Model::from_files(urdf, drives)?
        .torque_limits()
        .collect())
}
