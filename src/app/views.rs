//! The table of views. Each view is one file (`view_*.rs`) exporting its entry, `VIEW`: its CLI
//! and file name, its title, whether it shows the dynamic analysis, whether it shows a sequence
//! rather than a pair, and its `show` function.
//! Adding a view is that file and one line in [`ViewKind::ALL`]; the tiles, `--view`, the
//! snapshot file names and "export views" all read the table.

use serde::{Deserialize, Deserializer, Serialize, Serializer};

use super::state::AppState;

/// A view of the app: its entry in the table. Compared, hashed and persisted by `name`.
#[derive(Clone, Copy)]
pub struct ViewKind {
    /// File stem and CLI name (`--view`).
    pub name: &'static str,
    pub title: &'static str,
    /// Whether the view shows the dynamic analysis (the snapshot mode computes it then).
    pub uses_analysis: bool,
    /// Whether the view shows a sequence (timeline, 4D scene, …) rather than a pair.
    pub sequence: bool,
    /// Draw the view into the whole of `ui`.
    pub show: fn(&mut egui::Ui, &mut AppState),
}

impl ViewKind {
    /// Every view, in menu order.
    pub const ALL: &'static [ViewKind] = &[
        super::view_3d::VIEW,
        super::view_pair::VIEW,
        super::view_attention::VIEW,
        super::view_maps::VIEW,
        super::view_correspondences::VIEW,
        super::view_dynamic::VIEW,
        super::view_flow::VIEW,
        super::view_compare::VIEW,
        super::view_figure::VIEW,
        super::view_attn_stats::VIEW,
        super::view_scene3d::VIEW,
        super::view_timeline::VIEW,
        super::view_frame::VIEW,
        super::view_masks::VIEW,
        super::view_pairs::VIEW,
    ];

    /// The views of a pair (a sequence's selected pair too), in menu order.
    pub fn pair_views() -> Vec<ViewKind> {
        Self::ALL.iter().copied().filter(|v| !v.sequence).collect()
    }

    /// The views of a sequence, in menu order.
    pub fn sequence_views() -> Vec<ViewKind> {
        Self::ALL.iter().copied().filter(|v| v.sequence).collect()
    }

    pub fn from_name(s: &str) -> Option<Self> {
        Self::ALL.iter().copied().find(|v| v.name == s)
    }

    pub fn name(self) -> &'static str {
        self.name
    }

    pub fn title(self) -> &'static str {
        self.title
    }

    pub fn uses_analysis(self) -> bool {
        self.uses_analysis
    }
}

impl PartialEq for ViewKind {
    fn eq(&self, other: &Self) -> bool {
        self.name == other.name
    }
}

impl Eq for ViewKind {}

impl std::hash::Hash for ViewKind {
    fn hash<H: std::hash::Hasher>(&self, h: &mut H) {
        self.name.hash(h);
    }
}

impl std::fmt::Debug for ViewKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "ViewKind({})", self.name)
    }
}

impl Serialize for ViewKind {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(self.name)
    }
}

impl<'de> Deserialize<'de> for ViewKind {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        // Before the table, tiles were stored by enum variant ("View3d", "Pair", …).
        let legacy = if s == "View3d" { "3d".to_string() } else { s.to_lowercase() };
        Self::from_name(&s).or_else(|| Self::from_name(&legacy)).ok_or_else(|| serde::de::Error::custom(format!("unknown view `{s}`")))
    }
}
