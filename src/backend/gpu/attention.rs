//! `softmax(q kᵀ · d^-½) v` per head in three steps: a batched q·kᵀ matmul (one batch entry per
//! head, scale fused), an in-place row softmax (`shaders/nn/softmax.wgsl`), and a batched P·v
//! matmul writing each head's columns of the output. The score matrix `[heads, Nq, Nk]` is split
//! into head groups (and query ranges) that fit one storage binding.

use super::context::{Access, Context, KernelDesc, Storage, check_extent, groups_1d};
use super::device::KernelStyle;
use super::matmul::{self, Bias, Matmul, Operand};
use super::u32_of;
use crate::backend::Act;
use crate::error::{Error, Result};

const SOURCE: &str = include_str!("../../../shaders/nn/softmax.wgsl");
const ACCESS: &[Access] = &[Access::Write];

/// Keep in sync with `Params` in shaders/nn/softmax.wgsl.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct SoftmaxParams {
    rows: u32,
    n: u32,
    pad: [u32; 2],
}
const _: () = assert!(std::mem::size_of::<SoftmaxParams>() == 16);

fn softmax(ctx: &Context, s: &Storage, rows: usize, n: usize) -> Result<()> {
    check_extent("softmax scores", s, rows * n - 1)?;
    let max = ctx.gpu.limits.max_compute_workgroups_per_dimension;
    let (entry, groups) = match ctx.style() {
        KernelStyle::Register => ("softmax_row", groups_1d(rows, max)),
        KernelStyle::Tiled => ("softmax_wg", groups_1d(rows * 256, max)),
    };
    let kernel = ctx.kernel(&KernelDesc { file: "softmax.wgsl", source: SOURCE, entry, access: ACCESS, constants: &[] })?;
    ctx.dispatch(&kernel, &SoftmaxParams { rows: u32_of(rows)?, n: u32_of(n)?, pad: [0; 2] }, &[Some(s)], groups)
}

#[allow(clippy::too_many_arguments)]
pub fn attention(ctx: &Context, q: &Storage, k: &Storage, v: &Storage, out: &Storage, nq: usize, nk: usize, c: usize, heads: usize) -> Result<()> {
    if nq == 0 || c == 0 {
        return Ok(());
    }
    if nk == 0 {
        return Err(Error::invalid("attention: no keys"));
    }
    let d = c / heads;
    let scale = (d as f32).powf(-0.5);
    let max = ctx.max_binding_values();
    // Query rows per chunk and heads per chunk such that the scores fit one binding.
    let q_rows = (max / nk).min(nq);
    if q_rows == 0 {
        return Err(Error::Gpu(format!("attention: one row of {nk} scores exceeds this adapter's largest storage binding")));
    }
    let group = if q_rows == nq { (max / (nq * nk)).clamp(1, heads) } else { 1 };
    let scores = ctx.alloc("attention scores", group * q_rows * nk)?;
    for h0 in (0..heads).step_by(group) {
        let hg = group.min(heads - h0);
        for q0 in (0..nq).step_by(q_rows) {
            let rows = q_rows.min(nq - q0);
            matmul::run(
                ctx,
                &Matmul {
                    m: rows,
                    n: nk,
                    k: d,
                    batch: hg,
                    a: Operand::rows(q, q0 * c + h0 * d, c).batched(d),
                    b: Operand::cols(k, h0 * d, c).batched(d),
                    alpha: scale,
                    bias: Bias::None,
                    act: Act::None,
                    residual: None,
                    out: &scores,
                    c_off: 0,
                    c_ms: nk,
                    c_bs: rows * nk,
                },
            )?;
            softmax(ctx, &scores, hg * rows, nk)?;
            matmul::run(
                ctx,
                &Matmul {
                    m: rows,
                    n: d,
                    k: nk,
                    batch: hg,
                    a: Operand::rows(&scores, 0, nk).batched(rows * nk),
                    b: Operand::rows(v, h0 * d, c).batched(d),
                    alpha: 1.0,
                    bias: Bias::None,
                    act: Act::None,
                    residual: None,
                    out,
                    c_off: q0 * c + h0 * d,
                    c_ms: c,
                    c_bs: d,
                },
            )?;
        }
    }
    Ok(())
}
