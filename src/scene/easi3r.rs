//! Easi3R's dynamic score of a sequence (Inception3D/Easi3R, "Estimating Disentangled Motion
//! from DUSt3R Without Training"): which tokens of each frame move, read off the decoder's
//! cross-attention of every pair the frame is in.
//!
//! Followed, at Inception3D/Easi3R @146a77d:
//! * `dust3r/model.py`, `AsymmetricCroCo3DStereo._get_attn_k`: per pair and decoder branch, the
//!   cross-attention **before the softmax** (`attn_before_softmax` of
//!   `croco/models/blocks.py` `CrossAttention.forward`) averaged over the query tokens: one map
//!   over the key tokens per (layer, head) channel ([`crate::compare::received::received_scores`]);
//! * `dust3r/cloud_opt/base_opt.py`, `BasePCOptimizer.aggregate_attention_maps`: the reference
//!   branch (`dec_blocks`, frame-i queries over frame-j keys) is collected on frame j, the source
//!   branch (`dec_blocks2`) on frame i; over the pairs a frame is in, the top-left token is set to
//!   the mean of its right and lower neighbours (the attention sink), then the mean μ and the
//!   spread σ (torch's `std`, n − 1 in the denominator, so each frame needs two pairs per branch);
//! * `BasePCOptimizer._init_from_views` (`use_atten_mask`), `fuse_attention_channels`: each of
//!   μ_ref, σ_ref, μ_src, σ_src is min-max normalised over all frames, tokens and channels
//!   (`(x − min) / (max − min + 10⁻⁶)`), averaged over the channels, and min-max normalised over
//!   all frames again; the score `(1 − μ_ref)·σ_ref·μ_src·(1 − σ_src)` is then min-max
//!   normalised per frame;
//! * `dust3r/cloud_opt/optimizer.py`, `get_motion_mask_from_attns`: the score map is upsampled
//!   bilinearly (`align_corners=False`) to the image and thresholded at
//!   `adaptive_multiotsu_variance` (`base_opt.py`) of all frames' pixels: multi-Otsu with 2, 3 and
//!   4 classes (256-bin histogram), the class count maximising the variance of the class means
//!   over √classes wins, its highest threshold is the cut; a pixel is dynamic above it.
//!
//! * `base_opt.py`, `cluster_attention_maps` (optional here, [`refine_kmeans`]): k-means with 64
//!   clusters on every frame's encoder tokens together, each token's score replaced by its
//!   cluster's mean score, min-max normalised per frame; Easi3R cuts its masks from this refined
//!   score. Their k-means is scikit-learn's (`random_state=42`); ours is seeded k-means++ and
//!   Lloyd's iterations, so the clusters are alike, not the same.

use crate::compare::received::received_scores;
use crate::dynamic::Mask;
use crate::error::{Error, Result};
use crate::prediction::{CrossAttention, Direction};
use crate::tensor::HostTensor;

/// The received scores of one pair `(i, j)` (frame i as view 1), `[layers, heads, tokens]` each.
#[derive(Clone, Debug)]
pub struct PairMaps {
    pub i: usize,
    pub j: usize,
    /// Reference branch (`dec_blocks`): over frame j's tokens.
    pub reference: HostTensor,
    /// Source branch (`dec_blocks2`): over frame i's tokens.
    pub source: HostTensor,
}

impl PairMaps {
    /// The maps of a pair from its kept q/k.
    pub fn from_attention(i: usize, j: usize, att: &CrossAttention) -> Result<Self> {
        Ok(Self { i, j, reference: received_scores(att, Direction::OneToTwo)?, source: received_scores(att, Direction::TwoToOne)? })
    }
}

/// Per frame and token (row-major over the token grid): the fused, normalised statistics and
/// the score.
#[derive(Clone, Debug, PartialEq)]
pub struct DynamicScores {
    /// `(rows, cols)` of the token grid.
    pub grid: (usize, usize),
    pub mu_ref: Vec<Vec<f32>>,
    pub sigma_ref: Vec<Vec<f32>>,
    pub mu_src: Vec<Vec<f32>>,
    pub sigma_src: Vec<Vec<f32>>,
    /// `(1 − μ_ref)·σ_ref·μ_src·(1 − σ_src)`, min-max normalised per frame.
    pub score: Vec<Vec<f32>>,
}

const EPS: f64 = 1e-6;

/// Easi3R's score of `frames` frames of `grid` tokens from the maps of their pairs (module doc).
pub fn dynamic_scores(frames: usize, grid: (usize, usize), pairs: &[PairMaps]) -> Result<DynamicScores> {
    let n = grid.0 * grid.1;
    if grid.0 < 2 || grid.1 < 2 {
        return Err(Error::invalid(format!("Easi3R: a {}×{} token grid has no neighbours for the sink token", grid.0, grid.1)));
    }
    let mut channels = None;
    // Per frame, the maps of each branch: `[pair][channel · n + token]`.
    let mut reference: Vec<Vec<&[f32]>> = vec![Vec::new(); frames];
    let mut source: Vec<Vec<&[f32]>> = vec![Vec::new(); frames];
    for p in pairs {
        for (what, t, frame) in [("reference", &p.reference, p.j), ("source", &p.source, p.i)] {
            let [l, h, k] = t.shape[..] else {
                return Err(Error::invalid(format!("Easi3R: pair ({}, {}) {what} map has shape {:?}, expected [layers, heads, tokens]", p.i, p.j, t.shape)));
            };
            if k != n || *channels.get_or_insert(l * h) != l * h {
                return Err(Error::invalid(format!(
                    "Easi3R: pair ({}, {}) {what} map has shape {:?}, expected [layers, heads, {n}] with {} channels like the first pair",
                    p.i,
                    p.j,
                    t.shape,
                    channels.unwrap_or(l * h)
                )));
            }
            if frame >= frames {
                return Err(Error::invalid(format!("Easi3R: pair ({}, {}) names a frame outside the {frames} frames", p.i, p.j)));
            }
        }
        reference[p.j].push(&p.reference.data);
        source[p.i].push(&p.source.data);
    }
    let c = channels.ok_or_else(|| Error::invalid("Easi3R: no pairs"))?;
    check_pairs(frames, &pairs.iter().map(|p| (p.i, p.j)).collect::<Vec<_>>())?;
    // Per frame: (μ, σ) of each branch.
    let stats = |maps: &[Vec<&[f32]>]| maps.iter().map(|m| mean_std(m, c, grid)).unzip::<_, _, Vec<_>, Vec<_>>();
    let (mu_r, sigma_r) = stats(&reference);
    let (mu_s, sigma_s) = stats(&source);
    let [mu_ref, sigma_ref, mu_src, sigma_src] = [&mu_r, &sigma_r, &mu_s, &sigma_s].map(|m| fuse(m, c, n));
    let score = (0..frames)
        .map(|f| {
            let s: Vec<f64> = (0..n).map(|t| (1.0 - mu_ref[f][t]) * sigma_ref[f][t] * mu_src[f][t] * (1.0 - sigma_src[f][t])).collect();
            min_max(&s)
        })
        .collect::<Vec<_>>();
    let to32 = |m: Vec<Vec<f64>>| m.into_iter().map(|v| v.into_iter().map(|x| x as f32).collect()).collect();
    Ok(DynamicScores { grid, mu_ref: to32(mu_ref), sigma_ref: to32(sigma_ref), mu_src: to32(mu_src), sigma_src: to32(sigma_src), score: to32(score) })
}

/// Whether `pairs` `(i, j)` of `frames` frames give each frame the two pairs per side that the
/// spread over pairs needs (as view 2, the reference side, and as view 1, the source side).
pub fn check_pairs(frames: usize, pairs: &[(usize, usize)]) -> Result<()> {
    for f in 0..frames {
        for (what, n) in [("view 2 (reference side)", pairs.iter().filter(|p| p.1 == f).count()), ("view 1 (source side)", pairs.iter().filter(|p| p.0 == f).count())] {
            if n < 2 {
                return Err(Error::invalid(format!(
                    "Easi3R: frame {f} is {what} in {n} pair(s); the spread over pairs needs at least 2 (a symmetric scene graph with two neighbours per frame)"
                )));
            }
        }
    }
    Ok(())
}

/// Mean and unbiased standard deviation over a frame's pair maps (`[c · n]` each), after the
/// sink token of each is replaced by the mean of its right and lower neighbours.
fn mean_std(maps: &[&[f32]], c: usize, grid: (usize, usize)) -> (Vec<f64>, Vec<f64>) {
    let n = grid.0 * grid.1;
    let value = |m: &[f32], ch: usize, t: usize| -> f64 {
        if t == 0 { (m[ch * n + 1] as f64 + m[ch * n + grid.1] as f64) / 2.0 } else { m[ch * n + t] as f64 }
    };
    let k = maps.len() as f64;
    let (mut mu, mut sigma) = (vec![0f64; c * n], vec![0f64; c * n]);
    for ch in 0..c {
        for t in 0..n {
            let mean = maps.iter().map(|m| value(m, ch, t)).sum::<f64>() / k;
            let var = maps.iter().map(|m| (value(m, ch, t) - mean).powi(2)).sum::<f64>() / (k - 1.0);
            mu[ch * n + t] = mean;
            sigma[ch * n + t] = var.sqrt();
        }
    }
    (mu, sigma)
}

/// `fuse_attention_channels`: min-max over everything, mean over channels, min-max again.
fn fuse(maps: &[Vec<f64>], c: usize, n: usize) -> Vec<Vec<f64>> {
    let (lo, hi) = bounds(maps.iter().flatten().copied());
    let fused: Vec<Vec<f64>> = maps.iter().map(|m| (0..n).map(|t| (0..c).map(|ch| (m[ch * n + t] - lo) / (hi - lo + EPS)).sum::<f64>() / c as f64).collect()).collect();
    let (lo, hi) = bounds(fused.iter().flatten().copied());
    fused.into_iter().map(|v| v.into_iter().map(|x| (x - lo) / (hi - lo + EPS)).collect()).collect()
}

fn bounds(values: impl Iterator<Item = f64>) -> (f64, f64) {
    values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)))
}

fn min_max(v: &[f64]) -> Vec<f64> {
    let (lo, hi) = bounds(v.iter().copied());
    v.iter().map(|x| (x - lo) / (hi - lo + EPS)).collect()
}

/// A token map `[rows · cols]` upsampled bilinearly to `width × height` pixels the way torch's
/// `interpolate(mode='bilinear', align_corners=False)` does (source `(d + ½)·in/out − ½`, clamped
/// at 0, the far neighbour clamped to the last cell).
pub fn upsample_bilinear(map: &[f32], grid: (usize, usize), width: usize, height: usize) -> Result<Vec<f32>> {
    let (rows, cols) = grid;
    if map.len() != rows * cols || rows == 0 || cols == 0 {
        return Err(Error::invalid(format!("upsampling: {} values for a {rows}×{cols} grid", map.len())));
    }
    let taps = |out: usize, inp: usize| -> Vec<(usize, usize, f32)> {
        let scale = inp as f32 / out as f32;
        (0..out)
            .map(|d| {
                let s = ((d as f32 + 0.5) * scale - 0.5).max(0.0);
                let i0 = (s.floor() as usize).min(inp - 1);
                let i1 = (i0 + 1).min(inp - 1);
                (i0, i1, s - i0 as f32)
            })
            .collect()
    };
    let (xs, ys) = (taps(width, cols), taps(height, rows));
    let mut out = Vec::with_capacity(width * height);
    for &(y0, y1, ly) in &ys {
        for &(x0, x1, lx) in &xs {
            let top = map[y0 * cols + x0] * (1.0 - lx) + map[y0 * cols + x1] * lx;
            let bottom = map[y1 * cols + x0] * (1.0 - lx) + map[y1 * cols + x1] * lx;
            out.push(top * (1.0 - ly) + bottom * ly);
        }
    }
    Ok(out)
}

/// Bins of the multi-Otsu histogram (skimage's default).
pub const OTSU_BINS: usize = 256;

/// skimage's `threshold_multiotsu(values, classes)`: the `classes − 1` thresholds (bin centres
/// of a 256-bin histogram over `[min, max]`) that maximise the between-class variance. `None`
/// when fewer than `classes` bins are occupied (skimage raises there).
pub fn multiotsu(values: &[f32], classes: usize) -> Option<Vec<f32>> {
    let (lo, hi) = values.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)));
    if classes < 2 || !(lo.is_finite() && hi.is_finite()) || lo == hi {
        return None;
    }
    let (hist, centres) = histogram(values, lo, hi);
    let occupied: Vec<usize> = (0..OTSU_BINS).filter(|&b| hist[b] > 0.0).collect();
    if occupied.len() < classes {
        return None;
    }
    if occupied.len() == classes {
        return Some(occupied[..classes - 1].iter().map(|&b| centres[b]).collect());
    }
    // Prefix sums of the bin probabilities and of their first moments (bin index as the value:
    // the criterion's maximiser does not change under the affine map to bin centres).
    let total: f64 = hist.iter().sum();
    let (mut p, mut s) = (vec![0f64; OTSU_BINS + 1], vec![0f64; OTSU_BINS + 1]);
    for b in 0..OTSU_BINS {
        p[b + 1] = p[b] + hist[b] / total;
        s[b + 1] = s[b] + b as f64 * hist[b] / total;
    }
    // Class (a, b]: bins a+1 ..= b, as prefix indices a+1 .. b+1.
    let term = |a: usize, b: usize| {
        let w = p[b] - p[a];
        if w > 0.0 { (s[b] - s[a]).powi(2) / w } else { 0.0 }
    };
    let m = classes - 1;
    let mut idx: Vec<usize> = (0..m).collect();
    let (mut best, mut best_idx) = (f64::NEG_INFINITY, idx.clone());
    loop {
        let mut v = term(0, idx[0] + 1);
        for k in 1..m {
            v += term(idx[k - 1] + 1, idx[k] + 1);
        }
        v += term(idx[m - 1] + 1, OTSU_BINS);
        if v > best {
            best = v;
            best_idx.clone_from(&idx);
        }
        // Next combination of m increasing indices in 0 ..= OTSU_BINS − 2 (every class ≥ 1 bin).
        let mut k = m;
        loop {
            if k == 0 {
                return Some(best_idx.iter().map(|&b| centres[b]).collect());
            }
            k -= 1;
            if idx[k] < OTSU_BINS - 1 - (m - k) {
                idx[k] += 1;
                for r in k + 1..m {
                    idx[r] = idx[r - 1] + 1;
                }
                break;
            }
        }
    }
}

/// numpy's `histogram(values, 256, range=(lo, hi))` (the last bin closed) and the bin centres.
fn histogram(values: &[f32], lo: f32, hi: f32) -> (Vec<f64>, Vec<f32>) {
    let (lo64, hi64) = (lo as f64, hi as f64);
    let edge = |i: usize| if i == OTSU_BINS { hi64 } else { lo64 + (hi64 - lo64) * i as f64 / OTSU_BINS as f64 };
    let mut hist = vec![0f64; OTSU_BINS];
    for &v in values {
        let v = v as f64;
        let mut b = (((v - lo64) / (hi64 - lo64)) * OTSU_BINS as f64) as usize;
        b = b.min(OTSU_BINS - 1);
        if b > 0 && v < edge(b) {
            b -= 1;
        } else if b < OTSU_BINS - 1 && v >= edge(b + 1) {
            b += 1;
        }
        hist[b] += 1.0;
    }
    let centres = (0..OTSU_BINS).map(|i| ((edge(i) + edge(i + 1)) / 2.0) as f32).collect();
    (hist, centres)
}

/// Easi3R's `adaptive_multiotsu_variance`: of multi-Otsu with 2, 3 and 4 classes, the one whose
/// class means vary most (population variance of the means / √classes); its highest threshold.
/// A class count whose thresholds leave a class empty (or that skimage would refuse) is skipped.
pub fn adaptive_threshold(values: &[f32]) -> Option<f32> {
    let mut best: Option<(f64, f32)> = None;
    for classes in 2..=4 {
        let Some(th) = multiotsu(values, classes) else { continue };
        let (mut sum, mut count) = (vec![0f64; classes], vec![0usize; classes]);
        for &v in values {
            // np.digitize: the number of thresholds ≤ v.
            let r = th.iter().filter(|&&t| t <= v).count();
            sum[r] += v as f64;
            count[r] += 1;
        }
        if count.contains(&0) {
            continue;
        }
        let means: Vec<f64> = sum.iter().zip(&count).map(|(s, &c)| s / c as f64).collect();
        let avg = means.iter().sum::<f64>() / classes as f64;
        let var = means.iter().map(|m| (m - avg).powi(2)).sum::<f64>() / classes as f64;
        let score = var / (classes as f64).sqrt();
        if best.is_none_or(|(b, _)| score > b) {
            best = Some((score, th[classes - 2]));
        }
    }
    best.map(|(_, t)| t)
}

/// Per-frame masks at `width × height` pixels: each frame's score upsampled and cut at the
/// adaptive threshold of all frames' pixels (module doc); also returns the threshold.
pub fn dynamic_masks(scores: &DynamicScores, width: usize, height: usize) -> Result<(Vec<Mask>, f32)> {
    let up = scores.score.iter().map(|s| upsample_bilinear(s, scores.grid, width, height)).collect::<Result<Vec<_>>>()?;
    let all: Vec<f32> = up.iter().flatten().copied().collect();
    let cut = adaptive_threshold(&all).ok_or_else(|| Error::invalid("Easi3R: the dynamic score is the same everywhere; no threshold separates it"))?;
    let masks = up.into_iter().map(|u| Mask::new(width, height, u.into_iter().map(|v| v > cut).collect())).collect::<Result<Vec<_>>>()?;
    Ok((masks, cut))
}

/// A sequence's Easi3R result as `reconstruct --attn-dynamic` writes it into scene.safetensors
/// and the app shows it: the score per frame over the token grid, the masks at the frames'
/// pixels and the threshold that cut them.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameMasks {
    /// `(rows, cols)` of the token grid.
    pub grid: (usize, usize),
    pub score: Vec<Vec<f32>>,
    pub masks: Vec<Mask>,
    pub threshold: f32,
}

/// The tensor names in scene.safetensors.
pub const SCORE_KEY: &str = "dyn_attn.score";
pub const MASK_KEY: &str = "dyn_attn";
pub const THRESHOLD_KEY: &str = "dyn_attn.threshold";

impl FrameMasks {
    /// The masks of `scores` at `width × height` pixels ([`dynamic_masks`]).
    pub fn new(scores: &DynamicScores, width: usize, height: usize) -> Result<Self> {
        let (masks, threshold) = dynamic_masks(scores, width, height)?;
        Ok(Self { grid: scores.grid, score: scores.score.clone(), masks, threshold })
    }

    /// Those of a scene.safetensors (`dyn_attn.score` `[frames, rows, cols]`, `dyn_attn`
    /// `[frames, H, W]` u8, `dyn_attn.threshold`), `None` when it has none.
    pub fn read(path: &std::path::Path) -> Result<Option<Self>> {
        let f = crate::prediction::SafetensorsFile::open(path)?;
        let Some(score) = f.f32_opt(SCORE_KEY)? else { return Ok(None) };
        let (masks, threshold) = (f.f32(MASK_KEY)?, f.f32(THRESHOLD_KEY)?);
        let (&[n, rows, cols], &[m, h, w], &[_]) = (&score.shape[..], &masks.shape[..], &threshold.shape[..]) else {
            return Err(Error::file(path, format!("`{SCORE_KEY}` {:?}, `{MASK_KEY}` {:?}, `{THRESHOLD_KEY}` {:?}: expected [frames, rows, cols], [frames, H, W], [1]", score.shape, masks.shape, threshold.shape)));
        };
        if m != n {
            return Err(Error::file(path, format!("`{SCORE_KEY}` has {n} frames but `{MASK_KEY}` {m}")));
        }
        let score = score.data.chunks_exact(rows * cols).map(<[f32]>::to_vec).collect();
        let masks = masks.data.chunks_exact(h * w).map(|d| Mask::new(w, h, d.iter().map(|&v| v != 0.0).collect())).collect::<Result<_>>()?;
        Ok(Some(Self { grid: (rows, cols), score, masks, threshold: threshold.data[0] }))
    }
}

/// [`crate::scene::pipeline::reconstruct`], with Easi3R's masks when `opts.keep_attention`:
/// each pair's q/k are reduced to its received maps as the pair comes (then dropped), and the
/// masks are cut after the alignment. A plan that gives some frame fewer than two pairs per side
/// runs without them, with a note saying why (so does a score with nothing to cut).
pub fn reconstruct_with_masks(engine: &crate::engine::Engine, paths: &[std::path::PathBuf], opts: &crate::scene::pipeline::ReconstructOptions, ctl: &crate::scene::pipeline::Control<'_>) -> Result<crate::scene::pipeline::Reconstruction> {
    use crate::scene::pipeline::{planned_pairs, reconstruct};
    let (pairs, _) = planned_pairs(&opts.graph, paths.len(), opts.still)?;
    let usable = if opts.keep_attention { check_pairs(paths.len(), &pairs).err() } else { None };
    let opts = crate::scene::pipeline::ReconstructOptions { keep_attention: opts.keep_attention && usable.is_none(), ..opts.clone() };
    let mut maps = Vec::new();
    let mut rec = reconstruct(engine, paths, &opts, ctl, |i, j, pred| {
        if let Some(att) = pred.attention.as_ref().filter(|_| opts.keep_attention) {
            maps.push(PairMaps::from_attention(i, j, att)?);
        }
        Ok(())
    })?;
    if let Some(e) = usable {
        rec.notes.push(format!("no Easi3R masks: {e}"));
    } else if opts.keep_attention {
        let (w, h) = rec.scene.frames.first().map(|f| (f.width, f.height)).unwrap_or_default();
        let p = engine.config().patch_size;
        match dynamic_scores(paths.len(), (h / p, w / p), &maps).and_then(|s| FrameMasks::new(&s, w, h)) {
            Ok(m) => rec.attn_dynamic = Some(m),
            Err(e) => rec.notes.push(format!("no Easi3R masks: {e}")),
        }
    }
    Ok(rec)
}

/// How far two mask sequences agree: IoU per frame and over all frames' pixels together (1 where
/// both are empty).
#[derive(Clone, Debug, PartialEq)]
pub struct MaskIou {
    pub frames: Vec<f64>,
    pub all: f64,
}

/// [`MaskIou`] of `a` against `b`, frame by frame (the same count and sizes, else an error naming
/// the frame).
pub fn mask_iou(a: &[Mask], b: &[Mask]) -> Result<MaskIou> {
    if a.len() != b.len() {
        return Err(Error::invalid(format!("mask IoU: {} frames against {}", a.len(), b.len())));
    }
    let (mut inter, mut union) = (0usize, 0usize);
    let mut frames = Vec::with_capacity(a.len());
    for (f, (x, y)) in a.iter().zip(b).enumerate() {
        x.check_size(y, &format!("mask IoU of frame {f}"))?;
        let (i, u) = x.overlap(y)?;
        frames.push(if u == 0 { 1.0 } else { i as f64 / u as f64 });
        (inter, union) = (inter + i, union + u);
    }
    Ok(MaskIou { frames, all: if union == 0 { 1.0 } else { inter as f64 / union as f64 } })
}

/// Easi3R's masks against the pointmap-flow masks and the truth, where each is there.
#[derive(Clone, Debug, PartialEq)]
pub struct Agreement {
    pub attn_flow: Option<MaskIou>,
    pub attn_truth: Option<MaskIou>,
    pub flow_truth: Option<MaskIou>,
}

/// [`Agreement`] of Easi3R's masks `attn` with the pointmap-flow masks `flow` and the true `truth`.
pub fn agreement(attn: &[Mask], flow: Option<&[Mask]>, truth: Option<&[Mask]>) -> Result<Agreement> {
    let iou = |a: Option<&[Mask]>, b: Option<&[Mask]>| a.zip(b).map(|(a, b)| mask_iou(a, b)).transpose();
    Ok(Agreement { attn_flow: iou(Some(attn), flow)?, attn_truth: iou(Some(attn), truth)?, flow_truth: iou(flow, truth)? })
}

/// Easi3R's k-means refinement of `scores` (module doc): `features[f]` holds frame f's encoder
/// tokens `[tokens, C]`. Returns the refined scores (μ and σ kept) and each token's cluster.
pub fn refine_kmeans(scores: &DynamicScores, features: &[HostTensor], clusters: usize, seed: u64) -> Result<(DynamicScores, Vec<Vec<usize>>)> {
    let n = scores.grid.0 * scores.grid.1;
    if features.len() != scores.score.len() {
        return Err(Error::invalid(format!("Easi3R k-means: {} feature maps for {} frames", features.len(), scores.score.len())));
    }
    let c = features.first().map_or(0, |f| f.shape.get(1).copied().unwrap_or(0));
    if let Some((f, t)) = features.iter().enumerate().find(|(_, t)| t.shape != [n, c]) {
        return Err(Error::invalid(format!("Easi3R k-means: frame {f}'s features have shape {:?}, expected [{n}, {c}]", t.shape)));
    }
    if clusters == 0 || c == 0 {
        return Err(Error::invalid("Easi3R k-means: no clusters or no feature channels"));
    }
    let points: Vec<f32> = features.iter().flat_map(|t| t.data.iter().copied()).collect();
    let labels = kmeans(&points, c, clusters, seed);
    let all: Vec<f64> = scores.score.iter().flatten().map(|&v| v as f64).collect();
    let k = labels.iter().max().map_or(0, |m| m + 1);
    let (mut sum, mut count) = (vec![0f64; k], vec![0usize; k]);
    for (&l, &v) in labels.iter().zip(&all) {
        sum[l] += v;
        count[l] += 1;
    }
    let refined: Vec<Vec<f32>> = labels
        .chunks(n)
        .map(|frame| min_max(&frame.iter().map(|&l| sum[l] / count[l] as f64).collect::<Vec<_>>()).into_iter().map(|v| v as f32).collect())
        .collect();
    let per_frame = labels.chunks(n).map(<[usize]>::to_vec).collect();
    Ok((DynamicScores { score: refined, ..scores.clone() }, per_frame))
}

/// Labels of `points` (`[M, c]` row-major) by k-means: k-means++ seeding from `seed`, then
/// Lloyd's iterations until no label changes (at most 300, scikit-learn's `max_iter`); an
/// emptied cluster keeps its centre. Distances come from one GEMM per iteration.
fn kmeans(points: &[f32], c: usize, k: usize, seed: u64) -> Vec<usize> {
    let m = points.len() / c;
    let k = k.min(m);
    let row = |i: usize| &points[i * c..(i + 1) * c];
    let dist2 = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| ((x - y) as f64).powi(2)).sum::<f64>();
    let mut rng = crate::dynamic::camera::SplitMix64(seed);
    let mut uniform = || (rng.next() >> 11) as f64 / (1u64 << 53) as f64;
    let mut centres: Vec<f32> = row(((uniform() * m as f64) as usize).min(m - 1)).to_vec();
    let mut nearest: Vec<f64> = (0..m).map(|i| dist2(row(i), &centres[..c])).collect();
    while centres.len() < k * c {
        let total: f64 = nearest.iter().sum();
        let pick = if total > 0.0 {
            let mut r = uniform() * total;
            nearest.iter().position(|&d| {
                r -= d;
                r < 0.0
            }).unwrap_or(m - 1)
        } else {
            ((uniform() * m as f64) as usize).min(m - 1)
        };
        let new = row(pick).to_vec();
        nearest.iter_mut().enumerate().for_each(|(i, d)| *d = d.min(dist2(row(i), &new)));
        centres.extend(new);
    }
    let norms: Vec<f32> = (0..m).map(|i| row(i).iter().map(|v| v * v).sum()).collect();
    let mut labels = vec![usize::MAX; m];
    let mut cross = vec![0f32; m * k];
    for _ in 0..300 {
        // ‖x − μ‖² = ‖x‖² − 2 x·μ + ‖μ‖²: the cross term for every point and centre at once.
        // SAFETY: `points` is m × c and `centres` k × c, row-major; `cross` is m × k.
        unsafe {
            matrixmultiply::sgemm(m, c, k, 1.0, points.as_ptr(), c as isize, 1, centres.as_ptr(), 1, c as isize, 0.0, cross.as_mut_ptr(), k as isize, 1);
        }
        let cnorm: Vec<f32> = centres.chunks(c).map(|r| r.iter().map(|v| v * v).sum()).collect();
        let mut changed = false;
        for (i, (label, norm)) in labels.iter_mut().zip(&norms).enumerate() {
            let d = |j: usize| norm - 2.0 * cross[i * k + j] + cnorm[j];
            let best = (0..k).fold(0, |b, j| if d(j) < d(b) { j } else { b });
            changed |= *label != best;
            *label = best;
        }
        if !changed {
            break;
        }
        let (mut sums, mut counts) = (vec![0f64; k * c], vec![0usize; k]);
        for (i, &l) in labels.iter().enumerate() {
            counts[l] += 1;
            sums[l * c..(l + 1) * c].iter_mut().zip(row(i)).for_each(|(s, &v)| *s += v as f64);
        }
        for ((centre, sum), &count) in centres.chunks_mut(c).zip(sums.chunks(c)).zip(&counts) {
            if count > 0 {
                centre.iter_mut().zip(sum).for_each(|(cv, s)| *cv = (s / count as f64) as f32);
            }
        }
    }
    labels
}
