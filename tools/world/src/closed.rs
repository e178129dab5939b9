//! Closed loop: the ego follows a planner's trajectory through the world, and its infractions
//! are counted as Bench2Drive counts them.

use std::collections::HashSet;

use crate::frame::{Frame, event_time_ns, ground_truth, render_bev, tokenize};
use crate::metrics::{Infractions, RouteResult};
use crate::rng::Rng;
use crate::scene::*;
use crate::sim::{Class, Snapshot, World};

/// The share of the expert's distance a route asks for (the expert completes it with slack).
pub const ROUTE_TARGET: f64 = 0.9;

/// Drive a scene closed-loop: every keyframe the planner sees the current frame and returns 6
/// waypoints (ego frame, 0.5 s apart); the ego follows them for one keyframe.
pub fn run_closed_loop(spec: &SceneSpec, planner: &mut dyn FnMut(&Frame) -> Vec<(f64, f64)>) -> RouteResult {
    // The expert's distance over the scene defines the route to complete.
    let expert = crate::frame::rollout(spec);
    let target = (expert.last().map_or(0.0, |s| s.ego_s) * ROUTE_TARGET).max(1.0);

    let mut w = World::new(spec);
    let mut inf = Infractions::default();
    let mut hit: HashSet<u32> = HashSet::new();
    let mut yielded: HashSet<u32> = HashSet::new();
    let (mut travelled, mut off_route) = (0.0, 0.0);
    let mut best_s: f64 = 0.0;
    let mut history: Vec<Snapshot> = Vec::new();
    for i in 0..FRAMES_PER_SCENE {
        let snap = w.snapshot();
        history.push(snap.clone());
        let mut rng = Rng::derive(spec.seed ^ (i as u64) << 32, "sensor");
        let text = spec.instruction_at(snap.t).to_string();
        // Closed loop has no future ground truth: the frame carries the current state only.
        let mut gt = ground_truth(&history, i);
        gt.ego_future.clear();
        gt.objects_future.clear();
        let frame = Frame {
            scene: spec.token(),
            index: i,
            event_time_ns: event_time_ns(spec.index, i),
            bev: render_bev(spec, &snap, i.checked_sub(1).map(|p| &history[p]), &mut rng),
            instruction: tokenize(&text),
            instruction_text: text,
            ego_speed: snap.ego_v as f32,
            command: spec.command,
            gt,
        };
        let plan = planner(&frame);
        let before = (w.ego_pose, w.ego_s, w.t);
        w.step_closed_loop(&plan);
        let step = (w.ego_pose.x - before.0.x).hypot(w.ego_pose.y - before.0.y);
        travelled += step;
        if w.ego_d.abs() > 4.0 {
            off_route += step;
        }
        best_s = best_s.max(w.ego_s);
        // Collisions (each object once).
        let ego = w.ego_box();
        for o in w.snapshot().objects {
            if hit.contains(&o.id) || !ego.overlaps(&o.bbox) {
                continue;
            }
            hit.insert(o.id);
            match o.class {
                Class::Pedestrian => inf.pedestrian += 1,
                Class::Vehicle => inf.vehicle += 1,
                Class::Hazard(_) => inf.layout += 1,
            }
        }
        // Red light: the front crossed the stop line while red.
        if let Some(light) = &spec.light {
            let front_before = before.1 + crate::sim::EGO_LENGTH / 2.0;
            let front_now = w.ego_s + crate::sim::EGO_LENGTH / 2.0;
            if front_before < light.s_stop && front_now >= light.s_stop && light.state(before.2) == LightState::Red {
                inf.red_light += 1;
            }
        }
        // Failure to yield: on the crosswalk while a pedestrian is on it in front of the ego.
        if let Some(cw) = spec.crosswalk
            && (w.ego_s - cw).abs() < 2.0
        {
            for a in w.agents.iter().filter(|a| a.active && a.class == Class::Pedestrian) {
                if (a.d - w.ego_d).abs() < 4.0 && !yielded.contains(&a.id) && !hit.contains(&a.id) {
                    yielded.insert(a.id);
                    inf.yield_ += 1;
                }
            }
        }
    }
    let completion = (best_s / target * 100.0).min(100.0);
    if completion < 100.0 {
        inf.timeout += 1;
    }
    inf.off_route_pct = if travelled > 0.0 { off_route / travelled * 100.0 } else { 0.0 };
    RouteResult { completion, infractions: inf }
}
