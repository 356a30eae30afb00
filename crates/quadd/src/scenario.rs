//! Scenario files: a scripted run (`config/scenarios/*.toml`), validated with
//! errors that name the file, the entry and the key.
//!
//! ```toml
//! duration = 16.0              # s; the run ends here, with no automatic shutdown
//! [world]                      # optional: friction, payload_kg, slope_deg (> 0: downhill along +x), seed, blocks, holes
//! blocks = [{ center = [0.5, 0.0], size = [0.4, 1.0], height = 0.03 }]   # m, ground frame
//! holes = [{ center = [0.8, 0.2], size = [0.15, 0.15], depth = 0.03 }]
//! [[at]]
//! t = 0.0
//! do = "stand"                 # stand | sit | posture | walk | stop | estop | clear
//! [[at]]
//! t = 6.0
//! do = "posture"
//! height = 0.28                # m; roll, pitch, yaw (rad) optional
//! [[at]]
//! t = 8.0
//! push = { force = [0.0, 30.0, 0.0], seconds = 0.2 }   # N, world frame, at the chassis
//! [[at]]
//! t = 9.0
//! fault = { servo = 23, kind = "silent" }  # silent | fault | stuck | brownout; or { bus = 2, kind = "error", persistent = true }; or { imu = "lost" }
//! ```

use std::path::{Path, PathBuf};

use quad_control::{Gait, PostureRequest, Request};
use serde::Deserialize;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawScenario {
    duration: f64,
    #[serde(default)]
    world: World,
    #[serde(default)]
    at: Vec<RawEntry>,
}

/// The simulated world's settings.
#[derive(Debug, Clone, Default, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct World {
    pub friction: Option<f64>,
    pub payload_kg: Option<f64>,
    /// The ground tilted about the world's y axis, degrees: positive goes downhill walking +x.
    pub slope_deg: Option<f64>,
    pub seed: Option<u64>,
    /// Raised rectangles on the ground, and sunk ones (axis-aligned, the ground's frame).
    #[serde(default)]
    pub blocks: Vec<Block>,
    #[serde(default)]
    pub holes: Vec<Hole>,
}

#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Block {
    pub center: [f64; 2],
    pub size: [f64; 2],
    pub height: f64,
}

#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Hole {
    pub center: [f64; 2],
    pub size: [f64; 2],
    pub depth: f64,
}

impl World {
    /// The blocks and holes as the simulator takes them.
    #[cfg(feature = "sim")]
    pub fn terrain(&self) -> [Option<quad_sim::world::Patch>; quad_sim::world::MAX_PATCHES] {
        let mut t = [None; quad_sim::world::MAX_PATCHES];
        let patches = self.blocks.iter().map(|b| (b.center, b.size, b.height)).chain(self.holes.iter().map(|h| (h.center, h.size, -h.depth)));
        for (slot, (center, size, height_m)) in t.iter_mut().zip(patches) {
            *slot = Some(quad_sim::world::Patch { center, size, height_m });
        }
        t
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawEntry {
    t: f64,
    #[serde(rename = "do")]
    action: Option<String>,
    height: Option<f64>,
    roll: Option<f64>,
    pitch: Option<f64>,
    yaw: Option<f64>,
    gait: Option<String>,
    velocity: Option<[f64; 3]>,
    push: Option<RawPush>,
    fault: Option<RawFault>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawPush {
    force: [f64; 3],
    seconds: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawFault {
    servo: Option<u8>,
    bus: Option<u8>,
    /// `imu = "lost"`: the IMU stops answering.
    imu: Option<String>,
    #[serde(default)]
    kind: String,
    #[serde(default)]
    persistent: bool,
}

/// What a servo fault injects.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ServoFaultKind {
    /// No longer on the bus.
    Silent,
    /// Reports a motor-driver fault (33) and stops.
    Fault,
    /// Its joint jams.
    Stuck,
    /// Its supply sags to 12 V (below the battery threshold, above the servo's own cut-off).
    Brownout,
}

/// An entry's action.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Action {
    Operator(Request),
    Push {
        force: [f64; 3],
        seconds: f64,
    },
    ServoFault {
        can_id: u8,
        kind: ServoFaultKind,
    },
    BusError {
        bus: u8,
        persistent: bool,
    },
    /// The IMU stops answering (for the rest of the run).
    ImuLost,
}

/// One scripted entry.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Entry {
    pub t: f64,
    pub action: Action,
}

impl Entry {
    /// The entry as the summary shows it.
    #[cfg_attr(not(feature = "sim"), allow(dead_code))]
    pub fn to_json(self) -> serde_json::Value {
        use serde_json::json;
        match self.action {
            Action::Operator(r) => {
                let mut v = json!({ "do": r.name() });
                match r {
                    Request::Posture(p) => {
                        for (k, x) in [("height", p.height_m), ("roll", p.roll_rad), ("pitch", p.pitch_rad), ("yaw", p.yaw_rad)] {
                            if let Some(x) = x {
                                v[k] = json!(x);
                            }
                        }
                    }
                    Request::Walk { gait, velocity } => {
                        v["gait"] = json!(match gait {
                            Gait::Trot => "trot",
                            Gait::Crawl => "crawl",
                        });
                        v["velocity"] = json!(velocity);
                    }
                    _ => {}
                }
                v
            }
            Action::Push { force, seconds } => json!({ "push": { "force": force, "seconds": seconds } }),
            Action::ServoFault { can_id, kind } => json!({ "fault": { "servo": can_id, "kind": format!("{kind:?}").to_lowercase() } }),
            Action::BusError { bus, persistent } => json!({ "fault": { "bus": bus, "kind": "error", "persistent": persistent } }),
            Action::ImuLost => json!({ "fault": { "imu": "lost" } }),
        }
    }
}

/// A validated scenario.
#[derive(Debug, Clone)]
pub struct Scenario {
    pub file: PathBuf,
    pub duration_s: f64,
    pub world: World,
    pub entries: Vec<Entry>,
}

/// The demo scenario (`config/scenarios/demo.toml`), built in for the built-in configuration.
pub const DEMO: &str = include_str!("../../../config/scenarios/demo.toml");

/// The longest scenario accepted, s (a day of simulated time).
const MAX_DURATION_S: f64 = 86_400.0;

impl Scenario {
    /// Reads and validates a scenario; `servo_ok(id)` and `bus_ok(bus)` say which
    /// servos and buses exist (from the servo map).
    pub fn load(path: &Path, servo_ok: &dyn Fn(u8) -> bool, bus_ok: &dyn Fn(u8) -> bool) -> Result<Self, String> {
        let f = path.display();
        let meta = std::fs::metadata(path).map_err(|e| format!("{f}: cannot read: {e}"))?;
        if meta.len() > 1 << 20 {
            return Err(format!("{f}: {} bytes is too large for a scenario (at most 1 MiB)", meta.len()));
        }
        let text = std::fs::read_to_string(path).map_err(|e| format!("{f}: cannot read: {e}"))?;
        Self::parse(&text, path, servo_ok, bus_ok)
    }

    pub fn parse(text: &str, path: &Path, servo_ok: &dyn Fn(u8) -> bool, bus_ok: &dyn Fn(u8) -> bool) -> Result<Self, String> {
        let f = path.display();
        let raw: RawScenario = toml::from_str(text).map_err(|e| format!("{f}: {}", e.to_string().trim_end()))?;
        if !(raw.duration.is_finite() && raw.duration > 0.0 && raw.duration <= MAX_DURATION_S) {
            return Err(format!("{f}: key `duration`: {} s must be a positive number of seconds up to {MAX_DURATION_S}", raw.duration));
        }
        let w = &raw.world;
        let check = |key: &str, v: Option<f64>, lo: f64, hi: f64, unit: &str| match v {
            Some(x) if !(x.is_finite() && (lo..=hi).contains(&x)) => Err(format!("{f}: key `world.{key}`: {x} {unit} is outside [{lo}, {hi}] {unit}")),
            _ => Ok(()),
        };
        check("friction", w.friction, 0.01, 2.0, "")?;
        check("payload_kg", w.payload_kg, 0.0, 15.0, "kg")?;
        check("slope_deg", w.slope_deg, -20.0, 20.0, "deg")?;
        // (the simulator's limit; a build without it runs no world)
        #[cfg(feature = "sim")]
        if w.blocks.len() + w.holes.len() > quad_sim::world::MAX_PATCHES {
            let n = w.blocks.len() + w.holes.len();
            return Err(format!("{f}: keys `world.blocks` and `world.holes`: {n} patches, at most {} in all", quad_sim::world::MAX_PATCHES));
        }
        let patches = w
            .blocks
            .iter()
            .enumerate()
            .map(|(i, b)| (format!("blocks[{i}]"), b.center, b.size, b.height, "height"))
            .chain(w.holes.iter().enumerate().map(|(i, h)| (format!("holes[{i}]"), h.center, h.size, h.depth, "depth")));
        for (key, center, size, h, hk) in patches {
            for (k, v) in center.iter().enumerate() {
                check(&format!("{key}.center[{k}]"), Some(*v), -50.0, 50.0, "m")?;
            }
            for (k, v) in size.iter().enumerate() {
                check(&format!("{key}.size[{k}]"), Some(*v), 0.01, 20.0, "m")?;
            }
            check(&format!("{key}.{hk}"), Some(h), 0.001, 0.2, "m")?;
        }
        let mut entries = Vec::with_capacity(raw.at.len());
        let mut last_t = f64::NEG_INFINITY;
        for (i, e) in raw.at.iter().enumerate() {
            let at = |key: &str, problem: String| format!("{f}: entry at[{i}] (t = {}): key `{key}`: {problem}", e.t);
            if !(e.t.is_finite() && e.t >= 0.0) {
                return Err(at("t", format!("{} s must be a time ≥ 0", e.t)));
            }
            if e.t <= last_t {
                return Err(at("t", format!("{} s is not after the previous entry's {last_t} s (times must increase)", e.t)));
            }
            if e.t >= raw.duration {
                return Err(at("t", format!("{} s is not before the scenario's end at {} s (an entry there would never act)", e.t, raw.duration)));
            }
            last_t = e.t;
            let kinds = e.action.is_some() as u8 + e.push.is_some() as u8 + e.fault.is_some() as u8;
            if kinds != 1 {
                return Err(at("do", "each entry has exactly one of `do`, `push` and `fault`".into()));
            }
            let posture_keys = [("height", e.height), ("roll", e.roll), ("pitch", e.pitch), ("yaw", e.yaw)];
            let only = |allowed: &[&str]| -> Result<(), String> {
                for (k, v) in posture_keys {
                    if v.is_some() && !allowed.contains(&k) {
                        return Err(at(k, format!("only a `posture` entry takes `{k}`")));
                    }
                }
                if !allowed.contains(&"gait") {
                    if e.gait.is_some() {
                        return Err(at("gait", "only a `walk` entry takes `gait`".into()));
                    }
                    if e.velocity.is_some() {
                        return Err(at("velocity", "only a `walk` entry takes `velocity`".into()));
                    }
                }
                Ok(())
            };
            let action = if let Some(a) = &e.action {
                let request = match a.as_str() {
                    "stand" => Request::Stand,
                    "sit" => Request::Sit,
                    "stop" => Request::Stop,
                    "estop" => Request::Estop,
                    "clear" => Request::Clear,
                    "home" => Request::Home,
                    "posture" => {
                        only(&["height", "roll", "pitch", "yaw"])?;
                        for (k, v) in posture_keys {
                            if let Some(x) = v
                                && !x.is_finite()
                            {
                                return Err(at(k, format!("{x} is not a number")));
                            }
                        }
                        if posture_keys.iter().all(|(_, v)| v.is_none()) {
                            return Err(at("do", "a `posture` entry needs at least one of height, roll, pitch, yaw".into()));
                        }
                        Request::Posture(PostureRequest { height_m: e.height, roll_rad: e.roll, pitch_rad: e.pitch, yaw_rad: e.yaw })
                    }
                    "walk" => {
                        only(&["gait"])?;
                        let gait = match e.gait.as_deref() {
                            Some("trot") | None => Gait::Trot,
                            Some("crawl") => Gait::Crawl,
                            Some(g) => return Err(at("gait", format!("`{g}`: expected trot or crawl"))),
                        };
                        let velocity = e.velocity.ok_or_else(|| at("velocity", "a `walk` entry needs velocity = [vx, vy, yaw_rate]".into()))?;
                        if !velocity.iter().all(|v| v.is_finite()) {
                            return Err(at("velocity", format!("{velocity:?} is not three numbers")));
                        }
                        Request::Walk { gait, velocity }
                    }
                    other => return Err(at("do", format!("`{other}`: expected stand, sit, home, posture, walk, stop, estop or clear"))),
                };
                if !matches!(request, Request::Posture(_) | Request::Walk { .. }) {
                    only(&[])?;
                }
                Action::Operator(request)
            } else if let Some(p) = &e.push {
                only(&[])?;
                if !p.force.iter().all(|x| x.is_finite() && x.abs() <= 1000.0) {
                    return Err(at("push.force", format!("{:?} N: each component must be a number within ±1000 N", p.force)));
                }
                if !(p.seconds.is_finite() && p.seconds > 0.0 && p.seconds <= 10.0) {
                    return Err(at("push.seconds", format!("{} s must be in (0, 10]", p.seconds)));
                }
                Action::Push { force: p.force, seconds: p.seconds }
            } else {
                only(&[])?;
                let fl = e.fault.as_ref().expect("one of the three");
                if let Some(imu) = &fl.imu {
                    if fl.servo.is_some() || fl.bus.is_some() || !fl.kind.is_empty() || fl.persistent {
                        return Err(at("fault.imu", "an IMU fault takes no servo, bus, kind or persistent".into()));
                    }
                    if imu != "lost" {
                        return Err(at("fault.imu", format!("`{imu}`: expected lost")));
                    }
                    entries.push(Entry { t: e.t, action: Action::ImuLost });
                    continue;
                }
                match (fl.servo, fl.bus, fl.kind.as_str()) {
                    (Some(_), Some(_), _) => return Err(at("fault", "name a servo or a bus, not both".into())),
                    (None, Some(bus), "error") => {
                        if !bus_ok(bus) {
                            return Err(at("fault.bus", format!("no bus {bus} in the servo map")));
                        }
                        Action::BusError { bus, persistent: fl.persistent }
                    }
                    (None, Some(_), k) => return Err(at("fault.kind", format!("`{k}`: a bus fault's kind is `error`"))),
                    (Some(id), None, k) => {
                        if !servo_ok(id) {
                            return Err(at("fault.servo", format!("no servo with CAN id {id} in the servo map")));
                        }
                        if fl.persistent {
                            return Err(at("fault.persistent", "only a bus error takes `persistent`".into()));
                        }
                        let kind = match k {
                            "silent" => ServoFaultKind::Silent,
                            "fault" => ServoFaultKind::Fault,
                            "stuck" => ServoFaultKind::Stuck,
                            "brownout" => ServoFaultKind::Brownout,
                            k => return Err(at("fault.kind", format!("`{k}`: expected silent, fault, stuck or brownout"))),
                        };
                        Action::ServoFault { can_id: id, kind }
                    }
                    (None, None, _) => return Err(at("fault", "name a `servo` (CAN id) or a `bus`".into())),
                }
            };
            entries.push(Entry { t: e.t, action });
        }
        Ok(Scenario { file: path.to_path_buf(), duration_s: raw.duration, world: raw.world, entries })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<Scenario, String> {
        Scenario::parse(text, Path::new("s.toml"), &|id| id == 23, &|b| b == 2)
    }

    #[test]
    fn a_full_scenario_parses() {
        let s = parse(
            "duration = 16.0\n[world]\nfriction = 0.5\n[[at]]\nt = 0.0\ndo = \"stand\"\n[[at]]\nt = 6.0\ndo = \"posture\"\nheight = 0.28\n[[at]]\nt = 8.0\npush = { force = [0.0, 30.0, 0.0], seconds = 0.2 }\n[[at]]\nt = 9.0\nfault = { servo = 23, kind = \"silent\" }\n[[at]]\nt = 10.0\nfault = { bus = 2, kind = \"error\", persistent = true }\n[[at]]\nt = 12.0\ndo = \"sit\"\n",
        )
        .unwrap();
        assert_eq!(s.entries.len(), 6);
        assert_eq!(s.world.friction, Some(0.5));
        #[cfg(feature = "sim")]
        {
            let t = parse("duration = 5.0\n[world]\nblocks = [{ center = [0.5, 0.0], size = [0.4, 1.0], height = 0.03 }]\nholes = [{ center = [0.8, 0.2], size = [0.15, 0.15], depth = 0.03 }]\n")
                .unwrap()
                .world
                .terrain();
            assert_eq!(t[0].map(|p| p.height_m), Some(0.03));
            assert_eq!(t[1].map(|p| (p.center, p.height_m)), Some(([0.8, 0.2], -0.03)));
            assert!(t[2].is_none());
        }
        assert_eq!(s.entries[1].action, Action::Operator(Request::Posture(PostureRequest { height_m: Some(0.28), ..Default::default() })));
        assert_eq!(s.entries[4].action, Action::BusError { bus: 2, persistent: true });
    }

    #[test]
    fn bad_scenarios_name_the_entry_and_key() {
        let cases = [
            ("duration = 5.0\n[[at]]\nt = 1.0\ndo = \"stand\"\n[[at]]\nt = 1.0\ndo = \"sit\"\n", "at[1]", "`t`"),
            ("duration = 5.0\n[[at]]\nt = 6.0\ndo = \"stand\"\n", "at[0]", "not before"),
            ("duration = 5.0\n[[at]]\nt = 5.0\ndo = \"stand\"\n", "at[0]", "not before"),
            ("duration = 5.0\n[[at]]\nt = 1.0\ndo = \"dance\"\n", "at[0]", "`do`"),
            ("duration = 5.0\n[[at]]\nt = 1.0\ndo = \"stand\"\nheight = 0.2\n", "at[0]", "`height`"),
            ("duration = 5.0\n[[at]]\nt = 1.0\nfault = { servo = 99, kind = \"silent\" }\n", "at[0]", "fault.servo"),
            ("duration = 5.0\n[[at]]\nt = 1.0\nfault = { servo = 23, kind = \"melt\" }\n", "at[0]", "fault.kind"),
            ("duration = 5.0\n[[at]]\nt = 1.0\npush = { force = [0.0, 1e9, 0.0], seconds = 0.2 }\n", "at[0]", "push.force"),
            ("duration = nan\n", "s.toml", "duration"),
            ("duration = 5.0\n[[at]]\nt = 1.0\ndo = \"stand\"\nspeed = 2\n", "s.toml", "speed"),
            ("duration = 5.0\n[world]\nfriction = -1.0\n", "s.toml", "world.friction"),
            ("duration = 5.0\n[world]\nholes = [{ center = [1.0, 0.0], size = [0.2, 0.2], depth = 0.5 }]\n", "s.toml", "world.holes[0].depth"),
            ("duration = 5.0\n[world]\nblocks = [{ center = [1.0, 0.0], size = [0.0, 0.2], height = 0.03 }]\n", "s.toml", "world.blocks[0].size[0]"),
            ("duration = 5.0\n[[at]]\nt = 1.0\ndo = \"walk\"\n", "at[0]", "velocity"),
        ];
        for (text, a, b) in cases {
            let e = parse(text).unwrap_err();
            assert!(e.contains("s.toml") && e.contains(a) && e.contains(b), "{text:?}: {e}");
        }
    }
}
