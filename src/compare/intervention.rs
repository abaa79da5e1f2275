//! Attention intervention: model B = A's own checkpoint run again on A's inputs with chosen key
//! tokens left out of every decoder cross-attention ([`KeyMask`], Easi3R's second pass, and a
//! way to ask what the decoder uses a region for). Here: which tokens a pixel mask or a box
//! picks; the run is [`crate::engine::Engine::run_inputs_masked`].

use crate::dynamic::map::Mask;
use crate::error::{Error, Result};
use crate::model::cross_attention::KeyMask;

/// The tokens of a view whose patch is at least half set in `mask` (a pixel mask at the
/// network's resolution, sides multiples of `patch`): a patch only grazed by a mask's edge stays.
pub fn tokens_of_mask(mask: &Mask, patch: usize) -> Result<Vec<usize>> {
    if patch == 0 || !mask.width.is_multiple_of(patch) || !mask.height.is_multiple_of(patch) {
        return Err(Error::invalid(format!("a {}×{} mask is not a whole number of {patch}-pixel patches", mask.width, mask.height)));
    }
    let (rows, cols) = (mask.height / patch, mask.width / patch);
    Ok((0..rows * cols)
        .filter(|&t| {
            let (r, c) = (t / cols, t % cols);
            let set = (0..patch).flat_map(|dy| (0..patch).map(move |dx| (c * patch + dx, r * patch + dy))).filter(|&(x, y)| *mask.get(x, y)).count();
            2 * set >= patch * patch
        })
        .collect())
}

/// The tokens of a `width`×`height` view whose patch overlaps the pixel box from `min` to `max`
/// (corners in either order, pixel centres at integers: pixel `x` covers `[x − ½, x + ½]`).
pub fn tokens_in_box(width: usize, height: usize, patch: usize, min: [f32; 2], max: [f32; 2]) -> Vec<usize> {
    if patch == 0 {
        return Vec::new();
    }
    let (cols, rows) = (width / patch, height / patch);
    // The token range along one axis that [a, b] (pixel centres) touches.
    let span = |a: f32, b: f32, n: usize| -> Option<(usize, usize)> {
        let (lo, hi) = (a.min(b) + 0.5, a.max(b) + 0.5);
        if !(hi > 0.0 && lo < (n * patch) as f32) {
            return None;
        }
        let first = (lo.max(0.0) / patch as f32).floor() as usize;
        let last = ((hi / patch as f32).ceil() as usize).min(n);
        (first < last).then_some((first, last))
    };
    let (Some((c0, c1)), Some((r0, r1))) = (span(min[0], max[0], cols), span(min[1], max[1], rows)) else { return Vec::new() };
    (r0..r1).flat_map(|r| (c0..c1).map(move |c| r * cols + c)).collect()
}

/// "12 tokens of image 2" (or "nothing") for a mask's label.
pub fn describe(mask: &KeyMask) -> String {
    let parts: Vec<String> = (0..2).filter(|&v| !mask.masked[v].is_empty()).map(|v| format!("{} tokens of image {}", mask.masked[v].len(), v + 1)).collect();
    if parts.is_empty() { "nothing".into() } else { parts.join(", ") }
}

/// The mask of the images-swapped run: view 1's keys there are view 2's here.
pub fn swapped(mask: &KeyMask) -> KeyMask {
    KeyMask { masked: [mask.masked[1].clone(), mask.masked[0].clone()] }
}
