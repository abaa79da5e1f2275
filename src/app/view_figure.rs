//! The figure of the D²USt3R paper's attention comparison, for the current query: one row per
//! model (A, then B in compare mode), the query image with the query first, then the other
//! image under the query token's cross-attention for every decoder layer and the layer mean
//! (the chosen head, or the head mean), each map scaled to its own maximum. A model with fewer
//! layers leaves its last layer columns empty. Clicking a map selects its layer. The view has no
//! controls, so "Export ▸ Figure (PNG)" (and `snapshot --view figure`) write it as it is drawn,
//! at the size the side panel sets.

use egui::{Color32, Rect, Sense, Stroke, pos2, vec2};

use super::widgets::{A_COLOR, B_COLOR};
use crate::compare::model_b::model_name;
use crate::pair::query::{HeadSel, LayerSel, QueryResult};
use super::state::AppState;
use super::view::{ViewCommand, ViewLocal};
use super::widgets::View2d;
use super::widgets::{self, QUERY_COLOR};

/// This view's entry in the table of views ([`super::views`]).
pub const VIEW: super::view::ViewKind = super::view::ViewKind { name: "figure", title: "Attention figure", uses_analysis: false, sequence: false, show };

/// Height of the column titles and of each row's label.
const TITLE_H: f32 = 15.0;

/// Where the figure's cells go: `cells[row][col]` (col 0 = the query image).
pub fn layout(rect: Rect, rows: usize, cols: usize, key_size: (usize, usize)) -> Vec<Vec<Rect>> {
    let aspect = key_size.0.max(1) as f32 / key_size.1.max(1) as f32;
    let gap = 4.0;
    let avail_h = (rect.height() - TITLE_H - 18.0) / rows.max(1) as f32 - TITLE_H - gap;
    let w = ((rect.width() - gap * cols as f32) / cols.max(1) as f32).min(avail_h * aspect).max(4.0);
    let h = w / aspect;
    let total_w = cols as f32 * (w + gap) - gap;
    let total_h = rows as f32 * (h + TITLE_H + gap) + TITLE_H;
    let x0 = rect.min.x + (rect.width() - total_w).max(0.0) / 2.0;
    // Centred below the header line.
    let y0 = rect.min.y + 18.0 + (rect.height() - 18.0 - total_h).max(0.0) / 2.0;
    (0..rows)
        .map(|r| {
            let y = y0 + TITLE_H + r as f32 * (h + TITLE_H + gap) + TITLE_H;
            (0..cols).map(|c| Rect::from_min_size(pos2(x0 + c as f32 * (w + gap), y), vec2(w, h))).collect()
        })
        .collect()
}

pub fn show(ui: &mut egui::Ui, state: &AppState, local: &mut ViewLocal) -> Vec<ViewCommand> {
    let mut out = Vec::new();
    let Some(a) = state.doc.scene().cloned() else {
        widgets::placeholder(ui, "No reconstruction yet.");
        return out;
    };
    let Some(qa) = state.query_result.clone() else {
        widgets::placeholder(ui, "Hover or click a pixel to make the attention figure of its query.");
        return out;
    };
    let mut rows: Vec<(String, Color32, QueryResult, u64)> = vec![(format!("A · {}", model_name(&a)), A_COLOR, qa.clone(), a.cloud.generation)];
    if let (Some(b), Some(qb)) = (state.model_b().cloned(), state.b_query().cloned()) {
        rows.push((format!("B · {}", model_name(&b.scene)), B_COLOR, qb, b.scene.cloud.generation));
    }
    let layers = rows.iter().map(|r| r.2.attention.as_ref().map_or(0, |m| m.layers.len())).max().unwrap_or(0);
    if layers == 0 {
        widgets::placeholder(ui, "This result has no cross-attention (run the network in the app to keep it).");
        return out;
    }
    let rect = ui.available_rect_before_wrap();
    ui.allocate_rect(rect, Sense::hover());
    let (qv, kv) = (qa.query.view, 1 - qa.query.view);
    let text = ui.visuals().text_color();
    let font = egui::FontId::proportional(12.0);
    let head = match state.settings.head {
        HeadSel::Head(h) => format!("head {}", h + 1),
        HeadSel::Mean => "head mean".to_string(),
    };
    let header = format!("cross-attention of the query in image {} ({}, {}) over image {} · {head}", qv + 1, qa.query.x, qa.query.y, kv + 1);
    ui.painter().text(rect.min, egui::Align2::LEFT_TOP, header, font.clone(), text);
    let cols = layers + 2;
    let cells = layout(rect, rows.len(), cols, a.sizes[kv]);
    let ctx = ui.ctx().clone();
    let s = state.settings.clone();
    let painter = ui.painter_at(rect);
    for (c, r0) in cells[0].iter().enumerate() {
        let title = match c {
            0 => "query".to_string(),
            c if c == cols - 1 => "mean".to_string(),
            c => format!("layer {c}"),
        };
        painter.text(pos2(r0.center().x, r0.min.y - TITLE_H - 1.0), egui::Align2::CENTER_BOTTOM, title, font.clone(), text);
    }
    for (r, (label, color, q, generation)) in rows.iter().enumerate() {
        let row = &cells[r];
        painter.text(row[0].min - vec2(0.0, 2.0), egui::Align2::LEFT_BOTTOM, label, font.clone(), *color);
        // The query image: the same pixels for both models (the comparison's rule).
        let qimg = widgets::image_rect(row[0], a.sizes[qv], &View2d::default());
        super::view_pair::draw_image(&ctx, &painter, local, &a, qv, qimg);
        widgets::marker(&painter, widgets::screen_of(qimg, a.sizes[qv], [q.query.x as f32 + 0.5, q.query.y as f32 + 0.5]), QUERY_COLOR);
        let Some(att) = &q.attention else { continue };
        for (c, &cell) in row.iter().enumerate().skip(1) {
            let sel = if c == cols - 1 { LayerSel::Mean } else { LayerSel::Layer(c - 1) };
            if matches!(sel, LayerSel::Layer(l) if l >= att.layers.len()) {
                continue;
            }
            let img = widgets::image_rect(cell, a.sizes[kv], &View2d::default());
            super::view_pair::draw_image(&ctx, &painter, local, &a, kv, img);
            let values = att.selected(sel).to_vec();
            let grid = att.key_grid;
            let key = (*generation, att.token, att.dir, sel, s.head, s.colormap, (s.attention_opacity * 255.0) as u8);
            let tex = local.textures.get(&ctx, &format!("figure{r}_{c}"), key, || widgets::heatmap_image(&values, grid, s.colormap, s.attention_opacity));
            painter.image(tex, img, Rect::from_min_max(pos2(0.0, 0.0), pos2(1.0, 1.0)), Color32::WHITE);
            if sel == s.layer {
                painter.rect_stroke(img, 0.0, Stroke::new(2.0, Color32::from_rgb(255, 230, 60)), egui::StrokeKind::Outside);
            }
            if ui.interact(img, ui.scope_id().with(("figure", r, c)), Sense::click()).clicked() {
                out.push(ViewCommand::SetLayer(sel));
            }
        }
    }
    out
}
