//! Headless rendering of the app's views (`d2viz snapshot`, "export views", tests): the same
//! view code run in an egui_kittest harness on an offscreen wgpu device, no window or display.
//! Each view fills the whole canvas (the whole window is [`super::shell::app_harness`]); frames are
//! stepped until layout and textures settle, so the same inputs give the same pixels.

use egui_kittest::Harness;
use egui_kittest::wgpu::{WgpuTestRenderer, create_render_state, default_wgpu_setup};

use super::state::AppState;
use super::view::ViewKind;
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

/// Press at `from`, move to `to` over a frame, release (the caller lets the app settle): a
/// mouse drag as the interaction tests play it.
pub fn drag<S>(h: &mut Harness<'_, S>, from: egui::Pos2, to: egui::Pos2) {
    h.hover_at(from);
    h.drag_at(from);
    h.run_steps(1);
    h.hover_at(to);
    h.run_steps(1);
    h.drop_at(to);
}

/// A harness builder at `size` window pixels, one pixel per point, rendering through `rs`.
pub(crate) fn builder<S>(size: [u32; 2], strict_glyphs: bool, rs: egui_wgpu::RenderState) -> egui_kittest::HarnessBuilder<S> {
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
                super::tile::show_view(ui, &mut c.state, c.view);
            },
            canvas,
        )
}

/// Render each view once; correspondences are computed (blocking) first so they are on the
/// picture. Characters the fonts lack (in user file names, say) draw as boxes, never a panic.
pub fn render_views(state: AppState, views: &[ViewKind], size: [u32; 2]) -> Result<Vec<(ViewKind, image::RgbaImage)>> {
    let mut canvas = Canvas { state, view: views.first().copied().unwrap_or(super::views::ALL[0]) };
    canvas.state.refresh_matches_blocking();
    canvas.state.refresh_compare_blocking(views);
    let has = |v: ViewKind| views.contains(&v);
    canvas.state.attention_maps_blocking(has(super::view_received::VIEW), has(super::view_attn_flow::VIEW));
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

impl AppState {
    /// What the snapshot mode and tests wait for before drawing `views`: B's correspondences, the
    /// metrics and, when the diagnostics view is among them, the attention diagnostics.
    pub fn refresh_compare_blocking(&mut self, views: &[ViewKind]) {
        self.with_b(|s| s.refresh_matches_blocking());
        self.refresh_metrics();
        if views.iter().any(|v| v.name == super::view_attn_stats::VIEW.name) {
            let dir = crate::pair::query::direction_of(self.query.map_or(0, |q| q.view));
            for model in 0..2 {
                self.request_attention_stats(model, dir);
            }
        }
        self.settle();
    }
}
