//! Upstream's resize and crop rule as plain data, so that anything aligned with a network input
//! (ground-truth depth, masks, flow) can be resized and cropped the same way.

use crate::error::{Error, Result};

/// The network's patch size: every network input side is a multiple of it.
pub const PATCH: usize = 16;

/// Largest image side we decode or plan for.
pub const MAX_SIDE: usize = 16384;

/// Largest `size` we accept for the long-side rule.
pub const MAX_NETWORK_SIZE: usize = 4096;

/// Pillow's resampling filters that upstream picks from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Filter {
    /// Lanczos, a = 3, support scaled by the downscale factor (used when shrinking).
    Lanczos,
    /// Cubic convolution, a = -0.5 (used when enlarging or keeping the size).
    Bicubic,
}

/// A rectangle in the resized image, `x..x+width` × `y..y+height`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CropBox {
    pub x: usize,
    pub y: usize,
    pub width: usize,
    pub height: usize,
}

/// How one image becomes a network input: resize to `resized` with `filter`, then crop `crop`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ResizePlan {
    /// `(width, height)` of the decoded, EXIF-oriented image.
    pub original: (usize, usize),
    /// `(width, height)` after upstream's `_resize_pil_image`.
    pub resized: (usize, usize),
    pub filter: Filter,
    /// The crop, in resized-image pixels.
    pub crop: CropBox,
    /// The `size` argument of `load_images` this plan was made for.
    pub size: usize,
}

impl ResizePlan {
    /// `(width, height)` of the network input.
    pub fn output_size(&self) -> (usize, usize) {
        (self.crop.width, self.crop.height)
    }

    /// Maps a point of the network input to the original image, both in continuous pixel
    /// coordinates where pixel `i` spans `[i, i+1)` (the convention of Pillow's resampler, so the
    /// centre of output pixel `x` is `x + 0.5`).
    pub fn output_to_original(&self, x: f64, y: f64) -> (f64, f64) {
        let sx = self.original.0 as f64 / self.resized.0 as f64;
        let sy = self.original.1 as f64 / self.resized.1 as f64;
        ((x + self.crop.x as f64) * sx, (y + self.crop.y as f64) * sy)
    }

    /// Whether the network can take this input: both sides non-zero multiples of [`PATCH`].
    /// Upstream does not check this itself; its patch embedding fails later. A hand-made plan is
    /// also checked for consistency (sides up to [`MAX_SIDE`], crop inside the resized image).
    pub fn validate(&self) -> Result<()> {
        let (w1, h1) = self.original;
        let (rw, rh) = self.resized;
        let (cw, ch) = self.output_size();
        if w1 == 0 || h1 == 0 || w1 > MAX_SIDE || h1 > MAX_SIDE || cw > MAX_SIDE || ch > MAX_SIDE {
            return Err(Error::invalid(format!(
                "a {w1}×{h1} image cropped to {cw}×{ch}: sides must be between 1 and {MAX_SIDE} pixels"
            )));
        }
        if rw == 0 || rh == 0 {
            return Err(Error::invalid(format!(
                "a {w1}×{h1} image would be resized to {rw}×{rh} pixels at size {}: too elongated",
                self.size
            )));
        }
        let c = self.crop;
        if c.x + cw > rw || c.y + ch > rh {
            return Err(Error::invalid(format!(
                "crop {cw}×{ch} at ({}, {}) does not fit the resized {rw}×{rh} image",
                c.x, c.y
            )));
        }
        if cw == 0 || ch == 0 || !cw.is_multiple_of(PATCH) || !ch.is_multiple_of(PATCH) {
            return Err(Error::invalid(format!(
                "a {w1}×{h1} image is resized to {rw}×{rh} and cropped to {cw}×{ch} pixels at size {}; \
                 the network needs both sides to be non-zero multiples of {PATCH}",
                self.size
            )));
        }
        Ok(())
    }
}

/// Check `size` as `load_images` uses it: 224 means "short side to 224, centre square", any other
/// value "long side to `size`, crop to multiples of 16" (upstream's rule for `size != 224`).
pub fn validate_size(size: usize) -> Result<()> {
    if size == 0 || !size.is_multiple_of(PATCH) || size > MAX_NETWORK_SIZE {
        return Err(Error::invalid(format!(
            "image size {size} is not supported: use 512 or 224 (or another multiple of {PATCH} \
             up to {MAX_NETWORK_SIZE} for the long-side rule)"
        )));
    }
    Ok(())
}

/// Upstream's plan for a `width`×`height` image at `size`, validated (see [`ResizePlan::validate`]).
pub fn plan(width: usize, height: usize, size: usize) -> Result<ResizePlan> {
    validate_size(size)?;
    if width == 0 || height == 0 {
        return Err(Error::invalid(format!("the image is {width}×{height} pixels (empty)")));
    }
    if width > MAX_SIDE || height > MAX_SIDE {
        return Err(Error::invalid(format!(
            "the image is {width}×{height} pixels; we take images up to {MAX_SIDE} pixels a side"
        )));
    }
    let (resized, filter) = resized_size(width, height, size);
    let plan =
        ResizePlan { original: (width, height), resized, filter, crop: crop_box(resized.0, resized.1, size), size };
    plan.validate()?;
    Ok(plan)
}

/// `_resize_pil_image(img, L)` with upstream's `L`: the new size and filter.
fn resized_size(width: usize, height: usize, size: usize) -> ((usize, usize), Filter) {
    let (w, h) = (width as f64, height as f64);
    // Python: `round(size * max(W1/H1, H1/W1))`, half to even.
    let long_edge = if size == 224 { (size as f64 * (w / h).max(h / w)).round_ties_even() as usize } else { size };
    let s = width.max(height);
    let filter = if s > long_edge { Filter::Lanczos } else { Filter::Bicubic };
    // Python: `int(round(x * L / S))`; `x * L` is an exact integer and `/` a correctly rounded
    // division, as here: with sides up to MAX_SIDE the product stays far below 2^53.
    let axis = |x: usize| ((x * long_edge) as f64 / s as f64).round_ties_even() as usize;
    ((axis(width), axis(height)), filter)
}

/// Upstream's crop of an already resized `width`×`height` image: centred on `(W//2, H//2)`,
/// at 224 the largest centred square, otherwise the largest multiples of 16 with a square
/// turned into 4:3 (`square_ok=False`).
pub fn crop_box(width: usize, height: usize, size: usize) -> CropBox {
    let (cx, cy) = (width / 2, height / 2);
    let (half_w, half_h) = if size == 224 {
        let half = cx.min(cy);
        (half, half)
    } else {
        let half_w = (2 * cx) / PATCH * PATCH / 2;
        let half_h = if width == height { 3 * half_w / 4 } else { (2 * cy) / PATCH * PATCH / 2 };
        (half_w, half_h)
    };
    CropBox { x: cx - half_w, y: cy - half_h, width: 2 * half_w, height: 2 * half_h }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn out(w: usize, h: usize, size: usize) -> ((usize, usize), (usize, usize), Filter) {
        let p = plan(w, h, size).unwrap();
        (p.resized, p.output_size(), p.filter)
    }

    #[test]
    fn upstream_examples() {
        // The verified examples of ARCHITECTURE.md §1.
        assert_eq!(out(640, 480, 512), ((512, 384), (512, 384), Filter::Lanczos));
        assert_eq!(out(517, 389, 512), ((512, 385), (512, 384), Filter::Lanczos));
        assert_eq!(out(480, 640, 512), ((384, 512), (384, 512), Filter::Lanczos));
        assert_eq!(out(300, 450, 512), ((341, 512), (336, 512), Filter::Bicubic));
        assert_eq!(out(600, 600, 512), ((512, 512), (512, 384), Filter::Lanczos));
        assert_eq!(out(700, 430, 512), ((512, 315), (512, 304), Filter::Lanczos));
        assert_eq!(out(800, 600, 224), ((299, 224), (224, 224), Filter::Lanczos));
        assert_eq!(out(512, 384, 512), ((512, 384), (512, 384), Filter::Bicubic));
    }

    #[test]
    fn odd_sizes_lose_the_right_and_bottom_first() {
        let p = plan(517, 389, 512).unwrap();
        assert_eq!(p.crop, CropBox { x: 0, y: 0, width: 512, height: 384 });
        assert_eq!(crop_box(299, 224, 224), CropBox { x: 37, y: 0, width: 224, height: 224 });
    }

    #[test]
    fn short_side_223_crops_to_222_and_is_rejected() {
        // Upstream's crop of a 299×223 resized image is 222×222, which its patch embedding rejects.
        let crop = crop_box(299, 223, 224);
        assert_eq!(crop, CropBox { x: 38, y: 0, width: 222, height: 222 });
        let p = ResizePlan { original: (400, 298), resized: (299, 223), filter: Filter::Lanczos, crop, size: 224 };
        let err = p.validate().unwrap_err().to_string();
        assert!(err.contains("400×298") && err.contains("222×222"), "{err}");
        let outside = ResizePlan { crop: CropBox { x: 100, ..crop }, ..p };
        assert!(outside.validate().unwrap_err().to_string().contains("does not fit"));
    }

    #[test]
    fn half_way_rounding_is_to_even() {
        // 3 * 512 / 1024 = 1.5 → 2 and 5 * 512 / 1024 = 2.5 → 2 in Python.
        assert_eq!(resized_size(1024, 3, 512).0, (512, 2));
        assert_eq!(resized_size(1024, 5, 512).0, (512, 2));
    }

    #[test]
    fn bad_sizes_and_shapes_are_errors() {
        for size in [0, 500, 8192] {
            assert!(plan(640, 480, size).unwrap_err().to_string().contains(&format!("size {size}")));
        }
        assert!(plan(0, 480, 512).unwrap_err().to_string().contains("0×480"));
        assert!(plan(1, 1 << 40, 224).unwrap_err().to_string().contains("up to 16384"));
        // 2000×30 → 512×8: no full patch row.
        assert!(plan(2000, 30, 512).unwrap_err().to_string().contains("512×0"));
        // 16000×10 → 512×0.
        assert!(plan(16000, 10, 512).unwrap_err().to_string().contains("512×0 pixels"));
        assert_eq!(plan(384, 512, 384).unwrap().output_size(), (288, 384));
    }

    #[test]
    fn output_pixels_map_back_to_the_original() {
        let p = plan(640, 480, 512).unwrap();
        assert_eq!(p.output_to_original(0.0, 0.0), (0.0, 0.0));
        assert_eq!(p.output_to_original(512.0, 384.0), (640.0, 480.0));
        let p = plan(800, 600, 224).unwrap();
        // Resized 299×224, crop starts at x = 37.
        assert_eq!(p.output_to_original(112.0, 112.0), (149.0 * 800.0 / 299.0, 300.0));
    }
}
