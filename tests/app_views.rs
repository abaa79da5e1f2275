//! Golden snapshots of every view (egui_kittest on wgpu; lavapipe in CI), on a small landscape
//! + portrait pair with a pinned query. Tolerances are in `kittest.toml`.

mod app_common;

use d2viz::app::headless::{Canvas, harness};
use d2viz::app::query::{HeadSel, LayerSel};
use d2viz::app::state::{AppState, Overlay, Settings, ViewKind};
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
    snap(state(), ViewKind::View3d, "view_3d_rgb");
}

#[test]
fn view_3d_depth_turbo_with_legend() {
    let mut s = state();
    s.settings.color_mode = ColorMode::Depth;
    s.settings.point_size = 2.5;
    s.camera.yaw = 0.5;
    snap(s, ViewKind::View3d, "view_3d_depth");
}

#[test]
fn view_pair_with_query_and_confidence_overlay() {
    let mut s = state();
    s.settings.overlay = Overlay::Confidence;
    s.settings.overlay_opacity = 0.4;
    snap(s, ViewKind::Pair, "view_pair");
}

#[test]
fn view_attention_layer_and_head() {
    let mut s = state();
    s.settings.layer = LayerSel::Layer(1);
    s.settings.head = HeadSel::Head(0);
    s.update_query();
    snap(s, ViewKind::Attention, "view_attention");
}

#[test]
fn view_maps() {
    snap(state(), ViewKind::Maps, "view_maps");
}

#[test]
fn view_correspondences() {
    let mut s = state();
    s.settings.match_count = 12;
    s.settings.match_source = d2viz::app::state::MatchSource::Both;
    snap(s, ViewKind::Correspondences, "view_correspondences");
}

/// The dynamic and flow views are wider than the others: five and four tiles per row.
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
    snap_sized(s, ViewKind::Dynamic, "view_dynamic", DYNAMIC_SIZE);
}

#[test]
fn view_flow_wheel_and_arrows() {
    snap_sized(app_common::synthetic_state(Settings::default()), ViewKind::Flow, "view_flow", DYNAMIC_SIZE);
}

#[test]
fn view_3d_dynamic_mask_and_frusta() {
    let mut s = app_common::synthetic_state(Settings { color_mode: ColorMode::Mask, ..Settings::default() });
    let bounds = s.scene.as_ref().unwrap().bounds;
    s.camera = d2viz::render::camera::OrbitCamera::looking_at(bounds, 35.0, 20.0, 2.4);
    snap_sized(s, ViewKind::View3d, "view_3d_dynamic", SIZE);
}

#[test]
fn view_pair_with_dynamic_mask_overlay() {
    let mut s = app_common::synthetic_state(Settings { overlay: Overlay::Dynamic(d2viz::app::dynamic::MaskKind::Dynamic), overlay_opacity: 0.5, ..Settings::default() });
    s.pin(0, 90, 100);
    snap_sized(s, ViewKind::Pair, "view_pair_dynamic", SIZE);
}
