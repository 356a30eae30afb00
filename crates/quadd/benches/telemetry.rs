//! Telemetry's costs, printed as medians and percentiles (BENCHMARKS.md):
//! - the real-time thread's cost of one cycle frame: build it, copy the raw
//!   CAN frames in, loan + write + send on the state bus;
//! - publish → receive latency to a subscriber in another process, at 1 kHz;
//! - the logger's cost per frame (MCAP, zstd, view channels at 100 Hz) and the
//!   log's bytes per second at 1 kHz.
//!
//!     cargo bench -p quadd --bench telemetry
//!
//! The subscriber is this same executable run again with `--subscriber`.

use std::time::{Duration, Instant};

use iceoryx2::prelude::*;
use quad_config::SERVOS;
use quad_control::{CycleInput, CycleOutput, ServoInput};
use quad_telemetry::CycleFrame;
use quad_telemetry::ipc::{CYCLE_BUFFER, MAX_SUBSCRIBERS};
use quad_telemetry::log::{LogMeta, LogOptions, LogWriter};

fn now_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: a valid timespec.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

fn pct(v: &mut [u64], p: f64) -> f64 {
    v.sort_unstable();
    v[((v.len() - 1) as f64 * p) as usize] as f64
}

fn service(node: &Node<ipc::Service>, name: &str) -> iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, CycleFrame, ()> {
    node.service_builder(&ServiceName::new(name).unwrap())
        .publish_subscribe::<CycleFrame>()
        .enable_safe_overflow(true)
        .max_publishers(1)
        .max_subscribers(MAX_SUBSCRIBERS)
        .subscriber_max_buffer_size(CYCLE_BUFFER)
        .history_size(0)
        .open_or_create()
        .unwrap()
}

/// A plausible cycle: twelve servos with changing numbers (so compression is not flattered).
fn cycle(ctrl: &mut quad_control::Controller, k: u64) -> (CycleInput, CycleOutput) {
    let mut input = CycleInput { time_ns: k * 1_000_000, ..Default::default() };
    for (i, s) in input.servos.iter_mut().enumerate() {
        let x = (k as f64 * 1e-3 + i as f64).sin();
        *s = ServoInput {
            fresh: true,
            state: Some(quad_can::ServoState {
                mode: quad_can::Mode::Position,
                position_rad: x,
                velocity_rad_s: 0.1 * x,
                torque_nm: 2.0 * x,
                voltage_v: 24.0 + 0.01 * x,
                temperature_c: 35.0,
                fault: 0,
                home_state: Some(quad_can::HomeState::Output),
            }),
        };
    }
    let out = ctrl.step(&input);
    (input, out)
}

fn subscriber(name: &str, n: usize) {
    let node = NodeBuilder::new().signal_handling_mode(SignalHandlingMode::Disabled).create::<ipc::Service>().unwrap();
    let svc = service(&node, name);
    let sub = svc.subscriber_builder().buffer_size(CYCLE_BUFFER).create().unwrap();
    println!("ready");
    let mut lat = Vec::with_capacity(n);
    let t0 = Instant::now();
    while lat.len() < n && t0.elapsed() < Duration::from_secs(60) {
        match sub.receive().unwrap() {
            Some(s) => lat.push(now_ns().saturating_sub(s.timing.wake_late_ns)),
            None => std::hint::spin_loop(),
        }
    }
    println!("{} {} {} {}", lat.len(), pct(&mut lat, 0.5), pct(&mut lat, 0.99), pct(&mut lat, 0.999));
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if let Some(i) = args.iter().position(|a| a == "--subscriber") {
        return subscriber(&args[i + 1], args[i + 2].parse().unwrap());
    }
    if args.iter().any(|a| a == "--list") {
        return;
    }
    let mut ctrl = quad_control::testing::shipped_controller();
    let (input, out) = cycle(&mut ctrl, 1);
    let sent = vec![quad_can::CanFdFrame::new(); SERVOS];
    let received = vec![Some(quad_can::CanFdFrame::new()); SERVOS];

    // 1. the real-time thread's cost, and 2. latency to another process, at 1 kHz for 5 s
    let name = format!("quad/bench{}/cycle", std::process::id());
    let node = NodeBuilder::new().signal_handling_mode(SignalHandlingMode::Disabled).create::<ipc::Service>().unwrap();
    let svc = service(&node, &name);
    let publisher = svc.publisher_builder().create().unwrap();
    let n = 5000;
    let mut child = std::process::Command::new(std::env::current_exe().unwrap()).args(["--subscriber", &name, &n.to_string()]).stdout(std::process::Stdio::piped()).spawn().unwrap();
    let mut lines = std::io::BufRead::lines(std::io::BufReader::new(child.stdout.take().unwrap()));
    assert_eq!(lines.next().unwrap().unwrap(), "ready");
    std::thread::sleep(Duration::from_millis(100));
    let mut cost = Vec::with_capacity(n);
    let mut next = now_ns();
    for _ in 0..n {
        next += 1_000_000;
        while now_ns() < next {
            std::thread::sleep(Duration::from_micros(200));
        }
        let t0 = now_ns();
        let mut f = CycleFrame::new(&input, &out);
        f.tap(&sent, &received);
        // the send time rides in the frame, for the subscriber's latency
        f.timing.wake_late_ns = now_ns();
        publisher.loan_uninit().unwrap().write_payload(f).send().unwrap();
        cost.push(now_ns() - t0);
    }
    let res = lines.next().unwrap().unwrap();
    let _ = child.wait();
    println!("cycle frame: {} bytes", std::mem::size_of::<CycleFrame>());
    println!(
        "real-time thread, build + tap + publish: p50 {:.2} µs, p99 {:.2} µs, p99.9 {:.2} µs ({n} cycles at 1 kHz)",
        pct(&mut cost, 0.5) / 1e3,
        pct(&mut cost, 0.99) / 1e3,
        pct(&mut cost, 0.999) / 1e3
    );
    let r: Vec<f64> = res.split_whitespace().map(|x| x.parse().unwrap()).collect();
    println!("publish → receive (another process, busy-polling): {} samples, p50 {:.2} µs, p99 {:.2} µs, p99.9 {:.2} µs", r[0], r[1] / 1e3, r[2] / 1e3, r[3] / 1e3);

    // 3. the logger: cost per frame and bytes per second at 1 kHz (60 s of log)
    let cfg = quad_config::RobotConfig::load(concat!(env!("CARGO_MANIFEST_DIR"), "/../../config/quad_v2.toml")).unwrap();
    let meta = LogMeta {
        config_text: cfg.text.clone(),
        urdf_text: cfg.urdf_text().unwrap(),
        joint_names: std::array::from_fn(|i| cfg.legs[i / 3].joints[i % 3].clone()),
        rate_hz: 1000.0,
        source: "bench".into(),
        period_s: 1e-3,
        imu_available: true,
    };
    let path = std::env::temp_dir().join(format!("quad-bench-{}.mcap", std::process::id()));
    let mut w = LogWriter::create(&path, meta, LogOptions::default()).unwrap();
    let frames: Vec<CycleFrame> = (1..=1000u64)
        .map(|k| {
            let (i, o) = cycle(&mut ctrl, k);
            let mut f = CycleFrame::new(&i, &o);
            f.tap(&sent, &received);
            f
        })
        .collect();
    let seconds = 60u64;
    let mut per = Vec::with_capacity(1000 * seconds as usize);
    let wall = Instant::now();
    for s in 0..seconds {
        for (k, f0) in frames.iter().enumerate() {
            let mut f = *f0;
            f.cycle = s * 1000 + k as u64 + 1;
            f.input.time_ns = f.cycle * 1_000_000;
            let t0 = now_ns();
            w.cycle(&f).unwrap();
            per.push(now_ns() - t0);
        }
    }
    let stats = w.finish().unwrap();
    let total = wall.elapsed().as_secs_f64();
    println!(
        "logger: {:.1} µs per frame (p50 {:.1}, p99 {:.1}); {:.1} % of one core at 1 kHz; {:.0} kB/s of log at 1 kHz ({} bytes for {seconds} s)",
        total / per.len() as f64 * 1e6,
        pct(&mut per, 0.5) / 1e3,
        pct(&mut per, 0.99) / 1e3,
        total / seconds as f64 * 100.0,
        stats.bytes as f64 / seconds as f64 / 1e3,
        stats.bytes
    );
    let _ = std::fs::remove_file(&path);
}
