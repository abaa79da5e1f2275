//! Fused attention of one head, on any of the packed kernels: for each block of `QB` queries, the
//! scores over all keys (`Nk × QB`, in L2) come from the micro-kernel, are softmaxed in place and
//! multiplied with the packed values — no N×N matrix ever leaves the cache.
//!
//! It is computed transposed so that nothing is transposed in between: `Sᵀ = K·Qᵀ` (keys as the
//! MR rows of A, packed once per head; the block's queries as NR-wide B panels) lands with each
//! key's QB scores contiguous. The softmax then runs down the columns with full vectors, and
//! those rows are already the A panels of `P·V` (MR values per key, QB apart), read in place —
//! for bf16 kernels after one pass that packs pairs of key rows. Each output row is scaled by its
//! 1/Σ at the end instead of normalising P.

use super::gemm::{Aligned, MAX_TILE, Mat, PackedA, PackedB};
use super::kernels::{Bf16Avx512, Bf16Emulated, Bf16EmulatedAvx2, F32Avx2, F32Avx512, GemmKernel, Kernel, steps};

/// Largest QB of any kernel.
const MAX_QB: usize = 96;

/// One head of `softmax(q·kᵀ·scale)·v`: `q` `[Nq, d]`, `k`/`v` `[Nk, d]` are strided views (row
/// stride = the full width); `out` rows have stride `ldo`. Returns false (doing nothing) on the
/// portable path and the AMX kernels, which have no fused kernel.
#[allow(clippy::too_many_arguments)]
pub fn attention_head(kernel: GemmKernel, nq: usize, nk: usize, d: usize, q: Mat<'_>, k: Mat<'_>, v: Mat<'_>, scale: f32, out: &mut [f32], ldo: usize) -> bool {
    if matches!(kernel, GemmKernel::Portable | GemmKernel::Bf16Amx | GemmKernel::Bf16AmxEmulated) || nq == 0 || nk == 0 || d == 0 {
        return false;
    }
    assert!(q.fits(nq, d) && k.fits(nk, d) && v.fits(nk, d), "attention operand out of bounds");
    assert!((nq - 1) * ldo + d <= out.len(), "attention output out of bounds");
    assert!(kernel.available(), "{kernel:?} kernels on a CPU without their instructions");
    // SAFETY: the kernel's features are present (asserted); bounds were checked above.
    unsafe {
        match kernel {
            #[cfg(target_arch = "x86_64")]
            GemmKernel::F32Avx2 => attention_avx2(nq, nk, d, q, k, v, scale, out, ldo),
            #[cfg(target_arch = "x86_64")]
            GemmKernel::F32Avx512 => attention_avx512(nq, nk, d, q, k, v, scale, out, ldo),
            #[cfg(target_arch = "x86_64")]
            GemmKernel::Bf16Avx512 => attention_bf16_avx512(nq, nk, d, q, k, v, scale, out, ldo),
            #[cfg(target_arch = "x86_64")]
            GemmKernel::Bf16Emulated if super::isa::Isa::Avx2.available() => attention_emulated_avx2(nq, nk, d, q, k, v, scale, out, ldo),
            GemmKernel::Bf16Emulated => attention_for::<Bf16Emulated>(nq, nk, d, q, k, v, scale, out, ldo),
            other => unreachable!("{other:?} has no fused attention here"),
        }
    }
    true
}

/// Declares `unsafe fn $name(..)` running [`attention_for`]`::<$K>` compiled with `$features`.
macro_rules! driver {
    ($name:ident, $K:ty, $features:literal) => {
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = $features)]
        #[allow(clippy::too_many_arguments)]
        unsafe fn $name(nq: usize, nk: usize, d: usize, q: Mat<'_>, k: Mat<'_>, v: Mat<'_>, scale: f32, out: &mut [f32], ldo: usize) {
            // SAFETY: forwarded contract of `attention_for`.
            unsafe { attention_for::<$K>(nq, nk, d, q, k, v, scale, out, ldo) }
        }
    };
}
driver!(attention_avx2, F32Avx2, "avx2,fma");
driver!(attention_avx512, F32Avx512, "avx512f,avx512vl,avx2,fma");
driver!(attention_bf16_avx512, Bf16Avx512, "avx512f,avx512vl,avx2,fma,avx512bf16");
driver!(attention_emulated_avx2, Bf16EmulatedAvx2, "avx2,fma");

/// # Safety
/// The CPU has `K`'s features; operands and output were bounds-checked by [`attention_head`].
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn attention_for<K: Kernel>(nq: usize, nk: usize, d: usize, q: Mat<'_>, k: Mat<'_>, v: Mat<'_>, scale: f32, out: &mut [f32], ldo: usize) {
    let (mr, nr, qb) = (K::MR, K::NR, K::QB);
    // SAFETY: Sᵀ has a row for every key of every MR panel (padding rows included) and QB columns,
    // so every kernel tile written or read stays inside it; output writes stay in checked rows.
    unsafe {
        let kp = PackedA::new_for::<K>(nk, d, k);
        let vp = PackedB::new_for::<K>(nk, d, v);
        let key_rows = nk.div_ceil(mr) * mr;
        let mut st = Aligned::new(key_rows * qb);
        let st = st.slice(key_rows * qb);
        // Columns past a short last block are read (into output rows that are dropped), never
        // written: they must hold finite values.
        st.fill(0.0);
        let mut pairs = Aligned::new(if K::KP > 1 { nk.div_ceil(2) * qb } else { 0 });
        let pairs = pairs.slice(if K::KP > 1 { nk.div_ceil(2) * qb } else { 0 });
        // Only a block's `cols` columns are packed; the rest is read like Sᵀ's (finite).
        pairs.fill(0.0);
        let mut edge = [0f32; MAX_TILE];
        let (mut mx, mut sum) = ([0f32; MAX_QB], [0f32; MAX_QB]);
        for i0 in (0..nq).step_by(qb) {
            let rows = qb.min(nq - i0);
            // Qᵀ of the block as B: [d, rows], zero-padded to the panel width.
            let qt = PackedB::new_for::<K>(d, rows, Mat { data: &q.data[i0 * q.row_stride..], row_stride: q.col_stride, col_stride: q.row_stride });
            let qpanels = rows.div_ceil(nr);
            for kq in 0..key_rows / mr {
                for p in 0..qpanels {
                    for pc in (0..d).step_by(K::KC) {
                        let kc = K::KC.min(d - pc);
                        K::tile(steps::<K>(kc), kp.panel(pc, kc, kq), qt.panel(pc, kc, p), st.as_mut_ptr().add(kq * mr * qb + p * nr), qb, pc > 0);
                    }
                }
            }
            // Softmax down each column (over the nk real keys) in f32, as `softmax_scaled_fast`
            // computes it: exp(s·scale − max·scale).
            let cols = qpanels * nr;
            mx[..cols].fill(f32::NEG_INFINITY);
            for row in st[..nk * qb].chunks_exact(qb) {
                for (m, &x) in mx[..cols].iter_mut().zip(&row[..cols]) {
                    *m = m.max(x);
                }
            }
            mx[..cols].iter_mut().for_each(|m| *m *= scale);
            sum[..cols].fill(0.0);
            for row in st[..nk * qb].chunks_exact_mut(qb) {
                for ((x, &m), s) in row[..cols].iter_mut().zip(&mx[..cols]).zip(&mut sum[..cols]) {
                    let e = super::math::exp(*x * scale - m);
                    *x = e;
                    *s += e;
                }
            }
            // The A operand of P·V: Sᵀ itself (f32), or its key rows packed in pairs (bf16).
            let pbase = if K::KP == 1 {
                st.as_ptr()
            } else {
                let words = bytemuck::cast_slice_mut::<f32, u32>(pairs);
                for (s, dst) in words.chunks_exact_mut(qb).enumerate() {
                    let row = |key: usize| &st[key * qb..][..cols];
                    K::pair_words(row(2 * s), (2 * s + 1 < nk).then(|| row(2 * s + 1)), &mut dst[..cols]);
                }
                pairs.as_ptr()
            };
            // O = P·V: the P panel of queries r0..r0+MR is Sᵀ's columns r0.., one step per key (pair).
            for r0 in (0..rows).step_by(mr) {
                let prow = mr.min(rows - r0);
                for p in 0..d.div_ceil(nr) {
                    let dcols = nr.min(d - p * nr);
                    for pc in (0..nk).step_by(K::KC) {
                        let kc = K::KC.min(nk - pc);
                        K::tile_qb(steps::<K>(kc), pbase.add(pc / K::KP * qb + r0), vp.panel(pc, kc, p), edge.as_mut_ptr(), nr, pc > 0);
                    }
                    for r in 0..prow {
                        let inv = 1.0 / sum[r0 + r];
                        let dst = &mut out[(i0 + r0 + r) * ldo + p * nr..(i0 + r0 + r) * ldo + p * nr + dcols];
                        for (o, &e) in dst.iter_mut().zip(&edge[r * nr..r * nr + dcols]) {
                            *o = e * inv;
                        }
                    }
                }
            }
        }
    }
}
