//! A sequence made ready for the views: the aligned scene of [`crate::scene`] (frames, cameras,
//! depth, confidence, dynamic masks), its point cloud on its way to the GPU (every pixel of every
//! frame, tagged with its frame and whether it moves, so the 4D filter is a uniform), the camera
//! geometry the 3D view draws, and the pairs of its scene graph, each one a full pair view away:
//! a pair is kept as its pointmaps (a run in the app) or as its `--keep-pairs` file (a
//! `reconstruct` output opened later) and becomes a [`PairModel`] when the pair picker selects it.
//!
//! Built once per result, off the UI thread (the app's network lane for a run or an opened folder). While a
//! run is in flight the network lane also builds partial ones ([`SequenceData::partial`]): the frames
//! and the pairs inferred so far, no alignment yet ([`SequenceData::aligned`] is false: no
//! cameras, depth, confidence, masks or point cloud), and the plan's pairs still to come.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::pair::{DocId, RunInfo, PairModel, bounds_of, patch_size_of};
use crate::dynamic::analysis::PairPoints;
use crate::dynamic::map::Mask;
use crate::scene::easi3r::{Agreement, FrameMasks, agreement};
use crate::error::{Error, Result};
use crate::prediction::Prediction;
use crate::render::camera::Bounds;
use crate::render::colormap::quantile_range;
use crate::render::points::GpuPoint;
use crate::render::scene3d::Versioned;
use crate::scene::AlignedScene;
use crate::scene::pairs::PairPrediction;

/// Where a pair's prediction is.
#[derive(Clone, Debug)]
pub enum PairSource {
    /// Kept from the run: pointmaps and confidences (no attention).
    Points(Arc<PairPoints>),
    /// A `reconstruct --keep-pairs` file (`pairs/<i>_<j>.safetensors`).
    File(PathBuf),
}

/// One ordered pair (i, j) of the sequence.
#[derive(Clone, Debug)]
pub struct PairEntry {
    pub i: usize,
    pub j: usize,
    pub source: PairSource,
}

/// A sequence in a job: the same version of the same sequence is the same job (a job for the
/// same sequence and pair is the same job; a run's next snapshot is another).
#[derive(Clone)]
pub struct SeqRef(pub Arc<SequenceData>);

impl PartialEq for SeqRef {
    fn eq(&self, other: &Self) -> bool {
        Arc::ptr_eq(&self.0, &other.0)
    }
}

impl std::fmt::Debug for SeqRef {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "SeqRef({}, {} frames)", self.0.source, self.0.num_frames())
    }
}

/// The pairs a partial sequence has not got yet.
#[derive(Clone, Debug, Default)]
pub struct Pending {
    /// The plan's pairs not inferred yet, in the order they run (the first one is running).
    pub pairs: Vec<(usize, usize)>,
    /// The run stopped (cancelled or failed): nothing more comes.
    pub stopped: bool,
}

/// Where a pair of the graph is, as the pair picker shows it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PairStatus {
    /// Inferred: its index in [`SequenceData::pairs`].
    Done(usize),
    /// Being inferred now.
    Running,
    /// Waiting for its turn.
    Waiting,
    /// Not inferred: the run stopped first (cancelled or failed).
    NotRun,
}

pub struct SequenceData {
    /// What the sequence is, across a run's partial snapshots and its result (the tiles, the
    /// selected pair and the pairs built for it carry over while it stays the same).
    pub id: DocId,
    /// Frames only (the rest empty) while not [`SequenceData::aligned`].
    pub scene: AlignedScene,
    /// Where it came from (the folder, or the checkpoint of a run).
    pub source: String,
    /// The image files when the sequence was run in the app (a pair's attention can then be
    /// computed again).
    pub paths: Option<Vec<PathBuf>>,
    pub pairs: Vec<PairEntry>,
    /// Every pixel of every frame, frame by frame, row-major ([`SequenceData::point_id`]).
    pub cloud: Arc<Versioned<Vec<GpuPoint>>>,
    offsets: Vec<usize>,
    pub bounds: Bounds,
    pub depth_range: (f32, f32),
    pub conf_range: (f32, f32),
    /// A sorted sample of the confidences (the percentile threshold reads it).
    conf_sorted: Vec<f32>,
    /// Camera → world of each frame as the renderer takes it.
    pub cam_to_world: Vec<glam::Mat4>,
    /// Notes of the run (initialisation, analysis).
    pub notes: Vec<String>,
    /// A partial sequence of a run: what is still to come (`None` once aligned).
    pub pending: Option<Pending>,
    /// Easi3R's attention-derived masks (`reconstruct --attn-dynamic`, or the app's run with
    /// them), set by [`SequenceData::set_masks`].
    pub attn_dynamic: Option<FrameMasks>,
    /// True dynamic masks at the frames' pixels: a scene folder's `dyn_gt/` (one PNG per frame in
    /// name order, non-zero = dynamic, brought to the frames' size as `infer` prepares images).
    pub truth_dynamic: Option<Vec<Mask>>,
    /// Easi3R's masks against the pointmap-flow masks and the truth (with Easi3R's masks).
    pub mask_agreement: Option<Agreement>,
}

impl SequenceData {
    pub fn new(scene: AlignedScene, pairs: Vec<PairEntry>, source: String) -> Result<Self> {
        let n = scene.num_frames();
        if n == 0 {
            return Err(Error::invalid(format!("{source}: a sequence without frames")));
        }
        if let Some(p) = pairs.iter().find(|p| p.i >= n || p.j >= n || p.i == p.j) {
            return Err(Error::invalid(format!("{source}: pair ({}, {}) does not fit the {n} frames", p.i, p.j)));
        }
        let mut cloud = Vec::new();
        let mut offsets = Vec::with_capacity(n);
        for f in 0..n {
            offsets.push(cloud.len());
            let pts = scene.pts3d(f);
            let rgb = &scene.frames[f].rgb;
            let conf = &scene.conf[f].data;
            let dynamic = scene.dynamic.as_ref().map(|d| &d[f].data);
            for (p, x) in pts.data.iter().enumerate() {
                let moving = dynamic.is_some_and(|d| d[p]);
                let mask = dynamic.map(|_| if moving { 1.0 } else { 0.0 });
                // A pixel without a finite point is kept (ids stay pixel ids) but never drawn.
                let c = if x.iter().all(|v| v.is_finite()) { conf[p] } else { f32::NEG_INFINITY };
                cloud.push(GpuPoint::new(*x, c, [rgb[3 * p], rgb[3 * p + 1], rgb[3 * p + 2]], 0, mask).in_frame(f as u32, moving));
            }
        }
        let confident: Vec<glam::Vec3> = cloud.iter().filter(|p| crate::confidence::ConfidenceFilter::DEFAULT.keeps(p.conf)).map(|p| glam::Vec3::from(p.pos)).collect();
        let bounds = if confident.len() * 100 >= cloud.len() { bounds_of(confident.into_iter()) } else { bounds_of(cloud.iter().map(|p| glam::Vec3::from(p.pos))) };
        let depth_range = quantile_range(scene.depth.iter().flat_map(|d| d.data.iter().copied()), 0.02, 0.98).unwrap_or((0.0, 1.0));
        let conf_range = quantile_range(cloud.iter().map(|p| p.conf), 0.02, 0.98).unwrap_or((1.0, 2.0));
        let step = (cloud.len() / 20_000).max(1);
        let mut conf_sorted: Vec<f32> = cloud.iter().step_by(step).map(|p| p.conf).filter(|c| c.is_finite()).collect();
        conf_sorted.sort_by(f32::total_cmp);
        let cam_to_world = scene.cam_to_world.iter().map(|p| glam::DMat4::from_cols_array(&p.to_homogeneous().as_slice().try_into().expect("4x4")).as_mat4()).collect();
        Ok(Self {
            id: DocId::fresh(),
            scene,
            source,
            paths: None,
            pairs,
            cloud: Versioned::new(cloud),
            offsets,
            bounds,
            depth_range,
            conf_range,
            conf_sorted,
            cam_to_world,
            notes: Vec::new(),
            pending: None,
            attn_dynamic: None,
            truth_dynamic: None,
            mask_agreement: None,
        })
    }

    /// A run's sequence so far: its frames, the pairs inferred (`pairs`, in the plan's order) and
    /// those to come; `id` is the run's (its result gets it too), `cloud` the run's empty one
    /// (one generation for all its snapshots, so the views' caches keep).
    pub fn partial(id: DocId, frames: Vec<crate::scene::pairs::FrameImage>, pairs: Vec<PairEntry>, pending: Pending, source: String, cloud: Arc<Versioned<Vec<GpuPoint>>>) -> Result<Self> {
        let n = frames.len();
        if n == 0 {
            return Err(Error::invalid(format!("{source}: a sequence without frames")));
        }
        if let Some((i, j)) = pairs.iter().map(|p| (p.i, p.j)).chain(pending.pairs.iter().copied()).find(|&(i, j)| i >= n || j >= n || i == j) {
            return Err(Error::invalid(format!("{source}: pair ({i}, {j}) does not fit the {n} frames")));
        }
        let scene = AlignedScene { frames, cam_to_world: Vec::new(), focal: Vec::new(), pp: Vec::new(), depth: Vec::new(), conf: Vec::new(), dynamic: None };
        Ok(Self {
            id,
            scene,
            source,
            paths: None,
            pairs,
            cloud,
            offsets: vec![0; n],
            bounds: Bounds { center: glam::Vec3::ZERO, radius: 1.0 },
            depth_range: (0.0, 1.0),
            conf_range: (1.0, 2.0),
            conf_sorted: Vec::new(),
            cam_to_world: Vec::new(),
            notes: Vec::new(),
            pending: Some(pending),
            attn_dynamic: None,
            truth_dynamic: None,
            mask_agreement: None,
        })
    }

    /// Whether the alignment is there (cameras, depth, confidence, masks, the point cloud).
    pub fn aligned(&self) -> bool {
        self.pending.is_none()
    }

    /// Pair (i, j)'s state, `None` when the plan has no such pair.
    pub fn pair_status(&self, i: usize, j: usize) -> Option<PairStatus> {
        if let Some(k) = self.find_pair(i, j) {
            return Some(PairStatus::Done(k));
        }
        let pending = self.pending.as_ref()?;
        let at = pending.pairs.iter().position(|&p| p == (i, j))?;
        Some(match (pending.stopped, at) {
            (true, _) => PairStatus::NotRun,
            (false, 0) => PairStatus::Running,
            (false, _) => PairStatus::Waiting,
        })
    }

    /// The pairs of a run, kept as their pointmaps.
    pub fn pairs_of(pairs: Vec<PairPrediction>) -> Vec<PairEntry> {
        pairs.into_iter().map(|p| PairEntry { i: p.i, j: p.j, source: PairSource::Points(Arc::new(p.points)) }).collect()
    }

    /// A `reconstruct` output folder (or its `scene.safetensors`): the scene, and its
    /// `pairs/*.safetensors` when they were kept (each named by its `view*.idx`). A MonST3R demo
    /// folder opens as its scene, its source naming the trajectory's quaternion order.
    pub fn open_dir(path: &Path) -> Result<Self> {
        if !path.exists() {
            return Err(Error::file(path, "not found (expected a `d2viz reconstruct --out` folder, with its scene.safetensors)"));
        }
        if crate::scene::demo::is_demo_dir(path) {
            let order = crate::scene::traj::QuatOrder::Wxyz;
            let source = format!("{} (MonST3R demo folder, pred_traj.txt read as `{}`)", path.display(), order.line_layout());
            return Self::new(crate::scene::demo::read_demo(path, order)?, Vec::new(), source);
        }
        let (dir, file) = if path.is_dir() { (path.to_path_buf(), path.join("scene.safetensors")) } else { (path.parent().unwrap_or(Path::new(".")).to_path_buf(), path.to_path_buf()) };
        if !file.is_file() {
            return Err(Error::file(&dir, "no scene.safetensors here (a `d2viz reconstruct --out` folder has one)"));
        }
        let scene = crate::scene::export::read_scene(&file)?;
        let mut pairs = Vec::new();
        let pairs_dir = dir.join("pairs");
        if let Ok(entries) = std::fs::read_dir(&pairs_dir) {
            let mut files: Vec<PathBuf> = entries.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.extension().is_some_and(|e| e == "safetensors")).collect();
            files.sort();
            for f in files {
                let (i, j) = crate::prediction::load_view_indices(&f)?.ok_or_else(|| Error::file(&f, "a kept pair without `view1.idx` / `view2.idx`"))?;
                pairs.push(PairEntry { i, j, source: PairSource::File(f) });
            }
        }
        let mut data = Self::new(scene, pairs, dir.display().to_string())?;
        let truth = truth_masks(&dir.join("dyn_gt"), &data)?;
        data.set_masks(FrameMasks::read(&file)?, truth).map_err(|e| Error::file(&file, e.to_string()))?;
        Ok(data)
    }

    /// Easi3R's masks and the true masks (each one per frame at its size, else an error naming
    /// the frame), with their agreement with the pointmap-flow masks.
    pub fn set_masks(&mut self, attn: Option<FrameMasks>, truth: Option<Vec<Mask>>) -> Result<()> {
        for (what, masks) in [("Easi3R's masks", attn.as_ref().map(|a| &a.masks)), ("the true masks", truth.as_ref())] {
            let Some(masks) = masks else { continue };
            if masks.len() != self.num_frames() {
                return Err(Error::invalid(format!("{what}: {} masks for {} frames", masks.len(), self.num_frames())));
            }
            if let Some((f, m)) = masks.iter().enumerate().find(|(f, m)| (m.width, m.height) != self.size(*f)) {
                let (w, h) = self.size(f);
                return Err(Error::invalid(format!("{what}: frame {f}'s mask is {}×{}, the frame {w}×{h}", m.width, m.height)));
            }
        }
        self.mask_agreement = attn.as_ref().map(|a| agreement(&a.masks, self.scene.dynamic.as_deref(), truth.as_deref())).transpose()?;
        self.attn_dynamic = attn;
        self.truth_dynamic = truth;
        Ok(())
    }

    pub fn num_frames(&self) -> usize {
        self.scene.num_frames()
    }

    pub fn size(&self, frame: usize) -> (usize, usize) {
        (self.scene.frames[frame].width, self.scene.frames[frame].height)
    }

    /// Index of a frame's pixel in [`SequenceData::cloud`].
    pub fn point_id(&self, frame: usize, x: usize, y: usize) -> usize {
        self.offsets[frame] + y * self.scene.frames[frame].width + x
    }

    /// The (frame, x, y) of a point of the cloud.
    pub fn pixel_of(&self, id: usize) -> (usize, usize, usize) {
        let f = self.offsets.partition_point(|&o| o <= id) - 1;
        let i = id - self.offsets[f];
        let w = self.scene.frames[f].width;
        (f, i % w, i / w)
    }

    /// The confidence at percentile `p` (0–100) of all pixels.
    pub fn conf_percentile(&self, p: f32) -> f32 {
        if self.conf_sorted.is_empty() {
            return 0.0;
        }
        let k = ((p.clamp(0.0, 100.0) / 100.0) * (self.conf_sorted.len() - 1) as f32).round() as usize;
        self.conf_sorted[k]
    }

    /// The camera centre of a frame.
    pub fn centre(&self, frame: usize) -> glam::Vec3 {
        self.cam_to_world[frame].transform_point3(glam::Vec3::ZERO)
    }

    /// The points of the neighbouring frames (f − 1, f + 1) nearest in 3D to pixel (x, y) of
    /// frame `f`, as `[frame, x, y]` (brute force: two frames per hover).
    pub fn neighbour_matches(&self, f: usize, x: usize, y: usize) -> Vec<[usize; 3]> {
        let q = glam::Vec3::from(self.cloud.data[self.point_id(f, x, y)].pos);
        if !q.is_finite() {
            return Vec::new();
        }
        let mut out = Vec::new();
        for g in [f.checked_sub(1), Some(f + 1)].into_iter().flatten().filter(|&g| g < self.num_frames()) {
            let start = self.offsets[g];
            let (w, h) = self.size(g);
            let best = self.cloud.data[start..start + w * h]
                .iter()
                .enumerate()
                .filter(|(_, p)| p.conf.is_finite())
                .map(|(i, p)| (glam::Vec3::from(p.pos).distance_squared(q), i))
                .min_by(|a, b| a.0.total_cmp(&b.0));
            if let Some((_, i)) = best {
                out.push([g, i % w, i / w]);
            }
        }
        out
    }

    /// The drawn point nearest `cursor` within `radius` pixels (front-most among those), as
    /// `[frame, x, y]`: a pass over the cloud, so on a click only.
    pub fn pick(&self, view_proj: &glam::Mat4, size: [f32; 2], cursor: [f32; 2], radius: f32, style: &crate::render::points::PointStyle) -> Option<[usize; 3]> {
        let mut best: Option<(f32, usize)> = None;
        for (i, p) in self.cloud.data.iter().enumerate() {
            if !style.shows(p) {
                continue;
            }
            let Some((s, depth)) = crate::render::camera::project(view_proj, glam::Vec3::from(p.pos), size) else { continue };
            if (s[0] - cursor[0]).powi(2) + (s[1] - cursor[1]).powi(2) <= radius * radius && best.is_none_or(|(d, _)| depth < d) {
                best = Some((depth, i));
            }
        }
        best.map(|(_, i)| {
            let (f, x, y) = self.pixel_of(i);
            [f, x, y]
        })
    }

    /// The pair (i, j)'s index, if the graph has it.
    pub fn find_pair(&self, i: usize, j: usize) -> Option<usize> {
        self.pairs.iter().position(|p| p.i == i && p.j == j)
    }

    /// Pair `k` as a prediction: read from its file, or made from its kept pointmaps and the
    /// two frames' images.
    pub fn pair_prediction(&self, k: usize) -> Result<Prediction> {
        let p = self.pairs.get(k).ok_or_else(|| Error::invalid(format!("no pair {k} in a sequence of {} pairs", self.pairs.len())))?;
        match &p.source {
            PairSource::File(f) => Prediction::load(f),
            PairSource::Points(pp) => crate::scene::pairs::pair_prediction(&self.scene.frames, p.i, p.j, pp),
        }
    }

    /// Pair `k` ready for the pair views, with the pair in the other order as its reverse run
    /// when the graph has it.
    pub fn pair_scene(&self, k: usize) -> Result<PairModel> {
        let pred = self.pair_prediction(k)?;
        self.scene_of_pair(k, pred)
    }

    /// A prediction of pair `k` (its own, or a run of the network on its frames) ready for the pair views.
    pub fn scene_of_pair(&self, k: usize, pred: Prediction) -> Result<PairModel> {
        let (i, j) = (self.pairs[k].i, self.pairs[k].j);
        let names = [&self.scene.frames[i].name, &self.scene.frames[j].name];
        let info = RunInfo { source: format!("{} · pair ({i}, {j})", self.source), images: names.map(|n| n.clone()), ..RunInfo::default() };
        let patch = patch_size_of(&pred);
        let mut scene = PairModel::new(pred, info, patch)?;
        if let Some(r) = self.find_pair(j, i) {
            scene.reverse = Some(Arc::new(self.pair_prediction(r)?));
        }
        Ok(scene)
    }
}

/// A scene folder's true dynamic masks (`dyn_gt/`, see [`SequenceData::truth_dynamic`]), `None`
/// without that folder.
fn truth_masks(dir: &Path, data: &SequenceData) -> Result<Option<Vec<Mask>>> {
    let Ok(entries) = std::fs::read_dir(dir) else { return Ok(None) };
    let mut files: Vec<PathBuf> = entries.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.extension().is_some_and(|e| e.eq_ignore_ascii_case("png"))).collect();
    files.sort();
    if files.len() != data.num_frames() {
        return Err(Error::file(dir, format!("{} mask PNGs for {} frames", files.len(), data.num_frames())));
    }
    let masks = files.iter().enumerate().map(|(f, p)| {
        let m = crate::dynamic::formats::read_mask_png(p)?;
        crate::dynamic::resample::to_input(&m, data.size(f), &p.display().to_string())
    });
    Ok(Some(masks.collect::<Result<_>>()?))
}
