//! Shared helpers of the integration tests: fixture paths and tolerance checks.
#![allow(dead_code)]

use std::path::PathBuf;

pub fn fixture(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(rel)
}

/// The random-weight checkpoints of the public fixtures (config T, 512 DPT; config L, 224 linear).
pub const MODEL_T: &str = "assets/checkpoints/dust3r-tiny-512dpt-RANDOM-WEIGHTS.pth";
pub const MODEL_L: &str = "assets/checkpoints/dust3r-tiny-224linear-RANDOM-WEIGHTS.pth";

pub fn repo(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(rel)
}

/// Where derived fixtures are built (once per target folder).
pub fn cache() -> PathBuf {
    PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("fixtures")
}

/// Check one case of a fixture set (`public`, `extra`) with one of its models on a backend:
/// every tensor within its tolerance. Returns the backend's description.
pub fn check_case(set: &str, fixture: &str, model: &str, backend: d2viz::engine::BackendChoice) -> String {
    let m = d2viz::parity::Manifest::open(&self::fixture(set)).expect("manifest");
    let case = m.case(fixture).unwrap_or_else(|| panic!("{set}: no case {fixture}"));
    assert!(case.models.iter().any(|x| x == model), "{fixture}: {model} is not one of its models");
    let path = m.model_path(model, &cache()).expect("model");
    let engine = d2viz::engine::Engine::load(path.to_str().expect("path"), backend).expect("load");
    let check = m.check(case, &engine).expect("check");
    eprintln!("{fixture} with {model} on {}: {} tensors, closest {:?}", engine.description(), check.checked, check.worst);
    assert!(check.passed(), "{fixture} with {model} on {}:\n{}", engine.description(), check.failures.join("\n"));
    engine.description()
}

/// A packed fixture (`public/fixture_T_A`) as a plain safetensors file, for the tests that
/// open it as a prediction or input file.
pub fn unpacked(name: &str) -> PathBuf {
    d2viz::parity::unpacked(&fixture(&format!("{name}.d2fx")), &cache()).unwrap_or_else(|e| panic!("{name}: {e}"))
}

/// A hub fixture folder (`public/hub_T`) rebuilt from its recipe.
pub fn hub(name: &str) -> PathBuf {
    d2viz::parity::hub_from_recipe(&fixture(name), &cache()).unwrap_or_else(|e| panic!("{name}: {e}"))
}

/// [`assert_close`] against a packed fixture's values, which are stored to within
/// `MAX_RHO` of their tolerance: the check allows the rest, so it never accepts more than the
/// README's tolerance against the exact upstream value.
pub fn assert_close_packed(name: &str, ours: &[f32], reference: &[f32], atol: f32, rtol: f32) {
    let shrink = 1.0 - 2.0 * d2viz::parity::pack::MAX_RHO as f32;
    assert_close(name, ours, reference, atol * shrink, rtol * shrink);
}

/// Elementwise `|ours - ref| <= atol + rtol·|ref|`, the check the fixture README recommends.
/// Panics with the worst element's index and values.
pub fn assert_close(name: &str, ours: &[f32], reference: &[f32], atol: f32, rtol: f32) {
    assert_eq!(ours.len(), reference.len(), "{name}: {} values vs {} in the fixture", ours.len(), reference.len());
    let mut worst: Option<(usize, f32)> = None;
    for (i, (&a, &r)) in ours.iter().zip(reference).enumerate() {
        let excess = (a - r).abs() - (atol + rtol * r.abs());
        if !(excess <= 0.0) && worst.is_none_or(|(_, e)| excess > e || excess.is_nan()) {
            worst = Some((i, excess));
        }
    }
    if let Some((i, _)) = worst {
        panic!(
            "{name}: element {i} is {} but the fixture has {} (|diff| {:.3e} > atol {atol:.1e} + rtol {rtol:.1e}·|ref|)",
            ours[i],
            reference[i],
            (ours[i] - reference[i]).abs()
        );
    }
}

/// Deterministic uniform values in [lo, hi) (xorshift64*).
pub fn random(shape: &[usize], seed: u64, lo: f32, hi: f32) -> d2viz::tensor::HostTensor {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let n: usize = shape.iter().product();
    let data = (0..n)
        .map(|_| {
            s ^= s >> 12;
            s ^= s << 25;
            s ^= s >> 27;
            let r = (s.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 40) as f32 / (1u64 << 24) as f32;
            lo + (hi - lo) * r
        })
        .collect();
    d2viz::tensor::HostTensor { shape: shape.to_vec(), data }
}
