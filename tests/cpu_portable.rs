//! The CPU backend's portable path — matrixmultiply GEMMs, banded im2col convolutions, unfused
//! attention — which machines without AVX-512 take, against the same fixtures as `parity.rs`
//! (every tensor). It is forced with `D2VIZ_CPU_KERNELS=portable`; one test per file keeps the
//! process to itself, so the variable is set before any kernel is chosen.

mod common;

use common::check_case;
use d2viz::engine::BackendChoice;

#[test]
fn portable_kernels_reproduce_the_fixtures() {
    // SAFETY: the only test of this binary, run before any other thread reads the environment.
    unsafe { std::env::set_var("D2VIZ_CPU_KERNELS", "portable") };
    let description = check_case("public", "fixture_T_P", "../../../assets/checkpoints/dust3r-tiny-512dpt-RANDOM-WEIGHTS.pth", BackendChoice::Cpu);
    assert!(description.contains("portable"), "{description}");
    check_case("public", "fixture_L_A", "../../../assets/checkpoints/dust3r-tiny-224linear-RANDOM-WEIGHTS.pth", BackendChoice::Cpu);
}
