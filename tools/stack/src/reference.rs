//! The reference stack on disk: stacks A and B trained on the world, one ONNX model per tool,
//! an agent-tool profile per tool (parameter count read from the written ONNX file), the
//! blueprint and a stack file — everything `drivingagent validate`, `up`, `profile` and `run`
//! read.
//!
//! Both base planners live in one stack, as in the paper's appendix table: a plan chooses how
//! much of A runs (detection and occupancy reused or skipped) and may switch the control output
//! to B (`scheduler.control_outputs` lists A's trajectory first, then B's).
//!
//! Field names: stream fields (`bev`, `command`, `speed`) are shared; every other tensor is
//! prefixed with its stack's family (`henet_`, `diffdrive_`), so the two planners never collide.

use std::path::{Path, PathBuf};

use drivingagent_nn::train::{TrainConfig, TrainReport};
use drivingagent_schemas::blueprint::{AttachmentPoint, Blueprint, CacheField, Module};
use drivingagent_schemas::profile::*;
use drivingagent_schemas::{
    DType, LatencyEntry, LatencyTable, SchedulerSettings, Shape, Stack, StackTool, TensorSpec, ToolMode, to_ron,
};
use drivingagent_world::scene::{Split, scene};
use drivingagent_world::{Frame, scene_frames};

use crate::externals::{RULES, instruction_encoder, retrieval, segmenter};
use crate::recovery::Recovery;
use crate::{StackDef, ToolPart, longtail, stack_a, stack_b};

/// Fields the sensor stream provides each frame.
pub const STREAM_FIELDS: [&str; 5] = ["bev", "open_view", "command", "speed", "instruction_bow"];

/// How much training: `quick` for CI and tests of the pipeline, full for the numbers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum Size {
    /// A handful of steps: exercises the pipeline, the models are barely trained (seconds).
    Smoke,
    /// 20 scenes, 300 steps: CI and the quick benchmark suite (about half a minute).
    Quick,
    /// The whole train split, 3000 steps: the figures (about ten minutes, cached after).
    Full,
}

impl Size {
    /// (train scenes, training configuration). Shared with the quality benchmark so both hit
    /// the same training cache.
    pub fn training(self) -> (usize, TrainConfig) {
        let (scenes, steps) = match self {
            Size::Smoke => (1, 3),
            Size::Quick => (20, 300),
            Size::Full => (600, 3000),
        };
        (scenes, TrainConfig { steps, batch: 32, lr: 3e-3, seed: 7, held_out: 0.1, progress: self != Size::Smoke })
    }

    /// DAgger rounds after the planners' first training on the expert's frames (see
    /// [`crate::recovery`]). Trials with `examples/closed_loop.rs`, closed-loop driving score /
    /// vehicle collisions. Stack A, 150 train scenes, 1000 steps, 60 val routes: the expert's
    /// frames alone 49.8 / 50; DART noise 55.8 / 28 (σ 0.15: 54.3 / 28); one DAgger round
    /// 63.0 / 20 (the planner driving every frame: 56.6 / 30), two rounds 54.1 / 37. Full size
    /// (600 scenes, 3000 steps, 150 val routes), one round: A 51.8 / 118 → 63.6 / 32, B
    /// 47.4 / 134 → 60.8 / 36. The privileged expert through the same controller: 77.3 / 15.
    pub fn dagger_rounds(self) -> usize {
        1
    }
}

/// The family prefix of a stack's fields.
fn family(def: &StackDef) -> &'static str {
    match def.name {
        "stack-a" => "henet",
        "stack-b" => "diffdrive",
        other => other,
    }
}

/// The cache field a graph tensor binds to.
pub fn field_of(def: &StackDef, tensor: &str) -> String {
    if STREAM_FIELDS.contains(&tensor) { tensor.to_string() } else { format!("{}_{tensor}", family(def)) }
}

/// One trained stack: its definition and weights, and what training reported (None: cached).
pub struct TrainedStack {
    pub def: StackDef,
    pub weights: drivingagent_nn::Weights,
    pub report: Option<TrainReport>,
    pub cache_file: PathBuf,
}

/// Train (or load from the cache) a planner stack as the reference does at `size`: on `frames`
/// (the first `size.training().0` train scenes), then its DAgger rounds with the default
/// [`Recovery`]. The stack benchmark calls it too, so both share the training cache.
pub fn train_planner(
    def: &StackDef,
    frames: &[Frame],
    size: Size,
    cache: &Path,
) -> Result<(drivingagent_nn::Weights, Vec<crate::recovery::Round>), drivingagent_nn::NnError> {
    let (scenes, cfg) = size.training();
    def.train_dagger(frames, scenes, &cfg, size.dagger_rounds(), &Recovery::default(), cache)
}

/// Train (or load from the cache) stacks A and B and the long-tail proposer on the world's
/// train split.
pub fn train_stacks(size: Size, cache: &Path) -> Result<Vec<TrainedStack>, String> {
    let (n_train, cfg) = size.training();
    let frames: Vec<Frame> = (0..n_train).flat_map(|i| scene_frames(&scene(Split::Train, i))).collect();
    let mut out = Vec::new();
    for def in [stack_a(), stack_b(), longtail(), segmenter()] {
        // Every model gets the same steps; the planners' sizes match the quality benchmark's.
        // (The proposer used to get a third: over the BEV it was the widest layer, and after a
        // third it still barely told hazard frames from the others in the open-set view.)
        let failed = |e: drivingagent_nn::NnError| format!("training {}: {e}", def.name);
        let (weights, report, cache_file) = if def.is_planner() {
            // The planners are also trained on the states they reach in closed loop (DAgger).
            let (weights, mut rounds) = train_planner(&def, &frames, size, cache).map_err(failed)?;
            let last = rounds.pop().expect("round 0 is in");
            (weights, last.report, last.cache_file)
        } else {
            def.train_cached(&crate::dataset(&def, &frames), &cfg, cache).map_err(failed)?
        };
        out.push(TrainedStack { def, weights, report, cache_file });
    }
    // The analytic components: hand-set weights, nothing to train.
    for (def, weights) in [retrieval(), instruction_encoder()] {
        out.push(TrainedStack { def, weights, report: None, cache_file: PathBuf::new() });
    }
    Ok(out)
}

/// What the scheduler is told about one tool beyond its tensors.
struct ToolCard {
    kind: ProfileKind,
    hook_point: &'static str,
    execution: ExecutionClass,
    role: &'static str,
    purpose: &'static str,
    capabilities: &'static [&'static str],
    /// Inputs that may be missing (skipped producer): the tool then reads zeros.
    optional: &'static [&'static str],
    /// How long the main output may be reused (None: current frame only).
    validity: Option<Validity>,
    /// The activation signal (a field) and threshold: refreshed only while the signal's first
    /// value reaches the threshold.
    signal: Option<(&'static str, f64)>,
    note: &'static str,
    limitation: &'static str,
}

fn card(tool: &str) -> ToolCard {
    let backbone = ToolCard {
        kind: ProfileKind::ModuleProfile,
        hook_point: "post_backbone",
        execution: ExecutionClass::Inline,
        role: "Encodes the BEV raster into the stack's scene feature.",
        purpose: "The feature every later module of its stack reads.",
        capabilities: &["scene_encoding"],
        optional: &[],
        validity: None,
        signal: None,
        note: "Cheap; its stack's planner needs it every frame it runs.",
        limitation: "a small MLP trained on the project's own world, not on nuScenes",
    };
    match tool {
        "henet-backbone" | "diffdrive-backbone" => backbone,
        "henet-detection" => ToolCard {
            hook_point: "post_backbone",
            role: "Detects vehicles and pedestrians on a 16 x 16 grid of 4 m cells.",
            purpose: "Tells the planner where agents are now.",
            capabilities: &["detection"],
            validity: Some(Validity::MaxAgeMs(1500.0)),
            note: "Reusable for up to 3 frames at 2 Hz; staleness costs collisions (see the stack benchmark).",
            ..backbone
        },
        "henet-occupancy" => ToolCard {
            hook_point: "post_backbone",
            role: "Forecasts occupancy of agents for 6 future steps (0.5 s) on the 16 x 16 grid.",
            purpose: "The expensive look-ahead the dense planner reads.",
            capabilities: &["occupancy_forecast"],
            validity: Some(Validity::MaxAgeMs(1500.0)),
            note: "The most expensive planner module. The planner was trained on detection and occupancy of the same frame: refresh them together (a fresh one beside a stale one reads as motion).",
            ..backbone
        },
        "longtail-proposer" => ToolCard {
            kind: ProfileKind::ExternalProfile,
            hook_point: "post_backbone",
            execution: ExecutionClass::Async,
            role: "Says whether an unusual object (long-tail hazard) is in view, and where on the 16 x 16 grid.",
            purpose: "The VLM's role in the paper: open-set attention for what the closed-set detector misses.",
            capabilities: &["long_tail_proposal"],
            validity: Some(Validity::MaxAgeMs(1500.0)),
            note: "The paper's slowest tool (its A100 table charges 446 ms); an external component no planner of the base stack reads (the design agent's adapters connect it). Runs in the background.",
            ..backbone
        },
        "longtail-segmenter" => ToolCard {
            kind: ProfileKind::ExternalProfile,
            hook_point: "post_backbone",
            execution: ExecutionClass::Async,
            role: "Segments the unusual object the proposer found: a 32 x 32 mask of 2 m cells.",
            purpose: "VL-SAM's role in the paper: where exactly the long-tail object is.",
            capabilities: &["long_tail_segmentation"],
            validity: Some(Validity::MaxAgeMs(1500.0)),
            signal: Some(("longtail_proposal", 0.5)),
            note: "The most expensive tool; useful only when the proposer fired (its activation signal). Background.",
            ..backbone
        },
        "knowledge-retrieval" => ToolCard {
            kind: ProfileKind::ExternalProfile,
            hook_point: "post_backbone",
            execution: ExecutionClass::Async,
            role: "Retrieves the driving rule that applies to the current zone from an embedded rule base (nearest-neighbour search by dot product).",
            purpose: "Knowledge retrieval: rules for the zone (lights, limits, closed lanes).",
            capabilities: &["rule_retrieval"],
            validity: Some(Validity::MaxAgeMs(3000.0)),
            note: "Zones change slowly: reusable for seconds.",
            limitation: "analytic: hand-set zone descriptor and rule embeddings (see tools/stack/src/externals.rs), not learned",
            ..backbone
        },
        "instruction-encoder" => ToolCard {
            kind: ProfileKind::ExternalProfile,
            hook_point: "post_backbone",
            execution: ExecutionClass::Async,
            role: "Embeds the free-text instruction (its hashed bag of words) into 32 numbers.",
            purpose: "The language encoder's role: the instruction as a tensor for later adapters.",
            capabilities: &["instruction_embedding"],
            validity: Some(Validity::UntilInputsChange),
            note: "The instruction rarely changes: reuse until it does.",
            limitation: "analytic: a fixed seeded random projection, not a trained language model",
            ..backbone
        },
        "diffdrive-perception" => ToolCard {
            hook_point: "post_backbone",
            role: "Detects vehicles and pedestrians from the light feature.",
            purpose: "The light stack's perception.",
            capabilities: &["detection"],
            validity: Some(Validity::MaxAgeMs(1500.0)),
            note: "Reusable for up to 3 frames at 2 Hz.",
            ..backbone
        },
        "henet-planner" => ToolCard {
            hook_point: "pre_planning",
            role: "Plans 6 future ego waypoints (0.5 s) from the dense stack's feature, detections and occupancy.",
            purpose: "The dense stack's control output.",
            capabilities: &["planning"],
            optional: &["henet_det_grid", "henet_occ_grid"],
            note: "Runs inline whenever stack A drives; reads zeros for a skipped detection or occupancy.",
            ..backbone
        },
        _ => ToolCard {
            hook_point: "pre_planning",
            role: "Plans 6 future ego waypoints from the light stack's feature and detections.",
            purpose: "The light stack's control output.",
            capabilities: &["planning"],
            optional: &["diffdrive_det_grid"],
            note: "Runs inline whenever stack B drives; reads zeros for a skipped perception.",
            ..backbone
        },
    }
}

fn spec(def: &StackDef, (name, dtype, shape): &(&'static str, DType, Shape)) -> TensorSpec {
    TensorSpec { name: name.to_string(), field: field_of(def, name), dtype: *dtype, shape: shape.clone() }
}

fn profile_of(def: &StackDef, part: &ToolPart, parameter_count: u64) -> AgentToolProfile {
    let c = card(part.tool);
    let inputs: Vec<TensorSpec> = part.inputs.iter().map(|t| spec(def, t)).collect();
    let outputs: Vec<TensorSpec> = part.outputs.iter().map(|t| spec(def, t)).collect();
    let output_key = outputs[0].field.clone();
    let (required, optional): (Vec<String>, Vec<String>) =
        inputs.iter().map(|t| t.field.clone()).partition(|f| !c.optional.contains(&f.as_str()));
    let stream: Vec<String> = required.iter().filter(|f| STREAM_FIELDS.contains(&f.as_str())).cloned().collect();
    AgentToolProfile {
        name: part.tool.to_string(),
        kind: c.kind,
        status: ProfileStatus::Reference,
        host_architecture: def.name.to_string(),
        hook_point: c.hook_point.to_string(),
        capabilities: c.capabilities.iter().map(|s| s.to_string()).collect(),
        role: c.role.into(),
        purpose: c.purpose.into(),
        attachment_rationale: format!(
            "Part `{}` of {}'s trained graph, split at its attachment points.",
            part.prefix, def.name
        ),
        activation_narrative: (part.tool == "knowledge-retrieval").then(|| {
            let rules: Vec<String> = RULES.iter().enumerate().map(|(i, r)| format!("{i}: {}", r.0)).collect();
            format!("Output `scores` ranks the rule base: {}.", rules.join("; "))
        }),
        activation_policy: ActivationPolicy {
            signal: c.signal.map_or("always", |s| s.0).into(),
            default_mode: ToolMode::Refresh,
            default_threshold: c.signal.map_or(0.0, |s| s.1),
        },
        planning_phases: vec![if c.hook_point == "pre_planning" { "planning" } else { "perception" }.into()],
        inputs: ProfileInputs {
            required_cache_fields: required,
            optional_cache_fields: optional,
            required_meta_fields: stream,
            ..Default::default()
        },
        outputs: ProfileOutputs { main_planner_outputs: vec![output_key.clone()], ..Default::default() },
        runtime_contract: RuntimeContract {
            execution_class: c.execution,
            affects_current_frame: c.execution == ExecutionClass::Inline,
            latest_wins: true,
            output_key: output_key.clone(),
            output_shape: outputs[0].shape.clone(),
        },
        model_profile: ModelProfile {
            parameter_count,
            latency_ms: None,
            latency_note: Some("measured by `drivingagent profile`, see the stack's latency tables".into()),
        },
        scheduler_note: c.note.into(),
        claim_alignment: None,
        training_evidence: None,
        acceptance_record: None,
        limitations: vec![c.limitation.into()],
        model: Some(ModelBinding { path: format!("../models/{}.onnx", part.tool), inputs, outputs }),
        validity: c.validity.map(|rule| vec![OutputValidity { field: output_key, rule }]).unwrap_or_default(),
    }
}

/// The paper's A100 latencies (appendix table) under this stack's tool names: the timing regime
/// theoretical mode charges by default. Not measured here; `drivingagent profile` measures this
/// machine's table.
pub const A100_MS: [(&str, f64); 11] = [
    ("henet-backbone", 11.85),
    ("henet-detection", 41.85),
    ("henet-occupancy", 164.43),
    ("henet-planner", 10.63),
    ("diffdrive-backbone", 12.93),
    ("diffdrive-perception", 76.89),
    ("diffdrive-planner", 33.34),
    ("longtail-proposer", 446.44),
    ("longtail-segmenter", 1095.89),
    ("knowledge-retrieval", 82.70),
    // Not in the paper's table (its language encoders are folded into other modules); set here.
    ("instruction-encoder", 5.0),
];

fn write(path: &Path, header: &str, text: &str) -> Result<(), String> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| format!("cannot create `{}`: {e}", dir.display()))?;
    }
    std::fs::write(path, format!("{header}{text}\n")).map_err(|e| format!("cannot write `{}`: {e}", path.display()))
}

fn ron<T: serde::Serialize>(v: &T) -> Result<String, String> {
    to_ron(v).map_err(|e| e.to_string())
}

/// Write the reference stack into `out` from trained stacks; returns the stack file's path.
pub fn write_reference(out: &Path, stacks: &[TrainedStack]) -> Result<PathBuf, String> {
    let mut tools = Vec::new();
    let mut cache_fields: Vec<CacheField> = Vec::new();
    let mut modules = Vec::new();
    let mut add_field = |name: String, dtype: DType, shape: &Shape, description: String| {
        if !cache_fields.iter().any(|f| f.name == name) {
            cache_fields.push(CacheField { name, dtype, shape: shape.clone(), description });
        }
    };
    for s in stacks {
        for part in &s.def.parts {
            let (model, weights) = s.def.tool_model(part, &s.weights);
            let onnx = out.join("models").join(format!("{}.onnx", part.tool));
            std::fs::create_dir_all(onnx.parent().expect("has a parent"))
                .map_err(|e| format!("cannot create `{}`: {e}", out.display()))?;
            model.write_onnx(&weights, &onnx).map_err(|e| e.to_string())?;
            let params = drivingagent_nn::inspect_file(&onnx)
                .map_err(|e| e.to_string())?
                .parameter_count
                .ok_or("the ONNX inspector counts no parameters")?;
            let profile = profile_of(&s.def, part, params);
            for (n, d, sh) in part.inputs.iter().chain(&part.outputs) {
                let what = if STREAM_FIELDS.contains(n) {
                    "from the sensor stream".to_string()
                } else {
                    format!("{n} of {}", s.def.name)
                };
                add_field(field_of(&s.def, n), *d, sh, what);
            }
            modules.push(Module {
                name: part.tool.to_string(),
                consumes: profile.input_fields().map(str::to_string).collect(),
                produces: profile.output_fields().map(str::to_string).collect(),
                description: profile.role.clone(),
            });
            write(
                &out.join("profiles").join(format!("{}.ron", part.tool)),
                "// Written by drivingagent-stack (reference::write_reference); parameter_count is read from the ONNX file.\n",
                &ron(&profile)?,
            )?;
            tools.push(StackTool { profile: format!("profiles/{}.ron", part.tool), worker: Default::default() });
        }
    }
    let fields_of = |pred: &dyn Fn(&str) -> bool| -> Vec<String> {
        cache_fields.iter().map(|f| f.name.clone()).filter(|f| pred(f)).collect()
    };
    let blueprint = Blueprint {
        name: "reference".into(),
        host_architecture: "stack-a + stack-b".into(),
        stream_fields: STREAM_FIELDS.iter().map(|s| s.to_string()).collect(),
        attachment_points: vec![
            AttachmentPoint {
                name: "post_backbone".into(),
                readable: fields_of(&|f| f == "bev" || f == "open_view" || f.ends_with("bev_feat")),
                writable: vec![],
                description: "after each backbone: the BEV raster, the open-set view and the scene features".into(),
            },
            AttachmentPoint {
                name: "pre_planning".into(),
                readable: fields_of(&|f| !f.ends_with("trajectory")),
                writable: fields_of(&|f| f.ends_with("bev_feat") || f.ends_with("det_grid") || f.ends_with("occ_grid")),
                description: "the planners' inputs, before the heads concatenate them into their query".into(),
            },
        ],
        cache_fields: cache_fields.clone(),
        meta_fields: vec![],
        modules,
    };
    write(
        &out.join("blueprint.ron"),
        "// Written by drivingagent-stack (reference::write_reference).\n",
        &ron(&blueprint)?,
    )?;
    let a100 = LatencyTable {
        device: "Nvidia A100 (the paper's appendix table, mapped onto this stack's tool names)".into(),
        date: "2026".into(),
        method: "copied from the paper, not measured: the timing regime theoretical mode charges by default".into(),
        entries: A100_MS
            .iter()
            .map(|(t, ms)| LatencyEntry { tool: t.to_string(), latency_ms: *ms, samples: None })
            .collect(),
    };
    write(
        &out.join("latency_a100.ron"),
        "// The paper's A100 latencies under the reference tool names.\n",
        &ron(&a100)?,
    )?;
    let stack = Stack {
        name: "reference".into(),
        blueprint: "blueprint.ron".into(),
        latency_table: "latency_a100.ron".into(),
        tools,
        scheduler: SchedulerSettings {
            control_outputs: vec!["henet_trajectory".into(), "diffdrive_trajectory".into()],
            ..Default::default()
        },
    };
    let path = out.join("stack.ron");
    write(
        &path,
        "// The reference stack: stacks A (henet-*) and B (diffdrive-*), trained on the world.\n// Written by drivingagent-stack (reference::write_reference).\n",
        &ron(&stack)?,
    )?;
    Ok(path)
}
