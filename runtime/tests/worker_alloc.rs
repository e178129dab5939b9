//! A worker's call path allocates nothing of ours per call after warm-up: the worker serves on
//! a thread of this test process, whose allocator counts the allocations of that thread only,
//! while a client on the main thread calls it through shared memory like any scheduler.
//! iceoryx2 0.10 itself allocates one small box per loaned sample (its chunk's shared state,
//! `Publisher::loan_slice_uninit`): those are told apart by their backtrace and counted
//! separately (one per call: the reply's sample). ONNX Runtime's C++ allocations are not
//! Rust's allocator (see `direct.rs`).

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use drivingagent_runtime::{Client, ClientSettings, Input, WorkerSpec, serve};

struct Counting;
static ALLOCATIONS: AtomicU64 = AtomicU64::new(0);
static ICEORYX: AtomicU64 = AtomicU64::new(0);
static TRACE: AtomicBool = AtomicBool::new(false);
static FIRST: std::sync::Mutex<Option<String>> = std::sync::Mutex::new(None);
thread_local! {
    static COUNTED: Cell<bool> = const { Cell::new(false) };
}

// SAFETY: forwards to the system allocator; only counts.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if !TRACE.load(Ordering::Relaxed) {
            // Warm-up: nothing to tell apart yet.
        } else if COUNTED.try_with(|c| c.replace(false)).unwrap_or(false) {
            // Inside: this thread's counting is off while the backtrace is taken.
            let bt = std::backtrace::Backtrace::force_capture().to_string();
            if bt.contains("iceoryx2::port::publisher") {
                ICEORYX.fetch_add(1, Ordering::Relaxed);
            } else {
                ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
                let mut first = FIRST.lock().unwrap();
                if first.is_none() {
                    *first = Some(bt);
                }
            }
            COUNTED.with(|c| c.set(true));
        }
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new: usize) -> *mut u8 {
        if COUNTED.try_with(|c| c.get()).unwrap_or(false) {
            ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.realloc(ptr, layout, new) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

static STOP: AtomicBool = AtomicBool::new(false);

#[test]
fn a_call_through_a_worker_allocates_nothing_in_the_worker_after_warm_up() {
    let dir = tempfile::tempdir().unwrap();
    let name = format!("walloc-{}", std::process::id());
    let path = drivingagent_nn::fixtures::write_sched_stack(dir.path(), &name).unwrap();
    let stack = drivingagent_schemas::load_stack(&path, Some(&drivingagent_nn::OnnxInspector)).unwrap();
    // `plan` takes two inputs, one of them from another tool's output service: the richer path.
    let spec = WorkerSpec::from_stack(&stack, "plan").unwrap();
    let worker = std::thread::spawn(move || {
        COUNTED.with(|c| c.set(true));
        serve(&spec, &STOP).unwrap();
    });
    let mut client = Client::connect(&stack, ClientSettings::default()).unwrap();
    let plan = client.tool_index("plan").unwrap();
    let t0 = Instant::now();
    while !client.is_ready(plan) {
        assert!(t0.elapsed() < Duration::from_secs(30), "the worker did not get ready");
        std::thread::sleep(Duration::from_millis(5));
    }
    let feat = vec![0.25f32; 8];
    let det = vec![0.5f32; 8];
    let dims = [1u64, 8];
    let mut call = |i: u64| {
        let inputs = [Input::f32(&dims, &feat), Input::f32(&dims, &det)];
        client.call(plan, i, i * 1000, &inputs, Duration::from_secs(5)).unwrap()
    };
    for i in 0..200 {
        call(i);
    }
    // Warm-up includes the worker's next heartbeats (200 ms), where it commits the shared
    // memory of the connections the client's first calls made (opening those files allocates).
    std::thread::sleep(Duration::from_millis(600));
    for i in 0..10 {
        call(i);
    }
    let (before, iceoryx_before) = (ALLOCATIONS.load(Ordering::Relaxed), ICEORYX.load(Ordering::Relaxed));
    TRACE.store(true, Ordering::Relaxed);
    let calls = 500;
    for i in 200..200 + calls {
        call(i);
    }
    // The worker thread's last count can land after the client has its reply (one CI run read
    // 499 loans in 500 calls; where in iceoryx2's send the box is made was not traced): let
    // the worker settle before reading, well within a heartbeat period.
    std::thread::sleep(Duration::from_millis(50));
    let allocated = ALLOCATIONS.load(Ordering::Relaxed) - before;
    let iceoryx = ICEORYX.load(Ordering::Relaxed) - iceoryx_before;
    STOP.store(true, Ordering::Relaxed);
    client.stop_workers();
    worker.join().unwrap();
    assert_eq!(
        allocated,
        0,
        "the worker allocated {allocated} times in {calls} calls after warm-up; first:\n{}",
        FIRST.lock().unwrap().clone().unwrap_or_default()
    );
    // iceoryx2's own: one loan per reply (plus a heartbeat's now and then), not ours.
    assert!(iceoryx >= calls && iceoryx <= calls + 20, "{iceoryx} iceoryx2 loans in {calls} calls");
}
