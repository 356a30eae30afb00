//! moteus servos over CAN-FD.
//!
//! Owns: the moteus protocol as plain data in SI joint units ([`protocol`],
//! built on mjbots' `moteus-protocol` codec), the diagnostic text channel
//! ([`diagnostic`]), one small [`Transport`] trait with SocketCAN
//! ([`socketcan`]), fdcanusb ([`fdcanusb`]), mjbots pi3hat over SPI
//! ([`pi3hat`], with an emulated board) and simulated ([`sim`]) implementations, the time frames take on the wire ([`wire`]), the per-cycle
//! scheduler over all buses ([`cycle`]), the bus planner ([`plan`]) and the
//! servo's side of the protocol as plain data ([`server`]: what a frame asks
//! of a servo, a reply as the firmware encodes it). The emulated moteus itself
//! (register file, console, control law) is quad-sim's.
//!
//! Must not know: legs, kinematics, the robot's configuration file format.
//! It is given servo addresses, direction signs and limits.

pub mod cycle;
pub mod diagnostic;
pub mod fdcanusb;
pub mod fuzzing;
pub mod lock;
pub mod pi3hat;
pub mod plan;
pub mod protocol;
pub mod server;
pub mod sim;
pub mod socketcan;
#[doc(hidden)]
pub mod test_support;
pub mod transport;
pub mod wire;

pub use cycle::{CycleError, CycleReport, LOST_AFTER_MISSES, ServoBus, ServoHealth, ServoSpec};
pub use moteus_protocol::{CanFdFrame, Mode};
pub use protocol::{CommandLimits, HomeState, JointUnits, PositionTarget, QueryResolutions, ServoAddress, ServoCommand, ServoState};
pub use transport::{Nanos, Transport, TransportError};
