//! Dynamic and occlusion masks of both views (D²USt3R §4.1), one row per view: the image under
//! the masks (dynamic red, occluded blue, unmatched violet, at the mask opacity), the derived
//! dynamic mask at τ, the occlusion mask at t, the unmatched pixels (no counterpart in the other
//! view, left out of the dynamic mask; found with one order too), σ(logit) of a dynamic-mask head when the checkpoint has one, and the
//! ground-truth masks when the pair has them. The masks follow the τ and t sliders (thresholds
//! only). With one order, view 1's dynamic mask and both occlusion masks need the reverse run and
//! say so. Hovering a tile shows the errors the thresholds apply to and moves the query.

use egui::{Color32, Rect, Sense, pos2, vec2};

use crate::dynamic::pair_analysis::{DynamicState, MaskKind};
use super::widgets::{DYNAMIC_COLOR, OCCLUSION_COLOR, UNMATCHED_COLOR};
use crate::pair::PairModel;
use super::state::AppState;
use super::view::{ViewCommand, ViewLocal};
use super::widgets::View2d;
use super::widgets::{self, QUERY_COLOR};

/// What a column of the view shows.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Column {
    /// The image with the derived dynamic and occlusion masks over it.
    Overlay,
    Mask(MaskKind),
}

/// The columns for an analysis: overlay, dynamic, occlusion, unmatched, then the head and the
/// ground truth when there are.
pub fn columns(d: &DynamicState) -> Vec<Column> {
    let mut out = vec![Column::Overlay, Column::Mask(MaskKind::Dynamic), Column::Mask(MaskKind::Occlusion), Column::Mask(MaskKind::Unmatched)];
    for k in [MaskKind::HeadProb, MaskKind::GtDynamic, MaskKind::GtOcclusion] {
        if d.has(k) {
            out.push(Column::Mask(k));
        }
    }
    out
}

/// Height of the header line (settings and legend).
pub const HEADER_H: f32 = 18.0;
const TITLE_H: f32 = 15.0;

/// One tile: its area and the fitted image in it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Cell {
    pub area: Rect,
    pub img: Rect,
}

/// Tiles of `ncols` columns × the two views (`[column][view]`) in `rect`.
pub fn layout(rect: Rect, sizes: [(usize, usize); 2], ncols: usize) -> Vec<[Cell; 2]> {
    let body = Rect::from_min_max(rect.min + vec2(0.0, HEADER_H), rect.max);
    let cell = vec2(body.width() / ncols.max(1) as f32, body.height() / 2.0);
    (0..ncols)
        .map(|c| {
            std::array::from_fn(|v| {
                let area = Rect::from_min_size(body.min + vec2(c as f32 * cell.x, v as f32 * cell.y), cell).shrink(2.0);
                let img_area = Rect::from_min_max(area.min + vec2(0.0, TITLE_H), area.max);
                Cell { area, img: widgets::image_rect(img_area, sizes[v], &View2d::default()) }
            })
        })
        .collect()
}

/// This view's entry in the table of views ([`super::views`]).
pub const VIEW: super::view::ViewKind = super::view::ViewKind { name: "dynamic", title: "Dynamic & occlusion masks", uses_analysis: true, sequence: false, show };

pub fn show(ui: &mut egui::Ui, state: &AppState, local: &mut ViewLocal) -> Vec<ViewCommand> {
    let mut out = Vec::new();
    let Some(scene) = state.doc.scene().cloned() else {
        widgets::placeholder(ui, "No reconstruction yet.");
        return out;
    };
    let Some(d) = state.doc.dynamic() else {
        let note = state.doc.dynamic_note().map(str::to_string).unwrap_or_else(|| "The dynamic analysis is off (side panel, \"Dynamic scene\").".into());
        widgets::placeholder(ui, &note);
        return out;
    };
    let cols = columns(d);
    let header = format!(
        "τ {:.2} px · t {:.2} px · {}",
        d.masks.tau,
        d.masks.t,
        if d.result.both_orders { "both orders" } else { "one order: view-1 masks and occlusion need the reverse run" }
    );
    let rect = ui.available_rect_before_wrap();
    ui.allocate_rect(rect, Sense::hover());
    let painter = ui.painter_at(rect);
    let text = ui.visuals().text_color();
    let mut x = rect.min.x;
    x = widgets::swatch(&painter, pos2(x, rect.min.y), DYNAMIC_COLOR, "dynamic", text);
    x = widgets::swatch(&painter, pos2(x, rect.min.y), OCCLUSION_COLOR, "occluded", text);
    x = widgets::swatch(&painter, pos2(x, rect.min.y), UNMATCHED_COLOR, "unmatched", text);
    painter.text(pos2(x, rect.min.y), egui::Align2::LEFT_TOP, header, egui::FontId::proportional(12.0), text);

    let cells = layout(rect, scene.sizes, cols.len());
    for (c, (col, column)) in cols.iter().zip(&cells).enumerate() {
        for (v, cell) in column.iter().enumerate() {
            tile(ui, state, local, &scene, *col, v, *cell, c, &mut out);
        }
    }
    out
}

fn title(d: &DynamicState, col: Column, v: usize) -> String {
    let n = (v + 1).to_string();
    let count = |m: Option<&crate::dynamic::map::Mask>| m.map_or(String::new(), |m| format!(": {} px", m.count()));
    match col {
        Column::Overlay => format!("image {n} + masks"),
        Column::Mask(MaskKind::Dynamic) => format!("dynamic {n}{}", count(d.dynamic(v))),
        Column::Mask(MaskKind::Occlusion) => format!("occluded {n}{}", count(d.occlusion(v))),
        Column::Mask(MaskKind::Unmatched) => format!("unmatched {n}{}", count(d.unmatched(v))),
        Column::Mask(MaskKind::HeadProb) => format!("σ(dynamic head) {n}"),
        Column::Mask(MaskKind::GtDynamic) => {
            let iou = d.comparison.and_then(|c| c.dynamic_iou[v]).map_or(String::new(), |i| format!(" · IoU {i:.3}"));
            format!("true dynamic {n}{iou}")
        }
        Column::Mask(MaskKind::GtOcclusion) => {
            let iou = d.comparison.and_then(|c| c.occlusion_iou[v]).map_or(String::new(), |i| format!(" · IoU {i:.3}"));
            format!("true occluded {n}{iou}")
        }
    }
}

const FULL_UV: Rect = Rect { min: pos2(0.0, 0.0), max: pos2(1.0, 1.0) };

#[allow(clippy::too_many_arguments)]
fn tile(ui: &mut egui::Ui, state: &AppState, local: &mut ViewLocal, scene: &PairModel, col: Column, v: usize, cell: Cell, c: usize, out: &mut Vec<ViewCommand>) {
    let ctx = ui.ctx().clone();
    let painter = ui.painter_at(cell.area);
    if col == Column::Overlay {
        super::view_pair::draw_image(&ctx, &painter, local, scene, v, cell.img);
    }
    let Some(d) = state.doc.dynamic() else { return };
    let text = ui.visuals().text_color();
    painter.text(cell.area.min, egui::Align2::LEFT_TOP, title(d, col, v), egui::FontId::proportional(11.0), text);
    let size = scene.sizes[v];
    let opacity = state.settings.mask_opacity.clamp(0.0, 1.0);
    match col {
        Column::Overlay => {
            for kind in [MaskKind::Unmatched, MaskKind::Dynamic, MaskKind::Occlusion].into_iter().filter(|&k| d.has_view(k, v)) {
                let key = (d.mask_key(kind), opacity.to_bits());
                let tex = local.textures.get(&ctx, &format!("dyn_overlay_{v}_{kind:?}"), key, || {
                    widgets::mask_overlay_image(&d.mask_values(kind, v).unwrap_or_default(), size, widgets::mask_color(kind), opacity)
                });
                painter.image(tex, cell.img, FULL_UV, Color32::WHITE);
            }
        }
        Column::Mask(kind) => {
            if d.has_view(kind, v) {
                let tex = local.textures.get(&ctx, &format!("dyn_tile_{c}_{v}"), (d.mask_key(kind), kind), || {
                    widgets::mask_tile_image(&d.mask_values(kind, v).unwrap_or_default(), size, widgets::mask_color(kind))
                });
                painter.image(tex, cell.img, FULL_UV, Color32::WHITE);
            } else {
                let why = match kind {
                    MaskKind::HeadProb => "no head output for this view",
                    _ => NEEDS_REVERSE,
                };
                empty_tile(&painter, cell.img, why);
            }
        },
    }
    hover(ui, state, scene, v, cell, c, out);
    query_marker(ui, state, cell, size, v);
}

/// What a tile without data for its view says when that data needs the swapped run.
pub const NEEDS_REVERSE: &str = "needs the reverse run\n(both orders)";

/// A tile with nothing to show: the mask background and why.
pub fn empty_tile(painter: &egui::Painter, img: Rect, why: &str) {
    painter.rect_filled(img, 0.0, widgets::MASK_BACKGROUND);
    painter.text(img.center(), egui::Align2::CENTER_CENTER, why, egui::FontId::proportional(11.0), Color32::from_gray(170));
}

/// The query's marker on a tile of view `v`, when the query is in that view.
pub fn query_marker(ui: &egui::Ui, state: &AppState, cell: Cell, size: (usize, usize), v: usize) {
    if let Some(r) = &state.query_result
        && r.query.view == v
    {
        let q = widgets::screen_of(cell.img, size, [r.query.x as f32 + 0.5, r.query.y as f32 + 0.5]);
        widgets::marker(&ui.painter_at(cell.area), q, QUERY_COLOR);
    }
}

/// The pixel of view `v` under the pointer on a tile (`id` tells the tiles apart), made the
/// query as in the other 2D views: hovering moves it, a click pins it.
pub fn pointed_pixel(ui: &egui::Ui, cell: Cell, size: (usize, usize), v: usize, id: impl std::hash::Hash + std::fmt::Debug, out: &mut Vec<ViewCommand>) -> Option<(usize, usize)> {
    let resp = ui.interact(cell.img, ui.scope_id().with(id), Sense::click());
    let (x, y) = widgets::pixel_at(cell.img, size, resp.hover_pos()?)?;
    out.extend(ViewCommand::point_at(ui, &resp, v, x, y));
    Some((x, y))
}

/// The value under the cursor (the errors the thresholds apply to) and the query.
fn hover(ui: &egui::Ui, state: &AppState, scene: &PairModel, v: usize, cell: Cell, c: usize, out: &mut Vec<ViewCommand>) {
    let Some((x, y)) = pointed_pixel(ui, cell, scene.sizes[v], v, ("dyn_tile", c, v), out) else { return };
    if let Some(d) = state.doc.dynamic() {
        let i = y * scene.sizes[v].0 + x;
        let px = |m: Option<&crate::dynamic::map::ScalarMap>| m.and_then(|m| m.data.get(i)).map_or("—".to_string(), |e| format!("{} px", widgets::fmt_value(*e)));
        let set = |m: Option<&crate::dynamic::map::Mask>| m.and_then(|m| m.data.get(i)).map_or("—", |&b| if b { "yes" } else { "no" });
        out.push(ViewCommand::Status(format!(
            "image {} ({x}, {y}): |f_cam - f| {} (dynamic: {}) · forward-backward error {} (occluded: {}) · match gap {} spacings (unmatched: {})",
            v + 1,
            px(d.dynamic_error(v)),
            set(d.dynamic(v)),
            px(d.fb_error(v)),
            set(d.occlusion(v)),
            d.match_gap(v).and_then(|m| m.data.get(i)).map_or("—".to_string(), |g| widgets::fmt_value(*g)),
            set(d.unmatched(v)),
        )));
    }
}
