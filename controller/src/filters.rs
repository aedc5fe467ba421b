//! Small continuous-time building blocks shared by KVS and RDC.
//!
//! The paper's sliding laws use `sign(S)`; at 1 kHz with a discrete plant that chatters, so
//! every `sign` here is replaced by [`sat`], a boundary layer of width `phi`. The dynamic-surface
//! filter turns the KVS velocity command `qd_d` into a smooth `q_d` (integral) and `qdd_d`
//! (derivative) without differentiating noise.

/// Boundary-layer saturation: `s / phi` clipped to [-1, 1]. `phi <= 0` degenerates to `sign`.
#[inline]
pub fn sat(s: f64, phi: f64) -> f64 {
    if phi > 0.0 {
        (s / phi).clamp(-1.0, 1.0)
    } else if s > 0.0 {
        1.0
    } else if s < 0.0 {
        -1.0
    } else {
        0.0
    }
}

/// Dynamic-surface first-order filter for one axis (Swaroop et al., cited by the paper as [8]).
///
/// `qd_f` follows the raw command `qd_d` with time constant `tau`; its exact derivative
/// `(qd_d - qd_f) / tau` is the reference acceleration `qdd_d`, and integrating `qd_f` gives
/// the reference position `q_d`. All three are mutually consistent, which is what RDC needs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DynamicSurfaceFilter {
    /// Filter time constant [s].
    pub tau: f64,
    /// Filtered velocity reference [rad/s].
    pub qd_f: f64,
    /// Integrated position reference [rad].
    pub q_d: f64,
    /// Derivative of the filtered velocity [rad/s^2].
    pub qdd_d: f64,
}

impl DynamicSurfaceFilter {
    /// A filter at rest at position `q0`. `tau` must be positive (checked by the config layer);
    /// a non-positive value is treated as one control step so the filter never divides by zero.
    pub fn new(tau: f64, q0: f64) -> Self {
        Self {
            tau,
            qd_f: 0.0,
            q_d: q0,
            qdd_d: 0.0,
        }
    }

    /// Restart from a measured state (used when arming, so the reference starts where the robot is).
    pub fn reset(&mut self, q: f64, qd: f64) {
        self.q_d = q;
        self.qd_f = qd;
        self.qdd_d = 0.0;
    }

    /// Advance one step of length `dt` with raw velocity command `qd_cmd`.
    ///
    /// Exact discretisation of `tau * d(qd_f)/dt = qd_cmd - qd_f` (zero-order hold on `qd_cmd`),
    /// so it is stable for any `dt / tau`. `q_d` integrates with the trapezoid rule.
    pub fn step(&mut self, dt: f64, qd_cmd: f64) {
        let tau = if self.tau > 0.0 { self.tau } else { dt };
        let a = (-dt / tau).exp();
        let qd_prev = self.qd_f;
        self.qd_f = qd_cmd + (qd_prev - qd_cmd) * a;
        self.qdd_d = (qd_cmd - self.qd_f) / tau;
        self.q_d += 0.5 * dt * (qd_prev + self.qd_f);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sat_is_linear_inside_and_clipped_outside() {
        assert_eq!(sat(0.05, 0.1), 0.5);
        assert_eq!(sat(-0.05, 0.1), -0.5);
        assert_eq!(sat(3.0, 0.1), 1.0);
        assert_eq!(sat(-3.0, 0.1), -1.0);
        assert_eq!(sat(-3.0, 0.0), -1.0);
        assert_eq!(sat(0.0, 0.0), 0.0);
    }

    #[test]
    fn filter_step_response_matches_first_order_lag() {
        let tau = 0.02;
        let dt = 0.001;
        let mut f = DynamicSurfaceFilter::new(tau, 1.0);
        for _ in 0..20 {
            f.step(dt, 2.0);
        }
        // After one time constant the velocity is at 1 - e^-1 of the step.
        let expect = 2.0 * (1.0 - (-1.0f64).exp());
        assert!((f.qd_f - expect).abs() < 1e-9, "qd_f = {}", f.qd_f);
        // Acceleration equals the exact derivative of the lag.
        let qdd_expect = 2.0 / tau * (-1.0f64).exp();
        assert!((f.qdd_d - qdd_expect).abs() < 1e-6);
        // Position is the integral of qd_f: 2 * (t - tau * (1 - e^-t/tau)), within trapezoid error.
        let q_expect = 1.0 + 2.0 * (0.02 - tau * (1.0 - (-1.0f64).exp()));
        assert!((f.q_d - q_expect).abs() < 1e-5, "q_d = {}", f.q_d);
    }

    #[test]
    fn filter_tracks_a_constant_command_without_steady_error() {
        let mut f = DynamicSurfaceFilter::new(0.01, 0.0);
        for _ in 0..1000 {
            f.step(0.001, -0.5);
        }
        assert!((f.qd_f + 0.5).abs() < 1e-12);
        assert!(f.qdd_d.abs() < 1e-10);
        // One second of -0.5 rad/s, minus the lag tau * 0.5.
        assert!((f.q_d - (-0.5 + 0.005)).abs() < 1e-4, "q_d = {}", f.q_d);
    }
}
