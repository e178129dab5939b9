//! The control path allocates nothing per frame after warm-up: routing, the memory bank, the
//! FPS calculator and the record (tool compute excluded: an executor that allocates nothing).

mod common;

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicU64, Ordering};

use common::{fixture, frames};
use drivingagent_scheduler::bank::{InFlight, LongTerm};
use drivingagent_scheduler::exec::{CallCost, Landed, Now};
use drivingagent_scheduler::policy::Fixed;
use drivingagent_scheduler::{Availability, ExecError, ExecMode, Executor, Graph, Scheduler, Settings};
use drivingagent_schemas::Action;

struct Counting;
static ALLOCS: AtomicU64 = AtomicU64::new(0);
/// One test at a time: the count is process-wide.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());
static TRACE: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);
thread_local! {
    static INSIDE: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

fn count() {
    ALLOCS.fetch_add(1, Ordering::Relaxed);
    if TRACE.load(Ordering::Relaxed) && !INSIDE.with(|c| c.replace(true)) {
        eprintln!("{}", std::backtrace::Backtrace::force_capture());
        INSIDE.with(|c| c.set(false));
    }
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        count();
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        count();
        unsafe { System.realloc(p, l, n) }
    }
}

#[global_allocator]
static A: Counting = Counting;

/// Writes constants, charges the table, lands background work by event time.
struct Null;

fn put(g: &Graph, tool: usize, long: &mut LongTerm, frame: u64, ns: u64) {
    for &f in &g.tools[tool].outputs {
        let e = &mut long.entries[f];
        e.data.iter_mut().for_each(|v| *v = frame as f32);
        e.present = true;
        e.frame = frame;
        e.computed_for_ns = ns;
    }
}

impl Executor for Null {
    fn mode(&self) -> ExecMode {
        ExecMode::Theoretical
    }
    fn availability(&mut self, _: usize) -> Availability {
        Availability::Ready
    }
    fn run_inline(
        &mut self,
        g: &Graph,
        t: usize,
        now: Now,
        long: &mut LongTerm,
        _: &[bool],
    ) -> Result<CallCost, ExecError> {
        put(g, t, long, now.frame, now.event_time_ns);
        Ok(CallCost { theoretical_ms: g.tools[t].latency_ms, measured_ms: 0.0, worker: None })
    }
    fn dispatch(&mut self, g: &Graph, t: usize, now: Now, _: &mut LongTerm, _: &[bool]) -> Result<InFlight, ExecError> {
        Ok(InFlight {
            frame: now.frame,
            for_ns: now.event_time_ns,
            lands_ns: now.event_time_ns + (g.tools[t].latency_ms * 1e6) as u64,
        })
    }
    fn land(&mut self, g: &Graph, now_ns: u64, long: &mut LongTerm, out: &mut Vec<Landed>) {
        for t in 0..g.tools.len() {
            if let Some(f) = long.tools[t].in_flight.filter(|f| f.lands_ns <= now_ns) {
                long.tools[t].in_flight = None;
                put(g, t, long, f.frame, f.for_ns);
                out.push(Landed { tool: t, frame: f.frame, result: Ok(CallCost::default()) });
            }
        }
    }
}

#[test]
fn a_frame_allocates_nothing_after_warm_up() {
    let _one = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let f = fixture();
    let g = f.graph.clone();
    let mut actions = vec![Action::refresh(1); g.tools.len()];
    actions[g.tool("det").unwrap()] = Action::refresh(2);
    actions[g.tool("slow").unwrap()] = Action::refresh(3);
    let mut s = Scheduler::new(
        g.clone(),
        Settings::from_stack(&f.stack.stack.value.scheduler),
        Box::new(Fixed { actions, label: "fixed" }),
    );
    let stream = frames(300, 100);
    let mut rec = s.record();
    let mut exec = Null;
    for fr in &stream[..20] {
        s.step(&mut exec, fr, &mut rec);
    }
    let mut counted = 0;
    for fr in &stream[20..] {
        let before = ALLOCS.load(Ordering::Relaxed);
        s.step(&mut exec, fr, &mut rec);
        let n = ALLOCS.load(Ordering::Relaxed) - before;
        // A plan-policy call (occasional, not per frame) builds a plan; a scene start is warm-up.
        if rec.policy_called() || rec.plan_activated || fr.first_of_scene {
            continue;
        }
        assert_eq!(n, 0, "frame {} allocated {n} times (outcomes {:?})", fr.frame_id, rec.outcome);
        counted += 1;
    }
    assert!(counted > 100, "{counted}");
}

/// The same through the in-process executor of theoretical mode: ONNX Runtime is called on
/// the bank's buffers in place (`direct.rs`), so a frame's tool calls allocate nothing on the
/// Rust side either (ONNX Runtime's C++ allocations are not Rust's allocator's).
#[test]
fn a_frame_through_onnx_runtime_in_process_allocates_nothing_after_warm_up() {
    let _one = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let f = fixture();
    let g = f.graph.clone();
    let mut actions = vec![Action::refresh(1); g.tools.len()];
    actions[g.tool("slow").unwrap()] = Action::refresh(3);
    let mut s = Scheduler::new(
        g.clone(),
        Settings::from_stack(&f.stack.stack.value.scheduler),
        Box::new(Fixed { actions, label: "fixed" }),
    );
    let stream = frames(300, 100);
    let mut rec = s.record();
    let mut exec = drivingagent_scheduler::InProcess::new(&f.stack, &g).unwrap();
    for fr in &stream[..20] {
        s.step(&mut exec, fr, &mut rec);
    }
    let mut counted = 0;
    // DA_TRACE_ALLOC=<frame> prints the backtrace of every allocation of that frame.
    let trace: Option<u64> = std::env::var("DA_TRACE_ALLOC").ok().and_then(|v| v.parse().ok());
    for fr in &stream[20..] {
        let before = ALLOCS.load(Ordering::Relaxed);
        TRACE.store(trace == Some(fr.frame_id), Ordering::Relaxed);
        s.step(&mut exec, fr, &mut rec);
        TRACE.store(false, Ordering::Relaxed);
        let n = ALLOCS.load(Ordering::Relaxed) - before;
        if rec.policy_called() || rec.plan_activated || fr.first_of_scene {
            continue;
        }
        assert!(rec.outcome.iter().any(|o| o.0 == Some(drivingagent_scheduler::Outcome::Ran)), "tools ran");
        assert_eq!(n, 0, "frame {} allocated {n} times (outcomes {:?})", fr.frame_id, rec.outcome);
        counted += 1;
    }
    assert!(counted > 100, "{counted}");
}
