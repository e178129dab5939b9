//! The FPS calculator (paper §3.2.1, "FPS calculator for feedback"), in one place: the
//! prediction of a plan's theoretical compute throughput from the fixed latency table, the
//! windowed rate a run achieves (theoretical and measured), their discrepancy, and the cost
//! ratio that tells a policy how far the latency table is off on this machine.
//!
//! Every window in the scheduler and its logs is [`FPS_WINDOW`] frames long: the staleness
//! trigger waits for a plan to fill one, the summary's σ/μ is taken over them.

use drivingagent_schemas::Action;

use crate::bank::LongTerm;
use crate::graph::Graph;
use crate::plan::ResolvedPlan;

/// Frames per FPS window: the measured rate, the staleness trigger's settling time and the
/// summary's windowed σ/μ.
pub const FPS_WINDOW: usize = 16;

/// Gated tools' open rates are taken from the evidence only after this many decisions.
pub const MIN_GATE_DECISIONS: u64 = 8;

/// Frames per second of `frames` frames that took `ms` of compute in all.
pub fn fps_of(frames: usize, ms: f64) -> f64 {
    if ms > 0.0 { frames as f64 * 1000.0 / ms } else { f64::INFINITY }
}

/// The predicted theoretical compute throughput of a plan from the fixed latency table: each
/// refreshed tool costs its table latency once per `period_frames`.
pub fn predicted_fps(g: &Graph, plan: &ResolvedPlan) -> f64 {
    1000.0 / predicted_frame_ms(g, &plan.actions)
}

/// As [`predicted_fps`], with the memory bank's evidence: how often gated tools actually run,
/// and what the plan policy's own decisions cost per frame so far
/// ([`LongTerm::policy_ms_per_frame`]).
pub fn predicted_fps_with_evidence(g: &Graph, plan: &ResolvedPlan, long: &LongTerm) -> f64 {
    1000.0 / (predicted_frame_ms_with_evidence(g, &plan.actions, Some(long)) + long.policy_ms_per_frame)
}

/// Expected compute (ms) per frame of a set of actions.
pub fn predicted_frame_ms(g: &Graph, actions: &[Action]) -> f64 {
    predicted_frame_ms_with_evidence(g, actions, None)
}

/// As [`predicted_frame_ms`], with each gated tool's cost scaled by the fraction of its due
/// refreshes its activation signal let through so far ([`open_rate`], from the memory bank).
pub fn predicted_frame_ms_with_evidence(g: &Graph, actions: &[Action], evidence: Option<&LongTerm>) -> f64 {
    g.tools
        .iter()
        .zip(actions)
        .enumerate()
        .map(|(i, (t, a))| match a {
            Action::Refresh { period_frames, .. } => {
                t.latency_ms / (*period_frames).max(1) as f64 * evidence.map_or(1.0, |l| open_rate(g, l, i))
            }
            _ => 0.0,
        })
        .sum()
}

/// The fraction of a gated tool's due refreshes that ran (1 for an ungated tool, or before
/// [`MIN_GATE_DECISIONS`] decisions were seen).
pub fn open_rate(g: &Graph, long: &LongTerm, tool: usize) -> f64 {
    if g.tools[tool].gate.is_none() {
        return 1.0;
    }
    let r = &long.tools[tool];
    let seen = r.invocations + r.gated;
    if seen < MIN_GATE_DECISIONS { 1.0 } else { r.invocations as f64 / seen as f64 }
}

/// Measured over predicted rate, less one (0 when there is no finite prediction).
pub fn discrepancy(measured_fps: f64, predicted_fps: f64) -> f64 {
    if predicted_fps.is_finite() && predicted_fps > 0.0 { measured_fps / predicted_fps - 1.0 } else { 0.0 }
}

/// The cost ratio (measured over charged compute) after one more frame, an exponential average
/// with weight `gain` on the new frame. Frames with no charged or no measured compute leave it.
pub fn next_cost_ratio(ratio: f64, measured_ms: f64, theoretical_ms: f64, gain: f64) -> f64 {
    if theoretical_ms > 0.0 && measured_ms > 0.0 {
        (1.0 - gain) * ratio + gain * (measured_ms / theoretical_ms)
    } else {
        ratio
    }
}

/// The last [`FPS_WINDOW`] per-frame compute latencies (ms). No allocation.
#[derive(Clone, Debug)]
struct LatencyWindow {
    values: [f64; FPS_WINDOW],
    pos: usize,
    len: usize,
}

impl LatencyWindow {
    fn new() -> LatencyWindow {
        LatencyWindow { values: [0.0; FPS_WINDOW], pos: 0, len: 0 }
    }

    /// Push one frame's latency; the window's rate (frames / summed seconds).
    fn push(&mut self, ms: f64) -> f64 {
        self.values[self.pos] = ms;
        self.pos = (self.pos + 1) % FPS_WINDOW;
        self.len = (self.len + 1).min(FPS_WINDOW);
        fps_of(self.len, self.values[..self.len].iter().sum())
    }

    /// Add to the latency of the frame pushed last (nothing if none was).
    fn add_to_last(&mut self, ms: f64) {
        if self.len > 0 {
            let last = (self.pos + FPS_WINDOW - 1) % FPS_WINDOW;
            self.values[last] += ms;
        }
    }
}

/// The rate over the last window: what the latency table charged, and what was measured.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct WindowFps {
    pub theoretical: f64,
    pub measured: f64,
}

/// The achieved rate over the last [`FPS_WINDOW`] frames, theoretical and measured.
#[derive(Clone, Debug)]
pub struct FpsWindows {
    theoretical: LatencyWindow,
    measured: LatencyWindow,
}

impl Default for FpsWindows {
    fn default() -> Self {
        FpsWindows { theoretical: LatencyWindow::new(), measured: LatencyWindow::new() }
    }
}

impl FpsWindows {
    /// Record one frame's theoretical (latency-table) and measured compute latency.
    pub fn push(&mut self, theoretical_ms: f64, measured_ms: f64) -> WindowFps {
        WindowFps { theoretical: self.theoretical.push(theoretical_ms), measured: self.measured.push(measured_ms) }
    }

    /// Add compute charged after the frame was pushed (a plan-policy decision made after the
    /// FPS feedback) to the last frame's latencies.
    pub fn add_to_last(&mut self, theoretical_ms: f64, measured_ms: f64) {
        self.theoretical.add_to_last(theoretical_ms);
        self.measured.add_to_last(measured_ms);
    }
}

/// The longest cycle [`stagger`] lays refreshes out on (the least common multiple of the
/// periods, or this if that is longer: the phases are then chosen on this many frames).
pub const MAX_STAGGER_CYCLE: u64 = 1024;

/// Phase assignments tried one by one at most (the product of the periods to choose); beyond
/// it [`stagger`] places the tools greedily.
pub const MAX_STAGGER_SEARCH: u64 = 4096;

/// Beyond [`MAX_STAGGER_SEARCH`]: after the greedy placement, passes over the tools that each
/// re-choose one tool's phase with the others held (stopping early when none moves).
pub const STAGGER_PASSES: usize = 4;

/// Give every periodic refresh without a phase one, choosing the phases that make σ/μ of the
/// theoretical FPS per frame (the latency table's charge of each frame of one cycle, every-frame
/// refreshes included, each gated tool's scaled by its [`open_rate`] so far, as in the
/// prediction) lowest: slow refreshes of different tools are kept off the same frame
/// where that evens the frames' rates, and kept together where spreading them would only add
/// slow frames (FPS is 1000 / ms: one very slow frame among fast ones varies less than several
/// medium ones). Every assignment is tried when there are at most [`MAX_STAGGER_SEARCH`];
/// otherwise the tools are placed greedily, most expensive first, then improved one tool at a
/// time ([`STAGGER_PASSES`]). Among equally even assignments the lowest phases win. The
/// phases depend on the plan and the gate evidence only, not on when the plan came or where
/// the tools last ran: a plan renewed unchanged (and the evidence unchanged) keeps its phases.
/// Refreshes that already have a phase are kept. Deterministic; changes no period, so the
/// predicted FPS is unchanged.
pub fn stagger(g: &Graph, actions: &mut [Action], long: &LongTerm) {
    let cost = |t: usize| g.tools[t].latency_ms * open_rate(g, long, t);
    let periodic = |a: &Action| a.period().is_some_and(|p| p > 1);
    let cycle = actions.iter().filter(|a| periodic(a)).filter_map(Action::period).fold(1u64, |l, p| {
        let p = u64::from(p);
        (l / gcd(l, p)).saturating_mul(p).min(MAX_STAGGER_CYCLE)
    });
    let mut open: Vec<usize> = (0..actions.len())
        .filter(|&t| periodic(&actions[t]) && matches!(actions[t], Action::Refresh { phase_frames: None, .. }))
        .collect();
    if open.is_empty() {
        return;
    }
    open.sort_by(|&a, &b| cost(b).total_cmp(&cost(a)).then(a.cmp(&b)));
    // Every frame's charge from what is not chosen here.
    let mut fixed = vec![0.0f64; cycle as usize];
    for (t, a) in actions.iter().enumerate() {
        match a {
            Action::Refresh { period_frames, phase_frames: Some(phase) } if *period_frames > 1 => {
                add(&mut fixed, u64::from(*period_frames), u64::from(*phase), cost(t))
            }
            Action::Refresh { period_frames: 0 | 1, .. } => fixed.iter_mut().for_each(|f| *f += cost(t)),
            _ => {}
        }
    }
    let period = |t: usize| u64::from(actions[t].period().unwrap_or(1));
    let combos = open.iter().try_fold(1u64, |n, &t| n.checked_mul(period(t)).filter(|&n| n <= MAX_STAGGER_SEARCH));
    let mut load = fixed.clone();
    let chosen: Vec<u64> = if combos.is_some() {
        // Every assignment, in lexicographic order of the phases; the first best is kept.
        let mut phases = vec![0u64; open.len()];
        let mut best: Option<(f64, Vec<u64>)> = None;
        loop {
            load.copy_from_slice(&fixed);
            for (k, &t) in open.iter().enumerate() {
                add(&mut load, period(t), phases[k], cost(t));
            }
            let score = fps_cv(&load);
            if best.as_ref().is_none_or(|b| better(score, b.0)) {
                best = Some((score, phases.clone()));
            }
            // Next assignment (the last tool's phase counts fastest).
            let mut k = open.len();
            loop {
                if k == 0 {
                    return finish(actions, &open, &best.expect("one assignment at least").1);
                }
                k -= 1;
                phases[k] += 1;
                if phases[k] < period(open[k]) {
                    break;
                }
                phases[k] = 0;
            }
        }
    } else {
        let mut phases = Vec::with_capacity(open.len());
        for &t in &open {
            let phase = best_phase(&load, period(t), cost(t), None);
            add(&mut load, period(t), phase, cost(t));
            phases.push(phase);
        }
        // Then each tool again, the others held, while that evens the frames further.
        for _ in 0..STAGGER_PASSES {
            let mut improved = false;
            for (k, &t) in open.iter().enumerate() {
                add(&mut load, period(t), phases[k], -cost(t));
                let phase = best_phase(&load, period(t), cost(t), Some(phases[k]));
                improved |= phase != phases[k];
                phases[k] = phase;
                add(&mut load, period(t), phase, cost(t));
            }
            if !improved {
                break;
            }
        }
        phases
    };
    finish(actions, &open, &chosen);
}

/// The phase for a tool of `period` and cost `ms` on top of `load` that makes FPS per frame most
/// even: `keep` unless another is better beyond rounding, else the lowest of the best.
fn best_phase(load: &[f64], period: u64, ms: f64, keep: Option<u64>) -> u64 {
    let mut trial = load.to_vec();
    let mut score = |phase: u64| {
        trial.copy_from_slice(load);
        add(&mut trial, period, phase, ms);
        fps_cv(&trial)
    };
    let mut best = keep.map(|k| (score(k), k));
    for phase in 0..period.min(load.len() as u64) {
        let s = score(phase);
        if best.is_none_or(|b| better(s, b.0)) {
            best = Some((s, phase));
        }
    }
    best.map_or(0, |b| b.1)
}

fn add(load: &mut [f64], period: u64, phase: u64, ms: f64) {
    for f in (phase % period..load.len() as u64).step_by(period as usize) {
        load[f as usize] += ms;
    }
}

/// σ/μ of 1000 / ms over the frames that cost anything (more than rounding left of a cost
/// taken off again).
fn fps_cv(frame_ms: &[f64]) -> f64 {
    let (mut n, mut sum, mut sq) = (0.0, 0.0, 0.0);
    for &ms in frame_ms.iter().filter(|&&ms| ms > 1e-9) {
        let fps = 1000.0 / ms;
        n += 1.0;
        sum += fps;
        sq += fps * fps;
    }
    if n == 0.0 {
        return 0.0;
    }
    let mean = sum / n;
    (sq / n - mean * mean).max(0.0).sqrt() / mean
}

/// Lower σ/μ, beyond rounding.
fn better(a: f64, b: f64) -> bool {
    a < b - 1e-9 * b.abs().max(1e-9)
}

fn finish(actions: &mut [Action], open: &[usize], phases: &[u64]) {
    for (&t, &phase) in open.iter().zip(phases) {
        if let Action::Refresh { phase_frames, .. } = &mut actions[t] {
            *phase_frames = Some(phase as u32);
        }
    }
}

/// The latency table's charge on each frame of one cycle of a phased plan (periodic refreshes
/// without a phase are left out, every-frame refreshes counted on every frame), ungated.
pub fn phased_frame_ms(g: &Graph, actions: &[Action], cycle: usize) -> Vec<f64> {
    (0..cycle as u64)
        .map(|f| {
            actions
                .iter()
                .zip(&g.tools)
                .filter(|(a, _)| match a {
                    Action::Refresh { period_frames, phase_frames } => match phase_frames {
                        Some(phase) => f % u64::from((*period_frames).max(1)) == u64::from(*phase),
                        None => *period_frames <= 1,
                    },
                    _ => false,
                })
                .map(|(_, t)| t.latency_ms)
                .sum()
        })
        .collect()
}

fn gcd(a: u64, b: u64) -> u64 {
    if b == 0 { a } else { gcd(b, a % b) }
}
