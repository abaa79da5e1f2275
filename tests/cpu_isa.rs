//! Every accelerated kernel path this CPU runs (AVX2+FMA, AVX-512), each forced through
//! `CpuOptions::isa`, against the upstream fixtures: the outputs and every token-stage trace
//! within the fixture README's tolerances. (`parity.rs` runs the best path on all tensors,
//! `cpu_portable.rs` the portable one through `D2VIZ_CPU_KERNELS`.)

mod common;

use common::assert_close_packed;
use d2viz::backend::cpu::{CpuOptions, Isa};
use d2viz::engine::{BackendChoice, Engine};
use d2viz::model::ForwardOptions;
use d2viz::prediction::{SafetensorsFile, ViewInput};

/// README tolerances `(atol, rtol)` of the tensors checked here.
fn tolerance(name: &str) -> Option<(f32, f32)> {
    Some(match name.rsplit('.').next()? {
        "pts3d" | "pts3d_in_other_view" => (9e-3, 1e-3),
        "conf" => (3e-3, 1e-3),
        "enc_out" | "patch_embed" => (2e-4, 1e-4),
        "dec_embed" => (8e-5, 1e-4),
        "dec_norm" => (9e-5, 1e-4),
        _ if name.contains(".dec.") => (2e-4, 1e-4),
        _ => return None,
    })
}

#[test]
fn every_accelerated_isa_reproduces_the_fixtures() {
    let isas: Vec<Isa> = [Isa::Avx2, Isa::Avx512].into_iter().filter(|i| i.available()).collect();
    // The build machines (x86_64 with AVX2) always have at least one; elsewhere only the
    // portable path exists and `cpu_portable.rs` covers it.
    assert!(!isas.is_empty() || !cfg!(target_arch = "x86_64") || !std::arch::is_x86_feature_detected!("avx2"));
    for isa in isas {
        for (model, name) in [(common::MODEL_T, "fixture_T_P"), (common::MODEL_L, "fixture_L_A")] {
            let opts = CpuOptions { isa: Some(isa), ..Default::default() };
            let engine = Engine::load_with(common::repo(model).to_str().expect("path"), BackendChoice::Cpu, &opts).expect("load");
            assert!(engine.description().contains(isa.name()), "{}", engine.description());
            let f = SafetensorsFile::open(&common::unpacked(&format!("public/{name}"))).expect("fixture");
            let (img1, img2) = (f.f32("view1.img").expect("img"), f.f32("view2.img").expect("img"));
            let out = engine.forward(&img1, &img2, &ForwardOptions { trace: true, ..Default::default() }).expect("forward");
            let mut checked = 0;
            for (stage, t) in &out.trace {
                if let (Some((atol, rtol)), Ok(want)) = (tolerance(stage), f.f32(stage)) {
                    assert_close_packed(&format!("{} {name} {stage}", isa.name()), &t.data, &want.data, atol, rtol);
                    checked += 1;
                }
            }
            let pred = engine.prediction(ViewInput { img: img1 }, ViewInput { img: img2 }, out).expect("postprocess");
            for (key, ours) in [("pred1.pts3d", &pred.pts3d1), ("pred2.pts3d_in_other_view", &pred.pts3d2), ("pred1.conf", &pred.conf1), ("pred2.conf", &pred.conf2)] {
                let (atol, rtol) = tolerance(key).expect("tolerance");
                assert_close_packed(&format!("{} {name} {key}", isa.name()), &ours.data, &f.f32(key).expect("f").data, atol, rtol);
                checked += 1;
            }
            // patch_embed, enc_out, dec_embed, dec.k, dec_norm of both views, and the 4 outputs.
            assert!(checked >= 14, "{} {name}: only {checked} tensors checked", isa.name());
        }
    }
}
