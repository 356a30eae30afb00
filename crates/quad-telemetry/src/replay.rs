//! Replay: the controller rebuilt from the configuration and URDF a log
//! carries, fed every logged cycle input in order; each output compared bit
//! for bit with the logged one. The cycle function is deterministic (all its
//! state in one struct, no clock, no I/O), so a complete log replays exactly;
//! the first difference names the cycle and the field.

use std::path::Path;

use quad_config::{RobotConfig, parse_urdf};
use quad_control::{ControlParams, Controller};

use crate::frame::{CycleFrame, CycleOut};
use crate::log::{CONFIG_ATTACHMENT, CYCLE_TOPIC, LogError, URDF_ATTACHMENT, read};

#[derive(Debug, Clone)]
pub struct Divergence {
    pub cycle: u64,
    pub time_ns: u64,
    /// The first differing output field, e.g. `commands[servo 3]` or `record.state`.
    pub field: String,
}

#[derive(Debug, Clone, Default)]
pub struct ReplayReport {
    pub cycles: u64,
    pub first_divergence: Option<Divergence>,
    /// Cycles that differed (after the first, the controller's state differs too).
    pub diverged_cycles: u64,
    /// Where the file was damaged, if it was (the cycles before it were replayed).
    pub damage: Option<String>,
    pub complete_file: bool,
    pub wall_s: f64,
    pub log_s: f64,
}

/// Replays a log. Refuses logs that cannot replay exactly: one that does not
/// start at the run's first cycle, or misses cycles (a subscriber that fell
/// behind), naming the cycle.
pub fn replay(path: &Path) -> Result<ReplayReport, LogError> {
    let fmt = |what: String| LogError::Format { file: path.to_path_buf(), what };
    let wall = std::time::Instant::now();
    let mut ctrl: Option<Controller> = None;
    let mut rep = ReplayReport::default();
    let mut last_cycle = 0u64;
    let (mut t_first, mut t_last) = (None, 0u64);
    let read_report = read(path, |m| {
        if m.topic != CYCLE_TOPIC {
            return Ok(());
        }
        let f = CycleFrame::from_bytes(m.data).map_err(|e| format!("cycle frame: {e}"))?;
        if ctrl.is_none() {
            ctrl = Some(build(m.attachments, m.metadata)?);
            if f.cycle != 1 {
                return Err(format!("the log starts at cycle {}; replay needs the run from its first cycle (record with `quadd run --log`)", f.cycle));
            }
        } else if f.cycle <= last_cycle {
            return Err(format!("cycle {} follows cycle {last_cycle}: the log's cycles go backwards", f.cycle));
        } else if f.cycle != last_cycle + 1 {
            return Err(format!("cycles {}..{} are missing from the log; replay needs every cycle", last_cycle + 1, f.cycle - 1));
        }
        last_cycle = f.cycle;
        let input = f.input.to_input().map_err(|e| format!("cycle {}: {e}", f.cycle))?;
        let out = ctrl.as_mut().expect("built above").step(&input);
        let again = CycleOut::from_output(&out);
        if let Some(field) = again.first_difference(&f.output) {
            rep.diverged_cycles += 1;
            if rep.first_divergence.is_none() {
                rep.first_divergence = Some(crate::replay::Divergence { cycle: f.cycle, time_ns: f.input.time_ns, field });
            }
        }
        rep.cycles += 1;
        t_first.get_or_insert(f.input.time_ns);
        t_last = f.input.time_ns;
        Ok(())
    })?;
    if rep.cycles == 0 && read_report.damage.is_none() {
        return Err(fmt("the log holds no cycle".into()));
    }
    rep.damage = read_report.damage.map(|d| d.to_string());
    rep.complete_file = read_report.complete;
    rep.wall_s = wall.elapsed().as_secs_f64();
    rep.log_s = t_last.saturating_sub(t_first.unwrap_or(t_last)) as f64 * 1e-9;
    Ok(rep)
}

/// Loop periods a run can have had (`quadd run --rate` takes (0, 10 kHz]; the
/// controller's timers need a positive, finite one).
pub const PERIOD_RANGE_S: std::ops::RangeInclusive<f64> = 1e-4..=1.0;

/// A loop period from a log's metadata, checked.
pub fn checked_period_s(p: f64) -> Result<f64, String> {
    if PERIOD_RANGE_S.contains(&p) {
        Ok(p)
    } else {
        Err(format!("the log's metadata gives a loop period of {p} s (period_s_bits); a run's is in [{}, {}] s: not a log quadd wrote", PERIOD_RANGE_S.start(), PERIOD_RANGE_S.end()))
    }
}

/// The controller as the run built it, from the log's attachments and metadata.
pub fn build(attachments: &std::collections::BTreeMap<String, Vec<u8>>, md: &std::collections::BTreeMap<String, String>) -> Result<Controller, String> {
    let text = |name: &str| -> Result<&str, String> {
        let b = attachments.get(name).ok_or_else(|| format!("the log has no `{name}` attachment"))?;
        std::str::from_utf8(b).map_err(|_| format!("the `{name}` attachment is not UTF-8"))
    };
    let cfg = RobotConfig::parse(text(CONFIG_ATTACHMENT)?, Path::new(CONFIG_ATTACHMENT)).map_err(|e| e.to_string())?;
    let urdf = parse_urdf(text(URDF_ATTACHMENT)?, Path::new(URDF_ATTACHMENT)).map_err(|e| e.to_string())?;
    cfg.check_against_urdf(&urdf).map_err(|e| e.to_string())?;
    let (mut params, model) = ControlParams::new(&cfg, &urdf).map_err(|e| e.to_string())?;
    let bits = md.get("period_s_bits").and_then(|b| u64::from_str_radix(b, 16).ok()).ok_or("the log's metadata has no period_s_bits")?;
    params.period_s = checked_period_s(f64::from_bits(bits))?;
    params.imu_available = match md.get("imu_available").map(String::as_str) {
        Some("true") => true,
        Some("false") => false,
        _ => return Err("the log's metadata has no imu_available".into()),
    };
    Ok(Controller::new(params, model))
}
