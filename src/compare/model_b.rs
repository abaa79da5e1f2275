//! Model B: a second checkpoint's result on the pair A shows, made ready for display and
//! compared with A — the similarity taking B's points onto A's (the rule is in [`super::align`]),
//! the difference maps, the metrics table against the ground truth and the attention
//! diagnostics of either model. Built off the UI thread (the app, the snapshot mode,
//! `attn-stats`); the app's compare mode draws it.

use std::path::PathBuf;
use std::sync::Arc;

use super::align::{Alignment, check_same_inputs, fit_b_to_a};
use super::attn_stats::{AttnStats, QuerySample, Rows, attention_stats, query_samples};
use super::diff::{self, DiffStats};
use super::metrics::{Estimate, ModelMetrics, Truth, model_metrics};
use crate::dynamic::analysis::Masks;
use crate::dynamic::map::{Mask, ScalarMap};
use crate::dynamic::metrics::Align;
use crate::dynamic::pair_analysis::{DynamicResult, GroundTruthView};
use crate::error::Result;
use crate::pair::query::{HeadSel, QueryResult, attention_row, available_token, num_heads, num_layers};
use crate::pair::{DEFAULT_CONF_THRESHOLD, PairModel, ViewIdx};
use crate::prediction::{Direction, Prediction};
use crate::render::colormap::quantile_range;
use crate::render::points::GpuPoint;
use crate::render::scene3d::Versioned;

/// B's result on A's inputs, made ready for the views.
pub struct ModelB {
    pub scene: Arc<PairModel>,
    /// B → A, or why there is none (the 3D view then shows B's cloud as it came).
    pub fit: std::result::Result<Alignment, String>,
    /// B's cloud mapped into A's frame by the fit, point for point like `scene.cloud`.
    pub aligned: Arc<Versioned<Vec<GpuPoint>>>,
}

impl ModelB {
    /// B's `scene` beside A's prediction `a` (same input pixels, else an error naming the sizes).
    pub fn new(a: &Prediction, scene: PairModel) -> Result<Self> {
        check_same_inputs(a, &scene.pred)?;
        let fit = fit_b_to_a(a, &scene.pred, DEFAULT_CONF_THRESHOLD).map_err(|e| e.to_string());
        let aligned = match &fit {
            Ok(f) => Versioned::new(scene.cloud.data.iter().map(|p| GpuPoint { pos: f.sim.apply_f32(&p.pos), ..*p }).collect()),
            Err(_) => scene.cloud.clone(),
        };
        Ok(Self { scene: Arc::new(scene), fit, aligned })
    }

    /// B's point of a pixel, in A's frame.
    pub fn aligned_point(&self, view: ViewIdx, x: usize, y: usize) -> [f32; 3] {
        self.aligned.data[self.scene.point_id(view, x, y)].pos
    }

    /// A point of B's frame in A's.
    pub fn to_a(&self, p: [f32; 3]) -> [f32; 3] {
        self.fit.as_ref().map_or(p, |f| f.sim.apply_f32(&p))
    }
}

/// The name a result goes by in labels: its checkpoint's (or file's) last path component.
pub fn model_name(scene: &PairModel) -> String {
    let s = &scene.info.source;
    let name = std::path::Path::new(s).file_name().map_or_else(|| s.clone(), |n| n.to_string_lossy().into_owned());
    match &scene.info.family {
        Some(f) => format!("{name} ({f})"),
        None => name,
    }
}

/// Dynamic masks A xor B per view (`None` where a model has no mask).
pub type XorMasks = Arc<[Option<Mask>; 2]>;

/// The difference maps of the pair (A − B), per view.
pub struct DiffMaps {
    /// `s` of `d_A ≈ s·d_B` (both views); `None` without a valid depth.
    pub scale: Option<f64>,
    pub depth: [Vec<f32>; 2],
    pub conf: [Vec<f32>; 2],
    pub depth_stats: [DiffStats; 2],
    pub conf_stats: [DiffStats; 2],
    /// Symmetric colour ranges: the 98th percentile of |Δ| over both views (1 when all are zero).
    pub depth_range: f32,
    pub conf_range: f32,
}

impl DiffMaps {
    pub fn new(a: &PairModel, b: &PairModel) -> Self {
        let da = [a.depth_map(0), a.depth_map(1)];
        let db = [b.depth_map(0), b.depth_map(1)];
        let scale = diff::depth_scale(&[&da[0], &da[1]], &[&db[0], &db[1]]);
        let depth: [Vec<f32>; 2] = std::array::from_fn(|v| diff::scaled_depth_difference(&da[v], &db[v], scale.unwrap_or(1.0)));
        let conf: [Vec<f32>; 2] = std::array::from_fn(|v| diff::difference(&a.conf_map(v), &b.conf_map(v)).unwrap_or_default());
        let range = |m: &[Vec<f32>; 2]| {
            let r = quantile_range(m.iter().flatten().map(|v| v.abs()), 0.0, 0.98).map_or(0.0, |r| r.1);
            if r > 0.0 { r } else { 1.0 }
        };
        Self {
            scale,
            depth_stats: [diff::stats(&depth[0]), diff::stats(&depth[1])],
            conf_stats: [diff::stats(&conf[0]), diff::stats(&conf[1])],
            depth_range: range(&depth),
            conf_range: range(&conf),
            depth,
            conf,
        }
    }
}

/// The metrics table: one row per model, against the pair's ground truth.
#[derive(Clone, Debug)]
pub struct MetricsTable {
    pub gt: PathBuf,
    /// A's row, then B's (`None` while that model's analysis is missing).
    pub rows: Vec<Option<ModelMetrics>>,
}

/// A result's attention diagnostics for queries of the view `dir` starts from.
pub fn stats_of(
    scene: &PairModel,
    dir: Direction,
    flow: &crate::dynamic::map::FlowMap,
    occluded: &Mask,
    queries: usize,
    radius: f32,
    cancel: Option<&std::sync::atomic::AtomicBool>,
) -> Result<AttnStats> {
    let samples = samples_of(scene, dir, flow, occluded, queries)?;
    stats_of_samples(scene, dir, &samples, radius, cancel)
}

/// The query tokens of `dir` that the diagnostics can use: with an attention row in the result
/// and a known correspondence (none when the result kept no rows that way, or `flow` leaves
/// them all occluded or outside the other image).
pub fn samples_of(scene: &PairModel, dir: Direction, flow: &crate::dynamic::map::FlowMap, occluded: &Mask, queries: usize) -> Result<Vec<QuerySample>> {
    let qv = if dir == Direction::OneToTwo { 0 } else { 1 };
    query_samples(scene.sizes[qv], scene.sizes[1 - qv], scene.patch, flow, Some(occluded), |t| available_token(scene, dir, t) == Some(t), queries)
}

/// [`stats_of`] on samples from [`samples_of`].
pub fn stats_of_samples(scene: &PairModel, dir: Direction, samples: &[QuerySample], radius: f32, cancel: Option<&std::sync::atomic::AtomicBool>) -> Result<AttnStats> {
    let qv = if dir == Direction::OneToTwo { 0 } else { 1 };
    let pred = &scene.pred;
    let row = |l: usize, h: usize, t: usize| attention_row(pred, dir, l, HeadSel::Head(h), t);
    let rows = Rows { row: &row, layers: num_layers(pred), heads: num_heads(pred), key_grid: scene.grid(1 - qv), patch: scene.patch };
    attention_stats(&rows, samples, radius, cancel)
}

/// The metrics of each model's analysis against `truth` (+ the depths of the file at `source`).
pub fn metrics_table(source: &std::path::Path, truth: &GroundTruthView, rows: &[Option<(Arc<DynamicResult>, Masks)>]) -> std::result::Result<MetricsTable, String> {
    let file = crate::dynamic::formats::read_gt(source).map_err(|e| e.to_string())?;
    let sizes = rows.iter().flatten().next().map(|(r, _)| [r.geometry.size1, r.geometry.size2]).ok_or("no analysis")?;
    let depth = |m: &ScalarMap, v: usize| crate::dynamic::resample::to_input(m, sizes[v], &format!("view-{} ground-truth depth", v + 1)).map_err(|e| e.to_string());
    let gt_depth = [depth(&file.gt.depth1, 0)?, depth(&file.gt.depth2, 1)?];
    let visible2 = truth.occlusion[1].map(|&o| !o);
    let t = Truth {
        depth: [Some(&gt_depth[0]), Some(&gt_depth[1])],
        flow21: Some(&truth.flows[1]),
        visible2: Some(&visible2),
        dynamic: [Some(&truth.dynamic[0]), Some(&truth.dynamic[1])],
    };
    let rows = rows
        .iter()
        .map(|r| {
            let Some((r, masks)) = r else { return Ok(None) };
            let g = &r.geometry;
            let est = Estimate { depth: [Some(&g.depth1), Some(&g.depth2)], flow21: Some(&g.flow_21), dynamic: [masks.dyn1.as_ref(), Some(&masks.dyn2)] };
            model_metrics(&est, &t, Align::Depth).map(Some).map_err(|e| e.to_string())
        })
        .collect::<std::result::Result<_, String>>()?;
    Ok(MetricsTable { gt: source.to_path_buf(), rows })
}

/// The query's matches in the other image for A and B, and the distance between them (pixels).
pub fn match_distance(a: &QueryResult, b: &QueryResult) -> Option<([usize; 2], [usize; 2], f32)> {
    let (ca, cb) = (a.corr?, b.corr?);
    Some((ca, cb, (ca[0] as f32 - cb[0] as f32).hypot(ca[1] as f32 - cb[1] as f32)))
}
