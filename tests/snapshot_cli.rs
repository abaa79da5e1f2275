//! `d2viz snapshot` end to end on the fixture checkpoint (224 linear, random weights), with no
//! display: every view is written, non-blank, the query marker is drawn at the query pixel and
//! the attention heatmap's peak lies on the most attended token.

use std::path::{Path, PathBuf};
use std::process::Command;

use d2viz::app::widgets::{QUERY_COLOR, pair_layout, screen_of};
use d2viz::app::widgets::View2d;
use d2viz::engine::{BackendChoice, Engine, RunOptions};
use d2viz::prediction::Direction;
use d2viz::render::colormap::Colormap;
use egui::{Rect, pos2};

const W: u32 = 480;
const H: u32 = 300;

fn repo(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(p)
}

fn snapshot(out: &Path, extra: &[&str]) {
    let status = Command::new(env!("CARGO_BIN_EXE_d2viz"))
        .env_remove("DISPLAY")
        .env_remove("WAYLAND_DISPLAY")
        .args(["snapshot", "--model"])
        .arg(repo("assets/checkpoints/dust3r-tiny-224linear-RANDOM-WEIGHTS.pth"))
        .arg(repo("tests/fixtures/public/images/land_640x480.png"))
        .arg(repo("tests/fixtures/public/images/port_480x640.png"))
        .arg("--out")
        .arg(out)
        .args(["--render-size", &format!("{W}x{H}"), "--backend", "cpu"])
        .args(extra)
        .output()
        .unwrap();
    assert!(status.status.success(), "snapshot failed: {}", String::from_utf8_lossy(&status.stderr));
}

fn load(p: &Path) -> image::RgbaImage {
    image::open(p).unwrap_or_else(|e| panic!("{}: {e}", p.display())).to_rgba8()
}

fn near(a: [u8; 4], b: [u8; 3], tol: i32) -> bool {
    (0..3).all(|k| (a[k] as i32 - b[k] as i32).abs() <= tol)
}

fn view_rect() -> Rect {
    Rect::from_min_max(pos2(8.0, 8.0), pos2(W as f32 - 8.0, H as f32 - 8.0))
}

#[test]
fn snapshot_writes_every_view_with_query_and_attention_peak() {
    let tmp = tempfile::Builder::new().prefix("d2viz-snapshot-cli-").tempdir().unwrap();
    let out = tmp.path().to_path_buf();
    let (qx, qy) = (70usize, 150usize);
    snapshot(&out, &["--query", &format!("{qx},{qy}"), "--layer", "2", "--head", "mean"]);

    let mut images = Vec::new();
    for v in ["3d", "pair", "attention", "maps", "correspondences", "dynamic", "flow"] {
        let img = load(&out.join(format!("{v}.png")));
        assert_eq!(img.dimensions(), (W, H));
        let distinct: std::collections::HashSet<[u8; 4]> = img.pixels().map(|p| p.0).collect();
        assert!(distinct.len() > 200, "{v}.png looks blank ({} colours)", distinct.len());
        images.push(img);
    }

    // 224 checkpoints crop both images to 224×224.
    let size = (224usize, 224usize);
    let imgs = pair_layout(view_rect(), [size, size], &View2d::default()).1;
    let q = screen_of(imgs[0], size, [qx as f32 + 0.5, qy as f32 + 0.5]);
    let qc = [QUERY_COLOR.r(), QUERY_COLOR.g(), QUERY_COLOR.b()];
    let pair = &images[1];
    let ring = (-10..=10)
        .flat_map(|dy| (-10..=10).map(move |dx| (dx, dy)))
        .filter(|&(dx, dy)| near(pair.get_pixel((q.x as i32 + dx) as u32, (q.y as i32 + dy) as u32).0, qc, 40))
        .count();
    assert!(ring >= 8, "query marker not at the query pixel ({ring} marker pixels)");

    // The most attended token of layer 2 (head mean), computed by the library.
    let engine = Engine::load(repo("assets/checkpoints/dust3r-tiny-224linear-RANDOM-WEIGHTS.pth").to_str().unwrap(), BackendChoice::Cpu).unwrap();
    let pred = engine
        .run_pair(
            &repo("tests/fixtures/public/images/land_640x480.png"),
            &repo("tests/fixtures/public/images/port_480x640.png"),
            &RunOptions { keep_attention: true, ..Default::default() },
        )
        .unwrap();
    let cols = 224 / 16;
    let token = (qy / 16) * cols + qx / 16;
    let row = pred.attention.as_ref().unwrap().row_head_mean(Direction::OneToTwo, 1, token).unwrap();
    let peak = row.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).unwrap().0;
    let lay = d2viz::app::view_attention::layout(view_rect(), [size, size], 0, 3);
    let centre = |t: usize| screen_of(lay.key_img, size, [((t % cols) as f32 + 0.5) * 16.0, ((t / cols) as f32 + 0.5) * 16.0]);
    // At the peak the heatmap is Turbo(1) at the full heatmap opacity (0.7) over the image.
    let att = &images[2];
    let p = centre(peak);
    let got = att.get_pixel(p.x as u32, p.y as u32).0;
    let hot = Colormap::Turbo.map(1.0);
    let red_dominant = got[0] as i32 > got[1] as i32 + 25 && got[0] as i32 > got[2] as i32 + 25;
    let darkest_blue_far = {
        let low = row.iter().enumerate().min_by(|a, b| a.1.total_cmp(b.1)).unwrap().0;
        let f = centre(low);
        att.get_pixel(f.x as u32, f.y as u32).0
    };
    assert!(red_dominant, "peak cell {got:?} is not Turbo's hot end {hot:?}");
    assert!(!(darkest_blue_far[0] as i32 > darkest_blue_far[1] as i32 + 25 && darkest_blue_far[0] as i32 > darkest_blue_far[2] as i32 + 25),
        "the least attended cell is hot too: {darkest_blue_far:?}");

    // Same inputs, same pixels.
    let again = out.join("again");
    snapshot(&again, &["--query", &format!("{qx},{qy}"), "--layer", "2", "--head", "mean", "--view", "pair"]);
    assert_eq!(load(&again.join("pair.png")), images[1], "snapshot is not deterministic");
}

/// Issue 18: the received-attention and attention-flow views come out of `snapshot --view` on
/// the bundled checkpoint, drawn (not a placeholder: the maps and wheels give many colours).
#[test]
fn snapshot_writes_the_received_attention_and_attention_flow_views() {
    let tmp = tempfile::Builder::new().prefix("d2viz-snapshot-attn-maps-").tempdir().unwrap();
    let out = tmp.path().to_path_buf();
    snapshot(&out, &["--view", "received,attn-flow", "--layer", "2", "--head", "1"]);
    for v in ["received", "attn-flow"] {
        let img = load(&out.join(format!("{v}.png")));
        assert_eq!(img.dimensions(), (W, H));
        let distinct: std::collections::HashSet<[u8; 4]> = img.pixels().map(|p| p.0).collect();
        assert!(distinct.len() > 200, "{v}.png looks blank ({} colours)", distinct.len());
    }
}

#[test]
fn snapshot_rejects_a_query_outside_the_image_and_a_bad_layer() {
    let tmp = tempfile::Builder::new().prefix("d2viz-snapshot-cli-bad-").tempdir().unwrap();
    let out = tmp.path().to_path_buf();
    for (args, needle) in [(&["--query", "500,10"][..], "outside image 1"), (&["--layer", "9"][..], "--layer 9")] {
        let o = Command::new(env!("CARGO_BIN_EXE_d2viz"))
            .args(["snapshot", "--model"])
            .arg(repo("assets/checkpoints/dust3r-tiny-224linear-RANDOM-WEIGHTS.pth"))
            .arg(repo("tests/fixtures/public/images/land_640x480.png"))
            .arg(repo("tests/fixtures/public/images/port_480x640.png"))
            .arg("--out")
            .arg(&out)
            .args(["--render-size", "64x64", "--backend", "cpu", "--view", "pair"])
            .args(args)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(needle), "{args:?}: {err}");
    }
}

const SYNTHETIC: &str = "assets/synthetic/sphere_a/gt.safetensors";
/// The synthetic pair's resolution (both views).
const SYN_SIZE: (usize, usize) = (256, 192);
const DW: u32 = 720;
const DH: u32 = 400;

fn d2viz_snapshot(args: &[&str]) {
    let o = Command::new(env!("CARGO_BIN_EXE_d2viz"))
        .env_remove("DISPLAY")
        .env_remove("WAYLAND_DISPLAY")
        .arg("snapshot")
        .args(args)
        .output()
        .unwrap();
    assert!(o.status.success(), "snapshot failed: {}", String::from_utf8_lossy(&o.stderr));
}

fn dyn_rect() -> Rect {
    Rect::from_min_max(pos2(8.0, 8.0), pos2(DW as f32 - 8.0, DH as f32 - 8.0))
}

/// Screen pixels inside a tile's image (one pixel in from its edge) with the image pixel under
/// each: `(screen x, screen y, image x, image y)`.
fn tile_pixels(img: Rect, size: (usize, usize)) -> Vec<(u32, u32, usize, usize)> {
    let inner = img.shrink(1.0);
    let mut out = Vec::new();
    for y in inner.min.y.ceil() as u32..inner.max.y.floor() as u32 {
        for x in inner.min.x.ceil() as u32..inner.max.x.floor() as u32 {
            if let Some((ix, iy)) = d2viz::app::widgets::pixel_at(img, size, pos2(x as f32 + 0.5, y as f32 + 0.5)) {
                out.push((x, y, ix, iy));
            }
        }
    }
    out
}

fn rgb(c: egui::Color32) -> [u8; 3] {
    [c.r(), c.g(), c.b()]
}

/// (precision, recall, count) of the pixels drawn in `color` against a true mask.
fn agreement(png: &image::RgbaImage, img: Rect, truth: &d2viz::dynamic::map::Mask, color: egui::Color32) -> (f64, f64, usize) {
    let (mut tp, mut fp, mut fneg) = (0usize, 0usize, 0usize);
    for (x, y, ix, iy) in tile_pixels(img, SYN_SIZE) {
        let set = near(png.get_pixel(x, y).0, rgb(color), 30);
        match (set, *truth.get(ix, iy)) {
            (true, true) => tp += 1,
            (true, false) => fp += 1,
            (false, true) => fneg += 1,
            _ => {}
        }
    }
    (tp as f64 / (tp + fp).max(1) as f64, tp as f64 / (tp + fneg).max(1) as f64, tp + fp)
}

/// A synthetic pair shown without a network (`--gt` alone: its SDAP targets as predictions of
/// both orders): the derived masks in `dynamic.png` lie on the true moving sphere and the true
/// disocclusions, `--tau` re-thresholds, the pointmap flow in `flow.png` has the true flow's
/// colours on the static background and parts from the camera-induced flow on the sphere, the
/// 3D view draws the dynamic points red and both cameras; `--pred`/`--pred-reverse` files of the
/// same predictions give the same pictures.
#[test]
fn snapshot_of_a_synthetic_pair_marks_the_moving_sphere() {
    use d2viz::app::widgets::{DYNAMIC_COLOR, OCCLUSION_COLOR};
    let tmp = tempfile::Builder::new().prefix("d2viz-snapshot-dynamic-").tempdir().unwrap();
    let out = tmp.path().to_path_buf();
    let gt_path = repo(SYNTHETIC);
    let gt = d2viz::dynamic::formats::read_gt(&gt_path).unwrap();
    let size = format!("{DW}x{DH}");
    let common = ["--render-size", size.as_str(), "--color", "dynamic", "--camera", "35,20,2.4"];
    let gt_s = gt_path.to_str().unwrap();
    let out_s = out.to_str().unwrap();
    d2viz_snapshot(&[&["--gt", gt_s, "--out", out_s, "--view", "dynamic,flow,3d"][..], &common].concat());

    // Columns: overlay, dynamic, occlusion, unmatched, true dynamic, true occlusion; rows: view 1, view 2.
    let cells = d2viz::app::view_dynamic::layout(dyn_rect(), [SYN_SIZE; 2], 6);
    let png = load(&out.join("dynamic.png"));
    assert_eq!(png.dimensions(), (DW, DH));
    for (v, truth) in [(0, gt.dyn1.as_ref().unwrap()), (1, gt.dyn2.as_ref().unwrap())] {
        // Derived from the SDAP targets, the mask misses only the sphere's silhouette ring,
        // where SDAP has no target (dynamic and occluded), ~6 % of the sphere.
        let (precision, recall, _) = agreement(&png, cells[1][v].img, truth, DYNAMIC_COLOR);
        assert!(precision > 0.98 && recall > 0.9, "view {} dynamic: precision {precision}, recall {recall}", v + 1);
    }
    for (v, truth) in [(0, gt.occ1.as_ref().unwrap()), (1, gt.occ2.as_ref().unwrap())] {
        // The forward-backward check adds a ~1 px ring at the silhouette (occlusion IoU ≥ 0.9 in
        // the dynamic bench, ~8 % of the drawn pixels here) and misses almost nothing.
        let (precision, recall, _) = agreement(&png, cells[2][v].img, truth, OCCLUSION_COLOR);
        assert!(precision > 0.9 && recall > 0.95, "view {} occlusion: precision {precision}, recall {recall}", v + 1);
    }

    // The sphere's visible pixels are 28–39 px off the camera-induced flow: τ = 33 px keeps part.
    let tau = out.join("tau33");
    d2viz_snapshot(&[&["--gt", gt_s, "--out", tau.to_str().unwrap(), "--view", "dynamic", "--tau", "33"][..], &common].concat());
    let (precision, _, n33) = agreement(&load(&tau.join("dynamic.png")), cells[1][1].img, gt.dyn2.as_ref().unwrap(), DYNAMIC_COLOR);
    let (_, _, n3) = agreement(&png, cells[1][1].img, gt.dyn2.as_ref().unwrap(), DYNAMIC_COLOR);
    assert!(0 < n33 && n33 < n3 * 9 / 10 && precision > 0.98, "--tau 33: {n33} dynamic pixels drawn, {n3} at τ 3");

    // Flow: columns arrows, pointmap, camera-induced, true.
    let flow = load(&out.join("flow.png"));
    let fcells = d2viz::app::view_dynamic::layout(dyn_rect(), [SYN_SIZE; 2], 4);
    let (dyn2, occ2) = (gt.dyn2.as_ref().unwrap(), gt.occ2.as_ref().unwrap());
    let diff = |a: [u8; 4], b: [u8; 4]| (0..3).map(|k| (a[k] as i32 - b[k] as i32).abs()).sum::<i32>() as f64;
    let (mut still, mut moving) = (Vec::new(), Vec::new());
    for (x, y, ix, iy) in tile_pixels(fcells[1][1].img, SYN_SIZE) {
        let o = fcells[1][1].img.min;
        let at = |c: usize| {
            let p = fcells[c][1].img.min;
            flow.get_pixel((x as f32 - o.x + p.x) as u32, (y as f32 - o.y + p.y) as u32).0
        };
        let (pointmap, camera, truth) = (flow.get_pixel(x, y).0, at(2), at(3));
        if !dyn2.get(ix, iy) && !occ2.get(ix, iy) {
            still.push(diff(pointmap, truth));
        } else if *dyn2.get(ix, iy) && !occ2.get(ix, iy) {
            moving.push(diff(pointmap, camera));
        }
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    // Static pixels: pointmap flow = true flow to < 0.5 px (the bench's EPE bound), under one
    // level of colour on average at a 31 px saturation radius.
    assert!(still.len() > 5000 && mean(&still) < 1.0, "static background: colour difference {} over {}", mean(&still), still.len());
    assert!(moving.len() > 500 && mean(&moving) > 60.0, "sphere: pointmap vs camera-induced {} over {}", mean(&moving), moving.len());

    // 3D: red dynamic points, view 1's orange and view 2's blue camera.
    let view3d = load(&out.join("3d.png"));
    let count = |c: [u8; 3]| view3d.pixels().filter(|p| near(p.0, c, 30)).count();
    let (red, orange, blue) = (count(rgb(DYNAMIC_COLOR)), count([245, 143, 41]), count([46, 140, 245]));
    assert!(red > 2000 && orange > 200 && blue > 200, "3d.png: {red} red, {orange} orange, {blue} blue pixels");

    // The same predictions as `infer` files.
    let (fwd, rev, _) = d2viz::dynamic::pair_analysis::ground_truth_predictions(&gt_path).unwrap();
    let (fp, rp) = (out.join("fwd.safetensors"), out.join("rev.safetensors"));
    fwd.save(&fp, None, None).unwrap();
    rev.save(&rp, None, None).unwrap();
    let files = out.join("files");
    let args = ["--pred", fp.to_str().unwrap(), "--pred-reverse", rp.to_str().unwrap(), "--gt", gt_s, "--out", files.to_str().unwrap(), "--view", "dynamic"];
    d2viz_snapshot(&[&args[..], &common].concat());
    assert_eq!(load(&files.join("dynamic.png")), png, "--pred/--pred-reverse/--gt differ from --gt alone");
}

/// Issue 8 item 5 in the views: with one order (no reverse run, so no occlusion mask) the pixels
/// of view 2 unseen in view 1 are drawn as unmatched, and the dynamic tile is the moving sphere
/// alone instead of the sphere and the disocclusions.
#[test]
fn one_order_shows_unmatched_pixels_and_keeps_them_out_of_the_dynamic_mask() {
    use d2viz::app::widgets::{DYNAMIC_COLOR, UNMATCHED_COLOR};
    let tmp = tempfile::Builder::new().prefix("d2viz-snapshot-one-order-").tempdir().unwrap();
    let out = tmp.path().to_path_buf();
    let gt_path = repo(SYNTHETIC);
    let gt = d2viz::dynamic::formats::read_gt(&gt_path).unwrap();
    let size = format!("{DW}x{DH}");
    d2viz_snapshot(&["--gt", gt_path.to_str().unwrap(), "--out", out.to_str().unwrap(), "--view", "dynamic", "--single-order", "--render-size", &size]);
    let cells = d2viz::app::view_dynamic::layout(dyn_rect(), [SYN_SIZE; 2], 6);
    let png = load(&out.join("dynamic.png"));
    let (dyn2, occ2) = (gt.dyn2.as_ref().unwrap(), gt.occ2.as_ref().unwrap());
    // As with both orders, less the silhouette ring SDAP has no target for (see above).
    let (precision, recall, _) = agreement(&png, cells[1][1].img, dyn2, DYNAMIC_COLOR);
    assert!(precision > 0.98 && recall > 0.9, "one-order dynamic: precision {precision}, recall {recall}");
    // Unmatched = the truly occluded pixels, but for a ring about two pixels wide where the unseen
    // region meets the seen one, and the occluded sphere pixels that have no SDAP point at all.
    let (precision, recall, n) = agreement(&png, cells[3][1].img, occ2, UNMATCHED_COLOR);
    assert!(n > 1000 && precision > 0.98 && recall > 0.7, "unmatched: precision {precision}, recall {recall} of {n}");
}

#[test]
fn flags_and_every_pair_are_checked_before_the_first_pair_runs() {
    let tmp = tempfile::Builder::new().prefix("d2viz-snapshot-cli-check-").tempdir().unwrap();
    let run = |args: &[&str]| {
        let o = Command::new(env!("CARGO_BIN_EXE_d2viz")).arg("snapshot").args(args).output().unwrap();
        assert!(!o.status.success(), "{args:?} should fail");
        String::from_utf8_lossy(&o.stderr).into_owned()
    };
    let img = repo("tests/fixtures/public/images/land_640x480.png");
    let img = img.to_str().unwrap();
    let out = tmp.path().join("out");
    let out_s = out.to_str().unwrap();
    // The selection's syntax before the checkpoint is opened (it does not exist).
    let err = run(&["--model", "no/such/model.pth", img, img, "--out", out_s, "--layer", "first"]);
    assert!(err.contains("--layer `first`") && !err.contains("no/such"), "{err}");
    // A bad second line of --pairs is found before the first pair runs and writes its views.
    let list = tmp.path().join("pairs.txt");
    std::fs::write(&list, format!("{img} {img}\n{img} no/such/image.png\n")).unwrap();
    let model = repo("assets/checkpoints/dust3r-tiny-224linear-RANDOM-WEIGHTS.pth");
    let base = ["--model", model.to_str().unwrap(), "--pairs", list.to_str().unwrap(), "--out", out_s, "--backend", "cpu", "--view", "pair", "--render-size", "64x64"];
    let err = run(&base);
    assert!(err.contains("--pairs line 2") && err.contains("no/such/image.png"), "{err}");
    assert!(!out.exists(), "line 1 ran before line 2 was checked");
    // So is a query that only the second pair's image 1 (a portrait, 384×512 at size 512) is
    // too narrow for.
    let (land, port) = (repo("tests/fixtures/public/images/land_640x480.png"), repo("tests/fixtures/public/images/port_480x640.png"));
    let (land, port) = (land.to_str().unwrap(), port.to_str().unwrap());
    std::fs::write(&list, format!("{land} {port}\n{port} {land}\n")).unwrap();
    let err = run(&[&base[..], &["--size", "512", "--query", "450,10"]].concat());
    assert!(err.contains("--query 450,10") && err.contains("--pairs line 2") && err.contains("384x512"), "{err}");
    assert!(!out.exists());
}

/// The shared argument groups reach the snapshot and the window: the analysis' τ, t and PnP
/// confidence, and the cpu options (`--threads`) that the app's and the snapshot's engines load with.
#[test]
fn snapshot_and_the_window_take_the_shared_analysis_and_cpu_options() {
    use clap::{CommandFactory, Parser};
    use d2viz::cli::{Cli, Command};
    Cli::command().debug_assert();
    let cli = Cli::try_parse_from(["d2viz", "--threads", "2", "a.png", "b.png"]).unwrap();
    assert_eq!(cli.cpu.options().threads, Some(2));
    assert_eq!(cli.images.len(), 2);
    let cli = Cli::try_parse_from(["d2viz", "snapshot", "--pred", "p.safetensors", "--out", "o", "--conf-threshold", "5", "--tau", "2", "--threads", "3"]).unwrap();
    let Some(Command::Snapshot(a)) = cli.command else { panic!("a snapshot command") };
    let p = a.analysis.params();
    assert_eq!((p.conf_threshold, p.tau, p.t), (5.0, 2.0, 1.0));
    assert_eq!(a.cpu.options().threads, Some(3));
}
