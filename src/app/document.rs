//! What is open in the app: the document the views show.
//!
//! A document is one pair — a [`PairModel`] with its dynamic analysis — or a sequence: the aligned
//! scene with its frames and the pairs of its graph, the current frame, the playback, and the
//! pair the pair picker selected. The pair views (3D, pair, attention, maps, correspondences,
//! dynamic, flow) read only [`Document::pair`], "the selected pair", so they work unchanged on
//! either; the sequence views (timeline, 4D scene, frame maps, mask strip, pair picker) read
//! [`Document::sequence`]. What is derived from the document (the state's correspondences, the
//! views' textures and segments) is keyed by the scene, so switching the selected pair refreshes it.

use std::sync::Arc;

use crate::dynamic::pair_analysis::DynamicState;
use crate::pair::PairModel;
use super::controller::ModelBResult;
use crate::scene::sequence_data::SequenceData;
use crate::render::camera::OrbitCamera;

/// One pair and what the app derived from it.
pub struct PairDoc {
    pub scene: Arc<PairModel>,
    /// Model B's result on the same inputs (compare mode), or why it failed.
    pub model_b: Option<ModelBResult>,
    /// The dynamic analysis, once it is ready.
    pub dynamic: Option<DynamicState>,
    /// Why there is no analysis to show yet (running, failed, cancelled).
    pub dynamic_note: Option<String>,
}

/// What the 4D scene view draws of the frames.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize, Default)]
pub enum FrameShow {
    /// The static points of every frame and the current frame's dynamic points.
    #[default]
    FourD,
    /// Every frame's points.
    All,
    /// The current frame's points only.
    Current,
}

/// A sequence and where the user is in it.
pub struct SequenceDoc {
    pub data: Arc<SequenceData>,
    /// The current frame (timeline, 4D scene, frame maps).
    pub frame: usize,
    pub playing: bool,
    /// Playback speed, frames per second.
    pub fps: f32,
    /// Start again at the first frame after the last (else stop there).
    pub looping: bool,
    /// Time carried over between UI frames towards the next step.
    pub(crate) carry: f32,
    /// The pass the playback and keys were last handled in (once per pass, whatever the tiles).
    pub(crate) last_pass: Option<u64>,
    /// The pair picker's choice (an index into `data.pairs`).
    pub selected: Option<usize>,
    /// The selected pair, once it is built (on the derived lane).
    pub pair: Option<PairDoc>,
    /// Why the selected pair is not there (building, failed).
    pub pair_note: Option<String>,
    /// The 4D scene view's own camera (the pair's 3D view keeps the shared one).
    pub camera: OrbitCamera,
    pub show: FrameShow,
    /// The confidence threshold as a percentile of all pixels (`None`: the raw threshold of the settings).
    pub conf_percentile: Option<f32>,
    pub show_trajectory: bool,
    pub show_frusta: bool,
    /// The linked query: a pixel `[frame, x, y]` (hovered in the frame view).
    pub query: Option<[usize; 3]>,
    /// The pair last run again with its attention, by pair index (one only: a ViT-L pair's q/k
    /// take about 150 MB).
    pub with_attention: std::collections::HashMap<usize, Arc<PairModel>>,
}

impl SequenceDoc {
    pub fn new(data: Arc<SequenceData>) -> Self {
        let camera = Self::fitted_camera(data.bounds);
        Self {
            data,
            frame: 0,
            playing: false,
            fps: 4.0,
            looping: true,
            carry: 0.0,
            last_pass: None,
            selected: None,
            pair: None,
            pair_note: None,
            camera,
            show: FrameShow::FourD,
            conf_percentile: None,
            show_trajectory: true,
            show_frusta: true,
            query: None,
            with_attention: Default::default(),
        }
    }

    /// The 4D view's camera at the start: the whole scene in view.
    pub fn fitted_camera(bounds: crate::render::camera::Bounds) -> OrbitCamera {
        let mut camera = OrbitCamera::looking_at(bounds, 0.0, 0.0, 1.0);
        camera.fit(bounds);
        camera
    }

    /// Go to frame `f` (clamped).
    pub fn set_frame(&mut self, f: usize) {
        self.frame = f.min(self.data.num_frames() - 1);
    }

    /// One frame on (`+1`) or back (`-1`), wrapping when looping.
    pub fn step(&mut self, by: i64) {
        let n = self.data.num_frames() as i64;
        let f = self.frame as i64 + by;
        self.frame = if self.looping { f.rem_euclid(n) } else { f.clamp(0, n - 1) } as usize;
    }

    /// Advance the playback by `dt` seconds: whole steps at `fps`; without looping it stops at the last frame.
    pub fn tick(&mut self, dt: f32) {
        if !self.playing {
            self.carry = 0.0;
            return;
        }
        self.carry += dt * self.fps.max(0.0);
        while self.carry >= 1.0 {
            self.carry -= 1.0;
            if !self.looping && self.frame + 1 >= self.data.num_frames() {
                self.playing = false;
                self.carry = 0.0;
                return;
            }
            self.step(1);
        }
    }

    /// The confidence threshold in force: the percentile's value, else `raw`.
    pub fn threshold(&self, raw: f32) -> f32 {
        self.conf_percentile.map_or(raw, |p| self.data.conf_percentile(p))
    }
}

#[derive(Default)]
pub enum Document {
    #[default]
    Empty,
    Pair(Box<PairDoc>),
    Sequence(Box<SequenceDoc>),
}

impl Document {
    /// The pair the pair views show (a sequence's selected pair).
    pub fn pair(&self) -> Option<&PairDoc> {
        match self {
            Document::Empty => None,
            Document::Pair(p) => Some(p),
            Document::Sequence(s) => s.pair.as_ref(),
        }
    }

    pub fn pair_mut(&mut self) -> Option<&mut PairDoc> {
        match self {
            Document::Empty => None,
            Document::Pair(p) => Some(p),
            Document::Sequence(s) => s.pair.as_mut(),
        }
    }

    /// The sequence on show, if one is open.
    pub fn sequence(&self) -> Option<&SequenceDoc> {
        match self {
            Document::Sequence(s) => Some(s),
            _ => None,
        }
    }

    pub fn sequence_mut(&mut self) -> Option<&mut SequenceDoc> {
        match self {
            Document::Sequence(s) => Some(s),
            _ => None,
        }
    }

    /// The selected pair's scene.
    pub fn scene(&self) -> Option<&Arc<PairModel>> {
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
