//! The daemon's side of telemetry: the in-daemon logger thread (lockstep runs
//! wait for it; real-time runs never do), the log metadata a run writes, and
//! `quadd log info | export` and `quadd replay`.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use clap::Subcommand;
use crossbeam_queue::ArrayQueue;
use quad_config::{LEGS, RobotConfig, SERVOS};
use quad_control::ControlParams;
use quad_telemetry::CycleFrame;
use quad_telemetry::frame::{name_str, state_of, step_of};
use quad_telemetry::log::{CYCLE_TOPIC, LogMeta, LogOptions, LogWriter, WriteStats};
use serde_json::json;

/// The joints' URDF names in servo order.
pub fn joint_names(cfg: &RobotConfig) -> [String; SERVOS] {
    std::array::from_fn(|i| cfg.legs[i / 3].joints[i % 3].clone())
}

pub fn log_meta(cfg: &RobotConfig, params: &ControlParams, rate_hz: f64, source: &str) -> Result<LogMeta, String> {
    Ok(LogMeta {
        config_text: cfg.text.clone(),
        urdf_text: cfg.urdf_text().map_err(|e| e.to_string())?,
        joint_names: joint_names(cfg),
        rate_hz,
        source: source.to_string(),
        period_s: params.period_s,
        imu_available: params.imu_available,
    })
}

/// How frames reach the logger thread.
pub enum Feed {
    /// Lockstep: the loop blocks when the logger is behind, so the log holds every cycle.
    #[cfg_attr(not(feature = "sim"), allow(dead_code))]
    Blocking(std::sync::mpsc::Receiver<CycleFrame>),
    /// Real time: the loop never waits; a full queue drops its oldest frame and
    /// the log counts the gap from the cycle numbers.
    Queue(Arc<ArrayQueue<CycleFrame>>, Arc<AtomicBool>),
}

/// The logger on a thread of its own (never the real-time one).
pub struct Logger {
    handle: std::thread::JoinHandle<Result<WriteStats, String>>,
}

impl Logger {
    pub fn spawn(path: PathBuf, meta: LogMeta, opts: LogOptions, feed: Feed) -> Result<Logger, String> {
        // create the file now, so that a bad path is an error before the run
        let mut w = LogWriter::create(&path, meta, opts).map_err(|e| e.to_string())?;
        let handle = std::thread::Builder::new()
            .name("logger".into())
            .spawn(move || -> Result<WriteStats, String> {
                match feed {
                    Feed::Blocking(rx) => {
                        for f in rx {
                            w.cycle(&f).map_err(|e| e.to_string())?;
                        }
                    }
                    Feed::Queue(q, done) => loop {
                        let mut any = false;
                        while let Some(f) = q.pop() {
                            w.cycle(&f).map_err(|e| e.to_string())?;
                            any = true;
                        }
                        if done.load(Ordering::Acquire) && q.is_empty() {
                            break;
                        }
                        if !any {
                            // the periodic flush happens inside `cycle`; an idle loop flushes when due
                            w.flush_if_due().map_err(|e| e.to_string())?;
                            std::thread::sleep(std::time::Duration::from_millis(2));
                        }
                    },
                }
                w.finish().map_err(|e| e.to_string())
            })
            .map_err(|e| e.to_string())?;
        Ok(Logger { handle })
    }

    pub fn join(self) -> Result<WriteStats, String> {
        self.handle.join().map_err(|_| "the logger thread panicked".to_string())?
    }
}

#[derive(Subcommand)]
pub enum LogCommand {
    /// What a log holds: channels and counts, duration, gaps and dropped cycles, damage.
    Info {
        file: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// The cycles as CSV (one row per cycle) for spreadsheets.
    Export {
        file: PathBuf,
        /// CSV (the only format).
        #[arg(long)]
        csv: bool,
        /// Write here instead of stdout.
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

pub fn run_log(cmd: LogCommand) -> Result<(String, bool), String> {
    match cmd {
        LogCommand::Info { file, json } => info(&file, json),
        LogCommand::Export { file, csv: _, out } => export(&file, out.as_deref()).map(|t| (t, true)),
    }
}

fn info(file: &Path, as_json: bool) -> Result<(String, bool), String> {
    let mut cycles = 0u64;
    let (mut first, mut last) = (None::<(u64, u64)>, None::<(u64, u64)>);
    let mut dropped = 0u64;
    let mut gaps: Vec<(u64, u64)> = Vec::new();
    let mut bad_frames = 0u64;
    let mut states: Vec<(f64, &'static str)> = Vec::new();
    let report = quad_telemetry::log::read(file, |m| {
        if m.topic != CYCLE_TOPIC {
            return Ok(());
        }
        let Ok(f) = CycleFrame::from_bytes(m.data) else {
            bad_frames += 1;
            return Ok(());
        };
        if let Some((c, _)) = last
            && f.cycle > c.saturating_add(1)
        {
            dropped = dropped.saturating_add(f.cycle - c - 1);
            if gaps.len() < 100 {
                gaps.push((c + 1, f.cycle - 1));
            }
        }
        let name = state_of(f.output.record.state).map_or("?", |s| s.name());
        if states.last().is_none_or(|s| s.1 != name) {
            states.push((f.input.time_ns as f64 * 1e-9, name));
        }
        first.get_or_insert((f.cycle, f.input.time_ns));
        last = Some((f.cycle, f.input.time_ns));
        cycles += 1;
        Ok(())
    })
    .map_err(|e| e.to_string())?;
    let duration = match (first, last) {
        (Some(a), Some(b)) => b.1.saturating_sub(a.1) as f64 * 1e-9,
        _ => 0.0,
    };
    let j = json!({
        "file": file.display().to_string(),
        "bytes": report.bytes,
        "complete": report.complete,
        "damage": report.damage.as_ref().map(|d| d.to_string()),
        "metadata": report.metadata,
        "attachments": report.attachments.iter().map(|(k, v)| json!({"name": k, "bytes": v.len()})).collect::<Vec<_>>(),
        "channels": report.counts,
        "cycles": cycles,
        "first_cycle": first.map(|f| f.0),
        "last_cycle": last.map(|l| l.0),
        "duration_s": duration,
        "dropped_cycles": dropped,
        "gaps": gaps.iter().map(|g| json!([g.0, g.1])).collect::<Vec<_>>(),
        "unreadable_frames": bad_frames,
        "states": states.iter().map(|s| json!({"t": s.0, "state": s.1})).collect::<Vec<_>>(),
    });
    let ok = report.damage.is_none() && bad_frames == 0;
    if as_json {
        return Ok((serde_json::to_string_pretty(&j).map_err(|e| e.to_string())?, ok));
    }
    let mut s = format!("{}: {} bytes, {}\n", file.display(), report.bytes, if report.complete { "complete (summary and footer, every CRC checked)" } else { "INCOMPLETE" });
    if let Some(d) = &report.damage {
        s += &format!("  damage {d}; everything before it was read\n");
    }
    s += &format!(
        "  cycles {cycles} (#{}..#{}), {duration:.3} s, {dropped} dropped in {} gap(s){}\n",
        first.map_or(0, |f| f.0),
        last.map_or(0, |l| l.0),
        gaps.len(),
        if bad_frames > 0 { format!(", {bad_frames} unreadable frame(s)") } else { String::new() }
    );
    s += "  channels:\n";
    for (k, v) in &report.counts {
        s += &format!("    {k:<18} {v}\n");
    }
    s += "  attachments:";
    for (k, v) in &report.attachments {
        s += &format!(" {k} ({} bytes)", v.len());
    }
    s += &format!("\n  source: {}", report.metadata.get("source").map_or("?", |s| s.as_str()));
    s += "\n  states:";
    for (t, n) in states.iter().take(40) {
        s += &format!(" {n}@{t:.2}s");
    }
    Ok((s, ok))
}

fn export(file: &Path, out: Option<&Path>) -> Result<String, String> {
    use std::io::Write as _;
    let mut w: Box<dyn std::io::Write> = match out {
        Some(p) => Box::new(std::io::BufWriter::new(std::fs::File::create(p).map_err(|e| format!("{}: {e}", p.display()))?)),
        None => Box::new(std::io::BufWriter::new(std::io::stdout())),
    };
    let mut head = String::from("cycle,time_s,state,step,homed,fault,height_m,roll_rad,pitch_rad,yaw_rad,static_margin_m,margin_k,battery_v");
    for i in 0..SERVOS {
        head += &format!(",q{i}_rad,q{i}_cmd_rad,tau{i}_nm,tau{i}_ff_nm,temp{i}_c");
    }
    for l in 0..LEGS {
        head += &format!(",contact{l},foot{l}_x_m,foot{l}_y_m,foot{l}_z_m,foot{l}_fz_plan_n,foot{l}_fz_sensed_n");
    }
    head += ",touchdowns_early,touchdowns_late,ground_not_found,wake_late_us,bus_us,compute_us\n";
    let mut io_err = None;
    let mut rows = 0u64;
    let report = quad_telemetry::log::read(file, |m| {
        if m.topic != CYCLE_TOPIC {
            return Ok(());
        }
        let f = CycleFrame::from_bytes(m.data).map_err(|e| e.to_string())?;
        let r = &f.output.record;
        let mut line = if rows == 0 { head.clone() } else { String::new() };
        line += &format!(
            "{},{:.9},{},{},{},{},{},{},{},{},{},{},{}",
            f.cycle,
            f.input.time_ns as f64 * 1e-9,
            state_of(r.state).map_or("?", |s| s.name()),
            step_of(r.step).name(),
            r.homed,
            r.fault_kind().unwrap_or(""),
            r.est_height_m,
            r.est_rpy_rad[0],
            r.est_rpy_rad[1],
            r.est_rpy_rad[2],
            r.static_margin_m,
            r.margin_k,
            r.est_battery_v
        );
        for i in 0..SERVOS {
            let s = &f.input.servos[i];
            line += &format!(",{},{},{},{},{}", s.position_rad, r.q_cmd_rad[i], s.torque_nm, r.tau_ff_nm[i], s.temperature_c);
        }
        for l in 0..LEGS {
            let f = r.est_feet_m[l];
            line += &format!(",{},{},{},{},{},{}", r.contacts[l], f[0], f[1], f[2], r.foot_force_n[l][2], r.est_foot_force_n[l][2]);
        }
        line += &format!(",{},{},{}", r.touchdowns_early, r.touchdowns_late, r.ground_not_found);
        line += &format!(",{},{},{}\n", f.timing.wake_late_ns as f64 * 1e-3, f.timing.bus_ns as f64 * 1e-3, f.timing.compute_ns as f64 * 1e-3);
        rows += 1;
        if let Err(e) = w.write_all(line.as_bytes()) {
            io_err = Some(e.to_string());
            return Err(format!("writing the CSV: {}", io_err.as_deref().unwrap_or("")));
        }
        let _ = name_str;
        Ok(())
    })
    .map_err(|e| e.to_string())?;
    w.flush().map_err(|e| e.to_string())?;
    if let Some(d) = report.damage {
        return Err(format!("{}: damaged {d}; {rows} rows exported before it", file.display()));
    }
    Ok(match out {
        Some(p) => format!("{rows} cycles → {}", p.display()),
        None => String::new(),
    })
}

/// `quadd replay FILE`.
pub fn run_replay(file: &Path, as_json: bool) -> Result<(String, bool), String> {
    let r = quad_telemetry::replay::replay(file).map_err(|e| e.to_string())?;
    let ok = r.first_divergence.is_none() && r.damage.is_none();
    let speed = if r.wall_s > 0.0 { r.log_s / r.wall_s } else { 0.0 };
    if as_json {
        let j = json!({
            "cycles": r.cycles,
            "identical": r.first_divergence.is_none(),
            "first_divergence": r.first_divergence.as_ref().map(|d| json!({"cycle": d.cycle, "time_s": d.time_ns as f64 * 1e-9, "field": d.field})),
            "diverged_cycles": r.diverged_cycles,
            "damage": r.damage,
            "complete_file": r.complete_file,
            "wall_s": r.wall_s,
            "log_s": r.log_s,
            "speed_x_real_time": speed,
        });
        return Ok((serde_json::to_string_pretty(&j).map_err(|e| e.to_string())?, ok));
    }
    let mut s = match &r.first_divergence {
        None => format!("replayed {} cycles ({:.2} s of log in {:.2} s, {speed:.0}× real time): every output bit-identical", r.cycles, r.log_s, r.wall_s),
        Some(d) => format!("replayed {} cycles: DIVERGED first at cycle {} (t = {:.6} s) in {}; {} cycle(s) differ", r.cycles, d.cycle, d.time_ns as f64 * 1e-9, d.field, r.diverged_cycles),
    };
    if let Some(d) = &r.damage {
        s += &format!("\nthe file is damaged {d}: replay stopped there");
    }
    Ok((s, ok))
}
