//! A GLB (binary glTF) of a scene: named nodes, each with a point cloud (`POINTS`, `POSITION` f32 +
//! `COLOR_0` normalised u8 RGBA) and/or line segments (`LINES`, e.g. camera frusta). Points are
//! turned 180° about x from OpenCV axes to glTF's y-up, −z-forward, as upstream's demo does.

use std::borrow::Cow;
use std::collections::BTreeMap;

use gltf::json;
use json::validation::Checked::Valid;
use json::validation::USize64;

use crate::error::{Error, Result};

/// One node: points and line segments (pairs of vertices), each vertex with a colour.
#[derive(Clone, Debug, Default)]
pub struct Node {
    pub name: String,
    pub points: Vec<([f32; 3], [u8; 3])>,
    pub lines: Vec<([f32; 3], [u8; 3])>,
}

const STRIDE: usize = 16;

pub fn glb_bytes(nodes: &[Node]) -> Result<Vec<u8>> {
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
