//! Step 4, generation: a spec and a module for a gap. The built-in generator draws from a typed
//! family grammar (the paper's appendix adapters): a **gate** (a learned sigmoid gate on a
//! residual computed from the planner's feature and the external tokens), a **signal gate** (the
//! same, with a scalar gate that only the external tokens open), **FiLM** conditioning
//! (the external tokens scale and shift the planner's feature) and a **concept bottleneck** (the
//! external tokens squeezed into a few sigmoid concepts, projected back as a residual). Every
//! family is a residual whose last layer starts at zero, so an untrained adapter leaves the host
//! exactly as it was. Two families attend: **cross-attention** (two queries from the planner's
//! feature attend over four tokens projected from the external field: `Reshape`, `Transpose`,
//! `MatMul` of two activations, `Softmax`, `LayerNorm`) and a **credit router** (the planner's
//! feature assigns softmax credit over `k` routes read from the external field, and the
//! credited mix is the residual).

use drivingagent_nn::{ModelDef, NodeDef, Op, Weights};
use drivingagent_schemas::{DType, DesignSpec, ExecutionClass, Shape, SpecField, SpecRuntime};
use serde::{Deserialize, Serialize};

use crate::gap::Gap;
use crate::space::DesignSpace;
use crate::verify::RepairSignal;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Family {
    /// The external tokens alone open a scalar gate (starting nearly shut) on a residual
    /// computed from the feature and the tokens: without a signal from the external component
    /// the host's feature passes unchanged, so the adapter cannot buy its gain with a bias.
    SignalGate(usize),
    Gate(usize),
    Film(usize),
    Bottleneck(usize),
    /// Cross-attention of [`XATTN_QUERIES`] planner queries over [`XATTN_TOKENS`] external
    /// tokens, each of this width.
    CrossAttention(usize),
    /// A credit router over this many external routes (each [`ROUTE_WIDTH`] wide).
    Router(usize),
}

/// Queries a cross-attention adapter draws from the planner's feature.
pub const XATTN_QUERIES: usize = 2;
/// Tokens a cross-attention adapter projects the external field into.
pub const XATTN_TOKENS: usize = 4;
/// Width of each route of a credit router.
pub const ROUTE_WIDTH: usize = 16;

/// What the design agent knows of a family, in one place: the name its labels start with
/// (`film32` is FiLM at size 32), what it is and what its size means (the LLM generator's
/// grammar shows both), the sizes a model may ask for, and how to make one.
pub struct FamilyInfo {
    pub name: &'static str,
    pub what: &'static str,
    pub size_means: &'static str,
    /// Inclusive range of sizes an answer may name.
    pub sizes: (usize, usize),
    pub make: fn(usize) -> Family,
}

/// Every family, in the order the LLM generator's grammar lists them.
pub const FAMILIES: [FamilyInfo; 6] = [
    FamilyInfo {
        name: "sgate",
        what: "the external tokens alone open a scalar gate (starting nearly shut) on a residual from feature and tokens",
        size_means: "hidden width",
        sizes: (4, 256),
        make: Family::SignalGate,
    },
    FamilyInfo {
        name: "gate",
        what: "a learned per-channel sigmoid gate on a residual from feature and tokens",
        size_means: "hidden width",
        sizes: (4, 256),
        make: Family::Gate,
    },
    FamilyInfo {
        name: "film",
        what: "the external tokens scale and shift the feature (FiLM)",
        size_means: "hidden width",
        sizes: (4, 256),
        make: Family::Film,
    },
    FamilyInfo {
        name: "bottleneck",
        what: "the external tokens squeezed into a few sigmoid concepts, projected back as a residual",
        size_means: "concepts",
        sizes: (2, 64),
        make: Family::Bottleneck,
    },
    FamilyInfo {
        name: "xattn",
        what: "two queries from the feature attend (softmax) over four tokens projected from the external field; layer-normed, projected back as a residual",
        size_means: "attention width",
        sizes: (4, 128),
        make: Family::CrossAttention,
    },
    FamilyInfo {
        name: "router",
        what: "the feature assigns softmax credit over routes read from the external field; the credited mix, projected back, is the residual",
        size_means: "routes",
        sizes: (2, 64),
        make: Family::Router,
    },
];

impl Family {
    /// This family's entry in [`FAMILIES`].
    pub fn info(self) -> &'static FamilyInfo {
        let i = match self {
            Family::SignalGate(_) => 0,
            Family::Gate(_) => 1,
            Family::Film(_) => 2,
            Family::Bottleneck(_) => 3,
            Family::CrossAttention(_) => 4,
            Family::Router(_) => 5,
        };
        &FAMILIES[i]
    }

    /// The family's name and size: `sgate64`, `film32`, `xattn16`.
    pub fn label(self) -> String {
        format!("{}{}", self.info().name, self.size())
    }

    /// The family's size: hidden width, concepts, attention width or routes.
    pub fn size(self) -> usize {
        match self {
            Family::SignalGate(n)
            | Family::Gate(n)
            | Family::Film(n)
            | Family::Bottleneck(n)
            | Family::CrossAttention(n)
            | Family::Router(n) => n,
        }
    }

    /// The same family at size `n`.
    pub fn with_size(self, n: usize) -> Family {
        (self.info().make)(n)
    }

    /// Parse a label (`gate64`, `film32`, `bottleneck8`).
    pub fn parse(s: &str) -> Option<Family> {
        let split = s.find(|c: char| c.is_ascii_digit())?;
        let n: usize = s[split..].parse().ok()?;
        FAMILIES.iter().find(|f| f.name == &s[..split]).map(|f| (f.make)(n))
    }

    fn shrink(self) -> Family {
        let floor = if matches!(self, Family::Bottleneck(_) | Family::Router(_)) { 2 } else { 4 };
        self.with_size((self.size() / 2).max(floor))
    }
}

/// A proposed module with its spec and initial weights.
#[derive(Clone, Debug)]
pub struct Candidate {
    pub spec: DesignSpec,
    pub module: ModelDef,
    pub init: Weights,
}

/// What a generator can get wrong in its own right (a bad answer is a repair signal instead).
#[derive(Debug, thiserror::Error)]
pub enum GenerateError {
    #[error("the generator has nothing to propose for gap `{0}`")]
    Exhausted(String),
    /// The LLM generator's model could not be asked (its endpoint's words).
    #[error("the design model could not be asked: {0}")]
    Model(String),
    /// The model answered with nothing usable (what was wrong with it).
    #[error("the design model's answer is not usable: {0}")]
    BadAnswer(String),
}

pub trait Generator {
    /// Candidates for `gap` in design round `round`, given the repair signals of earlier rounds.
    fn propose(
        &mut self,
        space: &DesignSpace,
        gap: &Gap,
        round: usize,
        repairs: &[RepairSignal],
    ) -> Result<Vec<Candidate>, GenerateError>;

    /// The last prompt and answer of a generator that asks a model (for the design log).
    fn last_exchange(&self) -> Option<(String, String)> {
        None
    }

    /// An answer an earlier run got for the next round: a generator that asks a model uses it
    /// instead of asking again (a resumed run then decides as the first would have).
    fn replay(&mut self, _answer: String) {}
}

/// The built-in generator: round 0 proposes one module of each family; a later round re-sizes
/// the families named in repair signals (halved when a budget was exceeded, doubled when the
/// gate found no improvement) and drops those that failed verification for a structural reason.
pub struct Builtin {
    pub seed: u64,
    families: Vec<Family>,
}

impl Builtin {
    pub fn new(seed: u64) -> Builtin {
        Builtin { seed, families: BUILTIN_FAMILIES.to_vec() }
    }
}

/// What the built-in generator proposes in round 0, in this order.
pub const BUILTIN_FAMILIES: [Family; 6] = [
    Family::SignalGate(64),
    Family::Bottleneck(16),
    Family::Gate(64),
    Family::Film(32),
    Family::CrossAttention(16),
    Family::Router(8),
];

pub const LATENCY_BUDGET_MS: f64 = 1.0;
pub const PARAMETER_BUDGET: u64 = 200_000;

impl Generator for Builtin {
    fn propose(
        &mut self,
        space: &DesignSpace,
        gap: &Gap,
        round: usize,
        repairs: &[RepairSignal],
    ) -> Result<Vec<Candidate>, GenerateError> {
        if round > 0 {
            let mut next = Vec::new();
            for f in &self.families {
                let name = candidate_name(gap, *f);
                let mine: Vec<&RepairSignal> = repairs.iter().filter(|r| r.candidate == name).collect();
                if mine.iter().any(|r| r.what == "budget") {
                    next.push(f.shrink());
                } else if mine.iter().any(|r| r.what == "no_improvement") {
                    next.push(f.with_size(f.size() * 2));
                } else if mine.is_empty() {
                    next.push(*f);
                }
            }
            next.dedup();
            self.families = next;
        }
        if self.families.is_empty() {
            return Err(GenerateError::Exhausted(gap.name.clone()));
        }
        self.families.iter().map(|f| Ok(build(space, gap, *f, self.seed))).collect()
    }
}

pub fn candidate_name(gap: &Gap, f: Family) -> String {
    format!("{}-{}", gap.short, f.label())
}

fn node(name: &str, op: Op, inputs: &[&str], output: &str) -> NodeDef {
    NodeDef { name: name.into(), op, inputs: inputs.iter().map(|s| s.to_string()).collect(), output: output.into() }
}

/// The spec and module of family `f` for `gap`.
pub fn build(space: &DesignSpace, gap: &Gap, f: Family, seed: u64) -> Candidate {
    let name = candidate_name(gap, f);
    let (feat, ext) = gap_fields(space, gap);
    let (d, e) = (feat.shape.elements_with(1) as usize, ext.shape.elements_with(1) as usize);
    let out_field = output_field(gap, &name);
    let (fi, xi, o) = (feat.field.as_str(), ext.field.as_str(), out_field.as_str());
    let lin = |a, b| Op::Linear { in_features: a, out_features: b };
    let mut zero = Vec::new();
    let mut shut = None;
    let nodes = match f {
        Family::SignalGate(h) => {
            zero.push("adapter.delta");
            shut = Some("adapter.gate.bias");
            vec![
                node("adapter.gate", lin(e, 1), &[xi], "adapter/g_logit"),
                node("adapter.sig", Op::Sigmoid, &["adapter/g_logit"], "adapter/g"),
                node("adapter.cat", Op::Concat { axis: 1 }, &[fi, xi], "adapter/cat"),
                node("adapter.fc", lin(d + e, h), &["adapter/cat"], "adapter/h"),
                node("adapter.act", Op::Relu, &["adapter/h"], "adapter/a"),
                node("adapter.delta", lin(h, d), &["adapter/a"], "adapter/delta"),
                node("adapter.mul", Op::Mul, &["adapter/g", "adapter/delta"], "adapter/gd"),
                node("adapter.sum", Op::Add, &[fi, "adapter/gd"], o),
            ]
        }
        Family::Gate(h) => {
            zero.push("adapter.delta");
            vec![
                node("adapter.cat", Op::Concat { axis: 1 }, &[fi, xi], "adapter/cat"),
                node("adapter.fc", lin(d + e, h), &["adapter/cat"], "adapter/h"),
                node("adapter.act", Op::Relu, &["adapter/h"], "adapter/a"),
                node("adapter.gate", lin(h, d), &["adapter/a"], "adapter/g_logit"),
                node("adapter.sig", Op::Sigmoid, &["adapter/g_logit"], "adapter/g"),
                node("adapter.delta", lin(h, d), &["adapter/a"], "adapter/delta"),
                node("adapter.mul", Op::Mul, &["adapter/g", "adapter/delta"], "adapter/gd"),
                node("adapter.sum", Op::Add, &[fi, "adapter/gd"], o),
            ]
        }
        Family::Film(h) => {
            zero.extend(["adapter.gamma", "adapter.beta"]);
            vec![
                node("adapter.fc", lin(e, h), &[xi], "adapter/h"),
                node("adapter.act", Op::Relu, &["adapter/h"], "adapter/a"),
                node("adapter.gamma", lin(h, d), &["adapter/a"], "adapter/gamma_raw"),
                node("adapter.tanh", Op::Tanh, &["adapter/gamma_raw"], "adapter/gamma"),
                node("adapter.beta", lin(h, d), &["adapter/a"], "adapter/beta"),
                node("adapter.scale", Op::Mul, &[fi, "adapter/gamma"], "adapter/fg"),
                node("adapter.add1", Op::Add, &[fi, "adapter/fg"], "adapter/scaled"),
                node("adapter.add2", Op::Add, &["adapter/scaled", "adapter/beta"], o),
            ]
        }
        Family::Bottleneck(k) => {
            zero.push("adapter.up");
            vec![
                node("adapter.concepts", lin(e, k), &[xi], "adapter/c_logit"),
                node("adapter.sig", Op::Sigmoid, &["adapter/c_logit"], "adapter/c"),
                node("adapter.up", lin(k, d), &["adapter/c"], "adapter/delta"),
                node("adapter.sum", Op::Add, &[fi, "adapter/delta"], o),
            ]
        }
        Family::CrossAttention(h) => {
            zero.push("adapter.delta");
            let (q, t) = (XATTN_QUERIES, XATTN_TOKENS);
            let split = |n: usize| Op::Reshape { shape: vec![0, n as i64, h as i64] };
            vec![
                node("adapter.q", lin(d, q * h), &[fi], "adapter/q_flat"),
                node("adapter.q_split", split(q), &["adapter/q_flat"], "adapter/q"),
                node("adapter.tok", lin(e, t * h), &[xi], "adapter/tok_flat"),
                node("adapter.tok_split", split(t), &["adapter/tok_flat"], "adapter/tok"),
                node("adapter.k", lin(h, h), &["adapter/tok"], "adapter/k"),
                node("adapter.v", lin(h, h), &["adapter/tok"], "adapter/v"),
                node("adapter.kt", Op::Transpose { perm: vec![0, 2, 1] }, &["adapter/k"], "adapter/kt"),
                node("adapter.scores", Op::MatMul, &["adapter/q", "adapter/kt"], "adapter/logits"),
                node("adapter.softmax", Op::Softmax { axis: -1 }, &["adapter/logits"], "adapter/att"),
                node("adapter.mix", Op::MatMul, &["adapter/att", "adapter/v"], "adapter/ctx"),
                node("adapter.ctx_flat", Op::Reshape { shape: vec![0, -1] }, &["adapter/ctx"], "adapter/ctx_flat"),
                node(
                    "adapter.norm",
                    Op::LayerNorm { features: q * h, epsilon: 1e-5 },
                    &["adapter/ctx_flat"],
                    "adapter/ctx_n",
                ),
                node("adapter.delta", lin(q * h, d), &["adapter/ctx_n"], "adapter/delta"),
                node("adapter.sum", Op::Add, &[fi, "adapter/delta"], o),
            ]
        }
        Family::Router(k) => {
            zero.push("adapter.delta");
            let w = ROUTE_WIDTH;
            vec![
                node("adapter.routes", lin(e, k * w), &[xi], "adapter/routes_flat"),
                node(
                    "adapter.routes_split",
                    Op::Reshape { shape: vec![0, k as i64, w as i64] },
                    &["adapter/routes_flat"],
                    "adapter/routes",
                ),
                node("adapter.credit", lin(d, k), &[fi], "adapter/credit_logit"),
                node("adapter.softmax", Op::Softmax { axis: -1 }, &["adapter/credit_logit"], "adapter/credit"),
                node(
                    "adapter.credit_row",
                    Op::Reshape { shape: vec![0, 1, k as i64] },
                    &["adapter/credit"],
                    "adapter/credit_row",
                ),
                node("adapter.mix", Op::MatMul, &["adapter/credit_row", "adapter/routes"], "adapter/mixed"),
                node(
                    "adapter.mixed_flat",
                    Op::Reshape { shape: vec![0, -1] },
                    &["adapter/mixed"],
                    "adapter/mixed_flat",
                ),
                node("adapter.act", Op::Relu, &["adapter/mixed_flat"], "adapter/a"),
                node("adapter.delta", lin(w, d), &["adapter/a"], "adapter/delta"),
                node("adapter.sum", Op::Add, &[fi, "adapter/delta"], o),
            ]
        }
    };
    let module = ModelDef {
        name: name.clone(),
        inputs: vec![
            (feat.field.clone(), feat.dtype, feat.shape.clone()),
            (ext.field.clone(), ext.dtype, ext.shape.clone()),
        ],
        nodes,
        outputs: vec![(out_field.clone(), DType::F32, feat.shape.clone())],
    };
    let mut init = module.init_weights(seed);
    if let Some(b) = shut.and_then(|n| init.get_mut(n)) {
        // Nearly shut: sigmoid(−2) ≈ 0.12.
        b.iter_mut().for_each(|x| *x = -2.0);
    }
    for z in zero {
        for suffix in ["weight", "bias"] {
            if let Some(w) = init.get_mut(&format!("{z}.{suffix}")) {
                w.iter_mut().for_each(|x| *x = 0.0);
            }
        }
    }
    let spec = spec_for(gap, &name, f.label(), feat, ext, out_field);
    Candidate { spec, module, init }
}

/// The spec of a candidate `name` for `gap`: the adapter reads the host's feature and the
/// external field at `pre_planning` and writes `out_field` (the feature's replacement).
fn spec_for(gap: &Gap, name: &str, family: String, feat: SpecField, ext: SpecField, out_field: String) -> DesignSpec {
    DesignSpec {
        name: name.to_string(),
        gap: gap.name.clone(),
        recipe: gap.recipe.clone(),
        attachment_point: "pre_planning".into(),
        host_tool: gap.host.clone(),
        family,
        required_inputs: vec![feat.clone()],
        optional_inputs: vec![ext],
        rewrites: feat.field.clone(),
        output: SpecField { field: out_field, dtype: DType::F32, shape: feat.shape },
        runtime: SpecRuntime {
            execution_class: ExecutionClass::Inline,
            affects_current_frame: true,
            latest_wins: true,
            latency_budget_ms: LATENCY_BUDGET_MS,
            parameter_budget: PARAMETER_BUDGET,
        },
        margin: 0.05,
    }
}

/// The two fields every adapter for `gap` reads, as the space has them: the host's feature it
/// rewrites, and the external field.
fn gap_fields(space: &DesignSpace, gap: &Gap) -> (SpecField, SpecField) {
    let field = |n: &str| {
        let v = space.field(n).expect("gap fields come from the space");
        SpecField { field: n.to_string(), dtype: v.dtype, shape: v.shape.clone() }
    };
    (field(&gap.rewrites), field(&gap.field))
}

/// The output field of a candidate `name` that rewrites `gap`'s feature.
pub fn output_field(gap: &Gap, name: &str) -> String {
    format!("{}_{}", gap.rewrites, name.replace('-', "_"))
}

/// A candidate whose module a generator wrote itself (the LLM generator): `nodes` read the
/// host's feature and the external field by their field names and write `out` (renamed to the
/// candidate's output field); the spec is the gap's, as for the grammar's families; weights
/// start from the toolchain's initialisation. Whether the nodes fit is verification's to say
/// (repair signals), not this function's.
pub fn build_module(space: &DesignSpace, gap: &Gap, name: &str, mut nodes: Vec<NodeDef>, seed: u64) -> Candidate {
    let (feat, ext) = gap_fields(space, gap);
    let out_field = output_field(gap, name);
    for n in &mut nodes {
        if n.output == "out" {
            n.output = out_field.clone();
        }
        for i in &mut n.inputs {
            if i == "out" {
                *i = out_field.clone();
            }
        }
    }
    let module = ModelDef {
        name: name.to_string(),
        inputs: vec![
            (feat.field.clone(), feat.dtype, feat.shape.clone()),
            (ext.field.clone(), ext.dtype, ext.shape.clone()),
        ],
        nodes,
        outputs: vec![(out_field.clone(), DType::F32, feat.shape.clone())],
    };
    // Weights only for a module within the parameter budget: a model's answer may declare a
    // layer of 10^18 weights, which verification refuses by its count (a budget signal)
    // without anything allocating them.
    let init = if module.parameter_count() <= PARAMETER_BUDGET { module.init_weights(seed) } else { Weights::new() };
    let spec = spec_for(gap, name, "module".into(), feat, ext, out_field);
    Candidate { spec, module, init }
}

/// The shape of a spec field, for messages.
pub fn shape_text(s: &Shape) -> String {
    s.to_string()
}
