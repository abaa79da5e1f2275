//! The pair model: a two-view prediction made ready for display — RGB images, the point cloud on
//! its way to the GPU, k-d trees of both pointmaps, display ranges and run info — and
//! [`query`], the linked query over it. Built once per result, off the UI thread (the app's
//! network lane, the snapshot mode, `attn-stats`); every view reads it, nothing re-runs the network.

use std::path::PathBuf;
use std::sync::Arc;

use crate::engine::BackendChoice;
use crate::dynamic::formats::GtFile;
use crate::error::{Error, Result};
use crate::knn::PointIndex;
use crate::prediction::Prediction;
use crate::render::camera::Bounds;
use crate::render::colormap::quantile_range;
use crate::render::points::GpuPoint;
use crate::render::scene3d::Versioned;

pub mod matches;
pub mod query;

/// What a document is (a displayed pair, a sequence), across its versions: a result, the
/// sequence snapshots of a run and its final result. Every request derived from a document
/// names it by this; a render counter (`Versioned::generation`) only tells versions of what
/// the GPU draws apart.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct DocId(u64);

impl DocId {
    /// An id no other document has.
    pub fn fresh() -> Self {
        static NEXT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(1);
        Self(NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed))
    }
}

/// Which input view: 0 = image 1, 1 = image 2.
pub type ViewIdx = usize;

/// What the side panel shows about where a result came from.
#[derive(Clone, Debug, Default)]
pub struct RunInfo {
    /// Checkpoint (or prediction file) the result came from.
    pub source: String,
    /// Checkpoint family such as `512-dpt`, when known.
    pub family: Option<String>,
    pub backend: Option<String>,
    pub images: [String; 2],
    /// (stage, milliseconds).
    pub timings: Vec<(String, f64)>,
    /// The network run that made the result (the reverse run repeats it with the images swapped).
    pub inputs: Option<RunInputs>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct RunInputs {
    /// Checkpoint, backend and input size of the run.
    pub model: ModelKey,
    /// In the order the network saw them.
    pub images: [PathBuf; 2],
}

/// What a network run needs loaded and how it runs: checkpoint, backend and input size.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ModelKey {
    /// `.pth`, hub folder, `model.safetensors` or hub model id.
    pub spec: String,
    pub backend: BackendChoice,
    /// Network input size (512 or 224); `None` = the checkpoint's.
    pub size: Option<usize>,
}

impl ModelKey {
    /// Whether an engine loaded for `other` serves this key (the size is a run option).
    pub fn same_engine(&self, other: &ModelKey) -> bool {
        self.spec == other.spec && self.backend == other.backend
    }
}

/// A named per-pixel map of one view (depth, confidence, or one that another module adds,
/// such as pointmap flow or a dynamic mask).
#[derive(Clone, Debug)]
pub struct NamedMap {
    pub name: String,
    pub view: ViewIdx,
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

/// A camera to draw as a frustum in 3D (in view 1's frame).
#[derive(Clone, Copy, Debug)]
pub struct Frustum {
    pub view: ViewIdx,
    /// Camera-to-world (view 1's frame), column-major.
    pub cam_to_world: glam::Mat4,
    /// Focal length in pixels at the network resolution.
    pub focal: f32,
    pub width: usize,
    pub height: usize,
}

/// Results of other modules that the views show when present (dynamic scenes fill them).
#[derive(Clone, Debug, Default)]
pub struct Extras {
    pub frusta: Vec<Frustum>,
    /// Extra maps for the maps view.
    pub maps: Vec<NamedMap>,
    /// Masks in [0, 1] overlaid on the 2D views (e.g. dynamic, occlusion).
    pub masks: Vec<NamedMap>,
}

pub struct PairModel {
    /// This pair (a new result is a new pair; the same pair shown again keeps it).
    pub id: DocId,
    pub pred: Arc<Prediction>,
    pub info: RunInfo,
    /// `(width, height)` of each view at the network resolution.
    pub sizes: [(usize, usize); 2],
    pub rgb: [Vec<u8>; 2],
    /// View 1's pixels then view 2's, row-major: point `i` ↔ (view, pixel) through [`PairModel::point_id`].
    pub cloud: Arc<Versioned<Vec<GpuPoint>>>,
    pub index: [PointIndex; 2],
    /// Bounds of the confident points (all points if too few are confident).
    pub bounds: Bounds,
    pub depth_range: (f32, f32),
    pub conf_range: (f32, f32),
    /// Patch size of the token grid (16 for all released checkpoints).
    pub patch: usize,
    pub extras: Extras,
    /// The same pair with the images swapped, when it came with the result (a synthetic pair's
    /// SDAP targets, `snapshot --pred-reverse`); network runs get theirs in the analysis.
    pub reverse: Option<Arc<Prediction>>,
    /// The pair's ground truth when it came with the result (a synthetic pair, `snapshot --gt`).
    pub ground_truth: Option<(PathBuf, Arc<GtFile>)>,
}

/// The confidence threshold upstream's pose step uses; the default of the slider.
pub const DEFAULT_CONF_THRESHOLD: f32 = crate::confidence::DEFAULT_MIN_CONF;

impl PairModel {
    pub fn new(pred: Prediction, info: RunInfo, patch: usize) -> Result<Self> {
        let sizes = [(pred.view1.width(), pred.view1.height()), (pred.view2.width(), pred.view2.height())];
        for (v, (w, h)) in sizes.iter().enumerate() {
            let (pts, conf) = if v == 0 { (&pred.pts3d1, &pred.conf1) } else { (&pred.pts3d2, &pred.conf2) };
            if pts.data.len() != w * h * 3 || conf.data.len() != w * h {
                return Err(Error::invalid(format!(
                    "view {}: pointmap {:?} / confidence {:?} do not match the {w}x{h} image",
                    v + 1,
                    pts.shape,
                    conf.shape
                )));
            }
            if w % patch != 0 || h % patch != 0 {
                return Err(Error::invalid(format!("view {}: {w}x{h} is not a multiple of the patch size {patch}", v + 1)));
            }
        }
        let rgb = [pred.view1.rgb8(), pred.view2.rgb8()];
        let mut cloud = Vec::with_capacity(sizes[0].0 * sizes[0].1 + sizes[1].0 * sizes[1].1);
        for (v, img) in rgb.iter().enumerate() {
            let (pts, conf) = if v == 0 { (&pred.pts3d1, &pred.conf1) } else { (&pred.pts3d2, &pred.conf2) };
            let mask = if v == 0 { &pred.dyn_logit1 } else { &pred.dyn_logit2 };
            for i in 0..conf.data.len() {
                let p = [pts.data[3 * i], pts.data[3 * i + 1], pts.data[3 * i + 2]];
                let m = mask.as_ref().and_then(|t| t.data.get(i)).map(|&l| 1.0 / (1.0 + (-l).exp()));
                let c = [img[3 * i], img[3 * i + 1], img[3 * i + 2]];
                cloud.push(GpuPoint::new(p, conf.data[i], c, v as u8, m));
            }
        }
        let positions = |v: usize| -> Vec<[f32; 3]> {
            let t = if v == 0 { &pred.pts3d1 } else { &pred.pts3d2 };
            t.data.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()
        };
        let index = [PointIndex::new(&positions(0), None), PointIndex::new(&positions(1), None)];
        let confident: Vec<&GpuPoint> = cloud.iter().filter(|p| p.conf >= DEFAULT_CONF_THRESHOLD).collect();
        let chosen: Vec<&GpuPoint> = if confident.len() * 100 >= cloud.len() { confident } else { cloud.iter().collect() };
        let bounds = bounds_of(chosen.iter().map(|p| glam::Vec3::from(p.pos)));
        let depth_range = quantile_range(chosen.iter().map(|p| p.pos[2]), 0.02, 0.98).unwrap_or((0.0, 1.0));
        let conf_range = quantile_range(cloud.iter().map(|p| p.conf), 0.02, 0.98).unwrap_or((1.0, 2.0));
        Ok(Self {
            id: DocId::fresh(),
            pred: Arc::new(pred),
            info,
            sizes,
            rgb,
            cloud: Versioned::new(cloud),
            index,
            bounds,
            depth_range,
            conf_range,
            patch,
            extras: Extras::default(),
            reverse: None,
            ground_truth: None,
        })
    }

    /// Index of a pixel's point in [`PairModel::cloud`].
    pub fn point_id(&self, view: ViewIdx, x: usize, y: usize) -> usize {
        let off = if view == 0 { 0 } else { self.sizes[0].0 * self.sizes[0].1 };
        off + y * self.sizes[view].0 + x
    }

    /// The (view, x, y) of a point of [`PairModel::cloud`].
    pub fn pixel_of(&self, id: usize) -> (ViewIdx, usize, usize) {
        let n0 = self.sizes[0].0 * self.sizes[0].1;
        let (v, i) = if id < n0 { (0, id) } else { (1, id - n0) };
        (v, i % self.sizes[v].0, i / self.sizes[v].0)
    }

    pub fn point(&self, view: ViewIdx, x: usize, y: usize) -> [f32; 3] {
        self.cloud.data[self.point_id(view, x, y)].pos
    }

    pub fn conf(&self, view: ViewIdx, x: usize, y: usize) -> f32 {
        self.cloud.data[self.point_id(view, x, y)].conf
    }

    /// Depth map of a view: z in view 1's frame (view 1 is its own camera; view 2's points are
    /// expressed in view 1's frame, as the network predicts them).
    pub fn depth_map(&self, view: ViewIdx) -> Vec<f32> {
        let (w, h) = self.sizes[view];
        let off = self.point_id(view, 0, 0);
        self.cloud.data[off..off + w * h].iter().map(|p| p.pos[2]).collect()
    }

    pub fn conf_map(&self, view: ViewIdx) -> Vec<f32> {
        let (w, h) = self.sizes[view];
        let off = self.point_id(view, 0, 0);
        self.cloud.data[off..off + w * h].iter().map(|p| p.conf).collect()
    }

    /// Token grid `(rows, cols)` of a view.
    pub fn grid(&self, view: ViewIdx) -> (usize, usize) {
        (self.sizes[view].1 / self.patch, self.sizes[view].0 / self.patch)
    }

    /// The token of a pixel.
    pub fn token_of(&self, view: ViewIdx, x: usize, y: usize) -> usize {
        let (_, cols) = self.grid(view);
        (y / self.patch) * cols + x / self.patch
    }

    /// Centre pixel of a token.
    pub fn token_center(&self, view: ViewIdx, token: usize) -> [f32; 2] {
        let (_, cols) = self.grid(view);
        let p = self.patch as f32;
        [((token % cols) as f32 + 0.5) * p, ((token / cols) as f32 + 0.5) * p]
    }
}

/// Centre (mean) and radius (90th percentile distance) of points; robust to a few far outliers.
pub fn bounds_of(points: impl Iterator<Item = glam::Vec3>) -> Bounds {
    let pts: Vec<glam::Vec3> = points.filter(|p| p.is_finite()).collect();
    if pts.is_empty() {
        return Bounds { center: glam::Vec3::new(0.0, 0.0, 1.0), radius: 1.0 };
    }
    let center = pts.iter().copied().sum::<glam::Vec3>() / pts.len() as f32;
    let mut d: Vec<f32> = pts.iter().map(|p| p.distance(center)).collect();
    d.sort_by(f32::total_cmp);
    let radius = d[((d.len() - 1) as f32 * 0.9) as usize].max(1e-3);
    Bounds { center, radius }
}

/// The patch size implied by a prediction's attention (tokens vs pixels), else 16.
pub fn patch_size_of(pred: &Prediction) -> usize {
    let (w, h) = (pred.view2.width(), pred.view2.height());
    let keys = match &pred.attention {
        Some(a) => a.num_keys(crate::prediction::Direction::OneToTwo),
        None => pred
            .attn_rows
            .get(&crate::prediction::Direction::OneToTwo)
            .map_or(0, |r| r.rows.shape.last().copied().unwrap_or(0)),
    };
    if keys > 0 {
        let p = ((w * h) as f64 / keys as f64).sqrt().round() as usize;
        if p > 0 && (w / p) * (h / p) == keys {
            return p;
        }
    }
    16
}
