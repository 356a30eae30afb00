//! QUAD V2's controller: one cycle function from a fixed-size input (every
//! servo's reply with its freshness, the IMU sample, the latest operator
//! command, the cycle's time) to a fixed-size output (a command per servo, one
//! diagnostic request slot, a cycle record), with all its state in
//! [`Controller`].
//!
//! Inside a cycle, a fixed chain of stages: estimate ([`estimate`]: joints →
//! feet by FK, attitude from the IMU, height and velocity from the stance legs
//! fused with the IMU) → safety checks → state machine (idle, homing, folded,
//! standing up, standing, walking, sitting down, fault, estop) → plan (chassis pose,
//! twist and wrench, feet targets; or joint-space moves) → quad-dyn's body math
//! (IK, inverse Jacobian, feed-forward torques) → limits → servo commands.
//!
//! Owns: the state machine, homing, stand-up and sit-down, posture, the
//! controller's safety rules. Must not know: I/O, clocks, threads, transports,
//! the simulator (the crate boundary guarantees it sees only what the robot
//! would: servo replies, IMU, operator input). It allocates nothing per cycle,
//! reads no clock and draws no random numbers: the same inputs give
//! bit-identical outputs, so a log of inputs replays it.

pub mod controller;
pub mod estimate;
pub mod gait;
pub mod io;
pub mod params;
pub mod testing;

pub use controller::{Controller, Protect};
pub use io::{
    CommandResult, ConfKey, CycleInput, CycleOutput, CycleRecord, DiagAck, DiagAction, DiagRequest, Estimate, FaultCause, Gait, ImuInput, Nanos, OperatorCommand, PostureRequest, Refusal, Request,
    ServoInput, State, Step,
};
pub use params::{ControlParams, ParamsError};
