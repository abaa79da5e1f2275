//! `d2viz analyze`: focal, relative pose, pointmap flow, dynamic and occlusion masks of a
//! prediction (and its reverse run), written to a folder.
//!
//! Writes `analysis.json` (`focal1`, `focal2` with both orders, `T_21` as 4×4 rows mapping
//! view-2 camera coordinates to view-1 camera coordinates, `pnp_inliers`, `reverse_scale` (the
//! factor that brought the reverse run to the forward run's scale), the thresholds asked for
//! (`tau`, `t`) and applied after the noise floor (`tau_applied_1/2`, `t_applied`), mask sizes), `flow_21.flo`, `dynamic_mask_2.png` and `unmatched_mask_2.png` (view-2 pixels
//! with no counterpart in view 1, left out of the dynamic mask); with both orders also
//! `flow_12.flo`, `dynamic_mask_1.png`, `unmatched_mask_1.png`, `occlusion_mask_1.png`,
//! `occlusion_mask_2.png`. Flow pictures
//! (`flow_21.png`, `flow_12.png`, Middlebury colour wheel) and, when the checkpoint has a
//! dynamic-mask head, `dyn_prob_1.png`/`dyn_prob_2.png` (σ(logit)·255) come along.

use std::path::{Path, PathBuf};

use anyhow::Context;

use crate::dynamic::analysis::{Analysis, AnalyzeParams, analyze};
use crate::dynamic::camera::matrix_rows;
use crate::dynamic::flow::flow_to_rgb;
use crate::dynamic::formats::{write_flo, write_mask_png, write_rgb_png};
use crate::dynamic::map::ScalarMap;
use crate::engine::{BackendChoice, RunOptions};
use crate::prediction::Prediction;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Checkpoint to run on IMG1 IMG2, in both orders.
    #[arg(long, conflicts_with_all = ["pred", "pred_reverse"], requires = "images")]
    pub model: Option<String>,
    /// The two images (with --model).
    #[arg(value_names = ["IMG1", "IMG2"], num_args = 2)]
    pub images: Vec<PathBuf>,
    /// A `d2viz infer --out` file.
    #[arg(long, required_unless_present = "model")]
    pub pred: Option<PathBuf>,
    /// The same pair's `infer` output with the images swapped.
    #[arg(long, requires = "pred")]
    pub pred_reverse: Option<PathBuf>,
    /// Output folder (created).
    #[arg(long)]
    pub out: PathBuf,
    #[command(flatten)]
    pub analysis: super::args::AnalysisArgs,
    /// A pixel whose nearest point in the other view is farther than this many local point
    /// spacings, and not in front of that view's surface, is unmatched.
    #[arg(long, default_value_t = 2.0, value_parser = super::parse_positive::<f32>)]
    pub unmatched_gap: f32,
    /// Keep the nearest-neighbour matches at whole pixels (the paper's matches) instead of
    /// refining them to sub-pixel positions.
    #[arg(long)]
    pub whole_pixel_flow: bool,
    /// Backend for --model.
    #[arg(long, value_enum, default_value_t)]
    pub backend: BackendChoice,
    #[command(flatten)]
    pub cpu: super::args::CpuArgs,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let params = AnalyzeParams { subpixel_flow: !args.whole_pixel_flow, unmatched_gap: args.unmatched_gap, ..args.analysis.params() };
    // The output folder before any network run, so that none is lost to it.
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let (forward, reverse) = match (&args.model, &args.pred) {
        (Some(model), _) => {
            let [img1, img2] = args.images.as_slice() else { anyhow::bail!("--model needs two images") };
            let engine = super::load_engine_with(model, args.backend, &args.cpu.options())?;
            let opts = RunOptions::default();
            let fwd = engine.run_pair(img1, img2, &opts)?;
            let rev = engine.run_pair(img2, img1, &opts)?;
            (fwd, Some(rev))
        }
        (None, Some(pred)) => {
            let fwd = Prediction::load(pred)?;
            let rev = args.pred_reverse.as_deref().map(Prediction::load).transpose()?;
            (fwd, rev)
        }
        (None, None) => anyhow::bail!("give --model CKPT IMG1 IMG2 or --pred FILE"),
    };
    let analysis = analyze(&forward, reverse.as_ref(), &params)?;
    write_outputs(&args.out, &analysis)?;
    let g = &analysis.geometry;
    eprintln!(
        "focal1 {:.2} px{}, {} PnP inliers of {}, {} dynamic and {} unmatched pixels in view 2 → {}",
        g.focal1,
        g.focal2.map(|f| format!(", focal2 {f:.2} px")).unwrap_or_default(),
        g.pnp_inliers,
        g.pnp_points,
        analysis.masks.dyn2.count(),
        g.unmatched2.count(),
        args.out.display()
    );
    Ok(())
}

fn prob_png(path: &Path, p: &ScalarMap) -> anyhow::Result<()> {
    let grey: Vec<u8> = p.data.iter().map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8).collect();
    image::save_buffer(path, &grey, p.width as u32, p.height as u32, image::ExtendedColorType::L8)
        .with_context(|| format!("writing {}", path.display()))
}

/// The files of the `analyze` contract for one analysis.
pub fn write_outputs(dir: &Path, a: &Analysis) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let g = &a.geometry;
    let m = &a.masks;
    let mut json = serde_json::json!({
        "focal1": g.focal1,
        "T_21": matrix_rows(&g.t_21),
        "pnp_inliers": g.pnp_inliers,
        "pnp_points": g.pnp_points,
        "pnp_ok": g.pnp_ok,
        "tau": m.tau,
        "t": m.t,
        "tau_applied_2": m.tau2,
        "t_applied": m.t_applied,
        "size1": [g.size1.0, g.size1.1],
        "size2": [g.size2.0, g.size2.1],
        "dynamic_pixels_2": m.dyn2.count(),
        "unmatched_pixels_2": g.unmatched2.count(),
    });
    if let Some(f2) = g.focal2 {
        json["focal2"] = f2.into();
        json["tau_applied_1"] = m.tau1.into();
    }
    if let Some(s) = g.reverse_scale {
        json["reverse_scale"] = s.into();
    }
    write_flo(&dir.join("flow_21.flo"), &g.flow_21)?;
    write_rgb_png(&dir.join("flow_21.png"), g.size2.0, g.size2.1, &flow_to_rgb(&g.flow_21, None))?;
    write_mask_png(&dir.join("dynamic_mask_2.png"), &m.dyn2)?;
    write_mask_png(&dir.join("unmatched_mask_2.png"), &g.unmatched2)?;
    if let Some(u) = &g.unmatched1 {
        write_mask_png(&dir.join("unmatched_mask_1.png"), u)?;
        json["unmatched_pixels_1"] = u.count().into();
    }
    if let Some(f) = &g.flow_12 {
        write_flo(&dir.join("flow_12.flo"), f)?;
        write_rgb_png(&dir.join("flow_12.png"), g.size1.0, g.size1.1, &flow_to_rgb(f, None))?;
    }
    if let Some(d) = &m.dyn1 {
        write_mask_png(&dir.join("dynamic_mask_1.png"), d)?;
        json["dynamic_pixels_1"] = d.count().into();
    }
    for (name, key, mask) in
        [("occlusion_mask_1.png", "occluded_pixels_1", &m.occ1), ("occlusion_mask_2.png", "occluded_pixels_2", &m.occ2)]
    {
        if let Some(o) = mask {
            write_mask_png(&dir.join(name), o)?;
            json[key] = o.count().into();
        }
    }
    if let Some(p) = &g.dyn_prob1 {
        prob_png(&dir.join("dyn_prob_1.png"), p)?;
    }
    if let Some(p) = &g.dyn_prob2 {
        prob_png(&dir.join("dyn_prob_2.png"), p)?;
    }
    let path = dir.join("analysis.json");
    std::fs::write(&path, serde_json::to_string_pretty(&json)? + "\n").with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}
