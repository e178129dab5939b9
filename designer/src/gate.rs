//! Step 7, the validation gate: admit only if, on `val`, the recipe's metric improves on the base
//! stack on the frames the gap targets — a paired scene-bootstrap 95 % interval that excludes
//! zero — while L2 and VAD's collision over the whole split are not worse than the spec's
//! margin, the measured latency and the parameters are within budget, and the gain is the
//! external component's: the same adapter with its external input zeroed must do measurably
//! worse on the targeted frames (otherwise the recipe's training alone, a bias on the host's
//! feature, made the difference, and the adapter connects nothing).

use drivingagent_world::paired::{Diff, scene_bootstrap};
use serde::{Deserialize, Serialize};

use crate::eval::{Data, FrameMetrics};
use crate::gap::{metric_value, targeted};
use crate::recipe::Recipe;

#[derive(Clone, Copy, Debug, Serialize, Deserialize)]
pub struct Interval {
    pub mean: f64,
    pub lo: f64,
    pub hi: f64,
}

impl From<Diff> for Interval {
    fn from(d: Diff) -> Interval {
        Interval { mean: d.mean, lo: d.lo, hi: d.hi }
    }
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Verdict {
    pub admitted: bool,
    /// Why not, one reason per failed condition.
    pub reasons: Vec<String>,
    pub targeted_frames: usize,
    /// Base and candidate means of the targeted metric on the targeted frames, and the paired
    /// difference (candidate − base).
    pub targeted_base: f64,
    pub targeted_candidate: f64,
    pub targeted_diff: Interval,
    /// Over the general frames: L2 (m) and VAD collision (fraction), base → candidate, paired.
    pub l2_base: f64,
    pub l2_candidate: f64,
    pub l2_diff: Interval,
    pub collision_base: f64,
    pub collision_candidate: f64,
    pub collision_diff: Interval,
    /// The ablation: candidate with its external input − the same candidate with that input
    /// zeroed, on the targeted frames (negative: the external component is what helps).
    pub attribution_diff: Interval,
    pub latency_ms: f64,
    pub parameters: u64,
}

fn mean(v: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    if n == 0 { 0.0 } else { s / n as f64 }
}

/// `general`: which val frames count for the whole-split metrics (the long-tail slice's forced
/// hazards do not).
#[allow(clippy::too_many_arguments)]
pub fn judge(
    recipe: &Recipe,
    val: &Data,
    general: &[bool],
    base: &[FrameMetrics],
    cand: &[FrameMetrics],
    zeroed: &[FrameMetrics],
    margin: f64,
    latency_ms: f64,
    latency_budget_ms: f64,
    parameters: u64,
    parameter_budget: u64,
) -> Verdict {
    let mut reasons = Vec::new();
    let on_targeted = OnTargeted::of(recipe, val, base, cand);
    let (tgt, targeted_diff) = (on_targeted.frames, on_targeted.diff);
    if targeted_diff.hi >= 0.0 || targeted_diff.hi.is_nan() {
        reasons.push(format!(
            "no shown improvement of {:?} on {} targeted frames: Δ {:+.4} [{:+.4}, {:+.4}]",
            recipe.metric, tgt, targeted_diff.mean, targeted_diff.lo, targeted_diff.hi
        ));
    }
    let attribution_diff = OnTargeted::of(recipe, val, zeroed, cand).diff;
    if attribution_diff.hi >= 0.0 || attribution_diff.hi.is_nan() {
        reasons.push(format!(
            "the gain is not shown to come from the external input: with it vs with it zeroed Δ {:+.4} [{:+.4}, {:+.4}]",
            attribution_diff.mean, attribution_diff.lo, attribution_diff.hi
        ));
    }
    let frames_general: Vec<usize> = (0..val.len()).filter(|&i| general[i]).collect();
    let paired = |f: &dyn Fn(&FrameMetrics) -> f64| -> (f64, f64, Interval) {
        let b = mean(frames_general.iter().map(|&i| f(&base[i])));
        let c = mean(frames_general.iter().map(|&i| f(&cand[i])));
        let d: Vec<(usize, f64)> =
            frames_general.iter().map(|&i| (val.ctx[i].scene, f(&cand[i]) - f(&base[i]))).collect();
        (b, c, scene_bootstrap(&d).into())
    };
    let (l2_base, l2_candidate, l2_diff) = paired(&|m| m.l2);
    let (collision_base, collision_candidate, collision_diff) = paired(&|m| m.collision);
    if l2_candidate > l2_base * (1.0 + margin) {
        reasons.push(format!(
            "L2 worse than the margin: {l2_base:.4} → {l2_candidate:.4} m (margin {:.0} %)",
            margin * 100.0
        ));
    }
    // A collision rate near zero: the margin is relative, with a floor of 0.1 percentage point.
    if collision_candidate > collision_base * (1.0 + margin) + 0.001 {
        reasons.push(format!(
            "VAD collision worse than the margin: {:.3} → {:.3} %",
            collision_base * 100.0,
            collision_candidate * 100.0
        ));
    }
    if latency_ms > latency_budget_ms {
        reasons.push(format!("measured latency {latency_ms:.3} ms over the budget {latency_budget_ms} ms"));
    }
    if parameters > parameter_budget {
        reasons.push(format!("{parameters} parameters over the budget {parameter_budget}"));
    }
    Verdict {
        admitted: reasons.is_empty(),
        reasons,
        targeted_frames: tgt,
        targeted_base: on_targeted.a,
        targeted_candidate: on_targeted.b,
        targeted_diff,
        l2_base,
        l2_candidate,
        l2_diff,
        collision_base,
        collision_candidate,
        collision_diff,
        attribution_diff,
        latency_ms,
        parameters,
    }
}

/// The probe's quality check: the recipe's metric on the targeted frames of a slice of the
/// training split the probe did not train on, probe against base, paired, scene bootstrap.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct HeldBack {
    pub metric: crate::recipe::Metric,
    pub targeted_frames: usize,
    pub base: f64,
    pub probe: f64,
    pub diff: Interval,
}

impl HeldBack {
    /// A probe shown to make the targeted metric worse (the interval above zero) is screened
    /// out: a repair-signal kind and the reason. A short probe barely moves the metric, so only
    /// harm that shows already is caught here; the gate judges the gain.
    pub fn harm(&self) -> Option<(&'static str, String)> {
        (self.diff.lo > 0.0).then(|| ("regression", format!("the probe made it worse: {self}")))
    }
}

impl std::fmt::Display for HeldBack {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{:?} on {} targeted held-back training frames {:.4} → {:.4}, Δ {:+.4} [{:+.4}, {:+.4}]",
            self.metric, self.targeted_frames, self.base, self.probe, self.diff.mean, self.diff.lo, self.diff.hi
        )
    }
}

pub fn held_back_quality(recipe: &Recipe, data: &Data, base: &[FrameMetrics], probe: &[FrameMetrics]) -> HeldBack {
    let t = OnTargeted::of(recipe, data, base, probe);
    HeldBack { metric: recipe.metric, targeted_frames: t.frames, base: t.a, probe: t.b, diff: t.diff }
}

/// A recipe's metric on the frames it targets under two sets of per-frame metrics `a` and `b`:
/// their means and the paired difference b − a, 95 % scene bootstrap. The gate's improvement
/// and ablation and the probe's held-back check are each one of these.
struct OnTargeted {
    frames: usize,
    a: f64,
    b: f64,
    diff: Interval,
}

impl OnTargeted {
    fn of(recipe: &Recipe, data: &Data, a: &[FrameMetrics], b: &[FrameMetrics]) -> OnTargeted {
        let tgt: Vec<usize> = (0..data.len()).filter(|&i| targeted(recipe.targeted, &data.ctx[i])).collect();
        let value = |m: &FrameMetrics| metric_value(recipe.metric, m).unwrap_or(0.0);
        let d: Vec<(usize, f64)> = tgt.iter().map(|&i| (data.ctx[i].scene, value(&b[i]) - value(&a[i]))).collect();
        OnTargeted {
            frames: tgt.len(),
            a: mean(tgt.iter().map(|&i| value(&a[i]))),
            b: mean(tgt.iter().map(|&i| value(&b[i]))),
            diff: scene_bootstrap(&d).into(),
        }
    }
}
