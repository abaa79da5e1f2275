//! What a dropped or opened file is (an image, a checkpoint, an `infer` prediction, a synthetic
//! pair's ground truth, a `reconstruct` output, a folder of frames), decided from its extension and, for `.safetensors`, from the tensor
//! names in its header alone: the 8-byte header length and the JSON after it, never the data (a
//! ViT-L `model.safetensors` is 2.3 GB). The app's session runs this off the UI thread, since
//! even a header read can block on a slow or network file system.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::Path;

use crate::error::{Error, Result};
use crate::prediction::keys;

/// Extensions the app opens as images.
pub const IMAGE_EXTS: [&str; 6] = ["png", "jpg", "jpeg", "webp", "tif", "tiff"];

/// The largest header accepted (the `safetensors` crate's own limit).
pub const MAX_HEADER_BYTES: u64 = 100_000_000;

/// A tensor name only ground-truth files (`d2viz-gt`) have.
const GT_KEY: &str = "gt.depth1";

/// A tensor name only `scene.safetensors` files (`d2viz-scene`) have.
const SCENE_KEY: &str = "cam2world";

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FileKind {
    Image,
    /// A `.pth`, hub folder or weights `.safetensors`.
    Checkpoint,
    /// An `infer --out` file.
    Prediction,
    /// A synthetic pair's `gt.safetensors`.
    GroundTruth,
    /// A `d2viz reconstruct --out` folder, or its `scene.safetensors`, or a MonST3R demo folder.
    Scene,
    /// A folder of frames (images, no checkpoint files): a sequence to reconstruct.
    Frames,
}

/// The tensor names of a safetensors stream, reading its header only (`__metadata__` left out).
pub fn safetensors_names(mut r: impl Read, path: &Path) -> Result<Vec<String>> {
    let mut len = [0u8; 8];
    r.read_exact(&mut len).map_err(|e| Error::file(path, format!("not a safetensors file: no 8-byte header length ({e})")))?;
    let n = u64::from_le_bytes(len);
    if n > MAX_HEADER_BYTES {
        return Err(Error::file(path, format!("not a safetensors file: its header claims {n} bytes (at most {MAX_HEADER_BYTES})")));
    }
    // `take` + `read_to_end` grow the buffer as bytes come: a lying length allocates nothing.
    let mut header = Vec::new();
    r.take(n).read_to_end(&mut header).map_err(|e| Error::io(path, e))?;
    if header.len() as u64 != n {
        return Err(Error::file(path, format!("not a safetensors file: header of {n} bytes cut off after {}", header.len())));
    }
    let map: BTreeMap<String, serde::de::IgnoredAny> =
        serde_json::from_slice(&header).map_err(|e| Error::file(path, format!("not a safetensors file: header is not a JSON object of tensors ({e})")))?;
    Ok(map.into_keys().filter(|k| k != "__metadata__").collect())
}

/// What `path` is; an error names the file and why it is none of them.
pub fn classify(path: &Path) -> Result<FileKind> {
    let ext = path.extension().map(|e| e.to_string_lossy().to_lowercase()).unwrap_or_default();
    if IMAGE_EXTS.contains(&ext.as_str()) {
        return Ok(FileKind::Image);
    }
    if path.is_dir() {
        if path.join("scene.safetensors").is_file() || crate::scene::demo::is_demo_dir(path) {
            return Ok(FileKind::Scene);
        }
        let is_checkpoint = ["config.json", "model.safetensors", "pytorch_model.bin"].iter().any(|f| path.join(f).is_file());
        let has_images = std::fs::read_dir(path).map_err(|e| Error::io(path, e))?.filter_map(|e| e.ok()).any(|e| {
            let p = e.path();
            p.is_file() && p.extension().is_some_and(|x| IMAGE_EXTS.contains(&x.to_string_lossy().to_lowercase().as_str()))
        });
        return Ok(if has_images && !is_checkpoint { FileKind::Frames } else { FileKind::Checkpoint });
    }
    if ext == "pth" {
        return Ok(FileKind::Checkpoint);
    }
    if ext != "safetensors" {
        return Err(Error::file(path, "not an image, checkpoint or prediction file (expected .png/.jpg/.webp/.tif, .pth, .safetensors or a hub folder)"));
    }
    let f = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let names = safetensors_names(std::io::BufReader::new(f), path)?;
    Ok(if names.iter().any(|n| n == keys::PTS3D1) {
        FileKind::Prediction
    } else if names.iter().any(|n| n == GT_KEY) {
        FileKind::GroundTruth
    } else if names.iter().any(|n| n == SCENE_KEY) {
        FileKind::Scene
    } else {
        FileKind::Checkpoint
    })
}
