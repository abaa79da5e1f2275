//! `enc_blocks.N.attn` / `dec_blocks.N.attn`: self-attention with a fused `qkv` projection
//! (output channels `[3][heads][d]`), RoPE2D on q and k, and `proj`.

use crate::backend::{Act, Backend};
use crate::error::Result;
use crate::model::linear::Linear;
use crate::model::weights::Weights;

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
        let q = b.rope2d(&self.q.forward(b, x, Act::None, None)?, self.heads, grid_w, rope)?;
        let k = b.rope2d(&self.k.forward(b, x, Act::None, None)?, self.heads, grid_w, rope)?;
        let v = self.v.forward(b, x, Act::None, None)?;
        let o = b.attention(&q, &k, &v, self.heads)?;
        self.proj.forward(b, &o, Act::None, Some(residual))
    }
}
