//! B's pointmaps brought into A's frame for the 3D view: the weighted similarity
//! ([`crate::scene::similarity::umeyama`]) of B's points onto A's, pixel for pixel (both ran on
//! the same input pixels), over the pixels where both models are confident.
//!
//! Weights are `√(c_A · c_B)` (raw confidences, `1 + exp`): a pixel counts as much as the less
//! sure model lets it, softly. When fewer than [`MIN_POINTS`] pixels pass the threshold in both
//! (random-weight checkpoints, a model unsure everywhere), every finite pixel takes part with the
//! same weights and [`Alignment::confident`] says so.

use crate::error::{Error, Result};
use crate::prediction::Prediction;
use crate::scene::similarity::{Similarity, umeyama};

/// Fewer confident pixels than this, and the fit uses every finite pixel.
pub const MIN_POINTS: usize = 100;

/// B → A.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Alignment {
    /// Maps B's points into A's frame (view 1 of A).
    pub sim: Similarity,
    /// Pixels the fit used (both views).
    pub points: usize,
    /// Whether they were the confident ones (else every finite pixel).
    pub confident: bool,
    /// Weighted RMS distance between A's points and B's mapped points over those pixels, in A's units.
    pub rms: f64,
}

impl Alignment {
    /// Rotation angle of the fit, degrees.
    pub fn rotation_deg(&self) -> f64 {
        self.sim.rotation.angle().to_degrees()
    }
}

fn sizes(p: &Prediction) -> [(usize, usize); 2] {
    [(p.view1.width(), p.view1.height()), (p.view2.width(), p.view2.height())]
}

/// Whether a model with patch size `patch` can run on `a`'s inputs (the comparison's rule).
pub fn check_runs_on(a: &Prediction, patch: usize) -> Result<()> {
    let s = sizes(a);
    if patch == 0 || s.iter().any(|&(w, h)| w % patch != 0 || h % patch != 0) {
        return Err(Error::invalid(format!(
            "model B (patch size {patch}) cannot run on model A's {}×{} / {}×{} inputs: their sides must be multiples of {patch}",
            s[0].0, s[0].1, s[1].0, s[1].1
        )));
    }
    Ok(())
}

/// Both predictions on the same input pixels; else an error naming both sizes.
pub fn check_same_inputs(a: &Prediction, b: &Prediction) -> Result<()> {
    let (sa, sb) = (sizes(a), sizes(b));
    if sa != sb {
        return Err(Error::invalid(format!(
            "model B's inputs are {}×{} / {}×{}, model A's {}×{} / {}×{}: the comparison needs both on the same input pixels",
            sb[0].0, sb[0].1, sb[1].0, sb[1].1, sa[0].0, sa[0].1, sa[1].0, sa[1].1
        )));
    }
    Ok(())
}

/// The similarity of B's points onto A's (see the module doc).
pub fn fit_b_to_a(a: &Prediction, b: &Prediction, conf_threshold: f32) -> Result<Alignment> {
    check_same_inputs(a, b)?;
    let pairs = [(&a.pts3d1, &a.conf1, &b.pts3d1, &b.conf1), (&a.pts3d2, &a.conf2, &b.pts3d2, &b.conf2)];
    let gather = |threshold: Option<f32>| {
        let (mut src, mut dst, mut w) = (Vec::new(), Vec::new(), Vec::new());
        for (pa, ca, pb, cb) in pairs {
            for (i, (&ca, &cb)) in ca.data.iter().zip(&cb.data).enumerate() {
                if threshold.is_some_and(|t| ca < t || cb < t) {
                    continue;
                }
                let p = [pb.data[3 * i], pb.data[3 * i + 1], pb.data[3 * i + 2]];
                let q = [pa.data[3 * i], pa.data[3 * i + 1], pa.data[3 * i + 2]];
                let wt = (ca * cb).max(0.0).sqrt();
                if p.iter().chain(&q).all(|v| v.is_finite()) && wt.is_finite() && wt > 0.0 {
                    src.push(p);
                    dst.push(q);
                    w.push(wt);
                }
            }
        }
        (src, dst, w)
    };
    let (mut src, mut dst, mut w) = gather(Some(conf_threshold));
    let confident = src.len() >= MIN_POINTS;
    if !confident {
        (src, dst, w) = gather(None);
    }
    let sim = umeyama(&src, &dst, Some(&w))
        .ok_or_else(|| Error::invalid(format!("model B's points do not determine a similarity onto model A's ({} usable pixels)", src.len())))?;
    let (mut se, mut sw) = (0.0f64, 0.0f64);
    for ((p, q), &wt) in src.iter().zip(&dst).zip(&w) {
        let m = sim.apply_f32(p);
        se += wt as f64 * (0..3).map(|k| (m[k] as f64 - q[k] as f64).powi(2)).sum::<f64>();
        sw += wt as f64;
    }
    Ok(Alignment { sim, points: src.len(), confident, rms: (se / sw).sqrt() })
}
