//! The estimate stage: joint state from the servos' replies, feet through FK,
//! attitude from the IMU, and the chassis' height and velocity from the stance
//! legs fused with the IMU's specific force (a complementary filter: the IMU
//! carries the fast part, the legs pin the slow part). Only what the robot has.

use nalgebra::{Matrix3, Quaternion, UnitQuaternion, Vector3};
use quad_config::{JOINTS_PER_LEG, LEGS, SERVOS, ServoId};
use quad_kin::RobotModel;

use crate::io::{CycleInput, Estimate};

/// Time constants of the leg correction of height and velocity, s: shorter
/// trusts the legs more (their FK is exact; their rate is noisy).
const HEIGHT_FROM_LEGS_S: f64 = 0.02;
const VELOCITY_FROM_LEGS_S: f64 = 0.05;
/// Below this |det J| (m³) a leg is too near a singular pose for its torques
/// to tell the force on its sole.
const MIN_JACOBIAN_DET_M3: f64 = 2e-4;

/// The estimator's state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Estimator {
    /// Joint angles, rates and torques by leg, rad, rad/s, N·m.
    pub q: [Vector3<f64>; LEGS],
    pub qd: [Vector3<f64>; LEGS],
    pub tau: [Vector3<f64>; LEGS],
    /// Every servo has answered at least once.
    pub joints_known: bool,
    /// World ← chassis.
    pub rot: Matrix3<f64>,
    /// Body rates, rad/s (chassis frame).
    pub rate: Vector3<f64>,
    /// Soles in the chassis frame and their velocity relative to it.
    pub feet: [Vector3<f64>; LEGS],
    pub feet_vel: [Vector3<f64>; LEGS],
    pub height_m: f64,
    /// World frame, m/s.
    pub velocity: Vector3<f64>,
    pub battery_v: f64,
    /// This cycle's IMU sample was unusable (non-finite, or not a rotation) and was ignored.
    pub imu_rejected: bool,
    /// The IMU's last specific force (chassis frame, m/s²: +g up at rest), if any.
    pub specific_force: Option<Vector3<f64>>,
    /// The force on each sole beyond the plan's, as the servos feel it (world
    /// axes, N; NaN where a joint had no feed-forward torque to compare with):
    /// `J⁻ᵀ(τ_ff − τ_measured)`. A swinging foot is planned to carry nothing,
    /// so this is the ground (or an obstacle) pushing on it: touchdown sensing.
    pub foot_force: [Vector3<f64>; LEGS],
    initialised: bool,
}

impl Default for Estimator {
    fn default() -> Self {
        Estimator {
            q: [Vector3::zeros(); LEGS],
            qd: [Vector3::zeros(); LEGS],
            tau: [Vector3::zeros(); LEGS],
            joints_known: false,
            rot: Matrix3::identity(),
            rate: Vector3::zeros(),
            feet: [Vector3::zeros(); LEGS],
            feet_vel: [Vector3::zeros(); LEGS],
            height_m: f64::NAN,
            velocity: Vector3::zeros(),
            battery_v: f64::NAN,
            imu_rejected: false,
            specific_force: None,
            foot_force: [Vector3::repeat(f64::NAN); LEGS],
            initialised: false,
        }
    }
}

impl Estimator {
    /// One cycle: `contacts` are the feet the plan has on the ground, `tau_ff`
    /// the feed-forward torques last sent (NaN: none), `dt` the time since the
    /// last cycle, `battery_tau_s` the battery filter's time constant.
    #[allow(clippy::too_many_arguments)]
    pub fn update(&mut self, input: &CycleInput, model: &RobotModel, contacts: &[bool; LEGS], tau_ff: &[f64; SERVOS], dt: f64, gravity: f64, battery_tau_s: f64) {
        let mut known = true;
        let mut v_min = f64::INFINITY;
        for id in ServoId::all() {
            let (l, j) = (id.leg().index(), id.joint().index());
            let s = &input.servos[id.index()];
            match s.state {
                Some(st) => {
                    self.q[l][j] = st.position_rad;
                    self.qd[l][j] = st.velocity_rad_s;
                    self.tau[l][j] = st.torque_nm;
                    if s.fresh && st.voltage_v.is_finite() {
                        v_min = v_min.min(st.voltage_v);
                    }
                }
                None => known = false,
            }
        }
        self.joints_known = known;
        if v_min.is_finite() {
            self.battery_v = if self.battery_v.is_finite() { self.battery_v + (v_min - self.battery_v) * (dt / battery_tau_s).min(1.0) } else { v_min };
        }
        let imu = &input.imu;
        let [w, x, y, z] = imu.attitude_wxyz;
        let norm = (w * w + x * x + y * y + z * z).sqrt();
        let usable = imu.attitude_wxyz.iter().chain(&imu.rate_rad_s).chain(&imu.accel_mps2).all(|v| v.is_finite()) && (0.9..=1.1).contains(&norm);
        self.imu_rejected = imu.valid && !usable;
        let imu_ok = imu.valid && usable;
        if !imu_ok {
            // no sample this cycle: no measured lean either
            self.specific_force = None;
        }
        if imu_ok {
            self.rot = *UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z)).to_rotation_matrix().matrix();
            self.rate = Vector3::from(imu.rate_rad_s);
            self.specific_force = Some(Vector3::from(imu.accel_mps2));
        }
        for l in 0..LEGS {
            let leg = &model.legs[l];
            self.feet[l] = leg.shoulder + leg.fk(&self.q[l]);
            let j = leg.jacobian(&self.q[l]);
            self.feet_vel[l] = j * self.qd[l];
            // τ = τ_ff − Jᵀ·F_extra (the servo's position loop supplies the difference)
            let d = Vector3::from_fn(|k, _| tau_ff[l * JOINTS_PER_LEG + k] - self.tau[l][k]);
            // (a leg near a singular pose maps torques to no force it can tell: unknown)
            self.foot_force[l] = match j.transpose().try_inverse() {
                Some(jt_inv) if j.determinant().abs() > MIN_JACOBIAN_DET_M3 && d.iter().all(|x| x.is_finite()) => self.rot * (jt_inv * d),
                _ => Vector3::repeat(f64::NAN),
            };
        }
        // legs: the chassis above the stance soles, and its velocity if they stand still
        let n = contacts.iter().filter(|&&c| c).count();
        let (mut h_legs, mut v_legs) = (0.0, Vector3::zeros());
        for l in (0..LEGS).filter(|&l| contacts[l]) {
            let p = self.rot * self.feet[l];
            h_legs -= p.z;
            v_legs -= self.rot * (self.rate.cross(&self.feet[l]) + self.feet_vel[l]);
        }
        if n > 0 {
            h_legs /= n as f64;
            v_legs /= n as f64;
        }
        // a filter that went non-finite starts again from the legs
        if !(self.height_m.is_finite() && self.velocity.iter().all(|v| v.is_finite())) {
            self.initialised = false;
        }
        if !self.initialised {
            if n > 0 && known {
                self.height_m = h_legs;
                self.velocity = Vector3::zeros();
                self.initialised = true;
            }
            return;
        }
        // IMU prediction: world acceleration = R·f + g
        if imu_ok {
            let a = self.rot * Vector3::from(imu.accel_mps2) - Vector3::new(0.0, 0.0, gravity);
            self.height_m += self.velocity.z * dt + 0.5 * a.z * dt * dt;
            self.velocity += a * dt;
        }
        if n > 0 {
            self.height_m += (h_legs - self.height_m) * (dt / HEIGHT_FROM_LEGS_S).min(1.0);
            self.velocity += (v_legs - self.velocity) * (dt / VELOCITY_FROM_LEGS_S).min(1.0);
        }
    }

    /// Z-Y-X Euler angles (roll, pitch, yaw) of world ← chassis.
    pub fn rpy(&self) -> (f64, f64, f64) {
        nalgebra::Rotation3::from_matrix_unchecked(self.rot).euler_angles()
    }

    /// The angle between the chassis' z axis and the world's.
    pub fn tilt_rad(&self) -> f64 {
        self.rot[(2, 2)].clamp(-1.0, 1.0).acos()
    }

    pub fn snapshot(&self, contacts: &[bool; LEGS]) -> Estimate {
        let (r, p, y) = self.rpy();
        Estimate {
            height_m: self.height_m,
            velocity_mps: [self.velocity.x, self.velocity.y, self.velocity.z],
            rpy_rad: [r, p, y],
            feet_m: self.feet.map(|f| [f.x, f.y, f.z]),
            feet_vel_mps: self.feet_vel.map(|v| [v.x, v.y, v.z]),
            contacts: *contacts,
            foot_force_n: self.foot_force.map(|f| [f.x, f.y, f.z]),
            battery_v: self.battery_v,
        }
    }
}
