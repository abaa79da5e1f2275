//! The network thread: it owns the engine, loads checkpoints, runs the network, opens
//! prediction and ground-truth files, and builds the [`Scene`] (point cloud, k-d trees) before
//! handing a result over, so the UI never waits and keeps showing the previous result until the
//! new one is ready.
//!
//! The protocol:
//! * Each job carries everything it was asked for: a network job its [`ModelKey`] (checkpoint,
//!   backend, input size) and its images. The worker loads the engine the key names when it is
//!   not the one loaded — so choosing another backend or checkpoint takes effect on the next run
//!   — and drops the old engine first: after a failed load no engine is loaded, and
//!   [`Worker::engine`] (what the panel shows) says so.
//! * One run slot, latest wins: a submitted job replaces the job waiting (which is answered
//!   [`Outcome::Superseded`]) and cancels the running one; submitting the job already waiting or
//!   running coalesces into it. Each job has its own [`CancelToken`]: a cancel pressed while a
//!   checkpoint loads is honoured as soon as the load returns (the run never starts).
//! * Every job gets exactly one [`Reply`], tagged with its [`JobId`]; the session ignores
//!   replies to jobs it no longer waits for.
//!
//! What the worker runs a job with is a [`Loader`] of [`Network`]s: the real one loads
//! [`Engine`]s; tests give one whose loads and runs they hold and release.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{self, Receiver, Sender};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::Instant;

use super::dynamic::ground_truth_predictions;
use super::runner::CancelToken;
use super::scene::{RunInfo, RunInputs, Scene, patch_size_of};
use crate::engine::{BackendChoice, Engine, Progress, RunOptions};
use crate::error::{Error, Result};
use crate::prediction::Prediction;

pub type JobId = u64;

/// What a network run needs loaded and how it runs: checkpoint, backend and input size.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ModelKey {
    /// `.pth`, hub folder, `model.safetensors` or hub model id.
    pub spec: String,
    pub backend: BackendChoice,
    /// Network input size (512 or 224); `None` = the checkpoint's.
    pub size: Option<usize>,
}

impl ModelKey {
    /// Whether an engine loaded for `other` serves this key (the size is a run option).
    pub fn same_engine(&self, other: &ModelKey) -> bool {
        self.spec == other.spec && self.backend == other.backend
    }
}

/// The engine the worker has loaded, as the panel shows it.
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

/// A loaded network as the worker uses it.
pub trait Network: Send {
    /// Family, description, choice note and warnings (`spec` and `backend` are filled in by the worker).
    fn info(&self) -> EngineInfo;
    fn patch_size(&self) -> usize;
    fn run_pair(&self, img1: &Path, img2: &Path, opts: &RunOptions) -> Result<Prediction>;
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

    fn run_pair(&self, img1: &Path, img2: &Path, opts: &RunOptions) -> Result<Prediction> {
        Engine::run_pair(self, img1, img2, opts)
    }
}

/// The real loader: [`Engine::load`].
pub struct EngineLoader;

impl Loader for EngineLoader {
    fn load(&mut self, spec: &str, backend: BackendChoice, _cancel: &CancelToken) -> Result<Box<dyn Network>> {
        Ok(Box::new(Engine::load(spec, backend)?))
    }
}

#[derive(Clone, Debug, PartialEq)]
pub enum Job {
    /// Run the network on a pair, loading the model first when it is not the one loaded.
    Run { model: ModelKey, images: [PathBuf; 2] },
    /// The reverse order (images swapped) of the result `scene`, made from `images` in the
    /// forward order, for its dynamic analysis.
    Reverse { model: ModelKey, images: [PathBuf; 2], scene: u64 },
    /// An `infer --out` prediction file.
    OpenPrediction(PathBuf),
    /// A synthetic pair's `d2viz-gt` file: its SDAP targets as the prediction (both orders).
    OpenGroundTruth(PathBuf),
}

pub enum Outcome {
    Scene(Box<Scene>),
    /// The reverse order of the scene whose `cloud.generation` is `scene`.
    Reverse { scene: u64, pred: Box<Prediction> },
    /// `what` names the file or step, `error` the reason.
    Failed { what: String, error: String },
    Cancelled,
    /// Replaced by a newer job before it started.
    Superseded,
}

pub struct Reply {
    pub job: JobId,
    pub outcome: Outcome,
}

/// What the worker has done (the tests check that sliders start no work, runs coalesce…).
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
struct Slot {
    waiting: Option<Entry>,
    running: Option<(JobId, Job, CancelToken)>,
    closed: bool,
}

struct Shared {
    slot: Mutex<Slot>,
    wake: Condvar,
    progress: Arc<Mutex<Option<Progress>>>,
    engine: Mutex<Option<EngineInfo>>,
    counters: Counters,
    next_id: AtomicU64,
    replies: Mutex<Sender<Reply>>,
    repaint: Arc<dyn Fn() + Send + Sync>,
}

pub struct Worker {
    shared: Arc<Shared>,
    rx: Receiver<Reply>,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl Worker {
    /// Start the thread with the real engine loader; `repaint` wakes the UI when something arrives.
    pub fn spawn(repaint: impl Fn() + Send + Sync + 'static) -> Self {
        Self::with_loader(EngineLoader, repaint)
    }

    pub fn with_loader(loader: impl Loader, repaint: impl Fn() + Send + Sync + 'static) -> Self {
        let (tx, rx) = mpsc::channel();
        let shared = Arc::new(Shared {
            slot: Mutex::default(),
            wake: Condvar::new(),
            progress: Arc::default(),
            engine: Mutex::default(),
            counters: Counters::default(),
            next_id: AtomicU64::new(1),
            replies: Mutex::new(tx),
            repaint: Arc::new(repaint),
        });
        let s = shared.clone();
        std::thread::Builder::new()
            .name("d2viz-worker".into())
            .spawn(move || thread_main(s, Box::new(loader)))
            .expect("spawning a thread only fails when the OS is out of resources");
        Self { shared, rx }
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
        let _ = lock(&self.shared.replies).send(Reply { job, outcome });
        (self.shared.repaint)();
    }

    /// Whether a job waits or runs.
    pub fn pending(&self) -> bool {
        let slot = lock(&self.shared.slot);
        slot.waiting.is_some() || slot.running.is_some()
    }

    /// Block until no job waits or runs (tests, then a poll takes the replies).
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

    pub fn try_recv(&self) -> Option<Reply> {
        self.rx.try_recv().ok()
    }

    /// Block for the next reply (tests).
    pub fn recv(&self) -> Option<Reply> {
        self.rx.recv().ok()
    }

    pub fn progress(&self) -> Option<Progress> {
        lock(&self.shared.progress).clone()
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

impl Drop for Worker {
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
    let mut engine: Option<(ModelKey, Box<dyn Network>)> = None;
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
        let mut ctx = JobCtx { shared: &shared, loader: loader.as_mut(), engine: &mut engine, cancel: &entry.cancel };
        let outcome = match ctx.handle(entry.job) {
            Err(Error::Cancelled) => Outcome::Cancelled,
            Err(e) => Outcome::Failed { what: "run".into(), error: e.to_string() },
            Ok(o) => o,
        };
        *lock(&shared.progress) = None;
        // Reply under the slot lock: a submit sees the job either running and unanswered, or
        // gone and answered, never answered and still running (it would coalesce into it).
        let mut slot = lock(&shared.slot);
        slot.running = None;
        let _ = lock(&shared.replies).send(Reply { job: entry.id, outcome });
        drop(slot);
        shared.wake.notify_all();
        (shared.repaint)();
    }
}

struct JobCtx<'a> {
    shared: &'a Shared,
    loader: &'a mut dyn Loader,
    engine: &'a mut Option<(ModelKey, Box<dyn Network>)>,
    cancel: &'a CancelToken,
}

impl JobCtx<'_> {
    fn progress(&self, stage: String, fraction: f32) {
        *lock(&self.shared.progress) = Some(Progress { stage, fraction });
        (self.shared.repaint)();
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
        *self.engine = None;
        *lock(&self.shared.engine) = None;
        self.progress(format!("loading {} ({} backend)", model.spec, super::side_panel::backend_name(model.backend)), 0.0);
        self.shared.counters.loads.fetch_add(1, Ordering::SeqCst);
        match self.loader.load(&model.spec, model.backend, self.cancel) {
            Ok(net) => {
                let info = EngineInfo { spec: model.spec.clone(), backend: model.backend, ..net.info() };
                *lock(&self.shared.engine) = Some(info);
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
        let (slot, repaint) = (self.shared.progress.clone(), self.shared.repaint.clone());
        let progress: crate::engine::ProgressFn = Arc::new(move |p: Progress| {
            *lock(&slot) = Some(Progress { stage: format!("{label}{}", p.stage), fraction: p.fraction });
            repaint();
        });
        RunOptions { size, keep_attention, progress: Some(progress), cancel: Some(self.cancel.flag()) }
    }

    fn handle(&mut self, job: Job) -> Result<Outcome> {
        match job {
            Job::Run { model, images: [img1, img2] } => {
                if let Err(o) = self.ensure_engine(&model)? {
                    return Ok(o);
                }
                let t0 = Instant::now();
                let opts = self.run_options(model.size, true, "");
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
                self.progress("preparing views (point cloud, k-d trees)".into(), 1.0);
                let info = RunInfo {
                    source: model.spec.clone(),
                    family: Some(info.family),
                    backend: Some(info.description),
                    images: [img1.display().to_string(), img2.display().to_string()],
                    timings: vec![("network".into(), run_ms)],
                    inputs: Some(RunInputs { model, images: [img1, img2] }),
                };
                Ok(build_scene(pred, info, patch))
            }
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
                    Outcome::Scene(mut s) => {
                        s.reverse = Some(Arc::new(rev));
                        s.ground_truth = Some((path, Arc::new(gt)));
                        Outcome::Scene(s)
                    }
                    other => other,
                })
            }
        }
    }
}

fn build_scene(pred: Prediction, mut info: RunInfo, patch: usize) -> Outcome {
    let t = Instant::now();
    let what = info.source.clone();
    info.timings.push(("views".into(), 0.0));
    match Scene::new(pred, info, patch) {
        Ok(mut s) => {
            if let Some(last) = s.info.timings.last_mut() {
                last.1 = t.elapsed().as_secs_f64() * 1e3;
            }
            Outcome::Scene(Box::new(s))
        }
        Err(e) => Outcome::Failed { what, error: e.to_string() },
    }
}
