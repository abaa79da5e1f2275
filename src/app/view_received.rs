//! Received attention ([`crate::compare::received`]): over each image, the mean over the other
//! image's queries of their softmax rows, for the selected layer and head (or their means); image
//! 2's from `dec_blocks`, image 1's from `dec_blocks2` when kept. Each map sums to one (uniform:
//! 1/N) and has its colour bar, 0 … max. On the derived lane ([`AppState::received_maps`]).

use egui::{Color32, Rect, Sense, pos2};

use super::state::AppState;
use super::state::attention::Derived;
use super::view::{Derive, ViewCommand, ViewLocal};
use super::widgets::{self, View2d};
use crate::compare::received::mean_map;
use crate::pair::query::{HeadSel, LayerSel};

/// This view's entry in the table of views ([`super::views`]).
pub const VIEW: super::view::ViewKind = super::view::ViewKind { name: "received", title: "Received attention", uses_analysis: false, sequence: false, show };

const HEADER_H: f32 = 18.0;
const FULL_UV: Rect = Rect { min: pos2(0.0, 0.0), max: pos2(1.0, 1.0) };

/// Room under the images for their colour bars, so no bar hides a token.
const LEGEND_H: f32 = 44.0;

/// The two halves below the caption (each with its colour bar under it) and the images fitted
/// into them above the bars.
pub fn layout(rect: Rect, sizes: [(usize, usize); 2]) -> ([Rect; 2], [Rect; 2]) {
    let body = Rect::from_min_max(pos2(rect.min.x, rect.min.y + HEADER_H), rect.max);
    let (halves, _) = widgets::pair_layout(body, sizes, &View2d::default());
    let imgs = std::array::from_fn(|v| widgets::image_rect(Rect::from_min_max(halves[v].min, pos2(halves[v].max.x, halves[v].max.y - LEGEND_H)), sizes[v], &View2d::default()));
    (halves, imgs)
}

pub fn show(ui: &mut egui::Ui, state: &AppState, local: &mut ViewLocal) -> Vec<ViewCommand> {
    let mut out = Vec::new();
    let Some(scene) = state.doc.scene().cloned() else {
        widgets::placeholder(ui, "No reconstruction yet.");
        return out;
    };
    let status = state.received_status();
    if matches!(status, Derived::Computing) {
        out.push(ViewCommand::Derive(Derive::Received));
    }
    let Some(maps) = status.ready_or_placeholder(ui, "received attention") else { return out };
    let s = state.settings.clone();
    let layer = match s.layer {
        LayerSel::Layer(l) => Some(l),
        LayerSel::Mean => None,
    };
    let head = match s.head {
        HeadSel::Head(h) => Some(h),
        HeadSel::Mean => None,
    };
    let rect = ui.available_rect_before_wrap();
    ui.allocate_rect(rect, Sense::hover());
    let text = ui.visuals().text_color();
    let caption = format!("attention received from all of the other image (mean softmax row) · {}", super::view_attention::layer_head_label(state));
    ui.painter().text(rect.min, egui::Align2::LEFT_TOP, caption, egui::FontId::proportional(12.0), text);
    let (areas, imgs) = layout(rect, scene.sizes);
    let ctx = ui.ctx().clone();
    // `maps[0]` lies over image 2 (its keys), `maps[1]` over image 1.
    for (v, (area, img)) in areas.into_iter().zip(imgs).enumerate() {
        let painter = ui.painter_at(area);
        super::view_pair::draw_image(&ctx, &painter, local, &scene, v, img);
        let from = 2 - v;
        let title = format!("image {} · received from image {from}", v + 1);
        painter.text(area.min, egui::Align2::LEFT_TOP, title, egui::FontId::proportional(11.0), text);
        let Some(tensor) = &maps[1 - v] else {
            super::view_dynamic::empty_tile(&painter, img, &format!("this pass kept no attention\nfrom image {from} to image {}", v + 1));
            continue;
        };
        let map = match mean_map(tensor, layer, head) {
            Ok(m) => m,
            Err(e) => {
                super::view_dynamic::empty_tile(&painter, img, &e.to_string());
                continue;
            }
        };
        let max = map.iter().copied().fold(0f32, f32::max);
        let key = (scene.id, v, s.layer, s.head, s.colormap, (s.attention_opacity * 255.0) as u8);
        let tex = local.textures.get(&ctx, &format!("received{v}"), key, || widgets::heatmap_image(&map, scene.grid(v), s.colormap, s.attention_opacity));
        painter.image(tex, img, FULL_UV, Color32::WHITE);
        widgets::legend_overlay(&painter, area, s.colormap, (0.0, max), &format!("received (uniform {})", widgets::fmt_value(1.0 / map.len().max(1) as f32)));
        let resp = ui.interact(img, ui.scope_id().with(("received", v)), Sense::hover());
        if let Some(pos) = resp.hover_pos()
            && let Some((x, y)) = widgets::pixel_at(img, scene.sizes[v], pos)
        {
            let t = scene.token_of(v, x, y);
            let value = map.get(t).copied().unwrap_or(0.0);
            out.push(ViewCommand::Status(format!("image {} token {t}: receives {} of image {from}'s attention (uniform {})", v + 1, widgets::fmt_value(value), widgets::fmt_value(1.0 / map.len().max(1) as f32))));
        }
    }
    out
}
