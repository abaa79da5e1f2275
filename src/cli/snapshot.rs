//! `d2viz snapshot`'s command line: what to render and how. The run itself is the app's
//! (`app::snapshot`, the same views and state as the window), which the binary hands this to.

use std::path::PathBuf;

use crate::engine::BackendChoice;
use crate::render::points::ColorMode;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Checkpoint (.pth, hub folder, model.safetensors or a hub model id).
    #[arg(long, required_unless_present_any = ["pred", "gt", "scene"], conflicts_with_all = ["pred", "scene"])]
    pub model: Option<String>,
    /// The two images (not with --pairs).
    pub images: Vec<PathBuf>,
    /// Output folder: DIR/<view>.png per view.
    #[arg(long)]
    pub out: PathBuf,
    /// all, or a comma-separated list of 3d, pair, attention, maps, correspondences, dynamic, flow;
    /// or `app`: the whole window as the app draws it (app.png and layout.json), opened on what
    /// the app would open (IMG1 IMG2, IMG…, a folder of frames, --pred, --gt or --scene).
    #[arg(long, default_value = "all")]
    pub view: String,
    /// Query pixel X,Y at the network's input resolution.
    #[arg(long, value_parser = parse_pair::<usize>)]
    pub query: Option<(usize, usize)>,
    /// Which image the query pixel is in.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u8).range(1..=2))]
    pub query_view: u8,
    /// Decoder layer, counting from 1, or `mean`.
    #[arg(long, default_value = "mean")]
    pub layer: String,
    /// Attention head, counting from 1, or `mean`.
    #[arg(long, default_value = "mean")]
    pub head: String,
    /// YAW,PITCH,DIST: degrees about the cloud's centre, distance in cloud radii.
    #[arg(long, value_parser = parse_camera, allow_hyphen_values = true)]
    pub camera: Option<(f32, f32, f32)>,
    /// Canvas size of each view, WxH.
    #[arg(long, default_value = "1280x800", value_parser = parse_size)]
    pub render_size: (u32, u32),
    /// Network input size (512 or 224); default: the checkpoint's training size.
    #[arg(long, value_parser = super::parse_network_size)]
    pub size: Option<usize>,
    #[arg(long, value_enum, default_value_t = BackendChoice::Auto)]
    pub backend: BackendChoice,
    /// A file with one `IMG1 IMG2` per line: writes DIR/<line>_<stem1>_<stem2>/ per pair
    /// (relative paths are relative to the current folder; empty lines and `#` lines are skipped).
    #[arg(long)]
    pub pairs: Option<PathBuf>,
    /// With --pairs: only pairs K, K+N, K+2N, … of the list (K from 0), for N independent workers.
    #[arg(long, value_name = "K/N", requires = "pairs")]
    pub shard: Option<crate::scene::shard::Shard>,
    /// A `d2viz infer --out` prediction to show instead of running a checkpoint.
    #[arg(long, conflicts_with = "pairs")]
    pub pred: Option<PathBuf>,
    /// The same pair's `infer` output with the images swapped (both orders for the analysis).
    #[arg(long, requires = "pred")]
    pub pred_reverse: Option<PathBuf>,
    /// A `d2viz-gt` ground truth to show beside the derived masks, pose and flow (resized to the
    /// network's pixels as `eval` does). Alone, without --model or --pred, the pair's SDAP
    /// target pointmaps are the predictions of both orders and its folder's image1/image2 the images.
    #[arg(long, conflicts_with = "pairs")]
    pub gt: Option<PathBuf>,
    /// τ, t and the PnP confidence of the dynamic analysis (the confidence also thresholds the
    /// drawn points, as the app's one slider does).
    #[command(flatten)]
    pub analysis: super::args::AnalysisArgs,
    #[command(flatten)]
    pub cpu: super::args::CpuArgs,
    /// Analyse one order only: no reverse run, so no view-1 masks, occlusion or focal2.
    #[arg(long)]
    pub single_order: bool,
    /// Point colours in 3D: rgb, view, confidence, depth or dynamic.
    #[arg(long, default_value = "rgb", value_parser = parse_color)]
    pub color: ColorMode,
    /// Model B: a second checkpoint, run on A's preprocessed images (compare mode; with --pairs, on every pair).
    #[arg(long, conflicts_with = "pred_b")]
    pub model_b: Option<String>,
    /// Model B's `infer` output for the same pair at A's input pixels (compare mode).
    #[arg(long, conflicts_with = "pairs")]
    pub pred_b: Option<PathBuf>,
    /// Model B = A's checkpoint with the key tokens a box overlaps left out of the decoder's
    /// cross-attention (the app's intervention): `V:X0,Y0,X1,Y1`, on image V (1 or 2), corners in
    /// its pixels at the network's resolution.
    #[arg(long, value_parser = parse_mask_box, requires = "model", conflicts_with_all = ["model_b", "pred_b", "pairs"])]
    pub mask_box: Option<(usize, [f32; 4])>,
    /// A `d2viz reconstruct --out` folder (or its scene.safetensors): render the sequence views
    /// (--view all or some of 3d, timeline, depth, dynamic, pairs).
    #[arg(long, conflicts_with_all = ["pred", "gt", "pairs", "model_b", "pred_b"])]
    pub scene: Option<PathBuf>,
    /// With --scene: the frame to render, counting from 0.
    #[arg(long, requires = "scene", conflicts_with = "frames")]
    pub frame: Option<usize>,
    /// With --scene: `all` renders every frame, `<view>_<k>.png` for k from 0.
    #[arg(long, requires = "scene", value_parser = ["all"])]
    pub frames: Option<String>,
    /// With --scene: what the 4D view shows: 4d (static points and this frame's dynamic ones), all, or current.
    #[arg(long, requires = "scene", default_value = "4d", value_parser = ["4d", "all", "current"])]
    pub show: String,
    /// With --scene: the confidence threshold as a percentile of all pixels (0-100), instead of the raw 3.
    #[arg(long, requires = "scene", value_parser = parse_percentile)]
    pub conf_percentile: Option<f32>,
    /// Size of figure.png, WxH (default: --render-size).
    #[arg(long, value_parser = parse_size)]
    pub figure_size: Option<(u32, u32)>,
}

fn parse_color(s: &str) -> Result<ColorMode, String> {
    Ok(match s {
        "rgb" => ColorMode::Rgb,
        "view" => ColorMode::View,
        "confidence" => ColorMode::Confidence,
        "depth" => ColorMode::Depth,
        "dynamic" => ColorMode::Mask,
        _ => return Err(format!("`{s}`: expected rgb, view, confidence, depth or dynamic")),
    })
}

fn parse_mask_box(s: &str) -> Result<(usize, [f32; 4]), String> {
    let (v, rest) = s.split_once(':').ok_or_else(|| format!("`{s}`: expected V:X0,Y0,X1,Y1"))?;
    let view = match v.trim() {
        "1" => 0,
        "2" => 1,
        _ => return Err(format!("`{v}`: the image is 1 or 2")),
    };
    let c: Vec<f32> = rest.split(',').map(|t| t.trim().parse::<f32>().ok().filter(|x| x.is_finite()).ok_or_else(|| format!("`{t}` is not a finite number"))).collect::<Result<_, _>>()?;
    let [x0, y0, x1, y1] = c[..] else { return Err(format!("`{rest}`: expected four corners X0,Y0,X1,Y1")) };
    Ok((view, [x0, y0, x1, y1]))
}

fn parse_percentile(s: &str) -> Result<f32, String> {
    s.parse::<f32>().ok().filter(|p| (0.0..=100.0).contains(p)).ok_or_else(|| format!("`{s}`: a percentile from 0 to 100"))
}

fn parse_pair<T: std::str::FromStr>(s: &str) -> Result<(T, T), String> {
    let (a, b) = s.split_once(',').ok_or_else(|| format!("`{s}`: expected X,Y"))?;
    Ok((a.trim().parse().map_err(|_| format!("`{a}` is not a valid number"))?, b.trim().parse().map_err(|_| format!("`{b}` is not a valid number"))?))
}

fn parse_camera(s: &str) -> Result<(f32, f32, f32), String> {
    let v: Vec<&str> = s.split(',').collect();
    let [y, p, d] = v[..] else { return Err(format!("`{s}`: expected YAW,PITCH,DIST")) };
    let num = |t: &str| t.trim().parse::<f32>().ok().filter(|x| x.is_finite()).ok_or_else(|| format!("`{t}` is not a finite number"));
    let dist = num(d)?;
    if dist <= 0.0 {
        return Err(format!("distance `{d}` must be positive"));
    }
    Ok((num(y)?, num(p)?, dist))
}

fn parse_size(s: &str) -> Result<(u32, u32), String> {
    let (w, h) = s.split_once(['x', 'X']).ok_or_else(|| format!("`{s}`: expected WxH"))?;
    let p = |t: &str| t.trim().parse::<u32>().ok().filter(|v| (16..=8192).contains(v)).ok_or_else(|| format!("`{t}`: a size from 16 to 8192"));
    Ok((p(w)?, p(h)?))
}

