//! Correspondences between the two views: reciprocal nearest neighbours of the confident points
//! in view 1's frame (upstream demo: `find_reciprocal_matches` on conf-masked pointmaps, then
//! `np.linspace` subsampling), and attention-argmax matches (each sampled view-1 token's most
//! attended view-2 token) as a second source. The app computes them off the UI thread, because a new threshold means new
//! k-d trees; the previous set stays on screen meanwhile. At most as
//! many matches as there are are drawn (`np.linspace` would repeat indices beyond that).

use super::query::{LayerSel, attention_row, HeadSel, num_layers};
use super::{DocId, PairModel};
use crate::knn::{linspace_indices, reciprocal_matches};
use crate::prediction::Direction;

/// A match: a pixel of view 1 and one of view 2 (network resolution).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Match {
    pub a: [f32; 2],
    pub b: [f32; 2],
}

/// What a match set was computed for.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MatchKey {
    pub scene: DocId,
    pub threshold: f32,
    pub count: usize,
    pub layer: LayerSel,
}

#[derive(Clone, Debug)]
pub struct MatchSet {
    pub key: MatchKey,
    pub nn: Vec<Match>,
    /// How many reciprocal matches there were before subsampling.
    pub nn_total: usize,
    pub attention: Vec<Match>,
}

pub fn reciprocal(scene: &PairModel, threshold: f32, count: usize) -> (Vec<Match>, usize) {
    // The points the 3D view draws at this threshold (`conf > thr`), no others.
    let keep = crate::confidence::ConfidenceFilter::above(threshold);
    let mut pix = [Vec::new(), Vec::new()];
    let mut pts = [Vec::new(), Vec::new()];
    for (v, (p, q)) in pix.iter_mut().zip(pts.iter_mut()).enumerate() {
        let (w, h) = scene.sizes[v];
        for y in 0..h {
            for x in 0..w {
                if keep.keeps(scene.conf(v, x, y)) {
                    p.push([x as f32, y as f32]);
                    q.push(scene.point(v, x, y));
                }
            }
        }
    }
    let all = reciprocal_matches(&pts[0], None, &pts[1], None);
    let picked = linspace_indices(all.len(), count.min(all.len())).into_iter().map(|k| all[k]);
    (picked.map(|(i, j)| Match { a: pix[0][i], b: pix[1][j] }).collect(), all.len())
}

pub fn attention_argmax(scene: &PairModel, threshold: f32, count: usize, layer: LayerSel) -> Vec<Match> {
    let pred = &scene.pred;
    let n_layers = num_layers(pred);
    if n_layers == 0 {
        return Vec::new();
    }
    let (rows, cols) = scene.grid(0);
    let candidates: Vec<usize> = match pred.attn_rows.get(&Direction::OneToTwo) {
        Some(r) if pred.attention.is_none() => r.query_idx.clone(),
        _ => (0..rows * cols).collect(),
    };
    let keep = crate::confidence::ConfidenceFilter::above(threshold);
    let confident: Vec<usize> = candidates
        .into_iter()
        .filter(|&t| {
            let c = scene.token_center(0, t);
            t < rows * cols && keep.keeps(scene.conf(0, c[0] as usize, c[1] as usize))
        })
        .collect();
    let layers: Vec<usize> = match layer {
        LayerSel::Layer(l) => vec![l.min(n_layers - 1)],
        LayerSel::Mean => (0..n_layers).collect(),
    };
    linspace_indices(confident.len(), count.min(confident.len()))
        .into_iter()
        .filter_map(|k| {
            let t = confident[k];
            let mut acc: Vec<f32> = Vec::new();
            for &l in &layers {
                let row = attention_row(pred, Direction::OneToTwo, l, HeadSel::Mean, t)?;
                if acc.is_empty() {
                    acc = row;
                } else {
                    acc.iter_mut().zip(row).for_each(|(a, v)| *a += v);
                }
            }
            let best = acc.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1))?.0;
            Some(Match { a: scene.token_center(0, t), b: scene.token_center(1, best) })
        })
        .collect()
}

pub fn compute(scene: &PairModel, key: MatchKey) -> MatchSet {
    let (nn, nn_total) = reciprocal(scene, key.threshold, key.count);
    MatchSet { key, nn, nn_total, attention: attention_argmax(scene, key.threshold, key.count, key.layer) }
}
