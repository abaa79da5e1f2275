//! The side panel's compare section: model B (chosen, loaded, or why it failed), compare mode
//! and the 3D layout, how B's points map onto A's, the metrics table against ground truth, the
//! attention diagnostics' settings and the figure's export size; the intervention (B = A's
//! checkpoint with key tokens masked out of the cross-attention). Like the rest of the panel,
//! only choosing or clearing B and running the masked B start network work.

use super::state::compare::{Layout3d, MaskSource};
use super::widgets::{A_COLOR, B_COLOR};
use super::session::Session;
use super::widgets::{short, value};
use super::state::AppState;

pub fn show(ui: &mut egui::Ui, state: &mut AppState, session: &mut Session) {
    ui.heading("Compare (model B)");
    // Long values wrap (the panel never widens for them), with hover text and a copy button.
    egui::Grid::new("compare_grid").num_columns(2).show(ui, |ui| {
        ui.label("model B");
        match session.model_b.as_deref() {
            Some(m) => value(ui, &short(m), m),
            None => {
                ui.label("— (none)");
            }
        }
        ui.end_row();
        if let Some(e) = &session.engine_b {
            ui.label("B engine");
            let text = format!("{} · {}", e.family, e.description);
            value(ui, &text, &text);
            ui.end_row();
        }
        if let Some(Err(e)) = state.doc.pair().and_then(|p| p.model_b.as_ref()) {
            ui.label("B failed");
            ui.add(egui::Label::new(egui::RichText::new(e).color(ui.visuals().error_fg_color)).wrap()).on_hover_text(e);
            ui.end_row();
        }
        if let Some(b) = state.model_b() {
            ui.label("B onto A");
            let text = match &b.fit {
                Ok(f) => format!("scale {:.4}, rotation {:.2}°, rms {:.4} ({} px)", f.sim.scale, f.rotation_deg(), f.rms, f.points),
                Err(e) => e.clone(),
            };
            ui.add(egui::Label::new(text).wrap());
            ui.end_row();
        }
    });
    ui.horizontal(|ui| {
        if ui.button("Choose B…").on_hover_text("B runs on A's preprocessed images after A, with A's backend").clicked() {
            session.pick_model_b();
        }
        if session.model_b.is_some() && ui.button("Clear B").clicked() {
            session.set_model_b(None);
        }
    });
    let s = &mut state.settings.compare;
    ui.checkbox(&mut s.enabled, "compare mode: every view shows A over B");
    egui::ComboBox::from_label("3D layout")
        .selected_text(layout_name(s.layout_3d))
        .show_ui(ui, |ui| {
            for l in [Layout3d::Beside, Layout3d::Overlay] {
                ui.selectable_value(&mut s.layout_3d, l, layout_name(l));
            }
        });
    ui.label("attention diagnostics");
    ui.horizontal(|ui| {
        ui.add(egui::DragValue::new(&mut s.stats_queries).range(0..=100_000).prefix("queries ").custom_formatter(|v, _| if v == 0.0 { "all".into() } else { format!("{v:.0}") }));
        ui.add(egui::DragValue::new(&mut s.stats_radius).range(0.0..=512.0).speed(0.5).prefix("r ").suffix(" px").custom_formatter(|v, _| if v == 0.0 { "1 patch".into() } else { format!("{v:.1}") }));
    });
    ui.horizontal(|ui| {
        ui.label("figure PNG");
        ui.add(egui::DragValue::new(&mut s.figure_size[0]).range(200..=8192).suffix(" px"));
        ui.label("×");
        ui.add(egui::DragValue::new(&mut s.figure_size[1]).range(120..=8192).suffix(" px"));
    });
    intervention(ui, state, session);
    metrics_grid(ui, state);
}

/// B = A's checkpoint, masked: where the key tokens come from, the box tool, the run.
fn intervention(ui: &mut egui::Ui, state: &mut AppState, session: &mut Session) {
    ui.label(egui::RichText::new("intervention: B = A's checkpoint, key tokens masked").strong())
        .on_hover_text("Runs A's checkpoint again on A's inputs with the chosen key tokens left out of every decoder cross-attention (Easi3R's second pass): what does the decoder use this region for?");
    let c = &mut state.settings.compare;
    ui.horizontal(|ui| {
        ui.selectable_value(&mut c.mask_source, MaskSource::Dynamic, "dynamic mask").on_hover_text("the tokens at least half dynamic in the dynamic analysis's masks");
        ui.selectable_value(&mut c.mask_source, MaskSource::Box, "box").on_hover_text("the tokens a box overlaps");
        ui.selectable_value(&mut c.mask_source, MaskSource::Easi3r, "Easi3R").on_hover_text("the tokens at least half dynamic in Easi3R's masks of the selected pair's frames (a sequence with them)");
    });
    if c.mask_source == MaskSource::Box {
        ui.horizontal(|ui| {
            ui.checkbox(&mut state.compare.box_tool, "drag a box on the pair view").on_hover_text("while on, a drag on the pair view draws the box instead of panning");
            if let Some(b) = state.compare.mask_box {
                ui.weak(format!("image {}: ({:.0}, {:.0})–({:.0}, {:.0})", b.view + 1, b.min[0], b.min[1], b.max[0], b.max[1]));
            }
        });
    }
    ui.horizontal(|ui| {
        let idle = !session.ctl.pending();
        let run = ui.add_enabled(idle && state.doc.scene().is_some(), egui::Button::new("Run masked B"));
        if run.clicked() {
            match state.intervention_mask() {
                Ok((mask, what)) => session.run_intervention(state, mask, what),
                Err(e) => session.messages.error(format!("masked model B: {e}")),
            }
        }
        if session.intervention_running() {
            ui.spinner();
        }
        if state.intervention().is_some() && ui.button("Drop masked B").clicked() {
            state.clear_intervention();
        }
    });
}

/// The metrics table, when the pair has ground truth.
fn metrics_grid(ui: &mut egui::Ui, state: &AppState) {
    let Some(Ok(t)) = state.metrics_table() else { return };
    ui.label(egui::RichText::new("metrics vs ground truth").strong());
    let fmt = |v: Option<f64>, d: usize| v.map_or("—".to_string(), |v| format!("{v:.d$}"));
    egui::Grid::new("compare_metrics").num_columns(5).striped(true).show(ui, |ui| {
        for h in ["", "AbsRel", "δ1", "EPE px", "mask IoU"] {
            ui.label(h);
        }
        ui.end_row();
        for (row, (name, color)) in t.rows.iter().zip([("A", A_COLOR), ("B", B_COLOR)]) {
            ui.colored_label(color, name);
            match row {
                Some(m) => {
                    ui.label(fmt(m.abs_rel, 3));
                    ui.label(fmt(m.delta1, 3));
                    ui.label(fmt(m.epe, 2));
                    ui.label(fmt(m.mask_iou, 3));
                }
                None => {
                    ui.weak("analysing…");
                }
            }
            ui.end_row();
        }
    });
}

fn layout_name(l: Layout3d) -> &'static str {
    match l {
        Layout3d::Beside => "beside (two viewports, one camera)",
        Layout3d::Overlay => "overlay (A and B in their colours)",
    }
}

