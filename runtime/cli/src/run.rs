//! `drivingagent run <stack> --source …`: the scheduling agent over a stream, in theoretical
//! mode (tools in-process, charged the latency table) or kernel mode (the stack's workers,
//! measured). Glue between the world's streams and metrics and the scheduler: frames become
//! [`StreamFrame`]s by field name, control outputs are scored against the frame's ground truth.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use drivingagent_nn::OnnxInspector;
use drivingagent_scheduler::llm::{Llm, LlmSettings};
use drivingagent_scheduler::log::{FrameLog, FrameMetric, Summary};
use drivingagent_scheduler::policy::{AllOn, FixedRate, PlanPolicy, PolicyKind, PolicyStats, ZeroShot};
use drivingagent_scheduler::{
    Executor, FrameRecord, Graph, InProcess, Kernel, Scheduler, Settings, StreamFrame, oracle,
};
use drivingagent_schemas::{LatencyTable, LoadedStack, load, load_stack};
use drivingagent_world::Frame;
use drivingagent_world::frame::FUTURE_STEPS;
use drivingagent_world::metrics::score_frame;
use drivingagent_world::scene::Split;
use drivingagent_world::stream::{FrameSource, RecordedSource, WorldSource};

/// Where frames come from.
#[derive(Clone, Debug, PartialEq)]
pub enum Source {
    /// Scenes `scenes` of a world split.
    World {
        split: Split,
        scenes: std::ops::Range<usize>,
    },
    Recording(PathBuf),
    NuScenes(PathBuf),
    /// Frames published by another process on `da/<stack>/frames` (see the scheduler's `io`);
    /// the run ends at an end-of-stream sample or after `idle` without frames.
    Iceoryx {
        idle: Duration,
    },
}

impl Source {
    /// `world`, `world:val`, `world:val:0..10`, `recording:PATH`, `nuscenes:DIR`, `iceoryx`.
    pub fn parse(s: &str) -> Result<Source, String> {
        if s == "iceoryx" {
            return Ok(Source::Iceoryx { idle: Duration::from_secs(10) });
        }
        if let Some(p) = s.strip_prefix("recording:") {
            return Ok(Source::Recording(p.into()));
        }
        if let Some(p) = s.strip_prefix("nuscenes:") {
            return Ok(Source::NuScenes(p.into()));
        }
        let mut parts = s.split(':');
        if parts.next() != Some("world") {
            return Err(format!("unknown source `{s}` (world[:train|val[:A..B]], recording:PATH, nuscenes:DIR)"));
        }
        let split = match parts.next() {
            None | Some("val") => Split::Val,
            Some("train") => Split::Train,
            Some(o) => return Err(format!("unknown split `{o}` in source `{s}` (train or val)")),
        };
        let scenes = match parts.next() {
            None => 0..split.scenes(),
            Some(r) => {
                let (a, b) = r.split_once("..").ok_or_else(|| format!("scene range `{r}` is not A..B"))?;
                let a: usize = a.parse().map_err(|_| format!("scene range `{r}`: `{a}` is not a number"))?;
                let b: usize = b.parse().map_err(|_| format!("scene range `{r}`: `{b}` is not a number"))?;
                a..b
            }
        };
        Ok(Source::World { split, scenes })
    }

    pub fn open(&self) -> Result<Box<dyn FrameSource>, String> {
        Ok(match self {
            Source::World { split, scenes } => Box::new(WorldSource::new(*split, scenes.clone())),
            Source::Recording(p) => Box::new(RecordedSource::open(p).map_err(|e| e.to_string())?),
            Source::NuScenes(d) => {
                Box::new(drivingagent_world::nuscenes::NuScenesSource::open(d).map_err(|e| e.to_string())?)
            }
            Source::Iceoryx { .. } => return Err("an iceoryx source is not a world frame source".into()),
        })
    }
}

/// A source with no frames (the live iceoryx loop has run before the world loop).
struct Empty;

impl FrameSource for Empty {
    fn next_frame(&mut self) -> Result<Option<Frame>, drivingagent_world::stream::StreamError> {
        Ok(None)
    }
}

/// Fill a stream frame from a world frame, field by name.
pub fn to_stream(g: &Graph, f: &Frame, out: &mut StreamFrame) -> Result<(), String> {
    out.frame_id = f.index as u64;
    out.event_time_ns = f.event_time_ns;
    out.first_of_scene = f.index == 0;
    out.fields.resize_with(g.stream.len(), Vec::new);
    for (k, &field) in g.stream.iter().enumerate() {
        let info = &g.fields[field];
        let dst = &mut out.fields[k];
        dst.clear();
        match info.name.as_str() {
            "bev" => dst.extend_from_slice(&f.bev),
            "command" => {
                dst.extend_from_slice(&[0.0; 3]);
                dst[f.command.index()] = 1.0;
            }
            "speed" => dst.push(f.ego_speed),
            "instruction" => dst.extend(f.instruction.iter().map(|&t| t as f32)),
            "instruction_bow" => {
                dst.resize(drivingagent_stack::externals::BOW_LEN, 0.0);
                drivingagent_stack::externals::bag_of_words(&f.instruction, dst);
            }
            other => {
                return Err(format!(
                    "the stream has no field `{other}` (it has bev, command, speed, instruction, instruction_bow)"
                ));
            }
        }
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

/// VAD-protocol L2 and collision at 1/2/3 s of a control output (6 waypoints) on one frame.
pub fn metric(f: &Frame, control: &[f32]) -> Option<FrameMetric> {
    if control.len() < 2 * FUTURE_STEPS {
        return None;
    }
    let plan: Vec<(f64, f64)> = control.chunks(2).take(FUTURE_STEPS).map(|c| (c[0] as f64, c[1] as f64)).collect();
    let s = score_frame(&plan, &f.gt.ego_future, &f.gt.objects_future)?;
    let mut m = FrameMetric::default();
    for (h, steps) in [2usize, 4, 6].into_iter().enumerate() {
        m.l2[h] = s.l2[..steps].iter().sum::<f64>() / steps as f64;
        m.collision[h] = s.collision[..steps].iter().filter(|&&c| c).count() as f64 / steps as f64;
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
    pub mode: Mode,
    /// Charge this latency table instead of the stack's own.
    pub latency: Option<PathBuf>,
    /// Where to write frames.csv, timing.csv and summary.md.
    pub out: Option<PathBuf>,
    /// Pace the replay to event time (else as fast as possible).
    pub realtime: bool,
    pub llm: Option<LlmSettings>,
    /// Oracle window (frames).
    pub oracle_window: usize,
    pub max_frames: Option<usize>,
    /// Publish each frame's control output on `da/<stack>/control` (always with an iceoryx
    /// source).
    pub publish_control: bool,
}

impl RunOpts {
    pub fn new(stack: PathBuf, source: Source) -> RunOpts {
        RunOpts {
            stack,
            source,
            policy: None,
            fps: None,
            mode: Mode::Theoretical,
            latency: None,
            out: None,
            realtime: false,
            llm: None,
            oracle_window: 8,
            max_frames: None,
            publish_control: false,
        }
    }
}

pub struct RunReport {
    pub graph: Arc<Graph>,
    pub summary: Summary,
    pub policy: PolicyKind,
    pub policy_stats: PolicyStats,
    pub fps_requirement: f64,
    pub mode: Mode,
    /// Control-path wall latency (ns) and scheduler overhead (ns) per frame.
    pub control_path_ns: Vec<u64>,
    pub overhead_ns: Vec<u64>,
    pub elapsed: Duration,
    /// Input frames rejected (malformed), each reported on stderr.
    pub rejected_frames: u64,
}

pub fn make_policy(kind: PolicyKind, g: &Graph, llm: Option<&LlmSettings>) -> Result<Box<dyn PlanPolicy>, String> {
    Ok(match kind {
        PolicyKind::AllOn => Box::new(AllOn),
        PolicyKind::FixedRate => Box::new(FixedRate),
        PolicyKind::ZeroShot => Box::new(ZeroShot::default()),
        PolicyKind::Llm => {
            let s = llm.ok_or("policy `llm` needs an endpoint (--llm-endpoint http://HOST:PORT/v1)")?;
            Box::new(Llm::new(s.clone(), g.tools.iter().map(|t| t.name.clone()).collect()))
        }
        PolicyKind::Oracle => Box::new(AllOn), // replaced per window by the oracle's choice
    })
}

/// A running supervisor for kernel mode, stopped on drop.
pub struct Workers {
    child: std::process::Child,
}

impl Workers {
    /// Start `drivingagent up <stack>` (`exe` is the drivingagent executable). Readiness is
    /// the client's to wait for ([`drivingagent_runtime::Client::wait_ready`]).
    pub fn start(exe: &Path, stack: &Path) -> Result<Workers, String> {
        let child = std::process::Command::new(exe)
            .arg("up")
            .arg(stack)
            .stdout(std::process::Stdio::null())
            .spawn()
            .map_err(|e| format!("cannot start `{} up`: {e}", exe.display()))?;
        Ok(Workers { child })
    }
}

impl Drop for Workers {
    fn drop(&mut self) {
        // SAFETY: signalling our own child process.
        unsafe { libc::kill(self.child.id() as i32, libc::SIGTERM) };
        let _ = self.child.wait();
    }
}

pub fn load_latency(path: &Path) -> Result<LatencyTable, String> {
    load::<LatencyTable>(path).map(|l| l.value).map_err(|d| d.to_string())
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
    let policy_name = match opts.policy {
        Some(k) => k,
        None => PolicyKind::from_name(&stack.stack.value.scheduler.policy)?,
    };
    let policy = make_policy(policy_name, &g, opts.llm.as_ref())?;
    if policy_name == PolicyKind::Oracle && opts.mode != Mode::Theoretical {
        return Err("the oracle runs in theoretical mode only (it forks the scheduler's state)".into());
    }
    let live = matches!(opts.source, Source::Iceoryx { .. });
    if policy_name == PolicyKind::Oracle && live {
        return Err("the oracle needs ground truth: it cannot run on an iceoryx source".into());
    }
    let mut control_out = if opts.publish_control || live {
        Some(drivingagent_scheduler::io::ControlOutput::open(&g).map_err(|e| e.to_string())?)
    } else {
        None
    };
    let mut _workers = None;
    let mut exec: Box<dyn Executor> = match opts.mode {
        Mode::Theoretical => Box::new(InProcess::new(&stack, &g).map_err(|e| e.to_string())?),
        Mode::Kernel => {
            let exe = std::env::current_exe().map_err(|e| e.to_string())?;
            let exe = if exe.file_stem().is_some_and(|s| s == "drivingagent") {
                exe
            } else {
                exe.parent().map(|d| d.join("drivingagent")).ok_or("cannot find the drivingagent executable")?
            };
            _workers = Some(Workers::start(&exe, &opts.stack)?);
            let mut k = Kernel::connect(&stack, &g, Duration::from_micros(200)).map_err(|e| e.to_string())?;
            k.client.wait_ready(Duration::from_secs(60)).map_err(|e| e.to_string())?;
            Box::new(k)
        }
    };
    // The scheduler thread (this one) on its cores, apart from background workers.
    drivingagent_runtime::worker::pin_to_cores(&stack.stack.value.scheduler.cpu_pin)?;
    let mut sched = Scheduler::new(g.clone(), settings.clone(), policy);
    let mut log = match &opts.out {
        Some(dir) => {
            std::fs::create_dir_all(dir).map_err(|e| format!("cannot create `{}`: {e}", dir.display()))?;
            let open = |name: &str| -> Result<Box<dyn std::io::Write>, String> {
                let p = dir.join(name);
                let f = std::fs::File::create(&p).map_err(|e| format!("cannot write `{}`: {e}", p.display()))?;
                Ok(Box::new(std::io::BufWriter::new(f)))
            };
            Some(FrameLog::new(&g, open("frames.csv")?, open("timing.csv")?).map_err(|e| e.to_string())?)
        }
        None => None,
    };
    let mut summary = Summary::new(&g);
    let mut rec: FrameRecord = sched.record();
    let (mut control_path_ns, mut overhead_ns) = (Vec::new(), Vec::new());
    let t_start = Instant::now();
    let mut frames_done = 0usize;
    let window = if policy_name == PolicyKind::Oracle { opts.oracle_window.max(1) } else { 1 };
    let cands = if policy_name == PolicyKind::Oracle { oracle::candidates(&sched) } else { Vec::new() };
    let mut buf_frames: Vec<Frame> = Vec::with_capacity(window);
    let mut buf_stream: Vec<StreamFrame> = Vec::with_capacity(window);
    let mut pace: Option<(Instant, u64)> = None;
    let mut rejected_frames = 0;
    if let Source::Iceoryx { idle } = opts.source {
        let mut input = drivingagent_scheduler::io::FrameInput::open(&g).map_err(|e| e.to_string())?;
        eprintln!("waiting for frames on da/{}/frames (control outputs on da/{}/control)", g.stack, g.stack);
        let mut sf = StreamFrame::default();
        let mut last = Instant::now();
        loop {
            use drivingagent_scheduler::io::Received;
            match input.try_next(&g, &mut sf).map_err(|e| e.to_string())? {
                Some(Received::Frame) => {
                    // The workers read this very sample: name it, do not publish it again.
                    exec.frame_arrived_as(input.last_sequence);
                    sched.step(exec.as_mut(), &sf, &mut rec);
                    if let Some(c) = &mut control_out {
                        c.publish(&rec).map_err(|e| e.to_string())?;
                    }
                    summary.add(&rec, None);
                    control_path_ns.push(rec.control_path_ns);
                    overhead_ns.push(rec.overhead_ns);
                    if let Some(log) = &mut log {
                        log.write(&g, &rec, None).map_err(|e| e.to_string())?;
                    }
                    last = Instant::now();
                    frames_done += 1;
                    if opts.max_frames.is_some_and(|m| frames_done >= m) {
                        break;
                    }
                }
                Some(Received::End) => break,
                Some(Received::Rejected(why)) => {
                    rejected_frames += 1;
                    eprintln!("rejected input: {why}");
                }
                None if last.elapsed() > idle => break,
                None => std::thread::sleep(Duration::from_micros(100)),
            }
        }
    }
    let mut source: Box<dyn FrameSource> = if live { Box::new(Empty) } else { opts.source.open()? };
    'outer: loop {
        buf_frames.clear();
        while buf_frames.len() < window {
            if opts.max_frames.is_some_and(|m| frames_done + buf_frames.len() >= m) {
                break;
            }
            match source.next_frame().map_err(|e| e.to_string())? {
                Some(f) => buf_frames.push(f),
                None => break,
            }
        }
        if buf_frames.is_empty() {
            break 'outer;
        }
        buf_stream.resize_with(buf_frames.len(), StreamFrame::default);
        for (f, s) in buf_frames.iter().zip(buf_stream.iter_mut()) {
            to_stream(&g, f, s)?;
        }
        if policy_name == PolicyKind::Oracle {
            let frames = &buf_frames;
            let best = oracle::choose(
                &sched,
                exec.as_mut(),
                &buf_stream[..frames.len()],
                settings.fps_requirement,
                &cands,
                &mut |i, c| metric(&frames[i], c),
            );
            oracle::install(&mut sched, &cands[best], buf_stream[0].event_time_ns);
        }
        for (f, s) in buf_frames.iter().zip(&buf_stream) {
            if opts.realtime {
                // Pace to event time within a scene (a new scene restarts the clock).
                match pace {
                    Some((t0, e0)) if !s.first_of_scene => {
                        let due = t0 + Duration::from_nanos(s.event_time_ns.saturating_sub(e0));
                        if let Some(wait) = due.checked_duration_since(Instant::now()) {
                            std::thread::sleep(wait);
                        }
                    }
                    _ => pace = Some((Instant::now(), s.event_time_ns)),
                }
            }
            sched.step(exec.as_mut(), s, &mut rec);
            if let Some(c) = &mut control_out {
                c.publish(&rec).map_err(|e| e.to_string())?;
            }
            let m = metric(f, &rec.control);
            summary.add(&rec, m.as_ref());
            control_path_ns.push(rec.control_path_ns);
            overhead_ns.push(rec.overhead_ns);
            if let Some(log) = &mut log {
                log.write(&g, &rec, m.as_ref()).map_err(|e| e.to_string())?;
            }
            frames_done += 1;
        }
    }
    if let Some(log) = &mut log {
        log.flush().map_err(|e| e.to_string())?;
    }
    let report = RunReport {
        graph: g.clone(),
        policy_stats: sched.policy.stats(),
        summary,
        policy: policy_name,
        fps_requirement: settings.fps_requirement,
        mode: opts.mode,
        control_path_ns,
        overhead_ns,
        elapsed: t_start.elapsed(),
        rejected_frames,
    };
    if let Some(dir) = &opts.out {
        let p = dir.join("summary.md");
        std::fs::write(&p, summary_md(&report)).map_err(|e| format!("cannot write `{}`: {e}", p.display()))?;
    }
    Ok(report)
}

/// The run's summary: the paper's appendix table for this run, FPS and its stability, quality.
pub fn summary_md(r: &RunReport) -> String {
    let s = &r.summary;
    let g = &r.graph;
    let (l2, col) = s.open_loop();
    let mut md = format!(
        "Policy `{}`, require {} FPS, {} mode, latency table: {}.\n\n| tool | latency (ms) | invoked | reused | skipped | degraded |\n|---|---|---|---|---|---|\n",
        r.policy,
        r.fps_requirement,
        if r.mode == Mode::Theoretical { "theoretical" } else { "kernel" },
        g.latency_device
    );
    md += &s.tool_rows(g);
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
    md += &format!(
        "\nOpen loop (VAD protocol, {} frames with 6 future steps): L2 {:.3} / {:.3} / {:.3} m (avg {:.3}), collision {:.3} / {:.3} / {:.3} % (avg {:.3}) at 1 / 2 / 3 s.\n",
        s.metric_frames,
        l2[0],
        l2[1],
        l2[2],
        l2.iter().sum::<f64>() / 3.0,
        col[0],
        col[1],
        col[2],
        col.iter().sum::<f64>() / 3.0
    );
    md
}
