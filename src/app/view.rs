//! What a view is: its entry in the table of views ([`super::views`]). Each view is one file
//! (`view_*.rs`) exporting its entry, `VIEW`: its CLI and file name, its title, whether it shows
//! the dynamic analysis, whether it shows a sequence rather than a pair, and its `show` function.

use serde::{Serialize, Serializer};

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

