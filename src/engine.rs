//! Picks a backend and runs the network on a pair: the one entry point shared by the CLI, the
//! app and the snapshot mode.

use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use crate::backend::cpu::{CpuBackend, CpuOptions, Precision};
use crate::backend::gpu::GpuBackend;
use crate::checkpoint::{self, Checkpoint};
use crate::config::ModelConfig;
use crate::error::{Error, Result};
use crate::model::cross_attention::KeyMask;
use crate::model::{Dust3r, ForwardOptions, ForwardOutput, Source, postprocess::postprocess};
use crate::prediction::{Prediction, ViewInput};
use crate::preprocess;
use crate::tensor::HostTensor;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum BackendChoice {
    /// A hardware GPU adapter if there is one, else `cpu`.
    #[default]
    Auto,
    /// wgpu on any adapter, software ones (lavapipe) included.
    Gpu,
    Cpu,
}

/// A stage of a run, for progress bars.
#[derive(Clone, Debug)]
pub struct Progress {
    pub stage: String,
    /// 0..=1 over the whole run.
    pub fraction: f32,
}

pub type ProgressFn = Arc<dyn Fn(Progress) + Send + Sync>;

#[derive(Clone, Default)]
pub struct RunOptions {
    /// Network input size (512 or 224); `None` = the checkpoint's training size.
    pub size: Option<usize>,
    /// Keep every decoder layer's cross-attention q/k (for attention rows on demand).
    pub keep_attention: bool,
    pub progress: Option<ProgressFn>,
    /// Set to stop the run between layers; the run then returns `Error::Cancelled`.
    pub cancel: Option<Arc<AtomicBool>>,
}

enum Net {
    Cpu(CpuBackend, Dust3r<CpuBackend>),
    Gpu(Box<GpuBackend>, Dust3r<GpuBackend>),
}

/// A loaded network on a chosen backend.
pub struct Engine {
    net: Net,
    /// Where the weights came from (`random weights` for benchmarks).
    pub source: String,
    /// Loader and model warnings, one line each.
    pub warnings: Vec<String>,
    /// How `--backend auto` decided, for the log and the info panel.
    pub choice_note: Option<String>,
}

impl Engine {
    /// Open a checkpoint (`.pth`, hub folder, `model.safetensors`, hub model id) on a backend.
    pub fn load(model_spec: &str, backend: BackendChoice) -> Result<Self> {
        Self::load_with(model_spec, backend, &CpuOptions::default())
    }

    /// [`Engine::load`] with the CPU backend's kernels, threads and precision.
    pub fn load_with(model_spec: &str, backend: BackendChoice, cpu: &CpuOptions) -> Result<Self> {
        let ckpt = checkpoint::open(model_spec)?;
        Self::from_checkpoint_with(&ckpt, backend, cpu)
    }

    pub fn from_checkpoint(ckpt: &Checkpoint, backend: BackendChoice) -> Result<Self> {
        Self::from_checkpoint_with(ckpt, backend, &CpuOptions::default())
    }

    pub fn from_checkpoint_with(ckpt: &Checkpoint, backend: BackendChoice, cpu: &CpuOptions) -> Result<Self> {
        let mut engine = Self::build(ckpt.config.clone(), Source::Store(&ckpt.tensors), backend, cpu)?;
        engine.source = ckpt.source.display().to_string();
        let mut warnings = ckpt.warnings.clone();
        warnings.append(&mut engine.warnings);
        engine.warnings = warnings;
        Ok(engine)
    }

    /// The architecture of `config` with seeded random weights (benchmarks; DPT widths are upstream's).
    pub fn random(config: ModelConfig, backend: BackendChoice, seed: u64) -> Result<Self> {
        Self::random_with(config, backend, seed, &CpuOptions::default())
    }

    pub fn random_with(config: ModelConfig, backend: BackendChoice, seed: u64, cpu: &CpuOptions) -> Result<Self> {
        let mut engine = Self::build(config, Source::Random { seed }, backend, cpu)?;
        engine.source = "random weights".into();
        Ok(engine)
    }

    fn build(config: ModelConfig, source: Source<'_>, choice: BackendChoice, cpu: &CpuOptions) -> Result<Self> {
        // Auto takes a hardware adapter only: where the only adapter is a software one (lavapipe),
        // the CPU backend is much faster.
        let mut choice_note = None;
        let gpu = match choice {
            BackendChoice::Cpu => None,
            BackendChoice::Auto => match GpuBackend::new(false) {
                Ok(b) => {
                    choice_note = Some("auto: hardware GPU adapter found".to_string());
                    Some(b)
                }
                Err(e) => {
                    choice_note = Some(format!("auto: {e}; using the cpu backend"));
                    None
                }
            },
            BackendChoice::Gpu => Some(GpuBackend::new(true)?),
        };
        let net = match gpu {
            Some(b) => {
                let m = Dust3r::new(&b, config, source)?;
                Net::Gpu(Box::new(b), m)
            }
            None => {
                let b = CpuBackend::with_options(cpu)?;
                let m = Dust3r::new(&b, config, source)?;
                Net::Cpu(b, m)
            }
        };
        let mut warnings = match &net {
            Net::Cpu(b, m) => b.notes().iter().chain(&m.warnings).cloned().collect(),
            Net::Gpu(_, m) => m.warnings.clone(),
        };
        if matches!(net, Net::Gpu(..)) && cpu.precision == Precision::Bf16 {
            warnings.push("--precision bf16: the gpu backend runs in f32".into());
        }
        Ok(Self { net, source: String::new(), warnings, choice_note })
    }

    pub fn config(&self) -> &ModelConfig {
        match &self.net {
            Net::Cpu(_, m) => &m.config,
            Net::Gpu(_, m) => &m.config,
        }
    }

    /// The backend and adapter, e.g. `cpu (avx2, f32, 2 threads)`.
    pub fn description(&self) -> String {
        use crate::backend::Backend;
        match &self.net {
            Net::Cpu(b, _) => b.description(),
            Net::Gpu(b, _) => b.description(),
        }
    }

    /// The CPU backend, when it is the one running (bench profiles it).
    pub fn cpu_backend(&self) -> Option<&CpuBackend> {
        match &self.net {
            Net::Cpu(b, _) => Some(b),
            Net::Gpu(..) => None,
        }
    }

    pub fn has_dyn_head(&self) -> bool {
        match &self.net {
            Net::Cpu(_, m) => m.has_dyn_head(),
            Net::Gpu(_, m) => m.has_dyn_head(),
        }
    }

    /// Preprocess two image files as upstream `load_images` and run the network.
    pub fn run_pair(&self, img1: &Path, img2: &Path, opts: &RunOptions) -> Result<Prediction> {
        let size = opts.size.unwrap_or_else(|| self.config().training_size());
        let v1 = preprocess::load_image(img1, size)?;
        let v2 = preprocess::load_image(img2, size)?;
        self.run_inputs(ViewInput { img: v1.tensor() }, ViewInput { img: v2.tensor() }, opts)
    }

    /// Run the network on two preprocessed views.
    pub fn run_inputs(&self, view1: ViewInput, view2: ViewInput, opts: &RunOptions) -> Result<Prediction> {
        let out = with_forward_options(opts, |f| self.forward(&view1.img, &view2.img, f))?;
        self.prediction(view1, view2, out)
    }

    /// [`Self::run_inputs`] with key tokens left out of every decoder cross-attention (an
    /// intervention run, see [`KeyMask`]). The attention is not kept: rows computed from q and
    /// k would not show the mask.
    pub fn run_inputs_masked(&self, view1: ViewInput, view2: ViewInput, opts: &RunOptions, mask: &KeyMask) -> Result<Prediction> {
        if opts.keep_attention {
            return Err(Error::invalid("a run with masked key tokens keeps no attention (its rows would not show the mask)"));
        }
        let out = with_forward_options(opts, |f| self.forward(&view1.img, &view2.img, &ForwardOptions { key_mask: Some(mask), ..*f }))?;
        self.prediction(view1, view2, out)
    }

    /// The raw forward pass (tests and benchmarks use its trace and stage times).
    pub fn forward(&self, img1: &HostTensor, img2: &HostTensor, opts: &ForwardOptions<'_>) -> Result<ForwardOutput> {
        match &self.net {
            // On the backend's own pool, so its ops do not hop threads.
            Net::Cpu(b, m) => b.install(|| m.forward(b, img1, img2, opts)),
            Net::Gpu(b, m) => m.forward(b, img1, img2, opts),
        }
    }

    /// The encoder alone on several preprocessed images `[1, 3, H, W]` in one stacked pass: each
    /// image's encoder tokens `[N, C]`, kept on the host, to be decoded in all its pairs by
    /// [`Self::run_encoded`] (a sequence encodes each image once, not once per pair).
    pub fn encode(&self, imgs: &[&HostTensor], cancel: Option<&AtomicBool>) -> Result<Vec<HostTensor>> {
        use crate::backend::Backend;
        match &self.net {
            Net::Cpu(b, m) => b.install(|| m.encode(b, imgs, cancel)?.iter().map(|t| b.download(t)).collect()),
            Net::Gpu(b, m) => m.encode(b, imgs, cancel)?.iter().map(|t| b.download(t)).collect(),
        }
    }

    /// Decoder and heads on two views' encoder tokens from [`Self::encode`]: the prediction
    /// [`Self::run_inputs`] gives for the two views.
    pub fn run_encoded(&self, view1: ViewInput, enc1: &HostTensor, view2: ViewInput, enc2: &HostTensor, opts: &RunOptions) -> Result<Prediction> {
        use crate::backend::Backend;
        let p = self.config().patch_size;
        let (g1, g2) = (view1.grid(p), view2.grid(p));
        let out = with_forward_options(opts, |f| match &self.net {
            Net::Cpu(b, m) => b.install(|| m.decode(b, &b.upload(enc1.view())?, g1, &b.upload(enc2.view())?, g2, f)),
            Net::Gpu(b, m) => m.decode(b, &b.upload(enc1.view())?, g1, &b.upload(enc2.view())?, g2, f),
        })?;
        self.prediction(view1, view2, out)
    }

    /// Post-process raw head outputs into a [`Prediction`].
    pub fn prediction(&self, view1: ViewInput, view2: ViewInput, out: ForwardOutput) -> Result<Prediction> {
        let c = self.config();
        let (pts3d1, conf1) = postprocess(&out.raw1, &c.depth_mode, &c.conf_mode)?;
        let (pts3d2, conf2) = postprocess(&out.raw2, &c.depth_mode, &c.conf_mode)?;
        Ok(Prediction {
            view1,
            view2,
            pts3d1,
            conf1,
            pts3d2,
            conf2,
            dyn_logit1: out.dyn1,
            dyn_logit2: out.dyn2,
            attention: out.attention,
            attn_rows: Default::default(),
        })
    }
}

/// Runs `f` with the [`ForwardOptions`] of a run: its attention choice, progress and cancel.
fn with_forward_options<R>(opts: &RunOptions, f: impl FnOnce(&ForwardOptions<'_>) -> R) -> R {
    let progress = opts.progress.clone();
    let report = move |stage: &str, fraction: f32| {
        if let Some(p) = &progress {
            p(Progress { stage: stage.to_string(), fraction });
        }
    };
    f(&ForwardOptions { keep_attention: opts.keep_attention, progress: Some(&report), cancel: opts.cancel.as_deref(), ..Default::default() })
}
