//! `d2viz infer`: run the network on a pair and write its outputs (the safetensors contract of
//! `prediction::Prediction::save`), optionally as a PLY point cloud too.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context, bail};

use crate::backend::cpu::{CpuOptions, Precision};
use crate::engine::{BackendChoice, Engine, Progress, RunOptions};
use crate::export::{self, maps::Map};
use crate::prediction::{SafetensorsFile, ViewInput};
use crate::tensor::HostTensor;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Checkpoint: a .pth file, a hub folder, a model.safetensors, or a hub model id in the local cache.
    #[arg(long)]
    pub model: String,
    /// The two images (view 1, view 2).
    #[arg(num_args = 2, value_names = ["IMG1", "IMG2"], required_unless_present = "inputs", conflicts_with = "inputs")]
    pub images: Vec<PathBuf>,
    /// Already preprocessed inputs (`view1.img`, `view2.img`, `view1.true_shape`, `view2.true_shape`),
    /// e.g. a parity fixture; its other tensors are ignored.
    #[arg(long)]
    pub inputs: Option<PathBuf>,
    /// Output safetensors file.
    #[arg(long)]
    pub out: PathBuf,
    /// Network input size (512 or 224); defaults to the checkpoint's training resolution.
    #[arg(long)]
    pub size: Option<usize>,
    #[arg(long, value_enum, default_value_t = BackendChoice::Auto)]
    pub backend: BackendChoice,
    /// GEMM operand precision on the cpu backend: bf16 (f32 accumulation) where the CPU has
    /// AVX512_BF16, else f32 with a note.
    #[arg(long, value_enum, default_value_t = Precision::F32)]
    pub precision: Precision,
    /// Worker threads of the cpu backend (default: every core).
    #[arg(long)]
    pub threads: Option<usize>,
    /// View-1 query tokens whose cross-attention rows over view 2 are written: `i,j,…` or `all`.
    #[arg(long)]
    pub attn_queries1: Option<String>,
    /// View-2 query tokens whose cross-attention rows over view 1 are written: `i,j,…` or `all`.
    #[arg(long)]
    pub attn_queries2: Option<String>,
    /// Also write both views' points as a binary PLY (`x y z red green blue confidence view`).
    #[arg(long)]
    pub ply: Option<PathBuf>,
    /// Also write both views' points as a GLB point cloud.
    #[arg(long)]
    pub glb: Option<PathBuf>,
    /// Also write depth and confidence of both views to this folder: `maps.safetensors` (f32)
    /// and 16-bit PNGs with their scale in a text chunk.
    #[arg(long)]
    pub maps: Option<PathBuf>,
    /// Keep only points with raw confidence at least this in `--ply` / `--glb` (default: all).
    #[arg(long)]
    pub min_conf: Option<f32>,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let cpu = CpuOptions { threads: args.threads, precision: args.precision, ..Default::default() };
    let engine = load_engine_with(&args.model, args.backend, &cpu)?;
    let keep_attention = args.attn_queries1.is_some() || args.attn_queries2.is_some();
    let bar = super::progress_bar();
    let progress_bar = bar.clone();
    let opts = RunOptions {
        size: args.size,
        keep_attention,
        progress: Some(Arc::new(move |p: Progress| {
            progress_bar.set_position((p.fraction * 1000.0) as u64);
            progress_bar.set_message(p.stage);
        })),
        cancel: None,
    };
    let pred = match &args.inputs {
        Some(path) => {
            let (v1, v2) = read_inputs(path)?;
            engine.run_inputs(v1, v2, &opts)
        }
        None => engine.run_pair(&args.images[0], &args.images[1], &opts),
    };
    bar.finish_and_clear();
    let pred = pred?;
    let n1 = pred.view1.grid(engine.config().patch_size);
    let n2 = pred.view2.grid(engine.config().patch_size);
    let q1 = args.attn_queries1.as_deref().map(|s| parse_queries(s, n1.0 * n1.1, "--attn-queries1")).transpose()?;
    let q2 = args.attn_queries2.as_deref().map(|s| parse_queries(s, n2.0 * n2.1, "--attn-queries2")).transpose()?;
    create_parent(&args.out)?;
    pred.save(&args.out, q1.as_deref(), q2.as_deref()).with_context(|| format!("writing {}", args.out.display()))?;
    eprintln!("wrote {}", args.out.display());
    if args.ply.is_some() || args.glb.is_some() {
        let points = export::prediction_points(&pred, args.min_conf);
        if let Some(path) = &args.ply {
            create_parent(path)?;
            export::ply::write_ply(path, &points)?;
            eprintln!("wrote {} ({} points)", path.display(), points.len());
        }
        if let Some(path) = &args.glb {
            create_parent(path)?;
            export::glb::write_glb(path, &points)?;
            eprintln!("wrote {} ({} points)", path.display(), points.len());
        }
    }
    if let Some(dir) = &args.maps {
        let maps = export::maps::prediction_maps(&pred);
        let refs: Vec<Map<'_>> = maps.iter().map(|(n, w, h, d)| Map { name: n, width: *w, height: *h, data: d }).collect();
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        export::maps::write_maps_safetensors(&dir.join("maps.safetensors"), &refs)?;
        export::maps::write_maps_png16(dir, &refs)?;
        eprintln!("wrote {}/maps.safetensors and {{depth,conf}}{{1,2}}.png", dir.display());
    }
    Ok(())
}

fn create_parent(path: &std::path::Path) -> anyhow::Result<()> {
    match path.parent() {
        Some(dir) if !dir.as_os_str().is_empty() => {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))
        }
        _ => Ok(()),
    }
}

/// Open a checkpoint on a backend, printing the choice and any loader warnings.
pub fn load_engine(model: &str, backend: BackendChoice) -> anyhow::Result<Engine> {
    load_engine_with(model, backend, &CpuOptions::default())
}

/// [`load_engine`] with the cpu backend's options.
pub fn load_engine_with(model: &str, backend: BackendChoice, cpu: &CpuOptions) -> anyhow::Result<Engine> {
    let engine = Engine::load_with(model, backend, cpu)?;
    for w in &engine.warnings {
        eprintln!("warning: {w}");
    }
    if let Some(note) = &engine.choice_note {
        eprintln!("{note}");
    }
    eprintln!("model: {} ({}), backend: {}", engine.source, engine.config().family(), engine.description());
    Ok(engine)
}

/// `i,j,…` or `all` → token indices, each checked against the view's token count.
fn parse_queries(s: &str, n: usize, flag: &str) -> anyhow::Result<Vec<usize>> {
    if s.trim() == "all" {
        return Ok((0..n).collect());
    }
    s.split(',')
        .map(|t| {
            let t = t.trim();
            let i: usize = t.parse().with_context(|| format!("{flag}: `{t}` is not a token index"))?;
            if i >= n {
                bail!("{flag}: token {i} is out of range (this view has {n} tokens)");
            }
            Ok(i)
        })
        .collect()
}

/// Preprocessed views from a safetensors file, with their `true_shape`s checked.
fn read_inputs(path: &std::path::Path) -> anyhow::Result<(ViewInput, ViewInput)> {
    let f = SafetensorsFile::open(path)?;
    let view = |tag: &str| -> anyhow::Result<ViewInput> {
        let img: HostTensor = f.f32(&format!("{tag}.img"))?;
        let [1, 3, h, w] = img.shape[..] else {
            bail!("{}: `{tag}.img` has shape {:?}, expected [1, 3, H, W]", path.display(), img.shape);
        };
        let ts = f.i32(&format!("{tag}.true_shape"))?;
        if ts != [h as i32, w as i32] {
            bail!("{}: `{tag}.true_shape` is {ts:?} but `{tag}.img` is {h}×{w} (H×W)", path.display());
        }
        Ok(ViewInput { img })
    };
    Ok((view("view1")?, view("view2")?))
}
