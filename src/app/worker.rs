//! The loading and inference thread. The UI sends requests and polls replies each frame; the
//! thread owns the engine, reports progress by stage, stops on cancel, and builds the
//! [`Scene`] (point cloud, k-d trees) before handing a result over, so the UI never waits and
//! keeps showing the previous result until the new one is ready.
//!
//! The dynamic analysis is a request of its own ([`Request::Analyze`]), sent by the UI once a
//! scene is on screen: the reverse network run (images swapped) when asked for, then the
//! geometry ([`DynamicResult::compute`]). Each analysis has its own cancel flag, so a new run
//! can drop a stale analysis without touching anything else. Every request gets exactly one
//! reply.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc::{self, Receiver, Sender};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use super::dynamic::{DynamicResult, ground_truth_beside, ground_truth_predictions};
use super::scene::{RunInfo, RunInputs, Scene, patch_size_of};
use crate::dynamic::analysis::AnalyzeParams;
use crate::dynamic::formats::read_gt;
use crate::engine::{BackendChoice, Engine, Progress, RunOptions};
use crate::error::Error;
use crate::prediction::{Prediction, SafetensorsFile, keys};

pub enum Request {
    LoadModel { spec: String, backend: BackendChoice },
    Run { img1: PathBuf, img2: PathBuf, size: Option<usize> },
    /// An `infer --out` prediction file.
    OpenPrediction(PathBuf),
    /// A synthetic pair's `d2viz-gt` file: its SDAP targets as the prediction (both orders).
    OpenGroundTruth(PathBuf),
    Analyze(AnalyzeJob),
}

/// The dynamic analysis of a scene.
pub struct AnalyzeJob {
    pub scene: Arc<Scene>,
    /// Run the network again with the images swapped (when the scene has no reverse of its own).
    pub reverse_run: Option<RunInputs>,
    pub params: AnalyzeParams,
    /// Set to drop the job (checked before it starts and between network stages).
    pub cancel: Arc<AtomicBool>,
}

pub enum AnalysisOutcome {
    Done(Box<DynamicResult>),
    Failed(String),
    Cancelled,
}

pub enum Reply {
    ModelLoaded { spec: String, family: String, description: String },
    Scene(Box<Scene>),
    /// The analysis of the scene whose `cloud.generation` is `scene`.
    Analysis { scene: u64, outcome: AnalysisOutcome },
    /// `what` names the file or step, `error` the reason.
    Failed { what: String, error: String },
    Cancelled,
}

/// Is this `.safetensors` a prediction (rather than checkpoint weights)?
pub fn is_prediction_file(path: &Path) -> bool {
    path.extension().is_some_and(|e| e == "safetensors")
        && SafetensorsFile::open(path).is_ok_and(|f| f.names().iter().any(|n| n == keys::PTS3D1))
}

pub struct Worker {
    tx: Sender<Request>,
    rx: Receiver<Reply>,
    cancel: Arc<AtomicBool>,
    /// The stage of the job in flight, if any.
    progress: Arc<Mutex<Option<Progress>>>,
    counters: Arc<Counters>,
}

/// What the worker has done (the tests check that sliders start no work).
#[derive(Debug, Default)]
pub struct Counters {
    /// Requests handled.
    pub jobs: AtomicUsize,
    /// Network runs (forward and reverse).
    pub network_runs: AtomicUsize,
}

impl Worker {
    /// Start the thread; `repaint` wakes the UI when something arrives.
    pub fn spawn(repaint: impl Fn() + Send + Sync + 'static) -> Self {
        let (tx, req_rx) = mpsc::channel::<Request>();
        let (reply_tx, rx) = mpsc::channel::<Reply>();
        let cancel = Arc::new(AtomicBool::new(false));
        let progress: Arc<Mutex<Option<Progress>>> = Arc::new(Mutex::new(None));
        let repaint: Arc<dyn Fn() + Send + Sync> = Arc::new(repaint);
        let counters = Arc::new(Counters::default());
        let (c, p, n) = (cancel.clone(), progress.clone(), counters.clone());
        std::thread::Builder::new()
            .name("d2viz-worker".into())
            .spawn(move || {
                let mut engine: Option<(String, Engine)> = None;
                for req in req_rx {
                    c.store(false, Ordering::SeqCst);
                    let reply = handle(req, &mut engine, &c, &p, &repaint, &n);
                    n.jobs.fetch_add(1, Ordering::SeqCst);
                    *p.lock().unwrap_or_else(|e| e.into_inner()) = None;
                    if reply_tx.send(reply).is_err() {
                        break;
                    }
                    repaint();
                }
            })
            .expect("spawning a thread only fails when the OS is out of resources");
        Self { tx, rx, cancel, progress, counters }
    }

    /// Requests handled so far.
    pub fn jobs(&self) -> usize {
        self.counters.jobs.load(Ordering::SeqCst)
    }

    /// Network runs so far.
    pub fn network_runs(&self) -> usize {
        self.counters.network_runs.load(Ordering::SeqCst)
    }

    pub fn send(&self, req: Request) {
        // The thread only ends when this handle drops.
        let _ = self.tx.send(req);
    }

    pub fn try_recv(&self) -> Option<Reply> {
        self.rx.try_recv().ok()
    }

    /// Block for the next reply (snapshot mode).
    pub fn recv(&self) -> Option<Reply> {
        self.rx.recv().ok()
    }

    pub fn cancel(&self) {
        self.cancel.store(true, Ordering::SeqCst);
    }

    pub fn progress(&self) -> Option<Progress> {
        self.progress.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }
}

fn set_progress(p: &Mutex<Option<Progress>>, stage: &str, fraction: f32) {
    *p.lock().unwrap_or_else(|e| e.into_inner()) = Some(Progress { stage: stage.to_string(), fraction });
}

fn handle(
    req: Request,
    engine: &mut Option<(String, Engine)>,
    cancel: &Arc<AtomicBool>,
    progress: &Arc<Mutex<Option<Progress>>>,
    repaint: &Arc<dyn Fn() + Send + Sync>,
    counters: &Counters,
) -> Reply {
    match req {
        Request::LoadModel { spec, backend } => {
            set_progress(progress, &format!("loading {spec}"), 0.0);
            repaint();
            match Engine::load(&spec, backend) {
                Ok(e) => {
                    let family = e.config().family();
                    let description = e.description();
                    *engine = Some((spec.clone(), e));
                    Reply::ModelLoaded { spec, family, description }
                }
                Err(e) => Reply::Failed { what: format!("checkpoint {spec}"), error: e.to_string() },
            }
        }
        Request::Run { img1, img2, size } => {
            let Some((spec, e)) = engine.as_ref() else {
                return Reply::Failed { what: "run".into(), error: "no checkpoint is loaded: open one first".into() };
            };
            let t0 = Instant::now();
            let (p, r) = (progress.clone(), repaint.clone());
            let opts = RunOptions {
                size,
                keep_attention: true,
                progress: Some(Arc::new(move |pr: Progress| {
                    *p.lock().unwrap_or_else(|e| e.into_inner()) = Some(pr);
                    r();
                })),
                cancel: Some(cancel.clone()),
            };
            counters.network_runs.fetch_add(1, Ordering::SeqCst);
            let pred = match e.run_pair(&img1, &img2, &opts) {
                Ok(p) => p,
                Err(Error::Cancelled) => return Reply::Cancelled,
                Err(err) => {
                    return Reply::Failed { what: format!("{} + {}", img1.display(), img2.display()), error: err.to_string() };
                }
            };
            let run_ms = t0.elapsed().as_secs_f64() * 1e3;
            set_progress(progress, "preparing views (point cloud, k-d trees)", 1.0);
            repaint();
            let info = RunInfo {
                source: spec.clone(),
                family: Some(e.config().family()),
                backend: Some(e.description()),
                images: [img1.display().to_string(), img2.display().to_string()],
                timings: vec![("network".into(), run_ms)],
                inputs: Some(RunInputs { img1, img2, size }),
            };
            build_scene(pred, info, e.config().patch_size)
        }
        Request::OpenPrediction(path) => {
            set_progress(progress, &format!("reading {}", path.display()), 0.0);
            repaint();
            match Prediction::load(&path) {
                Ok(pred) => {
                    let patch = patch_size_of(&pred);
                    let info = RunInfo { source: path.display().to_string(), ..RunInfo::default() };
                    build_scene(pred, info, patch)
                }
                Err(e) => Reply::Failed { what: path.display().to_string(), error: e.to_string() },
            }
        }
        Request::OpenGroundTruth(path) => {
            set_progress(progress, &format!("reading {} (ground truth as prediction)", path.display()), 0.0);
            repaint();
            match ground_truth_predictions(&path) {
                Ok((fwd, rev, gt)) => {
                    let info = RunInfo {
                        source: path.display().to_string(),
                        family: Some("ground truth (SDAP targets)".into()),
                        ..RunInfo::default()
                    };
                    match build_scene(fwd, info, crate::preprocess::PATCH) {
                        Reply::Scene(mut s) => {
                            s.reverse = Some(Arc::new(rev));
                            s.ground_truth = Some((path, Arc::new(gt)));
                            Reply::Scene(s)
                        }
                        other => other,
                    }
                }
                Err(e) => Reply::Failed { what: path.display().to_string(), error: e.to_string() },
            }
        }
        Request::Analyze(job) => Reply::Analysis { scene: job.scene.cloud.generation, outcome: analyze(job, engine.as_ref(), progress, repaint, counters) },
    }
}

fn analyze(
    job: AnalyzeJob,
    engine: Option<&(String, Engine)>,
    progress: &Arc<Mutex<Option<Progress>>>,
    repaint: &Arc<dyn Fn() + Send + Sync>,
    counters: &Counters,
) -> AnalysisOutcome {
    if job.cancel.load(Ordering::SeqCst) {
        return AnalysisOutcome::Cancelled;
    }
    let scene = &job.scene;
    let mut notes = Vec::new();
    let mut reverse = scene.reverse.clone();
    if let (None, Some(inputs)) = (&reverse, &job.reverse_run) {
        match engine {
            Some((spec, e)) if *spec == scene.info.source => {
                let (p, r) = (progress.clone(), repaint.clone());
                let opts = RunOptions {
                    size: inputs.size,
                    keep_attention: false,
                    progress: Some(Arc::new(move |pr: Progress| {
                        let stage = format!("reverse run (images swapped): {}", pr.stage);
                        *p.lock().unwrap_or_else(|e| e.into_inner()) = Some(Progress { stage, fraction: pr.fraction });
                        r();
                    })),
                    cancel: Some(job.cancel.clone()),
                };
                counters.network_runs.fetch_add(1, Ordering::SeqCst);
                match e.run_pair(&inputs.img2, &inputs.img1, &opts) {
                    Ok(p) => reverse = Some(Arc::new(p)),
                    Err(Error::Cancelled) => return AnalysisOutcome::Cancelled,
                    Err(err) => notes.push(format!("reverse run {} + {}: {err}; one order only", inputs.img2.display(), inputs.img1.display())),
                }
            }
            _ => notes.push("the checkpoint changed since this result: one order only (run again for both)".into()),
        }
    }
    set_progress(progress, "dynamic analysis: focal, pose (PnP), pointmap flow, masks", 1.0);
    repaint();
    let beside = scene.info.inputs.as_ref().and_then(|i| ground_truth_beside(&i.img1, &i.img2));
    let gt = match (&scene.ground_truth, beside) {
        (Some((p, g)), _) => Some((p.clone(), g.clone())),
        (None, Some(p)) => match read_gt(&p) {
            Ok(g) => Some((p, Arc::new(g))),
            Err(e) => {
                notes.push(format!("ground truth not shown: {e}"));
                None
            }
        },
        (None, None) => None,
    };
    match DynamicResult::compute(scene, reverse.as_deref(), gt.as_ref().map(|(p, g)| (p.as_path(), g.as_ref())), &job.params) {
        Ok(mut r) => {
            r.notes.splice(0..0, notes);
            AnalysisOutcome::Done(Box::new(r))
        }
        Err(e) => AnalysisOutcome::Failed(e.to_string()),
    }
}

fn build_scene(pred: Prediction, mut info: RunInfo, patch: usize) -> Reply {
    let t = Instant::now();
    let what = info.source.clone();
    info.timings.push(("views".into(), 0.0));
    match Scene::new(pred, info, patch) {
        Ok(mut s) => {
            if let Some(last) = s.info.timings.last_mut() {
                last.1 = t.elapsed().as_secs_f64() * 1e3;
            }
            Reply::Scene(Box::new(s))
        }
        Err(e) => Reply::Failed { what, error: e.to_string() },
    }
}
