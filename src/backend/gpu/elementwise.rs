//! `add` and `relu` (`shaders/nn/elementwise.wgsl`).

use super::context::{Access, CONSTANTS_1D, Context, KernelDesc, Storage, check_extent, groups_1d};
use super::u32_of;
use crate::error::Result;

const SOURCE: &str = include_str!("../../../shaders/nn/elementwise.wgsl");
const ACCESS: &[Access] = &[Access::Read, Access::Read, Access::Write];

/// Keep in sync with `Params` in shaders/nn/elementwise.wgsl.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct ElementwiseParams {
    count: u32,
    pad: [u32; 3],
}
const _: () = assert!(std::mem::size_of::<ElementwiseParams>() == 16);

fn run(ctx: &Context, entry: &'static str, x: &Storage, y: Option<&Storage>, out: &Storage) -> Result<()> {
    if out.len == 0 {
        return Ok(());
    }
    check_extent(entry, x, out.len - 1)?;
    if let Some(y) = y {
        check_extent(entry, y, out.len - 1)?;
    }
    let kernel = ctx.kernel(&KernelDesc { file: "elementwise.wgsl", source: SOURCE, entry, access: ACCESS, constants: CONSTANTS_1D })?;
    let params = ElementwiseParams { count: u32_of(out.len)?, pad: [0; 3] };
    ctx.dispatch(&kernel, &params, &[Some(x), y, Some(out)], groups_1d(out.len, ctx.gpu.limits.max_compute_workgroups_per_dimension))
}

pub fn add(ctx: &Context, a: &Storage, b: &Storage, out: &Storage) -> Result<()> {
    run(ctx, "add", a, Some(b), out)
}

pub fn relu(ctx: &Context, x: &Storage, out: &Storage) -> Result<()> {
    run(ctx, "relu", x, None, out)
}
