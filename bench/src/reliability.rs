//! Reliability of the whole stack, measured: faults injected into a kernel-mode run of the
//! reference stack (a worker killed with SIGKILL or stopped with SIGSTOP, the supervisor killed)
//! with what every frame got, how long until outputs were fresh again, how long the restart
//! took and whether anything leaked; and a soak run (10 Hz, background refreshes, the world
//! looping) sampling every process's memory, descriptors and threads and `/dev/shm` once a
//! second, beside the control path's p99 per minute.
//!
//! The run is the runner's own `run()` on a thread of this process (the scheduler thread), so
//! the supervisor is a child of this process and the workers its children; faults are sent by
//! signal to the pids the run's diagnostics service names.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, anyhow};
use drivingagent_runner::diag::DiagnosticsReader;
use drivingagent_runner::{Mode, RunOpts, RunReport, Source, run};
use drivingagent_world::scene::Split;
use serde_json::Value;

use crate::svg::{Series, linear};

pub struct Opts {
    pub out: PathBuf,
    pub data: PathBuf,
    pub stack: PathBuf,
    pub quick: bool,
    /// Soak length in minutes (0: no soak).
    pub soak_minutes: f64,
}

/// Frames a second the runs are paced at (a sensor's rate).
const RATE_HZ: f64 = 10.0;

#[derive(Clone, Copy, Debug, PartialEq)]
enum Fault {
    Kill,
    Stop,
    KillSupervisor,
}

struct Case {
    label: String,
    fault: Fault,
    /// The tool whose worker is hit (None: the supervisor).
    tool: Option<String>,
}

#[derive(Default)]
struct Outcome {
    frames: usize,
    expected: usize,
    lost_or_duplicated: usize,
    fallbacks: usize,
    degraded: usize,
    /// Frames from the fault until the tool's output (and the control output) was fresh again.
    frames_to_fresh: Option<usize>,
    /// Fault → the replacement worker(s) reported ready (diagnostics).
    restart_ms: Option<f64>,
    leaked_processes: usize,
    shm_files_delta: i64,
    note: String,
}

fn kernel_opts(o: &Opts, out: &Path, max_frames: usize) -> RunOpts {
    let mut r = RunOpts::new(o.stack.clone(), Source::World { split: Split::Val, scenes: 0..usize::MAX });
    r.mode = Mode::Kernel;
    r.rate_hz = Some(RATE_HZ);
    r.repeat = true;
    r.max_frames = Some(max_frames);
    r.out = Some(out.to_path_buf());
    r.diagnostics_hz = 50.0;
    r
}

/// Newest diagnostics snapshot (None before the first).
fn snapshot(reader: &mut DiagnosticsReader) -> Option<Value> {
    reader.latest().ok().flatten().filter(|v| v["pid"].as_u64() == Some(std::process::id() as u64))
}

fn tool_entry<'a>(snap: &'a Value, tool: &str) -> Option<&'a Value> {
    snap["tools"].as_array()?.iter().find(|t| t["name"] == tool)
}

/// Every live process (not a zombie) with its parent.
fn processes() -> Vec<(u32, u32)> {
    let mut v = Vec::new();
    for e in std::fs::read_dir("/proc").into_iter().flatten().flatten() {
        let Some(pid) = e.file_name().to_str().and_then(|s| s.parse::<u32>().ok()) else { continue };
        let Ok(stat) = std::fs::read_to_string(e.path().join("stat")) else { continue };
        let Some(i) = stat.rfind(')') else { continue };
        let rest = &stat[i + 2..];
        if rest.starts_with('Z') {
            continue;
        }
        if let Some(pp) = rest.split(' ').nth(1).and_then(|s| s.parse().ok()) {
            v.push((pid, pp));
        }
    }
    v
}

/// Descendants of `root` (children, their children, …), each with its parent, from one
/// reading of `/proc`.
fn descendants(root: u32) -> Vec<(u32, u32)> {
    let all = processes();
    let mut out: Vec<(u32, u32)> = Vec::new();
    let mut frontier = vec![root];
    while let Some(p) = frontier.pop() {
        for &(c, pp) in &all {
            if pp == p && !out.iter().any(|&(o, _)| o == c) {
                out.push((c, pp));
                frontier.push(c);
            }
        }
    }
    out
}

fn cmdline(pid: u32) -> String {
    std::fs::read(format!("/proc/{pid}/cmdline"))
        .map(|b| String::from_utf8_lossy(&b).replace('\0', " "))
        .unwrap_or_default()
}

/// Files in `/dev/shm` and the bytes they hold (allocated blocks).
fn shm_usage() -> (usize, u64) {
    use std::os::unix::fs::MetadataExt;
    let mut files = 0;
    let mut bytes = 0;
    for e in std::fs::read_dir("/dev/shm").into_iter().flatten().flatten() {
        if let Ok(m) = e.metadata() {
            files += 1;
            bytes += m.blocks() * 512;
        }
    }
    (files, bytes)
}

fn read_frames(dir: &Path) -> anyhow::Result<(Vec<String>, Vec<csv::StringRecord>)> {
    let mut rd = csv::Reader::from_path(dir.join("frames.csv")).context("frames.csv")?;
    let header: Vec<String> = rd.headers()?.iter().map(String::from).collect();
    let rows = rd.records().collect::<Result<Vec<_>, _>>()?;
    Ok((header, rows))
}

fn run_thread(opts: RunOpts) -> std::thread::JoinHandle<Result<RunReport, String>> {
    std::thread::spawn(move || run(&opts))
}

fn wait_snapshot(
    reader: &mut DiagnosticsReader,
    h: &std::thread::JoinHandle<Result<RunReport, String>>,
    frames: u64,
) -> anyhow::Result<Value> {
    let t0 = Instant::now();
    loop {
        if let Some(s) = snapshot(reader)
            && s["frames"].as_u64().unwrap_or(0) >= frames
        {
            return Ok(s);
        }
        if h.is_finished() {
            return Err(anyhow!("the run ended before frame {frames}"));
        }
        if t0.elapsed() > Duration::from_secs(180) {
            return Err(anyhow!("no frame {frames} after 180 s"));
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

fn fault_case(o: &Opts, stack_name: &str, case: &Case, dir: &Path) -> anyhow::Result<Outcome> {
    let warm = 40usize;
    // Frames after the fault: a hang is detected and its worker replaced in ~1.4 s (14 frames).
    let after = if o.quick { 45 } else { 120 };
    let expected = warm + after;
    let (shm_files0, _) = shm_usage();
    let mut reader = DiagnosticsReader::open(stack_name).map_err(|e| anyhow!("{e}"))?;
    let h = run_thread(kernel_opts(o, dir, expected));
    let snap = wait_snapshot(&mut reader, &h, warm as u64)?;
    let me = std::process::id();
    let supervisor =
        descendants(me).into_iter().find(|&(p, pp)| pp == me && cmdline(p).contains(" up ")).map(|(p, _)| p);
    let (target, old_pids): (u32, Vec<u32>) = match &case.tool {
        Some(t) => {
            let pid =
                tool_entry(&snap, t).and_then(|e| e["pid"].as_u64()).ok_or_else(|| anyhow!("no pid for {t}"))? as u32;
            (pid, vec![pid])
        }
        None => {
            let sup = supervisor.ok_or_else(|| anyhow!("no supervisor process found"))?;
            let pids =
                snap["tools"].as_array().into_iter().flatten().filter_map(|t| t["pid"].as_u64()).map(|p| p as u32);
            (sup, pids.collect())
        }
    };
    let fault_frame = snap["frames"].as_u64().unwrap_or(0) as usize;
    let t_fault = Instant::now();
    let sig = if case.fault == Fault::Stop { libc::SIGSTOP } else { libc::SIGKILL };
    // SAFETY: signalling a process of the stack this benchmark started.
    unsafe { libc::kill(target as i32, sig) };
    // Restart: every hit worker replaced by a new process that reports ready.
    let mut restart_ms = None;
    while !h.is_finished() {
        if let Some(s) = snapshot(&mut reader) {
            let tools: Vec<&Value> = s["tools"].as_array().into_iter().flatten().collect();
            let up = |e: &&&Value| e["state"] == "ready" || e["state"] == "busy";
            let replaced = match &case.tool {
                Some(t) => tools
                    .iter()
                    .filter(|e| e["name"] == t.as_str())
                    .all(|e| e["pid"].as_u64().is_some_and(|p| p as u32 != target) && up(&e)),
                None => {
                    tools.iter().all(|e| e["pid"].as_u64().is_some_and(|p| !old_pids.contains(&(p as u32))) && up(&e))
                }
            };
            if replaced {
                restart_ms = Some(t_fault.elapsed().as_secs_f64() * 1e3);
                break;
            }
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    let report = h.join().map_err(|_| anyhow!("the run panicked"))?.map_err(|e| anyhow!("{}: {e}", case.label))?;
    if case.fault == Fault::Stop {
        // SAFETY: as above; the supervisor has normally killed the hung worker already.
        unsafe { libc::kill(target as i32, libc::SIGCONT) };
    }
    // Leaks: nothing of the stack left running, /dev/shm back to where it was (this
    // benchmark's own diagnostics reader closed first: its segments are not the stack's).
    drop(reader);
    let t0 = Instant::now();
    let mut left = descendants(me);
    while !left.is_empty() && t0.elapsed() < Duration::from_secs(10) {
        std::thread::sleep(Duration::from_millis(50));
        left = descendants(me);
    }
    let (shm_files1, _) = shm_usage();
    let (header, rows) = read_frames(dir)?;
    let col = |name: &str| header.iter().position(|h| h == name);
    let control = col("control_from").ok_or_else(|| anyhow!("frames.csv has no control_from"))?;
    let tool_col = case.tool.as_deref().and_then(col);
    let ids: Vec<u64> = rows.iter().filter_map(|r| r[0].parse().ok()).collect();
    let bad_steps = ids.windows(2).filter(|w| !(w[1] == w[0] + 1 || w[1] < w[0])).count();
    let fresh = |r: &csv::StringRecord| -> bool {
        r[control] != *"fallback"
            && tool_col.is_none_or(|c| {
                let v = &r[c];
                (v == "R" || v == "D" || v == "U") && !v.contains('(')
            })
    };
    // "Fresh again": the first frame after the fault from which the tool's output (inline: it
    // ran; async: a refresh was dispatched or its held output reused inside its validity) and
    // the control output are fresh, having first been degraded.
    let from = fault_frame.min(rows.len());
    let first_bad = rows[from..].iter().position(|r| !fresh(r)).map(|i| from + i);
    let frames_to_fresh = match first_bad {
        None => Some(0),
        Some(b) => rows[b..].iter().position(fresh).map(|i| b + i - fault_frame),
    };
    let degraded = tool_col.map_or(0, |c| rows.iter().filter(|r| r[c].contains('(')).count());
    Ok(Outcome {
        frames: rows.len(),
        expected,
        lost_or_duplicated: expected.abs_diff(rows.len()) + bad_steps,
        fallbacks: rows.iter().filter(|r| r[control] == *"fallback").count(),
        degraded,
        frames_to_fresh,
        restart_ms,
        leaked_processes: left.len(),
        shm_files_delta: shm_files1 as i64 - shm_files0 as i64,
        note: if report.supervisor_restarts > 0 {
            format!("supervisor restarted {}×", report.supervisor_restarts)
        } else {
            String::new()
        },
    })
}

/// One second's sample of a process.
#[derive(Clone, Copy, Default)]
struct ProcSample {
    rss_kib: u64,
    fds: u64,
    threads: u64,
}

fn proc_sample(pid: u32) -> Option<ProcSample> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let field = |name: &str| -> u64 {
        status
            .lines()
            .find(|l| l.starts_with(name))
            .and_then(|l| l.split_whitespace().nth(1))
            .and_then(|v| v.parse().ok())
            .unwrap_or(0)
    };
    let fds = std::fs::read_dir(format!("/proc/{pid}/fd")).map(|d| d.count() as u64).unwrap_or(0);
    Some(ProcSample { rss_kib: field("VmRSS:"), fds, threads: field("Threads:") })
}

/// What a process holds: its threads' names and its descriptors' targets, sorted.
fn holdings(pid: u32) -> (Vec<String>, Vec<String>) {
    let names = |dir: String, f: &dyn Fn(&std::path::Path) -> Option<String>| -> Vec<String> {
        let mut v: Vec<String> =
            std::fs::read_dir(dir).into_iter().flatten().flatten().filter_map(|e| f(&e.path())).collect();
        v.sort();
        v
    };
    let threads = names(format!("/proc/{pid}/task"), &|p| {
        std::fs::read_to_string(p.join("comm")).ok().map(|s| s.trim().to_string())
    });
    let fds = names(format!("/proc/{pid}/fd"), &|p| std::fs::read_link(p).ok().map(|l| l.display().to_string()));
    (threads, fds)
}

/// The entries of `now` beyond those of `then` (multisets; in `now`'s order), counted by name.
fn beyond(then: &[String], now: &[String]) -> String {
    let mut extra: Vec<(String, usize)> = Vec::new();
    let mut rest = then.to_vec();
    for n in now {
        if let Some(i) = rest.iter().position(|t| t == n) {
            rest.swap_remove(i);
        } else if let Some(e) = extra.iter_mut().find(|e| e.0 == *n) {
            e.1 += 1;
        } else {
            extra.push((n.clone(), 1));
        }
    }
    let gone = rest.len();
    let mut words: Vec<String> =
        extra.iter().map(|(n, k)| if *k > 1 { format!("`{n}` ×{k}") } else { format!("`{n}`") }).collect();
    if gone > 0 {
        words.push(format!("{gone} of the earlier gone"));
    }
    if words.is_empty() { "none by name".into() } else { words.join(", ") }
}

/// What is new by name ([`beyond`]), or that the extra entries were gone again when they were
/// listed (a moment after the count saw them): `count` is the reference's.
fn named_or_gone(then: &[String], now: &[String], count: u64) -> String {
    if now.len() as u64 <= count { "gone again before they could be listed".into() } else { beyond(then, now) }
}

/// A process's counts and what it holds by name ([`holdings`]) at the reference moment.
type Held = (ProcSample, Vec<String>, Vec<String>);

/// A process that held more threads or descriptors than at the reference moment.
struct Transient {
    t_s: f64,
    pid: u32,
    who: String,
    threads: (u64, u64),
    fds: (u64, u64),
    new_threads: String,
    new_fds: String,
}

/// A process of the stack in a few words: `worker <tool>`, `supervisor`, `scheduler`.
fn role_of(cmdline: &str, is_me: bool) -> String {
    let words: Vec<&str> = cmdline.split_whitespace().collect();
    let after = |flag: &str| words.iter().position(|w| *w == flag).and_then(|i| words.get(i + 1));
    match (is_me, words.get(1).copied()) {
        (true, _) => "scheduler".into(),
        (false, Some("worker")) => format!("worker {}", after("--tool").unwrap_or(&"?")),
        (false, Some("up")) => "supervisor".into(),
        _ => words.iter().take(3).copied().collect::<Vec<_>>().join(" "),
    }
}

/// Transients recorded at most (each one reads the process's descriptors).
const MAX_TRANSIENTS: usize = 20;

struct SoakRow {
    t_s: f64,
    /// Per role (scheduler = this process, supervisor, workers summed).
    roles: [ProcSample; 3],
    workers: usize,
    shm_bytes: u64,
}

const ROLES: [&str; 3] = ["scheduler", "supervisor", "workers (sum)"];

fn soak(o: &Opts, dir: &Path) -> anyhow::Result<String> {
    let frames = (o.soak_minutes * 60.0 * RATE_HZ).round() as usize;
    let mut r = kernel_opts(o, dir, frames);
    r.diagnostics_hz = 10.0;
    let me = std::process::id();
    let h = run_thread(r);
    let t0 = Instant::now();
    let mut rows: Vec<SoakRow> = Vec::new();
    let mut next = t0;
    let mut access: Option<String> = None;
    // Every process's threads and descriptors by name, once the stack has settled: a sample
    // above them names what is new (a count alone cannot say what grew).
    let planned_s = o.soak_minutes * 60.0;
    let reference_s = (planned_s * 0.2).max(30.0).min(planned_s * 0.5);
    let mut reference: Option<(f64, std::collections::HashMap<u32, Held>)> = None;
    let mut transients: Vec<Transient> = Vec::new();
    while !h.is_finished() {
        if access.is_none() && t0.elapsed() > Duration::from_secs(8) {
            access = Some(access_check(me));
        }
        let mut roles = [ProcSample::default(); 3];
        let mut workers = 0;
        let add = |a: &mut ProcSample, b: ProcSample| {
            a.rss_kib += b.rss_kib;
            a.fds += b.fds;
            a.threads += b.threads;
        };
        // Each process of the stack, read once a sample: (pid, role, its counts).
        let procs: Vec<(u32, usize, ProcSample)> = std::iter::once((me, 0))
            .chain(descendants(me).into_iter().map(|(p, pp)| (p, if pp == me { 1 } else { 2 })))
            .filter_map(|(p, role)| proc_sample(p).map(|s| (p, role, s)))
            .collect();
        for &(_, role, s) in &procs {
            add(&mut roles[role], s);
            workers += (role == 2) as usize;
        }
        let t_s = t0.elapsed().as_secs_f64();
        match &reference {
            None if t_s >= reference_s => {
                let held = procs
                    .iter()
                    .map(|&(p, _, s)| {
                        let (th, fd) = holdings(p);
                        (p, (s, th, fd))
                    })
                    .collect();
                reference = Some((t_s, held));
            }
            Some((_, held)) => {
                for &(p, _, now) in &procs {
                    let Some((r, th0, fd0)) = held.get(&p) else { continue };
                    if (now.threads > r.threads || now.fds > r.fds) && transients.len() < MAX_TRANSIENTS {
                        let (th, fd) = holdings(p);
                        transients.push(Transient {
                            t_s,
                            pid: p,
                            who: role_of(&cmdline(p), p == me),
                            threads: (r.threads, now.threads),
                            fds: (r.fds, now.fds),
                            new_threads: named_or_gone(th0, &th, r.threads),
                            new_fds: named_or_gone(fd0, &fd, r.fds),
                        });
                    }
                }
            }
            None => {}
        }
        rows.push(SoakRow { t_s, roles, workers, shm_bytes: shm_usage().1 });
        next += Duration::from_secs(1);
        if let Some(w) = next.checked_duration_since(Instant::now()) {
            std::thread::sleep(w);
        }
    }
    let report = h.join().map_err(|_| anyhow!("the soak run panicked"))?.map_err(|e| anyhow!("soak: {e}"))?;
    let access = access.unwrap_or_else(|| access_check(me));
    // The last samples can fall after the last frame, while the stack stops (the run thread
    // has not returned yet but its workers are exiting, closing descriptors and segments
    // before the processes go): they measure the shutdown, not the steady state. Keep the
    // samples from the first with every worker up to the paced run's length after it, and
    // none with fewer workers than the run had at the end.
    let most = rows.iter().map(|r| r.workers).max().unwrap_or(0);
    if let Some(up) = rows.iter().find(|r| r.workers == most).map(|r| r.t_s) {
        let end = up + frames as f64 / RATE_HZ;
        rows.retain(|r| r.t_s <= end);
    }
    while rows.last().is_some_and(|r| r.workers < most) {
        rows.pop();
    }
    let mut csv = String::from(
        "t_s,scheduler_rss_kib,scheduler_fds,scheduler_threads,supervisor_rss_kib,supervisor_fds,supervisor_threads,workers_rss_kib,workers_fds,workers_threads,workers,shm_bytes\n",
    );
    for r in &rows {
        let [a, b, c] = r.roles;
        csv += &format!(
            "{:.1},{},{},{},{},{},{},{},{},{},{},{}\n",
            r.t_s,
            a.rss_kib,
            a.fds,
            a.threads,
            b.rss_kib,
            b.fds,
            b.threads,
            c.rss_kib,
            c.fds,
            c.threads,
            r.workers,
            r.shm_bytes
        );
    }
    std::fs::write(o.data.join("soak.csv"), csv)?;
    // Flatness after warm-up (the first fifth, at least 30 s): the spread of each quantity
    // relative to its median.
    let warm_s = (rows.last().map_or(0.0, |r| r.t_s) * 0.2).max(30.0).min(rows.last().map_or(0.0, |r| r.t_s) * 0.5);
    let after: Vec<&SoakRow> = rows.iter().filter(|r| r.t_s >= warm_s).collect();
    let spread = |f: &dyn Fn(&SoakRow) -> f64| -> (f64, f64, f64) {
        let mut v: Vec<f64> = after.iter().map(|r| f(r)).collect();
        v.sort_by(f64::total_cmp);
        if v.is_empty() {
            return (0.0, 0.0, 0.0);
        }
        let med = v[v.len() / 2];
        let (lo, hi) = (v[0], v[v.len() - 1]);
        (med, lo, hi)
    };
    let mut md = format!(
        "### Soak\n\n`run --kernel --rate {RATE_HZ} --repeat` for {:.1} min ({} frames, the world's val split looping, the stack's own policy with its background refreshes), every process sampled once a second ({} samples; warm-up = the first {warm_s:.0} s). Flat = every sample after warm-up within ±5 % of the median (a count that must not grow — descriptors, threads, workers — within ±5 % or ±1).\n\n| quantity | median after warm-up | min | max | flat |\n|---|---|---|---|---|\n",
        o.soak_minutes,
        report.summary.frames,
        rows.len()
    );
    let mut all_flat = true;
    let mut line = |name: &str, unit: &str, f: &dyn Fn(&SoakRow) -> f64, count: bool| {
        let (med, lo, hi) = spread(f);
        let tol = if count { (med * 0.05).max(1.0) } else { med * 0.05 };
        let flat = hi - med <= tol && med - lo <= tol;
        all_flat &= flat;
        md += &format!("| {name} | {med:.1} {unit} | {lo:.1} | {hi:.1} | {} |\n", if flat { "yes" } else { "**no**" });
    };
    for (k, role) in ROLES.iter().enumerate() {
        line(&format!("{role} RSS"), "MiB", &|r| r.roles[k].rss_kib as f64 / 1024.0, false);
        line(&format!("{role} open fds"), "", &|r| r.roles[k].fds as f64, true);
        line(&format!("{role} threads"), "", &|r| r.roles[k].threads as f64, true);
    }
    line("worker processes", "", &|r| r.workers as f64, true);
    line("/dev/shm allocated", "MiB", &|r| r.shm_bytes as f64 / (1 << 20) as f64, false);
    // Control path p99 per minute (per tenth of the run when shorter than 10 min).
    let mut trd = csv::Reader::from_path(dir.join("timing.csv")).context("soak timing.csv")?;
    let cp: Vec<f64> = trd.records().filter_map(|r| r.ok()?.get(1)?.parse().ok()).collect();
    let chunk = ((60.0 * RATE_HZ) as usize).min((cp.len() / 10).max(1));
    let (mut p50s, mut p99s) = (Vec::new(), Vec::new());
    for (i, c) in cp.chunks(chunk).enumerate() {
        if c.len() < chunk / 2 {
            break;
        }
        let mut v = c.to_vec();
        v.sort_by(f64::total_cmp);
        let at = |q: f64| quantile_ms(&v, q);
        let t_min = (i * chunk) as f64 / RATE_HZ / 60.0;
        p50s.push((t_min, at(0.5)));
        p99s.push((t_min, at(0.99)));
    }
    // Drift = the tail growing over the run. A minute's p99 is its 6th-worst frame, so one
    // busy minute moves it by half (the full run at b2b643c: 7.5 ... 17.9 ms with no order);
    // the verdict pools the frames after warm-up into two halves (each p99 then rests on
    // ~24 frames) and compares them. The Theil-Sen trend of the slices is shown beside it.
    let settled: Vec<(f64, f64)> = p99s.iter().copied().filter(|p| p.0 * 60.0 >= warm_s).collect();
    let trend = soak_drift(&settled);
    let after_warm = &cp[((warm_s * RATE_HZ) as usize).min(cp.len())..];
    let growth = tail_growth(after_warm);
    md += &format!(
        "\nControl path after warm-up, in two halves of {} frames: p50 {:.2} → {:.2} ms, p99 {:.2} → {:.2} ms (× {:.2}): {}. Per {:.1}-min slice (`soak_p99.svg`, p50 and p99) the p99 ranges {:.2} … {:.2} ms, trend (Theil-Sen) {}.\n\n{}\n\n",
        after_warm.len() / 2,
        growth.p50.0,
        growth.p50.1,
        growth.p99.0,
        growth.p99.1,
        growth.ratio(),
        if growth.ratio() <= 1.0 + DRIFT_TOL {
            format!("**the tail does not grow** (within × {:.2})", 1.0 + DRIFT_TOL)
        } else {
            format!("**the tail grows** (beyond × {:.2})", 1.0 + DRIFT_TOL)
        },
        chunk as f64 / RATE_HZ / 60.0,
        settled.iter().map(|p| p.1).fold(f64::INFINITY, f64::min),
        settled.iter().map(|p| p.1).fold(0.0, f64::max),
        trend.map_or("— (too few slices)".into(), |d| format!(
            "{:+.3} ms/min, {:+.0} % of the median ({:.2} ms) over the run",
            d.slope_ms_per_min,
            d.relative * 100.0,
            d.median_ms
        )),
        if all_flat { "Every quantity stayed flat." } else { "**Not every quantity stayed flat** (marked above)." }
    );
    md += &match (&reference, transients.is_empty()) {
        (None, _) => "No reference of what each process holds was taken (the run ended first).\n\n".to_string(),
        (Some((t_ref, _)), true) => format!(
            "No process of the stack ever held more threads or descriptors than at {t_ref:.0} s (each one's threads and descriptors listed by name then).\n\n"
        ),
        (Some((t_ref, _)), false) => {
            let mut m = format!(
                "Samples where a process held more threads or descriptors than at {t_ref:.0} s, with what was new by name (threads by `comm`, descriptors by target){}:\n\n| t (s) | process | threads | fds | new threads | new descriptors |\n|---|---|---|---|---|---|\n",
                if transients.len() == MAX_TRANSIENTS {
                    format!(", the first {MAX_TRANSIENTS}")
                } else {
                    String::new()
                }
            );
            for t in &transients {
                m += &format!(
                    "| {:.0} | `{}` (pid {}) | {} → {} | {} → {} | {} | {} |\n",
                    t.t_s, t.who, t.pid, t.threads.0, t.threads.1, t.fds.0, t.fds.1, t.new_threads, t.new_fds
                );
            }
            m + "\n"
        }
    };
    let series = |f: &dyn Fn(&SoakRow, usize) -> f64| -> Vec<Series> {
        (0..3)
            .map(|k| Series { name: ROLES[k].into(), points: rows.iter().map(|r| (r.t_s / 60.0, f(r, k))).collect() })
            .collect()
    };
    std::fs::write(
        o.out.join("soak_rss.svg"),
        linear("RSS per role", "minutes", "MiB", &series(&|r, k| r.roles[k].rss_kib as f64 / 1024.0)),
    )?;
    std::fs::write(
        o.out.join("soak_fds.svg"),
        linear("open file descriptors", "minutes", "fds", &series(&|r, k| r.roles[k].fds as f64)),
    )?;
    std::fs::write(
        o.out.join("soak_threads.svg"),
        linear("threads", "minutes", "threads", &series(&|r, k| r.roles[k].threads as f64)),
    )?;
    std::fs::write(
        o.out.join("soak_shm.svg"),
        linear(
            "/dev/shm allocated",
            "minutes",
            "MiB",
            &[Series {
                name: "/dev/shm".into(),
                points: rows.iter().map(|r| (r.t_s / 60.0, r.shm_bytes as f64 / (1 << 20) as f64)).collect(),
            }],
        ),
    )?;
    std::fs::write(
        o.out.join("soak_p99.svg"),
        linear(
            "control path per slice",
            "minutes",
            "ms",
            &[Series { name: "p50".into(), points: p50s }, Series { name: "p99".into(), points: p99s }],
        ),
    )?;
    md += "![RSS](soak_rss.svg)\n![fds](soak_fds.svg)\n![threads](soak_threads.svg)\n![shm](soak_shm.svg)\n![p99](soak_p99.svg)\n\n";
    md += &access;
    Ok(md)
}

/// Who may talk to the running stack: the modes of its iceoryx2 files, and read / write /
/// signal attempts made as uid 65534 (`nobody`) beside the same attempts as this user.
fn access_check(me: u32) -> String {
    use std::os::unix::fs::PermissionsExt;
    use std::os::unix::process::CommandExt;
    let mut md = String::from("### Who may talk to a stack\n\n");
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } != 0 {
        md += "Not measured: running a process as another user needs root (`tests/tests/access.rs` skips likewise).\n";
        return md;
    }
    let shm: Vec<PathBuf> = std::fs::read_dir("/dev/shm")
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.file_name().is_some_and(|n| n.to_string_lossy().starts_with("iox2_")))
        .collect();
    let open: Vec<String> = shm
        .iter()
        .filter(|p| std::fs::metadata(p).is_ok_and(|m| m.permissions().mode() & 0o077 != 0))
        .map(|p| p.file_name().unwrap_or_default().to_string_lossy().into_owned())
        .collect();
    let worker = descendants(me).into_iter().map(|(p, _)| p).find(|&p| cmdline(p).contains(" worker ")).unwrap_or(0);
    let mut script = String::new();
    for f in shm.iter().filter(|p| !p.to_string_lossy().ends_with(".global_mgmt")) {
        let f = f.display();
        script += &format!("cat '{f}' >/dev/null 2>&1 && echo read\n( : >> '{f}' ) 2>/dev/null && echo write\n");
    }
    script += "ls /tmp/iceoryx2/services >/dev/null 2>&1 && echo list\n";
    script += &format!("kill -0 {worker} 2>/dev/null && echo signal\nexit 0\n");
    let count = |out: &str, what: &str| out.lines().filter(|l| *l == what).count();
    let owner = std::process::Command::new("sh").arg("-c").arg(&script).output();
    let nobody = std::process::Command::new("sh").arg("-c").arg(&script).uid(65534).gid(65534).output();
    let (Ok(owner), Ok(nobody)) = (owner, nobody) else {
        md += "Not measured: could not start `sh`.\n";
        return md;
    };
    let (o, n) = (String::from_utf8_lossy(&owner.stdout), String::from_utf8_lossy(&nobody.stdout));
    let files = shm.len().saturating_sub(shm.iter().filter(|p| p.to_string_lossy().ends_with(".global_mgmt")).count());
    md += &format!(
        "During the soak run: {} iceoryx2 files in `/dev/shm`; open to group or others: {}. The same attempts as the stack's user and as uid 65534 (`nobody`):\n\n| attempt | stack's user | nobody |\n|---|---|---|\n| read a segment | {} of {files} | {} of {files} |\n| write a segment | {} of {files} | {} of {files} |\n| list `/tmp/iceoryx2/services` | {} | {} |\n| signal a worker | {} | {} |\n\nAll of a stack's segments are owner-only (iceoryx2's default build); `{}` is iceoryx2's own global management segment (16 bytes, no stack data). The test that asserts it: `tests/tests/access.rs`.\n",
        shm.len(),
        if open.is_empty() {
            "none".to_string()
        } else {
            open.iter().map(|f| format!("`{f}`")).collect::<Vec<_>>().join(", ")
        },
        count(&o, "read"),
        count(&n, "read"),
        count(&o, "write"),
        count(&n, "write"),
        if count(&o, "list") > 0 { "yes" } else { "no" },
        if count(&n, "list") > 0 { "**yes**" } else { "no" },
        if count(&o, "signal") > 0 { "yes" } else { "no" },
        if count(&n, "signal") > 0 { "**yes**" } else { "no" },
        "*.global_mgmt"
    );
    md
}

pub fn bench(o: &Opts) -> anyhow::Result<()> {
    std::fs::create_dir_all(&o.data)?;
    let base = o.data.join("reliability");
    std::fs::create_dir_all(&base)?;
    let stack = drivingagent_schemas::load_stack(&o.stack, None).map_err(|d| anyhow!("{d}"))?;
    let stack_name = stack.stack.value.name.clone();
    let g = drivingagent_scheduler::Graph::new(&stack, None).map_err(|e| anyhow!("{e}"))?;
    // The inline planner: the producer of the preferred control field; the async tool: the
    // first asynchronous one; the reused tool: the one the run's policy reuses most, read from
    // a short first run.
    let planner = g.fields[g.control[0]]
        .producer
        .map(|t| g.tools[t].name.clone())
        .ok_or_else(|| anyhow!("no control producer"))?;
    let async_tool = g
        .tools
        .iter()
        .find(|t| t.class == drivingagent_schemas::ExecutionClass::Async)
        .map(|t| t.name.clone())
        .ok_or_else(|| anyhow!("the stack has no asynchronous tool"))?;
    let probe_dir = base.join("probe");
    let mut r = kernel_opts(o, &probe_dir, 60);
    r.diagnostics_hz = 0.0;
    let probe = run(&r).map_err(|e| anyhow!("probe run: {e}"))?;
    let reused = (0..g.tools.len())
        .filter(|&t| g.tools[t].name != planner && g.tools[t].name != async_tool)
        .max_by_key(|&t| probe.summary.reused[t])
        .filter(|&t| probe.summary.reused[t] > 0)
        .map(|t| g.tools[t].name.clone());
    let mut cases = vec![
        Case { label: format!("SIGKILL inline planner `{planner}`"), fault: Fault::Kill, tool: Some(planner.clone()) },
        Case {
            label: format!("SIGKILL async tool `{async_tool}`"),
            fault: Fault::Kill,
            tool: Some(async_tool.clone()),
        },
    ];
    if let Some(t) = &reused {
        cases.push(Case { label: format!("SIGKILL reused tool `{t}`"), fault: Fault::Kill, tool: Some(t.clone()) });
    }
    cases.push(Case {
        label: format!("SIGSTOP inline planner `{planner}` (hang)"),
        fault: Fault::Stop,
        tool: Some(planner.clone()),
    });
    cases.push(Case {
        label: format!("SIGSTOP async tool `{async_tool}` (hang)"),
        fault: Fault::Stop,
        tool: Some(async_tool.clone()),
    });
    if let Some(t) = &reused {
        cases.push(Case {
            label: format!("SIGSTOP reused tool `{t}` (hang)"),
            fault: Fault::Stop,
            tool: Some(t.clone()),
        });
    }
    cases.push(Case { label: "SIGKILL the supervisor".into(), fault: Fault::KillSupervisor, tool: None });

    let mut md = format!(
        "## Reliability\n\n### Faults during a run\n\nKernel mode, `{}` with its own policy, paced at {RATE_HZ} Hz (`run --kernel --rate {RATE_HZ} --repeat`); after 40 frames one fault, then the run goes on to its frame count. *Frames* = logged / due (a frame lost or logged twice would show); *fallback* = frames whose control output was the held fallback (flagged `control_from = fallback`); *degraded* = frames where the hit tool's action was degraded (Refresh → Reuse → Skip, reason in `frames.csv`); *fresh after* = frames from the fault until the tool's output and the control output were fresh again (× {:.0} ms); *restart* = fault → the replacement worker reported ready (from the diagnostics service at 50 Hz); *leaks* = processes of the stack still alive after the run, and files in `/dev/shm` beyond those before it.{}\n\n| fault | frames | fallback | degraded | fresh after | restart (ms) | leaks (processes / shm files) | note |\n|---|---|---|---|---|---|---|---|\n",
        o.stack.display(),
        1000.0 / RATE_HZ,
        if reused.is_none() {
            " The policy reused no tool in the probe run, so there is no reused-tool row."
        } else {
            ""
        }
    );
    let mut csv = String::from(
        "fault,frames,expected,lost_or_duplicated,fallbacks,degraded,frames_to_fresh,restart_ms,leaked_processes,shm_files_delta\n",
    );
    let mut total_lost = 0;
    for (i, c) in cases.iter().enumerate() {
        eprintln!("reliability: {}", c.label);
        let dir = base.join(format!("fault-{i}"));
        let r = fault_case(o, &stack_name, c, &dir)?;
        total_lost += r.lost_or_duplicated;
        md += &format!(
            "| {} | {} / {} | {} | {} | {} | {} | {} / {:+} | {} |\n",
            c.label,
            r.frames,
            r.expected,
            r.fallbacks,
            r.degraded,
            r.frames_to_fresh.map_or("never".into(), |f| format!("{f} frames")),
            r.restart_ms.map_or("—".into(), |m| format!("{m:.0}")),
            r.leaked_processes,
            r.shm_files_delta,
            r.note
        );
        csv += &format!(
            "\"{}\",{},{},{},{},{},{},{},{},{}\n",
            c.label,
            r.frames,
            r.expected,
            r.lost_or_duplicated,
            r.fallbacks,
            r.degraded,
            r.frames_to_fresh.map_or(String::new(), |f| f.to_string()),
            r.restart_ms.map_or(String::new(), |m| format!("{m:.1}")),
            r.leaked_processes,
            r.shm_files_delta
        );
    }
    std::fs::write(o.data.join("reliability_faults.csv"), csv)?;
    md += &format!(
        "\n{}\n\n",
        if total_lost == 0 {
            "Every frame of every run got a control output and was logged once.".to_string()
        } else {
            format!("**{total_lost} frame(s) lost or duplicated** across the runs (see `data/reliability_faults.csv`).")
        }
    );
    if o.soak_minutes > 0.0 {
        eprintln!("reliability: soak for {} min", o.soak_minutes);
        md += &soak(o, &base.join("soak"))?;
    }
    std::fs::write(o.out.join("reliability.md"), md)?;
    Ok(())
}

/// How much the soak's control-path p99 may grow from the first half of the run (after
/// warm-up) to the second and still count as not drifting.
const DRIFT_TOL: f64 = 0.25;

/// The control path's p50 and p99 (ms) in the first and the second half of `us`.
#[derive(Clone, Copy, Debug)]
struct TailGrowth {
    p50: (f64, f64),
    p99: (f64, f64),
}

impl TailGrowth {
    fn ratio(&self) -> f64 {
        if self.p99.0 > 0.0 { self.p99.1 / self.p99.0 } else { f64::NAN }
    }
}

/// Quantile `q` of sorted microseconds, in ms (0 for none).
fn quantile_ms(sorted: &[f64], q: f64) -> f64 {
    sorted.get(((sorted.len() as f64 * q) as usize).min(sorted.len().saturating_sub(1))).map_or(0.0, |x| x / 1e3)
}

fn tail_growth(us: &[f64]) -> TailGrowth {
    let q = |v: &[f64], q: f64| {
        let mut v = v.to_vec();
        v.sort_by(f64::total_cmp);
        quantile_ms(&v, q)
    };
    let (a, b) = us.split_at(us.len() / 2);
    TailGrowth { p50: (q(a, 0.5), q(b, 0.5)), p99: (q(a, 0.99), q(b, 0.99)) }
}

#[derive(Clone, Copy, Debug)]
struct Drift {
    slope_ms_per_min: f64,
    median_ms: f64,
    /// slope × the slices' time span / median.
    relative: f64,
}

/// The Theil-Sen trend of `(minute, ms)` points; `None` with fewer than three.
fn soak_drift(points: &[(f64, f64)]) -> Option<Drift> {
    if points.len() < 3 {
        return None;
    }
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        let n = v.len();
        if n % 2 == 1 { v[n / 2] } else { (v[n / 2 - 1] + v[n / 2]) / 2.0 }
    };
    let mut slopes = Vec::new();
    for (i, a) in points.iter().enumerate() {
        for b in &points[i + 1..] {
            if b.0 > a.0 {
                slopes.push((b.1 - a.1) / (b.0 - a.0));
            }
        }
    }
    let slope = median(slopes);
    let median_ms = median(points.iter().map(|p| p.1).collect());
    let span = points[points.len() - 1].0 - points[0].0;
    Some(Drift {
        slope_ms_per_min: slope,
        median_ms,
        relative: if median_ms > 0.0 { slope * span / median_ms } else { 0.0 },
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn beyond_names_what_is_new_and_counts_repeats() {
        let v = |xs: &[&str]| xs.iter().map(|x| x.to_string()).collect::<Vec<_>>();
        let then = v(&["a", "b", "b"]);
        assert_eq!(beyond(&then, &v(&["a", "b", "b", "c", "c", "d"])), "`c` ×2, `d`");
        assert_eq!(beyond(&then, &v(&["a", "b", "b", "b"])), "`b`");
        assert_eq!(beyond(&then, &then), "none by name");
        assert_eq!(beyond(&then, &v(&["a"])), "2 of the earlier gone");
        assert_eq!(named_or_gone(&then, &then, 3), "gone again before they could be listed");
        assert_eq!(named_or_gone(&then, &v(&["a", "b", "b", "c"]), 3), "`c`");
    }

    #[test]
    fn a_process_is_named_by_its_role() {
        assert_eq!(
            role_of("/x/drivingagent worker --stack /s.ron --tool henet-planner", false),
            "worker henet-planner"
        );
        assert_eq!(role_of("/x/drivingagent up /s.ron", false), "supervisor");
        assert_eq!(role_of("/x/drivingagent-bench reliability", true), "scheduler");
    }

    #[test]
    fn the_tail_grows_only_when_the_second_half_is_slower() {
        let flat: Vec<f64> = (0..2000).map(|i| if i % 50 == 0 { 15_000.0 } else { 5_000.0 + (i % 7) as f64 }).collect();
        let g = tail_growth(&flat);
        assert!((g.ratio() - 1.0).abs() < 0.05, "{g:?}");
        let mut worse = flat.clone();
        worse[1000..].iter_mut().step_by(20).for_each(|x| *x = 30_000.0);
        let g = tail_growth(&worse);
        assert!(g.ratio() > 1.0 + DRIFT_TOL && (g.p50.0 - g.p50.1).abs() < 1.0, "{g:?}");
    }

    #[test]
    fn one_slow_slice_is_not_a_drift_but_a_trend_is() {
        let flat: Vec<(f64, f64)> =
            (0..8).map(|i| (i as f64, if i == 7 { 20.0 } else { 9.0 + (i % 2) as f64 })).collect();
        let d = soak_drift(&flat).unwrap();
        assert!(d.relative.abs() <= DRIFT_TOL, "{d:?}");
        let rising: Vec<(f64, f64)> = (0..8).map(|i| (i as f64, 9.0 + i as f64)).collect();
        let d = soak_drift(&rising).unwrap();
        assert!((d.slope_ms_per_min - 1.0).abs() < 1e-9 && d.relative > DRIFT_TOL, "{d:?}");
        assert!(soak_drift(&rising[..2]).is_none());
    }
}
