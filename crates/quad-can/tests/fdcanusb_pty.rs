//! The fdcanusb transport against a peer on a pseudo-terminal that speaks the
//! device side of the protocol and answers with emulated moteus servos.

use std::fs::File;
use std::io::{BufRead, BufReader, Write};
use std::os::fd::FromRawFd;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use quad_can::fdcanusb::FdcanusbTransport;
use quad_can::fdcanusb::device::{HostLine, finish_line, format_rcv, parse_host_line};
use quad_can::{CommandLimits, JointUnits, Mode, PositionTarget, QueryResolutions, ServoAddress, ServoBus, ServoCommand, ServoSpec, Transport};
use quad_sim::moteus::{EmulatedServo, FrameEffects};

struct Peer {
    path: String,
    /// Held open so the master end never reads EIO before the transport opens the slave.
    _slave: File,
    stop: Arc<AtomicBool>,
    seen: Arc<Mutex<Vec<String>>>,
}

/// A pty whose master end behaves as an fdcanusb with servos `ids`.
fn peer(ids: &[u8], checksum: bool, corrupt_every: Option<usize>) -> Peer {
    let (mut master, mut slave) = (0, 0);
    let mut name = [0 as libc::c_char; 128];
    // SAFETY: out-pointers are valid; the name buffer is large enough for a pts path.
    let r = unsafe { libc::openpty(&mut master, &mut slave, name.as_mut_ptr(), std::ptr::null(), std::ptr::null()) };
    assert_eq!(r, 0, "openpty");
    // SAFETY: openpty wrote a NUL-terminated path.
    let path = unsafe { std::ffi::CStr::from_ptr(name.as_ptr()) }.to_string_lossy().into_owned();
    // raw mode on the master side too, so nothing is echoed or translated
    unsafe {
        let mut t: libc::termios = std::mem::zeroed();
        libc::tcgetattr(slave, &mut t);
        libc::cfmakeraw(&mut t);
        libc::tcsetattr(slave, libc::TCSANOW, &t);
    }
    // SAFETY: slave is an open fd we own.
    let slave = unsafe { File::from_raw_fd(slave) };
    // SAFETY: master is an open fd we own from here on.
    let file = unsafe { File::from_raw_fd(master) };
    let mut writer = file.try_clone().unwrap();
    let mut servos: Vec<EmulatedServo> = ids.iter().map(|&i| EmulatedServo::new(i)).collect();
    let stop = Arc::new(AtomicBool::new(false));
    let seen = Arc::new(Mutex::new(Vec::new()));
    let (stop2, seen2) = (stop.clone(), seen.clone());
    std::thread::spawn(move || {
        let mut reader = BufReader::new(file);
        let mut line = Vec::new();
        let mut n = 0usize;
        while !stop2.load(Ordering::Relaxed) {
            line.clear();
            match reader.read_until(b'\n', &mut line) {
                Ok(0) | Err(_) => break,
                Ok(_) => {}
            }
            let text = line.strip_suffix(b"\n").unwrap_or(&line);
            seen2.lock().unwrap().push(String::from_utf8_lossy(text).into_owned());
            match parse_host_line(text, checksum) {
                Ok(HostLine::Send(frame)) => {
                    let _ = writer.write_all(finish_line("OK".into(), checksum).as_bytes());
                    let dest = (frame.arbitration_id & 0x7f) as u8;
                    if let Some(s) = servos.iter_mut().find(|s| s.id == dest) {
                        let mut fx = FrameEffects::default();
                        if let Some(req) = s.receive(&frame, &mut fx) {
                            if fx.commanded_mode == Some(Mode::Position) {
                                s.telemetry.mode = Mode::Position;
                                s.telemetry.position = s.command.position;
                            }
                            let reply = s.reply(&req);
                            let mut out = format_rcv(&reply, checksum);
                            n += 1;
                            if corrupt_every.is_some_and(|k| n.is_multiple_of(k)) {
                                // a line damaged on the way: the checksum must catch it
                                out = out.replacen("rcv", "rcw", 1).replace("21000A", "21000B");
                            }
                            let _ = writer.write_all(out.as_bytes());
                        }
                    }
                }
                Ok(HostLine::Other) => {
                    let _ = writer.write_all(finish_line("OK".into(), checksum).as_bytes());
                }
                Err(e) => {
                    let _ = writer.write_all(finish_line(format!("ERR {e}"), checksum).as_bytes());
                }
            }
        }
    });
    Peer { path, _slave: slave, stop, seen }
}

fn servos() -> Vec<ServoSpec> {
    [(11, 1), (12, -1), (13, 1)].iter().map(|&(id, d)| ServoSpec { address: ServoAddress { bus: 1, id }, units: JointUnits::new(d) }).collect()
}

fn run(checksum: bool) {
    let p = peer(&[11, 12, 13], checksum, None);
    let t = FdcanusbTransport::open(&[(1, &p.path)], checksum).unwrap();
    let limits = CommandLimits { max_torque_nm: 32.3, max_velocity_rad_s: 60.0, max_watchdog_timeout_s: 0.1 };
    let mut bus = ServoBus::new(t, servos(), limits, QueryResolutions::default()).unwrap();
    for k in 0..20 {
        let cmds: Vec<ServoCommand> = (0..3).map(|i| ServoCommand::Position(PositionTarget { position_rad: Some(0.1 * (k + i) as f64), ..Default::default() })).collect();
        let now = bus.transport.now();
        let r = bus.cycle(&cmds, now + 200_000_000).unwrap();
        assert_eq!((r.replies, r.missing, r.malformed), (3, 0, 0), "cycle {k}");
        for (i, h) in bus.health().iter().enumerate() {
            assert!((h.last.unwrap().0.position_rad - 0.1 * (k + i) as f64).abs() < 1e-6);
        }
    }
    let seen = p.seen.lock().unwrap();
    assert!(seen[0].starts_with("can send 800b 01000A0D20"), "{}", seen[0]);
    if checksum {
        assert!(seen.iter().all(|l| l.len() > 4 && &l[l.len() - 4..l.len() - 2] == " *"), "{seen:?}");
    }
    assert_eq!(bus.transport.stats(1).unwrap().oks, 60);
    p.stop.store(true, Ordering::Relaxed);
}

#[test]
fn cycles_over_a_pty_plain() {
    run(false);
}

#[test]
fn cycles_over_a_pty_with_crc_checked_lines() {
    run(true);
}

#[test]
fn damaged_lines_are_dropped_and_counted() {
    let p = peer(&[11, 12, 13], true, Some(3));
    let t = FdcanusbTransport::open(&[(1, &p.path)], true).unwrap();
    let limits = CommandLimits { max_torque_nm: 32.3, max_velocity_rad_s: 60.0, max_watchdog_timeout_s: 0.1 };
    let mut bus = ServoBus::new(t, servos(), limits, QueryResolutions::default()).unwrap();
    let mut missing = 0;
    for _ in 0..10 {
        let now = bus.transport.now();
        let r = bus.cycle(&[ServoCommand::Query; 3], now + 100_000_000).unwrap();
        missing += r.missing;
    }
    assert_eq!(missing, 10, "every third reply damaged");
    assert_eq!(bus.transport.stats(1).unwrap().bad_checksum, 10);
    p.stop.store(true, Ordering::Relaxed);
}

#[test]
fn a_missing_device_is_a_clear_error() {
    let e = FdcanusbTransport::open(&[(1, "/dev/does-not-exist")], false).err().unwrap();
    assert!(e.to_string().contains("/dev/does-not-exist"), "{e}");
}
