//! Eye-in-hand vision sensor: samples the target at a low rate and delivers each measurement a
//! fixed latency later (the "visual sensing dynamics" the controller's VSDC must compensate).
//!
//! Sans-IO: the owner calls [`Camera::handle_tick`] once per plant step with the current time
//! and poses, then drains [`Camera::poll_measurement`]. Time is integer microseconds so that
//! capture schedules never drift.

use std::collections::VecDeque;

use nalgebra::{Isometry3, UnitQuaternion, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Bernoulli, Distribution, Normal};
use serde::Deserialize;

use crate::ConfigError;
use crate::target::{finite, positive};

/// What the sensor reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum MeasurementKind {
    /// Stereo pair: target position and orientation in the camera frame.
    #[default]
    StereoPose,
    /// Position-sensitive detector: image-plane position of a point beacon only.
    PsdPoint,
}

/// Sensor configuration; times in the units the paper quotes (Hz, ms).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraConfig {
    /// Stereo pose or PSD point.
    #[serde(default)]
    pub kind: MeasurementKind,
    /// Sampling rate [Hz] (paper: 30).
    #[serde(default = "default_rate")]
    pub rate_hz: f64,
    /// Capture-to-publish latency [ms] (paper: 33).
    #[serde(default = "default_latency")]
    pub latency_ms: f64,
    /// Standard deviation of position noise per axis [m].
    #[serde(default)]
    pub position_sigma: f64,
    /// Standard deviation of orientation noise per rotation-vector axis [rad].
    #[serde(default)]
    pub orientation_sigma: f64,
    /// Standard deviation of PSD image-point noise per axis [normalised image units].
    #[serde(default)]
    pub image_sigma: f64,
    /// Probability that a captured frame is lost and never published.
    #[serde(default)]
    pub drop_probability: f64,
    /// Half-angle of the field-of-view cone around the camera +z axis [deg].
    #[serde(default = "default_fov")]
    pub fov_half_angle_deg: f64,
    /// Closest depth along the line of sight the sensor resolves [m].
    #[serde(default)]
    pub min_range: f64,
    /// Farthest range [m].
    #[serde(default = "default_max_range")]
    pub max_range: f64,
    /// URDF link carrying the camera (eye-in-hand); absent means the last link.
    #[serde(default)]
    pub link: Option<String>,
    /// Camera origin in that link's frame [m].
    #[serde(default)]
    pub mount_xyz: [f64; 3],
    /// Camera orientation in that link's frame, URDF roll-pitch-yaw [rad]; camera +z is the
    /// line of sight.
    #[serde(default)]
    pub mount_rpy: [f64; 3],
}

fn default_rate() -> f64 {
    30.0
}
fn default_latency() -> f64 {
    33.0
}
fn default_fov() -> f64 {
    30.0
}
fn default_max_range() -> f64 {
    5.0
}

impl Default for CameraConfig {
    fn default() -> Self {
        Self {
            kind: MeasurementKind::StereoPose,
            rate_hz: default_rate(),
            latency_ms: default_latency(),
            position_sigma: 0.0,
            orientation_sigma: 0.0,
            image_sigma: 0.0,
            drop_probability: 0.0,
            fov_half_angle_deg: default_fov(),
            min_range: 0.0,
            max_range: default_max_range(),
            link: None,
            mount_xyz: [0.0; 3],
            mount_rpy: [0.0; 3],
        }
    }
}

impl CameraConfig {
    /// Checks the numbers; `prefix` names the table in the error.
    pub fn validate(&self, prefix: &str) -> Result<(), ConfigError> {
        let f = |name: &str| format!("{prefix}.{name}");
        positive(self.rate_hz, &f("rate_hz"))?;
        if self.rate_hz > 1000.0 {
            return Err(ConfigError::new(f("rate_hz"), "must be <= 1000"));
        }
        nonneg(self.latency_ms, &f("latency_ms"))?;
        if self.latency_ms > 10_000.0 {
            return Err(ConfigError::new(f("latency_ms"), "must be <= 10000"));
        }
        nonneg(self.position_sigma, &f("position_sigma"))?;
        nonneg(self.orientation_sigma, &f("orientation_sigma"))?;
        nonneg(self.image_sigma, &f("image_sigma"))?;
        if !(0.0..=1.0).contains(&self.drop_probability) {
            return Err(ConfigError::new(f("drop_probability"), "must be in [0, 1]"));
        }
        if !(self.fov_half_angle_deg > 0.0 && self.fov_half_angle_deg < 90.0) {
            return Err(ConfigError::new(
                f("fov_half_angle_deg"),
                "must be in (0, 90)",
            ));
        }
        nonneg(self.min_range, &f("min_range"))?;
        positive(self.max_range, &f("max_range"))?;
        if self.max_range <= self.min_range {
            return Err(ConfigError::new(f("max_range"), "must exceed min_range"));
        }
        crate::target::finite_all(&self.mount_xyz, &f("mount_xyz"))?;
        crate::target::finite_all(&self.mount_rpy, &f("mount_rpy"))
    }

    /// Camera pose in its link's frame.
    pub fn mount(&self) -> Isometry3<f64> {
        let [x, y, z] = self.mount_xyz;
        let [r, p, w] = self.mount_rpy;
        Isometry3::from_parts(
            nalgebra::Translation3::new(x, y, z),
            UnitQuaternion::from_euler_angles(r, p, w),
        )
    }

    fn period_us(&self) -> f64 {
        1e6 / self.rate_hz
    }

    fn latency_us(&self) -> i64 {
        (self.latency_ms * 1e3).round() as i64
    }
}

fn nonneg(x: f64, field: &str) -> Result<(), ConfigError> {
    finite(x, field)?;
    if x < 0.0 {
        return Err(ConfigError::new(field, "must be >= 0"));
    }
    Ok(())
}

/// One sensor output, camera frame. Mirrors `hil.camera_measurement`, without depending on it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraMeasurement {
    /// When the image was taken [us].
    pub capture_utime: i64,
    /// When the measurement left the sensor [us].
    pub publish_utime: i64,
    /// Capture index; a gap means a dropped frame.
    pub seq: i64,
    /// False when the target is outside the field-of-view cone or range.
    pub valid: bool,
    /// Stereo pose or PSD point.
    pub kind: MeasurementKind,
    /// Target position in the camera frame [m] (stereo; zero for PSD or when invalid).
    pub position: Vector3<f64>,
    /// Target orientation in the camera frame (stereo; identity for PSD or when invalid).
    pub orientation: UnitQuaternion<f64>,
    /// Normalised image-plane position (x/z, y/z) (PSD; zero for stereo or when invalid).
    pub image_point: [f64; 2],
    /// Noise levels the sensor claims (position, or image for PSD) [m].
    pub position_sigma: f64,
    /// Orientation noise level [rad].
    pub orientation_sigma: f64,
}

/// The sensor: schedule, noise source and the queue of measurements in flight.
#[derive(Debug, Clone)]
pub struct Camera {
    cfg: CameraConfig,
    cos_fov: f64,
    rng: ChaCha8Rng,
    drop: Bernoulli,
    start_us: Option<i64>,
    next_k: i64,
    pending: VecDeque<CameraMeasurement>,
    dropped: u64,
}

impl Camera {
    /// Creates the sensor; `seed` makes noise and drops repeatable.
    pub fn new(cfg: CameraConfig, seed: u64) -> Result<Self, ConfigError> {
        cfg.validate("camera")?;
        let drop = Bernoulli::new(cfg.drop_probability)
            .map_err(|_| ConfigError::new("camera.drop_probability", "must be in [0, 1]"))?;
        // At most latency/period + 1 frames are in flight; one spare for rounding.
        let capacity = (cfg.latency_ms * 1e3 / cfg.period_us()).ceil() as usize + 2;
        Ok(Self {
            cos_fov: cfg.fov_half_angle_deg.to_radians().cos(),
            cfg,
            rng: ChaCha8Rng::seed_from_u64(seed),
            drop,
            start_us: None,
            next_k: 0,
            pending: VecDeque::with_capacity(capacity),
            dropped: 0,
        })
    }

    /// The configuration in use.
    pub fn config(&self) -> &CameraConfig {
        &self.cfg
    }

    /// Frames lost to the configured drop probability so far.
    pub fn dropped(&self) -> u64 {
        self.dropped
    }

    /// Nominal time of capture `k` [us]: computed from k, not accumulated, so it never drifts.
    fn nominal_us(&self, start: i64, k: i64) -> i64 {
        start + (k as f64 * self.cfg.period_us()).round() as i64
    }

    /// True when a capture is due at `now_us`, so the caller can skip computing poses otherwise.
    /// The first tick ever seen starts the schedule.
    pub fn capture_due(&self, now_us: i64) -> bool {
        match self.start_us {
            None => true,
            Some(s) => now_us >= self.nominal_us(s, self.next_k),
        }
    }

    /// Captures if due. `camera_in_world` is the camera pose at `now_us` (camera +z is the line
    /// of sight); `target_in_world` is the target truth at the same instant.
    pub fn handle_tick(
        &mut self,
        now_us: i64,
        camera_in_world: &Isometry3<f64>,
        target_in_world: &Isometry3<f64>,
    ) {
        if !self.capture_due(now_us) {
            return;
        }
        let start = *self.start_us.get_or_insert(now_us);
        // Skip every slot already past (a caller that stalled loses those frames); seq is the
        // latest slot, so the skipped ones show as a gap.
        while self.nominal_us(start, self.next_k) <= now_us {
            self.next_k += 1;
        }
        let seq = self.next_k - 1;

        let rel = camera_in_world.inverse() * target_in_world;
        let p = rel.translation.vector;
        let range = p.norm();
        let in_view = range > 0.0
            && p.z > 0.0
            && p.z / range >= self.cos_fov
            && p.z >= self.cfg.min_range
            && range <= self.cfg.max_range;

        // Draw every random number whether or not the frame is used, so a change of geometry
        // does not reshuffle the noise of later frames.
        let n = |rng: &mut ChaCha8Rng, sigma: f64| {
            if sigma > 0.0 {
                Normal::new(0.0, sigma).map_or(0.0, |d| d.sample(rng))
            } else {
                0.0
            }
        };
        let c = &self.cfg;
        let dp = Vector3::new(
            n(&mut self.rng, c.position_sigma),
            n(&mut self.rng, c.position_sigma),
            n(&mut self.rng, c.position_sigma),
        );
        let dr = Vector3::new(
            n(&mut self.rng, c.orientation_sigma),
            n(&mut self.rng, c.orientation_sigma),
            n(&mut self.rng, c.orientation_sigma),
        );
        let di = [
            n(&mut self.rng, c.image_sigma),
            n(&mut self.rng, c.image_sigma),
        ];
        let lost = self.drop.sample(&mut self.rng);

        let mut m = CameraMeasurement {
            capture_utime: now_us,
            publish_utime: now_us + c.latency_us(),
            seq,
            valid: in_view,
            kind: c.kind,
            position: Vector3::zeros(),
            orientation: UnitQuaternion::identity(),
            image_point: [0.0; 2],
            position_sigma: c.position_sigma,
            orientation_sigma: c.orientation_sigma,
        };
        if in_view {
            match c.kind {
                MeasurementKind::StereoPose => {
                    m.position = p + dp;
                    m.orientation = rel.rotation * UnitQuaternion::from_scaled_axis(dr);
                }
                MeasurementKind::PsdPoint => {
                    m.image_point = [p.x / p.z + di[0], p.y / p.z + di[1]];
                    m.position_sigma = c.image_sigma;
                    m.orientation_sigma = 0.0;
                }
            }
        }
        if lost {
            self.dropped += 1;
            return;
        }
        if self.pending.len() == self.pending.capacity() {
            // Only reachable if the caller never polls; keep the newest.
            self.pending.pop_front();
        }
        self.pending.push_back(m);
    }

    /// Next measurement whose delivery time has come, stamped with `now_us` as publish time.
    pub fn poll_measurement(&mut self, now_us: i64) -> Option<CameraMeasurement> {
        if self.pending.front()?.publish_utime <= now_us {
            let mut m = self.pending.pop_front()?;
            m.publish_utime = now_us;
            Some(m)
        } else {
            None
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Translation3;

    /// Runs the camera at 1 kHz for `ms` with a fixed geometry and returns all deliveries.
    fn run(cam: &mut Camera, ms: i64, target: &Isometry3<f64>) -> Vec<CameraMeasurement> {
        let mut out = Vec::new();
        for step in 0..ms {
            let now = step * 1000;
            cam.handle_tick(now, &Isometry3::identity(), target);
            while let Some(m) = cam.poll_measurement(now) {
                out.push(m);
            }
        }
        out
    }

    fn ahead(z: f64) -> Isometry3<f64> {
        Isometry3::translation(0.0, 0.0, z)
    }

    #[test]
    fn rate_and_latency_match_within_one_step() {
        let mut cam = Camera::new(CameraConfig::default(), 1).unwrap();
        let ms = run(&mut cam, 10_000, &ahead(1.0));
        // 30 Hz over 10 s, minus those still in flight at the end.
        assert!((299..=300).contains(&ms.len()), "{}", ms.len());
        for m in &ms {
            let lat = m.publish_utime - m.capture_utime;
            assert!((33_000..34_000).contains(&lat), "latency {lat} us");
            let nominal = (m.seq as f64 * 1e6 / 30.0).round() as i64;
            assert!((0..1000).contains(&(m.capture_utime - nominal)));
        }
        for w in ms.windows(2) {
            let d = w[1].capture_utime - w[0].capture_utime;
            assert!((33_000..=34_000).contains(&d), "interval {d} us");
            assert_eq!(w[1].seq, w[0].seq + 1);
        }
        // Long-run rate has no drift: 299 intervals span 299/30 s to within one step.
        let span = ms[ms.len() - 1].capture_utime - ms[0].capture_utime;
        let expected = ((ms.len() - 1) as f64 * 1e6 / 30.0) as i64;
        assert!((span - expected).abs() < 1000, "{span} vs {expected}");
    }

    #[test]
    fn configurable_rate_and_latency() {
        let cfg = CameraConfig {
            rate_hz: 100.0,
            latency_ms: 12.5,
            ..CameraConfig::default()
        };
        let mut cam = Camera::new(cfg, 1).unwrap();
        let ms = run(&mut cam, 1000, &ahead(1.0));
        assert_eq!(ms.len(), 99);
        for m in &ms {
            let lat = m.publish_utime - m.capture_utime;
            assert!((12_500..13_500).contains(&lat), "{lat}");
        }
    }

    #[test]
    fn noiseless_pose_is_exact_in_camera_frame() {
        let cam_pose = Isometry3::from_parts(
            Translation3::new(1.0, 2.0, 3.0),
            UnitQuaternion::from_euler_angles(0.1, -0.2, 0.3),
        );
        let rel = Isometry3::from_parts(
            Translation3::new(0.1, -0.05, 0.8),
            UnitQuaternion::from_euler_angles(0.3, 0.2, 0.1),
        );
        let target = cam_pose * rel;
        let mut cam = Camera::new(CameraConfig::default(), 1).unwrap();
        cam.handle_tick(0, &cam_pose, &target);
        let m = cam.poll_measurement(33_000).unwrap();
        assert!(m.valid);
        assert!((m.position - rel.translation.vector).norm() < 1e-12);
        assert!(m.orientation.angle_to(&rel.rotation) < 1e-12);
    }

    #[test]
    fn fov_cone_and_range_mask_measurements() {
        let cfg = CameraConfig {
            fov_half_angle_deg: 20.0,
            min_range: 0.1,
            max_range: 2.0,
            ..CameraConfig::default()
        };
        let case = |x: f64, z: f64| {
            let mut cam = Camera::new(cfg.clone(), 1).unwrap();
            cam.handle_tick(
                0,
                &Isometry3::identity(),
                &Isometry3::translation(x, 0.0, z),
            );
            cam.poll_measurement(40_000).unwrap()
        };
        let t19 = 19f64.to_radians().tan();
        let t21 = 21f64.to_radians().tan();
        assert!(case(t19, 1.0).valid);
        assert!(!case(t21, 1.0).valid);
        let behind = case(0.0, -1.0);
        assert!(!behind.valid);
        assert_eq!(behind.position, Vector3::zeros());
        assert!(!case(0.0, 0.05).valid);
        assert!(!case(0.0, 2.5).valid);
        assert!(case(0.0, 1.9).valid);
    }

    #[test]
    fn noise_has_configured_sigma_and_is_seeded() {
        let cfg = CameraConfig {
            position_sigma: 0.002,
            orientation_sigma: 0.01,
            ..CameraConfig::default()
        };
        let mut a = Camera::new(cfg.clone(), 7).unwrap();
        let mut b = Camera::new(cfg, 7).unwrap();
        let ma = run(&mut a, 60_000, &ahead(1.0));
        let mb = run(&mut b, 60_000, &ahead(1.0));
        assert_eq!(ma, mb);
        let n = ma.len() as f64;
        let var = ma
            .iter()
            .map(|m| (m.position - Vector3::new(0.0, 0.0, 1.0)).norm_squared())
            .sum::<f64>()
            / (3.0 * n);
        // 1799 samples x 3 axes: the sample sigma is within ~3 % (2 standard errors).
        assert!((var.sqrt() / 0.002 - 1.0).abs() < 0.04, "{}", var.sqrt());
        let ang = ma
            .iter()
            .map(|m| m.orientation.angle().powi(2))
            .sum::<f64>()
            / (3.0 * n);
        assert!((ang.sqrt() / 0.01 - 1.0).abs() < 0.04, "{}", ang.sqrt());
    }

    #[test]
    fn frame_drops_leave_seq_gaps() {
        let cfg = CameraConfig {
            drop_probability: 0.25,
            ..CameraConfig::default()
        };
        let mut cam = Camera::new(cfg, 3).unwrap();
        let ms = run(&mut cam, 100_000, &ahead(1.0));
        let captured = ms.len() as u64 + cam.dropped();
        assert!((2999..=3000).contains(&captured), "{captured}");
        let frac = cam.dropped() as f64 / captured as f64;
        assert!((frac - 0.25).abs() < 0.03, "{frac}");
        let gaps = ms.windows(2).filter(|w| w[1].seq > w[0].seq + 1).count();
        assert!(gaps > 100);
    }

    #[test]
    fn psd_reports_projected_image_point() {
        let cfg = CameraConfig {
            kind: MeasurementKind::PsdPoint,
            ..CameraConfig::default()
        };
        let mut cam = Camera::new(cfg, 1).unwrap();
        cam.handle_tick(
            0,
            &Isometry3::identity(),
            &Isometry3::translation(0.1, -0.2, 2.0),
        );
        let m = cam.poll_measurement(33_000).unwrap();
        assert!(m.valid);
        assert_eq!(m.kind, MeasurementKind::PsdPoint);
        assert!((m.image_point[0] - 0.05).abs() < 1e-15);
        assert!((m.image_point[1] + 0.1).abs() < 1e-15);
        assert_eq!(m.position, Vector3::zeros());
    }

    #[test]
    fn stalled_caller_skips_missed_slots() {
        let mut cam = Camera::new(CameraConfig::default(), 1).unwrap();
        let t = ahead(1.0);
        cam.handle_tick(0, &Isometry3::identity(), &t);
        // Next tick only at 200 ms: one capture there, schedule resumes at slot 7 (233.333 ms).
        cam.handle_tick(200_000, &Isometry3::identity(), &t);
        assert!(!cam.capture_due(230_000));
        assert!(!cam.capture_due(233_000));
        assert!(cam.capture_due(233_334));
        let a = cam.poll_measurement(300_000).unwrap();
        let b = cam.poll_measurement(300_000).unwrap();
        assert_eq!((a.seq, b.seq), (0, 6));
        assert_eq!(b.capture_utime, 200_000);
    }

    #[test]
    fn bad_camera_config_names_the_field() {
        let cfg = CameraConfig {
            rate_hz: 0.0,
            ..CameraConfig::default()
        };
        assert_eq!(Camera::new(cfg, 0).unwrap_err().field, "camera.rate_hz");
        let cfg = CameraConfig {
            drop_probability: 2.0,
            ..CameraConfig::default()
        };
        assert_eq!(
            Camera::new(cfg, 0).unwrap_err().field,
            "camera.drop_probability"
        );
    }
}
