//! Global alignment of a [`PairSet`] into one scene: upstream `PointCloudOptimizer` +
//! `compute_global_alignment(init='mst', niter=300, schedule='cosine', lr=0.01)` (see
//! `../shared/spec/GLOBAL_ALIGNMENT.md`), with the view-2 terms of pixels marked dynamic left out of the loss.
//!
//! [`Aligner::new`] runs the initialisation ([`super::init`]); [`Aligner::run`] the optimisation
//! ([`super::optimize`] over [`super::loss`]); [`Aligner::scene`] reads the result off at any time.
//! A pixel marked dynamic keeps its view-1 terms: a pass's view-1 points are at view 1's own
//! time, so they place a moving pixel where it is in its frame, and its depth is optimised over
//! every pass that has its frame as view 1. Only its view-2 terms (at view 1's time, the other
//! frame's) leave the loss. Taking instead the median of the raw view-1 predictions (the previous
//! rule) cost a still 10-frame consecutive sequence, where a falsely marked pixel has one or two
//! of them, 0.72 % depth AbsRel against 0.53 % (`--static` 0.40 %).

use std::sync::atomic::AtomicBool;

use nalgebra::Isometry3;

use super::init::{InitOptions, image_confidence, init_params, spanning_tree};
use super::loss::Problem;
use super::optimize::{Iteration, OptimOptions, optimize};
use super::pairs::{FrameImage, PairSet};
use super::params::{IMAGE_DIM, Params, field};
use crate::dynamic::camera::Intrinsics;
use crate::dynamic::{Mask, PointMap, ScalarMap};
use crate::error::{Error, Result};

#[derive(Clone, Debug)]
pub struct AlignOptions {
    pub optim: OptimOptions,
    pub init: InitOptions,
    /// Known camera → world poses of every frame, held fixed (scale normalisation off).
    pub poses: Option<Vec<Isometry3<f64>>>,
    /// Optimise the principal points too (else fixed at `(W/2, H/2)`).
    pub optimize_pp: bool,
    /// Upstream's `base_scale`: the geometric mean of the pair scales.
    pub base_scale: f64,
}

impl Default for AlignOptions {
    fn default() -> Self {
        Self { optim: OptimOptions::default(), init: InitOptions::default(), poses: None, optimize_pp: false, base_scale: 0.5 }
    }
}

/// An aligned scene: per frame its camera, depth and confidence (all at network resolution).
#[derive(Clone, Debug)]
pub struct AlignedScene {
    pub frames: Vec<FrameImage>,
    /// Camera → world (OpenCV camera axes: x right, y down, z forward).
    pub cam_to_world: Vec<Isometry3<f64>>,
    pub focal: Vec<f64>,
    /// Principal points, pixels (pixel centres at integer coordinates).
    pub pp: Vec<[f64; 2]>,
    /// Camera z per pixel.
    pub depth: Vec<ScalarMap>,
    /// `im_conf`: per pixel the highest confidence over the pairs touching the frame.
    pub conf: Vec<ScalarMap>,
    /// Pixels found dynamic, when the analysis ran.
    pub dynamic: Option<Vec<Mask>>,
}

impl AlignedScene {
    pub fn num_frames(&self) -> usize {
        self.frames.len()
    }

    pub fn intrinsics(&self, n: usize) -> Intrinsics {
        Intrinsics { fx: self.focal[n], fy: self.focal[n], cx: self.pp[n][0], cy: self.pp[n][1] }
    }

    /// World points of frame n.
    pub fn pts3d(&self, n: usize) -> PointMap {
        let k = self.intrinsics(n);
        let pose = &self.cam_to_world[n];
        let d = &self.depth[n];
        PointMap::from_fn(d.width, d.height, |x, y| {
            let c = k.unproject(x as f64, y as f64, *d.get(x, y) as f64);
            let w = pose.transform_point(&c.into());
            [w.x as f32, w.y as f32, w.z as f32]
        })
    }
}

/// One alignment problem with its current parameters.
pub struct Aligner<'a> {
    pairs: &'a PairSet,
    problem: Problem<'a>,
    pub params: Params,
    trainable: Vec<bool>,
    dynamic: Option<Vec<Mask>>,
    opts: AlignOptions,
    /// Initialisation notes (a pair that could not be registered, a frame without a PnP pose).
    pub warnings: Vec<String>,
}

impl<'a> Aligner<'a> {
    /// Check the options and initialise. `dynamic` per frame marks pixels to leave out.
    pub fn new(pairs: &'a PairSet, dynamic: Option<Vec<Mask>>, opts: &AlignOptions) -> Result<Self> {
        let n = pairs.num_frames();
        if let Some(f) = opts.init.focal
            && !(f.is_finite() && f > 0.0)
        {
            return Err(Error::invalid(format!("known focal {f} must be a positive number of pixels")));
        }
        if let Some(p) = &opts.poses
            && p.len() != n
        {
            return Err(Error::invalid(format!("{} known poses for {n} frames (give one per frame)", p.len())));
        }
        if let Some(d) = &dynamic {
            if d.len() != n {
                return Err(Error::invalid(format!("{} dynamic masks for {n} frames", d.len())));
            }
            for (f, (m, fr)) in d.iter().zip(&pairs.frames).enumerate() {
                if (m.width, m.height) != (fr.width, fr.height) {
                    return Err(Error::invalid(format!("frame {f}: dynamic mask is {}×{}, the frame {}×{}", m.width, m.height, fr.width, fr.height)));
                }
            }
        }
        if opts.optim.niter > 0 && !(opts.optim.lr.is_finite() && opts.optim.lr > 0.0) {
            return Err(Error::invalid(format!("learning rate {} must be positive", opts.optim.lr)));
        }
        let exclude = dynamic.as_deref();
        let tree = spanning_tree(pairs, exclude, &opts.init);
        let mut warnings = tree.warnings.clone();
        let params = init_params(pairs, &tree, exclude, opts.poses.as_deref(), opts.base_scale, &mut warnings);
        let problem = Problem::new(pairs, exclude);
        let layout = &params.layout;
        let mut trainable = vec![true; layout.len];
        for f in 0..n {
            let b = layout.image(f);
            let block = &mut trainable[b..b + IMAGE_DIM];
            if opts.poses.is_some() {
                block[field::QUAT..field::FOCAL].fill(false);
            }
            if opts.init.focal.is_some() {
                block[field::FOCAL] = false;
            }
            if !opts.optimize_pp {
                block[field::PP..field::PP + 2].fill(false);
            }
        }
        Ok(Self { pairs, problem, params, trainable, dynamic, opts: opts.clone(), warnings })
    }

    /// The loss at the current parameters.
    pub fn loss(&self) -> f64 {
        self.problem.evaluate(&self.params, None)
    }

    /// The loss and its gradient (the layout's length) at the current parameters.
    pub fn loss_and_grad(&self) -> (f64, Vec<f64>) {
        let mut g = vec![0.0; self.params.values.len()];
        let l = self.problem.evaluate(&self.params, Some(&mut g));
        (l, g)
    }

    /// Compute the loss in f64 instead of f32 (slower; finite-difference checks).
    pub fn set_exact(&mut self, exact: bool) {
        self.problem.exact = exact;
    }

    /// Which parameters the optimiser moves.
    pub fn trainable(&self) -> &[bool] {
        &self.trainable
    }

    pub fn problem(&self) -> &Problem<'a> {
        &self.problem
    }

    /// The optimisation; returns each iteration's loss.
    pub fn run(&mut self, report: impl FnMut(&Iteration), cancel: Option<&AtomicBool>) -> Result<Vec<f64>> {
        optimize(&self.problem, &mut self.params, &self.trainable, &self.opts.optim, report, cancel)
    }

    /// The scene at the current parameters.
    pub fn scene(&self) -> AlignedScene {
        let n = self.pairs.num_frames();
        let cams: Vec<_> = (0..n).map(|f| self.params.camera(f)).collect();
        let depth: Vec<ScalarMap> = (0..n)
            .map(|f| {
                let fr = &self.pairs.frames[f];
                ScalarMap { width: fr.width, height: fr.height, data: self.params.log_depth(f).iter().map(|&v| v.exp() as f32).collect() }
            })
            .collect();
        AlignedScene {
            frames: self.pairs.frames.clone(),
            cam_to_world: cams.iter().map(|c| c.cam_to_world()).collect(),
            focal: cams.iter().map(|c| c.focal).collect(),
            pp: cams.iter().map(|c| c.pp).collect(),
            depth,
            conf: image_confidence(self.pairs),
            dynamic: self.dynamic.clone(),
        }
    }
}
