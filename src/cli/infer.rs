//! `d2viz infer`: run the network on a pair and write its outputs (the safetensors contract of
//! `prediction::Prediction::save`), optionally as a PLY point cloud too, and with
//! `--attn-received` / `--attn-flow` the received-attention maps and the attention flow
//! ([`crate::compare::received`], [`crate::compare::attn_flow`]); `--mask-keys1/2` runs it with
//! those key tokens left out of the decoder's cross-attention
//! ([`crate::model::cross_attention::KeyMask`]).

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context, bail};

use crate::confidence::ConfidenceFilter;
use crate::engine::{BackendChoice, Progress, RunOptions};
use crate::export::{self, maps::Map};
use crate::model::cross_attention::KeyMask;
use crate::prediction::{SafetensorsFile, ViewInput};
use crate::preprocess;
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
    #[arg(long, value_parser = super::parse_network_size)]
    pub size: Option<usize>,
    #[arg(long, value_enum, default_value_t = BackendChoice::Auto)]
    pub backend: BackendChoice,
    #[command(flatten)]
    pub cpu: super::args::CpuArgs,
    /// View-1 query tokens whose cross-attention rows over view 2 are written: `i,j,…` or `all`.
    #[arg(long)]
    pub attn_queries1: Option<String>,
    /// View-2 query tokens whose cross-attention rows over view 1 are written: `i,j,…` or `all`.
    #[arg(long)]
    pub attn_queries2: Option<String>,
    /// Also write the attention each key token receives, `attn.1to2.received` and
    /// `attn.2to1.received` ([layers, heads, key tokens]: the mean over all query tokens of the
    /// softmax rows).
    #[arg(long)]
    pub attn_received: bool,
    /// Also write ZeroCo's soft-argmax flow of view 1 into view 2 from the cross-attention,
    /// `attn.1to2.flow` ([layers + 1, rows, cols, 2] pixels; the last entry from the layer mean).
    #[arg(long)]
    pub attn_flow: bool,
    /// Soft-argmax temperature of --attn-flow (divides the head-mean pre-softmax scores).
    #[arg(long, default_value_t = crate::compare::attn_flow::DEFAULT_BETA, requires = "attn_flow", value_parser = super::parse_positive::<f32>)]
    pub beta: f32,
    /// --attn-flow: average the map with the transposed view-2 → view-1 map (ZeroCo's reciprocity).
    #[arg(long, requires = "attn_flow")]
    pub reciprocity: bool,
    /// --attn-flow: suppress the attention sink (key token 0 set to each layer map's minimum).
    #[arg(long, requires = "attn_flow")]
    pub sink: bool,
    /// Leave these view-1 tokens out of the decoder's cross-attention as keys (an intervention
    /// run: no view-2 query attends to them): `i,j,…`.
    #[arg(long, conflicts_with_all = ["attn_queries1", "attn_queries2", "attn_received", "attn_flow"])]
    pub mask_keys1: Option<String>,
    /// Leave these view-2 tokens out of the decoder's cross-attention as keys: `i,j,…`.
    #[arg(long, conflicts_with_all = ["attn_queries1", "attn_queries2", "attn_received", "attn_flow"])]
    pub mask_keys2: Option<String>,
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
    /// Keep only points with raw confidence above this in `--ply` / `--glb`, as the 3D view draws them (default: all).
    #[arg(long, value_parser = super::parse_finite::<f32>)]
    pub min_conf: Option<f32>,
    /// Frame indices of view 1 and view 2 in a sequence, written as `view1.idx` / `view2.idx`
    /// (what `d2viz align` reads).
    #[arg(long, value_name = "I,J", default_value = "0,1", value_parser = parse_idx)]
    pub idx: (usize, usize),
}

fn parse_idx(s: &str) -> Result<(usize, usize), String> {
    let (a, b) = s.split_once(',').ok_or_else(|| format!("`{s}` is not I,J (two frame indices)"))?;
    let p = |t: &str| t.trim().parse::<usize>().map_err(|_| format!("`{}` is not a frame index", t.trim()));
    Ok((p(a)?, p(b)?))
}

pub fn run(args: Args) -> anyhow::Result<()> {
    // Every flag is checked before the network runs: the queries' syntax now, their range once
    // the inputs are read.
    let q1 = args.attn_queries1.as_deref().map(|s| Queries::parse(s, "--attn-queries1")).transpose()?;
    let q2 = args.attn_queries2.as_deref().map(|s| Queries::parse(s, "--attn-queries2")).transpose()?;
    let m1 = args.mask_keys1.as_deref().map(|s| Queries::parse(s, "--mask-keys1")).transpose()?;
    let m2 = args.mask_keys2.as_deref().map(|s| Queries::parse(s, "--mask-keys2")).transpose()?;
    let engine = super::load_engine_with(&args.model, args.backend, &args.cpu.options())?;
    let (v1, v2) = match &args.inputs {
        Some(path) => read_inputs(path)?,
        None => {
            let size = args.size.unwrap_or_else(|| engine.config().training_size());
            let view = |p: &std::path::Path| preprocess::load_image(p, size).map(|v| ViewInput { img: v.tensor() });
            (view(&args.images[0])?, view(&args.images[1])?)
        }
    };
    let patch = engine.config().patch_size;
    let q1 = q1.map(|q| q.indices(v1.grid(patch))).transpose()?;
    let q2 = q2.map(|q| q.indices(v2.grid(patch))).transpose()?;
    let mask = match (m1, m2) {
        (None, None) => None,
        (m1, m2) => Some(KeyMask {
            masked: [m1.map(|m| m.indices(v1.grid(patch))).transpose()?.unwrap_or_default(), m2.map(|m| m.indices(v2.grid(patch))).transpose()?.unwrap_or_default()],
        }),
    };
    // And the output folders, so that no run is lost to a path that cannot be written.
    for path in [Some(&args.out), args.ply.as_ref(), args.glb.as_ref()].into_iter().flatten() {
        create_parent(path)?;
    }
    if let Some(dir) = &args.maps {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let keep_attention = args.attn_queries1.is_some() || args.attn_queries2.is_some() || args.attn_received || args.attn_flow;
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
    let pred = match &mask {
        Some(m) => engine.run_inputs_masked(v1, v2, &opts, m),
        None => engine.run_inputs(v1, v2, &opts),
    };
    bar.finish_and_clear();
    let pred = pred?;
    let extra = engine.on_pool(|| attention_maps(&args, &pred, patch))?;
    pred.save_with(&args.out, q1.as_deref(), q2.as_deref(), Some(args.idx), extra).with_context(|| format!("writing {}", args.out.display()))?;
    eprintln!("wrote {}", args.out.display());
    if args.ply.is_some() || args.glb.is_some() {
        let points = export::prediction_points(&pred, args.min_conf.map_or(ConfidenceFilter::ALL, ConfidenceFilter::above));
        if let Some(path) = &args.ply {
            export::ply::write_ply(path, &points)?;
            eprintln!("wrote {} ({} points)", path.display(), points.len());
        }
        if let Some(path) = &args.glb {
            export::glb::write_glb(path, &points)?;
            eprintln!("wrote {} ({} points)", path.display(), points.len());
        }
    }
    if let Some(dir) = &args.maps {
        let maps = export::maps::prediction_maps(&pred);
        let refs: Vec<Map<'_>> = maps.iter().map(|(n, w, h, d)| Map { name: n, width: *w, height: *h, data: d }).collect();
        export::maps::write_maps_safetensors(&dir.join("maps.safetensors"), &refs)?;
        export::maps::write_maps_png16(dir, &refs)?;
        eprintln!("wrote {}/maps.safetensors and {{depth,conf}}{{1,2}}.png", dir.display());
    }
    Ok(())
}

/// The `--attn-received` and `--attn-flow` tensors of a run that kept its q/k.
fn attention_maps(args: &Args, pred: &crate::prediction::Prediction, patch: usize) -> anyhow::Result<Vec<(String, HostTensor)>> {
    use crate::compare::{attn_flow, received};
    use crate::prediction::Direction;
    let mut out = Vec::new();
    if !(args.attn_received || args.attn_flow) {
        return Ok(out);
    }
    let att = pred.attention.as_ref().context("the run kept no cross-attention")?;
    if args.attn_received {
        for dir in [Direction::OneToTwo, Direction::TwoToOne] {
            out.push((format!("attn.{}.received", dir.tag()), received::received(att, dir, None)?));
        }
    }
    if args.attn_flow {
        let grid = |v: &ViewInput| {
            let (rows, cols) = v.grid(patch);
            attn_flow::Grid { rows, cols, patch }
        };
        let opts = attn_flow::FlowOptions { beta: args.beta, reciprocity: args.reciprocity, sink: args.sink };
        let flow = attn_flow::attention_flow(att, Direction::OneToTwo, grid(&pred.view1), grid(&pred.view2), &opts, None)?;
        out.push((format!("attn.{}.flow", Direction::OneToTwo.tag()), flow));
    }
    Ok(out)
}

fn create_parent(path: &std::path::Path) -> anyhow::Result<()> {
    match path.parent() {
        Some(dir) if !dir.as_os_str().is_empty() => {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))
        }
        _ => Ok(()),
    }
}

/// `--attn-queries1/2`, `--mask-keys1/2`: `all` or token indices, parsed before anything runs.
enum Queries {
    All,
    List(Vec<usize>, &'static str),
}

impl Queries {
    fn parse(s: &str, flag: &'static str) -> anyhow::Result<Self> {
        if s.trim() == "all" {
            return Ok(Self::All);
        }
        let list = s
            .split(',')
            .map(|t| t.trim().parse::<usize>().with_context(|| format!("{flag}: `{}` is not a token index (expected i,j,… or all)", t.trim())))
            .collect::<anyhow::Result<Vec<_>>>()?;
        Ok(Self::List(list, flag))
    }

    /// The token indices for a view's `(Hp, Wp)` token grid, each checked against it.
    fn indices(self, grid: (usize, usize)) -> anyhow::Result<Vec<usize>> {
        let n = grid.0 * grid.1;
        match self {
            Self::All => Ok((0..n).collect()),
            Self::List(list, flag) => {
                if let Some(i) = list.iter().find(|&&i| i >= n) {
                    bail!("{flag}: token {i} is out of range (this view has {n} tokens, {}×{})", grid.0, grid.1);
                }
                Ok(list)
            }
        }
    }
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
