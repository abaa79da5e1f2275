//! The register-tile micro-kernels the GEMM driver (`gemm.rs`) and the fused attention run, one
//! per instruction set and operand format, with the block sizes that go with each.
//!
//! A kernel computes one `MR × NR` tile `c (+)= a · b` over a block of `steps`: the A panel holds
//! `MR` 32-bit values per step (`AS` apart), the B panel `NR` per step. For f32 a step is one
//! value of k; for bf16 it is a pair (k, k+1) packed in one 32-bit word, low half first, which
//! is what `vdpbf16ps` multiplies: per lane `acc += a.hi·b.hi`, then `acc += a.lo·b.lo`, each an
//! f32 FMA with round-to-nearest-even, subnormal inputs and outputs flushed to zero (Intel SDM).
//! The emulated kernel does exactly that in portable code: the product of two bf16 values is
//! exact in f32, so `acc + a·b` rounds once, as the FMA does. Only the order of k inside a KC
//! block and the blocking decide every output's rounding, so the emulated kernel, whose KC is
//! the hardware kernel's, gives the same bits at any MR, NR and thread split.

/// The kernels, chosen by the backend from the ISA and the precision.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum GemmKernel {
    /// matrixmultiply (no packing, no fused attention).
    Portable,
    F32Avx2,
    F32Avx512,
    Bf16Avx512,
    /// The bf16 arithmetic in portable code (compiled for AVX2 where the CPU has it).
    Bf16Emulated,
    /// AMX tiles (`tdpbf16ps`, `amx.rs`), with the AVX-512 kernels' packers.
    Bf16Amx,
    /// The AMX tile arithmetic in portable code (for tests on any CPU).
    Bf16AmxEmulated,
}

impl GemmKernel {
    /// Whether this CPU has every instruction the kernel and its driver are compiled for.
    pub fn available(self) -> bool {
        use super::isa::{Features, Isa};
        match self {
            GemmKernel::Portable | GemmKernel::Bf16Emulated | GemmKernel::Bf16AmxEmulated => true,
            GemmKernel::F32Avx2 => Isa::Avx2.available(),
            GemmKernel::F32Avx512 => Isa::Avx512.available(),
            GemmKernel::Bf16Avx512 => Isa::Avx512.available() && Features::detect().avx512bf16,
            GemmKernel::Bf16Amx => GemmKernel::Bf16Avx512.available() && super::amx::available(),
        }
    }
}

pub trait Kernel {
    const KIND: GemmKernel;
    const MR: usize;
    const NR: usize;
    /// Values of k per 32-bit step: 1 (f32) or 2 (a bf16 pair).
    const KP: usize;
    /// k values per block (a multiple of KP), rows per A block, columns per B block.
    const KC: usize;
    const MC: usize;
    const NC: usize;
    /// Queries per block of the fused attention: a multiple of MR and NR.
    const QB: usize;

    /// `c[MR × NR] (+)= a · b` over `steps`; `c` rows are `ldc` apart; A is a packed panel (MR
    /// values per step).
    ///
    /// # Safety
    /// `a` holds `steps` groups of MR values `MR` apart, `b` `steps` rows of NR values, `c` MR rows
    /// of NR writable floats; the CPU has the kernel's features.
    unsafe fn tile(steps: usize, a: *const f32, b: *const f32, c: *mut f32, ldc: usize, accumulate: bool);

    /// The same with A's steps `QB` apart (the fused attention reads P in place).
    ///
    /// # Safety
    /// As [`Kernel::tile`] with `a`'s steps QB apart.
    unsafe fn tile_qb(steps: usize, a: *const f32, b: *const f32, c: *mut f32, ldc: usize, accumulate: bool);

    /// `dst[i] = bf16(lo[i]) | bf16(hi[i]) << 16` (`hi` None: high halves 0): two k rows of a
    /// bf16 panel as pair words. Kernels with conversion instructions override it; every
    /// version gives [`to_bf16`]'s bits (tested).
    #[inline(always)]
    fn pair_words(lo: &[f32], hi: Option<&[f32]>, dst: &mut [u32]) {
        pair_words_scalar(lo, hi, dst)
    }

    /// `dst[s] = bf16(src[2s]) | bf16(src[2s+1]) << 16` (an odd last value pairs with 0): one
    /// row's consecutive k values as pair words; `dst.len() == src.len().div_ceil(2)`.
    #[inline(always)]
    fn row_words(src: &[f32], dst: &mut [u32]) {
        row_words_scalar(src, dst)
    }

    /// Where step `s` of row `r` lies in an A panel: by default a step's MR values together,
    /// which `tile_qb` and the f32 packers assume (kernels with their own layout have no fused
    /// attention and KP = 2).
    #[inline(always)]
    fn a_at(s: usize, r: usize) -> usize {
        s * Self::MR + r
    }

    /// 32-bit values of an A panel of `steps` steps (padding included).
    #[inline(always)]
    fn a_len(steps: usize) -> usize {
        steps * Self::MR
    }
}

/// [`Kernel::pair_words`] in portable code.
#[inline(always)]
pub fn pair_words_scalar(lo: &[f32], hi: Option<&[f32]>, dst: &mut [u32]) {
    match hi {
        Some(hi) => dst.iter_mut().zip(lo).zip(hi).for_each(|((w, &l), &h)| *w = to_bf16(l) | (to_bf16(h) << 16)),
        None => dst.iter_mut().zip(lo).for_each(|(w, &l)| *w = to_bf16(l)),
    }
}

/// [`Kernel::row_words`] in portable code.
#[inline(always)]
pub fn row_words_scalar(src: &[f32], dst: &mut [u32]) {
    for (w, p) in dst.iter_mut().zip(src.chunks(2)) {
        *w = to_bf16(p[0]) | p.get(1).map_or(0, |&h| to_bf16(h) << 16);
    }
}

/// The two `tile` methods of a kernel whose const-generic body is `$f::<AS>` (x86_64 only).
macro_rules! tiles {
    ($f:ident) => {
        #[inline(always)]
        unsafe fn tile(steps: usize, a: *const f32, b: *const f32, c: *mut f32, ldc: usize, accumulate: bool) {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: forwarded contract.
            unsafe {
                $f::<{ Self::MR }>(steps, a, b, c, ldc, accumulate)
            }
            #[cfg(not(target_arch = "x86_64"))]
            unreachable!("x86 kernel on another target {steps:?} {a:?} {b:?} {c:?} {ldc} {accumulate}")
        }
        #[inline(always)]
        unsafe fn tile_qb(steps: usize, a: *const f32, b: *const f32, c: *mut f32, ldc: usize, accumulate: bool) {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: forwarded contract.
            unsafe {
                $f::<{ Self::QB }>(steps, a, b, c, ldc, accumulate)
            }
            #[cfg(not(target_arch = "x86_64"))]
            unreachable!("x86 kernel on another target {steps:?} {a:?} {b:?} {c:?} {ldc} {accumulate}")
        }
    };
}

/// f32 → bf16 bits as `vcvtneps2bf16`: round to nearest even, zero and subnormals to signed zero,
/// NaN kept quiet.
#[inline(always)]
pub fn to_bf16(x: f32) -> u32 {
    let b = x.to_bits();
    if b & 0x7F80_0000 == 0 {
        (b >> 16) & 0x8000
    } else if b & 0x7FFF_FFFF > 0x7F80_0000 {
        (b >> 16) | 0x0040
    } else {
        (b + 0x7FFF + ((b >> 16) & 1)) >> 16
    }
}

/// Writes value `v` of k index `kk` (within its block) at position `idx` of a panel whose steps
/// hold `len` values: a plain store for f32, one half of a pair for bf16. bf16 panels must be
/// zeroed first (a half is or-ed in).
#[inline(always)]
pub fn put<K: Kernel>(panel: &mut [f32], len: usize, kk: usize, idx: usize, v: f32) {
    put_word::<K>(panel, (kk / K::KP) * len + idx, kk, v)
}

/// [`put`] into an A panel: value `v` of k index `kk` for row `r`, at [`Kernel::a_at`].
#[inline(always)]
pub fn put_a<K: Kernel>(panel: &mut [f32], kk: usize, r: usize, v: f32) {
    put_word::<K>(panel, K::a_at(kk / K::KP, r), kk, v)
}

/// Value `v` of k index `kk` into the 32-bit slot `at`.
#[inline(always)]
fn put_word<K: Kernel>(panel: &mut [f32], at: usize, kk: usize, v: f32) {
    if K::KP == 1 {
        panel[at] = v;
    } else {
        bytemuck::cast_slice_mut::<f32, u32>(panel)[at] |= to_bf16(v) << (16 * (kk % 2));
    }
}

/// The two bf16 values of a pair word as f32: (low half — the even k —, high half).
#[inline(always)]
pub fn halves(w: u32) -> (f32, f32) {
    (f32::from_bits(w << 16), f32::from_bits(w & 0xFFFF_0000))
}

/// An emulated tile's accumulators written to (or, with `accumulate`, added into) C.
///
/// # Safety
/// `c` points at MR writable rows of NR floats, `ldc` floats apart.
pub unsafe fn store_tile<const MR: usize, const NR: usize>(acc: &[[f32; NR]; MR], c: *mut f32, ldc: usize, accumulate: bool) {
    for (r, acc_r) in acc.iter().enumerate() {
        // SAFETY: the caller's contract.
        let row = unsafe { std::slice::from_raw_parts_mut(c.add(r * ldc), NR) };
        for (o, &v) in row.iter_mut().zip(acc_r) {
            *o = if accumulate { *o + v } else { v };
        }
    }
}

/// The flush to zero of the bf16 instructions' f32 results (subnormals to signed zero).
#[inline(always)]
pub fn ftz(x: f32) -> f32 {
    if x.abs() < f32::MIN_POSITIVE { 0f32.copysign(x) } else { x }
}

/// Steps of a block of `kc` values of k.
#[inline(always)]
pub const fn steps<K: Kernel>(kc: usize) -> usize {
    kc.div_ceil(K::KP)
}

pub struct F32Avx2;
pub struct F32Avx512;
pub struct Bf16Avx512;
pub struct Bf16Emulated;
/// [`Bf16Emulated`] (same layout and blocking) written with AVX2 intrinsics: the same
/// operations on 8 lanes at once, for the tests' speed.
pub struct Bf16EmulatedAvx2;

impl Kernel for F32Avx2 {
    const KIND: GemmKernel = GemmKernel::F32Avx2;
    // 12 ymm accumulators + 2 B vectors + 1 broadcast of the 16 registers; 12 independent FMA
    // chains cover 2 FMA pipes × 4-5 cycles of latency.
    const MR: usize = 6;
    const NR: usize = 16;
    const KP: usize = 1;
    // B panel 16 KiB (L1), A block 144 KiB (L2).
    const KC: usize = 256;
    const MC: usize = 144;
    const NC: usize = 1024;
    const QB: usize = 48;

    tiles!(tile_f32_avx2);
}

impl Kernel for F32Avx512 {
    const KIND: GemmKernel = GemmKernel::F32Avx512;
    // 24 zmm accumulators of the 32.
    const MR: usize = 12;
    const NR: usize = 32;
    const KP: usize = 1;
    const KC: usize = 256;
    const MC: usize = 144;
    const NC: usize = 1024;
    const QB: usize = 96;

    tiles!(tile_f32_avx512);
}

/// KC of both bf16 kernels (they must agree for the emulation to give the hardware's bits):
/// 256 pairs, the same bytes per block as the f32 kernels.
const BF16_KC: usize = 512;

impl Kernel for Bf16Avx512 {
    const KIND: GemmKernel = GemmKernel::Bf16Avx512;
    const MR: usize = 12;
    const NR: usize = 32;
    const KP: usize = 2;
    const KC: usize = BF16_KC;
    const MC: usize = 144;
    const NC: usize = 1024;
    const QB: usize = 96;

    tiles!(tile_bf16_avx512);

    #[inline(always)]
    fn pair_words(lo: &[f32], hi: Option<&[f32]>, dst: &mut [u32]) {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: this kernel runs only where avx512bf16 was detected.
        unsafe {
            pair_words_avx512bf16(lo, hi, dst)
        }
        #[cfg(not(target_arch = "x86_64"))]
        pair_words_scalar(lo, hi, dst)
    }

    #[inline(always)]
    fn row_words(src: &[f32], dst: &mut [u32]) {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above.
        unsafe {
            row_words_avx512bf16(src, dst)
        }
        #[cfg(not(target_arch = "x86_64"))]
        row_words_scalar(src, dst)
    }
}

/// [`Kernel::pair_words`] with `vcvtneps2bf16` (the same rounding as [`to_bf16`], per the SDM's
/// `convert_fp32_to_bfloat16`), 16 words per step.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vl,avx2,fma,avx512bf16")]
#[inline]
unsafe fn pair_words_avx512bf16(lo: &[f32], hi: Option<&[f32]>, dst: &mut [u32]) {
    use std::arch::x86_64::*;
    let n = dst.len().min(lo.len()).min(hi.map_or(usize::MAX, <[f32]>::len));
    let full = n / 16 * 16;
    // SAFETY: every access is below `full ≤` each slice's length; __m256bh is 16 u16 lanes.
    unsafe {
        let half = |p: *const f32| -> __m512i { _mm512_cvtepu16_epi32(std::mem::transmute::<__m256bh, __m256i>(_mm512_cvtneps_pbh(_mm512_loadu_ps(p)))) };
        for i in (0..full).step_by(16) {
            let mut w = half(lo.as_ptr().add(i));
            if let Some(hi) = hi {
                w = _mm512_or_si512(w, _mm512_slli_epi32::<16>(half(hi.as_ptr().add(i))));
            }
            _mm512_storeu_si512(dst.as_mut_ptr().add(i) as *mut _, w);
        }
    }
    pair_words_scalar(&lo[full..n], hi.map(|h| &h[full..n]), &mut dst[full..n]);
}

/// [`Kernel::row_words`] with `vcvtne2ps2bf16`: 32 consecutive values become 32 bf16 in order,
/// i.e. 16 pair words (low half first).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vl,avx2,fma,avx512bf16")]
#[inline]
unsafe fn row_words_avx512bf16(src: &[f32], dst: &mut [u32]) {
    use std::arch::x86_64::*;
    let n = dst.len().min(src.len() / 2);
    let full = n / 16 * 16;
    // SAFETY: reads below 2·full ≤ src.len(), writes below full ≤ dst.len(); __m512bh is 64 bytes.
    unsafe {
        for s in (0..full).step_by(16) {
            let p = src.as_ptr().add(2 * s);
            let w = _mm512_cvtne2ps_pbh(_mm512_loadu_ps(p.add(16)), _mm512_loadu_ps(p));
            _mm512_storeu_si512(dst.as_mut_ptr().add(s) as *mut _, std::mem::transmute::<__m512bh, __m512i>(w));
        }
    }
    row_words_scalar(&src[2 * full..], &mut dst[full..]);
}

impl Kernel for Bf16Emulated {
    const KIND: GemmKernel = GemmKernel::Bf16Emulated;
    const MR: usize = 4;
    const NR: usize = 16;
    const KP: usize = 2;
    const KC: usize = BF16_KC;
    const MC: usize = 144;
    const NC: usize = 1024;
    const QB: usize = 48;

    #[inline(always)]
    unsafe fn tile(steps: usize, a: *const f32, b: *const f32, c: *mut f32, ldc: usize, accumulate: bool) {
        // SAFETY: forwarded contract.
        unsafe { tile_bf16_emulated::<{ Self::MR }>(steps, a, b, c, ldc, accumulate) }
    }
    #[inline(always)]
    unsafe fn tile_qb(steps: usize, a: *const f32, b: *const f32, c: *mut f32, ldc: usize, accumulate: bool) {
        // SAFETY: forwarded contract.
        unsafe { tile_bf16_emulated::<{ Self::QB }>(steps, a, b, c, ldc, accumulate) }
    }
}

impl Kernel for Bf16EmulatedAvx2 {
    const KIND: GemmKernel = GemmKernel::Bf16Emulated;
    const MR: usize = Bf16Emulated::MR;
    const NR: usize = Bf16Emulated::NR;
    const KP: usize = 2;
    const KC: usize = Bf16Emulated::KC;
    const MC: usize = Bf16Emulated::MC;
    const NC: usize = Bf16Emulated::NC;
    const QB: usize = Bf16Emulated::QB;
    tiles!(tile_bf16_emulated_avx2);
}

/// The emulated `vdpbf16ps` tile (see the module doc).
#[inline(always)]
unsafe fn tile_bf16_emulated<const AS: usize>(steps: usize, a: *const f32, b: *const f32, c: *mut f32, ldc: usize, accumulate: bool) {
    {
        const MR: usize = Bf16Emulated::MR;
        const NR: usize = Bf16Emulated::NR;
        let mut acc = [[0f32; NR]; MR];
        // SAFETY: the caller's contract: in-bounds panels, MR writable rows of NR floats.
        unsafe {
            let (a, b) = (a as *const u32, b as *const u32);
            for s in 0..steps {
                let bw = &*(b.add(s * NR) as *const [u32; NR]);
                let (bh, bl) = (bw.map(|w| halves(w).1), bw.map(|w| halves(w).0));
                for (r, acc_r) in acc.iter_mut().enumerate() {
                    let (al, ah) = halves(*a.add(s * AS + r));
                    for j in 0..NR {
                        let t = ftz(acc_r[j] + ah * bh[j]);
                        acc_r[j] = ftz(t + al * bl[j]);
                    }
                }
            }
            store_tile(&acc, c, ldc, accumulate);
        }
    }
}

/// `body(0..n)` unrolled by 4 (the loop's own instructions are a sixth of a 6×16 step otherwise).
#[inline(always)]
fn unrolled4(n: usize, mut body: impl FnMut(usize)) {
    let mut i = 0;
    while i + 4 <= n {
        body(i);
        body(i + 1);
        body(i + 2);
        body(i + 3);
        i += 4;
    }
    while i < n {
        body(i);
        i += 1;
    }
}

/// Starts fetching the `rows` × `cols` C tile the kernel updates at its end (read to accumulate
/// or written): the update otherwise waits on L3 for every row (+10% on the big linears).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn prefetch_c(c: *mut f32, ldc: usize, rows: usize, cols: usize) {
    use std::arch::x86_64::{_MM_HINT_T0, _mm_prefetch};
    for r in 0..rows {
        // SAFETY: prefetches never fault; the addresses are the tile's first and last floats.
        unsafe {
            _mm_prefetch::<_MM_HINT_T0>(c.wrapping_add(r * ldc) as *const i8);
            _mm_prefetch::<_MM_HINT_T0>(c.wrapping_add(r * ldc + cols - 1) as *const i8);
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn tile_f32_avx2<const AS: usize>(kc: usize, a: *const f32, b: *const f32, c: *mut f32, ldc: usize, accumulate: bool) {
    use std::arch::x86_64::*;
    const MR: usize = F32Avx2::MR;
    // SAFETY: see `Kernel::tile`.
    unsafe {
        prefetch_c(c, ldc, MR, 16);
        let mut acc = [[_mm256_setzero_ps(); 2]; MR];
        let step = |acc: &mut [[__m256; 2]; MR], kk: usize| {
            let b0 = _mm256_loadu_ps(b.add(kk * 16));
            let b1 = _mm256_loadu_ps(b.add(kk * 16 + 8));
            let ak = a.add(kk * AS);
            for (r, acc_r) in acc.iter_mut().enumerate() {
                let av = _mm256_broadcast_ss(&*ak.add(r));
                acc_r[0] = _mm256_fmadd_ps(av, b0, acc_r[0]);
                acc_r[1] = _mm256_fmadd_ps(av, b1, acc_r[1]);
            }
        };
        unrolled4(kc, |kk| step(&mut acc, kk));
        for (r, acc_r) in acc.iter().enumerate() {
            let p = c.add(r * ldc);
            if accumulate {
                _mm256_storeu_ps(p, _mm256_add_ps(_mm256_loadu_ps(p), acc_r[0]));
                _mm256_storeu_ps(p.add(8), _mm256_add_ps(_mm256_loadu_ps(p.add(8)), acc_r[1]));
            } else {
                _mm256_storeu_ps(p, acc_r[0]);
                _mm256_storeu_ps(p.add(8), acc_r[1]);
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
#[inline]
unsafe fn tile_f32_avx512<const AS: usize>(kc: usize, a: *const f32, b: *const f32, c: *mut f32, ldc: usize, accumulate: bool) {
    use std::arch::x86_64::*;
    const MR: usize = F32Avx512::MR;
    // SAFETY: see `Kernel::tile`.
    unsafe {
        prefetch_c(c, ldc, MR, 32);
        let mut acc = [[_mm512_setzero_ps(); 2]; MR];
        let step = |acc: &mut [[__m512; 2]; MR], kk: usize| {
            let b0 = _mm512_loadu_ps(b.add(kk * 32));
            let b1 = _mm512_loadu_ps(b.add(kk * 32 + 16));
            let ak = a.add(kk * AS);
            for (r, acc_r) in acc.iter_mut().enumerate() {
                let av = _mm512_set1_ps(*ak.add(r));
                acc_r[0] = _mm512_fmadd_ps(av, b0, acc_r[0]);
                acc_r[1] = _mm512_fmadd_ps(av, b1, acc_r[1]);
            }
        };
        unrolled4(kc, |kk| step(&mut acc, kk));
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

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vl,avx2,fma,avx512bf16")]
#[inline]
unsafe fn tile_bf16_avx512<const AS: usize>(steps: usize, a: *const f32, b: *const f32, c: *mut f32, ldc: usize, accumulate: bool) {
    use std::arch::x86_64::*;
    const MR: usize = Bf16Avx512::MR;
    // SAFETY: see `Kernel::tile`; __m512i and __m512bh are both 64 bytes of lanes.
    unsafe {
        let (a, b) = (a as *const i32, b as *const i32);
        prefetch_c(c, ldc, MR, 32);
        let mut acc = [[_mm512_setzero_ps(); 2]; MR];
        let step = |acc: &mut [[__m512; 2]; MR], s: usize| {
            let b0: __m512bh = std::mem::transmute(_mm512_loadu_si512(b.add(s * 32) as *const _));
            let b1: __m512bh = std::mem::transmute(_mm512_loadu_si512(b.add(s * 32 + 16) as *const _));
            let ak = a.add(s * AS);
            for (r, acc_r) in acc.iter_mut().enumerate() {
                let av: __m512bh = std::mem::transmute(_mm512_set1_epi32(*ak.add(r)));
                acc_r[0] = _mm512_dpbf16_ps(acc_r[0], av, b0);
                acc_r[1] = _mm512_dpbf16_ps(acc_r[1], av, b1);
            }
        };
        unrolled4(steps, |s| step(&mut acc, s));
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bf16_rounding_is_nearest_even_with_subnormals_flushed() {
        let bits = |x: f32| to_bf16(x);
        assert_eq!(bits(1.0), 0x3F80);
        // 1 + 2^-8 is halfway between bf16 1.0 and 1.0078125: ties to the even one (1.0).
        assert_eq!(bits(1.0 + 1.0 / 256.0), 0x3F80);
        // 1 + 3·2^-8 is halfway between 1.0078125 (odd) and 1.015625: to 1.015625.
        assert_eq!(bits(1.0 + 3.0 / 256.0), 0x3F82);
        assert_eq!(bits(1.0 + 1.0 / 256.0 + 1e-6), 0x3F81);
        assert_eq!(bits(-2.5), 0xC020);
        assert_eq!(bits(1e-40), 0);
        assert_eq!(bits(-1e-40), 0x8000);
        assert_eq!(bits(f32::INFINITY), 0x7F80);
        assert_eq!(bits(f32::MAX), 0x7F80); // rounds up to infinity
        assert!(f32::from_bits(bits(f32::NAN) << 16).is_nan());
    }

    /// `convert_fp32_to_bfloat16` of the SDM by arithmetic (nearest of the two bf16 neighbours,
    /// ties to the even one), not by [`to_bf16`]'s bias trick.
    fn sdm_bf16(x: f32) -> u32 {
        let b = x.to_bits();
        if x == 0.0 || x.is_subnormal() {
            return (b >> 16) & 0x8000;
        }
        if x.is_nan() {
            return (b >> 16) | 0x0040;
        }
        if x.is_infinite() {
            return b >> 16;
        }
        // Magnitudes: the bf16 below |x| and the next one up (2^128 past the largest finite).
        let mag = b & 0x7FFF_FFFF;
        let (down, up) = (mag & 0xFFFF_0000, (mag & 0xFFFF_0000) + 0x1_0000);
        let value = |bits: u32| if bits == 0x7F80_0000 { 2f64.powi(128) } else { f32::from_bits(bits) as f64 };
        let ax = f32::from_bits(mag) as f64;
        let (dd, du) = (ax - value(down), value(up) - ax);
        let pick = if dd < du || (dd == du && (down >> 16) & 1 == 0) { down } else { up };
        ((b >> 16) & 0x8000) | (pick >> 16)
    }

    /// Values where conversions go wrong: ties both ways, just off ties, subnormals, ±0, ±inf,
    /// NaNs, the overflow to inf, and mixed ordinary bits.
    fn awkward(n: usize) -> Vec<f32> {
        let special = [1.0 + 1.0 / 256.0, 1.0 + 3.0 / 256.0, -(1.0 + 1.0 / 256.0), 1e-40, -1e-40, 0.0, -0.0, f32::INFINITY, f32::NEG_INFINITY, f32::NAN, f32::MAX, f32::MIN_POSITIVE, -f32::MIN_POSITIVE];
        (0..n)
            .map(|i| match i % 3 {
                0 => special[(i / 3) % special.len()],
                1 => f32::from_bits((i as u32).wrapping_mul(2_654_435_761) ^ 0x0000_8000),
                _ => f32::from_bits(0x3F80_8000 + ((i as u32) << 16)), // exact ties at many exponents' mantissas
            })
            .collect()
    }

    /// The pair-word packers of every bf16 kernel this CPU runs — the `vcvtne(2)ps2bf16` ones where
    /// it has AVX512_BF16, always the portable ones the emulated kernel uses — give the SDM's bits,
    /// on lengths with and without a vector remainder.
    #[test]
    fn pair_word_packers_give_the_conversion_instructions_bits() {
        let mut packers: Vec<(&str, fn(&[f32], Option<&[f32]>, &mut [u32]), fn(&[f32], &mut [u32]))> =
            vec![("emulated", <Bf16Emulated as Kernel>::pair_words, <Bf16Emulated as Kernel>::row_words)];
        if GemmKernel::Bf16Avx512.available() {
            packers.push(("avx512bf16", <Bf16Avx512 as Kernel>::pair_words, <Bf16Avx512 as Kernel>::row_words));
        }
        for (name, pair, row) in packers {
            for n in [1, 15, 16, 33, 96, 257] {
                let (lo, hi) = (awkward(n), awkward(n + 7)[7..].to_vec());
                let mut got = vec![0xDEAD_BEEF; n];
                pair(&lo, Some(&hi), &mut got);
                for i in 0..n {
                    assert_eq!(got[i], sdm_bf16(lo[i]) | (sdm_bf16(hi[i]) << 16), "{name} pair_words n={n} [{i}]: {} {}", lo[i], hi[i]);
                }
                pair(&lo, None, &mut got);
                for i in 0..n {
                    assert_eq!(got[i], sdm_bf16(lo[i]), "{name} pair_words (no high row) n={n} [{i}]: {}", lo[i]);
                }
                let mut words = vec![0xDEAD_BEEF; n.div_ceil(2)];
                row(&lo, &mut words);
                for (s, &w) in words.iter().enumerate() {
                    let high = lo.get(2 * s + 1).map_or(0, |&v| sdm_bf16(v) << 16);
                    assert_eq!(w, sdm_bf16(lo[2 * s]) | high, "{name} row_words n={n} [{s}]");
                }
            }
        }
    }
}

/// [`tile_bf16_emulated`] on ymm registers: products exact in f32 (`mul`), one rounding per
/// `add`, FTZ by a compare and blend — bit for bit the scalar emulation.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn tile_bf16_emulated_avx2<const AS: usize>(steps: usize, a: *const f32, b: *const f32, c: *mut f32, ldc: usize, accumulate: bool) {
    use std::arch::x86_64::*;
    const MR: usize = Bf16Emulated::MR;
    const _: () = assert!(Bf16Emulated::NR == 16);
    // SAFETY: see `Kernel::tile`.
    unsafe {
        let hi_mask = _mm256_set1_epi32(0xFFFF_0000u32 as i32);
        let abs_mask = _mm256_castsi256_ps(_mm256_set1_epi32(0x7FFF_FFFF));
        let sign_mask = _mm256_castsi256_ps(_mm256_set1_epi32(0x8000_0000u32 as i32));
        let min_normal = _mm256_set1_ps(f32::MIN_POSITIVE);
        let ftz = |x: __m256| _mm256_blendv_ps(x, _mm256_and_ps(x, sign_mask), _mm256_cmp_ps::<_CMP_LT_OQ>(_mm256_and_ps(x, abs_mask), min_normal));
        let (a, b) = (a as *const u32, b as *const __m256i);
        let mut acc = [[_mm256_setzero_ps(); 2]; MR];
        for s in 0..steps {
            let bw = [_mm256_loadu_si256(b.add(2 * s)), _mm256_loadu_si256(b.add(2 * s + 1))];
            let bh = bw.map(|w| _mm256_castsi256_ps(_mm256_and_si256(w, hi_mask)));
            let bl = bw.map(|w| _mm256_castsi256_ps(_mm256_slli_epi32::<16>(w)));
            for (r, acc_r) in acc.iter_mut().enumerate() {
                let aw = *a.add(s * AS + r);
                let (ah, al) = (_mm256_set1_ps(f32::from_bits(aw & 0xFFFF_0000)), _mm256_set1_ps(f32::from_bits(aw << 16)));
                for h in 0..2 {
                    let t = ftz(_mm256_add_ps(acc_r[h], _mm256_mul_ps(ah, bh[h])));
                    acc_r[h] = ftz(_mm256_add_ps(t, _mm256_mul_ps(al, bl[h])));
                }
            }
        }
        for (r, acc_r) in acc.iter().enumerate() {
            let p = c.add(r * ldc);
            if accumulate {
                _mm256_storeu_ps(p, _mm256_add_ps(_mm256_loadu_ps(p), acc_r[0]));
                _mm256_storeu_ps(p.add(8), _mm256_add_ps(_mm256_loadu_ps(p.add(8)), acc_r[1]));
            } else {
                _mm256_storeu_ps(p, acc_r[0]);
                _mm256_storeu_ps(p.add(8), acc_r[1]);
            }
        }
    }
}
