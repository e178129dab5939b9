//! `drivingagent train-policy <stack.ron>`: the learned plan policy trained on the world's
//! `train` split (crate `drivingagent-learn`: π_ref from the zero-shot policy's and the oracle's plans, then
//! GRPO), in theoretical mode — the tools in-process, charged the stack's latency table.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use drivingagent_learn::{GrpoSettings, Stream, TrainReport};
use drivingagent_nn::OnnxInspector;
use drivingagent_scheduler::{Graph, InProcess, Settings, StreamFrame};
use drivingagent_schemas::load_stack;
use drivingagent_world::scene::{Split, scene};
use drivingagent_world::{Frame, scene_frames};

use crate::run::{load_latency, metric, to_stream};

/// Train on train scenes `scenes`; `settings` default to [`GrpoSettings::default`].
pub fn train_policy(
    stack_path: &Path,
    latency: Option<&Path>,
    scenes: std::ops::Range<usize>,
    settings: &GrpoSettings,
    out: &Path,
    progress: bool,
) -> Result<TrainReport, String> {
    let stack = load_stack(stack_path, Some(&OnnxInspector)).map_err(|d| d.to_string())?;
    let latency = latency.map(load_latency).transpose()?;
    let g = Arc::new(Graph::new(&stack, latency.as_ref()).map_err(|e| e.to_string())?);
    let base = Settings::from_stack(&stack.stack.value.scheduler);
    let mut exec = InProcess::new(&stack, &g).map_err(|e| e.to_string())?;
    if scenes.end > Split::Train.scenes() || scenes.is_empty() {
        return Err(format!("--scenes must be A..B with A < B <= {} (train split)", Split::Train.scenes()));
    }
    let mut frames: Vec<Frame> = Vec::new();
    let mut scene_of = Vec::new();
    for i in scenes {
        let f = scene_frames(&scene(Split::Train, i));
        scene_of.extend(std::iter::repeat_n(i, f.len()));
        frames.extend(f);
    }
    let mut stream = Vec::with_capacity(frames.len());
    for f in &frames {
        let mut s = StreamFrame::default();
        to_stream(&g, f, &mut s)?;
        stream.push(s);
    }
    let score = |i: usize, control: &[f32]| metric(&frames[i], control);
    let data = Stream { frames: &stream, scene: &scene_of, score: &score };
    drivingagent_learn::train(&g, &base, &mut exec, &data, settings, out, progress, None).map_err(|e| e.to_string())
}

/// Settings from a RON file (missing fields take their defaults).
pub fn load_settings(path: Option<&PathBuf>) -> Result<GrpoSettings, String> {
    match path {
        None => Ok(GrpoSettings::default()),
        Some(p) => {
            let text = std::fs::read_to_string(p).map_err(|e| format!("`{}`: {e}", p.display()))?;
            ron::from_str(&text).map_err(|e| format!("`{}`: {e}", p.display()))
        }
    }
}
