//! The `llm` policy against a local OpenAI-compatible endpoint started by the test: a valid
//! answer is used, a repairable one is repaired, an invalid or late one is counted and the last
//! valid plan stays. The control path never waits for it.

mod common;

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpListener;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use common::{fixture, frames};
use drivingagent_scheduler::llm::{Llm, LlmSettings, parse_answer};
use drivingagent_scheduler::{InProcess, Scheduler, Settings};
use drivingagent_schemas::Action;

/// Serve one canned chat-completions answer per connection, in order; record the requests.
fn serve(answers: Vec<(Duration, String)>) -> (String, Arc<Mutex<Vec<String>>>) {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let url = format!("http://{}/v1", listener.local_addr().unwrap());
    let seen = Arc::new(Mutex::new(Vec::new()));
    let log = seen.clone();
    std::thread::spawn(move || {
        for (delay, content) in answers {
            let Ok((mut s, _)) = listener.accept() else { return };
            let mut r = BufReader::new(s.try_clone().unwrap());
            let mut len = 0usize;
            let mut head = String::new();
            loop {
                let mut line = String::new();
                r.read_line(&mut line).unwrap();
                if let Some(v) = line.to_ascii_lowercase().strip_prefix("content-length:") {
                    len = v.trim().parse().unwrap();
                }
                head.push_str(&line);
                if line == "\r\n" {
                    break;
                }
            }
            let mut body = vec![0u8; len];
            r.read_exact(&mut body).unwrap();
            log.lock().unwrap().push(format!("{head}{}", String::from_utf8_lossy(&body)));
            std::thread::sleep(delay);
            let reply =
                serde_json::json!({"choices": [{"message": {"role": "assistant", "content": content}}]}).to_string();
            let _ = write!(
                s,
                "HTTP/1.1 200 OK\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n{reply}",
                reply.len()
            );
        }
    });
    (url, seen)
}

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
    assert_eq!(plans, [Action::Refresh { period_frames: 3 }, Action::Refresh { period_frames: 1 }]);
    let stats = s.policy.stats();
    assert_eq!(stats.repaired, 1, "{stats:?}");
    assert_eq!(stats.kept_last, 2, "{stats:?} (one not JSON, one late)");
    let why = s.state.bank.long.last_rejection.clone().unwrap().to_string();
    assert!(why.contains("late") || why.contains("reading from"), "{why}");
    let first = seen.lock().unwrap()[0].clone();
    assert!(first.starts_with("POST /v1/chat/completions HTTP/1.1"), "{first}");
    assert!(first.contains("\"response_format\"") && first.contains("json_schema"), "{first}");
    assert!(first.contains("require 10 FPS") && first.contains("\\\"slow\\\""), "{first}");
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
    let e = parse_answer(r#"{"plan": []}"#, &tools, 0, 5.0).unwrap_err();
    assert!(e.contains("no `tools` array"), "{e}");
    let e = parse_answer(r#"{"tools":[{"tool":"zzz","action":"skip"}]}"#, &tools, 0, 5.0).unwrap_err();
    assert!(e.contains("names no known tool"), "{e}");
    let e = drivingagent_scheduler::llm::post_json("https://x/v1", "{}", Duration::from_millis(10)).unwrap_err();
    assert!(e.contains("only http://"), "{e}");
}
