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
