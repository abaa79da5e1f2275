//! Vectorisable f32 `exp` and exact-erf GELU for the CPU backend's elementwise passes.
//!
//! libm's scalar `exp`/`erf` would cost seconds per pair (≈0.8 G softmax exponentials and
//! ≈0.2 G GELUs for the 512 model), so these are written with arithmetic and bit operations only,
//! which LLVM turns into AVX-512/AVX2 code inside the `target_feature` loops below and in the
//! GEMM epilogues and fused attention.

/// `e^x` within 2 ulp for `x ∈ [-87, 88]` (Cephes' `expf` range reduction and polynomial);
/// 0 below, +inf above.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    // ln 2 split so that n·C1 is exact for |n| < 2^9.
    const C1: f32 = 0.693_359_4;
    const C2: f32 = -2.121_944_4e-4;
    let xc = x.clamp(-87.0, 88.0);
    let n = (xc * LOG2E + 0.5).floor();
    let r = xc - n * C1 - n * C2;
    let mut p = 1.987_569_1e-4_f32;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 5e-1;
    let y = p * r * r + r + 1.0;
    // 2^n from the integer n held in the low mantissa bits of n + 1.5·2^23: a bit cast, where
    // `n as i32` would be a saturating conversion LLVM cannot vectorise.
    let biased = (n + 12_582_912.0).to_bits().wrapping_sub(0x4B40_0000).wrapping_add(127);
    let scale = f32::from_bits(biased << 23);
    let v = y * scale;
    if x < -87.0 { 0.0 } else if x > 88.0 { f32::INFINITY } else { v }
}

/// Exact GELU `x · Φ(x)` with `Φ` from erfc(|x|/√2) = t·exp(−z² + P(t)), t = 1/(1 + z/2)
/// (Numerical Recipes' `erfcc`, fractional error < 1.2e-7), so the result is within a few f32
/// ulp of `0.5·x·(1 + erf(x/√2))`.
#[inline(always)]
pub fn gelu(x: f32) -> f32 {
    let z = x.abs() * std::f32::consts::FRAC_1_SQRT_2;
    let t = 1.0 / (1.0 + 0.5 * z);
    let mut p = 0.170_872_77_f32;
    p = p * t - 0.822_152_23;
    p = p * t + 1.488_515_9;
    p = p * t - 1.135_204;
    p = p * t + 0.278_868_07;
    p = p * t - 0.186_288_06;
    p = p * t + 0.096_784_18;
    p = p * t + 0.374_091_96;
    p = p * t + 1.000_023_7;
    p = p * t - 1.265_512_2;
    let erfc = t * exp(p - z * z);
    let phi = if x >= 0.0 { 1.0 - 0.5 * erfc } else { 0.5 * erfc };
    x * phi
}

/// Generates `pub fn $name(isa, args)` that runs `$body` compiled for `isa` (AVX-512 or AVX2+FMA,
/// each only where the CPU has it) and for the baseline target otherwise, so a forced lower ISA
/// runs the lower code here too.
macro_rules! multiversion {
    ($(#[$m:meta])* pub fn $name:ident($($arg:ident : $ty:ty),*) $body:block) => {
        $(#[$m])*
        pub fn $name(isa: $crate::backend::cpu::Isa, $($arg: $ty),*) {
            #[inline(always)]
            fn body($($arg: $ty),*) $body
            #[cfg(target_arch = "x86_64")]
            {
                use $crate::backend::cpu::Isa;
                #[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
                unsafe fn avx512($($arg: $ty),*) { body($($arg),*) }
                #[target_feature(enable = "avx2,fma")]
                unsafe fn avx2($($arg: $ty),*) { body($($arg),*) }
                if isa == Isa::Avx512 && Isa::Avx512.available() {
                    // SAFETY: the features were detected at run time.
                    return unsafe { avx512($($arg),*) };
                }
                if isa >= Isa::Avx2 && Isa::Avx2.available() {
                    // SAFETY: as above.
                    return unsafe { avx2($($arg),*) };
                }
            }
            let _ = isa;
            body($($arg),*)
        }
    };
}
pub(crate) use multiversion;

/// Lanes of the chunked reductions: one zmm, and independent accumulators LLVM can vectorise
/// (a plain `fold` over f32 is a serial dependency chain it must keep in order).
const LANES: usize = 16;

/// `x ← softmax(x · scale)` over one row (`scale > 0`), max-subtracted like torch. Inlined
/// into callers compiled for AVX-512 (the fused attention); [`softmax_scaled`] dispatches.
#[inline(always)]
pub fn softmax_scaled_fast(x: &mut [f32], scale: f32) {
    let mut mx = [f32::NEG_INFINITY; LANES];
    let (chunks, rest) = x.as_chunks::<LANES>();
    for c in chunks {
        for i in 0..LANES {
            mx[i] = mx[i].max(c[i]);
        }
    }
    let m = rest.iter().chain(mx.iter()).fold(f32::NEG_INFINITY, |a, &b| a.max(b)) * scale;
    let mut acc = [0f32; LANES];
    let (chunks, rest) = x.as_chunks_mut::<LANES>();
    for c in chunks {
        for i in 0..LANES {
            let e = exp(c[i] * scale - m);
            c[i] = e;
            acc[i] += e;
        }
    }
    let mut s = 0f32;
    for v in rest.iter_mut() {
        *v = exp(*v * scale - m);
        s += *v;
    }
    let inv = 1.0 / (s + acc.iter().sum::<f32>());
    for v in x.iter_mut() {
        *v *= inv;
    }
}

multiversion! {
    /// [`softmax_scaled_fast`] compiled for the best instruction set at hand.
    pub fn softmax_scaled(x: &mut [f32], scale: f32) {
        softmax_scaled_fast(x, scale)
    }
}

multiversion! {
    /// RoPE2D of one token's row (heads of width `d`): each half of a head is rotated by its
    /// table row (`y` for the first, `x` for the second; each `[cos… | sin…]`), its first quarter
    /// `u` and second `v` becoming `(u·cos − v·sin, v·cos + u·sin)`.
    pub fn rope_row(row: &mut [f32], d: usize, y: &[f32], x: &[f32]) {
        let nf = d / 4;
        for head in row.chunks_exact_mut(d) {
            for (part, table) in head.chunks_exact_mut(2 * nf).zip([y, x]) {
                let (u, v) = part.split_at_mut(nf);
                let (cos, sin) = table.split_at(nf);
                for (((u, v), &c), &s) in u.iter_mut().zip(v.iter_mut()).zip(cos).zip(sin) {
                    let (a, b) = (*u, *v);
                    *u = a * c - b * s;
                    *v = b * c + a * s;
                }
            }
        }
    }
}

multiversion! {
    /// LayerNorm of one row into `out` in f32 (two passes, chunked sums as torch's vectorised kernel).
    pub fn layer_norm_row(row: &[f32], out: &mut [f32], w: &[f32], b: &[f32], eps: f32) {
        let n = row.len() as f32;
        let mut acc = [0f32; LANES];
        let (chunks, rest) = row.as_chunks::<LANES>();
        for c in chunks {
            for i in 0..LANES {
                acc[i] += c[i];
            }
        }
        let mean = (rest.iter().sum::<f32>() + acc.iter().sum::<f32>()) / n;
        let mut acc = [0f32; LANES];
        for c in chunks {
            for i in 0..LANES {
                let d = c[i] - mean;
                acc[i] += d * d;
            }
        }
        let var = (rest.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() + acc.iter().sum::<f32>()) / n;
        let inv = 1.0 / (var + eps).sqrt();
        for (((o, &v), &w), &b) in out.iter_mut().zip(row).zip(w).zip(b) {
            *o = (v - mean) * inv * w + b;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ulp_diff(a: f32, b: f32) -> u32 {
        (a.to_bits() as i64 - b.to_bits() as i64).unsigned_abs() as u32
    }

    #[test]
    fn exp_is_within_two_ulp_of_f64() {
        let mut worst = 0;
        for i in -87_000..88_000 {
            let x = i as f32 * 1e-3 + 3.1e-4;
            let want = (x as f64).exp() as f32;
            worst = worst.max(ulp_diff(exp(x), want));
        }
        assert!(worst <= 2, "worst exp error {worst} ulp");
        assert_eq!(exp(-100.0), 0.0);
        assert_eq!(exp(100.0), f32::INFINITY);
    }

    #[test]
    fn gelu_matches_erf_definition() {
        // Absolute error budget: 2e-7 · max(1, |x|), a few ulp of the output scale, well under
        // the 1e-4 relative tolerance the fixtures allow per layer.
        for i in -10_000..10_000 {
            let x = i as f32 * 1e-3;
            let xd = x as f64;
            let want = 0.5 * xd * (1.0 + libm::erf(xd / std::f64::consts::SQRT_2));
            let err = (gelu(x) as f64 - want).abs();
            assert!(err <= 2e-7 * xd.abs().max(1.0), "gelu({x}) = {} vs {want}", gelu(x));
        }
    }
}
