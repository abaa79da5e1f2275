//! `heads/postprocess.py`: raw `[4, H, W]` head output → points `[1, H, W, 3]` and confidence
//! `[1, H, W]`. Runs on the host for both backends, in f64 rounded to f32.

use crate::config::{ConfMode, DepthMode};
use crate::error::{Error, Result};
use crate::tensor::HostTensor;

pub fn postprocess(raw: &HostTensor, depth: &DepthMode, conf: &ConfMode) -> Result<(HostTensor, HostTensor)> {
    let [c, h, w] = raw.shape[..] else {
        return Err(Error::invalid(format!("head output has shape {:?}, expected [4, H, W]", raw.shape)));
    };
    if c != 4 {
        return Err(Error::invalid(format!("head output has {c} channels, expected 4 (x, y, z, conf)")));
    }
    let n = h * w;
    let mut pts = vec![0f32; n * 3];
    let mut cf = vec![0f32; n];
    for i in 0..n {
        let xyz = [raw.data[i] as f64, raw.data[n + i] as f64, raw.data[2 * n + i] as f64];
        let p = points(xyz, depth);
        pts[i * 3..i * 3 + 3].copy_from_slice(&[p[0] as f32, p[1] as f32, p[2] as f32]);
        cf[i] = confidence(raw.data[3 * n + i] as f64, conf) as f32;
    }
    Ok((HostTensor { shape: vec![1, h, w, 3], data: pts }, HostTensor { shape: vec![1, h, w], data: cf }))
}

fn points(xyz: [f64; 3], mode: &DepthMode) -> [f64; 3] {
    let d = (xyz[0] * xyz[0] + xyz[1] * xyz[1] + xyz[2] * xyz[2]).sqrt();
    let len = match mode {
        DepthMode::Linear => return xyz,
        DepthMode::Square => d * d,
        DepthMode::Exp { .. } => d.exp_m1(),
    };
    let s = len / d.max(1e-8);
    [xyz[0] * s, xyz[1] * s, xyz[2] * s]
}

fn confidence(x: f64, mode: &ConfMode) -> f64 {
    match *mode {
        ConfMode::Exp { vmin, vmax } => vmin + x.exp().min(vmax - vmin),
        ConfMode::Sigmoid { vmin, vmax } => (vmax - vmin) / (1.0 + (-x).exp()) + vmin,
    }
}
