//! Pillow's `Image.resize` for 8-bit images (`libImaging/Resample.c`), reimplemented so that our
//! network inputs are bit-identical to upstream's.
//!
//! How it works, as Pillow does it:
//! * per output index along an axis, the filter is sampled around the source centre
//!   `(i + 0.5) * in/out` over a support of `filter_support * max(in/out, 1)` pixels, the weights
//!   are normalised to sum 1 (in f64) and then rounded to 22-bit fixed point;
//! * the horizontal pass runs first, writing an 8-bit intermediate image (rounded and clamped),
//!   then the vertical pass over that intermediate; an axis whose size does not change is skipped;
//! * each sum starts at one half (2^21) and the result is `clamp(sum >> 22, 0, 255)`.
//!
//! Every output pixel depends only on its own weights, so we compute only the pixels inside the
//! crop: the result equals Pillow's full resize followed by the crop, without the cost of the
//! discarded part (at 224 an extreme aspect ratio would otherwise need a huge intermediate).

use std::ops::Range;

use super::plan::{Filter, ResizePlan};

/// Pillow's `PRECISION_BITS`: 32 bits minus 8 for the value and 2 for overshoot.
const PRECISION_BITS: u32 = 32 - 8 - 2;

impl Filter {
    fn support(self) -> f64 {
        match self {
            Filter::Lanczos => 3.0,
            Filter::Bicubic => 2.0,
        }
    }

    /// The kernels written as Pillow writes them: the operation order decides the last bit.
    fn weight(self, x: f64) -> f64 {
        match self {
            Filter::Bicubic => {
                const A: f64 = -0.5;
                let x = x.abs();
                if x < 1.0 {
                    ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
                } else if x < 2.0 {
                    (((x - 5.0) * x + 8.0) * x - 4.0) * A
                } else {
                    0.0
                }
            }
            Filter::Lanczos => {
                if (-3.0..3.0).contains(&x) {
                    sinc(x) * sinc(x / 3.0)
                } else {
                    0.0
                }
            }
        }
    }
}

fn sinc(x: f64) -> f64 {
    if x == 0.0 {
        1.0
    } else {
        let x = x * std::f64::consts::PI;
        x.sin() / x
    }
}

/// Fixed-point weights for a run of output indices along one axis.
struct Taps {
    /// First source index of each output index.
    first: Vec<usize>,
    /// Number of weights of each output index.
    count: Vec<usize>,
    /// `stride` weights per output index (the unused tail is zero).
    weights: Vec<i32>,
    stride: usize,
}

impl Taps {
    /// Pillow's `precompute_coeffs` + `normalize_coeffs_8bpc` for `outputs` of an `in_size` →
    /// `out_size` resize.
    fn new(in_size: usize, out_size: usize, filter: Filter, outputs: Range<usize>) -> Self {
        let scale = in_size as f64 / out_size as f64;
        let filterscale = scale.max(1.0);
        let support = filter.support() * filterscale;
        let stride = support.ceil() as usize * 2 + 1;
        let inv_filterscale = 1.0 / filterscale;
        let n = outputs.len();
        let mut taps =
            Taps { first: Vec::with_capacity(n), count: Vec::with_capacity(n), weights: vec![0; n * stride], stride };
        let mut w = vec![0f64; stride];
        for (row, i) in outputs.enumerate() {
            let center = (i as f64 + 0.5) * scale;
            // C's `(int)` truncates towards zero.
            let lo = ((center - support + 0.5) as i64).max(0) as usize;
            let hi = ((center + support + 0.5) as i64).min(in_size as i64) as usize;
            let count = hi.saturating_sub(lo).min(stride);
            let mut total = 0.0;
            for (x, wx) in w[..count].iter_mut().enumerate() {
                *wx = filter.weight(((x + lo) as f64 - center + 0.5) * inv_filterscale);
                total += *wx;
            }
            let fixed = &mut taps.weights[row * stride..row * stride + count];
            for (k, &wx) in fixed.iter_mut().zip(&w[..count]) {
                let wx = if total != 0.0 { wx / total } else { wx };
                let scaled = wx * (1u32 << PRECISION_BITS) as f64;
                *k = if wx < 0.0 { (scaled - 0.5) as i32 } else { (scaled + 0.5) as i32 };
            }
            taps.first.push(lo);
            taps.count.push(count);
        }
        taps
    }

    fn get(&self, row: usize) -> (usize, &[i32]) {
        let start = row * self.stride;
        (self.first[row], &self.weights[start..start + self.count[row]])
    }

    /// Source indices used by any output index.
    fn span(&self) -> Range<usize> {
        let lo = self.first.iter().copied().min().unwrap_or(0);
        let hi = self.first.iter().zip(&self.count).map(|(f, c)| f + c).max().unwrap_or(0);
        lo..hi.max(lo)
    }
}

/// Pillow's `clip8`: drop the fraction, clamp to u8.
#[inline]
fn clip8(sum: i32) -> u8 {
    (sum >> PRECISION_BITS).clamp(0, 255) as u8
}

/// Sums start at one half so that `>>` rounds.
const HALF: i32 = 1 << (PRECISION_BITS - 1);

/// Resize an interleaved `C`-channel 8-bit image (`width`×`height`) to `plan.resized` with
/// `plan.filter` and return the `plan.crop` part, row-major, `C` bytes per pixel.
///
/// The i32 sums stay far from overflow (the weights' absolute values sum to about 1.3 · 2^22 for
/// Lanczos, times 255); wrapping arithmetic is C's behaviour and spares the overflow checks.
pub(crate) fn resize_crop<const C: usize>(src: &[u8], width: usize, height: usize, plan: &ResizePlan) -> Vec<u8> {
    debug_assert_eq!(src.len(), width * height * C);
    let (rw, rh) = plan.resized;
    let crop = plan.crop;
    let cols = crop.x..crop.x + crop.width;
    let rows = crop.y..crop.y + crop.height;
    let out_stride = crop.width * C;

    let vertical = (rh != height).then(|| Taps::new(height, rh, plan.filter, rows.clone()));
    // Source rows that the horizontal pass must produce.
    let src_rows = vertical.as_ref().map_or(rows.clone(), Taps::span);

    let mut inter = vec![0u8; src_rows.len() * out_stride];
    if rw != width {
        let horizontal = Taps::new(width, rw, plan.filter, cols);
        for (y, line) in src_rows.clone().zip(inter.chunks_exact_mut(out_stride)) {
            let src_line = &src[y * width * C..(y + 1) * width * C];
            for (x, px) in line.chunks_exact_mut(C).enumerate() {
                let (first, k) = horizontal.get(x);
                let mut sum = [HALF; C];
                for (p, &kk) in src_line[first * C..(first + k.len()) * C].chunks_exact(C).zip(k) {
                    for c in 0..C {
                        sum[c] = sum[c].wrapping_add((p[c] as i32).wrapping_mul(kk));
                    }
                }
                for c in 0..C {
                    px[c] = clip8(sum[c]);
                }
            }
        }
    } else {
        for (y, line) in src_rows.clone().zip(inter.chunks_exact_mut(out_stride)) {
            let start = (y * width + crop.x) * C;
            line.copy_from_slice(&src[start..start + out_stride]);
        }
    }

    let Some(vertical) = vertical else {
        return inter;
    };
    let mut out = vec![0u8; crop.height * out_stride];
    let mut sum = vec![0i32; out_stride];
    for (y, line) in out.chunks_exact_mut(out_stride).enumerate() {
        let (first, k) = vertical.get(y);
        sum.fill(HALF);
        for (t, &kk) in k.iter().enumerate() {
            let row = first + t - src_rows.start;
            for (s, &v) in sum.iter_mut().zip(&inter[row * out_stride..(row + 1) * out_stride]) {
                *s = s.wrapping_add((v as i32).wrapping_mul(kk));
            }
        }
        for (o, &s) in line.iter_mut().zip(&sum) {
            *o = clip8(s);
        }
    }
    out
}
