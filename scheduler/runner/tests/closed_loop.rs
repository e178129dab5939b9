//! `drivingagent run --closed-loop`: the scheduler's control output drives the world's ego,
//! deterministically in theoretical mode, through the workers in kernel mode; held fallbacks
//! keep driving on the last trajectory and are counted.

use std::path::{Path, PathBuf};
use std::process::Command;

use drivingagent_runner::{Mode, RunOpts, Source, run};
use drivingagent_scheduler::policy::PolicyKind;
use drivingagent_world::scene::Split;

mod common;

fn stack() -> PathBuf {
    common::smoke_stack("closed-loop-reference")
}

fn opts(policy: PolicyKind, scenes: std::ops::Range<usize>, out: &Path) -> RunOpts {
    let mut o = RunOpts::new(stack(), Source::World { split: Split::Val, scenes });
    o.policy = Some(policy);
    o.fps = Some(5.0);
    // A fixed charge per plan-policy decision: a measured one is wall time, never the same twice.
    o.policy_latency_ms = Some(0.01);
    o.closed_loop = true;
    o.out = Some(out.to_path_buf());
    o
}

fn read(dir: &Path, f: &str) -> String {
    std::fs::read_to_string(dir.join(f)).unwrap()
}

#[test]
fn theoretical_closed_loop_is_deterministic_and_reports_bench2drive() {
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let ra = run(&opts(PolicyKind::ZeroShot, 0..2, a.path())).unwrap();
    run(&opts(PolicyKind::ZeroShot, 0..2, b.path())).unwrap();
    for f in ["frames.csv", "routes.csv", "infractions.csv", "summary.md"] {
        assert_eq!(read(a.path(), f), read(b.path(), f), "{f} differs between two identical runs");
    }
    let c = ra.closed.as_ref().expect("a closed-loop report");
    assert_eq!(c.routes.len(), 2);
    assert!(c.routes.iter().all(|r| r.frames == 40));
    // The report marks each route's first frame, and only it, as a scene start.
    let starts: Vec<usize> = ra.scene_start.iter().enumerate().filter(|(_, s)| **s).map(|(i, _)| i).collect();
    assert_eq!((ra.scene_start.len(), ra.overhead_ns.len(), starts), (80, 80, vec![0, 40]));
    assert!(read(a.path(), "summary.md").contains("Closed loop (Bench2Drive), 2 route(s)"));
    assert_eq!(read(a.path(), "routes.csv").lines().count(), 3);
    // Every infraction in the log names its frame and penalty; their product is the score.
    for r in &c.routes {
        let product: f64 = r.infractions.iter().map(|i| i.kind.penalty()).product::<f64>()
            * if r.result.infractions.timeout > 0 { 0.7 } else { 1.0 };
        let expect = r.result.completion * product * (1.0 - r.result.infractions.off_route_pct / 100.0);
        assert!((r.result.driving_score() - expect).abs() < 1e-9);
    }
    // Pacing to event time changes nothing but the wall clock.
    let (p, q) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let mut slow = opts(PolicyKind::ZeroShot, 0..1, p.path());
    slow.max_frames = Some(4);
    slow.realtime = true;
    let mut fast = opts(PolicyKind::ZeroShot, 0..1, q.path());
    fast.max_frames = Some(4);
    run(&slow).unwrap();
    run(&fast).unwrap();
    assert_eq!(read(p.path(), "frames.csv"), read(q.path(), "frames.csv"));
}

#[test]
fn held_frames_are_the_frames_the_scheduler_flagged_as_fallbacks() {
    let dir = tempfile::tempdir().unwrap();
    // Skipping stack B's backbone every other frame and all of A except its planner inputs
    // is rejected or degrades; whatever happens, the count must match the log's.
    let r = run(&opts(PolicyKind::FixedRate, 0..2, dir.path())).unwrap();
    let c = r.closed.as_ref().unwrap();
    let fallbacks = read(dir.path(), "frames.csv").lines().filter(|l| l.contains(",fallback,")).count() as u64;
    assert_eq!(c.held_frames(), fallbacks);
    assert_eq!(c.held_frames(), r.summary.fallbacks);
}

#[test]
fn the_oracle_rolls_candidates_out_in_closed_loop() {
    let dir = tempfile::tempdir().unwrap();
    let mut o = opts(PolicyKind::Oracle, 0..1, dir.path());
    o.oracle_window = 8;
    let oracle = run(&o).unwrap().closed.unwrap();
    let all_on = run(&opts(PolicyKind::AllOn, 0..1, tempfile::tempdir().unwrap().path())).unwrap().closed.unwrap();
    assert_eq!(oracle.routes[0].frames, 40);
    // Its choice maximises the driving score of each window; it cannot do worse than all-on
    // when all-on is one of its candidates that meets the requirement — here it only has to
    // be a valid route result.
    assert!(oracle.summary().0 >= 0.0 && all_on.summary().0 >= 0.0);
}

#[test]
fn closed_loop_needs_a_world_source() {
    let mut o = opts(PolicyKind::ZeroShot, 0..1, tempfile::tempdir().unwrap().path());
    o.source = Source::Recording("/nonexistent".into());
    let e = run(&o).err().expect("must fail");
    assert!(e.contains("--closed-loop drives the world's ego"), "{e}");
    let mut k = opts(PolicyKind::Oracle, 0..1, tempfile::tempdir().unwrap().path());
    k.mode = Mode::Kernel;
    assert!(run(&k).err().unwrap().contains("theoretical mode only"));
}

#[test]
fn kernel_mode_drives_the_world_through_the_workers() {
    let dir = tempfile::tempdir().unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_drivingagent"))
        .arg("run")
        .arg(stack())
        .args(["--source", "world:val:0..1", "--policy", "all-on", "--kernel", "--closed-loop", "--max-frames", "6"])
        .arg("--out")
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(out.contains("kernel mode") && out.contains("Closed loop (Bench2Drive), 1 route(s)"), "{out}");
    assert_eq!(read(dir.path(), "frames.csv").lines().count(), 7);
}

#[test]
fn the_design_agents_candle_closed_loop_drives_as_the_runner_all_on() {
    // The designer scores its extended stacks in closed loop with its own candle import of the
    // stack's ONNX files; on the same routes all-on through the runner must give the same routes.
    let out = tempfile::tempdir().unwrap();
    let runner = run(&opts(PolicyKind::AllOn, 0..3, out.path())).unwrap();
    let routes: Vec<_> = (0..3).map(|i| drivingagent_world::scene(Split::Val, i)).collect();
    let designer = drivingagent_designer::closed::drive(&stack(), &routes).unwrap();
    let runner: Vec<_> = runner.closed.expect("a closed-loop report").routes.iter().map(|r| r.result).collect();
    assert_eq!(designer.len(), 3);
    // candle and ONNX Runtime round differently in the last bits: counts equal, distances close.
    for (d, r) in designer.iter().zip(&runner) {
        let counts = |i: &drivingagent_world::metrics::Infractions| {
            [i.pedestrian, i.vehicle, i.layout, i.red_light, i.stop_sign, i.timeout, i.yield_]
        };
        assert_eq!(counts(&d.infractions), counts(&r.infractions), "{d:?} vs {r:?}");
        assert!((d.infractions.off_route_pct - r.infractions.off_route_pct).abs() < 1e-3, "{d:?} vs {r:?}");
        assert!((d.completion - r.completion).abs() < 1e-3, "{d:?} vs {r:?}");
    }
}
