//! `d2viz attn-stats`: attention diagnostics of a checkpoint on a pair with known flow, as JSON:
//! for every decoder layer and head (plus the head and layer means), the fraction of query
//! tokens whose cross-attention argmax lands within `--radius` pixels (default one patch) of the
//! true correspondence, and the mean attention entropy in nats (see
//! [`crate::compare::attn_stats`]).
//!
//! The flow says which way: `--flow21` (Sintel `.flo`, view-2 pixels → view 1) takes queries in
//! image 2 and their attention over image 1 (`dec_blocks2`), `--flow12` the other way; `--gt`
//! (a synthetic pair's `d2viz-gt`) gives both, with occluded queries left out. Flows at another
//! resolution are resized and cropped the way `infer` prepares the images. Instead of
//! `--model`, `--pred` reads an `infer` output's attention rows (only its listed query tokens
//! take part).
//!
//! `--flow` adds ZeroCo's soft-argmax attention flow ([`crate::compare::attn_flow`]) of each
//! direction, scored per layer and for the layer mean (AEPE, PCK@1/3/5 px) at the same query
//! tokens, with the pointmap flow's EPE there (`flow_21`, the 2to1 direction) beside it.

use std::path::PathBuf;

use anyhow::{Context, bail};

use crate::compare::model_b::{samples_of, stats_of_samples};
use crate::dynamic::pair_analysis::GroundTruthView;
use crate::pair::{RunInfo, PairModel, patch_size_of};
use crate::compare::attn_stats::AttnStats;
use crate::dynamic::formats::{read_flo, read_gt};
use crate::dynamic::map::{FlowMap, Mask};
use crate::dynamic::resample::flow_to_input;
use crate::engine::{BackendChoice, RunOptions};
use crate::prediction::{Direction, Prediction};

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Checkpoint (.pth, hub folder, model.safetensors or a hub model id).
    #[arg(long, required_unless_present = "pred", conflicts_with = "pred")]
    pub model: Option<String>,
    /// The two images (view 1, view 2), with --model.
    pub images: Vec<PathBuf>,
    /// An `infer --out` file with attention rows (`--attn-queries1/2`) instead of a checkpoint.
    #[arg(long)]
    pub pred: Option<PathBuf>,
    /// Ground-truth flow of view-2 pixels to view 1 (.flo): queries in image 2.
    #[arg(long)]
    pub flow21: Option<PathBuf>,
    /// Ground-truth flow of view-1 pixels to view 2 (.flo): queries in image 1.
    #[arg(long)]
    pub flow12: Option<PathBuf>,
    /// A `d2viz-gt` ground truth: both directions, occluded queries left out.
    #[arg(long, conflicts_with_all = ["flow21", "flow12"])]
    pub gt: Option<PathBuf>,
    /// Query tokens per direction, evenly spread over those with a known correspondence (0 = all).
    #[arg(long, default_value_t = 0)]
    pub queries: usize,
    /// Hit radius in pixels (default: one patch).
    #[arg(long)]
    pub radius: Option<f32>,
    /// Network input size (512 or 224); default: the checkpoint's training size.
    #[arg(long)]
    pub size: Option<usize>,
    #[arg(long, value_enum, default_value_t = BackendChoice::Auto)]
    pub backend: BackendChoice,
    #[command(flatten)]
    pub cpu: super::args::CpuArgs,
    /// Output JSON file.
    #[arg(long)]
    pub out: PathBuf,
    /// Also score ZeroCo's soft-argmax attention flow per layer and for the layer mean: AEPE and
    /// PCK@1/3/5 px at the same query tokens, beside the pointmap flow's EPE (needs --model).
    #[arg(long)]
    pub flow: bool,
    /// Soft-argmax temperature of --flow.
    #[arg(long, default_value_t = crate::compare::attn_flow::DEFAULT_BETA, requires = "flow", value_parser = super::parse_positive::<f32>)]
    pub beta: f32,
    /// --flow: ZeroCo's reciprocity (the mean with the other direction's map, transposed).
    #[arg(long, requires = "flow")]
    pub reciprocity: bool,
    /// --flow: suppress the attention sink (key token 0).
    #[arg(long, requires = "flow")]
    pub sink: bool,
}

/// A direction's flow (query view pixels → key view) and occluded query pixels, at the input pixels.
type Truth = (Direction, FlowMap, Mask);

fn truth(args: &Args, sizes: [(usize, usize); 2]) -> anyhow::Result<Vec<Truth>> {
    if let Some(gt) = &args.gt {
        let file = read_gt(gt)?;
        let g = GroundTruthView::new(gt, &file, sizes).with_context(|| format!("{}: bringing it to the network's pixels", gt.display()))?;
        let [f12, f21] = g.flows;
        let [o1, o2] = g.occlusion;
        return Ok(vec![(Direction::OneToTwo, f12, o1), (Direction::TwoToOne, f21, o2)]);
    }
    let mut out = Vec::new();
    for (flag, path, dir, v) in [("--flow12", &args.flow12, Direction::OneToTwo, 0), ("--flow21", &args.flow21, Direction::TwoToOne, 1)] {
        let Some(path) = path else { continue };
        let flow = flow_to_input(&read_flo(path)?, sizes[v], &format!("{flag} {}", path.display()))?;
        let none = Mask::filled(flow.width, flow.height, false);
        out.push((dir, flow, none));
    }
    Ok(out)
}

fn scene(args: &Args) -> anyhow::Result<PairModel> {
    match (&args.model, &args.pred) {
        (Some(model), _) => {
            let [a, b] = &args.images[..] else { bail!("expected two images, got {}", args.images.len()) };
            let engine = super::load_engine_with(model, args.backend, &args.cpu.options())?;
            let run = RunOptions { size: args.size, keep_attention: true, progress: None, cancel: None };
            let pred = engine.run_pair(a, b, &run).with_context(|| format!("running {} + {}", a.display(), b.display()))?;
            let info = RunInfo { source: model.clone(), family: Some(engine.config().family()), images: [a.display().to_string(), b.display().to_string()], ..RunInfo::default() };
            Ok(PairModel::new(pred, info, engine.config().patch_size)?)
        }
        (None, Some(pred)) => {
            if !args.images.is_empty() {
                bail!("--pred gives the images: no IMG1 IMG2 with it");
            }
            let p = Prediction::load(pred).with_context(|| format!("reading {}", pred.display()))?;
            let patch = patch_size_of(&p);
            Ok(PairModel::new(p, RunInfo { source: pred.display().to_string(), ..RunInfo::default() }, patch)?)
        }
        (None, None) => bail!("give --model CKPT IMG1 IMG2 or --pred FILE"),
    }
}

fn direction_json(dir: Direction, s: &AttnStats) -> serde_json::Value {
    serde_json::json!({
        "direction": dir.tag(),
        "query_image": if dir == Direction::OneToTwo { 1 } else { 2 },
        "queries": s.queries,
        "layers": s.layers,
        "heads": s.heads,
        "key_tokens": s.key_tokens,
        "max_entropy": s.max_entropy(),
        "hit_rate": AttnStats::table(&s.hit_rate, s.heads),
        "entropy": AttnStats::table(&s.entropy, s.heads),
    })
}

/// `--flow`: the attention flow's AEPE and PCK per layer (last entry: the layer mean) and the
/// pointmap flow's EPE at the same query tokens (`flow_21` of this pass; `null` for 1to2, whose
/// pointmap flow needs the swapped pass).
fn flow_json(args: &Args, scene: &PairModel, dir: Direction, flow: &FlowMap, occluded: &Mask) -> anyhow::Result<serde_json::Value> {
    use crate::compare::attn_flow::{FlowOptions, Grid, attention_flow, flow_scores};
    use crate::compare::attn_stats::query_samples;
    let att = scene.pred.attention.as_ref().context("the run kept no cross-attention")?;
    let qv = if dir == Direction::OneToTwo { 0 } else { 1 };
    let grid = |v: usize| {
        let (cols, rows) = (scene.sizes[v].0 / scene.patch, scene.sizes[v].1 / scene.patch);
        Grid { rows, cols, patch: scene.patch }
    };
    let samples = query_samples(scene.sizes[qv], scene.sizes[1 - qv], scene.patch, flow, Some(occluded), |_| true, args.queries)?;
    let truth: Vec<(usize, [f32; 2])> = samples.iter().map(|s| (s.token, [s.target[0] - s.pixel[0] as f32, s.target[1] - s.pixel[1] as f32])).collect();
    let opts = FlowOptions { beta: args.beta, reciprocity: args.reciprocity, sink: args.sink };
    let attn = attention_flow(att, dir, grid(qv), grid(1 - qv), &opts, None)?;
    let scores = flow_scores(&attn, &truth)?;
    let pointmap_epe = (dir == Direction::TwoToOne).then(|| -> anyhow::Result<Option<f64>> {
        let pair = crate::dynamic::analysis::PairPoints::from_prediction(&scene.pred)?;
        let pm = crate::dynamic::flow::pointmap_flow(&pair.pts2, &pair.pts1, true);
        let errs: Vec<f64> = truth
            .iter()
            .zip(&samples)
            .filter_map(|((_, g), s)| {
                let f = pm.get(s.pixel[0], s.pixel[1]);
                crate::dynamic::map::is_finite2(f).then(|| ((f[0] - g[0]) as f64).hypot((f[1] - g[1]) as f64))
            })
            .collect();
        Ok((!errs.is_empty()).then(|| errs.iter().sum::<f64>() / errs.len() as f64))
    });
    let layers = scores.len() - 1;
    Ok(serde_json::json!({
        "beta": args.beta,
        "reciprocity": args.reciprocity,
        "sink": args.sink,
        "queries": samples.len(),
        "layout": "aepe[l] and pck_1/3/5[l] per layer, the last entry from the layer mean",
        "aepe": scores.iter().map(|s| s.aepe).collect::<Vec<_>>(),
        "pck_1": scores.iter().map(|s| s.pck[0]).collect::<Vec<_>>(),
        "pck_3": scores.iter().map(|s| s.pck[1]).collect::<Vec<_>>(),
        "pck_5": scores.iter().map(|s| s.pck[2]).collect::<Vec<_>>(),
        "best_layer": (0..layers).min_by(|&a, &b| scores[a].aepe.total_cmp(&scores[b].aepe)).map(|l| l + 1),
        "pointmap_epe": pointmap_epe.transpose()?.flatten(),
    }))
}

/// The whole command on a pool of `--threads` workers (the statistics are parallel).
pub fn run(args: Args) -> anyhow::Result<()> {
    args.cpu.threads.install(|| stats(&args))?
}

fn stats(args: &Args) -> anyhow::Result<()> {
    if let Some(r) = args.radius
        && !(r.is_finite() && r > 0.0)
    {
        bail!("--radius {r}: a distance in pixels, > 0");
    }
    if args.gt.is_none() && args.flow21.is_none() && args.flow12.is_none() {
        bail!("give the true correspondences: --flow21 F.flo, --flow12 F.flo or --gt gt.safetensors");
    }
    if args.flow && args.model.is_none() {
        bail!("--flow needs the q/k of a run: give --model CKPT IMG1 IMG2 (an --pred file keeps only some rows)");
    }
    let scene = scene(args)?;
    let radius = args.radius.unwrap_or(scene.patch as f32);
    let mut dirs = Vec::new();
    // A direction without a usable query (no attention rows that way, or none with a known
    // correspondence) is noted; it is an error only when no direction is usable.
    let mut notes = Vec::new();
    for (dir, flow, occluded) in truth(args, scene.sizes)? {
        let what = || format!("direction {}", dir.tag());
        let samples = samples_of(&scene, dir, &flow, &occluded, args.queries).with_context(what)?;
        if samples.is_empty() {
            let qv = if dir == Direction::OneToTwo { 1 } else { 2 };
            notes.push(format!("direction {}: no query in image {qv} has both an attention row and a known correspondence inside the other image", dir.tag()));
            continue;
        }
        let s = stats_of_samples(&scene, dir, &samples, radius, None).with_context(what)?;
        eprintln!("{}: {} queries, best hit rate {:.3}", dir.tag(), s.queries, s.hit_rate.iter().copied().fold(0.0, f32::max));
        let mut json = direction_json(dir, &s);
        if args.flow {
            json["flow"] = flow_json(args, &scene, dir, &flow, &occluded).with_context(|| format!("attention flow, direction {}", dir.tag()))?;
        }
        dirs.push(json);
    }
    if dirs.is_empty() {
        bail!("no direction has a usable query: {}", notes.join("; "));
    }
    for n in &notes {
        eprintln!("note: {n}");
    }
    let json = serde_json::json!({
        "source": scene.info.source,
        "size": [[scene.sizes[0].0, scene.sizes[0].1], [scene.sizes[1].0, scene.sizes[1].1]],
        "patch": scene.patch,
        "radius_px": radius,
        "layout": "hit_rate[l][h] and entropy[l][h] (nats): last row = mean over layers, last column = mean over heads",
        "directions": dirs,
        "notes": notes,
    });
    if let Some(dir) = args.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    std::fs::write(&args.out, serde_json::to_string_pretty(&json)?).with_context(|| format!("writing {}", args.out.display()))?;
    eprintln!("wrote {}", args.out.display());
    Ok(())
}
