//! Nearest neighbours among 3D points (a kiddo k-d tree over the finite points), and the
//! reciprocal nearest-neighbour matching that upstream's demo uses between two pointmaps.

use kiddo::{ImmutableKdTree, SquaredEuclidean};

/// A k-d tree over a point list; answers with indices into that list.
pub struct PointIndex {
    tree: Option<ImmutableKdTree<f32, 3>>,
    /// Tree item → index in the caller's list (non-finite points are left out).
    ids: Vec<u32>,
}

impl PointIndex {
    pub fn new(points: &[[f32; 3]]) -> Self {
        let mut ids = Vec::with_capacity(points.len());
        let mut kept = Vec::with_capacity(points.len());
        for (i, p) in points.iter().enumerate() {
            if p.iter().all(|v| v.is_finite()) {
                ids.push(i as u32);
                kept.push(*p);
            }
        }
        // Construction fails only past u32::MAX points.
        let tree = ImmutableKdTree::new_from_slice(&kept).ok();
        Self { tree, ids }
    }

    pub fn len(&self) -> usize {
        self.ids.len()
    }

    pub fn is_empty(&self) -> bool {
        self.ids.is_empty()
    }

    /// Index and squared distance of the point nearest to `p`.
    pub fn nearest(&self, p: [f32; 3]) -> Option<(usize, f32)> {
        let tree = self.tree.as_ref()?;
        if self.ids.is_empty() || !p.iter().all(|v| v.is_finite()) {
            return None;
        }
        let r = tree.query(&p).nearest_one::<SquaredEuclidean<f32>>().execute();
        Some((*self.ids.get(r.item as usize)? as usize, r.distance))
    }
}

/// Reciprocal nearest neighbours: pairs `(i, j)` with `b[j]` the nearest of `b` to `a[i]` and
/// `a[i]` the nearest of `a` to `b[j]`, sorted by `j` (upstream `find_reciprocal_matches`
/// order: by the index in the second set).
pub fn reciprocal_matches(a: &[[f32; 3]], b: &[[f32; 3]]) -> Vec<(usize, usize)> {
    let (ia, ib) = (PointIndex::new(a), PointIndex::new(b));
    let mut out = Vec::new();
    for (j, &pb) in b.iter().enumerate() {
        let Some((i, _)) = ia.nearest(pb) else { continue };
        if ib.nearest(a[i]).is_some_and(|(jj, _)| jj == j) {
            out.push((i, j));
        }
    }
    out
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
        let idx = PointIndex::new(&pts);
        assert_eq!(idx.len(), 2);
        assert_eq!(idx.nearest([0.9, 0.1, 0.0]).map(|r| r.0), Some(2));
        assert!(PointIndex::new(&[]).nearest([0.0; 3]).is_none());
    }

    #[test]
    fn reciprocal_pairs_only() {
        // a0 ↔ b0 and a1 ↔ b2 are mutual.
        let a = [[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]];
        let b = [[0.1, 0.0, 0.0], [0.2, 0.0, 0.0], [9.0, 0.0, 0.0]];
        // b1's nearest in a is a0, but a0's nearest in b is b0: not reciprocal.
        assert_eq!(reciprocal_matches(&a, &b), vec![(0, 0), (1, 2)]);
    }

    #[test]
    fn linspace_matches_numpy() {
        // np.round(np.linspace(0, 9, 4)) = [0, 3, 6, 9]; np.linspace(0, 4, 4) = [0, 1.33, 2.67, 4] → [0, 1, 3, 4]
        assert_eq!(linspace_indices(10, 4), vec![0, 3, 6, 9]);
        assert_eq!(linspace_indices(5, 4), vec![0, 1, 3, 4]);
        assert_eq!(linspace_indices(0, 4), Vec::<usize>::new());
    }
}
