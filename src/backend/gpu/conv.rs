//! Conv2d (`shaders/nn/conv2d.wgsl`, implicit GEMM). Plain 1×1 convolutions (stride 1, no
//! padding, no input ReLU) are a matmul of the weight with the map and go to `matmul.wgsl`.

use super::context::{Access, Context, KernelDesc, Storage, check_extent};
use super::device::KernelStyle;
use super::matmul::{self, Bias, Matmul, Operand};
use super::u32_of;
use crate::backend::Act;
use crate::backend::shapes::Conv;
use crate::error::Result;

pub(super) const SOURCE: &str = include_str!("../../../shaders/nn/conv2d.wgsl");
const ACCESS: &[Access] = &[Access::Read, Access::Read, Access::Read, Access::Read, Access::Write];

/// (channels, pixels) per workgroup of `conv2d_reg` (64 invocations of TM×4) and
/// `conv2d_tiled` (64×64); a test in `gpu` checks them against TM and BM/BN in
/// shaders/nn/conv2d.wgsl.
pub(super) const REG_TILE: (usize, usize) = (16, 256);
pub(super) const TILED_TILE: (usize, usize) = (64, 64);

/// Keep in sync with `Params` in shaders/nn/conv2d.wgsl.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct ConvParams {
    ci: u32,
    h: u32,
    w: u32,
    co: u32,
    kh: u32,
    kw: u32,
    stride: u32,
    pad: u32,
    ho: u32,
    wo: u32,
    flags: u32,
    kk: u32,
}
const _: () = assert!(std::mem::size_of::<ConvParams>() == 48);

const HAS_BIAS: u32 = 1;
const HAS_RESIDUAL: u32 = 2;
const RELU_INPUT: u32 = 4;
/// The flag bits, as the shader's override constants.
const FLAG_CONSTANTS: &[(&str, f64)] = &[("HAS_BIAS", HAS_BIAS as f64), ("HAS_RESIDUAL", HAS_RESIDUAL as f64), ("RELU_INPUT", RELU_INPUT as f64)];

#[allow(clippy::too_many_arguments)]
pub fn conv2d(ctx: &Context, g: &Conv, relu_input: bool, x: &Storage, w: &Storage, b: Option<&Storage>, residual: Option<&Storage>, out: &Storage) -> Result<()> {
    let npix = g.ho * g.wo;
    if g.co == 0 || npix == 0 {
        return Ok(());
    }
    if g.kh == 1 && g.kw == 1 && g.stride == 1 && g.pad == 0 && !relu_input {
        return matmul::run(
            ctx,
            &Matmul {
                m: g.co,
                n: npix,
                k: g.ci,
                batch: 1,
                a: Operand::rows(w, 0, g.ci),
                b: Operand::rows(x, 0, npix),
                alpha: 1.0,
                bias: b.map_or(Bias::None, Bias::PerRow),
                act: Act::None,
                residual,
                out,
                c_off: 0,
                c_ms: npix,
                c_bs: 0,
            },
        );
    }
    let kk = g.ci * g.kh * g.kw;
    if kk > 0 {
        check_extent("conv2d input", x, g.ci * g.h * g.w - 1)?;
        check_extent("conv2d weight", w, g.co * kk - 1)?;
    }
    check_extent("conv2d output", out, g.co * npix - 1)?;
    if let Some(r) = residual {
        check_extent("conv2d residual", r, g.co * npix - 1)?;
    }
    if let Some(b) = b {
        check_extent("conv2d bias", b, g.co - 1)?;
    }
    let flags = b.map_or(0, |_| HAS_BIAS) | residual.map_or(0, |_| HAS_RESIDUAL) | if relu_input { RELU_INPUT } else { 0 };
    let params = ConvParams {
        ci: u32_of(g.ci)?,
        h: u32_of(g.h)?,
        w: u32_of(g.w)?,
        co: u32_of(g.co)?,
        kh: u32_of(g.kh)?,
        kw: u32_of(g.kw)?,
        stride: u32_of(g.stride)?,
        pad: u32_of(g.pad)?,
        ho: u32_of(g.ho)?,
        wo: u32_of(g.wo)?,
        flags,
        kk: u32_of(kk)?,
    };
    // The register kernel indexes the input with i32.
    i32::try_from(x.len).map_err(|_| crate::Error::Gpu(format!("conv2d: an input of {} values is too large for 32-bit indices", x.len)))?;
    let (entry, tile) = match ctx.style() {
        KernelStyle::Register => ("conv2d_reg", REG_TILE),
        KernelStyle::Tiled => ("conv2d_tiled", TILED_TILE),
    };
    let kernel = ctx.kernel(&KernelDesc { file: "conv2d.wgsl", source: SOURCE, entry, access: ACCESS, constants: FLAG_CONSTANTS })?;
    let groups = [u32_of(npix.div_ceil(tile.1))?, u32_of(g.co.div_ceil(tile.0))?, 1];
    ctx.dispatch(&kernel, &params, &[Some(x), Some(w), b, residual, Some(out)], groups)
}

