//! Which kernels the CPU backend runs: the instruction set (detected at run time, or forced lower
//! with `D2VIZ_CPU_KERNELS` / an option), the precision of the GEMM operands, and the thread count.
//!
//! Every AVX-512 function is compiled for exactly `avx512f,avx512vl,avx2,fma` (the bf16 kernel adds
//! `avx512bf16`), and [`Isa::Avx512`] is only chosen where all of those are detected, so no
//! function runs with an instruction the CPU lacks. AVX2 functions are compiled for `avx2,fma`.

use std::sync::OnceLock;

/// The CPU features the kernels are gated on.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Features {
    pub avx2: bool,
    pub fma: bool,
    pub avx512f: bool,
    pub avx512vl: bool,
    pub avx512bf16: bool,
}

impl Features {
    /// This CPU's features (detected once).
    pub fn detect() -> Self {
        static F: OnceLock<Features> = OnceLock::new();
        *F.get_or_init(|| {
            #[cfg(target_arch = "x86_64")]
            {
                use std::arch::is_x86_feature_detected as has;
                Features {
                    avx2: has!("avx2"),
                    fma: has!("fma"),
                    avx512f: has!("avx512f"),
                    avx512vl: has!("avx512vl"),
                    avx512bf16: has!("avx512bf16"),
                }
            }
            #[cfg(not(target_arch = "x86_64"))]
            {
                Features::default()
            }
        })
    }
}

/// The instruction set of the f32 kernels.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, clap::ValueEnum)]
pub enum Isa {
    /// matrixmultiply GEMMs, direct convolutions, unfused attention (any CPU).
    Portable,
    /// Our kernels on ymm registers (6×16 tiles), for `avx2` + `fma`.
    Avx2,
    /// Our kernels on zmm registers (12×32 tiles), for `avx512f` + `avx512vl` (+ `avx2`, `fma`).
    Avx512,
}

impl Isa {
    pub fn name(self) -> &'static str {
        match self {
            Isa::Portable => "portable",
            Isa::Avx2 => "avx2",
            Isa::Avx512 => "avx512",
        }
    }

    /// Whether a CPU with `f` can run this path (every feature its functions are compiled for).
    pub fn runs_on(self, f: Features) -> bool {
        match self {
            Isa::Portable => true,
            Isa::Avx2 => cfg!(target_arch = "x86_64") && f.avx2 && f.fma,
            Isa::Avx512 => Isa::Avx2.runs_on(f) && f.avx512f && f.avx512vl,
        }
    }

    /// The best path for `f`.
    pub fn best(f: Features) -> Isa {
        [Isa::Avx512, Isa::Avx2].into_iter().find(|i| i.runs_on(f)).unwrap_or(Isa::Portable)
    }

    /// Whether this CPU runs the path (for dispatch: a stale or hand-made value never reaches
    /// code the CPU cannot run).
    pub fn available(self) -> bool {
        self.runs_on(Features::detect())
    }

    /// The path asked for (`None`: `D2VIZ_CPU_KERNELS`, else AVX-512 for bf16 where the CPU
    /// has AVX512_BF16 — its only bf16 path — else the calibrated choice), or the best one with
    /// a note when this CPU cannot run it.
    pub fn resolve(asked: Option<Isa>, precision: Precision, notes: &mut Vec<String>) -> Isa {
        let f = Features::detect();
        let best = Isa::best(f);
        let asked = match asked {
            Some(i) => i,
            None => match std::env::var("D2VIZ_CPU_KERNELS") {
                Err(_) if precision == Precision::Bf16 && Isa::Avx512.runs_on(f) && f.avx512bf16 => return Isa::Avx512,
                Err(_) => return calibration().chosen,
                Ok(v) => match <Isa as clap::ValueEnum>::from_str(v.trim(), true) {
                    Ok(i) => i,
                    Err(_) => {
                        notes.push(format!("D2VIZ_CPU_KERNELS=`{v}` is not one of avx512, avx2, portable; using {}", best.name()));
                        return best;
                    }
                },
            },
        };
        if asked.runs_on(f) {
            asked
        } else {
            notes.push(format!("cpu kernels `{}`: this CPU lacks the instructions; using {}", asked.name(), best.name()));
            best
        }
    }

    /// f32 lanes of one vector register (for the peak estimate).
    pub fn lanes(self) -> usize {
        match self {
            Isa::Portable => 4,
            Isa::Avx2 => 8,
            Isa::Avx512 => 16,
        }
    }
}

/// The automatic choice among the packed f32 paths this CPU runs (`auto`): each path's
/// single-thread GEMM rate, measured once per process (~20 ms: 5 interleaved rounds, the best
/// of each), and the path taken.
#[derive(Clone, Debug)]
pub struct Calibration {
    pub chosen: Isa,
    /// GFLOP/s per path, widest first.
    pub rates: Vec<(Isa, f64)>,
}

/// A narrower path is taken only when it is this much faster: a few ms of timing on a shared
/// machine scatter by ~10%, and on equal GEMM rates the wider path wins elsewhere (half the
/// instructions in the elementwise loops and the attention's softmax).
const NARROWER_MARGIN: f64 = 1.15;

/// The path for measured `rates` (widest first): the widest, unless a narrower one beats it by
/// [`NARROWER_MARGIN`] (then the fastest).
pub fn choose(rates: &[(Isa, f64)]) -> Option<Isa> {
    let &(widest, w) = rates.first()?;
    let &(fastest, r) = rates.iter().max_by(|a, b| a.1.total_cmp(&b.1))?;
    Some(if r > NARROWER_MARGIN * w { fastest } else { widest })
}

/// This CPU's calibration (measured on first use; the portable path is never faster than a
/// packed one and is not timed).
pub fn calibration() -> &'static Calibration {
    static C: OnceLock<Calibration> = OnceLock::new();
    C.get_or_init(|| {
        let paths: Vec<Isa> = [Isa::Avx512, Isa::Avx2].into_iter().filter(|i| i.available()).collect();
        let kernel = |i: Isa| if i == Isa::Avx512 { super::GemmKernel::F32Avx512 } else { super::GemmKernel::F32Avx2 };
        let mut rates: Vec<(Isa, f64)> = paths.iter().map(|&i| (i, 0.0)).collect();
        for _ in 0..5 {
            for (i, r) in rates.iter_mut() {
                *r = r.max(super::gemm::calibration_gflops(kernel(*i)));
            }
        }
        let chosen = choose(&rates).unwrap_or(Isa::Portable);
        Calibration { chosen, rates }
    })
}

/// The number format of GEMM operands (weights and activations); accumulation is always f32.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum Precision {
    #[default]
    F32,
    /// bfloat16 operands of the linears, attention products and convolutions (3×3 ones direct,
    /// not Winograd), f32 accumulation (LayerNorm, softmax, exp and GELU stay f32), where the
    /// CPU has AVX512_BF16; f32 elsewhere.
    Bf16,
}

/// How bf16 GEMMs are computed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Bf16 {
    /// `vdpbf16ps` on zmm registers.
    Hardware,
    /// The same arithmetic in portable code (operands rounded to bf16, pairs of exact products
    /// added in f32 in the instruction's order): for tests on any CPU.
    Emulated,
    /// AMX tiles (`tdpbf16ps`), where the CPU and OS have them; the rest as `Hardware`.
    Amx,
    /// The AMX tile arithmetic in portable code: for tests on any CPU.
    AmxEmulated,
}

impl Bf16 {
    /// The bf16 path for `isa` — AMX tiles where the CPU has them, else `vdpbf16ps` — or None
    /// with a note where the CPU has no bf16 instructions (`emulate` takes the emulated path
    /// instead). `amx` asks for the AMX arithmetic: the tiles, else their emulation.
    pub fn resolve(isa: Isa, emulate: bool, amx: bool, notes: &mut Vec<String>) -> Option<Bf16> {
        let f = Features::detect();
        let tiles = isa == Isa::Avx512 && super::GemmKernel::Bf16Amx.available();
        if amx || tiles {
            return Some(if tiles { Bf16::Amx } else { Bf16::AmxEmulated });
        }
        if isa == Isa::Avx512 && f.avx512bf16 {
            return Some(Bf16::Hardware);
        }
        if emulate {
            return Some(Bf16::Emulated);
        }
        let why = if f.avx512bf16 { format!("the {} kernels have no bf16 path", isa.name()) } else { "this CPU has no AVX512_BF16".into() };
        notes.push(format!("--precision bf16: {why}; running in f32"));
        None
    }
}

/// The measured f32 FMA peak of `threads` threads on `isa`'s registers, in GFLOP/s: independent
/// FMAs in registers only, ~0.1 s per thread, best of 3. Each thread's rate is taken over the
/// time it was on a core (Linux: `/proc/thread-self/schedstat`; elsewhere wall time), so a
/// machine shared with other work still gives the cores' peak at their current clock.
pub fn measured_peak_gflops(isa: Isa, threads: usize, pool: &rayon::ThreadPool) -> f64 {
    const ITERS: usize = 1 << 24;
    // 12 independent accumulators × lanes × 2 flops per iteration.
    let flops = (ITERS * 12 * isa.lanes() * 2) as f64;
    (0..3)
        .map(|_| {
            let rates: Vec<f64> = pool.install(|| {
                use rayon::prelude::*;
                (0..threads)
                    .into_par_iter()
                    .map(|i| {
                        let (t, cpu) = (std::time::Instant::now(), thread_cpu_seconds());
                        std::hint::black_box(fma_loop(isa, ITERS, i as f32));
                        let secs = match (cpu, thread_cpu_seconds()) {
                            (Some(a), Some(b)) if b > a => b - a,
                            _ => t.elapsed().as_secs_f64(),
                        };
                        flops / secs / 1e9
                    })
                    .collect()
            });
            rates.iter().sum::<f64>()
        })
        .fold(0.0, f64::max)
}

/// Seconds the calling thread has been on a core (Linux), in ns resolution.
pub fn thread_cpu_seconds() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    Some(s.split_whitespace().next()?.parse::<f64>().ok()? * 1e-9)
}

/// Seconds all threads of this process have been on a core (Linux).
pub fn process_cpu_seconds() -> Option<f64> {
    let mut total = 0.0;
    for task in std::fs::read_dir("/proc/self/task").ok()? {
        let s = std::fs::read_to_string(task.ok()?.path().join("schedstat")).ok()?;
        total += s.split_whitespace().next()?.parse::<f64>().ok()? * 1e-9;
    }
    Some(total)
}

/// Runs the FMA loop; returns something derived from the result so it is not optimised away.
fn fma_loop(isa: Isa, iters: usize, seed: f32) -> usize {
    #[cfg(target_arch = "x86_64")]
    {
        // SAFETY: each arm runs only where its features were detected.
        unsafe {
            match isa {
                Isa::Avx512 if isa.available() => return fma_avx512(iters, seed),
                Isa::Avx2 if isa.available() => return fma_avx2(iters, seed),
                _ => {}
            }
        }
    }
    let mut acc = [seed; 48];
    for _ in 0..iters {
        for a in acc.iter_mut() {
            *a = a.mul_add(0.999_999, 1e-7);
        }
    }
    acc.iter().sum::<f32>().to_bits() as usize
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn fma_avx2(iters: usize, seed: f32) -> usize {
    use std::arch::x86_64::*;
    let (m, a) = (_mm256_set1_ps(0.999_999), _mm256_set1_ps(1e-7));
    let mut acc = [_mm256_set1_ps(seed); 12];
    for _ in 0..iters {
        for x in acc.iter_mut() {
            *x = _mm256_fmadd_ps(*x, m, a);
        }
    }
    let mut out = [0f32; 8];
    let s = acc.iter().fold(_mm256_setzero_ps(), |s, &x| _mm256_add_ps(s, x));
    // SAFETY: out holds 8 floats.
    unsafe { _mm256_storeu_ps(out.as_mut_ptr(), s) };
    out[0].to_bits() as usize
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
unsafe fn fma_avx512(iters: usize, seed: f32) -> usize {
    use std::arch::x86_64::*;
    let (m, a) = (_mm512_set1_ps(0.999_999), _mm512_set1_ps(1e-7));
    let mut acc = [_mm512_set1_ps(seed); 12];
    for _ in 0..iters {
        for x in acc.iter_mut() {
            *x = _mm512_fmadd_ps(*x, m, a);
        }
    }
    let s = acc.iter().fold(_mm512_setzero_ps(), |s, &x| _mm512_add_ps(s, x));
    _mm512_reduce_add_ps(s).to_bits() as usize
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn avx512_needs_every_feature_its_functions_are_compiled_for() {
        let all = Features { avx2: true, fma: true, avx512f: true, avx512vl: true, avx512bf16: false };
        if cfg!(target_arch = "x86_64") {
            assert_eq!(Isa::best(all), Isa::Avx512);
            // AVX-512F without VL (Knights Landing) must not take the AVX-512 path, whose
            // attention and elementwise loops are compiled with avx512vl.
            assert_eq!(Isa::best(Features { avx512vl: false, ..all }), Isa::Avx2);
            assert_eq!(Isa::best(Features { fma: false, ..all }), Isa::Portable);
            assert_eq!(Isa::best(Features { avx2: false, avx512f: false, avx512vl: false, ..all }), Isa::Portable);
        } else {
            assert_eq!(Isa::best(all), Isa::Portable);
        }
        assert_eq!(Isa::best(Features::default()), Isa::Portable);
    }

    #[test]
    fn auto_takes_the_widest_path_unless_a_narrower_one_is_clearly_faster() {
        assert_eq!(choose(&[(Isa::Avx512, 105.0), (Isa::Avx2, 110.0)]), Some(Isa::Avx512));
        assert_eq!(choose(&[(Isa::Avx512, 100.0), (Isa::Avx2, 80.0)]), Some(Isa::Avx512));
        // A CPU whose 512-bit FMAs are slow (one FMA unit, lower clocks) runs AVX2.
        assert_eq!(choose(&[(Isa::Avx512, 60.0), (Isa::Avx2, 100.0)]), Some(Isa::Avx2));
        assert_eq!(choose(&[(Isa::Avx2, 0.0)]), Some(Isa::Avx2));
        assert_eq!(choose(&[]), None);
        // This CPU: the choice is one of the paths it runs, each of them was timed, and the
        // default options take it.
        let c = calibration();
        assert!(c.chosen.available());
        assert_eq!(c.rates.iter().map(|r| r.0).collect::<Vec<_>>(), [Isa::Avx512, Isa::Avx2].into_iter().filter(|i| i.available()).collect::<Vec<_>>());
        assert!(c.rates.iter().all(|r| r.1 > 0.0), "{c:?}");
        if std::env::var_os("D2VIZ_CPU_KERNELS").is_none() {
            assert_eq!(Isa::resolve(None, Precision::F32, &mut Vec::new()), c.chosen);
            let bf16 = Features::detect().avx512bf16 && Isa::Avx512.available();
            assert_eq!(Isa::resolve(None, Precision::Bf16, &mut Vec::new()), if bf16 { Isa::Avx512 } else { c.chosen });
        }
    }

    #[test]
    fn a_forced_isa_is_taken_only_where_it_runs() {
        let mut notes = Vec::new();
        assert_eq!(Isa::resolve(Some(Isa::Portable), Precision::F32, &mut notes), Isa::Portable);
        let best = Isa::best(Features::detect());
        assert_eq!(Isa::resolve(Some(Isa::Avx512), Precision::F32, &mut notes), if Isa::Avx512.available() { Isa::Avx512 } else { best });
        assert_eq!(notes.len(), usize::from(!Isa::Avx512.available()));
    }
}
