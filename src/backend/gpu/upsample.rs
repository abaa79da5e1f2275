//! Bilinear ×2, align_corners=True (`shaders/nn/upsample.wgsl`).

use super::context::{Access, CONSTANTS_1D, Context, KernelDesc, Storage, check_extent, groups_1d};
use super::u32_of;
use crate::error::Result;

const SOURCE: &str = include_str!("../../../shaders/nn/upsample.wgsl");
const ACCESS: &[Access] = &[Access::Read, Access::Write];

/// Keep in sync with `Params` in shaders/nn/upsample.wgsl.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct UpsampleParams {
    count: u32,
    h: u32,
    w: u32,
    pad0: u32,
    scale_y: f32,
    scale_x: f32,
    pad1: [u32; 2],
}
const _: () = assert!(std::mem::size_of::<UpsampleParams>() == 32);

/// torch's align_corners source scale `(in-1)/(out-1)` in f32 (0 for a single output).
fn scale(n_in: usize) -> f32 {
    let n_out = 2 * n_in;
    if n_out > 1 { (n_in as f32 - 1.0) / (n_out as f32 - 1.0) } else { 0.0 }
}

pub fn upsample2x(ctx: &Context, x: &Storage, out: &Storage, c: usize, h: usize, w: usize) -> Result<()> {
    if c == 0 || h == 0 || w == 0 {
        return Ok(());
    }
    check_extent("upsample2x input", x, c * h * w - 1)?;
    check_extent("upsample2x output", out, 4 * c * h * w - 1)?;
    let kernel = ctx.kernel(&KernelDesc { file: "upsample.wgsl", source: SOURCE, entry: "upsample2x", access: ACCESS, constants: CONSTANTS_1D })?;
    let params = UpsampleParams { count: u32_of(out.len)?, h: u32_of(h)?, w: u32_of(w)?, pad0: 0, scale_y: scale(h), scale_x: scale(w), pad1: [0; 2] };
    ctx.dispatch(&kernel, &params, &[Some(x), Some(out)], groups_1d(out.len, ctx.gpu.limits.max_compute_workgroups_per_dimension))
}
