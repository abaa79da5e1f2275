//! `d2viz sdap`: occlusion and dynamic masks and the static-dynamic aligned target pointmaps
//! from ground truth (Sintel `.dpt`/`.cam`/`.flo`, or our `d2viz-gt` safetensors with `--gt`),
//! optionally with the paper's losses of a prediction.
//!
//! Writes `dynamic_mask_1.png`, `dynamic_mask_2.png`, `occlusion_mask_1.png`,
//! `occlusion_mask_2.png` (255 = set) and `sdap.safetensors` (`sdap.pts3d_1`, `sdap.pts3d_2_in_1`
//! `[H, W, 3]` f32, `mask.dyn1/2`, `mask.occ1/2` `[H, W]` u8 1 = set, and more, see
//! `dynamic::formats`). With `--pred` also `losses.json`.

use std::path::PathBuf;

use anyhow::Context;

use crate::dynamic::analysis::PairPoints;
use crate::dynamic::formats::{read_cam, read_dpt, read_flo, read_gt, write_mask_png, write_sdap};
use crate::dynamic::sdap::{DEFAULT_ALPHA, GroundTruth, build, losses};
use crate::prediction::Prediction;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// View-1 depth (Sintel .dpt).
    #[arg(long, required_unless_present = "gt", conflicts_with = "gt")]
    pub depth1: Option<PathBuf>,
    /// View-2 depth (.dpt).
    #[arg(long, required_unless_present = "gt")]
    pub depth2: Option<PathBuf>,
    /// View-1 camera (Sintel .cam: intrinsics and world → camera).
    #[arg(long, required_unless_present = "gt")]
    pub cam1: Option<PathBuf>,
    #[arg(long, required_unless_present = "gt")]
    pub cam2: Option<PathBuf>,
    /// Forward flow, view 1 → view 2 (.flo).
    #[arg(long, required_unless_present = "gt")]
    pub flow12: Option<PathBuf>,
    /// Backward flow, view 2 → view 1 (.flo); derived by z-buffered splatting of the forward
    /// flow when absent.
    #[arg(long)]
    pub flow21: Option<PathBuf>,
    /// Ground truth in our `d2viz-gt` safetensors layout instead of the Sintel files.
    #[arg(long, conflicts_with_all = ["depth2", "cam1", "cam2", "flow12", "flow21"])]
    pub gt: Option<PathBuf>,
    #[command(flatten)]
    pub masks: super::args::MaskArgs,
    /// A prediction (`infer --out`) to score with L_static and L_dyn (writes losses.json).
    #[arg(long)]
    pub pred: Option<PathBuf>,
    /// Its reverse run (images swapped), for the second term of L_dyn.
    #[arg(long, requires = "pred")]
    pub pred_reverse: Option<PathBuf>,
    /// DUSt3R's confidence weight α.
    #[arg(long, default_value_t = DEFAULT_ALPHA, value_parser = super::parse_positive::<f64>)]
    pub alpha: f64,
    /// Output folder (created).
    #[arg(long)]
    pub out: PathBuf,
}

fn ground_truth(args: &Args) -> anyhow::Result<GroundTruth> {
    if let Some(gt) = &args.gt {
        return Ok(read_gt(gt)?.gt);
    }
    let need = |p: &Option<PathBuf>, flag: &str| p.clone().with_context(|| format!("missing {flag}"));
    let cam1 = read_cam(&need(&args.cam1, "--cam1")?)?;
    let cam2 = read_cam(&need(&args.cam2, "--cam2")?)?;
    Ok(GroundTruth {
        depth1: read_dpt(&need(&args.depth1, "--depth1")?)?,
        depth2: read_dpt(&need(&args.depth2, "--depth2")?)?,
        k1: cam1.k(),
        k2: cam2.k(),
        world_to_cam1: cam1.world_to_cam,
        world_to_cam2: cam2.world_to_cam,
        flow12: read_flo(&need(&args.flow12, "--flow12")?)?,
        flow21: args.flow21.as_deref().map(read_flo).transpose()?,
    })
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let gt = ground_truth(&args)?;
    let sdap = build(&gt, args.masks.tau, args.masks.t)?;
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    for (name, m) in [
        ("dynamic_mask_1.png", &sdap.dyn1),
        ("dynamic_mask_2.png", &sdap.dyn2),
        ("occlusion_mask_1.png", &sdap.occ1),
        ("occlusion_mask_2.png", &sdap.occ2),
    ] {
        write_mask_png(&args.out.join(name), m)?;
    }
    write_sdap(&args.out.join("sdap.safetensors"), &sdap)?;
    if let Some(pred) = &args.pred {
        let fwd = PairPoints::from_prediction(&Prediction::load(pred)?)?;
        let rev = args.pred_reverse.as_deref().map(|p| PairPoints::from_prediction(&Prediction::load(p)?)).transpose()?;
        let targets = sdap.to_input_size((fwd.pts1.width, fwd.pts1.height), (fwd.pts2.width, fwd.pts2.height))?;
        let l = losses(&fwd, rev.as_ref(), &targets, args.alpha)?;
        let path = args.out.join("losses.json");
        std::fs::write(&path, serde_json::to_string_pretty(&l)? + "\n").with_context(|| format!("writing {}", path.display()))?;
    }
    eprintln!(
        "{} / {} dynamic, {} / {} occluded pixels (views 1 / 2) → {}",
        sdap.dyn1.count(),
        sdap.dyn2.count(),
        sdap.occ1.count(),
        sdap.occ2.count(),
        args.out.display()
    );
    Ok(())
}
