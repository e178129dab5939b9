//! The reference agent-tool stacks, scaled to a CPU.
//!
//! **Stack A, dense** (HENet++-like): backbone → detection, occupancy (the expensive one) →
//! planner. **Stack B, light** (DiffusionDrive-like): backbone → perception → planner. Each
//! stack is defined, and trained, as one graph whose node names carry the tool they belong to;
//! splitting the graph at its attachment points (`post_backbone`, `pre_planning`) gives one
//! ONNX model per tool with exactly the trained weights, so the planners are white-box: a
//! module can read or rewrite what crosses an attachment point.
//!
//! Training data comes from the world's `train` split; evaluation from `val`.

pub mod externals;
pub mod recovery;
pub mod reference;

use drivingagent_nn::train::{Dataset, Loss, Target};
use drivingagent_nn::{ModelDef, NodeDef, Op, Weights};
use drivingagent_schemas::{DType, Dim, Shape};
use drivingagent_world::frame::{BEV_CHANNELS, BEV_SIZE, FUTURE_STEPS, Frame, FutureBox};
use drivingagent_world::metrics::EGO_SHIFT;
use drivingagent_world::sim::{Class, EGO_LENGTH, EGO_WIDTH};

/// Cells per side of the coarse detection / occupancy grids (4 m cells over ±32 m).
pub const GRID: usize = 16;
pub const DET_LEN: usize = 2 * GRID * GRID;
pub const OCC_LEN: usize = FUTURE_STEPS * GRID * GRID;
pub const PLAN_LEN: usize = 2 * FUTURE_STEPS;

/// A planner's flat output (x, y, x, y, …) as waypoints.
pub fn waypoints(plan: &[f32]) -> Vec<(f64, f64)> {
    plan.chunks(2).map(|c| (c[0] as f64, c[1] as f64)).collect()
}
/// The long-tail proposer's output: [hazard in view, 16 × 16 hazard grid].
pub const PROPOSAL_LEN: usize = 1 + GRID * GRID;

fn b() -> Dim {
    Dim::Symbol("B".into())
}

fn sh(dims: &[u64]) -> Shape {
    let mut v = vec![b()];
    v.extend(dims.iter().map(|&d| Dim::Fixed(d)));
    Shape(v)
}

fn node(name: &str, op: Op, inputs: &[&str], output: &str) -> NodeDef {
    NodeDef { name: name.into(), op, inputs: inputs.iter().map(|s| s.to_string()).collect(), output: output.into() }
}

/// One tool of a stack: its name, the node-name prefix of its part of the graph, its inputs
/// and outputs (tensor names of the combined graph).
#[derive(Clone, Debug)]
pub struct ToolPart {
    pub tool: &'static str,
    pub prefix: &'static str,
    pub inputs: Vec<(&'static str, DType, Shape)>,
    pub outputs: Vec<(&'static str, DType, Shape)>,
}

/// A stack: the combined training graph and how it splits into tools.
#[derive(Clone, Debug)]
pub struct StackDef {
    pub name: &'static str,
    pub graph: ModelDef,
    pub parts: Vec<ToolPart>,
    /// Which graph outputs are supervised, and how strongly: (output index, target kind, weight).
    pub targets: Vec<(usize, TargetKind, f32)>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TargetKind {
    Plan,
    Detection,
    Occupancy,
    Proposal,
    /// The long-tail segmenter's 32 × 32 hazard mask.
    Mask,
    /// The planned path's clearance from the other vehicles and pedestrians
    /// ([`Loss::Clearance`] over the [`CLEARANCE_AGENTS`] agents nearest the expert's path).
    Clearance,
}

/// Agents per frame in the clearance target.
pub const CLEARANCE_AGENTS: usize = 8;
/// Clearance margin: the loss is zero beyond `MARGIN` × the contact distance.
pub const CLEARANCE_MARGIN: f32 = 1.25;
/// The planners' clearance loss weight beside the imitation loss (weight 1). With the
/// imitation loss alone the planners learn the expert's average behaviour, which rarely comes
/// near an agent, so the few frames where it matters weigh almost nothing. Trials with
/// `examples/gradient.rs` (600 scenes, 1000 steps; val L2 in m / collision in %): weight 0:
/// A 0.734 / 1.0, B 0.748 / 1.0; weight 3: A 0.735 / 0.7, B 0.752 / 0.7; weight 10: A 0.726 /
/// 0.5, B 0.782 / 0.6 — the light stack, which cannot see where the agents are as well, pays
/// for the same care with accuracy.
pub const CLEARANCE_WEIGHT: f32 = 10.0;
pub const CLEARANCE_LEN: usize = CLEARANCE_AGENTS * FUTURE_STEPS * 5;

fn bev_shape() -> Shape {
    sh(&[BEV_CHANNELS as u64, BEV_SIZE as u64, BEV_SIZE as u64])
}

/// The open-set view's shape: one channel over the BEV's extent.
pub fn open_view_shape() -> Shape {
    sh(&[1, BEV_SIZE as u64, BEV_SIZE as u64])
}

/// Stack A, dense: an 8× pooled backbone (the cheap per-frame summary), a detection head on its
/// feature, an occupancy head that reads the BEV at 2 m resolution through a wide layer and
/// forecasts 6 future occupancy grids (the expensive tool: the only one that sees the scene at
/// that resolution, so what it adds the planner cannot get elsewhere), and a planner reading
/// everything.
pub fn stack_a() -> StackDef {
    let feat = 128u64;
    let graph = ModelDef {
        name: "stack-a".into(),
        inputs: vec![
            ("bev".into(), DType::F32, bev_shape()),
            ("command".into(), DType::F32, sh(&[3])),
            ("speed".into(), DType::F32, sh(&[1])),
        ],
        nodes: vec![
            node("backbone.pool", Op::AvgPool { k: 8 }, &["bev"], "backbone/pooled"),
            node("backbone.flat", Op::Flatten { axis: 1 }, &["backbone/pooled"], "backbone/flat"),
            node(
                "backbone.fc",
                Op::Linear { in_features: 512, out_features: feat as usize },
                &["backbone/flat"],
                "backbone/h",
            ),
            node("backbone.act", Op::Relu, &["backbone/h"], "bev_feat"),
            node(
                "detection.fc1",
                Op::Linear { in_features: feat as usize, out_features: 768 },
                &["bev_feat"],
                "detection/h",
            ),
            node("detection.act", Op::Relu, &["detection/h"], "detection/a"),
            node(
                "detection.fc2",
                Op::Linear { in_features: 768, out_features: DET_LEN },
                &["detection/a"],
                "detection/logits",
            ),
            node("detection.sig", Op::Sigmoid, &["detection/logits"], "det_grid"),
            node("occupancy.pool", Op::AvgPool { k: 2 }, &["bev"], "occupancy/pooled"),
            node("occupancy.flat", Op::Flatten { axis: 1 }, &["occupancy/pooled"], "occupancy/flat"),
            node(
                "occupancy.fc1",
                Op::Linear { in_features: 8192, out_features: 256 },
                &["occupancy/flat"],
                "occupancy/h",
            ),
            node("occupancy.act", Op::Relu, &["occupancy/h"], "occupancy/a"),
            node(
                "occupancy.fc2",
                Op::Linear { in_features: 256, out_features: OCC_LEN },
                &["occupancy/a"],
                "occupancy/logits",
            ),
            node("occupancy.sig", Op::Sigmoid, &["occupancy/logits"], "occ_grid"),
            node(
                "planner.cat",
                Op::Concat { axis: 1 },
                &["bev_feat", "det_grid", "occ_grid", "command", "speed"],
                "plan_queries",
            ),
            node(
                "planner.fc1",
                Op::Linear { in_features: feat as usize + DET_LEN + OCC_LEN + 4, out_features: 96 },
                &["plan_queries"],
                "planner/h",
            ),
            node("planner.act", Op::Relu, &["planner/h"], "planner/a"),
            node(
                "planner.fc2",
                Op::Linear { in_features: 96, out_features: PLAN_LEN },
                &["planner/a"],
                "planner/residual",
            ),
            // A linear path from the speed can represent constant-velocity extrapolation; the
            // network learns the correction on top of it.
            node("planner.kin", Op::Linear { in_features: 1, out_features: PLAN_LEN }, &["speed"], "planner/kinematic"),
            node("planner.sum", Op::Add, &["planner/residual", "planner/kinematic"], "trajectory"),
        ],
        outputs: vec![
            ("trajectory".into(), DType::F32, sh(&[PLAN_LEN as u64])),
            ("det_grid".into(), DType::F32, sh(&[DET_LEN as u64])),
            ("occ_grid".into(), DType::F32, sh(&[OCC_LEN as u64])),
        ],
    };
    StackDef {
        name: "stack-a",
        graph,
        parts: vec![
            ToolPart {
                tool: "henet-backbone",
                prefix: "backbone.",
                inputs: vec![("bev", DType::F32, bev_shape())],
                outputs: vec![("bev_feat", DType::F32, sh(&[feat]))],
            },
            ToolPart {
                tool: "henet-detection",
                prefix: "detection.",
                inputs: vec![("bev_feat", DType::F32, sh(&[feat]))],
                outputs: vec![("det_grid", DType::F32, sh(&[DET_LEN as u64]))],
            },
            ToolPart {
                tool: "henet-occupancy",
                prefix: "occupancy.",
                inputs: vec![("bev", DType::F32, bev_shape())],
                outputs: vec![("occ_grid", DType::F32, sh(&[OCC_LEN as u64]))],
            },
            ToolPart {
                tool: "henet-planner",
                prefix: "planner.",
                inputs: vec![
                    ("bev_feat", DType::F32, sh(&[feat])),
                    ("det_grid", DType::F32, sh(&[DET_LEN as u64])),
                    ("occ_grid", DType::F32, sh(&[OCC_LEN as u64])),
                    ("command", DType::F32, sh(&[3])),
                    ("speed", DType::F32, sh(&[1])),
                ],
                outputs: vec![("trajectory", DType::F32, sh(&[PLAN_LEN as u64]))],
            },
        ],
        targets: vec![
            (0, TargetKind::Plan, 1.0),
            (0, TargetKind::Clearance, CLEARANCE_WEIGHT),
            (1, TargetKind::Detection, 5.0),
            (2, TargetKind::Occupancy, 5.0),
        ],
    }
}

/// Stack B, light: an 8× pooled backbone, a small perception head, a small planner.
pub fn stack_b() -> StackDef {
    let feat = 64u64;
    let graph = ModelDef {
        name: "stack-b".into(),
        inputs: vec![
            ("bev".into(), DType::F32, bev_shape()),
            ("command".into(), DType::F32, sh(&[3])),
            ("speed".into(), DType::F32, sh(&[1])),
        ],
        nodes: vec![
            node("backbone.pool", Op::AvgPool { k: 8 }, &["bev"], "backbone/pooled"),
            node("backbone.flat", Op::Flatten { axis: 1 }, &["backbone/pooled"], "backbone/flat"),
            node(
                "backbone.fc",
                Op::Linear { in_features: 512, out_features: feat as usize },
                &["backbone/flat"],
                "backbone/h",
            ),
            node("backbone.act", Op::Relu, &["backbone/h"], "bev_feat"),
            node(
                "perception.fc1",
                Op::Linear { in_features: feat as usize, out_features: 128 },
                &["bev_feat"],
                "perception/h",
            ),
            node("perception.act", Op::Relu, &["perception/h"], "perception/a"),
            node(
                "perception.fc2",
                Op::Linear { in_features: 128, out_features: DET_LEN },
                &["perception/a"],
                "perception/logits",
            ),
            node("perception.sig", Op::Sigmoid, &["perception/logits"], "det_grid"),
            node("planner.cat", Op::Concat { axis: 1 }, &["bev_feat", "det_grid", "command", "speed"], "plan_queries"),
            node(
                "planner.fc1",
                Op::Linear { in_features: feat as usize + DET_LEN + 4, out_features: 64 },
                &["plan_queries"],
                "planner/h",
            ),
            node("planner.act", Op::Relu, &["planner/h"], "planner/a"),
            node(
                "planner.fc2",
                Op::Linear { in_features: 64, out_features: PLAN_LEN },
                &["planner/a"],
                "planner/residual",
            ),
            node("planner.kin", Op::Linear { in_features: 1, out_features: PLAN_LEN }, &["speed"], "planner/kinematic"),
            node("planner.sum", Op::Add, &["planner/residual", "planner/kinematic"], "trajectory"),
        ],
        outputs: vec![
            ("trajectory".into(), DType::F32, sh(&[PLAN_LEN as u64])),
            ("det_grid".into(), DType::F32, sh(&[DET_LEN as u64])),
        ],
    };
    StackDef {
        name: "stack-b",
        graph,
        parts: vec![
            ToolPart {
                tool: "diffdrive-backbone",
                prefix: "backbone.",
                inputs: vec![("bev", DType::F32, bev_shape())],
                outputs: vec![("bev_feat", DType::F32, sh(&[feat]))],
            },
            ToolPart {
                tool: "diffdrive-perception",
                prefix: "perception.",
                inputs: vec![("bev_feat", DType::F32, sh(&[feat]))],
                outputs: vec![("det_grid", DType::F32, sh(&[DET_LEN as u64]))],
            },
            ToolPart {
                tool: "diffdrive-planner",
                prefix: "planner.",
                inputs: vec![
                    ("bev_feat", DType::F32, sh(&[feat])),
                    ("det_grid", DType::F32, sh(&[DET_LEN as u64])),
                    ("command", DType::F32, sh(&[3])),
                    ("speed", DType::F32, sh(&[1])),
                ],
                outputs: vec![("trajectory", DType::F32, sh(&[PLAN_LEN as u64]))],
            },
        ],
        targets: vec![
            (0, TargetKind::Plan, 1.0),
            (0, TargetKind::Clearance, CLEARANCE_WEIGHT),
            (1, TargetKind::Detection, 5.0),
        ],
    }
}

/// The long-tail proposer (the VLM's role, scaled to a CPU): is there something unusual in
/// view, and where. It reads the open-set view (`open_view`: the long-tail hazards, which the
/// closed-set BEV does not hold) at 2 m resolution through a wide layer.
/// An external component: no planner of the base stack reads it (the design agent's adapters
/// connect it).
pub fn longtail() -> StackDef {
    let graph = ModelDef {
        name: "longtail".into(),
        inputs: vec![("open_view".into(), DType::F32, open_view_shape())],
        nodes: vec![
            node("proposer.pool", Op::AvgPool { k: 2 }, &["open_view"], "proposer/pooled"),
            node("proposer.flat", Op::Flatten { axis: 1 }, &["proposer/pooled"], "proposer/flat"),
            node("proposer.fc1", Op::Linear { in_features: 1024, out_features: 256 }, &["proposer/flat"], "proposer/h"),
            node("proposer.act", Op::Relu, &["proposer/h"], "proposer/a"),
            node(
                "proposer.fc2",
                Op::Linear { in_features: 256, out_features: PROPOSAL_LEN },
                &["proposer/a"],
                "proposer/logits",
            ),
            node("proposer.sig", Op::Sigmoid, &["proposer/logits"], "proposal"),
        ],
        outputs: vec![("proposal".into(), DType::F32, sh(&[PROPOSAL_LEN as u64]))],
    };
    StackDef {
        name: "longtail",
        graph,
        parts: vec![ToolPart {
            tool: "longtail-proposer",
            prefix: "proposer.",
            inputs: vec![("open_view", DType::F32, open_view_shape())],
            outputs: vec![("proposal", DType::F32, sh(&[PROPOSAL_LEN as u64]))],
        }],
        targets: vec![(0, TargetKind::Proposal, 1.0)],
    }
}

/// Coarse grid of long-tail hazards (ego frame), like [`coarse_grid`] for the closed set.
pub fn hazard_grid(boxes: &[FutureBox], out: &mut [f32]) {
    rasterize(boxes.iter().filter(|b| matches!(b.class, Class::Hazard(_))), 4, out);
}

/// Mark the cells of a square grid over ±32 m (ego frame) that any box covers: cells of
/// `cell_m` metres, a cell is hit when any of its `cell_m × cell_m` sample points (1 m apart,
/// 0.5 m in from its corner) lies in a box. `out` holds `(64 / cell_m)²` cells, row-major.
pub fn rasterize<'a>(boxes: impl Iterator<Item = &'a FutureBox>, cell_m: usize, out: &mut [f32]) {
    let side = 64 / cell_m;
    for bx in boxes {
        for r in 0..side {
            for c in 0..side {
                let hit = (0..cell_m * cell_m).any(|k| {
                    let x = -32.0 + (r * cell_m) as f64 + 0.5 + (k / cell_m) as f64;
                    let y = -32.0 + (c * cell_m) as f64 + 0.5 + (k % cell_m) as f64;
                    bx.bbox.contains(x, y)
                });
                if hit {
                    out[r * side + c] = 1.0;
                }
            }
        }
    }
}

impl StackDef {
    /// Initial weights: random, except that a planner starts as constant-velocity extrapolation
    /// (its kinematic path maps the speed to `0.5 s × step` ahead, straight on) with a residual
    /// a tenth of the random size. Training then spends its steps on what the scene adds to
    /// that, not on rediscovering `x = v·t`.
    pub fn init_weights(&self, seed: u64) -> Weights {
        let mut w = self.graph.init_weights(seed);
        if let Some(kin) = w.get_mut("planner.kin.weight") {
            for (i, v) in kin.iter_mut().enumerate() {
                *v = if i % 2 == 0 { 0.5 * (i / 2 + 1) as f32 } else { 0.0 };
            }
            w.get_mut("planner.kin.bias").into_iter().flatten().for_each(|b| *b = 0.0);
            for name in ["planner.fc2.weight", "planner.fc2.bias"] {
                w.get_mut(name).into_iter().flatten().for_each(|x| *x *= 0.1);
            }
        }
        w
    }

    /// Train the stack's graph from [`StackDef::init_weights`], or load it from the cache.
    pub fn train_cached(
        &self,
        data: &Dataset,
        cfg: &drivingagent_nn::train::TrainConfig,
        cache: &std::path::Path,
    ) -> Result<(Weights, Option<drivingagent_nn::train::TrainReport>, std::path::PathBuf), drivingagent_nn::NnError>
    {
        drivingagent_nn::train::train_cached_from(&self.graph, &self.init_weights(cfg.seed), data, cfg, cache)
    }

    /// A planner stack: its graph's trajectory is supervised by the expert's.
    pub fn is_planner(&self) -> bool {
        self.targets.iter().any(|t| t.1 == TargetKind::Plan)
    }

    /// The model of one tool: its part of the graph, with the graph's weights.
    pub fn tool_model(&self, part: &ToolPart, weights: &Weights) -> (ModelDef, Weights) {
        let def = ModelDef {
            name: part.tool.into(),
            inputs: part.inputs.iter().map(|(n, d, s)| (n.to_string(), *d, s.clone())).collect(),
            nodes: self.graph.nodes.iter().filter(|n| n.name.starts_with(part.prefix)).cloned().collect(),
            outputs: part.outputs.iter().map(|(n, d, s)| (n.to_string(), *d, s.clone())).collect(),
        };
        let w =
            weights.iter().filter(|(k, _)| k.starts_with(part.prefix)).map(|(k, v)| (k.clone(), v.clone())).collect();
        (def, w)
    }
}

/// Coarse occupancy of vehicle and pedestrian boxes (ego frame) on a 16 × 16 grid of 4 m cells:
/// a cell is occupied when any of its 4 × 4 sample points lies in a box.
pub fn coarse_grid(boxes: &[FutureBox], class: Option<Class>, out: &mut [f32]) {
    let selected = boxes
        .iter()
        .filter(|b| matches!(b.class, Class::Vehicle | Class::Pedestrian))
        .filter(|b| class.is_none_or(|c| c == b.class));
    rasterize(selected, 4, out);
}

/// The stream fields a world frame offers, by the tensor names a stack's tools read them as.
pub const FRAME_FIELDS: [&str; 6] = ["bev", "open_view", "command", "speed", "instruction", "instruction_bow"];

/// A stack reads a stream field that a world frame does not offer.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "the stream has no field `{0}` (a world frame offers bev, open_view, command, speed, instruction, instruction_bow)"
)]
pub struct UnknownField(pub String);

/// Append stream field `name` of frame `f` to `out`: the one mapping from a world frame to
/// the tensors a stack reads, used to build training sets ([`dataset`]) and to run a stack
/// (the runner). `bev` is the 8 × 64 × 64 closed-set raster; `open_view` the 1 × 64 × 64
/// open-set view with the long-tail hazards ([`drivingagent_world::frame::open_view`]); `command` the one-hot of
/// [left, straight, right]; `speed` m/s, unscaled (so the planner's kinematic path needs
/// weights of order 0.5 s × step); `instruction` the token ids as f32;
/// `instruction_bow` their bag of words ([`externals::BOW_LEN`] values).
pub fn stream_field(name: &str, f: &Frame, out: &mut Vec<f32>) -> Result<(), UnknownField> {
    match name {
        "bev" => out.extend_from_slice(&f.bev),
        "open_view" => out.extend(drivingagent_world::frame::open_view(f)),
        "command" => {
            let mut cmd = [0.0; 3];
            cmd[f.command.index()] = 1.0;
            out.extend_from_slice(&cmd);
        }
        "speed" => out.push(f.ego_speed),
        "instruction" => out.extend(f.instruction.iter().map(|&t| t as f32)),
        "instruction_bow" => {
            let start = out.len();
            out.resize(start + externals::BOW_LEN, 0.0);
            externals::bag_of_words(&f.instruction, &mut out[start..]);
        }
        other => return Err(UnknownField(other.to_string())),
    }
    Ok(())
}

/// Stream field `name` of frame `f` as a new vector (see [`stream_field`]).
pub fn stream_field_vec(name: &str, f: &Frame) -> Result<Vec<f32>, UnknownField> {
    let mut v = Vec::new();
    stream_field(name, f, &mut v)?;
    Ok(v)
}

/// The clearance target of a frame (see [`Loss::Clearance`]): per agent and future step its
/// centre and the contact half-distances along x and y (ego and agent box, the agent's extent
/// taken along the axes from its heading), for the [`CLEARANCE_AGENTS`] vehicles and pedestrians
/// that come nearest the expert's path. An agent-step is invalid (weight 0) where the agent is
/// absent or where the expert itself comes within the margin: the loss asks for no more care
/// than the expert took. Padding records are far away and invalid.
pub fn clearance(f: &Frame) -> Vec<f32> {
    clearance_for(f, |c| matches!(c, Class::Vehicle | Class::Pedestrian))
}

/// [`clearance`] from the objects whose class `keep` selects (the design agent's long-tail
/// recipe asks for clearance from hazards).
pub fn clearance_for(f: &Frame, keep: impl Fn(Class) -> bool) -> Vec<f32> {
    /// An agent at one step: centre x, y and contact half-distances along x, y.
    type Contact = (f64, f64, f64, f64);
    let gt = &f.gt.ego_future;
    // (id, per step: where present)
    let mut agents: Vec<(u32, [Option<Contact>; FUTURE_STEPS])> = Vec::new();
    for (t, step) in f.gt.objects_future.iter().enumerate().take(FUTURE_STEPS) {
        for b in step.iter().filter(|b| keep(b.class)) {
            let (c, s) = (b.bbox.yaw.cos().abs(), b.bbox.yaw.sin().abs());
            let hx = (EGO_LENGTH + c * b.bbox.length + s * b.bbox.width) / 2.0;
            let hy = (EGO_WIDTH + s * b.bbox.length + c * b.bbox.width) / 2.0;
            let i = match agents.iter().position(|(id, _)| *id == b.id) {
                Some(i) => i,
                None => {
                    agents.push((b.id, [None; FUTURE_STEPS]));
                    agents.len() - 1
                }
            };
            agents[i].1[t] = Some((b.bbox.x, b.bbox.y, hx, hy));
        }
    }
    let dist = |t: usize, (x, y, hx, hy): Contact| {
        let (ex, ey) = (gt[t].0 + EGO_SHIFT, gt[t].1);
        ((ex - x) / hx).hypot((ey - y) / hy)
    };
    let nearest = |a: &[Option<Contact>; FUTURE_STEPS]| {
        (0..FUTURE_STEPS.min(gt.len())).filter_map(|t| a[t].map(|r| dist(t, r))).fold(f64::MAX, f64::min)
    };
    agents.sort_by(|a, b| nearest(&a.1).total_cmp(&nearest(&b.1)));
    let mut out = Vec::with_capacity(CLEARANCE_LEN);
    for k in 0..CLEARANCE_AGENTS {
        for t in 0..FUTURE_STEPS {
            match agents.get(k).and_then(|a| a.1[t]) {
                Some(r) if t < gt.len() && dist(t, r) >= CLEARANCE_MARGIN as f64 => {
                    out.extend_from_slice(&[r.0 as f32, r.1 as f32, r.2 as f32, r.3 as f32, 1.0]);
                }
                _ => out.extend_from_slice(&[1e3, 1e3, 1.0, 1.0, 0.0]),
            }
        }
    }
    out
}

/// A frame has the 6 future steps a training sample needs (the last frames of a scene do not).
pub fn has_future(f: &Frame) -> bool {
    f.gt.ego_future.len() == FUTURE_STEPS && f.gt.objects_future.len() == FUTURE_STEPS
}

/// A stack's training set from frames with 6 future steps.
pub fn dataset(stack: &StackDef, frames: &[Frame]) -> Dataset {
    dataset_from(stack, frames)
}

/// [`dataset`] from frames held anywhere (the expert's frames and DAgger's rollouts).
pub fn dataset_from<'f>(stack: &StackDef, frames: impl IntoIterator<Item = &'f Frame>) -> Dataset {
    let usable: Vec<&Frame> = frames.into_iter().filter(|f| has_future(f)).collect();
    let (mut bev, mut open, mut cmd, mut speed) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let (mut plan, mut det, mut occ, mut prop, mut mask) = (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut clear = Vec::new();
    for f in &usable {
        for (name, buf) in [("bev", &mut bev), ("open_view", &mut open), ("command", &mut cmd), ("speed", &mut speed)] {
            stream_field(name, f, buf).expect("a world frame offers bev, open_view, command and speed");
        }
        for (x, y) in &f.gt.ego_future {
            plan.push(*x as f32);
            plan.push(*y as f32);
        }
        let now: Vec<FutureBox> =
            f.gt.snapshot
                .objects
                .iter()
                .map(|o| FutureBox { id: o.id, class: o.class, bbox: o.bbox.in_frame(&f.gt.snapshot.ego) })
                .collect();
        let mut d = vec![0.0f32; DET_LEN];
        coarse_grid(&now, Some(Class::Vehicle), &mut d[..GRID * GRID]);
        coarse_grid(&now, Some(Class::Pedestrian), &mut d[GRID * GRID..]);
        det.extend_from_slice(&d);
        let mut p = vec![0.0f32; PROPOSAL_LEN];
        p[0] = f.gt.hazard_visible as u8 as f32;
        hazard_grid(&now, &mut p[1..]);
        prop.extend_from_slice(&p);
        let mut m = vec![0.0f32; externals::MASK_LEN];
        externals::hazard_mask(&now, &mut m);
        mask.extend_from_slice(&m);
        let mut o = vec![0.0f32; OCC_LEN];
        for (t, step) in f.gt.objects_future.iter().enumerate() {
            coarse_grid(step, None, &mut o[t * GRID * GRID..(t + 1) * GRID * GRID]);
        }
        occ.extend_from_slice(&o);
        clear.extend_from_slice(&clearance(f));
    }
    let targets = stack
        .targets
        .iter()
        .map(|&(output, kind, weight)| {
            let mse = |len: usize, data: &Vec<f32>| (vec![len], data.clone(), Loss::Mse);
            let (dims, data, loss) = match kind {
                TargetKind::Plan => mse(PLAN_LEN, &plan),
                TargetKind::Detection => mse(DET_LEN, &det),
                TargetKind::Occupancy => mse(OCC_LEN, &occ),
                TargetKind::Proposal => mse(PROPOSAL_LEN, &prop),
                TargetKind::Mask => mse(externals::MASK_LEN, &mask),
                TargetKind::Clearance => (
                    vec![CLEARANCE_LEN],
                    clear.clone(),
                    Loss::Clearance { steps: FUTURE_STEPS, ego_shift: EGO_SHIFT as f32, margin: CLEARANCE_MARGIN },
                ),
            };
            Target { output, dims, data, weight, loss }
        })
        .collect();
    // The segmenter is trained on the ground-truth proposal (what a perfect proposer says).
    let mut available = vec![
        ("bev", (vec![BEV_CHANNELS, BEV_SIZE, BEV_SIZE], bev)),
        ("open_view", (vec![1, BEV_SIZE, BEV_SIZE], open)),
        ("command", (vec![3], cmd)),
        ("speed", (vec![1], speed)),
        ("proposal", (vec![PROPOSAL_LEN], prop)),
    ];
    let inputs = stack
        .graph
        .inputs
        .iter()
        .map(|(name, _, _)| {
            let i = available.iter().position(|(n, _)| n == name).expect("stack inputs are stream fields");
            available.swap_remove(i).1
        })
        .collect();
    // Hazards are rare (a few % of frames): weigh them up where they are the target.
    let weights = if stack.targets.iter().any(|t| matches!(t.1, TargetKind::Proposal | TargetKind::Mask)) {
        usable.iter().map(|f| if f.gt.hazard_visible { 8.0 } else { 1.0 }).collect()
    } else {
        vec![]
    };
    Dataset { inputs, targets, weights }
}
