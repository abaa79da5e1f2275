//! Ground truth brought to the network's input pixels: resized and cropped with the plan `infer`
//! uses for an image of the same size ([`crate::preprocess::plan`], upstream `load_images`),
//! with nearest-neighbour sampling so that depths, flows and masks never blend across edges
//! (each output pixel takes the source pixel under its centre); flow vectors are scaled by the
//! resize factors.

use super::map::{FlowMap, Map};
use crate::error::{Error, Result};
use crate::preprocess::{ResizePlan, plan};

/// The plan (at network size 512 or 224) that turns a `w × h` image into a `target` input.
pub fn plan_for(w: usize, h: usize, target: (usize, usize)) -> Option<ResizePlan> {
    [512, 224].into_iter().filter_map(|s| plan(w, h, s).ok()).find(|p| p.output_size() == target)
}

/// Nearest-neighbour resize and crop of a map the size of `plan.original`.
pub fn resize_crop<T: Clone>(map: &Map<T>, plan: &ResizePlan) -> Map<T> {
    let (w, h) = plan.output_size();
    Map::from_fn(w, h, |x, y| {
        let (ox, oy) = plan.output_to_original(x as f64 + 0.5, y as f64 + 0.5);
        let sx = (ox.floor().max(0.0) as usize).min(map.width - 1);
        let sy = (oy.floor().max(0.0) as usize).min(map.height - 1);
        map.get(sx, sy).clone()
    })
}

fn plan_or_error(w: usize, h: usize, target: (usize, usize), what: &str) -> Result<ResizePlan> {
    plan_for(w, h, target).ok_or_else(|| {
        Error::invalid(format!(
            "{what} is {w}×{h}, which `infer` does not turn into the prediction's {}×{} at size 512 or 224",
            target.0, target.1
        ))
    })
}

/// A map at the network input size `target`: unchanged when it already has that size, else
/// resized and cropped as `infer` would prepare an image of its size.
pub fn to_input<T: Clone>(map: &Map<T>, target: (usize, usize), what: &str) -> Result<Map<T>> {
    if (map.width, map.height) == target {
        return Ok(map.clone());
    }
    Ok(resize_crop(map, &plan_or_error(map.width, map.height, target, what)?))
}

/// [`to_input`] for a flow: vectors scaled by the resize factors.
pub fn flow_to_input(flow: &FlowMap, target: (usize, usize), what: &str) -> Result<FlowMap> {
    if (flow.width, flow.height) == target {
        return Ok(flow.clone());
    }
    let p = plan_or_error(flow.width, flow.height, target, what)?;
    let (fx, fy) = (p.resized.0 as f32 / flow.width as f32, p.resized.1 as f32 / flow.height as f32);
    Ok(resize_crop(flow, &p).map(|v| [v[0] * fx, v[1] * fy]))
}
