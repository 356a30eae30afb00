//! The moteus protocol as plain data: servo commands and replies in SI units at
//! the joint, encoded to and decoded from CAN-FD frames with mjbots'
//! `moteus-protocol` codec. No I/O here (like moteus' own `moteus_protocol.h`).
//!
//! Units: our API is radians, rad/s, rad/s², N·m at the joint; moteus speaks
//! revolutions of its output shaft. `servo_turns = direction · joint_rad / 2π`;
//! torque only changes sign. The servos keep `motor_position.output.sign = 1`.

use std::f64::consts::TAU;

use moteus_protocol::command::{PositionCommand, PositionFormat, StopCommand, ZeroVelocityCommand, ZeroVelocityFormat};
use moteus_protocol::query::{QueryFormat, QueryResult};
use moteus_protocol::{CanFdFrame, Mode, Resolution, calculate_arbitration_id, parse_arbitration_id};

/// Where a servo is: its bus (1-based, as on the pi3hat) and CAN id.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct ServoAddress {
    pub bus: u8,
    pub id: u8,
}

/// Converts between joint SI units and one servo's output revolutions.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointUnits {
    /// +1 or −1.
    pub direction: f64,
}

impl JointUnits {
    pub fn new(direction: i8) -> Self {
        JointUnits { direction: if direction < 0 { -1.0 } else { 1.0 } }
    }
    #[inline]
    pub fn rad_to_turns(&self, rad: f64) -> f64 {
        self.direction * rad / TAU
    }
    #[inline]
    pub fn turns_to_rad(&self, turns: f64) -> f64 {
        self.direction * turns * TAU
    }
    /// Torque at the joint ↔ at the servo output (same magnitude, N·m).
    #[inline]
    pub fn torque_to_servo(&self, nm: f64) -> f64 {
        self.direction * nm
    }
    #[inline]
    pub fn torque_from_servo(&self, nm: f64) -> f64 {
        self.direction * nm
    }
}

/// A position-mode command in joint units. `None` leaves a field out of the
/// frame (the servo uses its default); `Some(NaN)` sends NaN, which moteus reads
/// as "unset" (e.g. position NaN: hold velocity only; max torque NaN: the
/// configured maximum).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PositionTarget {
    pub position_rad: Option<f64>,
    pub velocity_rad_s: Option<f64>,
    pub feedforward_torque_nm: Option<f64>,
    pub kp_scale: Option<f64>,
    pub kd_scale: Option<f64>,
    pub max_torque_nm: Option<f64>,
    pub watchdog_timeout_s: Option<f64>,
    pub velocity_limit_rad_s: Option<f64>,
    pub accel_limit_rad_s2: Option<f64>,
}

/// What to tell one servo this cycle.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum ServoCommand {
    /// Only ask for its state.
    #[default]
    Query,
    /// Stop: the servo goes to stopped mode (no torque).
    Stop,
    /// Position mode.
    Position(PositionTarget),
    /// Zero-velocity mode (12): damping only, `−kd·kd_scale·v`, with no
    /// watchdog on the servo (it keeps damping if the host goes silent): what
    /// a fault or an e-stop leaves the joints in.
    Damp { kd_scale: f64 },
}

impl ServoCommand {
    /// Checks the command's values before they reach the wire.
    pub fn check(&self, addr: ServoAddress, limits: &CommandLimits) -> Result<(), CommandError> {
        match self {
            ServoCommand::Position(t) => t.check(addr, limits),
            ServoCommand::Damp { kd_scale } if !(0.0..=1.0).contains(kd_scale) => {
                Err(CommandError::Refused { bus: addr.bus, id: addr.id, field: "kd_scale", value: *kd_scale, why: "scales must be in [0, 1]" })
            }
            _ => Ok(()),
        }
    }
}

/// Limits no command may exceed (from the configuration).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CommandLimits {
    pub max_torque_nm: f64,
    pub max_velocity_rad_s: f64,
    pub max_watchdog_timeout_s: f64,
}

/// Why a command was refused before it reached the wire.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CommandError {
    #[error("servo {id} on bus {bus}: {field} = {value} is not allowed: {why}")]
    Refused { bus: u8, id: u8, field: &'static str, value: f64, why: &'static str },
}

impl PositionTarget {
    /// Checks every field: finite or NaN where moteus allows NaN, inside `limits`.
    pub fn check(&self, addr: ServoAddress, limits: &CommandLimits) -> Result<(), CommandError> {
        let refuse = |field, value, why| Err(CommandError::Refused { bus: addr.bus, id: addr.id, field, value, why });
        let fields: [(&'static str, Option<f64>, bool); 9] = [
            ("position_rad", self.position_rad, true),
            ("velocity_rad_s", self.velocity_rad_s, true),
            ("feedforward_torque_nm", self.feedforward_torque_nm, false),
            ("kp_scale", self.kp_scale, false),
            ("kd_scale", self.kd_scale, false),
            ("max_torque_nm", self.max_torque_nm, false),
            // NaN would tell moteus "no watchdog": never allowed from here
            ("watchdog_timeout_s", self.watchdog_timeout_s, false),
            ("velocity_limit_rad_s", self.velocity_limit_rad_s, true),
            ("accel_limit_rad_s2", self.accel_limit_rad_s2, true),
        ];
        for (field, v, nan_ok) in fields {
            let Some(v) = v else { continue };
            if v.is_nan() && !nan_ok {
                return refuse(field, v, "NaN is not a value here");
            }
            if v.is_infinite() {
                return refuse(field, v, "infinite");
            }
        }
        let pos = |v: Option<f64>| v.filter(|x| !x.is_nan());
        if let Some(t) = self.feedforward_torque_nm
            && t.abs() > limits.max_torque_nm
        {
            return refuse("feedforward_torque_nm", t, "beyond the configured maximum torque");
        }
        if let Some(t) = self.max_torque_nm
            && !(0.0..=limits.max_torque_nm).contains(&t)
        {
            return refuse("max_torque_nm", t, "outside [0, configured maximum torque]");
        }
        for (field, v) in [("kp_scale", self.kp_scale), ("kd_scale", self.kd_scale)] {
            if let Some(s) = v
                && !(0.0..=1.0).contains(&s)
            {
                return refuse(field, s, "scales must be in [0, 1]");
            }
        }
        if let Some(v) = pos(self.velocity_rad_s)
            && v.abs() > limits.max_velocity_rad_s
        {
            return refuse("velocity_rad_s", v, "beyond the configured maximum velocity");
        }
        if let Some(v) = pos(self.velocity_limit_rad_s)
            && !(v > 0.0 && v <= limits.max_velocity_rad_s)
        {
            return refuse("velocity_limit_rad_s", v, "outside (0, configured maximum velocity]");
        }
        if let Some(v) = pos(self.accel_limit_rad_s2)
            && v <= 0.0
        {
            return refuse("accel_limit_rad_s2", v, "must be positive");
        }
        if let Some(v) = pos(self.watchdog_timeout_s)
            && !(v > 0.0 && v <= limits.max_watchdog_timeout_s)
        {
            return refuse("watchdog_timeout_s", v, "outside (0, configured watchdog timeout]");
        }
        Ok(())
    }

    /// The moteus command in output revolutions.
    pub fn to_moteus(&self, units: &JointUnits) -> PositionCommand {
        let f = |v: Option<f64>, conv: &dyn Fn(f64) -> f64| v.map(|x| conv(x) as f32);
        let turns = |x: f64| units.rad_to_turns(x);
        let turns_abs = |x: f64| x / TAU; // limits are magnitudes: no direction
        let torque = |x: f64| units.torque_to_servo(x);
        let id = |x: f64| x;
        let mut c = PositionCommand::new();
        c.position = f(self.position_rad, &turns);
        c.velocity = f(self.velocity_rad_s, &turns);
        c.feedforward_torque = f(self.feedforward_torque_nm, &torque);
        c.kp_scale = f(self.kp_scale, &id);
        c.kd_scale = f(self.kd_scale, &id);
        c.maximum_torque = f(self.max_torque_nm, &id);
        c.watchdog_timeout = f(self.watchdog_timeout_s, &id);
        c.velocity_limit = f(self.velocity_limit_rad_s, &turns_abs);
        c.accel_limit = f(self.accel_limit_rad_s2, &turns_abs);
        c
    }
}

/// Resolutions for the query every frame carries. Defaults: mode int8,
/// position/velocity/torque float, voltage/temperature/fault int8 (moteus' own
/// default query, which mjbots' Python library also uses).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct QueryResolutions {
    pub mode: Resolution,
    pub position: Resolution,
    pub velocity: Resolution,
    pub torque: Resolution,
    pub voltage: Resolution,
    pub temperature: Resolution,
    pub fault: Resolution,
    /// Register 0x00c: whether the servo still knows its output position (a
    /// power-cycled servo does not), read every cycle so homing is never skipped.
    pub home_state: Resolution,
}

impl Default for QueryResolutions {
    fn default() -> Self {
        QueryResolutions {
            mode: Resolution::Int8,
            position: Resolution::Float,
            velocity: Resolution::Float,
            torque: Resolution::Float,
            voltage: Resolution::Int8,
            temperature: Resolution::Int8,
            fault: Resolution::Int8,
            home_state: Resolution::Int8,
        }
    }
}

impl QueryResolutions {
    pub fn format(&self) -> QueryFormat {
        let mut q = QueryFormat::default();
        q.mode = self.mode;
        q.position = self.position;
        q.velocity = self.velocity;
        q.torque = self.torque;
        q.q_current = Resolution::Ignore;
        q.d_current = Resolution::Ignore;
        q.abs_position = Resolution::Ignore;
        q.power = Resolution::Ignore;
        q.motor_temperature = Resolution::Ignore;
        q.trajectory_complete = Resolution::Ignore;
        q.home_state = self.home_state;
        q.voltage = self.voltage;
        q.temperature = self.temperature;
        q.fault = self.fault;
        q
    }
}

/// Register 0x00c's values: how a servo knows its output position.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HomeState {
    /// Relative only: no absolute reference at all.
    Relative,
    /// Latched at power-up from the rotor's encoder: right only modulo one rotor
    /// turn at the output (1/19 rev behind 19:1) until re-zeroed.
    Rotor,
    /// Re-zeroed (`d cfg-set-output`, set-output nearest/exact): absolute.
    Output,
}

/// Encodes a query for a servo's home state (register 0x00c) alone.
pub fn encode_home_state_query(addr: ServoAddress, frame: &mut CanFdFrame) {
    *frame = CanFdFrame::new();
    frame.arbitration_id = calculate_arbitration_id(0, addr.id as i8, 0, true);
    frame.channel = Some(addr.bus as usize);
    let mut q = QueryFormat::default();
    (q.mode, q.position, q.velocity, q.torque, q.voltage, q.temperature, q.fault) =
        (Resolution::Ignore, Resolution::Ignore, Resolution::Ignore, Resolution::Ignore, Resolution::Ignore, Resolution::Ignore, Resolution::Ignore);
    q.home_state = Resolution::Int8;
    q.serialize(frame);
}

/// The home state in a reply from servo `id`, if the reply is its and carries register 0x00c.
pub fn decode_home_state(frame: &CanFdFrame, id: u8) -> Option<HomeState> {
    if reply_source(frame.arbitration_id).ok()? != id {
        return None;
    }
    moteus_protocol::parse_frame(frame.payload()).find_map(|s| match s {
        moteus_protocol::Subframe::Register { subframe_type: moteus_protocol::SubframeType::Response, register: 0x00c, value: Some(v), .. } => match v.to_i32() {
            0 => Some(HomeState::Relative),
            1 => Some(HomeState::Rotor),
            2 => Some(HomeState::Output),
            _ => None,
        },
        _ => None,
    })
}

/// A servo's state in joint units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ServoState {
    pub mode: Mode,
    pub position_rad: f64,
    pub velocity_rad_s: f64,
    pub torque_nm: f64,
    pub voltage_v: f64,
    pub temperature_c: f64,
    /// moteus fault code (0: none; e.g. 102: limiting to the commanded max torque... see moteus' docs).
    pub fault: i8,
    /// Register 0x00c, when the query asks for it.
    pub home_state: Option<HomeState>,
}

impl Default for ServoState {
    fn default() -> Self {
        ServoState { mode: Mode::Stopped, position_rad: f64::NAN, velocity_rad_s: f64::NAN, torque_nm: f64::NAN, voltage_v: f64::NAN, temperature_c: f64::NAN, fault: 0, home_state: None }
    }
}

/// Encodes one servo's command and query into `frame` (one frame per servo per cycle).
/// The arbitration id asks for a reply; the source id is 0 (the host).
pub fn encode(addr: ServoAddress, cmd: &ServoCommand, units: &JointUnits, position_format: &PositionFormat, query: &QueryFormat, frame: &mut CanFdFrame) {
    *frame = CanFdFrame::new();
    frame.arbitration_id = calculate_arbitration_id(0, addr.id as i8, 0, true);
    frame.channel = Some(addr.bus as usize);
    match cmd {
        ServoCommand::Query => {}
        ServoCommand::Stop => StopCommand::serialize(frame),
        ServoCommand::Position(t) => t.to_moteus(units).serialize(frame, position_format),
        ServoCommand::Damp { kd_scale } => {
            let mut c = ZeroVelocityCommand::new();
            c.kd_scale = Some(*kd_scale as f32);
            c.serialize(frame, &ZeroVelocityFormat::default());
        }
    }
    query.serialize(frame);
}

/// Why a received frame is not a usable reply.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum ReplyError {
    #[error("arbitration id {0:#x} is not a reply to the host (destination must be 0)")]
    NotForUs(u32),
    #[error("reply from servo {0} has no data")]
    Empty(u8),
    #[error("reply from servo {id} lacks register {register:#05x} that the query asked for")]
    Missing { id: u8, register: u16 },
}

/// The servo id a reply comes from, if the frame is addressed to the host.
pub fn reply_source(arbitration_id: u32) -> Result<u8, ReplyError> {
    let (source, dest, _prefix) = parse_arbitration_id(arbitration_id);
    if dest != 0 || source <= 0 {
        return Err(ReplyError::NotForUs(arbitration_id));
    }
    Ok(source as u8)
}

/// Decodes a query reply into joint units. Every register `expected` asks for
/// (the query that was sent) must be in the reply, or it is malformed.
pub fn decode_reply(frame: &CanFdFrame, units: &JointUnits, expected: &QueryResolutions) -> Result<(u8, ServoState), ReplyError> {
    let id = reply_source(frame.arbitration_id)?;
    if frame.size == 0 {
        return Err(ReplyError::Empty(id));
    }
    let r = QueryResult::parse(frame);
    // registers 0x000..0x00f present in the reply, as a bit set
    let mut present = 0u32;
    for s in moteus_protocol::parse_frame(frame.payload()) {
        if let moteus_protocol::Subframe::Register { subframe_type: moteus_protocol::SubframeType::Response, register, .. } = s
            && register < 32
        {
            present |= 1 << register;
        }
    }
    let e = expected;
    for (reg, res) in [(0u16, e.mode), (1, e.position), (2, e.velocity), (3, e.torque), (0x0c, e.home_state), (0x0d, e.voltage), (0x0e, e.temperature), (0x0f, e.fault)] {
        if res != Resolution::Ignore && present & (1 << reg) == 0 {
            return Err(ReplyError::Missing { id, register: reg });
        }
    }
    Ok((
        id,
        ServoState {
            mode: r.mode,
            position_rad: units.turns_to_rad(r.position as f64),
            velocity_rad_s: units.turns_to_rad(r.velocity as f64),
            torque_nm: units.torque_from_servo(r.torque as f64),
            voltage_v: r.voltage as f64,
            temperature_c: r.temperature as f64,
            fault: r.fault,
            home_state: (e.home_state != Resolution::Ignore).then_some(match r.home_state {
                moteus_protocol::HomeState::Relative => HomeState::Relative,
                moteus_protocol::HomeState::Rotor => HomeState::Rotor,
                moteus_protocol::HomeState::Output => HomeState::Output,
                // a value this build does not know: not trusted as homed
                _ => HomeState::Relative,
            }),
        },
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unit_conversion_round_trips_with_direction() {
        for d in [1i8, -1] {
            let u = JointUnits::new(d);
            assert!((u.rad_to_turns(TAU / 4.0) - 0.25 * d as f64).abs() < 1e-15);
            assert!((u.turns_to_rad(u.rad_to_turns(1.2345)) - 1.2345).abs() < 1e-15);
            assert_eq!(u.torque_from_servo(u.torque_to_servo(3.0)), 3.0);
        }
        let t = PositionTarget { position_rad: Some(TAU), velocity_rad_s: Some(-TAU), velocity_limit_rad_s: Some(TAU), feedforward_torque_nm: Some(2.0), ..Default::default() }
            .to_moteus(&JointUnits::new(-1));
        assert_eq!((t.position, t.velocity, t.velocity_limit, t.feedforward_torque), (Some(-1.0), Some(1.0), Some(1.0), Some(-2.0)));
    }

    #[test]
    fn limits_are_enforced_before_the_wire() {
        let lim = CommandLimits { max_torque_nm: 32.3, max_velocity_rad_s: 62.8, max_watchdog_timeout_s: 0.1 };
        let a = ServoAddress { bus: 1, id: 11 };
        assert!(PositionTarget { position_rad: Some(f64::NAN), max_torque_nm: Some(10.0), ..Default::default() }.check(a, &lim).is_ok());
        let e = PositionTarget { max_torque_nm: Some(40.0), ..Default::default() }.check(a, &lim).unwrap_err();
        assert_eq!(e.to_string(), "servo 11 on bus 1: max_torque_nm = 40 is not allowed: outside [0, configured maximum torque]");
        assert!(PositionTarget { feedforward_torque_nm: Some(f64::NAN), ..Default::default() }.check(a, &lim).is_err());
        assert!(PositionTarget { position_rad: Some(f64::INFINITY), ..Default::default() }.check(a, &lim).is_err());
        assert!(PositionTarget { kp_scale: Some(1.5), ..Default::default() }.check(a, &lim).is_err());
        assert!(PositionTarget { watchdog_timeout_s: Some(1.0), ..Default::default() }.check(a, &lim).is_err());
        assert!(PositionTarget { watchdog_timeout_s: Some(f64::NAN), ..Default::default() }.check(a, &lim).is_err(), "NaN disables the watchdog");
    }
}
