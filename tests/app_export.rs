//! Exports of a scene: PLY and GLB point clouds, depth/confidence as float safetensors and as
//! 16-bit PNGs whose text chunks give the values back.

mod app_common;

use d2viz::app::export_menu::scene_maps;
use d2viz::export::{self, maps::Map};
use d2viz::prediction::SafetensorsFile;

#[test]
fn ply_has_one_vertex_per_confident_point() {
    let scene = app_common::small_scene();
    let thr = 3.0;
    let pts = export::prediction_points(&scene.pred, Some(thr));
    let expected = scene.cloud.data.iter().filter(|p| p.conf >= thr && p.pos.iter().all(|v| v.is_finite())).count();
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
    let pts = export::prediction_points(&scene.pred, None);
    let bytes = export::glb::glb_bytes(&pts).unwrap();
    let glb = gltf::binary::Glb::from_slice(&bytes).unwrap();
    assert_eq!(glb.bin.unwrap().len(), pts.len() * 16);
}

/// A fresh directory, removed when the guard drops.
fn tempdir() -> tempfile::TempDir {
    tempfile::Builder::new().prefix("d2viz-app-export-").tempdir().unwrap()
}
