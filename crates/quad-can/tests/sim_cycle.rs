//! The scheduler on the simulated network: all servos every cycle, faults
//! counted and reported, timing against the planner's physical minimum.

use quad_can::plan::{CycleFrames, plan};
use quad_can::sim::{Fault, SimConfig, SimNetwork};
use quad_can::wire::BitRates;
use quad_can::{CommandLimits, JointUnits, Mode, PositionTarget, QueryResolutions, ServoAddress, ServoBus, ServoCommand, ServoSpec, Transport};
use quad_sim::moteus::FollowingServo;

const LIMITS: CommandLimits = CommandLimits { max_torque_nm: 32.3, max_velocity_rad_s: 60.0, max_watchdog_timeout_s: 0.1 };

fn quad_v2_servos() -> Vec<ServoSpec> {
    let dirs = [[1, -1, 1], [1, 1, -1], [-1, -1, 1], [-1, 1, -1]];
    let mut v = Vec::new();
    for leg in 1..=4u8 {
        for j in 1..=3u8 {
            v.push(ServoSpec { address: ServoAddress { bus: leg, id: 10 * leg + j }, units: JointUnits::new(dirs[leg as usize - 1][j as usize - 1]) });
        }
    }
    v
}

fn network(servos: &[ServoSpec]) -> SimNetwork {
    let mut net = SimNetwork::new(SimConfig::default());
    for s in servos {
        net.attach(s.address.bus, Box::new(FollowingServo::new(s.address.id)));
    }
    net
}

fn commands(t: f64) -> Vec<ServoCommand> {
    (0..12)
        .map(|i| ServoCommand::Position(PositionTarget { position_rad: Some(0.3 * (t + i as f64).sin()), velocity_rad_s: Some(0.1), feedforward_torque_nm: Some(0.5), ..Default::default() }))
        .collect()
}

#[test]
fn every_servo_every_cycle_in_joint_units() {
    let servos = quad_v2_servos();
    let mut bus = ServoBus::new(network(&servos), servos.clone(), LIMITS, QueryResolutions::default()).unwrap();
    for k in 0..100 {
        let now = bus.transport.now();
        let cmds = commands(k as f64 * 0.01);
        let r = bus.cycle(&cmds, now + 2_500_000).unwrap();
        assert_eq!((r.replies, r.missing, r.malformed, r.lost), (12, 0, 0, 0), "cycle {k}: {r:?}");
        for (i, h) in bus.health().iter().enumerate() {
            let (state, _) = h.last.unwrap();
            let ServoCommand::Position(t) = cmds[i] else { unreachable!() };
            assert_eq!(state.mode, Mode::Position);
            // the servo saw turns with its direction sign; we get radians back unchanged
            assert!((state.position_rad - t.position_rad.unwrap()).abs() < 1e-6, "servo {i}");
        }
        bus.transport.advance_to(now + 2_500_000);
    }
}

#[test]
fn achieved_cycle_time_is_within_10_percent_of_the_planners_minimum() {
    let servos = quad_v2_servos();
    let p = plan(&servos.iter().map(|s| s.address).collect::<Vec<_>>(), &CycleFrames::default(), BitRates::default(), 0, None);
    let minimum_ns = p.buses.iter().map(|b| b.cycle_ns).max().unwrap();
    let mut bus = ServoBus::new(network(&servos), servos.clone(), LIMITS, QueryResolutions::default()).unwrap();
    let mut worst = 0;
    for k in 0..50 {
        let start = bus.transport.now();
        let r = bus.cycle(&commands(k as f64), start + 5_000_000).unwrap();
        assert_eq!(r.replies, 12);
        worst = worst.max(r.finished - r.started);
        bus.transport.advance_to(start + 1_000_000);
    }
    let ratio = worst as f64 / minimum_ns as f64;
    assert!((0.9..1.10).contains(&ratio), "achieved {worst} ns vs planned minimum {minimum_ns} ns ({ratio:.3})");
}

#[test]
fn missing_and_malformed_replies_are_counted_and_three_misses_lose_a_servo() {
    let servos = quad_v2_servos();
    let mut net = network(&servos);
    net.set_fault(2, 22, Fault { absent: true, ..Default::default() });
    net.set_fault(3, 31, Fault { corrupt_probability: 1.0, ..Default::default() });
    net.set_fault(4, 43, Fault { drop_next: 2, ..Default::default() });
    let mut bus = ServoBus::new(net, servos.clone(), LIMITS, QueryResolutions::default()).unwrap();
    let idx = |id: u8| servos.iter().position(|s| s.address.id == id).unwrap();
    let mut reports = Vec::new();
    for k in 0..4 {
        let now = bus.transport.now();
        let r = bus.cycle(&commands(k as f64), now + 2_000_000).unwrap();
        // never past the deadline
        assert!(r.finished <= now + 2_000_000 && bus.transport.now() <= now + 2_000_000);
        reports.push(r);
    }
    let h = bus.health();
    assert_eq!(h[idx(22)].misses, 4);
    assert!(h[idx(22)].lost() && h[idx(22)].last.is_none());
    assert!(h[idx(31)].malformed >= 4 && h[idx(31)].lost());
    // two dropped replies, then back: not lost, and its last good state is fresh
    assert_eq!(h[idx(43)].misses, 2);
    assert!(!h[idx(43)].lost() && h[idx(43)].fresh);
    assert_eq!(reports[0].missing, 3);
    assert_eq!(reports[3].missing, 2);
    assert_eq!(reports[2].lost, 2);
    // the others are fine
    assert!(h[idx(11)].fresh && h[idx(11)].misses == 0);
    // a delayed servo past the deadline counts as missing, and its late reply is not mistaken for the next cycle's
    let mut net = network(&servos);
    // late past the deadline (1 ms) but before the next cycle (2.5 ms): discarded at the next start.
    // (moteus replies carry no sequence number: one later than a whole period is indistinguishable
    // from the next cycle's reply on any transport.)
    net.set_fault(1, 12, Fault { delay_ns: 1_200_000, ..Default::default() });
    let mut bus = ServoBus::new(net, servos.clone(), LIMITS, QueryResolutions::default()).unwrap();
    let mut late = 0;
    for k in 0..5 {
        let now = bus.transport.now();
        let r = bus.cycle(&commands(k as f64), now + 1_000_000).unwrap();
        assert_eq!(r.missing, 1, "cycle {k}");
        late += r.late;
        bus.transport.advance_to(now + 2_500_000);
    }
    let h = bus.health()[idx(12)];
    assert!(h.last.is_none() && h.misses == 5 && h.lost(), "{h:?}");
    assert_eq!(late, 4, "late replies discarded at the next cycle's start");
}

#[test]
fn refused_commands_send_nothing() {
    let servos = quad_v2_servos();
    let mut bus = ServoBus::new(network(&servos), servos.clone(), LIMITS, QueryResolutions::default()).unwrap();
    let mut cmds = commands(0.0);
    cmds[5] = ServoCommand::Position(PositionTarget { max_torque_nm: Some(50.0), ..Default::default() });
    let e = bus.cycle(&cmds, 1_000_000).unwrap_err();
    assert!(e.to_string().contains("servo 23 on bus 2: max_torque_nm = 50"), "{e}");
    assert_eq!(bus.transport.stats.host_frames, 0);
    cmds[5] = ServoCommand::Position(PositionTarget { position_rad: Some(f64::NAN), feedforward_torque_nm: Some(f64::NAN), ..Default::default() });
    assert!(bus.cycle(&cmds, 1_000_000).is_err());
    assert_eq!(bus.transport.stats.host_frames, 0);
}

#[test]
fn stop_and_query_commands() {
    let servos = quad_v2_servos();
    let mut bus = ServoBus::new(network(&servos), servos.clone(), LIMITS, QueryResolutions::default()).unwrap();
    bus.cycle(&commands(1.0), 2_000_000).unwrap();
    let r = bus.cycle(&vec![ServoCommand::Stop; 12], 4_000_000).unwrap();
    assert_eq!(r.replies, 12);
    assert!(bus.health().iter().all(|h| h.last.unwrap().0.mode == Mode::Stopped));
    let r = bus.cycle(&vec![ServoCommand::Query; 12], 6_000_000).unwrap();
    assert_eq!(r.replies, 12);
}

#[test]
fn diagnostic_channel_configures_a_servo() {
    use quad_can::diagnostic::{DiagnosticError, command};
    let servos = quad_v2_servos();
    let mut net = network(&servos);
    let a = ServoAddress { bus: 2, id: 21 };
    assert_eq!(command(&mut net, a, "conf set servo.pid_position.kp 150.0", 50_000_000).unwrap(), "");
    assert_eq!(command(&mut net, a, "conf get servo.pid_position.kp", 50_000_000).unwrap(), "150.000000");
    assert_eq!(command(&mut net, a, "conf write", 50_000_000).unwrap(), "");
    assert_eq!(command(&mut net, a, "d cfg-set-output 0.25", 50_000_000).unwrap(), "");
    let e = command(&mut net, a, "conf get no.such.field", 50_000_000).unwrap_err();
    assert!(matches!(e, DiagnosticError::Refused { .. }), "{e}");
    // a long line crosses several frames
    let long = format!("conf set servo.pid_position.kp 1.5{}", "0".repeat(80));
    assert_eq!(command(&mut net, a, &long, 50_000_000).unwrap(), "");
    assert_eq!(command(&mut net, a, "conf get servo.pid_position.kp", 50_000_000).unwrap(), "1.500000");
    // as the firmware: an unknown group or field is refused
    let e = command(&mut net, a, &format!("conf set {} 1.5", "x.".repeat(40) + "y"), 50_000_000).unwrap_err();
    assert!(matches!(&e, DiagnosticError::Refused { answer, .. } if answer == "ERR unknown group"), "{e}");
    // an absent servo times out, and says so
    net.set_fault(1, 11, Fault { absent: true, ..Default::default() });
    let e = command(&mut net, ServoAddress { bus: 1, id: 11 }, "conf write", 20_000_000).unwrap_err();
    assert!(matches!(e, DiagnosticError::Timeout { id: 11, .. }), "{e}");
}

#[test]
fn start_up_configuration_is_written_and_read_back() {
    use quad_can::diagnostic::{command, write_configuration};
    let servos = quad_v2_servos();
    let mut net = network(&servos);
    let lines: Vec<String> =
        ["servopos.position_max nan", "servo.pid_position.kp 150.0", "servo.pid_position.kd 10.0", "motor_position.rotor_to_output_ratio 0.0526315789"].iter().map(|s| s.to_string()).collect();
    for s in &servos {
        write_configuration(&mut net, s.address, &lines, true, 50_000_000).unwrap();
    }
    let a = ServoAddress { bus: 3, id: 32 };
    assert_eq!(command(&mut net, a, "conf get servo.pid_position.kd", 50_000_000).unwrap(), "10.000000");
    assert_eq!(command(&mut net, a, "conf get servopos.position_max", 50_000_000).unwrap(), "nan");
    assert_eq!(command(&mut net, a, "conf get motor_position.rotor_to_output_ratio", 50_000_000).unwrap(), "0.052632");
}

#[test]
fn one_buses_error_costs_only_that_buses_frames() {
    use quad_can::sim::BusFault;
    let servos = quad_v2_servos();
    let mut bus = ServoBus::new(network(&servos), servos.clone(), LIMITS, QueryResolutions::default()).unwrap();
    // a burst as long as one cycle's sends on bus 2 (its three servos)
    bus.transport.set_bus_fault(2, BusFault { burst: 3, persistent: false });
    let now = bus.transport.now();
    let r = bus.cycle(&commands(0.0), now + 2_500_000).unwrap();
    assert_eq!((r.replies, r.missing, r.bus_errors[2]), (9, 3, 3), "{r:?}");
    assert_eq!(r.bus_errors.iter().map(|&n| n as u32).sum::<u32>(), 3);
    for (s, h) in servos.iter().zip(bus.health()) {
        assert_eq!(h.fresh, s.address.bus != 2, "{:?}", s.address);
    }
    bus.transport.advance_to(now + 2_500_000);
    let r = bus.cycle(&commands(0.01), now + 5_000_000).unwrap();
    assert_eq!((r.replies, r.bus_errors[2]), (12, 0), "the burst is over: {r:?}");
    // a failed bus: its servos are lost after three cycles, the others stay fresh
    bus.transport.set_bus_fault(3, BusFault { burst: 0, persistent: true });
    for k in 0..3u64 {
        bus.transport.advance_to(now + 5_000_000 + k * 2_500_000);
        let r = bus.cycle(&commands(0.02), now + 7_500_000 + k * 2_500_000).unwrap();
        assert_eq!(r.replies, 9);
    }
    let lost: Vec<u8> = servos.iter().zip(bus.health()).filter(|(_, h)| h.lost()).map(|(s, _)| s.address.id).collect();
    assert_eq!(lost, vec![31, 32, 33]);
}

/// The network behind a transport whose device fails: every call an I/O error
/// no bus owns (a failed SPI transfer, a poll), or one bus's device gone (ENETDOWN).
struct Failing {
    net: SimNetwork,
    whole: bool,
    bus_down: Option<u8>,
}

impl Transport for Failing {
    fn buses(&self) -> &[u8] {
        self.net.buses()
    }
    fn now(&self) -> quad_can::Nanos {
        self.net.now()
    }
    fn send(&mut self, frame: &quad_can::CanFdFrame) -> Result<(), quad_can::TransportError> {
        if self.whole {
            return Err(quad_can::TransportError::Io { context: "spidev: register 0x30".into(), source: std::io::Error::from_raw_os_error(libc::EIO) });
        }
        match (self.bus_down, frame.channel) {
            (Some(b), Some(c)) if c == b as usize => Err(quad_can::TransportError::BusIo { bus: b, op: "SocketCAN write", errno: libc::ENETDOWN }),
            _ => self.net.send(frame),
        }
    }
    fn receive(&mut self, deadline: quad_can::Nanos) -> Result<Option<quad_can::CanFdFrame>, quad_can::TransportError> {
        if self.whole {
            self.net.advance_to(deadline);
            return Err(quad_can::TransportError::Io { context: "poll".into(), source: std::io::Error::from_raw_os_error(libc::EIO) });
        }
        self.net.receive(deadline)
    }
}

#[test]
fn transport_io_errors_are_counted_as_bus_errors_and_never_end_the_cycle() {
    let servos = quad_v2_servos();
    let t = Failing { net: network(&servos), whole: false, bus_down: Some(4) };
    let mut bus = ServoBus::new(t, servos.clone(), LIMITS, QueryResolutions::default()).unwrap();
    let now = bus.transport.now();
    // one interface down: its writes fail, the other buses answer
    let r = bus.cycle(&commands(0.0), now + 2_500_000).unwrap();
    assert_eq!((r.replies, r.missing, r.bus_errors[4], r.bus_errors[0]), (9, 3, 3, 0), "{r:?}");
    // the whole transport failing: every servo missing, the errors in slot 0, no error returned
    bus.transport.bus_down = None;
    bus.transport.whole = true;
    for k in 1..=3u64 {
        let r = bus.cycle(&commands(0.01), now + (k + 1) * 2_500_000).unwrap();
        assert_eq!((r.replies, r.missing), (0, 12), "{r:?}");
        assert!(r.bus_errors[0] >= 12 && r.bus_errors[0] <= 14, "one error per send, one draining, one collecting: {r:?}");
    }
    assert!(bus.health().iter().all(|h| h.lost()), "three silent cycles lose every servo");
    // the device back: the servos answer again
    bus.transport.whole = false;
    let r = bus.cycle(&commands(0.02), now + 12_500_000).unwrap();
    assert_eq!((r.replies, r.bus_errors.iter().map(|&n| n as u32).sum::<u32>()), (12, 0), "{r:?}");
}
