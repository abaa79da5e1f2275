//! Golden snapshots of every view (egui_kittest on wgpu; lavapipe in CI), on a small landscape
//! + portrait pair with a pinned query. Tolerances are in `kittest.toml`.

mod app_common;

use d2viz::app::headless::{Canvas, harness};
use d2viz::pair::query::{HeadSel, LayerSel};
use d2viz::app::state::{AppState, Overlay, Settings};
use d2viz::app::view::ViewKind;
use d2viz::render::points::ColorMode;

const SIZE: [u32; 2] = [480, 300];

fn state() -> AppState {
    let mut s = AppState::with_scene(app_common::small_scene(), Settings::default());
    s.pin(0, 100, 60);
    s.refresh_matches_blocking();
    s
}

fn snap(mut st: AppState, view: ViewKind, name: &str) {
    st.refresh_matches_blocking();
    let mut h = harness(Canvas { state: st, view }, SIZE);
    h.run_steps(2);
    h.snapshot(name);
}

#[test]
fn view_3d_rgb() {
    snap(state(), d2viz::app::view_3d::VIEW, "view_3d_rgb");
}

#[test]
fn view_3d_depth_turbo_with_legend() {
    let mut s = state();
    s.settings.color_mode = ColorMode::Depth;
    s.settings.point_size = 2.5;
    s.camera.yaw = 0.5;
    snap(s, d2viz::app::view_3d::VIEW, "view_3d_depth");
}

#[test]
fn view_pair_with_query_and_confidence_overlay() {
    let mut s = state();
    s.settings.overlay = Overlay::Confidence;
    s.settings.overlay_opacity = 0.4;
    snap(s, d2viz::app::view_pair::VIEW, "view_pair");
}

#[test]
fn view_attention_layer_and_head() {
    let mut s = state();
    s.settings.layer = LayerSel::Layer(1);
    s.settings.head = HeadSel::Head(0);
    s.update_query();
    snap(s, d2viz::app::view_attention::VIEW, "view_attention");
}

/// The received view draws each image's map (the library's, for the selected layer and head) at
/// that image's tokens, clear of the colour bars: at full opacity the most receiving token of
/// each image is the colour map's hot end and the least receiving one is not. A map drawn over the wrong image (their token
/// grids are 12×16 and 16×12) or transposed would put other values there.
#[test]
fn view_received_draws_each_map_at_its_tokens() {
    let mut s = state();
    s.settings.layer = LayerSel::Layer(1);
    s.settings.head = HeadSel::Head(1);
    s.settings.attention_opacity = 1.0;
    s.attention_maps_blocking(true, false);
    let cmap = s.settings.colormap;
    let scene = s.doc.scene().unwrap().clone();
    let att = scene.pred.attention.as_ref().unwrap();
    let mut h = harness(Canvas { state: s, view: d2viz::app::view_received::VIEW }, SIZE);
    h.run_steps(2);
    let img = h.render().unwrap();
    let rect = egui::Rect::from_min_max(egui::pos2(8.0, 8.0), egui::pos2(SIZE[0] as f32 - 8.0, SIZE[1] as f32 - 8.0));
    let (_, imgs) = d2viz::app::view_received::layout(rect, scene.sizes);
    let p = app_common::PATCH;
    let hot = cmap.map(1.0);
    // Within 12 of each channel: the sample point is within half a screen pixel of the texel's
    // centre (tokens are ~17 px), so at most ~3% of a neighbour's colour blends in.
    let near = |a: [u8; 4], b: [u8; 3], tol: i32| (0..3).all(|k| (a[k] as i32 - b[k] as i32).abs() <= tol);
    for (v, dir) in [(1, d2viz::prediction::Direction::OneToTwo), (0, d2viz::prediction::Direction::TwoToOne)] {
        let map = d2viz::compare::received::mean_map(&d2viz::compare::received::received(att, dir, None).unwrap(), Some(1), Some(1)).unwrap();
        let (rows, cols) = scene.grid(v);
        assert_eq!(map.len(), rows * cols);
        let screen = |t: usize| d2viz::app::widgets::screen_of(imgs[v], scene.sizes[v], [((t % cols) * p + p / 2) as f32, ((t / cols) * p + p / 2) as f32]);
        let top = (0..map.len()).max_by(|&a, &b| map[a].total_cmp(&map[b])).unwrap();
        let low = (0..map.len()).min_by(|&a, &b| map[a].total_cmp(&map[b])).unwrap();
        assert!(map[low] < 0.1 * map[top], "image {}: the map has contrast ({} vs {})", v + 1, map[low], map[top]);
        let px = |t: usize| { let q = screen(t); img.get_pixel(q.x as u32, q.y as u32).0 };
        assert!(near(px(top), hot, 12), "image {}: token {top} (the map's maximum) is {:?}, not the hot end {hot:?}", v + 1, px(top));
        assert!(!near(px(low), hot, 60), "image {}: token {low} (the least receiving) is hot too: {:?}", v + 1, px(low));
    }
}

#[test]
fn view_maps() {
    snap(state(), d2viz::app::view_maps::VIEW, "view_maps");
}

#[test]
fn view_correspondences() {
    let mut s = state();
    s.settings.match_count = 12;
    s.settings.match_source = d2viz::app::state::MatchSource::Both;
    snap(s, d2viz::app::view_correspondences::VIEW, "view_correspondences");
}

/// The dynamic and flow views are wider than the others: six and four tiles per row.
const DYNAMIC_SIZE: [u32; 2] = [720, 400];

fn snap_sized(st: AppState, view: ViewKind, name: &str, size: [u32; 2]) {
    let mut h = harness(Canvas { state: st, view }, size);
    h.run_steps(2);
    h.snapshot(name);
}

#[test]
fn view_dynamic_masks_with_ground_truth() {
    let mut s = app_common::synthetic_state(Settings::default());
    s.pin(1, 60, 110);
    snap_sized(s, d2viz::app::view_dynamic::VIEW, "view_dynamic", DYNAMIC_SIZE);
}

#[test]
fn view_flow_wheel_and_arrows() {
    snap_sized(app_common::synthetic_state(Settings::default()), d2viz::app::view_flow::VIEW, "view_flow", DYNAMIC_SIZE);
}

#[test]
fn view_3d_dynamic_mask_and_frusta() {
    let mut s = app_common::synthetic_state(Settings { color_mode: ColorMode::Mask, ..Settings::default() });
    let bounds = s.doc.scene().unwrap().bounds;
    s.camera = d2viz::render::camera::OrbitCamera::looking_at(bounds, 35.0, 20.0, 2.4);
    snap_sized(s, d2viz::app::view_3d::VIEW, "view_3d_dynamic", SIZE);
}

#[test]
fn view_pair_with_dynamic_mask_overlay() {
    let mut s = app_common::synthetic_state(Settings { overlay: Overlay::Dynamic(d2viz::dynamic::pair_analysis::MaskKind::Dynamic), overlay_opacity: 0.5, ..Settings::default() });
    s.pin(0, 90, 100);
    snap_sized(s, d2viz::app::view_pair::VIEW, "view_pair_dynamic", SIZE);
}

/// A checkpoint with a dynamic-mask head: its σ(logit) gets a column beside the derived masks
/// (orange where the head says dynamic), and the 3D "dynamic mask" mode shows the head, not the
/// derived mask. The head's logits here are made up: +4 on the true moving sphere, −4 elsewhere.
#[test]
fn a_dynamic_head_is_shown_beside_the_derived_mask() {
    use d2viz::app::widgets::HEAD_COLOR;
    use d2viz::dynamic::pair_analysis::{DynamicResult, MaskKind, ground_truth_predictions};
    use d2viz::app::view_dynamic::{Column, columns, layout};
    let gt_path = app_common::synthetic_gt_path();
    let (mut fwd, rev, file) = ground_truth_predictions(&gt_path).unwrap();
    let logits = |m: &d2viz::dynamic::map::Mask| {
        d2viz::tensor::HostTensor::new(vec![1, m.height, m.width], m.data.iter().map(|&b| if b { 4.0 } else { -4.0 }).collect()).unwrap()
    };
    let (dyn1, dyn2) = (file.dyn1.clone().unwrap(), file.dyn2.clone().unwrap());
    fwd.dyn_logit1 = Some(logits(&dyn1));
    fwd.dyn_logit2 = Some(logits(&dyn2));
    let scene = d2viz::pair::PairModel::new(fwd, Default::default(), app_common::PATCH).unwrap();
    let result = DynamicResult::compute(&scene, Some(&rev), Some((gt_path.as_path(), &file)), &Default::default()).unwrap();
    let mut st = AppState { settings: Settings { color_mode: ColorMode::Mask, ..Settings::default() }, ..Default::default() };
    st.set_scene(std::sync::Arc::new(scene));
    assert!(st.set_dynamic(std::sync::Arc::new(result)));

    let cloud = st.cloud_3d().unwrap();
    assert!(std::sync::Arc::ptr_eq(&cloud, &st.doc.scene().unwrap().cloud), "the 3D view colours by the head");
    let cols = columns(st.doc.dynamic().unwrap());
    let head = cols.iter().position(|&c| c == Column::Mask(MaskKind::HeadProb)).expect("a head column");
    assert_eq!(head, 4, "right after the derived dynamic, occlusion and unmatched masks");

    let mut h = harness(Canvas { state: st, view: d2viz::app::view_dynamic::VIEW }, DYNAMIC_SIZE);
    h.run_steps(2);
    let png = h.render().unwrap();
    let rect = egui::Rect::from_min_max(egui::pos2(8.0, 8.0), egui::pos2(DYNAMIC_SIZE[0] as f32 - 8.0, DYNAMIC_SIZE[1] as f32 - 8.0));
    let cells = layout(rect, [(256, 192); 2], cols.len());
    for (v, truth) in [(0, &dyn1), (1, &dyn2)] {
        let img = cells[head][v].img.shrink(1.0);
        let (mut agree, mut total) = (0, 0);
        for y in img.min.y.ceil() as u32..img.max.y as u32 {
            for x in img.min.x.ceil() as u32..img.max.x as u32 {
                let p = egui::pos2(x as f32 + 0.5, y as f32 + 0.5);
                let Some((ix, iy)) = d2viz::app::widgets::pixel_at(cells[head][v].img, (256, 192), p) else { continue };
                let c = png.get_pixel(x, y).0;
                // σ(±4) = 0.982 / 0.018: within 10 levels of the head colour or of the background.
                let orange = (0..3).all(|k| (c[k] as i32 - [HEAD_COLOR.r(), HEAD_COLOR.g(), HEAD_COLOR.b()][k] as i32).abs() <= 10);
                agree += (orange == *truth.get(ix, iy)) as usize;
                total += 1;
            }
        }
        assert!(agree as f64 > 0.99 * total as f64, "view {}: head tile agrees with the logits on {agree} of {total} pixels", v + 1);
    }
}

/// Issue 10's design: views register in one table. Every `src/app/view_*.rs` exports its
/// `VIEW` entry and is in `d2viz::app::views::ALL` once; names (the `--view` and file names) are unique
/// and persist by name, as older settings stored them too.
#[test]
fn every_view_file_is_one_entry_of_the_table() {
    use d2viz::app::session::Persisted;
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("src/app");
    let mut files: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .filter_map(|e| e.ok()?.file_name().into_string().ok())
        .filter(|n| n.starts_with("view_") && n.ends_with(".rs"))
        .collect();
    files.sort();
    for f in &files {
        let src = std::fs::read_to_string(dir.join(f)).unwrap();
        assert!(src.contains("pub const VIEW: super::view::ViewKind"), "{f} has no table entry");
    }
    assert_eq!(d2viz::app::views::ALL.len(), files.len(), "one entry per view file: {files:?}");
    let mut names: Vec<&str> = d2viz::app::views::ALL.iter().map(|v| v.name()).collect();
    names.sort();
    names.dedup();
    assert_eq!(names.len(), d2viz::app::views::ALL.len());
    for &v in d2viz::app::views::ALL {
        assert_eq!(d2viz::app::views::from_name(v.name()), Some(v));
    }
    let p = Persisted::default();
    let json = serde_json::to_string(&p.tiles).unwrap();
    assert_eq!(json, r#"["3d","pair","attention","maps"]"#);
    let old: [ViewKind; 4] = serde_json::from_str(r#"["View3d","Pair","Correspondences","Flow"]"#).unwrap();
    assert_eq!(old.map(|v| v.name()), ["3d", "pair", "correspondences", "flow"]);
    let renamed: [ViewKind; 1] = serde_json::from_str(r#"["scene3d"]"#).unwrap();
    assert_eq!(renamed[0].name(), "4d", "the 4D view's settings from before its rename");
}

/// The attention-flow view's scores on the synthetic pair with its ground truth: a
/// cross-attention whose single head peaks on each image-1 token's true match (from the truth's
/// flow 1->2) gives an AEPE within a token's reach — the soft-argmax (β = 1e-4: an argmax here)
/// lands on the centre of the key token holding the true target, at most p/2 per axis from it
/// (token centres sit half a pixel before the sampled pixel centres), so p/√2 — while the same
/// attention peaking on the token itself is zero flow, off by exactly each sample's true flow.
#[test]
fn attention_flow_is_scored_against_the_true_flow() {
    use d2viz::app::state::attention::Derived;
    use d2viz::dynamic::pair_analysis::{DynamicResult, ground_truth_predictions};
    use d2viz::prediction::{CrossAttention, CrossAttnLayer};
    use d2viz::tensor::HostTensor;
    let gt = app_common::synthetic_gt_path();
    let (fwd, rev, file) = ground_truth_predictions(&gt).unwrap();
    let p = app_common::PATCH;
    let (w, h) = (fwd.pts3d1.shape[2], fwd.pts3d1.shape[1]);
    let (rows, cols) = (h / p, w / p);
    let truth = &app_common::synthetic().1.gt.as_ref().expect("the synthetic pair has ground truth").flows[0];
    // q·k = s·(t·p_j − |p_j|²/2) peaks at key cell p_j = t (d = 3, one head).
    let attention = |follow: bool| {
        let q: Vec<f32> = (0..rows * cols)
            .flat_map(|i| {
                let (r, c) = (i / cols, i % cols);
                let f = truth.get(c * p + p / 2, r * p + p / 2);
                let f = if follow && f[0].is_finite() && f[1].is_finite() { *f } else { [0.0, 0.0] };
                let tc = (((c * p + p / 2) as f32 + f[0]) / p as f32).floor().clamp(0.0, (cols - 1) as f32);
                let tr = (((r * p + p / 2) as f32 + f[1]) / p as f32).floor().clamp(0.0, (rows - 1) as f32);
                [8.0 * tc, 8.0 * tr, 8.0]
            })
            .collect();
        let k: Vec<f32> = (0..rows * cols)
            .flat_map(|j| {
                let (r, c) = ((j / cols) as f32, (j % cols) as f32);
                [c, r, -(c * c + r * r) / 2.0]
            })
            .collect();
        let (q, k) = (HostTensor::new(vec![rows * cols, 3], q).unwrap(), HostTensor::new(vec![rows * cols, 3], k).unwrap());
        CrossAttention { heads: 1, layers: vec![CrossAttnLayer { q1: q.clone(), k2: k.clone(), q2: q, k1: k }] }
    };
    let scores = |follow: bool| {
        let mut pred = fwd.clone();
        pred.attention = Some(attention(follow));
        let scene = d2viz::pair::PairModel::new(pred, d2viz::pair::RunInfo { source: "sphere_a".into(), ..Default::default() }, p).unwrap();
        let result = DynamicResult::compute(&scene, Some(&rev), Some((gt.as_path(), &file)), &d2viz::dynamic::AnalyzeParams::default()).unwrap();
        let mut s = AppState::default();
        s.set_scene(std::sync::Arc::new(scene));
        assert!(s.set_dynamic(std::sync::Arc::new(result)));
        s.attention_maps_blocking(false, true);
        let Derived::Ready(f) = s.attention_flow() else { panic!("the attention flow is ready after waiting") };
        let (scores, samples) = f.scored.clone().expect("scored: the pair has ground truth").unwrap();
        assert!(samples.len() > 20, "{} samples", samples.len());
        let mean_flow = samples.iter().map(|s| ((s.target[0] - s.pixel[0] as f32) as f64).hypot((s.target[1] - s.pixel[1] as f32) as f64)).sum::<f64>() / samples.len() as f64;
        (scores[scores.len() - 1].aepe, mean_flow)
    };
    let (matched, mean_flow) = scores(true);
    let bound = p as f64 / 2f64.sqrt();
    assert!(matched <= bound, "AEPE {matched:.2} px > {bound:.2}");
    let (zero, _) = scores(false);
    // f32 flows summed in f64: agreement to rounding.
    assert!((zero - mean_flow).abs() <= 1e-4, "zero flow: AEPE {zero:.2} px, mean true flow {mean_flow:.2} px");
    assert!(mean_flow > bound, "the truth moves more than a token's reach ({mean_flow:.2} px), so the two differ");
}

#[test]
fn the_attention_flow_follows_beta_reciprocity_and_sink() {
    use d2viz::app::state::attention::Derived;
    use d2viz::app::view_attn_flow::{BETA_LABEL, VIEW};
    use d2viz::compare::attn_flow::{FlowOptions, Grid, attention_flow};
    use egui_kittest::kittest::Queryable;
    let mut s = state();
    s.attention_maps_blocking(false, true);
    let scene = s.doc.scene().unwrap().clone();
    let att = scene.pred.attention.clone().unwrap();
    let grid = |v: usize| Grid { rows: scene.grid(v).0, cols: scene.grid(v).1, patch: scene.patch };
    let want = |o: FlowOptions| attention_flow(&att, d2viz::prediction::Direction::OneToTwo, grid(0), grid(1), &o, None).unwrap().data;
    let mut h = harness(Canvas { state: s, view: VIEW }, SIZE);
    // The flow on show once the runner has it, and the picture then.
    let settle = |h: &mut egui_kittest::Harness<'_, Canvas>| {
        h.run_steps(1);
        h.state_mut().state.attention_maps_blocking(false, true);
        h.run_steps(2);
        let Derived::Ready(f) = h.state_mut().state.attention_flow() else { panic!("the flow is ready after waiting") };
        (f.options, f.flow.data.clone(), h.render().unwrap())
    };
    let (o0, f0, img0) = settle(&mut h);
    assert_eq!(o0, FlowOptions::default());
    assert_eq!(f0, want(o0));

    h.get_by_role_and_label(egui::accesskit::Role::Slider, BETA_LABEL).set_value_accesskit(0.5);
    let (o1, f1, img1) = settle(&mut h);
    assert!((o1.beta - 0.5).abs() < 1e-6 && !o1.reciprocity && !o1.sink, "{o1:?}");
    assert_eq!(f1, want(o1));
    // A warm softmax pulls every token's flow towards the key mean: another flow, another picture.
    assert_ne!(f1, f0);
    assert_ne!(img1.as_raw(), img0.as_raw(), "the picture did not change with β");

    h.get_by_label("reciprocity").click();
    let (o2, f2, _) = settle(&mut h);
    assert!(o2.reciprocity && !o2.sink);
    assert_eq!(f2, want(o2));
    assert_ne!(f2, f1);
    h.get_by_label("sink").click();
    let (o3, f3, _) = settle(&mut h);
    assert!(o3.reciprocity && o3.sink);
    assert_eq!(f3, want(o3));
}
