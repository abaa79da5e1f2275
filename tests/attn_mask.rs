//! Attention intervention (issue 18 item 3): key tokens left out of the decoder's
//! cross-attention. The masked attention on the cpu backend and on the gpu backend (lavapipe)
//! against a direct computation; masking nothing changes a run bit for bit on both; masking
//! changes it; `infer --mask-keys1/2` and its errors.

mod common;

use std::path::Path;

use common::{random, repo};
use std::process::Command;

use d2viz::backend::Backend;
use d2viz::backend::cpu::CpuBackend;
use d2viz::backend::gpu::{GpuBackend, GpuOptions, KernelStyle};
use d2viz::engine::{BackendChoice, Engine, RunOptions};
use d2viz::model::cross_attention::{KeyMask, masked_attention};
use d2viz::prediction::ViewInput;
use d2viz::tensor::HostTensor;

const U: f64 = 1.0 / (1u64 << 24) as f64;

/// The attention of every query over the `kept` keys only, by plain loops in f64.
fn direct(q: &HostTensor, k: &HostTensor, v: &HostTensor, heads: usize, kept: &[usize]) -> Vec<f64> {
    let (nq, c) = (q.shape[0], q.shape[1]);
    let d = c / heads;
    let mut out = vec![0f64; nq * c];
    for i in 0..nq {
        for h in 0..heads {
            let s: Vec<f64> = kept.iter().map(|&j| (0..d).map(|p| q.data[i * c + h * d + p] as f64 * k.data[j * c + h * d + p] as f64).sum::<f64>() / (d as f64).sqrt()).collect();
            let m = s.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            let w: Vec<f64> = s.iter().map(|x| (x - m).exp()).collect();
            let z: f64 = w.iter().sum();
            for p in 0..d {
                out[i * c + h * d + p] = kept.iter().zip(&w).map(|(&j, w)| w * v.data[j * c + h * d + p] as f64).sum::<f64>() / z;
            }
        }
    }
    out
}

fn on<B: Backend>(b: &B, q: &HostTensor, k: &HostTensor, v: &HostTensor, heads: usize, kept: Option<&[usize]>) -> HostTensor {
    let (q, k, v) = (b.upload(q.view()).unwrap(), b.upload(k.view()).unwrap(), b.upload(v.view()).unwrap());
    b.download(&masked_attention(b, &q, &k, &v, heads, kept).unwrap()).unwrap()
}

fn gpu(style: KernelStyle) -> GpuBackend {
    GpuBackend::with_options(GpuOptions { allow_software: true, kernels: Some(style) }).unwrap_or_else(|e| panic!("no GPU adapter (lavapipe is required): {e}"))
}

#[test]
fn masked_attention_equals_a_direct_computation_on_both_backends() {
    let (nq, nk, heads, d) = (37, 53, 2, 8);
    let c = heads * d;
    let (q, k, v) = (random(&[nq, c], 1, -1.5, 1.5), random(&[nk, c], 2, -1.5, 1.5), random(&[nk, c], 3, -1.0, 1.0));
    // Every third key masked, and the first (an attention sink's place).
    let kept: Vec<usize> = (0..nk).filter(|j| j % 3 != 0).collect();
    let want = direct(&q, &k, &v, heads, &kept);
    // As `tests/gpu_ops.rs` bounds attention: scores |s| ≤ d·1.5²/√d carry dot-product errors
    // ≤ 2·d·u·|s|max, exp adds (3 + 4|s|max) ulp (WGSL), the weighted sum of |v| ≤ 1 Nk·u.
    let smax = d as f64 * 2.25 / (d as f64).sqrt();
    let tol = 2.0 * (2.0 * d as f64 * U * smax + (3.0 + 4.0 * smax) * U) + 2.0 * nk as f64 * U;
    let cpu = CpuBackend::new();
    let gpus = [gpu(KernelStyle::Register), gpu(KernelStyle::Tiled)];
    let results = [("cpu", on(&cpu, &q, &k, &v, heads, Some(&kept))), ("gpu register", on(&gpus[0], &q, &k, &v, heads, Some(&kept))), ("gpu tiled", on(&gpus[1], &q, &k, &v, heads, Some(&kept)))];
    for (name, got) in &results {
        assert_eq!(got.shape, [nq, c]);
        let worst = got.data.iter().zip(&want).map(|(&g, &w)| (g as f64 - w).abs()).fold(0.0, f64::max);
        assert!(worst <= tol, "{name}: {worst:e} > {tol:e}");
    }
    // What a masked key holds does not matter: scramble its k and v rows.
    let scramble = |t: &HostTensor, seed: u64| {
        let noise = random(&t.shape, seed, -9.0, 9.0);
        let data = t.data.iter().zip(&noise.data).enumerate().map(|(i, (&a, &b))| if (i / c) % 3 == 0 { b } else { a }).collect();
        HostTensor::new(t.shape.clone(), data).unwrap()
    };
    let (k2, v2) = (scramble(&k, 4), scramble(&v, 5));
    assert_eq!(on(&cpu, &q, &k2, &v2, heads, Some(&kept)).data, results[0].1.data);
    assert_eq!(on(&gpus[0], &q, &k2, &v2, heads, Some(&kept)).data, results[1].1.data);
    // No mask is the backend's own attention, bit for bit.
    let up = |t: &HostTensor| cpu.upload(t.view()).unwrap();
    let own = cpu.download(&cpu.attention(&up(&q), &up(&k), &up(&v), heads).unwrap()).unwrap();
    assert_eq!(on(&cpu, &q, &k, &v, heads, None).data, own.data);
    let e = masked_attention(&cpu, &up(&q), &up(&k), &up(&v), heads, Some(&[0, nk][..])).err().expect("a kept key out of range").to_string();
    assert!(e.contains(&format!("kept key {nk} is out of range")), "{e}");
}

#[test]
fn key_masks_name_their_bad_tokens() {
    let m = KeyMask { masked: [vec![3, 1], vec![]] };
    assert_eq!(m.kept(0, 5).unwrap(), Some(vec![0, 2, 4]));
    assert_eq!(m.kept(1, 5).unwrap(), None);
    let e = KeyMask { masked: [vec![], vec![7]] }.kept(1, 5).unwrap_err().to_string();
    assert!(e.contains("masked key token 7 of view 2") && e.contains("0..5"), "{e}");
    let e = KeyMask { masked: [vec![0, 1], vec![]] }.kept(0, 2).unwrap_err().to_string();
    assert!(e.contains("every key token of view 1"), "{e}");
}

fn inputs() -> (ViewInput, ViewInput) {
    let load = |p: &str| ViewInput { img: d2viz::preprocess::load_image(&repo(p), 224).unwrap().tensor() };
    (load("tests/fixtures/public/images/land_640x480.png"), load("tests/fixtures/public/images/land_517x389.png"))
}

#[test]
fn masking_nothing_changes_nothing_and_masking_changes_the_run_on_both_backends() {
    let (v1, v2) = inputs();
    let opts = RunOptions::default();
    for backend in [BackendChoice::Cpu, BackendChoice::Gpu] {
        let engine = Engine::load(repo(common::MODEL_T).to_str().unwrap(), backend).unwrap();
        let plain = engine.run_inputs(v1.clone(), v2.clone(), &opts).unwrap();
        let none = engine.run_inputs_masked(v1.clone(), v2.clone(), &opts, &KeyMask::default()).unwrap();
        for (name, a, b) in [("pts3d1", &plain.pts3d1, &none.pts3d1), ("pts3d2", &plain.pts3d2, &none.pts3d2), ("conf1", &plain.conf1, &none.conf1), ("conf2", &plain.conf2, &none.conf2)] {
            assert_eq!(a.data, b.data, "{backend:?} {name}: masking nothing changed it");
        }
        // View 2's left half out of view 1's cross-attention: view 1's points move; view 2's
        // too, as its branch reads view 1's changed tokens from the second layer on.
        let left: Vec<usize> = (0..196).filter(|t| t % 14 < 7).collect();
        let masked = engine.run_inputs_masked(v1.clone(), v2.clone(), &opts, &KeyMask { masked: [vec![], left] }).unwrap();
        let moved = |a: &HostTensor, b: &HostTensor| a.data.iter().zip(&b.data).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
        assert!(moved(&plain.pts3d1, &masked.pts3d1) > 1e-3, "{backend:?}: masking changed nothing");
        let keep = RunOptions { keep_attention: true, ..RunOptions::default() };
        let e = engine.run_inputs_masked(v1.clone(), v2.clone(), &keep, &KeyMask::default()).unwrap_err().to_string();
        assert!(e.contains("keeps no attention"), "{e}");
    }
}

fn d2viz(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_d2viz")).args(args).output().unwrap()
}

#[test]
fn infer_masks_key_tokens_and_refuses_bad_ones() {
    let tmp = tempfile::Builder::new().prefix("d2viz-attn-mask-").tempdir().unwrap();
    let (t, a, b) = (repo(common::MODEL_T), repo("tests/fixtures/public/images/land_640x480.png"), repo("tests/fixtures/public/images/land_517x389.png"));
    let s = |p: &Path| p.to_str().unwrap().to_string();
    let run = |extra: &[&str], out: &Path| {
        let mut args = vec!["infer".to_string(), "--model".into(), s(&t), s(&a), s(&b), "--size".into(), "224".into(), "--backend".into(), "cpu".into(), "--out".into(), s(out)];
        args.extend(extra.iter().map(|x| x.to_string()));
        d2viz(&args.iter().map(String::as_str).collect::<Vec<_>>())
    };
    let (plain, masked) = (tmp.path().join("plain.safetensors"), tmp.path().join("masked.safetensors"));
    assert!(run(&[], &plain).status.success());
    let o = run(&["--mask-keys2", "0,1,2,14,15,16"], &masked);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let read = |p: &Path| d2viz::prediction::SafetensorsFile::open(p).unwrap().f32("pred1.pts3d").unwrap();
    assert_ne!(read(&plain).data, read(&masked).data, "the mask changed nothing");
    for (extra, needle) in [(&["--mask-keys1", "5,900"][..], "token 900 is out of range"), (&["--mask-keys2", "all"][..], "every key token of view 2"), (&["--mask-keys1", "3", "--attn-received"][..], "--attn-received")] {
        let o = run(extra, &tmp.path().join("bad.safetensors"));
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(needle) && !err.contains("panicked"), "{extra:?}: {err}");
    }
}
