//! How a run ends without dropping the robot: a signal (SIGINT, SIGTERM: what
//! `systemctl stop`, a deploy, a package removal and Ctrl-C send) or the end of
//! a scenario asks for a sit from every state that bears the robot's weight —
//! walking (the walk stops, stands, then sits), standing, standing up — and
//! waits for it; a second signal gives up waiting. Whatever the state when the
//! run ends, the loop's exit frame damps every servo that was under command
//! (`rt_run::exit_commands`), so even an exit that could not sit is no limp
//! collapse.

use quad_control::{CommandResult, CycleRecord, Request, State};

/// What the ending reads of the latest cycle record.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Seen {
    pub state: State,
    pub command_seq: u32,
    pub command_result: Option<CommandResult>,
}

impl From<&CycleRecord> for Seen {
    fn from(r: &CycleRecord) -> Self {
        Seen { state: r.state, command_seq: r.command_seq, command_result: r.command_result }
    }
}

/// After a signal or the scenario's end, the longest wait for the walk's stop
/// and the sit-down, s. Below the unit's `TimeoutStopSec` (20 s), so the daemon
/// ends on its own terms, with its damping frame, before systemd's SIGKILL.
pub(crate) const SIT_BEFORE_EXIT_S: f64 = 15.0;
/// A sit the controller did not take (it accepts one in every state that bears
/// weight today; this guards a future refusal, or a sit lost to a full queue)
/// is asked again this often, s.
const ASK_AGAIN_S: f64 = 0.5;

/// What the runner does this pass while ending.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum EndStep {
    /// Send this request (its sequence number goes to `Ending::sent`).
    Ask(Request),
    /// The robot is on its way down: keep running the loop.
    Wait,
    /// Nothing bears weight any more (or the wait is over): end the loop.
    Done(EndReason),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum EndReason {
    /// Sitting (idle), or in a state where the exit frame's damping is what is
    /// wanted (fault, e-stop, folded, homing).
    Settled,
    /// The sit did not finish within `SIT_BEFORE_EXIT_S`.
    TimedOut,
    /// A second signal: damping at once.
    Escalated,
}

/// The ending's progress: when it began, and the sit asked for.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Ending {
    pub began_s: f64,
    /// The sit's sequence number and when it was sent.
    sit: Option<(u32, f64)>,
}

impl Ending {
    pub(crate) fn new(began_s: f64) -> Self {
        Ending { began_s, sit: None }
    }

    /// The sit request just sent as command `seq`.
    pub(crate) fn sent(&mut self, seq: u32, t: f64) {
        self.sit = Some((seq, t));
    }

    /// This pass's step at `t` s, from the latest cycle record (none: the loop
    /// has not run a cycle, so nothing is under command) and the signals seen.
    pub(crate) fn step(&self, t: f64, rec: Option<Seen>, signals: u32) -> EndStep {
        if signals >= 2 {
            return EndStep::Done(EndReason::Escalated);
        }
        let Some(rec) = rec else { return EndStep::Done(EndReason::Settled) };
        let bearing = matches!(rec.state, State::Standing | State::StandingUp | State::Walking | State::SittingDown);
        if !bearing {
            return EndStep::Done(EndReason::Settled);
        }
        if t - self.began_s > SIT_BEFORE_EXIT_S {
            return EndStep::Done(EndReason::TimedOut);
        }
        if rec.state == State::SittingDown {
            return EndStep::Wait;
        }
        match self.sit {
            None => EndStep::Ask(Request::Sit),
            Some((seq, at)) => {
                // answered and refused, or taken and yet standing still (a stop the sit
                // should have followed): ask again, not too often
                let refused = rec.command_seq == seq && matches!(rec.command_result, Some(CommandResult::Refused(_)));
                let ignored = rec.command_seq >= seq && rec.state == State::Standing;
                if (refused || ignored) && t - at >= ASK_AGAIN_S { EndStep::Ask(Request::Sit) } else { EndStep::Wait }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use quad_control::Refusal;

    fn rec(state: State, command_seq: u32, command_result: Option<CommandResult>) -> Seen {
        Seen { state, command_seq, command_result }
    }

    #[test]
    fn every_state_that_bears_weight_is_sat_down_and_a_second_signal_ends_at_once() {
        for s in [State::Standing, State::StandingUp, State::Walking] {
            let e = Ending::new(0.0);
            assert_eq!(e.step(0.1, Some(rec(s, 0, None)), 1), EndStep::Ask(Request::Sit), "{s}");
            assert_eq!(e.step(0.1, Some(rec(s, 0, None)), 2), EndStep::Done(EndReason::Escalated), "{s}");
        }
        for s in [State::Idle, State::Homing, State::Folded, State::Fault, State::Estop] {
            assert_eq!(Ending::new(0.0).step(0.1, Some(rec(s, 0, None)), 1), EndStep::Done(EndReason::Settled), "{s}");
        }
        assert_eq!(Ending::new(0.0).step(0.1, None, 1), EndStep::Done(EndReason::Settled));
    }

    #[test]
    fn a_walk_is_waited_for_a_refused_sit_asked_again_and_the_wait_bounded() {
        let mut e = Ending::new(0.0);
        e.sent(5, 0.1);
        // accepted while walking: the walk's stop comes first
        assert_eq!(e.step(2.0, Some(rec(State::Walking, 5, Some(CommandResult::Accepted))), 1), EndStep::Wait);
        assert_eq!(e.step(4.0, Some(rec(State::SittingDown, 5, Some(CommandResult::Accepted))), 1), EndStep::Wait);
        let refused = Some(CommandResult::Refused(Refusal::NotInState { request: "sit", state: State::Walking }));
        assert_eq!(e.step(0.3, Some(rec(State::Walking, 5, refused)), 1), EndStep::Wait);
        assert_eq!(e.step(0.7, Some(rec(State::Walking, 5, refused)), 1), EndStep::Ask(Request::Sit));
        assert_eq!(e.step(1.0, Some(rec(State::Standing, 5, Some(CommandResult::Accepted))), 1), EndStep::Ask(Request::Sit));
        assert_eq!(e.step(SIT_BEFORE_EXIT_S + 0.1, Some(rec(State::Walking, 5, None)), 1), EndStep::Done(EndReason::TimedOut));
    }
}
