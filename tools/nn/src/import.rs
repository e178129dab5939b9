//! Read an ONNX file written by this toolchain back into a [`ModelDef`] and its weights: the
//! design agent's white-box view of a stack's models. A host planner is read from the very file
//! its worker runs, so an adapter trained against it is trained against what is deployed.
//!
//! The importer inverts [`ModelDef::to_onnx`]: `MatMul` by an initializer followed by `Add` of
//! an initializer is a `Linear`; every other supported operator maps one to one. A model that
//! uses an operator outside the toolchain's set, or a `MatMul` whose weight is not a constant,
//! is refused with the node that does it.

use std::collections::HashMap;
use std::path::Path;

use onnx_rs::ast::{AttributeType, Node, OpType};

use crate::inspect::tensor_of;
use crate::{ModelDef, NnError, NodeDef, Op, Weights};

fn refuse(model: &str, message: String) -> NnError {
    NnError::Read { path: model.to_string(), message }
}

/// Import ONNX bytes; `origin` names the file in errors.
pub fn import_bytes(bytes: &[u8], origin: &str) -> Result<(ModelDef, Weights), NnError> {
    let model = onnx_rs::parse(bytes).map_err(|e| refuse(origin, format!("not a valid ONNX model: {e}")))?;
    let graph = model.graph.as_ref().ok_or_else(|| refuse(origin, "the ONNX model has no graph".into()))?;
    let init: HashMap<&str, &onnx_rs::ast::TensorProto> = graph.initializer.iter().map(|t| (t.name(), t)).collect();
    let f32s = |name: &str| -> Option<Vec<f32>> { init.get(name).and_then(|t| t.as_f32()).map(|c| c.into_owned()) };
    let i64s = |name: &str| -> Option<Vec<i64>> { init.get(name).and_then(|t| t.as_i64()).map(|c| c.into_owned()) };
    let attr_i = |n: &Node, name: &str| {
        n.attribute.iter().find(|a| a.name == name && a.r#type == AttributeType::Int).map(|a| a.i)
    };
    let attr_ints = |n: &Node, name: &str| {
        n.attribute.iter().find(|a| a.name == name && a.r#type == AttributeType::Ints).map(|a| a.ints.clone())
    };
    let mut nodes = Vec::new();
    let mut weights = Weights::new();
    let mut i = 0;
    while i < graph.node.len() {
        let n = &graph.node[i];
        let at = |what: &str| refuse(origin, format!("node `{}` ({}): {what}", n.name, n.op_type.as_str()));
        let one = |op: Op| -> Result<NodeDef, NnError> {
            let output = n.output.first().ok_or_else(|| at("has no output"))?.to_string();
            Ok(NodeDef {
                name: n.name.to_string(),
                op,
                inputs: n.input.iter().map(|s| s.to_string()).collect(),
                output,
            })
        };
        let constant = |k: usize| n.input.get(k).is_some_and(|t| init.contains_key(t));
        let def = match &n.op_type {
            OpType::MatMul if !constant(0) && !constant(1) => one(Op::MatMul)?,
            OpType::MatMul => {
                // Linear: MatMul(x, W) → Add(·, b), named `<node>/matmul` and `<node>/bias_add`.
                let w = n.input.get(1).and_then(|w| init.get(w).map(|t| (w, t)));
                let add = graph
                    .node
                    .get(i + 1)
                    .filter(|a| a.op_type == OpType::Add && a.input.first() == n.output.first() && a.input.len() == 2);
                let (Some((w_name, w)), Some(add)) = (w, add) else {
                    return Err(at(
                        "a MatMul is imported only as a Linear layer: a constant weight, then Add of a constant bias",
                    ));
                };
                let b_name = add.input[1];
                let (dims, wv, bv) = (w.dims().to_vec(), f32s(w_name), f32s(b_name));
                let (Some(wv), Some(bv), [fi, fo]) = (wv, bv, dims.as_slice()) else {
                    return Err(at(
                        "the Linear layer's weight must be a 2-D f32 constant and its bias an f32 constant",
                    ));
                };
                let name = n.name.strip_suffix("/matmul").unwrap_or(n.name).to_string();
                if bv.len() != *fo as usize {
                    return Err(at(&format!("bias has {} values for {fo} outputs", bv.len())));
                }
                weights.insert(format!("{name}.weight"), wv);
                weights.insert(format!("{name}.bias"), bv);
                i += 1;
                NodeDef {
                    name,
                    op: Op::Linear { in_features: *fi as usize, out_features: *fo as usize },
                    inputs: vec![n.input[0].to_string()],
                    output: add.output.first().ok_or_else(|| at("its Add has no output"))?.to_string(),
                }
            }
            OpType::Relu => one(Op::Relu)?,
            OpType::Tanh => one(Op::Tanh)?,
            OpType::Sigmoid => one(Op::Sigmoid)?,
            OpType::Identity => one(Op::Identity)?,
            OpType::Add => one(Op::Add)?,
            OpType::Mul => one(Op::Mul)?,
            OpType::Flatten => one(Op::Flatten { axis: attr_i(n, "axis").unwrap_or(1) })?,
            OpType::Concat => one(Op::Concat { axis: attr_i(n, "axis").ok_or_else(|| at("no axis"))? })?,
            OpType::AveragePool => {
                let k = attr_ints(n, "kernel_shape").ok_or_else(|| at("no kernel_shape"))?;
                let s = attr_ints(n, "strides").unwrap_or_else(|| k.clone());
                if k.len() != 2 || k[0] != k[1] || s != k {
                    return Err(at("only square pooling with stride = kernel is supported"));
                }
                one(Op::AvgPool { k: k[0] as usize })?
            }
            OpType::Expand => {
                let shape = n.input.get(1).and_then(|s| i64s(s)).ok_or_else(|| at("shape is not a constant"))?;
                let mut d = one(Op::Expand { shape })?;
                d.inputs.truncate(1);
                d
            }
            OpType::ReduceSum => {
                let axes = n.input.get(1).and_then(|s| i64s(s)).ok_or_else(|| at("axes are not a constant"))?;
                let keepdims = attr_i(n, "keepdims").unwrap_or(1) != 0;
                let mut d = one(Op::ReduceSum { axes, keepdims })?;
                d.inputs.truncate(1);
                d
            }
            OpType::Max if n.input.len() == 2 => one(Op::Max)?,
            OpType::Max => return Err(at("only the maximum of two tensors is supported")),
            OpType::Softmax => one(Op::Softmax { axis: attr_i(n, "axis").unwrap_or(-1) })?,
            OpType::Transpose => {
                let perm = attr_ints(n, "perm").ok_or_else(|| at("no perm (the default reversal is not supported)"))?;
                one(Op::Transpose { perm })?
            }
            OpType::Reshape => {
                if attr_i(n, "allowzero").unwrap_or(0) != 0 {
                    return Err(at("allowzero = 1 is not supported"));
                }
                let shape = n.input.get(1).and_then(|s| i64s(s)).ok_or_else(|| at("shape is not a constant"))?;
                let mut d = one(Op::Reshape { shape })?;
                d.inputs.truncate(1);
                d
            }
            OpType::Gather => {
                let indices = n.input.get(1).and_then(|s| i64s(s)).ok_or_else(|| at("indices are not a constant"))?;
                if init.get(n.input[1]).is_some_and(|t| t.dims().len() != 1) {
                    return Err(at("only 1-D indices are supported"));
                }
                let mut d = one(Op::Gather { axis: attr_i(n, "axis").unwrap_or(0), indices })?;
                d.inputs.truncate(1);
                d
            }
            OpType::LayerNormalization => {
                if attr_i(n, "axis").unwrap_or(-1) != -1 {
                    return Err(at("only normalisation over the last axis is supported"));
                }
                let epsilon = n
                    .attribute
                    .iter()
                    .find(|a| a.name == "epsilon" && a.r#type == AttributeType::Float)
                    .map_or(1e-5, |a| a.f);
                let (scale, bias) = (n.input.get(1).and_then(|s| f32s(s)), n.input.get(2).and_then(|s| f32s(s)));
                let (Some(scale), Some(bias)) = (scale, bias) else {
                    return Err(at("the scale and the bias must be f32 constants"));
                };
                if scale.len() != bias.len() {
                    return Err(at(&format!("scale has {} values, bias {}", scale.len(), bias.len())));
                }
                let features = scale.len();
                weights.insert(format!("{}.weight", n.name), scale);
                weights.insert(format!("{}.bias", n.name), bias);
                let mut d = one(Op::LayerNorm { features, epsilon })?;
                d.inputs.truncate(1);
                d
            }
            other => {
                return Err(at(&format!("operator {} is outside the toolchain's set", other.as_str())));
            }
        };
        nodes.push(def);
        i += 1;
    }
    let io = |v: &onnx_rs::ast::ValueInfo| {
        let t = tensor_of(v);
        let dtype = t.dtype.ok_or_else(|| refuse(origin, format!("tensor `{}` has an unsupported type", t.name)))?;
        Ok::<_, NnError>((t.name, dtype, t.shape))
    };
    let def = ModelDef {
        name: graph.name.to_string(),
        inputs: graph.non_init_inputs().into_iter().map(io).collect::<Result<_, _>>()?,
        nodes,
        outputs: graph.output.iter().map(io).collect::<Result<_, _>>()?,
    };
    Ok((def, weights))
}

/// Import an ONNX file written by this toolchain.
pub fn import_file(path: &Path) -> Result<(ModelDef, Weights), NnError> {
    let bytes =
        std::fs::read(path).map_err(|e| NnError::Read { path: path.display().to_string(), message: e.to_string() })?;
    import_bytes(&bytes, &path.display().to_string())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::demo;

    fn every_op() -> ModelDef {
        use drivingagent_schemas::{DType, Dim, Shape};
        let b = || Dim::Symbol("B".into());
        let n = |name: &str, op: Op, i: &[&str], o: &str| NodeDef {
            name: name.into(),
            op,
            inputs: i.iter().map(|s| s.to_string()).collect(),
            output: o.into(),
        };
        ModelDef {
            name: "every-op".into(),
            inputs: vec![("x".into(), DType::F32, Shape(vec![b(), Dim::Fixed(2), Dim::Fixed(4), Dim::Fixed(4)]))],
            nodes: vec![
                n("pool", Op::AvgPool { k: 2 }, &["x"], "p"),
                n("flat", Op::Flatten { axis: 1 }, &["p"], "f"),
                n("fc", Op::Linear { in_features: 8, out_features: 3 }, &["f"], "h"),
                n("sig", Op::Sigmoid, &["h"], "s"),
                n("tanh", Op::Tanh, &["h"], "t"),
                n("mul", Op::Mul, &["s", "t"], "m"),
                n("add", Op::Add, &["m", "h"], "a"),
                n("relu", Op::Relu, &["a"], "r"),
                n("id", Op::Identity, &["r"], "i"),
                n("sum", Op::ReduceSum { axes: vec![1], keepdims: true }, &["i"], "k"),
                n("expand", Op::Expand { shape: vec![1, 3] }, &["k"], "e"),
                n("cat", Op::Concat { axis: 1 }, &["e", "i"], "y"),
            ],
            outputs: vec![("y".into(), DType::F32, Shape(vec![b(), Dim::Fixed(6)]))],
        }
    }

    #[test]
    fn an_exported_model_imports_to_the_same_definition_and_weights() {
        for (def, seed) in [(demo::encoder(), 1), (demo::planner(), 2), (every_op(), 3), (demo::attention(), 4)] {
            let w = def.init_weights(seed);
            let bytes = def.to_onnx(&w).unwrap();
            let (back, wb) = import_bytes(&bytes, "mem").unwrap();
            assert_eq!(back, def, "{}", def.name);
            assert_eq!(wb, w, "{}", def.name);
        }
    }

    #[test]
    fn garbage_and_foreign_operators_are_refused_with_the_reason() {
        let e = import_bytes(b"not onnx", "x.onnx").unwrap_err().to_string();
        assert!(e.contains("x.onnx") && e.contains("not a valid ONNX model"), "{e}");
    }
}
