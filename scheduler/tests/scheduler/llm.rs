//! The `llm` policy against a local OpenAI-compatible endpoint started by the test: a valid
//! answer is used, a repairable one is repaired, an invalid or late one is counted and the last
//! valid plan stays. The control path never waits for it.

use std::net::TcpListener;
use std::time::Duration;

use crate::chat_server::{serve, serve_raw};
use crate::common::{fixture, frames};
use drivingagent_scheduler::llm::{Llm, LlmSettings, parse_answer};
use drivingagent_scheduler::{InProcess, Scheduler, Settings};
use drivingagent_schemas::Action;

#[test]
fn the_llm_policy_uses_repairs_or_ignores_each_answer_and_keeps_the_last_valid_plan() {
    let f = fixture();
    let now = Duration::ZERO;
    let (url, seen) = serve(vec![
        (now, r#"{"tools": [{"tool": "det", "action": "refresh", "period_frames": 3}], "rationale": "save det"}"#.into()),
        (now, "Sure! ```json\n{\"tools\": [{\"tool\": \"det\", \"action\": \"refresh\", \"period_frames\": 0}, {\"tool\": \"radar\", \"action\": \"skip\"}]}\n```".into()),
        (now, "I cannot decide.".into()),
        (Duration::from_millis(900), r#"{"tools": [{"tool": "det", "action": "skip"}]}"#.into()),
    ]);
    let tools = f.graph.tools.iter().map(|t| t.name.clone()).collect();
    let llm = Llm::new(LlmSettings { endpoint: url, model: "test".into(), timeout: Duration::from_millis(300) }, tools);
    let mut st = Settings::from_stack(&f.stack.stack.value.scheduler);
    st.min_plan_interval_ns = 0; // ask whenever no call is pending
    let mut exec = InProcess::new(&f.stack, &f.graph).unwrap();
    let mut s = Scheduler::new(f.graph.clone(), st, Box::new(llm));
    let mut rec = s.record();
    let det = f.graph.tool("det").unwrap();
    let mut plans = Vec::new();
    for fr in frames(400, 400) {
        s.step(&mut exec, &fr, &mut rec);
        assert!(rec.control_field.is_some());
        if rec.plan_activated {
            plans.push(s.state.bank.long.active.actions[det].clone());
        }
        if seen.lock().unwrap().len() == 4 && s.policy.stats().kept_last >= 2 {
            break;
        }
        std::thread::sleep(Duration::from_millis(5)); // let the endpoint answer
    }
    assert_eq!(plans, [Action::refresh(3), Action::refresh(1)]);
    let stats = s.policy.stats();
    assert_eq!(stats.repaired, 1, "{stats:?}");
    assert_eq!(stats.kept_last, 2, "{stats:?} (one not JSON, one late)");
    let why = s.state.bank.long.last_rejection.clone().unwrap().to_string();
    assert!(why.contains("late") || why.contains("reading from"), "{why}");
    let first = seen.lock().unwrap()[0].clone();
    assert!(first.head.starts_with("POST /v1/chat/completions HTTP/1.1"), "{first:?}");
    let body = &first.body;
    assert!(body.contains("\"response_format\"") && body.contains("json_schema"), "{body}");
    assert!(body.contains("require 10 FPS") && body.contains("\\\"slow\\\""), "{body}");
}

#[test]
fn answers_are_parsed_strictly_and_repairs_are_named() {
    let tools = vec!["a".to_string(), "b".to_string()];
    let (p, repaired) =
        parse_answer(r#"{"tools":[{"tool":"a","action":"Reuse"},{"tool":"b","action":"skip"}]}"#, &tools, 7, 5.0)
            .unwrap();
    assert!(!repaired);
    assert_eq!((p.made_at_ns, p.effective_from_ns, p.fps_requirement), (7, 8, Some(5.0)));
    assert_eq!(p.tools[0].action, Action::Reuse);
    // A phase is optional; one that does not fit its period is dropped, as a repair.
    let (p, repaired) = parse_answer(
        r#"{"tools":[{"tool":"a","action":"refresh","period_frames":4,"phase_frames":1},{"tool":"b","action":"skip"}]}"#,
        &tools,
        7,
        5.0,
    )
    .unwrap();
    assert!(!repaired);
    assert_eq!(p.tools[0].action, Action::Refresh { period_frames: 4, phase_frames: Some(1) });
    let (p, repaired) = parse_answer(
        r#"{"tools":[{"tool":"a","action":"refresh","period_frames":4,"phase_frames":4}]}"#,
        &tools,
        7,
        5.0,
    )
    .unwrap();
    assert!(repaired);
    assert_eq!(p.tools[0].action, Action::refresh(4));
    let e = parse_answer(r#"{"plan": []}"#, &tools, 0, 5.0).unwrap_err();
    assert!(e.contains("no `tools` array"), "{e}");
    let e = parse_answer(r#"{"tools":[{"tool":"zzz","action":"skip"}]}"#, &tools, 0, 5.0).unwrap_err();
    assert!(e.contains("names no known tool"), "{e}");
    let e = drivingagent_scheduler::llm::post_json("https://x/v1", "{}", Duration::from_millis(10)).unwrap_err();
    assert!(e.contains("only http://"), "{e}");
}

#[test]
fn a_chunked_reply_with_a_character_split_across_chunks_is_read_whole() {
    // "é" is two bytes (C3 A9): the first chunk ends after C3, the second starts with A9.
    let text = "{\"content\":\"vérifié\"}".as_bytes().to_vec();
    let cut = text.iter().position(|&b| b == 0xC3).unwrap() + 1;
    let (a, b) = text.split_at(cut);
    let mut reply = b"HTTP/1.1 200 OK\r\nContent-Type: application/json\r\nTransfer-Encoding: chunked\r\n\r\n".to_vec();
    for part in [a, b] {
        reply.extend(format!("{:x}\r\n", part.len()).as_bytes());
        reply.extend(part);
        reply.extend(b"\r\n");
    }
    reply.extend(b"0\r\n\r\n");
    let url = serve_raw(reply, Duration::ZERO);
    let got = drivingagent_scheduler::llm::post_json(&url, "{}", Duration::from_secs(5)).unwrap();
    assert_eq!(got, "{\"content\":\"vérifié\"}");
}

#[test]
fn a_silent_endpoint_times_out_and_a_bad_status_is_named() {
    let url = serve_raw(b"HTTP/1.1 200 OK\r\nContent-Length: 2\r\n\r\n{}".to_vec(), Duration::from_secs(3));
    let t0 = std::time::Instant::now();
    let e = drivingagent_scheduler::llm::post_json(&url, "{}", Duration::from_millis(300)).unwrap_err();
    assert!(t0.elapsed() < Duration::from_secs(2), "the timeout held: {:?}", t0.elapsed());
    assert!(e.contains("no answer within"), "{e}");
    let url =
        serve_raw(b"HTTP/1.1 503 Service Unavailable\r\nContent-Length: 7\r\n\r\nloading".to_vec(), Duration::ZERO);
    let e = drivingagent_scheduler::llm::post_json(&url, "{}", Duration::from_secs(5)).unwrap_err();
    assert!(e.contains("503") && e.contains("loading"), "{e}");
    // Nothing listens there: named, not a hang.
    let free = TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap();
    let e =
        drivingagent_scheduler::llm::post_json(&format!("http://{free}/v1"), "{}", Duration::from_secs(5)).unwrap_err();
    assert!(e.contains("cannot reach"), "{e}");
}

#[test]
fn the_answer_schema_is_generated_from_the_plan_types_and_admits_only_the_stacks_tools() {
    let tools = vec!["det".to_string(), "plan".to_string()];
    let s = drivingagent_scheduler::llm::answer_schema(&tools);
    let item = s.pointer("/properties/tools/items").expect("tools is an array of objects");
    assert_eq!(item["properties"]["tool"]["enum"], serde_json::json!(["det", "plan"]), "{s}");
    assert_eq!(item["properties"]["action"]["enum"], serde_json::json!(["refresh", "reuse", "skip"]), "{s}");
    assert_eq!(item["properties"]["period_frames"]["minimum"], serde_json::json!(1), "{s}");
    assert_eq!(item["additionalProperties"], serde_json::json!(false), "{s}");
    assert_eq!(s["additionalProperties"], serde_json::json!(false), "{s}");
    let mut required: Vec<&str> = item["required"].as_array().unwrap().iter().map(|v| v.as_str().unwrap()).collect();
    required.sort();
    assert_eq!(required, ["action", "period_frames", "tool"], "{s}");
    assert!(!s.to_string().contains("$ref"), "inlined: {s}");
}
