//! A hil run's timing beside the floor of its own guest: the bridge's exit stats
//! (`hil-bridge.log`) and `can-floor`'s figures (`floor.json`, measured in the same guest just
//! before the bridge and drives started), with the ratio goals of [`crate::floor`].

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::floor::{self, Floor, Goal, HilTiming};

/// The bridge's timing figures, from the stats it prints at exit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BridgeTiming {
    /// Cycles run while a session was armed: the controlled run, as the floor is a steady
    /// loop (the bridge's start-up and the drives' boot are not in it). All cycles where the
    /// bridge does not print `missed_armed`.
    pub cycles: u64,
    /// Slots lost to late wake-ups (skipped, not caught up) in those cycles.
    pub missed: u64,
    /// Command read by the bridge -> the first fresh joint status its SYNC answered, µs.
    pub cmd_to_feedback_p50_us: f64,
    pub cmd_to_feedback_p99_us: f64,
    /// SYNC sent -> that cycle's joint status out, µs.
    pub sync_to_feedback_p50_us: f64,
    pub sync_to_feedback_p99_us: f64,
}

/// The first number after `word` on the stats line that starts with `key`.
fn stat_after(log: &str, key: &str, word: &str) -> Option<f64> {
    let line = log.lines().find(|l| l.starts_with(key))?;
    let mut it = line.split_whitespace().skip(1);
    if !word.is_empty() {
        it.find(|w| *w == word)?;
    }
    it.next()?.parse().ok()
}

impl BridgeTiming {
    /// From hil-bridge's output; `None` when its exit stats are missing (it did not end in
    /// order).
    pub fn from_stats(log: &str) -> Option<Self> {
        let log = &log[log.find("hil-bridge stats")?..];
        let (cycles, missed) = match (
            stat_after(log, "missed_armed", "of"),
            stat_after(log, "missed_armed", ""),
        ) {
            (Some(c), Some(m)) => (c, m),
            _ => (
                stat_after(log, "cycles", "")?,
                stat_after(log, "missed_cycles", "")?,
            ),
        };
        Some(Self {
            cycles: cycles as u64,
            missed: missed as u64,
            cmd_to_feedback_p50_us: stat_after(log, "command_to_feedback_us", "p50")?,
            cmd_to_feedback_p99_us: stat_after(log, "command_to_feedback_us", "p99")?,
            sync_to_feedback_p50_us: stat_after(log, "sync_to_feedback_us", "p50")?,
            sync_to_feedback_p99_us: stat_after(log, "sync_to_feedback_us", "p99")?,
        })
    }

    /// `missed / (cycles + missed)`, as the bridge prints it.
    pub fn miss_rate(&self) -> f64 {
        self.missed as f64 / (self.cycles + self.missed).max(1) as f64
    }
}

/// The floor, the bridge's figures and the goals.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Timing {
    pub floor: Floor,
    pub bridge: BridgeTiming,
    pub goals: Vec<Goal>,
    /// CPU time the hypervisor stole from the guest's host CPU during the guest's run [s]:
    /// a 1 kHz loop cannot be on time while its CPU is stolen.
    #[serde(default)]
    pub guest_steal_s: Option<f64>,
}

/// The floor's figures of a run directory.
pub const FLOOR_JSON: &str = "floor.json";
/// The bridge's output in a run directory.
pub const BRIDGE_LOG: &str = "hil-bridge.log";

impl Timing {
    pub fn new(floor: Floor, bridge: BridgeTiming) -> Self {
        let goals = floor::ratio_goals(
            &floor,
            &HilTiming {
                missed: bridge.missed,
                cycles: bridge.cycles,
                cmd_to_feedback_p99_us: bridge.cmd_to_feedback_p99_us,
            },
        )
        .to_vec();
        Self {
            floor,
            bridge,
            goals,
            guest_steal_s: None,
        }
    }

    /// From a hil run directory: `None` when it has no floor (not a hil run), an error naming
    /// the file when the floor or the bridge's stats cannot be read.
    pub fn from_run_dir(dir: &Path) -> Result<Option<Self>, String> {
        let fp = dir.join(FLOOR_JSON);
        let Ok(text) = std::fs::read_to_string(&fp) else {
            return Ok(None);
        };
        let floor = Floor::from_stdout(&text).map_err(|e| format!("{}: {e}", fp.display()))?;
        let bp = dir.join(BRIDGE_LOG);
        let log = std::fs::read_to_string(&bp).map_err(|e| format!("{}: {e}", bp.display()))?;
        let bridge = BridgeTiming::from_stats(&log)
            .ok_or_else(|| format!("{}: no exit stats (hil-bridge stats)", bp.display()))?;
        Ok(Some(Self::new(floor, bridge)))
    }

    /// The goals not met, one line each.
    pub fn unmet(&self) -> Vec<String> {
        self.goals
            .iter()
            .filter(|g| !g.pass)
            .map(|g| format!("{}: {:.3} > {:.3} {}", g.name, g.measured, g.limit, g.unit))
            .collect()
    }

    /// The summary's section: the run beside the floor, then the goals.
    pub fn markdown(&self) -> String {
        let (f, b) = (&self.floor, &self.bridge);
        format!(
            "\n## Timing against the guest's floor\n\n\
             The floor: `can-floor` in the same guest just before the bridge and the drives \
             started, a bare SCHED_FIFO 1 kHz loop that sends a CAN frame each cycle to a \
             second process that echoes it ({} cycles).\n\n\
             | figure | floor | hil (armed session) |\n|---|---:|---:|\n\
             | missed cycles | {} of {} ({:.3} %) | {} of {} ({:.3} %) |\n\
             | round trip p50 [µs] (floor: echo; hil: command -> feedback) | {} | {:.0} |\n\
             | round trip p99 [µs] | {} | {:.0} |\n\
             | SYNC -> feedback p50 / p99 [µs] | - | {:.0} / {:.0} |\n\n\
             Hypervisor steal on the guest's host CPU over the guest's run: {}.\n\n{}",
            f.slots(),
            f.missed,
            f.slots(),
            100.0 * f.miss_rate,
            b.missed,
            b.cycles + b.missed,
            100.0 * b.miss_rate(),
            f.rtt_p50_us,
            b.cmd_to_feedback_p50_us,
            f.rtt_p99_us,
            b.cmd_to_feedback_p99_us,
            b.sync_to_feedback_p50_us,
            b.sync_to_feedback_p99_us,
            self.guest_steal_s
                .map_or("not measured".into(), |s| format!("{:.0} ms", s * 1e3)),
            floor::markdown(&self.goals)
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const STATS: &str = "noise before\nhil-bridge stats\ncycles            5156\n\
        missed_cycles     9 (0.174 %)\nmissed_armed      2 of 4900 cycles (0.041 %)\n\
        sync_jitter_us    p50 32 p99 595 max 7662\n\
        sync_to_feedback_us p50 285 p99 454 max 1071 (n 5145)\n\
        command_to_feedback_us p50 286 p99 455 max 1071 (n 4827; SYNCs on command 4566)\n";

    #[test]
    fn bridge_stats_are_read_after_their_heading() {
        let b = BridgeTiming::from_stats(STATS).unwrap();
        // The armed session's cycles, not the start-up's.
        assert_eq!((b.cycles, b.missed), (4900, 2));
        assert_eq!(
            (b.sync_to_feedback_p50_us, b.sync_to_feedback_p99_us),
            (285.0, 454.0)
        );
        assert_eq!(
            (b.cmd_to_feedback_p50_us, b.cmd_to_feedback_p99_us),
            (286.0, 455.0)
        );
        assert!((b.miss_rate() - 2.0 / 4902.0).abs() < 1e-12);
        // A bridge without the armed count: all its cycles.
        let old = BridgeTiming::from_stats(&STATS.replace("missed_armed", "x")).unwrap();
        assert_eq!((old.cycles, old.missed), (5156, 9));
        // A bridge that died prints no stats.
        assert_eq!(BridgeTiming::from_stats("cycles 5\n"), None);
        assert_eq!(
            BridgeTiming::from_stats(&STATS.replace("command_to_feedback_us", "x")),
            None
        );
    }
}
