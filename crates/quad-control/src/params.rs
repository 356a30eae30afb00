//! Everything the controller needs from the configuration and the URDF,
//! validated once, in SI units (the configuration's turns become radians here).

use std::f64::consts::TAU;

use quad_config::{JOINTS_PER_LEG, JointBounds, LEGS, RobotConfig, SERVOS, Safety, ServoMap, Stand};
use quad_kin::RobotModel;

/// Why the parameters could not be built.
#[derive(Debug, thiserror::Error)]
pub enum ParamsError {
    #[error(transparent)]
    Config(#[from] quad_config::ConfigError),
    #[error(transparent)]
    Model(#[from] quad_kin::ModelError),
    #[error("{file}: {what}")]
    Inconsistent { file: String, what: String },
}

/// Joint angles of all legs, rad (URDF convention).
pub type LegAngles = [[f64; JOINTS_PER_LEG]; LEGS];

/// Servo parameters sent with every command.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ServoParams {
    pub max_torque_nm: f64,
    pub watchdog_timeout_s: f64,
    pub kp_scale: f64,
    pub kd_scale: f64,
}

/// Homing, in joint units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HomingParams {
    /// Knee joint rate towards its stop, rad/s (signed per leg).
    pub knee_velocity_rad_s: [f64; LEGS],
    /// The knee's hard stop: the URDF bound next to the resting pose, rad.
    pub knee_stop_rad: [f64; LEGS],
    pub max_torque_nm: f64,
    pub stop_code: i8,
    pub stop_confirm_s: f64,
    pub timeout_s: f64,
    pub servos_stopped_s: f64,
}

/// The controller's parameters.
#[derive(Debug, Clone)]
pub struct ControlParams {
    pub map: ServoMap,
    pub bounds: [JointBounds; SERVOS],
    /// The loop's nominal period, s (the first cycle's dt).
    pub period_s: f64,
    pub gravity_mps2: f64,
    pub servo: ServoParams,
    pub homing: HomingParams,
    /// Poses, rad.
    pub home: LegAngles,
    /// Joint-space moves' rate bound, rad/s.
    pub deploy_velocity_rad_s: f64,
    pub stand: Stand,
    pub walk: quad_config::Walk,
    /// Commanded velocities beyond are refused: vx, vy (m/s), yaw rate (rad/s).
    pub max_velocity: [f64; 3],
    pub safety: Safety,
    /// Chassis origin above the ground when it rests on its belly (half the URDF's box), m.
    pub belly_height_m: f64,
    /// Whether an attitude source exists (false on a transport without the
    /// pi3hat's IMU): then the attitude is taken as level and tilt is not checked.
    pub imu_available: bool,
}

fn rad(p: &[[f64; JOINTS_PER_LEG]; LEGS]) -> LegAngles {
    p.map(|l| l.map(|t| t * TAU))
}

impl ControlParams {
    /// The servo-side position limits homing sets (`servopos.position_min/max`, output
    /// revolutions): the URDF's bounds widened by the measurement margin, through the
    /// servo's direction. A knee resting in its stop may read a count past the bound,
    /// and starting control outside these limits is the firmware's fault 39.
    pub fn servo_limits_rev(&self, servo: quad_config::ServoId) -> (f64, f64) {
        let e = self.map.get(servo);
        let b = &self.bounds[servo.index()];
        let turns = |rad: f64| e.direction as f64 * rad / std::f64::consts::TAU;
        let (a, c) = (turns(b.lower_rad - b.margin_rad), turns(b.upper_rad + b.margin_rad));
        (a.min(c), a.max(c))
    }

    /// Builds the parameters and the robot model from a configuration and its URDF.
    pub fn new(cfg: &RobotConfig, urdf: &urdf_rs::Robot) -> Result<(ControlParams, RobotModel), ParamsError> {
        let bounds = cfg.joint_limits(urdf)?;
        let file = cfg.urdf_path.display().to_string();
        let names: [[&str; 3]; 4] = std::array::from_fn(|l| std::array::from_fn(|j| cfg.legs[l].joints[j].as_str()));
        let model = RobotModel::from_urdf(urdf, &file, "chassis", names)?;
        let home = rad(&cfg.poses.home);
        let mut knee_stop_rad = [0.0; LEGS];
        let mut knee_velocity_rad_s = [0.0; LEGS];
        for l in 0..LEGS {
            let b = &bounds[l * JOINTS_PER_LEG + 2];
            let h = home[l][2];
            // the hard stop the knee rests against: the bound next to the resting pose
            let (stop, dir) = if (h - b.lower_rad).abs() <= (h - b.upper_rad).abs() { (b.lower_rad, -1.0) } else { (b.upper_rad, 1.0) };
            if (h - stop).abs() > 0.05 {
                return Err(ParamsError::Inconsistent {
                    file: cfg.file.display().to_string(),
                    what: format!("poses.home[{l}][2] = {h:.4} rad is not at the knee's hard stop ({stop:.4} rad): homing needs the resting pose against the stop"),
                });
            }
            knee_stop_rad[l] = stop;
            knee_velocity_rad_s[l] = dir * cfg.homing.velocity_turns_per_s * TAU;
        }
        let belly_height_m = model
            .chassis_box
            .as_ref()
            .map(|(size, at)| size[2] / 2.0 - at.trans.z)
            .ok_or_else(|| ParamsError::Inconsistent { file: file.clone(), what: "the chassis link has no collision box: the resting height is unknown".into() })?;
        let params = ControlParams {
            map: cfg.servo_map(),
            bounds,
            period_s: 1.0 / cfg.control.loop_rate_hz,
            gravity_mps2: cfg.control.gravity_mps2,
            servo: ServoParams { max_torque_nm: cfg.servo.max_torque_nm, watchdog_timeout_s: cfg.servo.watchdog_timeout_s, kp_scale: cfg.servo.kp_scale, kd_scale: cfg.servo.kd_scale },
            homing: HomingParams {
                knee_velocity_rad_s,
                knee_stop_rad,
                max_torque_nm: cfg.homing.max_torque_nm,
                stop_code: cfg.homing.stop_fault_code as i8,
                stop_confirm_s: cfg.homing.stop_confirm_s,
                timeout_s: cfg.homing.timeout_s,
                servos_stopped_s: cfg.homing.servos_stopped_s,
            },
            home,
            deploy_velocity_rad_s: cfg.poses.deploy_velocity_limit_turns_per_s * TAU,
            stand: cfg.stand.clone(),
            walk: cfg.walk,
            max_velocity: cfg.teleop.max_velocity,
            safety: cfg.safety.clone(),
            belly_height_m,
            imu_available: true,
        };
        Ok((params, model))
    }
}
