//! Kernel mode: after warm-up, a frame through the workers (a source refilling the frame,
//! submit, wait, reply, routing, the memory bank) allocates nothing of ours in the scheduler's
//! process. iceoryx2 0.10 itself allocates one small `Arc` per loaned sample
//! (`SampleMutUninit::new`); those allocations are told apart by their backtrace and counted
//! separately.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use drivingagent_nn::OnnxInspector;
use drivingagent_scheduler::policy::Fixed;
use drivingagent_scheduler::{Graph, Kernel, Scheduler, Settings, StreamFrame};
use drivingagent_schemas::{Action, load_stack};
use drivingagent_tests::{unique_name, up_stack};

struct Counting;
static ALLOCS: AtomicU64 = AtomicU64::new(0);
static ICEORYX: AtomicU64 = AtomicU64::new(0);
static TRACE: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);
static FIRST_OTHER: std::sync::Mutex<Option<String>> = std::sync::Mutex::new(None);

thread_local! {
    static INSIDE: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        if TRACE.load(Ordering::Relaxed) && !INSIDE.with(|c| c.replace(true)) {
            let bt = std::backtrace::Backtrace::force_capture().to_string();
            if bt.contains("iceoryx2::sample_mut_uninit") || bt.contains("iceoryx2::port::publisher") {
                ICEORYX.fetch_add(1, Ordering::Relaxed);
            } else {
                ALLOCS.fetch_add(1, Ordering::Relaxed);
                let mut first = FIRST_OTHER.lock().unwrap();
                if first.is_none() {
                    *first = Some(bt);
                }
            }
            INSIDE.with(|c| c.set(false));
        }
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        if TRACE.load(Ordering::Relaxed) && !INSIDE.with(|c| c.get()) {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.realloc(p, l, n) }
    }
}

#[global_allocator]
static A: Counting = Counting;

#[test]
fn a_frame_through_the_workers_allocates_nothing_after_warm_up() {
    let dir = tempfile::tempdir().unwrap();
    let path = drivingagent_nn::fixtures::write_sched_stack(dir.path(), &unique_name("sched-alloc")).unwrap();
    let stack = load_stack(&path, Some(&OnnxInspector)).unwrap();
    let g = Arc::new(Graph::new(&stack, None).unwrap());
    let up = up_stack(&path);
    let mut exec = Kernel::connect(&stack, &g, Duration::from_micros(100)).unwrap();
    exec.client.wait_ready(Duration::from_secs(60)).unwrap_or_else(|e| panic!("{e}\n{}", up.log()));
    let mut actions = vec![Action::refresh(1); g.tools.len()];
    actions[g.tool("lite").unwrap()] = Action::Skip;
    actions[g.tool("det").unwrap()] = Action::refresh(2);
    let mut st = Settings::from_stack(&stack.stack.value.scheduler);
    st.min_plan_interval_ns = u64::MAX / 4; // one plan, asked before the first frame
    let mut s = Scheduler::new(g.clone(), st, Box::new(Fixed { actions, label: "fixed" }));
    let mut rec = s.record();
    let mut x = vec![0.1; 8];
    let mut frame = StreamFrame::new(0, 0, true, vec![x.clone(), vec![5.0]]);
    let mut counted = Vec::new();
    for i in 0..80u64 {
        TRACE.store(i >= 30, Ordering::Relaxed);
        let before = ALLOCS.load(Ordering::Relaxed);
        frame.frame_id = i;
        frame.event_time_ns = i * 500_000_000;
        frame.first_of_scene = i == 0;
        // As a source does, and counted with the step: refill the frame's buffer (the one
        // the bank let go of when the last frame arrived).
        x[(i % 8) as usize] += 0.01;
        frame.field_mut(0).extend_from_slice(&x);
        s.step(&mut exec, &frame, &mut rec);
        let n = ALLOCS.load(Ordering::Relaxed) - before;
        TRACE.store(false, Ordering::Relaxed);
        assert!(rec.control_field.is_some());
        if i >= 30 {
            counted.push((i, n, rec.outcome.clone()));
        }
    }
    let allocating: Vec<_> = counted.iter().filter(|c| c.1 > 0).map(|c| (c.0, c.1)).collect();
    assert!(
        allocating.is_empty(),
        "frames that allocated: {allocating:?}; first:\n{}",
        FIRST_OTHER.lock().unwrap().clone().unwrap_or_default()
    );
    // iceoryx2's own per-loan allocations happen (one per published sample) and are not ours.
    assert!(ICEORYX.load(Ordering::Relaxed) > 0);
}
