//! Camera-induced flow, dynamic masks and occlusion masks (D²USt3R §4.1).
//!
//! * Camera-induced flow of a source pixel `p` with depth `D`:
//!   `f_cam(p) = π(K_dst (R D K_src⁻¹ p̃ + T)) − p`, with `(R, T)` = source camera → destination
//!   camera. (The paper writes one `K`; two views may have two.)
//! * Dynamic mask: `‖f_cam − f‖ > τ`, `f` the observed flow of the same source pixels. Pixels
//!   whose depth or flow is unknown are not dynamic.
//! * Occlusion mask (forward–backward check): `p' = p + f(p)`, `p'' = p' + b(p')` with `b`
//!   sampled bilinearly, occluded when `‖p'' − p‖ > t`, when `p'` leaves the other image or when
//!   either flow is unknown there. On a network's pointmaps the analysis also asks the geometry
//!   ([`unseen_mask`]): flows that disagree by a few pixels are what noise makes too, so a pixel
//!   is occluded only where the other camera cannot see its point as well.
//! * Unmatched mask (one order is enough): a query pixel whose point `X` (in the target's frame)
//!   has no counterpart among the target's points. With both orders the occlusion mask finds
//!   such pixels; with one there is only `X` and its nearest target point, which for a pixel
//!   unseen in the target view (disoccluded background, the strip outside the target image) is
//!   some unrelated point whose flow says nothing about motion. Unmatched = `X` is farther from
//!   its match than `gap` times the target's local point spacing there ([`point_spacing`]),
//!   **and** the target camera cannot see it: it projects outside the target image, or behind
//!   the target's surface there (deeper by more than [`BEHIND_MARGIN`]). The second test keeps
//!   two kinds of pixels matched that the distance alone would not: points on the target's
//!   surface whose depth is off by the network's noise, and points in front of the target's
//!   surface, which the target camera saw through, so they must have moved there (a moving
//!   object the network did not align, as DUSt3R predicts it): those are dynamic candidates.
//!
//! The per-pixel errors ([`dynamic_error`], [`fb_error`]) are kept apart from the thresholds so
//! that masks can be recomputed cheaply when τ or t change.

use nalgebra::{Isometry3, Point3};

use super::camera::Intrinsics;
use super::flow::PointmapMatches;
use super::map::{FlowMap, Map, Mask, PointMap, ScalarMap, inside, is_finite2, is_finite3};
use crate::error::Result;

/// Camera-induced flow of every source pixel; unknown (NaN) where the depth is invalid or the
/// point falls behind the destination camera.
pub fn camera_flow(depth: &ScalarMap, k_src: &Intrinsics, k_dst: &Intrinsics, dst_from_src: &Isometry3<f64>) -> FlowMap {
    let data = depth
        .data
        .iter()
        .enumerate()
        .map(|(i, &d)| {
            let (x, y) = depth.coords(i);
            if !(d.is_finite() && d > 0.0) {
                return [f32::NAN; 2];
            }
            let src = k_src.unproject(x as f64, y as f64, d as f64);
            let dst = dst_from_src.transform_point(&Point3::from(src)).coords;
            match k_dst.project(&dst) {
                Some(q) => [(q.x - x as f64) as f32, (q.y - y as f64) as f32],
                None => [f32::NAN; 2],
            }
        })
        .collect();
    Map { width: depth.width, height: depth.height, data }
}

/// `‖f_cam − f‖` per pixel, NaN where either is unknown.
pub fn dynamic_error(cam_flow: &FlowMap, flow: &FlowMap) -> Result<ScalarMap> {
    cam_flow.check_size(flow, "dynamic mask: camera flow vs flow")?;
    Ok(Map {
        width: flow.width,
        height: flow.height,
        data: cam_flow
            .data
            .iter()
            .zip(&flow.data)
            .map(|(c, f)| if is_finite2(c) && is_finite2(f) { (c[0] - f[0]).hypot(c[1] - f[1]) } else { f32::NAN })
            .collect(),
    })
}

/// Forward–backward error `‖p + f(p) + b(p + f(p)) − p‖` of every pixel of `f`'s view, `b`
/// sampled bilinearly in the other view; +∞ where `p + f(p)` leaves the other image or a flow is
/// unknown (so that any threshold marks it occluded).
pub fn fb_error(f: &FlowMap, b: &FlowMap) -> ScalarMap {
    let data = f
        .data
        .iter()
        .enumerate()
        .map(|(i, fv)| {
            if !is_finite2(fv) {
                return f32::INFINITY;
            }
            let (x, y) = f.coords(i);
            let (qx, qy) = (x as f32 + fv[0], y as f32 + fv[1]);
            if !inside(b.width, b.height, qx, qy) {
                return f32::INFINITY;
            }
            match b.sample_bilinear(qx, qy) {
                Some(bv) if is_finite2(&bv) => (fv[0] + bv[0]).hypot(fv[1] + bv[1]),
                _ => f32::INFINITY,
            }
        })
        .collect();
    Map { width: f.width, height: f.height, data }
}

/// `error > threshold` (NaN is never above).
pub fn threshold(error: &ScalarMap, threshold: f32) -> Mask {
    error.map(|&e| e > threshold)
}

/// The dynamic mask `‖f_cam − f‖ > τ`.
pub fn dynamic_mask(cam_flow: &FlowMap, flow: &FlowMap, tau: f32) -> Result<Mask> {
    Ok(threshold(&dynamic_error(cam_flow, flow)?, tau))
}

/// The occlusion mask of `f`'s view from the forward–backward check with threshold `t`.
pub fn occlusion_mask(f: &FlowMap, b: &FlowMap, t: f32) -> Mask {
    threshold(&fb_error(f, b), t)
}

/// Relative depth by which a point must lie behind the target's surface to count as hidden
/// there: well above the few percent by which two heads' depths of one surface differ, well
/// below the depth ratio of a disoccluded surface to its occluder.
pub const BEHIND_MARGIN: f32 = 0.05;

/// The local point spacing of a pointmap: per image axis the distance to the nearer of the two
/// neighbours (so that a depth edge on one side does not count), then the finer of the two axes
/// (one pixel's footprint across a surface, even one seen at a grazing angle). NaN where the
/// point or its neighbours are missing.
pub fn point_spacing(points: &PointMap) -> ScalarMap {
    let (w, h) = (points.width, points.height);
    let dist = |a: &[f32; 3], b: &[f32; 3]| ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt();
    Map::from_fn(w, h, |x, y| {
        let p = points.get(x, y);
        if !is_finite3(p) {
            return f32::NAN;
        }
        let nearer = |a: Option<(usize, usize)>, b: Option<(usize, usize)>| {
            [a, b].into_iter().flatten().map(|(u, v)| dist(p, points.get(u, v))).filter(|d| d.is_finite()).fold(f32::NAN, f32::min)
        };
        let sx = nearer(x.checked_sub(1).map(|u| (u, y)), (x + 1 < w).then(|| (x + 1, y)));
        let sy = nearer(y.checked_sub(1).map(|v| (x, v)), (y + 1 < h).then(|| (x, y + 1)));
        sx.min(sy)
    })
}

/// Each match's 3D distance in units of the target's local point spacing at the matched pixel
/// (NaN without a match or a spacing).
pub fn match_gap(matches: &PointmapMatches, target_spacing: &ScalarMap) -> ScalarMap {
    Map {
        width: matches.residual.width,
        height: matches.residual.height,
        data: matches
            .residual
            .data
            .iter()
            .zip(&matches.nearest.data)
            .map(|(&r, n)| match n {
                Some(j) => r / target_spacing.data[*j],
                None => f32::NAN,
            })
            .collect(),
    }
}

/// Query points the target camera cannot see: projected through `k_target` they fall outside
/// the target image, or behind `targets`' surface at that pixel by more than [`BEHIND_MARGIN`].
/// A pixel with no target point there is not behind anything (the target saw nothing, as if
/// infinitely far).
pub fn unseen_mask(queries: &PointMap, targets: &PointMap, k_target: &Intrinsics) -> Mask {
    let (tw, th) = (targets.width, targets.height);
    queries.map(|p| {
        if !is_finite3(p) {
            return false;
        }
        let Some(q) = k_target.project(&nalgebra::Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64)) else { return true };
        let (x, y) = (q.x as f32, q.y as f32);
        if !inside(tw, th, x, y) {
            return true;
        }
        let (px, py) = ((x.round().max(0.0) as usize).min(tw - 1), (y.round().max(0.0) as usize).min(th - 1));
        let d = targets.get(px, py)[2];
        d.is_finite() && d > 0.0 && p[2] > d * (1.0 + BEHIND_MARGIN)
    })
}

/// Query pixels with no counterpart in the target view (module doc): `gap` (from [`match_gap`])
/// above `max_gap`, and unseen by the target camera ([`unseen_mask`]).
pub fn unmatched_mask(gap: &ScalarMap, unseen: &Mask, max_gap: f32) -> Result<Mask> {
    unseen.check_size(gap, "unmatched mask: unseen pixels vs gaps")?;
    Ok(Map { width: gap.width, height: gap.height, data: gap.data.iter().zip(&unseen.data).map(|(&g, &u)| g > max_gap && u).collect() })
}

/// Half-width of the window of [`denoise_rays`]: 5×5 pixels.
pub const DENOISE_RADIUS: usize = 2;

/// Each point moved along its ray to the median distance of the finite points in its
/// `(2r+1)²` window (r = [`DENOISE_RADIUS`]). A network's depth noise is mostly along the ray, and
/// nearest-neighbour matching between two noisy pointmaps turns it into pixels of flow jitter;
/// the median takes most of it out while keeping depth edges where they are (the window's
/// majority side wins, and a point farther than [`BEHIND_MARGIN`] from the median — a corner, a
/// thin part — stays as it is). Directions, and so the pixel each point projects to, are kept.
pub fn denoise_rays(points: &PointMap) -> PointMap {
    let (w, h) = (points.width, points.height);
    let norm = |p: &[f32; 3]| (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
    let lengths: Vec<f32> = points.data.iter().map(|p| if is_finite3(p) { norm(p) } else { f32::NAN }).collect();
    let r = DENOISE_RADIUS;
    let mut window = Vec::with_capacity((2 * r + 1) * (2 * r + 1));
    Map::from_fn(w, h, |x, y| {
        let p = *points.get(x, y);
        let len = lengths[y * w + x];
        if !(len.is_finite() && len > 0.0) {
            return p;
        }
        window.clear();
        for v in y.saturating_sub(r)..(y + r + 1).min(h) {
            window.extend(lengths[v * w + x.saturating_sub(r)..v * w + (x + r + 1).min(w)].iter().copied().filter(|l| l.is_finite()));
        }
        let mid = window.len() / 2;
        let m = *window.select_nth_unstable_by(mid, f32::total_cmp).1;
        // Farther off than noise (a corner, a thin part, the minority side of an edge): structure.
        if (len - m).abs() > BEHIND_MARGIN * m {
            return p;
        }
        p.map(|c| c * (m / len))
    })
}

