//! The 4D scene view: a sequence's aligned points in the world frame — the static points of every
//! frame with the current frame's dynamic points ("4D"), every frame, or the current frame only
//! (a uniform of the point renderer, so playing costs no upload) — with the camera trajectory as a
//! polyline, each camera's frustum coloured by its time (viridis, first to last) and textured with
//! its frame, the current one drawn white and thicker. Clicking near a camera goes to its frame.
//! The confidence threshold is the settings' raw value or a percentile of all pixels. A query
//! pixel (hovered in the frame view, or a point clicked here) shows as its 3D point, with its
//! nearest points in the neighbouring frames. Drag orbits, right/shift-drag pans, scroll zooms,
//! double-click fits (the view has its own camera). Before the alignment (a run in flight, or
//! cancelled) it says how far the run got instead.



use std::sync::Arc;

use egui::{Color32, Sense};

use super::document::{FrameShow, SequenceDoc};
use super::state::AppState;
use super::view::{ViewCommand, ViewLocal};
use super::widgets::{self, CORR_COLOR, QUERY_COLOR};
use crate::render::camera::project;
use crate::render::colormap::Colormap;
use crate::render::lines::GpuSegment;
use crate::render::points::{FrameFilter, PointStyle};
use crate::render::scene3d::Versioned;

/// This view's entry in the table of views ([`super::views`]).
pub const VIEW: super::view::ViewKind = super::view::ViewKind { name: "4d", title: "4D scene", uses_analysis: false, sequence: true, show };

/// How near (points) a click must be to a camera to pick it.
pub const PICK_RADIUS: f32 = 14.0;

/// The colour of frame `f` of `n` (time: viridis from the first to the last frame).
pub fn time_color(f: usize, n: usize) -> Color32 {
    let [r, g, b] = Colormap::Viridis.map(f as f32 / (n.max(2) - 1) as f32);
    Color32::from_rgb(r, g, b)
}

/// The point style of the 4D view: the settings' colours and size, the sequence's threshold
/// and frame filter.
pub fn point_style(state: &AppState, seq: &SequenceDoc) -> PointStyle {
    let s = &state.settings;
    let frames = match seq.show {
        FrameShow::FourD => FrameFilter::FourD(seq.frame as u32),
        FrameShow::All => FrameFilter::All,
        FrameShow::Current => FrameFilter::Only(seq.frame as u32),
    };
    let value_range = match s.color_mode {
        crate::render::points::ColorMode::Confidence => seq.data.conf_range,
        _ => seq.data.depth_range,
    };
    PointStyle {
        radius_px: s.point_size,
        confidence: crate::confidence::ConfidenceFilter::above(seq.threshold(s.conf_threshold)),
        color_mode: s.color_mode,
        colormap: s.colormap,
        value_range,
        show_view: [true, true],
        stride: 1,
        frames,
    }
}

/// Frustum depth in world units: a tenth of the scene's radius scale.
fn frustum_depth(seq: &SequenceDoc) -> f32 {
    seq.data.bounds.radius * 0.15
}

/// The corners of frame `f`'s frustum at `depth` (image corners, clockwise from top-left) and its apex.
pub fn frustum_corners(seq: &SequenceDoc, f: usize, depth: f32) -> ([glam::Vec3; 4], glam::Vec3) {
    let d = &seq.data;
    let (w, h) = d.size(f);
    let (w, h) = (w as f32, h as f32);
    let focal = d.scene.focal[f] as f32;
    let [cx, cy] = d.scene.pp[f].map(|v| v as f32);
    let m = d.cam_to_world[f];
    let at = |u: f32, v: f32| m.transform_point3(glam::Vec3::new((u - cx) / focal * depth, (v - cy) / focal * depth, depth));
    ([at(-0.5, -0.5), at(w - 0.5, -0.5), at(w - 0.5, h - 0.5), at(-0.5, h - 0.5)], d.centre(f))
}

/// Trajectory and frusta as segments (rebuilt when the frame or the toggles change: a few
/// dozen segments per frame).
pub fn segments(seq: &SequenceDoc) -> Vec<GpuSegment> {
    let n = seq.data.num_frames();
    let mut out = Vec::new();
    if seq.show_trajectory {
        for f in 1..n {
            let c = time_color(f, n);
            out.push(GpuSegment::new(seq.data.centre(f - 1).to_array(), seq.data.centre(f).to_array(), 2.5, [c.r(), c.g(), c.b(), 255]));
        }
    }
    if seq.show_frusta {
        let depth = frustum_depth(seq);
        for f in 0..n {
            let current = f == seq.frame;
            let c = if current { Color32::WHITE } else { time_color(f, n) };
            let color = [c.r(), c.g(), c.b(), 255];
            let width = if current { 2.5 } else { 1.2 };
            let (corners, apex) = frustum_corners(seq, f, depth);
            for k in 0..4 {
                out.push(GpuSegment::new(apex.to_array(), corners[k].to_array(), width, color));
                out.push(GpuSegment::new(corners[k].to_array(), corners[(k + 1) % 4].to_array(), width, color));
            }
        }
    }
    out
}

/// The frame whose camera (apex or image-plane centre) is nearest `cursor` within
/// [`PICK_RADIUS`], as drawn with `view_proj` on a `size` viewport.
pub fn pick_frustum(seq: &SequenceDoc, view_proj: &glam::Mat4, size: [f32; 2], cursor: [f32; 2]) -> Option<usize> {
    let depth = frustum_depth(seq);
    let mut best: Option<(f32, usize)> = None;
    for f in 0..seq.data.num_frames() {
        let (corners, apex) = frustum_corners(seq, f, depth);
        let centre = corners.iter().copied().sum::<glam::Vec3>() / 4.0;
        for p in [apex, centre] {
            if let Some((s, _)) = project(view_proj, p, size) {
                let d = ((s[0] - cursor[0]).powi(2) + (s[1] - cursor[1]).powi(2)).sqrt();
                if d <= PICK_RADIUS && best.is_none_or(|(bd, _)| d < bd) {
                    best = Some((d, f));
                }
            }
        }
    }
    best.map(|(_, f)| f)
}


/// The key of the view's segments: (sequence, frame, trajectory, frusta).
type SegmentsKey = (u64, usize, bool, bool);

/// The view's trajectory and frusta of the current frame, and what they were built for.
#[derive(Default)]
struct Segments(Option<(SegmentsKey, Arc<Versioned<Vec<GpuSegment>>>)>);

pub fn show(ui: &mut egui::Ui, state: &AppState, local: &mut ViewLocal) -> Vec<ViewCommand> {
    let mut out = Vec::new();
    let Some(seq) = state.doc.sequence() else {
        widgets::placeholder(ui, "No sequence: open several images or a folder of frames with a checkpoint, or a `d2viz reconstruct` output folder.");
        return out;
    };
    let data = seq.data.clone();
    if let Some(pending) = &data.pending {
        let planned = data.pairs.len() + pending.pairs.len();
        let text = if pending.stopped {
            format!("Not aligned: the run stopped (cancelled or failed) with {} of {planned} pairs done. Run again to align the sequence.", data.pairs.len())
        } else if pending.pairs.is_empty() {
            "Aligning: the 4D scene and the trajectory appear when the global alignment finishes (progress in the side panel).".to_string()
        } else {
            format!("Not aligned yet: {} of {planned} pairs done, then the global alignment (progress in the side panel). The timeline, the frames and the done pairs can be looked at meanwhile.", data.pairs.len())
        };
        widgets::placeholder(ui, &text);
        return out;
    }
    let (rect, response) = ui.allocate_exact_size(ui.available_size(), Sense::click_and_drag());
    let mut camera = seq.camera;
    super::view_3d::orbit_input(ui, &response, rect, &mut camera, data.bounds);
    if camera != seq.camera {
        out.push(ViewCommand::SetSequenceCamera(camera));
    }
    let size = [rect.width(), rect.height()];
    let view_proj = camera.view_proj(rect.width() / rect.height().max(1.0));
    let mut style = point_style(state, seq);
    // While the camera moves, a lighter cloud (as the pair's 3D view does).
    let moving = response.dragged() || ui.input(|i| i.smooth_scroll_delta.y != 0.0 || i.zoom_delta() != 1.0);
    if moving {
        style.stride = (data.cloud.data.len() / super::view_3d::MOVING_POINTS).max(1) as u32;
    }

    let key: SegmentsKey = (data.cloud.generation, seq.frame, seq.show_trajectory, seq.show_frusta);
    let memo = local.memo::<Segments>();
    let segs = match &memo.0 {
        Some((k, s)) if *k == key => s.clone(),
        _ => {
            let s = Versioned::new(segments(seq));
            memo.0 = Some((key, s.clone()));
            s
        }
    };
    super::view_3d::paint(ui, rect, ui.scope_id().value(), view_proj, data.cloud.clone(), style, segs);

    let painter = ui.painter_at(rect);
    let to_screen = |p: glam::Vec3| project(&view_proj, p, size).map(|(s, _)| rect.min + egui::vec2(s[0], s[1]));
    // Each frame's image on its frustum's far plane (drawn over the points: egui has no depth).
    if seq.show_frusta {
        let depth = frustum_depth(seq);
        let n = data.num_frames();
        let ctx = ui.ctx().clone();
        for f in 0..n {
            let (corners, _) = frustum_corners(seq, f, depth);
            let Some(pts) = corners.iter().map(|&c| to_screen(c)).collect::<Option<Vec<_>>>() else { continue };
            let tex = local.textures.get(&ctx, &format!("seq_frame{f}"), (data.cloud.generation, f), || widgets::rgb_image(&data.scene.frames[f].rgb, data.size(f)));
            let mut mesh = egui::Mesh::with_texture(tex);
            let tint = if f == seq.frame { Color32::from_white_alpha(235) } else { Color32::from_white_alpha(150) };
            for (p, uv) in pts.iter().zip([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]) {
                mesh.vertices.push(egui::epaint::Vertex { pos: *p, uv: egui::pos2(uv[0], uv[1]), color: tint });
            }
            mesh.indices.extend([0, 1, 2, 0, 2, 3]);
            painter.add(egui::Shape::mesh(mesh));
        }
    }
    if let Some([f, x, y]) = seq.query {
        let id = data.point_id(f, x, y);
        if let Some(p) = to_screen(glam::Vec3::from(data.cloud.data[id].pos)) {
            widgets::marker(&painter, p, QUERY_COLOR);
        }
        for [g, mx, my] in data.neighbour_matches(f, x, y) {
            if let Some(p) = to_screen(glam::Vec3::from(data.cloud.data[data.point_id(g, mx, my)].pos)) {
                widgets::marker(&painter, p, CORR_COLOR);
            }
        }
    }
    let n = data.num_frames();
    let shown = match seq.show {
        FrameShow::FourD => "static + dynamic of this frame",
        FrameShow::All => "all frames",
        FrameShow::Current => "this frame",
    };
    let threshold = match seq.conf_percentile {
        Some(p) => format!("conf > {:.2} (p{p:.0})", seq.threshold(0.0)),
        None => format!("conf > {:.2}", state.settings.conf_threshold),
    };
    painter.text(rect.right_top() + egui::vec2(-6.0, 6.0), egui::Align2::RIGHT_TOP, format!("frame {}/{} · {shown} · {threshold}", seq.frame, n.saturating_sub(1)), egui::FontId::proportional(11.0), Color32::from_gray(210));
    if style.color_mode.uses_colormap() {
        let label = if style.color_mode == crate::render::points::ColorMode::Depth { "world z" } else { "confidence" };
        widgets::legend_overlay(&painter, rect, style.colormap, style.value_range, label);
    }

    if response.clicked()
        && let Some(pos) = response.interact_pointer_pos()
    {
        let cursor = [pos.x - rect.min.x, pos.y - rect.min.y];
        let frustum = pick_frustum(seq, &view_proj, size, cursor);
        let point = if frustum.is_none() { data.pick(&view_proj, size, cursor, (style.radius_px + 4.0).max(6.0), &style) } else { None };
        if let Some(f) = frustum {
            out.extend([ViewCommand::SetFrame(f), ViewCommand::SetPlaying(false)]);
        } else if point.is_some() {
            out.push(ViewCommand::SetSequenceQuery(point));
        }
    }
    out
}
