//! The Export menu: asks where with an async dialog ([`super::dialogs`]), then writes with
//! [`crate::export`] on the derived lane (point clouds use the current confidence
//! threshold, as the 3D view shows them).

use std::path::{Path, PathBuf};

use super::dialogs::{DialogRequest, ExportKind, Pick, Purpose};
use crate::pair::PairModel;
use super::state::AppState;
use crate::export::{self, maps::Map};

/// Depth and confidence of both views, named `depth1 conf1 depth2 conf2`.
pub fn scene_maps(scene: &PairModel) -> Vec<(String, usize, usize, Vec<f32>)> {
    export::maps::prediction_maps(&scene.pred)
}

/// Write every view as `DIR/<view>.png` (offscreen, like `d2viz snapshot`).
pub fn write_views(state: &AppState, dir: &Path, size: [u32; 2]) -> crate::Result<Vec<PathBuf>> {
    write_views_of(views_copy(state), dir, size)
}

/// What the views show now, in a state of their own (to render off the UI thread).
pub fn views_copy(state: &AppState) -> AppState {
    let mut copy = AppState::default();
    if let Some(p) = state.doc.pair() {
        copy.set_compared(p.scene.clone(), p.model_b.clone());
    }
    copy.settings = state.settings.clone();
    copy.camera = state.camera;
    copy.view2d = state.view2d;
    copy.query = state.query;
    copy.update_query();
    if let Some(d) = state.doc.dynamic() {
        copy.set_dynamic(d.result.clone());
    }
    if let Some(d) = state.b_dynamic() {
        copy.set_b_dynamic(d.result.clone());
    }
    copy
}

fn write_views_of(copy: AppState, dir: &Path, size: [u32; 2]) -> crate::Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir).map_err(|e| crate::Error::io(dir, e))?;
    let imgs = super::headless::render_views(copy, &super::views::pair_views(), size)?;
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
        ExportKind::FigurePng => save("Export the attention figure (PNG)", "PNG", "png", "figure.png"),
        ExportKind::SequenceOutputs => DialogRequest::new(Purpose::Export(kind), "Folder for the sequence outputs", Pick::Folder).directory(dir),
        ExportKind::SequencePngs => DialogRequest::new(Purpose::Export(kind), "Folder for one PNG per frame", Pick::Folder).directory(dir),
    }
}

/// An export job for the derived lane, with what it needs taken from `state` now; it returns what
/// was written (for a note) or the error.
pub type ExportJob = Box<dyn FnOnce() -> Result<String, String> + Send>;

pub fn job(state: &AppState, kind: ExportKind, path: PathBuf) -> Result<ExportJob, String> {
    if kind.of_sequence() {
        return sequence_job(state, kind, path);
    }
    let Some(scene) = state.doc.scene().cloned() else { return Err("nothing to export yet".into()) };
    let thr = crate::confidence::ConfidenceFilter::above(state.settings.conf_threshold);
    let views = matches!(kind, ExportKind::ViewsPng | ExportKind::FigurePng).then(|| views_copy(state));
    let figure_size = state.settings.compare.figure_size;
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
            ExportKind::SequenceOutputs | ExportKind::SequencePngs => unreachable!("sequence_job"),
            ExportKind::FigurePng => super::headless::render_views(views.expect("made above"), &[super::view_figure::VIEW], figure_size)
                .and_then(|imgs| imgs[0].1.save(&path).map_err(|e| crate::Error::file(&path, e.to_string()))),
        };
        r.map(|()| format!("exported {}", path.display())).map_err(|e| format!("export to {}: {e}", path.display()))
    }))
}

/// The 4D scene as on show now, in a state of its own (to render off the UI thread): the same
/// frame, filter, threshold, camera and settings, no pair.
pub fn sequence_copy(state: &AppState) -> Option<AppState> {
    let seq = state.doc.sequence()?;
    let mut doc = super::document::SequenceDoc::new(seq.data.clone());
    doc.frame = seq.frame;
    doc.show = seq.show;
    doc.conf_percentile = seq.conf_percentile;
    doc.camera = seq.camera;
    doc.show_frusta = seq.show_frusta;
    doc.show_trajectory = seq.show_trajectory;
    Some(AppState { doc: super::document::Document::Sequence(Box::new(doc)), settings: state.settings.clone(), ..AppState::default() })
}

/// Write the 4D scene view at every frame as `DIR/frame_<k>.png` (k from 0, four digits).
pub fn write_sequence_pngs(copy: AppState, dir: &Path, size: [u32; 2]) -> crate::Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir).map_err(|e| crate::Error::io(dir, e))?;
    let n = copy.doc.sequence().map_or(0, |s| s.data.num_frames());
    let frames: Vec<usize> = (0..n).collect();
    super::headless::render_frames(copy, super::view_4d::VIEW, &frames, size)?
        .into_iter()
        .map(|(f, img)| {
            let p = dir.join(format!("frame_{f:04}.png"));
            img.save(&p).map_err(|e| crate::Error::file(&p, e.to_string()))?;
            Ok(p)
        })
        .collect()
}

fn sequence_job(state: &AppState, kind: ExportKind, path: PathBuf) -> Result<ExportJob, String> {
    let Some(seq) = state.doc.sequence() else { return Err("no sequence open".into()) };
    if !seq.data.aligned() {
        return Err("the sequence is not aligned yet: its outputs can be exported once the run has finished".into());
    }
    let data = seq.data.clone();
    let opts = crate::scene::export::ExportOptions { confidence: crate::confidence::ConfidenceFilter::above(seq.threshold(state.settings.conf_threshold)), ..Default::default() };
    let copy = (kind == ExportKind::SequencePngs).then(|| sequence_copy(state)).flatten();
    Ok(Box::new(move || {
        let r = match (kind, copy) {
            (ExportKind::SequencePngs, Some(copy)) => write_sequence_pngs(copy, &path, [1280, 800]).map(|f| f.len()),
            _ => crate::scene::export::write_scene(&path, &data.scene, &opts, &[]).map(|f| f.len()),
        };
        r.map(|n| format!("exported {n} files to {}", path.display())).map_err(|e| format!("export to {}: {e}", path.display()))
    }))
}
