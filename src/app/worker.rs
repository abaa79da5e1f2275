//! The loading and inference thread. The UI sends requests and polls replies each frame; the
//! thread owns the engine, reports progress by stage, stops on cancel, and builds the
//! [`Scene`] (point cloud, k-d trees) before handing a result over, so the UI never waits and
//! keeps showing the previous result until the new one is ready.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, Receiver, Sender};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use super::scene::{RunInfo, Scene, patch_size_of};
use crate::engine::{BackendChoice, Engine, Progress, RunOptions};
use crate::error::Error;
use crate::prediction::{Prediction, SafetensorsFile, keys};

pub enum Request {
    LoadModel { spec: String, backend: BackendChoice },
    Run { img1: PathBuf, img2: PathBuf, size: Option<usize> },
    /// An `infer --out` prediction file.
    OpenPrediction(PathBuf),
}

pub enum Reply {
    ModelLoaded { spec: String, family: String, description: String },
    Scene(Box<Scene>),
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
}

impl Worker {
    /// Start the thread; `repaint` wakes the UI when something arrives.
    pub fn spawn(repaint: impl Fn() + Send + Sync + 'static) -> Self {
        let (tx, req_rx) = mpsc::channel::<Request>();
        let (reply_tx, rx) = mpsc::channel::<Reply>();
        let cancel = Arc::new(AtomicBool::new(false));
        let progress: Arc<Mutex<Option<Progress>>> = Arc::new(Mutex::new(None));
        let repaint: Arc<dyn Fn() + Send + Sync> = Arc::new(repaint);
        let (c, p) = (cancel.clone(), progress.clone());
        std::thread::Builder::new()
            .name("d2viz-worker".into())
            .spawn(move || {
                let mut engine: Option<(String, Engine)> = None;
                for req in req_rx {
                    c.store(false, Ordering::SeqCst);
                    let reply = handle(req, &mut engine, &c, &p, &repaint);
                    *p.lock().unwrap_or_else(|e| e.into_inner()) = None;
                    if reply_tx.send(reply).is_err() {
                        break;
                    }
                    repaint();
                }
            })
            .expect("spawning a thread only fails when the OS is out of resources");
        Self { tx, rx, cancel, progress }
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
