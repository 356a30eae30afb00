//! The simulated robot's servos as an fdcanusb on a pseudo-terminal, in real
//! time, so that real clients (mjbots' `moteus_tool`, the moteus Python
//! library) command the simulated robot. Lines are answered in the mode the
//! client uses: with ` *XX` CRC-8 checksums when its lines carry them (as
//! mjbots' clients do on any non-USB port), plain otherwise.

use std::fs::File;
use std::io::{Read, Write};
use std::os::fd::{AsRawFd, FromRawFd};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use quad_can::fdcanusb::device::{HostLine, LineError, finish_line, format_rcv, parse_host_line};

use crate::sim::Sim;

/// Why the server could not run.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("{context}: {source}")]
    Io { context: String, source: std::io::Error },
}

fn io(context: impl Into<String>) -> impl FnOnce(std::io::Error) -> ServeError {
    let context = context.into();
    move |source| ServeError::Io { context, source }
}

/// A pty whose master end is the emulated fdcanusb.
pub struct Pty {
    master: File,
    /// Kept open so the master never sees a hang-up between clients.
    _slave: File,
    pub path: PathBuf,
    link: Option<PathBuf>,
}

impl Pty {
    /// Opens a pty in raw mode; `link` makes a symlink to it (replacing an old one).
    pub fn open(link: Option<&Path>) -> Result<Self, ServeError> {
        let (mut master, mut slave) = (0, 0);
        let mut name = [0 as libc::c_char; 256];
        // SAFETY: valid out-pointers; the name buffer is large enough for a pts path.
        if unsafe { libc::openpty(&mut master, &mut slave, name.as_mut_ptr(), std::ptr::null(), std::ptr::null()) } != 0 {
            return Err(ServeError::Io { context: "openpty".into(), source: std::io::Error::last_os_error() });
        }
        // SAFETY: openpty wrote a NUL-terminated path; the fds are ours.
        let path = PathBuf::from(unsafe { std::ffi::CStr::from_ptr(name.as_ptr()) }.to_string_lossy().into_owned());
        unsafe {
            let mut t: libc::termios = std::mem::zeroed();
            libc::tcgetattr(slave, &mut t);
            libc::cfmakeraw(&mut t);
            libc::tcsetattr(slave, libc::TCSANOW, &t);
            let flags = libc::fcntl(master, libc::F_GETFL);
            libc::fcntl(master, libc::F_SETFL, flags | libc::O_NONBLOCK);
        }
        let (master, slave) = unsafe { (File::from_raw_fd(master), File::from_raw_fd(slave)) };
        if let Some(l) = link {
            let _ = std::fs::remove_file(l);
            std::os::unix::fs::symlink(&path, l).map_err(io(format!("symlink {}", l.display())))?;
        }
        Ok(Pty { master, _slave: slave, path, link: link.map(Path::to_path_buf) })
    }
}

impl Drop for Pty {
    fn drop(&mut self) {
        if let Some(l) = &self.link {
            let _ = std::fs::remove_file(l);
        }
    }
}

/// Counters of the server.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ServeStats {
    pub frames: u64,
    pub replies: u64,
    pub bad_lines: u64,
    /// Lines dropped for being longer than [`MAX_LINE`].
    pub overlong_lines: u64,
}

/// Longest host line buffered, bytes (an fdcanusb `can send` line with 64 data
/// bytes and its flags is under 200).
pub const MAX_LINE: usize = 1024;

/// Runs the simulation in real time behind the pty until `stop` is set.
pub fn serve(sim: &mut Sim, pty: &mut Pty, stop: &Arc<AtomicBool>) -> Result<ServeStats, ServeError> {
    serve_buses(sim, &mut [(None, pty)], stop, &mut |_: &mut Sim| {})
}

/// [`serve`] on several ptys, each an fdcanusb for one bus (`Some(bus)`: only
/// that bus's servos answer on it) or for all (`None`), calling `hook` with
/// the simulation every time the physics has caught up with the wall clock (to
/// read the IMU and the truth, and to inject pushes and faults), from the
/// serving thread.
pub fn serve_buses(sim: &mut Sim, ptys: &mut [(Option<u8>, &mut Pty)], stop: &Arc<AtomicBool>, hook: &mut dyn FnMut(&mut Sim)) -> Result<ServeStats, ServeError> {
    let start = Instant::now();
    let mut rx: Vec<Vec<u8>> = ptys.iter().map(|_| Vec::with_capacity(4096)).collect();
    let mut buf = [0u8; 4096];
    let mut stats = ServeStats::default();
    let mut pfds: Vec<libc::pollfd> = ptys.iter().map(|(_, p)| libc::pollfd { fd: p.master.as_raw_fd(), events: libc::POLLIN, revents: 0 }).collect();
    while !stop.load(Ordering::Relaxed) {
        let now = start.elapsed().as_nanos() as u64;
        sim.run_until(now);
        hook(sim);
        // wait for input until the next physics step
        // SAFETY: valid pollfds for the call.
        unsafe { libc::poll(pfds.as_mut_ptr(), pfds.len() as libc::nfds_t, 1) };
        for (k, (bus, pty)) in ptys.iter_mut().enumerate() {
            let rx = &mut rx[k];
            loop {
                match pty.master.read(&mut buf) {
                    Ok(0) => break,
                    Ok(n) => rx.extend_from_slice(&buf[..n]),
                    Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => break,
                    // no client on the other end right now
                    Err(e) if e.raw_os_error() == Some(libc::EIO) => break,
                    Err(e) => return Err(ServeError::Io { context: "reading the pty".into(), source: e }),
                }
            }
            let out = answer(sim, *bus, rx, &mut stats);
            if !out.is_empty() {
                let mut bytes = out.as_bytes();
                let t0 = Instant::now();
                while !bytes.is_empty() && t0.elapsed().as_millis() < 100 {
                    match pty.master.write(bytes) {
                        Ok(n) => bytes = &bytes[n..],
                        Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => std::thread::sleep(std::time::Duration::from_micros(100)),
                        Err(e) => return Err(ServeError::Io { context: "writing the pty".into(), source: e }),
                    }
                }
            }
            let _ = pty.master.flush();
        }
    }
    Ok(stats)
}

/// Answers the complete lines in `rx` as an fdcanusb for `bus` (or all buses).
fn answer(sim: &mut Sim, bus: Option<u8>, rx: &mut Vec<u8>, stats: &mut ServeStats) -> String {
    let mut out = String::new();
    // a line longer than any fdcanusb line, with no end in sight: drop it, say so
    if rx.len() > MAX_LINE && !rx.iter().any(|&b| b == b'\n' || b == b'\r') {
        rx.clear();
        stats.bad_lines += 1;
        stats.overlong_lines += 1;
        out.push_str(&finish_line(format!("ERR line longer than {MAX_LINE} bytes"), false));
    }
    while let Some(end) = rx.iter().position(|&b| b == b'\n' || b == b'\r') {
        let line: Vec<u8> = rx.drain(..=end).collect();
        let line = &line[..line.len() - 1];
        if line.iter().all(|b| b.is_ascii_whitespace()) {
            continue;
        }
        let checksum = line.len() >= 3 && line[line.len() - 3] == b'*';
        match parse_host_line(line, false) {
            Ok(HostLine::Send(frame)) => {
                stats.frames += 1;
                out.push_str(&finish_line("OK".into(), checksum));
                let dest = (frame.arbitration_id & 0x7f) as u8;
                // arrival on the physics' clock (which trails the wall clock by up to a
                // step): the command acts from the next step, and the watchdog counts
                // on the same clock as the physics that checks it
                let now = sim.now();
                // (a broadcast reaches every servo this port serves, each replying if asked)
                let broadcast = dest == quad_can::server::BROADCAST_ID;
                for (m, s) in sim.mounts.iter().zip(&sim.servos) {
                    if (m.address.id == dest || broadcast)
                        && bus.is_none_or(|b| m.address.bus == b)
                        && let Some(reply) = s.borrow_mut().on_frame(&frame, now)
                    {
                        stats.replies += 1;
                        out.push_str(&format_rcv(&reply, checksum));
                    }
                }
            }
            Ok(HostLine::Other) => out.push_str(&finish_line("OK".into(), checksum)),
            Err(LineError::Checksum) => {
                stats.bad_lines += 1;
                out.push_str(&finish_line("ERR checksum mismatch".into(), true));
            }
            Err(e) => {
                stats.bad_lines += 1;
                out.push_str(&finish_line(format!("ERR {e}"), checksum));
            }
        }
    }
    out
}
