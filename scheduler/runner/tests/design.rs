//! `drivingagent design` end to end on the smoke reference stack (ONNX Runtime as the latency
//! probe), and the handoff: an exported adapter's stack validates, runs as workers and is
//! scheduled by code that does not know it.

use std::path::{Path, PathBuf};
use std::process::Command;

use drivingagent_designer::gate::{Interval, Verdict};
use drivingagent_designer::generate::{Family, build};
use drivingagent_designer::space::DesignSpace;
use drivingagent_designer::{export, gap, recipe};
use drivingagent_runner::{Mode, RunOpts, Source, run};
use drivingagent_scheduler::policy::PolicyKind;
use drivingagent_world::scene::Split;

// Its raw-reply half serves the `llm` policy's tests, not these.
#[allow(dead_code)]
#[path = "../../../tests/support/chat_server.rs"]
mod chat_server;
mod common;
use chat_server::serve;

fn stack() -> PathBuf {
    common::smoke_stack("design-reference")
}

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_drivingagent"))
}

#[test]
fn design_runs_end_to_end_writes_its_log_and_resumes() {
    let out = tempfile::tempdir().unwrap();
    let cache = tempfile::tempdir().unwrap();
    let go = || {
        bin()
            .arg("design")
            .arg(stack())
            .args(["--size", "smoke", "--gap", "ltp", "--rounds", "1", "--out"])
            .arg(out.path())
            .arg("--cache")
            .arg(cache.path())
            .output()
            .unwrap()
    };
    let o = go();
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{text}\n{}", String::from_utf8_lossy(&o.stderr));
    assert!(text.contains("gap longtail_proposal -> henet-planner [ltp]"), "{text}");
    let log = std::fs::read_to_string(out.path().join("design-log.jsonl")).unwrap();
    let verdicts = log.lines().filter(|l| l.contains("\"event\":\"verdict\"")).count();
    let round0 = drivingagent_designer::generate::BUILTIN_FAMILIES.len();
    assert_eq!(verdicts, round0, "one verdict per candidate of round 0:\n{log}");
    assert!(log.contains("\"event\":\"space\"") && log.contains("\"event\":\"gaps\""));
    // Rerun: every candidate read back from the log.
    let o = go();
    assert!(o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stdout).contains(&format!("{round0} read back from the log")),
        "{}",
        String::from_utf8_lossy(&o.stdout)
    );
    let o = bin().arg("design").arg(stack()).args(["--generator", "llm", "--out"]).arg(out.path()).output().unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--generator llm needs --llm-endpoint"));
}

#[test]
fn design_with_the_llm_generator_asks_the_endpoint_and_builds_what_it_chose() {
    let out = tempfile::tempdir().unwrap();
    let cache = tempfile::tempdir().unwrap();
    let (url, seen) = serve(vec![(
        std::time::Duration::ZERO,
        r#"{"candidates":[{"family":"film","size":8,"rationale":"scale the feature by the hazard"}]}"#.into(),
    )]);
    let o = bin()
        .arg("design")
        .arg(stack())
        .args(["--size", "smoke", "--gap", "ltp", "--rounds", "1", "--generator", "llm", "--llm-endpoint", &url])
        .arg("--out")
        .arg(out.path())
        .arg("--cache")
        .arg(cache.path())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}\n{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    let log = std::fs::read_to_string(out.path().join("design-log.jsonl")).unwrap();
    let verdicts: Vec<&str> = log.lines().filter(|l| l.contains("\"event\":\"verdict\"")).collect();
    assert_eq!(verdicts.len(), 1, "{log}");
    assert!(verdicts[0].contains("ltp-film8"), "{}", verdicts[0]);
    // What went over the wire: the chat-completions request, under the generator's schema.
    let req: serde_json::Value = serde_json::from_str(&seen.lock().unwrap()[0].body).unwrap();
    assert_eq!(req["response_format"]["json_schema"]["name"], "design_candidates");
    assert!(req["messages"][1]["content"].as_str().unwrap().contains("henet-planner"));
    // An endpoint that is not there: the run stops, by name, with an error exit.
    let dead = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let dead_url = format!("http://{}/v1", dead.local_addr().unwrap());
    drop(dead);
    let out2 = tempfile::tempdir().unwrap();
    let o = bin()
        .arg("design")
        .arg(stack())
        .args(["--size", "smoke", "--gap", "ltp", "--rounds", "1", "--generator", "llm", "--llm-endpoint", &dead_url])
        .arg("--out")
        .arg(out2.path())
        .arg("--cache")
        .arg(cache.path())
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("the design model could not be asked") && err.contains(&dead_url), "{err}");
    // An endpoint slower than --llm-timeout-ms: the same, naming the timeout.
    let (slow, _) = serve(vec![(std::time::Duration::from_secs(5), r#"{"candidates":[]}"#.into())]);
    let out3 = tempfile::tempdir().unwrap();
    let o = bin()
        .arg("design")
        .arg(stack())
        .args(["--size", "smoke", "--gap", "ltp", "--rounds", "1", "--generator", "llm", "--llm-endpoint", &slow])
        .args(["--llm-timeout-ms", "300", "--out"])
        .arg(out3.path())
        .arg("--cache")
        .arg(cache.path())
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("no answer within 300ms"), "{err}");
}

fn verdict() -> Verdict {
    let z = Interval { mean: 0.0, lo: 0.0, hi: 0.0 };
    Verdict {
        admitted: true,
        reasons: vec![],
        targeted_frames: 1,
        targeted_base: 0.0,
        targeted_candidate: 0.0,
        targeted_diff: z,
        l2_base: 0.0,
        l2_candidate: 0.0,
        l2_diff: z,
        collision_base: 0.0,
        collision_candidate: 0.0,
        collision_diff: z,
        attribution_diff: z,
        latency_ms: 0.01,
        parameters: 1,
    }
}

/// Export an (untrained) candidate: this tests the handoff, not the gate.
fn exported(dir: &Path) -> PathBuf {
    let s = DesignSpace::read(&stack()).unwrap();
    let g = gap::find(&s, &recipe::registry()).into_iter().find(|g| g.short == "ltp").unwrap();
    let c = build(&s, &g, Family::SignalGate(8), 1);
    let r = recipe::recipe(&g.recipe).unwrap();
    let ex = export::export(&s, &c, &r, &c.init, &verdict(), "test".into(), "test", dir).unwrap();
    ex.stack
}

#[test]
fn an_exported_adapter_validates_runs_as_a_worker_and_is_scheduled_without_code_that_knows_it() {
    let dir = tempfile::tempdir().unwrap();
    let stack = exported(dir.path());
    let o = bin().arg("validate").arg(&stack).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stdout));
    let p = drivingagent_schemas::load::<drivingagent_schemas::AgentToolProfile>(
        &dir.path().join("profiles/ltp-sgate8.ron"),
    )
    .unwrap()
    .value;
    assert_eq!(p.kind, drivingagent_schemas::ProfileKind::AdapterProfile);
    assert_eq!(p.status, drivingagent_schemas::ProfileStatus::Admitted);
    assert_eq!(p.hook_point, "pre_planning");
    assert_eq!(p.inputs.required_cache_fields, ["henet_bev_feat"]);
    assert_eq!(p.inputs.optional_cache_fields, ["longtail_proposal"]);
    assert!(p.training_evidence.is_some() && p.acceptance_record.is_some() && p.model_profile.latency_ms.is_some());
    assert!(!p.limitations.is_empty() && p.activation_narrative.is_some());
    // The host reads the adapter's output instead of the field it rewrites.
    let host = std::fs::read_to_string(dir.path().join("profiles/henet-planner.ron")).unwrap();
    assert!(host.contains("henet_bev_feat_ltp_sgate8") && !host.contains("\"henet_bev_feat\""), "{host}");
    for mode in [Mode::Theoretical, Mode::Kernel] {
        let mut o = RunOpts::new(stack.clone(), Source::World { split: Split::Val, scenes: 0..1 });
        o.policy = Some(PolicyKind::ZeroShot);
        o.fps = Some(5.0);
        o.max_frames = Some(6);
        o.mode = mode;
        let r = run(&o).unwrap_or_else(|e| panic!("{mode:?}: {e}"));
        let t = r.graph.tools.iter().position(|t| t.name == "ltp-sgate8").expect("the adapter is a tool of the graph");
        assert_eq!(r.summary.frames, 6);
        assert!(r.summary.invocations[t] > 0, "{mode:?}: the adapter ran: {:?}", r.summary.invocations);
        assert_eq!(r.summary.fallbacks, 0, "{mode:?}");
    }
}

#[test]
fn a_stack_whose_host_cannot_be_rebound_is_refused_with_the_problem() {
    let dir = tempfile::tempdir().unwrap();
    let stack = exported(dir.path());
    // Point the exported host at a field nothing produces: validation names it.
    let host = dir.path().join("profiles/henet-planner.ron");
    let text = std::fs::read_to_string(&host).unwrap().replace("henet_bev_feat_ltp_sgate8", "henet_bev_feat_nobody");
    std::fs::write(&host, text).unwrap();
    let o = bin().arg("validate").arg(&stack).output().unwrap();
    assert!(!o.status.success());
    let msg = String::from_utf8_lossy(&o.stdout).to_string() + &String::from_utf8_lossy(&o.stderr);
    assert!(msg.contains("henet_bev_feat_nobody"), "{msg}");
}

#[test]
fn a_design_run_killed_midway_resumes_without_redoing_or_duplicating_verdicts() {
    let out = tempfile::tempdir().unwrap();
    let cache = tempfile::tempdir().unwrap();
    let cmd = || {
        let mut c = bin();
        c.arg("design")
            .arg(stack())
            .args(["--size", "smoke", "--gap", "ltp", "--rounds", "1", "--out"])
            .arg(out.path())
            .arg("--cache")
            .arg(cache.path())
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::null());
        c
    };
    let log = out.path().join("design-log.jsonl");
    let verdicts = || -> Vec<String> {
        std::fs::read_to_string(&log)
            .unwrap_or_default()
            .lines()
            .filter(|l| l.contains("\"event\":\"verdict\""))
            .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["candidate"].to_string())
            .collect()
    };
    let mut child = cmd().spawn().unwrap();
    let t0 = std::time::Instant::now();
    while verdicts().is_empty() && t0.elapsed() < std::time::Duration::from_secs(300) {
        if child.try_wait().unwrap().is_some() {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    // SIGKILL: no chance to clean up (if the run already finished, the rerun still must not redo it).
    let _ = child.kill();
    let _ = child.wait();
    let before = verdicts();
    eprintln!("killed after {} verdict(s)", before.len());
    assert!(!before.is_empty(), "the first run wrote at least one verdict before it was killed");
    let o = cmd().output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stdout));
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(text.contains(&format!("{} read back from the log", before.len())), "{text}");
    let after = verdicts();
    assert_eq!(
        after.len(),
        drivingagent_designer::generate::BUILTIN_FAMILIES.len(),
        "one verdict per candidate of round 0, none twice: {after:?}"
    );
    let mut unique = after.clone();
    unique.sort();
    unique.dedup();
    assert_eq!(unique.len(), after.len(), "a verdict was redone: {after:?}");
    assert_eq!(&after[..before.len()], &before[..], "the rerun kept what the killed run decided");
}
