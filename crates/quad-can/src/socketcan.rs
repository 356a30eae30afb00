//! SocketCAN CAN-FD transport (through the `socketcan` crate): one socket per
//! interface, each interface one bus (like the pi3hat's four). Extended ids,
//! bit-rate switch, payloads padded to the DLC size with moteus' NOP (0x50).
//! Error frames are enabled, so bus errors and bus-off reach the caller typed.

use std::os::fd::AsRawFd;
use std::time::Instant;

use moteus_protocol::CanFdFrame;
use socketcan::id::FdFlags;
use socketcan::{CanAnyFrame, CanFdSocket, EmbeddedFrame, ExtendedId, Frame, Socket, SocketOptions};

use crate::transport::{Nanos, Transport, TransportError, bus_of, wait_readable};
use crate::wire::dlc_bytes;

struct Port {
    bus: u8,
    interface: String,
    socket: CanFdSocket,
    /// This process's claim on the interface (lock.rs).
    _lock: crate::lock::InterfaceLock,
}

/// CAN-FD over Linux SocketCAN.
pub struct SocketCanTransport {
    ports: Vec<Port>,
    bus_ids: Vec<u8>,
    epoch: Instant,
    /// Round-robin start for fairness between buses.
    next: usize,
}

fn open_error(interface: &str, e: std::io::Error) -> TransportError {
    match e.raw_os_error() {
        Some(libc::EAFNOSUPPORT) | Some(libc::EPROTONOSUPPORT) | Some(libc::ESOCKTNOSUPPORT) => TransportError::NoSocketCan { interface: interface.into(), detail: e.to_string() },
        Some(libc::ENODEV) | Some(libc::ENXIO) => TransportError::NoInterface { interface: interface.into() },
        _ => TransportError::Io { context: format!("opening CAN interface {interface}"), source: e },
    }
}

impl SocketCanTransport {
    /// Opens `(bus, interface)` pairs, e.g. `[(1, "can0"), (2, "can1")]`.
    pub fn open(interfaces: &[(u8, &str)]) -> Result<Self, TransportError> {
        let mut ports = Vec::new();
        for &(bus, name) in interfaces {
            let socket = CanFdSocket::open(name).map_err(|e| open_error(name, e))?;
            let lock = crate::lock::claim_interface(name)?;
            socket.set_nonblocking(true).map_err(|e| TransportError::Io { context: format!("{name}: non-blocking"), source: e })?;
            socket.set_error_filter_accept_all().map_err(|e| TransportError::Io { context: format!("{name}: error filter"), source: e })?;
            ports.push(Port { bus, interface: name.into(), socket, _lock: lock });
        }
        let bus_ids = ports.iter().map(|p| p.bus).collect();
        Ok(SocketCanTransport { ports, bus_ids, epoch: Instant::now(), next: 0 })
    }

    fn to_socketcan(frame: &CanFdFrame) -> Option<socketcan::CanFdFrame> {
        let id = ExtendedId::new(frame.arbitration_id & 0x1fff_ffff)?;
        let n = dlc_bytes(frame.size as usize);
        let mut data = [0x50u8; 64];
        data[..frame.size as usize].copy_from_slice(frame.payload());
        let flags = if frame.brs_enabled() { FdFlags::BRS } else { FdFlags::empty() };
        socketcan::CanFdFrame::with_flags(id, &data[..n], flags)
    }

    fn read_one(&mut self, i: usize) -> Result<Option<CanFdFrame>, TransportError> {
        let p = &self.ports[i];
        let got = match p.socket.read_frame() {
            Ok(f) => f,
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => return Ok(None),
            Err(e) => return Err(TransportError::BusIo { bus: p.bus, op: "SocketCAN read", errno: e.raw_os_error().unwrap_or(libc::EIO) }),
        };
        let (id, data, brs) = match &got {
            CanAnyFrame::Fd(f) => (f.raw_id(), f.data(), f.is_brs()),
            CanAnyFrame::Normal(f) => (f.raw_id(), f.data(), false),
            CanAnyFrame::Remote(_) => return Ok(None),
            CanAnyFrame::Error(e) => {
                if e.error_bits() & libc::CAN_ERR_BUSOFF != 0 {
                    return Err(TransportError::BusOff { bus: p.bus });
                }
                return Err(TransportError::BusError { bus: p.bus, detail: (*e).into_error().to_string() });
            }
        };
        let mut out = CanFdFrame::new();
        out.arbitration_id = id & libc::CAN_EFF_MASK;
        out.size = data.len().min(64) as u8;
        out.data[..out.size as usize].copy_from_slice(&data[..out.size as usize]);
        out.set_brs(brs);
        out.channel = Some(p.bus as usize);
        Ok(Some(out))
    }
}

impl Transport for SocketCanTransport {
    fn buses(&self) -> &[u8] {
        &self.bus_ids
    }

    fn now(&self) -> Nanos {
        self.epoch.elapsed().as_nanos() as Nanos
    }

    fn send(&mut self, frame: &CanFdFrame) -> Result<(), TransportError> {
        let bus = bus_of(frame)?;
        let p = self.ports.iter().find(|p| p.bus == bus).ok_or(TransportError::NoSuchBus { bus })?;
        let f = Self::to_socketcan(frame)
            .ok_or_else(|| TransportError::Device { device: p.interface.clone(), detail: format!("arbitration id {:#x} does not fit an extended id", frame.arbitration_id) })?;
        match p.socket.write_frame(&f) {
            Ok(()) => Ok(()),
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock || e.raw_os_error() == Some(libc::ENOBUFS) => Err(TransportError::TxFull { bus }),
            Err(e) => Err(TransportError::BusIo { bus, op: "SocketCAN write", errno: e.raw_os_error().unwrap_or(libc::EIO) }),
        }
    }

    fn receive(&mut self, deadline: Nanos) -> Result<Option<CanFdFrame>, TransportError> {
        let n = self.ports.len();
        loop {
            for k in 0..n {
                let i = (self.next + k) % n;
                if let Some(f) = self.read_one(i)? {
                    self.next = (i + 1) % n;
                    return Ok(Some(f));
                }
            }
            let now = self.now();
            if now >= deadline {
                return Ok(None);
            }
            wait_readable(self.ports.iter().map(|p| p.socket.as_raw_fd()), deadline - now, "CAN sockets")?;
        }
    }
}
