//! The f32 GEMM every CPU op reduces to.
//!
//! On CPUs with AVX-512 it is our own BLIS-style GEMM: B is packed into 32-wide column panels
//! (weights once, on first use), A into 12-row panels per block, and a 12×32 register-tile
//! micro-kernel (24 zmm accumulators) runs over them; the output columns are split over threads.
//! Convolutions feed it through an implicit-im2col packer, so no column buffer is ever built.
//! Elsewhere it falls back to matrixmultiply (AVX2/FMA).

use std::sync::OnceLock;

/// A strided read-only matrix view.
#[derive(Clone, Copy)]
pub struct Mat<'a> {
    pub data: &'a [f32],
    pub row_stride: usize,
    pub col_stride: usize,
}

impl Mat<'_> {
    /// Whether element (rows-1, cols-1) is inside the slice.
    fn fits(&self, rows: usize, cols: usize) -> bool {
        rows == 0 || cols == 0 || (rows - 1) * self.row_stride + (cols - 1) * self.col_stride < self.data.len()
    }
    #[inline(always)]
    fn at(&self, r: usize, c: usize) -> f32 {
        self.data[r * self.row_stride + c * self.col_stride]
    }
}

/// The B operand `[K, N]` read by the implicit im2col of a convolution:
/// row `(c, ky, kx)`, column = output pixel `oy·wo + ox`.
#[derive(Clone, Copy)]
pub struct ConvCols<'a> {
    pub x: &'a [f32],
    pub h: usize,
    pub w: usize,
    pub kh: usize,
    pub kw: usize,
    pub stride: usize,
    pub pad: usize,
    pub wo: usize,
    pub relu: bool,
}

impl ConvCols<'_> {
    /// Writes row `r` of the operand for output pixels `n0..n0+len` into `dst`.
    #[inline(always)]
    fn row_into(&self, r: usize, n0: usize, dst: &mut [f32]) {
        let (c, ky, kx) = (r / (self.kh * self.kw), (r / self.kw) % self.kh, r % self.kw);
        let plane = &self.x[c * self.h * self.w..(c + 1) * self.h * self.w];
        let (mut oy, mut ox) = (n0 / self.wo, n0 % self.wo);
        for d in dst.iter_mut() {
            let iy = (oy * self.stride + ky) as isize - self.pad as isize;
            let ix = (ox * self.stride + kx) as isize - self.pad as isize;
            let v = if iy >= 0 && (iy as usize) < self.h && ix >= 0 && (ix as usize) < self.w {
                plane[iy as usize * self.w + ix as usize]
            } else {
                0.0
            };
            *d = if self.relu { v.max(0.0) } else { v };
            ox += 1;
            if ox == self.wo {
                ox = 0;
                oy += 1;
            }
        }
    }
}

pub enum B<'a> {
    Mat(Mat<'a>),
    Packed(&'a PackedB),
    Conv(ConvCols<'a>),
}

const MR: usize = 12;
const NR: usize = 32;
const KC: usize = 256;
const MC: usize = 144;
const NC: usize = 1024;

/// B packed for the micro-kernel: for each KC block of rows, each NR-wide panel of columns,
/// `kc × NR` values (zero-padded past N).
pub struct PackedB {
    k: usize,
    n: usize,
    data: Vec<f32>,
}

impl PackedB {
    pub fn new(k: usize, n: usize, b: Mat<'_>) -> Self {
        assert!(b.fits(k, n), "packed operand out of bounds");
        let panels = n.div_ceil(NR);
        let mut data = vec![0f32; k * panels * NR];
        for pc in (0..k).step_by(KC) {
            let kc = KC.min(k - pc);
            let block = &mut data[pc * panels * NR..(pc + kc) * panels * NR];
            for p in 0..panels {
                let cols = NR.min(n - p * NR);
                let panel = &mut block[p * kc * NR..(p + 1) * kc * NR];
                for kk in 0..kc {
                    for c in 0..cols {
                        panel[kk * NR + c] = b.at(pc + kk, p * NR + c);
                    }
                }
            }
        }
        Self { k, n, data }
    }

    fn panel(&self, pc: usize, kc: usize, p: usize) -> &[f32] {
        let panels = self.n.div_ceil(NR);
        let base = pc * panels * NR + p * kc * NR;
        &self.data[base..base + kc * NR]
    }
}

/// A lazily packed copy of a weight, made the first time it is used as a B operand.
#[derive(Default)]
pub struct PackCache(OnceLock<Option<PackedB>>);

impl PackCache {
    /// The packed `[k, n]` operand, or None where the fallback GEMM is in use.
    pub fn get(&self, k: usize, n: usize, b: Mat<'_>) -> Option<&PackedB> {
        self.0.get_or_init(|| has_avx512().then(|| PackedB::new(k, n, b))).as_ref()
    }
}

pub fn has_avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        static HAS: OnceLock<bool> = OnceLock::new();
        *HAS.get_or_init(|| std::arch::is_x86_feature_detected!("avx512f"))
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// `c[m×n] (row stride ldc) (+)= a[m×k] · b[k×n]`; `accumulate` adds to c instead of overwriting.
/// `threads > 1` splits the columns over rayon's pool.
#[allow(clippy::too_many_arguments)]
pub fn gemm(m: usize, k: usize, n: usize, a: Mat<'_>, b: B<'_>, c: &mut [f32], ldc: usize, accumulate: bool, threads: usize) {
    assert!(a.fits(m, k), "gemm A out of bounds");
    assert!(m == 0 || n == 0 || (m - 1) * ldc + n <= c.len(), "gemm output out of bounds");
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            for r in 0..m {
                c[r * ldc..r * ldc + n].fill(0.0);
            }
        }
        return;
    }
    match &b {
        B::Mat(bm) => assert!(bm.fits(k, n), "gemm B out of bounds"),
        B::Packed(p) => assert!(p.k == k && p.n == n, "packed B is {}×{}, expected {k}×{n}", p.k, p.n),
        B::Conv(cc) => assert!(cc.kh * cc.kw > 0 && k % (cc.kh * cc.kw) == 0 && k / (cc.kh * cc.kw) * cc.h * cc.w <= cc.x.len()),
    }
    if !has_avx512() {
        fallback(m, k, n, a, b, c, ldc, accumulate);
        return;
    }
    // Split the NR panels of the output columns between threads when the work is worth it.
    let panels = n.div_ceil(NR);
    let parts = if threads > 1 && (m * n * k) >= (1 << 21) && panels >= 2 { threads.min(panels) } else { 1 };
    if parts == 1 {
        // SAFETY: AVX-512F was detected; bounds were checked above.
        unsafe { serial(m, k, 0, n, a, &b, c.as_mut_ptr(), ldc, accumulate) };
        return;
    }
    let per = panels.div_ceil(parts) * NR;
    let cptr = SendPtr(c.as_mut_ptr());
    let b = &b;
    rayon::scope(|s| {
        for j0 in (0..n).step_by(per) {
            let j1 = (j0 + per).min(n);
            s.spawn(move |_| {
                let cptr = cptr;
                // SAFETY: each task writes a disjoint column range of c; bounds checked above.
                unsafe { serial(m, k, j0, j1, a, b, cptr.0, ldc, accumulate) };
            });
        }
    });
}

#[derive(Clone, Copy)]
struct SendPtr(*mut f32);
// SAFETY: used only to hand disjoint column ranges of one output to scoped tasks.
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}

/// 64-byte-aligned scratch for packed panels.
struct Aligned {
    buf: Vec<f32>,
    off: usize,
}

impl Aligned {
    fn new(len: usize) -> Self {
        let buf = vec![0f32; len + 16];
        let off = buf.as_ptr().align_offset(64).min(16);
        Self { buf, off }
    }
    fn slice(&mut self, len: usize) -> &mut [f32] {
        &mut self.buf[self.off..self.off + len]
    }
}

/// One thread's share: output columns `j0..j1`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn serial(m: usize, k: usize, j0: usize, j1: usize, a: Mat<'_>, b: &B<'_>, c: *mut f32, ldc: usize, accumulate: bool) {
    // SAFETY: callers pass in-bounds operands (checked in `gemm`) and a column range of c owned by this call.
    unsafe {
        let mut apack = Aligned::new(MC.div_ceil(MR) * MR * KC);
        let mut bpack = Aligned::new(NC.div_ceil(NR) * NR * KC);
        let mut edge = [0f32; MR * NR];
        for jc in (j0..j1).step_by(NC) {
            let nc = NC.min(j1 - jc);
            let npanels = nc.div_ceil(NR);
            for pc in (0..k).step_by(KC) {
                let kc = KC.min(k - pc);
                let first = pc == 0 && !accumulate;
                // Pack this block of B (unless the whole operand is prepacked).
                if !matches!(b, B::Packed(_)) {
                    let bp = bpack.slice(npanels * kc * NR);
                    for p in 0..npanels {
                        let cols = NR.min(nc - p * NR);
                        let panel = &mut bp[p * kc * NR..(p + 1) * kc * NR];
                        let mut row = [0f32; NR];
                        for kk in 0..kc {
                            match b {
                                B::Mat(bm) if bm.col_stride == 1 => {
                                    let s = (pc + kk) * bm.row_stride + jc + p * NR;
                                    row[..cols].copy_from_slice(&bm.data[s..s + cols]);
                                }
                                B::Mat(bm) => {
                                    for (cc, v) in row[..cols].iter_mut().enumerate() {
                                        *v = bm.at(pc + kk, jc + p * NR + cc);
                                    }
                                }
                                B::Conv(cv) => cv.row_into(pc + kk, jc + p * NR, &mut row[..cols]),
                                B::Packed(_) => unreachable!(),
                            }
                            row[cols..].fill(0.0);
                            panel[kk * NR..(kk + 1) * NR].copy_from_slice(&row);
                        }
                    }
                }
                for ic in (0..m).step_by(MC) {
                    let mc = MC.min(m - ic);
                    let mpanels = mc.div_ceil(MR);
                    let ap = apack.slice(mpanels * kc * MR);
                    for q in 0..mpanels {
                        let rows = MR.min(mc - q * MR);
                        let panel = &mut ap[q * kc * MR..(q + 1) * kc * MR];
                        for kk in 0..kc {
                            for r in 0..MR {
                                panel[kk * MR + r] = if r < rows { a.at(ic + q * MR + r, pc + kk) } else { 0.0 };
                            }
                        }
                    }
                    for p in 0..npanels {
                        let bpanel: &[f32] = match b {
                            B::Packed(pb) => pb.panel(pc, kc, jc / NR + p),
                            _ => &bpack.buf[bpack.off + p * kc * NR..bpack.off + (p + 1) * kc * NR],
                        };
                        let cols = NR.min(nc - p * NR);
                        for q in 0..mpanels {
                            let rows = MR.min(mc - q * MR);
                            let apanel = &ap[q * kc * MR..(q + 1) * kc * MR];
                            let ctile = c.add((ic + q * MR) * ldc + jc + p * NR);
                            if rows == MR && cols == NR {
                                kernel(kc, apanel.as_ptr(), bpanel.as_ptr(), ctile, ldc, !first);
                            } else {
                                kernel(kc, apanel.as_ptr(), bpanel.as_ptr(), edge.as_mut_ptr(), NR, false);
                                for r in 0..rows {
                                    let dst = ctile.add(r * ldc);
                                    for cc in 0..cols {
                                        let v = edge[r * NR + cc];
                                        *dst.add(cc) = if first { v } else { *dst.add(cc) + v };
                                    }
                                }
                            }
                        }
                    }
                }
            }
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
#[allow(clippy::too_many_arguments)]
unsafe fn serial(_: usize, _: usize, _: usize, _: usize, _: Mat<'_>, _: &B<'_>, _: *mut f32, _: usize, _: bool) {
    unreachable!("AVX-512 path on a non-x86 target")
}

/// The 12×32 register tile: `c (+)= apanel · bpanel` over `kc`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn kernel(kc: usize, a: *const f32, b: *const f32, c: *mut f32, ldc: usize, accumulate: bool) {
    // SAFETY: a and b hold kc packed panels; c has MR rows of NR writable floats at stride ldc.
    unsafe {
        use std::arch::x86_64::*;
        let mut acc = [[_mm512_setzero_ps(); 2]; MR];
        for kk in 0..kc {
            let b0 = _mm512_loadu_ps(b.add(kk * NR));
            let b1 = _mm512_loadu_ps(b.add(kk * NR + 16));
            let ak = a.add(kk * MR);
            for (r, acc_r) in acc.iter_mut().enumerate() {
                let av = _mm512_set1_ps(*ak.add(r));
                acc_r[0] = _mm512_fmadd_ps(av, b0, acc_r[0]);
                acc_r[1] = _mm512_fmadd_ps(av, b1, acc_r[1]);
            }
        }
        for (r, acc_r) in acc.iter().enumerate() {
            let p = c.add(r * ldc);
            if accumulate {
                _mm512_storeu_ps(p, _mm512_add_ps(_mm512_loadu_ps(p), acc_r[0]));
                _mm512_storeu_ps(p.add(16), _mm512_add_ps(_mm512_loadu_ps(p.add(16)), acc_r[1]));
            } else {
                _mm512_storeu_ps(p, acc_r[0]);
                _mm512_storeu_ps(p.add(16), acc_r[1]);
            }
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
unsafe fn kernel(_: usize, _: *const f32, _: *const f32, _: *mut f32, _: usize, _: bool) {}

/// matrixmultiply for CPUs without AVX-512 (conv operands materialised in bands).
#[allow(clippy::too_many_arguments)]
fn fallback(m: usize, k: usize, n: usize, a: Mat<'_>, b: B<'_>, c: &mut [f32], ldc: usize, accumulate: bool) {
    let beta = if accumulate { 1.0 } else { 0.0 };
    let run = |b: Mat<'_>, c: &mut [f32], n: usize| {
        // SAFETY: operands were bounds-checked by the caller.
        unsafe {
            matrixmultiply::sgemm(
                m,
                k,
                n,
                1.0,
                a.data.as_ptr(),
                a.row_stride as isize,
                a.col_stride as isize,
                b.data.as_ptr(),
                b.row_stride as isize,
                b.col_stride as isize,
                beta,
                c.as_mut_ptr(),
                ldc as isize,
                1,
            )
        }
    };
    match b {
        B::Mat(bm) => run(bm, c, n),
        B::Packed(_) => unreachable!("operands are only packed on the AVX-512 path"),
        B::Conv(cv) => {
            let band = ((4 << 20) / k.max(1)).clamp(1, n);
            let mut cols = vec![0f32; k * band];
            for n0 in (0..n).step_by(band) {
                let nb = band.min(n - n0);
                for r in 0..k {
                    cv.row_into(r, n0, &mut cols[r * nb..(r + 1) * nb]);
                }
                run(Mat { data: &cols[..k * nb], row_stride: nb, col_stride: 1 }, &mut c[n0..], nb);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive(m: usize, k: usize, n: usize, a: &[f32], b: &[f32]) -> Vec<f32> {
        let mut c = vec![0f32; m * n];
        for i in 0..m {
            for j in 0..n {
                c[i * n + j] = (0..k).map(|p| a[i * k + p] as f64 * b[p * n + j] as f64).sum::<f64>() as f32;
            }
        }
        c
    }

    fn values(n: usize, seed: u32) -> Vec<f32> {
        (0..n).map(|i| (((i as u32).wrapping_mul(2654435761).wrapping_add(seed) >> 8) % 1000) as f32 / 500.0 - 1.0).collect()
    }

    #[test]
    fn all_operand_kinds_match_a_naive_product() {
        // Sizes straddle every block edge: MR=12, NR=32, KC=256, MC=144, NC=1024.
        for &(m, k, n) in &[(1, 1, 1), (13, 257, 33), (145, 300, 1030), (30, 70, 64), (200, 513, 100)] {
            let a = values(m * k, 1);
            let b = values(k * n, 2);
            let want = naive(m, k, n, &a, &b);
            let am = Mat { data: &a, row_stride: k, col_stride: 1 };
            let bm = Mat { data: &b, row_stride: n, col_stride: 1 };
            let packed = PackedB::new(k, n, bm);
            for (name, bop) in [("mat", B::Mat(bm)), ("packed", B::Packed(&packed))] {
                if matches!(bop, B::Packed(_)) && !has_avx512() {
                    continue; // packed operands only exist on the AVX-512 path
                }
                let mut c = vec![0f32; m * n];
                gemm(m, k, n, am, bop, &mut c, n, false, 2);
                for (i, (x, y)) in c.iter().zip(&want).enumerate() {
                    // f32 accumulation of k ≤ 513 products of magnitude ≤ 1.
                    assert!((x - y).abs() <= 1e-5 * k as f32, "{name} {m}×{k}×{n} [{i}]: {x} vs {y}");
                }
            }
        }
    }
}
