//! QUAD V2 simulated in rapier3d, reachable only the way the real robot is:
//! through emulated moteus servos on the simulated CAN bus (or an emulated
//! fdcanusb on a pty).
//!
//! Owns: the physics world built from the URDF ([`world`]), the emulated
//! moteus — its register file and console ([`moteus`], on quad-can's protocol)
//! and its control law and plant ([`servo`]) —, the IMU ([`imu`]), lockstep and real-time running
//! and the fdcanusb server. Must not know: the controller's internals (it only
//! sees CAN frames), legs' kinematics beyond what the URDF says.

pub mod imu;
pub mod moteus;
pub mod serve;
pub mod servo;
pub mod sim;
pub mod world;
