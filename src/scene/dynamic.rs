//! Per-frame dynamic masks of a sequence from the pairwise dynamic analysis of consecutive frames
//! (`crate::dynamic::analysis`): for frames k and k+1 the pair (k, k+1) and, when predicted, its
//! reverse (k+1, k) give both frames' masks (with one order, view 2's only). A frame's mask is the
//! union over its neighbours of the pixels whose dynamic error (pointmap flow against camera flow)
//! exceeds τ — occluded pixels included, unlike the pair analysis's masks — plus the pixels a dynamic-mask head (when the checkpoint has one)
//! puts above ½ in any pair. Leaving too many pixels out of the alignment costs little; keeping a
//! moving one bends the trajectory.

use super::pairs::PairSet;
use crate::dynamic::analysis::{AnalyzeParams, Geometry};
use crate::dynamic::Mask;
use crate::dynamic::masks::threshold;

/// The masks and a note per consecutive pair the analysis could not use.
pub fn dynamic_masks(pairs: &PairSet, params: &AnalyzeParams) -> (Vec<Mask>, Vec<String>) {
    let mut masks: Vec<Mask> = pairs.frames.iter().map(|f| Mask::filled(f.width, f.height, false)).collect();
    let mut notes = Vec::new();
    let union = |m: &mut Mask, add: &Mask| m.data.iter_mut().zip(&add.data).for_each(|(a, &b)| *a |= b);
    for k in 0..pairs.num_frames().saturating_sub(1) {
        let (fwd, rev) = (pairs.find(k, k + 1), pairs.find(k + 1, k));
        // (first view's frame, second view's frame, forward pair, reverse pair)
        let (a, b, f, r) = match (fwd, rev) {
            (Some(f), r) => (k, k + 1, f, r),
            (None, Some(r)) => (k + 1, k, r, None),
            (None, None) => {
                notes.push(format!("frames {k} and {}: no pair between them, no dynamic mask from it", k + 1));
                continue;
            }
        };
        let g = match Geometry::new(&pairs.pairs[f].points, r.map(|r| &pairs.pairs[r].points), params) {
            Ok(g) => g,
            Err(e) => {
                notes.push(format!("frames {a} and {b}: dynamic analysis failed ({e})"));
                continue;
            }
        };
        if !g.pnp_ok {
            notes.push(format!("frames {a} and {b}: no relative pose (PnP failed), no dynamic mask from them"));
            continue;
        }
        // The dynamic error alone, occluded pixels kept in: their flow says nothing, so they may
        // come out dynamic, which only leaves a few more pixels out of the loss.
        union(&mut masks[b], &threshold(&g.dyn_err2, params.tau));
        if let Some(e1) = &g.dyn_err1 {
            union(&mut masks[a], &threshold(e1, params.tau));
        }
    }
    for p in &pairs.pairs {
        for (frame, prob) in [(p.i, &p.points.dyn_prob1), (p.j, &p.points.dyn_prob2)] {
            if let Some(prob) = prob {
                masks[frame].data.iter_mut().zip(&prob.data).for_each(|(m, &v)| *m |= v > 0.5);
            }
        }
    }
    (masks, notes)
}
