//! The f32 GEMM every CPU op reduces to.
//!
//! On CPUs with AVX-512 it is our own BLIS-style GEMM: B is packed into 32-wide column panels
//! (weights once, on first use), A into 12-row panels per block, and a 12×32 register-tile
//! micro-kernel (24 zmm accumulators) runs over them; the output columns are split over threads.
//! Convolutions feed it through an implicit-im2col packer, so no column buffer is ever built.
//! Elsewhere it falls back to matrixmultiply (AVX2/FMA).

use std::sync::OnceLock;

use super::pool::Buf;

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
    /// Writes row `r` of the operand for output pixels `n0..n0+len` into `dst`, one output-row
    /// segment at a time (a shifted copy of an input row when the stride is 1).
    #[inline(always)]
    fn row_into(&self, r: usize, n0: usize, dst: &mut [f32]) {
        let (c, ky, kx) = (r / (self.kh * self.kw), (r / self.kw) % self.kh, r % self.kw);
        let plane = &self.x[c * self.h * self.w..(c + 1) * self.h * self.w];
        let (mut n, mut d) = (n0, 0);
        while d < dst.len() {
            let (oy, ox0) = (n / self.wo, n % self.wo);
            let run = (self.wo - ox0).min(dst.len() - d);
            let seg = &mut dst[d..d + run];
            let iy = (oy * self.stride + ky) as isize - self.pad as isize;
            if iy < 0 || iy >= self.h as isize {
                seg.fill(0.0);
            } else {
                let src = &plane[iy as usize * self.w..(iy as usize + 1) * self.w];
                if self.stride == 1 {
                    // ix = ox + off; valid where 0 ≤ ix < w.
                    let off = kx as isize - self.pad as isize;
                    let lo = (ox0 as isize).max(-off).min((ox0 + run) as isize) as usize;
                    let hi = ((ox0 + run) as isize).min(self.w as isize - off).max(lo as isize) as usize;
                    seg[..lo - ox0].fill(0.0);
                    let mid = &mut seg[lo - ox0..hi - ox0];
                    mid.copy_from_slice(&src[(lo as isize + off) as usize..(hi as isize + off) as usize]);
                    if self.relu {
                        mid.iter_mut().for_each(|v| *v = v.max(0.0));
                    }
                    seg[hi - ox0..].fill(0.0);
                } else {
                    for (i, v) in seg.iter_mut().enumerate() {
                        let ix = ((ox0 + i) * self.stride + kx) as isize - self.pad as isize;
                        let x = if ix >= 0 && (ix as usize) < self.w { src[ix as usize] } else { 0.0 };
                        *v = if self.relu { x.max(0.0) } else { x };
                    }
                }
            }
            d += run;
            n += run;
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
    data: Buf,
}

impl PackedB {
    pub fn new(k: usize, n: usize, b: Mat<'_>) -> Self {
        assert!(b.fits(k, n), "packed operand out of bounds");
        let panels = n.div_ceil(NR);
        // Every element is written below (panels are zero-padded by the packer).
        let mut data = Buf::dirty(k * panels * NR);
        for pc in (0..k).step_by(KC) {
            let kc = KC.min(k - pc);
            let block = &mut data[pc * panels * NR..(pc + kc) * panels * NR];
            for p in 0..panels {
                let panel = &mut block[p * kc * NR..(p + 1) * kc * NR];
                pack_b_panel(&b, pc, kc, p * NR, NR.min(n - p * NR), panel);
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

/// `b` packed for the AVX-512 kernel, or None where the fallback GEMM is in use.
pub fn pack_b(k: usize, n: usize, b: Mat<'_>) -> Option<PackedB> {
    has_avx512().then(|| PackedB::new(k, n, b))
}

/// Lazily packed copies of a weight, made the first time it is used as a GEMM operand
/// (B for a linear weight, A for a conv weight).
#[derive(Default)]
pub struct PackCache {
    b: OnceLock<Option<PackedB>>,
    a: OnceLock<Option<PackedA>>,
    winograd: OnceLock<Option<super::winograd::WinogradWeights>>,
}

impl PackCache {
    /// The packed `[k, n]` B operand, or None where the fallback GEMM is in use.
    pub fn b(&self, k: usize, n: usize, b: Mat<'_>) -> Option<&PackedB> {
        self.b.get_or_init(|| pack_b(k, n, b)).as_ref()
    }

    /// The Winograd-transformed `[co, ci, 3, 3]` weight, or None where the fallback GEMM is in use.
    pub fn winograd(&self, co: usize, ci: usize, w: &[f32]) -> Option<&super::winograd::WinogradWeights> {
        self.winograd.get_or_init(|| has_avx512().then(|| super::winograd::WinogradWeights::new(w, co, ci))).as_ref()
    }

    /// The packed `[m, k]` A operand, or None where the fallback GEMM is in use.
    pub fn a(&self, m: usize, k: usize, a: Mat<'_>) -> Option<&PackedA> {
        self.a.get_or_init(|| has_avx512().then(|| PackedA::new(m, k, a))).as_ref()
    }
}

/// Rows `pc..pc+kc`, columns `j..j+cols` of `b` into a zero-padded `kc × NR` panel.
fn pack_b_panel(b: &Mat<'_>, pc: usize, kc: usize, j: usize, cols: usize, panel: &mut [f32]) {
    if b.col_stride == 1 {
        for kk in 0..kc {
            let s = (pc + kk) * b.row_stride + j;
            panel[kk * NR..kk * NR + cols].copy_from_slice(&b.data[s..s + cols]);
            panel[kk * NR + cols..(kk + 1) * NR].fill(0.0);
        }
    } else {
        // A transposed source (a weight `[N, K]` read as Kᵀ): each column is a contiguous run.
        if cols < NR {
            panel.fill(0.0);
        }
        for c in 0..cols {
            let base = (j + c) * b.col_stride + pc * b.row_stride;
            for kk in 0..kc {
                panel[kk * NR + c] = b.data[base + kk * b.row_stride];
            }
        }
    }
}

/// Rows `i..i+rows`, columns `pc..pc+kc` of `a` into a zero-padded `kc × MR` panel.
fn pack_a_panel(a: &Mat<'_>, pc: usize, kc: usize, i: usize, rows: usize, panel: &mut [f32]) {
    if rows < MR {
        panel.fill(0.0);
    }
    for r in 0..rows {
        let base = (i + r) * a.row_stride + pc * a.col_stride;
        for kk in 0..kc {
            panel[kk * MR + r] = a.data[base + kk * a.col_stride];
        }
    }
}

/// The A operand `[M, K]`: a strided matrix, packed per block as needed, or packed once.
#[derive(Clone, Copy)]
pub enum A<'a> {
    Mat(Mat<'a>),
    Packed(&'a PackedA),
}

/// A packed for the micro-kernel (conv weights, once): for each KC block, each MR-row panel,
/// `kc × MR` values (zero-padded past M).
pub struct PackedA {
    m: usize,
    k: usize,
    mpanels: usize,
    data: Aligned,
}

impl PackedA {
    pub fn new(m: usize, k: usize, a: Mat<'_>) -> Self {
        assert!(a.fits(m, k), "packed operand out of bounds");
        let mpanels = m.div_ceil(MR);
        let mut data = Aligned::new(mpanels * MR * k);
        let buf = data.slice(mpanels * MR * k);
        for pc in (0..k).step_by(KC) {
            let kc = KC.min(k - pc);
            for q in 0..mpanels {
                let panel = &mut buf[pc * mpanels * MR + q * kc * MR..pc * mpanels * MR + (q + 1) * kc * MR];
                pack_a_panel(&a, pc, kc, q * MR, MR.min(m - q * MR), panel);
            }
        }
        Self { m, k, mpanels, data }
    }

    fn panel(&self, pc: usize, kc: usize, q: usize) -> *const f32 {
        let base = pc * self.mpanels * MR + q * kc * MR;
        self.data.buf[self.data.off + base..self.data.off + base + kc * MR].as_ptr()
    }
}

/// Work fused into the last store of each output tile, while it is still in L1:
/// `c[i][j] = act(c[i][j] + row_bias[i] + col_bias[j]) + residual[i·ldc + j]`.
#[derive(Clone, Copy, Default)]
pub struct Epilogue<'a> {
    pub row_bias: Option<&'a [f32]>,
    pub col_bias: Option<&'a [f32]>,
    pub act: crate::backend::Act,
    /// Same layout as the output (row stride `ldc`).
    pub residual: Option<&'a [f32]>,
}

impl Epilogue<'_> {
    fn is_noop(&self) -> bool {
        self.row_bias.is_none() && self.col_bias.is_none() && self.residual.is_none() && self.act == crate::backend::Act::None
    }

    /// Applies to `row` = output row `i`, columns `j..j+row.len()`.
    #[inline(always)]
    fn apply(&self, row: &mut [f32], i: usize, j: usize, ldc: usize) {
        use crate::backend::Act;
        let n = row.len();
        if let Some(b) = self.row_bias {
            let b = b[i];
            row.iter_mut().for_each(|v| *v += b);
        }
        if let Some(b) = self.col_bias {
            row.iter_mut().zip(&b[j..j + n]).for_each(|(v, b)| *v += b);
        }
        match self.act {
            Act::None => {}
            Act::Gelu => row.iter_mut().for_each(|v| *v = super::math::gelu(*v)),
            Act::Relu => row.iter_mut().for_each(|v| *v = v.max(0.0)),
        }
        if let Some(r) = self.residual {
            row.iter_mut().zip(&r[i * ldc + j..i * ldc + j + n]).for_each(|(v, r)| *v += r);
        }
    }
}

/// Whether our AVX-512 kernels run. `D2VIZ_CPU_KERNELS=portable` forces the portable path
/// (matrixmultiply, direct convolution), e.g. to test it on an AVX-512 machine.
pub fn has_avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        static HAS: OnceLock<bool> = OnceLock::new();
        *HAS.get_or_init(|| {
            std::env::var("D2VIZ_CPU_KERNELS").map_or(true, |v| v != "portable") && std::arch::is_x86_feature_detected!("avx512f")
        })
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// `c[m×n] (row stride ldc) (+)= a[m×k] · b[k×n]`; `accumulate` adds to c instead of overwriting.
/// `threads > 1` splits the columns over rayon's pool.
#[allow(clippy::too_many_arguments)]
pub fn gemm(m: usize, k: usize, n: usize, a: A<'_>, b: B<'_>, c: &mut [f32], ldc: usize, accumulate: bool, ep: Epilogue<'_>, threads: usize) {
    match a {
        A::Mat(am) => assert!(am.fits(m, k), "gemm A out of bounds"),
        A::Packed(p) => assert!(p.m == m && p.k == k, "packed A is {}×{}, expected {m}×{k}", p.m, p.k),
    }
    assert!(m == 0 || n == 0 || (m - 1) * ldc + n <= c.len(), "gemm output out of bounds");
    if m == 0 || n == 0 {
        return;
    }
    if let Some(r) = ep.residual {
        assert!((m - 1) * ldc + n <= r.len(), "gemm residual out of bounds");
    }
    assert!(ep.row_bias.is_none_or(|b| b.len() >= m) && ep.col_bias.is_none_or(|b| b.len() >= n), "gemm bias too short");
    if k == 0 {
        for r in 0..m {
            let row = &mut c[r * ldc..r * ldc + n];
            if !accumulate {
                row.fill(0.0);
            }
            ep.apply(row, r, 0, ldc);
        }
        return;
    }
    match &b {
        B::Mat(bm) => assert!(bm.fits(k, n), "gemm B out of bounds"),
        B::Packed(p) => assert!(p.k == k && p.n == n, "packed B is {}×{}, expected {k}×{n}", p.k, p.n),
        B::Conv(cc) => assert!(cc.kh * cc.kw > 0 && k.is_multiple_of(cc.kh * cc.kw) && k / (cc.kh * cc.kw) * cc.h * cc.w <= cc.x.len()),
    }
    if !has_avx512() {
        fallback(m, k, n, a, b, c, ldc, accumulate);
        if !ep.is_noop() {
            for r in 0..m {
                ep.apply(&mut c[r * ldc..r * ldc + n], r, 0, ldc);
            }
        }
        return;
    }
    // Split the NR panels of the output columns between threads when the work is worth it.
    let panels = n.div_ceil(NR);
    let parts = if threads > 1 && (m * n * k) >= (1 << 21) && panels >= 2 { threads.min(panels) } else { 1 };
    if parts == 1 {
        // SAFETY: AVX-512F was detected; bounds were checked above.
        unsafe { serial(m, k, 0, n, a, &b, c.as_mut_ptr(), ldc, accumulate, ep) };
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
                unsafe { serial(m, k, j0, j1, a, b, cptr.0, ldc, accumulate, ep) };
            });
        }
    });
}

#[derive(Clone, Copy)]
struct SendPtr(*mut f32);
// SAFETY: used only to hand disjoint column ranges of one output to scoped tasks.
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}

/// 64-byte-aligned scratch for packed panels (from the pool: packers write every element).
struct Aligned {
    buf: Buf,
    off: usize,
}

impl Aligned {
    fn new(len: usize) -> Self {
        let buf = Buf::dirty(len + 16);
        let off = buf.as_ptr().align_offset(64).min(16);
        Self { buf, off }
    }
    fn slice(&mut self, len: usize) -> &mut [f32] {
        &mut self.buf[self.off..self.off + len]
    }
}

/// One thread's share: output columns `j0..j1`.
///
/// With B prepacked (linear weights) the A block is packed once per (K block, M block) and run
/// against every B panel of the share; otherwise B is packed per (N block, K block) and A per
/// M block inside it, unless A is prepacked too (conv weights).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn serial(m: usize, k: usize, j0: usize, j1: usize, a: A<'_>, b: &B<'_>, c: *mut f32, ldc: usize, accumulate: bool, ep: Epilogue<'_>) {
    // SAFETY: callers pass in-bounds operands (checked in `gemm`) and a column range of c owned by this call.
    unsafe {
        let mut apack = Aligned::new(MC.div_ceil(MR) * MR * KC);
        let mut edge = [0f32; MR * NR];
        // The A panels of block (pc, ic): prepacked, or packed now into `apack`.
        let a_panels = |pc: usize, kc: usize, ic: usize, mc: usize, apack: &mut Aligned| -> Vec<*const f32> {
            let mpanels = mc.div_ceil(MR);
            match a {
                A::Packed(pa) => (0..mpanels).map(|q| pa.panel(pc, kc, ic / MR + q)).collect(),
                A::Mat(am) => {
                    let ap = apack.slice(mpanels * kc * MR);
                    for q in 0..mpanels {
                        pack_a_panel(&am, pc, kc, ic + q * MR, MR.min(mc - q * MR), &mut ap[q * kc * MR..(q + 1) * kc * MR]);
                    }
                    let base = ap.as_ptr();
                    (0..mpanels).map(|q| base.add(q * kc * MR)).collect()
                }
            }
        };
        let noop = ep.is_noop();
        let mut tile = |apanel: *const f32, bpanel: *const f32, kc: usize, i: usize, j: usize, rows: usize, cols: usize, first: bool, last: bool| {
            let ctile = c.add(i * ldc + j);
            if rows == MR && cols == NR {
                kernel::<MR>(kc, apanel, bpanel, ctile, ldc, !first);
            } else {
                kernel::<MR>(kc, apanel, bpanel, edge.as_mut_ptr(), NR, false);
                for r in 0..rows {
                    let dst = ctile.add(r * ldc);
                    for cc in 0..cols {
                        let v = edge[r * NR + cc];
                        *dst.add(cc) = if first { v } else { *dst.add(cc) + v };
                    }
                }
            }
            if last && !noop {
                for r in 0..rows {
                    ep.apply(std::slice::from_raw_parts_mut(ctile.add(r * ldc), cols), i + r, j, ldc);
                }
            }
        };
        if let B::Packed(pb) = b {
            for pc in (0..k).step_by(KC) {
                let kc = KC.min(k - pc);
                let first = pc == 0 && !accumulate;
                for ic in (0..m).step_by(MC) {
                    let mc = MC.min(m - ic);
                    let panels = a_panels(pc, kc, ic, mc, &mut apack);
                    for j in (j0..j1).step_by(NR) {
                        let bpanel = pb.panel(pc, kc, j / NR).as_ptr();
                        for (q, &ap) in panels.iter().enumerate() {
                            tile(ap, bpanel, kc, ic + q * MR, j, MR.min(mc - q * MR), NR.min(j1 - j), first, pc + kc == k);
                        }
                    }
                }
            }
            return;
        }
        let mut bpack = Aligned::new(NC.div_ceil(NR) * NR * KC);
        for jc in (j0..j1).step_by(NC) {
            let nc = NC.min(j1 - jc);
            let npanels = nc.div_ceil(NR);
            for pc in (0..k).step_by(KC) {
                let kc = KC.min(k - pc);
                let first = pc == 0 && !accumulate;
                let bp = bpack.slice(npanels * kc * NR);
                for p in 0..npanels {
                    let cols = NR.min(nc - p * NR);
                    let panel = &mut bp[p * kc * NR..(p + 1) * kc * NR];
                    match b {
                        B::Mat(bm) => pack_b_panel(bm, pc, kc, jc + p * NR, cols, panel),
                        B::Conv(cv) => {
                            let mut row = [0f32; NR];
                            for kk in 0..kc {
                                cv.row_into(pc + kk, jc + p * NR, &mut row[..cols]);
                                panel[kk * NR..(kk + 1) * NR].copy_from_slice(&row);
                            }
                        }
                        B::Packed(_) => unreachable!("handled above"),
                    }
                }
                let bbase = bp.as_ptr();
                for ic in (0..m).step_by(MC) {
                    let mc = MC.min(m - ic);
                    let panels = a_panels(pc, kc, ic, mc, &mut apack);
                    for p in 0..npanels {
                        let bpanel = bbase.add(p * kc * NR);
                        for (q, &ap) in panels.iter().enumerate() {
                            tile(ap, bpanel, kc, ic + q * MR, jc + p * NR, MR.min(mc - q * MR), NR.min(nc - p * NR), first, pc + kc == k);
                        }
                    }
                }
            }
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
#[allow(clippy::too_many_arguments)]
unsafe fn serial(_: usize, _: usize, _: usize, _: usize, _: A<'_>, _: &B<'_>, _: *mut f32, _: usize, _: bool, _: Epilogue<'_>) {
    unreachable!("AVX-512 path on a non-x86 target")
}

/// The 12×32 register tile: `c (+)= apanel · bpanel` over `kc`. The A panel holds MR values per
/// step `kk`, `AS` floats apart: MR for packed panels; attention reads its scores in place.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn kernel<const AS: usize>(kc: usize, a: *const f32, b: *const f32, c: *mut f32, ldc: usize, accumulate: bool) {
    // SAFETY: a holds kc steps of MR values at stride AS, b kc packed rows of NR; c has MR rows of
    // NR writable floats at stride ldc.
    unsafe {
        use std::arch::x86_64::*;
        let mut acc = [[_mm512_setzero_ps(); 2]; MR];
        for kk in 0..kc {
            let b0 = _mm512_loadu_ps(b.add(kk * NR));
            let b1 = _mm512_loadu_ps(b.add(kk * NR + 16));
            let ak = a.add(kk * AS);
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
unsafe fn kernel<const AS: usize>(_: usize, _: *const f32, _: *const f32, _: *mut f32, _: usize, _: bool) {}

/// Fused attention of one head on the AVX-512 path: for each block of `MR` queries, the scores
/// over all keys (`MR × Nk`, in L1) come from the micro-kernel, are softmaxed in place, packed as
/// an A block and multiplied with the packed values — no N×N matrix ever leaves the cache.
/// `q` `[Nq, d]`, `k`/`v` `[Nk, d]` are strided views (row stride = the full width); `out` rows
/// have stride `ldo`. Returns false (doing nothing) where AVX-512 is missing.
#[allow(clippy::too_many_arguments)]
pub fn attention_head(nq: usize, nk: usize, d: usize, q: Mat<'_>, k: Mat<'_>, v: Mat<'_>, scale: f32, out: &mut [f32], ldo: usize) -> bool {
    if !has_avx512() || nq == 0 || nk == 0 || d == 0 {
        return false;
    }
    assert!(q.fits(nq, d) && k.fits(nk, d) && v.fits(nk, d), "attention operand out of bounds");
    assert!((nq - 1) * ldo + d <= out.len(), "attention output out of bounds");
    // SAFETY: AVX-512F was detected; bounds were checked above.
    unsafe { attention_head_avx512(nq, nk, d, q, k, v, scale, out, ldo) };
    true
}

/// Queries per block of the fused attention: three NR-wide panels of Sᵀ, eight MR-row panels of P.
const QB: usize = 3 * NR;
const _: () = assert!(QB.is_multiple_of(NR) && QB.is_multiple_of(MR));

/// One head of `softmax(q·kᵀ·scale)·v`, computed transposed so that nothing is transposed in
/// between: per block of QB queries, `Sᵀ = K·Qᵀ` (keys as the MR rows of A, packed once per head;
/// the block's queries as NR-wide B panels) lands with each key's QB scores contiguous. The
/// softmax then runs down the columns with full vectors, and those rows are already the A panels
/// of `P·V` (MR values per key, QB apart), read in place. Each output row is scaled by its
/// 1/Σ at the end instead of normalising P.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn attention_head_avx512(nq: usize, nk: usize, d: usize, q: Mat<'_>, k: Mat<'_>, v: Mat<'_>, scale: f32, out: &mut [f32], ldo: usize) {
    // SAFETY: Sᵀ has a row for every key of every MR panel (padding rows included) and QB columns,
    // so every kernel tile written or read stays inside it; output writes stay in checked rows.
    unsafe {
        let kp = PackedA::new(nk, d, k);
        let vp = PackedB::new(nk, d, v);
        let key_rows = nk.div_ceil(MR) * MR;
        let mut st = Aligned::new(key_rows * QB);
        let st = st.slice(key_rows * QB);
        // Columns past a short last block are read (into output rows that are dropped), never written.
        st.fill(0.0);
        let mut edge = [0f32; MR * NR];
        let (mut mx, mut sum) = ([0f32; QB], [0f32; QB]);
        for i0 in (0..nq).step_by(QB) {
            let rows = QB.min(nq - i0);
            // Qᵀ of the block as B: [d, rows], zero-padded to QB columns.
            let qt = PackedB::new(d, rows, Mat { data: &q.data[i0 * q.row_stride..], row_stride: q.col_stride, col_stride: q.row_stride });
            let qpanels = rows.div_ceil(NR);
            for kq in 0..key_rows / MR {
                for p in 0..qpanels {
                    for pc in (0..d).step_by(KC) {
                        let kc = KC.min(d - pc);
                        kernel::<MR>(kc, kp.panel(pc, kc, kq), qt.panel(pc, kc, p).as_ptr(), st.as_mut_ptr().add(kq * MR * QB + p * NR), QB, pc > 0);
                    }
                }
            }
            // Softmax down each column (over the nk real keys), as `softmax_scaled_fast` computes
            // it: exp(s·scale − max·scale).
            let cols = qpanels * NR;
            mx[..cols].fill(f32::NEG_INFINITY);
            for row in st[..nk * QB].chunks_exact(QB) {
                for (m, &x) in mx[..cols].iter_mut().zip(&row[..cols]) {
                    *m = m.max(x);
                }
            }
            mx[..cols].iter_mut().for_each(|m| *m *= scale);
            sum[..cols].fill(0.0);
            for row in st[..nk * QB].chunks_exact_mut(QB) {
                for ((x, &m), s) in row[..cols].iter_mut().zip(&mx[..cols]).zip(&mut sum[..cols]) {
                    let e = super::math::exp(*x * scale - m);
                    *x = e;
                    *s += e;
                }
            }
            // O = P·V: the P panel of queries r0..r0+MR is Sᵀ's columns r0.., one row per key.
            for r0 in (0..rows).step_by(MR) {
                let prow = MR.min(rows - r0);
                for p in 0..d.div_ceil(NR) {
                    let dcols = NR.min(d - p * NR);
                    for pc in (0..nk).step_by(KC) {
                        let kc = KC.min(nk - pc);
                        kernel::<QB>(kc, st.as_ptr().add(pc * QB + r0), vp.panel(pc, kc, p).as_ptr(), edge.as_mut_ptr(), NR, pc > 0);
                    }
                    for r in 0..prow {
                        let inv = 1.0 / sum[r0 + r];
                        let dst = &mut out[(i0 + r0 + r) * ldo + p * NR..(i0 + r0 + r) * ldo + p * NR + dcols];
                        for (o, &e) in dst.iter_mut().zip(&edge[r * NR..r * NR + dcols]) {
                            *o = e * inv;
                        }
                    }
                }
            }
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
#[allow(clippy::too_many_arguments)]
unsafe fn attention_head_avx512(_: usize, _: usize, _: usize, _: Mat<'_>, _: Mat<'_>, _: Mat<'_>, _: f32, _: &mut [f32], _: usize) {
    unreachable!("AVX-512 path on a non-x86 target")
}

/// matrixmultiply for CPUs without AVX-512 (conv operands materialised in bands).
#[allow(clippy::too_many_arguments)]
fn fallback(m: usize, k: usize, n: usize, a: A<'_>, b: B<'_>, c: &mut [f32], ldc: usize, accumulate: bool) {
    let A::Mat(a) = a else { unreachable!("operands are only packed on the AVX-512 path") };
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
    fn fused_attention_matches_a_naive_softmax() {
        if !has_avx512() {
            return; // the fused kernel exists on the AVX-512 path only; the fallback is two GEMMs
        }
        // Query counts straddle QB=96 and MR=12, key counts MR and KC, head dims NR and KC.
        for &(nq, nk, d) in &[(1, 1, 4), (13, 7, 20), (97, 300, 64), (200, 25, 33), (96, 257, 300)] {
            let (q, k, v) = (values(nq * d, 3), values(nk * d, 4), values(nk * d, 5));
            let scale = (d as f32).powf(-0.5);
            let mut want = vec![0f64; nq * d];
            for i in 0..nq {
                let s: Vec<f64> = (0..nk).map(|j| (0..d).map(|c| q[i * d + c] as f64 * k[j * d + c] as f64).sum::<f64>() * scale as f64).collect();
                let m = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let e: Vec<f64> = s.iter().map(|x| (x - m).exp()).collect();
                let z: f64 = e.iter().sum();
                for c in 0..d {
                    want[i * d + c] = (0..nk).map(|j| e[j] / z * v[j * d + c] as f64).sum();
                }
            }
            fn view(x: &[f32], d: usize) -> Mat<'_> {
                Mat { data: x, row_stride: d, col_stride: 1 }
            }
            let mut out = vec![f32::NAN; nq * d];
            assert!(attention_head(nq, nk, d, view(&q, d), view(&k, d), view(&v, d), scale, &mut out, d));
            for (i, (x, y)) in out.iter().zip(&want).enumerate() {
                // Against f64: f32 rounding of the scores, a 2-ulp exp and f32 sums over ≤ 300
                // keys measured ≤ 9e-7 on these outputs (convex combinations of values ≤ 1);
                // 2e-6 is that with a margin, where a wrong scale, mask or normaliser is off by >1e-2.
                assert!((*x as f64 - y).abs() <= 2e-6, "{nq}×{nk} d{d} [{i}]: {x} vs {y}");
            }
        }
    }

    #[test]
    fn all_operand_kinds_match_a_naive_product() {
        // Sizes straddle every block edge: MR=12, NR=32, KC=256, MC=144, NC=1024.
        for &(m, k, n) in &[(1, 1, 1), (13, 257, 33), (145, 300, 1030), (30, 70, 64), (200, 513, 100)] {
            let a = values(m * k, 1);
            let b = values(k * n, 2);
            let want = naive(m, k, n, &a, &b);
            let am = A::Mat(Mat { data: &a, row_stride: k, col_stride: 1 });
            let bm = Mat { data: &b, row_stride: n, col_stride: 1 };
            let packed = PackedB::new(k, n, bm);
            for (name, bop) in [("mat", B::Mat(bm)), ("packed", B::Packed(&packed))] {
                if matches!(bop, B::Packed(_)) && !has_avx512() {
                    continue; // packed operands only exist on the AVX-512 path
                }
                let mut c = vec![0f32; m * n];
                gemm(m, k, n, am, bop, &mut c, n, false, Epilogue::default(), 2);
                for (i, (x, y)) in c.iter().zip(&want).enumerate() {
                    // f32 accumulation of k ≤ 513 products of magnitude ≤ 1.
                    assert!((x - y).abs() <= 1e-5 * k as f32, "{name} {m}×{k}×{n} [{i}]: {x} vs {y}");
                }
            }
        }
    }
}
