//! One tile of the window (or one headless canvas): a view drawn into the whole of a `ui`,
//! for A and B side by side in compare mode ([`super::compare_mode`]), or a note where a pair
//! view has no pair to show.

use super::state::AppState;
use super::view::ViewKind;
use super::{compare_mode, widgets};

/// Draw one view into the whole of `ui` (for A and B in compare mode, see [`compare_mode`]).
pub fn show_view(ui: &mut egui::Ui, state: &mut AppState, view: ViewKind) {
    state.sync_sequence(ui.ctx());
    state.prepare();
    if !view.sequence
        && state.doc.pair().is_none()
        && let Some(seq) = state.doc.sequence()
    {
        let text = match (&seq.pair_note, seq.data.pairs.is_empty()) {
            (Some(note), _) => note.clone(),
            (None, true) => "This sequence kept no pairs (run it in the app, or `reconstruct --keep-pairs`): the pair views have nothing to show.".into(),
            (None, false) => "Pick a pair of the sequence in the pair picker to show it here.".into(),
        };
        widgets::placeholder(ui, &text);
        return;
    }
    if compare_mode::wraps(state, view) {
        compare_mode::show(ui, state, view);
    } else {
        view.draw(ui, state);
    }
}
