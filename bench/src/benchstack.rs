//! Stacks written on the fly for benchmarks: ReduceSum and Relu tools over `[1, N]` f32
//! tensors, wired by cache fields, with real profiles, blueprint and latency table.

use std::fmt::Write;
use std::path::{Path, PathBuf};

use drivingagent_nn::{ModelDef, NodeDef, Op};
use drivingagent_schemas::{DType, Dim, Shape};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    /// Reads the whole input, returns one number.
    ReduceSum,
    /// Output as large as the input.
    Relu,
}

impl Kind {
    pub fn name(self) -> &'static str {
        match self {
            Kind::ReduceSum => "reducesum",
            Kind::Relu => "relu",
        }
    }

    pub fn model(self) -> ModelDef {
        let x = Shape(vec![Dim::Fixed(1), Dim::Symbol("N".into())]);
        let (op, out) = match self {
            Kind::ReduceSum => (Op::ReduceSum { axes: vec![1], keepdims: false }, Shape(vec![Dim::Fixed(1)])),
            Kind::Relu => (Op::Relu, x.clone()),
        };
        ModelDef {
            name: self.name().into(),
            inputs: vec![("x".into(), DType::F32, x)],
            nodes: vec![NodeDef { name: "op".into(), op, inputs: vec!["x".into()], output: "y".into() }],
            outputs: vec![("y".into(), DType::F32, out)],
        }
    }

    fn out_shape(self) -> &'static str {
        match self {
            Kind::ReduceSum => "[1]",
            Kind::Relu => "[1, \"N\"]",
        }
    }
}

pub struct ToolDef {
    pub name: String,
    pub kind: Kind,
    pub input_field: String,
    pub output_field: String,
}

/// Write a stack with these tools into `dir`; returns the stack file's path.
pub fn write_stack(dir: &Path, stack_name: &str, tools: &[ToolDef], spin_us: u32, cpu_pin: &[usize]) -> anyhow::Result<PathBuf> {
    std::fs::create_dir_all(dir.join("models"))?;
    let mut fields: Vec<(String, &str)> = Vec::new();
    let outputs: Vec<&str> = tools.iter().map(|t| t.output_field.as_str()).collect();
    let mut stream = Vec::new();
    for t in tools {
        if !fields.iter().any(|(f, _)| *f == t.input_field) {
            fields.push((t.input_field.clone(), "[1, \"N\"]"));
        }
        if !outputs.contains(&t.input_field.as_str()) && !stream.contains(&t.input_field) {
            stream.push(t.input_field.clone());
        }
        if !fields.iter().any(|(f, _)| *f == t.output_field) {
            fields.push((t.output_field.clone(), t.kind.out_shape()));
        }
    }
    let mut bp = String::from("Blueprint(\n  name: \"bench\",\n  host_architecture: \"bench\",\n");
    writeln!(bp, "  stream_fields: [{}],", stream.iter().map(|s| format!("{s:?}")).collect::<Vec<_>>().join(", "))?;
    bp += "  cache_fields: [\n";
    for (f, shape) in &fields {
        writeln!(bp, "    (name: {f:?}, dtype: f32, shape: {shape}),")?;
    }
    bp += "  ],\n  attachment_points: [(name: \"bench\", readable: [";
    bp += &fields.iter().map(|(f, _)| format!("{f:?}")).collect::<Vec<_>>().join(", ");
    bp += "])],\n  modules: [],\n)\n";
    std::fs::write(dir.join("blueprint.ron"), bp)?;

    let mut lat = String::from("LatencyTable(\n  device: \"not measured\",\n  date: \"-\",\n  method: \"benchmark stack: no padding, values unused\",\n  entries: [\n");
    let mut st = format!("Stack(\n  name: {stack_name:?},\n  blueprint: \"blueprint.ron\",\n  latency_table: \"latency.ron\",\n  tools: [\n");
    for t in tools {
        let model = t.kind.model();
        let path = dir.join("models").join(format!("{}.onnx", t.name));
        model.write_onnx(&model.init_weights(0), &path)?;
        let profile = format!(
            r#"AgentToolProfile(
  name: {name:?}, type: module_profile, status: reference, host_architecture: "bench", hook_point: "bench",
  role: "benchmark tool", purpose: "measure the transport", attachment_rationale: "-",
  activation_policy: (signal: "always", default_mode: Refresh, default_threshold: 0.0),
  inputs: (required_cache_fields: [{inp:?}]),
  outputs: (main_planner_outputs: [{out:?}]),
  runtime_contract: (execution_class: inline, affects_current_frame: true, latest_wins: true, output_key: {out:?}, output_shape: {oshape}),
  model_profile: (parameter_count: 0),
  scheduler_note: "-",
  model: (
    path: "models/{name}.onnx",
    inputs: [(name: "x", field: {inp:?}, dtype: f32, shape: [1, "N"])],
    outputs: [(name: "y", field: {out:?}, dtype: f32, shape: {oshape})],
  ),
)
"#,
            name = t.name,
            inp = t.input_field,
            out = t.output_field,
            oshape = t.kind.out_shape(),
        );
        std::fs::write(dir.join(format!("{}.ron", t.name)), profile)?;
        writeln!(lat, "    (tool: {:?}, latency_ms: 0.0),", t.name)?;
        writeln!(st, "    (profile: \"{}.ron\", worker: (spin_us: {spin_us}, cpu_pin: {cpu_pin:?})),", t.name)?;
    }
    lat += "  ],\n)\n";
    st += "  ],\n)\n";
    std::fs::write(dir.join("latency.ron"), lat)?;
    let path = dir.join("stack.ron");
    std::fs::write(&path, st)?;
    Ok(path)
}
