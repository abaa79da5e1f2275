//! Interaction tests: hover and click pixels through the real views in a kittest harness and
//! check the query, its attention heatmap and its correspondence change as they should.

mod app_common;

use app_common::{PATCH, SIZE1, SIZE2, target_cell};
use d2viz::app::headless::{Canvas, drag, harness};
use d2viz::pair::query::{HeadSel, LayerSel};
use d2viz::app::state::{AppState, Settings};
use d2viz::app::widgets::View2d;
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
    let scene = state.doc.scene().unwrap();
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
    let mut h = harness(Canvas { state: st, view: d2viz::app::view_pair::VIEW }, SIZE);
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
    assert_eq!(corr, brute_nn(st, 1, st.doc.scene().unwrap().point(0, x, y)));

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
    let mut h = harness(Canvas { state: st, view: d2viz::app::view_pair::VIEW }, SIZE);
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
    let mut h = harness(Canvas { state: st, view: d2viz::app::view_pair::VIEW }, SIZE);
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
    let mut h = harness(Canvas { state: st, view: d2viz::app::view_3d::VIEW }, SIZE);
    h.run_steps(1);
    let rect = view_rect();
    let (target_view, tx, ty) = (0, 128, 96);
    let (screen, vp) = {
        let st = &h.state().state;
        let vp = st.camera.view_proj(rect.width() / rect.height());
        let p = st.doc.scene().unwrap().point(target_view, tx, ty);
        let (s, _) = project(&vp, glam::Vec3::from(p), [rect.width(), rect.height()]).expect("point in front of the camera");
        (rect.min + egui::vec2(s[0], s[1]), vp)
    };
    h.hover_at(screen);
    h.run_steps(2);
    let st = &h.state().state;
    let q = st.query.expect("hovering a point sets the query");
    // The picked point projects under the cursor (the front-most within the pick radius).
    let p = st.doc.scene().unwrap().point(q.view, q.x, q.y);
    let (s, _) = project(&vp, glam::Vec3::from(p), [rect.width(), rect.height()]).unwrap();
    let d = ((rect.min.x + s[0] - screen.x).powi(2) + (rect.min.y + s[1] - screen.y).powi(2)).sqrt();
    assert!(d <= 6.0, "picked point is {d} px from the cursor");
    assert!(st.query_result.as_ref().unwrap().attention.is_some());
}

#[test]
fn threshold_changes_the_cloud_without_a_new_result() {
    let st = AppState::with_scene(app_common::small_scene(), settings());
    let mut h = harness(Canvas { state: st, view: d2viz::app::view_3d::VIEW }, SIZE);
    h.run_steps(2);
    let scene_before = std::sync::Arc::as_ptr(h.state().state.doc.scene().unwrap());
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
    assert_eq!(scene_before, std::sync::Arc::as_ptr(h.state().state.doc.scene().unwrap()));
}

/// The side panel and the dynamic view of a real session (worker thread and all), tall enough
/// for the whole side panel.
struct Session {
    state: AppState,
    session: d2viz::app::session::Session,
}

fn session_harness(session: d2viz::app::session::Session) -> egui_kittest::Harness<'static, Session> {
    egui_kittest::Harness::builder().with_size(egui::vec2(1100.0, 1500.0)).with_pixels_per_point(1.0).build_ui_state(
        |ui, s: &mut Session| {
            s.session.poll(&mut s.state);
            egui::Panel::left("side").default_size(440.0).show(ui, |ui| d2viz::app::side_panel::show(ui, &mut s.state, &mut s.session));
            egui::CentralPanel::default().show(ui, |ui| d2viz::app::tile::show_view(ui, &mut s.state, d2viz::app::view_dynamic::VIEW));
        },
        Session { state: AppState::default(), session },
    )
}

/// Let the worker, then the analysis finish, then take their results, until an analysis is
/// shown and nothing is on its way (each round blocks on the work itself, no sleeps).
fn wait_for_analysis(h: &mut egui_kittest::Harness<'static, Session>) {
    for _ in 0..20 {
        if h.state().state.doc.dynamic().is_some() && !h.state().session.busy() {
            break;
        }
        h.state().session.ctl.wait_idle();
        h.state_mut().state.settle();
        h.step();
    }
    let s = h.state();
    assert!(s.state.doc.dynamic().is_some() && !s.session.busy(), "no analysis: {:?} {:?}", s.state.doc.dynamic_note(), s.session.messages);
    h.run_steps(2);
}

#[test]
fn moving_the_tau_slider_rethresholds_the_masks_without_new_work() {
    let mut session = d2viz::app::session::Session::new(&Default::default(), None, || {});
    session.open_ground_truth(app_common::synthetic_gt_path());
    let mut h = session_harness(session);
    wait_for_analysis(&mut h);
    assert!(!h.state().session.messages.has_errors(), "{:?}", h.state().session.messages);
    // The pose and focal are in the side panel: the SDAP targets give back the true focal
    // (230 px) for both views.
    h.get_by_label("PnP inliers");
    assert_eq!(h.get_all_by_label("230.0 px").count(), 2, "focal 1 and focal 2");

    let (jobs, result) = {
        let s = h.state();
        let d = s.state.doc.dynamic().unwrap();
        assert_eq!((d.masks.tau, d.masks.t), (3.0, 1.0));
        (s.session.ctl.jobs(), d.result.clone())
    };
    let derived = h.state().state.lane.started();
    let before = h.state().state.doc.dynamic().unwrap().masks.dyn2.count();

    // Drag along the slider's rail from 0.3 to 0.75 of its width: τ ≈ 28 px on its logarithmic
    // 0.25–100 px scale (the rail is inset by the handle's radius).
    let rail = h.get_by_role_and_label(egui::accesskit::Role::Slider, d2viz::app::side_panel::TAU_LABEL).rect();
    let from = egui::pos2(rail.min.x + 0.3 * rail.width(), rail.center().y);
    let to = egui::pos2(rail.min.x + 0.75 * rail.width(), rail.center().y);
    drag(&mut h, from, to);
    h.run_steps(2);

    let tau = h.state().state.settings.tau;
    assert!((15.0..38.0).contains(&tau), "τ after the drag: {tau}");
    let view2_mask = |s: &Session| {
        let d = s.state.doc.dynamic().unwrap();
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
    let d = s.state.doc.dynamic().unwrap();
    assert_eq!(s.session.ctl.jobs(), jobs);
    assert_eq!(s.session.ctl.network_runs(), 0);
    assert_eq!(s.state.lane.started(), derived, "no analysis or other derived work either");
    assert!(std::sync::Arc::ptr_eq(&d.result, &result));
}

/// A network run from the session: the previous result stays on screen until the new one is
/// ready; then the analysis follows by itself, with the reverse run and the ground truth found
/// beside the images.
#[test]
fn a_run_keeps_the_previous_result_then_analyses_both_orders() {
    let mut session = d2viz::app::session::Session::new(&Default::default(), None, || {});
    session.open_ground_truth(app_common::synthetic_gt_path());
    let mut h = session_harness(session);
    wait_for_analysis(&mut h);
    let first = h.state().state.doc.scene().cloned().unwrap();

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
    assert!(std::sync::Arc::ptr_eq(s.state.doc.scene().unwrap(), &first) && s.state.doc.dynamic().is_some(), "the previous result is kept");

    h.state().session.ctl.wait_idle();
    h.step();
    assert!(!std::sync::Arc::ptr_eq(h.state().state.doc.scene().unwrap(), &first), "the new scene: {:?}", h.state().session.messages);
    wait_for_analysis(&mut h);
    let s = h.state();
    assert!(!s.session.messages.has_errors(), "{:?}", s.session.messages);
    let d = s.state.doc.dynamic().unwrap();
    assert_eq!(d.result.scene, s.state.doc.scene().unwrap().id);
    assert!(d.result.both_orders && d.masks.dyn1.is_some() && d.masks.occ2.is_some());
    assert!(d.gt().is_some(), "the ground truth beside image1/image2");
    assert_eq!(s.session.ctl.network_runs(), 2, "forward and reverse");
    // The worker: open, run (with its load), reverse run; the runner: one analysis per scene.
    assert_eq!(s.session.ctl.jobs(), 3);
    assert_eq!(s.state.lane.started(), 2);
}

// ---- The session protocol with a scripted network (app_common::fake) ----

use app_common::fake::{CHOICE_NOTE, Event, FakeLoader, Script, WARNING};
use d2viz::app::dialogs::{DialogFuture, DialogRequest, Dialogs, Purpose};
use d2viz::app::session::Session as AppSession;
use d2viz::app::shell::D2vizApp;
use d2viz::app::side_panel::{checkpoint_label, next_run_label};
use d2viz::app::controller::Controller;
use d2viz::engine::BackendChoice;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};

/// Dialogs whose requests the test sees and answers.
#[derive(Clone, Default)]
struct FakeDialogs {
    asked: Arc<Mutex<Vec<DialogRequest>>>,
    answer: Arc<Mutex<Option<Option<Vec<PathBuf>>>>>,
}

struct Answer(Arc<Mutex<Option<Option<Vec<PathBuf>>>>>);

impl std::future::Future for Answer {
    type Output = Option<Vec<PathBuf>>;
    fn poll(self: std::pin::Pin<&mut Self>, _: &mut std::task::Context<'_>) -> std::task::Poll<Self::Output> {
        // The app polls its dialog every frame: no waker needed here.
        match self.0.lock().unwrap().take() {
            Some(a) => std::task::Poll::Ready(a),
            None => std::task::Poll::Pending,
        }
    }
}

impl FakeDialogs {
    fn dialogs(&self) -> Dialogs {
        let me = self.clone();
        let opener = Box::new(move |req: &DialogRequest| -> Result<DialogFuture, String> {
            me.asked.lock().unwrap().push(req.clone());
            Ok(Box::pin(Answer(me.answer.clone())))
        });
        Dialogs::with_opener(opener, Arc::new(|| {}), true)
    }
}

fn scripted_session(dialogs: Dialogs) -> (AppSession, Script) {
    scripted_session_on(dialogs, d2viz::app::lane::DerivedLane::default())
}

/// [`scripted_session`] with its derived work (sorting files, exports) on `lane`.
fn scripted_session_on(dialogs: Dialogs, lane: d2viz::app::lane::DerivedLane) -> (AppSession, Script) {
    let script = Script::default();
    let ctl = Controller::with_parts(FakeLoader(script.clone()), lane, || {});
    (AppSession::with_parts(&Default::default(), None, ctl, dialogs), script)
}

/// The side panel alone, with the state's analysis off (these tests are about the session).
fn panel_harness(session: AppSession) -> egui_kittest::Harness<'static, Session> {
    let state = AppState { settings: Settings { dynamic: false, ..Settings::default() }, ..AppState::default() };
    egui_kittest::Harness::builder().with_size(egui::vec2(600.0, 1400.0)).with_pixels_per_point(1.0).build_ui_state(
        |ui, s: &mut Session| {
            s.session.poll(&mut s.state);
            egui::CentralPanel::default().show(ui, |ui| {
                d2viz::app::side_panel::show(ui, &mut s.state, &mut s.session);
                s.session.messages.show(ui);
            });
        },
        Session { state, session },
    )
}

fn settle(h: &mut egui_kittest::Harness<'static, Session>) {
    h.state().session.ctl.wait_idle();
    h.run_steps(2);
}

/// Items 6 and 9: the panel names the checkpoint loaded — never the one chosen for the next run
/// or one that failed to load — shows how `auto` chose the backend and the loader's warnings.
#[test]
fn the_panel_names_only_the_loaded_checkpoint_with_its_backend_note_and_warnings() {
    let (session, script) = scripted_session(FakeDialogs::default().dialogs());
    let mut h = panel_harness(session);
    {
        let s = &mut h.state_mut().session;
        s.set_model("models/good.pth".into());
        assert_eq!(next_run_label(s).as_deref(), Some("…/models/good.pth on auto (loads on Run)"));
        s.set_images("pair/a.png".into(), "pair/b.png".into());
    }
    settle(&mut h);
    let first = h.state().state.doc.scene().cloned().expect("a scene from the fake network");
    assert_eq!(checkpoint_label(&h.state().session), "…/models/good.pth");
    assert_eq!(next_run_label(&h.state().session), None);
    assert_eq!(h.get_all_by_label("…/models/good.pth").count(), 2, "the checkpoint and the result's source");
    h.get_by_label("backend choice");
    h.get_by_label(CHOICE_NOTE);
    h.get_by_label("1 loader warning");
    h.get_by_label(WARNING);

    // Another backend chosen: said to load on the next run, the loaded one still named.
    h.state_mut().session.backend = BackendChoice::Gpu;
    h.run_steps(1);
    h.get_by_label("…/models/good.pth on gpu (loads on Run)");

    // A checkpoint that fails to load: no engine, the panel says so, the old result stays.
    h.state_mut().session.set_model("models/bad.pth".into());
    settle(&mut h);
    let s = h.state();
    assert_eq!(checkpoint_label(&s.session), "— (none loaded)");
    h.get_by_label("— (none loaded)");
    assert_eq!(h.query_all_by_label("…/models/good.pth").count(), 1, "only as the source of the result on show");
    assert!(h.query_by_label(CHOICE_NOTE).is_none() && h.query_by_label(WARNING).is_none(), "no engine, no engine notes");
    let errors: Vec<&str> = s.session.messages.errors().collect();
    assert!(errors.len() == 1 && errors[0].contains("bad.pth") && errors[0].contains("no checkpoint is loaded"), "{errors:?}");
    assert!(Arc::ptr_eq(s.state.doc.scene().unwrap(), &first));
    assert_eq!(script.events().iter().filter(|e| matches!(e, Event::Run(_))).count(), 1, "nothing ran on the old engine");
}

/// Item 7: cancel (the panel's button, pressed while the network runs) is a note, not an error.
#[test]
fn cancel_is_a_note_not_an_error() {
    let (session, script) = scripted_session(FakeDialogs::default().dialogs());
    script.hold_runs(true);
    let mut h = panel_harness(session);
    {
        let s = &mut h.state_mut().session;
        s.set_model("models/good.pth".into());
        s.set_images("pair/a.png".into(), "pair/b.png".into());
    }
    script.wait_events(2);
    h.run_steps(2);
    h.get_by_label("Cancel").click();
    h.run_steps(1);
    script.release_run();
    settle(&mut h);
    let m = &h.state().session.messages;
    assert!(!m.has_errors(), "{m:?}");
    assert_eq!(m.notes().collect::<Vec<_>>(), ["run cancelled"]);
    assert!(h.state().state.doc.scene().is_none());
    h.get_by_label("run cancelled");
}

/// Item 7: the message list is bounded, a repeat counts up, each line and all can be dismissed.
#[test]
fn messages_are_bounded_and_dismissable() {
    use d2viz::app::messages::{MAX_MESSAGES, Messages};
    let mut m = Messages::default();
    for i in 0..30 {
        m.error(format!("error {i}"));
    }
    m.error("error 29");
    assert_eq!(m.len(), MAX_MESSAGES);
    assert_eq!(m.dropped, 30 - MAX_MESSAGES);
    let last = m.iter().last().unwrap();
    assert_eq!((last.text.as_str(), last.count), ("error 29", 2));
    let mut h = egui_kittest::Harness::builder().with_size(egui::vec2(500.0, 400.0)).build_ui_state(|ui, m: &mut Messages| m.show(ui), m);
    h.run_steps(1);
    h.get_by_label("error 29 (×2)");
    h.get_by_label(&format!("{} older not shown", 30 - MAX_MESSAGES));
    h.get_all_by_label("×").next().unwrap().click();
    // One frame handles the click, the next draws the list without the line.
    h.run_steps(2);
    assert_eq!(h.state().len(), MAX_MESSAGES - 1);
    assert!(h.query_by_label(&format!("error {}", 30 - MAX_MESSAGES)).is_none(), "the oldest shown went");
    h.get_by_label("dismiss all").click();
    h.run_steps(1);
    assert!(h.state().is_empty() && h.state().dropped == 0);
}

/// Item 7: a dialog service that is missing is reported, not silent.
#[test]
fn a_missing_dialog_service_is_reported() {
    use d2viz::app::dialogs::{Finished, missing_dialog_service};
    use std::ffi::OsStr;
    let tmp = tempfile::Builder::new().prefix("d2viz-app-dialogs-").tempdir().unwrap();
    let nothing = tmp.path().as_os_str();
    let why = missing_dialog_service(None, Some(nothing), Some(nothing)).expect("no bus, no zenity");
    assert!(why.contains("no file dialog") && why.contains("xdg-desktop-portal") && why.contains("zenity"), "{why}");
    assert_eq!(missing_dialog_service(Some(OsStr::new("unix:path=/run/user/1000/bus")), None, Some(nothing)), None);
    std::fs::write(tmp.path().join("zenity"), "#!/bin/sh\n").unwrap();
    assert_eq!(missing_dialog_service(None, None, Some(nothing)), None, "zenity is rfd's fallback");

    // Through the session: a dialog that cannot open, and one that closes at once with no zenity.
    let reason = why.clone();
    let refuse = Dialogs::with_opener(Box::new(move |_: &DialogRequest| Err(reason.clone())), Arc::new(|| {}), false);
    let (mut session, _) = scripted_session(refuse);
    session.pick_files();
    assert_eq!(session.messages.errors().collect::<Vec<_>>(), [why.as_str()]);
    let at_once = Box::new(|_: &DialogRequest| -> Result<DialogFuture, String> { Ok(Box::pin(std::future::ready(None))) });
    let mut d = Dialogs::with_opener(at_once, Arc::new(|| {}), false);
    d.request(DialogRequest::new(Purpose::Open, "t", d2viz::app::dialogs::Pick::Files)).unwrap();
    assert!(matches!(d.poll(), Some(Finished::Unavailable(w)) if w.contains("xdg-desktop-portal")));
}

/// Items 6 and 7 in the whole window: Ctrl+O opens an async dialog (frames go on while it is
/// open), its files are sorted and run; F fits the 3D view; Ctrl+R runs with the backend chosen
/// since, which then takes effect.
#[test]
fn shortcuts_open_without_blocking_run_with_the_chosen_backend_and_fit() {
    let fake_dialogs = FakeDialogs::default();
    // Sorting the picked files runs at once: the frames below see its result.
    let (session, script) = scripted_session_on(fake_dialogs.dialogs(), d2viz::app::lane::DerivedLane::inline(None));
    let state = AppState { settings: Settings { dynamic: false, ..Settings::default() }, lane: session.ctl.lane().clone(), ..AppState::default() };
    let mut h = egui_kittest::Harness::builder()
        .with_size(egui::vec2(1200.0, 800.0))
        .build_ui_state(|ui, app: &mut D2vizApp| app.frame(ui), D2vizApp::from_parts(state, session));
    h.run_steps(1);
    h.key_press_modifiers(egui::Modifiers::COMMAND, egui::Key::O);
    h.run_steps(3);
    {
        let asked = fake_dialogs.asked.lock().unwrap();
        assert_eq!(asked.len(), 1);
        assert_eq!(asked[0].purpose, Purpose::Open);
    }
    assert!(h.state().session.dialogs.is_open(), "still open: the frames went on meanwhile");

    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/synthetic/sphere_a");
    let picked = vec![dir.join("image1.png"), dir.join("image2.png"), PathBuf::from("models/good.pth")];
    *fake_dialogs.answer.lock().unwrap() = Some(Some(picked));
    h.run_steps(1);
    assert!(!h.state().session.dialogs.is_open());
    h.state().session.ctl.wait_idle();
    h.run_steps(2);
    let app = h.state();
    assert_eq!(app.session.model.as_deref(), Some("models/good.pth"));
    assert!(app.state.doc.scene().is_some(), "{:?}", app.session.messages);
    assert_eq!(script.events()[..2], [Event::Load("models/good.pth".into(), BackendChoice::Auto), Event::Run([dir.join("image1.png"), dir.join("image2.png")])]);

    // F fits the camera after it was moved away.
    let fitted = {
        let app = h.state_mut();
        let mut c = app.state.camera;
        c.fit(app.state.doc.scene().unwrap().bounds);
        app.state.camera.distance *= 7.0;
        c
    };
    h.key_press(egui::Key::F);
    h.run_steps(1);
    assert_eq!(h.state().state.camera.distance, fitted.distance);

    h.state_mut().session.backend = BackendChoice::Gpu;
    h.key_press_modifiers(egui::Modifiers::COMMAND, egui::Key::R);
    h.run_steps(1);
    h.state().session.ctl.wait_idle();
    h.run_steps(1);
    assert_eq!(script.events()[2], Event::Load("models/good.pth".into(), BackendChoice::Gpu));
    assert_eq!(h.state().session.engine.as_ref().unwrap().backend, BackendChoice::Gpu);
}

/// Item 8: asked for more correspondences than there are, the set and its label hold only those
/// that exist (before, `linspace_indices` repeated indices: "40 of 18 reciprocal NN matches").
#[test]
fn the_correspondence_label_never_claims_more_matches_than_exist() {
    use d2viz::pair::matches::{MatchKey, compute};
    use d2viz::app::view_correspondences::label;
    use d2viz::app::state::MatchSource;
    let scene = app_common::small_scene();
    // A threshold that leaves 20 confident points in one view (and so at most 20 reciprocal matches).
    let top = |v: usize| {
        let mut c = scene.conf_map(v);
        c.sort_by(|a, b| b.total_cmp(a));
        c[19]
    };
    let threshold = top(0).min(top(1));
    let set = compute(&scene, MatchKey { scene: scene.id, threshold, count: 40, layer: LayerSel::Mean });
    assert!(0 < set.nn_total && set.nn_total < 40, "{} reciprocal matches", set.nn_total);
    assert_eq!(set.nn.len(), set.nn_total);
    let mut seen: Vec<[u32; 4]> = set.nn.iter().map(|m| [m.a[0] as u32, m.a[1] as u32, m.b[0] as u32, m.b[1] as u32]).collect();
    seen.sort();
    seen.dedup();
    assert_eq!(seen.len(), set.nn.len(), "no match drawn twice");
    let confident_tokens = (0..scene.grid(0).0 * scene.grid(0).1).filter(|&t| {
        let c = scene.token_center(0, t);
        scene.conf(0, c[0] as usize, c[1] as usize) >= threshold
    });
    assert!(set.attention.len() <= confident_tokens.count());
    let text = label(&set, MatchSource::NearestNeighbours, false);
    assert!(text.starts_with(&format!("{0} of {0} reciprocal NN matches", set.nn_total)), "{text}");
}

#[test]
fn with_the_box_tool_a_drag_draws_the_intervention_box_instead_of_panning() {
    use d2viz::app::state::compare::MaskSource;
    let mut st = AppState::with_scene(app_common::small_scene(), settings());
    st.compare.box_tool = true;
    st.settings.compare.mask_source = MaskSource::Box;
    let mut h = harness(Canvas { state: st, view: d2viz::app::view_pair::VIEW }, SIZE);
    h.run_steps(1);
    let (from, to) = (pixel_screen(0, 20, 40), pixel_screen(0, 60, 90));
    drag(&mut h, from, to);
    h.run_steps(1);
    let st = &mut h.state_mut().state;
    let b = st.compare.mask_box.expect("the drag drew a box");
    assert_eq!(b.view, 0);
    // Screen points at pixel centres map back to them (a float's rounding apart).
    for (got, want) in b.min.iter().chain(&b.max).zip([20.0, 40.0, 60.0, 90.0]) {
        assert!((got - want).abs() < 1e-3, "box {b:?}");
    }
    assert_eq!(st.view2d, View2d::default(), "the drag did not pan");
    // Pixels 20..=60 × 40..=90 overlap token columns 1..=3 and rows 2..=5 of 16-pixel patches.
    let (mask, what) = st.intervention_mask().unwrap();
    let cols = SIZE1.0 / PATCH;
    let want: Vec<usize> = (2..=5).flat_map(|r| (1..=3).map(move |c| r * cols + c)).collect();
    assert_eq!(mask.masked, [want, vec![]]);
    assert_eq!(what, "box, 12 tokens of image 1");

    // Tool off: the same drag pans and leaves the box alone.
    st.compare.box_tool = false;
    drag(&mut h, to, from);
    h.run_steps(1);
    assert_ne!(h.state().state.view2d, View2d::default(), "without the tool a drag pans");
    assert_eq!(h.state().state.compare.mask_box, Some(b));
}

#[test]
fn the_dynamic_source_masks_the_tokens_of_the_analysis_masks() {
    use d2viz::app::state::compare::MaskSource;
    use d2viz::compare::intervention::tokens_of_mask;
    let mut st = app_common::synthetic_state(settings());
    st.settings.compare.mask_source = MaskSource::Dynamic;
    let (mask, what) = st.intervention_mask().unwrap();
    let d = st.doc.dynamic().unwrap();
    for v in 0..2 {
        let want = tokens_of_mask(d.dynamic(v).unwrap(), PATCH).unwrap();
        assert_eq!(mask.masked[v], want, "view {}", v + 1);
        // The moving sphere covers some of each image's tokens, never all.
        assert!(!want.is_empty() && want.len() < (SIZE1.0 / PATCH) * (SIZE1.1 / PATCH), "view {}: {} tokens", v + 1, want.len());
    }
    assert!(what.starts_with("dynamic mask, ") && what.contains("of image 2"), "{what}");
    // Without an analysis the source says what is missing.
    let mut bare = AppState::with_scene(app_common::small_scene(), settings());
    bare.settings.compare.mask_source = MaskSource::Dynamic;
    assert!(bare.intervention_mask().unwrap_err().contains("no dynamic analysis"));
}
