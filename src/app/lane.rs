//! The controller's derived lane ([`super::controller`]): everything derived from a result off
//! the UI thread (correspondences, the dynamic analysis, attention maps and statistics, file
//! sniffing, exports), and [`Memo`], what the state keeps of each kind of derived value: the
//! latest value, what it was computed for, and the request on its way.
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
//! A [`Memo`]'s job ends in an [`Arrival`] (its slot, key and value, or the news that it was
//! lost), not in a handle of its own: the lane hands it to its sink — the controller's event
//! channel ([`DerivedLane::connect`], as `EventKind::Derived`), where the session applies it
//! in order with every other event — or, on a lane no controller owns (`snapshot`, the
//! headless renderer, tests), keeps it for [`DerivedLane::arrived`]; `AppState::settle` is that
//! path's driver: it waits until the lane is idle ([`DerivedLane::wait_idle`]) and applies what
//! arrived. The state offers each arrival to its memos ([`Memo::offer`]): the one whose slot it
//! is takes it when it is still for the key asked for last, and drops it otherwise (stale).
//! `Memo` stays because the state needs, per kind of value, the latest value and its key (views
//! read them), the key on its way (a repeated request starts nothing), and that request's token
//! (cancelled when the document changes).

use std::any::Any;
use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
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
    /// Where the memos' values go (jobs hold it, not the lane).
    outbox: Arc<Outbox>,
}

/// A memo's value that arrived, or the news that its computation was lost (its job panicked or
/// gave up uncancelled): for the memo of `slot`, computed for `key`.
pub struct Arrival {
    pub slot: Slot,
    key: Box<dyn Any + Send>,
    value: Option<Box<dyn Any + Send>>,
}

impl std::fmt::Debug for Arrival {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Arrival({}, {})", self.slot.work, if self.value.is_some() { "value" } else { "lost" })
    }
}

/// What takes each arrival on a connected lane (the controller's event channel).
type Sink = Arc<dyn Fn(Arrival) + Send + Sync>;

/// Where arrivals go: the sink ([`DerivedLane::connect`]) or, without one, the inbox.
#[derive(Default)]
struct Outbox {
    sink: Mutex<Option<Sink>>,
    inbox: Mutex<Vec<Arrival>>,
}

impl Outbox {
    fn deliver(&self, a: Arrival) {
        // Not under the sink's lock: the sink sends an event and wakes the UI.
        let sink = lock(&self.sink).clone();
        match sink {
            Some(sink) => sink(a),
            None => lock(&self.inbox).push(a),
        }
    }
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

    /// Hand every arrival from now on to `sink` (the controller's event channel) instead of
    /// keeping it for [`Self::arrived`].
    pub fn connect(&self, sink: impl Fn(Arrival) + Send + Sync + 'static) {
        *lock(&self.inner.outbox.sink) = Some(Arc::new(sink));
    }

    /// The arrivals kept since the last call (a lane with no [`Self::connect`]ed sink).
    pub fn arrived(&self) -> Vec<Arrival> {
        std::mem::take(&mut *lock(&self.inner.outbox.inbox))
    }

    /// Block until no job waits or runs: every arrival of the jobs submitted before is then
    /// delivered. A paused lane with jobs waiting never gets there ([`Self::resume`] first).
    pub fn wait_idle(&self) {
        let mut q = lock(&self.inner.queue);
        while !q.waiting.is_empty() || q.running.is_some() {
            q = self.inner.wake.wait(q).unwrap_or_else(|e| e.into_inner());
        }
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
                    // Running from the moment it leaves the queue: `wait_idle` never sees a gap.
                    q.running = Some((job.0, job.1.clone()));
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
        let Some((_, cancel, task)) = job else { return };
        if !cancel.is_cancelled() {
            inner.started.fetch_add(1, Ordering::SeqCst);
            // A panicking job must not take the lane down with it (a memo's job reports itself
            // lost; see `Memo::request`).
            let _ = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| inner.run(|| task(&cancel))));
        }
        lock(&inner.queue).running = None;
        inner.wake.notify_all();
        let notify = lock(&inner.notify).clone();
        drop(inner);
        if let Some(n) = notify {
            n();
        }
    }
}

/// The latest value computed for a key, and at most one computation on its way (its value comes
/// back as an [`Arrival`], see the module doc).
pub struct Memo<K, V> {
    slot: Slot,
    current: Option<(K, Arc<V>)>,
    pending: Option<(K, CancelToken)>,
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
        if self.current.as_ref().is_some_and(|(k, _)| *k == key) || self.pending.as_ref().is_some_and(|(k, _)| *k == key) {
            return;
        }
        self.cancel();
        let cancel = CancelToken::new();
        self.pending = Some((key.clone(), cancel.clone()));
        let (slot, outbox) = (self.slot, lane.inner.outbox.clone());
        lane.submit(slot, cancel, move |c| {
            let value = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| compute(c))).ok().flatten();
            // A replaced or cancelled request's value is nobody's.
            if !c.is_cancelled() {
                outbox.deliver(Arrival { slot, key: Box::new(key), value: value.map(|v| Box::new(v) as Box<dyn Any + Send>) });
            }
        });
    }

    /// Take `a` when it is this memo's: its value becomes current when it is for the key asked
    /// for last (a stale one is dropped). Returns `a` when it belongs to another memo.
    pub fn offer(&mut self, a: Arrival) -> Option<Arrival> {
        if a.slot != self.slot {
            return Some(a);
        }
        let for_pending = a.key.downcast_ref::<K>().is_some_and(|k| self.pending.as_ref().is_some_and(|(p, _)| p == k));
        if for_pending {
            let (k, _) = self.pending.take().expect("checked above");
            match a.value.and_then(|v| v.downcast::<V>().ok()) {
                Some(v) => {
                    self.current = Some((k, Arc::from(v)));
                    self.fresh = true;
                }
                None => self.lost = Some(k),
            }
        }
        None
    }

    /// The value that arrived since the last call, once.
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
        self.pending.as_ref().map(|(k, _)| k)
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
        if let Some((_, c)) = self.pending.take() {
            c.cancel();
        }
    }
}
