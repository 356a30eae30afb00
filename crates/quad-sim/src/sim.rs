//! The simulated robot as the controller sees it: a rapier world whose joints
//! are driven only by emulated moteus servos, which are reached only through
//! the simulated CAN network (`quad_can::sim`).
//!
//! Time: the network keeps virtual nanoseconds; `run_until(t)` steps the
//! physics (fixed `dt`) until `t`, each servo computing its torque from the
//! joint it drives. Lockstep use is deterministic: the same frames at the same
//! times give bit-identical trajectories.

use std::cell::RefCell;
use std::f64::consts::TAU;
use std::rc::Rc;

use quad_can::sim::{SimConfig, SimDevice, SimNetwork};
use quad_can::{CanFdFrame, Nanos, ServoAddress};
use quad_kin::RobotModel;

use crate::imu::{Imu, ImuNoise, ImuSample};
use crate::servo::{ActuatorParams, FrameBounds, SimServo};
use crate::world::{JOINTS, LEGS, RobotState, RobotWorld, WorldSetup};

/// Which servo drives which joint.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ServoMount {
    pub address: ServoAddress,
    pub leg: usize,
    pub joint: usize,
    /// servo output turns = direction · joint rad / 2π.
    pub direction: f64,
}

/// The servos of a servo map (the configuration's one), in its order.
pub fn mounts(map: &quad_config::ServoMap) -> Vec<ServoMount> {
    map.entries().iter().map(|e| ServoMount { address: ServoAddress { bus: e.bus, id: e.can_id }, leg: e.leg.index(), joint: e.joint.index(), direction: e.direction as f64 }).collect()
}

/// A servo on the simulated network (shares the servo with the physics).
struct ServoPort(Rc<RefCell<SimServo>>);

impl SimDevice for ServoPort {
    fn id(&self) -> u8 {
        self.0.borrow().id()
    }
    fn on_frame(&mut self, frame: &CanFdFrame, now: Nanos) -> Option<CanFdFrame> {
        self.0.borrow_mut().on_frame(frame, now)
    }
}

/// The simulated robot.
pub struct Sim {
    pub world: RobotWorld,
    pub servos: Vec<Rc<RefCell<SimServo>>>,
    pub mounts: Vec<ServoMount>,
    pub imu: Imu,
    dt_ns: Nanos,
    now_ns: Nanos,
    last_imu: Option<ImuSample>,
}

impl Sim {
    /// Builds the world and the servos; returns the network they are on (give it to a `ServoBus`).
    pub fn new(model: &RobotModel, setup: &WorldSetup, mounts: Vec<ServoMount>, actuator: ActuatorParams, net: SimConfig) -> (Sim, SimNetwork) {
        let world = RobotWorld::new(model, setup);
        let (q, _) = world.joints();
        let mut network = SimNetwork::new(net);
        let mut servos = Vec::new();
        for m in &mounts {
            let mut s = SimServo::new(m.address.id, actuator);
            // the output reads where the joint is (as after homing)
            let rev = m.direction * q[m.leg][m.joint] / TAU;
            s.step(0, 0.0, rev, 0.0);
            let s = Rc::new(RefCell::new(s));
            network.attach(m.address.bus, Box::new(ServoPort(s.clone())));
            servos.push(s);
        }
        let dt_ns = (setup.dt * 1e9).round() as Nanos;
        (Sim { world, servos, mounts, imu: Imu::new(ImuNoise::default(), 0x1a1), dt_ns, now_ns: 0, last_imu: None }, network)
    }

    pub fn now(&self) -> Nanos {
        self.now_ns
    }

    /// One physics step: every servo's law on its joint, then the world.
    pub fn step(&mut self) {
        let (q, qd) = self.world.joints();
        let dt = self.dt_ns as f64 * 1e-9;
        let mut torque = [[0.0; JOINTS]; LEGS];
        for (m, s) in self.mounts.iter().zip(&self.servos) {
            let mut s = s.borrow_mut();
            s.step(self.now_ns, dt, m.direction * q[m.leg][m.joint] / TAU, m.direction * qd[m.leg][m.joint] / TAU);
            torque[m.leg][m.joint] = m.direction * s.torque_nm;
        }
        self.world.step(&torque);
        self.now_ns += self.dt_ns;
        let st = self.world.state();
        self.last_imu = Some(self.imu.sample(st.chassis_attitude, st.chassis_angvel, st.chassis_linvel, self.world.gravity, dt));
    }

    /// Steps the physics until `t` (ns): every step that ends by `t` (the physics
    /// never runs ahead of the bus; a period the step does not divide in whole ns
    /// sees one step fewer now and then).
    pub fn run_until(&mut self, t: Nanos) {
        while self.now_ns + self.dt_ns <= t {
            self.step();
        }
    }

    pub fn state(&self) -> RobotState {
        self.world.state()
    }

    /// The last IMU sample (after the first step).
    pub fn imu(&self) -> Option<ImuSample> {
        self.last_imu
    }

    /// Gives every servo the bounds its frames are checked against (joint
    /// limits in servo units, per `mounts` order).
    pub fn set_frame_bounds(&mut self, limits: &[quad_config::JointBounds]) {
        for ((m, s), b) in self.mounts.iter().zip(&self.servos).zip(limits) {
            s.borrow_mut().bounds = Some(FrameBounds::from_joint(b, m.direction));
        }
    }

    /// Frames that reached a servo outside its bounds, over all servos, and the first one's description.
    pub fn limits_violated(&self) -> (u64, Option<String>) {
        let mut n = 0;
        let mut first: Option<(u64, String)> = None;
        for s in &self.servos {
            let s = s.borrow();
            n += s.violations;
            if let Some((t, what)) = &s.first_violation
                && first.as_ref().is_none_or(|(t0, _)| t < t0)
            {
                first = Some((*t, what.clone()));
            }
        }
        (n, first.map(|(_, w)| w))
    }

    /// The servo at an address.
    pub fn servo(&self, address: ServoAddress) -> Option<&Rc<RefCell<SimServo>>> {
        self.mounts.iter().position(|m| m.address == address).map(|i| &self.servos[i])
    }
}

/// A controller's loop against the simulated robot, in lockstep: each call
/// runs one bus cycle, then the physics up to the next period boundary.
pub struct Lockstep {
    pub sim: Sim,
    pub bus: quad_can::ServoBus<SimNetwork>,
    pub period_ns: Nanos,
    next_ns: Nanos,
}

impl Lockstep {
    pub fn new(sim: Sim, network: SimNetwork, limits: quad_can::CommandLimits, period_ns: Nanos) -> Result<Self, quad_can::TransportError> {
        let specs = sim.mounts.iter().map(|m| quad_can::ServoSpec { address: m.address, units: quad_can::JointUnits::new(m.direction as i8) }).collect();
        let bus = quad_can::ServoBus::new(network, specs, limits, quad_can::QueryResolutions::default())?;
        Ok(Lockstep { sim, bus, period_ns, next_ns: 0 })
    }

    /// One control period with these commands (servo order = `sim.mounts`).
    pub fn cycle(&mut self, commands: &[quad_can::ServoCommand]) -> Result<quad_can::CycleReport, quad_can::CycleError> {
        use quad_can::Transport;
        let start = self.bus.transport.now().max(self.next_ns);
        self.bus.transport.advance_to(start);
        self.sim.run_until(start);
        self.next_ns = start + self.period_ns;
        let r = self.bus.cycle(commands, self.next_ns)?;
        self.bus.transport.advance_to(self.next_ns);
        self.sim.run_until(self.next_ns);
        Ok(r)
    }
}
