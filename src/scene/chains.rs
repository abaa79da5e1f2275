//! Dynamic evidence of frame pairs the scene graph has no prediction for, from chains of
//! neighbouring pairs: with consecutive pairs only, an object moving half a pixel a frame never
//! moves more than the flows' noise within any pair, but across k frames it moves k times as far
//! while the chain's noise grows only about as √k.
//!
//! How it works, for frames i < j joined by predicted links (a, a + 1) for every a in i..j:
//! * Track every pixel of frame j back to frame i through the links' pointmap flows (flow_21 of
//!   link (j − 1, j) at the pixel, then each earlier link's flow_21 sampled bilinearly at the
//!   tracked position). A track is lost where a link calls a pixel around it unmatched or
//!   occluded, where the four flows around it spread by more than [`MAX_FLOW_SPREAD`] (an edge,
//!   where a blend of two motions would be neither), or where it leaves the image. With SDAP
//!   semantics a moving point's flow follows the point, so its track ends where the point was at
//!   frame i's time.
//! * With the reverse passes, each track must come home: followed forwards again (flow_12), it
//!   must land within t (raised to [`NOISE_FACTOR`] × the median miss) of its pixel. A track
//!   through an occlusion a link missed follows the occluder one way and not the other.
//! * Frame j's own points (depth and focal of view 2 of link (j − 1, j)) against the tracked
//!   positions in frame i (at frame i's principal point, with frame j's focal: one pass's focal
//!   for both cameras, as in a pair's analysis) give the chain's pose by PnP-RANSAC and
//!   least-trimmed-squares C-steps, as a predicted pair's pose: the pose is fitted to the chain
//!   itself, so the links' pose errors do not add up along it.
//! * The residual of each track against its camera-induced position is the chain's dynamic
//!   error, over the pixel's threshold: τ raised to [`NOISE_FACTOR`] × the median residual of
//!   the PnP inliers in its confidence bin, as a pair's.
//! * With the reverse passes, the same runs forwards from frame i for frame i's verdict.
//!
//! Chains only fill gaps: a frame pair the graph predicts is judged by its prediction
//! ([`super::dynamic`]), and chains span at most [`MAX_CHAIN_GAP`] frames.
//!
//! Measured (`tests/dynamic_real.rs`, 8 frames of three spheres at 128×96, consecutive pairs):
//! with the vote alone, per-frame IoU 0.40–0.62 at 0.5 px/frame (0.01–0.05 without chains),
//! 0.65–0.90 at 1 px/frame (0.28–0.80); a still sequence has 1.6 % marked (1.1 %). A track is
//! kept only away from edges and occlusions, which on objects 20 pixels wide leaves a third to
//! two thirds of their pixels to the consecutive pairs alone; so the chains' verdicts are also
//! the seeds that [`super::dynamic`] grows over the object's weaker evidence: 0.92–0.97 at
//! 0.5 px/frame, 0.93–0.98 at 1 px/frame, 0.17 % of a still sequence marked.

use nalgebra::Vector2;

use crate::dynamic::analysis::{Geometry, Masks, NOISE_FACTOR, NoiseCurve};
use crate::dynamic::camera::{Intrinsics, PnpParams, pnp_ransac, reprojection_sq, tighten_pose};
use crate::dynamic::map::{FlowMap, Map, Mask, ScalarMap, inside, is_finite2};

/// The widest chain, frames. Wider chains see more motion but lose more tracks at occlusions,
/// and their count grows with the square of the sequence length.
pub const MAX_CHAIN_GAP: usize = 7;

/// PnP takes at most this many tracks (evenly spaced): the pose of a chain is fitted to a
/// few thousand points as well as to all of them.
const PNP_POINTS: usize = 20_000;

/// One link of a chain: a predicted pair of neighbouring frames, its geometry, and the pixels of
/// each view it cannot follow (unmatched or occluded).
pub struct Link<'a> {
    pub geometry: &'a Geometry,
    pub lost1: Option<Mask>,
    pub lost2: Mask,
}

impl<'a> Link<'a> {
    /// The link of a pair's geometry and its masks at the sequence's thresholds.
    pub fn new(geometry: &'a Geometry, masks: &Masks) -> Self {
        Self { geometry, lost1: geometry.unmatched1.as_ref().map(|u| unfollowable(u, masks.occ1.as_ref())), lost2: unfollowable(&geometry.unmatched2, masks.occ2.as_ref()) }
    }
}

/// The pixels of a view that a pair cannot follow (nor judge): unmatched or occluded.
pub fn unfollowable(unmatched: &Mask, occluded: Option<&Mask>) -> Mask {
    match occluded {
        Some(o) => unmatched.clone().or(o),
        None => unmatched.clone(),
    }
}

/// One step of a track: the flow of the step's source frame and the pixels it cannot follow.
struct Step<'a> {
    flow: &'a FlowMap,
    lost: &'a Mask,
}

/// Every pixel's own position.
fn grid(width: usize, height: usize) -> FlowMap {
    Map::from_fn(width, height, |x, y| [x as f32, y as f32])
}

/// The positions reached by following `steps` from `from` (NaN where the track is lost).
fn track(steps: &[Step], mut pos: FlowMap) -> FlowMap {
    for step in steps {
        for p in pos.data.iter_mut() {
            if !is_finite2(p) {
                continue;
            }
            *p = match smooth_flow_at(step, p[0], p[1]) {
                Some(f) => [p[0] + f[0], p[1] + f[1]],
                None => [f32::NAN; 2],
            };
        }
    }
    pos
}

/// `there` (tracks from every pixel) with the tracks lost whose way back along `back` misses
/// their pixel by more than `t` raised to [`NOISE_FACTOR`] × the median miss: a track that went
/// through an occlusion the links did not catch follows the occluder one way and not the other.
fn round_trip(there: FlowMap, back: &[Step], t: f32) -> FlowMap {
    let home = track(back, there.clone());
    let miss: Vec<f32> = home
        .data
        .iter()
        .enumerate()
        .map(|(i, h)| {
            let (x, y) = home.coords(i);
            ((h[0] - x as f32).powi(2) + (h[1] - y as f32).powi(2)).sqrt()
        })
        .collect();
    let mut finite: Vec<f32> = miss.iter().copied().filter(|m| m.is_finite()).collect();
    if finite.is_empty() {
        return there;
    }
    let mid = finite.len() / 2;
    let limit = t.max(NOISE_FACTOR * *finite.select_nth_unstable_by(mid, f32::total_cmp).1);
    let mut there = there;
    for (p, &m) in there.data.iter_mut().zip(&miss) {
        if !(m <= limit) {
            *p = [f32::NAN; 2];
        }
    }
    there
}

/// Most spread of the four flows around a tracked position, pixels: beyond it the position lies
/// on a flow edge (an object's outline, an outlier), where interpolation would blend two motions
/// and the nearest pixel's flow is as often the other side's. Measured on a still sequence: at
/// 2 px, 2–4 % of the tracks a chain keeps fail its test; at 1 px, 1–2 %; at 0.5 px, 0.3 %, but
/// then noise alone (0.15 px per flow) loses half the tracks of a 7-link chain.
const MAX_FLOW_SPREAD: f32 = 1.0;

/// The step's flow at `(x, y)`, bilinear between its four pixels, or `None` off the image, where
/// one of them is lost or not finite, or where they spread by more than [`MAX_FLOW_SPREAD`].
fn smooth_flow_at(step: &Step, x: f32, y: f32) -> Option<[f32; 2]> {
    let (w, h) = (step.flow.width, step.flow.height);
    if !inside(w, h, x, y) {
        return None;
    }
    let (x0, y0) = (x.clamp(0.0, (w - 1) as f32).floor() as usize, y.clamp(0.0, (h - 1) as f32).floor() as usize);
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let corners = [(x0, y0), (x1, y0), (x0, y1), (x1, y1)];
    let (mut lo, mut hi) = ([f32::INFINITY; 2], [f32::NEG_INFINITY; 2]);
    for &(cx, cy) in &corners {
        let f = step.flow.get(cx, cy);
        if *step.lost.get(cx, cy) || !is_finite2(f) {
            return None;
        }
        for c in 0..2 {
            lo[c] = lo[c].min(f[c]);
            hi[c] = hi[c].max(f[c]);
        }
    }
    if (0..2).any(|c| hi[c] - lo[c] > MAX_FLOW_SPREAD) {
        return None;
    }
    step.flow.sample_bilinear(x, y)
}

/// The dynamic mask a chain gives its start frame: `start` are the tracks' ends for every pixel of
/// the start frame, whose depths and intrinsics are `depth`/`k_start`; `k_end` the end frame's.
/// `None` when PnP finds no pose.
fn chain_mask(start: &FlowMap, depth: &ScalarMap, k_start: &Intrinsics, k_end: &Intrinsics, conf: &ScalarMap, tau: f32, conf_threshold: f32) -> Option<ScalarMap> {
    let tracked: Vec<usize> = (0..start.data.len())
        .filter(|&i| is_finite2(&start.data[i]) && depth.data[i].is_finite() && depth.data[i] > 0.0)
        .collect();
    let points = |i: usize| {
        let (x, y) = start.coords(i);
        k_start.unproject(x as f64, y as f64, depth.data[i] as f64)
    };
    let pixel = |i: usize| Vector2::new(start.data[i][0] as f64, start.data[i][1] as f64);
    let confident: Vec<usize> = tracked.iter().copied().filter(|&i| conf.data[i] > conf_threshold).collect();
    let stride = confident.len().div_ceil(PNP_POINTS).max(1);
    let sample: Vec<usize> = confident.iter().copied().step_by(stride).collect();
    let world: Vec<_> = sample.iter().map(|&i| points(i)).collect();
    let pixels: Vec<_> = sample.iter().map(|&i| pixel(i)).collect();
    let params = PnpParams::default();
    // The start frame's focal for both cameras, as a pair's analysis uses one run's: two passes'
    // focal errors differ, and mixing them leaves a radial residual of (ε₁ − ε₂)·r pixels.
    let k_end = &Intrinsics { fx: k_start.fx, fy: k_start.fy, ..*k_end };
    let pose = pnp_ransac(&world, &pixels, k_end, &params)?;
    let pose = tighten_pose(&world, &pixels, k_end, &pose, params.reprojection_error);
    let mut error = Map::filled(start.width, start.height, f32::NAN);
    for &i in &tracked {
        error.data[i] = reprojection_sq(&points(i), &pixel(i), k_end, &pose.world_to_cam).sqrt() as f32;
    }
    let mut inlier = vec![false; error.data.len()];
    for (&i, &ok) in sample.iter().zip(&pose.inliers) {
        inlier[i] = ok;
    }
    let noise = NoiseCurve::measure(&error, conf, |i| inlier[i])?;
    let ratio = Map {
        width: error.width,
        height: error.height,
        data: error.data.iter().zip(&conf.data).map(|(&e, &c)| e / noise.threshold(tau, c)).collect(),
    };
    Some(ratio)
}

/// A chain's verdict on one frame: per pixel its dynamic error over its threshold (NaN where the
/// chain cannot judge the pixel).
pub struct Verdict {
    pub frame: usize,
    pub gap: usize,
    pub ratio: ScalarMap,
}

/// The verdicts of the chain over `links` = the links (i, i + 1), …, (j − 1, j): on frame j, and
/// on frame i when every link has its reverse pass.
pub fn chain_verdicts(i: usize, links: &[&Link], tau: f32, t: f32, conf_threshold: f32) -> Vec<Verdict> {
    let j = i + links.len();
    let (first, last) = (links[0].geometry, links[links.len() - 1].geometry);
    let mut out = Vec::new();
    let back: Vec<Step> = links.iter().rev().map(|l| Step { flow: &l.geometry.flow_21, lost: &l.lost2 }).collect();
    let forward: Option<Vec<Step>> = links.iter().map(|l| Some(Step { flow: l.geometry.flow_12.as_ref()?, lost: l.lost1.as_ref()? })).collect();
    let (w1, h1) = first.size1;
    let (w2, h2) = last.size2;
    let mut ends = track(&back, grid(w2, h2));
    if let Some(forward) = &forward {
        ends = round_trip(ends, forward, t);
    }
    if let Some(ratio) = chain_mask(&ends, &last.depth2, &last.k2, &first.k1, &last.conf_view2, tau, conf_threshold) {
        out.push(Verdict { frame: j, gap: links.len(), ratio });
    }
    if let Some(forward) = &forward {
        let ends = round_trip(track(forward, grid(w1, h1)), &back, t);
        if let Some(ratio) = chain_mask(&ends, &first.depth1, &first.k1, &last.k2, &first.conf_view1, tau, conf_threshold) {
            out.push(Verdict { frame: i, gap: links.len(), ratio });
        }
    }
    out
}
