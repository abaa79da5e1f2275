//! Global alignment on the synthetic multi-view scene (`d2viz::scene::synthetic`): analytic
//! gradients against finite differences, the acceptance bounds of issue 9 (and that the
//! initialisation alone misses some of them), determinism across thread counts, known focal and
//! poses held fixed.

use d2viz::scene::optimize::OptimOptions;
use d2viz::scene::synthetic::Errors;
use d2viz::scene::synthetic::{Imperfections, SceneSpec, generate};
use d2viz::scene::{AlignOptions, Aligner, SceneGraph};

fn lcg(seed: &mut u64) -> f64 {
    *seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
    (*seed >> 11) as f64 / (1u64 << 53) as f64 - 0.5
}

/// Central differences of the loss against the analytic gradient, at a perturbed point (so no
/// residual is near zero and the quaternions are not unit).
fn check_gradient(opts: &AlignOptions, optimize_pp_values: bool) {
    let truth = generate(&SceneSpec::still(3, 12, 9));
    let pairs = truth.predict(&SceneGraph::Complete.pairs(3).unwrap(), &Imperfections::default());
    let mut al = Aligner::new(&pairs, None, opts).unwrap();
    al.set_exact(true);
    let mut seed = 5;
    for v in al.params.values.iter_mut() {
        *v += 0.05 * lcg(&mut seed);
    }
    if optimize_pp_values {
        for n in 0..3 {
            let b = al.params.layout.image(n);
            al.params.values[b + 8] = 0.3 * lcg(&mut seed);
            al.params.values[b + 9] = 0.3 * lcg(&mut seed);
        }
    }
    let (loss, grad) = al.loss_and_grad();
    let small = al.params.layout.depth_start[0];
    // Every pose, focal, principal-point and edge parameter, and a spread of depth pixels.
    let mut idx: Vec<usize> = (0..small).collect();
    idx.extend((small..al.params.values.len()).step_by(17));
    let scale = grad.iter().map(|g| g.abs()).fold(0.0, f64::max);
    let mut worst: f64 = 0.0;
    for k in idx {
        let h = 1e-6 * (1.0 + al.params.values[k].abs());
        let v0 = al.params.values[k];
        al.params.values[k] = v0 + h;
        let lp = al.loss();
        al.params.values[k] = v0 - h;
        let lm = al.loss();
        al.params.values[k] = v0;
        let fd = (lp - lm) / (2.0 * h);
        let err = (fd - grad[k]).abs() / scale;
        worst = worst.max(err);
        // f64 throughout: central differences agree to ~1e-8 of the largest gradient; 1e-6 leaves
        // room for the curvature of the norms and still catches any wrong term (those are O(1)).
        assert!(err < 1e-6, "parameter {k}: analytic {} vs finite difference {fd} (loss {loss})", grad[k]);
    }
    assert!(worst > 0.0);
    // The f32 kernel the optimiser runs gives the same loss and gradient to f32 precision.
    al.set_exact(false);
    let (loss32, grad32) = al.loss_and_grad();
    assert!((loss32 - loss).abs() < 1e-6 * loss, "f32 loss {loss32} vs f64 {loss}");
    let worst32 = grad.iter().zip(&grad32).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max) / scale;
    assert!(worst32 < 1e-5, "f32 gradient differs by {worst32} of the largest");
}

#[test]
fn gradient_matches_finite_differences() {
    check_gradient(&AlignOptions::default(), true);
}

#[test]
fn gradient_matches_finite_differences_without_scale_normalisation() {
    // Known poses switch the pair-scale normalisation off: the other branch of the scale gradient.
    let truth = generate(&SceneSpec::still(3, 12, 9));
    let opts = AlignOptions { poses: Some(truth.cam_to_world.clone()), ..Default::default() };
    check_gradient(&opts, false);
}

/// Issue 9's bounds: relative rotations within 0.5°, camera centres within 3 % of the spread
/// after a similarity, focal within 1 %, depth AbsRel below 1 %.
fn within_bounds(e: &Errors) -> bool {
    e.rotation_deg < 0.5 && e.centre < 0.03 && e.focal < 0.01 && e.depth_absrel < 0.01
}

#[test]
fn static_scene_meets_the_bounds_the_initialisation_misses() {
    // 5 cameras, complete graph (20 pairs), a scale per pass, ±1.5 % focal error, 0.4° pose
    // error, ray noise growing as confidence falls and 2 % low-confidence outliers, at 128×96: at
    // 64×48 the focal came out 1.05 % off with a scale per pass (it was ≤ 0.82 % when both orders
    // of a pair shared one scale), the resolution rather than the aligner limiting it.
    let truth = generate(&SceneSpec::still(5, 128, 96));
    let pairs = truth.predict(&SceneGraph::Complete.pairs(5).unwrap(), &Imperfections::default());
    let mut al = Aligner::new(&pairs, None, &AlignOptions::default()).unwrap();
    assert!(al.warnings.is_empty(), "{:?}", al.warnings);
    let init = truth.errors(&al.scene());
    let init_loss = al.loss();
    let losses = al.run(|_| {}, None).unwrap();
    let fin = truth.errors(&al.scene());
    eprintln!("init:  {init}\nfinal: {fin}");
    assert_eq!(losses.len(), 300);
    assert_eq!(losses[0], init_loss);
    assert!(al.loss() < 0.6 * init_loss, "loss {} → {}", init_loss, al.loss());
    assert!(within_bounds(&fin), "aligned: {fin}");
    assert!(init.rotation_deg > 0.5 && init.focal > 0.01 && init.depth_absrel > 0.01, "the initialisation alone should miss these bounds: {init}");
}

#[test]
fn dynamic_scene_stays_on_its_trajectory_only_with_its_masks() {
    // A sphere covering 18–31 % of each frame moves 0.5 units a frame; in each pair's view 2 it
    // sits where it was at view 1's time (D²USt3R's aligned pointmaps), so it disagrees with the
    // frame's own geometry.
    let truth = generate(&SceneSpec::moving(5, 64, 48));
    let pairs = truth.predict(&SceneGraph::Complete.pairs(5).unwrap(), &Imperfections::default());
    let run = |masks| {
        let mut al = Aligner::new(&pairs, masks, &AlignOptions::default()).unwrap();
        al.run(|_| {}, None).unwrap();
        truth.errors(&al.scene())
    };
    let with = run(Some(truth.dynamic.clone()));
    let without = run(None);
    eprintln!("with masks:    {with}\nwithout masks: {without}");
    // The trajectory: relative rotations and camera centres.
    assert!(with.rotation_deg < 0.5 && with.centre < 0.03, "with masks: {with}");
    assert!(without.rotation_deg > 1.0, "without masks the moving sphere should bend the trajectory: {without}");
}

#[test]
fn the_pipelines_masks_keep_the_trajectory() {
    // The pipeline's own masks (dynamic analysis of every pair, both orders); at 128×96, as
    // the analysis's pixel thresholds (PnP 5 px, τ 3 px) are meant for network-sized images
    // and 64×48 is too coarse for them. Takes ~5 s in the dev profile.
    let truth = generate(&SceneSpec::moving(5, 128, 96));
    let pairs = truth.predict(&SceneGraph::Complete.pairs(5).unwrap(), &Imperfections::default());
    let (masks, notes) = d2viz::scene::dynamic::dynamic_masks(&pairs, &d2viz::scene::dynamic::sequence_params());
    assert!(notes.is_empty(), "{notes:?}");
    for (t, (m, tm)) in masks.iter().zip(&truth.dynamic).enumerate() {
        let hit = m.data.iter().zip(&tm.data).filter(|(a, b)| **a && **b).count();
        // Measured: ≥ 0.97 of the sphere's pixels, plus its surroundings (IoU ~0.5).
        assert!(hit as f64 >= 0.9 * tm.count() as f64, "frame {t}: the mask covers {hit} of {} sphere pixels", tm.count());
        assert!(m.count() < 3 * tm.count(), "frame {t}: {} pixels masked for {} on the sphere", m.count(), tm.count());
    }
    let mut al = Aligner::new(&pairs, Some(masks), &AlignOptions::default()).unwrap();
    al.run(|_| {}, None).unwrap();
    let e = truth.errors(&al.scene());
    eprintln!("{e}");
    assert!(e.rotation_deg < 0.5 && e.centre < 0.03, "{e}");
}

#[test]
fn alignment_is_the_same_on_one_thread_and_on_all() {
    let truth = generate(&SceneSpec::still(5, 64, 48));
    let pairs = truth.predict(&SceneGraph::SlidingWindow { size: 2, cyclic: false }.pairs(5).unwrap(), &Imperfections::default());
    let opts = AlignOptions { optim: OptimOptions { niter: 20, ..Default::default() }, ..Default::default() };
    let run = || {
        let mut al = Aligner::new(&pairs, None, &opts).unwrap();
        al.run(|_| {}, None).unwrap();
        al.params.values
    };
    let all = run();
    let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap().install(run);
    let three = rayon::ThreadPoolBuilder::new().num_threads(3).build().unwrap().install(run);
    assert!(all == one && one == three, "results differ between thread counts");
}

#[test]
fn known_focal_and_poses_are_held_fixed() {
    let truth = generate(&SceneSpec::still(5, 64, 48));
    let pairs = truth.predict(&SceneGraph::Complete.pairs(5).unwrap(), &Imperfections::default());
    let opts = AlignOptions {
        init: d2viz::scene::init::InitOptions { focal: Some(truth.spec.focal), ..Default::default() },
        poses: Some(truth.cam_to_world.clone()),
        optim: OptimOptions { niter: 100, ..Default::default() },
        ..Default::default()
    };
    let mut al = Aligner::new(&pairs, None, &opts).unwrap();
    al.run(|_| {}, None).unwrap();
    let scene = al.scene();
    for n in 0..5 {
        assert!((scene.focal[n] - truth.spec.focal).abs() < 1e-9 * truth.spec.focal, "focal {n}: {}", scene.focal[n]);
        let d = (scene.cam_to_world[n].to_homogeneous() - truth.cam_to_world[n].to_homogeneous()).abs().max();
        assert!(d < 1e-9, "pose {n} moved by {d}");
    }
    // With the truth held, the depths (in the poses' metric scale: no normalisation) come out right.
    let e = truth.errors(&scene);
    assert!(e.depth_absrel < 0.01, "{e}");
    let bad = AlignOptions { poses: Some(truth.cam_to_world[..3].to_vec()), ..Default::default() };
    assert!(Aligner::new(&pairs, None, &bad).err().unwrap().to_string().contains("3 known poses for 5 frames"));
}

