//! `nn.Linear` weights (`weight` `[out, in]`, `bias` `[out]`), shared by every projection.

use crate::backend::{Act, Backend};
use crate::error::Result;
use crate::model::weights::Weights;

pub struct Linear<B: Backend> {
    weight: B::Tensor,
    bias: Option<B::Tensor>,
}

impl<B: Backend> Linear<B> {
    pub fn new(w: &Weights<'_, B>, in_dim: usize, out_dim: usize) -> Result<Self> {
        Ok(Self { weight: w.get("weight", &[out_dim, in_dim])?, bias: Some(w.get("bias", &[out_dim])?) })
    }

    /// Output rows `rows` of a fused linear stored as `[total_out, in]` (a third of `qkv`).
    pub fn rows_of(
        w: &Weights<'_, B>,
        in_dim: usize,
        total_out: usize,
        rows: std::ops::Range<usize>,
    ) -> Result<Self> {
        let n = rows.len();
        Ok(Self {
            weight: w.get_rows_as("weight", &[total_out, in_dim], rows.clone(), &[n, in_dim])?,
            bias: Some(w.get_rows_as("bias", &[total_out], rows, &[n])?),
        })
    }

    pub fn forward(&self, b: &B, x: &B::Tensor, act: Act, residual: Option<&B::Tensor>) -> Result<B::Tensor> {
        b.linear(x, &self.weight, self.bias.as_ref(), act, residual)
    }
}
