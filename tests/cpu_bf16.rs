//! The CPU backend's bf16 arithmetic (`--precision bf16`) on the upstream fixtures, against the
//! promise to users: each output's error against upstream's f32 run is at most the error of
//! upstream's own `torch.autocast('cpu', dtype=torch.bfloat16)` run against that f32 run
//! (`tests/fixtures/bf16/autocast_errors.json`, see its README) — bf16 in d2viz is never less
//! accurate than a PyTorch user's. Both bf16 arithmetics run: `vdpbf16ps` and the AMX tiles,
//! each on the instructions where the CPU has them, else as their exact emulation in portable
//! code (the same operand rounding and f32 accumulation order), so the bound is checked on
//! every machine.

mod common;

use common::fixture;
use d2viz::backend::cpu::{CpuOptions, GemmKernel, Precision};
use d2viz::engine::{BackendChoice, Engine};
use d2viz::model::ForwardOptions;
use d2viz::prediction::{SafetensorsFile, ViewInput};

/// `(relative L2, mean |Δ|)` of `ours` against `reference`.
fn errors(ours: &[f32], reference: &[f32]) -> (f64, f64) {
    assert_eq!(ours.len(), reference.len());
    let (mut d2, mut r2, mut abs) = (0f64, 0f64, 0f64);
    for (&a, &r) in ours.iter().zip(reference) {
        let d = a as f64 - r as f64;
        d2 += d * d;
        r2 += r as f64 * r as f64;
        abs += d.abs();
    }
    ((d2 / r2).sqrt(), abs / ours.len() as f64)
}

#[test]
fn bf16_outputs_are_no_further_from_upstream_f32_than_upstream_autocast() {
    let refs: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(fixture("bf16/autocast_errors.json")).expect("reference")).expect("json");
    let mut failures = Vec::new();
    // Both bf16 arithmetics: vdpbf16ps (hardware or emulated) and the AMX tiles (hardware or emulated).
    for (model, name, amx) in [(common::MODEL_T, "fixture_T_A", false), (common::MODEL_T, "fixture_T_P", false), (common::MODEL_L, "fixture_L_A", false), (common::MODEL_T, "fixture_T_A", true), (common::MODEL_T, "fixture_T_P", true), (common::MODEL_L, "fixture_L_A", true)] {
        let opts = CpuOptions { precision: Precision::Bf16, emulate_bf16: true, emulate_amx: amx, ..Default::default() };
        let engine = Engine::load_with(common::repo(model).to_str().expect("path"), BackendChoice::Cpu, &opts).expect("load");
        assert!(engine.description().contains(if amx { "bf16 amx" } else { "bf16" }), "{}", engine.description());
        let name_amx = format!("{name}{}", if amx { " (AMX)" } else { "" });
        // The packed fixture's values are within 1/32 of the f32 tolerance of upstream's: ~100×
        // below the bf16 errors measured here.
        let f = SafetensorsFile::open(&common::unpacked(&format!("public/{name}"))).expect("fixture");
        let (img1, img2) = (f.f32("view1.img").expect("img"), f.f32("view2.img").expect("img"));
        let out = engine.forward(&img1, &img2, &ForwardOptions { trace: true, ..Default::default() }).expect("forward");
        let trace: std::collections::HashMap<String, Vec<f32>> = out.trace.iter().map(|(n, t)| (n.clone(), t.data.clone())).collect();
        let pred = engine.prediction(ViewInput { img: img1 }, ViewInput { img: img2 }, out).expect("postprocess");
        let expected = refs["fixtures"][name].as_object().expect("fixture entry");
        assert_eq!(expected.len(), 8, "{name}: reference tensors");
        for (key, torch) in expected {
            let ours: &[f32] = match key.as_str() {
                "pred1.pts3d" => &pred.pts3d1.data,
                "pred2.pts3d_in_other_view" => &pred.pts3d2.data,
                "pred1.conf" => &pred.conf1.data,
                "pred2.conf" => &pred.conf2.data,
                stage => trace.get(stage).unwrap_or_else(|| panic!("{name}: {stage} not traced")),
            };
            let (rel, mean) = errors(ours, &f.f32(key).expect("fixture tensor").data);
            let (t_rel, t_mean) = (torch["rel_l2"].as_f64().expect("rel_l2"), torch["mean_abs"].as_f64().expect("mean_abs"));
            eprintln!("{name_amx} {key}: rel_l2 {rel:.2e} (autocast {t_rel:.2e}, ratio {:.2}), mean_abs {mean:.2e} (autocast {t_mean:.2e}, ratio {:.2})", rel / t_rel, mean / t_mean);
            // Measured 0.45–0.88× autocast's error on these outputs and tensors (2026-12-21), with
            // the heads' output convolutions in f32; in bf16 they had reached 1.29×.
            if rel > t_rel || mean > t_mean {
                failures.push(format!("{name_amx} {key}: bf16 error rel_l2 {rel:.3e} / mean_abs {mean:.3e} exceeds upstream autocast's {t_rel:.3e} / {t_mean:.3e}"));
            }
            // bf16 rounding must show: an f32 run has errors ~1e-6 (relative), ~1000× below these.
            if rel < 0.02 * t_rel {
                failures.push(format!("{name_amx} {key}: error {rel:.3e} is too small for bf16 operands — did the run stay in f32?"));
            }
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

#[test]
fn bf16_without_the_instructions_says_so_and_runs_f32() {
    let opts = CpuOptions { precision: Precision::Bf16, ..Default::default() };
    let engine = Engine::load_with(common::repo(common::MODEL_L).to_str().expect("path"), BackendChoice::Cpu, &opts).expect("load");
    let note = engine.warnings.iter().find(|w| w.contains("--precision bf16"));
    if GemmKernel::Bf16Avx512.available() {
        assert!(engine.description().contains("bf16") && note.is_none(), "{} {note:?}", engine.description());
    } else {
        assert!(engine.description().contains("f32"), "{}", engine.description());
        let note = note.expect("a note that bf16 is not available");
        assert!(note.contains("AVX512_BF16") && note.contains("f32"), "{note}");
    }
}
