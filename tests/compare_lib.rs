//! The comparison library on constructed inputs whose answers are known in closed form:
//! attention rows with a known argmax and entropy, a similarity to recover, difference maps and
//! metrics of exact and perturbed estimates.

use d2viz::compare::align::{check_runs_on, check_same_inputs, fit_b_to_a};
use d2viz::compare::attn_stats::{QuerySample, Rows, attention_stats, query_samples};
use d2viz::compare::diff::{depth_scale, difference, mask_stats, scaled_depth_difference, stats, xor};
use d2viz::compare::metrics::{Estimate, Truth, model_metrics};
use d2viz::dynamic::map::{FlowMap, Mask, ScalarMap};
use d2viz::dynamic::metrics::Align;
use d2viz::prediction::{Prediction, ViewInput};
use d2viz::scene::similarity::Similarity;
use d2viz::tensor::HostTensor;
use nalgebra::{UnitQuaternion, Vector3};

const P: usize = 16;

/// A one-hot-ish row over `n` keys: `peak` gets `1 − (n − 1)·ε`, every other key ε.
fn peaked(n: usize, peak: usize, eps: f32) -> Vec<f32> {
    let mut r = vec![eps; n];
    r[peak] = 1.0 - (n - 1) as f32 * eps;
    r
}

fn entropy(row: &[f32]) -> f64 {
    -row.iter().filter(|&&a| a > 0.0).map(|&a| a as f64 * (a as f64).ln()).sum::<f64>()
}

#[test]
fn samples_take_token_centres_with_a_known_correspondence_inside_the_key_image() {
    // 4×3 tokens of 16 px; the flow moves every pixel 20 px right, except an unknown column.
    let (w, h) = (64, 48);
    let flow = FlowMap::from_fn(w, h, |x, _| if x < 16 { [f32::NAN; 2] } else { [20.0, 0.0] });
    let mut occ = Mask::filled(w, h, false);
    occ.data[24 * w + 40] = true; // the centre pixel of token (1, 2)
    let s = query_samples((w, h), (w, h), P, &flow, Some(&occ), |_| true, 0).unwrap();
    // Column 0: unknown flow; column 3: 56 + 20 = 76 is outside a 64-px image; token 6: occluded.
    let tokens: Vec<usize> = s.iter().map(|q| q.token).collect();
    assert_eq!(tokens, vec![1, 2, 5, 9, 10]);
    assert_eq!(s[0].pixel, [24, 8]);
    assert_eq!(s[0].target, [44.0, 8.0]);
    // n evenly spread, ends included.
    let three: Vec<usize> = query_samples((w, h), (w, h), P, &flow, Some(&occ), |_| true, 3).unwrap().iter().map(|q| q.token).collect();
    assert_eq!(three, vec![1, 5, 10]);
    // Tokens without rows are left out; a flow of another size is refused with both sizes.
    let odd: Vec<usize> = query_samples((w, h), (w, h), P, &flow, None, |t| t % 2 == 1, 0).unwrap().iter().map(|q| q.token).collect();
    assert_eq!(odd, vec![1, 5, 9]);
    let e = query_samples((32, 48), (w, h), P, &flow, None, |_| true, 0).unwrap_err().to_string();
    assert!(e.contains("64×48") && e.contains("32×48"), "{e}");
}

#[test]
fn hit_rates_and_entropies_of_rows_with_a_known_argmax() {
    // Key view 4×3 tokens (64×48 px). Three layers, two heads:
    // head 0 peaks on the token holding the target (a hit), head 1, a little higher, on the
    // token two columns along (about 30 px away: a miss at r = 16, a hit at r = 40); layer 2
    // is uniform.
    let key_grid = (3, 4);
    let nk = 12;
    let cell_of = |t: [f32; 2]| ((t[1] + 0.5) / 16.0).floor() as usize * 4 + ((t[0] + 0.5) / 16.0).floor() as usize;
    let samples: Vec<QuerySample> = [[8.0f32, 8.0], [20.0, 24.0], [10.0, 40.0], [30.0, 30.0]]
        .iter()
        .enumerate()
        .map(|(token, &target)| QuerySample { token, pixel: [0, 0], target })
        .collect();
    let targets: Vec<[f32; 2]> = samples.iter().map(|s| s.target).collect();
    let eps = 1e-3;
    let rows = |l: usize, h: usize, t: usize| -> Option<Vec<f32>> {
        let c = cell_of(targets[t]);
        Some(match (l, h) {
            (2, _) => vec![1.0 / nk as f32; nk],
            (_, 0) => peaked(nk, c, eps),
            (_, _) => peaked(nk, (c / 4) * 4 + (c % 4 + 2) % 4, eps / 2.0),
        })
    };
    let s = attention_stats(&Rows { row: &rows, layers: 3, heads: 2, key_grid, patch: P }, &samples, 16.0, None).unwrap();
    assert_eq!((s.layers, s.heads, s.queries, s.key_tokens), (3, 2, 4, nk));
    let hit = |l: Option<usize>, h: Option<usize>| s.hit_rate[s.index(l, h)];
    let ent = |l: Option<usize>, h: Option<usize>| s.entropy[s.index(l, h)];
    for l in 0..2 {
        assert_eq!(hit(Some(l), Some(0)), 1.0, "layer {l} head 0 peaks on the target's token");
        assert_eq!(hit(Some(l), Some(1)), 0.0, "layer {l} head 1 peaks 32 px away");
        // The head mean peaks where head 1 does.
        assert_eq!(hit(Some(l), None), 0.0);
    }
    // A uniform row's argmax is key 0 (ties go to the first): a hit only for the target at (8, 8).
    assert_eq!(hit(Some(2), Some(0)), 0.25);
    let peaked_entropy = entropy(&peaked(nk, 0, eps)) as f32;
    assert!((ent(Some(0), Some(0)) - peaked_entropy).abs() < 1e-5);
    assert!((ent(Some(2), Some(1)) - (nk as f32).ln()).abs() < 1e-5, "uniform: ln N");
    assert!((s.max_entropy() - (nk as f32).ln()).abs() < 1e-6);
    assert_eq!(hit(Some(2), None), 0.25);
    // The layer mean of head 0: (peak + peak + uniform) / 3 still peaks on the target.
    assert_eq!((hit(None, Some(0)), hit(None, Some(1)), hit(None, None)), (1.0, 0.0, 0.0));
    let mean_row: Vec<f32> = (0..nk).map(|j| (2.0 * peaked(nk, 5, eps)[j] + 1.0 / nk as f32) / 3.0).collect();
    assert!((ent(None, Some(0)) - entropy(&mean_row) as f32).abs() < 1e-4);
    // A wider radius turns head 1's misses into hits.
    let wide = attention_stats(&Rows { row: &rows, layers: 3, heads: 2, key_grid, patch: P }, &samples, 40.0, None).unwrap();
    assert_eq!(wide.hit_rate[wide.index(Some(0), Some(1))], 1.0);
    // A missing row is an error naming it (layers and heads counted from 1).
    let holes = |l: usize, h: usize, t: usize| if l == 1 && h == 1 { None } else { rows(l, h, t) };
    let e = attention_stats(&Rows { row: &holes, layers: 3, heads: 2, key_grid, patch: P }, &samples, 16.0, None).unwrap_err().to_string();
    assert!(e.contains("layer 2, head 2"), "{e}");
    let cancel = std::sync::atomic::AtomicBool::new(true);
    assert!(matches!(attention_stats(&Rows { row: &rows, layers: 3, heads: 2, key_grid, patch: P }, &samples, 16.0, Some(&cancel)), Err(d2viz::Error::Cancelled)));
}

fn tensor(shape: Vec<usize>, data: Vec<f32>) -> HostTensor {
    HostTensor::new(shape, data).unwrap()
}

/// A prediction of two `w × h` views with the given points and confidences.
fn prediction(w: usize, h: usize, pts: [Vec<[f32; 3]>; 2], conf: [Vec<f32>; 2]) -> Prediction {
    let img = || ViewInput { img: tensor(vec![1, 3, h, w], vec![0.0; 3 * w * h]) };
    let [p1, p2] = pts;
    let [c1, c2] = conf;
    let flat = |p: Vec<[f32; 3]>| tensor(vec![1, h, w, 3], p.into_iter().flatten().collect());
    Prediction {
        view1: img(),
        view2: img(),
        pts3d1: flat(p1),
        conf1: tensor(vec![1, h, w], c1),
        pts3d2: flat(p2),
        conf2: tensor(vec![1, h, w], c2),
        dyn_logit1: None,
        dyn_logit2: None,
        attention: None,
        attn_rows: Default::default(),
    }
}

#[test]
fn the_fit_recovers_b_to_a_on_confident_pixels() {
    let (w, h) = (32, 16);
    let pts = |v: usize| -> Vec<[f32; 3]> {
        (0..w * h).map(|i| [(i % w) as f32 * 0.1 - 1.5, (i / w) as f32 * 0.1 - 0.8 + v as f32 * 0.3, 2.0 + ((i * 7919) % 97) as f32 * 0.01]).collect()
    };
    let truth = Similarity { scale: 0.6, rotation: UnitQuaternion::from_euler_angles(0.2, -0.4, 0.1), translation: Vector3::new(0.3, -0.1, 0.9) };
    let a_pts = [pts(0), pts(1)];
    // B = truth⁻¹(A): the fit of B onto A must give `truth`. Unconfident pixels are wild.
    let inv = truth.inverse();
    let mut b_pts = a_pts.clone().map(|v| v.iter().map(|p| inv.apply_f32(p)).collect::<Vec<_>>());
    let mut conf_b = [vec![5.0f32; w * h], vec![5.0; w * h]];
    for k in (0..w * h).step_by(3) {
        b_pts[0][k] = [50.0, -20.0, 3.0];
        conf_b[0][k] = 1.5;
    }
    let a = prediction(w, h, a_pts, [vec![4.0; w * h], vec![4.0; w * h]]);
    let b = prediction(w, h, b_pts.clone(), conf_b.clone());
    let fit = fit_b_to_a(&a, &b, 3.0).unwrap();
    assert!(fit.confident);
    assert_eq!(fit.points, 2 * w * h - (w * h).div_ceil(3));
    assert!((fit.sim.scale - truth.scale).abs() < 1e-4, "{}", fit.sim.scale);
    assert!(fit.sim.rotation.angle_to(&truth.rotation) < 1e-4);
    assert!((fit.sim.translation - truth.translation).norm() < 1e-3);
    assert!(fit.rms < 1e-3, "{}", fit.rms);
    // With no pixel confident, every finite pixel takes part (and the wild ones spoil the fit).
    let b_unsure = prediction(w, h, b_pts, [vec![1.2; w * h], vec![1.2; w * h]]);
    let loose = fit_b_to_a(&a, &b_unsure, 3.0).unwrap();
    assert!(!loose.confident && loose.points == 2 * w * h && loose.rms > 0.1);
    // Different input sizes or a patch that does not divide them: one line naming the sizes.
    let other = prediction(16, 16, [vec![[0.0, 0.0, 1.0]; 256], vec![[0.0, 0.0, 1.0]; 256]], [vec![5.0; 256], vec![5.0; 256]]);
    let e = check_same_inputs(&a, &other).unwrap_err().to_string();
    assert!(e.contains("16×16") && e.contains("32×16"), "{e}");
    assert!(check_runs_on(&a, 16).is_ok());
    let e = check_runs_on(&a, 14).unwrap_err().to_string();
    assert!(e.contains("patch size 14") && e.contains("32×16"), "{e}");
}

#[test]
fn difference_maps_are_exactly_zero_for_equal_results_and_scale_aligned_otherwise() {
    let d: Vec<f32> = (0..100).map(|i| 1.0 + (i as f32 * 0.37).sin().abs() * 3.0 + i as f32 * 1e-3).collect();
    let d2: Vec<f32> = d.iter().map(|x| x * 0.75 + 0.01).collect();
    // Equal inputs computed apart (not the same buffer): s is exactly 1, every difference 0.
    let copy: Vec<f32> = d.iter().map(|x| x * 1.0).collect();
    let s = depth_scale(&[&d, &d2], &[&copy, &d2.clone()]).unwrap();
    assert_eq!(s, 1.0);
    assert!(scaled_depth_difference(&d, &copy, s).iter().all(|&v| v == 0.0));
    assert_eq!(stats(&difference(&d2, &d2.clone()).unwrap()).max_abs, 0.0);
    // B = A / 2 exactly: s = 2 and the depth difference vanishes; the confidence one does not.
    let half: Vec<f32> = d.iter().map(|x| x / 2.0).collect();
    let s = depth_scale(&[&d], &[&half]).unwrap();
    assert!((s - 2.0).abs() < 1e-12);
    assert!(stats(&scaled_depth_difference(&d, &half, s)).max_abs < 1e-5);
    let st = stats(&difference(&d, &half).unwrap());
    assert!((st.mean_abs - d.iter().map(|x| (x / 2.0) as f64).sum::<f64>() / 100.0).abs() < 1e-5);
    // Invalid depths (≤ 0, NaN) count neither in s nor in the map.
    let mut bad = half.clone();
    bad[3] = -1.0;
    bad[4] = f32::NAN;
    let diff = scaled_depth_difference(&d, &bad, depth_scale(&[&d], &[&bad]).unwrap());
    assert!(diff[3].is_nan() && diff[4].is_nan());
    assert_eq!(stats(&diff).count, 98);
    assert!(difference(&d, &d[..5]).is_err());
    // xor: set where exactly one is.
    let a = Mask::new(2, 2, vec![true, false, true, false]).unwrap();
    let b = Mask::new(2, 2, vec![true, true, false, false]).unwrap();
    let x = xor(&a, &b).unwrap();
    assert_eq!(x.data, vec![false, true, true, false]);
    assert_eq!(mask_stats(&x).mean_abs, 0.5);
    assert_eq!(mask_stats(&xor(&a, &a.clone()).unwrap()).max_abs, 0.0);
}

#[test]
fn metrics_of_an_exact_and_of_a_perturbed_estimate() {
    let (w, h) = (8, 6);
    let gt_depth = ScalarMap::from_fn(w, h, |x, y| 2.0 + x as f32 * 0.5 + y as f32 * 0.25);
    let flow = FlowMap::from_fn(w, h, |x, _| [x as f32 * 0.5, 1.0]);
    let dynamic = Mask::from_fn(w, h, |x, y| x >= 5 && y < 3);
    let truth = Truth { depth: [Some(&gt_depth), Some(&gt_depth)], flow21: Some(&flow), visible2: None, dynamic: [Some(&dynamic), Some(&dynamic)] };
    // An affine copy of the depth is exact after the alignment.
    let scaled = gt_depth.map(|d| 0.5 * d + 3.0);
    let exact = Estimate { depth: [Some(&scaled), Some(&gt_depth)], flow21: Some(&flow), dynamic: [Some(&dynamic), None] };
    let m = model_metrics(&exact, &truth, Align::Depth).unwrap();
    assert!(m.abs_rel.unwrap() < 1e-6 && m.delta1 == Some(1.0));
    assert_eq!((m.epe, m.mask_iou, m.depth_pixels), (Some(0.0), Some(1.0), 2 * w * h));
    // One flow vector 3-4-5 off, half of the dynamic pixels missed.
    let mut f2 = flow.clone();
    f2.data[0] = [f2.data[0][0] + 3.0, f2.data[0][1] + 4.0];
    let half = Mask::from_fn(w, h, |x, y| x >= 5 && y < 3 && x % 2 == 1);
    let off = Estimate { depth: [Some(&scaled), None], flow21: Some(&f2), dynamic: [Some(&half), Some(&half)] };
    let m = model_metrics(&off, &truth, Align::Depth).unwrap();
    assert!((m.epe.unwrap() - 5.0 / (w * h) as f64).abs() < 1e-9);
    assert_eq!(m.mask_iou, Some(half.count() as f64 / dynamic.count() as f64));
    assert_eq!(m.depth_pixels, w * h);
    // Missing inputs give no number, never a made-up one; visible2 restricts the EPE.
    let visible = Mask::from_fn(w, h, |x, y| (x, y) != (0, 0));
    let t2 = Truth { visible2: Some(&visible), ..truth };
    assert_eq!(model_metrics(&off, &t2, Align::Depth).unwrap().epe, Some(0.0));
    let none = model_metrics(&Estimate::default(), &truth, Align::Depth).unwrap();
    assert_eq!((none.abs_rel, none.delta1, none.epe, none.mask_iou), (None, None, None, None));
}
