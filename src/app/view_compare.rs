//! The comparison of model A with model B on the pair: how B's points map onto A's (the
//! similarity fitted on confident pixels), the difference maps of each view — depth A, depth B
//! after the least-squares scale, their difference, confidence A − B, dynamic mask A xor B — and,
//! for the query, both models' matches in the other image with the distance between them and
//! the attention A − B of the chosen layer and head, then the metrics table against ground truth.
//! Differences use a diverging scale (B larger: blue, A larger: red, equal: neutral) over
//! ±the 98th percentile of |Δ|; with A = B every difference tile is uniformly neutral.
//! Hovering a tile moves the query like hovering the image.

use std::sync::Arc;

use egui::{Color32, ColorImage, Rect, Sense, Stroke, pos2, vec2};

use super::widgets::{A_COLOR, B_COLOR};
use crate::compare::model_b::{DiffMaps, XorMasks, match_distance, model_name};
use crate::pair::DocId;
use crate::pair::PairModel;
use super::state::AppState;
use super::view::{Derive, ViewCommand, ViewLocal};
use super::widgets::View2d;
use super::widgets::{self, QUERY_COLOR};

/// This view's entry in the table of views ([`super::views`]).
pub const VIEW: super::view::ViewKind = super::view::ViewKind { name: "compare", title: "Compare A | B", uses_analysis: true, sequence: false, show };

/// Colour of pixels where the two models' dynamic masks disagree.
pub const XOR_COLOR: Color32 = Color32::from_rgb(240, 70, 220);

/// The colour of `v` on a diverging scale over `±range`: red for positive, blue for negative,
/// `neutral` at 0; NaN is [`widgets::MASK_BACKGROUND`].
pub fn diverging(v: f32, range: f32, neutral: Color32) -> Color32 {
    if !v.is_finite() {
        return widgets::MASK_BACKGROUND;
    }
    let t = (v / range.max(f32::MIN_POSITIVE)).clamp(-1.0, 1.0);
    let end = if t >= 0.0 { Color32::from_rgb(235, 70, 50) } else { Color32::from_rgb(60, 120, 240) };
    neutral.lerp_to_gamma(end, t.abs())
}

pub fn diverging_image(values: &[f32], size: (usize, usize), range: f32) -> ColorImage {
    let pixels = values.iter().map(|&v| diverging(v, range, Color32::from_gray(40))).collect();
    ColorImage { size: [size.0, size.1], source_size: egui::Vec2::new(size.0 as f32, size.1 as f32), pixels }
}

/// A diverging legend bar `−range … 0 … +range` at the bottom of `area`.
fn diverging_legend(painter: &egui::Painter, area: Rect, range: f32, unit: &str) {
    let bar = Rect::from_min_size(pos2(area.min.x, area.max.y - 9.0), vec2(area.width().min(120.0), 7.0));
    let n = 32;
    for i in 0..n {
        let t = (i as f32 + 0.5) / n as f32 * 2.0 - 1.0;
        let x0 = bar.min.x + i as f32 / n as f32 * bar.width();
        painter.rect_filled(Rect::from_min_max(pos2(x0, bar.min.y), pos2(x0 + bar.width() / n as f32 + 0.5, bar.max.y)), 0.0, diverging(t * range, range, Color32::from_gray(40)));
    }
    painter.text(bar.right_center() + vec2(4.0, 0.0), egui::Align2::LEFT_CENTER, format!("±{}{unit}", widgets::fmt_value(range)), egui::FontId::proportional(10.0), Color32::from_gray(200));
}

/// One tile of the grid: a title, the image fitted below it, an optional legend line.
struct Tile<'a> {
    title: String,
    view: usize,
    texture: egui::TextureId,
    /// Value under the cursor, for the hover text.
    value: Box<dyn Fn(usize, usize) -> String + 'a>,
    legend: Option<(f32, &'static str)>,
}

/// The difference maps and what they were computed from (A's and B's results).
#[derive(Default)]
struct Diffs(Option<((DocId, DocId), Arc<DiffMaps>)>);

/// The masks A xor B and what they were computed from (A's and B's mask generations).
#[derive(Default)]
struct Xor(Option<((u64, u64), XorMasks)>);

pub fn show(ui: &mut egui::Ui, state: &AppState, local: &mut ViewLocal) -> Vec<ViewCommand> {
    let mut out = Vec::new();
    let Some(a) = state.doc.scene().cloned() else {
        widgets::placeholder(ui, "No reconstruction yet.");
        return out;
    };
    let Some(b) = state.model_b().cloned() else {
        widgets::placeholder(ui, "No model B: choose a second checkpoint in the side panel (or `--model-b`) to compare it with A.");
        return out;
    };
    let rect = ui.available_rect_before_wrap();
    ui.allocate_rect(rect, Sense::hover());
    let text = ui.visuals().text_color();
    let painter = ui.painter_at(rect);
    widgets::model_label(ui, Rect::from_min_size(rect.min, vec2(rect.width() / 2.0, 16.0)), A_COLOR, &format!("A · {}", model_name(&a)));
    widgets::model_label(ui, Rect::from_min_size(rect.min + vec2(rect.width() / 2.0, 0.0), vec2(rect.width() / 2.0, 16.0)), B_COLOR, &format!("B · {}", model_name(&b.scene)));
    let Some(key) = state.diff_key() else { return out };
    let diffs = local.memo::<Diffs>();
    let d = match &diffs.0 {
        Some((k, d)) if *k == key => d.clone(),
        _ => match state.diff_maps() {
            Some(d) => diffs.0.insert((key, Arc::new(d))).1.clone(),
            None => return out,
        },
    };
    let fit = match &b.fit {
        Ok(f) => format!(
            "B onto A: scale {:.4}, rotation {:.2}°, |t| {:.3}, fitted on {} {} px, rms {} · depth scale s = {}",
            f.sim.scale,
            f.rotation_deg(),
            f.sim.translation.norm(),
            f.points,
            if f.confident { "confident" } else { "(no confident: all finite)" },
            widgets::fmt_value(f.rms as f32),
            d.scale.map_or("—".into(), |s| format!("{s:.4}"))
        ),
        Err(e) => format!("B onto A: no similarity ({e})"),
    };
    painter.text(rect.min + vec2(0.0, 17.0), egui::Align2::LEFT_TOP, fit, egui::FontId::proportional(11.0), text);

    let top = rect.min.y + 34.0;
    let bottom_h = ((rect.max.y - top) * 0.34).max(60.0);
    let grid = Rect::from_min_max(pos2(rect.min.x, top), pos2(rect.max.x, rect.max.y - bottom_h - 4.0));
    let lower = Rect::from_min_max(pos2(rect.min.x, rect.max.y - bottom_h), rect.max);
    let xor = state.xor_key().and_then(|key| {
        let memo = local.memo::<Xor>();
        match &memo.0 {
            Some((k, x)) if *k == key => Some(x.clone()),
            _ => state.dynamic_xor().map(|x| memo.0.insert((key, x)).1.clone()),
        }
    });
    let ctx = ui.ctx().clone();
    let cols = 5;
    let cell = vec2(grid.width() / cols as f32, grid.height() / 2.0);
    for v in 0..2 {
        let size = a.sizes[v];
        let tiles = view_tiles(state, local, &ctx, &a, &b.scene, &d, xor.as_ref().and_then(|x| x[v].clone()), v);
        for (c, t) in tiles.into_iter().enumerate() {
            let area = Rect::from_min_size(grid.min + vec2(c as f32 * cell.x, v as f32 * cell.y), cell).shrink(2.0);
            draw_tile(ui, state, &t, area, size, c, &mut out);
        }
    }
    query_panel(ui, state, local, &a, &b.scene, lower, &mut out);
    out
}

#[allow(clippy::too_many_arguments)]
fn view_tiles<'a>(state: &AppState, local: &mut ViewLocal, ctx: &egui::Context, a: &'a PairModel, b: &'a PairModel, d: &'a DiffMaps, xor: Option<crate::dynamic::map::Mask>, v: usize) -> Vec<Tile<'a>> {
    let size = a.sizes[v];
    let (gen_a, gen_b) = (a.cloud.generation, b.cloud.generation);
    let cmap = state.settings.colormap;
    let s = d.scale.unwrap_or(1.0) as f32;
    let depth_a = local.textures.get(ctx, &format!("cmp_depth_a{v}"), (gen_a, cmap), || widgets::map_image(&a.depth_map(v), size, cmap, a.depth_range, 255));
    let depth_b = local.textures.get(ctx, &format!("cmp_depth_b{v}"), (gen_a, gen_b, cmap), || {
        let scaled: Vec<f32> = b.depth_map(v).iter().map(|z| z * s).collect();
        widgets::map_image(&scaled, size, cmap, a.depth_range, 255)
    });
    let dd = local.textures.get(ctx, &format!("cmp_ddepth{v}"), (gen_a, gen_b), || diverging_image(&d.depth[v], size, d.depth_range));
    let dc = local.textures.get(ctx, &format!("cmp_dconf{v}"), (gen_a, gen_b), || diverging_image(&d.conf[v], size, d.conf_range));
    let w = size.0;
    let mut tiles = vec![
        Tile { title: format!("depth A · view {}", v + 1), view: v, texture: depth_a, value: Box::new(move |x, y| widgets::fmt_value(a.point(v, x, y)[2])), legend: None },
        Tile { title: "s · depth B".into(), view: v, texture: depth_b, value: Box::new(move |x, y| widgets::fmt_value(b.point(v, x, y)[2] * s)), legend: None },
        Tile { title: "depth A − s·B".into(), view: v, texture: dd, value: Box::new(move |x, y| widgets::fmt_value(d.depth[v][y * w + x])), legend: Some((d.depth_range, "")) },
        Tile { title: "confidence A − B".into(), view: v, texture: dc, value: Box::new(move |x, y| widgets::fmt_value(d.conf[v][y * w + x])), legend: Some((d.conf_range, "")) },
    ];
    let Some(m) = xor else {
        let tex = local.textures.get(ctx, &format!("cmp_xor{v}"), (gen_a, gen_b, "none"), || widgets::mask_tile_image(&vec![0.0; size.0 * size.1], size, XOR_COLOR));
        let why = if state.doc.dynamic().is_none() || state.b_dynamic().is_none() { "analysing" } else { "one order" };
        tiles.push(Tile { title: format!("dynamic A xor B: — ({why})"), view: v, texture: tex, value: Box::new(|_, _| "—".into()), legend: None });
        return tiles;
    };
    let key = (gen_a, gen_b, state.doc.dynamic().map(|d| d.generation), state.b_dynamic().map(|d| d.generation));
    let values: Vec<f32> = m.data.iter().map(|&x| x as u8 as f32).collect();
    let count = m.count();
    let tex = local.textures.get(ctx, &format!("cmp_xor{v}"), key, || widgets::mask_tile_image(&values, size, XOR_COLOR));
    tiles.push(Tile {
        title: format!("dynamic A xor B · {count} px"),
        view: v,
        texture: tex,
        value: Box::new(move |x, y| if *m.get(x, y) { "differ".into() } else { "agree".into() }),
        legend: None,
    });
    tiles
}

fn draw_tile(ui: &mut egui::Ui, state: &AppState, t: &Tile<'_>, area: Rect, size: (usize, usize), c: usize, out: &mut Vec<ViewCommand>) {
    let painter = ui.painter_at(area);
    painter.text(area.min, egui::Align2::LEFT_TOP, &t.title, egui::FontId::proportional(11.0), ui.visuals().text_color());
    let legend_h = if t.legend.is_some() { 11.0 } else { 0.0 };
    let img_area = Rect::from_min_max(area.min + vec2(0.0, 14.0), pos2(area.max.x, area.max.y - legend_h));
    let img = widgets::image_rect(img_area, size, &View2d::default());
    painter.image(t.texture, img, Rect::from_min_max(pos2(0.0, 0.0), pos2(1.0, 1.0)), Color32::WHITE);
    if let Some((range, unit)) = t.legend {
        diverging_legend(&painter, area, range, unit);
    }
    let resp = ui.interact(img, ui.scope_id().with(("compare_tile", t.view, c)), Sense::click());
    if let Some(pos) = resp.hover_pos()
        && let Some((x, y)) = widgets::pixel_at(img, size, pos)
    {
        out.push(ViewCommand::Status(format!("{} at ({x}, {y}) = {}", t.title, (t.value)(x, y))));
        out.extend(ViewCommand::point_at(ui, &resp, t.view, x, y));
    }
    if let Some(r) = &state.query_result
        && r.query.view == t.view
    {
        widgets::marker(&painter, widgets::screen_of(img, size, [r.query.x as f32 + 0.5, r.query.y as f32 + 0.5]), QUERY_COLOR);
    }
}

/// The query image, both models' matches in the other image, the attention A − B, the metrics.
#[allow(clippy::too_many_arguments)]
fn query_panel(ui: &mut egui::Ui, state: &AppState, local: &mut ViewLocal, a: &PairModel, b: &PairModel, rect: Rect, out: &mut Vec<ViewCommand>) {
    let text = ui.visuals().text_color();
    let ctx = ui.ctx().clone();
    let cell = vec2(rect.width() / 4.0, rect.height());
    let area = |i: usize| Rect::from_min_size(rect.min + vec2(i as f32 * cell.x, 0.0), cell).shrink(2.0);
    // Two title lines above each image.
    let body = |r: Rect| Rect::from_min_max(r.min + vec2(0.0, 27.0), r.max);
    out.extend(metrics_table(ui, state, area(3)));
    let (Some(ra), Some(rb)) = (state.query_result.clone(), state.b_query().cloned()) else {
        ui.painter_at(area(0)).text(area(0).min, egui::Align2::LEFT_TOP, "hover a pixel to compare the models' matches and attention", egui::FontId::proportional(11.0), text);
        return;
    };
    let (qv, kv) = (ra.query.view, 1 - ra.query.view);
    // The query in its image.
    let qa = area(0);
    let qimg = widgets::image_rect(body(qa), a.sizes[qv], &View2d::default());
    let p = ui.painter_at(qa);
    p.text(qa.min, egui::Align2::LEFT_TOP, format!("query · image {} ({}, {})", qv + 1, ra.query.x, ra.query.y), egui::FontId::proportional(11.0), text);
    super::view_pair::draw_image(&ctx, &p, local, a, qv, qimg);
    widgets::marker(&p, widgets::screen_of(qimg, a.sizes[qv], [ra.query.x as f32 + 0.5, ra.query.y as f32 + 0.5]), QUERY_COLOR);
    // Both matches in the other image.
    let ma = area(1);
    let kimg = widgets::image_rect(body(ma), a.sizes[kv], &View2d::default());
    let p = ui.painter_at(ma);
    super::view_pair::draw_image(&ctx, &p, local, a, kv, kimg);
    let title = match match_distance(&ra, &rb) {
        Some((ca, cb, dist)) => {
            let at = |c: [usize; 2]| widgets::screen_of(kimg, a.sizes[kv], [c[0] as f32 + 0.5, c[1] as f32 + 0.5]);
            p.line_segment([at(ca), at(cb)], Stroke::new(1.5, Color32::from_rgb(255, 230, 60)));
            widgets::marker(&p, at(ca), A_COLOR);
            widgets::marker(&p, at(cb), B_COLOR);
            format!("matches in image {}: {dist:.1} px apart\nA ({}, {}) · B ({}, {})", kv + 1, ca[0], ca[1], cb[0], cb[1])
        }
        None => format!("matches in image {}: —", kv + 1),
    };
    p.text(ma.min, egui::Align2::LEFT_TOP, title, egui::FontId::proportional(11.0), text);
    // Attention A − B of the chosen layer and head, over the other image.
    let aa = area(2);
    let p = ui.painter_at(aa);
    let layer = state.settings.layer;
    let label = super::view_attention::layer_head_label(state);
    let aimg = widgets::image_rect(body(aa), a.sizes[kv], &View2d::default());
    super::view_pair::draw_image(&ctx, &p, local, a, kv, aimg);
    let title = match (&ra.attention, &rb.attention) {
        (Some(x), Some(y)) if x.key_grid == y.key_grid => {
            let diff = crate::compare::diff::difference(x.selected(layer), y.selected(layer)).unwrap_or_default();
            let st = crate::compare::diff::stats(&diff);
            let range = if st.max_abs > 0.0 { st.max_abs as f32 } else { 1.0 };
            let grid = x.key_grid;
            let key = (a.cloud.generation, b.cloud.generation, x.token, layer, state.settings.head, kv);
            let tex = local.textures.get(&ctx, "cmp_attention", key, || {
                let mut img = diverging_image(&diff, (grid.1, grid.0), range);
                // Equal attention lets the image show through.
                for (px, &v) in img.pixels.iter_mut().zip(&diff) {
                    let t = (v.abs() / range).clamp(0.0, 1.0);
                    *px = Color32::from_rgba_unmultiplied(px.r(), px.g(), px.b(), (t * 230.0) as u8);
                }
                img
            });
            p.image(tex, aimg, Rect::from_min_max(pos2(0.0, 0.0), pos2(1.0, 1.0)), Color32::WHITE);
            diverging_legend(&p, aa, range, "");
            format!("attention A − B, max |Δ| {}\n{label}", widgets::fmt_value(st.max_abs as f32))
        }
        (Some(_), Some(_)) => "attention A − B: the models' token grids differ".into(),
        _ => "attention A − B: a model kept no attention".into(),
    };
    p.text(aa.min, egui::Align2::LEFT_TOP, title, egui::FontId::proportional(11.0), text);
}

/// The per-model metrics against the pair's ground truth (asked for when missing).
fn metrics_table(ui: &egui::Ui, state: &AppState, area: Rect) -> Option<ViewCommand> {
    let text = ui.visuals().text_color();
    let p = ui.painter_at(area);
    let font = egui::FontId::proportional(11.0);
    let ask = state.metrics_wanted().then_some(ViewCommand::Derive(Derive::Metrics));
    let table = match state.metrics_table() {
        None if state.compare_gt().is_none() => {
            p.text(area.min, egui::Align2::LEFT_TOP, "metrics: no ground truth\n(open a synthetic pair, assets/synthetic)", font, text);
            return ask;
        }
        None => {
            p.text(area.min, egui::Align2::LEFT_TOP, "metrics: computing…", font, text);
            return ask;
        }
        Some(Err(e)) => {
            p.text(area.min, egui::Align2::LEFT_TOP, format!("metrics: {e}"), font, text);
            return ask;
        }
        Some(Ok(t)) => t.clone(),
    };
    let cols = ["", "AbsRel", "δ1", "EPE px", "IoU"];
    let x = |i: usize| area.min.x + i as f32 * area.width() / cols.len() as f32;
    p.text(area.min, egui::Align2::LEFT_TOP, "vs ground truth (IoU: dynamic masks)", font.clone(), text);
    for (i, c) in cols.iter().enumerate() {
        p.text(pos2(x(i), area.min.y + 16.0), egui::Align2::LEFT_TOP, *c, font.clone(), text);
    }
    let fmt = |v: Option<f64>, digits: usize| v.map_or("—".to_string(), |v| format!("{v:.digits$}"));
    for (r, (row, (name, color))) in table.rows.iter().copied().zip([("A", A_COLOR), ("B", B_COLOR)]).enumerate() {
        let y = area.min.y + 32.0 + r as f32 * 15.0;
        p.text(pos2(x(0), y), egui::Align2::LEFT_TOP, name, font.clone(), color);
        let cells = match row {
            Some(m) => [fmt(m.abs_rel, 3), fmt(m.delta1, 3), fmt(m.epe, 2), fmt(m.mask_iou, 3)],
            None => ["…".into(), "…".into(), "…".into(), "…".into()],
        };
        for (i, c) in cells.iter().enumerate() {
            p.text(pos2(x(i + 1), y), egui::Align2::LEFT_TOP, c, font.clone(), text);
        }
    }
    ask
}

