//! The event-time scheduler: one call of [`Scheduler::step`] per stream frame.
//!
//! Per frame (paper §3.2.1, "per-frame execution"): land finished background refreshes, store
//! the frame's stream fields, activate a pending plan whose time has come, then route every
//! tool in dependency order by the active plan — Refresh runs an inline tool now or queues an
//! async one, Reuse reads the cached output while it is valid, Skip leaves it out — and when a
//! rule is violated the action degrades to Reuse, then Skip. The control output is published
//! (the first control field this frame has; else the last one, flagged as a fallback), then the
//! queued refreshes are dispatched, the FPS calculator's prediction and the measured rate go to
//! short-term memory, and the plan policy is asked for a new plan only when the plan is stale
//! and the call budget allows.
//!
//! Nothing here allocates per frame after warm-up: every buffer is sized from the stack.

use std::sync::Arc;
use std::time::Instant;

use drivingagent_schemas::Action;
use drivingagent_schemas::profile::{ExecutionClass, Validity};

use crate::bank::MemoryBank;
use crate::exec::{Executor, Landed, Now};
use crate::graph::Graph;
use crate::plan::ResolvedPlan;
use crate::policy::{PlanPolicy, PolicyContext, Reply};

/// One frame of the stream, its fields in the graph's stream order.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct StreamFrame {
    pub frame_id: u64,
    pub event_time_ns: u64,
    /// The first frame of a scene (a new stream): cached outputs are forgotten.
    pub first_of_scene: bool,
    pub fields: Vec<Vec<f32>>,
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
    /// Per tool: what it did, and why it degraded from what the plan asked, if it did.
    pub outcome: Vec<(Option<Outcome>, Option<&'static str>)>,
    pub control: Vec<f32>,
    /// The field the control output came from (None: fallback to the last output).
    pub control_field: Option<usize>,
    /// Theoretical compute latency of the frame (ms): the latency-table values of every tool
    /// invoked for it, inline and background.
    pub theoretical_ms: f64,
    /// Measured compute of the calls finished during this frame (ms).
    pub measured_ms: f64,
    /// Wall time from the frame's arrival to its control output (ns).
    pub control_path_ns: u64,
    /// Scheduler time of the frame excluding tool calls (routing + memory bank), ns.
    pub overhead_ns: u64,
    /// The FPS calculator's prediction for the active plan.
    pub predicted_fps: f64,
    /// Windowed FPS over the last frames: theoretical and measured.
    pub window_fps: f64,
    pub measured_window_fps: f64,
    pub policy_called: bool,
    pub plan_activated: bool,
    pub plan_rejected: Option<String>,
    pub landed: u32,
    pub failures: u32,
    /// Short-term signals the policy saw: ego speed (m/s) and scene change.
    pub ego_speed: f32,
    pub scene_change: f32,
    /// The active plan, e.g. `R1 R2 U S` (tool order of the stack).
    pub plan_code: String,
}

/// Scheduler settings (from the stack file's `scheduler` section, overridable).
#[derive(Clone, Debug, PartialEq)]
pub struct Settings {
    pub fps_requirement: f64,
    pub min_plan_interval_ns: u64,
    pub max_background: u32,
    pub frame_interval_ns: u64,
    /// A plan is stale when measured FPS differs from its prediction by more than this.
    pub fps_tolerance: f64,
}

impl Settings {
    pub fn from_stack(s: &drivingagent_schemas::SchedulerSettings) -> Settings {
        Settings {
            fps_requirement: s.fps_requirement,
            min_plan_interval_ns: (s.min_plan_interval_ms * 1e6) as u64,
            max_background: s.max_background,
            frame_interval_ns: (1e9 / s.input_hz) as u64,
            fps_tolerance: 0.15,
        }
    }
}

/// Everything that evolves frame by frame: clone it to snapshot, clone it again to fork.
#[derive(Clone, Debug)]
pub struct State {
    pub bank: MemoryBank,
    /// Frames consumed (the stream position).
    pub frames: u64,
    last_control: Vec<f32>,
    policy_pending: bool,
    last_policy_ns: Option<u64>,
    plan_speed: f32,
    plan_cost_ratio: f64,
    avail: Vec<bool>,
    dispatch: Vec<usize>,
    landed: Vec<Landed>,
    pub policy_calls: u64,
}

pub struct Scheduler {
    pub g: Arc<Graph>,
    pub settings: Settings,
    pub state: State,
    pub policy: Box<dyn PlanPolicy>,
}

impl Scheduler {
    pub fn new(g: Arc<Graph>, settings: Settings, policy: Box<dyn PlanPolicy>) -> Scheduler {
        let mut bank = MemoryBank::new(&g, ResolvedPlan::defaults(&g));
        bank.short.cost_ratio = 1.0;
        let control_len = g.control.iter().map(|&c| g.fields[c].elements).max().unwrap_or(0);
        let state = State {
            bank,
            frames: 0,
            last_control: vec![0.0; control_len],
            policy_pending: false,
            last_policy_ns: None,
            plan_speed: 0.0,
            plan_cost_ratio: 1.0,
            avail: vec![false; g.fields.len()],
            dispatch: Vec::with_capacity(g.tools.len()),
            landed: Vec::with_capacity(g.tools.len()),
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

    /// Replace the policy (e.g. an oracle trying candidate plans from a fork).
    pub fn set_policy(&mut self, policy: Box<dyn PlanPolicy>) {
        self.policy = policy;
        self.state.policy_pending = false;
        self.state.last_policy_ns = None;
    }

    /// Take a plan from the policy: check it, keep it pending until it takes effect, or reject
    /// it naming why (the last valid plan stays).
    fn accept(&mut self, plan: Result<drivingagent_schemas::SchedulePlan, String>, now_ns: u64, rec: &mut FrameRecord) {
        let bank = &mut self.state.bank;
        let resolved = plan.and_then(|mut p| {
            // A plan never changes the frame it arrives on.
            p.effective_from_ns = p.effective_from_ns.max(now_ns + 1);
            ResolvedPlan::resolve(&self.g, &p, self.policy.name())
        });
        match resolved {
            Ok(p) => {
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

    fn should_call(&self, now_ns: u64) -> bool {
        let st = &self.state;
        if st.policy_pending || st.bank.long.pending.is_some() {
            return false;
        }
        let Some(last) = st.last_policy_ns else { return true };
        let age = now_ns.saturating_sub(last);
        let s = &st.bank.short;
        // The call budget: enough event time since the last call, background work bounded, and
        // the control path keeping up with the stream (a call adds work).
        let keeping_up = s.last_control_path_us * 1e3 <= self.settings.frame_interval_ns as f64;
        if age < self.settings.min_plan_interval_ns
            || s.background_in_flight > self.settings.max_background
            || !keeping_up
        {
            return false;
        }
        // Once the plan has filled the FPS window, the achieved rate should match the prediction.
        let settled = s.plan_age_frames >= crate::bank::FPS_WINDOW as u64;
        let off = settled
            && s.predicted_fps.is_finite()
            && s.measured_fps.is_finite()
            && s.predicted_fps > 0.0
            && (s.measured_fps / s.predicted_fps - 1.0).abs() > self.settings.fps_tolerance;
        let mis_costed = (s.cost_ratio - st.plan_cost_ratio).abs() > self.settings.fps_tolerance * st.plan_cost_ratio;
        let moved = (s.ego_speed - st.plan_speed).abs() > 3.0;
        let changed = s.scene_novelty > 0.2;
        let old = age >= 8 * self.settings.min_plan_interval_ns.max(1);
        off || mis_costed || moved || changed || old
    }

    fn call_policy(&mut self, now_ns: u64, frame: u64, rec: &mut FrameRecord) {
        self.state.policy_calls += 1;
        self.state.last_policy_ns = Some(now_ns);
        rec.policy_called = true;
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
            self.policy.request(&cx)
        };
        match reply {
            Reply::Plan(p) => self.accept(Ok(p), now_ns, rec),
            Reply::Pending => self.state.policy_pending = true,
        }
    }

    /// Run one frame; fills `rec` (made by [`Scheduler::record`]).
    pub fn step(&mut self, exec: &mut dyn Executor, frame: &StreamFrame, rec: &mut FrameRecord) {
        let t0 = Instant::now();
        let g = self.g.clone();
        let now = Now { frame: frame.frame_id, event_time_ns: frame.event_time_ns };
        let now_ns = now.event_time_ns;
        rec.frame_id = frame.frame_id;
        rec.event_time_ns = now_ns;
        rec.theoretical_ms = 0.0;
        rec.measured_ms = 0.0;
        rec.policy_called = false;
        rec.plan_activated = false;
        rec.plan_rejected = None;
        rec.failures = 0;
        rec.outcome.iter_mut().for_each(|o| *o = (None, None));
        let mut call_ns = 0u64;

        if frame.first_of_scene {
            self.state.bank.clear_cache();
        }
        // 1. Background refreshes that finished land in memory.
        let mut landed = std::mem::take(&mut self.state.landed);
        landed.clear();
        exec.land(&g, now_ns, &mut self.state.bank.long, &mut landed);
        rec.landed = landed.len() as u32;
        for l in &landed {
            let r = &mut self.state.bank.long.tools[l.tool];
            match &l.result {
                Ok(c) => {
                    r.completions += 1;
                    rec.measured_ms += c.measured_ms;
                    observe(r, c.measured_ms);
                }
                Err(e) => {
                    r.failures += 1;
                    rec.failures += 1;
                    if r.last_error.as_deref() != Some(e.as_str()) {
                        r.last_error = Some(e.clone());
                    }
                }
            }
        }
        self.state.landed = landed;
        // 2. The frame's stream fields.
        {
            let long = &mut self.state.bank.long;
            for (k, &f) in g.stream.iter().enumerate() {
                let e = &mut long.entries[f];
                if !e.present || (g.watched[f] && e.data != frame.fields[k]) {
                    e.changed_ns = now_ns;
                }
                e.data.copy_from_slice(&frame.fields[k]);
                e.present = true;
                e.shm = None;
                e.frame = now.frame;
                e.computed_for_ns = now_ns;
            }
        }
        self.state.bank.observe_stream(&g, frame.first_of_scene);
        self.state.bank.short.event_time_ns = now_ns;
        self.state.bank.short.frame = now.frame;
        // 3. Plans: the initial one (asked just before the first frame), arrivals, activation.
        if self.state.frames == 0 && self.state.last_policy_ns.is_none() {
            self.call_policy(now_ns.saturating_sub(1), now.frame, rec);
            // The initial plan is made before the stream's first frame and governs it.
            if let Some(p) = &mut self.state.bank.long.pending {
                p.effective_from_ns = p.effective_from_ns.min(now_ns);
            }
        }
        if self.state.policy_pending
            && let Some(answer) = self.policy.poll()
        {
            self.state.policy_pending = false;
            self.accept(answer, now_ns, rec);
        }
        let long = &mut self.state.bank.long;
        if long.pending.as_ref().is_some_and(|p| p.effective_from_ns <= now_ns) {
            long.active = long.pending.take().expect("checked");
            rec.plan_activated = true;
            self.state.bank.short.plan_age_frames = 0;
        }
        // 4. Route every tool by the active plan, in dependency order.
        let avail = &mut self.state.avail;
        avail.iter_mut().for_each(|a| *a = false);
        for &f in &g.stream {
            avail[f] = true;
        }
        self.state.dispatch.clear();
        let mut background = long.tools.iter().filter(|t| t.in_flight.is_some()).count() as u32;
        for &t in &g.order {
            let tool = &g.tools[t];
            let action = &long.active.actions[t];
            let due = match action {
                Action::Skip => {
                    rec.outcome[t] = (Some(Outcome::Skipped), None);
                    continue;
                }
                Action::Reuse => false,
                Action::Refresh { period_frames } => long.tools[t]
                    .last_refresh_frame
                    .is_none_or(|l| now.frame.saturating_sub(l) >= *period_frames as u64),
            };
            let mut degraded: Option<&'static str> = None;
            // The profile's activation policy: refresh only while the signal says so.
            let gated = due
                && tool.gate.is_some_and(|(f, threshold)| {
                    !(avail[f] && long.entries[f].data.first().is_some_and(|&v| v >= threshold))
                });
            let due = due && !gated;
            if gated {
                long.tools[t].gated += 1;
            }
            if due {
                let inputs_ok = tool.inputs.iter().all(|i| i.optional || avail[i.field]);
                let busy = tool.class == ExecutionClass::Async
                    && (long.tools[t].in_flight.is_some() || background >= self.settings.max_background);
                let reason = if !inputs_ok {
                    Some("required input missing")
                } else if busy {
                    Some(if long.tools[t].in_flight.is_some() { "refresh in flight" } else { "background budget" })
                } else if !exec.available(t) {
                    Some("worker unavailable")
                } else {
                    None
                };
                match (reason, tool.class) {
                    (Some(r), _) => degraded = Some(r),
                    (None, ExecutionClass::Inline) => {
                        let c0 = Instant::now();
                        let r = exec.run_inline(&g, t, now, long, avail);
                        call_ns += c0.elapsed().as_nanos() as u64;
                        let rt = &mut long.tools[t];
                        match r {
                            Ok(c) => {
                                rt.invocations += 1;
                                rt.last_refresh_frame = Some(now.frame);
                                observe(rt, c.measured_ms);
                                rec.theoretical_ms += c.theoretical_ms;
                                rec.measured_ms += c.measured_ms;
                                for &f in &tool.outputs {
                                    avail[f] = true;
                                }
                                rec.outcome[t] = (Some(Outcome::Ran), None);
                                continue;
                            }
                            Err(e) => {
                                rt.failures += 1;
                                rec.failures += 1;
                                if rt.last_error.as_deref() != Some(e.as_str()) {
                                    rt.last_error = Some(e);
                                }
                                degraded = Some("call failed");
                            }
                        }
                    }
                    (None, ExecutionClass::Async) => {
                        self.state.dispatch.push(t);
                        background += 1;
                    }
                }
            }
            if degraded.is_some() {
                long.tools[t].degraded += 1;
            }
            // Reuse: only while every output is valid for this frame.
            let valid = tool.outputs.iter().all(|&f| {
                let e = &long.entries[f];
                let rule = &g.fields[f].validity;
                e.valid_at(rule, now_ns, now.frame)
                    && (*rule != Validity::UntilInputsChange
                        || tool.inputs.iter().all(|i| long.entries[i.field].changed_ns <= e.computed_for_ns))
            });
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
                    degraded = Some("cache invalid");
                    long.tools[t].degraded += 1;
                }
                Outcome::Skipped
            };
            rec.outcome[t] = (Some(what), degraded);
        }
        // 5. The control output.
        rec.control_field = g.control.iter().copied().find(|&c| avail[c]);
        match rec.control_field {
            Some(c) => {
                let data = &long.entries[c].data;
                rec.control[..data.len()].copy_from_slice(data);
                self.state.last_control[..data.len()].copy_from_slice(data);
            }
            None => rec.control.copy_from_slice(&self.state.last_control),
        }
        rec.control_path_ns = t0.elapsed().as_nanos() as u64;
        // 6. Background refreshes, after the control output.
        for k in 0..self.state.dispatch.len() {
            let t = self.state.dispatch[k];
            let c0 = Instant::now();
            let r = exec.dispatch(&g, t, now, long, &self.state.avail);
            call_ns += c0.elapsed().as_nanos() as u64;
            let rt = &mut long.tools[t];
            match r {
                Ok(f) => {
                    rt.in_flight = Some(f);
                    rt.invocations += 1;
                    rt.last_refresh_frame = Some(now.frame);
                    rec.theoretical_ms += g.tools[t].latency_ms;
                    if exec.mode() == "theoretical" {
                        rec.measured_ms += rt.observed_ms.unwrap_or(0.0);
                    }
                }
                Err(e) => {
                    rt.failures += 1;
                    rt.degraded += 1;
                    rec.failures += 1;
                    if rt.last_error.as_deref() != Some(e.as_str()) {
                        rt.last_error = Some(e);
                    }
                    rec.outcome[t].1 = Some("dispatch failed");
                }
            }
        }
        // 7. The FPS calculator and the measured rate, into short-term memory.
        let bank = &mut self.state.bank;
        let (wt, wm) = bank.push_frame_latency(rec.theoretical_ms, rec.measured_ms);
        let predicted = crate::plan::predicted_fps_open(&g, &bank.long.active, &bank.long);
        let s = &mut bank.short;
        s.predicted_fps = predicted;
        // Theoretical mode measures what the latency table charged; kernel mode the workers.
        s.measured_fps = if exec.mode() == "theoretical" { wt } else { wm };
        s.discrepancy = if predicted.is_finite() && predicted > 0.0 { s.measured_fps / predicted - 1.0 } else { 0.0 };
        // The latency table's estimation error: measured over charged compute (kernel mode only;
        // theoretical mode charges the table, so it is exactly 1 there).
        if exec.mode() != "theoretical" && rec.theoretical_ms > 0.0 && rec.measured_ms > 0.0 {
            let r = rec.measured_ms / rec.theoretical_ms;
            s.cost_ratio = 0.9 * s.cost_ratio + 0.1 * r;
        }
        s.plan_age_frames += 1;
        s.background_in_flight = bank.long.tools.iter().filter(|t| t.in_flight.is_some()).count() as u32;
        let degraded_now = rec.outcome.iter().filter(|o| o.1.is_some()).count() as u32;
        s.recent_degraded = (s.recent_degraded * 7 / 8) + degraded_now;
        s.recent_fallbacks = (s.recent_fallbacks * 7 / 8) + rec.control_field.is_none() as u32;
        s.last_control_path_us = rec.control_path_ns as f64 / 1e3;
        rec.predicted_fps = predicted;
        rec.ego_speed = s.ego_speed;
        rec.scene_change = s.scene_change;
        rec.window_fps = wt;
        rec.measured_window_fps = wm;
        // 8. A new plan only when the active one is stale and the call budget allows.
        if self.should_call(now_ns) {
            let c0 = Instant::now();
            self.call_policy(now_ns, now.frame, rec);
            call_ns += c0.elapsed().as_nanos() as u64;
        }
        rec.plan_code.clear();
        self.state.bank.long.active.code(&mut rec.plan_code);
        self.state.frames += 1;
        rec.overhead_ns = (t0.elapsed().as_nanos() as u64).saturating_sub(call_ns);
    }
}

fn observe(r: &mut crate::bank::ToolRecord, ms: f64) {
    r.observed_ms = Some(match r.observed_ms {
        Some(prev) => 0.8 * prev + 0.2 * ms,
        None => ms,
    });
}
