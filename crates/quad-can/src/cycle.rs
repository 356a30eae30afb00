//! One control cycle on every bus at once: a command+query frame to every
//! servo, replies collected until a deadline, never blocking past it. Missing
//! and malformed replies are counted per servo; the last good state is kept
//! with its age; three consecutive misses make a servo lost.

use moteus_protocol::CanFdFrame;
use moteus_protocol::command::PositionFormat;
use moteus_protocol::query::QueryFormat;

use crate::protocol::{CommandError, CommandLimits, JointUnits, QueryResolutions, ServoAddress, ServoCommand, ServoState, decode_reply, encode};
use crate::transport::{Nanos, Transport, TransportError};

/// Consecutive missed replies after which a servo counts as lost.
pub const LOST_AFTER_MISSES: u32 = 3;

/// One servo the scheduler talks to.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ServoSpec {
    pub address: ServoAddress,
    pub units: JointUnits,
}

/// What the scheduler knows of one servo.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ServoHealth {
    /// Last good state and when it arrived.
    pub last: Option<(ServoState, Nanos)>,
    /// Did the last cycle get a good reply?
    pub fresh: bool,
    pub consecutive_misses: u32,
    pub misses: u64,
    pub malformed: u64,
    pub replies: u64,
}

impl ServoHealth {
    /// Age of the last good state at `now`, ns.
    pub fn age(&self, now: Nanos) -> Option<Nanos> {
        self.last.map(|(_, t)| now.saturating_sub(t))
    }
    pub fn lost(&self) -> bool {
        self.consecutive_misses >= LOST_AFTER_MISSES
    }
}

/// The result of one cycle.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CycleReport {
    pub started: Nanos,
    /// When the last reply arrived, or the deadline if some never did.
    pub finished: Nanos,
    pub replies: usize,
    pub missing: usize,
    pub malformed: usize,
    /// Frames that answered no servo of ours (other devices, stray traffic).
    pub stray: usize,
    /// Frames left over from earlier cycles (arrived after their deadline), discarded.
    pub late: usize,
    /// Servos now lost (≥ 3 consecutive misses).
    pub lost: usize,
    /// Bus errors this cycle (error frames, bus-off, a full queue, a device's
    /// failed read or write), by bus number; index 0 counts the transport's own
    /// failures that no one bus owns (a failed SPI transfer, poll). A bus's error
    /// costs that bus's frames only: the other buses' exchanges go on.
    pub bus_errors: [u16; 9],
}

/// Most bus errors one cycle takes before it gives up collecting replies: a
/// guard against a transport that fails every call without its clock moving
/// (one that does move stops at the deadline). Far more than a bus-off bus's
/// error frames in a period, so a noisy bus cannot end the others' collection.
const MAX_BUS_ERRORS_PER_CYCLE: usize = 4096;

/// The bus a transport error belongs to, if it is one bus's (and the cycle can
/// go on with the others).
fn bus_of_error(e: &TransportError) -> Option<u8> {
    match e {
        TransportError::BusOff { bus } | TransportError::BusError { bus, .. } | TransportError::BusIo { bus, .. } | TransportError::TxFull { bus } | TransportError::NoSuchBus { bus } => Some(*bus),
        _ => None,
    }
}

/// Why a cycle did not run.
#[derive(Debug, thiserror::Error)]
pub enum CycleError {
    #[error(transparent)]
    Command(#[from] CommandError),
    #[error(transparent)]
    Transport(#[from] TransportError),
    #[error("{given} commands for {servos} servos")]
    Count { given: usize, servos: usize },
}

/// Talks to a fixed set of servos over one transport, every cycle.
pub struct ServoBus<T: Transport> {
    pub transport: T,
    servos: Vec<ServoSpec>,
    health: Vec<ServoHealth>,
    limits: CommandLimits,
    position_format: PositionFormat,
    query: QueryFormat,
    query_resolutions: QueryResolutions,
    frame: CanFdFrame,
    /// (bus, id) → servo index + 1 (0: not ours).
    route: Box<[[u8; 128]; 9]>,
    got: Vec<bool>,
    /// The last cycle's frames, per servo: what was sent, and the reply taken
    /// (good or malformed), for logs.
    sent: Vec<CanFdFrame>,
    received: Vec<Option<CanFdFrame>>,
}

impl<T: Transport> ServoBus<T> {
    pub fn new(transport: T, servos: Vec<ServoSpec>, limits: CommandLimits, query: QueryResolutions) -> Result<Self, TransportError> {
        let mut route = Box::new([[0u8; 128]; 9]);
        for (i, s) in servos.iter().enumerate() {
            let (b, id) = (s.address.bus as usize, s.address.id as usize);
            if b >= 9 || id >= 128 || !transport.buses().contains(&s.address.bus) {
                return Err(TransportError::NoSuchBus { bus: s.address.bus });
            }
            route[b][id] = i as u8 + 1;
        }
        let n = servos.len();
        Ok(ServoBus {
            transport,
            servos,
            health: vec![ServoHealth::default(); n],
            limits,
            position_format: PositionFormat::default(),
            query: query.format(),
            query_resolutions: query,
            frame: CanFdFrame::new(),
            route,
            got: vec![false; n],
            sent: vec![CanFdFrame::new(); n],
            received: vec![None; n],
        })
    }

    pub fn servos(&self) -> &[ServoSpec] {
        &self.servos
    }
    pub fn health(&self) -> &[ServoHealth] {
        &self.health
    }
    /// The last cycle's raw frames per servo: the one sent, and the reply taken
    /// for it (`None`: no reply).
    pub fn frames(&self) -> (&[CanFdFrame], &[Option<CanFdFrame>]) {
        (&self.sent, &self.received)
    }

    /// Runs one cycle: `commands[i]` goes to servo i. Every command is checked
    /// against the limits first; if one is refused nothing is sent. Replies are
    /// collected until all have come or `deadline` passes.
    pub fn cycle(&mut self, commands: &[ServoCommand], deadline: Nanos) -> Result<CycleReport, CycleError> {
        if commands.len() != self.servos.len() {
            return Err(CycleError::Count { given: commands.len(), servos: self.servos.len() });
        }
        for (s, c) in self.servos.iter().zip(commands) {
            c.check(s.address, &self.limits)?;
        }
        let started = self.transport.now();
        // Replies carry no sequence number: whatever arrived after the last
        // deadline belongs to an earlier cycle and must not pass for this one's.
        // (A reply later than a whole period cannot be told from this cycle's.)
        let mut report = CycleReport { started, finished: started, replies: 0, missing: 0, malformed: 0, stray: 0, late: 0, lost: 0, bus_errors: [0; 9] };
        loop {
            match self.transport.receive(started) {
                Ok(Some(_)) => report.late += 1,
                Ok(None) => break,
                Err(e) => {
                    let (n, whole) = note(&mut report, e);
                    if n >= MAX_BUS_ERRORS_PER_CYCLE || whole {
                        break;
                    }
                }
            }
        }
        // interleave buses so every bus starts at once (transports queue per bus)
        for ((s, c), sent) in self.servos.iter().zip(commands).zip(&mut self.sent) {
            encode(s.address, c, &s.units, &self.position_format, &self.query, &mut self.frame);
            sent.clone_from(&self.frame);
            if let Err(e) = self.transport.send(&self.frame) {
                note(&mut report, e);
            }
        }
        self.got.iter_mut().for_each(|g| *g = false);
        self.received.iter_mut().for_each(|r| *r = None);
        let mut outstanding = self.servos.len();
        while outstanding > 0 {
            let frame = match self.transport.receive(deadline) {
                Ok(Some(f)) => f,
                Ok(None) => break,
                Err(e) => {
                    // (receiving failed for the transport as a whole, not one bus: no reply can come this cycle)
                    let (n, whole) = note(&mut report, e);
                    if n >= MAX_BUS_ERRORS_PER_CYCLE || whole || self.transport.now() >= deadline {
                        break;
                    }
                    continue;
                }
            };
            let bus = frame.channel.unwrap_or(0).min(8);
            let src = (frame.arbitration_id >> 8 & 0x7f) as usize;
            let idx = self.route[bus][src] as usize;
            if idx == 0 || self.got[idx - 1] {
                report.stray += 1;
                continue;
            }
            let i = idx - 1;
            self.received[i] = Some(frame.clone());
            match decode_reply(&frame, &self.servos[i].units, &self.query_resolutions) {
                Ok((_, state)) if state_is_sane(&state) => {
                    self.got[i] = true;
                    outstanding -= 1;
                    report.replies += 1;
                    let h = &mut self.health[i];
                    h.last = Some((state, self.transport.now()));
                    h.replies += 1;
                }
                _ => {
                    // a malformed reply counts, and the servo may still answer properly
                    report.malformed += 1;
                    self.health[i].malformed += 1;
                }
            }
        }
        report.finished = self.transport.now().min(deadline.max(started));
        for (h, &g) in self.health.iter_mut().zip(&self.got) {
            h.fresh = g;
            if g {
                h.consecutive_misses = 0;
            } else {
                h.consecutive_misses += 1;
                h.misses += 1;
                report.missing += 1;
            }
            if h.lost() {
                report.lost += 1;
            }
        }
        Ok(report)
    }
}

/// Counts a transport error in the report — one bus's in its slot, the whole
/// transport's in slot 0 — and returns the cycle's error count so far and
/// whether this one was the whole transport's. No I/O error
/// ends the cycle: the servos it cost go unanswered, and the controller's
/// silent-bus rules (its safe action) decide what follows — on the robot an
/// I/O error must never end the loop with the servos limp.
fn note(report: &mut CycleReport, e: TransportError) -> (usize, bool) {
    let bus = bus_of_error(&e);
    let slot = &mut report.bus_errors[(bus.unwrap_or(0) as usize).min(8)];
    *slot = slot.saturating_add(1);
    (report.bus_errors.iter().map(|&n| n as usize).sum(), bus.is_none())
}

/// A reply whose numbers cannot be a servo's state is malformed, not state.
fn state_is_sane(s: &ServoState) -> bool {
    s.position_rad.is_finite() && s.velocity_rad_s.is_finite() && s.torque_nm.is_finite()
}
