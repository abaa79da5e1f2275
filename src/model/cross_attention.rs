//! `dec_blocks.N.cross_attn` / `dec_blocks2.N.cross_attn`: `projq`, `projk`, `projv`, `proj`.
//! Queries come from this view (RoPE with its positions), keys and values from the other view's
//! previous-layer tokens (RoPE with the other view's positions).

use crate::backend::{Act, Backend, DeviceTensor};
use crate::error::{Error, Result};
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

    /// `residual + proj(attn(x over y))`; `x` and `y` already normalised; `kept`: the tokens of
    /// `y` the queries may attend to (`None` = all, see [`masked_attention`]). Returns the
    /// output and the RoPE'd q and k (of every token).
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
        kept: Option<&[usize]>,
    ) -> Result<(B::Tensor, QueryKey<B::Tensor>)> {
        let q = b.rope2d(&self.projq.forward(b, x, Act::None, None)?, self.heads, x_grid_w, rope)?;
        let k = b.rope2d(&self.projk.forward(b, y, Act::None, None)?, self.heads, y_grid_w, rope)?;
        let v = self.projv.forward(b, y, Act::None, None)?;
        let o = masked_attention(b, &q, &k, &v, self.heads, kept)?;
        Ok((self.proj.forward(b, &o, Act::None, Some(residual))?, QueryKey { q, k }))
    }
}

/// Key tokens left out of the decoder's cross-attention (an intervention run): `masked[v]`
/// lists the tokens of view `v + 1` that no query of the other view may attend to.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct KeyMask {
    pub masked: [Vec<usize>; 2],
}

impl KeyMask {
    /// The key tokens of view `v + 1` (of `n`) left in, `None` when none is masked.
    pub fn kept(&self, v: usize, n: usize) -> Result<Option<Vec<usize>>> {
        let masked = &self.masked[v];
        if masked.is_empty() {
            return Ok(None);
        }
        let mut out = vec![true; n];
        for &t in masked {
            *out.get_mut(t).ok_or_else(|| Error::invalid(format!("masked key token {t} of view {} is out of range (0..{n})", v + 1)))? = false;
        }
        let kept: Vec<usize> = (0..n).filter(|&t| out[t]).collect();
        if kept.is_empty() {
            return Err(Error::invalid(format!("every key token of view {} is masked: the cross-attention would attend to nothing", v + 1)));
        }
        Ok(Some(kept))
    }
}

/// `softmax(q·kᵀ · d^-½)·v` over the `kept` keys only, i.e. with every other key's score at −∞
/// (Easi3R's second pass leaves dynamic tokens out of the cross-attention likewise; it zeroes
/// their weights for static queries without renormalising, here every query's softmax runs over
/// the kept keys). Computed by attending over the kept rows of k and v, gathered where they are
/// ([`Backend::gather_rows`]), so both backends use their own attention; `None` is the plain
/// attention, the very same op.
pub fn masked_attention<B: Backend>(b: &B, q: &B::Tensor, k: &B::Tensor, v: &B::Tensor, heads: usize, kept: Option<&[usize]>) -> Result<B::Tensor> {
    let Some(kept) = kept else { return b.attention(q, k, v, heads) };
    let n = k.shape().first().copied().unwrap_or(0);
    if let Some(&bad) = kept.iter().find(|&&r| r >= n) {
        return Err(Error::invalid(format!("masked attention: kept key {bad} is out of range (0..{n})")));
    }
    b.attention(q, &b.gather_rows(k, kept)?, &b.gather_rows(v, kept)?, heads)
}
