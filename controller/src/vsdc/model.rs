//! Per-axis linear motion models for the target, discretised once at start-up.
//!
//! Both models have three states per Cartesian axis so the filter code is shared:
//! - constant acceleration: x = [p, v, a], white jerk noise;
//! - damped oscillator: x = [c, d, v] with p = c + d, where c is the slowly drifting swing centre
//!   (random walk), d the swing displacement with d'' = -omega^2 d - 2 zeta omega d' + noise.
//!   It "knows" that the target swings: between frames it predicts the curve, not a parabola.
//!   With `estimate_omega` the VSDC fits omega from the recent measurements (`super::omega`)
//!   and rebuilds the axis with [`AxisModel::oscillator`]; the configured omega is the start.

use nalgebra::{Matrix3, RowVector3, SMatrix};
use serde::{Deserialize, Serialize};

/// Which motion model the VSDC Kalman filter uses.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum MotionModel {
    /// Constant acceleration with white jerk of power spectral density `jerk_psd` [m^2/s^5].
    ConstantAcceleration { jerk_psd: f64 },
    /// Damped oscillator per axis: natural frequency `omega` [rad/s], damping ratio `zeta`,
    /// centre random-walk PSD `center_psd` [m^2/s] and acceleration noise PSD `accel_psd` [m^2/s^3].
    DampedOscillator {
        omega: [f64; 3],
        zeta: [f64; 3],
        center_psd: f64,
        accel_psd: f64,
        /// Fit omega online per axis (the swing frequency depends on the pendulum, which the
        /// controller does not know); `omega` is then only the initial value.
        #[serde(default)]
        estimate_omega: bool,
        /// Frames in the fit window (60: 2 s at 30 Hz, one swing of a 1 m pendulum).
        #[serde(default = "default_fit_window")]
        fit_window: usize,
        /// Fitted values outside [min, max] are rejected [rad/s].
        #[serde(default = "default_omega_range")]
        omega_range: [f64; 2],
    },
}

fn default_fit_window() -> usize {
    60
}

fn default_omega_range() -> [f64; 2] {
    [0.5, 30.0]
}

impl Default for MotionModel {
    fn default() -> Self {
        MotionModel::ConstantAcceleration { jerk_psd: 1.0 }
    }
}

/// Discrete model of one axis: transition `f`, process noise `q`, and the rows that read
/// position, velocity and acceleration out of the state.
#[derive(Debug, Clone, Copy)]
pub struct AxisModel {
    pub f: Matrix3<f64>,
    pub q: Matrix3<f64>,
    pub h_pos: RowVector3<f64>,
    pub h_vel: RowVector3<f64>,
    pub h_acc: RowVector3<f64>,
}

impl AxisModel {
    /// Discretise continuous `x' = a x + w`, `E[w w^T] = qc`, over `dt` (Van Loan's method).
    fn discretise(a: Matrix3<f64>, qc: Matrix3<f64>, dt: f64) -> (Matrix3<f64>, Matrix3<f64>) {
        let mut big = SMatrix::<f64, 6, 6>::zeros();
        big.fixed_view_mut::<3, 3>(0, 0).copy_from(&(-a * dt));
        big.fixed_view_mut::<3, 3>(0, 3).copy_from(&(qc * dt));
        big.fixed_view_mut::<3, 3>(3, 3)
            .copy_from(&(a.transpose() * dt));
        let e = big.exp();
        let f_t = e.fixed_view::<3, 3>(3, 3).into_owned();
        let f = f_t.transpose();
        let q = f * e.fixed_view::<3, 3>(0, 3).into_owned();
        // Symmetrise against round-off.
        (f, 0.5 * (q + q.transpose()))
    }

    /// The discrete model of `axis` (0 = x, 1 = y, 2 = z) for `model` at step `dt`.
    pub fn new(model: &MotionModel, axis: usize, dt: f64) -> Self {
        match model {
            MotionModel::ConstantAcceleration { jerk_psd } => {
                let a = Matrix3::new(0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0);
                let qc = Matrix3::from_diagonal(&nalgebra::Vector3::new(0.0, 0.0, *jerk_psd));
                let (f, q) = Self::discretise(a, qc, dt);
                AxisModel {
                    f,
                    q,
                    h_pos: RowVector3::new(1.0, 0.0, 0.0),
                    h_vel: RowVector3::new(0.0, 1.0, 0.0),
                    h_acc: RowVector3::new(0.0, 0.0, 1.0),
                }
            }
            MotionModel::DampedOscillator {
                omega,
                zeta,
                center_psd,
                accel_psd,
                ..
            } => Self::oscillator(omega[axis], zeta[axis], *center_psd, *accel_psd, dt),
        }
    }

    /// The damped-oscillator axis with natural frequency `w` [rad/s] and damping ratio `z`
    /// (no allocation: called again whenever the online fit moves omega).
    pub fn oscillator(w: f64, z: f64, center_psd: f64, accel_psd: f64, dt: f64) -> Self {
        let a = Matrix3::new(0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, -w * w, -2.0 * z * w);
        let qc = Matrix3::from_diagonal(&nalgebra::Vector3::new(center_psd, 0.0, accel_psd));
        let (f, q) = Self::discretise(a, qc, dt);
        AxisModel {
            f,
            q,
            h_pos: RowVector3::new(1.0, 1.0, 0.0),
            h_vel: RowVector3::new(0.0, 0.0, 1.0),
            h_acc: RowVector3::new(0.0, -w * w, -2.0 * z * w),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn constant_acceleration_discretisation_is_exact() {
        let m = AxisModel::new(
            &MotionModel::ConstantAcceleration { jerk_psd: 2.0 },
            0,
            0.01,
        );
        let dt: f64 = 0.01;
        assert!((m.f[(0, 1)] - dt).abs() < 1e-12);
        assert!((m.f[(0, 2)] - 0.5 * dt * dt).abs() < 1e-12);
        // Known closed form: Q[0][0] = q dt^5 / 20, Q[2][2] = q dt.
        assert!((m.q[(0, 0)] - 2.0 * dt.powi(5) / 20.0).abs() < 1e-15);
        assert!((m.q[(2, 2)] - 2.0 * dt).abs() < 1e-12);
    }

    #[test]
    fn oscillator_transition_rotates_phase() {
        let w = 2.0 * std::f64::consts::PI; // 1 Hz
        let model = MotionModel::DampedOscillator {
            omega: [w; 3],
            zeta: [0.0; 3],
            center_psd: 0.0,
            accel_psd: 0.0,
            estimate_omega: false,
            fit_window: 60,
            omega_range: [0.5, 30.0],
        };
        let dt = 0.25; // quarter period: d -> velocity
        let m = AxisModel::new(&model, 1, dt);
        let x = m.f * nalgebra::Vector3::new(0.5, 1.0, 0.0);
        assert!((x[0] - 0.5).abs() < 1e-12, "centre is held");
        assert!(x[1].abs() < 1e-9, "displacement crosses zero after T/4");
        assert!((x[2] + w).abs() < 1e-9, "velocity is -omega * amplitude");
    }
}
