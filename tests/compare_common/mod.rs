//! Two results on the synthetic pair `assets/synthetic/sphere_a` whose differences are known by
//! construction, for the compare-mode tests:
//!
//! * A: the pair's SDAP targets as the prediction (both orders), with a cross-attention whose
//!   argmax per layer and head is chosen: the true correspondence (from the ground-truth flow),
//!   the same cell, or the mirrored column;
//! * B: A's points scaled by [`B_SCALE`], view 1's moved along their rays by a ±6 % ripple
//!   (depth differs after the scale, projections do not), a patch of view 2's back wall
//!   ([`B_MOVED`]) shifted sideways (B finds it dynamic), confidence ramps instead of A's
//!   constant, and other attention choices; B's analysis has one order (as from `--pred-b`), so
//!   B has no view-1 mask and no occlusion mask to hide the moved patch behind.
//!
//! The attention is the closed form of `tests/app_common`: per head `d = 3`, key `j` at cell
//! `p_j` is `(c, r, −|p_j|²/2)` and a query aimed at cell `p_t` is `s·(c_t, r_t, 1)`, so `q·k` peaks
//! exactly at `p_t`.

#![allow(dead_code)]

use std::path::PathBuf;
use std::sync::{Arc, OnceLock};

use d2viz::compare::model_b::ModelB;
use d2viz::dynamic::pair_analysis::{DynamicResult, ground_truth_predictions};
use d2viz::pair::{RunInfo, PairModel};
use d2viz::app::state::{AppState, Settings};
use d2viz::dynamic::formats::{GtFile, read_gt};
use d2viz::dynamic::map::FlowMap;
use d2viz::prediction::{CrossAttention, CrossAttnLayer, Prediction};
use d2viz::tensor::HostTensor;

pub const PATCH: usize = 16;
/// Both views are 256×192: 16 × 12 tokens.
pub const SIZE: (usize, usize) = (256, 192);
pub const GRID: (usize, usize) = (12, 16);
pub const B_SCALE: f32 = 1.6;
/// View-2 pixels (x0..x1, y0..y1) whose points B moves sideways.
pub const B_MOVED: (usize, usize, usize, usize) = (20, 80, 16, 56);

/// Where a head's query looks.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Aim {
    /// The cell holding the true correspondence.
    True,
    /// The true cell, one column to the right.
    TrueShifted,
    /// The query's own cell.
    Same,
    /// The query's cell, column mirrored.
    Mirror,
}

/// A's choices per layer (three layers) and head (two heads), then B's.
pub const AIMS_A: [[Aim; 2]; 3] = [[Aim::True, Aim::Same], [Aim::True, Aim::True], [Aim::Mirror, Aim::True]];
pub const AIMS_B: [[Aim; 2]; 3] = [[Aim::Same, Aim::Mirror], [Aim::TrueShifted, Aim::True], [Aim::True, Aim::Same]];
const SHARPNESS: [f32; 3] = [2.0, 5.0, 9.0];

pub fn gt_path() -> PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/synthetic/sphere_a/gt.safetensors")
}

/// The key cell `(row, col)` a query token of a view aims at; `flow` maps its pixels into the other view.
pub fn aim_cell(aim: Aim, token: usize, flow: &FlowMap) -> (usize, usize) {
    let (rows, cols) = GRID;
    let (r, c) = (token / cols, token % cols);
    let truth = || {
        let (x, y) = (c * PATCH + PATCH / 2, r * PATCH + PATCH / 2);
        let f = flow.get(x, y);
        if !(f[0].is_finite() && f[1].is_finite()) {
            return (r, c);
        }
        let cell = |v: f32, n: usize| (((v + 0.5) / PATCH as f32).floor().max(0.0) as usize).min(n - 1);
        (cell(y as f32 + f[1], rows), cell(x as f32 + f[0], cols))
    };
    match aim {
        Aim::True => truth(),
        Aim::TrueShifted => {
            let (tr, tc) = truth();
            (tr, (tc + 1).min(cols - 1))
        }
        Aim::Same => (r, c),
        Aim::Mirror => (r, cols - 1 - c),
    }
}

/// q (queries of one view aimed by `aims`) and k (keys of the other view) of one layer.
fn qk(aims: [Aim; 2], flow: &FlowMap, s: f32) -> (HostTensor, HostTensor) {
    let n = GRID.0 * GRID.1;
    let mut q = Vec::with_capacity(n * 6);
    for t in 0..n {
        for aim in aims {
            let (tr, tc) = aim_cell(aim, t, flow);
            q.extend([s * tc as f32, s * tr as f32, s]);
        }
    }
    let mut k = Vec::with_capacity(n * 6);
    for j in 0..n {
        let (r, c) = ((j / GRID.1) as f32, (j % GRID.1) as f32);
        for _ in 0..2 {
            k.extend([c, r, -(c * c + r * r) / 2.0]);
        }
    }
    (HostTensor::new(vec![n, 6], q).unwrap(), HostTensor::new(vec![n, 6], k).unwrap())
}

/// Cross-attention of both directions with the given aims; `flows` = [f on view 1, b on view 2].
pub fn attention(aims: &[[Aim; 2]; 3], flows: &[FlowMap; 2]) -> CrossAttention {
    let layers = aims
        .iter()
        .zip(SHARPNESS)
        .map(|(&a, s)| {
            let (q1, k2) = qk(a, &flows[0], s);
            let (q2, k1) = qk(a, &flows[1], s);
            CrossAttnLayer { q1, k2, q2, k1 }
        })
        .collect();
    CrossAttention { heads: 2, layers }
}

/// The ground truth and its flows at the input pixels (the SDAP build the app uses).
pub fn truth() -> &'static (GtFile, [FlowMap; 2]) {
    static T: OnceLock<(GtFile, [FlowMap; 2])> = OnceLock::new();
    T.get_or_init(|| {
        let file = read_gt(&gt_path()).unwrap();
        let s = d2viz::dynamic::sdap::build(&file.gt, 3.0, 1.0).unwrap();
        (file, [s.flow12, s.flow21])
    })
}

fn map_points(t: &HostTensor, mut f: impl FnMut(usize, [f32; 3]) -> [f32; 3]) -> HostTensor {
    let data = t.data.chunks_exact(3).enumerate().flat_map(|(i, p)| f(i, [p[0], p[1], p[2]])).collect();
    HostTensor::new(t.shape.clone(), data).unwrap()
}

/// B's version of A's prediction (see the module doc).
fn perturb(p: &Prediction) -> Prediction {
    let (w, h) = SIZE;
    let mut b = p.clone();
    b.pts3d1 = map_points(&p.pts3d1, |i, q| {
        let ripple = 1.0 + 0.06 * ((i % w) as f32 / 14.0).sin();
        q.map(|v| v * B_SCALE * ripple)
    });
    let (x0, x1, y0, y1) = B_MOVED;
    b.pts3d2 = map_points(&p.pts3d2, |i, q| {
        let moved = (x0..x1).contains(&(i % w)) && (y0..y1).contains(&(i / w));
        let shift = if moved { 1.0 } else { 0.0 };
        [(q[0] + shift) * B_SCALE, q[1] * B_SCALE, q[2] * B_SCALE]
    });
    let ramp = |horizontal: bool| {
        let data = (0..w * h).map(|i| if horizontal { 4.0 + 8.0 * (i % w) as f32 / w as f32 } else { 4.0 + 8.0 * (i / w) as f32 / h as f32 }).collect();
        HostTensor::new(vec![1, h, w], data).unwrap()
    };
    b.conf1 = ramp(true);
    b.conf2 = ramp(false);
    b
}

/// A's scene, B's result beside it and both analyses, made once per test binary.
pub fn results() -> &'static (Arc<PairModel>, Arc<ModelB>, Arc<DynamicResult>, Arc<DynamicResult>) {
    static R: OnceLock<(Arc<PairModel>, Arc<ModelB>, Arc<DynamicResult>, Arc<DynamicResult>)> = OnceLock::new();
    R.get_or_init(|| {
        let gt = gt_path();
        let (file, flows) = truth();
        let (mut fwd, rev, _) = ground_truth_predictions(&gt).unwrap();
        let mut fwd_b = perturb(&fwd);
        fwd.attention = Some(attention(&AIMS_A, flows));
        fwd_b.attention = Some(attention(&AIMS_B, flows));
        let params = d2viz::dynamic::AnalyzeParams::default();
        let info = |s: &str, f: &str| RunInfo { source: s.into(), family: Some(f.into()), ..RunInfo::default() };
        let a = PairModel::new(fwd, info("truth.pth", "SDAP targets"), PATCH).unwrap();
        let b = PairModel::new(fwd_b, info("perturbed.pth", "scaled, rippled"), PATCH).unwrap();
        let ra = DynamicResult::compute(&a, Some(&rev), Some((gt.as_path(), file)), &params).unwrap();
        let rb = DynamicResult::compute(&b, None, Some((gt.as_path(), file)), &params).unwrap();
        let mb = ModelB::new(&a.pred, b).unwrap();
        (Arc::new(a), Arc::new(mb), Arc::new(ra), Arc::new(rb))
    })
}

/// An app state showing A and B with their analyses, the query pinned at `query` (view, x, y).
pub fn state(settings: Settings, query: (usize, usize, usize)) -> AppState {
    let (scene, b, ra, rb) = results();
    let mut s = AppState { settings, ..AppState::default() };
    s.set_compared(scene.clone(), Some(Ok(b.clone())));
    assert!(s.set_dynamic(ra.clone()));
    assert!(s.set_b_dynamic(rb.clone()));
    s.pin(query.0, query.1, query.2);
    s.update_queries();
    s
}
