//! The controller: the one way work leaves the UI thread. Commands go in — a network [`Job`]
//! (open, run, compare, reverse run, sequence, a pair's attention) through [`Controller::submit`],
//! derived work (sorting opened files, an export) through [`Controller::derive`], state-side
//! derived values (correspondences, analyses, attention maps and statistics) through the
//! [`DerivedLane`] ([`Controller::lane`]) the state's memos submit to — and [`Event`]s come out,
//! in order, on one channel: progress, a sequence run's partial results, exactly one
//! [`Outcome`] per job (done, failed, cancelled, superseded), and each derived value as it
//! arrives ([`EventKind::Derived`]: the lane is connected to this channel; latest wins per
//! slot, a stale value is dropped by its memo's key). The session's `poll` drains the events
//! and applies each to the state; nothing is read from a side slot or a job's own handle, so
//! there is no ordering rule between a run's last partial snapshot and its outcome (the
//! snapshot is simply the event before it). The paths with no window and no network
//! (`snapshot`, the headless renderer, tests) hold a lane no controller owns; it keeps the
//! arrivals, and `AppState::settle` waits for the lane to be idle and applies them.
//!
//! How it works — two lanes:
//! * **The network lane**: one thread owns the engines. Each job carries everything it was
//!   asked for: a network job its [`ModelKey`] (checkpoint, backend, input size) and its
//!   images. The lane loads the engine the key names when it is not the one loaded (with the
//!   command line's cpu options, `--threads` …) and drops the old engine first: after a failed
//!   load no engine is loaded, and [`Controller::engine`] (what the panel shows) says so. One
//!   run slot, latest wins: a submitted job replaces the job waiting (answered
//!   [`Outcome::Superseded`]) and cancels the running one; submitting the job already waiting or
//!   running coalesces into it. Each job has its own [`CancelToken`]: a cancel pressed while a
//!   checkpoint loads is honoured as soon as the load returns (the run never starts). The
//!   lane builds the [`PairModel`] (point cloud, k-d trees) before the outcome, so the UI never
//!   waits and keeps showing the previous result until the new one is ready.
//!   - Compare mode ([`Job::Compare`]): A runs as in [`Job::Run`], then model B on A's
//!     preprocessed images (and on them swapped, for B's analysis, when asked), with B's engine
//!     kept in a second slot (A's serves when B is the same checkpoint and backend); B's result
//!     comes beside A's scene in [`Outcome::Scene`], a failure of B as its message there, never
//!     costing A's result. A plain run drops B's engine.
//!   - Intervention ([`Job::Intervene`]): model B is A's own engine run again on A's inputs
//!     with key tokens masked out of the decoder's cross-attention; it ends
//!     [`Outcome::Intervention`].
//!   - Sequences ([`Job::Sequence`]): the frames run through [`crate::scene::pipeline`] with the
//!     stage, pairs done/total and ETA as progress events and the job's cancel flag checked
//!     between images, pairs and iterations. What has arrived (the frames, then each pair) is an
//!     [`EventKind::Partial`] snapshot; a cancelled or failed run sends its last snapshot again,
//!     marked stopped, before its outcome. [`Job::OpenScene`] reads a `reconstruct` output.
//! * **The derived lane** ([`super::lane`]): one background thread, one job per slot, latest
//!   wins, a [`CancelToken`] each, every job inside a rayon pool of `--threads` workers — the
//!   loaded engine's, which the network lane shares with it ([`Network::pool`]), and model B's
//!   own engine's while B runs (A's pool is idle then), so both lanes together keep to N cores;
//!   the inline lane (tests) completes each job at submission.
//!
//! What the network lane runs a job with is a [`Loader`] of [`Network`]s: the real one loads
//! [`Engine`]s; tests give one whose loads and runs they hold and release.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{self, Receiver, Sender};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::Instant;

use crate::dynamic::pair_analysis::ground_truth_predictions;
pub use super::lane::{Arrival, CancelToken, DerivedLane, SharedPool, Slot};
use crate::compare::model_b::ModelB;
use crate::sniff::FileKind;
use crate::pair::{DocId, ModelKey, RunInfo, RunInputs, PairModel, patch_size_of};
use crate::scene::sequence_data::{PairEntry, PairSource, Pending, SequenceData};
use crate::scene::SceneGraph;
use crate::scene::pairs::PairPrediction;
use crate::scene::pipeline::{Control, Partial, ReconstructOptions, Reconstruction};
use crate::engine::{BackendChoice, Engine, Progress, RunOptions};
use crate::error::{Error, Result};
use crate::model::cross_attention::KeyMask;
use crate::prediction::{Prediction, ViewInput};

pub type JobId = u64;

/// The engine the network lane has loaded, as the panel shows it.
#[derive(Clone, Debug, PartialEq)]
pub struct EngineInfo {
    pub spec: String,
    /// The backend asked for (`auto` included; `description` says what it became).
    pub backend: BackendChoice,
    /// Checkpoint family such as `512-dpt`.
    pub family: String,
    /// Backend and adapter, e.g. `cpu (2 threads)`.
    pub description: String,
    /// How `auto` chose.
    pub choice_note: Option<String>,
    /// The loader's and model's warnings, one line each.
    pub warnings: Vec<String>,
}

/// A loaded network as the network lane uses it.
pub trait Network: Send + Sync {
    /// Family, description, choice note and warnings (`spec` and `backend` are filled in by the lane).
    fn info(&self) -> EngineInfo;
    fn patch_size(&self) -> usize;
    /// The network's thread pool, for the derived lane to share (None: it has none to share).
    fn pool(self: Arc<Self>) -> Option<SharedPool> {
        None
    }
    fn run_pair(&self, img1: &Path, img2: &Path, opts: &RunOptions) -> Result<Prediction>;
    /// Run on already preprocessed views (model B on A's inputs).
    fn run_inputs(&self, view1: ViewInput, view2: ViewInput, opts: &RunOptions) -> Result<Prediction> {
        let _ = (view1, view2, opts);
        Err(Error::invalid("this network cannot run on preprocessed inputs"))
    }
    /// [`Self::run_inputs`] with `mask`'s key tokens out of the cross-attention (an intervention).
    fn run_inputs_masked(&self, view1: ViewInput, view2: ViewInput, opts: &RunOptions, mask: &KeyMask) -> Result<Prediction> {
        let _ = (view1, view2, opts, mask);
        Err(Error::invalid("this network cannot run with masked key tokens"))
    }
    /// A sequence end to end ([`crate::scene::pipeline`]): the aligned scene with every pair's
    /// pointmaps (the graph's and the consecutive ones the analysis added).
    fn reconstruct(&self, paths: &[PathBuf], opts: &ReconstructOptions, ctl: &Control<'_>) -> Result<Reconstruction> {
        let _ = (paths, opts, ctl);
        Err(Error::invalid("this network cannot run sequences"))
    }
}

/// Loads networks; `cancel` is the job's (a loader may give up early when it is set).
pub trait Loader: Send + 'static {
    fn load(&mut self, spec: &str, backend: BackendChoice, cancel: &CancelToken) -> Result<Box<dyn Network>>;
}

impl Network for Engine {
    fn info(&self) -> EngineInfo {
        EngineInfo {
            spec: self.source.clone(),
            backend: BackendChoice::Auto,
            family: self.config().family(),
            description: self.description(),
            choice_note: self.choice_note.clone(),
            warnings: self.warnings.clone(),
        }
    }

    fn patch_size(&self) -> usize {
        self.config().patch_size
    }

    fn pool(self: Arc<Self>) -> Option<SharedPool> {
        Some(Arc::new(move |f: &mut (dyn FnMut() + Send)| self.on_pool(f)))
    }

    fn run_pair(&self, img1: &Path, img2: &Path, opts: &RunOptions) -> Result<Prediction> {
        Engine::run_pair(self, img1, img2, opts)
    }

    fn run_inputs(&self, view1: ViewInput, view2: ViewInput, opts: &RunOptions) -> Result<Prediction> {
        Engine::run_inputs(self, view1, view2, opts)
    }

    fn run_inputs_masked(&self, view1: ViewInput, view2: ViewInput, opts: &RunOptions, mask: &KeyMask) -> Result<Prediction> {
        Engine::run_inputs_masked(self, view1, view2, opts, mask)
    }

    fn reconstruct(&self, paths: &[PathBuf], opts: &ReconstructOptions, ctl: &Control<'_>) -> Result<Reconstruction> {
        crate::scene::easi3r::reconstruct_with_masks(self, paths, opts, ctl)
    }
}

/// The real loader: [`Engine::load_with`] the cpu options (`--threads` …).
#[derive(Default)]
pub struct EngineLoader {
    pub cpu: crate::backend::cpu::CpuOptions,
}

impl Loader for EngineLoader {
    fn load(&mut self, spec: &str, backend: BackendChoice, _cancel: &CancelToken) -> Result<Box<dyn Network>> {
        Ok(Box::new(Engine::load_with(spec, backend, &self.cpu)?))
    }
}

#[derive(Clone, Debug, PartialEq)]
pub enum Job {
    /// Run the network on a pair, loading the model first when it is not the one loaded.
    Run { model: ModelKey, images: [PathBuf; 2] },
    /// The reverse order (images swapped) of the result `scene`, made from `images` in the
    /// forward order, for its dynamic analysis.
    Reverse { model: ModelKey, images: [PathBuf; 2], scene: DocId },
    /// An `infer --out` prediction file.
    OpenPrediction(PathBuf),
    /// A synthetic pair's `d2viz-gt` file: its SDAP targets as the prediction (both orders).
    OpenGroundTruth(PathBuf),
    /// Run A as [`Job::Run`], then `model_b` on A's preprocessed images (and, with `reverse_b`,
    /// on them swapped): A's scene with B's result beside it ([`Outcome::Scene`]).
    Compare { model: ModelKey, model_b: ModelKey, images: [PathBuf; 2], reverse_b: bool },
    /// Reconstruct a sequence of images (in order) with the scene graph `graph`; with
    /// `attn_dynamic`, Easi3R's masks too (every pair keeps its attention until reduced).
    Sequence { model: ModelKey, images: Vec<PathBuf>, graph: SceneGraph, attn_dynamic: bool },
    /// A `d2viz reconstruct --out` folder (or its `scene.safetensors`), with its kept pairs.
    OpenScene(PathBuf),
    /// Run pair `pair` of a sequence again on its frames, keeping the attention (the pair's q/k
    /// were not kept).
    PairAttention { model: ModelKey, seq: crate::scene::sequence_data::SeqRef, pair: usize },
    /// Model B = `model` (A's) on the inputs of `scene` (A's result) with `mask`'s key tokens
    /// out of the decoder's cross-attention (`what` says which, for B's label), and on them
    /// swapped with `reverse`.
    Intervene { model: ModelKey, scene: SceneRef, mask: KeyMask, what: String, reverse: bool },
}

/// A pair's result in a job: the same job when it is the same pair.
#[derive(Clone)]
pub struct SceneRef(pub Arc<PairModel>);

impl PartialEq for SceneRef {
    fn eq(&self, other: &Self) -> bool {
        self.0.id == other.0.id
    }
}

impl std::fmt::Debug for SceneRef {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "SceneRef({})", self.0.info.source)
    }
}

/// Model B's result beside A's scene ([`Job::Compare`]), or why there is none.
pub type ModelBResult = std::result::Result<Arc<ModelB>, String>;

/// Opened files, each with what its header says it is.
pub type Sorted = Vec<(PathBuf, std::result::Result<FileKind, String>)>;

/// How a job ended: every job gets exactly one.
pub enum Outcome {
    /// A pair's scene and, in compare mode, model B's result on its inputs.
    Scene(Box<PairModel>, Option<ModelBResult>),
    Sequence(Box<SequenceData>),
    /// Pair `pair` of the sequence whose cloud generation is `seq`, run again with its attention.
    PairScene { seq: DocId, pair: usize, scene: Box<PairModel> },
    /// The reverse order of the scene whose `cloud.generation` is `scene`.
    Reverse { scene: DocId, pred: Box<Prediction> },
    /// [`Job::Intervene`]'s model B for the pair `scene`, or why there is none.
    Intervention { scene: DocId, mask: KeyMask, b: std::result::Result<Arc<crate::compare::model_b::ModelB>, String> },
    /// `what` names the file or step, `error` the reason.
    Failed { what: String, error: String },
    Cancelled,
    /// Replaced by a newer job before it started.
    Superseded,
    /// Opened files sorted by their headers ([`Controller::derive`]).
    Sorted(Sorted),
    /// An export: what was written, or why not.
    Exported(std::result::Result<String, String>),
}

/// What comes out of the controller, in the order it happened.
pub struct Event {
    pub job: JobId,
    pub kind: EventKind,
}

pub enum EventKind {
    /// Where the running job is.
    Progress(Progress),
    /// A sequence run's results so far ([`Job::Sequence`]): each replaces the one before.
    Partial(Arc<SequenceData>),
    /// The job's one outcome (nothing of it comes after).
    Done(Outcome),
    /// A state-side derived value (correspondences, an analysis, attention maps…) from the
    /// derived lane, for the memo of its slot (`AppState::apply_derived`); its event's `job` is
    /// [`DERIVED`]: the slot says whose it is.
    Derived(Arrival),
}

/// The job id of every [`EventKind::Derived`] event (no job's: ids start at 1).
pub const DERIVED: JobId = 0;

/// A job's outcome ([`Controller::recv`]).
pub struct Reply {
    pub job: JobId,
    pub outcome: Outcome,
}

/// The events' way out: the channel and the UI's wake-up.
#[derive(Clone)]
struct Events {
    tx: Sender<Event>,
    repaint: Arc<dyn Fn() + Send + Sync>,
}

impl Events {
    fn send(&self, job: JobId, kind: EventKind) {
        // The receiver is gone only when the controller is: nobody waits then.
        let _ = self.tx.send(Event { job, kind });
        (self.repaint)();
    }
}

/// What the network lane has done (the tests check that sliders start no work, runs coalesce…).
#[derive(Debug, Default)]
pub struct Counters {
    /// Jobs started.
    pub jobs: AtomicUsize,
    /// Network runs (forward and reverse).
    pub network_runs: AtomicUsize,
    /// Checkpoint loads tried.
    pub loads: AtomicUsize,
}

struct Entry {
    id: JobId,
    job: Job,
    cancel: CancelToken,
}

#[derive(Default)]
struct RunSlot {
    waiting: Option<Entry>,
    running: Option<(JobId, Job, CancelToken)>,
    closed: bool,
}

struct Shared {
    slot: Mutex<RunSlot>,
    wake: Condvar,
    events: Events,
    engine: Mutex<Option<EngineInfo>>,
    /// Model B's engine, when one is loaded besides A's.
    engine_b: Mutex<Option<EngineInfo>>,
    counters: Counters,
    next_id: AtomicU64,
    /// The derived lane, which runs on the loaded engine's pool.
    lane: DerivedLane,
}

/// Commands in, events out (see the module doc).
pub struct Controller {
    shared: Arc<Shared>,
    rx: Receiver<Event>,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl Controller {
    /// Start the lanes with the real engine loader; `repaint` wakes the UI when something arrives.
    pub fn spawn(repaint: impl Fn() + Send + Sync + 'static) -> Self {
        Self::with_cpu(crate::backend::cpu::CpuOptions::default(), repaint)
    }

    /// [`Self::spawn`] with the engines loaded with `cpu` and the derived lane on `cpu.threads`
    /// workers, so `--threads N` caps both lanes.
    pub fn with_cpu(cpu: crate::backend::cpu::CpuOptions, repaint: impl Fn() + Send + Sync + 'static) -> Self {
        let lane = DerivedLane::with_threads(cpu.threads);
        Self::with_parts(EngineLoader { cpu }, lane, repaint)
    }

    /// The lanes with `loader`'s networks and a derived lane on every core (tests).
    pub fn with_loader(loader: impl Loader, repaint: impl Fn() + Send + Sync + 'static) -> Self {
        Self::with_parts(loader, DerivedLane::default(), repaint)
    }

    pub fn with_parts(loader: impl Loader, lane: DerivedLane, repaint: impl Fn() + Send + Sync + 'static) -> Self {
        let (tx, rx) = mpsc::channel();
        let events = Events { tx, repaint: Arc::new(repaint) };
        let derived = events.clone();
        lane.connect(move |a| derived.send(DERIVED, EventKind::Derived(a)));
        let shared = Arc::new(Shared {
            slot: Mutex::default(),
            wake: Condvar::new(),
            events,
            engine: Mutex::default(),
            engine_b: Mutex::default(),
            counters: Counters::default(),
            next_id: AtomicU64::new(1),
            lane,
        });
        let s = shared.clone();
        std::thread::Builder::new()
            .name("d2viz-network".into())
            .spawn(move || thread_main(s, Box::new(loader)))
            .expect("spawning a thread only fails when the OS is out of resources");
        Self { shared, rx }
    }

    /// The derived lane (the state's memos submit to it).
    pub fn lane(&self) -> &DerivedLane {
        &self.shared.lane
    }

    /// Run `work` on the derived lane in a slot of its own; its outcome comes as an event (a
    /// job that panics ends [`Outcome::Failed`]).
    pub fn derive(&self, what: &'static str, work: impl FnOnce(&CancelToken) -> Outcome + Send + 'static) -> JobId {
        let id = self.shared.next_id.fetch_add(1, Ordering::SeqCst);
        let events = self.shared.events.clone();
        self.shared.lane.submit(Slot::new(what), CancelToken::new(), move |c| {
            let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| work(c)))
                .unwrap_or_else(|_| Outcome::Failed { what: what.into(), error: "stopped unexpectedly (see the terminal)".into() });
            events.send(id, EventKind::Done(outcome));
        });
        id
    }

    /// Queue `job` (latest wins); returns its id, or the id of the same job already waiting or running.
    pub fn submit(&self, job: Job) -> JobId {
        let mut slot = lock(&self.shared.slot);
        if let Some((id, running, cancel)) = &slot.running
            && *running == job
            && !cancel.is_cancelled()
        {
            return *id;
        }
        if let Some(w) = &slot.waiting
            && w.job == job
        {
            return w.id;
        }
        if let Some(old) = slot.waiting.take() {
            self.reply(old.id, Outcome::Superseded);
        }
        if let Some((_, _, cancel)) = &slot.running {
            cancel.cancel();
        }
        let id = self.shared.next_id.fetch_add(1, Ordering::SeqCst);
        slot.waiting = Some(Entry { id, job, cancel: CancelToken::new() });
        drop(slot);
        self.shared.wake.notify_all();
        id
    }

    /// Cancel the running job and drop the waiting one (answered [`Outcome::Cancelled`]).
    pub fn cancel(&self) {
        let mut slot = lock(&self.shared.slot);
        if let Some(old) = slot.waiting.take() {
            self.reply(old.id, Outcome::Cancelled);
        }
        if let Some((_, _, cancel)) = &slot.running {
            cancel.cancel();
        }
    }

    fn reply(&self, job: JobId, outcome: Outcome) {
        self.shared.events.send(job, EventKind::Done(outcome));
    }

    /// Whether a job waits or runs.
    pub fn pending(&self) -> bool {
        let slot = lock(&self.shared.slot);
        slot.waiting.is_some() || slot.running.is_some()
    }

    /// Block until no network job waits or runs (tests, then a poll takes the events).
    pub fn wait_idle(&self) {
        let mut slot = lock(&self.shared.slot);
        while slot.waiting.is_some() || slot.running.is_some() {
            slot = self.shared.wake.wait(slot).unwrap_or_else(|e| e.into_inner());
        }
    }

    /// The engine loaded now (`None` before the first load and after a failed one).
    pub fn engine(&self) -> Option<EngineInfo> {
        lock(&self.shared.engine).clone()
    }

    /// Model B's engine loaded now, when it is not A's.
    pub fn engine_b(&self) -> Option<EngineInfo> {
        lock(&self.shared.engine_b).clone()
    }

    /// The next event, if one is there.
    pub fn try_event(&self) -> Option<Event> {
        self.rx.try_recv().ok()
    }

    /// Block for the next event (tests).
    pub fn next_event(&self) -> Option<Event> {
        self.rx.recv().ok()
    }

    /// Block for the next job's outcome, passing over progress and partial results (tests).
    pub fn recv(&self) -> Option<Reply> {
        loop {
            let event = self.next_event()?;
            if let EventKind::Done(outcome) = event.kind {
                return Some(Reply { job: event.job, outcome });
            }
        }
    }

    /// Jobs started so far.
    pub fn jobs(&self) -> usize {
        self.shared.counters.jobs.load(Ordering::SeqCst)
    }

    /// Network runs so far.
    pub fn network_runs(&self) -> usize {
        self.shared.counters.network_runs.load(Ordering::SeqCst)
    }

    /// Checkpoint loads tried so far.
    pub fn loads(&self) -> usize {
        self.shared.counters.loads.load(Ordering::SeqCst)
    }
}

impl Drop for Controller {
    fn drop(&mut self) {
        let mut slot = lock(&self.shared.slot);
        slot.closed = true;
        if let Some((_, _, cancel)) = &slot.running {
            cancel.cancel();
        }
        drop(slot);
        self.shared.wake.notify_all();
    }
}

fn thread_main(shared: Arc<Shared>, mut loader: Box<dyn Loader>) {
    let mut engine: Option<(ModelKey, Arc<dyn Network>)> = None;
    let mut engine_b: Option<(ModelKey, Arc<dyn Network>)> = None;
    loop {
        let entry = {
            let mut slot = lock(&shared.slot);
            loop {
                if slot.closed {
                    return;
                }
                if let Some(e) = slot.waiting.take() {
                    slot.running = Some((e.id, e.job.clone(), e.cancel.clone()));
                    break e;
                }
                slot = shared.wake.wait(slot).unwrap_or_else(|e| e.into_inner());
            }
        };
        shared.counters.jobs.fetch_add(1, Ordering::SeqCst);
        let mut ctx = JobCtx { shared: &shared, job: entry.id, loader: loader.as_mut(), engine: &mut engine, engine_b: &mut engine_b, cancel: &entry.cancel };
        let outcome = match ctx.handle(entry.job) {
            Err(Error::Cancelled) => Outcome::Cancelled,
            Err(e) => Outcome::Failed { what: "run".into(), error: e.to_string() },
            Ok(o) => o,
        };
        // Reply under the slot lock: a submit sees the job either running and unanswered, or
        // gone and answered, never answered and still running (it would coalesce into it).
        let mut slot = lock(&shared.slot);
        slot.running = None;
        shared.events.send(entry.id, EventKind::Done(outcome));
        drop(slot);
        shared.wake.notify_all();
    }
}

/// Model B's network and whether it is an engine of its own (not A's).
type EngineB = (Arc<dyn Network>, bool);

/// The derived lane on another engine's pool while this lives, then back on `restore`.
struct LentPool<'a> {
    lane: &'a DerivedLane,
    restore: Option<SharedPool>,
}

impl<'a> LentPool<'a> {
    fn lend(lane: &'a DerivedLane, pool: Option<SharedPool>, restore: Option<SharedPool>) -> Self {
        lane.share_pool(pool);
        Self { lane, restore }
    }
}

impl Drop for LentPool<'_> {
    fn drop(&mut self) {
        self.lane.share_pool(self.restore.take());
    }
}

struct JobCtx<'a> {
    shared: &'a Shared,
    job: JobId,
    loader: &'a mut dyn Loader,
    engine: &'a mut Option<(ModelKey, Arc<dyn Network>)>,
    engine_b: &'a mut Option<(ModelKey, Arc<dyn Network>)>,
    cancel: &'a CancelToken,
}

impl JobCtx<'_> {
    fn progress(&self, stage: String, fraction: f32) {
        self.shared.events.send(self.job, EventKind::Progress(Progress { stage, fraction }));
    }

    fn check_cancel(&self) -> Result<()> {
        if self.cancel.is_cancelled() { Err(Error::Cancelled) } else { Ok(()) }
    }

    /// The engine for `model`, loaded if needed; `Ok(Err(outcome))` when the load failed.
    fn ensure_engine(&mut self, model: &ModelKey) -> Result<std::result::Result<(), Outcome>> {
        self.check_cancel()?;
        if self.engine.as_ref().is_some_and(|(k, _)| k.same_engine(model)) {
            return Ok(Ok(()));
        }
        // Drop the old engine first: its memory is needed, and it must not serve this request.
        self.shared.lane.share_pool(None);
        *self.engine = None;
        *lock(&self.shared.engine) = None;
        self.progress(format!("loading {} ({} backend)", model.spec, backend_name(model.backend)), 0.0);
        self.shared.counters.loads.fetch_add(1, Ordering::SeqCst);
        match self.loader.load(&model.spec, model.backend, self.cancel) {
            Ok(net) => {
                let info = EngineInfo { spec: model.spec.clone(), backend: model.backend, ..net.info() };
                *lock(&self.shared.engine) = Some(info);
                let net: Arc<dyn Network> = Arc::from(net);
                self.shared.lane.share_pool(net.clone().pool());
                *self.engine = Some((model.clone(), net));
                // A cancel pressed during the load stops the job here.
                self.check_cancel()?;
                Ok(Ok(()))
            }
            Err(Error::Cancelled) => Err(Error::Cancelled),
            Err(e) => Ok(Err(Outcome::Failed { what: format!("checkpoint {}", model.spec), error: format!("{e} (no checkpoint is loaded now)") })),
        }
    }

    /// Run options with this job's cancel flag and progress (stages prefixed by `label`).
    fn run_options(&self, size: Option<usize>, keep_attention: bool, label: &'static str) -> RunOptions {
        // The callback outlives this borrow: it holds its own handles.
        let (events, job) = (self.shared.events.clone(), self.job);
        let progress: crate::engine::ProgressFn = Arc::new(move |p: Progress| {
            events.send(job, EventKind::Progress(Progress { stage: format!("{label}{}", p.stage), fraction: p.fraction }));
        });
        RunOptions { size, keep_attention, progress: Some(progress), cancel: Some(self.cancel.flag()) }
    }

    /// A's run on the pair (and B's on its inputs when `b` is given), then the scene.
    fn run_scene(&mut self, model: ModelKey, [img1, img2]: [PathBuf; 2], b: Option<(ModelKey, bool)>) -> Result<Outcome> {
        if let Err(o) = self.ensure_engine(&model)? {
            return Ok(o);
        }
        let t0 = Instant::now();
        let opts = self.run_options(model.size, true, if b.is_some() { "model A: " } else { "" });
        let (_, net) = self.engine.as_ref().expect("loaded above");
        self.shared.counters.network_runs.fetch_add(1, Ordering::SeqCst);
        let pred = match net.run_pair(&img1, &img2, &opts) {
            Ok(p) => p,
            Err(Error::Cancelled) => return Err(Error::Cancelled),
            Err(err) => return Ok(Outcome::Failed { what: format!("{} + {}", img1.display(), img2.display()), error: err.to_string() }),
        };
        let run_ms = t0.elapsed().as_secs_f64() * 1e3;
        let info = net.info();
        let patch = net.patch_size();
        self.check_cancel()?;
        let images = [img1.display().to_string(), img2.display().to_string()];
        let inputs = RunInputs { model, images: [img1, img2] };
        let b = match b {
            Some((model_b, reverse)) => Some(self.run_b(&pred, &model_b, reverse, &inputs.images)?),
            None => None,
        };
        self.progress("preparing views (point cloud, k-d trees)".into(), 1.0);
        let info = RunInfo {
            source: inputs.model.spec.clone(),
            family: Some(info.family),
            backend: Some(info.description),
            images,
            timings: vec![("network".into(), run_ms)],
            inputs: Some(inputs),
        };
        Ok(match build_scene(pred, info, patch) {
            Outcome::Scene(s, _) => {
                let b = b.map(|b| b.and_then(|b| ModelB::new(&s.pred, b).map(Arc::new).map_err(|e| e.to_string())));
                Outcome::Scene(s, b)
            }
            other => other,
        })
    }

    /// Model B's engine: A's when B is the same checkpoint and backend, else the second slot's,
    /// loaded when it holds another (then `true`: an engine of its own); `Ok(Err(why))` when the
    /// load failed.
    fn ensure_engine_b(&mut self, model: &ModelKey) -> Result<std::result::Result<EngineB, String>> {
        self.check_cancel()?;
        if self.engine.as_ref().is_some_and(|(k, _)| k.same_engine(model)) {
            return Ok(Ok((self.engine.as_ref().expect("checked above").1.clone(), false)));
        }
        if !self.engine_b.as_ref().is_some_and(|(k, _)| k.same_engine(model)) {
            *self.engine_b = None;
            *lock(&self.shared.engine_b) = None;
            self.progress(format!("model B: loading {} ({} backend)", model.spec, backend_name(model.backend)), 0.0);
            self.shared.counters.loads.fetch_add(1, Ordering::SeqCst);
            match self.loader.load(&model.spec, model.backend, self.cancel) {
                Ok(net) => {
                    *lock(&self.shared.engine_b) = Some(EngineInfo { spec: model.spec.clone(), backend: model.backend, ..net.info() });
                    *self.engine_b = Some((model.clone(), Arc::from(net)));
                    self.check_cancel()?;
                }
                Err(Error::Cancelled) => return Err(Error::Cancelled),
                Err(e) => return Ok(Err(format!("checkpoint {}: {e}", model.spec))),
            }
        }
        Ok(Ok((self.engine_b.as_ref().expect("loaded above").1.clone(), true)))
    }

    /// Model B on A's preprocessed views `a` (its reverse order too when asked): B's scene, or
    /// why there is none.
    fn run_b(&mut self, a: &Prediction, model: &ModelKey, reverse: bool, images: &[PathBuf; 2]) -> Result<std::result::Result<PairModel, String>> {
        let opts = self.run_options(None, true, "model B: ");
        let rev_opts = RunOptions { keep_attention: false, ..self.run_options(None, false, "model B, images swapped: ") };
        let shared = self.shared;
        let counters = &shared.counters;
        let (net, own) = match self.ensure_engine_b(model)? {
            Ok(n) => n,
            Err(e) => return Ok(Err(e)),
        };
        // B's engine of its own has its own `--threads` pool: the derived lane runs on it while
        // B runs (A's is idle then), so the two lanes still keep to N busy cores.
        let _lent = own.then(|| LentPool::lend(&shared.lane, net.clone().pool(), self.engine.as_ref().and_then(|(_, a)| a.clone().pool())));
        if let Err(e) = crate::compare::align::check_runs_on(a, net.patch_size()) {
            return Ok(Err(e.to_string()));
        }
        let t0 = Instant::now();
        counters.network_runs.fetch_add(1, Ordering::SeqCst);
        let pred = match net.run_inputs(a.view1.clone(), a.view2.clone(), &opts) {
            Ok(p) => p,
            Err(Error::Cancelled) => return Err(Error::Cancelled),
            Err(e) => return Ok(Err(format!("run: {e}"))),
        };
        let run_ms = t0.elapsed().as_secs_f64() * 1e3;
        let rev = if reverse {
            counters.network_runs.fetch_add(1, Ordering::SeqCst);
            match net.run_inputs(a.view2.clone(), a.view1.clone(), &rev_opts) {
                Ok(p) => Some(Arc::new(p)),
                Err(Error::Cancelled) => return Err(Error::Cancelled),
                Err(e) => return Ok(Err(format!("reverse run (images swapped): {e}"))),
            }
        } else {
            None
        };
        let info = net.info();
        let run = RunInfo {
            source: model.spec.clone(),
            family: Some(info.family),
            backend: Some(info.description),
            images: images.clone().map(|p| p.display().to_string()),
            timings: vec![("network".into(), run_ms)],
            inputs: Some(RunInputs { model: model.clone(), images: images.clone() }),
        };
        Ok(PairModel::new(pred, run, net.patch_size()).map(|mut s| {
            s.reverse = rev;
            s
        }).map_err(|e| e.to_string()))
    }

    /// The loaded engine (A's) on `a`'s inputs with `mask` (and on them swapped, mask swapped,
    /// with `reverse`): model B, or why there is none.
    fn run_masked(&self, a: &PairModel, mask: &KeyMask, what: &str, reverse: bool) -> Result<std::result::Result<Arc<crate::compare::model_b::ModelB>, String>> {
        let opts = self.run_options(None, false, "model B (masked): ");
        let rev_opts = self.run_options(None, false, "model B (masked), images swapped: ");
        let (_, net) = self.engine.as_ref().expect("loaded by the caller");
        let (v1, v2) = (a.pred.view1.clone(), a.pred.view2.clone());
        let t0 = Instant::now();
        self.shared.counters.network_runs.fetch_add(1, Ordering::SeqCst);
        let pred = match net.run_inputs_masked(v1.clone(), v2.clone(), &opts, mask) {
            Ok(p) => p,
            Err(Error::Cancelled) => return Err(Error::Cancelled),
            Err(e) => return Ok(Err(format!("masked run: {e}"))),
        };
        let run_ms = t0.elapsed().as_secs_f64() * 1e3;
        let rev = if reverse {
            self.shared.counters.network_runs.fetch_add(1, Ordering::SeqCst);
            match net.run_inputs_masked(v2, v1, &rev_opts, &crate::compare::intervention::swapped(mask)) {
                Ok(p) => Some(Arc::new(p)),
                Err(Error::Cancelled) => return Err(Error::Cancelled),
                Err(e) => return Ok(Err(format!("masked reverse run (images swapped): {e}"))),
            }
        } else {
            None
        };
        self.check_cancel()?;
        let info = net.info();
        let run = RunInfo {
            source: format!("{} · masked: {what}", a.info.source),
            family: Some(info.family),
            backend: Some(info.description),
            images: a.info.images.clone(),
            timings: vec![("network".into(), run_ms)],
            inputs: None,
        };
        Ok(PairModel::new(pred, run, net.patch_size())
            .and_then(|mut s| {
                s.reverse = rev;
                crate::compare::model_b::ModelB::new(&a.pred, s)
            })
            .map(Arc::new)
            .map_err(|e| e.to_string()))
    }

    /// A sequence through the pipeline, its progress as "stage done/total · ETA".
    fn run_sequence(&mut self, model: ModelKey, images: Vec<PathBuf>, graph: SceneGraph, attn_dynamic: bool) -> Result<Outcome> {
        if let Err(o) = self.ensure_engine(&model)? {
            return Ok(o);
        }
        if images.len() < 2 {
            return Ok(Outcome::Failed { what: "sequence".into(), error: format!("a sequence needs at least 2 images, got {}", images.len()) });
        }
        let opts = ReconstructOptions { graph, size: model.size, keep_attention: attn_dynamic, ..ReconstructOptions::default() };
        let (events, job) = (self.shared.events.clone(), self.job);
        let report = move |p: &crate::scene::pipeline::Progress| {
            let stage = match p.stage {
                crate::scene::pipeline::Stage::Load => "loading images",
                crate::scene::pipeline::Stage::Encode => "encoding images",
                crate::scene::pipeline::Stage::Pairs => "pairs",
                crate::scene::pipeline::Stage::Dynamic => "dynamic masks",
                crate::scene::pipeline::Stage::Align => "global alignment",
            };
            let eta = p.eta_s.map_or_else(String::new, |s| format!(" · ETA {}", fmt_eta(s)));
            let fraction = if p.total > 0 { p.done as f32 / p.total as f32 } else { 0.0 };
            events.send(job, EventKind::Progress(Progress { stage: format!("sequence: {stage} {}/{}{eta}", p.done, p.total), fraction }));
        };
        let cancel = self.cancel.flag();
        let source = format!("{} · {} frames", model.spec, images.len());
        let planned = crate::scene::pipeline::planned_pairs(&opts.graph, images.len(), opts.still).map(|(p, _)| p).unwrap_or_default();
        let partials = PartialBuilder::new(self.shared, self.job, source.clone(), images.clone(), planned);
        let publish = |p: Partial<'_>| partials.add(p);
        let ctl = Control { progress: &report, cancel: Some(&cancel), partial: Some(&publish) };
        let (_, net) = self.engine.as_ref().expect("loaded above");
        self.shared.counters.network_runs.fetch_add(1, Ordering::SeqCst);
        let result = net.reconstruct(&images, &opts, &ctl);
        let result = result.and_then(|r| self.check_cancel().map(|()| r));
        let mut rec = match result {
            Ok(r) => r,
            Err(e) => {
                // What arrived stays on show, marked stopped; the reply says why.
                partials.stop();
                return match e {
                    Error::Cancelled => Err(Error::Cancelled),
                    e => Ok(Outcome::Failed { what: format!("sequence of {} images", images.len()), error: e.to_string() }),
                };
            }
        };
        self.progress("preparing views (point cloud of every frame)".into(), 1.0);
        // The result keeps the snapshots' pairs (same pointmaps, held once) when they are all there.
        let pairs = std::mem::take(&mut rec.pairs);
        let pairs = partials.pairs_for(&pairs).unwrap_or_else(|| SequenceData::pairs_of(pairs));
        let id = partials.id;
        drop(partials);
        Ok(match SequenceData::new(rec.scene, pairs, source) {
            Ok(mut d) => {
                d.id = id;
                d.paths = Some(images);
                d.notes = rec.notes;
                if let Err(e) = d.set_masks(rec.attn_dynamic, None) {
                    d.notes.push(format!("no Easi3R masks: {e}"));
                }
                Outcome::Sequence(Box::new(d))
            }
            Err(e) => Outcome::Failed { what: "sequence".into(), error: e.to_string() },
        })
    }

    fn handle(&mut self, job: Job) -> Result<Outcome> {
        match job {
            Job::Run { model, images } => {
                *self.engine_b = None;
                *lock(&self.shared.engine_b) = None;
                self.run_scene(model, images, None)
            }
            Job::Compare { model, model_b, images, reverse_b } => self.run_scene(model, images, Some((model_b, reverse_b))),
            Job::Reverse { model, images: [img1, img2], scene } => {
                if let Err(o) = self.ensure_engine(&model)? {
                    return Ok(o);
                }
                let opts = self.run_options(model.size, false, "reverse run (images swapped): ");
                let (_, net) = self.engine.as_ref().expect("loaded above");
                self.shared.counters.network_runs.fetch_add(1, Ordering::SeqCst);
                match net.run_pair(&img2, &img1, &opts) {
                    Ok(p) => Ok(Outcome::Reverse { scene, pred: Box::new(p) }),
                    Err(Error::Cancelled) => Err(Error::Cancelled),
                    Err(err) => Ok(Outcome::Failed { what: format!("reverse run {} + {}", img2.display(), img1.display()), error: err.to_string() }),
                }
            }
            Job::Sequence { model, images, graph, attn_dynamic } => self.run_sequence(model, images, graph, attn_dynamic),
            Job::Intervene { model, scene, mask, what, reverse } => {
                if let Err(o) = self.ensure_engine(&model)? {
                    return Ok(o);
                }
                let b = self.run_masked(&scene.0, &mask, &what, reverse)?;
                Ok(Outcome::Intervention { scene: scene.0.id, mask, b })
            }
            Job::PairAttention { model, seq, pair } => {
                if let Err(o) = self.ensure_engine(&model)? {
                    return Ok(o);
                }
                let data = &seq.0;
                let what = data.pairs.get(pair).map_or_else(|| format!("pair {pair}"), |p| format!("pair ({}, {})", p.i, p.j));
                let inputs = match data.pair_prediction(pair) {
                    Ok(p) => p,
                    Err(e) => return Ok(Outcome::Failed { what, error: e.to_string() }),
                };
                let opts = self.run_options(None, true, "attention of the pair: ");
                let (_, net) = self.engine.as_ref().expect("loaded above");
                self.shared.counters.network_runs.fetch_add(1, Ordering::SeqCst);
                let pred = match net.run_inputs(inputs.view1, inputs.view2, &opts) {
                    Ok(p) => p,
                    Err(Error::Cancelled) => return Err(Error::Cancelled),
                    Err(e) => return Ok(Outcome::Failed { what, error: e.to_string() }),
                };
                self.check_cancel()?;
                Ok(match data.scene_of_pair(pair, pred) {
                    Ok(scene) => Outcome::PairScene { seq: data.id, pair, scene: Box::new(scene) },
                    Err(e) => Outcome::Failed { what, error: e.to_string() },
                })
            }
            Job::OpenScene(path) => {
                self.progress(format!("reading {}", path.display()), 0.0);
                match SequenceData::open_dir(&path) {
                    Ok(d) => Ok(Outcome::Sequence(Box::new(d))),
                    Err(e) => Ok(Outcome::Failed { what: path.display().to_string(), error: e.to_string() }),
                }
            }
            Job::OpenPrediction(path) => {
                self.progress(format!("reading {}", path.display()), 0.0);
                let pred = match Prediction::load(&path) {
                    Ok(p) => p,
                    Err(e) => return Ok(Outcome::Failed { what: path.display().to_string(), error: e.to_string() }),
                };
                self.check_cancel()?;
                let patch = patch_size_of(&pred);
                let info = RunInfo { source: path.display().to_string(), ..RunInfo::default() };
                Ok(build_scene(pred, info, patch))
            }
            Job::OpenGroundTruth(path) => {
                self.progress(format!("reading {} (ground truth as prediction)", path.display()), 0.0);
                let (fwd, rev, gt) = match ground_truth_predictions(&path) {
                    Ok(x) => x,
                    Err(e) => return Ok(Outcome::Failed { what: path.display().to_string(), error: e.to_string() }),
                };
                self.check_cancel()?;
                let info = RunInfo { source: path.display().to_string(), family: Some("ground truth (SDAP targets)".into()), ..RunInfo::default() };
                Ok(match build_scene(fwd, info, crate::preprocess::PATCH) {
                    Outcome::Scene(mut s, b) => {
                        s.reverse = Some(Arc::new(rev));
                        s.ground_truth = Some((path, Arc::new(gt)));
                        Outcome::Scene(s, b)
                    }
                    other => other,
                })
            }
        }
    }
}

/// A sequence run's partial snapshots, built on the network lane as its results arrive and sent
/// as [`EventKind::Partial`] events (the frames once, then one snapshot per pair).
struct PartialBuilder<'a> {
    shared: &'a Shared,
    job: JobId,
    /// The run's sequence id (its result gets it too).
    id: DocId,
    source: String,
    paths: Vec<PathBuf>,
    planned: Vec<(usize, usize)>,
    /// One empty cloud for every snapshot (one generation: the views' caches keep).
    cloud: Arc<crate::render::scene3d::Versioned<Vec<crate::render::points::GpuPoint>>>,
    got: Mutex<(Option<Vec<crate::scene::pairs::FrameImage>>, Vec<PairEntry>)>,
}

impl<'a> PartialBuilder<'a> {
    fn new(shared: &'a Shared, job: JobId, source: String, paths: Vec<PathBuf>, planned: Vec<(usize, usize)>) -> Self {
        let id = DocId::fresh();
        let cloud = crate::render::scene3d::Versioned::new(Vec::new());
        Self { shared, job, id, source, paths, planned, cloud, got: Mutex::default() }
    }

    fn add(&self, p: Partial<'_>) {
        let mut got = lock(&self.got);
        match p {
            Partial::Frames(f) => got.0 = Some(f.to_vec()),
            Partial::Pair(p) => got.1.push(PairEntry { i: p.i, j: p.j, source: PairSource::Points(Arc::new(p.points.clone())) }),
        }
        self.publish(&got, false);
    }

    /// The last snapshot again, marked stopped (nothing more comes).
    fn stop(&self) {
        self.publish(&lock(&self.got), true);
    }

    fn publish(&self, got: &(Option<Vec<crate::scene::pairs::FrameImage>>, Vec<PairEntry>), stopped: bool) {
        let (Some(frames), pairs) = got else { return };
        let pending = Pending { pairs: self.planned.iter().copied().filter(|&(i, j)| !pairs.iter().any(|p| (p.i, p.j) == (i, j))).collect(), stopped };
        // A snapshot that does not fit its frames is not shown; the run's reply says what went wrong.
        let Ok(mut data) = SequenceData::partial(self.id, frames.clone(), pairs.clone(), pending, self.source.clone(), self.cloud.clone()) else { return };
        data.paths = Some(self.paths.clone());
        self.shared.events.send(self.job, EventKind::Partial(Arc::new(data)));
    }

    /// The snapshots' pairs, when they are the run's `pairs` in the same order.
    fn pairs_for(&self, pairs: &[PairPrediction]) -> Option<Vec<PairEntry>> {
        let got = lock(&self.got);
        (got.1.len() == pairs.len() && got.1.iter().zip(pairs).all(|(a, b)| (a.i, a.j) == (b.i, b.j))).then(|| got.1.clone())
    }
}

/// Seconds as `12 s` or `3 min 20 s`.
pub fn fmt_eta(s: f64) -> String {
    let s = s.max(0.0).round() as u64;
    if s < 60 { format!("{s} s") } else { format!("{} min {} s", s / 60, s % 60) }
}

fn build_scene(pred: Prediction, mut info: RunInfo, patch: usize) -> Outcome {
    let t = Instant::now();
    let what = info.source.clone();
    info.timings.push(("views".into(), 0.0));
    match PairModel::new(pred, info, patch) {
        Ok(mut s) => {
            if let Some(last) = s.info.timings.last_mut() {
                last.1 = t.elapsed().as_secs_f64() * 1e3;
            }
            Outcome::Scene(Box::new(s), None)
        }
        Err(e) => Outcome::Failed { what, error: e.to_string() },
    }
}

/// The name `--backend` and the settings give a backend choice.
pub fn backend_name(b: BackendChoice) -> &'static str {
    match b {
        BackendChoice::Auto => "auto",
        BackendChoice::Cpu => "cpu",
        BackendChoice::Gpu => "gpu",
    }
}
