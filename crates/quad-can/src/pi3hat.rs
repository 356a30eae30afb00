//! mjbots pi3hat: QUAD V2's own interface. Four CAN-FD buses (JC1–JC4) and a
//! fifth (JC5), and an attitude IMU, behind three STM32G4 processors that the
//! Raspberry Pi reaches over SPI as register files: CAN processor A (JC1, JC2)
//! on SPI1 CS0, B (JC3, JC4) on SPI1 CS1, the auxiliary one (JC5, IMU, RF) on
//! SPI0 CS0.
//!
//! Every fact here is from mjbots' public pi3hat library and firmware
//! (`mjbots/pi3hat` v1.0.0: `lib/cpp/mjbots/pi3hat/pi3hat.cc`, `fw/can_bridge.h`,
//! `fw/imu.h`, `docs/reference.md`); **none of it has been tried on hardware
//! here**. A transaction is: chip select low, the register's address byte, a
//! pause of about 3 µs (the slave sets up its DMA), then the register's bytes
//! (read: clocked out with zeros sent; write: what is sent), chip select high.
//! There is no length, checksum or dummy byte; the slave counts bytes at the
//! chip select's rise. Integers are little-endian, CAN identifiers big-endian.
//!
//! This module is the protocol as plain data (register layouts, encode and
//! decode, no I/O), the [`Spi`] trait the transport talks through, the
//! [`Pi3hatTransport`] on top of it, the kernel's spidev ([`Spidev`]) and an
//! emulated board ([`EmulatedPi3hat`]) written from the same facts, which puts
//! any other [`Transport`] (the simulated network) behind the same registers.

use std::collections::VecDeque;

use moteus_protocol::{CanFdFrame, Toggle};

use crate::transport::{Nanos, Transport, TransportError, bus_of};

/// The SPI clock mjbots' library uses and documents as the maximum, Hz.
pub const SPI_SPEED_HZ: u32 = 10_000_000;

/// The pause after the address byte (and around chip select), ns.
pub const ADDRESS_SETUP_NS: Nanos = 3_000;

/// With nothing received, the transport polls the board again after this, ns
/// (the library pauses 10–20 µs so the processors keep cycles for their work).
pub const POLL_PAUSE_NS: Nanos = 10_000;

/// Register addresses (`docs/reference.md`, `fw/can_bridge.h`, `fw/imu.h`).
pub mod reg {
    /// CAN bridge protocol version (every processor): 4 in v1.0.0; the library accepts 2–4.
    pub const CAN_VERSION: u8 = 0;
    /// Processor type: 1.
    pub const CAN_TYPE: u8 = 1;
    /// The sizes (payload + 5) of the first six queued received frames, 0 for none; byte 6 is the complement of their sum.
    pub const RX_STATUS: u8 = 2;
    /// Reading pops one received frame: byte 0 bit 7 the port, bits 6–0 payload + 1 (0: none); bytes 1–4 the id; the payload.
    pub const RX_FRAME: u8 = 3;
    /// Transmit with a 4-byte id: byte 0 bit 7 the port, bits 6–0 the length; bytes 1–4 the id; the payload.
    pub const TX_FRAME: u8 = 4;
    /// Transmit with a 2-byte id (ids up to 0xffff; what the library uses for moteus).
    pub const TX_FRAME_SHORT_ID: u8 = 5;
    /// Error counters, 6 bytes per port.
    pub const CAN_ERRORS: u8 = 6;
    /// Port 0's / port 1's CAN configuration, read.
    pub const CAN_CONFIG_READ: [u8; 2] = [7, 8];
    /// Port 0's / port 1's CAN configuration, write (applied only when exactly [`super::CAN_CONFIG_LEN`] bytes).
    pub const CAN_CONFIG_WRITE: [u8; 2] = [9, 10];
    /// Attitude protocol version (auxiliary processor): 0x20.
    pub const ATTITUDE_VERSION: u8 = 32;
    /// The attitude filter's newest sample (read once: then empty until the next).
    pub const ATTITUDE: u8 = 34;
    /// IMU mounting and rate, read / write (the write resets the filter).
    pub const IMU_CONFIG_READ: u8 = 35;
    pub const IMU_CONFIG_WRITE: u8 = 36;
    /// RF protocol version (auxiliary processor): 0x10.
    pub const RF_VERSION: u8 = 48;
    /// Firmware git hash, dirty flag and serial number.
    pub const DEVICE_INFO: u8 = 97;
}

/// What each version register must read for this transport to drive the board.
/// (Version 3 takes a 21-byte CAN configuration, version 2 has no status check
/// byte and no configuration registers: this transport speaks 4, v1.0.0's.)
pub const CAN_VERSIONS: std::ops::RangeInclusive<u8> = 4..=4;
pub const ATTITUDE_VERSION: u8 = 0x20;

/// One of the three SPI slaves.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Processor {
    /// JC1 (port 0) and JC2 (port 1): SPI1, CS0 (BCM18).
    CanA,
    /// JC3 and JC4: SPI1, CS1 (BCM17).
    CanB,
    /// JC5 (port 0), the IMU and the RF link: SPI0, CS0 (BCM8).
    Aux,
}

impl Processor {
    pub const ALL: [Processor; 3] = [Processor::CanA, Processor::CanB, Processor::Aux];

    /// The kernel's spidev node for it: `/dev/spidevB.C` (this mapping is inferred
    /// from the board's chip selects; mjbots' library drives SPI through /dev/mem).
    pub fn spidev_path(self) -> &'static str {
        match self {
            Processor::CanA => "/dev/spidev1.0",
            Processor::CanB => "/dev/spidev1.1",
            Processor::Aux => "/dev/spidev0.0",
        }
    }

    fn index(self) -> usize {
        self as usize
    }
}

/// Where bus `bus` (1–5, JC1–JC5) is: its processor and port.
pub fn bus_port(bus: u8) -> Option<(Processor, u8)> {
    match bus {
        1 => Some((Processor::CanA, 0)),
        2 => Some((Processor::CanA, 1)),
        3 => Some((Processor::CanB, 0)),
        4 => Some((Processor::CanB, 1)),
        5 => Some((Processor::Aux, 0)),
        _ => None,
    }
}

/// The bus a processor's port is.
pub fn port_bus(p: Processor, port: u8) -> Option<u8> {
    match (p, port) {
        (Processor::CanA, 0) => Some(1),
        (Processor::CanA, 1) => Some(2),
        (Processor::CanB, 0) => Some(3),
        (Processor::CanB, 1) => Some(4),
        (Processor::Aux, 0) => Some(5),
        _ => None,
    }
}

/// The most bytes a frame takes in a transmit or receive register.
pub const MAX_FRAME_BYTES: usize = 5 + 64;
/// The receive status register's length.
pub const RX_STATUS_LEN: usize = 7;
/// The board queues at most this many frames each way per processor (more are dropped, silently).
pub const QUEUE_FRAMES: usize = 32;

/// Encodes `frame` for port `port`'s transmit register: the register and the
/// bytes to write (the library's layout: the length rounded up to a CAN-FD
/// size, the padding 0x50). Ids up to 0xffff use the 2-byte form.
pub fn encode_tx(frame: &CanFdFrame, port: u8, out: &mut [u8; MAX_FRAME_BYTES]) -> (u8, usize) {
    let n = (frame.size as usize).min(64);
    let size = CanFdFrame::round_up_dlc(n);
    out[0] = if port == 1 { 0x80 } else { 0 } | (size as u8 & 0x7f);
    let id = frame.arbitration_id;
    let (register, head) = if id <= 0xffff {
        out[1..3].copy_from_slice(&(id as u16).to_be_bytes());
        (reg::TX_FRAME_SHORT_ID, 3)
    } else {
        out[1..5].copy_from_slice(&id.to_be_bytes());
        (reg::TX_FRAME, 5)
    };
    out[head..head + n].copy_from_slice(&frame.data[..n]);
    out[head + n..head + size].fill(0x50);
    (register, head + size)
}

/// A frame as the transmit registers carry it: port, id, payload (the emulated board's side of [`encode_tx`]).
pub fn decode_tx(register: u8, data: &[u8]) -> Option<(u8, u32, &[u8])> {
    let head = match register {
        reg::TX_FRAME_SHORT_ID => 3,
        reg::TX_FRAME => 5,
        _ => return None,
    };
    let (&b0, _) = data.split_first()?;
    let len = (b0 & 0x7f) as usize;
    if data.len() != head + len || len > 64 {
        return None;
    }
    let id = if head == 3 { u16::from_be_bytes([data[1], data[2]]) as u32 } else { u32::from_be_bytes([data[1], data[2], data[3], data[4]]) };
    Some((b0 >> 7, id, &data[head..]))
}

/// Decodes a receive register's bytes (`size` of them, from the status
/// register): (port, id, payload), or None for an empty register.
pub fn decode_rx(buf: &[u8]) -> Option<(u8, u32, &[u8])> {
    let b0 = *buf.first()?;
    if b0 == 0 || buf.len() < 5 {
        return None;
    }
    let n = ((b0 & 0x7f) as usize).checked_sub(1)?;
    if n > 64 || 5 + n > buf.len() {
        return None;
    }
    Some((b0 >> 7, u32::from_be_bytes([buf[1], buf[2], buf[3], buf[4]]), &buf[5..5 + n]))
}

/// The receive register's bytes for a frame on `port` (the emulated board's side of [`decode_rx`]).
pub fn encode_rx(port: u8, id: u32, payload: &[u8], out: &mut [u8; MAX_FRAME_BYTES]) -> usize {
    let n = payload.len().min(64);
    out[0] = if port == 1 { 0x80 } else { 0 } | (n as u8 + 1);
    out[1..5].copy_from_slice(&id.to_be_bytes());
    out[5..5 + n].copy_from_slice(&payload[..n]);
    5 + n
}

/// A port's CAN configuration (`fw/can_bridge.h`), [`CAN_CONFIG_LEN`] bytes packed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CanConfig {
    pub slow_bitrate: i32,
    pub fast_bitrate: i32,
    pub fdcan_frame: bool,
    pub bitrate_switch: bool,
    pub automatic_retransmission: bool,
    pub restricted_mode: bool,
    pub bus_monitor: bool,
    /// Nominal {prescaler, sjw, time_seg1, time_seg2}; -1: from the bitrate.
    pub std_timing: [i8; 4],
    /// Data phase, the same.
    pub fd_timing: [i8; 4],
    /// Frames not acknowledged within this are cancelled (0: never), ms (version 4).
    pub cancel_all_ms: u32,
}

pub const CAN_CONFIG_LEN: usize = 25;

impl CanConfig {
    /// What the library writes by default, and what QUAD V2's moteus buses run:
    /// 1 Mbit/s nominal, 5 Mbit/s data, FD with bit-rate switch, retransmission on,
    /// frames nobody acknowledges cancelled after 50 ms (an unpowered servo does not stall its bus).
    pub const FD_1M_5M: CanConfig = CanConfig {
        slow_bitrate: 1_000_000,
        fast_bitrate: 5_000_000,
        fdcan_frame: true,
        bitrate_switch: true,
        automatic_retransmission: true,
        restricted_mode: false,
        bus_monitor: false,
        std_timing: [-1; 4],
        fd_timing: [-1; 4],
        cancel_all_ms: 50,
    };

    /// The firmware's power-up default for JC5: 125 kbit/s classic CAN.
    pub const CLASSIC_125K: CanConfig = CanConfig { slow_bitrate: 125_000, fast_bitrate: 125_000, fdcan_frame: false, bitrate_switch: false, ..CanConfig::FD_1M_5M };

    pub fn encode(&self) -> [u8; CAN_CONFIG_LEN] {
        let mut b = [0u8; CAN_CONFIG_LEN];
        b[0..4].copy_from_slice(&self.slow_bitrate.to_le_bytes());
        b[4..8].copy_from_slice(&self.fast_bitrate.to_le_bytes());
        for (i, f) in [self.fdcan_frame, self.bitrate_switch, self.automatic_retransmission, self.restricted_mode, self.bus_monitor].into_iter().enumerate() {
            b[8 + i] = f as u8;
        }
        for i in 0..4 {
            b[13 + i] = self.std_timing[i] as u8;
            b[17 + i] = self.fd_timing[i] as u8;
        }
        b[21..25].copy_from_slice(&self.cancel_all_ms.to_le_bytes());
        b
    }

    pub fn decode(b: &[u8; CAN_CONFIG_LEN]) -> CanConfig {
        let i32_at = |o: usize| i32::from_le_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]]);
        CanConfig {
            slow_bitrate: i32_at(0),
            fast_bitrate: i32_at(4),
            fdcan_frame: b[8] != 0,
            bitrate_switch: b[9] != 0,
            automatic_retransmission: b[10] != 0,
            restricted_mode: b[11] != 0,
            bus_monitor: b[12] != 0,
            std_timing: std::array::from_fn(|i| b[13 + i] as i8),
            fd_timing: std::array::from_fn(|i| b[17 + i] as i8),
            cancel_all_ms: u32::from_le_bytes([b[21], b[22], b[23], b[24]]),
        }
    }
}

/// The IMU's mounting (degrees) and its filter's rate (`fw/imu.h`), 16 bytes packed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuConfig {
    pub roll_deg: f32,
    pub pitch_deg: f32,
    pub yaw_deg: f32,
    /// 100, 200, 400 or 1000.
    pub rate_hz: u32,
}

pub const IMU_CONFIG_LEN: usize = 16;

impl ImuConfig {
    /// What the library writes by default: no mounting rotation, 400 Hz.
    pub const DEFAULT: ImuConfig = ImuConfig { roll_deg: 0.0, pitch_deg: 0.0, yaw_deg: 0.0, rate_hz: 400 };
    /// The firmware's power-up value.
    pub const FIRMWARE_DEFAULT: ImuConfig = ImuConfig { roll_deg: 0.0, pitch_deg: 90.0, yaw_deg: -90.0, rate_hz: 400 };

    pub fn encode(&self) -> [u8; IMU_CONFIG_LEN] {
        let mut b = [0u8; IMU_CONFIG_LEN];
        b[0..4].copy_from_slice(&self.roll_deg.to_le_bytes());
        b[4..8].copy_from_slice(&self.pitch_deg.to_le_bytes());
        b[8..12].copy_from_slice(&self.yaw_deg.to_le_bytes());
        b[12..16].copy_from_slice(&self.rate_hz.to_le_bytes());
        b
    }

    pub fn decode(b: &[u8; IMU_CONFIG_LEN]) -> ImuConfig {
        let f = |o: usize| f32::from_le_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]]);
        ImuConfig { roll_deg: f(0), pitch_deg: f(4), yaw_deg: f(8), rate_hz: u32::from_le_bytes([b[12], b[13], b[14], b[15]]) }
    }
}

/// One sample of the board's attitude filter, in the board's axes: +x forward,
/// +y right, +z down (`docs/reference.md`).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Attitude {
    /// world ← board, (w, x, y, z).
    pub quaternion: [f32; 4],
    pub rate_dps: [f32; 3],
    /// The filter's acceleration, board axes: the accelerometer's reading less
    /// gravity (`fw/imu.cc` fills it from `AttitudeReference::acceleration_mps2`),
    /// so about zero at rest.
    pub accel_mps2: [f32; 3],
}

/// The gravity the board's filter takes out of its acceleration, m/s² (`fw/attitude_reference.h`).
pub const FILTER_GRAVITY_MPS2: f64 = 9.81;

/// The attitude register's bytes the transport reads: present, filter
/// time, the quaternion, the rates and the accelerations (the library reads
/// this much unless it asks for the bias and uncertainties after them).
pub const ATTITUDE_LEN: usize = 42;

/// An attitude sample in the z-up axes of the rest of the stack: +x forward,
/// +y left, +z up (a half turn about x from the board's), in SI units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AttitudeZUp {
    /// world ← body, (w, x, y, z).
    pub quaternion: [f64; 4],
    pub rate_rad_s: [f64; 3],
    /// Specific force, body axes, m/s²: the filter's acceleration with its gravity
    /// put back through the attitude (+g along +z at rest, level). Not verified
    /// on hardware: the daemon checks it against a robot lying still before anything moves.
    pub accel_mps2: [f64; 3],
}

impl Attitude {
    /// The sample in z-up axes: every vector's y and z negated, and the
    /// quaternion conjugated by the half turn about x on both sides (the
    /// world frame is the board's z-down one turned the same way).
    pub fn z_up(&self) -> AttitudeZUp {
        let [w, x, y, z] = self.quaternion.map(|v| v as f64);
        let flip = |v: [f32; 3], k: f64| [v[0] as f64 * k, -(v[1] as f64) * k, -(v[2] as f64) * k];
        let q = [w, x, -y, -z];
        let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
        let [w, x, y, z] = q.map(|v| v / n);
        // world-up in body axes: the last row of world ← body
        let up = [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)];
        let a = flip(self.accel_mps2, 1.0);
        let g = FILTER_GRAVITY_MPS2;
        AttitudeZUp { quaternion: q, rate_rad_s: flip(self.rate_dps, std::f64::consts::PI / 180.0), accel_mps2: [a[0] + g * up[0], a[1] + g * up[1], a[2] + g * up[2]] }
    }

    /// None when the register is empty (no new sample since the last read).
    pub fn decode(b: &[u8; ATTITUDE_LEN]) -> Option<Attitude> {
        if b[0] & 1 == 0 {
            return None;
        }
        let f = |o: usize| f32::from_le_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]]);
        Some(Attitude { quaternion: [f(2), f(6), f(10), f(14)], rate_dps: [f(18), f(22), f(26)], accel_mps2: [f(30), f(34), f(38)] })
    }

    pub fn encode(&self) -> [u8; ATTITUDE_LEN] {
        let mut b = [0u8; ATTITUDE_LEN];
        b[0] = 1;
        b[1] = 25; // filter time, 10 µs units (the firmware's own figure; informative)
        for (i, v) in self.quaternion.iter().chain(&self.rate_dps).chain(&self.accel_mps2).enumerate() {
            b[2 + 4 * i..6 + 4 * i].copy_from_slice(&v.to_le_bytes());
        }
        b
    }
}

/// Register reads and writes on the board's three processors, and time.
pub trait Spi {
    /// Reads `buf.len()` bytes of register `register`.
    fn read(&mut self, p: Processor, register: u8, buf: &mut [u8]) -> Result<(), TransportError>;
    /// Writes `data` to register `register`.
    fn write(&mut self, p: Processor, register: u8, data: &[u8]) -> Result<(), TransportError>;
    /// Monotonic time, ns.
    fn now(&self) -> Nanos;
    /// Lets `ns` pass (the board: a short sleep; an emulation: its clock moves on).
    fn pause(&mut self, ns: Nanos);
}

/// What the transport sets up on the board.
#[derive(Debug, Clone, PartialEq)]
pub struct Pi3hatConfig {
    /// The buses used (1–5), each with its CAN configuration.
    pub buses: Vec<(u8, CanConfig)>,
    /// The IMU's configuration, or None to leave the IMU alone.
    pub imu: Option<ImuConfig>,
}

impl Pi3hatConfig {
    /// `buses` at 1/5 Mbit/s CAN-FD, the IMU without a mounting rotation at its
    /// fastest, 1 kHz (a loop faster than 400 Hz gets a fresh sample every cycle).
    pub fn fd(buses: &[u8]) -> Pi3hatConfig {
        Pi3hatConfig { buses: buses.iter().map(|&b| (b, CanConfig::FD_1M_5M)).collect(), imu: Some(ImuConfig { rate_hz: 1000, ..ImuConfig::DEFAULT }) }
    }

    /// The same with the board mounted at roll, pitch, yaw (degrees) in the robot.
    pub fn mounted(mut self, [roll, pitch, yaw]: [f64; 3]) -> Pi3hatConfig {
        if let Some(i) = self.imu.as_mut() {
            (i.roll_deg, i.pitch_deg, i.yaw_deg) = (roll as f32, pitch as f32, yaw as f32);
        }
        self
    }
}

/// Counters of what the transport saw.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Pi3hatStats {
    /// Status-register reads whose check byte did not match (their sizes were not trusted).
    pub bad_status: u64,
    /// Receive registers that were empty or malformed.
    pub bad_frames: u64,
    /// Frames on a bus this transport does not use.
    pub foreign: u64,
    /// Frames dropped because the receive queue was full.
    pub overflow: u64,
}

/// The pi3hat as a [`Transport`], over any [`Spi`].
pub struct Pi3hatTransport<S: Spi> {
    spi: S,
    bus_ids: Vec<u8>,
    /// Which processors carry a used bus.
    polled: [bool; 3],
    rx: VecDeque<CanFdFrame>,
    /// Each bus's frame format (from its configuration).
    format: [(Toggle, Toggle); 6],
    buf: [u8; MAX_FRAME_BYTES],
    pub stats: Pi3hatStats,
}

fn device(p: Processor, detail: String) -> TransportError {
    TransportError::Device { device: format!("pi3hat {p:?} ({})", p.spidev_path()), detail }
}

impl<S: Spi> Pi3hatTransport<S> {
    /// Checks the processors' protocol versions, writes each used bus's CAN
    /// configuration and the IMU's where they differ, and reads them back.
    pub fn new(mut spi: S, config: &Pi3hatConfig) -> Result<Self, TransportError> {
        let mut polled = [false; 3];
        let mut format = [(Toggle::Default, Toggle::Default); 6];
        let mut bus_ids = Vec::new();
        for &(bus, can) in &config.buses {
            let (p, port) = bus_port(bus).ok_or(TransportError::NoSuchBus { bus })?;
            if bus_ids.contains(&bus) {
                return Err(device(p, format!("bus {bus} is configured twice")));
            }
            if !polled[p.index()] {
                let mut v = [0u8; 2];
                spi.read(p, reg::CAN_VERSION, &mut v[..1])?;
                spi.read(p, reg::CAN_TYPE, &mut v[1..])?;
                if !CAN_VERSIONS.contains(&v[0]) {
                    return Err(device(
                        p,
                        format!("CAN bridge version {} (this transport speaks {}–{}): not a pi3hat, or its firmware is too old or new", v[0], CAN_VERSIONS.start(), CAN_VERSIONS.end()),
                    ));
                }
                polled[p.index()] = true;
            }
            let want = can.encode();
            let mut have = [0u8; CAN_CONFIG_LEN];
            spi.read(p, reg::CAN_CONFIG_READ[port as usize], &mut have)?;
            if have != want {
                spi.write(p, reg::CAN_CONFIG_WRITE[port as usize], &want)?;
                spi.pause(100_000);
                spi.read(p, reg::CAN_CONFIG_READ[port as usize], &mut have)?;
                if have != want {
                    return Err(device(p, format!("bus {bus}: the CAN configuration did not take: wrote {can:?}, read back {:?}", CanConfig::decode(&have))));
                }
            }
            let on = |b: bool| if b { Toggle::ForceOn } else { Toggle::ForceOff };
            format[bus as usize] = (on(can.fdcan_frame), on(can.bitrate_switch));
            bus_ids.push(bus);
        }
        if let Some(imu) = config.imu {
            let mut v = [0u8; 1];
            spi.read(Processor::Aux, reg::ATTITUDE_VERSION, &mut v)?;
            if v[0] != ATTITUDE_VERSION {
                return Err(device(Processor::Aux, format!("attitude version {:#x}, expected {ATTITUDE_VERSION:#x}", v[0])));
            }
            let want = imu.encode();
            let mut have = [0u8; IMU_CONFIG_LEN];
            spi.read(Processor::Aux, reg::IMU_CONFIG_READ, &mut have)?;
            if have != want {
                spi.write(Processor::Aux, reg::IMU_CONFIG_WRITE, &want)?;
                spi.pause(1_000_000);
                spi.read(Processor::Aux, reg::IMU_CONFIG_READ, &mut have)?;
                if have != want {
                    return Err(device(Processor::Aux, format!("the IMU configuration did not take: wrote {imu:?}, read back {:?}", ImuConfig::decode(&have))));
                }
            }
        }
        Ok(Pi3hatTransport { spi, bus_ids, polled, rx: VecDeque::with_capacity(4 * QUEUE_FRAMES), format, buf: [0; MAX_FRAME_BYTES], stats: Pi3hatStats::default() })
    }

    pub fn spi(&self) -> &S {
        &self.spi
    }

    pub fn spi_mut(&mut self) -> &mut S {
        &mut self.spi
    }

    /// The attitude filter's newest sample, or None when there is none new since the last read.
    pub fn attitude(&mut self) -> Result<Option<Attitude>, TransportError> {
        let mut b = [0u8; ATTITUDE_LEN];
        self.spi.read(Processor::Aux, reg::ATTITUDE, &mut b)?;
        Ok(Attitude::decode(&b))
    }

    /// Reads the received frames the used processors' status registers list
    /// (up to six each: one status read per processor, as the library does, so a
    /// busy bus cannot hold the poll past its deadline) into the queue.
    fn poll(&mut self) -> Result<(), TransportError> {
        for p in Processor::ALL {
            if !self.polled[p.index()] {
                continue;
            }
            {
                let mut status = [0u8; RX_STATUS_LEN];
                self.spi.read(p, reg::RX_STATUS, &mut status)?;
                let sum = status[..6].iter().fold(0u8, |a, &b| a.wrapping_add(b));
                if !sum != status[6] {
                    self.stats.bad_status += 1;
                    continue;
                }
                for &size in &status[..6] {
                    if size == 0 {
                        continue;
                    }
                    let n = (size as usize).min(MAX_FRAME_BYTES);
                    self.spi.read(p, reg::RX_FRAME, &mut self.buf[..n])?;
                    let Some((port, id, payload)) = decode_rx(&self.buf[..n]) else {
                        self.stats.bad_frames += 1;
                        continue;
                    };
                    let Some(bus) = port_bus(p, port).filter(|b| self.bus_ids.contains(b)) else {
                        self.stats.foreign += 1;
                        continue;
                    };
                    if self.rx.len() == self.rx.capacity() {
                        // (never grow: the cycle does not allocate)
                        self.stats.overflow += 1;
                        continue;
                    }
                    let mut f = CanFdFrame::new();
                    f.channel = Some(bus as usize);
                    f.arbitration_id = id;
                    f.size = payload.len() as u8;
                    f.data[..payload.len()].copy_from_slice(payload);
                    (f.fdcan_frame, f.brs) = self.format[bus as usize];
                    self.rx.push_back(f);
                }
            }
        }
        Ok(())
    }
}

impl<S: Spi> Transport for Pi3hatTransport<S> {
    fn buses(&self) -> &[u8] {
        &self.bus_ids
    }

    fn now(&self) -> Nanos {
        self.spi.now()
    }

    fn send(&mut self, frame: &CanFdFrame) -> Result<(), TransportError> {
        let bus = bus_of(frame)?;
        let (p, port) = bus_port(bus).filter(|_| self.bus_ids.contains(&bus)).ok_or(TransportError::NoSuchBus { bus })?;
        if frame.size > 64 {
            return Err(device(p, format!("bus {bus}: a frame of {} bytes (CAN-FD carries at most 64)", frame.size)));
        }
        let mut out = [0u8; MAX_FRAME_BYTES];
        let (register, n) = encode_tx(frame, port, &mut out);
        // (a full transmit queue drops the frame on the board, silently: the cycle counts the missing reply)
        self.spi.write(p, register, &out[..n])
    }

    fn receive(&mut self, deadline: Nanos) -> Result<Option<CanFdFrame>, TransportError> {
        loop {
            if let Some(f) = self.rx.pop_front() {
                return Ok(Some(f));
            }
            self.poll()?;
            if let Some(f) = self.rx.pop_front() {
                return Ok(Some(f));
            }
            let now = self.spi.now();
            if now >= deadline {
                return Ok(None);
            }
            self.spi.pause(POLL_PAUSE_NS.min(deadline - now));
        }
    }
}

/// The kernel's spidev: one open node per processor, mode 0, 8 bits,
/// [`SPI_SPEED_HZ`]; a transaction is one `SPI_IOC_MESSAGE` of two transfers
/// (the address byte with [`ADDRESS_SETUP_NS`] after it, then the data) under
/// one chip select.
pub struct Spidev {
    files: [Option<std::fs::File>; 3],
    epoch: std::time::Instant,
    /// mjbots' lock (`/tmp/.pi3hat-lock`, an fcntl write lock, as their tools take it): one driver at a time.
    _lock: std::fs::File,
}

/// The lock file mjbots' library and tools take before driving the board.
pub const LOCK_FILE: &str = "/tmp/.pi3hat-lock";

/// Linux `struct spi_ioc_transfer` (include/uapi/linux/spi/spidev.h).
#[repr(C)]
#[derive(Default)]
struct SpiIocTransfer {
    tx_buf: u64,
    rx_buf: u64,
    len: u32,
    speed_hz: u32,
    delay_usecs: u16,
    bits_per_word: u8,
    cs_change: u8,
    tx_nbits: u8,
    rx_nbits: u8,
    word_delay_usecs: u8,
    pad: u8,
}

/// `_IOW('k', nr, size)`.
const fn spi_iow(nr: u32, size: usize) -> u32 {
    (1 << 30) | ((size as u32) << 16) | ((b'k' as u32) << 8) | nr
}
const SPI_IOC_WR_MODE: u32 = spi_iow(1, 1);
const SPI_IOC_WR_BITS_PER_WORD: u32 = spi_iow(3, 1);
const SPI_IOC_WR_MAX_SPEED_HZ: u32 = spi_iow(4, 4);
const SPI_IOC_MESSAGE_2: u32 = spi_iow(0, 2 * std::mem::size_of::<SpiIocTransfer>());

impl Spidev {
    /// Opens the spidev nodes of the processors carrying `buses` (and the
    /// auxiliary one for the IMU when `imu`). An error names the node and says
    /// what to enable.
    pub fn open(buses: &[u8], imu: bool) -> Result<Spidev, TransportError> {
        use std::os::fd::AsRawFd;
        use std::os::unix::fs::OpenOptionsExt;
        let lock = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .mode(0o660)
            .open(LOCK_FILE)
            .map_err(|e| TransportError::Io { context: format!("pi3hat: {LOCK_FILE}"), source: e })?;
        // SAFETY: flock is plain data; the fd is open for the call.
        let locked = unsafe {
            let mut l: libc::flock = std::mem::zeroed();
            l.l_type = libc::F_WRLCK as _;
            l.l_whence = libc::SEEK_SET as _;
            libc::fcntl(lock.as_raw_fd(), libc::F_SETLK, &l)
        };
        if locked < 0 {
            return Err(TransportError::Io {
                context: format!("pi3hat: {LOCK_FILE} is locked: another program (a quadd, pi3hat_tool, moteus_tool --pi3hat) drives the board"),
                source: std::io::Error::last_os_error(),
            });
        }
        let mut files: [Option<std::fs::File>; 3] = [None, None, None];
        for p in Processor::ALL {
            let used = buses.iter().any(|&b| bus_port(b).is_some_and(|(q, _)| q == p)) || (imu && p == Processor::Aux);
            if !used {
                continue;
            }
            let path = p.spidev_path();
            let f = std::fs::OpenOptions::new().read(true).write(true).open(path).map_err(|e| TransportError::Io {
                context: format!("pi3hat: {path} (enable SPI0 and SPI1 with CS0/CS1 in /boot/firmware/config.txt: dtparam=spi=on, dtoverlay=spi1-2cs; and be in the spi group)"),
                source: e,
            })?;
            let fd = f.as_raw_fd();
            let (mode, bits, speed) = (0u8, 8u8, SPI_SPEED_HZ);
            // SAFETY: each ioctl reads one value of the size its number encodes, from a live local.
            let r = unsafe {
                [
                    libc::ioctl(fd, SPI_IOC_WR_MODE as _, &mode as *const u8),
                    libc::ioctl(fd, SPI_IOC_WR_BITS_PER_WORD as _, &bits as *const u8),
                    libc::ioctl(fd, SPI_IOC_WR_MAX_SPEED_HZ as _, &speed as *const u32),
                ]
            };
            if r.iter().any(|&x| x < 0) {
                return Err(TransportError::Io { context: format!("pi3hat: {path}: setting SPI mode 0, 8 bits, {SPI_SPEED_HZ} Hz"), source: std::io::Error::last_os_error() });
            }
            files[p.index()] = Some(f);
        }
        Ok(Spidev { files, epoch: std::time::Instant::now(), _lock: lock })
    }

    fn transfer(&mut self, p: Processor, register: u8, tx: *const u8, rx: *mut u8, len: usize) -> Result<(), TransportError> {
        use std::os::fd::AsRawFd;
        let f = self.files[p.index()].as_ref().ok_or_else(|| device(p, "not opened (no bus of it is used)".into()))?;
        let address = [register];
        let t = [
            SpiIocTransfer { tx_buf: address.as_ptr() as u64, len: 1, speed_hz: SPI_SPEED_HZ, delay_usecs: (ADDRESS_SETUP_NS / 1000) as u16, bits_per_word: 8, ..Default::default() },
            // (and the same pause before chip select rises; the one before it falls is the gap between ioctls)
            SpiIocTransfer { tx_buf: tx as u64, rx_buf: rx as u64, len: len as u32, speed_hz: SPI_SPEED_HZ, delay_usecs: (ADDRESS_SETUP_NS / 1000) as u16, bits_per_word: 8, ..Default::default() },
        ];
        // SAFETY: both transfers point at buffers live for the call, of the lengths given.
        let r = unsafe { libc::ioctl(f.as_raw_fd(), SPI_IOC_MESSAGE_2 as _, t.as_ptr()) };
        if r < 0 {
            return Err(TransportError::Io { context: format!("pi3hat {p:?} ({}): register {register}", p.spidev_path()), source: std::io::Error::last_os_error() });
        }
        Ok(())
    }
}

impl Spi for Spidev {
    fn read(&mut self, p: Processor, register: u8, buf: &mut [u8]) -> Result<(), TransportError> {
        buf.fill(0);
        // (spidev clocks out tx_buf = 0: zeros, as the board expects on a read)
        self.transfer(p, register, std::ptr::null(), buf.as_mut_ptr(), buf.len())
    }

    fn write(&mut self, p: Processor, register: u8, data: &[u8]) -> Result<(), TransportError> {
        self.transfer(p, register, data.as_ptr(), std::ptr::null_mut(), data.len())
    }

    fn now(&self) -> Nanos {
        self.epoch.elapsed().as_nanos() as Nanos
    }

    fn pause(&mut self, ns: Nanos) {
        std::thread::sleep(std::time::Duration::from_nanos(ns));
    }
}

/// One emulated processor's state.
struct EmulatedProcessor {
    /// Received frames waiting to be read: (port, id, size, payload).
    rx: VecDeque<(u8, CanFdFrame)>,
    config: [[u8; CAN_CONFIG_LEN]; 2],
}

/// A pi3hat emulated behind the [`Spi`] trait, from the same facts as the
/// transport: the version registers, the receive status snapshot and the pop on
/// any read of the receive register (zeros when empty), one receive queue per
/// processor for both ports in arrival order, [`QUEUE_FRAMES`] deep, with
/// frames beyond dropped silently, as are malformed transmit writes; CAN
/// configuration applied only from writes of exactly [`CAN_CONFIG_LEN`] bytes,
/// the IMU's from exactly [`IMU_CONFIG_LEN`]; one attitude sample per read;
/// zeros for any other register (not verified against the firmware). Each
/// transaction takes its time on a 10 MHz SPI clock. Its CAN side is any
/// other [`Transport`] (frames carry their bus in `channel`).
pub struct EmulatedPi3hat<T: Transport> {
    can: T,
    procs: [EmulatedProcessor; 3],
    imu_config: [u8; IMU_CONFIG_LEN],
    attitude: Option<Attitude>,
    /// Refuse CAN configuration writes (a test of the transport's read-back).
    pub ignore_config_writes: bool,
    /// The CAN bridge version the processors report.
    pub can_version: u8,
    /// Frames the board dropped (queue full, malformed write, or the CAN side refused them).
    pub dropped: u64,
    /// SPI transactions so far.
    pub transactions: u64,
}

impl<T: Transport> EmulatedPi3hat<T> {
    /// The board as it powers up: JC1–JC4 at 1/5 Mbit/s CAN-FD, JC5 at 125
    /// kbit/s classic, the IMU mounted as the firmware's default says.
    pub fn new(can: T) -> Self {
        let proc = |c1: CanConfig| EmulatedProcessor { rx: VecDeque::with_capacity(QUEUE_FRAMES), config: [c1.encode(), CanConfig::FD_1M_5M.encode()] };
        EmulatedPi3hat {
            can,
            procs: [proc(CanConfig::FD_1M_5M), proc(CanConfig::FD_1M_5M), proc(CanConfig::CLASSIC_125K)],
            imu_config: ImuConfig::FIRMWARE_DEFAULT.encode(),
            attitude: None,
            ignore_config_writes: false,
            can_version: 4,
            dropped: 0,
            transactions: 0,
        }
    }

    pub fn can(&self) -> &T {
        &self.can
    }

    pub fn can_mut(&mut self) -> &mut T {
        &mut self.can
    }

    /// A new sample of the attitude filter (read once).
    pub fn set_attitude(&mut self, a: Attitude) {
        self.attitude = Some(a);
    }

    /// The IMU configuration as last written.
    pub fn imu_config(&self) -> ImuConfig {
        ImuConfig::decode(&self.imu_config)
    }

    /// A port's CAN configuration as last written.
    pub fn can_config(&self, bus: u8) -> Option<CanConfig> {
        bus_port(bus).map(|(p, port)| CanConfig::decode(&self.procs[p.index()].config[port as usize]))
    }

    /// Moves frames the CAN side has delivered by `until` into the processors' queues.
    fn pump(&mut self, until: Nanos) {
        while let Ok(Some(f)) = self.can.receive(until) {
            let Some((p, port)) = f.channel.and_then(|c| bus_port(c as u8)) else {
                self.dropped += 1;
                continue;
            };
            let q = &mut self.procs[p.index()].rx;
            if q.len() >= QUEUE_FRAMES {
                self.dropped += 1;
            } else {
                q.push_back((port, f));
            }
        }
    }

    /// A transaction of `bytes` data bytes takes its time on the SPI clock.
    fn spend(&mut self, bytes: usize) {
        self.transactions += 1;
        let ns = 3 * ADDRESS_SETUP_NS + (1 + bytes as Nanos) * 8 * 1_000_000_000 / SPI_SPEED_HZ as Nanos;
        let until = self.can.now() + ns;
        self.pump(until);
    }
}

impl<T: Transport> Spi for EmulatedPi3hat<T> {
    fn read(&mut self, p: Processor, register: u8, buf: &mut [u8]) -> Result<(), TransportError> {
        self.spend(buf.len());
        buf.fill(0);
        let aux = p == Processor::Aux;
        let put = |buf: &mut [u8], src: &[u8]| {
            let n = buf.len().min(src.len());
            buf[..n].copy_from_slice(&src[..n]);
        };
        match register {
            reg::CAN_VERSION => put(buf, &[self.can_version]),
            reg::CAN_TYPE => put(buf, &[1]),
            reg::RX_STATUS => {
                let mut s = [0u8; RX_STATUS_LEN];
                for (k, (_, f)) in self.procs[p.index()].rx.iter().take(6).enumerate() {
                    s[k] = f.size.min(64) + 5;
                }
                s[6] = !s[..6].iter().fold(0u8, |a, &b| a.wrapping_add(b));
                put(buf, &s);
            }
            reg::RX_FRAME => {
                if let Some((port, f)) = self.procs[p.index()].rx.pop_front() {
                    let mut out = [0u8; MAX_FRAME_BYTES];
                    let n = encode_rx(port, f.arbitration_id, &f.data[..(f.size as usize).min(64)], &mut out);
                    put(buf, &out[..n]);
                }
            }
            7 | 8 => put(buf, &self.procs[p.index()].config[(register - 7) as usize]),
            reg::ATTITUDE_VERSION if aux => put(buf, &[ATTITUDE_VERSION]),
            reg::RF_VERSION if aux => put(buf, &[0x10]),
            reg::ATTITUDE if aux => {
                if let Some(a) = self.attitude.take() {
                    put(buf, &a.encode());
                }
            }
            reg::IMU_CONFIG_READ if aux => put(buf, &self.imu_config),
            reg::DEVICE_INFO => put(buf, b"quad-emulated-pi3hat\0EMULATED0000"),
            _ => {}
        }
        Ok(())
    }

    fn write(&mut self, p: Processor, register: u8, data: &[u8]) -> Result<(), TransportError> {
        self.spend(data.len());
        match register {
            reg::TX_FRAME | reg::TX_FRAME_SHORT_ID => {
                let Some((port, id, payload)) = decode_tx(register, data) else {
                    self.dropped += 1;
                    return Ok(());
                };
                let Some(bus) = port_bus(p, port) else {
                    self.dropped += 1;
                    return Ok(());
                };
                let cfg = CanConfig::decode(&self.procs[p.index()].config[port as usize]);
                let mut f = CanFdFrame::new();
                f.channel = Some(bus as usize);
                f.arbitration_id = id;
                f.size = payload.len() as u8;
                f.data[..payload.len()].copy_from_slice(payload);
                f.fdcan_frame = if cfg.fdcan_frame { Toggle::ForceOn } else { Toggle::ForceOff };
                f.brs = if cfg.bitrate_switch { Toggle::ForceOn } else { Toggle::ForceOff };
                // a classic CAN port carries at most 8 bytes; the board's queue drops what it cannot send
                if (!cfg.fdcan_frame && payload.len() > 8) || self.can.send(&f).is_err() {
                    self.dropped += 1;
                }
            }
            9 | 10 if data.len() == CAN_CONFIG_LEN && !self.ignore_config_writes => {
                self.procs[p.index()].config[(register - 9) as usize].copy_from_slice(data);
            }
            reg::IMU_CONFIG_WRITE if p == Processor::Aux && data.len() == IMU_CONFIG_LEN => {
                self.imu_config.copy_from_slice(data);
            }
            _ => {}
        }
        Ok(())
    }

    fn now(&self) -> Nanos {
        self.can.now()
    }

    fn pause(&mut self, ns: Nanos) {
        let until = self.can.now() + ns;
        self.pump(until);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(bus: u8, id: u32, payload: &[u8]) -> CanFdFrame {
        let mut f = CanFdFrame::new();
        f.channel = Some(bus as usize);
        f.arbitration_id = id;
        f.size = payload.len() as u8;
        f.data[..payload.len()].copy_from_slice(payload);
        f
    }

    #[test]
    fn a_moteus_command_is_written_as_the_library_writes_it() {
        // host 0x00 → servo 0x0b, reply requested (bit 15): id 0x800b ≤ 0xffff, the 2-byte form;
        // 10 bytes round up to the CAN-FD size 12, padded with 0x50; port 1 sets bit 7
        let mut out = [0u8; MAX_FRAME_BYTES];
        let (r, n) = encode_tx(&frame(2, 0x800b, &[1, 2, 3, 4, 5, 6, 7, 8, 9, 10]), 1, &mut out);
        assert_eq!((r, &out[..n]), (reg::TX_FRAME_SHORT_ID, &[0x8c, 0x80, 0x0b, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 0x50, 0x50][..]));
        // up to 8 bytes every length is a size: no padding
        let (_, n) = encode_tx(&frame(1, 0x800b, &[1, 2, 3, 4, 5]), 0, &mut out);
        assert_eq!(&out[..n], &[0x05, 0x80, 0x0b, 1, 2, 3, 4, 5]);
        // an id beyond 16 bits: the 4-byte form, big-endian
        let (r, n) = encode_tx(&frame(1, 0x1_2345, &[9; 12]), 0, &mut out);
        assert_eq!((r, n, &out[..5]), (reg::TX_FRAME, 17, &[12, 0x00, 0x01, 0x23, 0x45][..]));
        assert_eq!(decode_tx(r, &out[..n]), Some((0, 0x1_2345, &[9u8; 12][..])));
        // a write whose length disagrees with its header is no frame
        assert_eq!(decode_tx(reg::TX_FRAME_SHORT_ID, &[0x08, 0x80, 0x0b, 1, 2]), None);
    }

    #[test]
    fn a_received_frame_decodes_with_its_port_id_and_payload() {
        let mut out = [0u8; MAX_FRAME_BYTES];
        let n = encode_rx(1, 0x0b00, &[7, 8, 9], &mut out);
        assert_eq!(&out[..n], &[0x84, 0, 0, 0x0b, 0, 7, 8, 9]);
        assert_eq!(decode_rx(&out[..n]), Some((1, 0x0b00, &[7u8, 8, 9][..])));
        // empty, truncated, or longer than its buffer: none
        assert_eq!(decode_rx(&[0; 8]), None);
        assert_eq!(decode_rx(&[0x84, 0, 0]), None);
        assert_eq!(decode_rx(&[0x90, 0, 0, 0x0b, 0, 1]), None);
    }

    #[test]
    fn configurations_are_the_firmware_s_packed_layouts() {
        let c = CanConfig::FD_1M_5M.encode();
        assert_eq!(&c[..8], &[0x40, 0x42, 0x0f, 0, 0x40, 0x4b, 0x4c, 0]);
        assert_eq!(&c[8..13], &[1, 1, 1, 0, 0]);
        assert_eq!(&c[13..21], &[0xff; 8]);
        assert_eq!(CanConfig::decode(&c), CanConfig::FD_1M_5M);
        let i = ImuConfig::FIRMWARE_DEFAULT.encode();
        assert_eq!(ImuConfig::decode(&i), ImuConfig::FIRMWARE_DEFAULT);
        assert_eq!(&i[12..], &400u32.to_le_bytes());
        let a = Attitude { quaternion: [1.0, 0.0, 0.0, 0.0], rate_dps: [1.0, 2.0, 3.0], accel_mps2: [0.1, 0.0, -0.2] };
        assert_eq!(Attitude::decode(&a.encode()), Some(a));
        assert_eq!(Attitude::decode(&[0; ATTITUDE_LEN]), None);
    }

    #[test]
    fn the_board_s_z_down_attitude_becomes_z_up() {
        // turned 30° right (about the board's +z, down), rolling right at 10°/s, lying still
        let (c, s) = (15f32.to_radians().cos(), 15f32.to_radians().sin());
        let a = Attitude { quaternion: [c, 0.0, 0.0, s], rate_dps: [10.0, 0.0, 0.0], accel_mps2: [0.0, 0.0, 0.0] };
        let z = a.z_up();
        // z up: turned 30° clockwise seen from above is a negative yaw; the roll rate keeps its sign
        let yaw = 2.0 * z.quaternion[3].atan2(z.quaternion[0]);
        assert!((yaw + 30f64.to_radians()).abs() < 1e-6, "{yaw}");
        assert!((z.rate_rad_s[0] - 10f64.to_radians()).abs() < 1e-6 && z.rate_rad_s[1] == 0.0);
        // lying still the filter's acceleration is zero; the specific force, gravity put back, is +g up
        assert!((z.accel_mps2[2] - 9.81).abs() < 1e-5 && z.accel_mps2[0].abs() < 1e-6, "{:?}", z.accel_mps2);
        // pitched 90° nose down (−90° about the board's +y, which points right): up is the body's −x
        // (the specific force, +g up, lies along the x axis)
        let h = std::f32::consts::FRAC_1_SQRT_2;
        let down = Attitude { quaternion: [h, 0.0, -h, 0.0], ..Default::default() }.z_up();
        assert!((down.accel_mps2[0].abs() - 9.81).abs() < 1e-4 && down.accel_mps2[2].abs() < 1e-4, "{:?}", down.accel_mps2);
    }
}
