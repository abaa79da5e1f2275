//! The table of views: every view's entry, in menu order. Adding a view is its file
//! (`view_*.rs`, see [`super::view`]) and one line in [`ALL`]; the tiles, `--view`, the snapshot
//! file names and "export views" all read the table. Nothing below the shell imports it: the
//! views and the state know a view by its [`ViewKind`], never the table.

use serde::{Deserialize, Deserializer};

use super::view::ViewKind;

/// Every view, in menu order.
pub const ALL: &[ViewKind] = &[
    super::view_3d::VIEW,
    super::view_pair::VIEW,
    super::view_attention::VIEW,
    super::view_received::VIEW,
    super::view_attn_flow::VIEW,
    super::view_maps::VIEW,
    super::view_correspondences::VIEW,
    super::view_dynamic::VIEW,
    super::view_flow::VIEW,
    super::view_compare::VIEW,
    super::view_figure::VIEW,
    super::view_attn_stats::VIEW,
    super::view_4d::VIEW,
    super::view_timeline::VIEW,
    super::view_frame::VIEW,
    super::view_masks::VIEW,
    super::view_attn_masks::VIEW,
    super::view_pairs::VIEW,
];

/// The views of a pair (a sequence's selected pair too), in menu order.
pub fn pair_views() -> Vec<ViewKind> {
    ALL.iter().copied().filter(|v| !v.sequence).collect()
}

/// The views of a sequence, in menu order.
pub fn sequence_views() -> Vec<ViewKind> {
    ALL.iter().copied().filter(|v| v.sequence).collect()
}

pub fn from_name(s: &str) -> Option<ViewKind> {
    ALL.iter().copied().find(|v| v.name == s)
}

impl<'de> Deserialize<'de> for ViewKind {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        // Before the table, tiles were stored by enum variant ("View3d", "Pair", …); the 4D view
        // was "scene3d" until it was named apart from the renderer (`render::scene3d`).
        let legacy = match s.as_str() {
            "View3d" => "3d".to_string(),
            "scene3d" => "4d".to_string(),
            _ => s.to_lowercase(),
        };
        from_name(&s).or_else(|| from_name(&legacy)).ok_or_else(|| serde::de::Error::custom(format!("unknown view `{s}`")))
    }
}
