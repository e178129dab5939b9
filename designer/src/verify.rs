//! Step 5, verification: deterministic checks of a module against its spec and of the spec
//! against the design space. Every violation is a structured repair signal (what, where,
//! expected, found) the generator receives in its next round.

use drivingagent_schemas::{DesignSpec, Diagnostics, ExecutionClass, load::Contract};
use serde::{Deserialize, Serialize};

use crate::eval::Model;
use crate::generate::Candidate;
use crate::recipe;
use crate::space::DesignSpace;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RepairSignal {
    pub candidate: String,
    /// A short kind: `spec`, `missing_field`, `shape`, `attachment`, `host`, `recipe`,
    /// `module`, `budget`, `runtime`, `diverged`, `no_improvement`, `regression`.
    pub what: String,
    /// Where: a spec field path or a module node.
    pub at: String,
    pub expected: String,
    pub found: String,
}

impl std::fmt::Display for RepairSignal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} ({}) at `{}`: expected {}, found {}",
            self.candidate, self.what, self.at, self.expected, self.found
        )
    }
}

/// Estimated latency of a module on one CPU thread: 2 FLOP per weight at 1 GFLOP/s, plus
/// 5 µs per node (the verifier's screen; the gate measures through ONNX Runtime).
pub fn estimated_ms(c: &Candidate) -> f64 {
    c.module.parameter_count() as f64 * 2.0 / 1e9 * 1e3 + c.module.nodes.len() as f64 * 0.005
}

/// The most values any one tensor of a module may hold for 2 samples (16 MiB of f32).
pub const MAX_TENSOR_VALUES: usize = 1 << 22;

pub fn verify(space: &DesignSpace, c: &Candidate) -> Vec<RepairSignal> {
    let spec = &c.spec;
    let out = std::cell::RefCell::new(Vec::new());
    let sig = |what: &str, at: &str, expected: String, found: String| {
        out.borrow_mut().push(RepairSignal {
            candidate: spec.name.clone(),
            what: what.into(),
            at: at.into(),
            expected,
            found,
        })
    };
    // The spec's own checks (the same ones `drivingagent validate` runs on a spec file).
    let mut found = Diagnostics::default();
    let map = drivingagent_schemas::source::SourceMap::scan("");
    let path = std::path::PathBuf::from(format!("{}.ron", spec.name));
    <DesignSpec as Contract>::check(
        spec,
        &mut drivingagent_schemas::diag::Checker { file: &path, map: &map, found: &mut found },
    );
    for d in found.iter() {
        sig("spec", &d.field, "a well-formed spec".into(), d.message.clone());
    }
    let Some(point) = space.attachment(&spec.attachment_point) else {
        let names: Vec<&str> = space.attachment_points.iter().map(|a| a.name.as_str()).collect();
        sig("attachment", "attachment_point", format!("one of {names:?}"), spec.attachment_point.clone());
        return out.into_inner();
    };
    for (i, f) in spec.required_inputs.iter().chain(&spec.optional_inputs).enumerate() {
        let at = format!("inputs[{i}] `{}`", f.field);
        match space.field(&f.field) {
            None => sig("missing_field", &at, "a cache field of the stack".into(), "no such field".into()),
            Some(v) => {
                if v.dtype != f.dtype || v.shape != f.shape {
                    sig("shape", &at, format!("{:?} {}", v.dtype, v.shape), format!("{:?} {}", f.dtype, f.shape));
                }
                let readable = point.readable.contains(&f.field) || v.producer.is_some();
                if !readable {
                    sig("attachment", &at, format!("readable at `{}`", point.name), "not readable there".into());
                }
            }
        }
    }
    if !point.writable.contains(&spec.rewrites) {
        sig(
            "attachment",
            "rewrites",
            format!("a field writable at `{}`: {:?}", point.name, point.writable),
            spec.rewrites.clone(),
        );
    }
    match space.tool(&spec.host_tool) {
        None => sig("host", "host_tool", "a tool of the stack".into(), spec.host_tool.clone()),
        Some(h) => {
            if h.hook_point != spec.attachment_point {
                sig(
                    "host",
                    "host_tool",
                    format!("a tool at `{}`", spec.attachment_point),
                    format!("`{}` at `{}`", h.name, h.hook_point),
                );
            }
            if !h.inputs.iter().any(|i| i.1 == spec.rewrites) {
                sig("host", "rewrites", format!("a field `{}` reads", h.name), spec.rewrites.clone());
            }
        }
    }
    if space.field(&spec.output.field).is_some() {
        sig("spec", "output.field", "a new field".into(), format!("`{}` exists already", spec.output.field));
    }
    if let Some(r) = space.field(&spec.rewrites)
        && (r.shape != spec.output.shape || r.dtype != spec.output.dtype)
    {
        sig(
            "shape",
            "output",
            format!("{:?} {} (what the host consumes)", r.dtype, r.shape),
            format!("{:?} {}", spec.output.dtype, spec.output.shape),
        );
    }
    match recipe::recipe(&spec.recipe) {
        None => sig("recipe", "recipe", "a registered supervision recipe".into(), spec.recipe.clone()),
        Some(r) if r.losses.is_empty() => sig("recipe", "recipe", "supervision targets".into(), "none".into()),
        Some(_) => {}
    }
    if spec.runtime.execution_class != ExecutionClass::Inline || !spec.runtime.affects_current_frame {
        sig(
            "runtime",
            "runtime",
            "inline, affects the current frame (it rewrites a planner input)".into(),
            format!("{:?}", spec.runtime),
        );
    }
    // The module against the spec: its inputs and outputs, then a forward pass of 2 samples.
    let m = &c.module;
    let wanted: Vec<&str> =
        spec.required_inputs.iter().chain(&spec.optional_inputs).map(|f| f.field.as_str()).collect();
    let has: Vec<&str> = m.inputs.iter().map(|i| i.0.as_str()).collect();
    if wanted != has {
        sig("module", "inputs", format!("{wanted:?}"), format!("{has:?}"));
    }
    if m.outputs.len() != 1 || m.outputs[0].0 != spec.output.field {
        sig(
            "module",
            "outputs",
            format!("[{}]", spec.output.field),
            format!("{:?}", m.outputs.iter().map(|o| &o.0).collect::<Vec<_>>()),
        );
    }
    // Sizes before anything runs: the parameter count, and every tensor's shape inferred
    // from the definition for 2 samples (a module a generator wrote could otherwise ask for
    // more memory than the machine has).
    let params = m.parameter_count();
    if params > spec.runtime.parameter_budget {
        sig("budget", "parameters", format!("≤ {}", spec.runtime.parameter_budget), params.to_string());
    }
    let batch = |s: &drivingagent_schemas::Shape| {
        let mut d = vec![2usize];
        d.extend(crate::space::sample_dims(s));
        d
    };
    match m.infer_shapes(&m.inputs.iter().map(|(_, _, s)| batch(s)).collect::<Vec<_>>()) {
        Err(e) => sig("module", "shapes", "a module whose shapes fit".into(), e.to_string()),
        Ok(shapes) => {
            if let Some((t, d)) =
                shapes.iter().find(|(_, d)| drivingagent_nn::elements(d).is_none_or(|n| n > MAX_TENSOR_VALUES))
            {
                sig(
                    "budget",
                    &format!("tensor `{t}`"),
                    format!("≤ {MAX_TENSOR_VALUES} values for 2 samples"),
                    format!("{d:?}"),
                );
            }
        }
    }
    if out.borrow().is_empty() {
        match Model::new(m.clone(), &c.init).and_then(|model| {
            let zeros: Vec<Vec<f32>> =
                m.inputs.iter().map(|(_, _, s)| vec![0.0; 2 * s.elements_with(1) as usize]).collect();
            let args: Vec<&[f32]> = zeros.iter().map(Vec::as_slice).collect();
            model.run(2, &args)
        }) {
            Err(e) => sig("module", "forward", "a module that runs".into(), e.to_string()),
            Ok(o) if o[0].len() != 2 * spec.output.shape.elements_with(1) as usize => sig(
                "shape",
                "forward",
                format!("{} values per sample", spec.output.shape.elements_with(1)),
                format!("{}", o[0].len() / 2),
            ),
            Ok(_) => {}
        }
    }
    let est = estimated_ms(c);
    if est > spec.runtime.latency_budget_ms {
        sig(
            "budget",
            "latency (estimated)",
            format!("≤ {} ms", spec.runtime.latency_budget_ms),
            format!("{est:.3} ms"),
        );
    }
    out.into_inner()
}
