//! The desktop app (eframe): linked 3D and 2D views of a two-view prediction, or of a sequence
//! and any pair of it.
//!
//! [`scene`] prepares a prediction for display, [`sequence`] an aligned sequence, [`document`]
//! is what is open (a pair, or a sequence and its selected pair), [`state`] is what the views share, one file per view
//! (`view_*`) registered in the table of [`views`], [`query`] and [`matches`] the linked query
//! and the correspondences, [`dynamic`] the dynamic-scene analysis (pose, flow, masks) behind the
//! dynamic and flow views, [`compare`] a second checkpoint "B" beside the result (drawn by
//! [`compare_mode`], with its own views). [`shell`] is the session around them: [`worker`] runs the network
//! (one latest-wins slot, a model key per request), [`runner`] everything derived off the UI
//! thread, [`sniff`] tells what a file is, [`dialogs`] and [`messages`] talk with the user;
//! [`layout`] holds the window's proportions, [`start`] the first screen (nothing open).

pub mod compare;
pub mod compare_mode;
pub mod compare_panel;
pub mod dialogs;
pub mod document;
pub mod export_menu;
pub mod headless;
pub mod layout;
pub mod matches;
pub mod messages;
pub mod runner;
pub mod shell;
pub mod side_panel;
pub mod snapshot;
pub mod sniff;
pub mod start;
pub mod state;
pub mod view_3d;
pub mod view_attention;
pub mod view_attn_stats;
pub mod view_compare;
pub mod view_correspondences;
pub mod view_dynamic;
pub mod view_figure;
pub mod view_flow;
pub mod view_maps;
pub mod view_pair;
pub mod view_pairs;
pub mod view_scene3d;
pub mod view_timeline;
pub mod view_frame;
pub mod view_masks;
pub mod views;
pub mod widgets;
pub mod worker;

use std::path::PathBuf;

use state::{AppState, ViewKind};

/// Draw one view into the whole of `ui` (for A and B in compare mode, see [`compare_mode`]).
pub fn show_view(ui: &mut egui::Ui, state: &mut AppState, view: ViewKind) {
    state.sync_sequence(ui.ctx());
    state.sync_dynamic();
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
        (view.show)(ui, state);
    }
}

/// Open the window: `d2viz [--model CKPT] [--model-b CKPT] [IMG1 IMG2]`.
pub fn run_native(model: Option<String>, model_b: Option<String>, images: Vec<PathBuf>) -> anyhow::Result<()> {
    let options = eframe::NativeOptions {
        renderer: eframe::Renderer::Wgpu,
        viewport: egui::ViewportBuilder::default().with_inner_size(layout::DEFAULT_WINDOW).with_min_inner_size([640.0, 480.0]).with_title("d2viz").with_drag_and_drop(true),
        ..Default::default()
    };
    eframe::run_native("d2viz", options, Box::new(move |cc| Ok(Box::new(shell::D2vizApp::new(cc, model, model_b, images)))))
        .map_err(|e| anyhow::anyhow!("opening the window: {e}"))
}
