//! The files an aligned scene is written as (`reconstruct --out DIR`, `align --out DIR`):
//!
//! | file | what |
//! |---|---|
//! | `scene.safetensors` | `cam2world [N,4,4]` f64 (OpenCV axes), `focal [N]` f64, `pp [N,2]` f64, `depth [N,H,W]`, `conf [N,H,W]`, `pts3d [N,H,W,3]` f32, `img [N,H,W,3]` u8, `dyn [N,H,W]` u8 (1 = dynamic; when known), `frame_idx [N]` i32; with frames of different sizes the per-frame tensors are `depth.<i>`, `conf.<i>`, … instead; frame names in the metadata (`names`, JSON) |
//! | `pred_traj.txt`, `pred_intrinsics.txt` | TUM trajectory and K per frame ([`super::traj`]) |
//! | `colmap/` | COLMAP text model + `images/` ([`super::colmap`]) |
//! | `scene.glb` | static points of all frames, each frame's dynamic points, camera frusta |
//! | `scene.ply` | the same points: `x y z red green blue confidence frame dynamic` |
//! | `depth/<name>.png` | 16-bit depth, offset and scale in text chunks (`export::png16`) |
//! | `dyn/<name>.png` | dynamic masks (255 = dynamic), when known |
//! | `monst3r/` | with `monst3r`: the MonST3R demo's layout ([`super::demo`]) |
//! | `manifest.json` | written last: the files above, so a complete output can be recognised |
//!
//! Points in the clouds and the COLMAP model are the pixels the confidence filter keeps
//! (after [`super::clean::clean_confidence`] when asked) and a positive depth; the COLMAP model
//! keeps the static ones only, at most `max_colmap_points` (evenly strided). Every file is written
//! to a temporary name and renamed, so a reader never sees a half-written file.

use std::path::{Path, PathBuf};

use nalgebra::Vector3;
use safetensors::tensor::{Dtype, TensorView};

use super::align::AlignedScene;
use super::clean::clean_confidence;
use super::colmap::{ColmapImage, ColmapModel, ColmapPoint};
use crate::export::glb::{Node, nodes_glb};
use crate::export::ply::ply_bytes;
use super::traj::{intrinsics_text, tum_text};
use crate::dynamic::formats::{write_mask_png, write_rgb_png};
use crate::confidence::ConfidenceFilter;
use crate::dynamic::{Mask, ScalarMap};
use crate::error::{Error, Result};

#[derive(Clone, Copy, Debug)]
pub struct ExportOptions {
    /// The points of the clouds and the COLMAP model (upstream's `min_conf_thr`).
    pub confidence: ConfidenceFilter,
    /// Run upstream's `clean_pointcloud` first.
    pub clean: bool,
    pub max_colmap_points: usize,
    /// Also write the MonST3R demo's layout into `monst3r/` (`--layout monst3r`).
    pub monst3r: bool,
}

impl Default for ExportOptions {
    fn default() -> Self {
        Self { confidence: ConfidenceFilter::DEFAULT, clean: false, max_colmap_points: 300_000, monst3r: false }
    }
}

/// The manifest's name; its presence (with every file it lists) marks a complete output.
pub const MANIFEST: &str = "manifest.json";

/// A temporary name beside `path`, keeping its extension (image writers go by it).
fn temp_path(path: &Path) -> PathBuf {
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("out");
    let (stem, ext) = name.rsplit_once('.').unwrap_or((name, ""));
    path.with_file_name(format!(".{stem}.tmp-{}.{ext}", std::process::id()))
}

/// Write through `write` into a temporary file, then rename it to `path`.
pub fn atomic(path: &Path, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let tmp = temp_path(path);
    if let Err(e) = write(&tmp) {
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
}

pub fn atomic_bytes(path: &Path, bytes: &[u8]) -> Result<()> {
    atomic(path, |tmp| std::fs::write(tmp, bytes).map_err(|e| Error::io(tmp, e)))
}

/// Whether `dir` holds a complete output: a manifest whose files all exist.
pub fn is_complete(dir: &Path) -> bool {
    let Ok(text) = std::fs::read_to_string(dir.join(MANIFEST)) else { return false };
    let Ok(v) = serde_json::from_str::<serde_json::Value>(&text) else { return false };
    v.get("files").and_then(|f| f.as_array()).is_some_and(|files| files.iter().all(|f| f.as_str().is_some_and(|f| dir.join(f).is_file())))
}

/// Frame names made unique for file names (a second `img` becomes `img_1`, …).
pub fn unique_names(scene: &AlignedScene) -> Vec<String> {
    let mut seen = std::collections::HashSet::new();
    scene
        .frames
        .iter()
        .enumerate()
        .map(|(k, f)| {
            let clean: String = f.name.chars().map(|c| if c.is_alphanumeric() || "-_.".contains(c) { c } else { '_' }).collect();
            let mut name = if clean.is_empty() { format!("frame_{k:04}") } else { clean };
            if !seen.insert(name.clone()) {
                name = format!("{name}_{k}");
                seen.insert(name.clone());
            }
            name
        })
        .collect()
}

/// A point of the exported clouds.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ScenePoint {
    pub xyz: [f32; 3],
    pub rgb: [u8; 3],
    pub confidence: f32,
    pub frame: u32,
    pub dynamic: bool,
    /// Pixel index in its frame.
    pub pixel: usize,
}

/// The confident points of every frame (see the module doc), frame by frame, row-major.
pub fn scene_points(scene: &AlignedScene, opts: &ExportOptions) -> Vec<ScenePoint> {
    let conf = if opts.clean { clean_confidence(scene, 0.001, 0.0) } else { scene.conf.clone() };
    let mut out = Vec::new();
    for n in 0..scene.num_frames() {
        let pts = scene.pts3d(n);
        let rgb = &scene.frames[n].rgb;
        for (p, x) in pts.data.iter().enumerate() {
            let c = conf[n].data[p];
            let d = scene.depth[n].data[p];
            let keep = opts.confidence.keeps(c) && d > 0.0 && d.is_finite() && x.iter().all(|v| v.is_finite());
            if !keep {
                continue;
            }
            let dynamic = scene.dynamic.as_ref().is_some_and(|m| m[n].data[p]);
            out.push(ScenePoint { xyz: *x, rgb: [rgb[3 * p], rgb[3 * p + 1], rgb[3 * p + 2]], confidence: c, frame: n as u32, dynamic, pixel: p });
        }
    }
    out
}

enum Tensor {
    F64(Vec<usize>, Vec<f64>),
    F32(Vec<usize>, Vec<f32>),
    U8(Vec<usize>, Vec<u8>),
    I32(Vec<usize>, Vec<i32>),
}

/// `scene.safetensors` bytes.
pub fn scene_safetensors(scene: &AlignedScene) -> Result<Vec<u8>> {
    let n = scene.num_frames();
    let same = scene.frames.iter().all(|f| (f.width, f.height) == (scene.frames[0].width, scene.frames[0].height));
    let mut out: Vec<(String, Tensor)> = Vec::new();
    let m: Vec<f64> = scene.cam_to_world.iter().flat_map(|p| p.to_homogeneous().transpose().iter().copied().collect::<Vec<_>>()).collect();
    out.push(("cam2world".into(), Tensor::F64(vec![n, 4, 4], m)));
    out.push(("focal".into(), Tensor::F64(vec![n], scene.focal.clone())));
    out.push(("pp".into(), Tensor::F64(vec![n, 2], scene.pp.iter().flat_map(|p| *p).collect())));
    out.push(("frame_idx".into(), Tensor::I32(vec![n], scene.frames.iter().map(|f| f.index as i32).collect())));
    let pts: Vec<_> = (0..n).map(|f| scene.pts3d(f)).collect();
    type PerFrame<'a> = Box<dyn Fn(usize) -> Tensor + 'a>;
    let mut per_frame: Vec<(&str, PerFrame<'_>)> = vec![
        ("depth", Box::new(|f: usize| Tensor::F32(vec![scene.depth[f].height, scene.depth[f].width], scene.depth[f].data.clone()))),
        ("conf", Box::new(|f: usize| Tensor::F32(vec![scene.conf[f].height, scene.conf[f].width], scene.conf[f].data.clone()))),
        ("pts3d", Box::new(|f: usize| Tensor::F32(vec![pts[f].height, pts[f].width, 3], pts[f].data.iter().flatten().copied().collect()))),
        ("img", Box::new(|f: usize| Tensor::U8(vec![scene.frames[f].height, scene.frames[f].width, 3], scene.frames[f].rgb.to_vec()))),
    ];
    if let Some(d) = &scene.dynamic {
        per_frame.push(("dyn", Box::new(move |f: usize| Tensor::U8(vec![d[f].height, d[f].width], d[f].data.iter().map(|&b| b as u8).collect()))));
    }
    for (key, make) in &per_frame {
        if same {
            let parts: Vec<Tensor> = (0..n).map(make).collect();
            let stacked = match &parts[0] {
                Tensor::F32(s, _) => {
                    Tensor::F32([vec![n], s.clone()].concat(), parts.iter().flat_map(|t| if let Tensor::F32(_, v) = t { v.clone() } else { Vec::new() }).collect())
                }
                Tensor::U8(s, _) => {
                    Tensor::U8([vec![n], s.clone()].concat(), parts.iter().flat_map(|t| if let Tensor::U8(_, v) = t { v.clone() } else { Vec::new() }).collect())
                }
                _ => unreachable!("per-frame tensors are f32 or u8"),
            };
            out.push((key.to_string(), stacked));
        } else {
            for f in 0..n {
                out.push((format!("{key}.{f}"), make(f)));
            }
        }
    }
    let bytes: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = out
        .into_iter()
        .map(|(k, t)| match t {
            Tensor::F64(s, v) => (k, Dtype::F64, s, bytemuck::cast_slice(&v).to_vec()),
            Tensor::F32(s, v) => (k, Dtype::F32, s, bytemuck::cast_slice(&v).to_vec()),
            Tensor::U8(s, v) => (k, Dtype::U8, s, v),
            Tensor::I32(s, v) => (k, Dtype::I32, s, bytemuck::cast_slice(&v).to_vec()),
        })
        .collect();
    let mut views = Vec::with_capacity(bytes.len());
    for (k, d, s, b) in &bytes {
        views.push((k.clone(), TensorView::new(*d, s.clone(), b).map_err(|e| Error::invalid(format!("scene tensor `{k}`: {e}")))?));
    }
    let names: Vec<&str> = scene.frames.iter().map(|f| f.name.as_str()).collect();
    let meta = std::collections::HashMap::from([
        ("format".to_string(), "d2viz-scene".to_string()),
        ("names".to_string(), serde_json::to_string(&names).unwrap_or_default()),
    ]);
    safetensors::serialize(views, Some(meta)).map_err(|e| Error::invalid(format!("scene.safetensors: {e}")))
}

/// Camera frusta as line segments: apex to the four image corners at depth `size`, and the
/// image rectangle.
fn frustum_lines(scene: &AlignedScene, n: usize, size: f64, rgb: [u8; 3]) -> Vec<([f32; 3], [u8; 3])> {
    let k = scene.intrinsics(n);
    let (w, h) = (scene.frames[n].width as f64, scene.frames[n].height as f64);
    let pose = &scene.cam_to_world[n];
    let to_world = |c: Vector3<f64>| {
        let p = pose.transform_point(&c.into());
        [p.x as f32, p.y as f32, p.z as f32]
    };
    let apex = to_world(Vector3::zeros());
    let corners: Vec<[f32; 3]> = [(-0.5, -0.5), (w - 0.5, -0.5), (w - 0.5, h - 0.5), (-0.5, h - 0.5)].iter().map(|&(x, y)| to_world(k.unproject(x, y, size))).collect();
    let mut out = Vec::with_capacity(16);
    for c in 0..4 {
        out.extend([(apex, rgb), (corners[c], rgb), (corners[c], rgb), (corners[(c + 1) % 4], rgb)]);
    }
    out
}

/// A distinct colour per frame (hue wheel).
fn frame_colour(n: usize, total: usize) -> [u8; 3] {
    let h = n as f32 / total.max(1) as f32 * 6.0;
    let x = 1.0 - ((h % 2.0) - 1.0).abs();
    let (r, g, b) = match h as usize {
        0 => (1.0, x, 0.0),
        1 => (x, 1.0, 0.0),
        2 => (0.0, 1.0, x),
        3 => (0.0, x, 1.0),
        4 => (x, 0.0, 1.0),
        _ => (1.0, 0.0, x),
    };
    [(r * 255.0) as u8, (g * 255.0) as u8, (b * 255.0) as u8]
}

/// `scene.glb` bytes: node `static` (every frame's static points), `dynamic_<name>` per frame with
/// dynamic points, `camera_<name>` per frame (its frustum).
pub fn scene_glb(scene: &AlignedScene, points: &[ScenePoint]) -> Result<Vec<u8>> {
    let names = unique_names(scene);
    let n = scene.num_frames();
    let mut nodes = vec![Node { name: "static".into(), ..Default::default() }];
    let mut dynamic: Vec<Node> = names.iter().map(|nm| Node { name: format!("dynamic_{nm}"), ..Default::default() }).collect();
    for p in points {
        let target = if p.dynamic { &mut dynamic[p.frame as usize] } else { &mut nodes[0] };
        target.points.push((p.xyz, p.rgb));
    }
    nodes.extend(dynamic);
    let size = frustum_size(scene);
    for (f, nm) in names.iter().enumerate() {
        nodes.push(Node { name: format!("camera_{nm}"), lines: frustum_lines(scene, f, size, frame_colour(f, n)), ..Default::default() });
    }
    nodes_glb(&nodes)
}

/// Frustum depth: a tenth of the median scene depth.
fn frustum_size(scene: &AlignedScene) -> f64 {
    let mut d: Vec<f32> = scene.depth.iter().flat_map(|m| m.data.iter().copied().step_by(97)).filter(|v| v.is_finite() && *v > 0.0).collect();
    d.sort_by(f32::total_cmp);
    d.get(d.len() / 2).map_or(0.1, |&v| v as f64 * 0.1)
}

/// `scene.ply` bytes.
pub fn scene_ply(points: &[ScenePoint]) -> Vec<u8> {
    let rows = points.iter().map(|p| {
        let [f0, f1, f2, f3] = (p.frame as i32).to_le_bytes();
        (p.xyz, p.rgb, p.confidence, [f0, f1, f2, f3, p.dynamic as u8])
    });
    let comment = "d2viz scene: world frame (OpenCV axes); frame = frame number, dynamic = 1 for moving points";
    ply_bytes(comment, &[("int", "frame"), ("uchar", "dynamic")], rows)
}

/// The COLMAP model of a scene (static confident points, at most `max_points`).
pub fn colmap_model(scene: &AlignedScene, points: &[ScenePoint], max_points: usize) -> ColmapModel {
    let names = unique_names(scene);
    let mut images: Vec<ColmapImage> = (0..scene.num_frames())
        .map(|n| {
            let k = scene.intrinsics(n);
            ColmapImage {
                name: format!("{}.png", names[n]),
                width: scene.frames[n].width,
                height: scene.frames[n].height,
                params: [k.fx, k.fy, k.cx + 0.5, k.cy + 0.5],
                world_to_cam: scene.cam_to_world[n].inverse(),
                points2d: Vec::new(),
            }
        })
        .collect();
    let statics: Vec<&ScenePoint> = points.iter().filter(|p| !p.dynamic).collect();
    let stride = statics.len().div_ceil(max_points.max(1)).max(1);
    let mut out = Vec::new();
    for p in statics.into_iter().step_by(stride) {
        let im = &mut images[p.frame as usize];
        let w = im.width;
        let id = out.len();
        im.points2d.push(((p.pixel % w) as f64 + 0.5, (p.pixel / w) as f64 + 0.5, id));
        out.push(ColmapPoint { xyz: p.xyz.map(|v| v as f64), rgb: p.rgb, track: vec![(p.frame as usize, im.points2d.len() - 1)] });
    }
    ColmapModel { images, points: out }
}

/// Write every output of a scene into `dir` (created), the manifest last. Returns the files
/// written, relative to `dir`.
/// `extra` names files already in `dir` (e.g. kept pair predictions) for the manifest.
pub fn write_scene(dir: &Path, scene: &AlignedScene, opts: &ExportOptions, extra: &[String]) -> Result<Vec<String>> {
    let mkdir = |d: &Path| std::fs::create_dir_all(d).map_err(|e| Error::io(d, e));
    mkdir(dir)?;
    let names = unique_names(scene);
    let mut files: Vec<String> = extra.to_vec();
    let mut put = |rel: &str, bytes: &[u8]| -> Result<()> {
        atomic_bytes(&dir.join(rel), bytes)?;
        files.push(rel.to_string());
        Ok(())
    };
    put("scene.safetensors", &scene_safetensors(scene)?)?;
    let indices: Vec<usize> = scene.frames.iter().map(|f| f.index).collect();
    put("pred_traj.txt", tum_text(&scene.cam_to_world, &indices).as_bytes())?;
    let ks: Vec<_> = (0..scene.num_frames()).map(|n| scene.intrinsics(n)).collect();
    put("pred_intrinsics.txt", intrinsics_text(&ks).as_bytes())?;
    let points = scene_points(scene, opts);
    put("scene.ply", &scene_ply(&points))?;
    put("scene.glb", &scene_glb(scene, &points)?)?;
    let model = colmap_model(scene, &points, opts.max_colmap_points);
    mkdir(&dir.join("colmap/images"))?;
    let mut colmap_files = Vec::new();
    model.write(&dir.join("colmap"), &|p: &Path, b: &[u8]| {
        atomic_bytes(p, b)?;
        Ok(())
    })?;
    colmap_files.extend(["colmap/cameras.txt", "colmap/images.txt", "colmap/points3D.txt"].map(String::from));
    for (n, f) in scene.frames.iter().enumerate() {
        let rel = format!("colmap/images/{}.png", names[n]);
        atomic(&dir.join(&rel), |tmp| write_rgb_png(tmp, f.width, f.height, &f.rgb))?;
        colmap_files.push(rel);
    }
    files.extend(colmap_files);
    mkdir(&dir.join("depth"))?;
    for (n, d) in scene.depth.iter().enumerate() {
        let rel = format!("depth/{}.png", names[n]);
        atomic(&dir.join(&rel), |tmp| crate::export::png16::write_png16(tmp, &d.data, d.width, d.height, "depth"))?;
        files.push(rel);
    }
    if let Some(dynamic) = &scene.dynamic {
        mkdir(&dir.join("dyn"))?;
        for (n, m) in dynamic.iter().enumerate() {
            let rel = format!("dyn/{}.png", names[n]);
            atomic(&dir.join(&rel), |tmp| write_mask_png(tmp, m))?;
            files.push(rel);
        }
    }
    if opts.monst3r {
        files.extend(super::demo::write_demo(&dir.join("monst3r"), scene)?.into_iter().map(|f| format!("monst3r/{f}")));
    }
    let manifest = serde_json::json!({ "format": "d2viz-scene", "frames": scene.num_frames(), "files": files });
    atomic_bytes(&dir.join(MANIFEST), serde_json::to_string_pretty(&manifest).unwrap_or_default().as_bytes())?;
    Ok(files)
}

/// A `scene.safetensors` read back (for checks and round trips): the scene without images' names.
pub fn read_scene(path: &Path) -> Result<AlignedScene> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| Error::file(path, format!("not a safetensors file: {e}")))?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| Error::file(path, e.to_string()))?;
    let names: Vec<String> = meta.metadata().as_ref().and_then(|m| m.get("names")).and_then(|s| serde_json::from_str(s).ok()).unwrap_or_default();
    let get = |k: &str| st.tensor(k).map_err(|_| Error::file(path, format!("missing tensor `{k}`")));
    let f64s = |k: &str, dims: usize| -> Result<(Vec<usize>, Vec<f64>)> {
        let t = get(k)?;
        if t.dtype() != Dtype::F64 || t.shape().len() != dims {
            return Err(Error::file(path, format!("`{k}` is {:?} {:?}, expected f64 with {dims} dims", t.dtype(), t.shape())));
        }
        Ok((t.shape().to_vec(), t.data().chunks_exact(8).map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes"))).collect()))
    };
    let (s, m) = f64s("cam2world", 3)?;
    let n = s[0];
    let cam_to_world = m
        .chunks_exact(16)
        .map(|c| super::similarity::isometry_from_matrix(&nalgebra::Matrix4::from_row_slice(c)).ok_or_else(|| Error::file(path, "`cam2world` is not finite")))
        .collect::<Result<Vec<_>>>()?;
    let focal = f64s("focal", 1)?.1;
    let pp: Vec<[f64; 2]> = f64s("pp", 2)?.1.chunks_exact(2).map(|c| [c[0], c[1]]).collect();
    let idx: Vec<usize> = get("frame_idx")?.data().chunks_exact(4).map(|b| i32::from_le_bytes(b.try_into().expect("4 bytes")) as usize).collect();
    if focal.len() != n || pp.len() != n || idx.len() != n {
        return Err(Error::file(path, format!("`focal`, `pp` and `frame_idx` must have {n} entries (as `cam2world`)")));
    }
    // Per-frame tensors, stacked or `key.<i>`: (shape, bytes), of the dtype the format says.
    type Raw = (Vec<usize>, Vec<u8>);
    let frame = |k: &str, f: usize, dtype: Dtype| -> Result<Option<Raw>> {
        let (t, part) = match st.tensor(k) {
            Ok(t) if t.shape().first() == Some(&n) => (t, Some(f)),
            Ok(t) => return Err(Error::file(path, format!("`{k}` has shape {:?}, expected {n} frames first", t.shape()))),
            Err(_) => match st.tensor(&format!("{k}.{f}")) {
                Ok(t) => (t, None),
                Err(_) => return Ok(None),
            },
        };
        if t.dtype() != dtype {
            return Err(Error::file(path, format!("`{k}` is {:?}, expected {dtype:?}", t.dtype())));
        }
        Ok(Some(match part {
            Some(f) => {
                let per = t.data().len() / n;
                (t.shape()[1..].to_vec(), t.data()[f * per..(f + 1) * per].to_vec())
            }
            None => (t.shape().to_vec(), t.data().to_vec()),
        }))
    };
    let need = |k: &str, f: usize, dtype: Dtype| -> Result<Raw> { frame(k, f, dtype)?.ok_or_else(|| Error::file(path, format!("missing `{k}` of frame {f}"))) };
    let as_f32 = |b: &[u8]| -> Vec<f32> { b.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes"))).collect() };
    let mut frames = Vec::new();
    let (mut depth, mut conf, mut dynamic) = (Vec::new(), Vec::new(), Vec::new());
    for (f, &index) in idx.iter().enumerate() {
        let (ds, db) = need("depth", f, Dtype::F32)?;
        let [h, w] = ds[..] else {
            return Err(Error::file(path, format!("`depth` of frame {f} has shape {ds:?}, expected [H, W]")));
        };
        let sized = |k: &str, (s, b): Raw, want: Vec<usize>| -> Result<Vec<u8>> {
            if s != want {
                return Err(Error::file(path, format!("`{k}` of frame {f} has shape {s:?}, expected {want:?}")));
            }
            Ok(b)
        };
        depth.push(ScalarMap { width: w, height: h, data: as_f32(&db) });
        conf.push(ScalarMap { width: w, height: h, data: as_f32(&sized("conf", need("conf", f, Dtype::F32)?, vec![h, w])?) });
        let rgb = sized("img", need("img", f, Dtype::U8)?, vec![h, w, 3])?;
        frames.push(super::pairs::FrameImage { name: names.get(f).cloned().unwrap_or_else(|| format!("frame_{f:04}")), index, width: w, height: h, rgb: rgb.into() });
        if let Some(raw) = frame("dyn", f, Dtype::U8)? {
            let b = sized("dyn", raw, vec![h, w])?;
            dynamic.push(Mask { width: w, height: h, data: b.iter().map(|&v| v != 0).collect() });
        }
    }
    Ok(AlignedScene { frames, cam_to_world, focal, pp, depth, conf, dynamic: (!dynamic.is_empty()).then_some(dynamic) })
}
