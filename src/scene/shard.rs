//! Datasets beyond one machine: `--shard K/N` takes items K, K+N, K+2N, … (K from 0), so N
//! independent workers — a Slurm array job, Ray tasks, a Kubernetes indexed Job — split a list
//! with no coordination; finished outputs are recognised by their manifest and skipped, and
//! every file is written under a temporary name and renamed.

use std::path::{Path, PathBuf};
use std::str::FromStr;

use crate::error::{Error, Result};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shard {
    pub index: usize,
    pub count: usize,
}

impl FromStr for Shard {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        let bad = || Error::invalid(format!("--shard `{s}`: expected K/N with 0 ≤ K < N (e.g. 0/4)"));
        let (k, n) = s.split_once('/').ok_or_else(bad)?;
        let (index, count) = (k.trim().parse::<usize>().map_err(|_| bad())?, n.trim().parse::<usize>().map_err(|_| bad())?);
        if count == 0 || index >= count {
            return Err(bad());
        }
        Ok(Self { index, count })
    }
}

impl Shard {
    pub fn all() -> Self {
        Self { index: 0, count: 1 }
    }

    pub fn takes(&self, item: usize) -> bool {
        item % self.count == self.index
    }

    /// The items of a list this shard takes, with their positions in the list.
    pub fn select<T>(&self, items: Vec<T>) -> Vec<(usize, T)> {
        items.into_iter().enumerate().filter(|(k, _)| self.takes(*k)).collect()
    }
}

/// A `--list` file: one sequence folder per line (blank lines and `#` comments skipped), relative
/// paths taken from the list file's folder.
pub fn read_list(path: &Path) -> Result<Vec<PathBuf>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let base = path.parent().unwrap_or(Path::new(""));
    let items: Vec<PathBuf> = text
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
        .map(|l| {
            let p = PathBuf::from(l);
            if p.is_absolute() { p } else { base.join(p) }
        })
        .collect();
    if items.is_empty() {
        return Err(Error::file(path, "lists no sequence folders"));
    }
    Ok(items)
}

/// Output folder names for a list of sequence folders: each folder's path below the deepest
/// folder that holds all their parents (`data/a/rgb`, `data/b/rgb` → `a/rgb`, `b/rgb`), so the
/// outputs mirror the dataset's layout and every worker derives the same names.
pub fn output_names(items: &[PathBuf]) -> Vec<PathBuf> {
    let parts: Vec<Vec<std::ffi::OsString>> = items
        .iter()
        .map(|p| p.components().filter(|c| !matches!(c, std::path::Component::CurDir)).map(|c| c.as_os_str().to_owned()).collect())
        .collect();
    let mut common = parts.iter().map(|p| p.len().saturating_sub(1)).min().unwrap_or(0);
    for p in &parts[1..] {
        common = common.min(p.iter().zip(&parts[0]).take_while(|(a, b)| a == b).count());
    }
    parts.iter().map(|p| p[common..].iter().collect::<PathBuf>()).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_split_a_list_into_disjoint_covering_parts() {
        let s: Shard = "1/3".parse().unwrap();
        assert_eq!(s.select((0..8).collect()), vec![(1, 1), (4, 4), (7, 7)]);
        let mut all: Vec<usize> = (0..3).flat_map(|k| Shard { index: k, count: 3 }.select((0..8).collect::<Vec<usize>>())).map(|x| x.1).collect();
        all.sort();
        assert_eq!(all, (0..8).collect::<Vec<_>>());
        for bad in ["3/3", "1", "a/2", "0/0", "-1/2"] {
            assert!(bad.parse::<Shard>().is_err(), "{bad}");
        }
    }

    #[test]
    fn output_names_mirror_the_dataset() {
        let p = |v: &[&str]| v.iter().map(PathBuf::from).collect::<Vec<_>>();
        assert_eq!(output_names(&p(&["/d/x/rgb", "/d/y/rgb"])), p(&["x/rgb", "y/rgb"]));
        assert_eq!(output_names(&p(&["/d/s1", "/d/s2"])), p(&["s1", "s2"]));
        assert_eq!(output_names(&p(&["/d/s1"])), p(&["s1"]));
        assert_eq!(output_names(&p(&["d/a/s1", "d/b/c/s2"])), p(&["a/s1", "b/c/s2"]));
    }

    #[test]
    fn list_files_resolve_relative_paths_from_their_folder() {
        let dir = tempfile::tempdir().unwrap();
        let list = dir.path().join("list.txt");
        std::fs::write(&list, "# sequences\nseq_a\n\n/abs/seq_b\n").unwrap();
        assert_eq!(read_list(&list).unwrap(), vec![dir.path().join("seq_a"), PathBuf::from("/abs/seq_b")]);
        std::fs::write(&list, "# nothing\n").unwrap();
        assert!(read_list(&list).unwrap_err().to_string().contains("no sequence"));
    }
}
