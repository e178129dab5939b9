//! What the scheduler-through-workers tests share: the fixture stack's frames, and a kernel
//! executor connected to a running stack with every worker ready.

use std::sync::Arc;
use std::time::Duration;

use drivingagent_nn::OnnxInspector;
use drivingagent_scheduler::{Graph, Kernel, StreamFrame};
use drivingagent_schemas::{LoadedStack, load_stack};
use drivingagent_tests::{Up, unique_name, up_stack};

/// Frame `i` of the fixture stack (`write_sched_stack`): `x` (8 values that change every
/// frame) and `speed` 5, 0.5 s apart.
pub fn frame(i: usize) -> StreamFrame {
    StreamFrame::new(
        i as u64,
        i as u64 * 500_000_000,
        i == 0,
        vec![(0..8).map(|j| ((i + j) % 5) as f32 * 0.1).collect(), vec![5.0]],
    )
}

/// A kernel executor on the stack `up` runs, once every worker is ready (else the panic shows
/// the supervisor's log).
pub fn connect(stack: &LoadedStack, g: &Graph, up: &Up) -> Kernel {
    let mut exec = Kernel::connect(stack, g, Duration::from_micros(100)).unwrap();
    exec.client.wait_ready(Duration::from_secs(60)).unwrap_or_else(|e| panic!("{e}\n{}", up.log()));
    exec
}

/// The fixture stack (`write_sched_stack`) written under a stack name made from `tag`, loaded,
/// its graph built and its workers up (they stop, and the files go, when this drops).
pub struct SchedStack {
    pub stack: LoadedStack,
    pub g: Arc<Graph>,
    pub up: Up,
    _dir: tempfile::TempDir,
}

impl SchedStack {
    pub fn up(tag: &str) -> SchedStack {
        let dir = tempfile::tempdir().unwrap();
        let path = drivingagent_nn::fixtures::write_sched_stack(dir.path(), &unique_name(tag)).unwrap();
        let stack = load_stack(&path, Some(&OnnxInspector)).unwrap();
        let g = Arc::new(Graph::new(&stack, None).unwrap());
        let up = up_stack(&path);
        SchedStack { stack, g, up, _dir: dir }
    }

    /// A kernel executor on it, every worker ready ([`connect`]).
    pub fn connect(&self) -> Kernel {
        connect(&self.stack, &self.g, &self.up)
    }
}
