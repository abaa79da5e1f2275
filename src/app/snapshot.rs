//! `d2viz snapshot`'s run ([`crate::cli::snapshot::Args`] parses it): run the network on a pair
//! (or a list of pairs) and write the app's views as PNGs, headless (no window, no display; the
//! same view code and state as the app).
//!
//! The views that show the dynamic analysis (`3d` with its camera frusta, `dynamic`, `flow`)
//! get it computed first, with the reverse run (images swapped) unless `--single-order`; the
//! other views never wait for it. Instead of a checkpoint, `--pred` shows an `infer` output
//! (`--pred-reverse` its swapped run), and `--gt` alone a synthetic pair's SDAP targets.
//!
//! Sequences: `--scene DIR` renders a `d2viz reconstruct --out` folder's views (`--view` 3d =
//! the 4D scene, timeline, depth = the frame's depth/confidence/mask, dynamic = every frame's
//! dynamic mask, pairs = the pair picker) at `--frame K` (from 0) or, with `--frames all`, at
//! every frame as `<view>_<k>.png`.
//!
//! Compare mode: with `--model-b CKPT` (run on A's preprocessed images, see [`crate::compare`])
//! or `--pred-b FILE` (an `infer` output at A's input pixels), every view is written for A over
//! B as `compare_<view>.png`, the differences view as `compare.png` with `compare.json` (the
//! similarity B → A, the depth scale, the size of every difference map, the query's matches and
//! their distance, the metrics when `--gt` is given), and the figure as `figure.png`
//! (`--figure-size`).
//!
//! `--view all` leaves out the views that cannot show anything for the scene and says which and
//! why on stderr; without `--query` the attention views get the centre of image 1. `--view app`
//! draws the whole window instead (see [`run_app`]): `app.png` and `layout.json`.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};

use super::state::{AppState, Settings};
use super::view::ViewKind;
use crate::cli::snapshot::Args;
use crate::dynamic::analysis::AnalyzeParams;
use crate::dynamic::formats::{GtFile, read_gt};
use crate::dynamic::pair_analysis::{DynamicResult, ground_truth_predictions};
use crate::engine::{Engine, RunOptions};
use crate::pair::query::{HeadSel, LayerSel, num_heads, num_layers};
use crate::pair::{PairModel, RunInfo, patch_size_of};
use crate::prediction::Prediction;
use crate::render::camera::OrbitCamera;
use crate::render::points::ColorMode;

/// The views `--view` names.
pub fn parse_views(s: &str) -> anyhow::Result<Vec<ViewKind>> {
    if s == "all" {
        return Ok(super::views::pair_views());
    }
    s.split(',')
        .map(|v| {
            super::views::from_name(v.trim()).filter(|v| !v.sequence).with_context(|| {
                let names: Vec<&str> = super::views::pair_views().iter().map(|v| v.name()).collect();
                format!("--view `{v}`: expected all, some of {}, or app alone (the whole window)", names.join(", "))
            })
        })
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

/// The views that show the query's attention (without `--query` they get the centre of image 1).
const QUERY_VIEWS: [&str; 2] = ["attention", "figure"];

/// Why `--view all` leaves `view` out for what `state` holds (instead of a placeholder picture).
fn skip_reason(state: &AppState, view: ViewKind) -> Option<String> {
    let scene = state.doc.scene()?;
    let attention = num_layers(&scene.pred) > 0;
    match view.name() {
        "attention" | "figure" if !attention => Some("this result has no cross-attention".into()),
        "attn-stats" | "received" | "attn-flow" if !attention => Some("this result has no cross-attention".into()),
        "attn-stats" if state.compare_gt().is_none() => Some("the attention diagnostics need the pair's ground-truth flow (--gt FILE of a synthetic pair)".into()),
        _ if view.uses_analysis() && view.name() != "3d" && state.doc.dynamic().is_none() => Some("no dynamic analysis (see the warning above)".into()),
        _ => None,
    }
}

/// The snapshot options that apply to one scene.
pub struct SceneOptions {
    pub views: Vec<ViewKind>,
    /// `--view all`: views that cannot show anything for this scene are skipped with a note.
    pub all_views: bool,
    pub query: Option<(usize, usize, usize)>,
    pub layer: String,
    pub head: String,
    pub camera: Option<(f32, f32, f32)>,
    pub render_size: [u32; 2],
    /// τ, t and the confidence threshold (PnP's and the drawn points').
    pub analysis: AnalyzeParams,
    pub color: ColorMode,
    /// Size of figure.png when it differs from `render_size`.
    pub figure_size: Option<[u32; 2]>,
    /// `--threads`: the views' derived work (correspondences, attention maps and statistics)
    /// runs on a pool of this many (None: every core).
    pub threads: Option<usize>,
}

impl SceneOptions {
    /// Whether a view asked for shows the dynamic analysis.
    pub fn needs_analysis(&self) -> bool {
        self.views.iter().any(|v| v.uses_analysis())
    }
}

/// The analysis of a scene, or a warning on stderr and none (the views then say it is missing).
pub fn analysis_or_warn(scene: &PairModel, reverse: Option<&Prediction>, gt: Option<(&Path, &GtFile)>, params: &AnalyzeParams) -> Option<DynamicResult> {
    match DynamicResult::compute(scene, reverse, gt, params) {
        Ok(r) => {
            for n in &r.notes {
                eprintln!("warning: {n}");
            }
            Some(r)
        }
        Err(e) => {
            eprintln!("warning: dynamic analysis of {}: {e}", scene.info.source);
            None
        }
    }
}

/// Model B's result beside a scene, with B's analysis when it was asked for.
pub type SideResult = (std::sync::Arc<crate::compare::model_b::ModelB>, Option<DynamicResult>);

/// Render the views of one scene (and its analysis, and model B's) into `out`; returns the files written.
pub fn snapshot_scene(scene: PairModel, dynamic: Option<DynamicResult>, b: Option<SideResult>, opts: &SceneOptions, out: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let (layers, heads) = (num_layers(&scene.pred), num_heads(&scene.pred));
    let a = &opts.analysis;
    let mut settings = Settings { tau: a.tau, occlusion_t: a.t, conf_threshold: a.conf_threshold, color_mode: opts.color, ..Settings::default() };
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
    let (model_b, dynamic_b) = b.map_or((None, None), |(b, d)| (Some(Ok(b)), d));
    let mut state = AppState::with_compared(scene, model_b, settings);
    state.lane = super::lane::DerivedLane::with_threads(opts.threads);
    if let Some(d) = dynamic {
        state.set_dynamic(std::sync::Arc::new(d));
    } else if opts.needs_analysis() {
        state.doc.set_dynamic_note(Some("The dynamic analysis failed (see the warning on stderr).".into()));
    }
    if let Some((yaw, pitch, dist)) = opts.camera {
        state.camera = OrbitCamera::looking_at(bounds, yaw, pitch, dist);
    }
    if let Some(d) = dynamic_b {
        state.set_b_dynamic(std::sync::Arc::new(d));
    }
    let mut views = opts.views.clone();
    if opts.all_views {
        views.retain(|&v| match skip_reason(&state, v) {
            Some(why) => {
                eprintln!("skipped {}.png: {why}", v.name());
                false
            }
            None => true,
        });
    }
    match opts.query {
        Some((v, x, y)) => state.pin(v, x, y),
        // The views of a query's attention get the centre of image 1, and say so.
        None if views.iter().any(|v| QUERY_VIEWS.contains(&v.name())) => {
            let (w, h) = state.doc.scene().map_or((0, 0), |s| s.sizes[0]);
            eprintln!("note: no --query: the query is the centre of image 1 ({}, {})", w / 2, h / 2);
            state.pin(0, w / 2, h / 2);
        }
        None => {}
    }
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let mut written = Vec::new();
    if state.model_b().is_some() {
        state.refresh_compare_blocking(&views);
        let p = out.join("compare.json");
        let json = super::state::compare::summary_json(&mut state).context("model B: no comparison")?;
        std::fs::write(&p, serde_json::to_string_pretty(&json)?).with_context(|| format!("writing {}", p.display()))?;
        written.push(p);
    }
    let figure = super::view_figure::VIEW;
    let (views, figure_alone): (Vec<ViewKind>, Option<[u32; 2]>) = match opts.figure_size.filter(|s| *s != opts.render_size) {
        Some(size) if views.contains(&figure) => (views.iter().copied().filter(|&v| v != figure).collect(), Some(size)),
        _ => (views, None),
    };
    let figure_state = figure_alone.map(|_| super::export_menu::views_copy(&state));
    let file_name = |v: ViewKind, compared: bool| if compared { format!("compare_{}.png", v.name()) } else { format!("{}.png", v.name()) };
    let compared: Vec<bool> = views.iter().map(|&v| super::compare_mode::wraps(&state, v)).collect();
    let mut imgs: Vec<(String, image::RgbaImage)> = super::headless::render_views(state, &views, opts.render_size)?
        .into_iter()
        .zip(compared)
        .map(|((v, img), c)| (file_name(v, c), img))
        .collect();
    if let (Some(st), Some(size)) = (figure_state, figure_alone) {
        imgs.extend(super::headless::render_views(st, &[figure], size)?.into_iter().map(|(v, img)| (file_name(v, false), img)));
    }
    for (name, img) in imgs {
        let p = out.join(name);
        img.save(&p).with_context(|| format!("writing {}", p.display()))?;
        written.push(p);
    }
    Ok(written)
}

/// Model B of compare mode: a checkpoint run on A's inputs, a saved prediction, or A's own
/// checkpoint with a box's key tokens masked (`--mask-box`: the image, the corners).
enum SideB {
    Model(Box<Engine>, String),
    Pred(PathBuf),
    Masked(Box<Engine>, String, usize, [f32; 4]),
}

impl SideB {
    fn from_args(args: &Args) -> anyhow::Result<Option<Self>> {
        Ok(match (&args.model_b, &args.pred_b) {
            (Some(m), _) => Some(SideB::Model(Box::new(crate::cli::load_engine_with(m, args.backend, &args.cpu.options())?), m.clone())),
            (None, Some(p)) => Some(SideB::Pred(p.clone())),
            (None, None) => match (args.mask_box, &args.model) {
                (Some((view, corners)), Some(m)) => Some(SideB::Masked(Box::new(crate::cli::load_engine_with(m, args.backend, &args.cpu.options())?), m.clone(), view, corners)),
                _ => None,
            },
        })
    }

    /// B's result beside `scene`, and B's analysis with `analysis`'s parameters when asked for
    /// (both orders with `both`, for a checkpoint).
    fn attach(&self, scene: &PairModel, analysis: Option<&AnalyzeParams>, both: bool, gt: Option<(&Path, &GtFile)>) -> anyhow::Result<SideResult> {
        let a = &scene.pred;
        let (b, rev) = match self {
            SideB::Model(engine, name) => {
                let patch = engine.config().patch_size;
                crate::compare::align::check_runs_on(a, patch)?;
                let run = RunOptions { size: None, keep_attention: true, progress: None, cancel: None };
                let pred = engine.run_inputs(a.view1.clone(), a.view2.clone(), &run).context("running model B on model A's inputs")?;
                let rev = if both {
                    let run = RunOptions { keep_attention: false, ..run };
                    Some(engine.run_inputs(a.view2.clone(), a.view1.clone(), &run).context("running model B on model A's inputs swapped")?)
                } else {
                    None
                };
                let info = RunInfo { source: name.clone(), family: Some(engine.config().family()), backend: Some(engine.description()), images: scene.info.images.clone(), ..RunInfo::default() };
                (PairModel::new(pred, info, patch)?, rev)
            }
            SideB::Masked(engine, name, view, [x0, y0, x1, y1]) => {
                use crate::compare::intervention::{describe, swapped, tokens_in_box};
                let patch = engine.config().patch_size;
                let (w, h) = scene.sizes[*view];
                let mut mask = crate::model::cross_attention::KeyMask::default();
                mask.masked[*view] = tokens_in_box(w, h, patch, [*x0, *y0], [*x1, *y1]);
                let run = RunOptions { size: None, keep_attention: false, progress: None, cancel: None };
                let pred = engine.run_inputs_masked(a.view1.clone(), a.view2.clone(), &run, &mask).context("running the masked model B on model A's inputs")?;
                let rev = if both { Some(engine.run_inputs_masked(a.view2.clone(), a.view1.clone(), &run, &swapped(&mask)).context("running the masked model B on model A's inputs swapped")?) } else { None };
                let info = RunInfo { source: format!("{name} · masked: box, {}", describe(&mask)), family: Some(engine.config().family()), backend: Some(engine.description()), images: scene.info.images.clone(), ..RunInfo::default() };
                (PairModel::new(pred, info, patch)?, rev)
            }
            SideB::Pred(path) => {
                let pred = Prediction::load(path).with_context(|| format!("reading {}", path.display()))?;
                let patch = patch_size_of(&pred);
                (PairModel::new(pred, RunInfo { source: path.display().to_string(), ..RunInfo::default() }, patch)?, None)
            }
        };
        let dynamic = analysis.and_then(|p| analysis_or_warn(&b, rev.as_ref(), gt, p));
        let b = crate::compare::model_b::ModelB::new(a, b).context("model B")?;
        if let Err(e) = &b.fit {
            eprintln!("warning: model B: {e}");
        }
        Ok((std::sync::Arc::new(b), dynamic))
    }
}

/// Every image of `pairs` preprocesses at `size`, and the query pixel `(view, x, y)` lies inside
/// its image at the network's resolution in each pair.
fn check_pairs(pairs: &[(Option<usize>, PathBuf, PathBuf)], size: usize, query: Option<(usize, usize, usize)>) -> anyhow::Result<()> {
    for (line, a, b) in pairs {
        let at = line.map_or_else(String::new, |l| format!(" (--pairs line {l})"));
        let load = |p: &Path| -> anyhow::Result<(usize, usize)> {
            let v = crate::preprocess::load_image(p, size).map_err(anyhow::Error::from);
            let v = match line {
                Some(l) => v.with_context(|| format!("--pairs line {l}"))?,
                None => v?,
            };
            Ok((v.width, v.height))
        };
        let sizes = [load(a)?, load(b)?];
        if let Some((v, x, y)) = query {
            let (w, h) = sizes[v];
            if x >= w || y >= h {
                bail!("--query {x},{y} is outside image {}{at} ({w}x{h} at the network's resolution)", v + 1);
            }
        }
    }
    Ok(())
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

fn load_gt(path: &Path) -> anyhow::Result<GtFile> {
    read_gt(path).with_context(|| format!("reading the ground truth {}", path.display()))
}

/// The sequence views `--view` names with `--scene` (CLI name, view).
pub fn parse_scene_views(s: &str) -> anyhow::Result<Vec<(&'static str, ViewKind)>> {
    const NAMES: [(&str, &str); 6] = [("3d", "4d"), ("timeline", "timeline"), ("depth", "frame"), ("dynamic", "masks"), ("pairs", "pairs"), ("attn-masks", "attn-masks")];
    let view = |name: &str| super::views::from_name(name).expect("a view of the table");
    if s == "all" {
        return Ok(NAMES[..4].iter().map(|&(c, v)| (c, view(v))).collect());
    }
    s.split(',')
        .map(|v| {
            let v = v.trim();
            NAMES.iter().find(|(c, _)| *c == v).map(|&(c, name)| (c, view(name))).with_context(|| format!("--view `{v}` with --scene: expected all or some of 3d, timeline, depth, dynamic, pairs, attn-masks"))
        })
        .collect()
}

/// `--scene DIR`: the sequence views of a `reconstruct` output, at one frame or all.
fn run_scene(args: &Args, dir: &Path) -> anyhow::Result<()> {
    use super::document::{Document, FrameShow, SequenceDoc};
    if !args.images.is_empty() {
        bail!("--scene gives the frames: no IMG1 IMG2 with it");
    }
    let views = parse_scene_views(&args.view)?;
    let data = std::sync::Arc::new(crate::scene::sequence_data::SequenceData::open_dir(dir)?);
    let n = data.num_frames();
    let frames: Vec<usize> = match (args.frames.is_some(), args.frame) {
        (true, _) => (0..n).collect(),
        (false, Some(k)) if k >= n => bail!("--frame {k}: {} has {n} frames (counting from 0)", dir.display()),
        (false, Some(k)) => vec![k],
        (false, None) => vec![0],
    };
    let show = match args.show.as_str() {
        "all" => FrameShow::All,
        "current" => FrameShow::Current,
        _ => FrameShow::FourD,
    };
    let state = || {
        let mut doc = SequenceDoc::new(data.clone());
        doc.show = show;
        doc.conf_percentile = args.conf_percentile;
        if let Some((yaw, pitch, dist)) = args.camera {
            doc.camera = OrbitCamera::looking_at(data.bounds, yaw, pitch, dist);
        }
        AppState { doc: Document::Sequence(Box::new(doc)), settings: Settings { color_mode: args.color, ..Settings::default() }, ..AppState::default() }
    };
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let size = [args.render_size.0, args.render_size.1];
    for (name, view) in views {
        for (f, img) in super::headless::render_frames(state(), view, &frames, size)? {
            let file = if args.frames.is_some() { format!("{name}_{f:04}.png") } else { format!("{name}.png") };
            let p = args.out.join(file);
            img.save(&p).with_context(|| format!("writing {}", p.display()))?;
        }
    }
    Ok(())
}

/// `--view app`: open the inputs as `d2viz` would (the checkpoint through the app's controller, on
/// `--backend`), wait until everything has arrived (the run, the analysis, the selected pair),
/// and write the whole window as `app.png` with its `layout.json` (window, side panel and tiles
/// in window pixels).
fn run_app(args: &Args) -> anyhow::Result<()> {
    use super::session::{Persisted, Session};
    use super::shell::D2vizApp;
    if args.pairs.is_some() || args.pred_reverse.is_some() || args.pred_b.is_some() || args.frames.is_some() {
        bail!("--view app draws one window: no --pairs, --pred-reverse, --pred-b or --frames with it");
    }
    let persisted = Persisted { backend: super::controller::backend_name(args.backend).into(), size: args.size, ..Persisted::default() };
    let mut session = Session::with_cpu(&persisted, None, args.cpu.options(), || {});
    session.model_b = args.model_b.clone();
    let a = args.analysis.params();
    let settings = Settings { tau: a.tau, occlusion_t: a.t, conf_threshold: a.conf_threshold, color_mode: args.color, both_orders: !args.single_order, ..Settings::default() };
    let state = AppState { settings, lane: session.ctl.lane().clone(), ..AppState::default() };
    if args.scene.is_some() && !args.images.is_empty() {
        bail!("--scene gives the frames: no IMG1 IMG2 with it");
    }
    match (&args.scene, &args.model, &args.pred, &args.gt) {
        (Some(dir), ..) => session.open_files(vec![dir.clone()]),
        (None, Some(model), _, _) => {
            session.model = Some(model.clone());
            match &args.images[..] {
                [] => bail!("--view app with --model: give IMG1 IMG2, several images or a folder of frames"),
                [a, b] => session.set_images(a.clone(), b.clone()),
                // A folder (of frames, or a reconstruct output) is sorted by what it holds.
                [dir] => session.open_files(vec![dir.clone()]),
                many => session.set_frames(many.to_vec()),
            }
        }
        (None, None, Some(pred), _) => session.open_files(vec![pred.clone()]),
        (None, None, None, Some(gt)) => session.open_ground_truth(gt.clone()),
        (None, None, None, None) => bail!("give --model CKPT IMG1 IMG2 (or frames), --pred FILE, --gt FILE or --scene DIR"),
    }
    if args.gt.is_some() && (args.model.is_some() || args.pred.is_some()) {
        eprintln!("note: --view app opens --gt alone (the app opens one result at a time); it is not shown beside the run");
    }
    let size = [args.render_size.0, args.render_size.1];
    let query = args.query.map(|(x, y)| (args.query_view as usize - 1, x, y));
    let shot = super::shell::render_app(D2vizApp::from_parts(state, session), size, |app| {
        if let Some(seq) = app.state.doc.sequence_mut() {
            if let Some(k) = args.frame {
                let last = seq.data.num_frames().saturating_sub(1);
                if k > last {
                    eprintln!("warning: --frame {k}: the sequence has frames 0 to {last}; showing {last}");
                }
                seq.set_frame(k.min(last));
            }
            if let Some((yaw, pitch, dist)) = args.camera {
                seq.camera = OrbitCamera::looking_at(seq.data.bounds, yaw, pitch, dist);
            }
        } else if let Some(bounds) = app.state.doc.scene().map(|s| s.bounds) {
            if let Some((yaw, pitch, dist)) = args.camera {
                app.state.camera = OrbitCamera::looking_at(bounds, yaw, pitch, dist);
            }
            if let Some((v, x, y)) = query {
                app.state.pin(v, x, y);
            }
        }
    })?;
    // What the panel and the message bar say goes to stderr too, as the other commands report
    // an engine; with nothing open, the errors are the outcome.
    if let Some(e) = &shot.engine {
        if let Some(note) = &e.choice_note {
            eprintln!("{note}");
        }
        eprintln!("model: {} ({}), backend: {}", e.spec, e.family, e.description);
    }
    use super::messages::Level;
    for m in &shot.messages {
        eprintln!("{}: {}", if m.level == Level::Error { "error" } else { "note" }, m.text);
    }
    let errors: Vec<&str> = shot.messages.iter().filter(|m| m.level == Level::Error).map(|m| m.text.as_str()).collect();
    if shot.layout.tiles.is_empty() && !errors.is_empty() {
        bail!("nothing opened: {}", errors.join("; "));
    }
    for p in shot.layout.problems() {
        eprintln!("warning: layout: {p}");
    }
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let png = args.out.join("app.png");
    shot.image.save(&png).with_context(|| format!("writing {}", png.display()))?;
    let json = args.out.join("layout.json");
    std::fs::write(&json, serde_json::to_string_pretty(&shot.layout)? + "\n").with_context(|| format!("writing {}", json.display()))?;
    Ok(())
}

pub fn run(args: Args) -> anyhow::Result<()> {
    if args.view == "app" {
        return run_app(&args);
    }
    if let Some(dir) = &args.scene {
        return run_scene(&args, dir);
    }
    let mut views = parse_views(&args.view)?;
    let side_b = SideB::from_args(&args)?;
    let compare = super::view_compare::VIEW;
    if side_b.is_none() && views.contains(&compare) {
        if args.view != "all" {
            bail!("--view compare shows model A against model B: give --model-b CKPT or --pred-b FILE");
        }
        eprintln!("skipped compare.png: it compares two models (give --model-b CKPT or --pred-b FILE)");
        views.retain(|&v| v != compare);
    }
    // The selections' syntax now; their range once the checkpoint or file says how many there are.
    parse_sel(&args.layer, "layer", usize::MAX)?;
    parse_sel(&args.head, "head", usize::MAX)?;
    let opts = SceneOptions {
        views,
        all_views: args.view == "all",
        query: args.query.map(|(x, y)| (args.query_view as usize - 1, x, y)),
        layer: args.layer.clone(),
        head: args.head.clone(),
        camera: args.camera,
        render_size: [args.render_size.0, args.render_size.1],
        analysis: args.analysis.params(),
        color: args.color,
        figure_size: args.figure_size.map(|(w, h)| [w, h]),
        threads: args.cpu.threads.threads,
    };
    let both = opts.needs_analysis() && !args.single_order;
    match (&args.model, &args.pred, &args.gt) {
        (Some(model), _, _) => run_model(&args, model, &opts, both, side_b.as_ref()),
        (None, Some(pred), _) => {
            if !args.images.is_empty() {
                bail!("--pred gives the images: no IMG1 IMG2 with it");
            }
            let fwd = Prediction::load(pred).with_context(|| format!("reading {}", pred.display()))?;
            let rev = match (&args.pred_reverse, both) {
                (Some(r), true) => Some(Prediction::load(r).with_context(|| format!("reading {}", r.display()))?),
                _ => None,
            };
            let gt = args.gt.as_deref().map(load_gt).transpose()?;
            let patch = patch_size_of(&fwd);
            let scene = PairModel::new(fwd, RunInfo { source: pred.display().to_string(), ..RunInfo::default() }, patch)?;
            let gt = args.gt.as_deref().zip(gt.as_ref());
            let dynamic = opts.needs_analysis().then(|| analysis_or_warn(&scene, rev.as_ref(), gt, &opts.analysis)).flatten();
            let b = side_b.as_ref().map(|b| b.attach(&scene, opts.needs_analysis().then_some(&opts.analysis), both, gt)).transpose()?;
            snapshot_scene(scene, dynamic, b, &opts, &args.out).map(|_| ())
        }
        (None, None, Some(gt_path)) => {
            if !args.images.is_empty() {
                bail!("--gt alone shows the images beside the ground truth: no IMG1 IMG2 with it");
            }
            let (fwd, rev, gt) = ground_truth_predictions(gt_path)?;
            let info = RunInfo { source: gt_path.display().to_string(), family: Some("ground truth (SDAP targets)".into()), ..RunInfo::default() };
            let scene = PairModel::new(fwd, info, crate::preprocess::PATCH)?;
            let rev = both.then_some(&rev);
            if side_b.is_some() {
                bail!("--gt alone shows a synthetic pair's ground truth: compare models with --model A --model-b B IMG1 IMG2 --gt FILE");
            }
            let dynamic = opts.needs_analysis().then(|| analysis_or_warn(&scene, rev, Some((gt_path.as_path(), &gt)), &opts.analysis)).flatten();
            snapshot_scene(scene, dynamic, None, &opts, &args.out).map(|_| ())
        }
        (None, None, None) => bail!("give --model CKPT IMG1 IMG2, --pred FILE or --gt FILE"),
    }
}

fn run_model(args: &Args, model: &str, opts: &SceneOptions, both: bool, side_b: Option<&SideB>) -> anyhow::Result<()> {
    let pairs: Vec<(Option<usize>, PathBuf, PathBuf)> = match &args.pairs {
        Some(list) => {
            if !args.images.is_empty() {
                bail!("give either IMG1 IMG2 or --pairs, not both");
            }
            let shard = args.shard.unwrap_or(crate::scene::shard::Shard::all());
            shard.select(read_pairs(list)?).into_iter().map(|(_, (l, a, b))| (Some(l), a, b)).collect()
        }
        None => match &args.images[..] {
            [a, b] => vec![(None, a.clone(), b.clone())],
            other => bail!("expected two images (or --pairs LIST), got {}", other.len()),
        },
    };
    let gt = args.gt.as_deref().map(load_gt).transpose()?;
    let engine = crate::cli::load_engine_with(model, args.backend, &args.cpu.options())?;
    // Everything is checked before the first pair runs, so that a bad line or flag loses no work.
    let c = engine.config();
    parse_sel(&args.layer, "layer", c.dec_depth)?;
    parse_sel(&args.head, "head", c.dec_num_heads)?;
    check_pairs(&pairs, args.size.unwrap_or_else(|| c.training_size()), opts.query)?;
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
        let rev = if both {
            let run = RunOptions { keep_attention: false, ..run };
            Some(engine.run_pair(b, a, &run).with_context(|| format!("running {} + {} (the reverse order)", b.display(), a.display()))?)
        } else {
            None
        };
        let info = RunInfo {
            source: model.to_string(),
            family: Some(engine.config().family()),
            backend: Some(engine.description()),
            images: [a.display().to_string(), b.display().to_string()],
            ..RunInfo::default()
        };
        let scene = PairModel::new(pred, info, engine.config().patch_size)?;
        let gt = args.gt.as_deref().zip(gt.as_ref());
        let dynamic = opts.needs_analysis().then(|| analysis_or_warn(&scene, rev.as_ref(), gt, &opts.analysis)).flatten();
        let side = side_b.map(|b| b.attach(&scene, opts.needs_analysis().then_some(&opts.analysis), both, gt)).transpose()?;
        let out = match line {
            Some(l) => args.out.join(format!("{l}_{}_{}", stem(a), stem(b))),
            None => args.out.clone(),
        };
        snapshot_scene(scene, dynamic, side, opts, &out)?;
        if let Some(bar) = &bar {
            bar.inc(1);
        }
    }
    if let Some(bar) = bar {
        bar.finish_with_message("done");
    }
    Ok(())
}
