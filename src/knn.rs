//! Nearest neighbours in 3D (Euclidean), on a k-d tree from the `kiddo` crate: the app's
//! correspondences and the dynamic-scene pointmap flow share it.
//!
//! [`PointIndex`] indexes the finite points of a slice (optionally only those a mask keeps) and
//! answers nearest-point queries with the **original slice index**. [`reciprocal_matches`] gives
//! the mutual nearest neighbours of two point sets, as upstream `find_reciprocal_matches` does
//! for correspondences between two pointmaps expressed in one frame.
//!
//! Ties (two points at exactly the same distance) resolve to whichever the tree visits first.

use kiddo::{ImmutableKdTree, SquaredEuclidean};

/// A point set ready for nearest-neighbour queries.
pub struct PointIndex {
    tree: Option<ImmutableKdTree<f32, 3>>,
    /// Tree item → index in the slice the index was built from.
    ids: Vec<u32>,
}

/// A nearest-neighbour answer: the index in the indexed slice and the squared distance.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Neighbour {
    pub index: usize,
    pub dist_sq: f32,
}

/// Points the tree can hold: finite, and away from `f32::MAX`, which the tree reserves.
fn indexable(p: &[f32; 3]) -> bool {
    p.iter().all(|v| v.is_finite() && v.abs() < 1e30)
}

impl PointIndex {
    /// Index the finite points of `points` for which `keep` (same length) is true.
    pub fn new(points: &[[f32; 3]], keep: Option<&[bool]>) -> Self {
        let mut ids = Vec::new();
        let mut kept = Vec::new();
        for (i, p) in points.iter().enumerate() {
            if keep.is_none_or(|k| k.get(i).copied().unwrap_or(false)) && indexable(p) && i <= u32::MAX as usize {
                ids.push(i as u32);
                kept.push(*p);
            }
        }
        // Construction only fails for more than u32::MAX points, which `ids` already excludes.
        let tree = if kept.is_empty() { None } else { ImmutableKdTree::new_from_slice(&kept).ok() };
        Self { tree, ids }
    }

    /// Number of indexed points.
    pub fn len(&self) -> usize {
        self.ids.len()
    }

    pub fn is_empty(&self) -> bool {
        self.ids.is_empty()
    }

    /// The nearest indexed point to `q`; `None` when the index is empty or `q` is not finite.
    pub fn nearest(&self, q: &[f32; 3]) -> Option<Neighbour> {
        let tree = self.tree.as_ref()?;
        if !indexable(q) {
            return None;
        }
        let r = tree.query(q).nearest_one::<SquaredEuclidean<f32>>().execute();
        let index = *self.ids.get(r.item as usize)? as usize;
        Some(Neighbour { index, dist_sq: r.distance })
    }

    /// [`Self::nearest`] for every query, on all cores.
    pub fn nearest_all(&self, queries: &[[f32; 3]]) -> Vec<Option<Neighbour>> {
        let threads = std::thread::available_parallelism().map_or(1, |n| n.get()).min(16);
        let chunk = queries.len().div_ceil(threads).max(4096);
        let mut out = vec![None; queries.len()];
        std::thread::scope(|s| {
            for (qs, os) in queries.chunks(chunk).zip(out.chunks_mut(chunk)) {
                s.spawn(move || {
                    for (q, o) in qs.iter().zip(os) {
                        *o = self.nearest(q);
                    }
                });
            }
        });
        out
    }
}

/// Mutual nearest neighbours `(i, j)`: `b[j]` is the nearest kept point of `b` to `a[i]` and
/// `a[i]` the nearest kept point of `a` to `b[j]`. Sorted by `j`, the order of upstream
/// `find_reciprocal_matches` (indexed by the second set). Non-finite points never match.
pub fn reciprocal_matches(
    a: &[[f32; 3]],
    a_keep: Option<&[bool]>,
    b: &[[f32; 3]],
    b_keep: Option<&[bool]>,
) -> Vec<(usize, usize)> {
    let index_a = PointIndex::new(a, a_keep);
    let index_b = PointIndex::new(b, b_keep);
    let kept = |keep: Option<&[bool]>, i: usize| keep.is_none_or(|k| k.get(i).copied().unwrap_or(false));
    let a_to_b = index_b.nearest_all(a);
    let b_to_a = index_a.nearest_all(b);
    b_to_a
        .iter()
        .enumerate()
        .filter(|&(j, _)| kept(b_keep, j))
        .filter_map(|(j, n)| {
            let i = n.as_ref()?.index;
            (a_to_b[i].as_ref()?.index == j).then_some((i, j))
        })
        .collect()
}

/// `n` indices evenly spread over `0..len`, as `np.round(np.linspace(0, len - 1, n))`.
pub fn linspace_indices(len: usize, n: usize) -> Vec<usize> {
    match (len, n) {
        (0, _) | (_, 0) => Vec::new(),
        (_, 1) => vec![0],
        _ => (0..n).map(|k| ((k as f64 * (len - 1) as f64 / (n - 1) as f64).round_ties_even()) as usize).collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_skips_non_finite_points() {
        let pts = [[0.0, 0.0, 0.0], [f32::NAN, 0.0, 0.0], [1.0, 0.0, 0.0]];
        let idx = PointIndex::new(&pts, None);
        assert_eq!(idx.len(), 2);
        assert_eq!(idx.nearest(&[0.9, 0.1, 0.0]).map(|r| r.index), Some(2));
        assert!(PointIndex::new(&[], None).nearest(&[0.0; 3]).is_none());
    }

    #[test]
    fn reciprocal_pairs_only() {
        // a0 ↔ b0 and a1 ↔ b2 are mutual.
        let a = [[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]];
        let b = [[0.1, 0.0, 0.0], [0.2, 0.0, 0.0], [9.0, 0.0, 0.0]];
        // b1's nearest in a is a0, but a0's nearest in b is b0: not reciprocal.
        assert_eq!(reciprocal_matches(&a, None, &b, None), vec![(0, 0), (1, 2)]);
    }

    #[test]
    fn linspace_matches_numpy() {
        // np.round(np.linspace(0, 9, 4)) = [0, 3, 6, 9]; np.linspace(0, 4, 4) = [0, 1.33, 2.67, 4] → [0, 1, 3, 4]
        assert_eq!(linspace_indices(10, 4), vec![0, 3, 6, 9]);
        assert_eq!(linspace_indices(5, 4), vec![0, 1, 3, 4]);
        assert_eq!(linspace_indices(0, 4), Vec::<usize>::new());
    }
}
