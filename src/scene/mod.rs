//! Sequences: N images or video frames → one aligned scene (issue 9). The CLI (`d2viz align`,
//! `d2viz reconstruct`) and the app share this module.
//!
//! * [`frames`]: a folder of frames (name order, stride, cap);
//! * [`graph`]: scene graphs as upstream `make_pairs` (`complete`, `swin-K`, `logwin-K`, `oneref-I`);
//! * [`pairs`]: the frames and pair predictions an alignment works on;
//! * [`similarity`]: similarities, the weighted Umeyama fit, upstream's parameter encodings;
//! * [`params`], [`loss`], [`init`], [`optimize`], [`align`]: the global alignment (upstream
//!   `PointCloudOptimizer`, analytic gradients);
//! * [`eval`], [`datasets`]: ATE/RPE and per-sequence depth metrics as the field computes them,
//!   on the benchmarks' ground-truth layouts (`d2viz eval-seq`);
//! * [`demo`], [`npy`]: the folder the MonST3R / D²USt3R demo writes, read and written;
//! * [`easi3r`]: Easi3R's dynamic score and masks from the cross-attention of every pair;
//!
//! Conventions: frames are numbered `0..N` in input order; poses are camera → world with OpenCV
//! camera axes (x right, y down, z forward); pixel `(x, y)` has its centre at integer `(x, y)`
//! (as in [`crate::dynamic`]); the world is the frame of the first spanning-tree edge's view 1
//! (or the known poses' frame), in the network's arbitrary scale.

pub mod align;
pub mod bench;
pub mod chains;
pub mod clean;
pub mod colmap;
pub mod datasets;
pub mod demo;
pub mod dynamic;
pub mod easi3r;
pub mod eval;
pub mod export;
pub mod frames;
pub mod graph;
pub mod init;
pub mod loss;
pub mod npy;
pub mod optimize;
pub mod pairs;
pub mod pipeline;
pub mod sequence_data;
pub mod shard;
pub mod params;
pub mod similarity;
pub mod synthetic;
pub mod traj;

pub use align::{AlignOptions, AlignedScene, Aligner};
pub use graph::SceneGraph;
pub use pairs::{FrameImage, PairPrediction, PairSet};
