//! A non-finite value in a sensor frame goes through the models into the trajectory: that
//! control output is never published — the held fallback is, flagged — and it is counted.

use std::sync::Arc;

use drivingagent_nn::OnnxInspector;
use drivingagent_scheduler::log::Summary;
use drivingagent_scheduler::policy::AllOn;
use drivingagent_scheduler::{Graph, InProcess, Scheduler, Settings, StreamFrame};
use drivingagent_schemas::load_stack;

fn frame(i: usize, x: f32) -> StreamFrame {
    StreamFrame::new(
        i as u64,
        i as u64 * 500_000_000,
        i == 0,
        vec![(0..8).map(|j| x + j as f32 * 0.01).collect(), vec![5.0]],
    )
}

#[test]
fn a_nan_trajectory_is_held_back_and_counted() {
    let dir = tempfile::tempdir().unwrap();
    let path = drivingagent_nn::fixtures::write_sched_stack(dir.path(), "nonfinite").unwrap();
    let stack = load_stack(&path, Some(&OnnxInspector)).unwrap();
    let g = Arc::new(Graph::new(&stack, None).unwrap());
    let mut exec = InProcess::new(&stack, &g).unwrap();
    let mut s = Scheduler::new(g.clone(), Settings::from_stack(&stack.stack.value.scheduler), Box::new(AllOn));
    let mut rec = s.record();
    let mut sum = Summary::new(&g);
    s.step(&mut exec, &frame(0, 0.1), &mut rec);
    sum.add(&rec, None);
    assert!(rec.control_field.is_some() && !rec.nonfinite_control);
    let good = rec.control.clone();
    s.step(&mut exec, &frame(1, f32::NAN), &mut rec);
    sum.add(&rec, None);
    assert!(rec.nonfinite_control, "the NaN reached a control field");
    assert_eq!(rec.control_field, None, "so it is a fallback");
    assert!(rec.control.iter().all(|v| v.is_finite()));
    assert_eq!(rec.control, good, "the held output is the last finite one");
    s.step(&mut exec, &frame(2, 0.2), &mut rec);
    sum.add(&rec, None);
    assert!(rec.control_field.is_some() && !rec.nonfinite_control, "the next good frame is fresh again");
    assert_eq!((sum.nonfinite_controls, sum.fallbacks), (1, 1));
}
