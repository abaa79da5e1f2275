//! The frames of a sequence: image files given one by one, or a folder of them taken in file-name
//! order with a stride and a cap.

use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

/// File extensions read as frames (what the preprocessing decodes).
pub const IMAGE_EXTENSIONS: [&str; 6] = ["jpg", "jpeg", "png", "webp", "tif", "tiff"];

fn is_image(p: &Path) -> bool {
    p.is_file() && p.extension().and_then(|e| e.to_str()).is_some_and(|e| IMAGE_EXTENSIONS.contains(&e.to_ascii_lowercase().as_str()))
}

/// The image files of `dir` sorted by file name, every `stride`-th from the first, at most
/// `max_frames` of them.
pub fn list_frames(dir: &Path, stride: usize, max_frames: Option<usize>) -> Result<Vec<PathBuf>> {
    if stride == 0 {
        return Err(Error::invalid("--stride must be at least 1"));
    }
    let entries = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?;
    let mut files = Vec::new();
    for entry in entries {
        let path = entry.map_err(|e| Error::io(dir, e))?.path();
        if is_image(&path) {
            files.push(path);
        }
    }
    files.sort_by(|a, b| a.file_name().cmp(&b.file_name()));
    let mut picked: Vec<PathBuf> = files.into_iter().step_by(stride).collect();
    if let Some(m) = max_frames {
        picked.truncate(m);
    }
    if picked.len() < 2 {
        return Err(Error::file(
            dir,
            format!("has {} frame(s) to use ({}; need at least 2)", picked.len(), IMAGE_EXTENSIONS.join("/")),
        ));
    }
    Ok(picked)
}

/// A name for a frame's outputs: its file stem (`frame_<i>` when it has none).
pub fn frame_name(path: &Path, index: usize) -> String {
    path.file_stem().and_then(|s| s.to_str()).map_or_else(|| format!("frame_{index:04}"), str::to_string)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn folder_frames_sorted_strided_capped() {
        let dir = tempfile::tempdir().unwrap();
        for name in ["b.png", "a.jpg", "c.PNG", "d.txt", "e.webp", "f.tiff"] {
            std::fs::write(dir.path().join(name), b"x").unwrap();
        }
        std::fs::create_dir(dir.path().join("g.png")).unwrap();
        let names = |v: Vec<PathBuf>| v.iter().map(|p| p.file_name().unwrap().to_string_lossy().into_owned()).collect::<Vec<_>>();
        assert_eq!(names(list_frames(dir.path(), 1, None).unwrap()), ["a.jpg", "b.png", "c.PNG", "e.webp", "f.tiff"]);
        assert_eq!(names(list_frames(dir.path(), 2, None).unwrap()), ["a.jpg", "c.PNG", "f.tiff"]);
        assert_eq!(names(list_frames(dir.path(), 2, Some(2)).unwrap()), ["a.jpg", "c.PNG"]);
        let e = list_frames(dir.path(), 1, Some(1)).unwrap_err().to_string();
        assert!(e.contains("need at least 2"), "{e}");
        assert!(list_frames(dir.path(), 0, None).is_err());
        assert!(list_frames(&dir.path().join("missing"), 1, None).is_err());
    }
}
