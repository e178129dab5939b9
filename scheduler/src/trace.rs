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
    /// The plan-policy decisions asked during the frame (start, end): the first frame's
    /// initial plan in `activate_plan`, a stale plan's renewal in `renew_plan_if_stale`. Their
    /// time is the policy's, left out of the scheduler overhead as the tool calls are.
    pub policy_calls: Vec<(u64, u64)>,
}

impl FrameTrace {
    pub fn with_tools(tools: usize) -> FrameTrace {
        // Each tool at most once inline or dispatched, and once landed, per frame.
        FrameTrace {
            phases: Default::default(),
            calls: Vec::with_capacity(2 * tools + 2),
            policy_calls: Vec::with_capacity(2),
        }
    }

    pub fn start_ns(&self) -> u64 {
        self.phases[0].0
    }

    pub fn end_ns(&self) -> u64 {
        self.phases[PHASES.len() - 1].1
    }

    /// The frame's scheduler overhead by phase: each of [`PHASES`]' span minus the inline and
    /// dispatch calls and the policy decision inside it (what [`crate::Scheduler::step`] leaves
    /// out of `overhead_ns`); the last entry is what `overhead_ns` holds beyond the phases (the
    /// clock reads around them, the plan's code).
    pub fn phase_overhead_ns(&self, overhead_ns: u64) -> PhaseSplit {
        let mut out = [0u64; PHASES.len() + 1];
        let excluded = self
            .calls
            .iter()
            .filter(|c| matches!(c.kind, SpanKind::Inline | SpanKind::Dispatch))
            .map(|c| (c.start_ns, c.end_ns))
            .chain(self.policy_calls.iter().copied());
        for (i, &(a, b)) in self.phases.iter().enumerate() {
            let inside: u64 = excluded.clone().map(|(s, e)| e.min(b).saturating_sub(s.max(a))).sum();
            out[i] = b.saturating_sub(a).saturating_sub(inside);
        }
        let phases: u64 = out[..PHASES.len()].iter().sum();
        out[PHASES.len()] = overhead_ns.saturating_sub(phases);
        out
    }
}

/// One frame's overhead per phase ([`FrameTrace::phase_overhead_ns`]): one entry per
/// [`PHASES`], then the rest of the frame outside them.
pub type PhaseSplit = [u64; PHASES.len() + 1];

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

#[cfg(test)]
mod tests {
    use super::*;

    fn span(kind: SpanKind, start_ns: u64, end_ns: u64) -> ToolSpan {
        ToolSpan { tool: 0, kind, for_frame: 0, start_ns, end_ns, worker: None }
    }

    /// Each phase is its span less the inline calls, dispatches and decisions inside it (a
    /// landed refresh ran on its worker, earlier: not subtracted); the last entry is the rest
    /// of the overhead.
    #[test]
    fn a_phase_is_its_span_less_the_calls_and_decisions_in_it() {
        let mut t = FrameTrace::with_tools(2);
        // Phases of 100 ns each from 1000 on.
        for (i, p) in t.phases.iter_mut().enumerate() {
            *p = (1000 + 100 * i as u64, 1100 + 100 * i as u64);
        }
        t.calls.push(span(SpanKind::Landed, 0, 1_000_000)); // not the scheduler's time
        t.calls.push(span(SpanKind::Inline, 1310, 1370)); // route_tools: 60 of its 100
        t.calls.push(span(SpanKind::Dispatch, 1590, 1620)); // straddles dispatch_refreshes' end
        t.policy_calls.push((1200, 1290)); // activate_plan: the initial plan
        t.policy_calls.push((1750, 1800)); // renew_plan_if_stale: to its end
        let overhead = 800 - 60 - 30 - 90 - 50 + 7;
        let split = t.phase_overhead_ns(overhead);
        assert_eq!(split, [100, 100, 10, 40, 100, 90, 80, 50, 7]);
        assert_eq!(split.iter().sum::<u64>(), overhead);
        // Never below zero: a clock that stepped back leaves 0, not a wrapped count.
        assert_eq!(t.phase_overhead_ns(0)[PHASES.len()], 0);
    }
}
