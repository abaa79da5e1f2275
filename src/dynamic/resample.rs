//! Ground truth brought to the network's input pixels: resized and centre-cropped the way
//! `infer` prepares images (upstream `load_images`, see `shared/spec/ARCHITECTURE.md` §1), with
//! nearest-neighbour sampling so that depths, flows and masks never blend across edges; flow
//! vectors are scaled by the resize factors.

use super::map::{FlowMap, Map};
use crate::error::{Error, Result};

/// How an image of a given size becomes a network input: resize to `resized`, then crop
/// `crop = (x0, y0, x1, y1)` (exclusive end) of the resized image.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Plan {
    pub resized: (usize, usize),
    pub crop: (usize, usize, usize, usize),
}

impl Plan {
    pub fn output_size(&self) -> (usize, usize) {
        (self.crop.2 - self.crop.0, self.crop.3 - self.crop.1)
    }
}

/// Python's `round` (half to even).
fn round_half_even(x: f64) -> f64 {
    let r = x.round();
    if (x - x.trunc()).abs() == 0.5 { 2.0 * (x / 2.0).round() } else { r }
}

/// Upstream's resize and crop for a `w × h` image at network size 512 or 224.
pub fn plan(w: usize, h: usize, size: usize) -> Plan {
    let (wf, hf) = (w as f64, h as f64);
    let long = if size == 224 { round_half_even(224.0 * (wf / hf).max(hf / wf)) } else { size as f64 };
    let s = w.max(h) as f64;
    let (nw, nh) = (round_half_even(wf * long / s) as usize, round_half_even(hf * long / s) as usize);
    let (cx, cy) = (nw / 2, nh / 2);
    let (halfw, halfh) = if size == 224 {
        let half = cx.min(cy);
        (half, half)
    } else {
        let halfw = (2 * cx) / 16 * 8;
        let halfh = (2 * cy) / 16 * 8;
        if nw == nh { (halfw, 3 * halfw / 4) } else { (halfw, halfh) }
    };
    Plan { resized: (nw, nh), crop: (cx - halfw, cy - halfh, cx + halfw, cy + halfh) }
}

/// The plan (at 512 or 224) whose output is `target`, for ground truth of size `w × h`.
pub fn plan_for(w: usize, h: usize, target: (usize, usize)) -> Option<Plan> {
    [512, 224].into_iter().map(|s| plan(w, h, s)).find(|p| p.output_size() == target)
}

/// Nearest-neighbour resize (pixel centres mapped as `src = (dst + 0.5)·scale − 0.5`) then crop.
pub fn resize_crop<T: Clone>(map: &Map<T>, plan: &Plan) -> Map<T> {
    let (nw, nh) = plan.resized;
    let (sx, sy) = (map.width as f64 / nw as f64, map.height as f64 / nh as f64);
    let (x0, y0, x1, y1) = plan.crop;
    Map::from_fn(x1 - x0, y1 - y0, |x, y| {
        let src = |d: usize, scale: f64, n: usize| ((((d as f64 + 0.5) * scale - 0.5).round()).max(0.0) as usize).min(n - 1);
        map.get(src(x + x0, sx, map.width), src(y + y0, sy, map.height)).clone()
    })
}

/// A map at the network input size `target`: unchanged when it already has that size, else
/// resized and cropped as `infer` would prepare an image of its size.
pub fn to_input<T: Clone>(map: &Map<T>, target: (usize, usize), what: &str) -> Result<Map<T>> {
    if (map.width, map.height) == target {
        return Ok(map.clone());
    }
    let p = plan_for(map.width, map.height, target).ok_or_else(|| {
        Error::invalid(format!(
            "{what} is {}×{}, which `infer` does not turn into the prediction's {}×{} at size 512 or 224",
            map.width, map.height, target.0, target.1
        ))
    })?;
    Ok(resize_crop(map, &p))
}

/// [`to_input`] for a flow: vectors scaled by the resize factors.
pub fn flow_to_input(flow: &FlowMap, target: (usize, usize), what: &str) -> Result<FlowMap> {
    if (flow.width, flow.height) == target {
        return Ok(flow.clone());
    }
    let p = plan_for(flow.width, flow.height, target).ok_or_else(|| {
        Error::invalid(format!(
            "{what} is {}×{}, which `infer` does not turn into the prediction's {}×{} at size 512 or 224",
            flow.width, flow.height, target.0, target.1
        ))
    })?;
    let (fx, fy) = (p.resized.0 as f32 / flow.width as f32, p.resized.1 as f32 / flow.height as f32);
    Ok(resize_crop(flow, &p).map(|v| [v[0] * fx, v[1] * fy]))
}
