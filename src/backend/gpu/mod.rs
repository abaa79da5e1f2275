//! wgpu compute backend: our WGSL kernels from `shaders/nn/`, one Rust module per kernel family.
//!
//! A tensor is an `Arc` of a pooled storage buffer plus its shape; its buffer returns to the
//! pool when the last clone drops. Ops only record dispatches ([`context`]); work is submitted
//! in batches, and `sync`/`download` wait for it. Each op validates its shapes like the CPU
//! backend (the reference for every op's semantics) and every buffer against the adapter's
//! limits, returning `Error::Invalid`/`Error::Gpu` instead of panicking.
//!
//! Kernel shapes follow the adapter ([`KernelStyle`]): register-blocked kernels that read global
//! memory directly on CPU adapters (lavapipe), shared-memory tiles on real GPUs. The register
//! kernels read the second matmul operand along its columns, so a linear weight `[M, K]` gets a
//! `[K, M]` copy on first use (cached with the tensor: weights take twice the memory there).
//!
//! Shaders are compiled without naga's per-access bounds checks (5× faster on lavapipe); instead
//! every kernel clamps or guards its indices and the host checks each operand's extent against
//! its buffer before recording (`context::check_extent`).
//!
//! Limits: one tensor must fit one storage binding (128 MiB on lavapipe: the 512×384 DPT head's
//! largest map is 100 MB); a larger one is an `Error::Gpu` naming the sizes. Attention scores
//! are split into head groups and query ranges that fit.

mod attention;
mod context;
mod conv;
mod device;
mod elementwise;
mod layout;
mod matmul;
mod norm;
mod pool;
mod rope;
mod upsample;

use std::sync::{Arc, Mutex};

use crate::backend::{Act, Backend, DeviceTensor};
use crate::error::{Error, Result};
use crate::tensor::{HostTensor, HostView, checked_numel};
use context::{Context, Storage};
pub use device::{GpuOptions, KernelStyle};
use matmul::{Bias, Matmul, Operand};

#[derive(Clone)]
pub struct GpuTensor {
    shape: Vec<usize>,
    data: Storage,
    /// `[K, M]` copy of a `[M, K]` linear weight, made on first use by the register kernels
    /// (they read B along its columns) and shared by every clone.
    transposed: Arc<Mutex<Option<Storage>>>,
}

impl DeviceTensor for GpuTensor {
    fn shape(&self) -> &[usize] {
        &self.shape
    }
}

impl std::fmt::Debug for GpuTensor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "GpuTensor{:?}", self.shape)
    }
}

impl GpuTensor {
    fn new(shape: Vec<usize>, data: Storage) -> Self {
        Self { shape, data, transposed: Arc::default() }
    }

    fn dims<const N: usize>(&self, what: &str) -> Result<[usize; N]> {
        self.shape
            .as_slice()
            .try_into()
            .map_err(|_| Error::invalid(format!("{what}: expected a {N}-d tensor, got shape {:?}", self.shape)))
    }
}

pub struct GpuBackend {
    ctx: Context,
}

fn check(cond: bool, msg: impl FnOnce() -> String) -> Result<()> {
    if cond { Ok(()) } else { Err(Error::invalid(msg())) }
}

/// Shader indices are u32.
fn u32_of(v: usize) -> Result<u32> {
    u32::try_from(v).map_err(|_| Error::Gpu(format!("index {v} does not fit the shaders' 32-bit indices")))
}

impl GpuBackend {
    /// The best adapter: hardware first; a software one (lavapipe) only with `allow_software`.
    pub fn new(allow_software: bool) -> Result<Self> {
        Self::with_options(GpuOptions { allow_software, kernels: None })
    }

    pub fn with_options(opts: GpuOptions) -> Result<Self> {
        Ok(Self { ctx: Context::new(device::Gpu::new(opts)?)? })
    }

    pub fn adapter_info(&self) -> &wgpu::AdapterInfo {
        &self.ctx.gpu.info
    }

    pub fn is_hardware(&self) -> bool {
        !device::is_software(&self.ctx.gpu.info)
    }

    pub fn kernel_style(&self) -> KernelStyle {
        self.ctx.style()
    }

    /// The most f32 values one tensor can hold on this adapter (its largest storage binding).
    pub fn max_tensor_len(&self) -> usize {
        self.ctx.max_binding_values()
    }

    /// The weight operand of `linear`: `w` itself (k-contiguous) for the tiled kernels, its cached
    /// `[K, M]` transpose for the register kernels.
    fn weight_operand(&self, w: &GpuTensor, m: usize, k: usize) -> Result<Storage> {
        if self.ctx.style() == KernelStyle::Tiled {
            return Ok(w.data.clone());
        }
        let mut cache = w.transposed.lock().map_err(|_| Error::Gpu("weight cache poisoned by an earlier panic".into()))?;
        if let Some(t) = cache.as_ref() {
            return Ok(t.clone());
        }
        let t = self.ctx.alloc("transposed linear weight", m * k)?;
        layout::transpose_k(&self.ctx, &w.data, &t, 1, k, m, k, 0, 0)?;
        *cache = Some(t.clone());
        Ok(t)
    }

    fn alloc(&self, what: &str, shape: Vec<usize>) -> Result<GpuTensor> {
        let len = checked_numel(&shape)?;
        Ok(GpuTensor::new(shape, self.ctx.alloc(what, len)?))
    }
}

impl Backend for GpuBackend {
    type Tensor = GpuTensor;

    fn description(&self) -> String {
        format!("gpu: {}", device::describe(&self.ctx.gpu.info))
    }

    fn upload(&self, t: HostView<'_>) -> Result<GpuTensor> {
        check(checked_numel(t.shape)? == t.data.len(), || format!("upload: shape {:?} vs {} values", t.shape, t.data.len()))?;
        Ok(GpuTensor::new(t.shape.to_vec(), self.ctx.upload(t.data)?))
    }

    fn download(&self, t: &GpuTensor) -> Result<HostTensor> {
        Ok(HostTensor { shape: t.shape.clone(), data: self.ctx.read(&t.data)? })
    }

    fn sync(&self) -> Result<()> {
        self.ctx.sync()
    }

    fn linear(&self, x: &GpuTensor, w: &GpuTensor, b: Option<&GpuTensor>, act: Act, residual: Option<&GpuTensor>) -> Result<GpuTensor> {
        let [n, k] = x.dims("linear input")?;
        let [m, k2] = w.dims("linear weight")?;
        check(k == k2, || format!("linear: input width {k} vs weight {:?}", w.shape))?;
        if let Some(b) = b {
            check(b.shape == [m], || format!("linear: bias {:?} for {m} outputs", b.shape))?;
        }
        if let Some(r) = residual {
            check(r.shape == [n, m], || format!("linear: residual {:?} for output [{n}, {m}]", r.shape))?;
        }
        let out = self.alloc("linear output", vec![n, m])?;
        let wk = self.weight_operand(w, m, k)?;
        let b_op = if Arc::ptr_eq(&wk, &w.data) { Operand::cols(&wk, 0, k) } else { Operand::rows(&wk, 0, m) };
        matmul::run(
            &self.ctx,
            &Matmul {
                m: n,
                n: m,
                k,
                batch: 1,
                a: Operand::rows(&x.data, 0, k),
                b: b_op,
                alpha: 1.0,
                bias: b.map_or(Bias::None, |b| Bias::PerCol(&b.data, 1)),
                act,
                residual: residual.map(|r| &r.data),
                out: &out.data,
                c_off: 0,
                c_ms: m,
                c_bs: 0,
            },
        )?;
        Ok(out)
    }

    fn layer_norm(&self, x: &GpuTensor, w: &GpuTensor, b: &GpuTensor, eps: f32) -> Result<GpuTensor> {
        let [n, c] = x.dims("layer_norm input")?;
        check(w.shape == [c] && b.shape == [c], || format!("layer_norm: affine {:?}/{:?} for width {c}", w.shape, b.shape))?;
        let out = self.alloc("layer_norm output", vec![n, c])?;
        norm::layer_norm(&self.ctx, &x.data, &w.data, &b.data, &out.data, n, c, eps)?;
        Ok(out)
    }

    fn rope2d(&self, x: &GpuTensor, heads: usize, grid_w: usize, table: &GpuTensor) -> Result<GpuTensor> {
        let [n, c] = x.dims("rope2d input")?;
        let [p, half] = table.dims("rope2d table")?;
        check(heads > 0 && c % heads == 0 && (c / heads) == 2 * half && half % 2 == 0, || {
            format!("rope2d: width {c}, {heads} heads and table {:?} disagree", table.shape)
        })?;
        check(grid_w > 0 && n.div_ceil(grid_w).max(grid_w) <= p, || format!("rope2d: grid of width {grid_w} for {n} tokens exceeds the table ({p} positions)"))?;
        let out = self.alloc("rope2d output", vec![n, c])?;
        rope::rope2d(&self.ctx, &x.data, &table.data, &out.data, n, c, heads, grid_w)?;
        Ok(out)
    }

    fn attention(&self, q: &GpuTensor, k: &GpuTensor, v: &GpuTensor, heads: usize) -> Result<GpuTensor> {
        let [nq, c] = q.dims("attention q")?;
        let [nk, ck] = k.dims("attention k")?;
        check(ck == c && v.shape == [nk, c] && heads > 0 && c % heads == 0, || {
            format!("attention: q {:?}, k {:?}, v {:?}, {heads} heads", q.shape, k.shape, v.shape)
        })?;
        let out = self.alloc("attention output", vec![nq, c])?;
        attention::attention(&self.ctx, &q.data, &k.data, &v.data, &out.data, nq, nk, c, heads)?;
        Ok(out)
    }

    fn add(&self, a: &GpuTensor, b: &GpuTensor) -> Result<GpuTensor> {
        check(a.shape == b.shape, || format!("add: shapes {:?} and {:?}", a.shape, b.shape))?;
        let out = self.alloc("add output", a.shape.clone())?;
        elementwise::add(&self.ctx, &a.data, &b.data, &out.data)?;
        Ok(out)
    }

    fn relu(&self, x: &GpuTensor) -> Result<GpuTensor> {
        let out = self.alloc("relu output", x.shape.clone())?;
        elementwise::relu(&self.ctx, &x.data, &out.data)?;
        Ok(out)
    }

    fn patchify(&self, img: &GpuTensor, p: usize) -> Result<GpuTensor> {
        let [c, h, w] = img.dims("patchify input")?;
        check(p > 0 && h % p == 0 && w % p == 0, || format!("patchify: {w}×{h} is not a multiple of {p}"))?;
        let out = self.alloc("patchify output", vec![(h / p) * (w / p), c * p * p])?;
        layout::patchify(&self.ctx, &img.data, &out.data, c, h, w, p)?;
        Ok(out)
    }

    fn unpatchify(&self, x: &GpuTensor, grid: (usize, usize), p: usize) -> Result<GpuTensor> {
        let [n, row] = x.dims("unpatchify input")?;
        let (hp, wp) = grid;
        check(n == hp * wp && p > 0 && row % (p * p) == 0, || format!("unpatchify: {:?} on a {hp}×{wp} grid, patch {p}", x.shape))?;
        let co = row / (p * p);
        let out = self.alloc("unpatchify output", vec![co, hp * p, wp * p])?;
        layout::unpatchify(&self.ctx, &x.data, &out.data, co, grid, p)?;
        Ok(out)
    }

    fn tokens_to_map(&self, x: &GpuTensor, grid: (usize, usize)) -> Result<GpuTensor> {
        let [n, c] = x.dims("tokens_to_map input")?;
        check(n == grid.0 * grid.1, || format!("tokens_to_map: {n} tokens on a {}×{} grid", grid.0, grid.1))?;
        let out = self.alloc("tokens_to_map output", vec![c, grid.0, grid.1])?;
        layout::tokens_to_map(&self.ctx, &x.data, &out.data, n, c)?;
        Ok(out)
    }

    fn conv2d(
        &self,
        x: &GpuTensor,
        w: &GpuTensor,
        b: Option<&GpuTensor>,
        stride: usize,
        pad: usize,
        relu_input: bool,
        residual: Option<&GpuTensor>,
    ) -> Result<GpuTensor> {
        let [ci, h, wd] = x.dims("conv2d input")?;
        let [co, ci2, kh, kw] = w.dims("conv2d weight")?;
        check(ci == ci2 && stride > 0, || format!("conv2d: input {:?} vs weight {:?}", x.shape, w.shape))?;
        check(h + 2 * pad >= kh && wd + 2 * pad >= kw, || format!("conv2d: {wd}×{h} input is smaller than the {kw}×{kh} kernel"))?;
        let ho = (h + 2 * pad - kh) / stride + 1;
        let wo = (wd + 2 * pad - kw) / stride + 1;
        if let Some(b) = b {
            check(b.shape == [co], || format!("conv2d: bias {:?} for {co} outputs", b.shape))?;
        }
        if let Some(r) = residual {
            check(r.shape == [co, ho, wo], || format!("conv2d: residual {:?} for output [{co}, {ho}, {wo}]", r.shape))?;
        }
        let out = self.alloc("conv2d output", vec![co, ho, wo])?;
        let geom = conv::Conv { ci, h, w: wd, co, kh, kw, stride, pad, ho, wo, relu_input };
        conv::conv2d(&self.ctx, &geom, &x.data, &w.data, b.map(|b| &b.data), residual.map(|r| &r.data), &out.data)?;
        Ok(out)
    }

    fn conv_transpose2d(&self, x: &GpuTensor, w: &GpuTensor, b: Option<&GpuTensor>, k: usize) -> Result<GpuTensor> {
        let [ci, h, wd] = x.dims("conv_transpose2d input")?;
        let [ci2, co, k1, k2] = w.dims("conv_transpose2d weight")?;
        check(ci == ci2 && k1 == k && k2 == k && k > 0, || format!("conv_transpose2d: input {:?} vs weight {:?} (kernel {k})", x.shape, w.shape))?;
        if let Some(b) = b {
            check(b.shape == [co], || format!("conv_transpose2d: bias {:?} for {co} outputs", b.shape))?;
        }
        // Per pixel, the k·k·co outputs ordered (o, a, b): an unpatchify input.
        let blocks = self.alloc("conv_transpose2d blocks", vec![h * wd, co * k * k])?;
        let n = co * k * k;
        matmul::run(
            &self.ctx,
            &Matmul {
                m: h * wd,
                n,
                k: ci,
                batch: 1,
                a: Operand::cols(&x.data, 0, h * wd),
                b: Operand::rows(&w.data, 0, n),
                alpha: 1.0,
                bias: b.map_or(Bias::None, |b| Bias::PerCol(&b.data, k * k)),
                act: Act::None,
                residual: None,
                out: &blocks.data,
                c_off: 0,
                c_ms: n,
                c_bs: 0,
            },
        )?;
        self.unpatchify(&blocks, (h, wd), k)
    }

    fn upsample2x(&self, x: &GpuTensor) -> Result<GpuTensor> {
        let [c, h, w] = x.dims("upsample2x input")?;
        let out = self.alloc("upsample2x output", vec![c, 2 * h, 2 * w])?;
        upsample::upsample2x(&self.ctx, &x.data, &out.data, c, h, w)?;
        Ok(out)
    }

    fn crop(&self, x: &GpuTensor, hc: usize, wc: usize) -> Result<GpuTensor> {
        let [c, h, w] = x.dims("crop input")?;
        check(hc <= h && wc <= w, || format!("crop: {wc}×{hc} from {w}×{h}"))?;
        let out = self.alloc("crop output", vec![c, hc, wc])?;
        layout::crop(&self.ctx, &x.data, &out.data, c, (h, w), (hc, wc))?;
        Ok(out)
    }
}
