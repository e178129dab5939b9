//! The learned plan policy (`--policy learned`): a compact model reads the same structured
//! context the other policies get and emits a schedule plan. Trained with candle by
//! `drivingagent train-policy` (crate `drivingagent-learn`: supervised on the zero-shot
//! policy's plans for π_ref, then the paper's GRPO) and **served through ONNX Runtime** here.
//!
//! **Factored per tool, not autoregressive over text.** The plan is a short sequence of
//! decisions: first the control family to keep drivable, then one action per tool in the
//! graph's dependency order, each from [`CHOICES`]. Every decision is a categorical over its
//! *allowed* choices only — the family's essential tools are refreshed every frame, a tool
//! whose required input comes from a skipped tool must be skipped — so every sampled plan is
//! schema-valid by construction, and the log-probability of a whole plan is the exact sum of
//! the decisions' masked log-softmax terms (what GRPO's ratio needs). One forward pass gives all
//! the logits (family logits, then `tools × CHOICES` tool logits); the masks depend only on
//! earlier decisions, so decoding is a cheap loop outside the model.

use std::path::Path;

use drivingagent_runtime::OrtModel;
use drivingagent_schemas::{Action, SchedulePlan};

use crate::graph::Graph;
use crate::policy::{PlanPolicy, PolicyContext, PolicyStats, Reply};

/// The refresh periods a tool can take in a learned plan, about √2 apart. The step bounds
/// how closely a plan can meet an FPS requirement: with periods 1, 2, 4, 8 only, the reference
/// stack's plans near 8 FPS were 7.0 or 9.2 FPS, and the learned policy missed 8 by −24 %
/// (zero-shot, with any period, reached −5 %).
pub const PERIODS: [u32; 10] = [1, 2, 3, 4, 6, 8, 12, 16, 24, 32];
pub const K: usize = PERIODS.len() + 1;
/// The actions a tool can take in a learned plan: Skip, then a refresh at each of [`PERIODS`].
pub const CHOICES: [Action; K] = {
    const SKIP: Action = Action::Skip;
    let mut c = [SKIP; K];
    let mut i = 0;
    while i < PERIODS.len() {
        c[i + 1] = Action::refresh(PERIODS[i]);
        i += 1;
    }
    c
};
/// Length of the context vector ([`features`]).
pub const FEATURES: usize = 12;
/// The model's input and output tensor names.
pub const INPUT: &str = "context";
pub const OUTPUT: &str = "logits";

/// What the decisions of a plan may be for one stack.
#[derive(Clone, Debug)]
pub struct PolicySpace {
    pub tools: usize,
    pub families: usize,
    /// Per family, per tool: essential (cannot be skipped when this family drives).
    essential: Vec<Vec<bool>>,
    /// Per tool: the tools producing its required inputs.
    required: Vec<Vec<usize>>,
    /// Tools in dependency order.
    pub order: Vec<usize>,
}

/// One decoded plan: the family, a choice index per tool, its log-probability.
#[derive(Clone, Debug, PartialEq)]
pub struct Decoded {
    pub family: usize,
    pub choices: Vec<usize>,
    pub logp: f64,
}

fn log_softmax_masked(logits: &[f32], allowed: &[bool]) -> Vec<f64> {
    let max = logits.iter().zip(allowed).filter(|(_, a)| **a).map(|(l, _)| *l as f64).fold(f64::MIN, f64::max);
    let sum: f64 = logits.iter().zip(allowed).filter(|(_, a)| **a).map(|(l, _)| (*l as f64 - max).exp()).sum();
    let lse = max + sum.ln();
    logits.iter().zip(allowed).map(|(l, a)| if *a { *l as f64 - lse } else { f64::NEG_INFINITY }).collect()
}

impl PolicySpace {
    pub fn of(g: &Graph) -> PolicySpace {
        let tools = g.tools.len();
        let essential = g
            .control
            .iter()
            .map(|&c| {
                let e = g.essential(c);
                (0..tools).map(|t| e.contains(&t)).collect()
            })
            .collect();
        let required = (0..tools).map(|t| g.required_producers(t).collect()).collect();
        PolicySpace { tools, families: g.control.len(), essential, required, order: g.order.clone() }
    }

    /// Logits the model emits: families, then `tools × K`.
    pub fn logits_len(&self) -> usize {
        self.families + self.tools * K
    }

    /// The choices allowed for tool `t` with `family` driving and the choices made so far.
    pub fn allowed(&self, family: usize, t: usize, choices: &[Option<usize>]) -> [bool; K] {
        let starved = self.required[t].iter().any(|&p| choices[p] == Some(0));
        let mut a = [true; K];
        if starved {
            a = [false; K];
            a[0] = true;
        } else if self.essential[family][t] {
            // The control path of the chosen family runs every frame (as the zero-shot policy
            // and the oracle's candidates do): a reused trajectory is a held fallback.
            a = [false; K];
            a[1] = true;
        }
        a
    }

    /// Decode a plan from the logits; `pick` chooses an index from the allowed probabilities
    /// (argmax for serving, a sample for training).
    pub fn decode(&self, logits: &[f32], pick: &mut dyn FnMut(&[f64]) -> usize) -> Decoded {
        let fam_lp = log_softmax_masked(&logits[..self.families], &vec![true; self.families]);
        let family = pick(&fam_lp.iter().map(|l| l.exp()).collect::<Vec<_>>());
        let mut logp = fam_lp[family];
        let mut choices: Vec<Option<usize>> = vec![None; self.tools];
        for &t in &self.order {
            let allowed = self.allowed(family, t, &choices);
            let off = self.families + t * K;
            let lp = log_softmax_masked(&logits[off..off + K], &allowed);
            let c = pick(&lp.iter().map(|l| l.exp()).collect::<Vec<_>>());
            logp += lp[c];
            choices[t] = Some(c);
        }
        Decoded { family, choices: choices.into_iter().map(|c| c.unwrap_or(0)).collect(), logp }
    }

    /// The additive masks (0 allowed, −1e9 not) a decoded plan was drawn under, in logit
    /// order: what training needs to recompute its log-probability.
    pub fn masks(&self, d: &Decoded) -> Vec<f32> {
        let mut m = vec![0.0f32; self.logits_len()];
        let mut choices: Vec<Option<usize>> = vec![None; self.tools];
        for &t in &self.order {
            let allowed = self.allowed(d.family, t, &choices);
            for (k, a) in allowed.iter().enumerate() {
                if !a {
                    m[self.families + t * K + k] = -1e9;
                }
            }
            choices[t] = Some(d.choices[t]);
        }
        m
    }

    /// Log-probability of a decoded plan under `logits`.
    pub fn log_prob(&self, logits: &[f32], d: &Decoded) -> f64 {
        let fam_lp = log_softmax_masked(&logits[..self.families], &vec![true; self.families]);
        let mut lp = fam_lp[d.family];
        let mut choices: Vec<Option<usize>> = vec![None; self.tools];
        for &t in &self.order {
            let allowed = self.allowed(d.family, t, &choices);
            let off = self.families + t * K;
            lp += log_softmax_masked(&logits[off..off + K], &allowed)[d.choices[t]];
            choices[t] = Some(d.choices[t]);
        }
        lp
    }

    pub fn actions(&self, d: &Decoded) -> Vec<Action> {
        d.choices.iter().map(|&c| CHOICES[c].clone()).collect()
    }

    /// The decisions closest to a given plan (for supervised π_ref): the first family whose
    /// essential tools all run, each tool's action mapped to the nearest choice (a period to
    /// the nearest of [`PERIODS`] in log scale; Reuse to the longest period), made valid by the
    /// masks.
    pub fn nearest(&self, actions: &[Action]) -> Decoded {
        let choice_of = |a: &Action| match a {
            Action::Skip => 0,
            Action::Reuse => K - 1,
            Action::Refresh { period_frames, .. } => {
                let p = *period_frames as f64;
                (1..K)
                    .min_by(|&x, &y| {
                        let px = PERIODS[x - 1] as f64;
                        let py = PERIODS[y - 1] as f64;
                        (px.ln() - p.ln()).abs().total_cmp(&(py.ln() - p.ln()).abs())
                    })
                    .unwrap_or(1)
            }
        };
        let family = (0..self.families)
            .find(|&f| (0..self.tools).all(|t| !self.essential[f][t] || actions[t] != Action::Skip))
            .unwrap_or(0);
        let mut choices: Vec<Option<usize>> = vec![None; self.tools];
        for &t in &self.order {
            let allowed = self.allowed(family, t, &choices);
            let want = choice_of(&actions[t]);
            let c = if allowed[want] { want } else { (0..K).rev().find(|&k| allowed[k]).unwrap_or(0) };
            choices[t] = Some(c);
        }
        Decoded { family, choices: choices.into_iter().map(|c| c.unwrap_or(0)).collect(), logp: 0.0 }
    }
}

/// The context vector: the FPS requirement, ego motion, scene change, recent degradations and
/// fallbacks, background work, plan age, the cost ratio; with `feedback` (the paper's variant
/// D) also the FPS calculator's predicted and measured FPS and their discrepancy (zeros
/// without). Scaled to order 1.
pub fn features(cx: &PolicyContext, feedback: bool) -> [f32; FEATURES] {
    let s = cx.short;
    let fb = |v: f64| if feedback && v.is_finite() { v as f32 } else { 0.0 };
    [
        (cx.fps_requirement / 10.0) as f32,
        (10.0 / cx.fps_requirement.max(0.1)) as f32 / 10.0,
        s.ego_speed / 20.0,
        s.ego_accel / 5.0,
        s.scene_novelty.clamp(-2.0, 5.0),
        s.recent_degraded as f32 / 16.0,
        s.recent_fallbacks as f32 / 16.0,
        s.background_in_flight as f32 / 4.0,
        (s.plan_age_frames as f32 / 16.0).min(4.0),
        fb(s.predicted_fps / 10.0),
        fb(s.measured_fps / 10.0),
        fb(s.discrepancy.clamp(-2.0, 2.0)),
    ]
}

/// The learned policy, served through ONNX Runtime; greedy decoding (the most probable
/// allowed choice at every decision).
pub struct Learned {
    model: OrtModel,
    space: PolicySpace,
    feedback: bool,
    logits: Vec<f32>,
    stats: PolicyStats,
    /// A model call that failed: reported through `poll` (the last valid plan is kept).
    failed: Option<String>,
}

impl Learned {
    /// Load the policy model; its input must be `context` [*, FEATURES] and its output
    /// `logits` [*, families + tools × K] for this stack.
    pub fn load(path: &Path, g: &Graph, feedback: bool) -> Result<Learned, String> {
        let model = OrtModel::load(path, 1).map_err(|e| format!("policy model `{}`: {e}", path.display()))?;
        let space = PolicySpace::of(g);
        let sig = model.signature();
        let dims = |shape: &drivingagent_schemas::Shape| -> Vec<Option<u64>> {
            shape
                .0
                .iter()
                .map(|d| match d {
                    drivingagent_schemas::Dim::Fixed(n) => Some(*n),
                    drivingagent_schemas::Dim::Symbol(_) => None,
                })
                .collect()
        };
        let ok_in = sig.inputs.len() == 1
            && sig.inputs[0].name == INPUT
            && dims(&sig.inputs[0].shape).last().copied().flatten() == Some(FEATURES as u64);
        let ok_out = sig.outputs.len() == 1
            && sig.outputs[0].name == OUTPUT
            && dims(&sig.outputs[0].shape).last().copied().flatten() == Some(space.logits_len() as u64);
        if !(ok_in && ok_out) {
            return Err(format!(
                "policy model `{}` does not fit this stack: it must read `{INPUT}` [B, {FEATURES}] and write `{OUTPUT}` [B, {}] ({} families + {} tools × {K} choices); it has inputs {:?} and outputs {:?}",
                path.display(),
                space.logits_len(),
                space.families,
                space.tools,
                sig.inputs.iter().map(|t| (&t.name, &t.shape)).collect::<Vec<_>>(),
                sig.outputs.iter().map(|t| (&t.name, &t.shape)).collect::<Vec<_>>()
            ));
        }
        let n = space.logits_len();
        Ok(Learned { model, space, feedback, logits: vec![0.0; n], stats: PolicyStats::default(), failed: None })
    }
}

/// Argmax of probabilities (ties: the first).
pub fn argmax(p: &[f64]) -> usize {
    (0..p.len()).max_by(|&a, &b| p[a].total_cmp(&p[b]).then(b.cmp(&a))).unwrap_or(0)
}

impl PlanPolicy for Learned {
    fn name(&self) -> &'static str {
        "learned"
    }
    fn request(&mut self, cx: &PolicyContext) -> Reply {
        self.stats.calls += 1;
        let x = features(cx, self.feedback);
        let dims = [1u64, FEATURES as u64];
        if let Err(e) = self.model.run_into(&[(INPUT, &dims, &x)], &mut [&mut self.logits]) {
            self.failed = Some(format!("learned policy model: {e}"));
            return Reply::Pending;
        }
        let d = self.space.decode(&self.logits, &mut |p| argmax(p));
        let actions = self.space.actions(&d);
        let rationale = format!("learned, family {}, log p {:.3}", d.family, d.logp);
        Reply::Plan(crate::policy::plan_of(cx.g, cx, &actions, rationale))
    }
    fn poll(&mut self) -> Option<Result<SchedulePlan, String>> {
        self.failed.take().map(Err)
    }
    fn stats(&self) -> PolicyStats {
        self.stats
    }
    fn rejected(&mut self) {
        self.stats.kept_last += 1;
    }
    fn fork(&self) -> Option<Box<dyn PlanPolicy>> {
        None
    }
}
