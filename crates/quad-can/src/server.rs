//! The servo's side of the moteus protocol, as plain data: what a frame
//! addressed to a servo asks (its register writes, reads at which resolution,
//! console data and poll), and a reply encoded as the firmware encodes one
//! (consecutive registers of one resolution under one header). No register
//! file and no behaviour: the emulated moteus (quad-sim) decides what a write
//! does and what a read returns; the bus planner sizes replies with it.

use moteus_protocol::{
    CLIENT_POLL_SERVER, CanFdFrame, READ_ERROR, REPLY_FLOAT, REPLY_INT8, REPLY_INT16, REPLY_INT32, Resolution, SERVER_TO_CLIENT, Subframe, SubframeType, Value, WRITE_ERROR, WriteCanData,
    calculate_arbitration_id, parse_arbitration_id, parse_frame, scaling,
};

/// mjlib's multiplex error codes in read/write error subframes (micro_server.h):
/// the register is unknown, or known but the value cannot be written.
pub const ERROR_UNKNOWN_REGISTER: u32 = 1;
pub const ERROR_NOT_WRITEABLE: u32 = 2;
/// moteus_controller.cc's answer to a mode it does not have.
pub const ERROR_INVALID_MODE: u32 = 3;

/// The broadcast id: every servo on the bus takes the frame.
pub const BROADCAST_ID: u8 = 0x7f;
/// Most writes and reads taken from one frame (the rest are dropped).
pub const MAX_REGISTERS: usize = 48;

/// What one frame asks of the servo it is addressed to.
#[derive(Debug, Clone, Copy)]
pub struct ServerRequest<'a> {
    /// Register writes in frame order, in moteus units (rev, rev/s, N·m; modes and faults as numbers).
    pub writes: [(u16, f32); MAX_REGISTERS],
    pub n_writes: usize,
    /// Register reads and their resolutions, in frame order.
    pub reads: [(u16, Resolution); MAX_REGISTERS],
    pub n_reads: usize,
    /// Diagnostic console bytes sent to the servo (channel 1).
    pub console: Option<&'a [u8]>,
    /// A console poll: (channel, most bytes wanted).
    pub poll: Option<(u16, usize)>,
    /// The sender, the prefix, the bus, and whether a reply is asked for.
    pub source: i8,
    pub prefix: u16,
    pub channel: Option<usize>,
    pub reply: bool,
    /// Sent to the broadcast id.
    pub broadcast: bool,
}

impl ServerRequest<'_> {
    pub fn writes(&self) -> &[(u16, f32)] {
        &self.writes[..self.n_writes]
    }
    pub fn reads(&self) -> &[(u16, Resolution)] {
        &self.reads[..self.n_reads]
    }
}

/// The scaling moteus maps a register's value with at int8/16/32 resolutions.
pub fn register_scaling(reg: u16) -> &'static moteus_protocol::Scaling {
    match reg {
        0x001 | 0x006 | 0x020 | 0x026 | 0x040 | 0x041 | 0x130 | 0x131 => &scaling::POSITION,
        // (voltage FOC's angle rate is a velocity, in units of π rad/s)
        0x002 | 0x021 | 0x028 | 0x01e => &scaling::VELOCITY,
        0x003 | 0x022 | 0x025 | 0x042 | 0x045 => &scaling::TORQUE,
        0x004 | 0x005 | 0x01c | 0x01d => &scaling::CURRENT,
        0x007 => &scaling::POWER,
        0x00a | 0x00e => &scaling::TEMPERATURE,
        0x00d | 0x014..=0x016 | 0x019..=0x01b => &scaling::VOLTAGE,
        // (voltage FOC's angle is a PWM value, in units of π rad)
        0x010..=0x012 | 0x018 | 0x023 | 0x024 | 0x02b | 0x043 | 0x044 | 0x047 => &scaling::PWM,
        0x027 | 0x046 => &scaling::TIME,
        0x029 => &scaling::ACCELERATION,
        _ => &scaling::INT,
    }
}

/// Registers carried as plain integers at every resolution (mode, trajectory
/// complete, home state, fault; model, firmware version, register map version,
/// multiplex id, serial number).
fn integer_register(reg: u16) -> bool {
    matches!(reg, 0x000 | 0x00b | 0x00c | 0x00f | 0x100..=0x102 | 0x110 | 0x120..=0x122)
}

fn value_f32(v: &Value, reg: u16) -> f32 {
    if integer_register(reg) { v.to_i32() as f32 } else { v.to_f32(register_scaling(reg)) }
}

/// Parses a frame for the servo `own_id`: None unless it is addressed to it (or broadcast).
pub fn parse_request(frame: &CanFdFrame, own_id: u8) -> Option<ServerRequest<'_>> {
    let (source, dest, prefix) = parse_arbitration_id(frame.arbitration_id);
    let broadcast = dest as u8 == BROADCAST_ID;
    if dest as u8 != own_id && !broadcast {
        return None;
    }
    let mut req = ServerRequest {
        writes: [(0, 0.0); MAX_REGISTERS],
        n_writes: 0,
        reads: [(0, Resolution::Ignore); MAX_REGISTERS],
        n_reads: 0,
        console: None,
        poll: None,
        source,
        prefix,
        channel: frame.channel,
        reply: frame.arbitration_id & 0x8000 != 0,
        broadcast,
    };
    // moteus-protocol 0.5.5's parser reads a (non-flow) poll's max length as a
    // data length and gives up on the frame: take a leading poll ourselves.
    let mut payload = frame.payload();
    if payload.first() == Some(&CLIENT_POLL_SERVER) && payload.len() >= 3 && payload[1] < 0x80 && payload[2] < 0x80 {
        req.poll = Some((payload[1] as u16, payload[2] as usize));
        payload = &payload[3..];
    }
    for sub in parse_frame(payload) {
        match sub {
            Subframe::Register { subframe_type: SubframeType::Write, register, value: Some(v), .. } if req.n_writes < MAX_REGISTERS => {
                req.writes[req.n_writes] = (register, value_f32(&v, register));
                req.n_writes += 1;
            }
            Subframe::Register { subframe_type: SubframeType::Read, register, resolution, .. } if req.n_reads < MAX_REGISTERS => {
                req.reads[req.n_reads] = (register, resolution);
                req.n_reads += 1;
            }
            Subframe::Stream { subframe_type: SubframeType::StreamClientToServer, channel: 1, data } => req.console = Some(data),
            Subframe::Stream { subframe_type: SubframeType::StreamClientPollServer, channel, data } => {
                req.poll = Some((channel, data.last().copied().unwrap_or(0) as usize));
            }
            _ => {}
        }
    }
    Some(req)
}

/// Encodes the reply of servo `own_id` to `req`: a write error for each of
/// `write_errors` (register, code), every read register's value from `read` (a
/// read error for one it does not have: None), then, for a poll, up to its
/// length of `console_out` (drained).
pub fn encode_reply(own_id: u8, req: &ServerRequest<'_>, read: impl Fn(u16) -> Option<f32>, write_errors: &[(u16, u32)], console_out: &mut Vec<u8>) -> CanFdFrame {
    let mut reply = CanFdFrame::new();
    reply.arbitration_id = calculate_arbitration_id(own_id as i8, req.source, req.prefix, false);
    reply.channel = req.channel;
    let mut w = WriteCanData::new(&mut reply);
    for &(reg, code) in write_errors {
        w.write_u8(WRITE_ERROR);
        w.write_varuint(reg as u32);
        w.write_varuint(code);
    }
    let reads = req.reads();
    let mut i = 0;
    while i < reads.len() {
        let (start, res) = reads[i];
        if read(start).is_none() {
            if w.remaining() < 7 {
                break;
            }
            w.write_u8(READ_ERROR);
            w.write_varuint(start as u32);
            w.write_varuint(ERROR_UNKNOWN_REGISTER);
            i += 1;
            continue;
        }
        let mut count = 1;
        while i + count < reads.len() && reads[i + count].1 == res && reads[i + count].0 as u32 == start as u32 + count as u32 && read(reads[i + count].0).is_some() {
            count += 1;
        }
        let base = match res {
            Resolution::Int8 => REPLY_INT8,
            Resolution::Int16 => REPLY_INT16,
            Resolution::Int32 => REPLY_INT32,
            _ => REPLY_FLOAT,
        };
        // a group that does not fit what is left of the frame is not begun (the firmware
        // stops adding subframes, rather than leave a header without its values)
        let size = match res {
            Resolution::Int8 => 1,
            Resolution::Int16 => 2,
            _ => 4,
        };
        let varuint_len = |v: u32| {
            if v < 0x80 {
                1
            } else if v < 0x4000 {
                2
            } else {
                3
            }
        };
        let needed = 1 + if count <= 3 { 0 } else { varuint_len(count as u32) } + varuint_len(start as u32) + count * size;
        if w.remaining() < needed {
            break;
        }
        if count <= 3 {
            w.write_u8(base | count as u8);
        } else {
            w.write_u8(base);
            w.write_varuint(count as u32);
        }
        w.write_varuint(start as u32);
        for k in 0..count {
            // (registers come from the wire: no overflow even for nonsense)
            let reg = start.wrapping_add(k as u16);
            let v = read(reg).unwrap_or(f32::NAN);
            if integer_register(reg) { w.write_int(v as i32, res) } else { w.write_mapped(v, register_scaling(reg), res) }
        }
        i += count;
    }
    if let Some((channel, max)) = req.poll {
        let n = console_out.len().min(max).min(w.remaining().saturating_sub(3));
        w.write_u8(SERVER_TO_CLIENT);
        w.write_u8(channel as u8);
        w.write_u8(n as u8);
        let mut chunk = [0u8; 64];
        for (c, b) in chunk.iter_mut().zip(console_out.drain(..n)) {
            *c = b;
        }
        w.write_bytes(&chunk[..n]);
    }
    reply
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::protocol::{JointUnits, PositionTarget, QueryResolutions, ServoAddress, ServoCommand, decode_reply, encode};
    use moteus_protocol::command::PositionFormat;

    fn command(id: u8) -> CanFdFrame {
        let mut f = CanFdFrame::new();
        let t = PositionTarget { position_rad: Some(1.0), velocity_rad_s: Some(0.5), ..Default::default() };
        encode(ServoAddress { bus: 2, id }, &ServoCommand::Position(t), &JointUnits::new(1), &PositionFormat::default(), &QueryResolutions::default().format(), &mut f);
        f
    }

    #[test]
    fn a_request_is_parsed_for_its_servo_and_the_broadcast_id_only() {
        let f = command(21);
        assert!(parse_request(&f, 22).is_none());
        let r = parse_request(&f, 21).unwrap();
        assert!(r.reply && !r.broadcast && r.channel == Some(2));
        // the mode write (position, 10) and the position in revolutions
        assert_eq!(r.writes()[0], (0x000, 10.0));
        assert!(r.writes().iter().any(|&(reg, v)| reg == 0x020 && (v as f64 - 1.0 / std::f64::consts::TAU).abs() < 1e-4), "{:?}", r.writes());
        assert!(r.reads().iter().any(|&(reg, _)| reg == 0x001));
        let mut b = command(21);
        b.arbitration_id = (b.arbitration_id & !0x7f) | BROADCAST_ID as u32;
        assert!(parse_request(&b, 33).is_some_and(|r| r.broadcast));
    }

    #[test]
    fn a_reply_encoded_here_decodes_as_the_client_reads_a_moteus_reply() {
        let f = command(21);
        let r = parse_request(&f, 21).unwrap();
        let values = |reg| match reg {
            0x000 => 10.0,
            0x001 => 0.25,
            0x002 => -0.5,
            0x003 => 2.0,
            0x00f => 0.0,
            _ => 0.0,
        };
        let reply = encode_reply(21, &r, |reg| Some(values(reg)), &[], &mut Vec::new());
        let (id, s) = decode_reply(&reply, &JointUnits::new(1), &QueryResolutions::default()).unwrap();
        assert_eq!(id, 21);
        assert_eq!(s.mode, moteus_protocol::Mode::Position);
        assert!((s.position_rad - 0.25 * std::f64::consts::TAU).abs() < 1e-3, "{s:?}");
        assert!((s.velocity_rad_s + 0.5 * std::f64::consts::TAU).abs() < 1e-2 && (s.torque_nm - 2.0).abs() < 1e-2, "{s:?}");
    }
}
