//! `d2viz eval-seq`: a sequence (or a folder of them) against a benchmark's ground truth, as the
//! field measures it (`scene::eval`, `scene::datasets`): a table on stdout, JSON with `--out`.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use serde_json::{Value, json};

use crate::scene::datasets::{Dataset, TruthOptions, read_truth};
use crate::scene::demo::{is_demo_dir, read_any};
use crate::scene::eval::{DepthAlign, DepthMetrics, DepthOptions, PoseErrors, SequenceDepth, depth_metrics, mean_poses, pose_errors, weighted_depth};
use crate::scene::traj::QuatOrder;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// A `d2viz reconstruct`/`align` output folder or a MonST3R demo folder; or a folder holding
    /// several of them (each a sequence, named by its path below it, as `reconstruct --list` writes).
    #[arg(long)]
    pub pred: PathBuf,
    /// The sequence's ground-truth folder; with several sequences, the dataset's root holding them.
    #[arg(long)]
    pub gt: PathBuf,
    #[arg(long, value_enum)]
    pub dataset: Dataset,
    /// Write the results as JSON here.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Depth alignment, one fit per sequence over all its frames.
    #[arg(long, value_enum, default_value_t = DepthAlign::Median)]
    pub depth_align: DepthAlign,
    /// Dynamic masks (PNG per frame, name order; `<seq>/` below it with several sequences): depth
    /// metrics over their pixels too. `generic` reads `dyn/` beside its depth by default.
    #[arg(long, value_name = "DIR")]
    pub dyn_masks: Option<PathBuf>,
    /// Quaternion order of a demo folder's `pred_traj.txt` (default wxyz, the demo's).
    #[arg(long, value_enum)]
    pub traj_order: Option<QuatOrder>,
    /// Quaternion order of `generic`'s `groundtruth.txt`.
    #[arg(long, value_enum, default_value_t = QuatOrder::Xyzw)]
    pub gt_traj_order: QuatOrder,
    /// `generic`: value per metre of 16-bit depth PNGs without d2viz's offset/scale text chunks.
    #[arg(long, default_value_t = 1000.0, value_parser = super::parse_positive::<f64>)]
    pub png_depth_scale: f64,
}

fn is_scene_dir(dir: &Path) -> bool {
    dir.join("scene.safetensors").is_file() || is_demo_dir(dir)
}

/// The sequences under `root` (scene folders, at most 4 levels down), named by their path below it.
fn find_sequences(root: &Path) -> anyhow::Result<Vec<(String, PathBuf)>> {
    fn walk(root: &Path, dir: &Path, depth: usize, out: &mut Vec<(String, PathBuf)>) -> anyhow::Result<()> {
        let mut subs: Vec<PathBuf> = std::fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))?.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.is_dir()).collect();
        subs.sort();
        for s in subs {
            if is_scene_dir(&s) {
                let name = s.strip_prefix(root).unwrap_or(&s).components().map(|c| c.as_os_str().to_string_lossy()).collect::<Vec<_>>().join("/");
                out.push((name, s));
            } else if depth < 4 {
                walk(root, &s, depth + 1, out)?;
            }
        }
        Ok(())
    }
    let mut out = Vec::new();
    walk(root, root, 1, &mut out)?;
    Ok(out)
}

struct SeqResult {
    name: String,
    frames: usize,
    poses: Option<PoseErrors>,
    depth: Option<SequenceDepth>,
}

fn depth_json(m: Option<&DepthMetrics>) -> Value {
    match m {
        Some(m) => json!({ "abs_rel": m.abs_rel, "delta_1": m.delta_1, "delta_2": m.delta_2, "delta_3": m.delta_3, "rmse": m.rmse, "valid_pixels": m.valid_pixels }),
        None => json!({ "abs_rel": null, "delta_1": null, "delta_2": null, "delta_3": null, "rmse": null, "valid_pixels": 0 }),
    }
}

/// The JSON of one row: pose errors, depth metrics, the dynamic region's depth metrics.
fn row_json(name: &str, frames: Option<usize>, poses: Option<&PoseErrors>, depth: Option<&DepthMetrics>, dynamic: Option<&DepthMetrics>, fit: Option<(f64, f64)>) -> Value {
    let mut v = depth_json(depth);
    let o = v.as_object_mut().expect("an object");
    o.insert("name".into(), json!(name));
    if let Some(f) = frames {
        o.insert("frames".into(), json!(f));
    }
    o.insert("ate".into(), json!(poses.map(|p| p.ate)));
    o.insert("rpe_t".into(), json!(poses.map(|p| p.rpe_t)));
    o.insert("rpe_r".into(), json!(poses.map(|p| p.rpe_r)));
    if frames.is_some() {
        o.insert("sim3_scale".into(), json!(poses.map(|p| p.sim3_scale)));
        o.insert("depth_scale".into(), json!(fit.map(|f| f.0)));
        o.insert("depth_shift".into(), json!(fit.map(|f| f.1)));
    }
    o.insert("dynamic".into(), dynamic.map_or(Value::Null, |d| depth_json(Some(d))));
    v
}

fn cell(v: Option<f64>, digits: usize) -> String {
    v.map_or_else(|| "—".into(), |v| format!("{v:.digits$}"))
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let single = is_scene_dir(&args.pred);
    let seqs: Vec<(String, PathBuf)> = if single {
        let name = args.pred.file_name().map_or_else(|| args.pred.display().to_string(), |n| n.to_string_lossy().into_owned());
        vec![(name, args.pred.clone())]
    } else {
        if !args.pred.is_dir() {
            let what = if args.pred.exists() { "not a folder" } else { "not found" };
            bail!("{}: {what} (expected a reconstruct output folder, a MonST3R demo folder or a folder of them)", args.pred.display());
        }
        let s = find_sequences(&args.pred)?;
        if s.is_empty() {
            bail!("{}: no sequence here (no scene.safetensors, and no pred_traj.txt with frame_0000.npy, in it or its subfolders)", args.pred.display());
        }
        s
    };
    let dataset = format!("{:?}", args.dataset).to_lowercase();
    let truth_opts = TruthOptions { gt_order: args.gt_traj_order, png_scale: args.png_depth_scale };
    let depth_opts = DepthOptions { align: args.depth_align, max_depth: args.dataset.max_depth(), clamp_max: args.dataset.clamp_max() };
    let mut results = Vec::new();
    for (name, dir) in &seqs {
        let ctx = || format!("sequence {name}");
        let (scene, note) = read_any(dir, args.traj_order).with_context(ctx)?;
        eprintln!("{note}");
        let truth = read_truth(args.dataset, &args.gt, (!single).then_some(name.as_str()), args.dyn_masks.as_deref(), &truth_opts).with_context(ctx)?;
        eprintln!("{}", truth.note);
        if scene.num_frames() != truth.frames {
            bail!("sequence {name}: {} has {} frames, the ground truth {} (the protocol's frames: see `d2viz eval-seq --help` and the README)", dir.display(), scene.num_frames(), truth.frames);
        }
        let poses = truth.poses.as_ref().map(|gt| pose_errors(&scene.cam_to_world, gt)).transpose().with_context(ctx)?;
        let depth = truth.depth.as_ref().map(|gt| depth_metrics(&scene.depth, gt, truth.dynamic.as_deref(), &depth_opts)).transpose().with_context(ctx)?;
        results.push(SeqResult { name: name.clone(), frames: scene.num_frames(), poses, depth });
    }
    let mean_pose = mean_poses(&results.iter().filter_map(|r| r.poses).collect::<Vec<_>>());
    let mean_depth = weighted_depth(&results.iter().filter_map(|r| r.depth.map(|d| d.all)).collect::<Vec<_>>());
    let mean_dyn = weighted_depth(&results.iter().filter_map(|r| r.depth.and_then(|d| d.dynamic)).collect::<Vec<_>>());

    let header = ["sequence", "frames", "ATE", "RPE-t", "RPE-r°", "AbsRel", "δ<1.25", "δ<1.25²", "δ<1.25³", "RMSE", "dyn AbsRel", "dyn δ<1.25"];
    let row = |name: &str, frames: String, p: Option<&PoseErrors>, d: Option<&DepthMetrics>, y: Option<&DepthMetrics>| -> Vec<String> {
        vec![
            name.to_string(),
            frames,
            cell(p.map(|p| p.ate), 4),
            cell(p.map(|p| p.rpe_t), 4),
            cell(p.map(|p| p.rpe_r), 3),
            cell(d.map(|d| d.abs_rel), 4),
            cell(d.map(|d| d.delta_1), 4),
            cell(d.map(|d| d.delta_2), 4),
            cell(d.map(|d| d.delta_3), 4),
            cell(d.map(|d| d.rmse), 4),
            cell(y.map(|d| d.abs_rel), 4),
            cell(y.map(|d| d.delta_1), 4),
        ]
    };
    let mut rows: Vec<Vec<String>> = results.iter().map(|r| row(&r.name, r.frames.to_string(), r.poses.as_ref(), r.depth.as_ref().map(|d| &d.all), r.depth.as_ref().and_then(|d| d.dynamic.as_ref()))).collect();
    rows.push(row("mean", String::new(), mean_pose.as_ref(), mean_depth.as_ref(), mean_dyn.as_ref()));
    let widths: Vec<usize> = (0..header.len()).map(|c| rows.iter().map(|r| r[c].chars().count()).chain([header[c].chars().count()]).max().unwrap_or(0)).collect();
    let line = |cells: Vec<String>| cells.iter().zip(&widths).enumerate().map(|(c, (s, &w))| if c == 0 { format!("{s:<w$}") } else { format!("{s:>w$}") }).collect::<Vec<_>>().join("  ");
    println!("{}", line(header.iter().map(|s| s.to_string()).collect()));
    for r in rows {
        println!("{}", line(r));
    }
    println!(
        "{} sequence(s), {}; poses: Sim(3) Umeyama with scale, RPE over consecutive frames (as evo); depth: {} per sequence{}",
        results.len(),
        dataset,
        serde_json::to_value(args.depth_align).ok().and_then(|v| v.as_str().map(String::from)).unwrap_or_default(),
        depth_opts.max_depth.map_or(String::new(), |m| format!(", valid 0 < gt < {m}")),
    );

    if let Some(out) = &args.out {
        let json = json!({
            "dataset": dataset,
            "alignment": {
                "poses": "sim3-umeyama-with-scale",
                "rpe_delta_frames": 1,
                "depth": args.depth_align,
                "depth_max": depth_opts.max_depth,
                "depth_clamp": depth_opts.clamp_max,
            },
            "sequences": results.iter().map(|r| row_json(&r.name, Some(r.frames), r.poses.as_ref(), r.depth.as_ref().map(|d| &d.all), r.depth.as_ref().and_then(|d| d.dynamic.as_ref()), r.depth.map(|d| (d.scale, d.shift)))).collect::<Vec<_>>(),
            "mean": row_json("mean", None, mean_pose.as_ref(), mean_depth.as_ref(), mean_dyn.as_ref(), None),
        });
        std::fs::write(out, serde_json::to_string_pretty(&json)?).with_context(|| format!("writing {}", out.display()))?;
        eprintln!("wrote {}", out.display());
    }
    Ok(())
}
