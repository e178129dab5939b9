//! How tools are executed: in-process through ONNX Runtime charging the latency table
//! (theoretical mode), or through the microkernel's workers, measured (kernel mode). The
//! scheduler sees one interface; both write their results into the memory bank.

use std::time::{Duration, Instant};

use drivingagent_runtime::ipc::{self, Sizing, TensorPublisher};
use drivingagent_runtime::worker::{frames_sizing, stream_readers};
use drivingagent_runtime::{CallError, Client, Input, OrtModel, Ticket};
use drivingagent_schemas::{DType, LoadedStack};

use crate::bank::{InFlight, LongTerm, ShmRef};
use crate::error::{Availability, ExecError, GraphError, SchedError};
use crate::graph::Graph;
use crate::sched::StreamFrame;

/// What one call cost.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct CallCost {
    /// The fixed latency table's value for the tool.
    pub theoretical_ms: f64,
    /// Measured compute: in-process wall time of the ONNX Runtime run, or the worker's reported
    /// compute time (kernel mode).
    pub measured_ms: f64,
    /// Kernel mode: the worker's own account of the call (process, start, service, compute).
    pub worker: Option<crate::trace::WorkerSpan>,
}

/// A finished background refresh, landed (or failed) in the bank.
#[derive(Clone, Debug)]
pub struct Landed {
    pub tool: usize,
    pub frame: u64,
    pub result: Result<CallCost, ExecError>,
}

/// Where a frame is in event time.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Now {
    pub frame: u64,
    pub event_time_ns: u64,
    /// The scheduler's count of the frames it ran before this one, across scenes: the clock a
    /// tool's refresh period and phase run on ([`crate::plan::refresh_due`]).
    pub step: u64,
}

/// How tools are executed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ExecMode {
    /// In-process, each call charged its latency-table value in event time (deterministic).
    Theoretical,
    /// Through the microkernel's worker processes, measured.
    Kernel,
}

impl ExecMode {
    pub fn name(self) -> &'static str {
        match self {
            ExecMode::Theoretical => "theoretical",
            ExecMode::Kernel => "kernel",
        }
    }
}

impl std::fmt::Display for ExecMode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

pub trait Executor {
    fn mode(&self) -> ExecMode;
    /// Whether the tool can be called now (its worker is ready and not stuck on an earlier
    /// call).
    fn availability(&mut self, tool: usize) -> Availability;
    /// Run an inline tool for the current frame: inputs from the bank (`avail[field]` false →
    /// zeros, only for optional inputs), outputs written into the bank.
    fn run_inline(
        &mut self,
        g: &Graph,
        tool: usize,
        now: Now,
        long: &mut LongTerm,
        avail: &[bool],
    ) -> Result<CallCost, ExecError>;
    /// Start a background refresh from this frame's inputs; never waits for the tool.
    fn dispatch(
        &mut self,
        g: &Graph,
        tool: usize,
        now: Now,
        long: &mut LongTerm,
        avail: &[bool],
    ) -> Result<InFlight, ExecError>;
    /// Land finished refreshes into the bank (appending to `out`), judged at event time `now_ns`.
    fn land(&mut self, g: &Graph, now_ns: u64, long: &mut LongTerm, out: &mut Vec<Landed>);
    /// Make this frame's stream fields (the bank's stream entries, just stored) readable by
    /// the tools where they run (kernel mode: adopt the sample of the stack's frames service
    /// the frame arrived in or its source published it in, else publish it there once, and
    /// point the bank's stream entries at that sample).
    /// In-process: nothing to do.
    fn publish_stream(&mut self, _g: &Graph, _now: Now, _long: &mut LongTerm) {}
    /// The next frame arrived as sample `sequence` of the stack's frames service (from an
    /// external process): it is handed on by reference, not published again.
    fn frame_arrived_as(&mut self, _sequence: u64) {}
    /// Kernel mode: publish `frame` on the stack's frames service now, as its source (what a
    /// simulator publishing there does), so that the next [`Scheduler::step`] with this frame
    /// hands that sample on by reference: the frame's one write into shared memory is then
    /// the source's work, not the scheduler's, as it is with `--source iceoryx`. A frame not
    /// published here (in-process mode, a failed publish, a runner that does not call this)
    /// is published by `step` itself. Returns whether the frame was published.
    ///
    /// [`Scheduler::step`]: crate::sched::Scheduler::step
    fn publish_as_source(&mut self, _g: &Graph, _frame: &StreamFrame) -> bool {
        false
    }
    /// Kernel mode: the tool's worker process as its heartbeats and the supervisor last
    /// reported it (for the diagnostics service; never consulted on the control path).
    /// In-process: None.
    fn worker_view(&mut self, _tool: usize) -> Option<WorkerView> {
        None
    }
}

fn worker_span(o: &drivingagent_runtime::CallOutput) -> crate::trace::WorkerSpan {
    crate::trace::WorkerSpan {
        pid: o.pid,
        started_ns: o.started_ns,
        service_ns: o.service_ns,
        compute_ns: o.compute_ns,
    }
}

/// A worker process as the diagnostics service shows it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct WorkerView {
    pub pid: u32,
    /// ready, starting, overdue (a call past its deadline), restarting, failed, stopped.
    pub state: &'static str,
    pub restarts: u32,
    /// Calls the worker has served (its heartbeat's count).
    pub calls: u64,
}

/// Store a landed or inline output as the field's cached value for `(frame, for_ns)`.
fn mark(long: &mut LongTerm, field: usize, frame: u64, for_ns: u64, shm: Option<ShmRef>) {
    let e = &mut long.entries[field];
    e.present = true;
    e.frame = frame;
    e.computed_for_ns = for_ns;
    e.changed_ns = for_ns;
    e.shm = shm;
}

/// Theoretical mode: every tool in-process (no worker process), charged its latency-table value
/// in event time. Deterministic: the same stream gives the same decisions at any replay speed.
pub struct InProcess {
    models: Vec<OrtModel>,
    zeros: Vec<f32>,
    dims: Vec<Vec<u64>>,
}

impl InProcess {
    pub fn new(stack: &LoadedStack, g: &Graph) -> Result<InProcess, SchedError> {
        let mut models = Vec::new();
        for i in 0..stack.profiles.len() {
            let path = stack.model_path(i).ok_or_else(|| GraphError::NoModel(g.tools[i].name.clone()))?;
            models.push(
                OrtModel::load(&path, 1)
                    .map_err(|source| SchedError::Model { tool: g.tools[i].name.clone(), source })?,
            );
        }
        let biggest = g.fields.iter().map(|f| f.elements).max().unwrap_or(0);
        let dims = g.fields.iter().map(|f| f.dims.clone()).collect();
        Ok(InProcess { models, zeros: vec![0.0; biggest], dims })
    }

    /// Run the model, outputs into `entries` (inline) or `staged` (background).
    fn compute(
        &mut self,
        g: &Graph,
        tool: usize,
        long: &mut LongTerm,
        avail: &[bool],
        staged: bool,
    ) -> Result<f64, ExecError> {
        let t = &g.tools[tool];
        // Fixed arrays: nothing here allocates per call (a model has at most MAX_TENSORS
        // inputs and outputs, the wire's limit, checked when the graph was built).
        const N: usize = drivingagent_schemas::wire::MAX_TENSORS;
        let (n_in, n_out) = (t.inputs.len().min(N), t.outputs.len().min(N));
        // Outputs are written after the inputs are read: split the borrow by taking the output
        // buffers out of the bank for the call (take, run, put back; no copy).
        let mut outs: [Vec<f32>; N] = Default::default();
        for (o, &f) in outs.iter_mut().zip(&t.outputs) {
            *o = std::mem::take(if staged { &mut long.staged[f] } else { &mut long.entries[f].data });
        }
        let mut inputs: [(&str, &[u64], &[f32]); N] = [("", &[], &[]); N];
        for (slot, i) in inputs.iter_mut().zip(&t.inputs) {
            let f = &g.fields[i.field];
            let data: &[f32] = if avail[i.field] { long.entries[i.field].values() } else { &self.zeros[..f.elements] };
            *slot = (i.tensor.as_str(), &self.dims[i.field], data);
        }
        let t0 = Instant::now();
        let r = {
            let mut views: [&mut [f32]; N] = Default::default();
            for (v, o) in views.iter_mut().zip(outs.iter_mut()) {
                *v = o.as_mut_slice();
            }
            self.models[tool].run_into(&inputs[..n_in], &mut views[..n_out])
        };
        let ms = t0.elapsed().as_secs_f64() * 1e3;
        for (&f, v) in t.outputs.iter().zip(outs.iter_mut()) {
            let v = std::mem::take(v);
            if staged { long.staged[f] = v } else { long.entries[f].data = v }
        }
        r.map(|_| ms).map_err(|source| ExecError::Model { tool: t.name.clone(), source })
    }
}

impl Executor for InProcess {
    fn mode(&self) -> ExecMode {
        ExecMode::Theoretical
    }

    fn availability(&mut self, _tool: usize) -> Availability {
        Availability::Ready
    }

    fn run_inline(
        &mut self,
        g: &Graph,
        tool: usize,
        now: Now,
        long: &mut LongTerm,
        avail: &[bool],
    ) -> Result<CallCost, ExecError> {
        let measured_ms = self.compute(g, tool, long, avail, false)?;
        for &f in &g.tools[tool].outputs {
            mark(long, f, now.frame, now.event_time_ns, None);
        }
        Ok(CallCost { theoretical_ms: g.tools[tool].latency_ms, measured_ms, worker: None })
    }

    fn dispatch(
        &mut self,
        g: &Graph,
        tool: usize,
        now: Now,
        long: &mut LongTerm,
        avail: &[bool],
    ) -> Result<InFlight, ExecError> {
        let measured_ms = self.compute(g, tool, long, avail, true)?;
        let rec = &mut long.tools[tool];
        rec.observed_ms = Some(measured_ms);
        let lands_ns = now.event_time_ns + (g.tools[tool].latency_ms * 1e6) as u64;
        Ok(InFlight { frame: now.frame, for_ns: now.event_time_ns, lands_ns })
    }

    fn land(&mut self, g: &Graph, now_ns: u64, long: &mut LongTerm, out: &mut Vec<Landed>) {
        for tool in 0..g.tools.len() {
            let Some(f) = long.tools[tool].in_flight else { continue };
            if f.lands_ns > now_ns {
                continue;
            }
            long.tools[tool].in_flight = None;
            for &field in &g.tools[tool].outputs {
                // Swap, not copy: the staged buffer becomes the entry and vice versa.
                let LongTerm { entries, staged, .. } = long;
                std::mem::swap(&mut entries[field].data, &mut staged[field]);
                mark(long, field, f.frame, f.for_ns, None);
            }
            let theoretical_ms = g.tools[tool].latency_ms;
            let measured_ms = long.tools[tool].observed_ms.unwrap_or(0.0);
            out.push(Landed {
                tool,
                frame: f.frame,
                result: Ok(CallCost { theoretical_ms, measured_ms, worker: None }),
            });
        }
    }
}

/// Kernel mode: every tool is a worker process of the microkernel; inline calls wait (spin,
/// then block) for their reply, background refreshes are submitted and collected later.
/// Cached outputs stay in the workers' shared-memory samples: a reused output is handed to the
/// next call by reference, never copied.
pub struct Kernel {
    pub client: Client,
    /// The stack's frames service, publishing side (opened by [`Kernel::open_frames`], else
    /// on the first frame that did not arrive on it), and the node it lives on.
    frames: Option<TensorPublisher>,
    frames_node: Option<iceoryx2::node::Node<ipc::Svc>>,
    frames_sizing: Sizing,
    /// The next frame's sample on the frames service, when it arrived there.
    arrived: Option<u64>,
    /// The frame (id, event time) published by [`Executor::publish_as_source`] and its sample.
    sourced: Option<(u64, u64, u64)>,
    /// Frames published on the frames service (by the source's call or by `step`), of them
    /// those published by the source's call, and frames handed on as they arrived.
    pub frames_published: u64,
    pub frames_sourced: u64,
    pub frames_adopted: u64,
    /// Per graph tool: whether its background refreshes name their frame on the frames
    /// service (true until one found its frame gone from the worker's window; then it gets
    /// its own copy of the frame's fields for the rest of the run).
    frames_by_reference: Vec<bool>,
    /// Tools that fell back to copies that way (each logged once).
    pub frame_copy_fallbacks: u32,
    /// Client tool index per graph tool.
    index: Vec<usize>,
    tickets: Vec<Option<(Ticket, InFlight)>>,
    zeros: Vec<f32>,
    dims: Vec<Vec<u64>>,
    timeout: Vec<Duration>,
}

/// How a call gets one input. A stream field is named on the frames service: an inline call
/// is served within the frame, while its sample is among the newest, and a background refresh
/// is picked up by its worker right after the control output, normally long before 8 newer
/// frames arrive. A refresh whose worker picked it up later than that (a replay far faster
/// than real time on a loaded machine) finds its frame gone, fails with `InputMissing`, and
/// that tool's later refreshes get their own copy (`frames_by_reference` false; see
/// `Kernel`'s `land`).
fn input_for<'a>(
    g: &Graph,
    field: usize,
    long: &'a LongTerm,
    avail: &[bool],
    zeros: &'a [f32],
    dims: &'a [u64],
    frames_by_reference: bool,
) -> Input<'a> {
    let e = &long.entries[field];
    match (avail[field], e.shm) {
        (true, Some(r)) if r.tool == ShmRef::FRAMES && frames_by_reference => {
            Input::Frame { sequence: r.sequence, tensor: r.tensor }
        }
        (true, Some(r)) if r.tool == ShmRef::FRAMES => Input::f32(dims, e.values()),
        (true, Some(r)) => Input::Output { tool: r.tool, sequence: r.sequence, tensor: r.tensor },
        (true, None) => Input::f32(dims, e.values()),
        (false, _) => Input::f32(dims, &zeros[..g.fields[field].elements]),
    }
}

/// A call's deadline is this many times the tool's expected latency ...
pub const DEADLINE_FACTOR: f64 = 10.0;
/// ... and at least this: a wake-up after a sleep, a cold cache and a busy core on a small
/// machine take milliseconds, and a call that misses its deadline costs its frame the tool.
pub const MIN_DEADLINE: Duration = Duration::from_millis(20);

/// The deadline of one call of tool `i`: the stack file's `worker.deadline_ms` if set, else
/// [`DEADLINE_FACTOR`] × the expected latency (the profile's measured
/// `model_profile.latency_ms`, else the latency table's value; the table's when the worker pads
/// to it), at least [`MIN_DEADLINE`]. A remote tool (`worker.remote`) without `deadline_ms`:
/// its bridge's `timeout_ms` plus [`MIN_DEADLINE`] — the link's round trip is not in the
/// latency table, and the bridge answers a call the remote left unanswered itself, with the
/// timeout, before the client's deadline would.
pub fn call_deadline(stack: &LoadedStack, g: &Graph, i: usize) -> Duration {
    let worker = &stack.stack.value.tools[i].worker;
    if let Some(ms) = worker.deadline_ms {
        return Duration::from_secs_f64(ms / 1e3);
    }
    if let Some(r) = &worker.remote {
        return Duration::from_millis(r.timeout_ms as u64) + MIN_DEADLINE;
    }
    let table = g.tools[i].latency_ms;
    let expected = match stack.profiles[i].value.model_profile.latency_ms {
        Some(measured) if !worker.pad_to_latency_table => measured,
        _ => table,
    };
    Duration::from_secs_f64(expected * DEADLINE_FACTOR / 1e3).max(MIN_DEADLINE)
}

impl Kernel {
    /// Connect to a running stack (`drivingagent up`); each call's deadline is
    /// [`call_deadline`].
    pub fn connect(stack: &LoadedStack, g: &Graph, spin: Duration) -> Result<Kernel, SchedError> {
        Kernel::connect_with(stack, g, drivingagent_runtime::ClientSettings { spin, ..Default::default() })
    }

    /// As [`Kernel::connect`], with the client's waiting given in full (spin, blocking,
    /// adaptive); at most two calls per tool are in flight (one after a timeout).
    pub fn connect_with(
        stack: &LoadedStack,
        g: &Graph,
        settings: drivingagent_runtime::ClientSettings,
    ) -> Result<Kernel, SchedError> {
        let client = Client::connect(stack, drivingagent_runtime::ClientSettings { max_in_flight: 2, ..settings })
            .map_err(SchedError::Connect)?;
        let index = g
            .tools
            .iter()
            .map(|t| client.tool_index(&t.name).ok_or_else(|| GraphError::NoWorker(t.name.clone())))
            .collect::<Result<Vec<_>, _>>()?;
        let biggest = g.fields.iter().map(|f| f.elements).max().unwrap_or(0);
        Ok(Kernel {
            client,
            frames: None,
            frames_node: None,
            frames_sizing: frames_sizing(stream_readers(stack)),
            arrived: None,
            sourced: None,
            frames_published: 0,
            frames_sourced: 0,
            frames_adopted: 0,
            frames_by_reference: vec![true; g.tools.len()],
            frame_copy_fallbacks: 0,
            index,
            tickets: vec![None; g.tools.len()],
            zeros: vec![0.0; biggest],
            dims: g.fields.iter().map(|f| f.dims.clone()).collect(),
            timeout: (0..g.tools.len()).map(|i| call_deadline(stack, g, i)).collect(),
        })
    }

    /// Open the publishing side of the stack's frames service and fault its segment in (once;
    /// again a no-op). The first frame that did not arrive on that service opens it otherwise,
    /// and pays for it on its control path (~37 ms for the reference stack's 189-sample pool on
    /// the 2-core machine): a runner whose frames come from anywhere else calls this before the
    /// first frame. A source that publishes on the service itself (`--source iceoryx`) does
    /// not: its frames are handed on as they arrived, and the service is never opened here.
    pub fn open_frames(&mut self, g: &Graph) -> Result<(), ipc::TransportError> {
        if self.frames.is_some() {
            return Ok(());
        }
        let node = ipc::node(&format!("da-{}-frames-pub-{}", g.stack, std::process::id()))?;
        let bytes = g.stream_bytes();
        let name = drivingagent_runtime::protocol::Names::new(&g.stack).frames();
        let mut publisher = TensorPublisher::open(&node, &name, self.frames_sizing, bytes + 4096)?;
        // Each frame is written into a sample; a sample's first write would fault its pages in
        // on the control path. Not fatal: the frames are still published, slower at first.
        if let Err(e) = publisher.prefault() {
            tracing::warn!("frames service: {e}; each sample's first frame pays its page faults");
        }
        self.frames = Some(publisher);
        self.frames_node = Some(node);
        Ok(())
    }

    /// Whether the publishing side of the frames service is open (by [`Kernel::open_frames`]
    /// or by the first frame published).
    pub fn frames_open(&self) -> bool {
        self.frames.is_some()
    }

    /// Write the frame's stream fields (`field(k)`: stream field `k`'s values) once into a
    /// sample of the stack's frames service.
    fn publish_frame<'a>(
        &mut self,
        g: &Graph,
        frame: u64,
        event_time_ns: u64,
        field: impl Fn(usize) -> &'a [f32],
    ) -> Result<u64, ipc::TransportError> {
        const N: usize = drivingagent_schemas::wire::MAX_TENSORS;
        self.open_frames(g)?;
        let publisher = self.frames.as_mut().expect("opened above");
        let mut shapes: [(DType, &[u64]); N] = [(DType::F32, &[]); N];
        for (s, &f) in shapes.iter_mut().zip(&g.stream) {
            *s = (DType::F32, &self.dims[f]);
        }
        let meta = ipc::SampleMeta::request(0, frame, event_time_ns);
        let seq = publisher.publish(meta, &shapes[..g.stream.len().min(N)], |k, dst| {
            dst.copy_from_slice(bytemuck::cast_slice(field(k)))
        })?;
        self.frames_published += 1;
        Ok(seq)
    }

    fn submit(
        &mut self,
        g: &Graph,
        tool: usize,
        now: Now,
        long: &LongTerm,
        avail: &[bool],
    ) -> Result<Ticket, CallError> {
        let t = &g.tools[tool];
        let inline = t.class == drivingagent_schemas::profile::ExecutionClass::Inline;
        let frames_by_reference = inline || self.frames_by_reference[tool];
        // A fixed array (no allocation per call); only the first `t.inputs.len()` are sent.
        let placeholder = Input::Published { sequence: 0, tensor: 0 };
        let mut inputs = [placeholder; drivingagent_runtime::protocol::MAX_INPUTS];
        for (k, i) in t.inputs.iter().enumerate() {
            inputs[k] = input_for(g, i.field, long, avail, &self.zeros, &self.dims[i.field], frames_by_reference);
        }
        self.client.submit(
            self.index[tool],
            now.frame,
            now.event_time_ns,
            &inputs[..t.inputs.len()],
            self.timeout[tool],
        )
    }

    /// Point the tool's output fields at the reply's sample; copy the control output (small)
    /// into the bank so the frame can publish it.
    fn store(
        &self,
        g: &Graph,
        tool: usize,
        out_sequence: u64,
        frame: u64,
        for_ns: u64,
        long: &mut LongTerm,
    ) -> Result<(), ExecError> {
        let ci = self.index[tool];
        let name = &g.tools[tool].name;
        for (k, &field) in g.tools[tool].outputs.iter().enumerate() {
            if g.local[field] {
                let sample = self
                    .client
                    .output(ci, out_sequence)
                    .ok_or_else(|| ExecError::ReplyNotHeld { tool: name.clone(), sequence: out_sequence })?;
                let data = sample.f32s(k).map_err(|source| ExecError::BadOutput {
                    tool: name.clone(),
                    field: g.fields[field].name.clone(),
                    source,
                })?;
                let dst = &mut long.entries[field].data;
                if data.len() != dst.len() {
                    return Err(ExecError::OutputSize {
                        tool: name.clone(),
                        field: g.fields[field].name.clone(),
                        found: data.len(),
                        expected: dst.len(),
                    });
                }
                dst.copy_from_slice(data);
            }
            mark(long, field, frame, for_ns, Some(ShmRef { tool: ci, sequence: out_sequence, tensor: k as u32 }));
        }
        Ok(())
    }
}

impl Executor for Kernel {
    fn mode(&self) -> ExecMode {
        ExecMode::Kernel
    }

    fn availability(&mut self, tool: usize) -> Availability {
        match self.client.readiness(self.index[tool]) {
            (false, _) => Availability::NotReady,
            (true, overdue) if overdue > 0 => Availability::Overdue,
            (true, _) => Availability::Ready,
        }
    }

    fn run_inline(
        &mut self,
        g: &Graph,
        tool: usize,
        now: Now,
        long: &mut LongTerm,
        avail: &[bool],
    ) -> Result<CallCost, ExecError> {
        let ticket = self.submit(g, tool, now, long, avail)?;
        let out = self.client.wait(&ticket)?;
        self.store(g, tool, out.out_sequence, now.frame, now.event_time_ns, long)?;
        Ok(CallCost {
            theoretical_ms: g.tools[tool].latency_ms,
            measured_ms: out.compute_ns as f64 / 1e6,
            worker: Some(worker_span(&out)),
        })
    }

    fn dispatch(
        &mut self,
        g: &Graph,
        tool: usize,
        now: Now,
        long: &mut LongTerm,
        avail: &[bool],
    ) -> Result<InFlight, ExecError> {
        let ticket = self.submit(g, tool, now, long, avail)?;
        let f = InFlight { frame: now.frame, for_ns: now.event_time_ns, lands_ns: u64::MAX };
        self.tickets[tool] = Some((ticket, f));
        Ok(f)
    }

    fn publish_stream(&mut self, g: &Graph, now: Now, long: &mut LongTerm) {
        let sourced = self.sourced.take();
        let sequence = if let Some(seq) = self.arrived.take() {
            self.frames_adopted += 1;
            seq
        } else if let Some((_, _, seq)) = sourced.filter(|&(f, t, _)| (f, t) == (now.frame, now.event_time_ns)) {
            seq
        } else {
            if let Some((frame, event_time_ns, _)) = sourced {
                // A runner's mistake, not the frame's: the sample holds another frame.
                tracing::warn!(
                    "frames service: the source published frame {frame} ({event_time_ns} ns) but the scheduler \
                     runs frame {} ({} ns); this frame is published again",
                    now.frame,
                    now.event_time_ns
                );
            }
            let values = |k: usize| long.entries[g.stream[k]].values();
            match self.publish_frame(g, now.frame, now.event_time_ns, values) {
                Ok(seq) => seq,
                Err(e) => {
                    // The frame still reaches the tools: each call writes it (the copy path).
                    tracing::warn!("frames service: {e}; this frame is written into each reader's sample");
                    return;
                }
            }
        };
        for (k, &f) in g.stream.iter().enumerate() {
            long.entries[f].shm = Some(ShmRef { tool: ShmRef::FRAMES, sequence, tensor: k as u32 });
        }
    }

    fn publish_as_source(&mut self, g: &Graph, frame: &StreamFrame) -> bool {
        if frame.fields.len() != g.stream.len()
            || frame.fields.iter().zip(&g.stream).any(|(v, &f)| v.len() != g.fields[f].elements)
        {
            // `step` names the field and its sizes when it stores the frame.
            return false;
        }
        let values = |k: usize| frame.fields[k].as_slice();
        match self.publish_frame(g, frame.frame_id, frame.event_time_ns, values) {
            Ok(seq) => {
                self.frames_sourced += 1;
                self.sourced = Some((frame.frame_id, frame.event_time_ns, seq));
                true
            }
            Err(e) => {
                tracing::warn!("frames service: {e}; the scheduler publishes this frame itself");
                false
            }
        }
    }

    fn worker_view(&mut self, tool: usize) -> Option<WorkerView> {
        use drivingagent_runtime::protocol::{ProcessState, WorkerState};
        let i = self.index[tool];
        let status = self.client.status(i);
        let health = self.client.health(i);
        let state = match status.and_then(|s| s.state()) {
            Some(ProcessState::Exited) => "restarting",
            Some(ProcessState::FailedStart) => "failed",
            Some(ProcessState::Stopped) => "stopped",
            _ => match health.and_then(|h| WorkerState::from_code(h.state)) {
                _ if self.client.overdue(i) > 0 => "overdue",
                Some(WorkerState::Ready) => "ready",
                Some(WorkerState::Starting) => "starting",
                Some(WorkerState::Failed) => "failed",
                Some(WorkerState::Stopped) => "stopped",
                None => "unknown",
            },
        };
        Some(WorkerView {
            pid: health.map(|h| h.pid).or(status.map(|s| s.pid)).unwrap_or(0),
            state,
            restarts: status.map_or(0, |s| s.restarts),
            calls: health.map_or(0, |h| h.calls),
        })
    }

    fn frame_arrived_as(&mut self, sequence: u64) {
        self.arrived = Some(sequence);
    }

    fn land(&mut self, g: &Graph, _now_ns: u64, long: &mut LongTerm, out: &mut Vec<Landed>) {
        self.client.poll();
        for tool in 0..g.tools.len() {
            let Some((ticket, f)) = self.tickets[tool] else { continue };
            let Some(r) = self.client.try_take(&ticket) else { continue };
            self.tickets[tool] = None;
            long.tools[tool].in_flight = None;
            let result = match r {
                Ok(o) => self.store(g, tool, o.out_sequence, f.frame, f.for_ns, long).map(|_| CallCost {
                    theoretical_ms: g.tools[tool].latency_ms,
                    measured_ms: o.compute_ns as f64 / 1e6,
                    worker: Some(worker_span(&o)),
                }),
                Err(e) => {
                    // The worker took the command up after its frame had left the window: from
                    // now on this tool's refreshes carry their own copy of the frame.
                    if matches!(e, CallError::InputMissing { .. })
                        && g.reads_stream(tool)
                        && self.frames_by_reference[tool]
                    {
                        self.frames_by_reference[tool] = false;
                        self.frame_copy_fallbacks += 1;
                        tracing::warn!(
                            tool = %g.tools[tool].name,
                            "background refresh of `{}` found its frame gone from the frames window ({e}); its refreshes now carry their own copy of the frame",
                            g.tools[tool].name
                        );
                    }
                    Err(e.into())
                }
            };
            out.push(Landed { tool, frame: f.frame, result });
        }
    }
}
