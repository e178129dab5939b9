//! Running a stack's own models (imported from their ONNX files) with candle over world frames:
//! the fields every tool writes, the host planner's plan with or without an adapter, and the
//! per-frame metrics the gap ranking and the gate read. Batches of one scene; CPU.

use std::collections::HashMap;

use candle_core::{Device, Tensor};
use drivingagent_nn::{ModelDef, Weights};
use drivingagent_stack::{PLAN_LEN, clearance, clearance_for, stream_field};
use drivingagent_world::frame::{FUTURE_STEPS, FutureBox};
use drivingagent_world::metrics::{
    InstructionContext, RuleContext, hazard_collisions, instruction_violated, rule_violations, score_frame,
};
use drivingagent_world::paired::{frame_vad, vad_avg};
use drivingagent_world::sim::Class;
use drivingagent_world::{Frame, SceneSpec, scene_frames};

use crate::DesignError;
use crate::space::{DesignSpace, sample_dims};

/// A model with its weights as candle tensors.
pub struct Model {
    pub def: ModelDef,
    params: HashMap<String, Tensor>,
}

impl Model {
    pub fn new(def: ModelDef, weights: &Weights) -> Result<Model, DesignError> {
        let mut params = HashMap::new();
        for (name, shape) in def.parameters() {
            let w = weights
                .get(&name)
                .ok_or_else(|| DesignError::Model(format!("`{}`: missing weight `{name}`", def.name)))?;
            let t = Tensor::from_slice(w, shape.as_slice(), &Device::Cpu)
                .map_err(|e| DesignError::Model(drivingagent_nn::train::candle_message(&e)))?;
            params.insert(name, t);
        }
        Ok(Model { def, params })
    }

    /// Forward `n` samples; inputs flat per sample in the definition's input order.
    pub fn run(&self, n: usize, inputs: &[&[f32]]) -> Result<Vec<Vec<f32>>, DesignError> {
        let e = |e: candle_core::Error| {
            DesignError::Model(format!("`{}`: {}", self.def.name, drivingagent_nn::train::candle_message(&e)))
        };
        let mut xs = Vec::new();
        for ((name, _, shape), v) in self.def.inputs.iter().zip(inputs) {
            let mut dims = vec![n];
            dims.extend(sample_dims(shape));
            let want: usize = dims.iter().product();
            if v.len() != want {
                return Err(DesignError::Model(format!(
                    "`{}`: input `{name}` has {} values, {dims:?} needs {want}",
                    self.def.name,
                    v.len()
                )));
            }
            xs.push(Tensor::from_slice(v, dims.as_slice(), &Device::Cpu).map_err(e)?);
        }
        let out = drivingagent_nn::train::forward(&self.def, &|p| self.params[p].clone(), &xs)
            .map_err(|x| DesignError::Model(x.to_string()))?;
        out.iter().map(|t| t.flatten_all().and_then(|t| t.to_vec1::<f32>()).map_err(e)).collect()
    }
}

/// What the targeted-frame predicates and the metrics need of a frame (its BEV is not kept).
#[derive(Clone, Debug)]
pub struct FrameCtx {
    /// A scene id unique across the slices (for the scene bootstrap).
    pub scene: usize,
    pub hazard_visible: bool,
    pub rules: RuleContext,
    pub instruction_changed: bool,
    /// What the instruction in force asks of the plan.
    pub instruction: InstructionContext,
    pub gt: Vec<(f64, f64)>,
    pub objects: Vec<Vec<FutureBox>>,
}

/// Frames of a data split with every field the designer needs, flat per field.
#[derive(Default)]
pub struct Data {
    pub ctx: Vec<FrameCtx>,
    pub fields: HashMap<String, Vec<f32>>,
    /// Expert waypoints (12 per frame), clearance targets from agents and from hazards.
    pub plan_gt: Vec<f32>,
    pub clear_agents: Vec<f32>,
    pub clear_hazards: Vec<f32>,
}

impl Data {
    pub fn len(&self) -> usize {
        self.ctx.len()
    }

    /// The frames `rows` of this data, in that order.
    pub fn subset(&self, rows: &[usize]) -> Data {
        let n = self.len().max(1);
        let pick = |v: &[f32]| -> Vec<f32> {
            let per = v.len() / n;
            rows.iter().flat_map(|&r| v[r * per..(r + 1) * per].iter().copied()).collect()
        };
        Data {
            ctx: rows.iter().map(|&r| self.ctx[r].clone()).collect(),
            fields: self.fields.iter().map(|(k, v)| (k.clone(), pick(v))).collect(),
            plan_gt: pick(&self.plan_gt),
            clear_agents: pick(&self.clear_agents),
            clear_hazards: pick(&self.clear_hazards),
        }
    }
    pub fn is_empty(&self) -> bool {
        self.ctx.is_empty()
    }
}

/// The stack's tools needed for some fields, imported, in dependency order.
pub struct Evaluator {
    tools: Vec<(usize, Model)>,
}

impl Evaluator {
    pub fn new(space: &DesignSpace, needed: &[String]) -> Result<Evaluator, DesignError> {
        let mut want: Vec<usize> = Vec::new();
        let mut frontier: Vec<String> = needed.to_vec();
        while let Some(f) = frontier.pop() {
            if let Some(ti) = space.tools.iter().position(|t| t.outputs.iter().any(|o| o.1 == f))
                && !want.contains(&ti)
            {
                want.push(ti);
                frontier.extend(space.tools[ti].inputs.iter().map(|i| i.1.clone()));
            }
        }
        // Dependency order: a tool after every producer of its inputs.
        let mut order: Vec<usize> = Vec::new();
        while order.len() < want.len() {
            let next = want.iter().copied().find(|&t| {
                !order.contains(&t)
                    && space.tools[t].inputs.iter().all(|i| {
                        space
                            .tools
                            .iter()
                            .position(|p| p.outputs.iter().any(|o| o.1 == i.1))
                            .is_none_or(|p| order.contains(&p) || !want.contains(&p))
                    })
            });
            order.push(next.ok_or_else(|| DesignError::Stack("the stack's tools form a cycle".into()))?);
        }
        let mut tools = Vec::new();
        for t in order {
            let (def, w) = drivingagent_nn::import_file(&space.tools[t].model_path)
                .map_err(|e| DesignError::Model(e.to_string()))?;
            tools.push((t, Model::new(def, &w)?));
        }
        Ok(Evaluator { tools })
    }

    /// Every field the evaluator's tools write, plus the stream fields they read, for `frames`.
    pub fn run(&self, space: &DesignSpace, frames: &[&Frame]) -> Result<HashMap<String, Vec<f32>>, DesignError> {
        let n = frames.len();
        let mut values: HashMap<String, Vec<f32>> = HashMap::new();
        for (ti, model) in &self.tools {
            let tool = &space.tools[*ti];
            let mut inputs = Vec::new();
            for ((_, field), (_, _, shape)) in tool.inputs.iter().zip(&model.def.inputs) {
                if !values.contains_key(field) {
                    let v = if space.stream.contains(field) {
                        let mut v = Vec::new();
                        for f in frames {
                            stream_field(field, f, &mut v).map_err(|e| DesignError::Stack(e.to_string()))?;
                        }
                        v
                    } else if tool.optional.contains(field) {
                        vec![0.0; n * sample_dims(shape).iter().product::<usize>()]
                    } else {
                        return Err(DesignError::Stack(format!(
                            "`{}` reads `{field}`, which nothing computes",
                            tool.name
                        )));
                    };
                    values.insert(field.clone(), v);
                }
                inputs.push(field.clone());
            }
            let args: Vec<&[f32]> = inputs.iter().map(|f| values[f].as_slice()).collect();
            let outs = model.run(n, &args)?;
            for ((_, field), v) in tool.outputs.iter().zip(outs) {
                values.insert(field.clone(), v);
            }
        }
        Ok(values)
    }
}

/// Render `scenes` ((scene id, spec)) and collect `fields` plus targets and context for every
/// frame with a full future.
pub fn collect(
    space: &DesignSpace,
    eval: &Evaluator,
    fields: &[String],
    scenes: &[(usize, SceneSpec)],
    bar: &indicatif::ProgressBar,
) -> Result<Data, DesignError> {
    let mut d = Data::default();
    for (id, spec) in scenes {
        let frames = scene_frames(spec);
        let full = |f: &Frame| f.gt.ego_future.len() == FUTURE_STEPS && f.gt.objects_future.len() == FUTURE_STEPS;
        let positions: Vec<usize> = (0..frames.len()).filter(|&k| full(&frames[k])).collect();
        let usable: Vec<&Frame> = positions.iter().map(|&k| &frames[k]).collect();
        let values = eval.run(space, &usable)?;
        for name in fields {
            let dst = d.fields.entry(name.clone()).or_default();
            match values.get(name) {
                Some(v) => dst.extend_from_slice(v),
                None if space.stream.contains(name) => {
                    for f in &usable {
                        stream_field(name, f, dst).map_err(|e| DesignError::Stack(e.to_string()))?;
                    }
                }
                None => return Err(DesignError::Stack(format!("no tool computes `{name}`"))),
            }
        }
        for (f, &k) in usable.iter().zip(&positions) {
            let t = f.gt.snapshot.t;
            let changed = spec.instructions.iter().skip(1).any(|(at, _)| t >= *at && t < at + 5.0);
            d.ctx.push(FrameCtx {
                scene: *id,
                hazard_visible: f.gt.hazard_visible,
                rules: RuleContext::of(spec, f),
                instruction_changed: changed,
                instruction: InstructionContext::of(spec, &frames, k),
                gt: f.gt.ego_future.clone(),
                objects: f.gt.objects_future.clone(),
            });
            d.plan_gt.extend(f.gt.ego_future.iter().flat_map(|&(x, y)| [x as f32, y as f32]));
            d.clear_agents.extend(clearance(f));
            d.clear_hazards.extend(clearance_for(f, |c| matches!(c, Class::Hazard(_))));
        }
        bar.inc(1);
    }
    Ok(d)
}

/// One frame's metrics for a plan.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct FrameMetrics {
    pub l2: f64,
    pub collision: f64,
    pub hazard_collision: f64,
    pub rule_violation: f64,
    /// 1 where the plan breaks the instruction in force ([`instruction_violated`]).
    pub instruction_violation: f64,
}

/// Per frame of `data`, the metrics of `plans` (one plan of [`PLAN_LEN`] values per frame).
pub fn metrics_of(plans: &[f32], data: &Data) -> Vec<FrameMetrics> {
    plans.chunks(PLAN_LEN).zip(&data.ctx).map(|(p, c)| frame_metrics(p, c)).collect()
}

pub fn frame_metrics(plan: &[f32], ctx: &FrameCtx) -> FrameMetrics {
    let p = drivingagent_stack::waypoints(plan);
    let (l2, collision) = score_frame(&p, &ctx.gt, &ctx.objects).map(|s| frame_vad(&s)).unwrap_or((0.0, 0.0));
    let hazard_collision = hazard_collisions(&p, &ctx.gt, &ctx.objects).map_or(0.0, |h| vad_avg(|t| h[t] as u8 as f64));
    let rule_violation = rule_violations(&p, &ctx.gt, &ctx.rules).map_or(0.0, |v| v.any() as u8 as f64);
    let instruction_violation = instruction_violated(&p, &ctx.gt, &ctx.instruction).map_or(0.0, |v| v as u8 as f64);
    FrameMetrics { l2, collision, hazard_collision, rule_violation, instruction_violation }
}
