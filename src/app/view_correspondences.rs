//! Correspondences across the pair: reciprocal nearest neighbours of the confident points in
//! view 1's frame, and/or attention-argmax matches (each sampled view-1 token's most attended
//! view-2 token), drawn as coloured lines between the two images. The same matches appear as
//! 3D segments in the 3D view.

use egui::{Color32, Sense, Stroke};

use crate::pair::matches::{Match, MatchSet};
use super::state::{AppState, MatchSource};
use super::view::{ViewCommand, ViewLocal};
use super::widgets;

/// This view's entry in the table of views ([`super::views`]).
pub const VIEW: super::view::ViewKind = super::view::ViewKind { name: "correspondences", title: "Correspondences", uses_analysis: false, sequence: false, show };

pub fn show(ui: &mut egui::Ui, state: &AppState, local: &mut ViewLocal) -> Vec<ViewCommand> {
    let mut out = Vec::new();
    let Some(scene) = state.doc.scene().cloned() else {
        widgets::placeholder(ui, "No reconstruction yet.");
        return out;
    };
    let (rect, response) = ui.allocate_exact_size(ui.available_size(), Sense::click_and_drag());
    let (halves, imgs) = widgets::pair_layout(rect, scene.sizes, &state.view2d);
    let view2d = super::view_pair::handle_pointer(ui, &response, &scene, state, halves, imgs, &mut out);
    let (halves, imgs) = widgets::pair_layout(rect, scene.sizes, &view2d);
    let ctx = ui.ctx().clone();
    for v in 0..2 {
        let painter = ui.painter_at(halves[v]);
        painter.rect_filled(halves[v], 0.0, Color32::from_gray(20));
        super::view_pair::draw_image(&ctx, &painter, local, &scene, v, imgs[v]);
    }
    let painter = ui.painter_at(rect);
    let Some(set) = state.matches.value().cloned() else {
        painter.text(rect.center_top() + egui::vec2(0.0, 6.0), egui::Align2::CENTER_TOP, "computing correspondences…", egui::FontId::proportional(13.0), Color32::WHITE);
        return out;
    };
    let draw = |m: &[Match], dashed: bool| {
        for (i, mm) in m.iter().enumerate() {
            let a = widgets::screen_of(imgs[0], scene.sizes[0], [mm.a[0] + 0.5, mm.a[1] + 0.5]);
            let b = widgets::screen_of(imgs[1], scene.sizes[1], [mm.b[0] + 0.5, mm.b[1] + 0.5]);
            let c = widgets::match_color(i, m.len());
            if dashed {
                painter.extend(egui::Shape::dashed_line(&[a, b], Stroke::new(1.5, c), 6.0, 4.0));
            } else {
                painter.line_segment([a, b], Stroke::new(1.5, c));
            }
            painter.circle_filled(a, 2.5, c);
            painter.circle_filled(b, 2.5, c);
        }
    };
    let src = state.settings.match_source;
    if matches!(src, MatchSource::NearestNeighbours | MatchSource::Both) {
        draw(&set.nn, false);
    }
    if matches!(src, MatchSource::Attention | MatchSource::Both) {
        draw(&set.attention, true);
    }
    let note = label(&set, src, state.matches.busy());
    painter.text(rect.left_bottom() + egui::vec2(6.0, -6.0), egui::Align2::LEFT_BOTTOM, note, egui::FontId::proportional(12.0), Color32::WHITE);
    out
}

/// The line under the correspondence view: what is drawn of how many there are.
pub fn label(set: &MatchSet, source: MatchSource, updating: bool) -> String {
    format!(
        "{} of {} reciprocal NN matches (conf > {:.1}){}{}",
        set.nn.len(),
        set.nn_total,
        set.key.threshold,
        if matches!(source, MatchSource::Attention | MatchSource::Both) { format!(" · {} attention-argmax (dashed)", set.attention.len()) } else { String::new() },
        if updating { " · updating…" } else { "" }
    )
}
