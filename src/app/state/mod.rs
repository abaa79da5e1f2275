//! What the views share: the document (the pair on show, with its dynamic analysis and its
//! masks at the current τ and t), the settings (persisted), the query, the cameras, and what is
//! derived from the selected pair — correspondences, analysis, attention maps and statistics
//! through the background [`crate::app::lane::DerivedLane`], each value taken by its memo when
//! it arrives ([`AppState::apply_derived`]: the controller's event, or [`AppState::settle`]
//! where no controller owns the lane). The views read it (`&AppState`) and
//! send commands ([`crate::app::view::ViewCommand`]) that change it; what only one view reads
//! (its textures, its 3D segments) is that view's own ([`crate::app::view::ViewLocal`]), not
//! here. Nothing here runs the network.

pub mod analysis;
pub mod attention;
pub mod compare;

use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::app::widgets::View2d;
use crate::app::document::{Document, PairDoc, SequenceDoc};
use crate::dynamic::analysis::AnalyzeParams;
use analysis::PairAnalysis;
use crate::dynamic::pair_analysis::{DynamicResult, MaskKind};
use crate::pair::matches::{MatchKey, MatchSet};
use crate::app::controller::ModelBResult;
use crate::app::lane::{Arrival, DerivedLane, Memo};
use crate::pair::query::{HeadSel, LayerSel, Query, QueryResult, resolve};
use crate::pair::{DocId, DEFAULT_CONF_THRESHOLD, Frustum, PairModel};
use crate::scene::sequence_data::SequenceData;
use crate::render::camera::OrbitCamera;
use crate::render::colormap::Colormap;
use crate::render::points::{ColorMode, GpuPoint, PointStyle};
use crate::render::scene3d::Versioned;


/// Which map the 2D pair view lays over the images.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Overlay {
    None,
    Confidence,
    Depth,
    /// `Extras::masks[i]`.
    Mask(usize),
    /// A layer of the dynamic analysis.
    Dynamic(MaskKind),
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum MatchSource {
    NearestNeighbours,
    Attention,
    Both,
}

/// Settings kept between runs (eframe storage).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Settings {
    pub point_size: f32,
    pub color_mode: ColorMode,
    pub colormap: Colormap,
    pub conf_threshold: f32,
    pub show_view: [bool; 2],
    pub layer: LayerSel,
    pub head: HeadSel,
    pub overlay: Overlay,
    pub overlay_opacity: f32,
    pub attention_opacity: f32,
    pub match_source: MatchSource,
    pub match_count: usize,
    pub matches_in_3d: bool,
    pub show_frusta: bool,
    /// Run the dynamic analysis (pose, flow, masks) on each result.
    pub dynamic: bool,
    /// Also run the network with the images swapped (view-1 masks, occlusion, focal2).
    pub both_orders: bool,
    /// Dynamic threshold τ on ‖f_cam − f‖, pixels.
    pub tau: f32,
    /// Occlusion threshold t on the forward–backward error, pixels.
    pub occlusion_t: f32,
    /// Opacity of the masks over the images in the dynamic view.
    pub mask_opacity: f32,
    pub compare: compare::CompareSettings,
    /// A sequence run also computes Easi3R's masks (every pair keeps its attention until reduced).
    pub easi3r: bool,
    /// The attention-flow view's β, reciprocity and sink suppression.
    pub attn_flow: attention::FlowSettings,
}

impl Settings {
    /// The analysis's parameters: the slider's confidence threshold for its PnP (τ and t
    /// re-threshold its masks without a new analysis, see [`crate::dynamic::pair_analysis::DynamicState::set_thresholds`]).
    pub fn analyze_params(&self) -> AnalyzeParams {
        AnalyzeParams { tau: self.tau, t: self.occlusion_t, conf_threshold: self.conf_threshold, ..AnalyzeParams::default() }
    }
}

impl Default for Settings {
    fn default() -> Self {
        Self {
            point_size: 1.5,
            color_mode: ColorMode::Rgb,
            colormap: Colormap::Turbo,
            conf_threshold: DEFAULT_CONF_THRESHOLD,
            show_view: [true, true],
            layer: LayerSel::Mean,
            head: HeadSel::Mean,
            overlay: Overlay::None,
            overlay_opacity: 0.6,
            attention_opacity: 0.7,
            match_source: MatchSource::NearestNeighbours,
            match_count: 40,
            matches_in_3d: true,
            show_frusta: true,
            dynamic: true,
            both_orders: true,
            tau: 3.0,
            occlusion_t: 1.0,
            mask_opacity: 0.6,
            compare: Default::default(),
            easi3r: false,
            attn_flow: Default::default(),
        }
    }
}

pub struct AppState {
    /// What is open: the pair the views show.
    pub doc: Document,
    pub settings: Settings,
    pub query: Option<Query>,
    /// Derived from `query` and the head choice; refreshed by [`AppState::update_query`].
    pub query_result: Option<QueryResult>,
    pub camera: OrbitCamera,
    pub view2d: View2d,
    /// The controller's derived lane: runs the derived computations below off the UI thread.
    pub lane: DerivedLane,
    pub matches: MatchMemo,
    /// The dynamic analysis's geometry (the session asks for it, with the reverse run when wanted).
    pub analysis: PairAnalysis,
    /// Value under the cursor in a 2D view, for the status line.
    pub hover_text: Option<String>,
    /// The cloud the 3D view draws now ([`AppState::cloud_3d`]), kept in step by [`AppState::prepare`].
    pub shown_cloud: Option<Arc<Versioned<Vec<GpuPoint>>>>,
    /// Model B beside the pair's result (compare mode).
    pub compare: compare::CompareState,
    /// A sequence's selected pair made ready for the pair views: ((sequence, pair index), scene or why not).
    pub pair_scenes: Memo<(DocId, usize), PairScene>,
    /// Received attention and attention flow of the pair on show ([`attention`]).
    pub attn_maps: attention::AttnMaps,
}

/// A sequence's pair as the pair views take it, or why it could not be built.
pub type PairScene = std::result::Result<Arc<PairModel>, String>;

impl Default for AppState {
    fn default() -> Self {
        Self {
            doc: Document::Empty,
            settings: Settings::default(),
            query: None,
            query_result: None,
            camera: OrbitCamera::default(),
            view2d: View2d::default(),
            lane: DerivedLane::default(),
            matches: match_memo(),
            analysis: PairAnalysis::new("analysis", ""),
            hover_text: None,
            shown_cloud: None,
            compare: Default::default(),
            pair_scenes: Memo::new("pair scene"),
            attn_maps: Default::default(),
        }
    }
}

impl AppState {
    pub fn with_scene(scene: PairModel, settings: Settings) -> Self {
        Self::with_compared(scene, None, settings)
    }

    /// [`Self::with_scene`] with model B's result beside the scene (compare mode).
    pub fn with_compared(scene: PairModel, model_b: Option<ModelBResult>, settings: Settings) -> Self {
        let mut s = Self { settings, ..Self::default() };
        s.set_compared(Arc::new(scene), model_b);
        s
    }

    /// Show a new result: the camera is fitted, the query kept if it still fits the images.
    pub fn set_scene(&mut self, scene: Arc<PairModel>) {
        self.set_compared(scene, None);
    }

    /// [`Self::set_scene`] with model B's result beside it (compare mode).
    pub fn set_compared(&mut self, scene: Arc<PairModel>, model_b: Option<ModelBResult>) {
        self.prepare_pair(&scene);
        self.pair_scenes.clear();
        self.doc = Document::Pair(Box::new(PairDoc { scene, model_b, dynamic: None, dynamic_note: None }));
        self.after_pair();
    }

    /// Camera, query and selections for a pair about to be shown.
    fn prepare_pair(&mut self, scene: &Arc<PairModel>) {
        let keep_camera = self.doc.scene().is_some_and(|old| old.sizes == scene.sizes && old.bounds == scene.bounds);
        if !keep_camera {
            self.camera = OrbitCamera::looking_at(scene.bounds, 0.0, 0.0, 1.0);
            self.camera.fit(scene.bounds);
        }
        if let Some(q) = self.query
            && (q.x >= scene.sizes[q.view].0 || q.y >= scene.sizes[q.view].1)
        {
            self.query = None;
        }
        if let LayerSel::Layer(l) = self.settings.layer
            && l >= crate::pair::query::num_layers(&scene.pred)
        {
            self.settings.layer = LayerSel::Mean;
        }
        if let HeadSel::Head(h) = self.settings.head
            && h >= crate::pair::query::num_heads(&scene.pred)
        {
            self.settings.head = HeadSel::Mean;
        }
    }

    /// What was derived from the previous pair goes.
    fn after_pair(&mut self) {
        self.query_result = None;
        self.shown_cloud = None;
        self.matches.clear();
        self.analysis.clear();
        self.reset_compare();
        self.update_query();
    }

    /// Show a sequence from its first frame; its first pair is built for the pair views.
    pub fn set_sequence(&mut self, data: Arc<SequenceData>) {
        let pairs = data.pairs.len();
        self.doc = Document::Sequence(Box::new(SequenceDoc::new(data)));
        self.pair_scenes.clear();
        self.query = None;
        self.after_pair();
        if pairs > 0 {
            self.select_pair(0);
        }
    }

    /// A newer state of the sequence on show (a run's next partial snapshot, or its result):
    /// the frame, playback, selected pair and views stay; the 4D camera is fitted when the
    /// alignment arrives; the first pair to arrive is selected, and a selected pair built before
    /// its reverse arrived is built again with it. Another sequence opens as new.
    pub fn update_sequence(&mut self, data: Arc<SequenceData>) {
        let Some(seq) = self.doc.sequence_mut().filter(|s| s.data.id == data.id) else { return self.set_sequence(data) };
        let was_aligned = seq.data.aligned();
        let selected = seq.selected.map(|k| (seq.data.pairs[k].i, seq.data.pairs[k].j));
        let had_reverse = seq.pair.as_ref().is_some_and(|p| p.scene.reverse.is_some());
        seq.data = data;
        if !was_aligned && seq.data.aligned() {
            seq.camera = crate::app::document::SequenceDoc::fitted_camera(seq.data.bounds);
        }
        let again = match selected {
            None => (!seq.data.pairs.is_empty()).then_some(0),
            Some((i, j)) => match seq.data.find_pair(i, j) {
                Some(k) if seq.selected == Some(k) && (had_reverse || seq.data.find_pair(j, i).is_none()) => None,
                found => {
                    seq.selected = None;
                    if found.is_none() {
                        seq.pair = None;
                    }
                    found
                }
            },
        };
        if let Some(k) = again {
            // Built again even when the same pair was built from the previous snapshot.
            self.pair_scenes.clear();
            self.select_pair(k);
        }
    }

    /// Select pair `k` of the sequence: built on the derived lane, shown by the pair views once ready
    /// (the previous pair stays on show meanwhile; the latest choice wins).
    pub fn select_pair(&mut self, k: usize) {
        let Some(seq) = self.doc.sequence_mut() else { return };
        let Some(p) = seq.data.pairs.get(k) else { return };
        if seq.selected == Some(k) {
            return;
        }
        seq.selected = Some(k);
        if let Some(scene) = seq.with_attention.get(&k).cloned() {
            self.show_pair(scene);
            return;
        }
        seq.pair_note = Some(format!("Preparing pair ({}, {})…", p.i, p.j));
        let data = seq.data.clone();
        let key = (data.id, k);
        self.pair_scenes.request(&self.lane, key, move |c| {
            if c.is_cancelled() {
                return None;
            }
            Some(data.pair_scene(k).map(Arc::new).map_err(|e| e.to_string()))
        });
        self.install_pair();
    }

    /// Like [`Self::select_pair`] but waits for the pair (snapshots, tests).
    pub fn select_pair_blocking(&mut self, k: usize) {
        self.select_pair(k);
        self.wait_pair();
    }

    /// Wait for the selected pair being built, and show it.
    pub fn wait_pair(&mut self) {
        self.settle();
        self.install_pair();
    }

    /// Put the selected pair in place once it is built (a pair built for an older choice is dropped).
    fn install_pair(&mut self) {
        let Some((key, built)) = self.pair_scenes.take_fresh() else { return };
        let Some(seq) = self.doc.sequence() else { return };
        if seq.selected.map(|k| (seq.data.id, k)) != Some(key) {
            return;
        }
        match &*built {
            Ok(scene) => self.show_pair(scene.clone()),
            Err(e) => {
                if let Some(seq) = self.doc.sequence_mut() {
                    let p = &seq.data.pairs[key.1];
                    seq.pair_note = Some(format!("pair ({}, {}): {e}", p.i, p.j));
                }
            }
        }
    }

    /// Show `scene` as the sequence's selected pair.
    fn show_pair(&mut self, scene: Arc<PairModel>) {
        self.prepare_pair(&scene);
        if let Some(seq) = self.doc.sequence_mut() {
            seq.pair = Some(PairDoc { scene, model_b: None, dynamic: None, dynamic_note: None });
            seq.pair_note = None;
        }
        self.after_pair();
    }

    /// Pair `pair` of sequence `seq` run again with its attention: kept for the sequence, and
    /// shown when it is still the selected pair (false otherwise).
    pub fn set_pair_attention(&mut self, seq: DocId, pair: usize, scene: Arc<PairModel>) -> bool {
        let Some(doc) = self.doc.sequence_mut().filter(|s| s.data.id == seq) else { return false };
        doc.with_attention.clear();
        doc.with_attention.insert(pair, scene.clone());
        if doc.selected != Some(pair) {
            return false;
        }
        self.pair_scenes.cancel();
        self.show_pair(scene);
        true
    }

    /// Once per UI pass: the selected pair when it arrived, the playback, and the step keys
    /// (← →, space plays/pauses) while no text field has the keyboard.
    pub fn sync_sequence(&mut self, ctx: &egui::Context) {
        self.install_pair();
        let pass = ctx.cumulative_frame_nr();
        let keys = !ctx.egui_wants_keyboard_input();
        let Some(seq) = self.doc.sequence_mut() else { return };
        if seq.last_pass == Some(pass) {
            return;
        }
        seq.last_pass = Some(pass);
        // Capped so a stalled frame does not skip half the sequence.
        let dt = ctx.input(|i| i.stable_dt).min(0.5);
        seq.tick(dt);
        if keys {
            let (left, right, space) = ctx.input(|i| (i.key_pressed(egui::Key::ArrowLeft), i.key_pressed(egui::Key::ArrowRight), i.key_pressed(egui::Key::Space)));
            if left {
                seq.step(-1);
            }
            if right {
                seq.step(1);
            }
            if space {
                seq.playing = !seq.playing;
            }
        }
        if seq.playing {
            ctx.request_repaint();
        }
    }

    /// Show an analysis; ignored (false) when it belongs to another scene than the current one.
    pub fn set_dynamic(&mut self, result: Arc<DynamicResult>) -> bool {
        analysis::show(&mut self.doc, result, self.settings.tau, self.settings.occlusion_t)
    }

    /// Keep the masks at the sliders' τ and t (cheap: thresholds only). Called before each view.
    pub fn sync_dynamic(&mut self) {
        let (tau, t) = (self.settings.tau, self.settings.occlusion_t);
        if let Some(d) = self.doc.dynamic_mut() {
            d.set_thresholds(tau, t);
        }
    }

    /// Cameras to draw in 3D: the scene's own and the analysis's.
    pub fn frusta(&self) -> Vec<Frustum> {
        let mut out = self.doc.scene().map_or(Vec::new(), |s| s.extras.frusta.clone());
        if let Some(d) = self.doc.dynamic() {
            out.extend(d.result.frusta.iter().copied());
        }
        out
    }

    /// What the views read, brought in step before they draw (once per view, cheap when nothing
    /// changed): the masks at the sliders' τ and t, both models' query results, the 3D cloud,
    /// and the derived results that arrived.
    pub fn prepare(&mut self) {
        self.sync_dynamic();
        self.update_queries();
        self.shown_cloud = self.cloud_3d();
        self.apply_arrived();
    }

    /// A derived value that arrived (the session applies the controller's `EventKind::Derived`
    /// here): the memo whose slot it is takes it, or drops it when it is stale.
    pub fn apply_derived(&mut self, a: Arrival) {
        let _unclaimed = self.offer(a);
    }

    /// Offered to every memo, B's side's too (wherever [`Self::with_b`] has it now).
    fn offer(&mut self, a: Arrival) -> Option<Arrival> {
        let a = self.matches.offer(a)?;
        let a = self.analysis.offer(a)?;
        let a = self.pair_scenes.offer(a)?;
        let a = self.attn_maps.offer(a)?;
        self.compare.offer(a)
    }

    /// Apply what arrived on a lane no controller owns (snapshot, headless rendering, tests;
    /// on the app's lane the values come as the controller's events instead).
    pub fn apply_arrived(&mut self) {
        for a in self.lane.arrived() {
            self.apply_derived(a);
        }
    }

    /// The headless driver: wait until the derived lane is idle, then apply what arrived.
    pub fn settle(&mut self) {
        self.lane.wait_idle();
        self.apply_arrived();
    }

    /// The cloud the 3D view draws: in the "dynamic mask" mode without a dynamic-mask head, the
    /// derived mask's (rebuilt when τ moves); otherwise the scene's.
    pub fn cloud_3d(&mut self) -> Option<Arc<Versioned<Vec<GpuPoint>>>> {
        let scene = self.doc.scene()?.clone();
        let has_head = scene.pred.dyn_logit1.is_some() || scene.pred.dyn_logit2.is_some();
        match self.doc.dynamic_mut() {
            Some(d) if self.settings.color_mode == ColorMode::Mask && !has_head => Some(d.mask_cloud(&scene)),
            _ => Some(scene.cloud.clone()),
        }
    }

    /// Set (or move) the query; a pinned query moves only with `pin`.
    pub fn hover(&mut self, view: usize, x: usize, y: usize) {
        if self.query.is_some_and(|q| q.pinned) {
            return;
        }
        self.query = Some(Query { view, x, y, pinned: false });
        self.update_query();
    }

    pub fn pin(&mut self, view: usize, x: usize, y: usize) {
        self.query = Some(Query { view, x, y, pinned: true });
        self.update_query();
    }

    pub fn clear_query(&mut self) {
        self.query = None;
        self.query_result = None;
    }

    /// Recompute what the query shows if the query or the head choice changed.
    pub fn update_query(&mut self) {
        let (Some(scene), Some(q)) = (self.doc.scene(), self.query) else {
            self.query_result = None;
            return;
        };
        let fresh = self.query_result.as_ref().is_some_and(|r| {
            r.query.view == q.view && r.query.x == q.x && r.query.y == q.y && r.head == self.settings.head
        });
        if fresh {
            if let Some(r) = &mut self.query_result {
                r.query.pinned = q.pinned;
            }
            return;
        }
        self.query_result = Some(resolve(scene, q, self.settings.head));
    }

    pub fn point_style(&self) -> PointStyle {
        let s = &self.settings;
        let range = self.doc.scene().map_or((0.0, 1.0), |sc| match s.color_mode {
            ColorMode::Confidence => sc.conf_range,
            _ => sc.depth_range,
        });
        PointStyle {
            radius_px: s.point_size,
            confidence: crate::confidence::ConfidenceFilter::above(s.conf_threshold),
            color_mode: s.color_mode,
            colormap: s.colormap,
            value_range: range,
            show_view: s.show_view,
            stride: 1,
            frames: Default::default(),
        }
    }

    /// What the correspondence set should be computed for now.
    pub fn match_key(&self) -> Option<MatchKey> {
        let scene = self.doc.scene()?;
        Some(MatchKey {
            scene: scene.id,
            threshold: self.settings.conf_threshold,
            count: self.settings.match_count,
            layer: self.settings.layer,
        })
    }

    /// Keep the correspondences in step with the settings: at most one computation on the
    /// derived lane, the latest asked for; the previous set stays on show meanwhile.
    pub fn refresh_matches(&mut self) {
        if let (Some(scene), Some(key)) = (self.doc.scene().cloned(), self.match_key()) {
            self.matches.request(&self.lane, key, move |_| Some(crate::pair::matches::compute(&scene, key)));
        }
    }

    /// Like [`Self::refresh_matches`] but waits for the result (snapshots, tests).
    pub fn refresh_matches_blocking(&mut self) {
        self.refresh_matches();
        self.settle();
    }
}

/// The correspondences shown: the latest set and at most one computation on the derived lane.
pub type MatchMemo = Memo<MatchKey, MatchSet>;

/// A new, empty [`MatchMemo`].
pub fn match_memo() -> MatchMemo {
    Memo::new("matches")
}
