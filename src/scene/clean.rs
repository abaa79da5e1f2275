//! Upstream's `clean_pointcloud(tol=0.001, bad_conf=0)`: a point of frame i that another frame j
//! sees in front of its own depth there (by more than `tol`, relative), while being less confident
//! than j's pixel, gets confidence `bad_conf` — the stray points floating between the camera and
//! a surface that another, more confident view sees behind them.
//!
//! As upstream: frames in order, each against every other, the pixel `round(K_j X)` (ties to
//! even, like torch), and the confidences updated in place, so later comparisons see earlier
//! clean-ups.

use super::align::AlignedScene;
use crate::dynamic::ScalarMap;

pub fn clean_confidence(scene: &AlignedScene, tol: f32, bad_conf: f32) -> Vec<ScalarMap> {
    let n = scene.num_frames();
    let mut conf = scene.conf.clone();
    let pts: Vec<_> = (0..n).map(|i| scene.pts3d(i)).collect();
    let world_to_cam: Vec<_> = scene.cam_to_world.iter().map(|p| p.inverse()).collect();
    for i in 0..n {
        for j in 0..n {
            if i == j {
                continue;
            }
            let k = scene.intrinsics(j);
            let (w, h) = (scene.depth[j].width, scene.depth[j].height);
            for p in 0..pts[i].data.len() {
                let x = pts[i].data[p];
                let c = world_to_cam[j].transform_point(&nalgebra::Point3::new(x[0] as f64, x[1] as f64, x[2] as f64));
                if c.z.is_nan() || c.z <= 0.0 {
                    continue;
                }
                let u = (k.fx * c.x / c.z + k.cx).round_ties_even();
                let v = (k.fy * c.y / c.z + k.cy).round_ties_even();
                if !(u >= 0.0 && v >= 0.0 && u < w as f64 && v < h as f64) {
                    continue;
                }
                let q = v as usize * w + u as usize;
                let in_front = (c.z as f32) < (1.0 - tol) * scene.depth[j].data[q];
                if in_front && conf[i].data[p] < conf[j].data[q] {
                    conf[i].data[p] = conf[i].data[p].min(bad_conf);
                }
            }
        }
    }
    conf
}
