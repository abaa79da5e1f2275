//! Compare mode's part of the state ([`AppState::compare`]): a second checkpoint "B" run on the pair A shows, and what the views
//! derive from the two results.
//!
//! * [`ModelB`] is B's result as it arrives: built off the UI thread (the network lane, the snapshot
//!   mode) from B's run on A's preprocessed images (the rule is in [`crate::compare`]), with the
//!   similarity taking B's points onto A's and B's cloud in A's frame. It travels beside A's
//!   scene in A's document ([`crate::app::document::PairDoc::model_b`]), so whatever shows A's
//!   result — the app, "export views", snapshots — has B with it, and a new result drops the old B.
//! * [`CompareState`] (in [`AppState::compare`]) is what changes: B's side of the state — its
//!   document (scene and dynamic analysis), query result, correspondences, attention maps — swapped
//!   into the [`AppState`] by [`AppState::with_b`] to draw any view for B with that view's own
//!   code, while the query, the 3D camera, the 2D zoom and the settings stay shared; B's analysis,
//!   the metrics table and the attention diagnostics on the derived lane; B's clouds for the
//!   3D view (its mask colours, the overlay), memoised by what they show.
//! * An intervention ([`Intervention`]) stands in for the checkpoint's B: A's own checkpoint run
//!   again with key tokens out of the cross-attention — the dynamic mask's or a box's
//!   ([`MaskSource`]) — shown by the same views as any model B.

use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::app::document::{Document, PairDoc};
use crate::pair::DocId;
use super::MatchMemo;
use crate::app::messages::Messages;
use crate::app::lane::Memo;
use crate::app::widgets::{A_COLOR, B_COLOR};
use super::AppState;
use crate::compare::attn_stats::AttnStats;
use crate::compare::diff;
use crate::compare::model_b::{DiffMaps, MetricsTable, ModelB, XorMasks, match_distance, metrics_table, model_name, stats_of};
use crate::dynamic::analysis::Masks;
use crate::dynamic::map::Mask;
use crate::model::cross_attention::KeyMask;
use super::analysis::PairAnalysis;
use crate::dynamic::pair_analysis::{DynamicResult, DynamicState, GroundTruthView};
use crate::pair::query::{QueryResult, num_layers};
use crate::prediction::Direction;
use crate::render::points::GpuPoint;
use crate::render::scene3d::Versioned;

/// How the 3D view shows the two clouds in compare mode.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Layout3d {
    /// Two viewports, one camera: A's cloud left, B's (in A's frame) right.
    Beside,
    /// One viewport: A's points in A's colour, B's in B's.
    Overlay,
}

/// Where an intervention's masked key tokens come from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum MaskSource {
    /// The tokens of the dynamic analysis's masks (at least half their patch dynamic).
    Dynamic,
    /// The tokens a box dragged on the pair view overlaps.
    Box,
    /// The tokens of Easi3R's masks of the selected pair's two frames (a sequence that has them).
    Easi3r,
}

/// A box dragged on one image of the pair view, corners in its pixels.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MaskBox {
    pub view: usize,
    pub min: [f32; 2],
    pub max: [f32; 2],
}

/// Model B = A's checkpoint with `mask` out of the cross-attention, for the pair `scene`.
pub struct Intervention {
    pub scene: DocId,
    pub mask: KeyMask,
    pub b: Arc<ModelB>,
}

/// Compare mode's settings (part of [`super::Settings`], kept between runs).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct CompareSettings {
    /// With a model B, show every view for A and for B.
    pub enabled: bool,
    pub layout_3d: Layout3d,
    /// Size of the figure's PNG export, pixels.
    pub figure_size: [u32; 2],
    /// Query tokens of the attention diagnostics (0 = every token with a known correspondence).
    pub stats_queries: usize,
    /// Hit radius of the attention diagnostics, pixels (0 = one patch).
    pub stats_radius: f32,
    /// The key tokens an intervention masks.
    pub mask_source: MaskSource,
}

impl Default for CompareSettings {
    fn default() -> Self {
        Self { enabled: true, layout_3d: Layout3d::Beside, figure_size: [1600, 560], stats_queries: 0, stats_radius: 0.0, mask_source: MaskSource::Box }
    }
}

/// A cloud on its way to the 3D view.
type Cloud = Arc<Versioned<Vec<GpuPoint>>>;

/// What a metrics table was computed for: each model's analysis and masks.
type MetricsKey = [Option<(u64, u64)>; 2];

/// What attention diagnostics were computed for.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StatsKey {
    pub scene: DocId,
    pub dir: Direction,
    pub queries: usize,
    pub radius: f32,
    /// The analysis the ground-truth flow came with.
    pub gt: u64,
}

/// Attention diagnostics of one model, or why there are none.
pub enum StatsStatus {
    Ready(Arc<AttnStats>),
    Computing,
    Unavailable(String),
}

/// B's side of [`AppState`]: what [`AppState::with_b`] swaps in.
struct Side {
    doc: Document,
    query_result: Option<QueryResult>,
    matches: MatchMemo,
    attn_maps: super::attention::AttnMaps,
}

impl Default for Side {
    fn default() -> Self {
        Self {
            doc: Document::Empty,
            query_result: None,
            matches: super::match_memo(),
            attn_maps: Default::default(),
        }
    }
}

/// Compare mode's changing state (see the module doc).
pub struct CompareState {
    side: Side,
    /// True while B's side is swapped in.
    swapped: bool,
    /// B's dynamic analysis.
    pub analysis: PairAnalysis,
    pub(crate) metrics: Memo<MetricsKey, std::result::Result<MetricsTable, String>>,
    /// A's and B's attention diagnostics.
    pub(crate) stats: [Memo<StatsKey, std::result::Result<Arc<AttnStats>, String>>; 2],
    /// B's aligned cloud with its derived dynamic mask, for the mask colour mode.
    mask_cloud: Option<(u64, Cloud)>,
    /// A and B in one cloud, each in its colour (the 3D overlay).
    overlay: Option<((u64, u64), Cloud)>,
    /// The masked run shown as model B.
    intervention: Option<Intervention>,
    /// The box of [`MaskSource::Box`] (kept across pairs).
    pub mask_box: Option<MaskBox>,
    /// Whether a drag on the pair view draws `mask_box` instead of panning (kept across pairs).
    pub box_tool: bool,
}

impl CompareState {
    /// Take `a` when it is one of B's side's memos' ([`Memo::offer`]).
    pub(crate) fn offer(&mut self, a: crate::app::lane::Arrival) -> Option<crate::app::lane::Arrival> {
        let a = self.side.matches.offer(a)?;
        let a = self.side.attn_maps.offer(a)?;
        let a = self.analysis.offer(a)?;
        let a = self.metrics.offer(a)?;
        let [s0, s1] = &mut self.stats;
        s0.offer(s1.offer(a)?)
    }
}

impl Default for CompareState {
    fn default() -> Self {
        Self {
            side: Side::default(),
            swapped: false,
            analysis: PairAnalysis::new("analysis B", "model B: "),
            metrics: Memo::new("metrics"),
            stats: [Memo::new("attention stats A"), Memo::new("attention stats B")],
            mask_cloud: None,
            overlay: None,
            intervention: None,
            mask_box: None,
            box_tool: false,
        }
    }
}

fn swap_side(state: &mut AppState) {
    let side = &mut state.compare.side;
    std::mem::swap(&mut state.doc, &mut side.doc);
    std::mem::swap(&mut state.query_result, &mut side.query_result);
    std::mem::swap(&mut state.matches, &mut side.matches);
    std::mem::swap(&mut state.attn_maps, &mut side.attn_maps);
    state.compare.swapped = !state.compare.swapped;
}

/// The masks' key of an analysis: (result, generation).
fn mask_key(d: Option<&DynamicState>) -> Option<(u64, u64)> {
    d.map(|d| (d.result.id, d.generation))
}

impl AppState {
    /// Model B's result on the pair on show, when there is one.
    pub fn model_b(&self) -> Option<&Arc<ModelB>> {
        if self.compare.swapped {
            return None;
        }
        if let Some(i) = self.intervention() {
            return Some(&i.b);
        }
        self.doc.pair()?.model_b.as_ref()?.as_ref().ok()
    }

    /// The intervention shown as model B, when it is for the pair on show.
    pub fn intervention(&self) -> Option<&Intervention> {
        let id = self.doc.scene()?.id;
        self.compare.intervention.as_ref().filter(|i| i.scene == id)
    }

    /// Show the masked run `b` of the pair `scene` as model B (B's side starts afresh); false
    /// when that pair is no longer on show.
    pub fn set_intervention(&mut self, scene: DocId, mask: KeyMask, b: Arc<ModelB>) -> bool {
        if self.doc.scene().map(|s| s.id) != Some(scene) {
            return false;
        }
        self.reset_compare();
        self.compare.side.doc = Document::Pair(Box::new(PairDoc { scene: b.scene.clone(), model_b: None, dynamic: None, dynamic_note: None }));
        self.compare.intervention = Some(Intervention { scene, mask, b });
        true
    }

    /// Back to the checkpoint's model B (or none).
    pub fn clear_intervention(&mut self) {
        self.reset_compare();
    }

    /// The key tokens [`CompareSettings::mask_source`] picks on the pair on show, and a label
    /// naming them; or what is missing.
    pub fn intervention_mask(&mut self) -> std::result::Result<(KeyMask, String), String> {
        use crate::compare::intervention::{describe, tokens_in_box, tokens_of_mask};
        self.sync_dynamic();
        let scene = self.doc.scene().ok_or("no pair on show")?.clone();
        let mut mask = KeyMask::default();
        let what = match self.settings.compare.mask_source {
            MaskSource::Dynamic => {
                let d = self.doc.dynamic().ok_or("the pair has no dynamic analysis yet (side panel: dynamic analysis)")?;
                for (v, m) in mask.masked.iter_mut().enumerate() {
                    if let Some(dm) = d.dynamic(v) {
                        *m = tokens_of_mask(dm, scene.patch).map_err(|e| e.to_string())?;
                    }
                }
                format!("dynamic mask, {}", describe(&mask))
            }
            MaskSource::Box => {
                let b = self.compare.mask_box.ok_or("no box yet: turn the box tool on and drag on the pair view")?;
                let (w, h) = *scene.sizes.get(b.view).ok_or("the box is on no image of the pair")?;
                mask.masked[b.view] = tokens_in_box(w, h, scene.patch, b.min, b.max);
                format!("box, {}", describe(&mask))
            }
            MaskSource::Easi3r => {
                let seq = self.doc.sequence().ok_or("Easi3R's masks are a sequence's: open one and pick a pair")?;
                let attn = seq.data.attn_dynamic.as_ref().ok_or("this sequence has no Easi3R masks (see the attn-masks view)")?;
                let p = seq.selected.and_then(|k| seq.data.pairs.get(k)).ok_or("no pair of the sequence is selected")?;
                for (m, f) in mask.masked.iter_mut().zip([p.i, p.j]) {
                    *m = tokens_of_mask(&attn.masks[f], scene.patch).map_err(|e| e.to_string())?;
                }
                format!("Easi3R masks of frames {} and {}, {}", p.i, p.j, describe(&mask))
            }
        };
        Ok((mask, what))
    }

    /// Whether the views show A and B (a model B is there and compare mode is on).
    pub fn compare_active(&self) -> bool {
        self.settings.compare.enabled && self.model_b().is_some()
    }

    /// Start B's side afresh for the scene just set (from [`AppState::set_scene`]).
    pub fn reset_compare(&mut self) {
        let (mask_box, box_tool) = (self.compare.mask_box, self.compare.box_tool);
        self.compare = CompareState { mask_box, box_tool, ..CompareState::default() };
        if let Some(b) = self.model_b().cloned() {
            self.compare.side.doc = Document::Pair(Box::new(PairDoc { scene: b.scene.clone(), model_b: None, dynamic: None, dynamic_note: None }));
        }
    }

    /// Run `f` on the state with B's side swapped in: `doc` is B's (raw, in B's own frame), and so
    /// are the query result, correspondences and attention maps; the query, cameras and settings are
    /// the shared ones. `None` without a B. `f` must not reach for `compare`.
    pub fn with_b<R>(&mut self, f: impl FnOnce(&mut AppState) -> R) -> Option<R> {
        self.model_b()?;
        swap_side(self);
        self.sync_dynamic();
        self.update_query();
        let r = f(self);
        swap_side(self);
        Some(r)
    }

    /// B's analysis, when it is there.
    pub fn b_dynamic(&self) -> Option<&DynamicState> {
        if self.compare.swapped { None } else { self.compare.side.doc.dynamic() }
    }

    /// B's query result (kept in step by [`Self::update_queries`]).
    pub fn b_query(&self) -> Option<&QueryResult> {
        if self.compare.swapped { None } else { self.compare.side.query_result.as_ref() }
    }

    /// Refresh both models' query results and B's masks at the sliders' thresholds.
    pub fn update_queries(&mut self) {
        self.update_query();
        self.with_b(|_| ());
    }

    /// Show B's analysis; ignored (false) when it belongs to another B than the current one.
    pub fn set_b_dynamic(&mut self, result: Arc<DynamicResult>) -> bool {
        !self.compare.swapped && super::analysis::show(&mut self.compare.side.doc, result, self.settings.tau, self.settings.occlusion_t)
    }

    /// Each frame (the session), with a model B: take B's finished analysis and ask for it when
    /// it is missing, and keep the metrics table in step. Without B nothing happens (the τ and t
    /// sliders then start no work at all).
    pub fn poll_compare(&mut self, messages: &mut Messages) {
        let Some(b) = self.model_b().cloned() else { return };
        if !self.compare.swapped {
            self.compare.analysis.take(&mut self.compare.side.doc, self.settings.tau, self.settings.occlusion_t, messages);
        }
        if !self.settings.dynamic {
            self.compare.analysis.clear();
            if let Some(p) = self.compare.side.doc.pair_mut() {
                p.dynamic = None;
            }
        } else {
            let scene = b.scene.clone();
            let reverse = scene.reverse.clone();
            self.compare.analysis.request(&self.lane, scene, reverse, Vec::new(), self.settings.analyze_params());
        }
        self.refresh_metrics();
    }

    /// Whether B's analysis is on its way.
    pub fn compare_busy(&self) -> bool {
        self.compare.analysis.busy() || self.compare.metrics.busy() || self.compare.stats.iter().any(Memo::busy)
    }

    /// What the difference maps are computed from: A's and B's results.
    pub fn diff_key(&self) -> Option<(DocId, DocId)> {
        Some((self.doc.scene()?.id, self.model_b()?.scene.id))
    }

    /// The difference maps A − B (a few ms: the compare view keeps them by [`Self::diff_key`]).
    pub fn diff_maps(&self) -> Option<DiffMaps> {
        Some(DiffMaps::new(self.doc.scene()?, &self.model_b()?.scene))
    }

    /// What the masks A xor B are computed from: the generations of A's and B's masks.
    pub fn xor_key(&self) -> Option<(u64, u64)> {
        Some((self.doc.dynamic()?.generation, self.b_dynamic()?.generation))
    }

    /// Dynamic masks A xor B per view (`None` for a view where either model has no mask), at
    /// the thresholds [`AppState::prepare`] set.
    pub fn dynamic_xor(&self) -> Option<XorMasks> {
        let (a, b) = (self.doc.dynamic()?, self.b_dynamic()?);
        let x: [Option<Mask>; 2] = std::array::from_fn(|v| match (a.dynamic(v), b.dynamic(v)) {
            (Some(ma), Some(mb)) => diff::xor(ma, mb).ok(),
            _ => None,
        });
        Some(Arc::new(x))
    }

    /// B's cloud in A's frame as the 3D view draws it: with B's derived dynamic mask in the mask
    /// colour mode when B's checkpoint has no dynamic-mask head.
    pub fn b_cloud_3d(&mut self) -> Option<Cloud> {
        let b = self.model_b()?.clone();
        let has_head = b.scene.pred.dyn_logit1.is_some() || b.scene.pred.dyn_logit2.is_some();
        if self.settings.color_mode != crate::render::points::ColorMode::Mask || has_head {
            return Some(b.aligned.clone());
        }
        let scene = b.scene.clone();
        let (tau, t) = (self.settings.tau, self.settings.occlusion_t);
        let d = self.compare.side.doc.dynamic_mut()?;
        d.set_thresholds(tau, t);
        let masked = d.mask_cloud(&scene);
        if let Some((g, c)) = &self.compare.mask_cloud
            && *g == masked.generation
        {
            return Some(c.clone());
        }
        let c = Versioned::new(masked.data.iter().zip(&b.aligned.data).map(|(m, p)| GpuPoint { mask: m.mask, ..*p }).collect());
        self.compare.mask_cloud = Some((masked.generation, c.clone()));
        Some(c)
    }

    /// A's points in A's colour, then B's (in A's frame) in B's: the 3D overlay's cloud.
    pub fn overlay_cloud(&mut self) -> Option<Cloud> {
        let b = self.model_b()?.clone();
        let a = self.doc.scene()?.clone();
        let key = (a.cloud.generation, b.aligned.generation);
        if let Some((k, c)) = &self.compare.overlay
            && *k == key
        {
            return Some(c.clone());
        }
        let tint = |p: &GpuPoint, c: egui::Color32| GpuPoint::new(p.pos, p.conf, [c.r(), c.g(), c.b()], p.view(), None);
        let pts = a.cloud.data.iter().map(|p| tint(p, A_COLOR)).chain(b.aligned.data.iter().map(|p| tint(p, B_COLOR))).collect();
        let c = Versioned::new(pts);
        self.compare.overlay = Some((key, c.clone()));
        Some(c)
    }

    /// The ground truth at the input pixels, from whichever analysis has it.
    pub fn compare_gt(&self) -> Option<(u64, &GroundTruthView)> {
        let a = self.doc.dynamic().and_then(|d| d.gt().map(|g| (d.result.id, g)));
        a.or_else(|| self.b_dynamic().and_then(|d| d.gt().map(|g| (d.result.id, g))))
    }

    /// Keep the metrics table in step with the analyses and masks (on the derived lane: it reads the
    /// ground truth's depths); only with a model B.
    pub fn refresh_metrics(&mut self) {
        if !self.metrics_wanted() {
            return;
        }
        let key: MetricsKey = [mask_key(self.doc.dynamic()), mask_key(self.b_dynamic())];
        let Some((_, gt)) = self.compare_gt() else { return };
        let source = gt.source.clone();
        let rows: Vec<Option<(Arc<DynamicResult>, Masks)>> = [self.doc.dynamic(), self.b_dynamic()].into_iter().map(|d| d.map(|d| (d.result.clone(), d.masks.clone()))).collect();
        let Some(truth) = rows.iter().flatten().find_map(|(r, _)| r.gt.clone()) else { return };
        self.compare.metrics.request(&self.lane, key, move |_| Some(metrics_table(&source, &truth, &rows)));
    }

    /// Whether the metrics table for the masks on show is neither there nor on its way (and
    /// could be: a model B and a ground truth are there).
    pub fn metrics_wanted(&self) -> bool {
        if self.model_b().is_none() || self.compare_gt().is_none() {
            return false;
        }
        let key: MetricsKey = [mask_key(self.doc.dynamic()), mask_key(self.b_dynamic())];
        let m = &self.compare.metrics;
        m.key() != Some(&key) && m.pending_key() != Some(&key)
    }

    /// The metrics table (possibly for older masks while a newer one computes).
    pub fn metrics_table(&self) -> Option<&std::result::Result<MetricsTable, String>> {
        self.compare.metrics.value().map(|v| &**v)
    }

    /// What model `model`'s (0: A, 1: B) attention diagnostics for queries in `dir` are computed
    /// for, with its scene and the ground truth's flow and occlusion of the query view; or why
    /// there are none.
    fn stats_job(&self, model: usize, dir: Direction) -> std::result::Result<(StatsKey, Arc<crate::pair::PairModel>, &GroundTruthView), String> {
        let scene = match model {
            0 => self.doc.scene().cloned(),
            _ => self.model_b().map(|b| b.scene.clone()),
        };
        let scene = scene.ok_or("no model B")?;
        if num_layers(&scene.pred) == 0 {
            return Err("this result has no cross-attention".into());
        }
        let (gt_id, gt) = self.compare_gt().ok_or("needs the pair's ground-truth flow: a synthetic pair (assets/synthetic), or `d2viz attn-stats --flow21`")?;
        let c = &self.settings.compare;
        let radius = if c.stats_radius > 0.0 { c.stats_radius } else { scene.patch as f32 };
        Ok((StatsKey { scene: scene.id, dir, queries: c.stats_queries, radius, gt: gt_id }, scene, gt))
    }

    /// Ask for the attention diagnostics of A (`model` 0) or B (1) for queries in the view `dir`
    /// starts from, unless they are there or on their way; the ground-truth flow comes with the
    /// pair's analysis.
    pub fn request_attention_stats(&mut self, model: usize, dir: Direction) {
        let Ok((key, scene, gt)) = self.stats_job(model, dir) else { return };
        let memo = &self.compare.stats[model.min(1)];
        if memo.key() == Some(&key) || memo.pending_key() == Some(&key) {
            return;
        }
        let qv = if dir == Direction::OneToTwo { 0 } else { 1 };
        let (flow, occ) = (gt.flows[qv].clone(), gt.occlusion[qv].clone());
        self.compare.stats[model.min(1)].request(&self.lane, key, move |cancel| {
            Some(stats_of(&scene, dir, &flow, &occ, key.queries, key.radius, Some(&cancel.flag())).map(Arc::new).map_err(|e| e.to_string()))
        });
    }

    /// The attention diagnostics as they are now ([`Self::request_attention_stats`] asks for them).
    pub fn attention_stats(&self, model: usize, dir: Direction) -> StatsStatus {
        let key = match self.stats_job(model, dir) {
            Ok((key, _, _)) => key,
            Err(why) => return StatsStatus::Unavailable(why),
        };
        let memo = &self.compare.stats[model.min(1)];
        match (memo.key() == Some(&key), memo.value()) {
            (true, Some(v)) => match &**v {
                Ok(s) => StatsStatus::Ready(s.clone()),
                Err(e) => StatsStatus::Unavailable(e.clone()),
            },
            _ => StatsStatus::Computing,
        }
    }
}

/// What the comparison found, for `compare.json` beside the snapshot's PNGs.
pub fn summary_json(state: &mut AppState) -> Option<serde_json::Value> {
    let b = state.model_b()?.clone();
    let a = state.doc.scene()?.clone();
    state.prepare();
    let d = state.diff_maps()?;
    let xor = state.dynamic_xor();
    let fit = match &b.fit {
        Ok(f) => serde_json::json!({
            "scale": f.sim.scale,
            "rotation_deg": f.rotation_deg(),
            "translation": [f.sim.translation.x, f.sim.translation.y, f.sim.translation.z],
            "points": f.points,
            "confident": f.confident,
            "rms": f.rms,
        }),
        Err(e) => serde_json::json!({ "error": e }),
    };
    let dyn_stats = |v: usize| xor.as_ref().and_then(|x| x[v].as_ref()).map(diff::mask_stats);
    let (qa, qb) = (state.query_result.clone(), state.b_query().cloned());
    let query = match (&qa, &qb) {
        (Some(qa), Some(qb)) => {
            let layer = state.settings.layer;
            let att = match (&qa.attention, &qb.attention) {
                (Some(x), Some(y)) => diff::difference(x.selected(layer), y.selected(layer)).ok().map(|v| diff::stats(&v)),
                _ => None,
            };
            let m = match_distance(qa, qb);
            serde_json::json!({
                "view": qa.query.view + 1, "x": qa.query.x, "y": qa.query.y,
                "match_a": m.map(|m| m.0), "match_b": m.map(|m| m.1), "match_distance_px": m.map(|m| m.2),
                "attention_diff": att,
            })
        }
        _ => serde_json::Value::Null,
    };
    let metrics = state.metrics_table().and_then(|t| t.as_ref().ok()).map(|t| serde_json::json!({ "gt": t.gt.display().to_string(), "a": t.rows.first(), "b": t.rows.get(1) }));
    Some(serde_json::json!({
        "a": model_name(&a),
        "b": model_name(&b.scene),
        "size": [[a.sizes[0].0, a.sizes[0].1], [a.sizes[1].0, a.sizes[1].1]],
        "fit_b_to_a": fit,
        "depth_scale": d.scale,
        "depth_diff": d.depth_stats,
        "conf_diff": d.conf_stats,
        "dynamic_xor": [dyn_stats(0), dyn_stats(1)],
        "query": query,
        "metrics": metrics,
    }))
}
