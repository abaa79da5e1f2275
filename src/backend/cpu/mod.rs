//! Native CPU backend: matrixmultiply's threaded f32 GEMM for every linear, attention product and
//! convolution (convolutions as banded im2col + GEMM), plain loops split over threads for the rest.
//! It is the fast path where the only GPU adapter is a software one, and the reference the GPU
//! backend's op tests compare with.

mod gemm;
mod math;
mod par;
mod pool;
mod winograd;

use std::sync::Arc;

use rayon::prelude::*;

use crate::backend::shapes::{self, check};
use crate::backend::{Act, Backend, DeviceTensor};
use crate::error::Result;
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
        let (n, k, m) = shapes::linear(&x.shape, &w.shape, b.map(|b| &b.shape[..]), residual.map(|r| &r.shape[..]))?;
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
        let (_, c) = shapes::layer_norm(&x.shape, &w.shape, &b.shape)?;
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
        let (_, c, half) = shapes::rope2d(&x.shape, heads, grid_w, &table.shape)?;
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
        let (nq, nk, c) = shapes::attention(&q.shape, &k.shape, &v.shape, heads)?;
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
        shapes::same("add", &a.shape, &b.shape)?;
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
        let (c, h, w) = shapes::patchify(&img.shape, p)?;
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
        let co = shapes::unpatchify(&x.shape, grid, p)?;
        let (hp, wp) = grid;
        let (n, row) = (hp * wp, co * p * p);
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
        let (n, c) = shapes::tokens_to_map(&x.shape, grid)?;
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
        let shapes::Conv { ci, h, w: wd, co, kh, kw, ho, wo, .. } =
            shapes::conv2d(&x.shape, &w.shape, b.map(|b| &b.shape[..]), stride, pad, residual.map(|r| &r.shape[..]))?;
        let mut out = Buf::dirty(co * ho * wo);
        if kh == 3 && kw == 3 && stride == 1 && pad == 1 && let Some(wts) = w.packed.winograd(co, ci, &w.data) {
            winograd::conv3x3(&x.data, h, wd, wts, relu_input, b.map(|b| &b.data[..]), residual.map(|r| &r.data[..]), &mut out);
            return Ok(CpuTensor::new(vec![co, ho, wo], out));
        }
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
        let (ci, h, wd, co) = shapes::conv_transpose2d(&x.shape, &w.shape, b.map(|b| &b.shape[..]), k)?;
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
        let [c, h, w] = shapes::dims(&x.shape, "upsample2x input")?;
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
        let (c, h, w) = shapes::crop(&x.shape, hc, wc)?;
        let mut out = Vec::with_capacity(c * hc * wc);
        for ch in 0..c {
            for y in 0..hc {
                let s = ch * h * w + y * w;
                out.extend_from_slice(&x.data[s..s + wc]);
            }
        }
        Ok(CpuTensor::new(vec![c, hc, wc], Buf::from_vec(out)))
    }
    fn concat_rows(&self, parts: &[&CpuTensor]) -> Result<CpuTensor> {
        let (rows, c) = shapes::concat_rows(parts.iter().map(|p| &p.shape[..]))?;
        let mut out = Buf::dirty(rows * c);
        let mut at = 0;
        for p in parts {
            out[at..at + p.data.len()].copy_from_slice(&p.data);
            at += p.data.len();
        }
        Ok(CpuTensor::new(vec![rows, c], out))
    }

    fn split_rows(&self, x: &CpuTensor, sizes: &[usize]) -> Result<Vec<CpuTensor>> {
        let (_, c) = shapes::split_rows(&x.shape, sizes)?;
        let mut start = 0;
        Ok(sizes
            .iter()
            .map(|&r| {
                let mut out = Buf::dirty(r * c);
                out.copy_from_slice(&x.data[start * c..(start + r) * c]);
                start += r;
                CpuTensor::new(vec![r, c], out)
            })
            .collect())
    }

}
