//! The bus planner: from the servo map and the frames a cycle sends, each
//! bus's time on the wire per cycle, its utilisation at a loop rate, and the
//! highest rate it can carry.

use moteus_protocol::CanFdFrame;
use moteus_protocol::command::PositionFormat;

use crate::protocol::{JointUnits, PositionTarget, QueryResolutions, ServoAddress, ServoCommand, encode};
use crate::server::{encode_reply, parse_request};

use crate::wire::{BitRates, fd_frame_bits};

/// One bus in the plan.
#[derive(Debug, Clone, PartialEq)]
pub struct BusPlan {
    pub bus: u8,
    pub servos: usize,
    /// Command+query frame: payload bytes and time on the wire, ns.
    pub command_bytes: usize,
    pub command_ns: u64,
    /// Reply frame.
    pub reply_bytes: usize,
    pub reply_ns: u64,
    /// Per cycle: every servo's command and reply plus turnarounds, ns.
    pub cycle_ns: u64,
    /// Highest loop rate this bus carries, Hz.
    pub max_rate_hz: f64,
    /// Fraction of the bus a loop rate takes (only with a rate).
    pub utilisation: Option<f64>,
}

/// The plan for all buses.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    pub rates: BitRates,
    pub turnaround_ns: u64,
    pub buses: Vec<BusPlan>,
    pub rate_hz: Option<f64>,
}

impl Plan {
    /// Buses that cannot carry the rate.
    pub fn overloaded(&self) -> impl Iterator<Item = &BusPlan> {
        self.buses.iter().filter(|b| b.utilisation.is_some_and(|u| u > 1.0))
    }
    /// The rate the slowest bus allows.
    pub fn max_rate_hz(&self) -> f64 {
        self.buses.iter().map(|b| b.max_rate_hz).fold(f64::INFINITY, f64::min)
    }
}

/// What each servo is sent every cycle, for planning.
#[derive(Debug, Clone)]
pub struct CycleFrames {
    /// A representative command (its fields decide the frame's size).
    pub target: PositionTarget,
    pub format: PositionFormat,
    pub query: QueryResolutions,
}

impl Default for CycleFrames {
    /// The daemon's per-cycle command: position, velocity and feed-forward torque.
    fn default() -> Self {
        CycleFrames {
            target: PositionTarget { position_rad: Some(0.7), velocity_rad_s: Some(0.3), feedforward_torque_nm: Some(1.5), ..Default::default() },
            format: PositionFormat::default(),
            query: QueryResolutions::default(),
        }
    }
}

/// Plans `servos` (address list) at `rate_hz`. The frames are the ones a cycle
/// really sends and the reply the protocol encodes for them ([`crate::server`]), with
/// representative values; their stuff bits are counted exactly.
pub fn plan(servos: &[ServoAddress], frames: &CycleFrames, rates: BitRates, turnaround_ns: u64, rate_hz: Option<f64>) -> Plan {
    let mut buses: Vec<u8> = servos.iter().map(|s| s.bus).collect();
    buses.sort();
    buses.dedup();
    let target = frames.target;
    let mut out = Vec::new();
    for bus in buses {
        let on_bus: Vec<&ServoAddress> = servos.iter().filter(|s| s.bus == bus).collect();
        let mut cycle_ns: u64 = 0;
        let (mut cmd_bytes, mut cmd_ns, mut rep_bytes, mut rep_ns) = (0, 0, 0, 0);
        for a in &on_bus {
            let mut frame = CanFdFrame::new();
            encode(**a, &ServoCommand::Position(target), &JointUnits::new(1), &frames.format, &frames.query.format(), &mut frame);
            // the reply as the firmware encodes it, with representative values (stuff bits depend on them)
            let req = parse_request(&frame, a.id).expect("addressed to the servo");
            let value = |reg| match reg {
                0x001 => 0.11,
                0x002 => 0.01,
                0x003 => 1.5,
                0x00d => 22.2,
                0x00a | 0x00e => 30.0,
                _ => 0.0,
            };
            let reply = encode_reply(a.id, &req, |reg| Some(value(reg)), &[], &mut Vec::new());
            let c = fd_frame_bits(frame.arbitration_id, frame.payload(), true).nanos(&rates);
            let r = fd_frame_bits(reply.arbitration_id, reply.payload(), true).nanos(&rates);
            cycle_ns = cycle_ns.saturating_add(c).saturating_add(r).saturating_add(turnaround_ns);
            (cmd_bytes, cmd_ns, rep_bytes, rep_ns) = (frame.size as usize, c, reply.size as usize, r);
        }
        let max_rate_hz = 1e9 / (cycle_ns.max(1)) as f64;
        out.push(BusPlan {
            bus,
            servos: on_bus.len(),
            command_bytes: cmd_bytes,
            command_ns: cmd_ns,
            reply_bytes: rep_bytes,
            reply_ns: rep_ns,
            cycle_ns,
            max_rate_hz,
            utilisation: rate_hz.map(|r| cycle_ns as f64 * r / 1e9),
        });
    }
    Plan { rates, turnaround_ns, buses: out, rate_hz }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn addrs(per_bus: &[(u8, u8)]) -> Vec<ServoAddress> {
        let mut v = Vec::new();
        for &(bus, n) in per_bus {
            for k in 0..n {
                v.push(ServoAddress { bus, id: 10 * bus + k + 1 });
            }
        }
        v
    }

    #[test]
    fn physical_limits() {
        let q = CycleFrames::default();
        let one = plan(&addrs(&[(1, 12)]), &q, BitRates::default(), 0, Some(400.0));
        let r1 = one.max_rate_hz();
        assert!((380.0..480.0).contains(&r1), "12 on one bus: {r1} Hz");
        assert!(one.overloaded().count() == 0);
        let four = plan(&addrs(&[(1, 3), (2, 3), (3, 3), (4, 3)]), &q, BitRates::default(), 0, Some(2000.0));
        let r4 = four.max_rate_hz();
        assert!((1500.0..1900.0).contains(&r4), "3 on each of 4: {r4} Hz");
        assert_eq!(four.overloaded().count(), 4);
        let b = &four.buses[0];
        assert!((18..=24).contains(&b.command_bytes) && (20..=24).contains(&b.reply_bytes), "{b:?}");
        // a full command (gains, limits, watchdog as floats) doubles the command frame
        let full = CycleFrames { target: PositionTarget { kp_scale: Some(1.0), kd_scale: Some(1.0), max_torque_nm: Some(20.0), watchdog_timeout_s: Some(0.1), ..q.target }, ..q.clone() };
        assert!(plan(&addrs(&[(1, 12)]), &full, BitRates::default(), 0, None).max_rate_hz() < 0.85 * r1);
    }
}
