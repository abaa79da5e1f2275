//! The Export menu: asks where with rfd, then writes with [`crate::export`] (point clouds use
//! the current confidence threshold, as the 3D view shows them).

use std::path::{Path, PathBuf};

use super::scene::Scene;
use super::shell::Session;
use super::state::{AppState, ViewKind};
use crate::export::{self, maps::Map};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ExportKind {
    Ply,
    Glb,
    MapsSafetensors,
    MapsPng,
    ViewsPng,
}

/// Depth and confidence of both views, named `depth1 conf1 depth2 conf2`.
pub fn scene_maps(scene: &Scene) -> Vec<(String, usize, usize, Vec<f32>)> {
    export::maps::prediction_maps(&scene.pred)
}

/// Write every view as `DIR/<view>.png` (offscreen, like `d2viz snapshot`).
pub fn write_views(state: &AppState, dir: &Path, size: [u32; 2]) -> crate::Result<Vec<PathBuf>> {
    let mut copy = AppState::default();
    if let Some(s) = &state.scene {
        copy.set_scene(s.clone());
    }
    copy.settings = state.settings.clone();
    copy.camera = state.camera;
    copy.view2d = state.view2d;
    copy.query = state.query;
    copy.update_query();
    if let Some(d) = &state.dynamic {
        copy.set_dynamic(d.result.clone());
    }
    std::fs::create_dir_all(dir).map_err(|e| crate::Error::io(dir, e))?;
    let imgs = super::headless::render_views(copy, &ViewKind::ALL, size)?;
    imgs.into_iter()
        .map(|(v, img)| {
            let p = dir.join(format!("{}.png", v.name()));
            img.save(&p).map_err(|e| crate::Error::file(&p, e.to_string()))?;
            Ok(p)
        })
        .collect()
}

pub fn export(state: &mut AppState, session: &mut Session, kind: ExportKind) -> Result<(), String> {
    let Some(scene) = state.scene.clone() else { return Err("nothing to export yet".into()) };
    let mut dialog = rfd::FileDialog::new();
    if let Some(d) = &session.export_dir {
        dialog = dialog.set_directory(d);
    }
    let target = match kind {
        ExportKind::Ply => dialog.add_filter("PLY", &["ply"]).set_file_name("cloud.ply").save_file(),
        ExportKind::Glb => dialog.add_filter("GLB", &["glb"]).set_file_name("cloud.glb").save_file(),
        ExportKind::MapsSafetensors => dialog.add_filter("safetensors", &["safetensors"]).set_file_name("maps.safetensors").save_file(),
        ExportKind::MapsPng | ExportKind::ViewsPng => dialog.pick_folder(),
    };
    let Some(path) = target else { return Ok(()) };
    session.export_dir = if path.is_dir() { Some(path.clone()) } else { path.parent().map(Path::to_path_buf) };
    let thr = Some(state.settings.conf_threshold);
    let r = match kind {
        ExportKind::Ply => export::ply::write_ply(&path, &export::prediction_points(&scene.pred, thr)),
        ExportKind::Glb => export::glb::write_glb(&path, &export::prediction_points(&scene.pred, thr)),
        ExportKind::MapsSafetensors | ExportKind::MapsPng => {
            let maps = scene_maps(&scene);
            let refs: Vec<Map<'_>> = maps.iter().map(|(n, w, h, d)| Map { name: n, width: *w, height: *h, data: d }).collect();
            if kind == ExportKind::MapsPng {
                export::maps::write_maps_png16(&path, &refs).map(|_| ())
            } else {
                export::maps::write_maps_safetensors(&path, &refs)
            }
        }
        ExportKind::ViewsPng => write_views(state, &path, [1280, 800]).map(|_| ()),
    };
    r.map_err(|e| e.to_string())
}
