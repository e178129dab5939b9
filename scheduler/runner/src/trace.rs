//! `drivingagent run … --trace FILE`: the run as a Chrome trace-event file (JSON object form),
//! which Perfetto (ui.perfetto.dev) and `chrome://tracing` open. One process row for the
//! scheduler: per frame a `frame N` span enclosing its eight phases, the inline calls inside
//! `route_tools` and the background dispatches inside `dispatch_refreshes`; one process row per
//! worker process (kernel mode): every call it served, inline or background, placed by the
//! worker's own `CLOCK_MONOTONIC` start stamp — the scheduler's clock too, so the rows line
//! up. Each event carries its frame id (`args.frame`), the row of `frames.csv` it belongs to.
//!
//! Timestamps are microseconds since the first frame began. The file is written as the run
//! goes (events of a frame after its control output, off the control path); a run that is
//! killed leaves it without the closing `]}`, which both viewers accept.

use std::collections::BTreeSet;
use std::io::Write;
use std::path::{Path, PathBuf};

use drivingagent_scheduler::trace::{PHASES, SpanKind};
use drivingagent_scheduler::{FrameRecord, Graph, Outcome};
use serde_json::{Value, json};

/// The scheduler's row.
const SCHED_TID: u32 = 1;

pub(crate) struct TraceWriter {
    path: PathBuf,
    out: std::io::BufWriter<std::fs::File>,
    pid: u32,
    /// The first frame's start (ns): the time origin.
    base_ns: Option<u64>,
    first: bool,
    workers: BTreeSet<u32>,
}

impl TraceWriter {
    pub(crate) fn create(path: &Path, g: &Graph, mode: &str) -> Result<TraceWriter, String> {
        let f = std::fs::File::create(path).map_err(|e| format!("cannot write the trace `{}`: {e}", path.display()))?;
        let mut w = TraceWriter {
            path: path.to_path_buf(),
            out: std::io::BufWriter::new(f),
            pid: std::process::id(),
            base_ns: None,
            first: true,
            workers: BTreeSet::new(),
        };
        w.raw(b"{\"displayTimeUnit\":\"ns\",\"otherData\":")?;
        let other =
            json!({"stack": g.stack, "mode": mode, "clock": "CLOCK_MONOTONIC", "ts": "us since the first frame began"});
        w.raw(other.to_string().as_bytes())?;
        w.raw(b",\"traceEvents\":[\n")?;
        let pid = w.pid;
        w.event(json!({"ph": "M", "pid": pid, "name": "process_name", "args": {"name": format!("scheduler ({})", g.stack)}}))?;
        w.event(json!({"ph": "M", "pid": pid, "tid": SCHED_TID, "name": "thread_name", "args": {"name": "scheduler thread"}}))?;
        Ok(w)
    }

    fn raw(&mut self, b: &[u8]) -> Result<(), String> {
        self.out.write_all(b).map_err(|e| format!("cannot write the trace `{}`: {e}", self.path.display()))
    }

    fn event(&mut self, v: Value) -> Result<(), String> {
        if !self.first {
            self.raw(b",\n")?;
        }
        self.first = false;
        self.raw(v.to_string().as_bytes())
    }

    fn us(&self, ns: u64) -> f64 {
        let base = self.base_ns.unwrap_or(ns);
        (ns as f64 - base as f64) / 1e3
    }

    fn span(&mut self, name: &str, cat: &str, pid: u32, start_ns: u64, end_ns: u64, args: Value) -> Result<(), String> {
        let (ts, dur) = (self.us(start_ns), end_ns.saturating_sub(start_ns) as f64 / 1e3);
        self.event(json!({"ph": "X", "name": name, "cat": cat, "pid": pid, "tid": SCHED_TID, "ts": ts, "dur": dur, "args": args}))
    }

    /// One frame's events.
    pub(crate) fn frame(&mut self, g: &Graph, rec: &FrameRecord) -> Result<(), String> {
        let t = &rec.trace;
        self.base_ns.get_or_insert(t.start_ns());
        let frame = rec.frame_id;
        let pid = self.pid;
        let control_from = rec.control_field.map_or("fallback", |c| g.fields[c].name.as_str());
        self.span(
            &format!("frame {frame}"),
            "frame",
            pid,
            t.start_ns(),
            t.end_ns(),
            json!({"frame": frame, "event_time_ns": rec.event_time_ns, "plan": rec.plan_code, "control_from": control_from,
                   "control_path_us": rec.control_path_ns as f64 / 1e3}),
        )?;
        for (i, name) in PHASES.iter().enumerate() {
            let (a, b) = t.phases[i];
            self.span(name, "phase", pid, a, b, json!({"frame": frame}))?;
        }
        for &(a, b) in &t.policy_calls {
            self.span("plan policy", "plan policy", pid, a, b, json!({"frame": frame}))?;
        }
        for c in &t.calls {
            let tool = g.tools[c.tool].name.as_str();
            let (cat, row) = match c.kind {
                SpanKind::Inline => ("inline call", Some(pid)),
                SpanKind::Dispatch => ("dispatch", Some(pid)),
                SpanKind::Landed => ("background refresh landed", None),
            };
            if let Some(row) = row {
                let outcome = rec.outcome[c.tool].0.map(Outcome::code).map(String::from);
                self.span(tool, cat, row, c.start_ns, c.end_ns, json!({"frame": frame, "outcome": outcome}))?;
            }
            if let Some(w) = c.worker
                && w.pid != 0
            {
                if self.workers.insert(w.pid) {
                    let name = format!("worker {tool} (pid {})", w.pid);
                    self.event(json!({"ph": "M", "pid": w.pid, "name": "process_name", "args": {"name": name}}))?;
                }
                let kind = if c.kind == SpanKind::Inline { "inline" } else { "background" };
                self.span(
                    tool,
                    "worker service",
                    w.pid,
                    w.started_ns,
                    w.started_ns + w.service_ns,
                    json!({"frame": c.for_frame, "kind": kind, "compute_us": w.compute_ns as f64 / 1e3,
                           "landed_at_frame": frame}),
                )?;
            }
        }
        Ok(())
    }

    pub(crate) fn finish(mut self) -> Result<(), String> {
        self.raw(b"\n]}\n")?;
        self.out.flush().map_err(|e| format!("cannot write the trace `{}`: {e}", self.path.display()))
    }
}
