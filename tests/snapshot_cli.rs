//! `d2viz snapshot` end to end on the fixture checkpoint (224 linear, random weights), with no
//! display: every view is written, non-blank, the query marker is drawn at the query pixel and
//! the attention heatmap's peak lies on the most attended token.

use std::path::{Path, PathBuf};
use std::process::Command;

use d2viz::app::widgets::{QUERY_COLOR, pair_layout, screen_of};
use d2viz::app::state::View2d;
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
        .arg(repo("tests/fixtures/public/model_L.pth"))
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
    let out = std::env::temp_dir().join(format!("d2viz_snapshot_cli_{}", std::process::id()));
    let (qx, qy) = (70usize, 150usize);
    snapshot(&out, &["--query", &format!("{qx},{qy}"), "--layer", "2", "--head", "mean"]);

    let mut images = Vec::new();
    for v in ["3d", "pair", "attention", "maps", "correspondences"] {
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
    let engine = Engine::load(repo("tests/fixtures/public/model_L.pth").to_str().unwrap(), BackendChoice::Cpu).unwrap();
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
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn snapshot_rejects_a_query_outside_the_image_and_a_bad_layer() {
    let out = std::env::temp_dir().join(format!("d2viz_snapshot_cli_bad_{}", std::process::id()));
    for (args, needle) in [(&["--query", "500,10"][..], "outside image 1"), (&["--layer", "9"][..], "--layer 9")] {
        let o = Command::new(env!("CARGO_BIN_EXE_d2viz"))
            .args(["snapshot", "--model"])
            .arg(repo("tests/fixtures/public/model_L.pth"))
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
    let _ = std::fs::remove_dir_all(&out);
}
