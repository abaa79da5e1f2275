//! The command line: `d2viz [--model CKPT] [IMG1 IMG2]` opens the app; subcommands run the
//! engine, the snapshot mode and the dynamic-scene tools without a window. This is the binary's
//! edge: errors become `anyhow` here and one line on stderr in `main`.

pub mod align;
pub mod analyze;
pub mod args;
pub mod attn_stats;
pub mod bench;
pub mod eval;
pub mod eval_seq;
pub mod infer;
pub mod reconstruct;
pub mod parity;
pub mod sdap;
pub mod snapshot;

use std::path::PathBuf;

use clap::{Parser, Subcommand};

use crate::engine::{BackendChoice, Engine};

#[derive(Parser, Debug)]
#[command(name = "d2viz", version, about = "Visualize DUSt3R-family two-view reconstructions")]
pub struct Cli {
    #[command(subcommand)]
    pub command: Option<Command>,

    /// Checkpoint to open the app with (.pth, hub folder, model.safetensors or a hub model id).
    #[arg(long)]
    pub model: Option<String>,

    /// A second checkpoint to compare with the first (compare mode: B runs on A's inputs).
    #[arg(long)]
    pub model_b: Option<String>,

    /// Two images to open the app with; more images, or a folder of frames or a `reconstruct` output, open a sequence.
    pub images: Vec<PathBuf>,

    /// The app's cpu backend (its runs, and the alignment of a sequence run).
    #[command(flatten)]
    pub cpu: args::CpuArgs,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Run the network on a pair and write its outputs as safetensors (and PLY).
    Infer(infer::Args),
    /// Time whole pairs of the real 512-DPT architecture with random weights, or the 3D view.
    Bench(bench::Args),
    /// Render the app's views to PNG without a window.
    Snapshot(snapshot::Args),
    /// Focal, relative pose, pointmap flow, dynamic and occlusion masks of a prediction.
    Analyze(analyze::Args),
    /// Masks and static-dynamic aligned target pointmaps from ground truth (Sintel formats).
    Sdap(sdap::Args),
    /// Depth and flow metrics of a prediction against ground truth (JSON on stdout).
    Eval(eval::Args),
    /// ATE, RPE and depth metrics of sequences against a benchmark's ground truth (table; JSON with --out).
    EvalSeq(eval_seq::Args),
    /// Align `infer` outputs of a sequence's pairs into one scene (trajectory, COLMAP, GLB, PLY, depth).
    Align(align::Args),
    /// Images or a folder of frames → pairs → one aligned scene, in every output format.
    Reconstruct(reconstruct::Args),
    /// Per decoder layer and head: how often the attention argmax hits the true correspondence, and its entropy (JSON).
    AttnStats(attn_stats::Args),
    /// Check the network against the upstream parity fixtures; non-zero exit on any failure.
    Parity(parity::Args),
    /// Pack an upstream parity fixture, or write a hub folder's rebuild recipe (maintainers).
    #[command(hide = true)]
    PackFixture(parity::PackArgs),
}

/// A stage-naming progress bar on stderr (0..1000), hidden when stderr is not a terminal.
pub fn progress_bar() -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(1000);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{spinner} [{elapsed_precise}] {wide_bar} {percent:>3}% {msg}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar
}

/// Open a checkpoint on a backend for a subcommand: every command that runs the network loads it
/// through here, so that the user always hears how `--backend auto` chose and every loader and
/// model warning ([`report_engine`]).
pub fn load_engine(model: &str, backend: BackendChoice) -> anyhow::Result<Engine> {
    load_engine_with(model, backend, &crate::backend::cpu::CpuOptions::default())
}

/// [`load_engine`] with the cpu backend's options (threads, kernels, precision).
pub fn load_engine_with(model: &str, backend: BackendChoice, cpu: &crate::backend::cpu::CpuOptions) -> anyhow::Result<Engine> {
    let engine = Engine::load_with(model, backend, cpu)?;
    report_engine(&engine);
    Ok(engine)
}

/// Tell the user on stderr about an engine: its warnings, the backend choice note, what runs.
pub fn report_engine(engine: &Engine) {
    for w in &engine.warnings {
        eprintln!("warning: {w}");
    }
    if let Some(note) = &engine.choice_note {
        eprintln!("{note}");
    }
    eprintln!("model: {} ({}), backend: {}", engine.source, engine.config().family(), engine.description());
}

fn parse_number<T: std::str::FromStr + Copy + Into<f64>>(s: &str, ok: impl Fn(f64) -> bool, what: &str) -> Result<T, String> {
    s.trim().parse::<T>().ok().filter(|v| ok((*v).into())).ok_or_else(|| format!("`{s}`: expected {what}"))
}

/// A threshold in pixels (or another non-negative quantity): finite and ≥ 0.
pub fn parse_threshold<T: std::str::FromStr + Copy + Into<f64>>(s: &str) -> Result<T, String> {
    parse_number(s, |v| v.is_finite() && v >= 0.0, "a finite number ≥ 0")
}

/// A finite number > 0.
pub fn parse_positive<T: std::str::FromStr + Copy + Into<f64>>(s: &str) -> Result<T, String> {
    parse_number(s, |v| v.is_finite() && v > 0.0, "a finite number > 0")
}

/// Any finite number.
pub fn parse_finite<T: std::str::FromStr + Copy + Into<f64>>(s: &str) -> Result<T, String> {
    parse_number(s, f64::is_finite, "a finite number")
}

/// A network input size (`--size`): 512 or 224, as [`crate::preprocess::validate_size`] allows.
pub fn parse_network_size(s: &str) -> Result<usize, String> {
    let v: usize = s.trim().parse().map_err(|_| format!("`{s}`: expected a network input size such as 512 or 224"))?;
    crate::preprocess::validate_size(v).map_err(|e| e.to_string())?;
    Ok(v)
}

/// The commands that open the app's state and views (the window, the snapshot mode). The binary
/// hands them in, so that the command line never depends on the app (the app depends on it).
pub struct AppEntry {
    /// `d2viz [--model CKPT] [--model-b CKPT] [IMG…]`: open the window.
    pub window: fn(Option<String>, Option<String>, Vec<PathBuf>, crate::backend::cpu::CpuOptions) -> anyhow::Result<()>,
    /// `d2viz snapshot`.
    pub snapshot: fn(snapshot::Args) -> anyhow::Result<()>,
}

pub fn run(cli: Cli, app: AppEntry) -> anyhow::Result<()> {
    match cli.command {
        Some(Command::Infer(a)) => infer::run(a),
        Some(Command::Bench(a)) => bench::run(a),
        Some(Command::Snapshot(a)) => (app.snapshot)(a),
        Some(Command::Analyze(a)) => analyze::run(a),
        Some(Command::Sdap(a)) => sdap::run(a),
        Some(Command::Eval(a)) => eval::run(a),
        Some(Command::EvalSeq(a)) => eval_seq::run(a),
        Some(Command::Align(a)) => align::run(a),
        Some(Command::Reconstruct(a)) => reconstruct::run(a),
        Some(Command::AttnStats(a)) => attn_stats::run(a),
        None => (app.window)(cli.model, cli.model_b, cli.images, cli.cpu.options()),
        Some(Command::Parity(a)) => parity::run(a),
        Some(Command::PackFixture(a)) => parity::pack(a),
    }
}
