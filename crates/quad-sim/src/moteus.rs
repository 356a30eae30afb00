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
    /// Values set with `conf set` (as moteus stores them: by name).
    pub config: BTreeMap<String, f64>,
    /// `d cfg-set-output X` received and not yet applied by the plant.
    pub pending_output_set: Option<f64>,
    /// `conf write` count (flash writes).
    pub config_writes: u32,
    diag_in: Vec<u8>,
    diag_out: Vec<u8>,
    /// Dropping the rest of an overlong console line.
    diag_skip: bool,
}

impl EmulatedServo {
    pub fn new(id: u8) -> Self {
        EmulatedServo {
            id,
            telemetry: Telemetry::default(),
            command: PositionRegisters::default(),
            config: BTreeMap::new(),
            pending_output_set: None,
            config_writes: 0,
            diag_in: Vec::new(),
            diag_out: Vec::new(),
            diag_skip: false,
        }
    }

    fn read_register(&self, reg: u16) -> f32 {
        let t = &self.telemetry;
        let c = &self.command;
        match reg {
            0x000 => t.mode as u8 as f32,
            0x001 => t.position,
            0x002 => t.velocity,
            0x003 => t.torque,
            0x004 => t.q_current,
            0x005 => t.d_current,
            0x00a => t.motor_temperature,
            0x00b => t.trajectory_complete as u8 as f32,
            0x00c => t.home_state as f32,
            0x00d => t.voltage,
            0x00e => t.temperature,
            0x00f => t.fault as f32,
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
            _ => 0.0,
        }
    }

    fn write_register(&mut self, reg: u16, v: f32, effects: &mut FrameEffects) {
        let c = &mut self.command;
        match reg {
            0x000 => {
                let mode = Mode::try_from(v as u8).unwrap_or(Mode::Stopped);
                // A mode write starts a new command: unspecified registers take their defaults.
                *c = PositionRegisters::default();
                effects.commanded_mode = Some(mode);
            }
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
            _ => {}
        }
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
        // the mode write first (it resets the other command registers), then the rest in order
        if let Some(&(r, v)) = req.writes().iter().find(|(r, _)| *r == 0) {
            self.write_register(r, v, effects);
        }
        for &(r, v) in req.writes().iter().filter(|(r, _)| *r != 0) {
            self.write_register(r, v, effects);
        }
        req.reply.then_some(req)
    }

    /// Encodes the reply to a request from the current registers.
    pub fn reply(&mut self, req: &ServerRequest<'_>) -> CanFdFrame {
        let mut out = std::mem::take(&mut self.diag_out);
        let frame = encode_reply(self.id, req, |reg| self.read_register(reg), &mut out);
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
            let response = self.diagnostic_line(&text);
            self.push_out(response.as_bytes());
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
        match words.as_slice() {
            ["conf", "set", key, value] => match parse_conf_value(value) {
                Some(v) => {
                    self.config.insert(key.to_string(), v);
                    "OK\r\n".into()
                }
                None => format!("ERR invalid value '{value}'\r\n"),
            },
            ["conf", "get", key] => match self.config.get(*key) {
                Some(v) => format!("{}\r\n", fmt_conf(*v)),
                None => "ERR unknown field\r\n".into(),
            },
            ["conf", "write"] => {
                self.config_writes += 1;
                "OK\r\n".into()
            }
            ["d", "cfg-set-output", value] => match value.parse::<f64>() {
                Ok(v) if v.is_finite() => {
                    self.pending_output_set = Some(v);
                    "OK\r\n".into()
                }
                _ => format!("ERR invalid value '{value}'\r\n"),
            },
            ["d", "stop"] => {
                // as a stop command: stopped mode, faults cleared
                self.telemetry.mode = Mode::Stopped;
                self.telemetry.fault = 0;
                "OK\r\n".into()
            }
            ["d", "rezero"] => {
                self.pending_output_set = Some(0.0);
                "OK\r\n".into()
            }
            // telemetry streaming is not emulated; acknowledging is what a quiet servo does
            ["tel", "stop"] => "OK\r\n".into(),
            [] => String::new(),
            _ => "ERR unknown command\r\n".into(),
        }
    }
}

fn parse_conf_value(v: &str) -> Option<f64> {
    if v.eq_ignore_ascii_case("nan") { Some(f64::NAN) } else { v.parse().ok() }
}

fn fmt_conf(v: f64) -> String {
    // as moteus prints floats: six decimals
    if v.is_nan() { "nan".into() } else { format!("{v:.6}") }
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
        assert_eq!(s.config.get("servo.pid_position.kp"), Some(&3.0));
        // answers nobody polls for stay bounded
        for _ in 0..1000 {
            s.receive(&console_frame(11, b"conf set servo.pid_position.kp 3\n"), &mut fx);
        }
        assert!(s.diag_out.len() <= MAX_CONSOLE_BACKLOG);
    }
}
