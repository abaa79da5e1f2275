//! Our synthetic dynamic scene: a textured room (back wall, floor, left wall, a box) and a
//! textured sphere that moves and spins between the two frames, seen by a camera that moves too.
//! Everything is ray-cast through pixel centres, so the ground truth is exact: depth (camera z),
//! intrinsics (upstream's principal point `(W/2, H/2)`), world → camera poses, forward and
//! backward flow (defined on every pixel, occluded or not, as Sintel's), the true dynamic mask
//! (pixels that see the sphere) and the true occlusion mask (pixels whose surface point, moved to
//! the other frame's time, is outside the other image or hidden there by a nearer surface).
//! Images are rendered with 2×2 supersampling and Lambert shading; only they are approximate.
//!
//! World frame: x right, y down (the floor is at y = +1.6), z forward.

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};

use std::path::Path;

use super::camera::Intrinsics;
use super::formats::{GtFile, write_gt, write_rgb_png};
use super::map::{FlowMap, Map, Mask, ScalarMap, inside};
use super::sdap::GroundTruth;
use crate::error::{Error, Result};

/// What varies between generated pairs.
#[derive(Clone, Debug)]
pub struct SceneParams {
    pub width: usize,
    pub height: usize,
    /// Focal of both cameras, pixels.
    pub focal: f64,
    /// Camera 2's centre minus camera 1's, world units.
    pub camera_shift: [f64; 3],
    /// Camera 2's rotation relative to camera 1 (roll, pitch, yaw about the camera's z, x, y), degrees.
    pub camera_turn_deg: [f64; 3],
    /// Sphere centre at time 1 and its displacement by time 2, world units.
    pub sphere_centre: [f64; 3],
    pub sphere_radius: f64,
    pub sphere_motion: [f64; 3],
    /// Sphere spin about the world y axis between the frames, degrees.
    pub sphere_spin_deg: f64,
    /// Texture variation.
    pub seed: u32,
}

impl Default for SceneParams {
    fn default() -> Self {
        Self {
            width: 256,
            height: 192,
            focal: 230.0,
            camera_shift: [0.3, -0.03, 0.0],
            camera_turn_deg: [0.8, -0.5, 2.5],
            sphere_centre: [-0.8, 0.4, 4.4],
            sphere_radius: 1.0,
            sphere_motion: [0.7, -0.1, -0.2],
            sphere_spin_deg: 15.0,
            seed: 1,
        }
    }
}

impl SceneParams {
    /// A few distinct pairs for the sample assets (`i` wraps).
    pub fn preset(i: usize) -> Self {
        let base = Self::default();
        match i % 3 {
            0 => base,
            1 => Self {
                camera_shift: [-0.3, 0.0, 0.3],
                camera_turn_deg: [-0.5, 0.6, 2.5],
                sphere_centre: [0.9, 0.2, 5.0],
                sphere_radius: 1.0,
                sphere_motion: [-0.5, 0.2, 0.1],
                sphere_spin_deg: -20.0,
                seed: 2,
                ..base
            },
            _ => Self {
                camera_shift: [0.1, 0.05, -0.35],
                camera_turn_deg: [1.5, 1.0, -1.5],
                sphere_centre: [0.0, 0.6, 3.8],
                sphere_radius: 0.75,
                sphere_motion: [0.0, -0.45, 0.3],
                sphere_spin_deg: 30.0,
                seed: 3,
                ..base
            },
        }
    }
}

/// A generated pair with its ground truth.
#[derive(Clone, Debug)]
pub struct SyntheticPair {
    pub params: SceneParams,
    /// RGB8, `H·W·3` bytes each.
    pub image1: Vec<u8>,
    pub image2: Vec<u8>,
    /// Depths, cameras, poses and both flows (`flow21` always present).
    pub gt: GroundTruth,
    /// Pixels that see the moving sphere.
    pub dyn1: Mask,
    pub dyn2: Mask,
    /// Pixels whose point is not visible in the other frame.
    pub occ1: Mask,
    pub occ2: Mask,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Surface {
    BackWall,
    Floor,
    LeftWall,
    Box,
    Sphere,
}

struct Hit {
    /// Ray parameter (the ray direction has camera z = 1, so this is the camera depth).
    t: f64,
    point: Vector3<f64>,
    normal: Vector3<f64>,
    surface: Surface,
}

const BACK_Z: f64 = 9.0;
const FLOOR_Y: f64 = 1.6;
const LEFT_X: f64 = -4.2;
const BOX_MIN: [f64; 3] = [1.1, 0.4, 5.3];
const BOX_MAX: [f64; 3] = [2.5, FLOOR_Y, 6.7];

struct Scene {
    params: SceneParams,
    /// Sphere local → world at times 1 and 2.
    sphere_pose: [Isometry3<f64>; 2],
    world_to_cam: [Isometry3<f64>; 2],
    k: Intrinsics,
}

impl Scene {
    fn new(params: &SceneParams) -> Self {
        let c = Vector3::from(params.sphere_centre);
        let spin = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), params.sphere_spin_deg.to_radians());
        let sphere_pose = [
            Isometry3::from_parts(Translation3::from(c), UnitQuaternion::identity()),
            Isometry3::from_parts(Translation3::from(c + Vector3::from(params.sphere_motion)), spin),
        ];
        // Camera 1 a little above the floor's midline, pitched 4° down; camera 2 shifted and turned.
        let centre1 = Vector3::new(0.1, -0.2, 0.0);
        let rot1 = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), (-4f64).to_radians());
        let [roll, pitch, yaw] = params.camera_turn_deg.map(f64::to_radians);
        let turn = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), yaw)
            * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), pitch)
            * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), roll);
        let centre2 = centre1 + Vector3::from(params.camera_shift);
        // cam → world rotations; world → cam = inverse.
        let cam_to_world = |r: UnitQuaternion<f64>, c: Vector3<f64>| Isometry3::from_parts(Translation3::from(c), r);
        let world_to_cam = [cam_to_world(rot1, centre1).inverse(), cam_to_world(rot1 * turn, centre2).inverse()];
        Self { params: params.clone(), sphere_pose, world_to_cam, k: Intrinsics::upstream(params.focal, params.width, params.height) }
    }

    /// The first surface along `origin + t·dir` (`t > 1e-9`) at frame `time` (0 or 1).
    fn cast(&self, origin: &Vector3<f64>, dir: &Vector3<f64>, time: usize) -> Option<Hit> {
        let mut best: Option<Hit> = None;
        let mut consider = |t: f64, normal: Vector3<f64>, surface: Surface| {
            if t > 1e-9 && best.as_ref().is_none_or(|b| t < b.t) {
                best = Some(Hit { t, point: origin + dir * t, normal, surface });
            }
        };
        // Planes facing the cameras.
        if dir.z > 0.0 {
            consider((BACK_Z - origin.z) / dir.z, -Vector3::z(), Surface::BackWall);
        }
        if dir.y > 0.0 {
            consider((FLOOR_Y - origin.y) / dir.y, -Vector3::y(), Surface::Floor);
        }
        if dir.x < 0.0 {
            consider((LEFT_X - origin.x) / dir.x, Vector3::x(), Surface::LeftWall);
        }
        // Axis-aligned box (slabs).
        let (mut t0, mut t1, mut axis0, mut sign0) = (f64::NEG_INFINITY, f64::INFINITY, 0, 1.0);
        let mut hit_box = true;
        for a in 0..3 {
            if dir[a].abs() < 1e-15 {
                if origin[a] < BOX_MIN[a] || origin[a] > BOX_MAX[a] {
                    hit_box = false;
                }
                continue;
            }
            let (mut ta, mut tb) = ((BOX_MIN[a] - origin[a]) / dir[a], (BOX_MAX[a] - origin[a]) / dir[a]);
            let mut s = -1.0;
            if ta > tb {
                std::mem::swap(&mut ta, &mut tb);
                s = 1.0;
            }
            if ta > t0 {
                t0 = ta;
                axis0 = a;
                sign0 = s;
            }
            t1 = t1.min(tb);
        }
        if hit_box && t0 <= t1 && t0 > 0.0 {
            let mut n = Vector3::zeros();
            n[axis0] = sign0;
            consider(t0, n, Surface::Box);
        }
        // Sphere.
        let c = self.sphere_pose[time].translation.vector;
        let oc = origin - c;
        let (a, b, cc) = (dir.dot(dir), 2.0 * oc.dot(dir), oc.dot(&oc) - self.params.sphere_radius.powi(2));
        let disc = b * b - 4.0 * a * cc;
        if disc >= 0.0 {
            let t = (-b - disc.sqrt()) / (2.0 * a);
            let p = origin + dir * t;
            consider(t, (p - c).normalize(), Surface::Sphere);
        }
        best
    }

    /// Ray through pixel `(x, y)` of camera `view`: origin (camera centre) and world direction
    /// with camera z = 1.
    fn ray(&self, view: usize, x: f64, y: f64) -> (Vector3<f64>, Vector3<f64>) {
        let cam_to_world = self.world_to_cam[view].inverse();
        let d = self.k.unproject(x, y, 1.0);
        (cam_to_world.translation.vector, cam_to_world.rotation * d)
    }

    /// Where a surface point seen at frame `from` is at frame `to`.
    fn move_point(&self, p: &Vector3<f64>, surface: Surface, from: usize, to: usize) -> Vector3<f64> {
        if surface != Surface::Sphere {
            return *p;
        }
        let local = self.sphere_pose[from].inverse_transform_point(&Point3::from(*p));
        self.sphere_pose[to].transform_point(&local).coords
    }

    fn colour(&self, hit: &Hit, time: usize) -> [f64; 3] {
        let seed = self.params.seed;
        let p = hit.point;
        let (u, v, base): (f64, f64, [f64; 3]) = match hit.surface {
            Surface::BackWall => (p.x, p.y, [0.85, 0.78, 0.62]),
            Surface::Floor => (p.x, p.z, [0.55, 0.62, 0.75]),
            Surface::LeftWall => (p.z, p.y, [0.62, 0.80, 0.60]),
            Surface::Box => (p.x + p.z, p.y + 0.5 * p.z, [0.90, 0.55, 0.40]),
            Surface::Sphere => {
                let l = self.sphere_pose[time].inverse_transform_point(&Point3::from(p)).coords / self.params.sphere_radius;
                (2.0 * l.z.atan2(l.x), 2.0 * l.y.clamp(-1.0, 1.0).asin(), [0.95, 0.35, 0.55])
            }
        };
        let s = seed.wrapping_mul(31).wrapping_add(hit.surface as u32 * 7919);
        let checker = if ((u * 2.0).floor() + (v * 2.0).floor()) as i64 % 2 == 0 { 1.0 } else { 0.72 };
        let noise = 0.55 * value_noise(u * 3.0, v * 3.0, u64::from(s)) + 0.3 * value_noise(u * 9.0, v * 9.0, u64::from(s ^ 0x9e37)) + 0.15;
        let stripes = 0.85 + 0.15 * (u * 5.0 + 2.0 * v).sin();
        let light = Vector3::new(-0.4, -1.0, -0.6).normalize();
        let shade = 0.45 + 0.55 * hit.normal.dot(&light).max(0.0);
        base.map(|b| (b * checker * noise * stripes * shade * 1.25).clamp(0.0, 1.0))
    }
}

fn hash(i: i64, j: i64, seed: u64) -> f64 {
    let mut h = (i as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ (j as u64).wrapping_mul(0xc2b2_ae3d_27d4_eb4f) ^ seed;
    h ^= h >> 31;
    h = h.wrapping_mul(0xbf58_476d_1ce4_e5b9);
    h ^= h >> 29;
    (h >> 11) as f64 / (1u64 << 53) as f64
}

/// Smooth value noise in [0, 1) (also the texture of `scene::synthetic`).
pub(crate) fn value_noise(u: f64, v: f64, seed: u64) -> f64 {
    let (i, j) = (u.floor(), v.floor());
    let (fu, fv) = (u - i, v - j);
    let (su, sv) = (fu * fu * (3.0 - 2.0 * fu), fv * fv * (3.0 - 2.0 * fv));
    let (i, j) = (i as i64, j as i64);
    let a = hash(i, j, seed) * (1.0 - su) + hash(i + 1, j, seed) * su;
    let b = hash(i, j + 1, seed) * (1.0 - su) + hash(i + 1, j + 1, seed) * su;
    a * (1.0 - sv) + b * sv
}

/// Per-view ground truth of one frame against the other.
struct ViewTruth {
    depth: ScalarMap,
    flow: FlowMap,
    dynm: Mask,
    occ: Mask,
    image: Vec<u8>,
}

fn render_view(scene: &Scene, view: usize) -> ViewTruth {
    let (w, h) = (scene.params.width, scene.params.height);
    let other = 1 - view;
    let mut depth = Vec::with_capacity(w * h);
    let mut flow = Vec::with_capacity(w * h);
    let mut dynm = Vec::with_capacity(w * h);
    let mut occ = Vec::with_capacity(w * h);
    let mut image = Vec::with_capacity(w * h * 3);
    for y in 0..h {
        for x in 0..w {
            let (o, d) = scene.ray(view, x as f64, y as f64);
            // The room is closed towards +z, so every camera ray hits something.
            let Some(hit) = scene.cast(&o, &d, view) else {
                depth.push(f32::NAN);
                flow.push([f32::NAN; 2]);
                dynm.push(false);
                occ.push(true);
                image.extend([0, 0, 0]);
                continue;
            };
            depth.push(hit.t as f32);
            dynm.push(hit.surface == Surface::Sphere);
            let moved = scene.move_point(&hit.point, hit.surface, view, other);
            let in_other = scene.world_to_cam[other].transform_point(&Point3::from(moved)).coords;
            match scene.k.project(&in_other) {
                Some(q) => {
                    flow.push([(q.x - x as f64) as f32, (q.y - y as f64) as f32]);
                    let visible = inside(w, h, q.x as f32, q.y as f32) && {
                        let (o2, d2) = scene.ray(other, q.x, q.y);
                        scene.cast(&o2, &d2, other).is_some_and(|h2| h2.t >= in_other.z * (1.0 - 1e-6))
                    };
                    occ.push(!visible);
                }
                None => {
                    flow.push([f32::NAN; 2]);
                    occ.push(true);
                }
            }
            let mut rgb = [0f64; 3];
            for (sx, sy) in [(-0.25, -0.25), (0.25, -0.25), (-0.25, 0.25), (0.25, 0.25)] {
                let (o, d) = scene.ray(view, x as f64 + sx, y as f64 + sy);
                if let Some(hs) = scene.cast(&o, &d, view) {
                    let c = scene.colour(&hs, view);
                    (0..3).for_each(|i| rgb[i] += c[i] / 4.0);
                }
            }
            image.extend(rgb.map(|c| (c * 255.0).round() as u8));
        }
    }
    ViewTruth {
        depth: Map { width: w, height: h, data: depth },
        flow: Map { width: w, height: h, data: flow },
        dynm: Map { width: w, height: h, data: dynm },
        occ: Map { width: w, height: h, data: occ },
        image,
    }
}

/// Generate a pair.
pub fn generate(params: &SceneParams) -> SyntheticPair {
    let scene = Scene::new(params);
    let v1 = render_view(&scene, 0);
    let v2 = render_view(&scene, 1);
    let gt = GroundTruth {
        depth1: v1.depth,
        depth2: v2.depth,
        k1: scene.k,
        k2: scene.k,
        world_to_cam1: scene.world_to_cam[0],
        world_to_cam2: scene.world_to_cam[1],
        flow12: v1.flow,
        flow21: Some(v2.flow),
    };
    SyntheticPair {
        params: params.clone(),
        image1: v1.image,
        image2: v2.image,
        gt,
        dyn1: v1.dynm,
        dyn2: v2.dynm,
        occ1: v1.occ,
        occ2: v2.occ,
    }
}

impl SyntheticPair {
    /// The ground truth with the true masks, in the `d2viz-gt` layout's terms.
    pub fn gt_file(&self) -> GtFile {
        GtFile {
            gt: self.gt.clone(),
            dyn1: Some(self.dyn1.clone()),
            dyn2: Some(self.dyn2.clone()),
            occ1: Some(self.occ1.clone()),
            occ2: Some(self.occ2.clone()),
        }
    }

    /// Write `image1.png`, `image2.png` and `gt.safetensors` (flows as f16 when `half_flow`) into
    /// `dir` (created): the layout of `assets/synthetic/*`.
    pub fn save(&self, dir: &Path, half_flow: bool) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        let (w, h) = (self.params.width, self.params.height);
        write_rgb_png(&dir.join("image1.png"), w, h, &self.image1)?;
        write_rgb_png(&dir.join("image2.png"), w, h, &self.image2)?;
        write_gt(&dir.join("gt.safetensors"), &self.gt_file(), half_flow)
    }
}
