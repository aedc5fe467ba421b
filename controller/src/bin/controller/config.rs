//! The binary's TOML: the library's `ControllerConfig` at the top level plus a `[runtime]`
//! table for what only the process needs (robot model, staleness bound, publish decimation and
//! the camera re-expression the paper-scenario harness found necessary).

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use controller::core::ControllerConfig;
use serde::Deserialize;

/// How the measured target orientation is turned into the orientation the tool must take.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum GraspOrientation {
    /// Hand the wrist IK the measured target rotation as is.
    #[default]
    Identity,
    /// Compose it with r_grasp = (target in world)^-1 * tool0 taken at the first valid
    /// measurement of a session, so the tool keeps the grasp orientation it started with.
    FromFirstMeasurement,
}

/// Which clock a camera frame's `capture_utime` is read in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum CameraTime {
    /// As sent: the camera stamps in the joint status's clock (sim topology: both are the
    /// plant's simulated time; a real cell: both host time).
    #[default]
    Capture,
    /// Arrival minus the frame's own latency (publish - capture): for a camera whose clock
    /// is not the joint status's, as over hil, where the bridge stamps host time and
    /// virtual-drives' camera the simulated time (which falls behind at every missed SYNC).
    /// Off by the transport delay (~0.1 ms in the guest) against a 33 ms latency.
    Arrival,
}

/// `[runtime]` table.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RuntimeConfig {
    /// Robot description directory (URDF + drives.toml), relative to the config file.
    pub robot_dir: PathBuf,
    /// Real-time mode: a joint status older than this commands zero torque [ms].
    #[serde(default = "default_stale_ms")]
    pub stale_status_ms: f64,
    /// Publish HIL_KVS_REFERENCE and HIL_TARGET_ESTIMATE every this many cycles.
    #[serde(default = "one")]
    pub publish_decimation: u32,
    /// HIL_CONTROLLER_STATUS every this many cycles (100 = 10 Hz).
    #[serde(default = "default_status_cycles")]
    pub status_cycles: u32,
    /// Position of the physical sensor in the model's camera frame [m]; added to every
    /// measured position (a hand-eye calibration; the paper-scenario harness used [0, 0, -0.4]).
    #[serde(default)]
    pub sensor_offset_m: [f64; 3],
    #[serde(default)]
    pub grasp_orientation: GraspOrientation,
    /// World height of the plane the beacon moves in [m]: a PSD measures only the direction
    /// to it, and the planar controller cuts that ray with this plane (Fig 9's beacon).
    #[serde(default)]
    pub psd_plane_z_m: Option<f64>,
    #[serde(default)]
    pub camera_time: CameraTime,
}

fn default_stale_ms() -> f64 {
    5.0
}
fn one() -> u32 {
    1
}
fn default_status_cycles() -> u32 {
    100
}

/// Everything the binary reads from its config file.
#[derive(Debug, Clone)]
pub struct BinConfig {
    pub controller: ControllerConfig,
    pub runtime: RuntimeConfig,
    /// `runtime.robot_dir` resolved against the config file's directory.
    pub robot_dir: PathBuf,
}

impl RuntimeConfig {
    fn validate(&self) -> anyhow::Result<()> {
        if !(self.stale_status_ms.is_finite() && self.stale_status_ms > 0.0) {
            bail!(
                "field `runtime.stale_status_ms`: must be finite and > 0, got {}",
                self.stale_status_ms
            );
        }
        if self.publish_decimation == 0 {
            bail!("field `runtime.publish_decimation`: must be >= 1");
        }
        if self.status_cycles == 0 {
            bail!("field `runtime.status_cycles`: must be >= 1");
        }
        if self.sensor_offset_m.iter().any(|v| !v.is_finite()) {
            bail!("field `runtime.sensor_offset_m`: must be finite");
        }
        if self.psd_plane_z_m.is_some_and(|z| !z.is_finite()) {
            bail!("field `runtime.psd_plane_z_m`: must be finite");
        }
        Ok(())
    }
}

/// Parses `text` (read from `path`); every error names the file and the field.
pub fn parse(text: &str, path: &Path) -> anyhow::Result<BinConfig> {
    let src = path.display().to_string();
    let mut table: toml::Table = text.parse().with_context(|| format!("{src}: bad TOML"))?;
    let runtime = table
        .remove("runtime")
        .with_context(|| format!("{src}: missing table `[runtime]` (needs `robot_dir`)"))?;
    let runtime: RuntimeConfig = runtime
        .try_into()
        .map_err(|e| anyhow::anyhow!("{src}: in `[runtime]`: {e}"))?;
    runtime.validate().with_context(|| src.clone())?;
    let controller = ControllerConfig::from_toml(&toml::to_string(&table)?, &src)?;
    controller.validate().with_context(|| src.clone())?;
    let base = path.parent().unwrap_or(Path::new("."));
    let robot_dir = base.join(&runtime.robot_dir);
    Ok(BinConfig {
        controller,
        runtime,
        robot_dir,
    })
}

/// Reads and parses the config file.
pub fn load(path: &Path) -> anyhow::Result<BinConfig> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    parse(&text, path)
}

#[cfg(test)]
mod tests {
    use super::*;

    const BASE: &str = r#"
kvs_law = "jacobian"
[rdc.law]
kind = "robust"
k_rdc = [2000.0, 2000.0, 2000.0, 2000.0, 2000.0, 2000.0]
phi = [20.0, 20.0, 20.0, 20.0, 20.0, 20.0]
lambda = [20.0, 20.0, 20.0, 20.0, 20.0, 20.0]
[runtime]
robot_dir = "robots/m16ib20"
"#;

    #[test]
    fn defaults_and_relative_robot_dir() {
        let c = parse(BASE, Path::new("/etc/cfg/a.toml")).unwrap();
        assert_eq!(c.runtime.stale_status_ms, 5.0);
        assert_eq!(c.runtime.status_cycles, 100);
        assert_eq!(c.runtime.publish_decimation, 1);
        assert_eq!(c.runtime.grasp_orientation, GraspOrientation::Identity);
        assert_eq!(c.robot_dir, Path::new("/etc/cfg/robots/m16ib20"));
    }

    #[test]
    fn errors_name_file_and_field() {
        let cases = [
            ("publish_decimation = 0", "runtime.publish_decimation"),
            ("status_cycles = 0", "runtime.status_cycles"),
            (
                "sensor_offset_m = [0.0, nan, 0.0]",
                "runtime.sensor_offset_m",
            ),
            ("grasp_orientation = \"sideways\"", "grasp_orientation"),
            ("psd_plane_z_m = inf", "runtime.psd_plane_z_m"),
        ];
        for (line, field) in cases {
            let text = format!("{BASE}{line}\n");
            let e = format!("{:#}", parse(&text, Path::new("x/c.toml")).unwrap_err());
            assert!(e.contains(field) && e.contains("x/c.toml"), "{line}: {e}");
        }
        let e = format!(
            "{:#}",
            parse("dt = 0.001\n", Path::new("c.toml")).unwrap_err()
        );
        assert!(e.contains("[runtime]"), "{e}");
        let text = BASE.replace("kvs_law = \"jacobian\"", "dt = -1.0");
        let e = format!("{:#}", parse(&text, Path::new("c.toml")).unwrap_err());
        assert!(e.contains("`dt`"), "{e}");
    }
}
