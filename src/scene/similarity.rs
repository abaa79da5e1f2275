//! Similarity transforms (`x ↦ s·R·x + t`), the confidence-weighted Umeyama fit of one point set
//! onto another, and the small encodings upstream's aligner stores its parameters in.
//!
//! [`umeyama`] is the closed form of `argmin Σ w_k ‖s R x_k + t − y_k‖²` (Umeyama 1991; roma's
//! `rigid_points_registration(x, y, weights, compute_scaling=True)`): weights normalised to sum 1,
//! weighted means, `H = Σ w (y − ȳ)(x − x̄)ᵀ = U S Vᵀ`, `R = U diag(1, 1, det(U Vᵀ)) Vᵀ`,
//! `s = tr(S diag(1, 1, d)) / Σ w ‖x − x̄‖²`, `t = ȳ − s R x̄`. Points with a non-finite
//! coordinate or a weight ≤ 0 (or non-finite) are left out.

use nalgebra::{Isometry3, Matrix3, Matrix4, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// `x ↦ scale · rotation · x + translation`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Similarity {
    pub scale: f64,
    pub rotation: UnitQuaternion<f64>,
    pub translation: Vector3<f64>,
}

impl Similarity {
    pub fn identity() -> Self {
        Self { scale: 1.0, rotation: UnitQuaternion::identity(), translation: Vector3::zeros() }
    }

    pub fn apply(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.scale * (self.rotation * p) + self.translation
    }

    pub fn apply_f32(&self, p: &[f32; 3]) -> [f32; 3] {
        let q = self.apply(&Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64));
        [q.x as f32, q.y as f32, q.z as f32]
    }

    /// The rigid part (rotation and translation, scale dropped).
    pub fn rigid(&self) -> Isometry3<f64> {
        Isometry3::from_parts(Translation3::from(self.translation), self.rotation)
    }

    pub fn inverse(&self) -> Self {
        let rotation = self.rotation.inverse();
        let scale = 1.0 / self.scale;
        Self { scale, rotation, translation: -(scale * (rotation * self.translation)) }
    }

    /// `self ∘ other` (apply `other` first).
    pub fn compose(&self, other: &Similarity) -> Self {
        Self {
            scale: self.scale * other.scale,
            rotation: self.rotation * other.rotation,
            translation: self.apply(&other.translation),
        }
    }

    pub fn matrix(&self) -> Matrix4<f64> {
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(&(self.rotation.to_rotation_matrix().matrix() * self.scale));
        m.fixed_view_mut::<3, 1>(0, 3).copy_from(&self.translation);
        m
    }
}

/// The weighted similarity taking `src[k]` onto `dst[k]` (see the module doc). `None` with fewer
/// than 3 usable points, all of them at one place, or a non-finite result.
pub fn umeyama(src: &[[f32; 3]], dst: &[[f32; 3]], weights: Option<&[f32]>) -> Option<Similarity> {
    let v = |p: &[f32; 3]| Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
    umeyama_by(src.len().min(dst.len()), |k| (v(&src[k]), v(&dst[k]), weights.map_or(1.0, |w| w[k] as f64)))
}

/// [`umeyama`] on f64 points, unweighted (trajectories: rounding to f32 would show in an ATE).
pub fn umeyama_f64(src: &[Vector3<f64>], dst: &[Vector3<f64>]) -> Option<Similarity> {
    umeyama_by(src.len().min(dst.len()), |k| (src[k], dst[k], 1.0))
}

/// The fit over points `0..n`, each given as `(src, dst, weight)`.
fn umeyama_by(n: usize, point: impl Fn(usize) -> (Vector3<f64>, Vector3<f64>, f64)) -> Option<Similarity> {
    let usable = |k: usize| {
        let (x, y, w) = point(k);
        (w > 0.0 && w.is_finite() && x.iter().chain(y.iter()).all(|c| c.is_finite())).then_some((x, y, w))
    };
    let (mut sw, mut mx, mut my, mut count) = (0.0, Vector3::zeros(), Vector3::zeros(), 0usize);
    for k in 0..n {
        if let Some((x, y, w)) = usable(k) {
            sw += w;
            mx += w * x;
            my += w * y;
            count += 1;
        }
    }
    if count < 3 || sw <= 0.0 {
        return None;
    }
    let (mx, my) = (mx / sw, my / sw);
    let (mut h, mut var) = (Matrix3::zeros(), 0.0);
    for k in 0..n {
        if let Some((x, y, w)) = usable(k) {
            let (dx, dy) = (x - mx, y - my);
            h += (w / sw) * dy * dx.transpose();
            var += (w / sw) * dx.norm_squared();
        }
    }
    if var <= 0.0 {
        return None;
    }
    let svd = h.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let d = (u * vt).determinant().signum();
    let flip = Vector3::new(1.0, 1.0, d);
    let r = u * Matrix3::from_diagonal(&flip) * vt;
    let scale = svd.singular_values.component_mul(&flip).sum() / var;
    let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    let translation = my - scale * (rotation * mx);
    let sim = Similarity { scale, rotation, translation };
    (scale.is_finite() && scale > 0.0 && translation.iter().all(|c| c.is_finite())).then_some(sim)
}

/// A rigid pose from a 4×4 matrix (rotation re-orthonormalised); `None` when not finite.
pub fn isometry_from_matrix(m: &Matrix4<f64>) -> Option<Isometry3<f64>> {
    if !m.iter().all(|v| v.is_finite()) {
        return None;
    }
    let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
    let rotation = UnitQuaternion::from_matrix(&r);
    Some(Isometry3::from_parts(Translation3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]), rotation))
}

/// Transform a point by an isometry, in f32 storage.
pub fn transform_f32(pose: &Isometry3<f64>, p: &[f32; 3]) -> [f32; 3] {
    let q = pose.transform_point(&Point3::new(p[0] as f64, p[1] as f64, p[2] as f64));
    [q.x as f32, q.y as f32, q.z as f32]
}

/// Upstream's translation encoding: `sign(x)·ln(1 + |x|)`.
pub fn signed_log1p(x: f64) -> f64 {
    x.signum() * x.abs().ln_1p()
}

/// Inverse of [`signed_log1p`]: `sign(x)·(e^|x| − 1)`.
pub fn signed_expm1(x: f64) -> f64 {
    x.signum() * x.abs().exp_m1()
}

/// A quaternion as `[x, y, z, w]` (roma's XYZW order).
pub fn quat_xyzw(q: &UnitQuaternion<f64>) -> [f64; 4] {
    let c = q.coords;
    [c.x, c.y, c.z, c.w]
}

/// `[x, y, z, w]` (any norm) normalised to a unit quaternion.
pub fn quat_from_xyzw(q: &[f64; 4]) -> UnitQuaternion<f64> {
    UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[3], q[0], q[1], q[2]))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lcg(seed: &mut u64) -> f64 {
        *seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (*seed >> 11) as f64 / (1u64 << 53) as f64
    }

    #[test]
    fn umeyama_recovers_a_similarity_and_ignores_zero_weights() {
        let truth = Similarity {
            scale: 2.5,
            rotation: UnitQuaternion::from_euler_angles(0.3, -0.7, 1.1),
            translation: Vector3::new(1.0, -2.0, 0.5),
        };
        let mut seed = 7;
        let src: Vec<[f32; 3]> = (0..200).map(|_| [lcg(&mut seed) as f32, lcg(&mut seed) as f32 * 2.0, 3.0 + lcg(&mut seed) as f32]).collect();
        let mut dst: Vec<[f32; 3]> = src.iter().map(|p| truth.apply_f32(p)).collect();
        let mut w = vec![1f32; src.len()];
        // Wild points with zero weight, and a non-finite one, must not matter.
        for k in 0..20 {
            dst[k] = [100.0, -50.0, 7.0];
            w[k] = 0.0;
        }
        dst[30] = [f32::NAN, 0.0, 0.0];
        let fit = umeyama(&src, &dst, Some(&w)).unwrap();
        assert!((fit.scale - truth.scale).abs() < 1e-5, "{}", fit.scale);
        assert!(fit.rotation.angle_to(&truth.rotation) < 1e-5);
        assert!((fit.translation - truth.translation).norm() < 1e-4);
        // Weighted: halving the weight of half the (consistent) points changes nothing.
        let w2: Vec<f32> = (0..src.len()).map(|k| if k < 20 { 0.0 } else if k % 2 == 0 { 0.5 } else { 2.0 }).collect();
        let fit2 = umeyama(&src, &dst, Some(&w2)).unwrap();
        assert!((fit2.scale - truth.scale).abs() < 1e-5);
    }

    #[test]
    fn umeyama_minimises_the_weighted_squared_error() {
        // Noisy data: the fit must beat small perturbations of itself.
        let mut seed = 3;
        let src: Vec<[f32; 3]> = (0..100).map(|_| [lcg(&mut seed) as f32, lcg(&mut seed) as f32, lcg(&mut seed) as f32]).collect();
        let dst: Vec<[f32; 3]> = src.iter().map(|p| [p[1] * 1.5 + 0.1 * lcg(&mut seed) as f32, -p[0] * 1.5, p[2] * 1.5 + 0.3]).collect();
        let w: Vec<f32> = (0..100).map(|_| 0.5 + lcg(&mut seed) as f32).collect();
        let cost = |s: &Similarity| -> f64 {
            src.iter().zip(&dst).zip(&w).map(|((a, b), &w)| {
                let p = s.apply(&Vector3::new(a[0] as f64, a[1] as f64, a[2] as f64));
                w as f64 * (p - Vector3::new(b[0] as f64, b[1] as f64, b[2] as f64)).norm_squared()
            }).sum()
        };
        let fit = umeyama(&src, &dst, Some(&w)).unwrap();
        let c0 = cost(&fit);
        for d in [1e-3, -1e-3] {
            let mut s = fit;
            s.scale *= 1.0 + d;
            assert!(cost(&s) > c0);
            let mut s = fit;
            s.rotation = UnitQuaternion::from_euler_angles(d, 0.0, 0.0) * s.rotation;
            assert!(cost(&s) > c0);
            let mut s = fit;
            s.translation.y += d;
            assert!(cost(&s) > c0);
        }
    }

    #[test]
    fn umeyama_refuses_degenerate_input() {
        let p = vec![[1f32, 2.0, 3.0]; 10];
        assert!(umeyama(&p, &p, None).is_none());
        assert!(umeyama(&p[..2], &p[..2], None).is_none());
    }

    #[test]
    fn compose_inverse_and_encodings() {
        let a = Similarity { scale: 0.5, rotation: UnitQuaternion::from_euler_angles(0.1, 0.2, 0.3), translation: Vector3::new(1.0, 2.0, 3.0) };
        let b = Similarity { scale: 3.0, rotation: UnitQuaternion::from_euler_angles(-0.4, 0.0, 0.9), translation: Vector3::new(-1.0, 0.0, 0.5) };
        let p = Vector3::new(0.3, -0.2, 4.0);
        assert!((a.compose(&b).apply(&p) - a.apply(&b.apply(&p))).norm() < 1e-12);
        assert!((a.inverse().apply(&a.apply(&p)) - p).norm() < 1e-12);
        assert!((a.matrix() * p.push(1.0)).xyz().metric_distance(&a.apply(&p)) < 1e-12);
        for x in [-3.0, -0.2, 0.0, 0.7, 12.0] {
            assert!((signed_expm1(signed_log1p(x)) - x).abs() < 1e-12);
        }
        let q = UnitQuaternion::from_euler_angles(0.5, -0.1, 2.0);
        assert!(quat_from_xyzw(&quat_xyzw(&q)).angle_to(&q) < 1e-12);
        let iso = a.rigid();
        assert!(isometry_from_matrix(&iso.to_homogeneous()).unwrap().translation.vector.metric_distance(&iso.translation.vector) < 1e-12);
    }
}
