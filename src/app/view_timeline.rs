//! The timeline of a sequence: play/pause, step back and on, the speed (frames per second), loop,
//! a frame slider, and a strip of thumbnails with the current frame framed in white and each
//! frame's time colour (the 4D scene's frustum colour) beneath it; a click on a thumbnail goes to
//! that frame. ← → step and space plays or pauses anywhere in the window (see
//! [`AppState::sync_sequence`]).

use egui::{Color32, Rect, Sense, Stroke, pos2, vec2};

use super::state::AppState;
use super::view::{ViewCommand, ViewLocal};
use super::widgets;

/// This view's entry in the table of views ([`super::views`]).
pub const VIEW: super::view::ViewKind = super::view::ViewKind { name: "timeline", title: "Timeline", uses_analysis: false, sequence: true, show };

/// The smallest thumbnail width; below it the strip scrolls.
const MIN_THUMB: f32 = 40.0;

/// The frame the strip last scrolled to (it scrolls when the frame changes only).
#[derive(Default)]
struct StripFrame(Option<usize>);

pub fn show(ui: &mut egui::Ui, state: &AppState, local: &mut ViewLocal) -> Vec<ViewCommand> {
    let mut out = Vec::new();
    let Some(seq) = state.doc.sequence() else {
        widgets::placeholder(ui, "No sequence: the timeline shows the frames of a sequence.");
        return out;
    };
    let n = seq.data.num_frames();
    ui.horizontal_wrapped(|ui| {
        ui.spacing_mut().slider_width = 90.0;
        if ui.button(if seq.playing { "Pause" } else { "Play" }).on_hover_text("play or pause (space)").clicked() {
            out.push(ViewCommand::SetPlaying(!seq.playing));
            if !seq.playing && !seq.looping && seq.frame + 1 == n {
                out.push(ViewCommand::SetFrame(0));
            }
        }
        if ui.button("<").on_hover_text("previous frame (left arrow key)").clicked() {
            out.push(ViewCommand::Step(-1));
        }
        if ui.button(">").on_hover_text("next frame (right arrow key)").clicked() {
            out.push(ViewCommand::Step(1));
        }
        // Frames count from 0, as `--frame` and the file names do.
        let mut frame = seq.frame;
        if ui.add(egui::Slider::new(&mut frame, 0..=n.saturating_sub(1)).suffix(format!(" / {}", n.saturating_sub(1)))).on_hover_text("frame (from 0)").changed() {
            out.push(ViewCommand::SetFrame(frame));
        }
        let mut fps = seq.fps;
        if ui.add(egui::Slider::new(&mut fps, 0.5..=30.0).logarithmic(true).max_decimals(1).suffix(" fps")).on_hover_text("playback speed, frames per second").changed() {
            out.push(ViewCommand::SetFps(fps));
        }
        let mut looping = seq.looping;
        if ui.checkbox(&mut looping, "loop").changed() {
            out.push(ViewCommand::SetLooping(looping));
        }
    });
    let data = seq.data.clone();
    let current = seq.frame;
    let strip = local.memo::<StripFrame>();
    let scroll = strip.0 != Some(current);
    strip.0 = Some(current);
    // The panel's width, not what a wide row of controls may have grown it to.
    let area = Rect::from_min_max(ui.available_rect_before_wrap().min, pos2(ui.max_rect().max.x, ui.available_rect_before_wrap().max.y));
    let label_h = 14.0;
    let (w0, h0) = data.size(0);
    let aspect = w0 as f32 / h0.max(1) as f32;
    let thumb_w = (area.width() / n as f32 - 4.0).min((area.height() - label_h - 8.0).max(8.0) * aspect).max(MIN_THUMB.min(area.width()));
    let thumb = vec2(thumb_w, thumb_w / aspect);
    let mut clicked = None;
    let ctx = ui.ctx().clone();
    egui::ScrollArea::horizontal().auto_shrink([false, false]).show(ui, |ui| {
        ui.horizontal(|ui| {
            for f in 0..n {
                let (rect, resp) = ui.allocate_exact_size(vec2(thumb.x + 4.0, thumb.y + label_h + 6.0), Sense::click());
                // Each frame fitted into the cell (frames may differ in size).
                let cell = Rect::from_min_size(rect.min + vec2(2.0, 2.0), thumb);
                let img = widgets::image_rect(cell, data.size(f), &Default::default());
                let tex = local.textures.get(&ctx, &format!("seq_frame{f}"), (data.cloud.generation, f), || widgets::rgb_image(&data.scene.frames[f].rgb, data.size(f)));
                let painter = ui.painter_at(rect);
                painter.image(tex, img, Rect::from_min_max(pos2(0.0, 0.0), pos2(1.0, 1.0)), Color32::WHITE);
                let band = Rect::from_min_size(pos2(img.min.x, img.max.y + 1.0), vec2(img.width(), 3.0));
                painter.rect_filled(band, 0.0, super::view_4d::time_color(f, n));
                let text_color = if f == current { Color32::WHITE } else { Color32::from_gray(160) };
                painter.text(pos2(img.center().x, band.max.y + 1.0), egui::Align2::CENTER_TOP, format!("{f}"), egui::FontId::proportional(11.0), text_color);
                if f == current {
                    painter.rect_stroke(img.expand(1.0), 0.0, Stroke::new(2.0, Color32::WHITE), egui::StrokeKind::Outside);
                    if scroll {
                        resp.scroll_to_me(None);
                    }
                }
                if resp.clicked() {
                    clicked = Some(f);
                }
                let name = &data.scene.frames[f].name;
                resp.widget_info(|| egui::WidgetInfo::labeled(egui::Role::Button, true, name));
                resp.on_hover_text(name);
            }
        });
    });
    out.extend(clicked.map(ViewCommand::SetFrame));
    out
}
