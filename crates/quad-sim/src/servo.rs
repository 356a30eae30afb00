//! The physics half of an emulated moteus (the protocol half is
//! [`crate::moteus`]): the position-mode control law, setpoint velocity and
//! acceleration limiting, torque limiting with its limit code, the watchdog,
//! modes, encoder quantisation, bus voltage and temperature, and injected
//! faults. Units are moteus': output revolutions, rev/s, N·m at the output.
//!
//! Control law (moteus position mode): `τ = kp·kp_scale·(p* − p) + kd·kd_scale·(v* − v)
//! + τ_ff + ∫ki`, clipped to the smaller of the commanded maximum torque and
//! the actuator's peak; limiting by the commanded maximum reports fault/limit
//! code 102 (what homing into a hard stop relies on). No command for
//! `servo.default_timeout_s` → timeout mode: zero-velocity damping until a stop.

use crate::moteus::{EmulatedServo, FrameEffects};
use quad_can::Mode;

/// moteus fault / limit codes used here.
pub mod codes {
    /// Limiting to the commanded maximum torque (position mode).
    pub const LIMIT_MAX_TORQUE: i8 = 102;
    /// Limiting to `servo.max_velocity`.
    pub const LIMIT_MAX_VELOCITY: i8 = 96;
    /// Limiting by the supply voltage against the back-EMF (moteus docs: "98 BEMF").
    pub const LIMIT_MAX_VOLTAGE: i8 = 98;
    /// Limiting to `servo.max_current_A`.
    pub const LIMIT_MAX_CURRENT: i8 = 99;
    /// Limiting to the board's power profile or `servo.max_power_W`.
    pub const LIMIT_MAX_POWER: i8 = 97;
    /// The current derated for the board (FET) temperature.
    pub const LIMIT_FET_TEMPERATURE: i8 = 100;
    /// The current derated for the motor temperature.
    pub const LIMIT_MOTOR_TEMPERATURE: i8 = 101;
    /// Current pushing further outside `servopos.position_min/max` derated.
    pub const LIMIT_POSITION_BOUNDS: i8 = 103;
    /// Bus voltage too low.
    pub const UNDER_VOLTAGE: i8 = 40;
    /// Motor driver fault (how a brown-out usually shows).
    pub const MOTOR_DRIVER: i8 = 33;
    /// Bus voltage above `servo.max_voltage`.
    pub const OVER_VOLTAGE: i8 = 34;
    /// Board above `servo.fault_temperature`.
    pub const OVER_TEMPERATURE: i8 = 38;
    /// Control started outside `servopos.position_min/max`.
    pub const START_OUTSIDE_LIMIT: i8 = 39;
    /// A motor_position setting changed while in control.
    pub const CONFIG_CHANGED: i8 = 41;
    /// `servopos.position_min/max` beyond ±32768 rev.
    pub const INVALID_LIMITS: i8 = 48;
    /// A stop position given with a velocity or acceleration limit (`fw/error.h`: kStopPositionDeprecated).
    pub const STOP_POSITION_DEPRECATED: i8 = 45;
}

/// A position command as the firmware prepares it when it arrives
/// (`BldcServoControl::PrepareCommand`, bldc_servo_control.h): the limits
/// resolved against the configuration once, not every cycle.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
struct Prepared {
    /// rev/s and rev/s²; None: no limit.
    velocity_limit: Option<f64>,
    accel_limit: Option<f64>,
    /// The commanded velocity, clamped to the velocity limit (NaN: 0).
    velocity: f64,
    /// The stop position, rev (none: NaN on the wire).
    stop: Option<f64>,
}

/// Parameters of one actuator (from the URDF and the servo's configuration).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActuatorParams {
    /// Peak output torque, N·m (32.3 through the 19:1 gearbox).
    pub peak_torque_nm: f64,
    /// Output counts per revolution of the encoder (motor encoder × gear ratio).
    pub counts_per_rev: f64,
    /// Battery open-circuit voltage and internal resistance (sag under load).
    pub supply_v: f64,
    pub supply_ohm: f64,
    /// Torque constant at the output, N·m/A (for current and heating).
    pub torque_per_amp: f64,
    pub winding_ohm: f64,
    /// Thermal: °C per W at steady state, time constant s, ambient °C.
    pub thermal_c_per_w: f64,
    pub thermal_tau_s: f64,
    pub ambient_c: f64,
    /// Below this bus voltage the firmware reports under-voltage (40, bldc_servo_control.h:
    /// about 4 V); below the gate driver's undervoltage lockout a brown-out shows as a
    /// motor driver fault (33) first. The lockout, 6 V, is the DRV8323's order of magnitude: an estimate.
    pub min_voltage: f64,
    pub driver_uvlo_v: f64,
}

impl ActuatorParams {
    /// The output's no-load speed at `bus_v`, rev/s: the motors' Kv is not published,
    /// so it is estimated from the torque constant (Kv ≈ 8.27 / Kt in rpm/V, Kt at the
    /// motor = torque_per_amp × the gear ratio), which makes the output's no-load speed
    /// 8.27·V / (60·Kt_out), whatever the ratio: 1.79 rev/s (11.3 rad/s) at 22.2 V.
    pub fn no_load_speed_rev_s(&self, bus_v: f64) -> f64 {
        (8.27 * bus_v / (60.0 * self.torque_per_amp)).max(1e-6)
    }

    /// The q axis' back-EMF per output rev/s, V: power-consistent with the torque
    /// constant in moteus' amplitude-invariant dq frame (P = 1.5·v·i, so
    /// 1.5·e·i = τ·ω gives e = 2π·Kt/1.5 per rev/s). At the largest dq voltage
    /// space-vector PWM reaches, V_bus/√3 (`max_dq_voltage`), it leaves no voltage at
    /// the same no-load speed as `no_load_speed_rev_s` (8.27 = 9.549·1.5/√3).
    pub fn bemf_v_per_rev_s(&self) -> f64 {
        std::f64::consts::TAU * self.torque_per_amp / 1.5
    }

    /// The largest dq voltage the bridge applies from `bus_v`, V (space-vector PWM).
    pub fn max_dq_voltage(bus_v: f64) -> f64 {
        bus_v.max(0.0) / 3f64.sqrt()
    }
}

impl Default for ActuatorParams {
    fn default() -> Self {
        ActuatorParams {
            peak_torque_nm: 32.3,
            counts_per_rev: 16384.0 * 19.0,
            supply_v: 22.2,
            supply_ohm: 0.05,
            // ~0.09 N·m/A at the motor × 19
            torque_per_amp: 0.09 * 19.0,
            winding_ohm: 0.1,
            // (1.0 °C/W of the winding's 1.5·R·i²: 1.5 °C/W of R·i², the estimate before)
            thermal_c_per_w: 1.0,
            thermal_tau_s: 120.0,
            ambient_c: 25.0,
            min_voltage: 4.0,
            driver_uvlo_v: 6.0,
        }
    }
}

/// What a frame may ask of this servo (the configured limits, in servo units),
/// for counting violations: a frame outside them is a controller bug the
/// simulator must show, whatever the servo then does with it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameBounds {
    /// Output position range, rev (including the margin).
    pub position_rev: (f64, f64),
    pub velocity_rev_s: f64,
    pub accel_rev_s2: f64,
    pub torque_nm: f64,
}

impl FrameBounds {
    /// From a joint's limits and the servo's direction sign. The position range
    /// widens by the configured margin; rates and torques by 0.1 % (f32 rounding).
    pub fn from_joint(b: &quad_config::JointBounds, direction: f64) -> Self {
        let t = |rad: f64| direction * rad / std::f64::consts::TAU;
        let (a, c) = (t(b.lower_rad - b.margin_rad), t(b.upper_rad + b.margin_rad));
        let (a2, c2) = (t(b.lower_rad + b.margin_rad), t(b.upper_rad - b.margin_rad));
        let lo = a.min(c).min(a2.min(c2));
        let hi = a.max(c).max(a2.max(c2));
        FrameBounds {
            position_rev: (lo, hi),
            velocity_rev_s: b.velocity_rad_s / std::f64::consts::TAU * 1.001,
            accel_rev_s2: b.accel_rad_s2 / std::f64::consts::TAU * 1.001,
            torque_nm: b.torque_nm * 1.001,
        }
    }

    /// Why a position-mode command breaks the bounds, if it does. NaN is allowed
    /// where it has a meaning on the wire: position (velocity only), maximum
    /// torque and the velocity/acceleration limits (the servo's defaults).
    pub fn check(&self, c: &crate::moteus::PositionRegisters) -> Option<String> {
        let f = |v: f32| v as f64;
        let (lo, hi) = self.position_rev;
        if !c.position.is_nan() && !(lo..=hi).contains(&f(c.position)) {
            return Some(format!("position {} rev outside [{lo:.4}, {hi:.4}]", c.position));
        }
        for (name, v, max) in [("velocity", c.velocity, self.velocity_rev_s), ("feedforward torque", c.feedforward_torque, self.torque_nm)] {
            if f(v).is_nan() || f(v).abs() > max {
                return Some(format!("{name} {v} beyond ±{max:.4}"));
            }
        }
        if !c.maximum_torque.is_nan() && !(0.0..=self.torque_nm).contains(&f(c.maximum_torque)) {
            return Some(format!("maximum torque {} outside [0, {:.4}]", c.maximum_torque, self.torque_nm));
        }
        for (name, v) in [("kp_scale", c.kp_scale), ("kd_scale", c.kd_scale)] {
            if !(0.0..=1.0).contains(&v) {
                return Some(format!("{name} {v} outside [0, 1]"));
            }
        }
        if !(c.watchdog_timeout.is_finite() && c.watchdog_timeout >= 0.0) {
            return Some(format!("watchdog timeout {} (NaN would disable the watchdog)", c.watchdog_timeout));
        }
        if !c.velocity_limit.is_nan() && (c.velocity_limit <= 0.0 || f(c.velocity_limit) > self.velocity_rev_s) {
            return Some(format!("velocity limit {} outside (0, {:.4}]", c.velocity_limit, self.velocity_rev_s));
        }
        if !c.accel_limit.is_nan() && (c.accel_limit <= 0.0 || f(c.accel_limit) > self.accel_rev_s2) {
            return Some(format!("acceleration limit {} outside (0, {:.4}]", c.accel_limit, self.accel_rev_s2));
        }
        if !c.stop_position.is_nan() {
            return Some(format!("stop position {} (not used by this controller)", c.stop_position));
        }
        None
    }
}

/// An injected fault.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct InjectedFault {
    /// Report this fault code and go to fault mode (no torque).
    pub fault_code: Option<i8>,
    /// Supply voltage overridden (brown-out).
    pub supply_v: Option<f64>,
    /// The joint is jammed (the plant holds it; the servo keeps trying).
    pub stuck: bool,
    /// The servo is off the bus: it neither acts on frames nor answers.
    pub silent: bool,
}

/// One emulated moteus: protocol registers plus physics state.
#[derive(Debug, Clone)]
pub struct SimServo {
    pub registers: EmulatedServo,
    pub params: ActuatorParams,
    pub fault: InjectedFault,
    /// Output position offset: reported = true + offset. Set at power-up (the
    /// first step) as the firmware latches it, and by every re-zero.
    pub offset_rev: f64,
    /// Whether the first step has latched the power-up position.
    powered_up: bool,
    /// The position command as prepared on arrival.
    prepared: Prepared,
    /// Entering control from stopped: since when, and the mode it goes to (the
    /// firmware passes through enabling and calibration, modes 2–4, with no torque).
    entering: Option<(u64, Mode)>,
    /// Setpoint trajectory state (velocity/accel limited).
    setpoint_pos: f64,
    setpoint_vel: f64,
    /// A commanded position still to be reached (consumed on arrival, as moteus does).
    target: Option<f64>,
    /// A command received ahead of the physics: applied when the physics reaches its time.
    pending: Option<(u64, crate::moteus::PositionRegisters, Mode)>,
    integral: f64,
    last_command_ns: Option<u64>,
    /// When the servo last entered a mode it drives (after enabling), ns.
    entered_ns: u64,
    /// The torque the servo applies this step, N·m (for the plant).
    pub torque_nm: f64,
    temperature_c: f64,
    /// Bounds frames are checked against (none: not checked).
    pub bounds: Option<FrameBounds>,
    /// Frames that broke the bounds, and the first one (arrival ns, what).
    pub violations: u64,
    pub first_violation: Option<(u64, String)>,
}

/// The commanded maximum torque's strict clamp (and the actuator's peak), code 102
/// when the commanded one binds (bldc_servo_control.h).
fn limit_to_max_torque(tau: f64, maximum_torque: f32, peak_nm: f64, fault_code: &mut i8) -> f64 {
    let cmd_max = if maximum_torque.is_finite() { maximum_torque as f64 } else { f64::INFINITY };
    let limit = cmd_max.min(peak_nm);
    if tau.abs() <= limit {
        return tau;
    }
    if cmd_max <= peak_nm {
        *fault_code = codes::LIMIT_MAX_TORQUE;
    }
    tau.signum() * limit
}

/// The position integrator: `increment` added, clamped to ±ilimit·ilimit_scale
/// (pid.h; no anti-windup against the torque limit), never non-finite.
fn integrate(integral: &mut f64, increment: f64, ilimit: f64, ilimit_scale: f32) {
    let scale = if ilimit_scale.is_finite() { (ilimit_scale as f64).max(0.0) } else { 1.0 };
    let bound = ilimit * scale;
    let bound = if bound.is_nan() { 0.0 } else { bound };
    let next = *integral + increment;
    *integral = if next.is_finite() { next.clamp(-bound, bound) } else { 0.0 };
}

/// A configuration value, or `default` when it is unset (NaN).
fn or_default(v: f64, default: f64) -> f64 {
    if v.is_nan() { default } else { v }
}

/// The setpoint saturated at `servopos.position_min/max` (bldc_servo_position.h):
/// true when it was (its velocity is then 0).
fn saturate_setpoint(pos: &mut f64, vel: &mut f64, min: f64, max: f64) -> bool {
    let bound = |b: f64, none: f64| if b.is_finite() { b } else { none };
    let held = pos.max(bound(min, f64::NEG_INFINITY)).min(bound(max, f64::INFINITY));
    let hit = held != *pos;
    if hit {
        (*pos, *vel) = (held, 0.0);
    }
    hit
}

/// Whether the bridge drives the motor in `mode` (the modes a command enters, and
/// the timeout that follows them).
fn drives(mode: Mode) -> bool {
    use Mode::*;
    matches!(mode, Pwm | Voltage | VoltageFoc | VoltageDq | Current | Position | Timeout | ZeroVelocity | StayWithin | MeasureInd | Brake)
}

/// A register value, 0 when it is not finite (what the plant is given: never NaN).
fn finite_or_zero(v: f32) -> f64 {
    if v.is_finite() { v as f64 } else { 0.0 }
}

/// What a mode asks of the bridge.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Drive {
    /// No output (the bridge off).
    Off,
    /// The current loop: q and d currents, A, through its limits (ISR_DoCurrent).
    Current { q_a: f64, d_a: f64 },
    /// A dq voltage, V, straight to the bridge (the voltage modes; brake is 0, 0).
    Voltage { d_v: f64, q_v: f64 },
}

/// The current loop's limits, each writing its code over the earlier ones when it
/// binds, in the order of bldc_servo_control.h `ISR_DoCurrent`: the servopos bounds
/// (`limit_q_current`, 103), `servo.max_velocity` (`limit_q_velocity`, 96 in the
/// derate band, 99 at it), the temperature-derated `servo.max_current_A`
/// (`limit_either_current`, 100/101 when derating, else 99), then the power (97).
/// Currents in A, position rev, velocity rev/s.
#[derive(Debug, Clone, Copy, PartialEq)]
struct CurrentLimits {
    position_min: f64,
    position_max: f64,
    position_derate: f64,
    max_velocity: f64,
    velocity_derate: f64,
    max_current_a: f64,
    /// `servo.max_current_A` derated for temperature, and the code it reports.
    temperature_limit_a: f64,
    temperature_code: i8,
    max_power_w: f64,
}

impl CurrentLimits {
    /// (q, d) currents after the limits, and the limit code.
    fn apply(&self, q_a: f64, d_a: f64, code: i8, position: f64, velocity: f64, p: &ActuatorParams) -> (f64, f64, i8) {
        // the q axis' chain has its own code; the d axis' counts only when q's has none
        let mut q_code = 0;
        let mut q = q_a;
        // outside a servopos bound, current pushing further out tapers to zero over servo.position_derate
        let derate = self.position_derate.max(1e-9);
        if self.position_max.is_finite() && position > self.position_max && q > 0.0 {
            q *= (1.0 - (position - self.position_max) / derate).max(0.0);
            q_code = codes::LIMIT_POSITION_BOUNDS;
        } else if self.position_min.is_finite() && position < self.position_min && q < 0.0 {
            q *= (1.0 - (self.position_min - position) / derate).max(0.0);
            q_code = codes::LIMIT_POSITION_BOUNDS;
        }
        // beyond servo.max_velocity, current that speeds it up tapers to zero over servo.max_velocity_derate
        if velocity.abs() >= self.max_velocity && velocity * q >= 0.0 {
            let fraction = 1.0 - (velocity.abs() - self.max_velocity) / self.velocity_derate.max(1e-9);
            let cap = (fraction * self.max_current_a).max(0.0);
            if q.abs() > cap {
                q = q.signum() * cap;
                q_code = if fraction < 1.0 { codes::LIMIT_MAX_VELOCITY } else { codes::LIMIT_MAX_CURRENT };
            }
        }
        // the current limit, derated for temperature, on both axes
        let cap = self.temperature_limit_a;
        let mut d = d_a;
        if q.abs() > cap {
            q_code = self.temperature_code;
        }
        let d_code = if d.abs() > cap { self.temperature_code } else { 0 };
        q = q.clamp(-cap, cap);
        d = d.clamp(-cap, cap);
        let mut chain = if q_code != 0 { q_code } else { d_code };
        // the power, 1.5·(v_d·i_d + v_q·i_q) in moteus' dq frame (the winding's loss
        // and the mechanical power): at the limit or over it, both currents scaled by
        // limit / power, as the firmware scales them; a limit of 0 allows none
        let power = 1.5 * (q * q + d * d) * p.winding_ohm + q * p.torque_per_amp * velocity * std::f64::consts::TAU;
        if self.max_power_w <= 0.0 {
            (q, d, chain) = (0.0, 0.0, codes::LIMIT_MAX_POWER);
        } else if power.abs() >= self.max_power_w {
            let scale = self.max_power_w / power.abs();
            q *= scale;
            d *= scale;
            chain = codes::LIMIT_MAX_POWER;
        }
        // (a code from the current loop over the mode's, 102)
        (q, d, if chain != 0 { chain } else { code })
    }
}

/// The board's power profile (moteus r4, moteus_hw.cc): 900 W up to 30 V, falling
/// linearly to 400 W at 38 V; `servo.max_power_W` lowers it, and replaces it with
/// `servo.override_board_max_power` (bldc_servo.cc).
fn max_power_w(bus_v: f64, configured_w: f64, override_board: bool) -> f64 {
    if override_board && configured_w.is_finite() {
        return configured_w.max(0.0);
    }
    let board = (900.0 + (bus_v - 30.0) * (400.0 - 900.0) / (38.0 - 30.0)).clamp(400.0, 900.0);
    if configured_w.is_finite() { configured_w.max(0.0).min(board) } else { board }
}

impl SimServo {
    pub fn new(id: u8, params: ActuatorParams) -> Self {
        // (its configuration starts at the emulation's defaults, `moteus::CONFIG`)
        let mut registers = EmulatedServo::new(id);
        registers.telemetry.voltage = params.supply_v as f32;
        registers.telemetry.temperature = params.ambient_c as f32;
        SimServo {
            registers,
            params,
            fault: InjectedFault::default(),
            offset_rev: 0.0,
            powered_up: false,
            entering: None,
            prepared: Prepared::default(),
            setpoint_pos: 0.0,
            setpoint_vel: 0.0,
            target: None,
            pending: None,
            integral: 0.0,
            last_command_ns: None,
            torque_nm: 0.0,
            temperature_c: params.ambient_c,
            entered_ns: 0,
            bounds: None,
            violations: 0,
            first_violation: None,
        }
    }

    pub fn id(&self) -> u8 {
        self.registers.id
    }

    /// A re-zero as the firmware does it (board_debug.cc, motor_position.h): the
    /// reading shifts, the true output does not; the setpoint shifts with it.
    fn rezero(&mut self, r: crate::moteus::Rezero) {
        use crate::moteus::Rezero;
        let reading = self.registers.telemetry.position as f64;
        let true_pos = reading - self.offset_rev;
        let turn = or_default(self.registers.settings.rotor_to_output_ratio, 1.0 / 19.0).abs();
        let sign = or_default(self.registers.settings.output_sign, 1.0).signum();
        let offset = or_default(self.registers.settings.output_offset, 0.0);
        // what the rotor's encoder knows (the output modulo a rotor turn) plus the
        // configured offset; nearest x among the readings whole rotor turns from it
        let nearest = |x: f64, base: f64| base + ((x - base) / turn).round() * turn;
        if r == Rezero::Relatch {
            // the encoder's configuration changed: the reading is latched again modulo a rotor
            // turn with the new offset, and the output is relative again (home state 1)
            let latched = true_pos + offset * sign;
            let latched = latched - (latched / turn).round() * turn;
            self.offset_rev = latched - true_pos;
            self.registers.telemetry.position = latched as f32;
            self.setpoint_pos += latched - reading;
            self.registers.telemetry.home_state = 1;
            return;
        }
        let new_reading = match r {
            Rezero::Relatch => unreachable!("handled above"),
            Rezero::Exact(x) => x,
            Rezero::Nearest(x) => nearest(x, true_pos + offset * sign),
            Rezero::CfgSetOutput(x) => {
                // offset 0, nearest x, then the offset takes the rest of the error
                let without = nearest(x, true_pos);
                self.registers.set_config("motor_position.output.offset", (x - without) * sign);
                x
            }
        };
        let d = new_reading - reading;
        self.offset_rev = new_reading - true_pos;
        self.registers.telemetry.position = new_reading as f32;
        self.setpoint_pos += d;
        if let Some(t) = self.target.as_mut() {
            *t += d;
        }
        if let Some(sp) = self.prepared.stop.as_mut() {
            *sp += d;
        }
        // (a command already received, not yet applied, was meant in the old frame; NaN stays NaN)
        if let Some((_, cmd, _)) = self.pending.as_mut() {
            cmd.position += d as f32;
            cmd.stop_position += d as f32;
        }
        self.registers.telemetry.home_state = 2;
    }

    /// As homing leaves a servo: its output re-zeroed to the true angle (plus
    /// `motor_position.output.offset`), home state 2 — the robot homed, kept
    /// powered and lifted onto the stand (`quadd sim serve --homed`). Powered up
    /// here if it was not yet.
    pub fn rezero_to_truth(&mut self) {
        let new = or_default(self.registers.settings.output_offset, 0.0);
        let d = new - self.offset_rev;
        self.offset_rev = new;
        self.powered_up = true;
        self.registers.telemetry.position += d as f32;
        self.setpoint_pos += d;
        self.registers.telemetry.home_state = 2;
    }

    /// A frame arrived at `now_ns`: protocol first, then what it means for the physics.
    pub fn on_frame(&mut self, frame: &quad_can::CanFdFrame, now_ns: u64) -> Option<quad_can::CanFdFrame> {
        if self.fault.silent {
            return None;
        }
        let mut fx = FrameEffects::default();
        let before = self.registers.command;
        let mode_before = self.registers.telemetry.mode;
        let req = self.registers.receive(frame, &mut fx);
        // the console stopped or faulted it (`d stop`, fault 41): at once, whatever was under way
        let m = self.registers.telemetry.mode;
        if m != mode_before && matches!(m, Mode::Stopped | Mode::Fault) {
            self.entering = None;
            if fx.commanded_mode.is_none() {
                self.pending = None;
            }
        }
        let broken = match (fx.commanded_mode, &self.bounds) {
            (Some(Mode::Position), Some(b)) => b.check(&self.registers.command),
            (Some(Mode::ZeroVelocity), Some(_)) => {
                let k = self.registers.command.kd_scale;
                (!(0.0..=1.0).contains(&k)).then(|| format!("zero-velocity kd_scale {k} outside [0, 1]"))
            }
            _ => None,
        };
        if let Some(what) = broken {
            self.violations += 1;
            if self.first_violation.is_none() {
                self.first_violation = Some((now_ns, format!("servo {}: {what}", self.registers.id)));
            }
        }
        if let Some(mode) = fx.commanded_mode {
            // the command acts from its arrival: the physics applies it when it gets there
            let command = self.registers.command;
            self.registers.command = before;
            // one still waiting is superseded by this one, but acted on first (its watchdog
            // reload, its enabling's start): the firmware took it on arrival, and dropping it
            // would starve the watchdog whenever commands come faster than physics steps
            if let Some((at, earlier, m)) = self.pending.take() {
                self.registers.command = earlier;
                self.command(m, at);
            }
            self.pending = Some((now_ns, command, mode));
        }
        if let Some(r) = self.registers.pending_rezero.take() {
            self.rezero(r);
        }
        req.map(|r| self.registers.reply(&r))
    }

    /// Fault 48 (servo-side limits beyond ±32768 rev) or 39 (the output outside them),
    /// as the firmware checks on every change into position control (bldc_servo.cc).
    fn position_entry_fault(&self) -> Option<i8> {
        let (lo, hi) = (self.registers.settings.position_min, self.registers.settings.position_max);
        let p = self.registers.telemetry.position as f64;
        if lo.abs() > 32768.0 || hi.abs() > 32768.0 {
            Some(codes::INVALID_LIMITS)
        } else if (lo.is_finite() && p < lo) || (hi.is_finite() && p > hi) {
            Some(codes::START_OUTSIDE_LIMIT)
        } else {
            None
        }
    }

    /// Enters `mode` from another active mode or at the end of enabling: position
    /// control checks its limits and takes its setpoint from the output, as the
    /// firmware clears the position loop on a mode change.
    fn enter(&mut self, mode: Mode, now_ns: u64) {
        if matches!(mode, Mode::Position | Mode::StayWithin)
            && let Some(code) = self.position_entry_fault()
        {
            (self.registers.telemetry.mode, self.registers.telemetry.fault) = (Mode::Fault, code);
            self.target = None;
            return;
        }
        if self.registers.telemetry.mode != mode {
            self.entered_ns = now_ns;
            self.setpoint_pos = self.registers.telemetry.position as f64;
            self.setpoint_vel = 0.0;
            self.integral = 0.0;
        }
        self.registers.telemetry.mode = mode;
    }

    fn command(&mut self, mode: Mode, now_ns: u64) {
        let c = self.registers.command;
        let prepared = Self::prepare(&self.registers, &c);
        let faulted = self.registers.telemetry.mode == Mode::Fault || self.fault.fault_code.is_some();
        match mode {
            Mode::Stopped => {
                // a stop clears faults and timeouts
                let t = &mut self.registers.telemetry;
                t.mode = Mode::Stopped;
                t.fault = 0;
                self.last_command_ns = None;
                self.entering = None;
            }
            Mode::Pwm | Mode::Voltage | Mode::VoltageFoc | Mode::VoltageDq | Mode::Current | Mode::Position | Mode::ZeroVelocity | Mode::StayWithin | Mode::MeasureInd | Mode::Brake if !faulted => {
                let current = self.registers.telemetry.mode;
                let active = drives(current);
                self.target = (mode == Mode::Position && c.position.is_finite()).then_some(c.position as f64);
                self.last_command_ns = Some(now_ns);
                if mode == Mode::Position {
                    let mut p = prepared;
                    // a stop position with any limit: no valid use, the firmware faults (bldc_servo_control.h PrepareCommand)
                    if p.stop.is_some() && (p.velocity_limit.is_some() || p.accel_limit.is_some()) {
                        let t = &mut self.registers.telemetry;
                        (t.mode, t.fault) = (Mode::Fault, codes::STOP_POSITION_DEPRECATED);
                        self.target = None;
                        self.entering = None;
                        return;
                    }
                    // no position, a stop and a velocity: the velocity's sign moves towards the stop
                    if let Some(sp) = p.stop
                        && self.target.is_none()
                        && p.velocity != 0.0
                    {
                        p.velocity = p.velocity.abs() * if sp > self.registers.telemetry.position as f64 { 1.0 } else { -1.0 };
                    }
                    self.prepared = p;
                }
                if let Some((since, _)) = self.entering {
                    // still enabling: the mode it ends in is the latest commanded
                    self.entering = Some((since, mode));
                } else if !active {
                    // from stopped: enabling and calibration first (modes 2–4, no torque)
                    self.entering = Some((now_ns, mode));
                    self.registers.telemetry.mode = Mode::Enabling;
                } else if current != Mode::Timeout {
                    // (only a stop leaves a timeout)
                    self.enter(mode, now_ns);
                }
            }
            _ => {}
        }
    }

    /// Resolves a position command's limits as the firmware does on arrival:
    /// NaN takes `servo.default_velocity_limit` / `default_accel_limit`, a
    /// negative value means no limit, 0 is a limit; with either limit in force
    /// the velocity limit is at most `servo.max_velocity` (and is that when only
    /// an acceleration limit is given); the commanded velocity is clamped to it.
    fn prepare(r: &EmulatedServo, c: &crate::moteus::PositionRegisters) -> Prepared {
        let st = &r.settings;
        let resolve = |v: f32, default: f64| {
            let v = v as f64;
            if v.is_nan() {
                default
            } else if v < 0.0 {
                f64::NAN
            } else {
                v
            }
        };
        let (mut vlim, alim) = (resolve(c.velocity_limit, st.default_velocity_limit), resolve(c.accel_limit, st.default_accel_limit));
        // (a negative default is no limit too)
        let (mut vlim_s, alim_s) = (vlim.is_finite() && vlim >= 0.0, alim.is_finite() && alim >= 0.0);
        if vlim_s || alim_s {
            // (a negative maximum from a hostile client is none: never a panic)
            let max_velocity = or_default(r.settings.max_velocity, 10.0).max(0.0);
            vlim = if vlim_s { vlim.min(max_velocity) } else { max_velocity };
            vlim_s = true;
        }
        let mut velocity = if c.velocity.is_finite() { c.velocity as f64 } else { 0.0 };
        if vlim_s {
            velocity = velocity.clamp(-vlim.max(0.0), vlim.max(0.0));
        }
        Prepared { velocity_limit: vlim_s.then_some(vlim), accel_limit: alim_s.then_some(alim), velocity, stop: c.stop_position.is_finite().then_some(c.stop_position as f64) }
    }

    /// Advances the servo by `dt` at time `now_ns` given the measured output
    /// position (rev, true, before the encoder) and velocity (rev/s); sets
    /// [`SimServo::torque_nm`] for the plant and updates the telemetry.
    pub fn step(&mut self, now_ns: u64, dt: f64, true_pos_rev: f64, vel_rev_s: f64) {
        if let Some((at, cmd, mode)) = self.pending
            && at <= now_ns
        {
            self.pending = None;
            self.registers.command = cmd;
            self.command(mode, at);
        }
        let p = self.params;
        if !self.powered_up {
            // moteus latches its output position at power-up from the rotor's absolute
            // encoder, which knows the output only modulo one rotor turn: the true angle
            // (plus `motor_position.output.offset`) wrapped into ±half a rotor turn at the
            // output (motor_position.h), home state 1 until a re-zero (moteus_controller.cc)
            let turn = or_default(self.registers.settings.rotor_to_output_ratio, 1.0 / 19.0).abs();
            let cfg_offset = or_default(self.registers.settings.output_offset, 0.0);
            let raw = true_pos_rev + cfg_offset;
            let latched = raw - (raw / turn).round() * turn;
            self.offset_rev = latched - true_pos_rev;
            self.registers.telemetry.home_state = 1;
            self.powered_up = true;
        }
        let kp = or_default(self.registers.settings.kp, 150.0);
        let ki = or_default(self.registers.settings.ki, 0.0);
        let kd = or_default(self.registers.settings.kd, 10.0);
        let ilimit = or_default(self.registers.settings.ilimit, 0.0).max(0.0);
        // `servo.default_timeout_s = nan` disables the watchdog (moteus: bldc_servo.cc)
        let timeout_s = match self.registers.settings.default_timeout_s {
            v if v.is_nan() => f64::INFINITY,
            v => v,
        };
        // what a timeout does and how hard: servo.timeout_mode (12 zero velocity, 0 stop,
        // 10 hold position, 15 brake) and servo.timeout_max_torque_Nm (default 5 N·m)
        let timeout_mode = self.registers.settings.timeout_action();
        let timeout_max = or_default(self.registers.settings.timeout_max_torque_nm, 5.0).max(0.0);
        let max_velocity = or_default(self.registers.settings.max_velocity, 10.0).max(0.0);
        let (servo_min, servo_max) = (self.registers.settings.position_min, self.registers.settings.position_max);

        let max_voltage = or_default(self.registers.settings.max_voltage, 54.0);
        let fault_temperature = or_default(self.registers.settings.fault_temperature, 75.0);
        let velocity_derate = or_default(self.registers.settings.max_velocity_derate, 2.0).max(1e-6);
        let max_current_a = self.registers.settings.max_current_a;
        let st = self.registers.settings;
        // a motor thermistor only when configured (servo.enable_motor_temperature);
        // the model has one thermal node, the windings, read as both temperatures
        let motor_fault_temperature = if st.enable_motor_temperature { st.motor_fault_temperature } else { f64::NAN };
        let supply = self.fault.supply_v.unwrap_or(p.supply_v);
        let c = self.registers.command;
        // encoder: quantised, with the output offset
        let pos = ((true_pos_rev + self.offset_rev) * p.counts_per_rev).round() / p.counts_per_rev;
        // enabling, calibrating, calibration complete: 1 ms each (an estimate: the
        // firmware's time is not published), no torque; then the commanded mode, its
        // setpoint starting where the output is
        if let Some((since, mode)) = self.entering {
            let el = now_ns.saturating_sub(since);
            self.registers.telemetry.mode = match el {
                0..1_000_000 => Mode::Enabling,
                1_000_000..2_000_000 => Mode::Calibrating,
                _ => Mode::CalibrationComplete,
            };
            if el >= 3_000_000 {
                self.entering = None;
                self.registers.telemetry.position = pos as f32;
                self.enter(mode, now_ns);
            }
        }
        let t = &mut self.registers.telemetry;
        let controlling = !matches!(t.mode, Mode::Stopped | Mode::Fault);
        let hard_fault = if let Some(code) = self.fault.fault_code {
            Some(code)
        } else if !controlling {
            None
        } else if supply < p.min_voltage {
            Some(codes::UNDER_VOLTAGE)
        } else if supply < p.driver_uvlo_v {
            Some(codes::MOTOR_DRIVER)
        } else if supply > max_voltage {
            Some(codes::OVER_VOLTAGE)
        } else if self.temperature_c > fault_temperature || self.temperature_c > motor_fault_temperature {
            Some(codes::OVER_TEMPERATURE)
        } else {
            None
        };
        if let Some(code) = hard_fault {
            t.mode = Mode::Fault;
            t.fault = code;
            self.entering = None;
        }
        // watchdog: only position and stay-within modes time out (not zero velocity)
        if matches!(t.mode, Mode::Position | Mode::StayWithin) {
            // register 0x027: 0 → servo.default_timeout_s, NaN → no watchdog
            let timeout = if c.watchdog_timeout.is_nan() {
                f64::INFINITY
            } else if c.watchdog_timeout > 0.0 {
                c.watchdog_timeout as f64
            } else if c.watchdog_timeout < 0.0 {
                // (a negative timeout has already passed)
                1e-12
            } else {
                timeout_s
            };
            if let Some(last) = self.last_command_ns
                && timeout.is_finite()
                && timeout > 0.0
                && (now_ns.saturating_sub(last)) as f64 * 1e-9 > timeout
            {
                t.mode = Mode::Timeout;
            }
        }
        let mut fault_code: i8 = if t.mode == Mode::Fault { t.fault } else { 0 };
        // servo.max_current_A derated over servo.temperature_margin below the fault
        // temperature, towards servo.derate_current_A there (limit_either_current);
        // the motor's the same when its thermistor and fault temperature are set
        let max_current = or_default(max_current_a, 100.0).max(0.0);
        let margin = |m: f64| or_default(m, 20.0).max(1e-6);
        let mut fraction = (self.temperature_c - (fault_temperature - margin(st.temperature_margin))) / margin(st.temperature_margin);
        let mut temperature_code = if fraction > 0.0 { codes::LIMIT_FET_TEMPERATURE } else { codes::LIMIT_MAX_CURRENT };
        if motor_fault_temperature.is_finite() {
            let motor = (self.temperature_c - (motor_fault_temperature - margin(st.motor_temperature_margin))) / margin(st.motor_temperature_margin);
            if motor > fraction {
                (fraction, temperature_code) = (motor, codes::LIMIT_MOTOR_TEMPERATURE);
            }
        }
        let derated = (fraction * (or_default(st.derate_current_a, -20.0) - max_current) + max_current).max(0.0);
        let limits = CurrentLimits {
            position_min: servo_min,
            position_max: servo_max,
            position_derate: or_default(st.position_derate, 0.02),
            max_velocity,
            velocity_derate,
            max_current_a: max_current,
            temperature_limit_a: max_current.min(derated),
            temperature_code,
            max_power_w: max_power_w(supply, st.max_power_w, st.override_board_max_power),
        };
        let drive = match t.mode {
            Mode::Position => {
                let Prepared { velocity_limit: vlim, accel_limit: alim, velocity: vcmd, stop } = self.prepared;
                let max_dv = alim.map_or(f64::INFINITY, |a| a * dt);
                match self.target {
                    // unlimited: the setpoint jumps to the command, then moves at its velocity
                    Some(tp) if vlim.is_none() && alim.is_none() => {
                        self.setpoint_pos = tp;
                        self.setpoint_vel = vcmd;
                        self.target = None;
                    }
                    // limited: the target moves on at the commanded velocity (position +
                    // velocity·t, bldc_servo_position.h); the setpoint closes on it within the
                    // limits, arriving at the commanded velocity, and only then is the
                    // trajectory complete
                    Some(tp) => {
                        let err = tp - self.setpoint_pos;
                        let vmax = vlim.unwrap_or(f64::INFINITY);
                        // the fastest closing speed (relative to the target) that can still stop relative to it in time
                        let close = alim.map_or(f64::INFINITY, |a| (2.0 * a * err.abs()).sqrt());
                        let v_des = if err == 0.0 { vcmd } else { (vcmd + err.signum() * close).clamp(-vmax, vmax) };
                        let before = self.setpoint_vel;
                        self.setpoint_vel += (v_des - self.setpoint_vel).clamp(-max_dv, max_dv);
                        let closing = (self.setpoint_vel - vcmd) * dt;
                        let next_target = tp + vcmd * dt;
                        let arrives = err == 0.0 || (err > 0.0 && closing >= err) || (err < 0.0 && closing <= err);
                        // (arriving sets the commanded velocity: within one step's acceleration of the last)
                        if arrives && (before - vcmd).abs() <= max_dv.max(1e-12) {
                            self.setpoint_pos = next_target;
                            self.setpoint_vel = vcmd;
                            self.target = None;
                        } else {
                            self.setpoint_pos += self.setpoint_vel * dt;
                            self.target = Some(next_target);
                        }
                    }
                    // no position to reach (NaN, or reached): follow the commanded velocity
                    None => {
                        self.setpoint_vel += (vcmd - self.setpoint_vel).clamp(-max_dv, max_dv);
                        self.setpoint_pos += self.setpoint_vel * dt;
                    }
                }
                // the setpoint saturates at servopos.position_min/max, and a stop position
                // holds it once it would move on past (bldc_servo_position.h): velocity 0 there
                let mut hit_limit = saturate_setpoint(&mut self.setpoint_pos, &mut self.setpoint_vel, servo_min, servo_max);
                if let Some(sp) = stop
                    && (self.setpoint_pos - sp).signum() * self.setpoint_vel > 0.0
                    && self.setpoint_pos != sp
                {
                    self.setpoint_pos = sp;
                    self.target = None;
                    self.prepared.velocity = 0.0;
                    hit_limit = true;
                }
                if hit_limit {
                    self.setpoint_vel = 0.0;
                }
                let v_ref = self.setpoint_vel;
                let e = self.setpoint_pos - pos;
                integrate(&mut self.integral, ki * e * dt, ilimit, c.ilimit_scale);
                let ff = if c.feedforward_torque.is_finite() { c.feedforward_torque as f64 } else { 0.0 };
                let kps = if c.kp_scale.is_finite() { c.kp_scale as f64 } else { 1.0 };
                let kds = if c.kd_scale.is_finite() { c.kd_scale as f64 } else { 1.0 };
                let tau = kp * kps * e + kd * kds * (v_ref - vel_rev_s) + ff + self.integral;
                let tau = limit_to_max_torque(tau, c.maximum_torque, p.peak_torque_nm, &mut fault_code);
                Drive::Current { q_a: tau / p.torque_per_amp, d_a: 0.0 }
            }
            // damping −kd·kd_scale·v with the last command's kd_scale, capped at
            // servo.timeout_max_torque_Nm (code 102 when it binds): zero-velocity mode, and
            // timeout mode as servo.timeout_mode selects (bldc_servo_control.h)
            Mode::ZeroVelocity | Mode::Timeout => {
                let kds = if c.kd_scale.is_finite() { c.kd_scale as f64 } else { 1.0 };
                let damp = -kd * kds * vel_rev_s;
                match (t.mode, timeout_mode) {
                    (Mode::Timeout, 0) => Drive::Off,
                    // decelerate and hold (ISR_DoPositionTimeout): position control to
                    // velocity 0 at servo.default_accel_limit, the gains unscaled, the
                    // command's default maximum torque (100 N·m), not the timeout's cap
                    (Mode::Timeout, 10) => {
                        let a = st.default_accel_limit;
                        let max_dv = if a.is_finite() && a >= 0.0 { a * dt } else { f64::INFINITY };
                        self.setpoint_vel -= self.setpoint_vel.clamp(-max_dv, max_dv);
                        self.setpoint_pos += self.setpoint_vel * dt;
                        saturate_setpoint(&mut self.setpoint_pos, &mut self.setpoint_vel, servo_min, servo_max);
                        let e = self.setpoint_pos - pos;
                        integrate(&mut self.integral, ki * e * dt, ilimit, 1.0);
                        let tau = kp * e + kd * (self.setpoint_vel - vel_rev_s) + self.integral;
                        let tau = limit_to_max_torque(tau, 100.0, p.peak_torque_nm, &mut fault_code);
                        Drive::Current { q_a: tau / p.torque_per_amp, d_a: 0.0 }
                    }
                    // brake: the windings shorted, no current control
                    (Mode::Timeout, 15) => Drive::Voltage { d_v: 0.0, q_v: 0.0 },
                    // the damping, capped at servo.timeout_max_torque_Nm (code 102 when it binds)
                    _ => {
                        let cap = timeout_max.min(p.peak_torque_nm);
                        if damp.abs() > cap {
                            fault_code = codes::LIMIT_MAX_TORQUE;
                        }
                        Drive::Current { q_a: damp.clamp(-cap, cap) / p.torque_per_amp, d_a: 0.0 }
                    }
                }
            }
            // stay within (13, bldc_servo_control.h): inside the bounds only the feed-forward
            // torque; outside one, position control back to it at zero velocity
            Mode::StayWithin => {
                let (lo, hi) = (c.bounds_min as f64, c.bounds_max as f64);
                let goal = if lo.is_finite() && pos < lo {
                    Some(lo)
                } else if hi.is_finite() && pos > hi {
                    Some(hi)
                } else {
                    None
                };
                let ff = if c.feedforward_torque.is_finite() { c.feedforward_torque as f64 } else { 0.0 };
                // (the control position is where the output is, or the bound it is held to:
                // a timeout into position holds there, not where the mode began)
                self.setpoint_pos = goal.unwrap_or(pos);
                self.setpoint_vel = 0.0;
                let mut tau = match goal {
                    Some(g) => {
                        let kps = if c.kp_scale.is_finite() { c.kp_scale as f64 } else { 1.0 };
                        let kds = if c.kd_scale.is_finite() { c.kd_scale as f64 } else { 1.0 };
                        integrate(&mut self.integral, ki * (g - pos) * dt, ilimit, c.ilimit_scale);
                        kp * kps * (g - pos) - kd * kds * vel_rev_s + ff + self.integral
                    }
                    None => {
                        self.integral = 0.0;
                        ff
                    }
                };
                tau = limit_to_max_torque(tau, c.maximum_torque, p.peak_torque_nm, &mut fault_code);
                Drive::Current { q_a: tau / p.torque_per_amp, d_a: 0.0 }
            }
            // current (9): the commanded q and d currents (0x01c, 0x01d)
            Mode::Current => Drive::Current { q_a: finite_or_zero(c.q_current), d_a: finite_or_zero(c.d_current) },
            // the voltage modes go to the bridge without the current loop: voltage dq
            // (8) as given; voltage FOC (7) a vector at θ (0x018, units of π rad),
            // turning at 0x01e (π rad/s) from the command; phase voltages (6) and PWM
            // duties (5, of the bus) through Clarke's transform; all at the rotor's
            // electrical angle (`motor.poles`)
            Mode::VoltageDq => Drive::Voltage { d_v: finite_or_zero(c.d_voltage), q_v: finite_or_zero(c.q_voltage) },
            Mode::VoltageFoc => {
                // (the angle turns from the command, or from the mode's start after enabling)
                let from = self.last_command_ns.unwrap_or(now_ns).max(self.entered_ns);
                let since_s = now_ns.saturating_sub(from) as f64 * 1e-9;
                let theta = std::f64::consts::PI * (finite_or_zero(c.foc_theta) + finite_or_zero(c.foc_theta_rate) * since_s);
                let v = finite_or_zero(c.foc_voltage);
                self.park(v * theta.cos(), v * theta.sin(), true_pos_rev)
            }
            Mode::Voltage | Mode::Pwm => {
                let scale = if t.mode == Mode::Pwm { supply } else { 1.0 };
                let [a, b, cc] = (if t.mode == Mode::Pwm { c.pwm } else { c.phase_v }).map(|x| finite_or_zero(x) * scale);
                self.park((2.0 * a - b - cc) / 3.0, (b - cc) / 3f64.sqrt(), true_pos_rev)
            }
            // measuring inductance (14): a square wave of 0x01a volts on the d axis,
            // modelled by its amplitude: d current and heat, no torque
            Mode::MeasureInd => Drive::Voltage { d_v: finite_or_zero(c.d_voltage), q_v: 0.0 },
            // brake (15): the windings shorted, the back-EMF's current against the
            // motion; not current-controlled, so no current limit applies
            Mode::Brake => Drive::Voltage { d_v: 0.0, q_v: 0.0 },
            _ => Drive::Off,
        };
        self.finish(drive, fault_code, dt, pos, vel_rev_s, supply, &limits);
    }

    /// The dq voltage of a stator voltage (α, β), V, at the rotor's electrical angle.
    fn park(&self, alpha: f64, beta: f64, true_pos_rev: f64) -> Drive {
        let ratio = or_default(self.registers.settings.rotor_to_output_ratio, 1.0 / 19.0);
        let poles = or_default(self.registers.settings.motor_poles, 14.0).max(2.0);
        let rotor_rev = if ratio != 0.0 { true_pos_rev / ratio } else { 0.0 };
        let turns = rotor_rev * 0.5 * poles;
        // (a hostile `motor.poles` or ratio: no angle rather than a NaN one)
        let theta_e = if turns.is_finite() { turns.rem_euclid(1.0) * std::f64::consts::TAU } else { 0.0 };
        let (sn, cs) = theta_e.sin_cos();
        Drive::Voltage { d_v: alpha * cs + beta * sn, q_v: -alpha * sn + beta * cs }
    }

    /// The bridge's output from a mode's drive: the current loop's limits, the
    /// supply's, the winding, heating and the telemetry.
    #[allow(clippy::too_many_arguments)]
    fn finish(&mut self, drive: Drive, mut fault_code: i8, dt: f64, pos: f64, vel_rev_s: f64, supply: f64, limits: &CurrentLimits) {
        let p = self.params;
        let (q_a, d_a, current_loop) = match drive {
            Drive::Off => (0.0, 0.0, false),
            Drive::Current { q_a, d_a } => {
                let (q_a, d_a, code) = limits.apply(q_a, d_a, fault_code, pos, vel_rev_s, &p);
                fault_code = code;
                (q_a, d_a, true)
            }
            Drive::Voltage { d_v, q_v } => {
                // the bridge reaches V_bus/√3; the winding's current is what the voltage
                // drives against the back-EMF (its inductance's µs are below a step)
                let (mut d_v, mut q_v) = (d_v, q_v);
                let reach = ActuatorParams::max_dq_voltage(supply);
                let len = d_v.hypot(q_v);
                if len > reach {
                    (d_v, q_v) = (d_v * reach / len, q_v * reach / len);
                }
                ((q_v - p.bemf_v_per_rev_s() * vel_rev_s) / p.winding_ohm, d_v / p.winding_ohm, false)
            }
        };
        // the actuator's peak, then its torque–speed envelope, whatever drives it:
        // back-EMF leaving no voltage to drive current at the no-load speed, torque that
        // speeds the output up falls linearly to zero there (braking torque is not
        // limited; see `no_load_speed_rev_s`). In the current loop it is the last limit,
        // the supply voltage's (limit_to_max_voltage), code 98.
        let mut torque = (q_a * p.torque_per_amp).clamp(-p.peak_torque_nm, p.peak_torque_nm);
        if torque * vel_rev_s > 0.0 {
            let cap = p.peak_torque_nm * (1.0 - vel_rev_s.abs() / p.no_load_speed_rev_s(supply)).max(0.0);
            if torque.abs() > cap && current_loop {
                fault_code = codes::LIMIT_MAX_VOLTAGE;
            }
            torque = torque.clamp(-cap, cap);
        }
        let q_a = torque / p.torque_per_amp;
        // never a non-finite torque to the plant (a hostile gain, say): none, and no heat
        let (torque, q_a, d_a) = if torque.is_finite() && q_a.is_finite() && d_a.is_finite() { (torque, q_a, d_a) } else { (0.0, 0.0, 0.0) };
        // electrical and thermal: the winding's loss, 1.5·R·i² in the dq frame
        let power = 1.5 * (q_a * q_a + d_a * d_a) * p.winding_ohm;
        let v = supply - q_a.abs() * p.supply_ohm * 0.1;
        let ss = p.ambient_c + power * p.thermal_c_per_w;
        self.temperature_c += (ss - self.temperature_c) * (dt / p.thermal_tau_s).min(1.0);
        let t = &mut self.registers.telemetry;
        t.position = pos as f32;
        t.velocity = vel_rev_s as f32;
        t.torque = torque as f32;
        t.q_current = q_a as f32;
        t.d_current = d_a as f32;
        t.voltage = v as f32;
        t.temperature = self.temperature_c as f32;
        t.motor_temperature = self.temperature_c as f32;
        t.fault = fault_code;
        t.trajectory_complete = self.target.is_none();
        self.torque_nm = torque;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use quad_can::protocol::{JointUnits, PositionTarget, QueryResolutions, ServoAddress, ServoCommand, encode};

    fn frame(cmd: ServoCommand) -> quad_can::CanFdFrame {
        let mut f = quad_can::CanFdFrame::new();
        encode(ServoAddress { bus: 1, id: 11 }, &cmd, &JointUnits::new(1), &Default::default(), &QueryResolutions::default().format(), &mut f);
        f
    }

    /// A unit inertia on the output, integrated semi-implicitly.
    fn run(s: &mut SimServo, t0: u64, steps: usize, x: &mut f64, v: &mut f64, inertia: f64) {
        for k in 0..steps {
            let now = t0 + (k as u64) * 1_000_000;
            s.step(now, 0.001, *x, *v);
            *v += s.torque_nm / inertia / std::f64::consts::TAU * 0.001;
            *x += *v * 0.001;
        }
    }

    #[test]
    fn position_mode_tracks_and_limits_torque_with_code_102() {
        let mut s = SimServo::new(11, ActuatorParams::default());
        s.registers.set_config("servo.default_timeout_s", 10.0);
        let (mut x, mut v) = (0.0, 0.0);
        s.on_frame(&frame(ServoCommand::Position(PositionTarget { position_rad: Some(std::f64::consts::TAU * 0.1), ..Default::default() })), 0);
        run(&mut s, 0, 500, &mut x, &mut v, 0.005);
        assert!((x - 0.1).abs() < 0.002, "{x}");
        assert_eq!(s.registers.telemetry.mode, Mode::Position);
        // against a hard stop: the commanded max torque limits, code 102
        s.on_frame(
            &frame(ServoCommand::Position(PositionTarget { position_rad: Some(f64::NAN), velocity_rad_s: Some(-0.1 * std::f64::consts::TAU), max_torque_nm: Some(3.5), ..Default::default() })),
            500_000_000,
        );
        for k in 0..300 {
            // a hard stop holds the joint where it is
            s.step(500_000_000 + k * 1_000_000, 0.001, x, 0.0);
        }
        assert_eq!(s.registers.telemetry.fault, codes::LIMIT_MAX_TORQUE);
        assert!((s.torque_nm.abs() - 3.5).abs() < 1e-9);
    }

    #[test]
    fn the_watchdog_times_out_into_damping_until_a_stop() {
        let mut s = SimServo::new(11, ActuatorParams::default());
        s.on_frame(&frame(ServoCommand::Position(PositionTarget { position_rad: Some(0.0), ..Default::default() })), 0);
        s.step(50_000_000, 0.001, 0.0, 0.0);
        assert_eq!(s.registers.telemetry.mode, Mode::Position);
        s.step(101_000_000, 0.001, 0.0, 0.5);
        assert_eq!(s.registers.telemetry.mode, Mode::Timeout);
        assert!(s.torque_nm < 0.0, "damps the motion: {}", s.torque_nm);
        // position commands do not leave timeout; a stop does
        s.on_frame(&frame(ServoCommand::Position(PositionTarget { position_rad: Some(0.0), ..Default::default() })), 102_000_000);
        s.step(102_000_000, 0.001, 0.0, 0.5);
        assert_eq!(s.registers.telemetry.mode, Mode::Timeout);
        s.on_frame(&frame(ServoCommand::Stop), 103_000_000);
        s.step(103_000_000, 0.001, 0.0, 0.5);
        assert_eq!((s.registers.telemetry.mode, s.torque_nm), (Mode::Stopped, 0.0));
    }

    #[test]
    fn velocity_and_accel_limits_shape_the_setpoint() {
        let mut s = SimServo::new(11, ActuatorParams::default());
        s.registers.set_config("servo.default_timeout_s", 10.0);
        let (mut x, mut v) = (0.0, 0.0);
        s.step(0, 0.001, 0.0, 0.0);
        let tau = std::f64::consts::TAU;
        s.on_frame(&frame(ServoCommand::Position(PositionTarget { position_rad: Some(tau), velocity_limit_rad_s: Some(0.5 * tau), accel_limit_rad_s2: Some(2.0 * tau), ..Default::default() })), 0);
        run(&mut s, 0, 1000, &mut x, &mut v, 0.05);
        // 1 s: accelerate 0.25 s to 0.5 rev/s, then cruise: about 0.44 rev
        assert!((0.35..0.5).contains(&x), "{x}");
        run(&mut s, 1_000_000_000, 2500, &mut x, &mut v, 0.05);
        assert!((x - 1.0).abs() < 0.01, "{x}");
    }

    #[test]
    fn a_velocity_limit_alone_settles_at_the_target_without_chatter() {
        let mut s = SimServo::new(11, ActuatorParams::default());
        s.registers.set_config("servo.default_timeout_s", 10.0);
        let (mut x, mut v) = (0.0, 0.0);
        s.step(0, 0.001, 0.0, 0.0);
        s.on_frame(&frame(ServoCommand::Position(PositionTarget { position_rad: Some(0.1 * std::f64::consts::TAU), velocity_limit_rad_s: Some(std::f64::consts::TAU), ..Default::default() })), 0);
        run(&mut s, 0, 1500, &mut x, &mut v, 0.005);
        let mut torques = Vec::new();
        for k in 0..10 {
            s.step(1_500_000_000 + k * 1_000_000, 0.001, x, v);
            torques.push(s.torque_nm);
        }
        assert!((x - 0.1).abs() < 0.002, "{x}");
        assert!(torques.iter().all(|t| t.abs() < 0.5), "no chatter at the target: {torques:?}");
        assert!(s.registers.telemetry.trajectory_complete);
    }

    #[test]
    fn negative_limits_mean_no_limit_and_do_not_panic() {
        let mut s = SimServo::new(11, ActuatorParams::default());
        s.registers.set_config("servo.pid_position.ilimit", -1.0);
        s.on_frame(&frame(ServoCommand::Position(PositionTarget { position_rad: Some(1.0), ..Default::default() })), 0);
        // straight through the codec: moteus allows negative limits
        let mut f = quad_can::CanFdFrame::new();
        f.arbitration_id = moteus_protocol::calculate_arbitration_id(0, 11, 0, true);
        let mut c = moteus_protocol::command::PositionCommand::new();
        c.position = Some(0.2);
        c.velocity_limit = Some(-1.0);
        c.accel_limit = Some(-1.0);
        c.serialize(&mut f, &Default::default());
        s.on_frame(&f, 1_000_000);
        // (enabling and calibration first: 3 ms)
        for k in 1..=5 {
            s.step(k * 1_000_000, 0.001, 0.0, 0.0);
        }
        assert!((s.torque_nm - 150.0 * 0.2).abs() < 1e-3 || s.torque_nm == 32.3, "{}", s.torque_nm);
    }

    #[test]
    fn commands_act_from_their_arrival() {
        let mut s = SimServo::new(11, ActuatorParams::default());
        s.step(0, 0.001, 0.0, 0.0);
        s.on_frame(&frame(ServoCommand::Position(PositionTarget { position_rad: Some(0.1 * std::f64::consts::TAU), ..Default::default() })), 5_000_000);
        s.step(4_000_000, 0.001, 0.0, 0.0);
        assert_eq!((s.registers.telemetry.mode, s.torque_nm), (Mode::Stopped, 0.0), "not yet");
        // from stopped the firmware passes through enabling, calibrating and calibration
        // complete (modes 2, 3, 4) with no torque (bldc_servo.cc), here 1 ms each
        for (k, mode) in [(5, Mode::Enabling), (6, Mode::Calibrating), (7, Mode::CalibrationComplete)] {
            s.step(k * 1_000_000, 0.001, 0.0, 0.0);
            assert_eq!((s.registers.telemetry.mode, s.torque_nm), (mode, 0.0));
        }
        s.step(8_000_000, 0.001, 0.0, 0.0);
        assert_eq!(s.registers.telemetry.mode, Mode::Position);
        assert!((s.torque_nm - 15.0).abs() < 1e-3, "{}", s.torque_nm);
    }

    /// Commands arriving faster than the physics steps reach them: each one the
    /// physics has not applied yet when the next arrives is still taken (the
    /// firmware takes every command on arrival), so the watchdog stays fed. Here
    /// each 2.5 ms command arrives 1.5 ms into its period, after the start of both of
    /// its 1.25 ms steps, and the next period's frame arrives before the physics gets to it.
    #[test]
    fn a_command_superseded_before_the_physics_reaches_it_still_feeds_the_watchdog() {
        let mut s = SimServo::new(11, ActuatorParams::default());
        let hold = frame(ServoCommand::Position(PositionTarget { position_rad: Some(0.0), ..Default::default() }));
        // in position mode first (a command, and 5 ms of steps)
        s.step(0, 0.00125, 0.0, 0.0);
        s.on_frame(&hold, 1);
        for k in 1..=4 {
            s.step(k * 1_250_000, 0.00125, 0.0, 0.0);
        }
        assert_eq!(s.registers.telemetry.mode, Mode::Position);
        for k in 2..200u64 {
            // (the bus runs ahead of the physics, as in lockstep: the frame, then the period's steps)
            s.on_frame(&hold, k * 2_500_000 + 1_500_000);
            s.step(k * 2_500_000, 0.00125, 0.0, 0.0);
            s.step(k * 2_500_000 + 1_250_000, 0.00125, 0.0, 0.0);
        }
        // half a second of commands, 0.1 s watchdog: in position mode throughout
        assert_eq!((s.registers.telemetry.mode, s.registers.telemetry.fault), (Mode::Position, 0));
    }

    #[test]
    fn faults_and_brownout_stop_the_torque_and_report() {
        let mut s = SimServo::new(11, ActuatorParams::default());
        s.on_frame(&frame(ServoCommand::Position(PositionTarget { position_rad: Some(1.0), ..Default::default() })), 0);
        s.fault.fault_code = Some(codes::MOTOR_DRIVER);
        s.step(1_000_000, 0.001, 0.0, 0.0);
        assert_eq!((s.registers.telemetry.mode, s.registers.telemetry.fault, s.torque_nm), (Mode::Fault, codes::MOTOR_DRIVER, 0.0));
        let mut b = SimServo::new(11, ActuatorParams::default());
        b.on_frame(&frame(ServoCommand::Position(PositionTarget { position_rad: Some(1.0), ..Default::default() })), 0);
        // a brown-out shows first as the gate driver's fault (33), under-voltage (40) only below 4 V
        b.fault.supply_v = Some(5.0);
        b.step(1_000_000, 0.001, 0.0, 0.0);
        assert_eq!((b.registers.telemetry.mode, b.registers.telemetry.fault), (Mode::Fault, codes::MOTOR_DRIVER));
        assert!(b.registers.telemetry.voltage < 5.5);
        let mut u = SimServo::new(11, ActuatorParams::default());
        u.on_frame(&frame(ServoCommand::Position(PositionTarget { position_rad: Some(1.0), ..Default::default() })), 0);
        u.fault.supply_v = Some(3.0);
        u.step(1_000_000, 0.001, 0.0, 0.0);
        assert_eq!((u.registers.telemetry.mode, u.registers.telemetry.fault), (Mode::Fault, codes::UNDER_VOLTAGE));
        // 8 V: the servo runs (the controller's battery check is what stops the robot)
        let mut ok = SimServo::new(11, ActuatorParams::default());
        ok.on_frame(&frame(ServoCommand::Position(PositionTarget { position_rad: Some(1.0), ..Default::default() })), 0);
        ok.fault.supply_v = Some(8.0);
        for k in 1..=4 {
            ok.step(k * 1_000_000, 0.001, 0.0, 0.0);
        }
        assert_eq!(ok.registers.telemetry.mode, Mode::Position);
    }

    #[test]
    fn cfg_set_output_rezeroes_and_encoder_quantises() {
        let mut s = SimServo::new(11, ActuatorParams::default());
        s.step(0, 0.001, 0.1234567, 0.0);
        // at power-up: the true 0.1234567 rev wrapped into ±1/38 rev (two rotor turns off), quantised
        let q = s.registers.telemetry.position as f64;
        let latched = 0.1234567 - 2.0 / 19.0;
        assert!((q - latched).abs() < 1.0 / (16384.0 * 19.0) && q != latched, "{q}");
        assert_eq!(s.registers.telemetry.home_state, 1);
        // d cfg-set-output 0.099 over the diagnostic channel
        let mut f = quad_can::CanFdFrame::new();
        f.arbitration_id = 0x000b;
        let text = b"d cfg-set-output 0.099\n";
        f.size = moteus_protocol::diagnostic::write_client_to_server(1, text, &mut f.data);
        s.on_frame(&f, 1_000_000);
        s.step(2_000_000, 0.001, 0.1234567, 0.0);
        assert!((s.registers.telemetry.position as f64 - 0.099).abs() < 1e-5);
        assert_eq!(s.registers.telemetry.home_state, 2);
    }

    /// A frame that writes only the mode register.
    fn mode_frame(mode: Mode) -> quad_can::CanFdFrame {
        let mut f = quad_can::CanFdFrame::new();
        f.arbitration_id = 0x000b;
        let mut w = moteus_protocol::WriteCanData::new(&mut f);
        w.write_u8(0x01); // write, int8, one register
        w.write_varuint(0x000);
        w.write_u8(mode as u8);
        f
    }

    /// A frame writing `mode` and float registers (each its own write block).
    fn mode_with(mode: Mode, regs: &[(u32, f32)]) -> quad_can::CanFdFrame {
        let mut f = mode_frame(mode);
        let mut w = moteus_protocol::WriteCanData::new(&mut f);
        for &(r, v) in regs {
            w.write_u8(0x0d); // write, float, one register
            w.write_varuint(r);
            w.write_f32(v);
        }
        f
    }

    /// A servo put in `mode` with `regs` from stopped (through enabling), at `x` rev.
    fn in_mode(mode: Mode, regs: &[(u32, f32)], x: f64, config: &[(&str, f64)], params: ActuatorParams) -> SimServo {
        let mut s = SimServo::new(11, params);
        for (k, v) in config {
            s.registers.set_config(k, *v);
        }
        s.step(0, 0.001, x, 0.0);
        // (homed: the output reads the true angle)
        s.rezero_to_truth();
        s.on_frame(&mode_with(mode, regs), 1);
        for k in 1..=4 {
            s.step(k * 1_000_000, 0.001, x, 0.0);
        }
        s
    }

    fn console(s: &mut SimServo, text: &str, at_ns: u64) {
        let mut f = quad_can::CanFdFrame::new();
        f.arbitration_id = 0x000b;
        let line = format!("{text}\n");
        f.size = moteus_protocol::diagnostic::write_client_to_server(1, line.as_bytes(), &mut f.data);
        s.on_frame(&f, at_ns);
    }

    /// board_debug.cc and moteus_controller.cc: `d exact X` and register 0x131 make
    /// the output read X; `d nearest [X]`, `d rezero [X]` and register 0x130 the
    /// reading nearest X that the rotor's encoder (plus the configured offset) allows; `d
    /// cfg-set-output X` edits `motor_position.output.offset` so the output reads X.
    /// Each leaves home state 2; none moves the true output.
    #[test]
    fn re_zeroes_act_as_the_firmware_s() {
        let truth = 0.1234567;
        let mut s = SimServo::new(11, ActuatorParams::default());
        s.step(0, 0.001, truth, 0.0);
        let read = |s: &SimServo| s.registers.telemetry.position as f64;
        assert_eq!(s.registers.telemetry.home_state, 1);
        console(&mut s, "d nearest 0.12", 1);
        assert!((read(&s) - truth).abs() < 1e-5, "nearest: the true angle, the turn homing picks: {}", read(&s));
        assert_eq!(s.registers.telemetry.home_state, 2);
        console(&mut s, "d exact 0.51", 2);
        assert!((read(&s) - 0.51).abs() < 1e-6);
        // register 0x130 (set output nearest) in a frame of its own, no mode written
        let mut f = quad_can::CanFdFrame::new();
        f.arbitration_id = 0x000b;
        {
            let mut w = moteus_protocol::WriteCanData::new(&mut f);
            w.write_u8(0x0c | 0x01); // write, one float register
            w.write_varuint(0x130);
            w.write_f32(0.0);
        }
        s.on_frame(&f, 3);
        let turn = 1.0 / 19.0;
        assert!((read(&s) - (truth - 2.0 * turn)).abs() < 1e-5, "the encoder's reading nearest 0 (exact's fraction gone): {}", read(&s));
        console(&mut s, "d rezero", 4);
        assert!(read(&s).abs() <= turn / 2.0 + 1e-6);
        console(&mut s, "d cfg-set-output 0.3", 5);
        assert!((read(&s) - 0.3).abs() < 1e-5);
        let offset = s.registers.config()["motor_position.output.offset"];
        assert!(offset.abs() <= turn / 2.0 + 1e-6 && offset != 0.0, "{offset}");
        // the true output never moved; a later step reads it through the new zero
        s.step(1_000_000, 0.001, truth, 0.0);
        assert!((read(&s) - 0.3).abs() < 1e-5);
        // after a power cycle with that offset stored: 0.3 again, up to whole rotor turns
        let mut p = SimServo::new(11, ActuatorParams::default());
        p.registers.set_config("motor_position.output.offset", offset);
        p.step(0, 0.001, truth, 0.0);
        let k = (read(&p) - 0.3) / turn;
        assert!((k - k.round()).abs() < 1e-3, "{}", read(&p));
    }

    /// A servo commanded from stopped at t = 0 and stepped to `until_ms` at the true `x` rev.
    fn commanded(t: PositionTarget, x: f64, until_ms: u64, config: &[(&str, f64)]) -> SimServo {
        let mut s = SimServo::new(11, ActuatorParams::default());
        for (k, v) in config {
            s.registers.set_config(k, *v);
        }
        s.registers.set_config("servo.default_timeout_s", 10.0);
        s.step(0, 0.001, x, 0.0);
        s.on_frame(&frame(ServoCommand::Position(t)), 1);
        for k in 1..=until_ms {
            s.step(k * 1_000_000, 0.001, x, 0.0);
        }
        s
    }

    /// Hard faults where the firmware raises them (bldc_servo_control.h,
    /// bldc_servo.cc): 34 above servo.max_voltage, 38 above servo.fault_temperature,
    /// 39 control started outside servopos limits, 48 limits beyond ±32768 rev;
    /// each a fault mode with no torque, until a stop.
    #[test]
    fn hard_faults_are_raised_as_the_firmware_raises_them() {
        let hold = PositionTarget { position_rad: Some(0.0), ..Default::default() };
        let fault = |s: &SimServo| (s.registers.telemetry.mode, s.registers.telemetry.fault, s.torque_nm);
        let s = commanded(hold, 0.0, 5, &[("servo.max_voltage", 20.0)]);
        assert_eq!(fault(&s), (Mode::Fault, codes::OVER_VOLTAGE, 0.0), "22.2 V on a 20 V limit");
        let s = commanded(hold, 0.0, 5, &[("servo.fault_temperature", 20.0)]);
        assert_eq!(fault(&s), (Mode::Fault, codes::OVER_TEMPERATURE, 0.0), "25 °C ambient on a 20 °C limit");
        let s = commanded(hold, 0.01, 5, &[("servopos.position_min", -0.005), ("servopos.position_max", 0.005)]);
        assert_eq!(fault(&s), (Mode::Fault, codes::START_OUTSIDE_LIMIT, 0.0));
        let s = commanded(hold, 0.0, 5, &[("servopos.position_max", 40000.0)]);
        assert_eq!(fault(&s), (Mode::Fault, codes::INVALID_LIMITS, 0.0));
        // 41: the encoder's configuration changed while in control
        let mut s = commanded(hold, 0.0, 5, &[]);
        assert_eq!(s.registers.telemetry.mode, Mode::Position);
        console(&mut s, "conf set motor_position.rotor_to_output_ratio 0.1", 6_000_000);
        s.step(6_000_000, 0.001, 0.0, 0.0);
        assert_eq!(fault(&s), (Mode::Fault, codes::CONFIG_CHANGED, 0.0));
        // a stop clears it
        s.on_frame(&frame(ServoCommand::Stop), 7_000_000);
        s.step(7_000_000, 0.001, 0.0, 0.0);
        assert_eq!(s.registers.telemetry.mode, Mode::Stopped);
    }

    /// Above servo.max_velocity the current that speeds the output up tapers from
    /// servo.max_current_A to zero over servo.max_velocity_derate rev/s
    /// (limit_q_velocity), code 96 when it clamps; against the motion, no limit.
    #[test]
    fn the_velocity_limit_tapers_torque_over_the_derate_band() {
        // (the taper scales servo.max_current_A: 20 A is 34.2 N·m at the output)
        let cfg = [("servo.max_velocity", 0.5), ("servo.max_velocity_derate", 0.4), ("servo.max_current_A", 20.0)];
        let mut s = commanded(PositionTarget { position_rad: Some(std::f64::consts::TAU * 100.0), ..Default::default() }, 0.0, 5, &cfg);
        let at = |s: &mut SimServo, v: f64, k: u64| {
            s.step(k * 1_000_000, 0.001, 0.0, v);
            (s.torque_nm, s.registers.telemetry.fault)
        };
        let envelope = |v: f64| 32.3 * (1.0 - v / ActuatorParams::default().no_load_speed_rev_s(22.2));
        // below max_velocity: only the motor's envelope
        let (t0, c0) = at(&mut s, 0.4, 6);
        assert!((t0 - envelope(0.4)).abs() < 1e-6 && c0 != codes::LIMIT_MAX_VELOCITY, "{t0} {c0}");
        // half-way through the band: half the current (below the envelope there), code 96
        let (t1, c1) = at(&mut s, 0.7, 7);
        assert!((t1 - 0.5 * 20.0 * 0.09 * 19.0).abs() < 1e-6 && t1 < envelope(0.7) && c1 == codes::LIMIT_MAX_VELOCITY, "{t1} {c1}");
        let (t2, c2) = at(&mut s, 0.95, 8);
        assert!(t2 == 0.0 && c2 == codes::LIMIT_MAX_VELOCITY, "{t2}");
        // braking against the motion is not limited
        s.on_frame(&frame(ServoCommand::Position(PositionTarget { position_rad: Some(-std::f64::consts::TAU * 100.0), ..Default::default() })), 9_000_000);
        let (t3, _) = at(&mut s, 0.95, 9);
        assert!(t3 < -30.0, "{t3}");
    }

    /// The current loop's limits write their codes over the mode's (ISR_DoCurrent):
    /// servo.max_current_A clamps with code 99, over 102 when the commanded maximum
    /// is the larger; the supply against the back-EMF (the torque–speed envelope)
    /// with code 98, the last word; a torque within all of them leaves code 0.
    #[test]
    fn the_current_loop_limits_report_codes_98_and_99() {
        let far = PositionTarget { position_rad: Some(std::f64::consts::TAU * 100.0), ..Default::default() };
        let at = |s: &mut SimServo, v: f64, k: u64| {
            s.step(k * 1_000_000, 0.001, 0.0, v);
            (s.torque_nm, s.registers.telemetry.fault)
        };
        // 5 A is 8.55 N·m at the output: it binds, code 99
        let mut s = commanded(far, 0.0, 5, &[("servo.max_current_A", 5.0)]);
        let (t, c) = at(&mut s, 0.0, 6);
        assert!((t - 5.0 * 0.09 * 19.0).abs() < 1e-9 && c == codes::LIMIT_MAX_CURRENT, "{t} {c}");
        // a commanded maximum of 4 N·m binds first and the current is then within 5 A: 102
        let mut s = commanded(PositionTarget { max_torque_nm: Some(4.0), ..far }, 0.0, 5, &[("servo.max_current_A", 5.0)]);
        let (t, c) = at(&mut s, 0.0, 6);
        assert!((t - 4.0).abs() < 1e-9 && c == codes::LIMIT_MAX_TORQUE, "{t} {c}");
        // near the no-load speed the supply binds: the envelope's torque, code 98
        let mut s = commanded(far, 0.0, 5, &[]);
        let v_nl = ActuatorParams::default().no_load_speed_rev_s(22.2);
        let (t, c) = at(&mut s, 0.8 * v_nl, 6);
        assert!((t - 0.2 * 32.3).abs() < 1e-6 && c == codes::LIMIT_MAX_VOLTAGE, "{t} {c}");
        // holding where it is, nothing binds: 0 (codes reset every cycle)
        let mut s = commanded(PositionTarget { position_rad: Some(0.0), ..Default::default() }, 0.0, 5, &[]);
        let (_, c) = at(&mut s, 0.0, 6);
        assert_eq!(c, 0);
    }

    const KT: f64 = 0.09 * 19.0;

    /// Current mode (9): the q current (0x01c) is the torque, the d current (0x01d)
    /// only heats; a non-finite current is none (never a NaN torque).
    #[test]
    fn current_mode_drives_the_commanded_q_current() {
        let mut s = in_mode(Mode::Current, &[(0x01c, 5.0), (0x01d, 3.0)], 0.0, &[], ActuatorParams::default());
        s.step(5_000_000, 0.001, 0.0, 0.0);
        let t = s.registers.telemetry;
        assert!((s.torque_nm - 5.0 * KT).abs() < 1e-9 && t.q_current == 5.0 && t.d_current == 3.0 && t.fault == 0, "{} {t:?}", s.torque_nm);
        let mut s = in_mode(Mode::Current, &[(0x01c, f32::NAN)], 0.0, &[], ActuatorParams::default());
        s.step(5_000_000, 0.001, 0.0, 0.0);
        assert_eq!((s.registers.telemetry.mode, s.torque_nm), (Mode::Current, 0.0), "{:?}", s.registers.telemetry);
        // written without a mode, the current registers are ignored (moteus_controller.cc)
        let mut f = quad_can::CanFdFrame::new();
        f.arbitration_id = 0x000b;
        let mut w = moteus_protocol::WriteCanData::new(&mut f);
        w.write_u8(0x0d);
        w.write_varuint(0x01c);
        w.write_f32(9.0);
        s.on_frame(&f, 5_500_000);
        assert!(s.registers.command.q_current.is_nan(), "{}", s.registers.command.q_current);
    }

    /// bldc_servo_control.h limit_q_current: outside servopos.position_max, q
    /// current pushing further out tapers to zero over servo.position_derate,
    /// code 103; current back towards the range is not limited.
    #[test]
    fn current_out_past_a_servopos_bound_tapers_with_code_103() {
        let cfg = [("servopos.position_max", 0.1), ("servo.position_derate", 0.02)];
        let at = |x: f64, q: f32| {
            let mut s = in_mode(Mode::Current, &[(0x01c, q)], x, &cfg, ActuatorParams::default());
            s.step(5_000_000, 0.001, x, 0.0);
            (s.torque_nm / KT, s.registers.telemetry.fault)
        };
        let (q, c) = at(0.11, 4.0);
        assert!((q - 2.0).abs() < 1e-3 && c == codes::LIMIT_POSITION_BOUNDS, "{q} {c}");
        let (q, c) = at(0.13, 4.0);
        assert!(q == 0.0 && c == codes::LIMIT_POSITION_BOUNDS, "{q} {c}");
        let (q, c) = at(0.13, -4.0);
        assert!((q + 4.0).abs() < 1e-9 && c == 0, "{q} {c}");
        let (q, c) = at(0.09, 4.0);
        assert!((q - 4.0).abs() < 1e-9 && c == 0, "{q} {c}");
        // a d current over servo.max_current_A clamps with 99, but q's 103 is the code reported
        let mut cfg2 = cfg.to_vec();
        cfg2.push(("servo.max_current_A", 5.0));
        let mut s = in_mode(Mode::Current, &[(0x01c, 4.0), (0x01d, 8.0)], 0.11, &cfg2, ActuatorParams::default());
        s.step(5_000_000, 0.001, 0.11, 0.0);
        assert_eq!((s.registers.telemetry.d_current, s.registers.telemetry.fault), (5.0, codes::LIMIT_POSITION_BOUNDS));
        let mut s = in_mode(Mode::Current, &[(0x01c, 4.0), (0x01d, 8.0)], 0.05, &cfg2, ActuatorParams::default());
        s.step(5_000_000, 0.001, 0.05, 0.0);
        assert_eq!((s.registers.telemetry.d_current, s.registers.telemetry.fault), (5.0, codes::LIMIT_MAX_CURRENT));
    }

    /// limit_q_velocity in every current-controlled mode, not position mode only:
    /// beyond servo.max_velocity the q current that speeds it up is capped at
    /// servo.max_current_A scaled down over servo.max_velocity_derate, code 96.
    #[test]
    fn the_velocity_derate_binds_in_current_mode_too() {
        let cfg = [("servo.max_velocity", 0.5), ("servo.max_velocity_derate", 0.4), ("servo.max_current_A", 20.0)];
        let mut s = in_mode(Mode::Current, &[(0x01c, 15.0)], 0.0, &cfg, ActuatorParams::default());
        s.step(5_000_000, 0.001, 0.0, 0.7);
        // half way through the band: 10 A
        assert!((s.torque_nm / KT - 10.0).abs() < 1e-9 && s.registers.telemetry.fault == codes::LIMIT_MAX_VELOCITY, "{} {}", s.torque_nm / KT, s.registers.telemetry.fault);
        // against the motion: not limited
        s.step(6_000_000, 0.001, 0.0, -0.7);
        assert!((s.torque_nm / KT - 15.0).abs() < 1e-9, "{}", s.torque_nm / KT);
    }

    /// limit_either_current: from servo.temperature_margin below
    /// servo.fault_temperature the current limit falls from servo.max_current_A
    /// towards servo.derate_current_A at the fault temperature, code 100; the
    /// motor's own (101) when its thermistor and fault temperature are set and it is
    /// the further derated; without the thermistor the motor settings do nothing.
    #[test]
    fn temperature_derates_the_current_limit_with_codes_100_and_101() {
        let hot = ActuatorParams { ambient_c: 65.0, ..Default::default() };
        let base = [("servo.max_current_A", 10.0), ("servo.derate_current_A", 0.0), ("servo.fault_temperature", 75.0), ("servo.temperature_margin", 20.0)];
        let run = |extra: &[(&str, f64)]| {
            let cfg: Vec<(&str, f64)> = base.iter().chain(extra).copied().collect();
            let mut s = in_mode(Mode::Current, &[(0x01c, 8.0)], 0.0, &cfg, hot);
            s.step(5_000_000, 0.001, 0.0, 0.0);
            (s.torque_nm / KT, s.registers.telemetry.fault)
        };
        // 65 °C is half way from 55 to 75: half way from 10 A to 0
        let (q, c) = run(&[]);
        assert!((q - 5.0).abs() < 1e-3 && c == codes::LIMIT_FET_TEMPERATURE, "{q} {c}");
        // the motor's 20 °C below 70: three quarters of the way, 2.5 A
        let motor = [("servo.enable_motor_temperature", 1.0), ("servo.motor_fault_temperature", 70.0), ("servo.motor_temperature_margin", 20.0)];
        let (q, c) = run(&motor);
        assert!((q - 2.5).abs() < 1e-3 && c == codes::LIMIT_MOTOR_TEMPERATURE, "{q} {c}");
        let (q, c) = run(&motor[1..]);
        assert!((q - 5.0).abs() < 1e-3 && c == codes::LIMIT_FET_TEMPERATURE, "no thermistor: {q} {c}");
        // cool: no derating, the 8 A within servo.max_current_A
        let mut s = in_mode(Mode::Current, &[(0x01c, 8.0)], 0.0, &base, ActuatorParams::default());
        s.step(5_000_000, 0.001, 0.0, 0.0);
        assert!((s.torque_nm / KT - 8.0).abs() < 1e-9 && s.registers.telemetry.fault == 0);
        // a motor above its own fault temperature: over temperature, no torque
        let mut s = in_mode(Mode::Current, &[(0x01c, 8.0)], 0.0, &[("servo.enable_motor_temperature", 1.0), ("servo.motor_fault_temperature", 60.0)], hot);
        s.step(5_000_000, 0.001, 0.0, 0.0);
        assert_eq!((s.registers.telemetry.mode, s.registers.telemetry.fault, s.torque_nm), (Mode::Fault, codes::OVER_TEMPERATURE, 0.0));
    }

    /// The power limit (97): at or over the board's profile or servo.max_power_W,
    /// both currents scaled by limit / power.
    #[test]
    fn the_power_limit_scales_the_current_with_code_97() {
        // the profile (moteus r4): 900 W to 30 V, 400 W from 38 V; the setting lowers it, the override replaces it
        assert_eq!(max_power_w(22.2, f64::NAN, false), 900.0);
        assert_eq!(max_power_w(34.0, f64::NAN, false), 650.0);
        assert_eq!(max_power_w(44.0, f64::NAN, false), 400.0);
        assert_eq!(max_power_w(22.2, 50.0, false), 50.0);
        assert_eq!(max_power_w(22.2, 1000.0, false), 900.0);
        assert_eq!(max_power_w(22.2, 1000.0, true), 1000.0);
        let cfg = [("servo.max_power_W", 50.0)];
        // stalled, 10 A is 15 W in the winding (1.5·R·i²): within
        let mut s = in_mode(Mode::Current, &[(0x01c, 10.0)], 0.0, &cfg, ActuatorParams::default());
        s.step(5_000_000, 0.001, 0.0, 0.0);
        assert!((s.torque_nm / KT - 10.0).abs() < 1e-9 && s.registers.telemetry.fault == 0);
        // at 1 rev/s the same current is 15 W + 107 W of work: scaled to 50 W's share
        s.step(6_000_000, 0.001, 0.0, 1.0);
        let power = 15.0 + 10.0 * KT * std::f64::consts::TAU;
        assert!((s.torque_nm / KT - 10.0 * 50.0 / power).abs() < 1e-6 && s.registers.telemetry.fault == codes::LIMIT_MAX_POWER, "{} {}", s.torque_nm / KT, s.registers.telemetry.fault);
        // a limit of 0 (or below) allows no current, and never a NaN
        for w in [0.0, -5.0] {
            let mut s = in_mode(Mode::Current, &[(0x01c, 10.0)], 0.0, &[("servo.max_power_W", w)], ActuatorParams::default());
            s.step(5_000_000, 0.001, 0.0, 0.0);
            assert_eq!((s.torque_nm, s.registers.telemetry.fault), (0.0, codes::LIMIT_MAX_POWER));
            // and a zero current too
            let mut s = in_mode(Mode::Current, &[], 0.0, &[("servo.max_power_W", w)], ActuatorParams::default());
            s.step(5_000_000, 0.001, 0.0, 0.0);
            assert_eq!(s.torque_nm, 0.0);
            assert!(s.registers.telemetry.temperature.is_finite());
        }
    }

    /// Hostile configuration never makes a non-finite torque: an infinite pole
    /// count (no electrical angle), an infinite gain (no torque).
    #[test]
    fn hostile_settings_never_drive_a_non_finite_torque() {
        let foc = [(0x018, 0.5), (0x019, 1.0)];
        for (mode, regs, cfg) in [
            (Mode::VoltageFoc, &foc[..], ("motor.poles", f64::INFINITY)),
            (Mode::Pwm, &[(0x010, 0.6)][..], ("motor_position.rotor_to_output_ratio", 1e-320)),
            (Mode::Position, &[(0x020, 0.0)][..], ("servo.pid_position.kp", f64::INFINITY)),
        ] {
            let mut s = in_mode(mode, regs, 0.0, &[cfg], ActuatorParams::default());
            s.step(5_000_000, 0.001, 0.0, 0.0);
            s.step(6_000_000, 0.001, 0.01, 0.0);
            assert!(s.torque_nm.is_finite() && s.registers.telemetry.temperature.is_finite(), "{mode:?} {cfg:?}: {}", s.torque_nm);
            if mode == Mode::VoltageFoc {
                // (no angle: the vector at π/2 is all q, 10 A; not the plant's last-resort zero)
                assert!((s.registers.telemetry.q_current - 10.0).abs() < 1e-4, "{}", s.registers.telemetry.q_current);
            }
        }
        // the current loop at a power limit of 0, any current: none, finite
        let lim = CurrentLimits {
            position_min: f64::NAN,
            position_max: f64::NAN,
            position_derate: 0.02,
            max_velocity: 10.0,
            velocity_derate: 2.0,
            max_current_a: 100.0,
            temperature_limit_a: 100.0,
            temperature_code: codes::LIMIT_MAX_CURRENT,
            max_power_w: 0.0,
        };
        for (q, d, v) in [(0.0, 0.0, 0.0), (5.0, 1.0, 0.5), (-5.0, 0.0, -1.0)] {
            assert_eq!(lim.apply(q, d, 0, 0.0, v, &ActuatorParams::default()), (0.0, 0.0, codes::LIMIT_MAX_POWER));
        }
    }

    /// The voltage modes drive the winding against the back-EMF, without the
    /// current loop: dq voltage (8) as given, capped at V_bus/√3; voltage FOC (7) at
    /// its angle against the rotor's electrical angle; phase voltages (6) and PWM
    /// duties (5) through Clarke's transform; measuring inductance (14) d only.
    #[test]
    fn the_voltage_modes_drive_the_winding_against_the_back_emf() {
        let p = ActuatorParams::default();
        let q_of = |s: &SimServo| s.torque_nm / KT;
        // dq: 1 V on q at rest is 10 A through 0.1 Ω
        let mut s = in_mode(Mode::VoltageDq, &[(0x01b, 1.0)], 0.0, &[], p);
        s.step(5_000_000, 0.001, 0.0, 0.0);
        assert!((q_of(&s) - 10.0).abs() < 1e-6, "{}", q_of(&s));
        // turning at 1/Ke rev/s, the back-EMF takes the whole volt: no current
        s.step(6_000_000, 0.001, 0.0, 1.0 / p.bemf_v_per_rev_s());
        assert!(q_of(&s).abs() < 1e-6, "{}", q_of(&s));
        // (at V_bus/√3 it reaches the no-load speed of the current modes' envelope)
        assert!((ActuatorParams::max_dq_voltage(22.2) / p.bemf_v_per_rev_s() - p.no_load_speed_rev_s(22.2)).abs() < 1e-3);
        // 0.5 V on d: 5 A of d current, no torque
        let mut s = in_mode(Mode::VoltageDq, &[(0x01a, 0.5)], 0.0, &[], p);
        s.step(5_000_000, 0.001, 0.0, 0.0);
        assert!(s.torque_nm.abs() < 1e-9 && (s.registers.telemetry.d_current - 5.0).abs() < 1e-5);
        // FOC: at the rotor's angle 0, a vector at π/2 is all q; at a quarter electrical turn, all d
        let mut s = in_mode(Mode::VoltageFoc, &[(0x018, 0.5), (0x019, 1.0)], 0.0, &[], p);
        s.step(5_000_000, 0.001, 0.0, 0.0);
        assert!((q_of(&s) - 10.0).abs() < 1e-6, "{}", q_of(&s));
        let quarter = (1.0 / 19.0) / 7.0 / 4.0;
        s.step(6_000_000, 0.001, quarter, 0.0);
        assert!(q_of(&s).abs() < 1e-6 && (s.registers.telemetry.d_current - 10.0).abs() < 1e-4, "{} {}", q_of(&s), s.registers.telemetry.d_current);
        // the angle turns at 0x01e (π rad/s): half a second at 1 is π/2 on, a quarter
        // turn ahead of the rotor's again: all q
        let mut s = in_mode(Mode::VoltageFoc, &[(0x018, 0.5), (0x019, 1.0), (0x01e, 1.0)], quarter, &[], p);
        s.step(500_000_001, 0.001, quarter, 0.0);
        assert!((q_of(&s) - 10.0).abs() < 1e-3, "{}", q_of(&s));
        // phases: 0, +√3/2, −√3/2 V is 1 V on β: q at angle 0
        let h = 3f32.sqrt() / 2.0;
        let mut s = in_mode(Mode::Voltage, &[(0x014, 0.0), (0x015, h), (0x016, -h)], 0.0, &[], p);
        s.step(5_000_000, 0.001, 0.0, 0.0);
        assert!((q_of(&s) - 10.0).abs() < 1e-4, "{}", q_of(&s));
        // PWM: duties of the bus, the common mode cancels
        let x = h / 22.2;
        let mut s = in_mode(Mode::Pwm, &[(0x010, 0.5), (0x011, 0.5 + x), (0x012, 0.5 - x)], 0.0, &[], p);
        s.step(5_000_000, 0.001, 0.0, 0.0);
        assert!((q_of(&s) - 10.0).abs() < 1e-3, "{}", q_of(&s));
        // far beyond the bridge's reach: capped at V_bus/√3 and the actuator's peak
        let mut s = in_mode(Mode::VoltageDq, &[(0x01b, 100.0)], 0.0, &[], p);
        s.step(5_000_000, 0.001, 0.0, 0.0);
        assert_eq!(s.torque_nm, p.peak_torque_nm);
        // measuring inductance: d only
        let mut s = in_mode(Mode::MeasureInd, &[(0x01a, 0.5)], 0.0, &[], p);
        s.step(5_000_000, 0.001, 0.0, 0.0);
        assert!(s.torque_nm.abs() < 1e-9 && (s.registers.telemetry.d_current - 5.0).abs() < 1e-5);
    }

    /// servo.timeout_mode 10 (ISR_DoPositionTimeout): the setpoint decelerates to
    /// zero velocity at servo.default_accel_limit and holds where it stops, with
    /// the gains unscaled and no timeout torque cap.
    #[test]
    fn a_timeout_into_position_decelerates_and_holds() {
        let cfg = [("servo.timeout_mode", 10.0), ("servo.default_accel_limit", 2.0), ("servo.default_velocity_limit", f64::NAN)];
        // a velocity command, 1 rev/s, no position; 0.05 s watchdog
        let t = PositionTarget { position_rad: Some(f64::NAN), velocity_rad_s: Some(std::f64::consts::TAU), watchdog_timeout_s: Some(0.05), kd_scale: Some(0.0), ..Default::default() };
        let mut s = commanded(t, 0.0, 5, &cfg);
        // the setpoint speeding up towards 1 rev/s at the accel limit
        for k in 6..=50 {
            s.step(k * 1_000_000, 0.001, 0.0, 0.0);
        }
        assert_eq!(s.registers.telemetry.mode, Mode::Position);
        let (v0, x0) = (s.setpoint_vel, s.setpoint_pos);
        assert!(v0 > 0.05, "{v0}");
        // the watchdog fires 50 ms after the command (at 1 ns): then 2 rev/s² down to 0
        for k in 51..=60 {
            s.step(k * 1_000_000, 0.001, 0.0, 0.0);
        }
        assert_eq!(s.registers.telemetry.mode, Mode::Timeout);
        // (ten steps, give or take the one the watchdog fired in)
        assert!((s.setpoint_vel - (v0 - 2.0 * 0.01)).abs() < 0.0021, "{} from {v0}", s.setpoint_vel);
        for k in 61..=1000 {
            s.step(k * 1_000_000, 0.001, 0.0, 0.0);
        }
        // stopped where v0²/2a takes it, and held there: the unscaled kd acts (the command's kd_scale was 0)
        assert_eq!(s.setpoint_vel, 0.0);
        assert!((s.setpoint_pos - (x0 + v0 * v0 / 4.0)).abs() < 2e-4 && s.setpoint_pos - x0 > 1e-3, "{} {x0} {v0}", s.setpoint_pos);
        s.step(1_001_000_000, 0.001, 0.0, 0.5);
        let tau = 150.0 * s.setpoint_pos - 10.0 * 0.5;
        assert!((s.torque_nm - tau.clamp(-32.3, 32.3)).abs() < 1e-6, "{} {tau}", s.torque_nm);
        // pushed 0.1 rev off: 15 N·m back, past the timeout's 5 N·m cap, and no 102
        s.step(1_002_000_000, 0.001, -0.1, 0.0);
        let tau = 150.0 * (s.setpoint_pos + 0.1);
        assert!((s.torque_nm - tau).abs() < 1e-3 && tau > 10.0 && s.registers.telemetry.fault == 0, "{} {tau} {}", s.torque_nm, s.registers.telemetry.fault);
    }

    /// A timeout into brake (servo.timeout_mode 15) shorts the windings: no current
    /// loop, so servo.max_current_A does not cap it and it reports no 99.
    #[test]
    fn a_timeout_into_brake_is_not_current_limited() {
        let mut s =
            commanded(PositionTarget { position_rad: Some(0.0), ..Default::default() }, 0.0, 5, &[("servo.timeout_mode", 15.0), ("servo.max_current_A", 1.0), ("servo.default_timeout_s", 0.01)]);
        s.registers.set_config("servo.default_timeout_s", 0.01);
        s.step(200_000_000, 0.001, 0.0, 0.1);
        let p = ActuatorParams::default();
        let expected = -KT * p.bemf_v_per_rev_s() * 0.1 / p.winding_ohm;
        assert_eq!(s.registers.telemetry.mode, Mode::Timeout);
        assert!((s.torque_nm - expected).abs() < 1e-9 && s.torque_nm.abs() > 1.0 * KT && s.registers.telemetry.fault == 0, "{} {expected} {}", s.torque_nm, s.registers.telemetry.fault);
    }

    /// Brake mode (15): the windings shorted, a torque against the motion only.
    #[test]
    fn brake_mode_resists_motion_with_no_setpoint() {
        let mut s = SimServo::new(11, ActuatorParams::default());
        s.step(0, 0.001, 0.0, 0.0);
        let f = mode_frame(Mode::Brake);
        s.on_frame(&f, 1);
        for k in 1..=4 {
            s.step(k * 1_000_000, 0.001, 0.0, 0.0);
        }
        assert_eq!((s.registers.telemetry.mode, s.torque_nm), (Mode::Brake, 0.0));
        s.step(5_000_000, 0.001, 0.0, 0.01);
        assert!(s.torque_nm < 0.0, "{}", s.torque_nm);
        s.step(6_000_000, 0.001, 0.0, -0.01);
        assert!(s.torque_nm > 0.0);
    }

    /// bldc_servo_position.h: with a velocity in the command the target moves on
    /// (position + velocity·t); the limited setpoint catches it, never changing its
    /// velocity faster than the acceleration limit, and ends moving with it at the
    /// commanded velocity; "trajectory complete" only then.
    #[test]
    fn a_limited_trajectory_arrives_at_the_moving_target_at_its_velocity() {
        let rev = |r: f64| r * std::f64::consts::TAU;
        let t = PositionTarget { position_rad: Some(rev(0.2)), velocity_rad_s: Some(rev(0.5)), velocity_limit_rad_s: Some(rev(3.0)), accel_limit_rad_s2: Some(rev(2.0)), ..Default::default() };
        let mut s = commanded(t, 0.0, 4, &[]);
        assert_eq!(s.registers.telemetry.mode, Mode::Position);
        let (mut last_v, mut worst_dv, mut completed_at) = (s.setpoint_vel, 0.0f64, None);
        for k in 5..3000u64 {
            s.step(k * 1_000_000, 0.001, 0.0, 0.0);
            worst_dv = worst_dv.max((s.setpoint_vel - last_v).abs());
            last_v = s.setpoint_vel;
            if s.registers.telemetry.trajectory_complete && completed_at.is_none() {
                completed_at = Some(k);
                // complete: on the moving target (0.2 + 0.5·(t − t_command)), at its velocity
                let target = 0.2 + 0.5 * (k as f64 * 1e-3 - 1e-9);
                assert!((s.setpoint_vel - 0.5).abs() < 1e-9, "{}", s.setpoint_vel);
                assert!((s.setpoint_pos - target).abs() < 2e-3, "{} vs {target}", s.setpoint_pos);
            }
        }
        assert!(completed_at.is_some_and(|k| k > 100), "{completed_at:?}");
        assert!(worst_dv <= 2.0 * 0.001 + 1e-9, "the acceleration limit holds throughout, arrival included: {worst_dv}");
        assert!((s.setpoint_vel - 0.5).abs() < 1e-9);
    }

    /// The torque–speed envelope: torque that speeds the output up falls linearly to
    /// zero at the no-load speed (back-EMF); braking torque is not limited by it.
    #[test]
    fn torque_that_speeds_the_output_up_falls_to_zero_at_the_no_load_speed() {
        let p = ActuatorParams::default();
        let v_nl = p.no_load_speed_rev_s(p.supply_v);
        assert!((v_nl - 1.79).abs() < 0.01, "{v_nl}");
        let mut s = commanded(PositionTarget { position_rad: Some(std::f64::consts::TAU * 50.0), ..Default::default() }, 0.0, 5, &[]);
        for (k, frac) in [(6u64, 0.25), (7, 0.5), (8, 0.9), (9, 1.2)] {
            s.step(k * 1_000_000, 0.001, 0.0, frac * v_nl);
            let want = 32.3 * (1.0 - frac).max(0.0);
            assert!((s.torque_nm - want).abs() < 1e-6, "at {frac} of no-load: {} vs {want}", s.torque_nm);
        }
        // a halved battery halves the no-load speed
        assert!((p.no_load_speed_rev_s(11.1) - v_nl / 2.0).abs() < 1e-9);
        // against the motion: the full torque
        s.step(10_000_000, 0.001, 0.0, -0.9 * v_nl);
        assert!((s.torque_nm - 32.3).abs() < 1e-6, "{}", s.torque_nm);
    }

    /// What is under way when a fault or a stop comes does not resume: a stop
    /// position with a limit sent from stopped ends in fault 45, not in control
    /// once enabling is over; a console `d stop` during enabling stops it.
    #[test]
    fn faults_and_stops_cut_enabling_short() {
        let mut s = SimServo::new(11, ActuatorParams::default());
        s.step(0, 0.001, 0.0, 0.0);
        let mut cmd = moteus_protocol::command::PositionCommand::new();
        cmd.position = Some(0.0);
        cmd.stop_position = Some(0.05);
        cmd.velocity_limit = Some(1.0);
        let mut fmt = moteus_protocol::command::PositionFormat::default();
        fmt.stop_position = moteus_protocol::Resolution::Float;
        fmt.velocity_limit = moteus_protocol::Resolution::Float;
        let mut f = quad_can::CanFdFrame::new();
        f.arbitration_id = 0x000b;
        cmd.serialize(&mut f, &fmt);
        s.on_frame(&f, 1);
        for k in 1..=6 {
            s.step(k * 1_000_000, 0.001, 0.0, 0.0);
        }
        assert_eq!((s.registers.telemetry.mode, s.registers.telemetry.fault, s.torque_nm), (Mode::Fault, codes::STOP_POSITION_DEPRECATED, 0.0));
        let mut s = SimServo::new(11, ActuatorParams::default());
        s.step(0, 0.001, 0.0, 0.0);
        s.on_frame(&frame(ServoCommand::Position(PositionTarget { position_rad: Some(0.0), ..Default::default() })), 1);
        s.step(1_500_000, 0.001, 0.0, 0.0);
        assert_eq!(s.registers.telemetry.mode, Mode::Calibrating);
        console(&mut s, "d stop", 1_600_000);
        for k in 2..=6 {
            s.step(k * 1_000_000, 0.001, 0.0, 0.0);
        }
        assert_eq!(s.registers.telemetry.mode, Mode::Stopped);
    }

    /// motor_position.h: changing the encoder's configuration latches the position
    /// again, modulo a rotor turn with the new offset, home state 1 — a servo
    /// re-provisioned after homing is not homed any more; in brake mode (no voltage
    /// applied) it is no fault 41.
    #[test]
    fn an_encoder_setting_changed_latches_the_position_again() {
        let truth = 0.1234567;
        let mut s = SimServo::new(11, ActuatorParams::default());
        s.step(0, 0.001, truth, 0.0);
        console(&mut s, "d exact 0.25", 1);
        assert_eq!(s.registers.telemetry.home_state, 2);
        console(&mut s, "conf set motor_position.output.offset 0.01", 2);
        assert_eq!(s.registers.telemetry.home_state, 1);
        let read = s.registers.telemetry.position as f64;
        let k = (read - (truth + 0.01)) * 19.0;
        assert!((k - k.round()).abs() < 1e-3 && read.abs() <= 1.0 / 38.0 + 1e-5, "{read}");
        assert_eq!(s.registers.telemetry.mode, Mode::Stopped);
        // in brake mode: re-latched, no fault
        let f = mode_frame(Mode::Brake);
        s.on_frame(&f, 3);
        for k in 1..=4 {
            s.step(k * 1_000_000, 0.001, truth, 0.0);
        }
        assert_eq!(s.registers.telemetry.mode, Mode::Brake);
        console(&mut s, "conf set motor_position.output.offset 0.0", 5_000_000);
        s.step(5_000_000, 0.001, truth, 0.0);
        assert_eq!(s.registers.telemetry.mode, Mode::Brake);
    }

    /// Stay-within mode (13): inside its bounds only the feed-forward torque;
    /// outside one, position control back to it (registers 0x040–0x046).
    #[test]
    fn stay_within_mode_acts_only_outside_its_bounds() {
        let mut s = SimServo::new(11, ActuatorParams::default());
        s.registers.set_config("servo.default_timeout_s", 10.0);
        s.step(0, 0.001, 0.0, 0.0);
        let mut cmd = moteus_protocol::command::StayWithinCommand::new();
        cmd.lower_bound = Some(-0.1);
        cmd.upper_bound = Some(0.1);
        cmd.feedforward_torque = Some(0.5);
        let mut f = quad_can::CanFdFrame::new();
        f.arbitration_id = 0x000b;
        cmd.serialize(&mut f, &moteus_protocol::command::StayWithinFormat::default());
        s.on_frame(&f, 1);
        for k in 1..=4 {
            s.step(k * 1_000_000, 0.001, 0.0, 0.0);
        }
        assert_eq!(s.registers.telemetry.mode, Mode::StayWithin);
        s.step(5_000_000, 0.001, 0.05, 0.0);
        assert!((s.torque_nm - 0.5).abs() < 1e-6, "inside: the feed-forward alone: {}", s.torque_nm);
        s.step(6_000_000, 0.001, 0.15, 0.0);
        assert!((s.torque_nm - (0.5 + 150.0 * (0.1 - 0.15))).abs() < 1e-3, "above: back down to 0.1: {}", s.torque_nm);
        s.step(7_000_000, 0.001, -0.2, 0.0);
        assert!(s.torque_nm > 14.0, "below: back up to -0.1: {}", s.torque_nm);
    }

    /// moteus latches its output position at power-up modulo one rotor turn
    /// (motor_position.h): whatever the true angle, the first reading lies within
    /// ±1/38 rev at 19:1 and differs from the truth by whole 1/19 rev turns.
    #[test]
    fn the_power_up_position_is_the_true_one_wrapped_into_half_a_rotor_turn() {
        for truth in [-0.4, -0.03, 0.0, 0.02, 0.099, 0.25] {
            let mut s = SimServo::new(11, ActuatorParams::default());
            s.step(0, 0.001, truth, 0.0);
            let q = s.registers.telemetry.position as f64;
            assert!(q.abs() <= 1.0 / 38.0 + 1e-5, "{truth}: {q}");
            let turns = (truth - q) * 19.0;
            assert!((turns - turns.round()).abs() < 1e-3, "{truth}: {q}");
            // later steps keep the latched offset
            s.step(1_000_000, 0.001, truth + 0.01, 0.0);
            assert!((s.registers.telemetry.position as f64 - (q + 0.01)).abs() < 1e-4);
        }
    }

    fn command_at(s: &mut SimServo, t: PositionTarget, at_ns: u64) {
        s.on_frame(&frame(ServoCommand::Position(t)), at_ns);
    }

    /// PrepareCommand (bldc_servo_control.h): a NaN limit takes the configured
    /// default, a negative one means none, 0 is a limit; with any limit the velocity
    /// limit is capped at servo.max_velocity and the commanded velocity clamped to it.
    #[test]
    fn per_command_limits_resolve_as_the_firmware_prepares_them() {
        let mut s = SimServo::new(11, ActuatorParams::default());
        for (k, v) in [("servo.default_velocity_limit", 5.0), ("servo.default_accel_limit", 10.0), ("servo.max_velocity", 8.0), ("servo.default_timeout_s", 10.0)] {
            s.registers.set_config(k, v);
        }
        s.step(0, 0.001, 0.0, 0.0);
        let rev = |r: f64| r * std::f64::consts::TAU;
        // NaN limits on the wire: the defaults (the first command also enables the servo: 3 ms)
        command_at(&mut s, PositionTarget { position_rad: Some(rev(1.0)), ..Default::default() }, 1);
        s.step(1_000_000, 0.001, 0.0, 0.0);
        assert_eq!((s.prepared.velocity_limit, s.prepared.accel_limit), (Some(5.0), Some(10.0)));
        s.step(1_500_000, 0.001, 0.0, 0.0);
        s.step(1_900_000, 0.001, 0.0, 0.0);
        assert_eq!((s.prepared.velocity_limit, s.prepared.accel_limit), (Some(5.0), Some(10.0)));
        // negative: no limit, and the velocity limit is then... none at all
        command_at(&mut s, PositionTarget { position_rad: Some(rev(1.0)), velocity_limit_rad_s: Some(-1.0), accel_limit_rad_s2: Some(-1.0), ..Default::default() }, 2_000_000);
        s.step(2_000_000, 0.001, 0.0, 0.0);
        s.step(3_100_000, 0.001, 0.0, 0.0);
        assert_eq!((s.prepared.velocity_limit, s.prepared.accel_limit), (None, None));
        // with no velocity limit the setpoint jumps to the target
        assert!((s.setpoint_pos - 1.0).abs() < 1e-5, "{}", s.setpoint_pos);
        // only an acceleration limit: the velocity limit is servo.max_velocity; above it: capped
        command_at(&mut s, PositionTarget { position_rad: Some(0.0), velocity_limit_rad_s: Some(-1.0), accel_limit_rad_s2: Some(rev(3.0)), ..Default::default() }, 3_500_000);
        s.step(3_500_000, 0.001, 0.0, 0.0);
        assert_eq!(s.prepared.velocity_limit, Some(8.0));
        assert!((s.prepared.accel_limit.unwrap() - 3.0).abs() < 1e-4);
        command_at(&mut s, PositionTarget { position_rad: Some(0.0), velocity_rad_s: Some(rev(20.0)), velocity_limit_rad_s: Some(rev(50.0)), ..Default::default() }, 4_000_000);
        s.step(4_000_000, 0.001, 0.0, 0.0);
        assert_eq!(s.prepared.velocity_limit, Some(8.0));
        // the commanded velocity clamped to the limit
        assert!((s.prepared.velocity - 8.0).abs() < 1e-4, "{:?}", s.prepared);
        // 0 is a real limit: the setpoint does not move
        command_at(&mut s, PositionTarget { position_rad: Some(rev(0.5)), velocity_limit_rad_s: Some(0.0), ..Default::default() }, 5_000_000);
        // (the setpoint first decelerates from its last velocity within the acceleration limit)
        for k in 0..1000 {
            s.step(5_000_000 + k * 1_000_000, 0.001, 0.0, 0.0);
        }
        let before = s.setpoint_pos;
        for k in 1000..1100 {
            s.step(5_000_000 + k * 1_000_000, 0.001, 0.0, 0.0);
        }
        assert_eq!(s.prepared.velocity_limit, Some(0.0));
        assert!((s.setpoint_pos - before).abs() < 1e-9, "{} → {}", before, s.setpoint_pos);
    }

    /// A stop position with a velocity or acceleration limit is fault 45
    /// (kStopPositionDeprecated); without limits the setpoint is held at the stop.
    #[test]
    fn a_stop_position_holds_the_setpoint_and_with_a_limit_faults_45() {
        let mut s = SimServo::new(11, ActuatorParams::default());
        s.registers.set_config("servo.default_timeout_s", 10.0);
        s.step(0, 0.001, 0.0, 0.0);
        let p0 = s.registers.telemetry.position as f64;
        // velocity mode (no position) towards a stop 0.01 rev away, no limits
        let mut f = frame(ServoCommand::Position(PositionTarget { velocity_rad_s: Some(-std::f64::consts::TAU), ..Default::default() }));
        // (quad-can never sends a stop position: write it into the frame with the protocol crate)
        let mut cmd = moteus_protocol::command::PositionCommand::new();
        cmd.position = Some(f32::NAN);
        cmd.velocity = Some(-1.0);
        cmd.stop_position = Some((p0 + 0.01) as f32);
        cmd.velocity_limit = Some(-1.0);
        cmd.accel_limit = Some(-1.0);
        let mut fmt = moteus_protocol::command::PositionFormat::default();
        fmt.stop_position = moteus_protocol::Resolution::Float;
        fmt.velocity_limit = moteus_protocol::Resolution::Float;
        fmt.accel_limit = moteus_protocol::Resolution::Float;
        let arb = f.arbitration_id;
        f = quad_can::CanFdFrame::new();
        f.arbitration_id = arb;
        cmd.serialize(&mut f, &fmt);
        s.on_frame(&f, 1);
        let mut x = 0.0;
        for k in 0..200 {
            s.step(1_000_000 + k * 1_000_000, 0.001, x, 0.0);
            x = s.registers.telemetry.position as f64 - s.offset_rev;
        }
        // the velocity's sign was turned towards the stop, and the setpoint stops there
        assert!((s.setpoint_pos - (p0 + 0.01)).abs() < 1e-6, "{} vs {}", s.setpoint_pos, p0 + 0.01);
        assert_eq!(s.registers.telemetry.mode, Mode::Position);
        // the same with a velocity limit: fault 45
        cmd.velocity_limit = Some(2.0);
        let mut g = quad_can::CanFdFrame::new();
        g.arbitration_id = arb;
        cmd.serialize(&mut g, &fmt);
        s.on_frame(&g, 300_000_000);
        s.step(300_000_000, 0.001, x, 0.0);
        assert_eq!((s.registers.telemetry.mode, s.registers.telemetry.fault), (Mode::Fault, codes::STOP_POSITION_DEPRECATED));
        assert_eq!(s.torque_nm, 0.0);
    }
}

#[cfg(test)]
mod frame_bounds {
    use super::*;
    use quad_can::protocol::{JointUnits, PositionTarget, QueryResolutions, ServoAddress, ServoCommand, encode};

    fn send(s: &mut SimServo, t: PositionTarget) {
        let mut f = quad_can::CanFdFrame::new();
        encode(ServoAddress { bus: 1, id: 11 }, &ServoCommand::Position(t), &JointUnits::new(-1), &Default::default(), &QueryResolutions::default().format(), &mut f);
        s.on_frame(&f, 0);
    }

    #[test]
    fn frames_outside_the_configured_bounds_are_counted_with_what_broke_them() {
        let b = quad_config::JointBounds { lower_rad: -1.0, upper_rad: 0.5, velocity_rad_s: 10.0, accel_rad_s2: 60.0, torque_nm: 32.3, margin_rad: 0.05 };
        let mut s = SimServo::new(11, ActuatorParams::default());
        s.bounds = Some(FrameBounds::from_joint(&b, -1.0));
        let ok = PositionTarget {
            position_rad: Some(0.52),
            velocity_rad_s: Some(-9.9),
            feedforward_torque_nm: Some(30.0),
            max_torque_nm: Some(32.3),
            watchdog_timeout_s: Some(0.1),
            velocity_limit_rad_s: Some(10.0),
            ..Default::default()
        };
        send(&mut s, ok);
        send(&mut s, PositionTarget { position_rad: Some(f64::NAN), velocity_rad_s: Some(1.0), ..ok });
        assert_eq!(s.violations, 0, "{:?}", s.first_violation);
        for bad in [
            PositionTarget { position_rad: Some(0.6), ..ok },
            PositionTarget { position_rad: Some(-1.1), ..ok },
            PositionTarget { velocity_rad_s: Some(11.0), ..ok },
            PositionTarget { feedforward_torque_nm: Some(-40.0), ..ok },
            PositionTarget { max_torque_nm: Some(40.0), ..ok },
            PositionTarget { watchdog_timeout_s: Some(f64::NAN), ..ok },
            PositionTarget { feedforward_torque_nm: Some(f64::NAN), ..ok },
            PositionTarget { kp_scale: Some(2.0), ..ok },
            PositionTarget { velocity_limit_rad_s: Some(20.0), ..ok },
            PositionTarget { accel_limit_rad_s2: Some(100.0), ..ok },
        ] {
            let before = s.violations;
            send(&mut s, bad);
            assert_eq!(s.violations, before + 1, "{bad:?}");
        }
        assert!(s.first_violation.as_ref().unwrap().1.contains("position"), "{:?}", s.first_violation);
    }
}

#[cfg(test)]
mod firmware_rules {
    use super::*;
    use quad_can::protocol::{JointUnits, PositionTarget, QueryResolutions, ServoAddress, ServoCommand, encode};

    fn send(s: &mut SimServo, cmd: ServoCommand, at: u64) {
        let mut f = quad_can::CanFdFrame::new();
        encode(ServoAddress { bus: 1, id: 11 }, &cmd, &JointUnits::new(1), &Default::default(), &QueryResolutions::default().format(), &mut f);
        s.on_frame(&f, at);
        s.step(at, 0.001, 0.0, 0.0);
    }

    /// bldc_servo_control.h: timeout damping is −kd·kd_scale·v with the last command's
    /// kd_scale, capped at servo.timeout_max_torque_Nm (5 N·m by default), code 102 when capped.
    #[test]
    fn timeout_damping_uses_the_last_kd_scale_and_the_timeout_torque_cap() {
        let mut s = SimServo::new(11, ActuatorParams::default());
        send(&mut s, ServoCommand::Position(PositionTarget { position_rad: Some(0.0), kd_scale: Some(0.5), watchdog_timeout_s: Some(0.05), ..Default::default() }), 0);
        s.step(60_000_000, 0.001, 0.0, 0.2);
        assert_eq!(s.registers.telemetry.mode, Mode::Timeout);
        assert!((s.torque_nm + 10.0 * 0.5 * 0.2).abs() < 1e-9, "{}", s.torque_nm);
        // fast: capped at 5 N·m, with the limit code
        s.step(61_000_000, 0.001, 0.0, 3.0);
        assert_eq!((s.torque_nm, s.registers.telemetry.fault), (-5.0, codes::LIMIT_MAX_TORQUE));
        // servo.timeout_mode 0: no torque at all
        s.registers.set_config("servo.timeout_mode", 0.0);
        s.step(62_000_000, 0.001, 0.0, 3.0);
        assert_eq!(s.torque_nm, 0.0);
    }

    /// Zero-velocity mode (12) has no watchdog and is capped at the same 5 N·m.
    #[test]
    fn zero_velocity_mode_never_times_out_and_is_capped() {
        let mut s = SimServo::new(11, ActuatorParams::default());
        send(&mut s, ServoCommand::Damp { kd_scale: 1.0 }, 0);
        s.step(5_000_000_000, 0.001, 0.0, 2.0);
        assert_eq!(s.registers.telemetry.mode, Mode::ZeroVelocity);
        assert_eq!(s.torque_nm, -5.0);
    }

    /// servo.default_timeout_s = nan disables the watchdog for commands that leave it at 0 (the default).
    #[test]
    fn a_nan_default_timeout_disables_the_watchdog() {
        let mut s = SimServo::new(11, ActuatorParams::default());
        s.registers.set_config("servo.default_timeout_s", f64::NAN);
        send(&mut s, ServoCommand::Position(PositionTarget { position_rad: Some(0.0), ..Default::default() }), 0);
        s.step(10_000_000_000, 0.001, 0.0, 0.0);
        assert_eq!(s.registers.telemetry.mode, Mode::Position);
    }
}

#[cfg(test)]
mod zero_velocity {
    use super::*;

    #[test]
    fn zero_velocity_mode_damps_with_the_kd_scale() {
        use moteus_protocol::command::{ZeroVelocityCommand, ZeroVelocityFormat};
        let mut s = SimServo::new(11, ActuatorParams::default());
        let mut f = quad_can::CanFdFrame::new();
        f.arbitration_id = moteus_protocol::calculate_arbitration_id(0, 11, 0, true);
        let mut cmd = ZeroVelocityCommand::new();
        cmd.kd_scale = Some(0.5);
        cmd.serialize(&mut f, &ZeroVelocityFormat::default());
        s.on_frame(&f, 0);
        for k in 1..=4 {
            s.step(k * 1_000_000, 0.001, 0.0, 0.4);
        }
        assert_eq!(s.registers.telemetry.mode, Mode::ZeroVelocity);
        // kd 10 N·m/(rev/s) × 0.5 × 0.4 rev/s
        assert!((s.torque_nm + 2.0).abs() < 1e-9, "{}", s.torque_nm);
    }
}

/// Anything a client may send — frames of arbitrary bytes, console lines,
/// configuration — never panics the emulated servo nor makes its torque non-finite.
#[cfg(test)]
mod hostile {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #![proptest_config(ProptestConfig { cases: 200, ..ProptestConfig::default() })]
        #[test]
        fn arbitrary_frames_and_console_lines_never_panic(frames in prop::collection::vec((prop::collection::vec(any::<u8>(), 0..64), any::<bool>()), 1..40), x in -2.0f64..2.0, v in -5.0f64..5.0) {
            let mut s = SimServo::new(11, ActuatorParams::default());
            s.step(0, 0.001, x, v);
            for (k, (bytes, console)) in frames.iter().enumerate() {
                let mut f = quad_can::CanFdFrame::new();
                f.arbitration_id = 0x800b;
                if *console {
                    // a console line: printable words from the bytes (conf set/get of any key, d …)
                    let words = ["conf set ", "conf get ", "d exact ", "d nearest ", "d cfg-set-output ", "servo.max_velocity ", "servo.pid_position.ilimit ", "motor_position.output.offset ", "inf ", "nan ", "-1 ", "1e30 "];
                    let line: String = bytes.iter().map(|b| words[*b as usize % words.len()]).collect::<String>() + "\n";
                    f.size = moteus_protocol::diagnostic::write_client_to_server(1, &line.as_bytes()[..line.len().min(48)], &mut f.data);
                } else {
                    f.data[..bytes.len()].copy_from_slice(bytes);
                    f.size = bytes.len() as u8;
                }
                let _ = s.on_frame(&f, k as u64 * 1_000_000);
                s.step(k as u64 * 1_000_000 + 500_000, 0.001, x, v);
                prop_assert!(s.torque_nm.is_finite(), "torque {} after frame {k}", s.torque_nm);
            }
        }
    }
}
