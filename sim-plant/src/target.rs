//! Moving targets: the swinging workpiece of the 6-DOF setup (paper section II.B, Fig 5) and the
//! point beacon of the planar 2-DOF experiment (Fig 9).
//!
//! Both are pure functions of their own state and the time step the caller passes in; nothing
//! here reads a clock.

use nalgebra::{Isometry3, Point2, Translation3, UnitQuaternion, Vector2, Vector3};
use serde::Deserialize;

use crate::ConfigError;

/// Standard gravity [m/s^2], pointing along -z of the world frame.
pub const GRAVITY: f64 = 9.80665;

/// Largest RK4 substep of the pendulum [s]; at 0.5 ms the local error of a 1 m pendulum is
/// below 1e-15 rad, far under anything the camera could see.
const MAX_SWING_SUBSTEP: f64 = 5e-4;

/// Ground truth of a target at one instant, world frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TargetTruth {
    /// Pose of the grasp point: position of the point that coincides with the robot's wrist
    /// point at grasp, orientation of the target's co-rotating frame.
    pub pose: Isometry3<f64>,
    /// Linear velocity of the grasp point [m/s].
    pub linear_velocity: Vector3<f64>,
    /// Linear acceleration of the grasp point [m/s^2].
    pub linear_acceleration: Vector3<f64>,
    /// Angular velocity of the target frame [rad/s].
    pub angular_velocity: Vector3<f64>,
}

/// Parameters of the swinging target. The pendulum hangs from a pivot carried by the conveyor
/// and swings about the world x axis, i.e. in the y-z plane in front of the robot.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SwingConfig {
    /// Pivot position at t = 0 [m, world].
    pub pivot: [f64; 3],
    /// Pendulum length from pivot to the target frame origin [m].
    pub length: f64,
    /// Initial amplitude of the swing angle [rad] (`theta(0) = amplitude * cos(phase)`).
    pub amplitude: f64,
    /// Damping ratio zeta of the swing (dimensionless, 0 <= zeta < 1).
    pub damping_ratio: f64,
    /// Conveyor velocity carrying the pivot [m/s, world].
    #[serde(default)]
    pub conveyor_velocity: [f64; 3],
    /// Initial phase of the swing [rad], as in `A exp(-zeta w0 t) cos(w_d t + phase)`.
    #[serde(default)]
    pub phase: f64,
    /// Grasp-point offset from the target frame origin, in the target's co-rotating frame [m].
    #[serde(default)]
    pub grasp_offset: [f64; 3],
}

impl SwingConfig {
    /// Checks the numbers; `prefix` names the table (e.g. `target`) in the error.
    pub fn validate(&self, prefix: &str) -> Result<(), ConfigError> {
        let f = |name: &str| format!("{prefix}.{name}");
        finite_all(&self.pivot, &f("pivot"))?;
        finite_all(&self.conveyor_velocity, &f("conveyor_velocity"))?;
        finite_all(&self.grasp_offset, &f("grasp_offset"))?;
        positive(self.length, &f("length"))?;
        finite(self.amplitude, &f("amplitude"))?;
        finite(self.phase, &f("phase"))?;
        if self.amplitude.abs() >= std::f64::consts::PI {
            return Err(ConfigError::new(f("amplitude"), "must be below pi rad"));
        }
        if !(0.0..1.0).contains(&self.damping_ratio) {
            return Err(ConfigError::new(f("damping_ratio"), "must be in [0, 1)"));
        }
        Ok(())
    }

    /// Small-angle natural frequency w0 = sqrt(g / L) [rad/s].
    pub fn natural_frequency(&self) -> f64 {
        (GRAVITY / self.length).sqrt()
    }

    /// Small-angle damped frequency w_d = w0 sqrt(1 - zeta^2) [rad/s].
    pub fn damped_frequency(&self) -> f64 {
        self.natural_frequency() * (1.0 - self.damping_ratio * self.damping_ratio).sqrt()
    }
}

/// Damped pendulum `theta'' + 2 zeta w0 theta' + w0^2 sin(theta) = 0`, integrated with RK4 in
/// substeps of at most 0.5 ms (the full nonlinear swing, not the small-angle solution).
#[derive(Debug, Clone)]
pub struct SwingingTarget {
    cfg: SwingConfig,
    w0_sq: f64,
    two_zeta_w0: f64,
    time: f64,
    theta: f64,
    theta_dot: f64,
}

impl SwingingTarget {
    /// Starts the swing at t = 0 from the state of the small-angle solution with the configured
    /// amplitude and phase.
    pub fn new(cfg: SwingConfig) -> Result<Self, ConfigError> {
        cfg.validate("target")?;
        let w0 = cfg.natural_frequency();
        let wd = cfg.damped_frequency();
        let zeta = cfg.damping_ratio;
        let theta = cfg.amplitude * cfg.phase.cos();
        let theta_dot = -cfg.amplitude * (wd * cfg.phase.sin() + zeta * w0 * cfg.phase.cos());
        Ok(Self {
            w0_sq: w0 * w0,
            two_zeta_w0: 2.0 * zeta * w0,
            cfg,
            time: 0.0,
            theta,
            theta_dot,
        })
    }

    /// Simulated time since start [s].
    pub fn time(&self) -> f64 {
        self.time
    }

    /// Swing angle about world x [rad] and its rate [rad/s].
    pub fn swing(&self) -> (f64, f64) {
        (self.theta, self.theta_dot)
    }

    /// Advances by `dt` seconds (non-positive or non-finite `dt` does nothing).
    pub fn step(&mut self, dt: f64) {
        if !(dt.is_finite() && dt > 0.0) {
            return;
        }
        let n = (dt / MAX_SWING_SUBSTEP).ceil().max(1.0);
        let h = dt / n;
        for _ in 0..n as u64 {
            self.rk4(h);
        }
        self.time += dt;
    }

    fn accel(&self, theta: f64, theta_dot: f64) -> f64 {
        -self.w0_sq * theta.sin() - self.two_zeta_w0 * theta_dot
    }

    fn rk4(&mut self, h: f64) {
        let (x, v) = (self.theta, self.theta_dot);
        let k1x = v;
        let k1v = self.accel(x, v);
        let k2x = v + 0.5 * h * k1v;
        let k2v = self.accel(x + 0.5 * h * k1x, k2x);
        let k3x = v + 0.5 * h * k2v;
        let k3v = self.accel(x + 0.5 * h * k2x, k3x);
        let k4x = v + h * k3v;
        let k4v = self.accel(x + h * k3x, k4x);
        self.theta = x + h / 6.0 * (k1x + 2.0 * k2x + 2.0 * k3x + k4x);
        self.theta_dot = v + h / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v);
    }

    /// Ground truth of the grasp point now.
    pub fn truth(&self) -> TargetTruth {
        let c = &self.cfg;
        let pivot = Vector3::from(c.pivot) + Vector3::from(c.conveyor_velocity) * self.time;
        let rot = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), self.theta);
        // Target frame origin hangs at -L along the rotated z; the grasp point rides with it.
        let arm = rot * (Vector3::new(0.0, 0.0, -c.length) + Vector3::from(c.grasp_offset));
        let omega = Vector3::new(self.theta_dot, 0.0, 0.0);
        let alpha = Vector3::new(self.accel(self.theta, self.theta_dot), 0.0, 0.0);
        TargetTruth {
            pose: Isometry3::from_parts(Translation3::from(pivot + arm), rot),
            linear_velocity: Vector3::from(c.conveyor_velocity) + omega.cross(&arm),
            linear_acceleration: alpha.cross(&arm) + omega.cross(&omega.cross(&arm)),
            angular_velocity: omega,
        }
    }
}

/// Path of the point beacon in the plane of the 2-DOF arm (world x-y at a fixed height).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum BeaconPath {
    /// Beacon held still.
    Fixed {
        /// Position in the plane [m].
        point: [f64; 2],
    },
    /// Uniform motion on a circle.
    Circle {
        /// Centre [m].
        center: [f64; 2],
        /// Radius [m].
        radius: f64,
        /// Time for one revolution [s]; negative runs clockwise.
        period: f64,
        /// Angle at t = 0 [rad].
        #[serde(default)]
        phase: f64,
    },
    /// Sinusoidal back-and-forth between two points, like a hand moving the beacon.
    Segment {
        /// One end [m].
        from: [f64; 2],
        /// Other end [m].
        to: [f64; 2],
        /// Time for a full there-and-back [s].
        period: f64,
    },
    /// Closed polyline traversed at constant speed.
    Waypoints {
        /// Corners [m]; the path closes back to the first.
        points: Vec<[f64; 2]>,
        /// Speed along the path [m/s].
        speed: f64,
    },
}

/// The point beacon of the 2-DOF experiment.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BeaconConfig {
    /// Height of the beacon plane above the world x-y plane [m].
    #[serde(default)]
    pub height: f64,
    /// Motion in the plane (`[target.path]`, with `kind = "circle"` etc.).
    pub path: BeaconPath,
}

impl BeaconConfig {
    /// Checks the numbers; `prefix` names the table in the error.
    pub fn validate(&self, prefix: &str) -> Result<(), ConfigError> {
        let f = |name: &str| format!("{prefix}.{name}");
        finite(self.height, &f("height"))?;
        match &self.path {
            BeaconPath::Fixed { point } => finite_all(point, &f("point")),
            BeaconPath::Circle {
                center,
                radius,
                period,
                phase,
            } => {
                finite_all(center, &f("center"))?;
                positive(*radius, &f("radius"))?;
                finite(*phase, &f("phase"))?;
                if !(period.is_finite() && *period != 0.0) {
                    return Err(ConfigError::new(f("period"), "must be finite and non-zero"));
                }
                Ok(())
            }
            BeaconPath::Segment { from, to, period } => {
                finite_all(from, &f("from"))?;
                finite_all(to, &f("to"))?;
                positive(*period, &f("period"))
            }
            BeaconPath::Waypoints { points, speed } => {
                if points.len() < 2 {
                    return Err(ConfigError::new(f("points"), "needs at least 2 points"));
                }
                for (i, p) in points.iter().enumerate() {
                    finite_all(p, &format!("{prefix}.points[{i}]"))?;
                }
                if polyline_length(points) <= 0.0 {
                    return Err(ConfigError::new(f("points"), "path has zero length"));
                }
                positive(*speed, &f("speed"))
            }
        }
    }
}

fn polyline_length(points: &[[f64; 2]]) -> f64 {
    (0..points.len())
        .map(|i| {
            let a = Point2::from(points[i]);
            let b = Point2::from(points[(i + 1) % points.len()]);
            (b - a).norm()
        })
        .sum()
}

/// Point beacon moving along a [`BeaconPath`]; stateless apart from the configuration, so
/// `truth(t)` is exact at any time.
#[derive(Debug, Clone)]
pub struct Beacon {
    cfg: BeaconConfig,
    perimeter: f64,
}

impl Beacon {
    /// Validates the path.
    pub fn new(cfg: BeaconConfig) -> Result<Self, ConfigError> {
        cfg.validate("target")?;
        let perimeter = match &cfg.path {
            BeaconPath::Waypoints { points, .. } => polyline_length(points),
            _ => 0.0,
        };
        Ok(Self { cfg, perimeter })
    }

    /// Position, velocity and acceleration in the plane at time `t` [s].
    pub fn planar(&self, t: f64) -> (Vector2<f64>, Vector2<f64>, Vector2<f64>) {
        use std::f64::consts::TAU;
        match &self.cfg.path {
            BeaconPath::Fixed { point } => {
                (Vector2::from(*point), Vector2::zeros(), Vector2::zeros())
            }
            BeaconPath::Circle {
                center,
                radius,
                period,
                phase,
            } => {
                let w = TAU / period;
                let a = w * t + phase;
                let (s, c) = a.sin_cos();
                (
                    Vector2::from(*center) + *radius * Vector2::new(c, s),
                    radius * w * Vector2::new(-s, c),
                    -radius * w * w * Vector2::new(c, s),
                )
            }
            BeaconPath::Segment { from, to, period } => {
                let (a, b) = (Vector2::from(*from), Vector2::from(*to));
                let w = TAU / period;
                // 0 at `from`, 1 at `to`, starting at `from` with zero velocity.
                let u = 0.5 * (1.0 - (w * t).cos());
                let du = 0.5 * w * (w * t).sin();
                let ddu = 0.5 * w * w * (w * t).cos();
                (a + (b - a) * u, (b - a) * du, (b - a) * ddu)
            }
            BeaconPath::Waypoints { points, speed } => {
                let mut s = (speed * t).rem_euclid(self.perimeter);
                for i in 0..points.len() {
                    let a = Vector2::from(points[i]);
                    let b = Vector2::from(points[(i + 1) % points.len()]);
                    let len = (b - a).norm();
                    if len > 0.0 && (s < len || i + 1 == points.len()) {
                        let dir = (b - a) / len;
                        return (a + dir * s.min(len), dir * *speed, Vector2::zeros());
                    }
                    s -= len;
                }
                (Vector2::from(points[0]), Vector2::zeros(), Vector2::zeros())
            }
        }
    }

    /// Ground truth at time `t`: a point, so the orientation is the identity.
    pub fn truth(&self, t: f64) -> TargetTruth {
        let (p, v, a) = self.planar(t);
        TargetTruth {
            pose: Isometry3::translation(p.x, p.y, self.cfg.height),
            linear_velocity: Vector3::new(v.x, v.y, 0.0),
            linear_acceleration: Vector3::new(a.x, a.y, 0.0),
            angular_velocity: Vector3::zeros(),
        }
    }
}

pub(crate) fn finite(x: f64, field: &str) -> Result<(), ConfigError> {
    if x.is_finite() {
        Ok(())
    } else {
        Err(ConfigError::new(field, "must be finite"))
    }
}

pub(crate) fn finite_all(xs: &[f64], field: &str) -> Result<(), ConfigError> {
    xs.iter().try_for_each(|&x| finite(x, field))
}

pub(crate) fn positive(x: f64, field: &str) -> Result<(), ConfigError> {
    if x.is_finite() && x > 0.0 {
        Ok(())
    } else {
        Err(ConfigError::new(field, "must be finite and > 0"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::{PI, TAU};

    fn swing(amplitude: f64, zeta: f64) -> SwingConfig {
        SwingConfig {
            pivot: [1.6, 0.0, 2.2],
            length: 1.0,
            amplitude,
            damping_ratio: zeta,
            conveyor_velocity: [0.0; 3],
            phase: 0.0,
            grasp_offset: [0.0; 3],
        }
    }

    /// Times of successive upward zero crossings and the peak angles, by 1 ms steps with
    /// linear interpolation of the crossing.
    fn crossings_and_peaks(t: &mut SwingingTarget, seconds: f64) -> (Vec<f64>, Vec<f64>) {
        let dt = 1e-3;
        let (mut ups, mut peaks) = (Vec::new(), Vec::new());
        let (mut prev, mut prev_rate) = t.swing();
        for _ in 0..(seconds / dt) as usize {
            t.step(dt);
            let (th, rate) = t.swing();
            if prev < 0.0 && th >= 0.0 {
                ups.push(t.time() - dt * th / (th - prev));
            }
            if prev_rate > 0.0 && rate <= 0.0 {
                peaks.push(th.max(prev));
            }
            (prev, prev_rate) = (th, rate);
        }
        (ups, peaks)
    }

    #[test]
    fn small_swing_matches_analytic_damped_period_and_decay() {
        let cfg = swing(0.01, 0.05);
        let wd = cfg.damped_frequency();
        let w0 = cfg.natural_frequency();
        let mut t = SwingingTarget::new(cfg).unwrap();
        let (ups, peaks) = crossings_and_peaks(&mut t, 20.0);
        assert!(ups.len() >= 8, "{ups:?}");
        let period = (ups[ups.len() - 1] - ups[0]) / (ups.len() - 1) as f64;
        let expected = TAU / wd;
        // sin(theta) vs theta at 0.01 rad shifts the period by ~6e-6 relative.
        assert!(
            (period - expected).abs() / expected < 1e-4,
            "period {period} vs {expected}"
        );
        // Amplitude ratio between successive peaks: exp(-zeta w0 T_d).
        let ratio = peaks[4] / peaks[3];
        let expected_ratio = (-0.05 * w0 * expected).exp();
        assert!(
            (ratio - expected_ratio).abs() < 1e-3,
            "decay {ratio} vs {expected_ratio}"
        );
    }

    #[test]
    fn large_undamped_swing_matches_elliptic_period_and_conserves_energy() {
        let a = 1.0_f64; // rad, far from small-angle
        let mut cfg = swing(a, 0.0);
        cfg.phase = 0.0;
        let w0 = cfg.natural_frequency();
        let mut t = SwingingTarget::new(cfg).unwrap();
        // Exact period 4 K(k) / w0 with k = sin(a/2); K by the arithmetic-geometric mean.
        let k = (a / 2.0).sin();
        let (mut x, mut y) = (1.0_f64, (1.0 - k * k).sqrt());
        for _ in 0..20 {
            (x, y) = (0.5 * (x + y), (x * y).sqrt());
        }
        let expected = 4.0 * (PI / (2.0 * x)) / w0;
        let energy = |t: &SwingingTarget| {
            let (th, rate) = t.swing();
            0.5 * rate * rate + w0 * w0 * (1.0 - th.cos())
        };
        let e0 = energy(&t);
        let (ups, _) = crossings_and_peaks(&mut t, 30.0);
        let period = (ups[ups.len() - 1] - ups[0]) / (ups.len() - 1) as f64;
        assert!(
            (period - expected).abs() / expected < 1e-5,
            "period {period} vs {expected}"
        );
        assert!((energy(&t) - e0).abs() / e0 < 1e-9);
        // Small-angle formula would be 8 % off here, so the test really sees the nonlinearity.
        assert!((period - TAU / w0) / period > 0.05);
    }

    #[test]
    fn phase_sets_initial_state_of_small_angle_solution() {
        let mut cfg = swing(0.2, 0.1);
        cfg.phase = PI / 2.0;
        let wd = cfg.damped_frequency();
        let t = SwingingTarget::new(cfg).unwrap();
        let (th, rate) = t.swing();
        assert!(th.abs() < 1e-12);
        assert!((rate + 0.2 * wd).abs() < 1e-12);
    }

    #[test]
    fn grasp_point_and_orientation_follow_the_swing() {
        let mut cfg = swing(0.3, 0.0);
        cfg.grasp_offset = [0.0, 0.0, 0.2];
        cfg.conveyor_velocity = [0.0, 0.1, 0.0];
        let mut t = SwingingTarget::new(cfg).unwrap();
        let tr = t.truth();
        // At theta = 0.3 about x: origin at pivot + R(-0.8 z).
        let r = 0.8;
        let expected = Vector3::new(1.6, r * 0.3_f64.sin(), 2.2 - r * 0.3_f64.cos());
        assert!((tr.pose.translation.vector - expected).norm() < 1e-12);
        assert!((tr.pose.rotation.angle() - 0.3).abs() < 1e-12);
        // Velocity by finite difference of the truth matches the reported velocity.
        let dt = 1e-4;
        let p0 = tr.pose.translation.vector;
        t.step(dt);
        let p1 = t.truth().pose.translation.vector;
        let fd = (p1 - p0) / dt;
        let v_mid = 0.5 * (tr.linear_velocity + t.truth().linear_velocity);
        assert!((fd - v_mid).norm() < 1e-6, "{fd} vs {v_mid}");
        let fa = (t.truth().linear_velocity - tr.linear_velocity) / dt;
        let a_mid = 0.5 * (tr.linear_acceleration + t.truth().linear_acceleration);
        assert!((fa - a_mid).norm() < 1e-5, "{fa} vs {a_mid}");
        // Motion stays in the y-z plane apart from the conveyor (which here is along y).
        assert!((p1.x - 1.6).abs() < 1e-15);
    }

    #[test]
    fn bad_swing_config_names_the_field() {
        let mut cfg = swing(0.1, 0.0);
        cfg.length = -1.0;
        let e = SwingingTarget::new(cfg).unwrap_err();
        assert_eq!(e.field, "target.length");
        let mut cfg = swing(0.1, 1.5);
        cfg.damping_ratio = 1.5;
        assert_eq!(
            SwingingTarget::new(cfg).unwrap_err().field,
            "target.damping_ratio"
        );
        let mut cfg = swing(0.1, 0.0);
        cfg.pivot[1] = f64::NAN;
        assert_eq!(SwingingTarget::new(cfg).unwrap_err().field, "target.pivot");
    }

    #[test]
    fn beacon_paths() {
        let circle = Beacon::new(BeaconConfig {
            height: 0.5,
            path: BeaconPath::Circle {
                center: [0.5, 0.2],
                radius: 0.1,
                period: 2.0,
                phase: 0.0,
            },
        })
        .unwrap();
        let tr = circle.truth(0.5);
        assert!((tr.pose.translation.vector - Vector3::new(0.5, 0.3, 0.5)).norm() < 1e-12);
        assert!((tr.linear_velocity.norm() - 0.1 * PI).abs() < 1e-12);

        let seg = Beacon::new(BeaconConfig {
            height: 0.0,
            path: BeaconPath::Segment {
                from: [0.0, 0.0],
                to: [1.0, 0.0],
                period: 4.0,
            },
        })
        .unwrap();
        assert!((seg.planar(2.0).0 - Vector2::new(1.0, 0.0)).norm() < 1e-12);
        assert!((seg.planar(1.0).0 - Vector2::new(0.5, 0.0)).norm() < 1e-12);

        let square = Beacon::new(BeaconConfig {
            height: 0.0,
            path: BeaconPath::Waypoints {
                points: vec![[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]],
                speed: 0.5,
            },
        })
        .unwrap();
        // 3 s at 0.5 m/s = 1.5 m: halfway up the second edge.
        let (p, v, _) = square.planar(3.0);
        assert!((p - Vector2::new(1.0, 0.5)).norm() < 1e-12, "{p}");
        assert!((v - Vector2::new(0.0, 0.5)).norm() < 1e-12);
        // Loops after the 4 m perimeter.
        assert!((square.planar(8.0 + 3.0).0 - p).norm() < 1e-9);
    }

    #[test]
    fn bad_beacon_config_names_the_field() {
        let e = Beacon::new(BeaconConfig {
            height: 0.0,
            path: BeaconPath::Waypoints {
                points: vec![[0.0, 0.0], [f64::INFINITY, 0.0]],
                speed: 1.0,
            },
        })
        .unwrap_err();
        assert_eq!(e.field, "target.points[1]");
    }
}
