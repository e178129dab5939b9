//! The scheduler through the microkernel: real worker processes under a supervisor. A worker
//! killed mid-run: every frame still gets its control output, the tool degrades (reuse, then
//! skip), the supervisor restarts it and the scheduler uses it again.

use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::common::{SchedStack, frame};
use drivingagent_scheduler::policy::Fixed;
use drivingagent_scheduler::{Executor, FrameRecord, Graph, InProcess, Kernel, Outcome, Scheduler, Settings};
use drivingagent_schemas::{Action, LoadedStack};

#[test]
fn a_killed_worker_degrades_is_restarted_and_is_used_again() {
    let fixture = SchedStack::up("sched-kill");
    let (stack, g, up) = (&fixture.stack, &fixture.g, &fixture.up);
    let mut exec = fixture.connect();
    let mut actions = vec![Action::refresh(1); g.tools.len()];
    actions[g.tool("lite").unwrap()] = Action::Skip;
    let mut s = Scheduler::new(
        g.clone(),
        Settings::from_stack(&stack.stack.value.scheduler),
        Box::new(Fixed { actions, label: "fixed" }),
    );
    let det = g.tool("det").unwrap();
    let det_worker = exec.client.tool_index("det").unwrap();
    let mut rec = s.record();
    let mut killed: Option<u32> = None;
    let mut degraded = false;
    let t0 = Instant::now();
    let mut i = 0;
    let used_again = loop {
        s.step(&mut exec, &frame(i), &mut rec);
        assert!(rec.control_field.is_some(), "frame {i}: no control output ({:?})", rec.outcome);
        assert_eq!(g.fields[rec.control_field.unwrap()].name, "traj");
        if i == 10 {
            let pid = exec.client.health(det_worker).unwrap().pid;
            // SAFETY: killing a worker process of our own stack.
            unsafe { libc::kill(pid as i32, libc::SIGKILL) };
            killed = Some(pid);
        }
        if killed.is_some() && rec.outcome[det].1.is_some() {
            degraded = true;
        }
        if degraded && rec.outcome[det] == (Some(Outcome::Ran), None) {
            let pid = exec.client.health(det_worker).unwrap().pid;
            break pid;
        }
        assert!(t0.elapsed() < Duration::from_secs(30), "det was not used again after the kill:\n{}", up.log());
        i += 1;
        std::thread::sleep(Duration::from_millis(20));
    };
    assert_ne!(Some(used_again), killed, "the restarted worker is a new process");
    let r = &s.state.bank.long.tools[det];
    assert!(r.failures + r.degraded >= 1, "{r:?}");
    // Later frames keep using it.
    for k in 1..=5 {
        s.step(&mut exec, &frame(i + k), &mut rec);
        assert_eq!(rec.outcome[det], (Some(Outcome::Ran), None));
    }
}

/// The fixture stack with `slow` skipped and every other tool refreshed each frame, scheduled
/// twice: through the workers and in-process, frame for frame.
struct Paired {
    kernel: Scheduler,
    inproc: Scheduler,
    kernel_rec: FrameRecord,
    inproc_rec: FrameRecord,
}

impl Paired {
    fn new(stack: &LoadedStack, g: &Arc<Graph>) -> Paired {
        let mut actions = vec![Action::refresh(1); g.tools.len()];
        actions[g.tool("slow").unwrap()] = Action::Skip;
        let settings = Settings::from_stack(&stack.stack.value.scheduler);
        let kernel =
            Scheduler::new(g.clone(), settings.clone(), Box::new(Fixed { actions: actions.clone(), label: "f" }));
        let inproc = Scheduler::new(g.clone(), settings, Box::new(Fixed { actions, label: "f" }));
        let (kernel_rec, inproc_rec) = (kernel.record(), inproc.record());
        Paired { kernel, inproc, kernel_rec, inproc_rec }
    }

    /// Frame `i` through both: the same outcomes and the same control output.
    fn step(&mut self, i: usize, exec: &mut Kernel, inproc: &mut InProcess) {
        self.step_after(None, i, exec, inproc);
    }

    /// As [`Paired::step`], frame `published` first published on the frames service by its
    /// source (`Executor::publish_as_source`), if given.
    fn step_after(&mut self, published: Option<(&Graph, usize)>, i: usize, exec: &mut Kernel, inproc: &mut InProcess) {
        if let Some((g, p)) = published {
            assert!(exec.publish_as_source(g, &frame(p)), "frame {p} published by its source");
        }
        self.kernel.step(exec, &frame(i), &mut self.kernel_rec);
        self.inproc.step(inproc, &frame(i), &mut self.inproc_rec);
        let (rk, rt) = (&self.kernel_rec, &self.inproc_rec);
        assert_eq!(rk.outcome, rt.outcome, "frame {i}");
        for (a, b) in rk.control.iter().zip(&rt.control) {
            assert!((a - b).abs() < 1e-5, "frame {i}: {:?} vs {:?}", rk.control, rt.control);
        }
    }
}

/// The frame crosses no process boundary by copy: each frame is published once on the stack's
/// frames service and every inline tool that reads a stream field reads that sample in place
/// (the client writes no tensor at all); an async refresh gets its own copy (its worker may
/// pick the command up after the frames window moved on; see `exec.rs`). The outputs equal
/// the in-process run's, frame by frame.
#[test]
fn a_frame_is_published_once_and_inline_readers_take_it_by_reference() {
    let fixture = SchedStack::up("fanout");
    let (stack, g) = (&fixture.stack, &fixture.g);
    let mut exec = fixture.connect();
    let mut inproc = InProcess::new(stack, g).unwrap();
    // enc and lite (inline) both read the stream field `x`; slow (async) reads it too.
    let mut pair = Paired::new(stack, g);
    let frames = 40;
    for i in 0..frames {
        pair.step(i, &mut exec, &mut inproc);
    }
    assert_eq!(exec.frames_published, frames as u64);
    assert_eq!(exec.client.stats.tensors_written, 0, "no input tensor was written: every input came by reference");
    assert!(exec.client.stats.submitted >= 3 * frames as u64, "enc, lite, det and plan ran");
}

/// A frame its source published on the frames service (as a simulator would) is the sample
/// `step` hands to the tools: not published again, the outputs the in-process run's. A source
/// that published another frame than the one `step` then runs (a runner's mistake) does not
/// feed the tools the wrong frame: `step` publishes its own frame, and the outputs still match.
#[test]
fn a_frame_its_source_published_is_handed_on_and_a_mismatched_one_is_not() {
    let fixture = SchedStack::up("sourced");
    let (stack, g) = (&fixture.stack, &fixture.g);
    let mut exec = fixture.connect();
    let mut inproc = InProcess::new(stack, g).unwrap();
    let mut pair = Paired::new(stack, g);
    let x = g.field("x").unwrap();
    for i in 0..10 {
        pair.step_after(Some((g, i)), i, &mut exec, &mut inproc);
        let held = pair.kernel.state.bank.long.entries[x].shm.expect("the frame is held by reference");
        assert_eq!(held.sequence, i as u64 + 1, "frame {i} is the sample its source published");
    }
    assert_eq!((exec.frames_published, exec.frames_sourced), (10, 10), "step published nothing itself");
    // The source publishes frame 20, the scheduler runs frame 10: published again, as frame 10.
    pair.step_after(Some((g, 20)), 10, &mut exec, &mut inproc);
    assert_eq!((exec.frames_published, exec.frames_sourced), (12, 11));
    let held = pair.kernel.state.bank.long.entries[x].shm.unwrap();
    assert_eq!(held.sequence, 12, "the tools read step's own sample, not the source's");
    // A frame whose fields do not fit the stack is not published by the source's call.
    let mut bad = frame(11);
    bad.fields.pop();
    assert!(!exec.publish_as_source(g, &bad));
    assert_eq!(exec.frames_published, 12);
    pair.step_after(None, 11, &mut exec, &mut inproc);
    assert_eq!(exec.client.stats.tensors_written, 0);
}

/// The frames service opened ahead of the first frame (what the runner does unless the frames
/// arrive on it) is the one the frames are then published on: no second publisher, the
/// service's sequences run 1, 2, 3 … from the first frame, and the readers get every frame.
#[test]
fn the_frames_service_opened_before_the_first_frame_publishes_every_frame() {
    let fixture = SchedStack::up("frames-ahead");
    let (stack, g) = (&fixture.stack, &fixture.g);
    let mut exec = fixture.connect();
    let mut inproc = InProcess::new(stack, g).unwrap();
    assert!(!exec.frames_open(), "opened lazily by default");
    exec.open_frames(g).unwrap();
    exec.open_frames(g).unwrap(); // again: a no-op
    assert!(exec.frames_open());
    assert_eq!(exec.frames_published, 0, "opening publishes nothing");
    let mut pair = Paired::new(stack, g);
    let x = g.field("x").unwrap();
    for i in 0..5 {
        pair.step(i, &mut exec, &mut inproc);
        let held = pair.kernel.state.bank.long.entries[x].shm.expect("the frame is held by reference");
        assert_eq!(held.sequence, i as u64 + 1, "frame {i} is the service's sample {}", i + 1);
    }
    assert_eq!(exec.frames_published, 5);
    assert_eq!(exec.client.stats.tensors_written, 0);
}
