//! Training frames off the expert's path: the states a learned planner reaches in closed loop.
//!
//! Trained on the expert's frames alone, a planner only ever sees the ego where the expert put
//! it: at a comfortable gap behind its leader, at the expert's speed, on the lane centre. In
//! closed loop its own small errors put the ego elsewhere (a little too fast, a little too
//! close), where it has never seen what to do, and the errors grow (covariate shift). Two
//! standard remedies, both built on [`ClosedLoop::labelled_frame`] (the frame the planner sees,
//! labelled with what the privileged expert would drive from that state):
//! - **DART** (Laskey et al., 2017): the expert drives in closed loop with noise injected into
//!   its plan (too fast or too slow, drifting sideways, for spans of a few frames), and every
//!   frame is labelled by the clean expert. Needs no trained planner.
//! - **DAgger** (Ross et al., 2011): a trained planner drives (mixed with the expert), and every
//!   frame it reaches is labelled by the expert.

use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use drivingagent_nn::train::{Dataset, TrainConfig, TrainReport, Trainable, train_cached_keyed};
use drivingagent_nn::{NnError, Weights};
use drivingagent_schemas::Dim;
use drivingagent_world::Frame;
use drivingagent_world::closed::ClosedLoop;
use drivingagent_world::frame::FUTURE_STEPS;
use drivingagent_world::rng::Rng;
use drivingagent_world::scene::{SceneSpec, Split, scene};

use crate::{StackDef, stream_field_vec};

/// The noise DART injects into the expert's plan.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Recovery {
    /// σ of the speed factor applied to the plan's distances (1 + N(0, σ), at least 0).
    pub speed_sigma: f64,
    /// σ of the lateral drift added to the plan (m per 0.5 s step).
    pub lateral_sigma: f64,
    /// A noise value holds for this many frames at most (drawn uniformly from 1 up to it).
    pub span: usize,
    /// DAgger: the share of frames the expert's plan drives instead of the planner's.
    pub expert_share: f64,
}

impl Default for Recovery {
    fn default() -> Self {
        Recovery { speed_sigma: 0.25, lateral_sigma: 0.15, span: 6, expert_share: 0.3 }
    }
}

/// DART: the scene driven closed-loop by the expert's plan with noise injected, every frame
/// labelled by the clean expert from the state reached. Deterministic in the scene's seed.
pub fn dart_frames(spec: &SceneSpec, rec: &Recovery) -> Vec<Frame> {
    let mut rng = Rng::derive(spec.seed, "dart");
    let mut cl = ClosedLoop::new(spec);
    let mut out = Vec::new();
    let (mut k, mut drift, mut left) = (1.0, 0.0, 0usize);
    while !cl.done() {
        if left == 0 {
            k = (1.0 + rng.normal() * rec.speed_sigma).max(0.0);
            drift = rng.normal() * rec.lateral_sigma;
            left = 1 + (rng.f64() * rec.span as f64) as usize;
        }
        left -= 1;
        let f = cl.labelled_frame();
        let plan: Vec<(f64, f64)> =
            f.gt.ego_future.iter().enumerate().map(|(t, &(x, y))| (x * k, y + drift * (t + 1) as f64)).collect();
        out.push(f);
        cl.step(&plan);
    }
    out
}

/// DAgger: the scene driven closed-loop by `planner` (the expert's plan on a share of frames,
/// drawn per frame), every frame labelled by the expert from the state reached.
pub fn dagger_frames(
    spec: &SceneSpec,
    rec: &Recovery,
    planner: &mut dyn FnMut(&Frame) -> Vec<(f64, f64)>,
) -> Vec<Frame> {
    let mut rng = Rng::derive(spec.seed, "dagger");
    let mut cl = ClosedLoop::new(spec);
    let mut out = Vec::new();
    while !cl.done() {
        let f = cl.labelled_frame();
        let plan = if rng.f64() < rec.expert_share { f.gt.ego_future.clone() } else { planner(&f) };
        debug_assert!(f.gt.ego_future.len() == FUTURE_STEPS);
        out.push(f);
        cl.step(&plan);
    }
    out
}

/// The trajectory `def`'s planner (the whole stack's graph in candle, `model`) plans for `f`:
/// what the exported tools compute, without exporting them.
pub fn plan_with(def: &StackDef, model: &Trainable, f: &Frame) -> Result<Vec<(f64, f64)>, NnError> {
    let e = |err: candle_core::Error| NnError::Definition {
        model: def.name.into(),
        message: drivingagent_nn::train::candle_message(&err),
    };
    let inputs = def
        .graph
        .inputs
        .iter()
        .map(|(name, _, shape)| {
            let v = stream_field_vec(name, f)
                .map_err(|err| NnError::Definition { model: def.name.into(), message: err.to_string() })?;
            // One sample: the batch dimension is 1, the rest as declared.
            let mut dims = vec![1usize];
            dims.extend(shape.0.iter().skip(1).map(|d| match d {
                Dim::Fixed(n) => *n as usize,
                Dim::Symbol(_) => 1,
            }));
            Tensor::from_slice(&v, dims, &Device::Cpu).map_err(e)
        })
        .collect::<Result<Vec<_>, _>>()?;
    let out = model.forward(&inputs)?;
    let p: Vec<f32> = out[0].flatten_all().and_then(|t| t.to_vec1()).map_err(e)?;
    Ok(crate::waypoints(&p))
}

/// One training round of a planner stack.
#[derive(Clone, Debug)]
pub struct Round {
    /// Frames off the expert's path this round's rollouts added (round 0: none, it is the
    /// expert's frames; None: the round came from the cache and rolled nothing out).
    pub added_frames: Option<usize>,
    /// None: loaded from the cache.
    pub report: Option<TrainReport>,
    pub cache_file: PathBuf,
}

impl StackDef {
    /// Train a planner stack for closed loop: round 0 on the expert's `frames` (of train scenes
    /// `0..scenes`), then `rounds` DAgger rounds, each rolling the last round's planner out on
    /// the same scenes ([`dagger_frames`]) and training afresh on the expert's frames and every
    /// round's rollouts. Each round is cached, keyed by the round before it, so a cached run
    /// rolls nothing out.
    pub fn train_dagger(
        &self,
        frames: &[Frame],
        scenes: usize,
        cfg: &TrainConfig,
        rounds: usize,
        rec: &Recovery,
        cache: &Path,
    ) -> Result<(Weights, Vec<Round>), NnError> {
        let data = crate::dataset(self, frames);
        let (w0, report, cache_file) = self.train_cached(&data, cfg, cache)?;
        drop(data);
        let mut out = vec![Round { added_frames: Some(0), report, cache_file }];
        let mut weights = vec![w0];
        let init = self.init_weights(cfg.seed);
        // rolled[k]: the rollouts of round k + 1 (round k's planner driving), built on a miss.
        let mut rolled: Vec<Vec<Frame>> = Vec::new();
        for round in 1..=rounds {
            let prev = &out[round - 1].cache_file;
            let key = format!(
                "DAgger round {round}, after {}, {scenes} train scenes, {rec:?}",
                prev.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default()
            );
            let (w, report, cache_file) = {
                let mut build = || -> Result<Dataset, NnError> {
                    while rolled.len() < round {
                        rolled.push(self.rollouts(&weights[rolled.len()], scenes, rec)?);
                    }
                    Ok(crate::dataset_from(self, frames.iter().chain(rolled.iter().flatten())))
                };
                train_cached_keyed(&self.graph, &init, &format!("dagger{round}"), &key, &mut build, cfg, cache)?
            };
            let added_frames = report.as_ref().map(|_| rolled[round - 1].len());
            weights.push(w);
            out.push(Round { added_frames, report, cache_file });
        }
        Ok((weights.pop().expect("round 0 is in"), out))
    }

    /// [`dagger_frames`] of train scenes `0..scenes` with this stack's planner at `weights`.
    fn rollouts(&self, weights: &Weights, scenes: usize, rec: &Recovery) -> Result<Vec<Frame>, NnError> {
        let model = Trainable::new(self.graph.clone(), weights)?;
        let mut out = Vec::new();
        for i in 0..scenes {
            let mut err = None;
            let frames = dagger_frames(&scene(Split::Train, i), rec, &mut |f| {
                plan_with(self, &model, f).unwrap_or_else(|e| {
                    err.get_or_insert(e);
                    Vec::new()
                })
            });
            if let Some(e) = err {
                return Err(e);
            }
            out.extend(frames);
        }
        Ok(out)
    }
}
