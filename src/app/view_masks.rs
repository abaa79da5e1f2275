//! The dynamic masks of every frame of a sequence in one strip (red = dynamic), the current frame
//! framed in white, each with its share of dynamic pixels; a click goes to that frame.

use egui::{Color32, Rect, Sense, Stroke, pos2, vec2};

use crate::app::widgets::DYNAMIC_COLOR;
use super::state::AppState;
use super::view::{ViewCommand, ViewLocal};
use super::widgets;

/// This view's entry in the table of views ([`super::views`]).
pub const VIEW: super::view::ViewKind = super::view::ViewKind { name: "masks", title: "Dynamic masks (all frames)", uses_analysis: false, sequence: true, show };

pub fn show(ui: &mut egui::Ui, state: &AppState, local: &mut ViewLocal) -> Vec<ViewCommand> {
    let mut out = Vec::new();
    let Some(seq) = state.doc.sequence() else {
        widgets::placeholder(ui, "No sequence: this view shows every frame's dynamic mask.");
        return out;
    };
    let data = seq.data.clone();
    let current = seq.frame;
    if !data.aligned() {
        widgets::placeholder(ui, "Not aligned yet: the dynamic masks come with the global alignment.");
        return out;
    }
    let Some(masks) = data.scene.dynamic.as_ref() else {
        widgets::placeholder(ui, "This sequence has no dynamic masks (reconstructed as a still scene).");
        return out;
    };
    let n = data.num_frames();
    let rect = ui.available_rect_before_wrap();
    ui.allocate_rect(rect, Sense::hover());
    let (w0, h0) = data.size(0);
    let aspect = w0 as f32 / h0.max(1) as f32;
    let label_h = 14.0;
    let (cols, tile) = widgets::tile_grid(rect, n, aspect, label_h);
    let ctx = ui.ctx().clone();
    let mut clicked = None;
    for (f, m) in masks.iter().enumerate() {
        let cell = Rect::from_min_size(rect.min + vec2((f % cols) as f32 * (tile.x + 4.0), (f / cols) as f32 * (tile.y + label_h + 4.0)), vec2(tile.x + 4.0, tile.y + label_h + 4.0));
        let img = widgets::image_rect(Rect::from_min_size(cell.min + vec2(2.0, 2.0), tile), (m.width, m.height), &Default::default());
        let tex = local.textures.get(&ctx, &format!("seq_mask{f}"), (data.cloud.generation, f), || {
            widgets::mask_tile_image(&m.data.iter().map(|&b| b as u8 as f32).collect::<Vec<_>>(), (m.width, m.height), DYNAMIC_COLOR)
        });
        let painter = ui.painter_at(cell);
        painter.image(tex, img, Rect::from_min_max(pos2(0.0, 0.0), pos2(1.0, 1.0)), Color32::WHITE);
        if f == current {
            painter.rect_stroke(img.expand(1.0), 0.0, Stroke::new(2.0, Color32::WHITE), egui::StrokeKind::Inside);
        }
        let share = 100.0 * m.count() as f32 / m.data.len().max(1) as f32;
        painter.text(pos2(img.center().x, img.max.y + 1.0), egui::Align2::CENTER_TOP, format!("{f} · {share:.0}%"), egui::FontId::proportional(11.0), if f == current { Color32::WHITE } else { Color32::from_gray(160) });
        if ui.interact(cell, ui.scope_id().with(("mask", f)), Sense::click()).clicked() {
            clicked = Some(f);
        }
    }
    out.extend(clicked.map(ViewCommand::SetFrame));
    out
}
