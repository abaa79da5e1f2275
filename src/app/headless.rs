//! Headless rendering of the app's views (`d2viz snapshot`, "export views", tests): the same
//! view code run in an egui_kittest harness on an offscreen wgpu device, no window or display.
//! Each view fills the whole canvas, or the whole window is drawn ([`app_harness`]); frames are
//! stepped until layout and textures settle, so the same inputs give the same pixels.

use egui_kittest::Harness;
use egui_kittest::wgpu::{WgpuTestRenderer, create_render_state, default_wgpu_setup};

use super::layout::Layout;
use super::shell::D2vizApp;
use super::state::{AppState, ViewKind};
use crate::error::{Error, Result};
use crate::render::scene3d::Scene3dRenderer;

/// What the harness draws: the app state and the view on show.
pub struct Canvas {
    pub state: AppState,
    pub view: ViewKind,
}

/// A wgpu render state with our 3D renderer installed (kittest's predictable options).
pub fn render_state() -> egui_wgpu::RenderState {
    let rs = create_render_state(default_wgpu_setup(), egui_wgpu::RendererOptions::PREDICTABLE);
    Scene3dRenderer::install(&rs);
    rs
}

/// A harness drawing `canvas.view` over a `size` canvas (points = pixels); kittest frames the
/// view with an 8-point panel margin.
/// A missing glyph panics here (a bug the tests should catch); see [`render_views`].
pub fn harness(canvas: Canvas, size: [u32; 2]) -> Harness<'static, Canvas> {
    harness_with(canvas, size, true)
}

/// A harness builder at `size` window pixels, one pixel per point, rendering through `rs`.
fn builder<S>(size: [u32; 2], strict_glyphs: bool, rs: egui_wgpu::RenderState) -> egui_kittest::HarnessBuilder<S> {
    let mut builder = Harness::builder();
    if !strict_glyphs {
        builder = builder.allow_missing_glyphs();
    }
    builder.with_size(egui::vec2(size[0] as f32, size[1] as f32)).with_pixels_per_point(1.0).renderer(WgpuTestRenderer::from_render_state(rs))
}

fn harness_with(canvas: Canvas, size: [u32; 2], strict_glyphs: bool) -> Harness<'static, Canvas> {
    builder(size, strict_glyphs, render_state())
        .build_ui_state(
            |ui, c: &mut Canvas| {
                if ui.input(|i| i.key_pressed(egui::Key::Escape)) {
                    c.state.clear_query();
                }
                super::show_view(ui, &mut c.state, c.view);
            },
            canvas,
        )
}

/// Render each view once; correspondences are computed (blocking) first so they are on the
/// picture. Characters the fonts lack (in user file names, say) draw as boxes, never a panic.
pub fn render_views(state: AppState, views: &[ViewKind], size: [u32; 2]) -> Result<Vec<(ViewKind, image::RgbaImage)>> {
    let mut canvas = Canvas { state, view: views.first().copied().unwrap_or(ViewKind::ALL[0]) };
    canvas.state.refresh_matches_blocking();
    canvas.state.refresh_compare_blocking(views);
    let mut h = harness_with(canvas, size, false);
    let mut out = Vec::new();
    for &v in views {
        h.state_mut().view = v;
        // Two steps: the first lays out and uploads textures, the second draws settled.
        h.run_steps(2);
        let img = h.render().map_err(|e| Error::Gpu(format!("rendering the {} view: {e}", v.name())))?;
        out.push((v, img));
    }
    Ok(out)
}

/// Render `view` of a sequence at each of `frames` (the playback stopped), in order.
pub fn render_frames(state: AppState, view: ViewKind, frames: &[usize], size: [u32; 2]) -> Result<Vec<(usize, image::RgbaImage)>> {
    let mut h = harness_with(Canvas { state, view }, size, false);
    let mut out = Vec::new();
    for &f in frames {
        match h.state_mut().state.doc.sequence_mut() {
            Some(seq) => {
                seq.playing = false;
                seq.set_frame(f);
            }
            None => return Err(Error::invalid("no sequence to render frames of")),
        }
        h.run_steps(2);
        let img = h.render().map_err(|e| Error::Gpu(format!("rendering the {} view at frame {f}: {e}", view.name())))?;
        out.push((f, img));
    }
    Ok(out)
}

/// A harness drawing the whole window of `app` (menu, side panel, tiles, status area) over a
/// `size` window (points = pixels), as eframe gives it: the whole window, no margin.
/// A missing glyph panics unless `strict_glyphs` is false.
pub fn app_harness(mut app: D2vizApp, size: [u32; 2], strict_glyphs: bool) -> Harness<'static, D2vizApp> {
    let rs = render_state();
    if app.session.adapter.is_none() {
        app.session.adapter = Some(super::shell::adapter_name(&rs.adapter.get_info()));
    }
    builder(size, strict_glyphs, rs)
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
        app.session.worker.wait_idle();
        app.state.analysis.wait();
        app.state.wait_pair();
        app.state.matches.wait();
        // Files being sorted on the runner: nothing to block on, so a short pause.
        std::thread::sleep(std::time::Duration::from_millis(2));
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
    pub engine: Option<super::worker::EngineInfo>,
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
