//! The network on the `extra` fixtures (`tests/fixtures/extra`, see its README): configurations
//! and inputs the engine was not written against — different widths, depths, head dims, views with
//! different token counts, odd grids, upscaled inputs, the 512 linear head, a checkpoint without
//! `dec_blocks2` (which must say so). Large tensors are stored subsampled there (`.stride5`
//! tokens, `.stride7` pixels, `mean_h`/`mean_w` over every pixel); the inputs are the exact
//! upstream crops in `images/pre/`. `d2viz::parity` does the comparing.

mod common;

use common::check_case;
use d2viz::backend::gpu::{KernelStyle, force_kernels};
use d2viz::engine::BackendChoice;

#[test]
fn cpu_mixed_token_counts_and_odd_grid() {
    check_case("extra", "fixture_mixodd", "model_mixodd.pth", BackendChoice::Cpu);
}

#[test]
fn cpu_upscaled_inputs_pth_and_hub() {
    check_case("extra", "fixture_upscale", "model_upscale.pth", BackendChoice::Cpu);
    check_case("extra", "fixture_upscale", "hub_upscale", BackendChoice::Cpu);
}

#[test]
fn cpu_linear_512_head() {
    check_case("extra", "fixture_lin512", "model_lin512.pth", BackendChoice::Cpu);
}

#[test]
fn cpu_224_exif_and_spaced_ctor() {
    check_case("extra", "fixture_exif224", "model_exif224.pth", BackendChoice::Cpu);
}

#[test]
fn cpu_checkpoint_without_dec_blocks2() {
    // the manifest makes the check require the loader's `dec_blocks2` warning
    check_case("extra", "fixture_nodec2", "model_nodec2.pth", BackendChoice::Cpu);
}

#[test]
fn gpu_every_extra_case() {
    force_kernels(Some(KernelStyle::Register));
    for (case, model) in [
        ("fixture_mixodd", "model_mixodd.pth"),
        ("fixture_upscale", "model_upscale.pth"),
        ("fixture_upscale", "hub_upscale"),
        ("fixture_lin512", "model_lin512.pth"),
        ("fixture_exif224", "model_exif224.pth"),
        ("fixture_nodec2", "model_nodec2.pth"),
    ] {
        check_case("extra", case, model, BackendChoice::Gpu);
    }
}
