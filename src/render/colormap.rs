//! Colour maps (Turbo, Viridis) as 256-entry lookup tables.
//!
//! How it works: each map is a closed-form polynomial fit of the published table, evaluated once
//! into 256 sRGB bytes. The CPU paths (2D heatmaps, legends, PNG exports) and the GPU point shader
//! use the same table (the shader gets it as a storage buffer), so a value has one colour
//! everywhere.

use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
pub enum Colormap {
    #[default]
    Turbo,
    Viridis,
}

impl Colormap {
    pub const ALL: [Colormap; 2] = [Colormap::Turbo, Colormap::Viridis];

    pub fn name(self) -> &'static str {
        match self {
            Colormap::Turbo => "Turbo",
            Colormap::Viridis => "Viridis",
        }
    }

    /// Index of the map's table in [`lut_all`] (and in the point shader's table).
    pub fn index(self) -> u32 {
        match self {
            Colormap::Turbo => 0,
            Colormap::Viridis => 1,
        }
    }

    /// The colour of `t` in [0, 1] (clamped; NaN maps to 0).
    pub fn map(self, t: f32) -> [u8; 3] {
        let t = if t.is_nan() { 0.0 } else { t.clamp(0.0, 1.0) };
        lut(self)[(t * 255.0).round() as usize]
    }

    /// The colour of `v` within `[lo, hi]`.
    pub fn map_range(self, v: f32, lo: f32, hi: f32) -> [u8; 3] {
        let span = hi - lo;
        self.map(if span > 0.0 { (v - lo) / span } else { 0.5 })
    }
}

fn eval(map: Colormap, t: f64) -> [f64; 3] {
    match map {
        // Polynomial approximation of Google's Turbo (A. Mikhailov, 2019).
        Colormap::Turbo => {
            let r = [0.13572138, 4.61539260, -42.66032258, 132.13108234, -152.94239396, 59.28637943];
            let g = [0.09140261, 2.19418839, 4.84296658, -14.18503333, 4.27729857, 2.82956604];
            let b = [0.10667330, 12.64194608, -60.58204836, 110.36276771, -89.90310912, 27.34824973];
            let poly = |c: [f64; 6]| c.iter().rev().fold(0.0, |acc, &k| acc * t + k);
            [poly(r), poly(g), poly(b)]
        }
        // Polynomial fit of matplotlib's viridis (degree 6).
        Colormap::Viridis => {
            let c: [[f64; 3]; 7] = [
                [0.2777273272234177, 0.005407344544966578, 0.3340998053353061],
                [0.1050930431085774, 1.404613529898575, 1.384590162594685],
                [-0.3308618287255563, 0.214847559468213, 0.09509516302823659],
                [-4.634230498983486, -5.799100973351585, -19.33244095627987],
                [6.228269936347081, 14.17993336680509, 56.69055260068105],
                [4.776384997670288, -13.74514537774601, -65.35303263337234],
                [-5.435455855934631, 4.645852612178535, 26.3124352495832],
            ];
            let mut out = [0.0; 3];
            for (ch, o) in out.iter_mut().enumerate() {
                *o = c.iter().rev().fold(0.0, |acc, k| acc * t + k[ch]);
            }
            out
        }
    }
}

fn build(map: Colormap) -> [[u8; 3]; 256] {
    let mut out = [[0u8; 3]; 256];
    for (i, o) in out.iter_mut().enumerate() {
        let c = eval(map, i as f64 / 255.0);
        *o = c.map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8);
    }
    out
}

/// The 256 colours of a map.
pub fn lut(map: Colormap) -> &'static [[u8; 3]; 256] {
    static TABLES: std::sync::OnceLock<[[[u8; 3]; 256]; 2]> = std::sync::OnceLock::new();
    let t = TABLES.get_or_init(|| [build(Colormap::Turbo), build(Colormap::Viridis)]);
    &t[map.index() as usize]
}

/// Every map's table packed as `0xAABBGGRR` words, in [`Colormap::index`] order (the shader's layout).
pub fn lut_all() -> Vec<u32> {
    Colormap::ALL.iter().flat_map(|&m| lut(m).iter().map(|c| pack_rgba([c[0], c[1], c[2], 255]))).collect()
}

pub fn pack_rgba(c: [u8; 4]) -> u32 {
    u32::from_le_bytes(c)
}

/// Robust display range of finite values: the `lo`..`hi` quantiles (e.g. 0.02..0.98).
pub fn quantile_range(values: impl Iterator<Item = f32>, lo: f32, hi: f32) -> Option<(f32, f32)> {
    let mut v: Vec<f32> = values.filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(f32::total_cmp);
    let at = |q: f32| v[((v.len() - 1) as f32 * q).round() as usize];
    let (a, b) = (at(lo), at(hi));
    Some(if b > a { (a, b) } else { (a, a + 1e-6_f32.max(a.abs() * 1e-6)) })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ends_match_the_published_maps() {
        // Turbo: blue at 0.15, green near the middle, dark red at 1 (the polynomial fit is
        // near-black at 0); viridis runs dark purple to yellow.
        let t = |v| Colormap::Turbo.map(v);
        let (b, m, r) = (t(0.15), t(0.5), t(1.0));
        assert!(b[2] > b[0] + 100 && b[2] > b[1], "{b:?}");
        assert!(m[1] > 200 && m[1] > m[2], "{m:?}");
        assert!(r[0] > 100 && r[0] > r[1] + 80 && r[0] > r[2] + 80, "{r:?}");
        let v0 = Colormap::Viridis.map(0.0);
        let v1 = Colormap::Viridis.map(1.0);
        assert!(v0[0] > 50 && v0[1] < 20 && v0[2] > 70, "{v0:?}");
        assert!(v1[0] > 230 && v1[1] > 200 && v1[2] < 60, "{v1:?}");
    }

    #[test]
    fn quantiles_ignore_non_finite() {
        let v = [f32::NAN, 1.0, 2.0, 3.0, f32::INFINITY];
        assert_eq!(quantile_range(v.into_iter(), 0.0, 1.0), Some((1.0, 3.0)));
        assert_eq!(quantile_range([f32::NAN].into_iter(), 0.0, 1.0), None);
    }
}
