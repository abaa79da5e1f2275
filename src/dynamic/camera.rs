//! Cameras: pinhole intrinsics, focal estimation from a pointmap (upstream Weiszfeld), and
//! relative pose by PnP-RANSAC (our own EPnP minimal solver + Levenberg–Marquardt refinement).
//!
//! Conventions (see also the module root): pixel `(x, y)` has its centre at integer `(x, y)`;
//! a camera looks down +z, `x` right, `y` down; `project(X) = (fx X/Z + cx, fy Y/Z + cy)`.
//! Poses are `Isometry3<f64>` mapping one frame's coordinates to another's; [`pnp_ransac`]
//! returns the **world → camera** transform of the camera whose pixels were given.
//!
//! PnP follows upstream PairViewer's call of `cv2.solvePnPRansac(..., iterationsCount=100,
//! reprojectionError=5, flags=SOLVEPNP_SQPNP)`: RANSAC over 5-point samples solved by EPnP
//! (OpenCV's kernel for this flag), a point is an inlier when its reprojection error is at most
//! the threshold, the iteration count shrinks adaptively at 0.99 confidence, and the best model's
//! inliers are refitted. Where OpenCV refits with SQPnP (minimising an object-space error) we run
//! EPnP on all inliers and then minimise the reprojection error with Levenberg–Marquardt; the
//! reported inliers are those of the refined pose.

use nalgebra::{DMatrix, DVector, Isometry3, Matrix3, Matrix4, Matrix6, Point3, Rotation3, Translation3, UnitQuaternion, Vector2, Vector3, Vector6};

use super::map::{PointMap, is_finite3};

/// Pinhole intrinsics in pixels.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl Intrinsics {
    /// Upstream's camera for a `width × height` view: one focal, principal point `(W/2, H/2)`.
    pub fn upstream(focal: f64, width: usize, height: usize) -> Self {
        Self { fx: focal, fy: focal, cx: width as f64 / 2.0, cy: height as f64 / 2.0 }
    }

    pub fn from_matrix(k: &Matrix3<f64>) -> Self {
        Self { fx: k[(0, 0)], fy: k[(1, 1)], cx: k[(0, 2)], cy: k[(1, 2)] }
    }

    pub fn matrix(&self) -> Matrix3<f64> {
        Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }

    /// Pixel of a camera-frame point; `None` behind or on the camera plane.
    pub fn project(&self, p: &Vector3<f64>) -> Option<Vector2<f64>> {
        (p.z > 0.0).then(|| Vector2::new(self.fx * p.x / p.z + self.cx, self.fy * p.y / p.z + self.cy))
    }

    /// The camera-frame point at depth `z` (camera z, not ray length) through pixel `(x, y)`.
    pub fn unproject(&self, x: f64, y: f64, z: f64) -> Vector3<f64> {
        Vector3::new((x - self.cx) / self.fx * z, (y - self.cy) / self.fy * z, z)
    }
}

/// The focal (pixels) of a view from its pointmap in its own frame, as upstream
/// `estimate_focal_knowing_depth(focal_mode='weiszfeld')` with PairViewer's defaults (no clipping):
/// `u = x - W/2, v = y - H/2` at integer pixel indices, `a = (X/Z, Y/Z)` with non-finite values set
/// to 0, `f = mean(a·(u,v)) / mean(a·a)`, then 10 re-weighted steps with `w = 1/max(‖(u,v) - f a‖, 1e-8)`.
/// Accumulated in f64 (upstream: f32). `None` when no pixel has a usable point.
pub fn focal_weiszfeld(points: &PointMap) -> Option<f64> {
    let (w, h) = (points.width, points.height);
    let (pp_x, pp_y) = (w as f64 / 2.0, h as f64 / 2.0);
    // Pixels whose a is (0, 0) add nothing to either mean; upstream's means divide both sums by
    // the same H·W, so skipping them leaves every ratio unchanged.
    let mut samples = Vec::with_capacity(points.len());
    for (i, p) in points.data.iter().enumerate() {
        let (x, y) = points.coords(i);
        let z = p[2] as f64;
        let fin = |v: f64| if v.is_finite() { v } else { 0.0 };
        let a = (fin(p[0] as f64 / z), fin(p[1] as f64 / z));
        if a != (0.0, 0.0) {
            samples.push((x as f64 - pp_x, y as f64 - pp_y, a.0, a.1));
        }
    }
    if samples.is_empty() {
        return None;
    }
    let dot_px = |s: &(f64, f64, f64, f64)| s.2 * s.0 + s.3 * s.1;
    let dot_aa = |s: &(f64, f64, f64, f64)| s.2 * s.2 + s.3 * s.3;
    let (num, den) = samples.iter().fold((0.0, 0.0), |(n, d), s| (n + dot_px(s), d + dot_aa(s)));
    let mut focal = num / den;
    for _ in 0..10 {
        let (mut n, mut d) = (0.0, 0.0);
        for s in &samples {
            let dis = ((s.0 - focal * s.2).powi(2) + (s.1 - focal * s.3).powi(2)).sqrt();
            let wgt = 1.0 / dis.max(1e-8);
            n += wgt * dot_px(s);
            d += wgt * dot_aa(s);
        }
        focal = n / d;
    }
    focal.is_finite().then_some(focal)
}

/// PnP-RANSAC settings; the defaults are upstream PairViewer's.
#[derive(Clone, Copy, Debug)]
pub struct PnpParams {
    /// Maximum RANSAC iterations.
    pub iterations: usize,
    /// Inlier threshold on the reprojection error, pixels.
    pub reprojection_error: f64,
    /// Confidence of the adaptive iteration count.
    pub confidence: f64,
    /// Seed of the sampler (the result is deterministic for a given seed).
    pub seed: u64,
}

impl Default for PnpParams {
    fn default() -> Self {
        Self { iterations: 100, reprojection_error: 5.0, confidence: 0.99, seed: 0x5eed }
    }
}

/// A solved pose and its support.
#[derive(Clone, Debug)]
pub struct PnpResult {
    /// World → camera.
    pub world_to_cam: Isometry3<f64>,
    /// Per input correspondence: reprojection error of the refined pose ≤ threshold.
    pub inliers: Vec<bool>,
    pub num_inliers: usize,
}

/// Minimal sample size of the RANSAC kernel (OpenCV's for EPnP).
const SAMPLE: usize = 5;

/// The world → camera pose of a camera with intrinsics `k` seeing `world[i]` at `pixels[i]`.
/// `None` with fewer than 5 correspondences or when no sample gives a model with 5 inliers.
pub fn pnp_ransac(world: &[Vector3<f64>], pixels: &[Vector2<f64>], k: &Intrinsics, params: &PnpParams) -> Option<PnpResult> {
    let n = world.len().min(pixels.len());
    if n < SAMPLE {
        return None;
    }
    let thr_sq = params.reprojection_error * params.reprojection_error;
    let mut rng = SplitMix64(params.seed);
    let mut best: Option<(Isometry3<f64>, usize)> = None;
    let mut max_iters = params.iterations;
    let mut iter = 0;
    let mut sample_w = [Vector3::zeros(); SAMPLE];
    let mut sample_p = [Vector2::zeros(); SAMPLE];
    while iter < max_iters {
        iter += 1;
        let idx = rng.distinct::<SAMPLE>(n);
        for (s, &i) in idx.iter().enumerate() {
            sample_w[s] = world[i];
            sample_p[s] = pixels[i];
        }
        let Some(pose) = epnp(&sample_w, &sample_p, k) else { continue };
        let count = count_inliers(world, pixels, k, &pose, thr_sq);
        if best.as_ref().is_none_or(|b| count > b.1) {
            best = Some((pose, count));
            max_iters = update_iterations(params.confidence, 1.0 - count as f64 / n as f64, max_iters);
        }
    }
    // A model supported by fewer points than its own sample explains nothing (OpenCV fails too).
    let (pose, _) = best.filter(|b| b.1 >= SAMPLE)?;
    let inl: Vec<usize> = (0..n).filter(|&i| reprojection_sq(&world[i], &pixels[i], k, &pose) <= thr_sq).collect();
    let inl_w: Vec<_> = inl.iter().map(|&i| world[i]).collect();
    let inl_p: Vec<_> = inl.iter().map(|&i| pixels[i]).collect();
    let mut start = pose;
    if let Some(all) = epnp(&inl_w, &inl_p, k)
        && sum_reprojection_sq(&inl_w, &inl_p, k, &all) < sum_reprojection_sq(&inl_w, &inl_p, k, &pose)
    {
        start = all;
    }
    let refined = refine_pose(&inl_w, &inl_p, k, &start, 30);
    let inliers: Vec<bool> = (0..n).map(|i| reprojection_sq(&world[i], &pixels[i], k, &refined) <= thr_sq).collect();
    let num_inliers = inliers.iter().filter(|&&b| b).count();
    Some(PnpResult { world_to_cam: refined, inliers, num_inliers })
}

/// Most rounds of [`tighten_pose`].
pub const TIGHTEN_ROUNDS: usize = 10;

/// `result` refined by least trimmed squares: up to [`TIGHTEN_ROUNDS`] times, the pose is refined
/// on the half of all correspondences that it reprojects best (FAST-LTS's C-steps, each of which
/// lowers the sum over the best half), then the inliers are re-counted at `threshold` pixels.
/// RANSAC's maximum-count criterion at upstream's 5 px prefers a compromise when a mover of a few
/// pixels covers a fifth of the view: on exact predictions it turned the pose by 1.7° to keep the
/// mover's points within 5 px. The best-reprojected half is the static scene wherever it is the
/// majority, and C-steps walk from the compromise to it.
pub fn tighten_pose(world: &[Vector3<f64>], pixels: &[Vector2<f64>], k: &Intrinsics, result: &PnpResult, threshold: f64) -> PnpResult {
    let n = world.len().min(pixels.len());
    let half = n / 2;
    let mut pose = result.world_to_cam;
    let mut kept: Vec<usize> = Vec::new();
    if half >= SAMPLE {
        for _ in 0..TIGHTEN_ROUNDS {
            let errors: Vec<f64> = (0..n).map(|i| reprojection_sq(&world[i], &pixels[i], k, &pose)).collect();
            let mut order: Vec<usize> = (0..n).collect();
            order.select_nth_unstable_by(half, |&a, &b| errors[a].total_cmp(&errors[b]));
            let mut best: Vec<usize> = order[..half].to_vec();
            best.sort_unstable();
            if best == kept {
                break;
            }
            let w: Vec<_> = best.iter().map(|&i| world[i]).collect();
            let p: Vec<_> = best.iter().map(|&i| pixels[i]).collect();
            pose = refine_pose(&w, &p, k, &pose, 30);
            kept = best;
        }
    }
    let thr_sq = threshold * threshold;
    let inliers: Vec<bool> = (0..n).map(|i| reprojection_sq(&world[i], &pixels[i], k, &pose) <= thr_sq).collect();
    let num_inliers = inliers.iter().filter(|&&b| b).count();
    PnpResult { world_to_cam: pose, inliers, num_inliers }
}

/// OpenCV's `RANSACUpdateNumIters`: iterations needed to draw one all-inlier sample with
/// probability `confidence` given the outlier ratio, never more than `max_iters`.
fn update_iterations(confidence: f64, outlier_ratio: f64, max_iters: usize) -> usize {
    let num = (1.0 - confidence).max(f64::MIN_POSITIVE);
    let denom = 1.0 - (1.0 - outlier_ratio.clamp(0.0, 1.0)).powi(SAMPLE as i32);
    if denom < f64::MIN_POSITIVE {
        return 0;
    }
    let (num, denom) = (num.ln(), denom.ln());
    if denom >= 0.0 || -num >= max_iters as f64 * -denom { max_iters } else { (num / denom).round() as usize }
}

/// Squared reprojection error; infinite for points behind the camera.
pub fn reprojection_sq(w: &Vector3<f64>, p: &Vector2<f64>, k: &Intrinsics, pose: &Isometry3<f64>) -> f64 {
    let c = pose.transform_point(&Point3::from(*w)).coords;
    k.project(&c).map_or(f64::INFINITY, |q| (q - p).norm_squared())
}

fn count_inliers(world: &[Vector3<f64>], pixels: &[Vector2<f64>], k: &Intrinsics, pose: &Isometry3<f64>, thr_sq: f64) -> usize {
    world.iter().zip(pixels).filter(|(w, p)| reprojection_sq(w, p, k, pose) <= thr_sq).count()
}

fn sum_reprojection_sq(world: &[Vector3<f64>], pixels: &[Vector2<f64>], k: &Intrinsics, pose: &Isometry3<f64>) -> f64 {
    world.iter().zip(pixels).map(|(w, p)| reprojection_sq(w, p, k, pose)).sum()
}

/// EPnP (Lepetit, Moreno-Noguer, Fua 2009) on `n ≥ 4` correspondences: the points are written in
/// barycentric coordinates of control points (centroid + principal axes: 4 in general, 3 when the
/// points are coplanar); the camera-frame control points lie in the span of the smallest
/// eigenvectors of MᵀM, their weights come from the control-point distances (the 1-, 2- and, in
/// general position, 3-vector approximations, each refined by Gauss–Newton), and each
/// candidate's rigid transform is the Procrustes fit of world to camera points. Returns the
/// candidate with the least reprojection error.
pub fn epnp(world: &[Vector3<f64>], pixels: &[Vector2<f64>], k: &Intrinsics) -> Option<Isometry3<f64>> {
    let n = world.len();
    if n < 4 || pixels.len() != n {
        return None;
    }
    let c0 = world.iter().sum::<Vector3<f64>>() / n as f64;
    let mut cov = Matrix3::zeros();
    for w in world {
        let d = w - c0;
        cov += d * d.transpose();
    }
    let eig = cov.symmetric_eigen();
    let mut axes: Vec<(f64, Vector3<f64>)> =
        (0..3).map(|j| (eig.eigenvalues[j].max(0.0), eig.eigenvectors.column(j).into_owned())).collect();
    axes.sort_by(|a, b| b.0.total_cmp(&a.0));
    if axes[1].0.is_nan() || axes[1].0 <= 1e-18 * (1.0 + axes[0].0) {
        return None; // collinear
    }
    // Coplanar (to 1e-5 of the variance): the normal axis carries only rounding noise.
    let planar = axes[2].0 <= 1e-5 * axes[0].0;
    let ncp = if planar { 3 } else { 4 };
    let scales: Vec<f64> = axes.iter().map(|a| (a.0 / n as f64).sqrt()).collect();
    let mut ctrl = vec![c0; ncp];
    for j in 1..ncp {
        ctrl[j] = c0 + axes[j - 1].1 * scales[j - 1];
    }
    let alphas: Vec<[f64; 4]> = world
        .iter()
        .map(|w| {
            let d = w - c0;
            let mut a = [0f64; 4];
            for j in 1..ncp {
                a[j] = axes[j - 1].1.dot(&d) / scales[j - 1];
            }
            a[0] = 1.0 - a[1..].iter().sum::<f64>();
            a
        })
        .collect();

    let dim = 3 * ncp;
    let mut mtm = DMatrix::<f64>::zeros(dim, dim);
    let mut row_u = vec![0f64; dim];
    let mut row_v = vec![0f64; dim];
    for (a, p) in alphas.iter().zip(pixels) {
        for j in 0..ncp {
            row_u[3 * j] = a[j] * k.fx;
            row_u[3 * j + 2] = a[j] * (k.cx - p.x);
            row_v[3 * j + 1] = a[j] * k.fy;
            row_v[3 * j + 2] = a[j] * (k.cy - p.y);
        }
        for r in 0..dim {
            for c in r..dim {
                mtm[(r, c)] += row_u[r] * row_u[c] + row_v[r] * row_v[c];
            }
        }
    }
    for r in 0..dim {
        for c in 0..r {
            mtm[(r, c)] = mtm[(c, r)];
        }
    }
    let eig = mtm.symmetric_eigen();
    let mut order: Vec<usize> = (0..dim).collect();
    order.sort_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]));
    // v[kk] = the kk-th smallest eigenvector as control points.
    let nv = ncp;
    let v: Vec<Vec<Vector3<f64>>> = order[..nv]
        .iter()
        .map(|&c| {
            let col = eig.eigenvectors.column(c);
            (0..ncp).map(|j| Vector3::new(col[3 * j], col[3 * j + 1], col[3 * j + 2])).collect()
        })
        .collect();

    // Distance constraints L · b = rho over the products b = β_k β_l, k ≤ l, in PRODUCTS order.
    let products: Vec<(usize, usize)> = PRODUCTS.iter().copied().filter(|&(a, b)| a < nv && b < nv).collect();
    let pairs: Vec<(usize, usize)> = (0..ncp).flat_map(|a| (a + 1..ncp).map(move |b| (a, b))).collect();
    let mut l = DMatrix::<f64>::zeros(pairs.len(), products.len());
    let mut rho = DVector::<f64>::zeros(pairs.len());
    for (r, &(a, b)) in pairs.iter().enumerate() {
        let dv: Vec<Vector3<f64>> = (0..nv).map(|kk| v[kk][a] - v[kk][b]).collect();
        for (c, &(p, q)) in products.iter().enumerate() {
            l[(r, c)] = if p == q { dv[p].dot(&dv[p]) } else { 2.0 * dv[p].dot(&dv[q]) };
        }
        rho[r] = (ctrl[a] - ctrl[b]).norm_squared();
    }
    let col = |p: (usize, usize)| products.iter().position(|&q| q == p);
    let lstsq = |prods: &[(usize, usize)]| -> Option<Vec<f64>> {
        let cols: Vec<usize> = prods.iter().map(|&p| col(p)).collect::<Option<_>>()?;
        let sub = DMatrix::from_fn(pairs.len(), cols.len(), |r, c| l[(r, cols[c])]);
        let x = sub.svd(true, true).solve(&rho, 1e-12).ok()?;
        Some(x.iter().copied().collect())
    };
    let mut candidates: Vec<[f64; 4]> = Vec::new();
    let first: Vec<(usize, usize)> = (0..nv).map(|kk| (0, kk)).collect();
    if let Some(b) = lstsq(&first) {
        let b1 = b[0].abs().sqrt();
        if b1 > 0.0 {
            let s = if b[0] < 0.0 { -1.0 } else { 1.0 };
            let mut beta = [0f64; 4];
            beta[0] = b1;
            for kk in 1..nv {
                beta[kk] = s * b[kk] / b1;
            }
            candidates.push(beta);
        }
    }
    let two = |b: &[f64]| {
        let (mut b1, b2) = if b[0] < 0.0 {
            ((-b[0]).sqrt(), if b[2] < 0.0 { (-b[2]).sqrt() } else { 0.0 })
        } else {
            (b[0].sqrt(), if b[2] > 0.0 { b[2].sqrt() } else { 0.0 })
        };
        if b[1] < 0.0 {
            b1 = -b1;
        }
        (b1, b2)
    };
    if let Some(b) = lstsq(&[(0, 0), (0, 1), (1, 1)]) {
        let (b1, b2) = two(&b);
        candidates.push([b1, b2, 0.0, 0.0]);
    }
    if !planar && let Some(b) = lstsq(&[(0, 0), (0, 1), (1, 1), (0, 2), (1, 2)]) {
        let (b1, b2) = two(&b);
        let b3 = if b1 != 0.0 { b[3] / b1 } else { 0.0 };
        candidates.push([b1, b2, b3, 0.0]);
    }

    let mut best: Option<(Isometry3<f64>, f64)> = None;
    for betas in candidates {
        let betas = gauss_newton_betas(&l, &rho, &products, nv, betas);
        let cc: Vec<Vector3<f64>> = (0..ncp).map(|j| (0..nv).map(|kk| v[kk][j] * betas[kk]).sum()).collect();
        let mut cam: Vec<Vector3<f64>> = alphas.iter().map(|a| (0..ncp).map(|j| cc[j] * a[j]).sum()).collect();
        // The eigenvector basis has a sign ambiguity: the points must be in front of the camera.
        if cam.iter().map(|p| p.z).sum::<f64>() < 0.0 {
            cam.iter_mut().for_each(|p| *p = -*p);
        }
        let Some(pose) = procrustes(world, &cam) else { continue };
        let err = sum_reprojection_sq(world, pixels, k, &pose);
        if best.as_ref().is_none_or(|b| err < b.1) {
            best = Some((pose, err));
        }
    }
    best.map(|b| b.0)
}

/// The β products of EPnP's distance constraints, `(k, l)` = β_k β_l.
const PRODUCTS: [(usize, usize); 10] = [(0, 0), (0, 1), (1, 1), (0, 2), (1, 2), (2, 2), (0, 3), (1, 3), (2, 3), (3, 3)];

/// 5 Gauss–Newton steps on `Σ (rho - L·b(β))²` over the first `nv` betas.
fn gauss_newton_betas(l: &DMatrix<f64>, rho: &DVector<f64>, products: &[(usize, usize)], nv: usize, mut beta: [f64; 4]) -> [f64; 4] {
    for _ in 0..5 {
        let rows = l.nrows();
        let mut jac = DMatrix::<f64>::zeros(rows, nv);
        let mut res = DVector::<f64>::zeros(rows);
        for r in 0..rows {
            let mut val = 0.0;
            for (c, &(p, q)) in products.iter().enumerate() {
                val += l[(r, c)] * beta[p] * beta[q];
                // ∂(β_p β_q)/∂β_p = β_q and ∂/∂β_q = β_p (2 β_p when p = q).
                jac[(r, p)] += l[(r, c)] * beta[q];
                jac[(r, q)] += l[(r, c)] * beta[p];
            }
            res[r] = rho[r] - val;
        }
        let Ok(delta) = jac.svd(true, true).solve(&res, 1e-12) else { break };
        for kk in 0..nv {
            beta[kk] += delta[kk];
        }
    }
    beta
}

/// The rigid transform `T` minimising `Σ ‖T·world_i - cam_i‖²` (Kabsch, no scale).
pub fn procrustes(world: &[Vector3<f64>], cam: &[Vector3<f64>]) -> Option<Isometry3<f64>> {
    let n = world.len();
    if n < 3 || cam.len() != n {
        return None;
    }
    let cw = world.iter().sum::<Vector3<f64>>() / n as f64;
    let cc = cam.iter().sum::<Vector3<f64>>() / n as f64;
    let mut h = Matrix3::zeros();
    for (w, c) in world.iter().zip(cam) {
        h += (c - cc) * (w - cw).transpose();
    }
    let svd = h.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let d = (u * vt).determinant().signum();
    let r = u * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * vt;
    let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    let t = cc - rot * cw;
    let iso = Isometry3::from_parts(Translation3::from(t), rot);
    iso.translation.vector.iter().all(|v| v.is_finite()).then_some(iso)
}

/// Levenberg–Marquardt on the summed squared reprojection error, pose update
/// `R ← exp([ω]×) R, t ← t + δ` per step. Returns the start pose when nothing improves it.
pub fn refine_pose(
    world: &[Vector3<f64>],
    pixels: &[Vector2<f64>],
    k: &Intrinsics,
    start: &Isometry3<f64>,
    max_iters: usize,
) -> Isometry3<f64> {
    let mut pose = *start;
    let mut cost = sum_reprojection_sq(world, pixels, k, &pose);
    if !cost.is_finite() || world.len() < 3 {
        return pose;
    }
    let mut lambda = 1e-3;
    for _ in 0..max_iters {
        let mut jtj = Matrix6::<f64>::zeros();
        let mut jtr = Vector6::<f64>::zeros();
        for (w, p) in world.iter().zip(pixels) {
            let rw = pose.rotation * w;
            let c = rw + pose.translation.vector;
            if c.z <= 0.0 {
                continue;
            }
            let (iz, iz2) = (1.0 / c.z, 1.0 / (c.z * c.z));
            let r = Vector2::new(k.fx * c.x * iz + k.cx - p.x, k.fy * c.y * iz + k.cy - p.y);
            // ∂(u, v)/∂c, then ∂c/∂ω = -[R w]×, ∂c/∂t = I.
            let du = Vector3::new(k.fx * iz, 0.0, -k.fx * c.x * iz2);
            let dv = Vector3::new(0.0, k.fy * iz, -k.fy * c.y * iz2);
            let ju_w = rw.cross(&du);
            let jv_w = rw.cross(&dv);
            let ju = Vector6::new(ju_w.x, ju_w.y, ju_w.z, du.x, du.y, du.z);
            let jv = Vector6::new(jv_w.x, jv_w.y, jv_w.z, dv.x, dv.y, dv.z);
            jtj += ju * ju.transpose() + jv * jv.transpose();
            jtr += ju * r.x + jv * r.y;
        }
        let mut improved = false;
        for _ in 0..8 {
            let mut a = jtj;
            for d in 0..6 {
                a[(d, d)] += lambda * jtj[(d, d)].max(1e-12);
            }
            let Some(delta) = a.cholesky().map(|c| c.solve(&(-jtr))) else {
                lambda *= 10.0;
                continue;
            };
            let rot = UnitQuaternion::from_scaled_axis(Vector3::new(delta[0], delta[1], delta[2]));
            let cand = Isometry3::from_parts(
                Translation3::from(pose.translation.vector + Vector3::new(delta[3], delta[4], delta[5])),
                rot * pose.rotation,
            );
            let c = sum_reprojection_sq(world, pixels, k, &cand);
            if c < cost {
                let done = cost - c <= 1e-12 * cost.max(1e-300);
                pose = cand;
                cost = c;
                lambda = (lambda * 0.1).max(1e-12);
                improved = !done;
                break;
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
    pose
}

/// Angle of the rotation `a⁻¹ b`, degrees.
pub fn rotation_error_deg(a: &Isometry3<f64>, b: &Isometry3<f64>) -> f64 {
    a.rotation.angle_to(&b.rotation).to_degrees()
}

/// Angle between two translation vectors, degrees (0 when either is zero).
pub fn translation_direction_error_deg(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    let (na, nb) = (a.norm(), b.norm());
    if na == 0.0 || nb == 0.0 {
        return 0.0;
    }
    (a.dot(b) / (na * nb)).clamp(-1.0, 1.0).acos().to_degrees()
}

/// A pose as the 4×4 homogeneous matrix, rows first (for JSON).
pub fn matrix_rows(pose: &Isometry3<f64>) -> [[f64; 4]; 4] {
    let m: Matrix4<f64> = pose.to_homogeneous();
    std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)]))
}

/// The rigid part of a 3×4 `[R | t]` (rotation re-orthonormalised). `None` when not finite.
pub fn isometry_from_rt(r: &Matrix3<f64>, t: &Vector3<f64>) -> Option<Isometry3<f64>> {
    if !r.iter().chain(t.iter()).all(|v| v.is_finite()) {
        return None;
    }
    let rot = UnitQuaternion::from_matrix(r);
    Some(Isometry3::from_parts(Translation3::from(*t), rot))
}

/// World points and pixels of a pointmap's finite points where `keep` holds, for PnP.
pub fn correspondences(points: &PointMap, keep: Option<&[bool]>) -> (Vec<Vector3<f64>>, Vec<Vector2<f64>>, Vec<usize>) {
    let mut w = Vec::new();
    let mut p = Vec::new();
    let mut idx = Vec::new();
    for (i, pt) in points.data.iter().enumerate() {
        if keep.is_some_and(|k| !k[i]) || !is_finite3(pt) {
            continue;
        }
        let (x, y) = points.coords(i);
        w.push(Vector3::new(pt[0] as f64, pt[1] as f64, pt[2] as f64));
        p.push(Vector2::new(x as f64, y as f64));
        idx.push(i);
    }
    (w, p, idx)
}

/// A small deterministic generator (SplitMix64) for RANSAC samples (and `scene::synthetic`).
pub(crate) struct SplitMix64(pub(crate) u64);

impl SplitMix64 {
    pub(crate) fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    fn below(&mut self, n: usize) -> usize {
        ((self.next() >> 11) as f64 / (1u64 << 53) as f64 * n as f64) as usize % n
    }

    /// `M` distinct indices below `n` (`n ≥ M`).
    fn distinct<const M: usize>(&mut self, n: usize) -> [usize; M] {
        let mut out = [0usize; M];
        let mut i = 0;
        while i < M {
            let c = self.below(n);
            if !out[..i].contains(&c) {
                out[i] = c;
                i += 1;
            }
        }
        out
    }
}
