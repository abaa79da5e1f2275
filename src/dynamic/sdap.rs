//! Static-dynamic aligned pointmaps (SDAP, D²USt3R §4.1) from ground truth, and the paper's
//! losses (§4.2) for a prediction.
//!
//! From depths `D1, D2`, intrinsics `K1, K2`, world → camera poses `P1, P2` and the optical flows
//! `f` (1 → 2) and `b` (2 → 1):
//! * `T_21 = P1 P2⁻¹`; `X̄^{1,1} = D1 K1⁻¹ p̃`, `X̄^{2,2} = D2 K2⁻¹ p̃`.
//! * Masks: `M_occ` by the forward–backward check with threshold t, `M_dyn` by comparing each
//!   flow with the camera flow of its view's depth (threshold τ), see [`super::masks`].
//! * SDAP target `X̄^{2,1}` of view 2 in frame 1: static pixels take `T_21 X̄^{2,2}` (warped by pose),
//!   dynamic pixels take `X̄^{1,1}` sampled bilinearly at `p + b(p)` (warped by flow), pixels both
//!   dynamic and occluded have no target (NaN). Symmetrically for view 1 in frame 2 with `f`.
//! * Without `b`, it is derived from `f` by z-buffered splatting ([`splat_backward_flow`]).
//!
//! Losses, with `‖·‖` Euclidean, `z = norm(X^{1,1}, X^{2,1})` the mean point norm over the valid
//! pixels of both views (those with a target and a predicted point; `z̄` the same on the targets
//! `X̄^{1,1}, X̄^{2,1}`), `C` the predicted confidences and `α` DUSt3R's confidence weight:
//! * `L_regr(1,i) = ‖X^{1,1}_i/z − X̄^{1,1}_i/z̄‖`, `L_regr(2,i) = (1 − M_dyn2_i) ‖X^{2,1}_i/z − X̄^{2,1}_i/z̄‖`;
//!   `L_static = Σ_v mean_i (C^{v,1}_i L_regr(v,i) − α log C^{v,1}_i)`.
//! * `L_dyn = mean_{i: M_dyn2 ∧ ¬M_occ2} (C^{2,1}_i ‖X̄^{1,1}_{i+b(i)}/z̄₁ − X^{2,1}_i/z₁‖ − α log C^{2,1}_i)`
//!   `+ mean_{i: M_dyn1 ∧ ¬M_occ1} (C^{1,2}_i ‖X̄^{2,2}_{i+f(i)}/z̄₂ − X^{1,2}_i/z₂‖ − α log C^{1,2}_i)`,
//!   the second term from the reverse run (images swapped) when given; `z₁ = z`, `z̄₁ = z̄`, and
//!   `z₂, z̄₂` the same normalisers of the reverse pair.
//!
//! The paper writes sums over pixels; like DUSt3R's `ConfLoss` we divide each view's sum by its
//! pixel count (the valid pixels for `L_static`, the pixels with a dynamic target for `L_dyn`),
//! so numbers do not scale with the resolution. In `L_static` the dynamic mask sits inside
//! `L_regr` (as the paper's equation), so `−α log C` counts on every valid pixel; in `L_dyn` the
//! masks select the pixels of both parts. The regression-only forms drop `C` and the log term.

use nalgebra::{Isometry3, Point3};

use super::analysis::PairPoints;
use super::camera::Intrinsics;
use super::map::{FlowMap, Map, Mask, PointMap, ScalarMap, is_finite2, is_finite3};
use super::masks::{camera_flow, dynamic_mask, occlusion_mask};
use super::resample::{flow_to_input, to_input};
use crate::error::{Error, Result};

/// Ground truth of a pair.
#[derive(Clone, Debug)]
pub struct GroundTruth {
    /// Camera z, pointmap units; non-finite or ≤ 0 = invalid.
    pub depth1: ScalarMap,
    pub depth2: ScalarMap,
    pub k1: Intrinsics,
    pub k2: Intrinsics,
    pub world_to_cam1: Isometry3<f64>,
    pub world_to_cam2: Isometry3<f64>,
    /// Forward flow f on view-1 pixels.
    pub flow12: FlowMap,
    /// Backward flow b on view-2 pixels; `None` = derive it by splatting f.
    pub flow21: Option<FlowMap>,
}

impl GroundTruth {
    /// View-2 camera → view-1 camera.
    pub fn t_21(&self) -> Isometry3<f64> {
        self.world_to_cam1 * self.world_to_cam2.inverse()
    }

    fn check(&self) -> Result<()> {
        self.depth1.check_size(&self.flow12, "view-1 depth vs forward flow")?;
        if let Some(b) = &self.flow21 {
            self.depth2.check_size(b, "view-2 depth vs backward flow")?;
        }
        Ok(())
    }
}

/// SDAP targets and masks of a pair.
#[derive(Clone, Debug)]
pub struct Sdap {
    pub t_21: Isometry3<f64>,
    pub flow12: FlowMap,
    /// The given backward flow, or the splatted one.
    pub flow21: FlowMap,
    /// `X̄^{1,1}`: view 1 in its own frame.
    pub pts3d_1: PointMap,
    /// `X̄^{2,2}`: view 2 in its own frame.
    pub pts3d_2: PointMap,
    /// SDAP target of view 2 in frame 1.
    pub pts3d_2_in_1: PointMap,
    /// SDAP target of view 1 in frame 2.
    pub pts3d_1_in_2: PointMap,
    pub dyn1: Mask,
    pub dyn2: Mask,
    pub occ1: Mask,
    pub occ2: Mask,
}

fn valid_depth(d: f32) -> bool {
    d.is_finite() && d > 0.0
}

fn unproject_map(depth: &ScalarMap, k: &Intrinsics) -> PointMap {
    Map::from_fn(depth.width, depth.height, |x, y| {
        let d = *depth.get(x, y);
        if !valid_depth(d) {
            return [f32::NAN; 3];
        }
        let p = k.unproject(x as f64, y as f64, d as f64);
        [p.x as f32, p.y as f32, p.z as f32]
    })
}

/// The SDAP target of a view in the other view's frame: static pixels from `static_in_other`,
/// dynamic ones from `other_own` sampled at `p + flow(p)`, dynamic ∧ occluded = NaN.
fn aligned_target(static_in_other: &PointMap, other_own: &PointMap, flow: &FlowMap, dynm: &Mask, occ: &Mask) -> PointMap {
    Map::from_fn(static_in_other.width, static_in_other.height, |x, y| {
        let i = y * static_in_other.width + x;
        if !dynm.data[i] {
            return static_in_other.data[i];
        }
        if occ.data[i] {
            return [f32::NAN; 3];
        }
        let f = flow.data[i];
        other_own.sample_bilinear(x as f32 + f[0], y as f32 + f[1]).unwrap_or([f32::NAN; 3])
    })
}

/// Backward flow from forward flow by splatting: every view-1 pixel `p` lands at `q = p + f(p)`
/// and writes `−f(p)` into the up to 4 view-2 pixels around `q` (exact for locally translational
/// flow). Where several land, the nearest to camera 2 wins (z of `T_12 · D1 K1⁻¹ p̃`, within 1 %
/// counted as a tie), then the one landing closest to the pixel centre. Pixels nothing lands on
/// are unknown (NaN).
pub fn splat_backward_flow(
    flow12: &FlowMap,
    depth1: &ScalarMap,
    k1: &Intrinsics,
    t_12: &Isometry3<f64>,
    width2: usize,
    height2: usize,
) -> Result<FlowMap> {
    depth1.check_size(flow12, "splatting: view-1 depth vs forward flow")?;
    let n2 = width2 * height2;
    let mut out = vec![[f32::NAN; 2]; n2];
    let mut zbuf = vec![f32::INFINITY; n2];
    let mut dbuf = vec![f32::INFINITY; n2];
    for (i, f) in flow12.data.iter().enumerate() {
        let d = depth1.data[i];
        if !is_finite2(f) || !valid_depth(d) {
            continue;
        }
        let (x, y) = flow12.coords(i);
        let p = k1.unproject(x as f64, y as f64, d as f64);
        let z2 = t_12.transform_point(&Point3::from(p)).z as f32;
        let z = if z2 > 0.0 { z2 } else { d };
        let (qx, qy) = (x as f32 + f[0], y as f32 + f[1]);
        let (x0, y0) = (qx.floor(), qy.floor());
        for (nx, ny) in [(x0, y0), (x0 + 1.0, y0), (x0, y0 + 1.0), (x0 + 1.0, y0 + 1.0)] {
            if nx < 0.0 || ny < 0.0 || nx >= width2 as f32 || ny >= height2 as f32 {
                continue;
            }
            let j = ny as usize * width2 + nx as usize;
            let dist = (nx - qx).hypot(ny - qy);
            let front = z < zbuf[j] * 0.99;
            let tie = !front && z <= zbuf[j] * 1.01;
            if front || (tie && dist < dbuf[j]) {
                out[j] = [-f[0], -f[1]];
                zbuf[j] = if front { z } else { zbuf[j].min(z) };
                dbuf[j] = dist;
            }
        }
    }
    Map::new(width2, height2, out)
}

/// SDAP targets and masks from ground truth at dynamic threshold `tau` and occlusion
/// threshold `t` (pixels).
pub fn build(gt: &GroundTruth, tau: f32, t: f32) -> Result<Sdap> {
    gt.check()?;
    let t_21 = gt.t_21();
    let t_12 = t_21.inverse();
    let flow21 = match &gt.flow21 {
        Some(b) => b.clone(),
        None => splat_backward_flow(&gt.flow12, &gt.depth1, &gt.k1, &t_12, gt.depth2.width, gt.depth2.height)?,
    };
    let flow12 = gt.flow12.clone();
    let pts3d_1 = unproject_map(&gt.depth1, &gt.k1);
    let pts3d_2 = unproject_map(&gt.depth2, &gt.k2);
    let static_2_in_1 = pts3d_2.transformed(&t_21);
    let static_1_in_2 = pts3d_1.transformed(&t_12);
    let dyn1 = dynamic_mask(&camera_flow(&gt.depth1, &gt.k1, &gt.k2, &t_12), &flow12, tau)?;
    let dyn2 = dynamic_mask(&camera_flow(&gt.depth2, &gt.k2, &gt.k1, &t_21), &flow21, tau)?;
    let occ1 = occlusion_mask(&flow12, &flow21, t);
    let occ2 = occlusion_mask(&flow21, &flow12, t);
    let pts3d_2_in_1 = aligned_target(&static_2_in_1, &pts3d_1, &flow21, &dyn2, &occ2);
    let pts3d_1_in_2 = aligned_target(&static_1_in_2, &pts3d_2, &flow12, &dyn1, &occ1);
    Ok(Sdap {
        t_21,
        flow12,
        flow21,
        pts3d_1,
        pts3d_2,
        pts3d_2_in_1,
        pts3d_1_in_2,
        dyn1,
        dyn2,
        occ1,
        occ2,
    })
}

impl Sdap {
    /// The targets at network input sizes `(width, height)` per view: resized and cropped as
    /// `infer` prepares images of the ground truth's size (nearest neighbour; 3D points keep their
    /// values, flows are rescaled). Unchanged where the sizes already agree.
    pub fn to_input_size(&self, size1: (usize, usize), size2: (usize, usize)) -> Result<Sdap> {
        let (v1, v2) = ("view-1 ground truth", "view-2 ground truth");
        Ok(Sdap {
            t_21: self.t_21,
            flow12: flow_to_input(&self.flow12, size1, v1)?,
            flow21: flow_to_input(&self.flow21, size2, v2)?,
            pts3d_1: to_input(&self.pts3d_1, size1, v1)?,
            pts3d_2: to_input(&self.pts3d_2, size2, v2)?,
            pts3d_2_in_1: to_input(&self.pts3d_2_in_1, size2, v2)?,
            pts3d_1_in_2: to_input(&self.pts3d_1_in_2, size1, v1)?,
            dyn1: to_input(&self.dyn1, size1, v1)?,
            dyn2: to_input(&self.dyn2, size2, v2)?,
            occ1: to_input(&self.occ1, size1, v1)?,
            occ2: to_input(&self.occ2, size2, v2)?,
        })
    }
}

/// DUSt3R's confidence weight α (its default).
pub const DEFAULT_ALPHA: f64 = 0.2;

/// The paper's losses of one prediction (see the module doc for the exact forms).
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Losses {
    /// `L_static` (confidence-aware).
    pub l_static: f64,
    /// `L_dyn` (confidence-aware).
    pub l_dyn: f64,
    /// `L_static + L_dyn`.
    pub l_total: f64,
    /// Regression-only forms (no confidence, no log term).
    pub l_static_regr: f64,
    pub l_dyn_regr: f64,
    /// Valid pixels per view of the forward pair.
    pub valid_pixels: [usize; 2],
    /// Pixels with a dynamic target: view 2 (forward term), view 1 (reverse term).
    pub dynamic_pixels: [usize; 2],
}

fn as3(p: &[f32; 3]) -> [f64; 3] {
    [p[0] as f64, p[1] as f64, p[2] as f64]
}

fn dist_scaled(a: &[f32; 3], sa: f64, b: &[f32; 3], sb: f64) -> f64 {
    let (a, b) = (as3(a), as3(b));
    ((a[0] / sa - b[0] / sb).powi(2) + (a[1] / sa - b[1] / sb).powi(2) + (a[2] / sa - b[2] / sb).powi(2)).sqrt()
}

fn norm3(p: &[f32; 3]) -> f64 {
    let p = as3(p);
    (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt()
}

/// Mean point norm over the pixels where both maps have a point (DUSt3R's `norm`).
fn pair_norms(gt: [&PointMap; 2], pred: [&PointMap; 2]) -> (f64, f64, [Vec<bool>; 2]) {
    let mut sums = (0.0, 0.0);
    let mut n = 0usize;
    let valid: [Vec<bool>; 2] = std::array::from_fn(|v| {
        gt[v].data.iter().zip(&pred[v].data).map(|(g, p)| is_finite3(g) && is_finite3(p)).collect()
    });
    for v in 0..2 {
        for (i, &ok) in valid[v].iter().enumerate() {
            if ok {
                sums.0 += norm3(&gt[v].data[i]);
                sums.1 += norm3(&pred[v].data[i]);
                n += 1;
            }
        }
    }
    let n = n.max(1) as f64;
    (sums.0 / n, sums.1 / n, valid)
}

struct Term {
    regr: f64,
    conf: f64,
    count: usize,
}

impl Term {
    fn new() -> Self {
        Self { regr: 0.0, conf: 0.0, count: 0 }
    }
    fn add(&mut self, regr: f64, c: f64, alpha: f64) {
        self.regr += regr;
        self.conf += c * regr - alpha * c.ln();
        self.count += 1;
    }
    fn means(&self) -> (f64, f64) {
        if self.count == 0 { (0.0, 0.0) } else { (self.regr / self.count as f64, self.conf / self.count as f64) }
    }
}

/// `L_static`, `L_dyn` and their regression-only forms of a prediction against SDAP targets;
/// `reverse` (images swapped) adds the second term of `L_dyn`.
pub fn losses(forward: &PairPoints, reverse: Option<&PairPoints>, sdap: &Sdap, alpha: f64) -> Result<Losses> {
    let check = |a: &PointMap, b: &PointMap, what: &str| {
        if a.same_size(b) {
            Ok(())
        } else {
            Err(Error::invalid(format!(
                "{what}: prediction {}×{} vs ground truth {}×{}",
                a.width, a.height, b.width, b.height
            )))
        }
    };
    check(&forward.pts1, &sdap.pts3d_1, "view 1")?;
    check(&forward.pts2, &sdap.pts3d_2, "view 2")?;
    if let Some(r) = reverse {
        check(&r.pts1, &sdap.pts3d_2, "reverse view 1")?;
        check(&r.pts2, &sdap.pts3d_1, "reverse view 2")?;
    }
    let (gt_norm, pred_norm, valid) = pair_norms([&sdap.pts3d_1, &sdap.pts3d_2_in_1], [&forward.pts1, &forward.pts2]);
    let conf = |c: f32| c as f64;

    let mut stat = [Term::new(), Term::new()];
    for (i, &ok) in valid[0].iter().enumerate() {
        if ok {
            let r = dist_scaled(&forward.pts1.data[i], pred_norm, &sdap.pts3d_1.data[i], gt_norm);
            stat[0].add(r, conf(forward.conf1.data[i]), alpha);
        }
    }
    for (i, &ok) in valid[1].iter().enumerate() {
        if ok {
            let m = if sdap.dyn2.data[i] { 0.0 } else { 1.0 };
            let r = m * dist_scaled(&forward.pts2.data[i], pred_norm, &sdap.pts3d_2_in_1.data[i], gt_norm);
            stat[1].add(r, conf(forward.conf2.data[i]), alpha);
        }
    }

    let dyn_term = |pred: &PointMap, c: &ScalarMap, target: &PointMap, dynm: &Mask, occ: &Mask, zp: f64, zg: f64| {
        let mut t = Term::new();
        for i in 0..pred.len() {
            if dynm.data[i] && !occ.data[i] && is_finite3(&target.data[i]) && is_finite3(&pred.data[i]) {
                t.add(dist_scaled(&target.data[i], zg, &pred.data[i], zp), conf(c.data[i]), alpha);
            }
        }
        t
    };
    let dyn_fwd = dyn_term(&forward.pts2, &forward.conf2, &sdap.pts3d_2_in_1, &sdap.dyn2, &sdap.occ2, pred_norm, gt_norm);
    let dyn_rev = match reverse {
        Some(r) => {
            let (gt2, pred2, _) = pair_norms([&sdap.pts3d_2, &sdap.pts3d_1_in_2], [&r.pts1, &r.pts2]);
            dyn_term(&r.pts2, &r.conf2, &sdap.pts3d_1_in_2, &sdap.dyn1, &sdap.occ1, pred2, gt2)
        }
        None => Term::new(),
    };
    let (s0, s1, d0, d1) = (stat[0].means(), stat[1].means(), dyn_fwd.means(), dyn_rev.means());
    let l_static = s0.1 + s1.1;
    let l_dyn = d0.1 + d1.1;
    Ok(Losses {
        l_static,
        l_dyn,
        l_total: l_static + l_dyn,
        l_static_regr: s0.0 + s1.0,
        l_dyn_regr: d0.0 + d1.0,
        valid_pixels: [stat[0].count, stat[1].count],
        dynamic_pixels: [dyn_fwd.count, dyn_rev.count],
    })
}
