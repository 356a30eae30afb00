//! The daemon over the real Linux CAN stack: `quadd servos provision` and
//! `quadd run --socketcan vcan0,vcan1,vcan2,vcan3` inside the SocketCAN VM
//! (crates/quad-can/vm: a stock Debian kernel under qemu), against emulated
//! moteus register files on the far side of each vcan (this test's own
//! threads). The servos follow position commands but have no physics, so
//! homing's knees never meet a hard stop: the run must provision, pass the
//! configuration check, home over vcan, and fault with the homing timeout —
//! the daemon's cycle, its diagnostic channel and its fault path on SocketCAN.
//!
//! The VM runs under software emulation (tens of times slower than the host),
//! so the loop runs at 50 Hz there.

use std::path::Path;
use std::process::Command;

use quad_can::{CanFdFrame, Mode};
use quad_sim::moteus::{EmulatedServo, FrameEffects};
use socketcan::id::FdFlags;
use socketcan::{CanAnyFrame, CanFdSocket, EmbeddedFrame, ExtendedId, Frame, Socket};

const ROOT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../..");

fn in_vm() -> Option<Vec<String>> {
    std::env::var("QUAD_VCAN").ok().map(|v| v.split([',', ' ']).filter(|s| !s.is_empty()).map(String::from).collect())
}

#[test]
fn the_daemon_runs_over_socketcan_in_a_vm() {
    if in_vm().is_some() {
        return;
    }
    let script = Path::new(ROOT).join("crates/quad-can/vm/run-in-vm.sh");
    let cache = std::env::var("QUAD_VM_CACHE").map(std::path::PathBuf::from).unwrap_or_else(|_| Path::new(&std::env::var("HOME").unwrap_or_default()).join(".cache/quad-vm"));
    let required = std::env::var("QUAD_REQUIRE_VM").is_ok_and(|v| v == "1");
    if !cache.join("current").exists() {
        quad_can::test_support::skip(
            "run_socketcan_vm::the_daemon_runs_over_socketcan_in_a_vm",
            &format!("the SocketCAN VM is not prepared in {} (run crates/quad-can/vm/prepare.sh)", cache.display()),
            required,
        );
        return;
    }
    let me = std::env::current_exe().unwrap();
    let config = Path::new(ROOT).join("config").canonicalize().unwrap();
    let out = Command::new(&script)
        .arg(&me)
        .args(["--exact", "inside_vm_the_daemon_provisions_homes_and_faults_over_vcan", "--ignored", "--nocapture", "--test-threads", "1"])
        .env("QUAD_VM_INCLUDE", format!("{} {}", env!("CARGO_BIN_EXE_quadd"), config.display()))
        .env("QUAD_VM_TIMEOUT", "240")
        .env("QUAD_VM_SMP", "2")
        .env("QUAD_VM_MEM", "1024")
        .output()
        .expect("run-in-vm.sh");
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "inside the VM:\n{text}");
    assert!(text.contains("test result: ok. 1 passed"), "the test did not run in the VM:\n{text}");
}

/// One vcan's emulated servos: register files that answer the real protocol
/// (and the console), their position following position commands.
fn peer(iface: String, ids: Vec<u8>, stop: std::sync::Arc<std::sync::atomic::AtomicBool>) -> std::thread::JoinHandle<u64> {
    std::thread::spawn(move || {
        let sock = CanFdSocket::open(&iface).unwrap();
        sock.set_read_timeout(std::time::Duration::from_millis(20)).unwrap();
        let mut servos: Vec<EmulatedServo> = ids.iter().map(|&i| EmulatedServo::new(i)).collect();
        let mut answered = 0;
        while !stop.load(std::sync::atomic::Ordering::Relaxed) {
            let Ok(CanAnyFrame::Fd(f)) = sock.read_frame() else { continue };
            let mut frame = CanFdFrame::new();
            frame.arbitration_id = f.raw_id() & libc::CAN_EFF_MASK;
            frame.size = f.data().len() as u8;
            frame.data[..f.data().len()].copy_from_slice(f.data());
            let dest = (frame.arbitration_id & 0x7f) as u8;
            let Some(s) = servos.iter_mut().find(|s| s.id == dest) else { continue };
            let mut fx = FrameEffects::default();
            let req = s.receive(&frame, &mut fx);
            if let Some(mode) = fx.commanded_mode {
                s.telemetry.mode = mode;
                if mode == Mode::Position && s.command.position.is_finite() {
                    s.telemetry.position = s.command.position;
                }
            }
            if let Some(req) = req {
                let r = s.reply(&req);
                let mut data = [0x50u8; 64];
                data[..r.size as usize].copy_from_slice(r.payload());
                let n = quad_can::wire::dlc_bytes(r.size as usize);
                let out = socketcan::CanFdFrame::with_flags(ExtendedId::new(r.arbitration_id).unwrap(), &data[..n], FdFlags::BRS).unwrap();
                let _ = sock.write_frame(&out);
                answered += 1;
            }
        }
        answered
    })
}

#[test]
#[ignore = "runs inside the VM (see the_daemon_runs_over_socketcan_in_a_vm)"]
fn inside_vm_the_daemon_provisions_homes_and_faults_over_vcan() {
    let ifaces = in_vm().expect("QUAD_VCAN names the vcan interfaces");
    assert!(ifaces.len() >= 4, "{ifaces:?}");
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let peers: Vec<_> = ifaces.iter().take(4).enumerate().map(|(b, iface)| peer(iface.clone(), (1..=3).map(|j| 10 * (b as u8 + 1) + j).collect(), stop.clone())).collect();
    std::thread::sleep(std::time::Duration::from_millis(100));
    let devices = ifaces[..4].join(",");
    let config = format!("{ROOT}/config/quad_v2.toml");
    let quadd = |args: &[&str]| {
        let o = Command::new(env!("CARGO_BIN_EXE_quadd")).args(args).output().unwrap();
        (o.status.code().unwrap_or(-1), String::from_utf8_lossy(&o.stdout).into_owned(), String::from_utf8_lossy(&o.stderr).into_owned())
    };
    // fresh servos: the check refuses them, naming a servo and a key
    let scenario = "/tmp/vm-stand.toml";
    std::fs::write(scenario, "duration = 14.0\n[[at]]\nt = 0.5\ndo = \"stand\"\n").unwrap();
    let run = ["run", "--config", &config, "--socketcan", &devices, "--rate", "50", "--no-rt", "--allow", "no-realtime,no-imu", "--scenario", scenario, "--summary-json", "/tmp/vm-run.json"];
    let (code, _, err) = quadd(&run);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("servo 11") && err.contains("quadd servos provision"), "{err}");
    // provisioned over vcan: written, read back, stored
    let (code, out, err) = quadd(&["servos", "--config", &config, "provision", "--socketcan", &devices]);
    assert_eq!(code, 0, "{out}{err}");
    assert!(out.contains("provisioned 12 servos"), "{out}");
    // the run: idle, homing over vcan (its requests on the diagnostic channel), then the knees
    // never meet a stop (no physics): the homing timeout, reported as such
    let (code, out, err) = quadd(&run);
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let answered: u64 = peers.into_iter().map(|p| p.join().unwrap()).sum();
    assert_eq!(code, 0, "{out}{err}");
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string("/tmp/vm-run.json").unwrap()).unwrap();
    let to: Vec<&str> = v["transitions"].as_array().unwrap().iter().map(|t| t["to"].as_str().unwrap()).collect();
    assert_eq!(to, ["homing", "fault"], "{out}");
    assert_eq!(v["faults"][0]["kind"], "homing_timeout", "{}", v["faults"]);
    assert!(v["loop"]["cycles"].as_u64().unwrap() > 300, "{}", v["loop"]);
    assert!(answered > 300 * 12, "{answered} replies");
    println!("daemon over vcan: {} cycles, {answered} replies, fault {}", v["loop"]["cycles"], v["faults"][0]["cause"]);
}
