//! QUAD V2's telemetry formats: the cycle frame the real-time loop publishes
//! on the state bus (iceoryx2, zero-copy), the commands operators send into
//! the daemon, and the MCAP log (its channels, the Foxglove schemas, the
//! reader that validates it and the replay that re-runs the controller on it).
//!
//! Owns: byte layouts, encodings, files. Must not know threads, devices, the
//! bus's transports or the simulator: `quadd` moves the bytes, and the
//! controller (quad-control) is only called, never changed, by replay.

pub mod files;
pub mod frame;
pub mod ipc;
pub mod log;
pub mod replay;

pub use frame::CycleFrame;
