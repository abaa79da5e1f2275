//! The network against the upstream PyTorch fixtures (`tests/fixtures/public`, see its README):
//! every tensor of `fixture_T_A`, `fixture_T_P` and `fixture_L_A` within the README's tolerances
//! (`d2viz::parity` does the comparing), for both checkpoint formats on the CPU backend and
//! through wgpu with the register-blocked kernels (`parity_tiled.rs` runs the shared-memory ones).
//! On wgpu the `.pth` runs every fixture and the hub format the 224 one: both formats load
//! bit-equal weights (`checkpoint.rs`), so the second T run would repeat the same GPU work.

mod common;

use common::{MODEL_L, MODEL_T, check_case};
use d2viz::backend::gpu::{KernelStyle, force_kernels};
use d2viz::engine::BackendChoice;

const T: &str = "../../../assets/checkpoints/dust3r-tiny-512dpt-RANDOM-WEIGHTS.pth";
const L: &str = "../../../assets/checkpoints/dust3r-tiny-224linear-RANDOM-WEIGHTS.pth";

#[test]
fn manifest_names_the_bundled_checkpoints() {
    assert_eq!(common::repo(MODEL_T), common::fixture("public").join(T).canonicalize().unwrap());
    assert_eq!(common::repo(MODEL_L), common::fixture("public").join(L).canonicalize().unwrap());
}

#[test]
fn cpu_pth_t() {
    check_case("public", "fixture_T_A", T, BackendChoice::Cpu);
    check_case("public", "fixture_T_P", T, BackendChoice::Cpu);
}

#[test]
fn cpu_hub_t() {
    check_case("public", "fixture_T_A", "hub_T", BackendChoice::Cpu);
    check_case("public", "fixture_T_P", "hub_T", BackendChoice::Cpu);
}

#[test]
fn cpu_pth_l() {
    check_case("public", "fixture_L_A", L, BackendChoice::Cpu);
}

#[test]
fn cpu_hub_l() {
    check_case("public", "fixture_L_A", "hub_L", BackendChoice::Cpu);
}

// The same fixtures through wgpu (lavapipe in CI: any adapter, software ones included).

#[test]
fn gpu_pth_t() {
    force_kernels(Some(KernelStyle::Register));
    check_case("public", "fixture_T_A", T, BackendChoice::Gpu);
    check_case("public", "fixture_T_P", T, BackendChoice::Gpu);
}

#[test]
fn gpu_pth_l() {
    force_kernels(Some(KernelStyle::Register));
    check_case("public", "fixture_L_A", L, BackendChoice::Gpu);
}

#[test]
fn gpu_hub_l() {
    force_kernels(Some(KernelStyle::Register));
    check_case("public", "fixture_L_A", "hub_L", BackendChoice::Gpu);
}
