//! QUAD V2's configuration file (`config/quad_v2.toml`): servo ids and bus map,
//! joint direction signs, moteus `conf set` lines, poses, limits, gains, loop rate.
//!
//! Owns: parsing and validating that file, with errors that name the file, the key
//! and what is wrong. Must not know: geometry or inertia (the URDF is their single
//! source; this crate only checks that the joints it names exist there and that the
//! poses lie inside the URDF's limits), nor how servos are talked to.

use std::fmt;
use std::path::{Path, PathBuf};

use serde::Deserialize;

/// Joints per leg: shoulder (ab/adduction), upper (hip pitch), lower (knee pitch).
pub const JOINTS_PER_LEG: usize = 3;
/// QUAD V2 has four legs (defined once, with the kinematics).
pub use quad_kin::chassis::LEGS;

/// What went wrong while loading a configuration.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{file}: cannot read: {source}")]
    Io { file: PathBuf, source: std::io::Error },
    #[error("{file}: {message}")]
    Parse { file: PathBuf, message: String },
    #[error("{file}: key `{key}`: {problem}")]
    Invalid { file: PathBuf, key: String, problem: String },
    #[error("{file}: {size} bytes is too large for {what} (at most {limit} bytes)")]
    TooLarge { file: PathBuf, what: &'static str, size: u64, limit: u64 },
    #[error("{file}: not a usable URDF: {message}")]
    Urdf { file: PathBuf, message: String },
    #[error("no robot configuration found; looked at: {looked}")]
    NotFound { looked: String },
}

/// The longest servo watchdog allowed, s.
pub const MAX_WATCHDOG_S: f64 = 0.1;

/// Largest configuration file read, bytes.
pub const MAX_CONFIG_BYTES: u64 = 1 << 20;
/// Largest URDF read, bytes.
pub const MAX_URDF_BYTES: u64 = 16 << 20;

/// Reads a regular text file no larger than `limit` bytes (never more than
/// `limit + 1` bytes are read, whatever the file claims; a FIFO or a device is
/// refused, not waited on).
pub fn read_bounded(file: &Path, what: &'static str, limit: u64) -> Result<String, ConfigError> {
    use std::io::Read as _;
    let io = |source| ConfigError::Io { file: file.to_path_buf(), source };
    let meta = std::fs::metadata(file).map_err(io)?;
    if !meta.is_file() {
        return Err(ConfigError::Io { file: file.to_path_buf(), source: std::io::Error::new(std::io::ErrorKind::InvalidInput, "not a regular file") });
    }
    let mut text = String::new();
    std::fs::File::open(file).map_err(io)?.take(limit + 1).read_to_string(&mut text).map_err(io)?;
    if text.len() as u64 > limit {
        return Err(ConfigError::TooLarge { file: file.to_path_buf(), what, size: meta.len().max(text.len() as u64), limit });
    }
    Ok(text)
}

/// Parses URDF text, naming the file in errors (the parser alone says only
/// "No elements found" of a truncated file).
pub fn parse_urdf(text: &str, file: &Path) -> Result<urdf_rs::Robot, ConfigError> {
    let urdf = |message: String| ConfigError::Urdf { file: file.to_path_buf(), message };
    if !text.trim_start().starts_with('<') {
        return Err(urdf("it does not start with an XML element".into()));
    }
    urdf_rs::read_from_string(text).map_err(|e| {
        let m = e.to_string();
        urdf(if m.contains("No elements found") || m.contains("unexpected end") { format!("{m} (the XML is truncated or has no <robot> element)") } else { m })
    })
}

/// Reads a URDF file, bounded in size, naming the file in errors.
pub fn read_urdf_file(file: &Path) -> Result<urdf_rs::Robot, ConfigError> {
    parse_urdf(&read_bounded(file, "a URDF", MAX_URDF_BYTES)?, file)
}

/// Where the configuration came from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ConfigSource {
    /// `--config PATH`.
    Flag,
    /// The `QUAD_CONFIG` environment variable.
    Env,
    /// `./config/quad_v2.toml` in the working directory.
    WorkingDir,
    /// `/etc/quad/quad_v2.toml`.
    System,
    /// The copy built into the binary (with its URDF): model tools and the simulator only.
    BuiltIn,
}

impl fmt::Display for ConfigSource {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            ConfigSource::Flag => "--config",
            ConfigSource::Env => "QUAD_CONFIG",
            ConfigSource::WorkingDir => "the working directory",
            ConfigSource::System => "the system configuration",
            ConfigSource::BuiltIn => "the copy built into this binary (not for real servos)",
        })
    }
}

/// The configuration and URDF this crate was built with.
const BUILT_IN_CONFIG: &str = include_str!("../../../config/quad_v2.toml");
const BUILT_IN_URDF: &str = include_str!("../../../config/quad_v2.urdf");
/// Where the search looks after `--config` and `QUAD_CONFIG`.
pub const WORKING_DIR_CONFIG: &str = "config/quad_v2.toml";
pub const SYSTEM_CONFIG: &str = "/etc/quad/quad_v2.toml";

/// Finds the configuration, in this order: `flag` (`--config`), the
/// `QUAD_CONFIG` environment variable, `./config/quad_v2.toml`,
/// `/etc/quad/quad_v2.toml`, and — only if `allow_built_in` (tools that cannot
/// move real servos) — the copy built into the binary. A path that is named
/// (flag or variable) must load; the others are tried only if they exist.
pub fn locate(flag: Option<&Path>, allow_built_in: bool) -> Result<(RobotConfig, ConfigSource), ConfigError> {
    if let Some(p) = flag {
        return Ok((RobotConfig::load(p)?, ConfigSource::Flag));
    }
    if let Some(p) = std::env::var_os("QUAD_CONFIG").filter(|v| !v.is_empty()) {
        return Ok((RobotConfig::load(Path::new(&p))?, ConfigSource::Env));
    }
    for (p, source) in [(Path::new(WORKING_DIR_CONFIG), ConfigSource::WorkingDir), (Path::new(SYSTEM_CONFIG), ConfigSource::System)] {
        if p.exists() {
            return Ok((RobotConfig::load(p)?, source));
        }
    }
    let mut looked = format!("--config (not given), QUAD_CONFIG (not set), ./{WORKING_DIR_CONFIG}, {SYSTEM_CONFIG}");
    if allow_built_in {
        let mut cfg = RobotConfig::parse(BUILT_IN_CONFIG, Path::new("<built-in>/quad_v2.toml"))?;
        cfg.built_in_urdf = Some(BUILT_IN_URDF);
        return Ok((cfg, ConfigSource::BuiltIn));
    }
    looked.push_str(" (this command never uses the built-in copy)");
    Err(ConfigError::NotFound { looked })
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawConfig {
    urdf: String,
    control: Control,
    leg: Vec<LegConfig>,
    #[serde(default)]
    other_device: Vec<OtherDevice>,
    servo: ServoConfig,
    homing: Homing,
    limits: Limits,
    stand: Stand,
    walk: Walk,
    safety: Safety,
    poses: Poses,
    teleop: Teleop,
    gamepad: Gamepad,
    #[serde(default)]
    imu: Imu,
}

/// The attitude IMU (the pi3hat's).
#[derive(Debug, Clone, Copy, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Imu {
    /// How the board is mounted in the robot: roll, pitch, yaw, degrees, as the
    /// pi3hat's IMU configuration register takes them (its firmware turns its
    /// output into the robot's axes by them). [0, 0, 0]: the board's axes are the robot's.
    pub mounting_deg: [f64; 3],
}

/// Loop timing and environment.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Control {
    pub loop_rate_hz: f64,
    pub gravity_mps2: f64,
}

/// One leg's servos.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LegConfig {
    /// 1 front right, 2 front left, 3 back right, 4 back left.
    pub number: u8,
    pub name: String,
    /// URDF joint names: shoulder, upper, lower.
    pub joints: [String; JOINTS_PER_LEG],
    /// moteus CAN ids, same order.
    pub servo_ids: [u8; JOINTS_PER_LEG],
    /// CAN bus (pi3hat connector 1..5) the leg's servos are on.
    pub bus: u8,
    /// servo output turns = direction · joint angle / 2π.
    pub direction: [i8; JOINTS_PER_LEG],
}

/// A device on a bus that is not a joint servo.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OtherDevice {
    pub bus: u8,
    pub id: u8,
    #[serde(default)]
    pub note: String,
}

/// One `conf set` line, split and checked.
#[derive(Debug, Clone, PartialEq)]
pub struct ConfSet {
    pub key: String,
    pub value: f64,
}

impl fmt::Display for ConfSet {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.value.is_nan() { write!(f, "conf set {} nan", self.key) } else { write!(f, "conf set {} {}", self.key, self.value) }
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawServo {
    conf_set: Vec<String>,
    max_torque_nm: f64,
    watchdog_timeout_s: f64,
    kp_scale: f64,
    kd_scale: f64,
}

/// Servo parameters.
#[derive(Debug, Clone)]
pub struct ServoConfig {
    /// Written at start-up, in order.
    pub conf_set: Vec<ConfSet>,
    /// Upper bound on any commanded torque, N·m.
    pub max_torque_nm: f64,
    pub watchdog_timeout_s: f64,
    pub kp_scale: f64,
    pub kd_scale: f64,
}

impl<'de> Deserialize<'de> for ServoConfig {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let raw = RawServo::deserialize(d)?;
        let mut conf_set = Vec::with_capacity(raw.conf_set.len());
        for (i, line) in raw.conf_set.iter().enumerate() {
            conf_set.push(parse_conf_line(line).map_err(|e| serde::de::Error::custom(format!("conf_set[{i}] {line:?}: {e}")))?);
        }
        Ok(ServoConfig { conf_set, max_torque_nm: raw.max_torque_nm, watchdog_timeout_s: raw.watchdog_timeout_s, kp_scale: raw.kp_scale, kd_scale: raw.kd_scale })
    }
}

/// Servo keys homing writes: never part of the provisioned `conf_set`.
pub const HOMING_KEYS: [&str; 3] = ["servopos.position_min", "servopos.position_max", "motor_position.output.offset"];

fn parse_conf_line(line: &str) -> Result<ConfSet, String> {
    let mut parts = line.split_whitespace();
    let (Some(key), Some(value), None) = (parts.next(), parts.next(), parts.next()) else {
        return Err("expected `<register.path> <number|nan>`".into());
    };
    if !key.chars().all(|c| c.is_ascii_alphanumeric() || c == '.' || c == '_' || c == '[' || c == ']') || !key.contains('.') {
        return Err(format!("`{key}` is not a moteus configuration path"));
    }
    let value: f64 = if value.eq_ignore_ascii_case("nan") { f64::NAN } else { value.parse().map_err(|_| format!("`{value}` is not a number"))? };
    if value.is_infinite() {
        return Err("value is infinite".into());
    }
    if HOMING_KEYS.contains(&key) {
        return Err(format!("`{key}` is set by homing on every start (from the URDF's bounds and the stops), not by start-up"));
    }
    Ok(ConfSet { key: key.to_string(), value })
}

/// Homing of the lower legs into their hard stops.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Homing {
    pub velocity_turns_per_s: f64,
    pub max_torque_nm: f64,
    pub stop_fault_code: u8,
    /// The limit code must hold this long, the joint at rest, to count as the stop.
    pub stop_confirm_s: f64,
    /// A knee that has not reached its stop by then is a fault.
    pub timeout_s: f64,
    /// All servos stopped this long before homing moves anything.
    pub servos_stopped_s: f64,
}

/// Limits no command exceeds (joint position bounds are the URDF's).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Limits {
    /// Upper bound on joint rates; the URDF's, if smaller, wins.
    pub joint_velocity_rad_s: f64,
    pub joint_accel_rad_s2: f64,
    /// How far a measured joint may pass its URDF bound before it is a fault (and
    /// the margin the simulator allows commands before it counts a violation).
    pub joint_bound_margin_rad: f64,
}

/// Standing and posture (heights: chassis origin above the ground; angles: Z-Y-X
/// Euler angles of world ← chassis).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Stand {
    pub height_m: f64,
    pub height_range_m: [f64; 2],

    pub max_roll_rad: f64,
    pub max_pitch_rad: f64,
    pub max_yaw_rad: f64,
    pub stand_up_s: f64,
    pub sit_down_s: f64,

    pub posture_rate_m_s: f64,
    pub posture_rate_rad_s: f64,
    /// Gain (1/s) and bound (m) of the slow correction of the commanded height.
    pub height_correction_per_s: f64,
    pub height_correction_max_m: f64,
    /// Balance, standing and walking: a moment about the horizontal axes that
    /// the stance feet add, −kp·(attitude error) − kd·(rate error), from the
    /// IMU (N·m/rad, N·m·s/rad); 0 leaves the attitude to the servos' stiffness.
    pub attitude_kp_nm_per_rad: f64,
    pub attitude_kd_nm_s_per_rad: f64,
}

/// Walking: the gaits' timing, the swing, foot placement, the velocity's rate limits.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Walk {
    /// Peak height of a swinging foot above where it lifted off, m.
    pub step_height_m: f64,
    /// Trot: each diagonal pair's swing, and its stance (stance ≥ swing: both pairs never swing at once).
    pub trot_swing_s: f64,
    pub trot_stance_s: f64,
    /// Crawl: one leg swings at a time; a leg's swing, and the body's shift before it.
    pub crawl_swing_s: f64,
    pub crawl_shift_s: f64,
    /// How far inside the support triangle the crawl puts the centre of mass, m.
    pub crawl_margin_m: f64,
    /// Raibert's foot placement: touchdown ahead of the hip by half the stance
    /// time × the commanded velocity, plus this gain (s) × (measured − commanded).
    pub placement_gain_s: f64,
    /// The farthest a foot is placed from its neutral point, m (the legs' reach).
    pub max_step_m: f64,
    /// Commanded velocity's rate limits: linear (m/s²), yaw (rad/s²).
    pub max_accel_mps2: f64,
    pub max_yaw_accel_rad_s2: f64,
    /// A `stop` ends walking when every foot is this close to its neutral point, m.
    pub stop_tolerance_m: f64,
    /// Standing, a step is taken when the smallest rollover coefficient K (paper
    /// Eq. 7, from the measured gravito-inertial wrench) falls below this, m.
    pub step_threshold_k_m: f64,
    /// That step: its swing, and its length before the velocity's share (m);
    /// it grows by the chassis' speed across the weak edge × √(height/g).
    pub recovery_swing_s: f64,
    pub recovery_step_m: f64,
    /// Touchdown sensing: past this fraction of its swing, a foot has landed
    /// once the vertical force the servos feel on it (beyond the plan's) exceeds
    /// `touchdown_force_n` (N).
    pub touchdown_sense_from: f64,
    pub touchdown_force_n: f64,
    /// A foot on its planned footfall is checked this long (s): measured more
    /// than `touchdown_tolerance_m` (m) above it, it stands there; below it, it
    /// goes on down at `probe_speed_mps` (m/s), at most `probe_depth_m` (m)
    /// below the footfall, until it feels the ground.
    pub touchdown_verify_s: f64,
    pub touchdown_tolerance_m: f64,
    pub probe_speed_mps: f64,
    pub probe_depth_m: f64,
}

/// Operator commands from outside the daemon (IPC clients, the gamepad).
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Teleop {
    /// Bounds of a commanded chassis velocity: vx, vy (m/s), yaw rate (rad/s); commands beyond are clamped.
    pub max_velocity: [f64; 3],
    /// A velocity stream (gamepad, `quadd ctl drive`) older than this is stale: walking stops, standing stays.
    pub stream_timeout_s: f64,
}

/// The operator's gamepad (evdev): which device, and how its sticks read.
/// The button mapping is the F710's (quadd's `gamepad` module); full stick is
/// `teleop.max_velocity`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Gamepad {
    /// An event device to use (e.g. `/dev/input/by-id/…-event-joystick`); empty: search by ids or name.
    #[serde(default)]
    pub path: String,
    /// USB vendor and product ids to look for (the F710 in "X" mode: 046d:c21f).
    pub vendor: u16,
    pub product: u16,
    /// Or a device whose name contains this.
    pub name: String,
    /// Fraction of a stick's half-range that reads as zero; beyond it the
    /// reading rises from 0 to 1 (no step at the dead zone's edge).
    pub dead_zone: f64,
    /// Body height rate at full right-stick deflection, m/s.
    pub max_height_rate_m_s: f64,
    /// While no device is open, look again this often, s (evdev has no hotplug).
    pub rescan_s: f64,
}

/// What makes the controller fault, and how it stops.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Safety {
    pub max_tilt_rad: f64,
    pub battery_cells: u32,
    pub min_cell_v: f64,
    /// Low-pass time constant of the battery voltage, s.
    pub battery_filter_s: f64,
    /// Consecutive missed replies that make a servo lost.
    pub missed_replies: u32,
    /// Controlled stop before damping, s.
    pub fault_stop_s: f64,
    /// Longest time without a valid IMU sample while not idle, s.
    pub imu_timeout_s: f64,
    /// Consecutive overrun periods that are a fault.
    pub max_overrun_streak: u32,
    /// A joint further than this from its command for longer than
    /// `tracking_error_s` is stuck or overloaded (rad, s).
    pub max_tracking_error_rad: f64,
    pub tracking_error_s: f64,
    /// Below this (filtered, per cell) the robot stops and sits while it can, before
    /// `min_cell_v`'s fault; stand and walk are refused until it is 0.05 V/cell above.
    /// (A default, so a robot's older configuration file still loads.)
    #[serde(default = "default_sit_cell_v")]
    pub sit_cell_v: f64,
    /// A servo hotter than this (its board, °C) stops and sits the robot before the
    /// firmware's own over-temperature fault (38, at 75 °C); refused until 5 °C cooler.
    #[serde(default = "default_sit_temperature_c")]
    pub sit_temperature_c: f64,
}

fn default_sit_cell_v() -> f64 {
    3.45
}
fn default_sit_temperature_c() -> f64 {
    65.0
}

/// Joint-space poses, per leg `[shoulder, upper, lower]`, in turns (rad / 2π), URDF convention.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Poses {
    pub home: [[f64; JOINTS_PER_LEG]; LEGS],
    pub deploy_velocity_limit_turns_per_s: f64,
}

impl Poses {
    /// All poses with their key names.
    pub fn named(&self) -> [(&'static str, &[[f64; JOINTS_PER_LEG]; LEGS]); 1] {
        [("home", &self.home)]
    }
}

/// A validated configuration.
#[derive(Debug, Clone)]
pub struct RobotConfig {
    /// The file it was read from (for messages).
    pub file: PathBuf,
    /// The URDF, resolved relative to the configuration file.
    pub urdf_path: PathBuf,
    pub control: Control,
    /// Legs 1..4 in order.
    pub legs: [LegConfig; LEGS],
    pub other_devices: Vec<OtherDevice>,
    pub servo: ServoConfig,
    pub homing: Homing,
    pub limits: Limits,
    pub stand: Stand,
    pub walk: Walk,
    pub safety: Safety,
    pub poses: Poses,
    pub teleop: Teleop,
    pub gamepad: Gamepad,
    pub imu: Imu,
    /// The URDF's text when this is the built-in copy.
    pub built_in_urdf: Option<&'static str>,
    /// The configuration's own text, as read (logs store it, so that a log says what ran).
    pub text: String,
}

impl RobotConfig {
    /// Reads the URDF the configuration names (the built-in one for the built-in copy).
    pub fn read_urdf(&self) -> Result<urdf_rs::Robot, ConfigError> {
        match self.built_in_urdf {
            Some(text) => parse_urdf(text, &self.urdf_path),
            None => read_urdf_file(&self.urdf_path),
        }
    }

    /// The URDF's text (the built-in one for the built-in copy), as `read_urdf` parses it.
    pub fn urdf_text(&self) -> Result<String, ConfigError> {
        match self.built_in_urdf {
            Some(text) => Ok(text.to_string()),
            None => read_bounded(&self.urdf_path, "a URDF", MAX_URDF_BYTES),
        }
    }

    /// True for the copy built into the binary: never for real servos.
    pub fn is_built_in(&self) -> bool {
        self.built_in_urdf.is_some()
    }

    /// Reads and validates a configuration file (not yet against the URDF: see
    /// [`RobotConfig::check_against_urdf`]).
    pub fn load(path: impl AsRef<Path>) -> Result<Self, ConfigError> {
        let file = path.as_ref().to_path_buf();
        let text = read_bounded(&file, "a configuration", MAX_CONFIG_BYTES)?;
        Self::parse(&text, &file)
    }

    /// Parses and validates configuration text; `file` names it in errors and anchors the URDF path.
    pub fn parse(text: &str, file: &Path) -> Result<Self, ConfigError> {
        let raw: RawConfig = toml::from_str(text).map_err(|e| ConfigError::Parse { file: file.to_path_buf(), message: e.to_string().trim_end().to_string() })?;
        let invalid = |key: &str, problem: String| ConfigError::Invalid { file: file.to_path_buf(), key: key.to_string(), problem };

        let positive = |key: &str, v: f64| if v.is_finite() && v > 0.0 { Ok(()) } else { Err(invalid(key, format!("must be a positive number, got {v}"))) };
        positive("control.loop_rate_hz", raw.control.loop_rate_hz)?;
        if raw.control.loop_rate_hz > 10_000.0 {
            return Err(invalid("control.loop_rate_hz", format!("{} Hz is beyond what any CAN-FD bus carries", raw.control.loop_rate_hz)));
        }
        positive("control.gravity_mps2", raw.control.gravity_mps2)?;
        if let Some(v) = raw.imu.mounting_deg.iter().find(|v| !(v.is_finite() && v.abs() <= 360.0)) {
            return Err(invalid("imu.mounting_deg", format!("{v} is not an angle in [-360, 360] degrees")));
        }
        positive("servo.max_torque_nm", raw.servo.max_torque_nm)?;
        positive("servo.watchdog_timeout_s", raw.servo.watchdog_timeout_s)?;
        // a daemon that dies (kill -9) must leave the servos damping within this
        if raw.servo.watchdog_timeout_s > MAX_WATCHDOG_S {
            return Err(invalid("servo.watchdog_timeout_s", format!("{} s: at most {MAX_WATCHDOG_S} s, so that servos whose host is gone stop holding within that", raw.servo.watchdog_timeout_s)));
        }
        for (k, v) in [("servo.kp_scale", raw.servo.kp_scale), ("servo.kd_scale", raw.servo.kd_scale)] {
            if !(v.is_finite() && (0.0..=1.0).contains(&v)) {
                return Err(invalid(k, format!("must be in [0, 1] (a scale of the servo's own gains), got {v}")));
            }
        }
        positive("homing.velocity_turns_per_s", raw.homing.velocity_turns_per_s)?;
        for (k, v, max) in [
            ("teleop.max_velocity[0] (vx, m/s)", raw.teleop.max_velocity[0], 3.0),
            ("teleop.max_velocity[1] (vy, m/s)", raw.teleop.max_velocity[1], 3.0),
            ("teleop.max_velocity[2] (yaw rate, rad/s)", raw.teleop.max_velocity[2], 6.0),
        ] {
            if !(v.is_finite() && v > 0.0 && v <= max) {
                return Err(invalid(k, format!("must be in (0, {max}], got {v}")));
            }
        }
        if !(raw.teleop.stream_timeout_s.is_finite() && raw.teleop.stream_timeout_s >= 0.02 && raw.teleop.stream_timeout_s <= 2.0) {
            return Err(invalid("teleop.stream_timeout_s", format!("must be in [0.02, 2] s (a stale stream must stop the robot soon), got {}", raw.teleop.stream_timeout_s)));
        }
        let wk = &raw.walk;
        for (k, v, lo, hi) in [
            ("walk.step_height_m", wk.step_height_m, 0.005, 0.12),
            ("walk.trot_swing_s", wk.trot_swing_s, 0.1, 1.0),
            ("walk.trot_stance_s", wk.trot_stance_s, 0.1, 2.0),
            ("walk.crawl_swing_s", wk.crawl_swing_s, 0.1, 2.0),
            ("walk.crawl_shift_s", wk.crawl_shift_s, 0.05, 2.0),
            ("walk.crawl_margin_m", wk.crawl_margin_m, 0.0, 0.1),
            ("walk.placement_gain_s", wk.placement_gain_s, 0.0, 0.5),
            ("walk.max_step_m", wk.max_step_m, 0.02, 0.3),
            ("walk.max_accel_mps2", wk.max_accel_mps2, 0.5, 5.0),
            ("walk.max_yaw_accel_rad_s2", wk.max_yaw_accel_rad_s2, 1.0, 10.0),
            ("walk.stop_tolerance_m", wk.stop_tolerance_m, 0.002, 0.05),
            ("walk.step_threshold_k_m", wk.step_threshold_k_m, 0.0, 0.1),
            ("walk.recovery_swing_s", wk.recovery_swing_s, 0.1, 1.0),
            ("walk.recovery_step_m", wk.recovery_step_m, 0.0, 0.2),
            ("walk.touchdown_sense_from", wk.touchdown_sense_from, 0.3, 1.0),
            ("walk.touchdown_force_n", wk.touchdown_force_n, 1.0, 200.0),
            // (the load a footfall carries is judged 0.03 s after it lands: a shorter check judges nothing)
            ("walk.touchdown_verify_s", wk.touchdown_verify_s, 0.03, 0.5),
            ("walk.probe_speed_mps", wk.probe_speed_mps, 0.01, 1.0),
            ("walk.probe_depth_m", wk.probe_depth_m, 0.0, 0.15),
            ("walk.touchdown_tolerance_m", wk.touchdown_tolerance_m, 0.001, 0.05),
        ] {
            if !(v.is_finite() && (lo..=hi).contains(&v)) {
                return Err(invalid(k, format!("must be in [{lo}, {hi}], got {v}")));
            }
        }
        if wk.trot_stance_s < wk.trot_swing_s {
            return Err(invalid("walk.trot_stance_s", format!("{} s is shorter than trot_swing_s ({} s): both diagonal pairs would swing at once", wk.trot_stance_s, wk.trot_swing_s)));
        }
        let g = &raw.gamepad;
        if !(g.dead_zone.is_finite() && (0.0..=0.5).contains(&g.dead_zone)) {
            return Err(invalid("gamepad.dead_zone", format!("must be in [0, 0.5] (a fraction of the stick's half-range), got {}", g.dead_zone)));
        }
        if !(g.max_height_rate_m_s.is_finite() && g.max_height_rate_m_s > 0.0 && g.max_height_rate_m_s <= 0.2) {
            return Err(invalid("gamepad.max_height_rate_m_s", format!("must be in (0, 0.2] m/s, got {}", g.max_height_rate_m_s)));
        }
        if !(g.rescan_s.is_finite() && (0.1..=10.0).contains(&g.rescan_s)) {
            return Err(invalid("gamepad.rescan_s", format!("must be in [0.1, 10] s, got {}", g.rescan_s)));
        }
        positive("homing.max_torque_nm", raw.homing.max_torque_nm)?;
        positive("poses.deploy_velocity_limit_turns_per_s", raw.poses.deploy_velocity_limit_turns_per_s)?;
        let (h, l, st, sf) = (&raw.homing, &raw.limits, &raw.stand, &raw.safety);
        for (k, v) in [
            ("homing.stop_confirm_s", h.stop_confirm_s),
            ("homing.timeout_s", h.timeout_s),
            ("homing.servos_stopped_s", h.servos_stopped_s),
            ("limits.joint_velocity_rad_s", l.joint_velocity_rad_s),
            ("limits.joint_accel_rad_s2", l.joint_accel_rad_s2),
            ("limits.joint_bound_margin_rad", l.joint_bound_margin_rad),
            ("stand.height_m", st.height_m),
            ("stand.max_roll_rad", st.max_roll_rad),
            ("stand.max_pitch_rad", st.max_pitch_rad),
            ("stand.max_yaw_rad", st.max_yaw_rad),
            ("stand.stand_up_s", st.stand_up_s),
            ("stand.sit_down_s", st.sit_down_s),
            ("stand.posture_rate_m_s", st.posture_rate_m_s),
            ("stand.posture_rate_rad_s", st.posture_rate_rad_s),
            ("stand.height_correction_per_s", st.height_correction_per_s),
            ("stand.height_correction_max_m", st.height_correction_max_m),
            ("safety.max_tilt_rad", sf.max_tilt_rad),
            ("safety.min_cell_v", sf.min_cell_v),
            ("safety.battery_filter_s", sf.battery_filter_s),
            ("safety.fault_stop_s", sf.fault_stop_s),
            ("safety.imu_timeout_s", sf.imu_timeout_s),
            ("safety.max_tracking_error_rad", sf.max_tracking_error_rad),
            ("safety.tracking_error_s", sf.tracking_error_s),
        ] {
            positive(k, v)?;
        }
        // plausible ranges: a typo of a unit (mm for m, deg for rad) is refused
        let within = |key: &str, v: f64, lo: f64, hi: f64, unit: &str| {
            if (lo..=hi).contains(&v) { Ok(()) } else { Err(invalid(key, format!("{v} {unit} is outside the plausible range [{lo}, {hi}] {unit}"))) }
        };
        within("limits.joint_bound_margin_rad", l.joint_bound_margin_rad, 0.0, 0.2, "rad")?;
        within("stand.height_m", st.height_m, 0.1, 0.45, "m")?;

        within("stand.stand_up_s", st.stand_up_s, 0.5, 30.0, "s")?;
        within("stand.sit_down_s", st.sit_down_s, 0.5, 30.0, "s")?;

        within("stand.max_roll_rad", st.max_roll_rad, 0.0, 0.5, "rad")?;
        within("stand.max_pitch_rad", st.max_pitch_rad, 0.0, 0.5, "rad")?;
        within("stand.max_yaw_rad", st.max_yaw_rad, 0.0, 0.8, "rad")?;
        within("stand.height_correction_max_m", st.height_correction_max_m, 0.0, 0.1, "m")?;
        within("stand.attitude_kp_nm_per_rad", st.attitude_kp_nm_per_rad, 0.0, 1000.0, "N·m/rad")?;
        within("stand.attitude_kd_nm_s_per_rad", st.attitude_kd_nm_s_per_rad, 0.0, 100.0, "N·m·s/rad")?;
        within("safety.max_tilt_rad", sf.max_tilt_rad, 0.05, 1.5, "rad")?;
        within("safety.min_cell_v", sf.min_cell_v, 2.5, 4.2, "V")?;
        within("safety.sit_cell_v", sf.sit_cell_v, 2.5, 4.2, "V")?;
        within("safety.sit_temperature_c", sf.sit_temperature_c, 30.0, 74.0, "°C")?;
        if sf.sit_cell_v <= sf.min_cell_v {
            return Err(invalid("safety.sit_cell_v", format!("{} V must be above safety.min_cell_v ({} V): the sit comes before the fault", sf.sit_cell_v, sf.min_cell_v)));
        }
        within("homing.timeout_s", h.timeout_s, 0.1, 120.0, "s")?;
        let [lo, hi] = st.height_range_m;
        if !(lo.is_finite() && hi.is_finite() && 0.05 < lo && lo < hi && hi < 0.5) {
            return Err(invalid("stand.height_range_m", format!("[{lo}, {hi}] must be increasing heights within (0.05, 0.5) m")));
        }
        if !(lo..=hi).contains(&st.height_m) {
            return Err(invalid("stand.height_m", format!("{} m is outside stand.height_range_m [{lo}, {hi}]", st.height_m)));
        }
        if !(1..=24).contains(&sf.battery_cells) {
            return Err(invalid("safety.battery_cells", format!("{} cells: expected 1..=24", sf.battery_cells)));
        }
        if sf.max_overrun_streak == 0 || sf.max_overrun_streak > 10_000 {
            return Err(invalid("safety.max_overrun_streak", format!("{}: expected 1..=10000", sf.max_overrun_streak)));
        }
        if sf.missed_replies == 0 || sf.missed_replies > 100 {
            return Err(invalid("safety.missed_replies", format!("{}: expected 1..=100", sf.missed_replies)));
        }
        if raw.homing.stop_fault_code != 102 {
            return Err(invalid("homing.stop_fault_code", format!("{}: only moteus' 102 (limiting to the commanded maximum torque) marks a hard stop", raw.homing.stop_fault_code)));
        }
        for (k, v) in [("homing.max_torque_nm", raw.homing.max_torque_nm)] {
            if v > raw.servo.max_torque_nm {
                return Err(invalid(k, format!("{v} N·m exceeds servo.max_torque_nm = {}", raw.servo.max_torque_nm)));
            }
        }

        if raw.leg.len() != LEGS {
            return Err(invalid("leg", format!("expected {LEGS} [[leg]] tables, found {}", raw.leg.len())));
        }
        let mut seen: Vec<(u8, u8, String)> = Vec::new();
        let mut claim = |bus: u8, id: u8, key: String| -> Result<(), ConfigError> {
            if !(1..=127).contains(&id) {
                return Err(invalid(&key, format!("CAN id {id} outside moteus' 1..=127")));
            }
            if !(1..=8).contains(&bus) {
                return Err(invalid(&key, format!("bus {bus} outside 1..=8")));
            }
            if let Some((_, _, other)) = seen.iter().find(|(b, i, _)| *b == bus && *i == id) {
                return Err(invalid(&key, format!("CAN id {id} on bus {bus} is already used by `{other}`")));
            }
            seen.push((bus, id, key));
            Ok(())
        };
        for (i, leg) in raw.leg.iter().enumerate() {
            let key = format!("leg[{i}]");
            if leg.number as usize != i + 1 {
                return Err(invalid(&format!("{key}.number"), format!("legs must be listed in order 1..4; expected {}, got {}", i + 1, leg.number)));
            }
            for (j, &id) in leg.servo_ids.iter().enumerate() {
                claim(leg.bus, id, format!("{key}.servo_ids[{j}]"))?;
            }
            for (j, &d) in leg.direction.iter().enumerate() {
                if d != 1 && d != -1 {
                    return Err(invalid(&format!("{key}.direction[{j}]"), format!("must be 1 or -1, got {d}")));
                }
            }
            for (j, name) in leg.joints.iter().enumerate() {
                if leg.joints[..j].contains(name) {
                    return Err(invalid(&format!("{key}.joints[{j}]"), format!("joint `{name}` listed twice")));
                }
            }
        }
        for (i, dev) in raw.other_device.iter().enumerate() {
            claim(dev.bus, dev.id, format!("other_device[{i}].id"))?;
        }
        for (name, pose) in raw.poses.named() {
            for (l, leg) in pose.iter().enumerate() {
                for (j, v) in leg.iter().enumerate() {
                    if !v.is_finite() || v.abs() > 0.5 {
                        return Err(invalid(&format!("poses.{name}[{l}][{j}]"), format!("{v} turns is not a joint angle within half a turn")));
                    }
                }
            }
        }

        let base = file.parent().unwrap_or(Path::new("."));
        let legs: [LegConfig; LEGS] = raw.leg.try_into().expect("length checked above");
        Ok(RobotConfig {
            file: file.to_path_buf(),
            urdf_path: base.join(&raw.urdf),
            control: raw.control,
            legs,
            other_devices: raw.other_device,
            servo: raw.servo,
            homing: raw.homing,
            limits: raw.limits,
            stand: raw.stand,
            walk: raw.walk,
            safety: raw.safety,
            poses: raw.poses,
            built_in_urdf: None,
            text: text.to_string(),
            teleop: raw.teleop,
            gamepad: raw.gamepad,
            imu: raw.imu,
        })
    }

    /// Checks the parts of this configuration that refer to the URDF: every named
    /// joint exists and is revolute, and every pose lies inside the joint limits.
    pub fn check_against_urdf(&self, urdf: &urdf_rs::Robot) -> Result<(), ConfigError> {
        let invalid = |key: String, problem: String| ConfigError::Invalid { file: self.file.clone(), key, problem };
        for (l, leg) in self.legs.iter().enumerate() {
            for (j, name) in leg.joints.iter().enumerate() {
                let key = format!("leg[{l}].joints[{j}]");
                let Some(joint) = urdf.joints.iter().find(|jt| &jt.name == name) else {
                    return Err(invalid(key, format!("no joint `{name}` in {}", self.urdf_path.display())));
                };
                if !matches!(joint.joint_type, urdf_rs::JointType::Revolute) {
                    return Err(invalid(key, format!("joint `{name}` is {:?}, expected revolute", joint.joint_type)));
                }
                for (pose, angles) in self.poses.named() {
                    let rad = angles[l][j] * std::f64::consts::TAU;
                    const TOL: f64 = 1e-6;
                    if rad < joint.limit.lower - TOL || rad > joint.limit.upper + TOL {
                        return Err(invalid(
                            format!("poses.{pose}[{l}][{j}]"),
                            format!("{} turns = {rad:.4} rad is outside `{name}`'s limits [{:.4}, {:.4}] rad", angles[l][j], joint.limit.lower, joint.limit.upper),
                        ));
                    }
                }
            }
        }
        Ok(())
    }

    /// Every servo's joint limits: position bounds from the URDF; velocity the
    /// smaller of the URDF's and `limits.joint_velocity_rad_s`; acceleration from
    /// `limits`; torque the smaller of the URDF's effort and `servo.max_torque_nm`.
    /// The controller, the bus and the simulator all take their limits from here.
    pub fn joint_limits(&self, urdf: &urdf_rs::Robot) -> Result<[JointBounds; SERVOS], ConfigError> {
        self.check_against_urdf(urdf)?;
        let mut out = [JointBounds::default(); SERVOS];
        for (i, b) in out.iter_mut().enumerate() {
            let (l, j) = (i / JOINTS_PER_LEG, i % JOINTS_PER_LEG);
            let name = &self.legs[l].joints[j];
            let joint = urdf.joints.iter().find(|jt| &jt.name == name).expect("checked against the URDF above");
            let lim = &joint.limit;
            let key = format!("leg[{l}].joints[{j}]");
            if !(lim.lower.is_finite() && lim.upper.is_finite() && lim.lower < lim.upper) {
                return Err(ConfigError::Invalid {
                    file: self.file.clone(),
                    key,
                    problem: format!("joint `{name}` has limits [{}, {}] in the URDF: they must be finite and increasing", lim.lower, lim.upper),
                });
            }
            let urdf_v = if lim.velocity > 0.0 { lim.velocity } else { f64::INFINITY };
            let urdf_t = if lim.effort > 0.0 { lim.effort } else { f64::INFINITY };
            *b = JointBounds {
                lower_rad: lim.lower,
                upper_rad: lim.upper,
                velocity_rad_s: urdf_v.min(self.limits.joint_velocity_rad_s),
                accel_rad_s2: self.limits.joint_accel_rad_s2,
                torque_nm: urdf_t.min(self.servo.max_torque_nm),
                margin_rad: self.limits.joint_bound_margin_rad,
            };
        }
        Ok(out)
    }

    /// The one servo map: every joint's servo, built from `[[leg]]`.
    pub fn servo_map(&self) -> ServoMap {
        ServoMap::from_legs(&self.legs)
    }

    /// The leg (0-based index) and joint (0-based) that a CAN id on a bus drives.
    pub fn joint_of_servo(&self, bus: u8, id: u8) -> Option<(usize, usize)> {
        self.legs.iter().enumerate().find_map(|(l, leg)| (leg.bus == bus).then(|| leg.servo_ids.iter().position(|&s| s == id).map(|j| (l, j))).flatten())
    }
}

/// A leg: 0 front right, 1 front left, 2 back right, 3 back left (the robot's
/// legs 1..4; [`LegId::number`] gives the robot's 1-based number).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Default)]
pub struct LegId(u8);

impl LegId {
    pub const ALL: [LegId; LEGS] = [LegId(0), LegId(1), LegId(2), LegId(3)];
    /// From a 0-based index, if there is such a leg.
    pub const fn new(index: usize) -> Option<Self> {
        if index < LEGS { Some(LegId(index as u8)) } else { None }
    }
    pub const fn index(self) -> usize {
        self.0 as usize
    }
    /// The robot's leg number, 1..4.
    pub const fn number(self) -> u8 {
        self.0 + 1
    }
}

/// A joint of a leg.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Default)]
pub enum JointId {
    /// Ab/adduction about the body x axis.
    #[default]
    Shoulder = 0,
    /// Hip pitch.
    Upper = 1,
    /// Knee pitch (through the tie rod).
    Lower = 2,
}

impl JointId {
    pub const ALL: [JointId; JOINTS_PER_LEG] = [JointId::Shoulder, JointId::Upper, JointId::Lower];
    pub const fn index(self) -> usize {
        self as usize
    }
    pub const fn name(self) -> &'static str {
        match self {
            JointId::Shoulder => "shoulder",
            JointId::Upper => "upper",
            JointId::Lower => "lower",
        }
    }
}

/// One joint's limits, rad, rad/s, rad/s², N·m (see [`RobotConfig::joint_limits`]).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct JointBounds {
    pub lower_rad: f64,
    pub upper_rad: f64,
    pub velocity_rad_s: f64,
    pub accel_rad_s2: f64,
    pub torque_nm: f64,
    /// How far past a position bound a measurement may be before it is a fault.
    pub margin_rad: f64,
}

/// Number of joint servos.
pub const SERVOS: usize = LEGS * JOINTS_PER_LEG;

/// One of the twelve joint servos, as an index into every per-servo array
/// (`[T; SERVOS]`); only a [`ServoMap`] says which CAN id and bus it is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Default)]
pub struct ServoId(u8);

impl ServoId {
    pub const fn of(leg: LegId, joint: JointId) -> Self {
        ServoId(leg.0 * JOINTS_PER_LEG as u8 + joint as u8)
    }
    pub const fn new(index: usize) -> Option<Self> {
        if index < SERVOS { Some(ServoId(index as u8)) } else { None }
    }
    pub const fn index(self) -> usize {
        self.0 as usize
    }
    pub const fn leg(self) -> LegId {
        LegId(self.0 / JOINTS_PER_LEG as u8)
    }
    pub const fn joint(self) -> JointId {
        JointId::ALL[(self.0 % JOINTS_PER_LEG as u8) as usize]
    }
    pub fn all() -> impl Iterator<Item = ServoId> {
        (0..SERVOS as u8).map(ServoId)
    }
}

/// Where one joint's servo is and how its output turns relate to the joint.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ServoEntry {
    pub servo: ServoId,
    pub leg: LegId,
    pub joint: JointId,
    /// CAN bus (1-based, as on the pi3hat) and CAN id.
    pub bus: u8,
    pub can_id: u8,
    /// servo output turns = direction · joint rad / 2π.
    pub direction: i8,
}

/// The robot's one servo map, from the configuration's `[[leg]]` tables; the
/// bus scheduler, the simulator and the controller all take their servos from it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ServoMap {
    entries: [ServoEntry; SERVOS],
}

impl ServoMap {
    fn from_legs(legs: &[LegConfig; LEGS]) -> Self {
        let entries = std::array::from_fn(|i| {
            let servo = ServoId(i as u8);
            let (leg, joint) = (servo.leg(), servo.joint());
            let cfg = &legs[leg.index()];
            ServoEntry { servo, leg, joint, bus: cfg.bus, can_id: cfg.servo_ids[joint.index()], direction: cfg.direction[joint.index()] }
        });
        ServoMap { entries }
    }
    pub fn entries(&self) -> &[ServoEntry; SERVOS] {
        &self.entries
    }
    pub fn get(&self, servo: ServoId) -> &ServoEntry {
        &self.entries[servo.index()]
    }
    /// The servo with this CAN id on this bus.
    pub fn find(&self, bus: u8, can_id: u8) -> Option<&ServoEntry> {
        self.entries.iter().find(|e| e.bus == bus && e.can_id == can_id)
    }
    /// The buses the servos are on, ascending, each once.
    pub fn buses(&self) -> Vec<u8> {
        let mut b: Vec<u8> = self.entries.iter().map(|e| e.bus).collect();
        b.sort_unstable();
        b.dedup();
        b
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shipped() -> (String, PathBuf) {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/quad_v2.toml");
        (std::fs::read_to_string(&path).unwrap(), path)
    }

    #[test]
    fn shipped_config_is_valid_against_the_urdf() {
        let (_, path) = shipped();
        let cfg = RobotConfig::load(&path).unwrap();
        let urdf = urdf_rs::read_file(&cfg.urdf_path).unwrap();
        cfg.check_against_urdf(&urdf).unwrap();
        assert_eq!(cfg.legs[2].servo_ids, [31, 32, 33]);
        assert_eq!(cfg.joint_of_servo(4, 42), Some((3, 1)));
        assert_eq!(cfg.joint_of_servo(1, 21), None);
        assert_eq!(cfg.servo.conf_set[0], ConfSet { key: "servo.pid_position.kp".into(), value: 150.0 });
        assert_eq!(ConfSet { key: "servopos.position_max".into(), value: f64::NAN }.to_string(), "conf set servopos.position_max nan");
        let map = cfg.servo_map();
        let e = map.get(ServoId::of(LegId::new(2).unwrap(), JointId::Upper));
        assert_eq!((e.bus, e.can_id, e.direction, e.leg.number()), (3, 32, -1, 3));
        assert_eq!(map.find(4, 43).unwrap().servo, ServoId::new(11).unwrap());
        assert_eq!(map.buses(), vec![1, 2, 3, 4]);
        for id in ServoId::all() {
            assert_eq!(ServoId::of(id.leg(), id.joint()), id);
        }
    }

    fn err_of(edit: impl Fn(String) -> String) -> String {
        let (text, path) = shipped();
        match RobotConfig::parse(&edit(text), &path) {
            Ok(_) => panic!("edited config was accepted"),
            Err(e) => e.to_string(),
        }
    }

    #[test]
    fn errors_name_file_key_and_problem() {
        let e = err_of(|t| t.replace("servo_ids = [21, 22, 23]", "servo_ids = [21, 22, 21]"));
        assert!(e.contains("quad_v2.toml") && e.contains("leg[1].servo_ids[2]") && e.contains("already used by `leg[1].servo_ids[0]`"), "{e}");
        let e = err_of(|t| t.replace("direction = [1, 1, -1]", "direction = [1, 2, -1]"));
        assert!(e.contains("leg[1].direction[1]") && e.contains("1 or -1"), "{e}");
        let e = err_of(|t| t.replace("loop_rate_hz = 400.0", "loop_rate_hz = -4.0"));
        assert!(e.contains("control.loop_rate_hz") && e.contains("positive"), "{e}");
        let e = err_of(|t| t.replace("\"servo.pid_position.kd 10.0\"", "\"servo.pid_position.kd ten\""));
        assert!(e.contains("conf_set[2]") && e.contains("not a number"), "{e}");
        let e = err_of(|t| t.replace("conf_set = [\n", "conf_set = [\n  \"servopos.position_min -0.3\",\n"));
        assert!(e.contains("conf_set[0]") && e.contains("homing"), "{e}");
        let e = err_of(|t| t.replace("gravity_mps2", "gravity"));
        assert!(e.contains("quad_v2.toml") && e.contains("gravity"), "{e}");
        let e = err_of(|t| t.replace("max_torque_nm = 3.5", "max_torque_nm = 40.0"));
        assert!(e.contains("homing.max_torque_nm") && e.contains("exceeds"), "{e}");
        let e = err_of(|t| t.replace("height_m = 0.25", "height_m = 250"));
        assert!(e.contains("stand.height_m") && e.contains("plausible"), "{e}");
        let e = err_of(|t| t.replace("height_range_m = [0.22, 0.30]", "height_range_m = [0.30, 0.22]"));
        assert!(e.contains("stand.height_range_m"), "{e}");
        let e = err_of(|t| t.replace("min_cell_v = 3.3", "min_cell_v = nan"));
        assert!(e.contains("safety.min_cell_v"), "{e}");
        let e = err_of(|t| t.replace("missed_replies = 3", "missed_replies = 0"));
        assert!(e.contains("safety.missed_replies"), "{e}");
        let e = err_of(|t| t.replace("mounting_deg = [0.0, 0.0, 0.0]", "mounting_deg = [0.0, inf, 0.0]"));
        assert!(e.contains("imu.mounting_deg") && e.contains("inf"), "{e}");
    }

    #[test]
    fn poses_outside_urdf_limits_are_refused() {
        let (text, path) = shipped();
        let cfg = RobotConfig::parse(&text.replace("home = [[0.056, 0.0, 0.099]", "home = [[0.056, 0.0, 0.016]"), &path).unwrap();
        let urdf = urdf_rs::read_file(&cfg.urdf_path).unwrap();
        let e = cfg.check_against_urdf(&urdf).unwrap_err().to_string();
        assert!(e.contains("poses.home[0][2]") && e.contains("leg1_lower_joint"), "{e}");
    }
}
