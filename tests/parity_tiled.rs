//! Every parity fixture (public and extra) through wgpu with the shared-memory "tiled" kernels
//! that hardware GPUs run, forced on whatever adapter is here (lavapipe in CI): `parity.rs` and
//! `parity_extra.rs` run the register-blocked ones. Each fixture runs with its `.pth` (the hub
//! format loads the same weights). Slow on lavapipe (about 5 CPU-minutes: its workgroup barriers
//! are expensive), so it is one binary of its own.

mod common;

use common::check_case;
use d2viz::backend::gpu::{KernelStyle, force_kernels};
use d2viz::engine::BackendChoice;

const T: &str = "../../../assets/checkpoints/dust3r-tiny-512dpt-RANDOM-WEIGHTS.pth";
const L: &str = "../../../assets/checkpoints/dust3r-tiny-224linear-RANDOM-WEIGHTS.pth";

#[test]
fn tiled_public() {
    force_kernels(Some(KernelStyle::Tiled));
    for (case, model) in [("fixture_T_A", T), ("fixture_T_P", T), ("fixture_L_A", L)] {
        let backend = check_case("public", case, model, BackendChoice::Gpu);
        assert!(backend.ends_with("tiled kernels"), "{backend}");
    }
}

#[test]
fn tiled_extra() {
    force_kernels(Some(KernelStyle::Tiled));
    for (case, model) in [
        ("fixture_mixodd", "model_mixodd.pth"),
        ("fixture_upscale", "model_upscale.pth"),
        ("fixture_lin512", "model_lin512.pth"),
        ("fixture_exif224", "model_exif224.pth"),
        ("fixture_nodec2", "model_nodec2.pth"),
    ] {
        let backend = check_case("extra", case, model, BackendChoice::Gpu);
        assert!(backend.ends_with("tiled kernels"), "{backend}");
    }
}
