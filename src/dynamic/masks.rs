//! Camera-induced flow, dynamic masks and occlusion masks (D²USt3R §4.1).
//!
//! * Camera-induced flow of a source pixel `p` with depth `D`:
//!   `f_cam(p) = π(K_dst (R D K_src⁻¹ p̃ + T)) − p`, with `(R, T)` = source camera → destination
//!   camera. (The paper writes one `K`; two views may have two.)
//! * Dynamic mask: `‖f_cam − f‖ > τ`, `f` the observed flow of the same source pixels. Pixels
//!   whose depth or flow is unknown are not dynamic.
//! * Occlusion mask (forward–backward check): `p' = p + f(p)`, `p'' = p' + b(p')` with `b`
//!   sampled bilinearly, occluded when `‖p'' − p‖ > t`, when `p'` leaves the other image or when
//!   either flow is unknown there.
//!
//! The per-pixel errors ([`dynamic_error`], [`fb_error`]) are kept apart from the thresholds so
//! that masks can be recomputed cheaply when τ or t change.

use nalgebra::{Isometry3, Point3};

use super::camera::Intrinsics;
use super::map::{FlowMap, Map, Mask, ScalarMap, inside, is_finite2};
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
