//! Compare mode in the views (egui_kittest on wgpu, lavapipe in CI): goldens of the
//! differences view, the attention figure, the attention diagnostics and a view drawn for A
//! over B, and interactions — a click on a diagnostics cell selects that layer and head in the
//! attention view; hovering B's half moves the one query of both models. The two results are
//! `tests/compare_common`'s, whose differences are known by construction.

mod compare_common;

use compare_common::{AIMS_A, AIMS_B, Aim, B_SCALE, GRID, PATCH, SIZE, aim_cell, truth};
use d2viz::app::state::compare::{Layout3d, StatsStatus};
use d2viz::app::headless::{Canvas, drag, harness};
use d2viz::pair::query::{HeadSel, LayerSel};
use d2viz::app::state::{AppState, Settings};
use d2viz::app::widgets::View2d;
use d2viz::app::view::ViewKind;
use d2viz::prediction::Direction;
use egui::{Pos2, Rect, pos2};

const SIZE_WIDE: [u32; 2] = [760, 480];

/// The views fill the harness canvas inside kittest's 8-point panel margin.
fn view_rect(size: [u32; 2]) -> Rect {
    Rect::from_min_max(pos2(8.0, 8.0), pos2(size[0] as f32 - 8.0, size[1] as f32 - 8.0))
}

fn snap(st: AppState, view: ViewKind, name: &str, size: [u32; 2]) {
    let mut st = st;
    st.refresh_compare_blocking(&[view]);
    let mut h = harness(Canvas { state: st, view }, size);
    h.run_steps(2);
    h.snapshot(name);
}

fn settings() -> Settings {
    Settings { layer: LayerSel::Layer(1), head: HeadSel::Mean, ..Settings::default() }
}

#[test]
fn compare_view_differences_matches_and_metrics() {
    let mut st = compare_common::state(settings(), (0, 120, 100));
    // What the tiles show, checked against the construction before the picture.
    let d = st.diff_maps().unwrap();
    let s = d.scale.unwrap();
    assert!((s * B_SCALE as f64 - 1.0).abs() < 0.03, "depth scale {s}");
    assert!(d.depth_stats[0].max_abs > 0.05, "view 1's ripple shows in depth");
    let b = st.model_b().unwrap().clone();
    let fit = b.fit.as_ref().unwrap();
    assert!((fit.sim.scale * B_SCALE as f64 - 1.0).abs() < 0.03 && fit.rotation_deg() < 1.0, "{fit:?}");
    let xor = st.dynamic_xor().unwrap();
    let m = xor[1].as_ref().unwrap();
    let (x0, x1, y0, y1) = compare_common::B_MOVED;
    let inside = (y0..y1).flat_map(|y| (x0..x1).map(move |x| (x, y))).filter(|&(x, y)| *m.get(x, y)).count();
    assert!(inside > (x1 - x0) * (y1 - y0) / 2, "B's moved patch is where the masks disagree: {inside} px");
    st.refresh_compare_blocking(&[d2viz::app::view_compare::VIEW]);
    let t = st.metrics_table().unwrap().as_ref().unwrap().clone();
    let (ma, mb) = (t.rows[0].unwrap(), t.rows[1].unwrap());
    assert!(ma.abs_rel.unwrap() < 1e-3, "A is the ground truth's SDAP targets: {ma:?}");
    assert!(mb.abs_rel.unwrap() > ma.abs_rel.unwrap(), "B's ripple costs AbsRel: {mb:?}");
    snap(st, d2viz::app::view_compare::VIEW, "compare_view", SIZE_WIDE);
}

#[test]
fn figure_rows_are_models_columns_are_layers() {
    snap(compare_common::state(settings(), (0, 120, 100)), d2viz::app::view_figure::VIEW, "compare_figure", [640, 250]);
}

#[test]
fn attention_diagnostics_per_model() {
    let mut st = compare_common::state(Settings::default(), (0, 120, 100));
    // Heads aimed at the true correspondence score 1, heads aimed at the mirrored column less.
    st.refresh_compare_blocking(&[d2viz::app::view_attn_stats::VIEW]);
    for (model, aims) in [(0, AIMS_A), (1, AIMS_B)] {
        let StatsStatus::Ready(s) = st.attention_stats(model, Direction::OneToTwo) else { panic!("model {model}: no diagnostics") };
        check_stats(&s, &aims);
    }
    snap(st, d2viz::app::view_attn_stats::VIEW, "compare_attn_stats", SIZE_WIDE);
}

fn check_stats(s: &d2viz::compare::attn_stats::AttnStats, aims: &[[Aim; 2]; 3]) {
    assert!(s.queries > 100, "{} queries", s.queries);
    for (l, heads) in aims.iter().enumerate() {
        for (h, aim) in heads.iter().enumerate() {
            let v = s.hit_rate[s.index(Some(l), Some(h))];
            match aim {
                Aim::True => assert_eq!(v, 1.0, "layer {l} head {h}"),
                Aim::Mirror => assert!(v < 0.5, "layer {l} head {h}: {v}"),
                Aim::Same | Aim::TrueShifted => {}
            }
        }
    }
}

#[test]
fn a_view_for_a_over_b_shares_the_query() {
    let st = compare_common::state(settings(), (0, 120, 100));
    snap(st, d2viz::app::view_pair::VIEW, "compare_pair", [400, 340]);
}

#[test]
fn three_d_overlay_of_both_clouds_in_a_frame() {
    let mut s = settings();
    s.compare.layout_3d = Layout3d::Overlay;
    let mut st = compare_common::state(s, (0, 120, 100));
    let bounds = st.doc.scene().unwrap().bounds;
    st.camera = d2viz::render::camera::OrbitCamera::looking_at(bounds, 30.0, 15.0, 2.2);
    snap(st, d2viz::app::view_3d::VIEW, "compare_3d_overlay", [480, 300]);
}

fn click(h: &mut egui_kittest::Harness<'static, Canvas>, p: Pos2) {
    h.hover_at(p);
    h.drag_at(p);
    h.run_steps(1);
    h.drop_at(p);
    h.run_steps(1);
}

#[test]
fn clicking_a_diagnostics_cell_selects_its_layer_and_head_in_the_attention_view() {
    use d2viz::app::view_attn_stats::{cell_rect, grids};
    let mut st = compare_common::state(Settings::default(), (0, 120, 100));
    st.refresh_compare_blocking(&[d2viz::app::view_attn_stats::VIEW]);
    let mut h = harness(Canvas { state: st, view: d2viz::app::view_attn_stats::VIEW }, SIZE_WIDE);
    h.run_steps(2);
    // B's entropy grid, layer 3, head 1 (0-based 2, 0); then A's hit grid, layer mean, head 2.
    let g = grids(view_rect(SIZE_WIDE), 2, 3, 2);
    click(&mut h, cell_rect(g[1][1], 3, 2, Some(2), Some(0)).center());
    let s = &h.state().state.settings;
    assert_eq!((s.layer, s.head), (LayerSel::Layer(2), HeadSel::Head(0)));
    click(&mut h, cell_rect(g[0][0], 3, 2, None, Some(1)).center());
    let s = &h.state().state.settings;
    assert_eq!((s.layer, s.head), (LayerSel::Mean, HeadSel::Head(1)));
    click(&mut h, cell_rect(g[0][0], 3, 2, Some(1), Some(0)).center());

    // The attention view now shows layer 2, head 1 for both models: their maps peak where that
    // head was aimed, and the strip outlines layer 2.
    h.state_mut().view = d2viz::app::view_attention::VIEW;
    h.run_steps(2);
    let st = &h.state().state;
    let (ra, rb) = (st.query_result.clone().unwrap(), st.b_query().cloned().unwrap());
    assert_eq!((ra.head, rb.head), (HeadSel::Head(0), HeadSel::Head(0)));
    let token = (100 / PATCH) * GRID.1 + 120 / PATCH;
    let flows = &truth().1;
    for (r, aims) in [(&ra, AIMS_A), (&rb, AIMS_B)] {
        let att = r.attention.as_ref().unwrap();
        let row = att.selected(st.settings.layer);
        let peak = row.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).unwrap().0;
        let (tr, tc) = aim_cell(aims[1][0], token, &flows[0]);
        assert_eq!(peak, tr * GRID.1 + tc, "{:?}", aims[1][0]);
    }
    let img = h.render().unwrap();
    // A's half: the top half below its label (see compare_mode), the strip cell of layer 2.
    let rect = view_rect(SIZE_WIDE);
    let half = (rect.height() - 4.0) / 2.0;
    let body = Rect::from_min_max(rect.min + egui::vec2(0.0, 18.0), pos2(rect.max.x, rect.min.y + half));
    let lay = d2viz::app::view_attention::layout(body, [SIZE, SIZE], 0, 3);
    let (_, cell) = lay.strip[1];
    let outline = img.get_pixel(cell.center().x as u32, (cell.min.y - 1.0) as u32).0;
    assert!(outline[0] > 200 && outline[1] > 180 && outline[2] < 120, "layer 2's strip cell is outlined: {outline:?}");
}

#[test]
fn hovering_b_half_moves_the_query_of_both_models() {
    let st = compare_common::state(settings(), (0, 120, 100));
    let mut st = st;
    st.query = None;
    st.query_result = None;
    let mut h = harness(Canvas { state: st, view: d2viz::app::view_pair::VIEW }, [480, 420]);
    h.run_steps(1);
    let rect = view_rect([480, 420]);
    let half = (rect.height() - 4.0) / 2.0;
    let body_b = Rect::from_min_max(pos2(rect.min.x, rect.min.y + half + 4.0 + 18.0), pos2(rect.max.x, rect.max.y));
    let imgs = d2viz::app::widgets::pair_layout(body_b, [SIZE, SIZE], &View2d::default()).1;
    let (x, y) = (60, 150);
    h.hover_at(d2viz::app::widgets::screen_of(imgs[1], SIZE, [x as f32 + 0.5, y as f32 + 0.5]));
    h.run_steps(2);
    let st = &h.state().state;
    let q = st.query.expect("hovering B's half sets the one query");
    assert_eq!((q.view, q.x, q.y), (1, x, y));
    let (ra, rb) = (st.query_result.as_ref().unwrap(), st.b_query().unwrap());
    assert_eq!((ra.query.view, ra.query.x, ra.query.y), (1, x, y), "A follows");
    assert_eq!((rb.query.view, rb.query.x, rb.query.y), (1, x, y));
    assert_eq!(rb.attention.as_ref().unwrap().dir, Direction::TwoToOne, "B's attention follows the query's image");
}

/// B's viewport beside A's and the overlay are drawn from the state and return what the user
/// does as commands, which compare mode applies: a drag in B's viewport (right of A's) or on
/// the overlay orbits the one camera both models are seen with.
#[test]
fn dragging_b_s_viewport_or_the_overlay_orbits_the_one_camera() {
    for layout in [Layout3d::Beside, Layout3d::Overlay] {
        let mut s = settings();
        s.compare.layout_3d = layout;
        let st = compare_common::state(s, (0, 120, 100));
        let before = st.camera;
        let mut h = harness(Canvas { state: st, view: d2viz::app::view_3d::VIEW }, [480, 300]);
        h.run_steps(2);
        // Right of the middle: B's viewport beside A's, the overlay's one viewport.
        let (from, to) = (pos2(380.0, 160.0), pos2(430.0, 170.0));
        drag(&mut h, from, to);
        h.run_steps(1);
        assert_ne!(h.state().state.camera, before, "{layout:?}: the drag moved the shared camera");
    }
}
