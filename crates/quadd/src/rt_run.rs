//! `quadd run` on the real-time loop: the same controller, now on a thread of
//! its own that runs only the bus and the cycle function to absolute
//! deadlines, talking to a real transport — SocketCAN, fdcanusb, or the
//! simulator in real time behind emulated fdcanusbs (one pty per bus, served
//! by the simulator's own thread). Everything else — the scenario (the
//! operator), printing, scoring against the simulator's truth — runs on the
//! main thread and exchanges data with the loop through lock-free queues
//! (`crossbeam_queue::ArrayQueue`, `force_push`): the loop never waits for them.
//!
//! SIGINT/SIGTERM or the scenario's end sit the robot down from any state that
//! bears its weight (a walk stops first: `ending.rs`), a second signal ends at
//! once; however the loop ends — that, a transport error, a panic on either
//! thread — its last frame damps every servo under command. Every position
//! command carries the servo watchdog (≤ 0.1 s), so a daemon killed with
//! kill -9 leaves the servos in timeout damping, and a restarted one leaves
//! them there until an operator acts.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};

use crossbeam_queue::ArrayQueue;
use quad_can::fdcanusb::FdcanusbTransport;
use quad_can::pi3hat::{Pi3hatConfig, Pi3hatTransport, Spidev};
use quad_can::socketcan::SocketCanTransport;
use quad_can::{CommandLimits, JointUnits, QueryResolutions, ServoAddress, ServoBus, ServoCommand, ServoSpec, Transport};
use quad_config::SERVOS;
use quad_control::{ControlParams, Controller, CycleInput, CycleRecord, DiagAck, ImuInput, OperatorCommand, Request, ServoInput, State};
#[cfg(feature = "sim")]
use quad_sim::{
    serve::{Pty, serve_buses},
    servo::codes,
    world::RobotState,
};
use serde_json::{Value, json};

use crate::ending::{EndReason, EndStep, Ending, SIT_BEFORE_EXIT_S, Seen};
use crate::inbox::{MODE_QUEUE_CAPACITY, QueueFull, admit};
use crate::narrate::{DIAG_TIMEOUT_NS, Narrator, say};
use crate::rt::{Deadlines, LoopStats, RtSetup, now_ns, prepare_thread};
#[cfg(feature = "sim")]
use crate::run_cmd::{BROWNOUT_V, FallWatch, Ground, Segment, build_sim};
use crate::scenario::{Action, Entry, Scenario, ServoFaultKind};

/// How the loop reaches the servos.
#[derive(Debug, Clone)]
pub enum Link {
    /// The simulated robot in real time, behind one emulated fdcanusb per bus.
    Sim,
    /// SocketCAN interfaces, one per bus in bus order (`can0,can1,…`).
    SocketCan(Vec<String>),
    /// fdcanusb devices, one per bus in bus order.
    Fdcanusb(Vec<PathBuf>),
    /// The mjbots pi3hat over the kernel's spidev (its buses JC1–JC4 are the map's 1–4), and its IMU.
    Pi3hat,
}

/// The map's buses must be the pi3hat's CAN-FD ones for moteus, JC1–JC4.
pub(crate) fn check_pi3hat_buses(buses: &[u8]) -> Result<(), String> {
    match buses.iter().find(|&&b| !(1..=4).contains(&b)) {
        Some(b) => Err(format!("--pi3hat: the servo map puts servos on bus {b}; the pi3hat's CAN-FD buses for moteus are JC1–JC4 (1–4)")),
        None => Ok(()),
    }
}

/// The pi3hat over spidev, set up for the map's buses and its IMU (mounted as `[imu]` says).
pub(crate) fn open_pi3hat(buses: &[u8], imu: &quad_config::Imu) -> Result<Pi3hatTransport<Spidev>, String> {
    let spi = Spidev::open(buses, true).map_err(|e| e.to_string())?;
    Pi3hatTransport::new(spi, &Pi3hatConfig::fd(buses).mounted(imu.mounting_deg)).map_err(|e| e.to_string())
}

/// The pi3hat's attitude sample in the controller's terms.
fn pi3hat_imu(t: &mut Pi3hatTransport<Spidev>) -> Option<ImuInput> {
    let a = t.attitude().ok().flatten()?.z_up();
    Some(ImuInput { valid: true, attitude_wxyz: a.quaternion, rate_rad_s: a.rate_rad_s, accel_mps2: a.accel_mps2 })
}

/// Before anything moves: the pi3hat's IMU gives samples, and reads about +1 g
/// up on a robot lying still and near level (a wrong axis or sign convention
/// would make the controller lean the wrong way).
fn check_pi3hat_imu(t: &mut Pi3hatTransport<Spidev>, g: f64) -> Result<(), String> {
    let start = t.now();
    while t.now() - start < 500_000_000 {
        if let Some(s) = pi3hat_imu(t) {
            let [x, y, z] = s.accel_mps2;
            let norm = (x * x + y * y + z * z).sqrt();
            if !(0.8 * g..=1.2 * g).contains(&norm) || z < 0.9 * norm {
                return Err(format!(
                    "the pi3hat's IMU reads a specific force of [{x:.2}, {y:.2}, {z:.2}] m/s² (robot axes: +x forward, +y left, +z up); lying still and level it must be about [0, 0, {g:.2}]: is the board mounted as the configuration's `imu.mounting_deg` says, or its axis convention not what this transport assumes? Nothing was moved."
                ));
            }
            return Ok(());
        }
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
    Err("the pi3hat's IMU gave no attitude sample in 0.5 s (register 34 stayed empty); nothing was moved".into())
}

/// Options of a real-time run.
pub struct RtOptions {
    pub config: Option<PathBuf>,
    pub scenario: Option<PathBuf>,
    pub summary_json: Option<PathBuf>,
    pub quiet: bool,
    pub link: Link,
    pub rate_hz: Option<f64>,
    pub rt: RtSetup,
    pub ipc: crate::ipc::IpcArgs,
    /// Record the run (the logger on its own thread; the loop never waits for it).
    pub log: Option<PathBuf>,
    pub log_options: quad_telemetry::log::LogOptions,
    /// The operator's gamepad (a device, or a recording played from the start).
    pub gamepad: Option<crate::gamepad::PadChoice>,
    /// What a hardware run may go without (`--allow`).
    pub allow: Vec<Degraded>,
}

/// What a hardware run can be without, and runs without only when named.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Degraded {
    /// The loop without SCHED_FIFO, mlockall or its CPU: late cycles, page faults.
    NoRealtime,
    /// No IMU (SocketCAN, fdcanusb): the attitude taken as level, tilt never checked.
    NoImu,
}

/// What the simulator's thread is asked to do.
#[derive(Debug, Clone, Copy)]
#[cfg_attr(not(feature = "sim"), allow(dead_code))]
enum SimEvent {
    Push { force: [f64; 3], seconds: f64 },
    Fault { can_id: u8, kind: ServoFaultKind },
}

/// SIGINTs and SIGTERMs seen (the first sits the robot down; a second damps at once).
static SIGNALS: AtomicU32 = AtomicU32::new(0);

extern "C" fn on_signal(_: libc::c_int) {
    SIGNALS.fetch_add(1, Ordering::Relaxed);
}

/// Queues between the loop and the rest.
struct Mailboxes {
    /// Mode changes, in arrival order; a request that finds no room is refused (`inbox::admit`), none is dropped.
    command: ArrayQueue<OperatorCommand>,
    /// The velocity stream's latest sample as a command (capacity 1: the latest wins).
    velocity: ArrayQueue<OperatorCommand>,
    /// The sequence number of the latest e-stop (0: none): read by the loop every
    /// cycle before anything else, so an e-stop from any source always wins.
    estop_seq: AtomicU32,
    /// Cycle frames for the in-daemon logger (the oldest go when it is behind).
    frames: Option<Arc<ArrayQueue<quad_telemetry::CycleFrame>>>,
    /// Cycle records for the printer and the scorer (the oldest go when full).
    records: ArrayQueue<CycleRecord>,
    /// The simulated IMU's latest sample.
    imu: ArrayQueue<ImuInput>,
    /// The simulator's truth, sampled, with CLOCK_MONOTONIC time.
    #[cfg(feature = "sim")]
    truth: ArrayQueue<(u64, RobotState)>,
    sim_events: ArrayQueue<SimEvent>,
    /// The loop is to end (after its final damping frame).
    quit: AtomicBool,
    /// The simulator's thread is to end.
    sim_stop: Arc<AtomicBool>,
}

/// How often the simulator's thread samples the truth for the scorer, ns.
#[cfg(feature = "sim")]
const TRUTH_EVERY_NS: u64 = 5_000_000;
/// Share of a period the bus may take collecting replies (the rest is the cycle function's).
const BUS_SHARE: f64 = 0.8;

pub fn run(opts: RtOptions) -> Result<String, String> {
    #[cfg(not(feature = "sim"))]
    if matches!(opts.link, Link::Sim) {
        return Err(crate::NO_SIM.into());
    }
    let hardware = !matches!(opts.link, Link::Sim);
    // nothing that can move real servos runs on the built-in copy
    let cfg = crate::load_config(opts.config.as_deref(), !hardware)?;
    let urdf = cfg.read_urdf().map_err(|e| e.to_string())?;
    let (mut params, model) = ControlParams::new(&cfg, &urdf).map_err(|e| e.to_string())?;
    let map = params.map;
    let servo_ok = |id| map.entries().iter().any(|e| e.can_id == id);
    let bus_ok = |b| map.entries().iter().any(|e| e.bus == b);
    let scenario = match (&opts.scenario, cfg.is_built_in(), hardware) {
        (Some(p), _, _) => Scenario::load(p, &servo_ok, &bus_ok)?,
        // on hardware with no scenario: idle until an operator asks (`quadd ctl`), until a signal
        (None, _, true) => Scenario { file: PathBuf::from("<none: commands over IPC>"), duration_s: f64::INFINITY, world: Default::default(), entries: Vec::new() },
        (None, false, false) => Scenario::load(&cfg.file.parent().unwrap_or(Path::new(".")).join("scenarios/demo.toml"), &servo_ok, &bus_ok)?,
        (None, true, false) => Scenario::parse(crate::scenario::DEMO, Path::new("<built-in>/scenarios/demo.toml"), &servo_ok, &bus_ok)?,
    };
    for e in &scenario.entries {
        match e.action {
            Action::BusError { .. } => return Err(format!("{}: bus errors are injected only in --lockstep runs (the simulated network)", scenario.file.display())),
            Action::ImuLost => return Err(format!("{}: a lost IMU is injected only in --lockstep runs", scenario.file.display())),
            Action::Push { .. } | Action::ServoFault { .. } if hardware => return Err(format!("{}: pushes and injected faults need the simulator", scenario.file.display())),
            _ => {}
        }
    }
    let rate = opts.rate_hz.unwrap_or(cfg.control.loop_rate_hz);
    // (the range replay accepts: quad_telemetry::replay::PERIOD_RANGE_S)
    if !(rate.is_finite() && (1.0..=10_000.0).contains(&rate)) {
        return Err(format!("--rate {rate}: must be a loop rate in [1, 10000] Hz"));
    }
    // the rate must be one the buses carry, with the frames the controller really
    // sends, within the share of a period the loop leaves the bus
    let addresses: Vec<ServoAddress> = map.entries().iter().map(|e| ServoAddress { bus: e.bus, id: e.can_id }).collect();
    let b0 = &params.bounds[0];
    let frames = quad_can::plan::CycleFrames {
        target: quad_can::PositionTarget {
            position_rad: Some(0.7),
            velocity_rad_s: Some(0.3),
            feedforward_torque_nm: Some(1.5),
            kp_scale: Some(cfg.servo.kp_scale),
            kd_scale: Some(cfg.servo.kd_scale),
            max_torque_nm: Some(cfg.servo.max_torque_nm),
            watchdog_timeout_s: Some(cfg.servo.watchdog_timeout_s),
            velocity_limit_rad_s: Some(b0.velocity_rad_s),
            accel_limit_rad_s2: Some(b0.accel_rad_s2),
        },
        ..Default::default()
    };
    let plan = quad_can::plan::plan(&addresses, &frames, quad_can::wire::BitRates::default(), 0, Some(rate));
    let worst = plan.buses.iter().filter_map(|b| b.utilisation).fold(0.0, f64::max);
    if worst > BUS_SHARE {
        return Err(format!(
            "{rate} Hz needs {:.0} % of the busiest bus, more than the {:.0} % of a period the loop leaves for replies (the slowest bus carries {:.0} Hz; see `quadd bus plan`)",
            100.0 * worst,
            100.0 * BUS_SHARE,
            plan.max_rate_hz()
        ));
    }
    let buses = map.buses();
    params.period_s = 1.0 / rate;
    let no_imu = hardware && !matches!(opts.link, Link::Pi3hat);
    if no_imu {
        params.imu_available = false;
    }
    let realtime_optional = !hardware || opts.allow.contains(&Degraded::NoRealtime);
    let period_ns = (1e9 / rate).round() as u64;
    let frames = opts.log.as_ref().map(|_| Arc::new(ArrayQueue::new(2048)));
    let mb = Arc::new(Mailboxes {
        command: ArrayQueue::new(MODE_QUEUE_CAPACITY),
        velocity: ArrayQueue::new(1),
        estop_seq: AtomicU32::new(0),
        frames: frames.clone(),
        records: ArrayQueue::new(8192),
        imu: ArrayQueue::new(1),
        #[cfg(feature = "sim")]
        truth: ArrayQueue::new(8192),
        sim_events: ArrayQueue::new(64),
        quit: AtomicBool::new(false),
        sim_stop: Arc::new(AtomicBool::new(false)),
    });
    // SAFETY: the handler only stores to an atomic.
    unsafe {
        libc::signal(libc::SIGINT, on_signal as *const () as libc::sighandler_t);
        libc::signal(libc::SIGTERM, on_signal as *const () as libc::sighandler_t);
    }

    // the simulator in its own thread, behind one pty per bus
    #[cfg_attr(not(feature = "sim"), allow(unused_mut))]
    let mut sim_thread: Option<std::thread::JoinHandle<Result<(), String>>> = None;
    let link_paths: Vec<(u8, String)> = match &opts.link {
        #[cfg(not(feature = "sim"))]
        Link::Sim => return Err(crate::NO_SIM.into()),
        #[cfg(feature = "sim")]
        Link::Sim => {
            let (tx, rx) = std::sync::mpsc::channel::<Result<Vec<(u8, String)>, String>>();
            let (cfg2, params2, model2, world, buses2, mb2) = (cfg.clone(), params.clone(), model.clone(), scenario.world.clone(), buses.clone(), mb.clone());
            sim_thread =
                Some(std::thread::Builder::new().name("sim".into()).spawn(move || -> Result<(), String> { sim_main(&cfg2, &params2, &model2, &world, &buses2, &mb2, tx) }).map_err(|e| e.to_string())?);
            rx.recv().map_err(|_| "the simulator's thread ended before serving".to_string())??
        }
        Link::SocketCan(ifaces) => pair(&buses, ifaces.clone(), "--socketcan")?,
        Link::Fdcanusb(paths) => pair(&buses, paths.iter().map(|p| p.display().to_string()).collect(), "--fdcanusb")?,
        Link::Pi3hat => {
            check_pi3hat_buses(&buses)?;
            buses.iter().map(|&b| (b, quad_can::pi3hat::bus_port(b).map_or("?", |(p, _)| p.spidev_path()).to_string())).collect()
        }
    };
    // nothing moves on a pi3hat whose IMU does not read gravity as the controller expects
    if matches!(opts.link, Link::Pi3hat) {
        open_pi3hat(&buses, &cfg.imu).and_then(|mut t| check_pi3hat_imu(&mut t, cfg.control.gravity_mps2))?;
    }
    // nothing moves servos whose configuration differs from the file
    let refs: Vec<(u8, &str)> = link_paths.iter().map(|(b, p)| (*b, p.as_str())).collect();
    let checked = match &opts.link {
        Link::SocketCan(_) => SocketCanTransport::open(&refs).map_err(|e| e.to_string()).and_then(|mut t| crate::servos_cmd::verify(&mut t, &cfg)),
        Link::Pi3hat => open_pi3hat(&buses, &cfg.imu).and_then(|mut t| crate::servos_cmd::verify(&mut t, &cfg)),
        _ => FdcanusbTransport::open(&refs, false).map_err(|e| e.to_string()).and_then(|mut t| crate::servos_cmd::verify(&mut t, &cfg)),
    };
    let refused = match checked {
        Ok(m) if m.is_empty() => None,
        Ok(m) => Some(format!(
            "{} configuration value(s) on the servos differ from {} — run `quadd servos provision`; nothing was moved:\n  {}",
            m.len(),
            cfg.file.display(),
            m.iter().take(12).map(|x| x.to_string()).collect::<Vec<_>>().join("\n  ")
        )),
        Err(e) => Some(format!("cannot check the servos' configuration: {e}")),
    };
    if let Some(e) = refused {
        mb.sim_stop.store(true, Ordering::Relaxed);
        if let Some(h) = sim_thread {
            let _ = h.join();
        }
        return Err(e);
    }
    // what a hardware run would go without is named by the operator, or the run is refused
    let flag = match &opts.link {
        Link::SocketCan(_) => "--socketcan",
        Link::Fdcanusb(_) => "--fdcanusb",
        _ => "--pi3hat",
    };
    if no_imu {
        if !opts.allow.contains(&Degraded::NoImu) {
            return Err(format!(
                "{flag}: no IMU on this transport (the pi3hat has one): the attitude would be taken as level and a fall never seen (tilt is not checked); nothing was moved. `--allow no-imu` runs without it"
            ));
        }
        eprintln!("warning: no IMU on this transport (--allow no-imu): the attitude is taken as level and tilt is not checked");
    }
    if !realtime_optional && (opts.rt.fifo_priority.is_none() || !opts.rt.lock_memory) {
        return Err(format!("{flag} with --no-rt: the loop would run without SCHED_FIFO and mlockall; nothing was moved. `--allow no-realtime` runs so"));
    }
    let stand_height = params.stand.height_m;
    let mut score = Score::new(&scenario.world, stand_height);
    let max_velocity = params.bounds.iter().map(|b| b.velocity_rad_s).fold(0.0, f64::max);
    let limits = CommandLimits { max_torque_nm: cfg.servo.max_torque_nm, max_velocity_rad_s: max_velocity, max_watchdog_timeout_s: cfg.servo.watchdog_timeout_s };
    let specs: Vec<ServoSpec> = map.entries().iter().map(|e| ServoSpec { address: ServoAddress { bus: e.bus, id: e.can_id }, units: JointUnits::new(e.direction) }).collect();
    let source = match &opts.link {
        Link::Sim => "real-time simulation",
        Link::SocketCan(_) => "socketcan",
        Link::Fdcanusb(_) => "fdcanusb",
        Link::Pi3hat => "pi3hat",
    };
    let meta = crate::telemetry::log_meta(&cfg, &params, rate, source)?;
    // without IPC the run goes on (driven by its scenario), and says so
    let mut hub = match crate::ipc::Hub::open(&opts.ipc, &meta, cfg.teleop) {
        Ok(h) => Some(h),
        // with no scenario, IPC is the only operator: a daemon nobody can command does not start
        Err(e) if scenario.entries.is_empty() && opts.gamepad.is_none() => {
            mb.sim_stop.store(true, Ordering::Relaxed);
            if let Some(h) = sim_thread {
                let _ = h.join();
            }
            return Err(format!("no operator commands over IPC, and no scenario or gamepad: {e}"));
        }
        // on hardware the IPC is the e-stop every operator can reach: no run without it
        Err(e) if hardware => {
            return Err(format!("no operator commands over IPC, so no `quadd ctl estop`: {e}; nothing was moved"));
        }
        Err(e) => {
            eprintln!("warning: no operator commands over IPC: {e}");
            None
        }
    };
    // the e-stop every operator reaches, whoever they are logged in as (estop_socket.rs)
    let mut estop_socket = match crate::estop_socket::EstopSocket::bind(opts.ipc.estop_socket()) {
        Ok(s) => Some(s),
        Err(e) if hardware => return Err(format!("no e-stop socket for the operators: {e}; nothing was moved")),
        Err(e) => {
            eprintln!("warning: no operators' e-stop socket: {e}");
            None
        }
    };
    let logger_done = Arc::new(AtomicBool::new(false));
    let logger = match (&opts.log, &frames) {
        (Some(path), Some(q)) => Some(crate::telemetry::Logger::spawn(path.clone(), meta.clone(), opts.log_options, crate::telemetry::Feed::Queue(q.clone(), logger_done.clone()))?),
        _ => None,
    };
    let mut pad = match &opts.gamepad {
        Some(c) => match crate::gamepad::RunPad::new(c, &cfg) {
            Ok(p) => Some(p),
            Err(e) => {
                mb.sim_stop.store(true, Ordering::Relaxed);
                if let Some(h) = sim_thread {
                    let _ = h.join();
                }
                return Err(e);
            }
        },
        None => None,
    };
    let ctrl = Controller::new(params, model.clone());
    if !opts.quiet {
        println!(
            "quadd run: QUAD V2 {} ({}), scenario {} ({} s, {} entries), {rate} Hz on the real-time loop",
            match &opts.link {
                Link::Sim => "simulated in real time",
                Link::SocketCan(_) => "over SocketCAN",
                Link::Fdcanusb(_) => "over fdcanusb",
                Link::Pi3hat => "over the pi3hat",
            },
            cfg.file.display(),
            scenario.file.display(),
            scenario.duration_s,
            scenario.entries.len()
        );
    }

    // the loop's thread
    let (mb_rt, link, rt, ipc_args) = (mb.clone(), opts.link.clone(), opts.rt, opts.ipc.clone());
    let imu_mount = cfg.imu;
    let loop_thread = std::thread::Builder::new()
        .name("rt".into())
        .spawn(move || -> Result<LoopOutcome, String> {
            let (warnings, done) = prepare_thread(&rt);
            // nothing moves on hardware with a loop that is not real-time, unless named
            if !realtime_optional && !warnings.is_empty() {
                let why: Vec<&str> = warnings.iter().map(|w| w.strip_prefix("warning: ").unwrap_or(w)).collect();
                return Err(format!("the loop cannot be real-time here — {}; nothing was moved. `--allow no-realtime` runs without it", why.join("; ")));
            }
            // the state bus's publisher lives on this thread (iceoryx2 ports are not Send)
            let mut bus_pub = match crate::ipc::StateBus::open(&ipc_args) {
                Ok(b) => Some(b),
                Err(e) => {
                    eprintln!("warning: no state bus: {e}");
                    None
                }
            };
            let refs: Vec<(u8, &str)> = link_paths.iter().map(|(b, p)| (*b, p.as_str())).collect();
            let stats = match link {
                Link::SocketCan(_) => {
                    let t = SocketCanTransport::open(&refs).map_err(|e| e.to_string())?;
                    rt_loop(ServoBus::new(t, specs, limits, QueryResolutions::default()).map_err(|e| e.to_string())?, ctrl, &mb_rt, period_ns, &mut bus_pub, |_| None)
                }
                Link::Pi3hat => {
                    let buses: Vec<u8> = refs.iter().map(|(b, _)| *b).collect();
                    let t = open_pi3hat(&buses, &imu_mount)?;
                    rt_loop(ServoBus::new(t, specs, limits, QueryResolutions::default()).map_err(|e| e.to_string())?, ctrl, &mb_rt, period_ns, &mut bus_pub, pi3hat_imu)
                }
                Link::Sim => {
                    let t = FdcanusbTransport::open(&refs, false).map_err(|e| e.to_string())?;
                    rt_loop(ServoBus::new(t, specs, limits, QueryResolutions::default()).map_err(|e| e.to_string())?, ctrl, &mb_rt, period_ns, &mut bus_pub, |_| mb_rt.imu.pop())
                }
                Link::Fdcanusb(_) => {
                    let t = FdcanusbTransport::open(&refs, false).map_err(|e| e.to_string())?;
                    rt_loop(ServoBus::new(t, specs, limits, QueryResolutions::default()).map_err(|e| e.to_string())?, ctrl, &mb_rt, period_ns, &mut bus_pub, |_| None)
                }
            }?;
            Ok((stats, [warnings, done].concat(), bus_pub.as_ref().map_or((0, 0), |b| (b.published, b.failures))))
        })
        .map_err(|e| e.to_string())?;

    // if anything below panics, unwinding still ends the loop (which damps every servo under command)
    let _guard = QuitOnDrop(mb.clone());
    // the operator (the scenario), the printer and the scorer
    let t0 = now_ns();
    let secs = |t: u64| t.saturating_sub(t0) as f64 * 1e-9;
    let mut op = OperatorCommand::default();
    let mut next_entry = 0;
    let mut narrator = Narrator::new(opts.quiet);
    let mut last_rec: Option<CycleRecord> = None;
    let mut signal_at: Option<f64> = None;
    // ending (a signal, or the scenario's end): the robot sits before the loop ends
    let mut ending: Option<Ending> = None;
    let mut end_reason = None;
    let duration = scenario.duration_s;
    let mut sim_failed = false;
    // the first cycle's time: a gamepad recording plays from it
    let mut pad_t0: Option<u64> = None;
    // every operator command, whatever its source, goes through here (see ipc.rs: arbitration)
    // a stop, sit or e-stop from any source holds an IPC stream off (ipc.rs `hold_off_stream`)
    let stop_sent = std::cell::Cell::new(false);
    // (the main thread is the queue's only producer: the room `admit` sees cannot shrink before the push)
    let send = |op: &mut OperatorCommand, request: Request, stream: bool| -> Result<u32, QueueFull> {
        if !stream && matches!(request, Request::Stop | Request::Sit | Request::Estop) {
            stop_sent.set(true);
        }
        let next = OperatorCommand { seq: op.seq.saturating_add(1), request };
        if matches!(request, Request::Estop) {
            mb.estop_seq.store(next.seq, Ordering::Release);
        } else if stream {
            mb.velocity.force_push(next);
        } else {
            admit(mb.command.len(), &request)?;
            mb.command.push(next).map_err(|_| QueueFull { queued: mb.command.len(), request: request.name() })?;
        }
        *op = next;
        Ok(next.seq)
    };
    loop {
        let t = secs(now_ns());
        if loop_thread.is_finished() {
            break;
        }
        if sim_thread.as_ref().is_some_and(|h| h.is_finished()) {
            // the simulated robot is gone: say so now, not at the scenario's end
            sim_failed = true;
            break;
        }
        let signals = SIGNALS.load(Ordering::Relaxed);
        if signals > 0 && signal_at.is_none() {
            signal_at = Some(t);
            say(opts.quiet, t, "signal: sitting down (a walk stops first), then ending; a second signal damps at once");
            ending.get_or_insert(Ending::new(t));
        }
        if t >= duration && ending.is_none() {
            // never drop a robot: a real-time run ends sitting
            ending = Some(Ending::new(t));
        }
        if let Some(end) = ending.as_mut() {
            match end.step(t, last_rec.as_ref().map(Seen::from), signals) {
                EndStep::Ask(request) => match send(&mut op, request, false) {
                    Ok(seq) => {
                        end.sent(seq, t);
                        say(opts.quiet, t, &format!("ending: {}", request.name()));
                    }
                    // (asked again next pass)
                    Err(e) => say(opts.quiet, t, &format!("ending: {e}")),
                },
                EndStep::Wait => {}
                EndStep::Done(reason) => {
                    match reason {
                        EndReason::Settled => {}
                        EndReason::TimedOut => say(opts.quiet, t, &format!("ending: not sitting after {SIT_BEFORE_EXIT_S} s; damping every servo under command")),
                        EndReason::Escalated => say(opts.quiet, t, "second signal: damping every servo under command now"),
                    }
                    end_reason = Some(reason);
                    break;
                }
            }
        }
        while ending.is_none() && next_entry < scenario.entries.len() && scenario.entries[next_entry].t <= t {
            let e = scenario.entries[next_entry];
            let t1 = scenario.entries.get(next_entry + 1).map_or(duration, |n| n.t);
            score.entry(&e, t1, last_rec.as_ref());
            match e.action {
                Action::Operator(request) => match send(&mut op, request, false) {
                    Ok(_) => say(opts.quiet, t, &format!("operator: {}", request.name())),
                    Err(e) => say(opts.quiet, t, &format!("operator: {e}")),
                },
                Action::Push { force, seconds } => {
                    let _ = mb.sim_events.push(SimEvent::Push { force, seconds });
                    say(opts.quiet, t, &format!("push {force:?} N for {seconds} s"));
                }
                Action::ServoFault { can_id, kind } => {
                    let _ = mb.sim_events.push(SimEvent::Fault { can_id, kind });
                    say(opts.quiet, t, &format!("inject: servo {can_id} {kind:?}"));
                }
                Action::BusError { .. } | Action::ImuLost => unreachable!("refused above"),
            }
            next_entry += 1;
        }
        score.drain(&mb, &model, last_rec.as_ref(), &secs, opts.quiet);
        if let Some(p) = pad.as_mut() {
            let view =
                last_rec.map_or_else(|| crate::gamepad::View { state: State::Idle, target_height_m: stand_height }, |r| crate::gamepad::View { state: r.state, target_height_m: r.target_height_m });
            let stopping = ending.is_some();
            // a recording's clock starts with the loop's first cycle
            let since = pad_t0.map_or(0, |t| now_ns().saturating_sub(t));
            p.poll(since, view, |a, note| {
                if let Some(n) = note {
                    say(opts.quiet, t, &n);
                }
                match a.map(crate::gamepad::Action::request) {
                    // while ending (sitting down) only an e-stop is taken
                    Some((r, stream)) if !stopping || matches!(r, Request::Estop) => match send(&mut op, r, stream) {
                        Ok(seq) => say(opts.quiet, t, &format!("operator (gamepad): {} as command {seq}", r.name())),
                        Err(e) => say(opts.quiet, t, &format!("operator (gamepad): {e}")),
                    },
                    _ => {}
                }
            });
        }
        if estop_socket.as_mut().is_some_and(|s| s.poll()) {
            let _ = send(&mut op, Request::Estop, false);
            say(opts.quiet, t, "operator (e-stop socket): estop");
        }
        // after the pad's poll: a press this pass already owns the stream
        let pad_driving = pad.as_ref().is_some_and(|p| p.pad.driving());
        if let Some(hub) = hub.as_mut() {
            if stop_sent.take() {
                hub.hold_off_stream();
            }
            // while ending (sitting down) only an e-stop is taken
            hub.poll(ending.is_some(), pad_driving, |request, stream| {
                let r = send(&mut op, request, stream);
                match &r {
                    Ok(seq) => say(opts.quiet, t, &format!("operator (ipc): {} as command {seq}", request.name())),
                    Err(e) => say(opts.quiet, t, &format!("operator (ipc): {e}")),
                }
                r
            });
        }
        while let Some(rec) = mb.records.pop() {
            pad_t0.get_or_insert(rec.time_ns);
            if let Some(answer) = narrator.record(secs(rec.time_ns), &rec, &op.request) {
                score.answer(answer);
            }
            if let Some(h) = hub.as_mut() {
                h.on_record(&rec);
            }
            last_rec = Some(rec);
        }
        std::thread::sleep(std::time::Duration::from_millis(1));
    }
    mb.quit.store(true, Ordering::Relaxed);
    let joined = loop_thread.join();
    if let Some(h) = hub.as_mut() {
        h.close();
    }
    logger_done.store(true, Ordering::Release);
    // a failed logger is reported, not allowed to hide the run's own summary
    let log_stats = match logger.map(crate::telemetry::Logger::join) {
        Some(Ok(s)) => Some(Ok(s)),
        Some(Err(e)) => {
            eprintln!("error: the log: {e}");
            Some(Err(e))
        }
        None => None,
    };
    mb.sim_stop.store(true, Ordering::Relaxed);
    if let Some(h) = sim_thread {
        match h.join() {
            Ok(Err(e)) => return Err(format!("the simulator: {e}")),
            Err(_) => return Err("the simulator's thread panicked".into()),
            Ok(Ok(())) if sim_failed => return Err("the simulator's thread ended before the run".into()),
            Ok(Ok(())) => {}
        }
    }
    let (stats, notes, (published, publish_failures)) = match joined {
        Ok(r) => r?,
        Err(_) => return Err("the real-time loop panicked (every servo under command was left damping)".into()),
    };
    for n in &notes {
        eprintln!("{n}");
    }
    while let Some(rec) = mb.records.pop() {
        last_rec = Some(rec);
    }
    let rec = last_rec.ok_or("the loop ran no cycle")?;
    let (fell, fell_at, segments) = score.summary();
    let summary = json!({
        "scenario": scenario.file.display().to_string(),
        "seconds": secs(now_ns()),
        "final_state": rec.state.name(),
        "homed": rec.homed,
        "fell": fell,
        "fell_at": fell_at,
        "faults": narrator.faults,
        "transitions": narrator.transitions,
        "signalled": signal_at.is_some(),
        "ended": end_reason.map(|r| match r {
            EndReason::Settled => "settled",
            EndReason::TimedOut => "timed out waiting for the sit",
            EndReason::Escalated => "second signal",
        }),
        "bus_errors": rec.bus_errors,
        "limit_code_cycles": rec.limit_code_cycles,
        "loop": { "rate_hz": rate, "lockstep": false, "cycles": stats.cycles, "overruns": stats.overruns, "timing": stats.to_json(), "setup": notes },
        "ipc": { "instance": opts.ipc.instance, "published": published, "publish_failures": publish_failures, "requests": hub.as_ref().map_or(0, |h| h.received), "drive_ignored": hub.as_ref().map_or(0, |h| h.drive_ignored), "available": hub.is_some() },
        "gamepad": pad.as_ref().map(crate::gamepad::RunPad::to_json),
        "log": log_stats.as_ref().map(|r| match r {
            Ok(s) => json!({ "files": s.files.iter().map(|f| f.display().to_string()).collect::<Vec<_>>(), "cycles": s.cycles, "missed": s.missed, "bytes": s.bytes, "fdatasyncs": s.syncs, "slowest_fdatasync_s": s.slowest_sync_s }),
            Err(e) => json!({ "error": e }),
        }),
        "segments": segments,
    });
    if let Some(path) = &opts.summary_json {
        let text = serde_json::to_string_pretty(&summary).map_err(|e| e.to_string())?;
        std::fs::write(path, text + "\n").map_err(|e| format!("{}: cannot write: {e}", path.display()))?;
    }
    if !opts.quiet {
        print!("{}", crate::narrate::run_summary(&summary));
    }
    let pe = &stats.period_error;
    Ok(format!(
        "ran {:.2} s: final state {}, {} fault(s), {} cycles, {} overruns; period error p50 {:.0} µs, p99 {:.0} µs, max {:.0} µs; compute p50 {:.0} µs",
        secs(now_ns()),
        rec.state.name(),
        narrator.faults.len(),
        stats.cycles,
        stats.overruns,
        pe.percentile_us(0.5).unwrap_or(0.0),
        pe.percentile_us(0.99).unwrap_or(0.0),
        pe.max_us(),
        stats.compute.percentile_us(0.5).unwrap_or(0.0)
    ))
}

/// The simulator's truth, sampled by its thread and scored per scenario entry:
/// what a simulated run's summary says of the robot itself. A hardware run has no truth.
#[cfg(feature = "sim")]
struct Score {
    ground: Ground,
    stand_height_m: f64,
    segments: Vec<Segment>,
    fall: FallWatch,
    last: Option<RobotState>,
}

#[cfg(feature = "sim")]
impl Score {
    fn new(world: &crate::scenario::World, stand_height_m: f64) -> Self {
        Score { ground: Ground::tilted(world.slope_deg.unwrap_or(0.0).to_radians()), stand_height_m, segments: Vec::new(), fall: FallWatch::default(), last: None }
    }

    /// A scenario entry begins a segment that lasts until `t1` (from the latest truth: none before its first sample).
    fn entry(&mut self, e: &Entry, t1: f64, last_rec: Option<&CycleRecord>) {
        if let Some(truth) = &self.last {
            self.segments.push(Segment::new(e.t, t1, e.to_json(), truth, &self.ground, last_rec));
        }
    }

    /// The controller's answer to the segment's command.
    fn answer(&mut self, text: String) {
        if let Some(seg) = self.segments.last_mut() {
            seg.command = Some(text);
        }
    }

    /// Every truth sample the simulator's thread has queued.
    fn drain(&mut self, mb: &Mailboxes, model: &quad_kin::RobotModel, last_rec: Option<&CycleRecord>, secs: &impl Fn(u64) -> f64, quiet: bool) {
        while let Some((tt, s)) = mb.truth.pop() {
            if let (Some(seg), Some(rec)) = (self.segments.last_mut(), last_rec) {
                seg.observe(model, &s, &self.ground, rec);
            }
            if let Some(r) = last_rec {
                self.fall.observe(secs(tt), r.state, &s, &self.ground, self.stand_height_m, quiet);
            }
            self.last = Some(s);
        }
    }

    /// The summary's `fell`, `fell_at` and `segments` (no truth, on hardware: null, null, none).
    fn summary(&self) -> (Value, Value, Value) {
        if self.last.is_none() {
            return (Value::Null, Value::Null, Value::Array(Vec::new()));
        }
        (json!(self.fall.fell), json!(self.fall.fell_at), Value::Array(self.segments.iter().map(Segment::to_json).collect()))
    }
}

/// A build without the simulator runs only on hardware, which has no truth to score.
#[cfg(not(feature = "sim"))]
struct Score;

#[cfg(not(feature = "sim"))]
impl Score {
    fn new(_: &crate::scenario::World, _: f64) -> Self {
        Score
    }
    fn entry(&mut self, _: &Entry, _: f64, _: Option<&CycleRecord>) {}
    fn answer(&mut self, _: String) {}
    fn drain(&mut self, _: &Mailboxes, _: &quad_kin::RobotModel, _: Option<&CycleRecord>, _: &impl Fn(u64) -> f64, _: bool) {}
    fn summary(&self) -> (Value, Value, Value) {
        (Value::Null, Value::Null, Value::Array(Vec::new()))
    }
}

/// Tells the loop to end when dropped — also when the main thread unwinds from a
/// panic — so that the loop's final damping frame is always sent.
struct QuitOnDrop(Arc<Mailboxes>);

impl Drop for QuitOnDrop {
    fn drop(&mut self) {
        self.0.quit.store(true, Ordering::Relaxed);
        if std::thread::panicking() {
            // give the loop a few periods to send its stops before the process goes
            std::thread::sleep(std::time::Duration::from_millis(50));
        }
    }
}

/// What the loop's thread returns: its statistics, the set-up notes, and the
/// state bus's (published, failed) counts.
type LoopOutcome = (LoopStats, Vec<String>, (u64, u64));

/// One device per bus of the servo map, in bus order.
pub(crate) fn pair(buses: &[u8], devices: Vec<String>, flag: &str) -> Result<Vec<(u8, String)>, String> {
    if devices.len() != buses.len() || devices.iter().any(|d| d.is_empty()) {
        return Err(format!("{flag}: the servo map has buses {buses:?}; give one device per bus, in that order, comma-separated (got {})", devices.len()));
    }
    Ok(buses.iter().copied().zip(devices).collect())
}

/// The loop: wait for the deadline, one bus exchange, one cycle function,
/// hand the record over, never wait for anyone. Ends with damping for every
/// servo under command (`exit_commands`).
/// `read_imu`: this cycle's IMU sample, if one came (the simulator's queue, the pi3hat's register).
fn rt_loop<T: Transport>(
    mut bus: ServoBus<T>,
    mut ctrl: Controller,
    mb: &Mailboxes,
    period_ns: u64,
    state_bus: &mut Option<crate::ipc::StateBus>,
    mut read_imu: impl FnMut(&mut T) -> Option<ImuInput>,
) -> Result<LoopStats, String> {
    let mut commands = [ServoCommand::Query; SERVOS];
    let mut op = OperatorCommand::default();
    let (mut seen_estop, mut held) = (0u32, None::<OperatorCommand>);
    let mut imu = ImuInput::default();
    let mut ack: Option<DiagAck> = None;
    let mut streak = 0u32;
    let mut line = String::with_capacity(128);
    let map = ctrl.params().map;
    let mut dl = Deadlines::start(period_ns);
    let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| -> Result<(), String> {
        while !mb.quit.load(Ordering::Relaxed) {
            let start = dl.wait();
            // an e-stop is delivered in the first cycle after it was asked, whatever
            // else came: a newer command waits for the next cycle, an older one is dropped
            // mode changes first (in order), then the stream's latest sample; an older
            // sample than the command acted on is stale and dropped
            let popped = held.take().or_else(|| mb.command.pop()).or_else(|| mb.velocity.pop());
            let e = mb.estop_seq.load(Ordering::Acquire);
            if e > seen_estop {
                seen_estop = e;
                held = popped.filter(|c| c.seq > e);
                op = OperatorCommand { seq: e, request: Request::Estop };
            } else if let Some(c) = popped
                && c.seq > op.seq
            {
                op = c;
            }
            // a sample is valid for the cycle it arrives in: a stalled IMU is a missing one
            imu.valid = false;
            if let Some(s) = read_imu(&mut bus.transport) {
                imu = s;
            }
            // replies are due at the bus share of the period from the deadline (not from a
            // late wake-up), on the transport's own clock
            let late = now_ns().saturating_sub(start);
            let window = ((period_ns as f64 * BUS_SHARE) as u64).saturating_sub(late).max(period_ns / 5);
            let reply_deadline = bus.transport.now() + window;
            let bus_t0 = now_ns();
            let report = bus.cycle(&commands, reply_deadline).map_err(|e| format!("the bus refused the controller's commands: {e}"))?;
            let bus_t1 = now_ns();
            let mut input = CycleInput { time_ns: start, command: op, diag_ack: ack.take(), bus_errors: report.bus_errors, overrun_streak: streak, imu, ..Default::default() };
            for (i, h) in bus.health().iter().enumerate() {
                input.servos[i] = ServoInput { fresh: h.fresh, state: h.last.map(|(s, _)| s) };
            }
            let out = ctrl.step(&input);
            let compute_ns = now_ns().saturating_sub(bus_t1);
            commands = out.commands;
            if let Some(req) = out.diag {
                // homing's requests: one per cycle, within this period and the next at most
                let e = map.get(req.servo);
                line.clear();
                let _ = req.write_line(&mut line);
                let budget = (2 * period_ns).min(DIAG_TIMEOUT_NS);
                let ok = quad_can::diagnostic::command(&mut bus.transport, ServoAddress { bus: e.bus, id: e.can_id }, &line, budget).is_ok();
                ack = Some(DiagAck { seq: req.seq, ok });
            }
            mb.records.force_push(out.record);
            // the cycle, complete, to the state bus (and the in-daemon logger): never waits
            let mut f = quad_telemetry::CycleFrame::new(&input, &out);
            let (sent, received) = bus.frames();
            f.tap(sent, received);
            f.timing = quad_telemetry::frame::LoopTiming {
                period_ns,
                wake_late_ns: late,
                bus_ns: bus_t1.saturating_sub(bus_t0),
                compute_ns,
                overruns: dl.stats.overruns,
                replies: report.replies as u32,
                missing: report.missing as u32,
                malformed: report.malformed as u32,
                late: report.late as u32,
                stray: report.stray as u32,
                _pad: 0,
            };
            if let Some(b) = state_bus.as_mut() {
                b.publish(&f);
            }
            if let Some(q) = &mb.frames {
                q.force_push(f);
            }
            streak = dl.end_cycle() as u32;
        }
        Ok(())
    }));
    // whatever happened (an end, an error, a panic): damping for every servo under command
    let last = exit_commands(&commands, ctrl.params().servo.kd_scale);
    let now = bus.transport.now();
    let _ = bus.cycle(&last, now + period_ns);
    match result {
        Ok(Ok(())) => Ok(dl.stats),
        Ok(Err(e)) => Err(e),
        Err(_) => Err("the real-time loop panicked; every servo under command was left damping".into()),
    }
}

/// The loop's last frame: every servo under command (position or damping) is
/// left damping (moteus' mode 12, which keeps no watchdog: it damps on after
/// the daemon is gone, until an operator's stand or stop); the others are only
/// queried, so whatever mode they are in (stopped, a fault, the firmware's
/// timeout damping) stays.
fn exit_commands(last: &[ServoCommand; SERVOS], kd_scale: f64) -> [ServoCommand; SERVOS] {
    last.map(|c| match c {
        ServoCommand::Position(_) | ServoCommand::Damp { .. } => ServoCommand::Damp { kd_scale },
        ServoCommand::Stop | ServoCommand::Query => ServoCommand::Query,
    })
}

#[cfg(feature = "sim")]
/// The simulator's thread: builds the simulated robot, serves one pty per bus,
/// publishes the IMU and the truth, applies pushes and faults.
fn sim_main(
    cfg: &quad_config::RobotConfig,
    params: &ControlParams,
    model: &quad_kin::RobotModel,
    world: &crate::scenario::World,
    buses: &[u8],
    mb: &Mailboxes,
    tx: std::sync::mpsc::Sender<Result<Vec<(u8, String)>, String>>,
) -> Result<(), String> {
    let (mut sim, _net) = build_sim(cfg, params, model, world);
    let mut ptys = Vec::new();
    for _ in buses {
        match Pty::open(None) {
            Ok(p) => ptys.push(p),
            Err(e) => {
                let _ = tx.send(Err(e.to_string()));
                return Err(e.to_string());
            }
        }
    }
    let _ = tx.send(Ok(buses.iter().copied().zip(ptys.iter().map(|p| p.path.display().to_string())).collect()));
    let mut refs: Vec<(Option<u8>, &mut Pty)> = buses.iter().map(|&b| Some(b)).zip(ptys.iter_mut()).collect();
    let mut last_truth = 0u64;
    let mut hook = |sim: &mut quad_sim::sim::Sim| {
        if let Some(s) = sim.imu() {
            let q = s.attitude.quaternion();
            mb.imu.force_push(ImuInput { valid: true, attitude_wxyz: [q.w, q.i, q.j, q.k], rate_rad_s: s.rate_rad_s.into(), accel_mps2: s.accel_mps2.into() });
        }
        let now = now_ns();
        if now.saturating_sub(last_truth) >= TRUTH_EVERY_NS {
            last_truth = now;
            mb.truth.force_push((now, sim.state()));
        }
        while let Some(ev) = mb.sim_events.pop() {
            match ev {
                SimEvent::Push { force, seconds } => sim.world.push(nalgebra::Vector3::from(force), seconds),
                SimEvent::Fault { can_id, kind } => {
                    let Some(m) = sim.mounts.iter().find(|m| m.address.id == can_id).copied() else { continue };
                    let s = sim.servo(m.address).cloned();
                    match (kind, s) {
                        (ServoFaultKind::Silent, Some(s)) => s.borrow_mut().fault.silent = true,
                        (ServoFaultKind::Fault, Some(s)) => s.borrow_mut().fault.fault_code = Some(codes::MOTOR_DRIVER),
                        (ServoFaultKind::Brownout, Some(s)) => s.borrow_mut().fault.supply_v = Some(BROWNOUT_V),
                        (ServoFaultKind::Stuck, _) => sim.world.set_stuck(m.leg, m.joint, true),
                        _ => {}
                    }
                }
            }
        }
    };
    serve_buses(&mut sim, &mut refs, &mb.sim_stop, &mut hook).map(|_| ()).map_err(|e| e.to_string())
}
