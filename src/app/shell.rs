//! The window: menu, side panel (resizable up to its cap, collapsible), resizable tiles of views
//! (or the first screen while nothing is open), status line and messages; each frame records
//! its [`Layout`]. The [`Session`] around the views turns what the user does into requests; the
//! last model, folders and settings are kept in eframe's storage ([`Persisted`]). The same
//! window draws headless ([`app_harness`], [`render_app`]): `snapshot --view app` and the tests.
//!
//! Sequences: more than two images, a folder of frames (run through [`crate::scene::pipeline`]
//! on the network lane) or a `reconstruct` output folder open as a sequence; the tiles then show the
//! sequence views, and any tile can show a pair view of the selected pair.
//!
//! Shortcuts: Ctrl+O opens files, Ctrl+R runs, F fits the 3D view, Esc clears the query; with a
//! sequence ← → step through the frames and space plays or pauses.

use std::path::{Path, PathBuf};

use egui::{Key, KeyboardShortcut, Modifiers};
use egui_kittest::Harness;

use super::dialogs::ExportKind;
use super::layout::{Layout, MIN_TILE, SIDE_DEFAULT, STATUS_MAX, Size, Tile, initial_window_size, side_range, split_range};
use super::session::{Persisted, Session};
use super::state::AppState;
use super::view::ViewKind;
use crate::error::{Error, Result};
use crate::pair::DocId;

pub const OPEN_SHORTCUT: KeyboardShortcut = KeyboardShortcut::new(Modifiers::COMMAND, Key::O);
pub const RUN_SHORTCUT: KeyboardShortcut = KeyboardShortcut::new(Modifiers::COMMAND, Key::R);
pub const FIT_SHORTCUT: KeyboardShortcut = KeyboardShortcut::new(Modifiers::NONE, Key::F);

/// Ctrl+O, Ctrl+R, F and Esc (F only while no text field has the keyboard).
pub fn shortcuts(ctx: &egui::Context, state: &mut AppState, session: &mut Session) {
    if ctx.input_mut(|i| i.consume_shortcut(&OPEN_SHORTCUT)) {
        session.pick_files();
    }
    if ctx.input_mut(|i| i.consume_shortcut(&RUN_SHORTCUT)) && session.can_run() {
        session.run();
    }
    if !ctx.egui_wants_keyboard_input()
        && ctx.input_mut(|i| i.consume_shortcut(&FIT_SHORTCUT))
        && let Some(scene) = state.doc.scene()
    {
        state.camera.fit(scene.bounds);
    }
    if ctx.input(|i| i.key_pressed(Key::Escape)) {
        state.clear_query();
    }
}

pub struct D2vizApp {
    pub state: AppState,
    pub session: Session,
    pub tiles: [ViewKind; 4],
    /// The sequence the tiles were last arranged for (`Some(None)`: none; `None`: not arranged yet).
    tiles_for: Option<Option<DocId>>,
    /// Whether the side panel is shown.
    pub side_open: bool,
    /// What the last frame laid out.
    pub layout: Layout,
    window_fitted: bool,
    /// Whether the window size was checked against the monitor this run.
    window_checked: bool,
}

/// The render adapter as the side panel names it.
pub fn adapter_name(info: &wgpu::AdapterInfo) -> String {
    format!("{} ({:?})", info.name, info.backend)
}

/// The tiles a newly opened sequence gets (any tile can show a pair view of its selected pair).
pub fn sequence_tiles() -> [ViewKind; 4] {
    ["4d", "frame", "timeline", "pairs"].map(|n| super::views::from_name(n).expect("a view of the table"))
}

impl D2vizApp {
    /// The window as the command line opens it (`cpu`: the engines' cpu options, `--threads` …).
    pub fn new(cc: &eframe::CreationContext<'_>, model: Option<String>, model_b: Option<String>, images: Vec<PathBuf>, cpu: crate::backend::cpu::CpuOptions) -> Self {
        let persisted: Persisted = cc.storage.and_then(|s| eframe::get_value(s, eframe::APP_KEY)).unwrap_or_default();
        let adapter = cc.wgpu_render_state.as_ref().map(|rs| {
            crate::render::scene3d::Scene3dRenderer::install(rs);
            adapter_name(&rs.adapter.get_info())
        });
        let ctx = cc.egui_ctx.clone();
        let mut session = Session::with_cpu(&persisted, adapter, cpu, move || ctx.request_repaint());
        if cc.wgpu_render_state.is_none() {
            session.messages.error("no wgpu render state: the 3D view cannot draw");
        }
        // One derived lane for the session's jobs and the state's: one pool of `--threads`.
        let mut state = AppState { settings: persisted.settings.clone(), lane: session.ctl.lane().clone(), ..AppState::default() };
        let ctx = cc.egui_ctx.clone();
        state.lane.set_notify(move || ctx.request_repaint());
        state.settings.conf_threshold = state.settings.conf_threshold.max(0.0);
        match model {
            // A file named on the command line may be a prediction or ground truth: sorted by its header.
            Some(m) if Path::new(&m).extension().is_some_and(|e| e == "safetensors") => session.open_files(vec![m.into()]),
            Some(m) => session.model = Some(m),
            None => session.model = persisted.model.clone(),
        }
        session.model_b = model_b.or_else(|| persisted.model_b.clone());
        match images.len() {
            0 => {}
            2 => session.set_images(images[0].clone(), images[1].clone()),
            // A folder (of frames, or a reconstruct output) is sorted by what it holds.
            1 => session.open_files(images),
            _ => session.set_frames(images),
        }
        // No sequence is open at the start: tiles stored with sequence views get the pair views back.
        Self {
            state,
            session,
            tiles: persisted.tiles,
            tiles_for: None,
            side_open: persisted.side_panel,
            layout: Layout::default(),
            window_fitted: persisted.window_fitted,
            window_checked: false,
        }
    }

    /// The app on a given state and session (tests drive it in a kittest harness).
    pub fn from_parts(state: AppState, session: Session) -> Self {
        Self { state, session, tiles: Persisted::default().tiles, tiles_for: Some(None), side_open: true, layout: Layout::default(), window_fitted: true, window_checked: true }
    }

    /// On the first frame that knows the monitor: the first start, or a window restored larger
    /// than the monitor, gets [`initial_window_size`]; eframe keeps the size from then on.
    fn fit_window(&mut self, ctx: &egui::Context) {
        if self.window_checked {
            return;
        }
        let (monitor, inner) = ctx.input(|i| (i.viewport().monitor_size, i.viewport().inner_rect.map(|r| r.size())));
        let Some(monitor) = monitor.filter(|m| m.x > 0.0 && m.y > 0.0) else { return };
        self.window_checked = true;
        let too_big = inner.is_some_and(|s| s.x > monitor.x || s.y > monitor.y);
        if !self.window_fitted || too_big {
            ctx.send_viewport_cmd(egui::ViewportCommand::InnerSize(initial_window_size(monitor)));
        }
        self.window_fitted = true;
    }

    /// A new sequence gets the sequence views; back on a pair, tiles showing sequence views get
    /// the pair views again.
    fn arrange_tiles(&mut self) {
        let now = self.state.doc.sequence().map(|s| s.data.id);
        if Some(now) == self.tiles_for {
            return;
        }
        match now {
            Some(_) => self.tiles = sequence_tiles(),
            None => {
                let defaults = Persisted::default().tiles;
                for (t, d) in self.tiles.iter_mut().zip(defaults) {
                    if t.sequence {
                        *t = d;
                    }
                }
            }
        }
        self.tiles_for = Some(now);
    }

    fn menu(&mut self, ui: &mut egui::Ui) {
        let ctx = ui.ctx().clone();
        egui::MenuBar::new().ui(ui, |ui| {
            ui.menu_button("File", |ui| {
                if ui.add(egui::Button::new("Open…").shortcut_text(ctx.format_shortcut(&OPEN_SHORTCUT))).clicked() {
                    self.session.pick_files();
                }
                if ui.button("Open sequence (folder of frames or reconstruct output)…").clicked() {
                    self.session.pick_sequence();
                }
                if ui.button("Open hub checkpoint folder…").clicked() {
                    self.session.pick_model_folder();
                }
                if ui.button("Open synthetic pair (ground truth as prediction)…").clicked() {
                    self.session.pick_ground_truth();
                }
                if ui.add_enabled(self.session.can_run(), egui::Button::new("Run").shortcut_text(ctx.format_shortcut(&RUN_SHORTCUT))).clicked() {
                    self.session.run();
                }
            });
            ui.menu_button("View", |ui| {
                ui.checkbox(&mut self.side_open, "Side panel").on_hover_text("drag its edge to resize it, or to the left to hide it");
            });
            ui.menu_button("Export", |ui| {
                for (kind, label) in [
                    (ExportKind::Ply, "Point cloud (PLY)…"),
                    (ExportKind::Glb, "Point cloud (GLB)…"),
                    (ExportKind::MapsSafetensors, "Depth & confidence (safetensors)…"),
                    (ExportKind::MapsPng, "Depth & confidence (16-bit PNG)…"),
                    (ExportKind::ViewsPng, "Views (PNG)…"),
                    (ExportKind::FigurePng, "Attention figure (PNG)…"),
                    (ExportKind::SequenceOutputs, "Sequence: trajectory, intrinsics, COLMAP, GLB/PLY…"),
                    (ExportKind::SequencePngs, "Sequence: 4D view along the timeline (PNG per frame)…"),
                ] {
                    if ui.button(label).clicked() {
                        self.session.pick_export(&self.state, kind);
                    }
                }
            });
        });
    }

    fn tile(&mut self, ui: &mut egui::Ui, i: usize) {
        ui.horizontal(|ui| {
            egui::ComboBox::from_id_salt(("tile", i))
                .selected_text(self.tiles[i].title())
                .show_ui(ui, |ui| {
                    for &v in super::views::ALL {
                        ui.selectable_value(&mut self.tiles[i], v, v.title());
                    }
                })
                .response
                .on_hover_text(format!("the view in tile {}", i + 1));
        });
        let view = self.tiles[i];
        ui.push_id(("tile_view", i), |ui| super::tile::show_view(ui, &mut self.state, view));
    }

    /// The four tiles in a 2×2 grid of resizable splits, each part at least [`MIN_TILE`]
    /// where the area allows; returns their rectangles (top left, top right, bottom left, bottom right).
    fn tile_grid(&mut self, ui: &mut egui::Ui) -> [egui::Rect; 4] {
        let mut rects = [egui::Rect::NOTHING; 4];
        let (w, h) = (ui.available_width(), ui.available_height());
        egui::Panel::bottom("tiles_bottom").resizable(true).default_size(h * 0.45).size_range(split_range(h, MIN_TILE.y)).show(ui, |ui| {
            // Inside the bottom panel's frame: a little narrower than the top row.
            let w = ui.available_width();
            let left = egui::Panel::left("tile2").resizable(true).default_size(w * 0.5).size_range(split_range(w, MIN_TILE.x)).show(ui, |ui| self.tile(ui, 2));
            rects[2] = left.response.rect;
            rects[3] = egui::CentralPanel::default().show(ui, |ui| self.tile(ui, 3)).response.rect;
        });
        let left = egui::Panel::left("tile0").resizable(true).default_size(w * 0.5).size_range(split_range(w, MIN_TILE.x)).show(ui, |ui| self.tile(ui, 0));
        rects[0] = left.response.rect;
        rects[1] = egui::CentralPanel::default().show(ui, |ui| self.tile(ui, 1)).response.rect;
        rects
    }

    /// One frame of the whole window.
    pub fn frame(&mut self, ui: &mut egui::Ui) {
        let ctx = ui.ctx().clone();
        self.fit_window(&ctx);
        self.session.poll(&mut self.state);
        let dropped: Vec<PathBuf> = ctx.input(|i| i.raw.dropped_files.iter().map(|f| f.path().to_path_buf()).filter(|p| !p.as_os_str().is_empty()).collect());
        if !dropped.is_empty() {
            self.session.open_files(dropped);
        }
        shortcuts(&ctx, &mut self.state, &mut self.session);
        self.arrange_tiles();
        // The status line is laid out before the views: it shows what they reported last frame.
        let hover_text = self.state.hover_text.take();
        self.state.refresh_matches();

        let window = ui.max_rect();
        egui::Panel::top("menu").show(ui, |ui| self.menu(ui));
        egui::Panel::bottom("status").max_size(window.height() * STATUS_MAX).show(ui, |ui| {
            // The messages scroll beyond a few lines; the hover line stays below them.
            let line = ui.text_style_height(&egui::TextStyle::Body) + ui.spacing().item_spacing.y;
            egui::ScrollArea::vertical().max_height((window.height() * STATUS_MAX - 2.0 * line).max(line)).stick_to_bottom(true).show(ui, |ui| self.session.messages.show(ui));
            let hint = hover_text.unwrap_or_else(|| "hover an image or a 3D point · click pins · Esc clears · Ctrl+O open · Ctrl+R run · F fit".into());
            ui.add(egui::Label::new(hint).truncate());
        });
        let side = egui::Panel::left("side")
            .resizable(true)
            .default_size(window.width() * SIDE_DEFAULT)
            .size_range(side_range(window.width()))
            .show_collapsible(ui, &mut self.side_open, |ui| super::side_panel::show(ui, &mut self.state, &mut self.session));
        let mut tiles = Vec::new();
        egui::CentralPanel::default().show(ui, |ui| {
            if matches!(self.state.doc, super::document::Document::Empty) {
                super::start::show(ui, &mut self.session);
                return;
            }
            let rects = self.tile_grid(ui);
            tiles = rects.iter().zip(self.tiles).map(|(&r, v)| Tile { name: v.name().to_string(), bounds: r.into() }).collect();
        });
        self.layout = Layout { window: Size { w: window.width(), h: window.height() }, side_panel: side.map(|s| s.response.rect.into()), tiles };
    }
}

impl eframe::App for D2vizApp {
    fn ui(&mut self, ui: &mut egui::Ui, _frame: &mut eframe::Frame) {
        self.frame(ui);
    }

    fn save(&mut self, storage: &mut dyn eframe::Storage) {
        let p = Persisted {
            settings: self.state.settings.clone(),
            model: self.session.model.clone(),
            model_b: self.session.model_b.clone(),
            model_dir: self.session.model_dir.clone(),
            image_dir: self.session.image_dir.clone(),
            export_dir: self.session.export_dir.clone(),
            backend: super::controller::backend_name(self.session.backend).into(),
            size: self.session.size,
            tiles: self.tiles,
            side_panel: self.side_open,
            window_fitted: self.window_fitted,
        };
        eframe::set_value(storage, eframe::APP_KEY, &p);
    }
}

/// A harness drawing the whole window of `app` (menu, side panel, tiles, status area) over a
/// `size` window (points = pixels), as eframe gives it: the whole window, no margin.
/// A missing glyph panics unless `strict_glyphs` is false.
pub fn app_harness(mut app: D2vizApp, size: [u32; 2], strict_glyphs: bool) -> Harness<'static, D2vizApp> {
    let rs = super::headless::render_state();
    if app.session.adapter.is_none() {
        app.session.adapter = Some(adapter_name(&rs.adapter.get_info()));
    }
    super::headless::builder(size, strict_glyphs, rs)
        .build_ui_state(
            |ui, app: &mut D2vizApp| {
                // kittest frames its ui with a margin: the app gets the whole window instead.
                let window = ui.ctx().content_rect();
                ui.scope_builder(egui::UiBuilder::new().max_rect(window), |ui| {
                    ui.set_clip_rect(window);
                    app.frame(ui);
                });
            },
            app,
        )
}

/// The most frames [`settle`] steps before giving up.
const MAX_SETTLE_FRAMES: usize = 20_000;

/// Step frames until nothing is on its way — network jobs, files being sorted, the analysis,
/// model B's work, the selected pair, the correspondences — blocking on each between frames,
/// then a few more frames so layout (panels, wrapped text) and textures settle. Idle means so
/// after two frames in a row: a job that ends just after a frame's poll has its reply taken,
/// and whatever it starts seen, by the next.
pub fn settle(h: &mut Harness<'static, D2vizApp>) -> Result<()> {
    let mut idle_frames = 0;
    for _ in 0..MAX_SETTLE_FRAMES {
        h.run_steps(1);
        let app = h.state_mut();
        let busy = app.session.busy() || app.state.analysis.busy() || app.state.pair_scenes.busy() || app.state.matches.busy() || app.state.compare_busy();
        if !busy {
            idle_frames += 1;
            if idle_frames == 2 {
                h.run_steps(4);
                return Ok(());
            }
            continue;
        }
        idle_frames = 0;
        // The values both lanes computed come as the controller's events: the next frame applies them.
        app.session.ctl.wait_idle();
        app.state.lane.wait_idle();
    }
    Err(Error::invalid(format!("the app still had work on its way after {MAX_SETTLE_FRAMES} frames")))
}

/// The whole window as [`render_app`] drew it.
pub struct AppPicture {
    pub image: image::RgbaImage,
    pub layout: Layout,
    /// The message bar's errors and notes.
    pub messages: Vec<super::messages::Message>,
    /// The engine loaded (the side panel's model rows).
    pub engine: Option<super::controller::EngineInfo>,
}

/// The whole window once the app has settled; `after_open` then changes what the user would
/// (query, camera, frame) before it settles again and is drawn.
pub fn render_app(app: D2vizApp, size: [u32; 2], after_open: impl FnOnce(&mut D2vizApp)) -> Result<AppPicture> {
    let mut h = app_harness(app, size, false);
    settle(&mut h)?;
    after_open(h.state_mut());
    settle(&mut h)?;
    let image = h.render().map_err(|e| Error::Gpu(format!("rendering the window: {e}")))?;
    let app = h.state();
    Ok(AppPicture { image, layout: app.layout.clone(), messages: app.session.messages.iter().cloned().collect(), engine: app.session.engine.clone() })
}
