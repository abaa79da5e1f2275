//! Image preprocessing identical to upstream `dust3r.utils.image.load_images`
//! (ARCHITECTURE.md §1): EXIF orientation, RGB8, Pillow's resize, centre crop to multiples of the
//! patch size, normalisation `(v/255 - 0.5) / 0.5`, `true_shape`.
//!
//! * Decoding: any PNG/JPEG/WebP/TIFF `image` reads, oriented as Pillow's
//!   `ImageOps.exif_transpose` (EXIF tag, TIFF tag, else XMP `tiff:Orientation`), then RGB8 as
//!   `convert('RGB')`: grey replicated, alpha dropped without compositing, palettes expanded.
//! * [`plan`]: upstream's size rule (224: short side to ≈224, then the centre square; any other
//!   size: long side to `size`, crop to multiples of 16, a square to 4:3) and filter choice
//!   (LANCZOS when shrinking, BICUBIC otherwise), with Python's half-to-even rounding. The same
//!   plan resizes aligned maps ([`apply_plan_u8`], [`ResizePlan::output_to_original`]).
//! * Resampling: Pillow's fixed-point separable resampler (`resample.rs`), bit for bit, computed
//!   only inside the crop. Upstream calls `resize` with the default `reducing_gap=None`, so
//!   Pillow takes no `reduce()` shortcut and neither do we.
//!
//! Where we deliberately differ from upstream, or cannot match it:
//! * 16-bit images become 8-bit as `round(v * 255 / 65535)`. Pillow's `convert('RGB')` clips a
//!   16-bit grey image at 255 (whiting out almost every real image) and keeps the high byte of
//!   16-bit RGB; neither is worth reproducing. Float TIFFs are clamped to [0, 1] and scaled.
//! * JPEG pixels come from libjpeg (mozjpeg, a libjpeg-turbo fork, with Pillow's default
//!   settings), so they equal Pillow's; only CMYK/YCCK JPEGs, which libjpeg cannot turn into RGB,
//!   are decoded and converted by `image` (zune-jpeg), whose formula differs from Pillow's. A JPEG
//!   without an end-of-image marker after its scan is refused as truncated (libjpeg would fill
//!   the rest with grey; Pillow refuses truncated files).
//! * Not read: an EXIF block that a PNG stores after its image data, and ImageMagick's
//!   "Raw profile type exif" text chunk (Pillow reads both).
//! * Files over [`MAX_FILE_BYTES`], images over [`MAX_SIDE`] pixels a side or
//!   [`MAX_DECODED_BYTES`] decoded, and headers promising more than [`MAX_EXPANSION`] decoded
//!   bytes per file byte (beyond [`EXPANSION_SLACK`]) are refused, and an image whose crop is not a non-zero multiple
//!   of 16 a side is an error here rather than a failure in the patch embedding
//!   ([`ResizePlan::validate`]). Upstream's feared "short side rounds to 223, crop 222×222" case
//!   cannot arise from its own rule: the unrounded short side `x * L / S` lies within `0.5 / r`
//!   of 224 for an aspect ratio `r > 1`, so it rounds to 224 (checked in f64 for every W, H up to
//!   16384); `validate` still rejects such a crop should one be planned.

mod decode;
mod plan;
mod resample;

use std::path::Path;

pub use decode::{EXPANSION_SLACK, MAX_DECODED_BYTES, MAX_EXPANSION, MAX_FILE_BYTES};
pub use plan::{CropBox, Filter, MAX_NETWORK_SIZE, MAX_SIDE, PATCH, ResizePlan, crop_box, plan, validate_size};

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
    /// How the original became this input (to resize ground-truth maps the same way).
    pub plan: ResizePlan,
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
    validate_size(size)?;
    let len = std::fs::metadata(path).map_err(|e| Error::io(path, e))?.len();
    if len > MAX_FILE_BYTES {
        return Err(Error::file(
            path,
            format!("the file is {} MiB; we read images up to {} MiB", len >> 20, MAX_FILE_BYTES >> 20),
        ));
    }
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let img = decode::decode(&bytes, path)?;
    preprocess_named(img, path, size)
}

/// [`load_image`] for an image already in memory (a dropped file); `name` names it in errors.
pub fn load_image_bytes(bytes: &[u8], name: &str, size: usize) -> Result<Preprocessed> {
    validate_size(size)?;
    let img = decode::decode(bytes, Path::new(name))?;
    preprocess_named(img, Path::new(name), size)
}

/// Resize, crop and keep an already decoded and oriented RGB8 image (`width * height * 3` bytes).
pub fn preprocess_rgb8(rgb: &[u8], width: usize, height: usize, size: usize) -> Result<Preprocessed> {
    check_len(rgb, width, height, 3)?;
    let plan = plan(width, height, size)?;
    Ok(finish(rgb, width, height, plan))
}

/// Resize and crop an interleaved 8-bit image of 1 to 4 channels with `plan`, exactly as the RGB
/// input was (e.g. a mask or an 8-bit ground-truth map of the same original size).
pub fn apply_plan_u8(data: &[u8], channels: usize, plan: &ResizePlan) -> Result<Vec<u8>> {
    let (w, h) = plan.original;
    check_len(data, w, h, channels)?;
    plan.validate()?;
    Ok(match channels {
        1 => resample::resize_crop::<1>(data, w, h, plan),
        2 => resample::resize_crop::<2>(data, w, h, plan),
        3 => resample::resize_crop::<3>(data, w, h, plan),
        4 => resample::resize_crop::<4>(data, w, h, plan),
        _ => return Err(Error::invalid(format!("cannot resample an image with {channels} channels (1 to 4)"))),
    })
}

fn check_len(data: &[u8], width: usize, height: usize, channels: usize) -> Result<()> {
    let want = width.checked_mul(height).and_then(|n| n.checked_mul(channels));
    if want != Some(data.len()) {
        return Err(Error::invalid(format!(
            "a {width}×{height} image with {channels} channels needs {} bytes, got {}",
            want.map_or("too many".into(), |n| n.to_string()),
            data.len()
        )));
    }
    Ok(())
}

fn preprocess_named(img: decode::Rgb8, name: &Path, size: usize) -> Result<Preprocessed> {
    let plan = plan(img.width, img.height, size).map_err(|e| Error::file(name, e.to_string()))?;
    Ok(finish(&img.data, img.width, img.height, plan))
}

fn finish(rgb: &[u8], width: usize, height: usize, plan: ResizePlan) -> Preprocessed {
    let (w, h) = plan.output_size();
    Preprocessed {
        rgb: resample::resize_crop::<3>(rgb, width, height, &plan),
        width: w,
        height: h,
        original_size: (width, height),
        plan,
    }
}
