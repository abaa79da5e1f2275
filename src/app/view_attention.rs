//! Cross-attention of the query token: the query image with its marker, the other image under
//! the chosen layer's heatmap, and a strip of small maps for every decoder layer and the layer
//! mean (as in the D²USt3R paper's attention figure). Clicking a strip map selects its layer.
//! The direction follows the query: a query in image 1 shows 1→2 (`dec_blocks`), in image 2
//! shows 2→1 (`dec_blocks2`).

use egui::{Color32, Rect, Sense, Stroke, Vec2, pos2, vec2};

use crate::pair::query::{LayerSel, num_layers};
use super::state::AppState;
use super::view::{ViewCommand, ViewLocal};
use super::widgets::View2d;
use super::widgets::{self, QUERY_COLOR};
use crate::prediction::Direction;

const FULL_UV: Rect = Rect { min: pos2(0.0, 0.0), max: pos2(1.0, 1.0) };

/// This view's entry in the table of views ([`super::views`]).
pub const VIEW: super::view::ViewKind = super::view::ViewKind { name: "attention", title: "Cross-attention", uses_analysis: false, sequence: false, show };

pub fn show(ui: &mut egui::Ui, state: &AppState, local: &mut ViewLocal) -> Vec<ViewCommand> {
    let mut out = Vec::new();
    let Some(scene) = state.doc.scene().cloned() else {
        widgets::placeholder(ui, "No reconstruction yet.");
        return out;
    };
    if num_layers(&scene.pred) == 0 {
        let why = if state.doc.sequence().is_some() {
            "This pair of the sequence has no cross-attention: use 'Compute attention of pair' in the side panel (Sequence)."
        } else {
            "This result has no cross-attention (run the network in the app to keep it)."
        };
        widgets::placeholder(ui, why);
        return out;
    }
    let rect = ui.available_rect_before_wrap();
    ui.allocate_rect(rect, Sense::hover());
    let qv = state.query_result.as_ref().map_or(0, |r| r.query.view);
    let title = match &state.query_result {
        Some(r) => {
            let dir = if r.query.view == 0 { Direction::OneToTwo } else { Direction::TwoToOne };
            let token_note = r.attention.as_ref().map_or(String::new(), |a| format!(", token {}", a.token));
            format!("query in image {} ({}, {}){token_note} · {} · {}", r.query.view + 1, r.query.x, r.query.y, dir_label(dir), layer_head_label(state))
        }
        None => "hover a pixel in an image or a point in 3D to see its cross-attention".to_string(),
    };
    ui.painter().text(rect.min, egui::Align2::LEFT_TOP, title, egui::FontId::proportional(13.0), ui.visuals().text_color());
    let lay = layout(rect, scene.sizes, qv, num_layers(&scene.pred));
    let (left, right, qimg, kimg) = (lay.query_area, lay.key_area, lay.query_img, lay.key_img);
    let ctx = ui.ctx().clone();

    let resp = ui.interact(left, ui.scope_id().with("att_query"), Sense::click());
    if let Some(pos) = resp.hover_pos()
        && let Some((x, y)) = widgets::pixel_at(qimg, scene.sizes[qv], pos)
    {
        out.extend(ViewCommand::point_at(ui, &resp, qv, x, y));
    }
    super::view_pair::draw_image(&ctx, &ui.painter_at(left), local, &scene, qv, qimg);
    super::view_pair::draw_image(&ctx, &ui.painter_at(right), local, &scene, 1 - qv, kimg);

    let Some(r) = state.query_result.clone() else { return out };
    let q = widgets::screen_of(qimg, scene.sizes[qv], [r.query.x as f32 + 0.5, r.query.y as f32 + 0.5]);
    widgets::marker(ui.painter(), q, QUERY_COLOR);
    let Some(att) = &r.attention else { return out };
    let s = state.settings.clone();
    // The query token's cell on the query image.
    let c = scene.token_center(qv, att.token);
    let p = scene.patch as f32 / 2.0;
    let cell = Rect::from_min_max(
        widgets::screen_of(qimg, scene.sizes[qv], [c[0] - p, c[1] - p]),
        widgets::screen_of(qimg, scene.sizes[qv], [c[0] + p, c[1] + p]),
    );
    ui.painter().rect_stroke(cell, 0.0, Stroke::new(1.5, QUERY_COLOR), egui::StrokeKind::Outside);

    let heat = |local: &mut ViewLocal, name: &str, sel: LayerSel| {
        let row = att.selected(sel).to_vec();
        let key = (scene.cloud.generation, att.dir, att.token, sel, s.head, s.colormap, (s.attention_opacity * 255.0) as u8);
        local.textures.get(&ctx, name, key, || widgets::heatmap_image(&row, att.key_grid, s.colormap, s.attention_opacity))
    };
    let tex = heat(local, "att_main", s.layer);
    ui.painter_at(right).image(tex, kimg, FULL_UV, Color32::WHITE);
    let resp = ui.interact(right, ui.scope_id().with("att_key"), Sense::hover());
    if let Some(pos) = resp.hover_pos()
        && let Some((x, y)) = widgets::pixel_at(kimg, scene.sizes[1 - qv], pos)
    {
        let t = scene.token_of(1 - qv, x, y);
        let v = att.selected(s.layer).get(t).copied().unwrap_or(0.0);
        out.push(ViewCommand::Status(format!("attention of token {} on image {} token {t}: {}", att.token, 2 - qv, widgets::fmt_value(v))));
    }

    // Strip: every layer, then the mean.
    let n = lay.strip.len();
    for (i, &(area, img)) in lay.strip.iter().enumerate() {
        let sel = if i + 1 == n { LayerSel::Mean } else { LayerSel::Layer(i) };
        let painter = ui.painter_at(area);
        super::view_pair::draw_image(&ctx, &painter, local, &scene, 1 - qv, img);
        let tex = heat(local, &format!("att_strip{i}"), sel);
        painter.image(tex, img, FULL_UV, Color32::WHITE);
        let label = match sel {
            LayerSel::Layer(l) => format!("L{}", l + 1),
            LayerSel::Mean => "mean".to_string(),
        };
        ui.painter().text(pos2(area.center().x, area.max.y + 1.0), egui::Align2::CENTER_TOP, label, egui::FontId::proportional(11.0), ui.visuals().text_color());
        if sel == s.layer {
            ui.painter().rect_stroke(img, 0.0, Stroke::new(2.0, Color32::from_rgb(255, 230, 60)), egui::StrokeKind::Outside);
        }
        if ui.interact(area, ui.scope_id().with(("strip", i)), Sense::click()).clicked() {
            out.push(ViewCommand::SetLayer(sel));
        }
    }
    out
}

/// Where the attention view puts things in `rect`: the query image (left third), the attended
/// image (right), and one strip cell per layer plus the mean (area, fitted image).
pub struct Layout {
    pub query_area: Rect,
    pub key_area: Rect,
    pub query_img: Rect,
    pub key_img: Rect,
    pub strip: Vec<(Rect, Rect)>,
}

pub fn layout(rect: Rect, sizes: [(usize, usize); 2], query_view: usize, layers: usize) -> Layout {
    let strip_h = (rect.height() * 0.28).clamp(40.0, 160.0);
    let header_h = 18.0;
    let top = Rect::from_min_max(rect.min + vec2(0.0, header_h), pos2(rect.max.x, rect.max.y - strip_h - 4.0));
    let strip = Rect::from_min_max(pos2(rect.min.x, rect.max.y - strip_h), rect.max);
    let split = top.min.x + top.width() * 0.36;
    let query_area = Rect::from_min_max(top.min, pos2(split - 4.0, top.max.y));
    let key_area = Rect::from_min_max(pos2(split + 4.0, top.min.y), top.max);
    let fit = View2d::default();
    let n = layers + 1;
    let cell_w = (strip.width() / n as f32).max(8.0);
    let strip = (0..n)
        .map(|i| {
            let area = Rect::from_min_size(pos2(strip.min.x + i as f32 * cell_w, strip.min.y), Vec2::new(cell_w - 3.0, strip.height() - 14.0));
            (area, widgets::image_rect(area, sizes[1 - query_view], &fit))
        })
        .collect();
    Layout {
        query_area,
        key_area,
        query_img: widgets::image_rect(query_area, sizes[query_view], &fit),
        key_img: widgets::image_rect(key_area, sizes[1 - query_view], &fit),
        strip,
    }
}

fn dir_label(dir: Direction) -> &'static str {
    match dir {
        Direction::OneToTwo => "1->2",
        Direction::TwoToOne => "2->1",
    }
}

pub fn layer_head_label(state: &AppState) -> String {
    let l = match state.settings.layer {
        LayerSel::Layer(l) => format!("layer {}", l + 1),
        LayerSel::Mean => "layer mean".to_string(),
    };
    let h = match state.settings.head {
        crate::pair::query::HeadSel::Head(h) => format!("head {}", h + 1),
        crate::pair::query::HeadSel::Mean => "head mean".to_string(),
    };
    format!("{l}, {h}")
}
