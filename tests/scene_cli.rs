//! The sequence path end to end on the random-weight checkpoints: each image encoded once gives the
//! pair forward's outputs, the pipeline hands over the frames and each pair as they come, `reconstruct` writes every output and `align` on its kept pairs
//! reproduces it, `--list --shard` splits, skips and survives a bad sequence, `snapshot --pairs
//! --shard`, and one-line errors for bad input.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use d2viz::engine::{BackendChoice, Engine, RunOptions};
use d2viz::prediction::{SafetensorsFile, ViewInput, load_view_indices};
use d2viz::scene::export::{is_complete, read_scene};

fn d2viz() -> Command {
    Command::new(env!("CARGO_BIN_EXE_d2viz"))
}

fn run(args: &[&str]) -> (bool, String) {
    let out = d2viz().args(args).output().expect("run d2viz");
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(!stderr.contains("panicked"), "panic: {stderr}");
    (out.status.success(), stderr)
}

fn run_ok(args: &[&str]) -> String {
    let (ok, stderr) = run(args);
    assert!(ok, "d2viz {args:?} failed: {stderr}");
    stderr
}

fn run_err(args: &[&str]) -> String {
    let (ok, stderr) = run(args);
    assert!(!ok, "d2viz {args:?} should fail");
    let errors: Vec<&str> = stderr.lines().filter(|l| l.starts_with("error:")).collect();
    assert_eq!(errors.len(), 1, "expected one error line, got: {stderr}");
    errors[0].to_string()
}

fn s(p: &Path) -> &str {
    p.to_str().expect("utf-8 path")
}

/// `n` frames of the synthetic scene as PNGs in `dir` (created).
fn write_frames(dir: &Path, n: usize, w: usize, h: usize) -> Vec<PathBuf> {
    std::fs::create_dir_all(dir).unwrap();
    let t = d2viz::scene::synthetic::generate(&d2viz::scene::synthetic::SceneSpec::still(n, w, h));
    (0..n)
        .map(|k| {
            let p = dir.join(format!("f{k:02}.png"));
            d2viz::dynamic::formats::write_rgb_png(&p, w, h, &t.rgb[k]).unwrap();
            p
        })
        .collect()
}

/// The pair forward against encoding each image once (three stacked in one pass) and decoding
/// the pairs from those tokens, on one backend.
fn check_encode_once(backend: BackendChoice, model: &str, fixture_name: &str) {
    let engine = Engine::load(common::repo(model).to_str().unwrap(), backend).unwrap();
    let f = SafetensorsFile::open(&common::unpacked(fixture_name)).unwrap();
    let (a, b) = (f.f32("view1.img").unwrap(), f.f32("view2.img").unwrap());
    let opts = RunOptions::default();
    let pair = engine.run_inputs(ViewInput { img: a.clone() }, ViewInput { img: b.clone() }, &opts).unwrap();
    let tokens = engine.encode(&[&b, &a, &b], None).unwrap();
    assert_eq!(tokens.len(), 3);
    let enc = engine.run_encoded(ViewInput { img: a.clone() }, &tokens[1], ViewInput { img: b.clone() }, &tokens[2], &opts).unwrap();
    let rev = engine.run_encoded(ViewInput { img: b.clone() }, &tokens[0], ViewInput { img: a.clone() }, &tokens[1], &opts).unwrap();
    let want_rev = engine.run_inputs(ViewInput { img: b }, ViewInput { img: a }, &opts).unwrap();
    for (name, x, y) in [
        ("pts3d1", &pair.pts3d1, &enc.pts3d1),
        ("conf1", &pair.conf1, &enc.conf1),
        ("pts3d2", &pair.pts3d2, &enc.pts3d2),
        ("conf2", &pair.conf2, &enc.conf2),
        ("reverse pts3d2", &want_rev.pts3d2, &rev.pts3d2),
    ] {
        assert_eq!(x.shape, y.shape, "{name}");
        let worst = x.data.iter().zip(&y.data).map(|(p, q)| (p - q).abs() / p.abs().max(1.0)).fold(0f32, f32::max);
        // Each token row goes through the same kernels either way; stacking more rows may only
        // change the GEMM's blocking, i.e. the f32 rounding.
        assert!(worst < 1e-5, "{backend:?} {name}: relative difference {worst}");
    }
}

#[test]
fn each_image_encoded_once_gives_the_pair_outputs() {
    check_encode_once(BackendChoice::Cpu, common::MODEL_T, "public/fixture_T_A");
}

#[test]
fn each_image_encoded_once_gives_the_pair_outputs_on_the_gpu_backend() {
    // wgpu on whatever adapter there is (lavapipe on CI); the small 224 checkpoint keeps it quick.
    check_encode_once(BackendChoice::Gpu, common::MODEL_L, "public/fixture_L_A");
}

/// The pipeline hands over what it has made as it goes (the app's views fill in from it): the
/// frames once, before any pair, then each pair in the plan's order, equal to what the run returns.
#[test]
fn the_pipeline_hands_over_the_frames_then_each_pair() {
    use d2viz::scene::pipeline::{Control, Partial, infer_pairs, load_frames, planned_pairs};
    use std::sync::Mutex;
    let tmp = tempfile::Builder::new().prefix("d2viz-scene-partial-").tempdir().unwrap();
    let paths = write_frames(&tmp.path().join("frames"), 3, 64, 48);
    let engine = Engine::load(common::repo(common::MODEL_L).to_str().unwrap(), BackendChoice::Cpu).unwrap();
    let (pairs, _) = planned_pairs(&d2viz::scene::SceneGraph::Complete, 3, true).unwrap();
    #[derive(Debug, PartialEq)]
    enum Got {
        Frames(usize),
        Pair(usize, usize, Vec<[f32; 3]>),
    }
    let got: Mutex<Vec<Got>> = Mutex::default();
    let publish = |p: Partial<'_>| {
        got.lock().unwrap().push(match p {
            Partial::Frames(f) => Got::Frames(f.len()),
            Partial::Pair(p) => Got::Pair(p.i, p.j, p.points.pts2.data.clone()),
        })
    };
    let ctl = Control { progress: &|_| {}, cancel: None, partial: Some(&publish) };
    let (frames, views) = load_frames(&paths, 224, &ctl).unwrap();
    assert_eq!(*got.lock().unwrap(), [Got::Frames(3)], "the frames as soon as they are loaded");
    let all = infer_pairs(&engine, frames, &views, &pairs, 2, &ctl, |_, _, _| Ok(())).unwrap();
    let got = got.into_inner().unwrap();
    let want: Vec<Got> = std::iter::once(Got::Frames(3)).chain(all.pairs.iter().map(|p| Got::Pair(p.i, p.j, p.points.pts2.data.clone()))).collect();
    assert_eq!(all.pairs.iter().map(|p| (p.i, p.j)).collect::<Vec<_>>(), pairs);
    assert!(got == want, "{} partial results, {} expected", got.len(), want.len());
}

#[test]
fn reconstruct_writes_every_output_and_align_reproduces_it_from_the_kept_pairs() {
    let tmp = tempfile::Builder::new().prefix("d2viz-scene-cli-").tempdir().unwrap();
    let frames = tmp.path().join("frames");
    let paths = write_frames(&frames, 3, 64, 48);
    let out = tmp.path().join("out");
    let model = common::repo(common::MODEL_L);
    let common = ["--size", "224", "--backend", "cpu", "--niter", "20"];
    let log = run_ok(&[&["reconstruct", "--model", s(&model), "--frames", s(&frames), "--out", s(&out), "--keep-pairs"][..], &common].concat());
    assert!(log.contains("3 frames, scene graph complete: 6 pairs"), "{log}");
    assert!(is_complete(&out));
    let scene = read_scene(&out.join("scene.safetensors")).unwrap();
    assert_eq!(scene.num_frames(), 3);
    assert_eq!(scene.frames.iter().map(|f| f.name.as_str()).collect::<Vec<_>>(), ["f00", "f01", "f02"]);
    assert!(scene.frames.iter().all(|f| (f.width, f.height) == (224, 224)));
    assert!(scene.dynamic.is_some(), "the dynamic analysis runs unless --static");
    for f in ["pred_traj.txt", "pred_intrinsics.txt", "scene.glb", "scene.ply", "colmap/cameras.txt", "colmap/images.txt", "colmap/points3D.txt", "depth/f01.png", "dyn/f02.png"] {
        assert!(out.join(f).is_file(), "{f}");
    }
    let mut kept: Vec<PathBuf> = std::fs::read_dir(out.join("pairs")).unwrap().map(|e| e.unwrap().path()).collect();
    assert_eq!(kept.len(), 6);
    // In the scene graph's order, so the alignment sums in the same order.
    let order = d2viz::scene::SceneGraph::Complete.pairs(3).unwrap();
    kept.sort_by_key(|p| {
        let (i, j) = load_view_indices(p).unwrap().unwrap();
        order.iter().position(|&q| q == (i, j)).unwrap()
    });
    for k in &kept {
        let (i, j) = load_view_indices(k).unwrap().unwrap();
        assert_eq!(k.file_name().unwrap().to_str().unwrap(), format!("{i:04}_{j:04}.safetensors"));
    }
    // `align` on the kept pairs runs the same alignment on the same numbers: the same scene.
    let out2 = tmp.path().join("out2");
    let mut args = vec!["align", "--out", s(&out2), "--niter", "20", "--pred"];
    args.extend(kept.iter().map(|p| s(p)));
    run_ok(&args);
    let again = read_scene(&out2.join("scene.safetensors")).unwrap();
    assert_eq!(again.cam_to_world, scene.cam_to_world);
    assert_eq!(again.focal, scene.focal);
    assert_eq!(again.depth, scene.depth);
    assert_eq!(again.frames.iter().map(|f| &f.rgb).collect::<Vec<_>>(), scene.frames.iter().map(|f| &f.rgb).collect::<Vec<_>>());
    // `infer --idx` writes the same contract for one pair (its encoder stacks two images).
    let one = tmp.path().join("one.safetensors");
    run_ok(&["infer", "--model", s(&model), s(&paths[0]), s(&paths[2]), "--idx", "0,2", "--out", s(&one), "--size", "224", "--backend", "cpu"]);
    assert_eq!(load_view_indices(&one).unwrap(), Some((0, 2)));
    let (x, y) = (SafetensorsFile::open(&one).unwrap(), SafetensorsFile::open(&out.join("pairs/0000_0002.safetensors")).unwrap());
    let (px, py) = (x.f32("pred2.pts3d_in_other_view").unwrap(), y.f32("pred2.pts3d_in_other_view").unwrap());
    let worst = px.data.iter().zip(&py.data).map(|(p, q)| (p - q).abs() / p.abs().max(1.0)).fold(0f32, f32::max);
    assert!(worst < 1e-5, "{worst}");
}

#[test]
fn list_shards_skip_complete_sequences_and_survive_a_bad_one() {
    let tmp = tempfile::Builder::new().prefix("d2viz-scene-list-").tempdir().unwrap();
    let data = tmp.path().join("data");
    for name in ["s0", "s2", "s3"] {
        write_frames(&data.join(name).join("rgb"), 2, 32, 24);
    }
    write_frames(&data.join("bad").join("rgb"), 1, 32, 24);
    let list = tmp.path().join("list.txt");
    std::fs::write(&list, "# sequences\ndata/s0/rgb\ndata/bad/rgb\ndata/s2/rgb\ndata/s3/rgb\n").unwrap();
    let out = tmp.path().join("out");
    let model = common::repo(common::MODEL_L);
    let go = |shard: &str| run(&["reconstruct", "--model", s(&model), "--list", s(&list), "--shard", shard, "--out", s(&out), "--size", "224", "--backend", "cpu", "--niter", "5", "--static"]);
    let (ok, log) = go("0/2");
    assert!(ok, "{log}");
    assert!(is_complete(&out.join("s0/rgb")) && is_complete(&out.join("s2/rgb")), "{log}");
    assert!(!out.join("bad").exists() && !out.join("s3").exists());
    // Shard 1 of 2: the bad sequence fails with its reason, the next one is still done.
    let (ok, log) = go("1/2");
    assert!(!ok);
    assert!(log.lines().any(|l| l.starts_with("error: [1]") && l.contains("need at least 2")), "{log}");
    assert!(log.contains("1 sequence(s) failed"), "{log}");
    assert!(is_complete(&out.join("s3/rgb")), "{log}");
    // A rerun skips what is complete.
    let before = std::fs::metadata(out.join("s0/rgb/scene.safetensors")).unwrap().modified().unwrap();
    let (ok, log) = go("0/2");
    assert!(ok && log.matches("complete, skipped").count() == 2, "{log}");
    assert_eq!(std::fs::metadata(out.join("s0/rgb/scene.safetensors")).unwrap().modified().unwrap(), before);
}

#[test]
fn snapshot_pairs_take_their_shard() {
    let tmp = tempfile::Builder::new().prefix("d2viz-scene-snap-").tempdir().unwrap();
    let frames = write_frames(&tmp.path().join("f"), 4, 32, 24);
    let list = tmp.path().join("pairs.txt");
    std::fs::write(&list, format!("{} {}\n{} {}\n{} {}\n", s(&frames[0]), s(&frames[1]), s(&frames[1]), s(&frames[2]), s(&frames[2]), s(&frames[3]))).unwrap();
    let out = tmp.path().join("out");
    let model = common::repo(common::MODEL_L);
    run_ok(&["snapshot", "--model", s(&model), "--pairs", s(&list), "--shard", "1/3", "--out", s(&out), "--render-size", "64x64", "--backend", "cpu", "--view", "pair"]);
    let dirs: Vec<String> = std::fs::read_dir(&out).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    assert_eq!(dirs, ["2_f01_f02"]);
}

#[test]
fn bad_sequence_input_is_one_line_naming_the_problem() {
    let tmp = tempfile::Builder::new().prefix("d2viz-scene-bad-").tempdir().unwrap();
    let frames = write_frames(&tmp.path().join("f"), 2, 32, 24);
    let out = tmp.path().join("out");
    let model = common::repo(common::MODEL_L);
    let fx = common::unpacked("public/fixture_L_A");
    let e = run_err(&["align", "--pred", s(&fx), "--out", s(&out)]);
    assert!(e.contains("fixture_L_A") && e.contains("view1.idx"), "{e}");
    let e = run_err(&["reconstruct", "--model", s(&model), s(&frames[0]), "--out", s(&out)]);
    assert!(e.contains("at least two images"), "{e}");
    let e = run_err(&["reconstruct", "--model", s(&model), "--frames", s(&tmp.path().join("nope")), "--out", s(&out)]);
    assert!(e.contains("nope"), "{e}");
    let poses = tmp.path().join("poses.txt");
    std::fs::write(&poses, "0 0 0 0 0 0 0 1\n").unwrap();
    let e = run_err(&["reconstruct", "--model", s(&model), s(&frames[0]), s(&frames[1]), "--out", s(&out), "--poses", s(&poses), "--size", "224", "--backend", "cpu"]);
    assert!(e.contains("1 poses for 2 frames"), "{e}");
    // The same pair twice.
    let one = tmp.path().join("p.safetensors");
    run_ok(&["infer", "--model", s(&model), s(&frames[0]), s(&frames[1]), "--out", s(&one), "--size", "224", "--backend", "cpu"]);
    let e = run_err(&["align", "--pred", s(&one), s(&one), "--out", s(&out)]);
    assert!(e.contains("pair (0, 1) is given twice"), "{e}");
    let (ok, log) = run(&["reconstruct", "--model", s(&model), s(&frames[0]), s(&frames[1]), "--out", s(&out), "--scene-graph", "star"]);
    assert!(!ok && log.contains("unknown name"), "{log}");
}
