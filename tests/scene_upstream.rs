//! Our global alignment against upstream's `PointCloudOptimizer` on the same input
//! (`tests/fixtures/scene/upstream_ga.safetensors`, see its README): the loss and every gradient
//! at upstream's initialisation, the whole 300-iteration run from there, and our own
//! initialisation beside upstream's.

use d2viz::dynamic::analysis::PairPoints;
use d2viz::dynamic::{PointMap, ScalarMap};
use d2viz::scene::params::{EDGE_DIM, IMAGE_DIM, field};
use d2viz::scene::{AlignOptions, Aligner, FrameImage, PairPrediction, PairSet};
use safetensors::SafeTensors;
use safetensors::tensor::Dtype;

struct Fixture {
    bytes: Vec<u8>,
}

impl Fixture {
    fn open() -> Self {
        let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/scene/upstream_ga.safetensors");
        Self { bytes: std::fs::read(p).expect("fixture") }
    }
    fn get(&self, k: &str) -> (Vec<usize>, Vec<f64>) {
        let st = SafeTensors::deserialize(&self.bytes).unwrap();
        let t = st.tensor(k).unwrap_or_else(|_| panic!("{k}"));
        let v = match t.dtype() {
            Dtype::F32 => t.data().chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().unwrap()) as f64).collect(),
            Dtype::F64 => t.data().chunks_exact(8).map(|b| f64::from_le_bytes(b.try_into().unwrap())).collect(),
            Dtype::I32 => t.data().chunks_exact(4).map(|b| i32::from_le_bytes(b.try_into().unwrap()) as f64).collect(),
            d => panic!("{k}: {d:?}"),
        };
        (t.shape().to_vec(), v)
    }
}

fn pair_set(fx: &Fixture) -> PairSet {
    let (s, edges) = fx.get("edges");
    let (ps, pi) = fx.get("pred_i");
    let (h, w) = (ps[1], ps[2]);
    let px = w * h;
    let (_, pj) = fx.get("pred_j");
    let (_, ci) = fx.get("conf_i");
    let (_, cj) = fx.get("conf_j");
    let n = edges.iter().fold(0.0f64, |a, &b| a.max(b)) as usize + 1;
    let pts = |v: &[f64], e: usize| PointMap { width: w, height: h, data: v[e * px * 3..(e + 1) * px * 3].chunks(3).map(|c| [c[0] as f32, c[1] as f32, c[2] as f32]).collect() };
    let conf = |v: &[f64], e: usize| ScalarMap { width: w, height: h, data: v[e * px..(e + 1) * px].iter().map(|&c| c as f32).collect() };
    let pairs = (0..s[0])
        .map(|e| PairPrediction {
            i: edges[2 * e] as usize,
            j: edges[2 * e + 1] as usize,
            points: PairPoints { pts1: pts(&pi, e), pts2: pts(&pj, e), conf1: conf(&ci, e), conf2: conf(&cj, e), dyn_prob1: None, dyn_prob2: None },
        })
        .collect();
    let frames = (0..n).map(|k| FrameImage { name: format!("f{k}"), index: k, width: w, height: h, rgb: vec![0; px * 3].into() }).collect();
    PairSet::new(frames, pairs).unwrap()
}

/// Our flat parameter vector from upstream's parameters under `prefix` (`init.` or `final.`).
fn upstream_params(fx: &Fixture, al: &Aligner<'_>, prefix: &str) -> Vec<f64> {
    let l = &al.params.layout;
    let mut v = vec![0.0; l.len];
    let (_, poses) = fx.get(&format!("{prefix}im_poses"));
    let (_, focals) = fx.get(&format!("{prefix}im_focals"));
    let (_, pw) = fx.get(&format!("{prefix}pw_poses"));
    let (_, depth) = fx.get(&format!("{prefix}im_depthmaps"));
    for n in 0..l.n_images() {
        let b = l.image(n);
        v[b..b + 7].copy_from_slice(&poses[7 * n..7 * n + 7]);
        v[b + field::FOCAL] = focals[n];
        let r = l.depth(n);
        let len = r.len();
        v[r].copy_from_slice(&depth[n * len..(n + 1) * len]);
    }
    for e in 0..l.n_edges {
        let b = l.edge(e);
        v[b..b + EDGE_DIM].copy_from_slice(&pw[EDGE_DIM * e..EDGE_DIM * (e + 1)]);
    }
    v
}

/// Our gradient against upstream's (autograd, f32) under `prefix`, group by group, within `tol`
/// of each group's largest gradient.
fn check_gradients(fx: &Fixture, al: &Aligner<'_>, grad: &[f64], prefix: &str, tol: f64) {
    let l = &al.params.layout;
    let (_, g_poses) = fx.get(&format!("{prefix}im_poses"));
    let (_, g_focals) = fx.get(&format!("{prefix}im_focals"));
    let (_, g_pw) = fx.get(&format!("{prefix}pw_poses"));
    let (_, g_depth) = fx.get(&format!("{prefix}im_depthmaps"));
    let (mut poses, mut focals, mut depth) = (Vec::new(), Vec::new(), Vec::new());
    for n in 0..l.n_images() {
        poses.extend_from_slice(&grad[l.image(n)..l.image(n) + 7]);
        focals.push(grad[l.image(n) + field::FOCAL]);
        depth.extend_from_slice(&grad[l.depth(n)]);
    }
    let pw: Vec<f64> = (0..l.n_edges).flat_map(|e| grad[l.edge(e)..l.edge(e) + EDGE_DIM].to_vec()).collect();
    for (what, ours, theirs) in [("image poses", &poses, &g_poses), ("focals", &focals, &g_focals), ("pair poses", &pw, &g_pw), ("depth maps", &depth, &g_depth)] {
        let scale = theirs.iter().fold(0.0f64, |a, b| a.max(b.abs()));
        let worst = ours.iter().zip(theirs.iter()).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        eprintln!("{prefix}{what}: worst {worst:.3e} of {scale:.3e}");
        assert!(worst < tol * scale, "{prefix}{what}: worst difference {worst} (largest gradient {scale})");
    }
}

#[test]
fn loss_and_gradients_equal_upstreams() {
    let fx = Fixture::open();
    let pairs = pair_set(&fx);
    let mut al = Aligner::new(&pairs, None, &AlignOptions::default()).unwrap();
    for prefix in ["init.", "mid.", "final."] {
        al.params.values = upstream_params(&fx, &al, prefix);
        let (loss, grad) = al.loss_and_grad();
        let want = fx.get(&format!("{prefix}loss")).1[0];
        // Upstream sums in f32: ~1e-7 relative per operation.
        assert!((loss - want).abs() < 1e-5 * want, "{prefix} loss {loss} vs upstream {want}");
        // Gradients at a generic point (iteration 5). At the initialisation the first tree
        // edge's view 1 coincides with the world, so its residuals are f32 rounding and their
        // directions (the norm's gradient) noise in both codes; at the optimum the gradients are
        // sums that cancel down to that noise.
        if prefix == "mid." {
            // f32 autograd against our f32 kernel: 1e-4 of each group's largest gradient.
            check_gradients(&fx, &al, &grad, "mid_grad.", 1e-4);
        }
    }
    assert_eq!(IMAGE_DIM, 10);
}

#[test]
fn optimisation_from_upstreams_initialisation_ends_where_upstreams_does() {
    let fx = Fixture::open();
    let pairs = pair_set(&fx);
    let mut al = Aligner::new(&pairs, None, &AlignOptions::default()).unwrap();
    al.params.values = upstream_params(&fx, &al, "init.");
    let losses = al.run(|_| {}, None).unwrap();
    let (_, want) = fx.get("losses");
    let final_want = fx.get("final.loss").1[0];
    let fin = al.loss();
    eprintln!("loss {} → {fin} (upstream {} → {final_want})", losses[0], want[0]);
    let scene = al.scene();
    let (_, c2w) = fx.get("final.cam2world");
    let (_, focals) = fx.get("final.focals");
    let (_, depth) = fx.get("final.depth");
    // Adam's first steps move every parameter by about ±lr whatever its gradient's size, so
    // where a gradient is rounding noise (the coincident residuals of the initialisation) the two
    // runs step differently; they still end at the same minimum. Measured: loss 2.5e-6 apart,
    // poses 3.1e-4, focals 1.4e-4, depths 2.4e-4 (relative).
    assert!((fin - final_want).abs() < 1e-4 * final_want, "final loss {fin} vs upstream {final_want}");
    for n in 0..4 {
        let m = scene.cam_to_world[n].to_homogeneous();
        let d = (0..16).map(|k| (m[(k / 4, k % 4)] - c2w[16 * n + k]).abs()).fold(0.0, f64::max);
        let px = scene.depth[n].data.len();
        let dd = scene.depth[n].data.iter().zip(&depth[n * px..]).map(|(a, b)| (*a as f64 / b - 1.0).abs()).fold(0.0, f64::max);
        assert!(d < 1e-3 && (scene.focal[n] / focals[n] - 1.0).abs() < 1e-3 && dd < 1e-3, "camera {n}: pose {d:.2e}, focal {}, depth {dd:.2e}", scene.focal[n] / focals[n] - 1.0);
    }
}

#[test]
fn our_initialisation_matches_upstreams() {
    let fx = Fixture::open();
    let pairs = pair_set(&fx);
    let ours = Aligner::new(&pairs, None, &AlignOptions::default()).unwrap();
    let mut theirs = Aligner::new(&pairs, None, &AlignOptions::default()).unwrap();
    theirs.params.values = upstream_params(&fx, &theirs, "init.");
    // Every pair similarity: the same weighted Umeyama on the same world points.
    for (e, (a, b)) in ours.params.edges().iter().zip(theirs.params.edges()).enumerate() {
        assert!((a.scale / b.scale - 1.0).abs() < 1e-5, "edge {e}: scale {} vs {}", a.scale, b.scale);
        assert!((a.rotation - b.rotation).abs().max() < 1e-5, "edge {e}: rotation");
    }
    let (a, b) = (ours.scene(), theirs.scene());
    // Poses from the tree walk match; camera 1 gets its pose from PnP (our EPnP + LM against
    // OpenCV's SQPnP on the same noisy points).
    for n in 0..4 {
        let d = (a.cam_to_world[n].to_homogeneous() - b.cam_to_world[n].to_homogeneous()).abs().max();
        assert!(d < if n == 1 { 2e-2 } else { 1e-5 }, "camera {n}: pose differs by {d:.2e}");
    }
    // Focals: camera 3 (the first edge's view 1) and camera 1 (its PnP focal) match. Upstream's
    // walk reads the previous edge's view 1 for cameras 0 and 2, so they carry camera 3's focal;
    // ours are their own (see `scene::init`).
    let truth = fx.get("true_focal").1[0];
    for n in [1, 3] {
        assert!((a.focal[n] / b.focal[n] - 1.0).abs() < 1e-6, "camera {n}: focal {} vs {}", a.focal[n], b.focal[n]);
    }
    for n in [0, 2] {
        assert_eq!(b.focal[n] as f32, b.focal[3] as f32, "upstream's slip");
        assert_ne!(a.focal[n] as f32, a.focal[3] as f32);
    }
    // Each is the Weiszfeld focal of the camera's own prediction, within the ±3 % per-pair error.
    assert!(a.focal.iter().all(|f| (f / truth - 1.0).abs() < 0.03), "{:?} vs {truth}", a.focal);
}
