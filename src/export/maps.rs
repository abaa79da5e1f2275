//! Depth and confidence of both views as float safetensors (`depth1 [H1, W1]`, `conf1`,
//! `depth2 [H2, W2]`, `conf2`; depth is z in view 1's frame) and as 16-bit PNGs.

use std::path::Path;

use safetensors::tensor::{Dtype, TensorView};

use crate::error::{Error, Result};
use crate::prediction::Prediction;

/// A named float map.
pub struct Map<'a> {
    pub name: &'a str,
    pub width: usize,
    pub height: usize,
    pub data: &'a [f32],
}

pub fn write_maps_safetensors(path: &Path, maps: &[Map<'_>]) -> Result<()> {
    let mut views = Vec::new();
    for m in maps {
        if m.data.len() != m.width * m.height {
            return Err(Error::invalid(format!("map `{}`: {} values for {}x{}", m.name, m.data.len(), m.width, m.height)));
        }
        let t = TensorView::new(Dtype::F32, vec![m.height, m.width], bytemuck::cast_slice(m.data)).map_err(|e| Error::invalid(e.to_string()))?;
        views.push((m.name.to_string(), t));
    }
    safetensors::serialize_to_file(views, None, path).map_err(|e| Error::file(path, e.to_string()))
}

/// `DIR/<name>.png` for each map.
pub fn write_maps_png16(dir: &Path, maps: &[Map<'_>]) -> Result<Vec<std::path::PathBuf>> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    maps.iter()
        .map(|m| {
            let p = dir.join(format!("{}.png", m.name));
            super::png16::write_png16(&p, m.data, m.width, m.height, m.name)?;
            Ok(p)
        })
        .collect()
}

/// `depth1`, `conf1`, `depth2`, `conf2` of a prediction as `(name, width, height, values)`;
/// depth is the z coordinate in view 1's camera frame (both pointmaps are in that frame).
pub fn prediction_maps(pred: &Prediction) -> Vec<(String, usize, usize, Vec<f32>)> {
    let views = [(&pred.view1, &pred.pts3d1, &pred.conf1), (&pred.view2, &pred.pts3d2, &pred.conf2)];
    let mut out = Vec::new();
    for (v, (input, pts, conf)) in views.into_iter().enumerate() {
        let (w, h) = (input.width(), input.height());
        out.push((format!("depth{}", v + 1), w, h, pts.data.chunks_exact(3).map(|p| p[2]).collect()));
        out.push((format!("conf{}", v + 1), w, h, conf.data.clone()));
    }
    out
}
