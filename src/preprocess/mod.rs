//! Image preprocessing identical to upstream `dust3r.utils.image.load_images`: EXIF orientation,
//! RGB8, Pillow's resize (LANCZOS down, BICUBIC up, fixed-point separable), centre crop to
//! multiples of the patch size (square → 4:3 at 512), normalisation `(v/255 - 0.5) / 0.5`.

use std::path::Path;

use crate::error::{Error, Result};
use crate::tensor::HostTensor;

/// A network input: the cropped RGB8 image and its normalised tensor.
#[derive(Clone, Debug)]
pub struct Preprocessed {
    /// Cropped image, RGB8 row-major, `height * width * 3` bytes.
    pub rgb: Vec<u8>,
    pub width: usize,
    pub height: usize,
    /// Size of the decoded image after EXIF orientation, before resizing.
    pub original_size: (usize, usize),
}

impl Preprocessed {
    /// `[1, 3, H, W]` f32, `(v/255 - 0.5) / 0.5` computed in f32 as upstream.
    pub fn tensor(&self) -> HostTensor {
        let (w, h) = (self.width, self.height);
        let mut data = vec![0f32; 3 * w * h];
        for (i, px) in self.rgb.chunks_exact(3).enumerate() {
            for c in 0..3 {
                data[c * w * h + i] = normalize_u8(px[c]);
            }
        }
        HostTensor { shape: vec![1, 3, h, w], data }
    }

    /// `true_shape` = `[H, W]` (height first).
    pub fn true_shape(&self) -> [usize; 2] {
        [self.height, self.width]
    }
}

/// Upstream's `ToTensor` + `Normalize(0.5, 0.5)` in f32: subtract then divide.
pub fn normalize_u8(v: u8) -> f32 {
    (v as f32 / 255.0 - 0.5) / 0.5
}

/// Load and preprocess one image file for a network trained at `size` (512 or 224).
pub fn load_image(path: &Path, size: usize) -> Result<Preprocessed> {
    let _ = size;
    Err(Error::file(path, "image preprocessing is not implemented yet"))
}
