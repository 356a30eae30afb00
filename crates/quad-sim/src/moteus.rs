//! The protocol half of an emulated moteus: a register file that answers the
//! real wire protocol (parsed and encoded by `quad_can::server`) — register
//! writes and reads, mode changes, position-mode command registers, the
//! diagnostic text channel (`conf set/get/write`, `d cfg-set-output`). What
//! moves the output (the control law, physics, watchdog) is the plant's
//! (`servo.rs`): it reads [`EmulatedServo::command`] and writes the telemetry
//! fields. Values here are moteus units: output revolutions, rev/s, N·m.

use std::collections::BTreeMap;

use quad_can::server::{ServerRequest, encode_reply, parse_request};
use quad_can::{CanFdFrame, Mode};

/// The position-mode command registers (0x020–0x029), in moteus units; NaN = unset.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PositionRegisters {
    pub position: f32,
    pub velocity: f32,
    pub feedforward_torque: f32,
    pub kp_scale: f32,
    pub kd_scale: f32,
    pub maximum_torque: f32,
    pub stop_position: f32,
    pub watchdog_timeout: f32,
    pub velocity_limit: f32,
    pub accel_limit: f32,
    /// Register 0x02b: scales `servo.pid_position.ilimit`.
    pub ilimit_scale: f32,
    /// Stay-within mode's bounds (0x040, 0x041), rev; NaN: none on that side. Its
    /// feed-forward, scales, maximum torque, watchdog and ilimit scale (0x042–0x047)
    /// share the fields above.
    pub bounds_min: f32,
    pub bounds_max: f32,
    /// The other modes' registers: PWM duties (0x010–0x012), phase voltages
    /// (0x014–0x016), voltage FOC's angle, voltage and angle rate (0x018, 0x019,
    /// 0x01e; the angle in units of π rad), dq voltages (0x01a, 0x01b) and the
    /// current mode's q and d currents (0x01c, 0x01d). All 0 unless written.
    pub pwm: [f32; 3],
    pub phase_v: [f32; 3],
    pub foc_theta: f32,
    pub foc_voltage: f32,
    pub foc_theta_rate: f32,
    pub d_voltage: f32,
    pub q_voltage: f32,
    pub q_current: f32,
    pub d_current: f32,
}

impl Default for PositionRegisters {
    /// moteus' defaults when a position command leaves a register out.
    fn default() -> Self {
        PositionRegisters {
            // moteus: an omitted position is 0.0 (NaN must be sent explicitly)
            position: 0.0,
            velocity: 0.0,
            feedforward_torque: 0.0,
            kp_scale: 1.0,
            kd_scale: 1.0,
            maximum_torque: f32::NAN,
            stop_position: f32::NAN,
            // 0: the configured servo.default_timeout_s; NaN: no watchdog
            watchdog_timeout: 0.0,
            velocity_limit: f32::NAN,
            accel_limit: f32::NAN,
            ilimit_scale: 1.0,
            bounds_min: f32::NAN,
            bounds_max: f32::NAN,
            pwm: [0.0; 3],
            phase_v: [0.0; 3],
            foc_theta: 0.0,
            foc_voltage: 0.0,
            foc_theta_rate: 0.0,
            d_voltage: 0.0,
            q_voltage: 0.0,
            q_current: 0.0,
            d_current: 0.0,
        }
    }
}

/// Telemetry registers the plant keeps current.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Telemetry {
    pub mode: Mode,
    pub position: f32,
    pub velocity: f32,
    pub torque: f32,
    pub q_current: f32,
    pub d_current: f32,
    pub voltage: f32,
    pub temperature: f32,
    pub motor_temperature: f32,
    pub fault: i8,
    pub trajectory_complete: bool,
    /// Register 0x00c: 0 relative only, 1 rotor (latched at power-up, ambiguous by
    /// whole rotor turns at the output), 2 output (re-zeroed).
    pub home_state: u8,
}

impl Default for Telemetry {
    fn default() -> Self {
        Telemetry {
            mode: Mode::Stopped,
            position: 0.0,
            velocity: 0.0,
            torque: 0.0,
            q_current: 0.0,
            d_current: 0.0,
            voltage: 22.2,
            temperature: 30.0,
            motor_temperature: 30.0,
            fault: 0,
            trajectory_complete: false,
            home_state: 0,
        }
    }
}

/// What a frame asked the servo to do, for the plant to act on.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct FrameEffects {
    /// A mode was written (a command arrived: feeds the watchdog).
    pub commanded_mode: Option<Mode>,
}

/// Longest console line the emulated servo buffers without a newline, bytes.
pub const MAX_CONSOLE_LINE: usize = 256;
/// Most console output it keeps for a client to poll, bytes.
const MAX_CONSOLE_BACKLOG: usize = 4096;

/// One emulated moteus controller.
#[derive(Debug, Clone)]
pub struct EmulatedServo {
    pub id: u8,
    pub telemetry: Telemetry,
    pub command: PositionRegisters,
    /// Values set with `conf set` (as moteus stores them: by name); read with
    /// [`EmulatedServo::config`], written with [`EmulatedServo::set_config`].
    config: BTreeMap<String, f64>,
    /// The same, typed: what the control law reads every step (a map lookup by
    /// name per value per step cost a tenth of the simulator's time).
    pub settings: Settings,
    /// A re-zero received and not yet applied by the plant.
    pub pending_rezero: Option<Rezero>,
    /// `conf write` count (flash writes), and what the last one stored (`conf load` restores it).
    pub config_writes: u32,
    stored: Option<BTreeMap<String, f64>>,
    diag_in: Vec<u8>,
    diag_out: Vec<u8>,
    /// Dropping the rest of an overlong console line.
    diag_skip: bool,
    /// The last frame's write errors (register, code), for its reply.
    write_errors: Vec<(u16, u32)>,
}

impl EmulatedServo {
    pub fn new(id: u8) -> Self {
        EmulatedServo {
            id,
            telemetry: Telemetry::default(),
            command: PositionRegisters::default(),
            config: CONFIG.iter().map(|&(k, _, v)| (k.to_string(), if k == "id.id" { id as f64 } else { v })).collect(),
            settings: Settings::default(),
            pending_rezero: None,
            config_writes: 0,
            stored: None,
            diag_in: Vec::new(),
            diag_out: Vec::new(),
            diag_skip: false,
            write_errors: Vec::with_capacity(4),
        }
        .with_settings()
    }

    fn with_settings(mut self) -> Self {
        self.settings = Settings::from_config(&self.config);
        self
    }

    /// The configuration by name.
    pub fn config(&self) -> &BTreeMap<String, f64> {
        &self.config
    }

    /// The encoder's configuration changed: the position is latched again (home
    /// state 1), and under a control loop that applies voltage it is fault 41.
    fn encoder_changed(&mut self) {
        self.pending_rezero = Some(Rezero::Relatch);
        // (the modes that compute the phase voltages from the encoder's angle,
        // bldc_servo_control.h ISR_CalculatePhaseVoltage: not PWM, phase voltage or
        // voltage FOC, which take no angle; brake shorts the windings, as a timeout
        // into stop or brake)
        let voltage_applied = matches!(self.telemetry.mode, Mode::VoltageDq | Mode::Current | Mode::Position | Mode::ZeroVelocity | Mode::StayWithin | Mode::MeasureInd)
            || (self.telemetry.mode == Mode::Timeout && !matches!(self.settings.timeout_action(), 0 | 15));
        if voltage_applied {
            (self.telemetry.mode, self.telemetry.fault) = (Mode::Fault, 41);
        }
    }

    /// Sets one configuration value (as `conf set` does, unchecked).
    pub fn set_config(&mut self, key: &str, value: f64) {
        self.config.insert(key.to_string(), value);
        self.settings = Settings::from_config(&self.config);
    }

    /// A register's value, or None for one the firmware does not have (a read error).
    fn read_register(&self, reg: u16) -> Option<f32> {
        let t = &self.telemetry;
        let c = &self.command;
        let motor_temperature = self.settings.enable_motor_temperature;
        Some(match reg {
            0x000 => t.mode as u8 as f32,
            0x001 => t.position,
            0x002 => t.velocity,
            0x003 => t.torque,
            0x004 => t.q_current,
            0x005 => t.d_current,
            // (no motor thermistor configured: the firmware reads 0)
            0x00a => {
                if motor_temperature {
                    t.motor_temperature
                } else {
                    0.0
                }
            }
            0x006 => t.position,
            0x007 => (t.q_current * t.voltage).abs(),
            0x00b => t.trajectory_complete as u8 as f32,
            0x00c => t.home_state as f32,
            0x00d => t.voltage,
            0x00e => t.temperature,
            0x00f => t.fault as f32,
            0x010..=0x012 => c.pwm[(reg - 0x010) as usize],
            0x014..=0x016 => c.phase_v[(reg - 0x014) as usize],
            0x018 => c.foc_theta,
            0x019 => c.foc_voltage,
            0x01a => c.d_voltage,
            0x01b => c.q_voltage,
            0x01c => c.q_current,
            0x01d => c.d_current,
            0x01e => c.foc_theta_rate,
            0x020 => c.position,
            0x021 => c.velocity,
            0x022 => c.feedforward_torque,
            0x023 => c.kp_scale,
            0x024 => c.kd_scale,
            0x025 => c.maximum_torque,
            0x026 => c.stop_position,
            0x027 => c.watchdog_timeout,
            0x028 => c.velocity_limit,
            0x029 => c.accel_limit,
            0x02b | 0x047 => c.ilimit_scale,
            0x040 => c.bounds_min,
            0x041 => c.bounds_max,
            0x042 => c.feedforward_torque,
            0x043 => c.kp_scale,
            0x044 => c.kd_scale,
            0x045 => c.maximum_torque,
            0x046 => c.watchdog_timeout,
            // model, firmware version, register map version (what this emulates), id, serial number
            0x100 => 0.0,
            0x101 => 0x0107 as f32,
            0x102 => 5.0,
            0x110 => self.id as f32,
            0x120 => SERIAL[0] as f32,
            0x121 => SERIAL[1] as f32,
            0x122 => self.id as f32,
            _ => return None,
        })
    }

    /// One register write; Err(code) for a write error in the reply.
    fn write_register(&mut self, reg: u16, v: f32, effects: &mut FrameEffects) -> Result<(), u32> {
        let c = &mut self.command;
        match reg {
            0x000 => {
                // a mode the firmware does not have is a write error, not a stop (moteus_controller.cc)
                let mode = Mode::try_from(v as u8).ok().filter(|_| v >= 0.0 && v.fract() == 0.0).ok_or(quad_can::server::ERROR_INVALID_MODE)?;
                // A mode write starts a new command: unspecified registers take their defaults.
                *c = PositionRegisters::default();
                effects.commanded_mode = Some(mode);
            }
            0x010..=0x012 => c.pwm[(reg - 0x010) as usize] = v,
            0x014..=0x016 => c.phase_v[(reg - 0x014) as usize] = v,
            0x018 => c.foc_theta = v,
            0x019 => c.foc_voltage = v,
            0x01a => c.d_voltage = v,
            0x01b => c.q_voltage = v,
            0x01c => c.q_current = v,
            0x01d => c.d_current = v,
            0x01e => c.foc_theta_rate = v,
            0x020 => c.position = v,
            0x021 => c.velocity = v,
            0x022 => c.feedforward_torque = v,
            0x023 => c.kp_scale = v,
            0x024 => c.kd_scale = v,
            0x025 => c.maximum_torque = v,
            0x026 => c.stop_position = v,
            0x027 => c.watchdog_timeout = v,
            0x028 => c.velocity_limit = v,
            0x029 => c.accel_limit = v,
            0x02b | 0x047 => c.ilimit_scale = v,
            0x040 => c.bounds_min = v,
            0x041 => c.bounds_max = v,
            0x042 => c.feedforward_torque = v,
            0x043 => c.kp_scale = v,
            0x044 => c.kd_scale = v,
            0x045 => c.maximum_torque = v,
            0x046 => c.watchdog_timeout = v,
            // set output nearest / exact (moteus_controller.cc): act at once, whatever the mode
            0x130 | 0x131 if !v.is_finite() => return Err(quad_can::server::ERROR_NOT_WRITEABLE),
            0x130 => self.pending_rezero = Some(Rezero::Nearest(v as f64)),
            0x131 => self.pending_rezero = Some(Rezero::Exact(v as f64)),
            // a register that reads but does not write, or none at all
            _ if self.read_register(reg).is_some() => return Err(quad_can::server::ERROR_NOT_WRITEABLE),
            _ => return Err(quad_can::server::ERROR_UNKNOWN_REGISTER),
        }
        Ok(())
    }

    /// Handles one frame addressed to this servo and returns the reply, if the
    /// frame asked for one, built from the state after the frame's writes.
    pub fn handle(&mut self, frame: &CanFdFrame, effects: &mut FrameEffects) -> Option<CanFdFrame> {
        let req = self.receive(frame, effects)?;
        Some(self.reply(&req))
    }

    /// Applies a frame's writes and diagnostic data; returns what to reply, if
    /// the frame is addressed to this servo and asks for a reply. The plant
    /// may update the telemetry before [`EmulatedServo::reply`] encodes it.
    pub fn receive<'a>(&mut self, frame: &'a CanFdFrame, effects: &mut FrameEffects) -> Option<ServerRequest<'a>> {
        let req = parse_request(frame, self.id)?;
        if let Some(data) = req.console {
            self.diag_in.extend_from_slice(data);
            self.process_diagnostic();
        }
        // the mode write first (it resets the other command registers), then the rest in
        // order; a frame without a (valid) mode write leaves the command registers alone
        // (moteus_controller.cc), though set-output writes still act
        self.write_errors.clear();
        let mut mode_ok = false;
        if let Some(&(r, v)) = req.writes().iter().find(|(r, _)| *r == 0) {
            match self.write_register(r, v, effects) {
                Ok(()) => mode_ok = true,
                Err(code) => self.write_errors.push((r, code)),
            }
        }
        for &(r, v) in req.writes().iter().filter(|(r, _)| *r != 0) {
            if !mode_ok && ((0x010..=0x02f).contains(&r) || (0x040..=0x04f).contains(&r)) {
                continue;
            }
            if let Err(code) = self.write_register(r, v, effects) {
                self.write_errors.push((r, code));
            }
        }
        req.reply.then_some(req)
    }

    /// Encodes the reply to a request from the current registers.
    pub fn reply(&mut self, req: &ServerRequest<'_>) -> CanFdFrame {
        let mut out = std::mem::take(&mut self.diag_out);
        let frame = encode_reply(self.id, req, |reg| self.read_register(reg), &self.write_errors, &mut out);
        self.diag_out = out;
        frame
    }

    fn process_diagnostic(&mut self) {
        // the rest of an overlong line is dropped up to its end
        if self.diag_skip {
            match self.diag_in.iter().position(|&b| b == b'\n') {
                Some(pos) => {
                    self.diag_in.drain(..=pos);
                    self.diag_skip = false;
                }
                None => self.diag_in.clear(),
            }
        }
        while let Some(pos) = self.diag_in.iter().position(|&b| b == b'\n') {
            let line: Vec<u8> = self.diag_in.drain(..=pos).collect();
            let text = String::from_utf8_lossy(&line).trim().to_string();
            let response = match telemetry_line(self.id, &text) {
                Some(bytes) => bytes,
                None => self.diagnostic_line(&text).into_bytes(),
            };
            self.push_out(&response);
        }
        // no newline within a console line's length: drop it, say so
        if self.diag_in.len() > MAX_CONSOLE_LINE {
            self.diag_in.clear();
            self.diag_skip = true;
            self.push_out(b"ERR line too long\r\n");
        }
    }

    /// Queues console output, never more than a bounded backlog (a client that
    /// never polls loses the oldest answers, not the servo's memory).
    fn push_out(&mut self, bytes: &[u8]) {
        self.diag_out.extend_from_slice(bytes);
        if self.diag_out.len() > MAX_CONSOLE_BACKLOG {
            let excess = self.diag_out.len() - MAX_CONSOLE_BACKLOG;
            self.diag_out.drain(..excess);
        }
    }

    fn diagnostic_line(&mut self, line: &str) -> String {
        let words: Vec<&str> = line.split_whitespace().collect();
        let number = |v: &str| v.parse::<f64>().ok().filter(|v| v.is_finite());
        match words.as_slice() {
            // mjlib's persistent_config.cc: the group first, then the field
            ["conf", "set", key, value] => match (conf_entry(key), parse_conf_value(value)) {
                (Err(e), _) => e.into(),
                (Ok(_), None) => "ERR error setting\r\n".into(),
                (Ok(kind), Some(v)) => {
                    let v = if kind == ConfKind::Int { v.trunc() } else { v };
                    self.set_config(key, v);
                    if key.starts_with("motor_position.") {
                        self.encoder_changed();
                    }
                    "OK\r\n".into()
                }
            },
            ["conf", "get", key] => match conf_entry(key) {
                Err(e) if e.contains("group") => e.into(),
                Err(_) => "ERR error reading\r\n".into(),
                Ok(kind) => format!("{}\r\n", fmt_conf(self.config.get(*key).copied().unwrap_or(f64::NAN), kind)),
            },
            ["conf", "enumerate", rest @ ..] if rest.len() <= 1 => {
                let group = rest.first().copied();
                if let Some(g) = group
                    && !CONFIG.iter().any(|(k, _, _)| k.split('.').next() == Some(g))
                {
                    return "ERR unknown group\r\n".into();
                }
                let mut out = String::new();
                for &(k, kind, _) in CONFIG.iter().filter(|(k, _, _)| group.is_none_or(|g| k.split('.').next() == Some(g))) {
                    out.push_str(&format!("{k} {}\r\n", fmt_conf(self.config.get(k).copied().unwrap_or(f64::NAN), kind)));
                }
                out + "OK\r\n"
            }
            ["conf", "list"] => {
                let mut groups: Vec<&str> = CONFIG.iter().filter_map(|(k, _, _)| k.split('.').next()).collect();
                groups.dedup();
                groups.iter().map(|g| format!("{g}\r\n")).collect::<String>() + "OK\r\n"
            }
            ["conf", "write"] => {
                self.config_writes += 1;
                self.stored = Some(self.config.clone());
                "OK\r\n".into()
            }
            ["conf", "load"] => {
                if let Some(c) = &self.stored {
                    self.config = c.clone();
                    self.settings = Settings::from_config(&self.config);
                    self.encoder_changed();
                }
                "OK\r\n".into()
            }
            ["conf", "default"] => {
                let id = self.id;
                self.config = CONFIG.iter().map(|&(k, _, v)| (k.to_string(), if k == "id.id" { id as f64 } else { v })).collect();
                self.settings = Settings::from_config(&self.config);
                "OK\r\n".into()
            }
            ["conf", "set", ..] => "ERR error setting\r\n".into(),
            ["conf", ..] => "ERR unknown subcommand\r\n".into(),
            // board_debug.cc: cfg-set-output edits motor_position.output.offset, then applies nearest
            ["d", "cfg-set-output", rest @ ..] if rest.len() <= 1 => match rest.first().map_or(Some(0.0), |v| number(v)) {
                Some(v) => {
                    self.pending_rezero = Some(Rezero::CfgSetOutput(v));
                    "OK\r\n".into()
                }
                None => "ERR invalid value\r\n".into(),
            },
            ["d", "exact" | "index", value] => match number(value) {
                Some(v) => {
                    self.pending_rezero = Some(Rezero::Exact(v));
                    "OK\r\n".into()
                }
                None => "ERR missing index value\r\n".into(),
            },
            ["d", "exact" | "index"] => "ERR missing index value\r\n".into(),
            ["d", "nearest" | "rezero", rest @ ..] if rest.len() <= 1 => match rest.first().map_or(Some(0.0), |v| number(v)) {
                Some(v) => {
                    self.pending_rezero = Some(Rezero::Nearest(v));
                    "OK\r\n".into()
                }
                None => "ERR invalid value\r\n".into(),
            },
            ["d", "stop"] => {
                // as a stop command: stopped mode, faults cleared
                self.telemetry.mode = Mode::Stopped;
                self.telemetry.fault = 0;
                "OK\r\n".into()
            }
            // telemetry streaming is not emulated; acknowledging is what a quiet servo does
            ["tel", "stop"] => "OK\r\n".into(),
            ["tel", "fmt", name, "0" | "1"] if TELEMETRY.contains(name) => "OK\r\n".into(),
            ["tel", "list"] => TELEMETRY.iter().map(|n| format!("{n}\r\n")).collect::<String>() + "OK\r\n",
            ["tel", ..] => "ERR unknown name\r\n".into(),
            [] => String::new(),
            _ => "ERR unknown command\r\n".into(),
        }
    }
}

/// The emulated servos' serial number, its last word the CAN id ("QU", "AD": small
/// enough that the register file's f32 carries it exactly).
const SERIAL: [u32; 2] = [0x5155, 0x4144];

/// The telemetry records the emulated servo answers `tel schema` / `tel get` for:
/// what `moteus_tool --info` reads.
const TELEMETRY: [&str; 2] = ["firmware", "git"];

/// `tel schema NAME` and `tel get NAME`, answered in mjlib's telemetry format (a
/// text announce line, then a little-endian u32 length and the binary schema or
/// record; moteus' Python reader, reader.py, reads them back): `firmware`
/// (version, serial number, model) and `git` (hash, dirty, timestamp), values
/// that say this is the emulation. None: not a telemetry request this answers.
fn telemetry_line(id: u8, line: &str) -> Option<Vec<u8>> {
    let words: Vec<&str> = line.split_whitespace().collect();
    let (what, name) = match words.as_slice() {
        ["tel", w @ ("schema" | "get"), n] if TELEMETRY.contains(n) => (*w, *n),
        _ => return None,
    };
    fn varuint(out: &mut Vec<u8>, mut v: u64) {
        loop {
            let b = (v & 0x7f) as u8;
            v >>= 7;
            if v == 0 {
                out.push(b);
                return;
            }
            out.push(b | 0x80);
        }
    }
    // mjlib telemetry type numbers: 2 bool, 4 fixed uint (size), 16 object, 19 fixed array (n, type)
    enum T {
        U8,
        U32,
        U64,
        Bool,
        Array(u64, &'static T),
    }
    fn ty(out: &mut Vec<u8>, t: &T) {
        match t {
            T::U8 => out.extend([4, 1]),
            T::U32 => out.extend([4, 4]),
            T::U64 => out.extend([4, 8]),
            T::Bool => out.push(2),
            T::Array(n, e) => {
                out.push(19);
                varuint(out, *n);
                ty(out, e);
            }
        }
    }
    let fields: &[(&str, T)] = match name {
        "firmware" => &[("version", T::U32), ("serial_number", T::Array(3, &T::U32)), ("model", T::U32), ("family", T::U8)],
        _ => &[("hash", T::Array(20, &T::U8)), ("dirty", T::Bool), ("timestamp", T::U64)],
    };
    let mut body = Vec::new();
    if what == "schema" {
        body.extend([16, 0]);
        for (n, t) in fields {
            body.push(0);
            varuint(&mut body, n.len() as u64);
            body.extend(n.as_bytes());
            body.push(0);
            ty(&mut body, t);
            body.push(0);
        }
        // the final field ends the object
        body.extend([0, 0, 0, 0, 0]);
    } else if name == "firmware" {
        // version 0x00000107; the serial number; model 0 (no real board)
        body.extend(0x0000_0107u32.to_le_bytes());
        for w in [SERIAL[0], SERIAL[1], id as u32] {
            body.extend(w.to_le_bytes());
        }
        body.extend(0u32.to_le_bytes());
        body.push(0);
    } else {
        let mut hash = [0u8; 20];
        hash[..17].copy_from_slice(b"quad-sim-emulated");
        body.extend(hash);
        body.push(0);
        body.extend(0u64.to_le_bytes());
    }
    let mut out = format!("{} {name}\r\n", if what == "schema" { "schema" } else { "emit" }).into_bytes();
    out.extend((body.len() as u32).to_le_bytes());
    out.extend(body);
    Some(out)
}

/// The configuration values the emulation acts on, typed (NaN: unset or nan).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Settings {
    pub kp: f64,
    pub ki: f64,
    pub kd: f64,
    pub ilimit: f64,
    pub max_velocity: f64,
    pub max_velocity_derate: f64,
    pub default_velocity_limit: f64,
    pub default_accel_limit: f64,
    pub default_timeout_s: f64,
    pub timeout_mode: f64,
    pub timeout_max_torque_nm: f64,
    pub max_voltage: f64,
    pub max_current_a: f64,
    pub fault_temperature: f64,
    pub position_min: f64,
    pub position_max: f64,
    pub rotor_to_output_ratio: f64,
    pub output_sign: f64,
    pub output_offset: f64,
    pub enable_motor_temperature: bool,
    pub temperature_margin: f64,
    pub derate_current_a: f64,
    pub motor_fault_temperature: f64,
    pub motor_temperature_margin: f64,
    pub max_power_w: f64,
    pub override_board_max_power: bool,
    pub position_derate: f64,
    pub motor_poles: f64,
}

impl Settings {
    /// What a timeout does, `servo.timeout_mode` (unset or nan: 12, zero velocity).
    pub fn timeout_action(&self) -> i32 {
        if self.timeout_mode.is_nan() { 12 } else { self.timeout_mode as i32 }
    }

    fn from_config(c: &BTreeMap<String, f64>) -> Self {
        let g = |k: &str| c.get(k).copied().unwrap_or(f64::NAN);
        Settings {
            kp: g("servo.pid_position.kp"),
            ki: g("servo.pid_position.ki"),
            kd: g("servo.pid_position.kd"),
            ilimit: g("servo.pid_position.ilimit"),
            max_velocity: g("servo.max_velocity"),
            max_velocity_derate: g("servo.max_velocity_derate"),
            default_velocity_limit: g("servo.default_velocity_limit"),
            default_accel_limit: g("servo.default_accel_limit"),
            default_timeout_s: g("servo.default_timeout_s"),
            timeout_mode: g("servo.timeout_mode"),
            timeout_max_torque_nm: g("servo.timeout_max_torque_Nm"),
            max_voltage: g("servo.max_voltage"),
            max_current_a: g("servo.max_current_A"),
            fault_temperature: g("servo.fault_temperature"),
            position_min: g("servopos.position_min"),
            position_max: g("servopos.position_max"),
            rotor_to_output_ratio: g("motor_position.rotor_to_output_ratio"),
            output_sign: g("motor_position.output.sign"),
            output_offset: g("motor_position.output.offset"),
            enable_motor_temperature: g("servo.enable_motor_temperature") == 1.0,
            temperature_margin: g("servo.temperature_margin"),
            derate_current_a: g("servo.derate_current_A"),
            motor_fault_temperature: g("servo.motor_fault_temperature"),
            motor_temperature_margin: g("servo.motor_temperature_margin"),
            max_power_w: g("servo.max_power_W"),
            override_board_max_power: g("servo.override_board_max_power") == 1.0,
            position_derate: g("servo.position_derate"),
            motor_poles: g("motor.poles"),
        }
    }
}

/// A re-zero of the output position (board_debug.cc, moteus_controller.cc).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Rezero {
    /// `d exact X`, register 0x131: the output reads X now.
    Exact(f64),
    /// `d nearest [X]`, `d rezero [X]`, register 0x130: the output reads the value
    /// nearest X among those one rotor turn apart that its encoder allows.
    Nearest(f64),
    /// `d cfg-set-output [X]`: `motor_position.output.offset` set so that the output
    /// reads X, then nearest X (after a power-up it reads X again up to whole rotor turns).
    CfgSetOutput(f64),
    /// An encoder setting changed (`conf set motor_position.*`, `conf load`): the
    /// reading latched again modulo a rotor turn, home state 1 (motor_position.h).
    Relatch,
}

/// How a configuration value prints (`conf get`, `conf enumerate`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ConfKind {
    Float,
    Int,
}

/// The configuration the emulated moteus has: the keys the emulation uses and
/// the ones clients ask for, with the emulation's defaults (the robot's
/// control gains; the firmware's for the rest). Anything else is refused as
/// the firmware refuses an unknown group or field.
pub const CONFIG: &[(&str, ConfKind, f64)] = &[
    ("id.id", ConfKind::Int, 1.0),
    ("can.prefix", ConfKind::Int, 0.0),
    ("servo.pid_position.kp", ConfKind::Float, 150.0),
    ("servo.pid_position.ki", ConfKind::Float, 0.0),
    ("servo.pid_position.kd", ConfKind::Float, 10.0),
    ("servo.pid_position.ilimit", ConfKind::Float, 0.0),
    ("servo.max_velocity", ConfKind::Float, 10.0),
    ("servo.default_velocity_limit", ConfKind::Float, f64::NAN),
    ("servo.default_accel_limit", ConfKind::Float, f64::NAN),
    ("servo.default_timeout_s", ConfKind::Float, 0.1),
    ("servo.timeout_max_torque_Nm", ConfKind::Float, 5.0),
    ("servo.timeout_mode", ConfKind::Int, 12.0),
    ("servo.max_voltage", ConfKind::Float, 54.0),
    ("servo.max_current_A", ConfKind::Float, 100.0),
    ("servo.max_velocity_derate", ConfKind::Float, 2.0),
    ("servo.fault_temperature", ConfKind::Float, 75.0),
    ("servo.enable_motor_temperature", ConfKind::Int, 0.0),
    ("servo.temperature_margin", ConfKind::Float, 20.0),
    ("servo.derate_current_A", ConfKind::Float, -20.0),
    ("servo.motor_fault_temperature", ConfKind::Float, f64::NAN),
    ("servo.motor_temperature_margin", ConfKind::Float, 20.0),
    ("servo.max_power_W", ConfKind::Float, f64::NAN),
    ("servo.override_board_max_power", ConfKind::Int, 0.0),
    ("servo.position_derate", ConfKind::Float, 0.02),
    // (the motors' pole count is not published: 14, an estimate)
    ("motor.poles", ConfKind::Int, 14.0),
    ("servopos.position_min", ConfKind::Float, f64::NAN),
    ("servopos.position_max", ConfKind::Float, f64::NAN),
    ("motor_position.rotor_to_output_ratio", ConfKind::Float, 1.0 / 19.0),
    ("motor_position.output.sign", ConfKind::Int, 1.0),
    ("motor_position.output.offset", ConfKind::Float, 0.0),
];

/// A key's kind, or the firmware's refusal: an unknown group, or an unknown field in a known one.
fn conf_entry(key: &str) -> Result<ConfKind, &'static str> {
    if let Some(&(_, kind, _)) = CONFIG.iter().find(|(k, _, _)| *k == key) {
        return Ok(kind);
    }
    let group = key.split('.').next().unwrap_or("");
    if CONFIG.iter().any(|(k, _, _)| k.split('.').next() == Some(group)) { Err("ERR error setting\r\n") } else { Err("ERR unknown group\r\n") }
}

fn parse_conf_value(v: &str) -> Option<f64> {
    if v.eq_ignore_ascii_case("nan") { Some(f64::NAN) } else { v.parse().ok() }
}

fn fmt_conf(v: f64, kind: ConfKind) -> String {
    // as moteus prints them: floats with six decimals, integers as integers
    match kind {
        _ if v.is_nan() => "nan".into(),
        ConfKind::Int => format!("{}", v as i64),
        ConfKind::Float => format!("{v:.6}"),
    }
}

/// A servo whose output follows its position command at once: a stand-in
/// plant for testing the bus layer (scheduling, routing, timing) without
/// physics. The simulator's servos (quad-sim) model the real control law.
#[derive(Debug, Clone)]
pub struct FollowingServo {
    pub servo: EmulatedServo,
}

impl FollowingServo {
    pub fn new(id: u8) -> Self {
        FollowingServo { servo: EmulatedServo::new(id) }
    }
}

impl quad_can::sim::SimDevice for FollowingServo {
    fn id(&self) -> u8 {
        self.servo.id
    }
    fn on_frame(&mut self, frame: &CanFdFrame, _now: quad_can::Nanos) -> Option<CanFdFrame> {
        let mut fx = FrameEffects::default();
        let req = self.servo.receive(frame, &mut fx);
        if let Some(mode) = fx.commanded_mode {
            let (t, c) = (&mut self.servo.telemetry, &self.servo.command);
            t.mode = mode;
            if mode == Mode::Position && c.position.is_finite() {
                t.position = c.position;
                t.velocity = c.velocity;
                t.torque = c.feedforward_torque;
            }
        }
        req.map(|r| self.servo.reply(&r))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn console_frame(id: u8, text: &[u8]) -> CanFdFrame {
        let mut f = CanFdFrame::new();
        f.arbitration_id = moteus_protocol::calculate_arbitration_id(0, id as i8, 0, false);
        f.size = moteus_protocol::diagnostic::write_client_to_server(1, text, &mut f.data);
        f
    }

    fn ask(s: &mut EmulatedServo, line: &str) -> String {
        s.diag_out.clear();
        let mut fx = FrameEffects::default();
        s.receive(&console_frame(s.id, format!("{line}\n").as_bytes()), &mut fx);
        String::from_utf8_lossy(&s.diag_out).into_owned()
    }

    /// mjlib's persistent_config.cc, as moteus answers: `conf set` of an unknown
    /// group or field is refused; `conf get` answers the value alone; `conf
    /// enumerate` lists `key value` lines and OK; write, load and default.
    #[test]
    fn the_configuration_console_answers_as_the_firmware_does() {
        let mut s = EmulatedServo::new(11);
        assert_eq!(ask(&mut s, "conf set nosuch.key 1"), "ERR unknown group\r\n");
        assert_eq!(ask(&mut s, "conf set servo.no_such_field 1"), "ERR error setting\r\n");
        assert_eq!(ask(&mut s, "conf set servo.pid_position.kp abc"), "ERR error setting\r\n");
        assert_eq!(ask(&mut s, "conf get nosuch.key"), "ERR unknown group\r\n");
        assert_eq!(ask(&mut s, "conf get servo.no_such_field"), "ERR error reading\r\n");
        assert_eq!(ask(&mut s, "conf set servo.pid_position.kp 3.5"), "OK\r\n");
        assert_eq!(ask(&mut s, "conf get servo.pid_position.kp"), "3.500000\r\n");
        assert_eq!(ask(&mut s, "conf get id.id"), "11\r\n");
        assert_eq!(ask(&mut s, "conf get servopos.position_min"), "nan\r\n");
        let e = ask(&mut s, "conf enumerate");
        assert!(e.ends_with("OK\r\n") && e.contains("servo.pid_position.kp 3.500000\r\n") && e.contains("id.id 11\r\n"), "{e}");
        assert_eq!(e.lines().count(), CONFIG.len() + 1);
        assert!(ask(&mut s, "conf enumerate servopos").starts_with("servopos.position_min nan\r\n"));
        assert_eq!(ask(&mut s, "conf enumerate nosuch"), "ERR unknown group\r\n");
        assert_eq!(ask(&mut s, "conf frobnicate"), "ERR unknown subcommand\r\n");
        // write stores, load restores, default resets
        ask(&mut s, "conf write");
        ask(&mut s, "conf set servo.pid_position.kp 9");
        assert_eq!(ask(&mut s, "conf load"), "OK\r\n");
        assert_eq!(ask(&mut s, "conf get servo.pid_position.kp"), "3.500000\r\n");
        ask(&mut s, "conf default");
        assert_eq!(ask(&mut s, "conf get servo.pid_position.kp"), "150.000000\r\n");
        assert_eq!(ask(&mut s, "conf get id.id"), "11\r\n");
        // (every enumerated line is one `conf set` takes back: what --restore-config sends)
        for line in ask(&mut s, "conf enumerate").lines().filter(|l| *l != "OK") {
            assert_eq!(ask(&mut s, &format!("conf set {line}")), "OK\r\n", "{line}");
        }
    }

    /// moteus_controller.cc: an unknown register reads as a read error, a mode the
    /// firmware does not have is a write error (not a stop), and the command
    /// registers are written only by a frame that writes the mode.
    #[test]
    fn registers_answer_as_the_firmware_s() {
        use moteus_protocol::{Subframe, SubframeType, WriteCanData, parse_frame};
        let mut s = EmulatedServo::new(11);
        let frame = |build: &dyn Fn(&mut WriteCanData)| {
            let mut f = CanFdFrame::new();
            f.arbitration_id = moteus_protocol::calculate_arbitration_id(0, 11, 0, true);
            build(&mut WriteCanData::new(&mut f));
            f
        };
        // reads of 0x00a (motor temperature), 0x0fe (none), 0x101 (firmware version), 0x120 (serial)
        let f = frame(&|w| {
            for reg in [0x00a, 0x0fe, 0x101, 0x120] {
                w.write_u8(0x19); // read, int32, one register
                w.write_varuint(reg);
            }
        });
        let mut fx = FrameEffects::default();
        let reply = s.handle(&f, &mut fx).unwrap();
        let subs: Vec<_> = parse_frame(reply.payload()).collect();
        let value = |reg: u16| {
            subs.iter().find_map(|x| match x {
                Subframe::Register { subframe_type: SubframeType::Response, register, value: Some(v), .. } if *register == reg => Some(v.to_i32()),
                _ => None,
            })
        };
        assert_eq!(value(0x00a), Some(0), "no motor thermistor configured: 0");
        assert_eq!(value(0x101), Some(0x0107));
        assert_eq!(value(0x120), Some(0x5155));
        assert!(subs.iter().any(|x| matches!(x, Subframe::Error { subframe_type: SubframeType::ReadError, register: 0x0fe, .. })), "{subs:?}");
        // mode 99: a write error, the mode unchanged
        let f = frame(&|w| {
            w.write_u8(0x01);
            w.write_varuint(0x000);
            w.write_u8(99);
            w.write_u8(0x11);
            w.write_varuint(0x000);
        });
        let mut fx = FrameEffects::default();
        let reply = s.handle(&f, &mut fx).unwrap();
        assert_eq!(fx.commanded_mode, None);
        assert!(parse_frame(reply.payload()).any(|x| matches!(x, Subframe::Error { subframe_type: SubframeType::WriteError, register: 0x000, .. })));
        // a position write without a mode write is ignored
        let f = frame(&|w| {
            w.write_u8(0x0d);
            w.write_varuint(0x020);
            w.write_f32(0.3);
        });
        let mut fx = FrameEffects::default();
        s.handle(&f, &mut fx);
        assert_eq!(s.command.position, PositionRegisters::default().position);
        // ilimit_scale (0x02b) with a mode write
        let f = frame(&|w| {
            w.write_u8(0x01);
            w.write_varuint(0x000);
            w.write_u8(10);
            w.write_u8(0x0d);
            w.write_varuint(0x02b);
            w.write_f32(0.25);
        });
        let mut fx = FrameEffects::default();
        s.handle(&f, &mut fx);
        assert_eq!((fx.commanded_mode, s.command.ilimit_scale), (Some(Mode::Position), 0.25));
        // with the thermistor enabled, 0x00a reads the motor's temperature
        s.set_config("servo.enable_motor_temperature", 1.0);
        assert_eq!(s.read_register(0x00a), Some(s.telemetry.motor_temperature));
    }

    #[test]
    fn a_console_line_without_an_end_is_bounded_and_refused() {
        let mut s = EmulatedServo::new(11);
        let mut fx = FrameEffects::default();
        for _ in 0..10 {
            s.receive(&console_frame(11, &[b'x'; 40]), &mut fx);
            assert!(s.diag_in.len() <= MAX_CONSOLE_LINE, "{}", s.diag_in.len());
        }
        assert!(String::from_utf8_lossy(&s.diag_out).contains("ERR line too long"));
        // the console still works after the overlong line's end
        s.receive(&console_frame(11, b"xxxx\n"), &mut fx);
        s.diag_out.clear();
        s.receive(&console_frame(11, b"conf set servo.pid_position.kp 3\n"), &mut fx);
        assert_eq!(String::from_utf8_lossy(&s.diag_out), "OK\r\n");
        assert_eq!(s.config().get("servo.pid_position.kp"), Some(&3.0));
        // answers nobody polls for stay bounded
        for _ in 0..1000 {
            s.receive(&console_frame(11, b"conf set servo.pid_position.kp 3\n"), &mut fx);
        }
        assert!(s.diag_out.len() <= MAX_CONSOLE_BACKLOG);
    }
}
