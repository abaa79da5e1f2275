//! Upstream's initialisation (`init='mst'`): a maximum spanning tree over the images, scored per
//! edge by `mean(conf_i) · mean(conf_j)`, chains the pair predictions into one frame; then every
//! pair's similarity is the confidence-weighted Umeyama fit of its view-1 points onto those world
//! points, the scales are normalised, and depth maps, poses and focals are read off.
//!
//! The walk (`minimum_spanning_tree` in `init_im_poses.py`): the best tree edge (i, j) puts the
//! world in i's frame (pose_i = identity, focal_i by Weiszfeld on X^{i,e}); then the best remaining
//! tree edge touching a finished image registers its view of that image onto the image's world
//! points (Umeyama with scale, weights conf), which places the other image; the rigid part of that
//! registration is view 1's pose when it has none. Focals still missing come from the best edge
//! where the image is view 1; poses still missing from PnP-RANSAC of the image's world points on
//! pixels with `im_conf > min_conf_thr` (trying 21 focals from S/2 to 3S when the focal is unknown).
//!
//! Deliberate differences: a focal found during the walk is the image's own (upstream reads the
//! previous edge's view 1 there, a slip); a known focal is used in PnP; pixels left out of the
//! loss (dynamic) are left out of the registrations and PnP too. PnP is our EPnP + LM RANSAC
//! (`dynamic::camera`), upstream's is OpenCV's SQPnP.

use nalgebra::{Isometry3, UnitQuaternion, Vector3};

use super::pairs::PairSet;
use super::params::{FOCAL_BREAK, Layout, Params, field};
use super::similarity::{Similarity, quat_xyzw, signed_log1p, transform_f32, umeyama};
use crate::dynamic::camera::{Intrinsics, PnpParams, correspondences, focal_weiszfeld, pnp_ransac};
use crate::confidence::ConfidenceFilter;
use crate::dynamic::{Mask, PointMap, ScalarMap};

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct InitOptions {
    /// Known focal of every image (pixels).
    pub focal: Option<f64>,
    /// The pixels of `im_conf` that take part in PnP.
    pub confidence: ConfidenceFilter,
    /// RANSAC iterations of PnP (upstream's `niter_PnP`).
    pub pnp_iterations: usize,
}

impl Default for InitOptions {
    fn default() -> Self {
        Self { focal: None, confidence: ConfidenceFilter::DEFAULT, pnp_iterations: 10 }
    }
}

/// The tree walk's result, in the first tree edge's frame and scale.
#[derive(Clone, Debug)]
pub struct TreeInit {
    /// World points per image.
    pub pts3d: Vec<PointMap>,
    pub focals: Vec<f64>,
    /// Camera → world.
    pub poses: Vec<Isometry3<f64>>,
    /// The tree's edges `(i, j)` in the order they were used.
    pub tree: Vec<(usize, usize)>,
    pub warnings: Vec<String>,
}

/// Per-pixel registration weights: the raw confidence, 0 where excluded or not finite.
fn reg_weights(conf: &ScalarMap, exclude: Option<&Mask>) -> Vec<f32> {
    conf.data
        .iter()
        .enumerate()
        .map(|(k, &c)| if exclude.is_some_and(|m| m.data[k]) || !c.is_finite() { 0.0 } else { c })
        .collect()
}

/// `im_conf`: per pixel the maximum confidence over all edges touching the image.
pub fn image_confidence(pairs: &PairSet) -> Vec<ScalarMap> {
    let mut out: Vec<ScalarMap> = pairs.frames.iter().map(|f| ScalarMap::filled(f.width, f.height, 0.0)).collect();
    for p in &pairs.pairs {
        for (n, conf) in [(p.i, &p.points.conf1), (p.j, &p.points.conf2)] {
            out[n].data.iter_mut().zip(&conf.data).for_each(|(o, &c)| *o = o.max(c));
        }
    }
    out
}

/// Weiszfeld's focal, when it is a usable (positive, finite) one.
fn weiszfeld(points: &PointMap) -> Option<f64> {
    focal_weiszfeld(points).filter(|f| f.is_finite() && *f > 0.0)
}

fn mean(m: &ScalarMap) -> f64 {
    m.data.iter().map(|&v| v as f64).sum::<f64>() / m.data.len().max(1) as f64
}

/// The tree walk. `exclude` per frame marks pixels left out (dynamic).
pub fn spanning_tree(pairs: &PairSet, exclude: Option<&[Mask]>, opts: &InitOptions) -> TreeInit {
    let n = pairs.num_frames();
    let ex = |f: usize| exclude.map(|m| &m[f]);
    let scores: Vec<f64> = pairs.pairs.iter().map(|p| mean(&p.points.conf1) * mean(&p.points.conf2)).collect();
    // Per unordered pair the better-scored direction (scipy's MST keeps the smaller of the two
    // negated scores); ties keep the first in the list.
    let mut best: std::collections::BTreeMap<(usize, usize), usize> = Default::default();
    for (e, p) in pairs.pairs.iter().enumerate() {
        let key = (p.i.min(p.j), p.i.max(p.j));
        let keep = best.get(&key).is_some_and(|&b| scores[b] >= scores[e]);
        if !keep {
            best.insert(key, e);
        }
    }
    // Kruskal on descending scores.
    let mut cand: Vec<usize> = best.values().copied().collect();
    cand.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]).then(a.cmp(&b)));
    let mut parent: Vec<usize> = (0..n).collect();
    fn root(parent: &mut [usize], mut a: usize) -> usize {
        while parent[a] != a {
            parent[a] = parent[parent[a]];
            a = parent[a];
        }
        a
    }
    let mut tree_edges = Vec::new();
    for e in cand {
        let (a, b) = (root(&mut parent, pairs.pairs[e].i), root(&mut parent, pairs.pairs[e].j));
        if a != b {
            parent[a] = b;
            tree_edges.push(e);
        }
    }
    // Upstream's `todo`: ascending by (score, i, j), taken from the end.
    let mut todo: Vec<usize> = tree_edges;
    todo.sort_by(|&a, &b| {
        let (pa, pb) = (&pairs.pairs[a], &pairs.pairs[b]);
        scores[a].total_cmp(&scores[b]).then((pa.i, pa.j).cmp(&(pb.i, pb.j)))
    });

    let mut warnings = Vec::new();
    let mut pts3d: Vec<Option<PointMap>> = vec![None; n];
    let mut poses: Vec<Option<Isometry3<f64>>> = vec![None; n];
    let mut focals: Vec<Option<f64>> = vec![opts.focal; n];
    let mut done = vec![false; n];
    let mut order = Vec::new();
    let Some(first) = todo.pop() else {
        unreachable!("PairSet::new guarantees at least one pair")
    };
    {
        let p = &pairs.pairs[first];
        pts3d[p.i] = Some(p.points.pts1.clone());
        pts3d[p.j] = Some(p.points.pts2.clone());
        done[p.i] = true;
        done[p.j] = true;
        poses[p.i] = Some(Isometry3::identity());
        if focals[p.i].is_none() {
            focals[p.i] = weiszfeld(&p.points.pts1);
        }
        order.push((p.i, p.j));
    }
    let mut register = |src: &PointMap, dst: &PointMap, conf: &ScalarMap, mask: Option<&Mask>, what: (usize, usize)| -> Similarity {
        umeyama(&src.data, &dst.data, Some(&reg_weights(conf, mask))).unwrap_or_else(|| {
            warnings.push(format!("pair ({}, {}): too few usable points to register it; its similarity starts at the identity", what.0, what.1));
            Similarity::identity()
        })
    };
    while let Some(e) = todo.pop() {
        let p = &pairs.pairs[e];
        let (i, j) = (p.i, p.j);
        if !done[i] && !done[j] {
            // Neither end placed yet: try again after the others (upstream re-queues at the front).
            todo.insert(0, e);
            continue;
        }
        if focals[i].is_none() {
            focals[i] = weiszfeld(&p.points.pts1);
        }
        let sim = if done[i] {
            let sim = register(&p.points.pts1, pts3d[i].as_ref().expect("done"), &p.points.conf1, ex(i), (i, j));
            pts3d[j] = Some(p.points.pts2.map(|x| sim.apply_f32(x)));
            done[j] = true;
            sim
        } else {
            let sim = register(&p.points.pts2, pts3d[j].as_ref().expect("done"), &p.points.conf2, ex(j), (i, j));
            pts3d[i] = Some(p.points.pts1.map(|x| sim.apply_f32(x)));
            done[i] = true;
            sim
        };
        if poses[i].is_none() {
            poses[i] = Some(sim.rigid());
        }
        order.push((i, j));
    }
    let pts3d: Vec<PointMap> = pts3d.into_iter().map(|p| p.expect("the tree spans all frames")).collect();

    // Focals still missing: the best edge where the image is view 1.
    let mut by_score: Vec<usize> = (0..pairs.pairs.len()).collect();
    by_score.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]).then(a.cmp(&b)));
    for &e in &by_score {
        let p = &pairs.pairs[e];
        if focals[p.i].is_none() {
            focals[p.i] = weiszfeld(&p.points.pts1);
        }
    }
    let im_conf = image_confidence(pairs);
    let poses: Vec<Isometry3<f64>> = (0..n)
        .map(|f| {
            if let Some(p) = poses[f] {
                return p;
            }
            let keep: Vec<bool> =
                im_conf[f].data.iter().enumerate().map(|(k, &c)| opts.confidence.keeps(c) && !ex(f).is_some_and(|m| m.data[k])).collect();
            match pnp_pose(&pts3d[f], &keep, focals[f], opts.pnp_iterations) {
                Some((focal, pose)) => {
                    focals[f] = Some(focal);
                    pose
                }
                None => {
                    warnings.push(format!("frame {f}: PnP found no pose; it starts at the identity"));
                    Isometry3::identity()
                }
            }
        })
        .collect();
    let focals = focals
        .into_iter()
        .enumerate()
        .map(|(f, v)| {
            v.unwrap_or_else(|| {
                let (w, h) = (pairs.frames[f].width, pairs.frames[f].height);
                warnings.push(format!("frame {f}: no focal estimate; it starts at max(W, H)"));
                w.max(h) as f64
            })
        })
        .collect();
    TreeInit { pts3d, focals, poses, tree: order, warnings }
}

/// Upstream's `fast_pnp`: camera → world pose (and the focal used) of an image from its world
/// points, on the pixels `keep` selects; the given focal, or the best (most inliers) of 21 from
/// `S/2` to `3S` (`S = max(W, H)`).
fn pnp_pose(points: &PointMap, keep: &[bool], focal: Option<f64>, iterations: usize) -> Option<(f64, Isometry3<f64>)> {
    let (world, pixels, _) = correspondences(points, Some(keep));
    if world.len() < 5 {
        return None;
    }
    let s = points.width.max(points.height) as f64;
    let candidates: Vec<f64> = match focal {
        Some(f) => vec![f],
        None => (0..21).map(|k| s / 2.0 * 6f64.powf(k as f64 / 20.0)).collect(),
    };
    let params = PnpParams { iterations, ..PnpParams::default() };
    let mut best: Option<(usize, f64, Isometry3<f64>)> = None;
    for f in candidates {
        let k = Intrinsics::upstream(f, points.width, points.height);
        if let Some(r) = pnp_ransac(&world, &pixels, &k, &params)
            && best.as_ref().is_none_or(|b| r.num_inliers > b.0)
        {
            best = Some((r.num_inliers, f, r.world_to_cam.inverse()));
        }
    }
    best.filter(|b| b.0 > 0).map(|b| (b.1, b.2))
}

/// Upstream's `align_multiple_poses`: the similarity taking the cameras `src` onto `dst`, fitted
/// on their centres and on points a little ahead of them on their optical axes (by 1/100 of the
/// median distance between centres).
pub fn align_poses(src: &[Isometry3<f64>], dst: &[Isometry3<f64>]) -> Option<Similarity> {
    let points = |poses: &[Isometry3<f64>]| -> Vec<[f32; 3]> {
        let c: Vec<Vector3<f64>> = poses.iter().map(|p| p.translation.vector).collect();
        let mut d: Vec<f64> = Vec::new();
        for a in 0..c.len() {
            for b in a + 1..c.len() {
                d.push((c[a] - c[b]).norm());
            }
        }
        d.sort_by(f64::total_cmp);
        let med = match d.len() {
            0 => 1.0,
            l if l % 2 == 1 => d[l / 2],
            l => 0.5 * (d[l / 2 - 1] + d[l / 2]),
        };
        let eps = med / 100.0;
        let f = |v: Vector3<f64>| [v.x as f32, v.y as f32, v.z as f32];
        let mut out: Vec<[f32; 3]> = c.iter().map(|&v| f(v)).collect();
        out.extend(poses.iter().map(|p| f(p.translation.vector + eps * (p.rotation * Vector3::z()))));
        out
    };
    // The fit runs in f64 internally; f32 points lose little at these scales.
    umeyama(&points(src), &points(dst), None)
}

/// Cameras whose centres spread less than this fraction of the scene's depth barely move (a
/// camera turning in place): their centres fix no scale or translation, and a similarity fitted
/// on them is noise (the estimate's centres are its noise; the known ones may coincide exactly).
pub const MIN_CENTRE_SPREAD: f64 = 5e-3;

/// The largest distance of a camera centre from the mean centre.
fn centre_spread(poses: &[Isometry3<f64>]) -> f64 {
    let mean = poses.iter().map(|p| p.translation.vector).sum::<Vector3<f64>>() / poses.len().max(1) as f64;
    poses.iter().map(|p| (p.translation.vector - mean).norm()).fold(0.0, f64::max)
}

/// The rotation-only fit for known poses that barely move: the average of the rotations taking
/// each estimated camera's orientation to the known one (quaternions averaged in one hemisphere),
/// unit scale, and the translation that maps the mean estimated centre to the mean known one.
fn align_rotations(src: &[Isometry3<f64>], dst: &[Isometry3<f64>]) -> Similarity {
    let mut sum = nalgebra::Vector4::zeros();
    let mut first: Option<nalgebra::Vector4<f64>> = None;
    for (s, d) in src.iter().zip(dst) {
        let q = (d.rotation * s.rotation.inverse()).into_inner().coords;
        let q = match first {
            Some(f) if f.dot(&q) < 0.0 => -q,
            _ => q,
        };
        first.get_or_insert(q);
        sum += q;
    }
    let rotation = UnitQuaternion::from_quaternion(nalgebra::Quaternion::from(sum));
    let mean = |poses: &[Isometry3<f64>]| poses.iter().map(|p| p.translation.vector).sum::<Vector3<f64>>() / poses.len().max(1) as f64;
    Similarity { scale: 1.0, rotation, translation: mean(dst) - rotation * mean(src) }
}

/// The median camera depth of the estimated points (estimate units), 1 without any.
fn median_depth(pts3d: &[PointMap], poses: &[Isometry3<f64>]) -> f64 {
    let mut z: Vec<f64> = Vec::new();
    for (pts, pose) in pts3d.iter().zip(poses) {
        let inv = pose.inverse();
        z.extend(pts.data.iter().step_by(7).map(|x| transform_f32(&inv, x)[2] as f64).filter(|z| z.is_finite() && *z > 0.0));
    }
    if z.is_empty() {
        return 1.0;
    }
    let mid = z.len() / 2;
    *z.select_nth_unstable_by(mid, f64::total_cmp).1
}

/// Upstream's `init_from_pts3d`: the parameters from a tree walk. With `known_poses` (all frames)
/// everything is first moved onto them by [`align_poses`] and the scale normalisation is off.
pub fn init_params(
    pairs: &PairSet,
    tree: &TreeInit,
    exclude: Option<&[Mask]>,
    known_poses: Option<&[Isometry3<f64>]>,
    base_scale: f64,
    warnings: &mut Vec<String>,
) -> Params {
    let n = pairs.num_frames();
    let layout = Layout::new(pairs.frames.iter().map(|f| (f.width, f.height)).collect(), pairs.pairs.len());
    let mut params = Params::new(layout, known_poses.is_none(), base_scale);
    let mut pts3d = tree.pts3d.clone();
    let mut poses = tree.poses.clone();
    if let Some(known) = known_poses {
        let (spread, depth) = (centre_spread(known), median_depth(&pts3d, &poses));
        let coincide = spread <= 1e-9 * (1.0 + known.iter().map(|p| p.translation.vector.norm()).fold(0.0, f64::max));
        let trf = if coincide || centre_spread(&poses) < MIN_CENTRE_SPREAD * depth {
            warnings.push(format!(
                "the camera centres barely differ (known spread {spread:.3e}; estimated {:.3e} of the scene's depth): \
                 a rotation-only fit puts the initial scene on the known poses, its scale stays the estimate's",
                centre_spread(&poses) / depth
            ));
            Some(align_rotations(&poses, known))
        } else {
            align_poses(&poses, known)
        };
        if let Some(trf) = trf {
            for (pose, pts) in poses.iter_mut().zip(pts3d.iter_mut()) {
                *pose = Isometry3::from_parts(nalgebra::Translation3::from(trf.apply(&pose.translation.vector)), trf.rotation * pose.rotation);
                pts.data.iter_mut().for_each(|x| *x = trf.apply_f32(x));
            }
        }
        poses = known.to_vec();
    }
    let ex = |f: usize| exclude.map(|m| &m[f]);
    for (e, p) in pairs.pairs.iter().enumerate() {
        let sim = umeyama(&p.points.pts1.data, &pts3d[p.i].data, Some(&reg_weights(&p.points.conf1, ex(p.i)))).unwrap_or_else(Similarity::identity);
        let b = params.layout.edge(e);
        params.values[b..b + 4].copy_from_slice(&quat_xyzw(&sim.rotation));
        for k in 0..3 {
            params.values[b + field::TRANS + k] = signed_log1p(sim.translation[k] / sim.scale);
        }
        params.values[b + field::SCALE] = sim.scale.ln();
    }
    // The normalised scale of an edge over its raw one: exp(ln base − mean σ).
    let factor = if params.norm_scale {
        let raw = params.layout.n_edges as f64;
        let sum: f64 = (0..params.layout.n_edges).map(|e| params.values[params.layout.edge(e) + field::SCALE]).sum();
        (base_scale.ln() - sum / raw).exp()
    } else {
        1.0
    };
    for f in 0..n {
        let pose = Isometry3::from_parts(nalgebra::Translation3::from(poses[f].translation.vector * factor), poses[f].rotation);
        let inv = pose.inverse();
        let range = params.layout.depth(f);
        for (k, x) in pts3d[f].data.iter().enumerate() {
            let scaled = [x[0] * factor as f32, x[1] * factor as f32, x[2] * factor as f32];
            let z = transform_f32(&inv, &scaled)[2] as f64;
            // Upstream: log(depth) with NaN and −inf set to 0 (depth 1).
            let ld = z.ln();
            params.values[range.start + k] = if ld.is_finite() { ld } else { 0.0 };
        }
        let b = params.layout.image(f);
        params.values[b..b + 4].copy_from_slice(&quat_xyzw(&pose.rotation));
        for k in 0..3 {
            params.values[b + field::TRANS + k] = signed_log1p(pose.translation.vector[k]);
        }
        params.values[b + field::FOCAL] = FOCAL_BREAK * tree.focals[f].ln();
        params.values[b + field::PP] = 0.0;
        params.values[b + field::PP + 1] = 0.0;
    }
    params
}
