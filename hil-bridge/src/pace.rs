//! [`SyncPacer`]: when the next SYNC may go, sans-IO (times in ns are arguments).
//!
//! Each SYNC opens a cycle that carries the configuration's cyclic traffic (RPDOs, SYNC,
//! TPDOs; `worst_load` of the nominal period at worst-case stuffing). Two SYNCs closer than
//! `worst_load / ceiling` of a period put that traffic into less time than the ceiling the
//! configuration was accepted under; below `worst_load` of a period, more than a real bus can
//! carry (vcan has no bit rate, so nothing there stops it). A 60 s guest bench measured SYNC
//! spacings down to 327 µs before this bound (963 of 57 048 under 900 µs): a SYNC sent late,
//! or at the end of the `--sync-on-command` window without a command, kept the grid, and the
//! next SYNC followed on the grid (or on a command up to `early` before it) 634 µs later. So
//! every SYNC waits at least [`SyncPacer::min_spacing_ns`] after the last, on the grid and on
//! command; the grid then recovers by the slack per cycle (66 µs at 74.7 % and 80 %).

/// The most a SYNC on command may go before or after its deadline (ns).
pub const SYNC_WINDOW_NS: u64 = 300_000;

/// The SYNC schedule of one bridge: a deadline grid of `period_ns`, the `--sync-on-command`
/// window around each deadline, and the minimum spacing between two SYNCs.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SyncPacer {
    period_ns: u64,
    min_spacing_ns: u64,
    early_ns: u64,
    deadline: u64,
    last_sync: Option<u64>,
    held: u64,
}

/// What [`SyncPacer::on_sync`] found about one SYNC.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SyncTiming {
    /// Off its deadline (ns): lateness on the grid; before or after it on command.
    pub off_ns: u64,
    /// Whole periods lost to a late wake-up (skipped, not caught up).
    pub missed: u64,
}

impl SyncPacer {
    /// A grid of `period_ns` whose first deadline is `first_deadline`; `worst_load` is the
    /// highest worst-case load of any bus (fraction of the nominal period), `ceiling` the
    /// configured `busload_ceiling`.
    pub fn new(first_deadline: u64, period_ns: u64, worst_load: f64, ceiling: f64) -> Self {
        let ratio = if worst_load > 0.0 && ceiling > 0.0 {
            (worst_load / ceiling).clamp(0.0, 1.0)
        } else {
            0.0
        };
        // Rounded up: the shortest cycle must not round below the bound.
        let min_spacing_ns = ((period_ns as f64 * ratio).ceil() as u64).min(period_ns);
        SyncPacer {
            period_ns,
            min_spacing_ns,
            early_ns: (period_ns - min_spacing_ns).min(SYNC_WINDOW_NS),
            deadline: first_deadline,
            last_sync: None,
            held: 0,
        }
    }

    /// The shortest time between two SYNCs (ns): `worst_load / ceiling` of a period.
    pub fn min_spacing_ns(&self) -> u64 {
        self.min_spacing_ns
    }

    /// How far before its deadline a SYNC on command may go (ns).
    pub fn early_ns(&self) -> u64 {
        self.early_ns
    }

    /// SYNCs the minimum spacing held back past the time the grid or the window gave them.
    pub fn held(&self) -> u64 {
        self.held
    }

    /// The current deadline (ns).
    pub fn deadline(&self) -> u64 {
        self.deadline
    }

    /// The earliest instant the next SYNC may go at all (ns).
    fn not_before(&self) -> u64 {
        self.last_sync.map_or(0, |t| t + self.min_spacing_ns)
    }

    /// When the next SYNC goes on the bridge's own grid (ns): its deadline, or later when the
    /// last SYNC was so late that the minimum spacing ends after it.
    pub fn due(&self) -> u64 {
        self.deadline.max(self.not_before())
    }

    /// `--sync-on-command`: from when a command sends the next SYNC and when the SYNC goes
    /// without one (ns) (`early_ns` before to [`SYNC_WINDOW_NS`] after the deadline, both
    /// no sooner than the minimum spacing allows).
    pub fn command_window(&self) -> (u64, u64) {
        let open = self
            .deadline
            .saturating_sub(self.early_ns)
            .max(self.not_before());
        (open, (self.deadline + SYNC_WINDOW_NS).max(open))
    }

    /// A SYNC went at `t` (ns), `on_command` if a command sent it. On command the grid
    /// follows the SYNC; a wake-up late by whole periods skips them instead of bursting.
    pub fn on_sync(&mut self, t: u64, on_command: bool) -> SyncTiming {
        let allowed = if on_command {
            self.deadline.saturating_sub(self.early_ns)
        } else {
            self.deadline
        };
        if self.not_before() > allowed {
            self.held += 1;
        }
        let off_ns = if on_command {
            let off = t.abs_diff(self.deadline);
            self.deadline = t;
            off
        } else {
            t.saturating_sub(self.deadline)
        };
        let late = t.saturating_sub(self.deadline);
        let missed = if late >= self.period_ns {
            late / self.period_ns
        } else {
            0
        };
        self.deadline += (missed + 1) * self.period_ns;
        self.last_sync = Some(t);
        SyncTiming { off_ns, missed }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    #[test]
    fn spacing_and_early_side_come_from_the_load_and_the_ceiling() {
        // The shipped two-bus layout: 74.7 % worst case at 1 ms, ceiling 80 %.
        let p = SyncPacer::new(MS, MS, 0.747, 0.8);
        assert_eq!(p.min_spacing_ns(), 933_750);
        assert_eq!(p.early_ns(), 66_250);
        // The traffic of one cycle over the shortest cycle stays at the ceiling.
        assert!((0.747 * 1e6 / p.min_spacing_ns() as f64 - 0.8).abs() < 1e-6);
        // A light bus gets the whole window; a bus at its ceiling no early side.
        assert_eq!(SyncPacer::new(0, MS, 0.2, 0.8).early_ns(), SYNC_WINDOW_NS);
        assert_eq!(SyncPacer::new(0, MS, 0.8, 0.8).early_ns(), 0);
        assert_eq!(SyncPacer::new(0, MS, 0.9, 0.8).min_spacing_ns(), MS);
    }

    #[test]
    fn a_sync_at_the_window_end_holds_the_next_command_back() {
        // The bench's 634 us case: no command in the window, SYNC at its end (+300 us), the
        // grid stays, the next command is already there when the next window opens.
        let mut p = SyncPacer::new(MS, MS, 0.747, 0.8);
        let (_, close) = p.command_window();
        assert_eq!(close, MS + 300_000);
        assert_eq!(p.on_sync(close, false).off_ns, 300_000);
        assert_eq!(p.deadline(), 2 * MS);
        let (open, _) = p.command_window();
        // Without the spacing it would open at 2 ms - 66.25 us, 633.75 us after the SYNC.
        assert_eq!(open, close + 933_750);
        // Which is after the deadline now, still inside the window.
        let t = p.on_sync(open, true);
        assert_eq!(t.off_ns, 233_750);
        assert_eq!(p.held(), 1);
        assert_eq!(p.deadline(), open + MS);
    }

    #[test]
    fn a_late_sync_on_the_grid_delays_the_next_and_the_grid_recovers() {
        let mut p = SyncPacer::new(MS, MS, 0.747, 0.8);
        // 900 us late: the next deadline is 100 us away, the spacing says 933.75 us.
        p.on_sync(MS + 900_000, false);
        let mut last = MS + 900_000;
        let mut k = 0;
        while p.due() > p.deadline() {
            let t = p.due();
            assert_eq!(t - last, 933_750);
            assert_eq!(p.on_sync(t, false).missed, 0);
            last = t;
            k += 1;
        }
        // 900 us back at 66.25 us per cycle: 13 SYNCs held, the 14th is on the grid again.
        assert_eq!(k, 13);
        assert_eq!(p.held(), 13);
        assert_eq!(p.due(), p.deadline());
    }

    #[test]
    fn a_stall_of_whole_periods_skips_them() {
        let mut p = SyncPacer::new(MS, MS, 0.747, 0.8);
        let t = p.on_sync(MS + 45_500_000, false);
        assert_eq!(t.missed, 45);
        assert_eq!(p.deadline(), 47 * MS);
        // 0.5 ms to the grid, but not sooner than the spacing.
        assert_eq!(p.due(), MS + 45_500_000 + 933_750);
    }
}
