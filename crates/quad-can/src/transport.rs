//! The one small trait every way of reaching the servos implements.

use moteus_protocol::CanFdFrame;

/// Monotonic time in nanoseconds since the transport's own epoch.
pub type Nanos = u64;

/// What can go wrong below the protocol.
#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    #[error("{interface}: this kernel has no SocketCAN ({detail}); CAN needs a kernel with CONFIG_CAN (the Pi's has it; see crates/quad-can/vm for testing here)")]
    NoSocketCan { interface: String, detail: String },
    #[error("{interface}: no such CAN interface (is it up? `ip link set {interface} up type can bitrate 1000000 dbitrate 5000000 fd on`)")]
    NoInterface { interface: String },
    #[error("bus {bus}: bus-off (the controller stopped transmitting after too many errors)")]
    BusOff { bus: u8 },
    #[error("bus {bus}: bus error: {detail}")]
    BusError { bus: u8, detail: String },
    /// A bus's device failed a read or write (an fdcanusb unplugged, a SocketCAN
    /// interface down: ENETDOWN, EIO): that bus's error, with no allocation.
    #[error("bus {bus}: {op} failed: {}", std::io::Error::from_raw_os_error(*errno))]
    BusIo { bus: u8, op: &'static str, errno: i32 },
    #[error("bus {bus}: the transmit queue is full")]
    TxFull { bus: u8 },
    #[error("no bus {bus} on this transport")]
    NoSuchBus { bus: u8 },
    #[error("{device}: {detail}")]
    Device { device: String, detail: String },
    #[error("{context}: {source}")]
    Io { context: String, source: std::io::Error },
}

/// A CAN-FD link to one or more buses. Frames carry their bus in `channel`
/// (1-based, as the pi3hat numbers them).
pub trait Transport {
    /// The buses this transport reaches.
    fn buses(&self) -> &[u8];
    /// Monotonic time now.
    fn now(&self) -> Nanos;
    /// Queues a frame for transmission on bus `frame.channel`; never blocks.
    fn send(&mut self, frame: &CanFdFrame) -> Result<(), TransportError>;
    /// The next frame received on any bus, waiting no later than `deadline`;
    /// `None` when the deadline passes first.
    fn receive(&mut self, deadline: Nanos) -> Result<Option<CanFdFrame>, TransportError>;
}

/// A transport chosen at run time (the tools' `--socketcan`, `--fdcanusb`, `--pi3hat`).
impl<T: Transport + ?Sized> Transport for Box<T> {
    fn buses(&self) -> &[u8] {
        (**self).buses()
    }
    fn now(&self) -> Nanos {
        (**self).now()
    }
    fn send(&mut self, frame: &CanFdFrame) -> Result<(), TransportError> {
        (**self).send(frame)
    }
    fn receive(&mut self, deadline: Nanos) -> Result<Option<CanFdFrame>, TransportError> {
        (**self).receive(deadline)
    }
}

/// The bus a frame is for (its `channel`), or an error naming the frame.
pub fn bus_of(frame: &CanFdFrame) -> Result<u8, TransportError> {
    frame.channel.map(|c| c as u8).ok_or(TransportError::NoSuchBus { bus: 0 })
}

/// Waits until one of `fds` is readable or `wait_ns` has passed; no allocation
/// (the cycle calls this for every reply). `what` names the devices in errors.
pub(crate) fn wait_readable(fds: impl Iterator<Item = std::os::fd::RawFd>, wait_ns: Nanos, what: &str) -> Result<(), TransportError> {
    const MAX: usize = 16;
    let mut set = [libc::pollfd { fd: -1, events: 0, revents: 0 }; MAX];
    let mut n = 0;
    for fd in fds.take(MAX) {
        set[n] = libc::pollfd { fd, events: libc::POLLIN, revents: 0 };
        n += 1;
    }
    let ts = libc::timespec { tv_sec: (wait_ns / 1_000_000_000) as libc::time_t, tv_nsec: (wait_ns % 1_000_000_000) as libc::c_long };
    // SAFETY: `set[..n]` are valid pollfds and `ts` outlives the call.
    let r = unsafe { libc::ppoll(set.as_mut_ptr(), n as libc::nfds_t, &ts, std::ptr::null()) };
    if r < 0 {
        let e = std::io::Error::last_os_error();
        if e.kind() != std::io::ErrorKind::Interrupted {
            return Err(TransportError::Io { context: format!("poll on {what}"), source: e });
        }
    }
    Ok(())
}
