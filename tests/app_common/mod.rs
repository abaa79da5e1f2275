//! Test data for the app tests: a small landscape + portrait pair cut from the parity
//! fixtures, with a synthetic cross-attention whose peaks are known in closed form.

#![allow(dead_code)]

pub mod fake;

use std::path::Path;

use d2viz::pair::{RunInfo, PairModel};
use d2viz::prediction::{CrossAttention, CrossAttnLayer, Prediction, ViewInput};
use d2viz::tensor::HostTensor;

pub const PATCH: usize = 16;
/// View 1: 256×192 (landscape), view 2: 192×256 (portrait).
pub const SIZE1: (usize, usize) = (256, 192);
pub const SIZE2: (usize, usize) = (192, 256);

fn crop_hw(t: &HostTensor, h: usize, w: usize, ch: usize, last: bool) -> HostTensor {
    // `last`: channels last [1, H, W, C]; else [1, C, H, W] (C = 1 for [1, H, W]).
    let (sh, sw) = if last || ch == 1 && t.shape.len() == 3 { (t.shape[1], t.shape[2]) } else { (t.shape[2], t.shape[3]) };
    let mut out = Vec::with_capacity(h * w * ch);
    if last || t.shape.len() == 3 {
        for y in 0..h {
            for x in 0..w {
                for c in 0..ch {
                    out.push(t.data[(y * sw + x) * ch + c]);
                }
            }
        }
        let shape = if t.shape.len() == 3 { vec![1, h, w] } else { vec![1, h, w, ch] };
        HostTensor::new(shape, out).unwrap()
    } else {
        for c in 0..ch {
            for y in 0..h {
                for x in 0..w {
                    out.push(t.data[c * sh * sw + y * sw + x]);
                }
            }
        }
        HostTensor::new(vec![1, ch, h, w], out).unwrap()
    }
}

/// Target key token (row, col) of query token (r, c) for a head: head 0 mirrors the column,
/// head 1 keeps the cell (clamped to the key grid).
pub fn target_cell(head: usize, r: usize, c: usize, key_grid: (usize, usize)) -> (usize, usize) {
    let (kr, kc) = key_grid;
    let (r, c) = (r.min(kr - 1), c.min(kc - 1));
    if head == 0 { (r, kc - 1 - c) } else { (r, c) }
}

/// q·k = s·(p_t·p_j − |p_j|²/2) peaks at p_j = p_t: per head d = 3 with k_j = (c, r, −|p|²/2)
/// and q_i = s·(c_t, r_t, 1).
fn synthetic_layer(q_grid: (usize, usize), k_grid: (usize, usize), scale: f32) -> (HostTensor, HostTensor) {
    let heads = 2;
    let nq = q_grid.0 * q_grid.1;
    let nk = k_grid.0 * k_grid.1;
    let mut q = Vec::with_capacity(nq * heads * 3);
    for i in 0..nq {
        let (r, c) = (i / q_grid.1, i % q_grid.1);
        for h in 0..heads {
            let (tr, tc) = target_cell(h, r, c, k_grid);
            q.extend([scale * tc as f32, scale * tr as f32, scale]);
        }
    }
    let mut k = Vec::with_capacity(nk * heads * 3);
    for j in 0..nk {
        let (r, c) = ((j / k_grid.1) as f32, (j % k_grid.1) as f32);
        for _ in 0..heads {
            k.extend([c, r, -(c * c + r * r) / 2.0]);
        }
    }
    (HostTensor::new(vec![nq, heads * 3], q).unwrap(), HostTensor::new(vec![nk, heads * 3], k).unwrap())
}

pub fn synthetic_attention() -> CrossAttention {
    let g1 = (SIZE1.1 / PATCH, SIZE1.0 / PATCH);
    let g2 = (SIZE2.1 / PATCH, SIZE2.0 / PATCH);
    // Two layers, the second sharper.
    let layers = [4.0f32, 8.0]
        .iter()
        .map(|&s| {
            let (q1, k2) = synthetic_layer(g1, g2, s);
            let (q2, k1) = synthetic_layer(g2, g1, s);
            CrossAttnLayer { q1, k2, q2, k1 }
        })
        .collect();
    CrossAttention { heads: 2, layers }
}

/// A public fixture's outputs (unpacked once per target folder).
fn fixture(name: &str) -> Prediction {
    let packed = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/public").join(format!("{name}.d2fx"));
    Prediction::load(&d2viz::parity::unpacked(&packed, &Path::new(env!("CARGO_TARGET_TMPDIR")).join("fixtures")).unwrap()).unwrap()
}

/// View 1 cut from `fixture_T_A` (landscape), view 2 from `fixture_T_P` (portrait).
pub fn small_prediction() -> Prediction {
    let (a, b) = (fixture("fixture_T_A"), fixture("fixture_T_P"));
    let (w1, h1) = SIZE1;
    let (w2, h2) = SIZE2;
    Prediction {
        view1: ViewInput { img: crop_hw(&a.view1.img, h1, w1, 3, false) },
        view2: ViewInput { img: crop_hw(&b.view2.img, h2, w2, 3, false) },
        pts3d1: crop_hw(&a.pts3d1, h1, w1, 3, true),
        conf1: crop_hw(&a.conf1, h1, w1, 1, false),
        pts3d2: crop_hw(&b.pts3d2, h2, w2, 3, true),
        conf2: crop_hw(&b.conf2, h2, w2, 1, false),
        dyn_logit1: None,
        dyn_logit2: None,
        attention: Some(synthetic_attention()),
        attn_rows: Default::default(),
    }
}

pub fn small_scene() -> PairModel {
    PairModel::new(small_prediction(), RunInfo { source: "test".into(), ..RunInfo::default() }, PATCH).unwrap()
}

/// The synthetic pair `assets/synthetic/sphere_a` (256×192) as the app opens it without a
/// network: SDAP targets of both orders as predictions, with its ground truth.
pub fn synthetic_gt_path() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/synthetic/sphere_a/gt.safetensors")
}

/// The synthetic pair's scene and its analysis with both orders (computed once per test binary).
pub fn synthetic() -> &'static (std::sync::Arc<PairModel>, std::sync::Arc<d2viz::dynamic::pair_analysis::DynamicResult>) {
    use d2viz::dynamic::pair_analysis::{DynamicResult, ground_truth_predictions};
    static DATA: std::sync::OnceLock<(std::sync::Arc<PairModel>, std::sync::Arc<DynamicResult>)> = std::sync::OnceLock::new();
    DATA.get_or_init(|| {
        let gt = synthetic_gt_path();
        let (fwd, rev, file) = ground_truth_predictions(&gt).unwrap();
        let scene = PairModel::new(fwd, RunInfo { source: "sphere_a".into(), ..RunInfo::default() }, PATCH).unwrap();
        let params = d2viz::dynamic::AnalyzeParams::default();
        let result = DynamicResult::compute(&scene, Some(&rev), Some((gt.as_path(), &file)), &params).unwrap();
        (std::sync::Arc::new(scene), std::sync::Arc::new(result))
    })
}

/// An app state showing the synthetic pair and its analysis.
pub fn synthetic_state(settings: d2viz::app::state::Settings) -> d2viz::app::state::AppState {
    let (scene, result) = synthetic();
    let mut s = d2viz::app::state::AppState { settings, ..Default::default() };
    s.set_scene(scene.clone());
    assert!(s.set_dynamic(result.clone()));
    s
}
