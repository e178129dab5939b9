//! The scheduler's errors: one enum per thing that can fail, each variant a situation the
//! caller can act on (the iceoryx2 style). The kernel's typed [`CallError`] crosses into the
//! scheduler unflattened, so the scheduler can tell a timeout from a dead worker from a
//! rejected shape ([`ExecError::cause`]).

use drivingagent_runtime::ipc::TransportError;
use drivingagent_runtime::{CallError, OrtError};
use drivingagent_schemas::wire::WireError;

/// The stack does not make a graph the scheduler can run.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GraphError {
    #[error("stream field `{0}` has no cache field")]
    StreamFieldWithoutCacheField(String),
    #[error("tool `{0}` names no model")]
    NoModel(String),
    #[error("field `{field}` is written by both `{first}` and `{second}`")]
    WrittenTwice { field: String, first: String, second: String },
    #[error("latency table `{device}` has no entry for `{tool}`")]
    NoLatency { device: String, tool: String },
    #[error("input `{input}` of tool `{tool}` has no producer in the stack and is not a stream field")]
    NoProducer { input: String, tool: String },
    #[error("the tools {0:?} depend on each other in a cycle")]
    Cycle(Vec<String>),
    #[error(
        "stack `{0}` names no scheduler.control_outputs: the scheduler needs the field(s) that carry the control output"
    )]
    NoControlOutputs(String),
    #[error("control output `{0}` is produced by no tool")]
    ControlWithoutProducer(String),
    #[error("no worker for `{0}`")]
    NoWorker(String),
    #[error("tool `{tool}` has {count} {side}s; a call carries at most {max}")]
    TooManyTensors { tool: String, side: &'static str, count: usize, max: usize },
}

/// Why the scheduler could not be set up or could not go on.
#[derive(Debug, Clone, thiserror::Error)]
pub enum SchedError {
    #[error("stack: {0}")]
    Graph(#[from] GraphError),
    #[error("tool `{tool}`: {source}")]
    Model {
        tool: String,
        #[source]
        source: OrtError,
    },
    #[error("connecting to the stack's workers: {0}")]
    Connect(#[source] CallError),
    #[error("transport: {0}")]
    Transport(#[from] TransportError),
}

/// Why one call of a tool produced no outputs.
#[derive(Debug, Clone, thiserror::Error)]
pub enum ExecError {
    /// Through the workers: the kernel's own cause.
    #[error(transparent)]
    Call(#[from] CallError),
    /// In-process: ONNX Runtime failed.
    #[error("tool `{tool}`: {source}")]
    Model {
        tool: String,
        #[source]
        source: OrtError,
    },
    #[error("tool `{tool}`: its reply's sample {sequence} is no longer held")]
    ReplyNotHeld { tool: String, sequence: u64 },
    #[error("tool `{tool}`: output `{field}`: {source}")]
    BadOutput {
        tool: String,
        field: String,
        #[source]
        source: WireError,
    },
    #[error("tool `{tool}`: output `{field}` has {found} values, {expected} expected")]
    OutputSize { tool: String, field: String, found: usize, expected: usize },
}

/// What the scheduler does about a failed call.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FailureCause {
    /// No reply within the deadline: this frame degrades; the tool is offered again once its
    /// late reply came (or its process was replaced).
    Timeout,
    /// The worker process ended: the tool is not offered until the supervisor reports a new
    /// one ready.
    WorkerGone,
    /// The tool refused what the stack sends it, or answered what the stack does not expect
    /// (shapes, dtypes, a bad command): a stack or plan error, not retried.
    Rejected,
    /// A sample found no shared memory (a service at its growth limit, `/dev/shm` full, on
    /// the scheduler's side or the worker's): this frame degrades; counted per tool.
    Exhausted,
    /// Anything else (a model error, transport): this frame degrades.
    Other,
}

impl ExecError {
    pub fn cause(&self) -> FailureCause {
        match self {
            ExecError::Call(CallError::Timeout { .. }) => FailureCause::Timeout,
            ExecError::Call(CallError::WorkerGone { .. } | CallError::NotReady { .. }) => FailureCause::WorkerGone,
            ExecError::Call(CallError::ShapeRejected { .. } | CallError::BadCommand { .. })
            | ExecError::BadOutput { .. }
            | ExecError::OutputSize { .. } => FailureCause::Rejected,
            ExecError::Call(
                CallError::OutputExhausted { .. }
                | CallError::Transport(TransportError::Exhausted { .. } | TransportError::TooLarge { .. }),
            ) => FailureCause::Exhausted,
            _ => FailureCause::Other,
        }
    }
}

/// Whether a tool can be called now.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Availability {
    Ready,
    /// Its worker is not ready (starting, restarting, gone).
    NotReady,
    /// A call of it timed out and is still unanswered: a new one would wait out its deadline.
    Overdue,
}

/// Why a tool did not do what the plan asked this frame (the action degraded to Reuse or
/// Skip). Written into `frames.csv` by [`Degradation::as_str`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Degradation {
    RequiredInputMissing,
    RefreshInFlight,
    BackgroundBudget,
    WorkerUnavailable,
    /// A call of it timed out earlier and is still unanswered.
    Overdue,
    /// Disabled: it rejected what the stack sends it (see the run's log).
    Rejected,
    CallFailed,
    /// A call found no shared memory for a sample.
    MemoryExhausted,
    TimedOut,
    WorkerGone,
    CacheInvalid,
    DispatchFailed,
}

impl Degradation {
    pub fn as_str(self) -> &'static str {
        match self {
            Degradation::RequiredInputMissing => "required input missing",
            Degradation::RefreshInFlight => "refresh in flight",
            Degradation::BackgroundBudget => "background budget",
            Degradation::WorkerUnavailable => "worker unavailable",
            Degradation::Overdue => "timed-out call unanswered",
            Degradation::Rejected => "disabled: inputs rejected",
            Degradation::CallFailed => "call failed",
            Degradation::MemoryExhausted => "shared memory exhausted",
            Degradation::TimedOut => "timed out",
            Degradation::WorkerGone => "worker gone",
            Degradation::CacheInvalid => "cache invalid",
            Degradation::DispatchFailed => "dispatch failed",
        }
    }

    /// The degradation a failed call causes.
    pub fn of_failure(cause: FailureCause) -> Degradation {
        match cause {
            FailureCause::Timeout => Degradation::TimedOut,
            FailureCause::WorkerGone => Degradation::WorkerGone,
            FailureCause::Rejected => Degradation::Rejected,
            FailureCause::Exhausted => Degradation::MemoryExhausted,
            FailureCause::Other => Degradation::CallFailed,
        }
    }
}

impl std::fmt::Display for Degradation {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// One reason a plan is invalid for this stack.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlanProblem {
    /// The plan's own schema check (its message names the field).
    #[error("{0}")]
    Schema(String),
    #[error("unknown tool `{tool}` (the stack has: {known})")]
    UnknownTool { tool: String, known: String },
    #[error("tool `{tool}` is not skipped but its required input `{input}` comes from skipped tool `{producer}`")]
    SkippedRequiredInput { tool: String, input: String, producer: String },
    #[error("the plan skips a tool every control output needs ({fields}): no frame would get a control output")]
    NoControlOutput { fields: String },
    /// The policy could not give a plan (its own words: an LLM's invalid answer, a timeout).
    #[error("{0}")]
    Policy(String),
}

/// A plan the scheduler refused, with every reason (the last valid plan stays).
#[derive(Debug, Clone, PartialEq)]
pub struct PlanError(pub Vec<PlanProblem>);

impl std::fmt::Display for PlanError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        for (i, p) in self.0.iter().enumerate() {
            if i > 0 {
                f.write_str("; ")?;
            }
            write!(f, "{p}")?;
        }
        Ok(())
    }
}

impl std::error::Error for PlanError {}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bank::ToolRecord;

    #[test]
    fn shared_memory_exhaustion_degrades_the_frame_and_is_counted_not_disabling() {
        let too_large = ExecError::Call(CallError::Transport(TransportError::TooLarge {
            name: "da/s/t/in".into(),
            bytes: 1 << 20,
            limit: 1 << 16,
        }));
        let exhausted = ExecError::Call(CallError::OutputExhausted { tool: "t".into(), message: "full".into() });
        let full = ExecError::Call(CallError::Transport(TransportError::Exhausted {
            name: "da/s/t/in".into(),
            bytes: 4096,
            message: "/dev/shm has 0 KiB free".into(),
        }));
        let mut r = ToolRecord::default();
        for e in [&too_large, &exhausted, &full] {
            assert_eq!(e.cause(), FailureCause::Exhausted, "{e}");
            assert_eq!(Degradation::of_failure(r.record_failure("t", e)), Degradation::MemoryExhausted);
        }
        assert_eq!((r.exhausted, r.failures, r.timeouts, r.worker_losses), (3, 3, 0, 0));
        assert!(r.disabled.is_none(), "an exhausted call does not disable the tool");
        assert_eq!(Degradation::MemoryExhausted.as_str(), "shared memory exhausted");
    }
}
