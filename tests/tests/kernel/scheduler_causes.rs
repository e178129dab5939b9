//! The scheduler acts on why a call failed, through real workers under a supervisor:
//! - a timeout (a worker stopped with SIGSTOP) degrades that frame and is counted; the
//!   control path waits out one deadline, once — later frames do not call the stuck tool
//!   until its late reply came or its process was replaced;
//! - a dead worker's tool is not offered until the supervisor reports a new process ready;
//! - a rejected shape disables the tool for the run (a stack error, named), never retried.
//! - a background refresh names its frame; one whose frame left the window before its worker
//!   took it up fails `InputMissing`, and that tool's refreshes then carry their own copy.

use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::common::{connect, frame};
use drivingagent_nn::OnnxInspector;
use drivingagent_scheduler::exec::call_deadline;
use drivingagent_scheduler::policy::Fixed;
use drivingagent_scheduler::{Degradation, FailureCause, FrameRecord, Graph, Kernel, Outcome, Scheduler, Settings};
use drivingagent_schemas::{Action, LoadedStack, load_stack};
use drivingagent_tests::{Up, unique_name, up_stack};

struct Running {
    _dir: tempfile::TempDir,
    stack: LoadedStack,
    up: Up,
}

fn start(tag: &str) -> Running {
    let dir = tempfile::tempdir().unwrap();
    let path = drivingagent_nn::fixtures::write_sched_stack(dir.path(), &unique_name(tag)).unwrap();
    let stack = load_stack(&path, Some(&OnnxInspector)).unwrap();
    let up = up_stack(&path);
    Running { _dir: dir, stack, up }
}

fn scheduler(g: &Arc<Graph>, stack: &LoadedStack) -> Scheduler {
    let mut actions = vec![Action::refresh(1); g.tools.len()];
    actions[g.tool("lite").unwrap()] = Action::Skip;
    Scheduler::new(
        g.clone(),
        Settings::from_stack(&stack.stack.value.scheduler),
        Box::new(Fixed { actions, label: "fixed" }),
    )
}

fn signal(pid: u32, sig: i32) {
    // SAFETY: signalling a worker process of our own stack.
    unsafe { libc::kill(pid as i32, sig) };
}

#[test]
fn a_timeout_degrades_its_frame_once_and_the_stuck_tool_is_not_called_again_until_it_answers() {
    let r = start("cause-timeout");
    let g = Arc::new(Graph::new(&r.stack, None).unwrap());
    let mut exec = connect(&r.stack, &g, &r.up);
    let det = g.tool("det").unwrap();
    let deadline = call_deadline(&r.stack, &g, det);
    let worker = exec.client.tool_index("det").unwrap();
    let pid = exec.client.health(worker).unwrap().pid;
    let mut s = scheduler(&g, &r.stack);
    let mut rec = s.record();
    for i in 0..5 {
        s.step(&mut exec, &frame(i), &mut rec);
        assert_eq!(rec.outcome[det], (Some(Outcome::Ran), None), "frame {i}");
    }
    signal(pid, libc::SIGSTOP);
    s.step(&mut exec, &frame(5), &mut rec);
    assert_eq!(rec.outcome[det].1, Some(Degradation::TimedOut), "{:?}", rec.outcome);
    assert!(rec.control_field.is_some(), "the planner still drives (det is optional for it)");
    assert!(rec.control_path_ns >= deadline.as_nanos() as u64, "the frame waited its deadline {deadline:?}");
    assert_eq!(s.state.bank.long.tools[det].timeouts, 1);
    // While the call is unanswered, the stuck tool is not called: no frame waits again.
    for i in 6..9 {
        s.step(&mut exec, &frame(i), &mut rec);
        assert_eq!(rec.outcome[det].1, Some(Degradation::Overdue), "frame {i}: {:?}", rec.outcome);
        assert!(
            rec.control_path_ns < deadline.as_nanos() as u64 / 2,
            "frame {i} waited {} µs for a tool known to be stuck",
            rec.control_path_ns / 1000
        );
    }
    signal(pid, libc::SIGCONT);
    let t0 = Instant::now();
    let mut i = 9;
    while rec.outcome[det] != (Some(Outcome::Ran), None) {
        assert!(t0.elapsed() < Duration::from_secs(30), "det not used again:\n{}", r.up.log());
        std::thread::sleep(Duration::from_millis(20));
        s.step(&mut exec, &frame(i), &mut rec);
        i += 1;
    }
    let t = &s.state.bank.long.tools[det];
    assert_eq!(t.timeouts, 1, "one call timed out, none was retried into a second timeout");
    assert!(t.disabled.is_none());
    assert_eq!(t.last_error.as_ref().map(|e| e.cause()), Some(FailureCause::Timeout));
}

#[test]
fn a_dead_workers_tool_is_not_offered_until_a_new_process_is_ready() {
    let r = start("cause-gone");
    let g = Arc::new(Graph::new(&r.stack, None).unwrap());
    let mut exec = connect(&r.stack, &g, &r.up);
    let det = g.tool("det").unwrap();
    let deadline = call_deadline(&r.stack, &g, det);
    let worker = exec.client.tool_index("det").unwrap();
    let old = exec.client.health(worker).unwrap().pid;
    let mut s = scheduler(&g, &r.stack);
    let mut rec = s.record();
    for i in 0..3 {
        s.step(&mut exec, &frame(i), &mut rec);
    }
    signal(old, libc::SIGKILL);
    let t0 = Instant::now();
    let mut reasons = Vec::new();
    let mut i = 3;
    loop {
        s.step(&mut exec, &frame(i), &mut rec);
        assert!(rec.control_field.is_some(), "frame {i}: no control output");
        assert!(
            rec.control_path_ns < deadline.as_nanos() as u64,
            "frame {i} waited out a deadline for a dead worker ({} µs)",
            rec.control_path_ns / 1000
        );
        match rec.outcome[det] {
            (Some(Outcome::Ran), None) => break,
            (_, why) => reasons.push(why),
        }
        assert!(t0.elapsed() < Duration::from_secs(30), "det not used again:\n{}", r.up.log());
        std::thread::sleep(Duration::from_millis(10));
        i += 1;
    }
    let new = exec.client.health(worker).unwrap().pid;
    assert_ne!(new, old, "it ran again only on a new process");
    assert!(!reasons.is_empty(), "the kill was noticed");
    assert!(
        reasons.iter().all(|w| matches!(w, Some(Degradation::WorkerGone | Degradation::WorkerUnavailable))),
        "{reasons:?}"
    );
    assert!(
        reasons.contains(&Some(Degradation::WorkerUnavailable)),
        "it was not offered while restarting: {reasons:?}"
    );
    let st = exec.client.status(worker).expect("the supervisor reports on its workers");
    assert!(st.is_running(new) && st.incarnation == 2, "{st:?}");
    assert_eq!(s.state.bank.long.tools[det].timeouts, 0, "a dead worker is not a timeout");
}

#[test]
fn a_rejected_shape_disables_the_tool_with_the_reason_and_it_is_not_retried() {
    let r = start("cause-rejected");
    let mut g = Graph::new(&r.stack, None).unwrap();
    // The scheduler sends `x` as [2, 4] (same element count) where the model takes (B, 8):
    // what a stack whose blueprint disagrees with its models would do.
    let x = g.field("x").unwrap();
    g.fields[x].dims = vec![2, 4];
    let g = Arc::new(g);
    let mut exec = connect(&r.stack, &g, &r.up);
    let enc = g.tool("enc").unwrap();
    let mut s = scheduler(&g, &r.stack);
    let mut rec = s.record();
    s.step(&mut exec, &frame(0), &mut rec);
    assert_eq!(rec.outcome[enc].1, Some(Degradation::Rejected), "{:?}", rec.outcome);
    let submitted = exec.client.stats.submitted;
    for i in 1..10 {
        // Paced a little, so that `slow` takes its command up while its frame is among the
        // newest 8 (else it first fails `InputMissing`, as the window test below shows).
        std::thread::sleep(Duration::from_millis(10));
        s.step(&mut exec, &frame(i), &mut rec);
        assert_eq!(rec.outcome[enc].1, Some(Degradation::Rejected), "frame {i}");
    }
    let t = &s.state.bank.long.tools[enc];
    assert_eq!(t.failures, 1, "rejected once, never retried");
    let why = t.disabled.as_ref().expect("disabled").to_string();
    assert!(why.contains("enc") && why.contains("rejected"), "{why}");
    // The async `slow` reads `x` too: it was rejected once, in the background, and disabled.
    let slow = g.tool("slow").unwrap();
    let t0 = Instant::now();
    while s.state.bank.long.tools[slow].disabled.is_none() {
        assert!(t0.elapsed() < Duration::from_secs(10), "slow's rejection did not land");
        std::thread::sleep(Duration::from_millis(20));
        s.step(&mut exec, &frame(10), &mut rec);
    }
    assert_eq!(
        exec.client.stats.submitted,
        submitted,
        "no tool was called again after its rejection: {:?}",
        s.state
            .bank
            .long
            .tools
            .iter()
            .map(|t| (t.failures, t.last_error.as_ref().map(|e| e.to_string())))
            .collect::<Vec<_>>()
    );
}

/// Step frames 5 ms apart, from frame `*i` on, until `done` holds; fail naming `what` once
/// `until` has passed.
fn step_until(
    s: &mut Scheduler,
    exec: &mut Kernel,
    rec: &mut FrameRecord,
    i: &mut usize,
    until: Instant,
    what: &str,
    done: impl Fn(&Scheduler, &FrameRecord) -> bool,
) {
    while !done(s, rec) {
        assert!(Instant::now() < until, "{what}");
        std::thread::sleep(Duration::from_millis(5));
        s.step(exec, &frame(*i), rec);
        *i += 1;
    }
}

/// A background refresh names its frame on the frames service like an inline call: the
/// scheduler writes no tensor into any tool's input sample. When a refresh's worker takes the
/// command up only after its frame has left the window (here: stopped while 20 newer frames
/// are published, then continued within its deadline), the refresh fails with
/// `InputMissing`, that tool's later refreshes carry their own copy, and they succeed.
#[test]
fn a_background_refresh_names_its_frame_and_falls_back_to_a_copy_when_the_frame_left_the_window() {
    let r = start("cause-window");
    let g = Arc::new(Graph::new(&r.stack, None).unwrap());
    let mut exec = connect(&r.stack, &g, &r.up);
    let slow = g.tool("slow").unwrap();
    let mut s = scheduler(&g, &r.stack);
    let mut rec = s.record();
    let tools = |s: &Scheduler| s.state.bank.long.tools[slow].clone();
    let mut i = 0;
    let soon = || Instant::now() + Duration::from_secs(20);
    // Until `slow` has landed twice: every input named, none written.
    step_until(&mut s, &mut exec, &mut rec, &mut i, soon(), "slow did not land twice", |s, _| {
        tools(s).completions >= 2
    });
    assert_eq!(exec.client.stats.tensors_written, 0, "a tensor was copied into an input sample");
    assert_eq!(tools(&s).failures, 0);
    // Stop slow's worker right after a dispatch, publish 20 frames, continue it. If it had not
    // taken the command up yet, the command names a frame that has left the window by then and
    // fails. If it had (the worker won the race with SIGSTOP; one CI run saw it), the call lands
    // and the next dispatch names a current frame: try again, a few times.
    let worker = exec.client.tool_index("slow").unwrap();
    let pid = exec.client.health(worker).unwrap().pid;
    let deadline = call_deadline(&r.stack, &g, slow);
    for attempt in 1.. {
        assert!(attempt <= 5, "the stale refresh's failure did not land in 5 tries");
        let landed = tools(&s).completions;
        step_until(&mut s, &mut exec, &mut rec, &mut i, soon(), "slow not dispatched again", |_, rec| {
            rec.outcome[slow].0 == Some(Outcome::Dispatched)
        });
        signal(pid, libc::SIGSTOP);
        let dispatched_at = Instant::now();
        for _ in 0..20 {
            s.step(&mut exec, &frame(i), &mut rec);
            i += 1;
        }
        assert!(dispatched_at.elapsed() < deadline / 2, "too slow to test before the deadline");
        signal(pid, libc::SIGCONT);
        let by_deadline = dispatched_at + deadline;
        step_until(
            &mut s,
            &mut exec,
            &mut rec,
            &mut i,
            by_deadline,
            "the stale refresh neither failed nor landed",
            |s, _| tools(s).failures > 0 || tools(s).completions > landed,
        );
        if tools(&s).failures > 0 {
            break;
        }
    }
    let why = tools(&s).last_error.unwrap().to_string();
    assert!(why.contains("not held"), "{why}");
    assert_eq!(exec.frame_copy_fallbacks, 1);
    assert!(tools(&s).disabled.is_none(), "a frame that left the window is no stack error");
    // The next refreshes carry their copy (one tensor per dispatch: `x`) and land.
    let landed = tools(&s).completions;
    step_until(&mut s, &mut exec, &mut rec, &mut i, soon(), "slow did not land again", |s, _| {
        tools(s).completions >= landed + 2
    });
    assert!(exec.client.stats.tensors_written >= 2, "the fallback copies");
    assert_eq!(tools(&s).failures, 1);
}
