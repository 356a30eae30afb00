//! The payloads operators send into the daemon over iceoryx2, and the service
//! names every endpoint uses (one place, so that the daemon, `quadd log`,
//! `quadd ctl` and tests always agree on names and settings).
//!
//! Services of an instance `I` (several daemons, or parallel tests, use distinct instances):
//! - `quad/I/cycle` — pub/sub [`CycleFrame`](crate::CycleFrame), every cycle, safe overflow;
//! - `quad/I/describe` — pub/sub of bytes (history 1): the run's log metadata as JSON,
//!   so that a logger in another process writes self-describing logs;
//! - `quad/I/drive` — pub/sub [`DriveCommand`], latest value (buffer 1);
//! - `quad/I/mode` — request/response [`ModeRequest`] → [`ModeResponse`].

use iceoryx2::prelude::ZeroCopySend;

pub fn service(instance: &str, what: &str) -> String {
    format!("quad/{instance}/{what}")
}

/// How many cycle frames a subscriber's buffer holds before the oldest go
/// (safe overflow: the publisher never waits). At 1 kHz, half a second. The
/// publisher's shared memory holds every subscriber's buffer (4 × 512 × 4.3 kB
/// ≈ 8.7 MB), locked with the daemon's `mlockall`: the daemon's memlock limit
/// must allow it (root, or `LimitMEMLOCK=infinity` under systemd).
pub const CYCLE_BUFFER: usize = 512;
pub const MAX_SUBSCRIBERS: usize = 4;

/// A velocity stream's sample: the sender's CLOCK_MONOTONIC time (same host:
/// shared memory), the chassis-frame velocity, the gait.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("quad::DriveCommand/1")]
pub struct DriveCommand {
    pub stamp_ns: u64,
    /// vx, vy (m/s), yaw rate (rad/s).
    pub velocity: [f64; 3],
    /// 0 trot, 1 crawl.
    pub gait: u8,
    pub _pad: [u8; 7],
}

/// A mode change: `kind` is one of [`crate::frame::request`]'s codes; posture
/// values `[height, roll, pitch, yaw]` (bit i of `present`), or walk `[vx, vy, wz, 0]`.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("quad::ModeRequest/1")]
pub struct ModeRequest {
    pub values: [f64; 4],
    pub kind: u8,
    pub present: u8,
    pub gait: u8,
    pub _pad: [u8; 5],
}

/// The daemon's answer: accepted, or refused and why (NUL-padded text).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("quad::ModeResponse/1")]
pub struct ModeResponse {
    /// The operator-command sequence number the request became (0: refused before the controller).
    pub seq: u32,
    pub accepted: u8,
    pub _pad: [u8; 3],
    pub text: [u8; 184],
}

impl ModeResponse {
    pub fn new(seq: u32, accepted: bool, text: &str) -> Self {
        let mut t = [0u8; 184];
        // cut at a character boundary
        let mut n = text.len().min(t.len());
        while !text.is_char_boundary(n) {
            n -= 1;
        }
        t[..n].copy_from_slice(&text.as_bytes()[..n]);
        ModeResponse { seq, accepted: accepted as u8, _pad: [0; 3], text: t }
    }
    pub fn text(&self) -> &str {
        crate::frame::name_str(&self.text)
    }
}
