//! The dynamic analysis, the sequence masks and the alignment on predictions shaped like a real
//! network's (`scene::synthetic` with [`Imperfections::default`]): every forward pass at a scale
//! of its own, per-pass focal error, noise that grows as confidence falls, low-confidence outliers.

use d2viz::dynamic::analysis::{AnalyzeParams, Geometry, PairPoints};
use d2viz::dynamic::Mask;
use d2viz::scene::synthetic::{Imperfections, SceneSpec, SyntheticScene, generate};

fn scaled(p: &PairPoints, s: f32) -> PairPoints {
    let mut q = p.clone();
    q.pts1.data.iter_mut().chain(q.pts2.data.iter_mut()).for_each(|v| v.iter_mut().for_each(|c| *c *= s));
    q
}

fn pair_of(scene: &SyntheticScene, i: usize, j: usize, imp: &Imperfections) -> (PairPoints, PairPoints) {
    let mut p = scene.predict_pairs(&[(i, j), (j, i)], imp);
    let r = p.pop().unwrap().points;
    (p.pop().unwrap().points, r)
}

/// IoU of the derived mask against the truth over the pixels the analysis can judge (neither
/// truly occluded nor found unmatched): an occluded pixel's flow says nothing about its motion.
fn iou_judged(derived: &Mask, truth: &Mask, out: &[&Mask]) -> f64 {
    let keep = |m: &Mask| Mask { data: m.data.iter().enumerate().map(|(k, &b)| b && !out.iter().any(|o| o.data[k])).collect(), ..m.clone() };
    keep(derived).iou(&keep(truth)).unwrap()
}

/// A pair from the middle of an 8-frame arc of the busy scene (three spheres, 12 px/frame).
fn busy_pair() -> (SyntheticScene, PairPoints, PairPoints) {
    let scene = generate(&SceneSpec::busy(8, 256, 192, 12.0));
    let (f, r) = pair_of(&scene, 3, 4, &Imperfections::default());
    (scene, f, r)
}

#[test]
fn the_analysis_is_invariant_to_the_scale_of_either_pass() {
    let (_, f, r) = busy_pair();
    let base = Geometry::new(&f, Some(&r), &AnalyzeParams::default()).unwrap();
    let m0 = base.masks(3.0, 1.0);
    // Without the rescaling, a reverse pass at another scale than the forward one floods view
    // 2's mask (its depth enters view 2's camera flow); the generator's passes differ in scale.
    let s = base.reverse_scale.unwrap();
    assert!(!(0.9..1.1).contains(&s), "the passes should come at different scales, ratio {s}");
    for (fs, rs) in [(1.0, 0.3), (1.0, 2.3), (0.5, 1.0), (3.0, 0.7)] {
        let g = Geometry::new(&scaled(&f, fs), Some(&scaled(&r, rs)), &AnalyzeParams::default()).unwrap();
        let m = g.masks(3.0, 1.0);
        // f32 rounding of the scaled points moves a nearest neighbour or a sub-pixel refinement
        // now and then; a few pixels at a threshold may flip, no more.
        let differ = |a: &Mask, b: &Mask| a.data.iter().zip(&b.data).filter(|(x, y)| x != y).count();
        let limit = m0.dyn2.len() / 1000;
        for (name, a, b) in [
            ("dyn2", &m.dyn2, &m0.dyn2),
            ("dyn1", m.dyn1.as_ref().unwrap(), m0.dyn1.as_ref().unwrap()),
            ("occ1", m.occ1.as_ref().unwrap(), m0.occ1.as_ref().unwrap()),
            ("occ2", m.occ2.as_ref().unwrap(), m0.occ2.as_ref().unwrap()),
        ] {
            assert!(differ(a, b) <= limit, "scales ({fs}, {rs}): {name} differs in {} pixels", differ(a, b));
        }
        assert!((g.t_21.rotation.angle_to(&base.t_21.rotation)).to_degrees() < 0.01);
    }
}

#[test]
fn both_orders_find_the_moving_objects_on_real_style_pairs() {
    let (scene, f, r) = busy_pair();
    let g = Geometry::new(&f, Some(&r), &AnalyzeParams::default()).unwrap();
    let m = g.masks(3.0, 1.0);
    let (occ2, occ1) = (scene.occlusion(3, 4), scene.occlusion(4, 3));
    let iou2 = iou_judged(&m.dyn2, &scene.dynamic[4], &[&occ2, &g.unmatched2]);
    let iou1 = iou_judged(m.dyn1.as_ref().unwrap(), &scene.dynamic[3], &[&occ1, g.unmatched1.as_ref().unwrap()]);
    eprintln!("dynamic IoU view 1 {iou1:.3}, view 2 {iou2:.3}");
    assert!(iou1 >= 0.8 && iou2 >= 0.8, "dynamic IoU view 1 {iou1}, view 2 {iou2}");
}

#[test]
fn occlusion_from_noisy_pointmaps_matches_the_true_occlusion() {
    let (scene, f, r) = busy_pair();
    let g = Geometry::new(&f, Some(&r), &AnalyzeParams::default()).unwrap();
    let m = g.masks(3.0, 1.0);
    let (o1, o2) = (m.occ1.as_ref().unwrap().iou(&scene.occlusion(4, 3)).unwrap(), m.occ2.as_ref().unwrap().iou(&scene.occlusion(3, 4)).unwrap());
    eprintln!("occlusion IoU view 1 {o1:.3}, view 2 {o2:.3}");
    // The target. Measured 0.79 and 0.76; 0.70 and 0.60 before view 2 was registered
    // onto view 1 (the generator's 0.4° placement error moved every outline by ~1.7 px), 0.04
    // and 0.08 from the forward–backward check alone at t = 1 px.
    assert!(o1 >= 0.7 && o2 >= 0.7, "occlusion IoU view 1 {o1}, view 2 {o2}");
}

#[test]
fn each_run_is_registered_onto_its_view_1() {
    // The generator turns view 2 of every pass by 0.4° about camera 1 (`pose_error_deg`); the
    // registration undoes it (and only it: exact predictions get the identity).
    let (_, f, r) = busy_pair();
    let g = Geometry::new(&f, Some(&r), &AnalyzeParams::default()).unwrap();
    for (name, reg) in [("forward", g.registration), ("reverse", g.registration_rev.unwrap())] {
        let deg = reg.rotation.angle().to_degrees();
        assert!((deg - 0.4).abs() < 0.05, "{name} run: registration turns by {deg}°, the error was 0.4°");
    }
    let scene = generate(&SceneSpec::busy(8, 256, 192, 12.0));
    let (f, r) = pair_of(&scene, 3, 4, &Imperfections::none());
    let g = Geometry::new(&f, Some(&r), &AnalyzeParams::default()).unwrap();
    assert!(g.registration.rotation.angle().to_degrees() < 1e-4 && g.registration.translation.vector.norm() < 1e-5, "{:?}", g.registration);
}

#[test]
fn a_slow_mover_covering_a_fifth_of_the_view_does_not_turn_the_pose() {
    // Exact predictions of frames 0 and 3 at 2 px/frame: the movers cover 22 % of view 2 and sit
    // 6–7 px from where the true pose projects them, within RANSAC's 5 px for part of them. The
    // maximum-count model was the compromise, 1.66° off; the trimmed refinement finds the truth.
    let scene = generate(&SceneSpec::busy(8, 128, 96, 2.0));
    let (f, r) = pair_of(&scene, 0, 3, &Imperfections::none());
    let g = Geometry::new(&f, Some(&r), &AnalyzeParams::default()).unwrap();
    let truth = scene.cam_to_world[0].inverse() * scene.cam_to_world[3];
    let err = (truth.inverse() * g.t_21).rotation.angle().to_degrees();
    assert!(err < 0.01, "T_21 off by {err}°");
    let m = g.masks(3.0, 1.0);
    let iou = iou_judged(&m.dyn2, &scene.dynamic[3], &[&scene.occlusion(0, 3), &g.unmatched2]);
    assert!(iou >= 0.9, "dynamic IoU of view 2: {iou}");
}

use d2viz::scene::align::{AlignOptions, Aligner};
use d2viz::scene::graph::SceneGraph;
use d2viz::scene::pairs::PairSet;

fn align(pairs: &PairSet, masks: Option<Vec<Mask>>) -> d2viz::scene::align::AlignedScene {
    let mut al = Aligner::new(pairs, masks, &AlignOptions::default()).unwrap();
    al.run(|_| {}, None).unwrap();
    al.scene()
}

#[test]
fn sequence_masks_use_every_pair_and_find_each_moving_object() {
    // 8 frames at 128×96 of the three spheres, at the slowest and fastest speeds and
    // between (nominal `busy` speeds; the movers' image speeds, within 5 % of them, are
    // printed); consecutive pairs below 2 px/frame in `chains_of_consecutive_pairs_see_slow_objects`.
    // The bound, 0.8. Measured minimum per-frame IoU (support and hysteresis,
    // `scene::dynamic`): consecutive 0.93 at 2 px/frame, 0.90 at 4, 0.86 at 10 (frame 0, which one
    // pair and the chains from it judge; 0.74 before); swin-3 0.87 / 0.91 / 0.92 and complete
    // 0.84 / 0.95 / 0.94 at 0.5 / 1 / 10 px/frame.
    let swin = |size| SceneGraph::SlidingWindow { size, cyclic: false };
    let mut failed = Vec::new();
    for (graph, speeds) in [(swin(1), &[2.0, 4.0, 10.0][..]), (swin(3), &[0.5, 1.0, 10.0][..]), (SceneGraph::Complete, &[0.5, 1.0, 10.0][..])] {
        for &speed in speeds {
            let scene = generate(&SceneSpec::busy(8, 128, 96, speed));
            eprintln!("movers at {:.2?} px/frame in the images", scene.mover_speeds_px());
            let pairs = scene.predict(&graph.pairs(8).unwrap(), &Imperfections::default());
            let (masks, notes) = d2viz::scene::dynamic::dynamic_masks(&pairs, &d2viz::scene::dynamic::sequence_params());
            assert!(notes.is_empty(), "{notes:?}");
            let ious: Vec<f64> = masks.iter().zip(&scene.dynamic).map(|(m, t)| m.iou(t).unwrap()).collect();
            eprintln!("{graph} at {speed} px/frame: {ious:.2?}");
            if ious.iter().any(|&v| v < 0.8) {
                failed.push(format!("{graph} at {speed} px/frame: per-frame IoU {ious:.2?}"));
            }
        }
    }
    assert!(failed.is_empty(), "{failed:#?}");
}

#[test]
fn a_still_scene_aligns_as_well_with_the_dynamic_path_as_without() {
    // With consecutive pairs a falsely marked pixel has one or two view-1 predictions of its own:
    // when the marks took a pixel out of the loss on both sides and set its depth from their
    // median, this 10-frame sequence had 1.64 % marked and a depth AbsRel of 0.72 % against
    // `--static`'s 0.40 %. Measured now: complete 0.32 % marked, consecutive 0.35 %; every error
    // within 1.01× of `--static`'s.
    let consecutive = SceneGraph::SlidingWindow { size: 1, cyclic: false };
    for (graph, spec) in [(SceneGraph::Complete, SceneSpec::still(5, 128, 96)), (consecutive, SceneSpec::still(10, 160, 120))] {
        let scene = generate(&spec);
        let pairs = scene.predict(&graph.pairs(spec.views).unwrap(), &Imperfections::default());
        let (masks, _) = d2viz::scene::dynamic::dynamic_masks(&pairs, &d2viz::scene::dynamic::sequence_params());
        let marked = masks.iter().map(Mask::count).sum::<usize>() as f64 / masks.iter().map(Mask::len).sum::<usize>() as f64;
        let (dynamic, still) = (scene.errors(&align(&pairs, Some(masks))), scene.errors(&align(&pairs, None)));
        eprintln!("{graph}: marked {:.2} %\ndefault:  {dynamic}\n--static: {still}", 100.0 * marked);
        assert!(marked < 0.02, "{graph}: {:.2} % of a still scene's pixels marked dynamic", 100.0 * marked);
        // The bound: each error within 1.1× of --static's (plus a hair for errors that are all but zero).
        for (what, d, s) in [("rotation", dynamic.rotation_deg, still.rotation_deg), ("mean rotation", dynamic.rotation_mean_deg, still.rotation_mean_deg), ("centre", dynamic.centre, still.centre), ("focal", dynamic.focal, still.focal), ("depth", dynamic.depth_absrel, still.depth_absrel)] {
            assert!(d <= 1.1 * s + 1e-4, "{graph}, {what}: default {d} vs --static {s}");
        }
    }
}

#[test]
fn a_moving_scene_keeps_its_trajectory_with_the_dynamic_path() {
    // The large sphere crossing the room, which bends the trajectory when left in the loss.
    let scene = generate(&SceneSpec::moving(6, 128, 96));
    let pairs = scene.predict(&SceneGraph::Complete.pairs(6).unwrap(), &Imperfections::default());
    let (masks, _) = d2viz::scene::dynamic::dynamic_masks(&pairs, &d2viz::scene::dynamic::sequence_params());
    let ious: Vec<f64> = masks.iter().zip(&scene.dynamic).map(|(m, t)| m.iou(t).unwrap()).collect();
    let (dynamic, still) = (scene.errors(&align(&pairs, Some(masks))), scene.errors(&align(&pairs, None)));
    eprintln!("IoU {ious:.2?}\ndefault:  {dynamic}\n--static: {still}");
    assert!(ious.iter().all(|&v| v >= 0.8), "per-frame IoU {ious:.2?}");
    // The bounds: mean relative rotation error 0.5°, centres 4 % of the camera spread.
    assert!(dynamic.rotation_mean_deg < 0.5 && dynamic.centre < 0.04, "default: {dynamic}");
    assert!(still.rotation_mean_deg > 2.0 * dynamic.rotation_mean_deg, "default {dynamic} vs --static {still}");
}

#[test]
fn chains_of_consecutive_pairs_see_slow_objects() {
    // With consecutive pairs only, no pair sees half a pixel of motion above its noise; the
    // chains do (`scene::chains`), on the part of the movers they keep, and seed the growth over
    // the rest (`scene::dynamic`). Measured per-frame IoU: 0.92–0.97 at 0.5 px/frame (0.40–0.62
    // from the vote alone, 0.01–0.05 without chains), 0.94–0.99 at 1 px/frame (0.65–0.90,
    // 0.28–0.80); the bound is the 0.8. Still: 0.17 % marked (1.6 % from the vote
    // alone), under the 2 %.
    let graph = SceneGraph::SlidingWindow { size: 1, cyclic: false };
    for speed in [0.5, 1.0] {
        let scene = generate(&SceneSpec::busy(8, 128, 96, speed));
        let pairs = scene.predict(&graph.pairs(8).unwrap(), &Imperfections::default());
        let (masks, _) = d2viz::scene::dynamic::dynamic_masks(&pairs, &d2viz::scene::dynamic::sequence_params());
        let ious: Vec<f64> = masks.iter().zip(&scene.dynamic).map(|(m, t)| m.iou(t).unwrap()).collect();
        eprintln!("consecutive at {speed} px/frame: {ious:.2?}");
        assert!(ious.iter().all(|&v| v >= 0.8), "{speed} px/frame: per-frame IoU {ious:.2?}");
    }
    let scene = generate(&SceneSpec::still(8, 128, 96));
    let pairs = scene.predict(&graph.pairs(8).unwrap(), &Imperfections::default());
    let (masks, _) = d2viz::scene::dynamic::dynamic_masks(&pairs, &d2viz::scene::dynamic::sequence_params());
    let marked = masks.iter().map(Mask::count).sum::<usize>() as f64 / masks.iter().map(Mask::len).sum::<usize>() as f64;
    assert!(marked < 0.02, "{:.2} % of a still sequence marked dynamic", 100.0 * marked);
}

#[test]
fn a_chain_judges_the_pixels_it_keeps_like_a_pair() {
    // The chain over all 7 links of a consecutive sequence at 0.5 px/frame (3.5 px end to end):
    // on the pixels it keeps, it finds the movers and leaves the static scene. Measured: both
    // verdicts flag 99.7–100 % of the kept moving pixels and 1.9–2.2 % of the kept static ones, and
    // keep 14–17 % of the movers; bounds 95 %, 3 %, 10 %.
    use d2viz::scene::chains::{Link, chain_verdicts};
    let scene = generate(&SceneSpec::busy(8, 128, 96, 0.5));
    let pairs = scene.predict(&SceneGraph::SlidingWindow { size: 1, cyclic: false }.pairs(8).unwrap(), &Imperfections::default());
    let params = d2viz::scene::dynamic::sequence_params();
    let analysed: Vec<_> = (0..7)
        .map(|a| {
            let f = &pairs.pairs[pairs.find(a, a + 1).unwrap()].points;
            let r = &pairs.pairs[pairs.find(a + 1, a).unwrap()].points;
            let g = Geometry::new(f, Some(r), &params).unwrap();
            let m = g.masks(params.tau, params.t);
            (g, m)
        })
        .collect();
    let links: Vec<Link> = analysed.iter().map(|(g, m)| Link::new(g, m)).collect();
    let verdicts = chain_verdicts(0, &links.iter().collect::<Vec<_>>(), params.tau, params.t, params.conf_threshold);
    assert_eq!(verdicts.iter().map(|v| (v.frame, v.gap)).collect::<Vec<_>>(), [(7, 7), (0, 7)]);
    for v in &verdicts {
        let truth = &scene.dynamic[v.frame];
        let kept = |moving: bool| (0..truth.len()).filter(|&k| truth.data[k] == moving && v.ratio.data[k].is_finite()).collect::<Vec<_>>();
        let flagged = |ks: &[usize]| ks.iter().filter(|&&k| v.ratio.data[k] > 1.0).count() as f64 / ks.len() as f64;
        let (moving, still) = (kept(true), kept(false));
        let coverage = moving.len() as f64 / truth.count() as f64;
        eprintln!("frame {}: movers kept {coverage:.2}, flagged {:.3}; static flagged {:.3}", v.frame, flagged(&moving), flagged(&still));
        assert!(coverage >= 0.10 && flagged(&moving) >= 0.95 && flagged(&still) <= 0.03, "frame {}", v.frame);
    }
}

#[test]
fn a_pixel_only_doubtful_predictions_speak_for_is_not_marked() {
    // Frame 0 of a consecutive sequence is judged by the pair (0, 1) alone and by the chains that
    // start with it. Where both of that pair's predictions of a frame-0 pixel are at confidence
    // 1.1 (a network's outliers), nothing trustworthy calls it dynamic: the movers there must
    // drop out of frame 0's mask, and stay in frame 1's.
    let graph = SceneGraph::SlidingWindow { size: 1, cyclic: false };
    let scene = generate(&SceneSpec::busy(8, 128, 96, 8.0));
    let mut pairs = scene.predict(&graph.pairs(8).unwrap(), &Imperfections::default());
    let params = d2viz::scene::dynamic::sequence_params();
    let (before, _) = d2viz::scene::dynamic::dynamic_masks(&pairs, &params);
    let truth = &scene.dynamic[0];
    let hits = |m: &Mask| m.overlap(truth).unwrap().0;
    let (fwd, rev) = (pairs.find(0, 1).unwrap(), pairs.find(1, 0).unwrap());
    for (k, &moving) in truth.data.iter().enumerate() {
        if moving {
            pairs.pairs[fwd].points.conf1.data[k] = 1.1;
            pairs.pairs[rev].points.conf2.data[k] = 1.1;
        }
    }
    let (after, _) = d2viz::scene::dynamic::dynamic_masks(&pairs, &params);
    eprintln!("frame 0: {} of {} movers' pixels marked, {} with doubtful predictions; frame 1 IoU {:.2} / {:.2}", hits(&before[0]), truth.count(), hits(&after[0]), before[1].iou(&scene.dynamic[1]).unwrap(), after[1].iou(&scene.dynamic[1]).unwrap());
    assert!(hits(&before[0]) as f64 > 0.8 * truth.count() as f64, "frame 0 finds {} of {} movers' pixels", hits(&before[0]), truth.count());
    assert_eq!(hits(&after[0]), 0, "frame 0 marks movers' pixels no trusted prediction speaks for");
    assert!(after[1].iou(&scene.dynamic[1]).unwrap() >= 0.8, "frame 1 loses its movers");
}
