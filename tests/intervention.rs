//! Attention intervention in compare mode: model B = A's checkpoint with key tokens out of the
//! decoder's cross-attention. Which tokens a mask or a box picks (exact synthetic cases), and a
//! real session (worker thread, bundled random-weight checkpoint) whose masked B is the masked
//! run itself and, with nothing masked, A bit for bit.

mod common;

use std::sync::Arc;

use d2viz::app::session::Session;
use d2viz::app::state::AppState;
use d2viz::app::state::compare::{MaskBox, MaskSource};
use d2viz::compare::intervention::{describe, swapped, tokens_in_box, tokens_of_mask};
use d2viz::dynamic::map::Mask;
use d2viz::engine::{BackendChoice, Engine, RunOptions};
use d2viz::model::cross_attention::KeyMask;
use d2viz::tensor::HostTensor;

#[test]
fn a_mask_picks_the_tokens_at_least_half_set() {
    // 4×2 tokens of 4×4 pixels: token 0 full, token 1 exactly half, token 2 seven of sixteen,
    // token 6 one pixel.
    let mut m = Mask::filled(16, 8, false);
    let mut set = |x: usize, y: usize| m.data[y * 16 + x] = true;
    (0..16).for_each(|i| set(i % 4, i / 4));
    (0..8).for_each(|i| set(4 + i % 4, i / 4));
    (0..7).for_each(|i| set(8 + i % 4, i / 4));
    set(9, 6);
    assert_eq!(tokens_of_mask(&m, 4).unwrap(), [0, 1]);
    assert!(tokens_of_mask(&Mask::filled(16, 8, false), 4).unwrap().is_empty());
    let e = tokens_of_mask(&Mask::filled(10, 8, true), 4).unwrap_err().to_string();
    assert!(e.contains("10×8") && e.contains("4-pixel"), "{e}");
}

#[test]
fn a_box_picks_the_tokens_it_overlaps() {
    // 64×32 pixels, 16-pixel patches: 4 columns, 2 rows.
    let b = |min: [f32; 2], max: [f32; 2]| tokens_in_box(64, 32, 16, min, max);
    assert_eq!(b([0.0, 0.0], [0.0, 0.0]), [0], "one pixel: its token");
    assert_eq!(b([15.0, 3.0], [16.0, 3.0]), [0, 1], "pixels 15 and 16 straddle a patch edge");
    assert_eq!(b([16.0, 16.0], [47.0, 31.0]), [5, 6]);
    assert_eq!(b([47.0, 31.0], [16.0, 16.0]), [5, 6], "corners in either order");
    assert_eq!(b([-0.5, -0.5], [63.5, 31.5]), (0..8).collect::<Vec<_>>(), "the whole image");
    assert!(b([-9.0, 0.0], [-4.0, 5.0]).is_empty(), "left of the image");
    let m = KeyMask { masked: [vec![], vec![5, 6]] };
    assert_eq!(describe(&m), "2 tokens of image 2");
    assert_eq!(describe(&KeyMask::default()), "nothing");
    assert_eq!(swapped(&m).masked, [vec![5, 6], vec![]]);
}

const IMG1: &str = "tests/fixtures/public/images/land_640x480.png";
const IMG2: &str = "tests/fixtures/public/images/port_480x640.png";

fn settle(session: &mut Session, state: &mut AppState, done: impl Fn(&AppState) -> bool) {
    for _ in 0..20 {
        session.ctl.wait_idle();
        session.poll(state);
        if done(state) {
            return;
        }
    }
    panic!("not done: {:?}", session.messages);
}

fn data(t: &HostTensor) -> &[f32] {
    &t.data
}

#[test]
fn a_masked_model_b_is_the_masked_run_and_masking_nothing_gives_a_bit_for_bit() {
    let mut session = Session::new(&Default::default(), None, || {});
    session.backend = BackendChoice::Cpu;
    session.size = Some(224);
    let mut state = AppState::default();
    // A box needs no dynamic analysis: the runs are A and B alone.
    state.settings.dynamic = false;
    session.poll(&mut state);
    session.set_model(common::repo(common::MODEL_T).display().to_string());
    session.set_images(common::repo(IMG1), common::repo(IMG2));
    settle(&mut session, &mut state, |s| s.doc.scene().is_some());
    let a = state.doc.scene().unwrap().clone();
    assert!(state.model_b().is_none());

    // A box over image 2's tokens (1, 1) and (1, 2).
    state.settings.compare.mask_source = MaskSource::Box;
    state.compare.mask_box = Some(MaskBox { view: 1, min: [16.0, 16.0], max: [47.0, 31.0] });
    let (mask, what) = state.intervention_mask().unwrap();
    let cols = a.sizes[1].0 / 16;
    assert_eq!(mask.masked, [vec![], vec![cols + 1, cols + 2]]);
    session.run_intervention(&state, mask.clone(), what);
    settle(&mut session, &mut state, |s| s.intervention().is_some());
    assert!(!session.messages.has_errors(), "{:?}", session.messages);
    assert!(state.compare_active(), "the compare views show A and the masked B");
    let labels = d2viz::app::compare_mode::labels(&state);
    assert!(labels[1].contains("masked: box, 2 tokens of image 2"), "{labels:?}");
    let b = state.model_b().unwrap().clone();
    assert_eq!(state.intervention().unwrap().mask, mask);

    // B is exactly the masked run of A's checkpoint on A's inputs…
    let engine = Engine::load(common::repo(common::MODEL_T).to_str().unwrap(), BackendChoice::Cpu).unwrap();
    let direct = engine.run_inputs_masked(a.pred.view1.clone(), a.pred.view2.clone(), &RunOptions::default(), &mask).unwrap();
    for (name, got, want) in [("pts3d1", &b.scene.pred.pts3d1, &direct.pts3d1), ("pts3d2", &b.scene.pred.pts3d2, &direct.pts3d2), ("conf1", &b.scene.pred.conf1, &direct.conf1), ("conf2", &b.scene.pred.conf2, &direct.conf2)] {
        assert_eq!(data(got), data(want), "{name}: B is not the masked run");
    }
    // …and differs from A in both views (view 2's branch reads view 1's changed tokens from
    // the second decoder layer on), which the difference maps show.
    let moved = |x: &HostTensor, y: &HostTensor| x.data.iter().zip(&y.data).map(|(p, q)| (p - q).abs()).fold(0f32, f32::max);
    assert!(moved(&a.pred.pts3d1, &b.scene.pred.pts3d1) > 1e-3 && moved(&a.pred.pts3d2, &b.scene.pred.pts3d2) > 1e-3);
    let d = state.diff_maps().unwrap();
    assert!(d.depth_stats.iter().chain(&d.conf_stats).any(|s| s.max_abs > 0.0), "{:?} {:?}", d.depth_stats, d.conf_stats);

    // Nothing masked: B is A bit for bit.
    session.run_intervention(&state, KeyMask::default(), describe(&KeyMask::default()));
    settle(&mut session, &mut state, |s| s.intervention().is_some_and(|i| i.mask == KeyMask::default()));
    let b0 = state.model_b().unwrap().clone();
    assert!(!Arc::ptr_eq(&b0, &b));
    for (name, got, want) in [("pts3d1", &b0.scene.pred.pts3d1, &a.pred.pts3d1), ("pts3d2", &b0.scene.pred.pts3d2, &a.pred.pts3d2), ("conf1", &b0.scene.pred.conf1, &a.pred.conf1), ("conf2", &b0.scene.pred.conf2, &a.pred.conf2)] {
        assert_eq!(data(got), data(want), "{name}: masking nothing changed B");
    }
    let d0 = state.diff_maps().unwrap();
    assert!(d0.depth_stats.iter().chain(&d0.conf_stats).all(|s| s.max_abs == 0.0), "{:?} {:?}", d0.depth_stats, d0.conf_stats);

    // Dropping the masked B leaves A alone (it had no checkpoint B).
    state.clear_intervention();
    assert!(state.model_b().is_none() && !state.compare_active());
    assert_eq!(state.doc.scene().unwrap().id, a.id);
}

fn d2viz(args: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_d2viz")).env_remove("DISPLAY").env_remove("WAYLAND_DISPLAY").args(args).output().unwrap()
}

#[test]
fn snapshot_mask_box_compares_a_with_its_masked_run() {
    let tmp = tempfile::Builder::new().prefix("d2viz-mask-box-").tempdir().unwrap();
    let out = tmp.path().join("out");
    let (t, a, b) = (common::repo(common::MODEL_T), common::repo(IMG1), common::repo(IMG2));
    let s = |p: &std::path::Path| p.to_str().unwrap().to_string();
    let base = ["snapshot".to_string(), "--model".into(), s(&t), s(&a), s(&b), "--size".into(), "224".into(), "--backend".into(), "cpu".into(), "--single-order".into()];
    let run = |extra: &[&str]| {
        let mut args = base.to_vec();
        args.extend(extra.iter().map(|x| x.to_string()));
        d2viz(&args.iter().map(String::as_str).collect::<Vec<_>>())
    };
    let o = run(&["--mask-box", "2:16,16,47,31", "--view", "compare", "--render-size", "480x300", "--out", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let j: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("compare.json")).unwrap()).unwrap();
    assert!(j["b"].as_str().unwrap().contains("masked: box, 2 tokens of image 2"), "{j}");
    let moved = |k: &str| j[k].as_array().unwrap().iter().any(|d| d["max_abs"].as_f64().unwrap() > 0.0);
    assert!(moved("depth_diff") && moved("conf_diff"), "{j}");
    assert!(out.join("compare.png").is_file());
    for (arg, needle) in [("3:0,0,1,1", "the image is 1 or 2"), ("2:0,0,1", "four corners"), ("2,0,0,1,1", "V:X0,Y0,X1,Y1")] {
        let o = run(&["--mask-box", arg, "--view", "compare", "--out", out.to_str().unwrap()]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(needle), "--mask-box {arg}: {err}");
    }
    let o = d2viz(&["snapshot", "--gt", "assets/synthetic/sphere_a/gt.safetensors", "--mask-box", "2:0,0,1,1", "--out", out.to_str().unwrap()]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("--model"), "{}", String::from_utf8_lossy(&o.stderr));
}
