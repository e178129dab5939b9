//! The event-time scheduler: one call of [`Scheduler::step`] per stream frame.
//!
//! Per frame (paper §3.2.1), one method per phase:
//! 1. [`land_refreshes`](Scheduler::land_refreshes): finished background refreshes land in
//!    the memory bank;
//! 2. [`store_stream_fields`](Scheduler::store_stream_fields): the frame's stream fields, and
//!    short-term memory's ego motion and scene change;
//! 3. [`activate_plan`](Scheduler::activate_plan): the initial plan, a late answer, a pending
//!    plan whose time has come;
//! 4. [`route_tools`](Scheduler::route_tools): per-frame execution — Refresh runs an inline
//!    tool now or queues an async one, Reuse reads a cached output while it is valid, Skip
//!    leaves it out; a violated rule degrades the action to Reuse, then Skip;
//! 5. [`publish_control`](Scheduler::publish_control): the first control field this frame has,
//!    else the last one, flagged as a fallback;
//! 6. [`dispatch_refreshes`](Scheduler::dispatch_refreshes): the queued refreshes, after the
//!    control output;
//! 7. [`fps_feedback`](Scheduler::fps_feedback): the FPS calculator's prediction and the
//!    achieved rate into short-term memory;
//! 8. [`renew_plan_if_stale`](Scheduler::renew_plan_if_stale): the plan policy is asked only
//!    when the plan is stale and the call budget allows.
//!
//! Nothing here allocates per frame after warm-up: every buffer is sized from the stack.

use crate::trace::{SpanKind, ToolSpan};
use drivingagent_runtime::protocol::monotonic_ns as mono_ns;
use std::sync::Arc;
use std::time::Instant;

use drivingagent_schemas::Action;
use drivingagent_schemas::profile::ExecutionClass;

use crate::bank::MemoryBank;
use crate::error::{Availability, Degradation, PlanError, PlanProblem};
use crate::exec::{ExecMode, Executor, Landed, Now};
use crate::fps::{self, FpsWindows};
use crate::graph::Graph;
use crate::plan::ResolvedPlan;
use crate::policy::{PlanPolicy, PolicyContext, Reply};

/// One field's values for one frame, shared by reference between the source that filled it
/// and the memory bank that keeps it (for reuse, the gates, the scene-change signal): a frame
/// is never copied into the bank.
pub type FieldValues = Arc<Vec<f32>>;

/// One frame of the stream, its fields in the graph's stream order.
///
/// The bank holds the last frame's buffers after [`Scheduler::step`]; a source that fills one
/// `StreamFrame` frame after frame through [`StreamFrame::field_mut`] gets the buffers the bank
/// has let go of back to refill, so a stream allocates nothing per frame either.
#[derive(Clone, Debug, Default)]
pub struct StreamFrame {
    pub frame_id: u64,
    pub event_time_ns: u64,
    /// The first frame of a scene (a new stream): cached outputs are forgotten.
    pub first_of_scene: bool,
    pub fields: Vec<FieldValues>,
    /// The buffers of the frame before, per field (the bank lets go of them when the next
    /// frame arrives): [`StreamFrame::field_mut`] refills them.
    spare: Vec<FieldValues>,
}

impl PartialEq for StreamFrame {
    /// Same frame, same values (where the buffers live does not matter).
    fn eq(&self, o: &StreamFrame) -> bool {
        self.frame_id == o.frame_id
            && self.event_time_ns == o.event_time_ns
            && self.first_of_scene == o.first_of_scene
            && self.fields.len() == o.fields.len()
            && self.fields.iter().zip(&o.fields).all(|(a, b)| a[..] == b[..])
    }
}

impl StreamFrame {
    pub fn new(frame_id: u64, event_time_ns: u64, first_of_scene: bool, fields: Vec<Vec<f32>>) -> StreamFrame {
        let spare = fields.iter().map(|_| FieldValues::default()).collect();
        StreamFrame {
            frame_id,
            event_time_ns,
            first_of_scene,
            fields: fields.into_iter().map(Arc::new).collect(),
            spare,
        }
    }

    /// Make room for `n` fields (in the graph's stream order).
    pub fn set_field_count(&mut self, n: usize) {
        self.fields.resize_with(n, FieldValues::default);
        self.spare.resize_with(n, FieldValues::default);
    }

    /// Field `k`'s buffer, emptied, to fill with the next frame's values: this frame's buffer
    /// when nothing else holds it, else the frame before's (which the bank let go of), else a
    /// new one (a fork or a caller still holds both).
    pub fn field_mut(&mut self, k: usize) -> &mut Vec<f32> {
        if Arc::get_mut(&mut self.fields[k]).is_none() {
            if k < self.spare.len() {
                std::mem::swap(&mut self.fields[k], &mut self.spare[k]);
            }
            if Arc::get_mut(&mut self.fields[k]).is_none() {
                self.fields[k] = Arc::new(Vec::with_capacity(self.fields[k].len()));
            }
        }
        let v = Arc::get_mut(&mut self.fields[k]).expect("unique: made so above");
        v.clear();
        v
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Outcome {
    /// Ran inline for this frame.
    Ran,
    /// Refresh dispatched to the background after the control output.
    Dispatched,
    /// The cached output was used.
    Reused,
    /// Not run, output not used.
    Skipped,
}

impl Outcome {
    pub fn code(self) -> char {
        match self {
            Outcome::Ran => 'R',
            Outcome::Dispatched => 'D',
            Outcome::Reused => 'U',
            Outcome::Skipped => 'S',
        }
    }
}

/// What happened to one frame. Reused across frames (no allocation per frame).
#[derive(Clone, Debug, Default)]
pub struct FrameRecord {
    pub frame_id: u64,
    pub event_time_ns: u64,
    /// The frame starts a scene (the bank forgot every cached output for it).
    pub first_of_scene: bool,
    /// Per tool: what it did, and why it degraded from what the plan asked, if it did.
    pub outcome: Vec<(Option<Outcome>, Option<Degradation>)>,
    pub control: Vec<f32>,
    /// The field the control output came from (None: fallback to the last output).
    pub control_field: Option<usize>,
    /// A control field had a non-finite value this frame and was not published.
    pub nonfinite_control: bool,
    /// Theoretical compute latency of the frame (ms): the latency-table values of every tool
    /// invoked for it, inline and background.
    pub theoretical_ms: f64,
    /// Measured compute of the calls finished during this frame (ms).
    pub measured_ms: f64,
    /// Wall time from the frame's arrival to its control output (ns).
    pub control_path_ns: u64,
    /// Scheduler time of the frame excluding tool calls and the plan policy's decisions (the
    /// first frame's initial plan, a renewal after the control output): routing, memory bank,
    /// FPS calculator, ns. By phase: `trace.phase_overhead_ns(overhead_ns)`.
    pub overhead_ns: u64,
    /// The FPS calculator's prediction for the active plan.
    pub predicted_fps: f64,
    /// Windowed FPS over the last frames: theoretical and measured.
    pub window_fps: f64,
    pub measured_window_fps: f64,
    /// Plan-policy calls made this frame (the first frame can have two: the initial plan and a
    /// renewal).
    pub policy_calls: u32,
    /// What plan-policy decisions were charged this frame (ms; included in `theoretical_ms`),
    /// and their measured wall time (µs; included in `measured_ms`).
    pub policy_ms: f64,
    pub policy_wall_us: f64,
    pub plan_activated: bool,
    pub plan_rejected: Option<PlanError>,
    pub landed: u32,
    pub failures: u32,
    /// Short-term signals the policy saw: ego speed (m/s) and scene change.
    pub ego_speed: f32,
    pub scene_change: f32,
    /// The active plan, e.g. `R1 R2 U S` (tool order of the stack).
    pub plan_code: String,
    /// The frame's phases and tool calls on the machine's monotonic clock.
    pub trace: crate::trace::FrameTrace,
}

/// Scheduler settings (from the stack file's `scheduler` section, overridable). Every threshold
/// the scheduler acts on is here, named, with the default it has from [`Settings::from_stack`].
#[derive(Clone, Debug, PartialEq)]
pub struct Settings {
    /// The FPS instruction ("require N FPS"): the theoretical compute FPS policies aim for.
    pub fps_requirement: f64,
    /// Call budget: the least event time between two plan-policy calls.
    pub min_plan_interval_ns: u64,
    /// Most background refreshes in flight: a due async refresh beyond it degrades, and no new
    /// plan is asked for while more than this many are in flight.
    pub max_background: u32,
    /// Event time between two source frames (1 / the stream's input rate).
    pub frame_interval_ns: u64,
    /// Staleness: the plan is stale when, after it filled an FPS window, the measured rate
    /// differs from its prediction by more than this fraction, or when the cost ratio moved by
    /// more than this fraction since the plan was made. Default 0.15.
    pub fps_tolerance: f64,
    /// Staleness: ego speed changed by more than this (m/s) since the plan was made. Default 3.
    pub speed_change_mps: f32,
    /// Staleness: the scene changes this much faster than its running baseline (novelty, see
    /// [`crate::bank::ShortTerm::scene_novelty`]). Default 0.2.
    pub scene_novelty: f32,
    /// Staleness: a plan older than this many `min_plan_interval_ns` is renewed. Default 8.
    pub max_plan_age_intervals: u64,
    /// Weight of a new measurement in a tool's observed compute time (exponential average).
    /// Default 0.2.
    pub observed_latency_gain: f64,
    /// Weight of a new frame in the cost ratio (measured over charged compute, kernel mode).
    /// Default 0.1.
    pub cost_ratio_gain: f64,
    /// The short-term counts of recent degradations and fallbacks decay as a window of this
    /// many frames (`count × (w − 1) / w + this frame's`). Default 8.
    pub recent_window_frames: u32,
    /// What a plan-policy decision costs in theoretical compute latency (the paper's latency
    /// table has a row for its scheduler LLM). Default [`PolicyCharge::Measured`].
    pub policy_charge: PolicyCharge,
    /// Give each periodic refresh a plan leaves without a phase one ([`crate::fps::stagger`]),
    /// chosen to make theoretical FPS per frame most even. Default false: such refreshes are
    /// due `period_frames` after their last run (a plan's periodic tools refresh on frames set
    /// by when each last ran).
    pub stagger_phases: bool,
}

/// What each plan-policy decision is charged in a frame's theoretical compute latency (and so
/// in theoretical FPS and the FPS calculator's achieved rate), like a tool's latency-table row.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum PolicyCharge {
    /// Its measured wall time on this machine: a synchronous policy's `request`, an
    /// asynchronous one's round trip from the request to its answer. Theoretical-mode logs
    /// are then not byte-identical between runs (the decisions' wall times differ).
    Measured,
    /// A fixed cost per decision (ms), e.g. the paper's scheduler LLM at 651.45 ms. With it,
    /// theoretical mode is deterministic.
    Fixed(f64),
}

impl PolicyCharge {
    /// The charge (ms) of a decision that took `measured` of wall time.
    pub fn ms(self, measured: std::time::Duration) -> f64 {
        match self {
            PolicyCharge::Measured => measured.as_secs_f64() * 1e3,
            PolicyCharge::Fixed(ms) => ms,
        }
    }
}

impl Settings {
    pub fn from_stack(s: &drivingagent_schemas::SchedulerSettings) -> Settings {
        Settings {
            fps_requirement: s.fps_requirement,
            min_plan_interval_ns: (s.min_plan_interval_ms * 1e6) as u64,
            max_background: s.max_background,
            frame_interval_ns: (1e9 / s.input_hz) as u64,
            fps_tolerance: 0.15,
            speed_change_mps: 3.0,
            scene_novelty: 0.2,
            max_plan_age_intervals: 8,
            observed_latency_gain: 0.2,
            cost_ratio_gain: 0.1,
            recent_window_frames: 8,
            policy_charge: PolicyCharge::Measured,
            stagger_phases: false,
        }
    }
}

/// Everything that evolves frame by frame: clone it to snapshot, clone it again to fork.
#[derive(Clone, Debug)]
pub struct State {
    pub bank: MemoryBank,
    /// Frames consumed (the stream position).
    pub frames: u64,
    /// The FPS calculator's windows of achieved rate.
    pub fps: FpsWindows,
    /// The last control output published from a fresh or valid field (the held fallback).
    last_control: Vec<f32>,
    /// A plan-policy call is waiting for its answer.
    policy_pending: bool,
    /// When the pending call was made (its round trip is charged when the answer comes).
    policy_asked_at: Option<Instant>,
    last_policy_ns: Option<u64>,
    /// Ego speed and cost ratio when the pending or active plan was made (staleness triggers).
    plan_speed: f32,
    plan_cost_ratio: f64,
    /// Per field: whether it has a usable value for this frame (scratch of the routing phase).
    avail: Vec<bool>,
    /// Async refreshes to dispatch after the control output (scratch).
    dispatch: Vec<usize>,
    /// Refreshes landed this frame (scratch).
    landed: Vec<Landed>,
    /// This frame is in the FPS calculator's window already (scratch).
    fps_pushed: bool,
    /// What the plan policy's decisions were charged so far (ms).
    policy_ms_total: f64,
    pub policy_calls: u64,
}

pub struct Scheduler {
    pub g: Arc<Graph>,
    pub settings: Settings,
    pub state: State,
    pub policy: Box<dyn PlanPolicy>,
}

impl FrameRecord {
    /// Whether the plan policy was asked this frame.
    pub fn policy_called(&self) -> bool {
        self.policy_calls > 0
    }
}

impl Scheduler {
    pub fn new(g: Arc<Graph>, settings: Settings, policy: Box<dyn PlanPolicy>) -> Scheduler {
        let mut bank = MemoryBank::new(&g, ResolvedPlan::defaults(&g));
        bank.short.cost_ratio = 1.0;
        let control_len = g.control.iter().map(|&c| g.fields[c].elements).max().unwrap_or(0);
        let state = State {
            bank,
            frames: 0,
            fps: FpsWindows::default(),
            last_control: vec![0.0; control_len],
            policy_pending: false,
            policy_asked_at: None,
            last_policy_ns: None,
            plan_speed: 0.0,
            plan_cost_ratio: 1.0,
            avail: vec![false; g.fields.len()],
            dispatch: Vec::with_capacity(g.tools.len()),
            landed: Vec::with_capacity(g.tools.len()),
            fps_pushed: false,
            policy_ms_total: 0.0,
            policy_calls: 0,
        };
        Scheduler { g, settings, state, policy }
    }

    /// A record sized for this stack.
    pub fn record(&self) -> FrameRecord {
        let n = self.g.control.iter().map(|&c| self.g.fields[c].elements).max().unwrap_or(0);
        FrameRecord {
            outcome: vec![(None, None); self.g.tools.len()],
            control: vec![0.0; n],
            plan_code: String::with_capacity(self.g.tools.len() * 4),
            trace: crate::trace::FrameTrace::with_tools(self.g.tools.len()),
            ..Default::default()
        }
    }

    /// A copy that continues from the same state with its own policy (None: the policy cannot
    /// be forked, e.g. a remote LLM).
    pub fn fork(&self) -> Option<Scheduler> {
        Some(Scheduler {
            g: self.g.clone(),
            settings: self.settings.clone(),
            state: self.state.clone(),
            policy: self.policy.fork()?,
        })
    }

    /// The context a plan policy would get now (the learned policy's trainer reads it at the
    /// points it branches from).
    pub fn policy_context(&self) -> PolicyContext<'_> {
        PolicyContext {
            g: &self.g,
            now_ns: self.state.bank.short.event_time_ns,
            frame: self.state.frames,
            fps_requirement: self.settings.fps_requirement,
            frame_interval_ns: self.settings.frame_interval_ns,
            short: &self.state.bank.short,
            long: &self.state.bank.long,
        }
    }

    /// Replace the policy (e.g. an oracle trying candidate plans from a fork).
    pub fn set_policy(&mut self, policy: Box<dyn PlanPolicy>) {
        self.policy = policy;
        self.state.policy_pending = false;
        self.state.policy_asked_at = None;
        self.state.last_policy_ns = None;
    }

    /// Count a plan installed from outside the policy (the oracle's, a GRPO rollout's) as a
    /// decision made at `now_ns`: the call budget and the staleness rules run from it, as they
    /// do after a policy's answer (else the policy would be asked again at once, and a rollout
    /// charged a second decision on its first frame).
    pub fn decided_at(&mut self, now_ns: u64) {
        self.state.last_policy_ns = Some(now_ns);
        self.state.plan_speed = self.state.bank.short.ego_speed;
        self.state.plan_cost_ratio = self.state.bank.short.cost_ratio;
        self.state.bank.short.plan_age_frames = 0;
    }

    /// Run one frame; fills `rec` (made by [`Scheduler::record`]). The phases, in the paper's
    /// words (§3.2.1), each its own method below.
    pub fn step(&mut self, exec: &mut dyn Executor, frame: &StreamFrame, rec: &mut FrameRecord) {
        let t0 = Instant::now();
        let now = Now { frame: frame.frame_id, event_time_ns: frame.event_time_ns, step: self.state.frames };
        let mut phase = crate::trace::PhaseClock::start();
        self.begin_frame(frame, rec);
        self.land_refreshes(exec, now, rec);
        phase.close(&mut rec.trace, 0);
        self.store_stream_fields(exec, frame, now);
        phase.close(&mut rec.trace, 1);
        let mut call_ns = self.activate_plan(now, rec);
        phase.close(&mut rec.trace, 2);
        call_ns += self.route_tools(exec, now, rec);
        phase.close(&mut rec.trace, 3);
        self.publish_control(rec);
        rec.control_path_ns = t0.elapsed().as_nanos() as u64;
        phase.close(&mut rec.trace, 4);
        call_ns += self.dispatch_refreshes(exec, now, rec);
        phase.close(&mut rec.trace, 5);
        self.fps_feedback(exec.mode(), rec);
        phase.close(&mut rec.trace, 6);
        call_ns += self.renew_plan_if_stale(now, rec);
        phase.close(&mut rec.trace, 7);
        rec.plan_code.clear();
        self.state.bank.long.active.code(&mut rec.plan_code);
        self.state.frames += 1;
        rec.overhead_ns = (t0.elapsed().as_nanos() as u64).saturating_sub(call_ns);
    }

    /// Reset the record; a new scene forgets every cached output.
    fn begin_frame(&mut self, frame: &StreamFrame, rec: &mut FrameRecord) {
        rec.frame_id = frame.frame_id;
        rec.event_time_ns = frame.event_time_ns;
        rec.first_of_scene = frame.first_of_scene;
        rec.theoretical_ms = 0.0;
        rec.measured_ms = 0.0;
        rec.policy_calls = 0;
        rec.policy_ms = 0.0;
        rec.policy_wall_us = 0.0;
        rec.plan_activated = false;
        rec.plan_rejected = None;
        rec.failures = 0;
        rec.outcome.iter_mut().for_each(|o| *o = (None, None));
        rec.trace.calls.clear();
        rec.trace.policy_calls.clear();
        self.state.fps_pushed = false;
        if frame.first_of_scene {
            self.state.bank.clear_cache(&self.g.external);
        }
    }

    /// Asynchronous refresh: background refreshes that finished land in the memory bank
    /// (long-term: completion records, observed latency). Collecting them is scheduler
    /// overhead, not tool compute.
    fn land_refreshes(&mut self, exec: &mut dyn Executor, now: Now, rec: &mut FrameRecord) {
        let mut landed = std::mem::take(&mut self.state.landed);
        landed.clear();
        exec.land(&self.g, now.event_time_ns, &mut self.state.bank.long, &mut landed);
        rec.landed = landed.len() as u32;
        let gain = self.settings.observed_latency_gain;
        for l in &landed {
            let r = &mut self.state.bank.long.tools[l.tool];
            match &l.result {
                Ok(c) => {
                    if let Some(w) = c.worker {
                        rec.trace.calls.push(ToolSpan {
                            tool: l.tool,
                            kind: SpanKind::Landed,
                            for_frame: l.frame,
                            start_ns: w.started_ns,
                            end_ns: w.started_ns + w.service_ns,
                            worker: Some(w),
                        });
                    }
                    r.completions += 1;
                    rec.measured_ms += c.measured_ms;
                    r.observe(c.measured_ms, gain);
                }
                Err(e) => {
                    rec.failures += 1;
                    r.record_failure(&self.g.tools[l.tool].name, e);
                }
            }
        }
        self.state.landed = landed;
    }

    /// The frame's stream fields into the memory bank (kernel mode: in one sample of the
    /// stack's frames service — the one the frame arrived in, or that its source published it
    /// in ([`Executor::publish_as_source`]), else published here — the bank keeping
    /// references to that sample), and short-term memory's ego motion and scene change from
    /// them.
    fn store_stream_fields(&mut self, exec: &mut dyn Executor, frame: &StreamFrame, now: Now) {
        let g = &*self.g;
        let long = &mut self.state.bank.long;
        for (k, &f) in g.stream.iter().enumerate() {
            let e = &mut long.entries[f];
            let values = &frame.fields[k];
            assert_eq!(
                values.len(),
                g.fields[f].elements,
                "stream field `{}` of frame {}: the stack declares {} values (sources check this)",
                g.fields[f].name,
                frame.frame_id,
                g.fields[f].elements
            );
            // Only the fields an `UntilInputsChange` output depends on are compared, and not
            // at all when it is the very buffer the bank already holds.
            let same_buffer = e.stream.as_ref().is_some_and(|held| Arc::ptr_eq(held, values));
            if !e.present || (g.watched[f] && !same_buffer && e.values() != values.as_slice()) {
                e.changed_ns = now.event_time_ns;
            }
            // By reference: the frame's own buffer (the previous one is let go of here).
            e.stream = Some(values.clone());
            e.present = true;
            e.shm = None;
            e.frame = now.frame;
            e.computed_for_ns = now.event_time_ns;
        }
        exec.publish_stream(g, now, long);
        self.state.bank.observe_stream(g, frame.first_of_scene);
        self.state.bank.short.event_time_ns = now.event_time_ns;
        self.state.bank.short.frame = now.frame;
    }

    /// Schedule plan initialisation (asked just before the first frame), a late policy answer
    /// arriving, and a pending plan taking effect once its time has come.
    /// Returns the time spent in the policy's initial decision (ns).
    fn activate_plan(&mut self, now: Now, rec: &mut FrameRecord) -> u64 {
        let now_ns = now.event_time_ns;
        let mut call_ns = 0;
        if self.state.frames == 0 && self.state.last_policy_ns.is_none() {
            call_ns = self.timed_policy_call(now_ns.saturating_sub(1), now.frame, rec);
            // The initial plan is made before the stream's first frame and governs it.
            if let Some(p) = &mut self.state.bank.long.pending {
                p.effective_from_ns = p.effective_from_ns.min(now_ns);
            }
        }
        if self.state.policy_pending
            && let Some(answer) = self.policy.poll()
        {
            self.state.policy_pending = false;
            // The round trip, answered or failed, is what the decision cost.
            if let Some(asked) = self.state.policy_asked_at.take() {
                self.charge_policy(asked.elapsed(), rec);
            }
            self.accept(answer, now_ns, rec);
        }
        let long = &mut self.state.bank.long;
        if long.pending.as_ref().is_some_and(|p| p.effective_from_ns <= now_ns) {
            long.active = long.pending.take().expect("checked");
            rec.plan_activated = true;
            self.state.bank.short.plan_age_frames = 0;
        }
        call_ns
    }

    /// Per-frame execution: deterministic routing of every tool by the active plan, in
    /// dependency order. Returns the time spent in inline calls (ns).
    fn route_tools(&mut self, exec: &mut dyn Executor, now: Now, rec: &mut FrameRecord) -> u64 {
        let g = self.g.clone();
        let avail = &mut self.state.avail;
        avail.iter_mut().for_each(|a| *a = false);
        for &f in &g.stream {
            avail[f] = true;
        }
        self.state.dispatch.clear();
        let mut background = self.state.bank.long.tools.iter().filter(|t| t.in_flight.is_some()).count() as u32;
        let mut call_ns = 0;
        for &t in &g.order {
            call_ns += self.route_tool(exec, &g, t, now, &mut background, rec);
        }
        call_ns
    }

    /// One tool: Skip leaves it out; a due Refresh runs an inline tool now or queues an async
    /// one; otherwise (or when a rule is violated) the action degrades to Reuse of a valid
    /// cached output, then to Skip. Returns the time spent in its inline call (ns).
    fn route_tool(
        &mut self,
        exec: &mut dyn Executor,
        g: &Graph,
        t: usize,
        now: Now,
        background: &mut u32,
        rec: &mut FrameRecord,
    ) -> u64 {
        let tool = &g.tools[t];
        let long = &mut self.state.bank.long;
        let avail = &mut self.state.avail;
        let due = match &long.active.actions[t] {
            Action::Skip => {
                rec.outcome[t] = (Some(Outcome::Skipped), None);
                return 0;
            }
            Action::Reuse => false,
            Action::Refresh { period_frames, phase_frames } => {
                crate::plan::refresh_due(*period_frames, *phase_frames, long.tools[t].last_refresh_step, now.step)
            }
        };
        // The profile's activation policy: refresh only while the signal says so.
        let gated = due
            && tool.gate.is_some_and(|(f, threshold)| {
                !(avail[f] && long.entries[f].values().first().is_some_and(|&v| v >= threshold))
            });
        if gated {
            long.tools[t].gated += 1;
        }
        let due = due && !gated;
        let mut degraded: Option<Degradation> = None;
        let mut call_ns = 0;
        if due {
            let inputs_ok = tool.inputs.iter().all(|i| i.optional || avail[i.field]);
            let busy = tool.class == ExecutionClass::Async
                && (long.tools[t].in_flight.is_some() || *background >= self.settings.max_background);
            let blocked = if long.tools[t].disabled.is_some() {
                Some(Degradation::Rejected)
            } else if !inputs_ok {
                Some(Degradation::RequiredInputMissing)
            } else if busy {
                Some(if long.tools[t].in_flight.is_some() {
                    Degradation::RefreshInFlight
                } else {
                    Degradation::BackgroundBudget
                })
            } else {
                match exec.availability(t) {
                    Availability::Ready => None,
                    Availability::NotReady => Some(Degradation::WorkerUnavailable),
                    Availability::Overdue => Some(Degradation::Overdue),
                }
            };
            match (blocked, tool.class) {
                (Some(why), _) => degraded = Some(why),
                (None, ExecutionClass::Inline) => {
                    let c0 = mono_ns();
                    let r = exec.run_inline(g, t, now, long, avail);
                    let c1 = mono_ns();
                    call_ns = c1 - c0;
                    let worker = r.as_ref().ok().and_then(|c| c.worker);
                    let span = ToolSpan {
                        tool: t,
                        kind: SpanKind::Inline,
                        for_frame: now.frame,
                        start_ns: c0,
                        end_ns: c1,
                        worker,
                    };
                    rec.trace.calls.push(span);
                    let rt = &mut long.tools[t];
                    match r {
                        Ok(c) => {
                            rt.invocations += 1;
                            rt.last_refresh_step = Some(now.step);
                            rt.observe(c.measured_ms, self.settings.observed_latency_gain);
                            rec.theoretical_ms += c.theoretical_ms;
                            rec.measured_ms += c.measured_ms;
                            for &f in &tool.outputs {
                                avail[f] = true;
                            }
                            rec.outcome[t] = (Some(Outcome::Ran), None);
                            return call_ns;
                        }
                        Err(e) => {
                            rec.failures += 1;
                            degraded = Some(Degradation::of_failure(rt.record_failure(&tool.name, &e)));
                        }
                    }
                }
                (None, ExecutionClass::Async) => {
                    self.state.dispatch.push(t);
                    *background += 1;
                }
            }
        }
        if degraded.is_some() {
            long.tools[t].degraded += 1;
        }
        // Reuse: only while every output is valid for this frame.
        let valid = long.outputs_valid(g, t, now.event_time_ns, now.frame);
        if valid {
            for &f in &tool.outputs {
                avail[f] = true;
            }
        }
        let what = if self.state.dispatch.last() == Some(&t) {
            Outcome::Dispatched
        } else if valid {
            Outcome::Reused
        } else {
            if !due && !gated && degraded.is_none() {
                degraded = Some(Degradation::CacheInvalid);
                long.tools[t].degraded += 1;
            }
            Outcome::Skipped
        };
        rec.outcome[t] = (Some(what), degraded);
        call_ns
    }

    /// The control output: the first control field this frame has whose values are all
    /// finite; else the last one published, flagged as a fallback (`control_field` None). A
    /// non-finite trajectory (a NaN in a sensor frame goes through the models) is never
    /// published; it is counted in `rec.nonfinite_control`.
    fn publish_control(&mut self, rec: &mut FrameRecord) {
        let g = &*self.g;
        let long = &self.state.bank.long;
        let avail = &self.state.avail;
        rec.nonfinite_control = false;
        rec.control_field = g.control.iter().copied().find(|&c| {
            avail[c] && {
                let finite = long.entries[c].values().iter().all(|v| v.is_finite());
                rec.nonfinite_control |= !finite;
                finite
            }
        });
        match rec.control_field {
            Some(c) => {
                let data = long.entries[c].values();
                rec.control[..data.len()].copy_from_slice(data);
                self.state.last_control[..data.len()].copy_from_slice(data);
            }
            None => rec.control.copy_from_slice(&self.state.last_control),
        }
    }

    /// Refresh operations dispatched asynchronously after the control output. Returns the time
    /// spent in the executor (ns).
    fn dispatch_refreshes(&mut self, exec: &mut dyn Executor, now: Now, rec: &mut FrameRecord) -> u64 {
        let g = &*self.g;
        let long = &mut self.state.bank.long;
        let mut call_ns = 0;
        for &t in &self.state.dispatch {
            let c0 = mono_ns();
            let r = exec.dispatch(g, t, now, long, &self.state.avail);
            let c1 = mono_ns();
            call_ns += c1 - c0;
            let span = ToolSpan {
                tool: t,
                kind: SpanKind::Dispatch,
                for_frame: now.frame,
                start_ns: c0,
                end_ns: c1,
                worker: None,
            };
            rec.trace.calls.push(span);
            let rt = &mut long.tools[t];
            match r {
                Ok(f) => {
                    rt.in_flight = Some(f);
                    rt.invocations += 1;
                    rt.last_refresh_step = Some(now.step);
                    rec.theoretical_ms += g.tools[t].latency_ms;
                    if exec.mode() == ExecMode::Theoretical {
                        rec.measured_ms += rt.observed_ms.unwrap_or(0.0);
                    }
                }
                Err(e) => {
                    rt.degraded += 1;
                    rec.failures += 1;
                    rt.record_failure(&g.tools[t].name, &e);
                    rec.outcome[t].1 = Some(Degradation::DispatchFailed);
                }
            }
        }
        call_ns
    }

    /// FPS calculator for feedback: the prediction for the active plan, the achieved rate
    /// (theoretical mode: what the latency table charged; kernel mode: the workers' measured
    /// compute), their discrepancy and the cost ratio go to short-term memory.
    fn fps_feedback(&mut self, mode: ExecMode, rec: &mut FrameRecord) {
        let g = &*self.g;
        let bank = &mut self.state.bank;
        let window = self.state.fps.push(rec.theoretical_ms, rec.measured_ms);
        self.state.fps_pushed = true;
        bank.long.policy_ms_per_frame = self.state.policy_ms_total / (self.state.frames + 1) as f64;
        let predicted = fps::predicted_fps_with_evidence(g, &bank.long.active, &bank.long);
        let s = &mut bank.short;
        s.predicted_fps = predicted;
        s.measured_fps = match mode {
            ExecMode::Theoretical => window.theoretical,
            ExecMode::Kernel => window.measured,
        };
        s.discrepancy = fps::discrepancy(s.measured_fps, predicted);
        // The latency table's estimation error; theoretical mode charges the table, so it is
        // exactly 1 there.
        if mode == ExecMode::Kernel {
            // The tools' estimation error only: a plan-policy decision charged at a fixed cost
            // is not a latency-table entry the tools' measurements could correct.
            let (measured, charged) = (rec.measured_ms - rec.policy_wall_us / 1e3, rec.theoretical_ms - rec.policy_ms);
            s.cost_ratio = fps::next_cost_ratio(s.cost_ratio, measured, charged, self.settings.cost_ratio_gain);
        }
        s.plan_age_frames += 1;
        s.background_in_flight = bank.long.tools.iter().filter(|t| t.in_flight.is_some()).count() as u32;
        let w = self.settings.recent_window_frames.max(1);
        let degraded_now = rec.outcome.iter().filter(|o| o.1.is_some()).count() as u32;
        s.recent_degraded = (s.recent_degraded * (w - 1) / w) + degraded_now;
        s.recent_fallbacks = (s.recent_fallbacks * (w - 1) / w) + rec.control_field.is_none() as u32;
        s.last_control_path_us = rec.control_path_ns as f64 / 1e3;
        rec.predicted_fps = predicted;
        rec.ego_speed = s.ego_speed;
        rec.scene_change = s.scene_change;
        rec.window_fps = window.theoretical;
        rec.measured_window_fps = window.measured;
    }

    /// LLM call budget: ask the policy for a new plan only when the active one is stale and the
    /// budget allows. Returns the time spent in the policy (ns).
    fn renew_plan_if_stale(&mut self, now: Now, rec: &mut FrameRecord) -> u64 {
        if !self.within_call_budget(now.event_time_ns) || !self.plan_is_stale(now.event_time_ns) {
            return 0;
        }
        self.timed_policy_call(now.event_time_ns, now.frame, rec)
    }

    /// [`Scheduler::call_policy`], its span kept in the frame's trace. Returns its time (ns),
    /// which the scheduler overhead leaves out.
    fn timed_policy_call(&mut self, now_ns: u64, frame: u64, rec: &mut FrameRecord) -> u64 {
        let c0 = mono_ns();
        self.call_policy(now_ns, frame, rec);
        let c1 = mono_ns();
        rec.trace.policy_calls.push((c0, c1));
        c1 - c0
    }

    /// No call pending, no plan waiting to take effect, enough event time since the last call,
    /// background work bounded, and the control path keeping up with the stream (a call adds
    /// work).
    fn within_call_budget(&self, now_ns: u64) -> bool {
        let st = &self.state;
        if st.policy_pending || st.bank.long.pending.is_some() {
            return false;
        }
        let Some(last) = st.last_policy_ns else { return true };
        let s = &st.bank.short;
        let keeping_up = s.last_control_path_us * 1e3 <= self.settings.frame_interval_ns as f64;
        now_ns.saturating_sub(last) >= self.settings.min_plan_interval_ns
            && s.background_in_flight <= self.settings.max_background
            && keeping_up
    }

    /// Whether the active plan is stale: its prediction is off the achieved rate once it filled
    /// a window, the latency table is mis-costed since it was made, the ego moved on, the scene
    /// changed, or it is old.
    fn plan_is_stale(&self, now_ns: u64) -> bool {
        let st = &self.state;
        let set = &self.settings;
        let Some(last) = st.last_policy_ns else { return true };
        let age = now_ns.saturating_sub(last);
        let s = &st.bank.short;
        let settled = s.plan_age_frames >= fps::FPS_WINDOW as u64;
        let off = settled
            && s.predicted_fps.is_finite()
            && s.measured_fps.is_finite()
            && s.predicted_fps > 0.0
            && (s.measured_fps / s.predicted_fps - 1.0).abs() > set.fps_tolerance;
        let mis_costed = (s.cost_ratio - st.plan_cost_ratio).abs() > set.fps_tolerance * st.plan_cost_ratio;
        let moved = (s.ego_speed - st.plan_speed).abs() > set.speed_change_mps;
        let changed = s.scene_novelty > set.scene_novelty;
        let old = age >= set.max_plan_age_intervals * set.min_plan_interval_ns.max(1);
        off || mis_costed || moved || changed || old
    }

    fn call_policy(&mut self, now_ns: u64, frame: u64, rec: &mut FrameRecord) {
        self.state.policy_calls += 1;
        self.state.last_policy_ns = Some(now_ns);
        rec.policy_calls += 1;
        let reply = {
            let cx = PolicyContext {
                g: &self.g,
                now_ns,
                frame,
                fps_requirement: self.settings.fps_requirement,
                frame_interval_ns: self.settings.frame_interval_ns,
                short: &self.state.bank.short,
                long: &self.state.bank.long,
            };
            let asked = Instant::now();
            (self.policy.request(&cx), asked)
        };
        match reply {
            (Reply::Plan(p), asked) => {
                self.charge_policy(asked.elapsed(), rec);
                self.accept(Ok(p), now_ns, rec)
            }
            (Reply::Pending, asked) => {
                self.state.policy_pending = true;
                self.state.policy_asked_at = Some(asked);
            }
        }
    }

    /// Charge a decision that took `wall` to this frame: its charge (see [`PolicyCharge`]) to
    /// the theoretical compute latency, its wall time to the measured one, both also to the FPS
    /// calculator's window when the frame is already in it (a call after the FPS feedback).
    fn charge_policy(&mut self, wall: std::time::Duration, rec: &mut FrameRecord) {
        let ms = self.settings.policy_charge.ms(wall);
        let wall_ms = wall.as_secs_f64() * 1e3;
        self.state.policy_ms_total += ms;
        rec.policy_ms += ms;
        rec.policy_wall_us += wall_ms * 1e3;
        rec.theoretical_ms += ms;
        rec.measured_ms += wall_ms;
        if self.state.fps_pushed {
            self.state.fps.add_to_last(ms, wall_ms);
        }
    }

    /// Take a plan from the policy: check it, keep it pending until it takes effect, or reject
    /// it naming why (the last valid plan stays).
    fn accept(&mut self, plan: Result<drivingagent_schemas::SchedulePlan, String>, now_ns: u64, rec: &mut FrameRecord) {
        let bank = &mut self.state.bank;
        let resolved = plan.map_err(|why| PlanError(vec![PlanProblem::Policy(why)])).and_then(|mut p| {
            // A plan never changes the frame it arrives on.
            p.effective_from_ns = p.effective_from_ns.max(now_ns + 1);
            ResolvedPlan::resolve(&self.g, &p, self.policy.name())
        });
        match resolved {
            Ok(mut p) => {
                if self.settings.stagger_phases {
                    crate::fps::stagger(&self.g, &mut p.actions, &bank.long);
                }
                bank.long.plans_made += 1;
                bank.long.pending = Some(p);
                self.state.plan_speed = bank.short.ego_speed;
                self.state.plan_cost_ratio = bank.short.cost_ratio;
            }
            Err(why) => {
                bank.long.plans_rejected += 1;
                self.policy.rejected();
                rec.plan_rejected = Some(why.clone());
                bank.long.last_rejection = Some(why);
            }
        }
    }
}
