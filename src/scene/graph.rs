//! Scene graphs: which ordered image pairs a sequence runs through the network, as upstream
//! `make_pairs(imgs, scene_graph, symmetrize=True)`.
//!
//! * `complete`: every unordered pair;
//! * `swin[-K][-noncyclic]`: each image with its next K (default 3), wrapping around unless
//!   `noncyclic`;
//! * `logwin[-K][-noncyclic]`: offsets 1, 2, 4, … 2^(K−1) on both sides (default K 3);
//! * `oneref[-R]`: image R (default 0) with every other image.
//!
//! Every pair is then added in both orders. An edge `(i, j)` means view 1 = image i, view 2 =
//! image j. The order of the list is deterministic (unordered pairs sorted, then the swapped
//! copies in the same order), so runs and their outputs repeat exactly.

use std::fmt;
use std::str::FromStr;

use crate::error::{Error, Result};

/// A scene graph by name (`complete`, `swin-3`, `swin-5-noncyclic`, `logwin-3`, `oneref-0`, …).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum SceneGraph {
    #[default]
    Complete,
    SlidingWindow { size: usize, cyclic: bool },
    LogWindow { size: usize, cyclic: bool },
    OneRef { reference: usize },
}

impl FromStr for SceneGraph {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        let bad = |why: &str| Error::invalid(format!("scene graph `{s}`: {why} (expected complete, swin-K[-noncyclic], logwin-K[-noncyclic] or oneref-I)"));
        let parts: Vec<&str> = s.trim().split('-').collect();
        let window = |parts: &[&str]| -> Result<(usize, bool)> {
            let (cyclic, rest) = match parts.last() {
                Some(&"noncyclic") => (false, &parts[..parts.len() - 1]),
                _ => (true, parts),
            };
            let size = match rest {
                [] => 3,
                [k] => k.parse::<usize>().map_err(|_| bad(&format!("`{k}` is not a window size")))?,
                _ => return Err(bad("too many parts")),
            };
            if size == 0 {
                return Err(bad("the window size must be at least 1"));
            }
            Ok((size, cyclic))
        };
        match parts[..] {
            ["complete"] => Ok(SceneGraph::Complete),
            ["swin", ref rest @ ..] => window(rest).map(|(size, cyclic)| SceneGraph::SlidingWindow { size, cyclic }),
            ["logwin", ref rest @ ..] => window(rest).map(|(size, cyclic)| SceneGraph::LogWindow { size, cyclic }),
            ["oneref"] => Ok(SceneGraph::OneRef { reference: 0 }),
            ["oneref", r] => r.parse().map(|reference| SceneGraph::OneRef { reference }).map_err(|_| bad(&format!("`{r}` is not an image index"))),
            _ => Err(bad("unknown name")),
        }
    }
}

impl fmt::Display for SceneGraph {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let suffix = |cyclic: bool| if cyclic { "" } else { "-noncyclic" };
        match self {
            SceneGraph::Complete => write!(f, "complete"),
            SceneGraph::SlidingWindow { size, cyclic } => write!(f, "swin-{size}{}", suffix(*cyclic)),
            SceneGraph::LogWindow { size, cyclic } => write!(f, "logwin-{size}{}", suffix(*cyclic)),
            SceneGraph::OneRef { reference } => write!(f, "oneref-{reference}"),
        }
    }
}

impl SceneGraph {
    /// The ordered pairs `(view1, view2)` for `n` images, both orders of every unordered pair.
    pub fn pairs(&self, n: usize) -> Result<Vec<(usize, usize)>> {
        if n < 2 {
            return Err(Error::invalid(format!("a sequence needs at least 2 images, got {n}")));
        }
        let mut undirected = std::collections::BTreeSet::new();
        let mut add = |a: usize, b: usize| {
            if a != b {
                undirected.insert((a.min(b), a.max(b)));
            }
        };
        match *self {
            SceneGraph::Complete => (0..n).for_each(|i| (0..i).for_each(|j| add(i, j))),
            SceneGraph::SlidingWindow { size, cyclic } => {
                for i in 0..n {
                    for k in 1..=size {
                        let j = i + k;
                        if cyclic {
                            add(i, j % n);
                        } else if j < n {
                            add(i, j);
                        }
                    }
                }
            }
            SceneGraph::LogWindow { size, cyclic } => {
                for i in 0..n as i64 {
                    for off in (0..size.min(62)).map(|k| 1i64 << k) {
                        for j in [i - off, i + off] {
                            let j = if cyclic { j.rem_euclid(n as i64) } else { j };
                            if (0..n as i64).contains(&j) {
                                add(i as usize, j as usize);
                            }
                        }
                    }
                }
            }
            SceneGraph::OneRef { reference } => {
                if reference >= n {
                    return Err(Error::invalid(format!("scene graph oneref-{reference}: there are only {n} images (0..{})", n - 1)));
                }
                (0..n).for_each(|j| add(reference, j));
            }
        }
        let mut pairs: Vec<(usize, usize)> = undirected.iter().copied().collect();
        pairs.extend(undirected.iter().map(|&(a, b)| (b, a)));
        Ok(pairs)
    }
}

/// The consecutive ordered pairs `(k, k+1)` and `(k+1, k)` of `n` frames, which the dynamic
/// analysis needs, in the order they appear in `pairs` or appended when missing.
pub fn with_consecutive(pairs: &[(usize, usize)], n: usize) -> Vec<(usize, usize)> {
    let mut out = pairs.to_vec();
    for k in 0..n.saturating_sub(1) {
        for p in [(k, k + 1), (k + 1, k)] {
            if !out.contains(&p) {
                out.push(p);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn undirected(g: &str, n: usize) -> Vec<(usize, usize)> {
        let p = g.parse::<SceneGraph>().unwrap().pairs(n).unwrap();
        let half = p.len() / 2;
        // The second half is the first swapped.
        assert!(p[..half].iter().zip(&p[half..]).all(|(a, b)| (a.1, a.0) == *b), "{g}: not symmetrised");
        p[..half].to_vec()
    }

    #[test]
    fn graphs_match_upstream_make_pairs() {
        assert_eq!(undirected("complete", 4).len(), 6);
        // swin-2 cyclic on 5: i with i+1 and i+2 mod 5 covers all 10 pairs.
        assert_eq!(undirected("swin-2", 5), undirected("complete", 5));
        assert_eq!(undirected("swin-1", 4), vec![(0, 1), (0, 3), (1, 2), (2, 3)]);
        assert_eq!(undirected("swin-2-noncyclic", 5), vec![(0, 1), (0, 2), (1, 2), (1, 3), (2, 3), (2, 4), (3, 4)]);
        // Default window 3; on 3 images the cyclic window only sees each pair once.
        assert_eq!(undirected("swin", 3), vec![(0, 1), (0, 2), (1, 2)]);
        assert_eq!(undirected("logwin-2-noncyclic", 6), vec![(0, 1), (0, 2), (1, 2), (1, 3), (2, 3), (2, 4), (3, 4), (3, 5), (4, 5)]);
        assert_eq!(undirected("oneref-2", 4), vec![(0, 2), (1, 2), (2, 3)]);
        assert_eq!(undirected("oneref", 3), vec![(0, 1), (0, 2)]);
    }

    #[test]
    fn bad_names_say_why() {
        for (g, needle) in [("swin-x", "`x` is not a window size"), ("star", "unknown name"), ("swin-0", "at least 1")] {
            let e = g.parse::<SceneGraph>().unwrap_err().to_string();
            assert!(e.contains(needle), "{g}: {e}");
        }
        let e = "oneref-5".parse::<SceneGraph>().unwrap().pairs(3).unwrap_err().to_string();
        assert!(e.contains("only 3 images"), "{e}");
        assert!(SceneGraph::Complete.pairs(1).is_err());
    }

    #[test]
    fn names_round_trip() {
        for g in ["complete", "swin-3", "swin-5-noncyclic", "logwin-4", "logwin-2-noncyclic", "oneref-1"] {
            assert_eq!(g.parse::<SceneGraph>().unwrap().to_string(), g);
        }
    }

    #[test]
    fn consecutive_pairs_are_added_once() {
        let p = "oneref-0".parse::<SceneGraph>().unwrap().pairs(3).unwrap();
        let all = with_consecutive(&p, 3);
        assert_eq!(&all[..p.len()], &p[..]);
        assert_eq!(&all[p.len()..], &[(1, 2), (2, 1)]);
    }
}
