//! The physics: QUAD V2 in rapier3d, built from the URDF (through quad-kin's
//! reading of it: link masses, centres of mass and inertias with fixed
//! children merged, joint origins, axes and limits, the feet's spheres, the
//! links' collision cylinders as capsules).
//!
//! The robot is one multibody (chassis root, 12 revolute joints; the chassis
//! frame is its centre of mass, which rapier's free root needs). Joint limits
//! are rapier's (rigid hard stops). Joint torques are applied as equal and
//! opposite couples on child and parent about the joint axis, which rapier
//! maps exactly onto that joint's generalised force. Each joint carries the
//! gearbox's reflected rotor inertia as multibody armature.

use nalgebra::{Matrix3, UnitQuaternion, Vector3};
use quad_kin::{RobotModel, Se3};
use rapier3d::glamx::{Mat3, Quat, Vec3};
use rapier3d::prelude::*;

/// Legs × joints (the configuration's, defined once).
pub use quad_config::{JOINTS_PER_LEG as JOINTS, LEGS};

/// Friction of the chassis and the legs' links (not rubber like the feet);
/// the lower of it and the ground's applies.
const LINK_FRICTION: f32 = 0.5;

/// The most blocks and holes a world has.
pub const MAX_PATCHES: usize = 8;

/// A rectangle of the ground raised (a block) or sunk (a hole), axis-aligned
/// in the ground's frame (tilted with it on a slope).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Patch {
    /// Centre (x, y) and size (x, y), m.
    pub center: [f64; 2],
    pub size: [f64; 2],
    /// Its top above the ground, m: positive a block, negative a hole.
    pub height_m: f64,
}

/// How the world starts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WorldSetup {
    /// Chassis fixed in the air ("on the stand"), legs free.
    pub on_stand: bool,
    /// Chassis origin height above the ground at the start, m.
    pub chassis_height: f64,
    /// Joint angles at the start, rad (URDF convention).
    pub initial_q: [[f64; JOINTS]; LEGS],
    /// Friction coefficient foot–ground.
    pub friction: f64,
    /// Ground tilt about the world y axis, rad.
    pub ground_tilt_rad: f64,
    /// Blocks on the ground and holes in it.
    pub terrain: [Option<Patch>; MAX_PATCHES],
    /// Physics step, s (see `step_for_period`).
    pub dt: f64,
    /// Reflected rotor inertia per joint, kg·m² (rotor × gear ratio²).
    pub armature_kgm2: f64,
    /// Solver substeps and PGS iterations per substep.
    pub substeps: usize,
    pub pgs_iterations: usize,
}

impl WorldSetup {
    /// The longest physics step, s.
    pub const MAX_STEP_S: f64 = 0.00125;

    /// The physics step for a control loop of `period_s`: the longest that divides
    /// the period into whole steps and is no longer than `MAX_STEP_S` (1.25 ms at
    /// 400 Hz, 1 ms at 500 Hz), so every control period sees the same steps and the
    /// servos' replies sample the physics at the same phase in each.
    pub fn step_for_period(period_s: f64) -> f64 {
        if !(period_s.is_finite() && period_s > 0.0) {
            return Self::MAX_STEP_S;
        }
        period_s / (period_s / Self::MAX_STEP_S - 1e-9).ceil().max(1.0)
    }
}

impl Default for WorldSetup {
    fn default() -> Self {
        WorldSetup {
            on_stand: false,
            chassis_height: 0.30,
            initial_q: [[0.0; JOINTS]; LEGS],
            friction: 0.8,
            ground_tilt_rad: 0.0,
            terrain: [None; MAX_PATCHES],
            dt: WorldSetup::step_for_period(0.0025),
            // an 81xx-class rotor, ~5.5e-5 kg·m², through 19:1
            armature_kgm2: 5.5e-5 * 19.0 * 19.0,
            substeps: 1,
            pgs_iterations: 2,
        }
    }
}

/// A foot's contact with the ground.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct FootContact {
    pub in_contact: bool,
    /// Ground reaction on the foot, N, world frame (normal part).
    pub force: Vector3<f64>,
}

/// The robot's state, world frame unless noted.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RobotState {
    pub time_s: f64,
    pub chassis_position: Vector3<f64>,
    pub chassis_attitude: UnitQuaternion<f64>,
    pub chassis_linvel: Vector3<f64>,
    pub chassis_angvel: Vector3<f64>,
    /// Joint angles and rates, rad and rad/s.
    pub q: [[f64; JOINTS]; LEGS],
    pub qd: [[f64; JOINTS]; LEGS],
    pub feet: [FootContact; LEGS],
    /// Feet (sphere centres) in the world.
    pub foot_positions: [Vector3<f64>; LEGS],
    /// The joints' positive mechanical work so far (Σ max(τ·q̇, 0) dt: what the
    /// actuators put in; braking returns nothing), J.
    pub actuator_work_j: f64,
    /// The robot's whole mass, a payload included, kg.
    pub mass_kg: f64,
    /// The chassis carries a contact (the ground, a leg folded into it).
    pub chassis_contact: bool,
    /// A leg's links, its foot apart, carry a contact (a knee or shin on the
    /// ground, a leg against the body or another leg).
    pub link_contact: [bool; LEGS],
}

fn v3(v: &Vector3<f64>) -> Vec3 {
    Vec3::new(v.x as f32, v.y as f32, v.z as f32)
}
fn nv(v: Vec3) -> Vector3<f64> {
    Vector3::new(v.x as f64, v.y as f64, v.z as f64)
}
fn quat(r: &Matrix3<f64>) -> Quat {
    let q = UnitQuaternion::from_matrix(r);
    Quat::from_xyzw(q.i as f32, q.j as f32, q.k as f32, q.w as f32).normalize()
}
fn mat3(m: &Matrix3<f64>) -> Mat3 {
    // glam is column-major
    Mat3::from_cols_array(&[m[(0, 0)] as f32, m[(1, 0)] as f32, m[(2, 0)] as f32, m[(0, 1)] as f32, m[(1, 1)] as f32, m[(2, 1)] as f32, m[(0, 2)] as f32, m[(1, 2)] as f32, m[(2, 2)] as f32])
}
fn pose(t: &Se3) -> Pose {
    Pose::from_parts(v3(&t.trans), quat(&t.rot))
}

/// The simulated robot and its ground.
pub struct RobotWorld {
    pub params: IntegrationParameters,
    pipeline: PhysicsPipeline,
    islands: IslandManager,
    broad_phase: BroadPhaseBvh,
    narrow_phase: NarrowPhase,
    pub bodies: RigidBodySet,
    pub colliders: ColliderSet,
    impulse_joints: ImpulseJointSet,
    pub multibody_joints: MultibodyJointSet,
    soft_bodies: SoftBodySet,
    ccd: CCDSolver,
    pub gravity: Vector3<f64>,
    pub chassis: RigidBodyHandle,
    links: [[RigidBodyHandle; JOINTS]; LEGS],
    joints: [[MultibodyJointHandle; JOINTS]; LEGS],
    /// Each joint's axis in its child body's frame.
    axes: [[Vec3; JOINTS]; LEGS],
    feet: [ColliderHandle; LEGS],
    /// Each leg's link colliders (its feet apart).
    link_colliders: [Vec<ColliderHandle>; LEGS],
    /// The chassis' collision box.
    chassis_collider: Option<ColliderHandle>,
    foot_offsets: [Vec3; LEGS],
    /// The ground's colliders: its slabs around the holes, the holes' floors, the blocks.
    ground: Vec<ColliderHandle>,
    base_mass: MassProperties,
    steps: u64,
    actuator_work_j: f64,
    push: Option<(Vec3, u64)>,
    stuck: [[Option<f32>; JOINTS]; LEGS],
    /// Each joint's hard stops, rad (None: unlimited).
    limits: [[Option<[f32; 2]>; JOINTS]; LEGS],
    /// Each joint's link in the multibody.
    link_ids: [[usize; JOINTS]; LEGS],
    /// Keep every hard stop armed (rapier's own way; for the test that the
    /// arming changes nothing).
    #[cfg(test)]
    all_limits_armed: bool,
}

impl RobotWorld {
    pub fn new(model: &RobotModel, setup: &WorldSetup) -> Self {
        let mut params = IntegrationParameters {
            dt: setup.dt as f32,
            num_solver_iterations: setup.substeps.max(1),
            num_internal_pgs_iterations: setup.pgs_iterations.max(1),
            max_ccd_substeps: 0,
            ..Default::default()
        };
        // friction can change at run time (recycled contacts would keep the old value)
        params.contact_recycling = false;
        let mut bodies = RigidBodySet::new();
        let mut colliders = ColliderSet::new();
        let mut multibody_joints = MultibodyJointSet::new();

        // ground: 200 m square, room for a minute's walk at 1 m/s in any direction
        let ground_body = bodies.insert(RigidBodyBuilder::fixed().rotation(Vec3::new(0.0, setup.ground_tilt_rad as f32, 0.0)));
        let ground: Vec<ColliderHandle> = ground_boxes(&setup.terrain)
            .into_iter()
            .map(|(half, at)| {
                let b = ColliderBuilder::cuboid(half[0] as f32, half[1] as f32, half[2] as f32)
                    .translation(Vec3::new(at[0] as f32, at[1] as f32, at[2] as f32))
                    .friction(setup.friction as f32)
                    .friction_combine_rule(CoefficientCombineRule::Min)
                    .restitution(0.0);
                colliders.insert_with_parent(b, ground_body, &mut bodies)
            })
            .collect();

        // chassis: frame at its centre of mass
        let ci = &model.chassis_inertia;
        let base_mass = MassProperties::with_inertia_matrix(v3(&ci.com), ci.mass as f32, mat3(&ci.inertia_com));
        let chassis_builder = if setup.on_stand { RigidBodyBuilder::fixed() } else { RigidBodyBuilder::dynamic() };
        let chassis = bodies.insert(chassis_builder.translation(Vec3::new(0.0, 0.0, setup.chassis_height as f32)).additional_mass_properties(base_mass).can_sleep(false));
        // the chassis' collision box, as the URDF gives it (the body can hit the ground)
        let chassis_collider = model.chassis_box.as_ref().map(|(size, at)| {
            colliders.insert_with_parent(
                ColliderBuilder::cuboid(size[0] as f32 / 2.0, size[1] as f32 / 2.0, size[2] as f32 / 2.0).position(pose(at)).density(0.0).friction(LINK_FRICTION),
                chassis,
                &mut bodies,
            )
        });

        let mut links = [[chassis; JOINTS]; LEGS];
        let mut joints = [[MultibodyJointHandle::invalid(); JOINTS]; LEGS];
        let mut axes = [[Vec3::X; JOINTS]; LEGS];
        let mut feet = [ground[0]; LEGS];
        let mut foot_offsets = [Vec3::ZERO; LEGS];
        let mut limits = [[None; JOINTS]; LEGS];
        let mut link_colliders: [Vec<ColliderHandle>; LEGS] = Default::default();
        for (l, leg) in model.legs.iter().enumerate() {
            let mut parent = chassis;
            // world pose of the parent link at q = 0 (only for the initial body placement)
            let mut t_world = Se3::from_translation(Vector3::new(0.0, 0.0, setup.chassis_height));
            for (j, (joint, g)) in leg.chain.joints.iter().zip(&leg.chain.inertias).enumerate() {
                t_world = t_world.compose(&joint.origin);
                let mp = MassProperties::with_inertia_matrix(v3(&g.com), g.mass as f32, mat3(&g.inertia_com));
                let body = bodies.insert(RigidBodyBuilder::dynamic().pose(pose(&t_world)).additional_mass_properties(mp).can_sleep(false));
                let axis = v3(&joint.axis);
                let lim = joint.limit;
                // child frame = joint frame; parent frame at the joint origin (rotation included)
                let ra = Quat::from_rotation_arc(Vec3::X, axis.normalize());
                let mut rj = RevoluteJointBuilder::new(axis).local_anchor1(v3(&joint.origin.trans)).local_anchor2(Vec3::ZERO).contacts_enabled(false);
                if lim.lower.is_finite() && lim.upper.is_finite() {
                    rj = rj.limits([lim.lower as f32, lim.upper as f32]);
                    limits[l][j] = Some([lim.lower as f32, lim.upper as f32]);
                }
                let mut rj = rj.build();
                rj.data.set_local_frame1(Pose::from_parts(v3(&joint.origin.trans), quat(&joint.origin.rot) * ra));
                rj.data.set_local_frame2(Pose::from_parts(Vec3::ZERO, ra));
                joints[l][j] = multibody_joints.insert(parent, body, rj, true).expect("a tree");
                // the link's collision cylinders as capsules of the same length and radius
                // (rounded ends: cheaper contacts, and a shin's end meets the ground as a rod
                // would); massless, the URDF's inertials carry the mass
                for c in &leg.chain.cylinders[j] {
                    let half = (0.5 * c.length_m - c.radius_m).max(0.0);
                    let b = ColliderBuilder::capsule_z(half as f32, c.radius_m as f32)
                        .position(pose(&c.pose))
                        .density(0.0)
                        .friction(LINK_FRICTION)
                        .friction_combine_rule(CoefficientCombineRule::Min)
                        .restitution(0.0);
                    link_colliders[l].push(colliders.insert_with_parent(b, body, &mut bodies));
                }
                links[l][j] = body;
                axes[l][j] = axis;
                parent = body;
            }
            // the foot sphere on the lower link
            let off = v3(&leg.chain.tip_offset.trans);
            feet[l] = colliders.insert_with_parent(
                ColliderBuilder::ball(leg.foot_radius as f32).density(0.0).translation(off).friction(setup.friction as f32).friction_combine_rule(CoefficientCombineRule::Min).restitution(0.0),
                parent,
                &mut bodies,
            );
            foot_offsets[l] = off;
        }
        let link_ids = std::array::from_fn(|l| std::array::from_fn(|j| multibody_joints.get(joints[l][j]).expect("joint").1));
        let mut w = RobotWorld {
            params,
            pipeline: PhysicsPipeline::new(),
            islands: IslandManager::new(),
            broad_phase: BroadPhaseBvh::new(),
            narrow_phase: NarrowPhase::new(),
            bodies,
            colliders,
            impulse_joints: ImpulseJointSet::new(),
            multibody_joints,
            soft_bodies: SoftBodySet::new(),
            ccd: CCDSolver::new(),
            gravity: Vector3::new(0.0, 0.0, -9.81),
            chassis,
            links,
            joints,
            axes,
            feet,
            link_colliders,
            chassis_collider,
            foot_offsets,
            ground,
            base_mass,
            steps: 0,
            actuator_work_j: 0.0,
            push: None,
            stuck: [[None; JOINTS]; LEGS],
            limits,
            link_ids,
            #[cfg(test)]
            all_limits_armed: false,
        };
        w.set_joint_angles(&setup.initial_q, setup.armature_kgm2);
        // settle the contacts to the starting pose without moving
        let dt = w.params.dt;
        w.params.dt = 0.0;
        w.raw_step();
        w.params.dt = dt;
        w
    }

    fn set_joint_angles(&mut self, q: &[[f64; JOINTS]; LEGS], armature: f64) {
        let (mb, _) = self.multibody_joints.get_mut(self.joints[0][0]).expect("the robot's multibody");
        mb.forward_kinematics(&self.bodies, true);
        let ndofs = mb.ndofs();
        let mut disp = vec![0.0f32; ndofs];
        let mut dofs = Vec::new();
        for (joints, ql) in self.joints.iter().zip(q) {
            for (&joint, &qj) in joints.iter().zip(ql) {
                let link_id = self.multibody_joints.get(joint).expect("joint").1;
                let mb = self.multibody_joints.get(self.joints[0][0]).expect("mb").0;
                let link = mb.link(link_id).expect("link");
                disp[link.assembly_id()] = qj as f32 - link.joint().coords()[3];
                dofs.push(link.assembly_id());
            }
        }
        let (mb, _) = self.multibody_joints.get_mut(self.joints[0][0]).expect("mb");
        mb.apply_displacements(&disp);
        mb.generalized_velocity_mut().fill(0.0);
        // no hidden damping: the servos' control law is the only damping of the joints
        mb.damping_mut().fill(0.0);
        for &d in &dofs {
            mb.armature_mut()[d] = armature as f32;
        }
        mb.forward_kinematics(&self.bodies, false);
        mb.update_rigid_bodies(&mut self.bodies, true);
    }

    fn raw_step(&mut self) {
        let g = v3(&self.gravity);
        self.pipeline.step(
            g,
            &self.params,
            &mut self.islands,
            &mut self.broad_phase,
            &mut self.narrow_phase,
            &mut self.bodies,
            &mut self.colliders,
            &mut self.impulse_joints,
            &mut self.multibody_joints,
            &mut self.soft_bodies,
            &mut self.ccd,
            &(),
            &(),
        );
    }

    /// Joint angles and rates, rad and rad/s.
    pub fn joints(&self) -> ([[f64; JOINTS]; LEGS], [[f64; JOINTS]; LEGS]) {
        let mut q = [[0.0; JOINTS]; LEGS];
        let mut qd = [[0.0; JOINTS]; LEGS];
        for l in 0..LEGS {
            for j in 0..JOINTS {
                let (mb, id) = self.multibody_joints.get(self.joints[l][j]).expect("joint");
                let link = mb.link(id).expect("link");
                q[l][j] = link.joint().coords()[3] as f64;
                qd[l][j] = mb.joint_velocity(link)[0] as f64;
            }
        }
        (q, qd)
    }

    /// One physics step with these joint torques (N·m, URDF joint convention).
    pub fn step(&mut self, torque: &[[f64; JOINTS]; LEGS]) {
        let (q, qd) = self.joints();
        let dt = self.params.dt as f64;
        for (t, v) in torque.iter().flatten().zip(qd.iter().flatten()) {
            self.actuator_work_j += (t * v).max(0.0) * dt;
        }
        self.bodies[self.chassis].reset_torques(false);
        for l in 0..LEGS {
            for j in 0..JOINTS {
                self.bodies[self.links[l][j]].reset_torques(false);
            }
        }
        for l in 0..LEGS {
            for j in 0..JOINTS {
                let mut t = torque[l][j] as f32;
                if let Some(hold) = self.stuck[l][j] {
                    // a jammed gearbox: a stiff, damped lock at where it jammed
                    t += -2000.0 * (q[l][j] as f32 - hold) - 20.0 * qd[l][j] as f32;
                }
                let child = self.links[l][j];
                let parent = if j == 0 { self.chassis } else { self.links[l][j - 1] };
                let axis_w = *self.bodies[child].rotation() * self.axes[l][j];
                self.bodies[child].add_torque(axis_w * t, false);
                self.bodies[parent].add_torque(-axis_w * t, false);
            }
        }
        let now = self.steps;
        match self.push {
            Some((f, until)) if now < until => {
                self.bodies[self.chassis].reset_forces(false);
                self.bodies[self.chassis].add_force(f, true);
            }
            Some(_) => {
                self.bodies[self.chassis].reset_forces(true);
                self.push = None;
            }
            None => {}
        }
        self.arm_passed_stops();
        self.raw_step();
        self.steps += 1;
    }

    /// Arms rapier's hard stop only on the joints now past one. Its limit
    /// constraint pushes only once a stop is passed (no speculative margin):
    /// inside the range it is built with impulse bounds [0, 0] and can do
    /// nothing, yet each costs a solve with the 18-DoF mass matrix and a row
    /// in every solver iteration. Leaving those out changes no result (pinned
    /// below: every state equal). With more than one substep rapier rebuilds
    /// the rows from coordinates that move within the step, so then every
    /// stop stays armed.
    fn arm_passed_stops(&mut self) {
        let every = self.params.num_solver_iterations > 1;
        let (mb, _) = self.multibody_joints.get_mut(self.joints[0][0]).expect("the robot's multibody");
        for (ids, lims) in self.link_ids.iter().zip(&self.limits) {
            for (&id, lim) in ids.iter().zip(lims) {
                let Some([lo, hi]) = *lim else { continue };
                let link = mb.link_mut(id).expect("link");
                let q = link.joint.coords()[3];
                #[allow(unused_mut)]
                let mut passed = every || !(lo <= q && q <= hi);
                #[cfg(test)]
                {
                    passed |= self.all_limits_armed;
                }
                link.joint.data.limit_axes.set(JointAxesMask::ANG_X, passed);
            }
        }
    }

    pub fn time_s(&self) -> f64 {
        self.steps as f64 * self.params.dt as f64
    }

    /// Pushes the chassis at its centre of mass with `force` (N, world) for `duration_s`.
    pub fn push(&mut self, force: Vector3<f64>, duration_s: f64) {
        let steps = (duration_s / self.params.dt as f64).round() as u64;
        self.push = Some((v3(&force), self.steps + steps));
    }

    /// Changes the foot–ground friction.
    pub fn set_friction(&mut self, mu: f64) {
        for &g in &self.ground {
            self.colliders[g].set_friction(mu as f32);
        }
        for f in self.feet {
            self.colliders[f].set_friction(mu as f32);
        }
    }

    /// Adds a payload of `mass` kg at the chassis' centre of mass (with a small box's inertia).
    pub fn add_payload(&mut self, mass: f64) {
        let payload = MassProperties::new(Vec3::ZERO, mass as f32, Vec3::splat((mass * 0.01) as f32));
        self.base_mass += payload;
        self.bodies[self.chassis].set_additional_mass_properties(self.base_mass, true);
    }

    /// Jams a joint where it is (or frees it).
    pub fn set_stuck(&mut self, leg: usize, joint: usize, stuck: bool) {
        let (q, _) = self.joints();
        self.stuck[leg][joint] = stuck.then_some(q[leg][joint] as f32);
    }

    /// The whole state.
    pub fn state(&self) -> RobotState {
        let c = &self.bodies[self.chassis];
        let r = *c.rotation();
        let attitude = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(r.w as f64, r.x as f64, r.y as f64, r.z as f64));
        let (q, qd) = self.joints();
        let dt = self.params.dt.max(1e-9);
        let mut feet = [FootContact::default(); LEGS];
        let mut foot_positions = [Vector3::zeros(); LEGS];
        for l in 0..LEGS {
            let lower = &self.bodies[self.links[l][JOINTS - 1]];
            foot_positions[l] = nv(lower.position().transform_point(self.foot_offsets[l]));
            let mut sum = 0.0f32;
            let mut f = Vec3::ZERO;
            for &g in &self.ground {
                if let Some(pair) = self.narrow_phase.contact_pair(g, self.feet[l]) {
                    let s = if pair.collider2 == self.feet[l] { 1.0 } else { -1.0 };
                    for m in pair.solver_manifolds() {
                        let imp: f32 = m.points.iter().map(|p| p.data.impulse).sum();
                        sum += imp;
                        f += m.data.normal * (s * imp);
                    }
                }
            }
            feet[l] = FootContact { in_contact: sum > 0.0, force: nv(f / dt) };
        }
        let loaded = |h: ColliderHandle| self.narrow_phase.contact_pairs_with(h).any(|p| p.solver_manifolds().iter().any(|m| m.points.iter().any(|p| p.data.impulse > 0.0)));
        RobotState {
            chassis_contact: self.chassis_collider.is_some_and(loaded),
            link_contact: std::array::from_fn(|l| self.link_colliders[l].iter().any(|&h| loaded(h))),
            time_s: self.time_s(),
            chassis_position: nv(c.translation()),
            chassis_attitude: attitude,
            chassis_linvel: nv(c.linvel()),
            chassis_angvel: nv(c.angvel()),
            q,
            qd,
            feet,
            foot_positions,
            actuator_work_j: self.actuator_work_j,
            mass_kg: c.mass() as f64 + self.links.iter().flatten().map(|&h| self.bodies[h].mass() as f64).sum::<f64>(),
        }
    }
}

/// Half-extent of the ground, m: 200 m square, room for a minute's walk at 1 m/s in any direction.
const GROUND_HALF_M: f64 = 100.0;

/// The ground as boxes (half-extents, centre; ground frame): 0.5 m thick slabs
/// with their tops at z = 0 covering the square but the holes, each hole's
/// floor, and the blocks. The slabs: the square cut into strips at every hole's
/// x edges, each strip into the y intervals no hole covers.
pub fn ground_boxes(terrain: &[Option<Patch>]) -> Vec<([f64; 3], [f64; 3])> {
    let g = GROUND_HALF_M;
    let lo = |p: &Patch, k: usize| (p.center[k] - 0.5 * p.size[k]).clamp(-g, g);
    let hi = |p: &Patch, k: usize| (p.center[k] + 0.5 * p.size[k]).clamp(-g, g);
    let holes: Vec<&Patch> = terrain.iter().flatten().filter(|p| p.height_m < 0.0).collect();
    let mut xs: Vec<f64> = vec![-g, g];
    for h in &holes {
        xs.push(lo(h, 0));
        xs.push(hi(h, 0));
    }
    xs.sort_by(f64::total_cmp);
    xs.dedup();
    let mut out = Vec::new();
    for w in xs.windows(2) {
        let (x0, x1) = (w[0], w[1]);
        if x1 - x0 < 1e-9 {
            continue;
        }
        let xm = 0.5 * (x0 + x1);
        let mut cut: Vec<(f64, f64)> = holes.iter().filter(|h| lo(h, 0) < xm && xm < hi(h, 0)).map(|h| (lo(h, 1), hi(h, 1))).collect();
        cut.sort_by(|a, b| a.0.total_cmp(&b.0));
        let mut y = -g;
        for (c0, c1) in cut.into_iter().chain([(g, g)]) {
            if c0 > y + 1e-9 {
                out.push(([0.5 * (x1 - x0), 0.5 * (c0 - y), 0.5], [xm, 0.5 * (y + c0), -0.5]));
            }
            y = y.max(c1);
        }
    }
    for p in terrain.iter().flatten() {
        let (half, cx, cy) = ([0.5 * p.size[0], 0.5 * p.size[1]], p.center[0], p.center[1]);
        if p.height_m < 0.0 {
            // the hole's floor
            out.push(([half[0], half[1], 0.5], [cx, cy, p.height_m - 0.5]));
        } else if p.height_m > 0.0 {
            out.push(([half[0], half[1], 0.5 * p.height_m], [cx, cy, 0.5 * p.height_m]));
        }
    }
    out
}

#[cfg(test)]
mod terrain_tests {
    use super::*;

    #[test]
    fn the_physics_step_divides_the_control_period() {
        for (period, dt) in [(0.0025, 0.00125), (0.002, 0.001), (0.005, 0.00125), (0.001, 0.001), (0.01, 0.00125), (1.0 / 979.0, 1.0 / 979.0)] {
            let s = WorldSetup::step_for_period(period);
            assert!((s - dt).abs() < 1e-12, "{period} s: {s}");
            assert!(s <= WorldSetup::MAX_STEP_S + 1e-15);
            assert!(((period / s) - (period / s).round()).abs() < 1e-9, "{period} s: {} steps", period / s);
        }
        // a third of 3.33 ms: 1.11 ms
        assert!((WorldSetup::step_for_period(1.0 / 300.0) - 1.0 / 900.0).abs() < 1e-12);
        for bad in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            assert_eq!(WorldSetup::step_for_period(bad), WorldSetup::MAX_STEP_S);
        }
    }

    /// Arming a hard stop only once it is passed gives rapier's result bit
    /// for bit: a dropped robot whose joints are driven hard into their stops
    /// and out again, against the same robot with every stop always armed.
    #[test]
    fn arming_only_passed_stops_changes_nothing() {
        let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/quad_v2.urdf");
        let m = RobotModel::from_urdf_file(&p, "chassis", quad_kin::QUAD_V2_JOINTS).unwrap();
        // every joint inside its range at the start: only the drive takes them past a stop
        let q0: [[f64; JOINTS]; LEGS] = std::array::from_fn(|l| {
            std::array::from_fn(|j| {
                let lim = m.legs[l].chain.joints[j].limit;
                if lim.lower <= 0.0 && 0.0 <= lim.upper { 0.0 } else { 0.5 * (lim.lower + lim.upper) }
            })
        });
        let setup = WorldSetup { chassis_height: 0.35, initial_q: q0, ..Default::default() };
        let mut gated = RobotWorld::new(&m, &setup);
        let mut armed = RobotWorld::new(&m, &setup);
        armed.all_limits_armed = true;
        let mut past_a_stop = 0;
        for i in 0..1500 {
            // each joint pushed one way, then the other, then let go
            let s = match i / 500 {
                0 => 6.0,
                1 => -6.0,
                _ => 0.0,
            };
            let tau: [[f64; JOINTS]; LEGS] = std::array::from_fn(|l| std::array::from_fn(|j| if (l + j) % 2 == 0 { s } else { -s }));
            gated.step(&tau);
            armed.step(&tau);
            assert_eq!(gated.state(), armed.state(), "step {i}");
            let (q, _) = gated.joints();
            past_a_stop += gated.limits.iter().flatten().zip(q.iter().flatten()).filter(|(lim, q)| lim.is_some_and(|[lo, hi]| (**q as f32) < lo || (**q as f32) > hi)).count();
        }
        assert!(past_a_stop > 100, "the test must drive joints past their stops: {past_a_stop} joint-steps past one");
    }

    /// The slabs cover the square but the holes, exactly once.
    #[test]
    fn the_slabs_cover_the_ground_but_its_holes() {
        let hole = |c: [f64; 2], s: [f64; 2]| Some(Patch { center: c, size: s, height_m: -0.03 });
        let mut t = [None; MAX_PATCHES];
        t[0] = hole([0.5, 0.0], [0.2, 0.3]);
        t[1] = hole([0.55, 0.1], [0.2, 0.3]);
        t[2] = Some(Patch { center: [2.0, 0.0], size: [0.3, 1.0], height_m: 0.03 });
        let boxes = ground_boxes(&t);
        let slabs: Vec<_> = boxes.iter().filter(|(h, c)| (h[2] - 0.5).abs() < 1e-12 && (c[2] + 0.5).abs() < 1e-12).collect();
        let covered = |x: f64, y: f64| slabs.iter().filter(|(h, c)| (x - c[0]).abs() < h[0] && (y - c[1]).abs() < h[1]).count();
        let in_hole = |x: f64, y: f64| t.iter().flatten().filter(|p| p.height_m < 0.0).any(|p| (x - p.center[0]).abs() < 0.5 * p.size[0] && (y - p.center[1]).abs() < 0.5 * p.size[1]);
        for i in 0..80 {
            for j in 0..80 {
                let (x, y) = (0.2 + 0.01 * i as f64 + 0.0013, -0.4 + 0.01 * j as f64 + 0.0017);
                assert_eq!(covered(x, y), if in_hole(x, y) { 0 } else { 1 }, "at ({x}, {y})");
            }
        }
        assert_eq!(covered(-99.9, 99.9), 1);
        let area: f64 = slabs.iter().map(|(h, _)| 4.0 * h[0] * h[1]).sum();
        // the union of the two holes: 0.06 + 0.06 − their 0.15 × 0.2 overlap
        assert!((area - (200.0 * 200.0 - (0.06 + 0.06 - 0.03))).abs() < 1e-6, "{area}");
        // two floors and the block
        assert_eq!(boxes.len(), slabs.len() + 3);
    }
}
