//! The AMX bf16 micro-kernel (`tdpbf16ps` on tile registers, Sapphire Rapids and later) and its
//! exact emulation in portable code, behind the same [`Kernel`] trait as the AVX-512 kernels.
//!
//! A 32×32 output tile is four 16×16 f32 tiles (tmm0–3); each chunk of 16 steps (bf16 pairs)
//! loads two A tiles (tmm4–5: 16 rows × 16 pair words) and two B tiles (tmm6–7: 16 steps × 16
//! columns, which is the B panel's own layout read with a 128-byte stride) and runs four
//! `tdpbf16ps`. A tile row must hold 16 consecutive steps of one row, so the A panel of this
//! kernel is laid out by chunks (`a_at`), zero-padded to whole chunks; the B panel's last chunk,
//! when short, is copied into a zeroed buffer. AMX has no fused attention here (the scores are
//! read in place with the default layout): its attention runs as two GEMMs.
//!
//! Arithmetic, per the Intel SDM's pseudocode of `TDPBF16PS`: per output, for each step in
//! order, `acc += a.lo·b.lo`, then `acc += a.hi·b.hi` — the even k first, unlike `vdpbf16ps` —
//! each an f32 FMA with round-to-nearest-even and the result flushed to zero (inputs from our
//! packers are never subnormal). Each K block starts from zero tiles and is added to the output,
//! as the other kernels do. [`Bf16AmxEmulated`] computes exactly that, padding steps included,
//! so the accuracy tests run the AMX arithmetic on every CPU. Whether real tiles round exactly
//! so has not been checked: no AMX machine was at hand, and the kernel is untimed.
//!
//! Linux hands out the tile state only on request (`arch_prctl(ARCH_REQ_XCOMP_PERM,
//! XFEATURE_XTILEDATA)`), made once in [`available`]; each thread loads the tile configuration
//! before its first tile. Since the tiles were never run here, [`available`] also runs one tile
//! against the emulation first and leaves AMX unused (with the AVX-512 kernel taking its place)
//! if they disagree by more than a rounding.

use std::sync::OnceLock;

use super::kernels::{Bf16Avx512, GemmKernel, Kernel, ftz, halves, store_tile};

/// Steps per tile row: 16 pair words, 64 bytes.
const TK: usize = 16;

/// Whether this CPU and OS run AMX-BF16 tiles (CPUID leaf 7: AMX-BF16 and AMX-TILE; XCR0: the
/// tile state enabled; Linux: the permission granted to this process), with the AVX-512 bf16
/// packers, and a tile agrees with the emulation. Checked once.
pub fn available() -> bool {
    static A: OnceLock<bool> = OnceLock::new();
    *A.get_or_init(|| {
        let f = super::isa::Features::detect();
        super::isa::Isa::Avx512.available() && f.avx512bf16 && detect() && tiles_agree_with_emulation()
    })
}

/// One 32×32 tile over 40 steps (two chunks and a short one), accumulating, on the tiles and in
/// the emulation: within the bound of the GEMM tests (a rounding of another order per step
/// passes; a wrong layout or order of operands is off by ~1).
fn tiles_agree_with_emulation() -> bool {
    const STEPS: usize = 40;
    let word = |i: usize| super::kernels::to_bf16(((i * 7919) % 2001) as f32 / 1000.0 - 1.0) | (super::kernels::to_bf16(((i * 104_729) % 1999) as f32 / 999.0 - 1.0) << 16);
    let a: Vec<u32> = (0..Bf16Amx::a_len(STEPS)).map(word).collect();
    let b: Vec<u32> = (0..STEPS * Bf16Amx::NR).map(|i| word(i + 5)).collect();
    let c0: Vec<f32> = (0..Bf16Amx::MR * Bf16Amx::NR).map(|i| (i % 13) as f32 - 6.0).collect();
    let (mut hw, mut em) = (c0.clone(), c0);
    let (ap, bp) = (a.as_ptr() as *const f32, b.as_ptr() as *const f32);
    // SAFETY: AMX and the AVX-512 bf16 features were detected; the panels hold a_len(STEPS) and
    // STEPS·NR words, the outputs MR rows of NR floats.
    unsafe {
        #[cfg(target_arch = "x86_64")]
        tile_amx(STEPS, ap, bp, hw.as_mut_ptr(), Bf16Amx::NR, true);
        tile_emulated(STEPS, ap, bp, em.as_mut_ptr(), Bf16Amx::NR, true);
    }
    let bound = (2 * STEPS) as f32 * 256.0 * f32::EPSILON * 2.0;
    hw.iter().zip(&em).all(|(x, y)| (x - y).abs() <= bound)
}

#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn detect() -> bool {
    use std::arch::x86_64::{__cpuid, __cpuid_count};
    #[allow(unused_unsafe)]
    // SAFETY: cpuid exists on every x86_64 CPU.
    let (max, l1) = unsafe { (__cpuid(0).eax, __cpuid(1)) };
    if max < 7 || (l1.ecx >> 27) & 1 == 0 {
        return false; // no leaf 7, or no OSXSAVE (then xgetbv faults)
    }
    #[allow(unused_unsafe)]
    // SAFETY: as above.
    let edx = unsafe { __cpuid_count(7, 0).edx };
    let (amx_bf16, amx_tile) = ((edx >> 22) & 1 == 1, (edx >> 24) & 1 == 1);
    if !(amx_bf16 && amx_tile) {
        return false;
    }
    let (lo, _hi): (u32, u32);
    // SAFETY: OSXSAVE is set, so xgetbv with ecx = 0 reads XCR0.
    unsafe { std::arch::asm!("xgetbv", in("ecx") 0u32, out("eax") lo, out("edx") _hi, options(nomem, nostack)) };
    // XTILECFG (bit 17) and XTILEDATA (bit 18).
    if lo & (3 << 17) != 3 << 17 {
        return false;
    }
    const SYS_ARCH_PRCTL: i64 = 158;
    const ARCH_REQ_XCOMP_PERM: i64 = 0x1023;
    const XFEATURE_XTILEDATA: i64 = 18;
    let ret: i64;
    // SAFETY: the arch_prctl system call only changes this process's permitted xstate.
    unsafe {
        std::arch::asm!("syscall", inlateout("rax") SYS_ARCH_PRCTL => ret, in("rdi") ARCH_REQ_XCOMP_PERM, in("rsi") XFEATURE_XTILEDATA,
            lateout("rcx") _, lateout("r11") _, options(nostack))
    };
    ret == 0
}

#[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
fn detect() -> bool {
    false
}

pub struct Bf16Amx;
pub struct Bf16AmxEmulated;

/// [`Kernel::a_at`] of both: chunk by chunk of 16 steps, each row's 16 words together.
#[inline(always)]
fn a_at_chunked<K: Kernel>(s: usize, r: usize) -> usize {
    (s / TK) * K::MR * TK + r * TK + s % TK
}

macro_rules! amx_layout {
    () => {
        const MR: usize = 32;
        const NR: usize = 32;
        const KP: usize = 2;
        const KC: usize = Bf16Avx512::KC;
        // A block 128 rows × 256 steps, 128 KiB (L2).
        const MC: usize = 128;
        const NC: usize = 1024;
        const QB: usize = 32;

        #[inline(always)]
        fn a_at(s: usize, r: usize) -> usize {
            a_at_chunked::<Self>(s, r)
        }

        #[inline(always)]
        fn a_len(steps: usize) -> usize {
            steps.next_multiple_of(TK) * Self::MR
        }

        unsafe fn tile_qb(_: usize, _: *const f32, _: *const f32, _: *mut f32, _: usize, _: bool) {
            unreachable!("the AMX kernels have no fused attention")
        }
    };
}

impl Kernel for Bf16Amx {
    const KIND: GemmKernel = GemmKernel::Bf16Amx;
    amx_layout!();

    #[inline(always)]
    unsafe fn tile(steps: usize, a: *const f32, b: *const f32, c: *mut f32, ldc: usize, accumulate: bool) {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: forwarded contract; this kernel runs only where `available()` said so.
        unsafe {
            tile_amx(steps, a, b, c, ldc, accumulate)
        }
        #[cfg(not(target_arch = "x86_64"))]
        unreachable!("AMX on another target {steps:?} {a:?} {b:?} {c:?} {ldc} {accumulate}")
    }

    #[inline(always)]
    fn pair_words(lo: &[f32], hi: Option<&[f32]>, dst: &mut [u32]) {
        <Bf16Avx512 as Kernel>::pair_words(lo, hi, dst)
    }

    #[inline(always)]
    fn row_words(src: &[f32], dst: &mut [u32]) {
        <Bf16Avx512 as Kernel>::row_words(src, dst)
    }
}

impl Kernel for Bf16AmxEmulated {
    const KIND: GemmKernel = GemmKernel::Bf16AmxEmulated;
    amx_layout!();

    #[inline(always)]
    unsafe fn tile(steps: usize, a: *const f32, b: *const f32, c: *mut f32, ldc: usize, accumulate: bool) {
        // SAFETY: forwarded contract.
        unsafe { tile_emulated(steps, a, b, c, ldc, accumulate) }
    }
}

/// The tile computation of [`tile_amx`] in portable code (see the module doc), padding steps
/// (zero A words, B rows past `steps` read as zero) included.
#[inline(always)]
unsafe fn tile_emulated(steps: usize, a: *const f32, b: *const f32, c: *mut f32, ldc: usize, accumulate: bool) {
    const MR: usize = Bf16AmxEmulated::MR;
    const NR: usize = Bf16AmxEmulated::NR;
    let mut acc = [[0f32; NR]; MR];
    // SAFETY: the caller's contract: the A panel holds `a_len(steps)` words, B `steps` rows of
    // NR words, c MR writable rows of NR floats.
    unsafe {
        let (a, b) = (a as *const u32, b as *const u32);
        for s in 0..steps.next_multiple_of(TK) {
            let bw = if s < steps { *(b.add(s * NR) as *const [u32; NR]) } else { [0; NR] };
            let (bl, bh) = (bw.map(|w| halves(w).0), bw.map(|w| halves(w).1));
            for (r, acc_r) in acc.iter_mut().enumerate() {
                let (al, ah) = halves(*a.add(Bf16AmxEmulated::a_at(s, r)));
                for j in 0..NR {
                    let t = ftz(acc_r[j] + al * bl[j]);
                    acc_r[j] = ftz(t + ah * bh[j]);
                }
            }
        }
        store_tile(&acc, c, ldc, accumulate);
    }
}

/// The tile configuration: palette 1, tiles 0–7 of 16 rows × 64 bytes.
#[repr(C, align(64))]
struct TileConfig {
    palette: u8,
    start_row: u8,
    reserved: [u8; 14],
    colsb: [u16; 16],
    rows: [u8; 16],
}

static CONFIG: TileConfig = TileConfig {
    palette: 1,
    start_row: 0,
    reserved: [0; 14],
    colsb: [64, 64, 64, 64, 64, 64, 64, 64, 0, 0, 0, 0, 0, 0, 0, 0],
    rows: [16, 16, 16, 16, 16, 16, 16, 16, 0, 0, 0, 0, 0, 0, 0, 0],
};

thread_local! {
    static CONFIGURED: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// 64-byte-aligned words (a short last B chunk, an output tile to add).
#[repr(C, align(64))]
struct Block<T, const N: usize>([T; N]);

/// One 32×32 tile over `steps` steps on AMX tiles (the contract of [`Kernel::tile`]).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vl,avx2,fma,avx512bf16")]
#[inline]
unsafe fn tile_amx(steps: usize, a: *const f32, b: *const f32, c: *mut f32, ldc: usize, accumulate: bool) {
    use std::arch::asm;
    const MR: usize = Bf16Amx::MR;
    const NR: usize = Bf16Amx::NR;
    if !CONFIGURED.get() {
        // SAFETY: AMX is available (the kernel's contract) and CONFIG is a valid palette-1 config.
        unsafe { asm!("ldtilecfg [{}]", in(reg) &CONFIG, options(nostack, readonly)) };
        CONFIGURED.set(true);
    }
    let (a, b) = (a as *const u32, b as *const u32);
    let full = steps / TK;
    let mut tail = Block([0u32; TK * NR]);
    // SAFETY: the A panel holds whole chunks (a_len); B tiles read `full` chunks of 16 rows of NR
    // words, the short last one from `tail`; stores stay in the caller's MR rows of NR floats
    // (or the scratch). Tile registers are used by no other code.
    unsafe {
        asm!("tilezero tmm0", "tilezero tmm1", "tilezero tmm2", "tilezero tmm3", options(nostack, nomem));
        for ch in 0..steps.div_ceil(TK) {
            let ap = a.add(ch * MR * TK);
            let bp = if ch < full {
                b.add(ch * TK * NR)
            } else {
                let rows = steps - ch * TK;
                tail.0[..rows * NR].copy_from_slice(std::slice::from_raw_parts(b.add(ch * TK * NR), rows * NR));
                tail.0.as_ptr()
            };
            asm!(
                "tileloadd tmm4, [{a0} + {sa}]",
                "tileloadd tmm5, [{a1} + {sa}]",
                "tileloadd tmm6, [{b0} + {sb}]",
                "tileloadd tmm7, [{b1} + {sb}]",
                "tdpbf16ps tmm0, tmm4, tmm6",
                "tdpbf16ps tmm1, tmm4, tmm7",
                "tdpbf16ps tmm2, tmm5, tmm6",
                "tdpbf16ps tmm3, tmm5, tmm7",
                a0 = in(reg) ap,
                a1 = in(reg) ap.add(16 * TK),
                sa = in(reg) TK * 4,
                b0 = in(reg) bp,
                b1 = in(reg) bp.add(16),
                sb = in(reg) NR * 4,
                options(nostack, readonly)
            );
        }
        let mut sum = Block([0f32; MR * NR]);
        let (dst, ld) = if accumulate { (sum.0.as_mut_ptr(), NR) } else { (c, ldc) };
        asm!(
            "tilestored [{c0} + {s}], tmm0",
            "tilestored [{c1} + {s}], tmm1",
            "tilestored [{c2} + {s}], tmm2",
            "tilestored [{c3} + {s}], tmm3",
            c0 = in(reg) dst,
            c1 = in(reg) dst.add(16),
            c2 = in(reg) dst.add(16 * ld),
            c3 = in(reg) dst.add(16 * ld + 16),
            s = in(reg) ld * 4,
            options(nostack)
        );
        if accumulate {
            for (r, add) in sum.0.chunks_exact(NR).enumerate() {
                let row = std::slice::from_raw_parts_mut(c.add(r * ldc), NR);
                row.iter_mut().zip(add).for_each(|(o, v)| *o += v);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::gemm::tests::values;
    use super::super::gemm::{A, B, Cfg, Epilogue, Mat, PackedB, gemm};
    use super::super::kernels::to_bf16;
    use super::*;

    /// `TDPBF16PS` as the SDM's pseudocode states it, one output at a time, on the zero-padded
    /// tiles of the driver's KC blocks (each block from zero, added to the running sum).
    fn tdpbf16ps_reference(m: usize, k: usize, n: usize, a: &[f32], b: &[f32]) -> Vec<f32> {
        let bf = |x: f32| f32::from_bits(to_bf16(x) << 16);
        let kc = Bf16AmxEmulated::KC;
        let mut c = vec![0f32; m * n];
        for i in 0..m {
            for j in 0..n {
                let mut total = 0f32;
                for pc in (0..k).step_by(kc) {
                    let end = (pc + kc).min(k);
                    let mut acc = 0f32;
                    // Steps of whole 16-pair tile rows; values past k are the padding's zeros.
                    for p in (pc..pc + (end - pc).next_multiple_of(2 * TK)).step_by(2) {
                        let at = |q: usize| if q < end { (bf(a[i * k + q]), bf(b[q * n + j])) } else { (0.0, 0.0) };
                        let ((a0, b0), (a1, b1)) = (at(p), at(p + 1));
                        acc = ftz(acc + a0 * b0);
                        acc = ftz(acc + a1 * b1);
                    }
                    total = if pc == 0 { acc } else { total + acc };
                }
                c[i * n + j] = total;
            }
        }
        c
    }

    /// The emulation gives the pseudocode's bits through the whole driver (packed and unpacked
    /// operands, edge tiles, short last chunks, several K blocks, two threads); where the CPU has
    /// AMX the tiles stay within one f32 rounding per pair of those sums.
    #[test]
    fn amx_emulation_gives_the_pseudocode_bits() {
        for &(m, k, n) in &[(7, 1, 5), (33, 515, 40), (70, 1100, 65), (130, 64, 33)] {
            // Mixed magnitudes so that the order of additions shows in the last bits.
            let a: Vec<f32> = values(m * k, 7).iter().enumerate().map(|(i, v)| v * (1 << (i % 9)) as f32).collect();
            let b = values(k * n, 8);
            let want = tdpbf16ps_reference(m, k, n, &a, &b);
            let am = Mat { data: &a, row_stride: k, col_stride: 1 };
            let bm = Mat { data: &b, row_stride: n, col_stride: 1 };
            let mut kernels = vec![GemmKernel::Bf16AmxEmulated];
            if GemmKernel::Bf16Amx.available() {
                kernels.push(GemmKernel::Bf16Amx);
            }
            for kernel in kernels {
                let pb = PackedB::new(kernel, k, n, bm);
                for (name, bop) in [("packed", B::Packed(&pb)), ("mat", B::Mat(bm))] {
                    let mut c = vec![f32::NAN; m * n];
                    gemm(Cfg { kernel, threads: 2 }, m, k, n, A::Mat(am), bop, &mut c, n, false, Epilogue::default());
                    for (i, (x, y)) in c.iter().zip(&want).enumerate() {
                        if kernel == GemmKernel::Bf16AmxEmulated {
                            assert_eq!(x.to_bits(), y.to_bits(), "{name} {m}×{k}×{n} [{i}]: {x} vs {y}");
                        } else {
                            let bound = (k as f32) * 256.0 * f32::EPSILON * 2.0;
                            assert!((x - y).abs() <= bound, "AMX {name} {m}×{k}×{n} [{i}]: {x} vs {y}");
                        }
                    }
                }
            }
        }
    }

    /// The chunked A layout gives every (step, row) of a panel, padding steps included, its own
    /// slot, and the panel's length is exactly whole chunks.
    #[test]
    fn chunked_a_layout_is_a_bijection_onto_whole_chunks() {
        for steps in [1, 15, 16, 17, 256] {
            let len = Bf16AmxEmulated::a_len(steps);
            assert_eq!(len % (TK * Bf16AmxEmulated::MR), 0);
            let mut seen = vec![false; len];
            for s in 0..steps.next_multiple_of(TK) {
                for r in 0..Bf16AmxEmulated::MR {
                    let at = Bf16AmxEmulated::a_at(s, r);
                    assert!(!seen[at], "step {s} row {r} shares slot {at}");
                    seen[at] = true;
                }
            }
            assert!(seen.iter().all(|&s| s));
        }
    }
}
