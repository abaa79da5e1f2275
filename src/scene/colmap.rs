//! The aligned scene as a COLMAP text model (`cameras.txt`, `images.txt`, `points3D.txt`), the
//! layout nerfstudio, gsplat and COLMAP's own tools read.
//!
//! * One PINHOLE camera per frame at network resolution (`fx fy cx cy`), so frames may differ in
//!   focal; the frames' images are written beside it as `images/<name>.png` at that resolution.
//! * Image poses are world → camera (`QW QX QY QZ TX TY TZ`), COLMAP's convention; camera axes
//!   are OpenCV's (x right, y down, z forward), the same as ours.
//! * COLMAP puts the centre of the top-left pixel at (0.5, 0.5) where we put it at (0, 0): its
//!   principal point is ours + 0.5 and a pixel (x, y) is observed at (x + 0.5, y + 0.5).
//! * Each 3D point is a pixel's point, observed once, by its own frame at that pixel (track
//!   length 1); `ERROR` is 0.

use std::fmt::Write as _;
use std::path::Path;

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};

use crate::error::{Error, Result};

/// One camera / image of the model.
#[derive(Clone, Debug, PartialEq)]
pub struct ColmapImage {
    pub name: String,
    pub width: usize,
    pub height: usize,
    /// `fx, fy, cx, cy` in COLMAP's pixel convention.
    pub params: [f64; 4],
    /// World → camera.
    pub world_to_cam: Isometry3<f64>,
    /// Observations `(x, y, point index)` in COLMAP's pixel convention.
    pub points2d: Vec<(f64, f64, usize)>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct ColmapPoint {
    pub xyz: [f64; 3],
    pub rgb: [u8; 3],
    /// `(image index, index in that image's observations)`.
    pub track: Vec<(usize, usize)>,
}

/// A COLMAP model; images and points are numbered from 1 in the files, from 0 here.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct ColmapModel {
    pub images: Vec<ColmapImage>,
    pub points: Vec<ColmapPoint>,
}

impl ColmapModel {
    /// Write `cameras.txt`, `images.txt` and `points3D.txt` into `dir` (which must exist), each
    /// through `write` (the caller's atomic writer).
    pub fn write(&self, dir: &Path, write: &dyn Fn(&Path, &[u8]) -> Result<()>) -> Result<()> {
        let mut cams = String::from("# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n");
        let _ = writeln!(cams, "# Number of cameras: {}", self.images.len());
        for (k, im) in self.images.iter().enumerate() {
            let [fx, fy, cx, cy] = im.params;
            let _ = writeln!(cams, "{} PINHOLE {} {} {fx} {fy} {cx} {cy}", k + 1, im.width, im.height);
        }
        let obs: usize = self.images.iter().map(|i| i.points2d.len()).sum();
        let mut imgs = String::from(
            "# Image list with two lines of data per image:\n#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n#   POINTS2D[] as (X, Y, POINT3D_ID)\n",
        );
        let _ = writeln!(imgs, "# Number of images: {}, mean observations per image: {}", self.images.len(), obs as f64 / self.images.len().max(1) as f64);
        for (k, im) in self.images.iter().enumerate() {
            let q = im.world_to_cam.rotation.coords;
            let t = im.world_to_cam.translation.vector;
            let _ = writeln!(imgs, "{} {} {} {} {} {} {} {} {} {}", k + 1, q.w, q.x, q.y, q.z, t.x, t.y, t.z, k + 1, im.name);
            let row: Vec<String> = im.points2d.iter().map(|(x, y, p)| format!("{x} {y} {}", p + 1)).collect();
            let _ = writeln!(imgs, "{}", row.join(" "));
        }
        let mut pts = String::from("# 3D point list with one line of data per point:\n#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n");
        let mean_track = self.points.iter().map(|p| p.track.len()).sum::<usize>() as f64 / self.points.len().max(1) as f64;
        let _ = writeln!(pts, "# Number of points: {}, mean track length: {mean_track}", self.points.len());
        for (k, p) in self.points.iter().enumerate() {
            let _ = write!(pts, "{} {} {} {} {} {} {} 0", k + 1, p.xyz[0], p.xyz[1], p.xyz[2], p.rgb[0], p.rgb[1], p.rgb[2]);
            for (i, o) in &p.track {
                let _ = write!(pts, " {} {o}", i + 1);
            }
            pts.push('\n');
        }
        write(&dir.join("cameras.txt"), cams.as_bytes())?;
        write(&dir.join("images.txt"), imgs.as_bytes())?;
        write(&dir.join("points3D.txt"), pts.as_bytes())
    }

    /// Read a text model back (cameras must be PINHOLE, as we write them).
    pub fn read(dir: &Path) -> Result<Self> {
        let read = |name: &str| -> Result<(std::path::PathBuf, Vec<(usize, String)>)> {
            let p = dir.join(name);
            let text = std::fs::read_to_string(&p).map_err(|e| Error::io(&p, e))?;
            let lines = text.lines().enumerate().filter(|(_, l)| !l.starts_with('#')).map(|(k, l)| (k + 1, l.to_string())).collect();
            Ok((p, lines))
        };
        let num = |p: &Path, line: usize, t: Option<&str>| -> Result<f64> {
            t.and_then(|t| t.parse().ok()).ok_or_else(|| Error::file(p, format!("line {line}: expected a number, got {t:?}")))
        };
        let (cp, cams) = read("cameras.txt")?;
        let mut cameras = std::collections::HashMap::new();
        for (line, l) in cams.iter().filter(|(_, l)| !l.trim().is_empty()) {
            let mut it = l.split_whitespace();
            let id = num(&cp, *line, it.next())? as usize;
            if it.next() != Some("PINHOLE") {
                return Err(Error::file(&cp, format!("line {line}: only PINHOLE cameras are read")));
            }
            let w = num(&cp, *line, it.next())? as usize;
            let h = num(&cp, *line, it.next())? as usize;
            let params = [num(&cp, *line, it.next())?, num(&cp, *line, it.next())?, num(&cp, *line, it.next())?, num(&cp, *line, it.next())?];
            cameras.insert(id, (w, h, params));
        }
        let (ip, imgs) = read("images.txt")?;
        let mut images = Vec::new();
        let mut k = 0;
        while k < imgs.len() {
            let (line, l) = &imgs[k];
            if l.trim().is_empty() {
                k += 1;
                continue;
            }
            let f: Vec<&str> = l.split_whitespace().collect();
            if f.len() != 10 {
                return Err(Error::file(&ip, format!("line {line}: expected 10 fields, got {}", f.len())));
            }
            let v = |i: usize| num(&ip, *line, Some(f[i]));
            let q = UnitQuaternion::from_quaternion(Quaternion::new(v(1)?, v(2)?, v(3)?, v(4)?));
            let world_to_cam = Isometry3::from_parts(Translation3::from(Vector3::new(v(5)?, v(6)?, v(7)?)), q);
            let cam = v(8)? as usize;
            let &(width, height, params) = cameras.get(&cam).ok_or_else(|| Error::file(&ip, format!("line {line}: camera {cam} is not in cameras.txt")))?;
            let (pline, pl) = imgs.get(k + 1).cloned().unwrap_or((line + 1, String::new()));
            let toks: Vec<&str> = pl.split_whitespace().collect();
            if !toks.len().is_multiple_of(3) {
                return Err(Error::file(&ip, format!("line {pline}: POINTS2D is not (X, Y, POINT3D_ID) triples")));
            }
            let points2d = toks
                .chunks(3)
                .map(|c| Ok((num(&ip, pline, Some(c[0]))?, num(&ip, pline, Some(c[1]))?, (num(&ip, pline, Some(c[2]))? as usize).saturating_sub(1))))
                .collect::<Result<Vec<_>>>()?;
            images.push(ColmapImage { name: f[9].to_string(), width, height, params, world_to_cam, points2d });
            k += 2;
        }
        let (pp, pts) = read("points3D.txt")?;
        let mut points = Vec::new();
        for (line, l) in pts.iter().filter(|(_, l)| !l.trim().is_empty()) {
            let f: Vec<&str> = l.split_whitespace().collect();
            if f.len() < 8 || !(f.len() - 8).is_multiple_of(2) {
                return Err(Error::file(&pp, format!("line {line}: expected ID X Y Z R G B ERROR and (IMAGE_ID, POINT2D_IDX) pairs")));
            }
            let v = |i: usize| num(&pp, *line, Some(f[i]));
            let track = f[8..].chunks(2).map(|c| Ok(((num(&pp, *line, Some(c[0]))? as usize).saturating_sub(1), num(&pp, *line, Some(c[1]))? as usize))).collect::<Result<Vec<_>>>()?;
            points.push(ColmapPoint { xyz: [v(1)?, v(2)?, v(3)?], rgb: [v(4)? as u8, v(5)? as u8, v(6)? as u8], track });
        }
        Ok(Self { images, points })
    }
}
