//! The synthetic bench of issue 4 §6: SDAP target pointmaps of a generated dynamic scene fed to
//! the analysis as predictions must give back the true masks, pose and flow.

use std::sync::OnceLock;

use d2viz::dynamic::analysis::{AnalyzeParams, Geometry, PairPoints};
use d2viz::dynamic::camera::{rotation_error_deg, translation_direction_error_deg};
use d2viz::dynamic::metrics::{Align, align_depth, epe};
use d2viz::dynamic::sdap::{Sdap, build, splat_backward_flow};
use d2viz::dynamic::map::{Mask, PointMap};
use d2viz::dynamic::synthetic::{SceneParams, SyntheticPair, generate};

/// The default scene at 320×240: the sphere is ~65 px in radius, large against the 1–2 px
/// rings that forward–backward checks leave at its silhouette.
fn bench_pair() -> &'static (SyntheticPair, Sdap) {
    static PAIR: OnceLock<(SyntheticPair, Sdap)> = OnceLock::new();
    PAIR.get_or_init(|| {
        let pair = generate(&SceneParams { width: 320, height: 240, focal: 287.5, ..SceneParams::default() });
        let sdap = build(&pair.gt, 3.0, 1.0).unwrap();
        (pair, sdap)
    })
}

/// IoU over the pixels where the fed prediction has a point: SDAP has no target (NaN) where a
/// pixel is both dynamic and occluded, and nothing can be derived there.
fn iou_where_defined(derived: &Mask, truth: &Mask, input: &PointMap) -> f64 {
    let keep = |m: &Mask| Mask { data: m.data.iter().zip(&input.data).map(|(&b, p)| b && p[0].is_finite()).collect(), ..m.clone() };
    keep(derived).iou(&keep(truth)).unwrap()
}

/// The SDAP targets as the forward and reverse predictions (confidence above the PnP threshold).
fn as_predictions(s: &Sdap) -> (PairPoints, PairPoints) {
    let fwd = PairPoints::from_points(s.pts3d_1.clone(), s.pts3d_2_in_1.clone(), 10.0).unwrap();
    let rev = PairPoints::from_points(s.pts3d_2.clone(), s.pts3d_1_in_2.clone(), 10.0).unwrap();
    (fwd, rev)
}

#[test]
fn ground_truth_masks_match_the_true_ones() {
    let (pair, sdap) = bench_pair();
    // The scene is what the bench needs: a sizeable moving object and real disocclusions.
    let n = pair.dyn1.len();
    assert!(pair.dyn1.count() > n / 20 && pair.dyn2.count() > n / 20);
    assert!(pair.occ1.count() > n / 50 && pair.occ2.count() > n / 50);
    // From exact flows the dynamic masks are exact. The occlusion check adds a ~1 px ring at the
    // sphere's silhouette, where bilinear sampling of b mixes the sphere's and the background's
    // flows (~600 px per view against ~13 000 truly occluded), and misses almost nothing.
    assert_eq!(sdap.dyn1.iou(&pair.dyn1).unwrap(), 1.0);
    assert_eq!(sdap.dyn2.iou(&pair.dyn2).unwrap(), 1.0);
    let (o1, o2) = (sdap.occ1.iou(&pair.occ1).unwrap(), sdap.occ2.iou(&pair.occ2).unwrap());
    assert!(o1 >= 0.94 && o2 >= 0.94, "occlusion IoU {o1} {o2}");
    let missed = |d: &Mask, t: &Mask| t.data.iter().zip(&d.data).filter(|(t, d)| **t && !**d).count();
    assert!(missed(&sdap.occ1, &pair.occ1) < 20 && missed(&sdap.occ2, &pair.occ2) < 20);
}

#[test]
fn sdap_targets_fed_as_predictions_give_back_the_truth() {
    let (pair, sdap) = bench_pair();
    let (fwd, rev) = as_predictions(sdap);
    let g = Geometry::new(&fwd, Some(&rev), &AnalyzeParams::default()).unwrap();
    let m = g.masks(3.0, 1.0);

    let f = pair.gt.k1.fx;
    assert!((g.focal1 - f).abs() / f < 1e-5, "focal1 {}", g.focal1);
    assert!((g.focal2.unwrap() - f).abs() / f < 1e-5, "focal2 {:?}", g.focal2);

    let truth = pair.gt.t_21();
    let rot = rotation_error_deg(&g.t_21, &truth);
    let dir = translation_direction_error_deg(&g.t_21.translation.vector, &truth.translation.vector);
    assert!(rot < 0.1 && dir < 0.5, "rotation {rot}°, translation direction {dir}°");

    let d1 = iou_where_defined(m.dyn1.as_ref().unwrap(), &pair.dyn1, &rev.pts2);
    let d2 = iou_where_defined(&m.dyn2, &pair.dyn2, &fwd.pts2);
    assert!(d1 >= 0.95 && d2 >= 0.95, "dynamic IoU {d1} {d2}");
    // Counting the undefined pixels as misses costs the silhouette ring (~4 % of the object).
    let (a1, a2) = (m.dyn1.as_ref().unwrap().iou(&pair.dyn1).unwrap(), m.dyn2.iou(&pair.dyn2).unwrap());
    assert!(a1 >= 0.93 && a2 >= 0.93, "dynamic IoU over all pixels {a1} {a2}");
    let (o1, o2) =
        (m.occ1.as_ref().unwrap().iou(&pair.occ1).unwrap(), m.occ2.as_ref().unwrap().iou(&pair.occ2).unwrap());
    assert!(o1 >= 0.9 && o2 >= 0.9, "occlusion IoU {o1} {o2}");

    let visible2 = pair.occ2.map(|&o| !o);
    let visible1 = pair.occ1.map(|&o| !o);
    // Sub-pixel matches invert the bilinear targets almost exactly.
    let e21 = epe(&g.flow_21, pair.gt.flow21.as_ref().unwrap(), Some(&visible2)).unwrap().unwrap();
    let e12 = epe(g.flow_12.as_ref().unwrap(), &pair.gt.flow12, Some(&visible1)).unwrap().unwrap();
    assert!(e21 < 0.05 && e12 < 0.05, "EPE {e21} {e12}");
    // The paper's whole-pixel nearest neighbours: rounding alone averages ~0.38 px.
    let nn = Geometry::new(&fwd, Some(&rev), &AnalyzeParams { subpixel_flow: false, ..Default::default() }).unwrap();
    let e21 = epe(&nn.flow_21, pair.gt.flow21.as_ref().unwrap(), Some(&visible2)).unwrap().unwrap();
    let e12 = epe(nn.flow_12.as_ref().unwrap(), &pair.gt.flow12, Some(&visible1)).unwrap().unwrap();
    assert!(e21 < 0.5 && e12 < 0.5, "whole-pixel EPE {e21} {e12}");
}

#[test]
fn one_order_finds_the_pose_and_the_moving_object() {
    let (pair, sdap) = bench_pair();
    let (fwd, _) = as_predictions(sdap);
    let g = Geometry::new(&fwd, None, &AnalyzeParams::default()).unwrap();
    let truth = pair.gt.t_21();
    assert!(rotation_error_deg(&g.t_21, &truth) < 0.1);
    assert!(translation_direction_error_deg(&g.t_21.translation.vector, &truth.translation.vector) < 0.5);
    // D2 is the z of T_21⁻¹ X^{2,1}: the object's depth at time 1 seen from camera 2, which still
    // separates it from the static scene: the true moving object is found...
    let m = g.masks(3.0, 1.0);
    let truth = &pair.dyn2;
    let found = (0..truth.len()).filter(|&i| truth.data[i] && m.dyn2.data[i]).count();
    let defined = (0..truth.len()).filter(|&i| truth.data[i] && fwd.pts2.data[i][0].is_finite()).count();
    assert!(found as f64 >= 0.99 * defined as f64, "{found} of {defined}");
    // ...and without the reverse run there is no occlusion mask, but the pixels unseen in view 1
    // (disoccluded background, the strip outside view 1), which match whatever is nearest, are
    // found unmatched and left out (issue 8 item 5): the mask is the object alone. Measured 0.960
    // over all pixels (0.586 when they came out dynamic), the misses being the 2.9 % of the
    // object that is occluded too and has no SDAP target; where defined, 0.988 (0.9999 before
    // the points were denoised along their rays: the 5×5 median moves a ring of the sphere's
    // limb points by a fraction of a spacing, enough to flip their nearest neighbour).
    let iou = m.dyn2.iou(truth).unwrap();
    let defined_iou = iou_where_defined(&m.dyn2, truth, &fwd.pts2);
    assert!(iou >= 0.95 && defined_iou >= 0.985, "one-order dynamic IoU {iou} (where defined {defined_iou})");
    // The unmatched pixels are truly occluded ones; they miss only rings under two spacings wide
    // where the unseen regions meet the seen ones (their matches are that close), 8 % of them.
    // 6 seen pixels of 64 000 come out unmatched (none before the ray denoising, which moves a
    // few limb points off their surface); 10 is the guard.
    let occ_defined = Mask { data: pair.occ2.data.iter().zip(&fwd.pts2.data).map(|(&o, p)| o && p[0].is_finite()).collect(), ..pair.occ2.clone() };
    let wrong = (0..truth.len()).filter(|&i| g.unmatched2.data[i] && !pair.occ2.data[i]).count();
    let found = (0..truth.len()).filter(|&i| g.unmatched2.data[i] && occ_defined.data[i]).count();
    assert!(wrong <= 10 && found as f64 >= 0.9 * occ_defined.count() as f64, "{found} of {} occluded pixels unmatched, {wrong} seen ones", occ_defined.count());
    assert!(g.flow_12.is_none() && m.occ1.is_none() && g.unmatched1.is_none());
}

/// A xorshift stream in [-1, 1] (deterministic noise).
fn noise(seed: u32) -> impl FnMut() -> f32 {
    let mut state = seed;
    move || {
        state ^= state << 13;
        state ^= state >> 17;
        state ^= state << 5;
        (state as f64 / u32::MAX as f64 * 2.0 - 1.0) as f32
    }
}

#[test]
fn one_order_unmatched_pixels_survive_depth_noise() {
    // X^{2,1} with its depths off by up to ±2 % (each point moved along view 1's ray): without
    // denoising nearly half the seen pixels (47 %) would be farther than 2 spacings from view 1's
    // surface, but in front of or behind it by less than BEHIND_MARGIN, so they stay matched;
    // the unseen ones stay unmatched.
    let (pair, sdap) = bench_pair();
    let mut n = noise(12345);
    let noisy = sdap.pts3d_2_in_1.map(|p| {
        let k = 1.0 + 0.02 * n();
        [p[0] * k, p[1] * k, p[2] * k]
    });
    let fwd = PairPoints::from_points(sdap.pts3d_1.clone(), noisy, 10.0).unwrap();
    let g = Geometry::new(&fwd, None, &AnalyzeParams::default()).unwrap();
    let seen: Vec<usize> = (0..pair.occ2.len()).filter(|&i| !pair.occ2.data[i]).collect();
    // (The analysis denoises the points along their rays before matching, which brings most of
    // them back within 2 spacings: 5 % stay farther. The ones that do must stay matched too.)
    let far = seen.iter().filter(|&&i| g.gap2.data[i] > 2.0).count();
    let unmatched = seen.iter().filter(|&&i| g.unmatched2.data[i]).count();
    assert!(far * 50 > seen.len() && unmatched * 1000 < seen.len(), "of {} seen pixels {far} are far, {unmatched} unmatched", seen.len());
    let unseen_unmatched = (0..pair.occ2.len()).filter(|&i| pair.occ2.data[i] && g.unmatched2.data[i]).count();
    assert!(unseen_unmatched as f64 >= 0.9 * pair.occ2.count() as f64, "{unseen_unmatched} of {}", pair.occ2.count());
    // The noise moves the flows (and PnP) a little; the mask still is the object (0.945).
    let iou = g.masks(3.0, 1.0).dyn2.iou(&pair.dyn2).unwrap();
    assert!(iou >= 0.9, "{iou}");
}

/// `X^{2,1}` as DUSt3R predicts a moving object: view 2's points at time 2, moved rigidly into
/// view 1's frame (not aligned to time 1 as SDAP does).
fn unaligned_points_2_in_1(pair: &SyntheticPair) -> PointMap {
    let gt = &pair.gt;
    let t_21 = gt.t_21();
    PointMap::from_fn(gt.depth2.width, gt.depth2.height, |x, y| {
        let d = *gt.depth2.get(x, y) as f64;
        let p = t_21.transform_point(&nalgebra::Point3::from(gt.k2.unproject(x as f64, y as f64, d)));
        [p.x as f32, p.y as f32, p.z as f32]
    })
}

#[test]
fn one_order_keeps_an_unaligned_moving_object_dynamic() {
    // The object at time 2 is far from every view-1 point, but mostly in front of what camera 1
    // saw there: free space it saw through, so the points moved there and stay dynamic
    // candidates rather than unmatched. Measured: 87.6 % of the object found, IoU 0.876 (0.539
    // when the disoccluded background came out dynamic too).
    let (pair, sdap) = bench_pair();
    let fwd = PairPoints::from_points(sdap.pts3d_1.clone(), unaligned_points_2_in_1(pair), 10.0).unwrap();
    let g = Geometry::new(&fwd, None, &AnalyzeParams::default()).unwrap();
    let m = g.masks(3.0, 1.0);
    let truth = &pair.dyn2;
    let found = (0..truth.len()).filter(|&i| truth.data[i] && m.dyn2.data[i]).count();
    let iou = m.dyn2.iou(truth).unwrap();
    assert!(found as f64 >= 0.85 * truth.count() as f64 && iou >= 0.85, "{found} of {} found, IoU {iou}", truth.count());
}

#[test]
fn ground_truth_depth_scores_perfectly() {
    let (pair, _) = bench_pair();
    for align in [Align::Depth, Align::Disparity] {
        for depth in [&pair.gt.depth1, &pair.gt.depth2] {
            let a = align_depth(depth, depth, align, None).unwrap();
            let e = a.errors(depth, None).unwrap();
            assert!(e.abs_rel().unwrap() < 1e-6, "{align:?}: {:?}", e.abs_rel());
            assert_eq!(e.delta1(), Some(1.0));
            assert_eq!(e.count, depth.len());
        }
    }
    // An affine change of the prediction is aligned away in depth mode.
    let scaled = pair.gt.depth1.map(|&d| 0.5 * d + 2.0);
    let a = align_depth(&scaled, &pair.gt.depth1, Align::Depth, None).unwrap();
    assert!(a.errors(&pair.gt.depth1, None).unwrap().abs_rel().unwrap() < 1e-6);
}

#[test]
fn splatted_backward_flow_agrees_with_the_exact_one_where_visible() {
    let (pair, _) = bench_pair();
    let gt = &pair.gt;
    let t_12 = gt.t_21().inverse();
    let b = splat_backward_flow(&gt.flow12, &gt.depth1, &gt.k1, &t_12, gt.depth2.width, gt.depth2.height).unwrap();
    // View-2 pixels seen in view 1 get the flow of the view-1 pixels landing around them: close
    // to exact where the flow is locally a translation, so compare by the median.
    let exact = gt.flow21.as_ref().unwrap();
    let mut errs: Vec<f32> = (0..b.len())
        .filter(|&i| !pair.occ2.data[i] && b.data[i][0].is_finite())
        .map(|i| (b.data[i][0] - exact.data[i][0]).hypot(b.data[i][1] - exact.data[i][1]))
        .collect();
    assert!(errs.len() > b.len() * 8 / 10);
    errs.sort_by(f32::total_cmp);
    assert!(errs[errs.len() / 2] < 0.1, "median {}", errs[errs.len() / 2]);
    // SDAP from the splatted flow keeps the dynamic mask.
    let mut no_b = gt.clone();
    no_b.flow21 = None;
    let s = build(&no_b, 3.0, 1.0).unwrap();
    assert!(s.dyn2.iou(&pair.dyn2).unwrap() >= 0.95);
}
