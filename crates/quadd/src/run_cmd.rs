//! `quadd run`: the controller against the simulated robot, in lockstep
//! (deterministic, as fast as the machine goes) or paced to the wall clock,
//! playing a scenario and scoring it with the simulator's truth (which the
//! controller never sees: it gets only servo replies, the IMU and the
//! scenario's operator commands).

use std::f64::consts::TAU;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use nalgebra::Vector3;
use quad_can::sim::{BusFault, Fault, SimConfig};
use quad_can::{CommandLimits, ServoAddress, ServoCommand};
use quad_config::{LEGS, SERVOS};
use quad_control::{ControlParams, Controller, CycleInput, CycleRecord, DiagAck, ImuInput, OperatorCommand, ServoInput, State};
use quad_kin::RobotModel;
use quad_sim::servo::{ActuatorParams, codes};
use quad_sim::sim::{Lockstep, Sim, mounts};
use quad_sim::world::{RobotState, WorldSetup};
use serde_json::{Value, json};

use crate::narrate::{DIAG_TIMEOUT_NS, Narrator, say};
use crate::scenario::{Action, Scenario, ServoFaultKind};

/// Options of `quadd run`.
pub struct RunOptions {
    pub config: Option<PathBuf>,
    pub scenario: Option<PathBuf>,
    pub lockstep: bool,
    pub summary_json: Option<PathBuf>,
    pub quiet: bool,
    /// Record every cycle here (MCAP); the loop waits for the logger.
    pub log: Option<PathBuf>,
    pub log_options: quad_telemetry::log::LogOptions,
    /// A gamepad recording to play in (a live device has no place on the simulated clock).
    pub gamepad: Option<crate::gamepad::PadChoice>,
}

/// The simulated IMU's noise: white noise on rates, specific force and attitude.
pub(crate) const IMU_NOISE: quad_sim::imu::ImuNoise =
    quad_sim::imu::ImuNoise { rate_std: 0.002, accel_std: 0.02, attitude_std: 0.001, rate_bias: Vector3::new(0.0, 0.0, 0.0), accel_bias: Vector3::new(0.0, 0.0, 0.0) };

/// The supply a brown-out leaves a servo, V (below 6 × 3.3 V, above moteus' own cut-off).
pub(crate) const BROWNOUT_V: f64 = 12.0;
/// The simulator's gravity, m/s² (quad-sim's world).
pub(crate) const SIM_GRAVITY_MPS2: f64 = 9.81;
/// Tilt beyond which the robot has fallen, rad (60°).
pub(crate) const FALLEN_TILT_RAD: f64 = std::f64::consts::FRAC_PI_3;

/// The simulator's truth of the chassis: `[x, y, z, roll, pitch, yaw]`, z being
/// the chassis origin's height above the ground (which may be a slope).
pub(crate) fn truth_pose(s: &RobotState, ground: &Ground) -> [f64; 6] {
    let (r, p, y) = s.chassis_attitude.euler_angles();
    let c = s.chassis_position;
    [c.x, c.y, ground.height(&c), r, p, y]
}

/// The ground plane: through the world origin, tilted about y (the simulator's slope).
#[derive(Clone, Copy)]
pub(crate) struct Ground {
    normal: Vector3<f64>,
}

impl Ground {
    pub(crate) fn tilted(rad: f64) -> Self {
        Ground { normal: Vector3::new(rad.sin(), 0.0, rad.cos()) }
    }
    pub(crate) fn height(&self, p: &Vector3<f64>) -> f64 {
        self.normal.dot(p)
    }
}

/// The chassis' tilt from the ground's normal, rad.
pub(crate) fn tilt(s: &RobotState, ground: &Ground) -> f64 {
    let z = s.chassis_attitude * Vector3::z();
    z.dot(&ground.normal).clamp(-1.0, 1.0).acos()
}

/// The lowest knee above the ground (truth), m.
pub(crate) fn knee_height(model: &RobotModel, s: &RobotState, ground: &Ground) -> f64 {
    let mut lowest = f64::INFINITY;
    for l in 0..LEGS {
        let chain = &model.legs[l].chain;
        let t = chain.joints[0].transform(s.q[l][0]).compose(&chain.joints[1].transform(s.q[l][1])).compose(&chain.joints[2].transform(s.q[l][2]));
        let w = s.chassis_attitude * t.trans + s.chassis_position;
        lowest = lowest.min(ground.height(&w));
    }
    lowest
}

/// Per-segment accumulators (one segment per scenario entry's interval).
pub(crate) struct Segment {
    t0: f64,
    t1: f64,
    entry: Value,
    truth_start: [f64; 6],
    truth_end: [f64; 6],
    yaw_change: f64,
    last_yaw: f64,
    max_tilt: f64,
    min_height: f64,
    min_knee: f64,
    /// Cycles observed, and those in which a leg's link (its foot apart) or the chassis carried a contact (truth).
    cycles: u64,
    link_contact_cycles: u64,
    chassis_contact_cycles: u64,
    max_joint_rate: f64,
    /// Walking: the chassis' horizontal path length (truth), m, and its fastest horizontal speed, m/s.
    path_m: f64,
    peak_speed_mps: f64,
    /// The chassis' fastest fall (truth: its most negative vertical speed), m/s.
    min_vz_mps: f64,
    est_height_err: Option<f64>,
    est_vel_err: Option<f64>,
    state_end: State,
    target_height: f64,
    lift_offs_start: u64,
    lift_offs_end: u64,
    /// Touchdowns sensed early / late and probes that found no ground, at the segment's start and end (from the records).
    touchdowns_start: [u64; 3],
    touchdowns_end: [u64; 3],
    /// The actuators' positive work at the segment's start and end (truth), J; the robot's mass, kg.
    work_start_j: f64,
    work_end_j: f64,
    mass_kg: f64,
    /// The smallest stability margins the controller computed: K (Eq. 7) and the static one, m.
    min_margin_k: f64,
    min_static_margin: f64,
    /// K at the segment's end (the last record's): a stepping response restored it, or not.
    end_margin_k: f64,
    pub(crate) command: Option<String>,
}

impl Segment {
    /// `last`: the record before the segment's start (none before the first).
    pub(crate) fn new(t0: f64, t1: f64, entry: Value, s: &RobotState, ground: &Ground, last: Option<&CycleRecord>) -> Self {
        let lift_offs = last.map_or(0, |r| r.lift_offs);
        let td = last.map_or([0; 3], |r| [r.touchdowns_early, r.touchdowns_late, r.ground_not_found]);
        let p = truth_pose(s, ground);
        Segment {
            t0,
            t1,
            entry,
            truth_start: p,
            truth_end: p,
            yaw_change: 0.0,
            last_yaw: p[5],
            max_tilt: tilt(s, ground),
            min_height: p[2],
            min_knee: f64::INFINITY,
            cycles: 0,
            link_contact_cycles: 0,
            chassis_contact_cycles: 0,
            max_joint_rate: 0.0,
            path_m: 0.0,
            peak_speed_mps: 0.0,
            min_vz_mps: 0.0,
            est_height_err: None,
            est_vel_err: None,
            state_end: State::Idle,
            target_height: f64::NAN,
            lift_offs_start: lift_offs,
            lift_offs_end: lift_offs,
            touchdowns_start: td,
            touchdowns_end: td,
            work_start_j: s.actuator_work_j,
            work_end_j: s.actuator_work_j,
            mass_kg: s.mass_kg,
            min_margin_k: f64::INFINITY,
            min_static_margin: f64::INFINITY,
            end_margin_k: f64::NAN,
            command: None,
        }
    }

    pub(crate) fn observe(&mut self, model: &RobotModel, s: &RobotState, ground: &Ground, rec: &CycleRecord) {
        let p = truth_pose(s, ground);
        let mut d = p[5] - self.last_yaw;
        if d > std::f64::consts::PI {
            d -= TAU;
        } else if d < -std::f64::consts::PI {
            d += TAU;
        }
        self.yaw_change += d;
        self.last_yaw = p[5];
        self.min_vz_mps = self.min_vz_mps.min(s.chassis_linvel.z);
        if rec.state == State::Walking {
            self.path_m += (p[0] - self.truth_end[0]).hypot(p[1] - self.truth_end[1]);
            self.peak_speed_mps = self.peak_speed_mps.max(s.chassis_linvel.x.hypot(s.chassis_linvel.y));
        }
        self.truth_end = p;
        self.max_tilt = self.max_tilt.max(tilt(s, ground));
        self.min_height = self.min_height.min(p[2]);
        self.min_knee = self.min_knee.min(knee_height(model, s, ground));
        self.cycles += 1;
        self.link_contact_cycles += s.link_contact.iter().any(|&c| c) as u64;
        self.chassis_contact_cycles += s.chassis_contact as u64;
        self.max_joint_rate = self.max_joint_rate.max(s.qd.iter().flatten().fold(0.0f64, |m, v| m.max(v.abs())));
        self.state_end = rec.state;
        self.target_height = rec.target_height_m;
        self.lift_offs_end = rec.lift_offs;
        self.touchdowns_end = [rec.touchdowns_early, rec.touchdowns_late, rec.ground_not_found];
        self.work_end_j = s.actuator_work_j;
        // (NaN, no support polygon, is skipped: min ignores it)
        self.min_margin_k = self.min_margin_k.min(rec.margin_k);
        self.min_static_margin = self.min_static_margin.min(rec.static_margin_m);
        self.end_margin_k = rec.margin_k;
        if rec.state == State::Standing {
            // a non-finite estimate is an infinite error, not a missing one
            let eh = if rec.estimate.height_m.is_finite() { (rec.estimate.height_m - p[2]).abs() } else { f64::INFINITY };
            let ev = (Vector3::from(rec.estimate.velocity_mps) - s.chassis_linvel).norm();
            self.est_height_err = Some(self.est_height_err.unwrap_or(0.0).max(eh));
            self.est_vel_err = Some(self.est_vel_err.unwrap_or(0.0).max(ev));
        }
    }

    /// The actuators' positive work over the weight (the simulator's gravity) × the distance walked
    /// (truth, horizontal); none below 0.1 m walked.
    pub(crate) fn cost_of_transport(&self) -> f64 {
        let (a, b) = (&self.truth_start, &self.truth_end);
        let d = (b[0] - a[0]).hypot(b[1] - a[1]);
        if d < 0.1 { f64::NAN } else { (self.work_end_j - self.work_start_j) / (self.mass_kg * SIM_GRAVITY_MPS2 * d) }
    }

    pub(crate) fn to_json(&self) -> Value {
        let num = |x: f64| if x.is_finite() { json!(x) } else { Value::Null };
        let mut v = json!({
            "t0": self.t0,
            "t1": self.t1,
            "entry": self.entry,
            "state_end": self.state_end.name(),
            "target_height_m": num(self.target_height),
            "steps": self.lift_offs_end - self.lift_offs_start,
            "truth_start": self.truth_start,
            "truth_end": self.truth_end,
            "yaw_change_rad": self.yaw_change,
            "max_tilt_rad": self.max_tilt,
            "min_height_m": self.min_height,
            "min_knee_height_m": num(self.min_knee),
            "link_contact_fraction": num(self.link_contact_cycles as f64 / self.cycles as f64),
            "chassis_contact_fraction": num(self.chassis_contact_cycles as f64 / self.cycles as f64),
            "max_joint_rate_rad_s": self.max_joint_rate,
            "path_m": self.path_m,
            "peak_speed_mps": self.peak_speed_mps,
            "min_vz_mps": self.min_vz_mps,
            "touchdowns_early": self.touchdowns_end[0] - self.touchdowns_start[0],
            "touchdowns_late": self.touchdowns_end[1] - self.touchdowns_start[1],
            "ground_not_found": self.touchdowns_end[2] - self.touchdowns_start[2],
            "min_margin_k_m": num(self.min_margin_k),
            "min_static_margin_m": num(self.min_static_margin),
            "end_margin_k_m": num(self.end_margin_k),
            "actuator_work_j": self.work_end_j - self.work_start_j,
            "cost_of_transport": num(self.cost_of_transport()),
            "estimate_error": {
                "height_m": self.est_height_err,
                "velocity_mps": self.est_vel_err,
            },
        });
        if let Some(c) = &self.command {
            v["command"] = json!(c);
        }
        v
    }
}

/// Whether the robot fell (simulator truth): from the first time the controller
/// stands until a sit-down begins, the chassis below half the stand height or
/// tilted beyond 60° from the ground.
#[derive(Default)]
pub(crate) struct FallWatch {
    watching: bool,
    pub(crate) fell: bool,
    pub(crate) fell_at: Option<f64>,
}

impl FallWatch {
    pub(crate) fn observe(&mut self, t: f64, state: State, truth: &RobotState, ground: &Ground, stand_height: f64, quiet: bool) {
        match state {
            State::Standing => self.watching = self.watching || !self.fell,
            State::SittingDown => self.watching = false,
            _ => {}
        }
        if self.watching && !self.fell && (ground.height(&truth.chassis_position) < 0.5 * stand_height || tilt(truth, ground) > FALLEN_TILT_RAD) {
            self.fell = true;
            self.fell_at = Some(t);
            say(quiet, t, "the robot fell (simulator truth)");
        }
    }
}

/// The simulated robot as a scenario's world sets it up: powered up in its
/// resting pose (on its belly, the folded legs' feet on the ground), servos
/// provisioned (the configuration's `conf set` applied) and checking every
/// frame against the configured limits, a noisy IMU, the world's friction,
/// slope and payload (the moteus power-up ambiguity is the servos' own).
pub(crate) fn build_sim(cfg: &quad_config::RobotConfig, params: &ControlParams, model: &RobotModel, w: &crate::scenario::World) -> (Sim, quad_can::sim::SimNetwork) {
    let map = params.map;
    // the robot powers up in its resting pose: on its belly, the folded legs' feet on the ground
    let mut rest_height: f64 = params.belly_height_m;
    for l in 0..LEGS {
        let sole = model.legs[l].shoulder + model.legs[l].fk(&Vector3::from(params.home[l]));
        rest_height = rest_height.max(-sole.z);
    }
    let setup = WorldSetup {
        chassis_height: rest_height + 1e-4,
        initial_q: params.home,
        friction: w.friction.unwrap_or(0.8),
        ground_tilt_rad: w.slope_deg.unwrap_or(0.0).to_radians(),
        terrain: w.terrain(),
        dt: WorldSetup::step_for_period(params.period_s),
        ..Default::default()
    };
    let seed = w.seed.unwrap_or(0x5eed);
    let (mut sim, net) = Sim::new(model, &setup, mounts(&map), ActuatorParams { peak_torque_nm: cfg.servo.max_torque_nm, ..Default::default() }, SimConfig { seed, ..Default::default() });
    // a real IMU is noisy: the estimator is scored with noise on (seeded, so runs stay bit-identical)
    sim.imu = quad_sim::imu::Imu::new(IMU_NOISE, seed);
    // (each emulated servo latches its power-up position as moteus does: the true
    // angle wrapped into ±1/38 rev, so homing has whole 1/19 rev turns to correct)
    if let Some(kg) = w.payload_kg {
        sim.world.add_payload(kg);
    }
    // the servos come configured as the start-up provisioning leaves them
    for s in &sim.servos {
        let mut s = s.borrow_mut();
        for c in &cfg.servo.conf_set {
            s.registers.set_config(&c.key, c.value);
        }
    }
    sim.set_frame_bounds(&params.bounds);
    (sim, net)
}

/// Runs `quadd run` with the simulator; returns the final line to print.
pub fn run(opts: RunOptions) -> Result<String, String> {
    // the simulated robot only: the built-in copy may stand in
    let cfg = crate::load_config(opts.config.as_deref(), true)?;
    let urdf = cfg.read_urdf().map_err(|e| e.to_string())?;
    let (params, model) = ControlParams::new(&cfg, &urdf).map_err(|e| e.to_string())?;
    let map = params.map;
    let servo_ok = |id| map.entries().iter().any(|e| e.can_id == id);
    let bus_ok = |b| map.entries().iter().any(|e| e.bus == b);
    let scenario = match (&opts.scenario, cfg.is_built_in()) {
        (Some(p), _) => Scenario::load(p, &servo_ok, &bus_ok)?,
        (None, false) => Scenario::load(&cfg.file.parent().unwrap_or(Path::new(".")).join("scenarios/demo.toml"), &servo_ok, &bus_ok)?,
        (None, true) => Scenario::parse(crate::scenario::DEMO, Path::new("<built-in>/scenarios/demo.toml"), &servo_ok, &bus_ok)?,
    };
    let (summary, end) = play(&cfg, params, model, &scenario, &opts, &mut |_| {})?;
    if let Some(path) = &opts.summary_json {
        let text = serde_json::to_string_pretty(&summary).map_err(|e| e.to_string())?;
        std::fs::write(path, text + "\n").map_err(|e| format!("{}: cannot write: {e}", path.display()))?;
    }
    if !opts.quiet {
        print!("{}", crate::narrate::run_summary(&summary));
    }
    Ok(end)
}

/// What one lockstep cycle shows a scorer that watches from outside the
/// controller: the operator command it was given, its record and commands,
/// and the simulator's truth (which the controller never sees).
pub(crate) struct Tick<'a> {
    pub(crate) t_s: f64,
    pub(crate) op: &'a OperatorCommand,
    pub(crate) record: &'a CycleRecord,
    pub(crate) commands: &'a [ServoCommand; SERVOS],
    pub(crate) truth: &'a RobotState,
    pub(crate) ground: &'a Ground,
}

/// Plays `scenario` on the simulated robot: the summary (scored by the
/// simulator's truth) and the final line to print; `observe` sees every cycle.
pub(crate) fn play(
    cfg: &quad_config::RobotConfig,
    params: ControlParams,
    model: RobotModel,
    scenario: &Scenario,
    opts: &RunOptions,
    observe: &mut dyn FnMut(&Tick),
) -> Result<(Value, String), String> {
    let map = params.map;
    let w = scenario.world.clone();
    let ground = Ground::tilted(w.slope_deg.unwrap_or(0.0).to_radians());

    let (sim, net) = build_sim(cfg, &params, &model, &w);
    let max_velocity = params.bounds.iter().map(|b| b.velocity_rad_s).fold(0.0, f64::max);
    let limits = CommandLimits { max_torque_nm: cfg.servo.max_torque_nm, max_velocity_rad_s: max_velocity, max_watchdog_timeout_s: cfg.servo.watchdog_timeout_s };
    let period_ns = (1e9 / cfg.control.loop_rate_hz).round() as u64;
    let mut ls = Lockstep::new(sim, net, limits, period_ns).map_err(|e| e.to_string())?;
    let stand_height = params.stand.height_m;
    let (log_tx, mut logger) = match &opts.log {
        Some(path) => {
            let meta = crate::telemetry::log_meta(cfg, &params, cfg.control.loop_rate_hz, if opts.lockstep { "lockstep simulation" } else { "simulation paced to the wall clock" })?;
            let (tx, rx) = std::sync::mpsc::sync_channel::<quad_telemetry::CycleFrame>(256);
            (Some(tx), Some(crate::telemetry::Logger::spawn(path.clone(), meta, opts.log_options, crate::telemetry::Feed::Blocking(rx))?))
        }
        None => (None, None),
    };
    let mut pad = match &opts.gamepad {
        Some(c @ crate::gamepad::PadChoice::Replay(_)) => Some(crate::gamepad::RunPad::new(c, cfg)?),
        Some(crate::gamepad::PadChoice::Device(_)) => {
            return Err("--gamepad: a live gamepad needs the real-time loop (without --lockstep); in lockstep play a recording with --gamepad-replay FILE".into());
        }
        None => None,
    };
    let mut ctrl = Controller::new(params, model.clone());

    if !opts.quiet {
        println!(
            "quadd run: simulated QUAD V2 ({}), scenario {} ({} s, {} entries), {} Hz, {}",
            cfg.file.display(),
            scenario.file.display(),
            scenario.duration_s,
            scenario.entries.len(),
            cfg.control.loop_rate_hz,
            if opts.lockstep { "lockstep" } else { "paced to the wall clock" }
        );
    }
    let wall0 = std::time::Instant::now();
    let duration_ns = (scenario.duration_s * 1e9).round() as u64;
    let mut commands = [ServoCommand::Query; SERVOS];
    let mut op = OperatorCommand::default();
    // every operator request goes through the arbitration rule (ipc.rs)
    let mut inbox = crate::inbox::Inbox::default();
    let mut ack: Option<DiagAck> = None;
    let mut next_entry = 0;
    let mut segments: Vec<Segment> = Vec::new();
    let first_t = scenario.entries.first().map_or(scenario.duration_s, |e| e.t);
    if first_t > 0.0 {
        segments.push(Segment::new(0.0, first_t, json!({ "do": "none" }), &ls.sim.state(), &ground, None));
    }
    let mut narrator = Narrator::new(opts.quiet);
    let mut fall = FallWatch::default();
    // when the controller first sent a servo anything that moves it
    let mut first_motion_t: Option<f64> = None;
    let mut cycles = 0u64;
    let mut overruns = 0u64;
    let mut line = String::new();
    let mut last_rec: Option<CycleRecord> = None;
    let mut imu_lost = false;
    loop {
        let now = quad_can::Transport::now(&ls.bus.transport);
        if now >= duration_ns {
            break;
        }
        let t_s = now as f64 * 1e-9;
        // the scenario's entries due now
        while next_entry < scenario.entries.len() && scenario.entries[next_entry].t <= t_s + 1e-12 {
            let e = scenario.entries[next_entry];
            let t1 = scenario.entries.get(next_entry + 1).map_or(scenario.duration_s, |n| n.t);
            segments.push(Segment::new(e.t, t1, e.to_json(), &ls.sim.state(), &ground, last_rec.as_ref()));
            match e.action {
                Action::Operator(request) => match inbox.send(request, false) {
                    Ok(_) => say(opts.quiet, t_s, &format!("operator: {}", request.name())),
                    Err(e) => say(opts.quiet, t_s, &format!("operator: {e}")),
                },
                Action::Push { force, seconds } => {
                    ls.sim.world.push(Vector3::from(force), seconds);
                    say(opts.quiet, t_s, &format!("push {force:?} N for {seconds} s"));
                }
                Action::ServoFault { can_id, kind } => {
                    let entry = map.entries().iter().find(|m| m.can_id == can_id).copied().expect("validated against the map");
                    match kind {
                        ServoFaultKind::Silent => ls.bus.transport.set_fault(entry.bus, can_id, Fault { absent: true, ..Default::default() }),
                        ServoFaultKind::Fault => {
                            if let Some(s) = ls.sim.servo(ServoAddress { bus: entry.bus, id: can_id }) {
                                s.borrow_mut().fault.fault_code = Some(codes::MOTOR_DRIVER);
                            }
                        }
                        ServoFaultKind::Brownout => {
                            if let Some(s) = ls.sim.servo(ServoAddress { bus: entry.bus, id: can_id }) {
                                s.borrow_mut().fault.supply_v = Some(BROWNOUT_V);
                            }
                        }
                        ServoFaultKind::Stuck => ls.sim.world.set_stuck(entry.leg.index(), entry.joint.index(), true),
                    }
                    say(opts.quiet, t_s, &format!("inject: servo {can_id} {kind:?}"));
                }
                Action::BusError { bus, persistent } => {
                    // one burst costs one cycle's frames on that bus
                    let burst = map.entries().iter().filter(|m| m.bus == bus).count() as u32;
                    ls.bus.transport.set_bus_fault(bus, BusFault { burst, persistent });
                    say(opts.quiet, t_s, &format!("inject: bus {bus} error{}", if persistent { " (persistent)" } else { "" }));
                }
                Action::ImuLost => {
                    imu_lost = true;
                    say(opts.quiet, t_s, "inject: the IMU lost");
                }
            }
            next_entry += 1;
        }

        if let Some(p) = pad.as_mut() {
            let view =
                last_rec.map_or_else(|| crate::gamepad::View { state: State::Idle, target_height_m: stand_height }, |r| crate::gamepad::View { state: r.state, target_height_m: r.target_height_m });
            p.poll(now, view, |a, note| {
                if let Some(n) = note {
                    say(opts.quiet, t_s, &n);
                }
                if let Some(a) = a {
                    let (r, stream) = a.request();
                    match inbox.send(r, stream) {
                        Ok(seq) => say(opts.quiet, t_s, &format!("operator (gamepad): {} as command {seq}", r.name())),
                        Err(e) => say(opts.quiet, t_s, &format!("operator (gamepad): {e}")),
                    }
                }
            });
        }
        if let Some(c) = inbox.next() {
            op = c;
        }
        let report = ls.cycle(&commands).map_err(|e| format!("t = {t_s:.3} s: the bus refused the controller's commands: {e}"))?;
        cycles += 1;
        if !opts.lockstep {
            // paced: wait for the wall clock to reach the cycle's end
            let due = std::time::Duration::from_nanos(report.started + period_ns);
            let el = wall0.elapsed();
            if el < due {
                std::thread::sleep(due - el);
            } else if el > due + std::time::Duration::from_nanos(period_ns) {
                overruns += 1;
            }
        }
        let health = ls.bus.health();
        let mut input = CycleInput { time_ns: report.started, command: op, diag_ack: ack.take(), bus_errors: report.bus_errors, ..Default::default() };
        for (i, h) in health.iter().enumerate() {
            input.servos[i] = ServoInput { fresh: h.fresh, state: h.last.map(|(s, _)| s) };
        }
        if let Some(s) = ls.sim.imu().filter(|_| !imu_lost) {
            let q = s.attitude.quaternion();
            input.imu = ImuInput { valid: true, attitude_wxyz: [q.w, q.i, q.j, q.k], rate_rad_s: s.rate_rad_s.into(), accel_mps2: s.accel_mps2.into() };
        }
        let out = ctrl.step(&input);
        if let Some(tx) = &log_tx {
            let mut f = quad_telemetry::CycleFrame::new(&input, &out);
            let (sent, received) = ls.bus.frames();
            f.tap(sent, received);
            f.timing.period_ns = period_ns;
            (f.timing.replies, f.timing.missing, f.timing.malformed, f.timing.late, f.timing.stray) =
                (report.replies as u32, report.missing as u32, report.malformed as u32, report.late as u32, report.stray as u32);
            // lockstep: wait for the logger, so the log holds every cycle
            if tx.send(f).is_err() {
                return Err(match logger.take().map(crate::telemetry::Logger::join) {
                    Some(Err(e)) => format!("the log: {e}"),
                    _ => "the logger stopped".into(),
                });
            }
        }
        let rec = out.record;
        commands = out.commands;
        if first_motion_t.is_none() && commands.iter().any(|c| !matches!(c, ServoCommand::Stop | ServoCommand::Query)) {
            first_motion_t = Some(rec.time_ns as f64 * 1e-9);
        }
        if let Some(req) = out.diag {
            let e = map.get(req.servo);
            line.clear();
            let _ = req.write_line(&mut line);
            let ok = quad_can::diagnostic::command(&mut ls.bus.transport, ServoAddress { bus: e.bus, id: e.can_id }, &line, DIAG_TIMEOUT_NS).is_ok();
            ack = Some(DiagAck { seq: req.seq, ok });
        }

        // what the controller did, as it happens
        let t_rec = rec.time_ns as f64 * 1e-9;
        if let Some(answer) = narrator.record(t_rec, &rec, &op.request)
            && let Some(seg) = segments.last_mut()
        {
            seg.command = Some(answer);
        }
        // truth, for the score only
        let truth = ls.sim.state();
        fall.observe(t_rec, rec.state, &truth, &ground, stand_height, opts.quiet);
        if let Some(seg) = segments.last_mut() {
            seg.observe(&model, &truth, &ground, &rec);
        }
        observe(&Tick { t_s: t_rec, op: &op, record: &rec, commands: &commands, truth: &truth, ground: &ground });
        last_rec = Some(rec);
    }
    let (violated, first_violation) = ls.sim.limits_violated();
    drop(log_tx);
    let log_stats = match logger {
        Some(l) => Some(l.join()?),
        None => None,
    };
    let rec = last_rec.ok_or("the scenario ran no cycle")?;
    let summary = json!({
        "scenario": scenario.file.display().to_string(),
        "sim_seconds": quad_can::Transport::now(&ls.bus.transport) as f64 * 1e-9,
        "final_state": rec.state.name(),
        "homed": rec.homed,
        "fell": fall.fell,
        "fell_at": fall.fell_at,
        "faults": narrator.faults,
        "transitions": narrator.transitions,
        "first_motion_t": first_motion_t,
        "limits_violated": violated,
        "first_violation": first_violation,
        "limit_code_cycles": rec.limit_code_cycles,
        "bus_errors": rec.bus_errors,
        "loop": { "cycles": cycles, "overruns": overruns, "rate_hz": cfg.control.loop_rate_hz, "lockstep": opts.lockstep },
        "gamepad": pad.as_ref().map(crate::gamepad::RunPad::to_json),
        "log": log_stats.as_ref().map(|s| json!({ "files": s.files.iter().map(|f| f.display().to_string()).collect::<Vec<_>>(), "cycles": s.cycles, "missed": s.missed, "bytes": s.bytes, "fdatasyncs": s.syncs, "slowest_fdatasync_s": s.slowest_sync_s })),
        "segments": segments.iter().map(Segment::to_json).collect::<Vec<_>>(),
    });
    let mut end = String::new();
    let _ = write!(
        end,
        "ran {:.2} s simulated in {:.2} s: final state {}, {}, {} fault(s), {} frame(s) outside the limits",
        quad_can::Transport::now(&ls.bus.transport) as f64 * 1e-9,
        wall0.elapsed().as_secs_f64(),
        rec.state.name(),
        if fall.fell { "fell" } else { "did not fall" },
        narrator.faults.len(),
        violated
    );
    Ok((summary, end))
}
