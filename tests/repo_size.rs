//! The tracked tree stays under 48 MiB: the GPU machines take a checkout of at most 64 MiB
//! including a compressed release binary and Mesa's Vulkan loader (issue 8 item 14). Sizes are
//! those of `git ls-files` (history does not count); without git (a source tarball) every file
//! outside the ignored build and output folders is counted, which can only count more.

use std::path::{Path, PathBuf};
use std::process::Command;

const LIMIT: u64 = 48 << 20;

fn tracked(root: &Path) -> Option<Vec<PathBuf>> {
    let out = Command::new("git").arg("-C").arg(root).args(["ls-files", "-z"]).output().ok()?;
    if !out.status.success() {
        return None;
    }
    Some(out.stdout.split(|&b| b == 0).filter(|p| !p.is_empty()).map(|p| root.join(String::from_utf8_lossy(p).as_ref())).collect())
}

fn walk(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).into_iter().flatten().flatten() {
        let path = entry.path();
        let name = entry.file_name();
        if [".git", "target", "out", ".gl", ".whl"].iter().any(|n| name == *n) {
            continue;
        }
        if path.is_dir() { walk(&path, out) } else { out.push(path) }
    }
}

#[test]
fn tracked_tree_is_under_48_mib() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let files = tracked(root).unwrap_or_else(|| {
        let mut all = Vec::new();
        walk(root, &mut all);
        all
    });
    // a file deleted in the work tree but still tracked counts as nothing
    let mut sizes: Vec<(u64, &PathBuf)> = files.iter().map(|p| (std::fs::metadata(p).map_or(0, |m| m.len()), p)).collect();
    let total: u64 = sizes.iter().map(|(s, _)| s).sum();
    sizes.sort_by(|a, b| b.0.cmp(&a.0));
    let largest: Vec<String> = sizes.iter().take(8).map(|(s, p)| format!("{} {}", s >> 10, p.strip_prefix(root).unwrap_or(p).display())).collect();
    eprintln!("tracked tree: {} files, {:.1} MiB", files.len(), total as f64 / (1 << 20) as f64);
    assert!(files.len() > 100, "only {} files found", files.len());
    assert!(total < LIMIT, "the tracked tree is {:.1} MiB, over 48 MiB; largest files (KiB): {largest:#?}", total as f64 / (1 << 20) as f64);
}
