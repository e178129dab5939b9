//! Checks across the files of one stack: stack → blueprint, latency table, profiles → models.

use std::path::{Path, PathBuf};

use crate::diag::Diagnostics;
use crate::load::{Loaded, load_lenient};
use crate::profile::list;
use crate::tensor::{ModelTensor, Shape, compare_signature};
use crate::{AgentToolProfile, Blueprint, LatencyTable, Stack};

/// Reads a model file's declared inputs and outputs (an ONNX parser, or a loaded ONNX Runtime
/// session). Schemas stays free of any model library; callers plug one in.
pub trait ModelInspector {
    fn signature(&self, model: &Path) -> Result<ModelSignature, String>;
}

#[derive(Clone, Debug, PartialEq, Default)]
pub struct ModelSignature {
    pub inputs: Vec<ModelTensor>,
    pub outputs: Vec<ModelTensor>,
    /// Trainable parameters, where the inspector can count them (ONNX file: yes; a loaded
    /// ONNX Runtime session: no).
    pub parameter_count: Option<u64>,
}

/// A stack with every file it names, all checked.
#[derive(Clone, Debug)]
pub struct LoadedStack {
    pub stack: Loaded<Stack>,
    pub blueprint: Loaded<Blueprint>,
    pub latency: Loaded<LatencyTable>,
    pub profiles: Vec<Loaded<AgentToolProfile>>,
}

impl LoadedStack {
    pub fn profile(&self, tool: &str) -> Option<&AgentToolProfile> {
        self.profiles.iter().map(|p| &p.value).find(|p| p.name == tool)
    }

    /// Absolute-or-relative path of a tool's ONNX model, resolved against its profile file.
    pub fn model_path(&self, index: usize) -> Option<PathBuf> {
        let p = &self.profiles[index];
        p.value.model.as_ref().map(|m| resolve(&p.path, &m.path))
    }
}

/// Resolve a path written in `file` relative to that file's folder.
pub fn resolve(file: &Path, relative: &str) -> PathBuf {
    file.parent().unwrap_or(Path::new(".")).join(relative)
}

/// Check a profile's declared tensors against its model file (when it names one).
pub fn check_profile_model(
    profile: &Loaded<AgentToolProfile>,
    inspector: &dyn ModelInspector,
    found: &mut Diagnostics,
) {
    let Some(model) = &profile.value.model else { return };
    let path = resolve(&profile.path, &model.path);
    let mut cx = profile.checker(found);
    match inspector.signature(&path) {
        Err(e) => cx.error("model.path", format!("model `{}`: {e}", path.display())),
        Ok(sig) => {
            for (side, declared, actual) in
                [("input", &model.inputs, &sig.inputs), ("output", &model.outputs, &sig.outputs)]
            {
                for p in compare_signature(side, declared, actual) {
                    cx.error(format!("model.{side}s"), format!("{p} (model `{}`)", path.display()));
                }
            }
            if let Some(count) = sig.parameter_count
                && profile.value.model_profile.parameter_count != count
            {
                cx.error(
                    "model_profile.parameter_count",
                    format!(
                        "parameter_count {} disagrees with the {} parameters in `{}`",
                        profile.value.model_profile.parameter_count,
                        count,
                        path.display()
                    ),
                );
            }
        }
    }
}

/// Load a stack file and everything it names, checking each file and the stack as a whole.
/// With an inspector, every profile is also checked against its ONNX model, except a remote
/// tool's (`worker.remote`): its model lives on the other host, where `drivingagent worker
/// --remote` checks it, and the bridge compares what the remote serves with this profile.
pub fn load_stack(path: &Path, inspector: Option<&dyn ModelInspector>) -> Result<LoadedStack, Diagnostics> {
    let (stack, mut found) = load_lenient::<Stack>(path);
    let Some(stack) = stack else { return Err(found) };
    let (blueprint, d) = load_lenient::<Blueprint>(&resolve(path, &stack.value.blueprint));
    found.extend(d);
    let (latency, d) = load_lenient::<LatencyTable>(&resolve(path, &stack.value.latency_table));
    found.extend(d);
    let mut profiles = Vec::new();
    let mut all_parsed = true;
    for t in &stack.value.tools {
        let (p, d) = load_lenient::<AgentToolProfile>(&resolve(path, &t.profile));
        found.extend(d);
        match p {
            Some(p) => profiles.push(p),
            None => all_parsed = false,
        }
    }
    let (Some(blueprint), Some(latency), true) = (blueprint, latency, all_parsed) else {
        return Err(found);
    };
    let loaded = LoadedStack { stack, blueprint, latency, profiles };
    cross_check(&loaded, &mut found);
    if let Some(inspector) = inspector {
        for (p, t) in loaded.profiles.iter().zip(&loaded.stack.value.tools) {
            if t.worker.remote.is_none() {
                check_profile_model(p, inspector, &mut found);
            }
        }
    }
    found.into_result(loaded)
}

fn cross_check(s: &LoadedStack, found: &mut Diagnostics) {
    let bp = &s.blueprint.value;
    // Names across the stack.
    for (i, p) in s.profiles.iter().enumerate() {
        if let Some(j) = s.profiles[..i].iter().position(|q| q.value.name == p.value.name) {
            s.stack.checker(found).error(
                format!("tools[{i}].profile"),
                format!("duplicate tool name `{}` (tools[{j}] has the same name)", p.value.name),
            );
        }
        if s.latency.value.latency_ms(&p.value.name).is_none() {
            s.stack.checker(found).error(
                "latency_table",
                format!("latency table `{}` has no entry for tool `{}`", s.latency.path.display(), p.value.name),
            );
        }
    }
    for p in &s.profiles {
        let prof = &p.value;
        let mut cx = p.checker(found);
        if prof.model.is_none() {
            cx.error(
                "model",
                format!("tool `{}` is in stack `{}` but its profile names no model", prof.name, s.stack.value.name),
            );
        }
        if bp.attachment_point(&prof.hook_point).is_none() {
            cx.error(
                "hook_point",
                format!(
                    "hook_point `{}` is not an attachment point of blueprint `{}` ({})",
                    prof.hook_point,
                    bp.name,
                    list(bp.attachment_points.iter().map(|a| a.name.as_str()))
                ),
            );
        }
        for (k, f) in prof.inputs.required_cache_fields.iter().enumerate() {
            let from_stream = bp.stream_fields.contains(f);
            let from_module = bp.producer_of(f).is_some();
            let from_tool =
                s.profiles.iter().any(|q| q.value.name != prof.name && q.value.output_fields().any(|o| o == f));
            if !(from_stream || from_module || from_tool) {
                cx.error(
                    format!("inputs.required_cache_fields[{k}]"),
                    format!(
                        "input field `{f}` is produced by no module or tool of the stack and is not a stream field"
                    ),
                );
            }
        }
    }
    for (i, field) in s.stack.value.scheduler.control_outputs.iter().enumerate() {
        let producer = s.profiles.iter().find(|p| p.value.output_fields().any(|o| o == field));
        let problem = match producer {
            None => Some(format!("control output `{field}` is produced by no tool of the stack")),
            Some(p) if p.value.runtime_contract.execution_class != crate::ExecutionClass::Inline => Some(format!(
                "control output `{field}` is produced by async tool `{}`; the control output must come from an inline tool",
                p.value.name
            )),
            Some(_) => None,
        };
        if let Some(msg) = problem {
            s.stack.checker(found).error(format!("scheduler.control_outputs[{i}]"), msg);
        }
    }
    check_shapes(s, found);
}

/// A producer and a consumer of one field must agree on dtype and shape.
fn check_shapes(s: &LoadedStack, found: &mut Diagnostics) {
    let bp = &s.blueprint.value;
    // Every (who, dtype, shape) that writes each field: blueprint declarations and tool outputs.
    let writers = |field: &str| {
        let mut w: Vec<(String, crate::DType, Shape)> = Vec::new();
        if let Some(cf) = bp.cache_field(field) {
            w.push((format!("blueprint `{}`", bp.name), cf.dtype, cf.shape.clone()));
        }
        for q in &s.profiles {
            if let Some(m) = &q.value.model {
                for t in m.outputs.iter().filter(|t| t.field == field) {
                    w.push((format!("tool `{}`", q.value.name), t.dtype, t.shape.clone()));
                }
            }
        }
        w
    };
    for p in &s.profiles {
        let Some(model) = &p.value.model else { continue };
        for (side, tensors) in [("inputs", &model.inputs), ("outputs", &model.outputs)] {
            for (i, t) in tensors.iter().enumerate() {
                for (who, dtype, shape) in writers(&t.field) {
                    if who == format!("tool `{}`", p.value.name) {
                        continue;
                    }
                    if dtype != t.dtype || !shape.compatible(&t.shape) {
                        let verb = if side == "inputs" { "consumes" } else { "writes" };
                        p.checker(found).error(
                            format!("model.{side}[{i}].shape"),
                            format!(
                                "field `{}`: {who} declares it as {dtype} {shape} but tool `{}` {verb} it as {} {}",
                                t.field, p.value.name, t.dtype, t.shape
                            ),
                        );
                    }
                }
            }
        }
    }
}
