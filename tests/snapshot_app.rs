//! `d2viz snapshot --view app` (issue 20's acceptance): the whole window as the app draws it,
//! opened the way `d2viz` opens its arguments — the bundled random-weight checkpoint with
//! `--backend auto` (on a machine without a hardware GPU the panel carries the CPU-only note)
//! on a pair, on a folder of frames, and on a `reconstruct` output — writes app.png at
//! `--render-size` and layout.json, where the side panel is at most 40 % of the width and each
//! of the four tiles at least 300 px wide.

mod seq_common;

use std::path::{Path, PathBuf};
use std::process::Command;

const MODEL: &str = "assets/checkpoints/dust3r-tiny-512dpt-RANDOM-WEIGHTS.pth";

fn repo(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(p)
}

/// Runs `d2viz snapshot --view app --render-size 1280x720 ARGS --out OUT`; returns stderr.
fn snapshot_app(args: &[&str], out: &Path) -> String {
    let o = Command::new(env!("CARGO_BIN_EXE_d2viz"))
        .env_remove("DISPLAY")
        .env_remove("WAYLAND_DISPLAY")
        .args(["snapshot", "--view", "app", "--render-size", "1280x720"])
        .args(args)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(o.status.success(), "snapshot --view app {args:?} failed: {err}");
    err
}

/// layout.json as the issue specifies it, checked against the rules; returns the tile names.
fn check(out: &Path) -> Vec<String> {
    let png = image::open(out.join("app.png")).unwrap().to_rgba8();
    assert_eq!(png.dimensions(), (1280, 720));
    let colours: std::collections::HashSet<[u8; 4]> = png.pixels().map(|p| p.0).collect();
    assert!(colours.len() > 500, "app.png looks empty ({} colours)", colours.len());
    let j: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("layout.json")).unwrap()).unwrap();
    let mut keys: Vec<&str> = j.as_object().unwrap().keys().map(String::as_str).collect();
    keys.sort();
    assert_eq!(keys, ["side_panel", "tiles", "window"], "{j}");
    assert_eq!((j["window"]["w"].as_f64(), j["window"]["h"].as_f64()), (Some(1280.0), Some(720.0)), "{j}");
    let side = &j["side_panel"];
    let sw = side["w"].as_f64().unwrap_or_else(|| panic!("no side panel: {j}"));
    assert!(sw <= 0.4 * 1280.0, "side panel {sw} px wide: {j}");
    for k in ["x", "y", "h"] {
        assert!(side[k].is_number(), "side_panel.{k}: {j}");
    }
    let tiles = j["tiles"].as_array().unwrap();
    assert_eq!(tiles.len(), 4, "{j}");
    for t in tiles {
        let (x, w, h) = (t["x"].as_f64().unwrap(), t["w"].as_f64().unwrap(), t["h"].as_f64().unwrap());
        assert!(w >= 300.0 && h >= 200.0, "tile {t}");
        assert!(x >= side["x"].as_f64().unwrap() + sw - 0.5 && x + w <= 1280.5, "tile {t} overlaps the panel or leaves the window");
    }
    tiles.iter().map(|t| t["name"].as_str().unwrap().to_string()).collect()
}

/// The note the engine writes here for `--backend auto` (the CPU-only one on a machine without
/// a hardware GPU), which the panel shows and the command repeats on stderr.
fn auto_note() -> String {
    let engine = d2viz::engine::Engine::load(repo(MODEL).to_str().unwrap(), d2viz::engine::BackendChoice::Auto).unwrap();
    engine.choice_note.expect("auto says how it chose")
}

#[test]
fn snapshot_app_of_a_pair_with_the_bundled_checkpoint() {
    let tmp = tempfile::Builder::new().prefix("d2viz-snapshot-app-").tempdir().unwrap();
    let out = tmp.path().join("pair");
    let (a, b) = (repo("assets/pairs/static_leuven/a.jpg"), repo("assets/pairs/static_leuven/b.jpg"));
    let err = snapshot_app(&["--model", repo(MODEL).to_str().unwrap(), a.to_str().unwrap(), b.to_str().unwrap()], &out);
    assert_eq!(check(&out), ["3d", "pair", "attention", "maps"]);
    let note = auto_note();
    assert!(err.contains(&note), "stderr lacks the backend note `{note}`: {err}");
    assert!(!err.contains("warning: layout"), "{err}");
}

#[test]
fn snapshot_app_of_a_folder_of_frames_and_of_a_reconstruct_output() {
    let tmp = tempfile::Builder::new().prefix("d2viz-snapshot-app-seq-").tempdir().unwrap();
    let frames = tmp.path().join("frames");
    std::fs::create_dir(&frames).unwrap();
    for (i, f) in ["assets/pairs/dynamic_basketball/a.png", "assets/pairs/dynamic_basketball/b.png", "assets/pairs/dynamic_rubberwhale/a.png"].iter().enumerate() {
        std::fs::copy(repo(f), frames.join(format!("frame_{i:04}.png"))).unwrap();
    }
    let out = tmp.path().join("frames-app");
    // At 224 (the pipeline and alignment on fewer pixels): the layout is what is checked.
    let err = snapshot_app(&["--model", repo(MODEL).to_str().unwrap(), "--size", "224", frames.to_str().unwrap()], &out);
    assert_eq!(check(&out), ["4d", "frame", "timeline", "pairs"]);
    assert!(err.contains(&auto_note()), "{err}");

    // A reconstruct output opens at once (no network); --frame picks the frame on show.
    let scene = tmp.path().join("scene");
    d2viz::scene::export::write_scene(&scene, &seq_common::aligned(), &Default::default(), &[]).unwrap();
    let out2 = tmp.path().join("scene-app");
    snapshot_app(&["--scene", scene.to_str().unwrap(), "--frame", "2"], &out2);
    assert_eq!(check(&out2), ["4d", "frame", "timeline", "pairs"]);
    let out3 = tmp.path().join("scene-app-4");
    snapshot_app(&["--scene", scene.to_str().unwrap(), "--frame", "4"], &out3);
    assert_ne!(std::fs::read(out2.join("app.png")).unwrap(), std::fs::read(out3.join("app.png")).unwrap(), "the frame on show changed");
}

#[test]
fn snapshot_app_errors_are_one_line() {
    let tmp = tempfile::Builder::new().prefix("d2viz-snapshot-app-err-").tempdir().unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_d2viz"))
        .args(["snapshot", "--view", "app", "--model", "no/such/model.pth", "x.png", "y.png", "--out"])
        .arg(tmp.path())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("nothing opened") && err.contains("no/such/model.pth"), "{err}");
}

fn pngs(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).filter(|n| n.ends_with(".png")).collect();
    v.sort();
    v
}

/// Issue 20 item 5: `--view all` writes what can be shown and names what it skipped and why,
/// instead of placeholder pictures; without `--query` the attention views get the centre of image 1.
#[test]
fn snapshot_view_all_skips_what_it_cannot_show_and_says_why() {
    let tmp = tempfile::Builder::new().prefix("d2viz-snapshot-all-").tempdir().unwrap();
    // A synthetic pair's ground truth: no network, so no cross-attention.
    let gt = tmp.path().join("gt");
    let o = Command::new(env!("CARGO_BIN_EXE_d2viz"))
        .args(["snapshot", "--gt", repo("assets/synthetic/sphere_a/gt.safetensors").to_str().unwrap(), "--render-size", "240x160", "--out"])
        .arg(&gt)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert_eq!(pngs(&gt), ["3d.png", "correspondences.png", "dynamic.png", "flow.png", "maps.png", "pair.png"], "{err}");
    for (view, why) in [("attention", "no cross-attention"), ("figure", "no cross-attention"), ("attn-stats", "no cross-attention"), ("received", "no cross-attention"), ("attn-flow", "no cross-attention"), ("compare", "--model-b")] {
        assert!(err.lines().any(|l| l.starts_with(&format!("skipped {view}.png: ")) && l.contains(why)), "{view}: {err}");
    }

    // The random-weight checkpoint: attention, so the figure is drawn at the centre query; the
    // diagnostics need ground truth and are skipped.
    let model = tmp.path().join("model");
    let o = Command::new(env!("CARGO_BIN_EXE_d2viz"))
        .args(["snapshot", "--model", repo("assets/checkpoints/dust3r-tiny-224linear-RANDOM-WEIGHTS.pth").to_str().unwrap()])
        .arg(repo("tests/fixtures/public/images/land_640x480.png"))
        .arg(repo("tests/fixtures/public/images/port_480x640.png"))
        .args(["--backend", "cpu", "--render-size", "240x160", "--out"])
        .arg(&model)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert_eq!(pngs(&model), ["3d.png", "attention.png", "attn-flow.png", "correspondences.png", "dynamic.png", "figure.png", "flow.png", "maps.png", "pair.png", "received.png"], "{err}");
    assert!(err.contains("note: no --query: the query is the centre of image 1 (112, 112)"), "224 crops to 224×224: {err}");
    assert!(err.lines().any(|l| l.starts_with("skipped attn-stats.png: ") && l.contains("ground-truth flow")), "{err}");
    // The figure shows the query's attention maps, not a one-line placeholder: many colours.
    let figure = image::open(model.join("figure.png")).unwrap().to_rgba8();
    let colours: std::collections::HashSet<[u8; 4]> = figure.pixels().map(|p| p.0).collect();
    assert!(colours.len() > 300, "figure.png has {} colours", colours.len());
}
