//! The first screen: with nothing open, the central area lists the ways to start instead of
//! empty tiles — open a pair, a folder, a prediction; drag and drop; the bundled sample pair and
//! synthetic scenes one click away.

use std::path::{Path, PathBuf};

use super::session::Session;

/// The bundled random-weight checkpoint and sample pair the "sample pair" button opens.
pub const SAMPLE_MODEL: &str = "assets/checkpoints/dust3r-tiny-512dpt-RANDOM-WEIGHTS.pth";
pub const SAMPLE_PAIR: [&str; 2] = ["assets/pairs/static_leuven/a.jpg", "assets/pairs/static_leuven/b.jpg"];
/// The synthetic scenes with exact ground truth (opened without a network).
pub const SYNTHETIC: [&str; 2] = ["assets/synthetic/sphere_a/gt.safetensors", "assets/synthetic/sphere_b/gt.safetensors"];

/// A bundled file: under the current folder (a checkout, `cargo run`), else in the source tree
/// this binary was built from.
pub fn bundled(rel: &str) -> Option<PathBuf> {
    [PathBuf::from(rel), Path::new(env!("CARGO_MANIFEST_DIR")).join(rel)].into_iter().find(|p| p.exists())
}

pub fn show(ui: &mut egui::Ui, session: &mut Session) {
    egui::ScrollArea::vertical().show(ui, |ui| {
        ui.vertical_centered(|ui| {
            ui.set_max_width(ui.available_width().min(560.0));
            ui.add_space((ui.available_height() * 0.1).min(60.0));
            ui.heading("Nothing is open yet");
            if let Some(p) = &session.progress {
                ui.label(format!("working: {}", p.stage));
            }
            ui.add_space(8.0);
            ui.with_layout(egui::Layout::top_down(egui::Align::Min), |ui| {
                if ui.button("Open images, a checkpoint or a prediction… (Ctrl+O)").clicked() {
                    session.pick_files();
                }
                ui.weak("Two images and a checkpoint (.pth, a hub folder, model.safetensors) make a pair; a `d2viz infer` prediction opens as it is.");
                ui.add_space(6.0);
                if ui.button("Open a folder…").clicked() {
                    session.pick_sequence();
                }
                ui.weak("A folder of frames (reconstructed as a sequence with the checkpoint), a `d2viz reconstruct` output folder or a demo output folder.");
                ui.add_space(6.0);
                ui.weak("Or drop files and folders on the window.");
                ui.separator();
                ui.label("Bundled, one click away:");
                let sample = bundled(SAMPLE_MODEL).zip(SAMPLE_PAIR.iter().map(|p| bundled(p)).collect::<Option<Vec<_>>>());
                let hint = "the network runs with a random-weight test checkpoint: real loader and network, meaningless geometry";
                if ui.add_enabled(sample.is_some(), egui::Button::new("Sample pair (Leuven, random-weight checkpoint)")).on_hover_text(hint).on_disabled_hover_text("assets/ not found next to the current folder").clicked()
                    && let Some((model, pair)) = sample
                {
                    // The pair first, so that choosing the model runs it once.
                    session.frames = None;
                    session.images = [Some(pair[0].clone()), Some(pair[1].clone())];
                    session.set_model(model.display().to_string());
                }
                for rel in SYNTHETIC {
                    let name = Path::new(rel).parent().and_then(|p| p.file_name()).map_or(String::new(), |n| n.to_string_lossy().into_owned());
                    let file = bundled(rel);
                    let label = format!("Synthetic scene {name} (exact ground truth, no network)");
                    if ui.add_enabled(file.is_some(), egui::Button::new(label)).on_disabled_hover_text("assets/ not found next to the current folder").clicked()
                        && let Some(f) = file
                    {
                        session.open_ground_truth(f);
                    }
                }
                ui.separator();
                ui.weak("From a terminal: d2viz --model CKPT IMG1 IMG2, or d2viz --model CKPT FRAMES_DIR.");
            });
        });
    });
}
