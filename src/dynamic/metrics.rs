//! Evaluation metrics as in the papers' protocol (MonST3R's `depth_evaluation`, which D²USt3R
//! follows): affine-invariant depth AbsRel and δ<1.25, and flow end-point error.
//!
//! Depth: valid pixels have ground truth `> 0` (and `< max_depth` when given) and a finite
//! prediction. Scale `s` and shift `t` are the least-squares fit over all valid pixels,
//! * `Align::Depth`: `s·pred + t ≈ gt`;
//! * `Align::Disparity`: `s·(1/pred) + t ≈ 1/(gt + 1e-8)`, the aligned depth being `1/(s/pred + t)`
//!   (0 where that disparity is ≤ 0, which then counts as an error), prediction ≤ 0 → disparity 0.
//!
//! Then `AbsRel = mean |d − gt| / gt` and `δ1 = mean [max(d/gt, gt/d) < 1.25]`. A region (the
//! dynamic mask) selects pixels after the alignment, which stays fitted on all valid pixels.
//! EPE is the mean Euclidean distance between flows over the pixels where both are known
//! (and the region, e.g. non-occluded pixels, holds).

use super::map::{FlowMap, Mask, ScalarMap, is_finite2};
use crate::error::Result;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum Align {
    #[default]
    Depth,
    Disparity,
}

/// Sums behind AbsRel and δ1, so that several views can be pooled.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct DepthErrors {
    pub abs_rel_sum: f64,
    pub delta1_count: usize,
    pub count: usize,
}

impl DepthErrors {
    pub fn add(&mut self, other: &DepthErrors) {
        self.abs_rel_sum += other.abs_rel_sum;
        self.delta1_count += other.delta1_count;
        self.count += other.count;
    }

    /// Mean AbsRel; `None` without pixels.
    pub fn abs_rel(&self) -> Option<f64> {
        (self.count > 0).then(|| self.abs_rel_sum / self.count as f64)
    }

    /// Fraction of pixels with δ < 1.25; `None` without pixels.
    pub fn delta1(&self) -> Option<f64> {
        (self.count > 0).then(|| self.delta1_count as f64 / self.count as f64)
    }
}

/// A prediction aligned to ground truth.
#[derive(Clone, Debug)]
pub struct AlignedDepth {
    pub scale: f64,
    pub shift: f64,
    /// Aligned depth per pixel (NaN where not valid).
    pub depth: Vec<f64>,
    pub valid: Vec<bool>,
}

/// Least-squares `(s, t)` of `s·x + t ≈ y`.
fn fit_affine(x: &[f64], y: &[f64]) -> (f64, f64) {
    let n = x.len() as f64;
    let (sx, sy) = (x.iter().sum::<f64>(), y.iter().sum::<f64>());
    let (mx, my) = (sx / n, sy / n);
    let (mut sxx, mut sxy) = (0.0, 0.0);
    for (a, b) in x.iter().zip(y) {
        sxx += (a - mx) * (a - mx);
        sxy += (a - mx) * (b - my);
    }
    if sxx == 0.0 {
        return (0.0, my);
    }
    let s = sxy / sxx;
    (s, my - s * mx)
}

/// Align `pred` to `gt` (same size) over the valid pixels.
pub fn align_depth(pred: &ScalarMap, gt: &ScalarMap, align: Align, max_depth: Option<f32>) -> Result<AlignedDepth> {
    pred.check_size(gt, "depth metrics: prediction vs ground truth")?;
    let valid: Vec<bool> = pred
        .data
        .iter()
        .zip(&gt.data)
        .map(|(&p, &g)| g > 0.0 && g.is_finite() && max_depth.is_none_or(|m| g < m) && p.is_finite())
        .collect();
    let to_x = |p: f32| match align {
        Align::Depth => p as f64,
        Align::Disparity => {
            if p > 0.0 {
                1.0 / p as f64
            } else {
                0.0
            }
        }
    };
    let to_y = |g: f32| match align {
        Align::Depth => g as f64,
        Align::Disparity => 1.0 / (g as f64 + 1e-8),
    };
    let (mut xs, mut ys) = (Vec::new(), Vec::new());
    for ((&p, &g), &v) in pred.data.iter().zip(&gt.data).zip(&valid) {
        if v {
            xs.push(to_x(p));
            ys.push(to_y(g));
        }
    }
    let (scale, shift) = if xs.is_empty() { (1.0, 0.0) } else { fit_affine(&xs, &ys) };
    let depth = pred
        .data
        .iter()
        .zip(&valid)
        .map(|(&p, &v)| {
            if !v {
                return f64::NAN;
            }
            let a = scale * to_x(p) + shift;
            match align {
                Align::Depth => a,
                Align::Disparity => {
                    if a > 0.0 {
                        1.0 / a
                    } else {
                        0.0
                    }
                }
            }
        })
        .collect();
    Ok(AlignedDepth { scale, shift, depth, valid })
}

impl AlignedDepth {
    /// AbsRel and δ1 sums over the valid pixels inside `region` (all valid pixels when `None`).
    pub fn errors(&self, gt: &ScalarMap, region: Option<&Mask>) -> Result<DepthErrors> {
        if let Some(r) = region {
            gt.check_size(r, "depth metrics: ground truth vs mask")?;
        }
        let mut e = DepthErrors::default();
        for (i, (&d, &g)) in self.depth.iter().zip(&gt.data).enumerate() {
            if !self.valid[i] || region.is_some_and(|r| !r.data[i]) {
                continue;
            }
            let g = g as f64;
            e.abs_rel_sum += (d - g).abs() / g;
            let ratio = (d / g).max(g / d);
            e.delta1_count += (ratio < 1.25) as usize;
            e.count += 1;
        }
        Ok(e)
    }
}

/// Mean end-point error over pixels where both flows are known and `region` (if any) holds.
/// `None` without such pixels.
pub fn epe(pred: &FlowMap, gt: &FlowMap, region: Option<&Mask>) -> Result<Option<f64>> {
    pred.check_size(gt, "EPE: predicted vs ground-truth flow")?;
    if let Some(r) = region {
        gt.check_size(r, "EPE: flow vs mask")?;
    }
    let (mut sum, mut n) = (0.0f64, 0usize);
    for (i, (p, g)) in pred.data.iter().zip(&gt.data).enumerate() {
        if is_finite2(p) && is_finite2(g) && region.is_none_or(|r| r.data[i]) {
            sum += ((p[0] - g[0]) as f64).hypot((p[1] - g[1]) as f64);
            n += 1;
        }
    }
    Ok((n > 0).then(|| sum / n as f64))
}
