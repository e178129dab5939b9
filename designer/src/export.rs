//! Step 8, profile handoff: an admitted module becomes an ONNX file, a complete agent-tool
//! profile (the paper's appendix fields, with its training evidence and acceptance record), the
//! host's profile rebound to read the module's output, and a new stack (blueprint, latency
//! table, stack file) that includes it — checked with the same validation `drivingagent
//! validate` runs. The base stack's other files are referenced, not copied.

use std::path::{Component, Path, PathBuf};

use drivingagent_nn::{ModelDef, OnnxInspector, Weights};
use drivingagent_schemas::profile::*;
use drivingagent_schemas::{
    CacheField, LatencyEntry, Module, Stack, StackTool, TensorSpec, ToolMode, to_ron, validate::validate,
};

use crate::DesignError;
use crate::gate::Verdict;
use crate::generate::Candidate;
use crate::recipe::Recipe;
use crate::space::DesignSpace;

/// `to` relative to folder `from` (both made absolute).
pub fn relative(from: &Path, to: &Path) -> PathBuf {
    let abs =
        |p: &Path| std::fs::canonicalize(p).unwrap_or_else(|_| std::env::current_dir().unwrap_or_default().join(p));
    let (from, to) = (abs(from), abs(to));
    let a: Vec<Component> = from.components().collect();
    let b: Vec<Component> = to.components().collect();
    let common = a.iter().zip(&b).take_while(|(x, y)| x == y).count();
    let mut out = PathBuf::new();
    for _ in common..a.len() {
        out.push("..");
    }
    for c in &b[common..] {
        out.push(c.as_os_str());
    }
    out
}

fn write(path: &Path, text: &str) -> Result<(), DesignError> {
    let e = |e: std::io::Error| DesignError::Io(format!("`{}`: {e}", path.display()));
    std::fs::create_dir_all(path.parent().expect("a parent")).map_err(e)?;
    std::fs::write(path, text).map_err(e)
}

fn ron<T: serde::Serialize>(v: &T) -> Result<String, DesignError> {
    to_ron(v).map_err(|e| DesignError::Io(e.to_string()))
}

/// The adapter's own model (its nodes and weights out of the trained composite).
pub fn adapter_model(c: &Candidate, trained: &Weights) -> (ModelDef, Weights) {
    let w = trained.iter().filter(|(k, _)| k.starts_with("adapter.")).map(|(k, v)| (k.clone(), v.clone())).collect();
    (c.module.clone(), w)
}

pub struct Exported {
    pub dir: PathBuf,
    pub stack: PathBuf,
    pub model: PathBuf,
    pub profile: PathBuf,
}

/// Write the admitted module into `dir`.
#[allow(clippy::too_many_arguments)]
pub fn export(
    space: &DesignSpace,
    c: &Candidate,
    recipe: &Recipe,
    trained: &Weights,
    verdict: &Verdict,
    training_evidence: String,
    gap_evidence: &str,
    dir: &Path,
) -> Result<Exported, DesignError> {
    let spec = &c.spec;
    let (model, weights) = adapter_model(c, trained);
    let onnx = dir.join("models").join(format!("{}.onnx", spec.name));
    model.write_onnx(&weights, &onnx).map_err(|e| DesignError::Model(e.to_string()))?;
    // The profile's parameter count is read from the written file, as for the reference tools.
    let parameter_count = drivingagent_nn::inspect_file(&onnx)
        .map_err(|e| DesignError::Model(e.to_string()))?
        .parameter_count
        .unwrap_or_default();
    let tensors = |fields: &[&drivingagent_schemas::SpecField]| -> Vec<TensorSpec> {
        fields
            .iter()
            .map(|f| TensorSpec {
                name: f.field.clone(),
                field: f.field.clone(),
                dtype: f.dtype,
                shape: f.shape.clone(),
            })
            .collect()
    };
    let ins: Vec<&drivingagent_schemas::SpecField> = spec.required_inputs.iter().chain(&spec.optional_inputs).collect();
    let ext = &spec.optional_inputs[0].field;
    let producer = space.field(ext).and_then(|f| f.producer.clone()).unwrap_or_default();
    let profile = AgentToolProfile {
        name: spec.name.clone(),
        kind: ProfileKind::AdapterProfile,
        status: ProfileStatus::Admitted,
        host_architecture: space.stack.stack.value.name.clone(),
        hook_point: spec.attachment_point.clone(),
        capabilities: vec![recipe.name.to_string()],
        role: format!(
            "Rewrites `{}`, the feature `{}` plans from, with `{}` ({}'s output).",
            spec.rewrites, spec.host_tool, ext, producer
        ),
        purpose: format!("Closes the gap `{}`: {}.", spec.gap, recipe.description),
        attachment_rationale: format!(
            "At `{}`, the planner's feature is writable and `{ext}` is in the memory bank; a {} residual whose last layer started at zero, trained with the host frozen. Evidence for the gap: {gap_evidence}.",
            spec.attachment_point, spec.family
        ),
        activation_narrative: Some(format!(
            "Inline, every frame its host runs. Reads `{ext}` from the memory bank as the scheduler left it (refreshed, reused within its validity, or zeros when skipped); trained to leave the feature as it is when `{ext}` is zeros."
        )),
        activation_policy: ActivationPolicy {
            signal: "always".into(),
            default_mode: ToolMode::Refresh,
            default_threshold: 0.0,
        },
        planning_phases: vec!["planning".into()],
        inputs: ProfileInputs {
            required_cache_fields: spec.required_inputs.iter().map(|f| f.field.clone()).collect(),
            optional_cache_fields: spec.optional_inputs.iter().map(|f| f.field.clone()).collect(),
            ..Default::default()
        },
        outputs: ProfileOutputs { main_planner_outputs: vec![spec.output.field.clone()], ..Default::default() },
        runtime_contract: RuntimeContract {
            execution_class: spec.runtime.execution_class,
            affects_current_frame: spec.runtime.affects_current_frame,
            latest_wins: spec.runtime.latest_wins,
            output_key: spec.output.field.clone(),
            output_shape: spec.output.shape.clone(),
        },
        model_profile: ModelProfile {
            parameter_count,
            latency_ms: Some(verdict.latency_ms),
            latency_note: Some("median through ONNX Runtime on the design machine, 1 intra-op thread, batch 1".into()),
        },
        scheduler_note: format!(
            "Cheap and inline; what it adds depends on how fresh `{ext}` is, which the plan decides for `{producer}`."
        ),
        claim_alignment: None,
        training_evidence: Some(training_evidence),
        acceptance_record: Some(format!(
            "admitted: {:?} on {} targeted val frames {:.4} → {:.4}, Δ {:+.4} [{:+.4}, {:+.4}] (paired scene bootstrap, 95 %); L2 {:.4} → {:.4} m; VAD collision {:.3} → {:.3} %; with its external input zeroed the targeted metric is worse by {:+.4} [{:+.4}, {:+.4}]; {} parameters, {:.3} ms",
            recipe.metric,
            verdict.targeted_frames,
            verdict.targeted_base,
            verdict.targeted_candidate,
            verdict.targeted_diff.mean,
            verdict.targeted_diff.lo,
            verdict.targeted_diff.hi,
            verdict.l2_base,
            verdict.l2_candidate,
            verdict.collision_base * 100.0,
            verdict.collision_candidate * 100.0,
            -verdict.attribution_diff.mean,
            -verdict.attribution_diff.hi,
            -verdict.attribution_diff.lo,
            verdict.parameters,
            verdict.latency_ms
        )),
        limitations: vec![
            "trained and judged on the project's own world, not on nuScenes or CARLA".into(),
            format!("judged open loop; its host's other inputs are as the base stack computes them"),
        ],
        model: Some(ModelBinding {
            path: format!("../models/{}.onnx", spec.name),
            inputs: tensors(&ins),
            outputs: tensors(&[&spec.output]),
        }),
        validity: vec![],
    };
    let profile_path = dir.join("profiles").join(format!("{}.ron", spec.name));
    write(&profile_path, &format!("// Written by the design agent (drivingagent design).\n{}\n", ron(&profile)?))?;

    // The host, rebound to the adapter's output.
    let host_i = space.tool(&spec.host_tool).expect("verified").index;
    let host_loaded = &space.stack.profiles[host_i];
    let mut host = host_loaded.value.clone();
    let swap = |f: &mut String| {
        if *f == spec.rewrites {
            *f = spec.output.field.clone();
        }
    };
    host.inputs.required_cache_fields.iter_mut().for_each(swap);
    host.inputs.optional_cache_fields.iter_mut().for_each(swap);
    if let Some(m) = host.model.as_mut() {
        m.inputs.iter_mut().for_each(|t| swap(&mut t.field));
        let onnx = drivingagent_schemas::resolve(&host_loaded.path, &m.path);
        m.path = relative(&dir.join("profiles"), &onnx).display().to_string();
    }
    host.attachment_rationale = format!(
        "{} Rebound by the design agent to read `{}` (adapter `{}`) instead of `{}`.",
        host.attachment_rationale, spec.output.field, spec.name, spec.rewrites
    );
    let host_path = dir.join("profiles").join(format!("{}.ron", host.name));
    write(
        &host_path,
        &format!("// The base stack's `{}`, rebound by the design agent.\n{}\n", host.name, ron(&host)?),
    )?;

    // Blueprint, latency table, stack.
    let mut bp = space.stack.blueprint.value.clone();
    bp.name = format!("{}-{}", bp.name, spec.name);
    bp.cache_fields.push(CacheField {
        name: spec.output.field.clone(),
        dtype: spec.output.dtype,
        shape: spec.output.shape.clone(),
        description: format!("`{}` rewritten by `{}`", spec.rewrites, spec.name),
    });
    for a in bp.attachment_points.iter_mut().filter(|a| a.name == spec.attachment_point) {
        a.readable.push(spec.output.field.clone());
    }
    bp.modules.push(Module {
        name: spec.name.clone(),
        consumes: profile.input_fields().map(str::to_string).collect(),
        produces: vec![spec.output.field.clone()],
        description: profile.role.clone(),
    });
    if let Some(m) = bp.modules.iter_mut().find(|m| m.name == host.name) {
        m.consumes.iter_mut().for_each(swap);
    }
    write(
        &dir.join("blueprint.ron"),
        &format!("// The base blueprint with `{}` added (drivingagent design).\n{}\n", spec.name, ron(&bp)?),
    )?;
    let mut table = space.stack.latency.value.clone();
    table.method = format!(
        "{}; `{}`: measured on the design machine through ONNX Runtime (not in the base table)",
        table.method, spec.name
    );
    table.entries.push(LatencyEntry { tool: spec.name.clone(), latency_ms: verdict.latency_ms, samples: None });
    write(&dir.join("latency.ron"), &format!("{}\n", ron(&table)?))?;
    let base = &space.stack.stack;
    let base_dir = base.path.parent().unwrap_or(Path::new("."));
    let mut tools = Vec::new();
    for t in &base.value.tools {
        let abs = base_dir.join(&t.profile);
        let is_host = space.stack.profiles.iter().any(|p| p.value.name == host.name && p.path == abs);
        let profile =
            if is_host { format!("profiles/{}.ron", host.name) } else { relative(dir, &abs).display().to_string() };
        tools.push(StackTool { profile, worker: t.worker.clone() });
    }
    tools.push(StackTool { profile: format!("profiles/{}.ron", spec.name), worker: Default::default() });
    let stack = Stack {
        name: format!("{}-{}", base.value.name, spec.name),
        blueprint: "blueprint.ron".into(),
        latency_table: "latency.ron".into(),
        tools,
        scheduler: base.value.scheduler.clone(),
    };
    let stack_path = dir.join("stack.ron");
    write(
        &stack_path,
        &format!(
            "// `{}` extended with the admitted adapter `{}` (drivingagent design).\n{}\n",
            base.value.name,
            spec.name,
            ron(&stack)?
        ),
    )?;
    let report = validate(std::slice::from_ref(&stack_path), &OnnxInspector);
    if !report.problems.is_empty() {
        let text: Vec<String> = report.problems.iter().map(|p| p.to_string()).collect();
        return Err(DesignError::Export(format!("the exported stack does not validate:\n{}", text.join("\n"))));
    }
    Ok(Exported { dir: dir.to_path_buf(), stack: stack_path, model: onnx, profile: profile_path })
}
