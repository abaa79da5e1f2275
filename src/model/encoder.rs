//! `enc_blocks.N` (croco `Block`: pre-norm self-attention + MLP) and `enc_norm`.

use crate::backend::Backend;
use crate::error::Result;
use crate::model::attention::{Attention, Segment};
use crate::model::mlp::Mlp;
use crate::model::norm::LayerNorm;
use crate::model::weights::Weights;

pub struct EncoderBlock<B: Backend> {
    norm1: LayerNorm<B>,
    attn: Attention<B>,
    norm2: LayerNorm<B>,
    mlp: Mlp<B>,
}

impl<B: Backend> EncoderBlock<B> {
    pub fn new(w: &Weights<'_, B>, dim: usize, heads: usize, hidden: usize) -> Result<Self> {
        Ok(Self {
            norm1: LayerNorm::new(&w.pp("norm1"), dim)?,
            attn: Attention::new(&w.pp("attn"), dim, heads)?,
            norm2: LayerNorm::new(&w.pp("norm2"), dim)?,
            mlp: Mlp::new(&w.pp("mlp"), dim, hidden)?,
        })
    }

    /// One block on the views' tokens stacked row-wise (`segments` in order).
    pub fn forward(&self, b: &B, x: &B::Tensor, segments: &[Segment], rope: &B::Tensor) -> Result<B::Tensor> {
        let x = self.attn.forward_stacked(b, &self.norm1.forward(b, x)?, x, segments, rope)?;
        self.mlp.forward(b, &self.norm2.forward(b, &x)?, &x)
    }
}
