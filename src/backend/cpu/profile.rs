//! Per-op timing of the CPU backend for `bench`: wall time, floating-point work and thread-busy
//! time per op kind, cut into stages at each `sync` (the model syncs at stage boundaries when it
//! times them).
//!
//! Busy time is measured inside the work items (GEMM column shares, attention heads, Winograd
//! chunks, row chunks) and summed over threads, so `busy / wall` is the mean number of threads
//! at work during an op — the thread balance. An op without instrumented work items ran on one
//! thread (busy = wall).

use std::cell::Cell;
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Instant;

/// Totals of one op kind within a stage.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct OpStats {
    pub op: &'static str,
    pub calls: usize,
    /// Wall-clock seconds inside the op.
    pub seconds: f64,
    /// Thread-seconds of work (Σ over threads).
    pub busy_seconds: f64,
    /// Seconds the process's threads were on a core during the op (Linux; 0 elsewhere): unlike
    /// wall time, not inflated by other work sharing the cores.
    pub cpu_seconds: f64,
    /// Floating-point operations (2 per multiply-add), counted as the direct algorithm would.
    pub flops: f64,
}

static ENABLED: AtomicBool = AtomicBool::new(false);
static BUSY_NS: AtomicU64 = AtomicU64::new(0);

thread_local! {
    static IN_WORK: Cell<bool> = const { Cell::new(false) };
}

/// Runs one work item of an op, adding its duration to the busy total (outermost item only, so
/// a GEMM inside a parallel task is not counted twice).
#[inline]
pub fn busy<R>(f: impl FnOnce() -> R) -> R {
    if !ENABLED.load(Ordering::Relaxed) || IN_WORK.with(Cell::get) {
        return f();
    }
    IN_WORK.with(|w| w.set(true));
    let t = Instant::now();
    let r = f();
    BUSY_NS.fetch_add(t.elapsed().as_nanos() as u64, Ordering::Relaxed);
    IN_WORK.with(|w| w.set(false));
    r
}

#[derive(Default)]
pub struct Profiler {
    state: Mutex<State>,
}

#[derive(Default)]
struct State {
    current: Vec<OpStats>,
    stages: Vec<Vec<OpStats>>,
}

/// An op being timed (see [`Profiler::op`]).
pub struct OpTimer {
    start: Instant,
    busy0: u64,
    cpu0: Option<f64>,
}

impl Profiler {
    /// Turns timing on or off for every CPU backend of the process (the busy counter is global)
    /// and clears what was recorded.
    pub fn set_enabled(&self, on: bool) {
        ENABLED.store(on, Ordering::Relaxed);
        *self.lock() = State::default();
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Starts timing an op (None when profiling is off).
    #[inline]
    pub fn op(&self) -> Option<OpTimer> {
        ENABLED.load(Ordering::Relaxed).then(|| OpTimer { start: Instant::now(), busy0: BUSY_NS.load(Ordering::Relaxed), cpu0: super::isa::process_cpu_seconds() })
    }

    /// Records an op started with [`Profiler::op`].
    pub fn done(&self, t: Option<OpTimer>, op: &'static str, flops: f64) {
        let Some(t) = t else { return };
        let seconds = t.start.elapsed().as_secs_f64();
        let busy_ns = BUSY_NS.load(Ordering::Relaxed).saturating_sub(t.busy0);
        let busy_seconds = if busy_ns == 0 { seconds } else { busy_ns as f64 * 1e-9 };
        let cpu_seconds = match (t.cpu0, super::isa::process_cpu_seconds()) {
            (Some(a), Some(b)) => (b - a).max(0.0),
            _ => 0.0,
        };
        let mut s = self.lock();
        let entry = match s.current.iter_mut().position(|e| e.op == op) {
            Some(i) => &mut s.current[i],
            None => {
                s.current.push(OpStats { op, ..Default::default() });
                s.current.last_mut().expect("just pushed")
            }
        };
        entry.calls += 1;
        entry.seconds += seconds;
        entry.busy_seconds += busy_seconds;
        entry.cpu_seconds += cpu_seconds;
        entry.flops += flops;
    }

    /// Closes the current stage (at a `sync`).
    pub fn cut(&self) {
        if ENABLED.load(Ordering::Relaxed) {
            let mut s = self.lock();
            let stage = std::mem::take(&mut s.current);
            s.stages.push(stage);
        }
    }

    /// The stages recorded since the last call, oldest first.
    pub fn take(&self) -> Vec<Vec<OpStats>> {
        let mut s = self.lock();
        s.current.clear();
        std::mem::take(&mut s.stages)
    }
}
