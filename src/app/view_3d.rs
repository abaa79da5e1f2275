//! The 3D view: both pointmaps as one cloud (view 2 already in view 1's frame), the query's 3D
//! point and its correspondence, correspondence segments and camera frusta (from the dynamic
//! analysis: view 1 at the identity, view 2 at `T_21`, each with its focal and image aspect).
//! The "dynamic mask" colour mode shows a dynamic-mask head's σ(logit), or without a head the
//! derived mask at the current τ. Drag orbits,
//! right/middle-drag or shift-drag pans, scroll zooms, double-click fits; hovering a point
//! makes its pixel the query, a click pins it.

use std::sync::Arc;

use egui::{Color32, Sense};

use super::state::{AppState, MatchSource};
use super::view::{ViewCommand, ViewLocal};
use super::widgets::{self, CORR_COLOR, QUERY_COLOR};
use crate::render::camera::project;
use crate::render::lines::GpuSegment;
use crate::render::scene3d::{Frame3d, Scene3dCallback, Versioned};

pub const BACKGROUND: [f32; 3] = [0.07, 0.07, 0.09];

pub use crate::render::points::MOVING_POINTS;

/// This view's entry in the table of views ([`super::views`]).
pub const VIEW: super::view::ViewKind = super::view::ViewKind { name: "3d", title: "3D", uses_analysis: true, sequence: false, show };

pub fn show(ui: &mut egui::Ui, state: &AppState, local: &mut ViewLocal) -> Vec<ViewCommand> {
    let mut out = Vec::new();
    let Some(scene) = state.doc.scene().cloned() else {
        widgets::placeholder(ui, "No reconstruction yet: open two images and a checkpoint (or a prediction file).");
        return out;
    };
    let (rect, response) = ui.allocate_exact_size(ui.available_size(), Sense::click_and_drag());
    let mut camera = state.camera;
    orbit_input(ui, &response, rect, &mut camera, scene.bounds);
    if camera != state.camera {
        out.push(ViewCommand::SetCamera(camera));
    }

    let view_proj = camera.view_proj(rect.width() / rect.height().max(1.0));
    let mut style = state.point_style();
    // While the camera moves, draw at most MOVING_POINTS points so orbiting stays fluid.
    let moving = response.dragged() || ui.input(|i| i.smooth_scroll_delta.y != 0.0 || i.zoom_delta() != 1.0);
    if moving {
        style.stride = (scene.cloud.data.len() / MOVING_POINTS).max(1) as u32;
    }

    out.extend(pick(ui, &response, rect, &scene, &view_proj, &style));

    let segments = segments_3d(state, local);
    paint(ui, rect, ui.scope_id().value(), view_proj, state.shown_cloud.clone().unwrap_or_else(|| scene.cloud.clone()), style, segments);

    let painter = ui.painter_at(rect);
    if let Some(r) = &state.query_result {
        let size = [rect.width(), rect.height()];
        let to_screen = |p: [f32; 3]| project(&view_proj, glam::Vec3::from(p), size).map(|(s, _)| rect.min + egui::vec2(s[0], s[1]));
        if let Some(p) = to_screen(r.point) {
            widgets::marker(&painter, p, QUERY_COLOR);
        }
        if let Some([cx, cy]) = r.corr
            && let Some(p) = to_screen(scene.point(1 - r.query.view, cx, cy))
        {
            widgets::marker(&painter, p, CORR_COLOR);
        }
    }
    if style.color_mode.uses_colormap() {
        let label = if style.color_mode == crate::render::points::ColorMode::Depth { "depth" } else { "confidence" };
        widgets::legend_overlay(&painter, rect, style.colormap, style.value_range, label);
    }
    if style.color_mode == crate::render::points::ColorMode::Mask {
        let has_head = scene.pred.dyn_logit1.is_some() || scene.pred.dyn_logit2.is_some();
        let label = match (state.doc.dynamic(), has_head) {
            (_, true) => "red: σ(dynamic head)".to_string(),
            (Some(d), false) => format!("red: dynamic (derived, τ {:.2} px){}", d.masks.tau, if d.masks.dyn1.is_none() { " · view 1 unknown (one order)" } else { "" }),
            (None, false) => "no dynamic mask yet".to_string(),
        };
        widgets::swatch(&painter, rect.left_bottom() + egui::vec2(8.0, -20.0), crate::app::widgets::DYNAMIC_COLOR, &label, Color32::from_gray(220));
    }
    if state.settings.show_frusta {
        let size = [rect.width(), rect.height()];
        for f in state.frusta() {
            let at = f.cam_to_world.transform_point3(glam::Vec3::ZERO);
            if let Some((s, _)) = project(&view_proj, at, size) {
                painter.text(rect.min + egui::vec2(s[0] + 4.0, s[1] - 4.0), egui::Align2::LEFT_BOTTOM, format!("{}", f.view + 1), egui::FontId::proportional(12.0), frustum_color(f.view));
            }
        }
    }
    painter.text(
        rect.right_top() + egui::vec2(-6.0, 6.0),
        egui::Align2::RIGHT_TOP,
        format!("{} points, conf > {:.1}", visible_count(state, local), style.confidence.min),
        egui::FontId::proportional(11.0),
        Color32::from_gray(200),
    );
    out
}

/// Orbit, pan and zoom `camera` with the pointer over a 3D viewport `rect` (a double-click
/// fits `bounds`): the pair's shared camera, or the 4D scene view's own.
pub fn orbit_input(ui: &egui::Ui, response: &egui::Response, rect: egui::Rect, camera: &mut crate::render::camera::OrbitCamera, bounds: crate::render::camera::Bounds) {
    if response.double_clicked() {
        camera.fit(bounds);
    } else if response.dragged() {
        let d = response.drag_delta();
        let pan = response.dragged_by(egui::PointerButton::Secondary)
            || response.dragged_by(egui::PointerButton::Middle)
            || ui.input(|i| i.modifiers.shift);
        if pan {
            camera.pan(d.x, d.y, rect.height());
        } else {
            camera.orbit(d.x, d.y);
        }
    }
    if response.hovered() {
        let scroll = ui.input(|i| i.smooth_scroll_delta.y);
        let factor = ui.input(|i| i.zoom_delta()) * (scroll * 0.002).exp();
        camera.zoom(factor);
    }
}

/// Points passing the threshold and view toggles; counted again only when those or the cloud
/// change (a pass over every point is too much for each frame of an orbit).
fn visible_count(state: &AppState, local: &mut ViewLocal) -> usize {
    let Some(scene) = state.doc.scene() else { return 0 };
    let s = &state.settings;
    let key = (scene.cloud.generation, s.conf_threshold.to_bits(), s.show_view);
    let memo = local.memo::<VisibleCount>();
    if let Some((k, n)) = memo.0
        && k == key
    {
        return n;
    }
    let n = scene.cloud.data.iter().filter(|p| crate::confidence::ConfidenceFilter::above(s.conf_threshold).keeps(p.conf) && s.show_view[p.view() as usize & 1]).count();
    memo.0 = Some((key, n));
    n
}

/// What the count of points shown was counted from: (cloud generation, confidence threshold
/// bits, views shown).
type VisibleKey = (u64, u32, [bool; 2]);

/// The count of points shown and what it was counted from.
#[derive(Default)]
struct VisibleCount(Option<(VisibleKey, usize)>);

/// What the segments were built from: (scene, match set, source, frusta shown, frusta count,
/// analysis).
type SegmentsKey = (u64, Option<usize>, MatchSource, bool, usize, u64);

/// The segments and what they were built from.
#[derive(Default)]
struct Segments(Option<(SegmentsKey, Arc<Versioned<Vec<GpuSegment>>>)>);

/// View 1's camera orange, view 2's blue (the "view" colour mode's colours).
pub fn frustum_color(view: usize) -> Color32 {
    if view == 0 { Color32::from_rgb(245, 143, 41) } else { Color32::from_rgb(46, 140, 245) }
}

/// Correspondence segments and frusta, rebuilt only when what they show changes.
fn segments_3d(state: &AppState, local: &mut ViewLocal) -> Arc<Versioned<Vec<GpuSegment>>> {
    let Some(scene) = state.doc.scene().cloned() else { return Versioned::new(Vec::new()) };
    let s = &state.settings;
    let matches = state.matches.value().cloned().filter(|_| s.matches_in_3d);
    let frusta = state.frusta();
    let key = (
        scene.cloud.generation,
        matches.as_ref().map(|m| Arc::as_ptr(m) as usize),
        s.match_source,
        s.show_frusta,
        frusta.len(),
        state.doc.dynamic().map_or(0, |d| d.result.id),
    );
    let memo = local.memo::<Segments>();
    if let Some((k, segs)) = &memo.0
        && *k == key
    {
        return segs.clone();
    }
    let mut out = Vec::new();
    if let Some(m) = &matches {
        let mut add = |set: &[crate::pair::matches::Match], alpha: u8| {
            for (i, mm) in set.iter().enumerate() {
                let a = scene.point(0, mm.a[0] as usize, mm.a[1] as usize);
                let b = scene.point(1, mm.b[0] as usize, mm.b[1] as usize);
                let c = widgets::match_color(i, set.len());
                out.push(GpuSegment::new(a, b, 1.5, [c.r(), c.g(), c.b(), alpha]));
            }
        };
        match s.match_source {
            MatchSource::NearestNeighbours => add(&m.nn, 230),
            MatchSource::Attention => add(&m.attention, 230),
            MatchSource::Both => {
                add(&m.nn, 230);
                add(&m.attention, 120);
            }
        }
    }
    if s.show_frusta {
        let scale = scene.bounds.radius * 0.25;
        for f in &frusta {
            frustum_segments(f, scale, &mut out);
        }
    }
    let segs = Versioned::new(out);
    memo.0 = Some((key, segs.clone()));
    segs
}

/// A camera's frustum as segments, `depth` deep (in the units of its `cam_to_world`'s target).
pub fn frustum_segments(f: &crate::pair::Frustum, depth: f32, out: &mut Vec<GpuSegment>) {
    let c = frustum_color(f.view);
    let color = [c.r(), c.g(), c.b(), 255];
    let (w, h) = (f.width as f32, f.height as f32);
    let world = |u: f32, v: f32, d: f32| {
        let p = glam::Vec3::new((u - w / 2.0) / f.focal * d, (v - h / 2.0) / f.focal * d, d);
        f.cam_to_world.transform_point3(p).to_array()
    };
    let c = world(w / 2.0, h / 2.0, 0.0);
    let corners = [world(0.0, 0.0, depth), world(w, 0.0, depth), world(w, h, depth), world(0.0, h, depth)];
    for k in 0..4 {
        out.push(GpuSegment::new(c, corners[k], 1.5, color));
        out.push(GpuSegment::new(corners[k], corners[(k + 1) % 4], 1.5, color));
    }
}

/// Hovering a point of `scene` in a 3D viewport makes it the query, a click pins it.
pub(super) fn pick(ui: &egui::Ui, response: &egui::Response, rect: egui::Rect, scene: &crate::pair::PairModel, view_proj: &glam::Mat4, style: &crate::render::points::PointStyle) -> Option<ViewCommand> {
    let pos = response.hover_pos()?;
    if response.dragged() || !(response.clicked() || widgets::pointer_moved(ui)) {
        return None;
    }
    let local = [pos.x - rect.min.x, pos.y - rect.min.y];
    let radius = (style.radius_px + 4.0).max(6.0);
    let (view, x, y) = crate::pair::query::pick_3d(scene, view_proj, [rect.width(), rect.height()], local, radius, style)?;
    Some(if response.clicked() { ViewCommand::Pin { view, x, y } } else { ViewCommand::Hover { view, x, y } })
}

/// Draws `points` and `segments` into `rect` through the 3D renderer (`view_id` keeps each
/// viewport's render target apart).
pub(super) fn paint(ui: &egui::Ui, rect: egui::Rect, view_id: u64, view_proj: glam::Mat4, points: Arc<Versioned<Vec<crate::render::points::GpuPoint>>>, style: crate::render::points::PointStyle, segments: Arc<Versioned<Vec<GpuSegment>>>) {
    let ppp = ui.ctx().pixels_per_point();
    let frame = Frame3d {
        view_id,
        size_px: [(rect.width() * ppp).round().max(1.0) as u32, (rect.height() * ppp).round().max(1.0) as u32],
        pixels_per_point: ppp,
        view_proj,
        background: BACKGROUND,
        points,
        style,
        segments,
    };
    ui.painter().add(egui_wgpu::Callback::new_paint_callback(rect, Scene3dCallback(frame)));
}
