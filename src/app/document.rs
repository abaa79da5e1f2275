//! What is open in the app: the document the views show.
//!
//! Today a document is one pair — a [`Scene`] with its dynamic analysis. The pair views (3D,
//! pair, attention, maps, correspondences, dynamic, flow) read only [`Document::pair`], "the
//! selected pair", so a sequence can come as a second variant without touching them:
//!
//! ```text
//! Document::Sequence(SequenceDoc {
//!     frames,            // images, cameras and per-frame maps of the aligned scene (src/scene/)
//!     pairs: Vec<PairDoc>, // the graph's edges, each filled in as its result arrives
//!     selected: usize,   // the pair picker's choice: what `pair()` returns
//! })
//! ```
//!
//! The sequence-only views (timeline, 4D 3D view, per-frame strips) will read the sequence
//! through their own accessor; the caches of [`super::state::AppState`] (textures, matches,
//! segments) are keyed by the scene's generation, so switching the selected pair refreshes them.

use std::sync::Arc;

use super::dynamic::DynamicState;
use super::scene::Scene;

/// One pair and what the app derived from it.
pub struct PairDoc {
    pub scene: Arc<Scene>,
    /// The dynamic analysis, once it is ready.
    pub dynamic: Option<DynamicState>,
    /// Why there is no analysis to show yet (running, failed, cancelled).
    pub dynamic_note: Option<String>,
}

#[derive(Default)]
pub enum Document {
    #[default]
    Empty,
    Pair(Box<PairDoc>),
    // Sequence(SequenceDoc): frames, pairs and the selected pair (issue 10, after src/scene/).
}

impl Document {
    /// The pair the pair views show (a sequence's selected pair).
    pub fn pair(&self) -> Option<&PairDoc> {
        match self {
            Document::Empty => None,
            Document::Pair(p) => Some(p),
        }
    }

    pub fn pair_mut(&mut self) -> Option<&mut PairDoc> {
        match self {
            Document::Empty => None,
            Document::Pair(p) => Some(p),
        }
    }

    /// The selected pair's scene.
    pub fn scene(&self) -> Option<&Arc<Scene>> {
        self.pair().map(|p| &p.scene)
    }

    /// The selected pair's analysis.
    pub fn dynamic(&self) -> Option<&DynamicState> {
        self.pair().and_then(|p| p.dynamic.as_ref())
    }

    pub fn dynamic_mut(&mut self) -> Option<&mut DynamicState> {
        self.pair_mut().and_then(|p| p.dynamic.as_mut())
    }

    pub fn dynamic_note(&self) -> Option<&str> {
        self.pair().and_then(|p| p.dynamic_note.as_deref())
    }

    /// Say why the selected pair has no analysis (ignored without a pair).
    pub fn set_dynamic_note(&mut self, note: Option<String>) {
        if let Some(p) = self.pair_mut() {
            p.dynamic_note = note;
        }
    }
}
