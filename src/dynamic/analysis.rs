//! The analysis of one prediction (and optionally its reverse run, images swapped): what
//! `d2viz analyze` writes and the app's dynamic views show.
//!
//! [`Geometry::new`] does the expensive part once: focal(s) by Weiszfeld, `T_21` by PnP-RANSAC on
//! `X^{2,1}` against view-2 pixels (upstream PairViewer's protocol), depths, pointmap flows by
//! nearest neighbours, camera-induced flows and the per-pixel dynamic and forward–backward errors.
//! [`Geometry::masks`] then thresholds those errors with τ and t, cheaply enough for sliders.
//!
//! * Registration first: each run's view-2 points are moved by the rigid motion that puts them on
//!   its view-1 surfaces ([`super::register`]; [`Geometry::registration`]), so a network's error in
//!   placing view 2 neither doubles the flows' noise nor shifts the occlusion outlines.
//! * focal1 from `X^{1,1}`. With the reverse run, focal2 from its own `X^{2,2}`; otherwise view 2
//!   shares focal1 (at its own principal point `(W2/2, H2/2)`). Each run's quantities use that
//!   run's own focal for both cameras (the forward PnP and view 2's camera flow focal1, the
//!   reverse run's pose and flows focal2): a network's focal error differs from pass to pass, and
//!   mixing two passes' focals in one projection leaves a radial flow error of (ε₁ − ε₂)·r, pixels
//!   at the image edges. Upstream's PairViewer runs PnP with each view's own focal instead.
//! * PnP: RANSAC as upstream's, then refined on the tight inliers ([`super::camera::tighten_pose`]:
//!   slow movers inside RANSAC's 5 px would turn the pose). View-2 pixels whose confidence exceeds `conf_threshold` (with the reverse run, the larger
//!   of `conf2` and the reverse `conf1`, as upstream's per-image max over edges). Fewer than 5
//!   such pixels or no model → identity pose, 0 inliers (upstream's failure behaviour), `pnp_ok` false.
//! * D1 = z of `X^{1,1}`; D2 = z of `X^{2,2}` from the reverse run brought to the forward run's
//!   scale, else z of `T_21⁻¹ · X^{2,1}`.
//!
//! # One scale for two passes
//! A DUSt3R-family network normalises each forward pass on its own, so the reverse run comes at an
//! unknown scale of its own. Everything that combines the two runs goes through D2 (the camera
//! flow of view 2 through the forward `T_21`), so D2 is rescaled by `s` = the median over view-2
//! pixels that are PnP inliers (static, consistent with `T_21`) and confident in the reverse run of
//! `z(T_12 · X^{2,1}) / z(X^{2,2})` — the same pixel's depth in camera 2 from each pass
//! ([`Geometry::reverse_scale`]). The rest is scale-free by construction: nearest-neighbour flows
//! and point spacings within one run, Weiszfeld focals and relative depth margins. So the analysis
//! is invariant to a positive scale of either run (tested). It is not invariant to a rigid motion
//! of the reverse run's frame, and cannot be: that frame is camera 2's by the network's
//! definition, and focal2 and D2 are read from it.
//! * flow_21 = pointmap flow of `X^{2,1}` against `X^{1,1}`; flow_12 (reverse run only) of the
//!   reverse `X^{1,2}` against `X^{2,2}`, moved into the forward run's relative pose: each run
//!   places its view 2 with a rigid error of its own (a fraction of a degree is a pixel or two of
//!   flow), so flow_12 gets the difference of D1's camera flow through the forward `T_12` and
//!   through the reverse run's own pose (PnP of `X^{1,2}` against view-1 pixels, translation at
//!   the forward scale). Static pixels then agree with the forward run, moving ones keep their
//!   motion, and the forward–backward check and view 1's dynamic error compare like with like.
//! * Dynamic masks: view 2 compares flow_21 with the camera flow of D2 through `T_21`; view 1
//!   (reverse run only) flow_12 with the camera flow of D1 through `T_12`. Occlusion masks need
//!   both flows; with them, occluded pixels are left out of the dynamic masks.
//! * Unmatched masks ([`super::masks::unmatched_mask`]): view-2 pixels whose `X^{2,1}` has no
//!   counterpart among view 1's points (view 1's from the reverse run's `X^{1,2}` against
//!   `X^{2,2}`). With one order this is what keeps pixels unseen in view 1 (disoccluded
//!   background, the strip outside view 1), which match whatever is nearest in 3D, out of the
//!   dynamic mask; they are left out with both orders too.
//! * Flows are refined to sub-pixel matches unless `subpixel_flow` is off (see [`super::flow`]).

use nalgebra::Isometry3;

use super::camera::{Intrinsics, PnpParams, correspondences, focal_weiszfeld, pnp_ransac, tighten_pose};
use super::map::{FlowMap, Map, Mask, PointMap, ScalarMap, is_finite2};
use super::flow::pointmap_matches;
use super::register::register_onto;
use super::masks::{camera_flow, denoise_rays, dynamic_error, fb_error, match_gap, point_spacing, threshold, unmatched_mask, unseen_mask};
use crate::error::{Error, Result};
use crate::prediction::Prediction;

/// Settings of an analysis. Defaults: τ = 3 px, t = 1 px, confidence 3 (upstream's
/// `min_conf_thr` for PairViewer's PnP mask), sub-pixel flow on, unmatched beyond 2 spacings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AnalyzeParams {
    /// Dynamic threshold τ on `‖f_cam − f‖`, pixels.
    pub tau: f32,
    /// Occlusion threshold t on the forward–backward error, pixels.
    pub t: f32,
    /// Pixels with confidence above this take part in PnP.
    pub conf_threshold: f32,
    /// Refine the nearest-neighbour matches to sub-pixel positions ([`super::flow`]); off = the
    /// paper's whole-pixel matches.
    pub subpixel_flow: bool,
    /// A pixel whose match lies farther than this many local point spacings, and which the
    /// other camera cannot see, is unmatched ([`super::masks::unmatched_mask`]). Two: a pixel
    /// that close to the edge of a region unseen in the other view matches that edge, so its
    /// flow is off by about that many pixels, under τ.
    pub unmatched_gap: f32,
}

impl Default for AnalyzeParams {
    fn default() -> Self {
        Self { tau: 3.0, t: 1.0, conf_threshold: crate::confidence::DEFAULT_MIN_CONF, subpixel_flow: true, unmatched_gap: 2.0 }
    }
}

/// The pointmaps of one run: `pts1` = view 1 in its own frame, `pts2` = view 2 in view 1's frame.
#[derive(Clone, Debug)]
pub struct PairPoints {
    pub pts1: PointMap,
    pub pts2: PointMap,
    pub conf1: ScalarMap,
    pub conf2: ScalarMap,
    /// σ(logit) of a dynamic-mask head, per view, when the checkpoint has one.
    pub dyn_prob1: Option<ScalarMap>,
    pub dyn_prob2: Option<ScalarMap>,
}

fn sigmoid_map(t: &crate::tensor::HostTensor, what: &str) -> Result<ScalarMap> {
    Ok(ScalarMap::from_tensor(t, what)?.map(|&l| 1.0 / (1.0 + (-l).exp())))
}

impl PairPoints {
    pub fn from_prediction(p: &Prediction) -> Result<Self> {
        let pts1 = PointMap::from_tensor(&p.pts3d1, "pred1.pts3d")?;
        let pts2 = PointMap::from_tensor(&p.pts3d2, "pred2.pts3d_in_other_view")?;
        let conf1 = ScalarMap::from_tensor(&p.conf1, "pred1.conf")?;
        let conf2 = ScalarMap::from_tensor(&p.conf2, "pred2.conf")?;
        let dyn_prob1 = p.dyn_logit1.as_ref().map(|t| sigmoid_map(t, "pred1.dyn_logit")).transpose()?;
        let dyn_prob2 = p.dyn_logit2.as_ref().map(|t| sigmoid_map(t, "pred2.dyn_logit")).transpose()?;
        let pair = Self { pts1, pts2, conf1, conf2, dyn_prob1, dyn_prob2 };
        pair.check()?;
        Ok(pair)
    }

    /// Pointmaps with a constant confidence (ground truth or SDAP targets fed as predictions).
    pub fn from_points(pts1: PointMap, pts2: PointMap, conf: f32) -> Result<Self> {
        let conf1 = pts1.map(|_| conf);
        let conf2 = pts2.map(|_| conf);
        let pair = Self { pts1, pts2, conf1, conf2, dyn_prob1: None, dyn_prob2: None };
        pair.check()?;
        Ok(pair)
    }

    fn check(&self) -> Result<()> {
        self.pts1.check_size(&self.conf1, "view 1 points vs confidence")?;
        self.pts2.check_size(&self.conf2, "view 2 points vs confidence")?;
        if let Some(d) = &self.dyn_prob1 {
            self.pts1.check_size(d, "view 1 points vs dynamic logits")?;
        }
        if let Some(d) = &self.dyn_prob2 {
            self.pts2.check_size(d, "view 2 points vs dynamic logits")?;
        }
        Ok(())
    }
}

/// Everything that does not depend on τ and t.
#[derive(Clone, Debug)]
pub struct Geometry {
    /// `(width, height)` of each view, pixels.
    pub size1: (usize, usize),
    pub size2: (usize, usize),
    pub focal1: f64,
    /// From the reverse run's own pointmap; `None` with one order (view 2 then uses focal1).
    pub focal2: Option<f64>,
    /// The factor that brings the reverse run to the forward run's scale (module doc); `None`
    /// with one order, or when no pixel could measure it (then 1 is used).
    pub reverse_scale: Option<f64>,
    pub k1: Intrinsics,
    pub k2: Intrinsics,
    /// The rigid motion that put the forward run's view-2 points on its view-1 surfaces
    /// ([`super::register`]); everything below uses the moved points.
    pub registration: Isometry3<f64>,
    /// The same for the reverse run (its view-1 points onto its view-2 surfaces).
    pub registration_rev: Option<Isometry3<f64>>,
    /// View-2 camera → view-1 camera (pointmap units).
    pub t_21: Isometry3<f64>,
    /// Whether PnP found a pose (else `t_21` is the identity).
    pub pnp_ok: bool,
    /// View-2 pixels that entered PnP (confident, finite).
    pub pnp_points: usize,
    pub pnp_inliers: usize,
    /// View-2 pixels that are PnP inliers.
    pub inliers2: Mask,
    pub depth1: ScalarMap,
    pub depth2: ScalarMap,
    /// Backward flow b: view-2 pixel → offset to its view-1 match.
    pub flow_21: FlowMap,
    /// Forward flow f: view-1 pixel → offset to its view-2 match (reverse run only).
    pub flow_12: Option<FlowMap>,
    /// Camera-induced flow of view-2 pixels into view 1 (D2, T_21).
    pub cam_flow_21: FlowMap,
    /// Camera-induced flow of view-1 pixels into view 2 (D1, T_12).
    pub cam_flow_12: FlowMap,
    /// `‖f_cam − b‖` on view 2.
    pub dyn_err2: ScalarMap,
    /// `‖f_cam − f‖` on view 1 (reverse run only).
    pub dyn_err1: Option<ScalarMap>,
    /// Forward–backward errors (reverse run only).
    pub fb_err1: Option<ScalarMap>,
    pub fb_err2: Option<ScalarMap>,
    /// Distance of each view-2 pixel's match in view 1, in local point spacings of view 1.
    pub gap2: ScalarMap,
    /// The same for view 1's pixels in view 2 (reverse run only).
    pub gap1: Option<ScalarMap>,
    /// View-2 pixels whose point camera 1 cannot see ([`super::masks::unseen_mask`]).
    pub unseen2: Mask,
    /// The same for view 1's pixels in camera 2 (reverse run only).
    pub unseen1: Option<Mask>,
    /// View-2 pixels with no counterpart in view 1 (left out of the dynamic mask).
    pub unmatched2: Mask,
    /// View-1 pixels with no counterpart in view 2 (reverse run only).
    pub unmatched1: Option<Mask>,
    /// σ(dynamic-head logits), when the checkpoint has the head.
    pub dyn_prob1: Option<ScalarMap>,
    pub dyn_prob2: Option<ScalarMap>,
    /// Per pixel the higher confidence of the two runs (the forward run's alone with one order).
    pub conf_view1: ScalarMap,
    pub conf_view2: ScalarMap,
    /// The pointmaps' own noise ([`Noise`]), which raises τ and t where they are below it.
    pub noise: Noise,
}

/// How far the flows of this pair are off when nothing moves, as a function of confidence: for
/// each error map (the dynamic error of each view, the forward–backward error of each view) the
/// median error in each of [`NOISE_BINS`] confidence bins of equal size, over the pixels its
/// run's PnP took as inliers (static, consistent with the pose) for the dynamic errors, over all
/// matched pixels for the forward–backward ones (a moving object's two flows agree too). So the medians measure the pointmaps'
/// noise (depth noise, pose error, nearest-neighbour jitter) where the network is that confident,
/// not the motion (a moving object can fill a bin when confidence follows position) or the
/// occlusion; a network's noise grows as its confidence falls, so one
/// median for the whole image would be too strict where it is unsure and too lax where it is sure.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Noise {
    pub dyn1: Option<NoiseCurve>,
    pub dyn2: Option<NoiseCurve>,
    pub fb1: Option<NoiseCurve>,
    pub fb2: Option<NoiseCurve>,
}

/// The number of confidence bins of a [`NoiseCurve`].
pub const NOISE_BINS: usize = 8;

/// A threshold is at least this many times the noise median: for an error whose norm is roughly
/// Rayleigh-distributed, the median is 1.18 σ, and 3 medians leave ~0.4 % of static pixels above.
pub const NOISE_FACTOR: f32 = 3.0;

/// Median error per confidence bin (see [`Noise`]).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct NoiseCurve {
    /// The highest confidence of each bin but the last, ascending.
    pub upper: Vec<f32>,
    /// The median error of each bin, pixels.
    pub median: Vec<f32>,
    /// The median over all measured pixels, pixels.
    pub overall: f32,
}

impl NoiseCurve {
    /// From the pixels `keep` selects where `error` is finite; `None` without any.
    pub(crate) fn measure(error: &ScalarMap, conf: &ScalarMap, keep: impl Fn(usize) -> bool) -> Option<Self> {
        let mut v: Vec<(f32, f32)> = (0..error.data.len())
            .filter(|&i| error.data[i].is_finite() && conf.data[i].is_finite() && keep(i))
            .map(|i| (conf.data[i], error.data[i]))
            .collect();
        if v.is_empty() {
            return None;
        }
        let median = |e: &mut Vec<f32>| {
            let mid = e.len() / 2;
            *e.select_nth_unstable_by(mid, f32::total_cmp).1
        };
        let overall = median(&mut v.iter().map(|p| p.1).collect());
        v.sort_by(|a, b| a.0.total_cmp(&b.0));
        let bins = NOISE_BINS.min(v.len());
        let (mut upper, mut medians) = (Vec::with_capacity(bins), Vec::with_capacity(bins));
        for b in 0..bins {
            let bin = &v[b * v.len() / bins..(b + 1) * v.len() / bins];
            medians.push(median(&mut bin.iter().map(|p| p.1).collect()));
            if b + 1 < bins {
                upper.push(bin[bin.len() - 1].0);
            }
        }
        Some(Self { upper, median: medians, overall })
    }

    /// The noise at confidence `conf`.
    pub fn at(&self, conf: f32) -> f32 {
        self.median[self.upper.partition_point(|&u| u < conf)]
    }

    /// The threshold a pixel of confidence `conf` meets: `value` raised to [`NOISE_FACTOR`] × its noise.
    pub fn threshold(&self, value: f32, conf: f32) -> f32 {
        value.max(NOISE_FACTOR * self.at(conf))
    }
}

/// `error > max(value, NOISE_FACTOR · noise(conf))` per pixel (NaN is never above).
fn threshold_with_noise(error: &ScalarMap, value: f32, noise: Option<&NoiseCurve>, conf: &ScalarMap) -> Mask {
    match noise {
        Some(n) => Map {
            width: error.width,
            height: error.height,
            data: error.data.iter().zip(&conf.data).map(|(&e, &c)| e > n.threshold(value, c)).collect(),
        },
        None => threshold(error, value),
    }
}

/// `error / max(value, NOISE_FACTOR · noise(conf))` per pixel: above 1 where
/// [`threshold_with_noise`] marks it, NaN where the error is unknown.
fn ratio_to_threshold(error: &ScalarMap, value: f32, noise: Option<&NoiseCurve>, conf: &ScalarMap) -> ScalarMap {
    Map {
        width: error.width,
        height: error.height,
        data: error.data.iter().zip(&conf.data).map(|(&e, &c)| e / noise.map_or(value, |n| n.threshold(value, c))).collect(),
    }
}

/// The threshold a pixel of the view's median noise meets.
fn typical(value: f32, noise: Option<&NoiseCurve>) -> f32 {
    noise.map_or(value, |n| value.max(NOISE_FACTOR * n.overall))
}

/// Masks at one (τ, t).
#[derive(Clone, Debug)]
pub struct Masks {
    /// The thresholds asked for.
    pub tau: f32,
    pub t: f32,
    /// The thresholds a pixel of typical noise meets: τ per view and t, each raised to
    /// [`NOISE_FACTOR`] × the view's overall noise median (per pixel, its confidence bin's).
    pub tau1: f32,
    pub tau2: f32,
    pub t_applied: f32,
    /// View 1 dynamic (reverse run only).
    pub dyn1: Option<Mask>,
    pub dyn2: Mask,
    pub occ1: Option<Mask>,
    pub occ2: Option<Mask>,
}

/// A prediction's analysis at one (τ, t); rethreshold with [`Analysis::set_thresholds`].
#[derive(Clone, Debug)]
pub struct Analysis {
    pub geometry: Geometry,
    pub masks: Masks,
}

impl Analysis {
    pub fn set_thresholds(&mut self, tau: f32, t: f32) {
        self.masks = self.geometry.masks(tau, t);
    }
}

/// Analyse a forward prediction and optionally its reverse run (images swapped).
pub fn analyze(forward: &Prediction, reverse: Option<&Prediction>, params: &AnalyzeParams) -> Result<Analysis> {
    let fwd = PairPoints::from_prediction(forward)?;
    let rev = reverse.map(PairPoints::from_prediction).transpose()?;
    let geometry = Geometry::new(&fwd, rev.as_ref(), params)?;
    let masks = geometry.masks(params.tau, params.t);
    Ok(Analysis { geometry, masks })
}

/// Median of `forward / reverse` depth of the same view-2 pixels over PnP inliers confident in the
/// reverse run (all confident pixels when PnP found none); `None` without such a pixel.
fn reverse_scale(forward: &ScalarMap, reverse: &ScalarMap, inliers: &Mask, reverse_conf: &ScalarMap, conf_threshold: f32) -> Option<f64> {
    let ratios = |use_inliers: bool| -> Vec<f64> {
        (0..forward.data.len())
            .filter(|&i| (!use_inliers || inliers.data[i]) && reverse_conf.data[i] > conf_threshold)
            .filter_map(|i| {
                let (f, r) = (forward.data[i] as f64, reverse.data[i] as f64);
                (f.is_finite() && r.is_finite() && f > 0.0 && r > 0.0).then(|| f / r)
            })
            .collect()
    };
    let mut r = ratios(true);
    if r.is_empty() {
        r = ratios(false);
    }
    if r.is_empty() {
        return None;
    }
    let mid = r.len() / 2;
    Some(*r.select_nth_unstable_by(mid, f64::total_cmp).1)
}

impl Geometry {
    /// The expensive part; of `params` it uses `conf_threshold`, `subpixel_flow` and `unmatched_gap`.
    pub fn new(fwd: &PairPoints, rev: Option<&PairPoints>, params: &AnalyzeParams) -> Result<Self> {
        let conf_threshold = params.conf_threshold;
        let size1 = (fwd.pts1.width, fwd.pts1.height);
        let size2 = (fwd.pts2.width, fwd.pts2.height);
        if let Some(r) = rev
            && ((r.pts1.width, r.pts1.height) != size2 || (r.pts2.width, r.pts2.height) != size1)
        {
            return Err(Error::invalid(format!(
                "the reverse prediction has views {}×{} and {}×{}, expected {}×{} and {}×{} (the forward views swapped)",
                r.pts1.width, r.pts1.height, r.pts2.width, r.pts2.height, size2.0, size2.1, size1.0, size1.1
            )));
        }
        let focal1 = focal_weiszfeld(&fwd.pts1)
            .ok_or_else(|| Error::invalid("view 1 has no finite point with z ≠ 0: cannot estimate its focal"))?;
        let focal2 = match rev {
            Some(r) => Some(
                focal_weiszfeld(&r.pts1)
                    .ok_or_else(|| Error::invalid("reverse view 1 has no finite point with z ≠ 0: cannot estimate focal2"))?,
            ),
            None => None,
        };
        let k1 = Intrinsics::upstream(focal1, size1.0, size1.1);
        let k2 = Intrinsics::upstream(focal2.unwrap_or(focal1), size2.0, size2.1);
        // Each run's own focal for the quantities of that run (module doc).
        let k2_fwd = Intrinsics::upstream(focal1, size2.0, size2.1);
        let k1_rev = Intrinsics::upstream(focal2.unwrap_or(focal1), size1.0, size1.1);

        // Per pixel the higher confidence of the two runs (upstream's per-image max over edges).
        let higher = |own: &ScalarMap, other: Option<&ScalarMap>| match other {
            Some(o) => Map { width: own.width, height: own.height, data: own.data.iter().zip(&o.data).map(|(&a, &b)| a.max(b)).collect() },
            None => own.clone(),
        };
        let conf_view1 = higher(&fwd.conf1, rev.map(|r| &r.conf2));
        let conf_view2 = higher(&fwd.conf2, rev.map(|r| &r.conf1));
        let keep: Vec<bool> = conf_view2.data.iter().map(|&c| c > conf_threshold).collect();
        let conf1: Vec<bool> = conf_view1.data.iter().map(|&c| c > conf_threshold).collect();
        // Each run's view 2 put on its view 1's surfaces ([`super::register`]).
        let f1 = denoise_rays(&fwd.pts1);
        let registration = register_onto(&denoise_rays(&fwd.pts2), &f1, &keep);
        let pts2 = fwd.pts2.transformed(&registration);
        let rev_points = rev.map(|r| {
            let r1 = denoise_rays(&r.pts1);
            let reg = register_onto(&denoise_rays(&r.pts2), &r1, &conf1);
            (r1, r.pts2.transformed(&reg), reg)
        });
        let (world, pixels, idx) = correspondences(&pts2, Some(&keep));
        let pnp_params = PnpParams::default();
        let tightened = |world: &[_], pixels: &[_], k: &Intrinsics| {
            pnp_ransac(world, pixels, k, &pnp_params).map(|r| tighten_pose(world, pixels, k, &r, pnp_params.reprojection_error))
        };
        let pnp = tightened(&world, &pixels, &k2_fwd);
        let mut inliers2 = Map::filled(size2.0, size2.1, false);
        let (t_21, pnp_ok, pnp_inliers) = match &pnp {
            Some(r) => {
                for (&i, &inl) in idx.iter().zip(&r.inliers) {
                    inliers2.data[i] = inl;
                }
                (r.world_to_cam.inverse(), true, r.num_inliers)
            }
            None => (Isometry3::identity(), false, 0),
        };
        let t_12 = t_21.inverse();

        let depth1 = fwd.pts1.z();
        let forward_depth2 = pts2.transformed(&t_12).z();
        let (depth2, reverse_scale) = match rev {
            Some(r) => {
                let s = reverse_scale(&forward_depth2, &r.pts1.z(), &inliers2, &r.conf1, conf_threshold);
                (r.pts1.map(|p| p[2] * s.unwrap_or(1.0) as f32), s)
            }
            None => (forward_depth2, None),
        };
        let f2 = denoise_rays(&pts2);
        let r12 = rev_points.as_ref().map(|(r1, r2, _)| (r1.clone(), denoise_rays(r2)));
        let matches_21 = pointmap_matches(&f2, &f1, params.subpixel_flow);
        let matches_12 = r12.as_ref().map(|(r1, r2)| pointmap_matches(r2, r1, params.subpixel_flow));
        let gap2 = match_gap(&matches_21, &point_spacing(&f1));
        let unseen2 = unseen_mask(&f2, &f1, &k1);
        let unmatched2 = unmatched_mask(&gap2, &unseen2, params.unmatched_gap)?;
        let (gap1, unseen1, unmatched1) = match (&r12, &matches_12) {
            (Some((r1, r2)), Some(m)) => {
                let gap = match_gap(m, &point_spacing(r1));
                let unseen = unseen_mask(r2, r1, &k2);
                let unmatched = unmatched_mask(&gap, &unseen, params.unmatched_gap)?;
                (Some(gap), Some(unseen), Some(unmatched))
            }
            _ => (None, None, None),
        };
        let flow_21 = matches_21.flow;
        let cam_flow_21 = camera_flow(&depth2, &k2_fwd, &k1, &t_21);
        let cam_flow_12 = camera_flow(&depth1, &k1, &k2_fwd, &t_12);
        // The reverse flow moved into the forward run's relative pose (module doc).
        let mut inliers1: Option<Mask> = None;
        let flow_12 = match (&rev_points, matches_12) {
            (Some((_, r_pts2, _)), Some(m)) => {
                let (world, pixels, idx) = correspondences(r_pts2, Some(&conf1));
                Some(match tightened(&world, &pixels, &k1_rev) {
                    Some(p) => {
                        let mut inl = Map::filled(size1.0, size1.1, false);
                        for (&i, &v) in idx.iter().zip(&p.inliers) {
                            inl.data[i] = v;
                        }
                        inliers1 = Some(inl);
                        // PnP of camera-2 points against view-1 pixels: camera 2 → camera 1.
                        let mut t_21_rev = p.world_to_cam;
                        t_21_rev.translation.vector *= reverse_scale.unwrap_or(1.0);
                        let t_12_rev = t_21_rev.inverse();
                        let own = camera_flow(&depth1, &k1_rev, &k2, &t_12_rev);
                        let data = m.flow.data.iter().zip(&cam_flow_12.data).zip(&own.data);
                        let data = data.map(|((f, c), o)| if is_finite2(o) && is_finite2(c) { [f[0] + c[0] - o[0], f[1] + c[1] - o[1]] } else { *f });
                        Map { width: m.flow.width, height: m.flow.height, data: data.collect() }
                    }
                    None => m.flow,
                })
            }
            _ => None,
        };
        let dyn_err2 = dynamic_error(&cam_flow_21, &flow_21)?;
        let dyn_err1 = flow_12.as_ref().map(|f| dynamic_error(&cam_flow_12, f)).transpose()?;
        let (fb_err1, fb_err2) = match &flow_12 {
            Some(f) => (Some(fb_error(f, &flow_21)), Some(fb_error(&flow_21, f))),
            None => (None, None),
        };
        // Static pixels: those each run's PnP took as inliers (all matched ones without a pose).
        let static1 = |i: usize| match &inliers1 {
            Some(m) => m.data[i],
            None => !unmatched1.as_ref().is_some_and(|u| u.data[i]),
        };
        let static2 = |i: usize| if pnp_ok { inliers2.data[i] } else { !unmatched2.data[i] };
        let noise = Noise {
            dyn1: dyn_err1.as_ref().and_then(|e| NoiseCurve::measure(e, &conf_view1, static1)),
            dyn2: NoiseCurve::measure(&dyn_err2, &conf_view2, static2),
            // A moving object's flows agree too: any matched pixel measures the consistency noise.
            fb1: fb_err1.as_ref().and_then(|e| NoiseCurve::measure(e, &conf_view1, |i| !unmatched1.as_ref().is_some_and(|u| u.data[i]))),
            fb2: fb_err2.as_ref().and_then(|e| NoiseCurve::measure(e, &conf_view2, |i| !unmatched2.data[i])),
        };
        let dyn_prob1 = fwd.dyn_prob1.clone().or_else(|| rev.and_then(|r| r.dyn_prob2.clone()));
        let dyn_prob2 = fwd.dyn_prob2.clone().or_else(|| rev.and_then(|r| r.dyn_prob1.clone()));
        Ok(Self {
            size1,
            size2,
            focal1,
            focal2,
            reverse_scale,
            registration,
            registration_rev: rev_points.as_ref().map(|p| p.2),
            k1,
            k2,
            t_21,
            pnp_ok,
            pnp_points: world.len(),
            pnp_inliers,
            inliers2,
            depth1,
            depth2,
            flow_21,
            flow_12,
            cam_flow_21,
            cam_flow_12,
            dyn_err2,
            dyn_err1,
            fb_err1,
            fb_err2,
            gap2,
            gap1,
            unseen2,
            unseen1,
            unmatched2,
            unmatched1,
            dyn_prob1,
            dyn_prob2,
            conf_view1,
            conf_view2,
            noise,
        })
    }

    /// View-1 camera → view-2 camera.
    pub fn t_12(&self) -> Isometry3<f64> {
        self.t_21.inverse()
    }

    /// Each view's dynamic error over the threshold [`Geometry::masks`] applies to it at τ = `tau`
    /// (view 1's with the reverse run only; NaN where the error is unknown): how far a pixel is
    /// from being dynamic, for evidence weaker than the masks' (`scene::dynamic`).
    pub fn dynamic_ratios(&self, tau: f32) -> (Option<ScalarMap>, ScalarMap) {
        let n = &self.noise;
        (
            self.dyn_err1.as_ref().map(|e| ratio_to_threshold(e, tau, n.dyn1.as_ref(), &self.conf_view1)),
            ratio_to_threshold(&self.dyn_err2, tau, n.dyn2.as_ref(), &self.conf_view2),
        )
    }

    /// Masks at dynamic threshold `tau` and occlusion threshold `t` (pixels; both raised to the
    /// pair's noise, [`Noise`]). Occluded: the forward–backward check fails and the other camera
    /// cannot see the point ([`super::masks::unseen_mask`]). The dynamic masks
    /// leave out unmatched pixels and, with both orders, occluded ones: a point hidden in the
    /// other view has no true match, and its pointmap flow (to the nearest visible point) says
    /// nothing about its motion.
    pub fn masks(&self, tau: f32, t: f32) -> Masks {
        let n = &self.noise;
        let (tau1, tau2) = (typical(tau, n.dyn1.as_ref()), typical(tau, n.dyn2.as_ref()));
        let t_applied = typical(t, n.fb2.as_ref());
        let and = |mut m: Mask, unseen: &Mask| {
            m.data.iter_mut().zip(&unseen.data).for_each(|(o, &u)| *o &= u);
            m
        };
        let occ1 = match (&self.fb_err1, &self.unseen1) {
            (Some(e), Some(u)) => Some(and(threshold_with_noise(e, t, n.fb1.as_ref(), &self.conf_view1), u)),
            _ => None,
        };
        let occ2 = self.fb_err2.as_ref().map(|e| and(threshold_with_noise(e, t, n.fb2.as_ref(), &self.conf_view2), &self.unseen2));
        let visible_dynamic = |err: &ScalarMap, noise: Option<&NoiseCurve>, conf: &ScalarMap, unmatched: Option<&Mask>, occ: Option<&Mask>| {
            let mut m = threshold_with_noise(err, tau, noise, conf);
            for o in [unmatched, occ].into_iter().flatten() {
                m.data.iter_mut().zip(&o.data).for_each(|(d, &o)| *d &= !o);
            }
            m
        };
        Masks {
            tau,
            t,
            tau1,
            tau2,
            t_applied,
            dyn1: self.dyn_err1.as_ref().map(|e| visible_dynamic(e, n.dyn1.as_ref(), &self.conf_view1, self.unmatched1.as_ref(), occ1.as_ref())),
            dyn2: visible_dynamic(&self.dyn_err2, n.dyn2.as_ref(), &self.conf_view2, Some(&self.unmatched2), occ2.as_ref()),
            occ1,
            occ2,
        }
    }
}
