//! `dec_blocks.N.cross_attn` / `dec_blocks2.N.cross_attn`: `projq`, `projk`, `projv`, `proj`.
//! Queries come from this view (RoPE with its positions), keys and values from the other view's
//! previous-layer tokens (RoPE with the other view's positions).

use crate::backend::{Act, Backend};
use crate::error::Result;
use crate::model::linear::Linear;
use crate::model::weights::Weights;

pub struct CrossAttention<B: Backend> {
    projq: Linear<B>,
    projk: Linear<B>,
    projv: Linear<B>,
    proj: Linear<B>,
    heads: usize,
}

/// The RoPE'd queries and keys of one cross-attention, what the attention view needs.
pub struct QueryKey<T> {
    pub q: T,
    pub k: T,
}

impl<B: Backend> CrossAttention<B> {
    pub fn new(w: &Weights<'_, B>, dim: usize, heads: usize) -> Result<Self> {
        Ok(Self {
            projq: Linear::new(&w.pp("projq"), dim, dim)?,
            projk: Linear::new(&w.pp("projk"), dim, dim)?,
            projv: Linear::new(&w.pp("projv"), dim, dim)?,
            proj: Linear::new(&w.pp("proj"), dim, dim)?,
            heads,
        })
    }

    /// `residual + proj(attn(x over y))`; `x` and `y` already normalised. Returns the output
    /// and the RoPE'd q and k.
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        b: &B,
        x: &B::Tensor,
        y: &B::Tensor,
        residual: &B::Tensor,
        x_grid_w: usize,
        y_grid_w: usize,
        rope: &B::Tensor,
    ) -> Result<(B::Tensor, QueryKey<B::Tensor>)> {
        let q = b.rope2d(&self.projq.forward(b, x, Act::None, None)?, self.heads, x_grid_w, rope)?;
        let k = b.rope2d(&self.projk.forward(b, y, Act::None, None)?, self.heads, y_grid_w, rope)?;
        let v = self.projv.forward(b, y, Act::None, None)?;
        let o = b.attention(&q, &k, &v, self.heads)?;
        Ok((self.proj.forward(b, &o, Act::None, Some(residual))?, QueryKey { q, k }))
    }
}
