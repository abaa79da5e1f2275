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
//!   loss (`ln conf`). Measured on a still 10-frame consecutive sequence (2 % outliers per pass):
//!   1.64 % marked without this rule, 0.62 % with it (the end frames, judged by one pair each,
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
//! * Pixels that a dynamic-mask head (when the checkpoint has one) puts above ½ in any pair are
//!   dynamic too.
//!
//! Leaving a few too many pixels out of the alignment costs little; keeping a moving one bends
//! the trajectory and leaves ghosts in the static cloud.

use std::collections::{BTreeMap, BTreeSet};

use rayon::prelude::*;

use super::chains::{Link, MAX_CHAIN_GAP, chain_verdicts};
use super::pairs::PairSet;
use crate::confidence::ConfidenceFilter;
use crate::dynamic::analysis::{AnalyzeParams, Geometry};
use crate::dynamic::{Mask, ScalarMap};

/// τ of the sequence masks, pixels (module doc).
pub const SEQUENCE_TAU: f32 = 1.0;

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

/// The masks and a note per pair the analysis could not use.
pub fn dynamic_masks(pairs: &PairSet, params: &AnalyzeParams) -> (Vec<Mask>, Vec<String>) {
    let sizes: Vec<usize> = pairs.frames.iter().map(|f| f.width * f.height).collect();
    let mut votes: Vec<Vec<f32>> = sizes.iter().map(|&n| vec![0.0; n]).collect();
    let mut weight: Vec<Vec<f32>> = votes.clone();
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
        let gap = v1.abs_diff(v2) as f32;
        let (fwd_pts, rev_pts) = (&pairs.pairs[f].points, rev.map(|r| &pairs.pairs[r].points));
        let doubtful1 = doubtful(&fwd_pts.conf1, rev_pts.map(|r| &r.conf2), params.conf_threshold);
        let doubtful2 = doubtful(&fwd_pts.conf2, rev_pts.map(|r| &r.conf1), params.conf_threshold);
        let mut vote = |frame: usize, err: &crate::dynamic::ScalarMap, dynamic: &Mask, unmatched: &Mask, occluded: Option<&Mask>, doubtful: &Mask| {
            for k in 0..err.data.len() {
                if err.data[k].is_finite() && !unmatched.data[k] && !occluded.is_some_and(|o| o.data[k]) && !doubtful.data[k] {
                    weight[frame][k] += gap;
                    if dynamic.data[k] {
                        votes[frame][k] += gap;
                    }
                }
            }
        };
        vote(v2, &g.dyn_err2, &m.dyn2, &g.unmatched2, m.occ2.as_ref(), &doubtful2);
        if let (Some(e1), Some(d1), Some(u1)) = (&g.dyn_err1, &m.dyn1, &g.unmatched1) {
            vote(v1, e1, d1, u1, m.occ1.as_ref(), &doubtful1);
        }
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
        let gap = v.gap as f32;
        // The judged frame's own pixel in the chain's first or last link.
        let doubtful = if v.frame == i { &links[&i].2 } else { &links[&(v.frame - 1)].3 };
        for (k, &r) in v.ratio.data.iter().enumerate() {
            if r.is_finite() && !doubtful.data[k] {
                weight[v.frame][k] += gap;
                if r > 1.0 {
                    votes[v.frame][k] += gap;
                }
            }
        }
    }
    let mut masks: Vec<Mask> = pairs
        .frames
        .iter()
        .enumerate()
        .map(|(n, f)| Mask {
            width: f.width,
            height: f.height,
            data: votes[n].iter().zip(&weight[n]).map(|(&v, &w)| w > 0.0 && 2.0 * v > w).collect(),
        })
        .collect();
    for p in &pairs.pairs {
        for (frame, prob) in [(p.i, &p.points.dyn_prob1), (p.j, &p.points.dyn_prob2)] {
            if let Some(prob) = prob {
                masks[frame].data.iter_mut().zip(&prob.data).for_each(|(m, &v)| *m |= v > 0.5);
            }
        }
    }
    (masks, notes)
}
