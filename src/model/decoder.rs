//! `dec_blocks.N` / `dec_blocks2.N` (croco `DecoderBlock`): self-attention, cross-attention over
//! the other view's previous-layer tokens (normalised by `norm_y`), MLP.

use crate::backend::Backend;
use crate::error::Result;
use crate::model::attention::Attention;
use crate::model::cross_attention::{CrossAttention, QueryKey};
use crate::model::mlp::Mlp;
use crate::model::norm::LayerNorm;
use crate::model::weights::Weights;

pub struct DecoderBlock<B: Backend> {
    norm1: LayerNorm<B>,
    attn: Attention<B>,
    norm2: LayerNorm<B>,
    norm_y: Option<LayerNorm<B>>,
    cross_attn: CrossAttention<B>,
    norm3: LayerNorm<B>,
    mlp: Mlp<B>,
}

/// One view's side of a decoder layer: its tokens and grid width, and which of them the other
/// view's cross-attention may attend to (`None` = all).
pub struct Side<'t, T> {
    pub tokens: &'t T,
    pub grid_w: usize,
    pub kept: Option<&'t [usize]>,
}

impl<B: Backend> DecoderBlock<B> {
    pub fn new(w: &Weights<'_, B>, dim: usize, heads: usize, hidden: usize, norm_y: bool) -> Result<Self> {
        Ok(Self {
            norm1: LayerNorm::new(&w.pp("norm1"), dim)?,
            attn: Attention::new(&w.pp("attn"), dim, heads)?,
            norm2: LayerNorm::new(&w.pp("norm2"), dim)?,
            norm_y: if norm_y { Some(LayerNorm::new(&w.pp("norm_y"), dim)?) } else { None },
            cross_attn: CrossAttention::new(&w.pp("cross_attn"), dim, heads)?,
            norm3: LayerNorm::new(&w.pp("norm3"), dim)?,
            mlp: Mlp::new(&w.pp("mlp"), dim, hidden)?,
        })
    }

    /// This view's next tokens from its own (`x`) and the other view's (`y`) previous tokens,
    /// with the cross-attention's RoPE'd q and k.
    pub fn forward(
        &self,
        b: &B,
        x: Side<'_, B::Tensor>,
        y: Side<'_, B::Tensor>,
        rope: &B::Tensor,
    ) -> Result<(B::Tensor, QueryKey<B::Tensor>)> {
        let h = self.attn.forward(b, &self.norm1.forward(b, x.tokens)?, x.tokens, x.grid_w, rope)?;
        let y_norm = match &self.norm_y {
            Some(n) => n.forward(b, y.tokens)?,
            None => y.tokens.clone(),
        };
        let (h, qk) = self.cross_attn.forward(b, &self.norm2.forward(b, &h)?, &y_norm, &h, x.grid_w, y.grid_w, rope, y.kept)?;
        let out = self.mlp.forward(b, &self.norm3.forward(b, &h)?, &h)?;
        Ok((out, qk))
    }
}
