//! Static shape inference: every tensor's dimensions for concrete input dimensions, computed
//! from the definition alone (no weight, no allocation). A generator's module is checked with it
//! before anything runs it, so a module that does not fit, or whose tensors would not fit in
//! memory, is a reason named by node instead of a failed allocation.

use std::collections::HashMap;

use crate::{ModelDef, NnError, Op};

/// An ONNX axis (negative counts from the last) as an index into `rank` axes.
pub(crate) fn resolve_axis(axis: i64, rank: usize) -> Result<usize, String> {
    let a = if axis < 0 { axis + rank as i64 } else { axis };
    if (0..rank as i64).contains(&a) {
        Ok(a as usize)
    } else {
        Err(format!("axis {axis} is outside a rank-{rank} tensor"))
    }
}

/// `perm` (ONNX axes, negative from the last) as axis indices of a rank-`rank` tensor, when it
/// names each of its axes once.
pub(crate) fn permutation(perm: &[i64], rank: usize) -> Result<Vec<usize>, String> {
    let p = perm.iter().map(|&a| resolve_axis(a, rank)).collect::<Result<Vec<_>, _>>()?;
    let mut seen = p.clone();
    seen.sort_unstable();
    seen.dedup();
    if p.len() != rank || seen.len() != p.len() {
        return Err(format!("{perm:?} is not a permutation of the {rank} axes"));
    }
    Ok(p)
}

/// Gather's `indices` (negative from the end) as positions on axis `axis` of size `size`.
pub(crate) fn gather_positions(indices: &[i64], axis: usize, size: usize) -> Result<Vec<usize>, String> {
    let size = size as i64;
    indices
        .iter()
        .map(|&i| {
            let j = if i < 0 { i + size } else { i };
            if (0..size).contains(&j) {
                Ok(j as usize)
            } else {
                Err(format!("index {i} is outside axis {axis} of size {size}"))
            }
        })
        .collect()
}

/// The number of values of a tensor of `dims`, `None` past `usize`.
pub fn elements(dims: &[usize]) -> Option<usize> {
    dims.iter().try_fold(1usize, |acc, &d| acc.checked_mul(d))
}

/// The output shape of ONNX `Reshape` (`allowzero` = 0): a 0 copies the input's dimension at
/// that position, one -1 takes what is left.
pub(crate) fn reshape_dims(dims: &[usize], shape: &[i64]) -> Result<Vec<usize>, String> {
    let total = elements(dims).ok_or_else(|| format!("{dims:?} has more values than can be counted"))?;
    let mut out = Vec::with_capacity(shape.len());
    let mut infer = None;
    for (i, &d) in shape.iter().enumerate() {
        match d {
            0 => out.push(*dims.get(i).ok_or_else(|| format!("a 0 at position {i} copies no dimension of {dims:?}"))?),
            -1 if infer.is_none() => {
                infer = Some(i);
                out.push(1);
            }
            -1 => return Err(format!("more than one -1 in {shape:?}")),
            d if d > 0 => out.push(usize::try_from(d).map_err(|_| format!("dimension {d} in {shape:?}"))?),
            d => return Err(format!("dimension {d} in {shape:?}")),
        }
    }
    let known = elements(&out).ok_or_else(|| format!("cannot reshape {dims:?} to {shape:?}"))?;
    if let Some(i) = infer {
        if known == 0 || total % known != 0 {
            return Err(format!("cannot reshape {dims:?} to {shape:?}"));
        }
        out[i] = total / known;
    }
    if elements(&out) != Some(total) {
        return Err(format!("cannot reshape {dims:?} ({total} values) to {shape:?}"));
    }
    Ok(out)
}

/// The output shape of ONNX `Expand`: `dims` and `shape` broadcast together, right-aligned.
pub(crate) fn expand_dims(dims: &[usize], shape: &[i64]) -> Result<Vec<usize>, String> {
    let shape: Vec<usize> = shape.iter().map(|&d| d.max(0) as usize).collect();
    broadcast(dims, &shape).map_err(|(i, a, b)| format!("cannot expand dimension {i} of size {a} to {b}"))
}

/// Numpy broadcasting of two shapes, right-aligned; a mismatch is (axis, a, b).
fn broadcast(a: &[usize], b: &[usize]) -> Result<Vec<usize>, (usize, usize, usize)> {
    let rank = a.len().max(b.len());
    let at = |v: &[usize], i: usize| if i + v.len() >= rank { v[i + v.len() - rank] } else { 1 };
    (0..rank)
        .map(|i| match (at(a, i), at(b, i)) {
            (x, y) if x == y || y == 1 => Ok(x),
            (1, y) => Ok(y),
            (x, y) => Err((i, x, y)),
        })
        .collect()
}

impl ModelDef {
    /// The dimensions of every tensor (graph inputs first, then each node's output, in order)
    /// for inputs of `input_dims`; an error names the node that does not fit and why.
    pub fn infer_shapes(&self, input_dims: &[Vec<usize>]) -> Result<Vec<(String, Vec<usize>)>, NnError> {
        let err = |node: &str, m: String| NnError::Definition {
            model: self.name.clone(),
            message: format!("node `{node}`: {m}"),
        };
        if input_dims.len() != self.inputs.len() {
            return Err(NnError::Definition {
                model: self.name.clone(),
                message: format!("{} input shape(s) for {} input(s)", input_dims.len(), self.inputs.len()),
            });
        }
        let mut known: HashMap<&str, Vec<usize>> = HashMap::new();
        let mut order = Vec::new();
        for ((name, _, _), d) in self.inputs.iter().zip(input_dims) {
            known.insert(name.as_str(), d.clone());
            order.push((name.clone(), d.clone()));
        }
        for n in &self.nodes {
            let e = |m: String| err(&n.name, m);
            let arg = |i: usize| -> Result<&Vec<usize>, NnError> {
                let name = n.inputs.get(i).ok_or_else(|| e(format!("has no input {i}")))?;
                known.get(name.as_str()).ok_or_else(|| e(format!("reads `{name}`, which nothing before it produces")))
            };
            let last = |x: &[usize], want: usize, what: &str| -> Result<(), NnError> {
                match x.last() {
                    Some(&l) if l == want => Ok(()),
                    l => Err(e(format!("{what} {want} features, the input's last axis has {l:?} ({x:?})"))),
                }
            };
            let out = match &n.op {
                Op::Linear { in_features, out_features } => {
                    let x = arg(0)?;
                    last(x, *in_features, "a Linear layer takes")?;
                    let mut o = x.clone();
                    *o.last_mut().expect("checked above") = *out_features;
                    o
                }
                Op::LayerNorm { features, .. } => {
                    let x = arg(0)?;
                    last(x, *features, "a layer norm over")?;
                    x.clone()
                }
                Op::Relu | Op::Tanh | Op::Sigmoid | Op::Identity => arg(0)?.clone(),
                Op::Softmax { axis } => {
                    let x = arg(0)?;
                    let a = resolve_axis(*axis, x.len()).map_err(&e)?;
                    if x[a] == 0 {
                        return Err(e(format!("a softmax over an empty axis ({x:?})")));
                    }
                    x.clone()
                }
                Op::Add | Op::Mul | Op::Max => broadcast(arg(0)?, arg(1)?)
                    .map_err(|(i, a, b)| e(format!("cannot broadcast dimension {i}: {a} against {b}")))?,
                Op::MatMul => {
                    let (a, b) = (arg(0)?, arg(1)?);
                    if a.len() < 2 || b.len() < 2 {
                        return Err(e(format!("MatMul of {a:?} and {b:?}: both need at least 2 axes")));
                    }
                    let (n_, k) = (a[a.len() - 2], a[a.len() - 1]);
                    let (k2, m) = (b[b.len() - 2], b[b.len() - 1]);
                    if k != k2 {
                        return Err(e(format!("MatMul of {a:?} and {b:?}: inner dimensions {k} and {k2} differ")));
                    }
                    let mut o = broadcast(&a[..a.len() - 2], &b[..b.len() - 2])
                        .map_err(|(i, x, y)| e(format!("MatMul batch dimension {i}: {x} against {y}")))?;
                    o.extend([n_, m]);
                    o
                }
                Op::Flatten { axis } => {
                    let x = arg(0)?;
                    let k = (*axis).clamp(0, x.len() as i64) as usize;
                    let outer = elements(&x[..k]).ok_or_else(|| e("too many values".into()))?;
                    let inner = elements(&x[k..]).ok_or_else(|| e("too many values".into()))?;
                    vec![outer, inner]
                }
                Op::Concat { axis } => {
                    let first = arg(0)?;
                    let a = resolve_axis(*axis, first.len()).map_err(&e)?;
                    let mut o = first.clone();
                    for i in 1..n.inputs.len() {
                        let x = arg(i)?;
                        if x.len() != first.len() || (0..x.len()).any(|j| j != a && x[j] != first[j]) {
                            return Err(e(format!("cannot concatenate {x:?} to {first:?} along axis {a}")));
                        }
                        o[a] = o[a].checked_add(x[a]).ok_or_else(|| e("too many values".into()))?;
                    }
                    o
                }
                Op::ReduceSum { axes, keepdims } => {
                    let x = arg(0)?;
                    let axes =
                        axes.iter().map(|&a| resolve_axis(a, x.len())).collect::<Result<Vec<_>, _>>().map_err(&e)?;
                    if (1..axes.len()).any(|i| axes[..i].contains(&axes[i])) {
                        return Err(e(format!("axes {axes:?} name an axis twice")));
                    }
                    let mut o = Vec::new();
                    for (i, &d) in x.iter().enumerate() {
                        if !axes.contains(&i) {
                            o.push(d);
                        } else if *keepdims {
                            o.push(1);
                        }
                    }
                    o
                }
                Op::AvgPool { k } => {
                    let x = arg(0)?;
                    if x.len() != 4 || *k == 0 || x[2] < *k || x[3] < *k {
                        return Err(e(format!("{k} × {k} pooling of {x:?} (needs [B, C, H, W] with H, W ≥ {k})")));
                    }
                    vec![x[0], x[1], x[2] / k, x[3] / k]
                }
                Op::Expand { shape } => expand_dims(arg(0)?, shape).map_err(&e)?,
                Op::Reshape { shape } => reshape_dims(arg(0)?, shape).map_err(&e)?,
                Op::Transpose { perm } => {
                    let x = arg(0)?;
                    let p = permutation(perm, x.len()).map_err(|m| e(format!("{m} of {x:?}")))?;
                    p.iter().map(|&i| x[i]).collect()
                }
                Op::Gather { axis, indices } => {
                    let x = arg(0)?;
                    let a = resolve_axis(*axis, x.len()).map_err(&e)?;
                    gather_positions(indices, a, x[a]).map_err(&e)?;
                    let mut o = x.clone();
                    o[a] = indices.len();
                    o
                }
            };
            if elements(&out).is_none() {
                return Err(e(format!("its output {out:?} has more values than can be counted")));
            }
            known.insert(n.output.as_str(), out.clone());
            order.push((n.output.clone(), out));
        }
        for (o, _, _) in &self.outputs {
            if !known.contains_key(o.as_str()) {
                return Err(NnError::Definition {
                    model: self.name.clone(),
                    message: format!("output `{o}` is produced by no node"),
                });
            }
        }
        Ok(order)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::demo;

    #[test]
    fn reshape_copies_zeros_infers_one_and_names_a_mismatch() {
        assert_eq!(reshape_dims(&[3, 8], &[0, 4, -1]), Ok(vec![3, 4, 2]));
        assert_eq!(reshape_dims(&[3, 4, 2], &[0, -1]), Ok(vec![3, 8]));
        assert_eq!(reshape_dims(&[3, 8], &[0, 5, -1]), Err("cannot reshape [3, 8] to [0, 5, -1]".to_string()));
        assert!(reshape_dims(&[3, 8], &[-1, -1]).unwrap_err().contains("more than one -1"));
        assert!(reshape_dims(&[3, 8], &[0, 0, 0]).unwrap_err().contains("copies no dimension"));
        assert!(reshape_dims(&[3, 8], &[i64::MAX, i64::MAX]).is_err(), "an overflowing shape is an error");
        assert_eq!(resolve_axis(-1, 3), Ok(2));
        assert!(resolve_axis(3, 3).is_err());
    }

    #[test]
    fn expand_broadcasts_right_aligned_and_names_a_mismatch() {
        assert_eq!(expand_dims(&[2, 1], &[1, 3]), Ok(vec![2, 3]));
        assert_eq!(expand_dims(&[1, 1], &[4, 1, 5]), Ok(vec![4, 1, 5]));
        assert_eq!(expand_dims(&[3], &[2, 1]), Ok(vec![2, 3]));
        assert_eq!(expand_dims(&[2, 3], &[1, 4]), Err("cannot expand dimension 1 of size 3 to 4".to_string()));
    }

    #[test]
    fn shapes_follow_the_attention_demo_and_a_misfit_is_named_by_node() {
        let m = demo::attention();
        let s = m.infer_shapes(&[vec![5, 8], vec![5, 12]]).unwrap();
        let of = |n: &str| s.iter().find(|x| x.0 == n).unwrap().1.clone();
        assert_eq!(of("logits"), vec![5, 2, 3]);
        assert_eq!(of("keys_t"), vec![5, 4, 3]);
        assert_eq!(of("picked"), vec![5, 3, 4]);
        assert_eq!(of("y"), vec![5, 8]);
        let e = m.infer_shapes(&[vec![5, 9], vec![5, 12]]).unwrap_err().to_string();
        assert!(e.contains("node `q`") && e.contains("takes 8 features"), "{e}");
        let mut bad = m.clone();
        bad.nodes[5].op = Op::Transpose { perm: vec![0, 1, 1] };
        let e = bad.infer_shapes(&[vec![5, 8], vec![5, 12]]).unwrap_err().to_string();
        assert!(e.contains("node `kt`") && e.contains("not a permutation"), "{e}");
        let mut huge = m.clone();
        huge.nodes[1].op = Op::Expand { shape: vec![1 << 40, 1 << 40, 1, 1] };
        let e = huge.infer_shapes(&[vec![5, 8], vec![5, 12]]).unwrap_err().to_string();
        assert!(e.contains("more values than can be counted"), "{e}");
        let one = |op: Op, dims: Vec<usize>| {
            ModelDef {
                name: "one".into(),
                inputs: vec![("x".into(), drivingagent_schemas::DType::F32, drivingagent_schemas::Shape(vec![]))],
                nodes: vec![crate::NodeDef { name: "n".into(), op, inputs: vec!["x".into()], output: "y".into() }],
                outputs: vec![],
            }
            .infer_shapes(&[dims])
        };
        let e = one(Op::ReduceSum { axes: vec![1, -1], keepdims: false }, vec![2, 3]).unwrap_err().to_string();
        assert!(e.contains("name an axis twice"), "{e}");
        let e = one(Op::Softmax { axis: 1 }, vec![2, 0]).unwrap_err().to_string();
        assert!(e.contains("empty axis"), "{e}");
    }
}
