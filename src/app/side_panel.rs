//! The side panel: model and pair info (the checkpoint loaded — never one that failed or is only
//! chosen for the next run — its family, the backend and how `auto` chose it, the loader's
//! warnings, resolution, timings), the run controls with progress and cancel, the settings grouped by view, and the dynamic scene:
//! τ and t sliders (thresholds only), the estimated focal and pose with PnP inliers, and how
//! they compare with the ground truth when the pair has it. Every control here changes only
//! what is drawn, never the network's result (only "both orders" asks for the reverse run).

use crate::pair::query::{HeadSel, LayerSel, num_heads, num_layers};
use super::session::Session;
use crate::dynamic::pair_analysis::{DynamicState, MaskKind, rotation_angle_axis};
use super::widgets::{short, value};
use super::controller::backend_name;
use super::state::{AppState, MatchSource, Overlay};
use crate::engine::BackendChoice;
use crate::render::colormap::Colormap;
use crate::render::points::ColorMode;

pub fn show(ui: &mut egui::Ui, state: &mut AppState, session: &mut Session) {
    egui::ScrollArea::vertical().show(ui, |ui| {
        model_section(ui, state, session);
        ui.separator();
        if state.doc.sequence().is_some() {
            sequence_section(ui, state, session);
            ui.separator();
        }
        view3d_section(ui, state);
        ui.separator();
        view2d_section(ui, state);
        ui.separator();
        attention_section(ui, state);
        ui.separator();
        matches_section(ui, state);
        ui.separator();
        dynamic_section(ui, state, session);
        ui.separator();
        super::compare_panel::show(ui, state, session);
    });
}

/// The "checkpoint" row: the one loaded, or that none is.
pub fn checkpoint_label(session: &Session) -> String {
    session.engine.as_ref().map_or_else(|| "— (none loaded)".to_string(), |e| short(&e.spec))
}

/// The "next run" row, when the next run loads another checkpoint or backend than the one loaded.
pub fn next_run_label(session: &Session) -> Option<String> {
    let key = session.model_key()?;
    let same = session.engine.as_ref().is_some_and(|e| e.spec == key.spec && e.backend == key.backend);
    (!same).then(|| format!("{} on {} (loads on Run)", short(&key.spec), backend_name(key.backend)))
}

fn model_section(ui: &mut egui::Ui, state: &mut AppState, session: &mut Session) {
    ui.heading("Model & pair");
    egui::Grid::new("model_grid").num_columns(2).show(ui, |ui| {
        ui.label("checkpoint");
        match &session.engine {
            Some(e) => value(ui, &checkpoint_label(session), &e.spec),
            None => {
                ui.label(checkpoint_label(session));
            }
        }
        ui.end_row();
        if let (Some(next), Some(key)) = (next_run_label(session), session.model_key()) {
            ui.label("next run");
            value(ui, &next, &key.spec);
            ui.end_row();
        }
        if let Some(e) = &session.engine {
            ui.label("family");
            ui.label(&e.family);
            ui.end_row();
            ui.label("engine");
            value(ui, &e.description, &e.description);
            ui.end_row();
            if let Some(note) = &e.choice_note {
                ui.label("backend choice");
                value(ui, note, note);
                ui.end_row();
            }
        }
        ui.label("render adapter");
        match &session.adapter {
            Some(a) => value(ui, a, a),
            None => {
                ui.label("—");
            }
        }
        ui.end_row();
        for v in 0..2 {
            ui.label(format!("image {}", v + 1));
            match &session.images[v] {
                Some(p) => {
                    let full = p.display().to_string();
                    value(ui, &short(&full), &full);
                }
                None => {
                    ui.label("—");
                }
            }
            ui.end_row();
        }
        if let Some(scene) = state.doc.scene() {
            ui.label("resolution");
            ui.label(format!("{}×{} / {}×{}", scene.sizes[0].0, scene.sizes[0].1, scene.sizes[1].0, scene.sizes[1].1));
            ui.end_row();
            ui.label("result from");
            value(ui, &short(&scene.info.source), &scene.info.source);
            ui.end_row();
            for (stage, ms) in &scene.info.timings {
                ui.label(stage);
                ui.label(format!("{ms:.0} ms"));
                ui.end_row();
            }
        }
    });
    if let Some(e) = session.engine.as_ref().filter(|e| !e.warnings.is_empty()) {
        egui::CollapsingHeader::new(format!("{} loader warning{}", e.warnings.len(), if e.warnings.len() == 1 { "" } else { "s" }))
            .default_open(true)
            .show(ui, |ui| {
                for w in &e.warnings {
                    ui.add(egui::Label::new(egui::RichText::new(w).weak()).wrap());
                }
            });
    }
    ui.horizontal_wrapped(|ui| {
        // The labels go before the boxes; `labelled_by` names the boxes for screen readers.
        let label = ui.label("backend");
        egui::ComboBox::from_id_salt("backend")
            .selected_text(backend_name(session.backend))
            .show_ui(ui, |ui| {
                for b in [BackendChoice::Auto, BackendChoice::Cpu, BackendChoice::Gpu] {
                    ui.selectable_value(&mut session.backend, b, backend_name(b));
                }
            })
            .response
            .labelled_by(label.id);
        let label = ui.label("size");
        egui::ComboBox::from_id_salt("size")
            .selected_text(session.size.map_or("checkpoint".to_string(), |s| s.to_string()))
            .show_ui(ui, |ui| {
                ui.selectable_value(&mut session.size, None, "checkpoint");
                ui.selectable_value(&mut session.size, Some(512), "512");
                ui.selectable_value(&mut session.size, Some(224), "224");
            })
            .response
            .labelled_by(label.id);
    });
    if ui.button("Open images, checkpoint or prediction…").clicked() {
        session.pick_files();
    }
    ui.horizontal_wrapped(|ui| {
        if ui.button("Open sequence…").on_hover_text("a folder of frames (reconstructed with the checkpoint), or a `d2viz reconstruct` output folder").clicked() {
            session.pick_sequence();
        }
        let label = ui.label("graph");
        egui::ComboBox::from_id_salt("scene_graph")
            .selected_text(session.graph.to_string())
            .show_ui(ui, |ui| {
                use crate::scene::SceneGraph;
                for g in [SceneGraph::Complete, SceneGraph::SlidingWindow { size: 3, cyclic: false }, SceneGraph::LogWindow { size: 3, cyclic: false }, SceneGraph::OneRef { reference: 0 }] {
                    let name = g.to_string();
                    ui.selectable_value(&mut session.graph, g, name);
                }
            })
            .response
            .labelled_by(label.id);
    });
    if let Some(f) = &session.frames {
        ui.weak(format!("sequence of {} frames from {}", f.len(), f[0].parent().map_or(String::new(), |p| short(&p.display().to_string()))));
    }
    if let Some(p) = session.progress.clone() {
        ui.add(egui::ProgressBar::new(p.fraction.clamp(0.0, 1.0)).text(p.stage).animate(true));
        if ui.button("Cancel").clicked() {
            session.cancel(state);
        }
    } else if ui.add_enabled(session.can_run(), egui::Button::new("Run")).clicked() {
        session.run();
    }
}

/// The sequence: source, frames, pairs, and the 4D scene's controls.
fn sequence_section(ui: &mut egui::Ui, state: &mut AppState, session: &mut Session) {
    use super::document::FrameShow;
    let no_attention = state.doc.scene().is_some_and(|s| num_layers(&s.pred) == 0);
    if no_attention
        && let Some(p) = state.doc.sequence().and_then(|s| s.data.pairs.get(s.selected?))
    {
        let label = format!("Compute attention of pair ({}, {})", p.i, p.j);
        if ui.add_enabled(session.model.is_some() && session.progress.is_none(), egui::Button::new(label)).on_hover_text("runs the pair again with the checkpoint, keeping q/k (progress and Cancel above)").clicked() {
            session.pair_attention(state);
        }
    }
    let point_size = &mut state.settings.point_size;
    let raw = state.settings.conf_threshold;
    let Some(seq) = state.doc.sequence_mut() else { return };
    ui.heading("Sequence");
    ui.weak(format!("{} · {} frames · {} pairs", short(&seq.data.source), seq.data.num_frames(), seq.data.pairs.len()));
    if let Some(p) = &seq.data.pending {
        ui.weak(match (p.stopped, p.pairs.len()) {
            (true, left) => format!("not aligned: the run stopped with {left} pairs not run"),
            (false, 0) => "aligning…".to_string(),
            (false, left) => format!("running: {left} pairs to go, then the alignment"),
        });
    }
    ui.horizontal(|ui| {
        ui.selectable_value(&mut seq.show, FrameShow::FourD, "4D").on_hover_text("static points of every frame, dynamic points of this frame");
        ui.selectable_value(&mut seq.show, FrameShow::All, "all frames");
        ui.selectable_value(&mut seq.show, FrameShow::Current, "this frame");
    });
    let mut by_percentile = seq.conf_percentile.is_some();
    ui.horizontal(|ui| {
        ui.checkbox(&mut by_percentile, "confidence by percentile");
        if by_percentile != seq.conf_percentile.is_some() {
            seq.conf_percentile = by_percentile.then_some(30.0);
        }
    });
    if let Some(p) = &mut seq.conf_percentile {
        ui.add(egui::Slider::new(p, 0.0..=99.0).text("percentile"));
        ui.weak(format!("conf > {:.2}", seq.data.conf_percentile(*p)));
    } else {
        ui.weak(format!("conf > {raw:.2} (the 3D slider below)"));
    }
    ui.add(egui::Slider::new(point_size, 0.5..=8.0).text("point size"));
    ui.horizontal(|ui| {
        ui.checkbox(&mut seq.show_trajectory, "trajectory");
        ui.checkbox(&mut seq.show_frusta, "frusta");
    });
}

fn view3d_section(ui: &mut egui::Ui, state: &mut AppState) {
    ui.heading("3D");
    let s = &mut state.settings;
    ui.add(egui::Slider::new(&mut s.conf_threshold, 1.0..=20.0).text("conf > (raw)").logarithmic(true));
    ui.add(egui::Slider::new(&mut s.point_size, 0.5..=8.0).text("point size (px)"));
    egui::ComboBox::from_label("colour by").selected_text(s.color_mode.name()).show_ui(ui, |ui| {
        for m in ColorMode::ALL {
            ui.selectable_value(&mut s.color_mode, m, m.name());
        }
    });
    colormap_combo(ui, &mut s.colormap);
    ui.horizontal(|ui| {
        ui.checkbox(&mut s.show_view[0], "view 1");
        ui.checkbox(&mut s.show_view[1], "view 2");
        ui.checkbox(&mut s.show_frusta, "cameras");
    });
    ui.horizontal(|ui| {
        if ui.button("Fit").on_hover_text("F").clicked()
            && let Some(scene) = state.doc.scene()
        {
            state.camera.fit(scene.bounds);
        }
        if ui.button("Reset").clicked()
            && let Some(scene) = state.doc.scene()
        {
            state.camera = crate::render::camera::OrbitCamera::looking_at(scene.bounds, 0.0, 0.0, 1.0);
            state.camera.fit(scene.bounds);
        }
    });
}

fn colormap_combo(ui: &mut egui::Ui, cmap: &mut Colormap) {
    egui::ComboBox::from_label("colour map").selected_text(cmap.name()).show_ui(ui, |ui| {
        for c in Colormap::ALL {
            ui.selectable_value(cmap, c, c.name());
        }
    });
}

fn view2d_section(ui: &mut egui::Ui, state: &mut AppState) {
    ui.heading("2D");
    let masks: Vec<String> = state.doc.scene().map_or(Vec::new(), |s| s.extras.masks.iter().filter(|m| m.view == 0).map(|m| m.name.clone()).collect());
    let layers: Vec<MaskKind> = state.doc.dynamic().map_or(Vec::new(), |d| MaskKind::ALL.into_iter().filter(|&k| d.has(k)).collect());
    let s = &mut state.settings;
    let name = |o: Overlay| match o {
        Overlay::None => "none".to_string(),
        Overlay::Confidence => "confidence".to_string(),
        Overlay::Depth => "depth".to_string(),
        Overlay::Mask(i) => masks.get(i).cloned().unwrap_or_else(|| format!("mask {}", i + 1)),
        Overlay::Dynamic(k) => k.name().to_string(),
    };
    egui::ComboBox::from_label("overlay").selected_text(name(s.overlay)).show_ui(ui, |ui| {
        let fixed = [Overlay::None, Overlay::Confidence, Overlay::Depth];
        for o in fixed.into_iter().chain(layers.iter().map(|&k| Overlay::Dynamic(k))).chain((0..masks.len()).map(Overlay::Mask)) {
            ui.selectable_value(&mut s.overlay, o, name(o));
        }
    });
    ui.add(egui::Slider::new(&mut s.overlay_opacity, 0.0..=1.0).text("overlay opacity"));
    if ui.button("Reset zoom").clicked() {
        state.view2d = Default::default();
    }
}

fn attention_section(ui: &mut egui::Ui, state: &mut AppState) {
    ui.heading("Attention");
    let (layers, heads) = state.doc.scene().map_or((0, 0), |s| (num_layers(&s.pred), num_heads(&s.pred)));
    let s = &mut state.settings;
    let lname = |l: LayerSel| match l {
        LayerSel::Layer(i) => format!("layer {}", i + 1),
        LayerSel::Mean => "mean of layers".into(),
    };
    egui::ComboBox::from_label("layer").selected_text(lname(s.layer)).show_ui(ui, |ui| {
        for l in (0..layers).map(LayerSel::Layer).chain([LayerSel::Mean]) {
            ui.selectable_value(&mut s.layer, l, lname(l));
        }
    });
    let hname = |h: HeadSel| match h {
        HeadSel::Head(i) => format!("head {}", i + 1),
        HeadSel::Mean => "mean of heads".into(),
    };
    let before = s.head;
    egui::ComboBox::from_label("head").selected_text(hname(s.head)).show_ui(ui, |ui| {
        for h in (0..heads).map(HeadSel::Head).chain([HeadSel::Mean]) {
            ui.selectable_value(&mut s.head, h, hname(h));
        }
    });
    ui.add(egui::Slider::new(&mut s.attention_opacity, 0.0..=1.0).text("heatmap opacity"));
    if s.head != before {
        state.update_query();
    }
    match state.query {
        Some(q) => {
            ui.label(format!("query: image {} ({}, {}){}", q.view + 1, q.x, q.y, if q.pinned { ", pinned (Esc clears)" } else { "" }));
        }
        None => {
            ui.weak("hover a pixel or a 3D point; click pins, Esc clears");
        }
    }
}

fn matches_section(ui: &mut egui::Ui, state: &mut AppState) {
    ui.heading("Correspondences");
    let s = &mut state.settings;
    egui::ComboBox::from_label("source")
        .selected_text(source_name(s.match_source))
        .show_ui(ui, |ui| {
            for m in [MatchSource::NearestNeighbours, MatchSource::Attention, MatchSource::Both] {
                ui.selectable_value(&mut s.match_source, m, source_name(m));
            }
        });
    ui.add(egui::Slider::new(&mut s.match_count, 1..=500).text("count").logarithmic(true));
    ui.checkbox(&mut s.matches_in_3d, "show in 3D");
}

/// The τ slider's label (tests find the slider by it).
pub const TAU_LABEL: &str = "τ dynamic (px)";
pub const T_LABEL: &str = "t occlusion (px)";

fn dynamic_section(ui: &mut egui::Ui, state: &mut AppState, session: &mut Session) {
    ui.heading("Dynamic scene");
    let s = &mut state.settings;
    ui.checkbox(&mut s.dynamic, "analyse: pose, flow, dynamic and occlusion masks");
    ui.add_enabled_ui(s.dynamic, |ui| {
        ui.checkbox(&mut s.both_orders, "both orders (runs the network again, images swapped)");
        ui.add(egui::Slider::new(&mut s.tau, 0.25..=100.0).logarithmic(true).text(TAU_LABEL));
        ui.add(egui::Slider::new(&mut s.occlusion_t, 0.1..=30.0).logarithmic(true).text(T_LABEL));
        ui.add(egui::Slider::new(&mut s.mask_opacity, 0.0..=1.0).text("mask opacity"));
    });
    if !s.dynamic {
        return;
    }
    state.sync_dynamic();
    match state.doc.dynamic() {
        Some(d) => pose_grid(ui, d),
        None => {
            ui.weak(state.doc.dynamic_note().unwrap_or("no result yet"));
        }
    }
    if state.doc.scene().is_some() && !session.busy() && ui.button("Analyse again").clicked() {
        session.reanalyse(state);
    }
}

/// Focal, pose and mask counts of an analysis, and the comparison with the ground truth.
pub fn pose_grid(ui: &mut egui::Ui, d: &DynamicState) {
    let g = d.geometry();
    let (angle, axis) = rotation_angle_axis(&g.t_21);
    let t = g.t_21.translation.vector;
    egui::Grid::new("pose_grid").num_columns(2).show(ui, |ui| {
        ui.label("focal 1");
        ui.label(format!("{:.1} px", g.focal1));
        ui.end_row();
        ui.label("focal 2");
        ui.label(g.focal2.map_or_else(|| format!("{:.1} px (= focal 1, one order)", g.focal1), |f| format!("{f:.1} px")));
        ui.end_row();
        ui.label("T_21 rotation");
        ui.label(format!("{angle:.2}° about ({:.2}, {:.2}, {:.2})", axis[0], axis[1], axis[2]));
        ui.end_row();
        ui.label("T_21 translation");
        ui.label(format!("({:.3}, {:.3}, {:.3}), |t| {:.3}", t.x, t.y, t.z, t.norm()));
        ui.end_row();
        ui.label("PnP inliers");
        ui.label(if g.pnp_ok { format!("{} of {}", g.pnp_inliers, g.pnp_points) } else { format!("failed ({} points): identity pose", g.pnp_points) });
        ui.end_row();
        for v in 0..2 {
            ui.label(format!("view {}", v + 1));
            let count = |m: Option<&crate::dynamic::map::Mask>| m.map_or("—".to_string(), |m| m.count().to_string());
            ui.label(format!("{} dynamic, {} occluded px", count(d.dynamic(v)), count(d.occlusion(v))));
            ui.end_row();
        }
        ui.label("analysis");
        ui.label(format!("{:.0} ms{}", d.result.millis, if d.result.both_orders { ", both orders" } else { ", one order" }));
        ui.end_row();
    });
    if let (Some(gt), Some(c)) = (d.gt(), d.comparison) {
        ui.label(egui::RichText::new("ground truth").strong());
        egui::Grid::new("gt_grid").num_columns(2).show(ui, |ui| {
            ui.label("focal 1 / 2");
            ui.label(format!("{:.1} / {:.1} px", gt.focal[0], gt.focal[1]));
            ui.end_row();
            let (ga, _) = rotation_angle_axis(&gt.t_21);
            ui.label("rotation");
            ui.label(format!("{ga:.2}°, error {:.3}°", c.rotation_deg));
            ui.end_row();
            ui.label("translation direction");
            ui.label(format!("error {:.2}°", c.translation_direction_deg));
            ui.end_row();
            let iou = |x: [Option<f64>; 2]| x.map(|i| i.map_or("—".to_string(), |i| format!("{i:.3}"))).join(" / ");
            ui.label("dynamic IoU 1 / 2");
            ui.label(iou(c.dynamic_iou));
            ui.end_row();
            ui.label("occlusion IoU 1 / 2");
            ui.label(iou(c.occlusion_iou));
            ui.end_row();
        });
        if !gt.true_masks {
            ui.weak("true masks: SDAP's from the ground truth (τ 3, t 1)");
        }
    }
}

fn source_name(m: MatchSource) -> &'static str {
    match m {
        MatchSource::NearestNeighbours => "reciprocal 3D NN",
        MatchSource::Attention => "attention argmax",
        MatchSource::Both => "both",
    }
}
