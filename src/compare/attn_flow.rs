//! Attention flow (ZeroCo, cvlab-kaist/ZeroCo): dense flow of the query view into the key view
//! read off the decoder's cross-attention by a soft-argmax, per layer and for the mean over
//! layers (`infer --attn-flow`, `attn.<dir>.flow` `[layers + 1, query rows, query cols, 2]`
//! pixels; `attn-stats --flow` scores it).
//!
//! What is averaged follows ZeroCo's `CroCoNet.forward` (`models/croco/croco.py`, `ca_map`):
//!
//! * the map `A` of a layer is the **head mean of the pre-softmax scores** `q·k · d^-½` (their
//!   blocks return the attention before the softmax unless `--softmax_camap`);
//! * sink suppression (their `--heuristic_attn_map_refine`): the column of key token 0 of each
//!   layer's map is set to that map's minimum, before anything is averaged;
//! * reciprocity (their `--reciprocity`): `(A(1→2) + A(2→1)ᵀ) / 2`. CroCo has one decoder and
//!   gets `A(2→1)` from a second pass with the images swapped; a DUSt3R-family decoder has both
//!   directions in one pass (`dec_blocks` and `dec_blocks2`), and ZeroCo's DUSt3R path
//!   (`dust3r/dust3r/model.py`) takes them from that one pass, as here;
//! * the last entry averages the layers' maps (all of this is linear, so the order of the means
//!   does not matter);
//! * β divides the map inside the softmax over the keys: `w_k = softmax_k(A_qk / β)`
//!   (`softmax_with_temperature`), β = 10⁻⁴ by default (their DUSt3R path), which on scores of
//!   order one is all but an argmax;
//! * `flow_q = Σ_k w_k · centre_k − centre_q`, token centres at `(c·p + (p−1)/2, r·p + (p−1)/2)`
//!   for query and key tokens alike, so attention on the same place is zero flow (their
//!   `unnormalise_and_convert_mapping_to_flow` works in token units; ×p gives these pixels).
//!
//! The scores are computed block by block from the kept q/k ([`CrossAttention::scores`]); no
//! N×N map is stored. Sink suppression needs each layer's minimum first: one more pass.

use std::sync::atomic::{AtomicBool, Ordering};

use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::prediction::{CrossAttention, Direction};
use crate::tensor::HostTensor;

/// ZeroCo's soft-argmax temperature for DUSt3R's cross-attention.
pub const DEFAULT_BETA: f32 = 1e-4;

/// Query rows per block.
const BLOCK: usize = 32;

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FlowOptions {
    /// Soft-argmax temperature (> 0).
    pub beta: f32,
    /// Average with the other direction's map, transposed.
    pub reciprocity: bool,
    /// Set each layer map's key-token-0 column to the map's minimum.
    pub sink: bool,
}

impl Default for FlowOptions {
    fn default() -> Self {
        Self { beta: DEFAULT_BETA, reciprocity: false, sink: false }
    }
}

/// A token grid: `(rows, cols)` of `patch`-pixel tokens.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Grid {
    pub rows: usize,
    pub cols: usize,
    pub patch: usize,
}

impl Grid {
    pub fn tokens(&self) -> usize {
        self.rows * self.cols
    }

    /// The centre pixel of token `t`.
    pub fn centre(&self, t: usize) -> [f64; 2] {
        let half = (self.patch as f64 - 1.0) / 2.0;
        [((t % self.cols) * self.patch) as f64 + half, ((t / self.cols) * self.patch) as f64 + half]
    }
}

/// `[layers + 1, query rows, query cols, 2]` flow in pixels of the `dir` queries (module doc);
/// entry `layers` is the flow of the layer mean. Stops with [`Error::Cancelled`] when `cancel` is set.
pub fn attention_flow(att: &CrossAttention, dir: Direction, query: Grid, key: Grid, opts: &FlowOptions, cancel: Option<&AtomicBool>) -> Result<HostTensor> {
    if !(opts.beta.is_finite() && opts.beta > 0.0) {
        return Err(Error::invalid(format!("attention flow: β = {} must be > 0", opts.beta)));
    }
    let (layers, heads) = (att.num_layers(), att.heads);
    let (nq, nk) = (query.tokens(), key.tokens());
    if layers == 0 || heads == 0 {
        return Err(Error::invalid("attention flow: no cross-attention kept"));
    }
    if att.num_queries(dir) != nq || att.num_keys(dir) != nk {
        return Err(Error::invalid(format!(
            "attention flow ({}): {} queries and {} keys kept, but the grids are {}×{} and {}×{} tokens",
            dir.tag(),
            att.num_queries(dir),
            att.num_keys(dir),
            query.rows,
            query.cols,
            key.rows,
            key.cols
        )));
    }
    let other = match dir {
        Direction::OneToTwo => Direction::TwoToOne,
        Direction::TwoToOne => Direction::OneToTwo,
    };
    let stopped = || cancel.is_some_and(|c| c.load(Ordering::Relaxed));
    // Each layer's map minimum, of this direction and (for reciprocity) of the other one.
    let minima = if opts.sink {
        let dirs: &[Direction] = if opts.reciprocity { &[dir, other] } else { &[dir] };
        let mins = (0..layers * dirs.len())
            .into_par_iter()
            .map(|i| {
                let (layer, d) = (i / dirs.len(), dirs[i % dirs.len()]);
                let n = att.num_queries(d);
                let mut min = f64::INFINITY;
                for q0 in (0..n).step_by(BLOCK) {
                    if stopped() {
                        return Err(Error::Cancelled);
                    }
                    min = head_mean(att, d, layer, q0..(q0 + BLOCK).min(n), false)?.into_iter().fold(min, f64::min);
                }
                Ok(min)
            })
            .collect::<Result<Vec<f64>>>()?;
        Some(mins)
    } else {
        None
    };
    let key_centres: Vec<[f64; 2]> = (0..nk).map(|t| key.centre(t)).collect();
    let blocks: Vec<usize> = (0..nq).step_by(BLOCK).collect();
    let flows = blocks
        .par_iter()
        .map(|&q0| {
            let range = q0..(q0 + BLOCK).min(nq);
            let m = range.len();
            // Per layer's flow of this block, then the layer mean's.
            let mut out = vec![vec![[0f32; 2]; m]; layers + 1];
            let mut mean = vec![0f64; m * nk];
            for layer in 0..layers {
                if stopped() {
                    return Err(Error::Cancelled);
                }
                let mut a = head_mean(att, dir, layer, range.clone(), false)?;
                let per_dir = if opts.reciprocity { 2 } else { 1 };
                if let Some(mins) = &minima {
                    a.chunks_exact_mut(nk).for_each(|row| row[0] = mins[layer * per_dir]);
                }
                if opts.reciprocity {
                    // The other direction's scores with these tokens as keys: `[m, nk]`.
                    let mut b = head_mean(att, other, layer, range.clone(), true)?;
                    if let Some(mins) = &minima
                        && range.start == 0
                    {
                        // Key token 0 of the other direction is query token 0 here.
                        b[..nk].fill(mins[layer * per_dir + 1]);
                    }
                    a.iter_mut().zip(&b).for_each(|(x, y)| *x = (*x + y) / 2.0);
                }
                for (i, row) in a.chunks_exact(nk).enumerate() {
                    out[layer][i] = soft_argmax(row, &key_centres, query.centre(range.start + i), opts.beta as f64);
                }
                mean.iter_mut().zip(&a).for_each(|(s, &v)| *s += v / layers as f64);
            }
            for (i, row) in mean.chunks_exact(nk).enumerate() {
                out[layers][i] = soft_argmax(row, &key_centres, query.centre(range.start + i), opts.beta as f64);
            }
            Ok(out)
        })
        .collect::<Result<Vec<_>>>()?;
    let mut data = vec![0f32; (layers + 1) * nq * 2];
    for (&q0, block) in blocks.iter().zip(&flows) {
        for (l, rows) in block.iter().enumerate() {
            for (i, f) in rows.iter().enumerate() {
                let at = (l * nq + q0 + i) * 2;
                data[at..at + 2].copy_from_slice(f);
            }
        }
    }
    HostTensor::new(vec![layers + 1, query.rows, query.cols, 2], data)
}

/// The head mean of one layer's scores for a block of tokens (see [`CrossAttention::scores`]),
/// in f64: the soft-argmax divides them by β = 10⁻⁴, which would turn f32 rounding (~10⁻⁶)
/// into a percent of a weight.
fn head_mean(att: &CrossAttention, dir: Direction, layer: usize, block: std::ops::Range<usize>, transposed: bool) -> Result<Vec<f64>> {
    let mut acc = att.scores_f64(dir, layer, 0, block.clone(), transposed)?;
    for h in 1..att.heads {
        acc.iter_mut().zip(att.scores_f64(dir, layer, h, block.clone(), transposed)?).for_each(|(a, v)| *a += v);
    }
    let inv = 1.0 / att.heads as f64;
    acc.iter_mut().for_each(|a| *a *= inv);
    Ok(acc)
}

/// `Σ_k softmax_k(a_k / β) · centre_k − centre_q` (max-subtracted).
fn soft_argmax(row: &[f64], centres: &[[f64; 2]], centre_q: [f64; 2], beta: f64) -> [f32; 2] {
    let max = row.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let (mut sw, mut sx, mut sy) = (0f64, 0f64, 0f64);
    for (&a, c) in row.iter().zip(centres) {
        let w = ((a - max) / beta).exp();
        sw += w;
        sx += w * c[0];
        sy += w * c[1];
    }
    [(sx / sw - centre_q[0]) as f32, (sy / sw - centre_q[1]) as f32]
}

/// AEPE and PCK@1/3/5 of one flow entry against ground truth at sampled query tokens.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct FlowScore {
    /// Mean end-point error, pixels.
    pub aepe: f64,
    /// Fractions of samples with end-point error ≤ 1, 3, 5 pixels (ZeroCo's `epe <= k`).
    pub pck: [f64; 3],
}

/// PCK thresholds, pixels.
pub const PCK_PX: [f64; 3] = [1.0, 3.0, 5.0];

/// Scores each entry of a `[entries, rows, cols, 2]` flow at `(token, true flow)` samples.
pub fn flow_scores(flow: &HostTensor, samples: &[(usize, [f32; 2])]) -> Result<Vec<FlowScore>> {
    let [entries, rows, cols, 2] = flow.shape[..] else {
        return Err(Error::invalid(format!("attention flow has shape {:?}, expected [entries, rows, cols, 2]", flow.shape)));
    };
    if samples.is_empty() {
        return Err(Error::invalid("attention flow: no query token has a known correspondence inside the other image"));
    }
    let n = rows * cols;
    if let Some((t, _)) = samples.iter().find(|(t, _)| *t >= n) {
        return Err(Error::invalid(format!("attention flow: sample token {t} outside the {rows}×{cols} grid")));
    }
    Ok((0..entries)
        .map(|e| {
            let errs: Vec<f64> = samples
                .iter()
                .map(|&(t, g)| {
                    let f = &flow.data[(e * n + t) * 2..(e * n + t) * 2 + 2];
                    ((f[0] - g[0]) as f64).hypot((f[1] - g[1]) as f64)
                })
                .collect();
            let count = errs.len() as f64;
            FlowScore { aepe: errs.iter().sum::<f64>() / count, pck: PCK_PX.map(|k| errs.iter().filter(|&&e| e <= k).count() as f64 / count) }
        })
        .collect())
}
