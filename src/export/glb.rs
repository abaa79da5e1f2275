//! Binary glTF (GLB) of a point cloud: one `POINTS` primitive with `POSITION` (f32) and
//! `COLOR_0` (normalised u8 RGBA), JSON through gltf-json and the container through
//! `gltf::binary::Glb`. glTF is y-up with the camera looking down -z, so points are turned
//! 180° about x from view 1's OpenCV frame, as upstream's demo does for its GLB.

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::path::Path;

use gltf::json;
use json::validation::Checked::Valid;
use json::validation::USize64;

use super::CloudPoint;
use crate::error::{Error, Result};

const STRIDE: usize = 16;

pub fn glb_bytes(points: &[CloudPoint]) -> Result<Vec<u8>> {
    let mut bin = Vec::with_capacity(points.len() * STRIDE);
    let (mut min, mut max) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
    for p in points {
        let q = [p.xyz[0], -p.xyz[1], -p.xyz[2]];
        for k in 0..3 {
            min[k] = min[k].min(q[k]);
            max[k] = max[k].max(q[k]);
            bin.extend_from_slice(&q[k].to_le_bytes());
        }
        bin.extend_from_slice(&[p.rgb[0], p.rgb[1], p.rgb[2], 255]);
    }
    if points.is_empty() {
        (min, max) = ([0.0; 3], [0.0; 3]);
    }
    let mut root = json::Root::default();
    let buffer = root.push(json::Buffer {
        byte_length: USize64::from(bin.len()),
        extensions: Default::default(),
        extras: Default::default(),
        uri: None,
    });
    let view = root.push(json::buffer::View {
        buffer,
        byte_length: USize64::from(bin.len()),
        byte_offset: None,
        byte_stride: Some(json::buffer::Stride(STRIDE)),
        extensions: Default::default(),
        extras: Default::default(),
        target: Some(Valid(json::buffer::Target::ArrayBuffer)),
    });
    let accessor = |offset: usize, ty, comp, normalized, min: Option<json::Value>, max: Option<json::Value>| json::Accessor {
        buffer_view: Some(view),
        byte_offset: Some(USize64::from(offset)),
        count: USize64::from(points.len()),
        component_type: Valid(json::accessor::GenericComponentType(comp)),
        extensions: Default::default(),
        extras: Default::default(),
        type_: Valid(ty),
        min,
        max,
        normalized,
        sparse: None,
    };
    let positions = root.push(accessor(
        0,
        json::accessor::Type::Vec3,
        json::accessor::ComponentType::F32,
        false,
        Some(json::Value::from(min.to_vec())),
        Some(json::Value::from(max.to_vec())),
    ));
    let colors = root.push(accessor(12, json::accessor::Type::Vec4, json::accessor::ComponentType::U8, true, None, None));
    let primitive = json::mesh::Primitive {
        attributes: BTreeMap::from([(Valid(json::mesh::Semantic::Positions), positions), (Valid(json::mesh::Semantic::Colors(0)), colors)]),
        extensions: Default::default(),
        extras: Default::default(),
        indices: None,
        material: None,
        mode: Valid(json::mesh::Mode::Points),
        targets: None,
    };
    let mesh = root.push(json::Mesh { extensions: Default::default(), extras: Default::default(), primitives: vec![primitive], weights: None });
    let node = root.push(json::Node { mesh: Some(mesh), ..Default::default() });
    let scene = root.push(json::Scene { extensions: Default::default(), extras: Default::default(), nodes: vec![node] });
    root.scene = Some(scene);
    let json_bytes = json::serialize::to_vec(&root).map_err(|e| Error::invalid(format!("GLB json: {e}")))?;
    let pad4 = |n: usize| (n + 3) & !3;
    let length = 12 + 8 + pad4(json_bytes.len()) + 8 + pad4(bin.len());
    let glb = gltf::binary::Glb {
        header: gltf::binary::Header {
            magic: *b"glTF",
            version: 2,
            length: u32::try_from(length).map_err(|_| Error::invalid(format!("{} points exceed the 4 GiB GLB limit", points.len())))?,
        },
        json: Cow::Owned(json_bytes),
        bin: Some(Cow::Owned(bin)),
    };
    glb.to_vec().map_err(|e| Error::invalid(format!("GLB: {e}")))
}

pub fn write_glb(path: &Path, points: &[CloudPoint]) -> Result<()> {
    let bytes = glb_bytes(points).map_err(|e| Error::file(path, e.to_string()))?;
    std::fs::write(path, bytes).map_err(|e| Error::io(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn glb_parses_back_with_points() {
        let pts = [
            CloudPoint { xyz: [1.0, 2.0, 3.0], rgb: [10, 20, 30], confidence: 4.0, view: 1 },
            CloudPoint { xyz: [0.0, -1.0, 5.0], rgb: [200, 0, 0], confidence: 2.0, view: 2 },
        ];
        let bytes = glb_bytes(&pts).unwrap();
        let glb = gltf::binary::Glb::from_slice(&bytes).unwrap();
        assert_eq!(glb.header.length as usize, bytes.len());
        let root: json::Root = json::deserialize::from_slice(&glb.json).unwrap();
        assert_eq!(root.accessors.len(), 2);
        assert_eq!(root.accessors[0].count.0, 2);
        let bin = glb.bin.unwrap();
        // First point turned to glTF axes: (1, -2, -3); its colour follows.
        let f = |o: usize| f32::from_le_bytes(bin[o..o + 4].try_into().unwrap());
        assert_eq!([f(0), f(4), f(8)], [1.0, -2.0, -3.0]);
        assert_eq!(&bin[12..16], &[10, 20, 30, 255]);
    }
}
