//! The CPU backend's portable path — matrixmultiply GEMMs, banded im2col convolutions, unfused
//! attention — which machines without AVX-512 take, against the same fixtures as `parity.rs`.
//! It is forced with `D2VIZ_CPU_KERNELS=portable`; one test per file keeps the process to itself,
//! so the variable is set before any kernel is chosen.

mod common;

use common::{assert_close, fixture};
use d2viz::engine::{BackendChoice, Engine};
use d2viz::prediction::{SafetensorsFile, ViewInput};

#[test]
fn portable_kernels_reproduce_the_fixtures() {
    // SAFETY: the only test of this binary, run before any other thread reads the environment.
    unsafe { std::env::set_var("D2VIZ_CPU_KERNELS", "portable") };
    for (model, name) in [("model_T.pth", "fixture_T_P"), ("model_L.pth", "fixture_L_A")] {
        let engine = Engine::load(fixture(&format!("public/{model}")).to_str().expect("path"), BackendChoice::Cpu).expect("load");
        assert!(engine.description().contains("portable"), "{}", engine.description());
        let f = SafetensorsFile::open(&fixture(&format!("public/{name}.safetensors"))).expect("fixture");
        let (img1, img2) = (f.f32("view1.img").expect("img"), f.f32("view2.img").expect("img"));
        let pred = engine.run_inputs(ViewInput { img: img1 }, ViewInput { img: img2 }, &Default::default()).expect("run");
        // The fixture README's tolerances for the outputs.
        assert_close(&format!("{name} pred1.pts3d"), &pred.pts3d1.data, &f.f32("pred1.pts3d").expect("f").data, 9e-3, 1e-3);
        assert_close(&format!("{name} pred2.pts3d"), &pred.pts3d2.data, &f.f32("pred2.pts3d_in_other_view").expect("f").data, 9e-3, 1e-3);
        assert_close(&format!("{name} pred1.conf"), &pred.conf1.data, &f.f32("pred1.conf").expect("f").data, 3e-3, 1e-3);
        assert_close(&format!("{name} pred2.conf"), &pred.conf2.data, &f.f32("pred2.conf").expect("f").data, 3e-3, 1e-3);
    }
}
