//! The app on a sequence (issue 10): goldens of the timeline, the 4D scene, the frame maps and
//! the mask strip, and the interactions — play advances frames (and loops or stops), ← → step,
//! clicking a camera goes to its frame, picking a pair changes what the pair views show — on a
//! five-frame 64×48 synthetic sequence (`tests/seq_common`).

mod seq_common;

use d2viz::app::document::FrameShow;
use d2viz::app::headless::{Canvas, harness};
use d2viz::app::state::AppState;
use d2viz::render::camera::project;
use d2viz::render::points::FrameFilter;
use egui::{Pos2, Rect, pos2};
use egui_kittest::kittest::Queryable;
use seq_common::FRAMES;

const SIZE: [u32; 2] = [480, 300];

/// The views fill the harness canvas inside kittest's 8-point panel margin.
fn view_rect() -> Rect {
    Rect::from_min_max(pos2(8.0, 8.0), pos2(SIZE[0] as f32 - 8.0, SIZE[1] as f32 - 8.0))
}

fn click(h: &mut egui_kittest::Harness<'_, Canvas>, p: Pos2) {
    h.hover_at(p);
    h.drag_at(p);
    h.run_steps(1);
    h.drop_at(p);
    h.run_steps(1);
}

fn frame(h: &egui_kittest::Harness<'_, Canvas>) -> usize {
    h.state().state.doc.sequence().unwrap().frame
}

#[test]
fn seq_timeline_golden() {
    let mut h = harness(Canvas { state: seq_common::state(2), view: d2viz::app::view_timeline::VIEW }, [480, 160]);
    h.run_steps(2);
    h.snapshot("seq_timeline");
}

#[test]
fn seq_scene3d_4d_golden() {
    let mut st = seq_common::state(3);
    st.settings.point_size = 2.0;
    let seq = st.doc.sequence_mut().unwrap();
    seq.camera.yaw = 0.35;
    seq.camera.pitch = -0.3;
    let mut h = harness(Canvas { state: st, view: d2viz::app::view_4d::VIEW }, SIZE);
    h.run_steps(2);
    h.snapshot("seq_scene3d_4d");
}

#[test]
fn seq_frame_and_masks_goldens() {
    let mut h = harness(Canvas { state: seq_common::state(4), view: d2viz::app::view_frame::VIEW }, SIZE);
    h.run_steps(2);
    h.snapshot("seq_frame");
    h.state_mut().view = d2viz::app::view_masks::VIEW;
    h.run_steps(2);
    h.snapshot("seq_masks");
}

/// The 4D filter keeps the static points of every frame and the dynamic points of the current
/// one; the percentile threshold is the confidence at that rank.
#[test]
fn four_d_filter_and_percentile_threshold() {
    let st = seq_common::state(2);
    let seq = st.doc.sequence().unwrap();
    let data = &seq.data;
    let masks = data.scene.dynamic.as_ref().unwrap();
    let style = d2viz::app::view_4d::point_style(&st, seq);
    assert_eq!(style.frames, FrameFilter::FourD(2));
    let shown: Vec<_> = data.cloud.data.iter().filter(|p| style.frames.keeps(p)).collect();
    let statics: usize = masks.iter().map(|m| m.data.len() - m.count()).sum();
    assert!(masks[0].count() > 0 && masks[2].count() > 0, "the sphere is seen in frames 0 and 2");
    assert_eq!(shown.len(), statics + masks[2].count());
    assert!(shown.iter().all(|p| !p.is_dynamic() || p.frame == 2));
    // Confidences are 1 + (x + 2y + f) mod 10: every value 1..=10 equally often.
    assert_eq!(data.conf_percentile(0.0), 1.0);
    assert_eq!(data.conf_percentile(100.0), 10.0);
    let p50 = data.conf_percentile(50.0);
    assert!((5.0..=6.0).contains(&p50), "median {p50}");
}

#[test]
fn play_advances_frames_loops_and_keys_step() {
    let mut h = harness(Canvas { state: seq_common::state(0), view: d2viz::app::view_timeline::VIEW }, [480, 160]);
    h.run_steps(1);
    h.get_by_label("Play").click();
    // kittest steps 0.25 s; at 4 frames per second each step is one frame.
    h.run_steps(1);
    let start = frame(&h);
    h.run_steps(3);
    assert_eq!(frame(&h), start + 3, "three steps at 4 fps");
    h.run_steps(FRAMES);
    assert_eq!(frame(&h), (start + 3 + FRAMES) % FRAMES, "looping wraps round");
    h.get_by_label("Pause").click();
    h.run_steps(2);
    let paused = frame(&h);
    h.run_steps(3);
    assert_eq!(frame(&h), paused, "paused");

    // Without looping the playback stops at the last frame.
    let seq = h.state_mut().state.doc.sequence_mut().unwrap();
    seq.looping = false;
    seq.set_frame(FRAMES - 2);
    seq.playing = true;
    h.run_steps(4);
    let seq = h.state().state.doc.sequence().unwrap();
    assert_eq!((seq.frame, seq.playing), (FRAMES - 1, false));

    h.key_press(egui::Key::ArrowLeft);
    h.run_steps(1);
    assert_eq!(frame(&h), FRAMES - 2);
    h.key_press(egui::Key::ArrowRight);
    h.run_steps(1);
    assert_eq!(frame(&h), FRAMES - 1);
    h.key_press(egui::Key::ArrowRight);
    h.run_steps(1);
    assert_eq!(frame(&h), FRAMES - 1, "no step past the last frame without looping");
}

#[test]
fn clicking_a_thumbnail_or_a_camera_goes_to_its_frame() {
    let mut h = harness(Canvas { state: seq_common::state(0), view: d2viz::app::view_4d::VIEW }, SIZE);
    h.run_steps(1);
    let rect = view_rect();
    for target in [3, 1] {
        let seq = h.state().state.doc.sequence().unwrap();
        let view_proj = seq.camera.view_proj(rect.width() / rect.height());
        let (_, apex) = d2viz::app::view_4d::frustum_corners(seq, target, 0.0);
        let (s, _) = project(&view_proj, apex, [rect.width(), rect.height()]).expect("the camera is in view");
        click(&mut h, rect.min + egui::vec2(s[0], s[1]));
        assert_eq!(frame(&h), target, "clicked camera {target}");
    }
    // Away from every camera nothing changes.
    click(&mut h, rect.min + egui::vec2(2.0, rect.height() - 2.0));
    assert_eq!(frame(&h), 1);
    h.state_mut().view = d2viz::app::view_timeline::VIEW;
    h.run_steps(2);
    let thumb = h.get_by_label("frame_0004").rect();
    click(&mut h, thumb.center());
    assert_eq!(frame(&h), 4);
}

#[test]
fn picking_a_pair_changes_the_pair_views() {
    let mut h = harness(Canvas { state: seq_common::state(0), view: d2viz::app::view_pairs::VIEW }, SIZE);
    h.run_steps(1);
    let first = h.state().state.doc.scene().unwrap().clone();
    let data = h.state().state.doc.sequence().unwrap().data.clone();
    assert_eq!((data.pairs[0].i, data.pairs[0].j), (0, 1));
    assert_eq!(first.rgb[0][..], data.scene.frames[0].rgb[..]);
    let (i, j) = (3, 2);
    let k = data.find_pair(i, j).expect("the graph has (3, 2)");
    click(&mut h, d2viz::app::view_pairs::cell_rect(view_rect(), FRAMES, i, j).center());
    assert_eq!(h.state().state.doc.sequence().unwrap().selected, Some(k));
    h.state_mut().state.wait_pair();
    let st = &h.state().state;
    let scene = st.doc.scene().expect("the selected pair is on show");
    assert!(!std::sync::Arc::ptr_eq(scene, &first));
    assert_eq!([&scene.rgb[0][..], &scene.rgb[1][..]], [&data.scene.frames[i].rgb[..], &data.scene.frames[j].rgb[..]]);
    // The pair's pointmaps as predicted (view 2 in frame 3's camera frame), and its reverse run from (2, 3).
    let pred = seq_common::synthetic().predict_pairs(&[(i, j)], &d2viz::scene::synthetic::Imperfections::none()).remove(0);
    assert_eq!(scene.point(1, 10, 20), pred.points.pts2.data[20 * seq_common::W + 10]);
    assert!(scene.reverse.is_some());
    // The pair views draw it: the pair view's left image is frame 3 now.
    let before = {
        let mut st = seq_common::state(0);
        st.doc.sequence_mut().unwrap().selected = Some(0);
        let mut hp = harness(Canvas { state: st, view: d2viz::app::view_pair::VIEW }, SIZE);
        hp.run_steps(2);
        hp.render().unwrap()
    };
    h.state_mut().view = d2viz::app::view_pair::VIEW;
    h.run_steps(2);
    let after = h.render().unwrap();
    let differ = before.pixels().zip(after.pixels()).filter(|(a, b)| a != b).count();
    assert!(differ > 1000, "the pair view changed with the pair ({differ} pixels)");
}

#[test]
fn four_d_modes_draw_different_points() {
    // All frames, 4D and the current frame only: the uniforms change, the cloud does not.
    let mut st: AppState = seq_common::state(1);
    st.settings.conf_threshold = 0.5;
    let cloud = st.doc.sequence().unwrap().data.cloud.clone();
    let mut counts = Vec::new();
    for show in [FrameShow::All, FrameShow::FourD, FrameShow::Current] {
        st.doc.sequence_mut().unwrap().show = show;
        let seq = st.doc.sequence().unwrap();
        let style = d2viz::app::view_4d::point_style(&st, seq);
        counts.push(cloud.data.iter().filter(|p| style.shows(p)).count());
    }
    assert!(counts[0] > counts[1] && counts[1] > counts[2], "{counts:?}");
    assert_eq!(counts[0], FRAMES * seq_common::W * seq_common::H);
    assert_eq!(counts[2], seq_common::W * seq_common::H, "frame 1 alone (every confidence is ≥ 1)");
}

/// Hovering a pixel of the current frame makes it the sequence's query; its neighbours in the
/// frames before and after are the pixels nearest its 3D point, which for a static point are
/// where the same world point lies (exact depth and cameras here).
#[test]
fn hovering_the_frame_links_its_3d_point_and_the_neighbouring_frames() {
    let mut h = harness(Canvas { state: seq_common::state(2), view: d2viz::app::view_frame::VIEW }, SIZE);
    h.run_steps(1);
    // The image tile: top-left quarter, under its 16-point title, the 64×48 frame fitted in.
    let r = view_rect();
    let quarter = Rect::from_min_size(r.min, r.size() / 2.0).shrink(3.0);
    let img_area = Rect::from_min_max(quarter.min + egui::vec2(0.0, 16.0), quarter.max);
    let img = d2viz::app::widgets::image_rect(img_area, (seq_common::W, seq_common::H), &Default::default());
    let (x, y) = (6, 30);
    h.hover_at(d2viz::app::widgets::screen_of(img, (seq_common::W, seq_common::H), [x as f32 + 0.5, y as f32 + 0.5]));
    h.run_steps(1);
    let seq = h.state().state.doc.sequence().unwrap();
    assert_eq!(seq.query, Some([2, x, y]));
    // Frames count from 0 in the labels as in `--frame` and the file names (issue 20).
    let hover = h.state().state.hover_text.clone().unwrap_or_default();
    assert!(hover.starts_with(&format!("frame 2 ({x}, {y}): frame 2 · frame_0002 rgb")), "{hover}");
    let data = &seq.data;
    assert!(!data.scene.dynamic.as_ref().unwrap()[2].data[y * seq_common::W + x], "a static pixel");
    let q = glam::Vec3::from(data.cloud.data[data.point_id(2, x, y)].pos);
    let m = data.neighbour_matches(2, x, y);
    assert_eq!(m.iter().map(|v| v[0]).collect::<Vec<_>>(), [1, 3]);
    // Pixel pitch at this depth bounds the distance to the nearest sample of the same surface.
    let pitch = data.scene.depth[2].data[y * seq_common::W + x] / data.scene.focal[2] as f32;
    for [f, mx, my] in m {
        let p = glam::Vec3::from(data.cloud.data[data.point_id(f, mx, my)].pos);
        assert!(p.distance(q) < 2.0 * pitch, "frame {f} ({mx}, {my}) is {} from the query, pitch {pitch}", p.distance(q));
    }
}

/// The Export menu's sequence entries: every `reconstruct` output, and the 4D view along the timeline.
#[test]
fn sequence_exports_from_the_app() {
    use d2viz::app::dialogs::ExportKind;
    use d2viz::app::export_menu::{job, sequence_copy, write_sequence_pngs};
    let tmp = tempfile::Builder::new().prefix("d2viz-seq-export-").tempdir().unwrap();
    let st = seq_common::state(1);
    let out = tmp.path().join("outputs");
    let note = job(&st, ExportKind::SequenceOutputs, out.clone()).unwrap()().unwrap();
    assert!(note.contains("exported"), "{note}");
    assert!(d2viz::scene::export::is_complete(&out));
    let traj = d2viz::scene::traj::read_tum(&out.join("pred_traj.txt")).unwrap();
    assert_eq!(traj.len(), FRAMES);
    let pngs = tmp.path().join("pngs");
    let files = write_sequence_pngs(sequence_copy(&st).unwrap(), &pngs, [160, 100]).unwrap();
    let names: Vec<String> = files.iter().map(|p| p.file_name().unwrap().to_string_lossy().into_owned()).collect();
    assert_eq!(names, (0..FRAMES).map(|k| format!("frame_{k:04}.png")).collect::<Vec<_>>());
    let (a, b) = (image::open(&files[0]).unwrap().to_rgba8(), image::open(&files[4]).unwrap().to_rgba8());
    assert!(a.pixels().zip(b.pixels()).any(|(p, q)| p != q), "the frames differ");
    assert!(job(&AppState::default(), ExportKind::SequencePngs, pngs).is_err());
}

/// A sequence opened without kept pairs: the pair views say why they are empty, the pair
/// picker too, and the sequence views work.
#[test]
fn a_sequence_without_pairs_says_so_in_the_pair_views() {
    let data = d2viz::scene::sequence_data::SequenceData::new(seq_common::aligned(), Vec::new(), "no pairs".into()).unwrap();
    let mut st = AppState::default();
    st.set_sequence(std::sync::Arc::new(data));
    assert!(st.doc.scene().is_none() && st.doc.sequence().is_some());
    let mut h = harness(Canvas { state: st, view: d2viz::app::view_attention::VIEW }, SIZE);
    h.run_steps(1);
    assert!(h.query_by_label_contains("kept no pairs").is_some());
    h.state_mut().view = d2viz::app::view_timeline::VIEW;
    h.run_steps(1);
    h.get_by_label("Play");
}

/// Clicking a point of the 4D scene away from the cameras makes its pixel the linked query.
#[test]
fn clicking_a_point_makes_it_the_query() {
    let mut h = harness(Canvas { state: seq_common::state(0), view: d2viz::app::view_4d::VIEW }, SIZE);
    h.run_steps(1);
    let rect = view_rect();
    let (seq, size) = (h.state().state.doc.sequence().unwrap(), [rect.width(), rect.height()]);
    let view_proj = seq.camera.view_proj(rect.width() / rect.height());
    // A static pixel of frame 0 on the back wall (top-left of the image), far from the cameras.
    let id = seq.data.point_id(0, 8, 6);
    let (s, _) = project(&view_proj, glam::Vec3::from(seq.data.cloud.data[id].pos), size).unwrap();
    click(&mut h, rect.min + egui::vec2(s[0], s[1]));
    let seq = h.state().state.doc.sequence().unwrap();
    assert_eq!(seq.frame, 0, "no camera there");
    let [f, x, y] = seq.query.expect("the click picked a point");
    let (q, _) = project(&view_proj, glam::Vec3::from(seq.data.cloud.data[seq.data.point_id(f, x, y)].pos), size).unwrap();
    let radius = (h.state().state.settings.point_size + 4.0).max(6.0);
    assert!((q[0] - s[0]).hypot(q[1] - s[1]) <= radius, "the picked point is under the cursor");
}

#[test]
fn easi3r_masks_are_drawn_beside_the_flow_masks_and_a_click_goes_to_the_frame() {
    use d2viz::app::view_attn_masks::{ATTN_COLOR, VIEW, layout};
    use d2viz::app::widgets::{DYNAMIC_COLOR, screen_of};
    use d2viz::dynamic::map::Mask;
    use d2viz::scene::easi3r::FrameMasks;
    use d2viz::scene::sequence_data::SequenceData;
    let (w, h) = (seq_common::W, seq_common::H);
    let pairs = seq_common::synthetic().predict_pairs(&seq_common::graph_pairs(), &d2viz::scene::synthetic::Imperfections::none());
    let mut data = SequenceData::new(seq_common::aligned(), SequenceData::pairs_of(pairs), "synthetic".into()).unwrap();
    // Easi3R's masks: each frame's left half (unlike the sphere the flow masks hold).
    let left = Mask::from_fn(w, h, |x, _| x < w / 2);
    let attn = FrameMasks { grid: (3, 4), score: vec![vec![0.0; 12]; FRAMES], masks: vec![left.clone(); FRAMES], threshold: 0.5 };
    data.set_masks(Some(attn), None).unwrap();
    let flow = data.scene.dynamic.clone().unwrap();
    let mut st = AppState::default();
    st.set_sequence(std::sync::Arc::new(data));
    let mut hn = harness(Canvas { state: st, view: VIEW }, SIZE);
    hn.run_steps(2);
    let img = hn.render().unwrap();
    let cells = layout(view_rect(), FRAMES, (w, h));
    let px = |r: Rect, x: usize, y: usize| {
        let q = screen_of(r, (w, h), [x as f32 + 0.5, y as f32 + 0.5]);
        img.get_pixel(q.x as u32, q.y as u32).0
    };
    let is = |p: [u8; 4], c: egui::Color32| (0..3).all(|k| (p[k] as i32 - [c.r(), c.g(), c.b()][k] as i32).abs() <= 12);
    // A pixel 3 or more pixels inside a mask's set (or unset) region: the tile's colour there
    // comes from that region alone.
    let inside = |m: &Mask, set: bool| (3..h - 3).flat_map(|y| (3..w - 3).map(move |x| (x, y))).find(|&(x, y)| (0..7).all(|k| (0..7).all(|l| *m.get(x + k - 3, y + l - 3) == set)));
    for f in [0, 2, 4] {
        let [fl, at] = cells[f].1;
        assert!(is(px(at, 8, h / 2), ATTN_COLOR), "frame {f}: Easi3R's left half");
        assert!(!is(px(at, w - 8, h / 2), ATTN_COLOR), "frame {f}: not its right half");
        let (x, y) = inside(&flow[f], true).expect("the sphere is in the frame");
        assert!(is(px(fl, x, y), DYNAMIC_COLOR), "frame {f}: the flow mask's sphere at ({x}, {y})");
        let (x, y) = inside(&flow[f], false).unwrap();
        assert!(!is(px(fl, x, y), DYNAMIC_COLOR), "frame {f}: background at ({x}, {y})");
    }
    click(&mut hn, cells[3].0.center());
    assert_eq!(frame(&hn), 3);

    // Without them the view offers the option for the next run.
    let mut h = harness(Canvas { state: seq_common::state(0), view: VIEW }, SIZE);
    h.run_steps(1);
    assert!(!h.state().state.settings.easi3r);
    h.get_by_label("Easi3R masks on the next sequence run").click();
    h.run_steps(1);
    assert!(h.state().state.settings.easi3r);
}

#[test]
fn the_easi3r_source_masks_the_selected_pair_s_tokens_of_both_frames() {
    use d2viz::app::state::compare::MaskSource;
    use d2viz::dynamic::map::Mask;
    use d2viz::scene::easi3r::FrameMasks;
    use d2viz::scene::sequence_data::SequenceData;
    let (w, h) = (seq_common::W, seq_common::H);
    let pairs = seq_common::synthetic().predict_pairs(&seq_common::graph_pairs(), &d2viz::scene::synthetic::Imperfections::none());
    let mut data = SequenceData::new(seq_common::aligned(), SequenceData::pairs_of(pairs), "synthetic".into()).unwrap();
    // Frame f's mask: the left f + 1 token columns (16-pixel patches, 4 × 3 tokens).
    let masks = (0..FRAMES).map(|f| Mask::from_fn(w, h, |x, _| x < 16 * (f + 1))).collect();
    data.set_masks(Some(FrameMasks { grid: (3, 4), score: vec![vec![0.0; 12]; FRAMES], masks, threshold: 0.5 }), None).unwrap();
    let mut st = AppState::default();
    st.settings.compare.mask_source = MaskSource::Easi3r;
    st.set_sequence(std::sync::Arc::new(data));
    st.wait_pair();
    let seq = st.doc.sequence().unwrap();
    let p = &seq.data.pairs[seq.selected.unwrap()];
    let (i, j) = (p.i, p.j);
    let (mask, what) = st.intervention_mask().unwrap();
    let cols = |f: usize| (0..12).filter(|t| t % 4 <= f).collect::<Vec<usize>>();
    assert_eq!(mask.masked, [cols(i), cols(j)]);
    assert!(what.starts_with(&format!("Easi3R masks of frames {i} and {j}")), "{what}");
    // Without them the source says so.
    let mut bare = seq_common::state(0);
    bare.settings.compare.mask_source = MaskSource::Easi3r;
    assert!(bare.intervention_mask().unwrap_err().contains("no Easi3R masks"));
}
