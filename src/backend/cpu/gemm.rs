//! The GEMM every CPU op reduces to.
//!
//! With AVX2+FMA or AVX-512 it is our own BLIS-style GEMM: B is packed into NR-wide column
//! panels (weights once, on first use), A into MR-row panels per block, and a register-tile
//! micro-kernel (`kernels.rs`: 6×16 on ymm, 12×32 on zmm, f32 or bf16 pairs) runs over them; the
//! output columns are split over threads. Convolutions feed it through an implicit-im2col
//! packer, so no column buffer is ever built. Bias, activation and residual are applied to each
//! output tile right after its last store, while it is in L1. The portable path is
//! matrixmultiply.

use std::sync::OnceLock;

use super::amx::{Bf16Amx, Bf16AmxEmulated};
use super::kernels::{Bf16Avx512, Bf16Emulated, Bf16EmulatedAvx2, F32Avx2, F32Avx512, GemmKernel, Kernel, put, put_a, steps};
use super::pool::Buf;
use super::profile::busy;

/// Which kernels a GEMM runs and on how many threads.
#[derive(Clone, Copy, Debug)]
pub struct Cfg {
    pub kernel: GemmKernel,
    pub threads: usize,
}

impl Cfg {
    /// The same kernels on the calling thread only (GEMMs inside parallel tasks).
    pub fn serial(self) -> Self {
        Self { threads: 1, ..self }
    }
}

/// Runs `$body` with `$K` the kernel type of `$kind` (a packed layout or a driver is generic
/// over it).
macro_rules! with_kernel {
    ($kind:expr, $K:ident => $body:expr) => {
        match $kind {
            GemmKernel::F32Avx2 => {
                type $K = F32Avx2;
                $body
            }
            GemmKernel::F32Avx512 => {
                type $K = F32Avx512;
                $body
            }
            GemmKernel::Bf16Avx512 => {
                type $K = Bf16Avx512;
                $body
            }
            GemmKernel::Bf16Emulated => {
                type $K = Bf16Emulated;
                $body
            }
            GemmKernel::Bf16Amx => {
                type $K = Bf16Amx;
                $body
            }
            GemmKernel::Bf16AmxEmulated => {
                type $K = Bf16AmxEmulated;
                $body
            }
            GemmKernel::Portable => unreachable!("the portable path packs nothing"),
        }
    };
}

/// A strided read-only matrix view.
#[derive(Clone, Copy)]
pub struct Mat<'a> {
    pub data: &'a [f32],
    pub row_stride: usize,
    pub col_stride: usize,
}

impl Mat<'_> {
    /// Whether element (rows-1, cols-1) is inside the slice.
    pub(super) fn fits(&self, rows: usize, cols: usize) -> bool {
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

/// Largest MR × NR of any kernel (edge-tile scratch).
pub(super) const MAX_TILE: usize = 32 * 32;
/// The most rows of any kernel's tile.
const MAX_MR: usize = 12;
/// The largest NC of any kernel (an N block's columns).
const MAX_NC: usize = 1024;
/// The most steps of any kernel's K block (KC / KP).
const MAX_STEPS: usize = 256;
const _: () = assert!(F32Avx2::NC <= MAX_NC && F32Avx512::NC <= MAX_NC && Bf16Avx512::NC <= MAX_NC && Bf16Emulated::NC <= MAX_NC && Bf16Amx::NC <= MAX_NC);
const _: () = assert!(Bf16Amx::MR * Bf16Amx::NR <= MAX_TILE && steps::<Bf16Amx>(Bf16Amx::KC) <= MAX_STEPS);
const _: () = assert!(steps::<F32Avx512>(F32Avx512::KC) <= MAX_STEPS && steps::<Bf16Avx512>(Bf16Avx512::KC) <= MAX_STEPS && steps::<F32Avx2>(F32Avx2::KC) <= MAX_STEPS);

/// B packed for a kernel: for each KC block of rows, each NR-wide panel of columns,
/// `steps(kc) × NR` values (zero-padded past N and past an odd k for bf16 pairs).
pub struct PackedB {
    kernel: GemmKernel,
    k: usize,
    n: usize,
    nr: usize,
    kc: usize,
    kp: usize,
    data: Aligned,
}

impl PackedB {
    pub fn new(kernel: GemmKernel, k: usize, n: usize, b: Mat<'_>) -> Self {
        assert!(b.fits(k, n), "packed operand out of bounds");
        with_kernel!(kernel, K => Self::new_for::<K>(k, n, b))
    }

    pub(super) fn new_for<K: Kernel>(k: usize, n: usize, b: Mat<'_>) -> Self {
        let panels = n.div_ceil(K::NR);
        let total: usize = (0..k).step_by(K::KC).map(|pc| steps::<K>(K::KC.min(k - pc)) * panels * K::NR).sum();
        let mut data = Aligned::new(total);
        let buf = data.slice(total);
        let mut off = 0;
        for pc in (0..k).step_by(K::KC) {
            let kc = K::KC.min(k - pc);
            let len = steps::<K>(kc) * K::NR;
            for p in 0..panels {
                pack_b_panel::<K>(&b, pc, kc, p * K::NR, K::NR.min(n - p * K::NR), &mut buf[off..off + len]);
                off += len;
            }
        }
        Self { kernel: K::KIND, k, n, nr: K::NR, kc: K::KC, kp: K::KP, data }
    }

    /// Panel `p` of the block starting at row `pc` (`kc` rows).
    pub(super) fn panel(&self, pc: usize, kc: usize, p: usize) -> *const f32 {
        let panels = self.n.div_ceil(self.nr);
        let full = self.kc.div_ceil(self.kp) * panels * self.nr;
        let len = kc.div_ceil(self.kp) * self.nr;
        let base = (pc / self.kc) * full + p * len;
        self.data.get(base, len).as_ptr()
    }
}

/// Lazily packed copies of a weight, made the first time it is used as a GEMM operand
/// (B for a linear weight, A for a conv weight), in the layout of the backend's kernel.
#[derive(Default)]
pub struct PackCache {
    b: OnceLock<Option<PackedB>>,
    a: OnceLock<Option<PackedA>>,
    winograd: OnceLock<Option<super::winograd::WinogradWeights>>,
}

impl PackCache {
    /// The packed `[k, n]` B operand, or None on the portable path.
    pub fn b(&self, kernel: GemmKernel, k: usize, n: usize, b: Mat<'_>) -> Option<&PackedB> {
        let p = self.b.get_or_init(|| (kernel != GemmKernel::Portable).then(|| PackedB::new(kernel, k, n, b))).as_ref();
        assert!(p.is_none_or(|p| p.kernel == kernel), "weight packed for {:?}, used with {kernel:?}", p.map(|p| p.kernel));
        p
    }

    /// The Winograd-transformed `[co, ci, 3, 3]` weight, or None on the portable path.
    pub fn winograd(&self, kernel: GemmKernel, co: usize, ci: usize, w: &[f32]) -> Option<&super::winograd::WinogradWeights> {
        self.winograd
            .get_or_init(|| (kernel != GemmKernel::Portable).then(|| super::winograd::WinogradWeights::new(kernel, w, co, ci)))
            .as_ref()
    }

    /// The packed `[m, k]` A operand, or None on the portable path.
    pub fn a(&self, kernel: GemmKernel, m: usize, k: usize, a: Mat<'_>) -> Option<&PackedA> {
        let p = self.a.get_or_init(|| (kernel != GemmKernel::Portable).then(|| PackedA::new(kernel, m, k, a))).as_ref();
        assert!(p.is_none_or(|p| p.kernel == kernel), "weight packed for {:?}, used with {kernel:?}", p.map(|p| p.kernel));
        p
    }
}

/// Rows `pc..pc+kc`, columns `j..j+cols` of `b` into a zero-padded `steps(kc) × NR` panel.
#[inline(always)]
fn pack_b_panel<K: Kernel>(b: &Mat<'_>, pc: usize, kc: usize, j: usize, cols: usize, panel: &mut [f32]) {
    let nr = K::NR;
    if K::KP == 1 && b.col_stride == 1 {
        for kk in 0..kc {
            let s = (pc + kk) * b.row_stride + j;
            panel[kk * nr..kk * nr + cols].copy_from_slice(&b.data[s..s + cols]);
            panel[kk * nr + cols..(kk + 1) * nr].fill(0.0);
        }
        return;
    }
    if K::KP > 1 && b.col_stride == 1 {
        // Rows pc+2s and pc+2s+1 are the two halves of step s's words.
        let words = bytemuck::cast_slice_mut::<f32, u32>(panel);
        for (s, step) in words.chunks_exact_mut(nr).take(steps::<K>(kc)).enumerate() {
            let row = |kk: usize| &b.data[(pc + kk) * b.row_stride + j..][..cols];
            K::pair_words(row(2 * s), (2 * s + 1 < kc).then(|| row(2 * s + 1)), &mut step[..cols]);
            step[cols..].fill(0);
        }
        return;
    }
    if K::KP > 1 && b.row_stride == 1 {
        // A transposed source: each column's k values are contiguous, one row of words.
        let words = bytemuck::cast_slice_mut::<f32, u32>(panel);
        words.fill(0);
        let mut col = [0u32; MAX_STEPS];
        let st = steps::<K>(kc);
        for c in 0..cols {
            K::row_words(&b.data[(j + c) * b.col_stride + pc..][..kc], &mut col[..st]);
            for (s, &w) in col[..st].iter().enumerate() {
                words[s * nr + c] = w;
            }
        }
        return;
    }
    if K::KP > 1 || cols < nr {
        panel.fill(0.0);
    }
    if b.col_stride == 1 {
        for kk in 0..kc {
            let s = (pc + kk) * b.row_stride + j;
            for (c, &v) in b.data[s..s + cols].iter().enumerate() {
                put::<K>(panel, nr, kk, c, v);
            }
        }
    } else {
        // A transposed source (a weight `[N, K]` read as Kᵀ): each column is a contiguous run.
        for c in 0..cols {
            let base = (j + c) * b.col_stride + pc * b.row_stride;
            for kk in 0..kc {
                put::<K>(panel, nr, kk, c, b.data[base + kk * b.row_stride]);
            }
        }
    }
}

/// Rows `pc..pc+kc` of the implicit im2col operand, output pixels `jc..jc+nc`, into the block's
/// `nc.div_ceil(NR)` panels (`len` values each): each operand row (a pair of rows for bf16) is
/// read once across the block and cut into the panels, so the im2col index arithmetic runs once
/// per row rather than per panel.
#[inline(always)]
fn pack_conv_block<K: Kernel>(cv: &ConvCols<'_>, pc: usize, kc: usize, jc: usize, nc: usize, len: usize, block: &mut [f32]) {
    let nr = K::NR;
    let (mut lo, mut hi) = ([0f32; MAX_NC], [0f32; MAX_NC]);
    let (lo, hi) = (&mut lo[..nc], &mut hi[..nc]);
    for s in 0..steps::<K>(kc) {
        cv.row_into(pc + K::KP * s, jc, lo);
        let odd = K::KP > 1 && K::KP * s + 1 < kc;
        if odd {
            cv.row_into(pc + K::KP * s + 1, jc, hi);
        }
        for (p, panel) in block.chunks_exact_mut(len).enumerate() {
            let (j, cols) = (p * nr, nr.min(nc - p * nr));
            let step = &mut panel[s * nr..(s + 1) * nr];
            if K::KP == 1 {
                step[..cols].copy_from_slice(&lo[j..j + cols]);
                step[cols..].fill(0.0);
            } else {
                let words = bytemuck::cast_slice_mut::<f32, u32>(step);
                K::pair_words(&lo[j..j + cols], odd.then_some(&hi[j..j + cols]), &mut words[..cols]);
                words[cols..].fill(0);
            }
        }
    }
}

/// Rows `i..i+rows`, columns `pc..pc+kc` of `a` into a zero-padded A panel of `steps(kc)` steps
/// ([`Kernel::a_at`], [`Kernel::a_len`]).
#[inline(always)]
fn pack_a_panel<K: Kernel>(a: &Mat<'_>, pc: usize, kc: usize, i: usize, rows: usize, panel: &mut [f32]) {
    if K::KP == 1 && a.col_stride == 1 && rows == K::MR {
        // The common case (activations, full panel): a k step's MR values are one contiguous
        // store; the MR source rows stream in order.
        let mut src: [&[f32]; MAX_MR] = [&[]; MAX_MR];
        for (r, s) in src[..rows].iter_mut().enumerate() {
            *s = &a.data[(i + r) * a.row_stride + pc..][..kc];
        }
        for (kk, step) in panel.chunks_exact_mut(K::MR).take(kc).enumerate() {
            for (d, s) in step.iter_mut().zip(&src[..rows]) {
                *d = s[kk];
            }
        }
        return;
    }
    if K::KP > 1 && a.col_stride == 1 {
        // Each row's consecutive k values are its words; step s holds word s of every row.
        let words = bytemuck::cast_slice_mut::<f32, u32>(panel);
        let st = steps::<K>(kc);
        if rows < K::MR || K::a_len(st) > st * K::MR {
            words.fill(0);
        }
        let mut row = [0u32; MAX_STEPS];
        for r in 0..rows {
            K::row_words(&a.data[(i + r) * a.row_stride + pc..][..kc], &mut row[..st]);
            for (s, &w) in row[..st].iter().enumerate() {
                words[K::a_at(s, r)] = w;
            }
        }
        return;
    }
    if K::KP > 1 || rows < K::MR {
        panel.fill(0.0);
    }
    for r in 0..rows {
        let base = (i + r) * a.row_stride + pc * a.col_stride;
        for kk in 0..kc {
            put_a::<K>(panel, kk, r, a.data[base + kk * a.col_stride]);
        }
    }
}

/// The A operand `[M, K]`: a strided matrix, packed per block as needed, or packed once.
#[derive(Clone, Copy)]
pub enum A<'a> {
    Mat(Mat<'a>),
    Packed(&'a PackedA),
}

/// A packed for a kernel (conv weights, once; attention keys): for each KC block, each MR-row
/// panel, `steps(kc) × MR` values (zero-padded past M).
pub struct PackedA {
    kernel: GemmKernel,
    m: usize,
    k: usize,
    mr: usize,
    kc: usize,
    kp: usize,
    /// The kernel's [`Kernel::a_len`].
    a_len: fn(usize) -> usize,
    data: Aligned,
}

impl PackedA {
    pub fn new(kernel: GemmKernel, m: usize, k: usize, a: Mat<'_>) -> Self {
        assert!(a.fits(m, k), "packed operand out of bounds");
        with_kernel!(kernel, K => Self::new_for::<K>(m, k, a))
    }

    pub(super) fn new_for<K: Kernel>(m: usize, k: usize, a: Mat<'_>) -> Self {
        let mpanels = m.div_ceil(K::MR);
        let total: usize = (0..k).step_by(K::KC).map(|pc| K::a_len(steps::<K>(K::KC.min(k - pc))) * mpanels).sum();
        let mut data = Aligned::new(total);
        let buf = data.slice(total);
        let mut off = 0;
        for pc in (0..k).step_by(K::KC) {
            let kc = K::KC.min(k - pc);
            let len = K::a_len(steps::<K>(kc));
            for q in 0..mpanels {
                pack_a_panel::<K>(&a, pc, kc, q * K::MR, K::MR.min(m - q * K::MR), &mut buf[off..off + len]);
                off += len;
            }
        }
        Self { kernel: K::KIND, m, k, mr: K::MR, kc: K::KC, kp: K::KP, a_len: K::a_len, data }
    }

    /// Panel `q` (rows `q·MR..`) of the block starting at column `pc` (`kc` columns).
    pub(super) fn panel(&self, pc: usize, kc: usize, q: usize) -> *const f32 {
        let mpanels = self.m.div_ceil(self.mr);
        let full = (self.a_len)(self.kc.div_ceil(self.kp)) * mpanels;
        let len = (self.a_len)(kc.div_ceil(self.kp));
        let base = (pc / self.kc) * full + q * len;
        self.data.get(base, len).as_ptr()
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

    /// Applies to `row` = output row `i`, columns `j..j+row.len()`. Inlined into the drivers, so
    /// it is vectorised for their instruction set.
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

/// `c[m×n] (row stride ldc) (+)= a[m×k] · b[k×n]`, then the epilogue; `accumulate` adds to c
/// instead of overwriting. `cfg.threads > 1` splits the columns over the current rayon pool.
#[allow(clippy::too_many_arguments)]
pub fn gemm(cfg: Cfg, m: usize, k: usize, n: usize, a: A<'_>, b: B<'_>, c: &mut [f32], ldc: usize, accumulate: bool, ep: Epilogue<'_>) {
    match a {
        A::Mat(am) => assert!(am.fits(m, k), "gemm A out of bounds"),
        A::Packed(p) => assert!(p.m == m && p.k == k && p.kernel == cfg.kernel, "packed A is {}×{} for {:?}, expected {m}×{k} for {:?}", p.m, p.k, p.kernel, cfg.kernel),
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
        B::Packed(p) => assert!(p.k == k && p.n == n && p.kernel == cfg.kernel, "packed B is {}×{} for {:?}, expected {k}×{n} for {:?}", p.k, p.n, p.kernel, cfg.kernel),
        B::Conv(cc) => assert!(cc.kh * cc.kw > 0 && k.is_multiple_of(cc.kh * cc.kw) && k / (cc.kh * cc.kw) * cc.h * cc.w <= cc.x.len()),
    }
    if cfg.kernel == GemmKernel::Portable {
        busy(|| {
            fallback(m, k, n, a, b, c, ldc, accumulate);
            if !ep.is_noop() {
                for r in 0..m {
                    ep.apply(&mut c[r * ldc..r * ldc + n], r, 0, ldc);
                }
            }
        });
        return;
    }
    assert!(cfg.kernel.available(), "{:?} kernels on a CPU without their instructions", cfg.kernel);
    let (mr, nr) = with_kernel!(cfg.kernel, K => (K::MR, K::NR));
    let panels = n.div_ceil(nr);
    let split = cfg.threads > 1 && (m * n * k) >= (1 << 21);
    let cptr = SendPtr(c.as_mut_ptr());
    // With B prepacked (a linear's weight) the rows are split between threads: a column split
    // has every thread pack (and for bf16 convert) all of A for its columns, 7–8 % of a bf16
    // pair's cycles on two threads. Each share is whole MR panels.
    if let (true, B::Packed(_), A::Mat(am)) = (split, &b, a)
        && m >= 2 * mr
    {
        let parts = cfg.threads.min(m.div_ceil(mr));
        let per = m.div_ceil(parts).div_ceil(mr) * mr;
        let b = &b;
        rayon::scope(|s| {
            for i0 in (0..m).step_by(per) {
                let rows = per.min(m - i0);
                let a = A::Mat(Mat { data: &am.data[i0 * am.row_stride..], ..am });
                let ep = Epilogue { row_bias: ep.row_bias.map(|r| &r[i0..]), residual: ep.residual.map(|r| &r[i0 * ldc..]), ..ep };
                s.spawn(move |_| {
                    let cptr = cptr;
                    // SAFETY: each task writes disjoint rows of c; bounds checked above (A's and
                    // the residual's rows start at the share's first row).
                    busy(|| unsafe { serial(cfg.kernel, rows, k, 0, n, a, b, cptr.0.add(i0 * ldc), ldc, accumulate, ep) });
                });
            }
        });
        return;
    }
    // Otherwise the NR panels of the output columns are split.
    let parts = if split && panels >= 2 { cfg.threads.min(panels) } else { 1 };
    if parts == 1 {
        // SAFETY: the kernel's features are present (asserted); bounds were checked above.
        busy(|| unsafe { serial(cfg.kernel, m, k, 0, n, a, &b, c.as_mut_ptr(), ldc, accumulate, ep) });
        return;
    }
    let per = panels.div_ceil(parts) * nr;
    let b = &b;
    rayon::scope(|s| {
        for j0 in (0..n).step_by(per) {
            let j1 = (j0 + per).min(n);
            s.spawn(move |_| {
                let cptr = cptr;
                // SAFETY: each task writes a disjoint column range of c; bounds checked above.
                busy(|| unsafe { serial(cfg.kernel, m, k, j0, j1, a, b, cptr.0, ldc, accumulate, ep) });
            });
        }
    });
}

/// Single-thread GFLOP/s of `kernel` on a linear-shaped product that stays in L2 (48×256×512,
/// B prepacked, ~0.1 ms): the fastest of 16 calls, each timed alone on the wall clock — on a
/// shared machine most calls are slowed down or preempted, the fastest is the kernel's rate.
/// (The thread CPU clock is no help at this scale: Linux updates it at scheduler ticks.)
pub(super) fn calibration_gflops(kernel: GemmKernel) -> f64 {
    const M: usize = 48;
    const K: usize = 256;
    const N: usize = 512;
    const CALLS: usize = 16;
    let a: Vec<f32> = (0..M * K).map(|i| ((i * 7919) % 2001) as f32 / 1000.0 - 1.0).collect();
    let b: Vec<f32> = (0..K * N).map(|i| ((i * 104_729) % 2001) as f32 / 1000.0 - 1.0).collect();
    let pb = PackedB::new(kernel, K, N, Mat { data: &b, row_stride: N, col_stride: 1 });
    let mut c = vec![0f32; M * N];
    let cfg = Cfg { kernel, threads: 1 };
    let run = |c: &mut [f32]| gemm(cfg, M, K, N, A::Mat(Mat { data: &a, row_stride: K, col_stride: 1 }), B::Packed(&pb), c, N, false, Epilogue::default());
    run(&mut c); // caches and clocks warm
    let fastest = (0..CALLS)
        .map(|_| {
            let t = std::time::Instant::now();
            run(std::hint::black_box(&mut c));
            t.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min);
    (2 * M * K * N) as f64 / fastest.max(1e-9) / 1e9
}

#[derive(Clone, Copy)]
pub(super) struct SendPtr(pub *mut f32);
// SAFETY: used only to hand disjoint ranges of one output to scoped tasks.
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}

/// 64-byte-aligned scratch for packed panels (from the pool: packers write every element).
pub(super) struct Aligned {
    buf: Buf,
    off: usize,
}

impl Aligned {
    pub(super) fn new(len: usize) -> Self {
        let buf = Buf::dirty(len + 16);
        let off = buf.as_ptr().align_offset(64).min(16);
        Self { buf, off }
    }
    pub(super) fn slice(&mut self, len: usize) -> &mut [f32] {
        &mut self.buf[self.off..self.off + len]
    }
    fn get(&self, at: usize, len: usize) -> &[f32] {
        &self.buf[self.off + at..self.off + at + len]
    }
}

/// One thread's share (output columns `j0..j1`) on the driver compiled for `kernel`'s features.
///
/// # Safety
/// The CPU has the kernel's features; operands are in bounds and the columns of c are this call's.
#[allow(clippy::too_many_arguments)]
unsafe fn serial(kernel: GemmKernel, m: usize, k: usize, j0: usize, j1: usize, a: A<'_>, b: &B<'_>, c: *mut f32, ldc: usize, accumulate: bool, ep: Epilogue<'_>) {
    // SAFETY: forwarded contract; each driver is compiled for its kernel's features.
    unsafe {
        match kernel {
            #[cfg(target_arch = "x86_64")]
            GemmKernel::F32Avx2 => serial_avx2(m, k, j0, j1, a, b, c, ldc, accumulate, ep),
            #[cfg(target_arch = "x86_64")]
            GemmKernel::F32Avx512 => serial_avx512(m, k, j0, j1, a, b, c, ldc, accumulate, ep),
            #[cfg(target_arch = "x86_64")]
            GemmKernel::Bf16Avx512 => serial_bf16_avx512(m, k, j0, j1, a, b, c, ldc, accumulate, ep),
            #[cfg(target_arch = "x86_64")]
            GemmKernel::Bf16Emulated if super::isa::Isa::Avx2.available() => serial_emulated_avx2(m, k, j0, j1, a, b, c, ldc, accumulate, ep),
            GemmKernel::Bf16Emulated => serial_for::<Bf16Emulated>(m, k, j0, j1, a, b, c, ldc, accumulate, ep),
            #[cfg(target_arch = "x86_64")]
            GemmKernel::Bf16Amx => serial_bf16_amx(m, k, j0, j1, a, b, c, ldc, accumulate, ep),
            #[cfg(target_arch = "x86_64")]
            GemmKernel::Bf16AmxEmulated if super::isa::Isa::Avx2.available() => serial_amx_emulated_avx2(m, k, j0, j1, a, b, c, ldc, accumulate, ep),
            GemmKernel::Bf16AmxEmulated => serial_for::<Bf16AmxEmulated>(m, k, j0, j1, a, b, c, ldc, accumulate, ep),
            other => unreachable!("{other:?} has no packed driver here"),
        }
    }
}

/// Declares `unsafe fn $name(..)` running [`serial_for`]`::<$K>` compiled with `$features`.
macro_rules! driver {
    ($name:ident, $K:ty, $features:literal) => {
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = $features)]
        #[allow(clippy::too_many_arguments)]
        unsafe fn $name(m: usize, k: usize, j0: usize, j1: usize, a: A<'_>, b: &B<'_>, c: *mut f32, ldc: usize, accumulate: bool, ep: Epilogue<'_>) {
            // SAFETY: forwarded contract of `serial`.
            unsafe { serial_for::<$K>(m, k, j0, j1, a, b, c, ldc, accumulate, ep) }
        }
    };
}
driver!(serial_avx2, F32Avx2, "avx2,fma");
driver!(serial_avx512, F32Avx512, "avx512f,avx512vl,avx2,fma");
driver!(serial_bf16_avx512, Bf16Avx512, "avx512f,avx512vl,avx2,fma,avx512bf16");
driver!(serial_emulated_avx2, Bf16EmulatedAvx2, "avx2,fma");
driver!(serial_bf16_amx, Bf16Amx, "avx512f,avx512vl,avx2,fma,avx512bf16");
driver!(serial_amx_emulated_avx2, Bf16AmxEmulated, "avx2,fma");

/// Output columns `j0..j1` with kernel `K`.
///
/// With B prepacked (linear weights) the A block is packed once per (K block, M block) and run
/// against every B panel of the share; otherwise B is packed per (N block, K block) and A per
/// M block inside it, unless A is prepacked too (conv weights).
///
/// The helpers it calls are `#[inline(always)]` functions, not closures: a closure called from
/// several places is compiled out of line without the driver's target features (the GELU
/// epilogue ran on 4-lane SSE), a function inlined into the driver gets them.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn serial_for<K: Kernel>(m: usize, k: usize, j0: usize, j1: usize, a: A<'_>, b: &B<'_>, c: *mut f32, ldc: usize, accumulate: bool, ep: Epilogue<'_>) {
    let nr = K::NR;
    // SAFETY: callers pass in-bounds operands (checked in `gemm`) and a column range of c owned by this call.
    unsafe {
        let mut apack = Aligned::new(K::MC.div_ceil(K::MR) * K::a_len(steps::<K>(K::KC)));
        let mut out = Out { c, ldc, ep, noop: ep.is_noop(), edge: [0f32; MAX_TILE] };
        if let B::Packed(pb) = b {
            for pc in (0..k).step_by(K::KC) {
                let kc = K::KC.min(k - pc);
                let (first, last) = (pc == 0 && !accumulate, pc + kc == k);
                for ic in (0..m).step_by(K::MC) {
                    let mc = K::MC.min(m - ic);
                    let panels = a_panels::<K>(a, pc, kc, ic, mc, &mut apack);
                    for j in (j0..j1).step_by(nr) {
                        let bpanel = pb.panel(pc, kc, j / nr);
                        for (q, &ap) in panels.iter().enumerate() {
                            out.tile::<K>(ap, bpanel, kc, ic + q * K::MR, j, K::MR.min(mc - q * K::MR), nr.min(j1 - j), first, last);
                        }
                    }
                }
            }
            return;
        }
        let mut bpack = Aligned::new(K::NC.div_ceil(nr) * nr * steps::<K>(K::KC));
        for jc in (j0..j1).step_by(K::NC) {
            let nc = K::NC.min(j1 - jc);
            let npanels = nc.div_ceil(nr);
            for pc in (0..k).step_by(K::KC) {
                let kc = K::KC.min(k - pc);
                let (first, last) = (pc == 0 && !accumulate, pc + kc == k);
                let len = steps::<K>(kc) * nr;
                let bp = bpack.slice(npanels * len);
                match b {
                    B::Mat(bm) => {
                        for (p, panel) in bp.chunks_exact_mut(len).enumerate() {
                            pack_b_panel::<K>(bm, pc, kc, jc + p * nr, nr.min(nc - p * nr), panel);
                        }
                    }
                    B::Conv(cv) => pack_conv_block::<K>(cv, pc, kc, jc, nc, len, bp),
                    B::Packed(_) => unreachable!("handled above"),
                }
                let bbase = bp.as_ptr();
                for ic in (0..m).step_by(K::MC) {
                    let mc = K::MC.min(m - ic);
                    let panels = a_panels::<K>(a, pc, kc, ic, mc, &mut apack);
                    for p in 0..npanels {
                        let bpanel = bbase.add(p * len);
                        for (q, &ap) in panels.iter().enumerate() {
                            out.tile::<K>(ap, bpanel, kc, ic + q * K::MR, jc + p * nr, K::MR.min(mc - q * K::MR), nr.min(nc - p * nr), first, last);
                        }
                    }
                }
            }
        }
    }
}

/// The A panels of block (pc, ic): prepacked, or packed now into `apack`.
#[inline(always)]
fn a_panels<K: Kernel>(a: A<'_>, pc: usize, kc: usize, ic: usize, mc: usize, apack: &mut Aligned) -> Vec<*const f32> {
    let mr = K::MR;
    let mpanels = mc.div_ceil(mr);
    match a {
        A::Packed(pa) => (0..mpanels).map(|q| pa.panel(pc, kc, ic / mr + q)).collect(),
        A::Mat(am) => {
            let len = K::a_len(steps::<K>(kc));
            let ap = apack.slice(mpanels * len);
            for (q, panel) in ap.chunks_exact_mut(len).enumerate() {
                pack_a_panel::<K>(&am, pc, kc, ic + q * mr, mr.min(mc - q * mr), panel);
            }
            ap.chunks_exact(len).map(|p| p.as_ptr()).collect()
        }
    }
}

/// Where the driver's tiles go: the output, its epilogue, and a scratch tile for the edges.
struct Out<'a> {
    c: *mut f32,
    ldc: usize,
    ep: Epilogue<'a>,
    noop: bool,
    edge: [f32; MAX_TILE],
}

impl Out<'_> {
    /// One `rows × cols` tile at (i, j): the kernel over one K block, first (store) or not
    /// (add), with the epilogue after the last block.
    ///
    /// # Safety
    /// The panels hold `steps(kc)` steps; the tile lies in this call's part of the output.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    unsafe fn tile<K: Kernel>(&mut self, apanel: *const f32, bpanel: *const f32, kc: usize, i: usize, j: usize, rows: usize, cols: usize, first: bool, last: bool) {
        let (mr, nr, ldc) = (K::MR, K::NR, self.ldc);
        // SAFETY: the caller's contract.
        unsafe {
            let ctile = self.c.add(i * ldc + j);
            let st = steps::<K>(kc);
            if rows == mr && cols == nr {
                K::tile(st, apanel, bpanel, ctile, ldc, !first);
            } else {
                K::tile(st, apanel, bpanel, self.edge.as_mut_ptr(), nr, false);
                for r in 0..rows {
                    let dst = std::slice::from_raw_parts_mut(ctile.add(r * ldc), cols);
                    let src = &self.edge[r * nr..r * nr + cols];
                    if first {
                        dst.copy_from_slice(src);
                    } else {
                        dst.iter_mut().zip(src).for_each(|(d, s)| *d += s);
                    }
                }
            }
            if last && !self.noop {
                for r in 0..rows {
                    self.ep.apply(std::slice::from_raw_parts_mut(ctile.add(r * ldc), cols), i + r, j, ldc);
                }
            }
        }
    }
}

/// matrixmultiply for the portable path (conv operands materialised in bands).
#[allow(clippy::too_many_arguments)]
fn fallback(m: usize, k: usize, n: usize, a: A<'_>, b: B<'_>, c: &mut [f32], ldc: usize, accumulate: bool) {
    let A::Mat(a) = a else { unreachable!("operands are never packed on the portable path") };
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
        B::Packed(_) => unreachable!("operands are never packed on the portable path"),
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
pub(super) mod tests {
    use super::super::kernels::to_bf16;
    use super::super::tests::{all_kernels, packed_kernels};
    use super::*;
    use crate::backend::Act;

    pub(in super::super) fn values(n: usize, seed: u32) -> Vec<f32> {
        (0..n).map(|i| (((i as u32).wrapping_mul(2654435761).wrapping_add(seed.wrapping_mul(97)) >> 8) % 1000) as f32 / 500.0 - 1.0).collect()
    }

    fn product(m: usize, k: usize, n: usize, a: &[f32], b: &[f32]) -> Vec<f64> {
        let mut c = vec![0f64; m * n];
        for i in 0..m {
            for p in 0..k {
                let x = a[i * k + p] as f64;
                for (c, &y) in c[i * n..(i + 1) * n].iter_mut().zip(&b[p * n..(p + 1) * n]) {
                    *c += x * y as f64;
                }
            }
        }
        c
    }

    /// `c0 + prod`, then the epilogue, in f64.
    fn finish(m: usize, n: usize, prod: &[f64], c0: Option<&[f32]>, ep: &Epilogue<'_>) -> Vec<f64> {
        let mut c = vec![0f64; m * n];
        for i in 0..m {
            for j in 0..n {
                let mut v = prod[i * n + j] + c0.map_or(0.0, |c| c[i * n + j] as f64);
                v += ep.row_bias.map_or(0.0, |b| b[i] as f64) + ep.col_bias.map_or(0.0, |b| b[j] as f64);
                v = match ep.act {
                    Act::None => v,
                    Act::Relu => v.max(0.0),
                    Act::Gelu => 0.5 * v * (1.0 + libm::erf(v / std::f64::consts::SQRT_2)),
                };
                c[i * n + j] = v + ep.residual.map_or(0.0, |r| r[i * n + j] as f64);
            }
        }
        c
    }

    /// Every operand kind of every kernel of this CPU at sizes on both sides of each block edge
    /// (MR 4/6/12, NR 16/32, KC 256/512, MC 144, NC 1024, odd k for bf16 pairs), with each
    /// epilogue part and accumulation, against f64.
    #[test]
    fn every_kernel_and_operand_kind_matches_f64_at_block_edges() {
        let sizes = [(1, 1, 1), (5, 3, 15), (7, 17, 17), (13, 257, 33), (145, 300, 1030), (30, 70, 64), (200, 513, 100), (11, 1025, 31)];
        for kernel in all_kernels() {
            for &(m, k, n) in &sizes {
                let a = values(m * k, 1);
                let b = values(k * n, 2);
                let bt: Vec<f32> = (0..n * k).map(|i| b[(i % k) * n + i / k]).collect(); // [n, k]
                let (rb, cb, res, c0) = (values(m, 3), values(n, 4), values(m * n, 5), values(m * n, 6));
                let am = Mat { data: &a, row_stride: k, col_stride: 1 };
                let bm = Mat { data: &b, row_stride: n, col_stride: 1 };
                let btm = Mat { data: &bt, row_stride: 1, col_stride: k };
                let packed = (kernel != GemmKernel::Portable).then(|| (PackedA::new(kernel, m, k, am), PackedB::new(kernel, k, n, bm), PackedB::new(kernel, k, n, btm)));
                // bf16: the f64 reference gets the operands rounded to bf16 (the rounding is the
                // format's; this test checks the blocking and packing, the bound the accumulation).
                let bf16 = matches!(kernel, GemmKernel::Bf16Avx512 | GemmKernel::Bf16Emulated | GemmKernel::Bf16Amx | GemmKernel::Bf16AmxEmulated);
                let round = |v: &[f32]| -> Vec<f32> { if bf16 { v.iter().map(|&x| f32::from_bits(to_bf16(x) << 16)).collect() } else { v.to_vec() } };
                let (ar, br) = (round(&a), round(&b));
                // Padded rows and columns of the implicit im2col: a 1×1 "conv" over a 1×n image.
                let conv = ConvCols { x: &b, h: 1, w: n, kh: 1, kw: 1, stride: 1, pad: 0, wo: n, relu: false };
                let mut cases: Vec<(&str, A<'_>, B<'_>)> = vec![("mat·mat", A::Mat(am), B::Mat(bm)), ("mat·matᵀ", A::Mat(am), B::Mat(btm)), ("mat·conv", A::Mat(am), B::Conv(conv))];
                if let Some((pa, pb, pbt)) = &packed {
                    cases.extend([("mat·packed", A::Mat(am), B::Packed(pb)), ("mat·packedᵀ", A::Mat(am), B::Packed(pbt)), ("packed·mat", A::Packed(pa), B::Mat(bm)), ("packed·conv", A::Packed(pa), B::Conv(conv))]);
                }
                let full = Epilogue { row_bias: Some(&rb), col_bias: Some(&cb), act: Act::Gelu, residual: Some(&res) };
                let relu = Epilogue { col_bias: Some(&cb), act: Act::Relu, ..Default::default() };
                let prod = product(m, k, n, &ar, &br);
                for (name, aop, bop) in cases {
                    for (e, (ep, accumulate)) in [(Epilogue::default(), false), (full, true), (relu, false)].into_iter().enumerate() {
                        let mut c = if accumulate { c0.clone() } else { vec![f32::NAN; m * n] };
                        let bop = match &bop {
                            B::Mat(x) => B::Mat(*x),
                            B::Packed(p) => B::Packed(p),
                            B::Conv(x) => B::Conv(*x),
                        };
                        gemm(Cfg { kernel, threads: 2 }, m, k, n, aop, bop, &mut c, n, accumulate, ep);
                        let want = finish(m, n, &prod, accumulate.then_some(&c0[..]), &ep);
                        for (i, (x, y)) in c.iter().zip(&want).enumerate() {
                            // f32 accumulation of k products of magnitude ≤ 1: k·2⁻²³ relative to
                            // Σ|a·b| ≤ k (and a few ulp of GELU); 1e-6·(k+8) is that with margin,
                            // where a dropped block, column or epilogue part is off by ≥ 1e-3.
                            let tol = 1e-6 * (k as f64 + 8.0);
                            assert!((*x as f64 - y).abs() <= tol, "{kernel:?} {name} case {e} {m}×{k}×{n} [{i}]: {x} vs {y}");
                        }
                    }
                }
            }
        }
    }

    /// `vdpbf16ps` as the Intel SDM states it, one output at a time, with the driver's KC
    /// blocking: the emulated kernel must give these bits exactly, whatever its tile shape.
    fn dpbf16_reference(m: usize, k: usize, n: usize, a: &[f32], b: &[f32]) -> Vec<f32> {
        let ftz = |x: f32| if x.abs() < f32::MIN_POSITIVE { 0f32.copysign(x) } else { x };
        let bf = |x: f32| f32::from_bits(to_bf16(x) << 16);
        let kc = <super::super::kernels::Bf16Emulated as Kernel>::KC;
        let mut c = vec![0f32; m * n];
        for i in 0..m {
            for j in 0..n {
                let mut total = 0f32;
                for pc in (0..k).step_by(kc) {
                    let mut acc = 0f32;
                    for p in (pc..(pc + kc).min(k)).step_by(2) {
                        let (a1, b1) = if p + 1 < k { (bf(a[i * k + p + 1]), bf(b[(p + 1) * n + j])) } else { (0.0, 0.0) };
                        acc = ftz(acc + a1 * b1);
                        acc = ftz(acc + bf(a[i * k + p]) * bf(b[p * n + j]));
                    }
                    total = if pc == 0 { acc } else { total + acc };
                }
                c[i * n + j] = total;
            }
        }
        c
    }

    #[test]
    fn emulated_bf16_gives_the_instructions_bits() {
        for &(m, k, n) in &[(7, 1, 5), (13, 515, 33), (30, 1100, 70)] {
            // Mixed magnitudes so that the order of additions shows in the last bits.
            let a: Vec<f32> = values(m * k, 7).iter().enumerate().map(|(i, v)| v * (1 << (i % 9)) as f32).collect();
            let b = values(k * n, 8);
            let want = dpbf16_reference(m, k, n, &a, &b);
            let mut c = vec![f32::NAN; m * n];
            let pb = PackedB::new(GemmKernel::Bf16Emulated, k, n, Mat { data: &b, row_stride: n, col_stride: 1 });
            gemm(Cfg { kernel: GemmKernel::Bf16Emulated, threads: 2 }, m, k, n, A::Mat(Mat { data: &a, row_stride: k, col_stride: 1 }), B::Packed(&pb), &mut c, n, false, Epilogue::default());
            for (i, (x, y)) in c.iter().zip(&want).enumerate() {
                assert_eq!(x.to_bits(), y.to_bits(), "{m}×{k}×{n} [{i}]: {x} vs {y}");
            }
            // The portable driver and kernel (what CPUs without AVX2 run; `gemm` took the AVX2
            // one if this CPU has it).
            let mut p = vec![f32::NAN; m * n];
            let a_op = A::Mat(Mat { data: &a, row_stride: k, col_stride: 1 });
            // SAFETY: plain code; operands in bounds, all n columns of p.
            unsafe { serial_for::<Bf16Emulated>(m, k, 0, n, a_op, &B::Packed(&pb), p.as_mut_ptr(), n, false, Epilogue::default()) };
            for (i, (x, y)) in p.iter().zip(&want).enumerate() {
                assert_eq!(x.to_bits(), y.to_bits(), "portable {m}×{k}×{n} [{i}]: {x} vs {y}");
            }
            if GemmKernel::Bf16Avx512.available() {
                // The hardware against the same sums: equal bits if it rounds each FMA as
                // documented; the bound (one f32 rounding per pair over Σ|a·b|) allows a
                // pairwise-fused implementation too.
                let mut h = vec![f32::NAN; m * n];
                let pb = PackedB::new(GemmKernel::Bf16Avx512, k, n, Mat { data: &b, row_stride: n, col_stride: 1 });
                gemm(Cfg { kernel: GemmKernel::Bf16Avx512, threads: 2 }, m, k, n, A::Mat(Mat { data: &a, row_stride: k, col_stride: 1 }), B::Packed(&pb), &mut h, n, false, Epilogue::default());
                for (i, (x, y)) in h.iter().zip(&want).enumerate() {
                    let bound = (k as f32) * 256.0 * f32::EPSILON * 2.0;
                    assert!((x - y).abs() <= bound, "hardware {m}×{k}×{n} [{i}]: {x} vs {y}");
                }
            }
        }
    }

    #[test]
    fn fused_attention_matches_f64_for_every_kernel() {
        // Query counts straddle QB 48/96 and MR, key counts MR, odd (bf16 pairs) and KC, head
        // dims NR and KC.
        for kernel in packed_kernels().into_iter().map(|(k, _)| k).chain([GemmKernel::Bf16Emulated]) {
            for &(nq, nk, d) in &[(1, 1, 4), (13, 7, 20), (97, 300, 64), (200, 25, 33), (96, 257, 300), (49, 513, 16)] {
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
                assert!(super::super::attention::attention_head(kernel, nq, nk, d, view(&q, d), view(&k, d), view(&v, d), scale, &mut out, d));
                // Against f64, f32: rounding of the scores, a 2-ulp exp and f32 sums over ≤ 513
                // keys measured ≤ 9e-7 on these outputs (convex combinations of values ≤ 1); 2e-6
                // is that with a margin, where a wrong scale, mask or normaliser is off by >1e-2.
                // bf16: q, k, P and v rounded to 8 bits (relative 2⁻⁹ each): the scores (|s| ≤
                // √d·scale·… ≤ 1 here) move by ≤ 2⁻⁸·|s|, P by that relatively, and the output by
                // ≤ 3·2⁻⁹ of max|v| = 1: 8e-3 bounds all three.
                let tol = if kernel == GemmKernel::Bf16Emulated || kernel == GemmKernel::Bf16Avx512 { 8e-3 } else { 2e-6 };
                for (i, (x, y)) in out.iter().zip(&want).enumerate() {
                    assert!((*x as f64 - y).abs() <= tol, "{kernel:?} {nq}×{nk} d{d} [{i}]: {x} vs {y}");
                }
            }
        }
    }
}
