//! The learned policy and its trainer on the fixture stack (two control families, an optional
//! input, an external async tool): every decoded plan is valid, the log-probability is the
//! same through candle and through the exported model, the anchors are the paper's, training
//! is deterministic and resumes exactly, bad checkpoints and mismatched models are named.

use std::sync::Arc;

use drivingagent_learn::{
    Anchors, GrpoSettings, LearnError, Point, Reference, RequirementOver, Rng, Stream, fill_externals, oracle_samples,
    policy_model, train, training_log_prob,
};
use drivingagent_nn::OnnxInspector;
use drivingagent_scheduler::learned::{FEATURES, Learned, PolicySpace, argmax};
use drivingagent_scheduler::log::FrameMetric;
use drivingagent_scheduler::policy::{PlanPolicy, ZeroShot};
use drivingagent_scheduler::{Graph, InProcess, ResolvedPlan, Scheduler, Settings, StreamFrame};
use drivingagent_schemas::{Action, LoadedStack, SchedulePlan, ToolPlan, load_stack};

fn fixture() -> (tempfile::TempDir, LoadedStack, Arc<Graph>) {
    let dir = tempfile::tempdir().unwrap();
    let path = drivingagent_nn::fixtures::write_sched_stack(dir.path(), "learn-fixture").unwrap();
    let stack = load_stack(&path, Some(&OnnxInspector)).unwrap();
    let g = Arc::new(Graph::new(&stack, None).unwrap());
    (dir, stack, g)
}

/// Three scenes of 24 frames whose `x` changes at a scene-specific rate.
fn frames() -> (Vec<StreamFrame>, Vec<usize>) {
    let (mut f, mut scene) = (Vec::new(), Vec::new());
    for s in 0..3 {
        for i in 0..24 {
            f.push(StreamFrame::new(
                (s * 24 + i) as u64,
                (s * 100 + i) as u64 * 500_000_000,
                i == 0,
                vec![(0..8).map(|j| (((i * (s + 1) + j) % 7) as f32 * 0.1).sin()).collect(), vec![5.0]],
            ));
            scene.push(s);
        }
    }
    (f, scene)
}

/// A quality that prefers a control output close to a frame-dependent target.
fn score(i: usize, control: &[f32]) -> Option<FrameMetric> {
    let target = (i % 5) as f32 * 0.05;
    let e = control.iter().map(|c| (c - target).abs()).sum::<f32>() as f64 / control.len() as f64;
    Some(FrameMetric { l2: [e; 3], collision: [0.0; 3], collision_exact: [0.0; 3] })
}

fn small() -> GrpoSettings {
    GrpoSettings {
        group: 4,
        horizon: 4,
        stride: 4,
        epochs: 1,
        sft_epochs: 10,
        calibration: vec![5.0, 20.0, 40.0, 80.0],
        requirements: vec![20.0, 40.0],
        eps_fps: 1.0,
        checkpoint_every: 3,
        ..Default::default()
    }
}

#[test]
fn every_decoded_plan_is_valid_and_its_log_probability_is_exact() {
    let (_d, _stack, g) = fixture();
    let space = PolicySpace::of(&g);
    let mut rng = Rng(3);
    for _ in 0..500 {
        let logits: Vec<f32> = (0..space.logits_len()).map(|_| (rng.unit() * 8.0 - 4.0) as f32).collect();
        let d = space.decode(&logits, &mut |p| rng.pick(p));
        let plan = SchedulePlan {
            made_at_ns: 0,
            effective_from_ns: 1,
            fps_requirement: Some(10.0),
            tools: g
                .tools
                .iter()
                .zip(space.actions(&d))
                .map(|(t, a)| ToolPlan { tool: t.name.clone(), action: a })
                .collect(),
            rationale: None,
        };
        ResolvedPlan::resolve(&g, &plan, "test").unwrap_or_else(|e| panic!("invalid sampled plan {d:?}: {e}"));
        assert!((space.log_prob(&logits, &d) - d.logp).abs() < 1e-9);
        assert!(d.logp <= 0.0);
    }
    // Greedy decoding is the most probable choice at every decision.
    let logits: Vec<f32> = (0..space.logits_len()).map(|i| (i % 3) as f32).collect();
    let d = space.decode(&logits, &mut |p| argmax(p));
    let again = space.decode(&logits, &mut |p| argmax(p));
    assert_eq!(d, again);
}

#[test]
fn a_zero_shot_plan_maps_to_the_nearest_period_in_log_scale() {
    let (_d, _stack, g) = fixture();
    let space = PolicySpace::of(&g);
    // Every tool refreshed every frame but tool `t` at period `p`: what π_ref's target gives `t`.
    let period_of = |t: usize, p: u32| {
        let mut actions = vec![Action::refresh(1); g.tools.len()];
        actions[t] = Action::refresh(p);
        space.actions(&space.nearest(&actions))[t].period()
    };
    // A tool the masks leave free (not an essential tool of the chosen family, held at 1).
    let t = (0..g.tools.len()).find(|&t| period_of(t, 3) == Some(3)).expect("a tool free to take period 3");
    // 3 and 12 are choices; in log scale 5 is nearer 6 than 4, 14 nearer 16 than 12; 154 is
    // past the longest.
    for (p, want) in [(1, 1), (2, 2), (5, 6), (12, 12), (14, 16), (40, 32), (154, 32)] {
        assert_eq!(period_of(t, p), Some(want), "period {p}");
    }
}

#[test]
fn the_training_path_and_the_exported_model_agree_on_log_probabilities() {
    let (dir, _stack, g) = fixture();
    let space = PolicySpace::of(&g);
    let def = policy_model(&space, 16);
    let w = def.init_weights(5);
    let path = dir.path().join("p.onnx");
    def.write_onnx(&w, &path).unwrap();
    let mut ort = drivingagent_runtime::OrtModel::load(&path, 1).unwrap();
    let mut rng = Rng(9);
    for _ in 0..20 {
        let x: Vec<f32> = (0..FEATURES).map(|_| (rng.unit() * 2.0 - 1.0) as f32).collect();
        let out = ort.run_f32(&[("context", &[1, FEATURES as u64], &x)]).unwrap();
        let logits = &out[0].2;
        let d = space.decode(logits, &mut |p| rng.pick(p));
        let candle = training_log_prob(&def, &w, &space, &x, &d).unwrap();
        assert!((candle - d.logp).abs() < 1e-4, "candle {candle} vs ONNX Runtime {}", d.logp);
    }
}

#[test]
fn anchors_are_the_closest_line_on_or_above_every_point() {
    let p = |fps, quality| Point { fps, quality };
    let pts = [p(2.0, -0.5), p(4.0, -0.55), p(6.0, -0.7), p(8.0, -0.9)];
    let a = Anchors::fit(&pts, 0.5).unwrap();
    for q in &pts {
        assert!(a.line(q.fps) >= q.quality - 1e-12);
    }
    // Lines on or above every point: through (2, −0.5)–(4, −0.55) (mean gap 0.0875) and
    // (4, −0.55)–(6, −0.7) (at 2: −0.4, at 8: −0.85; mean gap 0.0375): the second is closer.
    assert_eq!((a.a.fps, a.c.fps), (4.0, 6.0));
    assert_eq!(a.clip(1.0), 4.0);
    assert_eq!(a.clip(9.0), 6.0);
    // Anchors nearer than ε_F are not allowed; with every pair too close the error lists the points.
    let e = Anchors::fit(&[p(2.0, -0.5), p(2.1, -0.4)], 0.5).unwrap_err().to_string();
    assert!(
        e.contains("no calibration anchor pair") && e.contains("(2.000, -0.5000)") && e.contains("(2.100, -0.4000)"),
        "{e}"
    );
}

fn run_training(
    g: &Arc<Graph>,
    stack: &LoadedStack,
    out: &std::path::Path,
    stop: Option<usize>,
) -> Result<drivingagent_learn::TrainReport, LearnError> {
    train_with(g, stack, &small(), out, stop)
}

/// Train on the fixture's frames with `set` into `out`.
fn train_with(
    g: &Arc<Graph>,
    stack: &LoadedStack,
    set: &GrpoSettings,
    out: &std::path::Path,
    stop: Option<usize>,
) -> Result<drivingagent_learn::TrainReport, LearnError> {
    let (f, scene) = frames();
    let mut exec = InProcess::new(stack, g).unwrap();
    let base = Settings::from_stack(&stack.stack.value.scheduler);
    let stream = Stream { frames: &f, scene: &scene, score: &score };
    train(g, &base, &mut exec, &stream, set, out, false, stop)
}

#[test]
fn the_instruction_term_can_score_the_rollout_the_scene_or_the_calculators_window() {
    let (_d, stack, g) = fixture();
    let mut rewards = Vec::new();
    for over in [RequirementOver::Rollout, RequirementOver::Scene, RequirementOver::Window] {
        let out = tempfile::tempdir().unwrap();
        let set = GrpoSettings { requirement_over: over, ..small() };
        let r = train_with(&g, &stack, &set, out.path(), None).unwrap();
        rewards.push(r.epoch_reward);
    }
    // Same branch points and samples up to the first update; the scene's FPS is not the
    // rollout's (its earlier frames and its rest count), nor is the window's (the frames
    // before the branch point count), so the rewards differ.
    assert!(rewards[0] != rewards[1] && rewards[0] != rewards[2] && rewards[1] != rewards[2], "{rewards:?}");
}

#[test]
fn training_is_deterministic_resumes_exactly_and_the_policy_runs() {
    let (_d, stack, g) = fixture();
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let ra = run_training(&g, &stack, a.path(), None).unwrap();
    assert!(ra.groups >= 6, "{} groups", ra.groups);
    assert!(ra.sft_samples > 0);
    // Killed after 4 groups (checkpointed), then resumed: the same model as one run through.
    let e = run_training(&g, &stack, b.path(), Some(4)).unwrap_err();
    assert!(matches!(e, LearnError::Stopped { groups: 4, .. }), "{e}");
    let rb = run_training(&g, &stack, b.path(), None).unwrap();
    assert_eq!(rb.resumed_at, Some(4));
    let bytes = |d: &tempfile::TempDir| std::fs::read(d.path().join("policy.onnx")).unwrap();
    assert_eq!(bytes(&a), bytes(&b), "an interrupted and resumed run gives the same model");
    // The policy drove the scheduler between branch points (on_policy, the default), and the
    // resumed run replayed its logged decisions instead of deciding them again.
    let driver = |d: &tempfile::TempDir| {
        let c: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(d.path().join("checkpoint.json")).unwrap()).unwrap();
        c["driver"].as_array().unwrap().clone()
    };
    assert!(!driver(&a).is_empty(), "the on-policy driver made no decision");
    assert_eq!(driver(&a), driver(&b), "the resumed run's driver decided differently");
    // The rollouts are JSON Lines in TRL's conversational format.
    let rows = std::fs::read_to_string(a.path().join("rollouts.jsonl")).unwrap();
    let first: serde_json::Value = serde_json::from_str(rows.lines().next().unwrap()).unwrap();
    assert_eq!(first["prompt"][0]["role"], "system");
    assert_eq!(first["completion"][0]["role"], "assistant");
    let answer: serde_json::Value = serde_json::from_str(first["completion"][0]["content"].as_str().unwrap()).unwrap();
    assert_eq!(answer["tools"].as_array().unwrap().len(), g.tools.len());
    assert!(first["reward"].is_f64() && first["advantage"].is_f64());
    assert_eq!(rows.lines().count(), ra.groups * small().group);

    // Served through ONNX Runtime, in a run: plans are asked for and none is rejected.
    let mut policy = Learned::load(&ra.model, &g, true).unwrap();
    assert_eq!(policy.name(), "learned");
    let mut settings = Settings::from_stack(&stack.stack.value.scheduler);
    settings.fps_requirement = 20.0;
    let mut exec = InProcess::new(&stack, &g).unwrap();
    let _ = &mut policy;
    let mut s = Scheduler::new(g.clone(), settings, Box::new(Learned::load(&ra.model, &g, true).unwrap()));
    let mut rec = s.record();
    let (f, _) = frames();
    let mut rejected = 0;
    for fr in &f {
        s.step(&mut exec, fr, &mut rec);
        rejected += rec.plan_rejected.is_some() as usize;
    }
    assert!(s.state.policy_calls > 0);
    assert_eq!(rejected, 0);
}

#[test]
fn a_bad_checkpoint_or_a_model_for_another_stack_is_named() {
    let (dir, stack, g) = fixture();
    let out = tempfile::tempdir().unwrap();
    std::fs::write(out.path().join("checkpoint.json"), "{ broken").unwrap();
    let e = run_training(&g, &stack, out.path(), None).unwrap_err().to_string();
    assert!(e.contains("checkpoint.json") && e.contains("not a checkpoint"), "{e}");
    // Settings changed since the checkpoint.
    let out = tempfile::tempdir().unwrap();
    let _ = run_training(&g, &stack, out.path(), Some(3)).unwrap_err();
    let (f, scene) = frames();
    let mut exec = InProcess::new(&stack, &g).unwrap();
    let base = Settings::from_stack(&stack.stack.value.scheduler);
    let stream = Stream { frames: &f, scene: &scene, score: &score };
    let other = GrpoSettings { hidden: 8, ..small() };
    let e = train(&g, &base, &mut exec, &stream, &other, out.path(), false, None).unwrap_err().to_string();
    assert!(e.contains("other settings"), "{e}");
    // A decision charge that is not a cost.
    let bad = GrpoSettings { policy_latency_ms: -1.0, ..small() };
    let e = train(&g, &base, &mut exec, &stream, &bad, out.path(), false, None).unwrap_err().to_string();
    assert!(e.contains("policy_latency_ms must be a finite number ≥ 0, got -1"), "{e}");
    // A model whose I/O does not fit the stack is refused at load.
    let e = Learned::load(&dir.path().join("models/enc.onnx"), &g, true).err().expect("must fail");
    assert!(e.contains("does not fit this stack") && e.contains("context"), "{e}");
}

#[test]
fn the_oracle_teacher_spends_the_budget_a_requirement_leaves_on_external_tools() {
    let (_d, stack, g) = fixture();
    let (enc, det, plan, lite, slow) = ["enc", "det", "plan", "lite", "slow"].map(|n| g.tool(n).unwrap()).into();
    let s =
        Scheduler::new(g.clone(), Settings::from_stack(&stack.stack.value.scheduler), Box::new(ZeroShot::default()));
    let long = &s.state.bank.long;
    // The control path of the first family every frame: 10 + 40 + 10 = 60 ms.
    let control = || {
        let mut a = vec![Action::Skip; g.tools.len()];
        for t in [enc, det, plan] {
            a[t] = Action::refresh(1);
        }
        a
    };
    let filled = |fps: f64| {
        let mut a = control();
        fill_externals(&g, &mut a, fps, long);
        a
    };
    // 2 FPS leaves 440 ms a frame: the 300 ms external tool every frame.
    assert_eq!(filled(2.0)[slow], Action::refresh(1));
    // 3 FPS leaves 273 ms: every second frame (150 ms a frame).
    assert_eq!(filled(3.0)[slow], Action::refresh(2));
    // 12 FPS leaves 23 ms: the shortest period under it is 16 (18.75 ms).
    assert_eq!(filled(12.0)[slow], Action::refresh(16));
    // 16.5 FPS leaves 0.6 ms: nothing fits, so it is skipped; the control tools are untouched.
    let a = filled(16.5);
    assert_eq!(a[slow], Action::Skip);
    assert_eq!(a[..slow], control()[..slow]);
    assert_eq!(a[lite], Action::Skip);
    for fps in [2.0, 3.0, 12.0, 16.5] {
        assert!(drivingagent_scheduler::fps::predicted_frame_ms(&g, &filled(fps)) <= 1000.0 / fps + 1e-9);
    }
    // A gated tool is not used to fill: its cost lands when its signal fires.
    let mut gated = (*g).clone();
    gated.tools[slow].gate = Some((g.field("speed").unwrap(), 0.5));
    let mut a = control();
    fill_externals(&gated, &mut a, 2.0, long);
    assert_eq!(a[slow], Action::Skip);
}

#[test]
fn the_oracle_teaches_pi_ref_a_plan_per_window_that_follows_the_requirement() {
    let (_d, stack, g) = fixture();
    let (f, scene) = frames();
    let stream = Stream { frames: &f, scene: &scene, score: &score };
    let base = Settings::from_stack(&stack.stack.value.scheduler);
    let slow = g.tool("slow").unwrap();
    let mut exec = InProcess::new(&stack, &g).unwrap();
    // Windows of 8 frames cut at the scenes' starts: 3 scenes of 24 frames, 9 windows.
    let low = oracle_samples(&g, &base, &mut exec, &stream, 2.0, true, 8, 1.0);
    let high = oracle_samples(&g, &base, &mut exec, &stream, 40.0, true, 8, 1.0);
    assert_eq!((low.len(), high.len()), (9, 9));
    // At 2 FPS the control path leaves room for the external tool in every window; at 40 FPS
    // (25 ms a frame) it leaves none.
    assert!(low.iter().all(|(_, a)| matches!(a[slow], Action::Refresh { .. })), "{low:?}");
    assert!(high.iter().all(|(_, a)| a[slow] == Action::Skip), "{high:?}");
    for (fps, set) in [(2.0, &low), (40.0, &high)] {
        for (x, a) in set.iter() {
            assert_eq!(x[0], (fps / 10.0) as f32, "the context is the requirement's");
            let ext = drivingagent_scheduler::fps::predicted_frame_ms(&g, a)
                - drivingagent_scheduler::fps::predicted_frame_ms(&g, &{
                    let mut c = a.clone();
                    c[slow] = Action::Skip;
                    c
                });
            // The external tool never takes the frame past the requirement's budget.
            assert!(ext == 0.0 || drivingagent_scheduler::fps::predicted_frame_ms(&g, a) <= 1000.0 / fps + 1e-9);
        }
    }
    // The trainer fits π_ref to both sets by default, to either on request.
    let counts: Vec<usize> = [Reference::ZeroShot, Reference::Oracle, Reference::Both]
        .into_iter()
        .map(|reference| {
            let out = tempfile::tempdir().unwrap();
            let set = GrpoSettings { reference, epochs: 0, ..small() };
            let r = train_with(&g, &stack, &set, out.path(), None).unwrap();
            assert_eq!(r.reference, reference);
            r.sft_samples
        })
        .collect();
    assert_eq!(counts[1], 9 * small().requirements.len());
    assert!(counts[0] > 0);
    assert_eq!(counts[2], counts[0] + counts[1]);
    assert_eq!(GrpoSettings::default().reference, Reference::Both);
}
