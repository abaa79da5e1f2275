//! RoPE2D (`pos_embed='RoPE100'`): the cos/sin table, built on the host in f32 exactly as
//! upstream's torch fallback builds it, then uploaded so no kernel evaluates trig functions.

use crate::tensor::HostTensor;

/// `[max_pos, d/2]` table for head dim `d`: row `p` holds `cos(p · f_k)` for `k < d/4`, then
/// `sin(p · f_k)` for `k < d/4`, with `f_k = 1 / base^(2k / (d/2))`.
///
/// Upstream computes the angle as an f32 product and cos/sin in f32; we take the same f32 angle
/// and round cos/sin of it from f64, which is within half an ulp of torch's value.
pub fn table(head_dim: usize, base: f32, max_pos: usize) -> HostTensor {
    let half = head_dim / 2; // D: each of y and x rotates one half
    let nf = half / 2; // frequencies per half
    let inv_freq: Vec<f32> = (0..nf)
        .map(|k| {
            let exponent = (2 * k) as f32 / half as f32;
            1.0 / (base as f64).powf(exponent as f64) as f32
        })
        .collect();
    let mut data = Vec::with_capacity(max_pos * half);
    for p in 0..max_pos {
        let angles: Vec<f32> = inv_freq.iter().map(|&f| p as f32 * f).collect();
        data.extend(angles.iter().map(|&a| (a as f64).cos() as f32));
        data.extend(angles.iter().map(|&a| (a as f64).sin() as f32));
    }
    HostTensor { shape: vec![max_pos, half], data }
}

/// Validates that RoPE2D can run on this head dim (upstream needs `d % 4 == 0`).
pub fn check_head_dim(what: &str, dim: usize, heads: usize) -> crate::Result<usize> {
    if heads == 0 || !dim.is_multiple_of(heads) {
        return Err(crate::Error::Config(format!("{what}: width {dim} is not divisible by {heads} heads")));
    }
    let d = dim / heads;
    if !d.is_multiple_of(4) {
        return Err(crate::Error::Config(format!("{what}: head dim {d} is not a multiple of 4, which RoPE2D needs")));
    }
    Ok(d)
}
