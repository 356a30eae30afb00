//! The operator's gamepad: a Logitech F710 (or any xpad-layout pad) read
//! through evdev on a thread of its own, its events turned into operator
//! requests on the daemon's main thread, never on the real-time thread.
//!
//! **The F710 mapping** (switch on "X": the kernel's xpad driver):
//!
//! | control            | evdev                 | request                                    |
//! |--------------------|-----------------------|--------------------------------------------|
//! | left stick Y       | `ABS_Y` (up −)        | vx (forward +), while the deadman is held  |
//! | left stick X       | `ABS_X` (right +)     | vy (left +)                                |
//! | right stick X      | `ABS_RX`              | yaw rate (left +)                          |
//! | right stick Y      | `ABS_RY`              | body height rate (up +), while standing    |
//! | RB (held)          | `BTN_TR`              | deadman: walking needs it held             |
//! | START              | `BTN_START`           | stand up / sit down (toggles)              |
//! | BACK (SELECT)      | `BTN_SELECT`          | home / stop (toggles)                      |
//! | Y                  | `BTN_WEST`            | gait: trot ↔ crawl (at once if walking)    |
//! | B                  | `BTN_EAST`            | e-stop                                     |
//! | A, with RB held    | `BTN_SOUTH`           | clear (leave e-stop or fault for idle)     |
//!
//! **Why a deadman.** evdev reports changes only, and an F710 that goes out of
//! radio range keeps its last values: silence says nothing. So walking needs
//! RB held: a velocity is sent when RB goes down and when the sticks change
//! while it is held; RB released, or the device gone (read error, unplugged,
//! its thread dead), sends `stop` — walking ends, standing stays. After a
//! (re)connection RB must be pressed again: a deadman held down when the
//! device appears does not count. What no evdev reader can see: an F710 that
//! leaves radio range *with RB held* reports RB held until it is back (and
//! B with it is out of reach); keep a second e-stop (`quadd ctl estop`, the
//! servos' power) within reach.
//!
//! **Why clear needs the deadman too.** A sits next to B on the pad: a thumb
//! that slides from the e-stop onto it would turn the e-stop's damping into
//! idle's stopped, limp servos. Alone, A does nothing.
//!
//! Sticks: the dead zone is a fraction of the half-range from the device's
//! own `absinfo`; beyond it the reading rises continuously from 0 to ±1 and
//! full stick is `teleop.max_velocity`.
//!
//! **Recordings.** `evtest`'s own output (`evtest /dev/input/eventN > pad.txt`)
//! is the recording format: its `Event:` lines, and the axes' `Min`/`Max` from
//! its header. Two lines of our own mark a device lost and found again
//! (`Lost: time T`, `Found: time T`). The first event's time is the run's
//! start; `quadd run --gamepad-replay FILE` plays one into a run (on the
//! simulated clock in lockstep), `quadd gamepad check FILE` prints what it asks.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, TryRecvError, channel};
use std::time::{Duration, Instant};

use quad_config::{Gamepad, Teleop};
use quad_control::{Gait, PostureRequest, Request, State};

pub const EV_KEY: u16 = 0x01;
pub const EV_ABS: u16 = 0x03;
pub const ABS_X: u16 = 0x00;
pub const ABS_Y: u16 = 0x01;
pub const ABS_RX: u16 = 0x03;
pub const ABS_RY: u16 = 0x04;
pub const BTN_SOUTH: u16 = 0x130;
pub const BTN_EAST: u16 = 0x131;
pub const BTN_WEST: u16 = 0x134;
pub const BTN_TR: u16 = 0x137;
pub const BTN_SELECT: u16 = 0x13a;
pub const BTN_START: u16 = 0x13b;

/// The sticks' axes, in the order of [`Pad`]'s readings: vx, vy, yaw, height.
const AXES: [u16; 4] = [ABS_Y, ABS_X, ABS_RX, ABS_RY];
/// xpad's stick range, when neither the device nor a recording says.
const XPAD_RANGE: (i32, i32) = (-32768, 32767);
/// A stick change smaller than this (of full scale) is not a new velocity.
const DRIVE_EPS: f64 = 0.01;
/// At most this often a new velocity or height, ns (50 Hz).
const SEND_EVERY_NS: u64 = 20_000_000;

/// The longest recording played or checked, s (a day).
const MAX_RECORDING_S: f64 = 86_400.0;

/// What the device side reports.
#[derive(Debug, Clone, PartialEq)]
pub enum PadInput {
    /// A device opened (its name, and its axes' ranges and current values).
    Found { name: String, ranges: Vec<(u16, i32, i32)>, values: Vec<(u16, i32)> },
    /// An evdev event: type, code, value.
    Event { kind: u16, code: u16, value: i32 },
    /// The device is gone (why).
    Lost(String),
}

/// What the pad asks of the arbitration (see `ipc.rs`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Action {
    Estop,
    /// A mode change: queued in arrival order.
    Mode(Request),
    /// The velocity stream (latest wins): a walk, or the `stop` that ends it.
    Stream(Request),
}

impl Action {
    /// The request and whether it takes the stream's path (latest wins).
    pub fn request(self) -> (Request, bool) {
        match self {
            Action::Estop => (Request::Estop, false),
            Action::Mode(r) => (r, false),
            Action::Stream(r) => (r, true),
        }
    }
}

/// What the pad knows of the robot: the controller's last record.
#[derive(Debug, Clone, Copy, Default)]
pub struct View {
    pub state: State,
    pub target_height_m: f64,
}

/// The F710 mapping as a state machine: events in, actions out.
#[derive(Debug, Clone)]
pub struct Pad {
    dead_zone: f64,
    max_velocity: [f64; 3],
    max_height_rate: f64,
    height_range: [f64; 2],
    ranges: [(i32, i32); 4],
    raw: [i32; 4],
    connected: bool,
    deadman: bool,
    gait: Gait,
    /// The velocity last sent while the deadman was held.
    sent: Option<[f64; 3]>,
    last_send_ns: u64,
    /// The height being commanded while the right stick is off centre.
    height: Option<f64>,
    last_height_ns: u64,
    /// Counts, for the run's summary.
    pub events: u64,
    pub lost: u64,
    pub found: u64,
}

impl Pad {
    pub fn new(cfg: &Gamepad, teleop: &Teleop, height_range_m: [f64; 2]) -> Pad {
        Pad {
            dead_zone: cfg.dead_zone,
            max_velocity: teleop.max_velocity,
            max_height_rate: cfg.max_height_rate_m_s,
            height_range: height_range_m,
            ranges: [XPAD_RANGE; 4],
            raw: [0; 4],
            connected: false,
            deadman: false,
            gait: Gait::Trot,
            sent: None,
            last_send_ns: 0,
            height: None,
            last_height_ns: 0,
            events: 0,
            lost: 0,
            found: 0,
        }
    }

    /// A stick's reading in [−1, 1] after the dead zone (positive: the
    /// robot's positive direction — forward, left, counter-clockwise, up).
    fn stick(&self, k: usize) -> f64 {
        let (lo, hi) = self.ranges[k];
        let half = (hi as f64 - lo as f64) / 2.0;
        if half <= 0.0 {
            return 0.0;
        }
        let centre = (hi as f64 + lo as f64) / 2.0;
        // evdev's Y axes and X axes both grow down/right: the robot's are up/left
        let x = (-(self.raw[k] as f64 - centre) / half).clamp(-1.0, 1.0);
        let m = x.abs();
        if m <= self.dead_zone { 0.0 } else { x.signum() * (m - self.dead_zone) / (1.0 - self.dead_zone) }
    }

    fn velocity(&self) -> [f64; 3] {
        std::array::from_fn(|k| self.stick(k) * self.max_velocity[k])
    }

    /// Whether the pad owns the velocity stream now (deadman held on a live device).
    pub fn driving(&self) -> bool {
        self.connected && self.deadman
    }

    pub fn input(&mut self, i: &PadInput, t_ns: u64, view: View, out: &mut Vec<Action>) {
        match i {
            PadInput::Found { ranges, values, .. } => {
                // found again without a loss (a recording): whatever it was doing ends
                self.release(out);
                self.found += 1;
                self.connected = true;
                self.deadman = false;
                for &(code, lo, hi) in ranges {
                    if let Some(k) = AXES.iter().position(|&a| a == code)
                        && hi > lo
                    {
                        self.ranges[k] = (lo, hi);
                    }
                }
                self.raw = std::array::from_fn(|k| {
                    let (lo, hi) = self.ranges[k];
                    ((lo as i64 + hi as i64) / 2) as i32
                });
                for &(code, v) in values {
                    if let Some(k) = AXES.iter().position(|&a| a == code) {
                        self.raw[k] = v;
                    }
                }
            }
            PadInput::Lost(_) => {
                self.lost += 1;
                self.release(out);
                self.connected = false;
                self.height = None;
            }
            PadInput::Event { kind, code, value } => {
                self.events += 1;
                if !self.connected {
                    // a recording without a `Found` line: the device is there
                    self.connected = true;
                    self.found += 1;
                }
                match (*kind, *code, *value) {
                    (EV_ABS, c, v) => {
                        if let Some(k) = AXES.iter().position(|&a| a == c) {
                            self.raw[k] = v;
                        }
                    }
                    (EV_KEY, BTN_TR, 1) => {
                        self.deadman = true;
                        self.sent = None;
                    }
                    (EV_KEY, BTN_TR, 0) => self.release(out),
                    (EV_KEY, BTN_EAST, 1) => out.push(Action::Estop),
                    (EV_KEY, BTN_SOUTH, 1) if self.driving() => out.push(Action::Mode(Request::Clear)),
                    (EV_KEY, BTN_START, 1) => {
                        let up = matches!(view.state, State::Standing | State::StandingUp);
                        out.push(Action::Mode(if up { Request::Sit } else { Request::Stand }));
                    }
                    (EV_KEY, BTN_SELECT, 1) => {
                        let homing = matches!(view.state, State::Homing | State::Folded);
                        out.push(Action::Mode(if homing { Request::Sit } else { Request::Home }));
                    }
                    (EV_KEY, BTN_WEST, 1) => {
                        self.gait = match self.gait {
                            Gait::Trot => Gait::Crawl,
                            Gait::Crawl => Gait::Trot,
                        };
                        // a new gait is a new walk command
                        self.sent = None;
                    }
                    _ => {}
                }
            }
        }
        self.tick(t_ns, view, out);
    }

    /// The deadman let go (or the device gone): stop walking, if it was. The
    /// stop is a mode change, queued in order: a later stream sample or
    /// posture can never supersede it.
    fn release(&mut self, out: &mut Vec<Action>) {
        if self.driving() && self.sent.is_some() {
            out.push(Action::Mode(Request::Stop));
        }
        self.deadman = false;
        self.sent = None;
    }

    /// Called every pass of the main thread: the velocity and the height, when
    /// they changed and are due.
    pub fn tick(&mut self, t_ns: u64, view: View, out: &mut Vec<Action>) {
        if !self.connected {
            return;
        }
        // the first sample of a press goes at once; changes after it at most at 50 Hz
        if self.driving() && (self.sent.is_none() || t_ns.saturating_sub(self.last_send_ns) >= SEND_EVERY_NS) {
            let v = self.velocity();
            let changed = self.sent.is_none_or(|s| (0..3).any(|k| (s[k] - v[k]).abs() > DRIVE_EPS * self.max_velocity[k] || (v[k] == 0.0 && s[k] != 0.0)));
            if changed {
                out.push(Action::Stream(Request::Walk { gait: self.gait, velocity: v }));
                self.sent = Some(v);
                self.last_send_ns = t_ns;
            }
        }
        let rate = self.stick(3) * self.max_height_rate;
        if rate == 0.0 || view.state != State::Standing {
            self.height = None;
            return;
        }
        let base = *self.height.get_or_insert_with(|| {
            self.last_height_ns = t_ns;
            view.target_height_m
        });
        if t_ns.saturating_sub(self.last_height_ns) >= SEND_EVERY_NS {
            let dt = t_ns.saturating_sub(self.last_height_ns) as f64 * 1e-9;
            let h = (base + rate * dt).clamp(self.height_range[0], self.height_range[1]);
            self.last_height_ns = t_ns;
            if h != base {
                self.height = Some(h);
                out.push(Action::Mode(Request::Posture(PostureRequest { height_m: Some(h), ..Default::default() })));
                // a mode change supersedes older stream samples: send the walk again after it
                if self.driving() {
                    self.sent = None;
                }
            }
        }
    }
}

/// Parses a recording (`evtest`'s output, plus `Lost:`/`Found:` lines):
/// `(time from the first event, ns; input)`. Errors name the line.
pub fn parse_recording(text: &str, file: &Path) -> Result<Vec<(u64, PadInput)>, String> {
    let mut out = Vec::new();
    let mut ranges: Vec<(u16, i32, i32)> = Vec::new();
    let (mut abs_section, mut axis): (bool, Option<u16>) = (false, None);
    let mut t0: Option<f64> = None;
    let mut name = String::from("recording");
    let err = |n: usize, what: String| format!("{}:{}: {what}", file.display(), n + 1);
    for (n, line) in text.lines().enumerate() {
        let l = line.trim();
        if let Some(rest) = l.strip_prefix("Input device name:") {
            name = rest.trim().trim_matches('"').to_string();
        } else if let Some(rest) = l.strip_prefix("Event type ") {
            abs_section = rest.starts_with("3 ");
            axis = None;
        } else if let Some(rest) = l.strip_prefix("Event code ")
            && abs_section
        {
            axis = rest.split_whitespace().next().and_then(|c| c.parse().ok());
        } else if let (Some(a), Some(rest)) = (axis, l.strip_prefix("Min")) {
            let v: i32 = rest.trim().parse().map_err(|_| err(n, format!("`{l}`: Min is not an integer")))?;
            ranges.retain(|r| r.0 != a);
            ranges.push((a, v, v));
        } else if let (Some(a), Some(rest)) = (axis, l.strip_prefix("Max")) {
            let v: i32 = rest.trim().parse().map_err(|_| err(n, format!("`{l}`: Max is not an integer")))?;
            match ranges.iter_mut().find(|r| r.0 == a) {
                Some(r) => r.2 = v,
                None => return Err(err(n, format!("`{l}`: a Max without a Min for axis {a}"))),
            }
        } else if let Some((what, rest)) = l.split_once(": time ") {
            if !matches!(what, "Event" | "Lost" | "Found") {
                continue;
            }
            let (time, tail) = rest.split_once(',').unwrap_or((rest, ""));
            let t: f64 = time.trim().parse().map_err(|_| err(n, format!("`{time}` is not a time in seconds")))?;
            if !t.is_finite() || t < 0.0 {
                return Err(err(n, format!("time {t} is not a time")));
            }
            let start = *t0.get_or_insert(t);
            if t < start {
                return Err(err(n, format!("time {t} s is before the recording's first event ({start} s)")));
            }
            if t - start > MAX_RECORDING_S {
                return Err(err(n, format!("time {t} s is {:.0} s after the first event (a recording spans at most {MAX_RECORDING_S} s; are two clocks mixed?)", t - start)));
            }
            let at = ((t - start) * 1e9).round() as u64;
            if out.last().is_some_and(|(p, _): &(u64, PadInput)| at < *p) {
                return Err(err(n, "events out of time order".into()));
            }
            match what {
                "Lost" => out.push((at, PadInput::Lost("unplugged (recorded)".into()))),
                "Found" => out.push((at, PadInput::Found { name: name.clone(), ranges: ranges.clone(), values: Vec::new() })),
                _ => {
                    if tail.contains("SYN_") {
                        continue;
                    }
                    let field = |key: &str| -> Result<i64, String> {
                        let s = tail.split(',').map(str::trim).find_map(|p| p.strip_prefix(key)).ok_or_else(|| err(n, format!("no `{}` in `{l}`", key.trim())))?;
                        let num = s.split_whitespace().next().unwrap_or("");
                        num.parse().map_err(|_| err(n, format!("`{num}`: {} is not an integer", key.trim())))
                    };
                    let kind = field("type ")?;
                    if kind != EV_KEY as i64 && kind != EV_ABS as i64 {
                        // EV_MSC and others (evtest prints MSC_SCAN's value in hex): not the pad's to read
                        continue;
                    }
                    let (code, value) = (field("code ")?, field("value ")?);
                    let kind = u16::try_from(kind).map_err(|_| err(n, format!("type {kind} out of range")))?;
                    let code = u16::try_from(code).map_err(|_| err(n, format!("code {code} out of range")))?;
                    let value = i32::try_from(value).map_err(|_| err(n, format!("value {value} out of range")))?;
                    if out.is_empty() {
                        // the device as the recording's header describes it
                        out.push((at, PadInput::Found { name: name.clone(), ranges: ranges.clone(), values: Vec::new() }));
                    }
                    out.push((at, PadInput::Event { kind, code, value }));
                }
            }
        }
    }
    if out.is_empty() {
        return Err(format!("{}: no `Event:` line (an evtest recording: evtest /dev/input/eventN > FILE)", file.display()));
    }
    Ok(out)
}

/// What `quadd run` was asked to read.
#[derive(Debug, Clone)]
pub enum PadChoice {
    /// A live device: the configured one, or this path.
    Device(Option<PathBuf>),
    /// A recording, played from the run's start.
    Replay(PathBuf),
}

impl PadChoice {
    pub fn open(&self, cfg: &Gamepad) -> Result<PadSource, String> {
        match self {
            PadChoice::Device(p) => Ok(PadSource::device(cfg, p.clone())),
            PadChoice::Replay(f) => PadSource::recording(f),
        }
    }

    pub fn describe(&self) -> String {
        match self {
            PadChoice::Device(Some(p)) => format!("device {}", p.display()),
            PadChoice::Device(None) => "the configured device".into(),
            PadChoice::Replay(f) => format!("recording {}", f.display()),
        }
    }
}

/// A run's gamepad: its source and its mapping.
pub struct RunPad {
    pub source: PadSource,
    pub pad: Pad,
    pub choice: PadChoice,
    pub actions: u64,
    buf: Vec<Action>,
}

impl RunPad {
    pub fn new(choice: &PadChoice, cfg: &quad_config::RobotConfig) -> Result<RunPad, String> {
        Ok(RunPad { source: choice.open(&cfg.gamepad)?, pad: Pad::new(&cfg.gamepad, &cfg.teleop, cfg.stand.height_range_m), choice: choice.clone(), actions: 0, buf: Vec::new() })
    }

    /// Everything due by `t_ns` (the run's time) through the mapping; `each`
    /// gets the actions and the found/lost notes (for the operator's console).
    pub fn poll(&mut self, t_ns: u64, view: View, mut each: impl FnMut(Option<Action>, Option<String>)) {
        let (pad, buf) = (&mut self.pad, &mut self.buf);
        self.source.poll(t_ns, |i| {
            match &i {
                PadInput::Found { name, .. } => each(None, Some(format!("gamepad: {name}"))),
                PadInput::Lost(why) => each(None, Some(format!("gamepad lost: {why}"))),
                PadInput::Event { .. } => {}
            }
            pad.input(&i, t_ns, view, buf);
        });
        pad.tick(t_ns, view, buf);
        for a in buf.drain(..) {
            self.actions += 1;
            each(Some(a), None);
        }
    }

    pub fn to_json(&self) -> serde_json::Value {
        serde_json::json!({ "source": self.choice.describe(), "found": self.pad.found, "lost": self.pad.lost, "events": self.pad.events, "actions": self.actions })
    }
}

/// `quadd gamepad list`.
pub fn list(cfg: &Gamepad) -> String {
    let mut lines = Vec::new();
    let picked = find(cfg, &None).map(|(p, _)| p);
    for (p, d) in evdev::enumerate() {
        let id = d.input_id();
        let sticks = d.supported_absolute_axes().is_some_and(|a| a.contains(evdev::AbsoluteAxisCode::ABS_X));
        let mark = if picked.as_ref() == Some(&p) { "  ← the configuration's" } else { "" };
        lines.push(format!("{}  {:04x}:{:04x}  {}{}{mark}", p.display(), id.vendor(), id.product(), d.name().unwrap_or("unnamed"), if sticks { "" } else { " (no sticks)" }));
    }
    if lines.is_empty() {
        return format!("no event device readable here (/dev/input; the `input` group, or udev rules); looking for {:04x}:{:04x} or a name containing `{}`", cfg.vendor, cfg.product, cfg.name);
    }
    lines.join("\n")
}

/// The event device the configuration picks, if one is readable here (`quadd doctor`).
pub fn configured(cfg: &Gamepad) -> Option<PathBuf> {
    find(cfg, &None).map(|(p, _)| p)
}

/// Where the pad's inputs come from.
pub enum PadSource {
    /// A device, read on its own thread.
    Device { rx: Receiver<PadInput>, stop: Arc<AtomicBool>, thread: Option<std::thread::JoinHandle<()>>, gone: bool },
    /// A recording, played against the run's clock.
    Recording { inputs: Vec<(u64, PadInput)>, next: usize },
}

impl PadSource {
    pub fn recording(file: &Path) -> Result<PadSource, String> {
        let text = std::fs::read_to_string(file).map_err(|e| format!("{}: cannot read: {e}", file.display()))?;
        Ok(PadSource::Recording { inputs: parse_recording(&text, file)?, next: 0 })
    }

    /// Starts the device thread (`path`: a device to use instead of the configuration's).
    pub fn device(cfg: &Gamepad, path: Option<PathBuf>) -> PadSource {
        let (tx, rx) = channel();
        let stop = Arc::new(AtomicBool::new(false));
        let (cfg, s) = (cfg.clone(), stop.clone());
        let thread = std::thread::Builder::new().name("quadd-gamepad".into()).spawn(move || device_thread(&cfg, path, &s, &tx)).ok();
        PadSource::Device { rx, stop, thread, gone: false }
    }

    /// What arrived by `t_ns` (the run's time since its start).
    pub fn poll(&mut self, t_ns: u64, mut each: impl FnMut(PadInput)) {
        match self {
            PadSource::Device { rx, gone, .. } => loop {
                match rx.try_recv() {
                    Ok(i) => each(i),
                    Err(TryRecvError::Empty) => break,
                    Err(TryRecvError::Disconnected) => {
                        if !*gone {
                            *gone = true;
                            each(PadInput::Lost("the gamepad thread ended".into()));
                        }
                        break;
                    }
                }
            },
            PadSource::Recording { inputs, next } => {
                while *next < inputs.len() && inputs[*next].0 <= t_ns {
                    each(inputs[*next].1.clone());
                    *next += 1;
                }
            }
        }
    }
}

impl Drop for PadSource {
    fn drop(&mut self) {
        if let PadSource::Device { stop, thread, .. } = self {
            stop.store(true, Ordering::Relaxed);
            if let Some(t) = thread.take() {
                let _ = t.join();
            }
        }
    }
}

/// The device named by `path`, or else by the configuration's ids, or else by its name.
fn find(cfg: &Gamepad, path: &Option<PathBuf>) -> Option<(PathBuf, evdev::Device)> {
    if let Some(p) = path.clone().or_else(|| (!cfg.path.is_empty()).then(|| PathBuf::from(&cfg.path))) {
        return evdev::Device::open(&p).ok().map(|d| (p, d));
    }
    let all: Vec<(PathBuf, evdev::Device)> = evdev::enumerate().collect();
    let by_id = |d: &evdev::Device| d.input_id().vendor() == cfg.vendor && d.input_id().product() == cfg.product;
    let by_name = |d: &evdev::Device| !cfg.name.is_empty() && d.name().is_some_and(|n| n.contains(&cfg.name));
    let mut all = all.into_iter().filter(|(_, d)| d.supported_absolute_axes().is_some_and(|a| a.contains(evdev::AbsoluteAxisCode::ABS_X)));
    let v: Vec<_> = all.by_ref().collect();
    let pick = v.iter().position(|(_, d)| by_id(d)).or_else(|| v.iter().position(|(_, d)| by_name(d)))?;
    v.into_iter().nth(pick)
}

fn device_thread(cfg: &Gamepad, path: Option<PathBuf>, stop: &AtomicBool, tx: &std::sync::mpsc::Sender<PadInput>) {
    let mut last_look: Option<Instant> = None;
    while !stop.load(Ordering::Relaxed) {
        if last_look.is_some_and(|t| t.elapsed().as_secs_f64() < cfg.rescan_s) {
            std::thread::sleep(Duration::from_millis(50));
            continue;
        }
        last_look = Some(Instant::now());
        let Some((p, mut dev)) = find(cfg, &path) else { continue };
        if dev.set_nonblocking(true).is_err() {
            continue;
        }
        let mut ranges = Vec::new();
        let mut values = Vec::new();
        if let Ok(info) = dev.get_absinfo() {
            for (code, a) in info {
                ranges.push((code.0, a.minimum(), a.maximum()));
                values.push((code.0, a.value()));
            }
        }
        let name = format!("{} ({})", dev.name().unwrap_or("unnamed"), p.display());
        if tx.send(PadInput::Found { name, ranges, values }).is_err() {
            return;
        }
        let fd = std::os::fd::AsRawFd::as_raw_fd(&dev);
        let why = loop {
            if stop.load(Ordering::Relaxed) {
                return;
            }
            let mut pfd = libc::pollfd { fd, events: libc::POLLIN, revents: 0 };
            // SAFETY: one valid pollfd, a bounded timeout.
            let r = unsafe { libc::poll(&mut pfd, 1, 50) };
            if r < 0 {
                let e = std::io::Error::last_os_error();
                if e.kind() == std::io::ErrorKind::Interrupted {
                    continue;
                }
                break format!("poll: {e}");
            }
            if pfd.revents & (libc::POLLERR | libc::POLLHUP | libc::POLLNVAL) != 0 {
                break "the device went away".to_string();
            }
            if r == 0 {
                continue;
            }
            match dev.fetch_events() {
                Ok(events) => {
                    for e in events {
                        if tx.send(PadInput::Event { kind: e.event_type().0, code: e.code(), value: e.value() }).is_err() {
                            return;
                        }
                    }
                }
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {}
                Err(e) => break format!("read: {e}"),
            }
        };
        if tx.send(PadInput::Lost(why)).is_err() {
            return;
        }
    }
}

/// `quadd gamepad check FILE`: a recording through the mapping, the requests it makes, one per line.
pub fn check_recording(cfg: &quad_config::RobotConfig, file: &Path, json_out: bool) -> Result<String, String> {
    let inputs = parse_recording(&std::fs::read_to_string(file).map_err(|e| format!("{}: cannot read: {e}", file.display()))?, file)?;
    let mut pad = Pad::new(&cfg.gamepad, &cfg.teleop, cfg.stand.height_range_m);
    // the robot as if it did what it was asked at once (standing after a stand)
    let mut view = View { state: State::Idle, target_height_m: cfg.stand.height_m };
    let mut lines = Vec::new();
    let mut rows = Vec::new();
    let mut out = Vec::new();
    let end = inputs.last().map_or(0, |i| i.0).saturating_add(100_000_000);
    let mut k = 0;
    let mut t = 0u64;
    while t <= end {
        // idle (nothing held, nothing moving): jump to the next input
        if !pad.driving() && pad.height.is_none() && k < inputs.len() && inputs[k].0 > t {
            t = t.max(inputs[k].0 - inputs[k].0 % 2_500_000);
        }
        while k < inputs.len() && inputs[k].0 <= t {
            pad.input(&inputs[k].1, t, view, &mut out);
            k += 1;
        }
        pad.tick(t, view, &mut out);
        for a in out.drain(..) {
            match a {
                Action::Mode(Request::Stand) => view.state = State::Standing,
                Action::Mode(Request::Sit) => view.state = State::Idle,
                Action::Mode(Request::Home) => view.state = State::Folded,
                Action::Mode(Request::Posture(p)) => view.target_height_m = p.height_m.unwrap_or(view.target_height_m),
                Action::Estop => view.state = State::Estop,
                Action::Mode(Request::Clear) => view.state = State::Idle,
                _ => {}
            }
            let (path, r) = match a {
                Action::Estop => ("estop", Request::Estop),
                Action::Mode(r) => ("mode", r),
                Action::Stream(r) => ("stream", r),
            };
            lines.push(format!("{:9.3} s  {path:6}  {}", t as f64 * 1e-9, describe(&r)));
            rows.push(serde_json::json!({ "t": t as f64 * 1e-9, "path": path, "request": r.name(), "text": describe(&r) }));
        }
        t += 2_500_000;
    }
    if json_out {
        return Ok(serde_json::json!({ "file": file.display().to_string(), "inputs": inputs.len(), "actions": rows }).to_string());
    }
    Ok(format!("{}: {} inputs\n{}", file.display(), inputs.len(), lines.join("\n")))
}

fn describe(r: &Request) -> String {
    match r {
        Request::Walk { gait, velocity: v } => format!("walk {gait:?} vx {:+.3} m/s, vy {:+.3} m/s, yaw {:+.3} rad/s", v[0], v[1], v[2]),
        Request::Posture(p) => format!("posture height {:.4} m", p.height_m.unwrap_or(f64::NAN)),
        r => r.name().to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pad() -> Pad {
        let cfg = quad_config::RobotConfig::load(Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../../config/quad_v2.toml"))).unwrap();
        Pad::new(&cfg.gamepad, &cfg.teleop, cfg.stand.height_range_m)
    }
    fn ev(kind: u16, code: u16, value: i32) -> PadInput {
        PadInput::Event { kind, code, value }
    }
    const STANDING: View = View { state: State::Standing, target_height_m: 0.25 };

    #[test]
    fn sticks_read_through_the_dead_zone_without_a_step() {
        let mut p = pad();
        let mut out = Vec::new();
        p.input(&PadInput::Found { name: "t".into(), ranges: vec![(ABS_Y, -32768, 32767)], values: vec![] }, 0, STANDING, &mut out);
        // inside the dead zone (8 %): zero
        p.raw[0] = -2000;
        assert_eq!(p.stick(0), 0.0);
        // just past it: small, not a jump
        p.raw[0] = -(0.09 * 32767.5) as i32;
        assert!(p.stick(0) > 0.0 && p.stick(0) < 0.02, "{}", p.stick(0));
        // full forward (stick up is −32768): +1; full back: −1
        p.raw[0] = -32768;
        assert!((p.stick(0) - 1.0).abs() < 1e-4);
        p.raw[0] = 32767;
        assert!((p.stick(0) + 1.0).abs() < 1e-4);
    }

    #[test]
    fn walking_needs_the_deadman_and_its_release_stops() {
        let mut p = pad();
        let mut out = Vec::new();
        p.input(&ev(EV_ABS, ABS_Y, -32768), 0, STANDING, &mut out);
        p.tick(100_000_000, STANDING, &mut out);
        assert!(out.is_empty(), "sticks alone do nothing: {out:?}");
        p.input(&ev(EV_KEY, BTN_TR, 1), 200_000_000, STANDING, &mut out);
        let Some(Action::Stream(Request::Walk { velocity, gait: Gait::Trot })) = out.pop() else { panic!("{out:?}") };
        assert!((velocity[0] - 0.5).abs() < 1e-3 && velocity[1] == 0.0 && velocity[2] == 0.0, "{velocity:?}");
        // unchanged sticks: nothing new
        p.tick(300_000_000, STANDING, &mut out);
        assert!(out.is_empty());
        // a turn: a new sample (right stick left is −)
        p.input(&ev(EV_ABS, ABS_RX, -32768), 400_000_000, STANDING, &mut out);
        let Some(Action::Stream(Request::Walk { velocity, .. })) = out.pop() else { panic!() };
        assert!((velocity[2] - 1.0).abs() < 1e-3);
        p.input(&ev(EV_KEY, BTN_TR, 0), 500_000_000, STANDING, &mut out);
        assert_eq!(out, [Action::Mode(Request::Stop)]);
        out.clear();
        p.tick(600_000_000, STANDING, &mut out);
        assert!(out.is_empty(), "released: no more samples");
    }

    #[test]
    fn device_loss_stops_and_a_held_deadman_must_be_pressed_again() {
        let mut p = pad();
        let mut out = Vec::new();
        p.input(&ev(EV_KEY, BTN_TR, 1), 0, STANDING, &mut out);
        p.input(&ev(EV_ABS, ABS_X, 32767), 30_000_000, STANDING, &mut out);
        out.clear();
        p.input(&PadInput::Lost("unplugged".into()), 40_000_000, STANDING, &mut out);
        assert_eq!(out, [Action::Mode(Request::Stop)]);
        out.clear();
        // back, the deadman still down: not driving until pressed again
        p.input(&PadInput::Found { name: "t".into(), ranges: vec![], values: vec![(ABS_Y, -32768)] }, 1_000_000_000, STANDING, &mut out);
        p.tick(1_100_000_000, STANDING, &mut out);
        assert!(out.is_empty() && !p.driving());
        p.input(&ev(EV_KEY, BTN_TR, 1), 1_200_000_000, STANDING, &mut out);
        assert!(matches!(out[..], [Action::Stream(Request::Walk { .. })]), "{out:?}");
    }

    #[test]
    fn buttons_toggle_by_state_and_b_is_an_estop() {
        let mut p = pad();
        let mut out = Vec::new();
        let idle = View { state: State::Idle, target_height_m: 0.25 };
        p.input(&ev(EV_KEY, BTN_START, 1), 0, idle, &mut out);
        p.input(&ev(EV_KEY, BTN_START, 0), 1, idle, &mut out);
        p.input(&ev(EV_KEY, BTN_START, 1), 2, STANDING, &mut out);
        p.input(&ev(EV_KEY, BTN_SELECT, 1), 3, idle, &mut out);
        p.input(&ev(EV_KEY, BTN_SELECT, 1), 4, View { state: State::Folded, ..idle }, &mut out);
        p.input(&ev(EV_KEY, BTN_EAST, 1), 5, STANDING, &mut out);
        // a key's auto-repeat (value 2) is not a press
        p.input(&ev(EV_KEY, BTN_EAST, 2), 6, STANDING, &mut out);
        // A alone (next to B): nothing; A with the deadman held: clear
        p.input(&ev(EV_KEY, BTN_SOUTH, 1), 7, STANDING, &mut out);
        use Action::*;
        assert_eq!(out, [Mode(Request::Stand), Mode(Request::Sit), Mode(Request::Home), Mode(Request::Sit), Estop]);
        let estopped = View { state: State::Estop, target_height_m: 0.25 };
        p.input(&ev(EV_KEY, BTN_TR, 1), 8, estopped, &mut out);
        out.clear();
        p.input(&ev(EV_KEY, BTN_SOUTH, 1), 9, estopped, &mut out);
        assert_eq!(out, [Mode(Request::Clear)]);
        p.input(&ev(EV_KEY, BTN_TR, 0), 9, estopped, &mut out);
        out.clear();
        // Y switches the gait of the next walk
        out.clear();
        p.input(&ev(EV_KEY, BTN_WEST, 1), 10, STANDING, &mut out);
        p.input(&ev(EV_KEY, BTN_TR, 1), 20, STANDING, &mut out);
        assert!(matches!(out[..], [Stream(Request::Walk { gait: Gait::Crawl, .. })]), "{out:?}");
    }

    #[test]
    fn the_height_stick_integrates_within_the_configured_range_only_while_standing() {
        let mut p = pad();
        let mut out = Vec::new();
        p.input(&ev(EV_ABS, ABS_RY, -32768), 0, View { state: State::Idle, target_height_m: 0.25 }, &mut out);
        p.tick(1_000_000_000, View { state: State::Idle, target_height_m: 0.25 }, &mut out);
        assert!(out.is_empty(), "not standing: no posture");
        let mut v = STANDING;
        for k in 0..=400u64 {
            p.tick(1_000_000_000 + k * 10_000_000, v, &mut out);
            if let Some(Action::Mode(Request::Posture(pr))) = out.last() {
                v.target_height_m = pr.height_m.unwrap();
            }
        }
        let hs: Vec<f64> = out.iter().map(|a| if let Action::Mode(Request::Posture(pr)) = a { pr.height_m.unwrap() } else { panic!("{a:?}") }).collect();
        // 0.05 m/s at 50 Hz from 0.25 m: 1 mm a step, up to the range's top (0.30 m) and no further
        assert!((hs[0] - 0.251).abs() < 1e-9, "{hs:?}");
        assert!((50..=51).contains(&hs.len()) && *hs.last().unwrap() == 0.30, "{hs:?}");
        assert!(hs.windows(2).all(|w| w[1] > w[0]), "{hs:?}");
    }

    #[test]
    fn evtest_output_parses_with_ranges_and_its_errors_name_the_line() {
        let text = "Input driver version is 1.0.1\nInput device ID: bus 0x3 vendor 0x46d product 0xc21f version 0x305\nInput device name: \"Logitech Gamepad F710\"\nSupported events:\n  Event type 0 (EV_SYN)\n  Event type 1 (EV_KEY)\n    Event code 304 (BTN_SOUTH)\n  Event type 3 (EV_ABS)\n    Event code 1 (ABS_Y)\n      Value      0\n      Min   -1000\n      Max     1000\n      Fuzz      16\nProperties:\nTesting ... (interrupt to exit)\nEvent: time 1700000000.500000, type 1 (EV_KEY), code 315 (BTN_START), value 1\nEvent: time 1700000000.500000, -------------- SYN_REPORT ------------\nEvent: time 1700000001.250000, type 3 (EV_ABS), code 1 (ABS_Y), value -1000\nLost: time 1700000002.0\n";
        let r = parse_recording(text, Path::new("pad.txt")).unwrap();
        assert_eq!(r.len(), 4, "{r:?}");
        assert!(matches!(&r[0], (0, PadInput::Found { name, ranges, .. }) if name == "Logitech Gamepad F710" && ranges == &vec![(1, -1000, 1000)]));
        assert_eq!(r[1], (0, ev(EV_KEY, BTN_START, 1)));
        assert_eq!(r[2], (750_000_000, ev(EV_ABS, ABS_Y, -1000)));
        assert_eq!(r[3].0, 1_500_000_000);
        let e = parse_recording("Event: time 5.0, type 1 (EV_KEY), code x (BTN_START), value 1\n", Path::new("bad.txt")).unwrap_err();
        assert!(e.starts_with("bad.txt:1:") && e.contains("code"), "{e}");
        let e = parse_recording("Event: time 5.0, type 1, code 315, value 1\nEvent: time 4.0, type 1, code 315, value 0\n", Path::new("b.txt")).unwrap_err();
        assert!(e.starts_with("b.txt:2:"), "{e}");
        assert!(parse_recording("nothing here\n", Path::new("e.txt")).unwrap_err().contains("no `Event:` line"));
    }
}
