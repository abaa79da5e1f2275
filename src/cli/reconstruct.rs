//! `d2viz reconstruct`: images or a folder of frames → pair inference (each image encoded once)
//! → dynamic masks → global alignment → every output format of `scene::export`. With `--list`,
//! one sequence folder per line, `--shard K/N` taking every N-th from the K-th and skipping
//! sequences whose outputs are complete. With `--attn-dynamic`, Easi3R's attention-derived
//! masks too ([`crate::scene::easi3r`]).

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use anyhow::{Context, bail};
use safetensors::tensor::{Dtype, TensorView};

use super::align::{AlignArgs, stage_bar};
use crate::dynamic::formats::write_mask_png;
use crate::engine::{BackendChoice, Engine};
use crate::scene::align::AlignedScene;
use crate::scene::easi3r::{FrameMasks, MASK_KEY, PairMaps, SCORE_KEY, THRESHOLD_KEY, check_pairs, dynamic_scores, refine_kmeans};
use crate::tensor::HostTensor;
use crate::scene::export::{atomic, is_complete, unique_names, write_scene};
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
    /// Also Easi3R's attention-derived dynamic masks, `dyn_attn/<frame>.png`, with their scores
    /// in scene.safetensors (`dyn_attn.score`, `dyn_attn`, `dyn_attn.threshold`). Each pair's
    /// cross-attention q/k are kept until reduced to their received scores (one pair at a time:
    /// 4 × layers × tokens × width floats, ~110 MB for ViT-L at 512); each frame must be in two
    /// pairs per side (a symmetric scene graph).
    #[arg(long)]
    pub attn_dynamic: bool,
    /// With --attn-dynamic: Easi3R's k-means refinement (64 clusters) on the frames' encoder
    /// tokens before the masks are cut (costs one more encoder pass per frame).
    #[arg(long, requires = "attn_dynamic")]
    pub attn_kmeans: bool,
    #[command(flatten)]
    pub cpu: super::args::CpuArgs,
    #[command(flatten)]
    pub align: AlignArgs,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let engine = super::load_engine_with(&args.model, args.backend, &args.cpu.options())?;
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
    opts.keep_attention = args.attn_dynamic;
    let (pairs, graph_pairs) = planned_pairs(&opts.graph, frames.len(), opts.still)?;
    if args.attn_dynamic {
        check_pairs(frames.len(), &pairs).context("--attn-dynamic")?;
    }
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
    let mut attn_maps = Vec::new();
    let result = reconstruct(engine, frames, &opts, &Control { progress: &report, cancel: Some(&cancel), partial: None }, |i, j, pred| {
        if args.attn_dynamic {
            let att = pred.attention.as_ref().ok_or_else(|| crate::error::Error::invalid(format!("pair ({i}, {j}): no cross-attention kept")))?;
            attn_maps.push(PairMaps::from_attention(i, j, att)?);
        }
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
    let features = if args.attn_kmeans { Some(encoder_tokens(engine, frames, opts.size, &cancel)?) } else { None };
    let easi3r = if args.attn_dynamic {
        Some(attn_dynamic(out, &rec.scene, &attn_maps, features.as_deref(), engine.config().patch_size).context("Easi3R's dynamic masks")?)
    } else {
        None
    };
    if let Some((files, _)) = &easi3r {
        kept.extend(files.iter().cloned());
    }
    let files = write_scene(out, &rec.scene, &export, &kept).with_context(|| format!("writing {}", out.display()))?;
    if let Some((_, tensors)) = easi3r {
        add_tensors(&out.join("scene.safetensors"), tensors)?;
    }
    eprintln!("wrote {} files to {}", files.len() + 1, out.display());
    Ok(())
}

/// Easi3R's scores and masks of the aligned frames: writes `dyn_attn/<frame>.png`, returns their
/// names and the tensors for scene.safetensors.
fn attn_dynamic(out: &Path, scene: &AlignedScene, maps: &[PairMaps], features: Option<&[HostTensor]>, patch: usize) -> anyhow::Result<(Vec<String>, Vec<Added>)> {
    let (w, h) = scene.frames.first().map(|f| (f.width, f.height)).context("no frames")?;
    let n = scene.num_frames();
    let mut scores = dynamic_scores(n, (h / patch, w / patch), maps)?;
    if let Some(f) = features {
        scores = refine_kmeans(&scores, f, KMEANS_CLUSTERS, KMEANS_SEED)?.0;
    }
    let FrameMasks { masks, threshold: cut, .. } = FrameMasks::new(&scores, w, h)?;
    let dir = out.join("dyn_attn");
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut files = Vec::new();
    for (name, m) in unique_names(scene).iter().zip(&masks) {
        let rel = format!("dyn_attn/{name}.png");
        atomic(&out.join(&rel), |tmp| write_mask_png(tmp, m))?;
        files.push(rel);
    }
    let f32s = |v: &[f32]| bytemuck::cast_slice::<f32, u8>(v).to_vec();
    let tensors = vec![
        (SCORE_KEY.to_string(), Dtype::F32, vec![n, h / patch, w / patch], f32s(&scores.score.concat())),
        (MASK_KEY.to_string(), Dtype::U8, vec![n, h, w], masks.iter().flat_map(|m| m.data.iter().map(|&b| b as u8)).collect()),
        (THRESHOLD_KEY.to_string(), Dtype::F32, vec![1], f32s(&[cut])),
    ];
    eprintln!("Easi3R: threshold {cut:.3}, {} of {} pixels dynamic", masks.iter().map(|m| m.count()).sum::<usize>(), n * w * h);
    Ok((files, tensors))
}

/// Easi3R's cluster count, and our k-means seed (theirs is scikit-learn's `random_state=42`).
const KMEANS_CLUSTERS: usize = 64;
const KMEANS_SEED: u64 = 42;

/// Every frame's encoder tokens, preprocessed as the run did.
fn encoder_tokens(engine: &Engine, frames: &[PathBuf], size: Option<usize>, cancel: &AtomicBool) -> anyhow::Result<Vec<HostTensor>> {
    let size = size.unwrap_or_else(|| engine.config().training_size());
    let mut out = Vec::with_capacity(frames.len());
    for path in frames {
        let img = crate::preprocess::load_image(path, size)?.tensor();
        out.extend(engine.encode(&[&img], Some(cancel))?);
    }
    Ok(out)
}

/// A tensor to add to a safetensors file: name, dtype, shape, little-endian bytes.
type Added = (String, Dtype, Vec<usize>, Vec<u8>);

/// Rewrites a safetensors file with more tensors, its others and its metadata kept.
fn add_tensors(path: &Path, tensors: Vec<Added>) -> anyhow::Result<()> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let st = safetensors::SafeTensors::deserialize(&bytes).with_context(|| format!("{}: not a safetensors file", path.display()))?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).with_context(|| format!("{}: its header", path.display()))?;
    let mut views: Vec<(String, TensorView<'_>)> = st.tensors();
    for (k, dtype, shape, b) in &tensors {
        views.push((k.clone(), TensorView::new(*dtype, shape.clone(), b)?));
    }
    let out = safetensors::serialize(views, meta.metadata().clone())?;
    atomic(path, |tmp| std::fs::write(tmp, &out).map_err(|e| crate::error::Error::io(tmp, e)))?;
    Ok(())
}
