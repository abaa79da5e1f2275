//! Easi3R's attention-derived masks of every frame beside its pointmap-flow masks (left: flow,
//! red; right: Easi3R, blue), each frame labelled with the IoU of the two, and a header with the
//! IoU over all frames and, when the scene folder has true masks (`dyn_gt/`), each one's IoU against
//! them ([`crate::scene::easi3r::agreement`], computed when the sequence is opened or run). A
//! click goes to that frame.

use egui::{Color32, Rect, Sense, Stroke, pos2, vec2};

use super::state::AppState;
use super::view::{ViewCommand, ViewLocal};
use super::widgets::{self, DYNAMIC_COLOR, OCCLUSION_COLOR};
use crate::dynamic::map::Mask;

/// This view's entry in the table of views ([`super::views`]).
pub const VIEW: super::view::ViewKind = super::view::ViewKind { name: "attn-masks", title: "Easi3R vs flow masks", uses_analysis: false, sequence: true, show };

/// The colour of Easi3R's masks (apart from the flow masks' red).
pub const ATTN_COLOR: Color32 = OCCLUSION_COLOR;

pub fn show(ui: &mut egui::Ui, state: &AppState, local: &mut ViewLocal) -> Vec<ViewCommand> {
    let mut out = Vec::new();
    let Some(seq) = state.doc.sequence() else {
        widgets::placeholder(ui, "No sequence: this view shows Easi3R's masks beside the pointmap-flow masks.");
        return out;
    };
    let data = seq.data.clone();
    let current = seq.frame;
    let (Some(attn), Some(agree)) = (data.attn_dynamic.as_ref(), data.mask_agreement.as_ref()) else {
        ui.vertical_centered(|ui| {
            ui.add_space(ui.available_height() / 3.0);
            ui.weak("This sequence has no Easi3R masks: `d2viz reconstruct --attn-dynamic`, or run the frames here with");
            let mut easi3r = state.settings.easi3r;
            ui.checkbox(&mut easi3r, "Easi3R masks on the next sequence run")
                .on_hover_text("every pair keeps its cross-attention until it is reduced to the received scores (one pair at a time, about 110 MB for ViT-L at 512; the gpu backend reads each layer's q/k back), and each frame needs two pairs per side (complete or a symmetric window graph)");
            if easi3r != state.settings.easi3r {
                out.push(ViewCommand::SetEasi3r(easi3r));
            }
        });
        return out;
    };
    let rect = ui.available_rect_before_wrap();
    ui.allocate_rect(rect, Sense::hover());
    let fmt = |m: &Option<crate::scene::easi3r::MaskIou>| m.as_ref().map_or("—".to_string(), |m| format!("{:.2}", m.all));
    let mut header = format!("IoU Easi3R vs flow {} (all frames) · threshold {:.3}", fmt(&agree.attn_flow), attn.threshold);
    if agree.attn_truth.is_some() {
        header += &format!(" · vs truth: Easi3R {}, flow {}", fmt(&agree.attn_truth), fmt(&agree.flow_truth));
    }
    ui.painter().text(rect.min + vec2(2.0, 2.0), egui::Align2::LEFT_TOP, header, egui::FontId::proportional(12.0), Color32::from_gray(200));
    let n = data.num_frames();
    let (w0, h0) = data.size(0);
    let ctx = ui.ctx().clone();
    let mut clicked = None;
    for (f, (cell, imgs)) in layout(rect, n, (w0, h0)).into_iter().enumerate() {
        let painter = ui.painter_at(cell);
        let flow = data.scene.dynamic.as_ref().map(|d| &d[f]);
        let drawn = imgs[0].union(imgs[1]);
        for (img, (mask, color, key)) in imgs.into_iter().zip([(flow, DYNAMIC_COLOR, "flow"), (Some(&attn.masks[f]), ATTN_COLOR, "easi3r")]) {
            let Some(m) = mask else {
                painter.text(img.center(), egui::Align2::CENTER_CENTER, "no flow mask", egui::FontId::proportional(10.0), Color32::from_gray(140));
                continue;
            };
            let tex = local.textures.get(&ctx, &format!("attn_masks_{key}{f}"), (data.cloud.generation, f), || tile_image(m, color));
            painter.image(tex, img, Rect::from_min_max(pos2(0.0, 0.0), pos2(1.0, 1.0)), Color32::WHITE);
        }
        if f == current {
            painter.rect_stroke(drawn.expand(1.0), 0.0, Stroke::new(2.0, Color32::WHITE), egui::StrokeKind::Inside);
        }
        let iou = agree.attn_flow.as_ref().map_or(String::new(), |m| format!(" · IoU {:.2}", m.frames[f]));
        painter.text(pos2(drawn.center().x, drawn.max.y + 1.0), egui::Align2::CENTER_TOP, format!("{f}{iou}"), egui::FontId::proportional(11.0), if f == current { Color32::WHITE } else { Color32::from_gray(160) });
        if ui.interact(cell, ui.scope_id().with(("attn_mask", f)), Sense::click()).clicked() {
            clicked = Some(f);
        }
    }
    out.extend(clicked.map(ViewCommand::SetFrame));
    out
}

/// Each frame's cell (for clicks) and its two images' rectangles (flow, Easi3R) in the view's
/// `rect`, below the header: `n` frames of `size` pixels.
pub fn layout(rect: Rect, n: usize, size: (usize, usize)) -> Vec<(Rect, [Rect; 2])> {
    let grid = Rect::from_min_max(rect.min + vec2(0.0, HEADER_H), rect.max);
    // A cell is two masks side by side, 2 points apart.
    let aspect = (2 * size.0) as f32 / size.1.max(1) as f32;
    let (cols, tile) = widgets::tile_grid(grid, n, aspect, LABEL_H);
    let half = vec2(tile.x / 2.0 - 1.0, tile.y);
    (0..n)
        .map(|f| {
            let cell = Rect::from_min_size(grid.min + vec2((f % cols) as f32 * (tile.x + 4.0), (f / cols) as f32 * (tile.y + LABEL_H + 4.0)), vec2(tile.x + 4.0, tile.y + LABEL_H + 4.0));
            let img = |k: usize| widgets::image_rect(Rect::from_min_size(cell.min + vec2(2.0 + k as f32 * (half.x + 2.0), 2.0), half), size, &Default::default());
            (cell, [img(0), img(1)])
        })
        .collect()
}

const HEADER_H: f32 = 18.0;
const LABEL_H: f32 = 14.0;

fn tile_image(m: &Mask, color: Color32) -> egui::ColorImage {
    widgets::mask_tile_image(&m.data.iter().map(|&b| b as u8 as f32).collect::<Vec<_>>(), (m.width, m.height), color)
}
