//! The network against the upstream PyTorch fixtures (`tests/fixtures/public`, see its README):
//! every tensor of `fixture_T_A`, `fixture_T_P` and `fixture_L_A` within the README's tolerances,
//! for both checkpoint formats and both backends.

mod common;

use common::{assert_close, attention_summary, fixture, stage_summary};
use d2viz::engine::{BackendChoice, Engine};
use d2viz::model::ForwardOptions;
use d2viz::prediction::{Direction, SafetensorsFile, ViewInput};
use d2viz::tensor::HostTensor;

/// Tolerances from the fixture README's table (`atol`, `rtol`).
fn tolerance(name: &str) -> (f32, f32) {
    let group = name.rsplit_once('.').map_or(name, |(g, _)| g);
    if name.starts_with("attn.") {
        return match name.rsplit('.').next().unwrap_or("") {
            "colsum" => (2e-4, 1e-4),
            "full" | "rowmax" => (9e-6, 1e-4),
            "headmean_colsum" => (3e-5, 1e-4),
            "rows" => (5e-6, 1e-4),
            other => panic!("no tolerance for attention tensor {other}"),
        };
    }
    if name.starts_with("dpt") {
        return if group.contains(".head.") { (6e-4, 1e-3) } else if group.contains("refinenet") { (4e-5, 1e-3) } else { (6e-5, 1e-3) };
    }
    if name.ends_with(".conf") {
        return (3e-3, 1e-3);
    }
    if name.contains("pts3d") {
        return (9e-3, 1e-3);
    }
    if name.contains(".dec.") {
        return (2e-4, 1e-4);
    }
    match name.rsplit('.').next().unwrap_or("") {
        "dec_embed" => (8e-5, 1e-4),
        "dec_norm" => (9e-5, 1e-4),
        "enc_out" | "patch_embed" => (2e-4, 1e-4),
        other => panic!("no tolerance for {name} ({other})"),
    }
}

/// Runs the fixture's preprocessed views through `engine` and checks every tensor the fixture holds.
fn check_fixture(engine: &Engine, fixture_name: &str, min_checked: usize) {
    let f = SafetensorsFile::open(&fixture(&format!("public/{fixture_name}.safetensors"))).expect("fixture");
    let img1 = f.f32("view1.img").expect("view1.img");
    let img2 = f.f32("view2.img").expect("view2.img");
    let opts = ForwardOptions { keep_attention: true, trace: true, ..Default::default() };
    let out = engine.forward(&img1, &img2, &opts).expect("forward");
    let trace: std::collections::HashMap<String, HostTensor> = out.trace.iter().cloned().collect();
    let att = out.attention.clone().expect("attention kept");
    let pred = engine.prediction(ViewInput { img: img1 }, ViewInput { img: img2 }, out).expect("postprocess");
    let mut checked = 0;
    for name in f.names() {
        let (ours, reference): (Vec<f32>, Vec<f32>) = if let Some(stage) = name.strip_suffix(".shape") {
            let Some(t) = trace.get(stage) else { panic!("{name}: stage {stage} not traced") };
            let want: Vec<i32> = f.i32(&name).expect("shape");
            assert_eq!(stage_summary(t).0, want, "{name}");
            checked += 1;
            continue;
        } else if let Some((stage, part)) = ["mean_hw", "crop_tl", "crop_br"].iter().find_map(|p| name.strip_suffix(&format!(".{p}")).map(|s| (s, *p))) {
            let Some(t) = trace.get(stage) else { panic!("{name}: stage {stage} not traced") };
            let (_, mean, tl, br) = stage_summary(t);
            (match part { "mean_hw" => mean, "crop_tl" => tl, _ => br }, f.f32(&name).expect("f32").data)
        } else if let Some(rest) = name.strip_prefix("attn.") {
            let (dir_tag, what) = rest.split_once('.').expect("attn name");
            let dir = if dir_tag == "1to2" { Direction::OneToTwo } else { Direction::TwoToOne };
            let nq = att.num_queries(dir);
            match what {
                "query_idx" => continue,
                "rows" => {
                    let q: Vec<usize> = f.i32(&format!("attn.{dir_tag}.query_idx")).expect("query_idx").into_iter().map(|v| v as usize).collect();
                    (att.rows(dir, &q).expect("rows").data, f.f32(&name).expect("rows").data)
                }
                "full" => {
                    let all: Vec<usize> = (0..nq).collect();
                    (att.rows(dir, &all).expect("rows").data, f.f32(&name).expect("full").data)
                }
                "colsum" | "rowmax" | "headmean_colsum" => (attention_summary(&att, dir, what), f.f32(&name).expect("summary").data),
                other => panic!("unknown attention tensor {other}"),
            }
        } else if name == "meta.encoder_batched" || name.ends_with(".pos") || name.ends_with(".true_shape") || name.ends_with(".img") {
            // Inputs and integer metadata: the inputs are the fixture's own; pos/true_shape are
            // checked by the preprocessing tests and by `grid_of`.
            continue;
        } else if let Some(t) = trace.get(&name) {
            (t.data.clone(), f.f32(&name).expect("f32").data)
        } else {
            let t = match name.as_str() {
                "pred1.pts3d" => &pred.pts3d1,
                "pred1.conf" => &pred.conf1,
                "pred2.pts3d_in_other_view" => &pred.pts3d2,
                "pred2.conf" => &pred.conf2,
                other => panic!("{fixture_name}: tensor {other} is not checked"),
            };
            assert_eq!(Some(t.shape.clone()), f.shape(&name), "{name} shape");
            (t.data.clone(), f.f32(&name).expect("f32").data)
        };
        let (atol, rtol) = tolerance(&name);
        assert_close(&format!("{fixture_name}/{name}"), &ours, &reference, atol, rtol);
        checked += 1;
    }
    eprintln!("{fixture_name}: {checked} tensors within tolerance");
    assert!(checked >= min_checked, "{fixture_name}: only {checked} tensors checked");
}

fn engine(model: &str, backend: BackendChoice) -> Engine {
    Engine::load(fixture(&format!("public/{model}")).to_str().expect("path"), backend).expect("load")
}

#[test]
fn cpu_pth_t() {
    let e = engine("model_T.pth", BackendChoice::Cpu);
    check_fixture(&e, "fixture_T_A", 164);
    check_fixture(&e, "fixture_T_P", 164);
}

#[test]
fn cpu_hub_t() {
    let e = engine("hub_T", BackendChoice::Cpu);
    check_fixture(&e, "fixture_T_A", 164);
    check_fixture(&e, "fixture_T_P", 164);
}

#[test]
fn cpu_pth_l() {
    check_fixture(&engine("model_L.pth", BackendChoice::Cpu), "fixture_L_A", 26);
}

#[test]
fn cpu_hub_l() {
    check_fixture(&engine("hub_L", BackendChoice::Cpu), "fixture_L_A", 26);
}

// The same fixtures through wgpu (lavapipe in CI: any adapter, software ones included).

#[test]
fn gpu_pth_t() {
    let e = engine("model_T.pth", BackendChoice::Gpu);
    check_fixture(&e, "fixture_T_A", 164);
    check_fixture(&e, "fixture_T_P", 164);
}

#[test]
fn gpu_hub_t() {
    let e = engine("hub_T", BackendChoice::Gpu);
    check_fixture(&e, "fixture_T_A", 164);
    check_fixture(&e, "fixture_T_P", 164);
}

#[test]
fn gpu_pth_l() {
    check_fixture(&engine("model_L.pth", BackendChoice::Gpu), "fixture_L_A", 26);
}

#[test]
fn gpu_hub_l() {
    check_fixture(&engine("hub_L", BackendChoice::Gpu), "fixture_L_A", 26);
}
