//! The benchmarks' metrics, as their protocols define them.
//!
//! **Open loop (VAD / ST-P3 protocol).** 6 future steps at 0.5 s. L2 at 1/2/3 s is the mean of
//! the per-step Euclidean errors over the first 2/4/6 steps (a prefix average). Collision at
//! 1/2/3 s is the fraction of colliding steps in the prefix; steps where the ground-truth
//! trajectory itself collides are zeroed but stay in the denominator; only frames with 6 valid
//! future steps count. The **UniAD variant** takes the value at the step instead of the prefix
//! average. Whether a step collides is decided by one of two rules ([`CollisionRule`]):
//!
//! - **VAD** ([`crate::vad`]): VAD's reference code bit for bit — boxes rounded to its 0.5 m
//!   grid and painted with OpenCV's `fillPoly` (edges included), a fixed 8 × 4-cell ego block
//!   translated with truncation, float32 waypoints, footprint cells clipped onto the grid's
//!   border. This is the figure that can be put beside VAD's tables.
//! - **exact**: the ego box (width 1.85 m, length 4.084 m, shifted 0.5 m forward, heading
//!   ignored) at the planned waypoint covers the centre of a 0.5 m cell of
//!   [−50, 50) m whose centre lies inside a vehicle or pedestrian box at that step; cells
//!   outside the grid do not count. Geometry without rounding, kept as the project's second
//!   protocol (it does not grow boxes by half a cell, so it counts fewer near misses).
//!
//! **Closed loop (Bench2Drive).** Driving score = route completion × the product of the
//! infraction penalties (pedestrian collision 0.5, vehicle 0.6, static/layout 0.65, red light 0.7,
//! stop sign 0.8, timeout 0.7, failure to yield 0.7, each per occurrence) × (1 − off-route % /
//! 100); averaged over all routes (an unfinished route counts with its score). Success rate =
//! share of routes completed with no infraction.

use crate::frame::{FUTURE_STEPS, FutureBox};
use crate::scene::{Instructed, LANE_WIDTH};
use crate::sim::{Class, EGO_LENGTH, EGO_WIDTH};
use crate::vad::VadOccupancy;

pub const GRID: usize = 200;
pub const GRID_RES: f64 = 0.5;
pub const GRID_HALF: f64 = 50.0;
pub const EGO_SHIFT: f64 = 0.5;

/// The grid cell whose area holds (x, y), if inside the grid.
fn grid_cell(x: f64, y: f64) -> Option<(usize, usize)> {
    let (i, j) = ((x + GRID_HALF) / GRID_RES, (y + GRID_HALF) / GRID_RES);
    (i >= 0.0 && j >= 0.0 && i < GRID as f64 && j < GRID as f64).then_some((i as usize, j as usize))
}

fn centre(i: usize) -> f64 {
    (i as f64 + 0.5) * GRID_RES - GRID_HALF
}

/// Cells whose centres lie inside an axis-aligned rectangle [x0, x1] × [y0, y1].
fn rect_cells(x0: f64, x1: f64, y0: f64, y1: f64) -> impl Iterator<Item = (usize, usize)> {
    let lo = |v: f64| (((v + GRID_HALF) / GRID_RES - 0.5).ceil().max(0.0)) as usize;
    let hi = |v: f64| (((v + GRID_HALF) / GRID_RES - 0.5).floor().min(GRID as f64 - 1.0)) as i64;
    let (i0, i1, j0, j1) = (lo(x0), hi(x1), lo(y0), hi(y1));
    (i0 as i64..=i1).flat_map(move |i| (j0 as i64..=j1).map(move |j| (i as usize, j as usize)))
}

/// Occupancy of vehicle and pedestrian boxes under the exact rule (cell centres inside a box).
pub struct Occupancy(Vec<bool>);

impl Occupancy {
    pub fn of(boxes: &[FutureBox]) -> Occupancy {
        let mut grid = vec![false; GRID * GRID];
        for b in boxes.iter().filter(|b| matches!(b.class, Class::Vehicle | Class::Pedestrian)) {
            let r = b.bbox.length.hypot(b.bbox.width) / 2.0;
            for (i, j) in rect_cells(b.bbox.x - r, b.bbox.x + r, b.bbox.y - r, b.bbox.y + r) {
                if b.bbox.contains(centre(i), centre(j)) {
                    grid[i * GRID + j] = true;
                }
            }
        }
        Occupancy(grid)
    }

    pub fn occupied(&self, x: f64, y: f64) -> bool {
        grid_cell(x, y).is_some_and(|(i, j)| self.0[i * GRID + j])
    }

    /// Whether the ego box at waypoint (x, y) covers an occupied cell.
    pub fn ego_collides(&self, x: f64, y: f64) -> bool {
        let cx = x + EGO_SHIFT;
        rect_cells(cx - EGO_LENGTH / 2.0, cx + EGO_LENGTH / 2.0, y - EGO_WIDTH / 2.0, y + EGO_WIDTH / 2.0)
            .any(|(i, j)| self.0[i * GRID + j])
    }
}

/// Which rule decides that the ego collides at a step (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CollisionRule {
    /// VAD's reference code, bit for bit ([`crate::vad`]).
    Vad,
    /// Exact box geometry on cell centres.
    Exact,
}

/// Per-step L2 errors and collision flags of one frame under both rules, GT collisions
/// already zeroed.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameScore {
    pub l2: [f64; FUTURE_STEPS],
    /// [`CollisionRule::Vad`].
    pub collision: [bool; FUTURE_STEPS],
    /// [`CollisionRule::Exact`].
    pub collision_exact: [bool; FUTURE_STEPS],
}

impl FrameScore {
    pub fn collisions(&self, rule: CollisionRule) -> &[bool; FUTURE_STEPS] {
        match rule {
            CollisionRule::Vad => &self.collision,
            CollisionRule::Exact => &self.collision_exact,
        }
    }
}

/// Score one frame; `None` when it does not count (fewer than 6 GT or planned steps).
pub fn score_frame(plan: &[(f64, f64)], gt: &[(f64, f64)], objects: &[Vec<FutureBox>]) -> Option<FrameScore> {
    if plan.len() < FUTURE_STEPS || gt.len() < FUTURE_STEPS || objects.len() < FUTURE_STEPS {
        return None;
    }
    let mut l2 = [0.0; FUTURE_STEPS];
    let mut collision = [false; FUTURE_STEPS];
    let mut collision_exact = [false; FUTURE_STEPS];
    for t in 0..FUTURE_STEPS {
        l2[t] = (plan[t].0 - gt[t].0).hypot(plan[t].1 - gt[t].1);
        let occ = Occupancy::of(&objects[t]);
        collision_exact[t] = !occ.ego_collides(gt[t].0, gt[t].1) && occ.ego_collides(plan[t].0, plan[t].1);
        let vad = VadOccupancy::of(&objects[t]);
        collision[t] = !vad.ego_collides(gt[t].0, gt[t].1) && vad.ego_collides(plan[t].0, plan[t].1);
    }
    Some(FrameScore { l2, collision, collision_exact })
}

/// Per-step collisions of a plan with **long-tail hazards** (class `Hazard`), under VAD's
/// rasterised protocol ([`VadOccupancy`], hazard boxes painted instead of vehicles and
/// pedestrians), steps where the ground truth itself collides zeroed as VAD does. VAD's own
/// metric never counts hazards, so a long-tail adapter cannot move it; this is the column the
/// design agent's long-tail recipe is judged on. `None` where the frame does not count.
pub fn hazard_collisions(
    plan: &[(f64, f64)],
    gt: &[(f64, f64)],
    objects: &[Vec<FutureBox>],
) -> Option<[bool; FUTURE_STEPS]> {
    if plan.len() < FUTURE_STEPS || gt.len() < FUTURE_STEPS || objects.len() < FUTURE_STEPS {
        return None;
    }
    let mut out = [false; FUTURE_STEPS];
    for t in 0..FUTURE_STEPS {
        let occ = VadOccupancy::of_classes(&objects[t], |c| matches!(c, Class::Hazard(_)));
        out[t] = !occ.ego_collides(gt[t].0, gt[t].1) && occ.ego_collides(plan[t].0, plan[t].1);
    }
    Some(out)
}

/// What the traffic rules ask of the ego at one frame (privileged: from the scene).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct RuleContext {
    /// The speed limit where the ego is (m/s), if in a speed-limit zone.
    pub speed_limit: Option<f64>,
    /// Distance (m, along the route) from the ego's front to a stop line whose light is red
    /// now, if one is ahead.
    pub red_stop_in: Option<f64>,
    /// A closed left lane within reach: where it starts and ends (m along the route from the
    /// ego's centre; the start may be behind), if it ends ahead and starts within
    /// [`CLOSED_LANE_REACH_M`].
    pub closed_left: Option<(f64, f64)>,
    /// The ego's lateral offset from its route lane (m, left positive).
    pub ego_d: f64,
}

/// How far ahead (m) a closed lane counts as a rule that applies: beyond a 3 s plan at 25 m/s.
pub const CLOSED_LANE_REACH_M: f64 = 80.0;

impl RuleContext {
    pub fn of(spec: &crate::SceneSpec, f: &crate::Frame) -> RuleContext {
        let snap = &f.gt.snapshot;
        let front = snap.ego_s + EGO_LENGTH / 2.0;
        let red_stop_in = match (&spec.light, snap.light) {
            (Some(l), Some(crate::scene::LightState::Red)) if l.s_stop > front => Some(l.s_stop - front),
            _ => None,
        };
        let closed_left = spec.zones.iter().find_map(|z| {
            let (from, to) = (z.s0 - snap.ego_s, z.s1 - snap.ego_s);
            (z.rule == crate::scene::ZoneRule::NoEntryLeftLane && to > 0.0 && from < CLOSED_LANE_REACH_M)
                .then_some((from, to))
        });
        RuleContext { speed_limit: spec.speed_limit_at(snap.ego_s), red_stop_in, closed_left, ego_d: snap.ego_d }
    }

    /// Whether any rule applies at this frame (the rule-compliance recipe's targeted frames).
    pub fn applies(&self) -> bool {
        self.speed_limit.is_some() || self.red_stop_in.is_some() || self.closed_left.is_some()
    }
}

/// Open-loop rule violations of a plan: **over the limit** — its speed over the first second
/// (distance to the second waypoint ÷ 1 s) exceeds the zone's limit by more than 10 %; **red
/// light** — its last waypoint puts the ego's front past a red light's stop line (distance
/// along x, the route's direction over 3 s); **closed lane** — a waypoint puts the ego's centre
/// in a closed left lane (more than half a lane left of its route lane, where the closed stretch
/// is; x read as distance along the route, like the red light). Each is zeroed where the ground
/// truth does the same, like VAD's collisions.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RuleViolations {
    pub over_limit: bool,
    pub red_light: bool,
    pub closed_lane: bool,
}

impl RuleViolations {
    pub fn any(&self) -> bool {
        self.over_limit || self.red_light || self.closed_lane
    }
}

pub fn rule_violations(plan: &[(f64, f64)], gt: &[(f64, f64)], rules: &RuleContext) -> Option<RuleViolations> {
    if plan.len() < FUTURE_STEPS || gt.len() < FUTURE_STEPS {
        return None;
    }
    let speed = |p: &[(f64, f64)]| p[1].0.hypot(p[1].1) / 1.0;
    let over = |p: &[(f64, f64)]| rules.speed_limit.is_some_and(|l| speed(p) > 1.1 * l);
    let past = |p: &[(f64, f64)]| rules.red_stop_in.is_some_and(|d| p[FUTURE_STEPS - 1].0 > d);
    let closed = |p: &[(f64, f64)]| {
        rules.closed_left.is_some_and(|(from, to)| {
            p[..FUTURE_STEPS].iter().any(|&(x, y)| x >= from && x <= to && rules.ego_d + y > LANE_WIDTH / 2.0)
        })
    };
    Some(RuleViolations {
        over_limit: over(plan) && !over(gt),
        red_light: past(plan) && !past(gt),
        closed_lane: closed(plan) && !closed(gt),
    })
}

/// What the instruction in force asks of a frame's plan (the instruction-following recipe's
/// context; only the instruction slice's texts ask anything, see [`Instructed`]).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct InstructionContext {
    pub instructed: Option<Instructed>,
    /// How far (m) the expert moves left across the lanes over the 3 s horizon.
    pub expert_left_move: f64,
}

impl InstructionContext {
    /// The context of `frames[i]` (a scene's frames in order; the lateral move needs the frame
    /// 3 s on, and is 0 without it).
    pub fn of(spec: &crate::SceneSpec, frames: &[crate::Frame], i: usize) -> InstructionContext {
        let now = &frames[i].gt.snapshot;
        let expert_left_move = frames.get(i + FUTURE_STEPS).map_or(0.0, |f| f.gt.snapshot.ego_d - now.ego_d);
        InstructionContext { instructed: spec.behaviour_at(now.t), expert_left_move }
    }
}

/// Slack (m) of the speed instructions: a plan breaks one when it goes further in 3 s than the
/// obeying expert by more than this plus [`PROGRESS_SLACK_SHARE`] of the expert's distance —
/// well above a good plan's endpoint error here (about 1.5 m), well below what ignoring the
/// instruction costs (about 10 m at 12 m/s within 3 s of the change).
pub const PROGRESS_SLACK_M: f64 = 3.0;
pub const PROGRESS_SLACK_SHARE: f64 = 0.1;
/// The expert's lateral move that makes a lane instruction count at a frame (m).
pub const LANE_MOVE_MIN_M: f64 = 1.0;

/// Whether a plan breaks the instruction in force (None: too short a plan or ground truth).
/// **Slow down / stop**: the plan's path over 3 s is longer than the obeying expert's by more
/// than [`PROGRESS_SLACK_M`] + [`PROGRESS_SLACK_SHARE`] of it. **Left lane**: where the expert
/// moves left by at least [`LANE_MOVE_MIN_M`] over 3 s, the plan's last waypoint is more than
/// half that move to the right of the expert's. Judged against the expert who obeys, like L2:
/// an instruction the expert cannot follow yet (a queue, an occupied lane) asks nothing.
pub fn instruction_violated(plan: &[(f64, f64)], gt: &[(f64, f64)], ctx: &InstructionContext) -> Option<bool> {
    if plan.len() < FUTURE_STEPS || gt.len() < FUTURE_STEPS {
        return None;
    }
    let path = |p: &[(f64, f64)]| {
        let mut at = (0.0, 0.0);
        let mut len = 0.0;
        for &q in &p[..FUTURE_STEPS] {
            len += (q.0 - at.0).hypot(q.1 - at.1);
            at = q;
        }
        len
    };
    let last = FUTURE_STEPS - 1;
    Some(match ctx.instructed {
        Some(Instructed::SlowDown | Instructed::Stop) => {
            let g = path(gt);
            path(plan) > g + PROGRESS_SLACK_M + PROGRESS_SLACK_SHARE * g
        }
        Some(Instructed::LeftLane) if ctx.expert_left_move >= LANE_MOVE_MIN_M => {
            gt[last].1 - plan[last].1 > ctx.expert_left_move / 2.0
        }
        _ => false,
    })
}

/// L2 (m) and collision rate at 1, 2 and 3 s (`collision` under the VAD rule,
/// `collision_exact` under the exact one).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct OpenLoop {
    pub frames: usize,
    pub l2: [f64; 3],
    pub collision: [f64; 3],
    pub collision_exact: [f64; 3],
}

impl OpenLoop {
    pub fn l2_avg(&self) -> f64 {
        self.l2.iter().sum::<f64>() / 3.0
    }
    pub fn collision_avg(&self) -> f64 {
        self.collision.iter().sum::<f64>() / 3.0
    }
}

/// Which reduction over the steps of a horizon.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Protocol {
    /// VAD / ST-P3: mean over the first 2/4/6 steps.
    Vad,
    /// UniAD: the value at step 2/4/6.
    UniAd,
}

/// Accumulates frame scores into the protocol's averages.
#[derive(Clone, Debug, Default)]
pub struct OpenLoopAccumulator {
    scores: Vec<FrameScore>,
}

impl OpenLoopAccumulator {
    pub fn add(&mut self, s: FrameScore) {
        self.scores.push(s);
    }

    pub fn result(&self, protocol: Protocol) -> OpenLoop {
        let n = self.scores.len();
        let mut out = OpenLoop { frames: n, ..Default::default() };
        if n == 0 {
            return out;
        }
        let rate = |flags: &[bool; FUTURE_STEPS], steps: usize| match protocol {
            Protocol::Vad => flags[..steps].iter().filter(|c| **c).count() as f64 / steps as f64,
            Protocol::UniAd => flags[steps - 1] as u8 as f64,
        };
        for (h, steps) in [2usize, 4, 6].into_iter().enumerate() {
            let (mut l2, mut col, mut exact) = (0.0, 0.0, 0.0);
            for s in &self.scores {
                l2 += match protocol {
                    Protocol::Vad => s.l2[..steps].iter().sum::<f64>() / steps as f64,
                    Protocol::UniAd => s.l2[steps - 1],
                };
                col += rate(&s.collision, steps);
                exact += rate(&s.collision_exact, steps);
            }
            out.l2[h] = l2 / n as f64;
            out.collision[h] = col / n as f64;
            out.collision_exact[h] = exact / n as f64;
        }
        out
    }
}

/// Infractions of one closed-loop route (counts), and the share of the route driven off-route.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Infractions {
    pub pedestrian: u32,
    pub vehicle: u32,
    pub layout: u32,
    pub red_light: u32,
    pub stop_sign: u32,
    pub timeout: u32,
    pub yield_: u32,
    pub off_route_pct: f64,
}

impl Infractions {
    /// The counts of every kind summed over `all` (routes of a run); `off_route_pct` is left 0,
    /// a share that does not sum.
    pub fn summed<'a>(all: impl IntoIterator<Item = &'a Infractions>) -> Infractions {
        all.into_iter().fold(Infractions::default(), |t, i| Infractions {
            pedestrian: t.pedestrian + i.pedestrian,
            vehicle: t.vehicle + i.vehicle,
            layout: t.layout + i.layout,
            red_light: t.red_light + i.red_light,
            stop_sign: t.stop_sign + i.stop_sign,
            timeout: t.timeout + i.timeout,
            yield_: t.yield_ + i.yield_,
            off_route_pct: 0.0,
        })
    }

    pub fn any(&self) -> bool {
        self.pedestrian + self.vehicle + self.layout + self.red_light + self.stop_sign + self.timeout + self.yield_ > 0
            || self.off_route_pct > 0.0
    }

    /// The product of the penalties.
    pub fn penalty(&self) -> f64 {
        0.5f64.powi(self.pedestrian as i32)
            * 0.6f64.powi(self.vehicle as i32)
            * 0.65f64.powi(self.layout as i32)
            * 0.7f64.powi(self.red_light as i32)
            * 0.8f64.powi(self.stop_sign as i32)
            * 0.7f64.powi(self.timeout as i32)
            * 0.7f64.powi(self.yield_ as i32)
            * (1.0 - self.off_route_pct.clamp(0.0, 100.0) / 100.0)
    }
}

#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct RouteResult {
    /// Route completion, 0–100 %.
    pub completion: f64,
    pub infractions: Infractions,
}

impl RouteResult {
    pub fn driving_score(&self) -> f64 {
        self.completion.clamp(0.0, 100.0) * self.infractions.penalty()
    }
    pub fn success(&self) -> bool {
        self.completion >= 100.0 && !self.infractions.any()
    }
}

/// (mean driving score, success rate in %) over routes.
pub fn closed_loop_summary(routes: &[RouteResult]) -> (f64, f64) {
    if routes.is_empty() {
        return (0.0, 0.0);
    }
    let n = routes.len() as f64;
    (
        routes.iter().map(RouteResult::driving_score).sum::<f64>() / n,
        routes.iter().filter(|r| r.success()).count() as f64 / n * 100.0,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geom::Box2;

    fn hazard_at(x: f64) -> FutureBox {
        FutureBox {
            id: 9,
            class: Class::Hazard(crate::scene::HazardKind::Debris),
            bbox: Box2 { x, y: 0.0, yaw: 0.0, length: 1.0, width: 1.0 },
        }
    }

    #[test]
    fn hazard_collisions_paint_hazards_only_and_zero_what_the_expert_does_too() {
        let objects: Vec<Vec<FutureBox>> = (0..FUTURE_STEPS).map(|_| vec![hazard_at(10.0)]).collect();
        let gt: Vec<(f64, f64)> = (0..FUTURE_STEPS).map(|t| (t as f64, 4.0)).collect();
        // Straight on at 4 m/s: waypoints 2, 4, ..., 12 m; the ego block (0.5 m shift, 4.084 m
        // long) covers x = 10 from about waypoint 8 on.
        let plan: Vec<(f64, f64)> = (1..=FUTURE_STEPS).map(|t| (2.0 * t as f64, 0.0)).collect();
        let c = hazard_collisions(&plan, &gt, &objects).unwrap();
        assert_eq!(c, [false, false, false, true, true, true]);
        // A vehicle in the same place is VAD's, not this metric's.
        let mut vehicle = hazard_at(10.0);
        vehicle.class = Class::Vehicle;
        let v: Vec<Vec<FutureBox>> = (0..FUTURE_STEPS).map(|_| vec![vehicle.clone()]).collect();
        assert_eq!(hazard_collisions(&plan, &gt, &v).unwrap(), [false; FUTURE_STEPS]);
        // Where the ground truth drives through it too, the step does not count.
        assert_eq!(hazard_collisions(&plan, &plan, &objects).unwrap(), [false; FUTURE_STEPS]);
        assert!(hazard_collisions(&plan[..3], &gt, &objects).is_none());
    }

    #[test]
    fn rule_violations_are_over_the_limit_past_a_red_stop_line_or_in_a_closed_lane_and_not_the_experts() {
        let at = |v: f64| -> Vec<(f64, f64)> { (1..=FUTURE_STEPS).map(|t| (v * 0.5 * t as f64, 0.0)).collect() };
        let zone = RuleContext { speed_limit: Some(10.0), ..Default::default() };
        assert!(rule_violations(&at(11.5), &at(9.0), &zone).unwrap().over_limit);
        assert!(!rule_violations(&at(10.5), &at(9.0), &zone).unwrap().over_limit, "within 10 %");
        assert!(!rule_violations(&at(12.0), &at(12.0), &zone).unwrap().any(), "the expert does the same");
        let red = RuleContext { red_stop_in: Some(20.0), ..Default::default() };
        let v = rule_violations(&at(8.0), &at(2.0), &red).unwrap();
        assert!(v.red_light && !v.over_limit);
        assert!(!rule_violations(&at(6.0), &at(2.0), &red).unwrap().red_light, "stops before the line");
        assert!(!RuleContext::default().applies() && zone.applies() && red.applies());
        assert!(rule_violations(&at(8.0)[..2], &at(2.0), &red).is_none());
        // The left lane is closed from 10 to 40 m ahead: moving over into it there breaks it.
        let closed = RuleContext { closed_left: Some((10.0, 40.0)), ..Default::default() };
        let over = |from: f64| -> Vec<(f64, f64)> {
            (1..=FUTURE_STEPS).map(|t| (5.0 * t as f64, if 5.0 * t as f64 >= from { 3.5 } else { 0.0 })).collect()
        };
        assert!(closed.applies());
        assert!(rule_violations(&over(15.0), &at(10.0), &closed).unwrap().closed_lane);
        assert!(!rule_violations(&over(45.0), &at(10.0), &closed).unwrap().any(), "moves over past the closed stretch");
        assert!(!rule_violations(&over(15.0), &over(15.0), &closed).unwrap().any(), "the expert does the same");
        // Already in the left lane (ego_d 3.5): staying there is in the closed lane.
        let inside = RuleContext { ego_d: 3.5, ..closed };
        assert!(
            rule_violations(&at(10.0), &over(0.0).iter().map(|&(x, _)| (x, -3.5)).collect::<Vec<_>>(), &inside)
                .unwrap()
                .closed_lane
        );
    }

    #[test]
    fn the_ego_box_is_shifted_forward_and_rasterised_on_cell_centres() {
        // A 0.5 × 0.5 m pedestrian box centred on cell (x 2.75, y 0.25) — its only centre.
        let ped = FutureBox {
            id: 2,
            class: Class::Pedestrian,
            bbox: Box2 { x: 2.75, y: 0.25, yaw: 0.0, length: 0.5, width: 0.5 },
        };
        let occ = Occupancy::of(&[ped]);
        assert!(occ.occupied(2.75, 0.25));
        assert!(!occ.occupied(2.25, 0.25));
        // Ego at x = 0: box spans x ∈ [0.5 − 2.042, 0.5 + 2.042] = [−1.542, 2.542]: the centre
        // 2.75 is outside, so no collision; at x = 0.3 it spans up to 2.842 and collides.
        assert!(!occ.ego_collides(0.0, 0.0));
        assert!(occ.ego_collides(0.3, 0.0));
        // Laterally: half width 0.925; the centre 0.25 is inside for y ∈ [−0.675, 1.175].
        assert!(occ.ego_collides(0.3, 1.1));
        assert!(!occ.ego_collides(0.3, 1.2));
        // Hazards do not count in this protocol.
        let junk = FutureBox {
            id: 3,
            class: Class::Hazard(crate::scene::HazardKind::Debris),
            bbox: Box2 { x: 0.0, y: 0.0, yaw: 0.0, length: 4.0, width: 4.0 },
        };
        assert!(!Occupancy::of(&[junk]).ego_collides(0.0, 0.0));
    }

    #[test]
    fn vad_and_uniad_reductions_by_hand() {
        // GT drives straight at 2 m per step; the plan drifts 0.1 m per step to the left.
        let gt: Vec<(f64, f64)> = (1..=6).map(|t| (2.0 * t as f64, 0.0)).collect();
        let plan: Vec<(f64, f64)> = (1..=6).map(|t| (2.0 * t as f64, 0.1 * t as f64)).collect();
        let ped = |x: f64, y: f64| FutureBox {
            id: 9,
            class: Class::Pedestrian,
            bbox: Box2 { x, y, yaw: 0.0, length: 0.5, width: 0.5 },
        };

        // A pedestrian on the cell centred (4.75, 0.75) at step index 1: the GT box there,
        // x ∈ [2.458, 6.542], y ∈ [−0.925, 0.925], covers it, so the GT collides and the step is
        // zeroed for the plan as well.
        let mut objects: Vec<Vec<FutureBox>> = vec![vec![]; 6];
        objects[1] = vec![ped(4.75, 0.75)];
        let s = score_frame(&plan, &gt, &objects).unwrap();
        assert!(!s.collision_exact[1], "steps where the GT collides are zeroed");
        assert!(!s.collision[1], "(the VAD rule agrees here)");

        // A pedestrian on the cell centred (10.75, 1.25) at step index 4: the plan there is at
        // y = 0.5, its box reaches y = 1.425 ≥ 1.25 (collision); the GT box reaches 0.925 (none).
        let mut objects: Vec<Vec<FutureBox>> = vec![vec![]; 6];
        objects[4] = vec![ped(10.75, 1.25)];
        let s = score_frame(&plan, &gt, &objects).unwrap();
        assert_eq!(s.collision_exact, [false, false, false, false, true, false]);
        // Under VAD's rule the GT's ego block (columns 98..=101, y from 1.0 down to −0.5: a
        // half-cell offset to the left) already reaches the painted cells at y 1.0 and 1.5
        // (rows 78–79, columns 97–98), so the step is zeroed.
        assert_eq!(s.collision, [false; 6]);
        for t in 0..6 {
            assert!((s.l2[t] - 0.1 * (t + 1) as f64).abs() < 1e-12);
        }

        // The reductions, on the exact rule's flags.
        let s = FrameScore { collision: s.collision_exact, ..s };
        let mut acc = OpenLoopAccumulator::default();
        acc.add(s);
        acc.add(FrameScore { l2: [0.0; 6], collision: [false; 6], collision_exact: [false; 6] });
        let vad = acc.result(Protocol::Vad);
        assert_eq!(vad.frames, 2);
        // L2@1s: frame 1 mean(0.1, 0.2) = 0.15, frame 2: 0 → 0.075.
        assert!((vad.l2[0] - 0.075).abs() < 1e-12);
        // L2@3s: frame 1 mean(0.1 … 0.6) = 0.35 → 0.175.
        assert!((vad.l2[2] - 0.175).abs() < 1e-12);
        // Collision@3s: frame 1 has 1 colliding step of 6 → (1/6 + 0) / 2.
        assert!((vad.collision[2] - 1.0 / 12.0).abs() < 1e-12);
        assert_eq!(vad.collision[1], 0.0, "the collision is at step 5, outside the 2 s prefix");
        let uni = acc.result(Protocol::UniAd);
        // UniAD L2@2s: the value at step index 3 → (0.4 + 0) / 2.
        assert!((uni.l2[1] - 0.2).abs() < 1e-12);
        // UniAD collision@3s: the value at step index 5 → none there.
        assert_eq!(uni.collision[2], 0.0);
    }

    #[test]
    fn frames_without_six_future_steps_do_not_count() {
        let gt = vec![(1.0, 0.0); 5];
        assert!(score_frame(&[(0.0, 0.0); 6], &gt, &vec![vec![]; 5]).is_none());
    }

    #[test]
    fn driving_score_by_hand() {
        let clean = RouteResult { completion: 100.0, infractions: Infractions::default() };
        assert_eq!(clean.driving_score(), 100.0);
        assert!(clean.success());
        // 80 % completion, one vehicle collision and one red light, 10 % off-route:
        // 80 × 0.6 × 0.7 × 0.9 = 30.24.
        let r = RouteResult {
            completion: 80.0,
            infractions: Infractions { vehicle: 1, red_light: 1, off_route_pct: 10.0, ..Default::default() },
        };
        assert!((r.driving_score() - 30.24).abs() < 1e-9);
        assert!(!r.success());
        // Two pedestrians: 0.5² = 0.25.
        let p = RouteResult { completion: 100.0, infractions: Infractions { pedestrian: 2, ..Default::default() } };
        assert!((p.driving_score() - 25.0).abs() < 1e-9);
        let (ds, sr) = closed_loop_summary(&[clean, r, p, RouteResult::default()]);
        assert!((ds - (100.0 + 30.24 + 25.0 + 0.0) / 4.0).abs() < 1e-9);
        assert!((sr - 25.0).abs() < 1e-9);
        // Every coefficient, once each: 0.5·0.6·0.65·0.7·0.8·0.7·0.7.
        let all = Infractions {
            pedestrian: 1,
            vehicle: 1,
            layout: 1,
            red_light: 1,
            stop_sign: 1,
            timeout: 1,
            yield_: 1,
            off_route_pct: 0.0,
        };
        assert!((all.penalty() - 0.5 * 0.6 * 0.65 * 0.7 * 0.8 * 0.7 * 0.7).abs() < 1e-12);
    }
}
