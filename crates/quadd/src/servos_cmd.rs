//! `quadd servos provision`: the configuration's `conf set` lines written to
//! every servo over the diagnostic channel, read back with `conf get`, and
//! stored with `conf write`; the check `quadd run` makes before it moves
//! anything: every servo's configuration as the file says, or a refusal that
//! names the servo and the key; and `quadd servos jog` (jog.rs), bring-up on the stand.

use std::path::{Path, PathBuf};

use clap::Subcommand;
use quad_can::diagnostic::command;
use quad_can::fdcanusb::FdcanusbTransport;
use quad_can::socketcan::SocketCanTransport;
use quad_can::{ServoAddress, Transport};
use quad_config::RobotConfig;

/// How a servo tool reaches the servos: exactly one of these.
#[derive(clap::Args, Debug, Clone)]
#[group(required = true, multiple = false)]
pub struct LinkArgs {
    /// SocketCAN interfaces, one per bus in bus order.
    #[arg(long, value_delimiter = ',')]
    socketcan: Option<Vec<String>>,
    /// fdcanusb devices, one per bus in bus order.
    #[arg(long, value_delimiter = ',')]
    fdcanusb: Option<Vec<PathBuf>>,
    /// The robot's pi3hat (its buses JC1–JC4 over spidev). Not yet run on hardware.
    #[arg(long)]
    pi3hat: bool,
}

impl LinkArgs {
    /// Opens the chosen transport for the map's buses.
    pub fn open(&self, cfg: &RobotConfig) -> Result<Box<dyn Transport>, String> {
        let buses = cfg.servo_map().buses();
        let pair = |devices: Vec<String>, flag: &str| crate::rt_run::pair(&buses, devices, flag);
        match (&self.socketcan, &self.fdcanusb, self.pi3hat) {
            (Some(i), _, _) => {
                let p = pair(i.clone(), "--socketcan")?;
                let refs: Vec<(u8, &str)> = p.iter().map(|(b, d)| (*b, d.as_str())).collect();
                Ok(Box::new(SocketCanTransport::open(&refs).map_err(|e| e.to_string())?))
            }
            (_, Some(f), _) => {
                let p = pair(f.iter().map(|d| d.display().to_string()).collect(), "--fdcanusb")?;
                let refs: Vec<(u8, &str)> = p.iter().map(|(b, d)| (*b, d.as_str())).collect();
                Ok(Box::new(FdcanusbTransport::open(&refs, false).map_err(|e| e.to_string())?))
            }
            (_, _, true) => {
                crate::rt_run::check_pi3hat_buses(&buses)?;
                Ok(Box::new(crate::rt_run::open_pi3hat(&buses, &cfg.imu)?))
            }
            _ => Err("name the servos' transport: --socketcan, --fdcanusb or --pi3hat".into()),
        }
    }
}

#[derive(Subcommand)]
pub enum ServosCommand {
    /// Write the configuration's `conf set` lines to every servo, read them back, `conf write`.
    Provision {
        /// Only read every servo's values and say which differ; change nothing.
        #[arg(long)]
        dry_run: bool,
        #[command(flatten)]
        link: LinkArgs,
    },
    /// Bring-up on the stand: move one joint a little, slowly, at reduced torque, and
    /// back; its zero and direction checked against the configuration (see the README's
    /// first-motion checklist). Fails on a wrong direction or a move not made.
    Jog {
        /// The servo's CAN id (from the configuration's servo map).
        #[arg(long)]
        servo: u8,
        /// How far, rad (the sign is chosen to stay inside the joint's range).
        #[arg(long, default_value_t = 0.15, allow_hyphen_values = true)]
        rad: f64,
        /// The most torque the servo may use, N·m.
        #[arg(long, default_value_t = 4.0, allow_hyphen_values = true)]
        max_torque: f64,
        /// How long the jogged pose is held, s.
        #[arg(long, default_value_t = 1.0, allow_hyphen_values = true)]
        hold: f64,
        /// Move nothing: the robot lies in its resting pose, as it powers up; check the
        /// servo's leg's readings against that pose (zero, up to whole rotor turns; and
        /// sign, for joints that do not rest near a whole rotor turn).
        #[arg(long)]
        at_rest: bool,
        /// Having watched the foot move as printed: a jog whose direction gravity cannot
        /// tell passes (without it, a terminal asks; anything else fails).
        #[arg(long)]
        yes: bool,
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        link: LinkArgs,
    },
}

/// One console exchange's time limit, ns.
const CONSOLE_TIMEOUT_NS: u64 = 100_000_000;

/// A servo whose configuration differs from the file.
#[derive(Debug, Clone, PartialEq)]
pub struct Mismatch {
    pub can_id: u8,
    pub bus: u8,
    pub key: String,
    pub want: f64,
    /// What the servo said (its value, or its console's error).
    pub got: String,
}

impl std::fmt::Display for Mismatch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "servo {} (bus {}): `{}` is {} where the configuration says {}", self.can_id, self.bus, self.key, self.got, self.want)
    }
}

/// Equal as the servo prints them (six decimals), NaN equal to NaN.
fn same(want: f64, got: &str) -> bool {
    match got.trim().parse::<f64>() {
        Ok(v) if v.is_nan() || want.is_nan() => v.is_nan() && want.is_nan(),
        Ok(v) => (v - want).abs() <= 1e-6 * want.abs().max(1.0),
        Err(_) => false,
    }
}

/// Reads every configured key back from every servo; the ones that differ.
pub fn verify<T: Transport>(t: &mut T, cfg: &RobotConfig) -> Result<Vec<Mismatch>, String> {
    let mut out = Vec::new();
    for e in cfg.servo_map().entries() {
        let addr = ServoAddress { bus: e.bus, id: e.can_id };
        for c in &cfg.servo.conf_set {
            let got = match command(t, addr, &format!("conf get {}", c.key), CONSOLE_TIMEOUT_NS) {
                Ok(v) => v,
                Err(quad_can::diagnostic::DiagnosticError::Refused { answer, .. }) => answer,
                Err(e) => return Err(e.to_string()),
            };
            if !same(c.value, &got) {
                out.push(Mismatch { can_id: e.can_id, bus: e.bus, key: c.key.clone(), want: c.value, got });
            }
        }
    }
    Ok(out)
}

fn provision<T: Transport>(t: &mut T, cfg: &RobotConfig, dry_run: bool) -> Result<(String, bool), String> {
    let before = verify(t, cfg)?;
    let n = cfg.servo_map().entries().len() * cfg.servo.conf_set.len();
    if dry_run {
        let mut s = format!("dry run: {} of {n} values differ", before.len());
        for m in &before {
            s.push_str(&format!("\n  {m}"));
        }
        return Ok((s, before.is_empty()));
    }
    for e in cfg.servo_map().entries() {
        let addr = ServoAddress { bus: e.bus, id: e.can_id };
        for c in &cfg.servo.conf_set {
            command(t, addr, &c.to_string(), CONSOLE_TIMEOUT_NS).map_err(|e| e.to_string())?;
        }
    }
    let after = verify(t, cfg)?;
    if !after.is_empty() {
        let list: Vec<String> = after.iter().map(|m| m.to_string()).collect();
        return Err(format!("written, but {} value(s) read back differently:\n  {}", after.len(), list.join("\n  ")));
    }
    for e in cfg.servo_map().entries() {
        command(t, ServoAddress { bus: e.bus, id: e.can_id }, "conf write", CONSOLE_TIMEOUT_NS).map_err(|e| e.to_string())?;
    }
    Ok((format!("provisioned {} servos: {} values written ({} had differed), read back, stored with `conf write`", cfg.servo_map().entries().len(), n, before.len()), true))
}

pub fn run(config: Option<&Path>, cmd: ServosCommand) -> Result<(String, bool), String> {
    // real servos: the configuration on disk, never the built-in copy
    let cfg = crate::load_config(config, false)?;
    match cmd {
        ServosCommand::Provision { dry_run, link } => provision(&mut link.open(&cfg)?, &cfg, dry_run),
        ServosCommand::Jog { servo, rad, max_torque, hold, at_rest, yes, json, link } => {
            let opts = crate::jog::JogOptions { can_id: servo, distance_rad: rad, max_torque_nm: max_torque, hold_s: hold, at_rest, yes };
            // (the options are checked before any device is opened)
            crate::jog::check(&cfg, &opts)?;
            crate::jog::jog(link.open(&cfg)?, &cfg, opts, json)
        }
    }
}
