//! `d2viz bench`: time whole pairs of a real DUSt3R architecture with random weights (no
//! checkpoint needed), per stage with achieved GFLOP/s; on the CPU backend also the fraction of
//! the measured f32 peak and a per-op profile with the thread balance. The last line is
//! `median_s_per_pair=<seconds>` for scripts.

use std::time::Instant;

use crate::backend::Backend as _;
use crate::backend::cpu::{Bf16, CpuBackend, GemmKernel, OpStats, process_cpu_seconds};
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
    #[command(flatten)]
    pub cpu: super::args::CpuArgs,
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
    /// Time one linear layer on the cpu backend instead: `N×K×M` (tokens × in × out, e.g.
    /// `1536x1024x4096`, the encoder's fc1), with packed weights, GFLOP/s and fraction of peak.
    #[arg(long, value_name = "NxKxM")]
    pub gemm: Option<String>,
    /// Time a whole sequence instead: `reconstruct`'s path on IMG… (preprocess, each image
    /// encoded once, the scene graph's pairs, --niter iterations of global alignment; no dynamic
    /// analysis, nothing written) with --arch and random weights. Prints `total_s=<s>` last.
    #[arg(long, requires = "images")]
    pub reconstruct: bool,
    /// With --reconstruct: pairs, as `reconstruct --scene-graph`.
    #[arg(long, default_value = "complete", requires = "reconstruct")]
    pub scene_graph: crate::scene::SceneGraph,
    /// With --reconstruct: the frames, in order.
    #[arg(value_name = "IMG", requires = "reconstruct")]
    pub images: Vec<std::path::PathBuf>,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    if args.render {
        anyhow::ensure!(args.points > 0 && args.frames > 0, "--points and --frames must be at least 1");
        print!("{}", crate::render::bench::bench_render(args.points, args.frames)?);
        return Ok(());
    }
    if args.align {
        print!("{}", args.cpu.threads.install(|| crate::scene::bench::bench_align(args.views, 512, 384, args.niter))??);
        return Ok(());
    }
    if let Some(shape) = &args.gemm {
        return gemm(&args, shape);
    }
    if args.reconstruct {
        return sequence(&args);
    }
    network(&args)
}

/// The network of `arch` and its input size `(h, w)`.
fn arch_config(arch: Arch) -> (ModelConfig, (usize, usize)) {
    match arch {
        Arch::Dust3r512Dpt => (ModelConfig::dust3r_512_dpt(), (384, 512)),
        Arch::Dust3r512Linear => (ModelConfig { head_type: HeadType::Linear, ..ModelConfig::dust3r_512_dpt() }, (384, 512)),
        Arch::Dust3r224Linear => (ModelConfig { head_type: HeadType::Linear, img_size: (224, 224), ..ModelConfig::dust3r_512_dpt() }, (224, 224)),
    }
}

/// A sequence through `scene::pipeline::reconstruct`, timed per stage (progress is reported as
/// each item ends, so a stage runs from the previous stage's last report to its own) and in
/// all. Packing the weights on their first use is part of the time, building the random model
/// is not.
fn sequence(args: &Args) -> anyhow::Result<()> {
    use crate::scene::pipeline::{Control, Progress, ReconstructOptions, Stage, planned_pairs, reconstruct};
    anyhow::ensure!(args.images.len() >= 2, "--reconstruct needs at least 2 images, got {}", args.images.len());
    anyhow::ensure!(args.niter > 0, "--niter must be at least 1");
    let (config, _) = arch_config(args.arch);
    let engine = Engine::random_with(config, args.backend, 0, &args.cpu.options())?;
    super::report_engine(&engine);
    let cpu = engine.cpu_backend();
    if let Some(b) = cpu {
        print_kernel_choice(args, b);
        b.set_profiling(true);
    }
    let mut opts = ReconstructOptions { graph: args.scene_graph, still: true, ..Default::default() };
    opts.align.optim.niter = args.niter;
    let (pairs, _) = planned_pairs(&opts.graph, args.images.len(), true)?;
    println!(
        "sequence: {} frames, scene graph {:?}, {} pairs, {} alignment iterations, backend {}, random weights",
        args.images.len(),
        opts.graph,
        pairs.len(),
        args.niter,
        engine.description()
    );
    // Each stage's end: wall clock and process CPU time (the cores may be shared).
    let marks: std::sync::Mutex<Vec<(Stage, Instant, Option<f64>)>> = Default::default();
    let progress = |p: &Progress| {
        let mut m = marks.lock().unwrap_or_else(|e| e.into_inner());
        let now = (Instant::now(), process_cpu_seconds());
        match m.last_mut() {
            Some((s, at, cpu)) if *s == p.stage => (*at, *cpu) = now,
            _ => m.push((p.stage.clone(), now.0, now.1)),
        }
        // The profile's stages are the network's: its ops up to the last encoded image, then
        // up to the last pair.
        if let (Some(b), Stage::Encode | Stage::Pairs, true) = (cpu, &p.stage, p.done == p.total) {
            b.sync().ok();
        }
    };
    let ctl = Control { progress: &progress, cancel: None, partial: None };
    let (t0, cpu0) = (Instant::now(), process_cpu_seconds());
    let rec = reconstruct(&engine, &args.images, &opts, &ctl, |_, _, _| Ok(()))?;
    let (end, cpu_end) = (Instant::now(), process_cpu_seconds());
    let total = (end - t0).as_secs_f64();
    let marks = marks.into_inner().unwrap_or_else(|e| e.into_inner());
    let cpu_s = |a: Option<f64>, b: Option<f64>| a.zip(b).map_or(String::new(), |(a, b)| format!("  CPU {:>8.3} s", b - a));
    let (mut prev, mut prev_cpu) = (t0, cpu0);
    for (stage, at, cpu) in &marks {
        println!("{:<10} {:>9.3} s{}", format!("{stage:?}").to_lowercase(), (*at - prev).as_secs_f64(), cpu_s(prev_cpu, *cpu));
        (prev, prev_cpu) = (*at, *cpu);
    }
    println!("{:<10} {:>9.3} s{}", "finish", (end - prev).as_secs_f64(), cpu_s(prev_cpu, cpu_end));
    if let Some(b) = cpu {
        print_profile(b, "the sequence's network", &["encode", "pairs"], &b.take_profile());
        b.set_profiling(false);
    }
    println!("alignment loss {:.6} → {:.6}", rec.init_loss, rec.final_loss);
    if let (Some(c0), Some(c1)) = (cpu0, cpu_end) {
        println!("total_cpu_s={:.3}", c1 - c0);
    }
    println!("total_s={total:.3}");
    Ok(())
}

/// One linear layer (`x [N, K] · wᵀ [K, M]`, weights packed on the warm-up call), `--pairs` timed calls.
fn gemm(args: &Args, shape: &str) -> anyhow::Result<()> {
    use crate::backend::{Act, Backend};
    use crate::tensor::HostView;
    let dims: Vec<usize> = shape.split(['x', '×']).map(|v| v.trim().parse()).collect::<Result<_, _>>().map_err(|_| anyhow::anyhow!("--gemm: `{shape}` is not N×K×M"))?;
    let [n, k, m] = dims[..] else { anyhow::bail!("--gemm: `{shape}` is not N×K×M") };
    anyhow::ensure!(n * k * m > 0 && args.pairs > 0, "--gemm sizes and --pairs must be positive");
    let b = CpuBackend::with_options(&args.cpu.options())?;
    for note in b.notes() {
        eprintln!("warning: {note}");
    }
    print_kernel_choice(args, &b);
    let (isa, peak) = b.measured_peak_gflops();
    println!("linear {n}×{k}×{m} on {}; f32 peak {peak:.1} GFLOP/s measured ({} FMA loop, rate while on a core)", b.description(), isa.name());
    let values = |len: usize, seed: usize| -> Vec<f32> { (0..len).map(|i| ((i * 7919 + seed * 104_729) % 2001) as f32 / 1000.0 - 1.0).collect() };
    let x = b.upload(HostView { shape: &[n, k], data: &values(n * k, 1) })?;
    let w = b.upload(HostView { shape: &[m, k], data: &values(m * k, 2) })?;
    b.linear(&x, &w, None, Act::None, None)?;
    let mut rates = Vec::new();
    let (t0, cpu0) = (Instant::now(), process_cpu_seconds());
    for _ in 0..args.pairs {
        let t = Instant::now();
        b.linear(&x, &w, None, Act::None, None)?;
        rates.push(2.0 * (n * k * m) as f64 / t.elapsed().as_secs_f64() / 1e9);
    }
    let wall = t0.elapsed().as_secs_f64();
    let best = rates.iter().copied().fold(0.0, f64::max);
    let all: Vec<String> = rates.iter().map(|r| format!("{r:.1}")).collect();
    println!("GFLOP/s per call: {}; best {best:.1} = {:.0}% of peak", all.join(" "), 100.0 * best / peak);
    if let (Some(c0), Some(c1)) = (cpu0, process_cpu_seconds()) {
        let flops = 2.0 * (n * k * m * args.pairs) as f64;
        let cpu = c1 - c0;
        println!(
            "on-CPU rate: {:.1} GFLOP/s (flops over CPU-seconds / threads; the process ran {:.0}% of threads × wall)",
            flops / (cpu / b.threads() as f64) / 1e9,
            100.0 * cpu / (wall * b.threads() as f64)
        );
    }
    Ok(())
}

/// Whole pairs of the network: per-stage times and GFLOP/s, and the CPU profile.
fn network(args: &Args) -> anyhow::Result<()> {
    anyhow::ensure!(args.pairs > 0, "--pairs must be at least 1");
    let (config, (h, w)) = arch_config(args.arch);
    let engine = Engine::random_with(config.clone(), args.backend, 0, &args.cpu.options())?;
    super::report_engine(&engine);
    let grid = (h / config.patch_size, w / config.patch_size);
    println!(
        "arch {}: {w}×{h} inputs ({}×{} tokens), backend {}, random weights",
        clap::ValueEnum::to_possible_value(&args.arch).map_or_else(|| format!("{:?}", args.arch), |v| v.get_name().to_string()),
        grid.1,
        grid.0,
        engine.description()
    );
    let cpu = engine.cpu_backend();
    if let Some(b) = cpu {
        print_kernel_choice(args, b);
    }
    let peak = cpu.map(|b| {
        let (isa, g) = b.measured_peak_gflops();
        println!("f32 peak: {g:.1} GFLOP/s measured (register-only {} FMA loop on {} threads, rate while on a core)", isa.name(), b.threads());
        g
    });
    let img1 = random_image(h, w, 1);
    let img2 = random_image(h, w, 2);
    let opts = ForwardOptions { time_stages: true, ..Default::default() };
    engine.forward(&img1, &img2, &opts)?; // warm-up: page in weights, pack them, build pipelines
    if let Some(b) = cpu {
        b.set_profiling(true);
    }
    let mut totals = Vec::new();
    let mut stages: Vec<(String, Vec<f64>)> = Vec::new();
    let mut profiles: Vec<Vec<Vec<OpStats>>> = Vec::new();
    let cpu0 = process_cpu_seconds();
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
        if let Some(b) = cpu {
            profiles.push(b.take_profile());
        }
    }
    if let Some(b) = cpu {
        b.set_profiling(false);
    }
    let (enc, dec, heads) = flops(&config, None, grid);
    let stage_flops = |name: &str| match name {
        "encoder" => enc,
        "decoder" => dec,
        "head1" | "head2" => heads / 2.0,
        _ => 0.0,
    };
    let of_peak = |gflops: f64| peak.map_or(String::new(), |p| format!("{:>7.0}%", 100.0 * gflops / p));
    println!("{:<10} {:>10} {:>10} {:>10}{}", "stage", "median_s", "GFLOP", "GFLOP/s", if peak.is_some() { " of peak" } else { "" });
    for (name, v) in &mut stages {
        let m = median(v);
        let g = stage_flops(name) / 1e9;
        println!("{name:<10} {m:>10.3} {g:>10.1} {:>10.1}{}", g / m, of_peak(g / m));
    }
    let m = median(&mut totals);
    let g = (enc + dec + heads) / 1e9;
    println!("{:<10} {m:>10.3} {g:>10.1} {:>10.1}{}", "pair", g / m, of_peak(g / m));
    if let (Some(b), Some(last)) = (cpu, profiles.last()) {
        print_profile(b, "the last pair", &stages.iter().map(|(n, _)| n.as_str()).collect::<Vec<_>>(), last);
        if let (Some(c0), Some(c1)) = (cpu0, process_cpu_seconds()) {
            let share = (c1 - c0) / (totals.iter().sum::<f64>() * b.threads() as f64);
            println!("process CPU time {:.1} s = {:.0}% of threads × wall{}", c1 - c0, 100.0 * share, if share < 0.9 { " (the cores were shared with other work: times are inflated)" } else { "" });
        }
    }
    println!("median_s_per_pair={m:.3}");
    Ok(())
}

/// How the CPU kernels of `b` were chosen, with every packed path's calibration rate, and which
/// micro-kernel its bf16 GEMMs run.
fn print_kernel_choice(args: &Args, b: &CpuBackend) {
    let used = b.isa();
    let c = crate::backend::cpu::calibration();
    let rates: Vec<String> = c.rates.iter().map(|(i, r)| format!("{} {r:.1}", i.name())).collect();
    let how = match (args.cpu.cpu_kernels, std::env::var("D2VIZ_CPU_KERNELS")) {
        (Some(_), _) => format!("{} (--cpu-kernels)", used.name()),
        (None, Ok(v)) => format!("{} (D2VIZ_CPU_KERNELS=`{v}`)", used.name()),
        (None, Err(_)) if used != c.chosen => format!("{} (auto: the bf16 path; calibration alone would take {})", used.name(), c.chosen.name()),
        (None, Err(_)) => format!("{} (auto, by calibration)", used.name()),
    };
    println!("cpu kernels: {how}; calibration GFLOP/s per thread (48×256×512 f32 GEMM): {}", rates.join(", "));
    let bf16 = match b.bf16() {
        None => return,
        Some(Bf16::Hardware) => "AVX512_BF16 vdpbf16ps on zmm registers",
        Some(Bf16::Emulated) => "the portable emulation of vdpbf16ps",
        Some(Bf16::Amx) => "AMX tiles (tdpbf16ps); attention as two GEMMs",
        Some(Bf16::AmxEmulated) => "the portable emulation of AMX tiles",
    };
    println!("bf16 GEMMs: {bf16} (AMX {})", if GemmKernel::Bf16Amx.available() { "present" } else { "absent on this CPU" });
}

/// A per-op profile per stage (`what`: of what): time, share of the stage, GFLOP/s
/// (direct-algorithm FLOPs, so Winograd shows its effective rate), threads busy on average, the
/// process's CPU time (what a shared machine does not inflate), and the precision each op
/// computes in (with why, for what stays f32 in a bf16 run).
fn print_profile(b: &CpuBackend, what: &str, names: &[&str], stages: &[Vec<OpStats>]) {
    println!("profile of {what} ({} threads; busy = mean threads at work during the op):", b.threads());
    println!("{:<10} {:<18} {:>6} {:>9} {:>7} {:>9} {:>10} {:>8}  precision", "stage", "op", "calls", "s", "share", "GFLOP/s", "busy", "CPU s");
    for (i, ops) in stages.iter().enumerate() {
        let name = names.get(i).copied().filter(|_| names.len() == stages.len()).unwrap_or("?");
        let total: f64 = ops.iter().map(|o| o.seconds).sum();
        let mut ops = ops.clone();
        ops.sort_by(|a, b| b.seconds.total_cmp(&a.seconds));
        for o in &ops {
            let rate = if o.flops > 0.0 { format!("{:.1}", o.flops / o.seconds / 1e9) } else { "-".into() };
            println!(
                "{name:<10} {:<18} {:>6} {:>9.3} {:>6.1}% {rate:>9} {:>5.2} of {} {:>8.3}  {}",
                o.op,
                o.calls,
                o.seconds,
                100.0 * o.seconds / total.max(1e-12),
                o.busy_seconds / o.seconds.max(1e-12),
                b.threads(),
                o.cpu_seconds,
                b.op_precision(o.op)
            );
        }
        let busy: f64 = ops.iter().map(|o| o.busy_seconds).sum();
        let cpu: f64 = ops.iter().map(|o| o.cpu_seconds).sum();
        println!("{name:<10} {:<18} {:>6} {total:>9.3} {:>7} {:>9} {:>5.2} of {} {cpu:>8.3}", "(all ops)", "", "", "", busy / total.max(1e-12), b.threads());
    }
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
