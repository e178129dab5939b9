//! The timescale memory bank (paper §3.2.1), owned by the scheduler thread: no lock, no
//! allocation per frame after warm-up (every buffer is sized from the stack at start).
//!
//! - **Long-term** (cross-frame): the active plan and a pending one, one cached entry per field
//!   (the value, the event time it was computed for, its validity), per-tool refresh and
//!   completion records, refreshes in flight.
//! - **Short-term** (the context of one plan-policy call): ego motion, scene change, background
//!   work in flight, observed latencies, recent outcomes, predicted vs measured FPS.
//!
//! It starts empty and fills from evidence.

use drivingagent_schemas::profile::Validity;

use crate::error::{ExecError, FailureCause, PlanError};
use crate::graph::Graph;
use crate::plan::ResolvedPlan;

/// Where a cached tensor lives in shared memory (kernel mode): tensor `tensor` of sample
/// `sequence` of tool `tool`'s output service. Reuse hands this reference to the next call,
/// never the bytes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ShmRef {
    /// The client's tool index whose output service holds it, or [`ShmRef::FRAMES`].
    pub tool: usize,
    pub sequence: u64,
    pub tensor: u32,
}

impl ShmRef {
    /// `tool` of a stream field: the stack's frames service, where each frame is published once.
    pub const FRAMES: usize = usize::MAX;
}

/// One field of the memory bank.
#[derive(Clone, Debug)]
pub struct Entry {
    /// A tool output's value (in-process mode; the control output in every mode). Read any
    /// field's value through [`Entry::values`].
    pub data: Vec<f32>,
    /// A stream field's value: the frame's own buffer, held by reference (never copied), so a
    /// Reuse of a frame field is free.
    pub stream: Option<crate::sched::FieldValues>,
    /// Kernel mode: the output sample holding it.
    pub shm: Option<ShmRef>,
    pub present: bool,
    /// Event time of the frame it was computed for.
    pub computed_for_ns: u64,
    pub frame: u64,
    /// Event time at which its value last changed (stream fields: compared on arrival, for the
    /// fields an `UntilInputsChange` output depends on; tool outputs: when computed).
    pub changed_ns: u64,
}

impl Entry {
    /// The field's current value: the held frame buffer of a stream field, else `data`.
    pub fn values(&self) -> &[f32] {
        match &self.stream {
            Some(v) => v.as_slice(),
            None => &self.data,
        }
    }

    /// Whether the value itself may be used for a frame at event time `now` under `rule`
    /// (present, not computed for a later frame, young enough). An `UntilInputsChange` rule
    /// also needs the producer's inputs unchanged: [`LongTerm::outputs_valid`] checks that.
    fn fresh_at(&self, rule: &Validity, now_ns: u64, now_frame: u64) -> bool {
        if !self.present || self.computed_for_ns > now_ns {
            return false;
        }
        match rule {
            Validity::CurrentFrame => self.frame == now_frame,
            Validity::MaxAgeMs(ms) => (now_ns - self.computed_for_ns) as f64 <= ms * 1e6,
            Validity::UntilInputsChange => true,
        }
    }
}

/// A refresh in flight.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct InFlight {
    pub frame: u64,
    pub for_ns: u64,
    /// Theoretical mode: the event time it lands at (dispatch + the latency-table value).
    pub lands_ns: u64,
}

/// What the bank remembers of each tool.
#[derive(Clone, Debug, Default)]
pub struct ToolRecord {
    /// When it last refreshed, on the scheduler's frame count ([`crate::exec::Now::step`]).
    pub last_refresh_step: Option<u64>,
    pub invocations: u64,
    pub completions: u64,
    pub failures: u64,
    /// Refresh asked for but degraded (inputs missing, budget, worker unavailable).
    pub degraded: u64,
    /// Refreshes not run because the activation signal was below its threshold.
    pub gated: u64,
    pub last_error: Option<ExecError>,
    /// Calls that timed out, and calls lost with their worker process.
    pub timeouts: u64,
    pub worker_losses: u64,
    /// Calls that found no shared memory for a sample (their first error is logged).
    pub exhausted: u64,
    /// Set when the tool rejected what the stack sends it (or answered what the stack does not
    /// expect): a stack or plan error; the tool is not offered again in this run.
    pub disabled: Option<ExecError>,
    /// Exponential moving average of the measured compute time (ms), when measured.
    pub observed_ms: Option<f64>,
    pub in_flight: Option<InFlight>,
}

impl ToolRecord {
    /// Fold a measured compute time (ms) into the running average, `gain` on the new value.
    pub fn observe(&mut self, ms: f64, gain: f64) {
        self.observed_ms = Some(match self.observed_ms {
            Some(prev) => (1.0 - gain) * prev + gain * ms,
            None => ms,
        });
    }

    /// Count a failed call by its cause and keep it as the last error. A rejection disables
    /// the tool (named once in the log: it is a stack or plan error, and retrying it every
    /// frame would only fail again).
    pub fn record_failure(&mut self, tool: &str, e: &ExecError) -> FailureCause {
        self.failures += 1;
        let cause = e.cause();
        match cause {
            FailureCause::Timeout => self.timeouts += 1,
            FailureCause::WorkerGone => self.worker_losses += 1,
            FailureCause::Rejected if self.disabled.is_none() => {
                tracing::error!(tool, error = %e, "disabling tool `{tool}` for this run: {e}");
                self.disabled = Some(e.clone());
            }
            FailureCause::Exhausted => {
                if self.exhausted == 0 {
                    tracing::warn!(tool, error = %e, "tool `{tool}`: {e} (further ones are counted, not logged)");
                }
                self.exhausted += 1;
            }
            FailureCause::Rejected | FailureCause::Other => {}
        }
        self.last_error = Some(e.clone());
        cause
    }
}

#[derive(Clone, Debug)]
pub struct LongTerm {
    pub entries: Vec<Entry>,
    /// Theoretical mode: outputs of a refresh in flight, computed at dispatch from that frame's
    /// inputs, landing into `entries` when event time reaches the charged latency.
    pub staged: Vec<Vec<f32>>,
    pub tools: Vec<ToolRecord>,
    pub active: ResolvedPlan,
    pub pending: Option<ResolvedPlan>,
    /// Plans made and rejected so far.
    pub plans_made: u64,
    pub plans_rejected: u64,
    pub last_rejection: Option<PlanError>,
    /// What the plan policy's decisions were charged so far, per frame on average (ms of
    /// theoretical compute; see [`crate::sched::PolicyCharge`]): the share of every frame's
    /// budget the policy itself takes, which the FPS calculator's prediction and the zero-shot
    /// policy's budget count.
    pub policy_ms_per_frame: f64,
}

impl LongTerm {
    /// Cache validity, decided here and nowhere else: whether every output of `tool` may be
    /// reused for the frame `now_frame` at event time `now_ns` — each cached value fresh under
    /// its field's validity rule, and for `UntilInputsChange` none of the tool's inputs changed
    /// since the value was computed.
    pub fn outputs_valid(&self, g: &Graph, tool: usize, now_ns: u64, now_frame: u64) -> bool {
        let t = &g.tools[tool];
        t.outputs.iter().all(|&f| {
            let e = &self.entries[f];
            let rule = &g.fields[f].validity;
            e.fresh_at(rule, now_ns, now_frame)
                && (*rule != Validity::UntilInputsChange
                    || t.inputs.iter().all(|i| self.entries[i.field].changed_ns <= e.computed_for_ns))
        })
    }
}

#[derive(Clone, Debug, Default)]
pub struct ShortTerm {
    pub event_time_ns: u64,
    pub frame: u64,
    /// Ego speed (m/s) if the stream has a `speed` field, and its change since the last frame.
    pub ego_speed: f32,
    pub ego_accel: f32,
    /// Mean absolute change of the stream's largest field since the last frame (scene change),
    /// its slow running baseline (sensor noise and ego motion), and the novelty
    /// `scene_change / baseline − 1` (> 0: the scene changes faster than usual).
    pub scene_change: f32,
    pub scene_baseline: f32,
    pub scene_novelty: f32,
    /// Measured / charged compute of recent frames (1 in theoretical mode; in kernel mode the
    /// latency table's estimation error). Policies divide their budget by it.
    pub cost_ratio: f64,
    /// Frames since the active plan took effect.
    pub plan_age_frames: u64,
    pub background_in_flight: u32,
    /// The FPS calculator's prediction for the active plan and the measured rate (over the
    /// last window), and their relative discrepancy (measured / predicted − 1).
    pub predicted_fps: f64,
    pub measured_fps: f64,
    pub discrepancy: f64,
    /// Frames of the last window whose action degraded, and whose control output fell back.
    pub recent_degraded: u32,
    pub recent_fallbacks: u32,
    pub last_control_path_us: f64,
}

/// The memory bank.
#[derive(Clone, Debug)]
pub struct MemoryBank {
    pub long: LongTerm,
    pub short: ShortTerm,
    /// Every [`SCENE_STRIDE`]-th (large fields) value of the previous frame's largest stream field (for the
    /// scene-change signal).
    prev_stream: Vec<f32>,
}

/// The scene-change signal samples every this many values of the largest stream field when it
/// is large (at least 4096 values, e.g. a BEV raster); smaller fields are read whole.
pub const SCENE_STRIDE: usize = 8;

fn scene_stride(elements: usize) -> usize {
    if elements >= 4096 { SCENE_STRIDE } else { 1 }
}

/// Σ |cur[j·stride] − prev[j]| over the sampled values, and `prev` updated to them. Eight
/// lanes of partial sums, added at the end: one chain of dependent additions over the
/// reference stack's 4096 samples took ~5 µs, most of the frame's scheduler time.
fn sampled_change(prev: &mut [f32], cur: &[f32], stride: usize) -> f32 {
    const LANES: usize = 8;
    let mut acc = [0.0f32; LANES];
    let blocks = prev.len().min(cur.len() / (LANES * stride));
    let (head, tail) = prev.split_at_mut(blocks * LANES);
    for (p, c) in head.chunks_exact_mut(LANES).zip(cur.chunks_exact(LANES * stride)) {
        for i in 0..LANES {
            let v = c[i * stride];
            acc[i] += (v - p[i]).abs();
            p[i] = v;
        }
    }
    let mut sum = acc.iter().sum::<f32>();
    for (p, &v) in tail.iter_mut().zip(cur[blocks * LANES * stride..].iter().step_by(stride)) {
        sum += (v - *p).abs();
        *p = v;
    }
    sum
}

impl MemoryBank {
    pub fn new(g: &Graph, plan: ResolvedPlan) -> MemoryBank {
        let entries = g
            .fields
            .iter()
            .enumerate()
            .map(|(i, f)| Entry {
                // A stream field's value is the frame's own buffer (`stream`): no space here,
                // and a fork of the bank does not copy one.
                data: if g.stream.contains(&i) { Vec::new() } else { vec![0.0; f.elements] },
                stream: None,
                shm: None,
                present: false,
                computed_for_ns: 0,
                frame: 0,
                changed_ns: 0,
            })
            .collect();
        let staged =
            g.fields.iter().map(|f| if f.producer.is_some() { vec![0.0; f.elements] } else { Vec::new() }).collect();
        let biggest = g.stream.iter().map(|&f| g.fields[f].elements).max().unwrap_or(0);
        MemoryBank {
            long: LongTerm {
                entries,
                staged,
                tools: vec![ToolRecord::default(); g.tools.len()],
                active: plan,
                pending: None,
                plans_made: 0,
                plans_rejected: 0,
                policy_ms_per_frame: 0.0,
                last_rejection: None,
            },
            short: ShortTerm::default(),
            prev_stream: vec![0.0; biggest.div_ceil(scene_stride(biggest))],
        }
    }

    /// Forget every cached output (a new scene / stream); records and plans stay. A tool
    /// whose `keep_cadence` is set keeps the step of its last refresh, so it refreshes on its
    /// period and phase as if the stream went on (its consumers run without its outputs until
    /// then); every other tool refreshes on the scene's first frame its plan runs it on.
    pub fn clear_cache(&mut self, keep_cadence: &[bool]) {
        for e in &mut self.long.entries {
            e.present = false;
            e.shm = None;
        }
        for (t, keep) in self.long.tools.iter_mut().zip(keep_cadence.iter().chain(std::iter::repeat(&false))) {
            if !keep {
                t.last_refresh_step = None;
            }
            t.in_flight = None;
        }
        self.prev_stream.iter_mut().for_each(|v| *v = 0.0);
        self.short.scene_change = 0.0;
    }

    /// Update the ego-motion and scene-change signals from this frame's stream fields.
    pub fn observe_stream(&mut self, g: &Graph, first_of_scene: bool) {
        let speed = g.field("speed").and_then(|f| self.long.entries[f].values().first().copied()).unwrap_or(0.0);
        self.short.ego_accel = if first_of_scene { 0.0 } else { speed - self.short.ego_speed };
        self.short.ego_speed = speed;
        if let Some(&big) = g.stream.iter().max_by_key(|&&f| g.fields[f].elements) {
            let cur = self.long.entries[big].values();
            let n = cur.len().max(1);
            let stride = scene_stride(cur.len());
            let change = sampled_change(&mut self.prev_stream, cur, stride) / n.div_ceil(stride) as f32;
            let s = &mut self.short;
            if first_of_scene {
                s.scene_change = 0.0;
                s.scene_novelty = 0.0;
            } else {
                s.scene_change = change;
                s.scene_baseline =
                    if s.scene_baseline > 0.0 { 0.95 * s.scene_baseline + 0.05 * change } else { change };
                s.scene_novelty = if s.scene_baseline > 0.0 { change / s.scene_baseline - 1.0 } else { 0.0 };
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The lane sums give the plain sum (to rounding) and leave `prev` at the sampled values,
    /// at every length and stride, with or without a partial last block.
    #[test]
    fn the_sampled_change_is_the_plain_sum_over_the_sampled_values() {
        for (len, stride) in
            [(0usize, 1usize), (5, 1), (64, 1), (67, 1), (4096, 8), (32768, 8), (32768 + 24, 8), (4100, 8)]
        {
            let cur: Vec<f32> = (0..len).map(|i| ((i * 37 % 101) as f32 - 50.0) * 0.013).collect();
            let n = len.div_ceil(stride);
            let mut prev: Vec<f32> = (0..n).map(|j| (j % 7) as f32 * 0.1).collect();
            let plain: f64 =
                prev.iter().zip(cur.iter().step_by(stride)).map(|(&p, &c)| (c as f64 - p as f64).abs()).sum();
            let got = sampled_change(&mut prev, &cur, stride) as f64;
            assert!((got - plain).abs() <= 1e-5 * plain.max(1.0), "len {len} stride {stride}: {got} vs {plain}");
            let sampled: Vec<f32> = cur.iter().step_by(stride).copied().collect();
            assert_eq!(prev, sampled, "len {len} stride {stride}: prev not updated to the sampled values");
        }
    }
}
