//! Round trips of every output of a scene (`scene::export`): what we write parses back to what
//! we meant, in each format's own conventions.

use std::path::Path;

use d2viz::dynamic::formats::read_mask_png;
use d2viz::export::png16::read_png16;
use d2viz::scene::colmap::ColmapModel;
use d2viz::scene::export::{ExportOptions, MANIFEST, is_complete, read_scene, scene_points, write_scene};
use d2viz::scene::synthetic::{SceneSpec, generate};
use d2viz::scene::{AlignedScene, traj};
use nalgebra::Point3;

/// The synthetic truth as an aligned scene (moving sphere, so dynamic masks exist).
fn truth_scene(w: usize, h: usize) -> AlignedScene {
    let t = generate(&SceneSpec::moving(3, w, h));
    let n = t.num_frames();
    // Confidence varying per pixel, so the min-conf filter keeps some and drops some.
    let conf = (0..n).map(|f| d2viz::dynamic::ScalarMap::from_fn(w, h, |x, y| 1.0 + ((x * 7 + y * 3 + f) % 10) as f32)).collect();
    AlignedScene {
        frames: t.frames(),
        cam_to_world: t.cam_to_world.clone(),
        focal: vec![t.spec.focal; n],
        pp: vec![[w as f64 / 2.0, h as f64 / 2.0]; n],
        depth: t.depth.clone(),
        conf,
        dynamic: Some(t.dynamic.clone()),
    }
}

fn max_abs(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

#[test]
fn every_output_parses_back() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path();
    let scene = truth_scene(32, 24);
    let opts = ExportOptions::default();
    let files = write_scene(out, &scene, &opts, &[]).unwrap();
    assert!(is_complete(out));
    for f in &files {
        assert!(out.join(f).is_file(), "{f}");
    }
    // No temporary file is left behind.
    let leftovers: Vec<_> = walk(out).into_iter().filter(|p| p.to_string_lossy().contains(".tmp-")).collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");

    // scene.safetensors
    let back = read_scene(&out.join("scene.safetensors")).unwrap();
    assert_eq!(back.num_frames(), 3);
    for n in 0..3 {
        assert!((back.cam_to_world[n].to_homogeneous() - scene.cam_to_world[n].to_homogeneous()).abs().max() < 1e-12);
        assert_eq!(back.focal[n], scene.focal[n]);
        assert_eq!(back.pp[n], scene.pp[n]);
        assert_eq!(back.depth[n], scene.depth[n]);
        assert_eq!(back.conf[n], scene.conf[n]);
        assert_eq!(back.frames[n].rgb, scene.frames[n].rgb);
        assert_eq!(back.frames[n].name, scene.frames[n].name);
        assert_eq!(back.dynamic.as_ref().unwrap()[n], scene.dynamic.as_ref().unwrap()[n]);
    }
    let st = d2viz::prediction::SafetensorsFile::open(&out.join("scene.safetensors")).unwrap();
    assert_eq!(st.shape("pts3d"), Some(vec![3, 24, 32, 3]));
    assert_eq!(st.shape("img"), Some(vec![3, 24, 32, 3]));
    assert_eq!(st.shape("dyn"), Some(vec![3, 24, 32]));
    // pts3d is the depth unprojected and moved to the world: the synthetic truth's ray casts.
    let pts = st.f32("pts3d").unwrap();
    assert!(max_abs(&pts.data[..24 * 32 * 3], &scene.pts3d(0).data.iter().flatten().copied().collect::<Vec<_>>()) == 0.0);

    // pred_traj.txt / pred_intrinsics.txt
    let tum = traj::read_tum(&out.join("pred_traj.txt")).unwrap();
    assert_eq!(tum.iter().map(|t| t.0).collect::<Vec<_>>(), [0, 1, 2]);
    for (n, (_, p)) in tum.iter().enumerate() {
        assert!((p.to_homogeneous() - scene.cam_to_world[n].to_homogeneous()).abs().max() < 1e-12);
    }
    let ks = traj::read_intrinsics(&out.join("pred_intrinsics.txt")).unwrap();
    assert_eq!(ks, (0..3).map(|n| scene.intrinsics(n)).collect::<Vec<_>>());

    // COLMAP: every observation is where its 3D point projects, in COLMAP's pixel convention.
    let model = ColmapModel::read(&out.join("colmap")).unwrap();
    assert_eq!(model.images.len(), 3);
    let points = scene_points(&scene, &opts);
    let statics = points.iter().filter(|p| !p.dynamic).count();
    assert_eq!(model.points.len(), statics);
    for (k, im) in model.images.iter().enumerate() {
        assert_eq!(im.name, format!("{}.png", scene.frames[k].name));
        assert!(out.join("colmap/images").join(&im.name).is_file());
        assert_eq!((im.width, im.height), (32, 24));
        let [fx, fy, cx, cy] = im.params;
        assert_eq!([fx, fy, cx, cy], [scene.focal[k], scene.focal[k], 16.5, 12.5]);
        for &(x, y, pid) in &im.points2d {
            let p = &model.points[pid];
            assert_eq!(p.track, vec![(k, im.points2d.iter().position(|o| o.2 == pid).unwrap())]);
            let c = im.world_to_cam.transform_point(&Point3::new(p.xyz[0], p.xyz[1], p.xyz[2]));
            let (u, v) = (fx * c.x / c.z + cx, fy * c.y / c.z + cy);
            assert!((u - x).abs() < 1e-3 && (v - y).abs() < 1e-3, "point {pid}: projects to ({u}, {v}), observed at ({x}, {y})");
        }
    }

    // scene.ply through a PLY reader.
    let ply = read_ply(&out.join("scene.ply"));
    assert_eq!(ply.len(), points.len());
    assert!(points.len() > 100 && points.len() < 3 * 32 * 24, "{} points: min-conf should drop some", points.len());
    for (a, b) in ply.iter().zip(&points) {
        assert_eq!(a.0, b.xyz);
        assert_eq!(a.1, b.rgb);
        assert_eq!(a.2, b.confidence);
        assert_eq!(a.3, b.frame as i32);
        assert_eq!(a.4, b.dynamic as u8);
        assert!(opts.confidence.keeps(b.confidence));
    }

    // scene.glb: a static node, one dynamic node per frame, one frustum per camera.
    let bytes = std::fs::read(out.join("scene.glb")).unwrap();
    let glb = gltf::binary::Glb::from_slice(&bytes).unwrap();
    let json: serde_json::Value = serde_json::from_slice(&glb.json).unwrap();
    let names: Vec<&str> = json["nodes"].as_array().unwrap().iter().map(|n| n["name"].as_str().unwrap()).collect();
    assert_eq!(names, ["static", "dynamic_frame_0000", "dynamic_frame_0001", "dynamic_frame_0002", "camera_frame_0000", "camera_frame_0001", "camera_frame_0002"]);
    let count = |mesh: usize, prim: usize| {
        let acc = json["meshes"][mesh]["primitives"][prim]["attributes"]["POSITION"].as_u64().unwrap() as usize;
        json["accessors"][acc]["count"].as_u64().unwrap() as usize
    };
    assert_eq!(count(0, 0), statics);
    assert_eq!((1..4).map(|m| count(m, 0)).sum::<usize>(), points.len() - statics);
    for m in 4..7 {
        assert_eq!(json["meshes"][m]["primitives"][0]["mode"], 1, "frusta are LINES");
        assert_eq!(count(m, 0), 16);
    }
    // The first static point, turned to glTF's axes.
    let bin = glb.bin.unwrap();
    let f = |o: usize| f32::from_le_bytes(bin[o..o + 4].try_into().unwrap());
    let first = points.iter().find(|p| !p.dynamic).unwrap();
    assert_eq!([f(0), f(4), f(8)], [first.xyz[0], -first.xyz[1], -first.xyz[2]]);

    // depth/*.png and dyn/*.png
    for n in 0..3 {
        let name = &scene.frames[n].name;
        let (d, w, h) = read_png16(&out.join(format!("depth/{name}.png"))).unwrap();
        assert_eq!((w, h), (32, 24));
        let (lo, hi) = scene.depth[n].data.iter().fold((f32::MAX, f32::MIN), |(a, b), &v| (a.min(v), b.max(v)));
        // 16-bit quantisation: half a step of the map's range, plus f32 rounding.
        assert!(max_abs(&d, &scene.depth[n].data) <= (hi - lo) / 65535.0 * 0.5 + 1e-5 * hi);
        assert_eq!(read_mask_png(&out.join(format!("dyn/{name}.png"))).unwrap(), scene.dynamic.as_ref().unwrap()[n]);
    }

    // The manifest marks completeness: a missing file makes the output incomplete.
    std::fs::remove_file(out.join("colmap/points3D.txt")).unwrap();
    assert!(!is_complete(out));
    std::fs::remove_file(out.join(MANIFEST)).unwrap();
    assert!(!is_complete(out));
}

#[test]
fn frames_of_different_sizes_get_per_frame_tensors() {
    let dir = tempfile::tempdir().unwrap();
    let mut scene = truth_scene(32, 24);
    // Frame 1 at another size (its own render).
    let other = truth_scene(16, 12);
    scene.frames[1] = other.frames[1].clone();
    scene.depth[1] = other.depth[1].clone();
    scene.conf[1] = other.conf[1].clone();
    scene.dynamic.as_mut().unwrap()[1] = other.dynamic.as_ref().unwrap()[1].clone();
    scene.focal[1] = other.focal[1];
    scene.pp[1] = other.pp[1];
    write_scene(dir.path(), &scene, &ExportOptions::default(), &[]).unwrap();
    let st = d2viz::prediction::SafetensorsFile::open(&dir.path().join("scene.safetensors")).unwrap();
    assert_eq!(st.shape("depth"), None);
    assert_eq!(st.shape("depth.1"), Some(vec![12, 16]));
    assert_eq!(st.shape("pts3d.2"), Some(vec![24, 32, 3]));
    let back = read_scene(&dir.path().join("scene.safetensors")).unwrap();
    assert_eq!(back.depth[1], scene.depth[1]);
    assert_eq!(back.frames[0].rgb, scene.frames[0].rgb);
    let model = ColmapModel::read(&dir.path().join("colmap")).unwrap();
    assert_eq!((model.images[1].width, model.images[1].height), (16, 12));
}

#[test]
fn clean_pointcloud_drops_less_confident_points_in_front_of_a_surface() {
    use d2viz::dynamic::ScalarMap;
    use d2viz::scene::clean::clean_confidence;
    // Two cameras side by side facing a wall at depth 5: each sees the other's points on its own
    // surface, so nothing is in front of anything.
    let (w, h) = (32, 24);
    let cam1 = nalgebra::Isometry3::translation(0.5, 0.0, 0.0);
    let mut scene = AlignedScene {
        frames: truth_scene(w, h).frames[..2].to_vec(),
        cam_to_world: vec![nalgebra::Isometry3::identity(), cam1],
        focal: vec![30.0; 2],
        pp: vec![[16.0, 12.0]; 2],
        depth: vec![ScalarMap::filled(w, h, 5.0); 2],
        conf: vec![ScalarMap::filled(w, h, 5.0); 2],
        dynamic: None,
    };
    assert_eq!(clean_confidence(&scene, 0.001, 0.0), scene.conf);
    // Frame 0: a patch pulled halfway towards the camera. Where it is less confident than
    // camera 1's pixels it goes; where more (odd columns), it stays.
    for y in 8..14 {
        for x in 10..20 {
            scene.depth[0].data[y * w + x] = 2.5;
            scene.conf[0].data[y * w + x] = if x % 2 == 0 { 1.5 } else { 50.0 };
        }
    }
    let after = clean_confidence(&scene, 0.001, 0.0);
    for y in 0..h {
        for x in 0..w {
            let k = y * w + x;
            let weak = (8..14).contains(&y) && (10..20).contains(&x) && x % 2 == 0;
            // The patch sees camera 1's wall points behind it: camera 1 is untouched.
            assert_eq!(after[1].data[k], 5.0);
            assert_eq!(after[0].data[k], if weak { 0.0 } else { scene.conf[0].data[k] }, "pixel ({x}, {y})");
        }
    }
}

fn walk(dir: &Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else {
            out.push(p);
        }
    }
    out
}

/// `(xyz, rgb, confidence, frame, dynamic)` of a vertex.
type Vertex = ([f32; 3], [u8; 3], f32, i32, u8);

/// Every vertex, through ply-rs-bw.
fn read_ply(path: &Path) -> Vec<Vertex> {
    use ply_rs_bw::parser::Parser;
    use ply_rs_bw::ply::{DefaultElement, Property};
    let mut f = std::io::BufReader::new(std::fs::File::open(path).unwrap());
    let ply = Parser::<DefaultElement>::new().read_ply(&mut f).unwrap();
    let props: Vec<&str> = ply.header.elements["vertex"].properties.keys().map(|k| k.as_str()).collect();
    assert_eq!(props, ["x", "y", "z", "red", "green", "blue", "confidence", "frame", "dynamic"]);
    ply.payload["vertex"]
        .iter()
        .map(|v| {
            let fl = |k: &str| match v[k] {
                Property::Float(x) => x,
                ref o => panic!("{k}: {o:?}"),
            };
            let uc = |k: &str| match v[k] {
                Property::UChar(x) => x,
                ref o => panic!("{k}: {o:?}"),
            };
            let fr = match v["frame"] {
                Property::Int(x) => x,
                ref o => panic!("frame: {o:?}"),
            };
            ([fl("x"), fl("y"), fl("z")], [uc("red"), uc("green"), uc("blue")], fl("confidence"), fr, uc("dynamic"))
        })
        .collect()
}
