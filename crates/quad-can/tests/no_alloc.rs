//! The per-cycle host path does not allocate: encode, send, receive, route,
//! decode — measured on the simulated network (which itself reuses its buffers),
//! directly and through the pi3hat's registers (an emulated board).

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use quad_can::sim::{SimConfig, SimNetwork};
use quad_can::{CommandLimits, JointUnits, PositionTarget, QueryResolutions, ServoAddress, ServoBus, ServoCommand, ServoSpec, Transport};
use quad_sim::moteus::FollowingServo;

struct Counting;
static ALLOCS: AtomicUsize = AtomicUsize::new(0);
thread_local! {
    static COUNTED: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        if COUNTED.try_with(|c| c.get()).unwrap_or(false) {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
}
#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn a_cycle_of_12_servos_on_4_buses_does_not_allocate() {
    let specs: Vec<ServoSpec> = (1..=4u8).flat_map(|b| (1..=3u8).map(move |j| ServoSpec { address: ServoAddress { bus: b, id: 10 * b + j }, units: JointUnits::new(1) })).collect();
    let mut net = SimNetwork::new(SimConfig::default());
    for s in &specs {
        net.attach(s.address.bus, Box::new(FollowingServo::new(s.address.id)));
    }
    let limits = CommandLimits { max_torque_nm: 32.3, max_velocity_rad_s: 60.0, max_watchdog_timeout_s: 0.1 };
    let mut bus = ServoBus::new(net, specs, limits, QueryResolutions::default()).unwrap();
    let cmds: Vec<ServoCommand> =
        (0..12).map(|i| ServoCommand::Position(PositionTarget { position_rad: Some(0.1 * i as f64), velocity_rad_s: Some(0.0), feedforward_torque_nm: Some(0.5), ..Default::default() })).collect();
    // warm up: buffers reach their working size
    for _ in 0..10 {
        let t = bus.transport.now();
        bus.cycle(&cmds, t + 2_000_000).unwrap();
        bus.transport.advance_to(t + 2_500_000);
    }
    COUNTED.with(|c| c.set(true));
    let before = ALLOCS.load(Ordering::Relaxed);
    for _ in 0..1000 {
        let t = bus.transport.now();
        let r = bus.cycle(&cmds, t + 2_000_000).unwrap();
        assert_eq!(r.replies, 12);
        bus.transport.advance_to(t + 2_500_000);
    }
    let n = ALLOCS.load(Ordering::Relaxed) - before;
    COUNTED.with(|c| c.set(false));
    assert_eq!(n, 0, "allocations in 1000 cycles");
}

#[test]
fn a_cycle_through_the_pi3hat_s_registers_does_not_allocate() {
    use quad_can::pi3hat::{EmulatedPi3hat, Pi3hatConfig, Pi3hatTransport, Spi};
    let specs: Vec<ServoSpec> = (1..=4u8).flat_map(|b| (1..=3u8).map(move |j| ServoSpec { address: ServoAddress { bus: b, id: 10 * b + j }, units: JointUnits::new(1) })).collect();
    let mut net = SimNetwork::new(SimConfig::default());
    for s in &specs {
        net.attach(s.address.bus, Box::new(FollowingServo::new(s.address.id)));
    }
    let t = Pi3hatTransport::new(EmulatedPi3hat::new(net), &Pi3hatConfig::fd(&[1, 2, 3, 4])).unwrap();
    let limits = CommandLimits { max_torque_nm: 32.3, max_velocity_rad_s: 60.0, max_watchdog_timeout_s: 0.1 };
    let mut bus = ServoBus::new(t, specs, limits, QueryResolutions::default()).unwrap();
    let cmds: Vec<ServoCommand> =
        (0..12).map(|i| ServoCommand::Position(PositionTarget { position_rad: Some(0.1 * i as f64), velocity_rad_s: Some(0.0), feedforward_torque_nm: Some(0.5), ..Default::default() })).collect();
    let cycle = |bus: &mut ServoBus<Pi3hatTransport<EmulatedPi3hat<SimNetwork>>>| {
        let t0 = bus.transport.now();
        let r = bus.cycle(&cmds, t0 + 2_000_000).unwrap();
        assert_eq!(r.replies, 12);
        let wait = (t0 + 2_500_000).saturating_sub(bus.transport.now());
        bus.transport.spi_mut().pause(wait);
    };
    // warm up: buffers reach their working size
    for _ in 0..100 {
        cycle(&mut bus);
    }
    COUNTED.with(|c| c.set(true));
    let before = ALLOCS.load(Ordering::Relaxed);
    for _ in 0..1000 {
        cycle(&mut bus);
    }
    let n = ALLOCS.load(Ordering::Relaxed) - before;
    COUNTED.with(|c| c.set(false));
    assert_eq!(n, 0, "allocations in 1000 cycles through the pi3hat");
}
