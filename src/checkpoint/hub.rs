//! The Hugging Face hub layout written by `PyTorchModelHubMixin.save_pretrained`: a folder with
//! `config.json` (the `__init__` kwargs) and `model.safetensors` (or an older
//! `pytorch_model.bin`), found directly or by model id in the local cache
//! (`models--owner--name/snapshots/<revision>/`). Nothing is downloaded.

use std::ffi::OsString;
use std::fs;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use memmap2::Mmap;
use safetensors::{Dtype as StDtype, SafeTensors};

use super::{Checkpoint, Dtype, Format, StoredTensor, TensorStore, config_from_json, map_file, pth};
use crate::error::{Error, Result};

const CONFIG: &str = "config.json";
const WEIGHTS: &str = "model.safetensors";
const TORCH_WEIGHTS: &str = "pytorch_model.bin";
/// config.json files are a few hundred bytes; this only stops a wrong file being slurped.
const MAX_CONFIG_BYTES: u64 = 1 << 20;

/// Where the local Hugging Face hub cache is, and which setting said so (for messages).
#[derive(Clone, Debug, PartialEq)]
pub struct HfCache {
    pub dir: PathBuf,
    pub origin: String,
}

impl HfCache {
    /// The cache of this process's environment, as `huggingface_hub` finds it.
    pub fn from_env() -> Option<Self> {
        Self::from_vars(|name| std::env::var_os(name))
    }

    /// The cache for an environment given as a lookup: `$HF_HUB_CACHE` (or the older
    /// `$HUGGINGFACE_HUB_CACHE`), else `$HF_HOME/hub`, else `$XDG_CACHE_HOME/huggingface/hub`,
    /// else `~/.cache/huggingface/hub`.
    pub fn from_vars(var: impl Fn(&str) -> Option<OsString>) -> Option<Self> {
        let var = |name: &str| var(name).filter(|v| !v.is_empty()).map(PathBuf::from);
        for name in ["HF_HUB_CACHE", "HUGGINGFACE_HUB_CACHE"] {
            if let Some(dir) = var(name) {
                return Some(Self { dir, origin: format!("${name}") });
            }
        }
        if let Some(home) = var("HF_HOME") {
            return Some(Self { dir: home.join("hub"), origin: "$HF_HOME/hub".into() });
        }
        if let Some(xdg) = var("XDG_CACHE_HOME") {
            return Some(Self {
                dir: xdg.join("huggingface").join("hub"),
                origin: "$XDG_CACHE_HOME/huggingface/hub".into(),
            });
        }
        let home = var("HOME").or_else(|| var("USERPROFILE"))?;
        Some(Self {
            dir: home.join(".cache").join("huggingface").join("hub"),
            origin: "~/.cache/huggingface/hub".into(),
        })
    }

    pub fn at(dir: impl Into<PathBuf>) -> Self {
        Self { dir: dir.into(), origin: "the given cache folder".into() }
    }

    /// The snapshot folder of `owner/name`: the revision `refs/main` names if it is there,
    /// else the only (or newest) snapshot.
    pub fn snapshot(&self, model_id: &str) -> Result<PathBuf> {
        let repo = self.dir.join(format!("models--{}", model_id.replace('/', "--")));
        let missing = |what: &str| {
            Error::file(
                &repo,
                format!(
                    "model `{model_id}` {what} in the local Hugging Face cache ({}); downloading is off: \
                     run `huggingface-cli download {model_id}`, or put config.json and model.safetensors in \
                     {}/snapshots/<revision>/, or pass a .pth file or folder",
                    self.origin,
                    repo.display()
                ),
            )
        };
        let snapshots = repo.join("snapshots");
        if !snapshots.is_dir() {
            return Err(missing("is not"));
        }
        if let Ok(rev) = fs::read_to_string(repo.join("refs").join("main")) {
            let dir = snapshots.join(rev.trim());
            if !rev.trim().is_empty() && dir.is_dir() {
                return Ok(dir);
            }
        }
        let mut dirs: Vec<(std::time::SystemTime, PathBuf)> = fs::read_dir(&snapshots)
            .map_err(|e| Error::io(&snapshots, e))?
            .filter_map(|entry| {
                let entry = entry.ok()?;
                let meta = fs::metadata(entry.path()).ok()?;
                meta.is_dir().then(|| (meta.modified().unwrap_or(std::time::UNIX_EPOCH), entry.path()))
            })
            .collect();
        dirs.sort();
        dirs.pop().map(|(_, dir)| dir).ok_or_else(|| missing("has no snapshot"))
    }
}

/// `owner/name` as the hub spells repository ids (a path that does not exist on disk).
pub(super) fn is_model_id(spec: &str) -> bool {
    let ok = |part: &str| {
        !part.is_empty()
            && !part.starts_with('.')
            && !part.contains("..")
            && part.chars().all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c))
    };
    matches!(spec.split_once('/'), Some((owner, name)) if ok(owner) && ok(name))
}

/// A folder: the hub layout, or one `.pth` file inside it.
pub(super) fn open_dir(dir: &Path) -> Result<Checkpoint> {
    let config = dir.join(CONFIG);
    if config.is_file() {
        if dir.join(WEIGHTS).is_file() {
            let map = map_file(&dir.join(WEIGHTS))?;
            return load_safetensors(dir, &dir.join(WEIGHTS), map, &config);
        }
        if dir.join(TORCH_WEIGHTS).is_file() {
            return load_torch_weights(dir, &config);
        }
        if dir.join("model.safetensors.index.json").is_file() {
            return Err(Error::file(dir, "sharded safetensors (model.safetensors.index.json) are not supported"));
        }
    }
    let pths: Vec<PathBuf> = fs::read_dir(dir)
        .map_err(|e| Error::io(dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file() && p.extension().is_some_and(|x| x == "pth"))
        .collect();
    match pths.as_slice() {
        [one] => super::open_file(one),
        _ => Err(Error::file(
            dir,
            format!(
                "not a checkpoint folder: expected {CONFIG} with {WEIGHTS} (hub layout) or a single .pth file, found {}",
                if pths.is_empty() { "neither".to_string() } else { format!("{} .pth files", pths.len()) }
            ),
        )),
    }
}

/// A `.safetensors` file (name or header says so); its config.json must sit beside it.
pub(super) fn is_safetensors(path: &Path, map: &[u8]) -> bool {
    if path.extension().is_some_and(|x| x == "safetensors") {
        return true;
    }
    // 8-byte little-endian header length, then the JSON header
    let header_fits = map
        .get(..8)
        .and_then(|b| b.try_into().ok())
        .map(u64::from_le_bytes)
        .is_some_and(|n| n.checked_add(8).is_some_and(|end| end <= map.len() as u64));
    header_fits && map.get(8) == Some(&b'{')
}

pub(super) fn open_safetensors(path: &Path, map: Arc<Mmap>) -> Result<Checkpoint> {
    let dir = path.parent().unwrap_or(Path::new("."));
    let config = dir.join(CONFIG);
    if !config.is_file() {
        return Err(Error::file(
            path,
            format!("no {CONFIG} beside it in {} (the hub layout keeps the model config there)", dir.display()),
        ));
    }
    load_safetensors(path, path, map, &config)
}

fn read_config(path: &Path) -> Result<(crate::config::ModelConfig, Vec<String>)> {
    let len = fs::metadata(path).map_err(|e| Error::io(path, e))?.len();
    if len > MAX_CONFIG_BYTES {
        return Err(Error::file(path, format!("{len} bytes: too large for a model config")));
    }
    let text = fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    config_from_json(&text).map_err(|e| match e {
        Error::Config(msg) => Error::Config(format!("{}: {msg}", path.display())),
        other => other,
    })
}

fn load_safetensors(source: &Path, file: &Path, map: Arc<Mmap>, config: &Path) -> Result<Checkpoint> {
    let config = read_config(config)?;
    weights_with_config(source, file, map, config)
}

/// The hub layout from a `config.json` text and a mapped `model.safetensors` (fuzzing: both in
/// memory); `source` names them in errors.
pub(super) fn from_parts(source: &Path, config_json: &str, map: Arc<Mmap>) -> Result<Checkpoint> {
    let config = config_from_json(config_json).map_err(|e| match e {
        Error::Config(msg) => Error::Config(format!("{}: {msg}", source.join(CONFIG).display())),
        other => other,
    })?;
    weights_with_config(source, &source.join(WEIGHTS), map, config)
}

fn weights_with_config(
    source: &Path,
    file: &Path,
    map: Arc<Mmap>,
    (config, mut warnings): (crate::config::ModelConfig, Vec<String>),
) -> Result<Checkpoint> {
    let (header_len, metadata) = SafeTensors::read_metadata(&map)
        .map_err(|e| Error::file(file, format!("not a valid safetensors file ({e})")))?;
    let data_start = 8 + header_len;
    let mut tensors = TensorStore::default();
    for (name, info) in metadata.tensors() {
        let dtype = match info.dtype {
            StDtype::F32 => Dtype::F32,
            StDtype::F16 => Dtype::F16,
            StDtype::BF16 => Dtype::BF16,
            StDtype::F64 => Dtype::F64,
            StDtype::BOOL
            | StDtype::U8
            | StDtype::I8
            | StDtype::I16
            | StDtype::U16
            | StDtype::I32
            | StDtype::U32
            | StDtype::I64
            | StDtype::U64 => {
                warnings.push(format!(
                    "key `{name}`: {:?} tensor skipped (the network reads floating-point weights only)",
                    info.dtype
                ));
                continue;
            }
            other => return Err(Error::file(file, format!("key `{name}`: unsupported dtype {other:?}"))),
        };
        let stored =
            StoredTensor::mapped(info.shape.clone(), map.clone(), data_start + info.data_offsets.0, dtype, false)
                .map_err(|e| Error::file(file, format!("key `{name}`: {e}")))?;
        tensors.insert(name, stored);
    }
    Ok(Checkpoint { source: source.to_path_buf(), format: Format::Hub, config, tensors, warnings })
}

fn load_torch_weights(dir: &Path, config: &Path) -> Result<Checkpoint> {
    let (config, mut warnings) = read_config(config)?;
    let file = dir.join(TORCH_WEIGHTS);
    let map = map_file(&file)?;
    if !pth::is_zip(&map) && !pth::is_legacy(&map) {
        return Err(Error::file(&file, "not a torch.save file"));
    }
    let loaded = pth::read(&file, map)?;
    let (tensors, more) = pth::bare_state_dict(&file, &loaded)?;
    warnings.extend(more);
    Ok(Checkpoint { source: dir.to_path_buf(), format: Format::Hub, config, tensors, warnings })
}
