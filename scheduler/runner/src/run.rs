//! `drivingagent run <stack> --source …`: the scheduling agent over a stream, in theoretical
//! mode (tools in-process, charged the latency table) or kernel mode (the stack's workers,
//! measured). Glue between the world's streams and metrics and the scheduler: frames become
//! [`StreamFrame`]s field by field, control outputs are scored against the frame's ground
//! truth. The pieces, in the order a run uses them: `executor` (and the supervisor for
//! kernel mode), `live_loop` or `replay_loop` (which runs the oracle's windows), `Sinks`.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use drivingagent_nn::OnnxInspector;
use drivingagent_scheduler::llm::{Llm, LlmSettings};
use drivingagent_scheduler::log::{FrameLog, FrameMetric, Summary};
use drivingagent_scheduler::policy::{AllOn, FixedRate, PlanPolicy, PolicyKind, PolicyStats, ZeroShot};
use drivingagent_scheduler::trace::PhaseSplit;
use drivingagent_scheduler::{
    Executor, FrameRecord, Graph, InProcess, Kernel, PolicyCharge, Scheduler, Settings, StreamFrame, oracle,
};
use drivingagent_schemas::{LatencyTable, LoadedStack, load, load_stack};
use drivingagent_world::Frame;
use drivingagent_world::frame::FUTURE_STEPS;
use drivingagent_world::metrics::score_frame;
use drivingagent_world::stream::FrameSource;

use crate::source::Source;
use crate::workers::Workers;

/// Fill a stream frame from a world frame, each field as the stack declares it (the values
/// from [`drivingagent_stack::stream_field`], their count checked against the declared shape).
pub fn to_stream(g: &Graph, f: &Frame, out: &mut StreamFrame) -> Result<(), String> {
    out.frame_id = f.index as u64;
    out.event_time_ns = f.event_time_ns;
    out.first_of_scene = f.index == 0;
    out.set_field_count(g.stream.len());
    for (k, &field) in g.stream.iter().enumerate() {
        let info = &g.fields[field];
        let dst = out.field_mut(k);
        drivingagent_stack::stream_field(&info.name, f, dst).map_err(|e| e.to_string())?;
        if dst.len() != info.elements {
            return Err(format!(
                "stream field `{}`: the stack declares {:?} ({} values) but the source gives {} values",
                info.name,
                info.dims,
                info.elements,
                dst.len()
            ));
        }
    }
    Ok(())
}

/// The 6 waypoints (x, y) of a control output; `None` when it has fewer values.
pub fn waypoints(control: &[f32]) -> Option<Vec<(f64, f64)>> {
    (control.len() >= 2 * FUTURE_STEPS).then(|| drivingagent_stack::waypoints(&control[..2 * FUTURE_STEPS]))
}

/// VAD-protocol L2 and collision at 1/2/3 s of a control output (6 waypoints) on one frame,
/// collisions under VAD's own rule and under the exact one.
pub fn metric(f: &Frame, control: &[f32]) -> Option<FrameMetric> {
    let plan = waypoints(control)?;
    let s = score_frame(&plan, &f.gt.ego_future, &f.gt.objects_future)?;
    let mut m = FrameMetric::default();
    for (h, steps) in [2usize, 4, 6].into_iter().enumerate() {
        m.l2[h] = s.l2[..steps].iter().sum::<f64>() / steps as f64;
        m.collision[h] = s.collision[..steps].iter().filter(|&&c| c).count() as f64 / steps as f64;
        m.collision_exact[h] = s.collision_exact[..steps].iter().filter(|&&c| c).count() as f64 / steps as f64;
    }
    Some(m)
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    /// Tools in-process, charged the latency table; deterministic.
    Theoretical,
    /// Through the stack's workers (started here under a supervisor), measured.
    Kernel,
}

#[derive(Clone, Debug)]
pub struct RunOpts {
    pub stack: PathBuf,
    pub source: Source,
    /// Default: the stack file's.
    pub policy: Option<PolicyKind>,
    pub fps: Option<f64>,
    /// Charge each plan-policy decision this many ms of theoretical compute (default: its
    /// measured wall time; see [`PolicyCharge`]).
    pub policy_latency_ms: Option<f64>,
    /// Give periodic refreshes without a phase one ([`Settings::stagger_phases`]; default false).
    pub stagger_phases: bool,
    pub mode: Mode,
    /// Charge this latency table instead of the stack's own.
    pub latency: Option<PathBuf>,
    /// Where to write frames.csv, timing.csv and summary.md.
    pub out: Option<PathBuf>,
    /// Pace the replay to event time (else as fast as possible).
    pub realtime: bool,
    /// Pace the replay at this many frames a second of wall time instead (a sensor's rate;
    /// a frame that finishes late is followed at once, not by a burst to catch up).
    pub rate_hz: Option<f64>,
    /// Replay a world or recording source again from its start each time it ends (a soak
    /// run; each pass starts with a new scene). Ends at `max_frames` or a stop signal.
    pub repeat: bool,
    pub llm: Option<LlmSettings>,
    /// Oracle window (frames).
    pub oracle_window: usize,
    pub max_frames: Option<usize>,
    /// Publish each frame's control output on `da/<stack>/control` (always with an iceoryx
    /// source).
    pub publish_control: bool,
    /// Drive the world's ego with the control output (world sources only; see `closed`).
    pub closed_loop: bool,
    /// The learned policy's model (`policy.onnx` from `drivingagent train-policy`).
    pub policy_model: Option<PathBuf>,
    /// Run this fixed plan instead of a policy (the base planners alone, for reference).
    pub fixed_plan: Option<(&'static str, Vec<drivingagent_schemas::Action>)>,
    /// Write the run as a Chrome trace-event / Perfetto JSON file (see `trace`).
    pub trace: Option<PathBuf>,
    /// Publish a diagnostics snapshot on `da/<stack>/diagnostics` at this rate (0: off).
    pub diagnostics_hz: f64,
}

impl RunOpts {
    pub fn new(stack: PathBuf, source: Source) -> RunOpts {
        RunOpts {
            stack,
            source,
            policy: None,
            fps: None,
            policy_latency_ms: None,
            stagger_phases: false,
            mode: Mode::Theoretical,
            latency: None,
            out: None,
            realtime: false,
            rate_hz: None,
            repeat: false,
            llm: None,
            oracle_window: 8,
            max_frames: None,
            publish_control: false,
            closed_loop: false,
            policy_model: None,
            fixed_plan: None,
            trace: None,
            diagnostics_hz: crate::diag::DIAG_HZ,
        }
    }
}

pub struct RunReport {
    pub graph: Arc<Graph>,
    pub summary: Summary,
    pub policy: PolicyKind,
    pub policy_stats: PolicyStats,
    pub fps_requirement: f64,
    /// What each plan-policy decision was charged.
    pub policy_charge: PolicyCharge,
    pub mode: Mode,
    /// Control-path wall latency (ns) and scheduler overhead (ns) per frame.
    pub control_path_ns: Vec<u64>,
    pub overhead_ns: Vec<u64>,
    /// Per frame: whether it started a scene (`FrameRecord::first_of_scene`).
    pub scene_start: Vec<bool>,
    /// Each frame's overhead by phase of `Scheduler::step` (`FrameTrace::phase_overhead_ns`).
    pub phase_overhead_ns: Vec<PhaseSplit>,
    pub elapsed: Duration,
    /// Input frames rejected (malformed), each reported on stderr.
    pub rejected_frames: u64,
    /// Of the rejected: frames with a NaN or an infinity in a stream field.
    pub nonfinite_frames: u64,
    /// Input frames published but never taken (overwritten in the buffer: a burst).
    pub dropped_frames: u64,
    /// The closed-loop routes, when the run drove the world.
    pub closed: Option<crate::closed::ClosedLoopReport>,
    /// The run ended early on SIGINT / SIGTERM (everything up to then is logged).
    pub stopped: bool,
    /// Kernel mode: supervisors started again after one exited (see [`Workers::watch`]).
    pub supervisor_restarts: u32,
    /// Logs that stopped before the end (which file, at which frame, why).
    pub logs_stopped: Vec<String>,
    /// Per tool (graph order): calls that found no shared memory for a sample.
    pub exhausted: Vec<u64>,
}

/// The learned policy from its model file; whether it reads the FPS calculator's feedback is
/// taken from the `settings.ron` the trainer wrote beside it (default: yes).
pub fn learned_policy(model: &Path, g: &Graph) -> Result<Box<dyn PlanPolicy>, String> {
    let settings = model.with_file_name("settings.ron");
    let feedback = match std::fs::read_to_string(&settings) {
        Ok(text) => {
            ron::from_str::<drivingagent_learn::GrpoSettings>(&text)
                .map_err(|e| format!("`{}`: {e}", settings.display()))?
                .feedback
        }
        Err(_) => true,
    };
    Ok(Box::new(drivingagent_scheduler::learned::Learned::load(model, g, feedback)?))
}

/// The plan policy of `kind`; `llm` and `learned` need their endpoint and model.
pub fn make_policy(
    kind: PolicyKind,
    g: &Graph,
    llm: Option<&LlmSettings>,
    model: Option<&Path>,
) -> Result<Box<dyn PlanPolicy>, String> {
    Ok(match kind {
        PolicyKind::AllOn => Box::new(AllOn),
        PolicyKind::FixedRate => Box::new(FixedRate),
        PolicyKind::ZeroShot => Box::new(ZeroShot::default()),
        PolicyKind::Llm => {
            let s = llm.ok_or("policy `llm` needs an endpoint (--llm-endpoint http://HOST:PORT/v1)")?;
            Box::new(Llm::new(s.clone(), g.tools.iter().map(|t| t.name.clone()).collect()))
        }
        PolicyKind::Oracle => Box::new(AllOn), // replaced per window by the oracle's choice
        PolicyKind::Learned => {
            learned_policy(model.ok_or("policy `learned` needs its model (--policy-model DIR/policy.onnx)")?, g)?
        }
    })
}

pub fn load_latency(path: &Path) -> Result<LatencyTable, String> {
    load::<LatencyTable>(path).map(|l| l.value).map_err(|d| d.to_string())
}

/// A stop was asked for (SIGINT / SIGTERM, when the binary installed the handler): the loops
/// end after the frame in hand, and the run flushes its logs and writes its summary as usual.
pub fn stop_requested() -> bool {
    drivingagent_runtime::supervisor::stop_flag().load(std::sync::atomic::Ordering::SeqCst)
}

/// What every frame of a run goes through once the scheduler has stepped: the control
/// output published (when asked), the summary, the per-frame timings and the logs.
pub(crate) struct Sinks {
    control_out: Option<drivingagent_scheduler::io::ControlOutput>,
    log: Option<FrameLog>,
    summary: Summary,
    control_path_ns: Vec<u64>,
    overhead_ns: Vec<u64>,
    scene_start: Vec<bool>,
    phase_overhead_ns: Vec<PhaseSplit>,
    trace: Option<crate::trace::TraceWriter>,
    pub(crate) diag: Option<crate::diag::Diagnostics>,
    pub(crate) frames_done: usize,
    /// Kernel mode: the supervisor, watched once a frame (restarted if it exited).
    workers: Option<Workers>,
}

impl Sinks {
    /// One frame done: control output published, counted, logged, traced, and (at most every
    /// diagnostics period) a diagnostics snapshot published.
    pub(crate) fn frame(
        &mut self,
        g: &Graph,
        rec: &FrameRecord,
        m: Option<&FrameMetric>,
        sched: &Scheduler,
        exec: &mut dyn Executor,
    ) -> Result<(), String> {
        if let Some(c) = &mut self.control_out {
            c.publish(rec).map_err(|e| e.to_string())?;
        }
        self.summary.add(rec, m);
        self.control_path_ns.push(rec.control_path_ns);
        self.overhead_ns.push(rec.overhead_ns);
        self.scene_start.push(rec.first_of_scene);
        self.phase_overhead_ns.push(rec.trace.phase_overhead_ns(rec.overhead_ns));
        if let Some(log) = &mut self.log
            && let Err(why) = log.write(g, rec, m)
        {
            // A full disk or a removed folder stops that log, not the control path.
            eprintln!("warning: {why}; the run goes on (its summary will say so)");
        }
        if let Some(t) = &mut self.trace {
            t.frame(g, rec)?;
        }
        if let Some(d) = &mut self.diag {
            d.frame(g, rec, sched, exec, &self.summary, false)?;
        }
        if let Some(w) = &mut self.workers {
            w.watch()?;
        }
        self.frames_done += 1;
        Ok(())
    }
}

/// The executor a mode runs tools with; in kernel mode the supervisor (and through it the
/// workers) is started here and kept alive by the returned [`Workers`], and, unless the frames
/// arrive on it (`live`: an iceoryx source), the stack's frames service is opened before the
/// first frame (else that frame's control path would pay for it).
fn executor(
    mode: Mode,
    stack: &LoadedStack,
    stack_path: &Path,
    g: &Arc<Graph>,
    live: bool,
) -> Result<(Box<dyn Executor>, Option<Workers>), String> {
    Ok(match mode {
        Mode::Theoretical => (Box::new(InProcess::new(stack, g).map_err(|e| e.to_string())?), None),
        Mode::Kernel => {
            let workers = Workers::start(&Workers::drivingagent_exe()?, stack_path)?;
            let mut k = Kernel::connect(stack, g, Duration::from_micros(200)).map_err(|e| e.to_string())?;
            k.client.wait_ready(Duration::from_secs(60)).map_err(|e| e.to_string())?;
            if !live && let Err(e) = k.open_frames(g) {
                // Not fatal: each frame tries again, and until one opens it the frame is
                // written into each reader's own sample.
                eprintln!("warning: frames service: {e}; the run goes on with frames copied per reader");
            }
            (Box::new(k), Some(workers))
        }
    })
}

fn open_logs(g: &Graph, dir: &Path) -> Result<FrameLog, String> {
    std::fs::create_dir_all(dir).map_err(|e| format!("cannot create `{}`: {e}", dir.display()))?;
    let open = |name: &str| -> Result<Box<dyn std::io::Write>, String> {
        let p = dir.join(name);
        let f = std::fs::File::create(&p).map_err(|e| format!("cannot write `{}`: {e}", p.display()))?;
        Ok(Box::new(std::io::BufWriter::new(f)))
    };
    FrameLog::new(g, open("frames.csv")?, open("timing.csv")?).map_err(|e| e.to_string())
}

/// Run the scheduler over the source; writes the logs when `out` is set.
pub fn run(opts: &RunOpts) -> Result<RunReport, String> {
    let stack: LoadedStack = load_stack(&opts.stack, Some(&OnnxInspector)).map_err(|d| d.to_string())?;
    let latency = opts.latency.as_deref().map(load_latency).transpose()?;
    let g = Arc::new(Graph::new(&stack, latency.as_ref()).map_err(|e| e.to_string())?);
    let mut settings = Settings::from_stack(&stack.stack.value.scheduler);
    if let Some(f) = opts.fps {
        if !(f.is_finite() && f > 0.0) {
            return Err(format!("--fps must be > 0, got {f}"));
        }
        settings.fps_requirement = f;
    }
    if let Some(ms) = opts.policy_latency_ms {
        if !(ms.is_finite() && ms >= 0.0) {
            return Err(format!("--policy-latency-ms must be a finite number ≥ 0 (ms per decision), got {ms}"));
        }
        settings.policy_charge = PolicyCharge::Fixed(ms);
    }
    settings.stagger_phases = opts.stagger_phases;
    if let Some(hz) = opts.rate_hz
        && !(hz.is_finite() && hz > 0.0)
    {
        return Err(format!("--rate must be > 0 frames a second, got {hz}"));
    }
    if opts.repeat && matches!(opts.source, Source::Iceoryx { .. }) {
        return Err("--repeat replays a world or recording source; an iceoryx source is live".into());
    }
    let policy_name = match opts.policy {
        Some(k) => k,
        None => PolicyKind::from_name(&stack.stack.value.scheduler.policy)?,
    };
    let policy: Box<dyn PlanPolicy> = match &opts.fixed_plan {
        Some((label, actions)) => {
            if actions.len() != g.tools.len() {
                return Err(format!("the fixed plan has {} actions for {} tools", actions.len(), g.tools.len()));
            }
            Box::new(drivingagent_scheduler::policy::Fixed { actions: actions.clone(), label })
        }
        None => make_policy(policy_name, &g, opts.llm.as_ref(), opts.policy_model.as_deref())?,
    };
    if policy_name == PolicyKind::Oracle && opts.mode != Mode::Theoretical {
        return Err("the oracle runs in theoretical mode only (it forks the scheduler's state)".into());
    }
    let live = matches!(opts.source, Source::Iceoryx { .. });
    if policy_name == PolicyKind::Oracle && live {
        return Err("the oracle needs ground truth: it cannot run on an iceoryx source".into());
    }
    // One scheduler per stack: kernel mode takes the lock in its client; a theoretical run
    // that uses the stack's services (a live source, a control publisher) takes it here.
    let _lock = if opts.mode == Mode::Theoretical && (live || opts.publish_control) {
        Some(drivingagent_runtime::client::StackLock::acquire(&stack.stack.value.name).map_err(|e| e.to_string())?)
    } else {
        None
    };
    // A live run opens its control publisher last (in `live_loop`), after its frames
    // subscriber and every worker: a client takes "the control service has a publisher" as
    // "the runtime is taking frames".
    let control_out = if opts.publish_control && !live {
        Some(drivingagent_scheduler::io::ControlOutput::open(&g).map_err(|e| e.to_string())?)
    } else {
        None
    };
    let (mut exec, workers) = executor(opts.mode, &stack, &opts.stack, &g, live)?;
    // The scheduler thread (this one) on its cores, apart from background workers.
    drivingagent_runtime::worker::pin_to_cores(&stack.stack.value.scheduler.cpu_pin)?;
    let mut sched = Scheduler::new(g.clone(), settings.clone(), policy);
    let log = opts.out.as_deref().map(|dir| open_logs(&g, dir)).transpose()?;
    let mut sinks = Sinks {
        control_out,
        log,
        summary: Summary::new(&g),
        control_path_ns: Vec::new(),
        overhead_ns: Vec::new(),
        scene_start: Vec::new(),
        phase_overhead_ns: Vec::new(),
        trace: opts
            .trace
            .as_deref()
            .map(|p| {
                crate::trace::TraceWriter::create(
                    p,
                    &g,
                    if opts.mode == Mode::Kernel { "kernel" } else { "theoretical" },
                )
            })
            .transpose()?,
        diag: if opts.diagnostics_hz > 0.0 {
            let mode = if opts.mode == Mode::Kernel { "kernel" } else { "theoretical" };
            // Diagnostics serve a viewer; a run does not fail for want of them.
            match crate::diag::Diagnostics::open(&g, opts.diagnostics_hz, mode, policy_name.name()) {
                Ok(d) => Some(d),
                Err(e) => {
                    eprintln!("warning: no diagnostics service for this run: {e}");
                    None
                }
            }
        } else {
            None
        },
        frames_done: 0,
        workers,
    };
    let t_start = Instant::now();
    let mut rejected_frames = 0;
    let mut dropped_frames = 0;
    let mut nonfinite_frames = 0;
    let mut closed = None;
    let oracle_window =
        (policy_name == PolicyKind::Oracle && opts.fixed_plan.is_none()).then_some(opts.oracle_window.max(1));
    match &opts.source {
        source if opts.closed_loop => {
            let routes = source.routes().ok_or(
                "--closed-loop drives the world's ego: it needs a world source (world[:train|val[:A..B]], or a slice)",
            )?;
            closed = Some(crate::closed::closed_loop(
                &g,
                &mut sched,
                exec.as_mut(),
                &mut sinks,
                &routes,
                oracle_window,
                opts,
            )?);
        }
        Source::Iceoryx { idle } => {
            (rejected_frames, nonfinite_frames, dropped_frames) =
                live_loop(&g, &mut sched, exec.as_mut(), &mut sinks, *idle, opts.max_frames)?
        }
        source => loop {
            let before = sinks.frames_done;
            let mut frames = source.open()?;
            replay_loop(&g, &mut sched, exec.as_mut(), &mut sinks, frames.as_mut(), oracle_window, opts)?;
            let done = opts.max_frames.is_some_and(|m| sinks.frames_done >= m);
            if !opts.repeat || done || stop_requested() || sinks.frames_done == before {
                break;
            }
        },
    }
    if let Some(log) = &mut sinks.log
        && let Err(why) = log.flush()
    {
        eprintln!("warning: {why}");
    }
    let logs_stopped: Vec<String> =
        sinks.log.as_ref().map(|l| l.stopped.iter().flatten().cloned().collect()).unwrap_or_default();
    if let Some(t) = sinks.trace.take() {
        t.finish()?;
    }
    let report = RunReport {
        graph: g.clone(),
        policy_stats: sched.policy.stats(),
        summary: sinks.summary,
        policy: policy_name,
        fps_requirement: settings.fps_requirement,
        policy_charge: settings.policy_charge,
        mode: opts.mode,
        control_path_ns: sinks.control_path_ns,
        overhead_ns: sinks.overhead_ns,
        scene_start: sinks.scene_start,
        phase_overhead_ns: sinks.phase_overhead_ns,
        elapsed: t_start.elapsed(),
        rejected_frames,
        nonfinite_frames,
        dropped_frames,
        closed,
        stopped: stop_requested(),
        supervisor_restarts: sinks.workers.as_ref().map_or(0, |w| w.restarts),
        logs_stopped,
        exhausted: sched.state.bank.long.tools.iter().map(|r| r.exhausted).collect(),
    };
    if let Some(dir) = &opts.out {
        if let Some(c) = &report.closed {
            c.write(dir)?;
        }
        let p = dir.join("summary.md");
        std::fs::write(&p, summary_md(&report)).map_err(|e| format!("cannot write `{}`: {e}", p.display()))?;
    }
    Ok(report)
}

/// Frames published by another process on `da/<stack>/frames`, until an end-of-stream
/// sample, `idle` without a frame, or `max_frames`. No ground truth, so no metric. Returns
/// how many input frames were rejected (each reported on stderr), how many of those for a
/// non-finite value, and how many were dropped (overwritten before they were taken).
fn live_loop(
    g: &Graph,
    sched: &mut Scheduler,
    exec: &mut dyn Executor,
    sinks: &mut Sinks,
    idle: Duration,
    max_frames: Option<usize>,
) -> Result<(u64, u64, u64), String> {
    use drivingagent_scheduler::io::{FrameInput, Received};
    let mut input = FrameInput::open(g).map_err(|e| e.to_string())?;
    sinks.control_out = Some(drivingagent_scheduler::io::ControlOutput::open(g).map_err(|e| e.to_string())?);
    eprintln!("waiting for frames on da/{}/frames (control outputs on da/{}/control)", g.stack, g.stack);
    let mut rec = sched.record();
    let mut sf = StreamFrame::default();
    let mut last = Instant::now();
    let mut rejected = 0;
    loop {
        if stop_requested() {
            break;
        }
        match input.try_next(g, &mut sf).map_err(|e| e.to_string())? {
            Some(Received::Frame) => {
                // The workers read this very sample: name it, do not publish it again.
                exec.frame_arrived_as(input.last_sequence);
                sched.step(exec, &sf, &mut rec);
                if let Some(d) = &mut sinks.diag {
                    d.input = crate::diag::InputCounts { rejected, nonfinite: input.nonfinite, dropped: input.dropped };
                }
                sinks.frame(g, &rec, None, sched, exec)?;
                last = Instant::now();
                if max_frames.is_some_and(|m| sinks.frames_done >= m) {
                    break;
                }
            }
            Some(Received::End) => break,
            Some(Received::Rejected(why)) => {
                rejected += 1;
                eprintln!("rejected input: {why}");
            }
            None if last.elapsed() > idle => break,
            None => std::thread::sleep(Duration::from_micros(100)),
        }
    }
    Ok((rejected, input.nonfinite, input.dropped))
}

/// Frames of a world, recording or nuScenes source, scored against their ground truth. With
/// `oracle_window` the oracle first rolls every candidate plan out over each window of that
/// many frames (on forks of the scheduler) and installs the best before the window is run.
fn replay_loop(
    g: &Graph,
    sched: &mut Scheduler,
    exec: &mut dyn Executor,
    sinks: &mut Sinks,
    source: &mut dyn FrameSource,
    oracle_window: Option<usize>,
    opts: &RunOpts,
) -> Result<(), String> {
    let window = oracle_window.unwrap_or(1);
    let cands = if oracle_window.is_some() { oracle::candidates(sched) } else { Vec::new() };
    let fps_requirement = sched.settings.fps_requirement;
    let mut rec = sched.record();
    let mut buf_frames: Vec<Frame> = Vec::with_capacity(window);
    let mut buf_stream: Vec<StreamFrame> = Vec::with_capacity(window);
    let mut pace: Option<(Instant, u64)> = None;
    loop {
        buf_frames.clear();
        if stop_requested() {
            return Ok(());
        }
        while buf_frames.len() < window {
            if opts.max_frames.is_some_and(|m| sinks.frames_done + buf_frames.len() >= m) {
                break;
            }
            match source.next_frame().map_err(|e| e.to_string())? {
                Some(f) => buf_frames.push(f),
                None => break,
            }
        }
        if buf_frames.is_empty() {
            return Ok(());
        }
        buf_stream.resize_with(buf_frames.len(), StreamFrame::default);
        for (f, s) in buf_frames.iter().zip(buf_stream.iter_mut()) {
            to_stream(g, f, s)?;
        }
        if oracle_window.is_some() {
            let frames = &buf_frames;
            let best =
                oracle::choose(sched, exec, &buf_stream[..frames.len()], fps_requirement, &cands, &mut |i, c| {
                    metric(&frames[i], c)
                });
            oracle::install(sched, &cands[best], buf_stream[0].event_time_ns);
        }
        for (f, s) in buf_frames.iter().zip(&buf_stream) {
            if stop_requested() {
                return Ok(());
            }
            if let Some(hz) = opts.rate_hz {
                pace_at_rate(&mut pace, hz);
            } else if opts.realtime {
                pace_to_event_time(&mut pace, s);
            }
            // The frame arrives as a simulator's would: in a sample of the frames service.
            exec.publish_as_source(g, s);
            sched.step(exec, s, &mut rec);
            let m = metric(f, &rec.control);
            sinks.frame(g, &rec, m.as_ref(), sched, exec)?;
        }
    }
}

/// Sleep until the next frame is due at `hz` frames a second of wall time (`pace` holds the
/// last frame's due time in its first element); a late frame restarts the clock.
pub(crate) fn pace_at_rate(pace: &mut Option<(Instant, u64)>, hz: f64) {
    let now = Instant::now();
    let due = match *pace {
        Some((last, _)) => last + Duration::from_secs_f64(1.0 / hz),
        None => now,
    };
    match due.checked_duration_since(now) {
        Some(wait) => {
            std::thread::sleep(wait);
            *pace = Some((due, 0));
        }
        None => *pace = Some((now, 0)),
    }
}

/// Sleep until frame `s` is due in event time; a new scene restarts the clock.
pub(crate) fn pace_to_event_time(pace: &mut Option<(Instant, u64)>, s: &StreamFrame) {
    match *pace {
        Some((t0, e0)) if !s.first_of_scene => {
            let due = t0 + Duration::from_nanos(s.event_time_ns.saturating_sub(e0));
            if let Some(wait) = due.checked_duration_since(Instant::now()) {
                std::thread::sleep(wait);
            }
        }
        _ => *pace = Some((Instant::now(), s.event_time_ns)),
    }
}

/// The run's summary: the paper's appendix table for this run, FPS and its stability, quality.
pub fn summary_md(r: &RunReport) -> String {
    let s = &r.summary;
    let g = &r.graph;
    let (l2, col) = s.open_loop();
    let mut md = format!(
        "Policy `{}`, require {} FPS, {} mode, latency table: {}; each plan-policy decision charged {}.\n\n| tool | latency (ms) | invoked | reused | skipped | degraded |\n|---|---|---|---|---|---|\n",
        r.policy,
        r.fps_requirement,
        if r.mode == Mode::Theoretical { "theoretical" } else { "kernel" },
        g.latency_device,
        match r.policy_charge {
            PolicyCharge::Measured => format!(
                "its measured wall time (mean {:.3} ms over {} decisions)",
                s.policy_ms_per_call(),
                s.policy_calls
            ),
            PolicyCharge::Fixed(ms) => format!("a fixed {ms} ms (--policy-latency-ms)"),
        }
    );
    md += &s.tool_rows(g, r.policy.name());
    md += &format!(
        "\n| total frames | avg FPS | FPS error | σ/μ per frame | σ/μ per {}-frame window | policy calls | plans rejected | fallbacks | failures |\n|---|---|---|---|---|---|---|---|---|\n| {} | {:.3} | {:+.1} % | {:.3} | {:.3} | {} | {} | {} | {} |\n",
        drivingagent_scheduler::log::WINDOW,
        s.frames,
        s.avg_fps(),
        (s.avg_fps() / r.fps_requirement - 1.0) * 100.0,
        s.cv_per_frame(),
        s.cv_windowed(),
        s.policy_calls,
        s.plans_rejected,
        s.fallbacks,
        s.failures
    );
    let exact = s.collision_exact();
    if r.rejected_frames > 0 || r.dropped_frames > 0 {
        md += &format!(
            "\nInput: {} frame(s) rejected (each named on stderr{}), {} dropped (overwritten in the buffer before they were taken: published faster than the scheduler runs).\n",
            r.rejected_frames,
            if r.nonfinite_frames > 0 {
                format!("; {} for a non-finite value", r.nonfinite_frames)
            } else {
                String::new()
            },
            r.dropped_frames
        );
    }
    if s.nonfinite_controls > 0 {
        md += &format!(
            "\n{} frame(s) produced a non-finite control output; it was not published (the held fallback was).\n",
            s.nonfinite_controls
        );
    }
    for why in &r.logs_stopped {
        md += &format!(
            "\n**Incomplete log**: {why}; the run went on to the end (everything else here covers every frame).\n"
        );
    }
    let exhausted: Vec<String> = r
        .exhausted
        .iter()
        .enumerate()
        .filter(|&(_, &n)| n > 0)
        .map(|(t, n)| format!("`{}` {n}", g.tools[t].name))
        .collect();
    if !exhausted.is_empty() {
        md += &format!(
            "\nShared memory exhausted: {} call(s) found no memory for a sample (a service at its growth limit, or `/dev/shm` full; the first of each tool is named on stderr): {}. Those frames degraded; the run went on.\n",
            r.exhausted.iter().sum::<u64>(),
            exhausted.join(", ")
        );
    }
    if r.supervisor_restarts > 0 {
        md += &format!(
            "\nThe supervisor exited and was started again {} time(s) (each named on stderr); frames in between got the held fallback.\n",
            r.supervisor_restarts
        );
    }
    if r.stopped {
        md += &format!("\nStopped by SIGINT/SIGTERM after {} frame(s); everything up to there is logged.\n", s.frames);
    }
    if r.closed.is_none() && s.metric_frames == 0 {
        md += "\nOpen loop: n/a (no frame of this source has a ground-truth future to score against).\n";
    } else if r.closed.is_none() {
        md += &format!(
            "\nOpen loop (VAD protocol, {} frames with 6 future steps): L2 {:.3} / {:.3} / {:.3} m (avg {:.3}); collision, VAD's rule, {:.3} / {:.3} / {:.3} % (avg {:.3}); collision, exact rule, {:.3} / {:.3} / {:.3} % (avg {:.3}) at 1 / 2 / 3 s.\n",
            s.metric_frames,
            l2[0],
            l2[1],
            l2[2],
            l2.iter().sum::<f64>() / 3.0,
            col[0],
            col[1],
            col[2],
            col.iter().sum::<f64>() / 3.0,
            exact[0],
            exact[1],
            exact[2],
            exact.iter().sum::<f64>() / 3.0
        );
    }
    if let Some(c) = &r.closed {
        md += &c.md();
    }
    md
}
