//! `patch_embed.proj`: Conv2d(3 → C, kernel = stride = patch) as patchify + linear, tokens
//! row-major over the grid (`PatchEmbedDust3R`; released checkpoints are rewritten to it).

use crate::backend::{Act, Backend};
use crate::error::Result;
use crate::model::weights::Weights;

pub struct PatchEmbed<B: Backend> {
    weight: B::Tensor,
    bias: B::Tensor,
    patch: usize,
}

impl<B: Backend> PatchEmbed<B> {
    pub fn new(w: &Weights<'_, B>, dim: usize, patch: usize) -> Result<Self> {
        let w = w.pp("proj");
        Ok(Self {
            // [C, 3, p, p] flattened to [C, 3*p*p]: the order patchify produces.
            weight: w.get_as("weight", &[dim, 3, patch, patch], &[dim, 3 * patch * patch])?,
            bias: w.get("bias", &[dim])?,
            patch,
        })
    }

    /// Image `[3, H, W]` → tokens `[(H/p)·(W/p), C]`.
    pub fn forward(&self, b: &B, img: &B::Tensor) -> Result<B::Tensor> {
        let patches = b.patchify(img, self.patch)?;
        b.linear(&patches, &self.weight, Some(&self.bias), Act::None, None)
    }
}
