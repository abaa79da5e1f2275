//! Binary little-endian PLY of a point cloud: `x y z` (float), `red green blue` (uchar),
//! `confidence` (float), then the columns of the cloud's kind ([`PlyPoint::EXTRA`]): `view`
//! (uchar, 1 or 2) for a pair's [`CloudPoint`], `frame` (int) and `dynamic` (uchar) for a
//! scene's [`crate::scene::export::ScenePoint`]. The one PLY writer of both exports.

use std::io::Write;
use std::path::Path;

use super::CloudPoint;
use crate::error::{Error, Result};

/// A vertex of an exported cloud.
pub trait PlyPoint {
    /// The header's comment line: the frame the points are in and what the extra columns mean.
    const COMMENT: &'static str;
    /// The columns after `confidence`, `(type, name)` in file order.
    const EXTRA: &'static [(&'static str, &'static str)];
    fn xyz(&self) -> [f32; 3];
    fn rgb(&self) -> [u8; 3];
    fn confidence(&self) -> f32;
    /// Appends the [`Self::EXTRA`] columns, little endian.
    fn write_extra(&self, out: &mut Vec<u8>);
}

impl PlyPoint for CloudPoint {
    const COMMENT: &'static str = "d2viz point cloud: view 1's camera frame (x right, y down, z forward)";
    const EXTRA: &'static [(&'static str, &'static str)] = &[("uchar", "view")];
    fn xyz(&self) -> [f32; 3] {
        self.xyz
    }
    fn rgb(&self) -> [u8; 3] {
        self.rgb
    }
    fn confidence(&self) -> f32 {
        self.confidence
    }
    fn write_extra(&self, out: &mut Vec<u8>) {
        out.push(self.view);
    }
}

/// The columns every cloud starts with, `(type, name)`.
const BASE: [(&str, &str); 7] =
    [("float", "x"), ("float", "y"), ("float", "z"), ("uchar", "red"), ("uchar", "green"), ("uchar", "blue"), ("float", "confidence")];

/// The PLY file's bytes.
pub fn ply_bytes<P: PlyPoint>(points: &[P]) -> Vec<u8> {
    let mut out = format!("ply\nformat binary_little_endian 1.0\ncomment {}\nelement vertex {}\n", P::COMMENT, points.len());
    for (ty, name) in BASE.iter().chain(P::EXTRA) {
        out += &format!("property {ty} {name}\n");
    }
    out += "end_header\n";
    let mut out = out.into_bytes();
    for p in points {
        for v in p.xyz() {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(&p.rgb());
        out.extend_from_slice(&p.confidence().to_le_bytes());
        p.write_extra(&mut out);
    }
    out
}

pub fn write_ply<P: PlyPoint>(path: &Path, points: &[P]) -> Result<()> {
    let f = std::fs::File::create(path).map_err(|e| Error::io(path, e))?;
    let mut w = std::io::BufWriter::new(f);
    w.write_all(&ply_bytes(points)).and_then(|_| w.flush()).map_err(|e| Error::io(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_and_binary_layout() {
        let pts = [
            CloudPoint { xyz: [1.0, 2.0, 3.0], rgb: [10, 20, 30], confidence: 4.5, view: 1 },
            CloudPoint { xyz: [-1.0, 0.5, 2.0], rgb: [255, 0, 7], confidence: 1.25, view: 2 },
        ];
        let buf = ply_bytes(&pts);
        let end = b"end_header\n";
        let at = buf.windows(end.len()).position(|w| w == end).unwrap() + end.len();
        let header = String::from_utf8(buf[..at].to_vec()).unwrap();
        assert!(header.contains("format binary_little_endian 1.0"));
        assert!(header.contains("element vertex 2"));
        let props: Vec<&str> = header.lines().filter_map(|l| l.strip_prefix("property ")).collect();
        assert_eq!(
            props,
            ["float x", "float y", "float z", "uchar red", "uchar green", "uchar blue", "float confidence", "uchar view"]
        );
        // 3 floats + 3 bytes + 1 float + 1 byte = 20 bytes per vertex.
        let body = &buf[at..];
        assert_eq!(body.len(), 40);
        assert_eq!(f32::from_le_bytes(body[20..24].try_into().unwrap()), -1.0);
        assert_eq!(&body[32..35], &[255, 0, 7]);
        assert_eq!(f32::from_le_bytes(body[35..39].try_into().unwrap()), 1.25);
        assert_eq!(body[39], 2);
    }
}
