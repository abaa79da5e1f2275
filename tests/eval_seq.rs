//! `d2viz eval-seq` and the MonST3R demo folder: ATE/RPE against evo and the depth metrics against
//! a numpy redo of upstream's `depth_evaluation` (fixture `tests/fixtures/eval_seq/`, made by its
//! `make_fixture.py`); the demo layout written and read back; the CLI end to end on the benchmarks'
//! layouts, with the quaternion order said and bad input named.

mod common;
mod seq_common;

use std::path::Path;
use std::process::Command;

use d2viz::dynamic::ScalarMap;
use d2viz::scene::AlignedScene;
use d2viz::scene::eval::{DepthAlign, DepthMetrics, DepthOptions, depth_metrics, pose_errors, resize_bicubic, weighted_depth};
use d2viz::scene::export::{ExportOptions, read_scene, write_scene};
use d2viz::scene::similarity::Similarity;
use d2viz::scene::traj::{QuatOrder, read_traj, tum_text};
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};
use serde_json::Value;

fn fixture() -> Value {
    let text = std::fs::read_to_string(common::repo("tests/fixtures/eval_seq/eval_seq.json")).unwrap();
    serde_json::from_str(&text).unwrap()
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap()
}

/// Relative difference, against an absolute floor for values that are zero.
fn rel(a: f64, b: f64) -> f64 {
    (a - b).abs() / b.abs().max(1e-12)
}

fn tum_poses(rows: &Value) -> Vec<Isometry3<f64>> {
    rows.as_array()
        .unwrap()
        .iter()
        .map(|r| {
            let v: Vec<f64> = r.as_array().unwrap().iter().map(f).collect();
            Isometry3::from_parts(Translation3::new(v[1], v[2], v[3]), UnitQuaternion::from_quaternion(Quaternion::new(v[7], v[4], v[5], v[6])))
        })
        .collect()
}

#[test]
fn ate_and_rpe_agree_with_evo() {
    let fx = fixture();
    for case in fx["poses"].as_array().unwrap() {
        let e = pose_errors(&tum_poses(&case["est"]), &tum_poses(&case["gt"])).unwrap();
        let name = case["name"].as_str().unwrap();
        // evo computes in f64 as we do; 1e-6 relative is the bar (we see ~1e-14).
        for (got, key) in [(e.ate, "ate"), (e.rpe_t, "rpe_t"), (e.rpe_r, "rpe_r")] {
            assert!(rel(got, f(&case[key])) < 1e-6, "{name} {key}: {got} vs evo {}", case[key]);
        }
    }
}

fn maps(v: &Value) -> Vec<ScalarMap> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|frame| {
            let rows = frame.as_array().unwrap();
            let (h, w) = (rows.len(), rows[0].as_array().unwrap().len());
            ScalarMap::new(w, h, rows.iter().flat_map(|r| r.as_array().unwrap().iter().map(|x| f(x) as f32)).collect()).unwrap()
        })
        .collect()
}

fn check_metrics(got: &DepthMetrics, want: &Value, tol: f64, what: &str) {
    assert_eq!(got.valid_pixels as u64, want["valid_pixels"].as_u64().unwrap(), "{what}");
    for (g, key) in [(got.abs_rel, "abs_rel"), (got.rmse, "rmse"), (got.delta_1, "delta_1"), (got.delta_2, "delta_2"), (got.delta_3, "delta_3")] {
        assert!(rel(g, f(&want[key])) < tol, "{what} {key}: {g} vs numpy {}", want[key]);
    }
}

#[test]
fn depth_metrics_agree_with_numpy() {
    let fx = fixture();
    let mut per_align: Vec<(DepthAlign, Vec<DepthMetrics>)> = Vec::new();
    for case in fx["depth"].as_array().unwrap() {
        let name = case["name"].as_str().unwrap();
        let (gt, pred, resized) = (maps(&case["gt"]), maps(&case["pred"]), maps(&case["pred_resized"]));
        // Our bicubic resize against cv2.resize(INTER_CUBIC): cv2 sums in float32, so 1e-5 relative.
        for (ours, cv) in pred.iter().zip(&resized) {
            let r = resize_bicubic(ours, cv.width, cv.height);
            let worst = r.data.iter().zip(&cv.data).map(|(a, b)| rel(*a as f64, *b as f64)).fold(0.0, f64::max);
            assert!(worst < 1e-5, "{name}: resize differs from cv2 by {worst}");
        }
        let dynamic: Vec<d2viz::dynamic::Mask> = maps(&case["dynamic"]).iter().map(|m| d2viz::dynamic::Mask::new(m.width, m.height, m.data.iter().map(|&v| v != 0.0).collect()).unwrap()).collect();
        let max_depth = case["max_depth"].as_f64().map(|v| v as f32);
        let clamp_max = case["clamp"].as_f64().map(|v| v as f32);
        for (align, key) in [(DepthAlign::Median, "median"), (DepthAlign::Scale, "scale"), (DepthAlign::ScaleShift, "scale-shift"), (DepthAlign::Metric, "metric")] {
            let want = &case["results"][key];
            // The cv2-resized prediction, so both sides see the same pixels.
            let got = depth_metrics(&resized, &gt, Some(&dynamic), &DepthOptions { align, max_depth, clamp_max }).unwrap();
            let what = format!("{name} {key}");
            if align == DepthAlign::ScaleShift {
                // numpy solves the L1 fit exactly (linear programming), we by IRLS: the cost, the
                // fit (a unique vertex here; we land within 1e-8 of it) and the metrics to 1e-6.
                let valid: Vec<(f64, f64)> = resized
                    .iter()
                    .zip(&gt)
                    .flat_map(|(p, g)| p.data.iter().zip(&g.data).map(|(&p, &g)| (p as f64, g as f64)).collect::<Vec<_>>())
                    .filter(|&(_, g)| g > 0.0 && max_depth.is_none_or(|m| g < m as f64))
                    .collect();
                let cost = valid.iter().map(|(p, g)| (got.scale * p + got.shift - g).abs()).sum::<f64>();
                assert!(rel(cost, f(&want["l1_cost"])) < 1e-6, "{what}: L1 cost {cost} vs {}", want["l1_cost"]);
                assert!(rel(got.scale, f(&want["scale"])) < 1e-6 && rel(got.shift, f(&want["shift"])) < 1e-6, "{what}: {} {} vs {} {}", got.scale, got.shift, want["scale"], want["shift"]);
                check_metrics(&got.all, &want["all"], 1e-6, &what);
                check_metrics(got.dynamic.as_ref().unwrap(), &want["dynamic"], 1e-6, &format!("{what} dynamic"));
            } else {
                assert!(rel(got.scale, f(&want["scale"])) < 1e-6, "{what}: scale {} vs {}", got.scale, want["scale"]);
                // numpy in f64 from the same f32 inputs: the same sums to rounding.
                check_metrics(&got.all, &want["all"], 1e-6, &what);
                check_metrics(got.dynamic.as_ref().unwrap(), &want["dynamic"], 1e-6, &format!("{what} dynamic"));
            }
            match per_align.iter_mut().find(|(a, _)| *a == align) {
                Some((_, v)) => v.push(got.all),
                None => per_align.push((align, vec![got.all])),
            }
        }
    }
    for (align, seqs) in &per_align {
        let key = serde_json::to_value(align).unwrap();
        let want = &fx["depth_weighted_mean"][key.as_str().unwrap()];
        let got = weighted_depth(seqs).unwrap();
        for (g, k) in [(got.abs_rel, "abs_rel"), (got.rmse, "rmse"), (got.delta_1, "delta_1")] {
            assert!(rel(g, f(&want[k])) < 1e-6, "{align:?} mean {k}: {g} vs {}", want[k]);
        }
    }
}

/// The synthetic truth seen by a network: the world moved by a similarity (scale 0.5), depth halved.
fn predicted(truth: &AlignedScene) -> AlignedScene {
    let sim = Similarity { scale: 0.5, rotation: UnitQuaternion::from_euler_angles(0.3, -0.8, 1.9), translation: Vector3::new(2.0, -1.0, 0.25) };
    let mut p = truth.clone();
    p.cam_to_world = truth.cam_to_world.iter().map(|c| Isometry3::from_parts(Translation3::from(sim.apply(&c.translation.vector)), sim.rotation * c.rotation)).collect();
    for d in &mut p.depth {
        d.data.iter_mut().for_each(|v| *v *= 0.5);
    }
    p
}

fn max_pose_diff(a: &[Isometry3<f64>], b: &[Isometry3<f64>]) -> f64 {
    a.iter().zip(b).map(|(p, q)| (p.to_homogeneous() - q.to_homogeneous()).abs().max()).fold(0.0, f64::max)
}

#[test]
fn the_monst3r_layout_reads_back_as_the_same_scene() {
    let tmp = tempfile::tempdir().unwrap();
    let mut scene = seq_common::aligned();
    for (k, f) in scene.frames.iter_mut().enumerate() {
        f.index = 3 * k; // as after --stride 3
    }
    let files = write_scene(tmp.path(), &scene, &ExportOptions { monst3r: true, ..Default::default() }, &[]).unwrap();
    for f in ["monst3r/pred_traj.txt", "monst3r/pred_intrinsics.txt", "monst3r/frame_0004.npy", "monst3r/frame_0004.png", "monst3r/conf_4.npy", "monst3r/dynamic_mask_4.png"] {
        assert!(files.iter().any(|x| x == f), "{f} not in the manifest");
    }
    let demo = tmp.path().join("monst3r");
    // w first, as the demo writes it: `t x y z qw qx qy qz`.
    let line: Vec<f64> = std::fs::read_to_string(demo.join("pred_traj.txt")).unwrap().lines().nth(1).unwrap().split(' ').map(|t| t.parse().unwrap()).collect();
    let q = scene.cam_to_world[1].rotation.coords;
    assert_eq!(line, vec![3.0, scene.cam_to_world[1].translation.x, scene.cam_to_world[1].translation.y, scene.cam_to_world[1].translation.z, q.w, q.x, q.y, q.z]);
    let back = d2viz::scene::demo::read_demo(&demo, QuatOrder::Wxyz).unwrap();
    assert!(max_pose_diff(&back.cam_to_world, &scene.cam_to_world) < 1e-12);
    assert_eq!(back.frames.iter().map(|f| f.index).collect::<Vec<_>>(), [0, 3, 6, 9, 12]);
    assert_eq!((back.focal.clone(), back.pp.clone()), (scene.focal.clone(), scene.pp.clone()));
    assert_eq!(back.depth, scene.depth);
    assert_eq!(back.conf, scene.conf);
    assert_eq!(back.dynamic, scene.dynamic);
    for (a, b) in back.frames.iter().zip(&scene.frames) {
        assert_eq!(a.rgb, b.rgb);
    }
    // Read in the other order the poses are different ones, and nothing says so but the numbers:
    // hence the order is always named.
    let wrong = read_traj(&demo.join("pred_traj.txt"), QuatOrder::Xyzw).unwrap();
    assert!(wrong.iter().zip(&scene.cam_to_world).any(|((_, p), q)| p.rotation.angle_to(&q.rotation) > 0.1));
}

fn d2viz(args: &[&str]) -> (bool, String, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_d2viz")).args(args).output().unwrap();
    let (out, err) = (String::from_utf8_lossy(&o.stdout).into_owned(), String::from_utf8_lossy(&o.stderr).into_owned());
    assert!(!err.contains("panicked"), "{err}");
    (o.status.success(), out, err)
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// A `generic` ground-truth folder of the truth: TUM trajectory, `.npy` depth, `dyn/` masks.
fn write_generic(dir: &Path, truth: &AlignedScene) {
    std::fs::create_dir_all(dir.join("depth")).unwrap();
    std::fs::create_dir_all(dir.join("dyn")).unwrap();
    let idx: Vec<usize> = (0..truth.num_frames()).collect();
    std::fs::write(dir.join("groundtruth.txt"), format!("# timestamp tx ty tz qx qy qz qw\n{}", tum_text(&truth.cam_to_world, &idx))).unwrap();
    for (k, d) in truth.depth.iter().enumerate() {
        std::fs::write(dir.join(format!("depth/{k:06}.npy")), d2viz::scene::npy::npy_f32_bytes(&[d.height, d.width], &d.data)).unwrap();
        d2viz::dynamic::formats::write_mask_png(&dir.join(format!("dyn/{k:06}.png")), &truth.dynamic.as_ref().unwrap()[k]).unwrap();
    }
}

#[test]
fn eval_seq_on_our_folder_and_the_demo_folder() {
    let tmp = tempfile::tempdir().unwrap();
    let truth = seq_common::aligned();
    let gt = tmp.path().join("gt");
    write_generic(&gt, &truth);
    let pred = tmp.path().join("pred");
    write_scene(&pred, &predicted(&truth), &ExportOptions { monst3r: true, ..Default::default() }, &[]).unwrap();
    let json_of = |args: &[&str]| -> (Value, String, String) {
        let out = tmp.path().join("r.json");
        let (ok, table, log) = d2viz(&[&["eval-seq", "--gt", s(&gt), "--dataset", "generic", "--out", s(&out)][..], args].concat());
        assert!(ok, "{log}");
        (serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap(), table, log)
    };
    for dir in [pred.clone(), pred.join("monst3r")] {
        let (j, table, log) = json_of(&["--pred", s(&dir)]);
        let seq = &j["sequences"][0];
        // A similar copy of the truth: no pose error, no depth error after the median scale 2.
        assert!(f(&seq["ate"]) < 1e-9 && f(&seq["rpe_t"]) < 1e-9 && f(&seq["rpe_r"]) < 1e-6, "{seq}");
        assert!((f(&seq["sim3_scale"]) - 2.0).abs() < 1e-9 && (f(&seq["depth_scale"]) - 2.0).abs() < 1e-6, "{seq}");
        assert!(f(&seq["abs_rel"]) < 1e-6 && f(&seq["delta_1"]) == 1.0 && f(&seq["dynamic"]["delta_1"]) == 1.0, "{seq}");
        assert!(seq["dynamic"]["valid_pixels"].as_u64().unwrap() > 0);
        assert_eq!(j["alignment"]["depth"], "median");
        assert!(table.lines().next().unwrap().contains("ATE") && table.lines().any(|l| l.starts_with("mean")), "{table}");
        if dir.ends_with("monst3r") {
            assert!(log.contains("read as `t x y z qw qx qy qz` (the demo's order"), "{log}");
        } else {
            assert!(log.contains("poses from the cam2world matrices"), "{log}");
        }
    }
    // The demo folder read in TUM's order: the poses are wrong and the ATE shows it; the log says so.
    let (j, _, log) = json_of(&["--pred", s(&pred.join("monst3r")), "--traj-order", "xyzw"]);
    assert!(f(&j["sequences"][0]["rpe_r"]) > 1.0, "{j}");
    assert!(log.contains("read as `t x y z qx qy qz qw` (as --traj-order says)"), "{log}");
    // Metric depth: the prediction is at half the scale, AbsRel 0.5 exactly.
    let (j, _, _) = json_of(&["--pred", s(&pred), "--depth-align", "metric"]);
    assert!((f(&j["sequences"][0]["abs_rel"]) - 0.5).abs() < 1e-6, "{j}");

    // Several sequences under one folder, each found by name below the ground truth's root.
    let many = tmp.path().join("many");
    for name in ["a", "b"] {
        // `b/rgb` as `reconstruct --list` names an output of `b/rgb/`: its truth is `gts/b`.
        let dir = if name == "b" { many.join(name).join("rgb") } else { many.join(name) };
        write_scene(&dir, &predicted(&truth), &ExportOptions::default(), &[]).unwrap();
        write_generic(&tmp.path().join("gts").join(name), &truth);
    }
    let (ok, table, log) = d2viz(&["eval-seq", "--pred", s(&many), "--gt", s(&tmp.path().join("gts")), "--dataset", "generic"]);
    assert!(ok, "{log}");
    assert!(table.lines().any(|l| l.starts_with("a ")) && table.lines().any(|l| l.starts_with("b/rgb ")) && table.contains("2 sequence(s)"), "{table}");
}

#[test]
fn eval_seq_reads_sintel_and_tum_layouts() {
    let tmp = tempfile::tempdir().unwrap();
    let truth = seq_common::aligned();
    let pred = tmp.path().join("pred");
    write_scene(&pred, &predicted(&truth), &ExportOptions::default(), &[]).unwrap();
    // Sintel: `.cam` (world → camera) and `.dpt` per frame, under camdata_left/<seq>, depth/<seq>.
    let root = tmp.path().join("sintel");
    for sub in ["camdata_left/alley_2", "depth/alley_2"] {
        std::fs::create_dir_all(root.join(sub)).unwrap();
    }
    for (k, pose) in truth.cam_to_world.iter().enumerate() {
        let cam = d2viz::dynamic::formats::SintelCamera { intrinsics: truth.intrinsics(k).matrix(), world_to_cam: pose.inverse() };
        d2viz::dynamic::formats::write_cam(&root.join(format!("camdata_left/alley_2/frame_{:04}.cam", k + 1)), &cam).unwrap();
        d2viz::dynamic::formats::write_dpt(&root.join(format!("depth/alley_2/frame_{:04}.dpt", k + 1)), &truth.depth[k]).unwrap();
    }
    let many = tmp.path().join("results");
    write_scene(&many.join("alley_2"), &predicted(&truth), &ExportOptions::default(), &[]).unwrap();
    let out = tmp.path().join("s.json");
    let (ok, _, log) = d2viz(&["eval-seq", "--pred", s(&many), "--gt", s(&root), "--dataset", "sintel", "--out", s(&out)]);
    assert!(ok, "{log}");
    let j: Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert!(f(&j["mean"]["ate"]) < 1e-9 && f(&j["mean"]["abs_rel"]) < 1e-6, "{j}");
    assert_eq!(j["alignment"]["depth_max"], 70.0);

    // TUM: RGB stamps at 30 Hz, the truth at 100 Hz with jitter; 15 RGB frames → [::3] → 5.
    let tum = tmp.path().join("tum");
    std::fs::create_dir_all(&tum).unwrap();
    let rgb: String = (0..15).map(|k| format!("{:.6} rgb/{k}.png\n", 100.0 + k as f64 / 30.0)).collect();
    std::fs::write(tum.join("rgb.txt"), format!("# color images\n{rgb}")).unwrap();
    let mut gt_lines = String::from("# timestamp tx ty tz qx qy qz qw\n");
    for k in 0..15 {
        // The frames [::3] carry the truth's poses; the others a far-off pose that must not be picked.
        let pose = if k % 3 == 0 { truth.cam_to_world[k / 3] } else { Isometry3::translation(50.0, 0.0, 0.0) };
        let t = pose.translation.vector;
        let q = pose.rotation.coords;
        gt_lines += &format!("{:.6} {} {} {} {} {} {} {}\n", 100.0 + k as f64 / 30.0 + 0.004, t.x, t.y, t.z, q.x, q.y, q.z, q.w);
        gt_lines += &format!("{:.6} 9 9 9 0 0 0 1\n", 100.0 + k as f64 / 30.0 + 0.015);
    }
    std::fs::write(tum.join("groundtruth.txt"), gt_lines).unwrap();
    let (ok, table, log) = d2viz(&["eval-seq", "--pred", s(&pred), "--gt", s(&tum), "--dataset", "tum"]);
    assert!(ok, "{log}");
    assert!(log.contains("15 of 15 RGB frames associated within 0.02 s, [::3][:90] → 5"), "{log}");
    let row = table.lines().find(|l| l.starts_with("pred")).unwrap();
    let ate: f64 = row.split_whitespace().nth(2).unwrap().parse().unwrap();
    assert!(ate < 1e-4, "{table}");
}

#[test]
fn bad_eval_input_names_the_file_and_line() {
    let tmp = tempfile::tempdir().unwrap();
    let truth = seq_common::aligned();
    let gt = tmp.path().join("gt");
    write_generic(&gt, &truth);
    let pred = tmp.path().join("pred");
    write_scene(&pred, &predicted(&truth), &ExportOptions { monst3r: true, ..Default::default() }, &[]).unwrap();
    let err = |pred: &Path, gt: &Path| {
        let (ok, _, log) = d2viz(&["eval-seq", "--pred", s(pred), "--gt", s(gt), "--dataset", "generic"]);
        assert!(!ok, "{log}");
        log.lines().filter(|l| l.starts_with("error:")).collect::<Vec<_>>().join("\n")
    };
    // A truncated .npy, a missing truth line, a bad number, a folder that is no sequence.
    let demo = pred.join("monst3r");
    let npy = demo.join("frame_0002.npy");
    let bytes = std::fs::read(&npy).unwrap();
    std::fs::write(&npy, &bytes[..bytes.len() - 4]).unwrap();
    let e = err(&demo, &gt);
    assert!(e.contains("frame_0002.npy") && e.contains("data bytes"), "{e}");
    std::fs::write(&npy, &bytes).unwrap();
    let gt_file = gt.join("groundtruth.txt");
    let text = std::fs::read_to_string(&gt_file).unwrap();
    std::fs::write(&gt_file, text.lines().take(4).collect::<Vec<_>>().join("\n")).unwrap();
    let e = err(&pred, &gt);
    assert!(e.contains("5 depth maps for 3 frames"), "{e}");
    let poses_only = tmp.path().join("poses_only");
    std::fs::create_dir_all(&poses_only).unwrap();
    std::fs::copy(&gt_file, poses_only.join("groundtruth.txt")).unwrap();
    let e = err(&pred, &poses_only);
    assert!(e.contains("has 5 frames, the ground truth 3"), "{e}");
    let mut lines: Vec<String> = text.lines().map(String::from).collect();
    let mut tokens: Vec<&str> = lines[1].split(' ').collect();
    tokens[1] = "x";
    lines[1] = tokens.join(" ");
    std::fs::write(&gt_file, lines.join("\n")).unwrap();
    let e = err(&pred, &gt);
    assert!(e.contains("groundtruth.txt") && e.contains("line 2") && e.contains("`x` is not a number"), "{e}");
    let e = err(tmp.path().join("nothing").as_path(), &gt);
    assert!(e.contains("nothing") && e.contains("not found"), "{e}");
    let traj = demo.join("pred_traj.txt");
    std::fs::write(&traj, "0 1 2 3 1 0 0\n").unwrap();
    let e = err(&demo, &gt);
    assert!(e.contains("pred_traj.txt") && e.contains("line 1 has 7 numbers"), "{e}");
}

#[test]
fn snapshot_opens_the_demo_folder_as_our_scene() {
    let tmp = tempfile::tempdir().unwrap();
    let scene = tmp.path().join("scene");
    write_scene(&scene, &seq_common::aligned(), &ExportOptions { monst3r: true, ..Default::default() }, &[]).unwrap();
    let render = |dir: &Path, out: &Path| {
        let (ok, _, log) = d2viz(&["snapshot", "--scene", s(dir), "--view", "3d,depth", "--frame", "2", "--render-size", "160x120", "--camera", "20,-15,1.2", "--out", s(out)]);
        assert!(ok, "{log}");
    };
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    render(&scene, &a);
    render(&scene.join("monst3r"), &b);
    for v in ["3d.png", "depth.png"] {
        assert_eq!(std::fs::read(a.join(v)).unwrap(), std::fs::read(b.join(v)).unwrap(), "{v}: the demo folder renders differently");
    }
    assert_eq!(d2viz::sniff::classify(&scene.join("monst3r")).unwrap(), d2viz::sniff::FileKind::Scene);
    assert_eq!(read_scene(&scene.join("scene.safetensors")).unwrap().num_frames(), 5);
}

#[test]
fn reconstruct_numbers_strided_frames_by_their_place_and_reads_demo_poses_w_first() {
    let tmp = tempfile::tempdir().unwrap();
    let frames = tmp.path().join("frames");
    std::fs::create_dir_all(&frames).unwrap();
    let truth = seq_common::aligned();
    for (k, f) in truth.frames.iter().enumerate() {
        d2viz::dynamic::formats::write_rgb_png(&frames.join(format!("f{k:02}.png")), f.width, f.height, &f.rgb).unwrap();
    }
    let model = common::repo(common::MODEL_L);
    let out = tmp.path().join("out");
    let base = ["reconstruct", "--model", s(&model), "--frames", s(&frames), "--size", "224", "--backend", "cpu", "--niter", "5", "--static"];
    let (ok, _, log) = d2viz(&[&base[..], &["--stride", "2", "--out", s(&out), "--layout", "monst3r"]].concat());
    assert!(ok, "{log}");
    let ours = read_traj(&out.join("pred_traj.txt"), QuatOrder::Xyzw).unwrap();
    assert_eq!(ours.iter().map(|p| p.0).collect::<Vec<_>>(), [0, 2, 4], "frames 0, 2, 4 of the folder");
    let demo = d2viz::scene::demo::read_demo(&out.join("monst3r"), QuatOrder::Wxyz).unwrap();
    assert_eq!(demo.frames.iter().map(|f| f.index).collect::<Vec<_>>(), [0, 2, 4]);
    assert!(max_pose_diff(&demo.cam_to_world, &ours.iter().map(|p| p.1).collect::<Vec<_>>()) < 1e-12);
    // Known poses from the demo folder: read w first, and the log says which order.
    let out2 = tmp.path().join("out2");
    let (ok, _, log) = d2viz(&[&base[..], &["--stride", "2", "--out", s(&out2), "--poses", s(&out.join("monst3r/pred_traj.txt"))]].concat());
    assert!(ok, "{log}");
    assert!(log.contains("read as `t x y z qw qx qy qz` (its folder is a MonST3R demo folder"), "{log}");
    let held = read_scene(&out2.join("scene.safetensors")).unwrap();
    assert!(max_pose_diff(&held.cam_to_world, &demo.cam_to_world) < 1e-9, "known poses are held fixed");
}
