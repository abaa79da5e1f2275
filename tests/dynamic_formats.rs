//! File formats round-trip, metrics, resampling, the SDAP losses, and the sample pairs under
//! `assets/synthetic/` being what the generator makes (regenerate them with
//! `UPDATE_ASSETS=1 cargo test --test dynamic_formats` after changing the generator).

use std::path::{Path, PathBuf};

use d2viz::dynamic::analysis::PairPoints;
use d2viz::dynamic::camera::Intrinsics;
use d2viz::dynamic::formats::{
    GtFile, SintelCamera, read_cam, read_dpt, read_flo, read_gt, read_mask_png, write_cam, write_dpt, write_flo,
    write_gt, write_mask_png, write_sdap,
};
use d2viz::dynamic::map::{FlowMap, Map, Mask, PointMap, ScalarMap};
use d2viz::dynamic::metrics::{Align, align_depth, epe};
use d2viz::dynamic::resample::{flow_to_input, to_input};
use d2viz::dynamic::sdap::{GroundTruth, build, losses};
use d2viz::dynamic::synthetic::{SceneParams, generate};
use d2viz::prediction::SafetensorsFile;
use nalgebra::{Isometry3, Matrix3, Translation3, UnitQuaternion};

/// A path in a fresh directory that is removed when the guard drops.
fn tmp(name: &str) -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::Builder::new().prefix("d2viz-dynamic-formats-").tempdir().unwrap();
    let path = dir.path().join(name);
    (dir, path)
}

fn ramp(w: usize, h: usize) -> ScalarMap {
    Map::from_fn(w, h, |x, y| 1.0 + x as f32 * 0.25 + y as f32 * 0.125)
}

#[test]
fn sintel_depth_flow_and_camera_round_trip() {
    let depth = ramp(7, 5);
    let (_p_dir, p) = tmp("d.dpt");
    write_dpt(&p, &depth).unwrap();
    assert_eq!(read_dpt(&p).unwrap(), depth);
    assert_eq!(std::fs::metadata(&p).unwrap().len(), 12 + 7 * 5 * 4);

    let mut flow: FlowMap = Map::from_fn(6, 4, |x, y| [x as f32 - 2.5, -(y as f32) * 1.5]);
    flow.data[3] = [f32::NAN, f32::NAN];
    let (_p_dir, p) = tmp("f.flo");
    write_flo(&p, &flow).unwrap();
    let back = read_flo(&p).unwrap();
    assert!(back.data[3][0].is_nan() && back.data[3][1].is_nan());
    for (i, (a, b)) in flow.data.iter().zip(&back.data).enumerate() {
        if i != 3 {
            assert_eq!(a, b);
        }
    }

    let cam = SintelCamera {
        intrinsics: Matrix3::new(1120.0, 0.0, 511.5, 0.0, 1120.0, 217.5, 0.0, 0.0, 1.0),
        world_to_cam: Isometry3::from_parts(
            Translation3::new(0.5, -2.0, 3.25),
            UnitQuaternion::from_euler_angles(0.1, 0.2, -0.3),
        ),
    };
    let (_p_dir, p) = tmp("c.cam");
    write_cam(&p, &cam).unwrap();
    assert_eq!(std::fs::metadata(&p).unwrap().len(), 4 + 21 * 8);
    let back = read_cam(&p).unwrap();
    assert_eq!(back.intrinsics, cam.intrinsics);
    assert!((back.world_to_cam.to_homogeneous() - cam.world_to_cam.to_homogeneous()).abs().max() < 1e-12);
    assert_eq!(back.k(), Intrinsics { fx: 1120.0, fy: 1120.0, cx: 511.5, cy: 217.5 });
}

#[test]
fn bad_sintel_files_give_errors_naming_the_file() {
    let (_p_dir, p) = tmp("bad.dpt");
    std::fs::write(&p, [0u8; 5]).unwrap();
    assert!(read_dpt(&p).unwrap_err().to_string().contains("bad.dpt"));
    // Right tag, absurd size: refused before allocating.
    let mut b = 202021.25f32.to_le_bytes().to_vec();
    b.extend(100000i32.to_le_bytes());
    b.extend(100000i32.to_le_bytes());
    std::fs::write(&p, &b).unwrap();
    let e = read_dpt(&p).unwrap_err().to_string();
    assert!(e.contains("bad.dpt") && e.contains("size"), "{e}");
    // A .dpt read as .flo: the byte count does not fit two channels.
    let (_d_dir, d) = tmp("one.dpt");
    write_dpt(&d, &ramp(4, 4)).unwrap();
    let e = read_flo(&d).unwrap_err().to_string();
    assert!(e.contains("needs") && e.contains("one.dpt"), "{e}");
    let (_c_dir, c) = tmp("bad.cam");
    std::fs::write(&c, [1u8; 40]).unwrap();
    assert!(read_cam(&c).unwrap_err().to_string().contains("bad.cam"));
}

#[test]
fn mask_png_round_trip_uses_255() {
    let mask = Map::from_fn(9, 3, |x, y| (x + y) % 3 == 0);
    let (_p_dir, p) = tmp("m.png");
    write_mask_png(&p, &mask).unwrap();
    let img = image::open(&p).unwrap().to_luma8();
    assert_eq!(img.get_pixel(0, 0).0, [255]);
    assert_eq!(img.get_pixel(1, 0).0, [0]);
    assert_eq!(read_mask_png(&p).unwrap(), mask);
}

fn small_gt() -> GroundTruth {
    let (w, h) = (24usize, 16usize);
    let k = Intrinsics::upstream(20.0, w, h);
    let world_to_cam1 = Isometry3::from_parts(Translation3::new(0.1, 0.0, 0.2), UnitQuaternion::from_euler_angles(0.0, 0.05, 0.0));
    let world_to_cam2 = Isometry3::from_parts(Translation3::new(-0.2, 0.05, 0.1), UnitQuaternion::from_euler_angles(0.02, 0.0, -0.03));
    GroundTruth {
        depth1: ramp(w, h),
        depth2: ramp(w, h).map(|d| d * 1.1),
        k1: k,
        k2: k,
        world_to_cam1,
        world_to_cam2,
        flow12: Map::from_fn(w, h, |x, _| [if (8..14).contains(&x) { 5.0 } else { -1.0 }, 0.5]),
        flow21: Some(Map::from_fn(w, h, |x, _| [if (13..19).contains(&x) { -5.0 } else { 1.0 }, -0.5])),
    }
}

#[test]
fn ground_truth_safetensors_round_trip() {
    let gt = small_gt();
    let dynm = gt.depth1.map(|&d| d > 4.0);
    let file = GtFile { gt: gt.clone(), dyn1: Some(dynm.clone()), dyn2: None, occ1: None, occ2: Some(dynm.clone()) };
    let (_p_dir, p) = tmp("gt.safetensors");
    write_gt(&p, &file, false).unwrap();
    let back = read_gt(&p).unwrap();
    assert_eq!(back.gt.depth1, gt.depth1);
    assert_eq!(back.gt.depth2, gt.depth2);
    assert_eq!(back.gt.flow12, gt.flow12);
    assert_eq!(back.gt.flow21, gt.flow21);
    assert_eq!(back.gt.k1, gt.k1);
    let pose_err = (back.gt.world_to_cam2.to_homogeneous() - gt.world_to_cam2.to_homogeneous()).abs().max();
    assert!(pose_err < 1e-12);
    assert_eq!(back.dyn1, Some(dynm.clone()));
    assert_eq!(back.occ2, Some(dynm));
    assert!(back.dyn2.is_none() && back.occ1.is_none());
    // Half-precision flows: within f16's spacing at these magnitudes (≤ 2⁻⁸ px below 8 px).
    write_gt(&p, &file, true).unwrap();
    let half = read_gt(&p).unwrap();
    for (a, b) in half.gt.flow12.data.iter().zip(&gt.flow12.data) {
        assert!((a[0] - b[0]).abs() <= 1.0 / 256.0 && (a[1] - b[1]).abs() <= 1.0 / 256.0);
    }
}

#[test]
fn sdap_file_has_the_contract_keys() {
    let s = build(&small_gt(), 3.0, 1.0).unwrap();
    let (_p_dir, p) = tmp("sdap.safetensors");
    write_sdap(&p, &s).unwrap();
    let f = SafetensorsFile::open(&p).unwrap();
    assert_eq!(f.shape("sdap.pts3d_1"), Some(vec![16, 24, 3]));
    assert_eq!(f.shape("sdap.pts3d_2_in_1"), Some(vec![16, 24, 3]));
    for k in ["mask.dyn1", "mask.dyn2", "mask.occ1", "mask.occ2"] {
        assert_eq!(f.shape(k), Some(vec![16, 24]), "{k}");
    }
    let dyn1 = f.f32("mask.dyn1").unwrap();
    assert_eq!(dyn1.data.iter().filter(|&&v| v == 1.0).count(), s.dyn1.count());
    assert!(dyn1.data.iter().all(|&v| v == 0.0 || v == 1.0));
}

#[test]
fn disparity_alignment_undoes_an_affine_disparity() {
    let gt = ramp(20, 10);
    // pred disparity = 2·gt disparity + 0.1: exact in disparity space, not in depth space.
    let pred = gt.map(|&d| 1.0 / (2.0 / d + 0.1));
    let disp = align_depth(&pred, &gt, Align::Disparity, None).unwrap();
    assert!(disp.errors(&gt, None).unwrap().abs_rel().unwrap() < 1e-6);
    let dep = align_depth(&pred, &gt, Align::Depth, None).unwrap();
    assert!(dep.errors(&gt, None).unwrap().abs_rel().unwrap() > 1e-3);
    // --max-depth drops ground truth at or beyond it.
    let capped = align_depth(&pred, &gt, Align::Depth, Some(3.0)).unwrap();
    assert_eq!(capped.errors(&gt, None).unwrap().count, gt.data.iter().filter(|&&d| d < 3.0).count());
}

#[test]
fn epe_is_the_mean_endpoint_distance_on_the_region() {
    let gt: FlowMap = Map::filled(4, 2, [1.0, 1.0]);
    let mut pred = gt.clone();
    pred.data[0] = [4.0, 5.0]; // 5 px off
    assert_eq!(epe(&pred, &gt, None).unwrap(), Some(5.0 / 8.0));
    let region = Map::from_fn(4, 2, |x, y| (x, y) != (0, 0));
    assert_eq!(epe(&pred, &gt, Some(&region)).unwrap(), Some(0.0));
}

#[test]
fn ground_truth_is_resized_and_cropped_as_infer_prepares_images() {
    // Sintel's 1024×436 becomes 512×218 at 512, cropped to rows 5..213: pixel (x, y) of the
    // input reads the source pixel under its centre, (2x + 1, 2(y + 5) + 1).
    let src = Map::from_fn(1024, 436, |x, y| (x, y));
    let out = to_input(&src, (512, 208), "test map").unwrap();
    assert_eq!((out.width, out.height), (512, 208));
    assert_eq!(*out.get(0, 0), (1, 11));
    assert_eq!(*out.get(511, 207), (1023, 425));
    // 256×192 is enlarged to 512×384 at 512: each source pixel covers 2×2 input pixels.
    let small = Map::from_fn(256, 192, |x, y| (x, y));
    let up = to_input(&small, (512, 384), "test map").unwrap();
    assert_eq!((*up.get(0, 0), *up.get(1, 1), *up.get(2, 3), *up.get(511, 383)), ((0, 0), (0, 0), (1, 1), (255, 191)));
    // Flow vectors scale with the image.
    let flow: FlowMap = Map::filled(256, 192, [1.5, -2.0]);
    assert_eq!(*flow_to_input(&flow, (512, 384), "test flow").unwrap().get(7, 7), [3.0, -4.0]);
    let e = to_input(&src, (100, 100), "test map").unwrap_err().to_string();
    assert!(e.contains("1024×436") && e.contains("100×100"), "{e}");
}

fn pair_from(pts1: &PointMap, pts2: &PointMap, conf: f32) -> PairPoints {
    PairPoints::from_points(pts1.clone(), pts2.clone(), conf).unwrap()
}

#[test]
fn losses_vanish_on_the_targets_and_see_a_dynamic_error() {
    let s = build(&small_gt(), 3.0, 1.0).unwrap();
    assert!(s.dyn2.count() > 0 && s.dyn1.count() > 0);
    // Targets as predictions, any global scale, confidence 1: every term is 0.
    let scale = |m: &PointMap, k: f32| m.map(|p| p.map(|v| v * k));
    let fwd = pair_from(&scale(&s.pts3d_1, 3.0), &scale(&s.pts3d_2_in_1, 3.0), 1.0);
    let rev = pair_from(&s.pts3d_2, &s.pts3d_1_in_2, 1.0);
    let l = losses(&fwd, Some(&rev), &s, 0.2).unwrap();
    assert!(l.l_static.abs() < 1e-6 && l.l_dyn.abs() < 1e-6 && l.l_static_regr.abs() < 1e-6, "{l:?}");
    let with_target = (0..s.dyn2.len())
        .filter(|&i| s.dyn2.data[i] && !s.occ2.data[i] && s.pts3d_2_in_1.data[i][0].is_finite())
        .count();
    assert_eq!(l.dynamic_pixels[0], with_target);
    // Confidence 2 adds −α log 2 per view mean in L_static and per term in L_dyn.
    let l2 = losses(&pair_from(&s.pts3d_1, &s.pts3d_2_in_1, 2.0), Some(&pair_from(&s.pts3d_2, &s.pts3d_1_in_2, 2.0)), &s, 0.2)
        .unwrap();
    let log_term = -0.2 * 2f64.ln();
    assert!((l2.l_static - 2.0 * log_term).abs() < 1e-9 && (l2.l_dyn - 2.0 * log_term).abs() < 1e-9, "{l2:?}");
    // Shifting the dynamic pixels of view 2 by δ moves only the dynamic term (L_static masks
    // them out) by ‖δ‖ / z, z = the prediction's mean point norm.
    let delta = [0.05f32, 0.0, 0.0];
    let mut moved = s.pts3d_2_in_1.clone();
    for (p, &d) in moved.data.iter_mut().zip(&s.dyn2.data) {
        if d {
            (0..3).for_each(|c| p[c] += delta[c]);
        }
    }
    let l3 = losses(&pair_from(&s.pts3d_1, &moved, 1.0), None, &s, 0.2).unwrap();
    let norm = |p: &[f32; 3]| p.iter().map(|&v| (v as f64).powi(2)).sum::<f64>().sqrt();
    let valid2: Vec<usize> = (0..moved.len()).filter(|&i| moved.data[i][0].is_finite()).collect();
    let count = (s.pts3d_1.len() + valid2.len()) as f64;
    let z = (s.pts3d_1.data.iter().map(norm).sum::<f64>() + valid2.iter().map(|&i| norm(&moved.data[i])).sum::<f64>()) / count;
    let zg = (s.pts3d_1.data.iter().map(norm).sum::<f64>()
        + valid2.iter().map(|&i| norm(&s.pts3d_2_in_1.data[i])).sum::<f64>())
        / count;
    let expected = (0..moved.len())
        .filter(|&i| s.dyn2.data[i] && !s.occ2.data[i])
        .map(|i| {
            let (p, t) = (moved.data[i], s.pts3d_2_in_1.data[i]);
            (0..3).map(|c| (p[c] as f64 / z - t[c] as f64 / zg).powi(2)).sum::<f64>().sqrt()
        })
        .sum::<f64>()
        / l3.dynamic_pixels[0] as f64;
    assert!((l3.l_dyn_regr - expected).abs() < 1e-9, "{} vs {expected}", l3.l_dyn_regr);
    assert!(l3.dynamic_pixels[1] == 0, "no reverse run, no second term");
}

/// The committed pairs: folder name and generator preset.
const PAIRS: [(&str, usize); 2] = [("sphere_a", 0), ("sphere_b", 1)];

fn folder(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/synthetic").join(name)
}

fn differing(a: &Mask, b: &Mask) -> usize {
    a.data.iter().zip(&b.data).filter(|(x, y)| x != y).count()
}

#[test]
fn sample_pairs_match_the_generator() {
    for (name, preset) in PAIRS {
        let pair = generate(&SceneParams::preset(preset));
        let dir = folder(name);
        if std::env::var_os("UPDATE_ASSETS").is_some() {
            pair.save(&dir, true).unwrap();
        }
        // Tolerances: another platform's libm may round sin/cos/atan2 one ulp differently, which
        // can move a texel by one grey level, a depth by a few ulps, a silhouette pixel across
        // the mask edge or an f16 flow by one step.
        let n = pair.dyn1.len();
        for (file, rgb) in [("image1.png", &pair.image1), ("image2.png", &pair.image2)] {
            let img = image::open(dir.join(file)).unwrap().to_rgb8().into_raw();
            assert_eq!(img.len(), rgb.len(), "{name}/{file}");
            let off: Vec<i32> = img.iter().zip(rgb.iter()).map(|(&a, &b)| (a as i32 - b as i32).abs()).filter(|&d| d > 0).collect();
            assert!(off.iter().all(|&d| d <= 1) && off.len() <= n / 1000, "{name}/{file}: {} values differ", off.len());
        }
        let stored = read_gt(&dir.join("gt.safetensors")).unwrap();
        for (a, b) in [(&stored.gt.depth1, &pair.gt.depth1), (&stored.gt.depth2, &pair.gt.depth2)] {
            assert!(a.data.iter().zip(&b.data).all(|(x, y)| (x - y).abs() <= 1e-6 * y.abs()), "{name}: depth");
        }
        for (a, b) in [(&stored.gt.flow12, &pair.gt.flow12), (stored.gt.flow21.as_ref().unwrap(), pair.gt.flow21.as_ref().unwrap())] {
            // f16 steps are 2⁻⁵ px at 32–64 px, the largest flows here.
            assert!(a.data.iter().zip(&b.data).all(|(x, y)| (x[0] - y[0]).abs() <= 1.0 / 32.0 && (x[1] - y[1]).abs() <= 1.0 / 32.0), "{name}: flow");
        }
        assert_eq!(stored.gt.k1, pair.gt.k1);
        let pose = (stored.gt.world_to_cam2.to_homogeneous() - pair.gt.world_to_cam2.to_homogeneous()).abs().max();
        assert!(pose < 1e-12, "{name}: pose");
        for (a, b) in [(&stored.dyn1, &pair.dyn1), (&stored.dyn2, &pair.dyn2), (&stored.occ1, &pair.occ1), (&stored.occ2, &pair.occ2)] {
            assert!(differing(a.as_ref().unwrap(), b) <= n / 1000, "{name}: mask");
        }
    }
}
