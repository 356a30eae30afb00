//! Everything that parses bytes or lines from the outside, driven by arbitrary
//! input: the fuzz target (crates/quad-can/fuzz) and a property test call this.
//! It must never panic.

use moteus_protocol::CanFdFrame;

use crate::cycle::{ServoBus, ServoSpec};
use crate::fdcanusb::{device, interpret_device_line};
use crate::protocol::{CommandLimits, JointUnits, QueryResolutions, ServoAddress, ServoCommand, decode_reply};
use crate::server::{encode_reply, parse_request};
use crate::transport::{Nanos, Transport, TransportError};

/// A transport that delivers given frames (reply routing under fuzzing).
struct Scripted {
    frames: Vec<CanFdFrame>,
    now: Nanos,
}

impl Transport for Scripted {
    fn buses(&self) -> &[u8] {
        &[1, 2, 3, 4]
    }
    fn now(&self) -> Nanos {
        self.now
    }
    fn send(&mut self, _frame: &CanFdFrame) -> Result<(), TransportError> {
        Ok(())
    }
    fn receive(&mut self, deadline: Nanos) -> Result<Option<CanFdFrame>, TransportError> {
        self.now = (self.now + 1000).min(deadline);
        Ok(self.frames.pop())
    }
}

fn frame_from(bytes: &[u8]) -> CanFdFrame {
    let mut f = CanFdFrame::new();
    if bytes.len() >= 3 {
        f.arbitration_id = u32::from_le_bytes([bytes[0], bytes[1], bytes[2], 0]);
        f.channel = Some((bytes[0] % 5) as usize);
        let data = &bytes[3..];
        let n = data.len().min(64);
        f.data[..n].copy_from_slice(&data[..n]);
        f.size = n as u8;
    }
    f
}

/// Feeds `data` to every parser.
pub fn parse_everything(data: &[u8]) {
    // fdcanusb lines, both directions, with and without checksums
    for line in data.split(|&b| b == b'\n') {
        for checksum in [false, true] {
            let _ = interpret_device_line(line, checksum);
            let _ = device::parse_host_line(line, checksum);
        }
    }
    // CAN payloads: reply decoding, a servo's request parsing and reply encoding, diagnostic replies
    let units = JointUnits::new(-1);
    let mut console = data.to_vec();
    for chunk in data.chunks(67) {
        let mut f = frame_from(chunk);
        let _ = decode_reply(&f, &units, &QueryResolutions::default());
        let _ = moteus_protocol::diagnostic::parse_server_to_client(f.payload(), 1);
        f.arbitration_id = (f.arbitration_id & !0x7f) | 11;
        if let Some(req) = parse_request(&f, 11) {
            let _ = encode_reply(11, &req, |reg| (reg % 7 != 3).then_some(reg as f32 * 0.37 - 3.0), &[(0, 2)], &mut console);
        }
    }
    // reply routing in the scheduler
    let specs: Vec<ServoSpec> = (1..=4u8).flat_map(|b| (1..=3u8).map(move |j| ServoSpec { address: ServoAddress { bus: b, id: 10 * b + j }, units: JointUnits::new(1) })).collect();
    let frames = data.chunks(67).map(frame_from).collect();
    let limits = CommandLimits { max_torque_nm: 32.3, max_velocity_rad_s: 60.0, max_watchdog_timeout_s: 0.1 };
    if let Ok(mut bus) = ServoBus::new(Scripted { frames, now: 0 }, specs, limits, QueryResolutions::default()) {
        let _ = bus.cycle(&[ServoCommand::Query; 12], 1_000_000);
    }
}
