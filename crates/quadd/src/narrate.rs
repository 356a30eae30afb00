//! What a run says as it goes (each command's answer, each transition and its
//! reason) and what its summary lists of them: for simulated and hardware runs alike.

use quad_control::{CommandResult, CycleRecord, State};
use serde_json::{Value, json};

/// A diagnostic command's answer must come within this, ns.
pub(crate) const DIAG_TIMEOUT_NS: u64 = 20_000_000;

/// Turns the controller's cycle records into what a run says as it goes (each
/// command's answer, each transition and its reason) and what its summary lists.
pub(crate) struct Narrator {
    quiet: bool,
    last_state: State,
    last_fault: Option<quad_control::FaultCause>,
    last_seq: u32,
    pub(crate) transitions: Vec<Value>,
    pub(crate) faults: Vec<Value>,
}

impl Narrator {
    pub(crate) fn new(quiet: bool) -> Self {
        Narrator { quiet, last_state: State::Idle, last_fault: None, last_seq: 0, transitions: Vec::new(), faults: Vec::new() }
    }

    /// One record at `t` s; `request` is the operator's latest. Returns the
    /// answer to a command the record is the first to carry ("accepted", "refused: …").
    pub(crate) fn record(&mut self, t: f64, rec: &CycleRecord, request: &quad_control::Request) -> Option<String> {
        let mut answer = None;
        if rec.command_seq != self.last_seq {
            self.last_seq = rec.command_seq;
            let text = match rec.command_result {
                Some(CommandResult::Refused(r)) => format!("refused: {r}"),
                Some(CommandResult::Clamped { velocity: v }) => format!("accepted, clamped to the limits: [{:.3}, {:.3}, {:.3}]", v[0], v[1], v[2]),
                _ => "accepted".to_string(),
            };
            say(self.quiet, t, &format!("`{}` {text}", request.name()));
            answer = Some(text);
        }
        if rec.state != self.last_state {
            let why = match (rec.state, rec.fault, rec.protect) {
                (State::Fault, Some(c), _) => format!(" ({c})"),
                (State::SittingDown | State::Walking, _, Some(quad_control::Protect::Battery { volts, limit_v })) => {
                    format!(" (the battery is low, {volts:.2} V below {limit_v:.2} V: sitting down while it can)")
                }
                (State::SittingDown | State::Walking, _, Some(quad_control::Protect::Hot { can_id, celsius, limit_c, .. })) => {
                    format!(" (servo {can_id} is hot, {celsius:.0} °C above {limit_c:.0} °C: sitting down while it can)")
                }
                _ => String::new(),
            };
            say(self.quiet, t, &format!("{} → {}{why}", self.last_state.name(), rec.state.name()));
            self.transitions.push(json!({ "t": t, "from": self.last_state.name(), "to": rec.state.name() }));
            self.last_state = rec.state;
        }
        if rec.fault != self.last_fault {
            if let Some(c) = rec.fault {
                self.faults.push(json!({ "t": t, "kind": c.kind(), "cause": c.to_string() }));
            }
            self.last_fault = rec.fault;
        }
        answer
    }
}

pub(crate) fn say(quiet: bool, t: f64, what: &str) {
    if !quiet {
        use std::io::Write as _;
        // a closed stdout (the reader of a pipe gone) must not panic the operator's thread
        let _ = writeln!(std::io::stdout(), "t = {t:7.3} s  {what}");
    }
}

/// A fall this soon after a push is the push's.
const PUSH_FALL_WITHIN_S: f64 = 3.0;

/// A run's summary in a few lines a person reads: how far it walked, how fast,
/// the pushes it took, falls, faults, frames outside the limits (the simulator's
/// truth; on hardware, what the controller saw).
pub(crate) fn run_summary(summary: &Value) -> String {
    use std::fmt::Write as _;
    let segs = summary["segments"].as_array().map_or(&[][..], |v| &v[..]);
    let walked: f64 = segs.iter().filter_map(|s| s["path_m"].as_f64()).sum();
    let peak = segs.iter().filter_map(|s| s["peak_speed_mps"].as_f64()).fold(0.0, f64::max);
    let fell_at = summary["fell_at"].as_f64();
    let pushes: Vec<f64> = segs.iter().filter(|s| s["entry"].get("push").is_some()).filter_map(|s| s["t0"].as_f64()).collect();
    // (a push not survived: the robot fell within a few seconds of it)
    let survived = pushes.iter().filter(|&&t| fell_at.is_none_or(|f| !(t..=t + PUSH_FALL_WITHIN_S).contains(&f))).count();
    let faults = summary["faults"].as_array().map_or(0, Vec::len);
    let mut out = String::new();
    let _ = writeln!(out, "summary:");
    if !segs.is_empty() {
        let _ = writeln!(out, "  walked        {walked:.2} m (the chassis' path while walking, simulator truth), peak speed {peak:.2} m/s");
        let _ = writeln!(out, "  pushes        {survived} of {} survived", pushes.len());
        let _ = writeln!(out, "  falls         {}", if summary["fell"] == true { format!("1 (at {:.2} s)", fell_at.unwrap_or(f64::NAN)) } else { "none".into() });
    }
    let _ = writeln!(out, "  faults        {faults}{}", summary["faults"].as_array().and_then(|f| f.first()).map_or(String::new(), |f| format!(" (first: {})", f["cause"].as_str().unwrap_or(""))));
    if let Some(n) = summary["limits_violated"].as_u64() {
        let _ = writeln!(out, "  limits        {n} frame(s) outside the configured limits");
    }
    let _ = writeln!(out, "  final state   {}", summary["final_state"].as_str().unwrap_or("?"));
    out
}
