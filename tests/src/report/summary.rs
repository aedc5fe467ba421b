//! Markdown renderings of [`Metrics`]: one run, and two runs side by side.

use std::fmt::Write;

use super::metrics::Metrics;

/// One row of the summary table: label, unit, and the value of a run if it has one.
struct Row {
    label: &'static str,
    unit: &'static str,
    value: fn(&Metrics) -> Option<f64>,
}

const ROWS: &[Row] = &[
    Row {
        label: "duration",
        unit: "s",
        value: |m| Some(m.duration_s),
    },
    Row {
        label: "initial position error",
        unit: "mm",
        value: |m| {
            m.tracking
                .as_ref()
                .map(|t| t.initial_position_error_m * 1e3)
        },
    },
    Row {
        label: "convergence time",
        unit: "s",
        value: |m| m.tracking.as_ref().and_then(|t| t.convergence_time_s),
    },
    Row {
        label: "steady-state RMS position error",
        unit: "mm",
        value: |m| {
            m.tracking
                .as_ref()
                .and_then(|t| t.steady_rms_position_m)
                .map(|x| x * 1e3)
        },
    },
    Row {
        label: "steady-state max position error",
        unit: "mm",
        value: |m| {
            m.tracking
                .as_ref()
                .and_then(|t| t.steady_max_position_m)
                .map(|x| x * 1e3)
        },
    },
    Row {
        label: "steady-state RMS orientation error",
        unit: "mrad",
        value: |m| {
            m.tracking
                .as_ref()
                .and_then(|t| t.steady_rms_orientation_rad)
                .map(|x| x * 1e3)
        },
    },
    Row {
        label: "approach angle to x",
        unit: "deg",
        value: |m| m.tracking.as_ref().and_then(|t| t.approach_angle_deg),
    },
    Row {
        label: "VSDC residual RMS (estimate - truth)",
        unit: "mm",
        value: |m| {
            m.tracking
                .as_ref()
                .and_then(|t| t.vsdc_residual_rms_m)
                .map(|x| x * 1e3)
        },
    },
    Row {
        label: "worst torque excess over limit",
        unit: "%",
        value: |m| m.torque.as_ref().map(|t| t.worst_excess_percent),
    },
    Row {
        label: "steps over a torque limit",
        unit: "%",
        value: |m| {
            m.torque
                .as_ref()
                .filter(|t| t.commands > 0)
                .map(|t| 100.0 * t.commands_over_limit as f64 / t.commands as f64)
        },
    },
    Row {
        label: "worst measured torque excess",
        unit: "%",
        value: |m| {
            m.torque
                .as_ref()
                .and_then(|t| t.measured_worst_excess_percent)
        },
    },
    Row {
        label: "cycle period p50",
        unit: "us",
        value: |m| m.controller.as_ref().and_then(|c| c.period_p50_us),
    },
    Row {
        label: "cycle period p99",
        unit: "us",
        value: |m| m.controller.as_ref().and_then(|c| c.period_p99_us),
    },
    Row {
        label: "cycle period max",
        unit: "us",
        value: |m| m.controller.as_ref().and_then(|c| c.period_max_us),
    },
    Row {
        label: "controller overruns",
        unit: "",
        value: |m| m.controller.as_ref().map(|c| c.total_overruns as f64),
    },
    Row {
        label: "cycle compute time max",
        unit: "us",
        value: |m| m.controller.as_ref().and_then(|c| c.compute_time_max_us),
    },
    Row {
        label: "QP fallbacks",
        unit: "",
        value: |m| m.controller.as_ref().map(|c| c.qp_fallbacks as f64),
    },
    Row {
        label: "QP solve time p50",
        unit: "us",
        value: |m| m.controller.as_ref().and_then(|c| c.qp_solve_p50_us),
    },
    Row {
        label: "QP solve time p99",
        unit: "us",
        value: |m| m.controller.as_ref().and_then(|c| c.qp_solve_p99_us),
    },
    Row {
        label: "QP solve time max",
        unit: "us",
        value: |m| m.controller.as_ref().and_then(|c| c.qp_solve_max_us),
    },
    Row {
        label: "dropped messages (seq gaps)",
        unit: "",
        value: |m| Some(m.dropped_messages as f64),
    },
    Row {
        label: "messages the recorder lost (socket overflow, fragments)",
        unit: "",
        value: |m| m.recorder.map(|r| r.dropped() as f64),
    },
    Row {
        label: "undecodable messages",
        unit: "",
        value: |m| Some(m.undecodable_messages as f64),
    },
    Row {
        label: "bridge overruns",
        unit: "",
        value: |m| m.bridge_overruns.map(|x| x as f64),
    },
    Row {
        label: "worst bus load",
        unit: "%",
        value: |m| m.buses.iter().map(|b| b.load_max * 100.0).reduce(f64::max),
    },
];

fn fmt(v: Option<f64>) -> String {
    match v {
        None => "-".into(),
        Some(x) if !x.is_finite() => "-".into(),
        // Integral to display precision: no decimals (counts, round numbers).
        Some(x) if ((x * 1e3).round() / 1e3).fract() == 0.0 && x.abs() < 1e9 => format!("{x:.0}"),
        Some(x) if x.abs() >= 100.0 => format!("{x:.1}"),
        Some(x) => format!("{x:.3}"),
    }
}

fn label(r: &Row) -> String {
    if r.unit.is_empty() {
        r.label.to_string()
    } else {
        format!("{} [{}]", r.label, r.unit)
    }
}

/// The run summary: metric table, then per-channel counts and per-bus figures.
pub fn markdown(m: &Metrics) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "# Run report\n");
    if let Some(log) = &m.log {
        let _ = writeln!(s, "Log: `{log}`\n");
    }
    let _ = writeln!(
        s,
        "Tracking error is `HIL_KVS_REFERENCE.pose_error` (target minus wrist point) while the \
         target estimate is valid; converged once it stays below {:.1} mm. Torque excess: {} \
         against the limits {:?} Nm.\n",
        m.params.convergence_threshold_m * 1e3,
        m.torque
            .as_ref()
            .map_or("no torque samples or limits", |t| t.source.describe()),
        m.params.torque_limits
    );
    let _ = writeln!(s, "| metric | value |\n|---|---|");
    for r in ROWS {
        let _ = writeln!(s, "| {} | {} |", label(r), fmt((r.value)(m)));
    }
    if let Some(t) = &m.tracking {
        let _ = writeln!(
            s,
            "\nSteady-state window: {:.2} s to {:.2} s{}.",
            t.steady_window_s[0],
            t.steady_window_s[1],
            if t.convergence_time_s.is_none() {
                " (did not converge: last quarter of the run)"
            } else {
                ""
            }
        );
    }
    if let Some(t) = &m.torque {
        let _ = writeln!(
            s,
            "\n## Torque per joint\n\nWorst excess on joint {} at {} s; {} steps.\n\n\
             | joint | limit [Nm] | peak abs(tau) / limit | worst excess [%] | steps over limit [%] |\n\
             |---|---|---|---|---|",
            t.worst_joint.map_or("-".into(), |j| (j + 1).to_string()),
            fmt(t.worst_time_s),
            t.commands
        );
        for (j, l) in t.limits_nm.iter().enumerate() {
            let at = |v: &[f64]| v.get(j).copied();
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {} |",
                j + 1,
                fmt(Some(*l)),
                fmt(at(&t.peak_ratio)),
                fmt(at(&t.worst_excess_percent_per_joint)),
                fmt(at(&t.over_fraction_per_joint).map(|f| f * 100.0))
            );
        }
    }
    let _ = writeln!(
        s,
        "\n## Channels\n\n| channel | events | rate [Hz] | dropped | out of order | undecodable | older layout |\n|---|---|---|---|---|---|---|"
    );
    for (name, c) in &m.channels {
        let _ = writeln!(
            s,
            "| {name} | {} | {:.1} | {} | {} | {} | {} |",
            c.events, c.rate_hz, c.dropped, c.out_of_order, c.undecodable, c.legacy
        );
    }
    if m.channels.values().any(|c| c.legacy > 0) {
        let _ = writeln!(
            s,
            "\n\"older layout\": messages recorded before a field was added to their type, \
             decoded with the added fields absent (NaN)."
        );
    }
    if m.unknown_channel_events > 0 {
        let _ = writeln!(
            s,
            "\nEvents on unknown channels: {}",
            m.unknown_channel_events
        );
    }
    if !m.buses.is_empty() {
        let _ = writeln!(
            s,
            "\n## CAN buses\n\n| bus | load mean [%] | load max [%] | error frames | tx dropped | worst state |\n|---|---|---|---|---|---|"
        );
        for b in &m.buses {
            let _ = writeln!(
                s,
                "| {} | {:.1} | {:.1} | {} | {} | {} |",
                b.name,
                b.load_mean * 100.0,
                b.load_max * 100.0,
                b.error_frames,
                b.tx_dropped,
                b.worst_state
            );
        }
    }
    if let Some(t) = &m.timing {
        s.push_str(&t.markdown());
    }
    s
}

/// Two runs side by side, with B minus A where both have a value.
pub fn compare_markdown(a_name: &str, a: &Metrics, b_name: &str, b: &Metrics) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "# Run comparison\n\nA: `{a_name}`  \nB: `{b_name}`\n");
    let _ = writeln!(s, "| metric | A | B | B - A |\n|---|---|---|---|");
    for r in ROWS {
        let (va, vb) = ((r.value)(a), (r.value)(b));
        let d = va.zip(vb).map(|(x, y)| y - x);
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} |",
            label(r),
            fmt(va),
            fmt(vb),
            fmt(d)
        );
    }
    let source = |m: &Metrics| m.torque.as_ref().map(|t| t.source);
    if let (Some(sa), Some(sb)) = (source(a), source(b))
        && sa != sb
    {
        let _ = writeln!(
            s,
            "\nThe torque excesses are not comparable: A uses {}, B uses {}.",
            sa.describe(),
            sb.describe()
        );
    }
    s
}
