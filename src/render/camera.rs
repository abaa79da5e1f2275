//! The orbit camera of the 3D view, in the networks' camera convention (OpenCV: x right, y down,
//! z forward).
//!
//! How it works: the eye sits `distance` away from `target` along the direction given by `yaw`
//! (about the vertical axis) and `pitch`; yaw = pitch = 0 looks along +z like view 1's camera.
//! `view_proj` is a right-handed look-at with up = -y, times a perspective with wgpu's 0..1 depth.

use glam::{Mat4, Vec3, Vec4, Vec4Swizzles};

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OrbitCamera {
    pub target: Vec3,
    /// Radians, about the vertical axis.
    pub yaw: f32,
    /// Radians, positive looks down from above; kept within ±89°.
    pub pitch: f32,
    pub distance: f32,
    /// Vertical field of view, radians.
    pub fov_y: f32,
}

impl Default for OrbitCamera {
    fn default() -> Self {
        Self { target: Vec3::new(0.0, 0.0, 1.0), yaw: 0.0, pitch: 0.0, distance: 2.5, fov_y: 50f32.to_radians() }
    }
}

/// Centre and radius of a point cloud, what "fit" and `--camera ... DIST` are relative to.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Bounds {
    pub center: Vec3,
    pub radius: f32,
}

const MAX_PITCH: f32 = 89f32 * std::f32::consts::PI / 180.0;

impl OrbitCamera {
    /// The camera that looks at `bounds` from yaw/pitch (degrees) at `dist_radii` radii.
    pub fn looking_at(bounds: Bounds, yaw_deg: f32, pitch_deg: f32, dist_radii: f32) -> Self {
        Self {
            target: bounds.center,
            yaw: yaw_deg.to_radians(),
            pitch: pitch_deg.to_radians().clamp(-MAX_PITCH, MAX_PITCH),
            distance: (dist_radii * bounds.radius).max(1e-4),
            ..Self::default()
        }
    }

    /// Keep the angles, frame the whole cloud.
    pub fn fit(&mut self, bounds: Bounds) {
        self.target = bounds.center;
        self.distance = bounds.radius / (self.fov_y * 0.5).sin() * 1.05;
    }

    pub fn forward(&self) -> Vec3 {
        let (sy, cy) = self.yaw.sin_cos();
        let (sp, cp) = self.pitch.sin_cos();
        Vec3::new(cp * sy, sp, cp * cy)
    }

    pub fn eye(&self) -> Vec3 {
        self.target - self.forward() * self.distance
    }

    /// Screen right and screen down in world space.
    fn basis(&self) -> (Vec3, Vec3) {
        let f = self.forward();
        let right = f.cross(Vec3::NEG_Y).normalize_or_zero();
        let right = if right == Vec3::ZERO { Vec3::X } else { right };
        (right, f.cross(right).normalize_or_zero())
    }

    pub fn view_proj(&self, aspect: f32) -> Mat4 {
        let near = (self.distance * 0.01).max(1e-4);
        let far = self.distance * 20.0 + 10.0;
        perspective_rh(self.fov_y, aspect.max(1e-3), near, far) * look_at_rh(self.eye(), self.target, Vec3::NEG_Y)
    }

    /// Orbit by a mouse drag of `(dx, dy)` points.
    pub fn orbit(&mut self, dx: f32, dy: f32) {
        self.yaw -= dx * 0.008;
        self.pitch = (self.pitch + dy * 0.008).clamp(-MAX_PITCH, MAX_PITCH);
    }

    /// Pan by a mouse drag of `(dx, dy)` points in a view `height` points tall.
    pub fn pan(&mut self, dx: f32, dy: f32, height: f32) {
        let (right, down) = self.basis();
        let per_point = 2.0 * self.distance * (self.fov_y * 0.5).tan() / height.max(1.0);
        self.target -= (right * dx + down * dy) * per_point;
    }

    /// Zoom by a factor (> 1 moves closer).
    pub fn zoom(&mut self, factor: f32) {
        if factor.is_finite() && factor > 0.0 {
            self.distance = (self.distance / factor).max(1e-4);
        }
    }
}

/// Right-handed view matrix: the camera looks down -z in view space.
fn look_at_rh(eye: Vec3, center: Vec3, up: Vec3) -> Mat4 {
    let f = (center - eye).normalize();
    let s = f.cross(up).normalize();
    let u = s.cross(f);
    Mat4::from_cols(
        Vec4::new(s.x, u.x, -f.x, 0.0),
        Vec4::new(s.y, u.y, -f.y, 0.0),
        Vec4::new(s.z, u.z, -f.z, 0.0),
        Vec4::new(-s.dot(eye), -u.dot(eye), f.dot(eye), 1.0),
    )
}

/// Right-handed perspective with wgpu's 0..1 depth range.
fn perspective_rh(fov_y: f32, aspect: f32, near: f32, far: f32) -> Mat4 {
    let h = 1.0 / (fov_y * 0.5).tan();
    let r = far / (near - far);
    Mat4::from_cols(
        Vec4::new(h / aspect, 0.0, 0.0, 0.0),
        Vec4::new(0.0, h, 0.0, 0.0),
        Vec4::new(0.0, 0.0, r, -1.0),
        Vec4::new(0.0, 0.0, r * near, 0.0),
    )
}

/// World point → (screen position in pixels from the viewport's top-left, clip depth), or None
/// behind the camera.
pub fn project(view_proj: &Mat4, p: Vec3, size: [f32; 2]) -> Option<([f32; 2], f32)> {
    let c = *view_proj * p.extend(1.0);
    if c.w <= 1e-6 {
        return None;
    }
    let ndc = c.xyz() / c.w;
    if !(0.0..=1.0).contains(&ndc.z) {
        return None;
    }
    Some(([(ndc.x * 0.5 + 0.5) * size[0], (0.5 - ndc.y * 0.5) * size[1]], ndc.z))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_orbit_looks_along_plus_z_with_y_down() {
        let cam = OrbitCamera::looking_at(Bounds { center: Vec3::new(0.0, 0.0, 5.0), radius: 1.0 }, 0.0, 0.0, 2.0);
        let vp = cam.view_proj(1.0);
        let size = [100.0, 100.0];
        let (c, _) = project(&vp, Vec3::new(0.0, 0.0, 5.0), size).unwrap();
        assert!((c[0] - 50.0).abs() < 1e-3 && (c[1] - 50.0).abs() < 1e-3);
        // +x is to the right and +y (down in OpenCV) is lower on screen, as in the image.
        let (r, _) = project(&vp, Vec3::new(0.5, 0.0, 5.0), size).unwrap();
        let (d, _) = project(&vp, Vec3::new(0.0, 0.5, 5.0), size).unwrap();
        assert!(r[0] > 55.0 && (r[1] - 50.0).abs() < 1e-3, "{r:?}");
        assert!(d[1] > 55.0 && (d[0] - 50.0).abs() < 1e-3, "{d:?}");
        assert!(project(&vp, Vec3::new(0.0, 0.0, 1.0), size).is_none(), "behind the eye");
    }

    #[test]
    fn pan_moves_the_target_with_the_drag() {
        let mut cam = OrbitCamera::default();
        let before = cam.target;
        cam.pan(10.0, 0.0, 100.0);
        // Dragging right moves the scene right: the target moves left (-x).
        assert!(cam.target.x < before.x);
    }
}
