//! The clearance loss: zero when every agent is clear (or marked invalid), positive when a
//! planned waypoint sits on an agent, and training on it moves the path off the agent.

use candle_core::{Device, Tensor};
use drivingagent_nn::train::{Dataset, Loss, Target, TrainConfig, Trainable, train};
use drivingagent_nn::{ModelDef, NodeDef, Op};
use drivingagent_schemas::{DType, Dim, Shape};

const STEPS: usize = 2;
const LOSS: Loss = Loss::Clearance { steps: STEPS, ego_shift: 0.0, margin: 1.25 };

/// A path of 2 waypoints from a constant input: the bias is the path.
fn path_model() -> ModelDef {
    let b = Dim::Symbol("B".into());
    ModelDef {
        name: "path".into(),
        inputs: vec![("x".into(), DType::F32, Shape(vec![b.clone(), Dim::Fixed(1)]))],
        nodes: vec![NodeDef {
            name: "fc".into(),
            op: Op::Linear { in_features: 1, out_features: 2 * STEPS },
            inputs: vec!["x".into()],
            output: "path".into(),
        }],
        outputs: vec![("path".into(), DType::F32, Shape(vec![b, Dim::Fixed(2 * STEPS as u64)]))],
    }
}

/// One agent per step at (10, 0) with contact half-distances (3, 2); `valid` per step.
fn agent_records(valid: [f32; STEPS]) -> Vec<f32> {
    valid.iter().flat_map(|&v| [10.0, 0.0, 3.0, 2.0, v]).collect()
}

fn model_with_path(path: [f32; 2 * STEPS]) -> Trainable {
    let def = path_model();
    let mut w = def.init_weights(1);
    w.insert("fc.weight".into(), vec![0.0; 2 * STEPS]);
    w.insert("fc.bias".into(), path.to_vec());
    Trainable::new(def, &w).unwrap()
}

fn data(samples: usize, valid: [f32; STEPS]) -> Dataset {
    Dataset {
        inputs: vec![(vec![1], vec![1.0; samples])],
        targets: vec![Target {
            output: 0,
            dims: vec![STEPS * 5],
            data: (0..samples).flat_map(|_| agent_records(valid)).collect(),
            weight: 1.0,
            loss: LOSS,
        }],
        weights: vec![],
    }
}

fn cfg(steps: usize) -> TrainConfig {
    TrainConfig { steps, batch: 8, lr: 0.05, seed: 3, held_out: 0.25, progress: false }
}

#[test]
fn clear_or_invalid_agents_cost_nothing() {
    // Waypoints 6 m short of the agent: d = 2 > margin.
    let mut m = model_with_path([4.0, 0.0, 4.0, 0.0]);
    let r = train(&mut m, &data(16, [1.0, 1.0]), &cfg(1)).unwrap();
    assert_eq!(r.initial_held_out_loss, 0.0, "a clear path is penalised");
    // On the agent, but the records are invalid.
    let mut m = model_with_path([10.0, 0.0, 10.0, 0.0]);
    let r = train(&mut m, &data(16, [0.0, 0.0]), &cfg(1)).unwrap();
    assert_eq!(r.initial_held_out_loss, 0.0, "an invalid record is penalised");
}

#[test]
fn training_on_clearance_moves_the_path_off_the_agent() {
    // 1 m short of the agent along x: d = 1/3, loss (1.25 − 1/3)² per valid step.
    let mut m = model_with_path([9.0, 0.5, 9.0, 0.5]);
    let r = train(&mut m, &data(32, [1.0, 1.0]), &cfg(300)).unwrap();
    let want = 2.0 * (1.25f64 - (1.0f64 / 9.0 + 0.25f64 / 4.0).sqrt()).powi(2);
    assert!((r.initial_held_out_loss - want).abs() < 1e-3, "initial loss {} vs {want}", r.initial_held_out_loss);
    assert!(r.held_out_loss < 0.05 * r.initial_held_out_loss, "loss {} → {}", r.initial_held_out_loss, r.held_out_loss);
    let x = Tensor::ones((1, 1), candle_core::DType::F32, &Device::Cpu).unwrap();
    let path: Vec<f32> = m.forward(&[x]).unwrap()[0].flatten_all().unwrap().to_vec1().unwrap();
    for t in 0..STEPS {
        let d = ((path[2 * t] as f64 - 10.0) / 3.0).hypot(path[2 * t + 1] as f64 / 2.0);
        assert!(d > 1.0, "step {t} still touches the agent: {path:?}");
    }
}
