//! Closed loop: the ego follows a planner's trajectory through the world, and its infractions
//! are counted as Bench2Drive counts them.

use std::collections::HashSet;

use crate::frame::{FUTURE_STEPS, Frame, event_time_ns, ground_truth, render_bev, tokenize};
use crate::metrics::{Infractions, RouteResult};
use crate::rng::Rng;
use crate::scene::*;
use crate::sim::{Class, Snapshot, World};

/// The share of the expert's distance a route asks for (the expert completes it with slack).
pub const ROUTE_TARGET: f64 = 0.9;

/// What a closed-loop infraction was, with its Bench2Drive penalty factor.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum InfractionKind {
    PedestrianCollision,
    VehicleCollision,
    LayoutCollision,
    RedLight,
    FailureToYield,
    /// The route was not completed in the scene's time.
    Timeout,
}

impl InfractionKind {
    pub fn penalty(self) -> f64 {
        match self {
            InfractionKind::PedestrianCollision => 0.5,
            InfractionKind::VehicleCollision => 0.6,
            InfractionKind::LayoutCollision => 0.65,
            InfractionKind::RedLight => 0.7,
            InfractionKind::FailureToYield => 0.7,
            InfractionKind::Timeout => 0.7,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            InfractionKind::PedestrianCollision => "collision (pedestrian)",
            InfractionKind::VehicleCollision => "collision (vehicle)",
            InfractionKind::LayoutCollision => "collision (static)",
            InfractionKind::RedLight => "red light",
            InfractionKind::FailureToYield => "failure to yield",
            InfractionKind::Timeout => "route timeout",
        }
    }
}

/// One infraction: the frame it happened at (the frame whose control output led to it) and
/// what it was.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Infraction {
    pub frame: usize,
    pub kind: InfractionKind,
    /// The object involved, for collisions and failures to yield.
    pub object: Option<u32>,
}

/// A route driven frame by frame: the world with the ego under outside control, the
/// infractions so far and the route's progress. `Clone` is the fork: the oracle and policy
/// rollouts copy it to try candidate plans without touching the run.
#[derive(Clone)]
pub struct ClosedLoop<'a> {
    spec: &'a SceneSpec,
    world: World<'a>,
    target: f64,
    inf: Infractions,
    events: Vec<Infraction>,
    hit: HashSet<u32>,
    yielded: HashSet<u32>,
    travelled: f64,
    off_route: f64,
    best_s: f64,
    history: Vec<Snapshot>,
    frame: usize,
}

impl<'a> ClosedLoop<'a> {
    pub fn new(spec: &'a SceneSpec) -> ClosedLoop<'a> {
        // The expert's distance over the scene defines the route to complete.
        let expert = crate::frame::rollout(spec);
        let target = (expert.last().map_or(0.0, |s| s.ego_s) * ROUTE_TARGET).max(1.0);
        let world = World::new(spec);
        let history = vec![world.snapshot()];
        ClosedLoop {
            spec,
            world,
            target,
            inf: Infractions::default(),
            events: Vec::new(),
            hit: HashSet::new(),
            yielded: HashSet::new(),
            travelled: 0.0,
            off_route: 0.0,
            best_s: 0.0,
            history,
            frame: 0,
        }
    }

    /// The scene's token (its name in logs and datasets).
    pub fn scene(&self) -> String {
        self.spec.token()
    }

    /// The index of the frame to drive next.
    pub fn frame_index(&self) -> usize {
        self.frame
    }

    /// Every frame of the scene has been driven.
    pub fn done(&self) -> bool {
        self.frame >= FRAMES_PER_SCENE
    }

    /// The ego's pose now (world frame).
    pub fn ego_pose(&self) -> crate::geom::Pose {
        self.world.ego_pose
    }

    /// The frame the planner sees now: sensors rendered from the current state. Closed loop
    /// has no future ground truth, so the frame carries the current state only.
    pub fn frame(&self) -> Frame {
        let i = self.frame;
        let snap = &self.history[i];
        let mut rng = Rng::derive(self.spec.seed ^ (i as u64) << 32, "sensor");
        let text = self.spec.instruction_at(snap.t).to_string();
        let mut gt = ground_truth(&self.history, i);
        gt.ego_future.clear();
        gt.objects_future.clear();
        Frame {
            scene: self.spec.token(),
            index: i,
            event_time_ns: event_time_ns(self.spec.index, i),
            bev: render_bev(self.spec, snap, i.checked_sub(1).map(|p| &self.history[p]), &mut rng),
            instruction: tokenize(&text),
            instruction_text: text,
            ego_speed: snap.ego_v as f32,
            command: self.spec.command,
            gt,
        }
    }

    /// The frame the planner sees now ([`Self::frame`]), labelled with what the privileged
    /// expert would drive from this state: its own 6 future steps and every object's, as an
    /// open-loop frame has them. The expert drives a fork; the run is untouched. The training
    /// sample of DAgger and DART (frames off the expert's own path).
    pub fn labelled_frame(&self) -> Frame {
        let mut f = self.frame();
        let mut w = self.world.clone();
        w.expert_takes_over();
        let mut snaps = Vec::with_capacity(FUTURE_STEPS + 1);
        snaps.push(self.history[self.frame].clone());
        for _ in 0..FUTURE_STEPS {
            w.step_expert();
            snaps.push(w.snapshot());
        }
        f.gt = ground_truth(&snaps, 0);
        f
    }

    /// Follow `plan` (6 waypoints in the current ego frame, 0.5 s apart; empty: brake) for
    /// one keyframe and count what happens. Returns the infractions of this step.
    pub fn step(&mut self, plan: &[(f64, f64)]) -> &[Infraction] {
        let first_new = self.events.len();
        let frame = self.frame;
        let w = &mut self.world;
        let before = (w.ego_pose, w.ego_s, w.t);
        w.step_closed_loop(plan);
        let step = (w.ego_pose.x - before.0.x).hypot(w.ego_pose.y - before.0.y);
        self.travelled += step;
        // Off the route's lanes, or in a closed lane (Bench2Drive's "outside route lanes").
        let in_closed_lane = w.ego_d > crate::scene::LANE_WIDTH / 2.0 && self.spec.left_lane_closed_at(w.ego_s);
        if w.ego_d.abs() > 4.0 || in_closed_lane {
            self.off_route += step;
        }
        self.best_s = self.best_s.max(w.ego_s);
        // Collisions (each object once).
        let ego = w.ego_box();
        for o in w.snapshot().objects {
            if self.hit.contains(&o.id) || !ego.overlaps(&o.bbox) {
                continue;
            }
            self.hit.insert(o.id);
            let kind = match o.class {
                Class::Pedestrian => {
                    self.inf.pedestrian += 1;
                    InfractionKind::PedestrianCollision
                }
                Class::Vehicle => {
                    self.inf.vehicle += 1;
                    InfractionKind::VehicleCollision
                }
                Class::Hazard(_) => {
                    self.inf.layout += 1;
                    InfractionKind::LayoutCollision
                }
            };
            self.events.push(Infraction { frame, kind, object: Some(o.id) });
        }
        // Red light: the front crossed the stop line while red.
        if let Some(light) = &self.spec.light {
            let front_before = before.1 + crate::sim::EGO_LENGTH / 2.0;
            let front_now = w.ego_s + crate::sim::EGO_LENGTH / 2.0;
            if front_before < light.s_stop && front_now >= light.s_stop && light.state(before.2) == LightState::Red {
                self.inf.red_light += 1;
                self.events.push(Infraction { frame, kind: InfractionKind::RedLight, object: None });
            }
        }
        // Failure to yield: on the crosswalk while a pedestrian is on it in front of the ego.
        if let Some(cw) = self.spec.crosswalk
            && (w.ego_s - cw).abs() < 2.0
        {
            for a in w.agents.iter().filter(|a| a.active && a.class == Class::Pedestrian) {
                if (a.d - w.ego_d).abs() < 4.0 && !self.yielded.contains(&a.id) && !self.hit.contains(&a.id) {
                    self.yielded.insert(a.id);
                    self.inf.yield_ += 1;
                    self.events.push(Infraction { frame, kind: InfractionKind::FailureToYield, object: Some(a.id) });
                }
            }
        }
        self.frame += 1;
        if !self.done() {
            self.history.push(self.world.snapshot());
        }
        &self.events[first_new..]
    }

    /// Every infraction so far, in order (the route timeout, if any, only in [`Self::result`]).
    pub fn infractions(&self) -> &[Infraction] {
        &self.events
    }

    /// The route's result so far: completion, infractions (a route not completed counts a
    /// timeout) and the share driven off-route.
    pub fn result(&self) -> RouteResult {
        let mut inf = self.inf;
        let completion = (self.best_s / self.target * 100.0).min(100.0);
        if completion < 100.0 {
            inf.timeout += 1;
        }
        inf.off_route_pct = if self.travelled > 0.0 { self.off_route / self.travelled * 100.0 } else { 0.0 };
        RouteResult { completion, infractions: inf }
    }
}

/// Drive a scene closed-loop: every keyframe the planner sees the current frame and returns 6
/// waypoints (ego frame, 0.5 s apart); the ego follows them for one keyframe.
pub fn run_closed_loop(spec: &SceneSpec, planner: &mut dyn FnMut(&Frame) -> Vec<(f64, f64)>) -> RouteResult {
    let mut cl = ClosedLoop::new(spec);
    while !cl.done() {
        let frame = cl.frame();
        let plan = planner(&frame);
        cl.step(&plan);
    }
    cl.result()
}
