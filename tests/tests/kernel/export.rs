//! One model definition, two executions: the candle forward pass used for training and the
//! exported ONNX file run by ONNX Runtime must agree within 1e-4.

use candle_core::{Device, Tensor};
use drivingagent_nn::train::{Dataset, Target, TrainConfig, Trainable, train};
use drivingagent_nn::{ModelDef, NodeDef, Op, Weights};
use drivingagent_runtime::OrtModel;
use drivingagent_schemas::{DType, Dim, Shape};

fn b() -> Dim {
    Dim::Symbol("B".into())
}

fn node(name: &str, op: Op, inputs: &[&str], output: &str) -> NodeDef {
    NodeDef { name: name.into(), op, inputs: inputs.iter().map(|s| s.to_string()).collect(), output: output.into() }
}

/// Every op the toolchain knows, in one graph with two inputs and two outputs.
fn every_op() -> ModelDef {
    ModelDef {
        name: "every-op".into(),
        inputs: vec![
            ("grid".into(), DType::F32, Shape(vec![b(), Dim::Fixed(2), Dim::Fixed(4), Dim::Fixed(6)])),
            ("v".into(), DType::F32, Shape(vec![b(), Dim::Fixed(5)])),
        ],
        nodes: vec![
            node("pool", Op::AvgPool { k: 2 }, &["grid"], "pooled"),
            node("flat", Op::Flatten { axis: 1 }, &["pooled"], "g"),
            node("fc1", Op::Linear { in_features: 12, out_features: 8 }, &["g"], "h1"),
            node("act1", Op::Relu, &["h1"], "a1"),
            node("cat", Op::Concat { axis: 1 }, &["a1", "v"], "c"),
            node("fc2", Op::Linear { in_features: 13, out_features: 8 }, &["c"], "h2"),
            node("act2", Op::Tanh, &["h2"], "a2"),
            node("gate", Op::Sigmoid, &["h1"], "s"),
            node("mul", Op::Mul, &["a2", "s"], "m"),
            node("add", Op::Add, &["m", "a1"], "y"),
            node("id", Op::Identity, &["y"], "out"),
            node("sum", Op::ReduceSum { axes: vec![1], keepdims: false }, &["y"], "total"),
            node("sumk", Op::ReduceSum { axes: vec![1], keepdims: true }, &["y"], "tk"),
            node("wide", Op::Expand { shape: vec![1, 3] }, &["tk"], "spread"),
        ],
        outputs: vec![
            ("out".into(), DType::F32, Shape(vec![b(), Dim::Fixed(8)])),
            ("total".into(), DType::F32, Shape(vec![b()])),
            ("spread".into(), DType::F32, Shape(vec![b(), Dim::Fixed(3)])),
        ],
    }
}

fn inputs(batch: usize) -> (Vec<f32>, Vec<f32>) {
    let grid = (0..batch * 48).map(|i| ((i * 37 % 23) as f32 / 11.0) - 1.0).collect();
    let v = (0..batch * 5).map(|i| ((i * 13 % 7) as f32 / 3.5) - 1.0).collect();
    (grid, v)
}

/// A model's inputs for `batch` samples: (name, dims with the batch, values).
type Inputs = Vec<(String, Vec<usize>, Vec<f32>)>;

fn every_op_inputs(batch: usize) -> Inputs {
    let (grid, v) = inputs(batch);
    vec![("grid".into(), vec![batch, 2, 4, 6], grid), ("v".into(), vec![batch, 5], v)]
}

/// Deterministic values in [-1, 1) for every input of `def`, `batch` samples.
fn inputs_for(def: &ModelDef, batch: usize) -> Inputs {
    def.inputs
        .iter()
        .enumerate()
        .map(|(k, (name, _, shape))| {
            let per = shape.elements_with(1) as usize;
            let mut dims = vec![batch];
            dims.extend(shape.0[1..].iter().map(|d| match d {
                Dim::Fixed(n) => *n as usize,
                Dim::Symbol(_) => 1,
            }));
            let v = (0..batch * per).map(|i| ((i * 37 + k * 11) % 23) as f32 / 11.5 - 1.0).collect();
            (name.clone(), dims, v)
        })
        .collect()
}

/// Largest absolute difference between candle (weights `candle_w`) and ORT on the ONNX file
/// exported with `onnx_w`.
fn max_disagreement(def: &ModelDef, candle_w: &Weights, onnx_w: &Weights, x: &Inputs) -> f32 {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m.onnx");
    def.write_onnx(onnx_w, &path).unwrap();
    let mut ort = OrtModel::load(&path, 1).unwrap();
    let dims: Vec<Vec<u64>> = x.iter().map(|(_, d, _)| d.iter().map(|&n| n as u64).collect()).collect();
    let feed: Vec<(&str, &[u64], &[f32])> =
        x.iter().zip(&dims).map(|((n, _, v), d)| (n.as_str(), d.as_slice(), v.as_slice())).collect();
    let got = ort.run_f32(&feed).unwrap();
    let m = Trainable::new(def.clone(), candle_w).unwrap();
    let t: Vec<Tensor> =
        x.iter().map(|(_, d, v)| Tensor::from_vec(v.clone(), d.as_slice(), &Device::Cpu).unwrap()).collect();
    let want = m.forward(&t).unwrap();
    assert_eq!(got.len(), want.len());
    let mut worst = 0.0f32;
    for (o, t) in got.iter().zip(&want) {
        let c: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(o.2.len(), c.len(), "output `{}` sizes", o.0);
        for (a, b) in o.2.iter().zip(&c) {
            worst = worst.max((a - b).abs());
        }
    }
    worst
}

#[test]
fn candle_and_onnx_runtime_agree_on_every_op() {
    let def = every_op();
    let w = def.init_weights(3);
    let d = max_disagreement(&def, &w, &w, &every_op_inputs(4));
    assert!(d <= 1e-4, "max |candle − ORT| = {d}");
}

#[test]
fn a_trained_model_exports_what_it_learned() {
    let def = every_op();
    let mut m = Trainable::new(def.clone(), &def.init_weights(1)).unwrap();
    // Regress `out` onto a fixed function of the inputs.
    let n = 256;
    let (grid, v) = inputs(n);
    let targets: Vec<f32> = (0..n * 8).map(|i| ((i % 8) as f32 - 3.5) / 4.0).collect();
    let data = Dataset {
        inputs: vec![(vec![2, 4, 6], grid), (vec![5], v)],
        targets: vec![Target { output: 0, dims: vec![8], data: targets, weight: 1.0, ..Default::default() }],
        weights: vec![],
    };
    let report = train(&mut m, &data, &TrainConfig { steps: 150, progress: false, ..Default::default() }).unwrap();
    assert!(report.held_out_loss < report.initial_held_out_loss, "training reduced the held-out loss: {report:?}");
    let trained = m.weights().unwrap();
    let d = max_disagreement(&def, &trained, &trained, &every_op_inputs(3));
    assert!(d <= 1e-4, "max |candle − ORT| = {d}");
}

#[test]
fn candle_and_onnx_runtime_agree_on_the_attention_operators_and_they_train() {
    let def = drivingagent_nn::demo::attention();
    let w = def.init_weights(7);
    assert_eq!(w["norm.weight"], vec![1.0; 4], "a layer norm starts as the plain normalisation");
    let d = max_disagreement(&def, &w, &w, &inputs_for(&def, 5));
    assert!(d <= 1e-4, "max |candle − ORT| = {d}");
    // The attention weights are a distribution over the three tokens.
    let m = Trainable::new(def.clone(), &w).unwrap();
    let x: Vec<Tensor> = inputs_for(&def, 2)
        .into_iter()
        .map(|(_, d, v)| Tensor::from_vec(v, d.as_slice(), &Device::Cpu).unwrap())
        .collect();
    let att: Vec<f32> = m.forward(&x).unwrap()[1].flatten_all().unwrap().to_vec1().unwrap();
    for row in att.chunks(3) {
        assert!((row.iter().sum::<f32>() - 1.0).abs() < 1e-5 && row.iter().all(|&p| p > 0.0), "{row:?}");
    }
    // Gradients flow through every one of them: training moves the layer norm's scale and the
    // key projection (behind Transpose, MatMul and Softmax), lowers the held-out loss, and the
    // trained weights still export to what candle computes.
    let n = 256;
    let train_x = inputs_for(&def, n);
    let targets: Vec<f32> = (0..n * 8).map(|i| ((i * 7 % 8) as f32 - 3.5) / 4.0).collect();
    let data = Dataset {
        inputs: train_x.iter().map(|(_, d, v)| (d[1..].to_vec(), v.clone())).collect(),
        targets: vec![Target { output: 0, dims: vec![8], data: targets, weight: 1.0, ..Default::default() }],
        weights: vec![],
    };
    let mut m = Trainable::new(def.clone(), &w).unwrap();
    let report = train(&mut m, &data, &TrainConfig { steps: 120, progress: false, ..Default::default() }).unwrap();
    assert!(report.held_out_loss < report.initial_held_out_loss, "{report:?}");
    let trained = m.weights().unwrap();
    for p in ["norm.weight", "k.weight", "q.weight"] {
        assert_ne!(trained[p], w[p], "`{p}` was trained");
    }
    let d = max_disagreement(&def, &trained, &trained, &inputs_for(&def, 3));
    assert!(d <= 1e-4, "max |candle − ORT| after training = {d}");
}

#[test]
fn a_definition_and_an_export_that_disagree_are_caught() {
    let def = every_op();
    let w = def.init_weights(3);
    let mut other = w.clone();
    other.get_mut("fc2.bias").unwrap()[0] += 0.01;
    let d = max_disagreement(&def, &w, &other, &every_op_inputs(2));
    assert!(d > 1e-4, "the comparison must see a 0.01 change, saw {d}");
}

#[test]
fn training_is_deterministic_and_cached() {
    let def = every_op();
    let n = 64;
    let (grid, v) = inputs(n);
    let targets: Vec<f32> = (0..n * 8).map(|i| (i % 5) as f32 / 5.0).collect();
    let data = Dataset {
        inputs: vec![(vec![2, 4, 6], grid), (vec![5], v)],
        targets: vec![Target { output: 0, dims: vec![8], data: targets, weight: 1.0, ..Default::default() }],
        weights: vec![],
    };
    let cfg = TrainConfig { steps: 30, progress: false, ..Default::default() };
    let cache = tempfile::tempdir().unwrap();
    let (w1, r1, p1) = drivingagent_nn::train::train_cached(&def, &data, &cfg, cache.path()).unwrap();
    assert!(r1.is_some(), "first call trains");
    let (w2, r2, p2) = drivingagent_nn::train::train_cached(&def, &data, &cfg, cache.path()).unwrap();
    assert!(r2.is_none(), "second call loads the cache");
    assert_eq!(p1, p2);
    assert_eq!(w1, w2);
    // A fresh cache trains again and gets the same weights (deterministic seed).
    let cache2 = tempfile::tempdir().unwrap();
    let (w3, _, _) = drivingagent_nn::train::train_cached(&def, &data, &cfg, cache2.path()).unwrap();
    assert_eq!(w1, w3);
    // Other data: another key.
    let mut data2 = data.clone();
    data2.targets[0].data[0] += 1.0;
    let (_, r4, p4) = drivingagent_nn::train::train_cached(&def, &data2, &cfg, cache.path()).unwrap();
    assert!(r4.is_some() && p4 != p1);
}
