//! Row gathering (`shaders/nn/gather.wgsl`): the kept rows of a `[n, c]` tensor, on the device.

use super::context::{Access, CONSTANTS_1D, Context, KernelDesc, Storage, check_extent, groups_1d};
use super::u32_of;
use crate::error::Result;

const SOURCE: &str = include_str!("../../../shaders/nn/gather.wgsl");
const ACCESS: &[Access] = &[Access::Read, Access::Read, Access::Write];

/// Keep in sync with `Params` in shaders/nn/gather.wgsl.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct GatherParams {
    count: u32,
    c: u32,
    pad: [u32; 2],
}
const _: () = assert!(std::mem::size_of::<GatherParams>() == 16);

/// `out[r] = x[rows[r]]` for rows of width `c`; `rows` holds `n_rows` u32 indices, each checked
/// below `x`'s row count by the caller.
pub fn gather_rows(ctx: &Context, x: &Storage, rows: &Storage, n_rows: usize, out: &Storage, c: usize) -> Result<()> {
    let count = n_rows * c;
    if count == 0 {
        return Ok(());
    }
    check_extent("gather_rows indices", rows, n_rows - 1)?;
    check_extent("gather_rows output", out, count - 1)?;
    let kernel = ctx.kernel(&KernelDesc { file: "gather.wgsl", source: SOURCE, entry: "gather_rows", access: ACCESS, constants: CONSTANTS_1D })?;
    let params = GatherParams { count: u32_of(count)?, c: u32_of(c)?, pad: [0; 2] };
    ctx.dispatch(&kernel, &params, &[Some(x), Some(rows), Some(out)], groups_1d(count, ctx.gpu.limits.max_compute_workgroups_per_dimension))
}
