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
    /// Sums the input, then writes and reads [`WALK_BYTES`] of its own (the sum expanded to a
    /// wide row and summed again) and returns one number: the model's memory traffic is the
    /// same at every payload size, so the payload's share of a call's cost can be told apart
    /// from the cache eviction a large walk causes.
    ReduceSumWalk,
}

/// Bytes the [`Kind::ReduceSumWalk`] model writes and reads back on every call.
pub const WALK_BYTES: usize = 16 << 20;

impl Kind {
    pub fn name(self) -> &'static str {
        match self {
            Kind::ReduceSum => "reducesum",
            Kind::Relu => "relu",
            Kind::ReduceSumWalk => "reducesum-walk",
        }
    }

    pub fn model(self) -> ModelDef {
        let x = Shape(vec![Dim::Fixed(1), Dim::Symbol("N".into())]);
        let node = |name: &str, op, input: &str, output: &str| NodeDef {
            name: name.into(),
            op,
            inputs: vec![input.into()],
            output: output.into(),
        };
        let (nodes, out) = match self {
            Kind::ReduceSum => (
                vec![node("op", Op::ReduceSum { axes: vec![1], keepdims: false }, "x", "y")],
                Shape(vec![Dim::Fixed(1)]),
            ),
            Kind::Relu => (vec![node("op", Op::Relu, "x", "y")], x.clone()),
            Kind::ReduceSumWalk => (
                vec![
                    node("sum", Op::ReduceSum { axes: vec![1], keepdims: true }, "x", "s"),
                    node("wide", Op::Expand { shape: vec![1, (WALK_BYTES / 4) as i64] }, "s", "w"),
                    node("op", Op::ReduceSum { axes: vec![1], keepdims: false }, "w", "y"),
                ],
                Shape(vec![Dim::Fixed(1)]),
            ),
        };
        ModelDef {
            name: self.name().into(),
            inputs: vec![("x".into(), DType::F32, x)],
            nodes,
            outputs: vec![("y".into(), DType::F32, out)],
        }
    }

    fn out_shape(self) -> &'static str {
        match self {
            Kind::ReduceSum | Kind::ReduceSumWalk => "[1]",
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
    /// Every tool's `worker.max_sample_mib`. The fixture tools take a tensor of any length
    /// (`[1, "N"]`), so the default (80 MiB) lets through the largest payload the transport
    /// benchmark and the tests send (64 MiB); None: the stack file leaves it unset.
    pub max_sample_mib: Option<f64>,
}

impl Default for StackOpts {
    fn default() -> Self {
        StackOpts {
            spin_us: 50,
            cpu_pin: Vec::new(),
            heartbeat_ms: 200,
            latency_ms: 0.0,
            pad_to_latency_table: false,
            max_sample_mib: Some(80.0),
        }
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
            "    (profile: \"{}.ron\", worker: (spin_us: {}, cpu_pin: {:?}, heartbeat_ms: {}, pad_to_latency_table: {}{})),",
            t.name,
            opts.spin_us,
            opts.cpu_pin,
            opts.heartbeat_ms,
            opts.pad_to_latency_table,
            opts.max_sample_mib.map_or(String::new(), |m| format!(", max_sample_mib: Some({m:?})"))
        ); // writing to a String cannot fail
    }
    lat += "  ],\n)\n";
    st += "  ],\n)\n";
    std::fs::write(dir.join("latency.ron"), lat).map_err(io)?;
    let path = dir.join("stack.ron");
    std::fs::write(&path, st).map_err(io)?;
    Ok(path)
}

/// A small stack for scheduler tests, with every kind of tool the scheduler distinguishes:
///
/// - stream fields `x` [B, 8] and `speed` [B, 1];
/// - `enc` (inline): x → `feat`; `det` (inline, reusable 1000 ms): feat → `det`;
///   `plan` (inline): feat + optional det → `traj` [B, 12] (the preferred control output);
/// - `lite` (inline): x → `traj_lite` (the fallback planner, a second control family);
/// - `slow` (async external, reusable 1500 ms): x → `ext`.
///
/// Latency table (ms): enc 10, det 40, plan 10, lite 15, slow 300. Seeded weights, no training.
pub fn write_sched_stack(dir: &Path, stack_name: &str) -> Result<PathBuf, NnError> {
    use drivingagent_schemas::profile::*;
    use drivingagent_schemas::{
        AttachmentPoint, Blueprint, CacheField, LatencyEntry, LatencyTable, SchedulerSettings, Stack, StackTool,
        TensorSpec, ToolMode,
    };
    let io = |source| NnError::Write { path: dir.display().to_string(), source };
    std::fs::create_dir_all(dir.join("models")).map_err(io)?;
    let b = |n: u64| Shape(vec![Dim::Symbol("B".into()), Dim::Fixed(n)]);
    let node = |name: &str, op: Op, inputs: &[&str], output: &str| NodeDef {
        name: name.into(),
        op,
        inputs: inputs.iter().map(|s| s.to_string()).collect(),
        output: output.into(),
    };
    let lin = |i, o| Op::Linear { in_features: i, out_features: o };
    // (name, class, inputs (field, dims, optional), output (field, dims), nodes, validity ms, latency)
    type In = (&'static str, u64, bool);
    type Spec = (&'static str, ExecutionClass, Vec<In>, (&'static str, u64), Vec<NodeDef>, Option<f64>, f64);
    let tools: Vec<Spec> = vec![
        (
            "enc",
            ExecutionClass::Inline,
            vec![("x", 8, false)],
            ("feat", 8),
            vec![node("fc", lin(8, 8), &["x"], "h"), node("act", Op::Tanh, &["h"], "feat")],
            None,
            10.0,
        ),
        (
            "det",
            ExecutionClass::Inline,
            vec![("feat", 8, false)],
            ("det", 8),
            vec![node("fc", lin(8, 8), &["feat"], "h"), node("act", Op::Sigmoid, &["h"], "det")],
            Some(1000.0),
            40.0,
        ),
        (
            "plan",
            ExecutionClass::Inline,
            vec![("feat", 8, false), ("det", 8, true)],
            ("traj", 12),
            vec![node("cat", Op::Concat { axis: 1 }, &["feat", "det"], "q"), node("fc", lin(16, 12), &["q"], "traj")],
            None,
            10.0,
        ),
        (
            "lite",
            ExecutionClass::Inline,
            vec![("x", 8, false)],
            ("traj_lite", 12),
            vec![node("fc", lin(8, 12), &["x"], "traj_lite")],
            None,
            15.0,
        ),
        (
            "slow",
            ExecutionClass::Async,
            vec![("x", 8, false)],
            ("ext", 8),
            vec![node("fc", lin(8, 8), &["x"], "h"), node("act", Op::Relu, &["h"], "ext")],
            Some(1500.0),
            300.0,
        ),
    ];
    let mut cache_fields = vec![
        CacheField { name: "x".into(), dtype: DType::F32, shape: b(8), description: "stream".into() },
        CacheField { name: "speed".into(), dtype: DType::F32, shape: b(1), description: "stream".into() },
    ];
    let mut stack_tools = Vec::new();
    let mut entries = Vec::new();
    for (seed, (name, class, inputs, (out, out_n), nodes, validity, latency)) in tools.into_iter().enumerate() {
        let model = ModelDef {
            name: name.into(),
            inputs: inputs.iter().map(|(f, n, _)| (f.to_string(), DType::F32, b(*n))).collect(),
            nodes,
            outputs: vec![(out.to_string(), DType::F32, b(out_n))],
        };
        let file = dir.join("models").join(format!("{name}.onnx"));
        model.write_onnx(&model.init_weights(seed as u64 + 1), &file)?;
        let params = crate::inspect_file(&file)?.parameter_count.unwrap_or(0);
        cache_fields.push(CacheField {
            name: out.into(),
            dtype: DType::F32,
            shape: b(out_n),
            description: name.into(),
        });
        let profile = AgentToolProfile {
            name: name.into(),
            kind: if class == ExecutionClass::Async {
                ProfileKind::ExternalProfile
            } else {
                ProfileKind::ModuleProfile
            },
            status: ProfileStatus::Reference,
            host_architecture: "sched-test".into(),
            hook_point: "all".into(),
            capabilities: vec![],
            role: format!("test tool {name}"),
            purpose: "exercise the scheduler".into(),
            attachment_rationale: "-".into(),
            activation_narrative: None,
            activation_policy: ActivationPolicy {
                signal: "always".into(),
                default_mode: ToolMode::Refresh,
                default_threshold: 0.0,
            },
            planning_phases: vec![],
            inputs: ProfileInputs {
                required_cache_fields: inputs.iter().filter(|i| !i.2).map(|i| i.0.to_string()).collect(),
                optional_cache_fields: inputs.iter().filter(|i| i.2).map(|i| i.0.to_string()).collect(),
                ..Default::default()
            },
            outputs: ProfileOutputs { main_planner_outputs: vec![out.into()], ..Default::default() },
            runtime_contract: RuntimeContract {
                execution_class: class,
                affects_current_frame: class == ExecutionClass::Inline,
                latest_wins: true,
                output_key: out.into(),
                output_shape: b(out_n),
            },
            model_profile: ModelProfile { parameter_count: params, latency_ms: None, latency_note: None },
            scheduler_note: "-".into(),
            claim_alignment: None,
            training_evidence: None,
            acceptance_record: None,
            limitations: vec![],
            model: Some(ModelBinding {
                path: format!("models/{name}.onnx"),
                inputs: inputs
                    .iter()
                    .map(|(f, n, _)| TensorSpec {
                        name: f.to_string(),
                        field: f.to_string(),
                        dtype: DType::F32,
                        shape: b(*n),
                    })
                    .collect(),
                outputs: vec![TensorSpec { name: out.into(), field: out.into(), dtype: DType::F32, shape: b(out_n) }],
            }),
            validity: validity
                .map(|ms| vec![OutputValidity { field: out.into(), rule: Validity::MaxAgeMs(ms) }])
                .unwrap_or_default(),
        };
        std::fs::write(dir.join(format!("{name}.ron")), ron(&profile)).map_err(io)?;
        stack_tools.push(StackTool { profile: format!("{name}.ron"), worker: Default::default() });
        entries.push(LatencyEntry { tool: name.into(), latency_ms: latency, samples: None });
    }
    let names: Vec<String> = cache_fields.iter().map(|f| f.name.clone()).collect();
    let bp = Blueprint {
        name: "sched-test".into(),
        host_architecture: "sched-test".into(),
        stream_fields: vec!["x".into(), "speed".into()],
        cache_fields,
        meta_fields: vec![],
        attachment_points: vec![AttachmentPoint {
            name: "all".into(),
            readable: names.clone(),
            writable: names,
            description: String::new(),
        }],
        modules: vec![],
    };
    std::fs::write(dir.join("blueprint.ron"), ron(&bp)).map_err(io)?;
    let table = LatencyTable {
        device: "hand-set (test)".into(),
        date: "-".into(),
        method: "set by the fixture".into(),
        entries,
    };
    std::fs::write(dir.join("latency.ron"), ron(&table)).map_err(io)?;
    let stack = Stack {
        name: stack_name.into(),
        blueprint: "blueprint.ron".into(),
        latency_table: "latency.ron".into(),
        tools: stack_tools,
        scheduler: SchedulerSettings {
            control_outputs: vec!["traj".into(), "traj_lite".into()],
            fps_requirement: 10.0,
            ..Default::default()
        },
    };
    let path = dir.join("stack.ron");
    std::fs::write(&path, ron(&stack)).map_err(io)?;
    Ok(path)
}

/// RON of a contract value (contract types always serialise).
fn ron<T: serde::Serialize>(v: &T) -> String {
    drivingagent_schemas::to_ron(v).expect("contract types serialise")
}
