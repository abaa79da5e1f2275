//! Pointmap flow and flow pictures.
//!
//! Pointmap flow (D²USt3R §5 "dynamic alignment"): with both pointmaps of a pair in one frame,
//! each query pixel is matched to the target pixel whose 3D point is nearest (Euclidean), and the
//! flow is the offset to it. With `X^{2,1}` as queries and `X^{1,1}` as targets this is `flow_21`
//! (the backward flow `b`); from the reverse run (`X^{1,2}` against `X^{2,2}`) it is `flow_12`.
//! The nearest neighbour gives whole-pixel offsets (the paper's matches). With `subpixel`, each
//! match is then refined within ±1 pixel by inverting the bilinear interpolation of the target
//! pointmap (Gauss–Newton on `‖B(q + δ) − X‖²`, kept only when it brings the point closer), which
//! makes forward–backward checks meaningful at 1-pixel thresholds.
//!
//! The colour wheel is the Middlebury one (Baker et al. 2011, 55 hues: red–yellow 15,
//! yellow–green 6, green–cyan 4, cyan–blue 11, blue–magenta 13, magenta–red 6): hue = direction,
//! saturation = magnitude / max magnitude, over-range vectors darkened to 75 %, unknown = black.

use super::map::{FlowMap, Map, PointMap, ScalarMap, is_finite2, is_finite3};
use crate::knn::PointIndex;

/// The matches of every query pixel in a target pointmap (see [`pointmap_matches`]).
#[derive(Clone, Debug)]
pub struct PointmapMatches {
    /// Offset to the matched target position (sub-pixel when refined); NaN = no match.
    pub flow: FlowMap,
    /// 3D distance from the query point to its match (the refined bilinear point when refined),
    /// pointmap units; NaN = no match.
    pub residual: ScalarMap,
    /// The nearest target pixel (index into the target map) before refinement.
    pub nearest: Map<Option<usize>>,
}

/// For each query pixel, the offset to the target pixel whose point is nearest (refined to
/// sub-pixel positions when `subpixel`); unknown (NaN) where the query point is not finite or
/// the target has no finite point.
pub fn pointmap_flow(queries: &PointMap, targets: &PointMap, subpixel: bool) -> FlowMap {
    pointmap_matches(queries, targets, subpixel).flow
}

/// [`pointmap_flow`] with the distance of each match and the nearest target pixel kept.
pub fn pointmap_matches(queries: &PointMap, targets: &PointMap, subpixel: bool) -> PointmapMatches {
    let index = PointIndex::new(&targets.data, None);
    let tw = targets.width;
    let hits = index.nearest_all(&queries.data);
    let (mut flow, mut residual) = (Vec::with_capacity(hits.len()), Vec::with_capacity(hits.len()));
    for (i, h) in hits.iter().enumerate() {
        match h {
            Some(n) => {
                let (qx, qy) = (i % queries.width, i / queries.width);
                let (tx, ty) = (n.index % tw, n.index / tw);
                let (d, dist_sq) = if subpixel { refine(targets, tx, ty, &queries.data[i], n.dist_sq) } else { ([0.0; 2], n.dist_sq) };
                flow.push([tx as f32 + d[0] - qx as f32, ty as f32 + d[1] - qy as f32]);
                residual.push(dist_sq.sqrt());
            }
            None => {
                flow.push([f32::NAN; 2]);
                residual.push(f32::NAN);
            }
        }
    }
    let (w, h) = (queries.width, queries.height);
    PointmapMatches {
        flow: Map { width: w, height: h, data: flow },
        residual: Map { width: w, height: h, data: residual },
        nearest: Map { width: w, height: h, data: hits.iter().map(|n| n.map(|n| n.index)).collect() },
    }
}

/// Bilinear value and its derivatives in x and y at `(x, y)` (inside `[0, W−1] × [0, H−1]`).
fn bilinear_jet(m: &PointMap, x: f32, y: f32) -> Option<([f32; 3], [f32; 3], [f32; 3])> {
    let x0 = (x.floor() as usize).min(m.width.saturating_sub(2));
    let y0 = (y.floor() as usize).min(m.height.saturating_sub(2));
    let (x1, y1) = ((x0 + 1).min(m.width - 1), (y0 + 1).min(m.height - 1));
    let (fx, fy) = (x - x0 as f32, y - y0 as f32);
    let (a, b, c, d) = (m.get(x0, y0), m.get(x1, y0), m.get(x0, y1), m.get(x1, y1));
    let mut v = [0f32; 3];
    let mut dx = [0f32; 3];
    let mut dy = [0f32; 3];
    for k in 0..3 {
        v[k] = a[k] * (1.0 - fx) * (1.0 - fy) + b[k] * fx * (1.0 - fy) + c[k] * (1.0 - fx) * fy + d[k] * fx * fy;
        dx[k] = (b[k] - a[k]) * (1.0 - fy) + (d[k] - c[k]) * fy;
        dy[k] = (c[k] - a[k]) * (1.0 - fx) + (d[k] - b[k]) * fx;
    }
    (is_finite3(&v) && is_finite3(&dx) && is_finite3(&dy)).then_some((v, dx, dy))
}

/// Sub-pixel offset in `[-1, 1]²` around target pixel `(tx, ty)` whose bilinear point is nearest
/// to `q` (`dist_sq` = squared distance of the pixel's own point), with its squared distance;
/// `[0, 0]` and `dist_sq` when nothing is nearer.
fn refine(targets: &PointMap, tx: usize, ty: usize, q: &[f32; 3], dist_sq: f32) -> ([f32; 2], f32) {
    if targets.width < 2 || targets.height < 2 {
        return ([0.0; 2], dist_sq);
    }
    let (txf, tyf) = (tx as f32, ty as f32);
    let (lo_x, hi_x) = ((txf - 1.0).max(0.0), (txf + 1.0).min((targets.width - 1) as f32));
    let (lo_y, hi_y) = ((tyf - 1.0).max(0.0), (tyf + 1.0).min((targets.height - 1) as f32));
    let dot = |a: &[f32; 3], b: &[f32; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let (mut x, mut y) = (txf, tyf);
    let mut best = ([0f32; 2], dist_sq);
    for _ in 0..5 {
        let Some((p, jx, jy)) = bilinear_jet(targets, x, y) else { break };
        let r = [q[0] - p[0], q[1] - p[1], q[2] - p[2]];
        let err = dot(&r, &r);
        if err < best.1 {
            best = ([x - txf, y - tyf], err);
        }
        let (a11, a12, a22) = (dot(&jx, &jx), dot(&jx, &jy), dot(&jy, &jy));
        let (b1, b2) = (dot(&jx, &r), dot(&jy, &r));
        let det = a11 * a22 - a12 * a12;
        if det.is_nan() || det <= 1e-9 * a11 * a22 {
            break;
        }
        x = (x + (a22 * b1 - a12 * b2) / det).clamp(lo_x, hi_x);
        y = (y + (a11 * b2 - a12 * b1) / det).clamp(lo_y, hi_y);
    }
    best
}

const RY: usize = 15;
const YG: usize = 6;
const GC: usize = 4;
const CB: usize = 11;
const BM: usize = 13;
const MR: usize = 6;
const NCOLS: usize = RY + YG + GC + CB + BM + MR;

/// The 55 wheel colours, in [0, 255].
fn colour_wheel() -> [[f32; 3]; NCOLS] {
    let mut wheel = [[0f32; 3]; NCOLS];
    let ramp = |i: usize, n: usize| (255.0 * i as f32 / n as f32).floor();
    let mut c = 0;
    for i in 0..RY {
        wheel[c] = [255.0, ramp(i, RY), 0.0];
        c += 1;
    }
    for i in 0..YG {
        wheel[c] = [255.0 - ramp(i, YG), 255.0, 0.0];
        c += 1;
    }
    for i in 0..GC {
        wheel[c] = [0.0, 255.0, ramp(i, GC)];
        c += 1;
    }
    for i in 0..CB {
        wheel[c] = [0.0, 255.0 - ramp(i, CB), 255.0];
        c += 1;
    }
    for i in 0..BM {
        wheel[c] = [ramp(i, BM), 0.0, 255.0];
        c += 1;
    }
    for i in 0..MR {
        wheel[c] = [255.0, 0.0, 255.0 - ramp(i, MR)];
        c += 1;
    }
    wheel
}

/// Largest finite flow magnitude (0 when none).
pub fn max_magnitude(flow: &FlowMap) -> f32 {
    flow.data.iter().filter(|v| is_finite2(v)).map(|v| v[0].hypot(v[1])).fold(0.0, f32::max)
}

/// RGB8 picture of a flow (`H·W·3` bytes). `max_radius` = the magnitude shown fully saturated;
/// `None` = the flow's own maximum.
pub fn flow_to_rgb(flow: &FlowMap, max_radius: Option<f32>) -> Vec<u8> {
    let wheel = colour_wheel();
    let rad_max = max_radius.unwrap_or_else(|| max_magnitude(flow)).max(1e-5);
    let mut out = Vec::with_capacity(flow.len() * 3);
    for v in &flow.data {
        if !is_finite2(v) {
            out.extend([0, 0, 0]);
            continue;
        }
        let (u, w) = (v[0] / rad_max, v[1] / rad_max);
        let rad = u.hypot(w);
        let a = (-w).atan2(-u) / std::f32::consts::PI;
        let fk = (a + 1.0) / 2.0 * (NCOLS - 1) as f32;
        let k0 = (fk.floor() as usize).min(NCOLS - 1);
        let k1 = (k0 + 1) % NCOLS;
        let f = fk - k0 as f32;
        for (c0, c1) in wheel[k0].iter().zip(&wheel[k1]) {
            let col = ((1.0 - f) * c0 + f * c1) / 255.0;
            let col = if rad <= 1.0 { 1.0 - rad * (1.0 - col) } else { col * 0.75 };
            out.push((255.0 * col).floor().clamp(0.0, 255.0) as u8);
        }
    }
    out
}

/// One flow arrow, from a pixel centre to where its flow points (pixels).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Arrow {
    pub from: [f32; 2],
    pub to: [f32; 2],
}

/// Arrows on a grid every `step` pixels (first at `step / 2`), skipping unknown flow.
pub fn flow_arrows(flow: &FlowMap, step: usize) -> Vec<Arrow> {
    let step = step.max(1);
    let mut out = Vec::new();
    for y in (step / 2..flow.height).step_by(step) {
        for x in (step / 2..flow.width).step_by(step) {
            let v = flow.get(x, y);
            if is_finite2(v) {
                let from = [x as f32, y as f32];
                out.push(Arrow { from, to: [from[0] + v[0], from[1] + v[1]] });
            }
        }
    }
    out
}
