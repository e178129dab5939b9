//! A typed model definition and its ONNX export.

use std::collections::BTreeMap;
use std::path::Path;

use drivingagent_schemas::{DType, Dim, Shape};
use onnx_rs::ast::{
    Attribute, AttributeType, DataType, Dimension, Graph, Model, Node, OpType, OperatorSetId, TensorProto, TensorShape,
    TensorShapeDimension, TensorTypeProto, TypeProto, TypeValue, ValueInfo,
};

use crate::NnError;

/// ONNX opset the exporter writes (ONNX Runtime 1.32 runs it).
pub const OPSET: i64 = 17;

/// Named weights of a model, each a flat f32 buffer in row-major order.
pub type Weights = BTreeMap<String, Vec<f32>>;

/// SplitMix64: seeded, portable, and enough for initialisation and batch sampling.
pub(crate) struct SplitMix(u64);

impl SplitMix {
    pub(crate) fn new(seed: u64) -> SplitMix {
        SplitMix(seed ^ 0x9E37_79B9_7F4A_7C15)
    }
    pub(crate) fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    pub(crate) fn unit(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// A layer or operator. Parameterised ops own weights named `<node>.weight`, `<node>.bias`.
/// Serialised (serde) as `"Relu"` or `{"Linear": {"in_features": 8, "out_features": 4}}`: the
/// model-definition format a generator (the design agent's LLM generator) writes.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub enum Op {
    /// `y = x · W + b` over the last axis; W is `[in_features, out_features]`.
    Linear {
        in_features: usize,
        out_features: usize,
    },
    Relu,
    Tanh,
    Sigmoid,
    /// Flatten to 2-D at `axis`.
    Flatten {
        axis: i64,
    },
    Add,
    Mul,
    ReduceSum {
        axes: Vec<i64>,
        keepdims: bool,
    },
    Concat {
        axis: i64,
    },
    Identity,
    /// Average pooling of a `[B, C, H, W]` tensor over `k × k` windows with stride `k`.
    AvgPool {
        k: usize,
    },
    /// Broadcast to `shape` (ONNX `Expand`: the output's shape is the input's and `shape`
    /// broadcast together, so a 1 in `shape` keeps the input's dimension).
    Expand {
        shape: Vec<i64>,
    },
    /// Matrix product of two computed tensors (ONNX `MatMul`, numpy broadcasting over the
    /// leading axes): `[.., n, k] · [.., k, m] → [.., n, m]`. A product with a learned weight is
    /// a [`Op::Linear`].
    MatMul,
    /// Softmax along `axis` (negative counts from the last).
    Softmax {
        axis: i64,
    },
    /// Permute the axes: output axis `i` is input axis `perm[i]`.
    Transpose {
        perm: Vec<i64>,
    },
    /// ONNX `Reshape`: a 0 keeps the input's dimension at that position, one -1 is inferred
    /// (so `[0, 4, -1]` splits a `[B, n]` batch into 4 tokens whatever B is).
    Reshape {
        shape: Vec<i64>,
    },
    /// Layer normalisation over the last axis of size `features`, with a learned scale
    /// (`<node>.weight`, starts at 1) and shift (`<node>.bias`, starts at 0); ONNX
    /// `LayerNormalization` (opset 17).
    LayerNorm {
        features: usize,
        epsilon: f32,
    },
    /// Take the entries `indices` (constants; negative counts from the end) along `axis`: the
    /// output has `indices.len()` entries there (ONNX `Gather` with 1-D indices).
    Gather {
        axis: i64,
        indices: Vec<i64>,
    },
    /// Element-wise maximum of two tensors (broadcasting).
    Max,
}

#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NodeDef {
    pub name: String,
    pub op: Op,
    pub inputs: Vec<String>,
    pub output: String,
}

/// A model: graph inputs, nodes in topological order, graph outputs.
#[derive(Clone, Debug, PartialEq)]
pub struct ModelDef {
    pub name: String,
    pub inputs: Vec<(String, DType, Shape)>,
    pub nodes: Vec<NodeDef>,
    pub outputs: Vec<(String, DType, Shape)>,
}

fn onnx_dtype(d: DType) -> DataType {
    match d {
        DType::F32 => DataType::Float,
        DType::F64 => DataType::Double,
        DType::F16 => DataType::Float16,
        DType::I64 => DataType::Int64,
        DType::I32 => DataType::Int32,
        DType::I8 => DataType::Int8,
        DType::U8 => DataType::Uint8,
        DType::Bool => DataType::Bool,
    }
}

fn value_info<'a>(name: &'a str, dtype: DType, shape: &'a Shape) -> ValueInfo<'a> {
    let dim = shape
        .0
        .iter()
        .map(|d| TensorShapeDimension {
            value: match d {
                Dim::Fixed(n) => Dimension::Value(*n as i64),
                Dim::Symbol(s) => Dimension::Param(s.as_str()),
            },
            ..Default::default()
        })
        .collect();
    ValueInfo {
        name,
        r#type: Some(TypeProto {
            value: Some(TypeValue::Tensor(TensorTypeProto {
                elem_type: onnx_dtype(dtype),
                shape: Some(TensorShape { dim }),
            })),
            ..Default::default()
        }),
        ..Default::default()
    }
}

/// The initializer of a learned parameter `name` (its values from `weights`; `check` made
/// sure it is there with the right size).
fn learned<'a>(name: &'a str, dims: Vec<i64>, weights: &Weights) -> TensorProto<'a> {
    TensorProto::from_f32(name, dims, weights[name].clone())
}

/// Names a node needs, owned, so the borrowed ONNX AST can point at them.
struct NodeNames {
    weight: String,
    bias: String,
    axes: String,
    shape: String,
    indices: String,
    mm_out: String,
    mm_name: String,
    add_name: String,
}

impl ModelDef {
    /// Every weight the model owns, with its shape.
    pub fn parameters(&self) -> Vec<(String, Vec<usize>)> {
        let mut p = Vec::new();
        for n in &self.nodes {
            match n.op {
                Op::Linear { in_features, out_features } => {
                    p.push((format!("{}.weight", n.name), vec![in_features, out_features]));
                    p.push((format!("{}.bias", n.name), vec![out_features]));
                }
                Op::LayerNorm { features, .. } => {
                    p.push((format!("{}.weight", n.name), vec![features]));
                    p.push((format!("{}.bias", n.name), vec![features]));
                }
                _ => {}
            }
        }
        p
    }

    /// The number of weights (saturating: a hostile definition's count cannot overflow).
    pub fn parameter_count(&self) -> u64 {
        self.parameters()
            .iter()
            .map(|(_, s)| s.iter().fold(1u64, |acc, &d| acc.saturating_mul(d as u64)))
            .fold(0u64, u64::saturating_add)
    }

    /// Deterministic initial weights: uniform in ±1/√fan_in from a seeded generator; a layer
    /// norm starts as the identity normalisation (scale 1, shift 0).
    pub fn init_weights(&self, seed: u64) -> Weights {
        let mut rng = SplitMix::new(seed);
        let norms: Vec<&str> =
            self.nodes.iter().filter(|n| matches!(n.op, Op::LayerNorm { .. })).map(|n| n.name.as_str()).collect();
        self.parameters()
            .into_iter()
            .map(|(name, shape)| {
                if let Some((node, part)) = name.rsplit_once('.')
                    && norms.contains(&node)
                {
                    return (name.clone(), vec![if part == "weight" { 1.0 } else { 0.0 }; shape[0]]);
                }
                let bound = 1.0 / (shape[0] as f64).sqrt();
                let n: usize = shape.iter().product();
                let v = (0..n).map(|_| ((rng.unit() * 2.0 - 1.0) * bound) as f32).collect();
                (name, v)
            })
            .collect()
    }

    fn err(&self, message: String) -> NnError {
        NnError::Definition { model: self.name.clone(), message }
    }

    fn check(&self, weights: &Weights) -> Result<(), NnError> {
        let mut known: Vec<&str> = self.inputs.iter().map(|(n, _, _)| n.as_str()).collect();
        for n in &self.nodes {
            for i in &n.inputs {
                if !known.contains(&i.as_str()) {
                    return Err(self.err(format!("node `{}` reads `{i}`, which nothing before it produces", n.name)));
                }
            }
            let arity = match n.op {
                Op::Add | Op::Mul | Op::MatMul | Op::Max => Some(2),
                Op::Concat { .. } => None,
                _ => Some(1),
            };
            if let Some(a) = arity
                && n.inputs.len() != a
            {
                return Err(self.err(format!("node `{}` takes {a} input(s), got {}", n.name, n.inputs.len())));
            }
            known.push(&n.output);
        }
        for (o, _, _) in &self.outputs {
            if !known.contains(&o.as_str()) {
                return Err(self.err(format!("output `{o}` is produced by no node")));
            }
        }
        for (name, shape) in self.parameters() {
            let want: usize = shape.iter().product();
            match weights.get(&name) {
                None => return Err(self.err(format!("missing weight `{name}`"))),
                Some(w) if w.len() != want => {
                    return Err(
                        self.err(format!("weight `{name}` has {} values, shape {shape:?} needs {want}", w.len()))
                    );
                }
                Some(_) => {}
            }
        }
        Ok(())
    }

    /// Encode the model with these weights as ONNX protobuf bytes.
    pub fn to_onnx(&self, weights: &Weights) -> Result<Vec<u8>, NnError> {
        self.check(weights)?;
        let names: Vec<NodeNames> = self
            .nodes
            .iter()
            .map(|n| NodeNames {
                weight: format!("{}.weight", n.name),
                bias: format!("{}.bias", n.name),
                axes: format!("{}.axes", n.name),
                indices: format!("{}.indices", n.name),
                shape: format!("{}.shape", n.name),
                mm_out: format!("{}/matmul_out", n.name),
                mm_name: format!("{}/matmul", n.name),
                add_name: format!("{}/bias_add", n.name),
            })
            .collect();
        let mut nodes = Vec::new();
        let mut initializer = Vec::new();
        for (n, nm) in self.nodes.iter().zip(&names) {
            let inputs: Vec<&str> = n.inputs.iter().map(String::as_str).collect();
            let simple = |op: OpType<'static>, attribute: Vec<Attribute<'static>>| Node {
                name: n.name.as_str(),
                op_type: op,
                input: inputs.clone(),
                output: vec![n.output.as_str()],
                attribute,
                ..Default::default()
            };
            let int_attr =
                |name: &'static str, i: i64| Attribute { name, r#type: AttributeType::Int, i, ..Default::default() };
            match &n.op {
                Op::Linear { in_features, out_features } => {
                    initializer.push(learned(&nm.weight, vec![*in_features as i64, *out_features as i64], weights));
                    initializer.push(learned(&nm.bias, vec![*out_features as i64], weights));
                    nodes.push(Node {
                        name: nm.mm_name.as_str(),
                        op_type: OpType::MatMul,
                        input: vec![inputs[0], nm.weight.as_str()],
                        output: vec![nm.mm_out.as_str()],
                        ..Default::default()
                    });
                    nodes.push(Node {
                        name: nm.add_name.as_str(),
                        op_type: OpType::Add,
                        input: vec![nm.mm_out.as_str(), nm.bias.as_str()],
                        output: vec![n.output.as_str()],
                        ..Default::default()
                    });
                }
                Op::Relu => nodes.push(simple(OpType::Relu, vec![])),
                Op::Tanh => nodes.push(simple(OpType::Tanh, vec![])),
                Op::Sigmoid => nodes.push(simple(OpType::Sigmoid, vec![])),
                Op::Identity => nodes.push(simple(OpType::Identity, vec![])),
                Op::Add => nodes.push(simple(OpType::Add, vec![])),
                Op::Mul => nodes.push(simple(OpType::Mul, vec![])),
                Op::Flatten { axis } => nodes.push(simple(OpType::Flatten, vec![int_attr("axis", *axis)])),
                Op::Concat { axis } => nodes.push(simple(OpType::Concat, vec![int_attr("axis", *axis)])),
                Op::AvgPool { k } => {
                    let ints = |name: &'static str, v: i64| Attribute {
                        name,
                        r#type: AttributeType::Ints,
                        ints: vec![v, v],
                        ..Default::default()
                    };
                    nodes.push(simple(
                        OpType::AveragePool,
                        vec![ints("kernel_shape", *k as i64), ints("strides", *k as i64)],
                    ));
                }
                Op::Expand { shape } => {
                    initializer.push(TensorProto::from_i64(nm.shape.as_str(), vec![shape.len() as i64], shape.clone()));
                    let mut node = simple(OpType::Expand, vec![]);
                    node.input.push(nm.shape.as_str());
                    nodes.push(node);
                }
                Op::ReduceSum { axes, keepdims } => {
                    initializer.push(TensorProto::from_i64(nm.axes.as_str(), vec![axes.len() as i64], axes.clone()));
                    let mut node = simple(OpType::ReduceSum, vec![int_attr("keepdims", *keepdims as i64)]);
                    node.input.push(nm.axes.as_str());
                    nodes.push(node);
                }
                Op::MatMul => nodes.push(simple(OpType::MatMul, vec![])),
                Op::Max => nodes.push(simple(OpType::Max, vec![])),
                Op::Softmax { axis } => nodes.push(simple(OpType::Softmax, vec![int_attr("axis", *axis)])),
                Op::Transpose { perm } => nodes.push(simple(
                    OpType::Transpose,
                    vec![Attribute {
                        name: "perm",
                        r#type: AttributeType::Ints,
                        ints: perm.clone(),
                        ..Default::default()
                    }],
                )),
                Op::Reshape { shape } => {
                    initializer.push(TensorProto::from_i64(nm.shape.as_str(), vec![shape.len() as i64], shape.clone()));
                    let mut node = simple(OpType::Reshape, vec![]);
                    node.input.push(nm.shape.as_str());
                    nodes.push(node);
                }
                Op::Gather { axis, indices } => {
                    initializer.push(TensorProto::from_i64(
                        nm.indices.as_str(),
                        vec![indices.len() as i64],
                        indices.clone(),
                    ));
                    let mut node = simple(OpType::Gather, vec![int_attr("axis", *axis)]);
                    node.input.push(nm.indices.as_str());
                    nodes.push(node);
                }
                Op::LayerNorm { features, epsilon } => {
                    initializer.push(learned(&nm.weight, vec![*features as i64], weights));
                    initializer.push(learned(&nm.bias, vec![*features as i64], weights));
                    let mut node = simple(
                        OpType::LayerNormalization,
                        vec![
                            int_attr("axis", -1),
                            Attribute {
                                name: "epsilon",
                                r#type: AttributeType::Float,
                                f: *epsilon,
                                ..Default::default()
                            },
                        ],
                    );
                    node.input.extend([nm.weight.as_str(), nm.bias.as_str()]);
                    nodes.push(node);
                }
            }
        }
        let model = Model {
            ir_version: 8,
            producer_name: "drivingagent-nn",
            opset_import: vec![OperatorSetId { domain: "", version: OPSET }],
            graph: Some(Graph {
                name: self.name.as_str(),
                node: nodes,
                initializer,
                input: self.inputs.iter().map(|(n, d, s)| value_info(n, *d, s)).collect(),
                output: self.outputs.iter().map(|(n, d, s)| value_info(n, *d, s)).collect(),
                ..Default::default()
            }),
            ..Default::default()
        };
        Ok(onnx_rs::encode(&model))
    }

    /// Write the ONNX file (atomically: a reader never sees half a model).
    pub fn write_onnx(&self, weights: &Weights, path: &Path) -> Result<(), NnError> {
        let bytes = self.to_onnx(weights)?;
        let werr = |source| NnError::Write { path: path.display().to_string(), source };
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(werr)?;
        }
        let tmp = path.with_extension("onnx.tmp");
        std::fs::write(&tmp, &bytes).map_err(werr)?;
        std::fs::rename(&tmp, path).map_err(werr)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::inspect_bytes;

    fn mlp() -> ModelDef {
        ModelDef {
            name: "mlp".into(),
            inputs: vec![("x".into(), DType::F32, Shape(vec![Dim::Symbol("B".into()), Dim::Fixed(3)]))],
            nodes: vec![
                NodeDef {
                    name: "fc1".into(),
                    op: Op::Linear { in_features: 3, out_features: 4 },
                    inputs: vec!["x".into()],
                    output: "h".into(),
                },
                NodeDef { name: "act".into(), op: Op::Relu, inputs: vec!["h".into()], output: "y".into() },
            ],
            outputs: vec![("y".into(), DType::F32, Shape(vec![Dim::Symbol("B".into()), Dim::Fixed(4)]))],
        }
    }

    #[test]
    fn export_declares_what_the_definition_says() {
        let m = mlp();
        let w = m.init_weights(1);
        assert_eq!(m.parameter_count(), 16);
        let sig = inspect_bytes(&m.to_onnx(&w).unwrap()).unwrap();
        assert_eq!(sig.parameter_count, Some(16));
        assert_eq!(sig.inputs.len(), 1);
        assert_eq!(sig.inputs[0].name, "x");
        assert_eq!(sig.inputs[0].shape.to_string(), "(B, 3)");
        assert_eq!(sig.outputs[0].shape.to_string(), "(B, 4)");
        assert_eq!(m.init_weights(1), w, "weights are deterministic in the seed");
        assert_ne!(m.init_weights(2), w);
    }

    #[test]
    fn bad_definitions_are_refused_with_the_reason() {
        let mut m = mlp();
        m.nodes[1].inputs = vec!["nope".into()];
        let e = m.to_onnx(&m.init_weights(0)).unwrap_err();
        assert_eq!(e.to_string(), "model `mlp`: node `act` reads `nope`, which nothing before it produces");
        let m = mlp();
        let mut w = m.init_weights(0);
        w.get_mut("fc1.bias").unwrap().pop();
        let e = m.to_onnx(&w).unwrap_err();
        assert!(e.to_string().contains("weight `fc1.bias` has 3 values"), "{e}");
    }
}
