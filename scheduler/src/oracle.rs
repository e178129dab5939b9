//! The `oracle` (evaluation only): per window of frames, the best plan found offline with
//! ground truth — every candidate plan is rolled out from a fork of the scheduler's state over
//! the window and scored; the best one that meets the FPS requirement is applied to the real
//! run (the fastest one if none meets it). It sees the future, so it is the ceiling of the
//! speed–accuracy frontier, not a deployable policy. Theoretical mode only (forks share the
//! in-process executor, which keeps no state of its own).

use drivingagent_schemas::Action;

use crate::exec::Executor;
use crate::log::FrameMetric;
use crate::plan::ResolvedPlan;
use crate::policy::Fixed;
use crate::sched::{FrameRecord, Scheduler, StreamFrame};

/// Periods tried for each optional tool of a family.
const PERIODS: [Option<u32>; 4] = [Some(1), Some(2), Some(4), None];

/// Candidate plans: per control family, its essential tools every frame and every combination
/// of periods (1, 2, 4, skip) for its other tools; external tools are skipped (they feed no
/// planner, so they cannot improve quality).
pub fn candidates(sched: &Scheduler) -> Vec<Vec<Action>> {
    let g = &sched.g;
    let mut out = Vec::new();
    for (fi, &c) in g.control.iter().enumerate() {
        let essential = g.essential(c);
        let optional: Vec<usize> = g.families[fi].iter().copied().filter(|t| !essential.contains(t)).collect();
        let combos = PERIODS.len().pow(optional.len() as u32);
        for k in 0..combos {
            let mut actions = vec![Action::Skip; g.tools.len()];
            for &t in &essential {
                actions[t] = Action::refresh(1);
            }
            let mut code = k;
            for &t in &optional {
                actions[t] = PERIODS[code % PERIODS.len()].map_or(Action::Skip, Action::refresh);
                code /= PERIODS.len();
            }
            out.push(actions);
        }
    }
    out
}

/// The window objective (lower is better): mean L2 over 1/2/3 s + 5 × the mean collision rate.
pub fn cost(m: &FrameMetric) -> f64 {
    m.l2.iter().sum::<f64>() / 3.0 + 5.0 * m.collision.iter().sum::<f64>() / 3.0
}

/// Install a plan at once (it takes effect on the current frame), counted as the decision made
/// now (see [`Scheduler::decided_at`]).
pub fn install(sched: &mut Scheduler, actions: &[Action], now_ns: u64) {
    let mut plan = ResolvedPlan::defaults(&sched.g);
    plan.actions = actions.to_vec();
    if sched.settings.stagger_phases {
        crate::fps::stagger(&sched.g, &mut plan.actions, &sched.state.bank.long);
    }
    plan.made_at_ns = now_ns;
    plan.effective_from_ns = now_ns;
    plan.source = "oracle";
    sched.set_policy(Box::new(Fixed { actions: actions.to_vec(), label: "oracle" }));
    sched.state.bank.long.active = plan;
    sched.state.bank.long.pending = None;
    sched.decided_at(now_ns);
}

/// Choose the best candidate for `window` from the scheduler's current state. `score(i, control)`
/// scores the control output of frame `i` of the window. Returns the candidate's index.
pub fn choose(
    sched: &Scheduler,
    exec: &mut dyn Executor,
    window: &[StreamFrame],
    fps_requirement: f64,
    cands: &[Vec<Action>],
    score: &mut dyn FnMut(usize, &[f32]) -> Option<FrameMetric>,
) -> usize {
    let mut rec: FrameRecord = sched.record();
    let now_ns = window.first().map_or(0, |w| w.event_time_ns);
    choose_by(sched, exec, now_ns, fps_requirement, cands, &mut |f, exec| {
        window_rollout(f, exec, window, &mut rec, score)
    })
}

/// Step `f` over the recorded frames of `window` (`rec` takes each frame's record) and score
/// it: `score(i, control)` scores the control output of frame `i` of the window; the cost is
/// the mean [`cost`] of the frames it scored (0 if none).
pub fn window_rollout(
    f: &mut Scheduler,
    exec: &mut dyn Executor,
    window: &[StreamFrame],
    rec: &mut FrameRecord,
    score: &mut dyn FnMut(usize, &[f32]) -> Option<FrameMetric>,
) -> Rollout {
    let (mut total_ms, mut total_cost, mut n) = (0.0, 0.0, 0usize);
    for (i, frame) in window.iter().enumerate() {
        f.step(exec, frame, rec);
        total_ms += rec.theoretical_ms;
        if let Some(m) = score(i, &rec.control) {
            total_cost += cost(&m);
            n += 1;
        }
    }
    Rollout { frames: window.len(), total_ms, cost: if n > 0 { total_cost / n as f64 } else { 0.0 } }
}

/// What rolling one candidate out over a window gave.
#[derive(Clone, Copy, Debug)]
pub struct Rollout {
    pub frames: usize,
    /// Σ of the frames' theoretical latency (ms).
    pub total_ms: f64,
    /// The window's cost (lower is better).
    pub cost: f64,
}

impl Rollout {
    /// The window's theoretical compute FPS (infinite for no compute).
    pub fn fps(&self) -> f64 {
        crate::fps::fps_of(self.frames, self.total_ms)
    }
}

/// Roll every candidate out from the scheduler's current state: each is installed on a fork
/// of it and `rollout` steps the fork over the window. `None` if the scheduler cannot fork.
pub fn roll_out_each(
    sched: &Scheduler,
    exec: &mut dyn Executor,
    now_ns: u64,
    cands: &[Vec<Action>],
    rollout: &mut dyn FnMut(&mut Scheduler, &mut dyn Executor) -> Rollout,
) -> Option<Vec<Rollout>> {
    let mut out = Vec::with_capacity(cands.len());
    for actions in cands {
        let mut f = sched.fork()?;
        install(&mut f, actions, now_ns);
        out.push(rollout(&mut f, exec));
    }
    Some(out)
}

/// The oracle's choice with the rollout left to the caller (open loop over recorded frames, or
/// closed loop on a fork of the world): each candidate is installed on a fork of the scheduler,
/// `rollout` steps it and scores the window; the best candidate that meets the FPS requirement
/// wins (ties: the faster), else the fastest.
pub fn choose_by(
    sched: &Scheduler,
    exec: &mut dyn Executor,
    now_ns: u64,
    fps_requirement: f64,
    cands: &[Vec<Action>],
    rollout: &mut dyn FnMut(&mut Scheduler, &mut dyn Executor) -> Rollout,
) -> usize {
    let Some(rollouts) = roll_out_each(sched, exec, now_ns, cands, rollout) else { return 0 };
    let mut best: Option<(bool, f64, f64, usize)> = None; // (meets, cost, fps, index)
    for (ci, r) in rollouts.iter().enumerate() {
        let fps = r.fps();
        let c = r.cost;
        let meets = fps >= fps_requirement;
        let better = match best {
            None => true,
            Some((bm, bc, bf, _)) => match (meets, bm) {
                (true, false) => true,
                (false, true) => false,
                (true, true) => c < bc - 1e-12 || ((c - bc).abs() <= 1e-12 && fps > bf),
                (false, false) => fps > bf,
            },
        };
        if better {
            best = Some((meets, c, fps, ci));
        }
    }
    best.map_or(0, |b| b.3)
}
