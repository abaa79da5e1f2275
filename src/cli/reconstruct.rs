//! `d2viz reconstruct`: images or a folder of frames → pair inference (each image encoded once)
//! → dynamic masks → global alignment → every output format of `scene::export`. With `--list`,
//! one sequence folder per line, `--shard K/N` taking every N-th from the K-th and skipping
//! sequences whose outputs are complete.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use anyhow::{Context, bail};

use super::align::{AlignArgs, stage_bar};
use crate::engine::{BackendChoice, Engine};
use crate::scene::export::{atomic, is_complete, write_scene};
use crate::scene::frames::list_frames;
use crate::scene::pipeline::{Control, planned_pairs, reconstruct};
use crate::scene::shard::{Shard, output_names, read_list};
use crate::scene::SceneGraph;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Checkpoint: a .pth file, a hub folder, a model.safetensors, or a hub model id in the local cache.
    #[arg(long)]
    pub model: String,
    /// The frames, in order.
    #[arg(conflicts_with_all = ["frames", "list"])]
    pub images: Vec<PathBuf>,
    /// A folder of frames (jpg, png, webp, tiff), taken in file-name order.
    #[arg(long, conflicts_with = "list")]
    pub frames: Option<PathBuf>,
    /// A text file with one sequence folder per line (relative to the file's folder); each is
    /// written to its own folder under --out, named by its path below the folders' common parent.
    #[arg(long)]
    pub list: Option<PathBuf>,
    /// With --list: take sequences K, K+N, K+2N, … (K from 0), e.g. `--shard $SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT`.
    #[arg(long, value_name = "K/N", requires = "list")]
    pub shard: Option<Shard>,
    /// Use every n-th frame of a folder.
    #[arg(long, default_value_t = 1)]
    pub stride: usize,
    /// At most this many frames of a folder (after --stride).
    #[arg(long)]
    pub max_frames: Option<usize>,
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Pairs: complete, swin-K[-noncyclic], logwin-K[-noncyclic] or oneref-I (each in both orders).
    #[arg(long, default_value = "complete")]
    pub scene_graph: SceneGraph,
    #[arg(long, value_enum, default_value_t = BackendChoice::Auto)]
    pub backend: BackendChoice,
    /// Network input size (512 or 224); defaults to the checkpoint's training resolution.
    #[arg(long, value_parser = super::parse_network_size)]
    pub size: Option<usize>,
    /// Also write every pair's prediction (`pairs/<i>_<j>.safetensors`, the `infer` format with
    /// `view*.idx`), which `d2viz align --pred` reads.
    #[arg(long)]
    pub keep_pairs: bool,
    /// Images stacked per encoder pass.
    #[arg(long, default_value_t = 4)]
    pub encode_batch: usize,
    #[command(flatten)]
    pub align: AlignArgs,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let engine = super::load_engine(&args.model, args.backend)?;
    if let Some(list) = &args.list {
        let items = read_list(list)?;
        let names = output_names(&items);
        let shard = args.shard.unwrap_or(Shard::all());
        let mine = shard.select(items.into_iter().zip(names).collect());
        eprintln!("{}: shard {}/{} takes {} sequence(s)", list.display(), shard.index, shard.count, mine.len());
        let mut failed = 0;
        for (k, (dir, name)) in mine {
            let out = args.out.join(&name);
            if is_complete(&out) {
                eprintln!("[{k}] {}: complete, skipped", dir.display());
                continue;
            }
            eprintln!("[{k}] {} → {}", dir.display(), out.display());
            let frames = list_frames(&dir, args.stride, args.max_frames);
            if let Err(e) = frames.map_err(anyhow::Error::from).and_then(|f| sequence(&engine, &args, &f, args.stride, &out)) {
                eprintln!("error: [{k}] {}: {e:#}", dir.display());
                failed += 1;
            }
        }
        if failed > 0 {
            bail!("{failed} sequence(s) failed (see above); rerun to retry them, complete ones are skipped");
        }
        return Ok(());
    }
    let (frames, stride) = match &args.frames {
        Some(dir) => (list_frames(dir, args.stride, args.max_frames)?, args.stride),
        None => {
            if args.images.len() < 2 {
                bail!("give at least two images, --frames DIR or --list FILE");
            }
            (args.images.clone(), 1)
        }
    };
    sequence(&engine, &args, &frames, stride, &args.out)
}

/// One sequence; `stride` is the folder's `--stride` (1 for images given one by one), so that the
/// outputs number each frame by its place in the folder.
fn sequence(engine: &Engine, args: &Args, frames: &[PathBuf], stride: usize, out: &Path) -> anyhow::Result<()> {
    let (mut opts, export) = args.align.options(frames.len())?;
    opts.graph = args.scene_graph;
    opts.size = args.size;
    opts.encode_batch = args.encode_batch;
    let (pairs, graph_pairs) = planned_pairs(&opts.graph, frames.len(), opts.still)?;
    let extra = pairs.len() - graph_pairs;
    eprintln!(
        "{} frames, scene graph {}: {graph_pairs} pairs{}",
        frames.len(),
        opts.graph,
        if extra > 0 { format!(" (+{extra} consecutive pairs for the dynamic analysis)") } else { String::new() }
    );
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let pairs_dir = out.join("pairs");
    let mut kept = Vec::new();
    if args.keep_pairs {
        std::fs::create_dir_all(&pairs_dir).with_context(|| format!("creating {}", pairs_dir.display()))?;
    }
    let (bar, report) = stage_bar();
    let cancel = Arc::new(AtomicBool::new(false));
    let result = reconstruct(engine, frames, &opts, &Control { progress: &report, cancel: Some(&cancel), partial: None }, |i, j, pred| {
        if args.keep_pairs {
            let rel = format!("pairs/{i:04}_{j:04}.safetensors");
            atomic(&out.join(&rel), |tmp| pred.save_indexed(tmp, None, None, Some((i, j))))?;
            kept.push(rel);
        }
        Ok(())
    });
    bar.finish_and_clear();
    let mut rec = result?;
    // The trajectory's first column is the original frame number (README), not the place in the strided list.
    for f in &mut rec.scene.frames {
        f.index *= stride;
    }
    for note in &rec.notes {
        eprintln!("note: {note}");
    }
    eprintln!("loss {:.6} → {:.6} after {} iterations", rec.init_loss, rec.final_loss, opts.align.optim.niter);
    let files = write_scene(out, &rec.scene, &export, &kept).with_context(|| format!("writing {}", out.display()))?;
    eprintln!("wrote {} files to {}", files.len() + 1, out.display());
    Ok(())
}
