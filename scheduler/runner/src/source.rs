//! Where a run's frames come from: the world's splits, a recording, nuScenes tables, or frames
//! published over iceoryx2 by another process. `--source` text parses into a [`Source`].

use std::path::PathBuf;
use std::time::Duration;

use drivingagent_world::scene::Split;
use drivingagent_world::stream::{FrameSource, RecordedSource, WorldSource};

/// Where frames come from.
#[derive(Clone, Debug, PartialEq)]
pub enum Source {
    /// Scenes `scenes` of a world split.
    World {
        split: Split,
        scenes: std::ops::Range<usize>,
    },
    Recording(PathBuf),
    NuScenes(PathBuf),
    /// Frames published by another process on `da/<stack>/frames` (see the scheduler's `io`);
    /// the run ends at an end-of-stream sample or after `idle` without frames.
    Iceoryx {
        idle: Duration,
    },
}

impl Source {
    /// `world`, `world:val`, `world:val:0..10`, `recording:PATH`, `nuscenes:DIR`, `iceoryx`.
    pub fn parse(s: &str) -> Result<Source, String> {
        if s == "iceoryx" {
            return Ok(Source::Iceoryx { idle: Duration::from_secs(10) });
        }
        if let Some(p) = s.strip_prefix("recording:") {
            return Ok(Source::Recording(p.into()));
        }
        if let Some(p) = s.strip_prefix("nuscenes:") {
            return Ok(Source::NuScenes(p.into()));
        }
        let mut parts = s.split(':');
        if parts.next() != Some("world") {
            return Err(format!("unknown source `{s}` (world[:train|val[:A..B]], recording:PATH, nuscenes:DIR)"));
        }
        let split = match parts.next() {
            None | Some("val") => Split::Val,
            Some("train") => Split::Train,
            Some(o) => return Err(format!("unknown split `{o}` in source `{s}` (train or val)")),
        };
        let scenes = match parts.next() {
            None => 0..split.scenes(),
            Some(r) => {
                let (a, b) = r.split_once("..").ok_or_else(|| format!("scene range `{r}` is not A..B"))?;
                let a: usize = a.parse().map_err(|_| format!("scene range `{r}`: `{a}` is not a number"))?;
                let b: usize = b.parse().map_err(|_| format!("scene range `{r}`: `{b}` is not a number"))?;
                a..b
            }
        };
        Ok(Source::World { split, scenes })
    }

    pub fn open(&self) -> Result<Box<dyn FrameSource>, String> {
        Ok(match self {
            Source::World { split, scenes } => Box::new(WorldSource::new(*split, scenes.clone())),
            Source::Recording(p) => Box::new(RecordedSource::open(p).map_err(|e| e.to_string())?),
            Source::NuScenes(d) => {
                Box::new(drivingagent_world::nuscenes::NuScenesSource::open(d).map_err(|e| e.to_string())?)
            }
            Source::Iceoryx { .. } => return Err("an iceoryx source is not a world frame source".into()),
        })
    }
}
