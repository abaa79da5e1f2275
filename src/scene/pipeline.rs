//! A sequence end to end, shared by `d2viz reconstruct` and the app: frames → pairs of the scene
//! graph → the network on every pair (each image preprocessed and encoded once) → dynamic masks →
//! global alignment. One call per sequence; progress through a callback, a cancel flag checked
//! between images, pairs and iterations, and (for a caller that shows results as they come) the
//! frames once loaded and each pair once inferred.
//!
//! Memory: per pair only its pointmaps and confidences are kept (8 floats per pixel; attention
//! is never kept); per image its preprocessed input and its encoder tokens.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use super::align::{AlignOptions, AlignedScene, Aligner};
use super::dynamic::dynamic_masks;
use super::frames::frame_name;
use super::graph::{SceneGraph, with_consecutive};
use super::pairs::{FrameImage, PairPrediction, PairSet};
use crate::dynamic::analysis::{AnalyzeParams, PairPoints};
use crate::engine::{Engine, RunOptions};
use crate::error::{Error, Result};
use crate::prediction::{Prediction, ViewInput};
use crate::preprocess;

/// Where a run is.
#[derive(Clone, Debug, PartialEq)]
pub enum Stage {
    /// Reading and preprocessing images.
    Load,
    /// Encoder passes over the images.
    Encode,
    /// Decoder and heads over the pairs.
    Pairs,
    Dynamic,
    Align,
}

#[derive(Clone, Debug)]
pub struct Progress {
    pub stage: Stage,
    pub done: usize,
    pub total: usize,
    /// Seconds left in this stage, from its pace so far.
    pub eta_s: Option<f64>,
}

pub type ProgressFn<'a> = &'a (dyn Fn(&Progress) + Sync);

/// What a run has made so far, as soon as it is made.
pub enum Partial<'a> {
    /// Every frame, preprocessed (before the first encoder pass).
    Frames(&'a [FrameImage]),
    /// One more pair of the plan, inferred (in the plan's order).
    Pair(&'a PairPrediction),
}

pub type PartialFn<'a> = &'a (dyn Fn(Partial<'_>) + Sync);

/// How a caller follows and stops a run: progress reports, a flag checked between images,
/// pairs and iterations (the run then returns `Error::Cancelled`), and optionally the partial
/// results.
#[derive(Clone, Copy)]
pub struct Control<'a> {
    pub progress: ProgressFn<'a>,
    pub cancel: Option<&'a Arc<AtomicBool>>,
    pub partial: Option<PartialFn<'a>>,
}

impl Control<'_> {
    /// Hand a partial result to the caller, when it asked for them.
    pub fn publish(&self, p: Partial<'_>) {
        if let Some(f) = self.partial {
            f(p);
        }
    }

    fn check(&self) -> Result<()> {
        if self.cancel.is_some_and(|c| c.load(Ordering::Relaxed)) { Err(Error::Cancelled) } else { Ok(()) }
    }

    fn flag(&self) -> Option<&AtomicBool> {
        self.cancel.map(|c| c.as_ref())
    }
}

#[derive(Clone, Debug)]
pub struct ReconstructOptions {
    pub graph: SceneGraph,
    /// Network input size (512 or 224); `None` = the checkpoint's.
    pub size: Option<usize>,
    /// Images stacked per encoder pass.
    pub encode_batch: usize,
    /// Skip the dynamic analysis (a scene known to be still).
    pub still: bool,
    pub analysis: AnalyzeParams,
    pub align: AlignOptions,
    /// Keep each pair's cross-attention q/k for the `each` callback of [`reconstruct`]
    /// (Easi3R's score, `reconstruct --attn-dynamic`); they are dropped after it.
    pub keep_attention: bool,
}

impl Default for ReconstructOptions {
    fn default() -> Self {
        Self {
            graph: SceneGraph::Complete,
            size: None,
            encode_batch: 4,
            still: false,
            analysis: super::dynamic::sequence_params(),
            align: AlignOptions::default(),
            keep_attention: false,
        }
    }
}

/// What a run made.
pub struct Reconstruction {
    pub scene: AlignedScene,
    /// Pairs of the scene graph (aligned) and extra consecutive pairs (analysis only).
    pub graph_pairs: usize,
    pub extra_pairs: usize,
    pub init_loss: f64,
    pub final_loss: f64,
    /// One line each: initialisation and analysis notes.
    pub notes: Vec<String>,
    /// Every pair the network ran, in the plan's order: the graph's `graph_pairs`, then the
    /// `extra_pairs` consecutive ones.
    pub pairs: Vec<PairPrediction>,
    /// Easi3R's masks, when asked for ([`super::easi3r::reconstruct_with_masks`]).
    pub attn_dynamic: Option<super::easi3r::FrameMasks>,
}

struct Clock {
    start: Instant,
}

impl Clock {
    fn eta(&self, done: usize, total: usize) -> Option<f64> {
        (done > 0).then(|| self.start.elapsed().as_secs_f64() / done as f64 * (total - done) as f64)
    }
}

/// The pairs a run needs: the graph's, then (unless `still`) the consecutive pairs it lacks.
pub fn planned_pairs(graph: &SceneGraph, frames: usize, still: bool) -> Result<(Vec<(usize, usize)>, usize)> {
    let pairs = graph.pairs(frames)?;
    let n = pairs.len();
    Ok(if still { (pairs, n) } else { (with_consecutive(&pairs, frames), n) })
}

/// Preprocess every image once.
pub fn load_frames(paths: &[PathBuf], size: usize, ctl: &Control<'_>) -> Result<(Vec<FrameImage>, Vec<ViewInput>)> {
    let clock = Clock { start: Instant::now() };
    let mut frames = Vec::with_capacity(paths.len());
    let mut views = Vec::with_capacity(paths.len());
    for (k, path) in paths.iter().enumerate() {
        ctl.check()?;
        let v = preprocess::load_image(path, size)?;
        let view = ViewInput { img: v.tensor() };
        frames.push(FrameImage { name: frame_name(path, k), index: k, width: view.width(), height: view.height(), rgb: view.rgb8().into() });
        views.push(view);
        (ctl.progress)(&Progress { stage: Stage::Load, done: k + 1, total: paths.len(), eta_s: clock.eta(k + 1, paths.len()) });
    }
    ctl.publish(Partial::Frames(&frames));
    Ok((frames, views))
}

/// The network on every pair, each image encoded once (`encode_batch` images per encoder pass).
/// `each` sees every prediction before it is reduced to its pointmaps (`--keep-pairs`).
pub fn infer_pairs(
    engine: &Engine,
    frames: Vec<FrameImage>,
    views: &[ViewInput],
    pairs: &[(usize, usize)],
    encode_batch: usize,
    ctl: &Control<'_>,
    each: impl FnMut(usize, usize, &Prediction) -> Result<()>,
) -> Result<PairSet> {
    infer_pairs_with(engine, frames, views, pairs, encode_batch, false, ctl, each)
}

/// [`infer_pairs`], with each prediction's cross-attention q/k kept for `each` when `keep_attention`.
#[allow(clippy::too_many_arguments)]
pub fn infer_pairs_with(
    engine: &Engine,
    frames: Vec<FrameImage>,
    views: &[ViewInput],
    pairs: &[(usize, usize)],
    encode_batch: usize,
    keep_attention: bool,
    ctl: &Control<'_>,
    mut each: impl FnMut(usize, usize, &Prediction) -> Result<()>,
) -> Result<PairSet> {
    let clock = Clock { start: Instant::now() };
    let mut tokens = Vec::with_capacity(views.len());
    for chunk in views.chunks(encode_batch.max(1)) {
        ctl.check()?;
        let imgs: Vec<_> = chunk.iter().map(|v| &v.img).collect();
        tokens.extend(engine.encode(&imgs, ctl.flag())?);
        (ctl.progress)(&Progress { stage: Stage::Encode, done: tokens.len(), total: views.len(), eta_s: clock.eta(tokens.len(), views.len()) });
    }
    let clock = Clock { start: Instant::now() };
    let opts = RunOptions { cancel: ctl.cancel.cloned(), keep_attention, ..Default::default() };
    let mut out = Vec::with_capacity(pairs.len());
    for (k, &(i, j)) in pairs.iter().enumerate() {
        ctl.check()?;
        let pred = engine.run_encoded(views[i].clone(), &tokens[i], views[j].clone(), &tokens[j], &opts)?;
        each(i, j, &pred)?;
        out.push(PairPrediction { i, j, points: PairPoints::from_prediction(&pred)? });
        ctl.publish(Partial::Pair(out.last().expect("pushed above")));
        (ctl.progress)(&Progress { stage: Stage::Pairs, done: k + 1, total: pairs.len(), eta_s: clock.eta(k + 1, pairs.len()) });
    }
    PairSet::new(frames, out)
}

/// Dynamic masks (unless `still`), then the alignment of the graph's pairs (the first
/// `graph_pairs` of `all`), on the current rayon pool (the caller installs the run's).
pub fn align_sequence(all: PairSet, graph_pairs: usize, opts: &ReconstructOptions, ctl: &Control<'_>) -> Result<Reconstruction> {
    let progress = ctl.progress;
    let mut notes = Vec::new();
    let dynamic = if opts.still {
        None
    } else {
        progress(&Progress { stage: Stage::Dynamic, done: 0, total: 1, eta_s: None });
        let (masks, n) = dynamic_masks(&all, &opts.analysis);
        notes.extend(n);
        progress(&Progress { stage: Stage::Dynamic, done: 1, total: 1, eta_s: None });
        Some(masks)
    };
    let extra_pairs = all.pairs.len() - graph_pairs;
    let PairSet { frames, mut pairs } = all;
    let extra = pairs.split_off(graph_pairs);
    let set = PairSet::new(frames, pairs)?;
    ctl.check()?;
    let mut aligner = Aligner::new(&set, dynamic, &opts.align)?;
    notes.extend(aligner.warnings.iter().cloned());
    let init_loss = aligner.loss();
    let clock = Clock { start: Instant::now() };
    let losses = aligner.run(
        |it| progress(&Progress { stage: Stage::Align, done: it.iter + 1, total: it.niter, eta_s: clock.eta(it.iter + 1, it.niter) }),
        ctl.flag(),
    )?;
    let final_loss = if losses.is_empty() { init_loss } else { aligner.loss() };
    let scene = aligner.scene();
    let mut pairs = set.pairs;
    pairs.extend(extra);
    Ok(Reconstruction { scene, graph_pairs, extra_pairs, init_loss, final_loss, notes, pairs, attn_dynamic: None })
}

/// Frames → aligned scene, with every pair the network ran. The dynamic analysis and the
/// alignment run on the engine's thread pool, so its `--threads` caps the whole run.
pub fn reconstruct(
    engine: &Engine,
    paths: &[PathBuf],
    opts: &ReconstructOptions,
    ctl: &Control<'_>,
    each: impl FnMut(usize, usize, &Prediction) -> Result<()>,
) -> Result<Reconstruction> {
    let size = opts.size.unwrap_or_else(|| engine.config().training_size());
    let (pairs, graph_pairs) = planned_pairs(&opts.graph, paths.len(), opts.still)?;
    let (frames, views) = load_frames(paths, size, ctl)?;
    let all = infer_pairs_with(engine, frames, &views, &pairs, opts.encode_batch, opts.keep_attention, ctl, each)?;
    drop(views);
    engine.on_pool(|| align_sequence(all, graph_pairs, opts, ctl))
}
