//! `drivingagent run <stack> --closed-loop`: the world's ego is driven by the scheduler's
//! control output. Every frame the scheduler sees the frame rendered from the current world
//! state, steps (reusing, refreshing or skipping tools by its plan) and publishes a trajectory;
//! the ego follows it for one keyframe with the world's pure-pursuit controller, as the
//! closed-loop baseline does, and Bench2Drive's infractions are counted with the frame that led
//! to them. A frame without a fresh control output (the scheduler's held fallback) keeps
//! driving on the last fresh trajectory, moved into the current ego frame and advanced by the
//! frames since, as a vehicle would; such frames are counted.
//!
//! In theoretical mode the run is deterministic: the same routes give the same decisions and
//! byte-identical logs at any replay speed. The oracle rolls every candidate plan out on forks
//! of the scheduler *and of the world* ([`ClosedLoop`] is `Clone`) and keeps the one with the
//! best driving score over its window.

use std::path::Path;

use drivingagent_scheduler::oracle::{self, Rollout};
use drivingagent_scheduler::{Executor, FrameRecord, Graph, Scheduler, StreamFrame};
use drivingagent_world::SceneSpec;
use drivingagent_world::closed::{ClosedLoop, Infraction, InfractionKind};
use drivingagent_world::geom::Pose;
use drivingagent_world::metrics::{RouteResult, closed_loop_summary};

use crate::run::{RunOpts, Sinks, pace_to_event_time, to_stream};

/// A fresh trajectory: the pose it was planned from, its frame, its waypoints (that pose's
/// frame).
type Planned = (Pose, usize, Vec<(f64, f64)>);

/// The trajectory the ego follows: the fresh control output, or the held last one.
#[derive(Clone, Debug, Default)]
pub struct HeldControl {
    /// The last fresh trajectory.
    last: Option<Planned>,
    /// Frames driven on a held trajectory.
    pub held_frames: u64,
}

impl HeldControl {
    /// The waypoints (current ego frame) to follow at `frame`, the ego at `pose`.
    pub fn plan(&mut self, rec: &FrameRecord, pose: Pose, frame: usize) -> Vec<(f64, f64)> {
        if rec.control_field.is_some()
            && let Some(wps) = crate::run::waypoints(&rec.control)
        {
            self.last = Some((pose, frame, wps.clone()));
            return wps;
        }
        self.held_frames += 1;
        match &self.last {
            // Waypoints are 0.5 s apart, one per frame: drop the ones already driven.
            Some((from, at, wps)) => wps
                .iter()
                .skip(frame.saturating_sub(*at))
                .map(|&(x, y)| {
                    let (wx, wy) = from.to_world(x, y);
                    pose.to_local(wx, wy)
                })
                .collect(),
            // Nothing planned yet: brake.
            None => Vec::new(),
        }
    }
}

/// One route driven closed-loop.
#[derive(Clone, Debug)]
pub struct RouteLog {
    pub scene: String,
    pub frames: usize,
    pub result: RouteResult,
    pub infractions: Vec<Infraction>,
    pub held_frames: u64,
}

/// Every route of a closed-loop run.
#[derive(Clone, Debug, Default)]
pub struct ClosedLoopReport {
    pub routes: Vec<RouteLog>,
}

impl ClosedLoopReport {
    /// (mean driving score, success rate in %).
    pub fn summary(&self) -> (f64, f64) {
        closed_loop_summary(&self.routes.iter().map(|r| r.result).collect::<Vec<_>>())
    }

    pub fn mean_completion(&self) -> f64 {
        self.routes.iter().map(|r| r.result.completion).sum::<f64>() / self.routes.len().max(1) as f64
    }

    /// Infractions of one kind over all routes (the route timeouts included).
    pub fn count(&self, kind: InfractionKind) -> usize {
        if kind == InfractionKind::Timeout {
            return self.routes.iter().map(|r| r.result.infractions.timeout as usize).sum();
        }
        self.routes.iter().map(|r| r.infractions.iter().filter(|i| i.kind == kind).count()).sum()
    }

    pub fn held_frames(&self) -> u64 {
        self.routes.iter().map(|r| r.held_frames).sum()
    }

    /// The Bench2Drive table of this run (Markdown).
    pub fn md(&self) -> String {
        let (ds, sr) = self.summary();
        let c = |k| self.count(k);
        format!(
            "\nClosed loop (Bench2Drive), {} route(s):\n\n| driving score | route completion % | success rate % | collisions ped / veh / static | red lights | failures to yield | route timeouts | held-fallback frames |\n|---|---|---|---|---|---|---|---|\n| {ds:.2} | {:.2} | {sr:.1} | {} / {} / {} | {} | {} | {} | {} |\n",
            self.routes.len(),
            self.mean_completion(),
            c(InfractionKind::PedestrianCollision),
            c(InfractionKind::VehicleCollision),
            c(InfractionKind::LayoutCollision),
            c(InfractionKind::RedLight),
            c(InfractionKind::FailureToYield),
            c(InfractionKind::Timeout),
            self.held_frames()
        )
    }

    /// `routes.csv` (one line per route) and `infractions.csv` (one line per infraction, with
    /// its frame and penalty).
    pub fn write(&self, dir: &Path) -> Result<(), String> {
        let io = |e: csv::Error| e.to_string();
        let mut routes = csv::Writer::from_path(dir.join("routes.csv")).map_err(io)?;
        routes
            .write_record([
                "scene",
                "frames",
                "driving_score",
                "completion_pct",
                "success",
                "infractions",
                "held_frames",
            ])
            .map_err(io)?;
        let mut inf = csv::Writer::from_path(dir.join("infractions.csv")).map_err(io)?;
        inf.write_record(["scene", "frame", "infraction", "penalty", "object"]).map_err(io)?;
        for r in &self.routes {
            routes
                .write_record([
                    r.scene.clone(),
                    r.frames.to_string(),
                    format!("{:.4}", r.result.driving_score()),
                    format!("{:.4}", r.result.completion),
                    r.result.success().to_string(),
                    r.infractions.len().to_string(),
                    r.held_frames.to_string(),
                ])
                .map_err(io)?;
            for i in &r.infractions {
                inf.write_record([
                    r.scene.clone(),
                    i.frame.to_string(),
                    i.kind.name().to_string(),
                    i.kind.penalty().to_string(),
                    i.object.map_or(String::new(), |o| o.to_string()),
                ])
                .map_err(io)?;
            }
            if r.result.infractions.timeout > 0 {
                inf.write_record([
                    r.scene.clone(),
                    r.frames.to_string(),
                    InfractionKind::Timeout.name().to_string(),
                    InfractionKind::Timeout.penalty().to_string(),
                    String::new(),
                ])
                .map_err(io)?;
            }
        }
        routes.flush().map_err(|e| e.to_string())?;
        inf.flush().map_err(|e| e.to_string())
    }
}

/// Drive every route of `routes` with the scheduler. With `oracle_window` the
/// oracle chooses a plan every that many frames by rolling the candidates out in closed loop.
#[allow(clippy::too_many_arguments)]
pub(crate) fn closed_loop(
    g: &Graph,
    sched: &mut Scheduler,
    exec: &mut dyn Executor,
    sinks: &mut Sinks,
    routes: &[SceneSpec],
    oracle_window: Option<usize>,
    opts: &RunOpts,
) -> Result<ClosedLoopReport, String> {
    let cands = if oracle_window.is_some() { oracle::candidates(sched) } else { Vec::new() };
    let fps_requirement = sched.settings.fps_requirement;
    let mut report = ClosedLoopReport::default();
    let mut rec = sched.record();
    let mut sf = StreamFrame::default();
    let mut pace: Option<(std::time::Instant, u64)> = None;
    'routes: for spec in routes {
        let mut cl = ClosedLoop::new(spec);
        let mut held = HeldControl::default();
        while !cl.done() {
            if opts.max_frames.is_some_and(|m| sinks.frames_done >= m) || crate::run::stop_requested() {
                report.routes.push(route_log(&cl, held.held_frames));
                break 'routes;
            }
            let frame = cl.frame();
            to_stream(g, &frame, &mut sf)?;
            if let Some(window) = oracle_window
                && frame.index % window == 0
            {
                let mut failed = None;
                let best = oracle::choose_by(sched, exec, sf.event_time_ns, fps_requirement, &cands, &mut |f, exec| {
                    rollout(g, f, exec, &cl, &held, window, &mut failed)
                });
                if let Some(e) = failed {
                    return Err(e);
                }
                oracle::install(sched, &cands[best], sf.event_time_ns);
            }
            if opts.realtime {
                pace_to_event_time(&mut pace, &sf);
            }
            // The frame arrives as a simulator's would: in a sample of the frames service.
            exec.publish_as_source(g, &sf);
            sched.step(exec, &sf, &mut rec);
            let plan = held.plan(&rec, cl.ego_pose(), frame.index);
            cl.step(&plan);
            sinks.frame(g, &rec, None, sched, exec)?;
        }
        report.routes.push(route_log(&cl, held.held_frames));
    }
    Ok(report)
}

fn route_log(cl: &ClosedLoop, held_frames: u64) -> RouteLog {
    RouteLog {
        scene: cl.scene(),
        frames: cl.frame_index(),
        result: cl.result(),
        infractions: cl.infractions().to_vec(),
        held_frames,
    }
}

/// One candidate over `window` frames on forks of the world and the held control; the cost is
/// minus the route's driving score after the window.
fn rollout(
    g: &Graph,
    sched: &mut Scheduler,
    exec: &mut dyn Executor,
    cl: &ClosedLoop,
    held: &HeldControl,
    window: usize,
    failed: &mut Option<String>,
) -> Rollout {
    let (mut cl, mut held) = (cl.clone(), held.clone());
    let mut rec = sched.record();
    let mut sf = StreamFrame::default();
    let (mut frames, mut total_ms) = (0, 0.0);
    while frames < window && !cl.done() {
        let frame = cl.frame();
        if let Err(e) = to_stream(g, &frame, &mut sf) {
            *failed = Some(e);
            break;
        }
        sched.step(exec, &sf, &mut rec);
        total_ms += rec.theoretical_ms;
        let plan = held.plan(&rec, cl.ego_pose(), frame.index);
        cl.step(&plan);
        frames += 1;
    }
    Rollout { frames, total_ms, cost: -cl.result().driving_score() }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rec(control: Option<Vec<f32>>) -> FrameRecord {
        FrameRecord {
            control_field: control.as_ref().map(|_| 0),
            control: control.unwrap_or(vec![0.0; 12]),
            ..Default::default()
        }
    }

    #[test]
    fn a_held_trajectory_is_moved_into_the_current_frame_and_advanced() {
        let mut h = HeldControl::default();
        // Nothing planned yet: brake (an empty plan), counted.
        assert!(h.plan(&rec(None), Pose::new(0.0, 0.0, 0.0), 0).is_empty());
        assert_eq!(h.held_frames, 1);
        // A fresh trajectory: 2 m per step straight ahead, planned at x = 10.
        let fresh: Vec<f32> = (1..=6).flat_map(|t| [2.0 * t as f32, 0.0]).collect();
        let p = h.plan(&rec(Some(fresh)), Pose::new(10.0, 0.0, 0.0), 1);
        assert_eq!(p[0], (2.0, 0.0));
        // Two frames later, no fresh output, the ego at x = 13 turned 90° left: the waypoints
        // from the third on (x = 16 … 22 in the world) seen from there.
        let held = h.plan(&rec(None), Pose::new(13.0, 0.0, std::f64::consts::FRAC_PI_2), 3);
        assert_eq!(h.held_frames, 2);
        assert_eq!(held.len(), 4);
        for (k, (x, y)) in held.iter().enumerate() {
            let world_x = 10.0 + 2.0 * (k + 3) as f64;
            assert!(x.abs() < 1e-9 && (y + (world_x - 13.0)).abs() < 1e-9, "{k}: ({x}, {y})");
        }
        // All consumed: brake.
        assert!(h.plan(&rec(None), Pose::new(0.0, 0.0, 0.0), 9).is_empty());
    }
}
