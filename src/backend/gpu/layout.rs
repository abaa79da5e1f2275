//! Data movement between token and map layouts (`shaders/nn/layout.wgsl`).

use super::context::{Access, CONSTANTS_1D, Context, KernelDesc, Storage, check_extent, groups_1d};
use super::u32_of;
use crate::error::Result;

const SOURCE: &str = include_str!("../../../shaders/nn/layout.wgsl");
const ACCESS: &[Access] = &[Access::Read, Access::Write];

/// Keep in sync with `Params` in shaders/nn/layout.wgsl.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct LayoutParams {
    count: u32,
    c: u32,
    h: u32,
    w: u32,
    p: u32,
    oh: u32,
    ow: u32,
    pad: u32,
}
const _: () = assert!(std::mem::size_of::<LayoutParams>() == 32);

#[allow(clippy::too_many_arguments)]
fn run(ctx: &Context, entry: &'static str, x: &Storage, out: &Storage, c: usize, h: usize, w: usize, p: usize, oh: usize, ow: usize) -> Result<()> {
    let kernel = ctx.kernel(&KernelDesc { file: "layout.wgsl", source: SOURCE, entry, access: ACCESS, constants: CONSTANTS_1D })?;
    let params = LayoutParams {
        count: u32_of(out.len)?,
        c: u32_of(c)?,
        h: u32_of(h)?,
        w: u32_of(w)?,
        p: u32_of(p)?,
        oh: u32_of(oh)?,
        ow: u32_of(ow)?,
        pad: 0,
    };
    ctx.dispatch(&kernel, &params, &[Some(x), Some(out)], groups_1d(out.len, ctx.gpu.limits.max_compute_workgroups_per_dimension))
}

/// `x` must hold `need` values and `out` the `count` the kernel writes.
fn check(what: &str, x: &Storage, need: usize, out: &Storage) -> Result<()> {
    if out.len > 0 {
        check_extent(what, x, need.max(1) - 1)?;
    }
    Ok(())
}

pub fn patchify(ctx: &Context, img: &Storage, out: &Storage, c: usize, h: usize, w: usize, p: usize) -> Result<()> {
    check("patchify", img, c * h * w, out)?;
    run(ctx, "patchify", img, out, c, h, w, p, 0, 0)
}

/// `x` `[hp*wp, co*p*p]` → `out` `[co, hp*p, wp*p]`.
pub fn unpatchify(ctx: &Context, x: &Storage, out: &Storage, co: usize, grid: (usize, usize), p: usize) -> Result<()> {
    check("unpatchify", x, out.len, out)?;
    run(ctx, "unpatchify", x, out, co, grid.0 * p, grid.1 * p, p, 0, 0)
}

pub fn tokens_to_map(ctx: &Context, x: &Storage, out: &Storage, n: usize, c: usize) -> Result<()> {
    check("tokens_to_map", x, out.len, out)?;
    run(ctx, "tokens_to_map", x, out, c, n, 0, 0, 0, 0)
}

pub fn crop(ctx: &Context, x: &Storage, out: &Storage, c: usize, size: (usize, usize), to: (usize, usize)) -> Result<()> {
    check("crop", x, c * size.0 * size.1, out)?;
    run(ctx, "crop", x, out, c, size.0, size.1, 0, to.0, to.1)
}

/// `B(k, n) = x[off + z·batch_stride + n·n_stride + k]` for `z < batch` → `out[z][k][n]`.
#[allow(clippy::too_many_arguments)]
pub fn transpose_k(ctx: &Context, x: &Storage, out: &Storage, batch: usize, k: usize, n: usize, n_stride: usize, batch_stride: usize, off: usize) -> Result<()> {
    if batch * k * n > 0 {
        check_extent("transpose input", x, off + (batch - 1) * batch_stride + (n - 1) * n_stride + k - 1)?;
        check_extent("transpose output", out, batch * k * n - 1)?;
    }
    run(ctx, "transpose_k", x, out, k, n, n_stride, batch_stride, off, 0)
}

/// `out[dst .. dst+len] = x[src .. src+len]`.
pub fn copy_range(ctx: &Context, x: &Storage, src: usize, out: &Storage, dst: usize, len: usize) -> Result<()> {
    if len == 0 {
        return Ok(());
    }
    check_extent("copy_range source", x, src + len - 1)?;
    check_extent("copy_range output", out, dst + len - 1)?;
    let kernel = ctx.kernel(&KernelDesc { file: "layout.wgsl", source: SOURCE, entry: "copy_range", access: ACCESS, constants: CONSTANTS_1D })?;
    let params = LayoutParams { count: u32_of(len)?, c: 0, h: 0, w: 0, p: 0, oh: u32_of(src)?, ow: u32_of(dst)?, pad: 0 };
    ctx.dispatch(&kernel, &params, &[Some(x), Some(out)], groups_1d(len, ctx.gpu.limits.max_compute_workgroups_per_dimension))
}
