//! `d2viz eval`: depth and flow metrics of a prediction against ground truth, one JSON object
//! on stdout: `{"abs_rel", "delta1" (fraction), "epe" (px), "abs_rel_dynamic", "delta1_dynamic"}`
//! (null when the inputs for a metric are missing) plus the pixel counts behind them.
//!
//! Depth is affine-aligned per view (`--align depth|disparity`, see `dynamic::metrics`) and the
//! views' pixels are pooled. View 1's predicted depth is the z of `X^{1,1}`; view 2's comes from
//! the analysis (z of `X^{2,2}` with `--pred-reverse`, else of `T_21⁻¹ X^{2,1}` after PnP). EPE
//! compares the pointmap flow `flow_21` with `--flow21` on the pixels `--occ` does not mark
//! (for Sintel, order the pair as (frame t+1, frame t): Sintel's forward flow and occlusions of
//! frame t are then this pair's `flow_21` and view-2 occlusions). Ground truth at another
//! resolution is resized (nearest) and cropped the way `infer` prepares images.

use std::path::PathBuf;

use crate::dynamic::analysis::{AnalyzeParams, Geometry, PairPoints};
use crate::dynamic::formats::{GtFile, read_dpt, read_flo, read_gt, read_mask_png};
use crate::dynamic::map::{FlowMap, Mask, ScalarMap};
use crate::dynamic::metrics::{Align, DepthErrors, align_depth, epe};
use crate::dynamic::resample::{flow_to_input, to_input};
use crate::prediction::Prediction;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// A `d2viz infer --out` file.
    #[arg(long)]
    pub pred: PathBuf,
    /// Its reverse run (images swapped): view 2's depth then comes from its own pointmap.
    #[arg(long)]
    pub pred_reverse: Option<PathBuf>,
    /// View-1 ground-truth depth (Sintel .dpt).
    #[arg(long, required_unless_present = "gt")]
    pub depth1: Option<PathBuf>,
    /// View-2 ground-truth depth (.dpt).
    #[arg(long)]
    pub depth2: Option<PathBuf>,
    /// Ground-truth flow of view-2 pixels to view 1 (.flo).
    #[arg(long)]
    pub flow21: Option<PathBuf>,
    /// View-1 dynamic mask (PNG, non-zero = dynamic) for the *_dynamic metrics.
    #[arg(long)]
    pub mask: Option<PathBuf>,
    /// View-2 dynamic mask (PNG).
    #[arg(long)]
    pub mask2: Option<PathBuf>,
    /// View-2 occlusion mask (PNG, non-zero = occluded): those pixels are left out of EPE.
    #[arg(long)]
    pub occ: Option<PathBuf>,
    /// Ground truth in our `d2viz-gt` safetensors layout (depths, flow21, true masks); the
    /// explicit flags above override its parts.
    #[arg(long)]
    pub gt: Option<PathBuf>,
    /// Affine alignment in depth or in disparity.
    #[arg(long, value_enum, default_value_t)]
    pub align: Align,
    /// Ignore ground truth at or beyond this depth.
    #[arg(long, value_parser = super::parse_positive::<f32>)]
    pub max_depth: Option<f32>,
    /// Refine the pointmap-flow matches to sub-pixel positions (default: the paper's whole-pixel
    /// nearest neighbours).
    #[arg(long)]
    pub subpixel: bool,
    /// The PnP behind view 2's depth.
    #[command(flatten)]
    pub pnp: super::args::PnpConfArgs,
}

struct Inputs {
    depth1: Option<ScalarMap>,
    depth2: Option<ScalarMap>,
    flow21: Option<FlowMap>,
    dyn1: Option<Mask>,
    dyn2: Option<Mask>,
    occ2: Option<Mask>,
}

fn inputs(args: &Args) -> anyhow::Result<Inputs> {
    let file: Option<GtFile> = args.gt.as_deref().map(read_gt).transpose()?;
    let (mut i, gt_flow21) = match file {
        Some(f) => (
            Inputs {
                depth1: Some(f.gt.depth1),
                depth2: Some(f.gt.depth2),
                flow21: None,
                dyn1: f.dyn1,
                dyn2: f.dyn2,
                occ2: f.occ2,
            },
            f.gt.flow21,
        ),
        None => (Inputs { depth1: None, depth2: None, flow21: None, dyn1: None, dyn2: None, occ2: None }, None),
    };
    i.flow21 = gt_flow21;
    if let Some(p) = &args.depth1 {
        i.depth1 = Some(read_dpt(p)?);
    }
    if let Some(p) = &args.depth2 {
        i.depth2 = Some(read_dpt(p)?);
    }
    if let Some(p) = &args.flow21 {
        i.flow21 = Some(read_flo(p)?);
    }
    if let Some(p) = &args.mask {
        i.dyn1 = Some(read_mask_png(p)?);
    }
    if let Some(p) = &args.mask2 {
        i.dyn2 = Some(read_mask_png(p)?);
    }
    if let Some(p) = &args.occ {
        i.occ2 = Some(read_mask_png(p)?);
    }
    Ok(i)
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let inp = inputs(&args)?;
    let fwd = PairPoints::from_prediction(&Prediction::load(&args.pred)?)?;
    let rev = args.pred_reverse.as_deref().map(|p| PairPoints::from_prediction(&Prediction::load(p)?)).transpose()?;
    let size1 = (fwd.pts1.width, fwd.pts1.height);
    let size2 = (fwd.pts2.width, fwd.pts2.height);
    let geometry = if inp.depth2.is_some() || inp.flow21.is_some() {
        let params = AnalyzeParams { conf_threshold: args.pnp.conf_threshold, subpixel_flow: args.subpixel, ..Default::default() };
        Some(Geometry::new(&fwd, rev.as_ref(), &params)?)
    } else {
        None
    };

    let mut all = DepthErrors::default();
    let mut dynamic = DepthErrors::default();
    let mut any_region = false;
    let views = [
        (inp.depth1.as_ref(), Some(fwd.pts1.z()), inp.dyn1.as_ref(), size1, "view-1"),
        (inp.depth2.as_ref(), geometry.as_ref().map(|g| g.depth2.clone()), inp.dyn2.as_ref(), size2, "view-2"),
    ];
    for (gt, pred, region, size, what) in views {
        let (Some(gt), Some(pred)) = (gt, pred) else { continue };
        let gt = to_input(gt, size, &format!("{what} ground-truth depth"))?;
        let aligned = align_depth(&pred, &gt, args.align, args.max_depth)?;
        all.add(&aligned.errors(&gt, None)?);
        if let Some(r) = region {
            let r = to_input(r, size, &format!("{what} dynamic mask"))?;
            dynamic.add(&aligned.errors(&gt, Some(&r))?);
            any_region = true;
        }
    }
    let epe_px = match (&inp.flow21, &geometry) {
        (Some(gt), Some(g)) => {
            let gt = flow_to_input(gt, size2, "ground-truth flow21")?;
            let visible = inp
                .occ2
                .as_ref()
                .map(|o| to_input(o, size2, "view-2 occlusion mask").map(|o| o.map(|&b| !b)))
                .transpose()?;
            epe(&g.flow_21, &gt, visible.as_ref())?
        }
        _ => None,
    };
    let json = serde_json::json!({
        "abs_rel": all.abs_rel(),
        "delta1": all.delta1(),
        "epe": epe_px,
        "abs_rel_dynamic": if any_region { dynamic.abs_rel() } else { None },
        "delta1_dynamic": if any_region { dynamic.delta1() } else { None },
        "depth_pixels": all.count,
        "dynamic_pixels": dynamic.count,
    });
    println!("{}", serde_json::to_string(&json)?);
    Ok(())
}
