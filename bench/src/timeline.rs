//! The run seen from inside: a timeline of a few kernel-mode frames drawn from the trace
//! `drivingagent run --trace` writes (the scheduler's phases and calls, every worker's service,
//! a background refresh running beside the control path), and what the live view costs — the
//! control path with the diagnostics service off, on, and on with a reader attached.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use anyhow::{Context, anyhow};
use drivingagent_runner::{Mode, RunOpts, Source, run};
use drivingagent_scheduler::policy::PolicyKind;
use drivingagent_world::scene::Split;
use serde_json::Value;

use crate::stats::{Recorder, us};

pub struct Opts {
    pub out: PathBuf,
    pub data: PathBuf,
    pub stack: PathBuf,
    pub quick: bool,
}

#[derive(Clone, Debug)]
struct Span {
    name: String,
    cat: String,
    pid: u64,
    ts: f64,
    dur: f64,
    args: Value,
}

fn spans(doc: &Value) -> Vec<Span> {
    doc["traceEvents"]
        .as_array()
        .into_iter()
        .flatten()
        .filter(|e| e["ph"] == "X")
        .map(|e| Span {
            name: e["name"].as_str().unwrap_or("").into(),
            cat: e["cat"].as_str().unwrap_or("").into(),
            pid: e["pid"].as_u64().unwrap_or(0),
            ts: e["ts"].as_f64().unwrap_or(0.0),
            dur: e["dur"].as_f64().unwrap_or(0.0),
            args: e["args"].clone(),
        })
        .collect()
}

fn esc(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;")
}

const PHASE_COLORS: [&str; 8] =
    ["#9ecae1", "#c6dbef", "#fdd0a2", "#a1d99b", "#fc9272", "#dadaeb", "#d9d9d9", "#bcbddc"];

/// An SVG Gantt chart of the frames `[from, to)` of the trace: scheduler phases, scheduler
/// calls, one row per worker process.
fn gantt(all: &[Span], names: &std::collections::BTreeMap<u64, String>, from: usize, to: usize) -> String {
    let frames: Vec<&Span> = all.iter().filter(|s| s.cat == "frame").collect();
    let (t0, t1) = (frames[from].ts, frames[to - 1].ts + frames[to - 1].dur);
    let sched_pid = frames[0].pid;
    let mut workers: Vec<u64> =
        all.iter().filter(|s| s.cat == "worker service" && s.ts + s.dur >= t0 && s.ts <= t1).map(|s| s.pid).collect();
    workers.sort();
    workers.dedup();
    let (w, ml, mr, row_h, top) = (1100.0, 230.0, 20.0, 26.0, 50.0);
    let rows = 2 + workers.len();
    let h = top + rows as f64 * row_h + 90.0;
    let px = |t: f64| ml + (t - t0) / (t1 - t0) * (w - ml - mr);
    let mut s = format!(
        "<svg xmlns='http://www.w3.org/2000/svg' width='{w}' height='{h}' font-family='sans-serif' font-size='11'>\n<rect width='100%' height='100%' fill='white'/>\n<text x='{}' y='20' font-size='14' text-anchor='middle'>Frames {} to {} in kernel mode: the scheduler thread and every worker process on one clock (CLOCK_MONOTONIC)</text>\n",
        w / 2.0,
        frames[from].args["frame"],
        frames[to - 1].args["frame"]
    );
    let label = |s: &mut String, row: usize, text: &str| {
        let y = top + row as f64 * row_h + row_h * 0.65;
        *s += &format!("<text x='{}' y='{y}' text-anchor='end'>{}</text>\n", ml - 8.0, esc(text));
    };
    let bar = |s: &mut String, row: usize, a: f64, b: f64, fill: &str, title: &str, inset: f64| {
        let (x0, x1) = (px(a.max(t0)), px(b.min(t1)));
        if x1 <= x0 {
            return;
        }
        let y = top + row as f64 * row_h + inset;
        *s += &format!(
            "<rect x='{x0:.2}' y='{y:.2}' width='{:.2}' height='{:.2}' fill='{fill}' stroke='#555' stroke-width='0.4'><title>{}</title></rect>\n",
            (x1 - x0).max(0.6),
            row_h - 2.0 * inset,
            esc(title)
        );
    };
    label(&mut s, 0, "scheduler: phases");
    label(&mut s, 1, "scheduler: calls (inline / dispatch)");
    for (i, p) in workers.iter().enumerate() {
        label(&mut s, 2 + i, names.get(p).map_or("worker", |n| n.as_str()));
    }
    for f in &frames[from..to] {
        let x = px(f.ts);
        s += &format!(
            "<line x1='{x:.2}' x2='{x:.2}' y1='{}' y2='{}' stroke='#888' stroke-dasharray='3,3'/><text x='{:.2}' y='{}' font-size='10'>frame {}</text>\n",
            top - 6.0,
            top + rows as f64 * row_h,
            x + 2.0,
            top - 8.0,
            f.args["frame"]
        );
    }
    let phases = drivingagent_scheduler::trace::PHASES;
    for sp in all.iter().filter(|x| x.ts + x.dur >= t0 && x.ts <= t1) {
        let (a, b) = (sp.ts, sp.ts + sp.dur);
        let title = format!("{} ({}): {} µs, frame {}", sp.name, sp.cat, us(sp.dur), sp.args["frame"]);
        match sp.cat.as_str() {
            "phase" if sp.pid == sched_pid => {
                let k = phases.iter().position(|p| *p == sp.name).unwrap_or(0);
                bar(&mut s, 0, a, b, PHASE_COLORS[k], &title, 3.0);
            }
            "inline call" => bar(&mut s, 1, a, b, "#4292c6", &title, 3.0),
            "dispatch" => bar(&mut s, 1, a, b, "#fd8d3c", &title, 3.0),
            "worker service" => {
                if let Some(i) = workers.iter().position(|p| *p == sp.pid) {
                    let bg = sp.args["kind"] == "background";
                    bar(&mut s, 2 + i, a, b, if bg { "#fd8d3c" } else { "#4292c6" }, &title, 3.0);
                }
            }
            _ => {}
        }
    }
    // Time axis.
    let yb = top + rows as f64 * row_h + 14.0;
    for k in 0..=8 {
        let t = t0 + (t1 - t0) * k as f64 / 8.0;
        s += &format!("<text x='{:.2}' y='{yb}' text-anchor='middle'>{:.2} ms</text>\n", px(t), (t - t0) / 1e3);
    }
    // Legend.
    // Four phases a line.
    for (k, p) in phases.iter().enumerate() {
        let (x, yl) = (ml + (k % 4) as f64 * 190.0, yb + 22.0 + (k / 4) as f64 * 16.0);
        s += &format!(
            "<rect x='{x}' y='{}' width='10' height='10' fill='{}'/><text x='{}' y='{yl}'>{p}</text>\n",
            yl - 9.0,
            PHASE_COLORS[k],
            x + 13.0
        );
    }
    let yl2 = yb + 22.0 + 32.0;
    s += &format!(
        "<rect x='{ml}' y='{}' width='10' height='10' fill='#4292c6'/><text x='{}' y='{yl2}'>inline call (control path)</text><rect x='{}' y='{}' width='10' height='10' fill='#fd8d3c'/><text x='{}' y='{yl2}'>background refresh (dispatch, worker service)</text>\n",
        yl2 - 9.0,
        ml + 13.0,
        ml + 200.0,
        yl2 - 9.0,
        ml + 213.0
    );
    s + "</svg>\n"
}

/// The first window of `n` frames (after warm-up) in which a background refresh is served on
/// a worker while the scheduler runs later frames' control paths.
fn window(all: &[Span], n: usize) -> Option<(usize, usize)> {
    let frames: Vec<&Span> = all.iter().filter(|s| s.cat == "frame").collect();
    let bg: Vec<&Span> = all.iter().filter(|s| s.cat == "worker service" && s.args["kind"] == "background").collect();
    (3..frames.len().saturating_sub(n)).find_map(|i| {
        let f = frames[i];
        // A background service that starts in frame i and is still running after it ends.
        bg.iter().any(|b| b.ts >= f.ts && b.ts <= f.ts + f.dur && b.ts + b.dur > f.ts + f.dur).then_some((i, i + n))
    })
}

fn kernel_opts(o: &Opts, scenes: std::ops::Range<usize>) -> RunOpts {
    let mut r = RunOpts::new(o.stack.clone(), Source::World { split: Split::Val, scenes });
    r.mode = Mode::Kernel;
    r.policy = Some(PolicyKind::ZeroShot);
    r
}

pub fn bench(o: &Opts) -> anyhow::Result<()> {
    std::fs::create_dir_all(&o.data)?;
    let dir = o.data.join("timeline");
    std::fs::create_dir_all(&dir)?;
    let mut md = String::from("## Timeline and live view\n\n");

    // 1. The trace of a short kernel-mode run, drawn.
    let trace = dir.join("trace.json");
    let mut r = kernel_opts(o, 0..1);
    r.trace = Some(trace.clone());
    r.out = Some(dir.join("traced-run"));
    let report = run(&r).map_err(|e| anyhow!("traced run: {e}"))?;
    let doc: Value = serde_json::from_slice(&std::fs::read(&trace)?).context("the trace is not JSON")?;
    let all = spans(&doc);
    let mut names = std::collections::BTreeMap::new();
    for e in doc["traceEvents"].as_array().into_iter().flatten() {
        if e["ph"] == "M" && e["name"] == "process_name" {
            names.insert(e["pid"].as_u64().unwrap_or(0), e["args"]["name"].as_str().unwrap_or("").to_string());
        }
    }
    let frames = all.iter().filter(|s| s.cat == "frame").count();
    let n = 5;
    let (from, to) = window(&all, n).unwrap_or((3.min(frames.saturating_sub(1)), (3 + n).min(frames)));
    std::fs::write(o.out.join("timeline.svg"), gantt(&all, &names, from, to))?;
    let bg = all.iter().filter(|s| s.cat == "worker service" && s.args["kind"] == "background").count();
    md += &format!(
        "`drivingagent run {} --source world:val:0..1 --kernel --policy zero-shot --trace trace.json` ({} frames, {} worker services of which {bg} background refreshes; the file is `bench/report/data/timeline/trace.json` — open it in [Perfetto](https://ui.perfetto.dev) or `chrome://tracing`). Below: {n} frames from it, chosen where a background refresh is served on its worker while the scheduler runs the next frames' control path. Each worker's span is placed by the worker's own `CLOCK_MONOTONIC` stamp in its reply (`started_ns`), the scheduler's clock too; hovering a bar shows its duration.\n\n![timeline](timeline.svg)\n\n",
        o.stack.display(),
        report.summary.frames,
        all.iter().filter(|s| s.cat == "worker service").count(),
    );

    // 2. What the diagnostics service (and a reader of it, as `drivingagent top`) cost.
    let scenes = if o.quick { 0..2 } else { 0..6 };
    let configs: [(&str, f64, bool); 3] = [
        ("diagnostics off", 0.0, false),
        ("diagnostics at 10 Hz", 10.0, false),
        ("10 Hz + a reader (as `top`)", 10.0, true),
    ];
    let reps = if o.quick { 1 } else { 3 };
    let mut control: Vec<Recorder> = (0..configs.len()).map(|_| Recorder::default()).collect();
    let mut overhead: Vec<Recorder> = (0..configs.len()).map(|_| Recorder::default()).collect();
    let mut wall: Vec<f64> = vec![0.0; configs.len()];
    let mut frames_n: Vec<u64> = vec![0; configs.len()];
    let mut published_any = false;
    let stack_name =
        drivingagent_schemas::load_stack(&o.stack, None).map_err(|d| anyhow!("{d}"))?.stack.value.name.clone();
    for rep in 0..reps {
        for (k, (label, hz, reader)) in configs.iter().enumerate() {
            eprintln!("timeline: {label} (round {})", rep + 1);
            let mut r = kernel_opts(o, scenes.clone());
            r.diagnostics_hz = *hz;
            let stop = Arc::new(AtomicBool::new(false));
            let handle = reader.then(|| {
                let (stop, name) = (stop.clone(), stack_name.clone());
                std::thread::spawn(move || -> usize {
                    let Ok(mut d) = drivingagent_runner::diag::DiagnosticsReader::open(&name) else { return 0 };
                    let mut seen = 0;
                    while !stop.load(Ordering::Relaxed) {
                        if let Ok(Some(_)) = d.latest() {
                            seen += 1;
                        }
                        std::thread::sleep(Duration::from_millis(250));
                    }
                    seen
                })
            });
            let rep_report = run(&r).map_err(|e| anyhow!("{label}: {e}"))?;
            stop.store(true, Ordering::Relaxed);
            if let Some(h) = handle {
                published_any |= h.join().unwrap_or(0) > 0;
            }
            for &ns in &rep_report.control_path_ns {
                control[k].record_ns(ns);
            }
            for &ns in &rep_report.overhead_ns {
                overhead[k].record_ns(ns);
            }
            wall[k] += rep_report.elapsed.as_secs_f64();
            frames_n[k] += rep_report.summary.frames;
        }
    }
    md += &format!(
        "### What the live view costs\n\nKernel mode, stack {} with the zero-shot policy on val scenes {}..{} as fast as the stack answers, {reps} round(s) of the three settings in turn (same frames); the diagnostics snapshot is built and published after a frame's control output, at most 10 times a second. Control path = frame arrival → control output published; scheduler overhead excludes tool calls.\n\n| setting | frames | control path p50 (µs) | p99 (µs) | scheduler overhead p50 (µs) | p99 (µs) | frames / s |\n|---|---|---|---|---|---|---|\n",
        o.stack.display(),
        scenes.start,
        scenes.end
    );
    let mut csv =
        String::from("setting,frames,control_p50_us,control_p99_us,overhead_p50_us,overhead_p99_us,frames_per_s\n");
    for (k, (label, _, _)) in configs.iter().enumerate() {
        let (c, v) = (control[k].summary(), overhead[k].summary());
        let fps = frames_n[k] as f64 / wall[k].max(1e-9);
        md += &format!(
            "| {label} | {} | {} | {} | {} | {} | {fps:.0} |\n",
            frames_n[k],
            us(c.p50),
            us(c.p99),
            us(v.p50),
            us(v.p99)
        );
        csv += &format!("{label},{},{:.2},{:.2},{:.2},{:.2},{fps:.1}\n", frames_n[k], c.p50, c.p99, v.p50, v.p99);
    }
    let (off, on, read) = (control[0].summary(), control[1].summary(), control[2].summary());
    md += &format!(
        "\nControl path with diagnostics ÷ without: {:.2}× at p50, {:.2}× at p99; with a reader attached: {:.2}× / {:.2}×. {}\n",
        on.p50 / off.p50,
        on.p99 / off.p99,
        read.p50 / off.p50,
        read.p99 / off.p99,
        if published_any {
            "The reader received snapshots during its runs."
        } else {
            "**The reader received no snapshot** (the diagnostics service did not publish)."
        }
    );
    std::fs::write(o.data.join("timeline_diagnostics_cost.csv"), csv)?;
    std::fs::write(o.out.join("timeline.md"), md)?;
    Ok(())
}
