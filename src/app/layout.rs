//! The window's proportions: how wide the side panel starts and may grow, the smallest a tile
//! may get, the size the window opens at, and what the last frame laid out ([`Layout`]: the
//! `layout.json` of `snapshot --view app`, read by the layout tests).

use egui::{Rect, Vec2, vec2};
use serde::Serialize;

/// The side panel's default width, as a fraction of the window's.
pub const SIDE_DEFAULT: f32 = 0.25;
/// The side panel never grows past this fraction of the window, whatever its text.
pub const SIDE_MAX: f32 = 0.40;
/// The narrowest the side panel can be dragged (points), where the window allows it.
pub const SIDE_MIN: f32 = 220.0;
/// The smallest a tile gets by dragging its edges (points), where the window allows it. At
/// 1280×720 and above, the four tiles of the pair layout keep at least this with the side panel
/// at its cap.
pub const MIN_TILE: Vec2 = vec2(300.0, 200.0);
/// The status area's share of the window height at most (it scrolls beyond).
pub const STATUS_MAX: f32 = 0.2;
/// The window size on the first start when the monitor has room for it.
pub const DEFAULT_WINDOW: Vec2 = vec2(1400.0, 900.0);

/// The side panel's width range for a window `width` wide: `[min, max]`, the default inside.
pub fn side_range(width: f32) -> egui::Rangef {
    let max = (width * SIDE_MAX).max(1.0);
    egui::Rangef::new(SIDE_MIN.min(max), max)
}

/// The range a split's first part may take of `total` so that both parts keep `min`; when
/// `total` is too small for that, the split stays in the middle.
pub fn split_range(total: f32, min: f32) -> egui::Rangef {
    if total >= 2.0 * min { egui::Rangef::new(min, total - min) } else { egui::Rangef::point((total / 2.0).max(0.0)) }
}

/// The window size to open at on a monitor of `monitor` points: [`DEFAULT_WINDOW`], shrunk to
/// 90 % of the monitor where it is smaller (taskbars and title bars take the rest).
pub fn initial_window_size(monitor: Vec2) -> Vec2 {
    DEFAULT_WINDOW.min(monitor * 0.9).max(vec2(640.0, 480.0).min(monitor))
}

/// A rectangle in window pixels.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Bounds {
    pub x: f32,
    pub y: f32,
    pub w: f32,
    pub h: f32,
}

impl From<Rect> for Bounds {
    fn from(r: Rect) -> Self {
        Self { x: r.min.x, y: r.min.y, w: r.width(), h: r.height() }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Tile {
    /// The view on show (its `--view` name).
    pub name: String,
    #[serde(flatten)]
    pub bounds: Bounds,
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Size {
    pub w: f32,
    pub h: f32,
}

/// What the last frame laid out, in window pixels (points at 1 pixel per point).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Layout {
    pub window: Size,
    /// `None` while the panel is collapsed.
    pub side_panel: Option<Bounds>,
    /// The tiles in order (top left, top right, bottom left, bottom right); none on the first
    /// screen (nothing open).
    pub tiles: Vec<Tile>,
}

impl Default for Layout {
    fn default() -> Self {
        Self { window: Size { w: 0.0, h: 0.0 }, side_panel: None, tiles: Vec::new() }
    }
}

impl Layout {
    /// Where the layout breaks the rules for a window of at least 1280×720: the side panel past
    /// [`SIDE_MAX`] of the width, a tile under [`MIN_TILE`] or outside the window. Empty when it holds.
    pub fn problems(&self) -> Vec<String> {
        let mut out = Vec::new();
        let window = Rect::from_min_size(egui::Pos2::ZERO, vec2(self.window.w, self.window.h));
        if let Some(p) = &self.side_panel
            && p.w > SIDE_MAX * self.window.w + 0.5
        {
            out.push(format!("side panel {:.0} px wide, more than {:.0} % of {:.0}", p.w, SIDE_MAX * 100.0, self.window.w));
        }
        for t in &self.tiles {
            let b = &t.bounds;
            if b.w < MIN_TILE.x || b.h < MIN_TILE.y {
                out.push(format!("tile {} is {:.0}×{:.0}, under {:.0}×{:.0}", t.name, b.w, b.h, MIN_TILE.x, MIN_TILE.y));
            }
            let r = Rect::from_min_size(egui::pos2(b.x, b.y), vec2(b.w, b.h));
            if !window.expand(0.5).contains_rect(r) {
                out.push(format!("tile {} at {r:?} leaves the window", t.name));
            }
        }
        out
    }
}
