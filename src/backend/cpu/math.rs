//! Vectorisable f32 `exp` and exact-erf GELU for the CPU backend's elementwise passes.
//!
//! libm's scalar `exp`/`erf` would cost seconds per pair (≈0.8 G softmax exponentials and
//! ≈0.2 G GELUs for the 512 model), so these are written with arithmetic and bit operations only,
//! which LLVM turns into AVX-512/AVX2 code inside the `target_feature` loops below.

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
    p = p * r + 5.000_000_1e-1;
    let y = p * r * r + r + 1.0;
    let scale = f32::from_bits(((n as i32 + 127) as u32) << 23);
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
    p = p * t + 1.488_515_87;
    p = p * t - 1.135_203_98;
    p = p * t + 0.278_868_07;
    p = p * t - 0.186_288_06;
    p = p * t + 0.096_784_18;
    p = p * t + 0.374_091_96;
    p = p * t + 1.000_023_68;
    p = p * t - 1.265_512_23;
    let erfc = t * exp(p - z * z);
    let phi = if x >= 0.0 { 1.0 - 0.5 * erfc } else { 0.5 * erfc };
    x * phi
}

/// Generates `pub fn $name(args)` that runs `$body` compiled for AVX-512 or AVX2+FMA when the
/// CPU has them, and for the baseline target otherwise.
macro_rules! multiversion {
    ($(#[$m:meta])* pub fn $name:ident($($arg:ident : $ty:ty),*) $body:block) => {
        $(#[$m])*
        pub fn $name($($arg: $ty),*) {
            #[inline(always)]
            fn body($($arg: $ty),*) $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
                unsafe fn avx512($($arg: $ty),*) { body($($arg),*) }
                #[target_feature(enable = "avx2,fma")]
                unsafe fn avx2($($arg: $ty),*) { body($($arg),*) }
                if std::arch::is_x86_feature_detected!("avx512f") && std::arch::is_x86_feature_detected!("avx512vl") {
                    // SAFETY: the features were detected at run time.
                    return unsafe { avx512($($arg),*) };
                }
                if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                    // SAFETY: as above.
                    return unsafe { avx2($($arg),*) };
                }
            }
            body($($arg),*)
        }
    };
}

multiversion! {
    /// `x ← softmax(x · scale)` over one row, max-subtracted like torch.
    pub fn softmax_scaled(x: &mut [f32], scale: f32) {
        let m = x.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b)) * scale;
        let mut s = 0f32;
        for v in x.iter_mut() {
            *v = exp(*v * scale - m);
            s += *v;
        }
        let inv = 1.0 / s;
        for v in x.iter_mut() {
            *v *= inv;
        }
    }
}

multiversion! {
    /// `row ← act(row + bias) + residual` over one output row; `act` 0 = none, 1 = GELU, 2 = ReLU.
    pub fn bias_act_residual(row: &mut [f32], bias: Option<&[f32]>, act: u8, residual: Option<&[f32]>) {
        if let Some(b) = bias {
            for (v, &b) in row.iter_mut().zip(b) {
                *v += b;
            }
        }
        match act {
            1 => row.iter_mut().for_each(|v| *v = gelu(*v)),
            2 => row.iter_mut().for_each(|v| *v = v.max(0.0)),
            _ => {}
        }
        if let Some(r) = residual {
            for (v, &r) in row.iter_mut().zip(r) {
                *v += r;
            }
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
