//! A synthetic multi-view scene with exact ground truth, and imperfect pair "predictions" made
//! from it: the test bench of the alignment and of the sequence masks (tests, `d2viz bench --align`).
//!
//! The scene is a textured room (back wall, floor, ceiling, side walls, two boxes), optionally
//! with spheres that move between frames (frame t sees mover k at `start_k + t · motion_k`). N
//! cameras on an arc look into the room, each turned towards a point near its middle, with a little
//! roll. Depth is ray-cast through pixel centres (`(x, y)` at integer coordinates, principal point
//! `(W/2, H/2)`), so it is exact; images are shaded for show only.
//!
//! A pair (i, j) is predicted the way D²USt3R's static-dynamic aligned pointmaps are defined
//! ([`Semantics::Sdap`]): view 1 holds frame i's points in camera i's frame, view 2 holds frame j's
//! pixels' points, a moving surface moved back to where it was at frame i's time, also in camera
//! i's frame; or as plain DUSt3R predicts ([`Semantics::Dust3r`]: view 2's moving points where they
//! are at frame j's time). The imperfections ([`Imperfections`]) are those of a real network's
//! outputs: a **scale of each forward pass of its own** (the two orders of a pair too), a per-pass
//! focal error (both views shrunk in x and y by `1 + ε` in camera i's frame, so view 1 reads as a
//! camera of focal `f(1 + ε)`), a small error in view 2's relative pose, multiplicative noise
//! along each ray that grows as the confidence falls, and outliers with a low
//! confidence. [`SyntheticScene::occlusion`] gives each pair's true occlusion.

use std::path::Path;

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};

use super::align::AlignedScene;
use super::pairs::{FrameImage, PairPrediction, PairSet, pair_prediction};
use super::similarity::umeyama;
use crate::dynamic::analysis::PairPoints;
use crate::dynamic::camera::{Intrinsics, SplitMix64};
use crate::dynamic::{Mask, PointMap, ScalarMap};
use crate::error::Result;

/// A sphere that moves between frames.
#[derive(Clone, Debug, PartialEq)]
pub struct Mover {
    /// Centre at frame 0, world units.
    pub start: [f64; 3],
    /// Displacement per frame, world units.
    pub motion: [f64; 3],
    pub radius: f64,
}

#[derive(Clone, Debug)]
pub struct SceneSpec {
    pub width: usize,
    pub height: usize,
    /// Focal of every camera, pixels.
    pub focal: f64,
    pub views: usize,
    /// The moving spheres; none = a still scene.
    pub movers: Vec<Mover>,
    /// Texture variation.
    pub seed: u64,
}

impl SceneSpec {
    /// A static scene of `views` cameras at `width × height` with a ~56° horizontal field of view.
    pub fn still(views: usize, width: usize, height: usize) -> Self {
        Self { width, height, focal: 0.94 * width as f64, views, movers: Vec::new(), seed: 1 }
    }

    /// The same with a large sphere crossing the room.
    pub fn moving(views: usize, width: usize, height: usize) -> Self {
        let sphere = Mover { start: [-0.3, 0.9, 4.2], motion: [-0.15, -0.5, 0.0], radius: 1.1 };
        Self { movers: vec![sphere], ..Self::still(views, width, height) }
    }

    /// Three spheres at different depths and directions, each moving about `speed_px` pixels per
    /// frame in the image (at its depth, for this focal): several moving objects that occlude the
    /// room and, crossing, each other.
    pub fn busy(views: usize, width: usize, height: usize, speed_px: f64) -> Self {
        let still = Self::still(views, width, height);
        // World speed that moves a point at depth z by `speed_px` pixels.
        let at = |z: f64, dir: [f64; 3]| {
            let n = (dir[0] * dir[0] + dir[1] * dir[1] + dir[2] * dir[2]).sqrt();
            let v = speed_px * z / still.focal;
            dir.map(|d| d / n * v)
        };
        let movers = vec![
            Mover { start: [-1.6, 0.5, 4.0], motion: at(4.0, [1.0, -0.2, 0.0]), radius: 0.7 },
            Mover { start: [1.3, -0.9, 5.6], motion: at(5.6, [-0.3, 1.0, 0.0]), radius: 0.6 },
            Mover { start: [0.2, -1.6, 6.8], motion: at(6.8, [-1.0, 0.0, 0.3]), radius: 0.8 },
        ];
        // Frame 0 sees them where `start` puts them; centre the paths on the middle frame.
        let mid = (views.max(2) - 1) as f64 / 2.0;
        let movers = movers
            .into_iter()
            .map(|m| Mover { start: [0, 1, 2].map(|k| m.start[k] - m.motion[k] * mid), ..m })
            .collect();
        Self { movers, ..still }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Surface {
    Room(u8),
    Mover(u8),
}

/// The generated frames with their ground truth.
#[derive(Clone, Debug)]
pub struct SyntheticScene {
    pub spec: SceneSpec,
    pub cam_to_world: Vec<Isometry3<f64>>,
    pub depth: Vec<ScalarMap>,
    /// Pixels that see a moving sphere.
    pub dynamic: Vec<Mask>,
    pub rgb: Vec<Vec<u8>>,
    /// World point of every pixel at its frame's time.
    points: Vec<Vec<Vector3<f64>>>,
    surface: Vec<Vec<Surface>>,
}

const BACK_Z: f64 = 8.0;
const FLOOR_Y: f64 = 1.5;
const CEIL_Y: f64 = -3.0;
const LEFT_X: f64 = -4.0;
const RIGHT_X: f64 = 4.0;
const BOXES: [([f64; 3], [f64; 3]); 2] = [([1.0, 0.3, 4.6], [2.4, FLOOR_Y, 6.0]), ([-2.6, -0.4, 5.2], [-1.4, FLOOR_Y, 6.4])];

struct World<'a> {
    spec: &'a SceneSpec,
}

impl World<'_> {
    fn mover_centre(&self, k: usize, t: usize) -> Vector3<f64> {
        let m = &self.spec.movers[k];
        Vector3::from(m.start) + Vector3::from(m.motion) * t as f64
    }

    /// Nearest hit along `o + s·d` (s > 0) at frame time `t`: (s, point, normal, surface).
    fn cast(&self, o: &Vector3<f64>, d: &Vector3<f64>, t: usize) -> Option<(f64, Vector3<f64>, Vector3<f64>, Surface)> {
        let mut best: Option<(f64, Vector3<f64>, Surface)> = None;
        let mut consider = |s: f64, n: Vector3<f64>, surf: Surface| {
            if s > 1e-9 && best.as_ref().is_none_or(|b| s < b.0) {
                best = Some((s, n, surf));
            }
        };
        let planes = [(2usize, BACK_Z, 0u8), (1, FLOOR_Y, 1), (1, CEIL_Y, 2), (0, LEFT_X, 3), (0, RIGHT_X, 4)];
        for (axis, at, id) in planes {
            if d[axis].abs() > 1e-12 {
                let s = (at - o[axis]) / d[axis];
                let mut n = Vector3::zeros();
                n[axis] = -d[axis].signum();
                consider(s, n, Surface::Room(id));
            }
        }
        for (b, (lo, hi)) in BOXES.iter().enumerate() {
            let (mut t0, mut t1, mut axis0, mut sign0) = (f64::NEG_INFINITY, f64::INFINITY, 0, 1.0);
            let mut hit = true;
            for a in 0..3 {
                if d[a].abs() < 1e-15 {
                    hit &= o[a] >= lo[a] && o[a] <= hi[a];
                    continue;
                }
                let (mut ta, mut tb) = ((lo[a] - o[a]) / d[a], (hi[a] - o[a]) / d[a]);
                let mut s = -1.0;
                if ta > tb {
                    std::mem::swap(&mut ta, &mut tb);
                    s = 1.0;
                }
                if ta > t0 {
                    (t0, axis0, sign0) = (ta, a, s);
                }
                t1 = t1.min(tb);
            }
            if hit && t0 <= t1 && t0 > 0.0 {
                let mut n = Vector3::zeros();
                n[axis0] = sign0;
                consider(t0, n, Surface::Room(5 + b as u8));
            }
        }
        for (k, m) in self.spec.movers.iter().enumerate() {
            let c = self.mover_centre(k, t);
            let oc = o - c;
            let (a, b, cc) = (d.dot(d), 2.0 * oc.dot(d), oc.dot(&oc) - m.radius.powi(2));
            let disc = b * b - 4.0 * a * cc;
            if disc >= 0.0 {
                let s = (-b - disc.sqrt()) / (2.0 * a);
                consider(s, (o + d * s - c).normalize(), Surface::Mover(k as u8));
            }
        }
        best.map(|(s, n, surf)| (s, o + d * s, n, surf))
    }

    fn colour(&self, p: &Vector3<f64>, n: &Vector3<f64>, surf: Surface, t: usize) -> [u8; 3] {
        let (u, v, base, id) = match surf {
            Surface::Mover(k) => {
                let l = p - self.mover_centre(k as usize, t);
                (3.0 * l.z.atan2(l.x), 3.0 * l.y, [[0.95, 0.35, 0.5], [0.35, 0.9, 0.45], [0.4, 0.5, 0.95]][k as usize % 3], 99 + k as u64)
            }
            Surface::Room(id) => {
                let (u, v) = if n.z.abs() > 0.5 { (p.x, p.y) } else if n.y.abs() > 0.5 { (p.x, p.z) } else { (p.z, p.y) };
                let base = [[0.85, 0.78, 0.62], [0.55, 0.62, 0.75], [0.8, 0.8, 0.8], [0.62, 0.8, 0.6], [0.7, 0.6, 0.85], [0.9, 0.55, 0.4], [0.5, 0.8, 0.8]];
                (u, v, base[id as usize % base.len()], id as u64)
            }
        };
        let seed = self.spec.seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ id;
        let checker = if ((u * 2.0).floor() + (v * 2.0).floor()) as i64 % 2 == 0 { 1.0 } else { 0.75 };
        let noise = 0.6 + 0.4 * crate::dynamic::synthetic::value_noise(u * 4.0, v * 4.0, seed);
        let light = Vector3::new(-0.4, -1.0, -0.6).normalize();
        let shade = 0.5 + 0.5 * n.dot(&light).abs();
        base.map(|b| ((b * checker * noise * shade * 1.2).clamp(0.0, 1.0) * 255.0).round() as u8)
    }
}


/// Camera → world pose looking from `eye` at `target`, y down, rolled by `roll` radians.
fn look_at(eye: Vector3<f64>, target: Vector3<f64>, roll: f64) -> Isometry3<f64> {
    // World y points down (the floor is at +y), as the camera's y.
    let z = (target - eye).normalize();
    let x = Vector3::y().cross(&z).normalize();
    let y = z.cross(&x);
    let r = nalgebra::Rotation3::from_basis_unchecked(&[x, y, z]);
    let rot = UnitQuaternion::from_rotation_matrix(&r) * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), roll);
    Isometry3::from_parts(Translation3::from(eye), rot)
}

/// Render the frames of a scene.
pub fn generate(spec: &SceneSpec) -> SyntheticScene {
    let world = World { spec };
    let n = spec.views.max(2);
    let k = Intrinsics::upstream(spec.focal, spec.width, spec.height);
    let mut out = SyntheticScene {
        spec: spec.clone(),
        cam_to_world: Vec::new(),
        depth: Vec::new(),
        dynamic: Vec::new(),
        rgb: Vec::new(),
        points: Vec::new(),
        surface: Vec::new(),
    };
    for t in 0..n {
        let a = t as f64 / (n - 1) as f64;
        let eye = Vector3::new(-1.3 + 2.6 * a, -0.3 + 0.15 * (a * 7.0).sin(), 0.5 * (std::f64::consts::PI * a).sin() - 0.3);
        let target = Vector3::new(0.4 * (a - 0.5), 0.3, 5.5);
        let pose = look_at(eye, target, 0.04 * (a * 5.0).cos());
        let (w, h) = (spec.width, spec.height);
        let (mut depth, mut dynm, mut rgb, mut pts, mut surf) = (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for y in 0..h {
            for x in 0..w {
                let dir = pose.rotation * k.unproject(x as f64, y as f64, 1.0);
                match world.cast(&eye, &dir, t) {
                    Some((s, p, nrm, sf)) => {
                        depth.push(s as f32);
                        dynm.push(matches!(sf, Surface::Mover(_)));
                        rgb.extend(world.colour(&p, &nrm, sf, t));
                        pts.push(p);
                        surf.push(sf);
                    }
                    None => unreachable!("the room is closed towards +z"),
                }
            }
        }
        out.cam_to_world.push(pose);
        out.depth.push(ScalarMap { width: w, height: h, data: depth });
        out.dynamic.push(Mask { width: w, height: h, data: dynm });
        out.rgb.push(rgb);
        out.points.push(pts);
        out.surface.push(surf);
    }
    out
}

/// Where view 2's moving points are in a pair's prediction.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Semantics {
    /// D²USt3R's static-dynamic aligned pointmaps: where the surface was at view 1's time.
    Sdap,
    /// Plain DUSt3R / MonST3R: where the surface is at view 2's time.
    Dust3r,
}

/// What is wrong with the synthetic predictions.
#[derive(Clone, Copy, Debug)]
pub struct Imperfections {
    /// Each forward pass (each order of each pair) has its own scale, log-uniform in
    /// `[1/scale_range, scale_range]`: a network normalises every pass on its own.
    pub scale_range: f64,
    /// Per-pass focal error ε uniform in `[−focal_error, focal_error]`.
    pub focal_error: f64,
    /// Angle of a random rotation of view 2 about camera i's centre, degrees.
    pub pose_error_deg: f64,
    /// Standard deviation of the multiplicative noise along each ray at confidence
    /// [`NOISE_CONF`]; it scales as `NOISE_CONF / conf`, so low-confidence pixels are noisier.
    pub noise: f64,
    /// Fraction of pixels (per view of each pair) moved far along their ray, at confidence 1.1.
    pub outliers: f64,
    pub semantics: Semantics,
    pub seed: u64,
}

/// The confidence at which the ray noise is [`Imperfections::noise`]. Confidences (outliers aside)
/// are uniform in `[5, 15]`, so the noise spans 0.67× to 2× that value.
pub const NOISE_CONF: f64 = 10.0;

impl Default for Imperfections {
    fn default() -> Self {
        Self {
            scale_range: 2.0,
            focal_error: 0.015,
            pose_error_deg: 0.4,
            noise: 0.004,
            outliers: 0.02,
            semantics: Semantics::Sdap,
            seed: 11,
        }
    }
}

impl Imperfections {
    pub fn none() -> Self {
        Self { scale_range: 1.0, focal_error: 0.0, pose_error_deg: 0.0, noise: 0.0, outliers: 0.0, semantics: Semantics::Sdap, seed: 0 }
    }
}

/// SplitMix64 with uniform and Gaussian draws.
struct Rng(SplitMix64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0.next()
    }
    fn uniform(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
    fn gauss(&mut self) -> f64 {
        let (a, b) = (self.uniform().max(1e-300), self.uniform());
        (-2.0 * a.ln()).sqrt() * (2.0 * std::f64::consts::PI * b).cos()
    }
}

impl SyntheticScene {
    pub fn num_frames(&self) -> usize {
        self.cam_to_world.len()
    }

    /// The frames as alignment input.
    pub fn frames(&self) -> Vec<FrameImage> {
        (0..self.num_frames())
            .map(|t| FrameImage { name: format!("frame_{t:04}"), index: t, width: self.spec.width, height: self.spec.height, rgb: self.rgb[t].as_slice().into() })
            .collect()
    }

    /// Where pixel `p` of frame `t`'s surface point is at frame `at`'s time.
    fn point_at(&self, t: usize, p: usize, at: usize) -> Vector3<f64> {
        let x = self.points[t][p];
        match self.surface[t][p] {
            Surface::Mover(k) => x + Vector3::from(self.spec.movers[k as usize].motion) * (at as f64 - t as f64),
            Surface::Room(_) => x,
        }
    }

    /// Each mover's mean image speed, pixels per frame: its centre's displacement between
    /// consecutive frames as the later frame's camera sees it. `busy`'s `speed_px` is nominal
    /// (world speed from a depth along z); this is what the images show.
    pub fn mover_speeds_px(&self) -> Vec<f64> {
        let k = Intrinsics::upstream(self.spec.focal, self.spec.width, self.spec.height);
        let n = self.num_frames();
        (0..self.spec.movers.len())
            .map(|m| {
                let centre = |t: usize| World { spec: &self.spec }.mover_centre(m, t);
                let steps: Vec<f64> = (1..n)
                    .filter_map(|t| {
                        let to_t = self.cam_to_world[t].inverse();
                        let a = k.project(&to_t.transform_point(&Point3::from(centre(t - 1))).coords)?;
                        let b = k.project(&to_t.transform_point(&Point3::from(centre(t))).coords)?;
                        Some((b - a).norm())
                    })
                    .collect();
                steps.iter().sum::<f64>() / steps.len().max(1) as f64
            })
            .collect()
    }

    /// The true occlusion of view 2 of the pair (i, j): frame j's pixels whose surface point, at
    /// frame i's time, projects outside frame i or lies behind frame i's surface there by more
    /// than 1 % (hidden by a nearer surface). What the forward–backward check should find.
    pub fn occlusion(&self, i: usize, j: usize) -> Mask {
        let (w, h) = (self.spec.width, self.spec.height);
        let k = Intrinsics::upstream(self.spec.focal, w, h);
        let to_i = self.cam_to_world[i].inverse();
        let data = (0..w * h)
            .map(|p| {
                let x = to_i.transform_point(&Point3::from(self.point_at(j, p, i))).coords;
                let Some(q) = k.project(&x) else { return true };
                let (u, v) = (q.x.round(), q.y.round());
                if u < 0.0 || v < 0.0 || u >= w as f64 || v >= h as f64 {
                    return true;
                }
                let d = self.depth[i].data[v as usize * w + u as usize] as f64;
                x.z > d * 1.01
            })
            .collect();
        Mask { width: w, height: h, data }
    }

    /// Imperfect predictions of the ordered pairs `pairs`, as an alignment input.
    pub fn predict(&self, pairs: &[(usize, usize)], imp: &Imperfections) -> PairSet {
        PairSet::new(self.frames(), self.predict_pairs(pairs, imp)).expect("a valid synthetic pair set")
    }

    /// Imperfect predictions of the ordered pairs `pairs` written as `d2viz infer --idx I,J` files
    /// (`<dir>/pair_<i>_<j>.safetensors`, images included), what `analyze` and `align` read; the paths in
    /// the order of `pairs`.
    pub fn write_predictions(&self, dir: &Path, pairs: &[(usize, usize)], imp: &Imperfections) -> Result<Vec<std::path::PathBuf>> {
        std::fs::create_dir_all(dir).map_err(|e| crate::error::Error::file(dir, e.to_string()))?;
        let frames = self.frames();
        self.predict_pairs(pairs, imp)
            .iter()
            .map(|p| {
                let path = dir.join(format!("pair_{}_{}.safetensors", p.i, p.j));
                pair_prediction(&frames, p.i, p.j, &p.points)?.save_indexed(&path, None, None, Some((p.i, p.j)))?;
                Ok(path)
            })
            .collect()
    }

    /// Imperfect predictions of the ordered pairs `pairs`.
    pub fn predict_pairs(&self, pairs: &[(usize, usize)], imp: &Imperfections) -> Vec<PairPrediction> {
        let (w, h) = (self.spec.width, self.spec.height);
        pairs
            .iter()
            .map(|&(i, j)| {
                let pass = ((i as u64) << 32 | j as u64).wrapping_mul(0xe703_7ed1_a0b4_28db);
                let mut rng = Rng(SplitMix64(imp.seed ^ pass));
                let scale = (imp.scale_range.ln() * (2.0 * rng.uniform() - 1.0)).exp();
                let eps = imp.focal_error * (2.0 * rng.uniform() - 1.0);
                let axis = Vector3::new(rng.gauss(), rng.gauss(), rng.gauss());
                let turn = UnitQuaternion::from_scaled_axis(axis.normalize() * imp.pose_error_deg.to_radians());
                let to_i = self.cam_to_world[i].inverse();
                let mut view = |t: usize, second: bool| -> (PointMap, ScalarMap) {
                    let at = if second && imp.semantics == Semantics::Dust3r { t } else { i };
                    let mut pts = Vec::with_capacity(w * h);
                    let mut conf = Vec::with_capacity(w * h);
                    for p in 0..w * h {
                        let mut x = to_i.transform_point(&Point3::from(self.point_at(t, p, at))).coords;
                        // Drawn in this order (outlier, its factor or the noise, the confidence)
                        // so that exact predictions keep their confidences from one version to the next.
                        let outlier = rng.uniform() < imp.outliers;
                        let draw = if outlier { rng.uniform() } else { rng.gauss() };
                        let c = if outlier { 1.1 } else { 5.0 + 10.0 * rng.uniform() };
                        let factor = if outlier { 0.5 + 1.5 * draw } else { 1.0 + imp.noise * NOISE_CONF / c * draw };
                        x *= factor;
                        x.x /= 1.0 + eps;
                        x.y /= 1.0 + eps;
                        if second {
                            x = turn * x;
                        }
                        x *= scale;
                        pts.push([x.x as f32, x.y as f32, x.z as f32]);
                        conf.push(c as f32);
                    }
                    (PointMap { width: w, height: h, data: pts }, ScalarMap { width: w, height: h, data: conf })
                };
                let (pts1, conf1) = view(i, false);
                let (pts2, conf2) = view(j, true);
                PairPrediction { i, j, points: PairPoints { pts1, pts2, conf1, conf2, dyn_prob1: None, dyn_prob2: None } }
            })
            .collect()
    }
}

/// How far an aligned scene is from the truth.
#[derive(Clone, Copy, Debug)]
pub struct Errors {
    /// Largest angle between an estimated and the true relative rotation of two cameras, degrees.
    pub rotation_deg: f64,
    /// The mean of those angles over all pairs of cameras, degrees (the field's RRE).
    pub rotation_mean_deg: f64,
    /// Largest camera-centre error after the best similarity, over the camera spread (the largest
    /// distance between two true centres).
    pub centre: f64,
    /// Largest relative focal error.
    pub focal: f64,
    /// Mean |s·d − d*| / d* over all pixels (static ones when the scene moves), s the median of d*/d.
    pub depth_absrel: f64,
}

impl std::fmt::Display for Errors {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "rotation {:.3}° (mean {:.3}°), centre {:.2}% of spread, focal {:.2}%, depth AbsRel {:.2}%",
            self.rotation_deg,
            self.rotation_mean_deg,
            100.0 * self.centre,
            100.0 * self.focal,
            100.0 * self.depth_absrel
        )
    }
}

impl SyntheticScene {
    /// Compare an aligned scene with the truth.
    pub fn errors(&self, scene: &AlignedScene) -> Errors {
        let n = self.num_frames();
        let mut angles = Vec::new();
        for a in 0..n {
            for b in a + 1..n {
                let est = scene.cam_to_world[a].rotation.inverse() * scene.cam_to_world[b].rotation;
                let tru = self.cam_to_world[a].rotation.inverse() * self.cam_to_world[b].rotation;
                angles.push(est.angle_to(&tru).to_degrees());
            }
        }
        let rotation_deg = angles.iter().copied().fold(0.0, f64::max);
        let rotation_mean_deg = angles.iter().sum::<f64>() / angles.len().max(1) as f64;
        let f = |v: &Vector3<f64>| [v.x as f32, v.y as f32, v.z as f32];
        let est_c: Vec<[f32; 3]> = scene.cam_to_world.iter().map(|p| f(&p.translation.vector)).collect();
        let tru_c: Vec<[f32; 3]> = self.cam_to_world.iter().map(|p| f(&p.translation.vector)).collect();
        let mut spread: f64 = 0.0;
        for a in 0..n {
            for b in a + 1..n {
                spread = spread.max((self.cam_to_world[a].translation.vector - self.cam_to_world[b].translation.vector).norm());
            }
        }
        let centre = match umeyama(&est_c, &tru_c, None) {
            Some(sim) => (0..n)
                .map(|k| (sim.apply(&scene.cam_to_world[k].translation.vector) - self.cam_to_world[k].translation.vector).norm())
                .fold(0.0, f64::max)
                / spread,
            None => f64::INFINITY,
        };
        let focal = scene.focal.iter().map(|&v| (v / self.spec.focal - 1.0).abs()).fold(0.0, f64::max);
        let mut ratios = Vec::new();
        let mut pairs = Vec::new();
        for t in 0..n {
            for (k, (&d, &dt)) in scene.depth[t].data.iter().zip(&self.depth[t].data).enumerate() {
                if !self.dynamic[t].data[k] && d > 0.0 && d.is_finite() {
                    ratios.push(dt as f64 / d as f64);
                    pairs.push((d as f64, dt as f64));
                }
            }
        }
        ratios.sort_by(f64::total_cmp);
        let s = ratios.get(ratios.len() / 2).copied().unwrap_or(f64::NAN);
        let total = self.depth.iter().zip(&self.dynamic).map(|(d, m)| d.data.len() - m.count()).sum::<usize>();
        // Pixels without a positive depth count as 100 % wrong.
        let sum: f64 = pairs.iter().map(|&(d, dt)| (s * d - dt).abs() / dt).sum::<f64>() + (total - pairs.len()) as f64;
        Errors { rotation_deg, rotation_mean_deg, centre, focal, depth_absrel: sum / total.max(1) as f64 }
    }
}
