//! Picks a backend and runs the network on a pair: the one entry point shared by the CLI, the
//! app and the snapshot mode.

use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use crate::backend::Backend;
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

/// A network on a backend, as the engine runs it: the encoder, the decoder with its heads, and
/// the thread pool the host work around it runs on. The CPU and GPU backends implement it
/// through [`Loaded`]; tests implement it to fake a network.
pub trait PairNetwork: Send + Sync {
    fn config(&self) -> &ModelConfig;
    /// The backend and adapter, e.g. `cpu (avx2, f32, 2 threads)`.
    fn description(&self) -> String;
    fn has_dyn_head(&self) -> bool;
    /// Both views through encoder, decoder and heads (raw head outputs).
    fn forward(&self, img1: &HostTensor, img2: &HostTensor, opts: &ForwardOptions<'_>) -> Result<ForwardOutput>;
    /// The encoder alone on several preprocessed images `[1, 3, H, W]` in one stacked pass:
    /// each image's tokens `[N, C]` on the host.
    fn encode(&self, imgs: &[&HostTensor], cancel: Option<&AtomicBool>) -> Result<Vec<HostTensor>>;
    /// Decoder and heads on two views' encoder tokens from [`Self::encode`], on token grids
    /// `(Hp, Wp)`: the raw outputs [`Self::forward`] gives for the two views.
    fn decode_pair(&self, enc1: &HostTensor, grid1: (usize, usize), enc2: &HostTensor, grid2: (usize, usize), opts: &ForwardOptions<'_>) -> Result<ForwardOutput>;
    /// Runs `f` on the network's thread pool (`--threads` workers), where the alignment and
    /// statistics of a run go so that `--threads` caps the whole process.
    fn install(&self, f: &mut (dyn FnMut() + Send));
    /// The CPU backend, when it is the one running (bench profiles it).
    fn cpu_backend(&self) -> Option<&CpuBackend> {
        None
    }
}

impl dyn PairNetwork + '_ {
    /// [`PairNetwork::install`] for a closure with a result.
    pub fn on_pool<R: Send>(&self, f: impl FnOnce() -> R + Send) -> R {
        let mut f = Some(f);
        let mut out = None;
        self.install(&mut || out = f.take().map(|f| f()));
        out.expect("install runs its closure once")
    }
}

/// How a backend runs host work: the CPU backend on its own pool (so its ops do not hop
/// threads), the GPU backend on a pool of `--threads` workers kept beside it.
trait HostPool: Backend + Sized + 'static {
    fn host_pool(&self, pool: Option<&rayon::ThreadPool>, f: &mut (dyn FnMut() + Send));
    fn as_cpu(&self) -> Option<&CpuBackend> {
        None
    }
}

impl HostPool for CpuBackend {
    fn host_pool(&self, _: Option<&rayon::ThreadPool>, f: &mut (dyn FnMut() + Send)) {
        self.install(f)
    }
    fn as_cpu(&self) -> Option<&CpuBackend> {
        Some(self)
    }
}

impl HostPool for GpuBackend {
    fn host_pool(&self, pool: Option<&rayon::ThreadPool>, f: &mut (dyn FnMut() + Send)) {
        match pool {
            Some(p) => p.install(f),
            None => f(),
        }
    }
}

/// A [`Dust3r`] on its backend.
struct Loaded<B: Backend> {
    backend: B,
    model: Dust3r<B>,
    /// The host pool of a backend that has none of its own.
    pool: Option<rayon::ThreadPool>,
}

impl<B: HostPool> Loaded<B> {
    fn on_pool<R: Send>(&self, f: impl FnOnce() -> R + Send) -> R {
        (self as &dyn PairNetwork).on_pool(f)
    }
}

impl<B: HostPool> PairNetwork for Loaded<B> {
    fn config(&self) -> &ModelConfig {
        &self.model.config
    }

    fn description(&self) -> String {
        self.backend.description()
    }

    fn has_dyn_head(&self) -> bool {
        self.model.has_dyn_head()
    }

    fn forward(&self, img1: &HostTensor, img2: &HostTensor, opts: &ForwardOptions<'_>) -> Result<ForwardOutput> {
        self.on_pool(|| self.model.forward(&self.backend, img1, img2, opts))
    }

    fn encode(&self, imgs: &[&HostTensor], cancel: Option<&AtomicBool>) -> Result<Vec<HostTensor>> {
        let b = &self.backend;
        self.on_pool(|| self.model.encode(b, imgs, cancel)?.iter().map(|t| b.download(t)).collect())
    }

    fn decode_pair(&self, enc1: &HostTensor, grid1: (usize, usize), enc2: &HostTensor, grid2: (usize, usize), opts: &ForwardOptions<'_>) -> Result<ForwardOutput> {
        let b = &self.backend;
        self.on_pool(|| self.model.decode(b, &b.upload(enc1.view())?, grid1, &b.upload(enc2.view())?, grid2, opts))
    }

    fn install(&self, f: &mut (dyn FnMut() + Send)) {
        self.backend.host_pool(self.pool.as_ref(), f)
    }

    fn cpu_backend(&self) -> Option<&CpuBackend> {
        self.backend.as_cpu()
    }
}

/// A rayon pool of `threads` workers (None: every core) for the host work of a run.
pub fn host_pool(threads: Option<usize>) -> Result<rayon::ThreadPool> {
    if threads == Some(0) {
        return Err(Error::invalid("--threads must be at least 1"));
    }
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads.unwrap_or(0))
        .thread_name(|i| format!("d2viz-host-{i}"))
        .build()
        .map_err(|e| Error::invalid(format!("cannot start a pool of {threads:?} threads: {e}")))
}

/// A loaded network on a chosen backend.
pub struct Engine {
    net: Box<dyn PairNetwork>,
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

    /// An engine around any [`PairNetwork`] (tests fake one).
    pub fn from_network(net: Box<dyn PairNetwork>, source: impl Into<String>) -> Self {
        Self { net, source: source.into(), warnings: Vec::new(), choice_note: None }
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
        let (net, warnings): (Box<dyn PairNetwork>, Vec<String>) = match gpu {
            Some(backend) => {
                let model = Dust3r::new(&backend, config, source)?;
                let mut warnings = model.warnings.clone();
                if cpu.precision == Precision::Bf16 {
                    warnings.push("--precision bf16: the gpu backend runs in f32".into());
                }
                (Box::new(Loaded { backend, model, pool: Some(host_pool(cpu.threads)?) }), warnings)
            }
            None => {
                let backend = CpuBackend::with_options(cpu)?;
                let model = Dust3r::new(&backend, config, source)?;
                let warnings = backend.notes().iter().chain(&model.warnings).cloned().collect();
                (Box::new(Loaded { backend, model, pool: None }), warnings)
            }
        };
        Ok(Self { net, source: String::new(), warnings, choice_note })
    }

    /// The network itself (the pipeline and the app's workers run through it).
    pub fn network(&self) -> &dyn PairNetwork {
        self.net.as_ref()
    }

    pub fn config(&self) -> &ModelConfig {
        self.net.config()
    }

    /// The backend and adapter, e.g. `cpu (avx2, f32, 2 threads)`.
    pub fn description(&self) -> String {
        self.net.description()
    }

    /// The CPU backend, when it is the one running (bench profiles it).
    pub fn cpu_backend(&self) -> Option<&CpuBackend> {
        self.net.cpu_backend()
    }

    pub fn has_dyn_head(&self) -> bool {
        self.net.has_dyn_head()
    }

    /// Runs `f` on the engine's thread pool (the alignment and statistics of a run).
    pub fn on_pool<R: Send>(&self, f: impl FnOnce() -> R + Send) -> R {
        self.network().on_pool(f)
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
        self.net.forward(img1, img2, opts)
    }

    /// The encoder alone on several preprocessed images `[1, 3, H, W]` in one stacked pass: each
    /// image's encoder tokens `[N, C]`, kept on the host, to be decoded in all its pairs by
    /// [`Self::run_encoded`] (a sequence encodes each image once, not once per pair).
    pub fn encode(&self, imgs: &[&HostTensor], cancel: Option<&AtomicBool>) -> Result<Vec<HostTensor>> {
        self.net.encode(imgs, cancel)
    }

    /// Decoder and heads on two views' encoder tokens from [`Self::encode`]: the prediction
    /// [`Self::run_inputs`] gives for the two views.
    pub fn run_encoded(&self, view1: ViewInput, enc1: &HostTensor, view2: ViewInput, enc2: &HostTensor, opts: &RunOptions) -> Result<Prediction> {
        let p = self.config().patch_size;
        let (g1, g2) = (view1.grid(p), view2.grid(p));
        let out = with_forward_options(opts, |f| self.net.decode_pair(enc1, g1, enc2, g2, f))?;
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
