//! The reference driving world: deterministic scenes from (split, index), the sensor tensors
//! the reference tools consume, privileged ground truth, open- and closed-loop driving, frame
//! streams (the world, recordings, nuScenes datasets), and the benchmarks' metrics (VAD's
//! collision rule in `vad`, bit for bit).
//!
//! nuScenes and Bench2Drive cannot be downloaded here, so the project trains and measures on
//! this world, and keeps a real nuScenes loader (tested on datasets it exports, which the
//! official devkit loads too) so that a
//! user with the dataset gets ground truth and metrics on real data. Nothing here may depend on
//! wall-clock time or unseeded randomness: the same split and index always give the same bytes.

pub mod closed;
pub mod frame;
pub mod geom;
pub mod metrics;
pub mod nuscenes;
pub mod paired;
pub mod rng;
pub mod scene;
pub mod sim;
pub mod stream;
pub mod vad;

pub use frame::{Frame, GroundTruth, SceneFrames, scene_frames};
pub use metrics::{CollisionRule, OpenLoop, OpenLoopAccumulator, Protocol, RouteResult, score_frame};
pub use scene::{ScenarioKind, SceneSpec, Split, scene};
pub use stream::{FrameSource, RecordedSource, StreamError, WorldSource, record};
