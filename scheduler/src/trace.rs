//! Where a frame's time went: the scheduler's phases and every tool call, on `CLOCK_MONOTONIC`
//! (`drivingagent_runtime::protocol::monotonic_ns`), the clock the workers stamp their replies with. Recorded
//! into each [`crate::FrameRecord`] on every frame (a few clock reads, no allocation after the
//! first frames); `drivingagent run --trace FILE` writes it as a Chrome trace-event file.

/// The phases of [`crate::Scheduler::step`], in order, as the paper names them.
pub const PHASES: [&str; 8] = [
    "land_refreshes",
    "store_stream_fields",
    "activate_plan",
    "route_tools",
    "publish_control",
    "dispatch_refreshes",
    "fps_feedback",
    "renew_plan_if_stale",
];

/// What a tool span is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SpanKind {
    /// An inline call for this frame, on the control path (the scheduler waits for it).
    Inline,
    /// A background refresh handed to its worker after the control output (theoretical mode:
    /// computed in-process here).
    Dispatch,
    /// A background refresh's service on its worker, reported when it landed this frame; it
    /// ran during earlier frames.
    Landed,
}

/// The worker's own view of a call: its process, and when (`CLOCK_MONOTONIC`) and how long it
/// served the command and ran the model.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct WorkerSpan {
    pub pid: u32,
    pub started_ns: u64,
    pub service_ns: u64,
    pub compute_ns: u64,
}

/// One tool span. `start_ns`/`end_ns` are the scheduler thread's (for `Landed`: the worker's).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ToolSpan {
    pub tool: usize,
    pub kind: SpanKind,
    /// The frame the call computes for (a landed refresh: the frame it was dispatched at).
    pub for_frame: u64,
    pub start_ns: u64,
    pub end_ns: u64,
    pub worker: Option<WorkerSpan>,
}

/// One frame's trace.
#[derive(Clone, Debug, Default)]
pub struct FrameTrace {
    /// Start and end (ns, `CLOCK_MONOTONIC`) of each of [`PHASES`].
    pub phases: [(u64, u64); PHASES.len()],
    pub calls: Vec<ToolSpan>,
}

impl FrameTrace {
    pub fn with_tools(tools: usize) -> FrameTrace {
        // Each tool at most once inline or dispatched, and once landed, per frame.
        FrameTrace { phases: Default::default(), calls: Vec::with_capacity(2 * tools + 2) }
    }

    pub fn start_ns(&self) -> u64 {
        self.phases[0].0
    }

    pub fn end_ns(&self) -> u64 {
        self.phases[PHASES.len() - 1].1
    }
}

/// Marks phase boundaries: `next(i)` closes phase `i` at now and opens the next one there.
pub(crate) struct PhaseClock {
    at: u64,
}

impl PhaseClock {
    pub(crate) fn start() -> PhaseClock {
        PhaseClock { at: drivingagent_runtime::protocol::monotonic_ns() }
    }

    pub(crate) fn close(&mut self, trace: &mut FrameTrace, phase: usize) {
        let now = drivingagent_runtime::protocol::monotonic_ns();
        trace.phases[phase] = (self.at, now);
        self.at = now;
    }
}
