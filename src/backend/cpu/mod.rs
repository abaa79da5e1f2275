//! Native CPU backend: matrixmultiply's threaded f32 GEMM for every linear, attention product and
//! convolution (convolutions as banded im2col + GEMM), plain loops split over threads for the rest.
//! It is the fast path where the only GPU adapter is a software one, and the reference the GPU
//! backend's op tests compare with.

mod gemm;
mod math;
mod par;
mod pool;

use std::sync::Arc;

use rayon::prelude::*;

use crate::backend::{Act, Backend, DeviceTensor};
use crate::error::{Error, Result};
use crate::tensor::{HostTensor, HostView};
use gemm::{A, B, ConvCols, Epilogue, Mat, PackCache, gemm};
use par::par_chunks_mut;
use pool::Buf;

#[derive(Clone)]
pub struct CpuTensor {
    shape: Vec<usize>,
    data: Arc<Buf>,
    /// The GEMM-packed transpose, made the first time this tensor is a `linear` weight.
    packed: Arc<PackCache>,
}

impl DeviceTensor for CpuTensor {
    fn shape(&self) -> &[usize] {
        &self.shape
    }
}

impl CpuTensor {
    fn new(shape: Vec<usize>, data: Buf) -> Self {
        debug_assert_eq!(shape.iter().product::<usize>(), data.len());
        Self { shape, data: Arc::new(data), packed: Arc::default() }
    }
    fn dims<const N: usize>(&self, what: &str) -> Result<[usize; N]> {
        self.shape
            .as_slice()
            .try_into()
            .map_err(|_| Error::invalid(format!("{what}: expected a {N}-d tensor, got shape {:?}", self.shape)))
    }
}

pub struct CpuBackend {
    threads: usize,
}

impl Default for CpuBackend {
    fn default() -> Self {
        Self::new()
    }
}

impl CpuBackend {
    pub fn new() -> Self {
        Self { threads: std::thread::available_parallelism().map_or(1, |n| n.get()) }
    }
}

fn check(cond: bool, msg: impl FnOnce() -> String) -> Result<()> {
    if cond { Ok(()) } else { Err(Error::invalid(msg())) }
}

impl Backend for CpuBackend {
    type Tensor = CpuTensor;

    fn description(&self) -> String {
        format!("cpu ({} threads)", self.threads)
    }

    fn upload(&self, t: HostView<'_>) -> Result<CpuTensor> {
        check(t.shape.iter().product::<usize>() == t.data.len(), || format!("upload: shape {:?} vs {} values", t.shape, t.data.len()))?;
        Ok(CpuTensor::new(t.shape.to_vec(), Buf::from_vec(t.data.to_vec())))
    }

    fn download(&self, t: &CpuTensor) -> Result<HostTensor> {
        Ok(HostTensor { shape: t.shape.clone(), data: t.data.to_vec() })
    }

    fn sync(&self) -> Result<()> {
        Ok(())
    }

    fn linear(&self, x: &CpuTensor, w: &CpuTensor, b: Option<&CpuTensor>, act: Act, residual: Option<&CpuTensor>) -> Result<CpuTensor> {
        let [n, k] = x.dims("linear input")?;
        let [m, k2] = w.dims("linear weight")?;
        check(k == k2, || format!("linear: input width {k} vs weight {:?}", w.shape))?;
        if let Some(b) = b {
            check(b.shape == [m], || format!("linear: bias {:?} for {m} outputs", b.shape))?;
        }
        if let Some(r) = residual {
            check(r.shape == [n, m], || format!("linear: residual {:?} for output [{n}, {m}]", r.shape))?;
        }
        let mut out = Buf::dirty(n * m);
        let wt = Mat { data: &w.data, row_stride: 1, col_stride: k };
        let b_op = match w.packed.b(k, m, wt) {
            Some(p) => B::Packed(p),
            None => B::Mat(wt),
        };
        let ep = Epilogue { col_bias: b.map(|b| &b.data[..]), act, residual: residual.map(|r| &r.data[..]), ..Default::default() };
        gemm(n, k, m, A::Mat(Mat { data: &x.data, row_stride: k, col_stride: 1 }), b_op, &mut out, m, false, ep, self.threads);
        Ok(CpuTensor::new(vec![n, m], out))
    }

    fn layer_norm(&self, x: &CpuTensor, w: &CpuTensor, b: &CpuTensor, eps: f32) -> Result<CpuTensor> {
        let [_, c] = x.dims("layer_norm input")?;
        check(w.shape == [c] && b.shape == [c], || format!("layer_norm: affine {:?}/{:?} for width {c}", w.shape, b.shape))?;
        let mut out = Buf::dirty(x.data.len());
        par_chunks_mut(&mut out, c, self.threads, |row0, chunk| {
            let src = &x.data[row0 * c..row0 * c + chunk.len()];
            for (dst, row) in chunk.chunks_mut(c).zip(src.chunks(c)) {
                math::layer_norm_row(row, dst, &w.data, &b.data, eps);
            }
        });
        Ok(CpuTensor::new(x.shape.clone(), out))
    }

    fn rope2d(&self, x: &CpuTensor, heads: usize, grid_w: usize, table: &CpuTensor) -> Result<CpuTensor> {
        let [n, c] = x.dims("rope2d input")?;
        let [p, half] = table.dims("rope2d table")?;
        check(heads > 0 && c % heads == 0 && (c / heads) == 2 * half && half % 2 == 0, || {
            format!("rope2d: width {c}, {heads} heads and table {:?} disagree", table.shape)
        })?;
        check(grid_w > 0 && n.div_ceil(grid_w).max(grid_w) <= p, || format!("rope2d: grid of width {grid_w} for {n} tokens exceeds the table ({p} positions)"))?;
        let d = c / heads;
        let nf = half / 2;
        let mut out = Buf::dirty(x.data.len());
        par_chunks_mut(&mut out, c, self.threads, |tok0, chunk| {
            chunk.copy_from_slice(&x.data[tok0 * c..tok0 * c + chunk.len()]);
            for (t, row) in chunk.chunks_mut(c).enumerate() {
                let tok = tok0 + t;
                let pos = [tok / grid_w, tok % grid_w]; // (y, x): first half of a head rotates with y
                for h in 0..heads {
                    for (s, &ps) in pos.iter().enumerate() {
                        let trow = &table.data[ps * half..(ps + 1) * half];
                        let base = h * d + s * half;
                        for i in 0..nf {
                            let (cos, sin) = (trow[i], trow[nf + i]);
                            let u = row[base + i];
                            let v = row[base + nf + i];
                            row[base + i] = u * cos - v * sin;
                            row[base + nf + i] = v * cos + u * sin;
                        }
                    }
                }
            }
        });
        Ok(CpuTensor::new(x.shape.clone(), out))
    }

    fn attention(&self, q: &CpuTensor, k: &CpuTensor, v: &CpuTensor, heads: usize) -> Result<CpuTensor> {
        let [nq, c] = q.dims("attention q")?;
        let [nk, ck] = k.dims("attention k")?;
        check(ck == c && v.shape == [nk, c] && heads > 0 && c % heads == 0, || {
            format!("attention: q {:?}, k {:?}, v {:?}, {heads} heads", q.shape, k.shape, v.shape)
        })?;
        let d = c / heads;
        let scale = (d as f32).powf(-0.5);
        // Heads in parallel on one thread each (the products are too small to split): the fused
        // AVX-512 kernel, else two GEMMs per block of queries so a block's scores stay in L2.
        const QUERY_BLOCK: usize = 144;
        let per_head: Vec<Buf> = (0..heads)
            .into_par_iter()
            .map(|h| {
                let qh = Mat { data: &q.data[h * d..], row_stride: c, col_stride: 1 };
                let kh = Mat { data: &k.data[h * d..], row_stride: c, col_stride: 1 };
                let vh = Mat { data: &v.data[h * d..], row_stride: c, col_stride: 1 };
                let mut o = Buf::dirty(nq * d);
                if gemm::attention_head(nq, nk, d, qh, kh, vh, scale, &mut o, d) {
                    return o;
                }
                let kt = Mat { data: &k.data[h * d..], row_stride: 1, col_stride: c };
                let mut scores = Buf::dirty(QUERY_BLOCK.min(nq) * nk);
                for q0 in (0..nq).step_by(QUERY_BLOCK) {
                    let qb = QUERY_BLOCK.min(nq - q0);
                    let s = &mut scores[..qb * nk];
                    let qm = Mat { data: &q.data[q0 * c + h * d..], row_stride: c, col_stride: 1 };
                    gemm(qb, d, nk, A::Mat(qm), B::Mat(kt), s, nk, false, Epilogue::default(), 1);
                    for row in s.chunks_mut(nk) {
                        math::softmax_scaled(row, scale);
                    }
                    let sm = Mat { data: s, row_stride: nk, col_stride: 1 };
                    gemm(qb, nk, d, A::Mat(sm), B::Mat(vh), &mut o[q0 * d..(q0 + qb) * d], d, false, Epilogue::default(), 1);
                }
                o
            })
            .collect();
        let mut out = Buf::dirty(nq * c);
        for (h, o) in per_head.iter().enumerate() {
            for (dst, src) in out.chunks_mut(c).zip(o.chunks(d)) {
                dst[h * d..(h + 1) * d].copy_from_slice(src);
            }
        }
        Ok(CpuTensor::new(vec![nq, c], out))
    }

    fn add(&self, a: &CpuTensor, b: &CpuTensor) -> Result<CpuTensor> {
        check(a.shape == b.shape, || format!("add: shapes {:?} and {:?}", a.shape, b.shape))?;
        let mut out = Buf::dirty(a.data.len());
        for ((o, x), y) in out.iter_mut().zip(a.data.iter()).zip(b.data.iter()) {
            *o = x + y;
        }
        Ok(CpuTensor::new(a.shape.clone(), out))
    }

    fn relu(&self, x: &CpuTensor) -> Result<CpuTensor> {
        let mut out = Buf::dirty(x.data.len());
        for (o, v) in out.iter_mut().zip(x.data.iter()) {
            *o = v.max(0.0);
        }
        Ok(CpuTensor::new(x.shape.clone(), out))
    }

    fn patchify(&self, img: &CpuTensor, p: usize) -> Result<CpuTensor> {
        let [c, h, w] = img.dims("patchify input")?;
        check(p > 0 && h % p == 0 && w % p == 0, || format!("patchify: {w}×{h} is not a multiple of {p}"))?;
        let (hp, wp) = (h / p, w / p);
        let row = c * p * p;
        let mut out = Buf::dirty(hp * wp * row);
        for (t, dst) in out.chunks_mut(row).enumerate() {
            let (r, q) = (t / wp, t % wp);
            for ch in 0..c {
                for i in 0..p {
                    let src = ch * h * w + (r * p + i) * w + q * p;
                    dst[(ch * p + i) * p..(ch * p + i + 1) * p].copy_from_slice(&img.data[src..src + p]);
                }
            }
        }
        Ok(CpuTensor::new(vec![hp * wp, row], out))
    }

    fn unpatchify(&self, x: &CpuTensor, grid: (usize, usize), p: usize) -> Result<CpuTensor> {
        let [n, row] = x.dims("unpatchify input")?;
        let (hp, wp) = grid;
        check(n == hp * wp && p > 0 && row % (p * p) == 0, || format!("unpatchify: {:?} on a {hp}×{wp} grid, patch {p}", x.shape))?;
        let co = row / (p * p);
        let (h, w) = (hp * p, wp * p);
        let mut out = Buf::dirty(co * h * w);
        for t in 0..n {
            let (r, q) = (t / wp, t % wp);
            for c in 0..co {
                for i in 0..p {
                    let src = t * row + (c * p + i) * p;
                    let dst = c * h * w + (r * p + i) * w + q * p;
                    out[dst..dst + p].copy_from_slice(&x.data[src..src + p]);
                }
            }
        }
        Ok(CpuTensor::new(vec![co, h, w], out))
    }

    fn tokens_to_map(&self, x: &CpuTensor, grid: (usize, usize)) -> Result<CpuTensor> {
        let [n, c] = x.dims("tokens_to_map input")?;
        check(n == grid.0 * grid.1, || format!("tokens_to_map: {n} tokens on a {}×{} grid", grid.0, grid.1))?;
        let mut out = Buf::dirty(c * n);
        for t in 0..n {
            for ch in 0..c {
                out[ch * n + t] = x.data[t * c + ch];
            }
        }
        Ok(CpuTensor::new(vec![c, grid.0, grid.1], out))
    }

    fn conv2d(
        &self,
        x: &CpuTensor,
        w: &CpuTensor,
        b: Option<&CpuTensor>,
        stride: usize,
        pad: usize,
        relu_input: bool,
        residual: Option<&CpuTensor>,
    ) -> Result<CpuTensor> {
        let [ci, h, wd] = x.dims("conv2d input")?;
        let [co, ci2, kh, kw] = w.dims("conv2d weight")?;
        check(ci == ci2 && stride > 0, || format!("conv2d: input {:?} vs weight {:?}", x.shape, w.shape))?;
        check(h + 2 * pad >= kh && wd + 2 * pad >= kw, || format!("conv2d: {wd}×{h} input is smaller than the {kw}×{kh} kernel"))?;
        let ho = (h + 2 * pad - kh) / stride + 1;
        let wo = (wd + 2 * pad - kw) / stride + 1;
        if let Some(b) = b {
            check(b.shape == [co], || format!("conv2d: bias {:?} for {co} outputs", b.shape))?;
        }
        if let Some(r) = residual {
            check(r.shape == [co, ho, wo], || format!("conv2d: residual {:?} for output [{co}, {ho}, {wo}]", r.shape))?;
        }
        let mut out = Buf::dirty(co * ho * wo);
        let kk = ci * kh * kw;
        let b_op = if kh == 1 && kw == 1 && stride == 1 && pad == 0 && !relu_input {
            B::Mat(Mat { data: &x.data, row_stride: h * wd, col_stride: 1 })
        } else {
            B::Conv(ConvCols { x: &x.data, h, w: wd, kh, kw, stride, pad, wo, relu: relu_input })
        };
        let wm = Mat { data: &w.data, row_stride: kk, col_stride: 1 };
        let a_op = match w.packed.a(co, kk, wm) {
            Some(p) => A::Packed(p),
            None => A::Mat(wm),
        };
        let ep = Epilogue { row_bias: b.map(|b| &b.data[..]), residual: residual.map(|r| &r.data[..]), ..Default::default() };
        gemm(co, kk, ho * wo, a_op, b_op, &mut out, ho * wo, false, ep, self.threads);
        Ok(CpuTensor::new(vec![co, ho, wo], out))
    }

    fn conv_transpose2d(&self, x: &CpuTensor, w: &CpuTensor, b: Option<&CpuTensor>, k: usize) -> Result<CpuTensor> {
        let [ci, h, wd] = x.dims("conv_transpose2d input")?;
        let [ci2, co, k1, k2] = w.dims("conv_transpose2d weight")?;
        check(ci == ci2 && k1 == k && k2 == k, || format!("conv_transpose2d: input {:?} vs weight {:?} (kernel {k})", x.shape, w.shape))?;
        if let Some(b) = b {
            check(b.shape == [co], || format!("conv_transpose2d: bias {:?} for {co} outputs", b.shape))?;
        }
        let rows = co * k * k;
        let hw = h * wd;
        // y[(o, a, b), (i, j)] = Σ_c w[c, (o, a, b)] · x[c, (i, j)], then scattered to (k·i + a, k·j + b).
        let mut y = Buf::dirty(rows * hw);
        gemm(
            rows,
            ci,
            hw,
            A::Mat(Mat { data: &w.data, row_stride: 1, col_stride: rows }),
            B::Mat(Mat { data: &x.data, row_stride: hw, col_stride: 1 }),
            &mut y,
            hw,
            false,
            Epilogue::default(),
            self.threads,
        );
        let (ho, wo) = (h * k, wd * k);
        let mut out = Buf::dirty(co * ho * wo);
        par_chunks_mut(&mut out, ho * wo, self.threads, |o0, chunk| {
            for (oo, plane) in chunk.chunks_mut(ho * wo).enumerate() {
                let o = o0 + oo;
                let bias = b.map_or(0.0, |b| b.data[o]);
                for a in 0..k {
                    for bb in 0..k {
                        let src = &y[((o * k + a) * k + bb) * hw..((o * k + a) * k + bb + 1) * hw];
                        for i in 0..h {
                            for j in 0..wd {
                                plane[(k * i + a) * wo + k * j + bb] = src[i * wd + j] + bias;
                            }
                        }
                    }
                }
            }
        });
        Ok(CpuTensor::new(vec![co, ho, wo], out))
    }

    fn upsample2x(&self, x: &CpuTensor) -> Result<CpuTensor> {
        let [c, h, w] = x.dims("upsample2x input")?;
        let (ho, wo) = (2 * h, 2 * w);
        let taps = |n_in: usize, n_out: usize| -> Vec<(usize, usize, f32, f32)> {
            // align_corners=True: src = dst · (in-1)/(out-1), in f32 as torch computes it.
            let scale = if n_out > 1 { (n_in as f32 - 1.0) / (n_out as f32 - 1.0) } else { 0.0 };
            (0..n_out)
                .map(|d| {
                    let src = scale * d as f32;
                    let i0 = (src as usize).min(n_in - 1);
                    let i1 = if i0 < n_in - 1 { i0 + 1 } else { i0 };
                    let l1 = src - i0 as f32;
                    (i0, i1, 1.0 - l1, l1)
                })
                .collect()
        };
        let ty = taps(h, ho);
        let tx = taps(w, wo);
        let mut out = Buf::dirty(c * ho * wo);
        par_chunks_mut(&mut out, ho * wo, self.threads, |c0, chunk| {
            for (cc, plane) in chunk.chunks_mut(ho * wo).enumerate() {
                let src = &x.data[(c0 + cc) * h * w..(c0 + cc + 1) * h * w];
                for (oy, &(y0, y1, ly0, ly1)) in ty.iter().enumerate() {
                    for (ox, &(x0, x1, lx0, lx1)) in tx.iter().enumerate() {
                        plane[oy * wo + ox] = ly0 * (lx0 * src[y0 * w + x0] + lx1 * src[y0 * w + x1])
                            + ly1 * (lx0 * src[y1 * w + x0] + lx1 * src[y1 * w + x1]);
                    }
                }
            }
        });
        Ok(CpuTensor::new(vec![c, ho, wo], out))
    }

    fn crop(&self, x: &CpuTensor, hc: usize, wc: usize) -> Result<CpuTensor> {
        let [c, h, w] = x.dims("crop input")?;
        check(hc <= h && wc <= w, || format!("crop: {wc}×{hc} from {w}×{h}"))?;
        let mut out = Vec::with_capacity(c * hc * wc);
        for ch in 0..c {
            for y in 0..hc {
                let s = ch * h * w + y * w;
                out.extend_from_slice(&x.data[s..s + wc]);
            }
        }
        Ok(CpuTensor::new(vec![c, hc, wc], Buf::from_vec(out)))
    }
}
