//! RoPE2D with a host-built cos/sin table (`shaders/nn/rope.wgsl`).

use super::context::{Access, CONSTANTS_1D, Context, KernelDesc, Storage, check_extent, groups_1d};
use super::u32_of;
use crate::error::Result;

const SOURCE: &str = include_str!("../../../shaders/nn/rope.wgsl");
const ACCESS: &[Access] = &[Access::Read, Access::Read, Access::Write];

/// Keep in sync with `Params` in shaders/nn/rope.wgsl.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct RopeParams {
    pairs: u32,
    c: u32,
    d: u32,
    grid_w: u32,
}
const _: () = assert!(std::mem::size_of::<RopeParams>() == 16);

#[allow(clippy::too_many_arguments)]
pub fn rope2d(ctx: &Context, x: &Storage, table: &Storage, out: &Storage, n: usize, c: usize, heads: usize, grid_w: usize) -> Result<()> {
    let pairs = n * c / 2;
    if pairs == 0 {
        return Ok(());
    }
    check_extent("rope2d input", x, n * c - 1)?;
    check_extent("rope2d output", out, n * c - 1)?;
    // Rows up to the larger of the grid's height and width are read.
    check_extent("rope2d table", table, n.div_ceil(grid_w).max(grid_w) * (c / heads / 2) - 1)?;
    let kernel = ctx.kernel(&KernelDesc { file: "rope.wgsl", source: SOURCE, entry: "rope2d", access: ACCESS, constants: CONSTANTS_1D })?;
    let params = RopeParams { pairs: u32_of(pairs)?, c: u32_of(c)?, d: u32_of(c / heads)?, grid_w: u32_of(grid_w)? };
    ctx.dispatch(&kernel, &params, &[Some(x), Some(table), Some(out)], groups_1d(pairs, ctx.gpu.limits.max_compute_workgroups_per_dimension))
}
