//! `quadd`: the QUAD V2 daemon: `quadd run` (the controller on its real-time
//! loop, over the pi3hat, SocketCAN, fdcanusbs or the simulated robot), its
//! telemetry, logs and replay, the bring-up tools (`doctor`, `rt-test`,
//! `servos`), the engineers' model tool (`quadd model …`), the bus planner and
//! the simulator's server.
//!
//! The simulator (quad-sim, and rapier with it) is the cargo feature `sim`, on
//! by default; a robot build can leave it out (`--no-default-features`): then
//! `run` needs a hardware transport and `sim`, `--lockstep` and `--sim` are refused.
//!
//! Owns: the command line, loading configuration and model together, printing.
//! Must not know: the math (quad-kin, quad-dyn) beyond calling it.

use std::io::Write as _;
use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

mod bus_cmd;
mod doctor;
mod ending;
mod estop_socket;
#[cfg(feature = "sim")]
mod fuzz;
mod gamepad;
mod inbox;
mod ipc;
mod jog;
#[cfg(feature = "live")]
mod live;
mod model_cmd;
mod narrate;
mod report;
mod rt;
mod rt_run;
mod rt_test;
#[cfg(feature = "sim")]
mod run_cmd;
mod scenario;
mod servos_cmd;
#[cfg(feature = "sim")]
mod sim_cmd;
mod telemetry;

#[derive(Parser)]
#[command(name = "quadd", version, about = "QUAD V2 motor-control service")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Kinematics, dynamics and stability of the robot model, for engineers.
    Model {
        /// Robot configuration (names the URDF).
        #[arg(long, global = true)]
        config: Option<PathBuf>,
        /// Machine-readable JSON instead of text.
        #[arg(long, global = true)]
        json: bool,
        #[command(subcommand)]
        command: model_cmd::ModelCommand,
    },
    /// The simulated robot.
    #[cfg(feature = "sim")]
    Sim {
        /// Robot configuration.
        #[arg(long, global = true)]
        config: Option<PathBuf>,
        #[command(subcommand)]
        command: sim_cmd::SimCommand,
    },
    /// Run the controller: home, stand up, hold posture, sit down. With no
    /// transport named it drives the simulator and plays the demo scenario.
    Run {
        /// Robot configuration (default: QUAD_CONFIG, ./config/quad_v2.toml, /etc/quad/quad_v2.toml, the built-in copy).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Drive the simulated robot (the default when no transport is named).
        #[arg(long, conflicts_with_all = ["socketcan", "fdcanusb", "pi3hat"])]
        sim: bool,
        /// The simulator as fast as possible, deterministically, instead of in real time.
        #[arg(long, conflicts_with_all = ["socketcan", "fdcanusb", "pi3hat"])]
        lockstep: bool,
        /// The robot's mjbots pi3hat: its CAN-FD buses JC1–JC4 over the kernel's spidev
        /// (/dev/spidev1.0, 1.1) and its IMU (/dev/spidev0.0). Not yet run on hardware.
        #[arg(long, conflicts_with_all = ["socketcan", "fdcanusb"])]
        pi3hat: bool,
        /// SocketCAN interfaces, one per bus in bus order: can0,can1,can2,can3.
        #[arg(long, value_delimiter = ',', conflicts_with = "fdcanusb")]
        socketcan: Option<Vec<String>>,
        /// fdcanusb devices, one per bus in bus order.
        #[arg(long, value_delimiter = ',')]
        fdcanusb: Option<Vec<PathBuf>>,
        /// Loop rate, Hz (default: the configuration's; checked against what the buses carry).
        #[arg(long, allow_hyphen_values = true)]
        rate: Option<f64>,
        #[command(flatten)]
        rt: RtArgs,
        /// The scripted run (default: `scenarios/demo.toml` next to the configuration).
        #[arg(long)]
        scenario: Option<PathBuf>,
        /// Write the run's summary (JSON) here.
        #[arg(long)]
        summary_json: Option<PathBuf>,
        /// Print only the final line.
        #[arg(long)]
        quiet: bool,
        /// Record the run (MCAP: every cycle, raw CAN frames, events, the configuration and URDF).
        #[arg(long)]
        log: Option<PathBuf>,
        #[command(flatten)]
        log_opts: LogOpts,
        /// On hardware, what this run may go without, each named (otherwise it is refused):
        /// `no-realtime` (SCHED_FIFO, mlockall or CPU pinning refused, or --no-rt),
        /// `no-imu` (SocketCAN and fdcanusb have none: tilt is never checked).
        #[arg(long, value_delimiter = ',', value_enum)]
        allow: Vec<rt_run::Degraded>,
        #[command(flatten)]
        pad: PadArgs,
        #[command(flatten)]
        ipc: ipc::IpcArgs,
    },
    /// Seeded operator sequences on the simulated robot, in lockstep, scored by its truth
    /// (no fault, no fall, limits, sit, stop, velocity tracking); failures shrunk into scenario files.
    #[cfg(feature = "sim")]
    Fuzz {
        /// Robot configuration.
        #[arg(long)]
        config: Option<PathBuf>,
        /// How many sequences.
        #[arg(long, default_value_t = 40)]
        sequences: usize,
        /// The run's seed: sequence i's seed follows from it.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Sequences run at once (threads).
        #[arg(long, default_value_t = 2)]
        jobs: usize,
        /// Shortest and longest sequence, s of simulated time.
        #[arg(long, default_value_t = 30.0)]
        min_s: f64,
        #[arg(long, default_value_t = 90.0)]
        max_s: f64,
        /// Where failing sequences are written, shrunk, as scenario files.
        #[arg(long, default_value_os_t = fuzz::default_out())]
        out: PathBuf,
        /// Score this scenario file against the invariants instead.
        #[arg(long, value_name = "FILE")]
        check: Option<PathBuf>,
        /// Report this invariant's failures without failing the run (repeatable), e.g. "velocity tracking".
        #[arg(long, value_name = "INVARIANT")]
        report_only: Vec<String>,
        /// The report as JSON.
        #[arg(long)]
        json: bool,
    },
    /// The operator's gamepad: `list` the event devices, `check` a recording.
    Gamepad {
        #[command(subcommand)]
        command: GamepadCommand,
    },
    /// Record a running daemon (`quadd log --out FILE`, its own process, subscribed
    /// to the state bus), or read logs (`quadd log info FILE`, `quadd log export FILE --csv`).
    Log {
        #[command(subcommand)]
        command: Option<telemetry::LogCommand>,
        /// Record the daemon's cycles into this MCAP file until it stops, a signal, or
        /// --duration (refused if the file exists: a log is never overwritten).
        #[arg(long, conflicts_with = "dir")]
        out: Option<PathBuf>,
        /// Record into this directory instead: one new file per start, named by its
        /// UTC start time and the boot (`quad-<time>-<boot>-<n>.mcap`), the oldest
        /// deleted to keep within --keep-mb / --keep-files (the service's way).
        #[arg(long)]
        dir: Option<PathBuf>,
        /// With --dir: keep the directory's recordings within this many MB.
        #[arg(long, requires = "dir", value_parser = positive_f64)]
        keep_mb: Option<f64>,
        /// With --dir: keep at most this many recordings.
        #[arg(long, requires = "dir")]
        keep_files: Option<usize>,
        /// Serve the same channels live to the Foxglove app over WebSocket on HOST:PORT
        /// (port 0: any free one); needs a quadd built with `--features live`.
        #[arg(long, value_name = "HOST:PORT")]
        live: Option<String>,
        /// Stop recording after this many seconds.
        #[arg(long, value_parser = positive_f64)]
        duration: Option<f64>,
        /// Wait this long for the daemon to appear, s.
        #[arg(long, default_value_t = 10.0, value_parser = positive_f64)]
        wait: f64,
        #[command(flatten)]
        log_opts: LogOpts,
        #[command(flatten)]
        ipc: ipc::IpcArgs,
    },
    /// A running daemon's live state in the terminal (`--once --json` for scripts).
    Top {
        /// Print one frame and exit.
        #[arg(long)]
        once: bool,
        /// With --once: JSON.
        #[arg(long)]
        json: bool,
        /// Wait this long for the daemon to appear, s.
        #[arg(long, default_value_t = 10.0, value_parser = positive_f64)]
        wait: f64,
        #[command(flatten)]
        ipc: ipc::IpcArgs,
    },
    /// A self-contained HTML page of a recorded run (joint tracking, foot forces, margins, loop periods, events).
    Report {
        file: PathBuf,
        /// Where to write it (default: FILE with .html).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Send a running daemon a command and print its answer (accepted, or refused and why).
    Ctl {
        #[command(subcommand)]
        command: ipc::CtlCommand,
        /// The answer as JSON.
        #[arg(long, global = true)]
        json: bool,
        #[command(flatten)]
        ipc: ipc::IpcArgs,
    },
    /// Re-run the controller on a log's inputs and compare every output bit for bit.
    Replay {
        file: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// The servos themselves: provisioning their configuration.
    Servos {
        /// Robot configuration (on disk: never the built-in copy).
        #[arg(long, global = true)]
        config: Option<PathBuf>,
        #[command(subcommand)]
        command: servos_cmd::ServosCommand,
    },
    /// What this machine has of what the robot needs (kernel, governor, isolated
    /// cores, real-time limits, CAN interfaces, the pi3hat, an fdcanusb, the
    /// gamepad), each problem with the command that fixes it. Fails if something stops the robot.
    Doctor {
        #[arg(long)]
        config: Option<PathBuf>,
        #[arg(long)]
        json: bool,
        /// Read /sys, /proc and /dev below this directory instead, and probe no device (tests).
        #[arg(long, hide = true)]
        root: Option<PathBuf>,
    },
    /// The loop's wake-up lateness on this machine at the loop's rate, cyclictest-style:
    /// a thread set up as the control loop's (SCHED_FIFO, mlockall, CPU) doing no work.
    RtTest {
        /// How long to measure, s.
        #[arg(long, default_value_t = 10.0, allow_hyphen_values = true)]
        seconds: f64,
        /// Rate, Hz (default: the configuration's loop rate).
        #[arg(long, allow_hyphen_values = true)]
        rate: Option<f64>,
        #[arg(long)]
        config: Option<PathBuf>,
        #[command(flatten)]
        rt: RtArgs,
        #[arg(long)]
        json: bool,
    },
    /// The CAN buses: planning what they carry.
    Bus {
        /// Robot configuration (servo ids and buses).
        #[arg(long, global = true)]
        config: Option<PathBuf>,
        /// Machine-readable JSON instead of text.
        #[arg(long, global = true)]
        json: bool,
        #[command(subcommand)]
        command: bus_cmd::BusCommand,
    },
}

/// The loop thread's real-time setup (`run`, and `rt-test`, which measures it).
#[derive(clap::Args, Clone, Copy)]
struct RtArgs {
    /// SCHED_FIFO priority of the loop's thread (1–99).
    #[arg(long, default_value_t = 80, value_parser = clap::value_parser!(u8).range(1..=99))]
    rt_priority: u8,
    /// Pin the loop's thread to this CPU.
    #[arg(long)]
    cpu: Option<usize>,
    /// No SCHED_FIFO and no mlockall (measurements without real-time scheduling).
    #[arg(long)]
    no_rt: bool,
}

impl RtArgs {
    fn setup(&self) -> rt::RtSetup {
        rt::RtSetup { fifo_priority: (!self.no_rt).then_some(self.rt_priority), cpu: self.cpu, lock_memory: !self.no_rt }
    }
}

/// How logs are written.
#[derive(clap::Args, Clone, Copy)]
struct LogOpts {
    /// Rate of the log's view channels (joint states, transforms, plots), Hz; every cycle is logged regardless.
    #[arg(long, default_value_t = 100.0, value_parser = positive_f64)]
    log_view_hz: f64,
    /// Start a new file after this many MB.
    #[arg(long, value_parser = positive_f64)]
    log_rotate_mb: Option<f64>,
    /// Start a new file after this many seconds of log time.
    #[arg(long, value_parser = positive_f64)]
    log_rotate_s: Option<f64>,
}

impl LogOpts {
    fn options(&self) -> quad_telemetry::log::LogOptions {
        quad_telemetry::log::LogOptions { view_hz: self.log_view_hz, rotate_bytes: self.log_rotate_mb.map(|m| (m * 1e6) as u64), rotate_s: self.log_rotate_s, ..Default::default() }
    }
}

/// What a build without the simulator says when asked for it.
#[cfg(not(feature = "sim"))]
pub(crate) const NO_SIM: &str = "this quadd was built without the simulator (cargo feature `sim`, on by default): name the robot's transport (--pi3hat, --socketcan IFACES or --fdcanusb DEVICES), or build with the default features for `--lockstep`, `--sim` and `quadd sim`";

fn positive_f64(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && v > 0.0 && v < 1e9 => Ok(v),
        _ => Err(format!("`{s}` is not a positive number below 1e9")),
    }
}

/// Finds the configuration (`--config`, `QUAD_CONFIG`, `./config/quad_v2.toml`,
/// `/etc/quad/quad_v2.toml`, then — where `allow_built_in` — the built-in copy)
/// and says on stderr which one is used (stdout keeps only the result).
pub fn load_config(flag: Option<&std::path::Path>, allow_built_in: bool) -> Result<quad_config::RobotConfig, String> {
    let (cfg, source) = quad_config::locate(flag, allow_built_in).map_err(|e| e.to_string())?;
    eprintln!("config: {} (from {source})", cfg.file.display());
    Ok(cfg)
}

/// The operator's gamepad for `quadd run`.
#[derive(clap::Args, Debug, Clone)]
struct PadArgs {
    /// Read the gamepad (evdev): the configured device (`[gamepad]`: path, ids or name), or this one.
    #[arg(long, num_args = 0..=1, value_name = "DEVICE", conflicts_with = "gamepad_replay")]
    gamepad: Option<Option<PathBuf>>,
    /// Play a recorded gamepad session (evtest's output) into the run, from its start.
    #[arg(long, value_name = "FILE")]
    gamepad_replay: Option<PathBuf>,
}

impl PadArgs {
    fn source(&self) -> Option<gamepad::PadChoice> {
        match (&self.gamepad, &self.gamepad_replay) {
            (_, Some(f)) => Some(gamepad::PadChoice::Replay(f.clone())),
            (Some(d), None) => Some(gamepad::PadChoice::Device(d.clone())),
            (None, None) => None,
        }
    }
}

#[derive(Subcommand)]
enum GamepadCommand {
    /// The event devices that look like gamepads, and which one the configuration picks.
    List {
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// A recording (evtest's output) through the F710 mapping: the requests it makes.
    Check {
        file: PathBuf,
        #[arg(long)]
        config: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Model { config, json, command } => model_cmd::run(config.as_deref(), json, command).map(|t| (t, true)),
        Command::Bus { config, json, command } => bus_cmd::run(config.as_deref(), json, command),
        Command::Doctor { config, json, root } => doctor::run(config.as_deref(), json, root),
        Command::RtTest { seconds, rate, config, rt, json } => load_config(config.as_deref(), true)
            .and_then(|cfg| rt_test::run(&rt_test::RtTestOptions { seconds, rate_hz: rate.unwrap_or(cfg.control.loop_rate_hz), rt: rt.setup(), json }).map(|t| (t, true))),
        Command::Servos { config, command } => servos_cmd::run(config.as_deref(), command),
        #[cfg(feature = "sim")]
        Command::Fuzz { config, sequences, seed, jobs, min_s, max_s, out, check, report_only, json } => {
            fuzz::run(fuzz::FuzzOptions { config, sequences, seed, jobs, min_s, max_s, out, check, report_only, json })
        }
        #[cfg(feature = "sim")]
        Command::Sim { config, command } => sim_cmd::run(config.as_deref(), command).map(|t| (t, true)),
        Command::Log { command: Some(command), .. } => telemetry::run_log(command),
        Command::Log { command: None, out, dir, keep_mb, keep_files, live, duration, wait, log_opts, ipc } if out.is_some() || dir.is_some() || live.is_some() => {
            let opts = quad_telemetry::log::LogOptions { flush_every_s: 0.05, ..log_opts.options() };
            let target = match (out, dir) {
                (Some(f), _) => Some(quad_telemetry::log::LogTarget::File(f)),
                (None, Some(dir)) => {
                    let keep = quad_telemetry::log::Retention { max_bytes: keep_mb.map(|m| (m * 1e6) as u64), max_files: keep_files };
                    Some(quad_telemetry::log::LogTarget::Directory { dir, keep })
                }
                (None, None) => None,
            };
            ipc::run_logger(&ipc, target, live.as_deref(), opts, duration, wait).map(|t| (t, true))
        }
        Command::Log { command: None, .. } => Err("quadd log: give --out FILE or --dir DIR (and/or --live HOST:PORT) to record a running daemon, or `info FILE` / `export FILE --csv`".into()),
        Command::Ctl { command, json, ipc } => ipc::run_ctl(&ipc, &command, json),
        Command::Top { once, json, wait, ipc } => ipc::run_top(&ipc, once, json, wait),
        Command::Report { file, out } => report::run(&file, out.as_deref()).map(|t| (t, true)),
        Command::Replay { file, json } => telemetry::run_replay(&file, json),
        Command::Gamepad { command: GamepadCommand::List { config } } => load_config(config.as_deref(), true).map(|c| (gamepad::list(&c.gamepad), true)),
        Command::Gamepad { command: GamepadCommand::Check { file, config, json } } => load_config(config.as_deref(), true).and_then(|c| gamepad::check_recording(&c, &file, json)).map(|t| (t, true)),
        #[cfg(not(feature = "sim"))]
        Command::Run { sim, lockstep, .. } if sim || lockstep => Err(NO_SIM.into()),
        Command::Run { config, sim: _, lockstep, socketcan, fdcanusb, pi3hat, rate, rt, scenario, summary_json, quiet, log, log_opts, allow, pad, ipc } => {
            if lockstep {
                #[cfg(not(feature = "sim"))]
                unreachable!("refused above");
                #[cfg(feature = "sim")]
                run_cmd::run(run_cmd::RunOptions { config, scenario, lockstep, summary_json, quiet, log, log_options: log_opts.options(), gamepad: pad.source() }).map(|t| (t, true))
            } else {
                let link = match (socketcan, fdcanusb, pi3hat) {
                    (Some(i), _, _) => rt_run::Link::SocketCan(i),
                    (_, Some(p), _) => rt_run::Link::Fdcanusb(p),
                    (_, _, true) => rt_run::Link::Pi3hat,
                    _ => rt_run::Link::Sim,
                };
                rt_run::run(rt_run::RtOptions { config, scenario, summary_json, quiet, link, rate_hz: rate, rt: rt.setup(), ipc, log, log_options: log_opts.options(), gamepad: pad.source(), allow })
                    .map(|t| (t, true))
            }
        }
    };
    match result {
        Ok((text, ok)) => {
            // a closed stdout (a script that read what it needed) is not an error
            let _ = writeln!(std::io::stdout(), "{text}");
            if ok { ExitCode::SUCCESS } else { ExitCode::FAILURE }
        }
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
