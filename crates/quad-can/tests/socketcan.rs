//! The SocketCAN transport against the real Linux CAN stack: vcan interfaces
//! with the CAN FD MTU in a VM (crates/quad-can/vm). On this build machine's
//! kernel, which has no CAN, opening a socket must say so plainly.
//!
//! `cargo test` runs `in_a_vm_with_real_socketcan`, which boots the VM with this
//! very test binary and runs `inside_vm_cycles_over_vcan` there (where
//! QUAD_VCAN is set). Without the VM tooling prepared
//! (`crates/quad-can/vm/prepare.sh`) that test is skipped with a note, unless
//! QUAD_REQUIRE_VM=1 (CI sets it) makes it fail.

use std::path::Path;

use moteus_protocol::CanFdFrame;
use quad_can::socketcan::SocketCanTransport;
use quad_can::{CommandLimits, JointUnits, Mode, PositionTarget, QueryResolutions, ServoAddress, ServoBus, ServoCommand, ServoSpec, Transport, TransportError};
use quad_sim::moteus::{EmulatedServo, FrameEffects};
use socketcan::id::FdFlags;
use socketcan::{CanAnyFrame, CanFdSocket, EmbeddedFrame, ExtendedId, Frame, Socket};

fn in_vm() -> Option<Vec<String>> {
    std::env::var("QUAD_VCAN").ok().map(|v| v.split([',', ' ']).filter(|s| !s.is_empty()).map(String::from).collect())
}

#[test]
fn without_kernel_can_the_error_says_so() {
    if in_vm().is_some() {
        return;
    }
    // a name no machine has (a Pi with a CAN HAT has a real can0): the code is
    // under test, not the host
    const NONE: &str = "quadnocan7";
    match SocketCanTransport::open(&[(1, NONE)]) {
        Err(TransportError::NoSocketCan { interface, .. }) => assert_eq!(interface, NONE),
        Err(TransportError::NoInterface { interface }) => assert_eq!(interface, NONE), // a kernel with CAN
        Err(e) => panic!("unexpected error: {e}"),
        Ok(_) => panic!("an interface named {NONE} exists?"),
    }
    let e = SocketCanTransport::open(&[(1, NONE)]).err().unwrap().to_string();
    assert!(e.contains(NONE) && (e.contains("no SocketCAN") || e.contains("no such CAN interface")), "{e}");
}

#[test]
fn in_a_vm_with_real_socketcan() {
    if in_vm().is_some() {
        return;
    }
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("vm/run-in-vm.sh");
    let cache = std::env::var("QUAD_VM_CACHE").map(std::path::PathBuf::from).unwrap_or_else(|_| Path::new(&std::env::var("HOME").unwrap_or_default()).join(".cache/quad-vm"));
    let required = std::env::var("QUAD_REQUIRE_VM").is_ok_and(|v| v == "1");
    if !cache.join("current").exists() {
        quad_can::test_support::skip("socketcan::in_a_vm_with_real_socketcan", &format!("the SocketCAN VM is not prepared in {} (run crates/quad-can/vm/prepare.sh)", cache.display()), required);
        return;
    }
    let me = std::env::current_exe().unwrap();
    let out = std::process::Command::new(&script).arg(&me).args(["--exact", "inside_vm_cycles_over_vcan", "--ignored", "--nocapture", "--test-threads", "1"]).output().expect("run-in-vm.sh");
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "inside the VM:\n{text}");
    assert!(text.contains("test result: ok. 1 passed"), "the test did not run in the VM:\n{text}");
    assert!(text.contains("vcan cycles: 200"), "{text}");
}

/// A servo on the far side of a vcan: a second socket with emulated moteus servos.
fn spawn_servos(iface: String, ids: Vec<u8>, stop: std::sync::Arc<std::sync::atomic::AtomicBool>) -> std::thread::JoinHandle<u64> {
    std::thread::spawn(move || {
        let sock = CanFdSocket::open(&iface).unwrap();
        sock.set_read_timeout(std::time::Duration::from_millis(20)).unwrap();
        let mut servos: Vec<EmulatedServo> = ids.iter().map(|&i| EmulatedServo::new(i)).collect();
        let mut answered = 0;
        while !stop.load(std::sync::atomic::Ordering::Relaxed) {
            let Ok(CanAnyFrame::Fd(f)) = sock.read_frame() else { continue };
            assert!(f.is_brs(), "bit-rate switch set on the wire");
            let mut frame = CanFdFrame::new();
            frame.arbitration_id = f.raw_id() & libc::CAN_EFF_MASK;
            frame.size = f.data().len() as u8;
            frame.data[..f.data().len()].copy_from_slice(f.data());
            let dest = (frame.arbitration_id & 0x7f) as u8;
            let Some(s) = servos.iter_mut().find(|s| s.id == dest) else { continue };
            let mut fx = FrameEffects::default();
            if let Some(req) = s.receive(&frame, &mut fx) {
                if fx.commanded_mode == Some(Mode::Position) {
                    s.telemetry.mode = Mode::Position;
                    s.telemetry.position = s.command.position;
                }
                let r = s.reply(&req);
                let mut data = [0x50u8; 64];
                data[..r.size as usize].copy_from_slice(r.payload());
                let n = quad_can::wire::dlc_bytes(r.size as usize);
                let out = socketcan::CanFdFrame::with_flags(ExtendedId::new(r.arbitration_id).unwrap(), &data[..n], FdFlags::BRS).unwrap();
                sock.write_frame(&out).unwrap();
                answered += 1;
            }
        }
        answered
    })
}

#[test]
#[ignore = "runs inside the VM (see in_a_vm_with_real_socketcan)"]
fn inside_vm_cycles_over_vcan() {
    let ifaces = in_vm().expect("QUAD_VCAN names the vcan interfaces");
    assert!(ifaces.len() >= 4, "{ifaces:?}");
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let mut specs = Vec::new();
    let mut peers = Vec::new();
    for (b, iface) in ifaces.iter().take(4).enumerate() {
        let bus = b as u8 + 1;
        let ids: Vec<u8> = (1..=3).map(|j| 10 * bus + j).collect();
        for &id in &ids {
            specs.push(ServoSpec { address: ServoAddress { bus, id }, units: JointUnits::new(if id % 2 == 0 { -1 } else { 1 }) });
        }
        peers.push(spawn_servos(iface.clone(), ids, stop.clone()));
    }
    std::thread::sleep(std::time::Duration::from_millis(50));
    let names: Vec<(u8, &str)> = ifaces.iter().take(4).enumerate().map(|(i, s)| (i as u8 + 1, s.as_str())).collect();
    let t = SocketCanTransport::open(&names).unwrap();
    let limits = CommandLimits { max_torque_nm: 32.3, max_velocity_rad_s: 60.0, max_watchdog_timeout_s: 0.1 };
    let mut bus = ServoBus::new(t, specs.clone(), limits, QueryResolutions::default()).unwrap();
    let mut cycles = 0;
    for k in 0..200 {
        let cmds: Vec<ServoCommand> = (0..12).map(|i| ServoCommand::Position(PositionTarget { position_rad: Some(0.01 * (k + i) as f64), ..Default::default() })).collect();
        let now = bus.transport.now();
        let r = bus.cycle(&cmds, now + 500_000_000).unwrap();
        assert_eq!((r.replies, r.missing, r.malformed), (12, 0, 0), "cycle {k}: {r:?}");
        for (i, h) in bus.health().iter().enumerate() {
            assert!((h.last.unwrap().0.position_rad - 0.01 * (k + i) as f64).abs() < 1e-6, "servo {i}");
        }
        cycles += 1;
    }
    // a servo that is not there: missing, and the deadline holds
    let mut absent = specs.clone();
    absent.push(ServoSpec { address: ServoAddress { bus: 1, id: 99 }, units: JointUnits::new(1) });
    // one transport at a time claims the interfaces (lock.rs): a second open while the first lives is refused
    let refused = SocketCanTransport::open(&names).err().map(|e| e.to_string()).unwrap_or_default();
    assert!(refused.contains("in use by another program"), "{refused}");
    drop(bus);
    let t = SocketCanTransport::open(&names).unwrap();
    let mut bus2 = ServoBus::new(t, absent, limits, QueryResolutions::default()).unwrap();
    let now = bus2.transport.now();
    let r = bus2.cycle(&[ServoCommand::Query; 13], now + 50_000_000).unwrap();
    assert_eq!((r.replies, r.missing), (12, 1));
    assert!(bus2.transport.now() - now < 200_000_000);
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let answered: u64 = peers.into_iter().map(|p| p.join().unwrap()).sum();
    assert!(answered >= 2400);
    println!("vcan cycles: {cycles}");
}
