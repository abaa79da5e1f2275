//! The pair picker of a sequence: its graph's ordered pairs as a matrix (row i, column j: the
//! pair (i, j), i's camera the reference), filled where the graph has the pair, the selected pair
//! in white, the current frame's row and column marked. A click selects the pair: every pair
//! view (3D, pair, attention, maps, correspondences, dynamic, flow) then shows it. While the
//! sequence runs, the pairs still to come are drawn hollow (the one running outlined in yellow)
//! and only the done ones can be picked.

use egui::{Color32, Rect, Sense, Stroke, vec2};

use crate::scene::sequence_data::{PairSource, PairStatus};
use super::state::AppState;
use super::view::{ViewCommand, ViewLocal};
use super::widgets;

/// This view's entry in the table of views ([`super::views`]).
pub const VIEW: super::view::ViewKind = super::view::ViewKind { name: "pairs", title: "Pairs of the sequence", uses_analysis: false, sequence: true, show };

/// The screen rectangle of cell (i, j) of an `n`-frame matrix drawn in `rect`.
pub fn cell_rect(rect: Rect, n: usize, i: usize, j: usize) -> Rect {
    let (origin, cell) = layout(rect, n);
    Rect::from_min_size(origin + vec2(j as f32 * cell, i as f32 * cell), vec2(cell, cell))
}

/// What a pair still to come looks like: (fill, outline).
pub fn pending_look(status: PairStatus) -> (Color32, Color32) {
    match status {
        PairStatus::Running => (Color32::from_gray(60), Color32::from_rgb(255, 210, 60)),
        PairStatus::Waiting => (Color32::from_gray(40), Color32::from_gray(110)),
        PairStatus::NotRun | PairStatus::Done(_) => (Color32::from_gray(34), Color32::from_gray(70)),
    }
}

/// The hover text of a pair still to come.
fn pending_text(status: PairStatus) -> &'static str {
    match status {
        PairStatus::Running => "running now",
        PairStatus::Waiting => "waiting for its turn",
        PairStatus::NotRun | PairStatus::Done(_) => "not run (the run stopped: cancelled or failed)",
    }
}

/// Top-left of the matrix and the cell size, with room for the labels and the note above.
fn layout(rect: Rect, n: usize) -> (egui::Pos2, f32) {
    let (label, top) = (18.0, 20.0);
    let cell = ((rect.width() - label) / n as f32).min((rect.height() - label - top) / n as f32).max(2.0);
    (rect.min + vec2(label, label + top), cell)
}

pub fn show(ui: &mut egui::Ui, state: &AppState, _local: &mut ViewLocal) -> Vec<ViewCommand> {
    let mut out = Vec::new();
    let Some(seq) = state.doc.sequence() else {
        widgets::placeholder(ui, "No sequence: the pair picker shows a sequence's pairs.");
        return out;
    };
    let data = seq.data.clone();
    let (selected, current) = (seq.selected, seq.frame);
    let note = seq.pair_note.clone();
    let rect = ui.available_rect_before_wrap();
    ui.allocate_rect(rect, Sense::hover());
    let painter = ui.painter_at(rect);
    let n = data.num_frames();
    let pending: &[(usize, usize)] = data.pending.as_ref().map_or(&[], |p| &p.pairs);
    if data.pairs.is_empty() && pending.is_empty() {
        painter.text(rect.center(), egui::Align2::CENTER_CENTER, "No pairs kept: run the sequence in the app, or `reconstruct --keep-pairs`.", egui::FontId::proportional(12.0), Color32::from_gray(150));
        return out;
    }
    let head = match selected.map(|k| &data.pairs[k]) {
        Some(p) => {
            let what = match &p.source {
                PairSource::Points(_) => "pointmaps of the run",
                PairSource::File(_) => "kept prediction file",
            };
            format!("pair ({}, {}) on show in the pair views · {what}", p.i, p.j)
        }
        None if data.pairs.is_empty() => "no pair done yet".into(),
        None => "click a pair to show it in the pair views".into(),
    };
    let head = match &data.pending {
        Some(p) if !p.pairs.is_empty() => format!("{} of {} pairs done · {head}", data.pairs.len(), data.pairs.len() + p.pairs.len()),
        _ => head,
    };
    painter.text(rect.min, egui::Align2::LEFT_TOP, note.unwrap_or(head), egui::FontId::proportional(12.0), ui.visuals().text_color());
    let (origin, cell) = layout(rect, n);
    let font = egui::FontId::proportional((cell * 0.6).clamp(7.0, 11.0));
    let step = (12.0 / cell).ceil().max(1.0) as usize;
    for k in (0..n).step_by(step) {
        let c = if k == current { Color32::WHITE } else { Color32::from_gray(150) };
        painter.text(origin + vec2((k as f32 + 0.5) * cell, -2.0), egui::Align2::CENTER_BOTTOM, format!("{k}"), font.clone(), c);
        painter.text(origin + vec2(-3.0, (k as f32 + 0.5) * cell), egui::Align2::RIGHT_CENTER, format!("{k}"), font.clone(), c);
    }
    let grid = Rect::from_min_size(origin, vec2(n as f32 * cell, n as f32 * cell));
    painter.rect_filled(grid, 0.0, Color32::from_gray(24));
    // The current frame's row and column.
    painter.rect_filled(cell_rect(rect, n, current, 0).union(cell_rect(rect, n, current, n - 1)), 0.0, Color32::from_gray(40));
    painter.rect_filled(cell_rect(rect, n, 0, current).union(cell_rect(rect, n, n - 1, current)), 0.0, Color32::from_gray(40));
    for &(i, j) in pending {
        let r = cell_rect(rect, n, i, j).shrink((cell * 0.08).min(1.5));
        let (fill, line) = pending_look(data.pair_status(i, j).unwrap_or(PairStatus::Waiting));
        painter.rect_filled(r, 1.0, fill);
        painter.rect_stroke(r.shrink(0.5), 1.0, Stroke::new(1.0, line), egui::StrokeKind::Inside);
    }
    for (k, p) in data.pairs.iter().enumerate() {
        let r = cell_rect(rect, n, p.i, p.j).shrink((cell * 0.08).min(1.5));
        let color = super::view_4d::time_color(p.i.min(p.j), n);
        painter.rect_filled(r, 1.0, color);
        if selected == Some(k) {
            painter.rect_stroke(r, 1.0, Stroke::new(2.0, Color32::WHITE), egui::StrokeKind::Outside);
        }
    }
    let resp = ui.interact(grid, ui.scope_id().with("pair_matrix"), Sense::click());
    if let Some(pos) = resp.hover_pos() {
        let (i, j) = (((pos.y - origin.y) / cell) as usize, ((pos.x - origin.x) / cell) as usize);
        match data.pair_status(i, j) {
            Some(PairStatus::Done(k)) => {
                out.push(ViewCommand::Status(format!("pair ({i}, {j}): {} · {}", data.scene.frames[i].name, data.scene.frames[j].name)));
                if resp.clicked() {
                    out.push(ViewCommand::SelectPair(k));
                }
            }
            Some(s) => out.push(ViewCommand::Status(format!("pair ({i}, {j}): {}", pending_text(s)))),
            None => {}
        }
    }
    out
}
