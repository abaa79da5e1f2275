//! The window: menu, side panel, resizable tiles of views, status line and errors; files come
//! from rfd dialogs or drag-and-drop, the work goes to the [`Worker`] thread, and the last model,
//! folders and settings are kept in eframe's storage. Once a result is on screen the session asks
//! the worker for its dynamic analysis (with the reverse run when "both orders" is on), and
//! drops a stale analysis when a new run starts.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use serde::{Deserialize, Serialize};

use super::dynamic::is_ground_truth_file;
use super::state::{AppState, Settings, ViewKind};
use super::worker::{AnalysisOutcome, AnalyzeJob, Reply, Request, Worker, is_prediction_file};
use crate::dynamic::analysis::AnalyzeParams;
use crate::engine::{BackendChoice, Progress};

const IMAGE_EXTS: [&str; 6] = ["png", "jpg", "jpeg", "webp", "tif", "tiff"];

/// What is kept between runs.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default)]
pub struct Persisted {
    pub settings: Settings,
    pub model: Option<String>,
    pub model_dir: Option<PathBuf>,
    pub image_dir: Option<PathBuf>,
    pub export_dir: Option<PathBuf>,
    pub backend: String,
    pub size: Option<usize>,
    pub tiles: [ViewKind; 4],
}

impl Default for Persisted {
    fn default() -> Self {
        Self {
            settings: Settings::default(),
            model: None,
            model_dir: None,
            image_dir: None,
            export_dir: None,
            backend: "auto".into(),
            size: None,
            tiles: [ViewKind::View3d, ViewKind::Pair, ViewKind::Attention, ViewKind::Maps],
        }
    }
}

/// The session around the views: files, engine requests, progress, errors.
pub struct Session {
    pub model: Option<String>,
    pub model_family: Option<String>,
    pub model_description: Option<String>,
    /// The checkpoint the worker has loaded (or is loading).
    loaded_model: Option<String>,
    pub images: [Option<PathBuf>; 2],
    pub backend: BackendChoice,
    pub size: Option<usize>,
    pub adapter: Option<String>,
    pub progress: Option<Progress>,
    pub errors: Vec<String>,
    pub model_dir: Option<PathBuf>,
    pub image_dir: Option<PathBuf>,
    pub export_dir: Option<PathBuf>,
    /// The loading, inference and analysis thread (public for its counters).
    pub worker: Worker,
    busy: usize,
    /// The analysis last asked for: (scene generation, with a reverse run, its cancel flag).
    analysis: Option<(u64, bool, Arc<AtomicBool>)>,
}

impl Session {
    /// A session with its worker thread; `repaint` wakes the UI when the worker replies.
    pub fn new(persisted: &Persisted, adapter: Option<String>, repaint: impl Fn() + Send + Sync + 'static) -> Self {
        let backend = match persisted.backend.as_str() {
            "cpu" => BackendChoice::Cpu,
            "gpu" => BackendChoice::Gpu,
            _ => BackendChoice::Auto,
        };
        Self {
            model: None,
            model_family: None,
            model_description: None,
            loaded_model: None,
            images: [None, None],
            backend,
            size: persisted.size,
            adapter,
            progress: None,
            errors: Vec::new(),
            model_dir: persisted.model_dir.clone(),
            image_dir: persisted.image_dir.clone(),
            export_dir: persisted.export_dir.clone(),
            worker: Worker::spawn(repaint),
            busy: 0,
            analysis: None,
        }
    }

    /// Whether the worker has requests in hand.
    pub fn busy(&self) -> bool {
        self.busy > 0
    }

    /// Drop the analysis in flight (a new result is on its way).
    fn drop_analysis(&mut self) {
        if let Some((_, _, cancel)) = &self.analysis {
            cancel.store(true, Ordering::SeqCst);
        }
    }

    pub fn can_run(&self) -> bool {
        self.model.is_some() && self.images.iter().all(Option::is_some)
    }

    pub fn run(&mut self) {
        let (Some(model), [Some(a), Some(b)]) = (self.model.clone(), self.images.clone()) else { return };
        self.drop_analysis();
        if self.loaded_model.as_deref() != Some(&model) {
            self.worker.send(Request::LoadModel { spec: model.clone(), backend: self.backend });
            self.loaded_model = Some(model);
            self.busy += 1;
        }
        self.worker.send(Request::Run { img1: a, img2: b, size: self.size });
        self.busy += 1;
    }

    pub fn cancel(&self) {
        self.worker.cancel();
        if let Some((_, _, cancel)) = &self.analysis {
            cancel.store(true, Ordering::SeqCst);
        }
    }

    /// Forget the analysis asked for, so the current scene is analysed again.
    pub fn reanalyse(&mut self) {
        self.drop_analysis();
        self.analysis = None;
    }

    pub fn set_model(&mut self, spec: String) {
        if let Some(dir) = Path::new(&spec).parent() {
            self.model_dir = Some(dir.to_path_buf());
        }
        self.model = Some(spec);
        self.model_family = None;
        self.model_description = None;
        if self.can_run() {
            self.run();
        }
    }

    pub fn set_images(&mut self, a: PathBuf, b: PathBuf) {
        self.image_dir = a.parent().map(Path::to_path_buf);
        self.images = [Some(a), Some(b)];
        if self.can_run() {
            self.run();
        }
    }

    pub fn open_prediction(&mut self, path: PathBuf) {
        self.drop_analysis();
        self.worker.send(Request::OpenPrediction(path));
        self.busy += 1;
    }

    /// A synthetic pair's ground truth, its SDAP targets standing in for the network.
    pub fn open_ground_truth(&mut self, path: PathBuf) {
        self.drop_analysis();
        self.worker.send(Request::OpenGroundTruth(path));
        self.busy += 1;
    }

    pub fn pick_ground_truth(&mut self) {
        let mut d = rfd::FileDialog::new().set_title("Synthetic pair ground truth (gt.safetensors)").add_filter("d2viz ground truth", &["safetensors"]);
        if let Some(dir) = &self.image_dir {
            d = d.set_directory(dir);
        }
        if let Some(f) = d.pick_file() {
            self.image_dir = f.parent().map(Path::to_path_buf);
            self.open_ground_truth(f);
        }
    }

    /// Handle the worker's replies, then keep the analysis in step with the scene and settings.
    pub fn poll(&mut self, state: &mut AppState) {
        while let Some(reply) = self.worker.try_recv() {
            self.busy = self.busy.saturating_sub(1);
            match reply {
                Reply::ModelLoaded { spec, family, description } => {
                    self.model = Some(spec);
                    self.model_family = Some(family);
                    self.model_description = Some(description);
                }
                Reply::Scene(scene) => state.set_scene(Arc::new(*scene)),
                Reply::Analysis { scene, outcome } => {
                    let current = state.scene.as_ref().is_some_and(|s| s.cloud.generation == scene);
                    match outcome {
                        AnalysisOutcome::Done(r) if current => {
                            self.errors.extend(r.notes.iter().cloned());
                            state.set_dynamic(Arc::new(*r));
                        }
                        AnalysisOutcome::Failed(e) if current => {
                            self.errors.push(format!("dynamic analysis: {e}"));
                            state.dynamic_note = Some(format!("The dynamic analysis failed: {e}"));
                        }
                        AnalysisOutcome::Cancelled if current => state.dynamic_note = Some("The dynamic analysis was cancelled (side panel: Analyse).".into()),
                        _ => {}
                    }
                }
                Reply::Failed { what, error } => {
                    if what.starts_with("checkpoint") {
                        self.loaded_model = None;
                    }
                    self.errors.push(format!("{what}: {error}"));
                }
                Reply::Cancelled => self.errors.push("run cancelled".into()),
            }
        }
        self.request_analysis(state);
        self.progress = if self.busy > 0 {
            Some(self.worker.progress().unwrap_or(Progress { stage: "waiting".into(), fraction: 0.0 }))
        } else {
            None
        };
    }

    /// Ask for the current scene's analysis if it has not been asked for (or only with one order
    /// while both are wanted now).
    fn request_analysis(&mut self, state: &mut AppState) {
        let Some(scene) = state.scene.clone() else { return };
        if !state.settings.dynamic {
            self.drop_analysis();
            self.analysis = None;
            state.dynamic = None;
            state.dynamic_note = None;
            return;
        }
        let reverse_run = if state.settings.both_orders && scene.reverse.is_none() { scene.info.inputs.clone() } else { None };
        let scene_id = scene.cloud.generation;
        if let Some((g, with_reverse, _)) = &self.analysis
            && *g == scene_id
            && (*with_reverse || reverse_run.is_none())
        {
            return;
        }
        self.drop_analysis();
        let cancel = Arc::new(AtomicBool::new(false));
        let with_reverse = reverse_run.is_some();
        state.dynamic_note = Some(if with_reverse {
            "Analysing: the reverse run (images swapped), then pose, flow and masks…".into()
        } else {
            "Analysing: pose, flow and masks…".into()
        });
        self.worker.send(Request::Analyze(AnalyzeJob { scene, reverse_run, params: AnalyzeParams::default(), cancel: cancel.clone() }));
        self.busy += 1;
        self.analysis = Some((scene_id, with_reverse, cancel));
    }

    pub fn pick_images(&mut self) {
        let mut d = rfd::FileDialog::new().set_title("Two images").add_filter("images", &IMAGE_EXTS);
        if let Some(dir) = &self.image_dir {
            d = d.set_directory(dir);
        }
        if let Some(files) = d.pick_files() {
            self.open_files(files);
        }
    }

    pub fn pick_model(&mut self) {
        let mut d = rfd::FileDialog::new().set_title("Checkpoint or prediction").add_filter("checkpoints and predictions", &["pth", "safetensors"]);
        if let Some(dir) = &self.model_dir {
            d = d.set_directory(dir);
        }
        if let Some(f) = d.pick_file() {
            self.open_files(vec![f]);
        }
    }

    pub fn pick_model_folder(&mut self) {
        let mut d = rfd::FileDialog::new().set_title("Hub checkpoint folder");
        if let Some(dir) = &self.model_dir {
            d = d.set_directory(dir);
        }
        if let Some(f) = d.pick_folder() {
            self.set_model(f.display().to_string());
        }
    }

    /// Dropped or picked files: images fill the pair, a `.pth`/folder/weights file is the model,
    /// a prediction `.safetensors` is opened as a result.
    pub fn open_files(&mut self, files: Vec<PathBuf>) {
        let mut images = Vec::new();
        for f in files {
            let ext = f.extension().map(|e| e.to_string_lossy().to_lowercase()).unwrap_or_default();
            if IMAGE_EXTS.contains(&ext.as_str()) {
                images.push(f);
            } else if ext == "safetensors" && is_prediction_file(&f) {
                self.open_prediction(f);
            } else if ext == "safetensors" && is_ground_truth_file(&f) {
                self.open_ground_truth(f);
            } else if ext == "pth" || ext == "safetensors" || f.is_dir() {
                self.set_model(f.display().to_string());
            } else {
                self.errors.push(format!("{}: not an image, checkpoint or prediction file", f.display()));
            }
        }
        match images.len() {
            0 => {}
            1 => {
                // One image at a time fills the free slot (or replaces the second).
                let f = images.remove(0);
                let a = self.images[0].clone();
                match (a, self.images[1].is_some()) {
                    (Some(a), _) => self.set_images(a, f),
                    (None, _) => self.images[0] = Some(f),
                }
            }
            _ => {
                let b = images.remove(1);
                let a = images.remove(0);
                self.set_images(a, b);
            }
        }
    }
}

pub struct D2vizApp {
    pub state: AppState,
    pub session: Session,
    tiles: [ViewKind; 4],
}

impl D2vizApp {
    pub fn new(cc: &eframe::CreationContext<'_>, model: Option<String>, images: Vec<PathBuf>) -> Self {
        let persisted: Persisted = cc.storage.and_then(|s| eframe::get_value(s, eframe::APP_KEY)).unwrap_or_default();
        let adapter = cc.wgpu_render_state.as_ref().map(|rs| {
            crate::render::scene3d::Scene3dRenderer::install(rs);
            let i = rs.adapter.get_info();
            format!("{} ({:?})", i.name, i.backend)
        });
        let ctx = cc.egui_ctx.clone();
        let mut session = Session::new(&persisted, adapter, move || ctx.request_repaint());
        if cc.wgpu_render_state.is_none() {
            session.errors.push("no wgpu render state: the 3D view cannot draw".into());
        }
        let mut state = AppState { settings: persisted.settings.clone(), ..AppState::default() };
        state.settings.conf_threshold = state.settings.conf_threshold.max(0.0);
        match model.or(persisted.model.clone()) {
            Some(m) if std::path::Path::new(&m).extension().is_some_and(|e| e == "safetensors") && is_prediction_file(Path::new(&m)) => {
                session.open_prediction(m.into())
            }
            Some(m) if is_ground_truth_file(Path::new(&m)) => session.open_ground_truth(m.into()),
            Some(m) => session.model = Some(m),
            None => {}
        }
        match images.len() {
            0 => {}
            2 => session.set_images(images[0].clone(), images[1].clone()),
            n => session.errors.push(format!("expected two images, got {n}")),
        }
        Self { state, session, tiles: persisted.tiles }
    }

    fn menu(&mut self, ui: &mut egui::Ui) {
        egui::MenuBar::new().ui(ui, |ui| {
            ui.menu_button("File", |ui| {
                if ui.button("Open images…").clicked() {
                    self.session.pick_images();
                }
                if ui.button("Open checkpoint or prediction…").clicked() {
                    self.session.pick_model();
                }
                if ui.button("Open hub checkpoint folder…").clicked() {
                    self.session.pick_model_folder();
                }
                if ui.button("Open synthetic pair (ground truth as prediction)…").clicked() {
                    self.session.pick_ground_truth();
                }
            });
            ui.menu_button("Export", |ui| {
                if ui.button("Point cloud (PLY)…").clicked() {
                    self.export(super::export_menu::ExportKind::Ply);
                }
                if ui.button("Point cloud (GLB)…").clicked() {
                    self.export(super::export_menu::ExportKind::Glb);
                }
                if ui.button("Depth & confidence (safetensors)…").clicked() {
                    self.export(super::export_menu::ExportKind::MapsSafetensors);
                }
                if ui.button("Depth & confidence (16-bit PNG)…").clicked() {
                    self.export(super::export_menu::ExportKind::MapsPng);
                }
                if ui.button("Views (PNG)…").clicked() {
                    self.export(super::export_menu::ExportKind::ViewsPng);
                }
            });
        });
    }

    fn export(&mut self, kind: super::export_menu::ExportKind) {
        if let Err(e) = super::export_menu::export(&mut self.state, &mut self.session, kind) {
            self.session.errors.push(e);
        }
    }

    fn tile(&mut self, ui: &mut egui::Ui, i: usize) {
        ui.horizontal(|ui| {
            egui::ComboBox::from_id_salt(("tile", i)).selected_text(self.tiles[i].title()).show_ui(ui, |ui| {
                for v in ViewKind::ALL {
                    ui.selectable_value(&mut self.tiles[i], v, v.title());
                }
            });
        });
        let view = self.tiles[i];
        ui.push_id(("tile_view", i), |ui| super::show_view(ui, &mut self.state, view));
    }
}

impl eframe::App for D2vizApp {
    fn ui(&mut self, ui: &mut egui::Ui, _frame: &mut eframe::Frame) {
        let ctx = ui.ctx().clone();
        self.session.poll(&mut self.state);
        let dropped: Vec<PathBuf> = ctx.input(|i| i.raw.dropped_files.iter().map(|f| f.path().to_path_buf()).filter(|p| !p.as_os_str().is_empty()).collect());
        if !dropped.is_empty() {
            self.session.open_files(dropped);
        }
        if ctx.input(|i| i.key_pressed(egui::Key::Escape)) {
            self.state.clear_query();
        }
        // The status line is laid out before the views: it shows what they reported last frame.
        let hover_text = self.state.hover_text.take();
        self.state.refresh_matches(&ctx);

        egui::Panel::top("menu").show(ui, |ui| self.menu(ui));
        egui::Panel::bottom("status").show(ui, |ui| {
            let mut dismiss = None;
            for (i, e) in self.session.errors.iter().enumerate() {
                ui.horizontal(|ui| {
                    if ui.small_button("×").clicked() {
                        dismiss = Some(i);
                    }
                    ui.colored_label(egui::Color32::from_rgb(255, 110, 100), e);
                });
            }
            if let Some(i) = dismiss {
                self.session.errors.remove(i);
            }
            ui.label(hover_text.unwrap_or_else(|| "hover an image or a 3D point · click pins · Esc clears".into()));
        });
        egui::Panel::left("side").resizable(true).default_size(300.0).show(ui, |ui| {
            super::side_panel::show(ui, &mut self.state, &mut self.session);
        });
        egui::CentralPanel::default().show(ui, |ui| {
            let h = ui.available_height();
            let w = ui.available_width();
            egui::Panel::bottom("tiles_bottom").resizable(true).default_size(h * 0.45).show(ui, |ui| {
                egui::Panel::left("tile2").resizable(true).default_size(w * 0.5).show(ui, |ui| self.tile(ui, 2));
                egui::CentralPanel::default().show(ui, |ui| self.tile(ui, 3));
            });
            egui::Panel::left("tile0").resizable(true).default_size(w * 0.5).show(ui, |ui| self.tile(ui, 0));
            egui::CentralPanel::default().show(ui, |ui| self.tile(ui, 1));
        });
    }

    fn save(&mut self, storage: &mut dyn eframe::Storage) {
        let p = Persisted {
            settings: self.state.settings.clone(),
            model: self.session.model.clone(),
            model_dir: self.session.model_dir.clone(),
            image_dir: self.session.image_dir.clone(),
            export_dir: self.session.export_dir.clone(),
            backend: super::side_panel::backend_name(self.session.backend).into(),
            size: self.session.size,
            tiles: self.tiles,
        };
        eframe::set_value(storage, eframe::APP_KEY, &p);
    }
}
