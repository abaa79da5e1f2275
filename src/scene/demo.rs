//! The folder the D²USt3R / MonST3R demo writes per run, read as an aligned sequence and written
//! from one (`reconstruct`/`align --layout monst3r`, into `monst3r/` beside our own files, whose
//! `pred_traj.txt` is in the other quaternion order):
//!
//! | file | what |
//! |---|---|
//! | `pred_traj.txt` | per frame `t x y z qw qx qy qz`, camera → world (w first) |
//! | `pred_intrinsics.txt` | per frame the 3×3 K row by row |
//! | `frame_%04d.npy` | depth (camera z), float32 `[H, W]`, network resolution |
//! | `frame_%04d.png` | the frame's RGB at the same size |
//! | `conf_%d.npy` | the aligned confidence, float32 `[H, W]` |
//! | `init_conf_%d.npy` | the initial confidence (read by nobody here; we do not write it) |
//! | `dynamic_mask_%d.png` | 0/255 per frame (optional; all frames or none) |
//!
//! Files are numbered by position `0..N` in `pred_traj.txt`; `t` is the frame's index. Points are
//! the depth through K and the pose (as [`AlignedScene::pts3d`]); K's principal point is in
//! upstream's pixel convention (pixel centres at integer coordinates), which is ours.

use std::path::Path;

use super::align::AlignedScene;
use super::export::atomic_bytes;
use super::npy::{npy_f32_bytes, read_npy};
use super::pairs::FrameImage;
use super::traj::{QuatOrder, intrinsics_text, read_intrinsics, read_traj, traj_text};
use crate::dynamic::formats::{read_mask_png, write_mask_png, write_rgb_png};
use crate::dynamic::ScalarMap;
use crate::error::{Error, Result};

/// Whether `dir` is a demo folder: `pred_traj.txt` and `frame_0000.npy`, no `scene.safetensors`.
pub fn is_demo_dir(dir: &Path) -> bool {
    dir.join("pred_traj.txt").is_file() && dir.join("frame_0000.npy").is_file() && !dir.join("scene.safetensors").is_file()
}

fn float_map(path: &Path, size: Option<(usize, usize)>) -> Result<ScalarMap> {
    let (w, h, data) = read_npy(path)?.into_f32_map(path)?;
    if let Some((ew, eh)) = size.filter(|&s| s != (w, h)) {
        return Err(Error::file(path, format!("is {w}×{h}, the frame's depth {ew}×{eh}")));
    }
    ScalarMap::new(w, h, data)
}

/// A demo folder as an aligned scene; `order` is the quaternion order of its `pred_traj.txt`.
pub fn read_demo(dir: &Path, order: QuatOrder) -> Result<AlignedScene> {
    let traj_path = dir.join("pred_traj.txt");
    let traj = read_traj(&traj_path, order)?;
    let k_path = dir.join("pred_intrinsics.txt");
    let ks = read_intrinsics(&k_path)?;
    if ks.len() != traj.len() {
        return Err(Error::file(&k_path, format!("has {} lines, pred_traj.txt {} (one per frame)", ks.len(), traj.len())));
    }
    let with_masks = dir.join("dynamic_mask_0.png").is_file();
    let mut scene = AlignedScene { frames: Vec::new(), cam_to_world: Vec::new(), focal: Vec::new(), pp: Vec::new(), depth: Vec::new(), conf: Vec::new(), dynamic: with_masks.then(Vec::new) };
    for (n, ((index, pose), k)) in traj.into_iter().zip(ks).enumerate() {
        if (k.fx - k.fy).abs() > 1e-4 * k.fx.abs() {
            return Err(Error::file(&k_path, format!("line {}: fx {} ≠ fy {}; a scene has one focal per frame", n + 1, k.fx, k.fy)));
        }
        let depth = float_map(&dir.join(format!("frame_{n:04}.npy")), None)?;
        let size = (depth.width, depth.height);
        let conf = float_map(&dir.join(format!("conf_{n}.npy")), Some(size))?;
        let rgb_path = dir.join(format!("frame_{n:04}.png"));
        let img = image::open(&rgb_path).map_err(|e| Error::file(&rgb_path, e.to_string()))?.to_rgb8();
        if (img.width() as usize, img.height() as usize) != size {
            return Err(Error::file(&rgb_path, format!("is {}×{}, the frame's depth {}×{}", img.width(), img.height(), size.0, size.1)));
        }
        if let Some(masks) = &mut scene.dynamic {
            let p = dir.join(format!("dynamic_mask_{n}.png"));
            if !p.is_file() {
                return Err(Error::file(&p, "missing (dynamic_mask_0.png exists: every frame needs its mask)"));
            }
            let m = read_mask_png(&p)?;
            if (m.width, m.height) != size {
                return Err(Error::file(&p, format!("is {}×{}, the frame's depth {}×{}", m.width, m.height, size.0, size.1)));
            }
            masks.push(m);
        }
        scene.frames.push(FrameImage { name: format!("frame_{n:04}"), index, width: size.0, height: size.1, rgb: img.into_raw().into() });
        scene.cam_to_world.push(pose);
        scene.focal.push(k.fx);
        scene.pp.push([k.cx, k.cy]);
        scene.depth.push(depth);
        scene.conf.push(conf);
    }
    Ok(scene)
}

/// Write `scene` into `dir` (created) as the demo lays it out; returns the files, relative to `dir`.
pub fn write_demo(dir: &Path, scene: &AlignedScene) -> Result<Vec<String>> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let mut files = Vec::new();
    let mut put = |rel: String, bytes: &[u8]| -> Result<()> {
        atomic_bytes(&dir.join(&rel), bytes)?;
        files.push(rel);
        Ok(())
    };
    let indices: Vec<usize> = scene.frames.iter().map(|f| f.index).collect();
    put("pred_traj.txt".into(), traj_text(&scene.cam_to_world, &indices, QuatOrder::Wxyz).as_bytes())?;
    let ks: Vec<_> = (0..scene.num_frames()).map(|n| scene.intrinsics(n)).collect();
    put("pred_intrinsics.txt".into(), intrinsics_text(&ks).as_bytes())?;
    for n in 0..scene.num_frames() {
        let (d, c) = (&scene.depth[n], &scene.conf[n]);
        put(format!("frame_{n:04}.npy"), &npy_f32_bytes(&[d.height, d.width], &d.data))?;
        put(format!("conf_{n}.npy"), &npy_f32_bytes(&[c.height, c.width], &c.data))?;
    }
    for (n, f) in scene.frames.iter().enumerate() {
        let rel = format!("frame_{n:04}.png");
        super::export::atomic(&dir.join(&rel), |tmp| write_rgb_png(tmp, f.width, f.height, &f.rgb))?;
        files.push(rel);
    }
    if let Some(masks) = &scene.dynamic {
        for (n, m) in masks.iter().enumerate() {
            let rel = format!("dynamic_mask_{n}.png");
            super::export::atomic(&dir.join(&rel), |tmp| write_mask_png(tmp, m))?;
            files.push(rel);
        }
    }
    Ok(files)
}

/// A `reconstruct`/`align` output folder or a demo folder as a scene, with a line saying how its
/// trajectory was read (`order` overrides a demo folder's w-first default).
pub fn read_any(dir: &Path, order: Option<QuatOrder>) -> Result<(AlignedScene, String)> {
    let st = dir.join("scene.safetensors");
    if st.is_file() {
        if order.is_some() {
            return Err(Error::file(dir, "poses come from scene.safetensors (4×4 matrices): --traj-order does not apply"));
        }
        return Ok((super::export::read_scene(&st)?, format!("{}: poses from the cam2world matrices", st.display())));
    }
    if is_demo_dir(dir) {
        let order = order.unwrap_or(QuatOrder::Wxyz);
        let why = if order == QuatOrder::Wxyz { "the demo's order; --traj-order xyzw to change" } else { "as --traj-order says" };
        let note = format!("{}: read as `{}` ({why})", dir.join("pred_traj.txt").display(), order.line_layout());
        return Ok((read_demo(dir, order)?, note));
    }
    Err(Error::file(dir, "neither a `d2viz reconstruct` output (scene.safetensors) nor a MonST3R demo folder (pred_traj.txt, frame_0000.npy)"))
}
