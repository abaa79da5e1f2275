//! The network on the `extra` fixtures (`tests/fixtures/extra`, see its README): configurations
//! and inputs the engine was not written against — different widths, depths, head dims, views with
//! different token counts, odd grids, upscaled inputs, the 512 linear head, a checkpoint without
//! `dec_blocks2`. Large tensors are stored subsampled there (`.stride5` tokens, `.stride7` pixels,
//! `mean_h`/`mean_w` over every pixel); the inputs are the exact upstream crops in `images/pre/`.

mod common;

use std::collections::HashMap;

use common::{assert_close, attention_summary, fixture, stage_summary};
use d2viz::engine::{BackendChoice, Engine};
use d2viz::model::ForwardOptions;
use d2viz::prediction::{Direction, SafetensorsFile, ViewInput};
use d2viz::preprocess::normalize_u8;
use d2viz::tensor::HostTensor;

/// `(atol, rtol)`: the extra README's table, which keeps the public rtol values.
fn tolerance(name: &str) -> (f32, f32) {
    let last = name.rsplit('.').next().unwrap_or("");
    if name.starts_with("attn.") {
        return match last {
            "colsum" => (1e-4, 1e-4),
            "headmean_colsum" => (6e-5, 1e-4),
            "rowmax" => (6e-6, 1e-4),
            "rows" => (3e-6, 1e-4),
            other => panic!("no tolerance for attention tensor {other}"),
        };
    }
    if name.starts_with("dpt") {
        return if name.contains(".head.") {
            (4e-4, 1e-3)
        } else if name.contains(".act_postprocess.") {
            (6e-5, 1e-3)
        } else {
            (3e-5, 1e-3)
        };
    }
    if name.contains(".conf") {
        return match last {
            "mean_h" => (2e-2, 1e-3),
            "mean_w" => (1e-3, 1e-3),
            _ => (3e-2, 1e-3),
        };
    }
    if name.contains("pts3d") {
        return match last {
            "mean_h" => (3e-3, 1e-3),
            "mean_w" => (2e-2, 1e-3),
            _ => (4e-2, 1e-3),
        };
    }
    if name.contains(".dec.") {
        return (1e-4, 1e-4);
    }
    let token_name = name.trim_end_matches(".stride5");
    match token_name.rsplit('.').next().unwrap_or("") {
        "dec_embed" | "enc_out" => (7e-5, 1e-4),
        "dec_norm" => (4e-5, 1e-4),
        "patch_embed" => (6e-5, 1e-4),
        other => panic!("no tolerance for {name} ({other})"),
    }
}

/// `viewN.img` from the exact upstream crop stored as PNG.
fn view_from_png(rel: &str) -> ViewInput {
    let img = image::open(fixture(&format!("extra/{rel}"))).expect("crop png").to_rgb8();
    let (w, h) = (img.width() as usize, img.height() as usize);
    let mut data = vec![0f32; 3 * h * w];
    for (i, px) in img.pixels().enumerate() {
        for c in 0..3 {
            data[c * h * w + i] = normalize_u8(px.0[c]);
        }
    }
    ViewInput { img: HostTensor { shape: vec![1, 3, h, w], data } }
}

/// Every `stride`-th token `[1, ceil(N/s), C]` of a `[1, N, C]` tensor.
fn token_stride(t: &HostTensor, s: usize) -> Vec<f32> {
    let c = t.shape[2];
    t.data.chunks(c).step_by(s).flatten().copied().collect()
}

/// `[1, H, W(, 3)]` → pixels (s·i, s·j).
fn pixel_stride(t: &HostTensor, s: usize) -> Vec<f32> {
    let (h, w) = (t.shape[1], t.shape[2]);
    let ch = t.shape.get(3).copied().unwrap_or(1);
    let mut out = Vec::new();
    for y in (0..h).step_by(s) {
        for x in (0..w).step_by(s) {
            out.extend_from_slice(&t.data[(y * w + x) * ch..(y * w + x + 1) * ch]);
        }
    }
    out
}

/// Mean over W (`[1, H(, 3)]`) or over H (`[1, W(, 3)]`), in f64 like the fixture's torch mean.
fn pixel_mean(t: &HostTensor, over_w: bool) -> Vec<f32> {
    let (h, w) = (t.shape[1], t.shape[2]);
    let ch = t.shape.get(3).copied().unwrap_or(1);
    let (outer, inner) = if over_w { (h, w) } else { (w, h) };
    let mut out = Vec::with_capacity(outer * ch);
    for o in 0..outer {
        for c in 0..ch {
            let sum: f64 = (0..inner)
                .map(|i| {
                    let (y, x) = if over_w { (o, i) } else { (i, o) };
                    t.data[(y * w + x) * ch + c] as f64
                })
                .sum();
            out.push((sum / inner as f64) as f32);
        }
    }
    out
}

fn check_case(engine: &Engine, case: &str) {
    let f = SafetensorsFile::open(&fixture(&format!("extra/fixture_{case}.safetensors"))).expect("fixture");
    let v1 = view_from_png(&format!("images/pre/{case}.view1.png"));
    let v2 = view_from_png(&format!("images/pre/{case}.view2.png"));
    for (tag, v) in [("view1", &v1), ("view2", &v2)] {
        let ts = f.i32(&format!("{tag}.true_shape")).expect("true_shape");
        assert_eq!(ts, [v.height() as i32, v.width() as i32], "{case}: {tag} crop size");
    }
    let token_stride_s = f.i32_opt("meta.token_stride").expect("meta").map_or(1, |v| v[0] as usize);
    let pred_stride = f.i32("meta.pred_stride").expect("meta.pred_stride")[0] as usize;
    let opts = ForwardOptions { keep_attention: true, trace: true, ..Default::default() };
    let out = engine.forward(&v1.img, &v2.img, &opts).expect("forward");
    let trace: HashMap<String, HostTensor> = out.trace.iter().cloned().collect();
    let att = out.attention.clone().expect("attention kept");
    let pred = engine.prediction(v1, v2, out).expect("postprocess");
    let pred_tensor = |name: &str| -> &HostTensor {
        match name {
            "pred1.pts3d" => &pred.pts3d1,
            "pred1.conf" => &pred.conf1,
            "pred2.pts3d_in_other_view" => &pred.pts3d2,
            "pred2.conf" => &pred.conf2,
            other => panic!("{case}: unknown prediction {other}"),
        }
    };
    let mut checked = 0;
    for name in f.names() {
        if name.starts_with("meta.") || name.ends_with(".pos") || name.ends_with(".true_shape") || name.ends_with(".query_idx") {
            continue; // integer metadata; crops checked above, positions by `grid_of`
        }
        let reference = || f.f32(&name).expect("f32").data;
        let ours: Vec<f32> = if let Some(stage) = name.strip_suffix(".shape") {
            let t = trace.get(stage).unwrap_or_else(|| panic!("{case}: stage {stage} not traced"));
            assert_eq!(stage_summary(t).0, f.i32(&name).expect("shape"), "{case}/{name}");
            checked += 1;
            continue;
        } else if let Some((stage, part)) = ["mean_hw", "crop_tl", "crop_br"].iter().find_map(|p| name.strip_suffix(&format!(".{p}")).map(|s| (s, *p))) {
            let t = trace.get(stage).unwrap_or_else(|| panic!("{case}: stage {stage} not traced"));
            let (_, mean, tl, br) = stage_summary(t);
            match part {
                "mean_hw" => mean,
                "crop_tl" => tl,
                _ => br,
            }
        } else if let Some(rest) = name.strip_prefix("attn.") {
            let (dir_tag, what) = rest.split_once('.').expect("attn name");
            let dir = if dir_tag == "1to2" { Direction::OneToTwo } else { Direction::TwoToOne };
            if what == "rows" {
                let q: Vec<usize> = f.i32(&format!("attn.{dir_tag}.query_idx")).expect("query_idx").into_iter().map(|v| v as usize).collect();
                att.rows(dir, &q).expect("rows").data
            } else {
                attention_summary(&att, dir, what)
            }
        } else if name.starts_with("pred") {
            let (base, how) = name.rsplit_once('.').expect("pred name");
            let t = pred_tensor(base);
            match how {
                "mean_w" => pixel_mean(t, true),
                "mean_h" => pixel_mean(t, false),
                s if s == format!("stride{pred_stride}") => pixel_stride(t, pred_stride),
                other => panic!("{case}: unknown prediction summary {other}"),
            }
        } else {
            let base = name.trim_end_matches(&format!(".stride{token_stride_s}"));
            let t = trace.get(base).unwrap_or_else(|| panic!("{case}: {base} not traced"));
            token_stride(t, token_stride_s)
        };
        let (atol, rtol) = tolerance(&name);
        assert_close(&format!("{case}/{name}"), &ours, &reference(), atol, rtol);
        checked += 1;
    }
    eprintln!("{case}: {checked} tensors within tolerance");
    assert!(checked >= 30, "{case}: only {checked} tensors checked");
}

fn engine(model: &str, backend: BackendChoice) -> Engine {
    Engine::load(fixture(&format!("extra/{model}")).to_str().expect("path"), backend).expect("load")
}

#[test]
fn cpu_mixed_token_counts_and_odd_grid() {
    check_case(&engine("model_mixodd.pth", BackendChoice::Cpu), "mixodd");
}

#[test]
fn cpu_upscaled_inputs_pth_and_hub() {
    check_case(&engine("model_upscale.pth", BackendChoice::Cpu), "upscale");
    check_case(&engine("hub_upscale", BackendChoice::Cpu), "upscale");
}

#[test]
fn cpu_linear_512_head() {
    check_case(&engine("model_lin512.pth", BackendChoice::Cpu), "lin512");
}

#[test]
fn cpu_224_exif_and_spaced_ctor() {
    check_case(&engine("model_exif224.pth", BackendChoice::Cpu), "exif224");
}

#[test]
fn cpu_checkpoint_without_dec_blocks2() {
    let e = engine("model_nodec2.pth", BackendChoice::Cpu);
    assert!(e.warnings.iter().any(|w| w.contains("dec_blocks2")), "warnings: {:?}", e.warnings);
    check_case(&e, "nodec2");
}

#[test]
fn gpu_every_extra_case() {
    for (model, case) in [
        ("model_mixodd.pth", "mixodd"),
        ("model_upscale.pth", "upscale"),
        ("hub_upscale", "upscale"),
        ("model_lin512.pth", "lin512"),
        ("model_exif224.pth", "exif224"),
        ("model_nodec2.pth", "nodec2"),
    ] {
        check_case(&engine(model, BackendChoice::Gpu), case);
    }
}
