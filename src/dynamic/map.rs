//! Per-pixel maps (`[H, W]` row-major, pixel `(x, y)` at index `y * W + x`) and bilinear sampling
//! at the module's pixel convention: pixel `(x, y)` has its centre at the integer coordinates
//! `(x, y)`, so an image covers `[-0.5, W - 0.5] × [-0.5, H - 0.5]`.

use crate::error::{Error, Result};
use crate::tensor::HostTensor;

/// A `[H, W]` grid of `T`, row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct Map<T> {
    pub width: usize,
    pub height: usize,
    pub data: Vec<T>,
}

/// 3D points per pixel (pointmap units); non-finite = no point.
pub type PointMap = Map<[f32; 3]>;
/// 2D offsets per pixel in pixels, `[dx, dy]`; non-finite = unknown.
pub type FlowMap = Map<[f32; 2]>;
/// A scalar per pixel (depth = camera z in pointmap units; non-finite or ≤ 0 = invalid).
pub type ScalarMap = Map<f32>;
/// A binary mask; `true` = set (dynamic, occluded, ...).
pub type Mask = Map<bool>;

impl<T: Clone> Map<T> {
    pub fn filled(width: usize, height: usize, value: T) -> Self {
        Self { width, height, data: vec![value; width * height] }
    }
}

impl<T> Map<T> {
    pub fn new(width: usize, height: usize, data: Vec<T>) -> Result<Self> {
        if width.checked_mul(height) != Some(data.len()) {
            return Err(Error::invalid(format!("a {width}×{height} map needs {} values, got {}", width * height, data.len())));
        }
        Ok(Self { width, height, data })
    }

    pub fn from_fn(width: usize, height: usize, mut f: impl FnMut(usize, usize) -> T) -> Self {
        let mut data = Vec::with_capacity(width * height);
        for y in 0..height {
            for x in 0..width {
                data.push(f(x, y));
            }
        }
        Self { width, height, data }
    }

    pub fn len(&self) -> usize {
        self.data.len()
    }

    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    pub fn get(&self, x: usize, y: usize) -> &T {
        &self.data[y * self.width + x]
    }

    pub fn same_size<U>(&self, other: &Map<U>) -> bool {
        self.width == other.width && self.height == other.height
    }

    /// `Err` naming `what` when `other` has another size.
    pub fn check_size<U>(&self, other: &Map<U>, what: &str) -> Result<()> {
        if self.same_size(other) {
            Ok(())
        } else {
            Err(Error::invalid(format!(
                "{what}: {}×{} and {}×{} maps do not match",
                self.width, self.height, other.width, other.height
            )))
        }
    }

    pub fn map<U>(&self, f: impl FnMut(&T) -> U) -> Map<U> {
        Map { width: self.width, height: self.height, data: self.data.iter().map(f).collect() }
    }

    /// Pixel coordinates of index `i`.
    pub fn coords(&self, i: usize) -> (usize, usize) {
        (i % self.width, i / self.width)
    }
}

impl Mask {
    pub fn count(&self) -> usize {
        self.data.iter().filter(|&&b| b).count()
    }

    /// Pixels set in both and in either.
    pub fn overlap(&self, other: &Mask) -> Result<(usize, usize)> {
        self.check_size(other, "mask IoU")?;
        let (mut inter, mut union) = (0usize, 0usize);
        for (&a, &b) in self.data.iter().zip(&other.data) {
            inter += (a && b) as usize;
            union += (a || b) as usize;
        }
        Ok((inter, union))
    }

    /// Intersection over union; 1 when both are empty.
    pub fn iou(&self, other: &Mask) -> Result<f64> {
        let (inter, union) = self.overlap(other)?;
        Ok(if union == 0 { 1.0 } else { inter as f64 / union as f64 })
    }

    /// Set where `self` or `other` is (the same size).
    pub fn or(mut self, other: &Mask) -> Mask {
        self.data.iter_mut().zip(&other.data).for_each(|(a, &b)| *a |= b);
        self
    }
}

impl PointMap {
    /// From a `[1, H, W, 3]` or `[H, W, 3]` tensor (the `Prediction` layout).
    pub fn from_tensor(t: &HostTensor, what: &str) -> Result<Self> {
        let (h, w) = match t.shape.as_slice() {
            [1, h, w, 3] | [h, w, 3] => (*h, *w),
            s => return Err(Error::invalid(format!("{what}: shape {s:?}, expected [1, H, W, 3]"))),
        };
        let data = t.data.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
        Map::new(w, h, data)
    }

    /// The z channel (depth of a pointmap in its own camera frame).
    pub fn z(&self) -> ScalarMap {
        self.map(|p| p[2])
    }

    /// Every point moved by `pose` (non-finite points stay non-finite).
    pub fn transformed(&self, pose: &nalgebra::Isometry3<f64>) -> PointMap {
        self.map(|p| {
            let q = pose.transform_point(&nalgebra::Point3::new(p[0] as f64, p[1] as f64, p[2] as f64));
            [q.x as f32, q.y as f32, q.z as f32]
        })
    }
}

impl ScalarMap {
    /// From a `[1, H, W]` or `[H, W]` tensor.
    pub fn from_tensor(t: &HostTensor, what: &str) -> Result<Self> {
        let (h, w) = match t.shape.as_slice() {
            [1, h, w] | [h, w] => (*h, *w),
            s => return Err(Error::invalid(format!("{what}: shape {s:?}, expected [1, H, W]"))),
        };
        Map::new(w, h, t.data.clone())
    }
}

pub fn is_finite3(p: &[f32; 3]) -> bool {
    p.iter().all(|v| v.is_finite())
}

pub fn is_finite2(p: &[f32; 2]) -> bool {
    p.iter().all(|v| v.is_finite())
}

/// Whether a continuous pixel position lies on the image `[-0.5, W - 0.5] × [-0.5, H - 0.5]`.
pub fn inside(width: usize, height: usize, x: f32, y: f32) -> bool {
    x >= -0.5 && y >= -0.5 && x <= width as f32 - 0.5 && y <= height as f32 - 0.5
}

impl<const N: usize> Map<[f32; N]> {
    /// Bilinear interpolation between pixel centres at `(x, y)`, clamped to the edge pixels for
    /// the outer half pixel. `None` off the image. Neighbours with zero weight are ignored, so an
    /// exact pixel position returns that pixel even when a neighbour is non-finite; otherwise a
    /// non-finite neighbour makes the result non-finite.
    pub fn sample_bilinear(&self, x: f32, y: f32) -> Option<[f32; N]> {
        if !inside(self.width, self.height, x, y) || self.is_empty() {
            return None;
        }
        let xc = x.clamp(0.0, (self.width - 1) as f32);
        let yc = y.clamp(0.0, (self.height - 1) as f32);
        let (x0, y0) = (xc.floor() as usize, yc.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(self.width - 1), (y0 + 1).min(self.height - 1));
        let (fx, fy) = (xc - x0 as f32, yc - y0 as f32);
        let mut out = [0f32; N];
        for (px, py, wgt) in [
            (x0, y0, (1.0 - fx) * (1.0 - fy)),
            (x1, y0, fx * (1.0 - fy)),
            (x0, y1, (1.0 - fx) * fy),
            (x1, y1, fx * fy),
        ] {
            if wgt == 0.0 {
                continue;
            }
            let v = self.get(px, py);
            for c in 0..N {
                out[c] += wgt * v[c];
            }
        }
        Some(out)
    }
}
