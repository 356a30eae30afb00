//! The controller against an ideal kinematic plant (servos that reach what they
//! are told at once, knees that stop at their hard stop with moteus' limit code
//! 102, an IMU that reads level): every state, transition and guard, every
//! fault rule, the diagnostic slot, determinism and no allocation per cycle.
//! Physics is the simulator's job (`tests/run_*.rs` at the workspace root).

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use quad_can::{Mode, ServoCommand};
use quad_config::{JointId, SERVOS, ServoId};
use quad_control::*;

struct Counting;
static ALLOCS: AtomicUsize = AtomicUsize::new(0);
thread_local! {
    static COUNTED: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        if COUNTED.try_with(|c| c.get()).unwrap_or(false) {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
}
#[global_allocator]
static GLOBAL: Counting = Counting;

fn controller() -> Controller {
    quad_control::testing::shipped_controller()
}

use quad_control::testing::KinematicPlant as Plant;

fn standing() -> (Controller, Plant) {
    let mut c = controller();
    let mut p = Plant::new(&c);
    p.run(&mut c, 0.1);
    p.command(Request::Stand);
    p.until(&mut c, State::Standing, 10.0);
    p.run(&mut c, 0.1);
    (c, p)
}

fn result(out: &CycleOutput) -> CommandResult {
    out.record.command_result.expect("a command was answered")
}

#[test]
fn idle_at_start_and_nothing_moves_without_a_command() {
    let mut c = controller();
    let mut p = Plant::new(&c);
    for _ in 0..800 {
        let out = p.cycle(&mut c);
        assert_eq!(out.record.state, State::Idle);
        // only queries: servos a crashed daemon left in timeout damping stay in it
        assert!(out.commands.iter().all(|c| *c == ServoCommand::Query), "{:?}", out.commands);
        assert!(out.diag.is_none());
    }
}

#[test]
fn stand_homes_then_stands_up_and_sit_returns_to_idle() {
    let mut c = controller();
    let mut p = Plant::new(&c);
    p.run(&mut c, 0.1);
    p.command(Request::Stand);
    let mut states = vec![State::Idle];
    let mut steps = Vec::new();
    for _ in 0..(8.0 / 0.0025) as usize {
        let out = p.cycle(&mut c);
        if *states.last().unwrap() != out.record.state {
            states.push(out.record.state);
        }
        if steps.last() != Some(&out.record.step) {
            steps.push(out.record.step);
        }
        if out.record.state == State::Homing && out.record.step == Step::StopAll {
            assert!(out.commands.iter().all(|c| *c == ServoCommand::Stop), "servos stopped first");
        }
        if out.record.step == Step::Knees {
            // knees slowly, at low torque, velocity only; the others hold
            for id in ServoId::all() {
                let ServoCommand::Position(t) = out.commands[id.index()] else { panic!("{:?}", out.commands[id.index()]) };
                if id.joint() == JointId::Lower {
                    assert!(t.position_rad.unwrap().is_nan() && t.max_torque_nm == Some(3.5));
                    assert!((t.velocity_rad_s.unwrap().abs() - 0.1 * std::f64::consts::TAU).abs() < 1e-12);
                } else {
                    assert!(t.position_rad.unwrap().is_finite());
                }
            }
        }
    }
    assert_eq!(states, vec![State::Idle, State::Homing, State::Folded, State::StandingUp, State::Standing]);
    assert_eq!(steps[..7], [Step::StopAll, Step::ServoLimits, Step::Knees, Step::Rezero, Step::ServoLimits, Step::None, Step::FootMove]);
    assert!(c.homed());
    // homing's requests: each servo's position limits cleared (the firmware would hold a knee
    // at a previous homing's bound short of its stop), 12 re-zeroes, then each servo's
    // lower and upper position limit
    assert_eq!(p.diag_log.len(), 60);
    for (k, d) in p.diag_log[..24].iter().enumerate() {
        let DiagAction::ConfSet { key, value } = d.action else { panic!("request {k}: {d:?}") };
        assert!(value.is_nan() && d.servo.index() == k / 2 && key == if k % 2 == 0 { ConfKey::PositionMin } else { ConfKey::PositionMax }, "request {k}: {d:?}");
        let mut line = String::new();
        d.write_line(&mut line).unwrap();
        assert!(line.ends_with(" nan"), "{line}");
    }
    let log = &p.diag_log[24..];
    let params = c.params().clone();
    for (k, d) in log.iter().enumerate() {
        let e = params.map.get(d.servo);
        match (k, d.action) {
            (0..12, DiagAction::SetOutput { position_rev }) => {
                assert_eq!(d.servo.index(), k);
                let rad = if e.joint == JointId::Lower { params.homing.knee_stop_rad[e.leg.index()] } else { params.home[e.leg.index()][e.joint.index()] };
                assert!((position_rev - e.direction as f64 * rad / std::f64::consts::TAU).abs() < 1e-12);
            }
            (12.., DiagAction::ConfSet { key, value }) => {
                let b = &params.bounds[d.servo.index()];
                let (a, z) = (e.direction as f64 * (b.lower_rad - b.margin_rad) / std::f64::consts::TAU, e.direction as f64 * (b.upper_rad + b.margin_rad) / std::f64::consts::TAU);
                let want = if key == ConfKey::PositionMin { a.min(z) } else { a.max(z) };
                assert_eq!(value, want);
                assert_eq!(key, if k % 2 == 0 { ConfKey::PositionMin } else { ConfKey::PositionMax });
            }
            other => panic!("request {k}: {other:?}"),
        }
    }
    // the same values from the configuration's own numbers (turns), not the code's formula
    let rev = |k: usize| match log[k].action {
        DiagAction::SetOutput { position_rev } | DiagAction::ConfSet { value: position_rev, .. } => position_rev,
    };
    assert!((rev(0) - 0.056).abs() < 1e-9, "servo 11: the resting shoulder, 0.056 turn: {}", rev(0));
    assert!((rev(2) - 0.099).abs() < 1e-4, "servo 13: the knee's stop, 0.099 turn: {}", rev(2));
    assert!((rev(5) - 0.099).abs() < 1e-4, "servo 23 (direction −1): the stop reads +0.099 turn: {}", rev(5));
    assert!((rev(3) + 0.056).abs() < 1e-9, "servo 21: the left shoulder, −0.056 turn: {}", rev(3));
    // servopos limits of servo 13: the knee's URDF bounds [0.622, 2.620] rad = [0.099, 0.417] turn,
    // widened by the configured margin (0.05 rad = 0.008 turn)
    let m = params.bounds[2].margin_rad / std::f64::consts::TAU;
    assert!((rev(12 + 4) - (0.0990 - m)).abs() < 1e-4 && (rev(12 + 5) - (0.4170 + m)).abs() < 1e-4, "{} {}", rev(16), rev(17));
    // the re-zeroed joints read what homing set; the stand reached its height
    let out = p.run(&mut c, 0.5);
    assert!((out.record.estimate.height_m - params.stand.height_m).abs() < 1e-3, "{}", out.record.estimate.height_m);
    for cmd in &out.commands {
        let ServoCommand::Position(t) = cmd else { panic!() };
        assert_eq!(t.max_torque_nm, Some(params.servo.max_torque_nm), "the configured maximum torque in every command");
        assert_eq!(t.watchdog_timeout_s, Some(params.servo.watchdog_timeout_s));
        assert!(t.feedforward_torque_nm.unwrap().abs() > 0.0 || t.position_rad.is_some());
    }
    // a stand-up's knees carry feed-forward torque for the weight
    assert!(out.record.tau_ff_nm.iter().any(|t| t.abs() > 1.0), "{:?}", out.record.tau_ff_nm);
    p.command(Request::Sit);
    assert_eq!(result(&p.cycle(&mut c)), CommandResult::Accepted);
    assert_eq!(c.state(), State::SittingDown);
    let out = p.until(&mut c, State::Idle, 10.0);
    assert!(out.commands.iter().all(|c| *c == ServoCommand::Stop));
    // homed stays: the next stand goes straight to standing up
    p.command(Request::Stand);
    p.cycle(&mut c);
    assert_eq!(c.state(), State::StandingUp);
}

#[test]
fn posture_moves_the_target_within_bounds_and_refuses_beyond() {
    let (mut c, mut p) = standing();
    p.command(Request::Posture(PostureRequest { height_m: Some(0.28), yaw_rad: Some(0.15), ..Default::default() }));
    assert_eq!(result(&p.cycle(&mut c)), CommandResult::Accepted);
    let out = p.run(&mut c, 2.0);
    assert!((out.record.target_height_m - 0.28).abs() < 1e-9 && (out.record.target_rpy_rad[2] - 0.15).abs() < 1e-9, "{:?}", out.record);
    assert!((out.record.estimate.height_m - 0.28).abs() < 0.005, "{}", out.record.estimate.height_m);
    for (bad, what) in [
        (PostureRequest { height_m: Some(0.35), ..Default::default() }, "height_m"),
        (PostureRequest { roll_rad: Some(0.2), ..Default::default() }, "roll_rad"),
        (PostureRequest { pitch_rad: Some(f64::NAN), ..Default::default() }, "pitch_rad"),
        (PostureRequest { yaw_rad: Some(-0.3), ..Default::default() }, "yaw_rad"),
        (PostureRequest { height_m: Some(0.25), roll_rad: Some(f64::INFINITY), ..Default::default() }, "roll_rad"),
    ] {
        p.command(Request::Posture(bad));
        let out = p.cycle(&mut c);
        match result(&out) {
            CommandResult::Refused(r @ Refusal::OutOfBounds { what: w, .. }) => assert_eq!(w, what, "{r}"),
            other => panic!("{bad:?}: {other:?}"),
        }
        // never half-executed: the earlier target stands
        assert!((out.record.target_height_m - 0.28).abs() < 1e-9);
    }
}

/// Every request in every state the plant can hold the controller in: accepted or refused, and where it leads.
#[test]
fn every_transition_and_guard() {
    use State::*;
    let all = [
        Request::Stand,
        Request::Sit,
        Request::Posture(PostureRequest { height_m: Some(0.26), ..Default::default() }),
        Request::Walk { gait: Gait::Trot, velocity: [0.1, 0.0, 0.0] },
        Request::Stop,
        Request::Estop,
        Request::Clear,
        Request::Home,
    ];
    // (state to reach, request) → (accepted, state after)
    let expect = |s: State, r: &Request| -> (bool, State) {
        match (s, r) {
            (_, Request::Estop) => (true, Estop),
            (Standing, Request::Walk { .. }) => (true, Walking),
            (_, Request::Walk { .. }) => (false, s),
            (Idle, Request::Stand) => (true, Homing),
            (Idle, Request::Sit) => (true, Idle),
            (Homing, Request::Stand) => (true, Homing),
            (Idle, Request::Home) | (Homing, Request::Home) => (true, Homing),
            (Homing, Request::Sit) => (true, Idle),
            (StandingUp, Request::Stand) | (Standing, Request::Stand) => (true, s),
            (Standing, Request::Sit) | (StandingUp, Request::Sit) | (SittingDown, Request::Sit) => (true, SittingDown),
            // half-way down, a stand rises again
            (SittingDown, Request::Stand) => (true, StandingUp),
            (Standing, Request::Posture(_)) | (Standing, Request::Stop) => (true, Standing),
            (Fault, Request::Clear) | (Estop, Request::Clear) => (true, Idle),
            _ => (false, s),
        }
    };
    let reach = |s: State| -> (Controller, Plant) {
        let (mut c, mut p) = match s {
            Idle => {
                let c = controller();
                let p = Plant::new(&c);
                (c, p)
            }
            Standing => standing(),
            _ => {
                let mut c = controller();
                let mut p = Plant::new(&c);
                p.command(Request::Stand);
                let target = match s {
                    Homing => Homing,
                    StandingUp => StandingUp,
                    SittingDown | Fault | Estop => Standing,
                    _ => unreachable!(),
                };
                p.until(&mut c, target, 10.0);
                (c, p)
            }
        };
        match s {
            SittingDown => p.command(Request::Sit),
            Estop => p.command(Request::Estop),
            // a transient cause: a servo silent for a few cycles
            Fault => p.silent[0] = true,
            _ => {}
        }
        p.until(&mut c, s, 5.0);
        p.silent[0] = false;
        (c, p)
    };
    for s in [Idle, Homing, StandingUp, Standing, SittingDown, Fault, Estop] {
        for r in &all {
            let (mut c, mut p) = reach(s);
            assert_eq!(c.state(), s);
            p.command(*r);
            let out = p.cycle(&mut c);
            let (ok, after) = expect(s, r);
            match result(&out) {
                CommandResult::Accepted | CommandResult::Clamped { .. } => assert!(ok, "{} in {s}: accepted", r.name()),
                CommandResult::Refused(why) => {
                    assert!(!ok, "{} in {s}: refused: {why}", r.name());
                    let text = why.to_string();
                    assert!(text.contains(r.name()), "the reason names the request: {text}");
                }
            }
            assert_eq!(out.record.state, after, "{} in {s}", r.name());
        }
    }
}

#[test]
fn folded_sit_goes_idle_and_stand_rises() {
    // folded lasts a cycle when homing was a stand's first half: catch it there
    let mut c = controller();
    let mut p = Plant::new(&c);
    p.command(Request::Stand);
    let mut seen = false;
    for _ in 0..2000 {
        let out = p.cycle(&mut c);
        if out.record.state == State::Folded {
            seen = true;
            // what it holds: the re-zeroed resting pose, with feed-forward
            assert!(out.commands.iter().all(|c| matches!(c, ServoCommand::Position(t) if t.position_rad.unwrap().is_finite())));
            break;
        }
    }
    assert!(seen);
    let (mut sat, mut q) = (c.clone(), p.clone());
    assert_eq!(p.cycle(&mut c).record.state, State::StandingUp);
    // `sit` while folded: back to idle, and the pending stand-up is dropped
    q.command(Request::Sit);
    let out = q.cycle(&mut sat);
    assert_eq!((out.record.state, result(&out)), (State::Idle, CommandResult::Accepted));
    assert_eq!(q.run(&mut sat, 1.0).record.state, State::Idle);
}

#[test]
fn home_ends_folded_and_held_and_sit_stops_the_servos() {
    let mut c = controller();
    let mut p = Plant::new(&c);
    p.command(Request::Home);
    p.until(&mut c, State::Folded, 10.0);
    // it stays folded, holding the resting pose (no stand-up follows)
    let out = p.run(&mut c, 1.0);
    assert_eq!(out.record.state, State::Folded);
    assert!(out.commands.iter().all(|c| matches!(c, ServoCommand::Position(_))), "{:?}", out.commands);
    // a second `home` while folded changes nothing; `stand` rises from here
    p.command(Request::Home);
    assert_eq!(result(&p.cycle(&mut c)), CommandResult::Accepted);
    let (mut c2, mut p2) = (c.clone(), p.clone());
    p2.command(Request::Stand);
    assert_eq!(p2.cycle(&mut c2).record.state, State::StandingUp);
    // `sit` while folded: idle, every servo stopped
    p.command(Request::Sit);
    let out = p.run(&mut c, 0.1);
    assert_eq!(out.record.state, State::Idle);
    assert!(out.commands.iter().all(|c| *c == ServoCommand::Stop));
    // homed and idle, `home` homes again (a servo may have been swapped)
    p.command(Request::Home);
    assert_eq!(p.cycle(&mut c).record.state, State::Homing);
    // and a `home` after a `stand` during homing withdraws the stand-up
    let mut c = controller();
    let mut p = Plant::new(&c);
    p.command(Request::Stand);
    p.until(&mut c, State::Homing, 1.0);
    p.command(Request::Home);
    p.until(&mut c, State::Folded, 10.0);
    assert_eq!(p.run(&mut c, 0.5).record.state, State::Folded);
}

#[test]
fn walking_from_standing_its_guards_and_a_stop_that_stands_again() {
    let (mut c, mut p) = standing();
    // not a number: refused, still standing
    for v in [[0.0, f64::NAN, 0.0], [f64::INFINITY, 0.0, 0.0]] {
        p.command(Request::Walk { gait: Gait::Trot, velocity: v });
        let out = p.cycle(&mut c);
        assert!(matches!(result(&out), CommandResult::Refused(Refusal::OutOfBounds { .. })), "{v:?}: {:?}", result(&out));
        assert_eq!(out.record.state, State::Standing);
    }
    p.command(Request::Walk { gait: Gait::Trot, velocity: [0.2, 0.0, 0.0] });
    assert_eq!(p.cycle(&mut c).record.state, State::Walking);
    let out = p.run(&mut c, 1.0);
    // a trot: feet lift off, two at a time, and every command is finite
    assert!(out.record.lift_offs >= 6, "{}", out.record.lift_offs);
    assert!(out.record.q_cmd_rad.iter().all(|q| q.is_finite()));
    // a sit while walking is accepted: the walk stops first; a `stop` after it withdraws the sit (it stands)
    p.command(Request::Sit);
    let out = p.cycle(&mut c);
    assert!(result(&out) == CommandResult::Accepted && out.record.state == State::Walking);
    p.command(Request::Stop);
    assert_eq!(result(&p.cycle(&mut c)), CommandResult::Accepted);
    let out = p.until(&mut c, State::Standing, 3.0);
    assert_eq!(out.record.state, State::Standing, "a stop steps the feet home and stands");
    let lifted = out.record.lift_offs;
    assert_eq!(p.run(&mut c, 0.5).record.lift_offs, lifted, "standing: no more steps");
    // and an e-stop while walking wins
    p.command(Request::Walk { gait: Gait::Crawl, velocity: [0.05, 0.0, 0.0] });
    p.run(&mut c, 0.5);
    p.command(Request::Estop);
    assert_eq!(p.cycle(&mut c).record.state, State::Estop);
}

#[test]
fn item4_a_velocity_beyond_the_gaits_reach_is_clamped_and_reported_never_ignored() {
    let (mut c, mut p) = standing();
    p.command(Request::Walk { gait: Gait::Crawl, velocity: [0.05, 0.0, 0.0] });
    assert_eq!(result(&p.cycle(&mut c)), CommandResult::Accepted);
    p.run(&mut c, 1.0);
    // crawling forward, a full stick back and left: beyond the crawl's reach and
    // teleop.max_velocity; walked at the crawl's limits, and the clamp reported
    p.command(Request::Walk { gait: Gait::Crawl, velocity: [-0.9, 0.6, 2.0] });
    let out = p.cycle(&mut c);
    let CommandResult::Clamped { velocity: v } = result(&out) else { panic!("{:?}", result(&out)) };
    let max = c.params().max_velocity;
    assert!(v[0] < 0.0 && v[1] > 0.0 && v[2] > 0.0, "the direction asked for: {v:?}");
    for k in 0..3 {
        assert!(v[k].abs() <= max[k] + 1e-12, "within teleop.max_velocity: {v:?} {max:?}");
    }
    assert!(v[0].abs() < 0.2, "a crawl's own reach, below the operator's {}: {v:?}", max[0]);
    assert_eq!(out.record.state, State::Walking);
    // the same asked of a trot: the operator's limits, which the trot reaches
    p.command(Request::Walk { gait: Gait::Trot, velocity: [-0.9, 0.0, 0.0] });
    assert_eq!(result(&p.cycle(&mut c)), CommandResult::Clamped { velocity: [-max[0], 0.0, 0.0] });
    // within the limits: plain acceptance
    p.command(Request::Walk { gait: Gait::Trot, velocity: [-0.1, 0.0, 0.0] });
    assert_eq!(result(&p.cycle(&mut c)), CommandResult::Accepted);
}

#[test]
fn item9_a_servo_power_cycled_during_an_estop_is_seen_and_the_next_stand_homes_first() {
    use quad_can::HomeState;
    let (mut c, mut p) = standing();
    p.command(Request::Estop);
    p.run(&mut c, 0.5);
    assert!(c.homed());
    // servo 4 loses power for 1 s and boots again: stopped, its output reference latched from the rotor
    p.silent[4] = true;
    p.run(&mut c, 1.0);
    p.silent[4] = false;
    p.mode[4] = quad_can::Mode::Stopped;
    p.home_state[4] = HomeState::Rotor;
    p.run(&mut c, 0.1);
    assert_eq!(c.state(), State::Estop, "still e-stopped");
    assert!(!c.homed(), "the loss was seen while e-stopped");
    p.command(Request::Clear);
    assert_eq!(p.cycle(&mut c).record.state, State::Idle);
    p.command(Request::Stand);
    assert_eq!(p.cycle(&mut c).record.state, State::Homing, "homing first, not a stand-up on a lost reference");
    p.until(&mut c, State::Standing, 10.0);
    assert!(c.homed());

    // sat down and idle, homed: a servo whose home state says it lost its reference is homed again
    p.command(Request::Sit);
    p.until(&mut c, State::Idle, 10.0);
    p.run(&mut c, 0.2);
    p.home_state[7] = HomeState::Relative;
    p.run(&mut c, 0.05);
    p.command(Request::Stand);
    assert_eq!(p.cycle(&mut c).record.state, State::Homing);

    // a clear does not forget a servo that is still silent: it faults again at once
    let (mut c, mut p) = standing();
    p.command(Request::Estop);
    p.run(&mut c, 0.2);
    p.silent[2] = true;
    p.run(&mut c, 0.5);
    p.command(Request::Clear);
    p.cycle(&mut c);
    // (one cycle: with its misses forgotten it would take `missed_replies` more)
    assert_eq!(c.state(), State::Fault, "the silent servo is seen at once after the clear");
}

#[test]
fn a_low_battery_or_a_hot_servo_stops_the_walk_and_sits_before_the_fault_and_keeps_it_down() {
    let (mut c, mut p) = standing();
    let cells = c.params().safety.battery_cells as f64;
    let (sit_v, fault_v) = (c.params().safety.sit_cell_v * cells, c.params().safety.min_cell_v * cells);
    p.command(Request::Walk { gait: Gait::Trot, velocity: [0.2, 0.0, 0.0] });
    p.run(&mut c, 1.0);
    assert_eq!(c.state(), State::Walking);
    // the battery sags between the sit threshold and the fault's: the walk stops, it sits, no fault
    p.voltage = 0.5 * (sit_v + fault_v);
    // an operator's `stop` during the walk's stop (a deadman let go) does not keep it standing
    p.run(&mut c, 0.6);
    assert_eq!(c.state(), State::Walking, "the filter's delay, then the walk's stop");
    p.command(Request::Stop);
    p.cycle(&mut c);
    let out = p.until(&mut c, State::SittingDown, 6.0);
    assert!(matches!(out.record.protect, Some(quad_control::Protect::Battery { .. })), "{:?}", out.record.protect);
    let out = p.until(&mut c, State::Idle, 10.0);
    assert_eq!(out.record.fault, None, "a sit, not a fault");
    // stand and walk refused until charged above the threshold and its hysteresis
    p.command(Request::Stand);
    let r = result(&p.cycle(&mut c));
    assert!(matches!(r, CommandResult::Refused(Refusal::OutOfBounds { what, .. }) if what.starts_with("battery_v")), "{r:?}");
    p.voltage = sit_v + 0.01;
    p.run(&mut c, 3.0);
    p.command(Request::Stand);
    assert!(matches!(result(&p.cycle(&mut c)), CommandResult::Refused(_)), "inside the hysteresis: still down");
    p.voltage = 22.2;
    p.run(&mut c, 3.0);
    p.command(Request::Stand);
    assert_eq!(result(&p.cycle(&mut c)), CommandResult::Accepted);
    p.until(&mut c, State::Standing, 10.0);
    // a servo running hot while standing: it sits; cooled 5 °C below the threshold, it may stand again
    let hot = c.params().safety.sit_temperature_c;
    p.temperature_c[7] = hot + 1.0;
    let out = p.until(&mut c, State::SittingDown, 1.0);
    assert!(matches!(out.record.protect, Some(quad_control::Protect::Hot { can_id: 32, .. })), "{:?}", out.record.protect);
    p.until(&mut c, State::Idle, 10.0);
    p.temperature_c[7] = hot - 2.0;
    p.command(Request::Walk { gait: Gait::Trot, velocity: [0.1, 0.0, 0.0] });
    p.cycle(&mut c);
    p.command(Request::Stand);
    assert!(matches!(result(&p.cycle(&mut c)), CommandResult::Refused(Refusal::OutOfBounds { what, .. }) if what.starts_with("servo_temperature")));
    p.temperature_c[7] = hot - 6.0;
    p.cycle(&mut c);
    p.command(Request::Stand);
    assert_eq!(result(&p.cycle(&mut c)), CommandResult::Accepted);
}

#[test]
fn standing_a_low_rollover_coefficient_makes_the_weak_edges_feet_step_out_until_it_is_restored() {
    const LEAN_MPS2: f64 = 6.0;
    let (mut c, mut p) = standing();
    let before = p.run(&mut c, 0.2);
    assert!(before.record.margin_k > 0.05 && before.record.lift_offs == 0, "standing level: K {}", before.record.margin_k);
    // the chassis accelerating to +y (the IMU's specific force): the
    // gravito-inertial force leans to −y and the −y edge's K falls below the threshold
    let threshold = c.params().walk.step_threshold_k_m;
    p.imu.accel_mps2 = [0.0, LEAN_MPS2, 9.81];
    let k_low = p.cycle(&mut c).record.margin_k;
    assert!(k_low < threshold, "K {k_low}");
    let mut stepped = [false; 4];
    let mut out = p.cycle(&mut c);
    for _ in 0..600 {
        out = p.cycle(&mut c);
        for (s, c) in stepped.iter_mut().zip(out.record.estimate.contacts) {
            *s |= !c;
        }
    }
    // feet of the weak side stepped out, one at a time, until K was above the threshold again
    assert!((1..=4).contains(&out.record.lift_offs), "{} steps", out.record.lift_offs);
    for l in (0..4).filter(|&l| stepped[l]) {
        assert!(before.record.estimate.feet_m[l][1] < 0.0, "leg {l} of the strong side stepped");
        assert!(out.record.estimate.feet_m[l][1] < before.record.estimate.feet_m[l][1] - 0.025, "leg {l} stepped out");
    }
    assert!(out.record.estimate.contacts.iter().all(|&c| c));
    assert!(out.record.margin_k >= threshold && out.record.margin_k > k_low, "K {k_low} → {}", out.record.margin_k);
    // level again: no more steps, still standing
    p.imu.accel_mps2 = [0.0, 0.0, 9.81];
    let steps = out.record.lift_offs;
    let after = p.run(&mut c, 1.0);
    assert_eq!((after.record.state, after.record.lift_offs), (State::Standing, steps));
}

#[test]
fn an_estop_latches_until_clear_and_damps() {
    let (mut c, mut p) = standing();
    p.command(Request::Estop);
    let out = p.cycle(&mut c);
    assert_eq!(out.record.state, State::Estop);
    assert!(out.commands.iter().all(|c| matches!(c, ServoCommand::Damp { .. })), "{:?}", out.commands);
    for r in [Request::Stand, Request::Sit, Request::Stop] {
        p.command(r);
        let out = p.run(&mut c, 0.5);
        assert_eq!(out.record.state, State::Estop, "{} does not unlatch it", r.name());
    }
    p.command(Request::Clear);
    let out = p.cycle(&mut c);
    assert_eq!(out.record.state, State::Idle);
    assert!(out.commands.iter().all(|c| *c == ServoCommand::Stop));
}

fn fault_of(mut setup: impl FnMut(&mut Plant), seconds: f64) -> (FaultCause, Controller, Plant) {
    let (mut c, mut p) = standing();
    setup(&mut p);
    let out = p.until(&mut c, State::Fault, seconds);
    (out.record.fault.expect("a cause"), c, p)
}

#[test]
fn each_fault_rule_faults_with_its_cause() {
    let (cause, ..) = fault_of(|p| p.silent[4] = true, 0.1);
    assert!(matches!(cause, FaultCause::ServoLost { can_id: 22, misses: 3, .. }), "{cause}");
    let (cause, ..) = fault_of(|p| p.silent[6..9].iter_mut().for_each(|s| *s = true), 0.1);
    assert!(matches!(cause, FaultCause::BusFailed { bus: 3, .. }), "{cause}");
    let (cause, mut c, mut p) = fault_of(
        |p| {
            p.mode[1] = Mode::Fault;
            p.fault[1] = 33;
        },
        0.1,
    );
    assert!(matches!(cause, FaultCause::ServoFault { can_id: 12, code: 33, .. }), "{cause}");
    // the faulted servo gets a stop (it leaves fault mode only so), the others hold, then damp
    let out = p.cycle(&mut c);
    assert_eq!(out.commands[1], ServoCommand::Stop);
    assert!(matches!(out.commands[0], ServoCommand::Position(_)), "controlled stop first: {:?}", out.commands[0]);
    let out = p.run(&mut c, 0.5);
    assert!(matches!(out.commands[0], ServoCommand::Damp { .. }) && out.record.step == Step::Damping);
    let (cause, ..) = fault_of(|p| p.fault[2] = 40, 0.1);
    assert!(matches!(cause, FaultCause::ServoFault { code: 40, .. }), "{cause}");
    let (cause, c, _) = fault_of(|p| p.mode[7] = Mode::Stopped, 0.1);
    assert!(matches!(cause, FaultCause::ServoReset { can_id: 32, .. }), "{cause}");
    assert!(!c.homed(), "a servo that reset lost its reference");
    let (cause, ..) = fault_of(|p| p.mode[7] = Mode::Timeout, 0.1);
    assert!(matches!(cause, FaultCause::ServoReset { mode: 11, .. }), "{cause}");
    let (cause, ..) = fault_of(|p| p.imu.attitude_wxyz = [0.9, 0.436, 0.0, 0.0], 0.1);
    assert!(matches!(cause, FaultCause::Tilt { .. }), "{cause}");
    let (cause, ..) = fault_of(|p| p.imu.rate_rad_s[1] = f64::NAN, 0.1);
    assert!(matches!(cause, FaultCause::NonFinite { .. }), "{cause}");
    let (mut c, mut p) = standing();
    p.stuck[5] = true;
    p.command(Request::Posture(PostureRequest { height_m: Some(0.30), ..Default::default() }));
    let cause = p.until(&mut c, State::Fault, 3.0).record.fault.unwrap();
    assert!(matches!(cause, FaultCause::Tracking { can_id: 23, .. }), "{cause}");
    let (cause, ..) = fault_of(|p| p.offset[5] += 3.0, 0.1);
    assert!(matches!(cause, FaultCause::JointOutOfBounds { can_id: 23, .. }), "{cause}");
}

#[test]
fn one_or_two_missed_replies_and_limit_codes_are_not_faults() {
    let (mut c, mut p) = standing();
    for k in 0..50 {
        p.silent[k % SERVOS] = k % 5 < 2;
        p.fault[3] = 102;
        let out = p.cycle(&mut c);
        p.silent = [false; SERVOS];
        assert_eq!(out.record.state, State::Standing, "cycle {k}");
    }
    let out = p.cycle(&mut c);
    assert!(out.record.limit_code_cycles > 0 && out.record.limit_code[3] == 102);
}

#[test]
fn battery_sag_is_filtered_and_a_low_battery_faults() {
    let (mut c, mut p) = standing();
    // a 50 ms sag under load: filtered out
    p.voltage = 15.0;
    p.run(&mut c, 0.05);
    p.voltage = 22.2;
    let out = p.run(&mut c, 1.0);
    assert_eq!(out.record.state, State::Standing);
    p.voltage = 19.0;
    let out = p.until(&mut c, State::Fault, 3.0);
    assert!(matches!(out.record.fault, Some(FaultCause::Battery { limit, .. }) if (limit - 19.8).abs() < 1e-9), "{:?}", out.record.fault);
}

#[test]
fn homing_faults_when_a_knee_never_reaches_its_stop_or_a_request_fails() {
    let mut c = controller();
    let mut p = Plant::new(&c);
    // the knee stops are somewhere the knees never get to
    p.knee_stop = [-10.0, 10.0, -10.0, 10.0];
    p.command(Request::Stand);
    let out = p.until(&mut c, State::Fault, 12.0);
    assert!(matches!(out.record.fault, Some(FaultCause::HomingTimeout { can_id: 13, .. })), "{:?}", out.record.fault);
    assert!(!c.homed());

    let mut c = controller();
    let mut p = Plant::new(&c);
    p.refuse_diag = true;
    p.command(Request::Stand);
    let out = p.until(&mut c, State::Fault, 3.0);
    assert!(matches!(out.record.fault, Some(FaultCause::Diagnostic { can_id: 11, .. })), "{:?}", out.record.fault);
}

#[test]
fn the_same_inputs_give_bit_identical_outputs() {
    // record a run's inputs, replay them into a fresh controller
    let mut c = controller();
    let mut p = Plant::new(&c);
    let mut log = Vec::new();
    for k in 0..(9.0 / 0.0025) as usize {
        match k {
            40 => p.command(Request::Stand),
            2400 => p.command(Request::Posture(PostureRequest { height_m: Some(0.27), roll_rad: Some(0.05), ..Default::default() })),
            3000 => p.command(Request::Sit),
            _ => {}
        }
        let input = p.input();
        let out = p.cycle(&mut c);
        log.push((input, format!("{out:?}")));
    }
    let mut replay = controller();
    for (k, (input, out)) in log.iter().enumerate() {
        assert_eq!(&format!("{:?}", replay.step(input)), out, "cycle {k}");
    }
}

#[test]
fn a_cycle_allocates_nothing() {
    let mut c = controller();
    let mut p = Plant::new(&c);
    p.command(Request::Stand);
    let mut inputs = Vec::with_capacity(6000);
    for k in 0..6000 {
        // then a trot, and a crawl
        if k == 4000 {
            p.command(Request::Walk { gait: Gait::Trot, velocity: [0.2, 0.0, 0.2] });
        } else if k == 5000 {
            p.command(Request::Walk { gait: Gait::Crawl, velocity: [0.05, 0.0, 0.0] });
        }
        inputs.push(p.input());
        p.cycle(&mut c);
    }
    assert_eq!(c.state(), State::Walking);
    // replay through homing, the stand-up, standing and walking, counting allocations
    let mut fresh = controller();
    ALLOCS.store(0, Ordering::Relaxed);
    COUNTED.with(|f| f.set(true));
    for input in &inputs {
        std::hint::black_box(fresh.step(input));
    }
    COUNTED.with(|f| f.set(false));
    assert_eq!(ALLOCS.load(Ordering::Relaxed), 0);
    assert_eq!(fresh.state(), State::Walking);
}

#[test]
fn a_clock_that_goes_backwards_neither_panics_nor_expires_timers() {
    let mut c = controller();
    let mut p = Plant::new(&c);
    p.t = 10_000_000_000;
    p.command(Request::Stand);
    p.run(&mut c, 0.05);
    assert_eq!(c.state(), State::Homing);
    // a cycle stamped a second earlier: still stopping all servos first, no jump ahead
    p.t -= 1_000_000_000;
    let out = p.cycle(&mut c);
    assert_eq!((out.record.state, out.record.step), (State::Homing, Step::StopAll), "{:?}", out.record.step);
    assert!(out.commands.iter().all(|c| *c == ServoCommand::Stop));
    // mid stand-up: the rise does not finish in one cycle
    let out = p.until(&mut c, State::StandingUp, 10.0);
    let h = out.record.target_height_m;
    p.t = p.t.saturating_sub(5_000_000_000);
    let out = p.cycle(&mut c);
    assert_eq!(out.record.state, State::StandingUp);
    assert!((out.record.target_height_m - h).abs() < 0.01, "{h} → {}", out.record.target_height_m);
}

#[test]
fn a_fault_while_idle_leaves_the_stopped_servos_stopped() {
    let (mut c, mut p) = standing();
    p.command(Request::Sit);
    p.until(&mut c, State::Idle, 10.0);
    p.voltage = 12.0;
    let out = p.until(&mut c, State::Fault, 3.0);
    assert!(matches!(out.record.fault, Some(FaultCause::Battery { .. })));
    for _ in 0..200 {
        let out = p.cycle(&mut c);
        // (queried only: left in the mode they are in, stopped)
        assert!(out.commands.iter().all(|c| *c == ServoCommand::Query), "{:?}", out.commands);
    }
    assert!(p.mode.iter().all(|&m| m == quad_can::Mode::Stopped));
    assert!(!c.homed(), "a brown-out may have reset the servos: home again");
}

#[test]
fn after_a_restart_an_estop_leaves_the_servos_in_the_firmware_s_timeout_damping() {
    // a daemon restarted after a crash: every servo in timeout damping, nothing commanded yet
    let mut c = controller();
    let mut p = Plant::new(&c);
    p.mode = [quad_can::Mode::Timeout; 12];
    p.run(&mut c, 0.2);
    p.command(Request::Estop);
    for _ in 0..400 {
        let out = p.cycle(&mut c);
        assert_eq!(out.record.state, State::Estop);
        assert!(out.commands.iter().all(|c| *c == ServoCommand::Query), "never a stop: {:?}", out.commands);
    }
    assert!(p.mode.iter().all(|&m| m == quad_can::Mode::Timeout));
}

#[test]
fn an_unusable_or_missing_imu_faults_and_the_estimate_recovers() {
    let (cause, mut c, mut p) = fault_of(|p| p.imu.attitude_wxyz = [0.0; 4], 0.1);
    assert!(matches!(cause, FaultCause::NonFinite { .. }), "{cause}");
    p.imu.attitude_wxyz = [1.0, 0.0, 0.0, 0.0];
    p.command(Request::Clear);
    let out = p.run(&mut c, 0.2);
    assert_eq!(out.record.state, State::Idle);
    assert!(out.record.estimate.height_m.is_finite() && out.record.estimate.velocity_mps.iter().all(|v| v.is_finite()), "{:?}", out.record.estimate);
    let (cause, ..) = fault_of(|p| p.imu.valid = false, 0.2);
    assert!(matches!(cause, FaultCause::ImuLost { .. }), "{cause}");
}

#[test]
fn a_fault_in_the_cycle_of_a_clear_is_not_lost() {
    let (cause, mut c, mut p) = fault_of(|p| p.silent[3] = true, 0.1);
    assert!(matches!(cause, FaultCause::ServoLost { .. }));
    // still silent when the operator clears: the clear is accepted, the fault comes back at once
    p.command(Request::Clear);
    let out = p.cycle(&mut c);
    assert_eq!(result(&out), CommandResult::Accepted);
    let out = p.run(&mut c, 0.05);
    assert_eq!(out.record.state, State::Fault);
    assert!(matches!(out.record.fault, Some(FaultCause::ServoLost { can_id: 21, .. })), "{:?}", out.record.fault);
}

#[test]
fn a_sit_half_way_up_goes_back_down_and_a_stand_half_way_down_rises_again() {
    let (mut c, mut p) = standing();
    p.command(Request::Sit);
    p.until(&mut c, State::Idle, 10.0);
    // half-way up: back down, to idle
    p.command(Request::Stand);
    p.run(&mut c, 1.5);
    p.command(Request::Sit);
    let out = p.cycle(&mut c);
    assert_eq!((result(&out), out.record.state), (CommandResult::Accepted, State::SittingDown));
    let out = p.until(&mut c, State::Idle, 10.0);
    assert!(out.commands.iter().all(|c| *c == ServoCommand::Stop), "{:?}", out.commands);
    // half-way down: up again, to standing
    p.command(Request::Stand);
    p.until(&mut c, State::Standing, 10.0);
    p.command(Request::Sit);
    p.run(&mut c, 1.0);
    p.command(Request::Stand);
    let out = p.cycle(&mut c);
    assert_eq!((result(&out), out.record.state), (CommandResult::Accepted, State::StandingUp));
    p.until(&mut c, State::Standing, 10.0);
    // a sit while walking stops the walk first, then sits
    p.command(Request::Walk { gait: Gait::Trot, velocity: [0.2, 0.0, 0.0] });
    p.run(&mut c, 2.0);
    p.command(Request::Sit);
    let out = p.cycle(&mut c);
    assert_eq!((result(&out), out.record.state), (CommandResult::Accepted, State::Walking));
    p.until(&mut c, State::SittingDown, 5.0);
    p.until(&mut c, State::Idle, 10.0);
}
