//! `quadd sim serve`: the simulated robot in real time behind an emulated
//! fdcanusb on a pty, for real clients (moteus_tool, the moteus Python library).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use clap::Subcommand;
use nalgebra::Vector3;
use quad_can::sim::SimConfig;
use quad_kin::RobotModel;
use quad_sim::serve::{Pty, serve_buses};
use quad_sim::servo::ActuatorParams;
use quad_sim::sim::Sim;
use quad_sim::world::WorldSetup;

#[derive(Subcommand)]
pub enum SimCommand {
    /// Run the simulated robot in real time; its servos answer as an fdcanusb on a pty.
    Serve {
        /// Also make this symlink to the pty (like /dev/fdcanusb).
        #[arg(long, conflicts_with = "per_bus")]
        link: Option<PathBuf>,
        /// One pty per bus of the servo map (each answering only its bus's servos), their
        /// paths printed one per line in bus order: what `quadd run --fdcanusb A,B,C,D` takes.
        #[arg(long)]
        per_bus: bool,
        /// Chassis fixed in the air, legs free (bench testing).
        #[arg(long)]
        on_stand: bool,
        /// The servos as homing leaves them (re-zeroed, home state 2), as after homing
        /// the robot and lifting it onto the stand powered; otherwise they power up
        /// knowing their outputs only modulo a rotor turn, as moteus does.
        #[arg(long)]
        homed: bool,
        /// Stop after this many seconds (default: run until interrupted).
        #[arg(long, allow_hyphen_values = true)]
        seconds: Option<f64>,
    },
}

/// The longest `--seconds` accepted: 30 days.
const MAX_SERVE_S: f64 = 30.0 * 86_400.0;

static STOP: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    STOP.store(true, Ordering::Relaxed);
}

pub fn run(config: Option<&Path>, cmd: SimCommand) -> Result<String, String> {
    let SimCommand::Serve { link, on_stand, homed, seconds, per_bus } = cmd;
    // validated before anything starts: a bad duration must not reach a thread
    let seconds = match seconds {
        Some(s) if !(s.is_finite() && s > 0.0 && s <= MAX_SERVE_S) => return Err(format!("--seconds {s}: must be a duration in (0, {MAX_SERVE_S}] s")),
        other => other.map(std::time::Duration::from_secs_f64),
    };
    let cfg = crate::load_config(config, true)?;
    let urdf = cfg.read_urdf().map_err(|e| e.to_string())?;
    cfg.check_against_urdf(&urdf).map_err(|e| e.to_string())?;
    let mut sim = if on_stand {
        // on the stand: chassis fixed in the air, legs held out at a standing pose
        let names: [[&str; 3]; 4] = std::array::from_fn(|l| std::array::from_fn(|j| cfg.legs[l].joints[j].as_str()));
        let model = RobotModel::from_urdf(&urdf, &cfg.urdf_path.display().to_string(), "chassis", names).map_err(|e| e.to_string())?;
        let q: [[f64; 3]; 4] = std::array::from_fn(|l| {
            let q = model.legs[l].ik(&Vector3::new(0.0, 0.0, -0.25)).expect("the standing pose is reachable");
            [q.x, q.y, q.z]
        });
        let setup = WorldSetup { on_stand, chassis_height: 0.6, initial_q: q, ..Default::default() };
        let (sim, _net) = Sim::new(&model, &setup, quad_sim::sim::mounts(&cfg.servo_map()), ActuatorParams { peak_torque_nm: cfg.servo.max_torque_nm, ..Default::default() }, SimConfig::default());
        // the servos come configured as the start-up would leave them
        for s in &sim.servos {
            let mut s = s.borrow_mut();
            for c in &cfg.servo.conf_set {
                s.registers.set_config(&c.key, c.value);
            }
        }
        sim
    } else {
        // on the ground: limp in its resting pose, as `quadd run`'s simulated robot powers up
        eprintln!("sim serve: the robot starts limp on the ground, lying in its resting pose (servos stopped, outputs off by the power-up ambiguity until homed)");
        let (params, model) = quad_control::ControlParams::new(&cfg, &urdf).map_err(|e| e.to_string())?;
        crate::run_cmd::build_sim(&cfg, &params, &model, &crate::scenario::World::default()).0
    };
    if homed {
        // as homing leaves them: re-zeroed, and the servo-side limits homing sets
        let (params, _) = quad_control::ControlParams::new(&cfg, &urdf).map_err(|e| e.to_string())?;
        for (s, e) in sim.servos.iter().zip(params.map.entries()) {
            let mut s = s.borrow_mut();
            s.rezero_to_truth();
            let (lo, hi) = params.servo_limits_rev(e.servo);
            s.registers.set_config("servopos.position_min", lo);
            s.registers.set_config("servopos.position_max", hi);
        }
    }
    let buses = cfg.servo_map().buses();
    let mut ptys = Vec::new();
    for _ in 0..if per_bus { buses.len() } else { 1 } {
        ptys.push(Pty::open(link.as_deref()).map_err(|e| e.to_string())?);
    }
    // the ptys' paths first, each alone on its line, for scripts
    for p in &ptys {
        println!("{}", p.path.display());
    }
    let _ = std::io::stdout().flush();
    // SAFETY: the handler only stores to an atomic.
    unsafe {
        libc::signal(libc::SIGINT, on_signal as *const () as libc::sighandler_t);
        libc::signal(libc::SIGTERM, on_signal as *const () as libc::sighandler_t);
    }
    let stop = Arc::new(AtomicBool::new(false));
    if let Some(d) = seconds {
        let stop = stop.clone();
        std::thread::spawn(move || {
            std::thread::sleep(d);
            stop.store(true, Ordering::Relaxed);
        });
    }
    let watcher = stop.clone();
    std::thread::spawn(move || {
        while !STOP.load(Ordering::Relaxed) {
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
        watcher.store(true, Ordering::Relaxed);
    });
    let mut refs: Vec<(Option<u8>, &mut Pty)> = if per_bus { buses.iter().map(|&b| Some(b)).zip(ptys.iter_mut()).collect() } else { ptys.iter_mut().map(|p| (None, p)).collect() };
    let stats = serve_buses(&mut sim, &mut refs, &stop, &mut |_: &mut Sim| {}).map_err(|e| e.to_string())?;
    Ok(format!("served {} frames ({} replies, {} bad lines) over {:.1} s simulated", stats.frames, stats.replies, stats.bad_lines, sim.now() as f64 * 1e-9))
}
