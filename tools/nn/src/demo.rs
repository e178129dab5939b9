//! The demo stack's two models (schemas/examples/demo): tiny, seeded, untrained. They exist so
//! every contract and the runtime can be exercised end to end on any machine.

use std::path::Path;

use drivingagent_schemas::{DType, Dim, Shape};

use crate::{ModelDef, NnError, NodeDef, Op};

fn b() -> Dim {
    Dim::Symbol("B".into())
}

fn node(name: &str, op: Op, inputs: &[&str], output: &str) -> NodeDef {
    NodeDef { name: name.into(), op, inputs: inputs.iter().map(|s| s.to_string()).collect(), output: output.into() }
}

/// `bev [B,4,8,8] -> flatten -> linear(256,16) -> relu -> feat [B,16]`
pub fn encoder() -> ModelDef {
    ModelDef {
        name: "demo-encoder".into(),
        inputs: vec![("bev".into(), DType::F32, Shape(vec![b(), Dim::Fixed(4), Dim::Fixed(8), Dim::Fixed(8)]))],
        nodes: vec![
            node("flatten", Op::Flatten { axis: 1 }, &["bev"], "flat"),
            node("fc", Op::Linear { in_features: 256, out_features: 16 }, &["flat"], "h"),
            node("relu", Op::Relu, &["h"], "feat"),
        ],
        outputs: vec![("feat".into(), DType::F32, Shape(vec![b(), Dim::Fixed(16)]))],
    }
}

/// `concat(feat [B,16], cmd [B,3]) -> linear(19,32) -> tanh -> linear(32,12) -> traj [B,12]`
pub fn planner() -> ModelDef {
    ModelDef {
        name: "demo-planner".into(),
        inputs: vec![
            ("feat".into(), DType::F32, Shape(vec![b(), Dim::Fixed(16)])),
            ("cmd".into(), DType::F32, Shape(vec![b(), Dim::Fixed(3)])),
        ],
        nodes: vec![
            node("concat", Op::Concat { axis: 1 }, &["feat", "cmd"], "x"),
            node("fc1", Op::Linear { in_features: 19, out_features: 32 }, &["x"], "h"),
            node("tanh", Op::Tanh, &["h"], "a"),
            node("fc2", Op::Linear { in_features: 32, out_features: 12 }, &["a"], "traj"),
        ],
        outputs: vec![("traj".into(), DType::F32, Shape(vec![b(), Dim::Fixed(12)]))],
    }
}

/// Cross-attention of two queries from `feat [B,8]` over three tokens of `ext [B,12]`, with
/// every operator an attention module needs: `Reshape`, `Transpose`, `MatMul` of two computed
/// tensors, `Softmax`, `LayerNorm`, `Gather` and `Max`. Outputs the attended, projected feature
/// `y [B,8]` and the attention weights `att [B,2,3]`. (Not part of the demo stack: the
/// toolchain's check that candle and ONNX Runtime agree on these operators, and that they
/// train.)
pub fn attention() -> ModelDef {
    let lin = |i, o| Op::Linear { in_features: i, out_features: o };
    ModelDef {
        name: "demo-attention".into(),
        inputs: vec![
            ("feat".into(), DType::F32, Shape(vec![b(), Dim::Fixed(8)])),
            ("ext".into(), DType::F32, Shape(vec![b(), Dim::Fixed(12)])),
        ],
        nodes: vec![
            node("q", lin(8, 8), &["feat"], "q_flat"),
            node("q_split", Op::Reshape { shape: vec![0, 2, 4] }, &["q_flat"], "queries"),
            node("tok", Op::Reshape { shape: vec![0, 3, -1] }, &["ext"], "tokens"),
            node("k", lin(4, 4), &["tokens"], "keys"),
            node("v", lin(4, 4), &["tokens"], "values"),
            node("kt", Op::Transpose { perm: vec![0, 2, 1] }, &["keys"], "keys_t"),
            node("scores", Op::MatMul, &["queries", "keys_t"], "logits"),
            node("softmax", Op::Softmax { axis: -1 }, &["logits"], "att"),
            node("mix", Op::MatMul, &["att", "values"], "ctx"),
            node("norm", Op::LayerNorm { features: 4, epsilon: 1e-5 }, &["ctx"], "ctx_n"),
            node("pick", Op::Gather { axis: 1, indices: vec![1, 0, -1] }, &["ctx_n"], "picked"),
            node("flat", Op::Reshape { shape: vec![0, -1] }, &["picked"], "picked_flat"),
            node("max", Op::Max, &["picked_flat", "ext"], "m"),
            node("out", lin(12, 8), &["m"], "y"),
        ],
        outputs: vec![
            ("y".into(), DType::F32, Shape(vec![b(), Dim::Fixed(8)])),
            ("att".into(), DType::F32, Shape(vec![b(), Dim::Fixed(2), Dim::Fixed(3)])),
        ],
    }
}

/// (file name, ONNX bytes) of every demo model, with fixed seeds.
pub fn demo_models() -> Result<Vec<(&'static str, Vec<u8>)>, NnError> {
    let e = encoder();
    let p = planner();
    Ok(vec![("encoder.onnx", e.to_onnx(&e.init_weights(11))?), ("planner.onnx", p.to_onnx(&p.init_weights(12))?)])
}

pub fn write_demo_models(dir: &Path) -> Result<(), NnError> {
    std::fs::create_dir_all(dir).map_err(|source| NnError::Write { path: dir.display().to_string(), source })?;
    for (name, bytes) in demo_models()? {
        let path = dir.join(name);
        std::fs::write(&path, bytes).map_err(|source| NnError::Write { path: path.display().to_string(), source })?;
    }
    Ok(())
}
