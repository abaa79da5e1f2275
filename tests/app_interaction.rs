//! Interaction tests: hover and click pixels through the real views in a kittest harness and
//! check the query, its attention heatmap and its correspondence change as they should.

mod app_common;

use app_common::{PATCH, SIZE1, SIZE2, target_cell};
use d2viz::app::headless::{Canvas, harness};
use d2viz::app::query::{HeadSel, LayerSel};
use d2viz::app::state::{AppState, Settings, View2d, ViewKind};
use d2viz::app::widgets::{pair_layout, screen_of};
use d2viz::prediction::Direction;
use d2viz::render::camera::project;
use egui::{Pos2, Rect, pos2};
use egui_kittest::kittest::Queryable;

const SIZE: [u32; 2] = [480, 300];

/// The views fill the harness canvas inside kittest's 8-point panel margin.
fn view_rect() -> Rect {
    Rect::from_min_max(pos2(8.0, 8.0), pos2(SIZE[0] as f32 - 8.0, SIZE[1] as f32 - 8.0))
}

fn pair_imgs() -> [Rect; 2] {
    pair_layout(view_rect(), [SIZE1, SIZE2], &View2d::default()).1
}

fn settings() -> Settings {
    Settings { layer: LayerSel::Layer(1), head: HeadSel::Head(0), ..Settings::default() }
}

fn pixel_screen(view: usize, x: usize, y: usize) -> Pos2 {
    let size = if view == 0 { SIZE1 } else { SIZE2 };
    screen_of(pair_imgs()[view], size, [x as f32 + 0.5, y as f32 + 0.5])
}

fn argmax(v: &[f32]) -> usize {
    v.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).unwrap().0
}

/// Brute-force nearest pixel of `view` to a 3D point (independent of the k-d tree).
fn brute_nn(state: &AppState, view: usize, p: [f32; 3]) -> [usize; 2] {
    let scene = state.scene.as_ref().unwrap();
    let (w, h) = scene.sizes[view];
    let mut best = (f32::INFINITY, [0, 0]);
    for y in 0..h {
        for x in 0..w {
            let q = scene.point(view, x, y);
            let d = (0..3).map(|k| (q[k] - p[k]).powi(2)).sum::<f32>();
            if d < best.0 {
                best = (d, [x, y]);
            }
        }
    }
    best.1
}

fn rgb_at(img: &image::RgbaImage, p: Pos2) -> [i32; 3] {
    let px = img.get_pixel(p.x as u32, p.y as u32).0;
    [px[0] as i32, px[1] as i32, px[2] as i32]
}

fn diff(a: [i32; 3], b: [i32; 3]) -> i32 {
    (0..3).map(|k| (a[k] - b[k]).abs()).sum()
}

#[test]
fn hovering_image_1_sets_query_attention_and_correspondence() {
    let st = AppState::with_scene(app_common::small_scene(), settings());
    let mut h = harness(Canvas { state: st, view: ViewKind::Pair }, SIZE);
    h.run_steps(1);
    let before = h.render().unwrap();

    let (x, y) = (100, 60);
    h.hover_at(pixel_screen(0, x, y));
    h.run_steps(2);
    let after = h.render().unwrap();
    let st = &h.state().state;
    let q = st.query.expect("hover sets the query");
    assert_eq!((q.view, q.x, q.y, q.pinned), (0, x, y, false));

    let r = st.query_result.as_ref().unwrap();
    let att = r.attention.as_ref().expect("attention for the query");
    assert_eq!(att.dir, Direction::OneToTwo);
    assert_eq!(att.token, (y / PATCH) * (SIZE1.0 / PATCH) + x / PATCH);
    let key_grid = (SIZE2.1 / PATCH, SIZE2.0 / PATCH);
    let (tr, tc) = target_cell(0, y / PATCH, x / PATCH, key_grid);
    assert_eq!(argmax(att.selected(LayerSel::Layer(1))), tr * key_grid.1 + tc, "head 0 attends to the mirrored cell");

    let corr = r.corr.expect("a correspondence");
    assert_eq!(corr, brute_nn(st, 1, st.scene.as_ref().unwrap().point(0, x, y)));

    // The heatmap is drawn over image 2: its peak cell changes much more than a far cell.
    let cell_center = |r: usize, c: usize| pixel_screen(1, c * PATCH + PATCH / 2, r * PATCH + PATCH / 2);
    let peak = cell_center(tr, tc);
    let far = cell_center((tr + key_grid.0 / 2) % key_grid.0, (tc + key_grid.1 / 2) % key_grid.1);
    let (d_peak, d_far) = (diff(rgb_at(&before, peak), rgb_at(&after, peak)), diff(rgb_at(&before, far), rgb_at(&after, far)));
    assert!(d_peak > d_far + 60, "heatmap peak not at the attended cell: Δpeak {d_peak}, Δfar {d_far}");
}

#[test]
fn hovering_image_2_flips_the_direction_and_head_choice_moves_the_peak() {
    let st = AppState::with_scene(app_common::small_scene(), settings());
    let mut h = harness(Canvas { state: st, view: ViewKind::Pair }, SIZE);
    h.run_steps(1);
    h.hover_at(pixel_screen(1, 40, 200));
    h.run_steps(1);
    let q = h.state().state.query.unwrap();
    assert_eq!((q.view, q.x, q.y), (1, 40, 200));
    let st = &h.state().state;
    let att = st.query_result.as_ref().unwrap().attention.clone().unwrap();
    assert_eq!(att.dir, Direction::TwoToOne);
    let key_grid = (SIZE1.1 / PATCH, SIZE1.0 / PATCH);
    let (r, c) = (200 / PATCH, 40 / PATCH);
    let (tr, tc) = target_cell(0, r, c, key_grid);
    assert_eq!(argmax(att.selected(LayerSel::Layer(1))), tr * key_grid.1 + tc);

    h.state_mut().state.settings.head = HeadSel::Head(1);
    h.state_mut().state.update_query();
    let att1 = h.state().state.query_result.as_ref().unwrap().attention.clone().unwrap();
    let (tr1, tc1) = target_cell(1, r, c, key_grid);
    assert_eq!(argmax(att1.selected(LayerSel::Layer(1))), tr1 * key_grid.1 + tc1, "head 1 keeps the cell");
    assert_ne!(att.selected(LayerSel::Layer(1)), att1.selected(LayerSel::Layer(1)));
}

#[test]
fn click_pins_the_query_and_escape_clears_it() {
    let st = AppState::with_scene(app_common::small_scene(), settings());
    let mut h = harness(Canvas { state: st, view: ViewKind::Pair }, SIZE);
    h.run_steps(1);
    let p = pixel_screen(0, 30, 40);
    h.hover_at(p);
    h.drag_at(p);
    h.run_steps(1);
    h.drop_at(p);
    h.run_steps(1);
    let q = h.state().state.query.unwrap();
    assert!(q.pinned && (q.view, q.x, q.y) == (0, 30, 40), "{q:?}");
    h.hover_at(pixel_screen(1, 150, 200));
    h.run_steps(1);
    let q2 = h.state().state.query.unwrap();
    assert_eq!(q, q2, "a pinned query does not follow the cursor");
    h.key_press(egui::Key::Escape);
    h.run_steps(1);
    assert!(h.state().state.query.is_none() && h.state().state.query_result.is_none());
}

#[test]
fn hovering_a_3d_point_makes_its_pixel_the_query() {
    let st = AppState::with_scene(app_common::small_scene(), settings());
    let mut h = harness(Canvas { state: st, view: ViewKind::View3d }, SIZE);
    h.run_steps(1);
    let rect = view_rect();
    let (target_view, tx, ty) = (0, 128, 96);
    let (screen, vp) = {
        let st = &h.state().state;
        let vp = st.camera.view_proj(rect.width() / rect.height());
        let p = st.scene.as_ref().unwrap().point(target_view, tx, ty);
        let (s, _) = project(&vp, glam::Vec3::from(p), [rect.width(), rect.height()]).expect("point in front of the camera");
        (rect.min + egui::vec2(s[0], s[1]), vp)
    };
    h.hover_at(screen);
    h.run_steps(2);
    let st = &h.state().state;
    let q = st.query.expect("hovering a point sets the query");
    // The picked point projects under the cursor (the front-most within the pick radius).
    let p = st.scene.as_ref().unwrap().point(q.view, q.x, q.y);
    let (s, _) = project(&vp, glam::Vec3::from(p), [rect.width(), rect.height()]).unwrap();
    let d = ((rect.min.x + s[0] - screen.x).powi(2) + (rect.min.y + s[1] - screen.y).powi(2)).sqrt();
    assert!(d <= 6.0, "picked point is {d} px from the cursor");
    assert!(st.query_result.as_ref().unwrap().attention.is_some());
}

#[test]
fn threshold_changes_the_cloud_without_a_new_result() {
    let st = AppState::with_scene(app_common::small_scene(), settings());
    let mut h = harness(Canvas { state: st, view: ViewKind::View3d }, SIZE);
    h.run_steps(2);
    let scene_before = std::sync::Arc::as_ptr(h.state().state.scene.as_ref().unwrap());
    let r = view_rect();
    let count_lit = |img: &image::RgbaImage| {
        let bg = d2viz::app::view_3d::BACKGROUND.map(|c| (c * 255.0).round() as i32);
        img.enumerate_pixels()
            .filter(|(x, y, _)| r.contains(pos2(*x as f32 + 0.5, *y as f32 + 0.5)))
            .filter(|(_, _, p)| diff([p.0[0] as i32, p.0[1] as i32, p.0[2] as i32], bg) > 6)
            .count()
    };
    let low = count_lit(&h.render().unwrap());
    h.state_mut().state.settings.conf_threshold = 1e9;
    h.run_steps(2);
    let none = count_lit(&h.render().unwrap());
    assert!(low > 10_000, "cloud drawn: {low} lit pixels");
    assert!(none < low / 10, "threshold hides points: {none} vs {low}");
    assert_eq!(scene_before, std::sync::Arc::as_ptr(h.state().state.scene.as_ref().unwrap()));
}

/// The side panel and the dynamic view of a real session (worker thread and all), tall enough
/// for the whole side panel.
struct Session {
    state: AppState,
    session: d2viz::app::shell::Session,
}

fn session_harness(session: d2viz::app::shell::Session) -> egui_kittest::Harness<'static, Session> {
    egui_kittest::Harness::builder().with_size(egui::vec2(1100.0, 1500.0)).with_pixels_per_point(1.0).build_ui_state(
        |ui, s: &mut Session| {
            s.session.poll(&mut s.state);
            egui::Panel::left("side").default_size(440.0).show(ui, |ui| d2viz::app::side_panel::show(ui, &mut s.state, &mut s.session));
            egui::CentralPanel::default().show(ui, |ui| d2viz::app::show_view(ui, &mut s.state, ViewKind::Dynamic));
        },
        Session { state: AppState::default(), session },
    )
}

/// Step until the worker is idle and an analysis is shown.
fn wait_for_analysis(h: &mut egui_kittest::Harness<'static, Session>) {
    let t0 = std::time::Instant::now();
    while h.state().state.dynamic.is_none() || h.state().session.busy() {
        assert!(t0.elapsed().as_secs() < 120, "no analysis: {:?} {:?}", h.state().state.dynamic_note, h.state().session.errors);
        std::thread::sleep(std::time::Duration::from_millis(20));
        h.step();
    }
    h.run_steps(2);
}

#[test]
fn moving_the_tau_slider_rethresholds_the_masks_without_new_work() {
    let mut session = d2viz::app::shell::Session::new(&Default::default(), None, || {});
    session.open_ground_truth(app_common::synthetic_gt_path());
    let mut h = session_harness(session);
    wait_for_analysis(&mut h);
    assert!(h.state().session.errors.is_empty(), "{:?}", h.state().session.errors);
    // The pose and focal are in the side panel: the SDAP targets give back the true focal
    // (230 px) for both views.
    h.get_by_label("PnP inliers");
    assert_eq!(h.get_all_by_label("230.0 px").count(), 2, "focal 1 and focal 2");

    let (jobs, result) = {
        let s = h.state();
        let d = s.state.dynamic.as_ref().unwrap();
        assert_eq!((d.masks.tau, d.masks.t), (3.0, 1.0));
        (s.session.worker.jobs(), d.result.clone())
    };
    let before = h.state().state.dynamic.as_ref().unwrap().masks.dyn2.count();

    // Drag along the slider's rail from 0.3 to 0.75 of its width: τ ≈ 28 px on its logarithmic
    // 0.25–100 px scale (the rail is inset by the handle's radius).
    let rail = h.get_by_role_and_label(egui::accesskit::Role::Slider, d2viz::app::side_panel::TAU_LABEL).rect();
    let from = egui::pos2(rail.min.x + 0.3 * rail.width(), rail.center().y);
    let to = egui::pos2(rail.min.x + 0.75 * rail.width(), rail.center().y);
    h.hover_at(from);
    h.drag_at(from);
    h.run_steps(1);
    h.hover_at(to);
    h.run_steps(1);
    h.drop_at(to);
    h.run_steps(2);

    let tau = h.state().state.settings.tau;
    assert!((15.0..38.0).contains(&tau), "τ after the drag: {tau}");
    let view2_mask = |s: &Session| {
        let d = s.state.dynamic.as_ref().unwrap();
        assert_eq!(d.masks.tau, s.state.settings.tau, "the masks follow the slider");
        // The pixels whose error exceeds τ, outside the occlusion mask.
        let (err, occ) = (&d.result.geometry.dyn_err2, d.masks.occ2.as_ref().unwrap());
        let want = err.data.iter().zip(&occ.data).filter(|(e, o)| **e > s.state.settings.tau && !**o).count();
        assert_eq!(d.masks.dyn2.count(), want);
        want
    };
    view2_mask(h.state());

    // The sphere's visible pixels move 28–39 px off the camera-induced flow: τ = 33 px splits them.
    h.get_by_role_and_label(egui::accesskit::Role::Slider, d2viz::app::side_panel::TAU_LABEL).set_value_accesskit(33.0);
    h.run_steps(2);
    assert_eq!(h.state().state.settings.tau, 33.0);
    let after = view2_mask(h.state());
    assert!(0 < after && after < before, "τ 33 px keeps part of the sphere: {after} of {before}");

    // Nothing was re-run: no worker job, the same analysis (geometry) object, no network.
    let s = h.state();
    let d = s.state.dynamic.as_ref().unwrap();
    assert_eq!(s.session.worker.jobs(), jobs);
    assert_eq!(s.session.worker.network_runs(), 0);
    assert!(std::sync::Arc::ptr_eq(&d.result, &result));
}

/// A network run from the session: the previous result stays on screen until the new one is
/// ready; then the analysis follows by itself, with the reverse run and the ground truth found
/// beside the images.
#[test]
fn a_run_keeps_the_previous_result_then_analyses_both_orders() {
    let mut session = d2viz::app::shell::Session::new(&Default::default(), None, || {});
    session.open_ground_truth(app_common::synthetic_gt_path());
    let mut h = session_harness(session);
    wait_for_analysis(&mut h);
    let first = h.state().state.scene.clone().unwrap();

    let dir = app_common::synthetic_gt_path().parent().unwrap().to_path_buf();
    let model = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/checkpoints/dust3r-tiny-224linear-RANDOM-WEIGHTS.pth");
    {
        let s = h.state_mut();
        s.session.backend = d2viz::engine::BackendChoice::Cpu;
        s.session.set_model(model.display().to_string());
        s.session.set_images(dir.join("image1.png"), dir.join("image2.png"));
    }
    h.step();
    let s = h.state();
    assert!(std::sync::Arc::ptr_eq(s.state.scene.as_ref().unwrap(), &first) && s.state.dynamic.is_some(), "the previous result is kept");

    let t0 = std::time::Instant::now();
    while h.state().state.scene.as_ref().is_some_and(|s| std::sync::Arc::ptr_eq(s, &first)) {
        assert!(t0.elapsed().as_secs() < 120, "no new scene: {:?}", h.state().session.errors);
        std::thread::sleep(std::time::Duration::from_millis(20));
        h.step();
    }
    wait_for_analysis(&mut h);
    let s = h.state();
    assert!(s.session.errors.is_empty(), "{:?}", s.session.errors);
    let d = s.state.dynamic.as_ref().unwrap();
    assert_eq!(d.result.scene, s.state.scene.as_ref().unwrap().cloud.generation);
    assert!(d.result.both_orders && d.masks.dyn1.is_some() && d.masks.occ2.is_some());
    assert!(d.gt().is_some(), "the ground truth beside image1/image2");
    assert_eq!(s.session.worker.network_runs(), 2, "forward and reverse");
    // Open + its analysis, then load, run + its analysis: one analysis per scene, none repeated.
    assert_eq!(s.session.worker.jobs(), 5);
}
