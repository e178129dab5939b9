//! The ONNX Runtime worker: one process per agent tool.
//!
//! It loads the model its profile names, refuses to start if the model's real inputs and
//! outputs disagree with the profile, then serves commands. ONNX Runtime reads each input in
//! place from the shared-memory sample that holds it (`TensorRef::from_array_view`; no copy).
//! Outputs are written by ONNX Runtime straight into the loaned output sample whenever the
//! profile fixes their shapes given the call's symbols (every output dimension a number or a
//! symbol an input binds): the worker loans the sample at those shapes and hands its tensor
//! bytes to `Run` as preallocated output values (through the C API, [`crate::direct`]; ort
//! rc.15's `IoBinding` deadlocks with a borrowed input). Otherwise (an output dimension only
//! the model knows, or a model whose outputs are not what the profile says: the call is then
//! run again this way, so the checks can name what it produced) ONNX Runtime allocates the
//! outputs and they are copied once into the sample; that copy is timed per call (the reply's
//! wire header `copy_ns`, 0 when written in place, read by the client as
//! `CallOutput::copy_ns`) and reported by the transport benchmark.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use crate::direct::DirectInput;
use bytemuck::Zeroable;
use drivingagent_schemas::tensor::compare_signature;
use drivingagent_schemas::wire::{MAX_RANK, MAX_TENSORS, WireKind};
use drivingagent_schemas::{DType, Dim, LoadedStack, TensorSpec, WorkerSettings};
use smallvec::SmallVec;

use crate::ipc::{self, MsgPublisher, MsgSubscriber, SampleMeta, Sizing, TensorPublisher, TensorSubscriber};
use crate::onnx::OrtModel;
use crate::protocol::*;
use crate::reports::ReportGeneration;

#[derive(Debug, thiserror::Error)]
pub enum WorkerError {
    #[error("tool `{0}` is not in the stack")]
    UnknownTool(String),
    #[error("tool `{tool}`: {message}")]
    Start { tool: String, message: String },
    #[error(transparent)]
    Transport(#[from] ipc::TransportError),
    /// What computed the tool's outputs is gone (a bridge's remote worker); the process ends
    /// and its supervisor restarts it.
    #[error("tool `{tool}`: {message}")]
    EngineGone { tool: String, message: String },
}

/// Everything a worker needs, resolved from the stack.
#[derive(Clone, Debug)]
pub struct WorkerSpec {
    pub stack: String,
    pub tool: String,
    pub model_path: PathBuf,
    pub inputs: Vec<TensorSpec>,
    pub outputs: Vec<TensorSpec>,
    pub settings: WorkerSettings,
    /// The latency-table value, for padding.
    pub latency_ms: Option<f64>,
    /// (source id, service name) of every tensor service an input may come from.
    pub sources: Vec<(u32, String)>,
    pub sizing: Sizing,
    /// The frames service's sizing ([`frames_sizing`]).
    pub frames_sizing: Sizing,
}

/// How the tensor services of a stack are sized; every side of a service must agree, so this is
/// the one place that decides. The client and every tool may subscribe to a tool's outputs;
/// outputs keep a history so a restarted consumer gets recent samples back; a tool's input
/// service (written by the client) keeps none.
pub fn stack_sizing(stack: &LoadedStack) -> Sizing {
    Sizing { max_subscribers: stack.profiles.len() + 2, hold: 4, buffer: 2, history: 4 }
}

/// How the stack's frames service is sized: every tool that reads a stream field subscribes,
/// and so does the scheduler (frames from an external process) and one more reader (a
/// recorder, a live view). Each holds the newest 8 frames — a refresh dispatched from a frame
/// names it while up to 7 newer frames arrive — and iceoryx2 sizes the publisher's pool for
/// every subscriber's buffer and holds, so holding never starves the publisher: the oldest
/// held frame is released when a newer one is taken, and a command naming a frame that left
/// the window is answered with a typed `InputMissing`.
pub fn frames_sizing(stream_readers: usize) -> Sizing {
    Sizing { max_subscribers: stream_readers + 2, hold: 8, buffer: 8, history: 0 }
}

/// About how much of `/dev/shm` a stack's services take once its workers and a client are up
/// (bytes): each tool's input and output pools at their first size, the frames pool, and the
/// small services (commands, completions, health, events, connections) at ~256 KiB a tool —
/// all of it committed by [`ipc::commit_shared_memory`]. `up` checks for this much room before
/// it starts anything (iceoryx2 writes into a new segment as it creates it, and on a full
/// tmpfs that write is a SIGBUS, not an error). The reference stack: ~7 MiB measured for its
/// workers.
pub fn shm_estimate(stack: &LoadedStack) -> u64 {
    let sizing = stack_sizing(stack);
    let tensors =
        |t: &[TensorSpec]| t.iter().map(|o| o.shape.elements_with(1) as usize * o.dtype.size()).sum::<usize>();
    let sample = |bytes: usize| (bytes + 4096 + drivingagent_schemas::wire::HEADER_SIZE).next_power_of_two() as u64;
    let mut total = 0u64;
    let mut frame = 0usize;
    for p in &stack.profiles {
        let Some(m) = &p.value.model else { continue };
        total += ipc::pool_samples(sizing.settings(), 2) as u64 * sample(tensors(&m.outputs));
        total += ipc::pool_samples(input_sizing(sizing).settings(), 2) as u64 * sample(tensors(&m.inputs));
        total += 256 << 10;
        let stream = &stack.blueprint.value.stream_fields;
        frame = frame
            .max(m.inputs.iter().filter(|i| stream.contains(&i.field)).map(|i| tensors(std::slice::from_ref(i))).sum());
    }
    total + ipc::pool_samples(frames_sizing(stream_readers(stack)).settings(), 2) as u64 * sample(frame)
}

/// How many tools of a stack read at least one stream field (the frames service's readers).
pub fn stream_readers(stack: &LoadedStack) -> usize {
    (0..stack.profiles.len()).filter(|&i| reads_stream(stack, i)).count()
}

fn reads_stream(stack: &LoadedStack, tool_index: usize) -> bool {
    let stream = &stack.blueprint.value.stream_fields;
    stack.profiles[tool_index].value.model.as_ref().is_some_and(|m| m.inputs.iter().any(|i| stream.contains(&i.field)))
}

/// Sizing of a tool's input service (see [`stack_sizing`]).
pub fn input_sizing(stack_sizing: Sizing) -> Sizing {
    Sizing { history: 0, ..stack_sizing }
}

/// The sources a tool's inputs may come from: its own input service (written by the client),
/// the stack's frames service if it reads a stream field, and the output service of every
/// other tool producing a field it reads.
pub fn input_sources(stack: &LoadedStack, tool_index: usize) -> Vec<(u32, String)> {
    let names = Names::new(&stack.stack.value.name);
    let me = &stack.profiles[tool_index].value;
    let mut sources = vec![(SOURCE_CLIENT, names.input(&me.name))];
    if reads_stream(stack, tool_index) {
        sources.push((SOURCE_FRAMES, names.frames()));
    }
    let Some(model) = &me.model else { return sources };
    for (j, other) in stack.profiles.iter().enumerate() {
        if j == tool_index {
            continue;
        }
        let produces = other
            .value
            .model
            .as_ref()
            .is_some_and(|m| m.outputs.iter().any(|o| model.inputs.iter().any(|i| i.field == o.field)));
        if produces {
            sources.push((source_of_tool(j), names.output(&other.value.name)));
        }
    }
    sources
}

impl WorkerSpec {
    /// Load the stack file (no model inspection: a worker checks its own model when it loads
    /// it) and resolve `tool`'s spec; the error is the stack's diagnostics or the tool's
    /// problem, as text.
    pub fn load(stack_path: &std::path::Path, tool: &str) -> Result<WorkerSpec, String> {
        let stack = drivingagent_schemas::load_stack(stack_path, None).map_err(|d| d.to_string())?;
        WorkerSpec::from_stack(&stack, tool).map_err(|e| e.to_string())
    }

    pub fn from_stack(stack: &LoadedStack, tool: &str) -> Result<WorkerSpec, WorkerError> {
        let index = stack
            .profiles
            .iter()
            .position(|p| p.value.name == tool)
            .ok_or_else(|| WorkerError::UnknownTool(tool.to_string()))?;
        let profile = &stack.profiles[index].value;
        let model = profile.model.as_ref().ok_or_else(|| WorkerError::Start {
            tool: tool.to_string(),
            message: "its profile names no model".into(),
        })?;
        Ok(WorkerSpec {
            stack: stack.stack.value.name.clone(),
            tool: tool.to_string(),
            model_path: stack.model_path(index).expect("model checked above"),
            inputs: model.inputs.clone(),
            outputs: model.outputs.clone(),
            settings: stack.stack.value.tools[index].worker.clone(),
            latency_ms: stack.latency.value.latency_ms(tool),
            sources: input_sources(stack, index),
            sizing: stack_sizing(stack),
            frames_sizing: frames_sizing(stream_readers(stack)),
        })
    }
}

/// Pin the calling process to `cores` (no-op when empty).
pub fn pin_to_cores(cores: &[usize]) -> Result<(), String> {
    if cores.is_empty() {
        return Ok(());
    }
    // SAFETY: cpu_set_t is plain data; CPU_SET only writes inside it; sched_setaffinity reads it.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        for &c in cores {
            libc::CPU_SET(c, &mut set);
        }
        if libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) != 0 {
            return Err(format!("cannot pin to cores {cores:?}: {}", std::io::Error::last_os_error()));
        }
    }
    Ok(())
}

/// The machine's online cores. Not `std::thread::available_parallelism`, which counts only the
/// cores this thread may run on: once [`pin_to_cores`] put it on one core, that reads 1, and
/// anything that spreads workers by it puts them all beside the pinned thread.
pub fn online_cores() -> usize {
    // SAFETY: sysconf has no preconditions and reads a system value.
    let n = unsafe { libc::sysconf(libc::_SC_NPROCESSORS_ONLN) };
    if n >= 1 { n as usize } else { 1 }
}

fn describe(dtype: DType, dims: &[u64]) -> String {
    format!("{dtype} {}", drivingagent_schemas::Shape::fixed(dims))
}

/// One output tensor as an [`Engine`] hands it over: dtype, dims (the first `rank` of them),
/// rank, bytes.
pub type OutTensor<'o> = (DType, [u64; MAX_RANK], usize, &'o [u8]);

/// One output an engine writes in place: dtype, dims, the bytes in the output sample.
pub type InPlace<'d, 'b> = (DType, &'d [u64], &'b mut [u8]);

/// Called by an [`Engine`] with a call's outputs (the profile's order): checks them against
/// the profile, pads, publishes the output sample; returns its sequence.
pub type Publish<'p> = dyn FnMut(&[OutTensor<'_>]) -> Result<u64, Failure> + 'p;

/// What computes a tool's outputs from its inputs: ONNX Runtime in the worker's own process
/// ([`OrtEngine`]), or the tool on another host behind a bridge (crate `drivingagent-bridge`).
/// The worker around it is the same either way: the services, the input checks against the
/// profile, the output checks, padding, health and heartbeats.
pub trait Engine {
    /// One call: `inputs` in the profile's order, already checked against it (dtype, shape,
    /// symbols); hand the outputs, in the profile's order, to `publish` and return what it
    /// returns. Must not allocate on a local engine's path (`tests/worker_alloc.rs`).
    fn run(&mut self, inputs: &[DirectInput<'_>], publish: &mut Publish<'_>) -> Result<u64, Failure>;
    /// Whether [`Engine::run_in_place`] can write a call's outputs straight into the output
    /// sample (ONNX Runtime in this process can; a bridge's outputs arrive over the network).
    fn in_place(&self) -> bool {
        false
    }
    /// One call whose outputs are written straight into `outputs` (the profile's order, each
    /// the exact size the profile's shape gives it with this call's symbols bound): no output
    /// is copied. Called only when [`Engine::in_place`]; on an `Err` that is not fatal the
    /// worker runs the call again through [`Engine::run`], whose checks name what the model
    /// really produced.
    fn run_in_place(&mut self, inputs: &[DirectInput<'_>], outputs: &mut [InPlace<'_, '_>]) -> Result<(), Failure> {
        let _ = (inputs, outputs);
        Err(fail(Status::ModelError, "this engine cannot write its outputs in place".into()))
    }
    /// Between calls, at each heartbeat: `Err` when the engine can no longer serve (the
    /// worker then ends with [`WorkerError::EngineGone`] and its supervisor restarts it).
    fn check(&mut self) -> Result<(), String> {
        Ok(())
    }
}

/// The local engine: the tool's ONNX model in ONNX Runtime, its inputs read in place.
pub struct OrtEngine {
    model: OrtModel,
    /// For the model's k-th input (ONNX Runtime's order), the index of the command's input
    /// (the profile's order).
    model_order: Vec<usize>,
    /// For the profile's k-th output, its index among the model's outputs.
    output_order: Vec<usize>,
    /// For the model's k-th output, its index among the profile's (when the profile declares
    /// every output of the model; otherwise the outputs are not written in place).
    profile_order: Option<Vec<usize>>,
    output_names: Vec<String>,
}

impl OrtEngine {
    /// Load the spec's model and check its real inputs and outputs against the profile; the
    /// error says what disagrees. Returns the engine and its load time (ms).
    pub fn start(spec: &WorkerSpec) -> Result<(OrtEngine, f64), String> {
        let t0 = Instant::now();
        let model =
            OrtModel::load(&spec.model_path, spec.settings.intra_threads as usize).map_err(|e| e.to_string())?;
        let load_ms = t0.elapsed().as_secs_f64() * 1e3;
        let sig = model.signature();
        let mut problems = compare_signature("input", &spec.inputs, &sig.inputs);
        problems.extend(compare_signature("output", &spec.outputs, &sig.outputs));
        if !problems.is_empty() {
            return Err(format!("the profile does not match `{}`: {}", spec.model_path.display(), problems.join("; ")));
        }
        // ONNX Runtime takes inputs in the model's order; commands give them in the profile's.
        let model_order: Vec<usize> = model
            .session
            .inputs()
            .iter()
            .map(|m| spec.inputs.iter().position(|s| s.name == m.name()).expect("checked against the profile above"))
            .collect();
        let output_order: Vec<usize> = spec
            .outputs
            .iter()
            .map(|o| model.output_names().iter().position(|m| *m == o.name).expect("checked against the profile above"))
            .collect();
        let output_names = spec.outputs.iter().map(|o| o.name.clone()).collect();
        let profile_order = (model.output_names().len() == spec.outputs.len()).then(|| {
            (0..spec.outputs.len())
                .map(|m| output_order.iter().position(|&k| k == m).expect("a permutation: checked above"))
                .collect()
        });
        Ok((OrtEngine { model, model_order, output_order, profile_order, output_names }, load_ms))
    }
}

impl OrtEngine {
    /// The call's inputs (the profile's order) in the model's, on the stack.
    fn in_model_order<'a>(&self, inputs: &[DirectInput<'a>]) -> [DirectInput<'a>; MAX_INPUTS] {
        let empty: DirectInput<'_> = (DType::F32, &[], &[]);
        let mut ordered = [empty; MAX_INPUTS];
        for (k, &i) in self.model_order.iter().enumerate() {
            ordered[k] = inputs[i];
        }
        ordered
    }
}

impl Engine for OrtEngine {
    fn run(&mut self, inputs: &[DirectInput<'_>], publish: &mut Publish<'_>) -> Result<u64, Failure> {
        let ordered = self.in_model_order(inputs);
        let outputs = self
            .model
            .run_direct(&ordered[..self.model_order.len()])
            .map_err(|e| fail(Status::ModelError, e.to_string()))?;
        let mut results: Outputs<'_> = SmallVec::new();
        for (name, &k) in self.output_names.iter().zip(&self.output_order) {
            let t = outputs.tensor(k).map_err(|e| fail(Status::ModelError, format!("output `{name}`: {e}")))?;
            results.push(t);
        }
        publish(&results)
    }

    fn in_place(&self) -> bool {
        self.profile_order.is_some()
    }

    fn run_in_place(&mut self, inputs: &[DirectInput<'_>], outputs: &mut [InPlace<'_, '_>]) -> Result<(), Failure> {
        let ordered = self.in_model_order(inputs);
        let order = self.profile_order.as_ref().ok_or_else(|| fail(Status::ModelError, "not in place".into()))?;
        let mut model_outputs: SmallVec<[InPlace<'_, '_>; MAX_TENSORS]> = SmallVec::new();
        for &k in order {
            let (dtype, dims, bytes) = &mut outputs[k];
            model_outputs.push((*dtype, *dims, std::mem::take(bytes)));
        }
        self.model
            .run_in_place(&ordered[..self.model_order.len()], &mut model_outputs)
            .map_err(|e| fail(Status::ModelError, e.to_string()))
    }
}

/// The dims the profile gives each output once the call's symbols are bound (`bound`), into
/// `dims`; `false` when a dimension is a symbol no input bound (the model then allocates its
/// outputs, and they are copied into the sample).
fn outputs_fixed_by(outputs: &[TensorSpec], bound: &[(&str, u64)], dims: &mut [[u64; MAX_RANK]; MAX_TENSORS]) -> bool {
    if outputs.len() > MAX_TENSORS {
        return false;
    }
    for (spec, d) in outputs.iter().zip(dims.iter_mut()) {
        if spec.shape.0.len() > MAX_RANK {
            return false;
        }
        for (dim, out) in spec.shape.0.iter().zip(d.iter_mut()) {
            *out = match dim {
                Dim::Fixed(n) => *n,
                Dim::Symbol(s) => match bound.iter().find(|(name, _)| name == s) {
                    Some(&(_, n)) => n,
                    None => return false,
                },
            };
        }
    }
    true
}

/// A worker's serving state, after start-up succeeded.
struct Serving<'s, E> {
    spec: &'s WorkerSpec,
    engine: E,
    out: TensorPublisher,
    subs: Vec<(u32, TensorSubscriber)>,
    /// Symbol bindings of the current call (capacity reserved: no allocation per call).
    bindings: Vec<(&'s str, u64)>,
}

/// (dtype, dims, rank, bytes) of each output, on the stack.
type Outputs<'o> = SmallVec<[OutTensor<'o>; MAX_TENSORS]>;

/// How long a worker waits for a named input sample that is newer than any it holds (still
/// being delivered) before answering `InputMissing`: it spins for `DELIVERY_SPIN`, then
/// yields the core between looks — the producer still inside its send may share this core
/// (a worker spinning on it kept the producer from finishing: a 2 ms spin-only grace lost
/// one frame in ~1000 when both were pinned to one core). The call's own deadline bounds it.
const DELIVERY_GRACE: Duration = Duration::from_millis(20);
const DELIVERY_SPIN: Duration = Duration::from_micros(100);
/// How far past the newest held sample a named sequence may still be in delivery.
const MAX_AHEAD: u64 = 16;

/// Why a call failed: the status and message the worker answers it with (a [`Completion`]).
#[derive(Debug)]
pub struct Failure {
    pub status: Status,
    pub message: String,
    /// The engine is gone (a bridge's remote vanished mid-call): the worker does not answer
    /// the call but ends ([`WorkerError::EngineGone`]), so its client hears from the
    /// supervisor that the process ended (`CallError::WorkerGone`), as for a crashed worker.
    pub fatal: bool,
}

/// A [`Failure`] that answers the call.
pub fn fail(status: Status, message: String) -> Failure {
    Failure { status, message, fatal: false }
}

impl<E: Engine> Serving<'_, E> {
    /// Run one command and publish its outputs. `pad_to`: hold the outputs back until this
    /// long after `started` (latency padding). Returns the output sample's sequence.
    fn run(&mut self, cmd: &Command, started: Instant, pad_to: Option<Duration>) -> Result<u64, Failure> {
        for (_, sub) in &mut self.subs {
            if let Err(e) = sub.drain() {
                tracing::warn!(tool = %self.spec.tool, "worker: draining an input service: {e}");
            }
        }
        let n = cmd.input_count as usize;
        // A named sample newer than every sample held is still being delivered: the producer's
        // send puts it into its subscribers' queues one after another, and the client (first in
        // line) may have named it before it reached ours. Wait for it, briefly; a sample older
        // than the window has left it and is a typed InputMissing below.
        // Only a sample that can be in flight is waited for: at most `MAX_AHEAD` past the newest
        // held (a client names at most its in-flight calls ahead; the frames service buffers
        // 8), so a forged command naming a far-future sequence costs no grace period.
        for r in cmd.inputs.iter().take(n.min(MAX_INPUTS)) {
            let Some((_, sub)) = self.subs.iter_mut().find(|(s, _)| *s == r.source) else { continue };
            let in_flight = |sub: &TensorSubscriber| {
                sub.find(r.sequence).is_none()
                    && sub.held_sequences().all(|s| s < r.sequence)
                    && sub.latest().is_none_or(|l| r.sequence - l.sequence() <= MAX_AHEAD)
            };
            let t0 = Instant::now();
            while in_flight(sub) && t0.elapsed() < DELIVERY_GRACE {
                ipc::pause(t0.elapsed(), DELIVERY_SPIN);
                let _ = sub.drain();
            }
        }
        if n != self.spec.inputs.len() || n > MAX_INPUTS {
            return Err(fail(
                Status::BadCommand,
                format!("the model takes {} input(s), the command gives {n}", self.spec.inputs.len()),
            ));
        }
        self.bindings.clear();
        // ORT's share of the call: input views, the run, output extraction. Nothing here
        // allocates on our side after warm-up (fixed arrays and reserved vectors; the test
        // `worker_alloc` counts); what ONNX Runtime and its Rust wrapper allocate inside
        // `Session::run` is theirs (see that test for the number).
        let t0 = Instant::now();
        let empty: DirectInput<'_> = (DType::F32, &[], &[]);
        let mut given = [empty; MAX_INPUTS];
        for (i, spec) in self.spec.inputs.iter().enumerate() {
            let r = cmd.inputs[i];
            let Some((_, sub)) = self.subs.iter().find(|(s, _)| *s == r.source) else {
                return Err(fail(
                    Status::BadCommand,
                    format!("input `{}`: source {} is not an input of this tool", spec.name, r.source),
                ));
            };
            let Some(sample) = sub.find(r.sequence) else {
                let held: Vec<u64> = sub.held_sequences().collect();
                return Err(fail(
                    Status::InputMissing,
                    format!(
                        "input `{}`: sample {} is not held (held: {held:?}, hold window {})",
                        spec.name,
                        r.sequence,
                        sub.hold()
                    ),
                ));
            };
            let (view, bytes) = sample
                .tensor(r.tensor as usize)
                .map_err(|e| fail(Status::BadCommand, format!("input `{}`: {e}", spec.name)))?;
            if view.dtype != spec.dtype {
                return Err(fail(
                    Status::ShapeRejected,
                    format!(
                        "input `{}`: expected {} {}, given {}",
                        spec.name,
                        spec.dtype,
                        spec.shape,
                        describe(view.dtype, view.dims)
                    ),
                ));
            }
            if let Err(why) = accepts_with(&spec.shape.0, view.dims, &mut self.bindings) {
                return Err(fail(
                    Status::ShapeRejected,
                    format!(
                        "input `{}`: expected {} {}, given {}: {why}",
                        spec.name,
                        spec.dtype,
                        spec.shape,
                        describe(view.dtype, view.dims)
                    ),
                ));
            }
            given[i] = (view.dtype, view.dims, bytes);
        }
        // Latency padding: hold the outputs back until `pad_to` after `started`.
        let pad = || -> u32 {
            let Some(target) = pad_to else { return 0 };
            if let Some(rest) = target.checked_sub(started.elapsed()) {
                std::thread::sleep(rest);
            }
            FLAG_PADDED
        };
        let meta = |compute_ns: u64, flags: u32| SampleMeta {
            kind: WireKind::Response,
            request_id: cmd.request_id,
            frame_id: cmd.frame_id,
            event_time_ns: cmd.event_time_ns,
            compute_ns,
            started: Some(started),
            flags,
        };
        // When the profile fixes every output's shape given this call's symbols, ONNX Runtime
        // writes the outputs straight into the loaned output sample: no output copy.
        let mut dims = [[0u64; MAX_RANK]; MAX_TENSORS];
        if self.engine.in_place() && outputs_fixed_by(&self.spec.outputs, &self.bindings, &mut dims) {
            let mut shapes: [(DType, &[u64]); MAX_TENSORS] = [(DType::F32, &[]); MAX_TENSORS];
            for ((s, o), d) in shapes.iter_mut().zip(&self.spec.outputs).zip(&dims) {
                *s = (o.dtype, &d[..o.shape.0.len()]);
            }
            let shapes = &shapes[..self.spec.outputs.len()];
            let engine = &mut self.engine;
            let sent = self.out.publish_in_place(shapes, |parts| -> Result<SampleMeta, Failure> {
                let mut outputs: SmallVec<[InPlace<'_, '_>; MAX_TENSORS]> = SmallVec::new();
                for (&(dtype, dims), part) in shapes.iter().zip(parts.iter_mut()) {
                    outputs.push((dtype, dims, std::mem::take(part)));
                }
                engine.run_in_place(&given[..n], &mut outputs)?;
                let compute_ns = t0.elapsed().as_nanos() as u64;
                Ok(meta(compute_ns, pad()))
            });
            match sent {
                Err(e) => return Err(fail(Status::OutputExhausted, e.to_string())),
                Ok(Ok(sequence)) => return Ok(sequence),
                Ok(Err(f)) if f.fatal => return Err(f),
                // The model's outputs are not what the profile says, or the model failed: run
                // the call again with ONNX Runtime allocating the outputs, so the checks below
                // name what it really produced (an error path; nothing was sent).
                Ok(Err(_)) => {}
            }
        }
        let (spec, out) = (self.spec, &mut self.out);
        let mut publish = |results: &[OutTensor<'_>]| -> Result<u64, Failure> {
            if results.len() != spec.outputs.len() {
                return Err(fail(
                    Status::ModelError,
                    format!("{} output(s) came back, the profile declares {}", results.len(), spec.outputs.len()),
                ));
            }
            for (spec, &(dtype, dims, rank, _)) in spec.outputs.iter().zip(results) {
                if dtype != spec.dtype {
                    return Err(fail(
                        Status::ModelError,
                        format!("output `{}` is {dtype} but the profile says {}", spec.name, spec.dtype),
                    ));
                }
                if let Err(why) = spec.shape.accepts(&dims[..rank]) {
                    return Err(fail(
                        Status::ModelError,
                        format!(
                            "output `{}` is {} but the profile says {} {}: {why}",
                            spec.name,
                            describe(spec.dtype, &dims[..rank]),
                            spec.dtype,
                            spec.shape
                        ),
                    ));
                }
            }
            let compute_ns = t0.elapsed().as_nanos() as u64;
            let flags = pad();
            let mut shapes: [(DType, &[u64]); MAX_TENSORS] = [(DType::F32, &[]); MAX_TENSORS];
            for (s, (d, dims, rank, _)) in shapes.iter_mut().zip(results) {
                *s = (*d, &dims[..*rank]);
            }
            let shapes = &shapes[..results.len()];
            // The output-side copy (see the module doc): the engine's buffer -> the loaned
            // sample. The sample's header is the completion: request id, status 0, timings.
            out.publish(meta(compute_ns, flags), shapes, |i, dst| dst.copy_from_slice(results[i].3))
                .map_err(|e| fail(Status::OutputExhausted, e.to_string()))
        };
        self.engine.run(&given[..n], &mut publish)
    }
}

/// Check dims against a shape, binding symbols consistently across all inputs of one call
/// (`bound`: the symbols bound so far by the call's earlier inputs).
pub fn accepts_with<'s>(shape: &'s [Dim], dims: &[u64], bound: &mut Vec<(&'s str, u64)>) -> Result<(), String> {
    if shape.len() != dims.len() {
        return Err(format!("rank {} given, rank {} expected", dims.len(), shape.len()));
    }
    for (i, (d, &n)) in shape.iter().zip(dims).enumerate() {
        match d {
            Dim::Fixed(m) if *m != n => return Err(format!("dimension {i} is {n}, expected {m}")),
            Dim::Symbol(s) => match bound.iter().find(|(name, _)| name == s) {
                Some((_, prev)) if *prev != n => {
                    return Err(format!("dimension {i} is {n} but `{s}` is {prev} in another input"));
                }
                Some(_) => {}
                None => bound.push((s.as_str(), n)),
            },
            _ => {}
        }
    }
    Ok(())
}

/// Serve until `stop` is set or a Stop command arrives. Publishes its health (Starting, Ready
/// with the measured model load time, or Failed with the reason) on the tool's health service.
pub fn serve(spec: &WorkerSpec, stop: &AtomicBool) -> Result<(), WorkerError> {
    serve_with(spec, stop, |spec, _| OrtEngine::start(spec))
}

/// [`serve`] with the engine `start` brings up (after the process is pinned, before any tensor
/// service is opened): it returns the engine and how long it took to be ready (ms, reported
/// as the health's load time), or the message of a failed start. It may wait (a bridge waits
/// for its remote) and should give up once `stop` is set.
pub fn serve_with<E: Engine>(
    spec: &WorkerSpec,
    stop: &AtomicBool,
    start: impl FnOnce(&WorkerSpec, &AtomicBool) -> Result<(E, f64), String>,
) -> Result<(), WorkerError> {
    let names = Names::new(&spec.stack);
    let node = ipc::node(&format!("da-{}-{}", spec.stack, spec.tool))?;
    let health_pub = MsgPublisher::<Health>::open(&node, &names.health(&spec.tool), 4, 1)?;
    // State changes wake the supervisor and the client (which reads a ready tool's reports
    // only after such a wake-up); heartbeats wake neither (the supervisor reads them when it
    // checks for a hang, from their time stamps).
    let supervisor = ipc::notifier(&node, &names.supervisor_wake())?;
    let reports = ipc::notifier(&node, &names.client_reports())?;
    // The supervisor's report generation (made before it spawned this worker; none without a
    // supervisor): bumped with each state change, so that the client's look is an atomic load.
    let generation = ReportGeneration::open(&spec.stack).unwrap_or_else(|e| {
        tracing::warn!(tool = %spec.tool, "worker: the stack's report generation: {e}; clients look on the event");
        None
    });
    let changed = || {
        if let Some(g) = &generation {
            g.bump();
        }
        let _ = reports.notify();
    };
    let announce = |health: &mut Health| -> Result<(), WorkerError> {
        health.stamp();
        health_pub.send(health)?;
        let _ = supervisor.notify();
        changed();
        Ok(())
    };
    // Commit the segments before the first write to them (see `ipc::ShmCommit`).
    ipc::commit_shared_memory()?;
    let pid = std::process::id();
    let mut health = Health::new(pid, WorkerState::Starting);
    announce(&mut health)?;
    let start_failed = |health: &mut Health, message: String| -> WorkerError {
        health.state = WorkerState::Failed as u32;
        health.set_message(&message);
        let _ = announce(health);
        WorkerError::Start { tool: spec.tool.clone(), message }
    };

    if let Err(e) = pin_to_cores(&spec.settings.cpu_pin) {
        return Err(start_failed(&mut health, e));
    }
    let (engine, load_ms) = match start(spec, stop) {
        Ok(e) => e,
        Err(message) => return Err(start_failed(&mut health, message)),
    };

    let initial: usize = spec.outputs.iter().map(|o| o.shape.elements_with(1) as usize * o.dtype.size()).sum();
    let out = TensorPublisher::open(&node, &names.output(&spec.tool), spec.sizing, initial + 4096)?
        .with_limit(spec.settings.sample_limit(initial + 4096));
    let mut subs = Vec::new();
    for (source, name) in &spec.sources {
        let sizing = match *source {
            SOURCE_CLIENT => input_sizing(spec.sizing),
            SOURCE_FRAMES => spec.frames_sizing,
            _ => spec.sizing,
        };
        subs.push((*source, TensorSubscriber::open(&node, name, sizing)?));
    }
    let cmd_sub = MsgSubscriber::<Command>::open(&node, &names.command(&spec.tool), 16, 0)?;
    let done_pub = MsgPublisher::<Completion>::open(&node, &names.completion(&spec.tool), 16, 0)?;
    let wake = ipc::listener(&node, &names.worker_wake(&spec.tool))?;
    let client_wake = ipc::notifier(&node, &names.client_wake())?;

    let symbols = spec.inputs.iter().flat_map(|s| &s.shape.0).filter(|d| matches!(d, Dim::Symbol(_))).count();
    let mut serving = Serving { spec, engine, out, subs, bindings: Vec::with_capacity(symbols) };
    // Every segment mapped so far, committed (see `ipc::ShmCommit`); connections made later
    // are committed at the next heartbeat.
    if let Err(e) = ipc::commit_shared_memory() {
        return Err(start_failed(&mut health, e.to_string()));
    }
    health.state = WorkerState::Ready as u32;
    health.load_ms = load_ms;
    announce(&mut health)?;

    let spin = Duration::from_micros(spec.settings.spin_us as u64);
    let beat = Duration::from_millis(spec.settings.heartbeat_ms.max(1) as u64);
    let mut last_beat = Instant::now();
    let mut queue: std::collections::VecDeque<Command> = std::collections::VecDeque::new();
    // Commands published before our listener existed woke nobody: the first wait drains them.
    while !stop.load(Ordering::Relaxed) {
        let timeout = beat.saturating_sub(last_beat.elapsed());
        ipc::wait_for(&wake, spin, timeout, || {
            while let Ok(Some(c)) = cmd_sub.try_recv() {
                queue.push_back(c);
            }
            !queue.is_empty()
        });
        health.malformed = cmd_sub.malformed().min(u32::MAX as u64) as u32;
        if last_beat.elapsed() >= beat {
            if let Err(e) = ipc::commit_shared_memory_if_mapped() {
                tracing::warn!(tool = %spec.tool, "worker: {e}");
                health.set_message(&e.to_string());
            }
            if let Err(message) = serving.engine.check() {
                health.set_message(&message);
                health.stamp();
                let _ = health_pub.send(&health);
                changed();
                return Err(WorkerError::EngineGone { tool: spec.tool.clone(), message });
            }
            health.beats += 1;
            health.stamp();
            health_pub.send(&health)?;
            last_beat = Instant::now();
        }
        while let Some(cmd) = queue.pop_front() {
            let started = Instant::now();
            match CommandKind::from_code(cmd.kind) {
                Some(CommandKind::Stop) => {
                    health.state = WorkerState::Stopped as u32;
                    announce(&mut health)?;
                    return Ok(());
                }
                Some(CommandKind::Run) => {}
                None => {
                    let mut done = Completion::zeroed();
                    done.request_id = cmd.request_id;
                    done.status = Status::BadCommand as u32;
                    done.set_message(&format!(
                        "command kind {} is not a kind ({} run, {} stop): not run",
                        cmd.kind,
                        CommandKind::Run as u32,
                        CommandKind::Stop as u32
                    ));
                    done.service_ns = started.elapsed().as_nanos() as u64;
                    done_pub.send(&done)?;
                    let _ = client_wake.notify();
                    continue;
                }
            }
            let pad_to = spec
                .settings
                .pad_to_latency_table
                .then_some(spec.latency_ms)
                .flatten()
                .map(|ms| Duration::from_secs_f64(ms / 1e3));
            health.calls += 1;
            // Success is announced by the output sample itself; only failures need a message.
            if let Err(f) = serving.run(&cmd, started, pad_to) {
                if f.fatal {
                    health.set_message(&f.message);
                    return Err(WorkerError::EngineGone { tool: spec.tool.clone(), message: f.message });
                }
                let mut done = Completion::zeroed();
                done.request_id = cmd.request_id;
                done.status = f.status as u32;
                done.set_message(&f.message);
                done.service_ns = started.elapsed().as_nanos() as u64;
                done_pub.send(&done)?;
            }
            let _ = client_wake.notify();
        }
        // The next reply's sample, loaned while there is nothing else to do.
        serving.out.prepare();
    }
    health.state = WorkerState::Stopped as u32;
    let _ = announce(&mut health);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(dims: &[&str]) -> TensorSpec {
        let dim = |d: &&str| d.parse().map_or_else(|_| Dim::Symbol(d.to_string()), Dim::Fixed);
        let shape = drivingagent_schemas::Shape(dims.iter().map(dim).collect());
        TensorSpec { name: "y".into(), field: "y".into(), dtype: DType::F32, shape }
    }

    /// An output's shape is fixed by the call when each dimension is a number or a symbol an
    /// input bound; one the inputs leave open sends the call the copying way.
    #[test]
    fn output_shapes_are_fixed_by_numbers_and_the_symbols_the_inputs_bound() {
        let mut dims = [[0u64; MAX_RANK]; MAX_TENSORS];
        let outputs = [spec(&["B", "16"]), spec(&["1", "N", "2"])];
        assert!(outputs_fixed_by(&outputs, &[("N", 5), ("B", 3)], &mut dims));
        assert_eq!((&dims[0][..2], &dims[1][..3]), (&[3u64, 16][..], &[1u64, 5, 2][..]));
        assert!(!outputs_fixed_by(&outputs, &[("B", 3)], &mut dims), "N is bound by no input");
        assert!(outputs_fixed_by(&[spec(&["1"])], &[], &mut dims));
        assert_eq!(dims[0][0], 1);
    }

    /// The machine's core count does not shrink when the asking thread is pinned to one core
    /// (the bench pins its scheduler thread to core 0 and then spreads workers by this count).
    #[test]
    fn online_cores_ignores_the_threads_own_pinning() {
        let unpinned = (online_cores(), crate::profile::machine());
        let pinned = std::thread::spawn(|| {
            pin_to_cores(&[0]).expect("core 0 is online");
            assert_eq!(std::thread::available_parallelism().map_or(1, |n| n.get()), 1, "the pin took");
            (online_cores(), crate::profile::machine())
        })
        .join()
        .unwrap();
        assert_eq!(pinned, unpinned);
        assert!(unpinned.0 >= 1);
    }
}
