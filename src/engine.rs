//! Picks a backend and runs the network on a pair: the one entry point shared by the CLI, the
//! app and the snapshot mode.

use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use crate::config::ModelConfig;
use crate::error::{Error, Result};
use crate::prediction::{Prediction, ViewInput};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum BackendChoice {
    /// A hardware GPU adapter if there is one, else `cpu`.
    #[default]
    Auto,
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

/// A loaded network on a chosen backend.
pub struct Engine {
    config: ModelConfig,
}

impl Engine {
    pub fn load(model_spec: &str, backend: BackendChoice) -> Result<Self> {
        let _ = backend;
        Err(Error::file(Path::new(model_spec), "the engine is not implemented yet"))
    }

    pub fn config(&self) -> &ModelConfig {
        &self.config
    }

    pub fn run_pair(&self, img1: &Path, img2: &Path, opts: &RunOptions) -> Result<Prediction> {
        let _ = (img1, img2, opts);
        Err(Error::invalid("the engine is not implemented yet"))
    }

    pub fn run_inputs(&self, view1: ViewInput, view2: ViewInput, opts: &RunOptions) -> Result<Prediction> {
        let _ = (view1, view2, opts);
        Err(Error::invalid("the engine is not implemented yet"))
    }
}
