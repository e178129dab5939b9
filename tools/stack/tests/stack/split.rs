//! Splitting a stack's graph at its attachment points gives tools whose composition computes
//! exactly what the whole graph computes.

use candle_core::{Device, Tensor};
use drivingagent_nn::train::Trainable;
use drivingagent_stack::{StackDef, stack_a, stack_b};

fn t(v: Vec<f32>, dims: &[usize]) -> Tensor {
    Tensor::from_vec(v, dims, &Device::Cpu).unwrap()
}

fn check(def: &StackDef) {
    let w = def.graph.init_weights(5);
    let whole = Trainable::new(def.graph.clone(), &w).unwrap();
    let bev: Vec<f32> = (0..8 * 64 * 64).map(|i| ((i * 31 % 17) as f32) / 17.0).collect();
    let inputs = [t(bev.clone(), &[1, 8, 64, 64]), t(vec![0.0, 1.0, 0.0], &[1, 3]), t(vec![12.0], &[1, 1])];
    let want: Vec<f32> = whole.forward(&inputs).unwrap()[0].flatten_all().unwrap().to_vec1().unwrap();

    // Run the parts in order, feeding each the tensors it names.
    let mut values: std::collections::HashMap<String, Tensor> = std::collections::HashMap::new();
    values.insert("bev".into(), inputs[0].clone());
    values.insert("command".into(), inputs[1].clone());
    values.insert("speed".into(), inputs[2].clone());
    for part in &def.parts {
        let (m, pw) = def.tool_model(part, &w);
        assert!(!m.nodes.is_empty(), "{} has nodes", part.tool);
        let tool = Trainable::new(m.clone(), &pw).unwrap();
        let ins: Vec<Tensor> = m.inputs.iter().map(|(n, _, _)| values[n].clone()).collect();
        for ((name, _, _), out) in m.outputs.iter().zip(tool.forward(&ins).unwrap()) {
            values.insert(name.clone(), out);
        }
    }
    let got: Vec<f32> = values["trajectory"].flatten_all().unwrap().to_vec1().unwrap();
    assert_eq!(got, want, "{}: the split tools compute the whole graph", def.name);
    // Every weight belongs to exactly one tool.
    let owned: usize = def.parts.iter().map(|p| def.tool_model(p, &w).1.len()).sum();
    assert_eq!(owned, w.len());
}

#[test]
fn stack_a_splits_into_its_tools() {
    check(&stack_a());
}

#[test]
fn stack_b_splits_into_its_tools() {
    check(&stack_b());
}
