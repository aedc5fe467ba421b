//! What a drive does with the torque command stream: reject bad commands, hold the last good one
//! for at most a timeout, then fall back to zero torque and say so.

/// Why a command was rejected.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum CommandReject {
    /// Number of torques differs from the number of joints.
    #[error("command has {got} torques, plant has {expected} joints")]
    WrongSize {
        /// Joints of the plant.
        expected: usize,
        /// Torques in the command.
        got: usize,
    },
    /// A torque is NaN or infinite.
    #[error("command torque {index} is not finite")]
    NonFinite {
        /// First bad entry.
        index: usize,
    },
}

/// Which torque the drives apply now.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CommandState {
    /// No good command has arrived yet: zero torque.
    NeverCommanded,
    /// The last good command is fresh.
    Fresh,
    /// The last good command is older than the timeout: zero torque.
    TimedOut,
}

/// Latest-good-command holder with timeout; preallocated, never allocates after `new`.
#[derive(Debug, Clone)]
pub struct CommandGate {
    timeout_us: i64,
    tau: Vec<f64>,
    zeros: Vec<f64>,
    last_good_utime: Option<i64>,
    accepted: u64,
    rejected: u64,
    timeouts: u64,
    was_fresh: bool,
}

impl CommandGate {
    /// Gate for `n` joints; a command older than `timeout_us` gives zero torque.
    pub fn new(n: usize, timeout_us: i64) -> Self {
        Self {
            timeout_us,
            tau: vec![0.0; n],
            zeros: vec![0.0; n],
            last_good_utime: None,
            accepted: 0,
            rejected: 0,
            timeouts: 0,
            was_fresh: false,
        }
    }

    /// Offers a command received at `now_us`. A bad one is counted and leaves the last good
    /// torque in place (which still expires on schedule).
    pub fn offer(&mut self, now_us: i64, tau: &[f64]) -> Result<(), CommandReject> {
        if tau.len() != self.tau.len() {
            self.rejected += 1;
            return Err(CommandReject::WrongSize {
                expected: self.tau.len(),
                got: tau.len(),
            });
        }
        if let Some(index) = tau.iter().position(|t| !t.is_finite()) {
            self.rejected += 1;
            return Err(CommandReject::NonFinite { index });
        }
        self.tau.copy_from_slice(tau);
        self.last_good_utime = Some(now_us);
        self.accepted += 1;
        Ok(())
    }

    /// State at `now_us`.
    pub fn state(&self, now_us: i64) -> CommandState {
        match self.last_good_utime {
            None => CommandState::NeverCommanded,
            Some(t) if now_us - t > self.timeout_us => CommandState::TimedOut,
            Some(_) => CommandState::Fresh,
        }
    }

    /// Torque to apply at `now_us` (motor side) and the state that chose it. Counts each
    /// transition from fresh to timed out once.
    pub fn torque(&mut self, now_us: i64) -> (&[f64], CommandState) {
        let s = self.state(now_us);
        let fresh = s == CommandState::Fresh;
        if self.was_fresh && !fresh {
            self.timeouts += 1;
        }
        self.was_fresh = fresh;
        if fresh {
            (&self.tau, s)
        } else {
            (&self.zeros, s)
        }
    }

    /// Good commands so far.
    pub fn accepted(&self) -> u64 {
        self.accepted
    }

    /// Rejected commands so far.
    pub fn rejected(&self) -> u64 {
        self.rejected
    }

    /// Times the stream went stale after having been fresh.
    pub fn timeouts(&self) -> u64 {
        self.timeouts
    }

    /// Time of the last good command [us].
    pub fn last_good_utime(&self) -> Option<i64> {
        self.last_good_utime
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn holds_last_good_for_timeout_then_zero() {
        let mut g = CommandGate::new(2, 5_000);
        assert_eq!(g.torque(0), (&[0.0, 0.0][..], CommandState::NeverCommanded));
        g.offer(1_000, &[1.0, -2.0]).unwrap();
        assert_eq!(g.torque(6_000), (&[1.0, -2.0][..], CommandState::Fresh));
        // Bad commands in between are counted and do not refresh the timer.
        assert_eq!(
            g.offer(2_000, &[1.0]),
            Err(CommandReject::WrongSize {
                expected: 2,
                got: 1
            })
        );
        assert_eq!(
            g.offer(3_000, &[1.0, f64::NAN]),
            Err(CommandReject::NonFinite { index: 1 })
        );
        assert_eq!(
            g.offer(3_000, &[f64::INFINITY, 0.0]).unwrap_err(),
            CommandReject::NonFinite { index: 0 }
        );
        assert_eq!(g.rejected(), 3);
        assert_eq!(g.torque(6_001), (&[0.0, 0.0][..], CommandState::TimedOut));
        assert_eq!(g.timeouts(), 1);
        assert_eq!(g.torque(7_000).1, CommandState::TimedOut);
        assert_eq!(g.timeouts(), 1);
        g.offer(8_000, &[0.5, 0.5]).unwrap();
        assert_eq!(g.torque(8_000), (&[0.5, 0.5][..], CommandState::Fresh));
        assert_eq!(g.accepted(), 2);
    }
}
