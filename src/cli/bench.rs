//! `d2viz bench`: time whole pairs of a real DUSt3R architecture with random weights (no
//! checkpoint needed), per stage with achieved GFLOP/s. The last line is
//! `median_s_per_pair=<seconds>` for scripts.

use std::time::Instant;

use crate::config::{HeadType, ModelConfig};
use crate::engine::{BackendChoice, Engine};
use crate::model::{ForwardOptions, flops};
use crate::tensor::HostTensor;

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Arch {
    /// ViT-L encoder, ViT-B decoder, DPT heads, 512×384 inputs (`DUSt3R_ViTLarge_BaseDecoder_512_dpt`).
    #[value(name = "dust3r-512-dpt")]
    Dust3r512Dpt,
    /// Same backbone with linear heads at 512×384.
    #[value(name = "dust3r-512-linear")]
    Dust3r512Linear,
    /// Same backbone with linear heads at 224×224.
    #[value(name = "dust3r-224-linear")]
    Dust3r224Linear,
}

#[derive(clap::Args, Debug)]
pub struct Args {
    #[arg(long, value_enum, default_value_t = Arch::Dust3r512Dpt)]
    pub arch: Arch,
    #[arg(long, value_enum, default_value_t = BackendChoice::Auto)]
    pub backend: BackendChoice,
    /// Timed pairs (after one untimed warm-up pair).
    #[arg(long, default_value_t = 3)]
    pub pairs: usize,
    /// Time the 3D view instead: frames of a point cloud on the adapter at hand.
    #[arg(long)]
    pub render: bool,
    /// Points in the `--render` cloud.
    #[arg(long, default_value_t = 400_000)]
    pub points: usize,
    /// Frames timed by `--render`.
    #[arg(long, default_value_t = 30)]
    pub frames: usize,
    /// Time the global alignment instead: a synthetic scene of --views frames at 512×384,
    /// complete graph, --niter iterations (see `scene::bench`).
    #[arg(long)]
    pub align: bool,
    #[arg(long, default_value_t = 5)]
    pub views: usize,
    #[arg(long, default_value_t = 300)]
    pub niter: usize,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    if args.render {
        anyhow::ensure!(args.points > 0 && args.frames > 0, "--points and --frames must be at least 1");
        print!("{}", crate::app::bench_render(args.points, args.frames)?);
        return Ok(());
    }
    if args.align {
        print!("{}", crate::scene::bench::bench_align(args.views, 512, 384, args.niter)?);
        return Ok(());
    }
    anyhow::ensure!(args.pairs > 0, "--pairs must be at least 1");
    let (config, (h, w)) = match args.arch {
        Arch::Dust3r512Dpt => (ModelConfig::dust3r_512_dpt(), (384, 512)),
        Arch::Dust3r512Linear => (ModelConfig { head_type: HeadType::Linear, ..ModelConfig::dust3r_512_dpt() }, (384, 512)),
        Arch::Dust3r224Linear => {
            (ModelConfig { head_type: HeadType::Linear, img_size: (224, 224), ..ModelConfig::dust3r_512_dpt() }, (224, 224))
        }
    };
    let engine = Engine::random(config.clone(), args.backend, 0)?;
    super::report_engine(&engine);
    let grid = (h / config.patch_size, w / config.patch_size);
    println!(
        "arch {}: {w}×{h} inputs ({}×{} tokens), backend {}, random weights",
        clap::ValueEnum::to_possible_value(&args.arch).map_or_else(|| format!("{:?}", args.arch), |v| v.get_name().to_string()),
        grid.1,
        grid.0,
        engine.description()
    );
    let img1 = random_image(h, w, 1);
    let img2 = random_image(h, w, 2);
    let opts = ForwardOptions { time_stages: true, ..Default::default() };
    engine.forward(&img1, &img2, &opts)?; // warm-up: page in weights, build pipelines
    let mut totals = Vec::new();
    let mut stages: Vec<(String, Vec<f64>)> = Vec::new();
    for i in 0..args.pairs {
        let t = Instant::now();
        let out = engine.forward(&img1, &img2, &opts)?;
        let s = t.elapsed().as_secs_f64();
        println!("pair {}: {s:.3} s", i + 1);
        totals.push(s);
        for (name, secs) in out.stage_seconds {
            match stages.iter_mut().find(|(n, _)| *n == name) {
                Some((_, v)) => v.push(secs),
                None => stages.push((name, vec![secs])),
            }
        }
    }
    let (enc, dec, heads) = flops(&config, None, grid);
    let stage_flops = |name: &str| match name {
        "encoder" => enc,
        "decoder" => dec,
        "head1" | "head2" => heads / 2.0,
        _ => 0.0,
    };
    println!("{:<10} {:>10} {:>10} {:>10}", "stage", "median_s", "GFLOP", "GFLOP/s");
    for (name, v) in &mut stages {
        let m = median(v);
        let g = stage_flops(name) / 1e9;
        println!("{name:<10} {m:>10.3} {g:>10.1} {:>10.1}", g / m);
    }
    let m = median(&mut totals);
    let g = (enc + dec + heads) / 1e9;
    println!("{:<10} {m:>10.3} {g:>10.1} {:>10.1}", "pair", g / m);
    println!("median_s_per_pair={m:.3}");
    Ok(())
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 { v[n / 2] } else { 0.5 * (v[n / 2 - 1] + v[n / 2]) }
}

/// A deterministic smooth test image in the network's value range.
fn random_image(h: usize, w: usize, seed: usize) -> HostTensor {
    let mut data = Vec::with_capacity(3 * h * w);
    for c in 0..3 {
        for y in 0..h {
            for x in 0..w {
                let v = ((x * (c + 1) + y * (seed + 2)) as f32 * 0.05).sin();
                data.push(v);
            }
        }
    }
    HostTensor { shape: vec![1, 3, h, w], data }
}
