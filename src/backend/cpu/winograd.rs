//! Winograd F(2×2, 3×3) for 3×3, stride-1, pad-1 convolutions — the DPT head's residual units and
//! output convs, ~90% of its FLOPs — with 2.25× fewer multiplications than direct convolution.
//!
//! Per 2×2 output tile the 4×4 input patch `d` becomes `V = Bᵀ d B`, each filter `U = G g Gᵀ`
//! (once per weight), and the 16 positions of the 4×4 transform domain are 16 independent GEMMs
//! `M = U · V` over the input channels; `Y = Aᵀ M A` gives the 2×2 outputs. Tiles are processed
//! in chunks (one per task) so the transformed operands stay in cache.

use super::Isa;
use super::gemm::{A, B, Cfg, Epilogue, Mat, PackedA, SendPtr, gemm};
use super::kernels::GemmKernel;
use super::pool::Buf;
use super::profile::busy;

/// Tiles per chunk: the GEMMs are `[Co × Ci] · [Ci × TILES]`.
const TILES: usize = 256;

/// The 16 transformed filter matrices `U_ξν` `[Co, Ci]`, packed as GEMM A operands.
pub struct WinogradWeights {
    co: usize,
    ci: usize,
    u: Vec<PackedA>,
}

impl WinogradWeights {
    /// `w` is a `[Co, Ci, 3, 3]` conv weight; `U` is packed for `kernel`.
    pub fn new(kernel: GemmKernel, w: &[f32], co: usize, ci: usize) -> Self {
        let mut u = vec![0f32; 16 * co * ci];
        for o in 0..co {
            for i in 0..ci {
                let g = &w[(o * ci + i) * 9..(o * ci + i) * 9 + 9];
                // G g (4×3), then (G g) Gᵀ (4×4); G = [[1,0,0],[½,½,½],[½,-½,½],[0,0,1]].
                let mut gg = [[0f32; 3]; 4];
                for c in 0..3 {
                    let (g0, g1, g2) = (g[c], g[3 + c], g[6 + c]);
                    gg[0][c] = g0;
                    gg[1][c] = 0.5 * (g0 + g1 + g2);
                    gg[2][c] = 0.5 * (g0 - g1 + g2);
                    gg[3][c] = g2;
                }
                for (r, row) in gg.iter().enumerate() {
                    let t = [row[0], 0.5 * (row[0] + row[1] + row[2]), 0.5 * (row[0] - row[1] + row[2]), row[2]];
                    for (c, &v) in t.iter().enumerate() {
                        u[((r * 4 + c) * co + o) * ci + i] = v;
                    }
                }
            }
        }
        let u = (0..16).map(|p| PackedA::new(kernel, co, ci, Mat { data: &u[p * co * ci..(p + 1) * co * ci], row_stride: ci, col_stride: 1 })).collect();
        Self { co, ci, u }
    }
}

/// `out [Co, H, W] = conv3x3(relu?(x) [Ci, H, W]) + bias + residual`, pad 1; chunks of tiles in
/// parallel on the current rayon pool, the transforms compiled for `isa`.
#[allow(clippy::too_many_arguments)]
pub fn conv3x3(cfg: Cfg, isa: Isa, x: &[f32], h: usize, w: usize, wts: &WinogradWeights, relu_input: bool, bias: Option<&[f32]>, residual: Option<&[f32]>, out: &mut [f32]) {
    let (co, ci) = (wts.co, wts.ci);
    assert!(x.len() == ci * h * w && out.len() == co * h * w && residual.is_none_or(|r| r.len() == out.len()));
    assert!(bias.is_none_or(|b| b.len() == co));
    let (th, tw) = (h.div_ceil(2), w.div_ceil(2));
    let tiles = th * tw;
    let optr = SendPtr(out.as_mut_ptr());
    let chunks: Vec<usize> = (0..tiles).step_by(TILES).collect();
    use rayon::prelude::*;
    // SAFETY (of the writes below): chunks write disjoint output tiles.
    chunks.par_iter().for_each(|&t0| busy(|| {
        let optr = optr;
        let tc = TILES.min(tiles - t0);
        let mut v = Buf::dirty(16 * ci * tc);
        let mut m = Buf::dirty(16 * co * tc);
        // Input transform: V_ξν[ci][t] = (Bᵀ d B)_ξν, one tile row at a time from four
        // zero-padded (and ReLU'd) input rows, so the inner loop has no bounds checks.
        let (ty0, ty1) = (t0 / tw, (t0 + tc - 1) / tw);
        let pw = 2 * tw + 2;
        let mut rows = vec![0f32; 4 * pw];
        for c in 0..ci {
            let plane = &x[c * h * w..(c + 1) * h * w];
            for ty in ty0..=ty1 {
                for (r, row) in rows.chunks_mut(pw).enumerate() {
                    let y = 2 * ty as isize - 1 + r as isize;
                    row.fill(0.0);
                    if y >= 0 && (y as usize) < h {
                        let src = &plane[y as usize * w..(y as usize + 1) * w];
                        for (d, &v) in row[1..1 + w].iter_mut().zip(src) {
                            *d = if relu_input { v.max(0.0) } else { v };
                        }
                    }
                }
                let tx0 = if ty == ty0 { t0 % tw } else { 0 };
                let tx1 = if ty == ty1 { (t0 + tc - 1) % tw + 1 } else { tw };
                input_tile_row(isa, &rows, pw, tx0, tx1, &mut v, c * tc + (ty * tw + tx0 - t0), ci * tc);
            }
        }
        for p in 0..16 {
            let vp = Mat { data: &v[p * ci * tc..(p + 1) * ci * tc], row_stride: tc, col_stride: 1 };
            gemm(cfg.serial(), co, ci, tc, A::Packed(&wts.u[p]), B::Mat(vp), &mut m[p * co * tc..(p + 1) * co * tc], tc, false, Epilogue::default());
        }
        // Output transform, one tile row at a time into two full-width rows, then copied out.
        let mut outrows = vec![0f32; 2 * 2 * tw];
        for o in 0..co {
            let bo = bias.map_or(0.0, |b| b[o]);
            for ty in ty0..=ty1 {
                let tx0 = if ty == ty0 { t0 % tw } else { 0 };
                let tx1 = if ty == ty1 { (t0 + tc - 1) % tw + 1 } else { tw };
                output_tile_row(isa, &m, o * tc + (ty * tw + tx0 - t0), co * tc, tx0, tx1, &mut outrows);
                for r in 0..2 {
                    let y = 2 * ty + r;
                    if y >= h {
                        continue;
                    }
                    let (x0, x1) = (2 * tx0, (2 * tx1).min(w));
                    let idx = (o * h + y) * w;
                    let src = &outrows[r * 2 * tw + x0..r * 2 * tw + x1];
                    for (i, &val) in src.iter().enumerate() {
                        let res = residual.map_or(0.0, |rr| rr[idx + x0 + i]);
                        // SAFETY: inside row y of channel o (asserted sizes); chunks write disjoint tiles.
                        unsafe { *optr.0.add(idx + x0 + i) = val + bo + res };
                    }
                }
            }
        }
    }));
}

super::math::multiversion! {
    /// `Bᵀ d B` of the tiles `tx0..tx1` of one tile row, from four padded input rows (`rows`,
    /// `pw` floats each), into `v[p·pstride + base + (tx - tx0)]` for the 16 positions `p`. Written as
    /// whole-row passes over slices so LLVM vectorises them.
    pub fn input_tile_row(rows: &[f32], pw: usize, tx0: usize, tx1: usize, v: &mut [f32], base: usize, pstride: usize) {
        let (d0, rest) = rows.split_at(pw);
        let (d1, rest) = rest.split_at(pw);
        let (d2, d3) = rest.split_at(pw);
        // Bᵀ d on columns: (d0 - d2, d1 + d2, d2 - d1, d1 - d3), whole rows at once.
        let cols: [Vec<f32>; 4] = [
            d0.iter().zip(d2).map(|(a, b)| a - b).collect(),
            d1.iter().zip(d2).map(|(a, b)| a + b).collect(),
            d2.iter().zip(d1).map(|(a, b)| a - b).collect(),
            d1.iter().zip(d3).map(|(a, b)| a - b).collect(),
        ];
        let n = tx1 - tx0;
        for (r, tr) in cols.iter().enumerate() {
            // (·) B on rows: tile tx reads tr[2tx..2tx+4] = (e0, e1, e2, e3).
            let lo = &tr[2 * tx0..2 * tx1];
            let hi = &tr[2 * tx0 + 2..2 * tx1 + 2];
            let at = |q: usize| (r * 4 + q) * pstride + base;
            let (o0, o1, o2, o3) = {
                let (a, rest) = v.split_at_mut(at(1));
                let (b, rest) = rest.split_at_mut(at(2) - at(1));
                let (c, d) = rest.split_at_mut(at(3) - at(2));
                (&mut a[at(0)..at(0) + n], &mut b[..n], &mut c[..n], &mut d[..n])
            };
            for ((((e01, e23), o0), o1), (o2, o3)) in
                lo.chunks_exact(2).zip(hi.chunks_exact(2)).zip(o0.iter_mut()).zip(o1.iter_mut()).zip(o2.iter_mut().zip(o3.iter_mut()))
            {
                let (e0, e1, e2, e3) = (e01[0], e01[1], e23[0], e23[1]);
                *o0 = e0 - e2;
                *o1 = e1 + e2;
                *o2 = e2 - e1;
                *o3 = e1 - e3;
            }
        }
    }
}

super::math::multiversion! {
    /// `Aᵀ M A` of the tiles `tx0..tx1` of one tile row, reading `m[p·pstride + base + (tx - tx0)]`,
    /// into two output rows of `2·tw` floats (`out`).
    pub fn output_tile_row(m: &[f32], base: usize, pstride: usize, tx0: usize, tx1: usize, out: &mut [f32]) {
        let n = tx1 - tx0;
        let mp = |p: usize| &m[p * pstride + base..p * pstride + base + n];
        let half = out.len() / 2;
        let (out0, out1) = out.split_at_mut(half);
        for (r, orow) in [out0, out1].into_iter().enumerate() {
            // Aᵀ M on the transform rows: s0 = m0 + m1 + m2, s1 = m1 - m2 - m3 (per column cc).
            let s: [Vec<f32>; 4] = std::array::from_fn(|cc| {
                let (a, b, c, d) = (mp(cc), mp(4 + cc), mp(8 + cc), mp(12 + cc));
                if r == 0 {
                    a.iter().zip(b).zip(c).map(|((a, b), c)| a + b + c).collect()
                } else {
                    b.iter().zip(c).zip(d).map(|((b, c), d)| b - c - d).collect()
                }
            });
            let dst = &mut orow[2 * tx0..2 * tx1];
            for (i, pair) in dst.chunks_exact_mut(2).enumerate() {
                pair[0] = s[0][i] + s[1][i] + s[2][i];
                pair[1] = s[1][i] - s[2][i] - s[3][i];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Direct 3×3 pad-1 convolution in f64.
    fn reference(x: &[f32], ci: usize, h: usize, w: usize, wt: &[f32], co: usize, relu: bool) -> Vec<f32> {
        let mut out = vec![0f32; co * h * w];
        for o in 0..co {
            for y in 0..h {
                for xx in 0..w {
                    let mut acc = 0f64;
                    for c in 0..ci {
                        for ky in 0..3 {
                            for kx in 0..3 {
                                let (iy, ix) = (y as isize + ky as isize - 1, xx as isize + kx as isize - 1);
                                if iy < 0 || ix < 0 || iy >= h as isize || ix >= w as isize {
                                    continue;
                                }
                                let v = x[(c * h + iy as usize) * w + ix as usize];
                                let v = if relu { v.max(0.0) } else { v };
                                acc += v as f64 * wt[((o * ci + c) * 3 + ky) * 3 + kx] as f64;
                            }
                        }
                    }
                    out[(o * h + y) * w + xx] = acc as f32;
                }
            }
        }
        out
    }

    #[test]
    fn matches_direct_convolution_on_odd_sizes_and_chunk_edges() {
        // 37×29: odd both ways (partial tiles); 19×15 tiles = 285 > one 256-tile chunk, and the
        // second chunk starts mid tile-row.
        let (ci, co, h, w) = (5, 7, 37, 29);
        let x: Vec<f32> = (0..ci * h * w).map(|i| ((i * 37 % 101) as f32 - 50.0) / 25.0).collect();
        let wt: Vec<f32> = (0..co * ci * 9).map(|i| ((i * 13 % 29) as f32 - 14.0) / 14.0).collect();
        let bias: Vec<f32> = (0..co).map(|o| o as f32 * 0.1).collect();
        let residual: Vec<f32> = (0..co * h * w).map(|i| (i % 7) as f32).collect();
        for (kernel, isa) in super::super::tests::packed_kernels() {
        let wts = WinogradWeights::new(kernel, &wt, co, ci);
        for relu in [false, true] {
            let mut out = vec![f32::NAN; co * h * w];
            conv3x3(Cfg { kernel, threads: 2 }, isa, &x, h, w, &wts, relu, Some(&bias), Some(&residual), &mut out);
            let want = reference(&x, ci, h, w, &wt, co, relu);
            for (i, (a, b)) in out.iter().zip(&want).enumerate() {
                let b = b + bias[i / (h * w)] + residual[i];
                // F(2,3) rounding over 45 products of magnitude ≤ 2: a few f32 ulps of the sums.
                assert!((a - b).abs() <= 2e-5 * b.abs().max(1.0), "{kernel:?} relu={relu} [{i}]: {a} vs {b}");
            }
        }
        }
    }
}
