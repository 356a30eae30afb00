//! Kinematics of QUAD V2.
//!
//! Owns: spatial algebra on nalgebra ([`spatial`]: SE(3), twists, wrenches,
//! Ad/ad, exp/log, screw axes, spatial inertia — Modern Robotics conventions),
//! serial chains read from a URDF ([`chain`]), one leg's forward kinematics,
//! closed-form inverse kinematics (paper Eq. 1–2) and analytic inverse Jacobian
//! (Eq. 3–4) ([`leg`]), the robot model ([`robot`]) and chassis-to-feet
//! kinematics ([`chassis`]).
//!
//! Must not know: CAN, servos, moteus units (revolutions), configuration files,
//! time or I/O. Angles are radians, lengths metres, SI throughout. The per-cycle
//! functions (`LegModel::{ik, inverse_jacobian, inverse_motion, fk, jacobian}`,
//! `chassis::feet_targets`) do not allocate.

pub mod chain;
pub mod chassis;
pub mod leg;
pub mod robot;
pub mod spatial;

pub use chain::{ChainError, CollisionCylinder, JointKind, JointLimit, SerialChain};
pub use chassis::{ChassisState, FootTarget, FootWorld, feet_targets};
pub use leg::{JOINT_NAMES, JointMotion, KinError, LegModel, Reach};
pub use robot::{ModelError, RobotModel};
pub use spatial::{Se3, SpatialInertia, Twist, Wrench};

/// The joint names of QUAD V2's URDF (`config/quad_v2.urdf`), legs 1..4.
pub const QUAD_V2_JOINTS: [[&str; 3]; 4] = [
    ["leg1_shoulder_joint", "leg1_upper_joint", "leg1_lower_joint"],
    ["leg2_shoulder_joint", "leg2_upper_joint", "leg2_lower_joint"],
    ["leg3_shoulder_joint", "leg3_upper_joint", "leg3_lower_joint"],
    ["leg4_shoulder_joint", "leg4_upper_joint", "leg4_lower_joint"],
];
