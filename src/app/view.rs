//! What a view is: its entry in the table of views ([`super::views`]), what it may ask of the
//! app ([`ViewCommand`]) and what it keeps for itself ([`ViewLocal`]).
//!
//! Each view is one file (`view_*.rs`) exporting its entry, `VIEW`: its CLI and file name, its
//! title, whether it shows the dynamic analysis, whether it shows a sequence rather than a pair,
//! and its `show` function. A view reads the shared [`AppState`] (`&AppState`: the document,
//! the settings, the query, the cameras, the derived results) and never changes it: what the
//! user does in it comes back as a list of commands — move or pin the query, pick a layer,
//! move a camera, step to a frame, ask for a derived result — that [`ViewKind::draw`] applies
//! in order once the view has drawn (before the next tile draws). What only the view itself
//! reads between frames (its textures, its 3D segments, counts it memoises) is its
//! [`ViewLocal`]: one per place the view is drawn (each tile, each model's half in compare
//! mode), kept in egui's memory under that place's id, never in the shared state.
//!
//! A command that changes what the view shows (the query, a layer) would reach the screen a
//! frame late; [`ViewKind::draw`] then asks egui to discard the pass and draw it again in the
//! same frame (egui's `request_discard`, at most once a frame), so the view draws exactly what
//! it did when it changed the state itself, with no extra frame.

use std::any::{Any, TypeId};
use std::collections::HashMap;
use std::hash::{Hash, Hasher};
use std::sync::{Arc, Mutex};

use serde::{Serialize, Serializer};

use super::state::AppState;
use super::state::attention::FlowSettings;
use super::state::compare::MaskBox;
use super::widgets::View2d;
use super::document::SequenceDoc;
use crate::pair::DocId;
use crate::pair::query::{HeadSel, LayerSel};
use crate::prediction::Direction;
use crate::render::camera::OrbitCamera;

/// A view's draw: the shared state read-only, the view's own memory, the commands it returns.
pub type Show = fn(&mut egui::Ui, &AppState, &mut ViewLocal) -> Vec<ViewCommand>;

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
    pub show: Show,
}

/// What a view asks of the app; applied in order after the view drew ([`ViewKind::draw`]).
#[derive(Clone, Debug, PartialEq)]
pub enum ViewCommand {
    /// The pointer moved over pixel (x, y) of image `view`: the (unpinned) query goes there.
    Hover { view: usize, x: usize, y: usize },
    /// A click on pixel (x, y) of image `view`: the query is pinned there.
    Pin { view: usize, x: usize, y: usize },
    /// The status line's text for the value under the cursor (shown next frame).
    Status(String),
    SetLayer(LayerSel),
    SetHead(HeadSel),
    /// The shared 3D camera moved.
    SetCamera(OrbitCamera),
    /// The 2D views' shared zoom and pan.
    SetView2d(View2d),
    /// The sequence's own 4D camera moved.
    SetSequenceCamera(OrbitCamera),
    /// Go to frame `f` of the sequence.
    SetFrame(usize),
    /// One frame on (`+1`) or back (`-1`), wrapping when looping.
    Step(i64),
    /// Play or pause the sequence.
    SetPlaying(bool),
    /// Playback speed, frames per second.
    SetFps(f32),
    SetLooping(bool),
    /// The 4D view's hovered point: (frame, x, y) of the sequence, or none.
    SetSequenceQuery(Option<[usize; 3]>),
    /// Select pair `k` of the sequence (built on the derived lane, shown once ready).
    SelectPair(usize),
    /// The intervention's box, dragged on the pair view.
    SetMaskBox(MaskBox),
    SetFlowSettings(FlowSettings),
    /// Compute Easi3R's masks on the next sequence run.
    SetEasi3r(bool),
    /// Ask the derived lane for a result the view shows once it is there.
    Derive(Derive),
}

/// The derived results a view can ask for (each asked for only when missing or stale: the
/// request is a no-op while it is there or on its way).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Derive {
    /// The received attention of the pair on show.
    Received,
    /// ZeroCo's attention flow of the pair on show.
    AttentionFlow,
    /// Model `model`'s (0: A, 1: B) attention diagnostics for queries in `dir`.
    AttentionStats { model: usize, dir: Direction },
    /// The metrics table of A and B against the ground truth.
    Metrics,
}

impl ViewCommand {
    /// The query command of the 2D views' pointer rule for pixel (x, y) of `view` under `resp`: a
    /// click pins the query there, a pointer move makes it the (unpinned) query.
    pub fn point_at(ui: &egui::Ui, resp: &egui::Response, view: usize, x: usize, y: usize) -> Option<Self> {
        if resp.clicked() {
            Some(Self::Pin { view, x, y })
        } else if super::widgets::pointer_moved(ui) {
            Some(Self::Hover { view, x, y })
        } else {
            None
        }
    }

    /// Apply the command to the state; true when the view that sent it would draw differently
    /// (so the pass is drawn again).
    pub fn apply(self, state: &mut AppState) -> bool {
        match self {
            Self::Hover { view, x, y } => {
                let before = state.query;
                state.hover(view, x, y);
                state.query != before
            }
            Self::Pin { view, x, y } => {
                let before = state.query;
                state.pin(view, x, y);
                state.query != before
            }
            Self::Status(text) => {
                state.hover_text = Some(text);
                false
            }
            Self::SetLayer(l) => replace(&mut state.settings.layer, l),
            Self::SetHead(h) => {
                let changed = replace(&mut state.settings.head, h);
                state.update_queries();
                changed
            }
            // The view drew with the moved camera or zoom already.
            Self::SetCamera(c) => {
                state.camera = c;
                false
            }
            Self::SetView2d(v) => {
                state.view2d = v;
                false
            }
            Self::SetSequenceCamera(c) => {
                if let Some(seq) = state.doc.sequence_mut() {
                    seq.camera = c;
                }
                false
            }
            Self::SetFrame(f) => sequence(state, |seq| seq.set_frame(f)),
            Self::Step(by) => sequence(state, |seq| seq.step(by)),
            Self::SetPlaying(on) => sequence(state, |seq| seq.playing = on),
            Self::SetFps(fps) => sequence(state, |seq| seq.fps = fps),
            Self::SetLooping(on) => sequence(state, |seq| seq.looping = on),
            Self::SetSequenceQuery(q) => state.doc.sequence_mut().is_some_and(|seq| replace(&mut seq.query, q)),
            Self::SelectPair(k) => {
                state.select_pair(k);
                true
            }
            Self::SetMaskBox(b) => {
                state.compare.mask_box = Some(b);
                true
            }
            Self::SetFlowSettings(f) => replace(&mut state.settings.attn_flow, f),
            Self::SetEasi3r(on) => replace(&mut state.settings.easi3r, on),
            Self::Derive(d) => {
                let started = state.lane.started();
                match d {
                    Derive::Received => drop(state.received_maps()),
                    Derive::AttentionFlow => drop(state.attention_flow()),
                    Derive::AttentionStats { model, dir } => state.request_attention_stats(model, dir),
                    Derive::Metrics => state.refresh_metrics(),
                }
                // On the inline lane (tests) a job that ran is done now: its value is applied
                // here on a lane no controller owns, or waits in the controller's events, which
                // the pass egui redraws takes first; on the threaded lane it wakes the UI when
                // it is done.
                let ran = state.lane.is_inline() && state.lane.started() != started;
                if ran {
                    state.apply_arrived();
                }
                ran
            }
        }
    }
}

/// Change the sequence on show with `f`; true when its frame or playback changed.
fn sequence(state: &mut AppState, f: impl FnOnce(&mut SequenceDoc)) -> bool {
    let Some(seq) = state.doc.sequence_mut() else { return false };
    let before = (seq.frame, seq.playing, seq.fps, seq.looping);
    f(seq);
    before != (seq.frame, seq.playing, seq.fps, seq.looping)
}

/// Set `*at` to `v`; true when it changed.
fn replace<T: PartialEq>(at: &mut T, v: T) -> bool {
    let changed = *at != v;
    *at = v;
    changed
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

    /// Draw the view into the whole of `ui` with its memory for this place, then apply its
    /// commands in order (the pass is drawn again when one changed what it shows).
    pub fn draw(self, ui: &mut egui::Ui, state: &mut AppState) {
        let id = ui.scope_id().with(("view_local", self.name));
        let local = ui.data_mut(|d| d.get_temp_mut_or_default::<SharedLocal>(id).clone());
        let mut local = local.0.lock().unwrap_or_else(|e| e.into_inner());
        local.follow(doc_key(state));
        let commands = (self.show)(ui, state, &mut local);
        drop(local);
        apply(ui.ctx(), state, commands);
    }
}

/// Apply `commands` in order; a pass whose drawing they change is drawn again.
pub fn apply(ctx: &egui::Context, state: &mut AppState, commands: Vec<ViewCommand>) {
    let mut redraw = false;
    for c in commands {
        redraw |= c.apply(state);
    }
    if redraw {
        ctx.request_discard("a view's command changed what it shows");
        ctx.request_repaint();
    }
}

/// What a view's memory belongs to: the pair and the sequence on show.
type DocKey = (Option<DocId>, Option<DocId>);

fn doc_key(state: &AppState) -> DocKey {
    (state.doc.scene().map(|s| s.id), state.doc.sequence().map(|s| s.data.id))
}

/// What one view keeps between frames where it draws: its textures and its memoised values
/// (each kept by its type, [`ViewLocal::memo`]), all dropped when another document opens.
#[derive(Default)]
pub struct ViewLocal {
    pub textures: Textures,
    memos: HashMap<TypeId, Box<dyn Any + Send>>,
    doc: Option<DocKey>,
}

impl ViewLocal {
    /// The view's value of type `T` (a type of the view's own), made with `Default` the first time.
    pub fn memo<T: Default + Send + 'static>(&mut self) -> &mut T {
        self.memos.entry(TypeId::of::<T>()).or_insert_with(|| Box::new(T::default())).downcast_mut().expect("keyed by its type")
    }

    /// Forget everything when the document changed.
    fn follow(&mut self, doc: DocKey) {
        if self.doc != Some(doc) {
            self.textures.clear();
            self.memos.clear();
            self.doc = Some(doc);
        }
    }
}

/// A [`ViewLocal`] as egui's memory holds it (its values must be `Clone`: a shared handle).
#[derive(Clone, Default)]
struct SharedLocal(Arc<Mutex<ViewLocal>>);

/// egui textures made from the scene, remade only when what they show changes.
#[derive(Default)]
pub struct Textures {
    map: HashMap<String, (u64, egui::TextureHandle)>,
}

impl Textures {
    /// The texture `name`, remade by `make` when `key` changed.
    pub fn get(&mut self, ctx: &egui::Context, name: &str, key: impl Hash, make: impl FnOnce() -> egui::ColorImage) -> egui::TextureId {
        let mut h = std::collections::hash_map::DefaultHasher::new();
        key.hash(&mut h);
        let k = h.finish();
        if let Some((old, tex)) = self.map.get(name)
            && *old == k
        {
            return tex.id();
        }
        let tex = ctx.load_texture(name, make(), egui::TextureOptions::NEAREST);
        let id = tex.id();
        self.map.insert(name.to_string(), (k, tex));
        id
    }

    pub fn clear(&mut self) {
        self.map.clear();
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
