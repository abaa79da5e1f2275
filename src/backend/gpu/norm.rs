//! LayerNorm (`shaders/nn/layer_norm.wgsl`).

use super::context::{Access, Context, KernelDesc, Storage, check_extent, groups_1d};
use super::device::KernelStyle;
use super::u32_of;
use crate::error::Result;

const SOURCE: &str = include_str!("../../../shaders/nn/layer_norm.wgsl");
const ACCESS: &[Access] = &[Access::Read, Access::Read, Access::Read, Access::Write];

/// Keep in sync with `Params` in shaders/nn/layer_norm.wgsl.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct LayerNormParams {
    rows: u32,
    c: u32,
    eps: f32,
    pad: u32,
}
const _: () = assert!(std::mem::size_of::<LayerNormParams>() == 16);

#[allow(clippy::too_many_arguments)]
pub fn layer_norm(ctx: &Context, x: &Storage, w: &Storage, b: &Storage, out: &Storage, rows: usize, c: usize, eps: f32) -> Result<()> {
    if rows == 0 || c == 0 {
        return Ok(());
    }
    check_extent("layer_norm input", x, rows * c - 1)?;
    check_extent("layer_norm output", out, rows * c - 1)?;
    check_extent("layer_norm weight", w, c - 1)?;
    check_extent("layer_norm bias", b, c - 1)?;
    let max = ctx.gpu.limits.max_compute_workgroups_per_dimension;
    let (entry, groups) = match ctx.style() {
        KernelStyle::Register => ("layer_norm_row", groups_1d(rows, max)),
        KernelStyle::Tiled => ("layer_norm_wg", groups_1d(rows * 256, max)),
    };
    let kernel = ctx.kernel(&KernelDesc { file: "layer_norm.wgsl", source: SOURCE, entry, access: ACCESS, constants: &[] })?;
    let params = LayerNormParams { rows: u32_of(rows)?, c: u32_of(c)?, eps, pad: 0 };
    ctx.dispatch(&kernel, &params, &[Some(x), Some(w), Some(b), Some(out)], groups)
}
