#![allow(dead_code)]

use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use drivingagent_nn::OnnxInspector;
use drivingagent_scheduler::{Graph, StreamFrame};
use drivingagent_schemas::{LoadedStack, load_stack};

pub struct Fixture {
    _dir: tempfile::TempDir,
    pub path: PathBuf,
    pub stack: LoadedStack,
    pub graph: Arc<Graph>,
}

pub fn fixture() -> Fixture {
    let dir = tempfile::tempdir().unwrap();
    let path = drivingagent_nn::fixtures::write_sched_stack(dir.path(), "sched-test").unwrap();
    let stack = load_stack(&path, Some(&OnnxInspector)).unwrap_or_else(|d| panic!("{d}"));
    let graph = Arc::new(Graph::new(&stack, None).unwrap());
    Fixture { _dir: dir, path, stack, graph }
}

/// A deterministic stream: 2 Hz, scenes of `per_scene` frames; `x` varies, speed ramps.
pub fn frames(n: usize, per_scene: usize) -> Vec<StreamFrame> {
    (0..n)
        .map(|i| {
            let (scene, k) = (i / per_scene, i % per_scene);
            StreamFrame::new(
                k as u64,
                scene as u64 * 100_000_000_000 + k as u64 * 500_000_000,
                k == 0,
                vec![
                    (0..8).map(|j| ((i * 7 + j * 3) % 11) as f32 / 11.0 - 0.5).collect(),
                    vec![(k as f32 * 0.7) % 15.0],
                ],
            )
        })
        .collect()
}

/// A writer whose bytes the test can read back.
#[derive(Clone, Default)]
pub struct Shared(pub Arc<Mutex<Vec<u8>>>);

impl std::io::Write for Shared {
    fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
        self.0.lock().unwrap().extend_from_slice(b);
        Ok(b.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl Shared {
    pub fn text(&self) -> String {
        String::from_utf8(self.0.lock().unwrap().clone()).unwrap()
    }
}
