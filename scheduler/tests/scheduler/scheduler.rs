//! The scheduler's per-frame rules, its determinism, forks, plans and the FPS calculator, on a
//! small stack in theoretical mode (tools in-process, charged the latency table).

use std::time::Duration;

use crate::common::{Shared, fixture, frames};
use drivingagent_scheduler::log::{FrameLog, Summary};
use drivingagent_scheduler::policy::{Fixed, PlanPolicy, PolicyContext, PolicyStats, Reply, ZeroShot};
use drivingagent_scheduler::{
    Degradation, InProcess, Outcome, PolicyCharge, ResolvedPlan, Scheduler, Settings, predicted_fps,
};
use drivingagent_schemas::{Action, SchedulePlan, ToolPlan};

/// The stack's settings with each plan-policy decision charged a fixed 0.01 ms, so that runs
/// are deterministic (a measured charge is wall time; see `charging` below).
fn settings(f: &crate::common::Fixture) -> Settings {
    Settings { policy_charge: PolicyCharge::Fixed(0.01), ..Settings::from_stack(&f.stack.stack.value.scheduler) }
}

fn idx(f: &crate::common::Fixture, name: &str) -> usize {
    f.graph.tool(name).unwrap()
}

/// Run `frames` through a scheduler; the deterministic log and the summary.
fn run(
    f: &crate::common::Fixture,
    policy: Box<dyn PlanPolicy>,
    stream: &[drivingagent_scheduler::StreamFrame],
    pause: Option<Duration>,
) -> (String, Summary) {
    let mut exec = InProcess::new(&f.stack, &f.graph).unwrap();
    let mut s = Scheduler::new(f.graph.clone(), settings(f), policy);
    let out = Shared::default();
    let mut log = FrameLog::new(&f.graph, Box::new(out.clone()), Box::new(std::io::sink())).unwrap();
    let mut rec = s.record();
    let mut sum = Summary::new(&f.graph);
    for fr in stream {
        s.step(&mut exec, fr, &mut rec);
        log.write(&f.graph, &rec, None).unwrap();
        sum.add(&rec, None);
        if let Some(p) = pause {
            std::thread::sleep(p);
        }
    }
    log.flush().unwrap();
    (out.text(), sum)
}

#[test]
fn every_frame_gets_a_control_output_and_a_plan_never_changes_the_frame_it_was_asked_on() {
    let f = fixture();
    let mut exec = InProcess::new(&f.stack, &f.graph).unwrap();
    let mut s = Scheduler::new(f.graph.clone(), settings(&f), Box::new(ZeroShot::default()));
    let mut rec = s.record();
    let mut asked_at = None;
    for fr in frames(60, 20) {
        s.step(&mut exec, &fr, &mut rec);
        assert!(rec.control_field.is_some(), "frame {}: no control output", fr.frame_id);
        // (The initial plan is made before the first frame and governs it.)
        if rec.plan_activated && fr.event_time_ns > 0 {
            let active = &s.state.bank.long.active;
            assert!(active.effective_from_ns > active.made_at_ns);
            assert!(active.made_at_ns < fr.event_time_ns, "a plan took effect on the frame it was asked on");
        }
        if rec.policy_called() {
            asked_at = Some(fr.event_time_ns);
        }
    }
    assert!(asked_at.is_some());
    assert!(s.state.policy_calls >= 2, "the policy is asked again when the plan goes stale");
    assert!(s.state.policy_calls < 60, "…but not every frame: {}", s.state.policy_calls);
}

#[test]
fn theoretical_mode_is_byte_identical_at_any_replay_speed() {
    let f = fixture();
    let stream = frames(50, 25);
    let (fast, _) = run(&f, Box::new(ZeroShot::default()), &stream, None);
    let (slow, _) = run(&f, Box::new(ZeroShot::default()), &stream, Some(Duration::from_millis(2)));
    assert_eq!(fast, slow);
    assert_eq!(fast.lines().count(), 51);
}

#[test]
fn a_fork_continues_exactly_like_the_original() {
    let f = fixture();
    let stream = frames(40, 40);
    let mut exec = InProcess::new(&f.stack, &f.graph).unwrap();
    let mut a = Scheduler::new(f.graph.clone(), settings(&f), Box::new(ZeroShot::default()));
    let mut rec = a.record();
    for fr in &stream[..17] {
        a.step(&mut exec, fr, &mut rec);
    }
    let mut b = a.fork().expect("zero-shot forks");
    let (mut ra, mut rb) = (a.record(), b.record());
    for fr in &stream[17..] {
        a.step(&mut exec, fr, &mut ra);
        b.step(&mut exec, fr, &mut rb);
        assert_eq!(
            (ra.plan_code.as_str(), &ra.outcome, &ra.control),
            (rb.plan_code.as_str(), &rb.outcome, &rb.control)
        );
        assert_eq!(ra.theoretical_ms, rb.theoretical_ms);
    }
    // A fork rolled out with another plan diverges from the same state.
    let mut c = a.fork().unwrap();
    let mut lite = vec![Action::Skip; f.graph.tools.len()];
    lite[idx(&f, "lite")] = Action::refresh(1);
    drivingagent_scheduler::oracle::install(&mut c, &lite, 0);
    let mut rc = c.record();
    c.step(&mut exec, &frames(1, 1)[0], &mut rc);
    assert_eq!(f.graph.fields[rc.control_field.unwrap()].name, "traj_lite");
}

/// Answers one valid plan, then one that skips every planner.
struct BadSecond {
    n: u32,
}

impl PlanPolicy for BadSecond {
    fn name(&self) -> &'static str {
        "bad-second"
    }
    fn request(&mut self, cx: &PolicyContext) -> Reply {
        self.n += 1;
        let tools = if self.n == 1 {
            vec![ToolPlan { tool: "det".into(), action: Action::refresh(2) }]
        } else {
            vec![
                ToolPlan { tool: "enc".into(), action: Action::Skip },
                ToolPlan { tool: "lite".into(), action: Action::Skip },
                ToolPlan { tool: "nosuch".into(), action: Action::Reuse },
            ]
        };
        Reply::Plan(SchedulePlan {
            made_at_ns: cx.now_ns,
            effective_from_ns: cx.now_ns + 1,
            fps_requirement: None,
            tools,
            rationale: None,
        })
    }
    fn stats(&self) -> PolicyStats {
        PolicyStats::default()
    }
    fn fork(&self) -> Option<Box<dyn PlanPolicy>> {
        None
    }
}

#[test]
fn an_invalid_plan_is_rejected_with_its_reasons_and_the_last_valid_plan_stays() {
    let f = fixture();
    let mut exec = InProcess::new(&f.stack, &f.graph).unwrap();
    let mut st = settings(&f);
    st.min_plan_interval_ns = 0;
    let mut s = Scheduler::new(f.graph.clone(), st, Box::new(BadSecond { n: 0 }));
    let mut rec = s.record();
    let mut rejected = None;
    for fr in frames(30, 30) {
        s.step(&mut exec, &fr, &mut rec);
        assert!(rec.control_field.is_some());
        if let Some(why) = &rec.plan_rejected {
            rejected = Some(why.to_string());
        }
    }
    let why = rejected.expect("the second plan is rejected");
    assert!(why.contains("unknown tool `nosuch`"), "{why}");
    assert!(
        why.contains("tool `det` is not skipped but its required input `feat` comes from skipped tool `enc`"),
        "{why}"
    );
    assert!(why.contains("no frame would get a control output"), "{why}");
    let active = &s.state.bank.long.active;
    assert_eq!(active.actions[idx(&f, "det")], Action::refresh(2));
    assert_eq!(active.source, "bad-second");
    assert!(s.state.bank.long.plans_rejected >= 1);
}

#[test]
fn reuse_only_while_valid_then_the_tool_degrades_to_skip_and_its_consumer_reads_zeros() {
    let f = fixture();
    let stream = frames(8, 8);
    let mut exec = InProcess::new(&f.stack, &f.graph).unwrap();
    let mut s = Scheduler::new(f.graph.clone(), settings(&f), Box::new(ZeroShot::default()));
    let mut rec = s.record();
    let det = idx(&f, "det");
    // Frame 0 under defaults refreshes everything; then det is only reused.
    s.step(&mut exec, &stream[0], &mut rec);
    assert_eq!(rec.outcome[det].0, Some(Outcome::Ran));
    let mut only_reuse = vec![Action::refresh(1); f.graph.tools.len()];
    only_reuse[det] = Action::Reuse;
    drivingagent_scheduler::oracle::install(&mut s, &only_reuse, stream[1].event_time_ns);
    let mut seen = Vec::new();
    for fr in &stream[1..5] {
        s.step(&mut exec, fr, &mut rec);
        seen.push(rec.outcome[det]);
    }
    // det is valid for 1000 ms: reused at +0.5 s and +1.0 s, then skipped as invalid.
    assert_eq!(seen[0], (Some(Outcome::Reused), None));
    assert_eq!(seen[1], (Some(Outcome::Reused), None));
    assert_eq!(seen[2], (Some(Outcome::Skipped), Some(Degradation::CacheInvalid)));
    assert!(rec.control_field.is_some(), "the planner still runs, reading zeros for its optional input");
}

#[test]
fn a_background_refresh_lands_by_event_time_and_is_not_dispatched_twice() {
    let f = fixture();
    let mut table = f.stack.latency.value.clone();
    table.entries.iter_mut().find(|e| e.tool == "slow").unwrap().latency_ms = 1200.0; // lands 3 frames later
    let g = std::sync::Arc::new(drivingagent_scheduler::Graph::new(&f.stack, Some(&table)).unwrap());
    let mut exec = InProcess::new(&f.stack, &g).unwrap();
    let mut s = Scheduler::new(
        g.clone(),
        settings(&f),
        Box::new(Fixed { actions: vec![Action::refresh(1); g.tools.len()], label: "every-frame" }),
    );
    let slow = g.tool("slow").unwrap();
    let mut rec = s.record();
    let mut log = Vec::new();
    for fr in frames(8, 8) {
        s.step(&mut exec, &fr, &mut rec);
        log.push((rec.outcome[slow], rec.landed));
    }
    assert_eq!(log[0].0, (Some(Outcome::Dispatched), None));
    assert_eq!(log[1].0, (Some(Outcome::Skipped), Some(Degradation::RefreshInFlight)));
    assert_eq!(log[2].0.1, Some(Degradation::RefreshInFlight));
    // Dispatched at 0.0 s, 1.2 s later: lands at the frame of 1.5 s (frame 3), reused there.
    assert_eq!(log[3], ((Some(Outcome::Dispatched), None), 1));
    assert_eq!(log[6], ((Some(Outcome::Dispatched), None), 1));
    assert_eq!(s.state.bank.long.tools[slow].completions, 2);
}

#[test]
fn the_fps_calculator_predicts_from_the_latency_table_and_the_modes() {
    let f = fixture();
    let g = &f.graph;
    let mut p = ResolvedPlan::defaults(g);
    p.actions = g
        .tools
        .iter()
        .map(|t| match t.name.as_str() {
            "enc" | "plan" => Action::refresh(1),
            "det" => Action::refresh(2),
            "slow" => Action::refresh(4),
            _ => Action::Skip,
        })
        .collect();
    // 10 + 10 + 40/2 + 300/4 = 115 ms per frame.
    assert!((predicted_fps(g, &p) - 1000.0 / 115.0).abs() < 1e-9);
    // And the run charges exactly that on average once the periods have cycled (its policy's
    // decisions charged nothing here).
    let mut exec = InProcess::new(&f.stack, &f.graph).unwrap();
    let st = Settings { policy_charge: PolicyCharge::Fixed(0.0), ..settings(&f) };
    let mut s = Scheduler::new(f.graph.clone(), st, Box::new(Fixed { actions: p.actions.clone(), label: "fixed" }));
    let (mut rec, mut sum) = (s.record(), Summary::new(g));
    for fr in &frames(41, 41) {
        s.step(&mut exec, fr, &mut rec);
        sum.add(&rec, None);
    }
    let steady: f64 = sum.frame_ms[1..41].iter().sum::<f64>() / 40.0;
    assert!((steady - 115.0).abs() < 1e-9, "{steady}");
}

#[test]
fn zero_shot_meets_a_tight_requirement_by_switching_planner() {
    let f = fixture();
    let mut st = settings(&f);
    st.fps_requirement = 40.0; // 25 ms per frame: enc + plan (20 ms) fits, det does not
    let mut exec = InProcess::new(&f.stack, &f.graph).unwrap();
    let mut s = Scheduler::new(f.graph.clone(), st.clone(), Box::new(ZeroShot::default()));
    let mut rec = s.record();
    let mut sum = Summary::new(&f.graph);
    for fr in frames(40, 40) {
        s.step(&mut exec, &fr, &mut rec);
        sum.add(&rec, None);
    }
    assert!(rec.predicted_fps >= 40.0 - 1e-9, "{}", rec.predicted_fps);
    // The external tool's first run (300 ms) is the only excess over 40 frames.
    assert!(sum.avg_fps() >= 36.0, "{}", sum.avg_fps());
    st.fps_requirement = 60.0; // 16.7 ms: enc + plan (20 ms) do not fit, lite (15 ms) does
    let mut s = Scheduler::new(f.graph.clone(), st, Box::new(ZeroShot::default()));
    for fr in frames(10, 10) {
        s.step(&mut exec, &fr, &mut rec);
    }
    assert_eq!(f.graph.fields[rec.control_field.unwrap()].name, "traj_lite");
}

#[test]
fn an_output_valid_until_its_inputs_change_is_reused_until_they_do() {
    let f = fixture();
    let slow_profile = f.path.with_file_name("slow.ron");
    let text = std::fs::read_to_string(&slow_profile).unwrap();
    assert!(text.contains("MaxAgeMs(1500.0)"));
    std::fs::write(&slow_profile, text.replace("MaxAgeMs(1500.0)", "UntilInputsChange")).unwrap();
    let stack = drivingagent_schemas::load_stack(&f.path, None).unwrap();
    let g = std::sync::Arc::new(drivingagent_scheduler::Graph::new(&stack, None).unwrap());
    let slow = g.tool("slow").unwrap();
    let mut exec = InProcess::new(&stack, &g).unwrap();
    let mut s = Scheduler::new(g.clone(), settings(&f), Box::new(ZeroShot::default()));
    let mut rec = s.record();
    // x stays the same for 8 frames (4 s, beyond any age limit), then changes.
    let mut stream = frames(12, 12);
    for fr in stream.iter_mut() {
        if fr.frame_id < 8 {
            fr.fields[0] = vec![0.5; 8].into();
        }
    }
    s.step(&mut exec, &stream[0], &mut rec); // everything refreshed, slow dispatched
    let mut reuse = vec![Action::refresh(1); g.tools.len()];
    reuse[slow] = Action::Reuse;
    drivingagent_scheduler::oracle::install(&mut s, &reuse, stream[1].event_time_ns);
    let mut seen = Vec::new();
    for fr in &stream[1..10] {
        s.step(&mut exec, fr, &mut rec);
        seen.push(rec.outcome[slow]);
    }
    // Landed at frame 1 (300 ms), reused through frame 7, invalid once x changed at frame 8.
    assert!(seen[..7].iter().all(|o| *o == (Some(Outcome::Reused), None)), "{seen:?}");
    assert_eq!(seen[7], (Some(Outcome::Skipped), Some(Degradation::CacheInvalid)));
}

#[test]
fn a_tool_is_refreshed_only_while_its_activation_signal_reaches_the_threshold() {
    let f = fixture();
    let det_profile = f.path.with_file_name("det.ron");
    let text = std::fs::read_to_string(&det_profile).unwrap();
    let from = "signal: \"always\",\n        default_mode: Refresh,\n        default_threshold: 0.0,";
    assert!(text.contains(from), "{text}");
    let to = "signal: \"speed\",\n        default_mode: Refresh,\n        default_threshold: 5.0,";
    std::fs::write(&det_profile, text.replace(from, to)).unwrap();
    let stack = drivingagent_schemas::load_stack(&f.path, None).unwrap();
    let g = std::sync::Arc::new(drivingagent_scheduler::Graph::new(&stack, None).unwrap());
    let det = g.tool("det").unwrap();
    assert_eq!(g.tools[det].gate, Some((g.field("speed").unwrap(), 5.0)));
    let mut exec = InProcess::new(&stack, &g).unwrap();
    let all = vec![Action::refresh(1); g.tools.len()];
    let mut s = Scheduler::new(g.clone(), settings(&f), Box::new(Fixed { actions: all, label: "every-frame" }));
    let mut rec = s.record();
    for fr in frames(20, 20) {
        s.step(&mut exec, &fr, &mut rec);
        let speed = fr.fields[1][0];
        let (o, why) = rec.outcome[det];
        assert_eq!(why, None, "gating is the profile's policy, not a degradation");
        if speed >= 5.0 {
            assert_eq!(o, Some(Outcome::Ran), "speed {speed}");
        } else {
            assert_ne!(o, Some(Outcome::Ran), "speed {speed}");
        }
    }
    assert!(s.state.bank.long.tools[det].gated > 0);
}

/// The memory bank keeps a frame's stream fields by reference: after a step it holds the very
/// buffers the source filled, and a source that refills one `StreamFrame` gets back the
/// buffers the bank let go of (two buffers per field, in turn; nothing copied or allocated).
#[test]
fn the_bank_holds_the_frames_own_buffers_and_the_source_refills_the_ones_let_go_of() {
    let f = fixture();
    let g = &f.graph;
    let mut exec = InProcess::new(&f.stack, g).unwrap();
    let mut s = Scheduler::new(g.clone(), settings(&f), Box::new(ZeroShot::default()));
    let mut rec = s.record();
    let stream = frames(6, 6);
    let mut sf = drivingagent_scheduler::StreamFrame::default();
    let mut seen = std::collections::HashSet::new();
    for fr in &stream {
        sf.frame_id = fr.frame_id;
        sf.event_time_ns = fr.event_time_ns;
        sf.first_of_scene = fr.first_of_scene;
        sf.set_field_count(fr.fields.len());
        for (k, v) in fr.fields.iter().enumerate() {
            sf.field_mut(k).extend_from_slice(v);
        }
        seen.insert(sf.fields[0].as_ptr() as usize);
        s.step(&mut exec, &sf, &mut rec);
        for (k, &field) in g.stream.iter().enumerate() {
            let held = s.state.bank.long.entries[field].stream.as_ref().expect("a stream field is held");
            assert!(std::sync::Arc::ptr_eq(held, &sf.fields[k]), "field {k}: the bank holds a copy, not the frame");
            assert_eq!(s.state.bank.long.entries[field].values(), &fr.fields[k][..]);
        }
    }
    // Frame 0 allocates a buffer, frame 1 a second; from then on the two alternate.
    assert_eq!(seen.len(), 2, "the source's buffers for field 0: {seen:?}");
    // The same frame stepped by a second scheduler (a fork, a comparison) is shared, not moved.
    let mut t = Scheduler::new(g.clone(), settings(&f), Box::new(ZeroShot::default()));
    let mut rt = t.record();
    let mut exec2 = InProcess::new(&f.stack, g).unwrap();
    t.step(&mut exec2, &stream[0], &mut rt);
    s.step(&mut exec, &stream[0], &mut rec);
    let field = g.stream[0];
    assert!(std::sync::Arc::ptr_eq(
        t.state.bank.long.entries[field].stream.as_ref().unwrap(),
        s.state.bank.long.entries[field].stream.as_ref().unwrap()
    ));
}

/// A frame whose field does not have the declared number of values is a caller's error, named.
#[test]
#[should_panic(expected = "stream field `x` of frame 0: the stack declares 8 values")]
fn a_stream_field_of_the_wrong_length_is_named() {
    let f = fixture();
    let mut exec = InProcess::new(&f.stack, &f.graph).unwrap();
    let mut s = Scheduler::new(f.graph.clone(), settings(&f), Box::new(ZeroShot::default()));
    let mut rec = s.record();
    let bad = drivingagent_scheduler::StreamFrame::new(0, 0, true, vec![vec![0.0; 5], vec![5.0]]);
    s.step(&mut exec, &bad, &mut rec);
}

/// Per frame, which tools refreshed (ran inline or were dispatched) and the frame's charge.
fn refreshes(f: &crate::common::Fixture, st: Settings, actions: Vec<Action>, n: usize) -> Vec<(Vec<usize>, f64)> {
    refreshes_in_scenes(f, st, actions, n, n)
}

/// As [`refreshes`], over scenes of `per_scene` frames.
fn refreshes_in_scenes(
    f: &crate::common::Fixture,
    st: Settings,
    actions: Vec<Action>,
    n: usize,
    per_scene: usize,
) -> Vec<(Vec<usize>, f64)> {
    let mut exec = InProcess::new(&f.stack, &f.graph).unwrap();
    let mut s = Scheduler::new(f.graph.clone(), st, Box::new(Fixed { actions, label: "fixed" }));
    let mut rec = s.record();
    frames(n, per_scene)
        .iter()
        .map(|fr| {
            s.step(&mut exec, fr, &mut rec);
            let ran = (0..f.graph.tools.len())
                .filter(|&t| matches!(rec.outcome[t].0, Some(Outcome::Ran | Outcome::Dispatched)))
                .collect();
            (ran, rec.theoretical_ms - rec.policy_ms)
        })
        .collect()
}

/// Every tool of the fixture: enc and plan every frame, the given periods for the others.
fn periods(f: &crate::common::Fixture, det: Option<u32>, lite: Option<u32>, slow: Option<u32>) -> Vec<Action> {
    let of = |p: Option<u32>| p.map_or(Action::Skip, Action::refresh);
    f.graph
        .tools
        .iter()
        .map(|t| match t.name.as_str() {
            "det" => of(det),
            "lite" => of(lite),
            "slow" => of(slow),
            _ => Action::refresh(1),
        })
        .collect()
}

#[test]
fn a_plan_s_periodic_refreshes_get_the_phases_that_make_fps_per_frame_most_even() {
    let f = fixture();
    let (det, lite, slow) = (idx(&f, "det"), idx(&f, "lite"), idx(&f, "slow"));
    // The memory bank of a scheduler that has run nothing yet (no tool refreshed, no gate).
    let never = Scheduler::new(f.graph.clone(), settings(&f), Box::new(ZeroShot::default())).state.bank.long;
    let phase = |a: &Action| match a {
        Action::Refresh { phase_frames, .. } => *phase_frames,
        _ => None,
    };
    // det (40 ms) and lite (15 ms) every other frame, on top of 20 ms every frame: apart the
    // frames cost 60 and 35 ms, together 75 and 20 — apart is more even.
    let mut a = periods(&f, Some(2), Some(2), None);
    drivingagent_scheduler::fps::stagger(&f.graph, &mut a, &never);
    assert_eq!((phase(&a[det]), phase(&a[lite])), (Some(0), Some(1)));
    assert_eq!(drivingagent_scheduler::fps::phased_frame_ms(&f.graph, &a, 2), [60.0, 35.0]);
    // slow (300 ms) every fourth frame and det every other: kept together (360, 20, 60, 20 ms
    // varies less in FPS than 320, 60, 20, 60: one slow frame rather than three medium ones).
    let mut b = periods(&f, Some(2), None, Some(4));
    drivingagent_scheduler::fps::stagger(&f.graph, &mut b, &never);
    assert_eq!((phase(&b[det]), phase(&b[slow])), (Some(0), Some(0)));
    // The phases depend on the plan, not on when it came: the same after tools have run.
    let mut last = never.clone();
    last.tools[slow].last_refresh_step = Some(6);
    last.tools[det].last_refresh_step = Some(3);
    let mut c = periods(&f, Some(2), None, Some(4));
    drivingagent_scheduler::fps::stagger(&f.graph, &mut c, &last);
    assert_eq!(c, b);
    // A run: with the phases det and lite never refresh on the same frame once det reached its
    // phase; without them (the default) they always do. Same work on average, FPS per frame
    // more even.
    let st = Settings { policy_charge: PolicyCharge::Fixed(0.0), ..settings(&f) };
    assert!(!st.stagger_phases);
    let on = refreshes(&f, Settings { stagger_phases: true, ..st.clone() }, periods(&f, Some(2), Some(2), None), 44);
    let off = refreshes(&f, st, periods(&f, Some(2), Some(2), None), 44);
    let steady = |log: &[(Vec<usize>, f64)]| log[4..44].to_vec();
    let together =
        |log: &[(Vec<usize>, f64)]| steady(log).iter().filter(|(r, _)| r.contains(&det) && r.contains(&lite)).count();
    assert_eq!((together(&on), together(&off)), (0, 20), "{on:?}\n{off:?}");
    let cv = |log: &[(Vec<usize>, f64)]| {
        let mut sum = Summary::new(&f.graph);
        sum.frame_ms = steady(log).iter().map(|(_, ms)| *ms).collect();
        sum.frames = sum.frame_ms.len() as u64;
        (sum.avg_fps(), sum.cv_per_frame())
    };
    let ((fps_on, cv_on), (fps_off, cv_off)) = (cv(&on), cv(&off));
    assert!((fps_on - fps_off).abs() < 1e-9, "{fps_on} {fps_off}");
    assert!(cv_on < 0.5 * cv_off, "σ/μ per frame with phases {cv_on:.3}, without {cv_off:.3}");
}

#[test]
fn a_phase_the_plan_gives_is_kept_and_a_refresh_missed_on_its_frame_runs_on_the_next() {
    use drivingagent_scheduler::plan::refresh_due;
    // Period 4, phase 1, last run on frame 1 (on the phase): due on 5, and still on 6 and 7 if
    // it could not run on 5.
    assert!(!refresh_due(4, Some(1), Some(1), 4));
    assert!(refresh_due(4, Some(1), Some(1), 5) && refresh_due(4, Some(1), Some(1), 7));
    // Moved to a new phase: the first frame of it more than half a period after the last run.
    let first_due = |phase| (1..20).find(|&fr| refresh_due(4, Some(phase), Some(0), fr)).unwrap();
    assert_eq!([0, 1, 2, 3].map(first_due), [4, 5, 6, 3]);
    // Never run: due at once; without a phase: period frames after the last run.
    assert!(refresh_due(4, Some(1), None, 0));
    assert!(!refresh_due(4, None, Some(3), 6) && refresh_due(4, None, Some(3), 7));
    // A plan's own phase is not replaced by the scheduler's.
    let f = fixture();
    let det = idx(&f, "det");
    let mut actions: Vec<Action> = f
        .graph
        .tools
        .iter()
        .map(|t| if t.name == "slow" || t.name == "lite" { Action::Skip } else { Action::refresh(1) })
        .collect();
    actions[det] = Action::Refresh { period_frames: 3, phase_frames: Some(2) };
    let log = refreshes(&f, settings(&f), actions, 12);
    let det_frames: Vec<usize> = (0..12).filter(|&i| log[i].0.contains(&det)).collect();
    assert_eq!(det_frames, [0, 2, 5, 8, 11]);
}

#[test]
fn a_scene_start_refreshes_the_control_families_tools_at_once_and_external_tools_keep_their_cadence() {
    let f = fixture();
    let (det, slow) = (idx(&f, "det"), idx(&f, "slow"));
    assert!(f.graph.external[slow] && !f.graph.external[det], "slow feeds no planner, det feeds plan");
    let actions = periods(&f, Some(3), None, Some(4));
    // Three scenes of 10 frames: det (plan's family) starts over on each scene's first frame;
    // slow (external) runs every 4 frames of the stream, scene starts or not.
    let log = refreshes_in_scenes(&f, settings(&f), actions.clone(), 30, 10);
    let ran = |t: usize| (0..30).filter(|&i| log[i].0.contains(&t)).collect::<Vec<_>>();
    assert_eq!(ran(det), [0, 3, 6, 9, 10, 13, 16, 19, 20, 23, 26, 29]);
    assert_eq!(ran(slow), [0, 4, 8, 12, 16, 20, 24, 28]);
    // So the stream costs what the FPS calculator predicts for slow: one run per period.
    let one_scene = refreshes_in_scenes(&f, settings(&f), actions, 30, 30);
    let slow_runs = |l: &[(Vec<usize>, f64)]| l.iter().filter(|r| r.0.contains(&slow)).count();
    assert_eq!(slow_runs(&log), slow_runs(&one_scene));
}
