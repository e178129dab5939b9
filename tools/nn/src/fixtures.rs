//! Synthetic stacks written on the fly for benchmarks and tests: ReduceSum and Relu tools over
//! `[1, N]` f32 tensors (any N), wired by cache fields, with real profiles, blueprint and
//! latency table, so `drivingagent up` runs them like any stack.

use std::fmt::Write;
use std::path::{Path, PathBuf};

use crate::NnError;

use crate::{ModelDef, NodeDef, Op};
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
/// Worker settings applied to every tool of a synthetic stack.
#[derive(Clone, Debug)]
pub struct StackOpts {
    pub spin_us: u32,
    pub cpu_pin: Vec<usize>,
    pub heartbeat_ms: u32,
    /// The latency-table value of every tool.
    pub latency_ms: f64,
    pub pad_to_latency_table: bool,
}

impl Default for StackOpts {
    fn default() -> Self {
        StackOpts { spin_us: 50, cpu_pin: Vec::new(), heartbeat_ms: 200, latency_ms: 0.0, pad_to_latency_table: false }
    }
}

pub fn write_stack(dir: &Path, stack_name: &str, tools: &[ToolDef], opts: &StackOpts) -> Result<PathBuf, NnError> {
    let io = |source| NnError::Write { path: dir.display().to_string(), source };
    std::fs::create_dir_all(dir.join("models")).map_err(io)?;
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
    let _ =
        writeln!(bp, "  stream_fields: [{}],", stream.iter().map(|s| format!("{s:?}")).collect::<Vec<_>>().join(", ")); // writing to a String cannot fail
    bp += "  cache_fields: [\n";
    for (f, shape) in &fields {
        let _ = writeln!(bp, "    (name: {f:?}, dtype: f32, shape: {shape}),"); // writing to a String cannot fail
    }
    bp += "  ],\n  attachment_points: [(name: \"bench\", readable: [";
    bp += &fields.iter().map(|(f, _)| format!("{f:?}")).collect::<Vec<_>>().join(", ");
    bp += "])],\n  modules: [],\n)\n";
    std::fs::write(dir.join("blueprint.ron"), bp).map_err(io)?;

    let mut lat = String::from(
        "LatencyTable(\n  device: \"not measured\",\n  date: \"-\",\n  method: \"synthetic stack, values set by the caller\",\n  entries: [\n",
    );
    let mut st = format!(
        "Stack(\n  name: {stack_name:?},\n  blueprint: \"blueprint.ron\",\n  latency_table: \"latency.ron\",\n  tools: [\n"
    );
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
        std::fs::write(dir.join(format!("{}.ron", t.name)), profile).map_err(io)?;
        let _ = writeln!(lat, "    (tool: {:?}, latency_ms: {:?}),", t.name, opts.latency_ms); // writing to a String cannot fail
        let _ = writeln!(
            st,
            "    (profile: \"{}.ron\", worker: (spin_us: {}, cpu_pin: {:?}, heartbeat_ms: {}, pad_to_latency_table: {})),",
            t.name, opts.spin_us, opts.cpu_pin, opts.heartbeat_ms, opts.pad_to_latency_table
        ); // writing to a String cannot fail
    }
    lat += "  ],\n)\n";
    st += "  ],\n)\n";
    std::fs::write(dir.join("latency.ron"), lat).map_err(io)?;
    let path = dir.join("stack.ron");
    std::fs::write(&path, st).map_err(io)?;
    Ok(path)
}
