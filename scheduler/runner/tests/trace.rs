//! `drivingagent run --trace FILE`: the file parses as a Chrome trace-event document; each
//! frame of `frames.csv` has its span, in order, enclosing its eight phases back to back; the
//! inline calls lie inside `route_tools`, the dispatches inside `dispatch_refreshes`, one per
//! `R` / `D` in the frame's row; in kernel mode every worker's service of an inline call lies
//! inside the scheduler's wait for it, and a background refresh's service ends before the frame
//! that landed it collected it.

mod common;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::Value;

fn stack() -> PathBuf {
    common::smoke_stack("trace-reference")
}

/// Rounding slack of the file's microsecond floats.
const EPS: f64 = 0.01;

#[derive(Debug, Clone)]
struct Span {
    name: String,
    cat: String,
    pid: u64,
    ts: f64,
    end: f64,
    args: Value,
}

impl Span {
    fn frame(&self) -> u64 {
        self.args["frame"].as_u64().unwrap()
    }
    fn inside(&self, o: &Span) -> bool {
        self.ts >= o.ts - EPS && self.end <= o.end + EPS
    }
}

fn traced_run(kernel: bool, dir: &Path) -> (Vec<Span>, Vec<Value>, Vec<csv::StringRecord>, csv::StringRecord) {
    let trace = dir.join("trace.json");
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_drivingagent"));
    cmd.arg("run").arg(stack()).args(["--source", "world:val:0..2", "--policy", "zero-shot", "--trace"]);
    cmd.arg(&trace).arg("--out").arg(dir);
    if kernel {
        cmd.arg("--kernel");
    }
    let o = cmd.output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let doc: Value = serde_json::from_slice(&std::fs::read(&trace).unwrap()).expect("the trace is JSON");
    assert_eq!(doc["otherData"]["clock"], "CLOCK_MONOTONIC");
    let events = doc["traceEvents"].as_array().unwrap().clone();
    let mut spans = Vec::new();
    let mut meta = Vec::new();
    for e in events {
        match e["ph"].as_str().unwrap() {
            "X" => {
                let (ts, dur) = (e["ts"].as_f64().unwrap(), e["dur"].as_f64().unwrap());
                assert!(dur >= 0.0, "{e}");
                spans.push(Span {
                    name: e["name"].as_str().unwrap().into(),
                    cat: e["cat"].as_str().unwrap().into(),
                    pid: e["pid"].as_u64().unwrap(),
                    ts,
                    end: ts + dur,
                    args: e["args"].clone(),
                })
            }
            "M" => meta.push(e),
            other => panic!("unexpected event phase {other}: {e}"),
        }
    }
    let mut r = csv::Reader::from_path(dir.join("frames.csv")).unwrap();
    let header = r.headers().unwrap().clone();
    let rows: Vec<csv::StringRecord> = r.records().map(|r| r.unwrap()).collect();
    (spans, meta, rows, header)
}

fn check(kernel: bool) {
    let dir = tempfile::tempdir().unwrap();
    let (spans, meta, rows, header) = traced_run(kernel, dir.path());
    let col = |n: &str| header.iter().position(|h| h == n).unwrap();
    let tools: Vec<&str> = header.iter().skip(3).take_while(|h| *h != "control_from").collect();
    let frames: Vec<&Span> = spans.iter().filter(|s| s.cat == "frame").collect();
    // One frame span per row of frames.csv, in order, ids equal.
    assert_eq!(frames.len(), rows.len());
    for (f, row) in frames.iter().zip(&rows) {
        assert_eq!(f.frame().to_string(), &row[col("frame")]);
        assert_eq!(f.args["plan"].as_str().unwrap(), &row[col("plan")]);
        assert_eq!(f.args["control_from"].as_str().unwrap(), &row[col("control_from")]);
    }
    // Frames follow each other on the scheduler's row; each has its eight phases back to back.
    for w in frames.windows(2) {
        assert!(w[1].ts >= w[0].end - EPS, "{:?} overlaps {:?}", w[1], w[0]);
    }
    let sched_pid = frames[0].pid;
    let by_frame = |cat: &str, i: usize| -> Vec<&Span> {
        // Frame ids restart at each scene: take the events between this frame span's bounds.
        let f = frames[i];
        spans.iter().filter(|s| s.cat == cat && s.pid == sched_pid && s.inside(f) && s.frame() == f.frame()).collect()
    };
    for (i, row) in rows.iter().enumerate() {
        let phases = by_frame("phase", i);
        let names: Vec<&str> = phases.iter().map(|p| p.name.as_str()).collect();
        assert_eq!(names, drivingagent_scheduler::trace::PHASES, "frame {i}");
        assert!((phases[0].ts - frames[i].ts).abs() < EPS && (phases[7].end - frames[i].end).abs() < EPS);
        for w in phases.windows(2) {
            assert!((w[1].ts - w[0].end).abs() < EPS, "frame {i}: {:?} then {:?}", w[0], w[1]);
        }
        let route = phases[3];
        let dispatch = phases[5];
        let inline = by_frame("inline call", i);
        let dispatched = by_frame("dispatch", i);
        assert!(inline.iter().all(|c| c.inside(route)), "frame {i}");
        assert!(dispatched.iter().all(|c| c.inside(dispatch)), "frame {i}");
        // One inline call per `R` in the row and one dispatch per `D`, tool for tool.
        let code = |t: usize| row[3 + t].chars().next().unwrap();
        let mut want_r: Vec<&str> = (0..tools.len()).filter(|&t| code(t) == 'R').map(|t| tools[t]).collect();
        let mut want_d: Vec<&str> = (0..tools.len()).filter(|&t| code(t) == 'D').map(|t| tools[t]).collect();
        let mut got_r: Vec<&str> = inline.iter().map(|c| c.name.as_str()).collect();
        let mut got_d: Vec<&str> = dispatched.iter().map(|c| c.name.as_str()).collect();
        for v in [&mut want_r, &mut want_d, &mut got_r, &mut got_d] {
            v.sort();
        }
        assert_eq!(got_r, want_r, "frame {i}");
        assert_eq!(got_d, want_d, "frame {i}");
        // A plan-policy span on each frame that asked the policy, inside the phase that asked:
        // the first frame's initial plan in activate_plan, a renewal in renew_plan_if_stale.
        let decisions = by_frame("plan policy", i);
        assert_eq!(!decisions.is_empty(), &row[col("policy_called")] == "1", "frame {i}");
        assert!(decisions.iter().all(|d| d.inside(phases[2]) || d.inside(phases[7])), "frame {i}: {decisions:?}");
        // Kernel mode: the worker's own account of each inline call lies inside the wait for it.
        let services: Vec<&Span> = spans
            .iter()
            .filter(|s| {
                s.cat == "worker service" && s.args["landed_at_frame"] == frames[i].frame() && s.inside(frames[i])
            })
            .collect();
        if kernel {
            for c in &inline {
                let w = services
                    .iter()
                    .find(|w| w.name == c.name && w.args["kind"] == "inline")
                    .unwrap_or_else(|| panic!("frame {i}: no worker span for {}", c.name));
                assert!(w.inside(c), "frame {i}: {w:?} not inside {c:?}");
                assert_ne!(w.pid, sched_pid);
            }
        } else {
            assert!(services.is_empty(), "theoretical mode has no worker processes");
        }
    }
    assert!(spans.iter().any(|s| s.cat == "plan policy"), "the first frame asks for the initial plan");
    let workers: Vec<&Span> = spans.iter().filter(|s| s.cat == "worker service").collect();
    if kernel {
        // Every background refresh's service ended before the frame that landed it collected it
        // (its land_refreshes phase), and began after some dispatch of it.
        let background: Vec<&Span> = workers.iter().copied().filter(|w| w.args["kind"] == "background").collect();
        assert!(!background.is_empty(), "the run dispatched background refreshes");
        for w in background {
            let at = frames
                .iter()
                // Frame ids restart per scene: the landing frame is the first with that id that
                // had not ended when the service did (the reply may come in during that frame,
                // before its land_refreshes phase collects it).
                .position(|f| f.frame() == w.args["landed_at_frame"].as_u64().unwrap() && f.end >= w.end - EPS)
                .unwrap_or_else(|| panic!("no frame landed {w:?}"));
            let land = by_frame("phase", at)[0];
            assert!(w.end <= land.end + EPS, "{w:?} ended after it landed in {land:?}");
            assert!(
                spans.iter().any(|d| d.cat == "dispatch" && d.name == w.name && d.ts <= w.ts + EPS),
                "{w:?} started before any dispatch of it"
            );
        }
        // Each worker process is named.
        let mut named: HashMap<u64, String> = HashMap::new();
        for m in &meta {
            if m["name"] == "process_name" {
                named.insert(m["pid"].as_u64().unwrap(), m["args"]["name"].as_str().unwrap().into());
            }
        }
        for w in &workers {
            assert!(named.get(&w.pid).is_some_and(|n| n.contains(&w.name)), "{w:?} {named:?}");
        }
    } else {
        assert!(workers.is_empty());
    }
}

#[test]
fn a_theoretical_trace_lines_up_with_frames_csv() {
    check(false);
}

#[test]
fn a_kernel_trace_places_every_worker_call_on_the_schedulers_clock() {
    check(true);
}
