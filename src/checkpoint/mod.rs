//! Checkpoint loading, real files unchanged: the original `.pth` (zip + pickle) and the hub
//! layout (`model.safetensors` + `config.json`, or a model id in the local Hugging Face cache).
//!
//! The result is a [`Checkpoint`]: the model config and a [`TensorStore`] of named f32 tensors
//! whose data stay in the file's memory map until a backend uploads them.

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::config::ModelConfig;
use crate::error::{Error, Result};
use crate::tensor::{HostTensor, HostView};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    /// `torch.save` zip archive (`args.model` ctor string + `model` state dict).
    Pth,
    /// `model.safetensors` + `config.json`.
    Hub,
    /// Built in memory (random weights for `bench`, tests).
    Memory,
}

pub struct Checkpoint {
    /// The file or folder it came from.
    pub source: PathBuf,
    pub format: Format,
    pub config: ModelConfig,
    pub tensors: TensorStore,
    /// One line each: inert placeholders for unknown pickle globals, ignored entries, ...
    pub warnings: Vec<String>,
}

/// Open a checkpoint: a `.pth` file, a hub folder, a `model.safetensors` beside its
/// `config.json`, or a hub model id (`naver/DUSt3R_ViTLarge_BaseDecoder_512_dpt`) found in the
/// local Hugging Face cache.
pub fn open(spec: &str) -> Result<Checkpoint> {
    Err(Error::file(Path::new(spec), "checkpoint loading is not implemented yet"))
}

/// Named tensors of a checkpoint. Lookups by key; aliases (`layer_rn.N` ↔ `layerN+1_rn`) are
/// resolved by the model, which asks for either name.
#[derive(Default)]
pub struct TensorStore {
    tensors: BTreeMap<String, StoredTensor>,
}

impl TensorStore {
    pub fn get(&self, key: &str) -> Option<&StoredTensor> {
        self.tensors.get(key)
    }

    pub fn contains(&self, key: &str) -> bool {
        self.tensors.contains_key(key)
    }

    pub fn keys(&self) -> impl Iterator<Item = &str> {
        self.tensors.keys().map(String::as_str)
    }

    pub fn len(&self) -> usize {
        self.tensors.len()
    }

    pub fn is_empty(&self) -> bool {
        self.tensors.is_empty()
    }

    pub fn insert(&mut self, key: impl Into<String>, t: StoredTensor) {
        self.tensors.insert(key.into(), t);
    }

    pub fn insert_owned(&mut self, key: impl Into<String>, t: HostTensor) {
        self.insert(key, StoredTensor::owned(t));
    }
}

/// One tensor: its shape and where its f32 values are.
#[derive(Clone)]
pub struct StoredTensor {
    shape: Vec<usize>,
    data: TensorData,
}

#[derive(Clone)]
enum TensorData {
    Owned(Arc<Vec<f32>>),
}

impl StoredTensor {
    pub fn owned(t: HostTensor) -> Self {
        Self { shape: t.shape, data: TensorData::Owned(Arc::new(t.data)) }
    }

    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    /// The values as f32, borrowed from the map when the layout allows, converted otherwise.
    pub fn values(&self) -> Cow<'_, [f32]> {
        match &self.data {
            TensorData::Owned(v) => Cow::Borrowed(v.as_slice()),
        }
    }

    /// Run `f` on a borrowed view (no copy when the data is already f32 and aligned).
    pub fn with_view<R>(&self, f: impl FnOnce(HostView<'_>) -> R) -> R {
        let values = self.values();
        f(HostView { shape: &self.shape, data: &values })
    }
}
