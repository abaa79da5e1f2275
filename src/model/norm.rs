//! `norm1`, `norm2`, `norm3`, `norm_y`, `enc_norm`, `dec_norm`: LayerNorm(eps=1e-6) with affine
//! weight and bias.

use crate::backend::Backend;
use crate::error::Result;
use crate::model::weights::Weights;

pub const EPS: f32 = 1e-6;

pub struct LayerNorm<B: Backend> {
    weight: B::Tensor,
    bias: B::Tensor,
}

impl<B: Backend> LayerNorm<B> {
    pub fn new(w: &Weights<'_, B>, dim: usize) -> Result<Self> {
        Ok(Self { weight: w.get("weight", &[dim])?, bias: w.get("bias", &[dim])? })
    }

    pub fn forward(&self, b: &B, x: &B::Tensor) -> Result<B::Tensor> {
        b.layer_norm(x, &self.weight, &self.bias, EPS)
    }
}
