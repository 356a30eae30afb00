//! The closed loop at 1.25 ms physics steps (two per period), single thread: rapier physics + 12
//! emulated servos + the simulated CAN bus + a stand controller sending
//! position holds at 400 Hz (the servos' PD holds the pose).
//!
//!     cargo bench -p quad-sim --bench closed_loop
//!
//! Prints the real-time factor (simulated seconds per wall second).

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use quad_can::sim::SimConfig;
use quad_can::{CommandLimits, PositionTarget, ServoCommand};
use quad_kin::{QUAD_V2_JOINTS, RobotModel};
use quad_sim::servo::ActuatorParams;
use quad_sim::sim::{Lockstep, Sim, mounts};
use quad_sim::world::{RobotWorld, WorldSetup};

fn model() -> RobotModel {
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/quad_v2.urdf");
    RobotModel::from_urdf_file(&p, "chassis", QUAD_V2_JOINTS).unwrap()
}

/// Standing as the controller stands: 0.25 m high on the feet where the resting
/// pose puts them (the configuration's `poses.home`, 3 cm outside the hips).
fn setup(m: &RobotModel, home: &[[f64; 3]; 4]) -> (WorldSetup, Vec<ServoCommand>) {
    let q: [[f64; 3]; 4] = std::array::from_fn(|l| {
        let rest = m.legs[l].fk(&nalgebra::Vector3::from(home[l]));
        let q = m.legs[l].ik(&nalgebra::Vector3::new(rest.x, rest.y, -0.25)).unwrap();
        [q.x, q.y, q.z]
    });
    let cmds = q.iter().flatten().map(|&qj| ServoCommand::Position(PositionTarget { position_rad: Some(qj), velocity_rad_s: Some(0.0), ..Default::default() })).collect();
    (WorldSetup { chassis_height: 0.252, initial_q: q, ..Default::default() }, cmds)
}

fn bench(c: &mut Criterion) {
    let m = model();
    let cfg = quad_config::RobotConfig::load(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/quad_v2.toml")).unwrap();
    let home = cfg.poses.home.map(|leg| leg.map(|turns| turns * std::f64::consts::TAU));
    let (ws, cmds) = setup(&m, &home);
    let limits = CommandLimits { max_torque_nm: 32.3, max_velocity_rad_s: 60.0, max_watchdog_timeout_s: 0.1 };
    let (sim, net) = Sim::new(&m, &ws, mounts(&cfg.servo_map()), ActuatorParams::default(), SimConfig::default());
    let mut ls = Lockstep::new(sim, net, limits, 2_500_000).unwrap();
    for _ in 0..400 {
        ls.cycle(&cmds).unwrap();
    }
    // real-time factor over 10 simulated seconds
    let t0 = std::time::Instant::now();
    for _ in 0..4000 {
        ls.cycle(&cmds).unwrap();
    }
    let wall = t0.elapsed().as_secs_f64();
    println!("closed loop: 10 s simulated in {wall:.3} s wall: {:.1}x real time", 10.0 / wall);
    // physics alone, for the overhead of servos + bus
    let mut w = RobotWorld::new(&m, &ws);
    let t0 = std::time::Instant::now();
    let n = (10.0 / ws.dt).round() as usize;
    for _ in 0..n {
        w.step(&[[0.0; 3]; 4]);
    }
    let wall_w = t0.elapsed().as_secs_f64();
    println!("rapier world alone: {:.0} steps/s ({:.1}x real time)", n as f64 / wall_w, 10.0 / wall_w);

    let mut g = c.benchmark_group("closed_loop");
    g.sample_size(20);
    g.bench_function("one_control_period_2.5ms (bus cycle + 2 physics steps)", |b| b.iter(|| ls.cycle(black_box(&cmds)).unwrap()));
    g.finish();
}

criterion_group! {
    name = benches;
    config = Criterion::default().warm_up_time(std::time::Duration::from_secs(1)).measurement_time(std::time::Duration::from_secs(4));
    targets = bench
}
criterion_main!(benches);
