//! Checkpoint loading, real files unchanged: the original `.pth` (zip + pickle, or the legacy
//! pre-1.6 stream) and the hub layout (`model.safetensors` + `config.json`, or a model id in the
//! local Hugging Face cache).
//!
//! The result is a [`Checkpoint`]: the model config and a [`TensorStore`] of named f32 tensors
//! whose data stay in the file's memory map until a backend uploads them. Contiguous f32
//! tensors are borrowed straight from the map; other float types and strided views are
//! converted on access or at load. Tensors sharing a storage (the DPT `layer_rn.N` ↔
//! `layerN+1_rn` aliases) point at the same mapped bytes.
//!
//! Files: `pickle` (restricted unpickler), `pth` (torch.save containers and state dicts),
//! `hub` (safetensors, config.json, HF cache), `literal` + `model_config` (configs).

mod hub;
mod literal;
mod model_config;
mod pickle;
mod pth;

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use memmap2::Mmap;

use crate::config::ModelConfig;
use crate::error::{Error, Result};
use crate::tensor::{HostTensor, HostView};

pub use hub::HfCache;
pub use model_config::{config_from_ctor, config_from_json};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    /// `torch.save` archive (`args.model` ctor string + `model` state dict), zip or legacy.
    Pth,
    /// `model.safetensors` (or `pytorch_model.bin`) + `config.json`.
    Hub,
    /// Built in memory (random weights for `bench`, tests).
    Memory,
}

pub struct Checkpoint {
    /// The file or folder it came from (for a model id: its snapshot folder).
    pub source: PathBuf,
    pub format: Format,
    pub config: ModelConfig,
    pub tensors: TensorStore,
    /// One line each: inert placeholders for unknown pickle globals, ignored entries, ...
    pub warnings: Vec<String>,
}

/// Open a checkpoint: a `.pth` file, a hub folder, a `model.safetensors` beside its
/// `config.json`, or a hub model id (`naver/DUSt3R_ViTLarge_BaseDecoder_512_dpt`) found in the
/// local Hugging Face cache (`$HF_HUB_CACHE`, `$HF_HOME/hub`, `~/.cache/huggingface/hub`).
/// Nothing is downloaded.
pub fn open(spec: &str) -> Result<Checkpoint> {
    open_with(spec, HfCache::from_env().as_ref())
}

/// [`open`] with an explicit Hugging Face cache (None: model ids cannot be resolved).
pub fn open_with(spec: &str, cache: Option<&HfCache>) -> Result<Checkpoint> {
    let path = Path::new(spec);
    if path.is_dir() {
        return hub::open_dir(path);
    }
    if path.is_file() {
        return open_file(path);
    }
    if hub::is_model_id(spec) {
        let cache = cache.ok_or_else(|| {
            Error::file(path, "not a file or folder, and no Hugging Face cache to look it up in (set HF_HOME)")
        })?;
        return hub::open_dir(&cache.snapshot(spec)?);
    }
    Err(Error::file(
        path,
        "no such file or folder (expected a .pth, a hub folder, a model.safetensors or a model id like \
         naver/DUSt3R_ViTLarge_BaseDecoder_512_dpt)",
    ))
}

fn open_file(path: &Path) -> Result<Checkpoint> {
    let map = map_file(path)?;
    // A safetensors header length may begin with the byte a pickle begins with, so the
    // `.safetensors` name is trusted before the legacy-pickle sniff.
    let is_pth = pth::is_zip(&map) || (!hub::is_safetensors(path, &map) && pth::is_legacy(&map));
    if is_pth {
        let loaded = pth::read(path, map)?;
        let (config, tensors, warnings) = pth::checkpoint(path, &loaded)?;
        return Ok(Checkpoint { source: path.to_path_buf(), format: Format::Pth, config, tensors, warnings });
    }
    if hub::is_safetensors(path, &map) {
        return hub::open_safetensors(path, map);
    }
    Err(Error::file(path, "not a checkpoint: expected a torch.save .pth (zip or legacy) or a .safetensors file"))
}

/// The loaders on bytes already in memory, copied into an anonymous map (the fuzz targets).
/// `name` stands for the file in errors.
#[doc(hidden)]
pub mod in_memory {
    use super::*;

    fn anon_map(name: &Path, bytes: &[u8]) -> Result<Arc<Mmap>> {
        if bytes.is_empty() {
            return Err(Error::file(name, "empty file"));
        }
        let mut map = memmap2::MmapMut::map_anon(bytes.len()).map_err(|e| Error::io(name, e))?;
        map.copy_from_slice(bytes);
        Ok(Arc::new(map.make_read_only().map_err(|e| Error::io(name, e))?))
    }

    /// A `.pth` (zip or legacy stream) as [`open`] reads it.
    pub fn pth(name: &str, bytes: &[u8]) -> Result<Checkpoint> {
        let path = Path::new(name);
        let map = anon_map(path, bytes)?;
        let loaded = pth::read(path, map)?;
        let (config, tensors, warnings) = pth::checkpoint(path, &loaded)?;
        Ok(Checkpoint { source: path.to_path_buf(), format: Format::Pth, config, tensors, warnings })
    }

    /// A hub folder `name` holding `config_json` and `weights` (`model.safetensors`).
    pub fn hub(name: &str, config_json: &str, weights: &[u8]) -> Result<Checkpoint> {
        let dir = Path::new(name);
        hub::from_parts(dir, config_json, anon_map(&dir.join("model.safetensors"), weights)?)
    }
}

/// Memory-map a whole file read-only.
fn map_file(path: &Path) -> Result<Arc<Mmap>> {
    let file = File::open(path).map_err(|e| Error::io(path, e))?;
    let len = file.metadata().map_err(|e| Error::io(path, e))?.len();
    if len == 0 {
        return Err(Error::file(path, "empty file"));
    }
    // SAFETY: the map is read-only and we never hand out mutable access. As with every
    // memory-mapped loader (safetensors, candle), another process truncating or rewriting the
    // file while it is open is outside what we can guard against.
    let map = unsafe { Mmap::map(&file) }.map_err(|e| Error::io(path, e))?;
    Ok(Arc::new(map))
}

/// Named tensors of a checkpoint, exactly the file's keys. Lookups by key; aliases
/// (`layer_rn.N` ↔ `layerN+1_rn`) and a missing `dec_blocks2.*` are resolved by the model.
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

    /// Keys and tensors in key order.
    pub fn iter(&self) -> impl Iterator<Item = (&str, &StoredTensor)> {
        self.tensors.iter().map(|(k, t)| (k.as_str(), t))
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

    /// [`Self::insert`] that copies `key` only when it is new (a hostile pickle can list one
    /// huge memoised key many times).
    pub fn set(&mut self, key: &str, t: StoredTensor) {
        match self.tensors.get_mut(key) {
            Some(slot) => *slot = t,
            None => self.insert(key, t),
        }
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
    /// Contiguous elements inside a file's memory map, in the file's element type.
    Mapped(Mapped),
}

#[derive(Clone)]
struct Mapped {
    map: Arc<Mmap>,
    /// Byte offset of the first element.
    start: usize,
    numel: usize,
    dtype: Dtype,
    big_endian: bool,
}

/// Floating-point element types we serve (as f32).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Dtype {
    F32,
    F16,
    BF16,
    F64,
}

impl Dtype {
    pub(crate) fn size(self) -> usize {
        match self {
            Dtype::F32 => 4,
            Dtype::F16 | Dtype::BF16 => 2,
            Dtype::F64 => 8,
        }
    }

    fn name(self) -> &'static str {
        match self {
            Dtype::F32 => "f32",
            Dtype::F16 => "f16",
            Dtype::BF16 => "bf16",
            Dtype::F64 => "f64",
        }
    }

    /// One element from its bytes (`bytes.len() == self.size()`).
    pub(crate) fn decode(self, bytes: &[u8], big_endian: bool) -> f32 {
        let mut b = [0u8; 8];
        b[..bytes.len()].copy_from_slice(bytes);
        if big_endian {
            b[..bytes.len()].reverse();
        }
        match self {
            Dtype::F32 => f32::from_le_bytes([b[0], b[1], b[2], b[3]]),
            Dtype::F16 => half::f16::from_le_bytes([b[0], b[1]]).to_f32(),
            Dtype::BF16 => half::bf16::from_le_bytes([b[0], b[1]]).to_f32(),
            Dtype::F64 => f64::from_le_bytes(b) as f32,
        }
    }
}

impl StoredTensor {
    pub fn owned(t: HostTensor) -> Self {
        Self { shape: t.shape, data: TensorData::Owned(Arc::new(t.data)) }
    }

    /// `numel` elements of `dtype` at byte `start` of `map`; errors (as a message) when that
    /// range or the shape does not fit.
    pub(crate) fn mapped(
        shape: Vec<usize>,
        map: Arc<Mmap>,
        start: usize,
        dtype: Dtype,
        big_endian: bool,
    ) -> std::result::Result<Self, String> {
        let numel = crate::tensor::checked_numel(&shape).map_err(|e| e.to_string())?;
        let end = numel.checked_mul(dtype.size()).and_then(|n| n.checked_add(start));
        if end.is_none_or(|end| end > map.len()) {
            return Err(format!("{numel} {} elements at byte {start} run past the end of the file", dtype.name()));
        }
        Ok(Self { shape, data: TensorData::Mapped(Mapped { map, start, numel, dtype, big_endian }) })
    }

    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    /// Whether the values still live in the file's memory map (not copied at load).
    pub fn is_mapped(&self) -> bool {
        matches!(self.data, TensorData::Mapped(_))
    }

    /// The element type in the file (`f32`, `f16`, `bf16`, `f64`); values are always f32.
    pub fn file_dtype(&self) -> &'static str {
        match &self.data {
            TensorData::Owned(_) => Dtype::F32.name(),
            TensorData::Mapped(m) => m.dtype.name(),
        }
    }

    /// The values as f32, borrowed from the map when the layout allows, converted otherwise.
    pub fn values(&self) -> Cow<'_, [f32]> {
        match &self.data {
            TensorData::Owned(v) => Cow::Borrowed(v.as_slice()),
            TensorData::Mapped(m) => {
                let bytes = &m.map[m.start..m.start + m.numel * m.dtype.size()];
                let native = m.big_endian == cfg!(target_endian = "big");
                if m.dtype == Dtype::F32
                    && native
                    && let Ok(values) = bytemuck::try_cast_slice(bytes)
                {
                    return Cow::Borrowed(values);
                }
                let size = m.dtype.size();
                Cow::Owned(bytes.chunks_exact(size).map(|b| m.dtype.decode(b, m.big_endian)).collect())
            }
        }
    }

    /// Run `f` on a borrowed view (no copy when the data is already f32 and aligned).
    pub fn with_view<R>(&self, f: impl FnOnce(HostView<'_>) -> R) -> R {
        let values = self.values();
        f(HostView { shape: &self.shape, data: &values })
    }
}
