//! `d2viz snapshot --scene DIR`: the sequence views of a `reconstruct` output, headless, at one
//! frame or every frame (`--frames all`), the same bytes on every run; bad frames and views get
//! a one-line error.

mod seq_common;

use std::path::Path;
use std::process::Command;

fn snapshot(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_d2viz")).arg("snapshot").args(args).output().unwrap()
}

fn files(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).collect();
    v.sort();
    v
}

#[test]
fn snapshot_scene_every_frame_is_deterministic() {
    let tmp = tempfile::Builder::new().prefix("d2viz-seq-snap-").tempdir().unwrap();
    let scene = tmp.path().join("scene");
    d2viz::scene::export::write_scene(&scene, &seq_common::aligned(), &Default::default(), &[]).unwrap();
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    for out in [&a, &b] {
        let o = snapshot(&["--scene", scene.to_str().unwrap(), "--view", "3d,timeline,depth,dynamic", "--frames", "all", "--render-size", "240x160", "--camera", "20,-15,1.2", "--out", out.to_str().unwrap()]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    let names = files(&a);
    let want: Vec<String> = ["3d", "depth", "dynamic", "timeline"].iter().flat_map(|v| (0..seq_common::FRAMES).map(move |k| format!("{v}_{k:04}.png"))).collect();
    assert_eq!(names, want);
    for n in &names {
        assert_eq!(std::fs::read(a.join(n)).unwrap(), std::fs::read(b.join(n)).unwrap(), "{n} differs between runs");
    }
    // The 4D view changes with the frame (the sphere moves); the image is the canvas size.
    let f0 = image::open(a.join("3d_0000.png")).unwrap().to_rgba8();
    let f4 = image::open(a.join("3d_0004.png")).unwrap().to_rgba8();
    assert_eq!(f0.dimensions(), (240, 160));
    assert!(f0.pixels().zip(f4.pixels()).filter(|(p, q)| p != q).count() > 200);

    // One frame: <view>.png.
    let one = tmp.path().join("one");
    let o = snapshot(&["--scene", scene.to_str().unwrap(), "--view", "3d", "--frame", "2", "--render-size", "240x160", "--out", one.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(files(&one), ["3d.png"]);

    for (args, needle) in [
        (vec!["--frame", "9"], "--frame 9"),
        (vec!["--view", "flow"], "--view `flow` with --scene"),
    ] {
        let mut all = vec!["--scene", scene.to_str().unwrap(), "--out", one.to_str().unwrap()];
        all.extend(args);
        let o = snapshot(&all);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(needle), "{err}");
    }
    let o = snapshot(&["--scene", tmp.path().join("missing").to_str().unwrap(), "--out", one.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("missing") && err.contains("scene.safetensors"), "{err}");
}
