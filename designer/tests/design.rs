//! The design agent's steps on a barely trained reference stack (`--size smoke`): the design
//! space, the gaps, the generator's families, the verifier's repair signals, the gate's
//! conditions, the log's resume, and a whole smoke run twice (deterministic, and the second
//! run redoes nothing).

use std::path::{Path, PathBuf};

use drivingagent_designer::eval::{Data, FrameCtx, FrameMetrics, Model};
use drivingagent_designer::generate::{Family, build};
use drivingagent_designer::log::DesignLog;
use drivingagent_designer::space::DesignSpace;
use drivingagent_designer::*;
use drivingagent_schemas::{Dim, Shape};

fn smoke_stack() -> PathBuf {
    static ONCE: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    ONCE.get_or_init(|| {
        let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("designer-reference");
        let stacks =
            drivingagent_stack::reference::train_stacks(drivingagent_stack::reference::Size::Smoke, &dir.join("cache"))
                .expect("smoke training");
        drivingagent_stack::reference::write_reference(&dir.join("ref"), &stacks).expect("write the reference stack")
    })
    .clone()
}

fn space() -> DesignSpace {
    DesignSpace::read(&smoke_stack()).unwrap()
}

fn gap(space: &DesignSpace, short: &str) -> gap::Gap {
    gap::find(space, &recipe::registry()).into_iter().find(|g| g.short == short).unwrap()
}

/// A constant latency: these tests check the designer's logic; the runner's tests measure
/// through ONNX Runtime.
struct Fixed(f64);
impl LatencyProbe for Fixed {
    fn median_ms(&self, model: &Path) -> Result<f64, String> {
        assert!(model.is_file(), "the probe is given a written model");
        Ok(self.0)
    }
}

#[test]
fn the_space_reads_fields_producers_and_what_reaches_the_planners() {
    let s = space();
    let f = |n: &str| s.field(n).unwrap_or_else(|| panic!("field {n}"));
    assert!(f("henet_bev_feat").reaches_control && !f("henet_bev_feat").external);
    assert!(f("bev").producer.is_none() && f("bev").reaches_control);
    for ext in ["longtail_proposal", "longtail_mask", "knowledge_scores", "instruction_embedding"] {
        assert!(f(ext).external && !f(ext).reaches_control, "{ext}");
    }
    assert!(!f("open_view").reaches_control, "only the external tools read the open-set view");
    // The tools' I/O is what their ONNX files declare.
    let p = s.tool("henet-planner").unwrap();
    assert_eq!(p.signature.inputs.len(), p.inputs.len());
    assert_eq!(s.host_reading("henet_bev_feat").unwrap().name, "henet-planner");
}

#[test]
fn gaps_are_the_external_capabilities_a_recipe_covers() {
    let s = space();
    let mut gaps = gap::find(&s, &recipe::registry());
    gaps.sort_by(|a, b| a.short.cmp(&b.short));
    let got: Vec<(&str, &str, &str)> =
        gaps.iter().map(|g| (g.short.as_str(), g.field.as_str(), g.recipe.as_str())).collect();
    assert_eq!(
        got,
        [
            ("ie", "instruction_embedding", "instruction_following"),
            ("ltp", "longtail_proposal", "long_tail_hazard_avoidance"),
            ("lts", "longtail_mask", "long_tail_hazard_avoidance"),
            ("rr", "knowledge_scores", "rule_compliance"),
        ]
    );
    assert!(gaps.iter().all(|g| g.host == "henet-planner" && g.rewrites == "henet_bev_feat"));
}

fn random(n: usize, seed: u32) -> Vec<f32> {
    (0..n).map(|i| ((i as u32).wrapping_mul(2654435761).wrapping_add(seed) % 1000) as f32 / 500.0 - 1.0).collect()
}

#[test]
fn every_family_verifies_and_starts_as_the_identity_on_the_feature() {
    let s = space();
    for short in ["ltp", "rr"] {
        let g = gap(&s, short);
        for f in [
            Family::SignalGate(16),
            Family::Gate(16),
            Family::Film(8),
            Family::Bottleneck(4),
            Family::CrossAttention(8),
            Family::Router(4),
        ] {
            let c = build(&s, &g, f, 3);
            assert_eq!(verify::verify(&s, &c), vec![], "{}", c.spec.name);
            let m = Model::new(c.module.clone(), &c.init).unwrap();
            let n = 3;
            let feat = random(n * c.module.inputs[0].2.elements_with(1) as usize, 1);
            let ext = random(n * c.module.inputs[1].2.elements_with(1) as usize, 2);
            let out = m.run(n, &[&feat, &ext]).unwrap();
            assert_eq!(out[0], feat, "{}: an untrained adapter leaves the host's feature as it is", c.spec.name);
            assert_eq!(Family::parse(&f.label()), Some(f));
        }
    }
}

#[test]
fn every_family_of_the_table_makes_itself_and_parses_back_from_its_label() {
    use drivingagent_designer::generate::FAMILIES;
    for info in &FAMILIES {
        let (lo, hi) = info.sizes;
        for n in [lo, hi] {
            let f = (info.make)(n);
            assert_eq!(f.info().name, info.name, "{} makes a family whose entry is {}", info.name, f.info().name);
            assert_eq!((f.size(), f.with_size(n + 1).size()), (n, n + 1));
            assert_eq!(Family::parse(&f.label()), Some(f), "{}", f.label());
        }
    }
    let names: std::collections::HashSet<_> = FAMILIES.iter().map(|f| f.name).collect();
    assert_eq!(names.len(), FAMILIES.len(), "two families share a name");
    assert_eq!(Family::parse("attention8"), None);
}

#[test]
fn verification_returns_repair_signals_naming_what_where_expected_and_found() {
    let s = space();
    let g = gap(&s, "ltp");
    let good = build(&s, &g, Family::Gate(16), 3);
    let kinds = |c: &generate::Candidate| -> Vec<(String, String)> {
        verify::verify(&s, c).into_iter().map(|r| (r.what, r.at)).collect()
    };
    let mut c = good.clone();
    c.spec.optional_inputs[0].field = "no_such_field".into();
    c.module.inputs[1].0 = "no_such_field".into();
    assert!(kinds(&c).contains(&("missing_field".into(), "inputs[1] `no_such_field`".into())), "{:?}", kinds(&c));
    let mut c = good.clone();
    c.spec.optional_inputs[0].shape = Shape(vec![Dim::Symbol("B".into()), Dim::Fixed(3)]);
    assert!(kinds(&c).iter().any(|k| k.0 == "shape"), "{:?}", kinds(&c));
    let mut c = good.clone();
    c.spec.attachment_point = "nowhere".into();
    let sig = verify::verify(&s, &c);
    assert_eq!(sig.len(), 1);
    assert_eq!((sig[0].what.as_str(), sig[0].found.as_str()), ("attachment", "nowhere"));
    assert!(sig[0].expected.contains("pre_planning"), "{}", sig[0]);
    let mut c = good.clone();
    c.spec.rewrites = "bev".into();
    c.spec.required_inputs[0].field = "bev".into();
    c.spec.required_inputs[0].shape = s.field("bev").unwrap().shape.clone();
    assert!(kinds(&c).iter().any(|k| k == &("attachment".to_string(), "rewrites".to_string())), "{:?}", kinds(&c));
    let mut c = good.clone();
    c.spec.host_tool = "henet-backbone".into();
    assert!(kinds(&c).iter().any(|k| k.0 == "host"));
    let mut c = good.clone();
    c.spec.recipe = "make_it_better".into();
    assert!(kinds(&c).contains(&("recipe".into(), "recipe".into())));
    let mut c = good.clone();
    c.spec.runtime.parameter_budget = 10;
    assert!(kinds(&c).contains(&("budget".into(), "parameters".into())));
    // A module whose output does not have the shape the host consumes.
    let mut c = good.clone();
    let last = c.module.nodes.len() - 1;
    c.module.nodes[last].op = drivingagent_nn::Op::ReduceSum { axes: vec![1], keepdims: true };
    c.module.nodes[last].inputs = vec!["adapter/gd".into()];
    let sig = verify::verify(&s, &c);
    assert_eq!(sig.len(), 1, "{sig:?}");
    assert_eq!((sig[0].what.as_str(), sig[0].at.as_str(), sig[0].found.as_str()), ("shape", "forward", "1"));
    assert!(sig[0].expected.contains("128"), "{}", sig[0]);
    // The spec's own checks run too.
    let mut c = good.clone();
    c.spec.margin = 2.0;
    assert!(kinds(&c).contains(&("spec".into(), "margin".into())));
}

fn ctx(scene: usize, hazard: bool) -> FrameCtx {
    FrameCtx {
        scene,
        hazard_visible: hazard,
        rules: Default::default(),
        instruction_changed: false,
        instruction: Default::default(),
        gt: vec![],
        objects: vec![],
    }
}

/// 40 scenes of 10 frames, the first 5 of each with a hazard in view.
fn forty_scenes() -> Data {
    let mut d = Data::default();
    for s in 0..40 {
        for k in 0..10 {
            d.ctx.push(ctx(s, k < 5));
        }
    }
    d
}

#[test]
fn the_gate_admits_only_a_shown_gain_that_comes_from_the_external_input() {
    let r = recipe::recipe("long_tail_hazard_avoidance").unwrap();
    let val = forty_scenes();
    let n = val.len();
    let general = vec![true; n];
    let m = |hz: f64, l2: f64| FrameMetrics {
        l2,
        collision: 0.01,
        hazard_collision: hz,
        rule_violation: 0.0,
        instruction_violation: 0.0,
    };
    let base: Vec<FrameMetrics> = (0..n).map(|i| m(if i % 10 < 5 { 0.2 } else { 0.0 }, 0.7)).collect();
    let better: Vec<FrameMetrics> = (0..n).map(|i| m(if i % 10 < 5 { 0.1 } else { 0.0 }, 0.71)).collect();
    let judge = |cand: &[FrameMetrics], zeroed: &[FrameMetrics], latency: f64| {
        gate::judge(&r, &val, &general, &base, cand, zeroed, 0.05, latency, 1.0, 1000, 2000)
    };
    let v = judge(&better, &base, 0.1);
    assert!(v.admitted, "{:?}", v.reasons);
    assert_eq!(v.targeted_frames, 200);
    assert!((v.targeted_diff.mean + 0.1).abs() < 1e-9);
    // The same gain with the external input zeroed: the recipe's training did it, not the input.
    let v = judge(&better, &better, 0.1);
    assert!(!v.admitted && v.reasons[0].contains("external input"), "{:?}", v.reasons);
    // No gain; over budget; L2 worse than the margin.
    let v = judge(&base, &base, 0.1);
    assert!(v.reasons.iter().any(|x| x.starts_with("no shown improvement")));
    let v = judge(&better, &base, 3.0);
    assert!(!v.admitted && v.reasons.iter().any(|x| x.contains("latency")));
    let worse: Vec<FrameMetrics> = better.iter().map(|x| FrameMetrics { l2: 0.8, ..*x }).collect();
    let v = judge(&worse, &base, 0.1);
    assert!(!v.admitted && v.reasons.iter().any(|x| x.starts_with("L2 worse")), "{:?}", v.reasons);
}

#[test]
fn the_probe_is_screened_out_where_it_shows_harm_on_the_held_back_slice() {
    let r = recipe::recipe("long_tail_hazard_avoidance").unwrap();
    let held = forty_scenes();
    let n = held.len();
    let m = |hz: f64| FrameMetrics { hazard_collision: hz, ..Default::default() };
    let base: Vec<FrameMetrics> = (0..n).map(|i| m(if i % 10 == 0 { 0.2 } else { 0.0 })).collect();
    // Unchanged (what a short probe mostly is): passes, and says what it measured.
    let same = gate::held_back_quality(&r, &held, &base, &base);
    assert_eq!(same.targeted_frames, 200);
    assert!(same.harm().is_none());
    assert!(same.to_string().contains("HazardCollision on 200 targeted held-back training frames"), "{same}");
    // Harm on every scene's targeted frames: screened out as a regression naming the figures.
    let worse: Vec<FrameMetrics> = (0..n).map(|i| m(if i % 10 < 2 { 0.2 } else { 0.0 })).collect();
    let h = gate::held_back_quality(&r, &held, &base, &worse);
    let (what, why) = h.harm().expect("harm shown");
    assert_eq!(what, "regression");
    assert!(why.contains("0.0400 → 0.0800"), "{why}");
    // Frames the recipe does not target do not count.
    let elsewhere: Vec<FrameMetrics> = (0..n).map(|i| m(if i % 10 == 0 || i % 10 == 7 { 0.2 } else { 0.0 })).collect();
    assert!(gate::held_back_quality(&r, &held, &base, &elsewhere).harm().is_none());
}

#[test]
fn the_log_survives_a_torn_line_and_reads_back_verdicts() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("log.jsonl");
    {
        let mut log = DesignLog::open(&path).unwrap();
        log.record("verdict", serde_json::json!({ "candidate": "a", "gap": "g", "admitted": false })).unwrap();
    }
    // A kill mid-write leaves half a record.
    let mut text = std::fs::read_to_string(&path).unwrap();
    text += "{\"event\": \"verdict\", \"cand";
    std::fs::write(&path, text).unwrap();
    let mut log = DesignLog::open(&path).unwrap();
    assert_eq!(log.past.len(), 1);
    assert!(log.verdict_of("a").is_some() && log.verdict_of("b").is_none());
    assert_eq!(log.rejections("g"), 1);
    log.record("verdict", serde_json::json!({ "candidate": "b", "gap": "g", "admitted": true })).unwrap();
    let back = DesignLog::open(&path).unwrap();
    assert_eq!(back.past.len(), 2, "the torn line is dropped, the new record is whole");
    assert_eq!(back.rejections("g"), 1);
}

#[test]
fn probe_training_freezes_the_host_and_a_diverging_probe_is_a_repair_signal() {
    let s = space();
    let g = gap(&s, "ltp");
    let c = build(&s, &g, Family::Gate(16), 3);
    let host = train::Host::import(&s, &c.spec.host_tool).unwrap();
    let comp = train::composite(&s, &c, &host).unwrap();
    let needed: Vec<String> = comp.fields.iter().map(|f| f.0.clone()).collect();
    let ev = eval::Evaluator::new(&s, &needed).unwrap();
    let scenes = vec![(0, drivingagent_world::scene(drivingagent_world::Split::Train, 0))];
    let data = eval::collect(&s, &ev, &needed, &scenes, &indicatif::ProgressBar::hidden()).unwrap();
    let rows: Vec<usize> = (0..data.len()).collect();
    let set = train::dataset(&comp, &data, &recipe::recipe(&g.recipe).unwrap(), &rows, true);
    let cfg =
        |lr| drivingagent_nn::train::TrainConfig { steps: 3, batch: 8, lr, seed: 1, held_out: 0.2, progress: false };
    // Training moves the adapter only.
    let dir = tempfile::tempdir().unwrap();
    let (w, _) = train::stage(&comp, &set, &cfg(1e-2), dir.path()).unwrap();
    for (k, v) in &w {
        if k.starts_with("adapter.") {
            continue;
        }
        assert_eq!(v, &comp.init[k], "host weight `{k}` changed: the host must stay frozen");
    }
    assert!(w.iter().any(|(k, v)| k.starts_with("adapter.") && v != &comp.init[k]), "the adapter trained");
    // An absurd learning rate blows the loss up: the probe says so instead of crashing (the
    // host's ReLU turns NaN into 0, so here the loss explodes rather than turning NaN).
    let (_, report) = train::probe(&comp, &set, &cfg(1e25)).unwrap();
    let (what, why) = probe_failure(&report).unwrap_or_else(|| panic!("a diverged probe fails: {report:?}"));
    assert!(what == "diverged" || what == "regression", "{what}: {why}");
    let nan = drivingagent_nn::train::TrainReport {
        steps: 1,
        train_loss: f64::NAN,
        held_out_loss: f64::NAN,
        initial_held_out_loss: 1.0,
    };
    let (what, why) = probe_failure(&nan).unwrap();
    assert_eq!(what, "diverged");
    assert!(why.contains("not finite"), "{why}");
    // A probe whose held-out loss rises beyond the tolerance is a regression.
    let rose = drivingagent_nn::train::TrainReport {
        steps: 1,
        train_loss: 1.0,
        held_out_loss: 1.1,
        initial_held_out_loss: 1.0,
    };
    assert_eq!(probe_failure(&rose).unwrap().0, "regression");
}

fn opts(out: &Path, cache: &Path) -> DesignOptions {
    DesignOptions {
        stack: smoke_stack(),
        out: out.to_path_buf(),
        gaps: vec!["ltp".into(), "rr".into()],
        size: DesignSize::Smoke,
        seed: 5,
        rounds: 2,
        progress: false,
        cache: cache.to_path_buf(),
    }
}

fn verdicts(out: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(out.join("design-log.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter(|v| v["event"] == "verdict")
        .collect()
}

#[test]
fn a_smoke_design_run_is_deterministic_logs_every_verdict_and_resumes_without_redoing_work() {
    let (a, b, cache) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let ra = design(&opts(a.path(), cache.path()), &Fixed(0.01)).unwrap();
    assert_eq!(ra.gaps.len(), 2);
    assert!(!ra.candidates.is_empty());
    assert!(ra.candidates.iter().all(|c| !c.resumed));
    let va = verdicts(a.path());
    assert_eq!(va.len(), ra.candidates.len(), "one verdict per candidate");
    for v in &va {
        assert!(
            v["admitted"].as_bool().unwrap() || !v["reasons"].as_array().unwrap().is_empty(),
            "a rejection says why: {v}"
        );
    }
    // A second, fresh run with the same seed decides the same.
    design(&opts(b.path(), cache.path()), &Fixed(0.01)).unwrap();
    let strip = |v: &[serde_json::Value]| -> Vec<String> {
        v.iter().map(|x| format!("{} {} {} {}", x["candidate"], x["stage"], x["admitted"], x["reasons"])).collect()
    };
    assert_eq!(strip(&va), strip(&verdicts(b.path())));
    // Rerun into the first folder: every candidate is read back, nothing new is decided.
    let again = design(&opts(a.path(), cache.path()), &Fixed(0.01)).unwrap();
    assert!(again.candidates.iter().all(|c| c.resumed), "{:?}", again.candidates);
    assert_eq!(verdicts(a.path()).len(), va.len());
    // The history counts: the rerun's ranking saw the earlier rejections.
    let rejected = va.iter().filter(|v| v["admitted"] == false).count();
    assert_eq!(again.gaps.iter().map(|g| g.rejections_before).sum::<usize>(), rejected);
}

#[test]
fn an_unknown_gap_is_refused_with_the_gaps_there_are() {
    let dir = tempfile::tempdir().unwrap();
    let mut o = opts(dir.path(), dir.path());
    o.gaps = vec!["teleportation".into()];
    let e = design(&o, &Fixed(0.01)).unwrap_err().to_string();
    assert!(e.contains("no gap `teleportation`") && e.contains("longtail_proposal -> henet-planner (ltp)"), "{e}");
}

/// A chat model that answers from a list, recording every prompt.
struct Scripted {
    answers: std::cell::RefCell<Vec<Result<String, String>>>,
    prompts: std::cell::RefCell<Vec<String>>,
}

impl Scripted {
    fn new(answers: &[Result<&str, &str>]) -> Scripted {
        Scripted {
            answers: std::cell::RefCell::new(
                answers.iter().rev().map(|a| a.map(str::to_string).map_err(str::to_string)).collect(),
            ),
            prompts: Default::default(),
        }
    }
}

impl llm::Chat for Scripted {
    fn complete(&self, system: &str, user: &str, schema: &serde_json::Value) -> Result<String, String> {
        assert!(system.contains("design agent"));
        assert_eq!(schema["properties"]["candidates"]["maxItems"], llm::MAX_CANDIDATES);
        self.prompts.borrow_mut().push(user.to_string());
        self.answers.borrow_mut().pop().unwrap_or(Err("no more answers".into()))
    }
}

#[test]
fn the_llm_generator_builds_what_the_model_chose_from_a_prompt_with_the_gap_budgets_and_repairs() {
    use drivingagent_designer::generate::Generator;
    let space = space();
    let g = gap(&space, "ltp");
    let chat = Scripted::new(&[Ok(
        "Sure:\n```json\n{\"candidates\": [{\"family\": \"FiLM\", \"size\": 16, \"rationale\": \"scale by hazard\"}, {\"family\": \"bottleneck\", \"size\": 4, \"rationale\": \"few concepts\"}, {\"family\": \"transformer\", \"size\": 8, \"rationale\": \"?\"}]}\n```",
    )]);
    let mut generator = llm::LlmGenerator::new(&chat, 3);
    let repair = verify::RepairSignal {
        candidate: "ltp-gate64".into(),
        what: "budget".into(),
        at: "runtime.parameter_budget".into(),
        expected: "≤ 200000".into(),
        found: "310000".into(),
    };
    let c = generator.propose(&space, &g, 1, std::slice::from_ref(&repair)).unwrap();
    let families: Vec<&str> = c.iter().map(|c| c.spec.family.as_str()).collect();
    assert_eq!(families, ["film16", "bottleneck4"], "the unknown family is dropped");
    // The modules are the grammar's own: they verify like the built-in generator's.
    for cand in &c {
        assert_eq!(cand.spec.gap, g.name);
        assert!(verify::verify(&space, cand).is_empty(), "{}", cand.spec.name);
    }
    let prompt: serde_json::Value = serde_json::from_str(&chat.prompts.borrow()[0]).unwrap();
    assert_eq!(prompt["gap"]["name"], g.name);
    assert_eq!(prompt["gap"]["external"]["field"], g.field);
    assert!(prompt["gap"]["external"]["shape"].as_str().is_some(), "{prompt}");
    assert_eq!(prompt["budgets"]["parameters"], generate::PARAMETER_BUDGET);
    assert_eq!(prompt["repair_signals"][0]["found"], "310000");
    assert_eq!(prompt["round"], 1);
    let (p, a) = generator.last_exchange().unwrap();
    assert!(p.contains("repair_signals") && a.contains("FiLM"));
}

#[test]
fn an_unusable_model_answer_is_a_typed_error_naming_why() {
    use drivingagent_designer::generate::{GenerateError, Generator};
    let space = space();
    let g = gap(&space, "ltp");
    let chat = Scripted::new(&[
        Ok("I would add a transformer."),
        Ok("{\"candidates\": [{\"family\": \"gate\", \"size\": 100000, \"rationale\": \"big\"}]}"),
        Ok("{\"plan\": []}"),
        Err("cannot reach `http://127.0.0.1:9/v1/chat/completions`: connection refused"),
    ]);
    let mut generator = llm::LlmGenerator::new(&chat, 3);
    let mut errors = Vec::new();
    for _ in 0..4 {
        errors.push(generator.propose(&space, &g, 0, &[]).unwrap_err());
    }
    let text: Vec<String> = errors.iter().map(|e| e.to_string()).collect();
    assert!(matches!(errors[0], GenerateError::BadAnswer(_)) && text[0].contains("not JSON"), "{}", text[0]);
    assert!(text[1].contains("gate size Some(Number(100000)) is outside 4..=256"), "{}", text[1]);
    assert!(text[2].contains("no `candidates` or `modules` array"), "{}", text[2]);
    assert!(matches!(errors[3], GenerateError::Model(_)) && text[3].contains("connection refused"), "{}", text[3]);
}

#[test]
fn a_smoke_design_run_with_the_llm_generator_builds_its_choices_and_logs_every_exchange() {
    let (out, cache) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let chat = Scripted::new(&[Ok(
        "{\"candidates\": [{\"family\": \"sgate\", \"size\": 32, \"rationale\": \"gate on the hazard signal\"}]}",
    )]);
    let mut o = opts(out.path(), cache.path());
    o.gaps = vec!["ltp".into()];
    o.rounds = 1;
    let r = design_with(&o, &Fixed(0.01), Some(&chat)).unwrap();
    let names: Vec<&str> = r.candidates.iter().map(|c| c.candidate.as_str()).collect();
    assert_eq!(names, ["ltp-sgate32"]);
    let log = std::fs::read_to_string(out.path().join("design-log.jsonl")).unwrap();
    let model: Vec<serde_json::Value> = log
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter(|v| v["event"] == "model")
        .collect();
    assert_eq!(model.len(), 1);
    assert!(model[0]["answer"].as_str().unwrap().contains("sgate"));
    assert!(model[0]["prompt"].as_str().unwrap().contains("longtail"), "{}", model[0]["prompt"]);
    assert_eq!(verdicts(out.path()).len(), 1);
    // Resumed into the same folder with a model that has nothing more to say: the logged answer
    // is replayed (the model is not asked), and the candidate is read back, not redone.
    let silent = Scripted::new(&[]);
    let again = design_with(&o, &Fixed(0.01), Some(&silent)).unwrap();
    assert!(silent.prompts.borrow().is_empty(), "the model was asked again");
    assert_eq!(again.candidates.len(), 1);
    assert!(again.candidates[0].resumed);
    let log = std::fs::read_to_string(out.path().join("design-log.jsonl")).unwrap();
    assert_eq!(log.lines().filter(|l| l.contains("\"event\":\"model\"")).count(), 1);
    assert_eq!(verdicts(out.path()).len(), 1);
}

#[test]
fn the_llm_generator_takes_modules_the_model_wrote_and_verification_answers_for_them() {
    use drivingagent_designer::generate::Generator;
    let space = space();
    let g = gap(&space, "ltp");
    let (d, e) = (
        space.field(&g.rewrites).unwrap().shape.elements_with(1),
        space.field(&g.field).unwrap().shape.elements_with(1),
    );
    let node = |name: &str, op: serde_json::Value, inputs: &[&str], output: &str| serde_json::json!({"name": name, "op": op, "inputs": inputs, "output": output});
    let residual = vec![
        node("cat", serde_json::json!({"Concat": {"axis": 1}}), &[&g.rewrites, &g.field], "h0"),
        node("fc", serde_json::json!({"Linear": {"in_features": d + e, "out_features": 16}}), &["h0"], "h1"),
        node("act", serde_json::json!("Relu"), &["h1"], "h2"),
        node("delta", serde_json::json!({"Linear": {"in_features": 16, "out_features": d}}), &["h2"], "h3"),
        node("sum", serde_json::json!("Add"), &[&g.rewrites, "h3"], "out"),
    ];
    // The same, but its first layer sized for the feature alone: it does not fit.
    let mut wrong = residual.clone();
    wrong[1] = node("fc", serde_json::json!({"Linear": {"in_features": d, "out_features": 16}}), &["h0"], "h1");
    let answer = serde_json::json!({
        "candidates": [],
        "modules": [
            {"name": "My Residual", "nodes": residual, "rationale": "concat then residual"},
            {"name": "narrow", "nodes": wrong, "rationale": "smaller"},
            {"name": "alien", "nodes": [{"name": "x", "op": {"Conv3d": {}}, "inputs": [], "output": "out"}], "rationale": "?"}
        ]
    })
    .to_string();
    let chat = Scripted::new(&[Ok(answer.as_str())]);
    let mut generator = llm::LlmGenerator::new(&chat, 3);
    let c = generator.propose(&space, &g, 0, &[]).unwrap();
    let names: Vec<&str> = c.iter().map(|c| c.spec.name.as_str()).collect();
    assert_eq!(names, ["ltp-llm-my-residual", "ltp-llm-narrow"], "the unknown op's module is dropped");
    assert_eq!(c[0].spec.family, "module");
    assert!(verify::verify(&space, &c[0]).is_empty(), "{:?}", verify::verify(&space, &c[0]));
    let signals = verify::verify(&space, &c[1]);
    assert!(!signals.is_empty(), "a module that does not fit is a repair signal");
    assert!(signals.iter().all(|r| r.candidate == "ltp-llm-narrow"), "{signals:?}");
    assert!(
        signals.iter().any(|r| r.what == "module" && r.at == "shapes" && r.found.contains("node `fc`")),
        "the misfit is named by node before anything runs: {signals:?}"
    );
    // Hostile sizes: a layer of 10^24 weights, a tensor of 2^80 values, a tensor of 2^30 — each
    // a signal from the definition alone, nothing allocated.
    let hostile = |nodes: Vec<serde_json::Value>| {
        let a = serde_json::json!({"modules": [{"name": "h", "nodes": nodes}]}).to_string();
        let chat = Scripted::new(&[Ok(a.as_str())]);
        let c = llm::LlmGenerator::new(&chat, 3).propose(&space, &g, 0, &[]).unwrap();
        verify::verify(&space, &c[0])
    };
    let giant = hostile(vec![node(
        "fc",
        serde_json::json!({"Linear": {"in_features": 1_000_000_000_000u64, "out_features": 1_000_000_000_000u64}}),
        &[&g.rewrites],
        "out",
    )]);
    assert!(giant.iter().any(|r| r.what == "budget" && r.at == "parameters"), "{giant:?}");
    let overflow = hostile(vec![
        node("wide", serde_json::json!({"Expand": {"shape": [1u64 << 40, 1u64 << 40, 1, 1]}}), &[&g.rewrites], "w"),
        node("sum", serde_json::json!({"ReduceSum": {"axes": [0, 1], "keepdims": false}}), &["w"], "out"),
    ]);
    assert!(
        overflow.iter().any(|r| r.at == "shapes" && r.found.contains("more values than can be counted")),
        "{overflow:?}"
    );
    let big = hostile(vec![
        node("wide", serde_json::json!({"Expand": {"shape": [1 << 14, 1 << 15, 1, 1]}}), &[&g.rewrites], "w"),
        node("sum", serde_json::json!({"ReduceSum": {"axes": [0, 1], "keepdims": false}}), &["w"], "out"),
    ]);
    assert!(big.iter().any(|r| r.what == "budget" && r.at == "tensor `w`"), "{big:?}");
    // The parser says what it dropped and why.
    let parsed = llm::parse_answer(&answer).unwrap();
    assert!(
        parsed.dropped.iter().any(|d| d.contains("`alien`") && d.contains("model-definition format")),
        "{:?}",
        parsed.dropped
    );
}

#[test]
fn instruction_following_is_measured_on_the_instruction_slice_against_the_obeying_expert() {
    use drivingagent_world::metrics::InstructionContext;
    use drivingagent_world::scene::{INSTRUCTION_SLICE_OFFSET, Instructed, Split, VAL_SCENES, scene_with_instruction};
    // A slice scene told to stop: right after the change a plan that keeps going breaks it.
    let (spec, k) = (0..40)
        .map(|i| scene_with_instruction(Split::Val, VAL_SCENES + INSTRUCTION_SLICE_OFFSET + i))
        .find_map(|s| {
            let (at, text) = s.instructions[1].clone();
            let frames = drivingagent_world::scene_frames(&s);
            let k = frames.iter().position(|f| f.gt.snapshot.t >= at && f.ego_speed > 5.0)?;
            (Instructed::of(&text) == Some(Instructed::Stop) && k + 6 < frames.len()).then_some((s, k))
        })
        .expect("a slice scene told to stop while moving");
    let frames = drivingagent_world::scene_frames(&spec);
    let f = &frames[k];
    let c = FrameCtx {
        instruction: InstructionContext::of(&spec, &frames, k),
        gt: f.gt.ego_future.clone(),
        objects: f.gt.objects_future.clone(),
        ..ctx(0, false)
    };
    let flat = |p: &[(f64, f64)]| p.iter().flat_map(|&(x, y)| [x as f32, y as f32]).collect::<Vec<f32>>();
    let v = f.ego_speed as f64;
    let keep_going: Vec<(f64, f64)> = (1..=6).map(|t| (v * 0.5 * t as f64, 0.0)).collect();
    let r = recipe::recipe("instruction_following").unwrap();
    let value = |plan: &[(f64, f64)]| gap::metric_value(r.metric, &eval::frame_metrics(&flat(plan), &c));
    assert_eq!(value(&f.gt.ego_future), Some(0.0), "the obeying expert");
    assert_eq!(value(&keep_going), Some(1.0), "keeping the speed after `stop`");
    // Outside the slice no instruction asks anything: the same plan breaks nothing.
    let plain = FrameCtx { instruction: InstructionContext::default(), ..c.clone() };
    assert_eq!(gap::metric_value(r.metric, &eval::frame_metrics(&flat(&keep_going), &plain)), Some(0.0));
}
