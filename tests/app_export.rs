//! Exports of a scene: PLY and GLB point clouds, depth/confidence as float safetensors and as
//! 16-bit PNGs whose text chunks give the values back.

mod app_common;
mod seq_common;

use d2viz::app::export_menu::scene_maps;
use d2viz::confidence::ConfidenceFilter;
use d2viz::export::{self, maps::Map};
use d2viz::render::points::GpuPoint;
use d2viz::prediction::SafetensorsFile;

#[test]
fn ply_has_one_vertex_per_confident_point() {
    let scene = app_common::small_scene();
    let thr = ConfidenceFilter::DEFAULT;
    let pts = export::prediction_points(&scene.pred, thr);
    let expected = scene.cloud.data.iter().filter(|p| thr.keeps(p.conf) && p.pos.iter().all(|v| v.is_finite())).count();
    assert_eq!(pts.len(), expected);
    assert!(pts.iter().any(|p| p.view == 1) && pts.iter().any(|p| p.view == 2));
    let tmp = tempdir();
    let dir = tmp.path();
    let path = dir.join("cloud.ply");
    export::ply::write_ply(&path, &pts).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let header = String::from_utf8_lossy(&bytes[..400]);
    assert!(header.contains(&format!("element vertex {expected}")), "{header}");
    let body = bytes.len() - (bytes.windows(11).position(|w| w == b"end_header\n").unwrap() + 11);
    assert_eq!(body, expected * 20);
}

#[test]
fn maps_round_trip_through_safetensors_and_png16() {
    let scene = app_common::small_scene();
    let maps = scene_maps(&scene);
    let refs: Vec<Map<'_>> = maps.iter().map(|(n, w, h, d)| Map { name: n, width: *w, height: *h, data: d }).collect();
    let tmp = tempdir();
    let dir = tmp.path();
    let st = dir.join("maps.safetensors");
    export::maps::write_maps_safetensors(&st, &refs).unwrap();
    let f = SafetensorsFile::open(&st).unwrap();
    let d2 = f.f32("depth2").unwrap();
    assert_eq!(d2.shape, vec![app_common::SIZE2.1, app_common::SIZE2.0]);
    assert_eq!(d2.data, scene.depth_map(1));

    let files = export::maps::write_maps_png16(dir, &refs).unwrap();
    assert_eq!(files.len(), 4);
    let (vals, w, h) = export::png16::read_png16(&dir.join("conf1.png")).unwrap();
    assert_eq!((w, h), app_common::SIZE1);
    let orig = scene.conf_map(0);
    let (lo, hi) = orig.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)));
    // Quantisation: half a step of (hi - lo) / 65535, plus f32 rounding of the stored offset.
    let tol = (hi - lo) / 65535.0 * 0.5 + hi.abs() * 1e-6;
    let worst = vals.iter().zip(&orig).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
    assert!(worst <= tol, "worst error {worst} > {tol}");
}

#[test]
fn glb_holds_every_point() {
    let scene = app_common::small_scene();
    let pts = export::prediction_points(&scene.pred, ConfidenceFilter::ALL);
    let bytes = export::glb::glb_bytes(&pts).unwrap();
    let glb = gltf::binary::Glb::from_slice(&bytes).unwrap();
    assert_eq!(glb.bin.unwrap().len(), pts.len() * 16);
}

/// `(view or frame, xyz bits)` of each point, sorted: a cloud as a set.
fn as_set(points: impl Iterator<Item = (u32, [f32; 3])>) -> Vec<(u32, [u32; 3])> {
    let mut v: Vec<_> = points.map(|(k, p)| (k, p.map(f32::to_bits))).collect();
    v.sort_unstable();
    v
}

/// A threshold equal to a confidence the cloud holds (its median), so that `>` and `≥` differ.
fn median_conf(cloud: &[GpuPoint]) -> f32 {
    let mut c: Vec<f32> = cloud.iter().map(|p| p.conf).filter(|c| c.is_finite()).collect();
    c.sort_by(f32::total_cmp);
    c[c.len() / 2]
}

#[test]
fn the_pair_export_holds_exactly_the_points_the_3d_view_draws() {
    let scene = app_common::small_scene();
    let thr = median_conf(&scene.cloud.data);
    let mut state = d2viz::app::state::AppState::default();
    state.set_scene(std::sync::Arc::new(app_common::small_scene()));
    for confidence in [ConfidenceFilter::above(thr), ConfidenceFilter { min: thr, inclusive: true }] {
        let style = d2viz::render::points::PointStyle { confidence, ..state.point_style() };
        let drawn = as_set(scene.cloud.data.iter().filter(|p| style.shows(p)).map(|p| (p.view() as u32 + 1, p.pos)));
        let exported = as_set(export::prediction_points(&scene.pred, confidence).iter().map(|p| (p.view as u32, p.xyz)));
        assert!(drawn.len() > 100, "{} points drawn", drawn.len());
        assert_eq!(drawn, exported, "{confidence:?}");
    }
    // The view's own style at the slider's threshold: upstream's strict rule.
    state.settings.conf_threshold = thr;
    let style = state.point_style();
    assert!(!style.shows(scene.cloud.data.iter().find(|p| p.conf == thr).expect("a point at the threshold")));
    let drawn = as_set(scene.cloud.data.iter().filter(|p| style.shows(p)).map(|p| (p.view() as u32 + 1, p.pos)));
    let exported = as_set(export::prediction_points(&scene.pred, style.confidence).iter().map(|p| (p.view as u32, p.xyz)));
    assert_eq!(drawn, exported);
}

#[test]
fn the_sequence_export_holds_exactly_the_points_the_4d_view_draws() {
    use d2viz::scene::export::{ExportOptions, scene_points};
    let data = seq_common::sequence();
    let thr = median_conf(&data.cloud.data);
    for confidence in [ConfidenceFilter::above(thr), ConfidenceFilter { min: thr, inclusive: true }] {
        let style = d2viz::render::points::PointStyle {
            radius_px: 1.0,
            confidence,
            color_mode: Default::default(),
            colormap: Default::default(),
            value_range: (0.0, 1.0),
            show_view: [true, true],
            stride: 1,
            frames: Default::default(),
        };
        let drawn = as_set(data.cloud.data.iter().filter(|p| style.shows(p)).map(|p| (p.frame, p.pos)));
        let exported = as_set(scene_points(&data.scene, &ExportOptions { confidence, ..Default::default() }).iter().map(|p| (p.frame, p.xyz)));
        assert!(drawn.len() > 100, "{} points drawn", drawn.len());
        assert_eq!(drawn, exported, "{confidence:?}");
    }
}

/// A fresh directory, removed when the guard drops.
fn tempdir() -> tempfile::TempDir {
    tempfile::Builder::new().prefix("d2viz-app-export-").tempdir().unwrap()
}
