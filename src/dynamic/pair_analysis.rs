//! The dynamic-scene analysis of a displayed pair ([`crate::pair::PairModel`]): [`crate::dynamic`]
//! made ready for the app's views, the snapshot mode and `attn-stats`.
//!
//! Two parts, split by cost:
//! * [`DynamicResult`] is the expensive part, made once per scene off the UI thread (the app's derived lane,
//!   or the snapshot mode): focal(s), the relative pose by PnP, pointmap and camera-induced
//!   flows, the per-pixel errors the masks threshold, the camera frusta, and the ground truth at
//!   the network's input pixels when the pair has it.
//! * [`DynamicState`] is what the τ and t sliders change: the masks at the current thresholds,
//!   re-thresholded from the kept errors in milliseconds ([`crate::dynamic::Geometry::masks`]),
//!   never re-running the network or the geometry.
//!
//! Where the second order (images swapped) comes from: a network run repeated on the app's network lane
//! after the forward result is on screen, the reverse file of a snapshot (`--pred-reverse`), or
//! the SDAP targets of a synthetic pair. Without it, view 1 has no dynamic mask and neither view
//! an occlusion mask or focal2 (see [`crate::dynamic::analysis`]).
//!
//! Ground truth (`d2viz-gt` layout, [`crate::dynamic::formats`]) is found as `gt.safetensors`
//! in the folder of images named `image1.*` and `image2.*` (the synthetic pairs under
//! `assets/synthetic/`), or is the file a synthetic pair was opened from. It is brought to the
//! network's input pixels the way `d2viz eval` does ([`crate::dynamic::resample`]); when the file
//! has no true masks, SDAP's masks at τ = 3 px, t = 1 px stand in.

use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};
use std::time::Instant;

use nalgebra::Isometry3;
use serde::{Deserialize, Serialize};

use crate::pair::{DocId, Frustum, PairModel, ViewIdx};
use crate::dynamic::analysis::{AnalyzeParams, Geometry, Masks, PairPoints};
use crate::dynamic::camera::{rotation_error_deg, translation_direction_error_deg};
use crate::dynamic::formats::{GtFile, read_gt};
use crate::dynamic::map::{FlowMap, Mask, PointMap, ScalarMap, is_finite2};
use crate::dynamic::resample::{flow_to_input, plan_for, to_input};
use crate::dynamic::sdap;
use crate::error::{Error, Result};
use crate::prediction::{Prediction, ViewInput};
use crate::render::colormap::quantile_range;
use crate::render::points::GpuPoint;
use crate::render::scene3d::Versioned;
use crate::tensor::HostTensor;

/// Raw confidence given to ground-truth pointmaps fed as predictions: above the PnP threshold
/// (3) and the 3D view's default, so every point takes part and is drawn.
pub const GT_CONFIDENCE: f32 = 10.0;

/// Image stems a synthetic pair's folder holds beside its `gt.safetensors`.
const GT_IMAGE_STEMS: [&str; 2] = ["image1", "image2"];
const GT_FILE_NAME: &str = "gt.safetensors";
const IMAGE_EXTS: [&str; 4] = ["png", "jpg", "jpeg", "webp"];

/// Ground truth of a pair at the network's input pixels of each view.
#[derive(Clone, Debug)]
pub struct GroundTruthView {
    pub source: PathBuf,
    /// Focal (fx) of each view at the input resolution, pixels.
    pub focal: [f64; 2],
    /// View-2 camera → view-1 camera (world units).
    pub t_21: Isometry3<f64>,
    /// `flows[0]` = f on view-1 pixels, `flows[1]` = b on view-2 pixels.
    pub flows: [FlowMap; 2],
    pub dynamic: [Mask; 2],
    pub occlusion: [Mask; 2],
    /// Whether the masks are the file's true ones (else SDAP's at τ = 3, t = 1).
    pub true_masks: bool,
}

impl GroundTruthView {
    /// `file` brought to the input sizes `sizes[v] = (width, height)`.
    pub fn new(source: &Path, file: &GtFile, sizes: [(usize, usize); 2]) -> Result<Self> {
        let gt = &file.gt;
        let s = sdap::build(gt, 3.0, 1.0)?;
        let what = ["view-1 ground truth", "view-2 ground truth"];
        let original = [(gt.depth1.width, gt.depth1.height), (gt.depth2.width, gt.depth2.height)];
        let focal = std::array::from_fn(|v| {
            let k = if v == 0 { &gt.k1 } else { &gt.k2 };
            let (w, h) = original[v];
            let scale = plan_for(w, h, sizes[v]).map_or(1.0, |p| p.resized.0 as f64 / w as f64);
            k.fx * scale
        });
        let given = [&file.dyn1, &file.dyn2, &file.occ1, &file.occ2];
        let true_masks = given.iter().all(|m| m.is_some());
        // All four true masks, or all four of SDAP's: never a mix.
        let [d1, d2, o1, o2] = match given {
            [Some(d1), Some(d2), Some(o1), Some(o2)] => [d1, d2, o1, o2],
            _ => [&s.dyn1, &s.dyn2, &s.occ1, &s.occ2],
        };
        Ok(Self {
            source: source.to_path_buf(),
            focal,
            t_21: gt.t_21(),
            flows: [flow_to_input(&s.flow12, sizes[0], what[0])?, flow_to_input(&s.flow21, sizes[1], what[1])?],
            dynamic: [to_input(d1, sizes[0], what[0])?, to_input(d2, sizes[1], what[1])?],
            occlusion: [to_input(o1, sizes[0], what[0])?, to_input(o2, sizes[1], what[1])?],
            true_masks,
        })
    }
}

/// The analysis of one scene (everything but the thresholding).
#[derive(Debug)]
pub struct DynamicResult {
    /// Unique per result (texture keys).
    pub id: u64,
    /// The pair it belongs to.
    pub scene: DocId,
    pub geometry: Geometry,
    /// Both orders went in (the reverse run or file was there).
    pub both_orders: bool,
    pub gt: Option<GroundTruthView>,
    /// View 1 at the identity, view 2 at `T_21`.
    pub frusta: Vec<Frustum>,
    /// Things the user should know that did not stop the analysis (a ground truth that did not load).
    pub notes: Vec<String>,
    /// Time of the geometry, milliseconds (not counting a reverse network run).
    pub millis: f64,
    flow_radius: [OnceLock<f32>; 2],
}

impl DynamicResult {
    /// Analyse `scene`'s prediction, with the reverse run when given; `gt` is shown beside.
    pub fn compute(scene: &PairModel, reverse: Option<&Prediction>, gt: Option<(&Path, &GtFile)>, params: &AnalyzeParams) -> Result<Self> {
        let t0 = Instant::now();
        let fwd = PairPoints::from_prediction(&scene.pred)?;
        let rev = reverse.map(PairPoints::from_prediction).transpose()?;
        let geometry = Geometry::new(&fwd, rev.as_ref(), params)?;
        let millis = t0.elapsed().as_secs_f64() * 1e3;
        let mut notes = Vec::new();
        let gt = match gt {
            Some((path, file)) => match GroundTruthView::new(path, file, scene.sizes) {
                Ok(g) => Some(g),
                Err(e) => {
                    notes.push(format!("{}: not shown: {e}", path.display()));
                    None
                }
            },
            None => None,
        };
        let frusta = frusta_of(&geometry);
        Ok(Self {
            id: crate::render::scene3d::next_generation(),
            scene: scene.id,
            geometry,
            both_orders: reverse.is_some(),
            gt,
            frusta,
            notes,
            millis,
            flow_radius: Default::default(),
        })
    }

    /// The flow magnitude a view's flow pictures saturate at: the 98th percentile of its
    /// pointmap and camera-induced flows, so colours compare across them (computed once).
    pub fn flow_radius(&self, v: ViewIdx) -> f32 {
        *self.flow_radius[v].get_or_init(|| {
            let g = &self.geometry;
            let (flow, cam) = if v == 0 { (g.flow_12.as_ref(), &g.cam_flow_12) } else { (Some(&g.flow_21), &g.cam_flow_21) };
            let mags = cam.data.iter().chain(flow.into_iter().flat_map(|f| f.data.iter())).filter(|p| is_finite2(p)).map(|p| p[0].hypot(p[1]));
            quantile_range(mags, 0.0, 0.98).map_or(1.0, |r| r.1.max(0.5))
        })
    }
}

fn mat4(pose: &Isometry3<f64>) -> glam::Mat4 {
    glam::DMat4::from_cols_slice(pose.to_homogeneous().as_slice()).as_mat4()
}

/// The two cameras in view 1's frame, each with its focal and image size.
pub fn frusta_of(g: &Geometry) -> Vec<Frustum> {
    vec![
        Frustum { view: 0, cam_to_world: glam::Mat4::IDENTITY, focal: g.focal1 as f32, width: g.size1.0, height: g.size1.1 },
        Frustum { view: 1, cam_to_world: mat4(&g.t_21), focal: g.focal2.unwrap_or(g.focal1) as f32, width: g.size2.0, height: g.size2.1 },
    ]
}

/// A per-pixel layer the dynamic views and the pair overlay can show.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum MaskKind {
    /// Derived dynamic mask at τ.
    Dynamic,
    /// Derived occlusion mask at t.
    Occlusion,
    /// Pixels with no counterpart in the other view (left out of the dynamic mask).
    Unmatched,
    /// σ(logit) of a dynamic-mask head.
    HeadProb,
    GtDynamic,
    GtOcclusion,
}

impl MaskKind {
    pub const ALL: [MaskKind; 6] = [MaskKind::Dynamic, MaskKind::Occlusion, MaskKind::Unmatched, MaskKind::HeadProb, MaskKind::GtDynamic, MaskKind::GtOcclusion];

    pub fn name(self) -> &'static str {
        match self {
            MaskKind::Dynamic => "dynamic mask",
            MaskKind::Occlusion => "occlusion mask",
            MaskKind::Unmatched => "unmatched",
            MaskKind::HeadProb => "σ(dynamic head)",
            MaskKind::GtDynamic => "dynamic (ground truth)",
            MaskKind::GtOcclusion => "occlusion (ground truth)",
        }
    }
}

/// A result and its masks at the current τ and t.
#[derive(Debug)]
pub struct DynamicState {
    pub result: Arc<DynamicResult>,
    pub masks: Masks,
    /// Changes at every re-threshold (texture keys).
    pub generation: u64,
    /// The masks against the ground truth (kept with the masks: the views ask every frame).
    pub comparison: Option<GtComparison>,
    /// The scene's cloud with the derived mask, for the 3D "dynamic mask" mode (built on demand).
    cloud: Option<(u64, Arc<Versioned<Vec<GpuPoint>>>)>,
}

fn bools(m: &Mask) -> Vec<f32> {
    m.data.iter().map(|&b| b as u8 as f32).collect()
}

impl DynamicState {
    pub fn new(result: Arc<DynamicResult>, tau: f32, t: f32) -> Self {
        let masks = result.geometry.masks(tau, t);
        let mut s = Self { result, masks, generation: crate::render::scene3d::next_generation(), comparison: None, cloud: None };
        s.comparison = s.compare_with_gt();
        s
    }

    /// Re-threshold when τ or t changed; true when the masks changed.
    pub fn set_thresholds(&mut self, tau: f32, t: f32) -> bool {
        if self.masks.tau == tau && self.masks.t == t {
            return false;
        }
        self.masks = self.result.geometry.masks(tau, t);
        self.generation = crate::render::scene3d::next_generation();
        self.comparison = self.compare_with_gt();
        true
    }

    pub fn geometry(&self) -> &Geometry {
        &self.result.geometry
    }

    /// Derived dynamic mask of a view (view 1 needs both orders).
    pub fn dynamic(&self, v: ViewIdx) -> Option<&Mask> {
        if v == 0 { self.masks.dyn1.as_ref() } else { Some(&self.masks.dyn2) }
    }

    pub fn occlusion(&self, v: ViewIdx) -> Option<&Mask> {
        if v == 0 { self.masks.occ1.as_ref() } else { self.masks.occ2.as_ref() }
    }

    /// Pixels of a view with no counterpart in the other (view 1 needs both orders).
    pub fn unmatched(&self, v: ViewIdx) -> Option<&Mask> {
        let g = self.geometry();
        if v == 0 { g.unmatched1.as_ref() } else { Some(&g.unmatched2) }
    }

    /// Distance of a view's matches in the other view, in local point spacings.
    pub fn match_gap(&self, v: ViewIdx) -> Option<&ScalarMap> {
        let g = self.geometry();
        if v == 0 { g.gap1.as_ref() } else { Some(&g.gap2) }
    }

    pub fn head_prob(&self, v: ViewIdx) -> Option<&ScalarMap> {
        let g = self.geometry();
        if v == 0 { g.dyn_prob1.as_ref() } else { g.dyn_prob2.as_ref() }
    }

    /// `‖f_cam − f‖` of a view (what τ thresholds).
    pub fn dynamic_error(&self, v: ViewIdx) -> Option<&ScalarMap> {
        let g = self.geometry();
        if v == 0 { g.dyn_err1.as_ref() } else { Some(&g.dyn_err2) }
    }

    /// The forward–backward error of a view (what t thresholds).
    pub fn fb_error(&self, v: ViewIdx) -> Option<&ScalarMap> {
        let g = self.geometry();
        if v == 0 { g.fb_err1.as_ref() } else { g.fb_err2.as_ref() }
    }

    /// Pointmap flow of a view's pixels into the other view: f for view 1 (both orders), b for view 2.
    pub fn flow(&self, v: ViewIdx) -> Option<&FlowMap> {
        let g = self.geometry();
        if v == 0 { g.flow_12.as_ref() } else { Some(&g.flow_21) }
    }

    /// Camera-induced flow of a view's pixels into the other view.
    pub fn camera_flow(&self, v: ViewIdx) -> &FlowMap {
        let g = self.geometry();
        if v == 0 { &g.cam_flow_12 } else { &g.cam_flow_21 }
    }

    pub fn gt(&self) -> Option<&GroundTruthView> {
        self.result.gt.as_ref()
    }

    /// Whether a layer exists for at least one view.
    pub fn has(&self, kind: MaskKind) -> bool {
        (0..2).any(|v| self.has_view(kind, v))
    }

    /// Whether a layer exists for a view (without building it).
    pub fn has_view(&self, kind: MaskKind, v: ViewIdx) -> bool {
        match kind {
            MaskKind::Dynamic => self.dynamic(v).is_some(),
            MaskKind::Occlusion => self.occlusion(v).is_some(),
            MaskKind::Unmatched => self.unmatched(v).is_some(),
            MaskKind::HeadProb => self.head_prob(v).is_some(),
            MaskKind::GtDynamic | MaskKind::GtOcclusion => self.gt().is_some(),
        }
    }

    /// A layer of a view as values in [0, 1].
    pub fn mask_values(&self, kind: MaskKind, v: ViewIdx) -> Option<Vec<f32>> {
        match kind {
            MaskKind::Dynamic => self.dynamic(v).map(bools),
            MaskKind::Occlusion => self.occlusion(v).map(bools),
            MaskKind::Unmatched => self.unmatched(v).map(bools),
            MaskKind::HeadProb => self.head_prob(v).map(|m| m.data.clone()),
            MaskKind::GtDynamic => self.gt().map(|g| bools(&g.dynamic[v])),
            MaskKind::GtOcclusion => self.gt().map(|g| bools(&g.occlusion[v])),
        }
    }

    /// Key of what a layer shows now (changes with τ/t for the derived masks).
    pub fn mask_key(&self, kind: MaskKind) -> (u64, u64) {
        match kind {
            MaskKind::Dynamic | MaskKind::Occlusion => (self.result.id, self.generation),
            _ => (self.result.id, 0),
        }
    }

    /// The cloud the 3D view draws in the "dynamic mask" colour mode when the checkpoint has no
    /// dynamic-mask head: `scene`'s points with the derived mask (1 dynamic, 0 static, unknown
    /// where a view has no mask). Rebuilt only when the masks change.
    pub fn mask_cloud(&mut self, scene: &PairModel) -> Arc<Versioned<Vec<GpuPoint>>> {
        if let Some((g, c)) = &self.cloud
            && *g == self.generation
        {
            return c.clone();
        }
        let mut points = scene.cloud.data.clone();
        for v in 0..2 {
            let off = scene.point_id(v, 0, 0);
            let n = scene.sizes[v].0 * scene.sizes[v].1;
            let mask = if v == 0 { self.masks.dyn1.as_ref() } else { Some(&self.masks.dyn2) };
            for (i, p) in points[off..off + n].iter_mut().enumerate() {
                p.mask = mask.map_or(-1.0, |m| m.data[i] as u8 as f32);
            }
        }
        let cloud = Versioned::new(points);
        self.cloud = Some((self.generation, cloud.clone()));
        cloud
    }
}

/// Rotation angle (degrees) and unit axis of a pose; axis `[0, 0, 0]` for no rotation.
pub fn rotation_angle_axis(pose: &Isometry3<f64>) -> (f64, [f64; 3]) {
    match pose.rotation.axis_angle() {
        Some((axis, angle)) => (angle.to_degrees(), [axis.x, axis.y, axis.z]),
        None => (0.0, [0.0; 3]),
    }
}

/// How far an estimate is from the ground truth.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GtComparison {
    pub rotation_deg: f64,
    pub translation_direction_deg: f64,
    /// IoU of the derived masks with the true ones per view (`None` without that mask).
    pub dynamic_iou: [Option<f64>; 2],
    pub occlusion_iou: [Option<f64>; 2],
}

impl DynamicState {
    fn compare_with_gt(&self) -> Option<GtComparison> {
        let gt = self.gt()?;
        let g = self.geometry();
        let iou = |a: Option<&Mask>, b: &Mask| a.and_then(|a| a.iou(b).ok());
        Some(GtComparison {
            rotation_deg: rotation_error_deg(&g.t_21, &gt.t_21),
            translation_direction_deg: translation_direction_error_deg(&g.t_21.translation.vector, &gt.t_21.translation.vector),
            dynamic_iou: std::array::from_fn(|v| iou(self.dynamic(v), &gt.dynamic[v])),
            occlusion_iou: std::array::from_fn(|v| iou(self.occlusion(v), &gt.occlusion[v])),
        })
    }
}

fn image_stem_path(dir: &Path, stem: &str) -> Option<PathBuf> {
    IMAGE_EXTS.iter().map(|e| dir.join(format!("{stem}.{e}"))).find(|p| p.is_file())
}

/// The ground truth of a pair, when the images are `image1.*` and `image2.*` (in that order) of a
/// folder holding a `gt.safetensors`.
pub fn ground_truth_beside(img1: &Path, img2: &Path) -> Option<PathBuf> {
    let stem = |p: &Path| p.file_stem().map(|s| s.to_string_lossy().into_owned());
    let dir = img1.parent()?;
    if img2.parent()? != dir || stem(img1)?.as_str() != GT_IMAGE_STEMS[0] || stem(img2)?.as_str() != GT_IMAGE_STEMS[1] {
        return None;
    }
    let gt = dir.join(GT_FILE_NAME);
    gt.is_file().then_some(gt)
}

/// The images `image1.*`, `image2.*` beside a ground-truth file.
pub fn ground_truth_images(gt: &Path) -> Result<[PathBuf; 2]> {
    let dir = gt.parent().unwrap_or(Path::new("."));
    let find = |stem: &str| {
        image_stem_path(dir, stem).ok_or_else(|| Error::file(gt, format!("no {stem}.png (or .jpg/.webp) beside it: a synthetic pair needs its images")))
    };
    Ok([find(GT_IMAGE_STEMS[0])?, find(GT_IMAGE_STEMS[1])?])
}

fn view_input(path: &Path, size: (usize, usize)) -> Result<ViewInput> {
    let img = image::open(path).map_err(|e| Error::file(path, e.to_string()))?.to_rgb8();
    let (w, h) = (img.width() as usize, img.height() as usize);
    if (w, h) != size {
        return Err(Error::file(path, format!("the image is {w}×{h}, its ground truth {}×{}", size.0, size.1)));
    }
    ViewInput::from_rgb8(w, h, img.as_raw())
}

fn points_tensor(m: &PointMap) -> Result<HostTensor> {
    HostTensor::new(vec![1, m.height, m.width, 3], m.data.iter().flatten().copied().collect())
}

fn gt_prediction(img1: ViewInput, img2: ViewInput, p1: &PointMap, p2: &PointMap) -> Result<Prediction> {
    let conf = |m: &PointMap| HostTensor::new(vec![1, m.height, m.width], vec![GT_CONFIDENCE; m.len()]);
    Ok(Prediction {
        view1: img1,
        view2: img2,
        pts3d1: points_tensor(p1)?,
        conf1: conf(p1)?,
        pts3d2: points_tensor(p2)?,
        conf2: conf(p2)?,
        dyn_logit1: None,
        dyn_logit2: None,
        attention: None,
        attn_rows: Default::default(),
    })
}

/// A synthetic pair opened without a network: its SDAP target pointmaps (τ = 3 px, t = 1 px) as
/// the forward prediction (`X̄^{1,1}`, `X̄^{2,1}`) and the reverse one (`X̄^{2,2}`, `X̄^{1,2}`), at
/// the ground truth's resolution, with the images beside the file; plus the ground truth itself.
pub fn ground_truth_predictions(gt_path: &Path) -> Result<(Prediction, Prediction, GtFile)> {
    let file = read_gt(gt_path)?;
    let s = sdap::build(&file.gt, 3.0, 1.0).map_err(|e| Error::file(gt_path, e.to_string()))?;
    let [p1, p2] = ground_truth_images(gt_path)?;
    let v1 = view_input(&p1, (s.pts3d_1.width, s.pts3d_1.height))?;
    let v2 = view_input(&p2, (s.pts3d_2.width, s.pts3d_2.height))?;
    let fwd = gt_prediction(v1.clone(), v2.clone(), &s.pts3d_1, &s.pts3d_2_in_1)?;
    let rev = gt_prediction(v2, v1, &s.pts3d_2, &s.pts3d_1_in_2)?;
    Ok((fwd, rev, file))
}

/// What an analysis is computed for: the pair, whether its second order goes in, and the
/// confidence threshold its PnP keeps pixels above (the app's slider).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct AnalysisKey {
    pub scene: DocId,
    pub both_orders: bool,
    /// [`AnalyzeParams::conf_threshold`] as `f32::to_bits` (a key compares exactly).
    pub conf_threshold: u32,
}

impl AnalysisKey {
    pub fn new(scene: DocId, both_orders: bool, params: &AnalyzeParams) -> Self {
        Self { scene, both_orders, conf_threshold: params.conf_threshold.to_bits() }
    }
}

#[derive(Debug)]
pub enum AnalysisOutcome {
    Done(Arc<DynamicResult>),
    Failed(String),
}

/// The analysis of `scene` (both orders when `reverse` is given), with the pair's ground truth
/// when it came with the scene or lies beside its images; `notes` go first among the result's
/// notes. Off the UI thread: it reads the ground truth and runs PnP.
pub fn analyse(scene: &PairModel, reverse: Option<&Prediction>, mut notes: Vec<String>, params: &AnalyzeParams) -> AnalysisOutcome {
    let beside = scene.info.inputs.as_ref().and_then(|i| ground_truth_beside(&i.images[0], &i.images[1]));
    let gt = match (&scene.ground_truth, beside) {
        (Some((p, g)), _) => Some((p.clone(), g.clone())),
        (None, Some(p)) => match read_gt(&p) {
            Ok(g) => Some((p, Arc::new(g))),
            Err(e) => {
                notes.push(format!("ground truth not shown: {e}"));
                None
            }
        },
        (None, None) => None,
    };
    match DynamicResult::compute(scene, reverse, gt.as_ref().map(|(p, g)| (p.as_path(), g.as_ref())), params) {
        Ok(mut r) => {
            r.notes.splice(0..0, notes);
            AnalysisOutcome::Done(Arc::new(r))
        }
        Err(e) => AnalysisOutcome::Failed(e.to_string()),
    }
}
