//! Per-pixel maps: depth (z in view 1's frame) and confidence of both views, then any extra
//! maps another module added (`Extras::maps`), each with its colour legend and the value under
//! the cursor. Hovering a map moves the query like hovering the image.

use egui::{Color32, Rect, Sense, pos2, vec2};

use crate::pair::PairModel;
use super::state::AppState;
use super::view::{ViewCommand, ViewLocal};
use super::widgets::View2d;
use super::widgets::{self, QUERY_COLOR};
use crate::render::colormap::quantile_range;

struct Tile {
    name: String,
    view: usize,
    range: (f32, f32),
    data: Option<Vec<f32>>,
    kind: &'static str,
}

/// This view's entry in the table of views ([`super::views`]).
pub const VIEW: super::view::ViewKind = super::view::ViewKind { name: "maps", title: "Depth & confidence", uses_analysis: false, sequence: false, show };

pub fn show(ui: &mut egui::Ui, state: &AppState, local: &mut ViewLocal) -> Vec<ViewCommand> {
    let mut out = Vec::new();
    let Some(scene) = state.doc.scene().cloned() else {
        widgets::placeholder(ui, "No reconstruction yet.");
        return out;
    };
    let mut tiles = vec![
        Tile { name: "depth 1".into(), view: 0, range: scene.depth_range, data: None, kind: "depth" },
        Tile { name: "depth 2".into(), view: 1, range: scene.depth_range, data: None, kind: "depth" },
        Tile { name: "confidence 1".into(), view: 0, range: scene.conf_range, data: None, kind: "conf" },
        Tile { name: "confidence 2".into(), view: 1, range: scene.conf_range, data: None, kind: "conf" },
    ];
    for m in scene.extras.maps.iter().filter(|m| (m.width, m.height) == scene.sizes[m.view]) {
        let range = quantile_range(m.data.iter().copied(), 0.02, 0.98).unwrap_or((0.0, 1.0));
        tiles.push(Tile { name: m.name.clone(), view: m.view, range, data: Some(m.data.clone()), kind: "extra" });
    }
    let rect = ui.available_rect_before_wrap();
    ui.allocate_rect(rect, Sense::hover());
    let cols = 2;
    let rows = tiles.len().div_ceil(cols);
    let cell = vec2(rect.width() / cols as f32, rect.height() / rows as f32);
    for (i, t) in tiles.iter().enumerate() {
        let area = Rect::from_min_size(rect.min + vec2((i % cols) as f32 * cell.x, (i / cols) as f32 * cell.y), cell).shrink(3.0);
        tile(ui, state, local, &scene, t, i, area, &mut out);
    }
    out
}

#[allow(clippy::too_many_arguments)]
fn tile(ui: &mut egui::Ui, state: &AppState, local: &mut ViewLocal, scene: &PairModel, t: &Tile, i: usize, area: Rect, out: &mut Vec<ViewCommand>) {
    let title_h = 16.0;
    let legend_h = 26.0;
    let img_area = Rect::from_min_max(area.min + vec2(0.0, title_h), pos2(area.max.x, area.max.y - legend_h));
    let img = widgets::image_rect(img_area, scene.sizes[t.view], &View2d::default());
    let ctx = ui.ctx().clone();
    let cmap = state.settings.colormap;
    let key = (scene.cloud.generation, cmap, i, t.kind);
    let tex = local.textures.get(&ctx, &format!("map{i}"), key, || {
        let data = t.data.clone().unwrap_or_else(|| if t.kind == "depth" { scene.depth_map(t.view) } else { scene.conf_map(t.view) });
        widgets::map_image(&data, scene.sizes[t.view], cmap, t.range, 255)
    });
    let painter = ui.painter_at(area);
    painter.text(area.min, egui::Align2::LEFT_TOP, &t.name, egui::FontId::proportional(12.0), ui.visuals().text_color());
    painter.image(tex, img, Rect::from_min_max(pos2(0.0, 0.0), pos2(1.0, 1.0)), Color32::WHITE);
    let bar = Rect::from_min_max(pos2(area.min.x, area.max.y - legend_h), area.max);
    let mut bar_ui = ui.new_child(egui::UiBuilder::new().max_rect(bar));
    widgets::legend(&mut bar_ui, cmap, t.range, t.kind);

    let resp = ui.interact(img, ui.scope_id().with(("map", i)), Sense::click());
    if let Some(pos) = resp.hover_pos()
        && let Some((x, y)) = widgets::pixel_at(img, scene.sizes[t.view], pos)
    {
        let value = match (&t.data, t.kind) {
            (Some(d), _) => d[y * scene.sizes[t.view].0 + x],
            (None, "depth") => scene.point(t.view, x, y)[2],
            _ => scene.conf(t.view, x, y),
        };
        let text = format!("{} at ({x}, {y}) = {}", t.name, widgets::fmt_value(value));
        painter.text(area.right_top(), egui::Align2::RIGHT_TOP, &text, egui::FontId::proportional(12.0), Color32::from_rgb(255, 230, 60));
        out.push(ViewCommand::Status(text));
        out.extend(ViewCommand::point_at(ui, &resp, t.view, x, y));
    }
    if let Some(r) = &state.query_result
        && r.query.view == t.view
    {
        let q = widgets::screen_of(img, scene.sizes[t.view], [r.query.x as f32 + 0.5, r.query.y as f32 + 0.5]);
        widgets::marker(&painter, q, QUERY_COLOR);
    }
}
