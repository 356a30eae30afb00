//! The pi3hat transport against an emulated pi3hat behind the same SPI
//! registers (both written from mjbots' public library and firmware; neither
//! tried on hardware here), whose CAN side is the simulated network with
//! twelve emulated servos on JC1–JC4: the per-cycle scheduler runs over it
//! unchanged.

use quad_can::pi3hat::{Attitude, CanConfig, EmulatedPi3hat, ImuConfig, Pi3hatConfig, Pi3hatTransport, Processor, Spi, reg};
use quad_can::sim::{SimConfig, SimNetwork};
use quad_can::{CanFdFrame, CommandLimits, JointUnits, PositionTarget, QueryResolutions, ServoAddress, ServoBus, ServoCommand, ServoSpec, Transport, TransportError};
use quad_sim::moteus::FollowingServo;

fn specs() -> Vec<ServoSpec> {
    (1..=4u8).flat_map(|b| (1..=3u8).map(move |j| ServoSpec { address: ServoAddress { bus: b, id: 10 * b + j }, units: JointUnits::new(1) })).collect()
}

fn board() -> EmulatedPi3hat<SimNetwork> {
    let mut net = SimNetwork::new(SimConfig::default());
    for s in specs() {
        net.attach(s.address.bus, Box::new(FollowingServo::new(s.address.id)));
    }
    EmulatedPi3hat::new(net)
}

fn commands() -> Vec<ServoCommand> {
    (0..12).map(|i| ServoCommand::Position(PositionTarget { position_rad: Some(0.1 * i as f64), velocity_rad_s: Some(0.0), feedforward_torque_nm: Some(0.5), ..Default::default() })).collect()
}

const LIMITS: CommandLimits = CommandLimits { max_torque_nm: 32.3, max_velocity_rad_s: 60.0, max_watchdog_timeout_s: 0.1 };

#[test]
fn twelve_servos_on_four_buses_answer_every_cycle_through_the_board() {
    let t = Pi3hatTransport::new(board(), &Pi3hatConfig::fd(&[1, 2, 3, 4])).unwrap();
    let mut bus = ServoBus::new(t, specs(), LIMITS, QueryResolutions::default()).unwrap();
    let cmds = commands();
    let mut took = Vec::with_capacity(1000);
    for k in 0..1000 {
        let t0 = bus.transport.now();
        let r = bus.cycle(&cmds, t0 + 2_000_000).unwrap();
        assert_eq!((r.replies, r.missing, r.malformed, r.stray), (12, 0, 0, 0), "cycle {k}: {r:?}");
        took.push(r.finished - r.started);
        // the next cycle at 400 Hz
        let wait = (t0 + 2_500_000).saturating_sub(bus.transport.now());
        bus.transport.spi_mut().pause(wait);
    }
    // each servo's reply came back with the position it was sent (the servo follows)
    for (i, h) in bus.health().iter().enumerate() {
        let (s, _) = h.last.expect("a reply");
        assert!((s.position_rad - 0.1 * i as f64).abs() < 1e-3, "servo {i}: {s:?}");
    }
    assert_eq!(bus.transport.stats, Default::default());
    took.sort();
    // SPI at 10 MHz with the board's 3 µs pauses, the CAN-FD wire at 1/5 Mbit/s: well inside a 2.5 ms period
    let median = took[took.len() / 2];
    assert!((100_000..1_500_000).contains(&median), "median cycle {median} ns");
}

#[test]
fn the_transport_configures_the_board_and_reads_the_configuration_back() {
    // JC5 powers up as 125 kbit/s classic CAN and the IMU at the firmware's mounting
    let b = board();
    assert_eq!(b.can_config(5), Some(CanConfig::CLASSIC_125K));
    assert_eq!(b.imu_config(), ImuConfig::FIRMWARE_DEFAULT);
    let t = Pi3hatTransport::new(b, &Pi3hatConfig::fd(&[1, 5])).unwrap();
    assert_eq!(t.buses(), &[1, 5]);
    assert_eq!(t.spi().can_config(5), Some(CanConfig::FD_1M_5M));
    assert_eq!(t.spi().imu_config(), ImuConfig { rate_hz: 1000, ..ImuConfig::DEFAULT });
    // the configuration's mounting reaches the board's register
    let t = Pi3hatTransport::new(board(), &Pi3hatConfig::fd(&[1]).mounted([180.0, 0.0, -90.0])).unwrap();
    assert_eq!(t.spi().imu_config(), ImuConfig { roll_deg: 180.0, pitch_deg: 0.0, yaw_deg: -90.0, rate_hz: 1000 });

    // a board that does not take the configuration: the error names the bus and both values
    let mut b = board();
    b.ignore_config_writes = true;
    let e = Pi3hatTransport::new(b, &Pi3hatConfig::fd(&[5])).err().expect("refused").to_string();
    assert!(e.contains("bus 5") && e.contains("did not take") && e.contains("125000"), "{e}");
}

#[test]
fn a_board_that_is_not_a_pi3hat_is_refused_and_a_bus_beyond_jc5_does_not_exist() {
    let mut b = board();
    b.can_version = 0;
    let e = Pi3hatTransport::new(b, &Pi3hatConfig::fd(&[1])).err().expect("refused").to_string();
    assert!(e.contains("CAN bridge version 0") && e.contains("/dev/spidev1.0"), "{e}");
    assert!(matches!(Pi3hatTransport::new(board(), &Pi3hatConfig::fd(&[6])), Err(TransportError::NoSuchBus { bus: 6 })));
    let mut t = Pi3hatTransport::new(board(), &Pi3hatConfig::fd(&[1])).unwrap();
    let mut f = CanFdFrame::new();
    f.channel = Some(3);
    assert!(matches!(t.send(&f), Err(TransportError::NoSuchBus { bus: 3 })), "bus 3 is not configured");
}

#[test]
fn the_attitude_is_read_once_per_sample() {
    let mut t = Pi3hatTransport::new(board(), &Pi3hatConfig::fd(&[1])).unwrap();
    assert_eq!(t.attitude().unwrap(), None, "no sample yet");
    let a = Attitude { quaternion: [0.9998477, 0.0174524, 0.0, 0.0], rate_dps: [0.5, -0.25, 0.0], accel_mps2: [0.0, 0.02, -0.01] };
    t.spi_mut().set_attitude(a);
    assert_eq!(t.attitude().unwrap(), Some(a));
    assert_eq!(t.attitude().unwrap(), None, "the same sample is not read twice");
}

#[test]
fn frames_beyond_the_board_s_queue_are_dropped_and_the_status_register_checks_itself() {
    let mut b = board();
    // 40 queries to one servo on JC1: the board queues 32 replies, the rest are lost
    let mut q = CanFdFrame::new();
    q.channel = Some(1);
    q.arbitration_id = 0x8000 | 11;
    q.size = 3;
    q.data[..3].copy_from_slice(&[0x11, 0x00, 0x50]);
    for _ in 0..40 {
        b.can_mut().send(&q).unwrap();
    }
    b.pause(20_000_000);
    assert_eq!(b.dropped, 8);
    let mut s = [0u8; 7];
    b.read(Processor::CanA, reg::RX_STATUS, &mut s).unwrap();
    assert!(s[..6].iter().all(|&n| n >= 5) && s[6] == !s[..6].iter().fold(0u8, |a, &x| a.wrapping_add(x)), "{s:?}");
    let mut t = Pi3hatTransport::new(b, &Pi3hatConfig::fd(&[1])).unwrap();
    let mut n = 0;
    while let Some(f) = t.receive(t.now()).unwrap() {
        assert_eq!((f.channel, f.arbitration_id >> 8), (Some(1), 11));
        n += 1;
    }
    assert_eq!(n, 32);
}
