//! Binary glTF (GLB), the one writer of the pair and scene exports: named nodes, each with a
//! point cloud (`POINTS`, `POSITION` f32 + `COLOR_0` normalised u8 RGBA) and/or line segments
//! (`LINES`, e.g. camera frusta); JSON through gltf-json, the container through
//! `gltf::binary::Glb`. glTF is y-up with the camera looking down -z, so points are turned 180°
//! about x from OpenCV axes, as upstream's demo does for its GLB.

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::path::Path;

use gltf::json;
use json::validation::Checked::Valid;
use json::validation::USize64;

use super::CloudPoint;
use crate::error::{Error, Result};

/// One node: points and line segments (pairs of vertices), each vertex with a colour.
#[derive(Clone, Debug, Default)]
pub struct Node {
    pub name: String,
    pub points: Vec<([f32; 3], [u8; 3])>,
    pub lines: Vec<([f32; 3], [u8; 3])>,
}

const STRIDE: usize = 16;

/// A scene of named nodes.
pub fn nodes_glb(nodes: &[Node]) -> Result<Vec<u8>> {
    let mut root = json::Root::default();
    let mut bin: Vec<u8> = Vec::new();
    let mut scene_nodes = Vec::new();
    let mut names = Vec::new();
    // Buffer views and accessors are added as the vertex blocks are laid out; the buffer is index 0.
    let buffer = json::Index::<json::Buffer>::new(0);
    let block = |root: &mut json::Root, bin: &mut Vec<u8>, verts: &[([f32; 3], [u8; 3])]| -> (json::Index<json::Accessor>, json::Index<json::Accessor>) {
        let offset = bin.len();
        let (mut min, mut max) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
        for (p, c) in verts {
            let q = [p[0], -p[1], -p[2]];
            for k in 0..3 {
                min[k] = min[k].min(q[k]);
                max[k] = max[k].max(q[k]);
                bin.extend_from_slice(&q[k].to_le_bytes());
            }
            bin.extend_from_slice(&[c[0], c[1], c[2], 255]);
        }
        let view = root.push(json::buffer::View {
            buffer,
            byte_length: USize64::from(bin.len() - offset),
            byte_offset: Some(USize64::from(offset)),
            byte_stride: Some(json::buffer::Stride(STRIDE)),
            extensions: Default::default(),
            extras: Default::default(),
            target: Some(Valid(json::buffer::Target::ArrayBuffer)),
        });
        let acc = |root: &mut json::Root, off: usize, ty, comp, normalized, mm: Option<([f32; 3], [f32; 3])>| {
            root.push(json::Accessor {
                buffer_view: Some(view),
                byte_offset: Some(USize64::from(off)),
                count: USize64::from(verts.len()),
                component_type: Valid(json::accessor::GenericComponentType(comp)),
                extensions: Default::default(),
                extras: Default::default(),
                type_: Valid(ty),
                min: mm.map(|m| json::Value::from(m.0.to_vec())),
                max: mm.map(|m| json::Value::from(m.1.to_vec())),
                normalized,
                sparse: None,
            })
        };
        let pos = acc(root, 0, json::accessor::Type::Vec3, json::accessor::ComponentType::F32, false, Some((min, max)));
        let col = acc(root, 12, json::accessor::Type::Vec4, json::accessor::ComponentType::U8, true, None);
        (pos, col)
    };
    for node in nodes {
        let mut primitives = Vec::new();
        for (verts, mode) in [(&node.points, json::mesh::Mode::Points), (&node.lines, json::mesh::Mode::Lines)] {
            if verts.is_empty() {
                continue;
            }
            let (pos, col) = block(&mut root, &mut bin, verts);
            primitives.push(json::mesh::Primitive {
                attributes: BTreeMap::from([(Valid(json::mesh::Semantic::Positions), pos), (Valid(json::mesh::Semantic::Colors(0)), col)]),
                extensions: Default::default(),
                extras: Default::default(),
                indices: None,
                material: None,
                mode: Valid(mode),
                targets: None,
            });
        }
        if primitives.is_empty() {
            continue;
        }
        let mesh = root.push(json::Mesh { extensions: Default::default(), extras: Default::default(), primitives, weights: None });
        scene_nodes.push(root.push(json::Node { mesh: Some(mesh), ..Default::default() }));
        names.push(node.name.clone());
    }
    let buf = root.push(json::Buffer { byte_length: USize64::from(bin.len()), extensions: Default::default(), extras: Default::default(), uri: None });
    debug_assert_eq!(buf.value(), 0);
    let scene = root.push(json::Scene { extensions: Default::default(), extras: Default::default(), nodes: scene_nodes });
    root.scene = Some(scene);
    // Node names go in through the JSON value: gltf-json only has `name` fields with its
    // `names` feature, which would change the struct literals of every other glTF writer here.
    let mut value = serde_json::to_value(&root).map_err(|e| Error::invalid(format!("GLB json: {e}")))?;
    if let Some(list) = value.get_mut("nodes").and_then(|n| n.as_array_mut()) {
        for (node, name) in list.iter_mut().zip(&names) {
            node["name"] = serde_json::Value::from(name.as_str());
        }
    }
    let json_bytes = serde_json::to_vec(&value).map_err(|e| Error::invalid(format!("GLB json: {e}")))?;
    let pad4 = |n: usize| (n + 3) & !3;
    let length = 12 + 8 + pad4(json_bytes.len()) + 8 + pad4(bin.len());
    let glb = gltf::binary::Glb {
        header: gltf::binary::Header {
            magic: *b"glTF",
            version: 2,
            length: u32::try_from(length).map_err(|_| Error::invalid("the scene exceeds the 4 GiB GLB limit (raise --min-conf)"))?,
        },
        json: Cow::Owned(json_bytes),
        bin: Some(Cow::Owned(bin)),
    };
    glb.to_vec().map_err(|e| Error::invalid(format!("GLB: {e}")))
}

/// A pair's points as a one-node scene (node `points`).
pub fn glb_bytes(points: &[CloudPoint]) -> Result<Vec<u8>> {
    nodes_glb(&[Node { name: "points".into(), points: points.iter().map(|p| (p.xyz, p.rgb)).collect(), lines: Vec::new() }])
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
