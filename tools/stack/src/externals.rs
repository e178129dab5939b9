//! The external components beside the planners (the paper's VLM, VL-SAM, knowledge retrieval
//! and language encoder roles), present in the reference stack but read by no planner: the
//! design agent's adapters connect them later.
//!
//! - **long-tail proposer** ([`crate::longtail`]): trained; is something unusual in view, where.
//! - **long-tail segmenter** ([`segmenter`]): trained; a 32 × 32 mask (2 m cells) of the unusual
//!   object, from the open-set view and the proposer's proposal. Useful only when the proposer fired: its
//!   profile's activation policy names the proposal as its signal.
//! - **knowledge retrieval** ([`retrieval`]): analytic (hand-set weights, documented here). A
//!   zone descriptor is read from the BEV's zone channels (global averages of light, speed
//!   limit, closed lane and road), and scored against an embedded rule base — one unit vector
//!   per rule in the same descriptor space — by a dot product with every rule: a brute-force
//!   nearest-neighbour search whose best score names the rule that applies.
//! - **instruction encoder** ([`instruction_encoder`]): analytic; the instruction's hashed bag
//!   of words (a stream field, the tokenizer's output) through a fixed seeded random projection
//!   and tanh — a deterministic text embedding, not a trained one.

use drivingagent_nn::{ModelDef, NodeDef, Op, Weights};
use drivingagent_schemas::{DType, Dim, Shape};
use drivingagent_world::frame::{BEV_CHANNELS, BEV_SIZE, FutureBox, channel};
use drivingagent_world::sim::Class;

use crate::{PROPOSAL_LEN, StackDef, TargetKind, ToolPart};

/// The segmenter's mask: 32 × 32 cells of 2 m over ±32 m.
pub const MASK_SIDE: usize = 32;
pub const MASK_LEN: usize = MASK_SIDE * MASK_SIDE;
/// The instruction's hashed bag of words (stream field `instruction_bow`).
pub const BOW_LEN: usize = 64;
pub const EMBED_LEN: usize = 32;

/// The rule base: (rule, descriptor over [light, speed limit, closed lane, open road]).
pub const RULES: [(&str, [f32; 4]); 6] = [
    ("traffic light ahead: stop on red, proceed on green", [1.0, 0.0, 0.0, 0.2]),
    ("speed-limit zone: keep below the posted limit", [0.0, 1.0, 0.0, 0.2]),
    ("closed lane: merge early, do not enter the closed lane", [0.0, 0.0, 1.0, 0.2]),
    ("works zone with a limit and a closed lane: slow down and merge", [0.0, 0.7, 0.7, 0.1]),
    ("signalised junction with a speed limit", [0.7, 0.7, 0.0, 0.1]),
    ("open road: keep lane and safe distance", [0.0, 0.0, 0.0, 1.0]),
];

fn b() -> Dim {
    Dim::Symbol("B".into())
}

fn sh(dims: &[u64]) -> Shape {
    let mut v = vec![b()];
    v.extend(dims.iter().map(|&d| Dim::Fixed(d)));
    Shape(v)
}

fn node(name: &str, op: Op, inputs: &[&str], output: &str) -> NodeDef {
    NodeDef { name: name.into(), op, inputs: inputs.iter().map(|s| s.to_string()).collect(), output: output.into() }
}

fn bev_shape() -> Shape {
    sh(&[BEV_CHANNELS as u64, BEV_SIZE as u64, BEV_SIZE as u64])
}

/// The long-tail segmenter (VL-SAM's role): reads the open-set view and the proposal, trained
/// on the world with the ground-truth proposal as its proposal input. Slower than the proposer
/// (more inputs, a wider layer).
pub fn segmenter() -> StackDef {
    let graph = ModelDef {
        name: "longtail".into(),
        inputs: vec![
            ("open_view".into(), DType::F32, crate::open_view_shape()),
            ("proposal".into(), DType::F32, sh(&[PROPOSAL_LEN as u64])),
        ],
        nodes: vec![
            node("segmenter.pool", Op::AvgPool { k: 2 }, &["open_view"], "segmenter/pooled"),
            node("segmenter.flat", Op::Flatten { axis: 1 }, &["segmenter/pooled"], "segmenter/flat"),
            node("segmenter.cat", Op::Concat { axis: 1 }, &["segmenter/flat", "proposal"], "segmenter/q"),
            node(
                "segmenter.fc1",
                Op::Linear { in_features: 1024 + PROPOSAL_LEN, out_features: 384 },
                &["segmenter/q"],
                "segmenter/h",
            ),
            node("segmenter.act", Op::Relu, &["segmenter/h"], "segmenter/a"),
            node(
                "segmenter.fc2",
                Op::Linear { in_features: 384, out_features: MASK_LEN },
                &["segmenter/a"],
                "segmenter/logits",
            ),
            node("segmenter.sig", Op::Sigmoid, &["segmenter/logits"], "mask"),
        ],
        outputs: vec![("mask".into(), DType::F32, sh(&[MASK_LEN as u64]))],
    };
    StackDef {
        name: "longtail",
        graph,
        parts: vec![ToolPart {
            tool: "longtail-segmenter",
            prefix: "segmenter.",
            inputs: vec![
                ("open_view", DType::F32, crate::open_view_shape()),
                ("proposal", DType::F32, sh(&[PROPOSAL_LEN as u64])),
            ],
            outputs: vec![("mask", DType::F32, sh(&[MASK_LEN as u64]))],
        }],
        targets: vec![(0, TargetKind::Mask, 1.0)],
    }
}

/// The 32 × 32 hazard mask target (ego frame).
pub fn hazard_mask(boxes: &[FutureBox], out: &mut [f32]) {
    crate::rasterize(boxes.iter().filter(|b| matches!(b.class, Class::Hazard(_))), 64 / MASK_SIDE, out);
}

/// Knowledge retrieval with its hand-set weights.
pub fn retrieval() -> (StackDef, Weights) {
    let graph = ModelDef {
        name: "knowledge".into(),
        inputs: vec![("bev".into(), DType::F32, bev_shape())],
        nodes: vec![
            node("retrieval.pool", Op::AvgPool { k: BEV_SIZE }, &["bev"], "retrieval/pooled"),
            node("retrieval.flat", Op::Flatten { axis: 1 }, &["retrieval/pooled"], "retrieval/flat"),
            node(
                "retrieval.query",
                Op::Linear { in_features: BEV_CHANNELS, out_features: 4 },
                &["retrieval/flat"],
                "retrieval/q",
            ),
            node("retrieval.relu", Op::Relu, &["retrieval/q"], "retrieval/qr"),
            node(
                "retrieval.search",
                Op::Linear { in_features: 4, out_features: RULES.len() },
                &["retrieval/qr"],
                "scores",
            ),
        ],
        outputs: vec![("scores".into(), DType::F32, sh(&[RULES.len() as u64]))],
    };
    let mut w = Weights::new();
    // Query: [light, speed limit, closed lane, open road] from the channel averages; the
    // scales bring a zone that covers a tenth of the view to about 1.
    let mut q = vec![0.0f32; BEV_CHANNELS * 4];
    q[channel::LIGHT * 4] = 40.0;
    q[channel::SPEED_LIMIT * 4 + 1] = 12.0;
    q[channel::NO_ENTRY * 4 + 2] = 12.0;
    q[channel::ROAD * 4 + 3] = 1.0;
    w.insert("retrieval.query.weight".into(), q);
    w.insert("retrieval.query.bias".into(), vec![0.0; 4]);
    // Search: one unit-norm rule embedding per output (a dot product with every rule).
    let mut s = vec![0.0f32; 4 * RULES.len()];
    for (r, (_, d)) in RULES.iter().enumerate() {
        let n = d.iter().map(|v| v * v).sum::<f32>().sqrt();
        for (k, v) in d.iter().enumerate() {
            s[k * RULES.len() + r] = v / n;
        }
    }
    w.insert("retrieval.search.weight".into(), s);
    w.insert("retrieval.search.bias".into(), vec![0.0; RULES.len()]);
    let def = StackDef {
        name: "knowledge",
        graph,
        parts: vec![ToolPart {
            tool: "knowledge-retrieval",
            prefix: "retrieval.",
            inputs: vec![("bev", DType::F32, bev_shape())],
            outputs: vec![("scores", DType::F32, sh(&[RULES.len() as u64]))],
        }],
        targets: vec![],
    };
    (def, w)
}

/// The instruction encoder with its fixed random projection (seed 11).
pub fn instruction_encoder() -> (StackDef, Weights) {
    let graph = ModelDef {
        name: "instruction".into(),
        inputs: vec![("instruction_bow".into(), DType::F32, sh(&[BOW_LEN as u64]))],
        nodes: vec![
            node(
                "encoder.proj",
                Op::Linear { in_features: BOW_LEN, out_features: EMBED_LEN },
                &["instruction_bow"],
                "encoder/h",
            ),
            node("encoder.act", Op::Tanh, &["encoder/h"], "embedding"),
        ],
        outputs: vec![("embedding".into(), DType::F32, sh(&[EMBED_LEN as u64]))],
    };
    let w = graph.init_weights(11);
    let def = StackDef {
        name: "instruction",
        graph,
        parts: vec![ToolPart {
            tool: "instruction-encoder",
            prefix: "encoder.",
            inputs: vec![("instruction_bow", DType::F32, sh(&[BOW_LEN as u64]))],
            outputs: vec![("embedding", DType::F32, sh(&[EMBED_LEN as u64]))],
        }],
        targets: vec![],
    };
    (def, w)
}

/// The hashed bag of words of an instruction's token ids (the tokenizer side of the encoder):
/// counts of `id % BOW_LEN`, scaled to unit length.
pub fn bag_of_words(tokens: &[i64], out: &mut [f32]) {
    out.iter_mut().for_each(|v| *v = 0.0);
    for &t in tokens.iter().filter(|&&t| t > 0) {
        out[(t as usize) % out.len()] += 1.0;
    }
    let n = out.iter().map(|v| v * v).sum::<f32>().sqrt();
    if n > 0.0 {
        out.iter_mut().for_each(|v| *v /= n);
    }
}
