//! The parameters upstream's `PointCloudOptimizer` optimises, in its encodings, as one flat
//! `f64` vector (so one Adam runs over all of them):
//!
//! * per image n (`IMAGE_DIM` numbers): quaternion `[x, y, z, w]` (any norm; normalised on use),
//!   translation as `signed_log1p(t)`, focal as `20·ln f`, principal point as `(pp − (W/2, H/2)) / 10`
//!   — together the camera-to-world pose and the intrinsics;
//! * per edge e (`EDGE_DIM` numbers): quaternion, translation as `signed_log1p(t / s)` and `ln s` of
//!   the pair's similarity (the effective scale is normalised, see [`Params::edge_scales`]);
//! * per image, its log-depth map (`H·W` numbers, depth = exp).

use nalgebra::{Isometry3, Matrix3, Translation3, Vector3};

use super::similarity::{quat_from_xyzw, signed_expm1};

pub const IMAGE_DIM: usize = 10;
pub const EDGE_DIM: usize = 8;
/// Upstream's `focal_break`: the focal is stored as `FOCAL_BREAK · ln f`.
pub const FOCAL_BREAK: f64 = 20.0;
/// Upstream's principal-point step: stored as `(pp − centre) / PP_STEP`.
pub const PP_STEP: f64 = 10.0;

/// Offsets of the fields inside an image's and an edge's block.
pub mod field {
    pub const QUAT: usize = 0;
    pub const TRANS: usize = 4;
    pub const FOCAL: usize = 7;
    pub const PP: usize = 8;
    pub const SCALE: usize = 7;
}

/// The layout of the flat vector for a set of image sizes and an edge count.
#[derive(Clone, Debug)]
pub struct Layout {
    /// `(width, height)` per image.
    pub sizes: Vec<(usize, usize)>,
    pub n_edges: usize,
    /// Start of each image's depth map in the flat vector.
    pub depth_start: Vec<usize>,
    pub len: usize,
}

impl Layout {
    pub fn new(sizes: Vec<(usize, usize)>, n_edges: usize) -> Self {
        let mut at = sizes.len() * IMAGE_DIM + n_edges * EDGE_DIM;
        let depth_start = sizes
            .iter()
            .map(|&(w, h)| {
                let s = at;
                at += w * h;
                s
            })
            .collect();
        Self { sizes, n_edges, depth_start, len: at }
    }

    pub fn n_images(&self) -> usize {
        self.sizes.len()
    }

    pub fn image(&self, n: usize) -> usize {
        n * IMAGE_DIM
    }

    pub fn edge(&self, e: usize) -> usize {
        self.sizes.len() * IMAGE_DIM + e * EDGE_DIM
    }

    pub fn depth(&self, n: usize) -> std::ops::Range<usize> {
        let (w, h) = self.sizes[n];
        self.depth_start[n]..self.depth_start[n] + w * h
    }

    /// The image's default principal point `(W/2, H/2)`.
    pub fn centre(&self, n: usize) -> [f64; 2] {
        let (w, h) = self.sizes[n];
        [w as f64 / 2.0, h as f64 / 2.0]
    }
}

/// A decoded camera: cam-to-world rotation and translation, focal, principal point.
#[derive(Clone, Copy, Debug)]
pub struct Camera {
    pub rotation: Matrix3<f64>,
    pub translation: Vector3<f64>,
    pub focal: f64,
    pub pp: [f64; 2],
}

impl Camera {
    pub fn cam_to_world(&self) -> Isometry3<f64> {
        let q = nalgebra::UnitQuaternion::from_matrix(&self.rotation);
        Isometry3::from_parts(Translation3::from(self.translation), q)
    }
}

/// A decoded pair similarity `x ↦ scale · rotation · x + translation` (translation already scaled).
#[derive(Clone, Copy, Debug)]
pub struct EdgeTransform {
    pub rotation: Matrix3<f64>,
    /// `signed_expm1` of the stored translation, before scaling.
    pub raw_translation: Vector3<f64>,
    pub scale: f64,
}

impl EdgeTransform {
    pub fn translation(&self) -> Vector3<f64> {
        self.scale * self.raw_translation
    }
}

/// The flat parameter vector and its layout.
#[derive(Clone, Debug)]
pub struct Params {
    pub layout: Layout,
    pub values: Vec<f64>,
    /// Normalise the pair scales so that their geometric mean is `base_scale` (off with known poses).
    pub norm_scale: bool,
    pub base_scale: f64,
}

/// The rotation of a quaternion `[x, y, z, w]` after normalisation.
pub fn rotation_of(q: &[f64]) -> Matrix3<f64> {
    *quat_from_xyzw(&[q[0], q[1], q[2], q[3]]).to_rotation_matrix().matrix()
}

impl Params {
    pub fn new(layout: Layout, norm_scale: bool, base_scale: f64) -> Self {
        let values = vec![0.0; layout.len];
        Self { layout, values, norm_scale, base_scale }
    }

    pub fn camera(&self, n: usize) -> Camera {
        let b = &self.values[self.layout.image(n)..self.layout.image(n) + IMAGE_DIM];
        let c = self.layout.centre(n);
        Camera {
            rotation: rotation_of(&b[field::QUAT..field::QUAT + 4]),
            translation: Vector3::new(signed_expm1(b[4]), signed_expm1(b[5]), signed_expm1(b[6])),
            focal: (b[field::FOCAL] / FOCAL_BREAK).exp(),
            pp: [c[0] + PP_STEP * b[field::PP], c[1] + PP_STEP * b[field::PP + 1]],
        }
    }

    /// `ln s_e` of every edge after normalisation: `σ_e + ln(base_scale) − mean(σ)` (upstream's
    /// `get_pw_scale`), or `σ_e` when normalisation is off.
    pub fn edge_log_scales(&self) -> Vec<f64> {
        let raw: Vec<f64> = (0..self.layout.n_edges).map(|e| self.values[self.layout.edge(e) + field::SCALE]).collect();
        if !self.norm_scale || raw.is_empty() {
            return raw;
        }
        let shift = self.base_scale.ln() - raw.iter().sum::<f64>() / raw.len() as f64;
        raw.iter().map(|s| s + shift).collect()
    }

    pub fn edges(&self) -> Vec<EdgeTransform> {
        self.edge_log_scales()
            .into_iter()
            .enumerate()
            .map(|(e, ls)| {
                let b = &self.values[self.layout.edge(e)..self.layout.edge(e) + EDGE_DIM];
                EdgeTransform {
                    rotation: rotation_of(&b[field::QUAT..field::QUAT + 4]),
                    raw_translation: Vector3::new(signed_expm1(b[4]), signed_expm1(b[5]), signed_expm1(b[6])),
                    scale: ls.exp(),
                }
            })
            .collect()
    }

    pub fn log_depth(&self, n: usize) -> &[f64] {
        &self.values[self.layout.depth(n)]
    }
}
