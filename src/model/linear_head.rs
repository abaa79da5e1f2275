//! `downstream_headN.proj` (`LinearPts3d`): one linear layer from the last decoder tokens to
//! `(3+1)·p²` values per token, pixel-shuffled into the raw `[4, H, W]` map.

use crate::backend::{Act, Backend};
use crate::error::Result;
use crate::model::linear::Linear;
use crate::model::weights::Weights;

pub struct LinearHead<B: Backend> {
    proj: Linear<B>,
    patch: usize,
}

impl<B: Backend> LinearHead<B> {
    pub fn new(w: &Weights<'_, B>, dec_dim: usize, patch: usize) -> Result<Self> {
        Ok(Self { proj: Linear::new(&w.pp("proj"), dec_dim, 4 * patch * patch)?, patch })
    }

    pub fn forward(&self, b: &B, tokens: &B::Tensor, grid: (usize, usize)) -> Result<B::Tensor> {
        let x = self.proj.forward(b, tokens, Act::None, None)?;
        b.unpatchify(&x, grid, self.patch)
    }
}
