//! The cycle frame: one control cycle's complete input, its complete output,
//! the raw CAN frames of its exchange and the loop's timing, as one fixed-size
//! `#[repr(C)]` value with no pointers and no padding.
//!
//! It is the state bus's payload (iceoryx2 zero-copy) and, byte for byte, the
//! log's cycle message: the bytes are the little-endian `repr(C)` layout
//! (the Pi and the x86-64 hosts are both little-endian), every field a number,
//! so any byte string of the right length is a value — decoding checks only the
//! magic, version and size, and then the codes when the input is turned back
//! into the controller's types for replay.

use iceoryx2::prelude::ZeroCopySend;
use quad_can::{HomeState, Mode, PositionTarget, ServoCommand, ServoState};
use quad_config::{LEGS, SERVOS, ServoId};
use quad_control::{
    CommandResult, ConfKey, CycleInput, CycleOutput, CycleRecord, DiagAck, DiagAction, DiagRequest, FaultCause, Gait, ImuInput, OperatorCommand, PostureRequest, Refusal, Request, ServoInput, State,
    Step,
};

#[cfg(target_endian = "big")]
compile_error!("the cycle frame's byte layout is little-endian");

/// "QCYC": the first four bytes of every frame.
pub const MAGIC: u32 = u32::from_le_bytes(*b"QCYC");
/// Bumped whenever the layout changes; a reader refuses any other.
pub const VERSION: u32 = 3;

/// Types whose bytes are their value: `repr(C)`, numbers only, no padding
/// (each checked by a size assertion below).
///
/// # Safety
/// Implement only for such types.
pub unsafe trait Pod: Copy + 'static {}

/// The value's bytes.
pub fn bytes_of<T: Pod>(v: &T) -> &[u8] {
    // SAFETY: `T: Pod` has no padding, so every byte is initialised.
    unsafe { std::slice::from_raw_parts(v as *const T as *const u8, std::mem::size_of::<T>()) }
}

/// Reads a value from exactly `size_of::<T>()` bytes.
pub fn from_bytes<T: Pod>(b: &[u8]) -> Option<T> {
    (b.len() == std::mem::size_of::<T>()).then(|| {
        // SAFETY: every bit pattern is a valid `T: Pod` (numbers only); the read is unaligned.
        unsafe { std::ptr::read_unaligned(b.as_ptr() as *const T) }
    })
}

macro_rules! pod {
    ($t:ty, $size:expr) => {
        // SAFETY: repr(C), numeric fields only; the size assertion proves there is no padding.
        unsafe impl Pod for $t {}
        const _: () = assert!(std::mem::size_of::<$t>() == $size, concat!(stringify!($t), " has padding"));
    };
}

/// One servo's reply as the scheduler saw it.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
pub struct ServoIn {
    pub position_rad: f64,
    pub velocity_rad_s: f64,
    pub torque_nm: f64,
    pub voltage_v: f64,
    pub temperature_c: f64,
    pub fresh: u8,
    /// 0: never a good reply (the state fields are meaningless).
    pub has_state: u8,
    pub mode: u8,
    pub fault: i8,
    /// Register 0x00c: 0 not read, 1 relative, 2 rotor, 3 output.
    pub home_state: u8,
    pub _pad: [u8; 3],
}
pod!(ServoIn, 48);

#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
pub struct ImuIn {
    pub attitude_wxyz: [f64; 4],
    pub rate_rad_s: [f64; 3],
    pub accel_mps2: [f64; 3],
    pub valid: u8,
    pub _pad: [u8; 7],
}
pod!(ImuIn, 88);

/// Request codes (`CommandIn::request`).
pub mod request {
    pub const NONE: u8 = 0;
    pub const STAND: u8 = 1;
    pub const SIT: u8 = 2;
    pub const POSTURE: u8 = 3;
    pub const WALK: u8 = 4;
    pub const STOP: u8 = 5;
    pub const ESTOP: u8 = 6;
    pub const CLEAR: u8 = 7;
    pub const HOME: u8 = 8;
}

/// The operator command: posture `[height, roll, pitch, yaw]` (bit i of
/// `present` set where given) or walk `[vx, vy, yaw rate, 0]`.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
pub struct CommandIn {
    pub values: [f64; 4],
    pub seq: u32,
    pub request: u8,
    pub gait: u8,
    pub present: u8,
    pub _pad: u8,
}
pod!(CommandIn, 40);

#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
pub struct CycleIn {
    pub time_ns: u64,
    pub servos: [ServoIn; SERVOS],
    pub imu: ImuIn,
    pub command: CommandIn,
    pub overrun_streak: u32,
    pub diag_ack_seq: u32,
    pub bus_errors: [u16; 9],
    /// 0: no acknowledgement this cycle, 1: ok, 2: refused.
    pub diag_ack: u8,
    pub _pad: [u8; 5],
}
pod!(CycleIn, 8 + 48 * SERVOS + 88 + 40 + 8 + 24);

/// Command kinds (`ServoOut::kind`).
pub mod command {
    pub const QUERY: u8 = 0;
    pub const STOP: u8 = 1;
    pub const POSITION: u8 = 2;
    pub const DAMP: u8 = 3;
}

/// One servo command: for `POSITION` the nine fields of `PositionTarget` in
/// declaration order (bit i of `present`: field i given); for `DAMP` `values[0]`
/// is kd_scale.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
pub struct ServoOut {
    pub values: [f64; 9],
    pub present: u16,
    pub kind: u8,
    pub _pad: [u8; 5],
}
pod!(ServoOut, 80);

#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
pub struct DiagOut {
    pub value: f64,
    pub seq: u32,
    /// 0: none, 1: `d cfg-set-output`, 2: `conf set`.
    pub kind: u8,
    pub servo: u8,
    /// 0: servopos.position_min, 1: servopos.position_max.
    pub key: u8,
    pub _pad: u8,
}
pod!(DiagOut, 16);

/// The controller's cycle record, flattened.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
pub struct RecordOut {
    pub target_height_m: f64,
    pub target_rpy_rad: [f64; 3],
    pub static_margin_m: f64,
    pub margin_k: f64,
    pub q_cmd_rad: [f64; SERVOS],
    pub tau_ff_nm: [f64; SERVOS],
    pub foot_force_n: [[f64; 3]; LEGS],
    pub est_height_m: f64,
    pub est_velocity_mps: [f64; 3],
    pub est_rpy_rad: [f64; 3],
    pub est_feet_m: [[f64; 3]; LEGS],
    pub est_feet_vel_mps: [[f64; 3]; LEGS],
    pub est_foot_force_n: [[f64; 3]; LEGS],
    pub est_battery_v: f64,
    /// The fault's numbers (see `fault_kind`): rad/limit, volts/limit, joint bounds, error.
    pub fault_values: [f64; 3],
    /// A refusal's value, lower, upper; a clamped walk's velocity.
    pub refusal_values: [f64; 3],
    pub cycle: u64,
    pub time_ns: u64,
    pub limit_code_cycles: u64,
    pub lift_offs: u64,
    /// Touchdowns sensed above / below the planned footfall (a step up, a step down).
    pub touchdowns_early: u64,
    pub touchdowns_late: u64,
    pub ground_not_found: u64,
    pub bus_errors: u64,
    pub command_seq: u32,
    /// A fault's count (misses, cycles, streak).
    pub fault_count: u32,
    pub state: u8,
    pub step: u8,
    pub homed: u8,
    /// 0: none, else 1 + the index in `FAULT_KINDS`.
    pub fault_kind: u8,
    pub fault_servo: u8,
    pub fault_can_id: u8,
    /// Fault code, mode, bus or leg, by kind.
    pub fault_code: u8,
    /// 0: none, 1: accepted, 2: refused, 3: accepted with its velocity clamped.
    pub command_result: u8,
    /// 0 not in state, 1 not implemented, 2 out of bounds.
    pub refusal_kind: u8,
    pub refusal_state: u8,
    pub contacts: [u8; LEGS],
    pub limit_code: [i8; SERVOS],
    /// NUL-padded: a non-finite fault's "what", a refusal's request or quantity.
    pub name: [u8; 24],
    /// 0: none, 1: sitting for a low battery, 2: for a hot servo.
    pub protect: u8,
    pub _pad: [u8; 5],
}
pod!(RecordOut, 8 * (1 + 3 + 2 + 12 + 12 + 12 + 1 + 3 + 3 + 12 + 12 + 12 + 1 + 3 + 3) + 8 * 8 + 8 + 10 + 4 + 12 + 24 + 1 + 5);

#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
pub struct CycleOut {
    pub commands: [ServoOut; SERVOS],
    pub diag: DiagOut,
    pub record: RecordOut,
}
pod!(CycleOut, 80 * SERVOS + 16 + std::mem::size_of::<RecordOut>());

/// One raw CAN FD frame.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
pub struct CanRaw {
    pub data: [u8; 64],
    pub arbitration_id: u32,
    pub size: u8,
    pub bus: u8,
    /// 0: no frame.
    pub present: u8,
    pub brs: u8,
}
pod!(CanRaw, 72);

impl Default for CanRaw {
    fn default() -> Self {
        CanRaw { data: [0; 64], arbitration_id: 0, size: 0, bus: 0, present: 0, brs: 0 }
    }
}

impl CanRaw {
    pub fn from_frame(f: &quad_can::CanFdFrame) -> Self {
        CanRaw { data: f.data, arbitration_id: f.arbitration_id, size: f.size, bus: f.channel.unwrap_or(0).min(255) as u8, present: 1, brs: matches!(f.brs, moteus_protocol::Toggle::ForceOn) as u8 }
    }
    pub fn payload(&self) -> &[u8] {
        &self.data[..(self.size as usize).min(64)]
    }
}

/// The exchange's raw frames per servo: what was sent, the reply taken.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
pub struct CanTap {
    pub sent: [CanRaw; SERVOS],
    pub received: [CanRaw; SERVOS],
}
pod!(CanTap, 72 * 2 * SERVOS);

/// The loop's own numbers for the cycle (zero where a runner has none, e.g.
/// lockstep has no wake-up latency).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
pub struct LoopTiming {
    pub period_ns: u64,
    /// How late the loop woke after its deadline.
    pub wake_late_ns: u64,
    /// The bus exchange (send, collect replies).
    pub bus_ns: u64,
    /// The cycle function.
    pub compute_ns: u64,
    pub overruns: u64,
    pub replies: u32,
    pub missing: u32,
    pub malformed: u32,
    pub late: u32,
    pub stray: u32,
    pub _pad: u32,
}
pod!(LoopTiming, 8 * 5 + 4 * 6);

/// One cycle, complete.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("quad::CycleFrame/1")]
pub struct CycleFrame {
    pub magic: u32,
    pub version: u32,
    /// The controller's cycle number (1, 2, …): gaps are cycles a reader missed.
    pub cycle: u64,
    pub input: CycleIn,
    pub output: CycleOut,
    pub can: CanTap,
    pub timing: LoopTiming,
}
pod!(CycleFrame, 16 + std::mem::size_of::<CycleIn>() + std::mem::size_of::<CycleOut>() + std::mem::size_of::<CanTap>() + std::mem::size_of::<LoopTiming>());

/// Why bytes are not a cycle frame, or a frame's input not a cycle input.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FrameError {
    #[error("a cycle frame is {expected} bytes, this one {got}")]
    Size { expected: usize, got: usize },
    #[error("not a cycle frame (magic {0:#010x})")]
    Magic(u32),
    #[error("cycle frame layout version {got}; this build reads version {VERSION} only")]
    Version { got: u32 },
    #[error("cycle frame: {field} = {value} is not a valid code")]
    Code { field: &'static str, value: u32 },
}

impl CycleFrame {
    /// The frame of one cycle: its input and the controller's output.
    pub fn new(input: &CycleInput, output: &CycleOutput) -> Self {
        CycleFrame {
            magic: MAGIC,
            version: VERSION,
            cycle: output.record.cycle,
            input: CycleIn::from_input(input),
            output: CycleOut::from_output(output),
            can: CanTap::default(),
            timing: LoopTiming::default(),
        }
    }

    /// Fills the raw frames from the bus's last exchange.
    pub fn tap(&mut self, sent: &[quad_can::CanFdFrame], received: &[Option<quad_can::CanFdFrame>]) {
        for (d, s) in self.can.sent.iter_mut().zip(sent) {
            *d = CanRaw::from_frame(s);
        }
        for (d, r) in self.can.received.iter_mut().zip(received) {
            *d = r.as_ref().map_or_else(CanRaw::default, CanRaw::from_frame);
        }
    }

    pub fn as_bytes(&self) -> &[u8] {
        bytes_of(self)
    }

    pub fn from_bytes(b: &[u8]) -> Result<Self, FrameError> {
        let expected = std::mem::size_of::<Self>();
        if b.len() >= 8 {
            let magic = u32::from_le_bytes([b[0], b[1], b[2], b[3]]);
            if magic != MAGIC {
                return Err(FrameError::Magic(magic));
            }
            let version = u32::from_le_bytes([b[4], b[5], b[6], b[7]]);
            if version != VERSION {
                return Err(FrameError::Version { got: version });
            }
        }
        from_bytes::<Self>(b).ok_or(FrameError::Size { expected, got: b.len() })
    }
}

fn opt(v: Option<f64>, bit: u8, present: &mut u16) -> f64 {
    match v {
        Some(x) => {
            *present |= 1 << bit;
            x
        }
        None => 0.0,
    }
}

fn get(values: &[f64], present: u16, bit: u8) -> Option<f64> {
    (present & (1 << bit) != 0).then(|| values[bit as usize])
}

fn mode_from(code: u8) -> Result<Mode, FrameError> {
    Mode::try_from(code).map_err(|_| FrameError::Code { field: "servo mode", value: code as u32 })
}

impl CycleIn {
    pub fn from_input(i: &CycleInput) -> Self {
        let mut c = CycleIn { time_ns: i.time_ns, overrun_streak: i.overrun_streak, bus_errors: i.bus_errors, ..Default::default() };
        for (d, s) in c.servos.iter_mut().zip(&i.servos) {
            let st = s.state.unwrap_or_default();
            *d = ServoIn {
                position_rad: st.position_rad,
                velocity_rad_s: st.velocity_rad_s,
                torque_nm: st.torque_nm,
                voltage_v: st.voltage_v,
                temperature_c: st.temperature_c,
                fresh: s.fresh as u8,
                has_state: s.state.is_some() as u8,
                mode: u8::from(st.mode),
                fault: st.fault,
                home_state: match st.home_state {
                    None => 0,
                    Some(HomeState::Relative) => 1,
                    Some(HomeState::Rotor) => 2,
                    Some(HomeState::Output) => 3,
                },
                _pad: [0; 3],
            };
        }
        c.imu = ImuIn { attitude_wxyz: i.imu.attitude_wxyz, rate_rad_s: i.imu.rate_rad_s, accel_mps2: i.imu.accel_mps2, valid: i.imu.valid as u8, _pad: [0; 7] };
        c.command = CommandIn::from_command(&i.command);
        if let Some(a) = i.diag_ack {
            c.diag_ack = if a.ok { 1 } else { 2 };
            c.diag_ack_seq = a.seq;
        }
        c
    }

    /// The controller's input again, exactly (`from_input` ∘ `to_input` is the identity).
    pub fn to_input(&self) -> Result<CycleInput, FrameError> {
        let mut i = CycleInput { time_ns: self.time_ns, overrun_streak: self.overrun_streak, bus_errors: self.bus_errors, ..Default::default() };
        for (d, s) in i.servos.iter_mut().zip(&self.servos) {
            let state = match s.has_state {
                0 => None,
                1 => Some(ServoState {
                    mode: mode_from(s.mode)?,
                    position_rad: s.position_rad,
                    velocity_rad_s: s.velocity_rad_s,
                    torque_nm: s.torque_nm,
                    voltage_v: s.voltage_v,
                    temperature_c: s.temperature_c,
                    fault: s.fault,
                    home_state: match s.home_state {
                        0 => None,
                        1 => Some(HomeState::Relative),
                        2 => Some(HomeState::Rotor),
                        3 => Some(HomeState::Output),
                        v => return Err(FrameError::Code { field: "servo home_state", value: v as u32 }),
                    },
                }),
                v => return Err(FrameError::Code { field: "servo has_state", value: v as u32 }),
            };
            *d = ServoInput { fresh: flag(s.fresh, "servo fresh")?, state };
        }
        let m = &self.imu;
        i.imu = ImuInput { valid: flag(m.valid, "imu valid")?, attitude_wxyz: m.attitude_wxyz, rate_rad_s: m.rate_rad_s, accel_mps2: m.accel_mps2 };
        i.command = self.command.to_command()?;
        i.diag_ack = match self.diag_ack {
            0 => None,
            1 | 2 => Some(DiagAck { seq: self.diag_ack_seq, ok: self.diag_ack == 1 }),
            v => return Err(FrameError::Code { field: "diag_ack", value: v as u32 }),
        };
        Ok(i)
    }
}

fn flag(v: u8, field: &'static str) -> Result<bool, FrameError> {
    match v {
        0 => Ok(false),
        1 => Ok(true),
        _ => Err(FrameError::Code { field, value: v as u32 }),
    }
}

impl CommandIn {
    pub fn from_command(c: &OperatorCommand) -> Self {
        let mut o = CommandIn { seq: c.seq, ..Default::default() };
        o.request = match c.request {
            Request::None => request::NONE,
            Request::Stand => request::STAND,
            Request::Sit => request::SIT,
            Request::Posture(p) => {
                for (k, v) in [p.height_m, p.roll_rad, p.pitch_rad, p.yaw_rad].into_iter().enumerate() {
                    if let Some(x) = v {
                        o.values[k] = x;
                        o.present |= 1 << k;
                    }
                }
                request::POSTURE
            }
            Request::Walk { gait, velocity } => {
                o.gait = match gait {
                    Gait::Trot => 0,
                    Gait::Crawl => 1,
                };
                o.values[..3].copy_from_slice(&velocity);
                request::WALK
            }
            Request::Stop => request::STOP,
            Request::Estop => request::ESTOP,
            Request::Clear => request::CLEAR,
            Request::Home => request::HOME,
        };
        o
    }

    pub fn to_command(&self) -> Result<OperatorCommand, FrameError> {
        let v = &self.values;
        let p = |k: usize| (self.present & (1 << k) != 0).then_some(v[k]);
        let request = match self.request {
            request::NONE => Request::None,
            request::STAND => Request::Stand,
            request::SIT => Request::Sit,
            request::POSTURE => Request::Posture(PostureRequest { height_m: p(0), roll_rad: p(1), pitch_rad: p(2), yaw_rad: p(3) }),
            request::WALK => Request::Walk {
                gait: match self.gait {
                    0 => Gait::Trot,
                    1 => Gait::Crawl,
                    g => return Err(FrameError::Code { field: "gait", value: g as u32 }),
                },
                velocity: [v[0], v[1], v[2]],
            },
            request::STOP => Request::Stop,
            request::ESTOP => Request::Estop,
            request::CLEAR => Request::Clear,
            request::HOME => Request::Home,
            r => return Err(FrameError::Code { field: "request", value: r as u32 }),
        };
        Ok(OperatorCommand { seq: self.seq, request })
    }
}

impl ServoOut {
    pub fn from_command(c: &ServoCommand) -> Self {
        let mut o = ServoOut::default();
        match *c {
            ServoCommand::Query => o.kind = command::QUERY,
            ServoCommand::Stop => o.kind = command::STOP,
            ServoCommand::Damp { kd_scale } => {
                o.kind = command::DAMP;
                o.values[0] = kd_scale;
            }
            ServoCommand::Position(t) => {
                o.kind = command::POSITION;
                let fields = [t.position_rad, t.velocity_rad_s, t.feedforward_torque_nm, t.kp_scale, t.kd_scale, t.max_torque_nm, t.watchdog_timeout_s, t.velocity_limit_rad_s, t.accel_limit_rad_s2];
                for (k, f) in fields.into_iter().enumerate() {
                    o.values[k] = opt(f, k as u8, &mut o.present);
                }
            }
        }
        o
    }

    /// The command again (for readers of logs).
    pub fn to_command(&self) -> Result<ServoCommand, FrameError> {
        let (v, p) = (&self.values, self.present);
        Ok(match self.kind {
            command::QUERY => ServoCommand::Query,
            command::STOP => ServoCommand::Stop,
            command::DAMP => ServoCommand::Damp { kd_scale: v[0] },
            command::POSITION => ServoCommand::Position(PositionTarget {
                position_rad: get(v, p, 0),
                velocity_rad_s: get(v, p, 1),
                feedforward_torque_nm: get(v, p, 2),
                kp_scale: get(v, p, 3),
                kd_scale: get(v, p, 4),
                max_torque_nm: get(v, p, 5),
                watchdog_timeout_s: get(v, p, 6),
                velocity_limit_rad_s: get(v, p, 7),
                accel_limit_rad_s2: get(v, p, 8),
            }),
            k => return Err(FrameError::Code { field: "command kind", value: k as u32 }),
        })
    }
}

/// The fault kinds in code order (`RecordOut::fault_kind` = 1 + index).
pub const FAULT_KINDS: [&str; 15] = [
    "servo_lost",
    "servo_fault",
    "servo_reset",
    "bus_failed",
    "tilt",
    "imu_lost",
    "overruns",
    "battery",
    "joint_out_of_bounds",
    "non_finite",
    "joint_tracking",
    "homing_timeout",
    "diagnostic",
    "kinematics",
    "servo_supply",
];

fn name24(s: &str) -> [u8; 24] {
    let mut n = [0u8; 24];
    let b = s.as_bytes();
    let k = b.len().min(24);
    n[..k].copy_from_slice(&b[..k]);
    n
}

/// The NUL-padded name as text.
pub fn name_str(n: &[u8]) -> &str {
    let end = n.iter().position(|&c| c == 0).unwrap_or(n.len());
    std::str::from_utf8(&n[..end]).unwrap_or("?")
}

pub fn state_code(s: State) -> u8 {
    State::ALL.iter().position(|&x| x == s).unwrap_or(0) as u8
}

pub fn state_of(code: u8) -> Option<State> {
    State::ALL.get(code as usize).copied()
}

/// Steps in code order.
pub const STEPS: [Step; 10] = [Step::None, Step::StopAll, Step::Knees, Step::Rezero, Step::ServoLimits, Step::JointMove, Step::FootMove, Step::ControlledStop, Step::Damping, Step::None];

fn step_code(s: Step) -> u8 {
    STEPS.iter().position(|&x| x == s).unwrap_or(0) as u8
}

pub fn step_of(code: u8) -> Step {
    STEPS.get(code as usize).copied().unwrap_or(Step::None)
}

impl CycleOut {
    pub fn from_output(o: &CycleOutput) -> Self {
        let mut c = CycleOut { commands: o.commands.map(|c| ServoOut::from_command(&c)), diag: DiagOut::default(), record: RecordOut::from_record(&o.record) };
        if let Some(DiagRequest { seq, servo, action }) = o.diag {
            c.diag.seq = seq;
            c.diag.servo = servo.index() as u8;
            match action {
                DiagAction::SetOutput { position_rev } => {
                    c.diag.kind = 1;
                    c.diag.value = position_rev;
                }
                DiagAction::ConfSet { key, value } => {
                    c.diag.kind = 2;
                    c.diag.key = match key {
                        ConfKey::PositionMin => 0,
                        ConfKey::PositionMax => 1,
                    };
                    c.diag.value = value;
                }
            }
        }
        c
    }
}

impl RecordOut {
    pub fn from_record(r: &CycleRecord) -> Self {
        let e = &r.estimate;
        let mut o = RecordOut {
            target_height_m: r.target_height_m,
            target_rpy_rad: r.target_rpy_rad,
            static_margin_m: r.static_margin_m,
            margin_k: r.margin_k,
            q_cmd_rad: r.q_cmd_rad,
            tau_ff_nm: r.tau_ff_nm,
            foot_force_n: r.foot_force_n,
            est_height_m: e.height_m,
            est_velocity_mps: e.velocity_mps,
            est_rpy_rad: e.rpy_rad,
            est_feet_m: e.feet_m,
            est_feet_vel_mps: e.feet_vel_mps,
            est_foot_force_n: e.foot_force_n,
            est_battery_v: e.battery_v,
            cycle: r.cycle,
            time_ns: r.time_ns,
            limit_code_cycles: r.limit_code_cycles,
            lift_offs: r.lift_offs,
            touchdowns_early: r.touchdowns_early,
            touchdowns_late: r.touchdowns_late,
            ground_not_found: r.ground_not_found,
            bus_errors: r.bus_errors,
            command_seq: r.command_seq,
            state: state_code(r.state),
            step: step_code(r.step),
            homed: r.homed as u8,
            contacts: e.contacts.map(|c| c as u8),
            limit_code: r.limit_code,
            ..Default::default()
        };
        if let Some(f) = r.fault {
            o.fault_kind = 1 + FAULT_KINDS.iter().position(|&k| k == f.kind()).unwrap_or(0) as u8;
            let servo = |s: ServoId, id: u8, o: &mut RecordOut| {
                o.fault_servo = s.index() as u8;
                o.fault_can_id = id;
            };
            match f {
                FaultCause::ServoLost { servo: s, can_id, misses } => {
                    servo(s, can_id, &mut o);
                    o.fault_count = misses;
                }
                FaultCause::ServoFault { servo: s, can_id, code } => {
                    servo(s, can_id, &mut o);
                    o.fault_code = code as u8;
                }
                FaultCause::ServoReset { servo: s, can_id, mode } => {
                    servo(s, can_id, &mut o);
                    o.fault_code = mode;
                }
                FaultCause::BusFailed { bus, cycles } => {
                    o.fault_code = bus;
                    o.fault_count = cycles;
                }
                FaultCause::Overruns { streak } => o.fault_count = streak,
                FaultCause::ImuLost { cycles } => o.fault_count = cycles,
                FaultCause::Tilt { rad, limit } => o.fault_values[..2].copy_from_slice(&[rad, limit]),
                FaultCause::Battery { volts, limit } => o.fault_values[..2].copy_from_slice(&[volts, limit]),
                FaultCause::ServoSupply { servo: s, can_id, volts, limit } => {
                    servo(s, can_id, &mut o);
                    o.fault_values[..2].copy_from_slice(&[volts, limit]);
                }
                FaultCause::JointOutOfBounds { servo: s, can_id, rad, lower, upper } => {
                    servo(s, can_id, &mut o);
                    o.fault_values = [rad, lower, upper];
                }
                FaultCause::NonFinite { what } => o.name = name24(what),
                FaultCause::Tracking { servo: s, can_id, error_rad } => {
                    servo(s, can_id, &mut o);
                    o.fault_values[0] = error_rad;
                }
                FaultCause::HomingTimeout { servo: s, can_id } | FaultCause::Diagnostic { servo: s, can_id } => servo(s, can_id, &mut o),
                FaultCause::Kinematics { leg } => o.fault_code = leg,
            }
        }
        o.protect = match r.protect {
            None => 0,
            Some(quad_control::Protect::Battery { .. }) => 1,
            Some(quad_control::Protect::Hot { .. }) => 2,
        };
        match r.command_result {
            None => {}
            Some(CommandResult::Accepted) => o.command_result = 1,
            Some(CommandResult::Clamped { velocity }) => {
                o.command_result = 3;
                o.refusal_values = velocity;
            }
            Some(CommandResult::Refused(why)) => {
                o.command_result = 2;
                match why {
                    Refusal::NotInState { request, state } => {
                        o.refusal_kind = 0;
                        o.refusal_state = state_code(state);
                        // a fault's name and a refusal's never meet: a record holds one command result
                        if r.fault.is_none() {
                            o.name = name24(request);
                        }
                    }
                    Refusal::NotImplemented { request } => {
                        o.refusal_kind = 1;
                        if r.fault.is_none() {
                            o.name = name24(request);
                        }
                    }
                    Refusal::OutOfBounds { what, value, lower, upper } => {
                        o.refusal_kind = 2;
                        o.refusal_values = [value, lower, upper];
                        if r.fault.is_none() {
                            o.name = name24(what);
                        }
                    }
                }
            }
        }
        o
    }

    pub fn state(&self) -> Option<State> {
        state_of(self.state)
    }

    pub fn fault_kind(&self) -> Option<&'static str> {
        (self.fault_kind > 0).then(|| FAULT_KINDS.get(self.fault_kind as usize - 1).copied()).flatten()
    }
}

/// Numbers compared by their bits (NaN equals the same NaN).
trait SameBits {
    fn same(&self, o: &Self) -> bool;
}
macro_rules! same_eq {
    ($($t:ty),*) => { $(impl SameBits for $t { fn same(&self, o: &Self) -> bool { self == o } })* };
}
same_eq!(u8, i8, u16, u32, u64);
impl SameBits for f64 {
    fn same(&self, o: &Self) -> bool {
        self.to_bits() == o.to_bits()
    }
}
impl<T: SameBits, const N: usize> SameBits for [T; N] {
    fn same(&self, o: &Self) -> bool {
        self.iter().zip(o).all(|(a, b)| a.same(b))
    }
}

macro_rules! first_diff {
    ($a:expr, $b:expr, $($f:ident),*) => {
        $( if !$a.$f.same(&$b.$f) { return Some(stringify!($f).to_string()); } )*
    };
}

impl CycleOut {
    /// The first field in which two outputs differ (bit for bit), named.
    pub fn first_difference(&self, o: &CycleOut) -> Option<String> {
        for (i, (a, b)) in self.commands.iter().zip(&o.commands).enumerate() {
            if !(a.kind.same(&b.kind) && a.present.same(&b.present) && a.values.same(&b.values)) {
                return Some(format!("commands[servo {i}]"));
            }
        }
        let (a, b) = (&self.diag, &o.diag);
        if !(a.kind.same(&b.kind) && a.seq.same(&b.seq) && a.servo.same(&b.servo) && a.key.same(&b.key) && a.value.same(&b.value)) {
            return Some("diag".into());
        }
        let (a, b) = (&self.record, &o.record);
        let diff = || -> Option<String> {
            first_diff!(
                a,
                b,
                cycle,
                time_ns,
                state,
                step,
                homed,
                fault_kind,
                fault_servo,
                fault_can_id,
                fault_code,
                fault_count,
                fault_values,
                command_seq,
                command_result,
                refusal_kind,
                refusal_state,
                refusal_values,
                name,
                est_height_m,
                est_velocity_mps,
                est_rpy_rad,
                est_feet_m,
                est_feet_vel_mps,
                est_foot_force_n,
                est_battery_v,
                contacts,
                target_height_m,
                target_rpy_rad,
                static_margin_m,
                margin_k,
                q_cmd_rad,
                tau_ff_nm,
                foot_force_n,
                limit_code,
                limit_code_cycles,
                lift_offs,
                touchdowns_early,
                touchdowns_late,
                ground_not_found,
                bus_errors,
                protect
            );
            None
        };
        diff().map(|f| format!("record.{f}"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn input(request: Request) -> CycleInput {
        let mut i = CycleInput { time_ns: 123_456_789, overrun_streak: 3, ..Default::default() };
        i.bus_errors[2] = 7;
        i.command = OperatorCommand { seq: 42, request };
        i.diag_ack = Some(DiagAck { seq: 9, ok: false });
        i.imu = ImuInput { valid: true, attitude_wxyz: [0.9, 0.1, -0.2, 0.3], rate_rad_s: [1e-9, -0.0, 3.0], accel_mps2: [0.1, 0.2, 9.81] };
        for (k, s) in i.servos.iter_mut().enumerate() {
            *s = ServoInput {
                fresh: k % 3 != 0,
                state: (k != 5).then_some(ServoState {
                    mode: if k == 1 { Mode::Timeout } else { Mode::Position },
                    position_rad: 0.1 * k as f64 - 0.5,
                    velocity_rad_s: if k == 4 { f64::from_bits(0x7ff8_0000_0000_1234) } else { -0.25 },
                    torque_nm: 1.5,
                    voltage_v: 24.0,
                    temperature_c: 31.5,
                    fault: if k == 7 { 102u8 as i8 } else { 0 },
                    home_state: [None, Some(HomeState::Relative), Some(HomeState::Rotor), Some(HomeState::Output)][k % 4],
                }),
            };
        }
        i
    }

    fn same_bits(a: &CycleInput, b: &CycleInput) -> bool {
        // PartialEq treats NaN as unequal: compare the frames' bytes instead
        bytes_of(&CycleIn::from_input(a)) == bytes_of(&CycleIn::from_input(b))
    }

    #[test]
    fn every_input_survives_the_frame_bit_for_bit() {
        let requests = [
            Request::None,
            Request::Stand,
            Request::Sit,
            Request::Posture(PostureRequest { height_m: Some(0.22), roll_rad: None, pitch_rad: Some(-0.05), yaw_rad: None }),
            Request::Walk { gait: Gait::Crawl, velocity: [0.1, -0.05, 0.3] },
            Request::Walk { gait: Gait::Trot, velocity: [0.5, 0.0, 0.0] },
            Request::Stop,
            Request::Estop,
            Request::Clear,
            Request::Home,
        ];
        for r in requests {
            let i = input(r);
            let back = CycleIn::from_input(&i).to_input().unwrap();
            assert!(same_bits(&i, &back), "{r:?}");
            assert_eq!(back.command, i.command);
            assert_eq!(back.diag_ack, i.diag_ack);
            assert_eq!(back.servos[5].state, None);
            assert_eq!(back.servos[4].state.unwrap().velocity_rad_s.to_bits(), 0x7ff8_0000_0000_1234, "a NaN's payload is kept");
        }
    }

    #[test]
    fn frames_round_trip_through_bytes_and_refuse_bad_ones() {
        let f = CycleFrame { magic: MAGIC, version: VERSION, cycle: 77, input: CycleIn::from_input(&input(Request::Stand)), ..Default::default() };
        let b = f.as_bytes().to_vec();
        assert_eq!(CycleFrame::from_bytes(&b).unwrap().as_bytes(), &b[..]);
        assert!(matches!(CycleFrame::from_bytes(&b[..b.len() - 1]), Err(FrameError::Size { .. })));
        let mut v = b.clone();
        v[4] = 1;
        assert_eq!(CycleFrame::from_bytes(&v), Err(FrameError::Version { got: 1 }), "an older layout is refused");
        let mut m = b.clone();
        m[0] = b'X';
        assert!(matches!(CycleFrame::from_bytes(&m), Err(FrameError::Magic(_))));
        // a code no controller type has is refused by name
        let mut bad = f;
        bad.input.command.request = 99;
        assert_eq!(bad.input.to_input(), Err(FrameError::Code { field: "request", value: 99 }));
        bad = f;
        bad.input.servos[0].mode = 200;
        assert!(matches!(bad.input.to_input(), Err(FrameError::Code { field: "servo mode", .. })));
    }

    #[test]
    fn commands_round_trip_and_differences_are_named() {
        let t = PositionTarget { position_rad: Some(0.3), velocity_rad_s: None, feedforward_torque_nm: Some(-1.0), kp_scale: Some(1.0), kd_scale: Some(0.5), ..Default::default() };
        for c in [ServoCommand::Query, ServoCommand::Stop, ServoCommand::Damp { kd_scale: 0.7 }, ServoCommand::Position(t)] {
            assert_eq!(ServoOut::from_command(&c).to_command().unwrap(), c);
        }
        let a = CycleOut { commands: [ServoOut::from_command(&ServoCommand::Position(t)); SERVOS], ..Default::default() };
        let mut b = a;
        assert_eq!(a.first_difference(&b), None);
        b.commands[3].values[0] = 0.30000000000000004;
        assert_eq!(a.first_difference(&b).as_deref(), Some("commands[servo 3]"));
        let mut c = a;
        c.record.margin_k = f64::NAN;
        assert_eq!(a.first_difference(&c).as_deref(), Some("record.margin_k"));
        // NaN against the same NaN is no difference
        let d = c;
        assert_eq!(c.first_difference(&d), None);
    }
}
