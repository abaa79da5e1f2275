//! Attention flow (ZeroCo, [`crate::compare::attn_flow`]) of view 1 → view 2 for the selected
//! layer (or the mean), on the colour wheel beside the pointmap flow (needs the reverse run) and
//! the true flow, all at one saturation; with ground truth, AEPE and PCK@1/3/5 of every layer and
//! the mean, and the pointmap flow's EPE, at the diagnostics' tokens. β, reciprocity (with the
//! image-2 → image-1 map of the same pass) and sink suppression are set in the view's top row;
//! each change computes the flow again on the derived lane ([`AppState::attention_flow`]).

use egui::{Color32, ColorImage, Rect, Sense, pos2, vec2};

use super::state::AppState;
use super::state::attention::Derived;
use super::view::{Derive, ViewCommand, ViewLocal};
use super::state::attention::AttnFlow;
use super::widgets::{self, View2d};
use crate::compare::attn_flow::{FlowScore, PCK_PX};
use crate::compare::attn_stats::QuerySample;
use crate::dynamic::flow::flow_to_rgb;
use crate::dynamic::map::{FlowMap, is_finite2};
use crate::pair::query::LayerSel;

/// This view's entry in the table of views ([`super::views`]).
pub const VIEW: super::view::ViewKind = super::view::ViewKind { name: "attn-flow", title: "Attention flow", uses_analysis: true, sequence: false, show };

const HEADER_H: f32 = 18.0;
const FULL_UV: Rect = Rect { min: pos2(0.0, 0.0), max: pos2(1.0, 1.0) };

/// One flow entry of the `[entries, rows, cols, 2]` tensor as a token-resolution map.
fn entry_map(f: &AttnFlow, entry: usize) -> FlowMap {
    let (rows, cols) = (f.flow.shape[1], f.flow.shape[2]);
    let n = rows * cols;
    FlowMap { width: cols, height: rows, data: f.flow.data[entry * n * 2..(entry + 1) * n * 2].chunks_exact(2).map(|p| [p[0], p[1]]).collect() }
}

/// Mean end-point error of `flow` (view-1 pixels) at the scored tokens, where it is defined.
fn epe_at(flow: &FlowMap, samples: &[QuerySample]) -> Option<f64> {
    let errs: Vec<f64> = samples
        .iter()
        .filter_map(|s| {
            let f = flow.get(s.pixel[0], s.pixel[1]);
            let g = [s.target[0] - s.pixel[0] as f32, s.target[1] - s.pixel[1] as f32];
            is_finite2(f).then(|| ((f[0] - g[0]) as f64).hypot((f[1] - g[1]) as f64))
        })
        .collect();
    (!errs.is_empty()).then(|| errs.iter().sum::<f64>() / errs.len() as f64)
}

fn score_text(name: &str, s: &FlowScore) -> String {
    let pck = PCK_PX.iter().zip(s.pck).map(|(k, p)| format!("PCK@{k:.0} {:.0}%", p * 100.0)).collect::<Vec<_>>().join(" ");
    format!("{name}: AEPE {:.2} px · {pck}", s.aepe)
}

/// The slider's name for β (tests find it by it).
pub const BETA_LABEL: &str = "β";

/// β (logarithmic, 10⁻⁵ … 1), reciprocity and sink suppression.
fn controls(ui: &mut egui::Ui, state: &AppState) -> Option<ViewCommand> {
    let mut flow = state.settings.attn_flow;
    let s = &mut flow;
    ui.horizontal(|ui| {
        ui.add(egui::Slider::new(&mut s.beta, 1e-5..=1.0).logarithmic(true).text(BETA_LABEL).custom_formatter(|v, _| format!("{v:.1e}")))
            .on_hover_text("soft-argmax temperature: softmax(A/β); small β is close to the argmax");
        ui.checkbox(&mut s.reciprocity, "reciprocity").on_hover_text("average with the transposed image-2 → image-1 map of the same pass");
        ui.checkbox(&mut s.sink, "sink").on_hover_text("set each layer map's key-token-0 column to its minimum (the attention sink)");
    });
    (flow != state.settings.attn_flow).then_some(ViewCommand::SetFlowSettings(flow))
}

pub fn show(ui: &mut egui::Ui, state: &AppState, local: &mut ViewLocal) -> Vec<ViewCommand> {
    let mut out = Vec::new();
    let Some(scene) = state.doc.scene().cloned() else {
        widgets::placeholder(ui, "No reconstruction yet.");
        return out;
    };
    out.extend(controls(ui, state));
    let status = state.attention_flow_status();
    if matches!(status, Derived::Computing) {
        out.push(ViewCommand::Derive(Derive::AttentionFlow));
    }
    let Some(af) = status.ready_or_placeholder(ui, "attention flow") else { return out };
    let layers = af.flow.shape[0] - 1;
    let entry = match state.settings.layer {
        LayerSel::Layer(l) if l < layers => l,
        _ => layers,
    };
    let entry_name = |e: usize| if e == layers { "layer mean".to_string() } else { format!("layer {}", e + 1) };
    let attn = entry_map(&af, entry);
    let d = state.doc.dynamic();
    let pointmap = d.and_then(|d| d.flow(0)).cloned();
    let truth = d.and_then(|d| d.gt()).map(|g| g.flows[0].clone());
    // One saturation for every wheel: the analysis's (pointmap and camera flow), else the
    // attention flow's largest vector.
    let radius = d.map(|d| d.result.flow_radius(0)).unwrap_or_else(|| attn.data.iter().map(|f| f[0].hypot(f[1])).fold(1.0, f32::max));
    let analysis = d.map(|d| d.result.id);

    let rect = ui.available_rect_before_wrap();
    ui.allocate_rect(rect, Sense::hover());
    let text = ui.visuals().text_color();
    let o = af.options;
    let header = format!(
        "ZeroCo flow 1->2 · {} · heads averaged, β {}{}{} · wheel {radius:.1} px",
        entry_name(entry),
        o.beta,
        if o.reciprocity { ", reciprocity" } else { "" },
        if o.sink { ", sink suppressed" } else { "" }
    );
    ui.painter().text(rect.min, egui::Align2::LEFT_TOP, header, egui::FontId::proportional(12.0), text);

    // Columns: image 1, attention flow, pointmap flow, true flow (with ground truth); the scores below.
    let ncols = if truth.is_some() { 4 } else { 3 };
    let lines = match &af.scored {
        Some(Ok((scores, _))) => scores.len() + 1,
        Some(Err(_)) => 1,
        None => 1,
    };
    let text_h = (lines as f32 * 14.0 + 4.0).min(rect.height() * 0.5);
    let row = Rect::from_min_max(pos2(rect.min.x, rect.min.y + HEADER_H), pos2(rect.max.x, rect.max.y - text_h));
    let w = row.width() / ncols as f32;
    let ctx = ui.ctx().clone();
    let size = scene.sizes[0];
    for c in 0..ncols {
        let area = Rect::from_min_size(pos2(row.min.x + c as f32 * w, row.min.y), vec2(w - 4.0, row.height()));
        let img = widgets::image_rect(Rect::from_min_max(pos2(area.min.x, area.min.y + 14.0), area.max), size, &View2d::default());
        let painter = ui.painter_at(area);
        let title = ["image 1", "attention flow 1->2", "pointmap flow 1->2", "true flow 1->2"][c];
        painter.text(area.min, egui::Align2::LEFT_TOP, title, egui::FontId::proportional(11.0), text);
        let flow = match c {
            0 => {
                super::view_pair::draw_image(&ctx, &painter, local, &scene, 0, img);
                continue;
            }
            1 => &attn,
            2 => match &pointmap {
                Some(f) => f,
                None => {
                    let why = if analysis.is_some() { super::view_dynamic::NEEDS_REVERSE } else { "needs the dynamic analysis" };
                    super::view_dynamic::empty_tile(&painter, img, why);
                    continue;
                }
            },
            _ => truth.as_ref().expect("the true-flow column is there with ground truth"),
        };
        let key = (scene.id, c, entry, radius.to_bits(), analysis, o.beta.to_bits(), o.reciprocity, o.sink);
        let tex = local.textures.get(&ctx, &format!("attn_flow{c}"), key, || ColorImage::from_rgb([flow.width, flow.height], &flow_to_rgb(flow, Some(radius))));
        painter.image(tex, img, FULL_UV, Color32::WHITE);
    }

    let mut y = row.max.y + 2.0;
    let mut line = |s: String, color: Color32| {
        ui.painter().text(pos2(rect.min.x, y), egui::Align2::LEFT_TOP, s, egui::FontId::proportional(11.0), color);
        y += 14.0;
    };
    match &af.scored {
        None => line("no ground-truth flow: no AEPE/PCK (open a synthetic pair, assets/synthetic)".into(), text),
        Some(Err(e)) => line(format!("no scores: {e}"), text),
        Some(Ok((scores, samples))) => {
            let pm = pointmap.as_ref().and_then(|f| epe_at(f, samples)).map_or("— (needs the reverse run)".to_string(), |e| format!("{e:.2} px"));
            line(format!("{} query tokens of image 1 with a true match · pointmap flow EPE there: {pm}", samples.len()), text);
            for (e, s) in scores.iter().enumerate() {
                let color = if e == entry { Color32::from_rgb(255, 230, 60) } else { text };
                line(score_text(&entry_name(e), s), color);
            }
        }
    }
    out
}
