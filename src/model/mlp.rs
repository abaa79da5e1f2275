//! `*.mlp`: `fc1` → exact GELU → `fc2` (hidden = `mlp_ratio` × width).

use crate::backend::{Act, Backend};
use crate::error::Result;
use crate::model::linear::Linear;
use crate::model::weights::Weights;

pub struct Mlp<B: Backend> {
    fc1: Linear<B>,
    fc2: Linear<B>,
}

impl<B: Backend> Mlp<B> {
    pub fn new(w: &Weights<'_, B>, dim: usize, hidden: usize) -> Result<Self> {
        Ok(Self { fc1: Linear::new(&w.pp("fc1"), dim, hidden)?, fc2: Linear::new(&w.pp("fc2"), hidden, dim)? })
    }

    /// `residual + fc2(gelu(fc1(x)))`, with `x` already normalised.
    pub fn forward(&self, b: &B, x: &B::Tensor, residual: &B::Tensor) -> Result<B::Tensor> {
        let h = self.fc1.forward(b, x, Act::Gelu, None)?;
        self.fc2.forward(b, &h, Act::None, Some(residual))
    }
}
