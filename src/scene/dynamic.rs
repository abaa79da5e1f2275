//! Per-frame dynamic masks of a sequence from the pairwise dynamic analysis
//! (`crate::dynamic::analysis`) of **every pair of the scene graph**, not only of consecutive
//! frames: a pair k frames apart sees k times an object's per-frame motion, so wide pairs find slow
//! objects that neighbours miss.
//!
//! The rule:
//! * Each unordered pair {a, b} of the graph is analysed once, the order with a < b as the forward
//!   run and the other order, when predicted, as its reverse (the analysis brings the two passes to
//!   one scale). It gives frame b's dynamic mask, and frame a's when the reverse exists. Its
//!   thresholds are the analysis's: τ raised to the pair's own noise ([`crate::dynamic::analysis::Noise`]).
//! * A pixel counts in a pair only where that pair can judge it: its flow and camera flow are
//!   known, it is matched, (with both orders) not occluded, and both passes' confidences at it
//!   are above the analysis's confidence threshold. A network's outliers come with a low
//!   confidence, and one pass's outlier looks exactly like motion; marking it would take the
//!   pixel's good predictions out of the alignment too, while unmarked it weighs little in the
//!   loss (`ln conf`). Measured on a still 10-frame consecutive sequence (2 % outliers per pass),
//!   before the support rule below: 1.64 % marked without this rule, 0.62 % with it (the end frames, judged by one pair each,
//!   had twice the others' false pixels), and the first frame of a 14-frame sequence at
//!   8 px/frame went from IoU 0.66 to 0.79. A chain's verdict obeys the same rule at the judged
//!   frame's pixel in its first or last link; losing the track at every link's doubtful pixels
//!   instead cost the slow objects a tenth of their IoU.
//! * Each pair's threshold is the analysis's τ raised to 3× the pair's own flow noise. In a
//!   sequence τ is [`SEQUENCE_TAU`] = 1 px, a third of a single pair's 3 px: the vote below, not
//!   the threshold, keeps the noise out, and a slow object is only found where a pair's
//!   displacement clears the threshold.
//! * A frame's pixel is dynamic when the pairs that judge it say so with more than half of their
//!   weight, each pair weighted by its frame gap |a − b| (wider pairs see more of the motion, and
//!   are more often right about it). With consecutive pairs only, an inner frame's two neighbours
//!   must both say so unless only one can judge the pixel: one pass's outliers and edge
//!   mismatches stay out (with "at least half" a still 8-frame sequence had 4.6 % marked at
//!   τ = 1 px, with "more than half" 1.1 %).
//! * Frame pairs up to [`super::chains::MAX_CHAIN_GAP`] apart that the graph does not predict but
//!   that a chain of predicted neighbouring pairs joins vote too, weighted by their gap
//!   ([`super::chains`]): with consecutive pairs only, they are what sees a slow object.
//! * Support and hysteresis, per frame, on that vote (the *strong* verdict):
//!   1. A strong pixel stays only with at least [`MIN_SUPPORT`] strong pixels among its eight
//!      neighbours: a moving object is a region, while a single pass's noise and outliers flag
//!      lone pixels, most of all where one pair alone judges a frame (the ends of a consecutive
//!      sequence). Consecutive pairs at 8 px/frame, 14 frames: 266 of frame 0's 320 false pixels
//!      were the verdicts of the pair (0, 1), scattered over the image; only 30 of those lay in
//!      the background that the mover covers in frame 1, which the occlusion check missed. At
//!      1 px/frame, 8 frames: 206 of frame 0's 336 false pixels had no marked neighbour.
//!   2. The kept pixels that a chain called dynamic are seeds: they grow over their 4-neighbours
//!      that carry *weak* evidence (the pairs and chains with more than half of the weight put
//!      the pixel above [`WEAK_RATIO`] of their threshold) and whose depth differs from the
//!      grower's by at most [`DEPTH_STEP`] (relative). A chain keeps only a part of a slow
//!      object's pixels (tracks end at flow edges and occlusions), while the two consecutive
//!      pairs it leaves see its half a pixel of motion at 0.5–0.7 of their threshold, against a
//!      median of 0.1 on static pixels; the depth step keeps the growth on the object (its
//!      outline is a depth edge), and the weak evidence keeps it off the floor where an object
//!      touches it. Only chains' verdicts seed: a pair's are what the vote already used, and
//!      seeding from them let the growth run along occlusion outlines and over the near floor
//!      with `complete` (per-frame IoU at 1 px/frame 0.80 instead of 0.95).
//!   3. A pixel with at least [`CLOSE_NEIGHBOURS`] of its eight neighbours marked is marked too:
//!      the holes that a noisy or occluded pixel leaves inside an object.
//! * Pixels that a dynamic-mask head (when the checkpoint has one) puts above ½ in any pair are
//!   dynamic too.
//!
//! Measured (8 frames of three spheres at 128×96, per-frame IoU, minimum over the frames; still
//! sequences: pixels marked), before → after support and hysteresis:
//!
//! | graph | 0.5 px/frame | 1 px/frame | 10 px/frame | still |
//! |---|---|---|---|---|
//! | consecutive | 0.40 → 0.92 | 0.65 → 0.93 | 0.74 → 0.86 | 1.56 % → 0.17 % |
//! | `swin-3` | 0.55 → 0.87 | 0.85 → 0.91 | 0.81 → 0.92 | 1.13 % → 0.27 % |
//! | `complete` | 0.78 → 0.84 | 0.91 → 0.95 | 0.87 → 0.94 | 1.01 % → 0.37 % |
//!
//! Frame 0 of 14 consecutive frames at 8 px/frame: 0.66 → 0.87. With the confidence rule above
//! as well: consecutive 0.92–0.97 at 0.5 px/frame and 0.94–0.99 at 1 px/frame, frame 0 of the
//! 14 frames 0.89, a still 10-frame consecutive sequence 0.35 % marked.
//!
//! Leaving a few too many pixels out of the alignment costs little; keeping a moving one bends
//! the trajectory and leaves ghosts in the static cloud.

use std::collections::{BTreeMap, BTreeSet};

use rayon::prelude::*;

use super::chains::{Link, MAX_CHAIN_GAP, chain_verdicts, unfollowable};
use super::pairs::PairSet;
use crate::confidence::ConfidenceFilter;
use crate::dynamic::analysis::{AnalyzeParams, Geometry};
use crate::dynamic::masks::BEHIND_MARGIN;
use crate::dynamic::{Mask, ScalarMap};

/// τ of the sequence masks, pixels (module doc).
pub const SEQUENCE_TAU: f32 = 1.0;

/// A strong pixel needs this many strong pixels among its eight neighbours to stay (module doc).
pub const MIN_SUPPORT: usize = 2;

/// The fraction of a judge's threshold above which it counts as weak evidence (module doc).
/// Measured with consecutive pairs (8 frames, minimum per-frame IoU at 0.5 / 1 / 10 px/frame):
/// 0.4 gives 0.92 / 0.93 / 0.86; 0.5 leaves holes in the slowest movers (0.78 / 0.93 / 0.86);
/// 0.3 lets the growth into the static scene (0.92 / 0.90 / 0.84, a still sequence 0.24 %
/// marked against 0.17 %).
pub const WEAK_RATIO: f32 = 0.4;

/// The largest relative depth step the growth crosses: above the few percent by which one
/// pass's depths of neighbouring pixels on one surface differ, below an object's step to what
/// lies behind it (as [`BEHIND_MARGIN`] for a point behind a surface). Measured as
/// [`WEAK_RATIO`]: 3 % and 10 % within 0.01 of 5 %; without the depth test 0.88 / 0.90 / 0.83
/// (and `swin-3` at 0.5 px/frame 0.83 against 0.87).
pub const DEPTH_STEP: f32 = BEHIND_MARGIN;

/// A pixel with this many of its eight neighbours marked is marked too (module doc).
pub const CLOSE_NEIGHBOURS: usize = 5;

/// The analysis settings of the sequence masks: a pair's defaults with τ = [`SEQUENCE_TAU`].
pub fn sequence_params() -> AnalyzeParams {
    AnalyzeParams { tau: SEQUENCE_TAU, ..AnalyzeParams::default() }
}

/// The pixels of one view of a pair whose prediction is in doubt: the lower confidence of its two
/// passes (the forward one alone without a reverse) is not above `min_conf`.
fn doubtful(conf: &ScalarMap, reverse: Option<&ScalarMap>, min_conf: f32) -> Mask {
    let keep = ConfidenceFilter::above(min_conf);
    Mask { width: conf.width, height: conf.height, data: conf.data.iter().enumerate().map(|(k, &c)| !keep.keeps(reverse.map_or(c, |r| c.min(r.data[k])))).collect() }
}

/// A judge's ratios with NaN (no verdict) at the pixels `out`.
fn judged<'a>(ratio: &'a ScalarMap, out: &'a Mask) -> impl Iterator<Item = f32> + 'a {
    ratio.data.iter().zip(&out.data).map(|(&r, &o)| if o { f32::NAN } else { r })
}

/// The evidence about one frame's pixels: the summed weights of the judges (pairs and chains
/// that can judge the pixel), of those that call it dynamic, and of those that give weak evidence
/// ([`WEAK_RATIO`]); and whether a chain called it dynamic.
struct Evidence {
    weight: Vec<f32>,
    strong: Vec<f32>,
    weak: Vec<f32>,
    chain: Vec<bool>,
}

impl Evidence {
    fn new(len: usize) -> Self {
        Self { weight: vec![0.0; len], strong: vec![0.0; len], weak: vec![0.0; len], chain: vec![false; len] }
    }

    /// One judge's verdict: per pixel its dynamic error over its threshold, NaN where it cannot
    /// judge.
    fn add(&mut self, ratio: impl Iterator<Item = f32>, weight: f32, chain: bool) {
        for (k, r) in ratio.enumerate() {
            if r.is_finite() {
                self.weight[k] += weight;
                if r > 1.0 {
                    self.strong[k] += weight;
                    self.chain[k] |= chain;
                }
                if r > WEAK_RATIO {
                    self.weak[k] += weight;
                }
            }
        }
    }

    /// The frame's mask from its evidence and its depth (module doc).
    fn mask(&self, width: usize, height: usize, depth: Option<&ScalarMap>) -> Mask {
        let majority = |votes: &[f32]| -> Vec<bool> { votes.iter().zip(&self.weight).map(|(&v, &w)| w > 0.0 && 2.0 * v > w).collect() };
        let (strong, weak) = (majority(&self.strong), majority(&self.weak));
        let neighbours8 = |k: usize| {
            let (x, y) = (k % width, k / width);
            let (xs, ys) = (x.saturating_sub(1)..(x + 2).min(width), y.saturating_sub(1)..(y + 2).min(height));
            ys.flat_map(move |v| xs.clone().map(move |u| v * width + u)).filter(move |&q| q != k)
        };
        let mut marked: Vec<bool> = (0..strong.len()).map(|k| strong[k] && neighbours8(k).filter(|&q| strong[q]).count() >= MIN_SUPPORT).collect();
        if let Some(depth) = depth {
            let continuous = |a: f32, b: f32| a > 0.0 && b > 0.0 && (a - b).abs() <= DEPTH_STEP * a.min(b);
            let mut grow: Vec<usize> = (0..marked.len()).filter(|&k| marked[k] && self.chain[k]).collect();
            while let Some(k) = grow.pop() {
                let (x, y) = (k % width, k / width);
                let next = [(x > 0).then(|| k - 1), (x + 1 < width).then(|| k + 1), (y > 0).then(|| k - width), (y + 1 < height).then(|| k + width)];
                for q in next.into_iter().flatten() {
                    if !marked[q] && weak[q] && continuous(depth.data[k], depth.data[q]) {
                        marked[q] = true;
                        grow.push(q);
                    }
                }
            }
        }
        let data = (0..marked.len()).map(|k| marked[k] || neighbours8(k).filter(|&q| marked[q]).count() >= CLOSE_NEIGHBOURS).collect();
        Mask { width, height, data }
    }
}

/// The masks and a note per pair the analysis could not use.
pub fn dynamic_masks(pairs: &PairSet, params: &AnalyzeParams) -> (Vec<Mask>, Vec<String>) {
    let mut evidence: Vec<Evidence> = pairs.frames.iter().map(|f| Evidence::new(f.width * f.height)).collect();
    // Each frame's depth from the first pair that has it (relative steps only: any pass's scale).
    let mut depth: Vec<Option<ScalarMap>> = vec![None; pairs.frames.len()];
    let mut notes = Vec::new();
    let mut links = BTreeMap::new();
    let unordered: BTreeSet<(usize, usize)> = pairs.pairs.iter().map(|p| (p.i.min(p.j), p.i.max(p.j))).collect();
    for &(a, b) in &unordered {
        let (fwd, rev) = match (pairs.find(a, b), pairs.find(b, a)) {
            (Some(f), r) => ((a, b, f), r),
            (None, Some(r)) => ((b, a, r), None),
            (None, None) => unreachable!("collected from the pairs"),
        };
        let (v1, v2, f) = fwd;
        let g = match Geometry::new(&pairs.pairs[f].points, rev.map(|r| &pairs.pairs[r].points), params) {
            Ok(g) => g,
            Err(e) => {
                notes.push(format!("pair ({v1}, {v2}): dynamic analysis failed ({e})"));
                continue;
            }
        };
        if !g.pnp_ok {
            notes.push(format!("pair ({v1}, {v2}): no relative pose (PnP failed), no dynamic evidence from it"));
            continue;
        }
        let m = g.masks(params.tau, params.t);
        let (ratio1, ratio2) = g.dynamic_ratios(params.tau);
        let gap = v1.abs_diff(v2) as f32;
        let (fwd_pts, rev_pts) = (&pairs.pairs[f].points, rev.map(|r| &pairs.pairs[r].points));
        let doubtful1 = doubtful(&fwd_pts.conf1, rev_pts.map(|r| &r.conf2), params.conf_threshold);
        let doubtful2 = doubtful(&fwd_pts.conf2, rev_pts.map(|r| &r.conf1), params.conf_threshold);
        // A pixel counts only where the pair can judge it: matched, not occluded, not in doubt.
        evidence[v2].add(judged(&ratio2, &unfollowable(&g.unmatched2, m.occ2.as_ref()).or(&doubtful2)), gap, false);
        if let (Some(r1), Some(u1)) = (&ratio1, &g.unmatched1) {
            evidence[v1].add(judged(r1, &unfollowable(u1, m.occ1.as_ref()).or(&doubtful1)), gap, false);
        }
        depth[v1].get_or_insert_with(|| g.depth1.clone());
        depth[v2].get_or_insert_with(|| g.depth2.clone());
        if v2 == v1 + 1 {
            links.insert(v1, (g, m, doubtful1, doubtful2));
        }
    }
    // Chains of neighbouring pairs judge the frame pairs the graph has no prediction for.
    let chain_links: BTreeMap<usize, Link> = links.iter().map(|(&a, (g, m, _, _))| (a, Link::new(g, m))).collect();
    let frames = pairs.frames.len();
    let chains: Vec<(usize, Vec<&Link>)> = (0..frames)
        .flat_map(|i| (2..=MAX_CHAIN_GAP).map(move |gap| (i, i + gap)))
        .filter(|&(i, j)| j < frames && !unordered.contains(&(i, j)))
        .filter_map(|(i, j)| Some((i, (i..j).map(|a| chain_links.get(&a)).collect::<Option<Vec<_>>>()?)))
        .collect();
    let verdicts: Vec<_> = chains.par_iter().flat_map_iter(|(i, links)| chain_verdicts(*i, links, params.tau, params.t, params.conf_threshold).into_iter().map(move |v| (*i, v))).collect();
    for (i, v) in verdicts {
        // The judged frame's own pixel in the chain's first or last link.
        let doubtful = if v.frame == i { &links[&i].2 } else { &links[&(v.frame - 1)].3 };
        evidence[v.frame].add(judged(&v.ratio, doubtful), v.gap as f32, true);
    }
    let mut masks: Vec<Mask> = pairs.frames.iter().zip(&evidence).zip(&depth).map(|((f, e), d)| e.mask(f.width, f.height, d.as_ref())).collect();
    for p in &pairs.pairs {
        for (frame, prob) in [(p.i, &p.points.dyn_prob1), (p.j, &p.points.dyn_prob2)] {
            if let Some(prob) = prob {
                masks[frame].data.iter_mut().zip(&prob.data).for_each(|(m, &v)| *m |= v > 0.5);
            }
        }
    }
    (masks, notes)
}
