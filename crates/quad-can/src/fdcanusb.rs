//! mjbots fdcanusb: CAN-FD through a USB CDC serial port speaking a text
//! protocol — `can send <id> <hex> <flags>` answered by `OK`, received frames
//! as `rcv <id> <hex> <flags>` — optionally with the CRC-8 checked lines (` *XX`)
//! mjbots' clients use on non-USB links. Encoding and parsing of lines is
//! `moteus-protocol`'s; this is the I/O around it. One device is one bus.

use std::fs::{File, OpenOptions};
use std::io::{Read, Write};
use std::os::fd::AsRawFd;
use std::os::unix::fs::OpenOptionsExt;
use std::time::Instant;

use moteus_protocol::CanFdFrame;
use moteus_protocol::fdcanusb::{EncodeOptions, Line, MAX_LINE_LENGTH, encode_can_send, parse_line, strip_checksum};

use crate::transport::{Nanos, Transport, TransportError, bus_of, wait_readable};

/// Counters of what came back that was not a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct LineStats {
    pub oks: u64,
    pub bad_checksum: u64,
    pub unparsed: u64,
}

struct Port {
    bus: u8,
    path: String,
    file: File,
    checksum: bool,
    rx: Vec<u8>,
    stats: LineStats,
    /// The device went away (EIO): its bus's sends and reads fail from now on.
    gone: bool,
}

/// One or more fdcanusb devices.
pub struct FdcanusbTransport {
    ports: Vec<Port>,
    bus_ids: Vec<u8>,
    epoch: Instant,
    line: [u8; MAX_LINE_LENGTH + 8],
}

impl Drop for Port {
    fn drop(&mut self) {
        // (the kernel drops the flock with the descriptor; the tty's exclusivity outlives it on some drivers)
        crate::lock::tty_exclusive(&self.file, false);
    }
}

/// Puts a terminal into raw mode (no echo, no line editing, 8 bits).
fn make_raw(file: &File, path: &str) -> Result<(), TransportError> {
    let fd = file.as_raw_fd();
    // SAFETY: termios is plain data; fd is open for the call's duration.
    unsafe {
        let mut t: libc::termios = std::mem::zeroed();
        if libc::tcgetattr(fd, &mut t) != 0 {
            let e = std::io::Error::last_os_error();
            // not a terminal (a FIFO in a test): nothing to set
            if e.raw_os_error() == Some(libc::ENOTTY) {
                return Ok(());
            }
            return Err(TransportError::Io { context: format!("{path}: tcgetattr"), source: e });
        }
        libc::cfmakeraw(&mut t);
        if libc::tcsetattr(fd, libc::TCSANOW, &t) != 0 {
            return Err(TransportError::Io { context: format!("{path}: tcsetattr"), source: std::io::Error::last_os_error() });
        }
    }
    Ok(())
}

/// Longest a send waits for room in a device's queue, ns: a slice of a 1 kHz
/// period, so a stalled device costs its own bus, not the cycle.
const SEND_BUDGET_NS: u64 = 200_000;

impl FdcanusbTransport {
    /// Opens `(bus, device path)` pairs; `checksum` selects CRC-checked lines.
    pub fn open(devices: &[(u8, &str)], checksum: bool) -> Result<Self, TransportError> {
        let mut ports = Vec::new();
        for &(bus, path) in devices {
            let file = OpenOptions::new().read(true).write(true).custom_flags(libc::O_NOCTTY | libc::O_NONBLOCK).open(path).map_err(|e| {
                // (another program's TIOCEXCL: the kernel refuses the open itself)
                let context = if e.raw_os_error() == Some(libc::EBUSY) {
                    format!("fdcanusb {path} is in use by another program (a running quadd, `servos jog` or `servos provision`): one program at a time commands a bus")
                } else {
                    format!("opening fdcanusb {path}")
                };
                TransportError::Io { context, source: e }
            })?;
            // one program at a time on a bus (lock.rs)
            crate::lock::flock_exclusive(&file, &format!("fdcanusb {path}"))?;
            crate::lock::tty_exclusive(&file, true);
            make_raw(&file, path)?;
            ports.push(Port { bus, path: path.into(), file, checksum, rx: Vec::with_capacity(4096), stats: LineStats::default(), gone: false });
        }
        let bus_ids = ports.iter().map(|p| p.bus).collect();
        Ok(FdcanusbTransport { ports, bus_ids, epoch: Instant::now(), line: [0; MAX_LINE_LENGTH + 8] })
    }

    pub fn stats(&self, bus: u8) -> Option<LineStats> {
        self.ports.iter().find(|p| p.bus == bus).map(|p| p.stats)
    }

    /// Takes one complete line out of a port's buffer and interprets it.
    fn next_frame(port: &mut Port) -> Result<Option<CanFdFrame>, TransportError> {
        while let Some(end) = port.rx.iter().position(|&b| b == b'\n' || b == b'\r') {
            let mut raw = [0u8; 4 * MAX_LINE_LENGTH];
            let n = end.min(raw.len());
            raw[..n].copy_from_slice(&port.rx[..n]);
            port.rx.drain(..=end);
            match interpret_device_line(&raw[..n], port.checksum) {
                DeviceLine::Empty => {}
                DeviceLine::Ok => port.stats.oks += 1,
                DeviceLine::BadChecksum => port.stats.bad_checksum += 1,
                DeviceLine::Unparsed => port.stats.unparsed += 1,
                DeviceLine::Frame(mut f) => {
                    f.channel = Some(port.bus as usize);
                    return Ok(Some(f));
                }
                // an `ERR` line is that bus's error: the cycle goes on with the others
                DeviceLine::Error(text) => {
                    return Err(TransportError::BusError {
                        bus: port.bus,
                        detail: format!("{}: {}", port.path, String::from_utf8_lossy(&text[..text.iter().position(|&b| b == 0).unwrap_or(text.len())])),
                    });
                }
            }
        }
        if port.rx.len() > 4 * MAX_LINE_LENGTH {
            // garbage without line ends: drop it rather than grow without bound
            port.stats.unparsed += 1;
            port.rx.clear();
        }
        Ok(None)
    }
}

/// What one line from an fdcanusb means to the host.
#[derive(Debug, Clone, PartialEq)]
pub enum DeviceLine {
    Empty,
    Ok,
    Frame(CanFdFrame),
    /// `ERR …` (its first 64 bytes, NUL-padded)
    Error([u8; 64]),
    BadChecksum,
    Unparsed,
}

/// Interprets one line (without its line end) from an fdcanusb; `checksum`
/// requires a valid ` *XX` CRC. Pure: what the transport and the fuzzer use.
pub fn interpret_device_line(raw: &[u8], checksum: bool) -> DeviceLine {
    if raw.iter().all(|b| b.is_ascii_whitespace()) {
        return DeviceLine::Empty;
    }
    let (content, had, ok) = strip_checksum(raw);
    if (checksum && !had) || (had && !ok) {
        return DeviceLine::BadChecksum;
    }
    match parse_line(content) {
        Line::Ok => DeviceLine::Ok,
        Line::Rcv(mut f) => {
            f.arbitration_id &= 0x1fff_ffff;
            DeviceLine::Frame(f)
        }
        Line::Err(e) => {
            let mut t = [0u8; 64];
            let n = e.len().min(64);
            t[..n].copy_from_slice(&e[..n]);
            DeviceLine::Error(t)
        }
        Line::Other(_) => DeviceLine::Unparsed,
    }
}

impl Transport for FdcanusbTransport {
    fn buses(&self) -> &[u8] {
        &self.bus_ids
    }

    fn now(&self) -> Nanos {
        self.epoch.elapsed().as_nanos() as Nanos
    }

    fn send(&mut self, frame: &CanFdFrame) -> Result<(), TransportError> {
        let bus = bus_of(frame)?;
        let port = self.ports.iter_mut().find(|p| p.bus == bus).ok_or(TransportError::NoSuchBus { bus })?;
        if port.gone {
            return Err(TransportError::BusIo { bus, op: "fdcanusb write (the device went away)", errno: libc::EIO });
        }
        let n = encode_can_send(frame, &EncodeOptions { disable_brs: false, checksum: port.checksum }, &mut self.line)
            .map_err(|_| TransportError::Device { device: port.path.clone(), detail: "line too long".into() })?;
        let mut off = 0;
        let start = Instant::now();
        while off < n {
            match port.file.write(&self.line[off..n]) {
                Ok(k) => off += k,
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                    // a full device queue: wait for room (poll, not a spin), but never
                    // longer than a slice of a control period; then it is that bus's error
                    let spent = start.elapsed().as_nanos() as u64;
                    if spent >= SEND_BUDGET_NS {
                        return Err(TransportError::TxFull { bus });
                    }
                    let mut pfd = libc::pollfd { fd: port.file.as_raw_fd(), events: libc::POLLOUT, revents: 0 };
                    let ts = libc::timespec { tv_sec: 0, tv_nsec: (SEND_BUDGET_NS - spent) as libc::c_long };
                    // SAFETY: one valid pollfd; `ts` outlives the call.
                    unsafe { libc::ppoll(&mut pfd, 1, &ts, std::ptr::null()) };
                }
                Err(e) => {
                    port.gone |= e.raw_os_error() == Some(libc::EIO);
                    return Err(TransportError::BusIo { bus, op: "fdcanusb write", errno: e.raw_os_error().unwrap_or(libc::EIO) });
                }
            }
        }
        Ok(())
    }

    fn receive(&mut self, deadline: Nanos) -> Result<Option<CanFdFrame>, TransportError> {
        let mut buf = [0u8; 1024];
        loop {
            for p in self.ports.iter_mut() {
                if let Some(f) = Self::next_frame(p)? {
                    return Ok(Some(f));
                }
            }
            // read whatever is there
            let mut any = false;
            for p in self.ports.iter_mut().filter(|p| !p.gone) {
                loop {
                    match p.file.read(&mut buf) {
                        Ok(0) => break,
                        Ok(k) => {
                            p.rx.extend_from_slice(&buf[..k]);
                            any = true;
                        }
                        Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => break,
                        // a device that went away, or fails to read, is its bus's failure, not the cycle's
                        Err(e) => {
                            p.gone |= e.raw_os_error() == Some(libc::EIO);
                            return Err(TransportError::BusIo { bus: p.bus, op: "fdcanusb read", errno: e.raw_os_error().unwrap_or(libc::EIO) });
                        }
                    }
                }
            }
            if any {
                continue;
            }
            let now = self.now();
            if now >= deadline {
                return Ok(None);
            }
            wait_readable(self.ports.iter().filter(|p| !p.gone).map(|p| p.file.as_raw_fd()), deadline - now, "fdcanusb")?;
        }
    }
}

/// The device side of the text protocol, for emulating an fdcanusb (the
/// simulator exposes its servos this way, and tests use it as a pty peer).
pub mod device {
    use moteus_protocol::CanFdFrame;
    use moteus_protocol::fdcanusb::{compute_crc8, strip_checksum};

    /// Why a host line was not understood.
    #[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
    pub enum LineError {
        #[error("checksum mismatch")]
        Checksum,
        #[error("unknown command")]
        Unknown,
        #[error("malformed `can send`: {0}")]
        Malformed(&'static str),
    }

    /// A command from the host.
    #[derive(Debug, Clone, PartialEq)]
    pub enum HostLine {
        /// `can send <id> <hex> [flags]`
        Send(CanFdFrame),
        /// anything else the device acknowledges (`can on`, `conf ...`, empty)
        Other,
    }

    fn hex_digit(c: u8) -> Option<u8> {
        (c as char).to_digit(16).map(|d| d as u8)
    }

    /// Parses one line from the host (without its line end). `checksum` says
    /// whether the link requires CRC-checked lines; a line with a checksum is
    /// checked either way.
    pub fn parse_host_line(line: &[u8], checksum: bool) -> Result<HostLine, LineError> {
        let (content, had, ok) = strip_checksum(line);
        if (had && !ok) || (checksum && !had) {
            return Err(LineError::Checksum);
        }
        let text = content.trim_ascii();
        let mut fields = text.split(|&b| b == b' ').filter(|f| !f.is_empty());
        match (fields.next(), fields.next()) {
            (Some(b"can"), Some(b"send")) => {}
            (None, _) => return Ok(HostLine::Other),
            (Some(b"can"), Some(_)) | (Some(b"conf"), _) => return Ok(HostLine::Other),
            _ => return Err(LineError::Unknown),
        }
        let id = fields.next().ok_or(LineError::Malformed("no id"))?;
        if id.is_empty() || id.len() > 8 {
            return Err(LineError::Malformed("id"));
        }
        let mut arb = 0u32;
        for &c in id {
            arb = arb << 4 | hex_digit(c).ok_or(LineError::Malformed("id is not hex"))? as u32;
        }
        let data = fields.next().unwrap_or(b"");
        if data.len() % 2 != 0 || data.len() > 128 {
            return Err(LineError::Malformed("data length"));
        }
        let mut frame = CanFdFrame::new();
        frame.arbitration_id = arb & 0x1fff_ffff;
        for (i, pair) in data.chunks_exact(2).enumerate() {
            let hi = hex_digit(pair[0]).ok_or(LineError::Malformed("data is not hex"))?;
            let lo = hex_digit(pair[1]).ok_or(LineError::Malformed("data is not hex"))?;
            frame.data[i] = hi << 4 | lo;
        }
        frame.size = (data.len() / 2) as u8;
        let mut brs = false;
        let mut fd = false;
        for f in fields {
            for &c in f {
                match c {
                    b'B' => brs = true,
                    b'F' => fd = true,
                    b'b' | b'f' | b'E' | b'e' => {}
                    _ => return Err(LineError::Malformed("flags")),
                }
            }
        }
        frame.set_brs(brs);
        frame.set_fdcan(fd);
        Ok(HostLine::Send(frame))
    }

    /// Appends ` *XX` (CRC-8 of everything before the `*`) when `checksum`, and a newline.
    pub fn finish_line(mut line: String, checksum: bool) -> String {
        if checksum {
            line.push(' ');
            let crc = compute_crc8(line.as_bytes());
            line.push_str(&format!("*{crc:02X}"));
        }
        line.push_str("\r\n");
        line
    }

    /// The `rcv` line for a frame from a device, as the fdcanusb prints it.
    pub fn format_rcv(frame: &CanFdFrame, checksum: bool) -> String {
        let mut s = format!("rcv {:x} ", frame.arbitration_id);
        let n = crate::wire::dlc_bytes(frame.size as usize);
        for i in 0..n {
            let b = if i < frame.size as usize { frame.data[i] } else { 0x50 };
            s.push_str(&format!("{b:02X}"));
        }
        s.push_str(" E B F");
        finish_line(s, checksum)
    }
}
