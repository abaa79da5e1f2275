//! Rigid registration of a run's view-2 pointmap onto its view-1 pointmap (point-to-plane ICP).
//!
//! A network places view 2's points in view 1's frame with a rigid error of its own: a fraction
//! of a degree turns the whole view-2 cloud about camera 1, so static surfaces seen by both views
//! lie side by side instead of on each other (0.4° is 1.7 px at the edge of a 256-px image). The
//! nearest-neighbour flows and the test "can camera 1 see this point" both inherit that offset:
//! it doubles the flows' noise and moves every occlusion outline by a pixel or two. So before
//! anything else the analysis moves view 2's points by the rigid motion that puts them on view
//! 1's surfaces.
//!
//! How: [`ICP_ROUNDS`] rounds of nearest-neighbour matching (the pointmap flow's own matches)
//! followed by a linearised point-to-plane fit, `Σ w·((R p + t − q)·n / |q|)²` over confident
//! view-2 points `p` matched to view-1 points `q` with surface normal `n` — divided by `|q|` so
//! that the fit is scale-free and near and far points count alike. Weights are Huber's on the
//! residuals' MAD, and residuals beyond [`REJECT_MADS`] MADs are dropped: a point that moves
//! under plain DUSt3R semantics, an outlier, or a mismatch at a silhouette does not pull the fit.
//! Point-to-plane lets points slide along surfaces, so one matching round gets most of the way; a
//! direction that no surface constrains (a single plane's in-plane motions) is held at zero by
//! a small damping. A fit that would move the cloud by more than [`MAX_STEP_DEG`] or
//! [`MAX_STEP_REL`] of its median depth is not a correction of a network's placement error but a
//! failure of the fit, and is not applied.

use nalgebra::{Isometry3, Matrix6, Translation3, UnitQuaternion, Vector3, Vector6};

use super::flow::pointmap_matches;
use super::map::{Map, PointMap, is_finite3};
use super::masks::BEHIND_MARGIN;

/// Matching + fitting rounds.
pub const ICP_ROUNDS: usize = 2;
/// Reweighting steps of each round's fit.
const IRLS_STEPS: usize = 4;
/// Residuals farther than this many MADs (×1.4826) from zero leave the fit.
pub const REJECT_MADS: f64 = 4.0;
/// Huber's corner, in the same units.
const HUBER_MADS: f64 = 1.5;
/// The largest rotation a registration may apply, degrees.
pub const MAX_STEP_DEG: f64 = 5.0;
/// The largest translation, as a fraction of the median distance of the fixed points.
pub const MAX_STEP_REL: f64 = 0.1;
/// Fewer matched points than this and nothing is fitted.
const MIN_POINTS: usize = 50;

/// The rigid motion that puts `moving`'s points selected by `keep` onto `fixed`'s surfaces
/// (module doc); the identity when it cannot be fitted.
pub fn register_onto(moving: &PointMap, fixed: &PointMap, keep: &[bool]) -> Isometry3<f64> {
    let normals = surface_normals(fixed);
    let mut pose = Isometry3::identity();
    let mut current = moving.clone();
    for _ in 0..ICP_ROUNDS {
        let matches = pointmap_matches(&current, fixed, false);
        let rows: Vec<Row> = (0..current.data.len())
            .filter(|&i| keep[i] && is_finite3(&current.data[i]))
            .filter_map(|i| {
                let j = matches.nearest.data[i]?;
                let n = normals.data[j];
                is_finite3(&n).then(|| Row::new(current.data[i], fixed.data[j], n))
            })
            .collect();
        let Some(step) = fit(&rows) else { break };
        pose = step * pose;
        current = moving.transformed(&pose);
    }
    if plausible(&pose, fixed) { pose } else { Isometry3::identity() }
}

fn plausible(pose: &Isometry3<f64>, fixed: &PointMap) -> bool {
    let mut dist: Vec<f64> = fixed.data.iter().filter(|p| is_finite3(p)).map(|p| Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64).norm()).collect();
    if dist.is_empty() {
        return false;
    }
    let mid = dist.len() / 2;
    let median = *dist.select_nth_unstable_by(mid, f64::total_cmp).1;
    pose.rotation.angle().to_degrees() <= MAX_STEP_DEG && pose.translation.vector.norm() <= MAX_STEP_REL * median
}

/// One matched point: the fit's Jacobian row and right-hand side.
struct Row {
    jacobian: Vector6<f64>,
    residual: f64,
}

impl Row {
    fn new(p: [f32; 3], q: [f32; 3], n: [f32; 3]) -> Self {
        let v = |a: [f32; 3]| Vector3::new(a[0] as f64, a[1] as f64, a[2] as f64);
        let (p, q, n) = (v(p), v(q), v(n));
        let scale = 1.0 / q.norm().max(1e-12);
        // (R p + t − q)·n with R ≈ I + [ω]×: (p − q)·n + ω·(p × n) + t·n.
        let pn = p.cross(&n);
        let jacobian = Vector6::new(pn.x, pn.y, pn.z, n.x, n.y, n.z) * scale;
        Self { jacobian, residual: (p - q).dot(&n) * scale }
    }
}

/// The robust linearised fit of one round; `None` with too few points.
fn fit(rows: &[Row]) -> Option<Isometry3<f64>> {
    if rows.len() < MIN_POINTS {
        return None;
    }
    let mut x = Vector6::zeros();
    for _ in 0..IRLS_STEPS {
        let mut r: Vec<f64> = rows.iter().map(|row| (row.residual + row.jacobian.dot(&x)).abs()).collect();
        let mid = r.len() / 2;
        let sigma = 1.4826 * *r.select_nth_unstable_by(mid, f64::total_cmp).1;
        if !(sigma > 0.0) {
            break;
        }
        let (mut a, mut b) = (Matrix6::zeros(), Vector6::zeros());
        for row in rows {
            let e = (row.residual + row.jacobian.dot(&x)).abs();
            if e > REJECT_MADS * sigma {
                continue;
            }
            let w = if e <= HUBER_MADS * sigma { 1.0 } else { HUBER_MADS * sigma / e };
            a += w * row.jacobian * row.jacobian.transpose();
            b -= w * row.residual * row.jacobian;
        }
        // Damping holds directions no surface constrains at zero.
        let damping = 1e-6 * a.trace() / 6.0;
        a += Matrix6::identity() * damping.max(1e-300);
        x = a.cholesky()?.solve(&b);
    }
    let rotation = UnitQuaternion::from_scaled_axis(Vector3::new(x[0], x[1], x[2]));
    Some(Isometry3::from_parts(Translation3::new(x[3], x[4], x[5]), rotation))
}

/// Unit normal of each point's surface from its four neighbours (central differences); NaN at
/// image borders, beside missing points and across depth edges (a neighbour farther than
/// [`BEHIND_MARGIN`] in relative distance), where the pointmap has no one surface.
pub fn surface_normals(points: &PointMap) -> PointMap {
    let (w, h) = (points.width, points.height);
    let nan = [f32::NAN; 3];
    let v = |x: usize, y: usize| {
        let p = points.get(x, y);
        Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64)
    };
    Map::from_fn(w, h, |x, y| {
        if x == 0 || y == 0 || x + 1 == w || y + 1 == h {
            return nan;
        }
        let c = v(x, y);
        let around = [v(x - 1, y), v(x + 1, y), v(x, y - 1), v(x, y + 1)];
        let len = c.norm();
        if !(len.is_finite() && len > 0.0) || around.iter().any(|a| !a.norm().is_finite() || (a.norm() - len).abs() > BEHIND_MARGIN as f64 * len) {
            return nan;
        }
        let n = (around[1] - around[0]).cross(&(around[3] - around[2]));
        let norm = n.norm();
        if !(norm > 0.0) {
            return nan;
        }
        let n = n / norm;
        [n.x as f32, n.y as f32, n.z as f32]
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A box-shaped room (back wall, floor, a side wall) seen from the origin.
    fn room(w: usize, h: usize) -> PointMap {
        let f = 0.9 * w as f64;
        Map::from_fn(w, h, |x, y| {
            let d = Vector3::new((x as f64 - w as f64 / 2.0) / f, (y as f64 - h as f64 / 2.0) / f, 1.0);
            let hits = [5.0 / d.z, if d.y > 0.0 { 1.2 / d.y } else { f64::INFINITY }, if d.x > 0.0 { 1.5 / d.x } else { f64::INFINITY }];
            let s = hits.into_iter().fold(f64::INFINITY, f64::min);
            let p = d * s;
            [p.x as f32, p.y as f32, p.z as f32]
        })
    }

    #[test]
    fn a_rotated_copy_is_put_back() {
        let fixed = room(96, 72);
        let error = Isometry3::from_parts(Translation3::new(0.01, -0.02, 0.015), UnitQuaternion::from_scaled_axis(Vector3::new(0.004, -0.006, 0.003)));
        let moving = fixed.transformed(&error);
        let keep = vec![true; moving.len()];
        let found = register_onto(&moving, &fixed, &keep);
        let residual = found * error;
        // Two rounds of a linearised fit on exact surfaces leave a hair of the 0.45° error.
        assert!(residual.rotation.angle().to_degrees() < 0.01, "{}", residual.rotation.angle().to_degrees());
        assert!(residual.translation.vector.norm() < 1e-3, "{}", residual.translation.vector.norm());
    }

    #[test]
    fn points_that_moved_do_not_pull_the_fit() {
        // A tenth of the view (a block of rows, as an object would be) moved 0.3 units towards
        // the camera, as plain DUSt3R places a moving object; the rest carries a rigid error.
        let fixed = room(96, 72);
        let error = Isometry3::from_parts(Translation3::new(0.0, 0.01, 0.0), UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.005, 0.0)));
        let mut moving = fixed.transformed(&error);
        for p in &mut moving.data[30 * 96..37 * 96] {
            p[2] -= 0.3;
        }
        let found = register_onto(&moving, &fixed, &vec![true; moving.len()]);
        let residual = found * error;
        assert!(residual.rotation.angle().to_degrees() < 0.02, "{}", residual.rotation.angle().to_degrees());
        assert!(residual.translation.vector.norm() < 2e-3, "{}", residual.translation.vector.norm());
    }
}
