//! One model's result against ground truth, the numbers of the comparison's table: AbsRel and
//! δ1 of the depth (affine-aligned per view, the views pooled, as `d2viz eval`), EPE of the
//! pointmap flow `flow_21` on the view-2 pixels the truth says are visible, and the IoU of the
//! derived dynamic masks with the true ones (pooled over the views that have both).
//! Everything here is at the network's input pixels already.

use crate::dynamic::map::{FlowMap, Mask, ScalarMap};
use crate::dynamic::metrics::{Align, DepthErrors, align_depth, epe};
use crate::error::Result;

/// What the model estimated (any part may be missing).
#[derive(Clone, Copy, Debug, Default)]
pub struct Estimate<'a> {
    /// Each view's depth in its own camera.
    pub depth: [Option<&'a ScalarMap>; 2],
    pub flow21: Option<&'a FlowMap>,
    pub dynamic: [Option<&'a Mask>; 2],
}

/// The ground truth at the same pixels.
#[derive(Clone, Copy, Debug, Default)]
pub struct Truth<'a> {
    pub depth: [Option<&'a ScalarMap>; 2],
    pub flow21: Option<&'a FlowMap>,
    /// View-2 pixels that are visible in view 1 (EPE is taken there); all when `None`.
    pub visible2: Option<&'a Mask>,
    pub dynamic: [Option<&'a Mask>; 2],
}

/// The table row of one model; `None` where the inputs of a metric are missing.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct ModelMetrics {
    pub abs_rel: Option<f64>,
    /// Fraction of pixels with `max(d/gt, gt/d) < 1.25`.
    pub delta1: Option<f64>,
    /// Pixels.
    pub epe: Option<f64>,
    pub mask_iou: Option<f64>,
    pub depth_pixels: usize,
}

pub fn model_metrics(est: &Estimate<'_>, truth: &Truth<'_>, align: Align) -> Result<ModelMetrics> {
    let mut depth = DepthErrors::default();
    for v in 0..2 {
        if let (Some(d), Some(g)) = (est.depth[v], truth.depth[v]) {
            depth.add(&align_depth(d, g, align, None)?.errors(g, None)?);
        }
    }
    let epe = match (est.flow21, truth.flow21) {
        (Some(f), Some(g)) => epe(f, g, truth.visible2)?,
        _ => None,
    };
    let (mut inter, mut union, mut any) = (0usize, 0usize, false);
    for v in 0..2 {
        if let (Some(a), Some(b)) = (est.dynamic[v], truth.dynamic[v]) {
            a.check_size(b, "mask IoU: estimate vs ground truth")?;
            any = true;
            for (&x, &y) in a.data.iter().zip(&b.data) {
                inter += (x && y) as usize;
                union += (x || y) as usize;
            }
        }
    }
    // Both empty everywhere: they agree (as `Mask::iou`).
    let mask_iou = any.then(|| if union == 0 { 1.0 } else { inter as f64 / union as f64 });
    Ok(ModelMetrics { abs_rel: depth.abs_rel(), delta1: depth.delta1(), epe, mask_iou, depth_pixels: depth.count })
}
