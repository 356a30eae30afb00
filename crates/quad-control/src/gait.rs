//! Gaits: where each foot is, and whether it bears weight, cycle by cycle,
//! for a commanded chassis twist (vx, vy in the chassis frame, yaw rate).
//!
//! The planner works in the ground frame the robot stood up in: the chassis'
//! horizontal position and heading advance at the (rate-limited) commanded
//! velocity; a foot in stance stays where it landed; a foot in swing flies
//! from where it lifted off to its touchdown point along a path smooth in
//! position and velocity at both ends (horizontal: a quintic in time; height:
//! `h·64·τ³(1−τ)³`, zero rate at lift-off and touchdown, peak `h` mid-swing).
//!
//! **Foot placement** (Raibert): a foot lands at its hip's neutral point as
//! predicted for the touchdown time, plus half the stance time × the hip's
//! commanded velocity (the chassis' plus the yaw rate's at that hip), plus
//! `placement_gain_s` × (measured − commanded velocity); never more than
//! `max_step_m` from the neutral point. The target is recomputed every
//! cycle of the swing, so a changing command bends the swing smoothly.
//!
//! **Trot**: diagonal pairs alternate, each swinging `trot_swing_s` out of a
//! cycle of `trot_swing_s + trot_stance_s`. **Crawl** (static): one leg at a
//! time; before each swing the chassis shifts (a quintic over `crawl_shift_s`,
//! its acceleration in the body's feed-forward) so that the centre of mass stays
//! `crawl_margin_m` inside the other three feet's triangle for the whole swing:
//! the body walks on through it, so the path from lift-off to touchdown is kept
//! inside (both its ends are; the triangle is convex). Which leg steps next is
//! chosen by the stability margins: of the legs but the last one, the one whose
//! lifting leaves that path the largest margin in the remaining triangle, plus
//! how far that foot lags behind its touchdown point (a lagging foot needs the
//! step most); on flat ground this picks the lateral sequence (LH, LF, RH, RF).
//! While a foot probes for the ground the crawl's body waits (the path assumed
//! it down on time). A crawl stops by crawling: the feet step home one by one.
//!
//! **Footfall heights** lie on the plane the four footholds span, when they do
//! (a slope is planned on, not probed for at every step); otherwise at the
//! height the robot stood up on.
//!
//! **Touchdown** is sensed, not assumed. The servos' position loops feel what
//! the plan did not expect ([`FootSense`]: the force on the sole beyond the
//! plan's, and its height as the legs measure it from the stance feet). Past
//! `touchdown_sense_from` of its swing, a foot whose vertical force exceeds
//! `touchdown_force_n`, and that has stopped going down, has landed early (a
//! step up), where it is. A foot that
//! reaches its planned footfall stands there, loaded, and is checked for
//! `touchdown_verify_s`: measured higher than planned (it landed on something
//! and the path went on into it: the servos push beyond the plan) it stands
//! where it is; carrying less than `touchdown_force_n` and not measured at
//! its footfall (a hole, a step down, an edge it slid off) it is unloaded and goes on down at
//! `probe_speed_mps`, at most `probe_depth_m`, until it feels the ground (late).
//! A settled footfall carrying its load also takes the horizontal position the
//! settled feet measure it at, where any are (the crawl's three; a trot's pair
//! lands as the other lifts, so it has none): the servos' lag lands a foot a
//! centimetre or two off its path, and four feet planned where they are not
//! strain the legs against each other. A foot always stands where it was found, so the body math carries the robot
//! on the ground there is. A probing foot keeps the next pair (trot) or the
//! next swing (crawl) waiting; in the shipped trot a pair lands as the other
//! lifts, so a foot found over a hole probes while the other pair is in the air.
//!
//! **Neutral points** are where the feet stood when the walk began; trotting,
//! they move together half-way to having their centroid under the centre of
//! mass (the diagonal support lines then cross nearer under it).
//!
//! A `stop` brings the velocity to zero at the configured deceleration and
//! steps on until every foot is within `stop_tolerance_m` of its neutral
//! point, or stands where a footfall planned there (at zero velocity) found the
//! ground; the planner then says it is done, with all four feet down.

use nalgebra::{Vector2, Vector3};
use quad_config::{LEGS, Walk};
use quad_kin::chassis::FootWorld;

use crate::io::Gait;

/// A swinging foot.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Swing {
    from: Vector3<f64>,
    elapsed: f64,
    duration: f64,
    /// Where the foot was sent last cycle (ground frame).
    last: Vector3<f64>,
    /// Probing: going straight down from here, feeling for the ground; how far so far, m.
    probe: Option<Vector3<f64>>,
    probe_m: f64,
}

/// What the servos tell of a foot this cycle (touchdown sensing).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FootSense {
    /// Vertical force on the sole beyond the plan's, N (NaN: unknown, nothing sensed).
    pub force_z_n: f64,
    /// The whole vertical force on it: the plan's share of the weight and the above, N.
    pub load_z_n: f64,
    /// The sole's height in the ground frame as the legs measure it from the
    /// settled stance feet, or (none settled) from the chassis as sent (NaN: unknown), m.
    pub height_m: f64,
    /// The sole's vertical velocity, world frame (NaN: unknown), m/s.
    pub velocity_z_mps: f64,
    /// Where the sole is horizontally, measured from settled feet (NaN: none settled), ground frame.
    pub xy: Vector2<f64>,
}

impl Default for FootSense {
    fn default() -> Self {
        FootSense { force_z_n: f64::NAN, load_z_n: f64::NAN, height_m: f64::NAN, velocity_z_mps: f64::NAN, xy: Vector2::repeat(f64::NAN) }
    }
}

/// A swinging foot whose force says touchdown must also have stopped going
/// down (slower than this, m/s): a foot the servos' lag still carries down
/// feels the same force in the air.
const LANDED_MAX_DESCENT_MPS: f64 = 0.1;

/// A foot put down is judged to carry its load (or not) this long after, s:
/// the servos take a few cycles to build it.
const LOAD_BUILD_S: f64 = 0.03;

/// The steepest ground the footholds' plane is believed to have (tan 20°).
const MAX_GROUND_SLOPE: f64 = 0.364;

/// Footholds off their least-squares plane by more than this (rms), m, span no slope.
const GROUND_PLANE_FIT_M: f64 = 0.005;

/// How much of the way from under the feet' centroid to under the centre of
/// mass a trot's neutral points move (1: all the way; measured: a forward trot
/// then starts slow, 0.21 of 0.3 m/s over its first 3 s, a backward one fast).
const TROT_CENTRING: f64 = 0.5;

/// The share of `max_step_m` a crawl's speed limit gives its steps (the rest is its body shift's).
const CRAWL_STEP_SHARE: f64 = 0.75;

/// The crawl's body pauses (and resumes) over this long, s, while a foot probes for the ground.
const CRAWL_HOLD_S: f64 = 0.1;

/// The crawl's schedule: shifting the body before `leg` swings, or swinging it.
#[derive(Debug, Clone, Copy, PartialEq)]
enum CrawlStep {
    Shift { leg: usize, elapsed: f64, from: Vector2<f64>, to: Vector2<f64> },
    Swing { leg: usize },
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Planner {
    p: Walk,
    gait: Gait,
    /// A gait asked for: taken when all four feet are down, once the old gait
    /// has walked a whole cycle at the new command (its feet then stand where
    /// the new gait's would).
    next_gait: Option<Gait>,
    /// Time walked at the new command since the gait was asked for, s.
    switch_walked_s: f64,
    /// The trot's clock: a fraction of its cycle.
    phase: f64,
    crawl: CrawlStep,
    last_crawl_leg: Option<usize>,
    /// Chassis origin (x, y) and heading in the ground frame (the crawl's shift excluded).
    pub xy: Vector2<f64>,
    pub heading: f64,
    /// The crawl's body shift, ground frame.
    shift: Vector2<f64>,
    /// Stopped with the feet home: the shift it is going back from, and for how long, s.
    shift_home: Option<(Vector2<f64>, f64)>,
    /// The rate-limited velocity (vx, vy in the chassis frame, yaw rate), and its target.
    pub velocity: [f64; 3],
    target: [f64; 3],
    /// How much of the velocity the body moves at: 1, or less while the crawl waits for a probing foot.
    pace: f64,
    /// The crawl's body shift's acceleration this cycle, ground frame, m/s².
    shift_accel: Vector2<f64>,
    /// The body's velocity last cycle (world axes, the shift's excluded), m/s.
    last_vw: Vector2<f64>,
    /// A turn added to the commanded yaw rate (the owner's heading hold), rad/s.
    pub steer_rad_s: f64,
    /// The heading the commanded yaw rate alone has walked (`heading` less the steering), rad.
    pub heading_commanded: f64,
    stopping: bool,
    feet: [Vector3<f64>; LEGS],
    /// Each foot's neutral point: relative to the chassis origin, in the heading frame.
    neutral: [Vector3<f64>; LEGS],
    /// Trotting, the neutral points are moved by this (heading frame), m.
    trot_offset: Vector2<f64>,
    swing: [Option<Swing>; LEGS],
    /// A foot that reached its planned footfall: time left to check that the ground is there, s.
    verify_s: [f64; LEGS],
    /// Stopping: the foot's last footfall was planned at its neutral point (it
    /// stands where it was found, which the servos' lag may put a centimetre or
    /// two off: stepping again would land it there again).
    landed_home: [bool; LEGS],
    /// Diagonal pairs (trot): the legs with `pair[l] == 0` swing first.
    pair: [u8; LEGS],
    /// A pair whose turn came while the other was still in the air.
    pending: [bool; 2],
    /// The trot's first cycle: the first pair lifts at once.
    fresh: bool,
    pub lift_offs: u64,
    /// Touchdowns sensed above / below the planned footfall by more than `touchdown_tolerance_m`.
    pub touchdowns_early: u64,
    pub touchdowns_late: u64,
    /// Probes that reached `probe_depth_m` and found no ground (the foot stands there, carrying nothing).
    pub ground_not_found: u64,
}

/// One cycle's plan.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GaitOut {
    /// Chassis origin (x, y) and heading in the ground frame, the crawl's shift included.
    pub xy: Vector2<f64>,
    pub heading: f64,
    /// World-axis velocity of the chassis origin (x, y) and the yaw rate.
    pub velocity_world: [f64; 3],
    /// World-axis acceleration of the chassis origin (x, y): the velocity's ramp
    /// and the crawl's shift (the stance feet must push the body through it), m/s².
    pub accel_world: [f64; 2],
    pub feet: [FootWorld; LEGS],
    /// A stop asked for is complete: every foot down at its neutral point.
    pub done: bool,
    /// How much higher than where the robot stood up the feet stand (their mean,
    /// each foot where it last landed), m: the ground the body should follow.
    pub ground_z_m: f64,
}

fn rot2(a: f64) -> nalgebra::Matrix2<f64> {
    nalgebra::Matrix2::new(a.cos(), -a.sin(), a.sin(), a.cos())
}

fn towards(x: f64, goal: f64, step: f64) -> f64 {
    if (goal - x).abs() <= step { goal } else { x + step * (goal - x).signum() }
}

/// The quintic 0 → 1 over τ ∈ [0, 1] and its rate (per unit τ).
fn quintic(t: f64) -> (f64, f64) {
    let t = t.clamp(0.0, 1.0);
    (t * t * t * (10.0 - 15.0 * t + 6.0 * t * t), 30.0 * t * t * (1.0 - t) * (1.0 - t))
}

/// A swinging foot's position, velocity and acceleration at `tau` ∈ [0, 1] of
/// a swing of `duration` s from `from` to `to` peaking `height` above the
/// straight line (the acceleration goes into the legs' feed-forward, so the
/// servos' position loops feel only what the plan did not expect: touchdown).
pub fn swing_point(from: Vector3<f64>, to: Vector3<f64>, tau: f64, height: f64, duration: f64) -> (Vector3<f64>, Vector3<f64>, Vector3<f64>) {
    let t = tau.clamp(0.0, 1.0);
    let (k, kd) = quintic(t);
    let kdd = 60.0 * t - 180.0 * t * t + 120.0 * t * t * t;
    let u = t * (1.0 - t);
    let lift = height * 64.0 * u.powi(3);
    let lift_d = height * 192.0 * u * u * (1.0 - 2.0 * t);
    let lift_dd = height * 384.0 * u * ((1.0 - 2.0 * t).powi(2) - u);
    let d = to - from;
    (from + k * d + Vector3::new(0.0, 0.0, lift), (kd * d + Vector3::new(0.0, 0.0, lift_d)) / duration, (kdd * d + Vector3::new(0.0, 0.0, lift_dd)) / (duration * duration))
}

/// Distance from `p` to the nearest edge of triangle `t` (negative outside).
fn triangle_margin(p: Vector2<f64>, t: [Vector2<f64>; 3]) -> f64 {
    let area2 = (t[1] - t[0]).perp(&(t[2] - t[0]));
    let s = area2.signum();
    (0..3)
        .map(|k| {
            let (a, b) = (t[k], t[(k + 1) % 3]);
            let e = b - a;
            let n = e.norm();
            if n < 1e-9 { f64::NEG_INFINITY } else { s * e.perp(&(p - a)) / n }
        })
        .fold(f64::INFINITY, f64::min)
}

/// The least-squares plane z = mean.z + grad·(xy − mean.xy) through `feet`
/// (less `skip`): its mean point, gradient and rms residual; None for points in a line.
fn plane_fit(feet: &[Vector3<f64>; LEGS], skip: Option<usize>) -> Option<(Vector3<f64>, Vector2<f64>, f64)> {
    let used = || (0..LEGS).filter(move |&l| Some(l) != skip).map(|l| feet[l]);
    let n = used().count() as f64;
    let mean = used().sum::<Vector3<f64>>() / n;
    let (mut a, mut b) = (nalgebra::Matrix2::zeros(), Vector2::zeros());
    for f in used() {
        let d = f - mean;
        a += d.xy() * d.xy().transpose();
        b += d.xy() * d.z;
    }
    let grad = a.try_inverse().filter(|_| a.determinant() > 1e-6).map(|i| i * b)?;
    let rms = (used().map(|f| (f.z - mean.z - grad.dot(&(f.xy() - mean.xy()))).powi(2)).sum::<f64>() / n).sqrt();
    Some((mean, grad, rms))
}

impl Planner {
    /// Starts from standing: the feet where they are (ground frame), the chassis
    /// at `xy` with `heading`; neutral points are where the feet stand now.
    pub fn new(p: Walk, gait: Gait, feet: [Vector3<f64>; LEGS], xy: Vector2<f64>, heading: f64) -> Planner {
        let back = rot2(-heading);
        let neutral = feet.map(|f| {
            let h = back * (f.xy() - xy);
            Vector3::new(h.x, h.y, f.z)
        });
        // diagonal pairs: a leg and the one across both axes from it
        let mut pair = [1u8; LEGS];
        pair[0] = 0;
        if let Some(d) = (1..LEGS).find(|&l| neutral[l].x.signum() != neutral[0].x.signum() && neutral[l].y.signum() != neutral[0].y.signum()) {
            pair[d] = 0;
        }
        Planner {
            p,
            gait,
            next_gait: None,
            switch_walked_s: 0.0,
            phase: 0.0,
            crawl: CrawlStep::Swing { leg: usize::MAX },
            last_crawl_leg: None,
            xy,
            heading,
            shift: Vector2::zeros(),
            shift_home: None,
            velocity: [0.0; 3],
            target: [0.0; 3],
            pace: 1.0,
            steer_rad_s: 0.0,
            shift_accel: Vector2::zeros(),
            last_vw: Vector2::zeros(),
            heading_commanded: heading,
            stopping: false,
            feet,
            neutral,
            trot_offset: Vector2::zeros(),
            swing: [None; LEGS],
            verify_s: [0.0; LEGS],
            landed_home: [false; LEGS],
            pair,
            pending: [false; 2],
            fresh: true,
            lift_offs: 0,
            touchdowns_early: 0,
            touchdowns_late: 0,
            ground_not_found: 0,
        }
    }

    /// Trotting, the neutral points move (all together) so that their centroid
    /// lies under `com`, the centre of mass relative to the chassis origin in the
    /// heading frame: a trot's diagonal support lines cross under it, so no
    /// stance tips the body towards where the centre of mass overhangs (the
    /// resting footprint the stand-up keeps lies behind the hips; on it a trot
    /// drifted forward, +0.07 m/s walking sideways). The feet walk there in their
    /// first steps. A crawl keeps them (its shifts carry the centre of mass over
    /// each support triangle; moved, its shifted body left a foot out of reach).
    pub fn centre_neutral_on(&mut self, com: Vector2<f64>) {
        if !com.iter().all(|v| v.is_finite()) {
            return;
        }
        let centroid = self.neutral.iter().map(|n| n.xy()).sum::<Vector2<f64>>() / LEGS as f64;
        self.trot_offset = TROT_CENTRING * (com - centroid);
    }

    /// Leg `l`'s neutral point in the gait walked now.
    fn neutral(&self, l: usize) -> Vector3<f64> {
        let n = self.neutral[l];
        match self.gait {
            Gait::Trot => Vector3::new(n.x + self.trot_offset.x, n.y + self.trot_offset.y, n.z),
            Gait::Crawl => n,
        }
    }

    /// The velocity commanded (vx, vy in the heading frame, yaw rate), before the rate limit.
    pub fn target(&self) -> [f64; 3] {
        self.target
    }

    /// Foot placement's velocity feedback, s (`walk.placement_gain_s` unless changed).
    pub fn set_placement_gain(&mut self, gain_s: f64) {
        if gain_s.is_finite() && gain_s >= 0.0 {
            self.p.placement_gain_s = gain_s;
        }
    }

    /// The gait asked for and not yet taken, if any.
    pub fn next_gait(&self) -> Option<Gait> {
        self.next_gait
    }

    pub fn gait(&self) -> Gait {
        self.gait
    }

    /// A new velocity (already bounded) and gait; walking goes on.
    pub fn command(&mut self, gait: Gait, velocity: [f64; 3]) {
        self.target = velocity;
        self.stopping = false;
        // (walking on: no foot is home any more)
        self.landed_home = [false; LEGS];
        self.shift_home = None;
        if gait == self.gait {
            self.next_gait = None;
        } else if self.next_gait != Some(gait) {
            // (a stream resends the same gait: the switch's timer runs on)
            self.next_gait = Some(gait);
            self.switch_walked_s = 0.0;
        }
    }

    /// Slow to a stop and bring the feet under the body (in the gait walked:
    /// a crawl's stop stays static).
    pub fn stop(&mut self) {
        self.target = [0.0; 3];
        self.stopping = true;
        self.next_gait = None;
    }

    /// The fastest a gait can walk: a foot may land at most `max_step_m` from its
    /// neutral point and stays on the ground for the stance time (half of it each
    /// side); for the yaw rate, at the neutral point farthest out (`reach_m`).
    pub fn speed_limits(p: &Walk, gait: Gait, reach_m: f64) -> [f64; 3] {
        let (stance, step) = match gait {
            Gait::Trot => (p.trot_stance_s, p.max_step_m),
            // (a crawl's body shifts over each triangle too, and the shift takes reach
            // from the step: at 0.11-0.12 m/s of the 0.137 the full step allowed, a
            // foot was planned out of reach)
            Gait::Crawl => (3.0 * (p.crawl_swing_s + p.crawl_shift_s) + p.crawl_shift_s, CRAWL_STEP_SHARE * p.max_step_m),
        };
        let v = step / (0.5 * stance);
        [v, v, v / reach_m.max(0.05)]
    }

    pub fn stopping(&self) -> bool {
        self.stopping
    }

    /// Which feet bear weight now.
    pub fn contacts(&self) -> [bool; LEGS] {
        std::array::from_fn(|l| self.swing[l].is_none())
    }

    /// The feet standing where the plan knows they are: down, and not being
    /// checked after reaching a planned footfall (the reference for measuring the others).
    pub fn settled(&self) -> [bool; LEGS] {
        std::array::from_fn(|l| self.swing[l].is_none() && self.verify_s[l] <= 0.0)
    }

    /// The neutral points of the gait walked now (relative to the chassis origin, heading frame).
    pub fn neutral_points(&self) -> [Vector3<f64>; LEGS] {
        std::array::from_fn(|l| self.neutral(l))
    }

    pub fn feet(&self) -> [Vector3<f64>; LEGS] {
        self.feet
    }

    fn stance_s(&self) -> f64 {
        match self.gait {
            Gait::Trot => self.p.trot_stance_s,
            // the other three legs' shifts and swings, and its own shift
            Gait::Crawl => 3.0 * (self.p.crawl_swing_s + self.p.crawl_shift_s) + self.p.crawl_shift_s,
        }
    }

    /// Where leg `l` should land, `remaining` s from now.
    fn touchdown(&self, l: usize, remaining: f64, measured: [f64; 3]) -> Vector3<f64> {
        let v = self.velocity;
        let r = rot2(self.heading);
        let heading_td = self.heading + v[2] * remaining;
        let xy_td = self.xy + r * Vector2::new(v[0], v[1]) * remaining;
        let n = self.neutral(l);
        let hip_td = xy_td + rot2(heading_td) * n.xy();
        // the hip's velocity: the chassis' plus the yaw rate's at the hip
        let rn = rot2(heading_td) * n.xy();
        let v_hip = r * Vector2::new(v[0], v[1]) + v[2] * Vector2::new(-rn.y, rn.x);
        let err = r * Vector2::new(measured[0] - v[0], measured[1] - v[1]);
        let mut d = 0.5 * self.stance_s() * v_hip + self.p.placement_gain_s * err;
        if d.norm() > self.p.max_step_m {
            d *= self.p.max_step_m / d.norm();
        }
        let p = hip_td + d;
        Vector3::new(p.x, p.y, self.ground_at(p))
    }

    /// The ground's height at `p` on the plane the four footholds span (least
    /// squares; each foot where it last stood): a slope walked down is planned
    /// on, not found by probing at every footfall. Footholds off one plane by
    /// more than `GROUND_PLANE_FIT_M` rms (a foot in a hole or on a stone) give
    /// the least steep plane through three of them (the outlier's is tilted;
    /// on a slope, an outlier that makes it less steep is taken for it: the
    /// footfall is then sensed early or late); footholds in a line, their mean
    /// height. No slope steeper than `MAX_GROUND_SLOPE` is believed.
    fn ground_at(&self, p: Vector2<f64>) -> f64 {
        let (mean, grad) = match plane_fit(&self.feet, None) {
            Some((mean, grad, rms)) if rms <= GROUND_PLANE_FIT_M => (mean, grad),
            // (which foot is off cannot be told from four points' residuals: in a
            // rectangle they are all alike; a foot off the ground's plane tilts
            // every plane through it, so the least steep of the four is taken)
            Some((mean, _, _)) => (0..LEGS).filter_map(|skip| plane_fit(&self.feet, Some(skip))).min_by(|a, b| a.1.norm().total_cmp(&b.1.norm())).map_or((mean, Vector2::zeros()), |(m, g, _)| (m, g)),
            None => (self.feet.iter().sum::<Vector3<f64>>() / LEGS as f64, Vector2::zeros()),
        };
        let grad = if grad.norm() > MAX_GROUND_SLOPE { grad * (MAX_GROUND_SLOPE / grad.norm()) } else { grad };
        mean.z + grad.dot(&(p - mean.xy()))
    }

    /// Leg `l`'s foot is feeling its way down for the ground.
    fn probing(&self, l: usize) -> bool {
        self.swing[l].is_some_and(|s| s.probe.is_some())
    }

    fn lift(&mut self, l: usize, duration: f64) {
        self.swing[l] = Some(Swing { from: self.feet[l], elapsed: 0.0, duration, last: self.feet[l], probe: None, probe_m: 0.0 });
        self.verify_s[l] = 0.0;
        self.landed_home[l] = false;
        self.lift_offs += 1;
    }

    /// Stopping, nothing moving, every foot down within the stop tolerance of
    /// its neutral point, or put down where a footfall planned there found the ground.
    fn feet_home(&self) -> bool {
        self.stopping && self.velocity.iter().all(|v| v.abs() < 1e-6) && (0..LEGS).all(|l| self.swing[l].is_none() && (self.landed_home[l] || self.near_home(l, self.feet[l].xy())))
    }

    /// `p` is within the stop tolerance of leg `l`'s neutral point.
    fn near_home(&self, l: usize, p: Vector2<f64>) -> bool {
        (p - (self.xy + rot2(self.heading) * self.neutral(l).xy())).norm() <= self.p.stop_tolerance_m
    }

    /// A foot lands at `at`: it stands there; counted early or late against the planned footfall's height.
    fn land(&mut self, l: usize, at: Vector3<f64>, planned_z: f64) {
        self.verify_s[l] = 0.0;
        let tol = self.p.touchdown_tolerance_m;
        if at.z > planned_z + tol {
            self.touchdowns_early += 1;
        } else if at.z < planned_z - tol {
            self.touchdowns_late += 1;
        }
        self.feet[l] = at;
        self.swing[l] = None;
    }

    /// One cycle of `dt` s; `measured`: the estimated velocity (vx, vy in the
    /// chassis frame, yaw rate); `com`: the centre of mass's offset from the
    /// chassis origin, horizontal, in the heading frame; `sense`: what the
    /// servos feel of each foot.
    pub fn step(&mut self, dt: f64, measured: [f64; 3], com: Vector2<f64>, sense: &[FootSense; LEGS]) -> GaitOut {
        // the velocity, rate-limited
        let (a, aw) = (self.p.max_accel_mps2 * dt, self.p.max_yaw_accel_rad_s2 * dt);
        self.velocity = [towards(self.velocity[0], self.target[0], a), towards(self.velocity[1], self.target[1], a), towards(self.velocity[2], self.target[2], aw)];
        let v = self.velocity;
        let r = rot2(self.heading);
        // the crawl's body waits for a foot still feeling for the ground: the
        // centre of mass's path was planned for a swing down on time
        let hold = self.gait == Gait::Crawl && (0..LEGS).any(|l| self.probing(l));
        self.pace = towards(self.pace, if hold { 0.0 } else { 1.0 }, dt / CRAWL_HOLD_S);
        let vw = r * Vector2::new(v[0], v[1]) * self.pace;
        self.heading_commanded += v[2] * self.pace * dt;
        let yaw_rate = v[2] * self.pace + if self.steer_rad_s.is_finite() { self.steer_rad_s } else { 0.0 };
        let shift_before = self.shift;
        self.shift_accel = Vector2::zeros();
        let ramp = if dt > 0.0 { (vw - self.last_vw) / dt } else { Vector2::zeros() };
        self.last_vw = vw;
        self.xy += vw * dt;
        self.heading += yaw_rate * dt;

        // swings advance; touchdowns are sensed (the module's doc)
        let p = self.p;
        for (l, sn) in sense.iter().enumerate() {
            // a height measured is believed within the probe's depth below the planned
            // footfall and a step's height above it (a bad reading moves no foot further)
            let planned_here = self.feet[l].z;
            let sensed_z = sn.height_m.clamp(planned_here - p.probe_depth_m, planned_here + p.step_height_m);
            let known = sensed_z.is_finite();
            let Some(mut s) = self.swing[l] else {
                // a foot on its planned footfall, checked: pressed into something
                // above it (the servos push beyond the plan) it stands where it is;
                // carrying nothing below it, it is unloaded and probes down
                if self.verify_s[l] > 0.0 {
                    self.verify_s[l] -= dt;
                    let planned_z = self.feet[l].z;
                    let pressed = sn.force_z_n > p.touchdown_force_n;
                    // (the load takes the servos a few cycles to build: judged after LOAD_BUILD_S)
                    let unsupported = p.touchdown_verify_s - self.verify_s[l] >= LOAD_BUILD_S - 1e-9 && sn.load_z_n < p.touchdown_force_n;
                    // (a foot the servos' lag has not brought down yet is above its
                    // footfall for a moment: only one still above at the check's end is on something)
                    if self.verify_s[l] <= 1e-9 && sn.load_z_n >= p.touchdown_force_n && sn.xy.iter().all(|v| v.is_finite()) {
                        // settled and carrying: where it stands, as the settled feet measure it
                        // (the servos' lag lands a foot off its path by a centimetre or more)
                        self.feet[l].x = sn.xy.x;
                        self.feet[l].y = sn.xy.y;
                    }
                    if known && pressed && self.verify_s[l] <= 1e-9 && sensed_z > planned_z + p.touchdown_tolerance_m {
                        self.land(l, Vector3::new(self.feet[l].x, self.feet[l].y, sensed_z), planned_z);
                    } else if unsupported && !(known && sensed_z > planned_z - p.touchdown_tolerance_m) {
                        self.verify_s[l] = 0.0;
                        let at = Vector3::new(self.feet[l].x, self.feet[l].y, if known { sensed_z.min(planned_z) } else { planned_z });
                        self.swing[l] = Some(Swing { from: at, elapsed: 0.0, duration: 0.0, last: at, probe: Some(at), probe_m: 0.0 });
                    }
                }
                continue;
            };
            // (NaN compares false: an unknown force senses nothing)
            let felt = sn.force_z_n > p.touchdown_force_n;
            if let Some(start) = s.probe {
                let depth = (start.z - (self.feet[l].z - p.probe_depth_m)).max(0.0);
                if felt {
                    let at = if known { Vector3::new(start.x, start.y, sensed_z) } else { start - Vector3::new(0.0, 0.0, s.probe_m) };
                    let planned_z = self.feet[l].z;
                    self.land(l, at, planned_z);
                } else if s.probe_m >= depth {
                    // nothing within reach: it stands at the deepest point, and no touchdown is counted
                    self.ground_not_found += 1;
                    self.feet[l] = start - Vector3::new(0.0, 0.0, s.probe_m);
                    self.swing[l] = None;
                } else {
                    s.probe_m = (s.probe_m + p.probe_speed_mps * dt).min(depth);
                    self.swing[l] = Some(s);
                }
                continue;
            }
            s.elapsed += dt;
            let planned = self.touchdown(l, (s.duration - s.elapsed).max(0.0), measured);
            let stopped = sn.velocity_z_mps > -LANDED_MAX_DESCENT_MPS;
            if felt && stopped && s.elapsed >= p.touchdown_sense_from * s.duration {
                // landed early, where it was sent, at the height measured (or, unknown,
                // sent); checked like any footfall: a foot on an edge may slide off it
                self.land(l, Vector3::new(s.last.x, s.last.y, if known { sensed_z } else { s.last.z }), planned.z);
                self.verify_s[l] = p.touchdown_verify_s;
                self.landed_home[l] = self.stopping && self.velocity.iter().all(|v| v.abs() < 1e-6) && self.near_home(l, planned.xy());
            } else if s.elapsed >= s.duration - 1e-9 {
                // (a tolerance: a swing of n periods ends on its n-th cycle despite rounding)
                self.landed_home[l] = self.stopping && self.velocity.iter().all(|v| v.abs() < 1e-6) && self.near_home(l, planned.xy());
                self.feet[l] = planned;
                self.swing[l] = None;
                self.verify_s[l] = p.touchdown_verify_s;
            } else {
                self.swing[l] = Some(s);
            }
        }
        let all_down = self.swing.iter().all(Option::is_none);
        let mut done = false;
        if all_down && self.feet_home() {
            // stopped with the feet home: the crawl's shift goes back over the
            // body, a quintic over `crawl_shift_s` (its acceleration fed forward)
            let (from, elapsed) = self.shift_home.get_or_insert((self.shift, 0.0));
            let from = *from;
            *elapsed += dt;
            let t = (*elapsed / self.p.crawl_shift_s).min(1.0);
            if from.norm() < 1e-3 || t >= 1.0 {
                self.shift = Vector2::zeros();
                self.shift_home = None;
                done = true;
            } else {
                let (k, _) = quintic(t);
                self.shift = from * (1.0 - k);
                self.shift_accel = -(60.0 * t - 180.0 * t * t + 120.0 * t * t * t) / (self.p.crawl_shift_s * self.p.crawl_shift_s) * from;
            }
        } else {
            self.shift_home = None;
            if self.next_gait.is_some() && self.velocity == self.target {
                self.switch_walked_s += dt;
            }
            let cycle = match self.gait {
                Gait::Trot => self.p.trot_swing_s + self.p.trot_stance_s,
                Gait::Crawl => 4.0 * (self.p.crawl_swing_s + self.p.crawl_shift_s),
            };
            // to the trot at once; to the crawl after a whole trot cycle at the crawl's (slow) command
            let ready = self.next_gait == Some(Gait::Trot) || self.switch_walked_s >= cycle;
            if all_down
                && ready
                && let Some(g) = self.next_gait.take()
            {
                self.gait = g;
                self.phase = 0.0;
                self.fresh = true;
                self.pending = [false; 2];
                self.crawl = CrawlStep::Swing { leg: usize::MAX };
            }
            match self.gait {
                Gait::Trot => self.trot(dt),
                Gait::Crawl => self.crawl(dt, com),
            }
        }

        // the swinging feet's positions and velocities this cycle
        let mut feet = [FootWorld::default(); LEGS];
        for (l, foot) in feet.iter_mut().enumerate() {
            *foot = match self.swing[l] {
                None => FootWorld { position: self.feet[l], in_contact: true, ..Default::default() },
                Some(s) => {
                    let (pos, vel, acceleration) = match s.probe {
                        Some(start) => (start - Vector3::new(0.0, 0.0, s.probe_m), Vector3::new(0.0, 0.0, -self.p.probe_speed_mps), Vector3::zeros()),
                        None => {
                            let to = self.touchdown(l, (s.duration - s.elapsed).max(0.0), measured);
                            swing_point(s.from, to, s.elapsed / s.duration, self.p.step_height_m, s.duration)
                        }
                    };
                    if let Some(sw) = self.swing[l].as_mut() {
                        sw.last = pos;
                    }
                    FootWorld { position: pos, velocity: vel, acceleration, in_contact: false }
                }
            };
        }
        // the chassis moves with the crawl's shift too
        let vs = if dt > 0.0 { (self.shift - shift_before) / dt } else { Vector2::zeros() };
        let ground_z_m = (0..LEGS).map(|l| self.feet[l].z - self.neutral[l].z).sum::<f64>() / LEGS as f64;
        let accel = ramp + self.shift_accel;
        GaitOut { xy: self.xy + self.shift, heading: self.heading, velocity_world: [vw.x + vs.x, vw.y + vs.y, yaw_rate], accel_world: [accel.x, accel.y], feet, done, ground_z_m }
    }

    fn trot(&mut self, dt: f64) {
        let cycle = self.p.trot_swing_s + self.p.trot_stance_s;
        let before = self.phase;
        self.phase = (self.phase + dt / cycle).fract();
        // a pair lifts off when the clock passes its start (pair 0 at 0, pair 1 at ½)
        let now = self.phase;
        let passed = |start: f64| (now - start).rem_euclid(1.0) < (before - start).rem_euclid(1.0);
        if self.fresh {
            self.fresh = false;
            self.pending[0] = true;
        }
        for pair in 0..2u8 {
            if passed(pair as f64 * 0.5) {
                self.pending[pair as usize] = true;
            }
            // never both pairs in the air: a turn waits for the other pair's touchdown,
            // and for any foot still probing for the ground (its own pair's too)
            let other_up = (0..LEGS).any(|l| (self.pair[l] != pair && self.swing[l].is_some()) || self.probing(l));
            if self.pending[pair as usize] && !other_up {
                self.pending[pair as usize] = false;
                let pairs = self.pair;
                for l in (0..LEGS).filter(|&l| pairs[l] == pair) {
                    self.lift(l, self.p.trot_swing_s);
                }
            }
        }
        // the shift is the crawl's: a trot brings it back to zero
        let k = (dt / self.p.trot_swing_s).min(1.0);
        self.shift *= 1.0 - k;
    }

    fn crawl(&mut self, dt: f64, com: Vector2<f64>) {
        match self.crawl {
            CrawlStep::Swing { leg } => {
                // (a probing foot: the body waits, the next shift too)
                if (leg < LEGS && self.swing[leg].is_some()) || (0..LEGS).any(|l| self.probing(l)) {
                    return;
                }
                // the swing is over (or none began): choose the next leg and shift for it
                let r = rot2(self.heading);
                let v = self.velocity;
                // the chassis walks on through the shift and the swing: the centre of
                // mass's path over the swing runs from `lift` to `land` (shift excluded)
                let vw = r * Vector2::new(v[0], v[1]);
                let lift = self.xy + vw * self.p.crawl_shift_s + r * com;
                let land = lift + vw * self.p.crawl_swing_s;
                // (the triangle is convex: a path whose ends are inside it by a margin is, all of it)
                let path_margin = |shift: Vector2<f64>, tri| triangle_margin(lift + shift, tri).min(triangle_margin(land + shift, tri));
                let mut best: Option<(f64, usize, Vector2<f64>)> = None;
                let lag = |l: usize| (self.touchdown(l, self.p.crawl_swing_s + self.p.crawl_shift_s, v).xy() - self.feet[l].xy()).norm();
                // a foot already where it would land needs no step
                // (no allocation: the cycle allocates nothing)
                let mut needs = [false; LEGS];
                for (l, n) in needs.iter_mut().enumerate() {
                    *n = Some(l) != self.last_crawl_leg && lag(l) > self.p.stop_tolerance_m && !self.landed_home[l];
                }
                if !needs.contains(&true) {
                    // only the leg that just stepped lags (a stop's last step): it steps again
                    for (l, n) in needs.iter_mut().enumerate() {
                        *n = lag(l) > self.p.stop_tolerance_m && !self.landed_home[l];
                    }
                }
                for l in (0..LEGS).filter(|&l| needs[l]) {
                    let mut tri = [Vector2::zeros(); 3];
                    for (k, o) in (0..LEGS).filter(|&o| o != l).enumerate() {
                        tri[k] = self.feet[o].xy();
                    }
                    let score = path_margin(self.shift, tri) + lag(l);
                    // the shift that keeps the centre of mass `crawl_margin_m` inside the
                    // triangle for the whole swing: the path's middle moved towards the centroid
                    let centroid = (tri[0] + tri[1] + tri[2]) / 3.0;
                    let middle = 0.5 * (lift + land) + self.shift;
                    let mut to = self.shift;
                    let mut k = 0.0;
                    while path_margin(to, tri) < self.p.crawl_margin_m && k < 1.0 {
                        k += 0.05;
                        to = self.shift + k * (centroid - middle);
                    }
                    if best.is_none_or(|b| score > b.0) {
                        best = Some((score, l, to));
                    }
                }
                if let Some((_, leg, to)) = best {
                    self.crawl = CrawlStep::Shift { leg, elapsed: 0.0, from: self.shift, to };
                }
            }
            CrawlStep::Shift { leg, elapsed, from, to } => {
                // (the shift waits for a foot probing for the ground: its triangle counted it down)
                let waiting = (0..LEGS).any(|l| self.probing(l));
                let e = if waiting { elapsed } else { elapsed + dt };
                let (k, _) = quintic(e / self.p.crawl_shift_s);
                self.shift = from + k * (to - from);
                let t = (e / self.p.crawl_shift_s).min(1.0);
                self.shift_accel = if t < 1.0 && !waiting { (60.0 * t - 180.0 * t * t + 120.0 * t * t * t) / (self.p.crawl_shift_s * self.p.crawl_shift_s) * (to - from) } else { Vector2::zeros() };
                // (the swing waits for every other foot down: one may still be probing)
                if e >= self.p.crawl_shift_s && (0..LEGS).all(|l| self.swing[l].is_none()) {
                    self.crawl = CrawlStep::Swing { leg };
                    self.last_crawl_leg = Some(leg);
                    self.lift(leg, self.p.crawl_swing_s);
                } else {
                    self.crawl = CrawlStep::Shift { leg, elapsed: e.min(self.p.crawl_shift_s), from, to };
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn walk_params() -> Walk {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/quad_v2.toml");
        quad_config::RobotConfig::load(&path).expect("the shipped configuration loads").walk
    }

    fn planner() -> Planner {
        let feet = [Vector3::new(0.3, -0.2, 0.0), Vector3::new(0.3, 0.2, 0.0), Vector3::new(-0.3, -0.2, 0.0), Vector3::new(-0.3, 0.2, 0.0)];
        let mut p = Planner::new(walk_params(), Gait::Trot, feet, Vector2::zeros(), 0.0);
        p.command(Gait::Trot, [0.3, 0.0, 0.0]);
        p
    }

    /// What the servos would say of a foot standing on the ground at `z` and carrying its load.
    fn standing(z: f64) -> FootSense {
        FootSense { force_z_n: 0.0, load_z_n: 70.0, height_m: z, velocity_z_mps: 0.0, xy: Vector2::repeat(f64::NAN) }
    }

    /// Steps until leg 0 is in the air (the trot lifts pair 0 first), then through its swing,
    /// sensing with `swing_sense(tau)` while it swings; returns the cycles run.
    fn swing_leg0(p: &mut Planner, dt: f64, swing_sense: &dyn Fn(f64) -> FootSense, max_cycles: usize) -> usize {
        let mut tau = 0.0;
        for k in 0..max_cycles {
            let mut sense = [standing(0.0); LEGS];
            if let Some(s) = p.swing[0] {
                tau = s.elapsed / s.duration;
                sense[0] = swing_sense(tau);
            } else if tau > 0.0 {
                return k;
            }
            p.step(dt, [0.0; 3], Vector2::zeros(), &sense);
        }
        max_cycles
    }

    #[test]
    fn a_foot_that_feels_the_ground_and_stops_past_the_sensing_point_lands_early_where_it_is() {
        let (mut p, dt) = (planner(), 0.0025);
        let from = p.p.touchdown_sense_from;
        // a block 3 cm high: felt from 80 % of the swing on, the foot stopped there
        let on_block = |tau: f64| {
            if tau >= 0.8 {
                FootSense { force_z_n: 40.0, load_z_n: 40.0, height_m: 0.03, velocity_z_mps: 0.0, xy: Vector2::repeat(f64::NAN) }
            } else {
                FootSense { force_z_n: 5.0, load_z_n: 5.0, height_m: 0.05, velocity_z_mps: -0.5, xy: Vector2::repeat(f64::NAN) }
            }
        };
        assert!(from < 0.8);
        let cycles = swing_leg0(&mut p, dt, &on_block, 400);
        assert!(cycles < 400 && p.swing[0].is_none());
        assert!((p.feet[0].z - 0.03).abs() < 1e-12, "stands where it was found: {}", p.feet[0].z);
        assert_eq!((p.touchdowns_early, p.touchdowns_late), (1, 0));
    }

    #[test]
    fn force_without_stopping_is_not_a_touchdown() {
        let (mut p, dt) = (planner(), 0.0025);
        // the servos' lag: a large force while the foot still goes down fast
        let lagging = |_: f64| FootSense { force_z_n: 60.0, load_z_n: 60.0, height_m: 0.02, velocity_z_mps: -0.6, xy: Vector2::repeat(f64::NAN) };
        swing_leg0(&mut p, dt, &lagging, 400);
        // it reached its footfall on the plan's time and stands there: no early touchdown
        assert_eq!(p.touchdowns_early, 0);
    }

    #[test]
    fn a_footfall_with_no_ground_under_it_probes_down_and_lands_late() {
        let (mut p, dt) = (planner(), 0.0025);
        // the swing meets nothing; once down, the foot carries nothing and sinks 3 cm below its footfall
        let air = |_: f64| FootSense { force_z_n: 0.0, load_z_n: 0.0, height_m: 0.01, velocity_z_mps: -0.3, xy: Vector2::repeat(f64::NAN) };
        swing_leg0(&mut p, dt, &air, 400);
        assert!(p.swing[0].is_none() && p.verify_s[0] > 0.0, "put down on its footfall, under check");
        let mut probed = false;
        for _ in 0..200 {
            let mut sense = [standing(0.0); LEGS];
            sense[0] = match p.swing[0] {
                // probing: it meets the hole's floor 3 cm down
                Some(s) if s.probe.is_some() => {
                    probed = true;
                    let z = s.probe.unwrap().z - s.probe_m;
                    if z <= -0.03 {
                        FootSense { force_z_n: 40.0, load_z_n: 40.0, height_m: -0.03, velocity_z_mps: 0.0, xy: Vector2::repeat(f64::NAN) }
                    } else {
                        FootSense { force_z_n: 0.0, load_z_n: 0.0, height_m: z, velocity_z_mps: -0.3, xy: Vector2::repeat(f64::NAN) }
                    }
                }
                _ if !probed => FootSense { force_z_n: -70.0, load_z_n: 0.0, height_m: -0.02, velocity_z_mps: -0.2, xy: Vector2::repeat(f64::NAN) },
                _ => standing(-0.03),
            };
            p.step(dt, [0.0; 3], Vector2::zeros(), &sense);
            if probed && p.swing[0].is_none() {
                break;
            }
        }
        assert!(probed && p.swing[0].is_none());
        assert!(p.feet[0].z <= -0.025, "stands on the hole's floor: {}", p.feet[0].z);
        assert_eq!((p.touchdowns_early, p.touchdowns_late), (0, 1));
    }

    #[test]
    fn a_probe_that_finds_nothing_stops_at_its_depth_and_is_not_a_touchdown() {
        let (mut p, dt) = (planner(), 0.0025);
        let air = |_: f64| FootSense { force_z_n: 0.0, load_z_n: 0.0, height_m: 0.01, velocity_z_mps: -0.3, xy: Vector2::repeat(f64::NAN) };
        swing_leg0(&mut p, dt, &air, 400);
        let footfall = p.feet[0].z;
        // nothing under it, ever: it carries nothing, its height unknown
        let nothing = FootSense { force_z_n: 0.0, load_z_n: 0.0, height_m: f64::NAN, velocity_z_mps: -0.3, xy: Vector2::repeat(f64::NAN) };
        let mut cycles = 0;
        while (p.verify_s[0] > 0.0 || p.probing(0)) && cycles < 1000 {
            let mut sense = [standing(0.0); LEGS];
            sense[0] = nothing;
            p.step(dt, [0.0; 3], Vector2::zeros(), &sense);
            cycles += 1;
        }
        // (the check, then probe_depth at probe_speed)
        let expect = ((p.p.touchdown_verify_s.min(LOAD_BUILD_S) + p.p.probe_depth_m / p.p.probe_speed_mps) / dt) as usize;
        assert!(cycles <= expect + 5, "{cycles} cycles, expected about {expect}");
        assert!(!p.probing(0) && (p.feet[0].z - (footfall - p.p.probe_depth_m)).abs() < 1e-9, "at {}", p.feet[0].z);
        assert_eq!((p.touchdowns_early, p.touchdowns_late, p.ground_not_found), (0, 0, 1));
    }

    #[test]
    fn a_pair_waits_for_a_probing_foot() {
        let (mut p, dt) = (planner(), 0.0025);
        // leg 1 (the other pair) probes; pair 0's turn comes
        let at = p.feet[1];
        p.swing[1] = Some(Swing { from: at, elapsed: 0.0, duration: 0.0, last: at, probe: Some(at), probe_m: 0.0 });
        let mut sense = [standing(0.0); LEGS];
        sense[1] = FootSense { force_z_n: 0.0, load_z_n: 0.0, height_m: f64::NAN, velocity_z_mps: -0.3, xy: Vector2::repeat(f64::NAN) };
        p.step(dt, [0.0; 3], Vector2::zeros(), &sense);
        assert!(p.swing[0].is_none() && p.pending[0], "pair 0 lifted while leg 1 was probing");
        // leg 1 finds the ground: pair 0 lifts
        sense[1] = FootSense { force_z_n: 40.0, load_z_n: 40.0, height_m: -0.01, velocity_z_mps: 0.0, xy: Vector2::repeat(f64::NAN) };
        p.step(dt, [0.0; 3], Vector2::zeros(), &sense);
        p.step(dt, [0.0; 3], Vector2::zeros(), &[standing(0.0); LEGS]);
        assert!(p.swing[0].is_some(), "pair 0 lifts once every foot is down");
    }

    #[test]
    fn a_settled_footfall_stands_where_the_other_feet_measure_it() {
        let (mut p, dt) = (planner(), 0.0025);
        let air = |_: f64| FootSense { force_z_n: 0.0, load_z_n: 0.0, height_m: 0.02, velocity_z_mps: -0.3, xy: Vector2::repeat(f64::NAN) };
        swing_leg0(&mut p, dt, &air, 400);
        let planned = p.feet[0];
        // down and carrying its load, 2 cm inside where it was sent
        let at = planned.xy() + Vector2::new(0.0, 0.02);
        while p.verify_s[0] > 0.0 {
            let mut sense = [standing(0.0); LEGS];
            sense[0] = FootSense { xy: at, ..standing(0.0) };
            p.step(dt, [0.0; 3], Vector2::zeros(), &sense);
        }
        assert!((p.feet[0].xy() - at).norm() < 1e-12, "{:?} vs {at:?}", p.feet[0]);
        assert_eq!((p.touchdowns_early, p.touchdowns_late), (0, 0));
    }

    #[test]
    fn on_flat_ground_every_footfall_stands_as_planned() {
        let (mut p, dt) = (planner(), 0.0025);
        for _ in 0..2000 {
            let sense: [FootSense; LEGS] = std::array::from_fn(|l| match p.swing[l] {
                Some(_) => FootSense { force_z_n: 5.0, load_z_n: 5.0, height_m: 0.02, velocity_z_mps: -0.3, xy: Vector2::repeat(f64::NAN) },
                None => standing(0.0),
            });
            p.step(dt, [0.3, 0.0, 0.0], Vector2::zeros(), &sense);
        }
        assert!(p.lift_offs > 30);
        assert_eq!((p.touchdowns_early, p.touchdowns_late), (0, 0));
        assert!(p.feet.iter().all(|f| f.z.abs() < 1e-12));
    }

    #[test]
    fn footfalls_are_planned_on_the_footholds_plane_unless_one_foot_is_off_it() {
        let mut p = planner();
        // a 5° slope down along +x: the footholds on it, and the plan on it ahead of them
        let slope = 5f64.to_radians().tan();
        for f in p.feet.iter_mut() {
            f.z = -slope * f.x;
        }
        let at = Vector2::new(0.5, 0.1);
        assert!((p.ground_at(at) + slope * 0.5).abs() < 1e-12, "{}", p.ground_at(at));
        // one foot 3 cm down a hole: the plane through the other three (flat)
        for f in p.feet.iter_mut() {
            f.z = 0.0;
        }
        p.feet[1].z = -0.03;
        assert!(p.ground_at(at).abs() < 1e-12, "{}", p.ground_at(at));
        // on the slope, one foot on a 3 cm stone: still the slope
        for f in p.feet.iter_mut() {
            f.z = -slope * f.x;
        }
        p.feet[2].z += 0.03;
        assert!((p.ground_at(at) + slope * 0.5).abs() < 1e-12, "{}", p.ground_at(at));
        // no slope beyond 20° is believed
        for f in p.feet.iter_mut() {
            f.z = -f.x;
        }
        assert!((p.ground_at(Vector2::new(1.0, 0.0)) + MAX_GROUND_SLOPE).abs() < 1e-9);
    }

    #[test]
    fn a_crawl_waits_for_a_foot_probing_for_the_ground_and_its_shift_accelerates_the_body() {
        let feet = [Vector3::new(0.3, -0.2, 0.0), Vector3::new(0.3, 0.2, 0.0), Vector3::new(-0.3, -0.2, 0.0), Vector3::new(-0.3, 0.2, 0.0)];
        let mut p = Planner::new(walk_params(), Gait::Crawl, feet, Vector2::zeros(), 0.0);
        p.command(Gait::Crawl, [0.1, 0.0, 0.0]);
        let dt = 0.0025;
        let (mut peak, mut last_v) = (0.0f64, Vector2::zeros());
        // walk into a shift; its feed-forward acceleration is the velocity's rate
        for _ in 0..40 {
            let o = p.step(dt, [0.0; 3], Vector2::zeros(), &[standing(0.0); LEGS]);
            let v = Vector2::new(o.velocity_world[0], o.velocity_world[1]);
            let fd = (v - last_v) / dt;
            let a = Vector2::new(o.accel_world[0], o.accel_world[1]);
            // (the quintic's acceleration at the cycle's end against a difference of backward differences: its jerk, 0.6 m/s² a cycle, apart)
            assert!((a - fd).norm() < 1.5, "accel {a:?} vs finite difference {fd:?}");
            peak = peak.max(a.norm());
            last_v = v;
        }
        assert!(matches!(p.crawl, CrawlStep::Shift { .. }) && peak > 0.5, "{:?}, peak {peak}", p.crawl);
        // a foot starts probing: the body and the shift stop where they are
        let at = p.feet[1];
        p.swing[1] = Some(Swing { from: at, elapsed: 0.0, duration: 0.0, last: at, probe: Some(at), probe_m: 0.0 });
        let mut probing = [standing(0.0); LEGS];
        probing[1] = FootSense { force_z_n: 0.0, load_z_n: 0.0, height_m: f64::NAN, velocity_z_mps: -0.3, xy: Vector2::repeat(f64::NAN) };
        for _ in 0..40 {
            p.step(dt, [0.0; 3], Vector2::zeros(), &probing);
        }
        let (xy, shift, crawl) = (p.xy, p.shift, p.crawl);
        for _ in 0..10 {
            let o = p.step(dt, [0.0; 3], Vector2::zeros(), &probing);
            assert_eq!(o.accel_world, [0.0, 0.0]);
        }
        assert!((p.xy - xy).norm() < 1e-12 && (p.shift - shift).norm() < 1e-12 && p.crawl == crawl, "moved while a foot probed");
        assert!(p.probing(1));
    }
}
