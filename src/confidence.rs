//! Which pixels are confident enough to show, pick, export and align: one rule for the 3D view's
//! renderer and picking, the pair and sequence exports, the alignment's initialisation and the
//! COLMAP model, so that what is exported is what is drawn.

use serde::{Deserialize, Serialize};

/// Upstream's `min_conf_thr` (raw confidence, 1 + exp), the default of every threshold here.
pub const DEFAULT_MIN_CONF: f32 = 3.0;

/// Keeps a raw confidence above `min` (at `min` too when `inclusive`); never a NaN.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ConfidenceFilter {
    pub min: f32,
    pub inclusive: bool,
}

impl ConfidenceFilter {
    /// Upstream's rule: confidence strictly above [`DEFAULT_MIN_CONF`].
    pub const DEFAULT: Self = Self::above(DEFAULT_MIN_CONF);
    /// Every pixel with a confidence.
    pub const ALL: Self = Self::above(f32::NEG_INFINITY);

    /// Strictly above `min`, as upstream's `conf > min_conf_thr`.
    pub const fn above(min: f32) -> Self {
        Self { min, inclusive: false }
    }

    pub fn keeps(&self, conf: f32) -> bool {
        conf > self.bound()
    }

    /// The strict bound of [`Self::keeps`] (`conf > bound`): `min`, or the float just below it when
    /// inclusive. The point shader compares against it, so CPU and GPU draw the same points.
    pub fn bound(&self) -> f32 {
        if self.inclusive { self.min.next_down() } else { self.min }
    }
}

impl Default for ConfidenceFilter {
    fn default() -> Self {
        Self::DEFAULT
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_threshold_itself_is_kept_only_when_inclusive() {
        let strict = ConfidenceFilter::above(3.0);
        let inclusive = ConfidenceFilter { min: 3.0, inclusive: true };
        assert!(!strict.keeps(3.0) && strict.keeps(3.0f32.next_up()));
        assert!(inclusive.keeps(3.0) && !inclusive.keeps(3.0f32.next_down()));
        assert!(!strict.keeps(f32::NAN) && !inclusive.keeps(f32::NAN));
        assert!(ConfidenceFilter::ALL.keeps(1.0) && ConfidenceFilter::ALL.keeps(0.0));
    }
}
