//! SanitizerCoverage's callbacks (`trace-pc-guard`): LLVM gives every instrumented edge of the
//! program a guard and calls `__sanitizer_cov_trace_pc_guard` each time the edge runs. Here each
//! guard gets an index at start-up, and the first run of an edge counts it reached and zeroes
//! its guard (so later runs of it cost one load and a branch). LLVM does not instrument
//! functions named `__sanitizer_*`, so these may be plain Rust; they only touch atomics.
//!
//! What is counted: every edge of every crate linked into the binary (ours, serde, ron,
//! serde_json, nalgebra, std's generic code instantiated here); std's precompiled code is not
//! instrumented. The total is the denominator, and most of it is code no target can reach.

use std::sync::atomic::{AtomicUsize, Ordering};

static TOTAL: AtomicUsize = AtomicUsize::new(0);
static REACHED: AtomicUsize = AtomicUsize::new(0);

/// # Safety
/// Called by the instrumented program's start-up code with one module's guard range.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn __sanitizer_cov_trace_pc_guard_init(start: *mut u32, stop: *mut u32) {
    // SAFETY: LLVM passes a valid, writable range of guards, once per module (a module whose
    // range was already numbered has a non-zero first guard).
    unsafe {
        if start == stop || *start != 0 {
            return;
        }
        let mut n = TOTAL.load(Ordering::Relaxed) as u32;
        let mut p = start;
        while p < stop {
            n += 1;
            *p = n;
            p = p.add(1);
        }
        TOTAL.store(n as usize, Ordering::Relaxed);
    }
}

/// # Safety
/// Called by instrumented code with one of the guards numbered above.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn __sanitizer_cov_trace_pc_guard(guard: *mut u32) {
    // SAFETY: a guard of the range LLVM registered; the fuzzer is single-threaded, and a race
    // would only count an edge twice.
    unsafe {
        if *guard == 0 {
            return;
        }
        *guard = 0;
    }
    REACHED.fetch_add(1, Ordering::Relaxed);
}

/// Edges reached so far (the fuzzer's guide).
pub fn reached() -> usize {
    REACHED.load(Ordering::Relaxed)
}

/// Edges instrumented in the whole binary.
pub fn total() -> usize {
    TOTAL.load(Ordering::Relaxed)
}
