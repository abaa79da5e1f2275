//! The input of an alignment: the frames of a sequence (their images at network resolution) and
//! the network's predictions for ordered pairs of them, kept compact (pointmaps, confidences and
//! the optional dynamic-head probabilities; no attention, no second copy of the images).

use std::collections::BTreeSet;
use std::path::Path;

use crate::dynamic::analysis::PairPoints;
use crate::error::{Error, Result};
use crate::prediction::{self, Prediction, ViewInput};
use crate::tensor::HostTensor;

/// One frame at the network's input resolution.
#[derive(Clone, Debug)]
pub struct FrameImage {
    /// The file name (or `frame_<index>`) the outputs name the frame by.
    pub name: String,
    /// The frame's index in its sequence (`view*.idx`; the order of the frames on input otherwise).
    pub index: usize,
    pub width: usize,
    pub height: usize,
    /// RGB8, `H·W·3`; shared, so copies of a sequence's frames (the app's snapshots of a
    /// running sequence) do not copy pixels.
    pub rgb: std::sync::Arc<[u8]>,
}

/// One ordered pair's prediction: `points.pts1` is frame `i` and `points.pts2` frame `j`, both in
/// frame `i`'s camera frame.
#[derive(Clone, Debug)]
pub struct PairPrediction {
    pub i: usize,
    pub j: usize,
    pub points: PairPoints,
}

/// A kept pair as a prediction in the `infer` layout: its pointmaps and confidences, its two
/// frames' images, the dynamic-head probabilities back as logits; no attention.
pub fn pair_prediction(frames: &[FrameImage], i: usize, j: usize, pp: &PairPoints) -> Result<Prediction> {
    let view = |f: usize| -> Result<ViewInput> {
        let fr = frames.get(f).ok_or_else(|| Error::invalid(format!("pair ({i}, {j}): no frame {f} among {} frames", frames.len())))?;
        ViewInput::from_rgb8(fr.width, fr.height, &fr.rgb)
    };
    let pts = |m: &crate::dynamic::PointMap| HostTensor::new(vec![1, m.height, m.width, 3], m.data.iter().flatten().copied().collect());
    let map = |m: &crate::dynamic::ScalarMap| HostTensor::new(vec![1, m.height, m.width], m.data.clone());
    // The analysis reads a head's logits back through σ: store logit(p).
    let logit = |m: &crate::dynamic::ScalarMap| {
        let l = m.data.iter().map(|&q| {
            let q = q.clamp(1e-6, 1.0 - 1e-6);
            (q / (1.0 - q)).ln()
        });
        HostTensor::new(vec![1, m.height, m.width], l.collect())
    };
    Ok(Prediction {
        view1: view(i)?,
        view2: view(j)?,
        pts3d1: pts(&pp.pts1)?,
        conf1: map(&pp.conf1)?,
        pts3d2: pts(&pp.pts2)?,
        conf2: map(&pp.conf2)?,
        dyn_logit1: pp.dyn_prob1.as_ref().map(logit).transpose()?,
        dyn_logit2: pp.dyn_prob2.as_ref().map(logit).transpose()?,
        attention: None,
        attn_rows: Default::default(),
    })
}

/// Frames and the pair predictions between them (frames numbered `0..N`).
#[derive(Clone, Debug)]
pub struct PairSet {
    pub frames: Vec<FrameImage>,
    pub pairs: Vec<PairPrediction>,
}

impl PairSet {
    /// Check the pairs against the frames: indices in range, two distinct frames, pointmap sizes
    /// equal to the frames', each ordered pair at most once, every frame in some pair, and the
    /// pairs connecting all frames (else there is no single scene to align).
    pub fn new(frames: Vec<FrameImage>, pairs: Vec<PairPrediction>) -> Result<Self> {
        let n = frames.len();
        if n < 2 {
            return Err(Error::invalid(format!("a scene needs at least 2 frames, got {n}")));
        }
        let mut seen = BTreeSet::new();
        let mut parent: Vec<usize> = (0..n).collect();
        fn root(parent: &mut [usize], mut a: usize) -> usize {
            while parent[a] != a {
                parent[a] = parent[parent[a]];
                a = parent[a];
            }
            a
        }
        for p in &pairs {
            if p.i >= n || p.j >= n || p.i == p.j {
                return Err(Error::invalid(format!("pair ({}, {}): frame indices must be two distinct values below {n}", p.i, p.j)));
            }
            if !seen.insert((p.i, p.j)) {
                return Err(Error::invalid(format!("pair ({}, {}) is given twice", p.i, p.j)));
            }
            for (f, m, what) in [(p.i, &p.points.pts1, "view 1"), (p.j, &p.points.pts2, "view 2")] {
                let fr = &frames[f];
                if (m.width, m.height) != (fr.width, fr.height) {
                    return Err(Error::invalid(format!(
                        "pair ({}, {}): {what} is {}×{} but frame {f} is {}×{}",
                        p.i, p.j, m.width, m.height, fr.width, fr.height
                    )));
                }
            }
            let (a, b) = (root(&mut parent, p.i), root(&mut parent, p.j));
            parent[a] = b;
        }
        let r0 = root(&mut parent, 0);
        let apart: Vec<usize> = (0..n).filter(|&f| root(&mut parent, f) != r0).collect();
        if !apart.is_empty() {
            return Err(Error::invalid(format!("frames {apart:?} are not connected to frame 0 by any pair: no single scene to align")));
        }
        Ok(Self { frames, pairs })
    }

    pub fn num_frames(&self) -> usize {
        self.frames.len()
    }

    /// The index in `pairs` of the ordered pair `(i, j)`.
    pub fn find(&self, i: usize, j: usize) -> Option<usize> {
        self.pairs.iter().position(|p| p.i == i && p.j == j)
    }

    /// Read `d2viz infer` outputs holding `view1.idx` / `view2.idx`: the frames are the distinct
    /// indices, in increasing order; each frame's image comes from the first file showing it.
    pub fn load(paths: &[impl AsRef<Path>]) -> Result<Self> {
        let mut raw = Vec::with_capacity(paths.len());
        for path in paths {
            let path = path.as_ref();
            let (a, b) = prediction::load_view_indices(path)?
                .ok_or_else(|| Error::file(path, "has no `view1.idx` / `view2.idx` (write them with `d2viz infer --idx I,J`)"))?;
            if a == b {
                return Err(Error::file(path, format!("both views are frame {a}")));
            }
            let pred = Prediction::load(path)?;
            let points = PairPoints::from_prediction(&pred).map_err(|e| Error::file(path, e.to_string()))?;
            raw.push((path.to_path_buf(), a, b, pred, points));
        }
        let indices: Vec<usize> = raw.iter().flat_map(|r| [r.1, r.2]).collect::<BTreeSet<_>>().into_iter().collect();
        let slot = |idx: usize| indices.binary_search(&idx).expect("collected above");
        let mut frames: Vec<Option<FrameImage>> = vec![None; indices.len()];
        let mut pairs = Vec::with_capacity(raw.len());
        for (path, a, b, pred, points) in raw {
            for (idx, view) in [(a, &pred.view1), (b, &pred.view2)] {
                let f = &mut frames[slot(idx)];
                match f {
                    None => {
                        *f = Some(FrameImage { name: format!("frame_{idx:04}"), index: idx, width: view.width(), height: view.height(), rgb: view.rgb8().into() })
                    }
                    Some(fr) if (fr.width, fr.height) != (view.width(), view.height()) => {
                        return Err(Error::file(
                            &path,
                            format!("frame {idx} is {}×{} here but {}×{} in an earlier file", view.width(), view.height(), fr.width, fr.height),
                        ));
                    }
                    Some(_) => {}
                }
            }
            pairs.push(PairPrediction { i: slot(a), j: slot(b), points });
        }
        Self::new(frames.into_iter().map(|f| f.expect("every index has a file")).collect(), pairs)
    }
}
