//! Where a run's frames come from: the world's splits or its slices, a recording, nuScenes tables, or frames
//! published over iceoryx2 by another process. `--source` text parses into a [`Source`].

use std::path::PathBuf;
use std::time::Duration;

use drivingagent_world::SceneSpec;
use drivingagent_world::scene::{Slice, Split, scene};
use drivingagent_world::stream::{FrameSource, RecordedSource, WorldSource};

/// Where frames come from.
#[derive(Clone, Debug, PartialEq)]
pub enum Source {
    /// Scenes `scenes` of a world split.
    World {
        split: Split,
        scenes: std::ops::Range<usize>,
    },
    /// Scenes `scenes` of a documented slice of a split (`longtail:val:0..150`,
    /// `instruction:val:0..150`; `Slice::scene`).
    Slice {
        slice: Slice,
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
        let slice = match parts.next() {
            Some("world") => None,
            Some(p) if Slice::parse(p).is_some() => Slice::parse(p),
            _ => {
                return Err(format!(
                    "unknown source `{s}` (world[:train|val[:A..B]], longtail|instruction:train|val:A..B, recording:PATH, nuscenes:DIR)"
                ));
            }
        };
        let split = match parts.next() {
            None | Some("val") => Split::Val,
            Some("train") => Split::Train,
            Some(o) => return Err(format!("unknown split `{o}` in source `{s}` (train or val)")),
        };
        let scenes = match parts.next() {
            None if slice.is_some() => return Err(format!("a slice source needs its scenes: `{s}:A..B`")),
            None => 0..split.scenes(),
            Some(r) => {
                let (a, b) = r.split_once("..").ok_or_else(|| format!("scene range `{r}` is not A..B"))?;
                let a: usize = a.parse().map_err(|_| format!("scene range `{r}`: `{a}` is not a number"))?;
                let b: usize = b.parse().map_err(|_| format!("scene range `{r}`: `{b}` is not a number"))?;
                a..b
            }
        };
        Ok(match slice {
            None => Source::World { split, scenes },
            Some(slice) => Source::Slice { slice, split, scenes },
        })
    }

    /// The routes of a world or slice source, for closed loop (None: not a world source).
    pub fn routes(&self) -> Option<Vec<SceneSpec>> {
        match self {
            Source::World { split, scenes } => Some(scenes.clone().map(|i| scene(*split, i)).collect()),
            Source::Slice { slice, split, scenes } => Some(scenes.clone().map(|i| slice.scene(*split, i)).collect()),
            _ => None,
        }
    }

    pub fn open(&self) -> Result<Box<dyn FrameSource>, String> {
        Ok(match self {
            Source::World { split, scenes } => Box::new(WorldSource::new(*split, scenes.clone())),
            Source::Slice { slice, split, scenes } => Box::new(WorldSource::slice(*slice, *split, scenes.clone())),
            Source::Recording(p) => Box::new(RecordedSource::open(p).map_err(|e| e.to_string())?),
            Source::NuScenes(d) => {
                Box::new(drivingagent_world::nuscenes::NuScenesSource::open(d).map_err(|e| e.to_string())?)
            }
            Source::Iceoryx { .. } => return Err("an iceoryx source is not a world frame source".into()),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use drivingagent_world::scene::VAL_SCENES;

    #[test]
    fn world_and_slice_sources_parse_and_open_the_scenes_they_name() {
        assert_eq!(Source::parse("world:val:2..4"), Ok(Source::World { split: Split::Val, scenes: 2..4 }));
        let lt = Source::parse("longtail:val:0..2").unwrap();
        assert_eq!(lt, Source::Slice { slice: Slice::LongTail, split: Split::Val, scenes: 0..2 });
        let routes = lt.routes().unwrap();
        assert_eq!(routes.len(), 2);
        assert!(routes.iter().all(|r| r.hazard.is_some()), "every long-tail route has its hazard");
        assert_eq!(routes[1].token(), format!("val-{:04}", VAL_SCENES + 1));
        // The frames are the slice's scenes, not the split's.
        let first = lt.open().unwrap().next_frame().unwrap().unwrap();
        assert_eq!(first.scene, routes[0].token());
        let ins = Source::parse("instruction:train:0..1").unwrap().routes().unwrap();
        assert_eq!(ins[0].instructions.len(), 2, "the instruction changes once");
        assert!(ins[0].behaviour_at(30.0).is_some());
        // Errors name the problem.
        assert!(Source::parse("longtail:val").unwrap_err().contains("needs its scenes"));
        assert!(Source::parse("sideways:val:0..1").unwrap_err().contains("unknown source"));
        assert!(Source::parse("instruction:test:0..1").unwrap_err().contains("unknown split"));
        assert!(Source::parse("recording:/x").unwrap().routes().is_none());
    }
}
