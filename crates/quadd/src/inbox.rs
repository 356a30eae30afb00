//! The arbitration rule (see `ipc.rs`) for a loop on the caller's own thread
//! (lockstep): the same three paths as the real-time loop's queues — the
//! e-stop first, mode changes in order, the velocity stream latest-wins — so
//! that a scenario, a gamepad recording or a script gets the same answers in
//! lockstep as in real time.

use std::collections::VecDeque;

use quad_control::{OperatorCommand, Request};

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
    /// Queues a request on its path; returns its sequence number.
    pub fn send(&mut self, request: Request, stream: bool) -> u32 {
        self.seq = self.seq.saturating_add(1);
        let op = OperatorCommand { seq: self.seq, request };
        if matches!(request, Request::Estop) {
            self.estop = Some(op);
        } else if stream {
            self.stream = Some(op);
        } else {
            self.modes.push_back(op);
        }
        self.seq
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
    fn an_estop_goes_first_and_drops_what_came_before_it() {
        let mut b = Inbox::default();
        b.send(Request::Stand, false);
        b.send(Request::Walk { gait: Default::default(), velocity: [0.1, 0.0, 0.0] }, true);
        b.send(Request::Estop, false);
        b.send(Request::Clear, false);
        assert_eq!(b.next().map(|c| c.request), Some(Request::Estop));
        assert_eq!(b.next().map(|c| c.request), Some(Request::Clear));
        assert_eq!(b.next(), None);
    }

    #[test]
    fn modes_in_order_then_the_latest_sample_unless_a_mode_came_after_it() {
        let mut b = Inbox::default();
        let v = |x| Request::Walk { gait: Default::default(), velocity: [x, 0.0, 0.0] };
        b.send(v(0.1), true);
        b.send(v(0.2), true);
        b.send(Request::Stand, false);
        b.send(Request::Sit, false);
        assert_eq!(b.next().map(|c| c.request), Some(Request::Stand));
        assert_eq!(b.next().map(|c| c.request), Some(Request::Sit));
        // the sample is older than the sit: stale
        assert_eq!(b.next(), None);
        b.send(v(0.3), true);
        assert_eq!(b.next().map(|c| c.request), Some(v(0.3)));
    }
}
