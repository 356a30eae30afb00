//! The cycle's fixed-size input and output: plain `Copy` data, so that a log of
//! inputs replays the controller bit for bit.

use std::fmt;

use quad_can::{ServoCommand, ServoState};
use quad_config::{LEGS, SERVOS, ServoId};

/// Monotonic time, ns (the caller's clock; the controller never reads one).
pub type Nanos = u64;

/// One servo's reply as the bus scheduler saw it this cycle.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ServoInput {
    /// A good reply arrived this cycle.
    pub fresh: bool,
    /// The last good state (joint units), if there ever was one.
    pub state: Option<ServoState>,
}

/// One IMU sample (sensor = chassis frame).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuInput {
    pub valid: bool,
    /// World ← chassis attitude, unit quaternion `[w, x, y, z]`.
    pub attitude_wxyz: [f64; 4],
    pub rate_rad_s: [f64; 3],
    /// Specific force, m/s² (+g up at rest).
    pub accel_mps2: [f64; 3],
}

impl Default for ImuInput {
    fn default() -> Self {
        ImuInput { valid: false, attitude_wxyz: [1.0, 0.0, 0.0, 0.0], rate_rad_s: [0.0; 3], accel_mps2: [0.0; 3] }
    }
}

/// A posture: chassis origin height above the ground and Z-Y-X Euler angles of
/// world ← chassis. `None` keeps the current target's value.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PostureRequest {
    pub height_m: Option<f64>,
    pub roll_rad: Option<f64>,
    pub pitch_rad: Option<f64>,
    pub yaw_rad: Option<f64>,
}

/// Gaits (see `gait.rs`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Gait {
    #[default]
    Trot,
    Crawl,
}

/// What an operator asks for.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum Request {
    #[default]
    None,
    /// Home if needed, then stand up.
    Stand,
    /// Home (again, if homed already) and hold the resting pose (`folded`);
    /// the gamepad's SELECT. A `sit` from `folded` or `homing` stops the servos.
    Home,
    /// Sit down, then stop the servos.
    Sit,
    Posture(PostureRequest),
    /// Walk with a gait at `[vx, vy, yaw rate]` (m/s, m/s, rad/s).
    Walk {
        gait: Gait,
        velocity: [f64; 3],
    },
    /// End walking and stand (a no-op when standing).
    Stop,
    /// Emergency stop: damping at once, latched until `Clear`.
    Estop,
    /// Leave `fault` or `estop` for `idle`.
    Clear,
}

impl Request {
    pub fn name(&self) -> &'static str {
        match self {
            Request::None => "none",
            Request::Stand => "stand",
            Request::Home => "home",
            Request::Sit => "sit",
            Request::Posture(_) => "posture",
            Request::Walk { .. } => "walk",
            Request::Stop => "stop",
            Request::Estop => "estop",
            Request::Clear => "clear",
        }
    }
}

/// The latest operator command; a new `seq` is a new command (the controller
/// acts on each sequence number once).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct OperatorCommand {
    pub seq: u32,
    pub request: Request,
}

/// The answer to a diagnostic request of the previous cycles.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DiagAck {
    pub seq: u32,
    pub ok: bool,
}

/// Everything one cycle knows.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct CycleInput {
    /// When this cycle's bus exchange started.
    pub time_ns: Nanos,
    pub servos: [ServoInput; SERVOS],
    pub imu: ImuInput,
    pub command: OperatorCommand,
    pub diag_ack: Option<DiagAck>,
    /// Bus errors in this cycle's exchange, by bus number (index 0 unused).
    pub bus_errors: [u16; 9],
    /// Consecutive cycles that overran their period so far (0 in lockstep).
    pub overrun_streak: u32,
}

/// A `conf` key homing writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ConfKey {
    PositionMin,
    PositionMax,
}

impl ConfKey {
    pub fn path(self) -> &'static str {
        match self {
            ConfKey::PositionMin => "servopos.position_min",
            ConfKey::PositionMax => "servopos.position_max",
        }
    }
}

/// One diagnostic-channel action on one servo (values in servo units).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum DiagAction {
    /// `d cfg-set-output X`: the output now reads X rev.
    SetOutput { position_rev: f64 },
    /// `conf set KEY X`.
    ConfSet { key: ConfKey, value: f64 },
}

/// A diagnostic request the caller runs after this cycle's exchange and
/// acknowledges in a later input (`CycleInput::diag_ack` with the same `seq`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DiagRequest {
    pub seq: u32,
    pub servo: ServoId,
    pub action: DiagAction,
}

impl DiagRequest {
    /// The console line (without the newline).
    pub fn write_line(&self, out: &mut impl fmt::Write) -> fmt::Result {
        match self.action {
            DiagAction::SetOutput { position_rev } => write!(out, "d cfg-set-output {position_rev:.6}"),
            // (moteus' console reads `nan` as no limit)
            DiagAction::ConfSet { key, value } if value.is_nan() => write!(out, "conf set {} nan", key.path()),
            DiagAction::ConfSet { key, value } => write!(out, "conf set {} {value:.6}", key.path()),
        }
    }
}

/// The controller's states.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum State {
    /// Servos stopped; nothing moves until an operator asks.
    #[default]
    Idle,
    Homing,
    /// Homed, lying in the resting pose, held.
    Folded,
    StandingUp,
    Standing,
    SittingDown,
    /// A controlled stop, then damping; the cause is recorded.
    Fault,
    /// Damping, latched until `clear`.
    Estop,
    /// Walking (from standing; a `stop` stands again).
    Walking,
}

impl State {
    pub fn name(self) -> &'static str {
        match self {
            State::Idle => "idle",
            State::Homing => "homing",
            State::Folded => "folded",
            State::StandingUp => "standing_up",
            State::Standing => "standing",
            State::SittingDown => "sitting_down",
            State::Fault => "fault",
            State::Estop => "estop",
            State::Walking => "walking",
        }
    }
    /// In code order (logs store the index): new states go at the end.
    pub const ALL: [State; 9] = [State::Idle, State::Homing, State::Folded, State::StandingUp, State::Standing, State::SittingDown, State::Fault, State::Estop, State::Walking];
}

impl fmt::Display for State {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Steps inside the states.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Step {
    #[default]
    None,
    /// Homing: every servo stopped first.
    StopAll,
    /// Homing: the knees driven slowly into their hard stops.
    Knees,
    /// Homing: outputs re-zeroed (`d cfg-set-output`).
    Rezero,
    /// Homing: servo-side position limits set from the URDF bounds.
    ServoLimits,
    /// Stand-up / sit-down: a joint-space move between poses.
    JointMove,
    /// Stand-up: the chassis rises on its legs; sit-down: it lowers.
    FootMove,
    /// Fault: holding still before damping.
    ControlledStop,
    Damping,
}

impl Step {
    pub fn name(self) -> &'static str {
        match self {
            Step::None => "",
            Step::StopAll => "stop_all",
            Step::Knees => "knees_to_stop",
            Step::Rezero => "rezero",
            Step::ServoLimits => "servo_limits",
            Step::JointMove => "joint_move",
            Step::FootMove => "foot_move",
            Step::ControlledStop => "controlled_stop",
            Step::Damping => "damping",
        }
    }
}

/// Why the controller faulted.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FaultCause {
    /// Missed this many consecutive replies.
    ServoLost {
        servo: ServoId,
        can_id: u8,
        misses: u32,
    },
    /// Fault mode, or a fault code 32–48.
    ServoFault {
        servo: ServoId,
        can_id: u8,
        code: i8,
    },
    /// Back in stopped mode (or timeout mode) while commanded: it rebooted or its watchdog fired.
    ServoReset {
        servo: ServoId,
        can_id: u8,
        mode: u8,
    },
    /// No reply from any servo of a bus for this many cycles.
    BusFailed {
        bus: u8,
        cycles: u32,
    },
    /// The loop overran its period this many times in a row.
    Overruns {
        streak: u32,
    },
    /// No valid IMU sample for this many cycles.
    ImuLost {
        cycles: u32,
    },
    Tilt {
        rad: f64,
        limit: f64,
    },
    /// Filtered battery voltage below the threshold.
    Battery {
        volts: f64,
        limit: f64,
    },
    /// One servo's own supply below the battery threshold while most of the
    /// others read above it: a brown-out or its wiring, not the battery's sag
    /// (which every servo would share): at once, unfiltered.
    ServoSupply {
        servo: ServoId,
        can_id: u8,
        volts: f64,
        limit: f64,
    },
    JointOutOfBounds {
        servo: ServoId,
        can_id: u8,
        rad: f64,
        lower: f64,
        upper: f64,
    },
    NonFinite {
        what: &'static str,
    },
    /// A joint far from its command for too long (stuck, or overloaded).
    Tracking {
        servo: ServoId,
        can_id: u8,
        error_rad: f64,
    },
    /// A knee did not reach its hard stop in time.
    HomingTimeout {
        servo: ServoId,
        can_id: u8,
    },
    /// A diagnostic request was refused or not answered.
    Diagnostic {
        servo: ServoId,
        can_id: u8,
    },
    /// The plan's kinematics failed (a foot target out of reach or beyond a joint limit).
    Kinematics {
        leg: u8,
    },
}

impl FaultCause {
    /// A short name for scripts.
    pub fn kind(&self) -> &'static str {
        match self {
            FaultCause::ServoLost { .. } => "servo_lost",
            FaultCause::ServoFault { .. } => "servo_fault",
            FaultCause::ServoReset { .. } => "servo_reset",
            FaultCause::BusFailed { .. } => "bus_failed",
            FaultCause::Tilt { .. } => "tilt",
            FaultCause::ImuLost { .. } => "imu_lost",
            FaultCause::Overruns { .. } => "overruns",
            FaultCause::Battery { .. } => "battery",
            FaultCause::ServoSupply { .. } => "servo_supply",
            FaultCause::JointOutOfBounds { .. } => "joint_out_of_bounds",
            FaultCause::NonFinite { .. } => "non_finite",
            FaultCause::Tracking { .. } => "joint_tracking",
            FaultCause::HomingTimeout { .. } => "homing_timeout",
            FaultCause::Diagnostic { .. } => "diagnostic",
            FaultCause::Kinematics { .. } => "kinematics",
        }
    }
}

impl fmt::Display for FaultCause {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            FaultCause::ServoLost { can_id, misses, .. } => write!(f, "servo {can_id} missed {misses} consecutive replies"),
            FaultCause::ServoFault { can_id, code, .. } => write!(f, "servo {can_id} reports fault code {code}"),
            FaultCause::ServoReset { can_id, mode, .. } => write!(f, "servo {can_id} is in mode {mode} although commanded (rebooted or its watchdog fired)"),
            FaultCause::BusFailed { bus, cycles } => write!(f, "bus {bus}: no reply from any of its servos for {cycles} cycles"),
            FaultCause::Tilt { rad, limit } => write!(f, "chassis tilted {rad:.3} rad, beyond {limit:.3} rad"),
            FaultCause::ImuLost { cycles } => write!(f, "no valid IMU sample for {cycles} cycles"),
            FaultCause::Overruns { streak } => write!(f, "the loop overran {streak} periods in a row"),
            FaultCause::Battery { volts, limit } => write!(f, "battery at {volts:.2} V (filtered), below {limit:.2} V"),
            FaultCause::ServoSupply { can_id, volts, limit, .. } => write!(f, "servo {can_id}'s supply at {volts:.2} V, below {limit:.2} V while the others' is not (a brown-out or its wiring)"),
            FaultCause::JointOutOfBounds { can_id, rad, lower, upper, .. } => write!(f, "servo {can_id}'s joint at {rad:.4} rad, outside [{lower:.4}, {upper:.4}] rad"),
            FaultCause::NonFinite { what } => write!(f, "{what} is not finite"),
            FaultCause::Tracking { can_id, error_rad, .. } => write!(f, "servo {can_id}'s joint is {error_rad:.3} rad from its command (stuck or overloaded)"),
            FaultCause::HomingTimeout { can_id, .. } => write!(f, "homing: servo {can_id} did not reach its hard stop"),
            FaultCause::Diagnostic { can_id, .. } => write!(f, "servo {can_id}: a diagnostic command was refused or not answered"),
            FaultCause::Kinematics { leg } => write!(f, "leg {leg}: the planned foot target is out of reach or beyond a joint limit"),
        }
    }
}

/// Why a command was refused (nothing of it was executed).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Refusal {
    NotInState { request: &'static str, state: State },
    NotImplemented { request: &'static str },
    OutOfBounds { what: &'static str, value: f64, lower: f64, upper: f64 },
}

impl fmt::Display for Refusal {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            Refusal::NotInState { request, state } => write!(f, "`{request}` is not allowed while {state}"),
            Refusal::NotImplemented { request } => write!(f, "`{request}` is not implemented yet (walking comes with the walking issue)"),
            Refusal::OutOfBounds { what, value, lower, upper } => write!(f, "{what} = {value} is outside [{lower}, {upper}]"),
        }
    }
}

/// The answer to the operator command with sequence number `seq`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum CommandResult {
    Accepted,
    /// Accepted, with its velocity brought inside the smaller of the operator's
    /// and the gait's limits: the velocity walked.
    Clamped {
        velocity: [f64; 3],
    },
    Refused(Refusal),
}

impl CommandResult {
    /// Accepted, clamped or not.
    pub fn accepted(&self) -> bool {
        !matches!(self, CommandResult::Refused(_))
    }
}

/// What the estimator believes (no simulator truth goes into it).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Estimate {
    /// Chassis origin above the ground (the stance soles' plane), m.
    pub height_m: f64,
    /// Chassis velocity, world frame, m/s.
    pub velocity_mps: [f64; 3],
    /// Z-Y-X Euler angles (roll, pitch, yaw) of world ← chassis, rad.
    pub rpy_rad: [f64; 3],
    /// Soles in the chassis frame, m.
    pub feet_m: [[f64; 3]; LEGS],
    /// Soles' velocity relative to the chassis (chassis axes, from J·q̇), m/s.
    pub feet_vel_mps: [[f64; 3]; LEGS],
    pub contacts: [bool; LEGS],
    /// The force on each sole beyond the plan's, felt by the servos (world axes, N).
    pub foot_force_n: [[f64; 3]; LEGS],
    /// Filtered battery voltage (lowest servo), V.
    pub battery_v: f64,
}

/// One cycle's record for telemetry: fixed size, no pointers.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CycleRecord {
    pub cycle: u64,
    pub time_ns: Nanos,
    pub state: State,
    /// The state's current step (e.g. homing's knees, rezero, limits), for logs.
    pub step: Step,
    pub homed: bool,
    pub fault: Option<FaultCause>,
    /// The last operator command acted on, and the answer.
    pub command_seq: u32,
    pub command_result: Option<CommandResult>,
    pub estimate: Estimate,
    /// The target the plan steers the chassis to (NaN where there is none).
    pub target_height_m: f64,
    pub target_rpy_rad: [f64; 3],
    /// Weakest static margin and normalized virtual power K (paper Eq. 7), NaN without a support polygon.
    pub static_margin_m: f64,
    pub margin_k: f64,
    /// Commanded joint angles and feed-forward torques (NaN for servos not in position mode).
    pub q_cmd_rad: [f64; SERVOS],
    pub tau_ff_nm: [f64; SERVOS],
    /// The planned ground force on each foot, world axes, N (NaN outside foot-space moves).
    pub foot_force_n: [[f64; 3]; LEGS],
    /// Last limit code (96–104) each servo reported, and how many cycles reported one.
    pub limit_code: [i8; SERVOS],
    pub limit_code_cycles: u64,
    /// Planned foot lift-offs so far.
    pub lift_offs: u64,
    /// Touchdowns the servos sensed more than `walk.touchdown_tolerance_m`
    /// above (early: a step up) or below (late: a step down) the planned footfall.
    pub touchdowns_early: u64,
    pub touchdowns_late: u64,
    /// Probes that went `walk.probe_depth_m` below the footfall and found no ground.
    pub ground_not_found: u64,
    pub bus_errors: u64,
    /// Sitting to protect the robot (a low battery, a hot servo), and why.
    pub protect: Option<crate::Protect>,
}

/// The cycle's output.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CycleOutput {
    pub commands: [ServoCommand; SERVOS],
    pub diag: Option<DiagRequest>,
    pub record: CycleRecord,
}
