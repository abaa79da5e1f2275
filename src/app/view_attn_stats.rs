//! Attention diagnostics ([`crate::compare::attn_stats`]) as layers × heads heat maps: for each
//! model (A, then B in compare mode) the fraction of query tokens whose attention argmax lands
//! within `r` pixels of the true correspondence (left) and the mean attention entropy (right,
//! scaled to `ln N_keys`, a uniform row), with the head mean as the last column and the layer
//! mean as the last row. Queries are in the query's image (image 1 without a query); the true
//! correspondences come from the pair's ground-truth flow (a synthetic pair). Clicking a cell
//! selects that layer and head for every attention view; the selected cell is outlined.

use egui::{Color32, Rect, Sense, Stroke, pos2, vec2};

use super::state::compare::StatsStatus;
use super::widgets::{A_COLOR, B_COLOR};
use crate::compare::model_b::model_name;
use crate::pair::query::{HeadSel, LayerSel, direction_of};
use super::state::AppState;
use super::view::{Derive, ViewCommand, ViewLocal};
use super::widgets;
use crate::compare::attn_stats::AttnStats;

/// This view's entry in the table of views ([`super::views`]).
pub const VIEW: super::view::ViewKind = super::view::ViewKind { name: "attn-stats", title: "Attention diagnostics", uses_analysis: true, sequence: false, show };

const HEADER_H: f32 = 18.0;
/// Room above a model's grids for its name, the grid titles and the head labels.
const ABOVE: f32 = 44.0;
/// Room for the layer labels left of a grid.
const AXIS: f32 = 34.0;

/// A radius in pixels as people write it.
fn px(r: f32) -> String {
    if r.fract() == 0.0 { format!("{r:.0}") } else { format!("{r:.1}") }
}

/// The two grids (hit rate, entropy) of each of `models` models in `rect`, cells only.
pub fn grids(rect: Rect, models: usize, layers: usize, heads: usize) -> Vec<[Rect; 2]> {
    let (rows, cols) = ((layers + 1) as f32, (heads + 1) as f32);
    let block_h = (rect.height() - HEADER_H) / models.max(1) as f32;
    let cell = ((rect.width() / 2.0 - AXIS - 12.0) / cols).min((block_h - ABOVE - 6.0) / rows).max(3.0);
    (0..models)
        .map(|m| {
            let top = rect.min.y + HEADER_H + m as f32 * block_h + ABOVE;
            std::array::from_fn(|k| Rect::from_min_size(pos2(rect.min.x + k as f32 * rect.width() / 2.0 + AXIS, top), vec2(cols * cell, rows * cell)))
        })
        .collect()
}

/// The cell of `layer` (`None` = mean) and `head` (`None` = mean) in a grid.
pub fn cell_rect(grid: Rect, layers: usize, heads: usize, layer: Option<usize>, head: Option<usize>) -> Rect {
    let (w, h) = (grid.width() / (heads + 1) as f32, grid.height() / (layers + 1) as f32);
    let (l, c) = (layer.unwrap_or(layers), head.unwrap_or(heads));
    Rect::from_min_size(pos2(grid.min.x + c as f32 * w, grid.min.y + l as f32 * h), vec2(w, h))
}

pub fn show(ui: &mut egui::Ui, state: &AppState, _local: &mut ViewLocal) -> Vec<ViewCommand> {
    let mut out = Vec::new();
    let Some(a) = state.doc.scene().cloned() else {
        widgets::placeholder(ui, "No reconstruction yet.");
        return out;
    };
    let qv = state.query.map_or(0, |q| q.view);
    let dir = direction_of(qv);
    let mut models = vec![(format!("A · {}", model_name(&a)), A_COLOR, state.attention_stats(0, dir))];
    if let Some(b) = state.model_b().cloned() {
        models.push((format!("B · {}", model_name(&b.scene)), B_COLOR, state.attention_stats(1, dir)));
    }
    for (model, m) in models.iter().enumerate() {
        if matches!(m.2, StatsStatus::Computing) {
            out.push(ViewCommand::Derive(Derive::AttentionStats { model, dir }));
        }
    }
    let rect = ui.available_rect_before_wrap();
    ui.allocate_rect(rect, Sense::hover());
    let text = ui.visuals().text_color();
    let ready: Vec<&AttnStats> = models.iter().filter_map(|m| if let StatsStatus::Ready(s) = &m.2 { Some(&**s) } else { None }).collect();
    let header = match ready.first() {
        Some(s) => format!(
            "queries in image {}, attention over image {} · hit: the argmax token within {} px of the true match · {} queries",
            qv + 1,
            2 - qv,
            px(s.radius_px),
            s.queries
        ),
        None => format!("attention diagnostics of queries in image {}", qv + 1),
    };
    ui.painter().text(rect.min, egui::Align2::LEFT_TOP, header, egui::FontId::proportional(12.0), text);
    // Every model's grid has the layout of the largest (its cells line up).
    let (layers, heads) = ready.iter().fold((1, 1), |(l, h), s| (l.max(s.layers), h.max(s.heads)));
    let areas = grids(rect, models.len(), layers, heads);
    for (m, (label, color, status)) in models.iter().enumerate() {
        let [g0, _] = areas[m];
        ui.painter().text(pos2(rect.min.x, g0.min.y - ABOVE), egui::Align2::LEFT_TOP, label, egui::FontId::proportional(12.0), *color);
        match status {
            StatsStatus::Ready(s) => {
                let cmap = state.settings.colormap;
                for (k, grid) in areas[m].into_iter().enumerate() {
                    let grid = Rect::from_min_size(grid.min, vec2(grid.width() * (s.heads + 1) as f32 / (heads + 1) as f32, grid.height() * (s.layers + 1) as f32 / (layers + 1) as f32));
                    // This grid's half of the view, below the model's name.
                    let x = |k: usize| rect.min.x + k as f32 * rect.width() / 2.0;
                    let column = Rect::from_min_max(pos2(x(k), grid.min.y - ABOVE + 16.0), pos2(x(k + 1) - 4.0, grid.max.y + 2.0));
                    out.extend(HeatGrid { stats: s, grid, column, kind: k, model: m, label }.show(ui, state, cmap));
                }
            }
            StatsStatus::Computing => {
                ui.painter().text(g0.min, egui::Align2::LEFT_TOP, "computing…", egui::FontId::proportional(12.0), text);
            }
            StatsStatus::Unavailable(why) => {
                ui.painter().text(g0.min, egui::Align2::LEFT_TOP, format!("no diagnostics: {why}"), egui::FontId::proportional(12.0), text);
            }
        }
    }
    out
}

/// One heat map of a model's diagnostics.
#[derive(Clone, Copy)]
struct HeatGrid<'a> {
    stats: &'a AttnStats,
    /// The cells.
    grid: Rect,
    /// What it may draw in (labels included).
    column: Rect,
    /// 0 = hit rate, 1 = entropy.
    kind: usize,
    model: usize,
    label: &'a str,
}

impl HeatGrid<'_> {
    /// Draw it; hovering a cell says its values, a click picks its layer and head.
    fn show(&self, ui: &mut egui::Ui, state: &AppState, cmap: crate::render::colormap::Colormap) -> Vec<ViewCommand> {
        let mut out = Vec::new();
        let HeatGrid { stats: s, grid, column, kind, model, label } = *self;
        let painter = ui.painter_at(column);
        let text = ui.visuals().text_color();
        let small = egui::FontId::proportional(10.0);
        let title = if kind == 0 { format!("hits, %: argmax within {} px of the truth", px(s.radius_px)) } else { format!("entropy, nats (uniform: {:.2})", s.max_entropy()) };
        painter.text(pos2(grid.min.x, grid.min.y - 14.0), egui::Align2::LEFT_BOTTOM, title, egui::FontId::proportional(11.0), text);
        let selected = (
            match state.settings.layer {
                LayerSel::Layer(l) => Some(l),
                LayerSel::Mean => None,
            },
            match state.settings.head {
                HeadSel::Head(h) => Some(h),
                HeadSel::Mean => None,
            },
        );
        let name = |i: usize, n: usize, p: &str| if i == n { "mean".to_string() } else { format!("{p}{}", i + 1) };
        for l in 0..=s.layers {
            let r = cell_rect(grid, s.layers, s.heads, Some(l), Some(0));
            painter.text(pos2(grid.min.x - 3.0, r.center().y), egui::Align2::RIGHT_CENTER, name(l, s.layers, "L"), small.clone(), text);
        }
        for h in 0..=s.heads {
            let r = cell_rect(grid, s.layers, s.heads, Some(0), Some(h));
            painter.text(pos2(r.center().x, grid.min.y - 1.0), egui::Align2::CENTER_BOTTOM, name(h, s.heads, "h"), small.clone(), text);
        }
        let values = if kind == 0 { &s.hit_rate } else { &s.entropy };
        let scale = if kind == 0 { 1.0 } else { s.max_entropy().max(f32::MIN_POSITIVE) };
        for l in 0..=s.layers {
            for h in 0..=s.heads {
                let (lo, ho) = ((l < s.layers).then_some(l), (h < s.heads).then_some(h));
                let v = values[s.index(lo, ho)];
                let r = cell_rect(grid, s.layers, s.heads, lo, ho);
                let [cr, cg, cb] = cmap.map(v / scale);
                painter.rect_filled(r.shrink(0.5), 0.0, Color32::from_rgb(cr, cg, cb));
                if r.width() >= 22.0 && r.height() >= 12.0 {
                    let t = if kind == 0 { format!("{:.0}", v * 100.0) } else { format!("{v:.1}") };
                    let ink = if (cr as u32 + cg as u32 + cb as u32) > 380 { Color32::BLACK } else { Color32::WHITE };
                    painter.text(r.center(), egui::Align2::CENTER_CENTER, t, small.clone(), ink);
                }
                if (lo, ho) == selected {
                    painter.rect_stroke(r, 0.0, Stroke::new(2.0, Color32::from_rgb(255, 230, 60)), egui::StrokeKind::Inside);
                }
                let resp = ui.interact(r, ui.scope_id().with(("attn_stats", model, kind, l, h)), Sense::click());
                if resp.hovered() {
                    let i = s.index(lo, ho);
                    out.push(ViewCommand::Status(format!(
                        "{label} · {}, {}: {:.0}% of {} queries within {} px · entropy {:.2} nats · click: show it in the attention views",
                        lo.map_or("layer mean".into(), |l| format!("layer {}", l + 1)),
                        ho.map_or("head mean".into(), |h| format!("head {}", h + 1)),
                        s.hit_rate[i] * 100.0,
                        s.queries,
                        px(s.radius_px),
                        s.entropy[i]
                    )));
                }
                if resp.clicked() {
                    out.push(ViewCommand::SetLayer(lo.map_or(LayerSel::Mean, LayerSel::Layer)));
                    out.push(ViewCommand::SetHead(ho.map_or(HeadSel::Mean, HeadSel::Head)));
                }
            }
        }
        out
    }
}
