//! Unit tests of the dynamic module's geometry: nearest neighbours, focal, PnP, flows, masks.

use d2viz::dynamic::camera::{
    Intrinsics, PnpParams, epnp, focal_weiszfeld, pnp_ransac, procrustes, refine_pose, rotation_error_deg,
    translation_direction_error_deg,
};
use d2viz::dynamic::flow::{flow_arrows, flow_to_rgb, pointmap_flow};
use d2viz::dynamic::map::{FlowMap, Map, PointMap};
use d2viz::dynamic::masks::{camera_flow, fb_error, occlusion_mask};
use d2viz::knn::{PointIndex, reciprocal_matches};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector2, Vector3};

/// Small deterministic generator for test data.
struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> f64 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
    fn range(&mut self, a: f64, b: f64) -> f64 {
        a + (b - a) * self.next()
    }
}

fn brute_nearest(points: &[[f32; 3]], q: &[f32; 3]) -> (usize, f32) {
    points
        .iter()
        .enumerate()
        .filter(|(_, p)| p.iter().all(|v| v.is_finite()))
        .map(|(i, p)| (i, (0..3).map(|c| (p[c] - q[c]).powi(2)).sum::<f32>()))
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .unwrap()
}

fn random_points(rng: &mut Lcg, n: usize) -> Vec<[f32; 3]> {
    (0..n).map(|_| [rng.range(-1.0, 1.0) as f32, rng.range(-1.0, 1.0) as f32, rng.range(1.0, 3.0) as f32]).collect()
}

#[test]
fn nearest_matches_brute_force_and_skips_non_finite() {
    let mut rng = Lcg(1);
    let mut points = random_points(&mut rng, 2000);
    points[7] = [f32::NAN, 0.0, 1.0];
    points[8] = [f32::INFINITY, 0.0, 1.0];
    let index = PointIndex::new(&points, None);
    assert_eq!(index.len(), 1998);
    let queries = random_points(&mut rng, 300);
    let all = index.nearest_all(&queries);
    for (q, got) in queries.iter().zip(&all) {
        let (bi, bd) = brute_nearest(&points, q);
        let got = got.unwrap();
        assert_eq!(got.index, bi);
        assert!((got.dist_sq - bd).abs() <= 1e-6 * bd.max(1e-6), "{} vs {bd}", got.dist_sq);
    }
    assert!(index.nearest(&[f32::NAN, 0.0, 0.0]).is_none());
    assert!(PointIndex::new(&[], None).nearest(&[0.0, 0.0, 1.0]).is_none());
}

#[test]
fn nearest_respects_the_keep_mask() {
    let points = vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [5.0, 0.0, 0.0]];
    let keep = vec![false, true, true];
    let index = PointIndex::new(&points, Some(&keep));
    assert_eq!(index.nearest(&[0.1, 0.0, 0.0]).unwrap().index, 1);
}

#[test]
fn reciprocal_matches_are_the_mutual_nearest_neighbours() {
    let mut rng = Lcg(2);
    let a = random_points(&mut rng, 400);
    let b: Vec<[f32; 3]> = random_points(&mut rng, 500);
    let got = reciprocal_matches(&a, None, &b, None);
    let mut want = Vec::new();
    for (i, p) in a.iter().enumerate() {
        let (j, _) = brute_nearest(&b, p);
        if brute_nearest(&a, &b[j]).0 == i {
            want.push((i, j));
        }
    }
    assert!(!want.is_empty());
    want.sort_by_key(|&(_, j)| j);
    assert_eq!(got, want);
    // A perturbed copy matches itself everywhere.
    let c: Vec<[f32; 3]> = a.iter().map(|p| [p[0] + 1e-5, p[1], p[2]]).collect();
    let m = reciprocal_matches(&a, None, &c, None);
    assert_eq!(m.len(), a.len());
    assert!(m.iter().all(|&(i, j)| i == j));
}

/// The pointmap of the upstream parity value below: focal 7 with a small lateral wobble,
/// a NaN pixel and an outlier.
fn wobbly_pointmap() -> PointMap {
    let (w, h) = (8usize, 6usize);
    let mut m = Map::from_fn(w, h, |x, y| {
        let (xf, yf) = (x as f64, y as f64);
        let z = 2.0 + 0.5 * (0.7 * xf + 1.3 * yf).sin();
        let px = (xf - 4.0) / 7.0 * z + 0.02 * (1.1 * xf - 0.4 * yf).cos() * z;
        let py = (yf - 3.0) / 7.0 * z + 0.02 * (0.9 * xf + 0.5 * yf).sin() * z;
        [px as f32, py as f32, z as f32]
    });
    m.data[w + 2] = [f32::NAN; 3];
    m.data[4 * w + 5][0] *= 3.0;
    m
}

#[test]
fn weiszfeld_focal_matches_upstream() {
    // Upstream `estimate_focal_knowing_depth(pts3d, pp=(W/2, H/2), focal_mode='weiszfeld')`
    // (naver/dust3r @4c24a6e, torch f32) on this pointmap gave 6.975639820098877; we accumulate
    // in f64, so agreement is to f32 rounding of a 48-pixel sum.
    let f = focal_weiszfeld(&wobbly_pointmap()).unwrap();
    assert!((f - 6.975639820098877).abs() < 1e-5, "{f}");
}

#[test]
fn weiszfeld_focal_is_exact_on_a_pinhole_pointmap() {
    let (w, h, focal) = (64usize, 48usize, 55.5f64);
    let k = Intrinsics::upstream(focal, w, h);
    let mut rng = Lcg(3);
    let pts = Map::from_fn(w, h, |x, y| {
        let p = k.unproject(x as f64, y as f64, rng.range(1.0, 9.0));
        [p.x as f32, p.y as f32, p.z as f32]
    });
    let f = focal_weiszfeld(&pts).unwrap();
    // f32 points: relative error at the level of f32 rounding.
    assert!((f - focal).abs() / focal < 1e-6, "{f}");
    assert!(focal_weiszfeld(&Map::filled(4, 4, [f32::NAN; 3])).is_none());
}

fn scene_points(rng: &mut Lcg, n: usize) -> Vec<Vector3<f64>> {
    (0..n).map(|_| Vector3::new(rng.range(-2.0, 2.0), rng.range(-1.5, 1.5), rng.range(3.0, 8.0))).collect()
}

fn true_pose() -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(0.4, -0.1, 0.3),
        UnitQuaternion::from_euler_angles(0.05, -0.12, 0.03),
    )
}

fn project_all(world: &[Vector3<f64>], k: &Intrinsics, pose: &Isometry3<f64>) -> Vec<Vector2<f64>> {
    world.iter().map(|w| k.project(&pose.transform_point(&Point3::from(*w)).coords).unwrap()).collect()
}

#[test]
fn epnp_is_exact_on_exact_data_in_general_and_planar_position() {
    let k = Intrinsics::upstream(300.0, 320, 240);
    let pose = true_pose();
    let mut rng = Lcg(4);
    let general = scene_points(&mut rng, 12);
    let planar: Vec<Vector3<f64>> =
        (0..12).map(|_| Vector3::new(rng.range(-2.0, 2.0), rng.range(-1.5, 1.5), 5.0)).collect();
    for (name, world) in [("general", general), ("planar", planar)] {
        for n in [5, 12] {
            let px = project_all(&world[..n], &k, &pose);
            let got = epnp(&world[..n], &px, &k).unwrap();
            assert!(rotation_error_deg(&got, &pose) < 1e-6, "{name} n={n}: {}", rotation_error_deg(&got, &pose));
            assert!((got.translation.vector - pose.translation.vector).norm() < 1e-6, "{name} n={n}");
        }
    }
}

#[test]
fn procrustes_and_refinement_recover_a_pose() {
    let mut rng = Lcg(5);
    let world = scene_points(&mut rng, 50);
    let pose = true_pose();
    let cam: Vec<_> = world.iter().map(|w| pose.transform_point(&Point3::from(*w)).coords).collect();
    let got = procrustes(&world, &cam).unwrap();
    assert!(rotation_error_deg(&got, &pose) < 1e-9);
    // LM from a pose 3° and 0.2 units off converges on noiseless pixels.
    let k = Intrinsics::upstream(250.0, 256, 192);
    let px = project_all(&world, &k, &pose);
    let start = Isometry3::from_parts(
        Translation3::from(pose.translation.vector + Vector3::new(0.2, -0.1, 0.1)),
        UnitQuaternion::from_euler_angles(0.03, 0.02, -0.04) * pose.rotation,
    );
    let refined = refine_pose(&world, &px, &k, &start, 50);
    assert!(rotation_error_deg(&refined, &pose) < 1e-6, "{}", rotation_error_deg(&refined, &pose));
    assert!((refined.translation.vector - pose.translation.vector).norm() < 1e-6);
}

#[test]
fn pnp_ransac_rejects_outliers() {
    let k = Intrinsics::upstream(400.0, 512, 384);
    let pose = true_pose();
    let mut rng = Lcg(6);
    let world = scene_points(&mut rng, 1000);
    let mut px = project_all(&world, &k, &pose);
    // 0.3 px uniform noise on the inliers, 30 % gross outliers anywhere in the image.
    let mut outlier = vec![false; px.len()];
    for (i, p) in px.iter_mut().enumerate() {
        if i % 10 < 3 {
            *p = Vector2::new(rng.range(0.0, 512.0), rng.range(0.0, 384.0));
            outlier[i] = true;
        } else {
            *p += Vector2::new(rng.range(-0.3, 0.3), rng.range(-0.3, 0.3));
        }
    }
    let r = pnp_ransac(&world, &px, &k, &PnpParams::default()).unwrap();
    assert!(rotation_error_deg(&r.world_to_cam, &pose) < 0.05, "{}", rotation_error_deg(&r.world_to_cam, &pose));
    let dir = translation_direction_error_deg(&r.world_to_cam.translation.vector, &pose.translation.vector);
    assert!(dir < 0.5, "{dir}");
    // Every true inlier is found; an outlier only where it happens to fall within 5 px.
    for (i, &o) in outlier.iter().enumerate() {
        if !o {
            assert!(r.inliers[i], "inlier {i} lost");
        }
    }
    let lucky = outlier.iter().zip(&r.inliers).filter(|(o, i)| **o && **i).count();
    assert!(lucky < 5, "{lucky} outliers accepted");
    assert!(pnp_ransac(&world[..4], &px[..4], &k, &PnpParams::default()).is_none());
}

#[test]
fn pointmap_flow_points_to_the_nearest_target_pixel() {
    // Targets: a slanted plane sampled on the pixel grid; queries: its points at (x + 2.3, y + 0.8).
    let (w, h) = (20usize, 10usize);
    let plane = |x: f32, y: f32| [x * 0.1, y * 0.1, 1.0 + 0.05 * x];
    let target = Map::from_fn(w, h, |x, y| plane(x as f32, y as f32));
    let query = Map::from_fn(w, h, |x, y| plane(x as f32 + 2.3, y as f32 + 0.8));
    let whole = pointmap_flow(&query, &target, false);
    assert_eq!(*whole.get(3, 4), [2.0, 1.0]);
    // Beyond the right border the nearest target is the last column.
    assert_eq!(whole.get(19, 2)[0], 0.0);
    // Sub-pixel: the bilinear interpolant of a plane is the plane, so the match is exact.
    let sub = pointmap_flow(&query, &target, true);
    let v = sub.get(3, 4);
    assert!((v[0] - 2.3).abs() < 1e-4 && (v[1] - 0.8).abs() < 1e-4, "{v:?}");
    // Unknown where the query has no point.
    let mut q2 = query.clone();
    q2.data[0] = [f32::NAN; 3];
    assert!(pointmap_flow(&q2, &target, true).data[0][0].is_nan());
}

#[test]
fn camera_flow_of_a_sideways_translation() {
    let (w, h) = (32usize, 24usize);
    let k = Intrinsics::upstream(30.0, w, h);
    let depth = Map::filled(w, h, 4.0f32);
    // The destination camera sits 0.2 to the right: points move left by f·0.2/Z = 1.5 px.
    let dst_from_src = Isometry3::translation(-0.2, 0.0, 0.0);
    let f = camera_flow(&depth, &k, &k, &dst_from_src);
    for v in &f.data {
        assert!((v[0] + 1.5).abs() < 1e-5 && v[1].abs() < 1e-5, "{v:?}");
    }
}

#[test]
fn forward_backward_check() {
    let (w, h) = (10usize, 6usize);
    let f: FlowMap = Map::filled(w, h, [3.0, 0.0]);
    let mut b: FlowMap = Map::filled(w, h, [-3.0, 0.0]);
    b.data[5 + 2 * w] = [-1.0, 0.0]; // pixel (5, 2) of view 2 disagrees
    let e = fb_error(&f, &b);
    assert_eq!(*e.get(0, 0), 0.0);
    assert_eq!(*e.get(2, 2), 2.0); // lands on (5, 2)
    // Columns 7..9 land at x = 10..12, off a 10-wide image (x > 9.5).
    assert!(e.get(7, 0).is_infinite());
    let occ = occlusion_mask(&f, &b, 1.0);
    assert_eq!(occ.count(), 3 * h + 1);
    // Bilinear: f = 2.5 lands halfway between b = -3 at x=4 and b = -1... here uniform -3,
    // so the error is |2.5 - 3| = 0.5.
    let f2: FlowMap = Map::filled(w, h, [2.5, 0.0]);
    assert!((fb_error(&f2, &Map::filled(w, h, [-3.0, 0.0])).get(1, 1) - 0.5).abs() < 1e-6);
}

#[test]
fn flow_colours_follow_the_middlebury_wheel() {
    let flow: FlowMap = Map::new(4, 1, vec![[1.0, 0.0], [0.0, 0.0], [f32::NAN, 0.0], [-1.0, 0.0]]).unwrap();
    let rgb = flow_to_rgb(&flow, Some(1.0));
    assert_eq!(&rgb[0..3], &[255, 0, 0]); // +x: atan2(-0, -1) = -π, the wheel's first colour (red)
    assert_eq!(&rgb[3..6], &[255, 255, 255]); // zero flow: white
    assert_eq!(&rgb[6..9], &[0, 0, 0]); // unknown: black
    assert_eq!(&rgb[9..12], &[0, 209, 255]); // -x: wheel index 27 (cyan–blue ramp, step 2 of 11)
    let arrows = flow_arrows(&Map::filled(8, 8, [1.0, -2.0]), 4);
    assert_eq!(arrows.len(), 4);
    assert_eq!(arrows[0].from, [2.0, 2.0]);
    assert_eq!(arrows[0].to, [3.0, 0.0]);
}
