//! The daemon's state bus and command channel over iceoryx2, and the two
//! clients that live in `quadd`: the logger process (`quadd log --out`) and
//! `quadd ctl`.
//!
//! The real-time thread only publishes (a loan, a copy, a send; no event
//! notification); safe overflow means a subscriber that stops reading loses
//! its oldest frames and never slows the loop. One cost stays on that thread:
//! iceoryx2's `send` sets up the shared-memory connection of a subscriber that
//! has just attached (an open and an mmap, once per subscriber), so attach
//! loggers and viewers before the robot moves where that matters. Everything an operator sends
//! arrives on the daemon's main thread, which validates and clamps it and
//! hands it to the loop through its lock-free slot.
//!
//! **Arbitration** (one rule for every source — the scenario, IPC clients, and
//! later the gamepad):
//! 1. An e-stop from any source wins: it bypasses the command slot (the loop
//!    reads it first, every cycle), and the controller latches it until `clear`.
//! 2. Mode changes (stand, sit, posture, stop, clear, and a walk's start) are
//!    queued in arrival order (the loop takes one per cycle; a full queue
//!    refuses the newest, keeping room for stops and sits: `inbox::admit`);
//!    each is acknowledged with the controller's own answer. A walk from IPC
//!    starts a stream (3.): `quadd ctl walk` keeps it fresh while it runs.
//! 3. A velocity stream (`quadd ctl drive`, the gamepad) is latest-wins, in a
//!    slot of its own the loop reads after the mode queue: each fresh sample
//!    becomes a walk command, clamped to `teleop.max_velocity`; a mode change
//!    that came after a sample supersedes it. Silent for
//!    `teleop.stream_timeout_s`, an IPC stream is stale: the daemon sends
//!    `stop` (walking ends, standing stays). No motion command from outside
//!    the process holds without a fresh sample; only a scenario (inside the
//!    process) holds a walk.
//! 4. The gamepad (gamepad.rs) sends on the same three paths: B is an e-stop,
//!    its buttons are mode changes, its sticks are a stream — but only while
//!    its deadman (RB) is held, and then it owns the stream: IPC samples are
//!    dropped (counted) until RB is let go, which sends `stop`; so does the
//!    gamepad's loss. A `stop`, `sit` or e-stop from any source holds an IPC
//!    stream off (its samples dropped, counted) until it has been silent for
//!    its timeout or a new walk is asked: a client still streaming never walks
//!    the robot again behind the operator's back. Every `stop` (a stale stream's too) is a mode change. (An e-stop from either source always wins; a `stop` or
//!    `sit` from either is taken in order.)
//!
//! The lockstep run keeps the same paths in `inbox.rs`.
//!
//! Stale resources of a killed process (kill -9) are removed when a node
//! starts (iceoryx2's dead-node cleanup, also run explicitly). The root
//! directory is `--ipc-root` or `QUAD_IPC_ROOT`, else the package's
//! `/run/quad/iceoryx2` where it exists (clients on the robot find the
//! service's without flags), else iceoryx2's `/tmp/iceoryx2`. iceoryx2 keeps
//! its files for their owner: other users reach the daemon's e-stop through
//! `estop_socket.rs`;
//! under systemd give the daemon and the logger the same one (with
//! `PrivateTmp=yes` each unit has its own /tmp, and they would not meet).

use std::path::PathBuf;
use std::time::{Duration, Instant};

use clap::{Args, Subcommand};
use iceoryx2::active_request::ActiveRequest;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::server::Server;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections as _;
use iceoryx2::prelude::*;
use quad_config::Teleop;
use quad_control::{CommandResult, CycleRecord, Gait, PostureRequest, Request};
use quad_telemetry::CycleFrame;
use quad_telemetry::frame::request as code;
use quad_telemetry::ipc::{CYCLE_BUFFER, DriveCommand, MAX_SUBSCRIBERS, ModeRequest, ModeResponse, service};
use quad_telemetry::log::{LogMeta, LogOptions, LogWriter};
use serde_json::json;

use crate::rt::now_ns;

/// Which daemon, and where iceoryx2 keeps its files.
#[derive(Args, Clone, Debug)]
pub struct IpcArgs {
    /// Instance name: the services are `quad/NAME/…` (several daemons, parallel tests).
    #[arg(long, env = "QUAD_INSTANCE", default_value = "quadd", global = true)]
    pub instance: String,
    /// iceoryx2's root directory; the daemon and its clients must agree. Default: the
    /// package's /run/quad/iceoryx2 where it exists (the robot), else iceoryx2's /tmp/iceoryx2.
    #[arg(long, env = "QUAD_IPC_ROOT", global = true)]
    pub ipc_root: Option<PathBuf>,
}

/// iceoryx2's own default root.
pub const DEFAULT_IPC_ROOT: &str = "/tmp/iceoryx2";
/// The package's root (the units' `RuntimeDirectory=quad`): found without flags where it exists.
pub const PACKAGE_IPC_ROOT: &str = "/run/quad/iceoryx2";

pub type CycleService = iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, CycleFrame, ()>;
type BytesService = iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, [u8], ()>;
type DriveService = iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, DriveCommand, ()>;
type ModeService = iceoryx2::service::port_factory::request_response::PortFactory<ipc::Service, ModeRequest, (), ModeResponse, ()>;

impl IpcArgs {
    fn check(&self) -> Result<(), String> {
        let ok = !self.instance.is_empty() && self.instance.len() <= 64 && self.instance.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_');
        if ok { Ok(()) } else { Err(format!("--instance `{}`: use 1–64 letters, digits, `-` or `_`", self.instance)) }
    }

    /// The root this process uses: the one named, else the package's where it exists.
    pub fn root(&self) -> Option<PathBuf> {
        self.ipc_root.clone().or_else(|| std::path::Path::new(PACKAGE_IPC_ROOT).is_dir().then(|| PathBuf::from(PACKAGE_IPC_ROOT)))
    }

    /// The operators' e-stop socket of this instance (estop_socket.rs).
    pub fn estop_socket(&self) -> PathBuf {
        crate::estop_socket::path(self.root().as_deref(), &self.instance)
    }

    fn config(&self) -> Result<Config, String> {
        let mut c = Config::default();
        if let Some(root) = &self.root() {
            let s = root.to_str().filter(|s| s.starts_with('/')).ok_or_else(|| format!("--ipc-root {}: must be an absolute UTF-8 path", root.display()))?;
            let p = Path::new(s.as_bytes()).map_err(|e| format!("--ipc-root {s}: {e:?}"))?;
            c.global.set_root_path(&p);
        }
        Ok(c)
    }

    /// A node of this process (ports are per thread: one node per thread that uses them).
    pub fn node(&self, name: &str) -> Result<Node<ipc::Service>, String> {
        self.check()?;
        set_log_level_from_env_or(LogLevel::Error);
        let config = self.config()?;
        // a killed daemon or client leaves its node behind: remove it before it is in the way
        let _ = Node::<ipc::Service>::list(&config, |state| {
            if let NodeState::Dead(view) = state {
                let _ = view.try_remove_stale_resources();
            }
            CallbackProgression::Continue
        });
        let name = NodeName::new(name).map_err(|e| format!("node name {name}: {e:?}"))?;
        NodeBuilder::new().name(&name).config(&config).signal_handling_mode(SignalHandlingMode::Disabled).create::<ipc::Service>().map_err(|e| format!("iceoryx2: cannot create a node: {e:?}"))
    }

    fn name(&self, what: &str) -> Result<ServiceName, String> {
        let s = service(&self.instance, what);
        ServiceName::new(&s).map_err(|e| format!("service name {s}: {e:?}"))
    }

    /// The cycle frames: same settings at every end (iceoryx2 refuses to open a service whose settings differ).
    pub fn cycle_service(&self, node: &Node<ipc::Service>, create: bool) -> Result<CycleService, String> {
        let b = node
            .service_builder(&self.name("cycle")?)
            .publish_subscribe::<CycleFrame>()
            .enable_safe_overflow(true)
            .max_publishers(1)
            .max_subscribers(MAX_SUBSCRIBERS)
            .subscriber_max_buffer_size(CYCLE_BUFFER)
            .history_size(0);
        if create { b.open_or_create().map_err(|e| self.open_error("cycle", e)) } else { b.open().map_err(|e| self.open_error("cycle", e)) }
    }

    fn describe_service(&self, node: &Node<ipc::Service>, create: bool) -> Result<BytesService, String> {
        let b = node
            .service_builder(&self.name("describe")?)
            .publish_subscribe::<[u8]>()
            .enable_safe_overflow(true)
            .max_publishers(1)
            .max_subscribers(MAX_SUBSCRIBERS)
            .subscriber_max_buffer_size(1)
            .history_size(1);
        if create { b.open_or_create().map_err(|e| self.open_error("describe", e)) } else { b.open().map_err(|e| self.open_error("describe", e)) }
    }

    fn drive_service(&self, node: &Node<ipc::Service>) -> Result<DriveService, String> {
        node.service_builder(&self.name("drive")?)
            .publish_subscribe::<DriveCommand>()
            .enable_safe_overflow(true)
            .max_publishers(8)
            .max_subscribers(2)
            .subscriber_max_buffer_size(1)
            .history_size(0)
            .open_or_create()
            .map_err(|e| self.open_error("drive", e))
    }

    fn mode_service(&self, node: &Node<ipc::Service>, create: bool) -> Result<ModeService, String> {
        let b = node.service_builder(&self.name("mode")?).request_response::<ModeRequest, ModeResponse>().max_servers(1).max_clients(16).max_active_requests_per_client(4);
        if create { b.open_or_create().map_err(|e| self.open_error("mode", e)) } else { b.open().map_err(|e| self.open_error("mode", e)) }
    }

    fn open_error(&self, what: &str, e: impl std::fmt::Debug) -> String {
        let e = format!("{e:?}");
        if e.contains("DoesNotExist") {
            format!("no quadd instance `{}` is running (no service {})", self.instance, service(&self.instance, what))
        } else {
            format!("iceoryx2 service {}: {e}", service(&self.instance, what))
        }
    }
}

/// The real-time thread's publisher of cycle frames (created on that thread).
pub struct StateBus {
    _node: Node<ipc::Service>,
    _service: CycleService,
    publisher: Publisher<ipc::Service, CycleFrame, ()>,
    pub published: u64,
    pub failures: u64,
}

impl StateBus {
    pub fn open(args: &IpcArgs) -> Result<StateBus, String> {
        let node = args.node("quadd-rt")?;
        let service = args.cycle_service(&node, true)?;
        let publisher = service.publisher_builder().create().map_err(|e| format!("iceoryx2: the cycle publisher: {e:?} (is another daemon running as instance `{}`?)", args.instance))?;
        Ok(StateBus { _node: node, _service: service, publisher, published: 0, failures: 0 })
    }

    /// Publishes one frame; never waits (safe overflow), never fails the loop.
    pub fn publish(&mut self, f: &CycleFrame) {
        match self.publisher.loan_uninit() {
            Ok(s) => match s.write_payload(*f).send() {
                Ok(_) => self.published += 1,
                Err(_) => self.failures += 1,
            },
            Err(_) => self.failures += 1,
        }
    }
}

/// What a finished request is answered with.
fn response_for(seq: u32, r: &CommandResult) -> ModeResponse {
    match r {
        CommandResult::Accepted => ModeResponse::new(seq, true, "accepted"),
        CommandResult::Clamped { velocity: v } => ModeResponse::new(seq, true, &format!("accepted, clamped to the limits: [{:.3}, {:.3}, {:.3}]", v[0], v[1], v[2])),
        CommandResult::Refused(why) => ModeResponse::new(seq, false, &format!("refused: {why}")),
    }
}

type Active = ActiveRequest<ipc::Service, ModeRequest, (), ModeResponse, ()>;

/// The daemon's main-thread side: describes the run, serves mode requests,
/// follows velocity streams, answers with the controller's results.
pub struct Hub {
    _node: Node<ipc::Service>,
    _describe: BytesService,
    describe_pub: Publisher<ipc::Service, [u8], ()>,
    _mode: ModeService,
    server: Server<ipc::Service, ModeRequest, (), ModeResponse, ()>,
    _drive: DriveService,
    drive_sub: Subscriber<ipc::Service, DriveCommand, ()>,
    teleop: Teleop,
    /// Requests waiting for the loop's answer: sequence, the request, whether a walk, since when.
    pending: Vec<(u32, Active, bool, Instant)>,
    drive_active: bool,
    /// A stop, sit or e-stop from any source came after the stream's samples:
    /// they are dropped until the stream has been silent for its timeout (or a
    /// new walk is asked), so a client still streaming cannot undo it.
    stream_held: bool,
    last_held_rx: Option<Instant>,
    /// When the last accepted stream sample arrived (staleness is measured on
    /// the daemon's clock: a sender's stamp only rejects samples already old).
    last_drive_rx: Option<Instant>,
    last_update: Instant,
    pub received: u64,
    /// Stream samples dropped: the gamepad's deadman held the stream, or a stop held it off.
    pub drive_ignored: u64,
}

impl Hub {
    pub fn open(args: &IpcArgs, meta: &LogMeta, teleop: Teleop) -> Result<Hub, String> {
        let node = args.node("quadd")?;
        let describe = args.describe_service(&node, true)?;
        let text = meta_json(meta).to_string();
        let describe_pub = describe.publisher_builder().initial_max_slice_len(text.len()).create().map_err(|e| format!("iceoryx2: describe publisher: {e:?}"))?;
        let s = describe_pub.loan_slice_uninit(text.len()).map_err(|e| format!("iceoryx2: {e:?}"))?;
        s.write_from_slice(text.as_bytes()).send().map_err(|e| format!("iceoryx2: {e:?}"))?;
        let mode = args.mode_service(&node, true)?;
        let server = mode.server_builder().create().map_err(|e| format!("iceoryx2: the mode server: {e:?} (is another daemon running as instance `{}`?)", args.instance))?;
        let drive = args.drive_service(&node)?;
        let drive_sub = drive.subscriber_builder().buffer_size(1).create().map_err(|e| format!("iceoryx2: drive subscriber: {e:?}"))?;
        Ok(Hub {
            _node: node,
            _describe: describe,
            describe_pub,
            _mode: mode,
            server,
            _drive: drive,
            drive_sub,
            teleop,
            pending: Vec::new(),
            drive_active: false,
            stream_held: false,
            last_held_rx: None,
            last_drive_rx: None,
            last_update: Instant::now(),
            received: 0,
            drive_ignored: 0,
        })
    }

    /// Takes what arrived and hands each accepted request to `next_seq`, which
    /// sends it to the loop and returns its sequence number (its flag: the
    /// request comes from the velocity stream, latest-wins, not a mode change). While `stopping`
    /// (the daemon sits down to end) only e-stops are taken. While `pad_driving`
    /// (the gamepad's deadman is held) the gamepad owns the velocity stream and
    /// IPC samples are dropped.
    pub fn poll(&mut self, stopping: bool, pad_driving: bool, mut next_seq: impl FnMut(Request, bool) -> Result<u32, crate::inbox::QueueFull>) {
        if self.last_update.elapsed() > Duration::from_millis(20) {
            // late subscribers of the description get its history sample
            let _ = self.describe_pub.update_connections();
            self.last_update = Instant::now();
        }
        while let Ok(Some(active)) = self.server.receive() {
            self.received += 1;
            match validate(&active, &self.teleop) {
                Ok(request) if stopping && !matches!(request, Request::Estop) => {
                    let _ = active.send_copy(ModeResponse::new(0, false, &format!("refused: the daemon is stopping (sitting down); only an e-stop is taken, not `{}`", request.name())));
                }
                Ok(request) => {
                    let seq = match next_seq(request, false) {
                        Ok(seq) => seq,
                        Err(full) => {
                            let _ = active.send_copy(ModeResponse::new(0, false, &full.to_string()));
                            continue;
                        }
                    };
                    match request {
                        Request::Stop | Request::Sit | Request::Estop => self.hold_off_stream(),
                        // a new walk opens the stream again
                        Request::Walk { .. } => self.stream_held = false,
                        _ => {}
                    }
                    if matches!(request, Request::Estop) {
                        // the e-stop is taken by the loop every cycle: answer now
                        let _ = active.send_copy(ModeResponse::new(seq, true, "accepted: e-stop"));
                    } else {
                        // (a walk's stream clock starts when the walk is accepted: `on_record`)
                        self.pending.push((seq, active, matches!(request, Request::Walk { .. }), Instant::now()));
                    }
                }
                Err(why) => {
                    let _ = active.send_copy(ModeResponse::new(0, false, &format!("refused: {why}")));
                }
            }
        }
        // the velocity stream: the latest sample, if fresh
        let mut latest = None;
        while let Ok(Some(s)) = self.drive_sub.receive() {
            latest = Some(*s);
        }
        let now = now_ns();
        let timeout_ns = (self.teleop.stream_timeout_s * 1e9) as u64;
        if pad_driving {
            // the gamepad's stream replaces this one; its end is the gamepad's to send
            self.drive_ignored += latest.is_some() as u64;
            self.drive_active = false;
            latest = None;
        }
        if self.stream_held {
            if latest.is_some() {
                self.drive_ignored += 1;
                self.last_held_rx = Some(Instant::now());
                latest = None;
            } else if self.last_held_rx.is_none_or(|t| t.elapsed().as_secs_f64() >= self.teleop.stream_timeout_s) {
                self.stream_held = false;
            }
        }
        if let Some(d) = latest
            && !stopping
        {
            // a sample already stale, stamped in the future (another clock), or not finite is dropped
            let fresh = now.saturating_sub(d.stamp_ns) < timeout_ns && d.stamp_ns <= now + 1_000_000;
            if fresh && d.velocity.iter().all(|v| v.is_finite()) {
                let gait = if d.gait == 1 { Gait::Crawl } else { Gait::Trot };
                let _ = next_seq(Request::Walk { gait, velocity: clamp(d.velocity, &self.teleop) }, true);
                self.drive_active = true;
                self.last_drive_rx = Some(Instant::now());
            }
        }
        if self.drive_active && self.last_drive_rx.is_none_or(|t| t.elapsed().as_secs_f64() >= self.teleop.stream_timeout_s) {
            // a mode change: queued in order, never superseded by a later sample
            // (with no room for it yet, asked again next poll)
            self.drive_active = !stopping && next_seq(Request::Stop, false).is_err();
        }
        // unanswered for too long
        self.pending.retain(|(seq, active, _, at)| {
            if at.elapsed() > Duration::from_secs(2) {
                let _ = active.send_copy(ModeResponse::new(*seq, false, "no answer from the control loop within 2 s"));
                false
            } else {
                true
            }
        });
    }

    /// Answers the requests this record settles.
    pub fn on_record(&mut self, rec: &CycleRecord) {
        let mut walk_accepted = false;
        self.pending.retain(|(seq, active, walk, _)| {
            if rec.command_seq == *seq
                && let Some(r) = &rec.command_result
            {
                let _ = active.send_copy(response_for(*seq, r));
                walk_accepted |= *walk && r.accepted();
                return false;
            }
            if rec.command_seq > *seq {
                let _ = active.send_copy(ModeResponse::new(*seq, false, "superseded: a later command replaced it before the loop took it"));
                return false;
            }
            true
        });
        if walk_accepted {
            // every walk from outside the process is a stream: it expires unless its
            // client keeps it fresh (a dropped link stops the robot)
            self.drive_active = true;
            self.last_drive_rx = Some(Instant::now());
        }
    }

    /// A stop, sit or e-stop was sent (from any source): the stream is held off
    /// until it has been silent for its timeout, or a new walk is asked.
    pub fn hold_off_stream(&mut self) {
        self.stream_held = true;
        self.last_held_rx = Some(Instant::now());
        self.drive_active = false;
    }

    /// Answers what is still pending (the run is ending).
    pub fn close(&mut self) {
        for (seq, active, _, _) in self.pending.drain(..) {
            let _ = active.send_copy(ModeResponse::new(seq, false, "the daemon is stopping"));
        }
    }
}

fn clamp(v: [f64; 3], t: &Teleop) -> [f64; 3] {
    std::array::from_fn(|k| v[k].clamp(-t.max_velocity[k], t.max_velocity[k]))
}

/// A request's values checked (every number finite), velocities clamped.
fn validate(r: &ModeRequest, t: &Teleop) -> Result<Request, String> {
    let v = r.values;
    let names = ["first", "second", "third", "fourth"];
    for (k, x) in v.iter().enumerate() {
        if !x.is_finite() {
            return Err(format!("the {} value ({x}) is not a finite number", names[k]));
        }
    }
    let p = |k: usize| (r.present & (1 << k) != 0).then_some(v[k]);
    Ok(match r.kind {
        code::STAND => Request::Stand,
        code::SIT => Request::Sit,
        code::POSTURE => {
            if r.present == 0 {
                return Err("a posture needs at least one of height, roll, pitch, yaw".into());
            }
            Request::Posture(PostureRequest { height_m: p(0), roll_rad: p(1), pitch_rad: p(2), yaw_rad: p(3) })
        }
        code::WALK => Request::Walk { gait: if r.gait == 1 { Gait::Crawl } else { Gait::Trot }, velocity: clamp([v[0], v[1], v[2]], t) },
        code::STOP => Request::Stop,
        code::ESTOP => Request::Estop,
        code::CLEAR => Request::Clear,
        code::HOME => Request::Home,
        k => return Err(format!("unknown request kind {k}")),
    })
}

fn meta_json(m: &LogMeta) -> serde_json::Value {
    json!({
        "config_text": m.config_text,
        "urdf_text": m.urdf_text,
        "joint_names": m.joint_names,
        "rate_hz": m.rate_hz,
        "source": m.source,
        "period_s_bits": format!("{:016x}", m.period_s.to_bits()),
        "imu_available": m.imu_available,
    })
}

fn meta_from_json(v: &serde_json::Value) -> Option<LogMeta> {
    let s = |k: &str| v[k].as_str().map(str::to_string);
    let names: Vec<String> = v["joint_names"].as_array()?.iter().filter_map(|n| n.as_str().map(str::to_string)).collect();
    Some(LogMeta {
        config_text: s("config_text")?,
        urdf_text: s("urdf_text")?,
        joint_names: names.try_into().ok()?,
        rate_hz: v["rate_hz"].as_f64()?,
        source: s("source")?,
        period_s: f64::from_bits(u64::from_str_radix(&s("period_s_bits")?, 16).ok()?),
        imu_available: v["imu_available"].as_bool()?,
    })
}

/// SIGINT or SIGTERM seen by a client.
static STOP: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);
extern "C" fn on_stop(_: libc::c_int) {
    STOP.store(true, std::sync::atomic::Ordering::Relaxed);
}
fn catch_signals() {
    // SAFETY: the handler only stores to an atomic.
    unsafe {
        libc::signal(libc::SIGINT, on_stop as *const () as libc::sighandler_t);
        libc::signal(libc::SIGTERM, on_stop as *const () as libc::sighandler_t);
    }
}

/// The live view (`--live ADDR`), where this quadd was built with it.
fn start_live(addr: &str) -> Result<Box<dyn quad_telemetry::log::Mirror>, String> {
    #[cfg(feature = "live")]
    {
        let (view, port) = crate::live::LiveView::start(addr)?;
        let host = addr.rsplit_once(':').map_or(addr, |(h, _)| h);
        eprintln!("quadd log: live view on ws://{host}:{port} (Foxglove: Open connection → Foxglove WebSocket)");
        Ok(Box::new(view))
    }
    #[cfg(not(feature = "live"))]
    {
        Err(format!("--live {addr}: this quadd was built without the live view (cargo build --release -p quadd --features live)"))
    }
}

/// `quadd log --out FILE` / `--live ADDR`: the logger as its own process,
/// subscribed to the state bus, writing a file, serving the live view, or both.
pub fn run_logger(args: &IpcArgs, out: Option<quad_telemetry::log::LogTarget>, live: Option<&str>, opts: LogOptions, duration_s: Option<f64>, wait_s: f64) -> Result<String, String> {
    if out.is_none() && live.is_none() {
        return Err("quadd log: give --out FILE or --dir DIR, --live ADDR, or both".into());
    }
    if let Some(quad_telemetry::log::LogTarget::Directory { dir, .. }) = &out {
        std::fs::create_dir_all(dir).map_err(|e| format!("{}: cannot create the recording directory: {e}", dir.display()))?;
    }
    catch_signals();
    // the port first: a bad address fails before any waiting
    let mirror = live.map(start_live).transpose()?;
    let node = args.node("quadd-log")?;
    let t0 = Instant::now();
    // the daemon may still be starting: wait for its services
    let (cycles, describe) = loop {
        match (args.cycle_service(&node, false), args.describe_service(&node, false)) {
            (Ok(c), Ok(d)) => break (c, d),
            (Err(e), _) | (_, Err(e)) if t0.elapsed().as_secs_f64() >= wait_s || STOP.load(std::sync::atomic::Ordering::Relaxed) => return Err(format!("{e} (waited {wait_s} s)")),
            _ => std::thread::sleep(Duration::from_millis(20)),
        }
    };
    let sub = cycles.subscriber_builder().buffer_size(CYCLE_BUFFER).create().map_err(|e| format!("iceoryx2: cycle subscriber: {e:?}"))?;
    let dsub = describe.subscriber_builder().create().map_err(|e| format!("iceoryx2: describe subscriber: {e:?}"))?;
    let meta = loop {
        if let Ok(Some(s)) = dsub.receive() {
            let v: serde_json::Value = serde_json::from_slice(s.payload()).map_err(|e| format!("the daemon's description: {e}"))?;
            break meta_from_json(&v).ok_or("the daemon's description lacks fields (a different quadd version?)")?;
        }
        if t0.elapsed().as_secs_f64() >= wait_s + 2.0 {
            return Err(format!("instance `{}` did not describe itself within {} s", args.instance, wait_s + 2.0));
        }
        std::thread::sleep(Duration::from_millis(10));
    };
    let mut w = match (out, mirror) {
        (Some(out), m) => {
            let w = LogWriter::create_in(out, meta, opts).map_err(|e| e.to_string())?;
            eprintln!("quadd log: recording instance `{}` into {}", args.instance, w.current_file().map_or("?".into(), |p| p.display().to_string()));
            match m {
                Some(m) => w.with_mirror(m),
                None => w,
            }
        }
        (None, Some(m)) => LogWriter::mirror_only(meta, opts, m),
        (None, None) => unreachable!("checked above"),
    };
    let started = Instant::now();
    let mut last_frame = Instant::now();
    let mut frames = 0u64;
    loop {
        let mut any = false;
        while let Ok(Some(s)) = sub.receive() {
            w.cycle(&s).map_err(|e| e.to_string())?;
            frames += 1;
            any = true;
        }
        if any {
            last_frame = Instant::now();
        } else {
            w.flush_if_due().map_err(|e| e.to_string())?;
            // the daemon gone: no publisher and nothing for a second
            if last_frame.elapsed() > Duration::from_secs(1) && cycles.dynamic_config().number_of_publishers() == 0 {
                break;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        if STOP.load(std::sync::atomic::Ordering::Relaxed) || duration_s.is_some_and(|d| started.elapsed().as_secs_f64() >= d) {
            break;
        }
    }
    let stats = w.finish().map_err(|e| e.to_string())?;
    Ok(format!(
        "quadd log: {} cycles in {} file(s), {} missed (the subscriber fell behind), {} bytes; frames received {frames}; {} fdatasyncs, the slowest {:.1} ms",
        stats.cycles,
        stats.files.len(),
        stats.missed,
        stats.bytes,
        stats.syncs,
        1e3 * stats.slowest_sync_s
    ))
}

#[derive(Subcommand, Debug)]
pub enum CtlCommand {
    /// Home if needed and stand up.
    Stand,
    /// Sit down, then stop the servos.
    Sit,
    /// Walk with a gait at a velocity for as long as this runs (until Ctrl-C or
    /// `--for`): GAIT trot|crawl, VX VY (m/s), WZ (rad/s). The walk is a stream
    /// this command keeps fresh: when it ends or dies (a dropped SSH link), the
    /// daemon stops the walk after `teleop.stream_timeout_s` and stands.
    Walk {
        gait: String,
        #[arg(allow_hyphen_values = true)]
        vx: f64,
        #[arg(allow_hyphen_values = true)]
        vy: f64,
        #[arg(allow_hyphen_values = true)]
        wz: f64,
        /// Walk this long, s (default: until Ctrl-C).
        #[arg(long = "for")]
        for_s: Option<f64>,
        /// Samples per second that keep the walk fresh.
        #[arg(long, default_value_t = 50.0)]
        rate: f64,
    },
    /// Stream a velocity for a while (stale when it ends: walking stops).
    Drive {
        #[arg(allow_hyphen_values = true)]
        vx: f64,
        #[arg(allow_hyphen_values = true)]
        vy: f64,
        #[arg(allow_hyphen_values = true)]
        wz: f64,
        /// How long to stream, s.
        #[arg(long, default_value_t = 1.0)]
        seconds: f64,
        /// Samples per second.
        #[arg(long, default_value_t = 50.0)]
        rate: f64,
        #[arg(long, default_value = "trot")]
        gait: String,
    },
    /// End walking and stand.
    Stop,
    /// Change the posture: any of height (m), roll, pitch, yaw (rad).
    Posture {
        #[arg(long, allow_hyphen_values = true)]
        height: Option<f64>,
        #[arg(long, allow_hyphen_values = true)]
        roll: Option<f64>,
        #[arg(long, allow_hyphen_values = true)]
        pitch: Option<f64>,
        #[arg(long, allow_hyphen_values = true)]
        yaw: Option<f64>,
    },
    /// Emergency stop: damping at once, latched until `clear`.
    Estop,
    /// Leave fault or e-stop for idle.
    Clear,
    /// Home (again) and hold the resting pose; `sit` then stops the servos.
    Home,
}

fn gait_code(g: &str) -> Result<u8, String> {
    match g {
        "trot" => Ok(0),
        "crawl" => Ok(1),
        _ => Err(format!("gait `{g}`: trot or crawl")),
    }
}

/// Publishes one velocity sample `rate` times a second for `seconds` (or until
/// Ctrl-C); returns how many and over how long.
fn stream_velocity(args: &IpcArgs, node: &Node<ipc::Service>, v: [f64; 3], gait: u8, seconds: f64, rate: f64) -> Result<(u64, f64), String> {
    let svc = args.drive_service(node)?;
    let publisher = svc.publisher_builder().create().map_err(|e| format!("iceoryx2: drive publisher: {e:?}"))?;
    catch_signals();
    let t0 = Instant::now();
    let mut n = 0u64;
    while t0.elapsed().as_secs_f64() < seconds && !STOP.load(std::sync::atomic::Ordering::Relaxed) {
        let d = DriveCommand { stamp_ns: now_ns(), velocity: v, gait, _pad: [0; 7] };
        publisher.send_copy(d).map_err(|e| format!("iceoryx2: {e:?}"))?;
        n += 1;
        std::thread::sleep(Duration::from_secs_f64(1.0 / rate));
    }
    Ok((n, t0.elapsed().as_secs_f64()))
}

/// `quadd ctl …`: one request, the daemon's answer printed; exit status 1 when refused.
/// An e-stop that cannot reach the daemon over iceoryx2 (another user's daemon:
/// its files are its own) goes over the operators' e-stop socket.
pub fn run_ctl(args: &IpcArgs, cmd: &CtlCommand, json_out: bool) -> Result<(String, bool), String> {
    let r = ctl_over_iceoryx2(args, cmd, json_out);
    match (cmd, r) {
        (CtlCommand::Estop, Err(e)) => match crate::estop_socket::send_estop(&args.estop_socket()) {
            Ok(answer) => {
                let ok = answer.starts_with("accepted");
                Ok((if json_out { json!({"accepted": ok, "answer": answer}).to_string() } else { answer }, ok))
            }
            Err(e2) => Err(format!("{e}; and the e-stop socket: {e2}")),
        },
        (_, Err(e)) if e.contains("InsufficientPermissions") || e.contains("ermission") || e.contains("cannot create a node") => Err(format!(
            "{e}: the daemon's IPC belongs to its own user — run `sudo -u quad quadd ctl …` (the package lets the `quad-operators` group); `quadd ctl estop` works from any operator's login"
        )),
        (_, r) => r,
    }
}

fn ctl_over_iceoryx2(args: &IpcArgs, cmd: &CtlCommand, json_out: bool) -> Result<(String, bool), String> {
    let node = args.node("quadd-ctl")?;
    if let CtlCommand::Drive { vx, vy, wz, seconds, rate, gait } = cmd {
        let v = [*vx, *vy, *wz];
        if v.iter().any(|x| !x.is_finite()) || !(seconds.is_finite() && *seconds > 0.0 && *seconds <= 3600.0) || !(rate.is_finite() && *rate >= 1.0 && *rate <= 1000.0) {
            return Err("drive: VX VY WZ must be finite, --seconds in (0, 3600], --rate in [1, 1000]".into());
        }
        let gait = gait_code(gait)?;
        // the daemon must be there (its mode service says so)
        args.mode_service(&node, false)?;
        let (n, s) = stream_velocity(args, &node, v, gait, *seconds, *rate)?;
        return Ok((format!("streamed {n} velocity samples over {s:.2} s; the stream is now stale: the daemon stops walking"), true));
    }
    // (at least 10 samples a second: the daemon's stream timeout is 0.3 s)
    if let CtlCommand::Walk { for_s, rate, .. } = cmd
        && !(for_s.is_none_or(|s| s.is_finite() && s > 0.0) && rate.is_finite() && (10.0..=1000.0).contains(rate))
    {
        return Err("walk: --for must be a positive number of seconds, --rate in [10, 1000]".into());
    }
    let mut r = ModeRequest::default();
    match cmd {
        CtlCommand::Stand => r.kind = code::STAND,
        CtlCommand::Sit => r.kind = code::SIT,
        CtlCommand::Stop => r.kind = code::STOP,
        CtlCommand::Estop => r.kind = code::ESTOP,
        CtlCommand::Clear => r.kind = code::CLEAR,
        CtlCommand::Home => r.kind = code::HOME,
        CtlCommand::Walk { gait, vx, vy, wz, .. } => {
            r.kind = code::WALK;
            r.gait = gait_code(gait)?;
            r.values = [*vx, *vy, *wz, 0.0];
        }
        CtlCommand::Posture { height, roll, pitch, yaw } => {
            r.kind = code::POSTURE;
            for (k, v) in [height, roll, pitch, yaw].into_iter().enumerate() {
                if let Some(x) = v {
                    r.values[k] = *x;
                    r.present |= 1 << k;
                }
            }
        }
        CtlCommand::Drive { .. } => unreachable!("handled above"),
    }
    let svc = args.mode_service(&node, false)?;
    let client = svc.client_builder().create().map_err(|e| format!("iceoryx2: client: {e:?}"))?;
    let pending = client.send_copy(r).map_err(|e| format!("iceoryx2: sending the request: {e:?}"))?;
    let t0 = Instant::now();
    loop {
        if let Ok(Some(resp)) = pending.receive() {
            let ok = resp.accepted == 1;
            let mut text = if json_out { json!({"accepted": ok, "seq": resp.seq, "answer": resp.text()}).to_string() } else { resp.text().to_string() };
            // a walk lasts while this process keeps it fresh (the daemon started its stream's clock)
            if let (true, CtlCommand::Walk { for_s, rate, .. }) = (ok, cmd) {
                if !json_out {
                    println!("{text}");
                    println!("walking while this runs ({}); then the daemon stops the walk", for_s.map_or("Ctrl-C to stop".to_string(), |s| format!("for {s} s")));
                }
                let (n, s) = stream_velocity(args, &node, [r.values[0], r.values[1], r.values[2]], r.gait, for_s.unwrap_or(f64::INFINITY), *rate)?;
                let end = format!("kept the walk fresh with {n} samples over {s:.2} s; the stream is now stale: the daemon stops walking");
                text = if json_out { json!({"accepted": ok, "seq": resp.seq, "answer": resp.text(), "streamed": n, "seconds": s}).to_string() } else { end };
            }
            return Ok((text, ok));
        }
        if t0.elapsed() > Duration::from_secs(5) {
            return Err(format!("no answer from instance `{}` within 5 s", args.instance));
        }
        std::thread::sleep(Duration::from_millis(2));
    }
}

/// One frame as `quadd top` shows it (and `--once --json` prints it).
fn digest(inst: &str, f: &CycleFrame, missed: u64) -> serde_json::Value {
    use quad_telemetry::frame::{state_of, step_of};
    let r = &f.output.record;
    let fin = |v: f64| if v.is_finite() { json!(v) } else { serde_json::Value::Null };
    json!({
        "instance": inst,
        "cycle": f.cycle,
        "time_s": f.input.time_ns as f64 * 1e-9,
        "state": state_of(r.state).map_or("?", |s| s.name()),
        "step": step_of(r.step).name(),
        "homed": r.homed == 1,
        "fault": r.fault_kind(),
        "height_m": fin(r.est_height_m),
        "rpy_rad": r.est_rpy_rad.map(fin),
        "static_margin_m": fin(r.static_margin_m),
        "margin_k": fin(r.margin_k),
        "battery_v": fin(r.est_battery_v),
        "loop": { "period_us": f.timing.period_ns as f64 * 1e-3, "wake_late_us": f.timing.wake_late_ns as f64 * 1e-3, "bus_us": f.timing.bus_ns as f64 * 1e-3, "compute_us": f.timing.compute_ns as f64 * 1e-3, "overruns": f.timing.overruns },
        "missed_by_this_view": missed,
        "servos": (0..quad_config::SERVOS).map(|i| {
            let s = &f.input.servos[i];
            json!({ "index": i, "fresh": s.fresh == 1, "mode": s.mode, "fault": s.fault, "position_rad": fin(s.position_rad), "q_cmd_rad": fin(r.q_cmd_rad[i]), "torque_nm": fin(s.torque_nm), "temperature_c": fin(s.temperature_c) })
        }).collect::<Vec<_>>(),
    })
}

fn screen(d: &serde_json::Value) -> String {
    let g = |v: &serde_json::Value| v.as_f64().map_or("  —".to_string(), |x| format!("{x:7.3}"));
    let mut s = format!(
        "quadd top — instance {}   cycle {}   t {:.2} s\x1b[K\nstate {} {}   homed {}   fault {}\x1b[K\nheight {} m   rpy {} {} {} rad   margin {} m   K {}   battery {} V\x1b[K\nloop: late {:.0} µs, bus {:.0} µs, compute {:.0} µs, overruns {}   (frames this view missed: {})\x1b[K\n\x1b[K\n servo   fresh mode fault   pos rad   cmd rad    τ N·m   temp °C\x1b[K\n",
        d["instance"].as_str().unwrap_or(""),
        d["cycle"],
        d["time_s"].as_f64().unwrap_or(0.0),
        d["state"].as_str().unwrap_or(""),
        d["step"].as_str().unwrap_or(""),
        d["homed"],
        d["fault"].as_str().unwrap_or("none"),
        g(&d["height_m"]),
        g(&d["rpy_rad"][0]),
        g(&d["rpy_rad"][1]),
        g(&d["rpy_rad"][2]),
        g(&d["static_margin_m"]),
        g(&d["margin_k"]),
        g(&d["battery_v"]),
        d["loop"]["wake_late_us"].as_f64().unwrap_or(0.0),
        d["loop"]["bus_us"].as_f64().unwrap_or(0.0),
        d["loop"]["compute_us"].as_f64().unwrap_or(0.0),
        d["loop"]["overruns"],
        d["missed_by_this_view"],
    );
    for sv in d["servos"].as_array().into_iter().flatten() {
        s += &format!(
            "  {:>2}     {}   {:>3}  {:>4}  {}  {}  {}  {}\x1b[K\n",
            sv["index"],
            if sv["fresh"] == true { "yes" } else { " NO" },
            sv["mode"],
            sv["fault"],
            g(&sv["position_rad"]),
            g(&sv["q_cmd_rad"]),
            g(&sv["torque_nm"]),
            g(&sv["temperature_c"])
        );
    }
    s
}

/// `quadd top`: the daemon's live state in the terminal, redrawn in place
/// (cursor home, each line cleared: no flicker) ten times a second; `--once`
/// prints one frame (`--json` as JSON) and exits.
pub fn run_top(args: &IpcArgs, once: bool, json_out: bool, wait_s: f64) -> Result<(String, bool), String> {
    use std::io::Write as _;
    catch_signals();
    let node = args.node("quadd-top")?;
    let t0 = Instant::now();
    let svc = loop {
        match args.cycle_service(&node, false) {
            Ok(s) => break s,
            Err(e) if t0.elapsed().as_secs_f64() >= wait_s => return Err(format!("{e} (waited {wait_s} s)")),
            Err(_) => std::thread::sleep(Duration::from_millis(20)),
        }
    };
    let sub = svc.subscriber_builder().buffer_size(16).create().map_err(|e| format!("iceoryx2: subscriber: {e:?}"))?;
    let (mut last, mut missed, mut drawn, mut last_frame) = (None::<CycleFrame>, 0u64, Instant::now() - Duration::from_secs(1), Instant::now());
    if !once {
        print!("\x1b[2J");
    }
    loop {
        while let Ok(Some(s)) = sub.receive() {
            if let Some(p) = &last {
                missed = missed.saturating_add(s.cycle.saturating_sub(p.cycle.saturating_add(1)));
            }
            last = Some(*s);
            last_frame = Instant::now();
        }
        if let Some(f) = &last {
            if once {
                let d = digest(&args.instance, f, 0);
                return Ok((if json_out { serde_json::to_string_pretty(&d).map_err(|e| e.to_string())? } else { screen(&d).replace("\x1b[K", "") }, true));
            }
            if drawn.elapsed() >= Duration::from_millis(100) {
                drawn = Instant::now();
                let mut out = std::io::stdout().lock();
                let _ = write!(out, "\x1b[H{}\x1b[J", screen(&digest(&args.instance, f, missed)));
                let _ = out.flush();
            }
        }
        let gone = last_frame.elapsed() > Duration::from_secs(2) && svc.dynamic_config().number_of_publishers() == 0;
        if STOP.load(std::sync::atomic::Ordering::Relaxed) || gone || (last.is_none() && t0.elapsed().as_secs_f64() > wait_s + 5.0) {
            if last.is_none() {
                return Err(format!("no cycle frame from instance `{}` within {:.0} s", args.instance, t0.elapsed().as_secs_f64()));
            }
            return Ok((if gone { "quadd top: the daemon is gone".into() } else { String::new() }, true));
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}
