//! `d2viz infer` end to end: the output contract, `--inputs`, attention queries, and one-line
//! errors with a non-zero exit for bad input, found before the network runs; and what every
//! command that loads a checkpoint tells the user (the backend choice, the loader's warnings).

mod common;

use std::path::Path;
use std::process::Command;

use common::{MODEL_T, assert_close_packed, fixture, hub, repo, unpacked};
use d2viz::prediction::SafetensorsFile;

fn d2viz() -> Command {
    Command::new(env!("CARGO_BIN_EXE_d2viz"))
}

fn run_ok(args: &[&str]) -> String {
    let out = d2viz().args(args).output().expect("run d2viz");
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(out.status.success(), "d2viz {args:?} failed: {stderr}");
    stderr
}

/// Runs a failing command and returns its single `error:` line.
fn run_err(args: &[&str]) -> String {
    let out = d2viz().args(args).output().expect("run d2viz");
    assert!(!out.status.success(), "d2viz {args:?} should fail");
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    let errors: Vec<&str> = stderr.lines().filter(|l| l.starts_with("error:")).collect();
    assert_eq!(errors.len(), 1, "expected one error line, got: {stderr}");
    assert!(!stderr.contains("panicked"), "panic: {stderr}");
    errors[0].to_string()
}

/// A path in a fresh directory that is removed when the guard drops.
fn tmp(name: &str) -> (tempfile::TempDir, std::path::PathBuf) {
    let dir = tempfile::Builder::new().prefix("d2viz-cli-infer-").tempdir().expect("temp dir");
    let path = dir.path().join(name);
    (dir, path)
}

fn p(path: &Path) -> &str {
    path.to_str().expect("utf-8 path")
}

#[test]
fn inputs_file_reproduces_the_fixture_and_writes_the_contract() {
    let (_out_dir, out) = tmp("t_a.safetensors");
    let fx = unpacked("public/fixture_T_A");
    run_ok(&[
        "infer",
        "--model",
        p(&repo(MODEL_T)),
        "--inputs",
        p(&fx),
        "--out",
        p(&out),
        "--backend",
        "cpu",
        "--attn-queries1",
        "0,100,767",
        "--attn-queries2",
        "all",
    ]);
    let ours = SafetensorsFile::open(&out).expect("output");
    let reference = SafetensorsFile::open(&fx).expect("fixture");
    for (key, shape) in [
        ("view1.img", vec![1, 3, 384, 512]),
        ("view2.img", vec![1, 3, 384, 512]),
        ("view1.true_shape", vec![1, 2]),
        ("view2.true_shape", vec![1, 2]),
        ("pred1.pts3d", vec![1, 384, 512, 3]),
        ("pred1.conf", vec![1, 384, 512]),
        ("pred2.pts3d_in_other_view", vec![1, 384, 512, 3]),
        ("pred2.conf", vec![1, 384, 512]),
        ("attn.1to2.rows", vec![4, 4, 3, 768]),
        ("attn.1to2.query_idx", vec![3]),
        ("attn.2to1.rows", vec![4, 4, 768, 768]),
        ("attn.2to1.query_idx", vec![768]),
    ] {
        assert_eq!(ours.shape(key), Some(shape), "{key}");
    }
    assert_eq!(ours.i32("view1.true_shape").expect("i32"), [384, 512]);
    assert_eq!(ours.i32("attn.1to2.query_idx").expect("i32"), [0, 100, 767]);
    for (key, atol, rtol) in [("pred1.pts3d", 9e-3, 1e-3), ("pred2.conf", 3e-3, 1e-3)] {
        let a = ours.f32(key).expect("ours");
        let b = reference.f32(key).expect("fixture");
        assert_close_packed(key, &a.data, &b.data, atol, rtol);
    }
    // Rows of all 768 view-2 queries, checked against the fixture's rows for its 32 queries.
    let rows = ours.f32("attn.2to1.rows").expect("rows");
    let q: Vec<i32> = reference.i32("attn.2to1.query_idx").expect("query_idx");
    let want = reference.f32("attn.2to1.rows").expect("rows");
    let (l, h, nk) = (4, 4, 768);
    let mut picked = Vec::new();
    for li in 0..l {
        for hi in 0..h {
            for &qi in &q {
                let base = ((li * h + hi) * 768 + qi as usize) * nk;
                picked.extend_from_slice(&rows.data[base..base + nk]);
            }
        }
    }
    assert_close_packed("attn.2to1.rows", &picked, &want.data, 5e-6, 1e-4);
}

#[test]
fn images_run_through_preprocessing_and_match_the_fixture() {
    let (_out_dir, out) = tmp("t_a_images.safetensors");
    run_ok(&[
        "infer",
        "--model",
        p(&hub("public/hub_T")),
        p(&fixture("public/images/land_640x480.png")),
        p(&fixture("public/images/land_517x389.png")),
        "--out",
        p(&out),
        "--backend",
        "cpu",
    ]);
    let ours = SafetensorsFile::open(&out).expect("output");
    let reference = SafetensorsFile::open(&unpacked("public/fixture_T_A")).expect("fixture");
    // The preprocessed inputs are u8-exact, so the tensors are equal.
    assert_eq!(ours.f32("view2.img").expect("img").data, reference.f32("view2.img").expect("img").data);
    let a = ours.f32("pred2.pts3d_in_other_view").expect("ours");
    let b = reference.f32("pred2.pts3d_in_other_view").expect("fixture");
    assert_close_packed("pred2.pts3d_in_other_view", &a.data, &b.data, 9e-3, 1e-3);
    assert!(ours.shape("attn.1to2.rows").is_none(), "no attention asked for");
}

#[test]
fn bad_inputs_fail_with_one_line() {
    let (_out_dir, out) = tmp("never.safetensors");
    let img = fixture("public/images/land_640x480.png");
    let model = repo(MODEL_T);
    let (_garbage_dir, garbage) = tmp("garbage.pth");
    std::fs::write(&garbage, b"this is not a checkpoint").expect("write");

    let e = run_err(&["infer", "--model", "no/such/model.pth", p(&img), p(&img), "--out", p(&out)]);
    assert!(e.contains("no/such/model.pth"), "{e}");
    let e = run_err(&["infer", "--model", p(&garbage), p(&img), p(&img), "--out", p(&out)]);
    assert!(e.contains("garbage.pth"), "{e}");
    let e = run_err(&["infer", "--model", p(&model), p(&garbage), p(&img), "--out", p(&out), "--backend", "cpu"]);
    assert!(e.contains("garbage.pth"), "{e}");
    let e = run_err(&["infer", "--model", p(&model), p(&img), p(&img), "--out", p(&out), "--backend", "cpu", "--attn-queries1", "5,900"]);
    assert!(e.contains("900") && e.contains("768"), "{e}");
    let e = run_err(&["infer", "--model", p(&model), "--inputs", p(&img), "--out", p(&out), "--backend", "cpu"]);
    assert!(e.contains("land_640x480.png"), "{e}");
    assert!(!out.exists(), "no output is written on failure");
}

enum Values {
    F32(Vec<f32>),
    I32(Vec<i32>),
}

/// A safetensors file of `(name, shape, values)`.
fn write_safetensors(path: &Path, tensors: &[(&str, Vec<usize>, Values)]) {
    let bytes: Vec<(String, Vec<u8>, safetensors::Dtype, Vec<usize>)> = tensors
        .iter()
        .map(|(name, shape, v)| {
            let (data, dtype) = match v {
                Values::F32(f) => (f.iter().flat_map(|x| x.to_le_bytes()).collect(), safetensors::Dtype::F32),
                Values::I32(i) => (i.iter().flat_map(|x| x.to_le_bytes()).collect(), safetensors::Dtype::I32),
            };
            (name.to_string(), data, dtype, shape.clone())
        })
        .collect();
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = bytes
        .iter()
        .map(|(n, d, t, s)| (n.clone(), safetensors::tensor::TensorView::new(*t, s.clone(), d).expect("view")))
        .collect();
    safetensors::serialize_to_file(views, None, path).expect("write safetensors");
}

#[test]
fn flags_are_checked_before_the_network_runs() {
    let (_dir, out) = tmp("never.safetensors");
    let img = fixture("public/images/land_640x480.png");
    let model = repo(MODEL_T);
    // Syntax before the checkpoint is even opened (the model does not exist).
    let e = run_err(&["infer", "--model", "no/such/model.pth", p(&img), p(&img), "--out", p(&out), "--attn-queries1", "5,x"]);
    assert!(e.contains("--attn-queries1") && e.contains("`x`") && !e.contains("no/such"), "{e}");
    let e = run_err(&["infer", "--model", "no/such/model.pth", p(&img), p(&img), "--out", p(&out), "--size", "100"]);
    assert!(e.contains("--size") && e.contains("100"), "{e}");
    let e = run_err(&["infer", "--model", "no/such/model.pth", p(&img), p(&img), "--out", p(&out), "--min-conf", "nan"]);
    assert!(e.contains("--min-conf"), "{e}");
    // Ranges once the inputs are read, before the network: this view 2 (48×70) is no multiple of
    // the patch size, which the network would refuse with another error.
    let (_in_dir, inputs) = tmp("odd.safetensors");
    let zeros = |n: usize| Values::F32(vec![0f32; n]);
    write_safetensors(
        &inputs,
        &[
            ("view1.img", vec![1, 3, 64, 64], zeros(3 * 64 * 64)),
            ("view2.img", vec![1, 3, 48, 70], zeros(3 * 48 * 70)),
            ("view1.true_shape", vec![1, 2], Values::I32(vec![64, 64])),
            ("view2.true_shape", vec![1, 2], Values::I32(vec![48, 70])),
        ],
    );
    let e = run_err(&["infer", "--model", p(&model), "--inputs", p(&inputs), "--out", p(&out), "--backend", "cpu", "--attn-queries2", "3,5000"]);
    assert!(e.contains("--attn-queries2") && e.contains("5000") && e.contains("12 tokens"), "{e}");
    assert!(!out.exists());
}

/// `hub_T` with one key the network does not use, so that loading it warns.
fn checkpoint_with_an_unused_key(dir: &Path) -> std::path::PathBuf {
    let hub = hub("public/hub_T");
    let ck = dir.join("hub_extra");
    std::fs::create_dir_all(&ck).expect("dir");
    std::fs::copy(hub.join("config.json"), ck.join("config.json")).expect("config");
    let bytes = std::fs::read(hub.join("model.safetensors")).expect("model");
    let st = safetensors::SafeTensors::deserialize(&bytes).expect("safetensors");
    let extra = vec![0u8; 16];
    let mut views: Vec<(String, safetensors::tensor::TensorView<'_>)> = st.tensors();
    views.push(("prediction_head.extra.weight".into(), safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![2, 2], &extra).expect("view")));
    safetensors::serialize_to_file(views, None, &ck.join("model.safetensors")).expect("write");
    ck
}

#[test]
fn every_command_that_runs_a_checkpoint_reports_the_backend_choice_and_warnings() {
    let (dir, _) = tmp("x");
    let ck = checkpoint_with_an_unused_key(dir.path());
    let (a, b) = (fixture("public/images/land_640x480.png"), fixture("public/images/land_517x389.png"));
    let out = dir.path().join("out");
    let o = |name: &str| out.join(name);
    let runs: Vec<Vec<String>> = vec![
        vec!["infer".into(), "--out".into(), p(&o("pred.safetensors")).into(), "--size".into(), "224".into()],
        vec!["snapshot".into(), "--out".into(), p(&o("snap")).into(), "--view".into(), "pair".into(), "--render-size".into(), "64x64".into(), "--size".into(), "224".into()],
        vec!["analyze".into(), "--out".into(), p(&o("analysis")).into()],
    ];
    for mut args in runs {
        args.extend(["--model".into(), p(&ck).into(), "--backend".into(), "auto".into(), p(&a).into(), p(&b).into()]);
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let err = run_ok(&args);
        // lavapipe is a software adapter: auto says it takes the cpu backend, and why.
        assert!(err.lines().any(|l| l.starts_with("auto:")), "{}: no backend note in {err}", args[0]);
        assert!(err.lines().any(|l| l.starts_with("warning:") && l.contains("prediction_head.extra.weight")), "{}: no loader warning in {err}", args[0]);
    }
}
