//! The `llm` plan policy: any OpenAI-compatible chat-completions endpoint (llama.cpp server,
//! vLLM, Ollama). The prompt is structured JSON built from the profiles and short-term memory;
//! the answer is asked for under a JSON schema. The call runs on its own thread, so the control
//! path never waits for it; an answer that is invalid is repaired where it can be (unknown
//! tools dropped, a missing or zero period set to 1) and otherwise, like a late or failed
//! answer, counted and ignored — the last valid plan stays active.
//!
//! Plain `http://` only (a local or on-vehicle endpoint); no TLS. The HTTP client is `ureq`, the
//! answer's schema generated from [`Answer`] with `schemars`.

use std::sync::mpsc::{Receiver, TryRecvError, channel};
use std::time::{Duration, Instant};

use drivingagent_schemas::{Action, SchedulePlan, ToolPlan};
use serde_json::{Value, json};

use crate::policy::{PlanPolicy, PolicyContext, PolicyStats, Reply};

#[derive(Clone, Debug)]
pub struct LlmSettings {
    /// Base URL, e.g. `http://127.0.0.1:8080/v1`.
    pub endpoint: String,
    pub model: String,
    /// An answer later than this is ignored (the last valid plan stays).
    pub timeout: Duration,
}

/// A request in flight: the answer channel, when it was sent, the event time it was asked at
/// and the FPS requirement it was asked for.
struct Waiting {
    rx: Receiver<Result<String, String>>,
    since: Instant,
    asked_ns: u64,
    fps: f64,
}

pub struct Llm {
    settings: LlmSettings,
    tools: Vec<String>,
    waiting: Option<Waiting>,
    stats: PolicyStats,
    pub last_prompt: String,
}

pub const SYSTEM: &str = "You are the scheduling agent of an autonomous-driving stack. Every tool has a fixed latency per call. \
Choose for each tool one action: refresh (recompute every period_frames frames), reuse (use the cached output while valid) or skip. \
Meet the FPS requirement (theoretical compute FPS = 1000 / expected ms per frame) while keeping planning quality. \
A tool whose required input comes from a skipped tool cannot run; at least one planner must run. Answer with JSON only.";

// An answer as the model must give it. The JSON schema sent with each request is generated from
// this type (`answer_schema`), then narrowed to the stack's tool names; every field is required
// and nothing else is allowed (what strict structured-output modes ask for); the `///` lines
// below are the schema's descriptions, so they speak to the model. `parse_answer` stays
// lenient: it repairs what it can of an answer that ignored the schema.
/// A schedule plan for the upcoming frames.
#[derive(Debug, serde::Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Answer {
    /// One entry per tool the plan sets; tools not named keep their profile's default mode.
    pub tools: Vec<AnswerTool>,
    /// Why, in a sentence (kept with the plan and in the log).
    pub rationale: String,
}

#[derive(Debug, serde::Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct AnswerTool {
    /// The tool's name in the stack.
    pub tool: String,
    pub action: AnswerAction,
    /// With `refresh`: recompute every this many frames (at least 1). Ignored otherwise.
    #[schemars(range(min = 1))]
    pub period_frames: u32,
}

#[derive(Debug, serde::Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "lowercase")]
/// refresh: recompute (inline now, or in the background for later frames); reuse: use the
/// cached output while it is valid; skip: leave the tool out.
pub enum AnswerAction {
    Refresh,
    Reuse,
    Skip,
}

/// The JSON schema of an answer: generated from [`Answer`], every subschema inlined, the tool
/// name narrowed to this stack's tools.
pub fn answer_schema(tools: &[String]) -> Value {
    let settings = schemars::generate::SchemaSettings::draft2020_12().with(|s| {
        s.inline_subschemas = true;
        s.meta_schema = None;
    });
    let mut schema = settings.into_generator().into_root_schema_for::<Answer>().to_value();
    if let Some(tool) = schema.pointer_mut("/properties/tools/items/properties/tool") {
        tool["enum"] = json!(tools);
    }
    schema
}

/// The structured prompt: profiles (through the graph) and short-term memory.
pub fn prompt(cx: &PolicyContext) -> Value {
    let g = cx.g;
    let long = cx.long;
    let s = cx.short;
    let tools: Vec<Value> = g
        .tools
        .iter()
        .enumerate()
        .map(|(t, tool)| {
            let rec = &long.tools[t];
            json!({
                "name": tool.name,
                "execution": format!("{:?}", tool.class).to_lowercase(),
                "latency_ms": tool.latency_ms,
                "inputs": tool.inputs.iter().map(|i| json!({"field": g.fields[i.field].name, "optional": i.optional})).collect::<Vec<_>>(),
                "outputs": tool.outputs.iter().map(|&f| json!({"field": g.fields[f].name, "validity": format!("{:?}", g.fields[f].validity)})).collect::<Vec<_>>(),
                "current_action": format!("{:?}", long.active.actions[t]),
                "invocations": rec.invocations,
                "observed_ms": rec.observed_ms,
                "in_flight": rec.in_flight.is_some(),
                "last_error": rec.last_error.as_ref().map(|e| e.to_string()),
            })
        })
        .collect();
    json!({
        "instruction": format!("require {} FPS", cx.fps_requirement),
        "budget_ms_per_frame": 1000.0 / cx.fps_requirement,
        "frame_interval_ms": cx.frame_interval_ns as f64 / 1e6,
        "control_outputs": g.control.iter().map(|&c| g.fields[c].name.clone()).collect::<Vec<_>>(),
        "tools": tools,
        "short_term": {
            "event_time_s": cx.now_ns as f64 / 1e9,
            "ego_speed_mps": s.ego_speed,
            "ego_accel_mps_per_frame": s.ego_accel,
            "scene_change": s.scene_change,
            "background_in_flight": s.background_in_flight,
            "predicted_fps": finite(s.predicted_fps),
            "measured_fps": finite(s.measured_fps),
            "discrepancy": finite(s.discrepancy),
            "recent_degraded": s.recent_degraded,
            "recent_fallbacks": s.recent_fallbacks,
        },
    })
}

fn finite(v: f64) -> Value {
    if v.is_finite() { json!(v) } else { Value::Null }
}

/// The most of an answer that is read (a plan is a few hundred bytes).
const MAX_ANSWER_BYTES: u64 = 4 << 20;

/// POST a JSON body to `url` (`http://` only: a local or on-vehicle endpoint) with `ureq`:
/// connect and whole-call timeouts, chunked and multi-byte UTF-8 replies decoded whole (a
/// character split across chunks is not corrupted), a non-2xx status named with the start of
/// its body. The response body.
pub fn post_json(url: &str, body: &str, timeout: Duration) -> Result<String, String> {
    if !url.starts_with("http://") {
        return Err(format!("endpoint `{url}`: only http:// is supported (no TLS in this build)"));
    }
    let agent: ureq::Agent = ureq::Agent::config_builder()
        .timeout_connect(Some(timeout.min(Duration::from_secs(5))))
        .timeout_global(Some(timeout))
        .http_status_as_error(false)
        .build()
        .into();
    let mut response = agent.post(url).header("Content-Type", "application/json").send(body).map_err(|e| match e {
        ureq::Error::Timeout(t) => format!("reading from `{url}`: no answer within {timeout:?} ({t})"),
        other => format!("cannot reach `{url}`: {other}"),
    })?;
    let status = response.status();
    let text = response
        .body_mut()
        .with_config()
        .limit(MAX_ANSWER_BYTES)
        .read_to_string()
        .map_err(|e| format!("reading from `{url}`: {e}"))?;
    if !status.is_success() {
        let start: String = text.chars().take(200).collect();
        return Err(format!("endpoint answered `{status}`: {start}"));
    }
    Ok(text)
}

/// Turn the model's message into a plan, repairing what can be repaired. Returns the plan and
/// whether it needed repair.
pub fn parse_answer(content: &str, tools: &[String], now_ns: u64, fps: f64) -> Result<(SchedulePlan, bool), String> {
    let mut repaired = false;
    let v: Value = match serde_json::from_str(content) {
        Ok(v) => v,
        Err(e) => {
            // Models sometimes wrap the JSON in prose or a code fence: take the outer object.
            let (a, b) = (content.find('{'), content.rfind('}'));
            match (a, b) {
                (Some(a), Some(b)) if a < b => {
                    repaired = true;
                    serde_json::from_str(&content[a..=b]).map_err(|_| format!("the answer is not JSON: {e}"))?
                }
                _ => return Err(format!("the answer is not JSON: {e}")),
            }
        }
    };
    let list = v.get("tools").and_then(Value::as_array).ok_or("the answer has no `tools` array")?;
    let mut plan_tools = Vec::new();
    for item in list {
        let name = item.get("tool").and_then(Value::as_str).unwrap_or("");
        if !tools.iter().any(|t| t == name) || plan_tools.iter().any(|p: &ToolPlan| p.tool == name) {
            repaired = true;
            continue;
        }
        let action = match item.get("action").and_then(Value::as_str).map(str::to_ascii_lowercase).as_deref() {
            Some("refresh") => {
                let p = item.get("period_frames").and_then(Value::as_u64).unwrap_or(0);
                if p == 0 {
                    repaired = true;
                }
                let period = p.clamp(1, u32::MAX as u64) as u32;
                // A phase is optional (not in the answer schema): kept when it fits the period.
                let phase = item.get("phase_frames").and_then(Value::as_u64);
                match phase {
                    Some(ph) if ph < u64::from(period) => {
                        Action::Refresh { period_frames: period, phase_frames: Some(ph as u32) }
                    }
                    Some(_) => {
                        repaired = true;
                        Action::refresh(period)
                    }
                    None => Action::refresh(period),
                }
            }
            Some("reuse") => Action::Reuse,
            Some("skip") => Action::Skip,
            _ => {
                repaired = true;
                continue;
            }
        };
        plan_tools.push(ToolPlan { tool: name.to_string(), action });
    }
    if plan_tools.is_empty() {
        return Err("the answer names no known tool with a known action".into());
    }
    let plan = SchedulePlan {
        made_at_ns: now_ns,
        effective_from_ns: now_ns + 1,
        fps_requirement: Some(fps),
        tools: plan_tools,
        rationale: v.get("rationale").and_then(Value::as_str).map(str::to_string),
    };
    Ok((plan, repaired))
}

impl Llm {
    pub fn new(settings: LlmSettings, tools: Vec<String>) -> Llm {
        Llm { settings, tools, waiting: None, stats: PolicyStats::default(), last_prompt: String::new() }
    }
}

impl PlanPolicy for Llm {
    fn name(&self) -> &'static str {
        "llm"
    }

    fn request(&mut self, cx: &PolicyContext) -> Reply {
        self.stats.calls += 1;
        let user = prompt(cx).to_string();
        let body = json!({
            "model": self.settings.model,
            "temperature": 0,
            "messages": [{"role": "system", "content": SYSTEM}, {"role": "user", "content": user}],
            "response_format": {"type": "json_schema", "json_schema": {"name": "schedule_plan", "strict": true, "schema": answer_schema(&self.tools)}},
        })
        .to_string();
        self.last_prompt = user;
        let url = format!("{}/chat/completions", self.settings.endpoint.trim_end_matches('/'));
        let timeout = self.settings.timeout;
        let (tx, rx) = channel();
        std::thread::spawn(move || {
            let r = post_json(&url, &body, timeout).and_then(|text| {
                let v: Value =
                    serde_json::from_str(&text).map_err(|e| format!("the endpoint's reply is not JSON: {e}"))?;
                v.pointer("/choices/0/message/content")
                    .and_then(Value::as_str)
                    .map(str::to_string)
                    .ok_or_else(|| "the reply has no choices[0].message.content".to_string())
            });
            let _ = tx.send(r);
        });
        self.waiting = Some(Waiting { rx, since: Instant::now(), asked_ns: cx.now_ns, fps: cx.fps_requirement });
        Reply::Pending
    }

    fn poll(&mut self) -> Option<Result<SchedulePlan, String>> {
        let w = self.waiting.as_ref()?;
        let r = match w.rx.try_recv() {
            Ok(Ok(content)) => match parse_answer(&content, &self.tools, w.asked_ns, w.fps) {
                Ok((plan, repaired)) => {
                    self.stats.repaired += repaired as u64;
                    Ok(plan)
                }
                Err(e) => Err(e),
            },
            Ok(Err(e)) => Err(e),
            Err(TryRecvError::Empty) if w.since.elapsed() <= self.settings.timeout => return None,
            Err(TryRecvError::Empty) => Err(format!("no answer within {:?} (late)", self.settings.timeout)),
            Err(TryRecvError::Disconnected) => Err("the request thread ended without an answer".into()),
        };
        self.waiting = None;
        // An error is counted when the scheduler rejects it (`rejected`), like an invalid plan.
        Some(r)
    }

    fn stats(&self) -> PolicyStats {
        self.stats
    }

    fn rejected(&mut self) {
        self.stats.kept_last += 1;
    }

    fn fork(&self) -> Option<Box<dyn PlanPolicy>> {
        None
    }
}
