//! The scheduler with one tool on another host (over the loopback link): it acts on why a call
//! of the remote tool failed as it does for a local worker — the remote gone is a worker gone
//! (the tool not offered until its bridge is ready again), a slow link a timeout that degrades
//! the frame — and the control path keeps driving.

mod common;

use std::sync::Arc;
use std::time::{Duration, Instant};

use common::Remote;
use drivingagent_nn::OnnxInspector;
use drivingagent_scheduler::exec::call_deadline;
use drivingagent_scheduler::policy::Fixed;
use drivingagent_scheduler::{Degradation, Graph, Kernel, Outcome, Scheduler, Settings, StreamFrame};
use drivingagent_schemas::{Action, RemoteWorker, Stack, load, load_stack, to_ron};
use drivingagent_tests::{unique_name, up_stack};

/// Frame `i` of the fixture stack: `x` (8 values) and `speed` 5, 0.5 s apart.
fn frame(i: usize) -> StreamFrame {
    StreamFrame::new(
        i as u64,
        i as u64 * 500_000_000,
        i == 0,
        vec![(0..8).map(|j| ((i + j) % 5) as f32 * 0.1).collect(), vec![5.0]],
    )
}

fn rec_none() -> (Option<Outcome>, Option<Degradation>) {
    (None, None)
}

#[test]
fn the_scheduler_degrades_a_remote_tools_frames_by_cause_and_takes_it_back() {
    let dir = tempfile::tempdir().unwrap();
    let path = drivingagent_nn::fixtures::write_sched_stack(dir.path(), &unique_name("bridge-sched")).unwrap();
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    // `det` (inline, optional for the planner) goes to the other host.
    let mut stack: Stack = load::<Stack>(&path).unwrap().value;
    let loaded = load_stack(&path, Some(&OnnxInspector)).unwrap();
    let det_at = loaded.profiles.iter().position(|p| p.value.name == "det").unwrap();
    stack.tools[det_at].worker.remote =
        Some(RemoteWorker { endpoint: endpoint.clone(), timeout_ms: 150, lease_ms: 500 });
    std::fs::write(&path, to_ron(&stack).unwrap()).unwrap();
    let loaded = load_stack(&path, Some(&OnnxInspector)).unwrap();

    let remote = Remote::start(&path, "det", &endpoint, None, 0);
    let up = up_stack(&path);
    let g = Arc::new(Graph::new(&loaded, None).unwrap());
    let mut exec = Kernel::connect(&loaded, &g, Duration::from_micros(100)).unwrap();
    exec.client.wait_ready(Duration::from_secs(60)).unwrap_or_else(|e| panic!("{e}\n{}", up.log()));
    let det = g.tool("det").unwrap();
    assert_eq!(call_deadline(&loaded, &g, det), Duration::from_millis(170), "timeout_ms + 20 ms");
    let mut actions = vec![Action::refresh(1); g.tools.len()];
    actions[g.tool("lite").unwrap()] = Action::Skip;
    let mut s = Scheduler::new(
        g.clone(),
        Settings::from_stack(&loaded.stack.value.scheduler),
        Box::new(Fixed { actions, label: "fixed" }),
    );
    let mut rec = s.record();
    let mut i = 0;
    let mut step = |s: &mut Scheduler, exec: &mut Kernel| {
        s.step(exec, &frame(i), &mut rec);
        i += 1;
        assert!(rec.control_field.is_some(), "frame {i}: the planner must still drive: {:?}", rec.outcome);
        (rec.outcome[det], rec.control_path_ns)
    };
    for _ in 0..5 {
        assert_eq!(step(&mut s, &mut exec).0, (Some(Outcome::Ran), None), "{}", up.log());
    }

    // The remote gone: det degrades as a gone or unavailable worker, never a timeout, and no
    // frame waits out a deadline for it.
    drop(remote);
    let t0 = Instant::now();
    let mut reasons = Vec::new();
    while reasons.len() < 5 {
        let (outcome, ns) = step(&mut s, &mut exec);
        assert!(ns < 170_000_000, "a frame waited {} ms for a remote that is gone", ns / 1_000_000);
        if outcome.1.is_some() {
            reasons.push(outcome.1);
        }
        assert!(t0.elapsed() < Duration::from_secs(10), "det never degraded after its remote ended:\n{}", up.log());
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(
        reasons.iter().all(|w| matches!(w, Some(Degradation::WorkerGone | Degradation::WorkerUnavailable))),
        "{reasons:?}"
    );
    assert_eq!(s.state.bank.long.tools[det].timeouts, 0, "a gone remote is not a timeout");

    // A slow link (answers held 400 ms, the bridge waits 150): timeouts that degrade the frame.
    let slow = Remote::start(&path, "det", &endpoint, None, 400);
    let t0 = Instant::now();
    let mut last = (rec_none(), 0);
    while s.state.bank.long.tools[det].timeouts == 0 {
        last = step(&mut s, &mut exec);
        let outcome = last.0;
        assert!(
            matches!(
                outcome.1,
                None | Some(Degradation::WorkerGone | Degradation::WorkerUnavailable | Degradation::TimedOut)
            ),
            "{outcome:?}"
        );
        assert!(t0.elapsed() < Duration::from_secs(30), "no timeout over the slow link:\n{}", up.log());
        std::thread::sleep(Duration::from_millis(10));
    }
    assert_eq!(last.0.1, Some(Degradation::TimedOut));
    assert!(last.1 >= 150_000_000, "the frame waited the bridge's timeout ({} ms)", last.1 / 1_000_000);
    // The next frame, before the late answer (400 ms) is in: the bridge answers det's call at
    // once without sending it, so the frame degrades without waiting another timeout.
    let next = step(&mut s, &mut exec);
    assert_eq!(next.0.1, Some(Degradation::TimedOut));
    assert!(next.1 < 100_000_000, "a frame behind an unanswered call waited {} ms", next.1 / 1_000_000);
    drop(slow);

    // The other host back, fast: det runs again on a new bridge.
    let _fast = Remote::start(&path, "det", &endpoint, None, 0);
    let t0 = Instant::now();
    while step(&mut s, &mut exec).0 != (Some(Outcome::Ran), None) {
        assert!(t0.elapsed() < Duration::from_secs(30), "det not used again:\n{}", up.log());
        std::thread::sleep(Duration::from_millis(20));
    }
}
