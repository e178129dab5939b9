//! Step 6, staged training: the candidate attached to its host planner as one graph — the
//! adapter's nodes, then the host's own nodes (imported from its ONNX file) reading the
//! adapter's output instead of the field it rewrites — trained with the recipe's losses on the
//! world's train split with every host weight frozen. A **probe** (a short run on part of the
//! data) screens candidates: its loss must fall and stay finite. Those that pass get the full run.
//!
//! The external input is zeroed on one sample in seven: the scheduler may skip or not yet have
//! refreshed the external tool (the adapter then reads zeros), and the adapter must leave the
//! host's behaviour alone when it has nothing to say.

use std::path::Path;

use drivingagent_nn::train::{Dataset, Loss, Target, TrainConfig, TrainReport, train_cached_frozen};
use drivingagent_nn::{ModelDef, Weights};
use drivingagent_stack::{CLEARANCE_AGENTS, CLEARANCE_LEN, CLEARANCE_MARGIN, PLAN_LEN};
use drivingagent_world::frame::FUTURE_STEPS;
use drivingagent_world::metrics::EGO_SHIFT;

use crate::DesignError;
use crate::eval::{Data, Model};
use crate::gap::targeted;
use crate::generate::Candidate;
use crate::recipe::{LossTerm, Recipe};
use crate::space::DesignSpace;

/// The candidate and its host as one trainable graph.
pub struct Composite {
    pub def: ModelDef,
    pub init: Weights,
    /// Parameter-name prefixes of the host (frozen).
    pub frozen: Vec<String>,
    /// Per graph input: (cache field, whether it is the external input).
    pub fields: Vec<(String, bool)>,
}

/// A host planner read back from its ONNX file, once per design run (every candidate of a gap
/// attaches to the same host).
pub struct Host {
    pub tool: String,
    pub def: ModelDef,
    pub weights: Weights,
}

impl Host {
    pub fn import(space: &DesignSpace, tool: &str) -> Result<Host, DesignError> {
        let t = space.tool(tool).ok_or_else(|| DesignError::Stack(format!("no host `{tool}`")))?;
        let (def, weights) =
            drivingagent_nn::import_file(&t.model_path).map_err(|e| DesignError::Model(e.to_string()))?;
        Ok(Host { tool: tool.to_string(), def, weights })
    }
}

pub fn composite(space: &DesignSpace, c: &Candidate, h: &Host) -> Result<Composite, DesignError> {
    if c.spec.host_tool != h.tool {
        return Err(DesignError::Stack(format!(
            "candidate `{}` attaches to `{}`, not to the host `{}`",
            c.spec.name, c.spec.host_tool, h.tool
        )));
    }
    let host =
        space.tool(&c.spec.host_tool).ok_or_else(|| DesignError::Stack(format!("no host `{}`", c.spec.host_tool)))?;
    let (hdef, hw) = (&h.def, &h.weights);
    let rewritten = host
        .inputs
        .iter()
        .find(|i| i.1 == c.spec.rewrites)
        .map(|i| i.0.clone())
        .ok_or_else(|| DesignError::Stack(format!("`{}` does not read `{}`", host.name, c.spec.rewrites)))?;
    let out = c.spec.output.field.clone();
    let mut nodes = c.module.nodes.clone();
    for n in &hdef.nodes {
        if n.name.starts_with("adapter.") {
            return Err(DesignError::Stack(format!(
                "host `{}` has a node named `{}`, which clashes with the adapter's",
                host.name, n.name
            )));
        }
        let mut n = n.clone();
        for i in n.inputs.iter_mut() {
            if *i == rewritten {
                *i = out.clone();
            }
        }
        nodes.push(n);
    }
    let ext: Vec<&str> = c.spec.optional_inputs.iter().map(|f| f.field.as_str()).collect();
    let mut inputs = c.module.inputs.clone();
    let mut fields: Vec<(String, bool)> = inputs.iter().map(|i| (i.0.clone(), ext.contains(&i.0.as_str()))).collect();
    for (t, (name, d, s)) in host.inputs.iter().zip(&hdef.inputs) {
        if name != &rewritten {
            inputs.push((name.clone(), *d, s.clone()));
            fields.push((t.1.clone(), false));
        }
    }
    let def = ModelDef {
        name: format!("{}+{}", c.spec.name, host.name),
        inputs,
        nodes,
        outputs: vec![hdef.outputs[0].clone()],
    };
    let mut init = c.init.clone();
    init.extend(hw.iter().map(|(k, v)| (k.clone(), v.clone())));
    let frozen = hdef.nodes.iter().map(|n| format!("{}.", n.name)).collect();
    Ok(Composite { def, init, frozen, fields })
}

/// The training set of a composite from `data`, rows `rows`.
pub fn dataset(comp: &Composite, data: &Data, recipe: &Recipe, rows: &[usize], dropout: bool) -> Dataset {
    let take = |v: &[f32], per: usize| -> Vec<f32> {
        rows.iter().flat_map(|&r| v[r * per..(r + 1) * per].iter().copied()).collect()
    };
    let inputs = comp
        .def
        .inputs
        .iter()
        .zip(&comp.fields)
        .map(|((_, _, shape), (field, external))| {
            let dims = crate::space::sample_dims(shape);
            let per: usize = dims.iter().product();
            let mut v = take(&data.fields[field], per);
            if dropout && *external {
                for (k, &r) in rows.iter().enumerate() {
                    if r % 7 == 3 {
                        v[k * per..(k + 1) * per].iter_mut().for_each(|x| *x = 0.0);
                    }
                }
            }
            (dims, v)
        })
        .collect();
    let clearance = Loss::Clearance { steps: FUTURE_STEPS, ego_shift: EGO_SHIFT as f32, margin: CLEARANCE_MARGIN };
    debug_assert_eq!(CLEARANCE_LEN, CLEARANCE_AGENTS * FUTURE_STEPS * 5);
    let targets = recipe
        .losses
        .iter()
        .map(|&(term, weight)| match term {
            LossTerm::Imitation => {
                Target { output: 0, dims: vec![PLAN_LEN], data: take(&data.plan_gt, PLAN_LEN), weight, loss: Loss::Mse }
            }
            LossTerm::AgentClearance => Target {
                output: 0,
                dims: vec![CLEARANCE_LEN],
                data: take(&data.clear_agents, CLEARANCE_LEN),
                weight,
                loss: clearance,
            },
            LossTerm::HazardClearance => Target {
                output: 0,
                dims: vec![CLEARANCE_LEN],
                data: take(&data.clear_hazards, CLEARANCE_LEN),
                weight,
                loss: clearance,
            },
        })
        .collect();
    let weights = rows
        .iter()
        .map(|&r| if targeted(recipe.targeted, &data.ctx[r]) { recipe.targeted_weight } else { 1.0 })
        .collect();
    Dataset { inputs, targets, weights }
}

/// Train a stage; `Err` with the reason where the loss diverged or did not fall.
pub fn stage(
    comp: &Composite,
    data: &Dataset,
    cfg: &TrainConfig,
    cache: &Path,
) -> Result<(Weights, Option<TrainReport>), DesignError> {
    let (w, report, _) = train_cached_frozen(&comp.def, &comp.init, data, cfg, cache, &comp.frozen)
        .map_err(|e| DesignError::Model(e.to_string()))?;
    Ok((w, report))
}

/// The probe: a short run, never cached (it is cheap, and its report is what screens the
/// candidate, so a resumed run must see it again). Returns the probe's weights too, for its
/// quality check on a held-back slice.
pub fn probe(comp: &Composite, data: &Dataset, cfg: &TrainConfig) -> Result<(Weights, TrainReport), DesignError> {
    let e = |e: drivingagent_nn::NnError| DesignError::Model(e.to_string());
    let mut m = drivingagent_nn::train::Trainable::new(comp.def.clone(), &comp.init).map_err(e)?;
    for p in &comp.frozen {
        m.freeze(p);
    }
    let report = drivingagent_nn::train::train(&mut m, data, cfg).map_err(e)?;
    Ok((m.weights().map_err(e)?, report))
}

/// The composite's plans (12 values per frame) on `data`'s frames, the external input as given.
pub fn plans(comp: &Composite, weights: &Weights, data: &Data) -> Result<Vec<f32>, DesignError> {
    let model = Model::new(comp.def.clone(), weights)?;
    run_chunks(&model, data, &comp.fields.iter().map(|f| f.0.clone()).collect::<Vec<_>>())
}

/// Run a model over every frame of `data` in chunks, its inputs read from `fields`.
pub fn run_chunks(model: &Model, data: &Data, fields: &[String]) -> Result<Vec<f32>, DesignError> {
    let mut out = Vec::new();
    let n = data.len();
    let pers: Vec<usize> = model.def.inputs.iter().map(|(_, _, s)| s.elements_with(1) as usize).collect();
    let mut start = 0;
    while start < n {
        let end = (start + 512).min(n);
        let args: Vec<&[f32]> =
            fields.iter().zip(&pers).map(|(f, &per)| &data.fields[f][start * per..end * per]).collect();
        out.extend(model.run(end - start, &args)?.remove(0));
        start = end;
    }
    Ok(out)
}
