//! `d2viz infer` end to end: the output contract, `--inputs`, attention queries, and one-line
//! errors with a non-zero exit for bad input.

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
