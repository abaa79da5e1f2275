//! The command line: `d2viz [--model CKPT] [IMG1 IMG2]` opens the app; subcommands run the
//! engine, the snapshot mode and the dynamic-scene tools without a window. This is the binary's
//! edge: errors become `anyhow` here and one line on stderr in `main`.

pub mod analyze;
pub mod bench;
pub mod eval;
pub mod infer;
pub mod parity;
pub mod sdap;
pub mod snapshot;

use std::path::PathBuf;

use clap::{Parser, Subcommand};

#[derive(Parser, Debug)]
#[command(name = "d2viz", version, about = "Visualize DUSt3R-family two-view reconstructions")]
pub struct Cli {
    #[command(subcommand)]
    pub command: Option<Command>,

    /// Checkpoint to open the app with (.pth, hub folder, model.safetensors or a hub model id).
    #[arg(long)]
    pub model: Option<String>,

    /// Two images to open the app with.
    pub images: Vec<PathBuf>,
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

pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Some(Command::Infer(a)) => infer::run(a),
        Some(Command::Bench(a)) => bench::run(a),
        Some(Command::Snapshot(a)) => snapshot::run(a),
        Some(Command::Analyze(a)) => analyze::run(a),
        Some(Command::Sdap(a)) => sdap::run(a),
        Some(Command::Eval(a)) => eval::run(a),
        Some(Command::Parity(a)) => parity::run(a),
        Some(Command::PackFixture(a)) => parity::pack(a),
        None => crate::app::run_native(cli.model, cli.images),
    }
}
