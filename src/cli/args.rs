//! Argument groups shared by the commands, so that each parameter has one flag, one default and
//! one help line wherever it appears.

use crate::backend::cpu::{CpuOptions, Isa, Precision};
use crate::confidence::DEFAULT_MIN_CONF;
use crate::dynamic::analysis::AnalyzeParams;

/// `--threads`: every command that runs the network, the alignment or the statistics.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct ThreadArgs {
    /// Worker threads of the cpu backend, the alignment and the statistics (default: every core).
    #[arg(long)]
    pub threads: Option<usize>,
}

impl ThreadArgs {
    /// Runs `f` on a pool of `--threads` workers (the work of a command without a network).
    pub fn install<R: Send>(&self, f: impl FnOnce() -> R + Send) -> anyhow::Result<R> {
        Ok(crate::engine::host_pool(self.threads)?.install(f))
    }
}

/// The cpu backend's options: every command that runs the network.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct CpuArgs {
    #[command(flatten)]
    pub threads: ThreadArgs,
    /// Kernels of the cpu backend (default: `D2VIZ_CPU_KERNELS` if set, else the best this CPU runs).
    #[arg(long, value_enum)]
    pub cpu_kernels: Option<Isa>,
    /// GEMM operand precision on the cpu backend: bf16 (f32 accumulation) where the CPU has
    /// AVX512_BF16, else f32 with a note.
    #[arg(long, value_enum, default_value_t = Precision::F32)]
    pub precision: Precision,
}

impl CpuArgs {
    pub fn options(&self) -> CpuOptions {
        CpuOptions { isa: self.cpu_kernels, threads: self.threads.threads, precision: self.precision, emulate_bf16: false, emulate_amx: false }
    }
}

/// The dynamic analysis' thresholds τ and t.
#[derive(clap::Args, Debug, Clone)]
pub struct MaskArgs {
    /// Dynamic threshold τ on ‖f_cam − f‖, pixels (default: 3 for a pair, 1 for the masks of a
    /// sequence, whose vote over pairs keeps the noise out); each pair raises it to 3× its own flow noise.
    #[arg(long, value_parser = super::parse_threshold::<f32>)]
    pub tau: Option<f32>,
    /// Occlusion threshold t on the forward–backward error, pixels.
    #[arg(long = "t", default_value_t = AnalyzeParams::default().t, value_parser = super::parse_threshold::<f32>)]
    pub t: f32,
}

/// The confidence above which pixels enter the analysis' PnP.
#[derive(clap::Args, Debug, Clone)]
pub struct PnpConfArgs {
    /// Confidence above which pixels enter PnP (upstream's min_conf_thr).
    #[arg(long, default_value_t = DEFAULT_MIN_CONF, value_parser = super::parse_finite::<f32>)]
    pub conf_threshold: f32,
}

/// The dynamic analysis' parameters: τ, t and the PnP confidence.
#[derive(clap::Args, Debug, Clone)]
pub struct AnalysisArgs {
    #[command(flatten)]
    pub masks: MaskArgs,
    #[command(flatten)]
    pub pnp: PnpConfArgs,
}

impl MaskArgs {
    /// τ of a pair's analysis.
    pub fn tau(&self) -> f32 {
        self.tau.unwrap_or(AnalyzeParams::default().tau)
    }
}

impl AnalysisArgs {
    /// A pair's analysis.
    pub fn params(&self) -> AnalyzeParams {
        AnalyzeParams { tau: self.masks.tau(), t: self.masks.t, conf_threshold: self.pnp.conf_threshold, ..Default::default() }
    }

    /// The pair analyses behind a sequence's masks.
    pub fn sequence_params(&self) -> AnalyzeParams {
        AnalyzeParams { tau: self.masks.tau.unwrap_or(crate::scene::dynamic::SEQUENCE_TAU), ..self.params() }
    }
}
