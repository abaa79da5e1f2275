//! Two checkpoints on one pair: what tells their results apart.
//!
//! The comparison's rule: model B runs on model A's preprocessed images — the same input pixels
//! at A's size — so every per-pixel and per-token map lines up without resampling. Every
//! DUSt3R-family network takes any input whose sides are multiples of its patch size (RoPE
//! positions, no fixed position table), so a 224-trained B runs at A's 512 pixels and the other
//! way round; a B whose patch size does not divide A's inputs is refused with the sizes named
//! ([`align::check_runs_on`]). Run both at 224 by choosing A's size 224.
//!
//! * [`align`]: the similarity taking B's points onto A's, fitted on confident pixels (Umeyama);
//! * [`diff`]: difference maps — depth after a least-squares scale, confidence, mask xor,
//!   attention rows;
//! * [`metrics`]: AbsRel, δ1, EPE and mask IoU of one model against ground truth;
//! * [`attn_stats`]: per layer and head, how often the attention argmax lands on the true
//!   correspondence, and the attention entropy;
//! * [`received`]: the attention each key token receives (mean of the softmax rows);
//! * [`attn_flow`]: ZeroCo's soft-argmax flow from the cross-attention, and its AEPE/PCK;
//! * [`intervention`]: which key tokens a mask or a box leaves out of B's cross-attention.

pub mod align;
pub mod attn_flow;
pub mod attn_stats;
pub mod diff;
pub mod intervention;
pub mod metrics;
pub mod model_b;
pub mod received;
