//! One full cycle — 12 servos on 4 buses — on the simulated network.
//!
//!     cargo bench -p quad-can --bench cycle
//!
//! Prints the achieved (simulated wire) cycle time against the planner's
//! physical minimum, then times the host's work per cycle.

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use moteus_protocol::CanFdFrame;
use moteus_protocol::command::PositionFormat;
use quad_can::pi3hat::{self, Spi};
use quad_can::plan::{CycleFrames, plan};
use quad_can::protocol::{decode_reply, encode};
use quad_can::sim::{SimConfig, SimNetwork};
use quad_can::wire::BitRates;
use quad_can::{CommandLimits, JointUnits, PositionTarget, QueryResolutions, ServoAddress, ServoBus, ServoCommand, ServoSpec, Transport};
use quad_sim::moteus::FollowingServo;

fn specs() -> Vec<ServoSpec> {
    (1..=4u8).flat_map(|b| (1..=3u8).map(move |j| ServoSpec { address: ServoAddress { bus: b, id: 10 * b + j }, units: JointUnits::new(if j == 2 { -1 } else { 1 }) })).collect()
}

fn bus() -> ServoBus<SimNetwork> {
    let s = specs();
    let mut net = SimNetwork::new(SimConfig::default());
    for x in &s {
        net.attach(x.address.bus, Box::new(FollowingServo::new(x.address.id)));
    }
    ServoBus::new(net, s, CommandLimits { max_torque_nm: 32.3, max_velocity_rad_s: 60.0, max_watchdog_timeout_s: 0.1 }, QueryResolutions::default()).unwrap()
}

fn commands() -> Vec<ServoCommand> {
    (0..12).map(|i| ServoCommand::Position(PositionTarget { position_rad: Some(0.1 * i as f64), velocity_rad_s: Some(0.2), feedforward_torque_nm: Some(1.0), ..Default::default() })).collect()
}

fn bench(c: &mut Criterion) {
    let cmds = commands();
    // achieved vs physical minimum
    let p = plan(&specs().iter().map(|s| s.address).collect::<Vec<_>>(), &CycleFrames::default(), BitRates::default(), 0, None);
    let minimum = p.buses.iter().map(|b| b.cycle_ns).max().unwrap();
    let mut b = bus();
    let mut achieved = Vec::new();
    for _ in 0..1000 {
        let t0 = b.transport.now();
        let r = b.cycle(&cmds, t0 + 10_000_000).unwrap();
        assert_eq!(r.replies, 12);
        achieved.push(r.finished - r.started);
        b.transport.advance_to(t0 + 1_000_000);
    }
    achieved.sort();
    let med = achieved[achieved.len() / 2];
    println!("achieved cycle (simulated wire time): median {med} ns, planner minimum {minimum} ns, ratio {:.3}; max rate {:.0} Hz", med as f64 / minimum as f64, p.max_rate_hz());

    let mut g = c.benchmark_group("cycle");
    let mut b = bus();
    g.bench_function("sim_12_servos_4_buses (host + simulated servos)", |bn| {
        bn.iter(|| {
            let t0 = b.transport.now();
            let r = b.cycle(black_box(&cmds), t0 + 10_000_000).unwrap();
            b.transport.advance_to(t0 + 1_000_000);
            r
        })
    });
    // the host's share: encode 12 commands and decode 12 replies
    let s = specs();
    let q = QueryResolutions::default();
    let (fmt, qf) = (PositionFormat::default(), q.format());
    let mut frames = vec![CanFdFrame::new(); 12];
    // (encoded once here too: with a name filter the bench below may not run, and the replies need them)
    for ((sp, cmd), f) in s.iter().zip(&cmds).zip(frames.iter_mut()) {
        encode(sp.address, cmd, &sp.units, &fmt, &qf, f);
    }
    g.bench_function("host_encode_12", |bn| {
        bn.iter(|| {
            for ((sp, cmd), f) in s.iter().zip(&cmds).zip(frames.iter_mut()) {
                encode(sp.address, black_box(cmd), &sp.units, &fmt, &qf, f);
            }
        })
    });
    let replies: Vec<CanFdFrame> = s
        .iter()
        .zip(&frames)
        .map(|(sp, f)| {
            let mut srv = quad_sim::moteus::EmulatedServo::new(sp.address.id);
            srv.handle(f, &mut Default::default()).unwrap()
        })
        .collect();
    g.bench_function("host_decode_12", |bn| bn.iter(|| replies.iter().zip(&s).map(|(r, sp)| decode_reply(black_box(r), &sp.units, &q).unwrap().1.position_rad).sum::<f64>()));

    // the pi3hat: the same cycle through the SPI registers of an emulated board
    // (host transport + the board's emulation + simulated servos), and the
    // transport's own register packing for 12 commands and 12 replies
    let mut p = pi3hat_bus();
    let mut emulated = Vec::new();
    let before = p.transport.spi().transactions;
    for _ in 0..1000 {
        let t0 = p.transport.now();
        let r = p.cycle(&cmds, t0 + 10_000_000).unwrap();
        assert_eq!(r.replies, 12);
        emulated.push(r.finished - r.started);
        p.transport.spi_mut().pause(1_000_000);
    }
    emulated.sort();
    let per_cycle = (p.transport.spi().transactions - before) as f64 / 1000.0;
    println!("pi3hat (emulated board, SPI 10 MHz + 3 µs pauses, buses 1/5 Mbit/s): cycle median {} ns in simulated time, {per_cycle:.1} SPI transactions a cycle", emulated[emulated.len() / 2]);
    g.bench_function("pi3hat_12_servos_4_buses (host + emulated board + simulated servos)", |bn| {
        bn.iter(|| {
            let t0 = p.transport.now();
            let r = p.cycle(black_box(&cmds), t0 + 10_000_000).unwrap();
            p.transport.spi_mut().pause(1_000_000);
            r
        })
    });
    let mut spi = [0u8; pi3hat::MAX_FRAME_BYTES];
    g.bench_function("pi3hat_pack_12_commands_unpack_12_replies", |bn| {
        bn.iter(|| {
            let mut n = 0;
            for f in &frames {
                n += pi3hat::encode_tx(black_box(f), 0, &mut spi).1;
            }
            for r in &replies {
                let k = pi3hat::encode_rx(0, r.arbitration_id, &r.data[..r.size as usize], &mut spi);
                n += pi3hat::decode_rx(black_box(&spi[..k])).map_or(0, |(_, _, d)| d.len());
            }
            n
        })
    });
    g.finish();
}

fn pi3hat_bus() -> ServoBus<pi3hat::Pi3hatTransport<pi3hat::EmulatedPi3hat<SimNetwork>>> {
    let s = specs();
    let mut net = SimNetwork::new(SimConfig::default());
    for x in &s {
        net.attach(x.address.bus, Box::new(FollowingServo::new(x.address.id)));
    }
    let t = pi3hat::Pi3hatTransport::new(pi3hat::EmulatedPi3hat::new(net), &pi3hat::Pi3hatConfig::fd(&[1, 2, 3, 4])).unwrap();
    ServoBus::new(t, s, CommandLimits { max_torque_nm: 32.3, max_velocity_rad_s: 60.0, max_watchdog_timeout_s: 0.1 }, QueryResolutions::default()).unwrap()
}

criterion_group! {
    name = benches;
    config = Criterion::default().warm_up_time(std::time::Duration::from_secs(1)).measurement_time(std::time::Duration::from_secs(3));
    targets = bench
}
criterion_main!(benches);
