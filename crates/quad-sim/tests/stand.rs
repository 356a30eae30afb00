//! The simulated robot, driven only through its emulated servos on the bus.

// per-leg, per-joint checks read best indexed
#![allow(clippy::needless_range_loop)]

use quad_can::sim::SimConfig;
use quad_can::{CommandLimits, Mode, PositionTarget, ServoCommand};
use quad_kin::{QUAD_V2_JOINTS, RobotModel};
use quad_sim::servo::ActuatorParams;
use quad_sim::sim::{Lockstep, Sim, mounts};
use quad_sim::world::WorldSetup;

const LIMITS: CommandLimits = CommandLimits { max_torque_nm: 32.3, max_velocity_rad_s: 60.0, max_watchdog_timeout_s: 0.1 };

fn servo_map() -> quad_config::ServoMap {
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/quad_v2.toml");
    quad_config::RobotConfig::load(&p).unwrap().servo_map()
}

fn model() -> RobotModel {
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/quad_v2.urdf");
    RobotModel::from_urdf_file(&p, "chassis", QUAD_V2_JOINTS).unwrap()
}

/// Standing: feet under the shoulders, 0.25 m below (the reference's golden pose).
fn stand_q(m: &RobotModel) -> [[f64; 3]; 4] {
    std::array::from_fn(|l| {
        let q = m.legs[l].ik(&nalgebra::Vector3::new(0.0, 0.0, -0.25)).unwrap();
        [q.x, q.y, q.z]
    })
}

fn hold(q: &[[f64; 3]; 4]) -> Vec<ServoCommand> {
    let mut v = Vec::new();
    for leg in q {
        for &qj in leg {
            v.push(ServoCommand::Position(PositionTarget { position_rad: Some(qj), velocity_rad_s: Some(0.0), ..Default::default() }));
        }
    }
    v
}

/// The simulated robot in lockstep, homed as a controller homes it: the servos
/// power up knowing their outputs only modulo a rotor turn (as moteus does), so
/// each is re-zeroed (`d cfg-set-output`) to the pose the world starts in.
fn lockstep(setup: WorldSetup) -> Lockstep {
    let m = model();
    let (sim, net) = Sim::new(&m, &setup, mounts(&servo_map()), ActuatorParams::default(), SimConfig::default());
    let mut ls = Lockstep::new(sim, net, LIMITS, 2_500_000).unwrap();
    ls.cycle(&[ServoCommand::Query; 12]).unwrap();
    let specs: Vec<_> = ls.bus.servos().to_vec();
    for (spec, mount) in specs.iter().zip(ls.sim.mounts.clone()) {
        let rev = spec.units.rad_to_turns(setup.initial_q[mount.leg][mount.joint]);
        quad_can::diagnostic::command(&mut ls.bus.transport, spec.address, &format!("d cfg-set-output {rev}"), 50_000_000).unwrap();
    }
    ls
}

#[test]
fn stands_at_the_deploy_pose_without_drifting_for_30_s() {
    let m = model();
    let q = stand_q(&m);
    let mut ls = lockstep(WorldSetup { chassis_height: 0.252, initial_q: q, ..Default::default() });
    let cmds = hold(&q);
    let mut heights = Vec::new();
    for k in 0..(30 * 400) {
        let r = ls.cycle(&cmds).unwrap();
        assert_eq!(r.replies, 12, "cycle {k}");
        if k % 400 == 0 {
            heights.push(ls.sim.state().chassis_position);
        }
    }
    let s = ls.sim.state();
    // settled height: 0.25 m commanded, minus the sag of pure position control
    // (kp 150 N·m/rev against ~5 N·m of knee load: a few centimetres); no drift after the first second
    let (p1, p30) = (heights[1], s.chassis_position);
    assert!((0.20..0.26).contains(&p30.z), "height {}", p30.z);
    assert!((p30 - p1).norm() < 0.002, "drift {p1:?} → {p30:?}");
    for l in 0..4 {
        for j in 0..3 {
            assert!((s.q[l][j] - q[l][j]).abs() < 0.3, "leg {} joint {}: {} vs {}", l + 1, j + 1, s.q[l][j], q[l][j]);
        }
        assert!(s.feet[l].in_contact, "foot {} on the ground", l + 1);
    }
    // the feet carry the weight
    let total: f64 = s.feet.iter().map(|f| f.force.z).sum();
    assert!((total - 15.0 * 9.81).abs() < 5.0, "ground reaction {total} N");
    for h in ls.bus.health() {
        assert_eq!(h.last.unwrap().0.mode, Mode::Position);
    }
}

#[test]
fn dropped_from_20_cm_it_lands_without_joint_explosion() {
    let m = model();
    let q = stand_q(&m);
    let mut ls = lockstep(WorldSetup { chassis_height: 0.252 + 0.2, initial_q: q, ..Default::default() });
    let cmds = hold(&q);
    let mut max_rate: f64 = 0.0;
    for _ in 0..(3 * 400) {
        ls.cycle(&cmds).unwrap();
        let s = ls.sim.state();
        for l in 0..4 {
            for j in 0..3 {
                assert!(s.q[l][j].is_finite() && s.qd[l][j].is_finite());
                max_rate = max_rate.max(s.qd[l][j].abs());
            }
        }
    }
    let s = ls.sim.state();
    assert!((0.18..0.26).contains(&s.chassis_position.z), "landed at {}", s.chassis_position.z);
    assert!(max_rate < 40.0, "joint rates stay physical: {max_rate} rad/s");
    assert!(s.chassis_angvel.norm() < 0.05 && s.chassis_linvel.norm() < 0.05, "at rest again");
    for l in 0..4 {
        for j in 0..3 {
            assert!((s.q[l][j] - q[l][j]).abs() < 0.3, "leg {} joint {}", l + 1, j + 1);
        }
    }
}

#[test]
fn a_servo_whose_commands_stop_times_out_and_damps() {
    let m = model();
    let q = stand_q(&m);
    let mut ls = lockstep(WorldSetup { on_stand: true, chassis_height: 0.6, initial_q: q, ..Default::default() });
    let mut cmds = hold(&q);
    for _ in 0..100 {
        ls.cycle(&cmds).unwrap();
    }
    // servo 13 (leg 1 lower) only queried from now on: no command feeds its watchdog
    cmds[2] = ServoCommand::Query;
    let mut modes = Vec::new();
    for _ in 0..60 {
        ls.cycle(&cmds).unwrap();
        modes.push(ls.bus.health()[2].last.unwrap().0.mode);
    }
    // 0.1 s of silence → timeout (within a cycle or two of 40 cycles at 2.5 ms)
    assert_eq!(modes[30], Mode::Position);
    assert_eq!(modes[45], Mode::Timeout);
    assert_eq!(*modes.last().unwrap(), Mode::Timeout);
    // in timeout the joint is damped, not held: under gravity it moves slowly, not freely
    let s = ls.sim.state();
    assert!(s.qd[0][2].abs() < 2.0, "damped: {} rad/s", s.qd[0][2]);
    // other servos are unaffected
    assert_eq!(ls.bus.health()[0].last.unwrap().0.mode, Mode::Position);
    // a stop clears the timeout
    cmds[2] = ServoCommand::Stop;
    ls.cycle(&cmds).unwrap();
    ls.cycle(&cmds).unwrap();
    assert_eq!(ls.bus.health()[2].last.unwrap().0.mode, Mode::Stopped);
}

#[test]
fn homing_into_the_knee_hard_stop_reports_limit_code_102() {
    let m = model();
    let q = stand_q(&m);
    let mut ls = lockstep(WorldSetup { on_stand: true, chassis_height: 0.6, initial_q: q, ..Default::default() });
    let mut cmds = hold(&q);
    // lower legs driven slowly (0.1 rev/s at the servo) towards the stop with 3.5 N·m max
    for (i, mnt) in ls.sim.mounts.clone().iter().enumerate() {
        if mnt.joint == 2 {
            // towards the folded stop: joint velocity sign opposite to the folding direction
            let fold = -q[mnt.leg][2].signum();
            cmds[i] = ServoCommand::Position(PositionTarget { position_rad: Some(f64::NAN), velocity_rad_s: Some(fold * 0.1 * std::f64::consts::TAU), max_torque_nm: Some(3.5), ..Default::default() });
        }
    }
    let mut codes = Vec::new();
    for _ in 0..(6 * 400) {
        ls.cycle(&cmds).unwrap();
        codes.push([2usize, 5, 8, 11].map(|i| ls.bus.health()[i].last.unwrap().0.fault));
    }
    assert!(codes.last().unwrap().iter().all(|&c| c == 102), "{:?}", codes.last());
    let s = ls.sim.state();
    for l in 0..4 {
        // at the knee's stop (0.099 turn = 0.622 rad from folded)
        assert!((s.q[l][2].abs() - 0.622).abs() < 0.03, "leg {} knee at {}", l + 1, s.q[l][2]);
    }
}

#[test]
fn injected_faults_reach_the_controller() {
    use quad_can::ServoAddress;
    use quad_can::sim::Fault;
    use quad_sim::servo::codes;
    let m = model();
    let q = stand_q(&m);
    let mut ls = lockstep(WorldSetup { on_stand: true, chassis_height: 0.6, initial_q: q, ..Default::default() });
    let cmds = hold(&q);
    ls.cycle(&cmds).unwrap();
    ls.sim.servo(ServoAddress { bus: 2, id: 21 }).unwrap().borrow_mut().fault.fault_code = Some(codes::MOTOR_DRIVER);
    // (a deep brown-out: below 4 V the firmware reports under-voltage)
    ls.sim.servo(ServoAddress { bus: 3, id: 32 }).unwrap().borrow_mut().fault.supply_v = Some(3.5);
    ls.bus.transport.set_fault(4, 43, Fault { absent: true, ..Default::default() });
    ls.sim.world.set_stuck(0, 1, true);
    let q_stuck = ls.sim.state().q[0][1];
    let mut stuck_cmds = cmds.clone();
    stuck_cmds[1] = ServoCommand::Position(PositionTarget { position_rad: Some(q[0][1] + 0.5), ..Default::default() });
    for _ in 0..200 {
        ls.cycle(&stuck_cmds).unwrap();
    }
    let h = ls.bus.health();
    assert_eq!((h[3].last.unwrap().0.mode, h[3].last.unwrap().0.fault), (Mode::Fault, codes::MOTOR_DRIVER));
    assert_eq!((h[7].last.unwrap().0.mode, h[7].last.unwrap().0.fault), (Mode::Fault, codes::UNDER_VOLTAGE));
    assert!(h[7].last.unwrap().0.voltage_v < 4.0);
    assert!(h[11].lost(), "the silent servo is lost after three misses");
    // the jammed joint does not move although its servo pushes (hard, towards its target)
    let s = ls.sim.state();
    assert!((s.q[0][1] - q_stuck).abs() < 0.02, "{} vs {}", s.q[0][1], q_stuck);
    assert!(h[1].last.unwrap().0.torque_nm.abs() > 5.0);
}

#[test]
fn lockstep_runs_are_bit_identical() {
    let m = model();
    let q = stand_q(&m);
    let run = || {
        let mut ls = lockstep(WorldSetup { chassis_height: 0.3, initial_q: q, ..Default::default() });
        let mut trace = Vec::new();
        for k in 0..400 {
            let mut c = hold(&q);
            if let ServoCommand::Position(t) = &mut c[4] {
                t.position_rad = Some(q[1][1] + 0.2 * (k as f64 * 0.02).sin());
            }
            ls.cycle(&c).unwrap();
            let s = ls.sim.state();
            trace.push((s.chassis_position.x.to_bits(), s.chassis_position.z.to_bits(), s.q[1][1].to_bits(), s.qd[3][2].to_bits(), ls.bus.health()[4].last.unwrap().0.torque_nm.to_bits()));
        }
        trace
    };
    let (a, b) = (run(), run());
    assert_eq!(a, b);
}

#[test]
fn on_the_stand_the_chassis_stays_put_and_disturbances_act() {
    let m = model();
    let q = stand_q(&m);
    let mut ls = lockstep(WorldSetup { on_stand: true, chassis_height: 0.6, initial_q: q, ..Default::default() });
    let cmds = hold(&q);
    for _ in 0..400 {
        ls.cycle(&cmds).unwrap();
    }
    let s = ls.sim.state();
    assert!((s.chassis_position.z - 0.6).abs() < 1e-6 && s.feet.iter().all(|f| !f.in_contact), "{:?}", s.chassis_position);
    // IMU at rest feels gravity upwards
    let imu = ls.sim.imu().unwrap();
    assert!((imu.accel_mps2 - nalgebra::Vector3::new(0.0, 0.0, 9.81)).norm() < 0.05, "{:?}", imu.accel_mps2);

    // on the ground: a push moves it, a payload makes it sag more
    let mut g = lockstep(WorldSetup { chassis_height: 0.252, initial_q: q, ..Default::default() });
    for _ in 0..400 {
        g.cycle(&cmds).unwrap();
    }
    let before = g.sim.state();
    g.sim.world.add_payload(5.0);
    for _ in 0..400 {
        g.cycle(&cmds).unwrap();
    }
    let loaded = g.sim.state();
    assert!(loaded.chassis_position.z < before.chassis_position.z - 0.003, "payload sag {} → {}", before.chassis_position.z, loaded.chassis_position.z);
    let total: f64 = loaded.feet.iter().map(|f| f.force.z).sum();
    assert!((total - 20.0 * 9.81).abs() < 6.0, "{total}");
    g.sim.world.push(nalgebra::Vector3::new(0.0, 60.0, 0.0), 0.2);
    let mut peak: f64 = 0.0;
    for _ in 0..200 {
        g.cycle(&cmds).unwrap();
        peak = peak.max(g.sim.state().chassis_linvel.y);
    }
    assert!(peak > 0.05, "the push moved it: {peak} m/s");
    // slippery ground: friction 0.05 and a sideways push slides it
    g.sim.world.set_friction(0.05);
    let y0 = g.sim.state().chassis_position.y;
    g.sim.world.push(nalgebra::Vector3::new(0.0, 60.0, 0.0), 0.3);
    for _ in 0..200 {
        g.cycle(&cmds).unwrap();
    }
    assert!(g.sim.state().chassis_position.y - y0 > 0.02, "slid on ice");
}

#[test]
fn on_tilted_ground_it_stands_tilted() {
    let m = model();
    let q = stand_q(&m);
    let tilt = 0.1;
    // the slope descends towards +x: start high enough to clear it, then settle
    let mut ls = lockstep(WorldSetup { chassis_height: 0.30, initial_q: q, ground_tilt_rad: tilt, ..Default::default() });
    let cmds = hold(&q);
    for _ in 0..(3 * 400) {
        ls.cycle(&cmds).unwrap();
    }
    let s = ls.sim.state();
    let (_, pitch, _) = s.chassis_attitude.euler_angles();
    assert!((pitch.abs() - tilt).abs() < 0.03, "chassis pitch {pitch} on a {tilt} rad slope");
    assert!(s.feet.iter().all(|f| f.in_contact));
    // and the IMU sees gravity tilted by the slope
    let a = ls.sim.imu().unwrap().accel_mps2;
    assert!((a.x.atan2(a.z).abs() - tilt).abs() < 0.03, "{a:?}");
}

/// Skipping homing fails here as on the robot: after power-up the servos read
/// their outputs off by whole rotor turns (1/19 rev), so holding "the standing
/// pose" from those readings holds some other pose.
#[test]
fn without_homing_the_readings_are_off_by_whole_rotor_turns() {
    let m = model();
    let q = stand_q(&m);
    let setup = WorldSetup { chassis_height: 0.252, initial_q: q, ..Default::default() };
    let (sim, net) = Sim::new(&m, &setup, mounts(&servo_map()), ActuatorParams::default(), SimConfig::default());
    let mut ls = Lockstep::new(sim, net, LIMITS, 2_500_000).unwrap();
    ls.cycle(&[ServoCommand::Query; 12]).unwrap();
    let turn_rad = std::f64::consts::TAU / 19.0;
    let mut off = 0;
    for (h, mount) in ls.bus.health().iter().zip(ls.sim.mounts.clone()) {
        let read = h.last.unwrap().0.position_rad;
        let d = (read - q[mount.leg][mount.joint]) / turn_rad;
        assert!((d - d.round()).abs() < 1e-3, "off by a whole number of turns: {d}");
        off += usize::from(d.round() != 0.0);
        // and within half a rotor turn at the output, as latched
        assert!(read.abs() <= turn_rad / 2.0 + 1e-4, "{read}");
    }
    assert!(off >= 6, "most joints of the standing pose lie beyond half a rotor turn: {off} of 12 read off");
}

/// mjlib's micro_server.cc: every servo on a bus takes a frame sent to the
/// broadcast id 0x7f, so one broadcast stop stops them all.
#[test]
fn a_broadcast_stop_stops_every_servo_on_the_bus() {
    let m = model();
    let q = stand_q(&m);
    let mut ls = lockstep(WorldSetup { chassis_height: 0.252, initial_q: q, ..Default::default() });
    for _ in 0..40 {
        ls.cycle(&hold(&q)).unwrap();
    }
    assert!(ls.bus.health().iter().all(|h| h.last.unwrap().0.mode == Mode::Position));
    // one stop frame per bus, to 0x7f, asking no reply
    for bus in 1..=4u8 {
        let mut f = quad_can::CanFdFrame::new();
        quad_can::protocol::encode(
            quad_can::ServoAddress { bus, id: quad_can::server::BROADCAST_ID },
            &ServoCommand::Stop,
            &quad_can::JointUnits::new(1),
            &Default::default(),
            &moteus_protocol::query::QueryFormat::default(),
            &mut f,
        );
        f.arbitration_id &= !0x8000;
        quad_can::Transport::send(&mut ls.bus.transport, &f).unwrap();
    }
    // the next cycle only queries: every servo reports stopped
    ls.cycle(&[ServoCommand::Query; 12]).unwrap();
    ls.cycle(&[ServoCommand::Query; 12]).unwrap();
    for (i, h) in ls.bus.health().iter().enumerate() {
        assert_eq!(h.last.unwrap().0.mode, Mode::Stopped, "servo {i}");
    }
}
