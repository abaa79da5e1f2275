//! The network's own checks of a checkpoint against its config: missing and mis-shaped keys are
//! errors naming the key and both shapes, unused keys a warning; bad input sizes are errors.

mod common;

use common::hub;
use d2viz::checkpoint::{self, Checkpoint, StoredTensor, TensorStore};
use d2viz::engine::{BackendChoice, Engine};
use d2viz::model::ForwardOptions;
use d2viz::tensor::HostTensor;

fn hub_t() -> Checkpoint {
    checkpoint::open(hub("public/hub_T").to_str().expect("path")).expect("hub_T")
}

/// The same checkpoint with its tensors passed through `edit`.
fn edited(edit: impl Fn(&str, &StoredTensor) -> Option<StoredTensor>) -> Checkpoint {
    let mut ck = hub_t();
    let mut store = TensorStore::default();
    for (k, t) in ck.tensors.iter() {
        if let Some(t) = edit(k, t) {
            store.insert(k, t);
        }
    }
    ck.tensors = store;
    ck
}

fn load_err(ck: &Checkpoint) -> String {
    match Engine::from_checkpoint(ck, BackendChoice::Cpu) {
        Ok(_) => panic!("the edited checkpoint loaded"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn a_missing_key_is_named_with_its_expected_shape() {
    let key = "dec_blocks2.3.cross_attn.projk.weight";
    let e = load_err(&edited(|k, t| (k != key).then(|| t.clone())));
    assert!(e.contains(key) && e.contains("missing") && e.contains("[64, 64]"), "{e}");
}

#[test]
fn a_mis_shaped_key_names_both_shapes() {
    let key = "downstream_head1.dpt.head.2.weight";
    let e = load_err(&edited(|k, t| {
        Some(if k == key {
            StoredTensor::owned(HostTensor::zeros(vec![16, 16, 3, 2]))
        } else {
            t.clone()
        })
    }));
    assert!(e.contains(key) && e.contains("[16, 16, 3, 2]") && e.contains("[16, 16, 3, 3]"), "{e}");
}

#[test]
fn unused_keys_are_a_warning_that_names_them() {
    let mut ck = hub_t();
    ck.tensors.insert_owned("prediction_head.extra.weight", HostTensor::zeros(vec![2, 2]));
    let engine = Engine::from_checkpoint(&ck, BackendChoice::Cpu).expect("loads");
    assert!(engine.warnings.iter().any(|w| w.contains("prediction_head.extra.weight")), "{:?}", engine.warnings);
    // The known-unused keys of real checkpoints (mask_token, refinenet4.resConfUnit1, …) are not reported.
    assert!(!engine.warnings.iter().any(|w| w.contains("mask_token")), "{:?}", engine.warnings);
}

#[test]
fn inputs_that_are_not_multiples_of_the_patch_size_are_errors() {
    let engine = Engine::from_checkpoint(&hub_t(), BackendChoice::Cpu).expect("loads");
    let good = HostTensor::zeros(vec![1, 3, 64, 64]);
    let bad = HostTensor::zeros(vec![1, 3, 64, 70]);
    let e = engine.forward(&good, &bad, &ForwardOptions::default()).err().expect("error").to_string();
    assert!(e.contains("view 2") && e.contains("70×64"), "{e}");
    let flat = HostTensor::zeros(vec![1, 3, 0, 64]);
    assert!(engine.forward(&flat, &good, &ForwardOptions::default()).is_err());
}

/// A deterministic input in the network's value range.
fn image(h: usize, w: usize, seed: usize) -> HostTensor {
    let data = (0..3 * h * w).map(|i| ((i * (seed + 3)) as f32 * 0.013).sin()).collect();
    HostTensor::new(vec![1, 3, h, w], data).expect("shape")
}

/// Issue 8 item 12: the dynamic-mask head (`downstream_head_dyn.dpt.*`) through the model. A
/// checkpoint whose dyn head is view 1's DPT head cut to one output channel, and whose view-2
/// head is view 1's too, must give as logits of each view that channel of the main heads' raw
/// output (before `exp` / `1 + exp`), and carry them into the prediction unchanged.
#[test]
fn a_dynamic_head_cut_from_the_main_head_gives_its_raw_channel() {
    const CHANNEL: usize = 3; // the confidence channel: post-processed as 1 + exp(raw)
    let base = hub_t();
    let mut ck = hub_t();
    for (key, t) in base.tensors.iter() {
        let Some(rest) = key.strip_prefix("downstream_head1.") else { continue };
        ck.tensors.insert(format!("downstream_head2.{rest}"), t.clone());
        let cut = match rest {
            "dpt.head.4.weight" | "dpt.head.4.bias" => {
                let per_channel: usize = t.shape()[1..].iter().product();
                let values = t.values()[CHANNEL * per_channel..(CHANNEL + 1) * per_channel].to_vec();
                let shape = [&[1][..], &t.shape()[1..]].concat();
                StoredTensor::owned(HostTensor::new(shape, values).expect("slice"))
            }
            _ => t.clone(),
        };
        ck.tensors.insert(format!("{}.{rest}", d2viz::model::DYN_HEAD_PREFIX), cut);
    }
    // Both backends (the GPU one on lavapipe here): each head runs as that backend's DPT code.
    for backend in [BackendChoice::Cpu, BackendChoice::Gpu] {
        let engine = Engine::from_checkpoint(&ck, backend).expect("loads");
        assert!(engine.has_dyn_head());
        assert!(engine.warnings.is_empty(), "every key is used: {:?}", engine.warnings);
        // Two sizes, so that a head applied to the wrong view's tokens cannot pass.
        let (img1, img2) = (image(48, 64, 1), image(64, 48, 2));
        let out = engine.forward(&img1, &img2, &ForwardOptions::default()).expect("forward");
        for (v, raw, logits, (h, w)) in [(1, &out.raw1, &out.dyn1, (48, 64)), (2, &out.raw2, &out.dyn2, (64, 48))] {
            let logits = logits.as_ref().expect("dyn logits");
            assert_eq!(logits.shape, [1, h, w], "{backend:?} view {v}");
            assert_eq!(raw.shape, [4, h, w], "{backend:?} view {v}");
            let want = &raw.data[CHANNEL * h * w..(CHANNEL + 1) * h * w];
            // The same convolutions on the same tokens; only the last 1×1 conv has one output
            // channel instead of four, which may change a kernel's summation order: f32
            // rounding at most (equal on the CPU backend here).
            let spread = want.iter().fold(0f32, |m, v| m.max(v.abs()));
            assert!(spread > 0.1, "{backend:?} view {v}: the channel is flat ({spread})");
            let worst = logits.data.iter().zip(want).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
            assert!(worst <= 1e-5 * spread.max(1.0), "{backend:?} view {v}: logits differ from raw channel {CHANNEL} by {worst}");
        }
        let pred = engine
            .prediction(d2viz::prediction::ViewInput { img: img1 }, d2viz::prediction::ViewInput { img: img2 }, out)
            .expect("prediction");
        // The prediction keeps the logits raw, while its confidence is 1 + exp of the same channel.
        for (v, logits, conf) in [(1, &pred.dyn_logit1, &pred.conf1), (2, &pred.dyn_logit2, &pred.conf2)] {
            let logits = logits.as_ref().expect("prediction logits");
            assert_eq!(logits.shape[1..], conf.shape[1..], "{backend:?} view {v}");
            for (l, c) in logits.data.iter().zip(&conf.data) {
                assert!((1.0 + l.exp() - c).abs() <= 1e-5 * c, "{backend:?} view {v}: 1 + exp({l}) vs confidence {c}");
            }
        }
    }
}
