//! Bridge configuration (TOML): buses, joints, units, limits, timeouts.
//!
//! Parsed with serde (unknown keys are refused, so a typo is an error, not a silent default),
//! then validated as a whole: every error names the field, e.g. `joint[2].node`. The joint
//! order in the file is the joint index of the LCM messages.

use serde::Deserialize;
use thiserror::Error;

/// A configuration the bridge refuses; the message names the field.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ConfigError {
    #[error("TOML: {0}")]
    Toml(String),
    #[error("`{field}`: {why}")]
    Field { field: String, why: String },
    #[error("bus `{bus}`: {why}")]
    BusLoad { bus: String, why: String },
}

fn field(f: impl Into<String>, why: impl Into<String>) -> ConfigError {
    ConfigError::Field {
        field: f.into(),
        why: why.into(),
    }
}

/// CAN FD data phase of a bus.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FdConfig {
    /// Data-phase bit rate, bit/s.
    pub data_bitrate: u32,
    /// Bit-rate switch: the data phase runs at `data_bitrate`.
    #[serde(default = "yes")]
    pub brs: bool,
}

fn yes() -> bool {
    true
}

/// One CAN bus.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BusConfig {
    /// Name the joints refer to.
    pub name: String,
    /// Linux interface, e.g. `can0` or `vcan0`.
    pub interface: String,
    /// Nominal (arbitration) bit rate, bit/s.
    #[serde(default = "default_bitrate")]
    pub bitrate: u32,
    /// CAN FD PDOs when present.
    #[serde(default)]
    pub fd: Option<FdConfig>,
}

fn default_bitrate() -> u32 {
    1_000_000
}

/// Which side of the gear the drive's encoder (0x6064) measures.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum EncoderSide {
    #[default]
    Motor,
    /// Link side: the bridge multiplies by `gear_ratio` to report motor angles.
    Link,
}

/// One joint and the drive that actuates it.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JointConfig {
    pub name: String,
    /// Name of a `[[bus]]`.
    pub bus: String,
    /// CANopen node id, 1..=127, unique per bus.
    pub node: u8,
    /// Rated torque 0x6076 of the drive, Nm (motor side); 0x6071 is per mille of it.
    pub rated_torque_nm: f64,
    /// Encoder counts per revolution of the encoder's shaft.
    pub counts_per_rev: u32,
    /// Motor revolutions per link revolution (used when `encoder_side = "link"`).
    #[serde(default = "one")]
    pub gear_ratio: f64,
    #[serde(default)]
    pub encoder_side: EncoderSide,
    /// +1 or -1: sign between the controller's joint axis and the drive's.
    #[serde(default = "plus_one")]
    pub direction: i8,
    /// Largest |motor torque| sent, Nm; larger commands are clamped and counted. Also written
    /// to the drive's 0x6072 (in per mille of rated torque, rounded): it must round to
    /// 1..=32767 per mille (0 would leave the joint without torque; 0x6071 is an i16). More
    /// than 1000 per mille (a drive's peak torque above its rated one) is allowed.
    pub max_torque_nm: f64,
}

fn one() -> f64 {
    1.0
}
fn plus_one() -> i8 {
    1
}

/// Timeouts. The watchdog ages are measured from the last accepted joint command; the
/// watchdog runs from a session's first command on, the arming timeout before it.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Timeouts {
    /// A command older than this gives zero torque, µs: `cycle_us..=`[`MAX_WATCHDOG_US`].
    pub watchdog_us: u64,
    /// A command older than this quick-stops every drive, µs:
    /// `watchdog_us..=`[`MAX_WATCHDOG_QUICK_STOP_US`].
    pub watchdog_quick_stop_us: u64,
    /// A session whose first command has not come this long after ARM ends: drives disabled,
    /// nothing latched (a refused arm, not a safety stop), ms.
    pub arming_timeout_ms: u32,
    /// Heartbeat producer time written to each drive's 0x1017, ms: [`HEARTBEAT_PRODUCER_MS`].
    pub heartbeat_producer_ms: u16,
    /// A drive whose heartbeat is older than this is lost, ms: at least
    /// [`HEARTBEAT_TIMEOUT_PERIODS`] producer times, at most [`MAX_HEARTBEAT_TIMEOUT_MS`].
    pub heartbeat_timeout_ms: u32,
    /// Boot-up messages must arrive within this long of the NMT reset, ms: [`BOOT_TIMEOUT_MS`].
    pub boot_timeout_ms: u32,
    /// Each SDO answer must arrive within this long, ms: [`SDO_TIMEOUT_MS`].
    pub sdo_timeout_ms: u32,
    /// A drive is lost when this many cycles in a row end without its fresh TPDO (PDO
    /// watchdog; counted once the drive is started and has answered a SYNC). 10 at 1 kHz: a
    /// drive late once or twice does not trip, ten in a row is a dead feedback path.
    pub feedback_loss_cycles: u32,
}

impl Default for Timeouts {
    fn default() -> Self {
        Timeouts {
            watchdog_us: 3_000,
            watchdog_quick_stop_us: 5_000,
            arming_timeout_ms: 500,
            heartbeat_producer_ms: 100,
            heartbeat_timeout_ms: 250,
            boot_timeout_ms: 2_000,
            sdo_timeout_ms: 50,
            feedback_loss_cycles: canopen::master::DEFAULT_FEEDBACK_LOSS_CYCLES,
        }
    }
}

/// The whole bridge configuration.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// SYNC period, µs: [`CYCLE_US`].
    #[serde(default = "default_cycle")]
    pub cycle_us: u32,
    /// Bridge status period, ms: [`STATUS_PERIOD_MS`].
    #[serde(default = "default_status")]
    pub status_period_ms: u32,
    /// Largest accepted worst-case bus load, a fraction (0.8 = 80 %).
    #[serde(default = "default_ceiling")]
    pub busload_ceiling: f64,
    /// Cut-off of the first-order low-pass on the host's velocity estimate, Hz (0 = none).
    #[serde(default = "default_fc")]
    pub velocity_filter_hz: f64,
    #[serde(default)]
    pub timeouts: Timeouts,
    /// Record every CAN frame the bridge sends and receives to this file in `candump -L`
    /// format (the `--candump` option overrides it). Relative paths are relative to the
    /// bridge's working directory.
    #[serde(default)]
    pub candump: Option<std::path::PathBuf>,
    #[serde(rename = "bus")]
    pub buses: Vec<BusConfig>,
    #[serde(rename = "joint")]
    pub joints: Vec<JointConfig>,
}

/// Accepted `timeouts.arming_timeout_ms`: long enough for a controller to see the session in
/// the joint status and answer, short enough that drives do not stand powered without one.
pub const ARMING_TIMEOUT_MS: std::ops::RangeInclusive<u32> = 10..=10_000;

/// Largest `timeouts.feedback_loss_cycles`: 10 s at 1 kHz, far beyond the heartbeat timeout.
pub const MAX_FEEDBACK_LOSS_CYCLES: u32 = 10_000;

/// Accepted `cycle_us`: 10 kHz down to 100 Hz (the shipped 1 kHz is 1000). Whether a layout
/// fits one period is the bus-load check's; slower than 100 Hz is no torque loop any more, and
/// the watchdog (at least one cycle) would hold a torque for longer than 10 ms.
pub const CYCLE_US: std::ops::RangeInclusive<u32> = 100..=10_000;

/// Accepted `status_period_ms`: 100 Hz down to 1 Hz. Each status is a publish in the cycle
/// thread (faster only spends its syscall budget); an operator or bench watching
/// `HIL_BRIDGE_STATUS` must see the latch and the heartbeat ages at least once a second.
pub const STATUS_PERIOD_MS: std::ops::RangeInclusive<u32> = 10..=1_000;

/// Largest `timeouts.watchdog_us`: 100 ms, 100 cycles at 1 kHz. The last torque stays on the
/// drives this long after the controller went silent; the UML guest's 20 ms (bench) is the
/// loosest in use, the shipped value is 3 ms.
pub const MAX_WATCHDOG_US: u64 = 100_000;

/// Largest `timeouts.watchdog_quick_stop_us`: 1 s. Between the watchdog and the quick stop the
/// drives give zero torque but stay enabled (a gravity-loaded axis is held only by its
/// controller); the bench's guest uses 100 ms, the shipped value is 5 ms.
pub const MAX_WATCHDOG_QUICK_STOP_US: u64 = 1_000_000;

/// Accepted `timeouts.heartbeat_producer_ms` (each drive's 0x1017). The heartbeat supervises
/// the node, not the cycle (a silent drive is caught by `feedback_loss_cycles` within cycles),
/// so faster than 100 Hz only adds bus load; slower than 1 Hz lets a dead node go unnoticed
/// for seconds.
pub const HEARTBEAT_PRODUCER_MS: std::ops::RangeInclusive<u16> = 10..=1_000;

/// `timeouts.heartbeat_timeout_ms` must be at least this many producer times (CiA 301
/// practice: the consumer time is a multiple of the producer time, so one heartbeat late by
/// up to a period, by the drive's jitter or behind queued PDOs, is no lost drive; 1 ms over
/// the period trips on the first late frame).
pub const HEARTBEAT_TIMEOUT_PERIODS: u32 = 2;

/// Largest `timeouts.heartbeat_timeout_ms`: 3 s, three of the slowest accepted producer
/// periods.
pub const MAX_HEARTBEAT_TIMEOUT_MS: u32 = 3_000;

/// Accepted `timeouts.boot_timeout_ms`: up to 60 s after the NMT reset (real drives take
/// seconds; this runs at start-up only, before any torque, and the bound catches typos).
pub const BOOT_TIMEOUT_MS: std::ops::RangeInclusive<u32> = 1..=60_000;

/// Accepted `timeouts.sdo_timeout_ms`: up to 5 s for one SDO answer (the usual stacks use
/// 0.1-1 s; a drive that has not answered in 5 s is not going to).
pub const SDO_TIMEOUT_MS: std::ops::RangeInclusive<u32> = 1..=5_000;

/// `must be A..=B UNIT`, for a refused range.
fn range_why<T: std::fmt::Display>(r: &std::ops::RangeInclusive<T>, unit: &str) -> String {
    format!("must be {}..={}{unit}", r.start(), r.end())
}

fn default_cycle() -> u32 {
    1000
}
fn default_status() -> u32 {
    100
}
fn default_ceiling() -> f64 {
    canopen::busload::DEFAULT_CEILING
}
fn default_fc() -> f64 {
    200.0
}

/// `max_torque_nm` in per mille of `rated_torque_nm`, rounded as written to 0x6072 (not yet
/// range-checked: [`Config::validate`] refuses anything outside 1..=32767).
pub fn max_torque_permille(max_torque_nm: f64, rated_torque_nm: f64) -> f64 {
    (max_torque_nm / rated_torque_nm * 1000.0).round()
}

impl Config {
    /// Parses and validates TOML text.
    pub fn from_toml(text: &str) -> Result<Config, ConfigError> {
        let cfg: Config = toml::from_str(text).map_err(|e| ConfigError::Toml(e.to_string()))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Index of the bus called `name`.
    pub fn bus_index(&self, name: &str) -> Option<usize> {
        self.buses.iter().position(|b| b.name == name)
    }

    /// Checks every field; the bus load is checked by [`crate::Bridge::new`].
    pub fn validate(&self) -> Result<(), ConfigError> {
        if !CYCLE_US.contains(&self.cycle_us) {
            return Err(field("cycle_us", range_why(&CYCLE_US, " µs")));
        }
        if !STATUS_PERIOD_MS.contains(&self.status_period_ms) {
            return Err(field(
                "status_period_ms",
                range_why(&STATUS_PERIOD_MS, " ms"),
            ));
        }
        if !(self.busload_ceiling > 0.0 && self.busload_ceiling <= 1.0) {
            return Err(field("busload_ceiling", "must be in (0, 1]"));
        }
        if !(self.velocity_filter_hz.is_finite() && self.velocity_filter_hz >= 0.0) {
            return Err(field("velocity_filter_hz", "must be finite and >= 0"));
        }
        let t = &self.timeouts;
        if !(self.cycle_us as u64..=MAX_WATCHDOG_US).contains(&t.watchdog_us) {
            return Err(field(
                "timeouts.watchdog_us",
                format!("must be cycle_us..={MAX_WATCHDOG_US} µs (one cycle to 100 ms)"),
            ));
        }
        if !(t.watchdog_us..=MAX_WATCHDOG_QUICK_STOP_US).contains(&t.watchdog_quick_stop_us) {
            return Err(field(
                "timeouts.watchdog_quick_stop_us",
                format!("must be timeouts.watchdog_us..={MAX_WATCHDOG_QUICK_STOP_US} µs"),
            ));
        }
        if !ARMING_TIMEOUT_MS.contains(&t.arming_timeout_ms) {
            return Err(field(
                "timeouts.arming_timeout_ms",
                format!(
                    "must be {}..={} ms",
                    ARMING_TIMEOUT_MS.start(),
                    ARMING_TIMEOUT_MS.end()
                ),
            ));
        }
        if !HEARTBEAT_PRODUCER_MS.contains(&t.heartbeat_producer_ms) {
            return Err(field(
                "timeouts.heartbeat_producer_ms",
                range_why(&HEARTBEAT_PRODUCER_MS, " ms"),
            ));
        }
        let hb_min = HEARTBEAT_TIMEOUT_PERIODS * t.heartbeat_producer_ms as u32;
        if !(hb_min..=MAX_HEARTBEAT_TIMEOUT_MS).contains(&t.heartbeat_timeout_ms) {
            return Err(field(
                "timeouts.heartbeat_timeout_ms",
                format!(
                    "must be {HEARTBEAT_TIMEOUT_PERIODS} x timeouts.heartbeat_producer_ms \
                     ({hb_min})..={MAX_HEARTBEAT_TIMEOUT_MS} ms"
                ),
            ));
        }
        if !BOOT_TIMEOUT_MS.contains(&t.boot_timeout_ms) {
            return Err(field(
                "timeouts.boot_timeout_ms",
                range_why(&BOOT_TIMEOUT_MS, " ms"),
            ));
        }
        if !SDO_TIMEOUT_MS.contains(&t.sdo_timeout_ms) {
            return Err(field(
                "timeouts.sdo_timeout_ms",
                range_why(&SDO_TIMEOUT_MS, " ms"),
            ));
        }
        if !(1..=MAX_FEEDBACK_LOSS_CYCLES).contains(&t.feedback_loss_cycles) {
            return Err(field(
                "timeouts.feedback_loss_cycles",
                format!(
                    "must be 1..={MAX_FEEDBACK_LOSS_CYCLES} (the bridge does not run without \
                     a PDO watchdog)"
                ),
            ));
        }
        if self
            .candump
            .as_ref()
            .is_some_and(|p| p.as_os_str().is_empty())
        {
            return Err(field("candump", "must not be empty (leave it out instead)"));
        }
        if self.buses.is_empty() {
            return Err(field("bus", "at least one [[bus]] is needed"));
        }
        for (i, b) in self.buses.iter().enumerate() {
            let f = |n: &str| format!("bus[{i}].{n}");
            if b.name.is_empty() {
                return Err(field(f("name"), "must not be empty"));
            }
            if self.buses[..i].iter().any(|o| o.name == b.name) {
                return Err(field(f("name"), format!("`{}` used twice", b.name)));
            }
            if b.interface.is_empty() || b.interface.len() >= 16 {
                return Err(field(f("interface"), "must be 1..15 characters"));
            }
            if self.buses[..i].iter().any(|o| o.interface == b.interface) {
                return Err(field(
                    f("interface"),
                    format!("`{}` used twice", b.interface),
                ));
            }
            if !(10_000..=1_000_000).contains(&b.bitrate) {
                return Err(field(f("bitrate"), "must be 10 kbit/s ..= 1 Mbit/s"));
            }
            if let Some(fd) = b.fd
                && !(b.bitrate..=12_000_000).contains(&fd.data_bitrate)
            {
                return Err(field(
                    f("fd.data_bitrate"),
                    "must be between the nominal bitrate and 12 Mbit/s",
                ));
            }
        }
        if self.joints.is_empty() {
            return Err(field("joint", "at least one [[joint]] is needed"));
        }
        for (i, j) in self.joints.iter().enumerate() {
            let f = |n: &str| format!("joint[{i}].{n}");
            let pos_finite = |v: f64| v.is_finite() && v > 0.0;
            if self.bus_index(&j.bus).is_none() {
                return Err(field(f("bus"), format!("no [[bus]] named `{}`", j.bus)));
            }
            if !(1..=127).contains(&j.node) {
                return Err(field(f("node"), "must be 1..=127"));
            }
            if self.joints[..i]
                .iter()
                .any(|o| o.bus == j.bus && o.node == j.node)
            {
                return Err(field(
                    f("node"),
                    format!("node {} used twice on bus `{}`", j.node, j.bus),
                ));
            }
            if !pos_finite(j.rated_torque_nm) || j.rated_torque_nm > 4_000_000.0 {
                return Err(field(f("rated_torque_nm"), "must be positive and finite"));
            }
            if (j.rated_torque_nm * 1000.0).round() < 1.0 {
                return Err(field(f("rated_torque_nm"), "must be at least 1 mNm"));
            }
            if j.counts_per_rev == 0 {
                return Err(field(f("counts_per_rev"), "must be positive"));
            }
            if !pos_finite(j.gear_ratio) {
                return Err(field(f("gear_ratio"), "must be positive and finite"));
            }
            if j.direction != 1 && j.direction != -1 {
                return Err(field(f("direction"), "must be 1 or -1"));
            }
            if !pos_finite(j.max_torque_nm) {
                return Err(field(f("max_torque_nm"), "must be positive and finite"));
            }
            // As `Bridge::new` writes it to 0x6072.
            let permille = max_torque_permille(j.max_torque_nm, j.rated_torque_nm);
            if permille < 1.0 {
                return Err(field(
                    f("max_torque_nm"),
                    format!(
                        "rounds to 0 per mille of rated_torque_nm (the joint would never get \
                         torque): must be 1..=32767 per mille, at least {} Nm",
                        j.rated_torque_nm / 1000.0 / 2.0
                    ),
                ));
            }
            if permille > i16::MAX as f64 {
                return Err(field(
                    f("max_torque_nm"),
                    "exceeds 32767 per mille of rated_torque_nm (0x6071 is an i16)",
                ));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) const TWO_BUSES: &str = r#"
        [[bus]]
        name = "a"
        interface = "vcan0"
        [[bus]]
        name = "b"
        interface = "vcan1"
        [[joint]]
        name = "j1"
        bus = "a"
        node = 1
        rated_torque_nm = 2.0
        counts_per_rev = 4096
        max_torque_nm = 4.0
        [[joint]]
        name = "j2"
        bus = "b"
        node = 1
        rated_torque_nm = 2.0
        counts_per_rev = 4096
        max_torque_nm = 4.0
        direction = -1
    "#;

    fn err(text: &str) -> String {
        Config::from_toml(text).unwrap_err().to_string()
    }

    #[test]
    fn defaults_fill_in() {
        let c = Config::from_toml(TWO_BUSES).unwrap();
        assert_eq!(c.cycle_us, 1000);
        assert_eq!(c.timeouts.watchdog_us, 3000);
        assert_eq!(c.busload_ceiling, 0.8);
        assert_eq!(c.buses[0].bitrate, 1_000_000);
        assert_eq!(c.joints[0].gear_ratio, 1.0);
        assert_eq!(c.joints[1].direction, -1);
        assert_eq!(c.bus_index("b"), Some(1));
    }

    #[test]
    fn errors_name_the_field() {
        let cases = [
            (
                "node = 1\n        rated",
                "node = 0\n        rated",
                "joint[0].node",
            ),
            ("direction = -1", "direction = 2", "joint[1].direction"),
            (
                "bus = \"b\"",
                "bus = \"c\"",
                "joint[1].bus`: no [[bus]] named `c`",
            ),
            (
                "interface = \"vcan1\"",
                "interface = \"vcan0\"",
                "bus[1].interface",
            ),
            (
                "max_torque_nm = 4.0\n        [[joint]]",
                "max_torque_nm = nan\n        [[joint]]",
                "joint[0].max_torque_nm",
            ),
            (
                "[[bus]]\n        name = \"a\"",
                "cycle_us = 5\n        [[bus]]\n        name = \"a\"",
                "cycle_us",
            ),
            (
                "counts_per_rev = 4096\n        max_torque_nm = 4.0\n        direction",
                "counts_per_rev = 0\n        max_torque_nm = 4.0\n        direction",
                "joint[1].counts_per_rev",
            ),
        ];
        for (from, to, want) in cases {
            assert!(TWO_BUSES.contains(from), "{from}");
            let e = err(&TWO_BUSES.replacen(from, to, 1));
            assert!(e.contains(want), "{e:?} should name {want}");
        }
        // Same node on two buses is fine, twice on one bus is not.
        let e = err(&TWO_BUSES.replace("bus = \"b\"", "bus = \"a\""));
        assert!(
            e.contains("joint[1].node") && e.contains("used twice"),
            "{e}"
        );
        // Unknown keys and wrong types are TOML errors that name the key.
        let e = err(&TWO_BUSES.replacen("node = 1", "nod = 1", 1));
        assert!(e.contains("nod"), "{e}");
        let e = err(&TWO_BUSES.replacen("node = 1", "node = \"x\"", 1));
        assert!(e.contains("node"), "{e}");
        let e = err("[timeouts]\nwatchdog_us = 100\n");
        assert!(e.contains("bus"), "{e}");
    }

    #[test]
    fn watchdog_ordering_checked() {
        let t =
            format!("[timeouts]\nwatchdog_us = 3000\nwatchdog_quick_stop_us = 2000\n{TWO_BUSES}");
        assert!(err(&t).contains("timeouts.watchdog_quick_stop_us"));
        let t = format!("[timeouts]\nwatchdog_us = 500\n{TWO_BUSES}");
        assert!(err(&t).contains("timeouts.watchdog_us"));
    }

    #[test]
    fn feedback_loss_cycles_defaults_on_and_is_checked() {
        assert_eq!(
            Config::from_toml(TWO_BUSES)
                .unwrap()
                .timeouts
                .feedback_loss_cycles,
            10
        );
        let with = |v: &str| format!("[timeouts]\nfeedback_loss_cycles = {v}\n{TWO_BUSES}");
        let c = Config::from_toml(&with("100")).unwrap();
        assert_eq!(c.timeouts.feedback_loss_cycles, 100);
        for bad in ["0", "10001"] {
            let e = err(&with(bad));
            assert!(
                e.contains("`timeouts.feedback_loss_cycles`: must be 1..=10000"),
                "{e}"
            );
        }
        // Negative or fractional values are TOML type errors that name the key.
        for bad in ["-1", "2.5"] {
            let e = err(&with(bad));
            assert!(e.contains("feedback_loss_cycles"), "{e}");
        }
    }

    #[test]
    fn arming_timeout_defaults_to_500_ms_and_is_checked() {
        let c = Config::from_toml(TWO_BUSES).unwrap();
        assert_eq!(c.timeouts.arming_timeout_ms, 500);
        let with = |v: &str| format!("[timeouts]\narming_timeout_ms = {v}\n{TWO_BUSES}");
        for ok in ["10", "2000", "10000"] {
            let c = Config::from_toml(&with(ok)).unwrap();
            assert_eq!(c.timeouts.arming_timeout_ms, ok.parse::<u32>().unwrap());
        }
        for bad in ["0", "9", "10001"] {
            let e = err(&with(bad));
            assert!(
                e.contains("`timeouts.arming_timeout_ms`: must be 10..=10000 ms"),
                "{e}"
            );
        }
        let e = err(&with("-1"));
        assert!(e.contains("arming_timeout_ms"), "{e}");
    }

    #[test]
    fn candump_key() {
        let c = Config::from_toml(&format!("candump = \"run/can.log\"\n{TWO_BUSES}")).unwrap();
        assert_eq!(
            c.candump.as_deref(),
            Some(std::path::Path::new("run/can.log"))
        );
        assert_eq!(Config::from_toml(TWO_BUSES).unwrap().candump, None);
        assert!(err(&format!("candump = \"\"\n{TWO_BUSES}")).contains("`candump`"));
    }

    /// The field a refused configuration names; panics when it is accepted or not a field
    /// error, or when its message has a run of spaces (a broken string continuation).
    fn field_of(text: &str) -> String {
        match Config::from_toml(text) {
            Err(ConfigError::Field { field, why }) => {
                assert!(!why.contains("  "), "{why:?}");
                field
            }
            other => panic!("expected a field error, got {other:?} for\n{text}"),
        }
    }

    fn timeouts(kv: &str) -> String {
        format!("[timeouts]\n{kv}\n{TWO_BUSES}")
    }

    #[test]
    fn timing_fields_have_upper_bounds_that_name_the_field() {
        let refused = [
            (
                "cycle_us = 10001\n[timeouts]\nwatchdog_us = 20000\nwatchdog_quick_stop_us = 20000"
                    .to_string(),
                "cycle_us",
            ),
            ("status_period_ms = 1001".into(), "status_period_ms"),
            ("status_period_ms = 9".into(), "status_period_ms"),
            (
                "[timeouts]\nwatchdog_us = 100001\nwatchdog_quick_stop_us = 200000".into(),
                "timeouts.watchdog_us",
            ),
            (
                format!(
                    "[timeouts]\nwatchdog_us = {m}\nwatchdog_quick_stop_us = {m}",
                    m = i64::MAX
                ),
                "timeouts.watchdog_us",
            ),
            (
                "[timeouts]\nwatchdog_quick_stop_us = 1000001".into(),
                "timeouts.watchdog_quick_stop_us",
            ),
            (
                "[timeouts]\nheartbeat_producer_ms = 1001\nheartbeat_timeout_ms = 3000".into(),
                "timeouts.heartbeat_producer_ms",
            ),
            (
                "[timeouts]\nheartbeat_producer_ms = 9\nheartbeat_timeout_ms = 100".into(),
                "timeouts.heartbeat_producer_ms",
            ),
            (
                "[timeouts]\nheartbeat_timeout_ms = 3001".into(),
                "timeouts.heartbeat_timeout_ms",
            ),
            (
                "[timeouts]\nboot_timeout_ms = 60001".into(),
                "timeouts.boot_timeout_ms",
            ),
            (
                "[timeouts]\nsdo_timeout_ms = 5001".into(),
                "timeouts.sdo_timeout_ms",
            ),
        ];
        for (kv, want) in &refused {
            assert_eq!(field_of(&format!("{kv}\n{TWO_BUSES}")), *want, "{kv}");
            // The message says the range.
            let e = err(&format!("{kv}\n{TWO_BUSES}"));
            assert!(e.contains("..="), "{e}");
        }
        // The limits themselves are accepted.
        let accepted = [
            "cycle_us = 10000\n[timeouts]\nwatchdog_us = 20000\nwatchdog_quick_stop_us = 20000",
            "cycle_us = 100",
            "status_period_ms = 10",
            "status_period_ms = 1000",
            "[timeouts]\nwatchdog_us = 100000\nwatchdog_quick_stop_us = 1000000",
            "[timeouts]\nheartbeat_producer_ms = 10\nheartbeat_timeout_ms = 20",
            "[timeouts]\nheartbeat_producer_ms = 1000\nheartbeat_timeout_ms = 3000",
            "[timeouts]\nboot_timeout_ms = 60000\nsdo_timeout_ms = 5000",
        ];
        for kv in accepted {
            let text = format!("{kv}\n{TWO_BUSES}");
            if let Err(e) = Config::from_toml(&text) {
                panic!("{kv}: {e}");
            }
        }
    }

    #[test]
    fn watchdog_of_u64_max_is_refused() {
        // TOML integers stop at i64::MAX; a config built in code can say u64::MAX.
        let mut c = Config::from_toml(TWO_BUSES).unwrap();
        c.timeouts.watchdog_us = u64::MAX;
        c.timeouts.watchdog_quick_stop_us = u64::MAX;
        match c.validate() {
            Err(ConfigError::Field { field, .. }) => assert_eq!(field, "timeouts.watchdog_us"),
            other => panic!("{other:?}"),
        }
        c.timeouts.watchdog_us = 3_000;
        match c.validate() {
            Err(ConfigError::Field { field, .. }) => {
                assert_eq!(field, "timeouts.watchdog_quick_stop_us")
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn torque_limit_must_round_to_1_to_32767_per_mille() {
        // joint[0]: rated 2 Nm, so 1 per mille is 2 mNm.
        let j0 = "max_torque_nm = 4.0\n        [[joint]]";
        let with =
            |v: &str| TWO_BUSES.replacen(j0, &format!("max_torque_nm = {v}\n        [[joint]]"), 1);
        // 0.45 and 0.25 per mille round to 0: the drive's 0x6072 would be 0.
        for bad in ["0.0009", "0.0005", "0.0"] {
            assert_eq!(field_of(&with(bad)), "joint[0].max_torque_nm", "{bad}");
        }
        let e = err(&with("0.0009"));
        assert!(e.contains("rounds to 0 per mille"), "{e}");
        // Not finite, negative, or beyond 0x6071's i16 range.
        for bad in ["nan", "inf", "-inf", "-1.0", "65.536", "1e300"] {
            assert_eq!(field_of(&with(bad)), "joint[0].max_torque_nm", "{bad}");
        }
        // 1 per mille, rated, above rated (a drive's peak torque), 32767 per mille.
        for ok in ["0.002", "2.0", "6.0", "65.534"] {
            let c = Config::from_toml(&with(ok)).unwrap_or_else(|e| panic!("{ok}: {e}"));
            assert_eq!(c.joints[0].max_torque_nm, ok.parse::<f64>().unwrap());
        }
    }

    #[test]
    fn heartbeat_timeout_needs_two_producer_periods() {
        for bad in ["101", "150", "199"] {
            let t = timeouts(&format!(
                "heartbeat_producer_ms = 100\nheartbeat_timeout_ms = {bad}"
            ));
            assert_eq!(field_of(&t), "timeouts.heartbeat_timeout_ms", "{bad}");
            assert!(
                err(&t).contains("2 x timeouts.heartbeat_producer_ms"),
                "{bad}"
            );
        }
        for ok in ["200", "250", "3000"] {
            let t = timeouts(&format!(
                "heartbeat_producer_ms = 100\nheartbeat_timeout_ms = {ok}"
            ));
            Config::from_toml(&t).unwrap_or_else(|e| panic!("{ok}: {e}"));
        }
    }

    /// The shipped configs and the ones the hil tests write (tests/src/bench/mod.rs's
    /// `guest_bridge_config`: watchdog 20/100 ms, feedback_loss_cycles 100; tests/tests/
    /// hil_bridge.rs: 20/40 ms) pass the bounds and the bus-load check.
    #[test]
    fn shipped_and_bench_configs_pass() {
        let shipped = include_str!("../bridge.toml");
        let guest = |wd: u64, qs: u64| {
            let mut out = String::new();
            for line in shipped.lines() {
                let key = line.split('=').next().unwrap_or("").trim();
                let over = match key {
                    "watchdog_us" => format!("watchdog_us = {wd}"),
                    "watchdog_quick_stop_us" => format!("watchdog_quick_stop_us = {qs}"),
                    "feedback_loss_cycles" => "feedback_loss_cycles = 100".into(),
                    _ => line.into(),
                };
                out.push_str(&over);
                out.push('\n');
            }
            out
        };
        let hil_bridge_test = "[timeouts]\nwatchdog_us = 20000\nwatchdog_quick_stop_us = 40000\n\
            feedback_loss_cycles = 100\n\
            [[bus]]\nname = \"a\"\ninterface = \"vcan0\"\n\
            [[bus]]\nname = \"b\"\ninterface = \"vcan1\"\n\
            [[joint]]\nname = \"joint1\"\nbus = \"a\"\nnode = 1\nrated_torque_nm = 15.0\n\
            counts_per_rev = 1024000\nmax_torque_nm = 15.0\n\
            [[joint]]\nname = \"joint2\"\nbus = \"b\"\nnode = 2\nrated_torque_nm = 5.0\n\
            counts_per_rev = 1024000\nmax_torque_nm = 5.0\ndirection = -1\n";
        let texts = [
            ("bridge.toml", shipped.to_string()),
            (
                "bridge-planar2dof.toml",
                include_str!("../bridge-planar2dof.toml").into(),
            ),
            ("bench guest", guest(20_000, 100_000)),
            ("hil_bridge test", hil_bridge_test.into()),
        ];
        for (name, text) in texts {
            let c = Config::from_toml(&text).unwrap_or_else(|e| panic!("{name}: {e}"));
            crate::Bridge::new(c, 1).unwrap_or_else(|e| panic!("{name}: {e}"));
        }
        let g = Config::from_toml(&guest(20_000, 100_000)).unwrap();
        assert_eq!(
            (
                g.timeouts.watchdog_us,
                g.timeouts.watchdog_quick_stop_us,
                g.timeouts.feedback_loss_cycles
            ),
            (20_000, 100_000, 100)
        );
    }
}
