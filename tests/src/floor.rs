//! The guest's timing floor and the hil timing goals measured against it (issue 14, point 4).
//!
//! The floor is what the machine itself gives a 1 kHz CAN loop, with nothing of the testbench
//! in it: `can-floor` (`src/bin/can-floor.rs`) runs a SCHED_FIFO absolute-deadline loop that
//! sends one classic frame per cycle on a vcan interface, and a second process echoes it back.
//! Run in the same guest, just before the hil programs, it prints one JSON line, a [`Floor`].
//! [`shell_line`] is the guest script line that runs it; [`Floor::from_stdout`] reads it back.
//!
//! The hil figures are then judged as ratios to that floor, not against absolute numbers that a
//! loaded host or a slower machine decides ([`ratio_goals`]):
//!
//! - missed-cycle rate <= 2 x the floor's miss rate ([`miss_rate_goal`]);
//! - command -> feedback p99 <= the floor's round-trip p99 + 300 µs ([`feedback_goal`]).
//!
//! Each gives a [`Goal`] (name, measured, limit, pass), for a Markdown table ([`markdown`])
//! or JSON.

use std::path::Path;

use serde::{Deserialize, Serialize};

/// What `can-floor` measured: one run of the bare 1 kHz loop plus CAN echo.
///
/// Cycles and missed slots are counted as the bridge counts them: a wake-up late by whole
/// periods skips those slots (`missed`) instead of catching up, and [`Floor::miss_rate`] is
/// `missed / (cycles + missed)`, the fraction the bridge prints as `missed_cycles N (x %)`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Floor {
    /// Cycles run (one frame sent in each, unless the send failed).
    pub cycles: u64,
    /// Slots lost to late wake-ups (skipped, not caught up).
    pub missed: u64,
    /// `missed / (cycles + missed)`, a fraction (not %).
    pub miss_rate: f64,
    /// Cycles whose echo came back at all (in the cycle or later).
    pub answered: u64,
    /// Cycles whose echo came back before the next deadline.
    pub answered_in_cycle: u64,
    /// Cycles whose echo never came back (including failed sends):
    /// `answered + unanswered == cycles`.
    pub unanswered: u64,
    /// Frames received that were not the first echo of a cycle of this run.
    pub stray_frames: u64,
    /// Sends the socket refused (queue full, interface down).
    pub send_errors: u64,
    /// Round trip send -> echo received, µs (1 µs bins). An echo that missed its cycle is
    /// timed at the wake-up that read it, so late ones count at most a period too long.
    pub rtt_p50_us: u64,
    pub rtt_p99_us: u64,
    pub rtt_max_us: u64,
    /// Wake-up lateness against the deadline, µs.
    pub late_p50_us: u64,
    pub late_p99_us: u64,
    pub late_max_us: u64,
    /// SCHED_FIFO granted to the loop.
    pub fifo: bool,
    /// The loop's SCHED_FIFO priority asked for (the echo runs one above).
    pub rt_priority: i32,
    /// The echo process ran under SCHED_FIFO.
    pub echo_fifo: bool,
    /// The echo process was still running at the end (it is killed then).
    pub echo_alive: bool,
    /// `mlockall` and the allocator tunables all took effect.
    pub memory_locked: bool,
    pub period_us: u64,
    pub iface: String,
}

/// Why a `can-floor` output gave no [`Floor`].
#[derive(Debug, thiserror::Error)]
pub enum FloorError {
    #[error("no can-floor JSON line (a line starting with '{{') in the output: {0:?}")]
    NoLine(String),
    #[error("can-floor JSON line {line:?}: {source}")]
    Json {
        line: String,
        #[source]
        source: serde_json::Error,
    },
    #[error("can-floor ran no cycles: {0:?}")]
    NoCycles(String),
}

impl Floor {
    /// The floor in `stdout`: the last line that is a JSON object (other lines, e.g. a guest
    /// script's own output, are skipped). A floor of no cycles is an error: it cannot be a
    /// reference for anything.
    pub fn from_stdout(stdout: &str) -> Result<Floor, FloorError> {
        let line = stdout
            .lines()
            .rev()
            .map(str::trim)
            .find(|l| l.starts_with('{'))
            .ok_or_else(|| FloorError::NoLine(excerpt(stdout)))?;
        let floor: Floor = serde_json::from_str(line).map_err(|source| FloorError::Json {
            line: line.to_string(),
            source,
        })?;
        if floor.cycles == 0 {
            return Err(FloorError::NoCycles(line.to_string()));
        }
        Ok(floor)
    }

    /// Slots of the run: cycles run plus slots skipped.
    pub fn slots(&self) -> u64 {
        self.cycles + self.missed
    }

    /// Fraction of cycles whose echo came back within the cycle.
    pub fn in_cycle_fraction(&self) -> f64 {
        self.answered_in_cycle as f64 / self.cycles.max(1) as f64
    }
}

/// The end of a long output, for an error message.
fn excerpt(s: &str) -> String {
    let tail: String = s.chars().rev().take(400).collect();
    tail.chars().rev().collect()
}

/// One timing goal of a hil run against the floor.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Goal {
    pub name: String,
    /// In `unit`.
    pub measured: f64,
    /// The largest passing value, in `unit`.
    pub limit: f64,
    pub unit: String,
    pub pass: bool,
}

/// The hil run's figures that the goals judge.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct HilTiming {
    /// Slots the bridge skipped (`missed_cycles`).
    pub missed: u64,
    /// Cycles the bridge ran (its `cycles`), without the missed ones: the rate is
    /// `missed / (cycles + missed)`, as the bridge prints it and as [`Floor::miss_rate`] is.
    pub cycles: u64,
    /// Command -> feedback p99, µs.
    pub cmd_to_feedback_p99_us: f64,
}

/// Headroom of the command -> feedback p99 over the floor's round-trip p99, µs (issue 14).
pub const FEEDBACK_HEADROOM_US: f64 = 300.0;

/// Missed-cycle rate <= 2 x the floor's miss rate.
///
/// A floor run that missed nothing has a rate of 0 only to its resolution: one miss more would
/// have been `1 / slots` of its slots. So the floor's rate is taken as at least that, i.e. as
/// `max(missed, 1) / (cycles + missed)`, and a 3 s floor (3000 slots) without a miss allows a
/// rate of 2 / 3000 = 0.067 %. A longer floor run sharpens the bound. The comparison is exact
/// (integers), so a rate just at the limit passes and the next miss fails. A hil run of no
/// cycles measured nothing and does not pass.
pub fn miss_rate_goal(floor: &Floor, missed: u64, cycles: u64) -> Goal {
    let floor_slots = floor.slots().max(1);
    let floor_missed = floor.missed.max(1);
    let slots = cycles + missed;
    // missed / slots <= 2 * floor_missed / floor_slots, cross-multiplied.
    let pass = slots > 0
        && u128::from(missed) * u128::from(floor_slots)
            <= 2 * u128::from(floor_missed) * u128::from(slots);
    Goal {
        name: "missed-cycle rate <= 2 x floor".into(),
        measured: 100.0 * missed as f64 / slots.max(1) as f64,
        limit: 100.0 * 2.0 * floor_missed as f64 / floor_slots as f64,
        unit: "%".into(),
        pass,
    }
}

/// Command -> feedback p99 <= the floor's round-trip p99 + [`FEEDBACK_HEADROOM_US`]. A floor
/// whose echoes never came back has no round trip to add to, and the goal does not pass.
pub fn feedback_goal(floor: &Floor, cmd_to_feedback_p99_us: f64) -> Goal {
    let limit = floor.rtt_p99_us as f64 + FEEDBACK_HEADROOM_US;
    Goal {
        name: "command -> feedback p99 <= floor RTT p99 + 300 us".into(),
        measured: cmd_to_feedback_p99_us,
        limit,
        unit: "us".into(),
        pass: floor.answered > 0 && cmd_to_feedback_p99_us <= limit,
    }
}

/// Both ratio goals of issue 14 for one hil run.
pub fn ratio_goals(floor: &Floor, hil: &HilTiming) -> [Goal; 2] {
    [
        miss_rate_goal(floor, hil.missed, hil.cycles),
        feedback_goal(floor, hil.cmd_to_feedback_p99_us),
    ]
}

/// A Markdown table of goals: `| goal | measured | limit | pass |`.
pub fn markdown(goals: &[Goal]) -> String {
    let mut s = String::from("| goal | measured | limit | pass |\n|---|---:|---:|---|\n");
    for g in goals {
        let v = |x: f64| {
            if g.unit == "%" {
                format!("{x:.3} %")
            } else {
                format!("{x:.0} {}", g.unit)
            }
        };
        s.push_str(&format!(
            "| {} | {} | {} | {} |\n",
            g.name,
            v(g.measured),
            v(g.limit),
            if g.pass { "yes" } else { "**no**" }
        ));
    }
    s
}

/// The guest shell line that runs the floor probe `bin` for `seconds` on `iface` (SCHED_FIFO
/// 70, the echo at 71, 1 ms period) and writes its JSON line to `out`; its diagnostics go to the
/// script's stderr. Put it in a guest script before the programs it is the floor for, and read
/// `out` back with [`Floor::from_stdout`]. It exits non-zero only when it could not measure (no
/// interface, no echo), so under `set -e` that ends the script. `out` is best on the guest's
/// tmpfs (`/dev/shm`), copied out after the run.
pub fn shell_line(bin: &Path, seconds: f64, iface: &str, out: &Path) -> String {
    let q = |s: &std::ffi::OsStr| String::from_utf8_lossy(&crate::shell::quote(s)).into_owned();
    format!(
        "{} --seconds {seconds} --iface {} > {}",
        q(bin.as_os_str()),
        q(iface.as_ref()),
        q(out.as_os_str())
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 3 s floor: `missed` of 3000 slots, RTT p99 220 µs.
    fn floor(missed: u64) -> Floor {
        Floor {
            cycles: 3000 - missed,
            missed,
            miss_rate: missed as f64 / 3000.0,
            answered: 3000 - missed,
            answered_in_cycle: 2990 - missed,
            unanswered: 0,
            stray_frames: 0,
            send_errors: 0,
            rtt_p50_us: 145,
            rtt_p99_us: 220,
            rtt_max_us: 900,
            late_p50_us: 60,
            late_p99_us: 130,
            late_max_us: 1500,
            fifo: true,
            rt_priority: 70,
            echo_fifo: true,
            echo_alive: true,
            memory_locked: true,
            period_us: 1000,
            iface: "vcan0".into(),
        }
    }

    #[test]
    fn miss_rate_within_twice_the_floor_passes_and_one_miss_more_fails() {
        // Floor 3 of 3000 slots (0.1 %): 60 s of hil may miss 2 x 0.1 % of 60 000 = 120.
        let f = floor(3);
        let at = miss_rate_goal(&f, 120, 60_000 - 120);
        assert!(at.pass, "{at:?}");
        assert!((at.measured - 0.2).abs() < 1e-9 && (at.limit - 0.2).abs() < 1e-9);
        let over = miss_rate_goal(&f, 121, 60_000 - 121);
        assert!(!over.pass, "{over:?}");
        assert!(miss_rate_goal(&f, 0, 60_000).pass);
        assert!(!miss_rate_goal(&f, 600, 59_400).pass);
    }

    #[test]
    fn a_floor_without_misses_counts_as_one_miss_in_its_slots() {
        // 0 of 3000: taken as 1 / 3000, so the limit is 2 / 3000 (0.0667 %).
        let f = floor(0);
        let g = miss_rate_goal(&f, 40, 59_960);
        assert!(g.pass, "{g:?}");
        assert!((g.limit - 100.0 * 2.0 / 3000.0).abs() < 1e-12, "{g:?}");
        assert!(!miss_rate_goal(&f, 41, 59_959).pass);
        // Not a zero limit: a perfect floor does not make every hil miss a failure.
        assert!(miss_rate_goal(&f, 1, 2999).pass);
        assert!(miss_rate_goal(&f, 0, 10).pass);
    }

    #[test]
    fn a_hil_run_of_no_cycles_does_not_pass() {
        assert!(!miss_rate_goal(&floor(0), 0, 0).pass);
    }

    #[test]
    fn feedback_p99_within_floor_rtt_plus_300_us_passes_just_over_fails() {
        let f = floor(0);
        let g = feedback_goal(&f, 520.0);
        assert!(g.pass && g.limit == 520.0, "{g:?}");
        assert!(feedback_goal(&f, 400.0).pass);
        let over = feedback_goal(&f, 520.5);
        assert!(!over.pass, "{over:?}");
        assert!(!feedback_goal(&f, 895.0).pass);
        // No echo in the floor: nothing to add the headroom to.
        let mut dead = floor(0);
        dead.answered = 0;
        dead.rtt_p99_us = 0;
        assert!(!feedback_goal(&dead, 100.0).pass);
    }

    #[test]
    fn ratio_goals_judge_both_and_render_as_a_table_and_json() {
        let f = floor(3);
        let hil = HilTiming {
            missed: 264,
            cycles: 59_736,
            cmd_to_feedback_p99_us: 895.0,
        };
        let goals = ratio_goals(&f, &hil);
        assert!(!goals[0].pass && !goals[1].pass, "{goals:?}");
        let md = markdown(&goals);
        let lines: Vec<&str> = md.lines().collect();
        assert_eq!(lines.len(), 4, "{md}");
        assert_eq!(
            lines[2],
            "| missed-cycle rate <= 2 x floor | 0.440 % | 0.200 % | **no** |"
        );
        assert_eq!(
            lines[3],
            "| command -> feedback p99 <= floor RTT p99 + 300 us | 895 us | 520 us | **no** |"
        );
        let json = serde_json::to_string(&goals).unwrap();
        let back: Vec<Goal> = serde_json::from_str(&json).unwrap();
        assert_eq!(back, goals);
    }

    #[test]
    fn from_stdout_finds_the_json_line_among_others() {
        let f = floor(2);
        let out = format!(
            "booting\n== can-floor\n{}\nstatus=0\n",
            serde_json::to_string(&f).unwrap()
        );
        assert_eq!(Floor::from_stdout(&out).unwrap(), f);
        assert_eq!(f.slots(), 3000);
        assert!(matches!(
            Floor::from_stdout("no json here\n"),
            Err(FloorError::NoLine(_))
        ));
        assert!(matches!(
            Floor::from_stdout("{\"cycles\": 3}\n"),
            Err(FloorError::Json { .. })
        ));
        let mut none = floor(0);
        none.cycles = 0;
        let line = serde_json::to_string(&none).unwrap();
        assert!(matches!(
            Floor::from_stdout(&line),
            Err(FloorError::NoCycles(_))
        ));
    }

    #[test]
    fn shell_line_quotes_the_paths_and_redirects_stdout() {
        let line = shell_line(
            Path::new("/work/target/release/can-floor"),
            3.0,
            "vcan0",
            Path::new("/dev/shm/it's floor.json"),
        );
        assert_eq!(
            line,
            "'/work/target/release/can-floor' --seconds 3 --iface 'vcan0' > \
             '/dev/shm/it'\\''s floor.json'"
        );
    }
}
