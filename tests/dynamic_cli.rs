//! End-to-end tests of `d2viz analyze`, `d2viz sdap` and `d2viz eval` (issue 4 §8 contracts), on
//! a synthetic pair written as Sintel files and on the public fixture outputs.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use d2viz::dynamic::analysis::{AnalyzeParams, Geometry, PairPoints};
use d2viz::dynamic::camera::rotation_error_deg;
use d2viz::dynamic::formats::{
    GtFile, SintelCamera, read_flo, read_mask_png, write_cam, write_dpt, write_flo, write_gt, write_mask_png,
};
use d2viz::dynamic::map::PointMap;
use d2viz::dynamic::sdap::{Sdap, build};
use d2viz::dynamic::synthetic::{SceneParams, SyntheticPair, generate};
use d2viz::prediction::{Prediction, ViewInput};
use d2viz::preprocess::normalize_u8;
use d2viz::tensor::HostTensor;
use nalgebra::{Isometry3, Matrix3, Matrix4, Rotation3, Translation3, UnitQuaternion};

/// A public fixture's outputs as a prediction file (unpacked once per target folder).
fn fixture_file(name: &str) -> String {
    let packed = Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("tests/fixtures/public/{name}.d2fx"));
    let cache = Path::new(env!("CARGO_TARGET_TMPDIR")).join("fixtures");
    d2viz::parity::unpacked(&packed, &cache).unwrap().to_string_lossy().into_owned()
}

fn d2viz(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_d2viz")).args(args).output().unwrap();
    (out.status.success(), String::from_utf8_lossy(&out.stdout).into_owned(), String::from_utf8_lossy(&out.stderr).into_owned())
}

/// A fresh directory (named after `name`) that is removed when the guard drops.
fn dir(name: &str) -> (tempfile::TempDir, PathBuf) {
    let d = tempfile::Builder::new().prefix(&format!("d2viz-dynamic-cli-{name}-")).tempdir().unwrap();
    let path = d.path().to_path_buf();
    (d, path)
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

struct Data {
    pair: SyntheticPair,
    sdap: Sdap,
    /// Sintel files, true masks as PNGs, and the SDAP targets as `infer` files.
    dir: PathBuf,
}

fn view(rgb: &[u8], w: usize, h: usize) -> ViewInput {
    let mut data = vec![0f32; 3 * w * h];
    for (i, px) in rgb.chunks_exact(3).enumerate() {
        for c in 0..3 {
            data[c * w * h + i] = normalize_u8(px[c]);
        }
    }
    ViewInput { img: HostTensor::new(vec![1, 3, h, w], data).unwrap() }
}

fn points(m: &PointMap) -> HostTensor {
    HostTensor::new(vec![1, m.height, m.width, 3], m.data.iter().flatten().copied().collect()).unwrap()
}

fn prediction(img1: ViewInput, img2: ViewInput, p1: &PointMap, p2: &PointMap, conf: f32) -> Prediction {
    let c = |m: &PointMap| HostTensor::new(vec![1, m.height, m.width], vec![conf; m.len()]).unwrap();
    Prediction {
        view1: img1,
        view2: img2,
        pts3d1: points(p1),
        conf1: c(p1),
        pts3d2: points(p2),
        conf2: c(p2),
        dyn_logit1: None,
        dyn_logit2: None,
        attention: None,
        attn_rows: Default::default(),
    }
}

fn data() -> &'static Data {
    static DATA: OnceLock<Data> = OnceLock::new();
    DATA.get_or_init(|| {
        let pair = generate(&SceneParams { width: 160, height: 120, focal: 143.75, ..SceneParams::default() });
        let sdap = build(&pair.gt, 3.0, 1.0).unwrap();
        // Shared by every test of this binary for its whole run, so it lives under Cargo's
        // scratch directory for integration tests (rewritten by each run), not in a guard.
        let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join("dynamic-cli-data");
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        let gt = &pair.gt;
        write_dpt(&d.join("d1.dpt"), &gt.depth1).unwrap();
        write_dpt(&d.join("d2.dpt"), &gt.depth2).unwrap();
        write_flo(&d.join("f12.flo"), &gt.flow12).unwrap();
        write_flo(&d.join("f21.flo"), gt.flow21.as_ref().unwrap()).unwrap();
        for (name, k, pose) in [("c1.cam", &gt.k1, &gt.world_to_cam1), ("c2.cam", &gt.k2, &gt.world_to_cam2)] {
            write_cam(&d.join(name), &SintelCamera { intrinsics: k.matrix(), world_to_cam: *pose }).unwrap();
        }
        write_mask_png(&d.join("dyn1.png"), &pair.dyn1).unwrap();
        write_mask_png(&d.join("dyn2.png"), &pair.dyn2).unwrap();
        write_mask_png(&d.join("occ2.png"), &pair.occ2).unwrap();
        let gt_file = GtFile {
            gt: gt.clone(),
            dyn1: Some(pair.dyn1.clone()),
            dyn2: Some(pair.dyn2.clone()),
            occ1: Some(pair.occ1.clone()),
            occ2: Some(pair.occ2.clone()),
        };
        write_gt(&d.join("gt.safetensors"), &gt_file, false).unwrap();
        let (w, h) = (pair.params.width, pair.params.height);
        let (v1, v2) = (view(&pair.image1, w, h), view(&pair.image2, w, h));
        // Confidence 1: the loss's −α log C vanishes, and 1 ≤ 3 would keep every pixel out of
        // PnP, so the analysis files get 10.
        prediction(v1.clone(), v2.clone(), &sdap.pts3d_1, &sdap.pts3d_2_in_1, 1.0).save(&d.join("c1.safetensors"), None, None).unwrap();
        prediction(v1.clone(), v2.clone(), &sdap.pts3d_1, &sdap.pts3d_2_in_1, 10.0).save(&d.join("fwd.safetensors"), None, None).unwrap();
        prediction(v2.clone(), v1.clone(), &sdap.pts3d_2, &sdap.pts3d_1_in_2, 1.0).save(&d.join("rev_c1.safetensors"), None, None).unwrap();
        prediction(v2, v1, &sdap.pts3d_2, &sdap.pts3d_1_in_2, 10.0).save(&d.join("rev.safetensors"), None, None).unwrap();
        Data { pair, sdap, dir: d }
    })
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn sintel_args(d: &Path) -> Vec<String> {
    [("--depth1", "d1.dpt"), ("--depth2", "d2.dpt"), ("--cam1", "c1.cam"), ("--cam2", "c2.cam"), ("--flow12", "f12.flo")]
        .iter()
        .flat_map(|(f, n)| [f.to_string(), s(&d.join(n)).to_string()])
        .collect()
}

#[test]
fn sdap_writes_masks_and_targets_from_sintel_files() {
    let data = data();
    let d = &data.dir;
    let (_out_dir, out) = dir("sdap");
    let mut args = vec!["sdap".to_string()];
    args.extend(sintel_args(d));
    args.extend(["--flow21", s(&d.join("f21.flo")), "--out", s(&out), "--pred", s(&d.join("c1.safetensors"))].map(String::from));
    args.extend(["--pred-reverse".to_string(), s(&d.join("rev_c1.safetensors")).to_string()]);
    let (ok, _, err) = d2viz(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(ok, "{err}");
    for (name, m) in [
        ("dynamic_mask_1.png", &data.sdap.dyn1),
        ("dynamic_mask_2.png", &data.sdap.dyn2),
        ("occlusion_mask_1.png", &data.sdap.occ1),
        ("occlusion_mask_2.png", &data.sdap.occ2),
    ] {
        assert_eq!(&read_mask_png(&out.join(name)).unwrap(), m, "{name}");
    }
    let bytes = std::fs::read(out.join("sdap.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let t = st.tensor("sdap.pts3d_2_in_1").unwrap();
    assert_eq!((t.dtype(), t.shape()), (safetensors::Dtype::F32, &[120usize, 160, 3][..]));
    let stored: Vec<f32> = t.data().chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().unwrap())).collect();
    let want: Vec<f32> = data.sdap.pts3d_2_in_1.data.iter().flatten().copied().collect();
    assert!(stored.iter().zip(&want).all(|(a, b)| a == b || (a.is_nan() && b.is_nan())));
    for k in ["mask.dyn1", "mask.dyn2", "mask.occ1", "mask.occ2"] {
        let m = st.tensor(k).unwrap();
        assert_eq!((m.dtype(), m.shape()), (safetensors::Dtype::U8, &[120usize, 160][..]), "{k}");
    }
    // The targets as predictions with confidence 1: every loss is 0.
    let l = json(&out.join("losses.json"));
    for k in ["l_static", "l_dyn", "l_static_regr", "l_dyn_regr"] {
        assert!(l[k].as_f64().unwrap().abs() < 1e-6, "{k}: {l}");
    }
    assert!(l["dynamic_pixels"][0].as_u64().unwrap() > 500);

    // Without --flow21 the backward flow is splatted; the view-2 dynamic mask stays.
    let (_out2_dir, out2) = dir("sdap-splat");
    let mut args = vec!["sdap".to_string()];
    args.extend(sintel_args(d));
    args.extend(["--out".to_string(), s(&out2).to_string()]);
    let (ok, _, err) = d2viz(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(ok, "{err}");
    assert!(read_mask_png(&out2.join("dynamic_mask_2.png")).unwrap().iou(&data.pair.dyn2).unwrap() > 0.95);

    // Our safetensors layout gives the same masks.
    let (_out3_dir, out3) = dir("sdap-gt");
    let (ok, _, err) = d2viz(&["sdap", "--gt", s(&d.join("gt.safetensors")), "--out", s(&out3)]);
    assert!(ok, "{err}");
    assert_eq!(read_mask_png(&out3.join("occlusion_mask_1.png")).unwrap(), data.sdap.occ1);
}

#[test]
fn sdap_reports_a_missing_file_in_one_line() {
    let d = &data().dir;
    let mut args = vec!["sdap".to_string()];
    args.extend(sintel_args(d));
    args[2] = s(&d.join("nope.dpt")).to_string();
    let (_out_dir, out) = dir("sdap-missing");
    args.extend(["--out".to_string(), s(&out).to_string()]);
    let (ok, _, err) = d2viz(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(!ok);
    assert!(err.trim().lines().count() == 1 && err.contains("nope.dpt"), "{err}");
}

#[test]
fn analyze_recovers_pose_flow_and_masks_from_the_files() {
    let data = data();
    let d = &data.dir;
    let (_out_dir, out) = dir("analyze");
    let (ok, _, err) = d2viz(&[
        "analyze",
        "--pred",
        s(&d.join("fwd.safetensors")),
        "--pred-reverse",
        s(&d.join("rev.safetensors")),
        "--out",
        s(&out),
    ]);
    assert!(ok, "{err}");
    let a = json(&out.join("analysis.json"));
    let f = data.pair.gt.k1.fx;
    assert!((a["focal1"].as_f64().unwrap() - f).abs() < 1e-3 && (a["focal2"].as_f64().unwrap() - f).abs() < 1e-3, "{a}");
    let rows: Vec<Vec<f64>> = serde_json::from_value(a["T_21"].clone()).unwrap();
    let m = Matrix4::from_fn(|r, c| rows[r][c]);
    let rot = Rotation3::from_matrix(&Matrix3::from_fn(|r, c| m[(r, c)]));
    let t_21 = Isometry3::from_parts(Translation3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]), UnitQuaternion::from_rotation_matrix(&rot));
    let truth = data.pair.gt.t_21();
    assert!(rotation_error_deg(&t_21, &truth) < 0.1);
    assert!((t_21.translation.vector - truth.translation.vector).norm() < 1e-3, "translation in pointmap units");
    assert_eq!(m.row(3).iter().copied().collect::<Vec<_>>(), vec![0.0, 0.0, 0.0, 1.0]);
    assert!(a["pnp_inliers"].as_u64().unwrap() > 10_000);
    // The files are the library's analysis of the same inputs.
    let fwd = PairPoints::from_prediction(&Prediction::load(&d.join("fwd.safetensors")).unwrap()).unwrap();
    let rev = PairPoints::from_prediction(&Prediction::load(&d.join("rev.safetensors")).unwrap()).unwrap();
    let g = Geometry::new(&fwd, Some(&rev), &AnalyzeParams::default()).unwrap();
    let masks = g.masks(3.0, 1.0);
    let flow = read_flo(&out.join("flow_21.flo")).unwrap();
    assert_eq!((flow.width, flow.height), (160, 120));
    assert!(flow.data.iter().zip(&g.flow_21.data).all(|(a, b)| a == b || (a[0].is_nan() && b[0].is_nan())));
    assert_eq!(read_flo(&out.join("flow_12.flo")).unwrap().len(), 160 * 120);
    assert_eq!(read_mask_png(&out.join("dynamic_mask_2.png")).unwrap(), masks.dyn2);
    assert_eq!(&read_mask_png(&out.join("dynamic_mask_1.png")).unwrap(), masks.dyn1.as_ref().unwrap());
    assert_eq!(&read_mask_png(&out.join("occlusion_mask_1.png")).unwrap(), masks.occ1.as_ref().unwrap());
    assert_eq!(&read_mask_png(&out.join("occlusion_mask_2.png")).unwrap(), masks.occ2.as_ref().unwrap());
    // ...and they find the moving sphere (160×120 has a thicker silhouette ring than the bench).
    assert!(masks.dyn2.iou(&data.pair.dyn2).unwrap() > 0.85);
    // τ moves the mask.
    let (_out_tau_dir, out_tau) = dir("analyze-tau");
    let (ok, _, err) = d2viz(&["analyze", "--pred", s(&d.join("fwd.safetensors")), "--out", s(&out_tau), "--tau", "1000"]);
    assert!(ok, "{err}");
    assert_eq!(read_mask_png(&out_tau.join("dynamic_mask_2.png")).unwrap().count(), 0);
    assert!(json(&out_tau.join("analysis.json")).get("focal2").is_none());
    assert!(!out_tau.join("flow_12.flo").exists() && !out_tau.join("occlusion_mask_2.png").exists());
}

/// Issue 8 item 5: with one order `analyze` writes the view-2 pixels that have no counterpart in
/// view 1 as `unmatched_mask_2.png` and leaves them out of the dynamic mask.
#[test]
fn analyze_with_one_order_writes_the_unmatched_pixels() {
    let data = data();
    let d = &data.dir;
    let (_out_dir, out) = dir("analyze-one-order");
    let (ok, _, err) = d2viz(&["analyze", "--pred", s(&d.join("fwd.safetensors")), "--out", s(&out)]);
    assert!(ok, "{err}");
    let fwd = PairPoints::from_prediction(&Prediction::load(&d.join("fwd.safetensors")).unwrap()).unwrap();
    let g = Geometry::new(&fwd, None, &AnalyzeParams::default()).unwrap();
    let unmatched = read_mask_png(&out.join("unmatched_mask_2.png")).unwrap();
    assert_eq!(unmatched, g.unmatched2);
    assert_eq!(json(&out.join("analysis.json"))["unmatched_pixels_2"].as_u64(), Some(g.unmatched2.count() as u64));
    assert!(!out.join("unmatched_mask_1.png").exists(), "view 1's needs the reverse run");
    // The unmatched pixels are truly occluded ones, and the dynamic mask is the sphere: as good
    // as with both orders above (0.41 when the occluded background came out dynamic).
    let occ2 = &data.pair.occ2;
    let wrong = unmatched.data.iter().zip(&occ2.data).filter(|(u, o)| **u && !**o).count();
    assert!(unmatched.count() > 1000 && wrong * 100 < unmatched.count(), "{wrong} of {} unmatched pixels are seen in view 1", unmatched.count());
    let dyn2 = read_mask_png(&out.join("dynamic_mask_2.png")).unwrap();
    assert!(dyn2.iou(&data.pair.dyn2).unwrap() > 0.85, "{}", dyn2.iou(&data.pair.dyn2).unwrap());
    // With both orders, view 1's too.
    let (_both_dir, both) = dir("analyze-unmatched-both");
    let (ok, _, err) = d2viz(&["analyze", "--pred", s(&d.join("fwd.safetensors")), "--pred-reverse", s(&d.join("rev.safetensors")), "--out", s(&both)]);
    assert!(ok, "{err}");
    let u1 = read_mask_png(&both.join("unmatched_mask_1.png")).unwrap();
    let wrong = u1.data.iter().zip(&data.pair.occ1.data).filter(|(u, o)| **u && !**o).count();
    assert!(u1.count() > 1000 && wrong * 100 < u1.count(), "view 1: {wrong} of {}", u1.count());
}

#[test]
fn analyze_checks_its_thresholds() {
    let d = &data().dir;
    let (_out_dir, out) = dir("analyze-bad-tau");
    let out = out.join("never");
    for (flag, value) in [("--tau", "-1"), ("--t", "inf"), ("--unmatched-gap", "0"), ("--conf-threshold", "nan")] {
        let (ok, _, err) = d2viz(&["analyze", "--pred", s(&d.join("fwd.safetensors")), "--out", s(&out), &format!("{flag}={value}")]);
        assert!(!ok && err.contains(flag) && err.contains(value), "{flag} {value}: {err}");
        assert!(!out.exists(), "{flag} {value}: wrote output");
    }
}

#[test]
fn eval_scores_ground_truth_as_perfect() {
    let d = &data().dir;
    let p = |n: &str| s(&d.join(n)).to_string();
    let args = |align: &str| -> Vec<String> {
        [
            "eval", "--pred", &p("fwd.safetensors"), "--pred-reverse", &p("rev.safetensors"), "--depth1", &p("d1.dpt"),
            "--depth2", &p("d2.dpt"), "--flow21", &p("f21.flo"), "--mask", &p("dyn1.png"), "--mask2", &p("dyn2.png"),
            "--occ", &p("occ2.png"), "--align", align,
        ]
        .map(String::from)
        .to_vec()
    };
    for align in ["depth", "disparity"] {
        let a = args(align);
        let (ok, stdout, err) = d2viz(&a.iter().map(String::as_str).collect::<Vec<_>>());
        assert!(ok, "{err}");
        let j: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
        for k in ["abs_rel", "abs_rel_dynamic"] {
            assert!(j[k].as_f64().unwrap() < 1e-5, "{align} {k}: {j}");
        }
        assert_eq!(j["delta1"].as_f64(), Some(1.0));
        assert_eq!(j["delta1_dynamic"].as_f64(), Some(1.0));
        // Whole-pixel nearest neighbours by default (the paper's matches).
        let epe = j["epe"].as_f64().unwrap();
        assert!(epe > 0.1 && epe < 0.5, "{epe}");
        assert_eq!(j["depth_pixels"].as_u64(), Some(2 * 160 * 120));
    }
    // Our ground-truth file gives the same numbers; --subpixel shrinks the EPE.
    let (ok, stdout, err) = d2viz(&["eval", "--pred", &p("fwd.safetensors"), "--pred-reverse", &p("rev.safetensors"), "--gt", &p("gt.safetensors"), "--subpixel"]);
    assert!(ok, "{err}");
    let j: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    assert!(j["abs_rel"].as_f64().unwrap() < 1e-5 && j["epe"].as_f64().unwrap() < 0.05, "{j}");
    // View 1 alone, no flow and no mask: the other metrics are null.
    let (ok, stdout, err) = d2viz(&["eval", "--pred", &p("fwd.safetensors"), "--depth1", &p("d1.dpt")]);
    assert!(ok, "{err}");
    let j: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    assert!(j["abs_rel"].as_f64().unwrap() < 1e-5 && j["epe"].is_null() && j["abs_rel_dynamic"].is_null(), "{j}");
}

#[test]
fn analyze_runs_on_the_public_fixture_outputs() {
    let (fixture, portrait) = (fixture_file("fixture_T_A"), fixture_file("fixture_T_P"));
    let (_out_dir, out) = dir("fixture");
    let (ok, _, err) = d2viz(&["analyze", "--pred", &fixture, "--out", s(&out)]);
    assert!(ok, "{err}");
    let a = json(&out.join("analysis.json"));
    assert!(a["focal1"].as_f64().unwrap().is_finite());
    let rows: Vec<Vec<f64>> = serde_json::from_value(a["T_21"].clone()).unwrap();
    assert!(rows.len() == 4 && rows.iter().all(|r| r.len() == 4 && r.iter().all(|v| v.is_finite())));
    assert!(a["pnp_inliers"].is_u64());
    let flow = read_flo(&out.join("flow_21.flo")).unwrap();
    assert_eq!((flow.width, flow.height), (512, 384));
    let m = read_mask_png(&out.join("dynamic_mask_2.png")).unwrap();
    assert_eq!((m.width, m.height), (512, 384));

    // As its own reverse (same sizes) every file of the two-order contract is written.
    let (_out2_dir, out2) = dir("fixture-both");
    let (ok, _, err) = d2viz(&["analyze", "--pred", &fixture, "--pred-reverse", &fixture, "--out", s(&out2)]);
    assert!(ok, "{err}");
    for f in ["flow_12.flo", "dynamic_mask_1.png", "occlusion_mask_1.png", "occlusion_mask_2.png", "unmatched_mask_1.png", "unmatched_mask_2.png"] {
        assert!(out2.join(f).exists(), "{f}");
    }
    assert!(json(&out2.join("analysis.json"))["focal2"].is_f64());

    // A reverse file with other view sizes (the portrait fixture) is refused in one line.
    let (_bad_dir, bad) = dir("fixture-bad");
    let (ok, _, err) = d2viz(&["analyze", "--pred", &fixture, "--pred-reverse", &portrait, "--out", s(&bad)]);
    assert!(!ok);
    assert!(err.trim().lines().count() == 1 && err.contains("reverse prediction"), "{err}");
}

#[test]
fn analyze_shows_a_dynamic_head_as_probabilities() {
    // The fixture outputs with made-up dynamic-head logits: -4 on the left half, +4 on the right.
    let mut p = Prediction::load(Path::new(&fixture_file("fixture_T_A"))).unwrap();
    let logits = |h: usize, w: usize| {
        HostTensor::new(vec![1, h, w], (0..h * w).map(|i| if i % w < w / 2 { -4.0 } else { 4.0 }).collect()).unwrap()
    };
    p.dyn_logit1 = Some(logits(384, 512));
    p.dyn_logit2 = Some(logits(384, 512));
    let (_d_dir, d) = dir("dyn-head");
    let file = d.join("with_head.safetensors");
    p.save(&file, None, None).unwrap();
    let out = d.join("out");
    let (ok, _, err) = d2viz(&["analyze", "--pred", s(&file), "--out", s(&out)]);
    assert!(ok, "{err}");
    for name in ["dyn_prob_1.png", "dyn_prob_2.png"] {
        let img = image::open(out.join(name)).unwrap().to_luma8();
        // σ(∓4)·255 = 4.6 and 250.4.
        assert_eq!((img.get_pixel(0, 0).0, img.get_pixel(511, 383).0), ([5], [250]), "{name}");
    }
}

#[test]
fn analyze_runs_a_checkpoint_in_both_orders() {
    let images = "tests/fixtures/public/images";
    let (_out_dir, out) = dir("model");
    let (ok, _, err) = d2viz(&[
        "analyze",
        "--model",
        "assets/checkpoints/dust3r-tiny-512dpt-RANDOM-WEIGHTS.pth",
        &format!("{images}/land_640x480.png"),
        &format!("{images}/land_517x389.png"),
        "--out",
        s(&out),
    ]);
    assert!(ok, "{err}");
    let a = json(&out.join("analysis.json"));
    assert!(a["focal1"].is_f64() && a["focal2"].is_f64(), "{a}");
    assert_eq!(a["size2"], serde_json::json!([512, 384]));
    for f in ["flow_21.flo", "flow_12.flo", "dynamic_mask_1.png", "dynamic_mask_2.png", "occlusion_mask_1.png", "occlusion_mask_2.png"] {
        assert!(out.join(f).exists(), "{f}");
    }
}
