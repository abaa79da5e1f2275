//! Attention diagnostics: for every decoder layer and head, how often a query token's
//! cross-attention argmax (a key token) lands within `r` pixels of its true correspondence, and
//! how spread the attention is (its entropy). ZeroCo showed cross-attention to be a zero-shot
//! matcher; this says in which layers and heads of a checkpoint that holds.
//!
//! * Queries: each query token's centre pixel `(c·p + p/2, r·p + p/2)` (pixel centres at integer
//!   coordinates, [`crate::dynamic::map`]); its true correspondence is that pixel plus the
//!   ground-truth flow there. Tokens whose flow is unknown, whose correspondence falls outside
//!   the key image, or that the truth marks occluded are left out; of the rest, `n` are taken
//!   evenly spread ([`crate::knn::linspace_indices`]; `n = 0` takes all).
//! * A hit: the centre of the argmax key token, `(c·p + (p−1)/2, r·p + (p−1)/2)`, is within `r`
//!   pixels of the correspondence. The default `r` is one patch, the distance within which the
//!   nearest token centre always lies (at most `p/√2`), so perfect attention scores 1.
//! * Entropy: `−Σ a ln a` of the row, in nats (at most `ln N_keys`, a uniform row).
//! * Besides every (layer, head), the head mean and the layer mean of the rows, as the attention
//!   view shows them: the last column of the table is the mean over heads, the last row the
//!   mean over layers.

use std::sync::atomic::{AtomicBool, Ordering};

use rayon::prelude::*;

use crate::dynamic::map::{FlowMap, Mask, inside, is_finite2};
use crate::error::{Error, Result};

/// A query token and where its true correspondence is in the key view (pixels).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct QuerySample {
    pub token: usize,
    pub pixel: [usize; 2],
    pub target: [f32; 2],
}

/// The query tokens of a `query_size` view whose correspondence in a `key_size` view `flow` gives
/// (see the module doc); `available(token)` says which tokens have attention rows at all.
pub fn query_samples(
    query_size: (usize, usize),
    key_size: (usize, usize),
    patch: usize,
    flow: &FlowMap,
    occluded: Option<&Mask>,
    available: impl Fn(usize) -> bool,
    n: usize,
) -> Result<Vec<QuerySample>> {
    if (flow.width, flow.height) != query_size {
        return Err(Error::invalid(format!(
            "attention diagnostics: the flow is {}×{}, the query view {}×{}",
            flow.width, flow.height, query_size.0, query_size.1
        )));
    }
    if let Some(o) = occluded {
        flow.check_size(o, "attention diagnostics: flow vs occlusion mask")?;
    }
    if patch == 0 || !query_size.0.is_multiple_of(patch) || !query_size.1.is_multiple_of(patch) {
        return Err(Error::invalid(format!("attention diagnostics: {}×{} is not a multiple of the patch size {patch}", query_size.0, query_size.1)));
    }
    let cols = query_size.0 / patch;
    let mut all = Vec::new();
    for token in 0..cols * (query_size.1 / patch) {
        let (x, y) = ((token % cols) * patch + patch / 2, (token / cols) * patch + patch / 2);
        let f = flow.get(x, y);
        if !is_finite2(f) || occluded.is_some_and(|o| *o.get(x, y)) || !available(token) {
            continue;
        }
        let target = [x as f32 + f[0], y as f32 + f[1]];
        if inside(key_size.0, key_size.1, target[0], target[1]) {
            all.push(QuerySample { token, pixel: [x, y], target });
        }
    }
    if n == 0 || n >= all.len() {
        return Ok(all);
    }
    Ok(crate::knn::linspace_indices(all.len(), n).into_iter().map(|k| all[k]).collect())
}

/// Hit rates and entropies per (layer, head), with the head and layer means (module doc).
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct AttnStats {
    pub layers: usize,
    pub heads: usize,
    /// Query tokens that went in.
    pub queries: usize,
    pub radius_px: f32,
    pub key_tokens: usize,
    /// `(layers + 1) × (heads + 1)`, row-major by layer; last row = layer mean, last column = head mean.
    pub hit_rate: Vec<f32>,
    /// Mean entropy in nats, same layout.
    pub entropy: Vec<f32>,
}

impl AttnStats {
    /// The cell of `layer` (`None` = the layer mean) and `head` (`None` = the head mean).
    pub fn index(&self, layer: Option<usize>, head: Option<usize>) -> usize {
        layer.unwrap_or(self.layers).min(self.layers) * (self.heads + 1) + head.unwrap_or(self.heads).min(self.heads)
    }

    /// `ln N_keys`: the entropy of a uniform row.
    pub fn max_entropy(&self) -> f32 {
        (self.key_tokens.max(1) as f32).ln()
    }

    /// Rows of [`Self::hit_rate`] as nested lists (the JSON layout).
    pub fn table(values: &[f32], heads: usize) -> Vec<Vec<f32>> {
        values.chunks(heads + 1).map(<[f32]>::to_vec).collect()
    }
}

/// Where each key token's centre is, pixels.
fn key_centres(key_grid: (usize, usize), patch: usize) -> Vec<[f32; 2]> {
    let half = (patch as f32 - 1.0) / 2.0;
    (0..key_grid.0 * key_grid.1).map(|j| [((j % key_grid.1) * patch) as f32 + half, ((j / key_grid.1) * patch) as f32 + half]).collect()
}

fn argmax(row: &[f32]) -> usize {
    let mut best = 0;
    for (j, &v) in row.iter().enumerate() {
        if v > row[best] {
            best = j;
        }
    }
    best
}

fn entropy(row: &[f32]) -> f64 {
    -row.iter().filter(|&&a| a > 0.0).map(|&a| a as f64 * (a as f64).ln()).sum::<f64>()
}

/// Where the attention rows come from: `row(layer, head, token)` over `key_grid` (rows, cols)
/// key tokens of `patch` pixels.
pub struct Rows<'a> {
    pub row: &'a (dyn Fn(usize, usize, usize) -> Option<Vec<f32>> + Sync),
    pub layers: usize,
    pub heads: usize,
    pub key_grid: (usize, usize),
    pub patch: usize,
}

/// Per-sample sums: hits and entropies of every cell.
fn sample_sums(src: &Rows<'_>, centres: &[[f32; 2]], s: &QuerySample, radius: f32) -> Result<(Vec<f64>, Vec<f64>)> {
    let (layers, heads) = (src.layers, src.heads);
    let cells = (layers + 1) * (heads + 1);
    let (mut hits, mut ents) = (vec![0f64; cells], vec![0f64; cells]);
    let nk = centres.len();
    // Running means over layers, one per head and one for the head mean.
    let mut layer_mean = vec![vec![0f32; nk]; heads + 1];
    let mut score = |cell: usize, row: &[f32]| {
        let c = centres[argmax(row)];
        hits[cell] += (((c[0] - s.target[0]).powi(2) + (c[1] - s.target[1]).powi(2)).sqrt() <= radius) as u8 as f64;
        ents[cell] += entropy(row);
    };
    for l in 0..layers {
        let mut head_mean = vec![0f32; nk];
        for (h, acc) in layer_mean.iter_mut().take(heads).enumerate() {
            let row = (src.row)(l, h, s.token).ok_or_else(|| Error::invalid(format!("attention diagnostics: no attention row for layer {}, head {}, token {}", l + 1, h + 1, s.token)))?;
            if row.len() != nk {
                return Err(Error::invalid(format!("attention diagnostics: a row has {} keys, the key view {nk} tokens", row.len())));
            }
            score(l * (heads + 1) + h, &row);
            for (m, v) in head_mean.iter_mut().zip(&row) {
                *m += v / heads as f32;
            }
            for (m, v) in acc.iter_mut().zip(&row) {
                *m += v / layers as f32;
            }
        }
        score(l * (heads + 1) + heads, &head_mean);
        for (m, v) in layer_mean[heads].iter_mut().zip(&head_mean) {
            *m += v / layers as f32;
        }
    }
    for (h, row) in layer_mean.iter().enumerate() {
        score(layers * (heads + 1) + h, row);
    }
    Ok((hits, ents))
}

/// The diagnostics of `samples` with the attention `rows`. Stops with [`Error::Cancelled`] when
/// `cancel` is set.
pub fn attention_stats(rows: &Rows<'_>, samples: &[QuerySample], radius_px: f32, cancel: Option<&AtomicBool>) -> Result<AttnStats> {
    let (layers, heads) = (rows.layers, rows.heads);
    if layers == 0 || heads == 0 {
        return Err(Error::invalid("attention diagnostics: the result has no cross-attention"));
    }
    if samples.is_empty() {
        return Err(Error::invalid("attention diagnostics: no query token has a known correspondence inside the other image"));
    }
    let centres = key_centres(rows.key_grid, rows.patch);
    let cells = (layers + 1) * (heads + 1);
    let sums = samples
        .par_iter()
        .map(|s| {
            if cancel.is_some_and(|c| c.load(Ordering::Relaxed)) {
                return Err(Error::Cancelled);
            }
            sample_sums(rows, &centres, s, radius_px)
        })
        .try_reduce(
            || (vec![0f64; cells], vec![0f64; cells]),
            |(mut h, mut e), (h2, e2)| {
                h.iter_mut().zip(&h2).for_each(|(a, b)| *a += b);
                e.iter_mut().zip(&e2).for_each(|(a, b)| *a += b);
                Ok((h, e))
            },
        )?;
    let n = samples.len() as f64;
    Ok(AttnStats {
        layers,
        heads,
        queries: samples.len(),
        radius_px,
        key_tokens: centres.len(),
        hit_rate: sums.0.iter().map(|&v| (v / n) as f32).collect(),
        entropy: sums.1.iter().map(|&v| (v / n) as f32).collect(),
    })
}
