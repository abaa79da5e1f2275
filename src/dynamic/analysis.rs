//! The analysis of one prediction (and optionally its reverse run, images swapped): what
//! `d2viz analyze` writes and the app's dynamic views show.
//!
//! [`Geometry::new`] does the expensive part once: focal(s) by Weiszfeld, `T_21` by PnP-RANSAC on
//! `X^{2,1}` against view-2 pixels (upstream PairViewer's protocol), depths, pointmap flows by
//! nearest neighbours, camera-induced flows and the per-pixel dynamic and forward–backward errors.
//! [`Geometry::masks`] then thresholds those errors with τ and t, cheaply enough for sliders.
//!
//! * focal1 from `X^{1,1}`. With the reverse run, focal2 from its own `X^{2,2}`; otherwise view 2
//!   shares focal1 (at its own principal point `(W2/2, H2/2)`).
//! * PnP: view-2 pixels whose confidence exceeds `conf_threshold` (with the reverse run, the larger
//!   of `conf2` and the reverse `conf1`, as upstream's per-image max over edges). Fewer than 5
//!   such pixels or no model → identity pose, 0 inliers (upstream's failure behaviour), `pnp_ok` false.
//! * D1 = z of `X^{1,1}`; D2 = z of `X^{2,2}` from the reverse run, else z of `T_21⁻¹ · X^{2,1}`.
//! * flow_21 = pointmap flow of `X^{2,1}` against `X^{1,1}`; flow_12 (reverse run only) of the
//!   reverse `X^{1,2}` against `X^{2,2}`.
//! * Dynamic masks: view 2 compares flow_21 with the camera flow of D2 through `T_21`; view 1
//!   (reverse run only) flow_12 with the camera flow of D1 through `T_12`. Occlusion masks need
//!   both flows; with them, occluded pixels are left out of the dynamic masks.
//! * Unmatched masks ([`super::masks::unmatched_mask`]): view-2 pixels whose `X^{2,1}` has no
//!   counterpart among view 1's points (view 1's from the reverse run's `X^{1,2}` against
//!   `X^{2,2}`). With one order this is what keeps pixels unseen in view 1 (disoccluded
//!   background, the strip outside view 1), which match whatever is nearest in 3D, out of the
//!   dynamic mask; they are left out with both orders too.
//! * Flows are refined to sub-pixel matches unless `subpixel_flow` is off (see [`super::flow`]).

use nalgebra::{Isometry3, Point3};

use super::camera::{Intrinsics, PnpParams, correspondences, focal_weiszfeld, pnp_ransac};
use super::map::{FlowMap, Map, Mask, PointMap, ScalarMap};
use super::flow::pointmap_matches;
use super::masks::{camera_flow, dynamic_error, fb_error, match_gap, point_spacing, threshold, unmatched_mask};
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
        Self { tau: 3.0, t: 1.0, conf_threshold: 3.0, subpixel_flow: true, unmatched_gap: 2.0 }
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
    pub k1: Intrinsics,
    pub k2: Intrinsics,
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
    /// View-2 pixels with no counterpart in view 1 (left out of the dynamic mask).
    pub unmatched2: Mask,
    /// View-1 pixels with no counterpart in view 2 (reverse run only).
    pub unmatched1: Option<Mask>,
    /// σ(dynamic-head logits), when the checkpoint has the head.
    pub dyn_prob1: Option<ScalarMap>,
    pub dyn_prob2: Option<ScalarMap>,
}

/// Masks at one (τ, t).
#[derive(Clone, Debug)]
pub struct Masks {
    pub tau: f32,
    pub t: f32,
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

fn transform_map(points: &PointMap, pose: &Isometry3<f64>) -> PointMap {
    points.map(|p| {
        let q = pose.transform_point(&Point3::new(p[0] as f64, p[1] as f64, p[2] as f64));
        [q.x as f32, q.y as f32, q.z as f32]
    })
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

        let keep: Vec<bool> = match rev {
            Some(r) => fwd.conf2.data.iter().zip(&r.conf1.data).map(|(&a, &b)| a.max(b) > conf_threshold).collect(),
            None => fwd.conf2.data.iter().map(|&c| c > conf_threshold).collect(),
        };
        let (world, pixels, idx) = correspondences(&fwd.pts2, Some(&keep));
        let pnp = pnp_ransac(&world, &pixels, &k2, &PnpParams::default());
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
        let depth2 = match rev {
            Some(r) => r.pts1.z(),
            None => transform_map(&fwd.pts2, &t_12).z(),
        };
        let matches_21 = pointmap_matches(&fwd.pts2, &fwd.pts1, params.subpixel_flow);
        let matches_12 = rev.map(|r| pointmap_matches(&r.pts2, &r.pts1, params.subpixel_flow));
        let gap2 = match_gap(&matches_21, &point_spacing(&fwd.pts1));
        let unmatched2 = unmatched_mask(&fwd.pts2, &gap2, &fwd.pts1, &k1, params.unmatched_gap)?;
        let (gap1, unmatched1) = match (rev, &matches_12) {
            (Some(r), Some(m)) => {
                let gap = match_gap(m, &point_spacing(&r.pts1));
                let unmatched = unmatched_mask(&r.pts2, &gap, &r.pts1, &k2, params.unmatched_gap)?;
                (Some(gap), Some(unmatched))
            }
            _ => (None, None),
        };
        let flow_21 = matches_21.flow;
        let flow_12 = matches_12.map(|m| m.flow);
        let cam_flow_21 = camera_flow(&depth2, &k2, &k1, &t_21);
        let cam_flow_12 = camera_flow(&depth1, &k1, &k2, &t_12);
        let dyn_err2 = dynamic_error(&cam_flow_21, &flow_21)?;
        let dyn_err1 = flow_12.as_ref().map(|f| dynamic_error(&cam_flow_12, f)).transpose()?;
        let (fb_err1, fb_err2) = match &flow_12 {
            Some(f) => (Some(fb_error(f, &flow_21)), Some(fb_error(&flow_21, f))),
            None => (None, None),
        };
        let dyn_prob1 = fwd.dyn_prob1.clone().or_else(|| rev.and_then(|r| r.dyn_prob2.clone()));
        let dyn_prob2 = fwd.dyn_prob2.clone().or_else(|| rev.and_then(|r| r.dyn_prob1.clone()));
        Ok(Self {
            size1,
            size2,
            focal1,
            focal2,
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
            unmatched2,
            unmatched1,
            dyn_prob1,
            dyn_prob2,
        })
    }

    /// View-1 camera → view-2 camera.
    pub fn t_12(&self) -> Isometry3<f64> {
        self.t_21.inverse()
    }

    /// Masks at dynamic threshold `tau` and occlusion threshold `t` (pixels). The dynamic masks
    /// leave out unmatched pixels and, with both orders, occluded ones: a point hidden in the
    /// other view has no true match, and its pointmap flow (to the nearest visible point) says
    /// nothing about its motion.
    pub fn masks(&self, tau: f32, t: f32) -> Masks {
        let occ1 = self.fb_err1.as_ref().map(|e| threshold(e, t));
        let occ2 = self.fb_err2.as_ref().map(|e| threshold(e, t));
        let visible_dynamic = |err: &ScalarMap, unmatched: Option<&Mask>, occ: Option<&Mask>| {
            let mut m = threshold(err, tau);
            for o in [unmatched, occ].into_iter().flatten() {
                m.data.iter_mut().zip(&o.data).for_each(|(d, &o)| *d &= !o);
            }
            m
        };
        Masks {
            tau,
            t,
            dyn1: self.dyn_err1.as_ref().map(|e| visible_dynamic(e, self.unmatched1.as_ref(), occ1.as_ref())),
            dyn2: visible_dynamic(&self.dyn_err2, Some(&self.unmatched2), occ2.as_ref()),
            occ1,
            occ2,
        }
    }
}
