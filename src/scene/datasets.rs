//! The ground truth of the benchmarks' sequences, with the frames the protocol takes (MonST3R's
//! `datasets_preprocess/prepare_*.py`; `../shared/spec/EVALUATION.md`):
//!
//! | dataset | a sequence's folder | frames | poses | depth (metres) | valid depth |
//! |---|---|---|---|---|---|
//! | `sintel` | `camdata_left/*.cam` and `depth/*.dpt` (or a root with `camdata_left/<seq>/`, `depth/<seq>/`) | all, name order | `.cam` world → camera, inverted | `.dpt` | `0 < gt < 70`, prediction clamped at 70 |
//! | `tum` | `rgb.txt`, `groundtruth.txt` | RGB stamps associated to the truth within 0.02 s (TUM's `associate.py`), then `[::3][:90]` | TUM lines | — | — |
//! | `bonn` | `depth/*.png`, `groundtruth.txt` | `[30:140]` of the sorted depth files and of the truth's lines | TUM lines | 16-bit PNG / 5000 | `0 < gt < 70` |
//! | `kitti` | `proj_depth/groundtruth/image_02/*.png`, or the PNGs themselves | the first 110, name order | — | 16-bit PNG / 256 | `gt > 0` |
//! | `generic` | `groundtruth.txt` (one TUM line per frame), `depth/` (16-bit PNG or `.npy`), optional `dyn/` | all | TUM lines (`--gt-traj-order`) | `.npy` as is; PNG by its d2viz text chunks, else value / `png_scale` | `gt > 0` |
//!
//! Dynamic masks (any dataset): a folder of PNGs, one per frame in name order, non-zero = dynamic.

use std::path::{Path, PathBuf};

use nalgebra::Isometry3;

use super::traj::{QuatOrder, read_stamped};
use crate::dynamic::formats::{read_cam, read_dpt, read_mask_png};
use crate::dynamic::{Mask, ScalarMap};
use crate::error::{Error, Result};

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Dataset {
    Sintel,
    Tum,
    Bonn,
    Kitti,
    Generic,
}

impl Dataset {
    /// Valid ground truth is below this.
    pub fn max_depth(self) -> Option<f32> {
        matches!(self, Dataset::Sintel | Dataset::Bonn).then_some(70.0)
    }

    /// The aligned prediction is clamped at this.
    pub fn clamp_max(self) -> Option<f32> {
        (self == Dataset::Sintel).then_some(70.0)
    }
}

#[derive(Clone, Copy, Debug)]
pub struct TruthOptions {
    /// The quaternion order of `generic`'s `groundtruth.txt`.
    pub gt_order: QuatOrder,
    /// `generic`: a 16-bit PNG's value per metre when it has no d2viz text chunks.
    pub png_scale: f64,
}

/// One sequence's ground truth, frame for frame.
#[derive(Clone, Debug)]
pub struct Truth {
    pub frames: usize,
    pub poses: Option<Vec<Isometry3<f64>>>,
    pub depth: Option<Vec<ScalarMap>>,
    pub dynamic: Option<Vec<Mask>>,
    /// What was read, one line.
    pub note: String,
}

/// Files of `dir` with extension `ext` (any of them), sorted by name.
fn files(dir: &Path, ext: &[&str]) -> Result<Vec<PathBuf>> {
    let mut out: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| Error::io(dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file() && p.extension().and_then(|e| e.to_str()).is_some_and(|e| ext.contains(&e.to_ascii_lowercase().as_str())))
        .collect();
    out.sort();
    if out.is_empty() {
        return Err(Error::file(dir, format!("has no .{} files", ext.join("/."))));
    }
    Ok(out)
}

/// A 16-bit greyscale PNG divided by `scale` (0 stays 0: no depth).
fn png_depth(path: &Path, scale: f64) -> Result<ScalarMap> {
    let img = image::open(path).map_err(|e| Error::file(path, e.to_string()))?;
    if !matches!(img.color(), image::ColorType::L16) {
        return Err(Error::file(path, format!("is {:?}, expected a 16-bit greyscale depth PNG", img.color())));
    }
    let img = img.to_luma16();
    let (w, h) = (img.width() as usize, img.height() as usize);
    ScalarMap::new(w, h, img.into_raw().into_iter().map(|v| (v as f64 / scale) as f32).collect())
}

/// A depth file of `generic`: `.npy` floats, or a PNG (d2viz's own with its offset and scale, else / `scale`).
fn generic_depth(path: &Path, scale: f64) -> Result<ScalarMap> {
    if path.extension().is_some_and(|e| e.eq_ignore_ascii_case("npy")) {
        let (w, h, v) = super::npy::read_npy(path)?.into_f32_map(path)?;
        return ScalarMap::new(w, h, v);
    }
    match crate::export::png16::read_png16(path) {
        Ok((v, w, h)) => ScalarMap::new(w, h, v),
        Err(_) => png_depth(path, scale),
    }
}

/// TUM's `associate.py`: every pair of stamps closer than `max_diff`, closest first, each stamp
/// used once; the matches in time order, as indices into `a` and `b`.
pub fn associate(a: &[f64], b: &[f64], max_diff: f64) -> Vec<(usize, usize)> {
    let mut order: Vec<usize> = (0..b.len()).collect();
    order.sort_by(|&i, &j| b[i].total_cmp(&b[j]));
    let mut cands = Vec::new();
    for (i, &t) in a.iter().enumerate() {
        let lo = order.partition_point(|&j| b[j] <= t - max_diff);
        for &j in order[lo..].iter().take_while(|&&j| b[j] < t + max_diff) {
            if (t - b[j]).abs() < max_diff {
                cands.push(((t - b[j]).abs(), i, j));
            }
        }
    }
    cands.sort_by(|x, y| x.0.total_cmp(&y.0).then(a[x.1].total_cmp(&a[y.1])).then(b[x.2].total_cmp(&b[y.2])));
    let (mut used_a, mut used_b) = (vec![false; a.len()], vec![false; b.len()]);
    let mut out = Vec::new();
    for (_, i, j) in cands {
        if !used_a[i] && !used_b[j] {
            used_a[i] = true;
            used_b[j] = true;
            out.push((i, j));
        }
    }
    out.sort_by(|x, y| a[x.0].total_cmp(&a[y.0]));
    out
}

/// The stamps of a TUM file list (`rgb.txt`: `stamp filename` lines, `#` comments).
fn stamps(path: &Path) -> Result<Vec<f64>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let mut out = Vec::new();
    for (k, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let first = line.split_whitespace().next().unwrap_or("");
        out.push(first.parse::<f64>().map_err(|_| Error::file(path, format!("line {}: `{first}` is not a timestamp", k + 1)))?);
    }
    Ok(out)
}

fn masks(dir: &Path) -> Result<Vec<Mask>> {
    files(dir, &["png"])?.iter().map(|p| read_mask_png(p)).collect()
}

fn need_dir(p: PathBuf, what: &str) -> Result<PathBuf> {
    if p.is_dir() { Ok(p) } else { Err(Error::file(&p, format!("not found ({what})"))) }
}

/// A sequence's ground truth. `dir` is the sequence's folder, or with `name` the dataset's root
/// holding it (see the module doc); `dyn_dir` a folder of dynamic masks.
pub fn read_truth(dataset: Dataset, dir: &Path, name: Option<&str>, dyn_dir: Option<&Path>, opts: &TruthOptions) -> Result<Truth> {
    // A sequence named `x/rgb_90` (as `reconstruct --list` names its outputs) is found as `x` when
    // only that exists below the root.
    let seq = |d: &Path| match name {
        None => d.to_path_buf(),
        Some(n) => Path::new(n).ancestors().filter(|a| !a.as_os_str().is_empty()).map(|a| d.join(a)).find(|p| p.is_dir()).unwrap_or_else(|| d.join(n)),
    };
    let mut t = match dataset {
        Dataset::Sintel => {
            let (cams, depths) = match name {
                Some(n) if dir.join("camdata_left").join(n).is_dir() => (dir.join("camdata_left").join(n), dir.join("depth").join(n)),
                _ => (seq(dir).join("camdata_left"), seq(dir).join("depth")),
            };
            let cams = need_dir(cams, "Sintel's camdata_left")?;
            let poses = files(&cams, &["cam"])?.iter().map(|p| read_cam(p).map(|c| c.world_to_cam.inverse())).collect::<Result<Vec<_>>>()?;
            let depth = match need_dir(depths, "Sintel's depth") {
                Ok(d) => Some(files(&d, &["dpt"])?.iter().map(|p| read_dpt(p)).collect::<Result<Vec<_>>>()?),
                Err(_) => None,
            };
            Truth { frames: poses.len(), note: format!("{}: {} cameras, {} depth maps", cams.display(), poses.len(), depth.as_ref().map_or(0, Vec::len)), poses: Some(poses), depth, dynamic: None }
        }
        Dataset::Tum => {
            let d = need_dir(seq(dir), "a TUM RGB-D sequence folder")?;
            let rgb = stamps(&d.join("rgb.txt"))?;
            let gt = read_stamped(&d.join("groundtruth.txt"), QuatOrder::Xyzw)?;
            let gt_t: Vec<f64> = gt.iter().map(|g| g.0).collect();
            let matches = associate(&rgb, &gt_t, 0.02);
            let poses: Vec<_> = matches.iter().step_by(3).take(90).map(|&(_, j)| gt[j].1).collect();
            let note = format!("{}: {} of {} RGB frames associated within 0.02 s, [::3][:90] → {}", d.display(), matches.len(), rgb.len(), poses.len());
            Truth { frames: poses.len(), poses: Some(poses), depth: None, dynamic: None, note }
        }
        Dataset::Bonn => {
            let mut d = seq(dir);
            if let (Some(n), false) = (name, d.is_dir()) {
                d = dir.join(format!("rgbd_bonn_{n}"));
            }
            let d = need_dir(d, "a Bonn sequence folder")?;
            let gt = read_stamped(&d.join("groundtruth.txt"), QuatOrder::Xyzw)?;
            let depth_files = files(&d.join("depth"), &["png"])?;
            if gt.len() < 140 || depth_files.len() < 140 {
                return Err(Error::file(&d, format!("the protocol takes frames 30-140; groundtruth.txt has {} lines and depth/ {} files", gt.len(), depth_files.len())));
            }
            let poses = gt[30..140].iter().map(|g| g.1).collect();
            let depth = depth_files[30..140].iter().map(|p| png_depth(p, 5000.0)).collect::<Result<Vec<_>>>()?;
            Truth { frames: 110, poses: Some(poses), depth: Some(depth), dynamic: None, note: format!("{}: frames 30-140 of groundtruth.txt and depth/", d.display()) }
        }
        Dataset::Kitti => {
            let d = need_dir(seq(dir), "a KITTI depth sequence folder")?;
            let pngs = d.join("proj_depth/groundtruth/image_02");
            let d = if pngs.is_dir() { pngs } else { d };
            let depth = files(&d, &["png"])?.iter().take(110).map(|p| png_depth(p, 256.0)).collect::<Result<Vec<_>>>()?;
            Truth { frames: depth.len(), note: format!("{}: the first {} depth maps", d.display(), depth.len()), poses: None, depth: Some(depth), dynamic: None }
        }
        Dataset::Generic => {
            let d = need_dir(seq(dir), "a generic ground-truth folder")?;
            let gt_path = d.join("groundtruth.txt");
            let poses = if gt_path.is_file() { Some(read_stamped(&gt_path, opts.gt_order)?.into_iter().map(|g| g.1).collect::<Vec<_>>()) } else { None };
            let depth = if d.join("depth").is_dir() {
                Some(files(&d.join("depth"), &["png", "npy"])?.iter().map(|p| generic_depth(p, opts.png_scale)).collect::<Result<Vec<_>>>()?)
            } else {
                None
            };
            if poses.is_none() && depth.is_none() {
                return Err(Error::file(&d, "has neither groundtruth.txt nor depth/"));
            }
            let dynamic = if dyn_dir.is_none() && d.join("dyn").is_dir() { Some(masks(&d.join("dyn"))?) } else { None };
            let frames = poses.as_ref().map_or_else(|| depth.as_ref().map_or(0, Vec::len), Vec::len);
            let note = format!("{}: groundtruth.txt as `{}`", d.display(), opts.gt_order.line_layout());
            Truth { frames, poses, depth, dynamic, note }
        }
    };
    if let Some(dd) = dyn_dir {
        t.dynamic = Some(masks(&seq(dd))?);
    }
    for (what, n) in [("depth maps", t.depth.as_ref().map(Vec::len)), ("dynamic masks", t.dynamic.as_ref().map(Vec::len))] {
        if let Some(n) = n.filter(|&n| n != t.frames) {
            return Err(Error::file(dir, format!("{n} {what} for {} frames of ground truth", t.frames)));
        }
    }
    Ok(t)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn association_is_closest_first_and_one_to_one() {
        // 0.0 takes 0.005 first; 0.01 then takes 0.025 (0.015 away, within 0.02 s); 0.1 has none.
        let a = [0.0, 0.01, 0.1];
        let b = [0.005, 0.025, 0.5];
        assert_eq!(associate(&a, &b, 0.02), vec![(0, 0), (1, 1)]);
        // A stamp with nothing within 0.02 s is left out.
        assert_eq!(associate(&[1.0], &[1.03], 0.02), vec![]);
    }
}
