//! The image pair side by side with shared zoom/pan. Hovering a pixel makes it the query: a
//! marker there, its correspondence in the other image joined by a line, and the query
//! token's cross-attention (chosen layer and head) as a heatmap over the other image.
//! Optional overlays: confidence, depth, a layer of the dynamic analysis (dynamic or occlusion
//! mask, head σ, ground truth) or an extra mask, with opacity. With compare mode's box tool on,
//! a drag draws the intervention's box (the key tokens a masked model B leaves out) instead.

use egui::{Color32, Sense, Stroke};

use crate::pair::PairModel;
use super::state::compare::MaskBox;
use super::state::{AppState, Overlay};
use super::view::{ViewCommand, ViewLocal};
use super::widgets::{self, CORR_COLOR, QUERY_COLOR};

/// This view's entry in the table of views ([`super::views`]).
pub const VIEW: super::view::ViewKind = super::view::ViewKind { name: "pair", title: "Image pair", uses_analysis: false, sequence: false, show };

pub fn show(ui: &mut egui::Ui, state: &AppState, local: &mut ViewLocal) -> Vec<ViewCommand> {
    let mut out = Vec::new();
    let Some(scene) = state.doc.scene().cloned() else {
        widgets::placeholder(ui, "No images yet.");
        return out;
    };
    let (rect, response) = ui.allocate_exact_size(ui.available_size(), Sense::click_and_drag());
    let (halves, imgs) = widgets::pair_layout(rect, scene.sizes, &state.view2d);
    let view2d = handle_pointer(ui, &response, &scene, state, halves, imgs, &mut out);
    let (halves, imgs) = widgets::pair_layout(rect, scene.sizes, &view2d);
    let ctx = ui.ctx().clone();
    for v in 0..2 {
        let painter = ui.painter_at(halves[v]);
        painter.rect_filled(halves[v], 0.0, Color32::from_gray(20));
        draw_image(&ctx, &painter, local, &scene, v, imgs[v]);
        draw_overlay(&ctx, &painter, state, local, &scene, v, imgs[v]);
        if let Some(b) = state.compare.mask_box.filter(|b| b.view == v) {
            let to_screen = |p: [f32; 2]| egui::pos2(imgs[v].min.x + (p[0] + 0.5) / scene.sizes[v].0 as f32 * imgs[v].width(), imgs[v].min.y + (p[1] + 0.5) / scene.sizes[v].1 as f32 * imgs[v].height());
            painter.rect_stroke(egui::Rect::from_two_pos(to_screen(b.min), to_screen(b.max)), 0.0, Stroke::new(2.0, super::widgets::B_COLOR), egui::StrokeKind::Middle);
        }
    }
    draw_attention(&ctx, ui, state, local, &scene, halves, imgs);
    draw_query(ui, state, &scene, halves, imgs);
    if matches!(state.settings.overlay, Overlay::Confidence | Overlay::Depth) {
        let (range, label) = overlay_range(state, &scene);
        widgets::legend_overlay(&ui.painter_at(rect), rect, state.settings.colormap, range, label);
    }
    out
}

/// Hover → query, click → pin, drag/scroll → shared zoom and pan (returned, to draw with now);
/// the value under the cursor goes to the status line.
pub fn handle_pointer(ui: &egui::Ui, response: &egui::Response, scene: &PairModel, state: &AppState, halves: [egui::Rect; 2], imgs: [egui::Rect; 2], out: &mut Vec<ViewCommand>) -> widgets::View2d {
    let mut view2d = state.view2d;
    if state.compare.box_tool
        && let Some(b) = drag_box(ui, response, scene, halves, imgs)
    {
        out.push(ViewCommand::SetMaskBox(b));
        return view2d;
    }
    let Some(pos) = response.hover_pos() else { return view2d };
    let Some(v) = (0..2).find(|&v| halves[v].contains(pos)) else { return view2d };
    widgets::zoom_pan(ui, response, imgs[v], &mut view2d);
    if view2d != state.view2d {
        out.push(ViewCommand::SetView2d(view2d));
    }
    if response.dragged() {
        return view2d;
    }
    if let Some((x, y)) = widgets::pixel_at(imgs[v], scene.sizes[v], pos) {
        out.extend(ViewCommand::point_at(ui, response, v, x, y));
        let p = scene.point(v, x, y);
        out.push(ViewCommand::Status(format!(
            "image {} ({x}, {y}): depth {}, conf {}, xyz ({:.3}, {:.3}, {:.3})",
            v + 1,
            widgets::fmt_value(p[2]),
            widgets::fmt_value(scene.conf(v, x, y)),
            p[0],
            p[1],
            p[2]
        )));
    }
    view2d
}

/// A drag that started on an image sets the box from where it started to the pointer, in that
/// image's pixels (centres at integers, clamped to the image): the box while it does.
fn drag_box(ui: &egui::Ui, response: &egui::Response, scene: &PairModel, halves: [egui::Rect; 2], imgs: [egui::Rect; 2]) -> Option<MaskBox> {
    if !response.dragged() {
        return None;
    }
    let (Some(origin), Some(pos)) = (ui.input(|i| i.pointer.press_origin()), response.interact_pointer_pos()) else { return None };
    let v = (0..2).find(|&v| halves[v].contains(origin))?;
    let (img, (w, h)) = (imgs[v], scene.sizes[v]);
    let px = |p: egui::Pos2| {
        let x = (p.x - img.min.x) / img.width().max(1.0) * w as f32 - 0.5;
        let y = (p.y - img.min.y) / img.height().max(1.0) * h as f32 - 0.5;
        [x.clamp(-0.5, w as f32 - 0.5), y.clamp(-0.5, h as f32 - 0.5)]
    };
    let (a, b) = (px(origin), px(pos));
    Some(MaskBox { view: v, min: [a[0].min(b[0]), a[1].min(b[1])], max: [a[0].max(b[0]), a[1].max(b[1])] })
}

pub fn draw_image(ctx: &egui::Context, painter: &egui::Painter, local: &mut ViewLocal, scene: &PairModel, v: usize, img: egui::Rect) {
    let key = scene.cloud.generation;
    let tex = local.textures.get(ctx, &format!("rgb{v}"), key, || widgets::rgb_image(&scene.rgb[v], scene.sizes[v]));
    painter.image(tex, img, egui::Rect::from_min_max(egui::pos2(0.0, 0.0), egui::pos2(1.0, 1.0)), Color32::WHITE);
}

fn overlay_range(state: &AppState, scene: &PairModel) -> ((f32, f32), &'static str) {
    match state.settings.overlay {
        Overlay::Depth => (scene.depth_range, "depth"),
        _ => (scene.conf_range, "confidence"),
    }
}

fn draw_overlay(ctx: &egui::Context, painter: &egui::Painter, state: &AppState, local: &mut ViewLocal, scene: &PairModel, v: usize, img: egui::Rect) {
    let s = &state.settings;
    let alpha = (s.overlay_opacity.clamp(0.0, 1.0) * 255.0) as u8;
    if let Overlay::Dynamic(kind) = s.overlay {
        let opacity = s.overlay_opacity.clamp(0.0, 1.0);
        let Some(d) = state.doc.dynamic().filter(|d| d.has_view(kind, v)) else { return };
        let size = scene.sizes[v];
        let tex = local.textures.get(ctx, &format!("overlay{v}"), (d.mask_key(kind), kind, alpha), || {
            widgets::mask_overlay_image(&d.mask_values(kind, v).unwrap_or_default(), size, widgets::mask_color(kind), opacity)
        });
        painter.image(tex, img, egui::Rect::from_min_max(egui::pos2(0.0, 0.0), egui::pos2(1.0, 1.0)), Color32::WHITE);
        return;
    }
    let (values, range) = match s.overlay {
        Overlay::Dynamic(_) => return,
        Overlay::None => return,
        Overlay::Confidence => (None, scene.conf_range),
        Overlay::Depth => (None, scene.depth_range),
        Overlay::Mask(i) => match scene.extras.masks.iter().filter(|m| m.view == v).nth(i) {
            Some(m) if (m.width, m.height) == scene.sizes[v] => (Some(m.data.clone()), (0.0, 1.0)),
            _ => return,
        },
    };
    let (overlay, cmap) = (s.overlay, s.colormap);
    let key = (scene.cloud.generation, overlay, cmap, alpha);
    let tex = local.textures.get(ctx, &format!("overlay{v}"), key, || {
        let data = values.unwrap_or_else(|| if overlay == Overlay::Depth { scene.depth_map(v) } else { scene.conf_map(v) });
        widgets::map_image(&data, scene.sizes[v], cmap, range, alpha)
    });
    painter.image(tex, img, egui::Rect::from_min_max(egui::pos2(0.0, 0.0), egui::pos2(1.0, 1.0)), Color32::WHITE);
}

/// The query token's attention over the other image, for the chosen layer and head.
fn draw_attention(ctx: &egui::Context, ui: &egui::Ui, state: &AppState, local: &mut ViewLocal, scene: &PairModel, halves: [egui::Rect; 2], imgs: [egui::Rect; 2]) {
    let Some(r) = &state.query_result else { return };
    let Some(att) = &r.attention else { return };
    let other = 1 - r.query.view;
    let s = &state.settings;
    let row = att.selected(s.layer).to_vec();
    let key = (scene.cloud.generation, other, att.token, s.layer, s.head, s.colormap, (s.attention_opacity * 255.0) as u8);
    let (grid, cmap, opacity) = (att.key_grid, s.colormap, s.attention_opacity);
    let tex = local.textures.get(ctx, "pair_attention", key, || widgets::heatmap_image(&row, grid, cmap, opacity));
    ui.painter_at(halves[other]).image(tex, imgs[other], egui::Rect::from_min_max(egui::pos2(0.0, 0.0), egui::pos2(1.0, 1.0)), Color32::WHITE);
}

fn draw_query(ui: &egui::Ui, state: &AppState, scene: &PairModel, halves: [egui::Rect; 2], imgs: [egui::Rect; 2]) {
    let Some(r) = &state.query_result else { return };
    let v = r.query.view;
    let q = widgets::screen_of(imgs[v], scene.sizes[v], [r.query.x as f32 + 0.5, r.query.y as f32 + 0.5]);
    let painter = ui.painter();
    if let Some([cx, cy]) = r.corr {
        let c = widgets::screen_of(imgs[1 - v], scene.sizes[1 - v], [cx as f32 + 0.5, cy as f32 + 0.5]);
        if halves[v].contains(q) && halves[1 - v].contains(c) {
            painter.line_segment([q, c], Stroke::new(3.0, Color32::from_black_alpha(160)));
            painter.line_segment([q, c], Stroke::new(1.5, Color32::from_rgb(255, 230, 60)));
        }
        if halves[1 - v].contains(c) {
            widgets::marker(painter, c, CORR_COLOR);
        }
    }
    if halves[v].contains(q) {
        widgets::marker(painter, q, QUERY_COLOR);
    }
}
