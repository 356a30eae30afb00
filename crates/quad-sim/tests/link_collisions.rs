//! The legs' links collide (the URDF's collision cylinders, as capsules): a
//! robot dropped on its knees rests on them, and a leg rolled under the body
//! stops at the body — where the geometry says, not at the joints' stops.
//! Before the links had colliders the knees passed through the ground and the
//! legs through the chassis; a controller folding a leg wrongly looked fine.

use nalgebra::Vector3;
use quad_kin::{QUAD_V2_JOINTS, RobotModel, Se3};
use quad_sim::world::{JOINTS, LEGS, RobotWorld, WorldSetup};

fn model() -> RobotModel {
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/quad_v2.urdf");
    RobotModel::from_urdf_file(&p, "chassis", QUAD_V2_JOINTS).unwrap()
}

/// The frame of link `k` of leg `l` (the child of joint k) in the chassis frame.
fn link_frame(m: &RobotModel, l: usize, q: &[f64; JOINTS], k: usize) -> Se3 {
    let mut t = Se3::IDENTITY;
    for (j, &qj) in m.legs[l].chain.joints.iter().zip(q).take(k + 1) {
        t = t.compose(&j.transform(qj));
    }
    t
}

/// The lowest point (chassis frame z) of leg `l`'s link capsules and of its foot.
fn lowest(m: &RobotModel, l: usize, q: &[f64; JOINTS]) -> (f64, f64) {
    let chain = &m.legs[l].chain;
    let mut links = f64::INFINITY;
    for (k, cyls) in chain.cylinders.iter().enumerate() {
        let t = link_frame(m, l, q, k);
        for c in cyls {
            let half = 0.5 * c.length_m - c.radius_m;
            for s in [-half, half] {
                let p = t.transform_point(&c.pose.transform_point(&Vector3::new(0.0, 0.0, s)));
                links = links.min(p.z - c.radius_m);
            }
        }
    }
    let foot = link_frame(m, l, q, JOINTS - 1).compose(&chain.tip_offset).trans.z - m.legs[l].foot_radius;
    (links, foot)
}

/// A kneeling pose per leg: shoulder level, the knee folded to its stop and
/// the upper leg turned so that the knee hangs lowest, well below the foot.
fn kneeling(m: &RobotModel) -> [[f64; JOINTS]; LEGS] {
    std::array::from_fn(|l| {
        let lim = &m.legs[l].chain.joints;
        // the folded stop: the one nearer zero (the left legs' knees turn the other way)
        let (lo, hi) = (lim[2].limit.lower, lim[2].limit.upper);
        let knee = if lo.abs() < hi.abs() { lo } else { hi };
        let mut best = ([0.0, 0.0, knee], f64::NEG_INFINITY);
        for i in 0..=200 {
            let u = lim[1].limit.lower + (lim[1].limit.upper - lim[1].limit.lower) * i as f64 / 200.0;
            let q = [0.0, u, knee];
            let (links, foot) = lowest(m, l, &q);
            // the knee far below the foot, and below the belly
            if foot - links > best.1 {
                best = (q, foot - links);
            }
        }
        assert!(best.1 > 0.05, "leg {l}: no pose puts the knee 5 cm below the foot");
        best.0
    })
}

/// Dropped with its joints locked in a kneeling pose, the robot comes to rest
/// on its knees at the height the capsules give — its feet and belly in the air.
#[test]
fn a_kneeling_robot_rests_on_its_knees() {
    let m = model();
    let q = kneeling(&m);
    let knee_low = (0..LEGS).map(|l| lowest(&m, l, &q[l]).0).fold(f64::INFINITY, f64::min);
    let rest = -knee_low;
    let belly = m.chassis_box.as_ref().map(|(s, at)| s[2] / 2.0 - at.trans.z).unwrap();
    assert!(rest > belly + 0.03, "the kneeling pose must hold the belly 3 cm up: knees at {rest:.3} m, belly {belly:.3} m");
    let mut w = RobotWorld::new(&m, &WorldSetup { chassis_height: rest + 0.02, initial_q: q, ..Default::default() });
    for l in 0..LEGS {
        for j in 0..JOINTS {
            w.set_stuck(l, j, true);
        }
    }
    for _ in 0..1500 {
        w.step(&[[0.0; JOINTS]; LEGS]);
    }
    let s = w.state();
    let h = s.chassis_position.z;
    assert!((h - rest).abs() < 0.01, "rests at {h:.4} m; on its knees it would be at {rest:.4} m (belly {belly:.3} m)");
    assert!(s.link_contact.iter().all(|&c| c), "every leg kneels on a link: {:?}", s.link_contact);
    assert!(!s.chassis_contact, "the belly is off the ground");
    assert!(s.feet.iter().all(|f| !f.in_contact), "the feet are in the air: {:?}", s.feet);
    assert!(s.chassis_velocity_small(), "at rest: {:?} m/s", s.chassis_linvel);
}

trait AtRest {
    fn chassis_velocity_small(&self) -> bool;
}
impl AtRest for quad_sim::world::RobotState {
    fn chassis_velocity_small(&self) -> bool {
        self.chassis_linvel.norm() < 0.01
    }
}

/// On the stand, a hanging leg rolled inwards by its shoulder swings under the
/// body and stops against it, short of the shoulder's stop, where the leg's
/// capsules meet the chassis box (or the other leg).
#[test]
fn a_leg_rolled_under_the_body_stops_at_it() {
    let m = model();
    // every leg hanging straight down from its shoulder
    let q: [[f64; JOINTS]; LEGS] = std::array::from_fn(|l| {
        let q = m.legs[l].ik(&Vector3::new(0.0, 0.0, -0.28)).unwrap();
        [q.x, q.y, q.z]
    });
    let l = 0;
    let shoulder = &m.legs[l].chain.joints[0];
    // the direction of the shoulder that brings the foot towards the body's centre line
    let foot_y = |qs: f64| link_frame(&m, l, &[qs, q[l][1], q[l][2]], JOINTS - 1).compose(&m.legs[l].chain.tip_offset).trans.y.abs();
    let inwards = if foot_y(q[l][0] + 0.1) < foot_y(q[l][0]) { 1.0 } else { -1.0 };
    let stop = if inwards > 0.0 { shoulder.limit.upper } else { shoulder.limit.lower };
    let mut w = RobotWorld::new(&m, &WorldSetup { on_stand: true, chassis_height: 0.6, initial_q: q, ..Default::default() });
    w.set_stuck(l, 1, true);
    w.set_stuck(l, 2, true);
    for other in 1..LEGS {
        for j in 0..JOINTS {
            w.set_stuck(other, j, true);
        }
    }
    let mut tau = [[0.0; JOINTS]; LEGS];
    tau[l][0] = 4.0 * inwards;
    for _ in 0..2000 {
        w.step(&tau);
    }
    let s = w.state();
    let reached = s.q[l][0];
    assert!((stop - reached) * inwards > 0.2, "the shoulder reached {reached:.3} rad; its stop is at {stop:.3} rad: the leg must stop at the body well before");
    assert!(s.link_contact[l], "the rolled leg touches the body");
    assert!(s.qd[l][0].abs() < 0.05, "held there: {:.3} rad/s", s.qd[l][0]);
}
