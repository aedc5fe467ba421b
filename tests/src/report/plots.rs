//! PNG plots of a run in the spirit of the paper's figures (plotters, bitmap backend).

use std::path::{Path, PathBuf};

use plotters::coord::Shift;
use plotters::prelude::*;

use super::ReportError;
use super::log::RunLog;
use super::metrics::{
    MetricParams, TorqueSource, command_periods_us, torque_samples, tracked_references,
    tracking_error,
};

type Area<'a> = DrawingArea<BitMapBackend<'a>, Shift>;
type Points = Vec<(f64, f64)>;

/// At most this many points per drawn series; longer series are decimated by a stride.
const MAX_POINTS: usize = 4000;

fn decimate(v: Points) -> Points {
    let stride = v.len().div_ceil(MAX_POINTS).max(1);
    v.into_iter().step_by(stride).collect()
}

fn plot_err<E: std::fmt::Display>(file: &Path) -> impl Fn(E) -> ReportError + '_ {
    move |e| ReportError::Plot {
        file: file.to_owned(),
        detail: e.to_string(),
    }
}

fn range(vals: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = vals
        .filter(|x| x.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), x| {
            (l.min(x), h.max(x))
        });
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    let pad = ((hi - lo) * 0.05).max(1e-9 + lo.abs() * 1e-3);
    (lo - pad, hi + pad)
}

struct Series<'s> {
    name: &'s str,
    color: RGBColor,
    points: Points,
}

/// One line chart; `hlines` are dashed horizontal references (limits, thresholds).
fn chart(
    area: &Area,
    file: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: Vec<Series>,
    hlines: &[f64],
) -> Result<(), ReportError> {
    let e = plot_err(file);
    let series: Vec<Series> = series
        .into_iter()
        .map(|s| Series {
            points: decimate(s.points),
            ..s
        })
        .collect();
    let (x0, x1) = range(series.iter().flat_map(|s| s.points.iter().map(|p| p.0)));
    let (y0, y1) = range(
        series
            .iter()
            .flat_map(|s| s.points.iter().map(|p| p.1))
            .chain(hlines.iter().copied()),
    );
    let mut c = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 18))
        .margin(8)
        .x_label_area_size(30)
        .y_label_area_size(60)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(&e)?;
    c.configure_mesh()
        .x_desc(x_label)
        .y_desc(y_label)
        .draw()
        .map_err(&e)?;
    for &h in hlines {
        c.draw_series(DashedLineSeries::new(
            [(x0, h), (x1, h)],
            6,
            4,
            RED.stroke_width(1),
        ))
        .map_err(&e)?;
    }
    let named = series.len() > 1;
    for s in series {
        let color = s.color;
        let drawn = c
            .draw_series(LineSeries::new(s.points, color.stroke_width(1)))
            .map_err(&e)?;
        if named {
            drawn
                .label(s.name)
                .legend(move |(x, y)| PathElement::new([(x, y), (x + 16, y)], color));
        }
    }
    if named {
        c.configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(&e)?;
    }
    Ok(())
}

fn no_data(area: &Area, file: &Path, what: &str) -> Result<(), ReportError> {
    area.draw(&Text::new(
        format!("no {what} in this log"),
        (20, 20),
        ("sans-serif", 18),
    ))
    .map_err(plot_err(file))
}

fn open<'a>(file: &'a Path, size: (u32, u32)) -> Result<Area<'a>, ReportError> {
    let root = BitMapBackend::new(file, size).into_drawing_area();
    root.fill(&WHITE).map_err(plot_err(file))?;
    Ok(root)
}

const COLORS: [RGBColor; 3] = [
    RGBColor(0, 90, 200),
    RGBColor(0, 150, 60),
    RGBColor(200, 0, 160),
];

/// Target vs wrist point per axis (Fig 6). The wrist point is the estimated target minus
/// `pose_error` at the latest estimate received before each reference.
fn target_wrist(log: &RunLog, file: &Path) -> Result<(), ReportError> {
    let root = open(file, (1000, 900))?;
    if log.reference.is_empty() && log.estimate.is_empty() && log.truth.is_empty() {
        return no_data(&root, file, "target or reference");
    }
    let est = &log.estimate;
    for (axis, area) in root.split_evenly((3, 1)).iter().enumerate() {
        let truth: Points = log
            .truth
            .iter()
            .map(|(t, m)| (*t, m.position[axis]))
            .collect();
        let estimate: Points = est
            .iter()
            .filter(|(_, m)| m.valid)
            .map(|(t, m)| (*t, m.position[axis]))
            .collect();
        let wrist: Points = log
            .reference
            .iter()
            .filter_map(|(t, r)| {
                let i = est.partition_point(|(te, _)| te <= t);
                let (_, e) = est[..i].iter().rev().find(|(_, e)| e.valid)?;
                Some((*t, e.position[axis] - r.pose_error[axis]))
            })
            .collect();
        let name = ["x", "y", "z"][axis];
        chart(
            area,
            file,
            &format!("target vs wrist point, {name}"),
            "t [s]",
            &format!("{name} [m]"),
            vec![
                Series {
                    name: "target truth",
                    color: BLACK,
                    points: truth,
                },
                Series {
                    name: "target estimate (VSDC)",
                    color: COLORS[0],
                    points: estimate,
                },
                Series {
                    name: "wrist point",
                    color: COLORS[1],
                    points: wrist,
                },
            ]
            .into_iter()
            .filter(|s| !s.points.is_empty())
            .collect(),
            &[],
        )?;
    }
    root.present().map_err(plot_err(file))
}

fn error_norm(log: &RunLog, p: &MetricParams, file: &Path) -> Result<(), ReportError> {
    let root = open(file, (1000, 700))?;
    let err = tracking_error(log);
    if err.is_empty() {
        return no_data(&root, file, "KVS reference");
    }
    let areas = root.split_evenly((2, 1));
    chart(
        &areas[0],
        file,
        "position error norm |e_p|",
        "t [s]",
        "[mm]",
        vec![Series {
            name: "|e_p|",
            color: COLORS[0],
            points: err.iter().map(|e| (e.0, e.1 * 1e3)).collect(),
        }],
        &[p.convergence_threshold_m * 1e3],
    )?;
    chart(
        &areas[1],
        file,
        "orientation error norm |e_r|",
        "t [s]",
        "[mrad]",
        vec![Series {
            name: "|e_r|",
            color: COLORS[2],
            points: err.iter().map(|e| (e.0, e.2 * 1e3)).collect(),
        }],
        &[],
    )?;
    root.present().map_err(plot_err(file))
}

/// RDC torque demand (before the clamp), commanded and measured motor torque per joint
/// against its limits (Figs 8, 10, 12).
fn torques(log: &RunLog, p: &MetricParams, file: &Path) -> Result<(), ReportError> {
    let (source, samples) = torque_samples(log);
    let demand: Vec<(f64, &[f64])> = if source == TorqueSource::KvsDemand {
        samples
    } else {
        Vec::new()
    };
    let n = log
        .commands
        .iter()
        .map(|(_, c)| c.tau_motor.len())
        .chain(log.status.iter().map(|(_, s)| s.tau_measured.len()))
        .chain(demand.iter().map(|(_, d)| d.len()))
        .max()
        .unwrap_or(0);
    let root = open(file, (1000, 220 * n.clamp(1, 12) as u32))?;
    if n == 0 {
        return no_data(&root, file, "joint command or status");
    }
    for (j, area) in root.split_evenly((n.min(12), 1)).iter().enumerate() {
        let cmd: Points = log
            .commands
            .iter()
            .filter_map(|(t, c)| c.tau_motor.get(j).map(|x| (*t, *x)))
            .collect();
        let meas: Points = log
            .status
            .iter()
            .filter_map(|(t, s)| s.tau_measured.get(j).map(|x| (*t, *x)))
            .collect();
        let dem: Points = demand
            .iter()
            .filter_map(|(t, d)| d.get(j).map(|x| (*t, *x)))
            .collect();
        let lim: Vec<f64> = p.torque_limits.get(j).map_or(Vec::new(), |l| vec![*l, -*l]);
        chart(
            area,
            file,
            &format!("joint {} motor torque", j + 1),
            "t [s]",
            "[Nm]",
            vec![
                Series {
                    name: "RDC demand before clamp (HIL_KVS_REFERENCE)",
                    color: COLORS[2],
                    points: dem,
                },
                Series {
                    name: "commanded (HIL_JOINT_COMMAND)",
                    color: COLORS[0],
                    points: cmd,
                },
                Series {
                    name: "measured (HIL_JOINT_STATUS)",
                    color: COLORS[1],
                    points: meas,
                },
            ]
            .into_iter()
            .filter(|s| !s.points.is_empty())
            .collect(),
            &lim,
        )?;
    }
    root.present().map_err(plot_err(file))
}

/// The relative approach path, target minus wrist point (Fig 7).
fn approach(log: &RunLog, file: &Path) -> Result<(), ReportError> {
    let root = open(file, (1000, 500))?;
    let refs = tracked_references(log);
    if refs.is_empty() {
        return no_data(&root, file, "KVS reference with a valid estimate");
    }
    let areas = root.split_evenly((1, 2));
    for (k, area) in areas.iter().enumerate() {
        let axis = k + 1;
        let pts: Points = refs
            .iter()
            .map(|(_, r)| (r.pose_error[0] * 1e3, r.pose_error[axis] * 1e3))
            .collect();
        let name = ["x", "y", "z"][axis];
        chart(
            area,
            file,
            &format!("relative approach path, x-{name}"),
            "e_x [mm]",
            &format!("e_{name} [mm]"),
            vec![Series {
                name: "e_p",
                color: COLORS[2],
                points: pts,
            }],
            &[],
        )?;
    }
    root.present().map_err(plot_err(file))
}

/// Histogram of the command period and the QP solve times over the run.
fn cycle_and_qp(log: &RunLog, file: &Path) -> Result<(), ReportError> {
    let root = open(file, (1000, 700))?;
    let e = plot_err(file);
    let areas = root.split_evenly((2, 1));
    let periods = command_periods_us(log);
    if periods.is_empty() {
        no_data(&areas[0], file, "joint command period")?;
    } else {
        let (lo, hi) = range(periods.iter().copied());
        let bins = 60usize;
        let w = (hi - lo) / bins as f64;
        let mut counts = vec![0u32; bins];
        for p in &periods {
            let b = (((p - lo) / w) as usize).min(bins - 1);
            counts[b] += 1;
        }
        let top = counts.iter().copied().max().unwrap_or(1) as f64;
        let mut c = ChartBuilder::on(&areas[0])
            .caption(
                "controller cycle period (HIL_JOINT_COMMAND utime)",
                ("sans-serif", 18),
            )
            .margin(8)
            .x_label_area_size(30)
            .y_label_area_size(60)
            .build_cartesian_2d(lo..hi, (0.5..top * 2.0).log_scale())
            .map_err(&e)?;
        c.configure_mesh()
            .x_desc("period [us]")
            .y_desc("cycles (log)")
            .draw()
            .map_err(&e)?;
        c.draw_series(
            counts
                .iter()
                .enumerate()
                .filter(|(_, n)| **n > 0)
                .map(|(i, n)| {
                    let x = lo + i as f64 * w;
                    Rectangle::new([(x, 0.5), (x + w, *n as f64)], COLORS[0].filled())
                }),
        )
        .map_err(&e)?;
    }
    let solves: Points = log
        .controller
        .iter()
        .filter(|(_, s)| s.qp_status != lcmtypes::hil::ControllerStatus::QP_NOT_RUN)
        .map(|(t, s)| (*t, s.qp_solve_time_us))
        .collect();
    if solves.is_empty() {
        no_data(&areas[1], file, "QP solve")?;
    } else {
        chart(
            &areas[1],
            file,
            "QP solve time (HIL_CONTROLLER_STATUS)",
            "t [s]",
            "[us]",
            vec![Series {
                name: "solve",
                color: COLORS[2],
                points: solves,
            }],
            &[],
        )?;
    }
    root.present().map_err(plot_err(file))
}

/// Writes every plot into `dir`; returns the files written.
pub fn write_all(log: &RunLog, p: &MetricParams, dir: &Path) -> Result<Vec<PathBuf>, ReportError> {
    let files: Vec<PathBuf> = [
        "target_wrist.png",
        "error_norm.png",
        "torque.png",
        "approach.png",
        "cycle_qp.png",
    ]
    .iter()
    .map(|f| dir.join(f))
    .collect();
    target_wrist(log, &files[0])?;
    error_norm(log, p, &files[1])?;
    torques(log, p, &files[2])?;
    approach(log, &files[3])?;
    cycle_and_qp(log, &files[4])?;
    Ok(files)
}
