//! Upstream's global-alignment loss and its analytic gradient.
//!
//! For edge e = (i, j) with similarity `S_e(x) = s_e R_e x + s_e t_e` and image n's world points
//! `W_n(p) = R_n c_n(p) + t_n`, `c_n(p) = d_n(p) · ((u − cx)/f, (v − cy)/f, 1)`:
//!
//! `L = Σ_e Σ_p w_i ‖W_i(p) − S_e X^{i,e}(p)‖ / Σ_e |i| + Σ_e Σ_p w_j ‖W_j(p) − S_e X^{j,e}(p)‖ / Σ_e |j|`
//!
//! with `w = ln(conf)` per pixel (0 where a pixel is left out, e.g. dynamic) and `|i|` the pixel
//! count of image i. Each term's gradient is `g = w r / ‖r‖` (`r` the residual; 0 at `r = 0`).
//!
//! # How it works
//! The work is split into tasks (image n, a fixed block of its pixels). A task computes each
//! pixel's world point once and visits every edge side that observes image n there, so it reads
//! each prediction once. It sums, per pixel, `G(p) = Σ g` (giving the log-depth gradient
//! `(R_nᵀ G)·c`), per image `Σ G` and `Σ G cᵀ` (pose, focal and principal point gradients follow
//! from them) and per edge side `Σ g` and `Σ g Xᵀ` (the similarity's gradients). Tasks run on all
//! cores and their sums are reduced in task order, so the result does not depend on the thread
//! count. The chain through the encodings (quaternion normalisation, `signed_expm1`, `exp`, the
//! scale normalisation) is applied once per image and edge at the end.

use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;

use super::pairs::PairSet;
use super::params::{EDGE_DIM, FOCAL_BREAK, IMAGE_DIM, Layout, PP_STEP, Params, field};
use crate::dynamic::Mask;

/// Pixels per task: fixed, so that the reduction order (and the result) is the same on any machine.
const BLOCK: usize = 4096;

struct SideData<'a> {
    points: &'a [[f32; 3]],
    /// `ln(conf)` (≥ 0), zero where left out, divided by the side's total pixel count.
    weights: Vec<f32>,
}

/// The data term of one alignment problem.
pub struct Problem<'a> {
    pub layout: Layout,
    /// Side `2e` is edge e's view 1 (image i), side `2e + 1` its view 2 (image j).
    sides: Vec<SideData<'a>>,
    /// Per image, the sides that observe it.
    incident: Vec<Vec<usize>>,
}

#[derive(Clone, Default)]
struct SideSums {
    g: Vector3<f64>,
    gx: Matrix3<f64>,
}

struct TaskSums {
    image: usize,
    loss: f64,
    g: Vector3<f64>,
    gc: Matrix3<f64>,
    sides: Vec<SideSums>,
}

impl<'a> Problem<'a> {
    /// The problem of a pair set; `exclude` per frame marks pixels left out of the loss (dynamic).
    pub fn new(pairs: &'a PairSet, exclude: Option<&[Mask]>) -> Self {
        let sizes: Vec<(usize, usize)> = pairs.frames.iter().map(|f| (f.width, f.height)).collect();
        let layout = Layout::new(sizes.clone(), pairs.pairs.len());
        let area = |n: usize| (sizes[n].0 * sizes[n].1) as f64;
        let area_i: f64 = pairs.pairs.iter().map(|p| area(p.i)).sum();
        let area_j: f64 = pairs.pairs.iter().map(|p| area(p.j)).sum();
        let mut sides = Vec::with_capacity(2 * pairs.pairs.len());
        let mut incident = vec![Vec::new(); sizes.len()];
        for p in &pairs.pairs {
            for (image, pts, conf, total) in [(p.i, &p.points.pts1, &p.points.conf1, area_i), (p.j, &p.points.pts2, &p.points.conf2, area_j)] {
                let ex = exclude.map(|m| &m[image].data);
                let weights = conf
                    .data
                    .iter()
                    .enumerate()
                    .map(|(k, &c)| {
                        let w = if c.is_finite() && c > 1.0 { (c as f64).ln() } else { 0.0 };
                        let out = ex.is_some_and(|m| m[k]) || !pts.data[k].iter().all(|v| v.is_finite());
                        if out { 0.0 } else { (w / total) as f32 }
                    })
                    .collect();
                incident[image].push(sides.len());
                sides.push(SideData { points: &pts.data, weights });
            }
        }
        Self { layout, sides, incident }
    }

    /// The loss at `params`; with `grad` (the layout's length) also its gradient, overwritten.
    pub fn evaluate(&self, params: &Params, grad: Option<&mut [f64]>) -> f64 {
        let layout = &self.layout;
        let cams: Vec<_> = (0..layout.n_images()).map(|n| params.camera(n)).collect();
        let edges = params.edges();
        // Per side: s·R and s·t as f64 (applied to f32 predictions).
        let side_tf: Vec<(Matrix3<f64>, Vector3<f64>)> = (0..self.sides.len())
            .map(|s| {
                let e = &edges[s / 2];
                (e.rotation * e.scale, e.translation())
            })
            .collect();
        let want_grad = grad.is_some();
        let mut depth_grad = vec![0f64; if want_grad { layout.len - layout.depth_start.first().copied().unwrap_or(layout.len) } else { 0 }];
        let offset0 = layout.depth_start.first().copied().unwrap_or(0);

        // Tasks: (image, first pixel, its slice of the depth gradient).
        let mut tasks: Vec<(usize, usize, &mut [f64])> = Vec::new();
        {
            let mut rest: &mut [f64] = &mut depth_grad;
            for n in 0..layout.n_images() {
                let len = layout.depth(n).len();
                let mut start = 0;
                while start < len {
                    let take = BLOCK.min(len - start);
                    let slice: &mut [f64] = if want_grad {
                        let (head, tail) = std::mem::take(&mut rest).split_at_mut(take);
                        rest = tail;
                        head
                    } else {
                        &mut []
                    };
                    tasks.push((n, start, slice));
                    start += take;
                }
            }
        }
        let sums: Vec<TaskSums> = tasks
            .into_par_iter()
            .map(|(n, start, out)| self.task(params, &cams[n], &side_tf, n, start, start + BLOCK.min(layout.depth(n).len() - start), out))
            .collect();

        let mut loss = 0.0;
        let mut img_g = vec![Vector3::zeros(); layout.n_images()];
        let mut img_gc = vec![Matrix3::zeros(); layout.n_images()];
        let mut side = vec![SideSums::default(); self.sides.len()];
        for t in &sums {
            loss += t.loss;
            if want_grad {
                let n = t.image;
                img_g[n] += t.g;
                img_gc[n] += t.gc;
                for (k, &s) in self.incident[n].iter().enumerate() {
                    side[s].g += t.sides[k].g;
                    side[s].gx += t.sides[k].gx;
                }
            }
        }
        let Some(grad) = grad else { return loss };
        grad.fill(0.0);
        grad[offset0..].copy_from_slice(&depth_grad);

        for n in 0..layout.n_images() {
            let cam = &cams[n];
            let b = layout.image(n);
            let v = &params.values[b..b + IMAGE_DIM];
            // ∂L/∂R = Σ G cᵀ, ∂L/∂t = Σ G.
            let quat_grad = quat_backward(&v[field::QUAT..field::QUAT + 4], &img_gc[n]);
            grad[b..b + 4].copy_from_slice(&quat_grad);
            for k in 0..3 {
                grad[b + field::TRANS + k] = img_g[n][k] * v[field::TRANS + k].abs().exp();
            }
            let rtm = cam.rotation.transpose() * img_gc[n];
            grad[b + field::FOCAL] = -(rtm[(0, 0)] + rtm[(1, 1)]) / FOCAL_BREAK;
            grad[b + field::PP] = -PP_STEP * rtm[(0, 2)] / cam.focal;
            grad[b + field::PP + 1] = -PP_STEP * rtm[(1, 2)] / cam.focal;
        }
        let mut h = vec![0.0; layout.n_edges];
        for e in 0..layout.n_edges {
            let tf = &edges[e];
            let (g, gx) = (side[2 * e].g + side[2 * e + 1].g, side[2 * e].gx + side[2 * e + 1].gx);
            let b = layout.edge(e);
            let v = &params.values[b..b + EDGE_DIM];
            // A = s R X + s t: ∂L/∂R = −s Σ g Xᵀ, ∂L/∂t = −s Σ g, ∂L/∂ln s = −s (⟨R, Σ g Xᵀ⟩ + t·Σ g).
            let quat_grad = quat_backward(&v[field::QUAT..field::QUAT + 4], &(-tf.scale * gx));
            grad[b..b + 4].copy_from_slice(&quat_grad);
            for k in 0..3 {
                grad[b + field::TRANS + k] = -tf.scale * g[k] * v[field::TRANS + k].abs().exp();
            }
            h[e] = -tf.scale * (tf.rotation.component_mul(&gx).sum() + tf.raw_translation.dot(&g));
        }
        let mean_h = if params.norm_scale && !h.is_empty() { h.iter().sum::<f64>() / h.len() as f64 } else { 0.0 };
        for (e, he) in h.iter().enumerate() {
            grad[layout.edge(e) + field::SCALE] = he - mean_h;
        }
        loss
    }

    #[allow(clippy::too_many_arguments)]
    fn task(
        &self,
        params: &Params,
        cam: &super::params::Camera,
        side_tf: &[(Matrix3<f64>, Vector3<f64>)],
        n: usize,
        start: usize,
        end: usize,
        depth_grad: &mut [f64],
    ) -> TaskSums {
        let want_grad = !depth_grad.is_empty();
        let (w, _) = self.layout.sizes[n];
        let log_depth = &params.log_depth(n)[start..end];
        let inc = &self.incident[n];
        let mut sums = TaskSums { image: n, loss: 0.0, g: Vector3::zeros(), gc: Matrix3::zeros(), sides: vec![SideSums::default(); inc.len()] };
        let r = &cam.rotation;
        let t = &cam.translation;
        let inv_f = 1.0 / cam.focal;
        for (k, &ld) in log_depth.iter().enumerate() {
            let p = start + k;
            let (u, v) = ((p % w) as f64, (p / w) as f64);
            let d = ld.exp();
            let c = Vector3::new(d * (u - cam.pp[0]) * inv_f, d * (v - cam.pp[1]) * inv_f, d);
            let world = r * c + t;
            let mut gsum = Vector3::zeros();
            for (slot, &s) in inc.iter().enumerate() {
                let side = &self.sides[s];
                let wgt = side.weights[p] as f64;
                if wgt == 0.0 {
                    continue;
                }
                let x = side.points[p];
                let x = Vector3::new(x[0] as f64, x[1] as f64, x[2] as f64);
                let (sr, st) = &side_tf[s];
                let res = world - (sr * x + st);
                let norm = res.norm();
                sums.loss += wgt * norm;
                if want_grad && norm > 0.0 {
                    let g = res * (wgt / norm);
                    gsum += g;
                    let acc = &mut sums.sides[slot];
                    acc.g += g;
                    acc.gx += g * x.transpose();
                }
            }
            if want_grad {
                // ∂L/∂ln d = (Rᵀ G)·c.
                depth_grad[k] = (r.transpose() * gsum).dot(&c);
                sums.g += gsum;
                sums.gc += gsum * c.transpose();
            }
        }
        sums
    }
}

/// The gradient of a loss with respect to a stored quaternion `[x, y, z, w]` (any norm), given
/// the gradient `gr = ∂L/∂R` of the rotation it is decoded into (normalised first).
pub fn quat_backward(q: &[f64], gr: &Matrix3<f64>) -> [f64; 4] {
    let norm = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    let (x, y, z, w) = (q[0] / norm, q[1] / norm, q[2] / norm, q[3] / norm);
    let g = |r: usize, c: usize| gr[(r, c)];
    // ∂R/∂q̂ for R = [[1−2(y²+z²), 2(xy−zw), 2(xz+yw)], [2(xy+zw), 1−2(x²+z²), 2(yz−xw)], [2(xz−yw), 2(yz+xw), 1−2(x²+y²)]].
    let dx = 2.0 * (y * g(0, 1) + z * g(0, 2) + y * g(1, 0) - 2.0 * x * g(1, 1) - w * g(1, 2) + z * g(2, 0) + w * g(2, 1) - 2.0 * x * g(2, 2));
    let dy = 2.0 * (-2.0 * y * g(0, 0) + x * g(0, 1) + w * g(0, 2) + x * g(1, 0) + z * g(1, 2) - w * g(2, 0) + z * g(2, 1) - 2.0 * y * g(2, 2));
    let dz = 2.0 * (-2.0 * z * g(0, 0) - w * g(0, 1) + x * g(0, 2) + w * g(1, 0) - 2.0 * z * g(1, 1) + y * g(1, 2) + x * g(2, 0) + y * g(2, 1));
    let dw = 2.0 * (-z * g(0, 1) + y * g(0, 2) + z * g(1, 0) - x * g(1, 2) - y * g(2, 0) + x * g(2, 1));
    // Through the normalisation q̂ = q/|q|: (I − q̂q̂ᵀ)/|q|.
    let dot = x * dx + y * dy + z * dz + w * dw;
    [(dx - x * dot) / norm, (dy - y * dot) / norm, (dz - z * dot) / norm, (dw - w * dot) / norm]
}
