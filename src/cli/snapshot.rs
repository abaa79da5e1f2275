//! `d2viz snapshot`: run the network on a pair (or a list of pairs) and write the app's views
//! as PNGs, headless (no window, no display; the same view code as the app).

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};

use crate::app::query::{HeadSel, LayerSel, num_heads, num_layers};
use crate::app::scene::{RunInfo, Scene};
use crate::app::state::{AppState, Settings, ViewKind};
use crate::engine::{BackendChoice, Engine, RunOptions};
use crate::render::camera::OrbitCamera;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Checkpoint (.pth, hub folder, model.safetensors or a hub model id).
    #[arg(long)]
    pub model: String,
    /// The two images (not with --pairs).
    pub images: Vec<PathBuf>,
    /// Output folder: DIR/<view>.png per view.
    #[arg(long)]
    pub out: PathBuf,
    /// all, 3d, pair, attention, maps or correspondences.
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
    #[arg(long)]
    pub size: Option<usize>,
    #[arg(long, value_enum, default_value_t = BackendChoice::Auto)]
    pub backend: BackendChoice,
    /// A file with one `IMG1 IMG2` per line: writes DIR/<line>_<stem1>_<stem2>/ per pair
    /// (relative paths are relative to the current folder; empty lines and `#` lines are skipped).
    #[arg(long)]
    pub pairs: Option<PathBuf>,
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

/// The views `--view` names.
pub fn parse_views(s: &str) -> anyhow::Result<Vec<ViewKind>> {
    if s == "all" {
        return Ok(ViewKind::ALL.to_vec());
    }
    s.split(',')
        .map(|v| ViewKind::from_name(v.trim()).with_context(|| format!("--view `{v}`: expected all, 3d, pair, attention, maps or correspondences")))
        .collect()
}

fn parse_sel(s: &str, what: &str, n: usize) -> anyhow::Result<Option<usize>> {
    if s == "mean" {
        return Ok(None);
    }
    let v: usize = s.parse().with_context(|| format!("--{what} `{s}`: expected a number from 1 or `mean`"))?;
    if v == 0 || v > n {
        bail!("--{what} {v}: this checkpoint has {n} {what}s (counting from 1)");
    }
    Ok(Some(v - 1))
}

/// The snapshot options that apply to one scene.
pub struct SceneOptions {
    pub views: Vec<ViewKind>,
    pub query: Option<(usize, usize, usize)>,
    pub layer: String,
    pub head: String,
    pub camera: Option<(f32, f32, f32)>,
    pub render_size: [u32; 2],
}

/// Render the views of one scene into `out`; returns the files written.
pub fn snapshot_scene(scene: Scene, opts: &SceneOptions, out: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let (layers, heads) = (num_layers(&scene.pred), num_heads(&scene.pred));
    let mut settings = Settings::default();
    if layers > 0 {
        settings.layer = parse_sel(&opts.layer, "layer", layers)?.map_or(LayerSel::Mean, LayerSel::Layer);
        settings.head = parse_sel(&opts.head, "head", heads)?.map_or(HeadSel::Mean, HeadSel::Head);
    }
    if let Some((v, x, y)) = opts.query {
        let (w, h) = scene.sizes[v];
        if x >= w || y >= h {
            bail!("--query {x},{y} is outside image {} ({w}x{h} at the network's resolution)", v + 1);
        }
    }
    let bounds = scene.bounds;
    let mut state = AppState::with_scene(scene, settings);
    if let Some((yaw, pitch, dist)) = opts.camera {
        state.camera = OrbitCamera::looking_at(bounds, yaw, pitch, dist);
    }
    if let Some((v, x, y)) = opts.query {
        state.pin(v, x, y);
    }
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let imgs = crate::app::headless::render_views(state, &opts.views, opts.render_size)?;
    imgs.into_iter()
        .map(|(v, img)| {
            let p = out.join(format!("{}.png", v.name()));
            img.save(&p).with_context(|| format!("writing {}", p.display()))?;
            Ok(p)
        })
        .collect()
}

fn read_pairs(list: &Path) -> anyhow::Result<Vec<(usize, PathBuf, PathBuf)>> {
    let text = std::fs::read_to_string(list).with_context(|| format!("reading {}", list.display()))?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let t = line.trim();
        if t.is_empty() || t.starts_with('#') {
            continue;
        }
        let parts: Vec<&str> = t.split_whitespace().collect();
        let [a, b] = parts[..] else { bail!("{}:{}: expected `IMG1 IMG2`, got `{t}`", list.display(), i + 1) };
        out.push((i + 1, PathBuf::from(a), PathBuf::from(b)));
    }
    if out.is_empty() {
        bail!("{}: no pairs", list.display());
    }
    Ok(out)
}

fn stem(p: &Path) -> String {
    p.file_stem().map_or_else(|| "image".into(), |s| s.to_string_lossy().into_owned())
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let views = parse_views(&args.view)?;
    let pairs: Vec<(Option<usize>, PathBuf, PathBuf)> = match &args.pairs {
        Some(list) => {
            if !args.images.is_empty() {
                bail!("give either IMG1 IMG2 or --pairs, not both");
            }
            read_pairs(list)?.into_iter().map(|(l, a, b)| (Some(l), a, b)).collect()
        }
        None => match &args.images[..] {
            [a, b] => vec![(None, a.clone(), b.clone())],
            other => bail!("expected two images (or --pairs LIST), got {}", other.len()),
        },
    };
    let engine = Engine::load(&args.model, args.backend)?;
    let opts = SceneOptions {
        views,
        query: args.query.map(|(x, y)| (args.query_view as usize - 1, x, y)),
        layer: args.layer.clone(),
        head: args.head.clone(),
        camera: args.camera,
        render_size: [args.render_size.0, args.render_size.1],
    };
    let bar = (pairs.len() > 1 || args.pairs.is_some()).then(|| {
        let b = indicatif::ProgressBar::new(pairs.len() as u64);
        b.set_style(indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} {msg}").unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()));
        b
    });
    for (line, a, b) in &pairs {
        if let Some(bar) = &bar {
            bar.set_message(format!("{} {}", a.display(), b.display()));
        }
        let run = RunOptions { size: args.size, keep_attention: true, progress: None, cancel: None };
        let pred = engine.run_pair(a, b, &run).with_context(|| format!("running {} + {}", a.display(), b.display()))?;
        let info = RunInfo {
            source: args.model.clone(),
            family: Some(engine.config().family()),
            backend: Some(engine.description()),
            images: [a.display().to_string(), b.display().to_string()],
            ..RunInfo::default()
        };
        let scene = Scene::new(pred, info, engine.config().patch_size)?;
        let out = match line {
            Some(l) => args.out.join(format!("{l}_{}_{}", stem(a), stem(b))),
            None => args.out.clone(),
        };
        snapshot_scene(scene, &opts, &out)?;
        if let Some(bar) = &bar {
            bar.inc(1);
        }
    }
    if let Some(bar) = bar {
        bar.finish_with_message("done");
    }
    Ok(())
}
