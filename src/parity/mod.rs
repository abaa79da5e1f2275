//! Parity with the upstream PyTorch code: the network's traced intermediates and outputs
//! against the fixture sets in `tests/fixtures/{public,extra}` (their READMEs list every tensor
//! and tolerance). Shared by the parity tests and `d2viz parity`, which runs the same checks
//! from a release binary (the GPU machines have no cargo).
//!
//! How it works: a fixture folder has a `parity.json` manifest naming each case's packed
//! fixture ([`pack`]), the checkpoints to run it with and, for the `extra` set, the exact
//! upstream input crops. A checkpoint may be a hub folder whose `model.safetensors` is rebuilt
//! from a `.pth` by its recipe ([`hub_from_recipe`]): the tree keeps the upstream header and a
//! checksum, not the weights twice. Each tensor is compared elementwise,
//! `|ours - ref| ≤ (1 - 2ρ)(atol + rtol·|ref|)`, with ρ the stored precision of that tensor.

pub mod pack;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::engine::Engine;
use crate::error::{Error, Result};
use crate::model::ForwardOptions;
use crate::prediction::{CrossAttention, Direction, ViewInput};
use crate::tensor::HostTensor;
use pack::{Packed, Tensor, Values};

/// Which fixture set (their tensors and tolerances differ, see the READMEs).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Set {
    Public,
    Extra,
}

/// `(atol, rtol)` of a tensor: the tables of `tests/fixtures/{public,extra}/README.md`.
/// `None` for integer metadata and inputs, which are not compared with a tolerance.
pub fn tolerance(set: Set, name: &str) -> Option<(f32, f32)> {
    let last = name.rsplit('.').next().unwrap_or("");
    if name.starts_with("meta.") || [".pos", ".true_shape", ".query_idx", ".shape", ".img"].iter().any(|s| name.ends_with(s)) {
        return None;
    }
    match set {
        Set::Public => {
            let group = name.rsplit_once('.').map_or(name, |(g, _)| g);
            if name.starts_with("attn.") {
                return match last {
                    "colsum" => Some((2e-4, 1e-4)),
                    "full" | "rowmax" => Some((9e-6, 1e-4)),
                    "headmean_colsum" => Some((3e-5, 1e-4)),
                    "rows" => Some((5e-6, 1e-4)),
                    _ => None,
                };
            }
            if name.starts_with("dpt") {
                return Some(if group.contains(".head.") {
                    (6e-4, 1e-3)
                } else if group.contains("refinenet") {
                    (4e-5, 1e-3)
                } else {
                    (6e-5, 1e-3)
                });
            }
            if name.ends_with(".conf") {
                return Some((3e-3, 1e-3));
            }
            if name.contains("pts3d") {
                return Some((9e-3, 1e-3));
            }
            if name.contains(".dec.") {
                return Some((2e-4, 1e-4));
            }
            match last {
                "dec_embed" => Some((8e-5, 1e-4)),
                "dec_norm" => Some((9e-5, 1e-4)),
                "enc_out" | "patch_embed" => Some((2e-4, 1e-4)),
                _ => None,
            }
        }
        Set::Extra => {
            if name.starts_with("attn.") {
                return match last {
                    "colsum" => Some((1e-4, 1e-4)),
                    "headmean_colsum" => Some((6e-5, 1e-4)),
                    "rowmax" => Some((6e-6, 1e-4)),
                    "rows" => Some((3e-6, 1e-4)),
                    _ => None,
                };
            }
            if name.starts_with("dpt") {
                return Some(if name.contains(".head.") {
                    (4e-4, 1e-3)
                } else if name.contains(".act_postprocess.") {
                    (6e-5, 1e-3)
                } else {
                    (3e-5, 1e-3)
                });
            }
            if name.contains(".conf") {
                return Some(match last {
                    "mean_h" => (2e-2, 1e-3),
                    "mean_w" => (1e-3, 1e-3),
                    _ => (3e-2, 1e-3),
                });
            }
            if name.contains("pts3d") {
                return Some(match last {
                    "mean_h" => (3e-3, 1e-3),
                    "mean_w" => (2e-2, 1e-3),
                    _ => (4e-2, 1e-3),
                });
            }
            if name.contains(".dec.") {
                return Some((1e-4, 1e-4));
            }
            match name.trim_end_matches(".stride5").rsplit('.').next().unwrap_or("") {
                "dec_embed" | "enc_out" => Some((7e-5, 1e-4)),
                "dec_norm" => Some((4e-5, 1e-4)),
                "patch_embed" => Some((6e-5, 1e-4)),
                _ => None,
            }
        }
    }
}

// --- manifests ---------------------------------------------------------------------------------

/// One fixture and how to reproduce it.
#[derive(Clone, Debug, Deserialize)]
pub struct Case {
    /// The packed fixture, relative to the manifest's folder.
    pub fixture: String,
    /// Checkpoints that must reproduce it (`.pth` files or hub folders, relative paths).
    pub models: Vec<String>,
    /// `extra` set: the exact upstream input crops (RGB8 PNG); `public`: the fixture's `viewN.img`.
    #[serde(default)]
    pub views: Option<[String; 2]>,
    /// Fewest tensors a complete check compares.
    pub min_checked: usize,
    /// A loader warning the checkpoint must give (e.g. the missing `dec_blocks2`).
    #[serde(default)]
    pub warning: Option<String>,
}

#[derive(Clone, Debug, Deserialize)]
pub struct Manifest {
    pub set: Set,
    pub cases: Vec<Case>,
    #[serde(skip)]
    pub dir: PathBuf,
}

impl Manifest {
    pub const FILE: &'static str = "parity.json";

    pub fn open(dir: &Path) -> Result<Self> {
        let path = dir.join(Self::FILE);
        let text = std::fs::read_to_string(&path).map_err(|e| Error::io(&path, e))?;
        let mut m: Manifest = serde_json::from_str(&text).map_err(|e| Error::file(&path, e.to_string()))?;
        m.dir = dir.to_path_buf();
        Ok(m)
    }

    pub fn case(&self, fixture_stem: &str) -> Option<&Case> {
        self.cases.iter().find(|c| Path::new(&c.fixture).file_stem().is_some_and(|s| s == fixture_stem))
    }

    /// A model of a case as a path [`crate::checkpoint::open`] takes: hub folders with a recipe
    /// are rebuilt into `cache`.
    pub fn model_path(&self, model: &str, cache: &Path) -> Result<PathBuf> {
        let path = self.dir.join(model);
        if path.join(RECIPE).is_file() { hub_from_recipe(&path, cache) } else { Ok(path) }
    }

    /// The two input views of a case.
    pub fn views(&self, case: &Case, fixture: &Packed) -> Result<(ViewInput, ViewInput)> {
        match &case.views {
            None => {
                let view = |k: &str| -> Result<ViewInput> {
                    let t = fixture.tensors.get(k).ok_or_else(|| Error::invalid(format!("{}: no `{k}`", case.fixture)))?;
                    Ok(ViewInput { img: f32_tensor(k, t)? })
                };
                Ok((view("view1.img")?, view("view2.img")?))
            }
            Some([a, b]) => Ok((view_from_png(&self.dir.join(a))?, view_from_png(&self.dir.join(b))?)),
        }
    }

    /// Run `engine` on a case and compare every tensor of its fixture.
    pub fn check(&self, case: &Case, engine: &Engine) -> Result<Check> {
        let path = self.dir.join(&case.fixture);
        let fixture = Packed::open(&path)?;
        let (v1, v2) = self.views(case, &fixture)?;
        let mut check = match self.set {
            Set::Public => check_public(engine, &fixture, v1, v2)?,
            Set::Extra => check_extra(engine, &fixture, v1, v2)?,
        };
        if let Some(w) = &case.warning
            && !engine.warnings.iter().any(|x| x.contains(w.as_str()))
        {
            check.failures.push(format!("the checkpoint gave no warning about `{w}` ({:?})", engine.warnings));
        }
        if check.checked < case.min_checked {
            check.failures.push(format!("only {} tensors checked, expected at least {}", check.checked, case.min_checked));
        }
        Ok(check)
    }
}

/// A fixture's `viewN.img` from the exact upstream crop stored as an RGB8 PNG.
fn view_from_png(path: &Path) -> Result<ViewInput> {
    let img = image::open(path).map_err(|e| Error::file(path, e.to_string()))?.to_rgb8();
    let (w, h) = (img.width() as usize, img.height() as usize);
    let mut data = vec![0f32; 3 * h * w];
    for (i, px) in img.pixels().enumerate() {
        for c in 0..3 {
            data[c * h * w + i] = crate::preprocess::normalize_u8(px.0[c]);
        }
    }
    Ok(ViewInput { img: HostTensor { shape: vec![1, 3, h, w], data } })
}

fn f32_tensor(name: &str, t: &Tensor) -> Result<HostTensor> {
    match &t.values {
        Values::F32(v) => HostTensor::new(t.shape.clone(), v.clone()),
        Values::I32(_) => Err(Error::invalid(format!("`{name}` is an integer tensor"))),
    }
}

fn ints(t: &Tensor) -> Vec<i64> {
    match &t.values {
        Values::I32(v) => v.iter().map(|&x| x as i64).collect(),
        Values::F32(v) => v.iter().map(|&x| x as i64).collect(),
    }
}

// --- hub folders rebuilt from a .pth ---------------------------------------------------------------

/// The recipe file in a hub folder: `{from, len, crc32, header}` — the `.pth` holding the
/// weights (relative to the folder), the rebuilt file's length and CRC-32, and the upstream
/// safetensors header (its JSON text) whose tensors are filled in from the `.pth` by name.
pub const RECIPE: &str = "model.safetensors.recipe.json";

#[derive(Debug, Deserialize, serde::Serialize)]
pub struct Recipe {
    pub from: String,
    pub len: u64,
    pub crc32: u32,
    pub header: String,
}

/// One tensor of a safetensors header.
#[derive(Deserialize)]
struct HeaderEntry {
    dtype: String,
    shape: Vec<usize>,
    data_offsets: (usize, usize),
}

/// The bytes of a safetensors file with `header` (JSON text) whose tensors come from `ckpt`.
pub fn rebuild_safetensors(header: &str, ckpt: &crate::checkpoint::Checkpoint) -> Result<Vec<u8>> {
    let bad = |why: String| Error::invalid(format!("recipe header: {why}"));
    let entries: HashMap<String, serde_json::Value> = serde_json::from_str(header).map_err(|e| bad(e.to_string()))?;
    let mut tensors = Vec::new();
    for (name, v) in entries {
        if name != "__metadata__" {
            let e: HeaderEntry = serde_json::from_value(v).map_err(|e| bad(format!("`{name}`: {e}")))?;
            tensors.push((name, e));
        }
    }
    let data_len = tensors.iter().map(|(_, e)| e.data_offsets.1).max().unwrap_or(0);
    let start = 8 + header.len();
    let mut out = vec![0u8; start + data_len];
    out[..8].copy_from_slice(&(header.len() as u64).to_le_bytes());
    out[8..start].copy_from_slice(header.as_bytes());
    for (name, e) in &tensors {
        if e.dtype != "F32" {
            return Err(bad(format!("`{name}` is {}, only F32 is rebuilt", e.dtype)));
        }
        let t = ckpt.tensors.get(name).ok_or_else(|| bad(format!("`{name}` is not in the .pth")))?;
        if t.shape() != e.shape.as_slice() {
            return Err(bad(format!("`{name}`: shape {:?} in the .pth, {:?} in the header", t.shape(), e.shape)));
        }
        let bytes: Vec<u8> = t.values().iter().flat_map(|v| v.to_le_bytes()).collect();
        let (a, b) = e.data_offsets;
        if a > b || b - a != bytes.len() {
            return Err(bad(format!("`{name}`: bytes {a}..{b} for {} values", bytes.len() / 4)));
        }
        out[start + a..start + b].copy_from_slice(&bytes);
    }
    Ok(out)
}

/// Write `bytes` to `path` through a temporary file and a rename (parallel tests may ask for
/// the same file at once).
fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = path.with_extension(format!("tmp{}.{:?}", std::process::id(), std::thread::current().id()).replace(['(', ')'], ""));
    std::fs::write(&tmp, bytes).map_err(|e| Error::io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
}

/// A hub folder with a recipe, rebuilt under `cache` (once: the result is kept under its
/// checksum) and checked byte for byte against the recipe's length and CRC-32.
pub fn hub_from_recipe(dir: &Path, cache: &Path) -> Result<PathBuf> {
    let recipe_path = dir.join(RECIPE);
    let text = std::fs::read_to_string(&recipe_path).map_err(|e| Error::io(&recipe_path, e))?;
    let recipe: Recipe = serde_json::from_str(&text).map_err(|e| Error::file(&recipe_path, e.to_string()))?;
    let name = dir.file_name().map_or("hub".into(), |n| n.to_string_lossy().into_owned());
    let out = cache.join(format!("{name}-{:08x}", recipe.crc32));
    let weights = out.join("model.safetensors");
    if std::fs::metadata(&weights).is_ok_and(|m| m.len() == recipe.len) {
        return Ok(out);
    }
    std::fs::create_dir_all(&out).map_err(|e| Error::io(&out, e))?;
    let ckpt = crate::checkpoint::open(&dir.join(&recipe.from).to_string_lossy())?;
    let bytes = rebuild_safetensors(&recipe.header, &ckpt).map_err(|e| Error::file(&recipe_path, e.to_string()))?;
    let crc = crc32fast::hash(&bytes);
    if bytes.len() as u64 != recipe.len || crc != recipe.crc32 {
        return Err(Error::file(
            &recipe_path,
            format!("rebuilt {} bytes with CRC-32 {crc:08x}, the recipe says {} bytes, {:08x}", bytes.len(), recipe.len, recipe.crc32),
        ));
    }
    for entry in std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?.flatten() {
        let p = entry.path();
        if p.is_file() && p.file_name().is_some_and(|n| n != RECIPE) {
            let bytes = std::fs::read(&p).map_err(|e| Error::io(&p, e))?;
            write_atomic(&out.join(entry.file_name()), &bytes)?;
        }
    }
    write_atomic(&weights, &bytes)?;
    Ok(out)
}

/// A packed fixture as a plain safetensors file under `cache` (written once, named after the
/// packed file's checksum): for the tests that open a fixture as a prediction or input file.
pub fn unpacked(packed: &Path, cache: &Path) -> Result<PathBuf> {
    let bytes = std::fs::read(packed).map_err(|e| Error::io(packed, e))?;
    let stem = packed.file_stem().map_or("fixture".into(), |s| s.to_string_lossy().into_owned());
    let out = cache.join(format!("{stem}-{:08x}.safetensors", crc32fast::hash(&bytes)));
    if out.is_file() {
        return Ok(out);
    }
    std::fs::create_dir_all(cache).map_err(|e| Error::io(cache, e))?;
    let plain = Packed::from_bytes(&bytes).and_then(|p| p.to_safetensors()).map_err(|e| Error::file(packed, e.to_string()))?;
    write_atomic(&out, &plain)?;
    Ok(out)
}

// --- the checks -----------------------------------------------------------------------------------

/// The outcome of one fixture on one engine.
#[derive(Clone, Debug, Default)]
pub struct Check {
    pub checked: usize,
    /// The tensor closest to its tolerance and how much of it it used (1 = at the tolerance).
    pub worst: Option<(String, f64)>,
    /// One line per tensor out of tolerance (or missing).
    pub failures: Vec<String>,
}

impl Check {
    pub fn passed(&self) -> bool {
        self.failures.is_empty()
    }

    fn fail(&mut self, msg: String) {
        self.failures.push(msg);
    }

    /// Compare `ours` with the fixture's `name` within its tolerance.
    fn compare(&mut self, set: Set, name: &str, ours: &[f32], reference: &Tensor) {
        let Some((atol, rtol)) = tolerance(set, name) else {
            return self.fail(format!("{name}: no tolerance for this tensor"));
        };
        let Values::F32(want) = &reference.values else { return self.fail(format!("{name}: an integer tensor")) };
        self.checked += 1;
        if ours.len() != want.len() {
            return self.fail(format!("{name}: {} values, the fixture has {}", ours.len(), want.len()));
        }
        // never looser than the README against the exact upstream value (see the module doc)
        let shrink = 1.0 - 2.0 * reference.rho as f32;
        let (atol, rtol) = (atol * shrink, rtol * shrink);
        let mut worst = (0usize, 0f64);
        for (i, (&a, &r)) in ours.iter().zip(want).enumerate() {
            let used = ((a - r).abs() / (atol + rtol * r.abs())) as f64;
            if !(used <= worst.1) {
                worst = (i, if used.is_nan() { f64::INFINITY } else { used });
            }
        }
        if worst.1 > 1.0 {
            let i = worst.0;
            self.fail(format!(
                "{name}: element {i} is {} but the fixture has {} (|diff| {:.3e} > atol {atol:.2e} + rtol {rtol:.2e}·|ref|)",
                ours[i],
                want[i],
                (ours[i] - want[i]).abs()
            ));
        }
        if self.worst.as_ref().is_none_or(|(_, w)| worst.1 > *w) {
            self.worst = Some((name.to_string(), worst.1));
        }
    }

    fn compare_ints(&mut self, name: &str, ours: &[i64], reference: &Tensor) {
        self.checked += 1;
        if ours != ints(reference).as_slice() {
            self.fail(format!("{name}: {ours:?}, the fixture has {:?}", ints(reference)));
        }
    }
}

/// The fixtures' summary of a `[1, C, H, W]` stage: `(shape, mean_hw [C], crop_tl [C,c,c],
/// crop_br [C,c,c])` with `c = min(8, H, W)`.
pub fn stage_summary(t: &HostTensor) -> Option<(Vec<i64>, Vec<f32>, Vec<f32>, Vec<f32>)> {
    let [1, c, h, w] = t.shape[..] else { return None };
    let k = 8.min(h).min(w);
    let mut mean = Vec::with_capacity(c);
    let mut tl = Vec::with_capacity(c * k * k);
    let mut br = Vec::with_capacity(c * k * k);
    for ch in 0..c {
        let plane = &t.data[ch * h * w..(ch + 1) * h * w];
        mean.push((plane.iter().map(|&v| v as f64).sum::<f64>() / (h * w) as f64) as f32);
        for y in 0..k {
            tl.extend_from_slice(&plane[y * w..y * w + k]);
        }
        for y in h - k..h {
            br.extend_from_slice(&plane[y * w + w - k..y * w + w]);
        }
    }
    Some((t.shape.iter().map(|&d| d as i64).collect(), mean, tl, br))
}

/// `colsum` [L,H,Nk], `rowmax` [L,H,Nq], `headmean_colsum` [L,Nk] over all queries.
pub fn attention_summary(att: &CrossAttention, dir: Direction, what: &str) -> Result<Vec<f32>> {
    let (nq, nk, heads) = (att.num_queries(dir), att.num_keys(dir), att.heads);
    let mut out = Vec::new();
    for l in 0..att.num_layers() {
        let mut mean_col = vec![0f64; nk];
        for h in 0..heads {
            let mut col = vec![0f64; nk];
            let mut rowmax = Vec::with_capacity(nq);
            for q in 0..nq {
                let row = att.row(dir, l, h, q)?;
                rowmax.push(row.iter().copied().fold(f32::MIN, f32::max));
                for (c, &v) in col.iter_mut().zip(&row) {
                    *c += v as f64;
                }
            }
            for (m, &c) in mean_col.iter_mut().zip(&col) {
                *m += c / heads as f64;
            }
            match what {
                "colsum" => out.extend(col.iter().map(|&v| v as f32)),
                "rowmax" => out.extend(rowmax),
                _ => {}
            }
        }
        if what == "headmean_colsum" {
            out.extend(mean_col.iter().map(|&v| v as f32));
        }
    }
    Ok(out)
}

struct Run {
    trace: HashMap<String, HostTensor>,
    att: CrossAttention,
    pred: crate::prediction::Prediction,
}

fn run(engine: &Engine, v1: ViewInput, v2: ViewInput) -> Result<Run> {
    let opts = ForwardOptions { keep_attention: true, trace: true, ..Default::default() };
    let out = engine.forward(&v1.img, &v2.img, &opts)?;
    let trace = out.trace.iter().cloned().collect();
    let att = out.attention.clone().ok_or_else(|| Error::invalid("the forward pass kept no attention"))?;
    let pred = engine.prediction(v1, v2, out)?;
    Ok(Run { trace, att, pred })
}

impl Run {
    fn pred_tensor(&self, name: &str) -> Option<&HostTensor> {
        Some(match name {
            "pred1.pts3d" => &self.pred.pts3d1,
            "pred1.conf" => &self.pred.conf1,
            "pred2.pts3d_in_other_view" => &self.pred.pts3d2,
            "pred2.conf" => &self.pred.conf2,
            _ => return None,
        })
    }

    /// Stage summaries (`.shape`, `.mean_hw`, `.crop_tl`, `.crop_br`); false if `name` is none.
    fn stage(&self, set: Set, name: &str, reference: &Tensor, check: &mut Check) -> bool {
        let part = ["shape", "mean_hw", "crop_tl", "crop_br"].into_iter().find_map(|p| name.strip_suffix(&format!(".{p}")).map(|s| (s, p)));
        let Some((stage, part)) = part else { return false };
        let Some((shape, mean, tl, br)) = self.trace.get(stage).and_then(stage_summary) else {
            check.fail(format!("{name}: stage {stage} not traced"));
            return true;
        };
        match part {
            "shape" => check.compare_ints(name, &shape, reference),
            "mean_hw" => check.compare(set, name, &mean, reference),
            "crop_tl" => check.compare(set, name, &tl, reference),
            _ => check.compare(set, name, &br, reference),
        }
        true
    }

    /// Attention tensors against rows recomputed from the kept q/k; false if `name` is none.
    fn attention(&self, set: Set, name: &str, fixture: &Packed, check: &mut Check) -> Result<bool> {
        let Some(rest) = name.strip_prefix("attn.") else { return Ok(false) };
        let reference = &fixture.tensors[name];
        let (tag, what) = rest.split_once('.').unwrap_or((rest, ""));
        let dir = match tag {
            "1to2" => Direction::OneToTwo,
            "2to1" => Direction::TwoToOne,
            _ => {
                check.fail(format!("{name}: unknown attention direction"));
                return Ok(true);
            }
        };
        let ours = match what {
            "query_idx" => return Ok(true),
            "rows" => {
                let qk = format!("attn.{tag}.query_idx");
                let Some(q) = fixture.tensors.get(&qk) else {
                    check.fail(format!("{name}: no {qk}"));
                    return Ok(true);
                };
                let q: Vec<usize> = ints(q).into_iter().map(|v| usize::try_from(v).unwrap_or(usize::MAX)).collect();
                self.att.rows(dir, &q)?.data
            }
            "full" => self.att.rows(dir, &(0..self.att.num_queries(dir)).collect::<Vec<_>>())?.data,
            "colsum" | "rowmax" | "headmean_colsum" => attention_summary(&self.att, dir, what)?,
            _ => {
                check.fail(format!("{name}: unknown attention tensor"));
                return Ok(true);
            }
        };
        check.compare(set, name, &ours, reference);
        Ok(true)
    }
}

/// The `public` set: every tensor full size (DPT stages summarised).
pub fn check_public(engine: &Engine, fixture: &Packed, v1: ViewInput, v2: ViewInput) -> Result<Check> {
    let r = run(engine, v1, v2)?;
    let mut check = Check::default();
    for (name, reference) in &fixture.tensors {
        if r.stage(Set::Public, name, reference, &mut check) || r.attention(Set::Public, name, fixture, &mut check)? {
            continue;
        }
        if name == "meta.encoder_batched" || name.ends_with(".pos") || name.ends_with(".true_shape") || name.ends_with(".img") {
            // inputs and integer metadata: the inputs are the fixture's own; positions and
            // true shapes are checked by the preprocessing tests and the token grid
            continue;
        }
        if let Some(t) = r.trace.get(name) {
            check.compare(Set::Public, name, &t.data, reference);
        } else if let Some(t) = r.pred_tensor(name) {
            if t.shape != reference.shape {
                check.fail(format!("{name}: shape {:?}, the fixture has {:?}", t.shape, reference.shape));
            } else {
                check.compare(Set::Public, name, &t.data, reference);
            }
        } else {
            check.fail(format!("{name}: not produced by the engine"));
        }
    }
    Ok(check)
}

/// Every `s`-th token `[1, ceil(N/s), C]` of a `[1, N, C]` tensor.
fn token_stride(t: &HostTensor, s: usize) -> Vec<f32> {
    let c = t.shape[2];
    t.data.chunks(c).step_by(s).flatten().copied().collect()
}

/// `[1, H, W(, 3)]` → pixels (s·i, s·j).
fn pixel_stride(t: &HostTensor, s: usize) -> Vec<f32> {
    let (h, w) = (t.shape[1], t.shape[2]);
    let ch = t.shape.get(3).copied().unwrap_or(1);
    let mut out = Vec::new();
    for y in (0..h).step_by(s) {
        for x in (0..w).step_by(s) {
            out.extend_from_slice(&t.data[(y * w + x) * ch..(y * w + x + 1) * ch]);
        }
    }
    out
}

/// Mean over W (`[1, H(, 3)]`) or over H (`[1, W(, 3)]`), in f64 like the fixture's torch mean.
fn pixel_mean(t: &HostTensor, over_w: bool) -> Vec<f32> {
    let (h, w) = (t.shape[1], t.shape[2]);
    let ch = t.shape.get(3).copied().unwrap_or(1);
    let (outer, inner) = if over_w { (h, w) } else { (w, h) };
    let mut out = Vec::with_capacity(outer * ch);
    for o in 0..outer {
        for c in 0..ch {
            let sum: f64 = (0..inner)
                .map(|i| {
                    let (y, x) = if over_w { (o, i) } else { (i, o) };
                    t.data[(y * w + x) * ch + c] as f64
                })
                .sum();
            out.push((sum / inner as f64) as f32);
        }
    }
    out
}

/// The `extra` set: large tensors subsampled (`.stride5` tokens, `.strideS` pixels,
/// `mean_h`/`mean_w` over every pixel), inputs from the exact upstream crops.
pub fn check_extra(engine: &Engine, fixture: &Packed, v1: ViewInput, v2: ViewInput) -> Result<Check> {
    let mut check = Check::default();
    for (tag, v) in [("view1", &v1), ("view2", &v2)] {
        let key = format!("{tag}.true_shape");
        match fixture.tensors.get(&key) {
            Some(t) => check.compare_ints(&key, &[v.height() as i64, v.width() as i64], t),
            None => check.fail(format!("{key}: missing")),
        }
    }
    let meta = |k: &str| fixture.tensors.get(k).and_then(|t| ints(t).first().copied()).and_then(|v| usize::try_from(v).ok());
    let token_s = meta("meta.token_stride").unwrap_or(1);
    let Some(pred_s) = meta("meta.pred_stride").filter(|&s| s > 0) else {
        return Err(Error::invalid("extra fixture without meta.pred_stride"));
    };
    let r = run(engine, v1, v2)?;
    for (name, reference) in &fixture.tensors {
        if name.starts_with("meta.") || name.ends_with(".pos") || name.ends_with(".true_shape") || name.ends_with(".query_idx") {
            continue; // integer metadata; crops checked above, positions by the token grid
        }
        if r.stage(Set::Extra, name, reference, &mut check) || r.attention(Set::Extra, name, fixture, &mut check)? {
            continue;
        }
        if name.starts_with("pred") {
            let (base, how) = name.rsplit_once('.').unwrap_or((name, ""));
            let Some(t) = r.pred_tensor(base) else {
                check.fail(format!("{name}: unknown prediction"));
                continue;
            };
            let ours = match how {
                "mean_w" => pixel_mean(t, true),
                "mean_h" => pixel_mean(t, false),
                s if s == format!("stride{pred_s}") => pixel_stride(t, pred_s),
                _ => {
                    check.fail(format!("{name}: unknown prediction summary"));
                    continue;
                }
            };
            check.compare(Set::Extra, name, &ours, reference);
            continue;
        }
        let base = name.trim_end_matches(&format!(".stride{token_s}"));
        match r.trace.get(base) {
            Some(t) if t.shape.len() == 3 => check.compare(Set::Extra, name, &token_stride(t, token_s.max(1)), reference),
            _ => check.fail(format!("{name}: {base} not traced")),
        }
    }
    Ok(check)
}
