//! Dynamic-scene analysis (D²USt3R §4): focal and relative pose, pointmap flow, dynamic and
//! occlusion masks, static-dynamic aligned pointmaps (SDAP) and their losses, metrics, formats.
//!
//! # Conventions (everything in this module)
//! * **Pixels**: pixel `(x, y)` (column, row) has its centre at the integer coordinates `(x, y)`;
//!   an image covers `[-0.5, W - 0.5] × [-0.5, H - 0.5]`. Maps are `[H, W]` row-major.
//!   Pixel sizes are the network's input resolution of each view.
//! * **Cameras**: x right, y down, looking down +z. Estimated cameras are upstream's: one focal,
//!   principal point `(W/2, H/2)` ([`camera::Intrinsics::upstream`]).
//! * **Frames**: `X^{2,1}` (`pts3d2` of a prediction) holds view-2 points in view 1's camera
//!   frame. `T_21` maps **view-2 camera coordinates to view-1 camera coordinates**
//!   (`X_1 = T_21 · X_2`), i.e. the pose of camera 2 in camera 1's frame; `T_12 = T_21⁻¹`.
//!   Ground-truth poses are world → camera (`P`), so `T_21 = P1 · P2⁻¹`.
//! * **Units**: 3D points, depths and translations are in pointmap units (metres for ground
//!   truth, the network's arbitrary scale for predictions); flows and thresholds in pixels.
//! * **Depth** is camera z (not ray length); non-finite or ≤ 0 means no depth.
//! * **Flow**: `flow_21` is defined on view-2 pixels and is the offset to the matching view-1
//!   position (`p1 = p2 + flow_21(p2)`), the paper's backward flow `b`; `flow_12` on view-1 pixels,
//!   the forward flow `f`. Non-finite = unknown.
//! * **Masks**: `true` = set (dynamic / occluded); in PNGs 255 = set, 0 = not set; in safetensors
//!   `u8` 1 = set.
//! * **Dynamic-mask head**: a checkpoint may carry a DPT head with one output channel under the
//!   key prefix `downstream_head_dyn.dpt.*`, applied to both views' decoder tokens; its logits
//!   arrive as `Prediction::dyn_logit1/2` and are shown as σ(logit) ([`analysis::Geometry::dyn_prob1`]).
//!
//! # Where things are
//! * [`crate::knn`]: nearest neighbours in 3D (k-d tree), reciprocal matches.
//! * [`camera`]: intrinsics, Weiszfeld focal, PnP-RANSAC.
//! * [`flow`]: pointmap flow (nearest neighbours), flow colour wheel and arrows.
//! * [`masks`]: camera-induced flow, dynamic mask, forward–backward occlusion mask, one-order
//!   unmatched mask.
//! * [`register`]: rigid registration of a run's view-2 points onto its view-1 points.
//! * [`analysis`]: the entry point for a prediction ([`analyze`]), split into an expensive
//!   [`analysis::Geometry`] (NN search, PnP) and cheap thresholding ([`analysis::Geometry::masks`]).
//! * [`sdap`]: SDAP targets from ground truth, the paper's losses.
//! * [`metrics`]: AbsRel, δ<1.25 (affine-invariant), EPE.
//! * [`formats`]: Sintel `.dpt`/`.flo`/`.cam`, mask PNGs, our ground-truth safetensors layout.
//! * [`resample`]: ground truth resized and cropped the way `infer` prepares images.
//! * [`synthetic`]: our synthetic dynamic scene generator (the test bench).

pub mod analysis;
pub mod camera;
pub mod flow;
pub mod formats;
pub mod map;
pub mod masks;
pub mod metrics;
pub mod pair_analysis;
pub mod register;
pub mod resample;
pub mod sdap;
pub mod synthetic;

pub use analysis::{Analysis, AnalyzeParams, Geometry, Masks, analyze};
pub use map::{FlowMap, Map, Mask, PointMap, ScalarMap};
