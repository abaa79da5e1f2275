//! The session around the views: it turns what the user does into requests. Files (async
//! dialogs, drag-and-drop) are sorted by their headers on the runner, network work goes to the
//! [`Worker`] with its model key, the dynamic analysis of the pair on show is asked for once it
//! is there (the reverse run on the worker first when "both orders" is on, then the geometry on
//! the runner), and replies to anything no longer waited for are dropped. [`Persisted`] is what
//! is kept between runs (eframe's storage).

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::mpsc::{self, Receiver};

use serde::{Deserialize, Serialize};

use super::dialogs::{DialogRequest, Dialogs, Finished, Pick, Purpose};
use super::state::analysis::PairAnalysis;
use crate::dynamic::pair_analysis::AnalysisKey;
use super::dialogs::ExportKind;
use super::messages::Messages;
use super::runner::{CancelToken, Slot};
use crate::sniff::{FileKind, IMAGE_EXTS, classify};
use super::state::{AppState, Settings};
use super::view::ViewKind;
use super::worker::{EngineInfo, EngineLoader, Job, JobId, Outcome, SceneRef, Worker};
use crate::model::cross_attention::KeyMask;
use crate::pair::{DocId, ModelKey};
use crate::engine::{BackendChoice, Progress};
use crate::prediction::Prediction;

/// What is kept between runs.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default)]
pub struct Persisted {
    pub settings: Settings,
    pub model: Option<String>,
    /// Model B of compare mode.
    pub model_b: Option<String>,
    pub model_dir: Option<PathBuf>,
    pub image_dir: Option<PathBuf>,
    pub export_dir: Option<PathBuf>,
    pub backend: String,
    pub size: Option<usize>,
    pub tiles: [ViewKind; 4],
    /// Whether the side panel is shown (its width is in egui's own memory).
    pub side_panel: bool,
    /// Whether the window was sized to the monitor once (from then on eframe keeps its size).
    pub window_fitted: bool,
}

impl Default for Persisted {
    fn default() -> Self {
        let v = |name| super::views::from_name(name).expect("a view of the table");
        Self {
            settings: Settings::default(),
            model: None,
            model_b: None,
            model_dir: None,
            image_dir: None,
            export_dir: None,
            backend: "auto".into(),
            size: None,
            tiles: [v("3d"), v("pair"), v("attention"), v("maps")],
            side_panel: true,
            window_fitted: false,
        }
    }
}

/// The reverse order of the scene on show (for its analysis).
enum Reverse {
    Running(JobId),
    Done(Arc<Prediction>),
    Failed(String),
    Cancelled,
}

type Sorted = Vec<(PathBuf, Result<FileKind, String>)>;

/// The session around the views: files, engine requests, progress, messages.
pub struct Session {
    /// The checkpoint chosen for the next run; what is loaded is [`Session::engine`].
    pub model: Option<String>,
    pub backend: BackendChoice,
    pub size: Option<usize>,
    /// The engine the worker has loaded now (refreshed each poll).
    pub engine: Option<EngineInfo>,
    /// Compare mode: the checkpoint run as model B on A's inputs with every run.
    pub model_b: Option<String>,
    /// Model B's engine when it is not A's (refreshed each poll).
    pub engine_b: Option<EngineInfo>,
    /// Whether runs also give B's reverse order (its analysis with both orders); follows the settings.
    reverse_b: bool,
    pub images: [Option<PathBuf>; 2],
    /// The frames of a sequence to reconstruct (chosen instead of a pair).
    pub frames: Option<Vec<PathBuf>>,
    /// The scene graph a sequence is reconstructed with.
    pub graph: crate::scene::SceneGraph,
    /// Whether a sequence run also computes Easi3R's masks; follows the settings.
    attn_dynamic: bool,
    pub adapter: Option<String>,
    pub progress: Option<Progress>,
    pub messages: Messages,
    pub model_dir: Option<PathBuf>,
    pub image_dir: Option<PathBuf>,
    pub export_dir: Option<PathBuf>,
    /// The network thread (public for its counters).
    pub worker: Worker,
    pub dialogs: Dialogs,
    /// The run or file opening whose scene the session waits for.
    scene_job: Option<JobId>,
    /// The masked run (model B of an intervention) the session waits for.
    intervention_job: Option<JobId>,
    /// The generation of the sequence run's partial snapshot last shown.
    partial_shown: Option<u64>,
    /// The reverse order of a scene: (the pair, where it is).
    reverse: Option<(DocId, Reverse)>,
    /// An analysis the user cancelled: not asked for again until "Analyse again".
    analysis_cancelled: Option<AnalysisKey>,
    /// Dropped or picked files waiting to be sorted, then being sorted on the runner (in order).
    to_sort: Vec<Vec<PathBuf>>,
    sorting: VecDeque<Receiver<Sorted>>,
    exports: Vec<Receiver<Result<String, String>>>,
    /// Whether the runner has the analysis in hand.
    analysing: bool,
}

impl Session {
    /// A session with its worker thread and rfd dialogs; `repaint` wakes the UI when one replies.
    pub fn new(persisted: &Persisted, adapter: Option<String>, repaint: impl Fn() + Send + Sync + 'static) -> Self {
        Self::with_cpu(persisted, adapter, crate::backend::cpu::CpuOptions::default(), repaint)
    }

    /// [`Self::new`], its engines loaded with `cpu` (`--threads` …).
    pub fn with_cpu(persisted: &Persisted, adapter: Option<String>, cpu: crate::backend::cpu::CpuOptions, repaint: impl Fn() + Send + Sync + 'static) -> Self {
        let repaint: Arc<dyn Fn() + Send + Sync> = Arc::new(repaint);
        let r = repaint.clone();
        let worker = Worker::with_loader(EngineLoader { cpu }, move || r());
        Self::with_parts(persisted, adapter, worker, Dialogs::new(repaint))
    }

    /// A session on a given worker and dialogs (tests give a controlled loader and dialogs).
    pub fn with_parts(persisted: &Persisted, adapter: Option<String>, worker: Worker, dialogs: Dialogs) -> Self {
        let backend = match persisted.backend.as_str() {
            "cpu" => BackendChoice::Cpu,
            "gpu" => BackendChoice::Gpu,
            _ => BackendChoice::Auto,
        };
        Self {
            model: None,
            backend,
            size: persisted.size,
            engine: None,
            model_b: None,
            engine_b: None,
            reverse_b: true,
            images: [None, None],
            frames: None,
            graph: crate::scene::SceneGraph::default(),
            attn_dynamic: false,
            adapter,
            progress: None,
            messages: Messages::default(),
            model_dir: persisted.model_dir.clone(),
            image_dir: persisted.image_dir.clone(),
            export_dir: persisted.export_dir.clone(),
            worker,
            dialogs,
            scene_job: None,
            intervention_job: None,
            partial_shown: None,
            reverse: None,
            analysis_cancelled: None,
            to_sort: Vec::new(),
            sorting: VecDeque::new(),
            exports: Vec::new(),
            analysing: false,
        }
    }

    /// Whether anything is on its way: network work, the analysis, files being sorted.
    pub fn busy(&self) -> bool {
        self.worker.pending() || self.analysing || !self.to_sort.is_empty() || !self.sorting.is_empty()
    }

    pub fn can_run(&self) -> bool {
        self.model.is_some() && (self.frames.is_some() || self.images.iter().all(Option::is_some))
    }

    /// What the next run loads and runs with.
    pub fn model_key(&self) -> Option<ModelKey> {
        Some(ModelKey { spec: self.model.clone()?, backend: self.backend, size: self.size })
    }

    /// Model B's key: A's backend, and A's inputs (so no size of its own).
    pub fn model_key_b(&self) -> Option<ModelKey> {
        Some(ModelKey { spec: self.model_b.clone()?, backend: self.backend, size: None })
    }

    /// Run the network on the pair with the chosen checkpoint, backend and size (latest wins:
    /// a run in flight for other inputs is cancelled, the same one is not repeated); with a
    /// model B, B runs on A's inputs after it.
    pub fn run(&mut self) {
        if let (Some(model), Some(images)) = (self.model_key(), self.frames.clone()) {
            self.submit_scene_job(Job::Sequence { model, images, graph: self.graph, attn_dynamic: self.attn_dynamic });
            return;
        }
        let (Some(model), [Some(a), Some(b)]) = (self.model_key(), self.images.clone()) else { return };
        match self.model_key_b() {
            Some(model_b) => self.submit_scene_job(Job::Compare { model, model_b, images: [a, b], reverse_b: self.reverse_b }),
            None => self.submit_scene_job(Job::Run { model, images: [a, b] }),
        }
    }

    /// Choose (or clear) model B; runs when the pair and A are there.
    pub fn set_model_b(&mut self, spec: Option<String>) {
        if self.model_b == spec {
            return;
        }
        if let Some(dir) = spec.as_deref().and_then(|s| Path::new(s).parent()) {
            self.model_dir = Some(dir.to_path_buf());
        }
        self.model_b = spec;
        if self.can_run() {
            self.run();
        }
    }

    pub fn pick_model_b(&mut self) {
        let req = DialogRequest::new(Purpose::ModelB, "Model B: a checkpoint to compare with A", Pick::File)
            .filter("checkpoints", &["pth", "safetensors"])
            .directory(self.model_dir.as_deref());
        self.open_dialog(req);
    }

    /// Model B = A's checkpoint on the pair on show with `mask`'s key tokens out of the
    /// decoder's cross-attention (`what` names them in B's label); both orders when the analysis
    /// wants them. A's checkpoint is the run's; for a sequence's pair, the checkpoint chosen now.
    pub fn run_intervention(&mut self, state: &AppState, mask: KeyMask, what: String) {
        let Some(scene) = state.doc.scene().cloned() else { return };
        let model = match (scene.info.inputs.as_ref(), state.doc.sequence()) {
            (Some(inputs), _) => Some(inputs.model.clone()),
            (None, Some(_)) => self.model_key(),
            (None, None) => None,
        };
        let Some(model) = model else {
            self.messages.error("masked model B: no checkpoint to run the pair on show again (choose one, or run the pair here)");
            return;
        };
        let job = Job::Intervene { model, scene: SceneRef(scene), mask, what, reverse: self.reverse_b };
        self.intervention_job = Some(self.worker.submit(job));
    }

    /// Whether a masked run is on its way.
    pub fn intervention_running(&self) -> bool {
        self.intervention_job.is_some()
    }

    /// A job whose result replaces the scene: it takes the slot from a reverse run in flight,
    /// which nothing waits for any more.
    fn submit_scene_job(&mut self, job: Job) {
        if matches!(self.reverse, Some((_, Reverse::Running(_)))) {
            self.reverse = None;
        }
        self.scene_job = Some(self.worker.submit(job));
    }

    /// Cancel what is running: the network job and the analysis (a note, not an error).
    pub fn cancel(&mut self, state: &mut AppState) {
        self.worker.cancel();
        if let Some(key) = state.analysis.cancel() {
            self.analysis_cancelled = Some(key);
            self.messages.note("dynamic analysis cancelled");
            state.doc.set_dynamic_note(Some(CANCELLED_NOTE.into()));
        }
    }

    /// Analyse the pair on show again (after a cancel or failure, or to redo it).
    pub fn reanalyse(&mut self, state: &mut AppState) {
        self.analysis_cancelled = None;
        if matches!(self.reverse, Some((_, Reverse::Cancelled | Reverse::Failed(_)))) {
            self.reverse = None;
        }
        state.analysis.clear();
    }

    /// Choose the checkpoint; runs when the pair is there.
    pub fn set_model(&mut self, spec: String) {
        self.choose_model(spec);
        if self.can_run() {
            self.run();
        }
    }

    fn choose_model(&mut self, spec: String) {
        if let Some(dir) = Path::new(&spec).parent() {
            self.model_dir = Some(dir.to_path_buf());
        }
        self.model = Some(spec);
    }

    /// Choose the pair; runs when a checkpoint is chosen.
    pub fn set_images(&mut self, a: PathBuf, b: PathBuf) {
        self.image_dir = a.parent().map(Path::to_path_buf);
        self.images = [Some(a), Some(b)];
        self.frames = None;
        if self.can_run() {
            self.run();
        }
    }

    /// Choose a sequence (images in order); it is reconstructed when a checkpoint is chosen.
    pub fn set_frames(&mut self, frames: Vec<PathBuf>) {
        if frames.len() < 2 {
            self.messages.error(format!("a sequence needs at least 2 images, got {}", frames.len()));
            return;
        }
        self.image_dir = frames[0].parent().map(Path::to_path_buf);
        self.frames = Some(frames);
        self.images = [None, None];
        if self.can_run() {
            self.run();
        } else {
            self.messages.note("sequence chosen: choose a checkpoint to reconstruct it");
        }
    }

    /// Run the sequence's selected pair again with the checkpoint, keeping its attention (a
    /// sequence keeps only the pairs' pointmaps).
    pub fn pair_attention(&mut self, state: &AppState) {
        let Some(model) = self.model_key() else {
            self.messages.error("choose a checkpoint to compute the pair's attention");
            return;
        };
        let Some((seq, pair)) = state.doc.sequence().and_then(|s| Some((s.data.clone(), s.selected?))) else { return };
        self.submit_scene_job(Job::PairAttention { model, seq: crate::scene::sequence_data::SeqRef(seq), pair });
    }

    /// A `d2viz reconstruct --out` folder (with its kept pairs).
    pub fn open_scene(&mut self, path: PathBuf) {
        self.submit_scene_job(Job::OpenScene(path));
    }

    pub fn pick_sequence(&mut self) {
        let req = DialogRequest::new(Purpose::Open, "A folder of frames, or a `d2viz reconstruct` output folder", Pick::Folder).directory(self.image_dir.as_deref());
        self.open_dialog(req);
    }

    pub fn open_prediction(&mut self, path: PathBuf) {
        self.submit_scene_job(Job::OpenPrediction(path));
    }

    /// A synthetic pair's ground truth, its SDAP targets standing in for the network.
    pub fn open_ground_truth(&mut self, path: PathBuf) {
        self.submit_scene_job(Job::OpenGroundTruth(path));
    }

    /// Dropped or picked files: sorted by extension and header on the runner, then images fill
    /// the pair, a checkpoint becomes the model, a prediction or ground truth opens as a result.
    pub fn open_files(&mut self, files: Vec<PathBuf>) {
        if !files.is_empty() {
            self.to_sort.push(files);
        }
    }

    fn apply_sorted(&mut self, sorted: Sorted) {
        let mut images = Vec::new();
        let mut chose_model = false;
        for (f, kind) in sorted {
            match kind {
                Ok(FileKind::Image) => images.push(f),
                Ok(FileKind::Checkpoint) => {
                    self.choose_model(f.display().to_string());
                    chose_model = true;
                }
                Ok(FileKind::Prediction) => self.open_prediction(f),
                Ok(FileKind::GroundTruth) => self.open_ground_truth(f),
                Ok(FileKind::Scene) => self.open_scene(f),
                Ok(FileKind::Frames) => match crate::scene::frames::list_frames(&f, 1, None) {
                    Ok(frames) => self.set_frames(frames),
                    Err(e) => self.messages.error(e.to_string()),
                },
                Err(e) => self.messages.error(e),
            }
        }
        if images.len() > 2 {
            // More than a pair: a sequence, in the order given.
            self.set_frames(images);
            return;
        }
        let chose_images = match images.len() {
            0 => false,
            1 => {
                // One image at a time fills the first slot, then replaces the second.
                let f = images.remove(0);
                match &self.images[0] {
                    Some(_) => self.images[1] = Some(f),
                    None => self.images[0] = Some(f),
                }
                self.images[1].is_some()
            }
            _ => {
                self.images = [Some(images.remove(0)), Some(images.remove(0))];
                true
            }
        };
        if let Some(a) = &self.images[0] {
            self.image_dir = a.parent().map(Path::to_path_buf);
        }
        if (chose_model || chose_images) && self.can_run() {
            self.run();
        }
    }

    /// Open a file dialog (async: the answer comes through [`Session::poll`]).
    pub fn open_dialog(&mut self, req: DialogRequest) {
        if let Err(e) = self.dialogs.request(req) {
            self.messages.error(e);
        }
    }

    /// Images, checkpoints, predictions or ground truth, all in one dialog (Ctrl+O).
    pub fn pick_files(&mut self) {
        let mut exts: Vec<&str> = IMAGE_EXTS.to_vec();
        exts.extend(["pth", "safetensors"]);
        let req = DialogRequest::new(Purpose::Open, "Open images, a checkpoint or a prediction", Pick::Files)
            .filter("images, checkpoints, predictions", &exts)
            .filter("images", &IMAGE_EXTS)
            .filter("checkpoints and predictions", &["pth", "safetensors"])
            .directory(self.image_dir.as_deref().or(self.model_dir.as_deref()));
        self.open_dialog(req);
    }

    pub fn pick_model_folder(&mut self) {
        let req = DialogRequest::new(Purpose::ModelFolder, "Hub checkpoint folder", Pick::Folder).directory(self.model_dir.as_deref());
        self.open_dialog(req);
    }

    pub fn pick_ground_truth(&mut self) {
        let req = DialogRequest::new(Purpose::GroundTruth, "Synthetic pair ground truth (gt.safetensors)", Pick::File)
            .filter("d2viz ground truth", &["safetensors"])
            .directory(self.image_dir.as_deref());
        self.open_dialog(req);
    }

    pub fn pick_export(&mut self, state: &AppState, kind: ExportKind) {
        if kind.of_sequence() && state.doc.sequence().is_none() {
            self.messages.error("no sequence open");
            return;
        }
        if !kind.of_sequence() && state.doc.scene().is_none() {
            self.messages.error("nothing to export yet");
            return;
        }
        self.open_dialog(super::export_menu::dialog(kind, self.export_dir.as_deref()));
    }

    fn start_export(&mut self, state: &AppState, kind: ExportKind, path: PathBuf) {
        self.export_dir = if path.is_dir() { Some(path.clone()) } else { path.parent().map(Path::to_path_buf) };
        match super::export_menu::job(state, kind, path) {
            Ok(job) => {
                let (tx, rx) = mpsc::channel();
                let slot = Slot::new("export");
                state.runner.submit(slot, CancelToken::new(), move |_| {
                    let _ = tx.send(job());
                });
                self.exports.push(rx);
            }
            Err(e) => self.messages.error(e),
        }
    }

    /// Each frame: finished dialogs, sorted files, exports and worker replies; then keep the
    /// analysis in step with the pair on show and the settings.
    pub fn poll(&mut self, state: &mut AppState) {
        while let Some(done) = self.dialogs.poll() {
            match done {
                Finished::Picked(Purpose::Open, files) => self.open_files(files),
                Finished::Picked(Purpose::ModelFolder, mut f) => self.set_model(f.remove(0).display().to_string()),
                Finished::Picked(Purpose::ModelB, mut f) => self.set_model_b(Some(f.remove(0).display().to_string())),
                Finished::Picked(Purpose::GroundTruth, mut f) => {
                    let f = f.remove(0);
                    self.image_dir = f.parent().map(Path::to_path_buf);
                    self.open_ground_truth(f);
                }
                Finished::Picked(Purpose::Export(kind), mut f) => self.start_export(state, kind, f.remove(0)),
                Finished::Nothing => {}
                Finished::Unavailable(why) => self.messages.error(why),
            }
        }
        for files in std::mem::take(&mut self.to_sort) {
            let (tx, rx) = mpsc::channel();
            let slot = Slot::new("open");
            state.runner.submit(slot, CancelToken::new(), move |_| {
                let _ = tx.send(files.into_iter().map(|f| {
                    let kind = classify(&f).map_err(|e| e.to_string());
                    (f, kind)
                }).collect());
            });
            self.sorting.push_back(rx);
        }
        // In order: a batch waits for the one before it.
        while let Some(rx) = self.sorting.front() {
            match rx.try_recv() {
                Ok(sorted) => {
                    self.sorting.pop_front();
                    self.apply_sorted(sorted);
                }
                Err(mpsc::TryRecvError::Empty) => break,
                Err(mpsc::TryRecvError::Disconnected) => {
                    self.sorting.pop_front();
                    self.messages.error("sorting the opened files stopped unexpectedly");
                }
            }
        }
        let mut exports = std::mem::take(&mut self.exports);
        exports.retain(|rx| match rx.try_recv() {
            Ok(Ok(note)) => {
                self.messages.note(note);
                false
            }
            Ok(Err(e)) => {
                self.messages.error(e);
                false
            }
            Err(mpsc::TryRecvError::Empty) => true,
            Err(mpsc::TryRecvError::Disconnected) => false,
        });
        self.exports = exports;

        // Before the replies: a stopped run's last snapshot is published before its reply.
        self.show_partial(state);
        while let Some(reply) = self.worker.try_recv() {
            self.handle_reply(state, reply.job, reply.outcome);
        }
        self.engine = self.worker.engine();
        self.engine_b = self.worker.engine_b();
        self.reverse_b = state.settings.dynamic && state.settings.both_orders;
        self.attn_dynamic = state.settings.easi3r;
        state.poll_compare(&mut self.messages);

        state.analysis.take(&mut state.doc, state.settings.tau, state.settings.occlusion_t, &mut self.messages);
        self.request_analysis(state);
        self.analysing = state.analysis.busy();
        self.progress = if self.worker.pending() {
            Some(self.worker.progress().unwrap_or(Progress { stage: "waiting".into(), fraction: 0.0 }))
        } else if self.analysing {
            Some(Progress { stage: "dynamic analysis: focal, pose (PnP), pointmap flow, masks".into(), fraction: 1.0 })
        } else if state.compare_busy() {
            Some(Progress { stage: "model B: analysis, metrics, attention diagnostics".into(), fraction: 1.0 })
        } else {
            None
        };
    }

    /// The sequence run's results so far, when it is the run waited for and they changed.
    fn show_partial(&mut self, state: &mut AppState) {
        let Some(job) = self.scene_job else { return };
        let Some(p) = self.worker.partial().filter(|p| p.job == job && self.partial_shown != Some(p.generation)) else { return };
        self.partial_shown = Some(p.generation);
        state.update_sequence(p.data);
        self.reverse = None;
    }

    fn handle_reply(&mut self, state: &mut AppState, job: JobId, outcome: Outcome) {
        let is_scene_job = self.scene_job == Some(job);
        let reverse_of = match &self.reverse {
            Some((g, Reverse::Running(id))) if *id == job => Some(*g),
            _ => None,
        };
        if is_scene_job {
            self.scene_job = None;
        }
        let is_intervention = self.intervention_job == Some(job);
        if is_intervention {
            self.intervention_job = None;
        }
        match outcome {
            Outcome::Scene(scene) if is_scene_job => {
                if let Some(Err(e)) = &scene.model_b {
                    self.messages.error(format!("model B: {e}"));
                }
                state.set_scene(Arc::new(*scene));
                self.reverse = None;
            }
            Outcome::Sequence(data) if is_scene_job => {
                for n in &data.notes {
                    self.messages.note(n.clone());
                }
                state.update_sequence(Arc::new(*data));
                self.reverse = None;
            }
            Outcome::PairScene { seq, pair, scene } if is_scene_job => {
                let shown = state.set_pair_attention(seq, pair, Arc::new(*scene));
                if !shown {
                    self.messages.note("the pair's attention is ready (select the pair again to see it)");
                }
            }
            Outcome::Intervention { scene, mask, b } if is_intervention => match b {
                Ok(b) => {
                    if !state.set_intervention(scene, mask, b) {
                        self.messages.note("the masked run's pair is no longer on show");
                    }
                }
                Err(e) => self.messages.error(format!("model B (masked): {e}")),
            },
            Outcome::Failed { what, error } if is_intervention => self.messages.error(format!("model B (masked): {what}: {error}")),
            Outcome::Reverse { scene, pred } if reverse_of == Some(scene) => self.reverse = Some((scene, Reverse::Done(Arc::new(*pred)))),
            Outcome::Failed { what, error } if is_scene_job => self.messages.error(format!("{what}: {error}")),
            Outcome::Failed { what, error } if reverse_of.is_some() => {
                self.reverse = reverse_of.map(|g| (g, Reverse::Failed(format!("{what}: {error}"))));
            }
            // The run's last snapshot, marked stopped, is on show (`show_partial`).
            Outcome::Cancelled if is_scene_job => match self.worker.partial().filter(|p| p.job == job && p.data.pending.as_ref().is_some_and(|p| p.stopped)) {
                Some(p) => {
                    let d = &p.data;
                    let planned = d.pairs.len() + d.pending.as_ref().map_or(0, |p| p.pairs.len());
                    self.messages.note(format!("run cancelled: kept what arrived, {} frames and {} of {planned} pairs (not aligned; run again to align)", d.num_frames(), d.pairs.len()));
                }
                None => self.messages.note("run cancelled"),
            },
            Outcome::Cancelled if reverse_of.is_some() => {
                self.reverse = reverse_of.map(|g| (g, Reverse::Cancelled));
                self.messages.note("reverse run cancelled");
                state.doc.set_dynamic_note(Some(CANCELLED_NOTE.into()));
            }
            // Replaced before it started: asked for again when still wanted.
            Outcome::Superseded if reverse_of.is_some() => self.reverse = None,
            // A reply to a job replaced since: nothing waits for it.
            _ => {}
        }
    }

    /// Ask for the analysis of the pair on show when it is not there or on its way: first the
    /// reverse run (when both orders are wanted and the scene has none), then the geometry.
    fn request_analysis(&mut self, state: &mut AppState) {
        let Some(scene) = state.doc.scene().cloned() else { return };
        if !state.settings.dynamic {
            state.analysis.clear();
            if let Some(p) = state.doc.pair_mut() {
                p.dynamic = None;
                p.dynamic_note = None;
            }
            return;
        }
        let pair = scene.id;
        let wants_reverse = state.settings.both_orders && scene.reverse.is_none() && scene.info.inputs.is_some();
        let mut notes = Vec::new();
        let reverse = match (&scene.reverse, &self.reverse) {
            (Some(r), _) => Some(r.clone()),
            (None, _) if !wants_reverse => None,
            (None, Some((g, r))) if *g == pair => match r {
                Reverse::Done(p) => Some(p.clone()),
                Reverse::Failed(e) => {
                    notes.push(format!("{e}; one order only"));
                    None
                }
                Reverse::Running(_) | Reverse::Cancelled => return,
            },
            (None, _) => {
                // A new result on its way gets the analysis instead.
                if self.scene_job.is_some() {
                    return;
                }
                let inputs = scene.info.inputs.clone().expect("wants_reverse");
                let id = self.worker.submit(Job::Reverse { model: inputs.model, images: inputs.images, scene: pair });
                self.reverse = Some((pair, Reverse::Running(id)));
                state.doc.set_dynamic_note(Some("Analysing: the reverse run (images swapped), then pose, flow and masks…".into()));
                return;
            }
        };
        let params = state.settings.analyze_params();
        let key = PairAnalysis::key(&scene, reverse.is_some(), &params);
        if self.analysis_cancelled == Some(key) || !state.analysis.wants(&key) {
            return;
        }
        if state.doc.dynamic().is_none() {
            state.doc.set_dynamic_note(Some("Analysing: pose, flow and masks…".into()));
        }
        state.analysis.request(&state.runner.clone(), scene, reverse, notes, params);
    }
}

const CANCELLED_NOTE: &str = "The dynamic analysis was cancelled (side panel: Analyse again).";

