//! The scheduling agent's figures: speed–accuracy at "require 2 / 5 / 8 FPS" for every policy
//! (theoretical mode, the paper's A100 latency table; the paper's Figure 3), σ/μ of FPS and the
//! FPS-instruction error (Table 3), the invocation-count table (the appendix table), the
//! scheduler's own overhead per frame, and the control-path latency through the microkernel
//! with and without a slow tool refreshing in the background on another core — on this host,
//! and on "another host" over the Zenoh bridge (`drivingagent-bridge`).

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Result, anyhow, bail};
use drivingagent_nn::OnnxInspector;
use drivingagent_runner::{RunOpts, RunReport, Source, Workers, run, to_stream};
use drivingagent_runtime::worker::online_cores;
use drivingagent_scheduler::policy::{Fixed, PolicyKind};
use drivingagent_scheduler::trace::{PHASES, PhaseSplit};
use drivingagent_scheduler::{Executor, Graph, Kernel, Scheduler, Settings, StreamFrame, oracle};
use drivingagent_schemas::profile::ExecutionClass;
use drivingagent_schemas::{Action, Stack, load, load_stack, to_ron};
use drivingagent_world::scene::Split;
use drivingagent_world::stream::{FrameSource, WorldSource};

use crate::stats::{Laps, Recorder, Summary};
use crate::svg::{Series, linear};

pub struct Opts {
    pub out: PathBuf,
    pub data: PathBuf,
    /// The reference stack file (`drivingagent reference` writes it).
    pub stack: PathBuf,
    pub quick: bool,
}

const POLICIES: [&str; 4] = ["all-on", "fixed-rate", "zero-shot", "oracle"];
const REQUIRE: [f64; 3] = [2.0, 5.0, 8.0];

fn pct(v: &mut [u64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_unstable();
    v[((v.len() - 1) as f64 * q).round() as usize] as f64 / 1e3
}

pub fn bench(opts: &Opts) -> Result<()> {
    if !opts.stack.is_file() {
        return Err(anyhow!("no reference stack at `{}` (run `drivingagent reference` first)", opts.stack.display()));
    }
    let scenes = if opts.quick { 0..6 } else { 0..150 };
    // The llm policy runs when an OpenAI-compatible endpoint is given.
    let llm = std::env::var("DA_LLM_ENDPOINT").ok().map(|endpoint| drivingagent_scheduler::llm::LlmSettings {
        endpoint,
        model: std::env::var("DA_LLM_MODEL").unwrap_or_else(|_| "default".into()),
        timeout: Duration::from_secs(30),
    });
    let mut md = String::from("## The scheduling agent\n\n");
    md += &format!(
        "Command: `drivingagent-bench scheduler{}` (each run is `drivingagent run {} --source world:val:{}..{} --policy P --fps F`). Theoretical mode: the tools run in-process through ONNX Runtime and each call is charged the paper's A100 latency (`latency_a100.ron`), so FPS is *theoretical compute FPS* as in the paper (frames / Σ per-frame latency of every tool invoked, inline and background, and of the plan policy's decisions: each is charged its measured wall time on this machine, as the paper's latency table has a row for its scheduler LLM). Quality: VAD protocol on the world's val split. The oracle sees the ground truth (evaluation only). {}\n\n",
        if opts.quick { " --quick" } else { "" },
        opts.stack.display(),
        scenes.start,
        scenes.end,
        if llm.is_some() {
            "The `llm` policy asks the endpoint in `DA_LLM_ENDPOINT` (model `DA_LLM_MODEL`)."
        } else {
            "The `llm` policy needs an OpenAI-compatible endpoint: set `DA_LLM_ENDPOINT=http://HOST:PORT/v1` (and `DA_LLM_MODEL`) to add its rows; none was set, so it is **missing** from this run (its test runs against a local endpoint)."
        }
    );
    let mut laps = Laps::start("scheduler");
    let mut reports: Vec<(String, f64, RunReport)> = Vec::new();
    let policies: Vec<&str> = POLICIES.iter().copied().chain(llm.as_ref().map(|_| "llm")).collect();
    for &p in &policies {
        for f in REQUIRE {
            eprintln!("scheduler: {p} at {f} FPS");
            let mut o = RunOpts::new(opts.stack.clone(), Source::World { split: Split::Val, scenes: scenes.clone() });
            o.policy = Some(PolicyKind::from_name(p).map_err(|e| anyhow!(e))?);
            o.fps = Some(f);
            o.out = Some(opts.data.join("scheduler").join(format!("{p}-{f}")));
            o.llm = llm.clone();
            let r = run(&o).map_err(|e| anyhow!("{p} at {f} FPS: {e}"))?;
            reports.push((p.to_string(), f, r));
        }
    }
    md += "### Speed–accuracy (the paper's Figure 3 and Table 3)\n\n| policy | require FPS | avg FPS | FPS error | σ/μ per frame | σ/μ per 16-frame window | L2 1/2/3 s (m) | L2 avg | Col 1/2/3 s (%) | Col avg | Col avg, exact rule | policy calls | policy ms / call |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|\n";
    let mut csv = String::from(
        "policy,require_fps,frames,avg_fps,fps_error,cv_frame,cv_window,l2_1s,l2_2s,l2_3s,l2_avg,col_1s,col_2s,col_3s,col_avg,col_exact_avg,policy_calls,policy_ms\n",
    );
    for (p, f, r) in &reports {
        let s = &r.summary;
        let (l2, col) = s.open_loop();
        let (l2a, cola) = (l2.iter().sum::<f64>() / 3.0, col.iter().sum::<f64>() / 3.0);
        let exacta = s.collision_exact().iter().sum::<f64>() / 3.0;
        let err = s.avg_fps() / f - 1.0;
        md += &format!(
            "| {p} | {f} | {:.3} | {:+.1} % | {:.3} | {:.3} | {:.3} / {:.3} / {:.3} | {l2a:.3} | {:.3} / {:.3} / {:.3} | {cola:.3} | {exacta:.3} | {} | {:.4} |\n",
            s.avg_fps(),
            err * 100.0,
            s.cv_per_frame(),
            s.cv_windowed(),
            l2[0],
            l2[1],
            l2[2],
            col[0],
            col[1],
            col[2],
            s.policy_calls,
            s.policy_ms_per_call()
        );
        csv += &format!(
            "{p},{f},{},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{l2a:.4},{:.4},{:.4},{:.4},{cola:.4},{exacta:.4},{},{:.6}\n",
            s.frames,
            s.avg_fps(),
            err,
            s.cv_per_frame(),
            s.cv_windowed(),
            l2[0],
            l2[1],
            l2[2],
            col[0],
            col[1],
            col[2],
            s.policy_calls,
            s.policy_ms
        );
    }
    std::fs::write(opts.data.join("scheduler_speed_accuracy.csv"), csv)?;
    let series = |metric: &dyn Fn(&RunReport) -> f64| -> Vec<Series> {
        policies
            .iter()
            .map(|p| Series {
                name: p.to_string(),
                points: reports
                    .iter()
                    .filter(|r| r.0 == *p)
                    .map(|(_, _, r)| (r.summary.avg_fps(), metric(r)))
                    .collect(),
            })
            .collect()
    };
    let col_avg = |r: &RunReport| r.summary.open_loop().1.iter().sum::<f64>() / 3.0;
    let l2_avg = |r: &RunReport| r.summary.open_loop().0.iter().sum::<f64>() / 3.0;
    std::fs::write(
        opts.out.join("scheduler-fps-collision.svg"),
        linear(
            "Theoretical compute FPS vs collision (require 2/5/8 FPS)",
            "avg FPS (A100 table)",
            "collision avg (%)",
            &series(&col_avg),
        ),
    )?;
    std::fs::write(
        opts.out.join("scheduler-fps-l2.svg"),
        linear(
            "Theoretical compute FPS vs L2 (require 2/5/8 FPS)",
            "avg FPS (A100 table)",
            "L2 avg (m)",
            &series(&l2_avg),
        ),
    )?;
    md += "\nEach point is one policy at one requirement (2, 5, 8 FPS from left to right for the adaptive policies):\n\n![FPS vs collision](scheduler-fps-collision.svg)\n![FPS vs L2](scheduler-fps-l2.svg)\n\n";
    laps.lap("the open-loop runs");
    let (learned_md, learned_d) =
        crate::learned::section(&opts.stack, &opts.out, &opts.data, opts.quick, scenes.clone(), &reports, &REQUIRE)?;
    md += &learned_md;
    laps.lap("the learned policy's ablation");
    // Quick: half the scenes in closed loop (its runs were the quick suite's longest part);
    // the run still covers every policy, requirement and stack-alone row. After the ablation:
    // its variant D drives the routes too.
    let closed_scenes = if opts.quick { 0..3 } else { scenes.clone() };
    let d =
        crate::closed::LearnedModel { label: "learned D".into(), model: crate::learned::model_path(&opts.data, "D") };
    md += &crate::closed::section(&opts.stack, &opts.out, &opts.data, closed_scenes, &POLICIES, &[d], &REQUIRE)?;
    laps.lap("the closed loop");

    // The appendix table: invocations per tool, per policy and requirement, the learned D
    // beside them, and the plan policy's own row first (as the paper's).
    let g = reports[0].2.graph.clone();
    let reports: Vec<&crate::learned::Run> = reports.iter().chain(&learned_d).collect();
    md += "### Tool invocations (the paper's appendix table)\n\nThe plan policy's row: its decisions, and what one was charged on average (ms; its measured wall time). The oracle's decisions are the plans it installs; its search over candidates with the ground truth is not charged (evaluation only). *learned D*: the learned policy, variant D above.\n\n| tool | latency (ms) |";
    for (p, f, _) in &reports {
        md += &format!(" {p} {f} |");
    }
    md += "\n|---|---|";
    md += &"---|".repeat(reports.len());
    md += "\n";
    // One row: its label, its latency column, one cell per run.
    let row = |label: &str, latency: &str, cell: &dyn Fn(&RunReport) -> String| {
        let cells: String = reports.iter().map(|(_, _, r)| format!(" {} |", cell(r))).collect();
        let latency = if latency.is_empty() { " ".to_string() } else { format!(" {latency} ") };
        format!("| {label} |{latency}|{cells}\n")
    };
    md += &row("plan policy: decisions", "", &|r| r.summary.policy_calls.to_string());
    md += &row("plan policy: ms per decision", "", &|r| format!("{:.4}", r.summary.policy_ms_per_call()));
    for (t, tool) in g.tools.iter().enumerate() {
        md += &row(&tool.name, &format!("{:.2}", tool.latency_ms), &|r| r.summary.invocations[t].to_string());
    }
    md += &row("total frames", "", &|r| r.summary.frames.to_string());
    md += &row("avg FPS", "", &|r| format!("{:.3}", r.summary.avg_fps()));
    md += "\n";

    // Scheduler overhead (routing, memory bank, FPS calculator; tool calls and the plan
    // policy's decisions excluded, as `FrameRecord::overhead_ns` counts it).
    let counted = || reports.iter().filter(|r| r.0 != "oracle" && !r.0.starts_with("learned"));
    let mut over: Vec<u64> = counted().flat_map(|r| r.2.overhead_ns.iter().copied()).collect();
    let over_split: Vec<PhaseSplit> = counted().flat_map(|r| r.2.phase_overhead_ns.iter().copied()).collect();
    let over_table = phase_table("theoretical-mode", &over, &over_split);
    md += &format!(
        "### Scheduler overhead per frame\n\nRouting, memory bank and FPS calculator; tool calls and the plan policy's own decision time excluded (theoretical runs above, all policies but the oracle, {} frames): p50 {:.1} µs, p99 {:.1} µs, p99.9 {:.1} µs.\n",
        over.len(),
        pct(&mut over, 0.5),
        pct(&mut over, 0.99),
        pct(&mut over, 0.999)
    );
    md += &over_table;
    let (mut first, mut rest) = (Vec::new(), Vec::new());
    for r in counted() {
        for (&ns, &start) in r.2.overhead_ns.iter().zip(&r.2.scene_start) {
            if start { first.push(ns) } else { rest.push(ns) }
        }
    }
    md += &scene_start_line(first, rest);
    md += "\n";

    md += &control_path(opts)?;
    laps.lap("the control path with a background refresh");
    md += &remote_control_path(opts)?;
    laps.lap("the control path with a remote background tool");
    md += &crate::monolith::section(&opts.stack, opts.quick)?;
    laps.lap("the monolith comparison");
    std::fs::write(opts.out.join("scheduler.md"), md)?;
    Ok(())
}

/// The reference stack with every background (async) tool's worker pinned to core 1 and the
/// rest to core 0 (where there are two cores), written beside it as `<name>.ron`; `edit`
/// changes the stack further (the remote variant). Returns its path (the caller removes it).
fn pinned_stack(
    opts: &Opts,
    name: &str,
    edit: &dyn Fn(&mut Stack, &drivingagent_schemas::LoadedStack),
) -> Result<PathBuf> {
    let cores = online_cores();
    let base = load::<Stack>(&opts.stack).map_err(|d| anyhow!("{d}"))?;
    let mut stack = base.value.clone();
    stack.name = format!("{name}-{}", std::process::id());
    let dir = opts.stack.parent().unwrap_or(Path::new("."));
    let loaded = load_stack(&opts.stack, Some(&OnnxInspector)).map_err(|d| anyhow!("{d}"))?;
    for (t, p) in stack.tools.iter_mut().zip(&loaded.profiles) {
        let background = p.value.runtime_contract.execution_class == ExecutionClass::Async;
        t.worker.cpu_pin = if cores >= 2 && background { vec![1] } else { vec![0] };
        t.worker.spin_us = 20;
    }
    edit(&mut stack, &loaded);
    let path = dir.join(format!("{}.ron", stack.name));
    std::fs::write(&path, to_ron(&stack)?)?;
    Ok(path)
}

/// What the pinning was, in words.
fn pinned_words() -> &'static str {
    if online_cores() >= 2 {
        "the background worker pinned to core 1, the scheduler thread and the inline workers to core 0"
    } else {
        "one core only: nothing could be pinned apart"
    }
}

/// Control-path latency through the workers, with the external components refreshing in the
/// background (pinned to their own core) and without them, in alternating blocks of frames.
fn control_path(opts: &Opts) -> Result<String> {
    let path = pinned_stack(opts, "bench-pinned", &|_, _| {})?;
    let result = measure_control_path(opts, &path, &|g: &Graph| g.externals()).map(|m| control_path_md(opts, &m));
    let _ = std::fs::remove_file(&path);
    result?
}

/// One control-path measurement ([`measure_control_path`]).
struct ControlPath {
    /// Control path without / with the background refreshes (after each block's first 5 frames).
    quiet: Summary,
    busy: Summary,
    raw_quiet: Vec<u64>,
    raw_busy: Vec<u64>,
    landed_bg: u64,
    /// Frames whose control output was the held fallback (a call failed), with why.
    fallbacks: Vec<String>,
    overhead: Vec<u64>,
    /// Each frame's write into a sample of the frames service by its source
    /// (`Executor::publish_as_source`, before `step`), ns.
    source_write: Vec<u64>,
    /// The stack's stream fields, and their bytes per frame.
    stream_fields: usize,
    frame_bytes: usize,
    /// Reads of the workers' reports (`ClientStats::report_reads`) over the frames.
    report_reads: u64,
    /// Each frame's overhead split by phase ([`PHASES`]; `FrameTrace::phase_overhead_ns`: the
    /// phase's span minus the tool calls and policy decisions inside it; `[PHASES.len()]` is the
    /// rest of `step`, before the first phase and after the last).
    phase_overhead: Vec<PhaseSplit>,
    /// Direct calls of each background tool at its real input size, after the frames: name,
    /// input bytes, output bytes, round trip.
    calls: Vec<(String, usize, usize, Summary)>,
}

/// Stack A's tools inline every frame through the workers of the stack at `path`, and in
/// alternate blocks of 50 frames the `background` tools refreshed in the background every
/// frame they are not already running; then 300 direct calls of each background tool.
fn measure_control_path(opts: &Opts, path: &Path, background: &dyn Fn(&Graph) -> Vec<usize>) -> Result<ControlPath> {
    let stack = load_stack(path, Some(&OnnxInspector)).map_err(|d| anyhow!("{d}"))?;
    let g = Arc::new(Graph::new(&stack, None).map_err(|e| anyhow!("{e}"))?);
    let exe = Workers::drivingagent_exe().map_err(|e| anyhow!(e))?;
    let _workers = Workers::start(&exe, path).map_err(|e| anyhow!(e))?;
    let mut exec = Kernel::connect(&stack, &g, Duration::from_micros(20)).map_err(|e| anyhow!("{e}"))?;
    exec.client.wait_ready(Duration::from_secs(60)).map_err(|e| anyhow!("{e}"))?;
    exec.open_frames(&g).map_err(|e| anyhow!("frames service: {e}"))?;
    drivingagent_runtime::worker::pin_to_cores(&[0]).map_err(|e| anyhow!(e))?;
    let family: Vec<usize> = g.families[0].clone();
    let proposer = background(&g);
    let plan = |with_bg: bool| -> Vec<Action> {
        (0..g.tools.len())
            .map(|t| {
                if family.contains(&t) || (with_bg && proposer.contains(&t)) {
                    Action::refresh(1)
                } else {
                    Action::Skip
                }
            })
            .collect()
    };
    let (quiet, busy) = (plan(false), plan(true));
    let mut s = Scheduler::new(
        g.clone(),
        Settings::from_stack(&stack.stack.value.scheduler),
        Box::new(Fixed { actions: quiet.clone(), label: "fixed" }),
    );
    let frames_total = if opts.quick { 400 } else { 3000 };
    let mut src = WorldSource::new(Split::Val, 0..150);
    let mut rec = s.record();
    let (mut a, mut b) = (Recorder::default(), Recorder::default());
    let (mut raw_a, mut raw_b) = (Vec::new(), Vec::new());
    let mut landed_bg = 0u64;
    let mut over = Vec::new();
    let mut phase_over = Vec::with_capacity(frames_total);
    let mut fallbacks: Vec<String> = Vec::new();
    let mut sf = StreamFrame::default();
    let mut source_write = Vec::with_capacity(frames_total);
    let reads_before = exec.client.stats.report_reads;
    for i in 0..frames_total {
        let Some(f) = src.next_frame()? else { break };
        to_stream(&g, &f, &mut sf).map_err(|e| anyhow!(e))?;
        let block = i / 50;
        if i % 50 == 0 {
            oracle::install(&mut s, if block % 2 == 0 { &quiet } else { &busy }, sf.event_time_ns);
        }
        // The frame arrives as a simulator's would, in a sample of the frames service: its write
        // there is the source's (timed here, reported beside the overhead), not `step`'s.
        let t_write = std::time::Instant::now();
        if !exec.publish_as_source(&g, &sf) {
            bail!("frame {i}: the frames service did not take the frame (see the log)");
        }
        source_write.push(t_write.elapsed().as_nanos() as u64);
        s.step(&mut exec, &sf, &mut rec);
        if rec.control_field.is_none() {
            let why: Vec<String> = s
                .state
                .bank
                .long
                .tools
                .iter()
                .enumerate()
                .filter(|(t, _)| rec.outcome[*t].1.is_some())
                .filter_map(|(t, r)| r.last_error.as_ref().map(|e| format!("{}: {e}", g.tools[t].name)))
                .collect();
            eprintln!("control path: frame {i} fell back: {why:?}");
            fallbacks.push(format!("frame {i}: {}", why.join("; ")));
        }
        if i % 50 >= 5 {
            // skip the first frames of a block (the switch)
            if block % 2 == 0 {
                a.record_ns(rec.control_path_ns);
                raw_a.push(rec.control_path_ns);
            } else {
                b.record_ns(rec.control_path_ns);
                raw_b.push(rec.control_path_ns);
            }
        }
        landed_bg += if block % 2 == 1 { rec.landed as u64 } else { 0 };
        over.push(rec.overhead_ns);
        phase_over.push(rec.trace.phase_overhead_ns(rec.overhead_ns));
    }
    let report_reads = exec.client.stats.report_reads - reads_before;
    // Let the last background refreshes land before calling those tools directly, and take
    // their replies: a reply not taken keeps its call in flight in the client, and a tool has
    // at most two in flight.
    std::thread::sleep(Duration::from_millis(500));
    exec.land(&g, u64::MAX, &mut s.state.bank.long, &mut Vec::new());
    let mut calls = Vec::new();
    for &t in &proposer {
        let prof = &stack.profiles[t].value;
        let Some(m) = &prof.model else { continue };
        let data: Vec<Vec<f32>> = m
            .inputs
            .iter()
            .map(|i| (0..i.shape.elements_with(1)).map(|k| ((k % 13) as f32) / 13.0).collect())
            .collect();
        let dims: Vec<Vec<u64>> = m
            .inputs
            .iter()
            .map(|i| {
                i.shape.0.iter().map(|d| if let drivingagent_schemas::Dim::Fixed(n) = d { *n } else { 1 }).collect()
            })
            .collect();
        let inputs: Vec<drivingagent_runtime::Input<'_>> =
            data.iter().zip(&dims).map(|(d, s)| drivingagent_runtime::Input::f32(s, d)).collect();
        let bytes_in = data.iter().map(|d| d.len() * 4).sum();
        let bytes_out = m.outputs.iter().map(|o| o.shape.elements_with(1) as usize * o.dtype.size()).sum();
        let mut r = Recorder::default();
        for k in 0..320u64 {
            let t0 = std::time::Instant::now();
            exec.client
                .call(t, 1_000_000 + k, 0, &inputs, Duration::from_secs(5))
                .map_err(|e| anyhow!("direct call of {}: {e}", prof.name))?;
            if k >= 20 {
                r.record_ns(t0.elapsed().as_nanos() as u64);
            }
        }
        calls.push((prof.name.clone(), bytes_in, bytes_out, r.summary()));
    }
    Ok(ControlPath {
        quiet: a.summary(),
        busy: b.summary(),
        raw_quiet: raw_a,
        raw_busy: raw_b,
        landed_bg,
        fallbacks,
        overhead: over,
        source_write,
        stream_fields: g.stream.len(),
        frame_bytes: g.stream_bytes(),
        report_reads,
        phase_overhead: phase_over,
        calls,
    })
}

/// A scene's first frame does more than any other (every tool of the plan's control families
/// refreshes) and, when the frame source built the scene just before it, finds the caches cold:
/// the overhead of those frames beside the others'.
fn scene_start_line(mut first: Vec<u64>, mut rest: Vec<u64>) -> String {
    if first.is_empty() || rest.is_empty() {
        return String::new();
    }
    let share = 100.0 * first.len() as f64 / (first.len() + rest.len()) as f64;
    format!(
        "\nThe scenes' first frames ({} frames, {share:.1} %: each refreshes every tool of the plan's control families): p50 {:.1} µs, p90 {:.1} µs; the other frames p50 {:.1} µs, p99 {:.1} µs.\n",
        first.len(),
        pct(&mut first, 0.5),
        pct(&mut first, 0.9),
        pct(&mut rest, 0.5),
        pct(&mut rest, 0.99)
    )
}

/// The overhead by phase (`mode`: whose, in the table's lead line): p50 and p99 of each, and
/// each phase's share of the overhead in the slowest 1 % of frames (where the p99 comes from).
fn phase_table(mode: &str, overhead: &[u64], split: &[PhaseSplit]) -> String {
    let mut order: Vec<usize> = (0..overhead.len()).collect();
    order.sort_by_key(|&i| std::cmp::Reverse(overhead[i]));
    let tail = &order[..(overhead.len() / 100).max(1).min(overhead.len())];
    let mut tail_overhead: Vec<u64> = tail.iter().map(|&i| overhead[i]).collect();
    let tail_total: u64 = tail_overhead.iter().sum();
    let mut md = format!(
        "\nWhere the {mode} overhead goes, by phase of `Scheduler::step` (each phase's span minus the tool calls and the policy's decision in it; the slowest 1 % = {} frames, whose overhead is {:.1} µs at the median):\n\n| phase | p50 (µs) | p99 (µs) | share of the slowest 1 % |\n|---|---|---|---|\n",
        tail.len(),
        pct(&mut tail_overhead, 0.5)
    );
    for p in 0..=PHASES.len() {
        let mut v: Vec<u64> = split.iter().map(|s| s[p]).collect();
        let share: u64 = tail.iter().map(|&i| split[i][p]).sum();
        md += &format!(
            "| {} | {:.1} | {:.1} | {:.0} % |\n",
            PHASES.get(p).map_or("outside the phases", |n| n),
            pct(&mut v.clone(), 0.5),
            pct(&mut v, 0.99),
            100.0 * share as f64 / tail_total.max(1) as f64
        );
    }
    md
}

/// The report section of the local control-path measurement (with its plot and CSVs).
fn control_path_md(opts: &Opts, m: &ControlPath) -> Result<String> {
    let (qa, qb) = (m.quiet, m.busy);
    let (raw_a, raw_b) = (&m.raw_quiet, &m.raw_busy);
    let fallbacks = &m.fallbacks;
    let mut md = format!(
        "### Control-path latency, with and without a background refresh\n\nKernel mode: stack A's four tools as worker processes, called inline every frame; in alternate blocks of 50 frames the external components (the long-tail proposer, the slowest, among them) are also refreshed in the background every frame they are not already running ({}). Control path = frame arrival → control output published. {} frames without / {} with the background tools; {} background refreshes landed; {} frame(s) got the held fallback instead of a fresh control output{}.\n\n| | p50 (µs) | p99 (µs) | p99.9 (µs) | max (µs) |\n|---|---|---|---|---|\n| without background refresh | {:.1} | {:.1} | {:.1} | {:.1} |\n| with background refresh | {:.1} | {:.1} | {:.1} | {:.1} |\n| ratio | {:.2} | {:.2} | {:.2} | |\n\n",
        pinned_words(),
        qa.n,
        qb.n,
        m.landed_bg,
        fallbacks.len(),
        if fallbacks.is_empty() { String::new() } else { format!(" ({})", fallbacks.join(" | ")) },
        qa.p50,
        qa.p99,
        qa.p999,
        qa.max,
        qb.p50,
        qb.p99,
        qb.p999,
        qb.max,
        qb.p50 / qa.p50,
        qb.p99 / qa.p99,
        qb.p999 / qa.p999,
    );
    let mut over = m.overhead.clone();
    md += &format!(
        "Target: ratio ≤ 1.2 — {} at p50, {} at p99.\n\nScheduler overhead in kernel mode (tool calls excluded): p50 {:.1} µs, p99 {:.1} µs.\n",
        if qb.p50 / qa.p50 <= 1.2 { "met" } else { "**not met**" },
        if qb.p99 / qa.p99 <= 1.2 { "met" } else { "**not met**" },
        pct(&mut over.clone(), 0.5),
        pct(&mut over, 0.99)
    );
    let mut write = m.source_write.clone();
    md += &format!(
        "\nThe frame's write into a sample of the stack's frames service (its {} stream fields, {} KiB) is its source's, before `step`, as a simulator publishing there does (`--source iceoryx`): not in the overhead above nor in the control path. It took p50 {:.1} µs, p99 {:.1} µs a frame; `step` then hands that sample to the tools by reference.\n",
        m.stream_fields,
        m.frame_bytes / 1024,
        pct(&mut write.clone(), 0.5),
        pct(&mut write, 0.99)
    );
    md += &format!(
        "\nThe workers' reports (a worker's health and the supervisor's status, two iceoryx2 receives) were read {} times over these {} frames ({:.3} a frame): the client reads a ready tool's reports only after a report event (a worker's state change, a status the supervisor publishes), not at each frame's readiness check.\n",
        m.report_reads,
        m.overhead.len(),
        m.report_reads as f64 / m.overhead.len().max(1) as f64
    );
    md += &phase_table("kernel-mode", &m.overhead, &m.phase_overhead);
    std::fs::write(
        opts.out.join("scheduler-control-path.svg"),
        linear(
            "Control-path latency histogram (kernel mode)",
            "control path (µs)",
            "frames",
            &[
                histogram("without background refresh", raw_a, raw_b, 0),
                histogram("with background refresh", raw_a, raw_b, 1),
            ],
        ),
    )?;
    md += "![control-path histogram](scheduler-control-path.svg)\n";
    let mut raw = String::from("run,control_path_ns\n");
    for (n, v) in [("without", raw_a), ("with", raw_b)] {
        for x in v.iter() {
            raw += &format!("{n},{x}\n");
        }
    }
    std::fs::write(opts.data.join("scheduler_control_path_raw.csv"), raw)?;
    let mut csv = String::from("run,n,p50_us,p99_us,p999_us,max_us\n");
    for (n, q) in [("without", qa), ("with", qb)] {
        csv += &format!("{n},{},{:.2},{:.2},{:.2},{:.2}\n", q.n, q.p50, q.p99, q.p999, q.max);
    }
    std::fs::write(opts.data.join("scheduler_control_path.csv"), csv)?;
    Ok(md)
}

/// The same control path with the long-tail proposer on "another host": its remote worker
/// (`drivingagent worker --remote`) on this machine's loopback link, pinned to core 1, its
/// bridge serving it to the stack; beside the local run, the proposer alone refreshing in the
/// background in both, and its round trip called directly, local and remote.
pub fn remote_control_path(opts: &Opts) -> Result<String> {
    const TOOL: &str = "longtail-proposer";
    let port = std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let only_proposer = |g: &Graph| -> Vec<usize> { g.tools.iter().position(|t| t.name == TOOL).into_iter().collect() };
    let local_path = pinned_stack(opts, "bench-local", &|_, _| {})?;
    let local = measure_control_path(opts, &local_path, &only_proposer);
    let _ = std::fs::remove_file(&local_path);
    let local = local?;
    let e = endpoint.clone();
    let remote_path = pinned_stack(opts, "bench-remote", &move |s, loaded| {
        for (t, p) in s.tools.iter_mut().zip(&loaded.profiles) {
            if p.value.name == TOOL {
                t.worker.remote =
                    Some(drivingagent_schemas::RemoteWorker { endpoint: e.clone(), timeout_ms: 500, lease_ms: 1000 });
            }
        }
    })?;
    let result = (|| -> Result<(ControlPath, String, Option<Vec<u64>>)> {
        let exe = Workers::drivingagent_exe().map_err(|e| anyhow!(e))?;
        let mut cmd = std::process::Command::new(&exe);
        cmd.args(["worker", "--remote", "--tool", TOOL, "--stack"]).arg(&remote_path).args(["--listen", &endpoint]);
        cmd.stdout(std::process::Stdio::piped()).stderr(std::process::Stdio::piped());
        let cores = online_cores();
        // SAFETY: between fork and exec only async-signal-safe calls (sched_setaffinity, prctl).
        unsafe {
            use std::os::unix::process::CommandExt;
            cmd.pre_exec(move || {
                libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
                if cores >= 2 {
                    let mut set: libc::cpu_set_t = std::mem::zeroed();
                    libc::CPU_SET(1, &mut set);
                    libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set);
                }
                Ok(())
            });
        }
        let mut child = cmd.spawn().map_err(|e| anyhow!("{}: {e}", exe.display()))?;
        let out = child.stdout.take().expect("piped");
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            use std::io::BufRead;
            for line in std::io::BufReader::new(out).lines().map_while(Result::ok) {
                let _ = tx.send(line);
            }
        });
        let t0 = std::time::Instant::now();
        loop {
            match rx.recv_timeout(Duration::from_millis(100)) {
                Ok(l) if l.contains("serving on") => break,
                _ if t0.elapsed() > Duration::from_secs(60) => {
                    let _ = child.kill();
                    let mut err = String::new();
                    use std::io::Read;
                    let _ = child.stderr.take().map(|mut e| e.read_to_string(&mut err));
                    return Err(anyhow!("the remote worker did not serve within 60 s: {err}"));
                }
                _ => {}
            }
        }
        let m = measure_control_path(opts, &remote_path, &only_proposer);
        // SIGTERM: the remote stops and prints its traffic (`drivingagent_bridge::traffic_line`:
        // calls served, bytes received, bytes sent, inputs realigned).
        // SAFETY: signalling our own child.
        unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
        let mut err = String::new();
        use std::io::Read;
        let _ = child.stderr.take().map(|mut e| e.read_to_string(&mut err));
        let _ = child.wait();
        let traffic = err.lines().rev().find(|l| l.contains("call(s) served")).map(|l| {
            let n: Vec<u64> =
                l.split_once(": ").map_or("", |x| x.1).split([' ', ',']).filter_map(|w| w.parse().ok()).collect();
            n
        });
        Ok((m?, endpoint.clone(), traffic.filter(|n| n.len() == 4)))
    })();
    let _ = std::fs::remove_file(&remote_path);
    let (remote, endpoint, traffic) = result?;
    let r = |m: &ControlPath| (m.busy.p50 / m.quiet.p50, m.busy.p99 / m.quiet.p99);
    let (local_r, remote_r) = (r(&local), r(&remote));
    let mut md = format!(
        "### A remote background tool over the bridge\n\nThe long-tail proposer on \"another host\": its remote worker (`drivingagent worker --remote`) on this machine's loopback link ({endpoint}, Zenoh 1.10, TCP, no shared memory: the bytes cross the socket as between hosts), pinned to core 1, served to the stack by its bridge (`worker.remote`); the same stack with the proposer local beside it, in the same run ({}). As above, stack A's tools inline every frame and in alternate blocks of 50 frames the proposer alone refreshed in the background. What crosses the link per call: one message each way, the input tensors out and the outputs back, each behind a 32-byte header and a 72-byte descriptor per tensor, laid out to be 64-byte aligned where the remote reads it in place (each reply says where its call landed in the remote's receive buffer; the bridge counts the bytes and prints them when it stops). {} / {} background refreshes landed (local / remote); fallbacks {} / {}.\n\n| proposer | control path p50 without / with (µs) | p99 without / with (µs) | ratio p50 | ratio p99 | target p99 ≤ 1.2 |\n|---|---|---|---|---|---|\n",
        pinned_words(),
        local.landed_bg,
        remote.landed_bg,
        local.fallbacks.len(),
        remote.fallbacks.len()
    );
    for (label, m, (r50, r99)) in [("local worker", &local, local_r), ("remote, over the bridge", &remote, remote_r)] {
        md += &format!(
            "| {label} | {:.1} / {:.1} | {:.1} / {:.1} | {r50:.2} | {r99:.2} | {} |\n",
            m.quiet.p50,
            m.busy.p50,
            m.quiet.p99,
            m.busy.p99,
            if r99 <= 1.2 { "met" } else { "**not met**" }
        );
    }
    md += "\nThe proposer called directly (300 calls after 20 of warm-up, its real input and output sizes), local worker vs remote over the bridge:\n\n| tool | input | output | local p50 / p99 (µs) | remote p50 / p99 (µs) | remote ÷ local p50 |\n|---|---|---|---|---|---|\n";
    let mut csv = String::from("run,proposer,n,p50_us,p99_us,p999_us\n");
    for (label, m) in [("local", &local), ("remote", &remote)] {
        for (n, q) in [("without", m.quiet), ("with", m.busy)] {
            csv += &format!("{n},{label},{},{:.2},{:.2},{:.2}\n", q.n, q.p50, q.p99, q.p999);
        }
    }
    for ((name, bin, bout, l), (_, _, _, r)) in local.calls.iter().zip(&remote.calls) {
        md += &format!(
            "| {name} | {} | {} | {:.1} / {:.1} | {:.1} / {:.1} | {:.2} |\n",
            crate::stats::human_bytes(*bin),
            crate::stats::human_bytes(*bout),
            l.p50,
            l.p99,
            r.p50,
            r.p99,
            r.p50 / l.p50
        );
        csv += &format!(
            "call,local,{},{:.2},{:.2},{:.2}\ncall,remote,{},{:.2},{:.2},{:.2}\n",
            l.n, l.p50, l.p99, l.p999, r.n, r.p50, r.p99, r.p999
        );
    }
    std::fs::write(opts.data.join("scheduler_remote_control_path.csv"), csv)?;
    md += &match traffic.as_deref() {
        Some([calls, received, sent, realigned]) if *calls > 0 => format!(
            "\nWhat crossed the link, as the remote worker counted it: {calls} calls, {} received ({} B per call: the inputs and their framing, once), {} sent back ({} B per call), {realigned} call(s) that landed where their tensors were not aligned, so that the remote copied them before the model read them (a call is laid out for where the one before it landed).\n",
            crate::stats::human_bytes(*received as usize),
            received / calls,
            crate::stats::human_bytes(*sent as usize),
            sent / calls,
        ),
        _ => "\nThe remote worker did not report its traffic (no count in its last lines).\n".to_string(),
    };
    md += "\n";
    Ok(md)
}

/// Histogram (40 bins up to the larger p99.9 of both runs) of run `which` of (a, b), in µs.
fn histogram(name: &str, a: &[u64], b: &[u64], which: usize) -> Series {
    let mut all: Vec<u64> = a.iter().chain(b).copied().collect();
    all.sort_unstable();
    let (lo, hi) = match (all.first(), all.get(((all.len().max(1) - 1) as f64 * 0.999) as usize)) {
        (Some(&lo), Some(&hi)) if hi > lo => (lo as f64, hi as f64),
        _ => return Series { name: name.into(), points: vec![] },
    };
    let bins = 40;
    let width = (hi - lo) / bins as f64;
    let mut counts = vec![0u64; bins];
    for &v in if which == 0 { a } else { b } {
        let k = (((v as f64 - lo) / width) as usize).min(bins - 1);
        counts[k] += 1;
    }
    Series {
        name: name.into(),
        points: counts.iter().enumerate().map(|(k, &c)| ((lo + (k as f64 + 0.5) * width) / 1e3, c as f64)).collect(),
    }
}
