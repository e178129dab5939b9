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
            Action::Refresh { period_frames } => {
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
