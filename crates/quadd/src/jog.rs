//! `quadd servos jog --servo ID`: bring-up on the stand. One joint moves a
//! little, slowly, at reduced torque, and back; what the servos measure is
//! set against the configuration, so a wrong sign or offset is found before
//! the robot stands:
//!
//! - **zero**: the joint's reading through the configured direction must lie in
//!   the URDF's range (otherwise nothing moves), and is shown next to the
//!   resting pose, with where the configuration then puts the foot, to check
//!   with a ruler;
//! - **direction**: the torque the servo holds the jogged pose with, through the
//!   configured direction, must match the gravity torque the model predicts at
//!   the pose the leg reads (the chassis level on the stand; quad-dyn's inverse
//!   dynamics, Eq. 5–6): a wrong direction puts the model at the mirrored pose.
//!   Where gravity is too small to tell, the foot's predicted motion is printed
//!   and the operator confirms it (a prompt, or `--yes`), or the jog fails.
//!
//! On the stand the leg's servos must have been re-zeroed since power-up (home
//! state 2: homing, then lifted onto the stand powered); before that a reading
//! is right only modulo one rotor turn, and nothing moves.
//!
//! The leg's other two servos are only queried. Every command carries the
//! servo watchdog; any fault, a missing reply, a signal or an error ends the
//! jog with a stop to the servo.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use nalgebra::Vector3;
use quad_can::protocol::{HomeState, decode_home_state, encode_home_state_query};
use quad_can::{CanFdFrame, CommandLimits, JointUnits, Mode, PositionTarget, QueryResolutions, ServoAddress, ServoBus, ServoCommand, ServoSpec, ServoState, Transport};
use quad_config::{JOINTS_PER_LEG, RobotConfig};
use quad_control::ControlParams;
use quad_dyn::InverseDynamics;
use serde_json::{Value, json};

/// The jog's own bounds: small, slow, gentle.
pub const MAX_JOG_RAD: f64 = 0.3;
const JOG_VELOCITY_RAD_S: f64 = 0.5;
const JOG_ACCEL_RAD_S2: f64 = 2.0;
/// The jog's target stays this far inside the URDF's range.
const RANGE_GUARD_RAD: f64 = 0.05;
/// Reached: within this of the target.
const REACHED_RAD: f64 = 0.02;
/// Below this predicted gravity torque the held torque says nothing of the direction.
const GRAVITY_TELLS_NM: f64 = 0.4;
/// The held torque agrees with the model's gravity torque within this share of
/// it plus [`FRICTION_NM`] (the masses are documented estimates; gear friction).
const GRAVITY_SHARE: f64 = 0.5;
const FRICTION_NM: f64 = 0.2;
const PERIOD: Duration = Duration::from_millis(10);
/// Replies are due this long after each frame.
const REPLY_NS: u64 = 8_000_000;

static STOP: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    STOP.store(true, Ordering::Relaxed);
}

#[derive(Debug, Clone, Copy)]
pub struct JogOptions {
    pub can_id: u8,
    /// Joint-space distance, rad (its sign is chosen to stay in range).
    pub distance_rad: f64,
    pub max_torque_nm: f64,
    /// How long the jogged pose is held (the held torque is averaged over its second half), s.
    pub hold_s: f64,
    /// Move nothing: the robot lies in its resting pose, as it powers up (on its belly,
    /// legs folded), and the leg's readings must be the resting pose's, up to the
    /// encoder's whole-rotor-turn ambiguity that homing resolves.
    pub at_rest: bool,
    /// The operator confirms, in advance, watching the foot move as printed: a
    /// jog whose direction gravity cannot tell passes (otherwise it asks on a terminal, or fails).
    pub yes: bool,
}

/// How far from a whole number of rotor turns (at the output) a reading at rest may be, rad.
const AT_REST_TOLERANCE_RAD: f64 = 0.03;

/// What one servo of the leg reported this cycle.
fn read(bus: &ServoBus<Box<dyn Transport + '_>>, k: usize) -> Option<ServoState> {
    let h = bus.health()[k];
    if h.fresh { h.last.map(|(s, _)| s) } else { None }
}

/// One 10 ms cycle: the jogged servo's command, a query to the others, their replies.
fn exchange(bus: &mut ServoBus<Box<dyn Transport + '_>>, k: usize, cmd: ServoCommand, next: &mut Instant) -> Result<[Option<ServoState>; JOINTS_PER_LEG], String> {
    let mut cmds = [ServoCommand::Query; JOINTS_PER_LEG];
    cmds[k] = cmd;
    let deadline = bus.transport.now() + REPLY_NS;
    bus.cycle(&cmds, deadline).map_err(|e| e.to_string())?;
    *next += PERIOD;
    if let Some(d) = next.checked_duration_since(Instant::now()) {
        std::thread::sleep(d);
    } else {
        *next = Instant::now();
    }
    Ok(std::array::from_fn(|i| read(bus, i)))
}

/// A fault on the jogged servo ends the jog (limit codes ≥ 96 are reports, not faults).
fn faulted(s: &ServoState) -> Option<String> {
    (s.mode == Mode::Fault || (s.fault != 0 && s.fault < 96)).then(|| format!("mode {:?}, fault code {}", s.mode, s.fault))
}

/// The options, and the servo in the map, before any device is opened.
pub fn check(cfg: &RobotConfig, opts: &JogOptions) -> Result<(), String> {
    if !(opts.distance_rad.is_finite() && opts.distance_rad > 0.0 && opts.distance_rad <= MAX_JOG_RAD) {
        return Err(format!("--rad {}: must be in (0, {MAX_JOG_RAD}] rad", opts.distance_rad));
    }
    if !(opts.max_torque_nm.is_finite() && opts.max_torque_nm > 0.0 && opts.max_torque_nm <= cfg.servo.max_torque_nm) {
        return Err(format!("--max-torque {}: must be in (0, {}] N·m (the configuration's servo.max_torque_nm)", opts.max_torque_nm, cfg.servo.max_torque_nm));
    }
    if !(opts.hold_s.is_finite() && (0.2..=10.0).contains(&opts.hold_s)) {
        return Err(format!("--hold {}: must be in [0.2, 10] s", opts.hold_s));
    }
    let map = cfg.servo_map();
    match map.entries().iter().filter(|e| e.can_id == opts.can_id).count() {
        0 => {
            let ids: Vec<String> = map.entries().iter().map(|e| e.can_id.to_string()).collect();
            Err(format!("--servo {}: not in the servo map of {} (its servos: {})", opts.can_id, cfg.file.display(), ids.join(", ")))
        }
        1 => Ok(()),
        _ => Err(format!("--servo {}: the servo map of {} has this id on more than one bus; give each servo its own id", opts.can_id, cfg.file.display())),
    }
}

pub fn jog(t: Box<dyn Transport + '_>, cfg: &RobotConfig, opts: JogOptions, as_json: bool) -> Result<(String, bool), String> {
    check(cfg, &opts)?;
    let urdf = cfg.read_urdf().map_err(|e| e.to_string())?;
    let (params, model) = ControlParams::new(cfg, &urdf).map_err(|e| e.to_string())?;
    let map = params.map;
    let entry = *map.entries().iter().find(|e| e.can_id == opts.can_id).ok_or("checked above")?;
    let (l, k) = (entry.leg.index(), entry.joint.index());
    let leg_entries: [_; JOINTS_PER_LEG] = std::array::from_fn(|j| *map.entries().iter().find(|e| e.leg == entry.leg && e.joint.index() == j).expect("the map has every joint"));
    let specs: Vec<ServoSpec> = leg_entries.iter().map(|e| ServoSpec { address: ServoAddress { bus: e.bus, id: e.can_id }, units: JointUnits::new(e.direction) }).collect();
    let limits = CommandLimits { max_torque_nm: opts.max_torque_nm, max_velocity_rad_s: JOG_VELOCITY_RAD_S, max_watchdog_timeout_s: cfg.servo.watchdog_timeout_s };
    let mut bus = ServoBus::new(t, specs, limits, QueryResolutions::default()).map_err(|e| e.to_string())?;
    let joint_name = &cfg.legs[l].joints[k];
    let what = format!("servo {} (bus {}, leg {} {}, `{joint_name}`)", entry.can_id, entry.bus, entry.leg.number(), entry.joint.name());
    // SAFETY: the handler only stores to an atomic.
    unsafe {
        libc::signal(libc::SIGINT, on_signal as *const () as libc::sighandler_t);
        libc::signal(libc::SIGTERM, on_signal as *const () as libc::sighandler_t);
    }

    let mut next = Instant::now();
    let result = run(&mut bus, &params, &model, cfg, &opts, l, k, &what, &mut next);
    // whatever happened: the servo stops (a few times: a lost frame must not leave it holding)
    let mut stopped = false;
    for _ in 0..5 {
        if let Ok(s) = exchange(&mut bus, k, ServoCommand::Stop, &mut next) {
            stopped = stopped || s[k].is_some_and(|s| s.mode == Mode::Stopped);
        }
    }
    let stop_note = if stopped { "the servo reports stopped" } else { "the servo did NOT report stopped after 5 stop frames: check it" };
    let mut report = result.map_err(|e| format!("{e} ({stop_note})"))?;
    let text = report.as_object_mut().and_then(|o| o.remove("text")).and_then(|t| t.as_str().map(String::from)).unwrap_or_default();
    report["stopped"] = json!(stopped);
    let ok = report["ok"].as_bool().unwrap_or(false) && stopped;
    report["ok"] = json!(ok);
    if as_json {
        return Ok((serde_json::to_string_pretty(&report).map_err(|e| e.to_string())?, ok));
    }
    Ok((text + if stopped { "" } else { "\nthe servo did not report stopped after the jog: check it" }, ok))
}

#[allow(clippy::too_many_arguments)]
fn run(
    bus: &mut ServoBus<Box<dyn Transport + '_>>,
    params: &ControlParams,
    model: &quad_kin::RobotModel,
    cfg: &RobotConfig,
    opts: &JogOptions,
    l: usize,
    k: usize,
    what: &str,
    next: &mut Instant,
) -> Result<Value, String> {
    let b = params.bounds[l * JOINTS_PER_LEG + k];
    // 1. read the leg (0.2 s of queries: every servo must answer)
    let mut q0 = [f64::NAN; JOINTS_PER_LEG];
    for _ in 0..20 {
        let s = exchange(bus, k, ServoCommand::Query, next)?;
        for j in 0..JOINTS_PER_LEG {
            if let Some(s) = s[j] {
                q0[j] = s.position_rad;
            }
        }
        if let Some(f) = s[k].as_ref().and_then(faulted) {
            return Err(format!("{what} is faulted ({f}); nothing was moved (clear it: `d stop`, or power-cycle)"));
        }
    }
    // how each servo of the leg knows its output: before a re-zero, only modulo a rotor turn
    let homes = home_states(bus, next)?;
    let names = ["shoulder", "upper", "lower"];
    if let Some(j) = (0..JOINTS_PER_LEG).find(|&j| !q0[j].is_finite()) {
        return Err(format!("{what}: the leg's {} servo (id {}) gave no position in 0.2 s; nothing was moved", names[j], bus.servos()[j].address.id));
    }
    let reading = q0[k];
    if !opts.at_rest
        && let Some(j) = (0..JOINTS_PER_LEG).find(|&j| homes[j] != HomeState::Output)
    {
        return Err(format!(
            "{what}: the leg's {} servo (id {}) has not been re-zeroed since it powered up (home state {:?}): its reading is right only modulo one rotor turn, so its zero and range cannot be checked, nor the jog kept in range. Home the robot first (lying at rest: `quadd ctl home`), keep it powered, lift it onto the stand, then jog. Nothing was moved.",
            names[j],
            bus.servos()[j].address.id,
            homes[j]
        ));
    }
    // (at rest the range is checked modulo rotor turns, below)
    if !opts.at_rest && (reading < b.lower_rad - b.margin_rad || reading > b.upper_rad + b.margin_rad) {
        return Err(format!(
            "{what} reads {reading:.3} rad through the configured direction, outside the URDF's range [{:.3}, {:.3}] rad: the configuration's `direction` for it, or the servo's output offset, is wrong (or the joint is past a stop). Nothing was moved.",
            b.lower_rad, b.upper_rad
        ));
    }
    let rest = params.home[l][k];
    // at rest, each joint's reading is the resting pose's up to whole rotor turns (moteus knows
    // its output only modulo one rotor turn at power-up; homing picks the turn)
    let rotor_turn_rad = cfg.servo.conf_set.iter().find(|c| c.key == "motor_position.rotor_to_output_ratio").map_or(1.0, |c| c.value) * std::f64::consts::TAU;
    let at_rest: Vec<Value> = (0..JOINTS_PER_LEG)
        .map(|j| {
            let d = q0[j] - params.home[l][j];
            let turns = (d / rotor_turn_rad).round();
            let off = d - turns * rotor_turn_rad;
            json!({ "joint": names[j], "reading_rad": q0[j], "rest_rad": params.home[l][j], "rotor_turns": turns, "off_rad": off, "ok": off.abs() <= AT_REST_TOLERANCE_RAD })
        })
        .collect();
    if opts.at_rest {
        let ok = at_rest.iter().all(|v| v["ok"] == true);
        let mut text = format!("{what}: the leg at rest (nothing moved), against the resting pose up to whole rotor turns ({rotor_turn_rad:.3} rad at the output):");
        for (j, v) in at_rest.iter().enumerate() {
            let f = |k: &str| v[k].as_f64().unwrap_or(f64::NAN);
            text.push_str(&format!(
                "\n  {:8} reads {:+.3} rad, rest {:+.3} rad: {:+} rotor turn(s) {:+.3} rad  {}",
                names[j],
                f("reading_rad"),
                f("rest_rad"),
                f("rotor_turns"),
                f("off_rad"),
                if v["ok"] == true { "ok" } else { "WRONG: the configured direction or the servo's output offset (`motor_position.output.offset`)" }
            ));
        }
        text.push_str("\n  (a flipped `direction` shows here only for a joint whose resting angle is not near a whole number of rotor turns: not for the upper legs, which rest at 0; the stand jog checks those)");
        return Ok(
            json!({ "servo": bus.servos()[k].address.id, "leg": l + 1, "at_rest": at_rest, "home_states": homes.map(|h| format!("{h:?}")), "rotor_turn_rad": rotor_turn_rad, "tolerance_rad": AT_REST_TOLERANCE_RAD, "ok": ok, "text": text }),
        );
    }
    let leg = &model.legs[l];
    let foot = |q: &[f64; 3]| leg.shoulder + leg.fk(&Vector3::from(*q));
    let foot0 = foot(&q0);

    // 2. the jog's target: +distance if it stays inside the range, else −distance
    let sign = if reading + opts.distance_rad <= b.upper_rad - RANGE_GUARD_RAD {
        1.0
    } else if reading - opts.distance_rad >= b.lower_rad + RANGE_GUARD_RAD {
        -1.0
    } else {
        return Err(format!("{what}: at {reading:.3} rad a jog of {} rad either way leaves the range [{:.3}, {:.3}] rad; nothing was moved", opts.distance_rad, b.lower_rad, b.upper_rad));
    };
    // a servo in position-timeout mode takes no command until a stop
    if read(bus, k).is_some_and(|s| s.mode == Mode::Timeout) {
        for _ in 0..3 {
            exchange(bus, k, ServoCommand::Stop, next)?;
        }
    }
    let target = reading + sign * opts.distance_rad;
    let mut q_target = q0;
    q_target[k] = target;
    let foot_move = foot(&q_target) - foot0;
    let command = |p: f64| {
        ServoCommand::Position(PositionTarget {
            position_rad: Some(p),
            velocity_rad_s: Some(0.0),
            feedforward_torque_nm: Some(0.0),
            kp_scale: Some(cfg.servo.kp_scale),
            kd_scale: Some(cfg.servo.kd_scale),
            max_torque_nm: Some(opts.max_torque_nm),
            watchdog_timeout_s: Some(cfg.servo.watchdog_timeout_s),
            velocity_limit_rad_s: Some(JOG_VELOCITY_RAD_S),
            accel_limit_rad_s2: Some(JOG_ACCEL_RAD_S2),
        })
    };
    // 3. there and back: each leg of the move until reached and held, or out of time
    let travel_s = opts.distance_rad / JOG_VELOCITY_RAD_S + JOG_VELOCITY_RAD_S / JOG_ACCEL_RAD_S2 + 1.0;
    let mut phases = Vec::new();
    let mut held_torque = Vec::new();
    let mut held_q = q0;
    let mut limit_codes = 0u32;
    for (phase, goal) in [("out", target), ("back", reading)] {
        let start = Instant::now();
        let mut reached_at: Option<Instant> = None;
        let (mut peak_torque, mut last) = (0.0f64, f64::NAN);
        loop {
            if STOP.load(Ordering::Relaxed) {
                return Err(format!("{what}: interrupted; the servo was stopped"));
            }
            if start.elapsed().as_secs_f64() > travel_s + opts.hold_s {
                break;
            }
            let s = exchange(bus, k, command(goal), next)?;
            let Some(me) = s[k] else {
                if bus.health()[k].lost() {
                    return Err(format!("{what} stopped answering mid-jog; a stop was sent"));
                }
                continue;
            };
            if let Some(f) = faulted(&me) {
                return Err(format!("{what} faulted mid-jog ({f}); a stop was sent"));
            }
            limit_codes += u32::from(me.fault >= 96);
            last = me.position_rad;
            peak_torque = peak_torque.max(me.torque_nm.abs());
            if (me.position_rad - goal).abs() <= REACHED_RAD {
                reached_at.get_or_insert_with(Instant::now);
            }
            let held = reached_at.map_or(0.0, |t| t.elapsed().as_secs_f64());
            if phase == "out" && held >= 0.5 * opts.hold_s && me.torque_nm.is_finite() {
                held_torque.push(me.torque_nm);
                for j in 0..JOINTS_PER_LEG {
                    if let Some(s) = s[j] {
                        held_q[j] = s.position_rad;
                    }
                }
            }
            if held >= opts.hold_s {
                break;
            }
        }
        phases.push(json!({ "phase": phase, "goal_rad": goal, "reached": reached_at.is_some(), "end_rad": last, "peak_torque_nm": peak_torque, "seconds": start.elapsed().as_secs_f64() }));
    }
    let reached = phases.iter().all(|p| p["reached"] == true);
    let moved = phases[0]["end_rad"].as_f64().unwrap_or(f64::NAN) - reading;
    let units = JointUnits::new(params.map.entries()[l * JOINTS_PER_LEG + k].direction);

    // 4. the held torque against gravity's (chassis level on the stand; Eq. 5–6 with q̇ = q̈ = 0)
    let mut gravity = [0.0; JOINTS_PER_LEG];
    let chain = &leg.chain;
    let mut id = InverseDynamics::new(chain);
    id.torques(chain, &held_q, &[0.0; 3], &[0.0; 3], &Vector3::new(0.0, 0.0, -cfg.control.gravity_mps2), None, &mut gravity).map_err(|e| e.to_string())?;
    let g = gravity[k];
    let held = if held_torque.is_empty() { f64::NAN } else { held_torque.iter().sum::<f64>() / held_torque.len() as f64 };
    let verdict = direction_verdict(held, g);
    // where gravity cannot tell, the operator's eye must: confirmed in advance (--yes), or asked
    let confirmed = verdict == "agrees" || (verdict != "disagrees" && reached && (opts.yes || ask_operator(&foot_move, sign)));
    let ok = reached && verdict != "disagrees" && confirmed;
    let cm = |v: f64| v * 100.0;
    let mut text = format!(
        "{what}\n  zero: reads {reading:.3} rad ({:.1}°) through direction {:+}, in the URDF's range [{:.3}, {:.3}]; the resting pose has it at {rest:.3} rad (Δ {:+.3} rad)\n  the configuration puts the leg's foot at ({:.3}, {:.3}, {:.3}) m from the chassis' origin (x forward, y left, z up): check it with a ruler\n  jog: {:+.3} rad at ≤ {} N·m, {JOG_VELOCITY_RAD_S} rad/s: moved {moved:+.3} rad (servo output {:+.4} rev), {}; back to {:.3} rad, {}\n  watch: + for this joint moves the foot ({:+.1}, {:+.1}, {:+.1}) cm (forward, left, up); this jog moved it that way{}\n  direction: held with {held:+.2} N·m where gravity needs {g:+.2} N·m: {}",
        reading.to_degrees(),
        units.direction,
        b.lower_rad,
        b.upper_rad,
        reading - rest,
        foot0.x,
        foot0.y,
        foot0.z,
        sign * opts.distance_rad,
        opts.max_torque_nm,
        units.rad_to_turns(moved),
        if phases[0]["reached"] == true { "reached" } else { "NOT reached (blocked, or too little torque)" },
        phases[1]["end_rad"].as_f64().unwrap_or(f64::NAN),
        if phases[1]["reached"] == true { "reached" } else { "NOT reached" },
        cm(sign * foot_move.x),
        cm(sign * foot_move.y),
        cm(sign * foot_move.z),
        if sign < 0.0 { " reversed (− stayed in range)" } else { "" },
        match verdict {
            "agrees" => "the configured direction agrees",
            "disagrees" =>
                "DISAGREES: the pose the configuration reads needs other torque than the servo holds with — a wrong `direction` (flip it for this servo) or zero; or the URDF's masses far off",
            "unclear" => "too small here to tell: check the foot's motion by eye",
            _ => "no torque measured",
        }
    );
    if verdict != "agrees" && verdict != "disagrees" {
        text.push_str(if confirmed {
            "\n  the foot's motion: confirmed by the operator"
        } else {
            "\n  the foot's motion: NOT confirmed (answer the prompt on a terminal, or pass --yes having watched it): this jog fails"
        });
    }
    if limit_codes > 0 {
        text.push_str(&format!("\n  note: the servo reported a limit code in {limit_codes} cycle(s) (limiting to the jog's torque or a servo-side bound)"));
    }
    Ok(json!({
        "servo": bus.servos()[k].address.id,
        "bus": bus.servos()[k].address.bus,
        "leg": l + 1,
        "joint": names[k],
        "direction": units.direction,
        "reading_rad": reading,
        "range_rad": [b.lower_rad, b.upper_rad],
        "rest_pose_rad": rest,
        "foot_chassis_m": [foot0.x, foot0.y, foot0.z],
        "jog_rad": sign * opts.distance_rad,
        "moved_rad": moved,
        "moved_servo_rev": units.rad_to_turns(moved),
        "foot_moves_per_plus_m": [foot_move.x * sign, foot_move.y * sign, foot_move.z * sign],
        "phases": phases,
        "held_torque_nm": held,
        "gravity_torque_nm": g,
        "direction_check": verdict,
        "motion_confirmed": confirmed,
        "limit_code_cycles": limit_codes,
        "ok": ok,
        "text": text,
    }))
}

/// Each of the leg's servos' home state (register 0x00c), asked directly.
fn home_states(bus: &mut ServoBus<Box<dyn Transport + '_>>, next: &mut Instant) -> Result<[HomeState; JOINTS_PER_LEG], String> {
    let addrs: Vec<ServoAddress> = bus.servos().iter().map(|s| s.address).collect();
    let mut out = [None; JOINTS_PER_LEG];
    for _ in 0..5 {
        for (j, a) in addrs.iter().enumerate() {
            if out[j].is_some() {
                continue;
            }
            let mut f = CanFdFrame::new();
            encode_home_state_query(*a, &mut f);
            bus.transport.send(&f).map_err(|e| e.to_string())?;
            let deadline = bus.transport.now() + REPLY_NS;
            while let Some(r) = bus.transport.receive(deadline).map_err(|e| e.to_string())? {
                if let Some(h) = decode_home_state(&r, a.id) {
                    out[j] = Some(h);
                    break;
                }
            }
        }
        if out.iter().all(Option::is_some) {
            break;
        }
        *next = Instant::now();
    }
    let mut homes = [HomeState::Relative; JOINTS_PER_LEG];
    for j in 0..JOINTS_PER_LEG {
        homes[j] = out[j].ok_or_else(|| format!("servo {} (bus {}) did not answer a query of its home state (register 0x00c); nothing was moved", addrs[j].id, addrs[j].bus))?;
    }
    Ok(homes)
}

/// On a terminal: did the foot move as printed? (Not a terminal: no.)
fn ask_operator(foot_move: &Vector3<f64>, sign: f64) -> bool {
    use std::io::{BufRead, IsTerminal, Write};
    if !std::io::stdin().is_terminal() {
        return false;
    }
    let m = foot_move * 100.0;
    eprint!("Did the foot move about ({:+.1}, {:+.1}, {:+.1}) cm (forward, left, up){}, and back? [y/N] ", m.x, m.y, m.z, if sign < 0.0 { ", a − jog" } else { "" });
    let _ = std::io::stderr().flush();
    let mut line = String::new();
    std::io::stdin().lock().read_line(&mut line).is_ok() && matches!(line.trim(), "y" | "Y" | "yes")
}

/// The direction check's verdict from the torque that held the jogged pose and
/// the gravity torque the model gives at the pose the configuration reads, N·m.
fn direction_verdict(held_nm: f64, gravity_nm: f64) -> &'static str {
    if !held_nm.is_finite() {
        "unknown"
    } else if gravity_nm.abs() < GRAVITY_TELLS_NM {
        "unclear"
    } else if (held_nm - gravity_nm).abs() <= GRAVITY_SHARE * gravity_nm.abs() + FRICTION_NM {
        "agrees"
    } else {
        // the wrong sign, or far from what the pose the configuration reads needs:
        // a flipped direction puts the model at the mirrored pose
        "disagrees"
    }
}

#[cfg(test)]
mod tests {
    use super::direction_verdict;

    /// A held torque near gravity's agrees; of the other sign (a flipped direction
    /// evaluates the mirrored pose) or far off it disagrees; gravity too small to
    /// tell is unclear; no hold measured is unknown.
    #[test]
    fn the_direction_verdict() {
        assert_eq!(direction_verdict(1.6, 1.65), "agrees");
        assert_eq!(direction_verdict(1.0, 1.65), "agrees"); // within half of it + 0.2 N·m friction
        assert_eq!(direction_verdict(-1.6, 1.65), "disagrees");
        assert_eq!(direction_verdict(0.1, 1.65), "disagrees");
        assert_eq!(direction_verdict(3.5, 1.65), "disagrees");
        assert_eq!(direction_verdict(0.1, 0.3), "unclear");
        assert_eq!(direction_verdict(f64::NAN, 1.65), "unknown");
    }
}
