//! Exports: point clouds (PLY, GLB), depth and confidence maps (float safetensors, 16-bit PNG
//! with the scale in a text chunk). `infer --ply` and the app's menu share these writers.

pub mod glb;
pub mod maps;
pub mod ply;
pub mod png16;

use crate::confidence::ConfidenceFilter;
use crate::prediction::Prediction;

/// One exported point.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CloudPoint {
    /// In view 1's camera frame (OpenCV axes: x right, y down, z forward).
    pub xyz: [f32; 3],
    pub rgb: [u8; 3],
    /// Raw confidence (1 + exp).
    pub confidence: f32,
    /// 1 or 2.
    pub view: u8,
}

/// Both pointmaps of a prediction as points, keeping those the filter keeps (the 3D view's
/// rule) with finite coordinates; view 1's pixels first, row-major.
pub fn prediction_points(pred: &Prediction, filter: ConfidenceFilter) -> Vec<CloudPoint> {
    let mut out = Vec::new();
    let views = [(&pred.view1, &pred.pts3d1, &pred.conf1), (&pred.view2, &pred.pts3d2, &pred.conf2)];
    for (v, (input, pts, conf)) in views.into_iter().enumerate() {
        let rgb = input.rgb8();
        for (i, &c) in conf.data.iter().enumerate() {
            let xyz = [pts.data[3 * i], pts.data[3 * i + 1], pts.data[3 * i + 2]];
            if !filter.keeps(c) || !xyz.iter().all(|x| x.is_finite()) {
                continue;
            }
            out.push(CloudPoint { xyz, rgb: [rgb[3 * i], rgb[3 * i + 1], rgb[3 * i + 2]], confidence: c, view: v as u8 + 1 });
        }
    }
    out
}
