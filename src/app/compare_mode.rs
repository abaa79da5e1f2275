//! Compare mode: any view for model A over the same view for model B, with one query, one 3D
//! camera, one zoom and one layer/head choice.
//!
//! How it works: the 2D views are drawn twice by their own code, A in the top half and B in the
//! bottom half, B's half inside [`AppState::with_b`] (B's document, query result,
//! correspondences and attention maps swapped in; everything the user sets stays shared), each
//! half in its own id scope and so with its own view memory (textures,
//! [`super::view::ViewLocal`]); B's half's commands are applied while B is swapped in.
//! Hovering or clicking either half moves the one query, so both halves follow it. The 3D view instead shows both clouds in A's frame — B's mapped by the similarity
//! fitted on confident points ([`crate::compare::model_b::ModelB`]) — either beside each other (two
//! viewports, one camera; the query picks in A's) or overlaid in one viewport, A in
//! [`A_COLOR`] and B in [`B_COLOR`]. B's viewport and the overlay are drawn like views: from
//! `&AppState` and the cloud this layer brought in step for them (B's mask at τ and t, the
//! overlay's two colours), returning what the user did — the camera moved, the query picked —
//! as [`ViewCommand`]s that this layer applies right after. The comparison views (differences,
//! figure, diagnostics) draw both models themselves and are not wrapped.

use egui::{Color32, Rect, Sense, UiBuilder, pos2, vec2};

use super::state::compare::Layout3d;
use super::widgets::{A_COLOR, B_COLOR};
use crate::compare::model_b::model_name;
use super::state::AppState;
use super::view::{ViewCommand, ViewKind};
use super::widgets::{self, CORR_COLOR, QUERY_COLOR};
use crate::render::camera::project;
use crate::render::points::ColorMode;
use crate::render::scene3d::Versioned;

type Cloud = std::sync::Arc<Versioned<Vec<crate::render::points::GpuPoint>>>;

/// Height of the label above each model's half.
const LABEL_H: f32 = 16.0;

/// Whether `view` is drawn for A and B (compare mode is on, and it is not a comparison view).
pub fn wraps(state: &AppState, view: ViewKind) -> bool {
    let own = [super::view_compare::VIEW.name, super::view_figure::VIEW.name, super::view_attn_stats::VIEW.name];
    state.compare_active() && !own.contains(&view.name)
}

/// "A · name" and "B · name" of the result on show.
pub fn labels(state: &AppState) -> [String; 2] {
    let a = state.doc.scene().map_or_else(String::new, |s| model_name(s));
    let b = state.model_b().map_or_else(String::new, |b| model_name(&b.scene));
    [format!("A · {a}"), format!("B · {b}")]
}

pub fn show(ui: &mut egui::Ui, state: &mut AppState, view: ViewKind) {
    if view.name == super::view_3d::VIEW.name {
        show_3d(ui, state);
        return;
    }
    let rect = ui.available_rect_before_wrap();
    ui.allocate_rect(rect, Sense::hover());
    let half = (rect.height() - 4.0) / 2.0;
    let labels = labels(state);
    for (i, color) in [A_COLOR, B_COLOR].into_iter().enumerate() {
        let area = Rect::from_min_size(pos2(rect.min.x, rect.min.y + i as f32 * (half + 4.0)), vec2(rect.width(), half));
        widgets::model_label(ui, area, color, &labels[i]);
        let body = Rect::from_min_max(area.min + vec2(0.0, LABEL_H + 2.0), area.max);
        ui.scope_builder(UiBuilder::new().max_rect(body).id_salt(("compare_half", i)), |ui| {
            if i == 0 {
                view.draw(ui, state);
            } else {
                state.with_b(|s| {
                    s.refresh_matches();
                    s.apply_arrived();
                    view.draw(ui, s)
                });
            }
        });
    }
    // A query moved in B's half leaves A's result behind (and the other way round).
    state.update_queries();
}

fn show_3d(ui: &mut egui::Ui, state: &mut AppState) {
    let rect = ui.available_rect_before_wrap();
    ui.allocate_rect(rect, Sense::hover());
    let labels = labels(state);
    match state.settings.compare.layout_3d {
        Layout3d::Beside => {
            let w = (rect.width() - 4.0) / 2.0;
            for (i, color) in [A_COLOR, B_COLOR].into_iter().enumerate() {
                let area = Rect::from_min_size(pos2(rect.min.x + i as f32 * (w + 4.0), rect.min.y), vec2(w, rect.height()));
                let body = Rect::from_min_max(area.min + vec2(0.0, LABEL_H + 2.0), area.max);
                ui.scope_builder(UiBuilder::new().max_rect(body).id_salt(("compare_3d", i)), |ui| {
                    if i == 0 {
                        super::view_3d::VIEW.draw(ui, state);
                    } else {
                        let points = state.b_cloud_3d();
                        let commands = b_viewport(ui, state, points);
                        super::view::apply(ui.ctx(), state, commands);
                    }
                });
                widgets::model_label(ui, area, color, &labels[i]);
            }
        }
        Layout3d::Overlay => {
            let body = Rect::from_min_max(rect.min + vec2(0.0, LABEL_H + 2.0), rect.max);
            ui.scope_builder(UiBuilder::new().max_rect(body).id_salt("compare_3d_overlay"), |ui| {
                let points = state.overlay_cloud();
                let commands = overlay_viewport(ui, state, points);
                super::view::apply(ui.ctx(), state, commands);
            });
            let x = rect.min.x + rect.width() / 2.0;
            widgets::model_label(ui, Rect::from_min_max(rect.min, pos2(x, rect.min.y + LABEL_H)), A_COLOR, &labels[0]);
            widgets::model_label(ui, Rect::from_min_max(pos2(x, rect.min.y), pos2(rect.max.x, rect.min.y + LABEL_H)), B_COLOR, &labels[1]);
        }
    }
    state.update_queries();
}

/// Markers of a query point and its correspondence (3D positions) on a viewport.
fn markers(painter: &egui::Painter, rect: Rect, view_proj: &glam::Mat4, points: [Option<[f32; 3]>; 2], colors: [Color32; 2]) {
    let size = [rect.width(), rect.height()];
    for (p, c) in points.into_iter().zip(colors) {
        if let Some(p) = p
            && let Some((s, _)) = project(view_proj, glam::Vec3::from(p), size)
        {
            widgets::marker(painter, rect.min + vec2(s[0], s[1]), c);
        }
    }
}

/// The shared camera as `response` moved it, and the command that says so when it moved.
fn orbit(ui: &egui::Ui, response: &egui::Response, rect: Rect, state: &AppState, bounds: crate::render::camera::Bounds, out: &mut Vec<ViewCommand>) -> crate::render::camera::OrbitCamera {
    let mut camera = state.camera;
    super::view_3d::orbit_input(ui, response, rect, &mut camera, bounds);
    if camera != state.camera {
        out.push(ViewCommand::SetCamera(camera));
    }
    camera
}

/// B's cloud in A's frame (`points`: B's [`AppState::b_cloud_3d`]), seen by the shared camera,
/// with B's cameras and query markers.
fn b_viewport(ui: &mut egui::Ui, state: &AppState, points: Option<Cloud>) -> Vec<ViewCommand> {
    let mut out = Vec::new();
    let (Some(a), Some(b)) = (state.doc.scene().cloned(), state.model_b().cloned()) else { return out };
    let (rect, response) = ui.allocate_exact_size(ui.available_size(), Sense::click_and_drag());
    let camera = orbit(ui, &response, rect, state, a.bounds, &mut out);
    let view_proj = camera.view_proj(rect.width() / rect.height().max(1.0));
    let mut style = state.point_style();
    if response.dragged() {
        style.stride = (b.aligned.data.len() / super::view_3d::MOVING_POINTS).max(1) as u32;
    }
    let mut segments = Vec::new();
    if state.settings.show_frusta
        && let (Some(d), Ok(fit)) = (state.b_dynamic(), &b.fit)
    {
        let s = glam::DMat4::from_cols_slice(fit.sim.matrix().as_slice()).as_mat4();
        for f in &d.result.frusta {
            let f = crate::pair::Frustum { cam_to_world: s * f.cam_to_world, ..*f };
            super::view_3d::frustum_segments(&f, a.bounds.radius * 0.25 / fit.sim.scale as f32, &mut segments);
        }
    }
    let points = points.unwrap_or_else(|| b.aligned.clone());
    // The segments are rebuilt each frame: a handful of lines.
    super::view_3d::paint(ui, rect, ui.scope_id().with("b_viewport").value(), view_proj, points, style, Versioned::new(segments));
    if let Some(r) = state.b_query() {
        let (q, other) = (r.query, 1 - r.query.view);
        let corr = r.corr.map(|[x, y]| b.aligned_point(other, x, y));
        markers(&ui.painter_at(rect), rect, &view_proj, [Some(b.aligned_point(q.view, q.x, q.y)), corr], [QUERY_COLOR, CORR_COLOR]);
    }
    if let Err(e) = &b.fit {
        ui.painter_at(rect).text(rect.left_bottom() + vec2(8.0, -8.0), egui::Align2::LEFT_BOTTOM, format!("not aligned to A: {e}"), egui::FontId::proportional(11.0), Color32::from_gray(220));
    }
    out
}

/// Both clouds in one viewport (`points`: [`AppState::overlay_cloud`]), each in its model's
/// colour; hovering picks A's points (the query's markers follow in the pass egui redraws).
fn overlay_viewport(ui: &mut egui::Ui, state: &AppState, points: Option<Cloud>) -> Vec<ViewCommand> {
    let mut out = Vec::new();
    let (Some(a), Some(b)) = (state.doc.scene().cloned(), state.model_b().cloned()) else { return out };
    let Some(points) = points else { return out };
    let (rect, response) = ui.allocate_exact_size(ui.available_size(), Sense::click_and_drag());
    let camera = orbit(ui, &response, rect, state, a.bounds, &mut out);
    let view_proj = camera.view_proj(rect.width() / rect.height().max(1.0));
    let mut style = state.point_style();
    style.color_mode = ColorMode::Rgb;
    if response.dragged() {
        style.stride = (points.data.len() / super::view_3d::MOVING_POINTS).max(1) as u32;
    }
    out.extend(super::view_3d::pick(ui, &response, rect, &a, &view_proj, &style));
    super::view_3d::paint(ui, rect, ui.scope_id().with("overlay_viewport").value(), view_proj, points, style, Versioned::new(Vec::new()));
    let painter = ui.painter_at(rect);
    if let Some(r) = &state.query_result {
        let corr = r.corr.map(|[x, y]| a.point(1 - r.query.view, x, y));
        markers(&painter, rect, &view_proj, [Some(r.point), corr], [A_COLOR, A_COLOR]);
    }
    if let Some(r) = state.b_query() {
        let (q, other) = (r.query, 1 - r.query.view);
        let corr = r.corr.map(|[x, y]| b.aligned_point(other, x, y));
        markers(&painter, rect, &view_proj, [Some(b.aligned_point(q.view, q.x, q.y)), corr], [B_COLOR, B_COLOR]);
    }
    out
}
