//! Batched strided matmul with fused alpha/bias/activation/residual (`shaders/nn/matmul.wgsl`):
//! linear layers, both attention products, 1×1 convolutions and the transposed convolution.

use super::context::{Access, Context, KernelDesc, Storage, check_extent};
use super::device::KernelStyle;
use super::layout;
use super::u32_of;
use crate::backend::Act;
use crate::error::{Error, Result};

pub(super) const SOURCE: &str = include_str!("../../../shaders/nn/matmul.wgsl");
/// a, b, bias, residual, out, and the vec4 views of a and b.
const ACCESS: &[Access] = &[Access::Read, Access::Read, Access::Read, Access::Read, Access::Write, Access::Read, Access::Read];

/// Outputs (rows, columns) per workgroup of `matmul_reg` (64 invocations of TM×4) and
/// `matmul_tiled` (64×64); a test in `gpu` checks them against TM and BM/BN in shaders/nn/matmul.wgsl.
pub(super) const REG_TILE: (usize, usize) = (16, 256);
pub(super) const TILED_TILE: (usize, usize) = (64, 64);

/// Keep in sync with `Params` in shaders/nn/matmul.wgsl.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct MatmulParams {
    m: u32,
    n: u32,
    k: u32,
    flags: u32,
    a_off: u32,
    a_ms: u32,
    a_ks: u32,
    a_bs: u32,
    b_off: u32,
    b_ks: u32,
    b_ns: u32,
    b_bs: u32,
    c_off: u32,
    c_ms: u32,
    c_bs: u32,
    bias_div: u32,
    alpha: f32,
    act: u32,
    pad0: u32,
    pad1: u32,
}
const _: () = assert!(std::mem::size_of::<MatmulParams>() == 80);

const HAS_BIAS: u32 = 1;
const BIAS_PER_ROW: u32 = 2;
const HAS_RESIDUAL: u32 = 4;
const ACT_GELU: u32 = 1;
const ACT_RELU: u32 = 2;
/// The flag bits and activation codes, as the shader's override constants.
const CODE_CONSTANTS: [(&str, f64); 5] = [
    ("HAS_BIAS", HAS_BIAS as f64),
    ("BIAS_PER_ROW", BIAS_PER_ROW as f64),
    ("HAS_RESIDUAL", HAS_RESIDUAL as f64),
    ("ACT_GELU", ACT_GELU as f64),
    ("ACT_RELU", ACT_RELU as f64),
];

/// One operand: element `(row, col)` of batch `b` at `off + b*batch_stride + row*rs + col*cs`,
/// where one of `rs`, `cs` is 1.
#[derive(Clone, Copy)]
pub struct Operand<'a> {
    pub data: &'a Storage,
    pub off: usize,
    pub rs: usize,
    pub cs: usize,
    pub batch_stride: usize,
}

impl<'a> Operand<'a> {
    /// A row-major `[rows, cols]` matrix with row stride `ld`.
    pub fn rows(data: &'a Storage, off: usize, ld: usize) -> Self {
        Self { data, off, rs: ld, cs: 1, batch_stride: 0 }
    }
    /// The transpose of a row-major matrix with row stride `ld`.
    pub fn cols(data: &'a Storage, off: usize, ld: usize) -> Self {
        Self { data, off, rs: 1, cs: ld, batch_stride: 0 }
    }
    pub fn batched(self, batch_stride: usize) -> Self {
        Self { batch_stride, ..self }
    }
}

#[derive(Clone, Copy)]
pub enum Bias<'a> {
    None,
    /// `bias[col / div]`
    PerCol(&'a Storage, usize),
    /// `bias[row]`
    PerRow(&'a Storage),
}

/// `out[b](m, n) = act(alpha · A·B + bias) + residual`, out row-major with row stride `c_ms`.
pub struct Matmul<'a> {
    pub m: usize,
    pub n: usize,
    pub k: usize,
    pub batch: usize,
    pub a: Operand<'a>,
    pub b: Operand<'a>,
    pub alpha: f32,
    pub bias: Bias<'a>,
    pub act: Act,
    pub residual: Option<&'a Storage>,
    pub out: &'a Storage,
    pub c_off: usize,
    pub c_ms: usize,
    pub c_bs: usize,
}

/// Whether B is k-contiguous (else n-contiguous).
fn k_contiguous(b: &Operand<'_>) -> bool {
    b.rs == 1 && b.cs != 1
}

impl Operand<'_> {
    /// Index of element `(rows-1, cols-1)` of the last batch entry.
    fn last(&self, batch: usize, rows: usize, cols: usize) -> usize {
        self.off + (batch - 1) * self.batch_stride + (rows - 1) * self.rs + (cols - 1) * self.cs
    }
}

/// Every value the kernels can touch must lie inside its buffer (the shaders run without
/// per-access bounds checks).
fn check_extents(mm: &Matmul<'_>) -> Result<()> {
    if mm.k > 0 {
        check_extent("matmul A", mm.a.data, mm.a.last(mm.batch, mm.m, mm.k))?;
        check_extent("matmul B", mm.b.data, mm.b.last(mm.batch, mm.k, mm.n))?;
    }
    let out_last = mm.c_off + (mm.batch - 1) * mm.c_bs + (mm.m - 1) * mm.c_ms + mm.n - 1;
    check_extent("matmul output", mm.out, out_last)?;
    if let Some(r) = mm.residual {
        check_extent("matmul residual", r, out_last)?;
    }
    match mm.bias {
        Bias::None => Ok(()),
        Bias::PerCol(b, div) => check_extent("matmul bias", b, (mm.n - 1) / div.max(1)),
        Bias::PerRow(b) => check_extent("matmul bias", b, mm.m - 1),
    }
}

pub fn run(ctx: &Context, mm: &Matmul<'_>) -> Result<()> {
    if mm.m == 0 || mm.n == 0 || mm.batch == 0 {
        return Ok(());
    }
    if !(mm.a.cs == 1 || mm.a.rs == 1) || !(mm.b.cs == 1 || mm.b.rs == 1) {
        return Err(Error::Gpu("internal error: a matmul operand without a unit stride".into()));
    }
    check_extents(mm)?;
    if ctx.style() == KernelStyle::Register && k_contiguous(&mm.b) {
        // The register kernel reads B along n: make an n-contiguous copy first.
        let t = ctx.alloc("matmul operand transpose", mm.batch * mm.k * mm.n)?;
        layout::transpose_k(ctx, mm.b.data, &t, mm.batch, mm.k, mm.n, mm.b.cs, mm.b.batch_stride, mm.b.off)?;
        let b = Operand::rows(&t, 0, mm.n).batched(mm.k * mm.n);
        return record(ctx, &Matmul { b, ..*mm });
    }
    record(ctx, mm)
}

fn record(ctx: &Context, mm: &Matmul<'_>) -> Result<()> {
    let a_k = mm.a.cs == 1;
    let b_k = k_contiguous(&mm.b);
    let (flags, bias, div) = match mm.bias {
        Bias::None => (0, None, 1),
        Bias::PerCol(s, div) => (HAS_BIAS, Some(s), div.max(1)),
        Bias::PerRow(s) => (HAS_BIAS | BIAS_PER_ROW, Some(s), 1),
    };
    let flags = flags | if mm.residual.is_some() { HAS_RESIDUAL } else { 0 };
    let params = MatmulParams {
        m: u32_of(mm.m)?,
        n: u32_of(mm.n)?,
        k: u32_of(mm.k)?,
        flags,
        a_off: u32_of(mm.a.off)?,
        a_ms: u32_of(mm.a.rs)?,
        a_ks: u32_of(mm.a.cs)?,
        a_bs: u32_of(mm.a.batch_stride)?,
        b_off: u32_of(mm.b.off)?,
        b_ks: u32_of(mm.b.rs)?,
        b_ns: u32_of(mm.b.cs)?,
        b_bs: u32_of(mm.b.batch_stride)?,
        c_off: u32_of(mm.c_off)?,
        c_ms: u32_of(mm.c_ms)?,
        c_bs: u32_of(mm.c_bs)?,
        bias_div: u32_of(div)?,
        alpha: mm.alpha,
        act: match mm.act {
            Act::None => 0,
            Act::Gelu => ACT_GELU,
            Act::Relu => ACT_RELU,
        },
        pad0: 0,
        pad1: 0,
    };
    let aligned = |v: &[usize]| v.iter().all(|x| x % 4 == 0);
    let vec4 = a_k
        && !b_k
        && aligned(&[mm.k, mm.a.off, mm.a.rs, mm.a.batch_stride, mm.b.off, mm.b.rs, mm.b.batch_stride]);
    let (entry, tile, mut constants) = match ctx.style() {
        KernelStyle::Register => ("matmul_reg", REG_TILE, vec![("A_K_CONTIG", a_k as u8 as f64), ("VEC4", vec4 as u8 as f64)]),
        KernelStyle::Tiled => ("matmul_tiled", TILED_TILE, vec![("A_K_CONTIG", a_k as u8 as f64), ("B_K_CONTIG", b_k as u8 as f64)]),
    };
    constants.extend(CODE_CONSTANTS);
    let kernel = ctx.kernel(&KernelDesc { file: "matmul.wgsl", source: SOURCE, entry, access: ACCESS, constants: &constants })?;
    let groups = [u32_of(mm.n.div_ceil(tile.1))?, u32_of(mm.m.div_ceil(tile.0))?, u32_of(mm.batch)?];
    let (a, b) = (Some(mm.a.data), Some(mm.b.data));
    ctx.dispatch(&kernel, &params, &[a, b, bias, mm.residual, Some(mm.out), a, b], groups)
}

