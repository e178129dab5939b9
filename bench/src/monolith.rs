//! The runtime's cost over a monolith: stack A's inline chain per frame through the workers
//! (kernel mode) against the same ONNX models chained in one process (theoretical mode's
//! executor, its wall time measured), on the same frames, in the same run, in every waiting
//! mode. The scheduler thread runs on core 0 in both; the workers on core 1 (where there is
//! one), so a spinning worker never holds the core the scheduler needs. Where the difference
//! goes is read off each call's trace: the time from the scheduler's submit to the worker's
//! start, and from the worker's reply to the scheduler having it.

use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Result, anyhow};
use drivingagent_nn::OnnxInspector;
use drivingagent_runner::{Workers, to_stream};
use drivingagent_runtime::ClientSettings;
use drivingagent_scheduler::policy::Fixed;
use drivingagent_scheduler::{Graph, InProcess, Kernel, Scheduler, Settings, StreamFrame};
use drivingagent_schemas::{Action, Stack, load, load_stack, to_ron};
use drivingagent_world::scene::Split;
use drivingagent_world::stream::{FrameSource, WorldSource};

use crate::stats::{Recorder, Summary};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Wait {
    Spin,
    Blocking,
    Adaptive,
    /// The default client; the chain's workers keep polling for a second after each reply.
    Polling,
}

impl Wait {
    const ALL: [Wait; 4] = [Wait::Adaptive, Wait::Spin, Wait::Blocking, Wait::Polling];
    fn name(self) -> &'static str {
        match self {
            Wait::Spin => "client spins",
            Wait::Blocking => "blocking",
            Wait::Adaptive => "adaptive (default)",
            Wait::Polling => "workers poll",
        }
    }
    /// The worker's spin before it blocks (µs), and the client's settings. In `Spin` only the
    /// client busy-polls: the four workers share one core here, and a worker spinning after
    /// its reply would hold the core the next tool of the chain needs.
    fn settings(self) -> (u32, ClientSettings) {
        match self {
            Wait::Spin => {
                (0, ClientSettings { spin: Duration::from_secs(2), wake_before_reply: false, ..Default::default() })
            }
            Wait::Blocking => {
                (0, ClientSettings { spin: Duration::ZERO, wake_before_reply: false, ..Default::default() })
            }
            Wait::Adaptive => (50, ClientSettings::default()),
            // Longer than any frame interval: while frames come, the workers' core never sleeps.
            Wait::Polling => (1_000_000, ClientSettings::default()),
        }
    }
}

struct Row {
    wait: Wait,
    kernel: Summary,
    inproc: Summary,
    /// Σ of the inline tools' profiled compute: the kernel-mode workers' reported ORT time.
    compute: Summary,
    /// Per frame, summed over the chain's calls: submit → the worker starts the call, and the
    /// worker's reply → the scheduler has it.
    to_workers: Summary,
    /// Submit → start per call of the chain, in chain order.
    to_each: Vec<Summary>,
    back: Summary,
    /// CPU time of the chain's four workers over the timed frames, in % of one core.
    workers_cpu: f64,
    /// Frames whose chain failed through the workers (left out of both rows), and the last
    /// failure.
    failed: usize,
    last_failure: Option<String>,
}

/// Markdown section for the scheduler report.
pub fn section(stack_path: &Path, quick: bool) -> Result<String> {
    let frames = if quick { 300 } else { 2000 };
    let mut rows = Vec::new();
    for wait in Wait::ALL {
        eprintln!("scheduler: monolith comparison, {} waiting", wait.name());
        rows.push(measure(stack_path, wait, frames)?);
    }
    let mut md = format!(
        "### The runtime's cost over a monolith\n\nStack A's inline chain (its four tools, every frame) on the same {frames} val frames: **through the workers** (kernel mode: a worker process per tool, tensors over iceoryx2) against **in one process** (the same ONNX models chained by theoretical mode's executor, its wall time measured). Control path = frame arrival → control output. The scheduler thread on core 0 in both runs; the workers on core 1 (sharing it: *client spins* has the client busy-poll while the workers block, since a worker spinning after its reply would hold the core the next tool needs). *compute* = the workers' own ORT time for the chain; *to workers* = Σ over the chain of submit → the worker starts the call; *back* = Σ of the worker's reply → the scheduler has it (each a median over frames); *workers' CPU* = the four workers' CPU time (user + system, `/proc`) over the timed frames, in % of one core. *workers poll*: the default client, and each of the chain's workers keeps polling for its next call (yielding its core between looks) for 1 s after a reply instead of 50 µs, so that its core never sleeps while frames come (the stack's `worker.spin_us`), at the cost of that core's time.\n\n| waiting | through workers p50 (µs) | p99 | in one process p50 | p99 | ratio p50 | ratio p99 | workers' compute p50 | to workers p50 | back p50 | workers' CPU |\n|---|---|---|---|---|---|---|---|---|---|---|\n"
    );
    for r in &rows {
        md += &format!(
            "| {} | {:.0} | {:.0} | {:.0} | {:.0} | {:.2} | {:.2} | {:.0} | {:.0} | {:.0} | {:.0} % |\n",
            r.wait.name(),
            r.kernel.p50,
            r.kernel.p99,
            r.inproc.p50,
            r.inproc.p99,
            r.kernel.p50 / r.inproc.p50,
            r.kernel.p99 / r.inproc.p99,
            r.compute.p50,
            r.to_workers.p50,
            r.back.p50,
            r.workers_cpu
        );
    }
    let calls = rows.iter().map(|r| r.to_each.len()).max().unwrap_or(0);
    if calls > 0 {
        md += "\n*To workers* call by call (submit → the worker starts the call, p50 µs, the chain's tools in order). Every worker of the chain last served the previous frame, so outside *workers poll* each call wakes a sleeping worker; the first call also finds the workers' core idle (nothing ran there since the last frame's chain), a later one in the default mode finds it still busy with the worker before it, which spins 50 µs after its reply (in *client spins* and *blocking* the workers do not spin, and their core goes idle between the calls):\n\n| waiting |";
        for k in 1..=calls {
            md += &format!(" call {k} |");
        }
        md += "\n|---|";
        md += &"---|".repeat(calls);
        md += "\n";
        for r in &rows {
            md += &format!("| {} |", r.wait.name());
            for k in 0..calls {
                md += &r.to_each.get(k).map_or(" – |".to_string(), |s| format!(" {:.0} |", s.p50));
            }
            md += "\n";
        }
    }
    for r in rows.iter().filter(|r| r.failed > 0) {
        md += &format!(
            "\n{} waiting: {} frame(s) got no control output through the workers (left out of both rows); the last: {}.\n",
            r.wait.name(),
            r.failed,
            r.last_failure.as_deref().unwrap_or("?")
        );
    }
    let Some(default) = rows.iter().find(|r| r.wait == Wait::Adaptive) else { return Ok(md) };
    let (p50, p99) = (default.kernel.p50 / default.inproc.p50, default.kernel.p99 / default.inproc.p99);
    md += &format!(
        "\nTarget (default waiting): ≤ 1.25× at p50 — {}; ≤ 1.5× at p99 — {}.\n\n",
        if p50 <= 1.25 { format!("met ({p50:.2}×)") } else { format!("**not met** ({p50:.2}×)") },
        if p99 <= 1.5 { format!("met ({p99:.2}×)") } else { format!("**not met** ({p99:.2}×)") },
    );
    md += &format!(
        "Where the default mode's difference goes (p50s, µs, which do not add up exactly): through the workers − in one process = {:.0}; the workers' own compute runs {:+.0} against the in-process chain, the calls take {:.0} from submit to the worker's start and {:.0} from the reply to the scheduler, and the rest is the frame's one publish into shared memory and the workers' own handling of each call.\n\n",
        default.kernel.p50 - default.inproc.p50,
        default.compute.p50 - default.inproc.p50,
        default.to_workers.p50,
        default.back.p50
    );
    if let Some(p) = rows.iter().find(|r| r.wait == Wait::Polling) {
        md += &format!(
            "With the chain's workers polling between frames (`worker.spin_us` = 1 s in the stack file, the default client): {:.2}× at p50 and {:.2}× at p99 ({}), the calls' submit → start {:.0} µs and reply → scheduler {:.0} µs, the workers' compute {:+.0} µs against the in-process chain — at {:.0} % of a core for the four workers against {:.0} % in the default mode. Through the workers − in one process (p50) is then {:.0} µs against the default mode's {:.0}: what a core that never sleeps between calls saves (no wake-up before a call; the models not slowed on a core that just woke), this run.\n\n",
            p.kernel.p50 / p.inproc.p50,
            p.kernel.p99 / p.inproc.p99,
            if p.kernel.p50 / p.inproc.p50 <= 1.25 && p.kernel.p99 / p.inproc.p99 <= 1.5 {
                "both targets met"
            } else {
                "not both targets"
            },
            p.to_workers.p50,
            p.back.p50,
            p.compute.p50 - p.inproc.p50,
            p.workers_cpu,
            default.workers_cpu,
            p.kernel.p50 - p.inproc.p50,
            default.kernel.p50 - default.inproc.p50
        );
    }
    Ok(md)
}

fn measure(stack_path: &Path, wait: Wait, frames: usize) -> Result<Row> {
    // Online CPUs: after the first row pinned this thread to core 0, its own affinity is 1 core.
    let cores = drivingagent_runtime::worker::online_cores();
    let (worker_spin, client) = wait.settings();
    let base = load::<Stack>(stack_path).map_err(|d| anyhow!("{d}"))?;
    let mut stack = base.value.clone();
    stack.name = format!("bench-mono-{}-{}", std::process::id(), wait as u8);
    let loaded = load_stack(stack_path, None).map_err(|d| anyhow!("{d}"))?;
    let family = Graph::new(&loaded, None).map_err(|e| anyhow!("{e}"))?.families[0].clone();
    for (i, t) in stack.tools.iter_mut().enumerate() {
        t.worker.cpu_pin = if cores >= 2 { vec![1] } else { vec![0] };
        // Tools outside the chain are idle here: they never spin.
        t.worker.spin_us = if family.contains(&i) { worker_spin } else { 0 };
    }
    let dir = stack_path.parent().unwrap_or(Path::new("."));
    let path = dir.join(format!("{}.ron", stack.name));
    std::fs::write(&path, to_ron(&stack)?)?;
    let result = measure_on(&path, client, frames);
    let _ = std::fs::remove_file(&path);
    result.map(|m| Row {
        wait,
        kernel: m.kernel,
        inproc: m.inproc,
        compute: m.compute,
        to_workers: m.to_workers,
        to_each: m.to_each,
        back: m.back,
        workers_cpu: m.workers_cpu,
        failed: m.failed,
        last_failure: m.last_failure,
    })
}

struct Measured {
    kernel: Summary,
    inproc: Summary,
    compute: Summary,
    to_workers: Summary,
    to_each: Vec<Summary>,
    back: Summary,
    workers_cpu: f64,
    failed: usize,
    last_failure: Option<String>,
}

fn measure_on(path: &Path, client: ClientSettings, frames: usize) -> Result<Measured> {
    let stack = load_stack(path, Some(&OnnxInspector)).map_err(|d| anyhow!("{d}"))?;
    let g = Arc::new(Graph::new(&stack, None).map_err(|e| anyhow!("{e}"))?);
    let exe = Workers::drivingagent_exe().map_err(|e| anyhow!(e))?;
    let _workers = Workers::start(&exe, path).map_err(|e| anyhow!(e))?;
    let mut kernel = Kernel::connect_with(&stack, &g, client).map_err(|e| anyhow!("{e}"))?;
    kernel.client.wait_ready(Duration::from_secs(60)).map_err(|e| anyhow!("{e}"))?;
    kernel.open_frames(&g).map_err(|e| anyhow!("frames service: {e}"))?;
    let mut inproc = InProcess::new(&stack, &g).map_err(|e| anyhow!("{e}"))?;
    drivingagent_runtime::worker::pin_to_cores(&[0]).map_err(|e| anyhow!(e))?;
    let family = g.families[0].clone();
    let actions: Vec<Action> =
        (0..g.tools.len()).map(|t| if family.contains(&t) { Action::refresh(1) } else { Action::Skip }).collect();
    let settings = Settings::from_stack(&stack.stack.value.scheduler);
    let mut sk = Scheduler::new(g.clone(), settings.clone(), Box::new(Fixed { actions: actions.clone(), label: "a" }));
    let mut si = Scheduler::new(g.clone(), settings, Box::new(Fixed { actions, label: "a" }));
    let (mut rk, mut ri) = (sk.record(), si.record());
    let (mut k, mut i, mut c) = (Recorder::default(), Recorder::default(), Recorder::default());
    let (mut to, mut back) = (Recorder::default(), Recorder::default());
    // Submit → start per call of the chain, in its order.
    let mut each: Vec<Recorder> = Vec::new();
    let mut src = WorldSource::new(Split::Val, 0..150);
    let mut sf = StreamFrame::default();
    let (mut failed, mut last_failure) = (0usize, None::<String>);
    let indices: Vec<usize> = family.iter().filter_map(|&t| kernel.client.tool_index(&g.tools[t].name)).collect();
    let pids: Vec<u32> = indices.iter().filter_map(|&i| kernel.client.health(i).map(|h| h.pid)).collect();
    let ticks = || pids.iter().map(|&p| crate::idle::cpu_ticks(p).unwrap_or(0)).sum::<u64>();
    let mut cpu_from: Option<(u64, std::time::Instant)> = None;
    for n in 0..frames {
        let Some(f) = src.next_frame()? else { break };
        to_stream(&g, &f, &mut sf).map_err(|e| anyhow!(e))?;
        // Alternate which goes first, so neither always finds the caches the other warmed.
        let order = if n % 2 == 0 { [true, false] } else { [false, true] };
        for through_workers in order {
            if through_workers {
                sk.step(&mut kernel, &sf, &mut rk);
            } else {
                si.step(&mut inproc, &sf, &mut ri);
            }
        }
        if ri.control_field.is_none() {
            return Err(anyhow!("frame {n}: no control output in process ({:?})", ri.outcome));
        }
        // A failed call through the workers is a fault of the runtime, not of the benchmark:
        // counted and named in the report, the frame left out of both latency rows.
        if rk.control_field.is_none() {
            failed += 1;
            let why = sk.state.bank.long.tools.iter().find_map(|t| t.last_error.as_ref().map(|e| e.to_string()));
            last_failure = Some(format!("frame {n}: {}", why.unwrap_or_else(|| format!("{:?}", rk.outcome))));
            continue;
        }
        if n >= 20 {
            cpu_from.get_or_insert_with(|| (ticks(), std::time::Instant::now()));
            k.record_ns(rk.control_path_ns);
            i.record_ns(ri.control_path_ns);
            c.record_ns((rk.measured_ms * 1e6) as u64);
            let (mut t, mut b) = (0u64, 0u64);
            for (pos, call) in rk.trace.calls.iter().enumerate() {
                if let Some(w) = call.worker {
                    let to_worker = w.started_ns.saturating_sub(call.start_ns);
                    if each.len() <= pos {
                        each.resize_with(pos + 1, Recorder::default);
                    }
                    each[pos].record_ns(to_worker);
                    t += to_worker;
                    b += call.end_ns.saturating_sub(w.started_ns + w.service_ns);
                }
            }
            to.record_ns(t);
            back.record_ns(b);
        }
    }
    // SAFETY: sysconf reads a constant of the system; no memory is passed.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64;
    let workers_cpu = cpu_from
        .map_or(0.0, |(t0, at)| 100.0 * ticks().saturating_sub(t0) as f64 / hz / at.elapsed().as_secs_f64().max(1e-9));
    Ok(Measured {
        workers_cpu,
        kernel: k.summary(),
        inproc: i.summary(),
        compute: c.summary(),
        to_workers: to.summary(),
        to_each: each.iter().map(|r| r.summary()).collect(),
        back: back.summary(),
        failed,
        last_failure,
    })
}
