//! The desktop app (eframe): linked 3D and 2D views of a two-view prediction, or of a sequence
//! and any pair of it. UI only: what it shows is the library's ([`crate::pair::PairModel`] a
//! displayed pair, [`crate::scene::sequence_data`] an aligned sequence,
//! [`crate::dynamic::pair_analysis`] the dynamic analysis, [`crate::compare::model_b`] a second
//! checkpoint "B", [`crate::pair::matches`] the correspondences, [`crate::sniff`] what a file
//! is). See ARCHITECTURE.md for the rooms and the way a request travels.
//!
//! Layers, each importing only those below it (`tests/architecture.rs` checks it):
//! * the window: [`shell`] (menu, tiles, status; headless too) over [`session`] (files, runs,
//!   analyses, exports turned into jobs), [`side_panel`], [`compare_panel`], [`start`],
//!   [`snapshot`] (`d2viz snapshot`'s run) and [`export_menu`];
//! * [`headless`] draws views without a window; [`tile`] draws one view (A and B in compare
//!   mode through [`compare_mode`]); [`views`] is the table of views, which nothing below imports;
//! * the views, one file each (`view_*`), over [`view`] (what a view is);
//! * [`state`] is what the views share (with [`state::compare`], B's side), over [`document`]
//!   (what is open), [`widgets`];
//! * the plumbing: [`controller`] takes every command off the UI thread and hands back its
//!   events in order, on two lanes — the network (one latest-wins slot, a model key per
//!   request) and derived work ([`lane`], one latest-wins slot per requester, on the
//!   `--threads` pool) —; [`dialogs`] and [`messages`] talk with the user, [`layout`] holds the
//!   window's proportions.

pub mod compare_mode;
pub mod compare_panel;
pub mod controller;
pub mod dialogs;
pub mod document;
pub mod export_menu;
pub mod headless;
pub mod lane;
pub mod layout;
pub mod messages;
pub mod session;
pub mod shell;
pub mod side_panel;
pub mod snapshot;
pub mod start;
pub mod tile;
pub mod state;
pub mod view_3d;
pub mod view_attention;
pub mod view_received;
pub mod view_attn_flow;
pub mod view_attn_stats;
pub mod view_compare;
pub mod view_correspondences;
pub mod view_dynamic;
pub mod view_figure;
pub mod view_flow;
pub mod view_maps;
pub mod view_pair;
pub mod view_pairs;
pub mod view_4d;
pub mod view_timeline;
pub mod view_frame;
pub mod view_masks;
pub mod view_attn_masks;
pub mod view;
pub mod views;
pub mod widgets;

use std::path::PathBuf;

/// Open the window: `d2viz [--model CKPT] [--model-b CKPT] [--threads N …] [IMG1 IMG2]`.
pub fn run_native(model: Option<String>, model_b: Option<String>, images: Vec<PathBuf>, cpu: crate::backend::cpu::CpuOptions) -> anyhow::Result<()> {
    let options = eframe::NativeOptions {
        renderer: eframe::Renderer::Wgpu,
        viewport: egui::ViewportBuilder::default().with_inner_size(layout::DEFAULT_WINDOW).with_min_inner_size([640.0, 480.0]).with_title("d2viz").with_drag_and_drop(true),
        ..Default::default()
    };
    eframe::run_native("d2viz", options, Box::new(move |cc| Ok(Box::new(shell::D2vizApp::new(cc, model, model_b, images, cpu)))))
        .map_err(|e| anyhow::anyhow!("opening the window: {e}"))
}
