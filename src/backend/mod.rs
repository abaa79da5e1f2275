//! The op interface every layer of `model` is written against, and its two implementations:
//! `cpu` (native Rust, our packed AVX2/AVX-512 GEMM or matrixmultiply, threads) and `gpu` (wgpu compute, WGSL in `shaders/`).
//!
//! Layout conventions (batch 1 throughout; two views are two calls):
//! * token tensors are `[N, C]` row-major, token `n = r * Wp + c`, channels head-major
//!   (`C = heads * d`, head `h` owns channels `h*d .. (h+1)*d`);
//! * feature maps are `[C, H, W]` row-major;
//! * weights keep the checkpoint's own layout (`Linear` `[out, in]`, `Conv2d` `[out, in, kh, kw]`,
//!   `ConvTranspose2d` `[in, out, k, k]`), so a loader uploads them unchanged.
//!
//! Post-processing (expm1 of the norm, exp of the confidence) runs on the host in `model::postprocess`,
//! so both backends share it bit for bit.

pub mod cpu;
pub mod gpu;
pub mod shapes;

use crate::error::Result;
use crate::tensor::{HostTensor, HostView};

/// What a backend tensor must expose to the layers.
pub trait DeviceTensor: Clone + Send + Sync {
    fn shape(&self) -> &[usize];
}

/// Elementwise activation fused after a linear or conv output (before any residual).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Act {
    #[default]
    None,
    /// Exact (erf) GELU, `nn.GELU(approximate='none')`.
    Gelu,
    Relu,
}

pub trait Backend: Send + Sync {
    type Tensor: DeviceTensor;

    /// For logs and the info panel, e.g. `cpu (avx2, f32, 2 threads)` or `gpu: NVIDIA H100 (Vulkan)`.
    fn description(&self) -> String;

    fn upload(&self, t: HostView<'_>) -> Result<Self::Tensor>;
    fn download(&self, t: &Self::Tensor) -> Result<HostTensor>;
    /// Wait until all queued work is done (stage timings, progress).
    fn sync(&self) -> Result<()>;

    /// `act(x · wᵀ + b) + residual`: x `[N, K]`, w `[M, K]`, b `[M]`, residual `[N, M]` → `[N, M]`.
    fn linear(
        &self,
        x: &Self::Tensor,
        w: &Self::Tensor,
        b: Option<&Self::Tensor>,
        act: Act,
        residual: Option<&Self::Tensor>,
    ) -> Result<Self::Tensor>;

    /// LayerNorm over the last axis of `[N, C]` (biased variance), affine w, b `[C]`.
    fn layer_norm(&self, x: &Self::Tensor, w: &Self::Tensor, b: &Self::Tensor, eps: f32) -> Result<Self::Tensor>;

    /// RoPE2D (rotate-half within each half of every head) on `[N, heads*d]` with token `n` at
    /// grid position `(y, x) = (n / grid_w, n % grid_w)`. `table` is `[P, d/2]`: row `p` holds
    /// `cos θ_k(p)` for `k < d/4` then `sin θ_k(p)` for `k < d/4` (see `model::rope`).
    fn rope2d(&self, x: &Self::Tensor, heads: usize, grid_w: usize, table: &Self::Tensor) -> Result<Self::Tensor>;

    /// `softmax(q kᵀ · d^-½) v` per head: q `[Nq, C]`, k and v `[Nk, C]` → `[Nq, C]`.
    fn attention(&self, q: &Self::Tensor, k: &Self::Tensor, v: &Self::Tensor, heads: usize) -> Result<Self::Tensor>;

    fn add(&self, a: &Self::Tensor, b: &Self::Tensor) -> Result<Self::Tensor>;
    fn relu(&self, x: &Self::Tensor) -> Result<Self::Tensor>;

    /// Image `[C, H, W]` → patches `[(H/p)*(W/p), C*p*p]`, each row ordered `(c, ky, kx)` like a
    /// flattened `Conv2d` weight, so patch embedding is `patchify` then `linear`.
    fn patchify(&self, img: &Self::Tensor, p: usize) -> Result<Self::Tensor>;
    /// Per-token pixel blocks `[Hp*Wp, Co*p*p]` (ordered `(c, i, j)`) → `[Co, Hp*p, Wp*p]`
    /// (`pixel_shuffle` of the linear head).
    fn unpatchify(&self, x: &Self::Tensor, grid: (usize, usize), p: usize) -> Result<Self::Tensor>;
    /// Tokens `[Hp*Wp, C]` → map `[C, Hp, Wp]`.
    fn tokens_to_map(&self, x: &Self::Tensor, grid: (usize, usize)) -> Result<Self::Tensor>;

    /// `Conv2d`: x `[Ci, H, W]`, w `[Co, Ci, kh, kw]`, zero padding `pad` on every side.
    /// `relu_input` applies ReLU to x first (the DPT residual units); `residual` `[Co, Ho, Wo]`
    /// is added to the output.
    #[allow(clippy::too_many_arguments)]
    fn conv2d(
        &self,
        x: &Self::Tensor,
        w: &Self::Tensor,
        b: Option<&Self::Tensor>,
        stride: usize,
        pad: usize,
        relu_input: bool,
        residual: Option<&Self::Tensor>,
    ) -> Result<Self::Tensor>;

    /// [`Backend::conv2d`] with f32 operands whatever the backend's GEMM precision (for the last
    /// convolutions before an output, whose rounding no later layer averages out).
    #[allow(clippy::too_many_arguments)]
    fn conv2d_f32(
        &self,
        x: &Self::Tensor,
        w: &Self::Tensor,
        b: Option<&Self::Tensor>,
        stride: usize,
        pad: usize,
        relu_input: bool,
        residual: Option<&Self::Tensor>,
    ) -> Result<Self::Tensor> {
        self.conv2d(x, w, b, stride, pad, relu_input, residual)
    }

    /// `ConvTranspose2d` with kernel = stride = k and no padding (non-overlapping):
    /// x `[Ci, H, W]`, w `[Ci, Co, k, k]`, b `[Co]` → `[Co, k*H, k*W]`.
    fn conv_transpose2d(&self, x: &Self::Tensor, w: &Self::Tensor, b: Option<&Self::Tensor>, k: usize) -> Result<Self::Tensor>;

    /// Bilinear ×2 with `align_corners=True`: `[C, H, W]` → `[C, 2H, 2W]`.
    fn upsample2x(&self, x: &Self::Tensor) -> Result<Self::Tensor>;

    /// Top-left crop of `[C, H, W]` to `[C, h, w]`.
    fn crop(&self, x: &Self::Tensor, h: usize, w: usize) -> Result<Self::Tensor>;

    /// Token tensors `[n_i, C]` stacked into `[Σ n_i, C]` (both views through one GEMM, so each
    /// weight is streamed once). The default goes through the host.
    fn concat_rows(&self, parts: &[&Self::Tensor]) -> Result<Self::Tensor> {
        let mut data = Vec::new();
        let mut rows = 0;
        let mut width = None;
        for p in parts {
            let h = self.download(p)?;
            let [n, c] = h.shape[..] else {
                return Err(crate::Error::invalid(format!("concat_rows: expected [N, C], got {:?}", h.shape)));
            };
            if width.is_some_and(|w| w != c) {
                return Err(crate::Error::invalid(format!("concat_rows: widths {} and {c} differ", width.unwrap_or(0))));
            }
            width = Some(c);
            rows += n;
            data.extend_from_slice(&h.data);
        }
        let shape = [rows, width.unwrap_or(0)];
        self.upload(HostView { shape: &shape, data: &data })
    }

    /// The `rows` of `x [n, C]` in their order: `[rows.len(), C]` (the kept keys and values of a
    /// masked cross-attention). The default, the cpu backend's, copies on the host.
    fn gather_rows(&self, x: &Self::Tensor, rows: &[usize]) -> Result<Self::Tensor> {
        let h = self.download(x)?;
        let c = shapes::gather_rows(&h.shape, rows)?;
        let data: Vec<f32> = rows.iter().flat_map(|&r| h.data[r * c..(r + 1) * c].iter().copied()).collect();
        self.upload(HostView { shape: &[rows.len(), c], data: &data })
    }

    /// `[Σ n_i, C]` back into `[n_i, C]` parts. The default goes through the host.
    fn split_rows(&self, x: &Self::Tensor, sizes: &[usize]) -> Result<Vec<Self::Tensor>> {
        let h = self.download(x)?;
        let [n, c] = h.shape[..] else {
            return Err(crate::Error::invalid(format!("split_rows: expected [N, C], got {:?}", h.shape)));
        };
        if sizes.iter().sum::<usize>() != n {
            return Err(crate::Error::invalid(format!("split_rows: {sizes:?} rows of a {n}-row tensor")));
        }
        let mut start = 0;
        sizes
            .iter()
            .map(|&r| {
                let part = &h.data[start * c..(start + r) * c];
                start += r;
                self.upload(HostView { shape: &[r, c], data: part })
            })
            .collect()
    }
}
