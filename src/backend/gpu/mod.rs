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
mod gather;
mod layout;
mod matmul;
mod norm;
mod pool;
mod rope;
mod upsample;

use std::sync::{Arc, Mutex};

use crate::backend::shapes::{self, check};
use crate::backend::{Act, Backend, DeviceTensor};
use crate::error::{Error, Result};
use crate::tensor::{HostTensor, HostView, checked_numel};
use context::{Context, Storage};
pub use device::{GpuOptions, KernelStyle, force_kernels};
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

}

pub struct GpuBackend {
    ctx: Context,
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
        format!("gpu: {}, {} kernels", device::describe(&self.ctx.gpu.info), self.ctx.style().name())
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
        let (n, k, m) = shapes::linear(&x.shape, &w.shape, b.map(|b| &b.shape[..]), residual.map(|r| &r.shape[..]))?;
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
        let (n, c) = shapes::layer_norm(&x.shape, &w.shape, &b.shape)?;
        let out = self.alloc("layer_norm output", vec![n, c])?;
        norm::layer_norm(&self.ctx, &x.data, &w.data, &b.data, &out.data, n, c, eps)?;
        Ok(out)
    }

    fn rope2d(&self, x: &GpuTensor, heads: usize, grid_w: usize, table: &GpuTensor) -> Result<GpuTensor> {
        let (n, c, _) = shapes::rope2d(&x.shape, heads, grid_w, &table.shape)?;
        let out = self.alloc("rope2d output", vec![n, c])?;
        rope::rope2d(&self.ctx, &x.data, &table.data, &out.data, n, c, heads, grid_w)?;
        Ok(out)
    }

    fn attention(&self, q: &GpuTensor, k: &GpuTensor, v: &GpuTensor, heads: usize) -> Result<GpuTensor> {
        let (nq, nk, c) = shapes::attention(&q.shape, &k.shape, &v.shape, heads)?;
        let out = self.alloc("attention output", vec![nq, c])?;
        attention::attention(&self.ctx, &q.data, &k.data, &v.data, &out.data, nq, nk, c, heads)?;
        Ok(out)
    }

    fn add(&self, a: &GpuTensor, b: &GpuTensor) -> Result<GpuTensor> {
        shapes::same("add", &a.shape, &b.shape)?;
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
        let (c, h, w) = shapes::patchify(&img.shape, p)?;
        let out = self.alloc("patchify output", vec![(h / p) * (w / p), c * p * p])?;
        layout::patchify(&self.ctx, &img.data, &out.data, c, h, w, p)?;
        Ok(out)
    }

    fn unpatchify(&self, x: &GpuTensor, grid: (usize, usize), p: usize) -> Result<GpuTensor> {
        let co = shapes::unpatchify(&x.shape, grid, p)?;
        let (hp, wp) = grid;
        let out = self.alloc("unpatchify output", vec![co, hp * p, wp * p])?;
        layout::unpatchify(&self.ctx, &x.data, &out.data, co, grid, p)?;
        Ok(out)
    }

    fn tokens_to_map(&self, x: &GpuTensor, grid: (usize, usize)) -> Result<GpuTensor> {
        let (n, c) = shapes::tokens_to_map(&x.shape, grid)?;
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
        let geom = shapes::conv2d(&x.shape, &w.shape, b.map(|b| &b.shape[..]), stride, pad, residual.map(|r| &r.shape[..]))?;
        let out = self.alloc("conv2d output", vec![geom.co, geom.ho, geom.wo])?;
        conv::conv2d(&self.ctx, &geom, relu_input, &x.data, &w.data, b.map(|b| &b.data), residual.map(|r| &r.data), &out.data)?;
        Ok(out)
    }

    fn conv_transpose2d(&self, x: &GpuTensor, w: &GpuTensor, b: Option<&GpuTensor>, k: usize) -> Result<GpuTensor> {
        let (ci, h, wd, co) = shapes::conv_transpose2d(&x.shape, &w.shape, b.map(|b| &b.shape[..]), k)?;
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
        let [c, h, w] = shapes::dims(&x.shape, "upsample2x input")?;
        let out = self.alloc("upsample2x output", vec![c, 2 * h, 2 * w])?;
        upsample::upsample2x(&self.ctx, &x.data, &out.data, c, h, w)?;
        Ok(out)
    }

    fn crop(&self, x: &GpuTensor, hc: usize, wc: usize) -> Result<GpuTensor> {
        let (c, h, w) = shapes::crop(&x.shape, hc, wc)?;
        let out = self.alloc("crop output", vec![c, hc, wc])?;
        layout::crop(&self.ctx, &x.data, &out.data, c, (h, w), (hc, wc))?;
        Ok(out)
    }
    fn concat_rows(&self, parts: &[&GpuTensor]) -> Result<GpuTensor> {
        let (rows, c) = shapes::concat_rows(parts.iter().map(|p| &p.shape[..]))?;
        let out = self.alloc("concat_rows output", vec![rows, c])?;
        let mut at = 0;
        for p in parts {
            let len = p.shape[0] * c;
            layout::copy_range(&self.ctx, &p.data, 0, &out.data, at, len)?;
            at += len;
        }
        Ok(out)
    }

    fn gather_rows(&self, x: &GpuTensor, rows: &[usize]) -> Result<GpuTensor> {
        let c = shapes::gather_rows(&x.shape, rows)?;
        let out = self.alloc("gather_rows output", vec![rows.len(), c])?;
        if !rows.is_empty() {
            // The indices travel as u32 bit patterns in an f32 buffer (storage is untyped).
            let idx = rows.iter().map(|&r| u32_of(r)).collect::<Result<Vec<u32>>>()?;
            let idx = self.ctx.upload(bytemuck::cast_slice(&idx))?;
            gather::gather_rows(&self.ctx, &x.data, &idx, rows.len(), &out.data, c)?;
        }
        Ok(out)
    }

    fn split_rows(&self, x: &GpuTensor, sizes: &[usize]) -> Result<Vec<GpuTensor>> {
        let (_, c) = shapes::split_rows(&x.shape, sizes)?;
        let mut start = 0;
        sizes
            .iter()
            .map(|&r| {
                let out = self.alloc("split_rows output", vec![r, c])?;
                layout::copy_range(&self.ctx, &x.data, start * c, &out.data, 0, r * c)?;
                start += r;
                Ok(out)
            })
            .collect()
    }

}

#[cfg(test)]
mod tests {
    /// The value of `const NAME: u32 = Vu;` in a WGSL source.
    fn wgsl_const(source: &str, name: &str) -> Option<usize> {
        source.lines().find_map(|l| l.trim().strip_prefix(&format!("const {name}: u32 = "))?.split('u').next()?.trim().parse().ok())
    }

    /// The tile shapes the dispatches assume are the shaders' (`TM` rows per invocation, `BM`×`BN` tiles).
    #[test]
    fn the_tiles_are_the_shaders() {
        use super::{conv, matmul};
        for (source, reg, tiled) in [(matmul::SOURCE, matmul::REG_TILE, matmul::TILED_TILE), (conv::SOURCE, conv::REG_TILE, conv::TILED_TILE)] {
            assert_eq!(wgsl_const(source, "TM"), Some(reg.0));
            assert_eq!((wgsl_const(source, "BM"), wgsl_const(source, "BN")), (Some(tiled.0), Some(tiled.1)));
        }
    }
}
