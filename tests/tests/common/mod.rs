//! What the scheduler-through-workers tests share: the fixture stack's frames, and a kernel
//! executor connected to a running stack with every worker ready.

use std::time::Duration;

use drivingagent_scheduler::{Graph, Kernel, StreamFrame};
use drivingagent_schemas::LoadedStack;
use drivingagent_tests::Up;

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
