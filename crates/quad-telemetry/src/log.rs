//! MCAP logs: the writer (chunked, zstd, flushed on a timer, rotated by size or
//! time, self-describing) and the reader (every CRC checked, damage reported
//! with its byte offset and what was readable before it).
//!
//! Channels (topics):
//! - `/quad/cycle` — every cycle frame, byte for byte (`quad.cycle-frame`,
//!   layout version in the channel's metadata): the replayable record, with
//!   every raw CAN frame sent and received.
//! - `/joint_states`, `/joint_commands` — `foxglove.JointStates`, joints named as
//!   the URDF's revolute joints (measured; commanded angle and feed-forward torque).
//! - `/tf` — `foxglove.FrameTransforms`: world → chassis (the estimate: height
//!   and attitude; the controller has no horizontal position), chassis → each
//!   leg's estimated sole.
//! - `/quad/telemetry` — JSON for plots: state, margins, torques, temperatures,
//!   foot forces, loop timing.
//! - `/events` — `foxglove.Log`: state changes, faults, refusals, warnings.
//! - `/operator` — JSON, each new operator command.
//! - `/robot_description` — the URDF once per file (`std_msgs/String`-shaped JSON),
//!   for the 3D panel's URDF layer.
//!
//! The view channels (all but `/quad/cycle` and `/events`) are decimated to
//! `view_hz`; the cycle channel never is. The configuration and the URDF are
//! attachments; metadata `quad` says the format and its version.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Read, Seek, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

use foxglove::Encode;
use foxglove::messages::{FrameTransform, FrameTransforms, JointState, JointStates, Log, Quaternion, Timestamp, Vector3};
use quad_config::{LEGS, SERVOS};
use serde_json::json;

use crate::frame::{CycleFrame, FrameError, name_str, state_of, step_of};

/// The log format's name and version (metadata `quad`); readers refuse others.
pub const FORMAT: &str = "quad-log";
pub const FORMAT_VERSION: &str = "1";
pub const CYCLE_TOPIC: &str = "/quad/cycle";
pub const CYCLE_ENCODING: &str = "quad.cycle-frame";
/// The attachments' names.
pub const CONFIG_ATTACHMENT: &str = "config/quad_v2.toml";
pub const URDF_ATTACHMENT: &str = "config/robot.urdf";
/// Largest record (and decompressed chunk) the reader accepts; the writer's chunks are ~1 MiB.
const MAX_RECORD: u64 = 256 << 20;
/// Largest decompressed chunk accepted (the writer closes its chunks at 1 MiB).
const MAX_CHUNK: u64 = 4 << 20;

#[derive(Debug, thiserror::Error)]
pub enum LogError {
    #[error("{file}: {source}")]
    Io { file: PathBuf, source: std::io::Error },
    #[error("{file}: MCAP: {source}")]
    Mcap { file: PathBuf, source: mcap::McapError },
    #[error("{file}: {what}")]
    Format { file: PathBuf, what: String },
}

/// What a log says about its run (stored in it).
#[derive(Debug, Clone)]
pub struct LogMeta {
    pub config_text: String,
    pub urdf_text: String,
    /// Servo order: leg-major, shoulder/upper/lower.
    pub joint_names: [String; SERVOS],
    pub rate_hz: f64,
    /// "lockstep simulation", "real-time simulation", "socketcan", …
    pub source: String,
    /// The controller's parameters that do not come from the configuration
    /// (period, whether an IMU is there), as replay must set them.
    pub period_s: f64,
    pub imu_available: bool,
}

#[derive(Debug, Clone, Copy)]
pub struct LogOptions {
    /// Rate of the view channels (the cycle channel is never decimated).
    pub view_hz: f64,
    /// Close the open chunk at least this often, so a killed logger loses at most this much.
    pub flush_every_s: f64,
    /// Start a new file after this many bytes / seconds of log time.
    pub rotate_bytes: Option<u64>,
    pub rotate_s: Option<f64>,
    /// Make what was flushed durable (fdatasync) at least this often, and at
    /// every rotation and close: a power cut loses at most about this much.
    pub sync_every_s: f64,
}

impl Default for LogOptions {
    fn default() -> Self {
        LogOptions { view_hz: 100.0, flush_every_s: 0.1, rotate_bytes: None, rotate_s: None, sync_every_s: 1.0 }
    }
}

/// Counts the bytes that reach the file.
struct Counting<W> {
    inner: W,
    bytes: Arc<AtomicU64>,
}
impl<W: Write> Write for Counting<W> {
    fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
        let n = self.inner.write(b)?;
        self.bytes.fetch_add(n as u64, Ordering::Relaxed);
        Ok(n)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
}
impl<W: Seek> Seek for Counting<W> {
    fn seek(&mut self, p: std::io::SeekFrom) -> std::io::Result<u64> {
        self.inner.seek(p)
    }
}

/// The log's channels, in the order of [`channel_specs`].
#[derive(Debug, Clone, Copy)]
enum Ch {
    Cycle,
    Joints,
    JointCmds,
    Tf,
    Telemetry,
    Events,
    Operator,
    RobotDescription,
}

/// A channel as another sink (the live view) must declare it.
#[derive(Debug, Clone)]
pub struct ChannelSpec {
    pub topic: &'static str,
    pub message_encoding: String,
    pub schema: Option<foxglove::Schema>,
    pub metadata: BTreeMap<String, String>,
}

/// Every channel of a log, in a fixed order (a [`Mirror`] gets messages by index).
pub fn channel_specs() -> Vec<ChannelSpec> {
    let pe = JointStates::get_message_encoding();
    let none = BTreeMap::new();
    let mut cm = BTreeMap::new();
    cm.insert("layout_version".to_string(), crate::frame::VERSION.to_string());
    cm.insert("bytes".to_string(), std::mem::size_of::<CycleFrame>().to_string());
    let spec = |topic, enc: &str, schema, metadata| ChannelSpec { topic, message_encoding: enc.to_string(), schema, metadata };
    vec![
        spec(CYCLE_TOPIC, CYCLE_ENCODING, None, cm),
        spec("/joint_states", &pe, JointStates::get_schema(), none.clone()),
        spec("/joint_commands", &pe, JointStates::get_schema(), none.clone()),
        spec("/tf", &pe, FrameTransforms::get_schema(), none.clone()),
        spec("/quad/telemetry", "json", None, none.clone()),
        spec("/events", &pe, Log::get_schema(), none.clone()),
        spec("/operator", "json", None, none.clone()),
        spec("/robot_description", "json", Some(foxglove::Schema::new("std_msgs/String", "jsonschema", br#"{"type":"object","properties":{"data":{"type":"string"}}}"#.to_vec())), none),
    ]
}

/// A second sink for everything the writer writes (the live view): it gets
/// the channels once, then each message with the index of its channel.
pub trait Mirror: Send {
    fn message(&mut self, channel: usize, t_ns: u64, data: &[u8]);
}

struct Open {
    w: mcap::Writer<Counting<BufWriter<File>>>,
    /// The same open file, for fdatasync (the writer owns the other handle).
    sync: File,
    ids: Vec<u16>,
    path: PathBuf,
    first_ns: Option<u64>,
    bytes: Arc<AtomicU64>,
}

/// Totals of a writer's run.
#[derive(Debug, Clone, Default)]
pub struct WriteStats {
    pub files: Vec<PathBuf>,
    pub cycles: u64,
    /// Cycles missing between consecutive frames (a subscriber that fell behind).
    pub missed: u64,
    pub bytes: u64,
    /// fdatasyncs done, and the longest one, s (what a power cut can lose is what came after the last).
    pub syncs: u64,
    pub slowest_sync_s: f64,
}

pub struct LogWriter {
    open: Option<Open>,
    target: LogTarget,
    /// The target's path for errors before a file is open.
    base: PathBuf,
    last_sync: Instant,
    meta: LogMeta,
    opts: LogOptions,
    last_flush: Instant,
    last_view_ns: Option<u64>,
    view_every_ns: u64,
    last: Option<CycleFrame>,
    seq: u32,
    stats: WriteStats,
    buf: Vec<u8>,
    mirror: Option<Box<dyn Mirror>>,
    /// Whether there is a file (a live view alone has none).
    to_file: bool,
    last_description_ns: Option<u64>,
}

fn ts(ns: u64) -> Timestamp {
    Timestamp::new((ns / 1_000_000_000) as u32, (ns % 1_000_000_000) as u32)
}

impl LogWriter {
    /// A log at exactly `path`, refused if anything is there (never truncated).
    pub fn create(path: &Path, meta: LogMeta, opts: LogOptions) -> Result<Self, LogError> {
        Self::create_in(LogTarget::File(path.to_path_buf()), meta, opts)
    }

    /// A log at its target: a file, or a new recording in a directory (the
    /// directory's retention applied as each file opens).
    pub fn create_in(target: LogTarget, meta: LogMeta, opts: LogOptions) -> Result<Self, LogError> {
        let mut w = Self::new(target, meta, opts, None);
        w.open_next()?;
        Ok(w)
    }

    fn new(target: LogTarget, meta: LogMeta, opts: LogOptions, mirror: Option<Box<dyn Mirror>>) -> Self {
        let view_every_ns = if opts.view_hz.is_finite() && opts.view_hz > 0.0 { (1e9 / opts.view_hz) as u64 } else { u64::MAX };
        let base = match &target {
            LogTarget::File(p) => p.clone(),
            LogTarget::Directory { dir, .. } => dir.clone(),
        };
        LogWriter {
            open: None,
            to_file: mirror.is_none(),
            target,
            last_sync: Instant::now(),
            base,
            meta,
            opts,
            last_flush: Instant::now(),
            last_view_ns: None,
            view_every_ns,
            last: None,
            seq: 0,
            stats: WriteStats::default(),
            buf: Vec::with_capacity(8192),
            mirror,
            last_description_ns: None,
        }
    }

    /// The file being written, if any.
    pub fn current_file(&self) -> Option<&Path> {
        self.open.as_ref().map(|o| o.path.as_path())
    }

    /// Also hands every message to `mirror` (the live view).
    pub fn with_mirror(mut self, mirror: Box<dyn Mirror>) -> Self {
        self.mirror = Some(mirror);
        self
    }

    /// A writer with no file: everything goes to `mirror` only.
    pub fn mirror_only(meta: LogMeta, opts: LogOptions, mirror: Box<dyn Mirror>) -> Self {
        Self::new(LogTarget::File(PathBuf::new()), meta, opts, Some(mirror))
    }

    fn mcap_err(&self, source: mcap::McapError) -> LogError {
        LogError::Mcap { file: self.open.as_ref().map_or(self.base.clone(), |o| o.path.clone()), source }
    }

    /// Opens the target's next file (never over an existing one), then applies its retention.
    fn open_next(&mut self) -> Result<(), LogError> {
        let now = std::time::SystemTime::now();
        let mut n = self.stats.files.len();
        let path = loop {
            let path = self.target.path(n, now);
            match self.open_file(path.clone()) {
                Ok(()) => break path,
                // a directory's name taken (two starts in one second): the next number
                Err(LogError::Io { source, .. }) if source.kind() == std::io::ErrorKind::AlreadyExists && matches!(self.target, LogTarget::Directory { .. }) && n < 999 => n += 1,
                Err(e) => return Err(e),
            }
        };
        // a full disk must not stop the recording: what could not be deleted is said, not fatal
        if let Err(e) = self.target.apply_retention(&path) {
            eprintln!("warning: log retention in {}: {e}", self.base.display());
        }
        Ok(())
    }

    fn open_file(&mut self, path: PathBuf) -> Result<(), LogError> {
        let file = File::create_new(&path).map_err(|source| {
            let exists = source.kind() == std::io::ErrorKind::AlreadyExists;
            LogError::Io {
                file: path.clone(),
                source: if exists { std::io::Error::new(source.kind(), "already exists: a log is never overwritten (name a new file, or record into a directory: quadd log --dir)") } else { source },
            }
        })?;
        let sync = file.try_clone().map_err(|source| LogError::Io { file: path.clone(), source })?;
        // the new name itself durable: a power cut must not take the whole file with it
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            let _ = File::open(dir).and_then(|d| d.sync_all());
        }
        let me = |source| LogError::Mcap { file: path.clone(), source };
        let opts = mcap::WriteOptions::new()
            .profile("")
            .library(concat!("quad-telemetry ", env!("CARGO_PKG_VERSION")))
            .compression(Some(mcap::Compression::Zstd))
            .compression_threads(0)
            .chunk_size(Some(1 << 20));
        let bytes = Arc::new(AtomicU64::new(0));
        let mut w = opts.create(Counting { inner: BufWriter::with_capacity(1 << 16, file), bytes: bytes.clone() }).map_err(me)?;
        let mut md = BTreeMap::new();
        md.insert("format".to_string(), FORMAT.to_string());
        md.insert("format_version".to_string(), FORMAT_VERSION.to_string());
        md.insert("cycle_frame_version".to_string(), crate::frame::VERSION.to_string());
        md.insert("cycle_frame_bytes".to_string(), std::mem::size_of::<CycleFrame>().to_string());
        md.insert("rate_hz".to_string(), self.meta.rate_hz.to_string());
        md.insert("source".to_string(), self.meta.source.clone());
        md.insert("clock".to_string(), "CLOCK_MONOTONIC (lockstep: simulated time from 0)".to_string());
        md.insert("joint_names".to_string(), self.meta.joint_names.join(","));
        // exactly (bits), so that replay builds the very same controller
        md.insert("period_s_bits".to_string(), format!("{:016x}", self.meta.period_s.to_bits()));
        md.insert("imu_available".to_string(), self.meta.imu_available.to_string());
        w.write_metadata(&mcap::records::Metadata { name: "quad".into(), metadata: md }).map_err(me)?;
        for (name, media, text) in [(CONFIG_ATTACHMENT, "application/toml", &self.meta.config_text), (URDF_ATTACHMENT, "application/xml", &self.meta.urdf_text)] {
            w.attach(&mcap::Attachment { log_time: 0, create_time: 0, name: name.into(), media_type: media.into(), data: text.as_bytes().into() }).map_err(me)?;
        }
        // one schema record per distinct schema
        let mut schemas: Vec<(String, u16)> = Vec::new();
        let mut ids = Vec::new();
        for c in channel_specs() {
            let sid = match &c.schema {
                None => 0,
                Some(sc) => match schemas.iter().find(|(n, _)| n == &sc.name) {
                    Some((_, id)) => *id,
                    None => {
                        let id = w.add_schema(&sc.name, &sc.encoding, &sc.data).map_err(me)?;
                        schemas.push((sc.name.clone(), id));
                        id
                    }
                },
            };
            ids.push(w.add_channel(sid, c.topic, &c.message_encoding, &c.metadata).map_err(me)?);
        }
        self.stats.files.push(path.clone());
        self.open = Some(Open { w, sync, ids, path, first_ns: None, bytes });
        self.last_view_ns = None;
        Ok(())
    }

    fn write(&mut self, ch: Ch, t_ns: u64, data: &[u8]) -> Result<(), LogError> {
        self.seq = self.seq.wrapping_add(1);
        if let Some(m) = self.mirror.as_mut() {
            m.message(ch as usize, t_ns, data);
        }
        if !self.to_file {
            return Ok(());
        }
        let Some(o) = self.open.as_mut() else {
            return Err(LogError::Format { file: self.base.clone(), what: "no log file is open (an earlier rotation failed)".into() });
        };
        let header = mcap::records::MessageHeader { channel_id: o.ids[ch as usize], sequence: self.seq, log_time: t_ns, publish_time: t_ns };
        let r = o.w.write_to_known_channel(&header, data);
        r.map_err(|e| self.mcap_err(e))
    }

    fn encode<M: Encode>(&mut self, m: &M) -> Vec<u8> {
        let mut b = std::mem::take(&mut self.buf);
        b.clear();
        // encoding into a Vec cannot run out of space
        let _ = m.encode(&mut b);
        b
    }

    /// An event (`foxglove.Log`): warnings the writer's owner sees.
    pub fn event(&mut self, t_ns: u64, level: foxglove::messages::log::Level, text: &str) -> Result<(), LogError> {
        let m = Log { timestamp: Some(ts(t_ns)), level: level as i32, message: text.into(), name: "quadd".into(), file: String::new(), line: 0 };
        let b = self.encode(&m);
        let r = self.write(Ch::Events, t_ns, &b);
        self.buf = b;
        r
    }

    /// Writes one cycle: the frame, the events it implies, the view channels when due.
    pub fn cycle(&mut self, f: &CycleFrame) -> Result<(), LogError> {
        let t = f.input.time_ns;
        if let Some(o) = &self.open {
            let by_size = self.opts.rotate_bytes.is_some_and(|b| o.w_bytes() >= b);
            let by_time = self.opts.rotate_s.is_some_and(|s| o.first_ns.is_some_and(|t0| t.saturating_sub(t0) as f64 * 1e-9 >= s));
            if by_size || by_time {
                self.rotate()?;
            }
        }
        if let Some(o) = self.open.as_mut()
            && o.first_ns.is_none()
        {
            o.first_ns = Some(t);
            // the URDF on a topic too, for the 3D panel's URDF layer (topic source)
            let j = json!({ "data": self.meta.urdf_text }).to_string();
            self.write(Ch::RobotDescription, t, j.as_bytes())?;
            self.last_description_ns = Some(t);
        }
        // a live viewer may join at any time: it gets the URDF again every 2 s
        if let Some(m) = self.mirror.as_mut()
            && self.last_description_ns.is_none_or(|d| t.saturating_sub(d) >= 2_000_000_000)
        {
            self.last_description_ns = Some(t);
            let j = json!({ "data": self.meta.urdf_text }).to_string();
            m.message(Ch::RobotDescription as usize, t, j.as_bytes());
        }
        if let Some(prev) = &self.last
            && f.cycle > prev.cycle.saturating_add(1)
        {
            self.stats.missed = self.stats.missed.saturating_add(f.cycle - prev.cycle - 1);
        }
        self.write(Ch::Cycle, t, f.as_bytes())?;
        self.stats.cycles += 1;
        self.events_of(f)?;
        if self.last_view_ns.is_none_or(|v| t.saturating_sub(v) >= self.view_every_ns) {
            self.last_view_ns = Some(t);
            self.view(f)?;
        }
        self.last = Some(*f);
        self.flush_if_due()
    }

    /// Flushes when `flush_every_s` has passed since the last flush (an idle
    /// logger calls this; a chunk per poll would bloat the file and the index).
    pub fn flush_if_due(&mut self) -> Result<(), LogError> {
        if self.last_flush.elapsed().as_secs_f64() >= self.opts.flush_every_s { self.flush() } else { Ok(()) }
    }

    /// Closes the open chunk and hands it to the kernel (a killed process loses
    /// nothing before this); once `sync_every_s` has passed, makes it durable
    /// too (fdatasync: a power cut loses nothing before that).
    pub fn flush(&mut self) -> Result<(), LogError> {
        self.last_flush = Instant::now();
        if let Some(o) = self.open.as_mut() {
            let r = o.w.flush();
            r.map_err(|e| self.mcap_err(e))?;
            if self.last_sync.elapsed().as_secs_f64() >= self.opts.sync_every_s {
                self.sync()?;
            }
        }
        Ok(())
    }

    /// fdatasync of the open file (what was flushed to it).
    fn sync(&mut self) -> Result<(), LogError> {
        self.last_sync = Instant::now();
        if let Some(o) = &self.open {
            o.sync.sync_data().map_err(|source| LogError::Io { file: o.path.clone(), source })?;
            self.stats.syncs += 1;
            self.stats.slowest_sync_s = self.stats.slowest_sync_s.max(self.last_sync.elapsed().as_secs_f64());
        }
        Ok(())
    }

    fn rotate(&mut self) -> Result<(), LogError> {
        self.close()?;
        self.open_next()
    }

    fn close(&mut self) -> Result<(), LogError> {
        if let Some(mut o) = self.open.take() {
            o.w.finish().map_err(|source| LogError::Mcap { file: o.path.clone(), source })?;
            let mut inner = o.w.into_inner();
            inner.flush().map_err(|source| LogError::Io { file: o.path.clone(), source })?;
            let t0 = Instant::now();
            o.sync.sync_data().map_err(|source| LogError::Io { file: o.path.clone(), source })?;
            self.stats.syncs += 1;
            self.stats.slowest_sync_s = self.stats.slowest_sync_s.max(t0.elapsed().as_secs_f64());
            self.stats.bytes += o.bytes.load(Ordering::Relaxed);
        }
        Ok(())
    }

    /// Ends the file with its summary (statistics, indexes).
    pub fn finish(mut self) -> Result<WriteStats, LogError> {
        self.close()?;
        Ok(std::mem::take(&mut self.stats))
    }

    fn events_of(&mut self, f: &CycleFrame) -> Result<(), LogError> {
        use foxglove::messages::log::Level;
        let r = &f.output.record;
        let t = f.input.time_ns;
        let prev = self.last.map(|p| p.output.record);
        let state = state_of(r.state).map_or("?", |s| s.name());
        if prev.is_none_or(|p| p.state != r.state) {
            self.event(t, Level::Info, &format!("state {state}"))?;
        }
        if r.fault_kind != 0 && prev.is_none_or(|p| p.fault_kind != r.fault_kind || p.fault_servo != r.fault_servo) {
            let text = format!(
                "fault: {} (servo index {}, can id {}, code {}, count {}, values {:?}{})",
                r.fault_kind().unwrap_or("?"),
                r.fault_servo,
                r.fault_can_id,
                r.fault_code,
                r.fault_count,
                r.fault_values,
                {
                    let n = name_str(&r.name);
                    if n.is_empty() { String::new() } else { format!(", {n}") }
                }
            );
            self.event(t, Level::Error, &text)?;
        }
        if r.command_result != 0 && prev.is_none_or(|p| p.command_seq != r.command_seq || p.command_result != r.command_result) {
            let text = match r.command_result {
                1 => format!("command {} accepted", r.command_seq),
                3 => format!("command {} accepted, its velocity clamped to {:?}", r.command_seq, r.refusal_values),
                _ => format!(
                    "command {} refused ({}, {} in state {})",
                    r.command_seq,
                    ["not in state", "not implemented", "out of bounds"].get(r.refusal_kind as usize).unwrap_or(&"?"),
                    name_str(&r.name),
                    state_of(r.refusal_state).map_or("?", |s| s.name())
                ),
            };
            self.event(t, if matches!(r.command_result, 1 | 3) { Level::Info } else { Level::Warning }, &text)?;
        }
        let cmd = &f.input.command;
        if self.last.is_none_or(|p| p.input.command.seq != cmd.seq) && cmd.seq != 0 {
            let j = json!({ "seq": cmd.seq, "request": cmd.request, "gait": cmd.gait, "present": cmd.present, "values": cmd.values });
            self.write(Ch::Operator, t, j.to_string().as_bytes())?;
        }
        Ok(())
    }

    fn view(&mut self, f: &CycleFrame) -> Result<(), LogError> {
        let t = f.input.time_ns;
        let r = &f.output.record;
        let names = self.meta.joint_names.clone();
        let measured = JointStates {
            timestamp: Some(ts(t)),
            joints: (0..SERVOS)
                .map(|i| {
                    let s = &f.input.servos[i];
                    let known = s.has_state == 1;
                    JointState {
                        name: names[i].clone(),
                        position: known.then_some(s.position_rad),
                        velocity: known.then_some(s.velocity_rad_s),
                        acceleration: None,
                        effort: known.then_some(s.torque_nm),
                    }
                })
                .collect(),
        };
        let b = self.encode(&measured);
        self.write(Ch::Joints, t, &b)?;
        self.buf = b;
        let commanded = JointStates {
            timestamp: Some(ts(t)),
            joints: (0..SERVOS)
                .map(|i| JointState {
                    name: names[i].clone(),
                    position: r.q_cmd_rad[i].is_finite().then_some(r.q_cmd_rad[i]),
                    velocity: None,
                    acceleration: None,
                    effort: r.tau_ff_nm[i].is_finite().then_some(r.tau_ff_nm[i]),
                })
                .collect(),
        };
        let b = self.encode(&commanded);
        self.write(Ch::JointCmds, t, &b)?;
        self.buf = b;
        // world → chassis from the estimate (Z-Y-X Euler), chassis → each sole
        let [roll, pitch, yaw] = r.est_rpy_rad;
        let q = quat_zyx(roll, pitch, yaw);
        let h = if r.est_height_m.is_finite() { r.est_height_m } else { 0.0 };
        let mut transforms =
            vec![FrameTransform { timestamp: Some(ts(t)), parent_frame_id: "world".into(), child_frame_id: "chassis".into(), translation: Some(Vector3 { x: 0.0, y: 0.0, z: h }), rotation: Some(q) }];
        for l in 0..LEGS {
            let p = r.est_feet_m[l];
            if p.iter().all(|v| v.is_finite()) {
                transforms.push(FrameTransform {
                    timestamp: Some(ts(t)),
                    parent_frame_id: "chassis".into(),
                    child_frame_id: format!("leg{}_sole_estimate", l + 1),
                    translation: Some(Vector3 { x: p[0], y: p[1], z: p[2] }),
                    rotation: Some(Quaternion { x: 0.0, y: 0.0, z: 0.0, w: 1.0 }),
                });
            }
        }
        let b = self.encode(&FrameTransforms { transforms });
        self.write(Ch::Tf, t, &b)?;
        self.buf = b;
        let fin = |v: f64| if v.is_finite() { json!(v) } else { serde_json::Value::Null };
        let tm = &f.timing;
        let j = json!({
            "cycle": f.cycle,
            "state": state_of(r.state).map_or("?", |s| s.name()),
            "step": step_of(r.step).name(),
            "homed": r.homed == 1,
            "static_margin_m": fin(r.static_margin_m),
            "margin_k": fin(r.margin_k),
            "height_m": fin(r.est_height_m),
            "target_height_m": fin(r.target_height_m),
            "rpy_rad": r.est_rpy_rad.map(fin),
            "velocity_mps": r.est_velocity_mps.map(fin),
            "battery_v": fin(r.est_battery_v),
            "torque_nm": f.input.servos.map(|s| fin(s.torque_nm)),
            "tau_ff_nm": r.tau_ff_nm.map(fin),
            "temperature_c": f.input.servos.map(|s| fin(s.temperature_c)),
            "fault_code": f.input.servos.map(|s| s.fault),
            "foot_force_n": r.foot_force_n.map(|v| v.map(fin)),
            "foot_position_m": r.est_feet_m.map(|v| v.map(fin)),
            "foot_velocity_mps": r.est_feet_vel_mps.map(|v| v.map(fin)),
            "foot_force_sensed_n": r.est_foot_force_n.map(|v| v.map(fin)),
            "touchdowns": { "early": r.touchdowns_early, "late": r.touchdowns_late, "ground_not_found": r.ground_not_found },
            "contacts": r.contacts,
            "loop": { "period_ns": tm.period_ns, "wake_late_us": tm.wake_late_ns as f64 * 1e-3, "bus_us": tm.bus_ns as f64 * 1e-3, "compute_us": tm.compute_ns as f64 * 1e-3, "overruns": tm.overruns, "replies": tm.replies, "missing": tm.missing, "malformed": tm.malformed },
            "bus_errors": r.bus_errors,
        });
        self.write(Ch::Telemetry, t, j.to_string().as_bytes())
    }
}

impl Open {
    fn w_bytes(&self) -> u64 {
        self.bytes.load(Ordering::Relaxed)
    }
}

impl Drop for LogWriter {
    fn drop(&mut self) {
        // a writer dropped without `finish` (an error path) still ends its file properly
        let _ = self.close();
    }
}

/// World ← chassis for Z-Y-X Euler angles.
pub fn quat_zyx(roll: f64, pitch: f64, yaw: f64) -> Quaternion {
    let half = |a: f64| if a.is_finite() { a / 2.0 } else { 0.0 };
    let (r, p, y) = (half(roll), half(pitch), half(yaw));
    let (sr, cr, sp, cp, sy, cy) = (r.sin(), r.cos(), p.sin(), p.cos(), y.sin(), y.cos());
    Quaternion { w: cr * cp * cy + sr * sp * sy, x: sr * cp * cy - cr * sp * sy, y: cr * sp * cy + sr * cp * sy, z: cr * cp * sy - sr * sp * cy }
}

/// What reading a log found.
#[derive(Debug, Clone, Default)]
pub struct ReadReport {
    pub metadata: BTreeMap<String, String>,
    pub attachments: BTreeMap<String, Vec<u8>>,
    /// Messages per topic.
    pub counts: BTreeMap<String, u64>,
    /// The file ended with its summary and footer, every CRC matching.
    pub complete: bool,
    /// Where reading stopped early, and why.
    pub damage: Option<Damage>,
    pub bytes: u64,
}

#[derive(Debug, Clone)]
pub struct Damage {
    pub offset: u64,
    pub what: String,
}

impl std::fmt::Display for Damage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "at byte {}: {}", self.offset, self.what)
    }
}

/// One message as the reader hands it on.
pub struct Message<'a> {
    pub topic: &'a str,
    pub log_time: u64,
    pub data: &'a [u8],
    /// The file's attachments read so far (the writer puts them before any message).
    pub attachments: &'a BTreeMap<String, Vec<u8>>,
    pub metadata: &'a BTreeMap<String, String>,
}

const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";

pub use crate::files::{LogTarget, Retention};

/// Reads a log from start to end, handing every message to `each`, checking
/// every CRC (chunks, attachments, the data section, the summary). A damaged
/// or truncated file stops at the damage: the messages before it have been
/// handed on, and the report says where and why. An `Err` from `each` stops
/// reading and is returned as the error. A log of another format or version
/// is refused before any message.
pub fn read(path: &Path, mut each: impl FnMut(&Message) -> Result<(), String>) -> Result<ReadReport, LogError> {
    let fmt = |what: String| LogError::Format { file: path.to_path_buf(), what };
    let file = File::open(path).map_err(|source| LogError::Io { file: path.to_path_buf(), source })?;
    // no record is longer than what is left of the file: nothing is allocated for lengths a file does not hold
    let file_len = file.metadata().map_err(|source| LogError::Io { file: path.to_path_buf(), source })?.len();
    let mut r = std::io::BufReader::with_capacity(1 << 16, file);
    let mut report = ReadReport::default();
    let mut hasher = crc32fast::Hasher::new();
    let mut magic = [0u8; 8];
    if r.read_exact(&mut magic).is_err() || &magic != MAGIC {
        return Err(fmt("not an MCAP file (no MCAP magic at its start)".into()));
    }
    hasher.update(&magic);
    let mut offset = 8u64;
    let mut channels: BTreeMap<u16, String> = BTreeMap::new();
    let mut in_data = true;
    let mut body = Vec::new();
    let mut checked_format = false;
    let mut summary_hasher = crc32fast::Hasher::new();
    let mut footer = false;
    let damage = |offset: u64, what: String| Some(Damage { offset, what });
    loop {
        let mut head = [0u8; 9];
        match read_full(&mut r, &mut head) {
            Ok(0) => {
                let what = if in_data {
                    "the file ends without its data-end record and summary (a writer that did not finish: killed, or still writing)"
                } else {
                    "the file ends without its footer and closing magic (cut short)"
                };
                report.damage = damage(offset, what.into());
                break;
            }
            Ok(9) if footer => {
                report.damage = damage(offset, "records follow the footer (not an MCAP file's end)".into());
                break;
            }
            Ok(9) => {}
            Ok(8) if !in_data => {
                // the closing magic is 8 bytes
                if &head[..8] == MAGIC && footer {
                    report.complete = true;
                } else if !footer {
                    report.damage = damage(offset, "the file ends without its footer".into());
                } else {
                    report.damage = damage(offset, "the file does not end with the MCAP magic".into());
                }
                break;
            }
            Ok(n) => {
                report.damage = damage(offset, format!("the file ends inside a record header ({n} of 9 bytes)"));
                break;
            }
            Err(e) => return Err(LogError::Io { file: path.to_path_buf(), source: e }),
        }
        let opcode = head[0];
        let len = u64::from_le_bytes(head[1..9].try_into().expect("8 bytes"));
        if opcode == 0 || len > MAX_RECORD {
            report.damage = damage(offset, format!("a record with opcode {opcode:#04x} and length {len} is not MCAP (corrupted)"));
            break;
        }
        let left = file_len.saturating_sub(offset + 9);
        if len > left {
            report.damage = damage(offset, format!("a record (opcode {opcode:#04x}) claims {len} bytes, {left} are left in the file (cut short, or a corrupted length)"));
            break;
        }
        body.resize(len as usize, 0);
        let got = read_full(&mut r, &mut body).map_err(|e| LogError::Io { file: path.to_path_buf(), source: e })?;
        if got < body.len() {
            report.damage = damage(offset, format!("a record (opcode {opcode:#04x}) of {len} bytes is cut short after {got} (truncated file)"));
            break;
        }
        let record_offset = offset;
        offset += 9 + len;
        if in_data && opcode != 0x0F {
            hasher.update(&head);
            hasher.update(&body);
        }
        if !in_data {
            // the summary section's CRC runs up to the footer's summary_crc field
            if opcode == 0x02 && body.len() >= 20 {
                summary_hasher.update(&head);
                summary_hasher.update(&body[..16]);
                let saved = u32::from_le_bytes(body[16..20].try_into().expect("4 bytes"));
                let crc = std::mem::replace(&mut summary_hasher, crc32fast::Hasher::new()).finalize();
                if saved != 0 && saved != crc {
                    report.damage = damage(record_offset, format!("the summary section's CRC is {crc:#010x}, the footer says {saved:#010x} (its indexes or statistics were changed)"));
                    break;
                }
                footer = true;
            } else {
                summary_hasher.update(&head);
                summary_hasher.update(&body);
            }
            // the summary repeats what the data section said (schemas, channels, indexes,
            // statistics): the reader needs none of it, only its CRC
            continue;
        }
        // mcap's parser slices an attachment's body by its own lengths: check them first
        if opcode == 0x09 && !attachment_fits(&body) {
            report.damage = damage(record_offset, "an attachment's lengths exceed its record (corrupted)".into());
            break;
        }
        let rec = match mcap::parse_record(opcode, &body) {
            Ok(rec) => rec,
            Err(e) => {
                report.damage = damage(record_offset, format!("a record (opcode {opcode:#04x}) does not parse: {e}"));
                break;
            }
        };
        use mcap::records::Record;
        let mut stop = None;
        match rec {
            Record::Header(h) if !h.profile.is_empty() => {
                return Err(fmt(format!("MCAP profile `{}` is not a quad log's", h.profile)));
            }
            Record::Metadata(m) if m.name == "quad" => {
                let f = m.metadata.get("format").cloned().unwrap_or_default();
                let v = m.metadata.get("format_version").cloned().unwrap_or_default();
                if f != FORMAT {
                    return Err(fmt(format!("metadata says format `{f}`, not `{FORMAT}`")));
                }
                if v != FORMAT_VERSION {
                    return Err(fmt(format!("written in {FORMAT} format version {v}; this quadd reads version {FORMAT_VERSION} only (replay it with the quadd that wrote it)")));
                }
                checked_format = true;
                report.metadata = m.metadata;
            }
            Record::Attachment { header, data, .. } => {
                report.attachments.insert(header.name, data.into_owned());
            }
            Record::Channel(c) => {
                channels.insert(c.id, c.topic);
            }
            Record::Message { header, data } => {
                stop = deliver(&channels, header.channel_id, header.log_time, &data, checked_format, &mut report, &mut each).err();
            }
            Record::Chunk { header, data } => {
                // decompress and check the CRC before a single message is handed on
                let raw = match verified_chunk(&header, &data) {
                    Ok(r) => r,
                    Err(what) => {
                        report.damage = damage(record_offset, what);
                        break;
                    }
                };
                let mut p = 0usize;
                let mut bad = None;
                while p < raw.len() {
                    let Some(head) = raw.get(p..p + 9) else {
                        bad = Some("a record inside a chunk is cut short (damaged chunk)".to_string());
                        break;
                    };
                    let len = u64::from_le_bytes(head[1..9].try_into().expect("8 bytes"));
                    let Some(inner) = usize::try_from(len).ok().and_then(|l| raw.get(p + 9..(p + 9).checked_add(l)?)) else {
                        bad = Some(format!("a record inside a chunk claims {len} bytes, more than the chunk holds (damaged chunk)"));
                        break;
                    };
                    p += 9 + inner.len();
                    // a chunk holds schemas, channels and messages: nothing else is parsed
                    // (mcap's parser trusts an attachment's own lengths)
                    if !matches!(head[0], 0x03..=0x05) {
                        continue;
                    }
                    match mcap::parse_record(head[0], inner) {
                        Ok(Record::Channel(c)) => {
                            channels.insert(c.id, c.topic);
                        }
                        Ok(Record::Message { header, data }) => {
                            if let Err(e) = deliver(&channels, header.channel_id, header.log_time, &data, checked_format, &mut report, &mut each) {
                                stop = Some(e);
                                break;
                            }
                        }
                        Ok(_) => {}
                        Err(e) => {
                            bad = Some(format!("a record inside a chunk does not parse ({e}); the messages before it in that chunk were read"));
                            break;
                        }
                    }
                }
                if let Some(b) = bad {
                    report.damage = damage(record_offset, b);
                    break;
                }
            }
            Record::DataEnd(d) => {
                in_data = false;
                let crc = std::mem::replace(&mut hasher, crc32fast::Hasher::new()).finalize();
                if d.data_section_crc != 0 && d.data_section_crc != crc {
                    report.damage = damage(record_offset, format!("the data section's CRC is {crc:#010x}, the file says {:#010x} (a byte was changed)", d.data_section_crc));
                    break;
                }
            }
            Record::Footer(_) => {}
            _ => {}
        }
        if let Some(e) = stop {
            return Err(fmt(format!("at the message in the record at byte {record_offset}: {e}")));
        }
    }
    report.bytes = offset;
    if !checked_format && report.damage.is_none() {
        return Err(fmt(format!("no `quad` metadata: not a log written by quadd ({FORMAT})")));
    }
    Ok(report)
}

fn deliver(
    channels: &BTreeMap<u16, String>,
    id: u16,
    log_time: u64,
    data: &[u8],
    checked_format: bool,
    report: &mut ReadReport,
    each: &mut impl FnMut(&Message) -> Result<(), String>,
) -> Result<(), String> {
    if !checked_format {
        return Err(format!("a message before the `quad` metadata: not a log written by quadd ({FORMAT})"));
    }
    let topic = channels.get(&id).map_or("?", |s| s.as_str());
    *report.counts.entry(topic.to_string()).or_insert(0) += 1;
    each(&Message { topic, log_time, data, attachments: &report.attachments, metadata: &report.metadata })
}

/// A chunk's records, decompressed, with its CRC checked.
fn verified_chunk<'a>(h: &mcap::records::ChunkHeader, data: &'a [u8]) -> Result<std::borrow::Cow<'a, [u8]>, String> {
    if h.uncompressed_size > MAX_CHUNK {
        return Err(format!("a chunk claims {} bytes uncompressed, more than a quad log's chunks hold (corrupted)", h.uncompressed_size));
    }
    let raw: std::borrow::Cow<[u8]> = match h.compression.as_str() {
        "" => std::borrow::Cow::Borrowed(data),
        "zstd" => std::borrow::Cow::Owned(zstd::bulk::decompress(data, h.uncompressed_size as usize).map_err(|e| format!("a chunk does not decompress ({e}): damaged"))?),
        other => return Err(format!("chunk compression `{other}` is not one a quad log uses")),
    };
    if raw.len() as u64 != h.uncompressed_size {
        return Err(format!("a chunk decompresses to {} bytes, its header says {} (damaged)", raw.len(), h.uncompressed_size));
    }
    let crc = crc32fast::hash(&raw);
    if h.uncompressed_crc != 0 && crc != h.uncompressed_crc {
        return Err(format!("a chunk's CRC is {crc:#010x}, its header says {:#010x} (a byte was changed); no message of it was read", h.uncompressed_crc));
    }
    Ok(raw)
}

/// An attachment record's lengths fit its body.
fn attachment_fits(b: &[u8]) -> bool {
    let u32_at = |p: usize| b.get(p..p.checked_add(4)?).map(|s| u32::from_le_bytes(s.try_into().expect("4 bytes")) as usize);
    let Some(p) = u32_at(16).and_then(|n| 20usize.checked_add(n)) else { return false };
    let Some(p) = u32_at(p).and_then(|m| p.checked_add(4)?.checked_add(m)) else { return false };
    let Some(dl) = b.get(p..p.saturating_add(8)).map(|s| u64::from_le_bytes(s.try_into().expect("8 bytes"))) else { return false };
    (p as u64).checked_add(8).and_then(|x| x.checked_add(dl)).and_then(|x| x.checked_add(4)).is_some_and(|end| end <= b.len() as u64)
}

fn read_full(r: &mut impl Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match r.read(&mut buf[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(n)
}

/// A cycle frame from a `/quad/cycle` message.
pub fn cycle_frame(m: &Message) -> Result<CycleFrame, FrameError> {
    CycleFrame::from_bytes(m.data)
}
