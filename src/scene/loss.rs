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
//! from them) and per edge side `Σ g` and `Σ g Xᵀ` (the similarity's gradients). The chain
//! through the encodings (quaternion normalisation, `signed_expm1`, `exp`, the scale
//! normalisation) is applied once per image and edge at the end.
//!
//! Inside a task the pixels are processed as structure-of-arrays in groups of [`LANES`] with one
//! accumulator per lane, which LLVM turns into 8-wide AVX2 code (the kernel is compiled once more
//! with `target_feature(avx2)` and chosen at run time). The per-pixel arithmetic is f32, as
//! upstream's; sums go to f64 at the end of each task. Tasks run on all cores and are reduced in
//! task order, and every sum has a fixed order, so the result is the same on any thread count and
//! CPU. [`Problem::exact`] switches the same code to f64 throughout (finite-difference tests).

use std::ops::{Add, AddAssign, Div, Mul, Sub};

use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;

use super::pairs::PairSet;
use super::params::{Camera, EDGE_DIM, FOCAL_BREAK, IMAGE_DIM, Layout, PP_STEP, Params, field};
use crate::dynamic::Mask;

/// Pixels per task: fixed, so that the reduction order (and the result) is the same on any machine.
const BLOCK: usize = 4096;
/// Accumulator lanes of the pixel loops (one AVX2 register of f32).
pub const LANES: usize = 8;

struct SideData<'a> {
    /// The prediction, with left-out non-finite points set to 0 (a copy only when there are any).
    points: std::borrow::Cow<'a, [[f32; 3]]>,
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
    /// Compute in f64 instead of f32 (slower; for finite-difference checks).
    pub exact: bool,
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

/// The arithmetic the kernel needs, for f32 (fast) and f64 (exact).
trait Real: Copy + Default + PartialOrd + Add<Output = Self> + Sub<Output = Self> + Mul<Output = Self> + Div<Output = Self> + AddAssign {
    fn of(v: f64) -> Self;
    fn of32(v: f32) -> Self;
    fn to64(self) -> f64;
    fn sqrt(self) -> Self;
    fn max(self, other: Self) -> Self;
}

impl Real for f32 {
    #[inline(always)]
    fn of(v: f64) -> Self {
        v as f32
    }
    #[inline(always)]
    fn of32(v: f32) -> Self {
        v
    }
    #[inline(always)]
    fn to64(self) -> f64 {
        self as f64
    }
    #[inline(always)]
    fn sqrt(self) -> Self {
        f32::sqrt(self)
    }
    #[inline(always)]
    fn max(self, other: Self) -> Self {
        if self > other { self } else { other }
    }
}

impl Real for f64 {
    #[inline(always)]
    fn of(v: f64) -> Self {
        v
    }
    #[inline(always)]
    fn of32(v: f32) -> Self {
        v as f64
    }
    #[inline(always)]
    fn to64(self) -> f64 {
        self
    }
    #[inline(always)]
    fn sqrt(self) -> Self {
        f64::sqrt(self)
    }
    #[inline(always)]
    fn max(self, other: Self) -> Self {
        if self > other { self } else { other }
    }
}

/// `Σ a` over a whole number of lane groups, one accumulator per lane, lanes added in order.
#[inline(always)]
fn sum_lanes<T: Real>(a: &[T]) -> f64 {
    let mut acc = [T::default(); LANES];
    for c in a.chunks_exact(LANES) {
        for l in 0..LANES {
            acc[l] += c[l];
        }
    }
    acc.iter().fold(0.0, |s, v| s + v.to64())
}

/// `Σ a·b` the same way.
#[inline(always)]
fn dot_lanes<T: Real>(a: &[T], b: &[T]) -> f64 {
    let mut acc = [T::default(); LANES];
    for (ca, cb) in a.chunks_exact(LANES).zip(b.chunks_exact(LANES)) {
        for l in 0..LANES {
            acc[l] += ca[l] * cb[l];
        }
    }
    acc.iter().fold(0.0, |s, v| s + v.to64())
}

impl<'a> Problem<'a> {
    /// The problem of a pair set; `exclude` per frame marks pixels left out of the loss where they
/// are view 2 (dynamic: view 2's points are at view 1's time).
    pub fn new(pairs: &'a PairSet, exclude: Option<&[Mask]>) -> Self {
        let sizes: Vec<(usize, usize)> = pairs.frames.iter().map(|f| (f.width, f.height)).collect();
        let layout = Layout::new(sizes.clone(), pairs.pairs.len());
        let area = |n: usize| (sizes[n].0 * sizes[n].1) as f64;
        let area_i: f64 = pairs.pairs.iter().map(|p| area(p.i)).sum();
        let area_j: f64 = pairs.pairs.iter().map(|p| area(p.j)).sum();
        let mut sides = Vec::with_capacity(2 * pairs.pairs.len());
        let mut incident = vec![Vec::new(); sizes.len()];
        for p in &pairs.pairs {
            // A dynamic pixel's view-1 point is where it is at its own frame's time: only the
            // view-2 sides, at view 1's time, leave it out.
            for (view2, image, pts, conf, total) in [(false, p.i, &p.points.pts1, &p.points.conf1, area_i), (true, p.j, &p.points.pts2, &p.points.conf2, area_j)] {
                let ex = exclude.filter(|_| view2).map(|m| &m[image].data);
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
                let points = if pts.data.iter().all(|p| p.iter().all(|v| v.is_finite())) {
                    std::borrow::Cow::Borrowed(&pts.data[..])
                } else {
                    std::borrow::Cow::Owned(pts.data.iter().map(|p| if p.iter().all(|v| v.is_finite()) { *p } else { [0.0; 3] }).collect())
                };
                incident[image].push(sides.len());
                sides.push(SideData { points, weights });
            }
        }
        Self { layout, sides, incident, exact: false }
    }

    /// The loss at `params`; with `grad` (the layout's length) also its gradient, overwritten.
    pub fn evaluate(&self, params: &Params, grad: Option<&mut [f64]>) -> f64 {
        let layout = &self.layout;
        let cams: Vec<Camera> = (0..layout.n_images()).map(|n| params.camera(n)).collect();
        let edges = params.edges();
        // Per side: s·R (row-major) and s·t.
        let side_tf: Vec<[f64; 12]> = (0..self.sides.len())
            .map(|s| {
                let e = &edges[s / 2];
                let (m, t) = (e.rotation * e.scale, e.translation());
                [m[(0, 0)], m[(0, 1)], m[(0, 2)], m[(1, 0)], m[(1, 1)], m[(1, 2)], m[(2, 0)], m[(2, 1)], m[(2, 2)], t.x, t.y, t.z]
            })
            .collect();
        let want_grad = grad.is_some();
        let offset0 = layout.depth_start.first().copied().unwrap_or(layout.len);
        let mut depth_grad = vec![0f64; if want_grad { layout.len - offset0 } else { 0 }];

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
            .map(|(n, start, out)| {
                let end = start + BLOCK.min(layout.depth(n).len() - start);
                let ld = &params.log_depth(n)[start..end];
                if self.exact {
                    self.task::<f64>(&cams[n], &side_tf, n, start, ld, want_grad, out)
                } else {
                    self.task_f32(&cams[n], &side_tf, n, start, ld, want_grad, out)
                }
            })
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
                grad[b + field::TRANS + k] = img_g[n][k] * expm1_slope(v[field::TRANS + k]);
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
                grad[b + field::TRANS + k] = -tf.scale * g[k] * expm1_slope(v[field::TRANS + k]);
            }
            h[e] = -tf.scale * (tf.rotation.component_mul(&gx).sum() + tf.raw_translation.dot(&g));
        }
        let mean_h = if params.norm_scale && !h.is_empty() { h.iter().sum::<f64>() / h.len() as f64 } else { 0.0 };
        for (e, he) in h.iter().enumerate() {
            grad[layout.edge(e) + field::SCALE] = he - mean_h;
        }
        loss
    }

    /// [`Self::task`] in f32, compiled for AVX2 when the CPU has it.
    #[allow(clippy::too_many_arguments)]
    fn task_f32(&self, cam: &Camera, side_tf: &[[f64; 12]], n: usize, start: usize, log_depth: &[f64], want_grad: bool, out: &mut [f64]) -> TaskSums {
        #[cfg(target_arch = "x86_64")]
        {
            #[target_feature(enable = "avx2,fma")]
            #[allow(clippy::too_many_arguments)]
            unsafe fn avx2(p: &Problem<'_>, cam: &Camera, side_tf: &[[f64; 12]], n: usize, start: usize, ld: &[f64], g: bool, out: &mut [f64]) -> TaskSums {
                p.task::<f32>(cam, side_tf, n, start, ld, g, out)
            }
            if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                // SAFETY: the features were detected at run time.
                return unsafe { avx2(self, cam, side_tf, n, start, log_depth, want_grad, out) };
            }
        }
        self.task::<f32>(cam, side_tf, n, start, log_depth, want_grad, out)
    }

    /// One block of image n's pixels, `start..start + log_depth.len()`.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn task<T: Real>(&self, cam: &Camera, side_tf: &[[f64; 12]], n: usize, start: usize, log_depth: &[f64], want_grad: bool, depth_grad: &mut [f64]) -> TaskSums {
        let len = log_depth.len();
        // Padded to whole lane groups; the padding has weight 0.
        let padded = len.div_ceil(LANES) * LANES;
        let (w, _) = self.layout.sizes[n];
        let inc = &self.incident[n];
        let mut sums = TaskSums { image: n, loss: 0.0, g: Vector3::zeros(), gc: Matrix3::zeros(), sides: vec![SideSums::default(); inc.len()] };
        let r = &cam.rotation;
        let rt = [r[(0, 0)], r[(0, 1)], r[(0, 2)], r[(1, 0)], r[(1, 1)], r[(1, 2)], r[(2, 0)], r[(2, 1)], r[(2, 2)]].map(T::of);
        let t = [cam.translation.x, cam.translation.y, cam.translation.z].map(T::of);
        // Camera and world points of the block (structure of arrays).
        let mut c = [vec![T::default(); padded], vec![T::default(); padded], vec![T::default(); padded]];
        let mut wp = [vec![T::default(); padded], vec![T::default(); padded], vec![T::default(); padded]];
        let inv_f = 1.0 / cam.focal;
        for (k, &ld) in log_depth.iter().enumerate() {
            let p = start + k;
            let (u, v) = ((p % w) as f64, (p / w) as f64);
            let d = ld.exp();
            let cc = [T::of(d * (u - cam.pp[0]) * inv_f), T::of(d * (v - cam.pp[1]) * inv_f), T::of(d)];
            for a in 0..3 {
                c[a][k] = cc[a];
                wp[a][k] = rt[3 * a] * cc[0] + rt[3 * a + 1] * cc[1] + rt[3 * a + 2] * cc[2] + t[a];
            }
        }
        let mut gsum = [vec![T::default(); padded], vec![T::default(); padded], vec![T::default(); padded]];
        let mut x = [vec![T::default(); padded], vec![T::default(); padded], vec![T::default(); padded]];
        let mut wt = vec![T::default(); padded];
        let mut lw = vec![T::default(); padded];
        let mut g = [vec![T::default(); padded], vec![T::default(); padded], vec![T::default(); padded]];
        for (slot, &s) in inc.iter().enumerate() {
            let side = &self.sides[s];
            let pts = &side.points[start..start + len];
            let ws = &side.weights[start..start + len];
            // Points left out (weight 0) were made finite in `new`, so no NaN spreads from them.
            let [x0, x1, x2] = &mut x;
            for (k, p) in pts.iter().enumerate() {
                x0[k] = T::of32(p[0]);
                x1[k] = T::of32(p[1]);
                x2[k] = T::of32(p[2]);
            }
            for (w, &v) in wt.iter_mut().zip(ws) {
                *w = T::of32(v);
            }
            let m = side_tf[s].map(T::of);
            // Per pixel: g = w r/‖r‖ (0 at r = 0: r is 0 there, and the divisor stays finite)
            // and w‖r‖; plain loops over arrays, which LLVM vectorises.
            let tiny = T::of(1e-30);
            for k in 0..padded {
                let (xx, xy, xz) = (x[0][k], x[1][k], x[2][k]);
                let rx = wp[0][k] - (m[0] * xx + m[1] * xy + m[2] * xz + m[9]);
                let ry = wp[1][k] - (m[3] * xx + m[4] * xy + m[5] * xz + m[10]);
                let rz = wp[2][k] - (m[6] * xx + m[7] * xy + m[8] * xz + m[11]);
                let norm = (rx * rx + ry * ry + rz * rz).sqrt();
                let q = wt[k] / norm.max(tiny);
                lw[k] = wt[k] * norm;
                g[0][k] = q * rx;
                g[1][k] = q * ry;
                g[2][k] = q * rz;
            }
            for (gs, ga) in gsum.iter_mut().zip(&g) {
                for (acc, v) in gs.iter_mut().zip(ga) {
                    *acc += *v;
                }
            }
            sums.loss += sum_lanes(&lw);
            if want_grad {
                let acc = &mut sums.sides[slot];
                for (a, ga) in g.iter().enumerate() {
                    acc.g[a] = sum_lanes(ga);
                    for (b, xb) in x.iter().enumerate() {
                        acc.gx[(a, b)] = dot_lanes(ga, xb);
                    }
                }
            }
        }
        if want_grad {
            // ∂L/∂ln d = (Rᵀ G)·c; per image Σ G and Σ G cᵀ.
            for k in 0..len {
                let g = [gsum[0][k], gsum[1][k], gsum[2][k]];
                let mut d = T::default();
                for b in 0..3 {
                    // (Rᵀ G)_b = Σ_a R_ab G_a
                    d += (rt[b] * g[0] + rt[3 + b] * g[1] + rt[6 + b] * g[2]) * c[b][k];
                }
                depth_grad[k] = d.to64();
            }
            for (a, ga) in gsum.iter().enumerate() {
                sums.g[a] = sum_lanes(ga);
                for (b, cb) in c.iter().enumerate() {
                    sums.gc[(a, b)] = dot_lanes(ga, cb);
                }
            }
        }
        sums
    }
}

/// The slope of `signed_expm1` as torch differentiates `sign(x)·expm1(|x|)`: `e^|x|`, but 0 at
/// exactly 0 (`sign(0) = 0`). So a translation coordinate that is exactly 0 never moves — the
/// camera of the first spanning-tree edge stays at the world origin, which pins the world frame.
fn expm1_slope(x: f64) -> f64 {
    if x == 0.0 { 0.0 } else { x.abs().exp() }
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
