//! A global allocator that counts each thread's live heap bytes, for tests that bound what a
//! hostile input makes us allocate (fuzzing, the pickle fan-out test).
//!
//! How it works: every alloc/dealloc goes to the system allocator and adjusts a thread-local
//! live count and its peak; [`measure`] records the peak reached during one call, relative to
//! where it started. Counts are per thread so parallel tests in one binary do not see each
//! other (work a call hands to other threads is not counted: the loaders and parsers measured
//! here are single-threaded). A hard cap makes an allocation past it fail (the process aborts
//! with "memory allocation failed") so a runaway input stops at once instead of taking the
//! machine's memory; the soft bound is checked by the caller.
//!
//! A binary opts in with
//! `#[global_allocator] static ALLOC: d2viz::fuzz::CountingAlloc = d2viz::fuzz::CountingAlloc;`.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

pub struct CountingAlloc;

thread_local! {
    static LIVE: Cell<usize> = const { Cell::new(0) };
    static PEAK: Cell<usize> = const { Cell::new(0) };
    static CAP: Cell<usize> = const { Cell::new(usize::MAX) };
}

/// Whether this thread may grow by `n` bytes (and counts them if so).
fn grow(n: usize) -> bool {
    LIVE.try_with(|live| {
        let now = live.get().saturating_add(n);
        if now > CAP.try_with(Cell::get).unwrap_or(usize::MAX) {
            return false;
        }
        live.set(now);
        let _ = PEAK.try_with(|p| p.set(p.get().max(now)));
        true
    })
    .unwrap_or(true)
}

fn shrink(n: usize) {
    // memory freed by another thread than the one that allocated it: saturate at zero
    let _ = LIVE.try_with(|live| live.set(live.get().saturating_sub(n)));
}

// SAFETY: every call is forwarded to `System` with the same layout; the bookkeeping touches
// only const-initialised thread-locals without destructors (no allocation, no re-entry).
unsafe impl GlobalAlloc for CountingAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if !grow(layout.size()) {
            return std::ptr::null_mut();
        }
        // SAFETY: forwarded with the caller's layout.
        unsafe { System.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        if !grow(layout.size()) {
            return std::ptr::null_mut();
        }
        // SAFETY: forwarded with the caller's layout.
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        shrink(layout.size());
        // SAFETY: `ptr` came from `System` with this layout.
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if new_size > layout.size() && !grow(new_size - layout.size()) {
            return std::ptr::null_mut();
        }
        // SAFETY: `ptr` came from `System` with `layout`; the caller guarantees `new_size`.
        let out = unsafe { System.realloc(ptr, layout, new_size) };
        if out.is_null() {
            if new_size > layout.size() {
                shrink(new_size - layout.size());
            }
        } else if new_size < layout.size() {
            shrink(layout.size() - new_size);
        }
        out
    }
}

/// Run `f` and return its result with the most heap bytes this thread held at once during the
/// call beyond what it held before (0 unless the binary installed [`CountingAlloc`]). An
/// allocation that would take the thread more than `cap` bytes past its start fails.
pub fn measure<R>(cap: usize, f: impl FnOnce() -> R) -> (R, usize) {
    let start = LIVE.with(Cell::get);
    let old_cap = CAP.with(|c| c.replace(start.saturating_add(cap)));
    let old_peak = PEAK.with(|p| p.replace(start));
    let out = f();
    let peak = PEAK.with(|p| p.replace(old_peak.max(p.get())));
    CAP.with(|c| c.set(old_cap));
    (out, peak.saturating_sub(start))
}

/// Whether [`CountingAlloc`] is this binary's allocator (a test that relies on it says so).
pub fn is_counting() -> bool {
    let (v, peak) = measure(usize::MAX, || std::hint::black_box(vec![0u8; 4096]));
    drop(v);
    peak >= 4096
}
