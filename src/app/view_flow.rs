//! Pointmap flow of both views (D²USt3R §5): one row per view, its pixels' flow into the other
//! view. Columns: the image with sparse arrows of the pointmap flow (yellow) and of the
//! camera-induced flow (cyan, from depth and the estimated pose) — they part where something
//! moves —, the pointmap flow and the camera-induced flow on the Middlebury colour wheel, and the
//! ground-truth flow when the pair has it. Each row's wheel saturates at the same magnitude (the
//! 98th percentile of its pointmap and camera flows) so colours compare across a row.
//! View 1's pointmap flow (f) needs the reverse run; its camera-induced flow does not.

use egui::{Color32, ColorImage, Rect, Sense, Stroke, pos2, vec2};

use crate::dynamic::pair_analysis::DynamicState;
use crate::pair::PairModel;
use super::state::AppState;
use super::view::{ViewCommand, ViewLocal};
use super::view_dynamic::{Cell, HEADER_H, NEEDS_REVERSE, empty_tile, pointed_pixel, layout, query_marker};
use super::widgets;
use crate::dynamic::flow::flow_to_rgb;
use crate::dynamic::map::{FlowMap, is_finite2};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Column {
    Arrows,
    Pointmap,
    Camera,
    GroundTruth,
}

pub fn columns(d: &DynamicState) -> Vec<Column> {
    let mut out = vec![Column::Arrows, Column::Pointmap, Column::Camera];
    if d.gt().is_some() {
        out.push(Column::GroundTruth);
    }
    out
}

pub const FLOW_COLOR: Color32 = Color32::from_rgb(255, 220, 40);
pub const CAMERA_FLOW_COLOR: Color32 = Color32::from_rgb(60, 230, 255);

/// Arrows are at least this far apart on screen (points).
const ARROW_SPACING: f32 = 22.0;

fn flow_of(d: &DynamicState, col: Column, v: usize) -> Option<&FlowMap> {
    match col {
        Column::Arrows | Column::Pointmap => d.flow(v),
        Column::Camera => Some(d.camera_flow(v)),
        Column::GroundTruth => d.gt().map(|g| &g.flows[v]),
    }
}

/// This view's entry in the table of views ([`super::views`]).
pub const VIEW: super::view::ViewKind = super::view::ViewKind { name: "flow", title: "Pointmap flow", uses_analysis: true, sequence: false, show };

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
    let radius = [d.result.flow_radius(0), d.result.flow_radius(1)];
    let rect = ui.available_rect_before_wrap();
    ui.allocate_rect(rect, Sense::hover());
    let painter = ui.painter_at(rect);
    let text = ui.visuals().text_color();
    let ctx = ui.ctx().clone();
    let wheel = local.textures.get(&ctx, "flow_wheel", 0u8, wheel_image);
    let wheel_rect = Rect::from_min_size(rect.min, vec2(HEADER_H - 2.0, HEADER_H - 2.0));
    painter.image(wheel, wheel_rect, Rect::from_min_max(pos2(0.0, 0.0), pos2(1.0, 1.0)), Color32::WHITE);
    let mut x = wheel_rect.max.x + 6.0;
    x = widgets::swatch(&painter, pos2(x, rect.min.y), FLOW_COLOR, "pointmap flow", text);
    x = widgets::swatch(&painter, pos2(x, rect.min.y), CAMERA_FLOW_COLOR, "camera-induced", text);
    let header = format!("wheel saturates at {:.1} px (view 1) · {:.1} px (view 2)", radius[0], radius[1]);
    painter.text(pos2(x, rect.min.y), egui::Align2::LEFT_TOP, header, egui::FontId::proportional(12.0), text);

    let cells = layout(rect, scene.sizes, cols.len());
    for (col, column) in cols.iter().zip(&cells) {
        for (v, cell) in column.iter().enumerate() {
            tile(ui, state, local, &scene, *col, v, *cell, radius[v], &mut out);
        }
    }
    out
}

/// The colour wheel itself (a disc of flows up to the saturation radius).
fn wheel_image() -> ColorImage {
    let n = 33;
    let c = (n / 2) as f32;
    let flow = FlowMap {
        width: n,
        height: n,
        data: (0..n * n)
            .map(|i| {
                let (dx, dy) = ((i % n) as f32 - c, (i / n) as f32 - c);
                if dx.hypot(dy) <= c { [dx, dy] } else { [f32::NAN; 2] }
            })
            .collect(),
    };
    let rgb = flow_to_rgb(&flow, Some(c));
    let pixels = rgb
        .chunks_exact(3)
        .zip(&flow.data)
        .map(|(p, f)| if is_finite2(f) { Color32::from_rgb(p[0], p[1], p[2]) } else { Color32::TRANSPARENT })
        .collect();
    ColorImage { size: [n, n], source_size: vec2(n as f32, n as f32), pixels }
}

fn title(col: Column, v: usize) -> String {
    let dir = if v == 0 { "1->2" } else { "2->1" };
    match col {
        Column::Arrows => format!("image {} · flow {dir}", v + 1),
        Column::Pointmap => format!("pointmap flow {dir}"),
        Column::Camera => format!("camera-induced {dir}"),
        Column::GroundTruth => format!("true flow {dir}"),
    }
}

#[allow(clippy::too_many_arguments)]
fn tile(ui: &mut egui::Ui, state: &AppState, local: &mut ViewLocal, scene: &PairModel, col: Column, v: usize, cell: Cell, radius: f32, out: &mut Vec<ViewCommand>) {
    let ctx = ui.ctx().clone();
    let painter = ui.painter_at(cell.area);
    if col == Column::Arrows {
        super::view_pair::draw_image(&ctx, &painter, local, scene, v, cell.img);
    }
    let Some(d) = state.doc.dynamic() else { return };
    painter.text(cell.area.min, egui::Align2::LEFT_TOP, title(col, v), egui::FontId::proportional(11.0), ui.visuals().text_color());
    let size = scene.sizes[v];
    match (col, flow_of(d, col, v)) {
        (Column::Arrows, _) => {
            let step = ((ARROW_SPACING * size.0 as f32 / cell.img.width().max(1.0)).ceil() as usize).max(1);
            let scale = cell.img.width() / size.0 as f32;
            let draw = |f: &FlowMap, color: Color32, width: f32| {
                for a in crate::dynamic::flow::flow_arrows(f, step) {
                    let from = widgets::screen_of(cell.img, size, [a.from[0] + 0.5, a.from[1] + 0.5]);
                    let vec = vec2(a.to[0] - a.from[0], a.to[1] - a.from[1]) * scale;
                    if vec.length() < 1.0 {
                        painter.circle_filled(from, width, color);
                    } else {
                        painter.arrow(from, vec, Stroke::new(width, color));
                    }
                }
            };
            draw(d.camera_flow(v), CAMERA_FLOW_COLOR, 1.0);
            if let Some(f) = d.flow(v) {
                draw(f, FLOW_COLOR, 1.2);
            }
        }
        (_, Some(f)) => {
            let key = (d.result.id, col, v, radius.to_bits());
            let tex = local.textures.get(&ctx, &format!("flow_{col:?}_{v}"), key, || {
                ColorImage::from_rgb([size.0, size.1], &flow_to_rgb(f, Some(radius)))
            });
            painter.image(tex, cell.img, Rect::from_min_max(pos2(0.0, 0.0), pos2(1.0, 1.0)), Color32::WHITE);
        }
        (_, None) => {
            empty_tile(&painter, cell.img, NEEDS_REVERSE);
        }
    }
    hover(ui, state, scene, col, v, cell, out);
    query_marker(ui, state, cell, size, v);
}

fn hover(ui: &egui::Ui, state: &AppState, scene: &PairModel, col: Column, v: usize, cell: Cell, out: &mut Vec<ViewCommand>) {
    let Some((x, y)) = pointed_pixel(ui, cell, scene.sizes[v], v, ("flow_tile", col, v), out) else { return };
    if let Some(d) = state.doc.dynamic() {
        let i = y * scene.sizes[v].0 + x;
        let fmt = |f: Option<&FlowMap>| {
            f.and_then(|f| f.data.get(i)).filter(|p| is_finite2(p)).map_or("—".to_string(), |p| format!("({:.2}, {:.2}) px", p[0], p[1]))
        };
        let dir = if v == 0 { "1->2" } else { "2->1" };
        let mut text = format!("image {} ({x}, {y}): flow {dir} {} · camera-induced {}", v + 1, fmt(d.flow(v)), fmt(Some(d.camera_flow(v))));
        if let Some(g) = d.gt() {
            text += &format!(" · true {}", fmt(Some(&g.flows[v])));
        }
        out.push(ViewCommand::Status(text));
    }
}
