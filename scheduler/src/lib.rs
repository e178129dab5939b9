//! The concurrent scheduling agent (paper §3.2.1): an event-time scheduler over agent-tool
//! profiles, with a timescale memory bank, schedule plans resolved per frame, an FPS
//! calculator and pluggable plan policies.
//!
//! - [`graph`]: the stack as the scheduler sees it (fields, tools, dependency order).
//! - [`bank`]: the memory bank (long-term and short-term).
//! - [`plan`]: plans checked against the stack.
//! - [`fps`]: the FPS calculator (prediction, achieved rate, cost ratio, the window).
//! - [`sched`]: the per-frame loop.
//! - [`exec`]: in-process theoretical execution, or the microkernel's workers.
//! - [`error`]: one error enum per thing that can fail; what a failed call's cause means.
//! - [`policy`], [`llm`], [`oracle`]: plan policies.
//! - [`log`]: the per-frame log and the summary.
//! - [`io`]: frames in and control outputs out over iceoryx2 (external simulators).
//! - [`trace`]: each frame's phases and tool calls on the machine's one monotonic clock.

pub mod bank;
pub mod error;
pub mod exec;
pub mod fps;
pub mod graph;
pub mod io;
pub mod learned;
pub mod llm;
pub mod log;
pub mod oracle;
pub mod plan;
pub mod policy;
pub mod sched;
pub mod trace;

pub use error::{Availability, Degradation, ExecError, FailureCause, GraphError, PlanError, PlanProblem, SchedError};
pub use exec::{ExecMode, Executor, InProcess, Kernel};
pub use fps::predicted_fps;
pub use graph::Graph;
pub use plan::ResolvedPlan;
pub use policy::{PlanPolicy, PolicyContext, Reply};
pub use sched::{FieldValues, FrameRecord, Outcome, PolicyCharge, Scheduler, Settings, State, StreamFrame};
