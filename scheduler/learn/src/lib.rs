//! Training the learned plan policy (`drivingagent train-policy`): supervised fine-tuning on
//! reference plans gives π_ref — by default the zero-shot policy's and the oracle's on the
//! training stream, the oracle made to follow the FPS instruction ([`Reference`],
//! [`oracle_samples`]) — then the paper's GRPO (§3.2.2) with its hybrid speed–accuracy reward.
//! The model is the factored policy of [`drivingagent_scheduler::learned`] — an MLP from the
//! context vector to the decisions' logits — trained with candle and exported as ONNX for the
//! scheduler to serve.
//!
//! **GRPO, as the paper defines it.** The trainer drives a scheduler over the training stream
//! with the policy being trained, decoded greedily as it is served (`on_policy`; zero-shot
//! drives when it is off), so the contexts it learns from — the FPS calculator's figures above
//! all — are those its own plans lead to. Every `stride` frames of a scene it branches: from the
//! scheduler's state it samples `group` schema-valid plans from π_old, rolls each out for
//! `horizon` frames on a fork (`Scheduler::fork`, theoretical mode, the fixed latency table),
//! and scores it:
//! - M* = mean signed quality over the frames (−(L2 avg + 5 × collision avg), the oracle's
//!   cost negated), F*_comp = H / Σ ℓ;
//! - **episodic**: R_epi = M* − f(F̄*), f the line through the two calibration anchors (zero-shot
//!   runs at several requirements) with |F_c − F_a| > ε_F that lies on or above every point
//!   (the closest such line), F̄* = F* clipped to the anchors' range;
//! - **dense**: R_dense = mean over the frames of M_t + β V_ψ(t) (no value model: β = 0);
//! - R = R_epi + α R_dense − λ |F* − F_req| / F_req. The last term is **this project's
//!   addition**: the paper's reward does not say how the FPS instruction enters it, and
//!   without it a plan far faster than required scores like one at the requirement;
//!   `requirement_weight` = 0 gives the paper's reward exactly.
//!
//! Advantages are normalised within the group; the same advantage weighs every decision of a
//! plan; the loss is the clipped surrogate plus a KL penalty to π_ref (the k3 estimator per
//! decision, summed over the plan). Training is deterministic given the seed, shows progress,
//! checkpoints every `checkpoint_every` groups (with the on-policy driver's decisions so far)
//! and resumes from the last checkpoint exactly: the driver replays its logged decisions.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use candle_core::{Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use drivingagent_nn::train::Trainable;
use drivingagent_nn::{ModelDef, NodeDef, Op, Weights};
use drivingagent_scheduler::bank::LongTerm;
use drivingagent_scheduler::fps;
use drivingagent_scheduler::learned::{Decoded, FEATURES, INPUT, K, OUTPUT, PERIODS, PolicySpace, features};
use drivingagent_scheduler::log::FrameMetric;
use drivingagent_scheduler::oracle;
use drivingagent_scheduler::policy::{PlanPolicy, PolicyContext, PolicyStats, Reply, ZeroShot};
use drivingagent_scheduler::{Executor, Graph, PolicyCharge, Scheduler, Settings, StreamFrame};
use drivingagent_schemas::{Action, DType, Dim, Shape};
use serde::{Deserialize, Serialize};

/// The trainer's settings (a RON file; every field has a default).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct GrpoSettings {
    /// G: plans sampled per context.
    pub group: usize,
    /// H: frames each plan is rolled out for.
    pub horizon: usize,
    /// Frames between two branch points of a scene (each with a whole horizon left in it).
    pub stride: usize,
    /// α: weight of the dense reward.
    pub alpha: f64,
    /// β: weight of the value model in the dense reward (0: none).
    pub beta: f64,
    /// ε_F: the anchors' minimal FPS distance.
    pub eps_fps: f64,
    /// The surrogate's clip range.
    pub clip: f64,
    /// Weight of the KL penalty to π_ref.
    pub kl: f64,
    /// SGD step size of the GRPO updates.
    pub lr: f64,
    /// Gradient steps per group.
    pub inner_steps: usize,
    /// Passes over the training stream.
    pub epochs: usize,
    /// Supervised epochs on the reference plans (π_ref).
    pub sft_epochs: usize,
    /// Whose plans π_ref is fitted to ([`Reference`]).
    pub reference: Reference,
    /// The oracle's window (frames) when it teaches π_ref.
    pub oracle_window: usize,
    /// λ: weight of the FPS-instruction term (0: the paper's reward exactly).
    pub requirement_weight: f64,
    /// The FPS the instruction term scores ([`RequirementOver`]).
    pub requirement_over: RequirementOver,
    /// The FPS requirements the trainer cycles through (per scene).
    pub requirements: Vec<f64>,
    /// The zero-shot requirements the calibration points come from.
    pub calibration: Vec<f64>,
    /// The FPS calculator's feedback in the context (the paper's variant D).
    pub feedback: bool,
    /// Who drives the scheduler between branch points (so whose states the contexts come
    /// from): the policy being trained, greedy as it is served (true, the default), or the
    /// zero-shot policy (false). With zero-shot driving, the contexts — the FPS calculator's
    /// predicted and measured FPS above all — are those of zero-shot's plans, not the ones the
    /// learned policy meets when it runs.
    pub on_policy: bool,
    /// What each plan-policy decision of a rollout and of a calibration run is charged (ms of
    /// theoretical compute). Fixed so that training is deterministic; 0 (the default) scores a
    /// plan by its tools' compute alone, the paper's ℓ_comp from the fixed latency table.
    pub policy_latency_ms: f64,
    pub hidden: usize,
    pub seed: u64,
    pub checkpoint_every: usize,
}

impl Default for GrpoSettings {
    fn default() -> Self {
        GrpoSettings {
            group: 8,
            horizon: 16,
            stride: 8,
            alpha: 0.5,
            beta: 0.0,
            eps_fps: 0.5,
            clip: 0.2,
            kl: 0.1,
            lr: 0.003,
            inner_steps: 2,
            epochs: 6,
            sft_epochs: 60,
            reference: Reference::Both,
            oracle_window: 8,
            requirement_weight: 1.0,
            requirement_over: RequirementOver::Rollout,
            requirements: vec![2.0, 5.0, 8.0],
            calibration: vec![1.0, 2.0, 3.0, 5.0, 8.0, 12.0, 20.0],
            feedback: true,
            on_policy: true,
            policy_latency_ms: 0.0,
            hidden: 64,
            seed: 11,
            checkpoint_every: 20,
        }
    }
}

/// The FPS the instruction term λ |F − F_req| / F_req of the reward scores. On the reference
/// stack `Window` brought D closer to 8 FPS than `Rollout` but further from 5 FPS, with a less
/// even FPS per window at 8 (two seeds each, in issue #16's notes), so the default is
/// `Rollout`; the scheduler benchmark reports what the default gives.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum RequirementOver {
    /// The rollout's own: F*_comp = H / Σ ℓ over its frames. The default.
    Rollout,
    /// The whole scene's, as if its rest ran at the rollout's rate, with the frames the driver
    /// ran in it before the branch point.
    Scene,
    /// The FPS calculator's windowed rate (the last
    /// [`FPS_WINDOW`](drivingagent_scheduler::fps::FPS_WINDOW) frames, the one D's context shows
    /// and the staleness trigger reads) at each frame of the rollout, the term averaged over
    /// them: the frames before the branch point count, so a plan that makes up for a slow frame
    /// just before (a scene's first, which refreshes the control families' tools at once)
    /// scores better than one that holds the requirement only on its own frames.
    Window,
}

/// Whose plans π_ref is fitted to. The calibration points (R_epi's anchors) are zero-shot
/// runs whichever it is.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum Reference {
    /// The zero-shot policy's plans at every calibration requirement, in the contexts it met.
    ZeroShot,
    /// The oracle's at every training requirement ([`oracle_samples`]): per window of
    /// `oracle_window` frames, the control-family candidate with the best window cost plus
    /// instruction term on the ground truth, the budget it leaves spent on the tools that feed
    /// no planner.
    Oracle,
    /// Both sets together, the default. From zero-shot's plans alone GRPO did not find, on the
    /// reference stack, the plans that hold 8 FPS evenly: they skip the external tools
    /// zero-shot always runs and change two control rates at once, which π_old's samples
    /// almost never do together. The oracle's plans put them in π_ref's reach.
    Both,
}

impl Reference {
    /// Whose plans, in words.
    pub fn label(self) -> &'static str {
        match self {
            Reference::ZeroShot => "zero-shot",
            Reference::Oracle => "oracle",
            Reference::Both => "zero-shot and oracle",
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum LearnError {
    #[error("{0}")]
    Setup(String),
    #[error(
        "no calibration anchor pair: no two zero-shot points more than ε_F = {eps} FPS apart have a line on or above every point; points (FPS, M): {points}"
    )]
    NoAnchors { eps: f64, points: String },
    #[error("checkpoint `{path}`: {reason}")]
    Checkpoint { path: PathBuf, reason: String },
    #[error("training: {0}")]
    Candle(String),
    #[error("`{path}`: {reason}")]
    Io { path: PathBuf, reason: String },
    #[error("stopped after {groups} groups; the checkpoint `{checkpoint}` resumes it")]
    Stopped { groups: usize, checkpoint: PathBuf },
}

fn ce(e: candle_core::Error) -> LearnError {
    LearnError::Candle(e.to_string())
}

/// One calibration point: theoretical compute FPS and mean signed quality.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq)]
pub struct Point {
    pub fps: f64,
    pub quality: f64,
}

/// The speed–accuracy reference line through two anchors.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq)]
pub struct Anchors {
    pub a: Point,
    pub c: Point,
}

impl Anchors {
    /// The closest line through two points at least `eps` FPS apart that lies on or above
    /// every point.
    pub fn fit(points: &[Point], eps: f64) -> Result<Anchors, LearnError> {
        let mut best: Option<(f64, Anchors)> = None;
        for (i, a) in points.iter().enumerate() {
            for c in &points[i + 1..] {
                if (c.fps - a.fps).abs() <= eps {
                    continue;
                }
                let l = Anchors { a: *a, c: *c };
                let gaps: Vec<f64> = points.iter().map(|p| l.line(p.fps) - p.quality).collect();
                if gaps.iter().any(|g| *g < -1e-9) {
                    continue;
                }
                let gap = gaps.iter().sum::<f64>() / gaps.len() as f64;
                if best.as_ref().is_none_or(|(g, _)| gap < *g) {
                    best = Some((gap, l));
                }
            }
        }
        best.map(|b| b.1).ok_or_else(|| LearnError::NoAnchors {
            eps,
            points: points.iter().map(|p| format!("({:.3}, {:.4})", p.fps, p.quality)).collect::<Vec<_>>().join(", "),
        })
    }

    /// f(F) on the line.
    pub fn line(&self, fps: f64) -> f64 {
        let (a, c) = (self.a, self.c);
        a.quality + (c.quality - a.quality) * (fps - a.fps) / (c.fps - a.fps)
    }

    /// F clipped to the anchors' range.
    pub fn clip(&self, fps: f64) -> f64 {
        fps.clamp(self.a.fps.min(self.c.fps), self.a.fps.max(self.c.fps))
    }
}

/// The quality of one frame's control output (the oracle's cost, negated: higher is better).
pub fn signed_quality(m: &FrameMetric) -> f64 {
    -oracle::cost(m)
}

/// The training stream: frames with their scene index and a scorer of a control output.
pub struct Stream<'a> {
    pub frames: &'a [StreamFrame],
    /// The scene of each frame (frames of a scene are contiguous).
    pub scene: &'a [usize],
    pub score: &'a dyn Fn(usize, &[f32]) -> Option<FrameMetric>,
}

/// The policy network: context → tanh MLP → logits.
pub fn policy_model(space: &PolicySpace, hidden: usize) -> ModelDef {
    let b = || Dim::Symbol("B".into());
    let lin = |name: &str, i: usize, o: usize, input: &str, output: &str| NodeDef {
        name: name.into(),
        op: Op::Linear { in_features: i, out_features: o },
        inputs: vec![input.into()],
        output: output.into(),
    };
    let act = |name: &str, input: &str, output: &str| NodeDef {
        name: name.into(),
        op: Op::Tanh,
        inputs: vec![input.into()],
        output: output.into(),
    };
    ModelDef {
        name: "plan-policy".into(),
        inputs: vec![(INPUT.into(), DType::F32, Shape(vec![b(), Dim::Fixed(FEATURES as u64)]))],
        nodes: vec![
            lin("policy.fc1", FEATURES, hidden, INPUT, "h1"),
            act("policy.act1", "h1", "a1"),
            lin("policy.fc2", hidden, hidden, "a1", "h2"),
            act("policy.act2", "h2", "a2"),
            lin("policy.head", hidden, space.logits_len(), "a2", OUTPUT),
        ],
        outputs: vec![(OUTPUT.into(), DType::F32, Shape(vec![b(), Dim::Fixed(space.logits_len() as u64)]))],
    }
}

/// Log-probabilities of decoded plans under the model (differentiable): `x` [N, F],
/// `masks` [N, L] additive, `onehot` [N, L] (1 at each decision's choice).
fn log_probs(
    model: &Trainable,
    space: &PolicySpace,
    x: &Tensor,
    masks: &Tensor,
    onehot: &Tensor,
) -> Result<Tensor, LearnError> {
    decision_log_probs(model, space, x, masks, onehot)?.sum(1).map_err(ce)
}

/// Per plan, the log-probability of each decision: [n, 1 + tools] (the family, then each
/// tool's choice; 0 for a decision with one allowed choice). Their sum is the plan's.
fn decision_log_probs(
    model: &Trainable,
    space: &PolicySpace,
    x: &Tensor,
    masks: &Tensor,
    onehot: &Tensor,
) -> Result<Tensor, LearnError> {
    let logits = model.forward(std::slice::from_ref(x)).map_err(|e| LearnError::Candle(e.to_string()))?.remove(0);
    let n = logits.dim(0).map_err(ce)?;
    let z = (logits + masks).map_err(ce)?;
    let fam = z.narrow(1, 0, space.families).map_err(ce)?;
    let tools = z.narrow(1, space.families, space.tools * K).map_err(ce)?.reshape((n, space.tools, K)).map_err(ce)?;
    let lf = candle_nn::ops::log_softmax(&fam, 1).map_err(ce)?;
    let lt = candle_nn::ops::log_softmax(&tools, 2).map_err(ce)?;
    // Masked entries are −1e9 − lse; the one-hot never selects them.
    let of = onehot.narrow(1, 0, space.families).map_err(ce)?;
    let ot = onehot.narrow(1, space.families, space.tools * K).map_err(ce)?.reshape((n, space.tools, K)).map_err(ce)?;
    let df = (lf * of).map_err(ce)?.sum_keepdim(1).map_err(ce)?;
    let dt = (lt * ot).map_err(ce)?.sum(2).map_err(ce)?;
    Tensor::cat(&[df, dt], 1).map_err(ce)
}

/// The log-probability of one decoded plan through the training path (candle), for checking
/// it against [`PolicySpace::log_prob`] on the exported model's logits.
pub fn training_log_prob(
    def: &ModelDef,
    weights: &Weights,
    space: &PolicySpace,
    x: &[f32],
    d: &Decoded,
) -> Result<f64, LearnError> {
    let model = Trainable::new(def.clone(), weights).map_err(|e| LearnError::Candle(e.to_string()))?;
    let xs = Tensor::from_slice(x, (1, FEATURES), &Device::Cpu).map_err(ce)?;
    let m = Tensor::from_slice(&space.masks(d), (1, space.logits_len()), &Device::Cpu).map_err(ce)?;
    let oh = Tensor::from_slice(&onehot(space, d), (1, space.logits_len()), &Device::Cpu).map_err(ce)?;
    let lp = log_probs(&model, space, &xs, &m, &oh)?;
    Ok(lp.to_vec1::<f32>().map_err(ce)?[0] as f64)
}

fn onehot(space: &PolicySpace, d: &Decoded) -> Vec<f32> {
    let mut v = vec![0.0f32; space.logits_len()];
    v[d.family] = 1.0;
    for (t, &c) in d.choices.iter().enumerate() {
        v[space.families + t * K + c] = 1.0;
    }
    v
}

fn logits_of(model: &Trainable, x: &[f32]) -> Result<Vec<f32>, LearnError> {
    let t = Tensor::from_slice(x, (1, FEATURES), &Device::Cpu).map_err(ce)?;
    let out = model.forward(&[t]).map_err(|e| LearnError::Candle(e.to_string()))?.remove(0);
    out.flatten_all().and_then(|t| t.to_vec1::<f32>()).map_err(ce)
}

/// One supervised example of π_ref: a context's features and the plan (an action per tool).
pub type Sample = ([f32; FEATURES], Vec<Action>);

/// Records the zero-shot policy's contexts and plans (the supervised data for π_ref).
#[derive(Clone)]
struct Recording {
    inner: ZeroShot,
    feedback: bool,
    samples: Arc<parking_lot::Mutex<Vec<Sample>>>,
}

impl PlanPolicy for Recording {
    fn name(&self) -> &'static str {
        "zero-shot"
    }
    fn request(&mut self, cx: &PolicyContext) -> Reply {
        let reply = self.inner.request(cx);
        if let Reply::Plan(p) = &reply {
            // The zero-shot plan names every tool in the graph's order.
            let actions = p.tools.iter().map(|t| t.action.clone()).collect();
            self.samples.lock().push((features(cx, self.feedback), actions));
        }
        reply
    }
    fn stats(&self) -> PolicyStats {
        self.inner.stats()
    }
    fn fork(&self) -> Option<Box<dyn PlanPolicy>> {
        Some(Box::new(self.clone()))
    }
}

/// The on-policy driver's plan policy: the model being trained (its variables are shared with
/// the optimiser), decoded greedily as `--policy learned` serves it. Every decision is logged;
/// a resumed run replays the logged ones first, so the driver passes through the same states
/// as in one run through.
#[derive(Clone)]
struct OnPolicy {
    model: Arc<Trainable>,
    space: PolicySpace,
    feedback: bool,
    log: Arc<parking_lot::Mutex<DriverLog>>,
}

#[derive(Default)]
struct DriverLog {
    decisions: Vec<(usize, Vec<usize>)>,
    replayed: usize,
    failed: Option<String>,
}

impl PlanPolicy for OnPolicy {
    fn name(&self) -> &'static str {
        "learned"
    }
    fn request(&mut self, cx: &PolicyContext) -> Reply {
        let mut log = self.log.lock();
        let (family, choices) = if log.replayed < log.decisions.len() {
            log.replayed += 1;
            log.decisions[log.replayed - 1].clone()
        } else {
            match logits_of(&self.model, &features(cx, self.feedback)) {
                Ok(logits) => {
                    let d = self.space.decode(&logits, &mut |p| drivingagent_scheduler::learned::argmax(p));
                    log.decisions.push((d.family, d.choices.clone()));
                    log.replayed = log.decisions.len();
                    (d.family, d.choices)
                }
                Err(e) => {
                    log.failed = Some(e.to_string());
                    return Reply::Pending;
                }
            }
        };
        let d = Decoded { family, choices, logp: 0.0 };
        Reply::Plan(drivingagent_scheduler::policy::plan_of(
            cx.g,
            cx,
            &self.space.actions(&d),
            "on-policy driver".into(),
        ))
    }
    fn stats(&self) -> PolicyStats {
        PolicyStats::default()
    }
    fn fork(&self) -> Option<Box<dyn PlanPolicy>> {
        Some(Box::new(self.clone()))
    }
}

/// A seeded generator (SplitMix64).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Rng(pub u64);

impl Rng {
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
    pub fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
    /// An index drawn from probabilities `p`.
    pub fn pick(&mut self, p: &[f64]) -> usize {
        let total: f64 = p.iter().sum();
        let mut u = self.unit() * total;
        for (i, v) in p.iter().enumerate() {
            if *v > 0.0 {
                if u < *v {
                    return i;
                }
                u -= v;
            }
        }
        (0..p.len()).rev().find(|&i| p[i] > 0.0).unwrap_or(0)
    }
}

/// A checkpoint: the weights, π_ref's, the calibration, the position and the generator.
#[derive(Serialize, Deserialize)]
struct Checkpoint {
    settings: GrpoSettings,
    anchors: Anchors,
    points: Vec<Point>,
    weights: Vec<(String, Vec<f32>)>,
    reference: Vec<(String, Vec<f32>)>,
    groups_done: usize,
    rng: Rng,
    /// The on-policy driver's decisions so far (family, choice per tool), replayed on resume.
    #[serde(default)]
    driver: Vec<(usize, Vec<usize>)>,
}

/// What a training run produced.
#[derive(Clone, Debug)]
pub struct TrainReport {
    pub model: PathBuf,
    pub points: Vec<Point>,
    pub anchors: Anchors,
    /// π_ref's supervised examples (0 on resume) and whose plans they are.
    pub sft_samples: usize,
    pub reference: Reference,
    pub groups: usize,
    /// Mean group reward per epoch.
    pub epoch_reward: Vec<f64>,
    pub resumed_at: Option<usize>,
}

fn zero_shot_run(
    g: &Arc<Graph>,
    base: &Settings,
    exec: &mut dyn Executor,
    stream: &Stream,
    fps: f64,
    record: Option<&Recording>,
) -> Point {
    let mut settings = base.clone();
    settings.fps_requirement = fps;
    let policy: Box<dyn PlanPolicy> = match record {
        Some(r) => Box::new(r.clone()),
        None => Box::new(ZeroShot::default()),
    };
    let mut s = Scheduler::new(g.clone(), settings, policy);
    let mut rec = s.record();
    let (mut ms, mut q, mut n) = (0.0, 0.0, 0usize);
    for (i, f) in stream.frames.iter().enumerate() {
        s.step(exec, f, &mut rec);
        ms += rec.theoretical_ms;
        if let Some(m) = (stream.score)(i, &rec.control) {
            q += signed_quality(&m);
            n += 1;
        }
    }
    Point { fps: stream.frames.len() as f64 * 1000.0 / ms.max(1e-9), quality: q / n.max(1) as f64 }
}

/// The oracle's plans on `stream` at `fps`, π_ref's supervised data with
/// [`Reference::Oracle`]: at the start of every window of `window` frames (cut at scene
/// boundaries) the context the scheduler would give a plan policy there is recorded with the
/// plan installed for the window: the candidate [`teacher_choice`] takes, with the budget it
/// leaves spent by [`fill_externals`]. `weight` is the instruction term's λ.
#[allow(clippy::too_many_arguments)]
pub fn oracle_samples(
    g: &Arc<Graph>,
    base: &Settings,
    exec: &mut dyn Executor,
    stream: &Stream,
    fps: f64,
    feedback: bool,
    window: usize,
    weight: f64,
) -> Vec<Sample> {
    let mut settings = base.clone();
    settings.fps_requirement = fps;
    let mut s = Scheduler::new(g.clone(), settings, Box::new(ZeroShot::default()));
    let cands = oracle::candidates(&s);
    let mut rec = s.record();
    let mut out = Vec::new();
    let mut i = 0;
    while i < stream.frames.len() {
        let mut end = i + 1;
        while end < stream.frames.len() && end - i < window.max(1) && stream.scene[end] == stream.scene[i] {
            end += 1;
        }
        let x = features(&s.policy_context(), feedback);
        let mut actions = teacher_choice(&s, exec, stream, i..end, fps, weight, &cands);
        fill_externals(g, &mut actions, fps, &s.state.bank.long);
        oracle::install(&mut s, &actions, stream.frames[i].event_time_ns);
        out.push((x, actions));
        for f in &stream.frames[i..end] {
            s.step(exec, f, &mut rec);
        }
        i = end;
    }
    out
}

/// The oracle's candidate (control families only, external tools skipped) with the least
/// window cost + `weight` × |F − F_req| / F_req, each rolled out with ground truth over the
/// frames `range` from a fork of `s`: the reward's own quality and instruction terms, where the
/// oracle proper takes the best cost that meets the requirement and, of equal costs, the
/// faster (so it runs the control path faster than asked and leaves nothing for the
/// instruction).
pub fn teacher_choice(
    s: &Scheduler,
    exec: &mut dyn Executor,
    stream: &Stream,
    range: std::ops::Range<usize>,
    fps: f64,
    weight: f64,
    cands: &[Vec<Action>],
) -> Vec<Action> {
    let window = &stream.frames[range.clone()];
    let mut rec = s.record();
    let Some(rollouts) = oracle::roll_out_each(s, exec, window[0].event_time_ns, cands, &mut |f, exec| {
        oracle::window_rollout(f, exec, window, &mut rec, &mut |k, c| (stream.score)(range.start + k, c))
    }) else {
        return cands[0].clone();
    };
    let mut best = (f64::INFINITY, 0usize);
    for (ci, r) in rollouts.iter().enumerate() {
        let objective = r.cost + weight * (r.fps() - fps).abs() / fps;
        if objective < best.0 {
            best = (objective, ci);
        }
    }
    cands[best.1].clone()
}

/// Spend what the FPS requirement leaves of a frame's budget on the tools that feed no planner
/// (the oracle's candidates skip them: they cannot improve its quality, and without them it
/// cannot slow down to a low requirement). The dearest first (of those whose producers are
/// decided), so what the dear ones leave is filled more finely by cheaper ones: each at the
/// shortest learned period whose frame time the FPS calculator predicts still meets the
/// requirement; skipped where none does or where a tool it needs is skipped. A tool with an
/// activation gate is not used to fill: its cost lands when its signal fires, not on its
/// period, so it would fill some FPS windows and not others.
pub fn fill_externals(g: &Graph, actions: &mut [Action], fps: f64, long: &LongTerm) {
    let budget = 1000.0 / fps;
    let mut left = g.externals();
    for &t in &left {
        actions[t] = Action::Skip;
    }
    while !left.is_empty() {
        let ready = left.iter().copied().filter(|&t| g.required_producers(t).all(|p| !left.contains(&p)));
        let Some(t) = ready.max_by(|&a, &b| g.tools[a].latency_ms.total_cmp(&g.tools[b].latency_ms)) else {
            break;
        };
        left.retain(|&x| x != t);
        if g.tools[t].gate.is_some() || !g.fed(t, actions) {
            continue;
        }
        for &p in &PERIODS {
            actions[t] = Action::refresh(p);
            if fps::predicted_frame_ms_with_evidence(g, actions, Some(long)) <= budget {
                break;
            }
            actions[t] = Action::Skip;
        }
    }
}

fn weights_vec(w: &Weights) -> Vec<(String, Vec<f32>)> {
    w.iter().map(|(k, v)| (k.clone(), v.clone())).collect()
}

fn weights_map(v: &[(String, Vec<f32>)]) -> Weights {
    v.iter().cloned().collect()
}

/// Train the policy on `stream` and write `policy.onnx` (and its checkpoint, settings and the
/// TRL-format rollouts) into `out`. `stop_after`: stop (checkpointed) after that many groups
/// in all, as a kill after a checkpoint would; a later call resumes.
#[allow(clippy::too_many_arguments)]
pub fn train(
    g: &Arc<Graph>,
    base: &Settings,
    exec: &mut dyn Executor,
    stream: &Stream,
    set: &GrpoSettings,
    out: &Path,
    progress: bool,
    stop_after: Option<usize>,
) -> Result<TrainReport, LearnError> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |e: std::io::Error| LearnError::Io { path: path.clone(), reason: e.to_string() }
    };
    std::fs::create_dir_all(out).map_err(io(out))?;
    if set.group < 2 || set.horizon == 0 || set.stride == 0 {
        return Err(LearnError::Setup(format!(
            "group must be ≥ 2, horizon and stride ≥ 1 (got {}, {} and {})",
            set.group, set.horizon, set.stride
        )));
    }
    if !(set.policy_latency_ms.is_finite() && set.policy_latency_ms >= 0.0) {
        return Err(LearnError::Setup(format!(
            "policy_latency_ms must be a finite number ≥ 0, got {}",
            set.policy_latency_ms
        )));
    }
    let base = &Settings { policy_charge: PolicyCharge::Fixed(set.policy_latency_ms), ..base.clone() };
    let space = PolicySpace::of(g);
    let def = policy_model(&space, set.hidden);
    let ckpt_path = out.join("checkpoint.json");

    // Resume, or calibrate and fit π_ref.
    let resumed: Option<Checkpoint> = if ckpt_path.is_file() {
        let text = std::fs::read_to_string(&ckpt_path).map_err(io(&ckpt_path))?;
        let c: Checkpoint = serde_json::from_str(&text).map_err(|e| LearnError::Checkpoint {
            path: ckpt_path.clone(),
            reason: format!("not a checkpoint: {e}"),
        })?;
        if c.settings != *set {
            return Err(LearnError::Checkpoint {
                path: ckpt_path.clone(),
                reason: "it was written with other settings (remove it to start over)".into(),
            });
        }
        let expect = def.parameters();
        for (name, shape) in &expect {
            let n: usize = shape.iter().product();
            if !c.weights.iter().any(|(k, v)| k == name && v.len() == n) {
                return Err(LearnError::Checkpoint {
                    path: ckpt_path.clone(),
                    reason: format!(
                        "weight `{name}` is missing or not {n} values: the checkpoint is for another stack or model size"
                    ),
                });
            }
        }
        Some(c)
    } else {
        None
    };
    let driver_log = Arc::new(parking_lot::Mutex::new(DriverLog {
        decisions: resumed.as_ref().map(|c| c.driver.clone()).unwrap_or_default(),
        ..DriverLog::default()
    }));
    let (points, anchors, mut weights, reference, mut groups_done, mut rng, sft_samples) = match resumed {
        Some(c) => (c.points, c.anchors, weights_map(&c.weights), weights_map(&c.reference), c.groups_done, c.rng, 0),
        None => {
            let rec = Recording { inner: ZeroShot::default(), feedback: set.feedback, samples: Default::default() };
            let mut points = Vec::new();
            for &f in &set.calibration {
                points.push(zero_shot_run(g, base, exec, stream, f, Some(&rec)));
            }
            let anchors = Anchors::fit(&points, set.eps_fps)?;
            let mut samples = match set.reference {
                Reference::ZeroShot | Reference::Both => rec.samples.lock().clone(),
                Reference::Oracle => Vec::new(),
            };
            if set.reference != Reference::ZeroShot {
                for &f in &set.requirements {
                    samples.extend(oracle_samples(
                        g,
                        base,
                        exec,
                        stream,
                        f,
                        set.feedback,
                        set.oracle_window,
                        set.requirement_weight,
                    ));
                }
            }
            let w = sft(&def, &space, &samples, set)?;
            (points, anchors, w.clone(), w, 0, Rng(set.seed), samples.len())
        }
    };
    let resumed_at = (groups_done > 0).then_some(groups_done);

    let model = Arc::new(Trainable::new(def.clone(), &weights).map_err(|e| LearnError::Candle(e.to_string()))?);
    let refm = Trainable::new(def.clone(), &reference).map_err(|e| LearnError::Candle(e.to_string()))?;
    // Plain SGD: stateless, so a checkpoint (weights, position, generator) resumes exactly.
    let mut opt = candle_nn::SGD::new(model.vars(), set.lr).map_err(ce)?;

    // Branch points: every `stride` frames of every scene (a frame's position in its scene
    // counted in one pass), each with a whole horizon left in the scene; once per epoch. The
    // driver goes from one to the next.
    let mut starts = Vec::new();
    let mut pos = 0usize;
    for i in 0..stream.frames.len() {
        pos = if i > 0 && stream.scene[i] == stream.scene[i - 1] { pos + 1 } else { 0 };
        let whole = i + set.horizon <= stream.frames.len() && stream.scene[i + set.horizon - 1] == stream.scene[i];
        if pos.is_multiple_of(set.stride) && whole {
            starts.push(i);
        }
    }
    let total = starts.len() * set.epochs;
    let bar = progress.then(|| {
        let b = indicatif::ProgressBar::new(total as u64);
        b.set_style(
            indicatif::ProgressStyle::with_template("policy GRPO [{bar:30}] {pos}/{len} groups, reward {msg} ({eta})")
                .expect("template"),
        );
        b.set_position(groups_done as u64);
        b
    });
    let rollouts_path = out.join("rollouts.jsonl");
    let mut rollouts =
        std::fs::OpenOptions::new().create(true).append(true).open(&rollouts_path).map_err(io(&rollouts_path))?;
    let mut epoch_reward = vec![0.0; set.epochs];
    let mut epoch_n = vec![0usize; set.epochs];
    let tools: Vec<String> = g.tools.iter().map(|t| t.name.clone()).collect();

    let save = |weights: &Weights, groups_done: usize, rng: &Rng| {
        let driver = driver_log.lock();
        save_checkpoint(&ckpt_path, set, &anchors, &points, weights, &reference, groups_done, rng, &driver.decisions)
    };

    let mut group_index = 0usize;
    for epoch in 0..set.epochs {
        let mut driver: Option<Scheduler> = None;
        // Frames the driver has run in this scene, and their theoretical ms.
        let mut scene_so_far = (0usize, 0.0f64);
        for &start in &starts {
            let scene = stream.scene[start];
            let req = set.requirements[scene % set.requirements.len().max(1)];
            let new_scene = start == 0 || stream.scene[start - 1] != scene;
            if new_scene || driver.is_none() {
                scene_so_far = (0, 0.0);
                let mut settings = base.clone();
                settings.fps_requirement = req;
                let policy: Box<dyn PlanPolicy> = if set.on_policy {
                    Box::new(OnPolicy {
                        model: model.clone(),
                        space: space.clone(),
                        feedback: set.feedback,
                        log: driver_log.clone(),
                    })
                } else {
                    Box::new(ZeroShot::default())
                };
                driver = Some(Scheduler::new(g.clone(), settings, policy));
            }
            let drv = driver.as_mut().expect("set");
            if group_index < groups_done {
                // Resumed: replay the driver without training.
                advance(drv, exec, stream, start, set.stride, &mut scene_so_far);
                group_index += 1;
                continue;
            }
            let x = features(&drv.policy_context(), set.feedback);
            // The group: G plans sampled from π_old, each rolled out on a fork.
            let logits = logits_of(&model, &x)?;
            let mut plans = Vec::with_capacity(set.group);
            let mut rewards = Vec::with_capacity(set.group);
            for _ in 0..set.group {
                let d = space.decode(&logits, &mut |p| rng.pick(p));
                let r = reward(drv, exec, stream, start, set, &anchors, req, scene_so_far, &space.actions(&d));
                plans.push(d);
                rewards.push(r);
            }
            let mean = rewards.iter().sum::<f64>() / rewards.len() as f64;
            let sd = (rewards.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / rewards.len() as f64).sqrt();
            let adv: Vec<f32> = rewards.iter().map(|r| ((r - mean) / (sd + 1e-6)) as f32).collect();
            epoch_reward[epoch] += mean;
            epoch_n[epoch] += 1;
            // The TRL rows: the prompt as the `llm` policy's messages, the completion as its
            // JSON answer (the schema `llm::answer_schema` gives), reward and advantage.
            let user = drivingagent_scheduler::llm::prompt(&drv.policy_context()).to_string();
            for (d, (r, a)) in plans.iter().zip(rewards.iter().zip(&adv)) {
                let answer = serde_json::json!({
                    "tools": tools.iter().zip(space.actions(d)).map(|(t, a)| answer_tool(t, &a)).collect::<Vec<_>>(),
                    "rationale": format!("sampled by the learned policy (group {group_index})"),
                });
                let row = serde_json::json!({
                    "prompt": [
                        {"role": "system", "content": drivingagent_scheduler::llm::SYSTEM},
                        {"role": "user", "content": user},
                    ],
                    "completion": [{"role": "assistant", "content": answer.to_string()}],
                    "reward": r, "advantage": a, "group": group_index, "fps_requirement": req, "log_prob": d.logp,
                });
                use std::io::Write;
                writeln!(rollouts, "{row}").map_err(io(&rollouts_path))?;
            }
            if sd > 1e-9 {
                let n = plans.len();
                let xs = Tensor::from_slice(&x.repeat(n), (n, FEATURES), &Device::Cpu).map_err(ce)?;
                let masks: Vec<f32> = plans.iter().flat_map(|d| space.masks(d)).collect();
                let masks = Tensor::from_slice(&masks, (n, space.logits_len()), &Device::Cpu).map_err(ce)?;
                let oh: Vec<f32> = plans.iter().flat_map(|d| onehot(&space, d)).collect();
                let oh = Tensor::from_slice(&oh, (n, space.logits_len()), &Device::Cpu).map_err(ce)?;
                let old: Vec<f32> = plans.iter().map(|d| d.logp as f32).collect();
                let old = Tensor::from_slice(&old, n, &Device::Cpu).map_err(ce)?;
                let adv = Tensor::from_slice(&adv, n, &Device::Cpu).map_err(ce)?;
                let lref = decision_log_probs(&refm, &space, &xs, &masks, &oh)?.detach();
                for _ in 0..set.inner_steps {
                    let ld = decision_log_probs(&model, &space, &xs, &masks, &oh)?;
                    let lp = ld.sum(1).map_err(ce)?;
                    let ratio = (&lp - &old).map_err(ce)?.exp().map_err(ce)?;
                    let s1 = (&ratio * &adv).map_err(ce)?;
                    let s2 = (ratio.clamp(1.0 - set.clip, 1.0 + set.clip).map_err(ce)? * &adv).map_err(ce)?;
                    let surrogate = s1.minimum(&s2).map_err(ce)?.mean_all().map_err(ce)?;
                    // k3 per decision (as TRL does per token), summed over a plan's decisions
                    // and averaged over the group: on the whole plan's log-ratio, exp() grew
                    // without bound once the policy moved from π_ref, and training collapsed.
                    let dr = (&lref - &ld).map_err(ce)?;
                    let kl = ((dr.exp().map_err(ce)? - &dr).map_err(ce)? - 1.0)
                        .map_err(ce)?
                        .sum(1)
                        .map_err(ce)?
                        .mean_all()
                        .map_err(ce)?;
                    let loss = ((kl * set.kl).map_err(ce)? - surrogate).map_err(ce)?;
                    opt.backward_step(&loss).map_err(ce)?;
                }
            }
            // The driver goes on with its own plans (the policy's, greedy, or zero-shot's).
            advance(drv, exec, stream, start, set.stride, &mut scene_so_far);
            if let Some(e) = driver_log.lock().failed.take() {
                return Err(LearnError::Candle(e));
            }
            group_index += 1;
            groups_done = group_index;
            if let Some(b) = &bar {
                b.set_position(group_index as u64);
                b.set_message(format!("{mean:+.4}"));
            }
            if groups_done % set.checkpoint_every.max(1) == 0 || stop_after == Some(groups_done) {
                weights = model.weights().map_err(|e| LearnError::Candle(e.to_string()))?;
                save(&weights, groups_done, &rng)?;
            }
            if stop_after == Some(groups_done) {
                return Err(LearnError::Stopped { groups: groups_done, checkpoint: ckpt_path.clone() });
            }
        }
    }
    if let Some(b) = bar {
        b.finish();
    }
    weights = model.weights().map_err(|e| LearnError::Candle(e.to_string()))?;
    save(&weights, groups_done, &rng)?;
    let model_path = out.join("policy.onnx");
    def.write_onnx(&weights, &model_path)
        .map_err(|e| LearnError::Io { path: model_path.clone(), reason: e.to_string() })?;
    let settings_path = out.join("settings.ron");
    let text = ron::ser::to_string_pretty(set, Default::default()).map_err(|e| LearnError::Setup(e.to_string()))?;
    std::fs::write(&settings_path, text).map_err(io(&settings_path))?;
    Ok(TrainReport {
        model: model_path,
        points,
        anchors,
        sft_samples,
        reference: set.reference,
        groups: groups_done,
        epoch_reward: epoch_reward.iter().zip(&epoch_n).map(|(r, n)| r / (*n).max(1) as f64).collect(),
        resumed_at,
    })
}

/// One tool of an answer in the `llm` policy's format.
fn answer_tool(tool: &str, a: &Action) -> serde_json::Value {
    let (action, period) = match a {
        Action::Skip => ("skip", 1),
        Action::Reuse => ("reuse", 1),
        Action::Refresh { period_frames, .. } => ("refresh", *period_frames),
    };
    serde_json::json!({"tool": tool, "action": action, "period_frames": period})
}

#[allow(clippy::too_many_arguments)]
fn save_checkpoint(
    path: &Path,
    set: &GrpoSettings,
    anchors: &Anchors,
    points: &[Point],
    weights: &Weights,
    reference: &Weights,
    groups_done: usize,
    rng: &Rng,
    driver: &[(usize, Vec<usize>)],
) -> Result<(), LearnError> {
    let c = Checkpoint {
        settings: set.clone(),
        anchors: *anchors,
        points: points.to_vec(),
        weights: weights_vec(weights),
        reference: weights_vec(reference),
        groups_done,
        rng: rng.clone(),
        driver: driver.to_vec(),
    };
    let tmp = path.with_extension("json.tmp");
    let text = serde_json::to_string(&c).map_err(|e| LearnError::Setup(e.to_string()))?;
    std::fs::write(&tmp, text)
        .and_then(|_| std::fs::rename(&tmp, path))
        .map_err(|e| LearnError::Io { path: path.to_path_buf(), reason: e.to_string() })
}

/// Run the driver `stride` frames from `start` (fewer at the stream's end), adding them and
/// their theoretical ms to `scene_so_far`.
fn advance(
    drv: &mut Scheduler,
    exec: &mut dyn Executor,
    stream: &Stream,
    start: usize,
    stride: usize,
    scene_so_far: &mut (usize, f64),
) {
    let mut rec = drv.record();
    let end = (start + stride).min(stream.frames.len());
    for f in &stream.frames[start..end] {
        drv.step(exec, f, &mut rec);
        scene_so_far.1 += rec.theoretical_ms;
    }
    scene_so_far.0 += end - start;
}

/// The reward of one plan rolled out on a fork of the driver (module docs).
#[allow(clippy::too_many_arguments)]
fn reward(
    drv: &Scheduler,
    exec: &mut dyn Executor,
    stream: &Stream,
    start: usize,
    set: &GrpoSettings,
    anchors: &Anchors,
    req: f64,
    scene_so_far: (usize, f64),
    actions: &[Action],
) -> f64 {
    let Some(mut f) = drv.fork() else { return f64::NEG_INFINITY };
    oracle::install(&mut f, actions, stream.frames[start].event_time_ns);
    let mut rec = f.record();
    // The decision that made this plan is charged like every later one of the rollout (those
    // are in `theoretical_ms`, at the same fixed charge).
    let (mut ms, mut q, mut n) = (set.policy_latency_ms, 0.0, 0usize);
    let mut window_term = 0.0;
    for (k, frame) in stream.frames[start..start + set.horizon].iter().enumerate() {
        f.step(exec, frame, &mut rec);
        ms += rec.theoretical_ms;
        window_term += (rec.window_fps - req).abs() / req / set.horizon as f64;
        if let Some(m) = (stream.score)(start + k, &rec.control) {
            q += signed_quality(&m);
            n += 1;
        }
    }
    let m_star = q / n.max(1) as f64;
    let fps = set.horizon as f64 * 1000.0 / ms.max(1e-9);
    let r_epi = m_star - anchors.line(anchors.clip(fps));
    let r_dense = m_star; // mean of M_t + β V_ψ(t), no value model (β = 0)
    let off = match set.requirement_over {
        RequirementOver::Rollout => (fps - req).abs() / req,
        RequirementOver::Scene => {
            // The scene's FPS if the rest of it ran at the rollout's rate.
            let end = start + set.horizon;
            let rest =
                stream.scene[end.min(stream.scene.len())..].iter().take_while(|&&sc| sc == stream.scene[start]).count();
            let frames = scene_so_far.0 + set.horizon + rest;
            let scene_fps = frames as f64 * 1000.0
                / (scene_so_far.1 + ms * (set.horizon + rest) as f64 / set.horizon as f64).max(1e-9);
            (scene_fps - req).abs() / req
        }
        RequirementOver::Window => window_term,
    };
    r_epi + set.alpha * r_dense - set.requirement_weight * off
}

/// π_ref: maximise the log-probability of the reference plans (mapped to the nearest
/// decisions) given their contexts.
fn sft(def: &ModelDef, space: &PolicySpace, samples: &[Sample], set: &GrpoSettings) -> Result<Weights, LearnError> {
    let model =
        Trainable::new(def.clone(), &def.init_weights(set.seed)).map_err(|e| LearnError::Candle(e.to_string()))?;
    if samples.is_empty() {
        return model.weights().map_err(|e| LearnError::Candle(e.to_string()));
    }
    let n = samples.len();
    let decoded: Vec<Decoded> = samples.iter().map(|(_, a)| space.nearest(a)).collect();
    let xs: Vec<f32> = samples.iter().flat_map(|(x, _)| x.iter().copied()).collect();
    let xs = Tensor::from_slice(&xs, (n, FEATURES), &Device::Cpu).map_err(ce)?;
    let masks: Vec<f32> = decoded.iter().flat_map(|d| space.masks(d)).collect();
    let masks = Tensor::from_slice(&masks, (n, space.logits_len()), &Device::Cpu).map_err(ce)?;
    let oh: Vec<f32> = decoded.iter().flat_map(|d| onehot(space, d)).collect();
    let oh = Tensor::from_slice(&oh, (n, space.logits_len()), &Device::Cpu).map_err(ce)?;
    let mut opt =
        AdamW::new(model.vars(), ParamsAdamW { lr: 1e-2, weight_decay: 0.0, ..Default::default() }).map_err(ce)?;
    for _ in 0..set.sft_epochs {
        let lp = log_probs(&model, space, &xs, &masks, &oh)?;
        let loss = lp.mean_all().map_err(ce)?.neg().map_err(ce)?;
        opt.backward_step(&loss).map_err(ce)?;
    }
    model.weights().map_err(|e| LearnError::Candle(e.to_string()))
}
