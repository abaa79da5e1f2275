//! Shape checks shared by every backend: each op's operands are validated here, once, with the
//! message a user sees, and the op gets back the dimensions it needs.

use crate::error::{Error, Result};

pub fn check(cond: bool, msg: impl FnOnce() -> String) -> Result<()> {
    if cond { Ok(()) } else { Err(Error::invalid(msg())) }
}

pub fn dims<const N: usize>(shape: &[usize], what: &str) -> Result<[usize; N]> {
    shape.try_into().map_err(|_| Error::invalid(format!("{what}: expected a {N}-d tensor, got shape {shape:?}")))
}

/// `(n, k, m)` of `x [n, k] · w [m, k]ᵀ`.
pub fn linear(x: &[usize], w: &[usize], b: Option<&[usize]>, residual: Option<&[usize]>) -> Result<(usize, usize, usize)> {
    let [n, k] = dims(x, "linear input")?;
    let [m, k2] = dims(w, "linear weight")?;
    check(k == k2, || format!("linear: input width {k} vs weight {w:?}"))?;
    if let Some(b) = b {
        check(b == [m], || format!("linear: bias {b:?} for {m} outputs"))?;
    }
    if let Some(r) = residual {
        check(r == [n, m], || format!("linear: residual {r:?} for output [{n}, {m}]"))?;
    }
    Ok((n, k, m))
}

/// `(n, c)`.
pub fn layer_norm(x: &[usize], w: &[usize], b: &[usize]) -> Result<(usize, usize)> {
    let [n, c] = dims(x, "layer_norm input")?;
    check(w == [c] && b == [c], || format!("layer_norm: affine {w:?}/{b:?} for width {c}"))?;
    Ok((n, c))
}

/// `(n, c, half)` with `half = d/2` columns in the table.
pub fn rope2d(x: &[usize], heads: usize, grid_w: usize, table: &[usize]) -> Result<(usize, usize, usize)> {
    let [n, c] = dims(x, "rope2d input")?;
    let [p, half] = dims(table, "rope2d table")?;
    check(heads > 0 && c % heads == 0 && (c / heads) == 2 * half && half % 2 == 0, || {
        format!("rope2d: width {c}, {heads} heads and table {table:?} disagree")
    })?;
    check(grid_w > 0 && n.div_ceil(grid_w).max(grid_w) <= p, || format!("rope2d: grid of width {grid_w} for {n} tokens exceeds the table ({p} positions)"))?;
    Ok((n, c, half))
}

/// `(nq, nk, c)`.
pub fn attention(q: &[usize], k: &[usize], v: &[usize], heads: usize) -> Result<(usize, usize, usize)> {
    let [nq, c] = dims(q, "attention q")?;
    let [nk, ck] = dims(k, "attention k")?;
    check(ck == c && v == [nk, c] && heads > 0 && c % heads == 0, || format!("attention: q {q:?}, k {k:?}, v {v:?}, {heads} heads"))?;
    Ok((nq, nk, c))
}

pub fn same(what: &str, a: &[usize], b: &[usize]) -> Result<()> {
    check(a == b, || format!("{what}: shapes {a:?} and {b:?}"))
}

/// `(c, h, w)` of an image split into `p × p` patches.
pub fn patchify(img: &[usize], p: usize) -> Result<(usize, usize, usize)> {
    let [c, h, w] = dims(img, "patchify input")?;
    check(p > 0 && h % p == 0 && w % p == 0, || format!("patchify: {w}×{h} is not a multiple of {p}"))?;
    Ok((c, h, w))
}

/// Output channels of the pixel shuffle.
pub fn unpatchify(x: &[usize], grid: (usize, usize), p: usize) -> Result<usize> {
    let [n, row] = dims(x, "unpatchify input")?;
    let (hp, wp) = grid;
    check(n == hp * wp && p > 0 && row % (p * p) == 0, || format!("unpatchify: {x:?} on a {hp}×{wp} grid, patch {p}"))?;
    Ok(row / (p * p))
}

/// `(n, c)`.
pub fn tokens_to_map(x: &[usize], grid: (usize, usize)) -> Result<(usize, usize)> {
    let [n, c] = dims(x, "tokens_to_map input")?;
    check(n == grid.0 * grid.1, || format!("tokens_to_map: {n} tokens on a {}×{} grid", grid.0, grid.1))?;
    Ok((n, c))
}

/// The dimensions of a `Conv2d`.
#[derive(Clone, Copy, Debug)]
pub struct Conv {
    pub ci: usize,
    pub h: usize,
    pub w: usize,
    pub co: usize,
    pub kh: usize,
    pub kw: usize,
    pub stride: usize,
    pub pad: usize,
    pub ho: usize,
    pub wo: usize,
}

pub fn conv2d(x: &[usize], w: &[usize], b: Option<&[usize]>, stride: usize, pad: usize, residual: Option<&[usize]>) -> Result<Conv> {
    let [ci, h, wd] = dims(x, "conv2d input")?;
    let [co, ci2, kh, kw] = dims(w, "conv2d weight")?;
    check(ci == ci2 && stride > 0, || format!("conv2d: input {x:?} vs weight {w:?}"))?;
    check(h + 2 * pad >= kh && wd + 2 * pad >= kw, || format!("conv2d: {wd}×{h} input is smaller than the {kw}×{kh} kernel"))?;
    let ho = (h + 2 * pad - kh) / stride + 1;
    let wo = (wd + 2 * pad - kw) / stride + 1;
    if let Some(b) = b {
        check(b == [co], || format!("conv2d: bias {b:?} for {co} outputs"))?;
    }
    if let Some(r) = residual {
        check(r == [co, ho, wo], || format!("conv2d: residual {r:?} for output [{co}, {ho}, {wo}]"))?;
    }
    Ok(Conv { ci, h, w: wd, co, kh, kw, stride, pad, ho, wo })
}

/// `(ci, h, w, co)` of a `ConvTranspose2d` with kernel = stride = k.
pub fn conv_transpose2d(x: &[usize], w: &[usize], b: Option<&[usize]>, k: usize) -> Result<(usize, usize, usize, usize)> {
    let [ci, h, wd] = dims(x, "conv_transpose2d input")?;
    let [ci2, co, k1, k2] = dims(w, "conv_transpose2d weight")?;
    check(ci == ci2 && k1 == k && k2 == k && k > 0, || format!("conv_transpose2d: input {x:?} vs weight {w:?} (kernel {k})"))?;
    if let Some(b) = b {
        check(b == [co], || format!("conv_transpose2d: bias {b:?} for {co} outputs"))?;
    }
    Ok((ci, h, wd, co))
}

/// `(c, h, w)` of the map being cropped.
pub fn crop(x: &[usize], hc: usize, wc: usize) -> Result<(usize, usize, usize)> {
    let [c, h, w] = dims(x, "crop input")?;
    check(hc <= h && wc <= w, || format!("crop: {wc}×{hc} from {w}×{h}"))?;
    Ok((c, h, w))
}

/// `(rows, c)` of the stack.
pub fn concat_rows<'a>(parts: impl Iterator<Item = &'a [usize]> + Clone) -> Result<(usize, usize)> {
    let c = parts.clone().next().map_or(0, |p| p.get(1).copied().unwrap_or(0));
    check(parts.clone().all(|p| p.len() == 2 && p[1] == c), || "concat_rows: parts must be [n, C] of one width".into())?;
    Ok((parts.map(|p| p[0]).sum(), c))
}

/// `(n, c)`.
pub fn split_rows(x: &[usize], sizes: &[usize]) -> Result<(usize, usize)> {
    let [n, c] = dims(x, "split_rows input")?;
    check(sizes.iter().sum::<usize>() == n, || format!("split_rows: {sizes:?} rows of a {n}-row tensor"))?;
    Ok((n, c))
}

/// `c` of `x [n, c]`, each of `rows` checked below `n`.
pub fn gather_rows(x: &[usize], rows: &[usize]) -> Result<usize> {
    let [n, c] = dims(x, "gather_rows input")?;
    if let Some(&bad) = rows.iter().find(|&&r| r >= n) {
        return Err(Error::invalid(format!("gather_rows: row {bad} of a {n}-row tensor")));
    }
    Ok(c)
}
