//! Compare mode end to end with the bundled random-weight checkpoints, no display: the worker's
//! compare job, `snapshot --model-b` (with A = B every difference is exactly zero; with two
//! families they are not), `--pred-b`, `attn-stats`, and their errors.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use d2viz::app::controller::{Job, Outcome, Controller};
use d2viz::pair::ModelKey;
use d2viz::engine::BackendChoice;
use egui_kittest::kittest::Queryable;

fn repo(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(p)
}

const MODEL_T: &str = common::MODEL_T;
const MODEL_L: &str = common::MODEL_L;
const IMG1: &str = "tests/fixtures/public/images/land_640x480.png";
const IMG2: &str = "tests/fixtures/public/images/port_480x640.png";

fn d2viz(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_d2viz")).env_remove("DISPLAY").env_remove("WAYLAND_DISPLAY").args(args).output().unwrap()
}

fn ok(args: &[&str]) {
    let o = d2viz(args);
    assert!(o.status.success(), "{args:?}: {}", String::from_utf8_lossy(&o.stderr));
}

fn fails_with(args: &[&str], needle: &str) {
    let o = d2viz(args);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains(needle), "{args:?}: expected `{needle}` in: {err}");
    assert_eq!(err.trim().lines().last().map(|l| l.starts_with("error: ")), Some(true), "one error line: {err}");
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn json(p: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))).unwrap()
}

fn max_abs(v: &serde_json::Value) -> f64 {
    v["max_abs"].as_f64().unwrap_or_else(|| panic!("no max_abs in {v}"))
}

#[test]
fn the_same_checkpoint_as_a_and_b_differs_by_exactly_zero() {
    let tmp = tempfile::Builder::new().prefix("d2viz-compare-same-").tempdir().unwrap();
    let out = tmp.path().join("out");
    // The same weights as model_T in the hub layout: another file, another loader.
    let (t, hub) = (repo(MODEL_T), common::hub("public/hub_T"));
    let (a, b) = (repo(IMG1), repo(IMG2));
    ok(&["snapshot", "--model", s(&t), "--model-b", s(&hub), s(&a), s(&b), "--size", "224", "--backend", "cpu", "--query", "100,90", "--view", "compare,pair,figure", "--render-size", "480x300", "--figure-size", "400x160", "--out", s(&out)]);
    let j = json(&out.join("compare.json"));
    assert_eq!(j["depth_scale"].as_f64(), Some(1.0), "{j}");
    for key in ["depth_diff", "conf_diff", "dynamic_xor"] {
        for v in 0..2 {
            assert_eq!(max_abs(&j[key][v]), 0.0, "{key}[{v}]: {}", j[key][v]);
            assert!(j[key][v]["count"].as_u64().unwrap() > 100, "{key}[{v}] compared pixels: {}", j[key][v]);
        }
    }
    let q = &j["query"];
    assert_eq!(max_abs(&q["attention_diff"]), 0.0);
    assert_eq!(q["match_distance_px"].as_f64(), Some(0.0));
    assert_eq!(q["match_a"], q["match_b"]);
    // The similarity is the identity up to the SVD's rounding.
    let f = &j["fit_b_to_a"];
    assert!((f["scale"].as_f64().unwrap() - 1.0).abs() < 1e-6 && f["rotation_deg"].as_f64().unwrap() < 1e-4, "{f}");
    for (name, size) in [("compare.png", (480, 300)), ("compare_pair.png", (480, 300)), ("figure.png", (400, 160))] {
        let img = image::open(out.join(name)).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!((img.width(), img.height()), size, "{name}");
    }
    assert!(!out.join("pair.png").exists(), "with a model B the pair view is written as compare_pair.png");
}

#[test]
fn two_families_differ_and_b_runs_at_a_s_input_size() {
    let tmp = tempfile::Builder::new().prefix("d2viz-compare-two-").tempdir().unwrap();
    let out = tmp.path().join("out");
    let (t, l) = (repo(MODEL_T), repo(MODEL_L));
    let (a, b) = (repo(IMG1), repo(IMG2));
    ok(&["snapshot", "--model", s(&t), "--model-b", s(&l), s(&a), s(&b), "--size", "224", "--backend", "cpu", "--query", "60,150", "--view", "compare,3d", "--render-size", "480x300", "--out", s(&out)]);
    let j = json(&out.join("compare.json"));
    assert!(j["b"].as_str().unwrap().contains("224-linear") && j["a"].as_str().unwrap().contains("512-dpt"), "{j}");
    assert_eq!(j["size"], serde_json::json!([[224, 224], [224, 224]]));
    assert!(max_abs(&j["conf_diff"][0]) > 0.0 && max_abs(&j["query"]["attention_diff"]) > 0.0, "{j}");
    let distinct: std::collections::HashSet<[u8; 4]> = image::open(out.join("compare_3d.png")).unwrap().to_rgba8().pixels().map(|p| p.0).collect();
    assert!(distinct.len() > 100, "compare_3d.png looks blank");

    // B from a file: the same numbers as B run in-process (same inputs, same engine code).
    let pred_b = tmp.path().join("b.safetensors");
    ok(&["infer", "--model", s(&l), s(&a), s(&b), "--size", "224", "--backend", "cpu", "--attn-queries1", "all", "--out", s(&pred_b)]);
    let out2 = tmp.path().join("out2");
    ok(&["snapshot", "--model", s(&t), "--pred-b", s(&pred_b), s(&a), s(&b), "--size", "224", "--backend", "cpu", "--query", "60,150", "--view", "compare", "--single-order", "--render-size", "480x300", "--out", s(&out2)]);
    let j2 = json(&out2.join("compare.json"));
    assert_eq!(j2["conf_diff"], j["conf_diff"]);
    assert_eq!(j2["depth_scale"], j["depth_scale"]);
    assert_eq!(j2["query"]["attention_diff"], j["query"]["attention_diff"]);
    // A at 512 × 384 and B's file at 224 × 224: refused, both sizes named.
    fails_with(&["snapshot", "--model", s(&t), "--pred-b", s(&pred_b), s(&a), s(&b), "--backend", "cpu", "--view", "pair", "--out", s(&out2)], "224×224");
}

#[test]
fn compare_needs_a_model_b_and_attn_stats_needs_the_truth() {
    let (t, a, b) = (repo(MODEL_T), repo(IMG1), repo(IMG2));
    let tmp = tempfile::Builder::new().prefix("d2viz-compare-err-").tempdir().unwrap();
    let out = tmp.path().join("x");
    fails_with(&["snapshot", "--model", s(&t), s(&a), s(&b), "--view", "compare", "--out", s(&out)], "--model-b");
    fails_with(&["attn-stats", "--model", s(&t), s(&a), s(&b), "--size", "224", "--backend", "cpu", "--out", s(&out)], "--flow21");
    fails_with(&["snapshot", "--model", s(&t), "--model-b", "no/such/model.pth", s(&a), s(&b), "--out", s(&out)], "no/such/model.pth");
}

#[test]
fn attn_stats_on_a_synthetic_pair_from_its_ground_truth_or_a_flo() {
    let tmp = tempfile::Builder::new().prefix("d2viz-attn-stats-").tempdir().unwrap();
    let gt = repo("assets/synthetic/sphere_a/gt.safetensors");
    let (a, b) = (repo("assets/synthetic/sphere_a/image1.png"), repo("assets/synthetic/sphere_a/image2.png"));
    let t = repo(MODEL_T);
    let out = tmp.path().join("gt.json");
    ok(&["attn-stats", "--model", s(&t), s(&a), s(&b), "--size", "224", "--backend", "cpu", "--gt", s(&gt), "--queries", "40", "--out", s(&out)]);
    let j = json(&out);
    let dirs = j["directions"].as_array().unwrap();
    assert_eq!(dirs.iter().map(|d| d["direction"].as_str().unwrap()).collect::<Vec<_>>(), ["1to2", "2to1"]);
    for d in dirs {
        assert_eq!(d["queries"], 40);
        let (layers, heads) = (d["layers"].as_u64().unwrap() as usize, d["heads"].as_u64().unwrap() as usize);
        assert_eq!((layers, heads), (4, 4), "model_T: 4 decoder layers of 4 heads");
        let max_entropy = d["max_entropy"].as_f64().unwrap();
        let tokens = d["key_tokens"].as_f64().unwrap();
        assert!((max_entropy - tokens.ln()).abs() < 1e-5);
        for (table, hi) in [("hit_rate", 1.0), ("entropy", max_entropy + 1e-4)] {
            let rows = d[table].as_array().unwrap();
            assert_eq!(rows.len(), layers + 1, "{table}: one row per layer and the mean");
            for r in rows {
                let r = r.as_array().unwrap();
                assert_eq!(r.len(), heads + 1);
                assert!(r.iter().all(|v| (0.0..=hi).contains(&v.as_f64().unwrap())), "{table}: {r:?}");
            }
        }
        // Each hit rate is a count out of 40 queries.
        let hit = d["hit_rate"][0][0].as_f64().unwrap() * 40.0;
        assert!((hit - hit.round()).abs() < 1e-3, "{hit}");
    }
    // The same truth as a Sintel .flo (view-2 pixels → view 1): one direction, no occlusion
    // mask, so at least as many queries as with the ground truth's.
    let file = d2viz::dynamic::formats::read_gt(&gt).unwrap();
    let flo = tmp.path().join("flow21.flo");
    d2viz::dynamic::formats::write_flo(&flo, file.gt.flow21.as_ref().unwrap()).unwrap();
    let out2 = tmp.path().join("flo.json");
    ok(&["attn-stats", "--model", s(&t), s(&a), s(&b), "--size", "224", "--backend", "cpu", "--flow21", s(&flo), "--out", s(&out2)]);
    let j2 = json(&out2);
    let d2 = &j2["directions"][0];
    assert_eq!((d2["direction"].as_str(), j2["directions"].as_array().unwrap().len()), (Some("2to1"), 1));
    let all_gt = {
        let o = tmp.path().join("all.json");
        ok(&["attn-stats", "--model", s(&t), s(&a), s(&b), "--size", "224", "--backend", "cpu", "--gt", s(&gt), "--out", s(&o)]);
        json(&o)["directions"][1]["queries"].as_u64().unwrap()
    };
    assert!(d2["queries"].as_u64().unwrap() >= all_gt, "{} < {all_gt}", d2["queries"]);
}

/// Issue 20 item 4: an `infer` output with attention rows for queries in image 1 only reports
/// that direction and notes the other; with no usable direction at all, it is an error naming why.
#[test]
fn attn_stats_with_rows_for_one_direction_reports_it_and_notes_the_other() {
    let tmp = tempfile::Builder::new().prefix("d2viz-attn-stats-one-").tempdir().unwrap();
    let gt = repo("assets/synthetic/sphere_a/gt.safetensors");
    let (a, b) = (repo("assets/synthetic/sphere_a/image1.png"), repo("assets/synthetic/sphere_a/image2.png"));
    let t = repo(MODEL_T);
    let pred = tmp.path().join("rows12.safetensors");
    ok(&["infer", "--model", s(&t), s(&a), s(&b), "--size", "224", "--backend", "cpu", "--attn-queries1", "all", "--out", s(&pred)]);
    let out = tmp.path().join("one.json");
    let o = d2viz(&["attn-stats", "--pred", s(&pred), "--gt", s(&gt), "--out", s(&out)]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    let j = json(&out);
    let dirs: Vec<&str> = j["directions"].as_array().unwrap().iter().map(|d| d["direction"].as_str().unwrap()).collect();
    assert_eq!(dirs, ["1to2"], "{j}");
    assert!(j["directions"][0]["queries"].as_u64().unwrap() > 0);
    let notes = j["notes"].as_array().unwrap();
    assert!(notes.len() == 1 && notes[0].as_str().unwrap().starts_with("direction 2to1: no query in image 2"), "{j}");
    assert!(err.contains("note: direction 2to1"), "{err}");

    let none = tmp.path().join("no-rows.safetensors");
    ok(&["infer", "--model", s(&t), s(&a), s(&b), "--size", "224", "--backend", "cpu", "--out", s(&none)]);
    fails_with(&["attn-stats", "--pred", s(&none), "--gt", s(&gt), "--out", s(&tmp.path().join("none.json"))], "no direction has a usable query");
}

fn key(spec: &str, size: Option<usize>) -> ModelKey {
    ModelKey { spec: repo(spec).display().to_string(), backend: BackendChoice::Cpu, size }
}

#[test]
fn the_worker_runs_b_on_a_s_inputs_and_a_failed_b_keeps_a() {
    let w = Controller::spawn(|| {});
    let images = [repo(IMG1), repo(IMG2)];
    w.submit(Job::Compare { model: key(MODEL_T, Some(224)), model_b: key(MODEL_L, None), images: images.clone(), reverse_b: true });
    let Outcome::Scene(a, a_b) = w.recv().unwrap().outcome else { panic!("expected a scene") };
    let b = a_b.as_ref().expect("B ran").as_ref().expect("B succeeded");
    assert_eq!(b.scene.sizes, a.sizes, "B saw A's inputs");
    assert_eq!(b.scene.pred.view1.img.data, a.pred.view1.img.data);
    assert!(b.scene.reverse.is_some(), "B's reverse order for its analysis");
    assert_eq!(b.scene.info.family.as_deref(), Some("224-linear"));
    assert_eq!(w.engine_b().map(|e| e.family), Some("224-linear".to_string()));
    assert_eq!(w.network_runs(), 3);

    // B that does not load: A's result still comes, with B's error in it.
    w.submit(Job::Compare { model: key(MODEL_T, Some(224)), model_b: key("no/such.pth", None), images: images.clone(), reverse_b: false });
    let Outcome::Scene(a2, a2_b) = w.recv().unwrap().outcome else { panic!("expected A's scene") };
    let err = a2_b.as_ref().unwrap().as_ref().err().expect("B failed");
    assert!(err.contains("no/such.pth"), "{err}");
    assert_eq!(a2.pred.pts3d1.data, a.pred.pts3d1.data, "A is unchanged");
    assert!(w.engine_b().is_none());

    // B = A's checkpoint: A's engine serves (no second load); a plain run has no B.
    let loads = w.loads();
    w.submit(Job::Compare { model: key(MODEL_T, Some(224)), model_b: key(MODEL_T, None), images: images.clone(), reverse_b: false });
    let Outcome::Scene(_, a3_b) = w.recv().unwrap().outcome else { panic!("expected a scene") };
    assert!(a3_b.as_ref().unwrap().is_ok());
    assert_eq!(w.loads(), loads, "no load for B = A");
    w.submit(Job::Run { model: key(MODEL_T, Some(224)), images });
    let Outcome::Scene(_, a4_b) = w.recv().unwrap().outcome else { panic!("expected a scene") };
    assert!(a4_b.is_none());
}

/// The side panel and the compare view of a real session (worker thread and all).
struct App {
    state: d2viz::app::state::AppState,
    session: d2viz::app::session::Session,
}

#[test]
fn a_session_with_a_model_b_runs_both_analyses_both_and_tables_their_metrics() {
    let mut session = d2viz::app::session::Session::new(&Default::default(), None, || {});
    session.backend = BackendChoice::Cpu;
    session.size = Some(224);
    session.set_model(repo(MODEL_T).display().to_string());
    session.set_model_b(Some(repo(MODEL_L).display().to_string()));
    // The synthetic pair: its ground truth lies beside the images.
    session.set_images(repo("assets/synthetic/sphere_a/image1.png"), repo("assets/synthetic/sphere_a/image2.png"));
    let mut h = egui_kittest::Harness::builder().with_size(egui::vec2(1100.0, 1600.0)).with_pixels_per_point(1.0).build_ui_state(
        |ui, s: &mut App| {
            s.session.poll(&mut s.state);
            egui::Panel::left("side").default_size(440.0).show(ui, |ui| d2viz::app::side_panel::show(ui, &mut s.state, &mut s.session));
            egui::CentralPanel::default().show(ui, |ui| d2viz::app::tile::show_view(ui, &mut s.state, d2viz::app::view_compare::VIEW));
        },
        App { state: Default::default(), session },
    );
    let done = |a: &App| a.state.doc.dynamic().is_some() && a.state.b_dynamic().is_some() && a.state.metrics_table().is_some_and(|t| t.as_ref().is_ok_and(|t| t.rows.iter().all(Option::is_some)));
    for _ in 0..30 {
        if done(h.state()) {
            break;
        }
        h.state().session.ctl.wait_idle();
        let s = &mut h.state_mut().state;
        s.settle();
        s.refresh_compare_blocking(&[]);
        h.step();
    }
    let a = h.state();
    assert!(done(a), "{:?}", a.session.messages);
    assert!(!a.session.messages.has_errors(), "{:?}", a.session.messages);
    let b = a.state.model_b().unwrap();
    assert_eq!(b.scene.sizes, [(224, 224), (224, 224)]);
    assert!(a.state.b_dynamic().unwrap().result.both_orders, "B's reverse run came with it");
    assert_eq!(a.session.ctl.network_runs(), 4, "A, B, B swapped, A swapped");
    h.run_steps(2);
    h.get_by_label("B onto A");
    assert!(h.query_all_by_label_contains("224-linear").count() > 0, "the panel names B's engine");

    // Clearing B runs A alone: B and its engine are gone.
    h.state_mut().session.set_model_b(None);
    for _ in 0..10 {
        h.state().session.ctl.wait_idle();
        h.step();
        if h.state().state.model_b().is_none() && !h.state().session.ctl.pending() {
            break;
        }
    }
    let a = h.state();
    assert!(a.state.model_b().is_none() && a.state.doc.scene().is_some());
    assert!(a.session.ctl.engine_b().is_none() && a.session.engine_b.is_none());
}
