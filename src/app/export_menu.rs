//! The Export menu: asks where with an async dialog ([`super::dialogs`]), then writes with
//! [`crate::export`] on the background runner (point clouds use the current confidence
//! threshold, as the 3D view shows them).

use std::path::{Path, PathBuf};

use super::dialogs::{DialogRequest, Pick, Purpose};
use super::scene::Scene;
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
    write_views_of(views_copy(state), dir, size)
}

/// What the views show now, in a state of their own (to render off the UI thread).
pub fn views_copy(state: &AppState) -> AppState {
    let mut copy = AppState::default();
    if let Some(s) = state.doc.scene() {
        copy.set_scene(s.clone());
    }
    copy.settings = state.settings.clone();
    copy.camera = state.camera;
    copy.view2d = state.view2d;
    copy.query = state.query;
    copy.update_query();
    if let Some(d) = state.doc.dynamic() {
        copy.set_dynamic(d.result.clone());
    }
    copy
}

fn write_views_of(copy: AppState, dir: &Path, size: [u32; 2]) -> crate::Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir).map_err(|e| crate::Error::io(dir, e))?;
    let imgs = super::headless::render_views(copy, ViewKind::ALL, size)?;
    imgs.into_iter()
        .map(|(v, img)| {
            let p = dir.join(format!("{}.png", v.name()));
            img.save(&p).map_err(|e| crate::Error::file(&p, e.to_string()))?;
            Ok(p)
        })
        .collect()
}

/// Where to ask for the target of an export.
pub fn dialog(kind: ExportKind, dir: Option<&Path>) -> DialogRequest {
    let save = |title: &str, filter: &str, ext: &str, name: &str| DialogRequest::new(Purpose::Export(kind), title, Pick::Save(name.into())).filter(filter, &[ext]).directory(dir);
    match kind {
        ExportKind::Ply => save("Export point cloud (PLY)", "PLY", "ply", "cloud.ply"),
        ExportKind::Glb => save("Export point cloud (GLB)", "GLB", "glb", "cloud.glb"),
        ExportKind::MapsSafetensors => save("Export depth & confidence", "safetensors", "safetensors", "maps.safetensors"),
        ExportKind::MapsPng => DialogRequest::new(Purpose::Export(kind), "Folder for depth & confidence PNGs", Pick::Folder).directory(dir),
        ExportKind::ViewsPng => DialogRequest::new(Purpose::Export(kind), "Folder for the views (PNG)", Pick::Folder).directory(dir),
    }
}

/// An export job for the runner, with what it needs taken from `state` now; it returns what
/// was written (for a note) or the error.
pub type ExportJob = Box<dyn FnOnce() -> Result<String, String> + Send>;

pub fn job(state: &AppState, kind: ExportKind, path: PathBuf) -> Result<ExportJob, String> {
    let Some(scene) = state.doc.scene().cloned() else { return Err("nothing to export yet".into()) };
    let thr = Some(state.settings.conf_threshold);
    let views = (kind == ExportKind::ViewsPng).then(|| views_copy(state));
    Ok(Box::new(move || {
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
            ExportKind::ViewsPng => write_views_of(views.expect("made above"), &path, [1280, 800]).map(|_| ()),
        };
        r.map(|()| format!("exported {}", path.display())).map_err(|e| format!("export to {}: {e}", path.display()))
    }))
}
