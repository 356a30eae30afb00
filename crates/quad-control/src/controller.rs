//! The cycle function and the state machine.
//!
//! States: idle → homing → folded → standing_up → standing (⇄ walking) → sitting_down →
//! idle; any fault → fault (a controlled stop, then damping); estop latches
//! until `clear`. One function decides every transition an operator asks for
//! ([`Controller::handle`]); a request not allowed in the current state is
//! refused with a reason and nothing of it is done.
//!
//! Homing: all servos stopped first, their servo-side position limits cleared
//! (`servopos.position_min/max` nan: the firmware holds a setpoint at them, so
//! a previous homing's bounds would stop a knee short of its stop); then the knees are driven slowly at low
//! torque into their folded hard stops (moteus reports limit code 102 when it
//! limits to the commanded maximum torque); the other joints stay stopped in
//! the resting pose the robot powers up in (the ground presses the shoulders
//! into their stops). Then every output is re-zeroed with `d cfg-set-output`
//! (knees to their stop's angle, the others to the resting pose), and the
//! servo-side position limits (`servopos.position_min/max`) are set from the
//! URDF's bounds as a backstop. Each of those is one diagnostic request in the
//! cycle's output slot, acknowledged in a later cycle's input, so a replay
//! reproduces homing too.
//!
//! Stand-up: the robot rests on its belly with its folded legs splayed out, the
//! feet on the ground beside the body; it rises in foot space with the feet
//! fixed where they rest (no foot slides, no knee goes near the ground),
//! through quad-dyn's body math — IK (Eq. 1–2), inverse Jacobian (Eq. 3–4),
//! feed-forward torques (Eq. 5–6) for the weight shared among the feet.
//! Sit-down is the reverse, ending with a short joint-space move into the
//! resting pose. Standing holds the operator's posture, rate-limited, with a
//! slow correction of the commanded height from the estimated one.

use nalgebra::{Rotation3, Vector3};
use quad_can::{HomeState, Mode, PositionTarget, ServoCommand};
use quad_config::{JOINTS_PER_LEG, JointId, LEGS, SERVOS, ServoId};
use quad_dyn::{BaseMotion, BodyError, BodyInput, BodyMath, ExternalForce, ForceSharing, InverseDynamics, TimeScaling};
use quad_kin::chassis::{ChassisState, FootWorld};
use quad_kin::spatial::stack;
use quad_kin::{KinError, RobotModel, Se3, Twist};

use crate::estimate::Estimator;
use crate::gait::{FootSense, Planner, swing_point};
use crate::io::*;
use crate::params::{ControlParams, LegAngles};

/// An acknowledgement later than this is a failed diagnostic request.
const DIAG_TIMEOUT_NS: Nanos = 1_000_000_000;
/// The sit-down's final settling into the resting pose, s.
const SIT_SETTLE_S: f64 = 0.4;
/// Friction coefficient the force sharing assumes (a cautious floor's).
const FRICTION_FOR_SHARING: f64 = 0.6;
/// The sit-down's foot-space part ends this far above the resting height, m.
const SIT_JOINT_FINISH_M: f64 = 0.01;
/// A crawl whose measured velocity is this far off the plan's has been pushed, m/s: it trots ...
const CRAWL_PUSHED_MPS: f64 = 0.2;
/// ... until it has been within this of the plan for this long, m/s and s, then crawls again.
const CRAWL_RECOVERED_MPS: f64 = 0.05;
const CRAWL_RECOVERED_S: f64 = 1.0;
/// Walking postures leave every leg this much room around its neutral point
/// (heading frame x and y), m (a trot's footfalls land within half its stance
/// × the speed of it; more room refuses a crawl on a 5° slope), ...
const WALK_ROOM_TROT_M: [f64; 2] = [0.06, 0.06];
const WALK_ROOM_CRAWL_M: [f64; 2] = [0.06, 0.06];
/// ... and a crawl's posture turns the chassis at most this far from its
/// heading, rad: its body shifts and long steps are planned in the heading
/// frame, and a chassis turned 0.16 rad at 0.284 m put a hind foot out of reach
/// crawling sideways.
const CRAWL_MAX_POSTURE_YAW_RAD: f64 = 0.1;
/// ... with every joint this far inside its bounds, rad.
const WALK_BOUND_MARGIN_RAD: f64 = 0.02;
/// The sit-down's foot-space path keeps every joint this far inside its bounds, rad.
const SIT_BOUND_MARGIN_RAD: f64 = 0.01;
/// Where the feet stand too close for the lowest sit height, the reachable one is found to this, m.
const SIT_HEIGHT_TOLERANCE_M: f64 = 0.001;
/// Points checked along the sit-down's foot-space path.
const SIT_PATH_SAMPLES: usize = 16;
/// Plans start this far inside a joint's bounds when the robot rests against them, rad.
const BOUND_INSET_RAD: f64 = 2e-3;
/// Limit codes moteus reports while limiting (not faults): 96–104.
const LIMIT_CODES: std::ops::RangeInclusive<i8> = 96..=104;
/// Fault codes: 32–48.
const FAULT_CODES: std::ops::RangeInclusive<i8> = 32..=48;
/// A servo's supply this far below the others' median (moteus reports it in
/// 0.5 V steps; its own current drops a few tenths across its cable) ...
const SUPPLY_BELOW_OTHERS_V: f64 = 4.0;
/// ... and below the battery threshold for this many cycles in a row is its own brown-out.
const SUPPLY_LOW_CYCLES: u8 = 4;
/// Consecutive commanded cycles before a stopped reply means the servo reset
/// (a command takes effect after its own cycle's reply).
const ACTIVE_AFTER_CYCLES: u32 = 3;
/// Walking, the body rises and falls with the ground the feet found with this time constant, s.
const TERRAIN_FOLLOW_S: f64 = 0.3;
/// Walking, the plan's heading is steered back to the heading the IMU measured
/// when the walk began (feet that slip turn the whole plan with them): at this
/// rate per radian of error, 1/s, at most `HEADING_HOLD_MAX_RAD_S`.
const HEADING_HOLD_PER_S: f64 = 0.5;
const HEADING_HOLD_MAX_RAD_S: f64 = 0.1;

/// Why the robot is kept sitting (see `protect_rule`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Protect {
    /// The filtered battery voltage, and the sit threshold.
    Battery { volts: f64, limit_v: f64 },
    /// The hottest servo, its board temperature, and the sit threshold.
    Hot { servo: ServoId, can_id: u8, celsius: f64, limit_c: f64 },
}

/// Recovery: this far above `sit_cell_v` (per cell) ...
const PROTECT_CELL_V_HYSTERESIS: f64 = 0.05;
/// ... and this far below `sit_temperature_c`.
const PROTECT_TEMPERATURE_HYSTERESIS_C: f64 = 5.0;

/// What one servo is told, before the limit stage.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Cmd {
    /// Only ask for the state: the servo stays in whatever mode it is in.
    Query,
    Stop,
    /// Position, rate, feed-forward torque, maximum torque.
    Hold {
        q: f64,
        qd: f64,
        tau: f64,
        max_torque: f64,
    },
    /// Velocity only (position NaN), at a low maximum torque: homing.
    Velocity {
        qd: f64,
        max_torque: f64,
    },
    /// No stiffness, damping only.
    Damp,
}

/// A chassis pose in the ground frame: position of its origin and Z-Y-X Euler angles.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
struct Pose {
    xyz: [f64; 3],
    rpy: [f64; 3],
}

/// A standing robot's step across its weakest support edge (paper: the
/// stability-driven step).
#[derive(Debug, Clone, Copy, PartialEq)]
struct RecoveryStep {
    leg: usize,
    from: Vector3<f64>,
    to: Vector3<f64>,
    elapsed: f64,
    duration: f64,
}

/// What a walk's stop ends in: standing, or (a `sit` while walking) the sit-down.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum AfterWalk {
    Stand,
    Sit,
}

/// The inner state of the current state.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    None,
    StopAll {
        since: Nanos,
    },
    /// `hold`: where the shoulders and uppers were when the knees started (they
    /// hold there against the knees' reaction).
    Knees {
        since: Nanos,
        at_stop_since: [Option<Nanos>; LEGS],
        hold: LegAngles,
    },
    Rezero {
        next: usize,
        hold: LegAngles,
    },
    /// `clear`: before the knees move, the servo-side limits set to NaN (none), or the
    /// firmware would hold a knee's setpoint at the last homing's bound short of its
    /// stop; otherwise, after the re-zero, set from the URDF's bounds.
    ServoLimits {
        next: usize,
        hold: LegAngles,
        clear: bool,
    },
    Hold {
        q: LegAngles,
    },
    /// Standing at the operator's posture.
    Stand,
    /// Walking: the gait planner owns the feet and the chassis' horizontal motion.
    Walk,
    /// A quintic joint-space move (`stage` of the stand-up or sit-down).
    JointMove {
        t0: Nanos,
        duration: f64,
        from: LegAngles,
        to: LegAngles,
        stage: u8,
    },
    /// A quintic foot-space move: the chassis from pose to pose, the feet on
    /// the footprint.
    FootMove {
        t0: Nanos,
        duration: f64,
        from: Pose,
        to: Pose,
        stage: u8,
    },
    ControlledStop {
        since: Nanos,
    },
    Damping,
}

impl Phase {
    fn step(&self) -> Step {
        match self {
            Phase::None | Phase::Hold { .. } | Phase::Stand | Phase::Walk => Step::None,
            Phase::StopAll { .. } => Step::StopAll,
            Phase::Knees { .. } => Step::Knees,
            Phase::Rezero { .. } => Step::Rezero,
            Phase::ServoLimits { .. } => Step::ServoLimits,
            Phase::JointMove { .. } => Step::JointMove,
            Phase::FootMove { .. } => Step::FootMove,
            Phase::ControlledStop { .. } => Step::ControlledStop,
            Phase::Damping => Step::Damping,
        }
    }
}

/// The controller: all of its state.
#[derive(Debug, Clone)]
pub struct Controller {
    p: ControlParams,
    body: BodyMath,
    id: [InverseDynamics; LEGS],
    est: Estimator,
    state: State,
    phase: Phase,
    homed: bool,
    /// Stand up once homing is done.
    stand_after_homing: bool,
    /// Stand up again once the sit-down has reached the rest (a `stand` during its last settling).
    stand_after_sit: bool,
    /// What a walk's stop ends in.
    after_walk: AfterWalk,
    cycle: u64,
    last_time: Option<Nanos>,
    last_seq: u32,
    last_result: Option<CommandResult>,
    /// The velocity a walk request was brought within its limits to, while it is handled.
    clamped: Option<[f64; 3]>,
    fault: Option<FaultCause>,
    // safety
    misses: [u32; SERVOS],
    /// Since when each joint is too far from its command.
    tracking_since: [Option<Nanos>; SERVOS],
    /// Servos under command when the fault or e-stop came.
    active_at_stop: [bool; SERVOS],
    /// The attitude the stand-up rose from (the ground's, in the ground frame).
    rest_rpy: [f64; 3],
    /// Cycles in a row without a valid IMU sample.
    imu_missing: u32,
    /// Servos seen in fault since the last `clear`: kept stopped.
    faulted: [bool; SERVOS],
    commanded_cycles: [u32; SERVOS],
    /// Sitting down to protect the robot (a low battery, a hot servo) while it
    /// still can, and refusing to stand or walk until it has recovered.
    protect: Option<Protect>,
    /// Each servo's last reported board temperature, °C (NaN: none yet).
    temperatures_c: [f64; SERVOS],
    /// Each servo's home state as it last reported it (none: not read).
    home_states: [Option<HomeState>; SERVOS],
    /// Anything but a query sent since start.
    has_commanded: bool,
    seen_active: [bool; SERVOS],
    /// Cycles in a row each servo's own supply read as a brown-out.
    supply_low_cycles: [u8; SERVOS],
    // plan
    posture_goal: Pose,
    posture: Pose,
    height_correction_m: f64,
    /// Feet on the ground, ground frame (the frame the stand-up's rise started in).
    footprint: [Vector3<f64>; LEGS],
    q_cmd: [f64; SERVOS],
    tau_cmd: [f64; SERVOS],
    static_margin: f64,
    margin_k: f64,
    /// This cycle's planned ground force on each foot (world axes, N; NaN outside foot-space moves).
    foot_force: [[f64; 3]; LEGS],
    /// Last cycle's: what the servos now answer to.
    last_foot_force: [[f64; 3]; LEGS],
    /// The robot's centre of mass in the chassis frame (from the last body math).
    com: Vector3<f64>,
    // diagnostic channel
    diag_seq: u32,
    diag_waiting: Option<(u32, Nanos)>,
    // walking
    gait: Option<Planner>,
    /// Standing: a step out across a weak support edge, in the air.
    recovery: Option<RecoveryStep>,
    /// Which feet bear weight, as planned (the estimate's stance legs).
    contacts: [bool; LEGS],
    /// Swings begun, over the run.
    lift_offs: u64,
    /// Touchdowns sensed above / below the planned footfall, over the run.
    touchdowns_early: u64,
    touchdowns_late: u64,
    ground_not_found: u64,
    /// Walking: how much higher than the standing ground the feet stand (low-passed), m.
    terrain_z_m: f64,
    /// Walking: the chassis origin's height as last commanded (ground frame), m.
    walk_chassis_z_m: f64,
    /// Walking: a pushed crawl trotting until it recovers; how long it has been calm, s.
    push_trot_s: Option<f64>,
    /// Walking: the chassis' planned velocity last cycle (heading frame, the crawl's shift included), m/s.
    walk_plan_velocity: [f64; 2],
    /// Walking: the IMU's yaw less the plan's heading at the walk's first IMU sample, rad (NaN: none yet).
    walk_yaw_offset_rad: f64,
    // counters
    limit_code: [i8; SERVOS],
    limit_code_cycles: u64,
    bus_errors: u64,
}

fn kin_leg(e: &KinError) -> u8 {
    match e {
        KinError::NonFinite { leg, .. }
        | KinError::Unreachable { leg, .. }
        | KinError::JointLimit { leg, .. }
        | KinError::Singular { leg, .. }
        | KinError::Topology { leg, .. }
        | KinError::Chain { leg, .. } => *leg,
    }
}

/// Seconds from `since` to `t`; 0 if the clock went backwards (a caller's bug
/// must not wrap into "every timer expired").
fn secs(t: Nanos, since: Nanos) -> f64 {
    t.saturating_sub(since) as f64 * 1e-9
}

/// `(s, ṡ, s̈)` of a quintic time scaling at `t` of `duration`.
fn quintic(t: f64, duration: f64) -> (f64, f64, f64) {
    let (s, sd, sdd) = TimeScaling::Quintic.eval(t / duration);
    (s, sd / duration, sdd / (duration * duration))
}

fn rotation(rpy: &[f64; 3]) -> nalgebra::Matrix3<f64> {
    *Rotation3::from_euler_angles(rpy[0], rpy[1], rpy[2]).matrix()
}

/// Moves `x` towards `goal` by at most `step`.
/// The chassis' measured attitude in the plan's ground frame: the IMU's roll
/// and pitch with the plan's `yaw` (the IMU's yaw is not the ground frame's:
/// it drifts, and the frame turns with every stop).
fn attitude_in_plan(est: &Estimator, yaw: f64) -> nalgebra::Matrix3<f64> {
    let (roll, pitch, _) = est.rpy();
    rotation(&[roll, pitch, yaw])
}

fn towards(x: f64, goal: f64, step: f64) -> f64 {
    x + (goal - x).clamp(-step, step)
}

impl Controller {
    pub fn new(params: ControlParams, model: RobotModel) -> Self {
        let id = std::array::from_fn(|l| InverseDynamics::new(&model.legs[l].chain));
        // least squares (in friction cones): it balances the moment too when the centre of mass is off the feet' centroid
        let body = BodyMath::new(model, ForceSharing::LeastSquares, FRICTION_FOR_SHARING);
        Controller {
            p: params,
            body,
            id,
            est: Estimator::default(),
            state: State::Idle,
            phase: Phase::None,
            homed: false,
            stand_after_homing: false,
            stand_after_sit: false,
            after_walk: AfterWalk::Stand,
            cycle: 0,
            last_time: None,
            last_seq: 0,
            last_result: None,
            clamped: None,
            fault: None,
            misses: [0; SERVOS],
            faulted: [false; SERVOS],
            active_at_stop: [false; SERVOS],
            imu_missing: 0,
            rest_rpy: [0.0; 3],
            tracking_since: [None; SERVOS],
            commanded_cycles: [0; SERVOS],
            home_states: [None; SERVOS],
            protect: None,
            temperatures_c: [f64::NAN; SERVOS],
            has_commanded: false,
            seen_active: [false; SERVOS],
            supply_low_cycles: [0; SERVOS],
            posture_goal: Pose::default(),
            posture: Pose::default(),
            height_correction_m: 0.0,
            footprint: [Vector3::zeros(); LEGS],
            q_cmd: [f64::NAN; SERVOS],
            tau_cmd: [f64::NAN; SERVOS],
            static_margin: f64::NAN,
            margin_k: f64::NAN,
            foot_force: [[f64::NAN; 3]; LEGS],
            last_foot_force: [[f64::NAN; 3]; LEGS],
            com: Vector3::zeros(),
            diag_seq: 0,
            diag_waiting: None,
            recovery: None,
            gait: None,
            contacts: [true; LEGS],
            lift_offs: 0,
            touchdowns_early: 0,
            touchdowns_late: 0,
            ground_not_found: 0,
            terrain_z_m: 0.0,
            walk_chassis_z_m: f64::NAN,
            walk_yaw_offset_rad: f64::NAN,
            push_trot_s: None,
            walk_plan_velocity: [0.0; 2],
            limit_code: [0; SERVOS],
            limit_code_cycles: 0,
            bus_errors: 0,
        }
    }

    pub fn state(&self) -> State {
        self.state
    }
    pub fn params(&self) -> &ControlParams {
        &self.p
    }
    pub fn model(&self) -> &RobotModel {
        &self.body.model
    }
    pub fn homed(&self) -> bool {
        self.homed
    }

    /// One control cycle.
    pub fn step(&mut self, input: &CycleInput) -> CycleOutput {
        let t = input.time_ns;
        let dt = match self.last_time {
            Some(t0) if t > t0 => (secs(t, t0)).min(0.1),
            _ => self.p.period_s,
        };
        self.last_time = Some(t);
        self.cycle += 1;
        self.last_foot_force = self.foot_force;
        self.foot_force = [[f64::NAN; 3]; LEGS];
        self.bus_errors += input.bus_errors.iter().map(|&n| n as u64).sum::<u64>();
        for (h, s) in self.home_states.iter_mut().zip(&input.servos) {
            if let (true, Some(st)) = (s.fresh, s.state) {
                *h = st.home_state;
            }
        }

        // estimate (the feet bear the robot in every state but walking: it rests
        // on its folded legs; walking, the planned stance legs)
        let contacts = self.contacts;
        self.est.update(input, &self.body.model, &contacts, &self.tau_cmd, dt, self.p.gravity_mps2, self.p.safety.battery_filter_s);
        let mut limiting = false;
        for (i, s) in input.servos.iter().enumerate() {
            if let (true, Some(st)) = (s.fresh, s.state)
                && LIMIT_CODES.contains(&st.fault)
            {
                self.limit_code[i] = st.fault;
                limiting = true;
            }
        }
        self.limit_code_cycles += limiting as u64;

        // the operator, then the safety rules: an e-stop wins over everything, and a
        // fault found in the same cycle as a `clear` is not lost
        if input.command.seq != self.last_seq {
            self.last_seq = input.command.seq;
            self.last_result = Some(match self.handle(&input.command.request, t) {
                Ok(()) => match self.clamped.take() {
                    Some(velocity) => CommandResult::Clamped { velocity },
                    None => CommandResult::Accepted,
                },
                Err(r) => {
                    self.clamped = None;
                    CommandResult::Refused(r)
                }
            });
        }
        self.count_replies(input);
        if !matches!(self.state, State::Fault | State::Estop) {
            if let Some(cause) = self.check_safety(input) {
                self.enter_fault(cause, t);
            } else {
                self.protect_rule(input, t);
            }
        } else if self.homed && self.reference_lost(input) {
            // faulted or e-stopped, the servos are still watched: one power-cycled
            // meanwhile has lost its output position, and the next stand homes first
            self.homed = false;
        }

        // the state machine and the plan
        let mut diag = None;
        let cmds = match self.run_state(input, t, dt, &mut diag) {
            Ok(c) => c,
            Err(cause) => {
                self.enter_fault(cause, t);
                diag = None;
                self.run_state(input, t, dt, &mut diag).unwrap_or([Cmd::Damp; SERVOS])
            }
        };
        // the limit stage: a command that cannot be made safe is a fault, never a frame
        let commands = match self.limit(&cmds) {
            Ok(c) => c,
            Err(cause) => {
                self.enter_fault(cause, t);
                diag = None;
                self.limit(&[Cmd::Damp; SERVOS]).expect("damping is always within the limits")
            }
        };
        self.has_commanded |= commands.iter().any(|c| *c != ServoCommand::Query);
        for (i, c) in commands.iter().enumerate() {
            if matches!(c, ServoCommand::Position(_) | ServoCommand::Damp { .. }) {
                self.commanded_cycles[i] = self.commanded_cycles[i].saturating_add(1);
            } else {
                self.commanded_cycles[i] = 0;
                self.seen_active[i] = false;
            }
        }
        if self.phase != Phase::Stand {
            self.recovery = None;
        }
        if self.phase != Phase::Walk && self.recovery.is_none() {
            self.contacts = [true; LEGS];
        }
        CycleOutput { commands, diag, record: self.record(t, &contacts) }
    }

    fn record(&self, t: Nanos, contacts: &[bool; LEGS]) -> CycleRecord {
        let standing_target = matches!(self.state, State::Standing | State::StandingUp | State::SittingDown | State::Walking);
        CycleRecord {
            cycle: self.cycle,
            time_ns: t,
            state: self.state,
            step: self.phase.step(),
            homed: self.homed,
            fault: self.fault,
            command_seq: self.last_seq,
            command_result: self.last_result,
            estimate: self.est.snapshot(contacts),
            target_height_m: if standing_target { self.posture.xyz[2] } else { f64::NAN },
            target_rpy_rad: if standing_target { self.posture.rpy } else { [f64::NAN; 3] },
            static_margin_m: self.static_margin,
            margin_k: self.margin_k,
            q_cmd_rad: self.q_cmd,
            tau_ff_nm: self.tau_cmd,
            foot_force_n: self.foot_force,
            limit_code: self.limit_code,
            limit_code_cycles: self.limit_code_cycles,
            lift_offs: self.lift_offs,
            touchdowns_early: self.touchdowns_early,
            touchdowns_late: self.touchdowns_late,
            ground_not_found: self.ground_not_found,
            bus_errors: self.bus_errors,
            protect: self.protect,
        }
    }

    /// Before the faults' thresholds: a battery running low or a servo running hot
    /// stops and sits the robot while it can still do so, and keeps it down
    /// (stand and walk refused, `protect_refusal`) until it has recovered, with
    /// hysteresis so it does not stand and sit in turn.
    fn protect_rule(&mut self, input: &CycleInput, t: Nanos) {
        let sf = &self.p.safety;
        let cells = sf.battery_cells as f64;
        let v = self.est.battery_v;
        // each servo's last known temperature: one missed reply does not cool it
        for (c, s) in self.temperatures_c.iter_mut().zip(&input.servos) {
            if let Some(st) = s.state.filter(|_| s.fresh)
                && st.temperature_c.is_finite()
            {
                *c = st.temperature_c;
            }
        }
        let hottest = self.temperatures_c.iter().copied().enumerate().filter(|(_, c)| c.is_finite()).max_by(|a, b| a.1.total_cmp(&b.1));
        self.protect = match self.protect {
            None if v.is_finite() && v < sf.sit_cell_v * cells => Some(Protect::Battery { volts: v, limit_v: sf.sit_cell_v * cells }),
            None if hottest.is_some_and(|(_, c)| c > sf.sit_temperature_c) => {
                let (i, c) = hottest.expect("checked");
                let e = self.p.map.entries()[i];
                Some(Protect::Hot { servo: e.servo, can_id: e.can_id, celsius: c, limit_c: sf.sit_temperature_c })
            }
            Some(Protect::Battery { .. }) if v.is_finite() && v > (sf.sit_cell_v + PROTECT_CELL_V_HYSTERESIS) * cells => None,
            Some(Protect::Hot { .. }) if hottest.is_none_or(|(_, c)| c < sf.sit_temperature_c - PROTECT_TEMPERATURE_HYSTERESIS_C) => None,
            p => p,
        };
        if self.protect.is_none() {
            return;
        }
        // every cycle, not once: a `stop` during the walk's stop (a deadman let go, a
        // stream gone stale) must not leave it standing, nor a stand asked for earlier
        self.stand_after_homing = false;
        self.stand_after_sit = false;
        match self.state {
            // (a walk stops first, then sits)
            State::Walking if self.after_walk != AfterWalk::Sit => {
                let _ = self.handle(&Request::Sit, t);
            }
            // (standing up goes back down from where it is)
            State::Standing | State::StandingUp => {
                let _ = self.handle(&Request::Sit, t);
            }
            _ => {}
        }
    }

    /// Why a stand or walk is refused while protecting the robot.
    fn protect_refusal(&self) -> Option<Refusal> {
        let sf = &self.p.safety;
        match self.protect? {
            Protect::Battery { volts, .. } => Some(Refusal::OutOfBounds {
                what: "battery_v (low: sitting until charged)",
                value: volts,
                lower: (sf.sit_cell_v + PROTECT_CELL_V_HYSTERESIS) * sf.battery_cells as f64,
                upper: f64::INFINITY,
            }),
            Protect::Hot { celsius, .. } => Some(Refusal::OutOfBounds {
                what: "servo_temperature_c (hot: sitting until cool)",
                value: celsius,
                lower: f64::NEG_INFINITY,
                upper: sf.sit_temperature_c - PROTECT_TEMPERATURE_HYSTERESIS_C,
            }),
        }
    }

    /// Every cycle, in every state: each servo's missed replies, and whether it was seen under command.
    fn count_replies(&mut self, input: &CycleInput) {
        for (i, s) in input.servos.iter().enumerate() {
            self.misses[i] = if s.fresh { 0 } else { self.misses[i].saturating_add(1) };
            if let (true, Some(st)) = (s.fresh, s.state)
                && matches!(st.mode, Mode::Position | Mode::ZeroVelocity)
            {
                self.seen_active[i] = true;
            }
        }
    }

    /// A servo that may have lost its output position: silent for as long as
    /// the loss rule allows, back stopped while it was commanded (a reboot), or
    /// saying so itself (its home state).
    fn reference_lost(&self, input: &CycleInput) -> bool {
        input.servos.iter().enumerate().any(|(i, s)| {
            let st = s.state.filter(|_| s.fresh);
            self.misses[i] >= self.p.safety.missed_replies
                || st.is_some_and(|st| matches!(st.mode, Mode::Stopped | Mode::Timeout) && self.seen_active[i] && self.commanded_cycles[i] >= ACTIVE_AFTER_CYCLES)
                || st.and_then(|st| st.home_state).is_some_and(|h| h != HomeState::Output)
        })
    }

    /// The controller's safety rules on this cycle's input.
    fn check_safety(&mut self, input: &CycleInput) -> Option<FaultCause> {
        let sf = &self.p.safety;
        let map = &self.p.map;
        // a whole bus silent is the bus's failure, not its servos'
        for e in map.entries() {
            if self.misses[e.servo.index()] >= sf.missed_replies {
                let bus_silent = map.entries().iter().filter(|o| o.bus == e.bus).all(|o| self.misses[o.servo.index()] >= sf.missed_replies);
                return Some(if bus_silent {
                    FaultCause::BusFailed { bus: e.bus, cycles: self.misses[e.servo.index()] }
                } else {
                    FaultCause::ServoLost { servo: e.servo, can_id: e.can_id, misses: self.misses[e.servo.index()] }
                });
            }
        }
        for e in map.entries() {
            let i = e.servo.index();
            let s = &input.servos[i];
            let Some(st) = s.state.filter(|_| s.fresh) else { continue };
            if st.mode == Mode::Fault || FAULT_CODES.contains(&st.fault) {
                return Some(FaultCause::ServoFault { servo: e.servo, can_id: e.can_id, code: st.fault });
            }
            if matches!(st.mode, Mode::Stopped | Mode::Timeout) && self.seen_active[i] && self.commanded_cycles[i] >= ACTIVE_AFTER_CYCLES {
                return Some(FaultCause::ServoReset { servo: e.servo, can_id: e.can_id, mode: st.mode as u8 });
            }
            // q_cmd holds what the servo was sent last cycle
            let err = st.position_rad - self.q_cmd[i];
            if self.homed && err.abs() > sf.max_tracking_error_rad {
                let since = *self.tracking_since[i].get_or_insert(input.time_ns);
                if secs(input.time_ns, since) >= sf.tracking_error_s {
                    return Some(FaultCause::Tracking { servo: e.servo, can_id: e.can_id, error_rad: err.abs() });
                }
            } else {
                self.tracking_since[i] = None;
            }
            if self.homed {
                let b = &self.p.bounds[i];
                let q = st.position_rad;
                if q < b.lower_rad - b.margin_rad || q > b.upper_rad + b.margin_rad {
                    return Some(FaultCause::JointOutOfBounds { servo: e.servo, can_id: e.can_id, rad: q, lower: b.lower_rad, upper: b.upper_rad });
                }
            }
        }
        if input.overrun_streak >= sf.max_overrun_streak {
            return Some(FaultCause::Overruns { streak: input.overrun_streak });
        }
        let imu = &input.imu;
        if !self.p.imu_available {
            return self.battery_rule(input);
        }
        if self.est.imu_rejected {
            return Some(FaultCause::NonFinite { what: "the IMU sample (or its attitude is not a rotation)" });
        }
        self.imu_missing = if imu.valid { 0 } else { self.imu_missing.saturating_add(1) };
        if self.state != State::Idle && self.imu_missing as f64 * self.p.period_s > sf.imu_timeout_s {
            return Some(FaultCause::ImuLost { cycles: self.imu_missing });
        }
        if self.state != State::Idle && imu.valid {
            let tilt = self.est.tilt_rad();
            if tilt > sf.max_tilt_rad {
                return Some(FaultCause::Tilt { rad: tilt, limit: sf.max_tilt_rad });
            }
        }
        self.battery_rule(input)
    }

    fn battery_rule(&mut self, input: &CycleInput) -> Option<FaultCause> {
        let sf = &self.p.safety;
        let v_min = sf.min_cell_v * sf.battery_cells as f64;
        // one servo far below the others while they are healthy: its own supply
        // (a brown-out, its wiring), not the battery's sag, which they would all share
        let mut v = [f64::NAN; SERVOS];
        let mut sorted = [f64::INFINITY; SERVOS];
        let mut n = 0;
        for (i, s) in input.servos.iter().enumerate() {
            if let Some(st) = s.state.filter(|_| s.fresh)
                && st.voltage_v.is_finite()
            {
                v[i] = st.voltage_v;
                sorted[n] = st.voltage_v;
                n += 1;
            }
        }
        sorted[..n].sort_unstable_by(f64::total_cmp);
        let median = if n > 0 { sorted[n / 2] } else { f64::NAN };
        let mut cause = None;
        for (i, cycles) in self.supply_low_cycles.iter_mut().enumerate() {
            let low = median >= v_min && v[i] < v_min && v[i] < median - SUPPLY_BELOW_OTHERS_V;
            *cycles = if low { cycles.saturating_add(1) } else { 0 };
            if *cycles >= SUPPLY_LOW_CYCLES && cause.is_none() {
                let e = self.p.map.entries()[i];
                cause = Some(FaultCause::ServoSupply { servo: e.servo, can_id: e.can_id, volts: v[i], limit: v_min });
            }
        }
        if cause.is_some() {
            return cause;
        }
        if self.est.battery_v < v_min {
            return Some(FaultCause::Battery { volts: self.est.battery_v, limit: v_min });
        }
        None
    }

    fn enter_fault(&mut self, cause: FaultCause, t: Nanos) {
        if matches!(cause, FaultCause::ServoReset { .. } | FaultCause::ServoLost { .. } | FaultCause::BusFailed { .. } | FaultCause::Battery { .. } | FaultCause::ServoSupply { .. }) {
            // a servo that rebooted (or may have: lost, or its supply sagged) lost its reference
            self.homed = false;
        }
        self.note_active();
        self.fault = Some(cause);
        self.state = State::Fault;
        self.phase = Phase::ControlledStop { since: t };
        self.diag_waiting = None;
        self.stand_after_homing = false;
        self.stand_after_sit = false;
        self.after_walk = AfterWalk::Stand;
    }

    /// Which servos were under command when a fault or an e-stop came: only
    /// those are held and damped; servos that were stopped stay stopped.
    fn note_active(&mut self) {
        if !matches!(self.state, State::Fault | State::Estop) {
            self.active_at_stop = std::array::from_fn(|i| self.commanded_cycles[i] > 0);
        }
    }

    /// The one place that decides what an operator's request does in each state.
    fn handle(&mut self, request: &Request, t: Nanos) -> Result<(), Refusal> {
        if matches!(request, Request::Stand | Request::Walk { .. })
            && let Some(r) = self.protect_refusal()
        {
            return Err(r);
        }
        let not_now = |request: &Request, state| Err(Refusal::NotInState { request: request.name(), state });
        match (*request, self.state) {
            (Request::None, _) => Ok(()),
            (Request::Estop, _) => {
                self.note_active();
                self.state = State::Estop;
                self.phase = Phase::Damping;
                self.diag_waiting = None;
                self.stand_after_homing = false;
                self.stand_after_sit = false;
                self.after_walk = AfterWalk::Stand;
                Ok(())
            }
            (Request::Clear, State::Fault | State::Estop) => {
                self.state = State::Idle;
                self.phase = Phase::None;
                self.fault = None;
                // (the miss counts stand: a servo still silent faults again at once)
                self.faulted = [false; SERVOS];
                Ok(())
            }
            (Request::Stand, State::Idle) => {
                // a servo that says it no longer knows its output position (power-cycled,
                // re-flashed, swapped) is homed again, whatever this controller remembers
                if self.homed && self.home_states.iter().any(|h| h.is_some_and(|h| h != HomeState::Output)) {
                    self.homed = false;
                }
                if self.homed {
                    self.start_stand_up(t);
                } else {
                    self.state = State::Homing;
                    self.phase = Phase::StopAll { since: t };
                    self.stand_after_homing = true;
                }
                Ok(())
            }
            (Request::Stand, State::Homing) => {
                self.stand_after_homing = true;
                Ok(())
            }
            (Request::Stand, State::Folded) => {
                self.start_stand_up(t);
                Ok(())
            }
            (Request::Stand, State::StandingUp | State::Standing) => Ok(()),
            (Request::Stand, State::Walking) => {
                // (a sit asked for after the stop is withdrawn: it stands)
                self.after_walk = AfterWalk::Stand;
                Ok(())
            }
            (Request::Stand, State::SittingDown) => {
                match self.phase {
                    // still on its feet: it rises again from where it is
                    Phase::FootMove { .. } => {
                        let from = self.posture;
                        let to = Pose { xyz: [from.xyz[0], from.xyz[1], self.footprint_mean_z() + self.p.stand.height_m], rpy: [0.0; 3] };
                        self.height_correction_m = 0.0;
                        self.state = State::StandingUp;
                        self.phase = Phase::FootMove { t0: t, duration: self.p.stand.stand_up_s, from, to, stage: 0 };
                    }
                    // settling into the resting pose: the stand-up follows from the rest
                    _ => self.stand_after_sit = true,
                }
                Ok(())
            }
            (Request::Home, State::Idle) => {
                // homed or not: a home asked for is done again (a servo swapped while idle)
                self.state = State::Homing;
                self.phase = Phase::StopAll { since: t };
                self.stand_after_homing = false;
                Ok(())
            }
            (Request::Home, State::Homing) => {
                // a stand asked for earlier is withdrawn: homing ends folded
                self.stand_after_homing = false;
                Ok(())
            }
            (Request::Home, State::Folded) => Ok(()),
            // (half-way up: back down from where it is)
            (Request::Sit, State::Standing | State::StandingUp) => {
                self.start_sit_down(t);
                Ok(())
            }
            (Request::Sit, State::SittingDown) => {
                self.stand_after_sit = false;
                Ok(())
            }
            (Request::Sit, State::Folded | State::Homing) => {
                self.state = State::Idle;
                self.phase = Phase::None;
                self.stand_after_homing = false;
                // a diagnostic in flight when homing was stopped is no longer awaited
                self.diag_waiting = None;
                Ok(())
            }
            (Request::Sit, State::Idle) => Ok(()),
            (Request::Posture(pr), State::Standing | State::Walking) => {
                let st = &self.p.stand;
                let [lo, hi] = st.height_range_m;
                let check = |what, v: Option<f64>, lower: f64, upper: f64| match v {
                    Some(x) if !(x.is_finite() && (lower..=upper).contains(&x)) => Err(Refusal::OutOfBounds { what, value: x, lower, upper }),
                    _ => Ok(()),
                };
                check("height_m", pr.height_m, lo, hi)?;
                check("roll_rad", pr.roll_rad, -st.max_roll_rad, st.max_roll_rad)?;
                check("pitch_rad", pr.pitch_rad, -st.max_pitch_rad, st.max_pitch_rad)?;
                check("yaw_rad", pr.yaw_rad, -st.max_yaw_rad, st.max_yaw_rad)?;
                // (the gait it will walk: one asked for and not yet taken, or a pushed crawl's own)
                let walking_gait = self.gait.as_ref().map(|g| if self.push_trot_s.is_some() { Gait::Crawl } else { g.next_gait().unwrap_or(g.gait()) });
                if let (State::Walking, Some(gait)) = (self.state, walking_gait) {
                    let mut goal = self.posture_goal;
                    goal.xyz[2] = pr.height_m.unwrap_or(goal.xyz[2]);
                    goal.rpy = [pr.roll_rad.unwrap_or(goal.rpy[0]), pr.pitch_rad.unwrap_or(goal.rpy[1]), pr.yaw_rad.unwrap_or(goal.rpy[2])];
                    self.walk_posture_check(&goal, gait)?;
                }
                let g = &mut self.posture_goal;
                g.xyz[2] = pr.height_m.unwrap_or(g.xyz[2]);
                g.rpy[0] = pr.roll_rad.unwrap_or(g.rpy[0]);
                g.rpy[1] = pr.pitch_rad.unwrap_or(g.rpy[1]);
                g.rpy[2] = pr.yaw_rad.unwrap_or(g.rpy[2]);
                Ok(())
            }
            (Request::Walk { gait, velocity }, State::Standing | State::Walking) => {
                // the configured bounds, and what the gait can reach (a crawl's long stance makes it slow)
                let reach = self.footprint.iter().map(|f| f.xy().norm()).fold(0.0, f64::max);
                let g = Planner::speed_limits(&self.p.walk, gait, reach);
                let m: [f64; 3] = std::array::from_fn(|k| self.p.max_velocity[k].min(g[k]));
                let names = match gait {
                    Gait::Trot => ["vx_mps", "vy_mps", "yaw_rate_rad_s"],
                    Gait::Crawl => ["vx_mps (crawl)", "vy_mps (crawl)", "yaw_rate_rad_s (crawl)"],
                };
                // not a number: refused; beyond the reach: walked at the reach, and said so
                // (a stream's full stick must not leave the previous velocity in force)
                for k in 0..3 {
                    if !velocity[k].is_finite() {
                        return Err(Refusal::OutOfBounds { what: names[k], value: velocity[k], lower: -m[k], upper: m[k] });
                    }
                }
                let asked = velocity;
                let velocity: [f64; 3] = std::array::from_fn(|k| asked[k].clamp(-m[k], m[k]));
                if velocity != asked {
                    self.clamped = Some(velocity);
                }
                self.walk_posture_check(&self.posture_goal, gait)?;
                self.after_walk = AfterWalk::Stand;
                match self.gait.as_mut() {
                    // a pushed crawl trotting to recover goes on trotting at the new velocity
                    // (a stream's samples are walks too); any other gait asked for is the operator's
                    Some(g) if self.state == State::Walking && self.push_trot_s.is_some() && gait == Gait::Crawl => g.command(Gait::Trot, velocity),
                    Some(g) if self.state == State::Walking => {
                        self.push_trot_s = None;
                        g.set_placement_gain(self.p.walk.placement_gain_s);
                        g.command(gait, velocity)
                    }
                    _ => {
                        self.land_recovery_step();
                        // the planner's ground frame is the standing one: the chassis over the origin
                        let xy = nalgebra::Vector2::new(self.posture.xyz[0], self.posture.xyz[1]);
                        let mut g = Planner::new(self.p.walk, gait, self.footprint, xy, 0.0);
                        g.centre_neutral_on(self.in_heading_frame(self.com.xy()));
                        g.command(gait, velocity);
                        self.gait = Some(g);
                        self.terrain_z_m = 0.0;
                        self.walk_chassis_z_m = self.commanded_pose().xyz[2];
                        // (set by the walk's first IMU sample)
                        self.walk_yaw_offset_rad = f64::NAN;
                        self.push_trot_s = None;
                        self.walk_plan_velocity = [0.0; 2];
                        self.state = State::Walking;
                        self.phase = Phase::Walk;
                    }
                }
                Ok(())
            }
            // the stop brings the feet home; a sit follows it (a stop after a sit withdraws the sit)
            (Request::Stop | Request::Sit, State::Walking) => {
                if let Some(g) = self.gait.as_mut() {
                    g.stop();
                }
                self.after_walk = if *request == Request::Sit { AfterWalk::Sit } else { AfterWalk::Stand };
                Ok(())
            }
            (Request::Stop, State::Standing) => Ok(()),
            (r, s) => not_now(&r, s),
        }
    }

    /// The stand-up from the resting pose: the chassis rises on the feet where
    /// they rest (under the belly), the feet slide out under the hips, the
    /// chassis rises to the standing height.
    fn start_stand_up(&mut self, t: Nanos) {
        self.state = State::StandingUp;
        let (roll, pitch, _) = self.est.rpy();
        let level = rotation(&[roll, pitch, 0.0]);
        let mut h0 = 0.0;
        for l in 0..LEGS {
            // the resting pose has its shoulders at their bounds: start just inside them
            let leg = &self.body.model.legs[l];
            let q = Vector3::from_fn(|j, _| {
                let b = &self.p.bounds[l * JOINTS_PER_LEG + j];
                self.est.q[l][j].clamp(b.lower_rad + BOUND_INSET_RAD, b.upper_rad - BOUND_INSET_RAD)
            });
            let p = level * (leg.shoulder + leg.fk(&q));
            self.footprint[l] = p;
            h0 -= p.z / LEGS as f64;
        }
        // the ground frame's origin under the chassis, at the feet's mean height
        // (the feet keep their own heights: the ground need not be flat)
        for f in &mut self.footprint {
            f.z += h0;
        }
        let from = Pose { xyz: [0.0, 0.0, h0], rpy: [roll, pitch, 0.0] };
        self.rest_rpy = from.rpy;
        let to = Pose { xyz: [0.0, 0.0, self.p.stand.height_m], rpy: [0.0; 3] };
        self.posture = from;
        self.height_correction_m = 0.0;
        self.phase = Phase::FootMove { t0: t, duration: self.p.stand.stand_up_s, from, to, stage: 0 };
    }

    /// Walking at posture `goal` leaves every leg room to step: its foot
    /// reaches, every joint `WALK_BOUND_MARGIN_RAD` inside its bounds, its
    /// neutral point and the gait's room around it, on the ground and at a
    /// swing's top (`step_height_m` up). A high chassis
    /// turned far about its vertical (both inside the standing bounds) leaves a
    /// hind leg none: refused while walking, with the highest height that does.
    fn walk_posture_check(&self, goal: &Pose, gait: Gait) -> Result<(), Refusal> {
        let y = CRAWL_MAX_POSTURE_YAW_RAD;
        if gait == Gait::Crawl && goal.rpy[2].abs() > y {
            return Err(Refusal::OutOfBounds { what: "yaw_rad (crawling)", value: goal.rpy[2], lower: -y, upper: y });
        }
        let neutral = match (&self.gait, self.state) {
            (Some(g), State::Walking) => g.neutral_points(),
            _ => self.footprint.map(|f| f - Vector3::new(self.posture.xyz[0], self.posture.xyz[1], 0.0)),
        };
        let ground = neutral.iter().map(|n| n.z).sum::<f64>() / LEGS as f64;
        let reaches = |height: f64| {
            let rt = rotation(&goal.rpy).transpose();
            let c = Vector3::new(0.0, 0.0, ground + height);
            let [rx, ry] = match gait {
                Gait::Trot => WALK_ROOM_TROT_M,
                Gait::Crawl => WALK_ROOM_CRAWL_M,
            };
            (0..LEGS).all(|l| {
                let leg = &self.body.model.legs[l];
                // on the ground, and at a swing's top
                let lift = self.p.walk.step_height_m;
                [(0.0, 0.0, 0.0), (rx, 0.0, 0.0), (-rx, 0.0, 0.0), (0.0, ry, 0.0), (0.0, -ry, 0.0), (0.0, 0.0, lift), (rx, 0.0, lift), (-rx, 0.0, lift), (0.0, ry, lift), (0.0, -ry, lift)].iter().all(
                    |&(dx, dy, dz)| {
                        let p = neutral[l] + Vector3::new(dx, dy, dz);
                        leg.ik(&(rt * (p - c) - leg.shoulder)).is_ok_and(|q| {
                            (0..JOINTS_PER_LEG).all(|j| {
                                let b = &self.p.bounds[l * JOINTS_PER_LEG + j];
                                q[j] >= b.lower_rad + WALK_BOUND_MARGIN_RAD && q[j] <= b.upper_rad - WALK_BOUND_MARGIN_RAD
                            })
                        })
                    },
                )
            })
        };
        if reaches(goal.xyz[2]) {
            return Ok(());
        }
        let [lo, _] = self.p.stand.height_range_m;
        if !reaches(lo) {
            return Err(Refusal::OutOfBounds { what: "yaw_rad (walking at this roll and pitch: the legs' room to step, at any height)", value: goal.rpy[2], lower: 0.0, upper: 0.0 });
        }
        let (mut ok, mut bad) = (lo, goal.xyz[2]);
        while bad - ok > 1e-3 {
            let mid = 0.5 * (ok + bad);
            if reaches(mid) {
                ok = mid;
            } else {
                bad = mid;
            }
        }
        Err(Refusal::OutOfBounds { what: "height_m (walking at this attitude: the legs' room to step)", value: goal.xyz[2], lower: lo, upper: ok })
    }

    /// The sit-down from standing (or from half-way up): the chassis lowered in
    /// foot space over the feet where they stand, to [`Controller::sit_pose`].
    fn start_sit_down(&mut self, t: Nanos) {
        self.land_recovery_step();
        self.stand_after_sit = false;
        self.state = State::SittingDown;
        let from = self.commanded_pose();
        // (the lowering starts from the pose as commanded, its correction included)
        self.height_correction_m = 0.0;
        let to = self.sit_pose(&from);
        self.phase = Phase::FootMove { t0: t, duration: self.p.stand.sit_down_s, from, to, stage: 0 };
    }

    /// The feet's mean height in the ground frame, m.
    fn footprint_mean_z(&self) -> f64 {
        self.footprint.iter().map(|f| f.z).sum::<f64>() / LEGS as f64
    }

    /// Where the sit-down's foot-space lowering ends. The feet stay where they
    /// stand — after a walk, a recovery step or a posture change that is not
    /// where the stand-up found them (a walk's stop brings them within
    /// `stop_tolerance_m` of their neutral points, a step anywhere) — so the
    /// chassis is placed over them as the resting pose has it over its feet
    /// (least squares in x, y and heading), at the attitude it rose from, and
    /// lowered only as far as every leg reaches, inside its bounds by
    /// `SIT_BOUND_MARGIN_RAD`, over the whole path (at best
    /// `SIT_JOINT_FINISH_M` above the rest). The joint-space settle covers the
    /// rest: a straight line in joint space between two poses inside the bounds
    /// stays inside them, and needs no reach.
    fn sit_pose(&self, from: &Pose) -> Pose {
        let level = rotation(&[self.rest_rpy[0], self.rest_rpy[1], 0.0]);
        let rest: [Vector3<f64>; LEGS] = std::array::from_fn(|l| {
            let leg = &self.body.model.legs[l];
            level * (leg.shoulder + leg.fk(&Vector3::from(self.p.home[l])))
        });
        let mean = |v: &[Vector3<f64>; LEGS]| v.iter().sum::<Vector3<f64>>() / LEGS as f64;
        let (mr, mf) = (mean(&rest), mean(&self.footprint));
        // the heading that turns the resting feet onto the standing ones (2-D Procrustes)
        let (mut c, mut s) = (0.0, 0.0);
        for (r, f) in rest.iter().zip(&self.footprint) {
            let (a, b) = ((r - mr).xy(), (f - mf).xy());
            c += a.dot(&b);
            s += a.perp(&b);
        }
        let max_yaw = self.p.stand.max_yaw_rad;
        let yaw = if c > 0.0 { s.atan2(c).clamp(-max_yaw, max_yaw) } else { 0.0 };
        let (cy, sy) = (yaw.cos(), yaw.sin());
        let xy = mf.xy() - nalgebra::Vector2::new(cy * mr.x - sy * mr.y, sy * mr.x + cy * mr.y);
        let lowest = mf.z + self.rest_height() + SIT_JOINT_FINISH_M;
        let to = Pose { xyz: [xy.x, xy.y, lowest], rpy: [self.rest_rpy[0], self.rest_rpy[1], yaw] };
        if lowest >= from.xyz[2] {
            // (already as low as the lowering goes: a sit early in the stand-up; the settle does the rest)
            return *from;
        }
        if self.lowering_reaches(from, &to) {
            return to;
        }
        // the lowest end that is reachable, by bisection (a few IK sweeps, within one cycle):
        // reach only shrinks with height here, where the legs fold
        let at = |z: f64| Pose { xyz: [to.xyz[0], to.xyz[1], z], ..to };
        let (mut lo, mut hi) = (lowest, from.xyz[2]);
        if !self.lowering_reaches(from, &at(hi)) {
            // (nothing lower is reachable: no foot-space lowering at all)
            return *from;
        }
        while hi - lo > SIT_HEIGHT_TOLERANCE_M {
            let mid = 0.5 * (lo + hi);
            if self.lowering_reaches(from, &at(mid)) {
                hi = mid;
            } else {
                lo = mid;
            }
        }
        at(hi)
    }

    /// Every leg reaches its foot on the footprint along the straight
    /// foot-space path from `from` to `to`, every joint inside its bounds by
    /// `SIT_BOUND_MARGIN_RAD`, or (a joint that starts nearer its bound, as
    /// early in the stand-up) no nearer than it starts.
    fn lowering_reaches(&self, from: &Pose, to: &Pose) -> bool {
        let joints = |u: f64| -> Option<[Vector3<f64>; LEGS]> {
            let lerp = |a: &[f64; 3], b: &[f64; 3]| -> [f64; 3] { std::array::from_fn(|i| a[i] + u * (b[i] - a[i])) };
            let (xyz, rpy) = (Vector3::from(lerp(&from.xyz, &to.xyz)), lerp(&from.rpy, &to.rpy));
            let rt = rotation(&rpy).transpose();
            let mut q = [Vector3::zeros(); LEGS];
            for (l, ql) in q.iter_mut().enumerate() {
                let leg = &self.body.model.legs[l];
                *ql = leg.ik(&(rt * (self.footprint[l] - xyz) - leg.shoulder)).ok()?;
            }
            Some(q)
        };
        let Some(q0) = joints(0.0) else { return false };
        let margin: [[f64; 2]; SERVOS] = std::array::from_fn(|i| {
            let b = &self.p.bounds[i];
            let q = q0[i / JOINTS_PER_LEG][i % JOINTS_PER_LEG];
            [SIT_BOUND_MARGIN_RAD.min(q - b.lower_rad), SIT_BOUND_MARGIN_RAD.min(b.upper_rad - q)]
        });
        (1..=SIT_PATH_SAMPLES).all(|k| {
            joints(k as f64 / SIT_PATH_SAMPLES as f64).is_some_and(|q| {
                (0..SERVOS).all(|i| {
                    let (b, x) = (&self.p.bounds[i], q[i / JOINTS_PER_LEG][i % JOINTS_PER_LEG]);
                    x >= b.lower_rad + margin[i][0] && x <= b.upper_rad - margin[i][1]
                })
            })
        })
    }

    /// The stand-up's and the sit-down's next stage, when one ends (`at`: the
    /// chassis pose reached): the stand-up's rise ends in standing; the
    /// sit-down's lowering ends a centimetre above the rest, and a short
    /// joint-space move settles the legs into the resting pose.
    fn next_stage(&mut self, t: Nanos, stage: u8, at: Pose) {
        match (self.state, stage) {
            (State::StandingUp, _) => {
                self.state = State::Standing;
                self.phase = Phase::Stand;
                self.posture = at;
                self.posture_goal = at;
                self.height_correction_m = 0.0;
            }
            (State::SittingDown, 0) => {
                let from = self.measured_angles();
                let duration = self.joint_move_duration(&from, &self.p.home).max(SIT_SETTLE_S);
                self.phase = Phase::JointMove { t0: t, duration, from, to: self.p.home, stage: 1 };
            }
            (State::SittingDown, _) => {
                self.state = State::Idle;
                self.phase = Phase::None;
                if std::mem::take(&mut self.stand_after_sit) {
                    self.start_stand_up(t);
                }
            }
            _ => {}
        }
    }

    /// The chassis height of the resting pose on flat ground: on the belly or
    /// on the feet, whichever reaches lower, m.
    fn rest_height(&self) -> f64 {
        let mut h = self.p.belly_height_m;
        for l in 0..LEGS {
            let leg = &self.body.model.legs[l];
            h = h.max(-(leg.shoulder + leg.fk(&Vector3::from(self.p.home[l]))).z);
        }
        h
    }

    fn measured_angles(&self) -> LegAngles {
        self.est.q.map(|q| [q.x, q.y, q.z])
    }

    /// A horizontal vector in the chassis frame, in the walk's heading frame
    /// (the posture's yaw turns the chassis on top of the heading).
    fn in_heading_frame(&self, v: nalgebra::Vector2<f64>) -> nalgebra::Vector2<f64> {
        nalgebra::Rotation2::new(self.posture.rpy[2]) * v
    }

    /// The posture as commanded now (with the height correction).
    fn commanded_pose(&self) -> Pose {
        let mut p = self.posture;
        p.xyz[2] += self.height_correction_m;
        p
    }

    /// The shortest quintic move between two poses within the deploy rate and the joints' limits.
    fn joint_move_duration(&self, from: &LegAngles, to: &LegAngles) -> f64 {
        let mut d: f64 = 0.0;
        for id in ServoId::all() {
            let (l, j) = (id.leg().index(), id.joint().index());
            let b = &self.p.bounds[id.index()];
            d = d.max(TimeScaling::Quintic.min_duration(to[l][j] - from[l][j], b.velocity_rad_s.min(self.p.deploy_velocity_rad_s), b.accel_rad_s2));
        }
        d
    }

    /// The commands of the current state (and its transitions that time or
    /// the servos' replies decide).
    fn run_state(&mut self, input: &CycleInput, t: Nanos, dt: f64, diag: &mut Option<DiagRequest>) -> Result<[Cmd; SERVOS], FaultCause> {
        let max_torque = self.p.servo.max_torque_nm;
        match self.phase {
            // Until this controller has commanded anything, idle only listens: a
            // daemon restarted after a crash leaves the servos in the firmware's
            // timeout damping (which a stop would end) until an operator acts.
            Phase::None if !self.has_commanded => Ok([Cmd::Query; SERVOS]),
            Phase::None => Ok([Cmd::Stop; SERVOS]),
            Phase::StopAll { since } => {
                if secs(t, since) >= self.p.homing.servos_stopped_s {
                    self.phase = Phase::ServoLimits { next: 0, hold: self.measured_angles(), clear: true };
                    return self.run_state(input, t, dt, diag);
                }
                Ok([Cmd::Stop; SERVOS])
            }
            Phase::Knees { since, mut at_stop_since, hold } => {
                let h = self.p.homing;
                let mut all = true;
                for (l, at) in at_stop_since.iter_mut().enumerate() {
                    let i = l * JOINTS_PER_LEG + JointId::Lower.index();
                    let s = &input.servos[i];
                    // at the stop: limiting at the commanded torque, and no longer following the rate
                    let pressing = matches!(s.state, Some(st) if s.fresh && st.fault == h.stop_code && st.velocity_rad_s.abs() < 0.5 * h.knee_velocity_rad_s[l].abs());
                    *at = match (*at, pressing) {
                        (_, false) => None,
                        (None, true) => Some(t),
                        (a, true) => a,
                    };
                    all &= at.is_some_and(|t0| secs(t, t0) >= h.stop_confirm_s);
                }
                if all {
                    self.phase = Phase::Rezero { next: 0, hold };
                } else if secs(t, since) > h.timeout_s {
                    let l = (0..LEGS).find(|&l| at_stop_since[l].is_none()).unwrap_or(0);
                    let e = self.p.map.entries()[l * JOINTS_PER_LEG + JointId::Lower.index()];
                    return Err(FaultCause::HomingTimeout { servo: e.servo, can_id: e.can_id });
                } else {
                    self.phase = Phase::Knees { since, at_stop_since, hold };
                }
                Ok(self.homing_commands(&hold))
            }
            Phase::Rezero { next, hold } | Phase::ServoLimits { next, hold, .. } => {
                let rezero = matches!(self.phase, Phase::Rezero { .. });
                let clear = matches!(self.phase, Phase::ServoLimits { clear: true, .. });
                if let Some((seq, sent)) = self.diag_waiting {
                    match input.diag_ack {
                        Some(a) if a.seq == seq && a.ok => {
                            self.diag_waiting = None;
                            let n = next + 1;
                            self.phase = match (rezero, n) {
                                // limits cleared: the knees go into their stops from where the servos are
                                (false, n) if clear && n == 2 * SERVOS => Phase::Knees { since: t, at_stop_since: [None; LEGS], hold: self.measured_angles() },
                                (false, n) if clear => Phase::ServoLimits { next: n, hold, clear },
                                (true, SERVOS) => Phase::ServoLimits { next: 0, hold: self.reference_angles(), clear: false },
                                (true, n) => {
                                    // once re-zeroed, a joint holds at its reference
                                    let mut hold = hold;
                                    let (l, j) = (next / JOINTS_PER_LEG, next % JOINTS_PER_LEG);
                                    hold[l][j] = self.reference_angles()[l][j];
                                    Phase::Rezero { next: n, hold }
                                }
                                (false, n) if n == 2 * SERVOS => {
                                    self.homed = true;
                                    self.state = State::Folded;
                                    Phase::Hold { q: self.measured_angles() }
                                }
                                (false, n) => Phase::ServoLimits { next: n, hold, clear: false },
                            };
                        }
                        ack => {
                            if ack.is_some_and(|a| a.seq == seq) || t.saturating_sub(sent) > DIAG_TIMEOUT_NS {
                                let e = self.p.map.get(ServoId::new(if rezero { next } else { next / 2 }).unwrap_or_default());
                                return Err(FaultCause::Diagnostic { servo: e.servo, can_id: e.can_id });
                            }
                        }
                    }
                } else {
                    *diag = Some(self.diag_request(rezero, clear, next));
                    self.diag_waiting = Some((self.diag_seq, t));
                }
                match self.phase {
                    // (clearing: every servo still stopped; cleared: the knees start this cycle)
                    Phase::ServoLimits { clear: true, .. } => Ok([Cmd::Stop; SERVOS]),
                    Phase::Knees { hold, .. } => Ok(self.homing_commands(&hold)),
                    Phase::Rezero { hold, .. } | Phase::ServoLimits { hold, .. } => Ok(self.homing_commands(&hold)),
                    // homed: folded for this cycle, holding (a pending stand starts next cycle)
                    Phase::Hold { q } => Ok(self.hold_commands(&q)),
                    _ => Ok([Cmd::Stop; SERVOS]),
                }
            }
            Phase::Stand => self.standing(dt),
            Phase::Walk => self.walking(t, dt),
            Phase::Hold { .. } if self.stand_after_homing => {
                // homing was the first half of a `stand`
                self.stand_after_homing = false;
                self.start_stand_up(t);
                self.run_state(input, t, dt, diag)
            }
            Phase::Hold { q } => Ok(self.hold_commands(&q)),
            Phase::JointMove { t0, duration, from, to, stage } => {
                let el = secs(t, t0);
                let (s, sd, sdd) = quintic(el, duration);
                let q: LegAngles = std::array::from_fn(|l| std::array::from_fn(|j| from[l][j] + s * (to[l][j] - from[l][j])));
                let qd: LegAngles = std::array::from_fn(|l| std::array::from_fn(|j| sd * (to[l][j] - from[l][j])));
                let qdd: LegAngles = std::array::from_fn(|l| std::array::from_fn(|j| sdd * (to[l][j] - from[l][j])));
                let ff = self.joint_feedforward(&q, &qd, &qdd);
                let cmds = self.joint_commands(&q, &qd, &ff, max_torque);
                if el >= duration {
                    // the next stage's commands, this cycle (a stage lasts longer than a cycle)
                    self.next_stage(t, stage, self.posture);
                    return self.run_state(input, t, dt, diag);
                }
                Ok(cmds)
            }
            Phase::FootMove { t0, duration, from, to, stage } => {
                let el = secs(t, t0);
                let (s, sd, sdd) = quintic(el, duration);
                let lerp = |a: &[f64; 3], b: &[f64; 3], k: f64| std::array::from_fn(|i| a[i] + k * (b[i] - a[i]));
                let pose = Pose { xyz: lerp(&from.xyz, &to.xyz, s), rpy: lerp(&from.rpy, &to.rpy, s) };
                let d = |a: &[f64; 3], b: &[f64; 3], k: f64| Vector3::new(k * (b[0] - a[0]), k * (b[1] - a[1]), k * (b[2] - a[2]));
                let feet = self.footprint.map(|p| FootWorld { position: p, in_contact: true, ..Default::default() });
                let cmds = self.foot_commands(&pose, &feet, &d(&from.xyz, &to.xyz, sd), &d(&from.rpy, &to.rpy, sd), &d(&from.xyz, &to.xyz, sdd), &d(&from.rpy, &to.rpy, sdd), false)?;
                self.posture = pose;
                if el >= duration {
                    self.next_stage(t, stage, to);
                    return self.run_state(input, t, dt, diag);
                }
                Ok(cmds)
            }
            Phase::ControlledStop { since } => {
                if secs(t, since) >= self.p.safety.fault_stop_s {
                    self.phase = Phase::Damping;
                    return self.run_state(input, t, dt, diag);
                }
                // hold still where the servos were sent, then damp; what this controller did
                // not command keeps its own mode (stopped, or the firmware's timeout damping
                // a crashed daemon left: a stop would end it, limp)
                let mut cmds = [Cmd::Query; SERVOS];
                for (i, c) in cmds.iter_mut().enumerate() {
                    if !self.active_at_stop[i] {
                        continue;
                    }
                    let (q, tau) = (self.q_cmd[i], if self.tau_cmd[i].is_finite() { self.tau_cmd[i] } else { 0.0 });
                    *c = if q.is_finite() { Cmd::Hold { q, qd: 0.0, tau, max_torque } } else { Cmd::Damp };
                }
                Ok(self.stop_faulted(input, cmds))
            }
            Phase::Damping => {
                let cmds = std::array::from_fn(|i| if self.active_at_stop[i] { Cmd::Damp } else { Cmd::Query });
                Ok(self.stop_faulted(input, cmds))
            }
        }
    }

    /// Servos seen faulted get a stop (moteus leaves fault mode only through
    /// one), and keep getting it until the fault is cleared.
    fn stop_faulted(&mut self, input: &CycleInput, mut cmds: [Cmd; SERVOS]) -> [Cmd; SERVOS] {
        for (i, (c, s)) in cmds.iter_mut().zip(&input.servos).enumerate() {
            if let Some(st) = s.state
                && (st.mode == Mode::Fault || FAULT_CODES.contains(&st.fault))
            {
                self.faulted[i] = true;
            }
            if self.faulted[i] {
                *c = Cmd::Stop;
            }
        }
        cmds
    }

    /// Holding a joint-space pose, with the feed-forward of the weight on the feet.
    fn hold_commands(&mut self, q: &LegAngles) -> [Cmd; SERVOS] {
        let zero = [[0.0; 3]; LEGS];
        let ff = self.joint_feedforward(q, &zero, &zero);
        self.joint_commands(q, &zero, &ff, self.p.servo.max_torque_nm)
    }

    /// Knees pressing into their stops; the other joints holding where they are.
    fn homing_commands(&self, hold: &LegAngles) -> [Cmd; SERVOS] {
        let mut cmds = self.joint_commands(hold, &[[0.0; 3]; LEGS], &[[0.0; 3]; LEGS], self.p.servo.max_torque_nm);
        for l in 0..LEGS {
            cmds[l * JOINTS_PER_LEG + JointId::Lower.index()] = Cmd::Velocity { qd: self.p.homing.knee_velocity_rad_s[l], max_torque: self.p.homing.max_torque_nm };
        }
        cmds
    }

    /// What homing sets each output to: the knees' stops, the resting pose for the others.
    fn reference_angles(&self) -> LegAngles {
        let mut q = self.p.home;
        for (l, leg) in q.iter_mut().enumerate() {
            leg[JointId::Lower.index()] = self.p.homing.knee_stop_rad[l];
        }
        q
    }

    fn diag_request(&mut self, rezero: bool, clear: bool, next: usize) -> DiagRequest {
        self.diag_seq = self.diag_seq.wrapping_add(1);
        let servo = ServoId::new(if rezero { next } else { next / 2 }).unwrap_or_default();
        let e = self.p.map.get(servo);
        let (l, j) = (e.leg.index(), e.joint.index());
        let turns = |rad: f64| e.direction as f64 * rad / std::f64::consts::TAU;
        let action = if rezero {
            let rad = self.reference_angles()[l][j];
            DiagAction::SetOutput { position_rev: turns(rad) }
        } else {
            let (lo, hi) = if clear { (f64::NAN, f64::NAN) } else { self.p.servo_limits_rev(servo) };
            if next.is_multiple_of(2) { DiagAction::ConfSet { key: ConfKey::PositionMin, value: lo } } else { DiagAction::ConfSet { key: ConfKey::PositionMax, value: hi } }
        };
        DiagRequest { seq: self.diag_seq, servo, action }
    }

    /// The posture one cycle towards the operator's goal at the configured rates,
    /// and the slow correction of the commanded height from the estimated one
    /// (standing and walking alike); returns the posture before.
    fn advance_posture(&mut self, dt: f64) -> Pose {
        let st = &self.p.stand;
        let (lin, ang) = (st.posture_rate_m_s * dt, st.posture_rate_rad_s * dt);
        let before = self.posture;
        let g = self.posture_goal;
        self.posture.xyz[2] = towards(before.xyz[2], g.xyz[2], lin);
        for k in 0..3 {
            self.posture.rpy[k] = towards(before.rpy[k], g.rpy[k], ang);
        }
        if self.est.height_m.is_finite() {
            let e = self.posture.xyz[2] - self.est.height_m;
            self.height_correction_m = (self.height_correction_m + st.height_correction_per_s * e * dt).clamp(-st.height_correction_max_m, st.height_correction_max_m);
        }
        before
    }

    /// Standing: the posture moves towards the operator's goal at the configured
    /// rates; the commanded height is corrected slowly from the estimated one.
    fn standing(&mut self, dt: f64) -> Result<[Cmd; SERVOS], FaultCause> {
        let before = self.advance_posture(dt);
        let v = Vector3::new(0.0, 0.0, (self.posture.xyz[2] - before.xyz[2]) / dt);
        let w = Vector3::new((self.posture.rpy[0] - before.rpy[0]) / dt, (self.posture.rpy[1] - before.rpy[1]) / dt, (self.posture.rpy[2] - before.rpy[2]) / dt);
        let pose = self.commanded_pose();
        let mut feet = self.footprint.map(|p| FootWorld { position: p, in_contact: true, ..Default::default() });
        if let Some(r) = self.recovery.as_mut() {
            r.elapsed += dt;
            if r.elapsed >= r.duration - 1e-9 {
                self.footprint[r.leg] = r.to;
                feet[r.leg].position = r.to;
                self.recovery = None;
            } else {
                let (p, pv, pa) = swing_point(r.from, r.to, r.elapsed / r.duration, self.p.walk.step_height_m, r.duration);
                feet[r.leg] = FootWorld { position: p, velocity: pv, acceleration: pa, in_contact: false };
            }
        }
        self.contacts = feet.map(|f| f.in_contact);
        let cmds = self.foot_commands(&pose, &feet, &v, &w, &Vector3::zeros(), &Vector3::zeros(), true)?;
        self.stability_step(&pose);
        Ok(cmds)
    }

    /// The paper's stability-driven stepping: K_ij (Eq. 7) about every support
    /// edge from the measured gravito-inertial wrench — `−m` × the IMU's specific
    /// force (gravity, pushes and the body's acceleration all in it; gravity alone
    /// without an IMU) through the centre of mass. When the smallest falls below
    /// `walk.step_threshold_k_m`, the weak edge's foot whose lifting leaves the
    /// better support steps out across that edge, by `recovery_step_m` plus the
    /// chassis' speed across the edge × √(h/g) (the capture point's offset).
    fn stability_step(&mut self, pose: &Pose) {
        let rt = self.est.rot.transpose();
        let m = self.body.model.total_mass;
        let g = self.p.gravity_mps2;
        let f = match self.est.specific_force {
            Some(sf) if self.p.imu_available => -m * sf,
            _ => rt * Vector3::new(0.0, 0.0, -m * g),
        };
        let wrench = stack(&self.com.cross(&f), &f);
        let rep = quad_dyn::stability::stability(&self.est.feet, &self.contacts, &wrench, &self.com, &(rt * Vector3::z()));
        let Some(k) = rep.margin else { return };
        self.margin_k = k;
        if !self.p.imu_available || self.est.specific_force.is_none() {
            // gravity alone leans nowhere: nothing measured to step for
            return;
        }
        let wk = self.p.walk;
        if self.recovery.is_some() || self.state != State::Standing || k >= wk.step_threshold_k_m {
            return;
        }
        let (Some(leg), Some(dir)) = (rep.step_leg, rep.step_direction) else { return };
        let across = (rt * self.est.velocity).dot(&dir).max(0.0);
        let h = if self.est.height_m.is_finite() { self.est.height_m } else { pose.xyz[2] };
        let d = (wk.recovery_step_m + across * (h.max(0.0) / g).sqrt()).min(wk.max_step_m);
        // the chassis-frame direction on the ground
        let mut dg = rotation(&pose.rpy) * dir;
        dg.z = 0.0;
        if !(dg.norm() > 1e-6 && d.is_finite() && d >= 0.005) {
            return;
        }
        let from = self.footprint[leg];
        self.recovery = Some(RecoveryStep { leg, from, to: from + dg.normalize() * d, elapsed: 0.0, duration: wk.recovery_swing_s });
        self.lift_offs += 1;
    }

    /// A recovery step in the air lands at once where it was going (a mode change came).
    fn land_recovery_step(&mut self) {
        if let Some(r) = self.recovery.take() {
            self.footprint[r.leg] = r.to;
        }
    }

    /// Walking: the posture (height, roll, pitch, yaw offset) as standing, the
    /// chassis' horizontal motion and the feet from the gait planner. A stop
    /// that has brought the feet home stands, re-basing the ground frame under
    /// the chassis (standing's frame has the chassis over its origin).
    fn walking(&mut self, t: Nanos, dt: f64) -> Result<[Cmd; SERVOS], FaultCause> {
        let before = self.advance_posture(dt);
        // measured: the estimate's velocity in the plan's heading frame (the chassis
        // frame turned back by the posture's yaw: the plan walks the heading, the
        // posture turns the chassis on top of it), and the yaw rate
        let vh = self.in_heading_frame((self.est.rot.transpose() * self.est.velocity).xy());
        let measured = [vh.x, vh.y, self.est.rate.z];
        let com = self.in_heading_frame(self.com.xy());
        let Some(planner) = self.gait.as_mut() else {
            self.state = State::Standing;
            self.phase = Phase::Stand;
            return self.standing(dt);
        };
        // touchdown sensing: each foot's vertical force beyond the plan's, and its
        // height in the ground frame (the settled stance feet's heights plus the
        // legs' measured differences, levelled by the IMU's attitude)
        let (planned, stance) = (planner.feet(), planner.settled());
        let last_load = self.last_foot_force.map(|f| if f[2].is_finite() { f[2] } else { 0.0 });
        let chassis_z = self.walk_chassis_z_m;
        let levelled = attitude_in_plan(&self.est, self.posture.rpy[2] + planner.heading);
        let sense: [FootSense; LEGS] = std::array::from_fn(|l| {
            let (mut sum, mut sum_xy, mut k) = (0.0, nalgebra::Vector2::zeros(), 0.0);
            for o in (0..LEGS).filter(|&o| stance[o] && o != l) {
                sum += planned[o].z + (self.est.rot * (self.est.feet[l] - self.est.feet[o])).z;
                sum_xy += planned[o].xy() + (levelled * (self.est.feet[l] - self.est.feet[o])).xy();
                k += 1.0;
            }
            let xy = if k > 0.0 { sum_xy / k } else { nalgebra::Vector2::repeat(f64::NAN) };
            let velocity = self.est.velocity + self.est.rot * (self.est.rate.cross(&self.est.feet[l]) + self.est.feet_vel[l]);
            // (last cycle's plan: the load the servos were asked for)
            let load_z_n = self.est.foot_force[l].z + if stance[l] || planner.contacts()[l] { last_load[l] } else { 0.0 };
            // no settled foot to measure from (a trot's pair has just landed): from the chassis, where it was sent
            let height_m = if k > 0.0 { sum / k } else { chassis_z + (self.est.rot * self.est.feet[l]).z };
            FootSense { force_z_n: self.est.foot_force[l].z, load_z_n, height_m, velocity_z_mps: velocity.z, xy }
        });
        let counts = (planner.lift_offs, planner.touchdowns_early, planner.touchdowns_late, planner.ground_not_found);
        // the heading held against slipping feet: the IMU's yaw against the plan's,
        // from this cycle's sample only (none: no steering; the first one sets the offset)
        planner.steer_rad_s = 0.0;
        if self.p.imu_available && self.est.specific_force.is_some() {
            let yaw = self.est.rpy().2 - self.posture.rpy[2] - planner.heading_commanded;
            if !self.walk_yaw_offset_rad.is_finite() {
                self.walk_yaw_offset_rad = yaw;
            }
            let err = (yaw - self.walk_yaw_offset_rad + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
            if err.is_finite() {
                planner.steer_rad_s = (-HEADING_HOLD_PER_S * err).clamp(-HEADING_HOLD_MAX_RAD_S, HEADING_HOLD_MAX_RAD_S);
            }
        }
        // a crawl is static: pushed (the measured velocity far off the plan's),
        // it trots at the same command until it has recovered, then crawls again
        // (against last cycle's plan, the crawl's body shift included: a shift is no push)
        let off = (measured[0] - self.walk_plan_velocity[0]).hypot(measured[1] - self.walk_plan_velocity[1]);
        if !planner.stopping() {
            match self.push_trot_s {
                None if planner.gait() == Gait::Crawl && planner.next_gait().is_none() && off > CRAWL_PUSHED_MPS => {
                    planner.command(Gait::Trot, planner.target());
                    // (the capture point's time constant, √(h/g): footfalls that catch the push)
                    let h = if self.est.height_m.is_finite() { self.est.height_m } else { self.posture.xyz[2] };
                    planner.set_placement_gain(self.p.walk.placement_gain_s.max((h.max(0.0) / self.p.gravity_mps2).sqrt()));
                    self.push_trot_s = Some(0.0);
                }
                Some(calm) if off < CRAWL_RECOVERED_MPS => {
                    let calm = calm + dt;
                    self.push_trot_s = Some(calm);
                    if calm >= CRAWL_RECOVERED_S {
                        planner.set_placement_gain(self.p.walk.placement_gain_s);
                        planner.command(Gait::Crawl, planner.target());
                        self.push_trot_s = None;
                    }
                }
                Some(_) => self.push_trot_s = Some(0.0),
                None => {}
            }
        }
        let out = planner.step(dt, measured, com, &sense);
        let (ch, sh) = (out.heading.cos(), out.heading.sin());
        let [vx, vy, _] = out.velocity_world;
        self.walk_plan_velocity = [ch * vx + sh * vy, -sh * vx + ch * vy];
        self.lift_offs += planner.lift_offs - counts.0;
        self.touchdowns_early += planner.touchdowns_early - counts.1;
        self.touchdowns_late += planner.touchdowns_late - counts.2;
        self.ground_not_found += planner.ground_not_found - counts.3;
        // the body follows the ground the feet found (a step up, a step down)
        let terrain_before = self.terrain_z_m;
        self.terrain_z_m += (out.ground_z_m - self.terrain_z_m) * (dt / TERRAIN_FOLLOW_S).min(1.0);
        let mut pose = self.commanded_pose();
        pose.xyz[0] = out.xy.x;
        pose.xyz[1] = out.xy.y;
        pose.xyz[2] += self.terrain_z_m;
        pose.rpy[2] += out.heading;
        self.walk_chassis_z_m = pose.xyz[2];
        let v = Vector3::new(out.velocity_world[0], out.velocity_world[1], (self.posture.xyz[2] - before.xyz[2] + self.terrain_z_m - terrain_before) / dt);
        let w = Vector3::new((self.posture.rpy[0] - before.rpy[0]) / dt, (self.posture.rpy[1] - before.rpy[1]) / dt, (self.posture.rpy[2] - before.rpy[2]) / dt + out.velocity_world[2]);
        self.contacts = out.feet.map(|f| f.in_contact);
        let a = Vector3::new(out.accel_world[0], out.accel_world[1], 0.0);
        let cmds = self.foot_commands(&pose, &out.feet, &v, &w, &a, &Vector3::zeros(), true)?;
        if out.done {
            // standing again: the ground frame moves under the chassis, turned by the heading walked
            let (c, s) = (out.heading.cos(), out.heading.sin());
            // (and raised to the ground the feet stand on)
            for (f, p) in self.footprint.iter_mut().zip(&out.feet) {
                let d = p.position - Vector3::new(out.xy.x, out.xy.y, self.terrain_z_m);
                *f = Vector3::new(c * d.x + s * d.y, -s * d.x + c * d.y, d.z);
            }
            // the ground's attitude the sit-down returns to, in the turned frame (small angles)
            let [r, pi, y] = self.rest_rpy;
            self.rest_rpy = [c * r + s * pi, -s * r + c * pi, y];
            self.posture.xyz[0] = 0.0;
            self.posture.xyz[1] = 0.0;
            self.posture_goal.xyz[0] = 0.0;
            self.posture_goal.xyz[1] = 0.0;
            self.gait = None;
            self.terrain_z_m = 0.0;
            self.contacts = [true; LEGS];
            self.state = State::Standing;
            self.phase = Phase::Stand;
            if std::mem::replace(&mut self.after_walk, AfterWalk::Stand) == AfterWalk::Sit {
                self.start_sit_down(t);
            }
        }
        Ok(cmds)
    }

    /// Balance: the moment (world axes, about the horizontal ones only) that turns
    /// the chassis back to its commanded roll and pitch, from the IMU; none without it.
    fn balance_moment(&self, pose: &Pose, w_cmd: &Vector3<f64>) -> Vector3<f64> {
        let st = &self.p.stand;
        if !self.p.imu_available || self.est.specific_force.is_none() {
            return Vector3::zeros();
        }
        let measured = attitude_in_plan(&self.est, pose.rpy[2]);
        // the attitude error, world axes: the rotation from commanded to measured (small angles)
        let err = rotation(&pose.rpy).transpose() * measured;
        let e = rotation(&pose.rpy) * Vector3::new(err[(2, 1)] - err[(1, 2)], err[(0, 2)] - err[(2, 0)], err[(1, 0)] - err[(0, 1)]) * 0.5;
        let rate = measured * self.est.rate - w_cmd;
        let m = -st.attitude_kp_nm_per_rad * e - st.attitude_kd_nm_s_per_rad * rate;
        if m.iter().all(|x| x.is_finite()) { Vector3::new(m.x, m.y, 0.0) } else { Vector3::zeros() }
    }

    /// Foot-space commands: the chassis at `pose` (ground frame) moving with
    /// the given rates (world linear, Euler-angle rates: small angles), the feet
    /// on the footprint, the weight shared among them (and, with `balance`, the balance moment).
    #[allow(clippy::too_many_arguments)]
    fn foot_commands(&mut self, pose: &Pose, feet: &[FootWorld; LEGS], v: &Vector3<f64>, w: &Vector3<f64>, a: &Vector3<f64>, wd: &Vector3<f64>, balance: bool) -> Result<[Cmd; SERVOS], FaultCause> {
        let rot = rotation(&pose.rpy);
        let rt = rot.transpose();
        let g = self.p.gravity_mps2;
        let weight = Vector3::new(0.0, 0.0, self.body.model.total_mass * g);
        let chassis = ChassisState { pose: Se3::new(rot, Vector3::from(pose.xyz)), twist: stack(w, &(rt * v)), twist_rate: stack(wd, &(rt * a)) };
        // the weight acts at the centre of mass (last cycle's), not at the chassis origin;
        // so does the force that accelerates the body (a crawl's shift: tens of newtons)
        let f = rt * (weight + self.body.model.total_mass * a);
        let mut moment = self.com.cross(&f);
        if balance {
            moment += rt * self.balance_moment(pose, w);
        }
        let input = BodyInput { chassis, feet: *feet, wrench: stack(&moment, &f), gravity_world: Vector3::new(0.0, 0.0, -g) };
        let out = self.body.compute(&input).map_err(|e| match e {
            BodyError::Kinematics(k) => FaultCause::Kinematics { leg: kin_leg(&k) },
            BodyError::NonFinite(what) => FaultCause::NonFinite { what },
        })?;
        self.com = out.centre_of_mass;
        self.static_margin = out.stability.static_margin.unwrap_or(f64::NAN);
        self.margin_k = out.stability.margin.unwrap_or(f64::NAN);
        // leg-frame axes → world
        self.foot_force = out.legs.map(|l| (rot * l.target.ground_force).into());
        let q: LegAngles = out.legs.map(|l| [l.joints.q.x, l.joints.q.y, l.joints.q.z]);
        let qd: LegAngles = out.legs.map(|l| [l.joints.qd.x, l.joints.qd.y, l.joints.qd.z]);
        let tau: LegAngles = out.legs.map(|l| [l.torque.x, l.torque.y, l.torque.z]);
        Ok(self.joint_commands(&q, &qd, &tau, self.p.servo.max_torque_nm))
    }

    /// Feed-forward torques of a joint-space move: the legs' own dynamics and
    /// each foot carrying a quarter of the weight (the robot rests on all four).
    fn joint_feedforward(&mut self, q: &LegAngles, qd: &LegAngles, qdd: &LegAngles) -> LegAngles {
        let rt = self.est.rot.transpose();
        let g = self.p.gravity_mps2;
        let gravity = rt * Vector3::new(0.0, 0.0, -g);
        let force = rt * Vector3::new(0.0, 0.0, self.body.model.total_mass * g / LEGS as f64);
        let base = BaseMotion { twist: Twist::zeros(), twist_rate: Twist::zeros() };
        let mut out = [[0.0; 3]; LEGS];
        for l in 0..LEGS {
            let leg = &self.body.model.legs[l];
            let point = leg.shoulder + leg.fk(&Vector3::from(q[l]));
            let ext = ExternalForce { force, point };
            self.id[l].torques_on_moving_base(&leg.chain, &base, &q[l], &qd[l], &qdd[l], &gravity, Some(&ext), &mut out[l]);
        }
        out
    }

    fn joint_commands(&self, q: &LegAngles, qd: &LegAngles, tau: &LegAngles, max_torque: f64) -> [Cmd; SERVOS] {
        std::array::from_fn(|i| {
            let (l, j) = (i / JOINTS_PER_LEG, i % JOINTS_PER_LEG);
            Cmd::Hold { q: q[l][j], qd: qd[l][j], tau: tau[l][j], max_torque }
        })
    }

    /// The limit stage: every value finite, positions inside the URDF's bounds,
    /// rates, torques and the maximum torque inside the configured limits, the
    /// configured gains, watchdog and servo-side rate limits in every command.
    fn limit(&mut self, cmds: &[Cmd; SERVOS]) -> Result<[ServoCommand; SERVOS], FaultCause> {
        let sp = self.p.servo;
        let mut out = [ServoCommand::Stop; SERVOS];
        let mut q_cmd = [f64::NAN; SERVOS];
        let mut tau_cmd = [f64::NAN; SERVOS];
        for (i, c) in cmds.iter().enumerate() {
            let b = &self.p.bounds[i];
            let base = PositionTarget {
                kp_scale: Some(sp.kp_scale),
                kd_scale: Some(sp.kd_scale),
                watchdog_timeout_s: Some(sp.watchdog_timeout_s),
                velocity_limit_rad_s: Some(b.velocity_rad_s),
                accel_limit_rad_s2: Some(b.accel_rad_s2),
                ..Default::default()
            };
            out[i] = match *c {
                Cmd::Query => ServoCommand::Query,
                Cmd::Stop => ServoCommand::Stop,
                Cmd::Hold { q, qd, tau, max_torque } => {
                    if !(q.is_finite() && qd.is_finite() && tau.is_finite() && max_torque.is_finite()) {
                        return Err(FaultCause::NonFinite { what: "a planned joint command" });
                    }
                    let q = q.clamp(b.lower_rad, b.upper_rad);
                    let tau = tau.clamp(-b.torque_nm, b.torque_nm);
                    q_cmd[i] = q;
                    tau_cmd[i] = tau;
                    ServoCommand::Position(PositionTarget {
                        position_rad: Some(q),
                        velocity_rad_s: Some(qd.clamp(-b.velocity_rad_s, b.velocity_rad_s)),
                        feedforward_torque_nm: Some(tau),
                        max_torque_nm: Some(max_torque.clamp(0.0, b.torque_nm)),
                        ..base
                    })
                }
                Cmd::Velocity { qd, max_torque } => {
                    if !(qd.is_finite() && max_torque.is_finite()) {
                        return Err(FaultCause::NonFinite { what: "a homing command" });
                    }
                    // velocity only: moteus' NaN position
                    ServoCommand::Position(PositionTarget {
                        position_rad: Some(f64::NAN),
                        velocity_rad_s: Some(qd.clamp(-b.velocity_rad_s, b.velocity_rad_s)),
                        feedforward_torque_nm: Some(0.0),
                        max_torque_nm: Some(max_torque.clamp(0.0, b.torque_nm)),
                        ..base
                    })
                }
                Cmd::Damp => ServoCommand::Damp { kd_scale: sp.kd_scale },
            };
        }
        self.q_cmd = q_cmd;
        self.tau_cmd = tau_cmd;
        Ok(out)
    }
}
