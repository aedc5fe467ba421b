//! Online estimate of the swing frequency omega for the damped-oscillator motion model.
//!
//! The fused measurements of the last `window` frames (world frame, at their capture times) are
//! fitted per axis with a second-order autoregression with a constant,
//! `x_j = a1 x_{j-L} + a2 x_{j-2L} + b` (Prony's method). A sampled damped sinusoid around a
//! centre satisfies it exactly with `a1 = 2 r cos(theta)`, `a2 = -r^2`, `r = exp(-zeta omega L T)`
//! and `theta = omega_d L T`, so `omega = sqrt(theta^2 + ln(r)^2) / (L T)`. The lag L is chosen so
//! that theta is about half a radian, where acos is well conditioned; T is the mean frame period
//! of the window (the 30 Hz camera's 33/34 ms spacing is treated as uniform).
//!
//! A fit is accepted only if it explains the axis (R^2 >= `MIN_R2`), is a decaying or steady
//! oscillation (r <= 1.02), and lies in `[omega_min, omega_max]`; an axis that does not swing
//! (noise only, or a slow drift) keeps its previous omega. Fixed-size storage: no allocation.

use nalgebra::{Matrix3, Vector3};

/// Most frames the window can hold.
pub const MAX_WINDOW: usize = 128;
/// Share of the window's variance the fit must explain.
const MIN_R2: f64 = 0.98;
/// theta L the lag aims for [rad].
const THETA_TARGET: f64 = 0.5;

/// The fit's ring of recent fused measurements.
#[derive(Debug, Clone)]
pub struct OmegaFit {
    window: usize,
    omega_min: f64,
    omega_max: f64,
    t_us: [i64; MAX_WINDOW],
    z: [Vector3<f64>; MAX_WINDOW],
    /// Index of the oldest sample and number of samples.
    start: usize,
    len: usize,
    /// Accepted fits per axis.
    pub accepted: [u64; 3],
    /// Rejected fits per axis (no oscillation explained).
    pub rejected: [u64; 3],
}

impl OmegaFit {
    pub fn new(window: usize, omega_min: f64, omega_max: f64) -> Self {
        Self {
            window: window.clamp(8, MAX_WINDOW),
            omega_min,
            omega_max,
            t_us: [0; MAX_WINDOW],
            z: [Vector3::zeros(); MAX_WINDOW],
            start: 0,
            len: 0,
            accepted: [0; 3],
            rejected: [0; 3],
        }
    }

    /// Adds a fused measurement; frames must come in capture order (older ones are ignored).
    pub fn push(&mut self, t_us: i64, z: Vector3<f64>) {
        if self.len > 0 && t_us <= self.t_us[(self.start + self.len - 1) % MAX_WINDOW] {
            return;
        }
        if self.len == self.window {
            self.start = (self.start + 1) % MAX_WINDOW;
            self.len -= 1;
        }
        let i = (self.start + self.len) % MAX_WINDOW;
        self.t_us[i] = t_us;
        self.z[i] = z;
        self.len += 1;
    }

    /// Empties the window (a gap in the frames); the counters stay.
    pub fn clear(&mut self) {
        self.start = 0;
        self.len = 0;
    }

    /// True once the window is full.
    pub fn ready(&self) -> bool {
        self.len == self.window
    }

    fn at(&self, j: usize) -> &Vector3<f64> {
        &self.z[(self.start + j) % MAX_WINDOW]
    }

    /// omega of `axis` from the window, or `None` if the axis does not oscillate clearly.
    pub fn fit(&mut self, axis: usize) -> Option<f64> {
        let r = self.fit_inner(axis);
        match r {
            Some(_) => self.accepted[axis] += 1,
            None => self.rejected[axis] += 1,
        }
        r
    }

    fn fit_inner(&self, axis: usize) -> Option<f64> {
        if !self.ready() {
            return None;
        }
        let n = self.len;
        let span = (self.t_us[(self.start + n - 1) % MAX_WINDOW] - self.t_us[self.start]) as f64;
        let t = span * 1e-6 / (n - 1) as f64;
        if t.is_nan() || t <= 0.0 {
            return None;
        }
        // Coarse passes at lags 1, 2, 4, ... until theta is large enough to trust (at lag 1 a
        // slow swing's theta drowns in noise), then the lag that puts theta near THETA_TARGET.
        let max_lag = (n / 6).max(1);
        let mut coarse = None;
        let mut l = 1;
        while l <= max_lag {
            if let Some((theta, _, _)) = self.ar2(axis, l) {
                coarse = Some(theta / l as f64);
                if theta >= 0.5 * THETA_TARGET {
                    break;
                }
            }
            l *= 2;
        }
        let lag = ((THETA_TARGET / coarse?).round() as usize).clamp(1, max_lag);
        let (theta, r, r2) = self.ar2(axis, lag)?;
        if r2 < MIN_R2 || r > 1.02 {
            return None;
        }
        let lt = lag as f64 * t;
        let omega = (theta * theta + r.min(1.0).ln().powi(2)).sqrt() / lt;
        (omega >= self.omega_min && omega <= self.omega_max).then_some(omega)
    }

    /// AR(2) at lag `l` on `axis`: (theta, r, R^2), or `None` if it is not an oscillation.
    fn ar2(&self, axis: usize, l: usize) -> Option<(f64, f64, f64)> {
        let n = self.len;
        if n < 2 * l + 4 {
            return None;
        }
        // Centre the data for conditioning; the constant b absorbs the rest.
        let mean = (0..n).map(|j| self.at(j)[axis]).sum::<f64>() / n as f64;
        let x = |j: usize| self.at(j)[axis] - mean;
        let mut ata = Matrix3::zeros();
        let mut aty = Vector3::zeros();
        for j in 2 * l..n {
            let f = Vector3::new(x(j - l), x(j - 2 * l), 1.0);
            ata += f * f.transpose();
            aty += f * x(j);
        }
        let p = ata.cholesky()?.solve(&aty);
        let (a1, a2) = (p[0], p[1]);
        let (mut ss_res, mut ss_tot) = (0.0, 0.0);
        for j in 2 * l..n {
            let e = x(j) - (a1 * x(j - l) + a2 * x(j - 2 * l) + p[2]);
            ss_res += e * e;
            ss_tot += x(j) * x(j);
        }
        // NaN-safe: a non-finite solve fails one of these.
        if a2.is_nan() || a2 >= 0.0 || ss_tot.is_nan() || ss_tot <= 0.0 {
            return None;
        }
        let r = (-a2).sqrt();
        let c = a1 / (2.0 * r);
        if c.is_nan() || c.abs() >= 1.0 {
            return None;
        }
        Some((c.acos(), r, 1.0 - ss_res / ss_tot))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Frames of a damped swing on x (and a still y, a slow drift on z) at 30 Hz.
    fn fill(fit: &mut OmegaFit, omega: f64, zeta: f64, sigma: f64) {
        let mut seed = 1u64;
        let mut noise = || {
            // xorshift: deterministic, enough for a small perturbation.
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            ((seed >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 2.0 * sigma
        };
        let wd = omega * (1.0 - zeta * zeta).sqrt();
        for k in 0..120i64 {
            let t_us = k * 1_000_000 / 30;
            let t = t_us as f64 * 1e-6;
            let x = 0.4 + 0.15 * (-zeta * omega * t).exp() * (wd * t).cos();
            fit.push(
                t_us,
                Vector3::new(x + noise(), 0.2 + noise(), 1.0 + 0.01 * t),
            );
        }
    }

    #[test]
    fn recovers_omega_of_a_noisy_damped_swing() {
        for (omega, zeta) in [(3.13, 0.03), (2.0, 0.0), (6.0, 0.05)] {
            let mut f = OmegaFit::new(60, 0.5, 20.0);
            fill(&mut f, omega, zeta, 0.002);
            let w = f.fit(0).unwrap_or_else(|| panic!("omega {omega}: no fit"));
            // 2 mm noise on a 150 mm swing over 0.6-2 periods: within 3.2 % measured.
            assert!(
                (w - omega).abs() < 0.05 * omega,
                "omega {omega}: fitted {w}"
            );
        }
    }

    #[test]
    fn axes_that_do_not_swing_are_rejected() {
        let mut f = OmegaFit::new(60, 0.5, 20.0);
        fill(&mut f, 3.13, 0.03, 0.002);
        assert_eq!(f.fit(1), None, "noise only");
        assert_eq!(f.fit(2), None, "linear drift");
        assert_eq!((f.accepted, f.rejected), ([0; 3], [0, 1, 1]));
        let mut short = OmegaFit::new(60, 0.5, 20.0);
        short.push(0, Vector3::zeros());
        assert_eq!(short.fit(0), None, "window not full");
        // Out-of-order frames are ignored.
        short.push(0, Vector3::repeat(1.0));
        assert_eq!(short.len, 1);
    }
}
