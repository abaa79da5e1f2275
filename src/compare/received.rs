//! Received attention: for every key token, the mean over all query tokens of their softmax
//! rows — how much of the query view attends to each token of the key view, per decoder layer
//! and head (`infer --attn-received`, the `attn.<dir>.received` tensors `[layers, heads, keys]`).
//! A row sums to one, so a map sums to one over the keys; a uniform map is `1 / N_keys`.
//!
//! Computed from the kept q/k one (layer, head) at a time, in blocks of query rows
//! ([`CrossAttention::scores`]): no N×N map is ever stored.
//!
//! [`received_scores`] is the same mean taken before the softmax (`mean_q q·k · d^-½`), what
//! Easi3R aggregates ([`crate::scene::easi3r`]); being linear in q it is one product per head.

use std::sync::atomic::{AtomicBool, Ordering};

use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::prediction::{CrossAttention, Direction, softmax_in_place};
use crate::tensor::HostTensor;

/// Query rows per GEMM block: a block of scores stays a few hundred KiB at 768 keys.
const BLOCK: usize = 64;

/// `[layers, heads, N_keys]`: the mean over all query tokens of the softmax rows of each layer
/// and head. Stops with [`Error::Cancelled`] when `cancel` is set.
pub fn received(att: &CrossAttention, dir: Direction, cancel: Option<&AtomicBool>) -> Result<HostTensor> {
    let (layers, heads, nq, nk) = dims(att, dir)?;
    let maps = (0..layers * heads)
        .into_par_iter()
        .map(|lh| {
            let (layer, head) = (lh / heads, lh % heads);
            let mut sum = vec![0f64; nk];
            for q0 in (0..nq).step_by(BLOCK) {
                if cancel.is_some_and(|c| c.load(Ordering::Relaxed)) {
                    return Err(Error::Cancelled);
                }
                let mut block = att.scores(dir, layer, head, q0..(q0 + BLOCK).min(nq), false)?;
                for row in block.chunks_exact_mut(nk) {
                    softmax_in_place(row);
                    sum.iter_mut().zip(row.iter()).for_each(|(s, &a)| *s += a as f64);
                }
            }
            Ok(sum.into_iter().map(|s| (s / nq as f64) as f32).collect::<Vec<f32>>())
        })
        .collect::<Result<Vec<_>>>()?;
    HostTensor::new(vec![layers, heads, nk], maps.concat())
}

/// `[layers, heads, N_keys]`: the mean over all query tokens of the pre-softmax scores
/// `q·k · d^-½` (Easi3R's `attn_before_softmax` averaged over the queries).
pub fn received_scores(att: &CrossAttention, dir: Direction) -> Result<HostTensor> {
    let (layers, heads, nq, nk) = dims(att, dir)?;
    let mut out = Vec::with_capacity(layers * heads * nk);
    for layer in 0..layers {
        let l = &att.layers[layer];
        let (q, k) = match dir {
            Direction::OneToTwo => (&l.q1, &l.k2),
            Direction::TwoToOne => (&l.q2, &l.k1),
        };
        let c = q.shape[1];
        let d = c / heads;
        // The mean of q over the queries, then its scores against every key.
        let mut mean_q = vec![0f64; c];
        for row in q.data.chunks_exact(c) {
            mean_q.iter_mut().zip(row).for_each(|(m, &v)| *m += v as f64);
        }
        mean_q.iter_mut().for_each(|m| *m /= nq as f64);
        let scale = (d as f64).powf(-0.5);
        for h in 0..heads {
            let mq = &mean_q[h * d..(h + 1) * d];
            out.extend(k.data.chunks_exact(c).map(|kr| (mq.iter().zip(&kr[h * d..(h + 1) * d]).map(|(a, &b)| a * b as f64).sum::<f64>() * scale) as f32));
        }
    }
    HostTensor::new(vec![layers, heads, nk], out)
}

/// `(layers, heads, N_queries, N_keys)` of a direction, checked.
fn dims(att: &CrossAttention, dir: Direction) -> Result<(usize, usize, usize, usize)> {
    let (layers, heads) = (att.num_layers(), att.heads);
    let (nq, nk) = (att.num_queries(dir), att.num_keys(dir));
    if layers == 0 || heads == 0 || nq == 0 || nk == 0 {
        return Err(Error::invalid(format!("received attention ({}): no cross-attention kept ({layers} layers, {heads} heads, {nq} queries, {nk} keys)", dir.tag())));
    }
    for (i, l) in att.layers.iter().enumerate() {
        let (q, k) = match dir {
            Direction::OneToTwo => (&l.q1, &l.k2),
            Direction::TwoToOne => (&l.q2, &l.k1),
        };
        if q.shape.len() != 2 || k.shape.len() != 2 || q.shape[0] != nq || k.shape[0] != nk || q.shape[1] != k.shape[1] || q.shape[1] % heads != 0 {
            return Err(Error::invalid(format!("received attention ({}): layer {} has q {:?} and k {:?} for {heads} heads", dir.tag(), i + 1, q.shape, k.shape)));
        }
    }
    Ok((layers, heads, nq, nk))
}

/// One map of a `[layers, heads, N_keys]` tensor or a mean of them: `layer`/`head` `None` =
/// the mean over layers/heads (what the attention view overlays).
pub fn mean_map(received: &HostTensor, layer: Option<usize>, head: Option<usize>) -> Result<Vec<f32>> {
    let [layers, heads, nk] = received.shape[..] else {
        return Err(Error::invalid(format!("received attention has shape {:?}, expected [layers, heads, keys]", received.shape)));
    };
    let pick = |sel: Option<usize>, n: usize, what: &str| match sel {
        Some(i) if i >= n => Err(Error::invalid(format!("{what} {i} out of range (0..{n})"))),
        Some(i) => Ok(i..i + 1),
        None => Ok(0..n),
    };
    let (ls, hs) = (pick(layer, layers, "layer")?, pick(head, heads, "head")?);
    let count = (ls.len() * hs.len()) as f64;
    let mut acc = vec![0f64; nk];
    for l in ls {
        for h in hs.clone() {
            let map = &received.data[(l * heads + h) * nk..(l * heads + h + 1) * nk];
            acc.iter_mut().zip(map).for_each(|(a, &v)| *a += v as f64);
        }
    }
    Ok(acc.into_iter().map(|a| (a / count) as f32).collect())
}
