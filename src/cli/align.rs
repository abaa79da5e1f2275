//! `d2viz align`: global alignment of `d2viz infer` outputs (each holding `view1.idx` /
//! `view2.idx`) into one scene, written in every format of `scene::export`.

use std::path::PathBuf;

use anyhow::Context;

use super::args::{AnalysisArgs, ThreadArgs};
use crate::confidence::{ConfidenceFilter, DEFAULT_MIN_CONF};
use crate::scene::export::{ExportOptions, write_scene};
use crate::scene::init::InitOptions;
use crate::scene::optimize::{OptimOptions, Schedule};
use crate::scene::pipeline::{Control, Progress, ReconstructOptions, Stage, align_sequence};
use crate::scene::traj::QuatOrder;
use crate::scene::{AlignOptions, PairSet};

/// The alignment and output options `align` and `reconstruct` share.
#[derive(clap::Args, Debug, Clone)]
pub struct AlignArgs {
    /// Optimisation iterations (upstream's `niter`).
    #[arg(long, default_value_t = 300)]
    pub niter: usize,
    /// Adam's learning rate at the start of the schedule.
    #[arg(long, default_value_t = 0.01, value_parser = super::parse_positive::<f64>)]
    pub lr: f64,
    #[arg(long, value_enum, default_value_t = Schedule::Cosine)]
    pub schedule: Schedule,
    /// Known focal of every frame in pixels at network resolution, held fixed.
    #[arg(long, value_name = "PX", value_parser = super::parse_positive::<f64>)]
    pub focal: Option<f64>,
    /// Known camera-to-world poses, one per frame in frame order, held fixed: TUM lines
    /// (`index tx ty tz qx qy qz qw`), 4×4 matrices (16 numbers a line, or 4 lines of 4) or 3×4 lines.
    #[arg(long, value_name = "FILE")]
    pub poses: Option<PathBuf>,
    /// Quaternion order of --poses TUM lines; default xyzw (TUM), wxyz when the file is in a MonST3R demo folder.
    #[arg(long, value_enum, requires = "poses")]
    pub traj_order: Option<QuatOrder>,
    /// Optimise the principal points too (else fixed at the image centres).
    #[arg(long)]
    pub optimize_pp: bool,
    /// The scene is known to be still: skip the dynamic analysis.
    #[arg(long = "static")]
    pub still: bool,
    /// The consecutive-pair analysis behind the dynamic masks.
    #[command(flatten)]
    pub analysis: AnalysisArgs,
    /// Points with confidence at or below this are left out of the clouds and the COLMAP model.
    #[arg(long, default_value_t = DEFAULT_MIN_CONF, value_parser = super::parse_finite::<f32>)]
    pub min_conf: f32,
    /// Upstream's `clean_pointcloud`: drop points another, more confident view sees behind them.
    #[arg(long)]
    pub clean: bool,
    /// At most this many points in `colmap/points3D.txt`.
    #[arg(long, default_value_t = 300_000)]
    pub colmap_points: usize,
    /// `monst3r`: also write the MonST3R / D²USt3R demo's layout into `monst3r/` (its evaluation scripts read it).
    #[arg(long, value_enum, default_value_t = Layout::D2viz)]
    pub layout: Layout,
}

/// The output layouts besides ours.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Layout {
    /// Ours only.
    D2viz,
    /// Ours and, in `monst3r/`, the demo's (`pred_traj.txt` w first, `frame_%04d.npy`, …).
    Monst3r,
}

impl AlignArgs {
    pub fn options(&self, frames: usize) -> anyhow::Result<(ReconstructOptions, ExportOptions)> {
        let poses = match &self.poses {
            Some(p) => {
                let (order, note) = QuatOrder::for_file(p, self.traj_order);
                let poses = crate::scene::traj::read_poses_ordered(p, order)?;
                eprintln!("{note}");
                anyhow::ensure!(poses.len() == frames, "{}: {} poses for {frames} frames (one per frame, in frame order)", p.display(), poses.len());
                Some(poses)
            }
            None => None,
        };
        let align = AlignOptions {
            optim: OptimOptions { niter: self.niter, lr: self.lr, schedule: self.schedule, ..Default::default() },
            init: InitOptions { focal: self.focal, ..Default::default() },
            poses,
            optimize_pp: self.optimize_pp,
            ..Default::default()
        };
        let analysis = self.analysis.params();
        let export = ExportOptions { confidence: ConfidenceFilter::above(self.min_conf), clean: self.clean, max_colmap_points: self.colmap_points, monst3r: self.layout == Layout::Monst3r };
        Ok((ReconstructOptions { still: self.still, analysis, align, ..Default::default() }, export))
    }
}

#[derive(clap::Args, Debug)]
pub struct Args {
    /// `d2viz infer` outputs, each with `view1.idx` / `view2.idx` (`infer --idx I,J`); the frames
    /// are their distinct indices.
    #[arg(long, num_args = 1.., required = true)]
    pub pred: Vec<PathBuf>,
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    #[command(flatten)]
    pub align: AlignArgs,
    #[command(flatten)]
    pub threads: ThreadArgs,
}

/// A progress bar for the sequence stages: `stage done/total, ETA`.
pub fn stage_bar() -> (indicatif::ProgressBar, impl Fn(&Progress) + Sync) {
    let bar = super::progress_bar();
    let b = bar.clone();
    let report = move |p: &Progress| {
        let name = match p.stage {
            Stage::Load => "loading images",
            Stage::Encode => "encoding images",
            Stage::Pairs => "pairs",
            Stage::Dynamic => "dynamic analysis",
            Stage::Align => "global alignment",
        };
        b.set_position((p.done as f64 / p.total.max(1) as f64 * 1000.0) as u64);
        let eta = p.eta_s.map(|s| format!(", ETA {s:.0} s")).unwrap_or_default();
        b.set_message(format!("{name} {}/{}{eta}", p.done, p.total));
    };
    (bar, report)
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let set = PairSet::load(&args.pred)?;
    let n = set.num_frames();
    let (opts, export) = args.align.options(n)?;
    eprintln!("{n} frames, {} pairs", set.pairs.len());
    let (bar, report) = stage_bar();
    let pairs = set.pairs.len();
    let result = args.threads.install(|| align_sequence(set, pairs, &opts, &Control { progress: &report, cancel: None, partial: None }))?;
    bar.finish_and_clear();
    let rec = result?;
    for note in &rec.notes {
        eprintln!("note: {note}");
    }
    eprintln!("loss {:.6} → {:.6} after {} iterations", rec.init_loss, rec.final_loss, opts.align.optim.niter);
    let files = write_scene(&args.out, &rec.scene, &export, &[]).with_context(|| format!("writing {}", args.out.display()))?;
    eprintln!("wrote {} files to {}", files.len() + 1, args.out.display());
    Ok(())
}
