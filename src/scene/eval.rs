//! A sequence measured the way the field does (MonST3R's evaluation, which later papers follow;
//! see `../shared/spec/EVALUATION.md`).
//!
//! **Poses** ([`pose_errors`]), as `evo` computes them with `align=True, correct_scale=True`:
//! the Sim(3) Umeyama fit of the predicted camera centres onto the true ones ([`umeyama_f64`],
//! evo's `umeyama_alignment`) is applied to the predicted poses (`t ↦ sR t + τ`, `R_i ↦ R R_i`), then
//! * ATE = RMSE over frames of `‖t_gt,i − t_est,i‖` (evo APE, translation part);
//! * RPE over consecutive frames (evo RPE, `delta=1` frame, `all_pairs=True`): with `Q` the truth
//!   and `P` the aligned prediction (camera → world), `E_i = (Q_i⁻¹ Q_{i+1})⁻¹ (P_i⁻¹ P_{i+1})`;
//!   RPE-t = RMSE of `‖trans(E_i)‖`, RPE-r = RMSE of `angle(rot(E_i))` in degrees.
//!
//! **Depth** ([`depth_metrics`]): predictions resized to the truth's size (bicubic, `a = −0.75`,
//! half-pixel centres, edges clamped: OpenCV's `INTER_CUBIC` and PyTorch's `bicubic`), valid
//! pixels `0 < gt < max_depth` (no cap when `None`), then **one** alignment over all valid pixels
//! of all frames of the sequence ([`DepthAlign`]), an optional clamp of the aligned prediction
//! (Sintel: 70), and over the valid pixels (of a region, when given: the alignment stays fitted on
//! all valid pixels, as upstream's `custom_mask`) `AbsRel = mean |d − g| / g`, `RMSE = √mean (d − g)²`,
//! `δ<1.25^k = mean [max(d/g, g/d) < 1.25^k]` with `d` clamped at 1e-5 first (upstream's
//! `depth_evaluation`). Means over sequences ([`mean_of`]): poses plain, depth weighted by valid pixels.

use nalgebra::{Isometry3, Translation3, Vector3};
use serde::Serialize;

use super::similarity::{Similarity, umeyama_f64};
use crate::dynamic::{Mask, ScalarMap};
use crate::error::{Error, Result};

/// Pose errors of one sequence and the alignment used.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct PoseErrors {
    pub ate: f64,
    pub rpe_t: f64,
    /// Degrees.
    pub rpe_r: f64,
    /// The Sim(3) fit's scale (truth units per prediction unit).
    pub sim3_scale: f64,
}

/// Predicted poses `est` and true poses `gt` (camera → world, frame for frame) → ATE and RPE.
pub fn pose_errors(est: &[Isometry3<f64>], gt: &[Isometry3<f64>]) -> Result<PoseErrors> {
    if est.len() != gt.len() {
        return Err(Error::invalid(format!("{} predicted poses for {} true ones", est.len(), gt.len())));
    }
    let centres = |p: &[Isometry3<f64>]| -> Vec<Vector3<f64>> { p.iter().map(|p| p.translation.vector).collect() };
    let sim = umeyama_f64(&centres(est), &centres(gt))
        .ok_or_else(|| Error::invalid(format!("the Sim(3) alignment needs at least 3 distinct camera centres on both sides ({} frames)", est.len())))?;
    let aligned: Vec<Isometry3<f64>> = est.iter().map(|p| align_pose(&sim, p)).collect();
    let rms = |v: &mut dyn Iterator<Item = f64>| {
        let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x * x, n + 1));
        (s / n.max(1) as f64).sqrt()
    };
    let ate = rms(&mut aligned.iter().zip(gt).map(|(p, q)| (p.translation.vector - q.translation.vector).norm()));
    let errors: Vec<Isometry3<f64>> = (1..gt.len()).map(|i| (gt[i - 1].inv_mul(&gt[i])).inv_mul(&aligned[i - 1].inv_mul(&aligned[i]))).collect();
    let rpe_t = rms(&mut errors.iter().map(|e| e.translation.vector.norm()));
    let rpe_r = rms(&mut errors.iter().map(|e| e.rotation.angle().to_degrees()));
    Ok(PoseErrors { ate, rpe_t, rpe_r, sim3_scale: sim.scale })
}

/// A camera → world pose moved by a similarity of the world (evo's `scale` then `transform`).
fn align_pose(sim: &Similarity, p: &Isometry3<f64>) -> Isometry3<f64> {
    Isometry3::from_parts(Translation3::from(sim.apply(&p.translation.vector)), sim.rotation * p.rotation)
}

/// How predicted depth is brought to the truth's scale, one fit per sequence.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum DepthAlign {
    /// `s = median(gt) / median(pred)` over the valid pixels (upstream's default).
    #[default]
    Median,
    /// L1 scale by iteratively reweighted least squares: from `s = mean(gt)/mean(pred)`, 10 times
    /// `w = 1/(|s·p − g| + 1e-8)`, `s = Σ w p g / Σ w p²`, then `s ≥ 1e-3` (upstream's `align_with_scale`).
    Scale,
    /// L1 scale and shift, `min Σ |s·p + t − g|`, by IRLS from `(median ratio, 0)` until it
    /// settles (at most 100 rounds). Upstream runs 1000 Adam steps of lr 1e-4 from the same start,
    /// which stops short of the minimum; ours is the minimum, so numbers can differ from theirs.
    ScaleShift,
    /// None: the prediction is metric.
    Metric,
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DepthOptions {
    pub align: DepthAlign,
    /// Valid ground truth is `0 < gt < max_depth` (`> 0` only when `None`).
    pub max_depth: Option<f32>,
    /// Clamp the aligned prediction at this (Sintel: 70).
    pub clamp_max: Option<f32>,
}

/// Depth metrics over one set of pixels.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct DepthMetrics {
    pub abs_rel: f64,
    pub delta_1: f64,
    pub delta_2: f64,
    pub delta_3: f64,
    pub rmse: f64,
    pub valid_pixels: usize,
}

/// A sequence's depth metrics: over all valid pixels, over the valid pixels of the dynamic
/// region (when masks were given), and the fit.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct SequenceDepth {
    pub all: DepthMetrics,
    pub dynamic: Option<DepthMetrics>,
    pub scale: f64,
    pub shift: f64,
}

/// Keys' bicubic weight (`a = −0.75`).
fn cubic(x: f64) -> f64 {
    const A: f64 = -0.75;
    let x = x.abs();
    if x <= 1.0 {
        ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A
    } else {
        0.0
    }
}

/// `map` resized to `w × h`, bicubic (see the module doc); the same size is returned as is.
pub fn resize_bicubic(map: &ScalarMap, w: usize, h: usize) -> ScalarMap {
    if (map.width, map.height) == (w, h) {
        return map.clone();
    }
    let taps = |out: usize, inp: usize| -> Vec<([usize; 4], [f64; 4])> {
        let scale = inp as f64 / out as f64;
        (0..out)
            .map(|o| {
                let src = (o as f64 + 0.5) * scale - 0.5;
                let base = src.floor();
                let f = src - base;
                let idx = |k: i64| (base as i64 + k).clamp(0, inp as i64 - 1) as usize;
                ([idx(-1), idx(0), idx(1), idx(2)], [cubic(f + 1.0), cubic(f), cubic(1.0 - f), cubic(2.0 - f)])
            })
            .collect()
    };
    let (tx, ty) = (taps(w, map.width), taps(h, map.height));
    ScalarMap::from_fn(w, h, |x, y| {
        let (xi, xw) = &tx[x];
        let (yi, yw) = &ty[y];
        let mut v = 0.0;
        for (r, wy) in yi.iter().zip(yw) {
            for (c, wx) in xi.iter().zip(xw) {
                v += wy * wx * *map.get(*c, *r) as f64;
            }
        }
        v as f32
    })
}

fn median(v: &mut [f64]) -> f64 {
    // torch.median: the lower of the two middle values for an even count.
    let k = (v.len() - 1) / 2;
    *v.select_nth_unstable_by(k, f64::total_cmp).1
}

/// `(s, t)` of the alignment over valid `(pred, gt)` pairs.
fn fit(align: DepthAlign, p: &[f64], g: &[f64]) -> (f64, f64) {
    match align {
        DepthAlign::Metric => (1.0, 0.0),
        DepthAlign::Median => (median(&mut g.to_vec()) / median(&mut p.to_vec()), 0.0),
        DepthAlign::Scale => {
            let mut s = g.iter().sum::<f64>() / p.iter().sum::<f64>();
            for _ in 0..10 {
                let (mut pg, mut pp) = (0.0, 0.0);
                for (&p, &g) in p.iter().zip(g) {
                    let w = 1.0 / ((s * p - g).abs() + 1e-8);
                    pg += w * p * g;
                    pp += w * p * p;
                }
                s = pg / pp;
            }
            (s.max(1e-3), 0.0)
        }
        DepthAlign::ScaleShift => {
            let (mut s, mut t) = (median(&mut g.to_vec()) / median(&mut p.to_vec()), 0.0);
            let cost = |s: f64, t: f64| p.iter().zip(g).map(|(&p, &g)| (s * p + t - g).abs()).sum::<f64>();
            let mut c = cost(s, t);
            for _ in 0..100 {
                // Weighted least squares of s·p + t ≈ g with w = 1/|r|.
                let (mut sw, mut swp, mut swg, mut swpp, mut swpg) = (0.0, 0.0, 0.0, 0.0, 0.0);
                for (&p, &g) in p.iter().zip(g) {
                    let w = 1.0 / ((s * p + t - g).abs() + 1e-8);
                    sw += w;
                    swp += w * p;
                    swg += w * g;
                    swpp += w * p * p;
                    swpg += w * p * g;
                }
                let det = sw * swpp - swp * swp;
                if det <= 0.0 {
                    break;
                }
                let (s2, t2) = ((sw * swpg - swp * swg) / det, (swpp * swg - swp * swpg) / det);
                let c2 = cost(s2, t2);
                if c2.is_nan() || c2 >= c {
                    break;
                }
                let settled = (c - c2) <= 1e-12 * c;
                (s, t, c) = (s2, t2, c2);
                if settled {
                    break;
                }
            }
            (s, t)
        }
    }
}

fn metrics(pairs: impl Iterator<Item = (f64, f64)>) -> DepthMetrics {
    let (mut n, mut rel, mut sq, mut d) = (0usize, 0.0, 0.0, [0usize; 3]);
    for (p, g) in pairs {
        n += 1;
        rel += (p - g).abs() / g;
        sq += (p - g) * (p - g);
        let pc = p.max(1e-5);
        let ratio = (pc / g).max(g / pc);
        for (k, c) in d.iter_mut().enumerate() {
            *c += (ratio < 1.25f64.powi(k as i32 + 1)) as usize;
        }
    }
    if n == 0 {
        return DepthMetrics::default();
    }
    let f = n as f64;
    DepthMetrics { abs_rel: rel / f, delta_1: d[0] as f64 / f, delta_2: d[1] as f64 / f, delta_3: d[2] as f64 / f, rmse: (sq / f).sqrt(), valid_pixels: n }
}

/// The depth metrics of a sequence (see the module doc): `pred[k]` at any size, `gt[k]` and
/// `region[k]` (the dynamic masks) at the truth's size.
pub fn depth_metrics(pred: &[ScalarMap], gt: &[ScalarMap], region: Option<&[Mask]>, opts: &DepthOptions) -> Result<SequenceDepth> {
    if pred.len() != gt.len() {
        return Err(Error::invalid(format!("{} predicted depth maps for {} true ones", pred.len(), gt.len())));
    }
    if let Some(r) = region {
        if r.len() != gt.len() {
            return Err(Error::invalid(format!("{} dynamic masks for {} depth maps", r.len(), gt.len())));
        }
        for (k, (m, g)) in r.iter().zip(gt).enumerate() {
            g.check_size(m, &format!("frame {k}: ground-truth depth vs dynamic mask"))?;
        }
    }
    // Valid pixels of all frames: (pred, gt, in region).
    let mut px: Vec<(f64, f64, bool)> = Vec::new();
    for (k, (p, g)) in pred.iter().zip(gt).enumerate() {
        let p = resize_bicubic(p, g.width, g.height);
        for (i, (&pv, &gv)) in p.data.iter().zip(&g.data).enumerate() {
            if gv > 0.0 && opts.max_depth.is_none_or(|m| gv < m) {
                px.push((pv as f64, gv as f64, region.is_some_and(|r| r[k].data[i])));
            }
        }
    }
    if px.iter().any(|q| !q.0.is_finite()) {
        return Err(Error::invalid("the predicted depth is not finite at a valid ground-truth pixel"));
    }
    let (p, g): (Vec<f64>, Vec<f64>) = px.iter().map(|q| (q.0, q.1)).unzip();
    let (scale, shift) = if px.is_empty() { (1.0, 0.0) } else { fit(opts.align, &p, &g) };
    let aligned = |&(p, g, r): &(f64, f64, bool)| {
        let d = scale * p + shift;
        (opts.clamp_max.map_or(d, |m| d.min(m as f64)), g, r)
    };
    let all = metrics(px.iter().map(aligned).map(|(d, g, _)| (d, g)));
    let dynamic = region.map(|_| metrics(px.iter().map(aligned).filter(|q| q.2).map(|(d, g, _)| (d, g))));
    Ok(SequenceDepth { all, dynamic, scale, shift })
}

/// Depth metrics of several sequences, each weighted by its valid pixels (upstream's
/// `np.average(…, weights=valid_pixels)`).
pub fn weighted_depth(seqs: &[DepthMetrics]) -> Option<DepthMetrics> {
    let n: usize = seqs.iter().map(|m| m.valid_pixels).sum();
    if n == 0 {
        return None;
    }
    let avg = |f: fn(&DepthMetrics) -> f64| seqs.iter().map(|m| f(m) * m.valid_pixels as f64).sum::<f64>() / n as f64;
    Some(DepthMetrics {
        abs_rel: avg(|m| m.abs_rel),
        delta_1: avg(|m| m.delta_1),
        delta_2: avg(|m| m.delta_2),
        delta_3: avg(|m| m.delta_3),
        rmse: avg(|m| m.rmse),
        valid_pixels: n,
    })
}

/// The plain mean of the pose errors over sequences (upstream's score).
pub fn mean_poses(seqs: &[PoseErrors]) -> Option<PoseErrors> {
    if seqs.is_empty() {
        return None;
    }
    let n = seqs.len() as f64;
    let avg = |f: fn(&PoseErrors) -> f64| seqs.iter().map(f).sum::<f64>() / n;
    Some(PoseErrors { ate: avg(|p| p.ate), rpe_t: avg(|p| p.rpe_t), rpe_r: avg(|p| p.rpe_r), sim3_scale: f64::NAN })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::UnitQuaternion;

    #[test]
    fn a_similar_copy_of_the_truth_has_no_error() {
        let gt: Vec<Isometry3<f64>> = (0..6)
            .map(|k| {
                let k = k as f64;
                Isometry3::from_parts(Translation3::new(k, 0.3 * k * k, -0.5 * k), UnitQuaternion::from_euler_angles(0.1 * k, -0.2, 0.05 * k))
            })
            .collect();
        let sim = Similarity { scale: 0.37, rotation: UnitQuaternion::from_euler_angles(0.4, 1.0, -2.0), translation: Vector3::new(3.0, -1.0, 2.0) };
        let est: Vec<_> = gt.iter().map(|p| align_pose(&sim, p)).collect();
        let e = pose_errors(&est, &gt).unwrap();
        assert!(e.ate < 1e-12 && e.rpe_t < 1e-12 && e.rpe_r < 1e-9, "{e:?}");
        assert!((e.sim3_scale - 1.0 / 0.37).abs() < 1e-12);
        let still = vec![gt[0]; 6];
        assert!(pose_errors(&still, &gt).unwrap_err().to_string().contains("3 distinct camera centres"));
    }

    #[test]
    fn depth_fits_recover_the_scale_and_shift() {
        let gt = ScalarMap::from_fn(8, 6, |x, y| 1.0 + 0.3 * x as f32 + 0.7 * y as f32);
        let pred = ScalarMap::from_fn(8, 6, |x, y| (*gt.get(x, y) - 0.5) / 2.0);
        let opts = |align| DepthOptions { align, max_depth: None, clamp_max: None };
        let r = depth_metrics(std::slice::from_ref(&pred), std::slice::from_ref(&gt), None, &opts(DepthAlign::ScaleShift)).unwrap();
        assert!((r.scale - 2.0).abs() < 1e-6 && (r.shift - 0.5).abs() < 1e-6, "{r:?}");
        assert!(r.all.abs_rel < 1e-6 && r.all.delta_1 == 1.0);
        let scaled = ScalarMap::from_fn(8, 6, |x, y| *gt.get(x, y) * 0.25);
        for align in [DepthAlign::Median, DepthAlign::Scale] {
            let r = depth_metrics(std::slice::from_ref(&scaled), std::slice::from_ref(&gt), None, &opts(align)).unwrap();
            assert!((r.scale - 4.0).abs() < 1e-6, "{align:?} {r:?}");
        }
    }

    #[test]
    fn l1_scale_shift_beats_its_neighbours() {
        // Depths with a few gross outliers: the L1 fit must be a minimum of Σ|s·p + t − g|.
        let mut seed = 11u64;
        let mut rnd = || {
            seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (seed >> 11) as f64 / (1u64 << 53) as f64
        };
        let p: Vec<f64> = (0..400).map(|_| 0.5 + 3.0 * rnd()).collect();
        let g: Vec<f64> = p.iter().enumerate().map(|(k, &p)| if k % 37 == 0 { 50.0 } else { 1.7 * p + 0.4 + 0.05 * (rnd() - 0.5) }).collect();
        let (s, t) = fit(DepthAlign::ScaleShift, &p, &g);
        let cost = |s: f64, t: f64| p.iter().zip(&g).map(|(&p, &g)| (s * p + t - g).abs()).sum::<f64>();
        let c = cost(s, t);
        for (ds, dt) in [(1e-4, 0.0), (-1e-4, 0.0), (0.0, 1e-4), (0.0, -1e-4), (1e-4, -2e-4), (-1e-4, 2e-4)] {
            assert!(cost(s + ds, t + dt) >= c - 1e-9, "({ds}, {dt}): {} < {c}", cost(s + ds, t + dt));
        }
        assert!((s - 1.7).abs() < 0.01 && (t - 0.4).abs() < 0.02, "{s} {t}");
    }

    #[test]
    fn bicubic_samples_as_opencv_does() {
        let ramp = ScalarMap::from_fn(12, 8, |x, y| x as f32 + 10.0 * y as f32);
        // 3× up: output pixel o samples input (o + 0.5)/3 − 0.5, on an input pixel when o ≡ 1 (mod 3),
        // where the kernel is 1 there and 0 at the other taps.
        let up = resize_bicubic(&ramp, 36, 24);
        for (x, y) in [(1, 1), (4, 7), (31, 22)] {
            assert_eq!(up.get(x, y), ramp.get(x / 3, y / 3), "({x}, {y})");
        }
        // 2× down: every sample falls halfway between two pixels, where the taps are symmetric: a
        // linear ramp gives the midpoint away from the clamped edges.
        let down = resize_bicubic(&ramp, 6, 4);
        for x in 1..5 {
            assert!((down.get(x, 2) - (2.0 * x as f32 + 0.5 + 10.0 * 4.5)).abs() < 1e-4, "{x}: {}", down.get(x, 2));
        }
        let flat = resize_bicubic(&ScalarMap::from_fn(7, 5, |_, _| 3.0), 3, 11);
        assert!(flat.data.iter().all(|v| (v - 3.0).abs() < 1e-6));
    }
}
