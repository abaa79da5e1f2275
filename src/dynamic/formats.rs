//! File formats: Sintel's `.dpt` (depth), `.flo` (Middlebury flow) and `.cam` (camera), mask and
//! picture PNGs, and two safetensors layouts of our own.
//!
//! * `.dpt`: f32 tag 202021.25, i32 width, i32 height, then `W·H` f32 depths, row-major, little endian.
//! * `.flo`: the same header, then `W·H` interleaved `(u, v)` f32. Unknown flow is written as
//!   1e10 and any component above 1e9 in magnitude reads as unknown (Middlebury's convention).
//! * `.cam`: the f32 tag, then the 3×3 intrinsics and the 3×4 world → camera `[R | t]`, f64
//!   row-major.
//! * Mask PNG: 8-bit grey, 255 = set, 0 = not set; any non-zero value reads as set.
//! * **Ground truth** (`d2viz-gt`, [`write_gt`]/[`read_gt`]), keys:
//!   `gt.depth1` `[H1, W1]`, `gt.depth2` `[H2, W2]` f32 camera z (≤ 0 or non-finite = invalid);
//!   `gt.K1`, `gt.K2` `[3, 3]` f64; `gt.world_to_cam1`, `gt.world_to_cam2` `[4, 4]` f64;
//!   `gt.flow12` `[H1, W1, 2]`, optional `gt.flow21` `[H2, W2, 2]`, f32 or f16 (pixels, NaN = unknown);
//!   optional true masks `gt.dyn1`, `gt.dyn2`, `gt.occ1`, `gt.occ2` `[H, W]` u8 (1 = set).
//!   Metadata `format = d2viz-gt/1`.
//! * **SDAP** (`d2viz sdap` output, [`write_sdap`]): `sdap.pts3d_1`, `sdap.pts3d_2_in_1` (the
//!   contract) and `sdap.pts3d_2`, `sdap.pts3d_1_in_2` `[H, W, 3]` f32 (NaN = no target);
//!   `mask.dyn1`, `mask.dyn2`, `mask.occ1`, `mask.occ2` `[H, W]` u8 (1 = set); `sdap.T_21` `[4, 4]` f64.
//!
//! Readers check sizes against the header before allocating and name the file in every error.

use std::collections::HashMap;
use std::path::Path;

use nalgebra::{Isometry3, Matrix3, Matrix4, Vector3};
use safetensors::tensor::{Dtype, TensorView};

use super::camera::{Intrinsics, isometry_from_rt};
use super::map::{FlowMap, Map, Mask, PointMap, ScalarMap, is_finite2};
use super::sdap::{GroundTruth, Sdap};
use crate::error::{Error, Result};

const TAG: f32 = 202021.25;
/// Larger maps are refused (a corrupt header must not allocate gigabytes).
const MAX_PIXELS: usize = 1 << 26;
const UNKNOWN_FLOW: f32 = 1e10;

fn read_all(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| Error::io(path, e))
}

fn write_all(path: &Path, bytes: &[u8]) -> Result<()> {
    std::fs::write(path, bytes).map_err(|e| Error::io(path, e))
}

fn f32_at(b: &[u8], i: usize) -> f32 {
    f32::from_le_bytes([b[i], b[i + 1], b[i + 2], b[i + 3]])
}

/// Validate a `.dpt`/`.flo` header and size; returns (width, height).
fn sintel_header(path: &Path, b: &[u8], channels: usize, kind: &str) -> Result<(usize, usize)> {
    if b.len() < 12 {
        return Err(Error::file(path, format!("too short for a {kind} file ({} bytes)", b.len())));
    }
    let tag = f32_at(b, 0);
    if tag != TAG {
        return Err(Error::file(path, format!("not a {kind} file (tag {tag}, expected {TAG})")));
    }
    let w = i32::from_le_bytes([b[4], b[5], b[6], b[7]]);
    let h = i32::from_le_bytes([b[8], b[9], b[10], b[11]]);
    if w <= 0 || h <= 0 || (w as usize) * (h as usize) > MAX_PIXELS {
        return Err(Error::file(path, format!("bad {kind} size {w}×{h}")));
    }
    let (w, h) = (w as usize, h as usize);
    let want = 12 + w * h * channels * 4;
    if b.len() != want {
        return Err(Error::file(path, format!("{kind} of {w}×{h} needs {want} bytes, the file has {}", b.len())));
    }
    Ok((w, h))
}

fn sintel_bytes(w: usize, h: usize, values: impl Iterator<Item = f32>) -> Vec<u8> {
    let mut out = Vec::with_capacity(12 + w * h * 8);
    out.extend(TAG.to_le_bytes());
    out.extend((w as i32).to_le_bytes());
    out.extend((h as i32).to_le_bytes());
    for v in values {
        out.extend(v.to_le_bytes());
    }
    out
}

pub fn read_dpt(path: &Path) -> Result<ScalarMap> {
    parse_dpt(path, &read_all(path)?)
}

/// [`read_dpt`] on bytes in memory; `path` names them in errors.
pub fn parse_dpt(path: &Path, b: &[u8]) -> Result<ScalarMap> {
    let (w, h) = sintel_header(path, b, 1, ".dpt depth")?;
    let data = (0..w * h).map(|i| f32_at(b, 12 + 4 * i)).collect();
    Map::new(w, h, data)
}

pub fn write_dpt(path: &Path, depth: &ScalarMap) -> Result<()> {
    write_all(path, &sintel_bytes(depth.width, depth.height, depth.data.iter().copied()))
}

pub fn read_flo(path: &Path) -> Result<FlowMap> {
    parse_flo(path, &read_all(path)?)
}

/// [`read_flo`] on bytes in memory.
pub fn parse_flo(path: &Path, b: &[u8]) -> Result<FlowMap> {
    let (w, h) = sintel_header(path, b, 2, ".flo flow")?;
    let data = (0..w * h)
        .map(|i| {
            let v = [f32_at(b, 12 + 8 * i), f32_at(b, 16 + 8 * i)];
            if v.iter().any(|c| !c.is_finite() || c.abs() > 1e9) { [f32::NAN; 2] } else { v }
        })
        .collect();
    Map::new(w, h, data)
}

pub fn write_flo(path: &Path, flow: &FlowMap) -> Result<()> {
    let values = flow.data.iter().flat_map(|v| if is_finite2(v) { *v } else { [UNKNOWN_FLOW; 2] });
    write_all(path, &sintel_bytes(flow.width, flow.height, values))
}

/// A Sintel camera: intrinsics and the world → camera pose.
#[derive(Clone, Debug)]
pub struct SintelCamera {
    pub intrinsics: Matrix3<f64>,
    pub world_to_cam: Isometry3<f64>,
}

impl SintelCamera {
    pub fn k(&self) -> Intrinsics {
        Intrinsics::from_matrix(&self.intrinsics)
    }
}

/// A rotation's determinant, to rounding of the stored matrix (false for NaN).
fn is_rotation_det(det: f64) -> bool {
    (det - 1.0).abs() < 1e-3
}

/// `RᵀR = I` to rounding of the stored matrix: a determinant of 1 alone lets through
/// matrices (e.g. diag(1e6, 1e-6, 1)) whose re-orthonormalisation never converges.
fn is_orthonormal(rot: &Matrix3<f64>) -> bool {
    (rot.transpose() * rot - Matrix3::identity()).iter().all(|v| v.abs() < 1e-3)
}

pub fn read_cam(path: &Path) -> Result<SintelCamera> {
    parse_cam(path, &read_all(path)?)
}

/// [`read_cam`] on bytes in memory.
pub fn parse_cam(path: &Path, b: &[u8]) -> Result<SintelCamera> {
    if b.len() != 4 + 21 * 8 {
        return Err(Error::file(path, format!(".cam needs {} bytes, the file has {}", 4 + 21 * 8, b.len())));
    }
    if f32_at(b, 0) != TAG {
        return Err(Error::file(path, format!("not a .cam file (tag {}, expected {TAG})", f32_at(b, 0))));
    }
    let f = |i: usize| f64::from_le_bytes(b[4 + 8 * i..12 + 8 * i].try_into().expect("8 bytes"));
    let intrinsics = Matrix3::from_fn(|r, c| f(3 * r + c));
    let rt = |r: usize, c: usize| f(9 + 4 * r + c);
    let rot = Matrix3::from_fn(rt);
    let t = Vector3::new(rt(0, 3), rt(1, 3), rt(2, 3));
    let det = rot.determinant();
    if !intrinsics.iter().all(|v| v.is_finite()) || intrinsics[(0, 0)] <= 0.0 || intrinsics[(1, 1)] <= 0.0 {
        return Err(Error::file(path, "intrinsics are not a camera matrix (focal ≤ 0 or not finite)"));
    }
    if !is_rotation_det(det) {
        return Err(Error::file(path, format!("the extrinsic rotation has determinant {det}, expected 1")));
    }
    if !is_orthonormal(&rot) {
        return Err(Error::file(path, "the extrinsic rotation is not orthonormal"));
    }
    let world_to_cam = isometry_from_rt(&rot, &t).ok_or_else(|| Error::file(path, "extrinsics are not finite"))?;
    Ok(SintelCamera { intrinsics, world_to_cam })
}

pub fn write_cam(path: &Path, cam: &SintelCamera) -> Result<()> {
    let mut out = Vec::with_capacity(4 + 21 * 8);
    out.extend(TAG.to_le_bytes());
    for r in 0..3 {
        for c in 0..3 {
            out.extend(cam.intrinsics[(r, c)].to_le_bytes());
        }
    }
    let m = cam.world_to_cam.to_homogeneous();
    for r in 0..3 {
        for c in 0..4 {
            out.extend(m[(r, c)].to_le_bytes());
        }
    }
    write_all(path, &out)
}

pub fn write_mask_png(path: &Path, mask: &Mask) -> Result<()> {
    let bytes: Vec<u8> = mask.data.iter().map(|&b| if b { 255 } else { 0 }).collect();
    image::save_buffer(path, &bytes, mask.width as u32, mask.height as u32, image::ExtendedColorType::L8)
        .map_err(|e| Error::file(path, e.to_string()))
}

pub fn read_mask_png(path: &Path) -> Result<Mask> {
    let img = image::open(path).map_err(|e| Error::file(path, e.to_string()))?.to_luma8();
    let (w, h) = (img.width() as usize, img.height() as usize);
    Map::new(w, h, img.into_raw().into_iter().map(|v| v != 0).collect())
}

pub fn write_rgb_png(path: &Path, width: usize, height: usize, rgb: &[u8]) -> Result<()> {
    if rgb.len() != width * height * 3 {
        return Err(Error::invalid(format!("{width}×{height} RGB needs {} bytes, got {}", width * height * 3, rgb.len())));
    }
    image::save_buffer(path, rgb, width as u32, height as u32, image::ExtendedColorType::Rgb8)
        .map_err(|e| Error::file(path, e.to_string()))
}

/// A tensor to write.
enum Out {
    F32(Vec<usize>, Vec<f32>),
    F16(Vec<usize>, Vec<f32>),
    F64(Vec<usize>, Vec<f64>),
    U8(Vec<usize>, Vec<u8>),
}

fn write_safetensors(path: &Path, entries: Vec<(String, Out)>, format: &str) -> Result<()> {
    let bytes: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = entries
        .into_iter()
        .map(|(k, t)| match t {
            Out::F32(s, v) => (k, Dtype::F32, s, v.iter().flat_map(|x| x.to_le_bytes()).collect()),
            Out::F16(s, v) => (k, Dtype::F16, s, v.iter().flat_map(|x| half::f16::from_f32(*x).to_le_bytes()).collect()),
            Out::F64(s, v) => (k, Dtype::F64, s, v.iter().flat_map(|x| x.to_le_bytes()).collect()),
            Out::U8(s, v) => (k, Dtype::U8, s, v),
        })
        .collect();
    let mut views = Vec::with_capacity(bytes.len());
    for (k, d, s, b) in &bytes {
        views.push((k.clone(), TensorView::new(*d, s.clone(), b).map_err(|e| Error::invalid(format!("`{k}`: {e}")))?));
    }
    let meta = HashMap::from([("format".to_string(), format.to_string())]);
    safetensors::serialize_to_file(views, Some(meta), path).map_err(|e| Error::file(path, e.to_string()))
}

fn points_out(p: &PointMap) -> Out {
    Out::F32(vec![p.height, p.width, 3], p.data.iter().flatten().copied().collect())
}

fn mask_out(m: &Mask) -> Out {
    Out::U8(vec![m.height, m.width], m.data.iter().map(|&b| b as u8).collect())
}

fn matrix_out(m: &Matrix4<f64>) -> Out {
    Out::F64(vec![4, 4], (0..16).map(|i| m[(i / 4, i % 4)]).collect())
}

fn flow_out(f: &FlowMap, half: bool) -> Out {
    let (s, v) = (vec![f.height, f.width, 2], f.data.iter().flatten().copied().collect());
    if half { Out::F16(s, v) } else { Out::F32(s, v) }
}

/// dtype, shape and bytes of a stored tensor.
type RawTensor = (Dtype, Vec<usize>, Vec<u8>);

/// Typed reads of one safetensors file, with errors naming the file and key.
struct StReader {
    path: std::path::PathBuf,
    bytes: Vec<u8>,
}

impl StReader {
    fn from_bytes(path: &Path, bytes: Vec<u8>) -> Result<Self> {
        safetensors::SafeTensors::deserialize(&bytes).map_err(|e| Error::file(path, format!("not a safetensors file: {e}")))?;
        Ok(Self { path: path.to_path_buf(), bytes })
    }

    /// Shape and raw bytes of `key`, `None` when absent.
    fn raw(&self, key: &str) -> Result<Option<RawTensor>> {
        let st = safetensors::SafeTensors::deserialize(&self.bytes).map_err(|e| Error::file(&self.path, e.to_string()))?;
        Ok(st.tensor(key).ok().map(|t| (t.dtype(), t.shape().to_vec(), t.data().to_vec())))
    }

    fn shape_err(&self, key: &str, got: &[usize], want: &str) -> Error {
        Error::file(&self.path, format!("`{key}` has shape {got:?}, expected {want}"))
    }

    fn floats(&self, key: &str) -> Result<Option<(Vec<usize>, Vec<f32>)>> {
        let Some((d, s, b)) = self.raw(key)? else { return Ok(None) };
        let v = match d {
            Dtype::F32 => b.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect(),
            Dtype::F16 => b.chunks_exact(2).map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32()).collect(),
            other => return Err(Error::file(&self.path, format!("`{key}` has dtype {other:?}, expected f32 or f16"))),
        };
        Ok(Some((s, v)))
    }

    fn scalar_map(&self, key: &str) -> Result<Option<ScalarMap>> {
        let Some((s, v)) = self.floats(key)? else { return Ok(None) };
        match s.as_slice() {
            [h, w] => Ok(Some(Map::new(*w, *h, v)?)),
            _ => Err(self.shape_err(key, &s, "[H, W]")),
        }
    }

    fn flow_map(&self, key: &str) -> Result<Option<FlowMap>> {
        let Some((s, v)) = self.floats(key)? else { return Ok(None) };
        match s.as_slice() {
            [h, w, 2] => Ok(Some(Map::new(*w, *h, v.chunks_exact(2).map(|c| [c[0], c[1]]).collect())?)),
            _ => Err(self.shape_err(key, &s, "[H, W, 2]")),
        }
    }

    fn mask(&self, key: &str) -> Result<Option<Mask>> {
        let Some((d, s, b)) = self.raw(key)? else { return Ok(None) };
        if d != Dtype::U8 {
            return Err(Error::file(&self.path, format!("`{key}` has dtype {d:?}, expected u8")));
        }
        match s.as_slice() {
            [h, w] => Ok(Some(Map::new(*w, *h, b.iter().map(|&v| v != 0).collect())?)),
            _ => Err(self.shape_err(key, &s, "[H, W]")),
        }
    }

    fn matrix<const N: usize>(&self, key: &str) -> Result<[[f64; N]; N]> {
        let (d, s, b) = self.raw(key)?.ok_or_else(|| Error::file(&self.path, format!("missing tensor `{key}`")))?;
        if s != [N, N] {
            return Err(self.shape_err(key, &s, &format!("[{N}, {N}]")));
        }
        let v: Vec<f64> = match d {
            Dtype::F64 => b.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes"))).collect(),
            Dtype::F32 => b.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f64).collect(),
            other => return Err(Error::file(&self.path, format!("`{key}` has dtype {other:?}, expected f64 or f32"))),
        };
        Ok(std::array::from_fn(|r| std::array::from_fn(|c| v[r * N + c])))
    }

    fn require<T>(&self, v: Option<T>, key: &str) -> Result<T> {
        v.ok_or_else(|| Error::file(&self.path, format!("missing tensor `{key}`")))
    }
}

/// Ground truth with the optional true masks of the `d2viz-gt` layout.
#[derive(Clone, Debug)]
pub struct GtFile {
    pub gt: GroundTruth,
    pub dyn1: Option<Mask>,
    pub dyn2: Option<Mask>,
    pub occ1: Option<Mask>,
    pub occ2: Option<Mask>,
}

/// Write the `d2viz-gt` layout; `half_flow` stores the flows as f16 (smaller sample assets).
pub fn write_gt(path: &Path, file: &GtFile, half_flow: bool) -> Result<()> {
    let gt = &file.gt;
    let scalar = |m: &ScalarMap| Out::F32(vec![m.height, m.width], m.data.clone());
    let k = |k: &Intrinsics| Out::F64(vec![3, 3], k.matrix().transpose().iter().copied().collect());
    let mut e = vec![
        ("gt.depth1".to_string(), scalar(&gt.depth1)),
        ("gt.depth2".to_string(), scalar(&gt.depth2)),
        ("gt.K1".to_string(), k(&gt.k1)),
        ("gt.K2".to_string(), k(&gt.k2)),
        ("gt.world_to_cam1".to_string(), matrix_out(&gt.world_to_cam1.to_homogeneous())),
        ("gt.world_to_cam2".to_string(), matrix_out(&gt.world_to_cam2.to_homogeneous())),
        ("gt.flow12".to_string(), flow_out(&gt.flow12, half_flow)),
    ];
    if let Some(b) = &gt.flow21 {
        e.push(("gt.flow21".to_string(), flow_out(b, half_flow)));
    }
    for (name, m) in [("gt.dyn1", &file.dyn1), ("gt.dyn2", &file.dyn2), ("gt.occ1", &file.occ1), ("gt.occ2", &file.occ2)] {
        if let Some(m) = m {
            e.push((name.to_string(), mask_out(m)));
        }
    }
    write_safetensors(path, e, "d2viz-gt/1")
}

fn pose_from_rows(path: &Path, key: &str, m: [[f64; 4]; 4]) -> Result<Isometry3<f64>> {
    let rot = Matrix3::from_fn(|r, c| m[r][c]);
    let t = Vector3::new(m[0][3], m[1][3], m[2][3]);
    if m[3] != [0.0, 0.0, 0.0, 1.0] || !is_rotation_det(rot.determinant()) || !is_orthonormal(&rot) {
        return Err(Error::file(path, format!("`{key}` is not a rigid transform")));
    }
    isometry_from_rt(&rot, &t).ok_or_else(|| Error::file(path, format!("`{key}` is not finite")))
}

pub fn read_gt(path: &Path) -> Result<GtFile> {
    parse_gt(path, read_all(path)?)
}

/// [`read_gt`] on bytes in memory.
pub fn parse_gt(path: &Path, bytes: Vec<u8>) -> Result<GtFile> {
    let r = StReader::from_bytes(path, bytes)?;
    let depth1 = r.require(r.scalar_map("gt.depth1")?, "gt.depth1")?;
    let depth2 = r.require(r.scalar_map("gt.depth2")?, "gt.depth2")?;
    let k = |key: &str| -> Result<Intrinsics> {
        let m = r.matrix::<3>(key)?;
        let k = Intrinsics::from_matrix(&Matrix3::from_fn(|a, b| m[a][b]));
        if !(k.fx > 0.0 && k.fy > 0.0) {
            return Err(Error::file(path, format!("`{key}` has a focal ≤ 0")));
        }
        Ok(k)
    };
    let gt = GroundTruth {
        k1: k("gt.K1")?,
        k2: k("gt.K2")?,
        world_to_cam1: pose_from_rows(path, "gt.world_to_cam1", r.matrix::<4>("gt.world_to_cam1")?)?,
        world_to_cam2: pose_from_rows(path, "gt.world_to_cam2", r.matrix::<4>("gt.world_to_cam2")?)?,
        flow12: r.require(r.flow_map("gt.flow12")?, "gt.flow12")?,
        flow21: r.flow_map("gt.flow21")?,
        depth1,
        depth2,
    };
    let file = GtFile { dyn1: r.mask("gt.dyn1")?, dyn2: r.mask("gt.dyn2")?, occ1: r.mask("gt.occ1")?, occ2: r.mask("gt.occ2")?, gt };
    let g = &file.gt;
    let sized = |m: &Option<Mask>, d: &ScalarMap, what: &str| m.as_ref().map_or(Ok(()), |m| d.check_size(m, what));
    g.depth1.check_size(&g.flow12, "gt.depth1 vs gt.flow12").map_err(|e| Error::file(path, e.to_string()))?;
    if let Some(b) = &g.flow21 {
        g.depth2.check_size(b, "gt.depth2 vs gt.flow21").map_err(|e| Error::file(path, e.to_string()))?;
    }
    for (m, d, what) in [
        (&file.dyn1, &g.depth1, "gt.dyn1 vs gt.depth1"),
        (&file.occ1, &g.depth1, "gt.occ1 vs gt.depth1"),
        (&file.dyn2, &g.depth2, "gt.dyn2 vs gt.depth2"),
        (&file.occ2, &g.depth2, "gt.occ2 vs gt.depth2"),
    ] {
        sized(m, d, what).map_err(|e| Error::file(path, e.to_string()))?;
    }
    Ok(file)
}

/// Write the `d2viz sdap` output file.
pub fn write_sdap(path: &Path, s: &Sdap) -> Result<()> {
    let e = vec![
        ("sdap.pts3d_1".to_string(), points_out(&s.pts3d_1)),
        ("sdap.pts3d_2_in_1".to_string(), points_out(&s.pts3d_2_in_1)),
        ("sdap.pts3d_2".to_string(), points_out(&s.pts3d_2)),
        ("sdap.pts3d_1_in_2".to_string(), points_out(&s.pts3d_1_in_2)),
        ("mask.dyn1".to_string(), mask_out(&s.dyn1)),
        ("mask.dyn2".to_string(), mask_out(&s.dyn2)),
        ("mask.occ1".to_string(), mask_out(&s.occ1)),
        ("mask.occ2".to_string(), mask_out(&s.occ2)),
        ("sdap.T_21".to_string(), matrix_out(&s.t_21.to_homogeneous())),
    ];
    write_safetensors(path, e, "d2viz-sdap/1")
}
