//! Serial chains read from a URDF: the joints between a root link and a tip
//! link, with their fixed transforms, axes, limits and the spatial inertia each
//! moving link carries (fixed children merged in, as a physical body would be).
//!
//! Frames: every moving link's frame is its URDF joint frame (the child link
//! frame), so each joint's screw axis in its own link frame is `[axis; 0]`
//! (revolute) or `[0; axis]` (prismatic), constant — the `A_i` of Eq. 6.

use nalgebra::{Matrix3, Vector3};

use crate::spatial::{Se3, SpatialInertia, Twist, stack};

/// Joint kinds a chain may contain (fixed joints are folded away).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JointKind {
    Revolute,
    Prismatic,
}

/// Position, velocity and effort limits of one joint (SI: rad or m, rad/s or m/s, N·m or N).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointLimit {
    pub lower: f64,
    pub upper: f64,
    pub velocity: f64,
    pub effort: f64,
}

/// One moving joint of a chain.
#[derive(Debug, Clone, PartialEq)]
pub struct ChainJoint {
    pub name: String,
    pub kind: JointKind,
    /// Previous moving link's frame (or the root) → this joint's frame at q = 0.
    pub origin: Se3,
    /// Unit axis in this joint's frame.
    pub axis: Vector3<f64>,
    pub limit: JointLimit,
    /// Whether `origin` rotates (false saves a matrix product per transform).
    pub origin_rotates: bool,
}

impl ChainJoint {
    /// The screw axis `A_i` in this joint's own frame.
    #[inline]
    pub fn screw(&self) -> Twist {
        match self.kind {
            JointKind::Revolute => stack(&self.axis, &Vector3::zeros()),
            JointKind::Prismatic => stack(&Vector3::zeros(), &self.axis),
        }
    }
    /// `T_{i-1,i}(q) = origin · exp([A_i] q)`.
    #[inline]
    pub fn transform(&self, q: f64) -> Se3 {
        match self.kind {
            JointKind::Revolute => {
                let r = rotation_about(&self.axis, q);
                Se3 { rot: if self.origin_rotates { self.origin.rot * r } else { r }, trans: self.origin.trans }
            }
            JointKind::Prismatic => Se3 { rot: self.origin.rot, trans: self.origin.trans + self.origin.rot * (self.axis * q) },
        }
    }
}

/// Rotation by `angle` about unit `axis`: Rodrigues, `R = c I + s [a] + (1 − c) a aᵀ`.
#[inline]
pub fn rotation_about(axis: &Vector3<f64>, angle: f64) -> Matrix3<f64> {
    let (s, c) = angle.sin_cos();
    let k = 1.0 - c;
    let (x, y, z) = (axis.x, axis.y, axis.z);
    Matrix3::new(c + k * x * x, k * x * y - s * z, k * x * z + s * y, k * x * y + s * z, c + k * y * y, k * y * z - s * x, k * x * z - s * y, k * y * z + s * x, c + k * z * z)
}

/// Why a chain could not be read.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ChainError {
    #[error("no link `{0}` in the URDF")]
    NoSuchLink(String),
    #[error("link `{tip}` is not below link `{root}` in the URDF's tree")]
    NotAChain { root: String, tip: String },
    #[error("joint `{joint}`: {kind} joints are not supported in a serial chain")]
    UnsupportedJoint { joint: String, kind: String },
    #[error("joint `{joint}`: axis {axis:?} is not a usable direction")]
    BadAxis { joint: String, axis: [f64; 3] },
    #[error("link `{link}`: {problem}")]
    BadInertia { link: String, problem: String },
    #[error("joint `{joint}`: limits [{lower}, {upper}] are not an interval")]
    BadLimits { joint: String, lower: f64, upper: f64 },
    #[error("chain from `{root}` to `{tip}` has no moving joint")]
    NoJoints { root: String, tip: String },
    #[error("link `{link}` is its own ancestor: the URDF's joints form a cycle, not a tree")]
    Cycle { link: String },
    #[error("link `{link}`: {problem}")]
    BadGeometry { link: String, problem: String },
}

/// A serial chain root → tip.
#[derive(Debug, Clone, PartialEq)]
pub struct SerialChain {
    pub root: String,
    pub tip: String,
    pub joints: Vec<ChainJoint>,
    /// `inertias[i]`: link i (the child of joint i) and what is rigidly fixed to it, in link i's frame.
    pub inertias: Vec<SpatialInertia>,
    /// Last moving link's frame → tip link's frame.
    pub tip_offset: Se3,
    /// `cylinders[i]`: link i's own collision cylinders (the URDF's `<collision>`
    /// cylinders of the child of joint i), in link i's frame.
    pub cylinders: Vec<Vec<CollisionCylinder>>,
}

/// A URDF collision cylinder: its axis is `pose`'s z axis, centred at `pose`'s origin.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CollisionCylinder {
    pub radius_m: f64,
    pub length_m: f64,
    pub pose: Se3,
}

/// A link's collision cylinders, checked to be real (finite, positive) solids.
fn link_cylinders(link: &urdf_rs::Link) -> Result<Vec<CollisionCylinder>, ChainError> {
    let mut out = Vec::new();
    for c in &link.collision {
        if let urdf_rs::Geometry::Cylinder { radius, length } = c.geometry {
            if !(radius.is_finite() && radius > 0.0 && length.is_finite() && length > 0.0) {
                return Err(ChainError::BadGeometry { link: link.name.clone(), problem: format!("collision cylinder of radius {radius} m and length {length} m") });
            }
            out.push(CollisionCylinder { radius_m: radius, length_m: length, pose: Se3::from_xyz_rpy(c.origin.xyz.0, c.origin.rpy.0) });
        }
    }
    Ok(out)
}

/// A link's inertia, checked to be a physical body (mass ≥ 0, inertia positive
/// semidefinite and obeying the triangle inequalities).
pub fn link_inertia(link: &urdf_rs::Link) -> Result<SpatialInertia, ChainError> {
    let i = &link.inertial;
    let o = Se3::from_xyz_rpy(i.origin.xyz.0, i.origin.rpy.0);
    let t = &i.inertia;
    let m = i.mass.value;
    let inertia = Matrix3::new(t.ixx, t.ixy, t.ixz, t.ixy, t.iyy, t.iyz, t.ixz, t.iyz, t.izz);
    let bad = |problem: String| ChainError::BadInertia { link: link.name.clone(), problem };
    if !(m.is_finite() && m >= 0.0) {
        return Err(bad(format!("mass {m} kg")));
    }
    if inertia.iter().any(|v| !v.is_finite()) {
        return Err(bad("inertia has a non-finite entry".into()));
    }
    // physically valid: positive semidefinite and triangle inequalities on the principal moments
    let eig = inertia.symmetric_eigenvalues();
    let (a, b, c) = (eig[0], eig[1], eig[2]);
    let tol = 1e-12 + 1e-9 * (a.abs() + b.abs() + c.abs());
    if a < -tol || b < -tol || c < -tol || a + b < c - tol || b + c < a - tol || a + c < b - tol {
        return Err(bad(format!("inertia with principal moments ({a:.3e}, {b:.3e}, {c:.3e}) kg·m² is not a physical body")));
    }
    Ok(SpatialInertia { mass: m, com: o.trans, inertia_com: o.rot * inertia * o.rot.transpose() })
}

impl SerialChain {
    /// Reads the chain from `root` down to `tip` in a URDF.
    pub fn from_urdf(robot: &urdf_rs::Robot, root: &str, tip: &str) -> Result<Self, ChainError> {
        let link = |name: &str| robot.links.iter().find(|l| l.name == name).ok_or_else(|| ChainError::NoSuchLink(name.to_string()));
        link(root)?;
        link(tip)?;
        // Walk up from the tip to the root.
        let mut path: Vec<&urdf_rs::Joint> = Vec::new();
        let mut cur = tip.to_string();
        while cur != root {
            let Some(j) = robot.joints.iter().find(|j| j.child.link == cur) else {
                return Err(ChainError::NotAChain { root: root.into(), tip: tip.into() });
            };
            // a tree's path is at most one joint per joint: more is a cycle
            if path.len() >= robot.joints.len() || path.iter().any(|p| p.child.link == j.parent.link) {
                return Err(ChainError::Cycle { link: j.parent.link.clone() });
            }
            path.push(j);
            cur = j.parent.link.clone();
        }
        path.reverse();

        // A link and everything rigidly fixed below it, except `exclude` (the path's next link).
        // (`depth` bounds the recursion: deeper than the number of links is a cycle)
        fn body_of(robot: &urdf_rs::Robot, name: &str, exclude: Option<&str>, depth: usize) -> Result<SpatialInertia, ChainError> {
            if depth > robot.links.len() {
                return Err(ChainError::Cycle { link: name.into() });
            }
            let l = robot.links.iter().find(|l| l.name == name).ok_or_else(|| ChainError::NoSuchLink(name.into()))?;
            let mut g = link_inertia(l)?;
            for j in robot.joints.iter().filter(|j| j.parent.link == name && matches!(j.joint_type, urdf_rs::JointType::Fixed)) {
                if Some(j.child.link.as_str()) != exclude {
                    let t = Se3::from_xyz_rpy(j.origin.xyz.0, j.origin.rpy.0);
                    g = g.merged(&body_of(robot, &j.child.link, None, depth + 1)?.transformed(&t));
                }
            }
            Ok(g)
        }

        let mut joints: Vec<ChainJoint> = Vec::new();
        let mut inertias: Vec<SpatialInertia> = Vec::new();
        let mut cylinders: Vec<Vec<CollisionCylinder>> = Vec::new();
        // fixed transforms since the last moving link's frame (or the root)
        let mut pending = Se3::IDENTITY;
        for (k, j) in path.iter().enumerate() {
            let t = Se3::from_xyz_rpy(j.origin.xyz.0, j.origin.rpy.0);
            let next_on_path = path.get(k + 1).map(|n| n.child.link.as_str());
            match j.joint_type {
                urdf_rs::JointType::Fixed => {
                    pending = pending.compose(&t);
                    // mass fixed to a moving link moves with it; mass fixed to the root does not matter
                    if let Some(last) = inertias.last_mut() {
                        *last = last.merged(&body_of(robot, &j.child.link, next_on_path, 0)?.transformed(&pending));
                    }
                }
                urdf_rs::JointType::Revolute | urdf_rs::JointType::Continuous | urdf_rs::JointType::Prismatic => {
                    let axis = Vector3::from(j.axis.xyz.0);
                    let n = axis.norm();
                    if !(n.is_finite() && n > 1e-9) {
                        return Err(ChainError::BadAxis { joint: j.name.clone(), axis: j.axis.xyz.0 });
                    }
                    let continuous = matches!(j.joint_type, urdf_rs::JointType::Continuous);
                    let (lower, upper) = if continuous { (f64::NEG_INFINITY, f64::INFINITY) } else { (j.limit.lower, j.limit.upper) };
                    if lower.is_nan() || upper.is_nan() || lower > upper {
                        return Err(ChainError::BadLimits { joint: j.name.clone(), lower, upper });
                    }
                    let fmax = |v: f64| if v > 0.0 && v.is_finite() { v } else { f64::INFINITY };
                    let origin = pending.compose(&t);
                    joints.push(ChainJoint {
                        origin_rotates: (origin.rot - Matrix3::identity()).abs().max() > 0.0,
                        name: j.name.clone(),
                        kind: if matches!(j.joint_type, urdf_rs::JointType::Prismatic) { JointKind::Prismatic } else { JointKind::Revolute },
                        origin,
                        axis: axis / n,
                        limit: JointLimit { lower, upper, velocity: fmax(j.limit.velocity), effort: fmax(j.limit.effort) },
                    });
                    pending = Se3::IDENTITY;
                    inertias.push(body_of(robot, &j.child.link, next_on_path, 0)?);
                    cylinders.push(link_cylinders(link(&j.child.link)?)?);
                }
                ref other => return Err(ChainError::UnsupportedJoint { joint: j.name.clone(), kind: format!("{other:?}").to_lowercase() }),
            }
        }
        if joints.is_empty() {
            return Err(ChainError::NoJoints { root: root.into(), tip: tip.into() });
        }
        Ok(SerialChain { root: root.into(), tip: tip.into(), joints, inertias, tip_offset: pending, cylinders })
    }

    pub fn dof(&self) -> usize {
        self.joints.len()
    }

    /// Forward kinematics: `T_root,tip(q)`. `q.len()` must equal `dof()`.
    pub fn tip_pose(&self, q: &[f64]) -> Se3 {
        debug_assert_eq!(q.len(), self.dof());
        let mut t = Se3::IDENTITY;
        for (j, &qi) in self.joints.iter().zip(q) {
            t = t.compose(&j.transform(qi));
        }
        t.compose(&self.tip_offset)
    }

    /// Position of a point fixed in the tip frame and its linear-velocity
    /// Jacobian (root frame), written into `columns` (one per joint). No allocation.
    pub fn point_jacobian(&self, q: &[f64], point_in_tip: &Vector3<f64>, columns: &mut [Vector3<f64>]) -> Vector3<f64> {
        debug_assert_eq!(columns.len(), self.dof());
        // first pass: joint frames in the root; store axis (root) in columns, origin positions reuse a second pass
        let p = self.tip_pose(q).transform_point(point_in_tip);
        let mut t = Se3::IDENTITY;
        for ((j, &qi), col) in self.joints.iter().zip(q).zip(columns.iter_mut()) {
            t = t.compose(&j.transform(qi));
            let axis = t.rot * j.axis;
            *col = match j.kind {
                JointKind::Revolute => axis.cross(&(p - t.trans)),
                JointKind::Prismatic => axis,
            };
        }
        p
    }

    /// Space-frame Jacobian (MR's JacobianSpace, `[ω; v]` rows) into `columns`.
    pub fn space_jacobian(&self, q: &[f64], columns: &mut [Twist]) {
        let mut t = Se3::IDENTITY;
        for ((j, &qi), col) in self.joints.iter().zip(q).zip(columns.iter_mut()) {
            t = t.compose(&j.transform(qi));
            *col = t.act_twist(&j.screw());
        }
    }

    /// Total mass of the moving links, kg.
    pub fn mass(&self) -> f64 {
        self.inertias.iter().map(|g| g.mass).sum()
    }
}
