//! The current frame of a sequence: its image, depth, confidence and dynamic mask side by side,
//! each with the value under the cursor. Hovering a pixel makes it the sequence's linked query
//! (the 4D scene view shows its 3D point and its nearest points in the neighbouring frames).
//! Before the alignment only the image is there; the maps say "not aligned yet".

use egui::{Color32, Rect, Sense, pos2, vec2};

use crate::app::widgets::DYNAMIC_COLOR;
use super::state::AppState;
use super::view::{ViewCommand, ViewLocal};
use super::widgets::View2d;
use super::widgets::{self, QUERY_COLOR};

/// This view's entry in the table of views ([`super::views`]).
pub const VIEW: super::view::ViewKind = super::view::ViewKind { name: "frame", title: "Frame: depth, confidence, mask", uses_analysis: false, sequence: true, show };

#[derive(Clone, Copy, PartialEq, Eq, Hash)]
enum Kind {
    Image,
    Depth,
    Confidence,
    Dynamic,
}

pub fn show(ui: &mut egui::Ui, state: &AppState, local: &mut ViewLocal) -> Vec<ViewCommand> {
    let mut out = Vec::new();
    let Some(seq) = state.doc.sequence() else {
        widgets::placeholder(ui, "No sequence: this view shows the current frame's maps.");
        return out;
    };
    let data = seq.data.clone();
    let f = seq.frame;
    let query = seq.query;
    let size = data.size(f);
    let rect = ui.available_rect_before_wrap();
    ui.allocate_rect(rect, Sense::hover());
    let cell = vec2(rect.width() / 2.0, rect.height() / 2.0);
    let cmap = state.settings.colormap;
    let ctx = ui.ctx().clone();
    let mut hovered = None;
    for (i, kind) in [Kind::Image, Kind::Depth, Kind::Confidence, Kind::Dynamic].into_iter().enumerate() {
        let area = Rect::from_min_size(rect.min + vec2((i % 2) as f32 * cell.x, (i / 2) as f32 * cell.y), cell).shrink(3.0);
        let title_h = 16.0;
        let img_area = Rect::from_min_max(area.min + vec2(0.0, title_h), area.max);
        let img = widgets::image_rect(img_area, size, &View2d::default());
        let painter = ui.painter_at(area);
        let (title, range) = match kind {
            Kind::Image => (format!("frame {f} · {}", data.scene.frames[f].name), None),
            Kind::Depth => ("depth".to_string(), Some(data.depth_range)),
            Kind::Confidence => ("confidence".to_string(), Some(data.conf_range)),
            Kind::Dynamic => ("dynamic mask".to_string(), None),
        };
        painter.text(area.min, egui::Align2::LEFT_TOP, &title, egui::FontId::proportional(12.0), ui.visuals().text_color());
        let masks = data.scene.dynamic.as_ref();
        if kind != Kind::Image && !data.aligned() {
            painter.text(img.center(), egui::Align2::CENTER_CENTER, "not aligned yet", egui::FontId::proportional(12.0), Color32::from_gray(150));
            continue;
        }
        if kind == Kind::Dynamic && masks.is_none() {
            painter.text(img.center(), egui::Align2::CENTER_CENTER, "no dynamic masks (a still scene)", egui::FontId::proportional(12.0), Color32::from_gray(150));
            continue;
        }
        let key = (data.cloud.generation, f, kind, cmap);
        let tex = local.textures.get(&ctx, &format!("seq_map{i}"), key, || match kind {
            Kind::Image => widgets::rgb_image(&data.scene.frames[f].rgb, size),
            Kind::Depth => widgets::map_image(&data.scene.depth[f].data, size, cmap, data.depth_range, 255),
            Kind::Confidence => widgets::map_image(&data.scene.conf[f].data, size, cmap, data.conf_range, 255),
            Kind::Dynamic => {
                let m = &masks.expect("checked above")[f];
                widgets::mask_tile_image(&m.data.iter().map(|&b| b as u8 as f32).collect::<Vec<_>>(), size, DYNAMIC_COLOR)
            }
        });
        painter.image(tex, img, Rect::from_min_max(pos2(0.0, 0.0), pos2(1.0, 1.0)), Color32::WHITE);
        if let Some(r) = range {
            widgets::legend_overlay(&painter, img, cmap, r, &title);
        }
        let resp = ui.interact(img, ui.scope_id().with(("frame_map", i)), Sense::hover());
        if let Some(pos) = resp.hover_pos()
            && let Some((x, y)) = widgets::pixel_at(img, size, pos)
        {
            let p = y * size.0 + x;
            let value = match kind {
                Kind::Image => {
                    let c = &data.scene.frames[f].rgb[3 * p..3 * p + 3];
                    format!("rgb {} {} {}", c[0], c[1], c[2])
                }
                Kind::Depth => widgets::fmt_value(data.scene.depth[f].data[p]),
                Kind::Confidence => widgets::fmt_value(data.scene.conf[f].data[p]),
                Kind::Dynamic => if masks.is_some_and(|m| m[f].data[p]) { "dynamic" } else { "static" }.to_string(),
            };
            let text = format!("frame {f} ({x}, {y}): {title} {value}");
            painter.text(area.right_top(), egui::Align2::RIGHT_TOP, &text, egui::FontId::proportional(12.0), Color32::from_rgb(255, 230, 60));
            out.push(ViewCommand::Status(text));
            if widgets::pointer_moved(ui) {
                hovered = Some([f, x, y]);
            }
        }
        if let Some([qf, qx, qy]) = query
            && qf == f
        {
            widgets::marker(&painter, widgets::screen_of(img, size, [qx as f32 + 0.5, qy as f32 + 0.5]), QUERY_COLOR);
        }
    }
    if let Some(q) = hovered {
        out.push(ViewCommand::SetSequenceQuery(Some(q)));
    }
    out
}
