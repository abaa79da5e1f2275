//! The session around the views: it turns what the user does into commands for the
//! [`Controller`] and applies the controller's events to the state. Files (async dialogs,
//! drag-and-drop) are sorted by their headers on the derived lane, network work goes to the
//! network lane with its model key, the dynamic analysis of the pair on show is asked for once
//! it is there (the reverse run on the network lane first when "both orders" is on, then the
//! geometry on the derived lane), and outcomes of anything no longer waited for are dropped.
//! [`Session::poll`] is "drain the events, apply each in order". [`Persisted`] is what is kept
//! between runs (eframe's storage).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use super::dialogs::{DialogRequest, Dialogs, Finished, Pick, Purpose};
use super::state::analysis::PairAnalysis;
use crate::dynamic::pair_analysis::AnalysisKey;
use super::dialogs::ExportKind;
use super::messages::Messages;
use crate::sniff::{FileKind, IMAGE_EXTS, classify};
use super::state::{AppState, Settings};
use super::view::ViewKind;
use super::controller::{Controller, EngineInfo, Event, EventKind, Job, JobId, Outcome, SceneRef, Sorted};
use crate::model::cross_attention::KeyMask;
use crate::scene::sequence_data::SequenceData;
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

/// The session around the views: files, engine requests, progress, messages.
pub struct Session {
    /// The checkpoint chosen for the next run; what is loaded is [`Session::engine`].
    pub model: Option<String>,
    pub backend: BackendChoice,
    pub size: Option<usize>,
    /// The engine the network lane has loaded now (refreshed each poll).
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
    /// Where work goes and events come from (public for its counters).
    pub ctl: Controller,
    pub dialogs: Dialogs,
    /// The run or file opening whose scene the session waits for.
    scene_job: Option<JobId>,
    /// The masked run (model B of an intervention) the session waits for.
    intervention_job: Option<JobId>,
    /// The waited-for sequence run's latest partial snapshot (what a cancel keeps).
    partial: Option<Arc<SequenceData>>,
    /// The latest progress of a network job, and whose it is.
    net_progress: Option<(JobId, Progress)>,
    /// The reverse order of a scene: (the pair, where it is).
    reverse: Option<(DocId, Reverse)>,
    /// An analysis the user cancelled: not asked for again until "Analyse again".
    analysis_cancelled: Option<AnalysisKey>,
    /// Batches of opened files being sorted on the derived lane (their outcomes come in order).
    sorting: Vec<JobId>,
    /// Exports being written on the derived lane.
    exports: Vec<JobId>,
    /// Whether the derived lane has the analysis in hand.
    analysing: bool,
}

impl Session {
    /// A session with its controller and rfd dialogs; `repaint` wakes the UI when an event comes.
    pub fn new(persisted: &Persisted, adapter: Option<String>, repaint: impl Fn() + Send + Sync + 'static) -> Self {
        Self::with_cpu(persisted, adapter, crate::backend::cpu::CpuOptions::default(), repaint)
    }

    /// [`Self::new`], its engines loaded with `cpu` (`--threads` …).
    pub fn with_cpu(persisted: &Persisted, adapter: Option<String>, cpu: crate::backend::cpu::CpuOptions, repaint: impl Fn() + Send + Sync + 'static) -> Self {
        let repaint: Arc<dyn Fn() + Send + Sync> = Arc::new(repaint);
        let r = repaint.clone();
        let ctl = Controller::with_cpu(cpu, move || r());
        Self::with_parts(persisted, adapter, ctl, Dialogs::new(repaint))
    }

    /// A session on a given controller and dialogs (tests give a controlled loader and dialogs).
    pub fn with_parts(persisted: &Persisted, adapter: Option<String>, ctl: Controller, dialogs: Dialogs) -> Self {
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
            ctl,
            dialogs,
            scene_job: None,
            intervention_job: None,
            partial: None,
            net_progress: None,
            reverse: None,
            analysis_cancelled: None,
            sorting: Vec::new(),
            exports: Vec::new(),
            analysing: false,
        }
    }

    /// Whether anything is on its way: network work, the analysis, files being sorted.
    pub fn busy(&self) -> bool {
        self.ctl.pending() || self.analysing || !self.sorting.is_empty()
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
        self.intervention_job = Some(self.ctl.submit(job));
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
        self.partial = None;
        self.scene_job = Some(self.ctl.submit(job));
    }

    /// Cancel what is running: the network job and the analysis (a note, not an error).
    pub fn cancel(&mut self, state: &mut AppState) {
        self.ctl.cancel();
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

    /// Dropped or picked files: sorted by extension and header on the derived lane, then images
    /// fill the pair, a checkpoint becomes the model, a prediction or ground truth opens as a result.
    pub fn open_files(&mut self, files: Vec<PathBuf>) {
        if files.is_empty() {
            return;
        }
        let job = self.ctl.derive("sorting the opened files", move |_| {
            Outcome::Sorted(files.into_iter().map(|f| {
                let kind = classify(&f).map_err(|e| e.to_string());
                (f, kind)
            }).collect())
        });
        self.sorting.push(job);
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
                let id = self.ctl.derive("export", move |_| Outcome::Exported(job()));
                self.exports.push(id);
            }
            Err(e) => self.messages.error(e),
        }
    }

    /// Each frame: finished dialogs, then the controller's events (progress, partial results,
    /// outcomes: sorted files, exports, network results); then keep the analysis in step with the
    /// pair on show and the settings.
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
        // In order, whatever lane each comes from: a run's last partial snapshot before its outcome.
        while let Some(event) = self.ctl.try_event() {
            self.apply(state, event);
        }
        self.engine = self.ctl.engine();
        self.engine_b = self.ctl.engine_b();
        self.reverse_b = state.settings.dynamic && state.settings.both_orders;
        self.attn_dynamic = state.settings.easi3r;
        // A lane no controller owns (tests) kept its values: the same, applied here.
        state.apply_arrived();
        state.poll_compare(&mut self.messages);

        state.analysis.take(&mut state.doc, state.settings.tau, state.settings.occlusion_t, &mut self.messages);
        self.request_analysis(state);
        self.analysing = state.analysis.busy();
        self.progress = if self.ctl.pending() {
            Some(self.net_progress.as_ref().map_or(Progress { stage: "waiting".into(), fraction: 0.0 }, |(_, p)| p.clone()))
        } else if self.analysing {
            Some(Progress { stage: "dynamic analysis: focal, pose (PnP), pointmap flow, masks".into(), fraction: 1.0 })
        } else if state.compare_busy() {
            Some(Progress { stage: "model B: analysis, metrics, attention diagnostics".into(), fraction: 1.0 })
        } else {
            None
        };
    }

    /// One event of the controller, applied to the session and the state.
    fn apply(&mut self, state: &mut AppState, Event { job, kind }: Event) {
        match kind {
            EventKind::Progress(p) => self.net_progress = Some((job, p)),
            // The sequence run's results so far, when it is the run waited for.
            EventKind::Partial(data) if self.scene_job == Some(job) => {
                self.partial = Some(data.clone());
                state.update_sequence(data);
                self.reverse = None;
            }
            EventKind::Partial(_) => {}
            EventKind::Derived(a) => state.apply_derived(a),
            EventKind::Done(outcome) => {
                if self.net_progress.as_ref().is_some_and(|(j, _)| *j == job) {
                    self.net_progress = None;
                }
                self.handle_outcome(state, job, outcome);
            }
        }
    }

    fn handle_outcome(&mut self, state: &mut AppState, job: JobId, outcome: Outcome) {
        let derived = [&mut self.sorting, &mut self.exports].into_iter().any(|jobs| {
            let before = jobs.len();
            jobs.retain(|j| *j != job);
            jobs.len() < before
        });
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
            Outcome::Sorted(sorted) if derived => self.apply_sorted(sorted),
            Outcome::Exported(Ok(note)) if derived => self.messages.note(note),
            Outcome::Exported(Err(e)) if derived => self.messages.error(e),
            Outcome::Failed { what, error } if derived => self.messages.error(format!("{what}: {error}")),
            Outcome::Scene(scene, model_b) if is_scene_job => {
                if let Some(Err(e)) = &model_b {
                    self.messages.error(format!("model B: {e}"));
                }
                state.set_compared(Arc::new(*scene), model_b);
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
            // The run's last snapshot, marked stopped, is on show (the partial event before this one).
            Outcome::Cancelled if is_scene_job => match self.partial.take().filter(|d| d.pending.as_ref().is_some_and(|p| p.stopped)) {
                Some(d) => {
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
                let id = self.ctl.submit(Job::Reverse { model: inputs.model, images: inputs.images, scene: pair });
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
        state.analysis.request(&state.lane.clone(), scene, reverse, notes, params);
    }
}

const CANCELLED_NOTE: &str = "The dynamic analysis was cancelled (side panel: Analyse again).";

