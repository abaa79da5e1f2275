//! Difference maps of two results on the same input pixels, A − B:
//!
//! * depth after scale alignment: `d_A − s·d_B` with the least-squares scale
//!   `s = Σ d_A d_B / Σ d_B²` over the pixels of both views where both depths are finite and
//!   positive (one scale per pair: the networks' scale is per pair, both views share view 1's
//!   frame). Depth is z in view 1's frame, as the maps view shows it;
//! * confidence: `c_A − c_B` (raw, `1 + exp`);
//! * a mask: `A xor B`;
//! * an attention row: `a_A − a_B` over the same key tokens.
//!
//! Pixels without a value in either map are NaN. With A = B every map is exactly zero: the
//! scale's two sums are then the same sum, so `s` is exactly 1.

use crate::dynamic::map::Mask;
use crate::error::{Error, Result};

/// The least-squares `s` of `s·b ≈ a` over pixels where both are finite and > 0; `None` without any.
pub fn depth_scale(a: &[&[f32]], b: &[&[f32]]) -> Option<f64> {
    let (mut ab, mut bb) = (0.0f64, 0.0f64);
    for (a, b) in a.iter().zip(b) {
        for (&x, &y) in a.iter().zip(b.iter()) {
            if x.is_finite() && y.is_finite() && x > 0.0 && y > 0.0 {
                ab += x as f64 * y as f64;
                bb += y as f64 * y as f64;
            }
        }
    }
    (bb > 0.0 && ab.is_finite()).then(|| ab / bb)
}

/// `a − s·b` per pixel (NaN where either depth is invalid).
pub fn scaled_depth_difference(a: &[f32], b: &[f32], s: f64) -> Vec<f32> {
    a.iter()
        .zip(b)
        .map(|(&x, &y)| if x.is_finite() && y.is_finite() && x > 0.0 && y > 0.0 { (x as f64 - s * y as f64) as f32 } else { f32::NAN })
        .collect()
}

/// `a − b` per element (NaN where either is not finite).
pub fn difference(a: &[f32], b: &[f32]) -> Result<Vec<f32>> {
    if a.len() != b.len() {
        return Err(Error::invalid(format!("difference of maps with {} and {} values", a.len(), b.len())));
    }
    Ok(a.iter().zip(b).map(|(&x, &y)| if x.is_finite() && y.is_finite() { x - y } else { f32::NAN }).collect())
}

/// Pixels set in exactly one of the masks.
pub fn xor(a: &Mask, b: &Mask) -> Result<Mask> {
    a.check_size(b, "mask A xor B")?;
    Ok(Mask { width: a.width, height: a.height, data: a.data.iter().zip(&b.data).map(|(&x, &y)| x != y).collect() })
}

/// How large a difference map is.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct DiffStats {
    /// Largest |value| (0 for an empty map).
    pub max_abs: f64,
    pub mean_abs: f64,
    /// Values that count (finite).
    pub count: usize,
}

pub fn stats(values: &[f32]) -> DiffStats {
    let (mut max, mut sum, mut n) = (0.0f64, 0.0f64, 0usize);
    for &v in values.iter().filter(|v| v.is_finite()) {
        let a = v.abs() as f64;
        max = max.max(a);
        sum += a;
        n += 1;
    }
    DiffStats { max_abs: max, mean_abs: if n > 0 { sum / n as f64 } else { 0.0 }, count: n }
}

/// The stats of a xor mask: `max_abs` 1 when any pixel differs, `mean_abs` the fraction that do.
pub fn mask_stats(m: &Mask) -> DiffStats {
    let set = m.count();
    DiffStats { max_abs: (set > 0) as u8 as f64, mean_abs: if m.is_empty() { 0.0 } else { set as f64 / m.len() as f64 }, count: m.len() }
}
