//! The sequence pipeline over a faked [`PairNetwork`]: each image encoded once, each planned
//! pair decoded once and handed back in the plan's order with the network's own points, and the
//! dynamic analysis and alignment run on the network's thread pool (not rayon's global one) —
//! with a real engine too, and for `align` on the pool of its `--threads`.

mod common;

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use d2viz::config::{ConfMode, DepthMode, ModelConfig};
use d2viz::engine::{Engine, PairNetwork};
use d2viz::error::Result;
use d2viz::model::{ForwardOptions, ForwardOutput};
use d2viz::scene::graph::SceneGraph;
use d2viz::scene::pipeline::{Control, Progress, ReconstructOptions, Stage, reconstruct};
use d2viz::tensor::HostTensor;

const PATCH: usize = 16;
/// Camera `k` sits at `(BASELINE·k, 0, 0)` looking down +z.
const BASELINE: f32 = 0.1;
/// Raw confidence: `1 + e^1.5` after the exp post-processing.
const RAW_CONF: f32 = 1.5;

/// A network whose encoder tokens name the image (its index in encoding order) and whose
/// heads give the pointmaps of a still bumpy surface seen by cameras on a line.
struct FakeNet {
    config: ModelConfig,
    pool: rayon::ThreadPool,
    encoded: Arc<AtomicUsize>,
    decoded: Arc<Mutex<Vec<(usize, usize)>>>,
}

impl FakeNet {
    /// `threads` unlike rayon's global pool, so work run there would see another count.
    fn new(threads: usize) -> Self {
        let mut config = ModelConfig::dust3r_512_dpt();
        config.patch_size = PATCH;
        config.depth_mode = DepthMode::Linear;
        config.conf_mode = ConfMode::Exp { vmin: 1.0, vmax: f64::INFINITY };
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().expect("pool");
        Self { config, pool, encoded: Arc::default(), decoded: Arc::default() }
    }
}

/// The surface point of camera `k`'s pixel `(u, v)` in camera `to`'s frame.
fn point(k: usize, to: usize, u: usize, v: usize, (h, w): (usize, usize)) -> [f32; 3] {
    let f = w as f32;
    let z = 2.0 + 0.3 * (u as f32 / 5.0).sin() * (v as f32 / 7.0).cos();
    let x = (u as f32 + 0.5 - w as f32 / 2.0) / f * z;
    let y = (v as f32 + 0.5 - h as f32 / 2.0) / f * z;
    [x + BASELINE * (k as f32 - to as f32), y, z]
}

/// Raw head output `[4, H, W]` of camera `k` in camera `to`'s frame.
fn raw(k: usize, to: usize, grid: (usize, usize)) -> HostTensor {
    let (h, w) = (grid.0 * PATCH, grid.1 * PATCH);
    let n = h * w;
    let mut data = vec![RAW_CONF; 4 * n];
    for v in 0..h {
        for u in 0..w {
            let p = point(k, to, u, v, (h, w));
            for (c, x) in p.into_iter().enumerate() {
                data[c * n + v * w + u] = x;
            }
        }
    }
    HostTensor { shape: vec![4, h, w], data }
}

fn output(raw1: HostTensor, raw2: HostTensor) -> ForwardOutput {
    ForwardOutput { raw1, raw2, dyn1: None, dyn2: None, attention: None, trace: Vec::new(), stage_seconds: Vec::new() }
}

impl PairNetwork for FakeNet {
    fn config(&self) -> &ModelConfig {
        &self.config
    }

    fn description(&self) -> String {
        "fake".into()
    }

    fn has_dyn_head(&self) -> bool {
        false
    }

    fn forward(&self, _: &HostTensor, _: &HostTensor, _: &ForwardOptions<'_>) -> Result<ForwardOutput> {
        Err(d2viz::Error::invalid("the pipeline encodes each image once, never a whole pair"))
    }

    fn encode(&self, imgs: &[&HostTensor], _: Option<&AtomicBool>) -> Result<Vec<HostTensor>> {
        Ok(imgs
            .iter()
            .map(|_| {
                let k = self.encoded.fetch_add(1, Ordering::SeqCst);
                HostTensor { shape: vec![1, 1], data: vec![k as f32] }
            })
            .collect())
    }

    fn decode_pair(&self, enc1: &HostTensor, grid1: (usize, usize), enc2: &HostTensor, grid2: (usize, usize), _: &ForwardOptions<'_>) -> Result<ForwardOutput> {
        let (i, j) = (enc1.data[0] as usize, enc2.data[0] as usize);
        self.decoded.lock().expect("decoded").push((i, j));
        Ok(output(raw(i, i, grid1), raw(j, i, grid2)))
    }

    fn install(&self, f: &mut (dyn FnMut() + Send)) {
        self.pool.install(f)
    }
}

fn write_frames(dir: &Path, n: usize) -> Vec<PathBuf> {
    std::fs::create_dir_all(dir).expect("dir");
    let (w, h) = (40, 30);
    let t = d2viz::scene::synthetic::generate(&d2viz::scene::synthetic::SceneSpec::still(n, w, h));
    (0..n)
        .map(|k| {
            let p = dir.join(format!("f{k:02}.png"));
            d2viz::dynamic::formats::write_rgb_png(&p, w, h, &t.rgb[k]).expect("png");
            p
        })
        .collect()
}

#[test]
fn the_pipeline_keeps_every_pair_of_the_network_and_aligns_on_its_pool() {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("pipeline_net");
    let paths = write_frames(&dir, 4);
    let threads = rayon::current_num_threads() + 1;
    let net = FakeNet::new(threads);
    let (encoded, decoded) = (net.encoded.clone(), net.decoded.clone());
    let engine = Engine::from_network(Box::new(net), "fake");
    let mut opts = ReconstructOptions { graph: SceneGraph::OneRef { reference: 0 }, size: Some(224), ..Default::default() };
    opts.align.optim.niter = 30;
    let probe = PoolProbe::default();
    let report = |p: &Progress| probe.report(p);
    let ctl = Control { progress: &report, cancel: None, partial: None };
    let r = reconstruct(&engine, &paths, &opts, &ctl, |_, _, _| Ok(())).expect("reconstruct");

    let (planned, graph_pairs) = d2viz::scene::pipeline::planned_pairs(&opts.graph, paths.len(), false).expect("plan");
    assert_eq!(r.graph_pairs, graph_pairs);
    assert_eq!(r.graph_pairs + r.extra_pairs, planned.len());
    let kept: Vec<(usize, usize)> = r.pairs.iter().map(|p| (p.i, p.j)).collect();
    assert_eq!(kept, planned, "every planned pair, in the plan's order");
    assert_eq!(encoded.load(Ordering::SeqCst), paths.len(), "each image encoded once");
    assert_eq!(*decoded.lock().expect("decoded"), planned, "each planned pair decoded once");
    assert!(r.extra_pairs > 0, "the plan has consecutive pairs beyond the graph's");

    for p in &r.pairs {
        let (w, h) = (p.points.pts1.width, p.points.pts1.height);
        for (u, v) in [(0, 0), (w / 2, h / 3), (w - 1, h - 1)] {
            assert_eq!(*p.points.pts1.get(u, v), point(p.i, p.i, u, v, (h, w)), "pair {:?} view 1 at ({u}, {v})", (p.i, p.j));
            assert_eq!(*p.points.pts2.get(u, v), point(p.j, p.i, u, v, (h, w)), "pair {:?} view 2 at ({u}, {v})", (p.i, p.j));
        }
        // The post-processing's own arithmetic: f64, rounded once.
        let conf = (1.0 + (RAW_CONF as f64).exp()) as f32;
        assert!(p.points.conf1.data.iter().chain(&p.points.conf2.data).all(|&c| c == conf));
    }
    probe.check(&[Stage::Dynamic, Stage::Align], threads, "the fake network's run");
}

/// `--threads N` holds beyond the network: a sequence's dynamic analysis and alignment run on
/// the engine's pool, and `align` (no network) on a pool of its `--threads`. The pools are one
/// thread larger than rayon's global one, so work that ran there would see another count.
#[test]
fn reconstruct_and_align_run_on_the_pool_of_their_threads() {
    use d2viz::scene::pipeline::align_sequence;
    let threads = rayon::current_num_threads() + 1;
    let paths = write_frames(&PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("pipeline_net_cpu"), 3);
    let mut opts = ReconstructOptions { size: Some(224), ..Default::default() };
    opts.align.optim.niter = 10;
    let probe = PoolProbe::default();
    let report = |p: &Progress| probe.report(p);
    let ctl = Control { progress: &report, cancel: None, partial: None };
    let r = reconstruct(&cpu_engine(threads), &paths, &opts, &ctl, |_, _, _| Ok(())).expect("reconstruct");
    probe.check(&[Stage::Dynamic, Stage::Align], threads, "reconstruct on a cpu engine");

    let set = d2viz::scene::PairSet::new(r.scene.frames.clone(), r.pairs[..r.graph_pairs].to_vec()).expect("pairs");
    let align = d2viz::cli::args::ThreadArgs { threads: Some(threads) };
    align.install(|| align_sequence(set, r.graph_pairs, &opts, &ctl)).expect("pool").expect("align");
    probe.check(&[Stage::Align], threads, "align");
}

/// `rayon::current_num_threads()` at each progress report of the analysis and the alignment:
/// inside a pool's work it is that pool's size.
#[derive(Default)]
struct PoolProbe(Mutex<Vec<(Stage, usize)>>);

impl PoolProbe {
    fn report(&self, p: &Progress) {
        if matches!(p.stage, Stage::Dynamic | Stage::Align) {
            self.0.lock().expect("probe").push((p.stage.clone(), rayon::current_num_threads()));
        }
    }

    /// The reports since the last check: each of `stages` reported, every one on `threads` threads.
    fn check(&self, stages: &[Stage], threads: usize, what: &str) {
        let seen = std::mem::take(&mut *self.0.lock().expect("probe"));
        for s in stages {
            assert!(seen.iter().any(|(t, _)| t == s), "{what}: no {s:?} report in {seen:?}");
        }
        assert!(seen.iter().all(|&(_, t)| t == threads), "{what} ran off its pool of {threads} threads: {seen:?}");
    }
}

fn cpu_engine(threads: usize) -> Engine {
    let opts = d2viz::backend::cpu::CpuOptions { threads: Some(threads), ..Default::default() };
    Engine::load_with(common::repo(common::MODEL_L).to_str().expect("path"), d2viz::engine::BackendChoice::Cpu, &opts).expect("load")
}
