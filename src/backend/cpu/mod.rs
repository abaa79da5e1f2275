//! Native CPU backend: our packed GEMM (AVX2+FMA or AVX-512 micro-kernels, f32 or bf16
//! operands) for every linear, attention product and convolution (convolutions as implicit
//! im2col + GEMM, 3×3 ones by Winograd), a fused attention kernel, and plain loops split over
//! threads for the rest; matrixmultiply where neither ISA is present. It is the fast path where
//! the only GPU adapter is a software one, and the reference the GPU backend's op tests compare with.
//!
//! Every op runs on the backend's own rayon pool (`threads`), so `--threads` is honoured and other
//! rayon work in the process does not compete with it.

mod amx;
mod attention;
mod gemm;
mod isa;
mod kernels;
mod math;
mod par;
mod pool;
mod profile;
mod winograd;

use std::sync::Arc;

use rayon::prelude::*;

use crate::backend::shapes::{self, check};
use crate::backend::{Act, Backend, DeviceTensor};
use crate::error::{Error, Result};
use crate::tensor::{HostTensor, HostView};
use gemm::{A, B, Cfg, ConvCols, Epilogue, Mat, PackCache, gemm};
pub use isa::{Bf16, Calibration, Features, Isa, Precision, calibration, process_cpu_seconds};
pub use kernels::GemmKernel;
use par::par_chunks_mut;
use pool::Buf;
pub use profile::OpStats;
use profile::{Profiler, busy};

#[derive(Clone)]
pub struct CpuTensor {
    shape: Vec<usize>,
    data: Arc<Buf>,
    /// The GEMM-packed copies (transposed for a `linear` weight), made the first time this
    /// tensor is a weight operand.
    packed: Arc<PackCache>,
}

impl DeviceTensor for CpuTensor {
    fn shape(&self) -> &[usize] {
        &self.shape
    }
}

impl CpuTensor {
    fn new(shape: Vec<usize>, data: Buf) -> Self {
        debug_assert_eq!(shape.iter().product::<usize>(), data.len());
        Self { shape, data: Arc::new(data), packed: Arc::default() }
    }
}

/// How the CPU backend runs (`Default`: best ISA, every core, f32).
#[derive(Clone, Debug, Default)]
pub struct CpuOptions {
    /// Kernels to use; None: `D2VIZ_CPU_KERNELS` (`avx512|avx2|portable`) if set, else the best
    /// this CPU runs. A path the CPU cannot run falls back to the best with a note.
    pub isa: Option<Isa>,
    /// Worker threads; None: every core.
    pub threads: Option<usize>,
    pub precision: Precision,
    /// With `precision: Bf16` on a CPU without bf16 instructions, run the emulated bf16
    /// arithmetic (slow; the tests' way to check bf16 accuracy anywhere) instead of f32.
    pub emulate_bf16: bool,
    /// With `precision: Bf16`: the AMX tile arithmetic, on the tiles where the CPU has AMX, else
    /// its exact emulation (slow; the tests' way to check AMX accuracy anywhere). Without it AMX
    /// is taken wherever the CPU has it.
    pub emulate_amx: bool,
}

pub struct CpuBackend {
    isa: Isa,
    bf16: Option<Bf16>,
    threads: usize,
    pool: rayon::ThreadPool,
    /// What was asked for but is not available here, one line each.
    notes: Vec<String>,
    profiler: Profiler,
}

impl Default for CpuBackend {
    fn default() -> Self {
        Self::new()
    }
}

impl CpuBackend {
    /// The best kernels on every core, in f32 (or as `D2VIZ_CPU_KERNELS` says).
    pub fn new() -> Self {
        Self::with_options(&CpuOptions::default()).expect("a rayon pool of the default size")
    }

    pub fn with_options(opts: &CpuOptions) -> Result<Self> {
        let mut notes = Vec::new();
        let isa = Isa::resolve(opts.isa, opts.precision, &mut notes);
        let bf16 = match opts.precision {
            Precision::F32 => None,
            Precision::Bf16 => Bf16::resolve(isa, opts.emulate_bf16, opts.emulate_amx, &mut notes),
        };
        let threads = match opts.threads {
            Some(0) => return Err(Error::invalid("cpu backend: --threads must be at least 1")),
            Some(n) => n,
            None => std::thread::available_parallelism().map_or(1, |n| n.get()),
        };
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .thread_name(|i| format!("d2viz-cpu-{i}"))
            .build()
            .map_err(|e| Error::invalid(format!("cpu backend: cannot start {threads} threads: {e}")))?;
        Ok(Self { isa, bf16, threads, pool, notes, profiler: Profiler::default() })
    }

    pub fn isa(&self) -> Isa {
        self.isa
    }

    pub fn threads(&self) -> usize {
        self.threads
    }

    /// The precision the GEMMs actually run in.
    pub fn precision(&self) -> Precision {
        if self.bf16.is_some() { Precision::Bf16 } else { Precision::F32 }
    }

    /// The bf16 path in use, if any.
    pub fn bf16(&self) -> Option<Bf16> {
        self.bf16
    }

    /// Options that could not be honoured on this CPU, one line each.
    pub fn notes(&self) -> &[String] {
        &self.notes
    }

    /// The micro-kernels every GEMM, convolution and fused attention of this backend runs.
    pub fn kernel(&self) -> GemmKernel {
        match (self.isa, self.bf16) {
            (_, None) => self.f32_kernel(),
            (_, Some(Bf16::Hardware)) => GemmKernel::Bf16Avx512,
            (_, Some(Bf16::Emulated)) => GemmKernel::Bf16Emulated,
            (_, Some(Bf16::Amx)) => GemmKernel::Bf16Amx,
            (_, Some(Bf16::AmxEmulated)) => GemmKernel::Bf16AmxEmulated,
        }
    }

    /// The arithmetic op `op` of the profile runs in here, and for an f32 op of a bf16 run why.
    pub fn op_precision(&self, op: &str) -> &'static str {
        if self.bf16.is_none() {
            return "f32";
        }
        match op {
            "linear" | "conv" | "conv_transpose" => "bf16",
            "attention" if matches!(self.bf16, Some(Bf16::Amx | Bf16::AmxEmulated)) => "bf16 QKᵀ, PV (two GEMMs); f32 softmax",
            "attention" => "bf16 QKᵀ, PV; f32 softmax",
            "layer_norm" => "f32: statistics, no product",
            "conv f32" | "conv3x3 winograd" => "f32: the heads' output convs (nothing after them averages their rounding)",
            _ => "f32: no product, memory-bound",
        }
    }

    /// The f32 kernels of this ISA (whatever the precision).
    fn f32_kernel(&self) -> GemmKernel {
        match self.isa {
            Isa::Portable => GemmKernel::Portable,
            Isa::Avx2 => GemmKernel::F32Avx2,
            Isa::Avx512 => GemmKernel::F32Avx512,
        }
    }

    fn cfg(&self) -> Cfg {
        Cfg { kernel: self.kernel(), threads: self.threads }
    }

    /// Runs `f` on this backend's thread pool (the engine runs a whole forward pass in it, so
    /// ops do not hop threads).
    pub fn install<R: Send>(&self, f: impl FnOnce() -> R + Send) -> R {
        self.pool.install(f)
    }

    /// Per-op profiling (`bench`): on clears what was recorded; each `sync` closes a stage.
    pub fn set_profiling(&self, on: bool) {
        self.profiler.set_enabled(on);
    }

    /// The stages profiled since the last call (one per `sync`), each a list of op totals.
    pub fn take_profile(&self) -> Vec<Vec<OpStats>> {
        self.profiler.take()
    }

    /// Measured f32 FMA peak of this backend's threads with the best ISA of the CPU, GFLOP/s.
    pub fn measured_peak_gflops(&self) -> (Isa, f64) {
        let best = Isa::best(Features::detect());
        (best, isa::measured_peak_gflops(best, self.threads, &self.pool))
    }

    /// `conv2d` with bf16 operands or f32 ones (`bf16` only where the backend runs bf16).
    #[allow(clippy::too_many_arguments)]
    fn conv2d_in(
        &self,
        bf16: bool,
        x: &CpuTensor,
        w: &CpuTensor,
        b: Option<&CpuTensor>,
        stride: usize,
        pad: usize,
        relu_input: bool,
        residual: Option<&CpuTensor>,
    ) -> Result<CpuTensor> {
        let shapes::Conv { ci, h, w: wd, co, kh, kw, ho, wo, .. } =
            shapes::conv2d(&x.shape, &w.shape, b.map(|b| &b.shape[..]), stride, pad, residual.map(|r| &r.shape[..]))?;
        let isa = self.isa;
        let cfg = if bf16 { self.cfg() } else { Cfg { kernel: self.f32_kernel(), ..self.cfg() } };
        let flops = 2.0 * (co * ci * kh * kw * ho * wo) as f64;
        // Winograd only in f32: its transforms amplify operand rounding (with bf16 U and V the
        // head-1 confidence of fixture_T_A was 1.66× as far off as upstream's whole autocast run).
        // With bf16 operands the 3×3 convolutions are direct GEMMs instead, like autocast's: f32
        // F(4×4, 3×3) would take 2.25 products per output against their 9 at twice the rate, but in
        // the residual units and `layerK_rn` it put fixture_T_A's confidence at up to 1.10×
        // autocast's error.
        let wcfg = Cfg { kernel: self.f32_kernel(), ..cfg };
        if !bf16 && kh == 3 && kw == 3 && stride == 1 && pad == 1 && let Some(wts) = w.packed.winograd(wcfg.kernel, co, ci, &w.data) {
            return Ok(self.op("conv3x3 winograd", flops, || {
                let mut out = Buf::dirty(co * ho * wo);
                winograd::conv3x3(wcfg, isa, &x.data, h, wd, wts, relu_input, b.map(|b| &b.data[..]), residual.map(|r| &r.data[..]), &mut out);
                CpuTensor::new(vec![co, ho, wo], out)
            }));
        }
        Ok(self.op(if bf16 || self.bf16.is_none() { "conv" } else { "conv f32" }, flops, || {
            let mut out = Buf::dirty(co * ho * wo);
            let kk = ci * kh * kw;
            let b_op = if kh == 1 && kw == 1 && stride == 1 && pad == 0 && !relu_input {
                B::Mat(Mat { data: &x.data, row_stride: h * wd, col_stride: 1 })
            } else {
                B::Conv(ConvCols { x: &x.data, h, w: wd, kh, kw, stride, pad, wo, relu: relu_input })
            };
            let wm = Mat { data: &w.data, row_stride: kk, col_stride: 1 };
            let a_op = match w.packed.a(cfg.kernel, co, kk, wm) {
                Some(p) => A::Packed(p),
                None => A::Mat(wm),
            };
            let ep = Epilogue { row_bias: b.map(|b| &b.data[..]), residual: residual.map(|r| &r.data[..]), ..Default::default() };
            gemm(cfg, co, kk, ho * wo, a_op, b_op, &mut out, ho * wo, false, ep);
            CpuTensor::new(vec![co, ho, wo], out)
        }))
    }

    /// Runs op `f` on the pool, timed under `name` with `flops` when profiling.
    fn op<R: Send>(&self, name: &'static str, flops: f64, f: impl FnOnce() -> R + Send) -> R {
        let t = self.profiler.op();
        let r = self.pool.install(f);
        self.profiler.done(t, name, flops);
        r
    }
}

impl Backend for CpuBackend {
    type Tensor = CpuTensor;

    fn description(&self) -> String {
        let precision = match self.bf16 {
            None => "f32",
            Some(Bf16::Hardware) => "bf16",
            Some(Bf16::Emulated) => "bf16 emulated",
            Some(Bf16::Amx) => "bf16 amx",
            Some(Bf16::AmxEmulated) => "bf16 amx emulated",
        };
        format!("cpu ({}, {precision}, {} threads)", self.isa.name(), self.threads)
    }

    fn upload(&self, t: HostView<'_>) -> Result<CpuTensor> {
        check(t.shape.iter().product::<usize>() == t.data.len(), || format!("upload: shape {:?} vs {} values", t.shape, t.data.len()))?;
        Ok(CpuTensor::new(t.shape.to_vec(), Buf::from_vec(t.data.to_vec())))
    }

    fn download(&self, t: &CpuTensor) -> Result<HostTensor> {
        Ok(HostTensor { shape: t.shape.clone(), data: t.data.to_vec() })
    }

    fn sync(&self) -> Result<()> {
        self.profiler.cut();
        Ok(())
    }

    fn linear(&self, x: &CpuTensor, w: &CpuTensor, b: Option<&CpuTensor>, act: Act, residual: Option<&CpuTensor>) -> Result<CpuTensor> {
        let (n, k, m) = shapes::linear(&x.shape, &w.shape, b.map(|b| &b.shape[..]), residual.map(|r| &r.shape[..]))?;
        let cfg = self.cfg();
        Ok(self.op("linear", 2.0 * (n * k * m) as f64, || {
            let mut out = Buf::dirty(n * m);
            let wt = Mat { data: &w.data, row_stride: 1, col_stride: k };
            let b_op = match w.packed.b(cfg.kernel, k, m, wt) {
                Some(p) => B::Packed(p),
                None => B::Mat(wt),
            };
            let ep = Epilogue { col_bias: b.map(|b| &b.data[..]), act, residual: residual.map(|r| &r.data[..]), ..Default::default() };
            gemm(cfg, n, k, m, A::Mat(Mat { data: &x.data, row_stride: k, col_stride: 1 }), b_op, &mut out, m, false, ep);
            CpuTensor::new(vec![n, m], out)
        }))
    }

    fn layer_norm(&self, x: &CpuTensor, w: &CpuTensor, b: &CpuTensor, eps: f32) -> Result<CpuTensor> {
        let (_, c) = shapes::layer_norm(&x.shape, &w.shape, &b.shape)?;
        let (isa, threads) = (self.isa, self.threads);
        Ok(self.op("layer_norm", 0.0, || {
            let mut out = Buf::dirty(x.data.len());
            par_chunks_mut(&mut out, c, threads, |row0, chunk| {
                let src = &x.data[row0 * c..row0 * c + chunk.len()];
                for (dst, row) in chunk.chunks_mut(c).zip(src.chunks(c)) {
                    math::layer_norm_row(isa, row, dst, &w.data, &b.data, eps);
                }
            });
            CpuTensor::new(x.shape.clone(), out)
        }))
    }

    fn rope2d(&self, x: &CpuTensor, heads: usize, grid_w: usize, table: &CpuTensor) -> Result<CpuTensor> {
        let (_, c, half) = shapes::rope2d(&x.shape, heads, grid_w, &table.shape)?;
        let d = c / heads;
        let (isa, threads) = (self.isa, self.threads);
        Ok(self.op("rope2d", 0.0, || {
            let mut out = Buf::dirty(x.data.len());
            par_chunks_mut(&mut out, c, threads, |tok0, chunk| {
                chunk.copy_from_slice(&x.data[tok0 * c..tok0 * c + chunk.len()]);
                for (t, row) in chunk.chunks_mut(c).enumerate() {
                    let tok = tok0 + t;
                    // (y, x): the first half of a head rotates with y.
                    let (y, xx) = (tok / grid_w, tok % grid_w);
                    math::rope_row(isa, row, d, &table.data[y * half..(y + 1) * half], &table.data[xx * half..(xx + 1) * half]);
                }
            });
            CpuTensor::new(x.shape.clone(), out)
        }))
    }

    fn attention(&self, q: &CpuTensor, k: &CpuTensor, v: &CpuTensor, heads: usize) -> Result<CpuTensor> {
        let (nq, nk, c) = shapes::attention(&q.shape, &k.shape, &v.shape, heads)?;
        let d = c / heads;
        let scale = (d as f32).powf(-0.5);
        let (cfg, isa) = (self.cfg(), self.isa);
        Ok(self.op("attention", 4.0 * (nq * nk * c) as f64, || {
            // Heads in parallel on one thread each (the products are too small to split): the
            // fused kernel, else two GEMMs per block of queries so a block's scores stay in L2.
            const QUERY_BLOCK: usize = 144;
            let per_head: Vec<Buf> = (0..heads)
                .into_par_iter()
                .map(|h| {
                    busy(|| {
                        let qh = Mat { data: &q.data[h * d..], row_stride: c, col_stride: 1 };
                        let kh = Mat { data: &k.data[h * d..], row_stride: c, col_stride: 1 };
                        let vh = Mat { data: &v.data[h * d..], row_stride: c, col_stride: 1 };
                        let mut o = Buf::dirty(nq * d);
                        if attention::attention_head(cfg.kernel, nq, nk, d, qh, kh, vh, scale, &mut o, d) {
                            return o;
                        }
                        let kt = Mat { data: &k.data[h * d..], row_stride: 1, col_stride: c };
                        let mut scores = Buf::dirty(QUERY_BLOCK.min(nq) * nk);
                        for q0 in (0..nq).step_by(QUERY_BLOCK) {
                            let qb = QUERY_BLOCK.min(nq - q0);
                            let s = &mut scores[..qb * nk];
                            let qm = Mat { data: &q.data[q0 * c + h * d..], row_stride: c, col_stride: 1 };
                            gemm(cfg.serial(), qb, d, nk, A::Mat(qm), B::Mat(kt), s, nk, false, Epilogue::default());
                            for row in s.chunks_mut(nk) {
                                math::softmax_scaled(isa, row, scale);
                            }
                            let sm = Mat { data: s, row_stride: nk, col_stride: 1 };
                            gemm(cfg.serial(), qb, nk, d, A::Mat(sm), B::Mat(vh), &mut o[q0 * d..(q0 + qb) * d], d, false, Epilogue::default());
                        }
                        o
                    })
                })
                .collect();
            let mut out = Buf::dirty(nq * c);
            for (h, o) in per_head.iter().enumerate() {
                for (dst, src) in out.chunks_mut(c).zip(o.chunks(d)) {
                    dst[h * d..(h + 1) * d].copy_from_slice(src);
                }
            }
            CpuTensor::new(vec![nq, c], out)
        }))
    }

    fn add(&self, a: &CpuTensor, b: &CpuTensor) -> Result<CpuTensor> {
        shapes::same("add", &a.shape, &b.shape)?;
        let threads = self.threads;
        Ok(self.op("elementwise", 0.0, || {
            let mut out = Buf::dirty(a.data.len());
            par_chunks_mut(&mut out, 1, threads, |i0, chunk| {
                for ((o, x), y) in chunk.iter_mut().zip(&a.data[i0..]).zip(&b.data[i0..]) {
                    *o = x + y;
                }
            });
            CpuTensor::new(a.shape.clone(), out)
        }))
    }

    fn relu(&self, x: &CpuTensor) -> Result<CpuTensor> {
        let threads = self.threads;
        Ok(self.op("elementwise", 0.0, || {
            let mut out = Buf::dirty(x.data.len());
            par_chunks_mut(&mut out, 1, threads, |i0, chunk| {
                for (o, v) in chunk.iter_mut().zip(&x.data[i0..]) {
                    *o = v.max(0.0);
                }
            });
            CpuTensor::new(x.shape.clone(), out)
        }))
    }

    fn patchify(&self, img: &CpuTensor, p: usize) -> Result<CpuTensor> {
        let (c, h, w) = shapes::patchify(&img.shape, p)?;
        let (hp, wp) = (h / p, w / p);
        let row = c * p * p;
        let mut out = Buf::dirty(hp * wp * row);
        for (t, dst) in out.chunks_mut(row).enumerate() {
            let (r, q) = (t / wp, t % wp);
            for ch in 0..c {
                for i in 0..p {
                    let src = ch * h * w + (r * p + i) * w + q * p;
                    dst[(ch * p + i) * p..(ch * p + i + 1) * p].copy_from_slice(&img.data[src..src + p]);
                }
            }
        }
        Ok(CpuTensor::new(vec![hp * wp, row], out))
    }

    fn unpatchify(&self, x: &CpuTensor, grid: (usize, usize), p: usize) -> Result<CpuTensor> {
        let co = shapes::unpatchify(&x.shape, grid, p)?;
        let (hp, wp) = grid;
        let (n, row) = (hp * wp, co * p * p);
        let (h, w) = (hp * p, wp * p);
        let mut out = Buf::dirty(co * h * w);
        for t in 0..n {
            let (r, q) = (t / wp, t % wp);
            for c in 0..co {
                for i in 0..p {
                    let src = t * row + (c * p + i) * p;
                    let dst = c * h * w + (r * p + i) * w + q * p;
                    out[dst..dst + p].copy_from_slice(&x.data[src..src + p]);
                }
            }
        }
        Ok(CpuTensor::new(vec![co, h, w], out))
    }

    fn tokens_to_map(&self, x: &CpuTensor, grid: (usize, usize)) -> Result<CpuTensor> {
        let (n, c) = shapes::tokens_to_map(&x.shape, grid)?;
        let mut out = Buf::dirty(c * n);
        for t in 0..n {
            for ch in 0..c {
                out[ch * n + t] = x.data[t * c + ch];
            }
        }
        Ok(CpuTensor::new(vec![c, grid.0, grid.1], out))
    }

    fn conv2d(
        &self,
        x: &CpuTensor,
        w: &CpuTensor,
        b: Option<&CpuTensor>,
        stride: usize,
        pad: usize,
        relu_input: bool,
        residual: Option<&CpuTensor>,
    ) -> Result<CpuTensor> {
        self.conv2d_in(self.bf16.is_some(), x, w, b, stride, pad, relu_input, residual)
    }

    fn conv2d_f32(
        &self,
        x: &CpuTensor,
        w: &CpuTensor,
        b: Option<&CpuTensor>,
        stride: usize,
        pad: usize,
        relu_input: bool,
        residual: Option<&CpuTensor>,
    ) -> Result<CpuTensor> {
        self.conv2d_in(false, x, w, b, stride, pad, relu_input, residual)
    }

    fn conv_transpose2d(&self, x: &CpuTensor, w: &CpuTensor, b: Option<&CpuTensor>, k: usize) -> Result<CpuTensor> {
        let (ci, h, wd, co) = shapes::conv_transpose2d(&x.shape, &w.shape, b.map(|b| &b.shape[..]), k)?;
        let rows = co * k * k;
        let hw = h * wd;
        let (cfg, threads) = (self.cfg(), self.threads);
        Ok(self.op("conv_transpose", 2.0 * (rows * ci * hw) as f64, || {
            // y[(o, a, b), (i, j)] = Σ_c w[c, (o, a, b)] · x[c, (i, j)], then scattered to (k·i + a, k·j + b).
            let mut y = Buf::dirty(rows * hw);
            let wm = Mat { data: &w.data, row_stride: 1, col_stride: rows };
            let a_op = match w.packed.a(cfg.kernel, rows, ci, wm) {
                Some(p) => A::Packed(p),
                None => A::Mat(wm),
            };
            gemm(cfg, rows, ci, hw, a_op, B::Mat(Mat { data: &x.data, row_stride: hw, col_stride: 1 }), &mut y, hw, false, Epilogue::default());
            let (ho, wo) = (h * k, wd * k);
            let mut out = Buf::dirty(co * ho * wo);
            par_chunks_mut(&mut out, ho * wo, threads, |o0, chunk| {
                for (oo, plane) in chunk.chunks_mut(ho * wo).enumerate() {
                    let o = o0 + oo;
                    let bias = b.map_or(0.0, |b| b.data[o]);
                    for a in 0..k {
                        for bb in 0..k {
                            let src = &y[((o * k + a) * k + bb) * hw..((o * k + a) * k + bb + 1) * hw];
                            for i in 0..h {
                                for j in 0..wd {
                                    plane[(k * i + a) * wo + k * j + bb] = src[i * wd + j] + bias;
                                }
                            }
                        }
                    }
                }
            });
            CpuTensor::new(vec![co, ho, wo], out)
        }))
    }

    fn upsample2x(&self, x: &CpuTensor) -> Result<CpuTensor> {
        let [c, h, w] = shapes::dims(&x.shape, "upsample2x input")?;
        let (ho, wo) = (2 * h, 2 * w);
        let taps = |n_in: usize, n_out: usize| -> Vec<(usize, usize, f32, f32)> {
            // align_corners=True: src = dst · (in-1)/(out-1), in f32 as torch computes it.
            let scale = if n_out > 1 { (n_in as f32 - 1.0) / (n_out as f32 - 1.0) } else { 0.0 };
            (0..n_out)
                .map(|d| {
                    let src = scale * d as f32;
                    let i0 = (src as usize).min(n_in - 1);
                    let i1 = if i0 < n_in - 1 { i0 + 1 } else { i0 };
                    let l1 = src - i0 as f32;
                    (i0, i1, 1.0 - l1, l1)
                })
                .collect()
        };
        let ty = taps(h, ho);
        let tx = taps(w, wo);
        let threads = self.threads;
        Ok(self.op("upsample", 0.0, || {
        let mut out = Buf::dirty(c * ho * wo);
        par_chunks_mut(&mut out, ho * wo, threads, |c0, chunk| {
            for (cc, plane) in chunk.chunks_mut(ho * wo).enumerate() {
                let src = &x.data[(c0 + cc) * h * w..(c0 + cc + 1) * h * w];
                for (oy, &(y0, y1, ly0, ly1)) in ty.iter().enumerate() {
                    for (ox, &(x0, x1, lx0, lx1)) in tx.iter().enumerate() {
                        plane[oy * wo + ox] = ly0 * (lx0 * src[y0 * w + x0] + lx1 * src[y0 * w + x1])
                            + ly1 * (lx0 * src[y1 * w + x0] + lx1 * src[y1 * w + x1]);
                    }
                }
            }
        });
        CpuTensor::new(vec![c, ho, wo], out)
        }))
    }

    fn crop(&self, x: &CpuTensor, hc: usize, wc: usize) -> Result<CpuTensor> {
        let (c, h, w) = shapes::crop(&x.shape, hc, wc)?;
        let mut out = Vec::with_capacity(c * hc * wc);
        for ch in 0..c {
            for y in 0..hc {
                let s = ch * h * w + y * w;
                out.extend_from_slice(&x.data[s..s + wc]);
            }
        }
        Ok(CpuTensor::new(vec![c, hc, wc], Buf::from_vec(out)))
    }
    fn concat_rows(&self, parts: &[&CpuTensor]) -> Result<CpuTensor> {
        let (rows, c) = shapes::concat_rows(parts.iter().map(|p| &p.shape[..]))?;
        let mut out = Buf::dirty(rows * c);
        let mut at = 0;
        for p in parts {
            out[at..at + p.data.len()].copy_from_slice(&p.data);
            at += p.data.len();
        }
        Ok(CpuTensor::new(vec![rows, c], out))
    }

    fn split_rows(&self, x: &CpuTensor, sizes: &[usize]) -> Result<Vec<CpuTensor>> {
        let (_, c) = shapes::split_rows(&x.shape, sizes)?;
        let mut start = 0;
        Ok(sizes
            .iter()
            .map(|&r| {
                let mut out = Buf::dirty(r * c);
                out.copy_from_slice(&x.data[start * c..(start + r) * c]);
                start += r;
                CpuTensor::new(vec![r, c], out)
            })
            .collect())
    }

}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// The f32 packed kernels this CPU runs, with their ISA.
    pub fn packed_kernels() -> Vec<(GemmKernel, Isa)> {
        [(GemmKernel::F32Avx2, Isa::Avx2), (GemmKernel::F32Avx512, Isa::Avx512)].into_iter().filter(|(_, i)| i.available()).collect()
    }

    /// Every kernel this CPU runs, the portable and emulated ones included.
    pub fn all_kernels() -> Vec<GemmKernel> {
        let mut v = vec![GemmKernel::Portable];
        v.extend(packed_kernels().into_iter().map(|(k, _)| k));
        v.extend([GemmKernel::Bf16Emulated, GemmKernel::Bf16AmxEmulated]);
        v.extend([GemmKernel::Bf16Avx512, GemmKernel::Bf16Amx].into_iter().filter(|k| k.available()));
        v
    }
}
