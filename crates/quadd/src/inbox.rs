//! The arbitration rule (see `ipc.rs`) for a loop on the caller's own thread
//! (lockstep): the same three paths as the real-time loop's queues — the
//! e-stop first, mode changes in order, the velocity stream latest-wins — so
//! that a scenario, a gamepad recording or a script gets the same answers in
//! lockstep as in real time.

// (the admission rule serves the real-time queue in every build; the inbox, the lockstep runner's only)
#![cfg_attr(not(feature = "sim"), allow(dead_code))]

use std::collections::VecDeque;

use quad_control::{OperatorCommand, Request};

/// Mode changes waiting for the loop, at most (it takes one a cycle).
pub const MODE_QUEUE_CAPACITY: usize = 32;
/// Of those, the places only a stop or a sit may take: a burst of other
/// requests never leaves a stop without room.
const KEPT_FOR_STOPS: usize = 8;

/// A mode change that found no room: refused, with this answer. What is
/// queued is never dropped for a newer request.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("refused: {queued} requests are waiting for the control loop; `{request}` was not queued (try again)")]
pub struct QueueFull {
    pub queued: usize,
    pub request: &'static str,
}

/// Whether `request` may join `queued` mode changes: a stop or a sit while
/// there is any room, anything else while the room kept for them is left.
pub fn admit(queued: usize, request: &Request) -> Result<(), QueueFull> {
    let room = if matches!(request, Request::Stop | Request::Sit) { MODE_QUEUE_CAPACITY } else { MODE_QUEUE_CAPACITY - KEPT_FOR_STOPS };
    if queued < room { Ok(()) } else { Err(QueueFull { queued, request: request.name() }) }
}

#[derive(Debug, Default)]
pub struct Inbox {
    seq: u32,
    estop: Option<OperatorCommand>,
    modes: VecDeque<OperatorCommand>,
    stream: Option<OperatorCommand>,
    /// The last command handed to the loop.
    taken: u32,
}

impl Inbox {
    /// Queues a request on its path; returns its sequence number (a mode
    /// change may find the queue full: `admit`).
    pub fn send(&mut self, request: Request, stream: bool) -> Result<u32, QueueFull> {
        let op = OperatorCommand { seq: self.seq.saturating_add(1), request };
        if matches!(request, Request::Estop) {
            self.estop = Some(op);
        } else if stream {
            self.stream = Some(op);
        } else {
            admit(self.modes.len(), &request)?;
            self.modes.push_back(op);
        }
        self.seq = op.seq;
        Ok(self.seq)
    }

    /// The command for this cycle, if a new one: an e-stop before anything
    /// (what was queued before it is dropped), then the oldest mode change,
    /// then the stream's latest sample if it is newer than what was taken.
    pub fn next(&mut self) -> Option<OperatorCommand> {
        if let Some(e) = self.estop.take() {
            self.modes.retain(|c| c.seq > e.seq);
            self.stream = self.stream.filter(|c| c.seq > e.seq);
            self.taken = e.seq;
            return Some(e);
        }
        let c = self.modes.pop_front().or_else(|| self.stream.take().filter(|c| c.seq > self.taken))?;
        self.taken = c.seq;
        Some(c)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn item5_a_full_queue_refuses_the_newest_keeps_room_for_stops_and_never_drops_one() {
        let mut b = Inbox::default();
        let posture = Request::Posture(Default::default());
        let mut queued = Vec::new();
        for _ in 0..MODE_QUEUE_CAPACITY - KEPT_FOR_STOPS {
            queued.push(b.send(posture, false).unwrap());
        }
        // the burst's next request is refused, with its answer, and takes no number
        let e = b.send(posture, false).unwrap_err();
        assert!(e.to_string().contains("24 requests are waiting") && e.to_string().contains("`posture`"), "{e}");
        // a stop and a sit still find room, to the last place
        for k in 0..KEPT_FOR_STOPS {
            queued.push(b.send(if k % 2 == 0 { Request::Stop } else { Request::Sit }, false).unwrap());
        }
        assert!(b.send(Request::Stop, false).is_err(), "full");
        // the e-stop has a path of its own, never full
        let e = b.send(Request::Estop, false).unwrap();
        assert_eq!(b.next().map(|c| c.seq), Some(e));
        // the queue empties in order; nothing queued before the e-stop is taken after it
        assert_eq!(b.next(), None);
        assert!(queued.windows(2).all(|w| w[1] == w[0] + 1), "numbers only for what was queued: {queued:?}");
        for _ in 0..MODE_QUEUE_CAPACITY {
            b.send(posture, false).ok();
        }
        let mut taken = 0;
        while b.next().is_some() {
            taken += 1;
        }
        assert_eq!(taken, MODE_QUEUE_CAPACITY - KEPT_FOR_STOPS);
    }

    #[test]
    fn an_estop_goes_first_and_drops_what_came_before_it() {
        let mut b = Inbox::default();
        let _ = b.send(Request::Stand, false);
        let _ = b.send(Request::Walk { gait: Default::default(), velocity: [0.1, 0.0, 0.0] }, true);
        let _ = b.send(Request::Estop, false);
        let _ = b.send(Request::Clear, false);
        assert_eq!(b.next().map(|c| c.request), Some(Request::Estop));
        assert_eq!(b.next().map(|c| c.request), Some(Request::Clear));
        assert_eq!(b.next(), None);
    }

    #[test]
    fn modes_in_order_then_the_latest_sample_unless_a_mode_came_after_it() {
        let mut b = Inbox::default();
        let v = |x| Request::Walk { gait: Default::default(), velocity: [x, 0.0, 0.0] };
        let _ = b.send(v(0.1), true);
        let _ = b.send(v(0.2), true);
        let _ = b.send(Request::Stand, false);
        let _ = b.send(Request::Sit, false);
        assert_eq!(b.next().map(|c| c.request), Some(Request::Stand));
        assert_eq!(b.next().map(|c| c.request), Some(Request::Sit));
        // the sample is older than the sit: stale
        assert_eq!(b.next(), None);
        let _ = b.send(v(0.3), true);
        assert_eq!(b.next().map(|c| c.request), Some(v(0.3)));
    }
}
