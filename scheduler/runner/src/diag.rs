//! The diagnostics service `da/<stack>/diagnostics`: what a running stack is doing, published
//! by the run ~10 times a second (after the first frame, then at most once per period) as one
//! JSON document per sample (a `u8`
//! tensor in the project's wire format; history 1, so a reader that connects late gets the
//! latest at once). `drivingagent top` reads it; so can anyone (`describe` names it).
//!
//! Per tool: state (in-process / ready / busy / restarting / failed / stopped), calls,
//! reuses, skips, degradations, failures, restarts, in flight, last and p99 service time over
//! the last 256 calls; the active plan, when it took effect and who wrote it; predicted vs
//! windowed FPS; every memory-bank field's age; the input and control-output counters (rejected,
//! non-finite, dropped frames; held fallbacks).
//!
//! Cost: the snapshot is built and published after the frame's control output, at most once
//! per period, from counters the run keeps anyway (per frame it only pushes the frame's call
//! times into fixed rings): nothing on the control path.

use std::time::{Duration, Instant};

use drivingagent_runtime::ipc::{self, SampleMeta, Sizing, TensorPublisher, TensorSubscriber};
use drivingagent_runtime::protocol::Names;
use drivingagent_scheduler::log::Summary;
use drivingagent_scheduler::trace::SpanKind;
use drivingagent_scheduler::{Executor, FrameRecord, Graph, Scheduler};
use drivingagent_schemas::DType;
use drivingagent_schemas::wire::WireKind;
use serde_json::{Value, json};

/// The diagnostics service's sizing: a few readers, the latest sample kept for late ones.
pub const DIAG_SIZING: Sizing = Sizing { max_subscribers: 8, hold: 1, buffer: 2, history: 1 };

/// Default publishing rate.
pub const DIAG_HZ: f64 = 10.0;

/// The last `N` values of a quantity (µs).
#[derive(Clone)]
struct Ring {
    v: [f32; 256],
    len: usize,
    at: usize,
}

impl Ring {
    fn new() -> Ring {
        Ring { v: [0.0; 256], len: 0, at: 0 }
    }
    fn push(&mut self, x: f32) {
        self.v[self.at] = x;
        self.at = (self.at + 1) % self.v.len();
        self.len = (self.len + 1).min(self.v.len());
    }
    fn last(&self) -> Option<f32> {
        (self.len > 0).then(|| self.v[(self.at + self.v.len() - 1) % self.v.len()])
    }
    /// The `q` quantile (nearest rank) of what the ring holds.
    fn quantile(&self, q: f64) -> Option<f32> {
        if self.len == 0 {
            return None;
        }
        let mut s: Vec<f32> = self.v[..self.len].to_vec();
        s.sort_by(f32::total_cmp);
        Some(s[((q * self.len as f64).ceil() as usize).clamp(1, self.len) - 1])
    }
}

fn ring_json(r: &Ring) -> Value {
    json!({"last": r.last(), "p50": r.quantile(0.5), "p99": r.quantile(0.99)})
}

/// The input counters of a live run.
#[derive(Clone, Copy, Debug, Default)]
pub struct InputCounts {
    pub rejected: u64,
    pub nonfinite: u64,
    pub dropped: u64,
}

/// The publishing side, owned by the run.
pub(crate) struct Diagnostics {
    _node: iceoryx2::node::Node<ipc::Svc>,
    publisher: TensorPublisher,
    period: Duration,
    last: Option<Instant>,
    started: Instant,
    mode: &'static str,
    policy: String,
    service_us: Vec<Ring>,
    control_us: Ring,
    plan: String,
    plan_since: Option<u64>,
    pub(crate) input: InputCounts,
    pub(crate) published: u64,
}

impl Diagnostics {
    pub(crate) fn open(g: &Graph, hz: f64, mode: &'static str, policy: &str) -> Result<Diagnostics, String> {
        let node = ipc::node(&format!("da-{}-diag-{}", g.stack, std::process::id())).map_err(|e| e.to_string())?;
        let name = Names::new(&g.stack).diagnostics();
        let publisher = TensorPublisher::open(&node, &name, DIAG_SIZING, 64 * 1024).map_err(|e| e.to_string())?;
        Ok(Diagnostics {
            _node: node,
            publisher,
            period: Duration::from_secs_f64(1.0 / hz),
            last: None,
            started: Instant::now(),
            mode,
            policy: policy.to_string(),
            service_us: vec![Ring::new(); g.tools.len()],
            control_us: Ring::new(),
            plan: String::new(),
            plan_since: None,
            input: InputCounts::default(),
            published: 0,
        })
    }

    /// Every frame: fold its call times in; publish when the period has passed (or `force`).
    pub(crate) fn frame(
        &mut self,
        g: &Graph,
        rec: &FrameRecord,
        sched: &Scheduler,
        exec: &mut dyn Executor,
        summary: &Summary,
        force: bool,
    ) -> Result<(), String> {
        for c in &rec.trace.calls {
            let us = match (c.kind, c.worker) {
                (_, Some(w)) => w.service_ns as f32 / 1e3,
                (SpanKind::Inline | SpanKind::Dispatch, None) => (c.end_ns - c.start_ns) as f32 / 1e3,
                (SpanKind::Landed, None) => continue,
            };
            self.service_us[c.tool].push(us);
        }
        self.control_us.push(rec.control_path_ns as f32 / 1e3);
        if rec.plan_code != self.plan {
            self.plan.clone_from(&rec.plan_code);
            self.plan_since = Some(rec.frame_id);
        }
        if !force && self.last.is_some_and(|t| t.elapsed() < self.period) {
            return Ok(());
        }
        self.last = Some(Instant::now());
        let doc = self.snapshot(g, rec, sched, exec, summary).to_string();
        let bytes = doc.as_bytes();
        let meta = SampleMeta {
            kind: WireKind::Response,
            request_id: 0,
            frame_id: rec.frame_id,
            event_time_ns: rec.event_time_ns,
            compute_ns: 0,
            started: None,
            flags: 0,
        };
        let dims = [bytes.len() as u64];
        self.publisher
            .publish(meta, &[(DType::U8, &dims)], |_, dst| dst.copy_from_slice(bytes))
            .map_err(|e| format!("diagnostics: {e}"))?;
        self.published += 1;
        Ok(())
    }

    fn snapshot(
        &self,
        g: &Graph,
        rec: &FrameRecord,
        sched: &Scheduler,
        exec: &mut dyn Executor,
        summary: &Summary,
    ) -> Value {
        let long = &sched.state.bank.long;
        let tools: Vec<Value> = g
            .tools
            .iter()
            .enumerate()
            .map(|(t, tool)| {
                let r = &long.tools[t];
                let w = exec.worker_view(t);
                let state = match w {
                    None => "in-process",
                    Some(w) if w.state == "ready" && r.in_flight.is_some() => "busy",
                    Some(w) => w.state,
                };
                json!({
                    "name": tool.name,
                    "class": format!("{:?}", tool.class).to_lowercase(),
                    "state": if r.disabled.is_some() { "disabled" } else { state },
                    "pid": w.map(|w| w.pid),
                    "restarts": w.map_or(0, |w| w.restarts),
                    "worker_calls": w.map(|w| w.calls),
                    "calls": summary.invocations[t],
                    "reused": summary.reused[t],
                    "skipped": summary.skipped[t],
                    "degraded": summary.degraded[t],
                    "failures": r.failures,
                    "timeouts": r.timeouts,
                    "exhausted": r.exhausted,
                    "in_flight": r.in_flight.is_some(),
                    "service_us": ring_json(&self.service_us[t]),
                    "last_error": r.last_error.as_ref().map(|e| e.to_string()),
                })
            })
            .collect();
        let now_ns = rec.event_time_ns;
        let bank: Vec<Value> = long
            .entries
            .iter()
            .enumerate()
            .map(|(f, e)| {
                json!({
                    "field": g.fields[f].name,
                    "present": e.present,
                    "frame": e.present.then_some(e.frame),
                    "age_ms": e.present.then(|| now_ns.saturating_sub(e.computed_for_ns) as f64 / 1e6),
                })
            })
            .collect();
        json!({
            "stack": g.stack,
            "pid": std::process::id(),
            "mode": self.mode,
            "policy": self.policy,
            "uptime_s": self.started.elapsed().as_secs_f64(),
            "frames": summary.frames,
            "frame_id": rec.frame_id,
            "event_time_ns": rec.event_time_ns,
            "fps": {
                "required": sched.settings.fps_requirement,
                "predicted": rec.predicted_fps,
                "window_theoretical": rec.window_fps,
                "window_measured": rec.measured_window_fps,
                "average": summary.avg_fps(),
            },
            "plan": {
                "code": rec.plan_code,
                "since_frame": self.plan_since,
                "author": self.policy,
                "policy_calls": summary.policy_calls,
                "plans_rejected": summary.plans_rejected,
            },
            "control": {
                "from": rec.control_field.map(|c| g.fields[c].name.as_str()),
                "fallbacks": summary.fallbacks,
                "nonfinite": summary.nonfinite_controls,
                "path_us": ring_json(&self.control_us),
            },
            "input": {"rejected": self.input.rejected, "nonfinite": self.input.nonfinite, "dropped": self.input.dropped},
            "tools": tools,
            "bank": bank,
        })
    }
}

/// The reading side (`drivingagent top`, tests).
pub struct DiagnosticsReader {
    _node: iceoryx2::node::Node<ipc::Svc>,
    sub: TensorSubscriber,
}

impl DiagnosticsReader {
    pub fn open(stack: &str) -> Result<DiagnosticsReader, String> {
        let node = ipc::node(&format!("da-{stack}-diag-in-{}", std::process::id())).map_err(|e| e.to_string())?;
        let sub =
            TensorSubscriber::open(&node, &Names::new(stack).diagnostics(), DIAG_SIZING).map_err(|e| e.to_string())?;
        Ok(DiagnosticsReader { _node: node, sub })
    }

    /// The newest snapshot received so far (None before the first).
    pub fn latest(&mut self) -> Result<Option<Value>, String> {
        self.sub.drain().map_err(|e| e.to_string())?;
        let Some(s) = self.sub.latest() else { return Ok(None) };
        let (_, bytes) = s.tensor(0).map_err(|e| format!("diagnostics sample: {e}"))?;
        serde_json::from_slice(bytes).map(Some).map_err(|e| format!("diagnostics sample is not JSON: {e}"))
    }
}
