//! The controller's derived lane ([`super::controller`]): everything derived from a result off
//! the UI thread (correspondences, the dynamic analysis, attention maps and statistics, file
//! sniffing, exports), and [`Memo`], the small cache each state-side request keeps: the latest
//! value and what it was computed for.
//!
//! How it works: one thread, started on the first job, takes jobs from a queue holding at most
//! one job per *slot* (`"matches"`, `"analysis"`, …). Submitting to a slot replaces the job
//! waiting there (latest wins) and cancels the slot's running job through its [`CancelToken`],
//! so dragging a slider over a hundred frames queues one computation, never a hundred threads.
//! Every job runs inside a rayon pool of `--threads` workers (not rayon's global pool): the
//! loaded engine's while the network lane shares it ([`DerivedLane::share_pool`]), so the two
//! lanes together keep to N busy cores, else the lane's own. Jobs check their token before they
//! start (and between stages where they have some); a replaced or cancelled job's result is
//! dropped. The inline lane (tests) completes each job before its submission returns (the caller
//! waits while the pool runs it), so a view drawn after the request shows the result.
//!
//! A [`Memo`]'s value comes back through its job's own handle, not the controller's event
//! channel: the headless paths (snapshot, "export views", tests) hold a state and a lane with no
//! controller and wait on the memo itself ([`Memo::wait`]).

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{self, Receiver, TryRecvError};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};

/// A job's own cancel flag (the network's [`crate::engine::RunOptions::cancel`] takes its flag).
#[derive(Clone, Debug, Default)]
pub struct CancelToken(Arc<AtomicBool>);

impl CancelToken {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn cancel(&self) {
        self.0.store(true, Ordering::SeqCst);
    }

    pub fn is_cancelled(&self) -> bool {
        self.0.load(Ordering::SeqCst)
    }

    /// The flag itself, for APIs that take an `Arc<AtomicBool>`.
    pub fn flag(&self) -> Arc<AtomicBool> {
        self.0.clone()
    }
}

/// Which queue place a job takes: one job per slot waits, a newer one replaces it. A slot is
/// one kind of derived work for one requester: each [`Memo`] is a requester (its latest request
/// replaces its older one), and so is each one-off job (an export, a batch of files to sort),
/// which nothing replaces.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Slot {
    /// What the work is (`"matches"`, `"analysis B"`, `"export"`), for logs and tests.
    pub work: &'static str,
    pub requester: Requester,
}

/// Who asked for a slot's work: unique per [`Slot::new`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Requester(u64);

impl Slot {
    /// A slot of its own for `work`.
    pub fn new(work: &'static str) -> Self {
        static NEXT: AtomicU64 = AtomicU64::new(0);
        Self { work, requester: Requester(NEXT.fetch_add(1, Ordering::Relaxed)) }
    }
}

type Task = Box<dyn FnOnce(&CancelToken) + Send>;

#[derive(Default)]
struct Queue {
    waiting: VecDeque<(Slot, CancelToken, Task)>,
    running: Option<(Slot, CancelToken)>,
    paused: bool,
    thread: bool,
}

/// Runs a job on another pool (the loaded engine's, [`DerivedLane::share_pool`]).
pub type SharedPool = Arc<dyn Fn(&mut (dyn FnMut() + Send)) + Send + Sync>;

#[derive(Default)]
struct Inner {
    /// `--threads` (None: every core): the size of [`Inner::pool`].
    threads: Option<usize>,
    /// Where every job runs while no engine's pool is shared, made with the first such job.
    pool: std::sync::OnceLock<rayon::ThreadPool>,
    /// The loaded engine's pool: jobs run there while it is set.
    shared: Mutex<Option<SharedPool>>,
    queue: Mutex<Queue>,
    wake: Condvar,
    /// Jobs started (run, not dropped).
    started: AtomicUsize,
    /// Wakes the UI when a job is done.
    notify: Mutex<Option<Arc<dyn Fn() + Send + Sync>>>,
}

/// A handle to the lane; clones share it. `Default` is the threaded lane on every core (its
/// thread starts with the first job and ends when the last handle drops).
#[derive(Clone, Default)]
pub struct DerivedLane {
    inner: Arc<Inner>,
    inline: bool,
}

impl Inner {
    fn run(&self, task: impl FnOnce() + Send) {
        if let Some(shared) = lock(&self.shared).clone() {
            let mut task = Some(task);
            return shared(&mut || {
                if let Some(t) = task.take() {
                    t()
                }
            });
        }
        let pool = self.pool.get_or_init(|| {
            // 0 threads is rayon's "every core"; `--threads 0` is refused where the engine loads.
            rayon::ThreadPoolBuilder::new()
                .num_threads(self.threads.unwrap_or(0))
                .thread_name(|i| format!("d2viz-derived-{i}"))
                .build()
                .expect("building a thread pool only fails when the OS is out of resources")
        });
        pool.install(task)
    }
}

impl DerivedLane {
    /// A threaded lane whose jobs run on a pool of `threads` workers (`--threads`; None: every core).
    pub fn with_threads(threads: Option<usize>) -> Self {
        Self { inner: Arc::new(Inner { threads, ..Inner::default() }), inline: false }
    }

    /// A lane that completes each job before [`DerivedLane::submit`] returns (tests), inside a
    /// pool of `threads` workers.
    pub fn inline(threads: Option<usize>) -> Self {
        Self { inner: Arc::new(Inner { threads, ..Inner::default() }), inline: true }
    }

    pub fn is_inline(&self) -> bool {
        self.inline
    }

    /// Run the jobs from now on on `pool` (the network lane shares its engine's, so the two
    /// lanes together keep to the engine's `--threads`), or on the lane's own with `None`.
    pub fn share_pool(&self, pool: Option<SharedPool>) {
        *lock(&self.inner.shared) = pool;
    }

    /// Call `f` after each job (the app asks egui for a repaint).
    pub fn set_notify(&self, f: impl Fn() + Send + Sync + 'static) {
        *lock(&self.inner.notify) = Some(Arc::new(f));
    }

    /// Run `task` in `slot`, replacing the job waiting there and cancelling the one running.
    pub fn submit(&self, slot: Slot, cancel: CancelToken, task: impl FnOnce(&CancelToken) + Send + 'static) {
        if self.inline {
            if !cancel.is_cancelled() {
                self.inner.started.fetch_add(1, Ordering::SeqCst);
                self.inner.run(|| task(&cancel));
            }
            return;
        }
        let mut q = lock(&self.inner.queue);
        cancel_slot(&mut q, slot);
        q.waiting.push_back((slot, cancel, Box::new(task)));
        if !q.thread {
            q.thread = true;
            let weak = Arc::downgrade(&self.inner);
            std::thread::Builder::new()
                .name("d2viz-derived".into())
                .spawn(move || run_loop(weak))
                .expect("spawning a thread only fails when the OS is out of resources");
        }
        drop(q);
        self.inner.wake.notify_all();
    }

    /// Cancel the job of `slot`, waiting or running.
    pub fn cancel(&self, slot: Slot) {
        cancel_slot(&mut lock(&self.inner.queue), slot);
    }

    /// Hold the queue: jobs wait until [`DerivedLane::resume`] (tests submit a burst, then let it run).
    pub fn pause(&self) {
        lock(&self.inner.queue).paused = true;
    }

    pub fn resume(&self) {
        lock(&self.inner.queue).paused = false;
        self.inner.wake.notify_all();
    }

    /// Jobs started so far.
    pub fn started(&self) -> usize {
        self.inner.started.load(Ordering::SeqCst)
    }

    /// Whether a job of `slot` waits or runs.
    pub fn busy(&self, slot: Slot) -> bool {
        let q = lock(&self.inner.queue);
        q.running.as_ref().is_some_and(|(s, _)| *s == slot) || q.waiting.iter().any(|(s, _, _)| *s == slot)
    }
}

/// Cancels and drops the waiting job of `slot` and cancels its running one.
fn cancel_slot(q: &mut Queue, slot: Slot) {
    q.waiting.retain(|(s, c, _)| {
        if *s == slot {
            c.cancel();
        }
        *s != slot
    });
    if let Some((s, c)) = &q.running
        && *s == slot
    {
        c.cancel();
    }
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // A job that panicked leaves the queue consistent (it is only touched under the lock).
    m.lock().unwrap_or_else(|e| e.into_inner())
}

fn run_loop(weak: std::sync::Weak<Inner>) {
    loop {
        let Some(inner) = weak.upgrade() else { return };
        let job = {
            let mut q = lock(&inner.queue);
            loop {
                if !q.paused
                    && let Some(job) = q.waiting.pop_front()
                {
                    break Some(job);
                }
                // Wake now and then to notice that every handle is gone.
                let (guard, _) = inner.wake.wait_timeout(q, std::time::Duration::from_millis(500)).unwrap_or_else(|e| e.into_inner());
                q = guard;
                if Arc::strong_count(&inner) == 1 {
                    q.thread = false;
                    break None;
                }
            }
        };
        let Some((slot, cancel, task)) = job else { return };
        if cancel.is_cancelled() {
            continue;
        }
        lock(&inner.queue).running = Some((slot, cancel.clone()));
        inner.started.fetch_add(1, Ordering::SeqCst);
        // A panicking job must not take the lane down with it: the memo sees its channel
        // close and reports the computation as lost.
        let _ = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| inner.run(|| task(&cancel))));
        lock(&inner.queue).running = None;
        let notify = lock(&inner.notify).clone();
        drop(inner);
        if let Some(n) = notify {
            n();
        }
    }
}

/// The latest value computed for a key, and at most one computation on its way.
pub struct Memo<K, V> {
    slot: Slot,
    current: Option<(K, Arc<V>)>,
    pending: Option<(K, CancelToken, Receiver<V>)>,
    /// A value arrived that [`Memo::take_fresh`] has not handed out yet.
    fresh: bool,
    /// A computation ended without a value (its job panicked): what it was for.
    pub lost: Option<K>,
}

impl<K: Clone + PartialEq + Send + 'static, V: Send + 'static> Memo<K, V> {
    /// A memo with its own lane slot (`name` and a number unique to this memo).
    pub fn new(name: &'static str) -> Self {
        Self { slot: Slot::new(name), current: None, pending: None, fresh: false, lost: None }
    }

    /// Make sure the value for `key` is there or on its way: nothing happens when it is current
    /// or pending; otherwise `compute` goes to the lane, replacing the pending computation.
    /// `compute` returns `None` when it saw its token cancelled.
    pub fn request(&mut self, lane: &DerivedLane, key: K, compute: impl FnOnce(&CancelToken) -> Option<V> + Send + 'static) {
        if self.current.as_ref().is_some_and(|(k, _)| *k == key) || self.pending.as_ref().is_some_and(|(k, _, _)| *k == key) {
            return;
        }
        let (tx, rx) = mpsc::channel();
        let cancel = CancelToken::new();
        if let Some((_, c, _)) = self.pending.take() {
            c.cancel();
        }
        self.pending = Some((key, cancel.clone(), rx));
        lane.submit(self.slot, cancel, move |c| {
            if let Some(v) = compute(c)
                && !c.is_cancelled()
            {
                // The receiver is gone when a newer request replaced this one: nothing to do then.
                let _ = tx.send(v);
            }
        });
        self.poll();
    }

    /// Take a finished value; true when one arrived.
    pub fn poll(&mut self) -> bool {
        let Some((_, _, rx)) = &self.pending else { return false };
        match rx.try_recv() {
            Ok(v) => {
                let (k, _, _) = self.pending.take().expect("pending");
                self.current = Some((k, Arc::new(v)));
                self.fresh = true;
                true
            }
            Err(TryRecvError::Empty) => false,
            Err(TryRecvError::Disconnected) => {
                let (k, c, _) = self.pending.take().expect("pending");
                if !c.is_cancelled() {
                    self.lost = Some(k);
                }
                false
            }
        }
    }

    /// Block until the pending computation is done (snapshots, tests); true when a value arrived.
    pub fn wait(&mut self) -> bool {
        let Some((k, c, rx)) = self.pending.take() else { return false };
        match rx.recv() {
            Ok(v) => {
                self.current = Some((k, Arc::new(v)));
                self.fresh = true;
                true
            }
            Err(_) => {
                if !c.is_cancelled() {
                    self.lost = Some(k);
                }
                false
            }
        }
    }

    /// The value that arrived since the last call, once (however it arrived: poll or wait).
    pub fn take_fresh(&mut self) -> Option<(K, Arc<V>)> {
        if !std::mem::take(&mut self.fresh) {
            return None;
        }
        self.current.clone()
    }

    /// The latest value (possibly for an older key while a newer one computes).
    pub fn value(&self) -> Option<&Arc<V>> {
        self.current.as_ref().map(|(_, v)| v)
    }

    /// The key of [`Memo::value`].
    pub fn key(&self) -> Option<&K> {
        self.current.as_ref().map(|(k, _)| k)
    }

    /// The key being computed, if any.
    pub fn pending_key(&self) -> Option<&K> {
        self.pending.as_ref().map(|(k, _, _)| k)
    }

    pub fn busy(&self) -> bool {
        self.pending.is_some()
    }

    /// Drop the value and cancel the pending computation.
    pub fn clear(&mut self) {
        self.cancel();
        self.current = None;
        self.fresh = false;
        self.lost = None;
    }

    /// Cancel the pending computation, keeping the value.
    pub fn cancel(&mut self) {
        if let Some((_, c, _)) = self.pending.take() {
            c.cancel();
        }
    }
}

