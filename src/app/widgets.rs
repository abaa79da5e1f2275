//! Pieces the 2D views share: fitting images into rectangles with the shared zoom/pan, pixel ↔
//! screen mapping, heatmap images, colour legends and markers.

use egui::{Color32, ColorImage, Pos2, Rect, Stroke, Vec2};

use crate::dynamic::pair_analysis::MaskKind;
use crate::render::colormap::Colormap;

/// Screen rectangle of a `w × h` image fitted into `area`, zoomed and panned by `view`.
pub fn image_rect(area: Rect, size: (usize, usize), view: &View2d) -> Rect {
    let (w, h) = (size.0.max(1) as f32, size.1.max(1) as f32);
    let fit = (area.width() / w).min(area.height() / h) * view.zoom;
    let img = Vec2::new(w * fit, h * fit);
    let center = area.center() - Vec2::new((view.center[0] - 0.5) * img.x, (view.center[1] - 0.5) * img.y);
    Rect::from_center_size(center, img)
}

/// The image pixel under a screen position.
pub fn pixel_at(img: Rect, size: (usize, usize), pos: Pos2) -> Option<(usize, usize)> {
    if !img.contains(pos) {
        return None;
    }
    let u = (pos.x - img.min.x) / img.width();
    let v = (pos.y - img.min.y) / img.height();
    let x = ((u * size.0 as f32) as usize).min(size.0.saturating_sub(1));
    let y = ((v * size.1 as f32) as usize).min(size.1.saturating_sub(1));
    Some((x, y))
}

/// Screen position of an image point given in pixels (`[x + 0.5, y + 0.5]` is a pixel centre).
pub fn screen_of(img: Rect, size: (usize, usize), p: [f32; 2]) -> Pos2 {
    Pos2::new(img.min.x + p[0] / size.0 as f32 * img.width(), img.min.y + p[1] / size.1 as f32 * img.height())
}

/// The two halves of a pair view (side by side) and the images fitted into them.
pub fn pair_layout(rect: Rect, sizes: [(usize, usize); 2], view: &View2d) -> ([Rect; 2], [Rect; 2]) {
    let gap = 4.0;
    let half = (rect.width() - gap) / 2.0;
    let left = Rect::from_min_size(rect.min, Vec2::new(half, rect.height()));
    let right = Rect::from_min_size(Pos2::new(rect.min.x + half + gap, rect.min.y), Vec2::new(half, rect.height()));
    ([left, right], [image_rect(left, sizes[0], view), image_rect(right, sizes[1], view)])
}

/// Did the pointer move this frame? Hover moves the query only then, so a query cleared with
/// Esc stays cleared until the mouse moves again.
pub fn pointer_moved(ui: &egui::Ui) -> bool {
    ui.input(|i| i.events.iter().any(|e| matches!(e, egui::Event::PointerMoved(_))))
}

/// Zoom with the scroll wheel about the cursor, pan with a drag; double-click resets.
pub fn zoom_pan(ui: &egui::Ui, response: &egui::Response, img: Rect, view: &mut View2d) {
    if response.double_clicked() {
        *view = View2d::default();
        return;
    }
    if response.dragged() {
        let d = response.drag_delta();
        view.center[0] -= d.x / img.width().max(1.0);
        view.center[1] -= d.y / img.height().max(1.0);
    }
    if let Some(pos) = response.hover_pos() {
        let scroll = ui.input(|i| i.smooth_scroll_delta.y);
        let pinch = ui.input(|i| i.zoom_delta());
        let factor = pinch * (scroll * 0.002).exp();
        if (factor - 1.0).abs() > 1e-4 {
            let new_zoom = (view.zoom * factor).clamp(0.25, 64.0);
            // Keep the image point under the cursor in place.
            let u = (pos.x - img.min.x) / img.width().max(1.0);
            let v = (pos.y - img.min.y) / img.height().max(1.0);
            let k = view.zoom / new_zoom;
            view.center[0] = u + (view.center[0] - u) * k;
            view.center[1] = v + (view.center[1] - v) * k;
            view.zoom = new_zoom;
        }
    }
}

pub fn rgb_image(rgb: &[u8], size: (usize, usize)) -> ColorImage {
    ColorImage::from_rgb([size.0, size.1], rgb)
}

/// A map coloured through `cmap` over `[lo, hi]`, with a constant alpha.
pub fn map_image(values: &[f32], size: (usize, usize), cmap: Colormap, range: (f32, f32), alpha: u8) -> ColorImage {
    let pixels = values
        .iter()
        .map(|&v| {
            let [r, g, b] = cmap.map_range(v, range.0, range.1);
            Color32::from_rgba_unmultiplied(r, g, b, alpha)
        })
        .collect();
    ColorImage { size: [size.0, size.1], source_size: Vec2::new(size.0 as f32, size.1 as f32), pixels }
}

/// A layer with values in [0, 1] over an image: `color` at alpha `opacity · value`, clear at 0,
/// and its outline (where it crosses 0.5) opaque and lighter, so that it shows on any image.
pub fn mask_overlay_image(values: &[f32], size: (usize, usize), color: Color32, opacity: f32) -> ColorImage {
    let (w, h) = size;
    let set = |x: usize, y: usize| values[y * w + x] > 0.5;
    let outline = color.lerp_to_gamma(Color32::WHITE, 0.6);
    let pixels = values
        .iter()
        .enumerate()
        .map(|(i, &v)| {
            let (x, y) = (i % w, i / w);
            let edge = set(x, y) && ((x > 0 && !set(x - 1, y)) || (x + 1 < w && !set(x + 1, y)) || (y > 0 && !set(x, y - 1)) || (y + 1 < h && !set(x, y + 1)));
            if edge {
                return outline;
            }
            let a = (opacity * v.clamp(0.0, 1.0) * 255.0).round() as u8;
            Color32::from_rgba_unmultiplied(color.r(), color.g(), color.b(), a)
        })
        .collect();
    ColorImage { size: [size.0, size.1], source_size: Vec2::new(size.0 as f32, size.1 as f32), pixels }
}

/// Background of a mask shown on its own.
pub const MASK_BACKGROUND: Color32 = Color32::from_gray(6);

/// A layer with values in [0, 1] on its own: `MASK_BACKGROUND` at 0, `color` at 1.
pub fn mask_tile_image(values: &[f32], size: (usize, usize), color: Color32) -> ColorImage {
    let pixels = values.iter().map(|&v| MASK_BACKGROUND.lerp_to_gamma(color, v.clamp(0.0, 1.0))).collect();
    ColorImage { size: [size.0, size.1], source_size: Vec2::new(size.0 as f32, size.1 as f32), pixels }
}

/// As many columns as fit `n` tiles of `aspect` (width / height), each with `label_h` points
/// below it and 4 points around, into `rect` with the largest tiles: (columns, tile size).
pub fn tile_grid(rect: Rect, n: usize, aspect: f32, label_h: f32) -> (usize, Vec2) {
    let (mut cols, mut tile_w) = (1, 0.0f32);
    for c in 1..=n {
        let rows = n.div_ceil(c);
        let w = (rect.width() / c as f32 - 4.0).min((rect.height() / rows as f32 - label_h - 4.0) * aspect);
        if w > tile_w {
            (cols, tile_w) = (c, w);
        }
    }
    (cols, Vec2::new(tile_w.max(4.0), tile_w.max(4.0) / aspect))
}

/// A small filled square of `color` followed by `label`, drawn left to right from `pos`;
/// returns the x where the next item can start.
pub fn swatch(painter: &egui::Painter, pos: Pos2, color: Color32, label: &str, text: Color32) -> f32 {
    let r = Rect::from_min_size(pos + Vec2::new(0.0, 2.0), Vec2::splat(10.0));
    painter.rect_filled(r, 2.0, color);
    let g = painter.text(r.right_top() + Vec2::new(4.0, -2.0), egui::Align2::LEFT_TOP, label, egui::FontId::proportional(12.0), text);
    g.max.x + 12.0
}

/// An attention row over a token grid as a heatmap: normalised by its maximum, low values
/// fade out so the image shows through.
pub fn heatmap_image(row: &[f32], grid: (usize, usize), cmap: Colormap, opacity: f32) -> ColorImage {
    let max = row.iter().copied().fold(0f32, f32::max);
    let inv = if max > 0.0 { 1.0 / max } else { 0.0 };
    let pixels = row
        .iter()
        .map(|&v| {
            let t = v * inv;
            let [r, g, b] = cmap.map(t);
            let a = (opacity * (0.25 + 0.75 * t)).clamp(0.0, 1.0);
            Color32::from_rgba_unmultiplied(r, g, b, (a * 255.0) as u8)
        })
        .collect();
    ColorImage { size: [grid.1, grid.0], source_size: Vec2::new(grid.1 as f32, grid.0 as f32), pixels }
}

/// A horizontal colour bar with its range written under it.
pub fn legend(ui: &mut egui::Ui, cmap: Colormap, range: (f32, f32), label: &str) {
    let (rect, _) = ui.allocate_exact_size(Vec2::new(ui.available_width().clamp(60.0, 220.0), 12.0), egui::Sense::hover());
    let painter = ui.painter_at(rect);
    let n = 64;
    for i in 0..n {
        let t0 = i as f32 / n as f32;
        let [r, g, b] = cmap.map((i as f32 + 0.5) / n as f32);
        let x0 = rect.min.x + t0 * rect.width();
        let x1 = rect.min.x + (i + 1) as f32 / n as f32 * rect.width() + 0.5;
        painter.rect_filled(Rect::from_min_max(Pos2::new(x0, rect.min.y), Pos2::new(x1, rect.max.y)), 0.0, Color32::from_rgb(r, g, b));
    }
    ui.horizontal(|ui| {
        ui.small(format!("{label}: {} … {}", fmt_value(range.0), fmt_value(range.1)));
    });
}

/// A legend drawn over a view (bottom-left corner of `area`).
pub fn legend_overlay(painter: &egui::Painter, area: Rect, cmap: Colormap, range: (f32, f32), label: &str) {
    let bar = Rect::from_min_size(Pos2::new(area.min.x + 8.0, area.max.y - 22.0), Vec2::new(140.0, 10.0));
    painter.rect_filled(bar.expand2(Vec2::new(4.0, 14.0)).translate(Vec2::new(0.0, -6.0)), 3.0, Color32::from_black_alpha(160));
    let n = 48;
    for i in 0..n {
        let [r, g, b] = cmap.map((i as f32 + 0.5) / n as f32);
        let x0 = bar.min.x + i as f32 / n as f32 * bar.width();
        let x1 = bar.min.x + (i + 1) as f32 / n as f32 * bar.width() + 0.5;
        painter.rect_filled(Rect::from_min_max(Pos2::new(x0, bar.min.y), Pos2::new(x1, bar.max.y)), 0.0, Color32::from_rgb(r, g, b));
    }
    painter.text(
        Pos2::new(bar.min.x, bar.min.y - 2.0),
        egui::Align2::LEFT_BOTTOM,
        format!("{label} {} … {}", fmt_value(range.0), fmt_value(range.1)),
        egui::FontId::proportional(11.0),
        Color32::WHITE,
    );
}

pub fn fmt_value(v: f32) -> String {
    if v.abs() >= 1000.0 || (v != 0.0 && v.abs() < 0.01) { format!("{v:.3e}") } else { format!("{v:.3}") }
}

pub const QUERY_COLOR: Color32 = Color32::from_rgb(255, 60, 200);
pub const CORR_COLOR: Color32 = Color32::from_rgb(60, 255, 120);

/// A ring with a dot: the query (or its correspondence) in a view.
pub fn marker(painter: &egui::Painter, pos: Pos2, color: Color32) {
    painter.circle_stroke(pos, 7.0, Stroke::new(3.0, Color32::BLACK));
    painter.circle_stroke(pos, 7.0, Stroke::new(1.5, color));
    painter.circle_filled(pos, 2.0, color);
}

/// The colour of match `i` of `n` (Turbo over the index, like upstream's plots).
pub fn match_color(i: usize, n: usize) -> Color32 {
    let [r, g, b] = Colormap::Turbo.map(if n > 1 { i as f32 / (n - 1) as f32 } else { 0.5 });
    Color32::from_rgb(r, g, b)
}

/// A centred message for a view without data.
pub fn placeholder(ui: &mut egui::Ui, text: &str) {
    ui.centered_and_justified(|ui| {
        ui.weak(text);
    });
}

/// Dynamic pixels: the red of the 3D view's "dynamic mask" mode (`shaders/render/points.wgsl`).
pub const DYNAMIC_COLOR: Color32 = Color32::from_rgb(242, 31, 26);
pub const OCCLUSION_COLOR: Color32 = Color32::from_rgb(40, 150, 255);
pub const HEAD_COLOR: Color32 = Color32::from_rgb(255, 150, 20);
pub const UNMATCHED_COLOR: Color32 = Color32::from_rgb(190, 90, 255);

/// Colour of a mask layer's set pixels (overlays and mask tiles).
pub fn mask_color(kind: MaskKind) -> Color32 {
    match kind {
        MaskKind::Dynamic | MaskKind::GtDynamic => DYNAMIC_COLOR,
        MaskKind::Occlusion | MaskKind::GtOcclusion => OCCLUSION_COLOR,
        MaskKind::Unmatched => UNMATCHED_COLOR,
        MaskKind::HeadProb => HEAD_COLOR,
    }
}

/// Zoom and pan of the 2D views, shared by both images of the pair so they stay in sync.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct View2d {
    /// 1 = the image fits its half.
    pub zoom: f32,
    /// Image-space centre of the view, as a fraction of the image size.
    pub center: [f32; 2],
}

impl Default for View2d {
    fn default() -> Self {
        Self { zoom: 1.0, center: [0.5, 0.5] }
    }
}

/// A's colour wherever the two models are told apart (labels, match markers, the 3D overlay).
pub const A_COLOR: egui::Color32 = egui::Color32::from_rgb(250, 170, 50);
/// B's colour.
pub const B_COLOR: egui::Color32 = egui::Color32::from_rgb(70, 200, 250);

/// `label` in `color` with a swatch, at the top-left of `rect`.
pub fn model_label(ui: &egui::Ui, rect: Rect, color: Color32, label: &str) {
    let p = ui.painter_at(rect);
    p.rect_filled(Rect::from_min_size(rect.min + Vec2::new(2.0, 3.0), Vec2::new(10.0, 10.0)), 2.0, color);
    p.text(rect.min + Vec2::new(16.0, 0.0), egui::Align2::LEFT_TOP, label, egui::FontId::proportional(12.0), color);
}

/// A value of the model grid: wrapped to the panel's width (the panel never widens for it),
/// the full text on hover and a button that copies it.
pub fn value(ui: &mut egui::Ui, shown: &str, full: &str) {
    ui.horizontal_top(|ui| {
        if ui.small_button("copy").on_hover_text("copy to the clipboard").clicked() {
            ui.ctx().copy_text(full.to_string());
        }
        ui.add(egui::Label::new(shown).wrap()).on_hover_text(full);
    });
}

/// The last two components of a path.
pub fn short(s: &str) -> String {
    let p = std::path::Path::new(s);
    let parts: Vec<_> = p.components().rev().take(2).collect();
    if parts.len() < 2 {
        return s.to_string();
    }
    format!("…/{}/{}", parts[1].as_os_str().to_string_lossy(), parts[0].as_os_str().to_string_lossy())
}
