//! A simulated CAN-FD network in process: buses carrying frames between the
//! host and attached devices (emulated servos), with each frame's time on the
//! wire modelled bit for bit (crate::wire) and arbitration by identifier, and
//! faults to inject per servo: drop, delay, corrupt, absent.
//!
//! Time is virtual (deterministic, as fast as the host runs) unless `pace` is
//! set, in which case `receive` sleeps until a frame's simulated arrival.

use std::collections::VecDeque;

use moteus_protocol::CanFdFrame;

use crate::transport::{Nanos, Transport, TransportError, bus_of};
use crate::wire::{BitRates, fd_frame_bits};

/// Something on a bus that answers frames (an emulated moteus).
pub trait SimDevice {
    /// CAN id.
    fn id(&self) -> u8;
    /// A frame addressed to this device arrived at `now`; the reply, if any.
    fn on_frame(&mut self, frame: &CanFdFrame, now: Nanos) -> Option<CanFdFrame>;
}

/// Faults to inject for one device.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Fault {
    /// The device is not on the bus at all.
    pub absent: bool,
    /// Probability that a reply is lost.
    pub drop_probability: f64,
    /// Drop this many next replies.
    pub drop_next: u32,
    /// Extra reply latency, ns.
    pub delay_ns: u64,
    /// Probability that a reply arrives malformed (garbled payload that passed CRC).
    pub corrupt_probability: f64,
}

#[derive(Debug, Clone)]
struct Pending {
    ready: Nanos,
    seq: u64,
    frame: CanFdFrame,
    from_host: bool,
}

/// An error injected on a whole bus: what an error frame (or an fdcanusb `ERR`
/// line) looks like to the host — the frames sent meanwhile are lost.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct BusFault {
    /// The next this many sends on the bus fail with a bus error.
    pub burst: u32,
    /// Every send fails (a failed bus).
    pub persistent: bool,
}

struct Line {
    bus: u8,
    bus_fault: BusFault,
    devices: Vec<Box<dyn SimDevice>>,
    faults: Vec<(u8, Fault)>,
    wire_free: Nanos,
    pending: Vec<Pending>,
    /// Busy time accumulated (for utilisation), ns.
    busy_ns: u64,
}

/// Settings of the simulated network.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimConfig {
    pub rates: BitRates,
    /// Time from a command's end on the wire until the servo's reply is ready, ns.
    pub turnaround_ns: u64,
    /// Seed of the fault injector's random numbers.
    pub seed: u64,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig { rates: BitRates::default(), turnaround_ns: 0, seed: 0x5eed }
    }
}

/// The simulated network.
pub struct SimNetwork {
    lines: Vec<Line>,
    bus_ids: Vec<u8>,
    config: SimConfig,
    now: Nanos,
    seq: u64,
    rng: u64,
    to_host: VecDeque<(Nanos, CanFdFrame)>,
    pace: Option<(std::time::Instant, Nanos)>,
    /// Frames sent by the host / delivered to it, and replies dropped or corrupted.
    pub stats: SimStats,
}

/// Counters of what the network did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SimStats {
    pub host_frames: u64,
    pub replies: u64,
    pub dropped: u64,
    pub corrupted: u64,
    pub unanswered: u64,
    /// Sends refused by an injected bus error.
    pub bus_errors: u64,
}

impl SimNetwork {
    pub fn new(config: SimConfig) -> Self {
        SimNetwork { lines: Vec::new(), bus_ids: Vec::new(), config, now: 0, seq: 0, rng: config.seed | 1, to_host: VecDeque::new(), pace: None, stats: SimStats::default() }
    }

    /// Adds a device to a bus (creating the bus).
    pub fn attach(&mut self, bus: u8, device: Box<dyn SimDevice>) {
        let line = self.line_or_new(bus);
        line.devices.push(device);
    }

    fn line_or_new(&mut self, bus: u8) -> &mut Line {
        if let Some(i) = self.lines.iter().position(|l| l.bus == bus) {
            return &mut self.lines[i];
        }
        self.lines.push(Line { bus, bus_fault: BusFault::default(), devices: Vec::new(), faults: Vec::new(), wire_free: 0, pending: Vec::new(), busy_ns: 0 });
        self.bus_ids.push(bus);
        self.lines.last_mut().expect("just pushed")
    }

    /// Sets the faults of device `id` on `bus`.
    pub fn set_fault(&mut self, bus: u8, id: u8, fault: Fault) {
        let line = self.line_or_new(bus);
        match line.faults.iter_mut().find(|(i, _)| *i == id) {
            Some(f) => f.1 = fault,
            None => line.faults.push((id, fault)),
        }
    }

    /// Injects an error on a whole bus (replacing any earlier one).
    pub fn set_bus_fault(&mut self, bus: u8, fault: BusFault) {
        self.line_or_new(bus).bus_fault = fault;
    }

    /// Follows the wall clock from now on: `receive` sleeps until simulated arrivals.
    pub fn pace_in_real_time(&mut self) {
        self.pace = Some((std::time::Instant::now(), self.now));
    }

    /// Advances virtual time (e.g. the rest of a control period).
    pub fn advance_to(&mut self, t: Nanos) {
        self.run_until(t);
        self.now = self.now.max(t);
    }

    /// Busy time of each bus so far, ns.
    pub fn busy_ns(&self) -> Vec<(u8, u64)> {
        self.lines.iter().map(|l| (l.bus, l.busy_ns)).collect()
    }

    /// Access to a device (for tests and the simulator's plant).
    pub fn device_mut(&mut self, bus: u8, id: u8) -> Option<&mut Box<dyn SimDevice>> {
        self.lines.iter_mut().find(|l| l.bus == bus)?.devices.iter_mut().find(|d| d.id() == id)
    }

    fn random(&mut self) -> f64 {
        // xorshift64*: deterministic per seed
        self.rng ^= self.rng >> 12;
        self.rng ^= self.rng << 25;
        self.rng ^= self.rng >> 27;
        (self.rng.wrapping_mul(0x2545_f491_4f6c_dd1d) >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Runs every bus's wire until time `t`: transmissions that start before `t`
    /// complete (and are delivered) even if they end after it.
    fn run_until(&mut self, t: Nanos) {
        for li in 0..self.lines.len() {
            loop {
                let line = &self.lines[li];
                // the earliest moment the wire can start something
                let Some(ready_min) = line.pending.iter().map(|p| p.ready).min() else { break };
                let start = ready_min.max(line.wire_free);
                if start > t {
                    break;
                }
                // arbitration: among frames ready at `start`, the lowest identifier wins
                let idx = line.pending.iter().enumerate().filter(|(_, p)| p.ready <= start).min_by_key(|(_, p)| (p.frame.arbitration_id & 0x1fff_ffff, p.seq)).map(|(i, _)| i).expect("one is ready");
                let p = self.lines[li].pending.swap_remove(idx);
                let dur = fd_frame_bits(p.frame.arbitration_id, p.frame.payload(), p.frame.brs_enabled()).nanos(&self.config.rates);
                let end = start + dur;
                self.lines[li].wire_free = end;
                self.lines[li].busy_ns += dur;
                if p.from_host {
                    self.deliver_to_devices(li, &p.frame, end);
                } else {
                    self.to_host.push_back((end, p.frame));
                }
            }
        }
    }

    fn deliver_to_devices(&mut self, li: usize, frame: &CanFdFrame, at: Nanos) {
        let dest = (frame.arbitration_id & 0x7f) as u8;
        if dest == crate::server::BROADCAST_ID {
            // every device on the bus takes a broadcast (mjlib micro_server.cc), each replying if asked
            let ids: Vec<u8> = self.lines[li].devices.iter().map(|d| d.id()).collect();
            for id in ids {
                self.deliver_to(li, frame, at, id);
            }
            return;
        }
        self.deliver_to(li, frame, at, dest);
    }

    fn deliver_to(&mut self, li: usize, frame: &CanFdFrame, at: Nanos, dest: u8) {
        let fault = self.lines[li].faults.iter().find(|(i, _)| *i == dest).map(|f| f.1).unwrap_or_default();
        if fault.absent {
            self.stats.unanswered += 1;
            return;
        }
        let Some(dev) = self.lines[li].devices.iter_mut().find(|d| d.id() == dest) else {
            self.stats.unanswered += 1;
            return;
        };
        let Some(mut reply) = dev.on_frame(frame, at) else { return };
        reply.channel = frame.channel;
        if fault.drop_next > 0 {
            if let Some(f) = self.lines[li].faults.iter_mut().find(|(i, _)| *i == dest) {
                f.1.drop_next -= 1;
            }
            self.stats.dropped += 1;
            return;
        }
        if fault.drop_probability > 0.0 && self.random() < fault.drop_probability {
            self.stats.dropped += 1;
            return;
        }
        if fault.corrupt_probability > 0.0 && self.random() < fault.corrupt_probability {
            let n = reply.size as usize;
            if n > 0 {
                // garble the payload: what a confused firmware or a framing bug would produce
                let k = (self.random() * n as f64) as usize % n;
                reply.data[k] ^= 0xa5;
                reply.size = (k as u8).max(1);
            }
            self.stats.corrupted += 1;
        }
        self.stats.replies += 1;
        self.seq += 1;
        let ready = at + self.config.turnaround_ns + fault.delay_ns;
        self.lines[li].pending.push(Pending { ready, seq: self.seq, frame: reply, from_host: false });
    }
}

impl Transport for SimNetwork {
    fn buses(&self) -> &[u8] {
        &self.bus_ids
    }

    fn now(&self) -> Nanos {
        self.now
    }

    fn send(&mut self, frame: &CanFdFrame) -> Result<(), TransportError> {
        let bus = bus_of(frame)?;
        let now = self.now;
        self.seq += 1;
        let seq = self.seq;
        let line = self.lines.iter_mut().find(|l| l.bus == bus).ok_or(TransportError::NoSuchBus { bus })?;
        if line.pending.len() >= 64 {
            return Err(TransportError::TxFull { bus });
        }
        let bf = &mut line.bus_fault;
        if bf.persistent || bf.burst > 0 {
            bf.burst = bf.burst.saturating_sub(1);
            self.stats.bus_errors += 1;
            return Err(TransportError::BusError { bus, detail: "error frame (injected)".into() });
        }
        line.pending.push(Pending { ready: now, seq, frame: frame.clone(), from_host: true });
        self.stats.host_frames += 1;
        Ok(())
    }

    fn receive(&mut self, deadline: Nanos) -> Result<Option<CanFdFrame>, TransportError> {
        loop {
            let next_start = self.next_event();
            let earliest = self.to_host.iter().enumerate().min_by_key(|(_, (t, _))| *t).map(|(i, (t, _))| (i, *t));
            match (earliest, next_start) {
                // nothing that starts later can arrive sooner (a frame takes time on the wire)
                (Some((i, t)), ns) if ns.is_none_or(|ns| t <= ns) => {
                    if t > deadline {
                        break;
                    }
                    let (_, frame) = self.to_host.remove(i).expect("present");
                    self.wait_until(t);
                    return Ok(Some(frame));
                }
                (_, Some(ns)) if ns <= deadline => self.run_until(ns),
                _ => break,
            }
        }
        self.wait_until(deadline);
        Ok(None)
    }
}

impl SimNetwork {
    fn next_event(&self) -> Option<Nanos> {
        self.lines.iter().filter_map(|l| l.pending.iter().map(|p| p.ready.max(l.wire_free)).min()).min()
    }

    fn wait_until(&mut self, t: Nanos) {
        if t > self.now {
            if let Some((wall0, sim0)) = self.pace {
                let target = wall0 + std::time::Duration::from_nanos(t - sim0);
                let now = std::time::Instant::now();
                if target > now {
                    std::thread::sleep(target - now);
                }
            }
            self.now = t;
        }
    }
}
