//! The stack file: which tools run, from which profiles, with which worker and scheduler
//! settings. One file describes one deployable stack; its name scopes every shared-memory
//! service, so two stacks on one machine never collide.

use serde::{Deserialize, Serialize};

use crate::diag::Checker;

#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Stack {
    pub name: String,
    /// Paths relative to the stack file.
    pub blueprint: String,
    pub latency_table: String,
    pub tools: Vec<StackTool>,
    #[serde(default)]
    pub scheduler: SchedulerSettings,
}

#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct StackTool {
    /// Path of the agent-tool profile, relative to the stack file; the tool's name is the
    /// profile's `name`.
    pub profile: String,
    #[serde(default)]
    pub worker: WorkerSettings,
}

#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct WorkerSettings {
    /// ONNX Runtime intra-op threads.
    pub intra_threads: u16,
    /// CPU cores the worker process is pinned to (empty: not pinned).
    pub cpu_pin: Vec<usize>,
    /// Pad every call to the tool's latency-table value (reproduces the paper's timing regime
    /// on a CPU; results are then labelled as padded).
    pub pad_to_latency_table: bool,
    /// How long a waiting side spins before it blocks on a wake-up, in microseconds.
    pub spin_us: u32,
    /// Heartbeat period; a worker silent for 3 periods is declared hung.
    pub heartbeat_ms: u32,
    /// Deadline of one call to this tool (ms). Unset: 10 × the tool's expected latency (the
    /// profile's measured `model_profile.latency_ms`, else the latency table's value), at
    /// least 20 ms. A hung inline tool holds the control path for one deadline, once.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub deadline_ms: Option<f64>,
}

impl Default for WorkerSettings {
    fn default() -> Self {
        WorkerSettings {
            intra_threads: 1,
            cpu_pin: Vec::new(),
            pad_to_latency_table: false,
            spin_us: 50,
            heartbeat_ms: 200,
            deadline_ms: None,
        }
    }
}

#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SchedulerSettings {
    /// Input frame rate of the stream (Hz); fixed by the sensor, not by the scheduler.
    pub input_hz: f64,
    /// The FPS requirement given to the plan policy ("require 5 FPS").
    pub fps_requirement: f64,
    /// Plan policy name (`all-on`, `fixed-rate`, `zero-shot`, `llm`, `oracle`).
    pub policy: String,
    /// Cores for the scheduler thread (empty: not pinned).
    pub cpu_pin: Vec<usize>,
    /// Least event time between two plan-policy calls.
    pub min_plan_interval_ms: f64,
    /// Most asynchronous refreshes in flight at once.
    pub max_background: u32,
    /// The fields that can carry the frame's control output (a trajectory), in order of
    /// preference: each frame publishes the first one a tool produced for it. Several entries
    /// let a stack hold two planners and a plan choose between them. Empty: the stack
    /// publishes no control output (e.g. a transport benchmark); `drivingagent run` needs one.
    pub control_outputs: Vec<String>,
}

impl Default for SchedulerSettings {
    fn default() -> Self {
        SchedulerSettings {
            input_hz: 2.0,
            fps_requirement: 5.0,
            policy: "zero-shot".into(),
            cpu_pin: Vec::new(),
            min_plan_interval_ms: 1000.0,
            max_background: 4,
            control_outputs: Vec::new(),
        }
    }
}

impl Stack {
    pub fn check(&self, cx: &mut Checker) {
        cx.identifier("name", "stack name", &self.name);
        if self.tools.is_empty() {
            cx.error("tools", "a stack needs at least one tool");
        }
        cx.no_duplicates("tools", "profile path", self.tools.iter().map(|t| t.profile.as_str()));
        for (i, t) in self.tools.iter().enumerate() {
            if t.worker.intra_threads == 0 {
                cx.error(format!("tools[{i}].worker.intra_threads"), "intra_threads must be ≥ 1");
            }
            if t.worker.heartbeat_ms == 0 {
                cx.error(format!("tools[{i}].worker.heartbeat_ms"), "heartbeat_ms must be ≥ 1");
            }
            if let Some(d) = t.worker.deadline_ms
                && !(d.is_finite() && d > 0.0)
            {
                cx.error(
                    format!("tools[{i}].worker.deadline_ms"),
                    format!("deadline_ms must be a number > 0, got {d}"),
                );
            }
        }
        let s = &self.scheduler;
        for (field, v) in [("scheduler.input_hz", s.input_hz), ("scheduler.fps_requirement", s.fps_requirement)] {
            if !(v.is_finite() && v > 0.0) {
                cx.error(field, format!("must be a number > 0, got {v}"));
            }
        }
        cx.finite_non_negative("scheduler.min_plan_interval_ms", "min_plan_interval_ms", s.min_plan_interval_ms);
        const POLICIES: [&str; 5] = ["all-on", "fixed-rate", "zero-shot", "llm", "oracle"];
        if !POLICIES.contains(&s.policy.as_str()) {
            cx.error(
                "scheduler.policy",
                format!("unknown plan policy `{}` (one of: {})", s.policy, POLICIES.join(", ")),
            );
        }
    }
}
