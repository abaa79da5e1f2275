//! Binary little-endian PLY of a point cloud with properties
//! `x y z` (float), `red green blue` (uchar), `confidence` (float), `view` (uchar, 1 or 2),
//! written through ply-rs-bw.

use std::io::Write;
use std::path::Path;

use ply_rs_bw::ply::{Addable, ElementDef, Encoding, Ply, PropertyAccess, PropertyDef, PropertyType, ScalarType};
use ply_rs_bw::writer::Writer;

use super::CloudPoint;
use crate::error::{Error, Result};

struct Vertex(CloudPoint);

impl PropertyAccess for Vertex {
    fn new() -> Self {
        Vertex(CloudPoint { xyz: [0.0; 3], rgb: [0; 3], confidence: 0.0, view: 0 })
    }
    fn get_float(&self, name: &str) -> Option<f32> {
        match name {
            "x" => Some(self.0.xyz[0]),
            "y" => Some(self.0.xyz[1]),
            "z" => Some(self.0.xyz[2]),
            "confidence" => Some(self.0.confidence),
            _ => None,
        }
    }
    fn get_uchar(&self, name: &str) -> Option<u8> {
        match name {
            "red" => Some(self.0.rgb[0]),
            "green" => Some(self.0.rgb[1]),
            "blue" => Some(self.0.rgb[2]),
            "view" => Some(self.0.view),
            _ => None,
        }
    }
}

/// The property names, in file order.
pub const PROPERTIES: [&str; 8] = ["x", "y", "z", "red", "green", "blue", "confidence", "view"];

pub fn write_ply_to(out: &mut impl Write, points: &[CloudPoint]) -> Result<()> {
    let mut ply = Ply::<Vertex>::new();
    ply.header.encoding = Encoding::BinaryLittleEndian;
    ply.header.comments.push("d2viz point cloud: view 1's camera frame (x right, y down, z forward)".into());
    let mut el = ElementDef::new("vertex".into());
    for name in PROPERTIES {
        let t = match name {
            "red" | "green" | "blue" | "view" => ScalarType::UChar,
            _ => ScalarType::Float,
        };
        el.properties.add(PropertyDef::new(name.into(), PropertyType::Scalar(t)));
    }
    ply.header.elements.add(el);
    ply.payload.insert("vertex".into(), points.iter().map(|&p| Vertex(p)).collect());
    Writer::new().write_ply(out, &mut ply).map_err(|e| Error::invalid(format!("PLY: {e}")))?;
    Ok(())
}

pub fn write_ply(path: &Path, points: &[CloudPoint]) -> Result<()> {
    let f = std::fs::File::create(path).map_err(|e| Error::io(path, e))?;
    let mut w = std::io::BufWriter::new(f);
    write_ply_to(&mut w, points).map_err(|e| Error::file(path, e.to_string()))?;
    w.flush().map_err(|e| Error::io(path, e))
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
        let mut buf = Vec::new();
        write_ply_to(&mut buf, &pts).unwrap();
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
