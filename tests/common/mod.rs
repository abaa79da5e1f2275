//! Shared helpers of the integration tests: fixture paths and tolerance checks.
#![allow(dead_code)]

use std::path::PathBuf;

use d2viz::prediction::{CrossAttention, Direction};
use d2viz::tensor::HostTensor;

pub fn fixture(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(rel)
}

/// Elementwise `|ours - ref| <= atol + rtol·|ref|`, the check the fixture README recommends.
/// Panics with the worst element's index and values.
pub fn assert_close(name: &str, ours: &[f32], reference: &[f32], atol: f32, rtol: f32) {
    assert_eq!(ours.len(), reference.len(), "{name}: {} values vs {} in the fixture", ours.len(), reference.len());
    let mut worst: Option<(usize, f32)> = None;
    for (i, (&a, &r)) in ours.iter().zip(reference).enumerate() {
        let excess = (a - r).abs() - (atol + rtol * r.abs());
        if !(excess <= 0.0) && worst.is_none_or(|(_, e)| excess > e || excess.is_nan()) {
            worst = Some((i, excess));
        }
    }
    if let Some((i, _)) = worst {
        panic!(
            "{name}: element {i} is {} but the fixture has {} (|diff| {:.3e} > atol {atol:.1e} + rtol {rtol:.1e}·|ref|)",
            ours[i],
            reference[i],
            (ours[i] - reference[i]).abs()
        );
    }
}

/// The fixtures' summary of a `[1, C, H, W]` stage: `(shape, mean_hw [C], crop_tl [C,c,c], crop_br [C,c,c])`
/// with `c = min(8, H, W)`.
pub fn stage_summary(t: &HostTensor) -> (Vec<i32>, Vec<f32>, Vec<f32>, Vec<f32>) {
    let [1, c, h, w] = t.shape[..] else { panic!("stage tensor of shape {:?}", t.shape) };
    let k = 8.min(h).min(w);
    let mut mean = Vec::with_capacity(c);
    let mut tl = Vec::with_capacity(c * k * k);
    let mut br = Vec::with_capacity(c * k * k);
    for ch in 0..c {
        let plane = &t.data[ch * h * w..(ch + 1) * h * w];
        mean.push((plane.iter().map(|&v| v as f64).sum::<f64>() / (h * w) as f64) as f32);
        for y in 0..k {
            tl.extend_from_slice(&plane[y * w..y * w + k]);
        }
        for y in h - k..h {
            br.extend_from_slice(&plane[y * w + w - k..y * w + w]);
        }
    }
    (t.shape.iter().map(|&d| d as i32).collect(), mean, tl, br)
}

/// `colsum` [L,H,Nk], `rowmax` [L,H,Nq], `headmean_colsum` [L,Nk] over all queries.
pub fn attention_summary(att: &CrossAttention, dir: Direction, what: &str) -> Vec<f32> {
    let (nq, nk, heads) = (att.num_queries(dir), att.num_keys(dir), att.heads);
    let mut out = Vec::new();
    for l in 0..att.num_layers() {
        let mut mean_col = vec![0f64; nk];
        for h in 0..heads {
            let mut col = vec![0f64; nk];
            let mut rowmax = Vec::with_capacity(nq);
            for q in 0..nq {
                let row = att.row(dir, l, h, q).expect("row");
                rowmax.push(row.iter().copied().fold(f32::MIN, f32::max));
                for (c, &v) in col.iter_mut().zip(&row) {
                    *c += v as f64;
                }
            }
            for (m, &c) in mean_col.iter_mut().zip(&col) {
                *m += c / heads as f64;
            }
            match what {
                "colsum" => out.extend(col.iter().map(|&v| v as f32)),
                "rowmax" => out.extend(rowmax),
                _ => {}
            }
        }
        if what == "headmean_colsum" {
            out.extend(mean_col.iter().map(|&v| v as f32));
        }
    }
    out
}
