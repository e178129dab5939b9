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
    /// The largest sample (MiB) this tool's input and output services may grow to. A tensor
    /// service sizes its shared memory for its first samples and grows it (doubling) when a
    /// larger one is sent; the limit keeps a runaway producer (a symbol bound to a huge value,
    /// a bug) from filling `/dev/shm`: a larger sample is refused with a typed error and
    /// counted, and nothing is sent. Unset: [`SAMPLE_GROWTH`] × the tool's tensors with every
    /// symbol dimension 1 (plus the header).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub max_sample_mib: Option<f64>,
    /// The tool runs on another host: a bridge process on this host serves the tool's
    /// services and forwards each call over Zenoh to `drivingagent worker --remote` there.
    /// Unset: the tool runs here, in its own ONNX Runtime worker.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub remote: Option<RemoteWorker>,
}

/// Where a tool's remote worker listens and how long a call to it may take
/// (`worker.remote` in the stack file).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RemoteWorker {
    /// The Zenoh endpoint the remote worker listens on, `tcp/<host>:<port>` (e.g.
    /// `tcp/10.0.0.2:7447`); the bridge connects to it.
    pub endpoint: String,
    /// How long the bridge waits for the remote's answer to one call before it answers the
    /// call with a timeout (ms). At most 3 heartbeats (`heartbeat_ms`): the bridge reports its
    /// health between calls, and a silent bridge counts as hung.
    #[serde(default = "RemoteWorker::default_timeout_ms")]
    pub timeout_ms: u32,
    /// How long the link may stay silent before either side counts the other as gone (ms;
    /// Zenoh's link lease): a remote that vanished without closing its connection (a cut
    /// cable, a powered-off host) is noticed this late.
    #[serde(default = "RemoteWorker::default_lease_ms")]
    pub lease_ms: u32,
}

impl RemoteWorker {
    fn default_timeout_ms() -> u32 {
        500
    }
    fn default_lease_ms() -> u32 {
        1000
    }

    /// `(host, port)` of a `tcp/<host>:<port>` endpoint, or why it is not one.
    pub fn tcp_host_port(&self) -> Result<(&str, u16), String> {
        let Some(rest) = self.endpoint.strip_prefix("tcp/") else {
            return Err(format!("endpoint `{}` is not `tcp/<host>:<port>`", self.endpoint));
        };
        let Some((host, port)) = rest.rsplit_once(':') else {
            return Err(format!("endpoint `{}` has no `:<port>`", self.endpoint));
        };
        let port: u16 = port.parse().map_err(|_| format!("endpoint `{}`: `{port}` is not a port", self.endpoint))?;
        if host.is_empty() || port == 0 {
            return Err(format!("endpoint `{}` needs a host and a port ≥ 1", self.endpoint));
        }
        Ok((host, port))
    }
}

/// How far a tensor service may grow beyond its tensors at batch 1 when the stack file sets no
/// `worker.max_sample_mib`.
pub const SAMPLE_GROWTH: usize = 16;

impl WorkerSettings {
    /// The largest sample (bytes) a service of this tool may carry, given its size at batch 1.
    pub fn sample_limit(&self, batch1_bytes: usize) -> usize {
        match self.max_sample_mib {
            Some(mib) => (mib * (1u64 << 20) as f64) as usize,
            None => batch1_bytes.saturating_mul(SAMPLE_GROWTH),
        }
    }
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
            max_sample_mib: None,
            remote: None,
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
            if let Some(m) = t.worker.max_sample_mib
                && !(m.is_finite() && m > 0.0 && m <= 1048576.0)
            {
                cx.error(
                    format!("tools[{i}].worker.max_sample_mib"),
                    format!("max_sample_mib must be a number in (0, 1048576], got {m}"),
                );
            }
            if let Some(r) = &t.worker.remote {
                let field = |f: &str| format!("tools[{i}].worker.remote.{f}");
                if let Err(why) = r.tcp_host_port() {
                    cx.error(field("endpoint"), why);
                }
                let most = 3 * t.worker.heartbeat_ms.max(1);
                if r.timeout_ms == 0 || r.timeout_ms > most {
                    cx.error(
                        field("timeout_ms"),
                        format!(
                            "timeout_ms must be in 1..={most} (3 heartbeats of {} ms: a bridge waiting longer counts as hung), got {}",
                            t.worker.heartbeat_ms, r.timeout_ms
                        ),
                    );
                }
                if r.lease_ms < 100 {
                    cx.error(field("lease_ms"), format!("lease_ms must be ≥ 100, got {}", r.lease_ms));
                }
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
