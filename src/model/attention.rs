//! `enc_blocks.N.attn` / `dec_blocks.N.attn`: self-attention with a fused `qkv` projection
//! (output channels `[3][heads][d]`), RoPE2D on q and k, and `proj`.

use crate::backend::{Act, Backend, DeviceTensor};
use crate::error::Result;
use crate::model::linear::Linear;
use crate::model::weights::Weights;

/// One view's rows in a stack of token tensors.
#[derive(Clone, Copy, Debug)]
pub struct Segment {
    pub rows: usize,
    pub grid_w: usize,
}

pub struct Attention<B: Backend> {
    q: Linear<B>,
    k: Linear<B>,
    v: Linear<B>,
    proj: Linear<B>,
    heads: usize,
}

impl<B: Backend> Attention<B> {
    pub fn new(w: &Weights<'_, B>, dim: usize, heads: usize) -> Result<Self> {
        // The fused qkv is split into its thirds at load time (slices of the mapped weight).
        let qkv = w.pp("qkv");
        Ok(Self {
            q: Linear::rows_of(&qkv, dim, 3 * dim, 0..dim)?,
            k: Linear::rows_of(&qkv, dim, 3 * dim, dim..2 * dim)?,
            v: Linear::rows_of(&qkv, dim, 3 * dim, 2 * dim..3 * dim)?,
            proj: Linear::new(&w.pp("proj"), dim, dim)?,
            heads,
        })
    }

    /// `residual + proj(attn(x))`, with `x` already normalised.
    pub fn forward(
        &self,
        b: &B,
        x: &B::Tensor,
        residual: &B::Tensor,
        grid_w: usize,
        rope: &B::Tensor,
    ) -> Result<B::Tensor> {
        self.forward_stacked(b, x, residual, &[Segment { rows: x.shape()[0], grid_w }], rope)
    }

    /// The same on several views' tokens stacked row-wise (`segments` in order): the projections
    /// run once on the stack, RoPE and attention per view.
    pub fn forward_stacked(
        &self,
        b: &B,
        x: &B::Tensor,
        residual: &B::Tensor,
        segments: &[Segment],
        rope: &B::Tensor,
    ) -> Result<B::Tensor> {
        let q = self.q.forward(b, x, Act::None, None)?;
        let k = self.k.forward(b, x, Act::None, None)?;
        let v = self.v.forward(b, x, Act::None, None)?;
        let o = if let [seg] = segments {
            self.attend(b, &q, &k, &v, seg.grid_w, rope)?
        } else {
            let sizes: Vec<usize> = segments.iter().map(|s| s.rows).collect();
            let (qs, ks, vs) = (b.split_rows(&q, &sizes)?, b.split_rows(&k, &sizes)?, b.split_rows(&v, &sizes)?);
            let outs = segments
                .iter()
                .enumerate()
                .map(|(i, seg)| self.attend(b, &qs[i], &ks[i], &vs[i], seg.grid_w, rope))
                .collect::<Result<Vec<_>>>()?;
            b.concat_rows(&outs.iter().collect::<Vec<_>>())?
        };
        self.proj.forward(b, &o, Act::None, Some(residual))
    }

    fn attend(&self, b: &B, q: &B::Tensor, k: &B::Tensor, v: &B::Tensor, grid_w: usize, rope: &B::Tensor) -> Result<B::Tensor> {
        let q = b.rope2d(q, self.heads, grid_w, rope)?;
        let k = b.rope2d(k, self.heads, grid_w, rope)?;
        b.attention(&q, &k, v, self.heads)
    }
}
