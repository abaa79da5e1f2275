//! Winograd F(4×4, 3×3) for 3×3, stride-1, pad-1 convolutions — the DPT heads' residual units,
//! `layerK_rn` and output convs, ~90% of a head's FLOPs — with 4× fewer multiplications than
//! direct convolution (F(2×2, 3×3) had 2.25×).
//!
//! Per 4×4 output tile the 6×6 input patch `d` becomes `V = Bᵀ d B`, each filter `U = G g Gᵀ`
//! (once per weight), and the 36 positions of the 6×6 transform domain are 36 independent GEMMs
//! `M = U · V` over the input channels; `Y = Aᵀ M A` gives the 4×4 outputs (interpolation points
//! 0, ±1, ±2, ∞, Lavin & Gray 2016). Tiles are processed in chunks (one per task) so the
//! transformed operands stay in cache. Both transforms run along whole tile rows: the input rows
//! are stored split into their four column phases (`x mod 4`), so tile `tx`'s six columns are
//! element `tx` and `tx + 1` of contiguous phase rows and every pass vectorises.

use super::Isa;
use super::gemm::{A, B, Cfg, Epilogue, Mat, PackedA, SendPtr, gemm};
use super::kernels::GemmKernel;
use super::pool::Buf;
use super::profile::busy;

/// Output tile side.
const M: usize = 4;
/// Transform side, `M + 2`.
const T: usize = 6;
/// Transform positions, one GEMM each.
const P: usize = T * T;
/// Most tiles per chunk: the GEMMs are `[Co × Ci] · [Ci × TILES]`.
const TILES: usize = 128;

/// `G` (6×3), the filter transform.
const G: [[f64; 3]; T] = [
    [0.25, 0.0, 0.0],
    [-1.0 / 6.0, -1.0 / 6.0, -1.0 / 6.0],
    [-1.0 / 6.0, 1.0 / 6.0, -1.0 / 6.0],
    [1.0 / 24.0, 1.0 / 12.0, 1.0 / 6.0],
    [1.0 / 24.0, -1.0 / 12.0, 1.0 / 6.0],
    [0.0, 0.0, 1.0],
];

/// The 36 transformed filter matrices `U_ξν` `[Co, Ci]`, packed as GEMM A operands.
pub struct WinogradWeights {
    co: usize,
    ci: usize,
    u: Vec<PackedA>,
}

impl WinogradWeights {
    /// `w` is a `[Co, Ci, 3, 3]` conv weight; `U` is packed for `kernel`.
    pub fn new(kernel: GemmKernel, w: &[f32], co: usize, ci: usize) -> Self {
        let mut u = vec![0f32; P * co * ci];
        for o in 0..co {
            for i in 0..ci {
                let g = &w[(o * ci + i) * 9..(o * ci + i) * 9 + 9];
                // U = G g Gᵀ, summed in f64 so U carries one rounding.
                for (r, gr) in G.iter().enumerate() {
                    for (c, gc) in G.iter().enumerate() {
                        let mut s = 0f64;
                        for a in 0..3 {
                            for b in 0..3 {
                                s += gr[a] * g[a * 3 + b] as f64 * gc[b];
                            }
                        }
                        u[((r * T + c) * co + o) * ci + i] = s as f32;
                    }
                }
            }
        }
        let u = (0..P).map(|p| PackedA::new(kernel, co, ci, Mat { data: &u[p * co * ci..(p + 1) * co * ci], row_stride: ci, col_stride: 1 })).collect();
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
    let (th, tw) = (h.div_ceil(M), w.div_ceil(M));
    let tiles = th * tw;
    // Smaller chunks on small maps, so every thread has one.
    let chunk = TILES.min(tiles.div_ceil(rayon::current_num_threads())).max(1);
    // A padded row (`M·tw + 2` columns) as four phases of `pl`: phase `ph` element `i` is
    // padded column `M·i + ph`.
    let pl = tw + 1;
    let optr = SendPtr(out.as_mut_ptr());
    let chunks: Vec<usize> = (0..tiles).step_by(chunk).collect();
    use rayon::prelude::*;
    // SAFETY (of the writes below): chunks write disjoint output tiles.
    chunks.par_iter().for_each(|&t0| busy(|| {
        let optr = optr;
        let tc = chunk.min(tiles - t0);
        let mut v = Buf::dirty(P * ci * tc);
        let mut m = Buf::dirty(P * co * tc);
        let (ty0, ty1) = (t0 / tw, (t0 + tc - 1) / tw);
        let span = |ty: usize| (if ty == ty0 { t0 % tw } else { 0 }, if ty == ty1 { (t0 + tc - 1) % tw + 1 } else { tw });
        // Input transform: V_ξν[ci][t] = (Bᵀ d B)_ξν, one tile row at a time from six
        // zero-padded (and ReLU'd) input rows split into phases.
        let mut rows = vec![0f32; T * M * pl];
        let mut cols = vec![0f32; T * M * pl];
        for c in 0..ci {
            let plane = &x[c * h * w..(c + 1) * h * w];
            for ty in ty0..=ty1 {
                for (k, row) in rows.chunks_exact_mut(M * pl).enumerate() {
                    let y = (M * ty + k) as isize - 1;
                    let src = (y >= 0 && (y as usize) < h).then(|| &plane[y as usize * w..(y as usize + 1) * w]);
                    split_phases(row, pl, src, relu_input);
                }
                let (tx0, tx1) = span(ty);
                input_tile_row(isa, &rows, &mut cols, pl, tx0, tx1, &mut v, c * tc + (ty * tw + tx0 - t0), ci * tc);
            }
        }
        for p in 0..P {
            let vp = Mat { data: &v[p * ci * tc..(p + 1) * ci * tc], row_stride: tc, col_stride: 1 };
            gemm(cfg.serial(), co, ci, tc, A::Packed(&wts.u[p]), B::Mat(vp), &mut m[p * co * tc..(p + 1) * co * tc], tc, false, Epilogue::default());
        }
        // Output transform, one tile row at a time into M full-width rows, then copied out.
        let mut sums = vec![0f32; M * T * tw];
        let mut outrows = vec![0f32; M * M * tw];
        for o in 0..co {
            let bo = bias.map_or(0.0, |b| b[o]);
            for ty in ty0..=ty1 {
                let (tx0, tx1) = span(ty);
                output_tile_row(isa, &m, o * tc + (ty * tw + tx0 - t0), co * tc, tx0, tx1, &mut sums, &mut outrows);
                for r in 0..M {
                    let y = M * ty + r;
                    if y >= h {
                        break;
                    }
                    let (x0, x1) = (M * tx0, (M * tx1).min(w));
                    let idx = (o * h + y) * w;
                    let src = &outrows[r * M * tw + x0..r * M * tw + x1];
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

/// One input row (`None`: padding) into `row`'s four phases of `pl` (see [`conv3x3`]), ReLU'd
/// if asked: input column `x` is padded column `x + 1`.
fn split_phases(row: &mut [f32], pl: usize, src: Option<&[f32]>, relu: bool) {
    row.fill(0.0);
    let Some(src) = src else { return };
    let f = |v: f32| if relu { v.max(0.0) } else { v };
    for (x, &val) in src.iter().enumerate() {
        let col = x + 1;
        row[(col % M) * pl + col / M] = f(val);
    }
}

/// `Bᵀ e` of six values (also `e B` of a row). Bᵀ = [[4,0,-5,0,1,0], [0,-4,-4,1,1,0],
/// [0,4,-4,-1,1,0], [0,-2,-1,2,1,0], [0,2,-1,-2,1,0], [0,4,0,-5,0,1]].
#[inline(always)]
fn bt(e: [f32; T]) -> [f32; T] {
    let [e0, e1, e2, e3, e4, e5] = e;
    [
        4.0 * e0 - 5.0 * e2 + e4,
        e3 + e4 - 4.0 * (e1 + e2),
        e4 - e3 + 4.0 * (e1 - e2),
        e4 - e2 + 2.0 * (e3 - e1),
        e4 - e2 + 2.0 * (e1 - e3),
        4.0 * e1 - 5.0 * e3 + e5,
    ]
}

/// `Aᵀ e` of six values (also `e A` of a row). Aᵀ = [[1,1,1,1,1,0], [0,1,-1,2,-2,0],
/// [0,1,1,4,4,0], [0,1,-1,8,-8,1]].
#[inline(always)]
fn at(e: [f32; T]) -> [f32; M] {
    let [e0, e1, e2, e3, e4, e5] = e;
    let (s12, d12, s34, d34) = (e1 + e2, e1 - e2, e3 + e4, e3 - e4);
    [e0 + s12 + s34, d12 + 2.0 * d34, s12 + 4.0 * s34, d12 + 8.0 * d34 + e5]
}

super::math::multiversion! {
    /// `Bᵀ d B` of the tiles `tx0..tx1` of one tile row, from six padded input rows split into
    /// phases (`rows`, `M·pl` floats each; `cols` the same size, scratch), into
    /// `v[p·pstride + base + (tx - tx0)]` for the 36 positions `p`.
    pub fn input_tile_row(rows: &[f32], cols: &mut [f32], pl: usize, tx0: usize, tx1: usize, v: &mut [f32], base: usize, pstride: usize) {
        let rl = M * pl;
        // Bᵀ d on columns, pointwise along the (phase-split) rows.
        let d: [&[f32]; T] = std::array::from_fn(|k| &rows[k * rl..(k + 1) * rl]);
        {
            let mut it = cols.chunks_exact_mut(rl);
            let mut c: [&mut [f32]; T] = std::array::from_fn(|_| it.next().expect("T rows"));
            for j in 0..rl {
                let o = bt(std::array::from_fn(|k| d[k][j]));
                for (cr, ov) in c.iter_mut().zip(o) {
                    cr[j] = ov;
                }
            }
        }
        // (·) B on rows: tile tx reads phases 0-3 at tx and phases 0-1 at tx + 1.
        let n = tx1 - tx0;
        for r in 0..T {
            let cr = &cols[r * rl..(r + 1) * rl];
            let ph: [&[f32]; M] = std::array::from_fn(|q| &cr[q * pl + tx0..q * pl + tx1 + 1]);
            let mut outs: [&mut [f32]; T] = {
                let mut rest = &mut v[(r * T) * pstride + base..];
                std::array::from_fn(|q| {
                    let (head, tail) = std::mem::take(&mut rest).split_at_mut(if q + 1 < T { pstride } else { n });
                    rest = tail;
                    &mut head[..n]
                })
            };
            for i in 0..n {
                let o = bt([ph[0][i], ph[1][i], ph[2][i], ph[3][i], ph[0][i + 1], ph[1][i + 1]]);
                for (dst, ov) in outs.iter_mut().zip(o) {
                    dst[i] = ov;
                }
            }
        }
    }
}

super::math::multiversion! {
    /// `Aᵀ M A` of the tiles `tx0..tx1` of one tile row, reading `m[p·pstride + base + (tx - tx0)]`,
    /// into `M` output rows of `M·tw` floats (`out`); `sums` is scratch of `M·T·tw` floats.
    pub fn output_tile_row(m: &[f32], base: usize, pstride: usize, tx0: usize, tx1: usize, sums: &mut [f32], out: &mut [f32]) {
        let n = tx1 - tx0;
        let tw = sums.len() / (M * T);
        let mp: [&[f32]; P] = std::array::from_fn(|p| &m[p * pstride + base..p * pstride + base + n]);
        // Aᵀ M on columns: sums[y][cc][i] for output row y and transform column cc.
        for cc in 0..T {
            let mut it = sums.chunks_exact_mut(tw).skip(cc).step_by(T);
            let mut s: [&mut [f32]; M] = std::array::from_fn(|_| &mut it.next().expect("M rows")[..n]);
            for i in 0..n {
                let y = at(std::array::from_fn(|r| mp[r * T + cc][i]));
                for (sy, yv) in s.iter_mut().zip(y) {
                    sy[i] = yv;
                }
            }
        }
        // (·) A on rows, interleaving each tile's M columns into the output row.
        for (y, orow) in out.chunks_exact_mut(M * tw).enumerate() {
            let s: [&[f32]; T] = std::array::from_fn(|cc| &sums[(y * T + cc) * tw..(y * T + cc) * tw + n]);
            for (i, dst) in orow[M * tx0..M * tx1].chunks_exact_mut(M).enumerate() {
                dst.copy_from_slice(&at(std::array::from_fn(|cc| s[cc][i])));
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
        // 69×71: partial tiles both ways; 18×18 tiles = 324 on 2 threads: chunks of TILES = 128,
        // the second starting mid tile-row (128 = 7·18 + 2), the last a short one.
        let (ci, co, h, w) = (5, 7, 69, 71);
        let x: Vec<f32> = (0..ci * h * w).map(|i| ((i * 37 % 101) as f32 - 50.0) / 25.0).collect();
        let wt: Vec<f32> = (0..co * ci * 9).map(|i| ((i * 13 % 29) as f32 - 14.0) / 14.0).collect();
        let bias: Vec<f32> = (0..co).map(|o| o as f32 * 0.1).collect();
        let residual: Vec<f32> = (0..co * h * w).map(|i| (i % 7) as f32).collect();
        let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build().expect("pool");
        for (kernel, isa) in super::super::tests::packed_kernels() {
            let wts = WinogradWeights::new(kernel, &wt, co, ci);
            for relu in [false, true] {
                let mut out = vec![f32::NAN; co * h * w];
                pool.install(|| conv3x3(Cfg { kernel, threads: 2 }, isa, &x, h, w, &wts, relu, Some(&bias), Some(&residual), &mut out));
                let want = reference(&x, ci, h, w, &wt, co, relu);
                for (i, (a, b)) in out.iter().zip(&want).enumerate() {
                    let b = b + bias[i / (h * w)] + residual[i];
                    // F(4,3) rounding: the transforms' coefficients (up to 5 in Bᵀ, 8 in Aᵀ) take
                    // intermediates to ~100× the inputs, whose f32 ulps land ~1e-5 on the outputs
                    // (measured ≤ 2.1e-5 here and on a 37×29 map; F(2,3) kept under 2e-5).
                    assert!((a - b).abs() <= 5e-5 * b.abs().max(1.0), "{kernel:?} relu={relu} [{i}]: {a} vs {b}");
                }
            }
        }
    }
}
