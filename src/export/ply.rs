//! Binary little-endian PLY of a point cloud: `x y z` (float), `red green blue` (uchar),
//! `confidence` (float), then the columns of the cloud's kind: `view` (uchar, 1 or 2) for a
//! pair's [`CloudPoint`]s, `frame` (int) and `dynamic` (uchar) for a scene's points
//! ([`crate::scene::export`]). The one PLY writer of both exports.

use std::io::Write;
use std::path::Path;

use super::CloudPoint;
use crate::error::{Error, Result};

/// A pair's points (the comment says their frame; `view` is 1 or 2).
pub fn cloud_ply(points: &[CloudPoint]) -> Vec<u8> {
    let rows = points.iter().map(|p| (p.xyz, p.rgb, p.confidence, [p.view]));
    ply_bytes("d2viz point cloud: view 1's camera frame (x right, y down, z forward)", &[("uchar", "view")], rows)
}

/// The columns every cloud starts with, `(type, name)`.
const BASE: [(&str, &str); 7] =
    [("float", "x"), ("float", "y"), ("float", "z"), ("uchar", "red"), ("uchar", "green"), ("uchar", "blue"), ("float", "confidence")];

/// A PLY file of `rows` (position, colour, confidence, then the `extra` columns `(type, name)`
/// as their little-endian bytes), with `comment` in its header: the one PLY writer.
pub fn ply_bytes<const N: usize>(comment: &str, extra: &[(&str, &str)], rows: impl ExactSizeIterator<Item = ([f32; 3], [u8; 3], f32, [u8; N])>) -> Vec<u8> {
    let mut out = format!("ply\nformat binary_little_endian 1.0\ncomment {comment}\nelement vertex {}\n", rows.len());
    for (ty, name) in BASE.iter().chain(extra) {
        out += &format!("property {ty} {name}\n");
    }
    out += "end_header\n";
    let mut out = out.into_bytes();
    for (xyz, rgb, confidence, tail) in rows {
        for v in xyz {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(&rgb);
        out.extend_from_slice(&confidence.to_le_bytes());
        out.extend_from_slice(&tail);
    }
    out
}

pub fn write_ply(path: &Path, points: &[CloudPoint]) -> Result<()> {
    let f = std::fs::File::create(path).map_err(|e| Error::io(path, e))?;
    let mut w = std::io::BufWriter::new(f);
    w.write_all(&cloud_ply(points)).and_then(|_| w.flush()).map_err(|e| Error::io(path, e))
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
        let buf = cloud_ply(&pts);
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
